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
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub z: Vec<f32>,
    pub lo2: Vec<f32>,
    pub hi2: Vec<f32>,
}

impl Candidates {
    fn clear(&mut self) {
        self.x.clear();
        self.y.clear();
        self.z.clear();
        self.lo2.clear();
        self.hi2.clear();
    }

    fn push(&mut self, p: Vec3, lo2: f32, hi2: f32) {
        self.x.push(p.x);
        self.y.push(p.y);
        self.z.push(p.z);
        self.lo2.push(lo2);
        self.hi2.push(hi2);
    }

    pub fn len(&self) -> usize {
        self.x.len()
    }

    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
}

impl Pyramid {
    /// Fills `out` with the candidates of every point of near cell `c` (within `radius`):
    /// the grid lookups are done once per cell instead of once per point.
    pub fn candidates_of_cell(&self, c: usize, radius: f32, out: &mut Candidates) {
        out.clear();
        let near = self.near_radius.min(radius);
        let pts = self.near.sorted_positions();
        for run in self.near.neighbour_runs(c).iter() {
            for &q in &pts[run.clone()] {
                out.push(q, -1.0, near * near);
            }
        }
        let cell = self.near.cell_points(c);
        let centre =
            pts[cell.clone()].iter().fold(Vec3::ZERO, |a, p| a + *p) / cell.len().max(1) as f32;
        for level in &self.levels {
            if level.inner >= radius {
                break;
            }
            let outer = level.outer.min(radius);
            let (lo2, hi2) = (level.inner * level.inner, outer * outer);
            let reps = level.reps.sorted_positions();
            for run in level.reps.neighbour_runs_of_point(centre).iter() {
                for &q in &reps[run.clone()] {
                    out.push(q, lo2, hi2);
                }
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
