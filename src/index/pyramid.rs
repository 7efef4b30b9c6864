//! A level-of-detail pyramid over a point set, for queries with a large radius.
//!
//! A scene-scale radius holds thousands of points per query; scanning them all is what the
//! horizon estimator must not do. The pyramid answers "every occluder within r" approximately,
//! with a bounded number of candidates per query:
//!
//! - the **near field**, distances below `near_radius`, is the points themselves (exact);
//! - **level l >= 1** holds one representative per occupied cell of size `c_l = c_0 2^l`: the
//!   centroid of the points in it. It answers the shell `inner_l <= d < outer_l` with
//!   `outer_l = RATIO c_l`, so a representative never subtends more than about `1 / RATIO`
//!   radians beyond the shell's inner edge; shells overlap by the half-diagonal of a cell so
//!   that no surface falls between them (a maximum, as the horizon takes, does not mind that a
//!   surface is seen twice).
//!
//! Each level costs about the same per query (on a surface, `pi RATIO^2` representatives), and
//! the number of levels grows with `log2(r / near_radius)`.

use glam::Vec3;
use rayon::prelude::*;
use wide::f32x8;

use crate::index::grid::{NeighbourRuns, RunCursor};
use crate::index::{Grid, GridError};

/// Shell radius in cells of its level (see the module documentation).
pub const RATIO: f32 = 3.0;
/// A near cell's centre to its farthest corner, in near cells (sqrt 3, with a margin).
const NEAR_CELL_REACH: f32 = 0.87 * 2.0 + 0.01;
/// Most levels; a radius beyond `near_radius 2^MAX_LEVELS` is capped by the scene's extent.
const MAX_LEVELS: usize = 24;

/// One level of representatives.
#[derive(Debug, Clone)]
pub struct Level {
    /// The representatives, in a grid whose cell is `outer` so a 3x3x3 query covers the shell.
    pub reps: Grid,
    pub inner: f32,
    pub outer: f32,
}

/// The points (near field) and the levels of representatives above them.
#[derive(Debug, Clone)]
pub struct Pyramid {
    /// The input points, in a grid whose cell is `near_radius`.
    pub near: Grid,
    pub near_radius: f32,
    pub levels: Vec<Level>,
}

impl Pyramid {
    /// Builds levels until they cover `radius` (or the whole extent, for `radius = inf`).
    /// `base_cell` is the finest cell (about the point spacing).
    pub fn build(points: &[Vec3], base_cell: f32, radius: f32) -> Result<Pyramid, GridError> {
        if !(base_cell > 0.0 && base_cell.is_finite()) {
            return Err(GridError::BadCell(base_cell));
        }
        let diag = crate::geometry::diagonal(points).max(base_cell);
        let reach = radius.min(diag * 1.01);
        let near_radius = (RATIO * 2.0 * base_cell).min(reach.max(base_cell));
        let near = Grid::build(points, near_radius)?;
        let mut levels = Vec::new();
        // The first level's shell starts where the near field ends.
        let mut cell = near_radius * 2.0 / RATIO;
        let mut covered = near_radius;
        // Representatives of the level below: (position, weight).
        let mut reps: Vec<(Vec3, f32)> = points.iter().map(|p| (*p, 1.0)).collect();
        while covered < reach && levels.len() < MAX_LEVELS {
            reps = coarsen(&reps, cell)?;
            let outer = RATIO * cell;
            let inner = (covered - 0.87 * cell).max(0.0);
            let positions: Vec<Vec3> = reps.iter().map(|r| r.0).collect();
            levels.push(Level {
                // The cell also covers a near cell's extent, so that one 3x3x3 block around
                // a near cell's centre holds the shell of every point in that near cell.
                reps: Grid::build(&positions, outer + NEAR_CELL_REACH * near_radius)?,
                inner,
                outer,
            });
            covered = outer;
            cell *= 2.0;
        }
        Ok(Pyramid {
            near,
            near_radius,
            levels,
        })
    }

    /// Calls `f(offset, d2)` for every occluder candidate of `p` within `radius`: near points
    /// (the point itself and coincident points included, with `d2 = 0`) and the
    /// representatives of each level's shell.
    #[inline]
    pub fn for_each_candidate(&self, p: Vec3, radius: f32, mut f: impl FnMut(Vec3, f32)) {
        let near = self.near_radius.min(radius);
        let pts = self.near.sorted_positions();
        self.near
            .for_each_within(p, near, |j, d2| f(pts[j] - p, d2));
        for level in &self.levels {
            if level.inner >= radius {
                break;
            }
            let outer = level.outer.min(radius);
            let inner2 = level.inner * level.inner;
            let reps = level.reps.sorted_positions();
            level.reps.for_each_within(p, outer, |j, d2| {
                if d2 >= inner2 {
                    f(reps[j] - p, d2)
                }
            });
        }
    }
}

/// Candidates are tested this many at a time: a chunk's tests form one bit mask, and only
/// the set bits are copied out (a fifth of what a block holds, or less), so the test loop has
/// no branch and no store per candidate.
pub const LANES: usize = 8;

