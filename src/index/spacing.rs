//! The median nearest-neighbour spacing: the unit in which neighbourhood radii are given, so
//! that no default depends on the unit of length.

use glam::Vec3;
use rayon::prelude::*;

use super::{Grid, GridError};

/// Queries used for the median: a deterministic stride over the points.
const MAX_QUERIES: usize = 20_000;

/// A grid whose cells hold a handful of points, for k-nearest queries.
///
/// The first guess assumes a surface (spacing ~ diagonal / sqrt(n)); one correction from the
/// measured occupancy fixes volumes and lines.
pub fn knn_grid(points: &[Vec3], k: usize) -> Result<Grid, GridError> {
    let Some(cell) = knn_cell_guess(points) else {
        return Grid::build(points, 1.0);
    };
    let grid = Grid::build(points, cell)?;
    match knn_cell_correction(cell, points.len(), grid.cell_count(), k) {
        Some(corrected) => Grid::build(points, corrected),
        None => Ok(grid),
    }
}

/// The first cell size of [`knn_grid`]; `None` when the points span no extent (any cell
/// does, 1 is used).
pub fn knn_cell_guess(points: &[Vec3]) -> Option<f32> {
    let diag = crate::geometry::diagonal(points);
    let n = points.len().max(1) as f32;
    (diag > 0.0 && diag.is_finite()).then(|| 2.0 * diag / n.sqrt())
}

/// The corrected cell size of [`knn_grid`] after a grid of `cell` over `points` points had
/// `occupied` cells, or `None` when the occupancy is close enough to a handful per cell.
/// Shared with the GPU's k-nearest grid (src/gpu/normals.rs), so both pick the same cells.
pub fn knn_cell_correction(cell: f32, points: usize, occupied: usize, k: usize) -> Option<f32> {
    let target = (k.max(4) as f32) * 0.75;
    let occupancy = points.max(1) as f32 / occupied.max(1) as f32;
    // Surface assumption: occupancy grows with cell^2.
    let factor = (target / occupancy).sqrt().clamp(1.0 / 64.0, 64.0);
    (!(0.5..=2.0).contains(&factor)).then_some(cell * factor)
}

/// Median distance from a point to its nearest neighbour at a positive distance; `None` when
/// all points coincide. Duplicates are skipped so a cloud with repeated points still has a
/// spacing.
pub fn median_spacing(points: &[Vec3], grid: &Grid) -> Option<f32> {
    median_of_queries(points.len(), |i| nearest_positive(grid, points[i]))
}

/// k-nearest lists that an earlier stage computed over a grid ([`Grid::knn_all`]: `k` slots
/// per point in cell order, cell-order indices, nearest first, `u32::MAX` unused).
#[derive(Debug, Clone, Copy)]
pub struct KnnLists<'a> {
    pub neighbours: &'a [u32],
    pub k: usize,
}

/// [`median_spacing`] over `grid`'s points reading `lists` (computed over that grid) instead
/// of querying the grid again: the same value. A point's list is sorted by distance, so its
/// first neighbour at a positive distance is at the distance of the query's answer (a point at
/// the same distance with a smaller index may come first, at the same distance); a list of
/// duplicates only falls back to the query. Reads only the grid's copy of the points, so a
/// caller may have freed its own.
pub fn median_spacing_from_lists(grid: &Grid, lists: KnnLists) -> Option<f32> {
    let (sorted, k) = (grid.sorted_positions(), lists.k);
    let mut slot = vec![0u32; grid.len()];
    for (j, &i) in grid.order().iter().enumerate() {
        slot[i as usize] = j as u32;
    }
    // Strided over the input order, as median_spacing's queries.
    median_of_queries(grid.len(), |i| {
        let j = slot[i] as usize;
        let p = sorted[j];
        lists.neighbours[j * k..(j + 1) * k]
            .iter()
            .take_while(|&&q| q != u32::MAX)
            .map(|&q| (sorted[q as usize] - p).length_squared())
            .find(|&d2| d2 > 0.0)
            .map(f32::sqrt)
            .or_else(|| nearest_positive(grid, p))
    })
}

/// The distance from `p` to the nearest point of `grid` at a positive distance.
pub fn nearest_positive(grid: &Grid, p: Vec3) -> Option<f32> {
    let mut out = Vec::with_capacity(1);
    grid.knn(p, 1, 0.0, &mut out);
    out.first().map(|(d2, _)| d2.sqrt())
}

