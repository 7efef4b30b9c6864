//! The median nearest-neighbour spacing: the unit in which neighbourhood radii are given, so
//! that no default depends on the unit of length.

use glam::Vec3;
use rayon::prelude::*;

use crate::index::{Grid, GridError};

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
    let diag = super::diagonal(points);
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
    let stride = points.len().div_ceil(MAX_QUERIES).max(1);
    let mut d: Vec<f32> = (0..points.len())
        .into_par_iter()
        .step_by(stride)
        .filter_map(|i| {
            let mut out = Vec::with_capacity(1);
            grid.knn(points[i], 1, 0.0, &mut out);
            out.first().map(|(d2, _)| d2.sqrt())
        })
        .collect();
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