/// Calls `f(i)` for each set bit `i` of `mask`, lowest first.
#[inline(always)]
pub fn for_each_bit(mut mask: u32, mut f: impl FnMut(usize)) {
    while mask != 0 {
        f(mask.trailing_zeros() as usize);
        mask &= mask - 1;
    }
}

/// A run of [`Candidates`] that count for a point only at squared distances in `[lo2, hi2)`:
/// the near field, or one level's shell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shell {
    pub start: usize,
    pub end: usize,
    pub lo2: f32,
    pub hi2: f32,
}

/// Occluder candidates shared by the points of one near cell of `pyramid`, as arrays
/// (structure of arrays, so the per-point loop streams them), in runs of one shell each.
/// One per task: [`Candidates::gather`] refills it cell after cell.
#[derive(Debug, Clone)]
pub struct Candidates<'p> {
    pyramid: &'p Pyramid,
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    shells: Vec<Shell>,
    /// Per level, the block last looked up (the cell of the centre, and its runs): cells
    /// come in grid order, and consecutive near cells mostly fall in one coarse cell, so
    /// this saves most of the nine row searches per level.
    blocks: Vec<Option<([i64; 3], NeighbourRuns)>>,
    /// The near grid's row searches gallop on from the last cell's (cells in ascending
    /// order; reset when a cell comes before the last one).
    sweep: RunCursor,
    last_cell: usize,
}

