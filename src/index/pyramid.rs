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

/// Occluder candidates shared by the points of one near cell, as arrays (structure of
/// arrays, so the per-point loop streams them): a candidate counts for a point only when its
/// squared distance lies in `[lo2, hi2)`.
#[derive(Debug, Default, Clone)]
pub struct Candidates {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    lo2: Vec<f32>,
    hi2: Vec<f32>,
    len: usize,
}

impl Candidates {
    fn clear(&mut self) {
        self.len = 0;
    }

    /// Appends the points of `qs` whose squared distance to `centre` lies in
    /// `[keep_lo2, keep_hi2)`, each with the shell `[lo2, hi2)`. Branch-free: every point is
    /// written, and the length only advances over the kept ones.
    fn extend_filtered(
        &mut self,
        qs: &[Vec3],
        centre: Vec3,
        (keep_lo2, keep_hi2): (f32, f32),
        (lo2, hi2): (f32, f32),
    ) {
        let need = self.len + qs.len();
        if self.x.len() < need {
            for v in [
                &mut self.x,
                &mut self.y,
                &mut self.z,
                &mut self.lo2,
                &mut self.hi2,
            ] {
                v.resize(need, 0.0);
            }
        }
        let mut n = self.len;
        for q in qs {
            let d2 = (*q - centre).length_squared();
            self.x[n] = q.x;
            self.y[n] = q.y;
            self.z[n] = q.z;
            self.lo2[n] = lo2;
            self.hi2[n] = hi2;
            n += ((d2 >= keep_lo2) & (d2 < keep_hi2)) as usize;
        }
        self.len = n;
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The arrays: x, y, z, lo2, hi2.
    #[allow(clippy::type_complexity)]
    pub fn arrays(&self) -> (&[f32], &[f32], &[f32], &[f32], &[f32]) {
        let n = self.len;
        (
            &self.x[..n],
            &self.y[..n],
            &self.z[..n],
            &self.lo2[..n],
            &self.hi2[..n],
        )
    }
}

impl Pyramid {
    /// The centroid of near cell `c`'s points: where the gathering for the cell looks up the
    /// levels' blocks (the GPU driver too, so that both take the same blocks).
    pub fn cell_centroid(&self, c: usize) -> Vec3 {
        let cell = &self.near.sorted_positions()[self.near.cell_points(c)];
        cell.iter().fold(Vec3::ZERO, |a, p| a + *p) / cell.len().max(1) as f32
    }

    /// Fills `out` with the candidates of every point of near cell `c` (within `radius`):
    /// the grid lookups are done once per cell instead of once per point.
    ///
    /// Only candidates that some point of the cell can take are kept: with `centre` the
    /// cell's centroid and `rho` the distance from it to its farthest point, a point's
    /// distance to a candidate lies within `rho` of the centre's (triangle inequality), so a
    /// candidate whose centre distance is outside `[inner - rho, outer + rho)` is outside every
    /// point's shell. The 3x3x3 blocks of the coarse levels are much larger than their
    /// shells, so this drops most of what the blocks hold, and the per-point loop (which
    /// keeps its own exact shell test) gets the same answer from far fewer candidates.
    pub fn candidates_of_cell(&self, c: usize, radius: f32, out: &mut Candidates) {
        out.clear();
        let near = self.near_radius.min(radius);
        let pts = self.near.sorted_positions();
        let cell = &pts[self.near.cell_points(c)];
        let centre = self.cell_centroid(c);
        let rho = cell
            .iter()
            .map(|p| (*p - centre).length())
            .fold(0.0f32, f32::max);
        // Rounding slack of the filter, relative to the distances compared.
        let slack = |d: f32| d * (1.0 + 1e-5) + 1e-30;
        let keep_hi = slack(near + rho);
        for run in self.near.neighbour_runs(c).iter() {
            out.extend_filtered(
                &pts[run.clone()],
                centre,
                (-1.0, keep_hi * keep_hi),
                (-1.0, near * near),
            );
        }
        for level in &self.levels {
            if level.inner >= radius {
                break;
            }
            let outer = level.outer.min(radius);
            let keep_lo = ((level.inner - rho) * (1.0 - 1e-5)).max(0.0);
            let keep_hi = slack(outer + rho);
            let reps = level.reps.sorted_positions();
            for run in level.reps.neighbour_runs_of_point(centre).iter() {
                out.extend_filtered(
                    &reps[run.clone()],
                    centre,
                    (keep_lo * keep_lo, keep_hi * keep_hi),
                    (level.inner * level.inner, outer * outer),
                );
            }
        }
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