/// The median of `distance(i)` over a deterministic stride of the `n` points.
fn median_of_queries(
    n: usize,
    distance: impl Fn(usize) -> Option<f32> + Sync + Send,
) -> Option<f32> {
    let d: Vec<f32> = (0..n)
        .into_par_iter()
        .step_by(query_stride(n))
        .filter_map(distance)
        .collect();
    median_of(d)
}

/// The stride over the input order of `n` points at which the median spacing is measured
/// (points 0, stride, 2 stride, ...): the same points whoever measures it (an out-of-core
/// bake measures each tile's share).
pub fn query_stride(n: usize) -> usize {
    n.div_ceil(MAX_QUERIES).max(1)
}

/// The median of the query points' distances, as [`median_spacing`] takes it.
pub fn median_of(mut d: Vec<f32>) -> Option<f32> {
    if d.is_empty() {
        return None;
    }
    let mid = d.len() / 2;
    let (_, m, _) = d.select_nth_unstable_by(mid, f32::total_cmp);
    Some(*m).filter(|m| *m > 0.0 && m.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spacing_of_a_regular_grid() {
        for h in [1e-6f32, 1e-3, 1.0, 1e4] {
            let pts: Vec<Vec3> = (0..40 * 40)
                .map(|i| Vec3::new((i % 40) as f32, (i / 40) as f32, 0.0) * h)
                .collect();
            let g = knn_grid(&pts, 8).unwrap();
            let s = median_spacing(&pts, &g).unwrap();
            assert!((s / h - 1.0).abs() < 1e-3, "{s} vs {h}");
        }
    }

    /// Reading the k-nearest lists gives the spacing the queries give: with duplicates, with
    /// points whose whole list is duplicates (the query's fallback), at several k.
    #[test]
    fn spacing_from_lists_equals_the_queries() {
        let mut pts: Vec<Vec3> = (0..3000)
            .map(|i| {
                let t = i as f32 * 0.618_034;
                Vec3::new(t.fract(), (t * 7.3).fract(), (t * 1.7).sin()) * 3.0
            })
            .collect();
        // Every point twice: each list starts with a duplicate at distance zero.
        pts.extend_from_within(..);
        // A point repeated more often than any list holds.
        pts.extend(std::iter::repeat_n(Vec3::new(9.0, 9.0, 9.0), 40));
        pts.push(Vec3::new(9.5, 9.0, 9.0));
        for k in [1, 4, 11] {
            let grid = knn_grid(&pts, k + 1).unwrap();
            let neighbours = grid.knn_all(k);
            let lists = KnnLists {
                neighbours: &neighbours,
                k,
            };
            assert_eq!(
                median_spacing_from_lists(&grid, lists),
                median_spacing(&pts, &grid),
                "k {k}"
            );
            // Every sampled point, not only the median: the nearest positive distance.
            let (sorted, order) = (grid.sorted_positions(), grid.order());
            for (j, &i) in order.iter().enumerate() {
                let from_list = neighbours[j * k..(j + 1) * k]
                    .iter()
                    .take_while(|&&q| q != u32::MAX)
                    .map(|&q| (sorted[q as usize] - pts[i as usize]).length_squared())
                    .find(|&d2| d2 > 0.0);
                if let Some(d2) = from_list {
                    assert_eq!(Some(d2.sqrt()), nearest_positive(&grid, pts[i as usize]));
                }
            }
        }
        let same = vec![Vec3::ONE; 100];
        let grid = knn_grid(&same, 5).unwrap();
        let neighbours = grid.knn_all(4);
        let lists = KnnLists {
            neighbours: &neighbours,
            k: 4,
        };
        assert_eq!(median_spacing_from_lists(&grid, lists), None);
    }

    #[test]
    fn duplicates_and_single_points() {
        let same = vec![Vec3::ONE; 1000];
        let g = knn_grid(&same, 8).unwrap();
        assert_eq!(median_spacing(&same, &g), None);
        let mut dup: Vec<Vec3> = (0..100).map(|i| Vec3::new(i as f32, 0.0, 0.0)).collect();
        dup.extend(dup.clone());
        let g = knn_grid(&dup, 8).unwrap();
        assert_eq!(median_spacing(&dup, &g), Some(1.0));
    }
}