impl<'p> Candidates<'p> {
    pub fn new(pyramid: &'p Pyramid) -> Candidates<'p> {
        Candidates {
            pyramid,
            x: Vec::new(),
            y: Vec::new(),
            z: Vec::new(),
            shells: Vec::new(),
            blocks: vec![None; pyramid.levels.len()],
            sweep: RunCursor::default(),
            last_cell: 0,
        }
    }

    fn clear(&mut self) {
        self.x.clear();
        self.y.clear();
        self.z.clear();
        self.shells.clear();
    }

    /// Appends the points of `qs` whose squared distance to `centre` lies in
    /// `[keep_lo2, keep_hi2)`.
    #[inline(always)]
    fn extend_filtered(&mut self, qs: &[Vec3], centre: Vec3, (keep_lo2, keep_hi2): (f32, f32)) {
        let (cx, cy, cz) = (
            f32x8::splat(centre.x),
            f32x8::splat(centre.y),
            f32x8::splat(centre.z),
        );
        let (lo2, hi2) = (f32x8::splat(keep_lo2), f32x8::splat(keep_hi2));
        let (chunks, rest) = qs.as_chunks::<LANES>();
        for chunk in chunks {
            let x = f32x8::new(std::array::from_fn(|i| chunk[i].x)) - cx;
            let y = f32x8::new(std::array::from_fn(|i| chunk[i].y)) - cy;
            let z = f32x8::new(std::array::from_fn(|i| chunk[i].z)) - cz;
            // As Vec3::length_squared, term for term.
            let d2 = x * x + y * y + z * z;
            let mask = (d2.simd_ge(lo2) & d2.simd_lt(hi2)).to_bitmask();
            for_each_bit(mask, |i| self.push(chunk[i]));
        }
        for q in rest {
            let d2 = (*q - centre).length_squared();
            if (d2 >= keep_lo2) & (d2 < keep_hi2) {
                self.push(*q);
            }
        }
    }

    #[inline(always)]
    fn push(&mut self, q: Vec3) {
        self.x.push(q.x);
        self.y.push(q.y);
        self.z.push(q.z);
    }

    /// Closes the run of candidates appended since the last shell as one shell.
    fn close_shell(&mut self, lo2: f32, hi2: f32) {
        let start = self.shells.last().map_or(0, |s| s.end);
        let end = self.x.len();
        if end > start {
            self.shells.push(Shell {
                start,
                end,
                lo2,
                hi2,
            });
        }
    }

    pub fn len(&self) -> usize {
        self.x.len()
    }

    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// The runs of one shell each, in order.
    pub fn shells(&self) -> &[Shell] {
        &self.shells
    }

    pub fn arrays(&self) -> (&[f32], &[f32], &[f32]) {
        (&self.x, &self.y, &self.z)
    }

    /// Fills this with the candidates of every point of near cell `c` (within `radius`):
    /// the grid lookups are done once per cell instead of once per point.
    ///
    /// Only candidates that some point of the cell can take are kept: with `centre` the
    /// cell's centroid and `rho` the distance from it to its farthest point, a point's
    /// distance to a candidate lies within `rho` of the centre's (triangle inequality), so a
    /// candidate whose centre distance is outside `[inner - rho, outer + rho)` is outside every
    /// point's shell. The 3x3x3 blocks of the coarse levels are much larger than their
    /// shells, so this drops most of what the blocks hold, and the per-point loop (which
    /// keeps its own exact shell test) gets the same answer from far fewer candidates.
    #[inline(always)]
    pub fn gather(&mut self, c: usize, radius: f32) {
        self.clear();
        let pyr = self.pyramid;
        let near = pyr.near_radius.min(radius);
        let pts = pyr.near.sorted_positions();
        let cell = &pts[pyr.near.cell_points(c)];
        let centre = pyr.cell_centroid(c);
        let rho = cell
            .iter()
            .map(|p| (*p - centre).length())
            .fold(0.0f32, f32::max);
        // Rounding slack of the filter, relative to the distances compared.
        let slack = |d: f32| d * (1.0 + 1e-5) + 1e-30;
        let keep_hi = slack(near + rho);
        if c < self.last_cell {
            self.sweep = RunCursor::default();
        }
        self.last_cell = c;
        for run in pyr.near.neighbour_runs_sweep(c, &mut self.sweep).iter() {
            self.extend_filtered(&pts[run.clone()], centre, (-1.0, keep_hi * keep_hi));
        }
        self.close_shell(-1.0, near * near);
        for (l, level) in pyr.levels.iter().enumerate() {
            if level.inner >= radius {
                break;
            }
            let at = level.reps.cell_of(centre);
            let block = &mut self.blocks[l];
            let runs = match block {
                Some((cached, runs)) if *cached == at => runs.clone(),
                _ => block
                    .insert((at, level.reps.neighbour_runs_around(at)))
                    .1
                    .clone(),
            };
            let outer = level.outer.min(radius);
            let keep_lo = ((level.inner - rho) * (1.0 - 1e-5)).max(0.0);
            let keep_hi = slack(outer + rho);
            let reps = level.reps.sorted_positions();
            for run in runs.iter() {
                self.extend_filtered(
                    &reps[run.clone()],
                    centre,
                    (keep_lo * keep_lo, keep_hi * keep_hi),
                );
            }
            self.close_shell(level.inner * level.inner, outer * outer);
        }
    }
}

impl Pyramid {
    /// The centroid of near cell `c`'s points: where the gathering for the cell looks up the
    /// levels' blocks (the GPU driver too, so that both take the same blocks).
    pub fn cell_centroid(&self, c: usize) -> Vec3 {
        let cell = &self.near.sorted_positions()[self.near.cell_points(c)];
        cell.iter().fold(Vec3::ZERO, |a, p| a + *p) / cell.len().max(1) as f32
    }
}

/// One representative per occupied cell of size `cell`: the member nearest the cell's weighted
/// centroid, carrying the cell's weight. A real surface point, not the centroid itself: the
/// centroid of a curved patch lies off the surface, on the concave side, where it would stand
/// in front of a viewer inside the curve and add occlusion that is not there.
fn coarsen(reps: &[(Vec3, f32)], cell: f32) -> Result<Vec<(Vec3, f32)>, GridError> {
    let positions: Vec<Vec3> = reps.iter().map(|r| r.0).collect();
    let grid = Grid::build(&positions, cell)?;
    let order = grid.order();
    Ok((0..grid.cell_count())
        .into_par_iter()
        .map(|c| {
            let mut sum = glam::DVec3::ZERO;
            let mut w = 0.0f64;
            for j in grid.cell_points(c) {
                let (p, wj) = reps[order[j] as usize];
                sum += p.as_dvec3() * wj as f64;
                w += wj as f64;
            }
            let centroid = (sum / w).as_vec3();
            let nearest = grid
                .cell_points(c)
                .map(|j| reps[order[j] as usize].0)
                .min_by(|a, b| {
                    (*a - centroid)
                        .length_squared()
                        .total_cmp(&(*b - centroid).length_squared())
                })
                .unwrap_or(centroid);
            (nearest, w as f32)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every point within the radius is near some candidate: no surface is lost between
    /// shells, whatever the radius.
    #[test]
    fn candidates_cover_every_point_within_the_radius() {
        let pts: Vec<Vec3> = (0..120 * 120)
            .map(|i| Vec3::new((i % 120) as f32, 0.0, (i / 120) as f32) * 0.01)
            .collect();
        for radius in [0.03f32, 0.2, 0.7, f32::INFINITY] {
            let pyr = Pyramid::build(&pts, 0.01, radius).unwrap();
            let p = Vec3::new(0.3, 0.0, 0.41);
            let mut cands = Vec::new();
            pyr.for_each_candidate(p, radius, |v, _| cands.push(p + v));
            for q in &pts {
                let d = (*q - p).length();
                if d >= radius {
                    continue;
                }
                // A candidate within a cell of the level that answers distance d.
                let tol = (d / RATIO * 1.8).max(1e-6);
                let best = cands
                    .iter()
                    .map(|c| (*c - *q).length())
                    .fold(f32::INFINITY, f32::min);
                assert!(
                    best <= tol,
                    "r {radius}: {q} at {d}: nearest candidate {best}"
                );
            }
            // Bounded work: far fewer candidates than points in range.
            let in_range = pts.iter().filter(|q| (**q - p).length() < radius).count();
            if in_range > 5000 {
                assert!(cands.len() * 5 < in_range, "{} of {in_range}", cands.len());
            }
        }
    }
}
