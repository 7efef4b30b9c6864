//! A level-of-detail pyramid over a point set, for queries with a large radius.
//!
//! A scene-scale radius holds thousands of points per query; scanning them all is what the
//! horizon estimator must not do. The pyramid answers "every occluder within r" approximately,
//! with a bounded number of candidates per query:
//!
//! - the **near field**, distances below `near_radius`, is the points themselves (exact);
//! - **level l** holds one representative per occupied cell of size `c_l = c_0 2^-l`, where
//!   `c_0` is the cell whose shell just covers the radius (or the whole scene, from the
//!   bounding-box diagonal): a point near the cell's weighted centroid, with a strength. It answers the shell `inner_l <= d < outer_l` with
//!   `outer_l = RATIO c_l`, so a representative never subtends more than about `1 / RATIO`
//!   radians beyond the shell's inner edge; shells overlap by the half-diagonal of a cell so
//!   that no surface falls between them (a maximum, as the horizon takes, does not mind that a
//!   surface is seen twice).
//!
//! Each level costs about the same per query (on a surface, `pi RATIO^2` representatives), and
//! the number of levels grows with `log2(r / near_radius)`.
//!
//! **Continuity.** The estimate must not jump when the points move by a rounding error (a
//! change of frame, a jitter far below the spacing), so nothing here is decided by a hard
//! threshold where a contribution is not already zero:
//!
//! - the lattice comes from the radius, the diagonal and the bounding box, which move with the points by
//!   their own rounding, not from the measured spacing (which moves by a relative 1e-5 and,
//!   times the scene's extent, slid a lattice anchored far away by a good part of a spacing);
//! - a point's membership of a cell is weighted, falling to zero on the cell's faces
//!   ([`CELL_FADE`]), and the representative is a soft nearest member of the weighted
//!   centroid, so a point crossing a face changes nothing;
//! - a level enters with a presence weight ([`LevelPlan::lambda`]) that is zero where the
//!   level count changes, and each tier's shell has ramps at both edges ([`Band`]), as has
//!   the radius ([`RadiusFade`]).

use std::ops::Range;

use fearless_simd::prelude::*;
use fearless_simd::{f32x8, mask32x8, Simd};
use glam::{DVec3, Vec3};
use rayon::prelude::*;

use crate::index::{Grid, GridError, GridFrame};

mod part;
pub use part::{SceneLattice, SceneReps, SCENE_CELL_BYTES};

/// Shell radius in cells of its level (see the module documentation).
pub const RATIO: f32 = 3.0;
/// A near cell's centre to its farthest corner, in near cells (sqrt 3, with a margin).
const NEAR_CELL_REACH: f32 = 0.87 * 2.0 + 0.01;
/// The radius fades out over `r (1 -+ RADIUS_FADE / 2)`: an occluder crossing the radius
/// fades instead of vanishing.
pub const RADIUS_FADE: f32 = 0.02;
/// Near neighbours fade in between these multiples of the spacing: duplicates and near
/// duplicates, whose direction a rounding error turns anywhere, never count.
const NEAR_IN: (f32, f32) = (0.5, 0.75);
/// Every tier fades out over the last tenth of its outer radius, where the next tier counts
/// fully.
const OUT_FROM: f32 = 0.9;
/// A level fades in over this fraction of its cell beyond its inner edge.
const LEVEL_IN: f32 = 0.25;
/// A level's presence fades in over this fraction of the distance that decides it.
const LEVEL_FADE: f32 = 0.05;
/// The finest level is the last whose shell reaches this many near radii.
const FINEST_OUTER: f32 = 1.5;
/// A point's weight in its cell falls to zero over this fraction of the cell at each face.
pub const CELL_FADE: f32 = 0.1;
/// The lattice's anchor lies this many coarsest cells below the points' minimum: a third, so
/// that no level's faces fall on the bounding box's faces (where a flat floor would lie on
/// them, with no weight).
const ANCHOR_OFFSET: f32 = 1.0 / 3.0;
/// Levels finer than the diagonal over this count are not built (a lattice of more cells per
/// axis than a grid's key holds; only a scene of outliers millions of spacings apart needs it).
const FINEST_PER_DIAGONAL: f32 = (1u32 << 20) as f32;

/// Where a tier counts: its weight ramps up linearly in `d^2` from `lo2` (0) over `1 / k_in`
/// and down to `hi2` (0) over `1 / k_out`; [`Band::weight`] is the smaller ramp (above 1 in
/// the middle, the callers clamp).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Band {
    pub lo2: f32,
    pub k_in: f32,
    pub hi2: f32,
    pub k_out: f32,
}

impl Band {
    /// Zero below `inner`, full from `full_from` to `full_to`, zero from `outer` (distances of
    /// a scene, whose extent keeps their squares in f32's range).
    fn new(inner: f32, full_from: f32, full_to: f32, outer: f32) -> Band {
        let (lo2, hi2) = (inner * inner, outer * outer);
        Band {
            lo2,
            k_in: ramp_slope(full_from * full_from - lo2),
            hi2,
            k_out: ramp_slope(hi2 - full_to * full_to),
        }
    }
}

/// The slope of a ramp over `width` (in squared distance): 1 / width, never infinite or NaN
/// (a zero width is the narrowest ramp f32 can hold; an infinite one has slope 0).
fn ramp_slope(width: f32) -> f32 {
    if width.is_nan() {
        return 0.0;
    }
    1.0 / width.max(f32::MIN_POSITIVE)
}

/// The radius's fade: weight `(hi2 - d^2) k`, clamped, and the distance beyond which nothing
/// counts (`reach`, what the tiers are cut at). For an infinite radius, `hi2` is infinite and
/// `k` is 1, so the weight is infinite (clamped to 1), never NaN.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RadiusFade {
    pub reach: f32,
    pub hi2: f32,
    pub k: f32,
}

impl RadiusFade {
    pub fn of(radius: f32) -> RadiusFade {
        let (lo, hi) = (
            radius * (1.0 - RADIUS_FADE / 2.0),
            radius * (1.0 + RADIUS_FADE / 2.0),
        );
        if !(hi * hi).is_finite() {
            // An infinite radius, or one whose square f32 cannot hold: no fade (weight
            // (inf - d2) * 1 = inf, clamped to 1), cut at the radius itself.
            return RadiusFade {
                reach: hi,
                hi2: f32::INFINITY,
                k: 1.0,
            };
        }
        RadiusFade {
            reach: hi,
            hi2: hi * hi,
            k: ramp_slope(hi * hi - lo * lo),
        }
    }
}

/// The weight of a candidate at squared distance `d2` in `band`, with strength `a`, within the
/// radius: the scalar form the kernels compute lane by lane, in the same order.
#[inline(always)]
pub fn tier_weight(band: &Band, fade: &RadiusFade, d2: f32, a: f32) -> f32 {
    ((d2 - band.lo2) * band.k_in)
        .min((band.hi2 - d2) * band.k_out)
        .min((fade.hi2 - d2) * fade.k)
        .min(1.0)
        * a
}

/// One level of representatives.
#[derive(Debug, Clone)]
pub struct Level {
    /// The representatives, in a grid whose cell is `outer` so a 3x3x3 query covers the shell.
    pub reps: Grid,
    /// Their coordinates and strengths in the grid's order.
    pub columns: Columns,
    pub inner: f32,
    pub outer: f32,
    pub band: Band,
}

/// The points (near field) and the levels of representatives above them.
#[derive(Debug, Clone)]
pub struct Pyramid {
    /// The input points, in a grid whose cell is `near_radius`.
    pub near: Grid,
    /// Their coordinates in the grid's order (strength 1).
    pub near_columns: Columns,
    pub near_radius: f32,
    pub near_band: Band,
    pub levels: Vec<Level>,
}

/// What one level is to be: its cell, shell and presence.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LevelPlan {
    cell: f32,
    inner: f32,
    outer: f32,
    /// In [0, 1]: how much the level is needed (it multiplies every representative's strength).
    /// It is 0 where the level would appear or vanish (where its shell stops reaching past
    /// the near field), so the level count never jumps.
    lambda: f32,
}

/// The coarsest level's cell: the level whose shell just covers `reach` with its fade-out
/// beyond it (the densest representatives that still reach the radius), or the whole scene
/// (`1.01 diag`) when that is nearer. Both move with the points by their rounding only.
fn top_cell(diag: f32, reach: f32) -> f32 {
    (reach / OUT_FROM).min(1.01 * diag) / RATIO
}

/// The levels for a scene of diagonal `diag`, a near field of `near` and tiers cut at `reach`,
/// finest first: cells halving from [`top_cell`] while a level's shell reaches past the near
/// field.
fn level_plans(diag: f32, near: f32, reach: f32) -> Vec<LevelPlan> {
    let finest = diag / FINEST_PER_DIAGONAL;
    // Coarsest first: (cell, outer, presence).
    let mut all: Vec<(f32, f32, f32)> = Vec::new();
    let mut cell = top_cell(diag, reach);
    // Ends: the cell halves each time, and `finest` is positive (the diagonal is at least the
    // spacing).
    let first = near * FINEST_OUTER;
    while RATIO * cell > first && cell >= finest {
        let outer = RATIO * cell;
        all.push((
            cell,
            outer,
            ((outer - first) / (LEVEL_FADE * first)).clamp(0.0, 1.0),
        ));
        cell *= 0.5;
    }
    all.reverse();
    let mut plans = Vec::new();
    for (i, &(cell, outer, lambda)) in all.iter().enumerate() {
        // Covered below: the near field, and as much of the finer level's shell as is present.
        let covered = match i.checked_sub(1).map(|f| all[f]) {
            Some((_, finer_outer, finer_lambda)) => {
                near + finer_lambda * (finer_outer - near).max(0.0)
            }
            None => near,
        };
        plans.push(LevelPlan {
            cell,
            inner: (covered - 0.87 * cell).max(0.0),
            outer,
            lambda,
        });
    }
    plans
}

/// The near field's radius (and its grid's cell): `2 RATIO` spacings, or less where the
/// radius is shorter.
fn near_radius(spacing: f32, radius: f32) -> Result<f32, GridError> {
    if !(spacing > 0.0 && spacing.is_finite()) {
        return Err(GridError::BadCell(spacing));
    }
    Ok((RATIO * 2.0 * spacing).min(RadiusFade::of(radius).reach / OUT_FROM))
}

/// The near field's tier: duplicates (below half a spacing) fade in, the outer tenth fades out.
fn near_band(spacing: f32, near_radius: f32) -> Band {
    Band::new(
        NEAR_IN.0 * spacing,
        NEAR_IN.1 * spacing,
        OUT_FROM * near_radius,
        near_radius,
    )
}

impl Pyramid {
    /// Builds the levels that cover `radius` (or the whole extent, for `radius = inf`).
    /// `spacing` is the points' spacing (the median nearest-neighbour distance): the near field
    /// is `2 RATIO` spacings, and neighbours closer than half a spacing are duplicates.
    pub fn build(points: &[Vec3], spacing: f32, radius: f32) -> Result<Pyramid, GridError> {
        let near_radius = near_radius(spacing, radius)?;
        let near = Grid::build(points, near_radius)?;
        Pyramid::over_near(near, near_radius, spacing, radius)
    }

    /// [`Pyramid::build`] from points the caller gives up: they are freed as soon as the near
    /// grid holds them (in cell order), so that a bake does not hold them twice while the
    /// levels are built and the estimate runs; [`Pyramid::into_points`] gives them back.
    pub fn build_owned(points: Vec<Vec3>, spacing: f32, radius: f32) -> Result<Pyramid, GridError> {
        let near_radius = near_radius(spacing, radius)?;
        let near = Grid::build(&points, near_radius)?;
        drop(points);
        Pyramid::over_near(near, near_radius, spacing, radius)
    }

    /// The points, in the order they were given (the same values, bit for bit). The levels
    /// are freed first.
    pub fn into_points(self) -> Vec<Vec3> {
        let Pyramid {
            near,
            near_columns,
            levels,
            ..
        } = self;
        drop((near_columns, levels));
        near.into_points()
    }

    /// The levels over the near field's grid (of cell `near_radius`, [`near_radius`]).
    fn over_near(
        near: Grid,
        near_radius: f32,
        spacing: f32,
        radius: f32,
    ) -> Result<Pyramid, GridError> {
        let reach = RadiusFade::of(radius).reach;
        let points = near.sorted_positions();
        let (min, max) = crate::geometry::bounds(points).ok_or(GridError::Empty)?;
        let diag = (max - min).length().max(spacing);
        let near_band = near_band(spacing, near_radius);
        let plans = level_plans(diag, near_radius, reach);
        let anchor = min - Vec3::splat(ANCHOR_OFFSET * top_cell(diag, reach));
        let built = match plans.first() {
            Some(finest) => {
                let frame = GridFrame::anchored(points, anchor, finest.cell)?;
                represent(points, near.order(), frame, &plans, spacing, |_, _| true)?
            }
            None => Vec::new(),
        };
        let levels = levels_of(&plans, built, near_radius)?;
        Ok(Pyramid {
            near_columns: Columns::of(near.sorted_positions()),
            near,
            near_radius,
            near_band,
            levels,
        })
    }

    /// Calls `f(offset, d2, weight)` for every occluder candidate of `p` within `radius` with a
    /// positive weight ([`tier_weight`]): near points and the representatives of each level's
    /// shell. The per-point reference of what the gathering hands the kernel.
    #[inline]
    pub fn for_each_candidate(&self, p: Vec3, radius: f32, mut f: impl FnMut(Vec3, f32, f32)) {
        let fade = RadiusFade::of(radius);
        let near = self.near_radius.min(fade.reach);
        let pts = self.near.sorted_positions();
        self.near.for_each_within(p, near, |j, d2| {
            let w = tier_weight(&self.near_band, &fade, d2, 1.0);
            if w > 0.0 {
                f(pts[j] - p, d2, w)
            }
        });
        for level in &self.levels {
            if level.inner >= fade.reach {
                break;
            }
            let outer = level.outer.min(fade.reach);
            let reps = level.reps.sorted_positions();
            level.reps.for_each_within(p, outer, |j, d2| {
                let w = tier_weight(&level.band, &fade, d2, level.columns.weight(j));
                if w > 0.0 {
                    f(reps[j] - p, d2, w)
                }
            });
        }
    }
}

/// The levels of `plans` from their representatives (`built`, one entry per plan), each in a
/// grid whose cell also covers a near cell's extent, so that one 3x3x3 block around a near
/// cell's centre holds the shell of every point in that near cell. A level without a
/// representative (finer than the lattice allows, or whose cells all weigh nothing) is left out.
fn levels_of(
    plans: &[LevelPlan],
    built: Vec<Reps>,
    near_radius: f32,
) -> Result<Vec<Level>, GridError> {
    let mut levels = Vec::with_capacity(built.len());
    for (plan, (reps, strengths)) in plans.iter().zip(built) {
        if reps.is_empty() {
            continue;
        }
        let grid = Grid::build(&reps, plan.outer + NEAR_CELL_REACH * near_radius)?;
        let w: Vec<f32> = grid
            .order()
            .iter()
            .map(|&i| strengths[i as usize])
            .collect();
        let in_to = plan.inner + LEVEL_IN * plan.cell;
        levels.push(Level {
            columns: Columns::of_weighted(grid.sorted_positions(), &w),
            reps: grid,
            inner: plan.inner,
            outer: plan.outer,
            band: Band::new(plan.inner, in_to, OUT_FROM * plan.outer, plan.outer),
        });
    }
    Ok(levels)
}

/// A level's representatives and their strengths.
pub type Reps = (Vec<Vec3>, Vec<f32>);

/// Each level's representatives and strengths, from the points: one grid over the points at
/// the finest level's cell, whose cells nest in every coarser level's (the same anchor, cells
/// halving), so each level's cell is a group of the finest grid's cells. Every level is made
/// from the points themselves, so a level depends on nothing but the points and its own cell:
/// no level changes when a finer one appears or fades.
///
/// `input[j]` is the input index of `points[j]`: each cell's members are summed in input
/// order, so that the representatives do not depend on the order the points come in (the
/// near grid's, here) down to the last bit of the f64 sums.
fn represent(
    points: &[Vec3],
    input: &[u32],
    frame: GridFrame,
    plans: &[LevelPlan],
    spacing: f32,
    keep: impl Fn(u32, [i64; 3]) -> bool + Sync,
) -> Result<Vec<Reps>, GridError> {
    let mut grid = Grid::build_in(points, frame)?;
    grid.sort_within_cells(|j| input[j as usize]);
    let sorted = grid.sorted_positions();
    let points_of = |c: usize, out: &mut dyn FnMut(Vec3)| {
        for &q in &sorted[grid.cell_points(c)] {
            out(q);
        }
    };
    Ok(plans
        .iter()
        .map(|plan| {
            // Cells halve exactly (powers of two of the top cell), so a level's cell
            // coordinates are the finest's shifted. (Only a frame whose cell had to grow past
            // the finest level's, for a scene of outliers millions of spacings apart, makes the
            // ratio less than 1 or not a power of two: those levels are left out.)
            let Some(shift) = level_shift(plan, &frame) else {
                return (Vec::new(), Vec::new());
            };
            let tau = spacing.max(plan.cell / 12.0);
            soft_representatives(&grid, shift, tau, |c| keep(shift, c), points_of)
                .into_iter()
                .filter(|(_, w)| *w > 0.0)
                .map(|(q, w)| (q, w.min(1.0) * plan.lambda))
                .unzip()
        })
        .collect())
}

/// One soft representative per occupied cell of a level (the finest grid's cells grouped by
/// their coordinates shifted by `shift`), from the points that `members(c, out)` hands for
/// each finest cell `c`: the soft nearest point to the cell's face-weighted centroid, and the
/// weight the points carry (0 for a cell without weight), in the order of the level's cells.
///
/// A real surface point (nearly), not the centroid itself: the centroid of a curved patch lies
/// off the surface, on the concave side, where it would stand in front of a viewer inside the
/// curve and add occlusion that is not there.
///
/// Continuous in the points: a point's weight `b` is the product over the axes of a ramp that
/// is zero on the cell's faces ([`CELL_FADE`]); the representative is
/// `sum k_j q_j / sum k_j` with `k_j = b_j exp(-|q_j - m|^2 / tau^2)` (m the weighted
/// centroid); the carried weight is `sum b_j`. A cell whose members all lie on its faces has
/// no weight and no representative.
fn soft_representatives(
    grid: &Grid,
    shift: u32,
    tau: f32,
    keep: impl Fn([i64; 3]) -> bool + Sync,
    members: impl Fn(usize, &mut dyn FnMut(Vec3)) + Sync,
) -> Vec<(Vec3, f32)> {
    let frame = grid.frame();
    let inv_cell = frame.inv_cell / (1u64 << shift) as f32;
    let coarse = |c: usize| grid.cell_coords(c).map(|x| x >> shift);
    // The finest cells by the level's cell key (for shift 0, each cell its own group, in the
    // grid's order already).
    let mut cells: Vec<(u64, u32)> = (0..grid.cell_count())
        .into_par_iter()
        .map(|c| {
            let [x, y, z] = coarse(c);
            ((z as u64) << 42 | (y as u64) << 21 | x as u64, c as u32)
        })
        .collect();
    if shift > 0 {
        cells.par_sort_unstable();
    }
    let starts: Vec<usize> = (0..cells.len())
        .filter(|&i| i == 0 || cells[i].0 != cells[i - 1].0)
        .chain([cells.len()])
        .collect();
    let inv_tau2 = 1.0 / (tau as f64 * tau as f64);
    starts
        .par_windows(2)
        .map_init(Vec::new, |weighted: &mut Vec<(Vec3, f64)>, w| {
            let group = &cells[w[0]..w[1]];
            let coords = coarse(group[0].1 as usize);
            if !keep(coords) {
                return (Vec3::ZERO, 0.0);
            }
            let face = |q: Vec3| face_weight(q, frame.min, inv_cell, coords);
            weighted.clear();
            for &(_, c) in group {
                members(c as usize, &mut |q| {
                    let b = face(q);
                    if b > 0.0 {
                        weighted.push((q, b));
                    }
                });
            }
            soft_nearest(weighted, inv_tau2).map_or((Vec3::ZERO, 0.0), |(q, w)| (q, w as f32))
        })
        .collect()
}

/// A point's weight in the level cell at `coords` (of size `1 / inv_cell`, counted from
/// `min`): the product over the axes of a ramp that is zero on the cell's faces
/// ([`CELL_FADE`]).
#[inline]
fn face_weight(q: Vec3, min: Vec3, inv_cell: f32, coords: [i64; 3]) -> f64 {
    let corner = coords.map(|x| x as f32);
    let u = (q - min) * inv_cell;
    let ramp = |u: f32, lo: f32| {
        let t = (u - lo).clamp(0.0, 1.0);
        (t.min(1.0 - t) * (1.0 / CELL_FADE)).clamp(0.0, 1.0) as f64
    };
    ramp(u.x, corner[0]) * ramp(u.y, corner[1]) * ramp(u.z, corner[2])
}

/// How many halvings the finest lattice's cell is below `plan`'s: cells halve exactly
/// (powers of two of the top cell), so a level's cell coordinates are the finest's shifted.
/// `None` where the frame's cell had to grow past the finest level's (a scene of outliers
/// millions of spacings apart): the ratio is then below 1 or not a power of two, and the
/// level is left out.
fn level_shift(plan: &LevelPlan, frame: &GridFrame) -> Option<u32> {
    let ratio = plan.cell / frame.cell;
    let shift = ratio.log2().round() as u32;
    (ratio >= 1.0 && (1u64 << shift) as f32 == ratio).then_some(shift)
}

/// The soft nearest of `weighted` members to their weighted centroid (see
/// [`soft_representatives`]), and their total weight; `None` without weight.
fn soft_nearest(weighted: &[(Vec3, f64)], inv_tau2: f64) -> Option<(Vec3, f64)> {
    let (weight, sum) = weighted
        .iter()
        .fold((0.0f64, DVec3::ZERO), |(w, s), &(q, b)| {
            (w + b, s + q.as_dvec3() * b)
        });
    if weight <= 0.0 {
        return None;
    }
    let m = sum / weight;
    let d2 = |q: Vec3| (q.as_dvec3() - m).length_squared();
    // The nearest member's distance, for range only (it cancels in the ratio).
    let nearest = weighted
        .iter()
        .map(|&(q, _)| d2(q))
        .fold(f64::INFINITY, f64::min);
    let (total, pos) = weighted
        .iter()
        .fold((0.0f64, DVec3::ZERO), |(t, p), &(q, b)| {
            let k = b * (-(d2(q) - nearest) * inv_tau2).exp();
            (t + k, p + q.as_dvec3() * k)
        });
    (total > 0.0).then(|| ((pos / total).as_vec3(), weight))
}

/// Coordinates of points, one array per axis (what the 8-lane tests load), and a weight per
/// point (a representative's strength; absent for the near field, whose points weigh 1), with
/// [`LANES`] slots of slack beyond the length: a run's last chunk is loaded whole (and
/// masked), and a chunk's kept lanes are appended by writing all of its lanes (branch-free)
/// and advancing the length over the kept ones only.
#[derive(Debug, Clone)]
pub struct Columns {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    /// Empty when every weight is 1.
    w: Vec<f32>,
    len: usize,
}

impl Default for Columns {
    fn default() -> Columns {
        Columns {
            x: vec![0.0; LANES],
            y: vec![0.0; LANES],
            z: vec![0.0; LANES],
            w: vec![0.0; LANES],
            len: 0,
        }
    }
}

impl Columns {
    /// Points of weight 1 (no weight column).
    fn of(points: &[Vec3]) -> Columns {
        let padded = |axis: fn(&Vec3) -> f32| {
            let mut v = Vec::with_capacity(points.len() + LANES);
            v.extend(points.iter().map(axis));
            v.resize(points.len() + LANES, 0.0);
            v
        };
        Columns {
            x: padded(|p| p.x),
            y: padded(|p| p.y),
            z: padded(|p| p.z),
            w: Vec::new(),
            len: points.len(),
        }
    }

    /// Points with a weight each.
    fn of_weighted(points: &[Vec3], weights: &[f32]) -> Columns {
        let mut columns = Columns::of(points);
        columns.w = Vec::with_capacity(points.len() + LANES);
        columns.w.extend_from_slice(weights);
        columns.w.resize(points.len() + LANES, 0.0);
        columns
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// The weight of point `i` (1 without a weight column).
    pub fn weight(&self, i: usize) -> f32 {
        self.w.get(i).copied().unwrap_or(1.0)
    }

    /// Lanes `i..i + LANES` of each axis (`i <= len`; lanes past the length hold anything).
    #[inline(always)]
    pub fn lanes<S: Simd>(&self, simd: S, i: usize) -> (f32x8<S>, f32x8<S>, f32x8<S>) {
        (
            f32x8::from_slice(simd, &self.x[i..i + LANES]),
            f32x8::from_slice(simd, &self.y[i..i + LANES]),
            f32x8::from_slice(simd, &self.z[i..i + LANES]),
        )
    }

    /// [`Columns::lanes`] and the weights' lanes.
    #[inline(always)]
    pub fn lanes4<S: Simd>(&self, simd: S, i: usize) -> Lanes4<S> {
        let (x, y, z) = self.lanes(simd, i);
        let w = if self.w.is_empty() {
            f32x8::splat(simd, 1.0)
        } else {
            f32x8::from_slice(simd, &self.w[i..i + LANES])
        };
        (x, y, z, w)
    }

    /// Appends the lanes of `(x, y, z, w)` whose bit is set in `mask`, in lane order.
    #[inline(always)]
    pub fn push_masked<S: Simd>(&mut self, simd: S, (x, y, z, w): Lanes4<S>, mask: u32) {
        if mask == 0 {
            return;
        }
        let need = self.len + 2 * LANES;
        if self.x.len() < need || self.w.len() < need {
            let grown = need.max(2 * self.x.len());
            for v in [&mut self.x, &mut self.y, &mut self.z, &mut self.w] {
                v.resize(grown, 0.0);
            }
        }
        let at = self.len;
        if has_fast_compress(simd) {
            // One packing per axis puts the set lanes low (zeros above); all LANES slots
            // are stored and the length advances over the set ones.
            let keep = mask32x8::from_bitmask(simd, u64::from(mask));
            x.compress(keep).store_slice(&mut self.x[at..at + LANES]);
            y.compress(keep).store_slice(&mut self.y[at..at + LANES]);
            z.compress(keep).store_slice(&mut self.z[at..at + LANES]);
            w.compress(keep).store_slice(&mut self.w[at..at + LANES]);
            self.len += mask.count_ones() as usize;
            return;
        }
        // Each lane is written to the next free slot, in lane order, and the length advances
        // over the set lanes only: an unset lane is overwritten by the next lane (or lies past
        // the length).
        let (x, y, z, w) = (x.to_array(), y.to_array(), z.to_array(), w.to_array());
        let (dx, dy, dz, dw) = (
            &mut self.x[at..at + LANES],
            &mut self.y[at..at + LANES],
            &mut self.z[at..at + LANES],
            &mut self.w[at..at + LANES],
        );
        let mut n = 0usize;
        for k in 0..LANES {
            // n <= k < LANES: the mask only spares the bounds check.
            dx[n & (LANES - 1)] = x[k];
            dy[n & (LANES - 1)] = y[k];
            dz[n & (LANES - 1)] = z[k];
            dw[n & (LANES - 1)] = w[k];
            n += ((mask >> k) & 1) as usize;
        }
        self.len += n;
    }
}

/// Four columns' lanes: x, y, z and the weight.
pub type Lanes4<S> = (f32x8<S>, f32x8<S>, f32x8<S>, f32x8<S>);

/// `v` in every lane (a function, not a closure, so that it always inlines into the kernel
/// that holds the target features).
#[inline(always)]
pub fn splat<S: Simd>(simd: S, v: f32) -> f32x8<S> {
    f32x8::splat(simd, v)
}

/// Each coordinate of `v` in every lane of its vector.
#[inline(always)]
pub fn splat3<S: Simd>(simd: S, v: Vec3) -> (f32x8<S>, f32x8<S>, f32x8<S>) {
    (splat(simd, v.x), splat(simd, v.y), splat(simd, v.z))
}

/// Whether `simd` packs the set lanes of a vector in one instruction or two (a permutation
/// from a table on AVX2, `vcompressps` on AVX-512). Below that, fearless_simd's compress goes
/// through bytes and the scalar loop is faster: horizon at 300 000 points took 217-222 ms
/// with compress against 171-176 ms with the loop at SSE4.2, and 430-458 against 178-193 ms at
/// SSE2 (measured on AVX2 hardware with the level forced). `level()` of a level's token is
/// a constant, so the branch folds away in each compiled kernel.
#[inline(always)]
fn has_fast_compress<S: Simd>(simd: S) -> bool {
    #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
    {
        matches!(
            simd.level(),
            fearless_simd::Level::Avx2(_) | fearless_simd::Level::Avx512(_)
        )
    }
    #[cfg(not(any(target_arch = "x86", target_arch = "x86_64")))]
    {
        let _ = simd;
        false
    }
}

/// The mask of the first `n` lanes (all of them when `n >= LANES`).
#[inline(always)]
pub fn first_lanes(n: usize) -> u32 {
    if n >= LANES {
        (1 << LANES) - 1
    } else {
        (1 << n) - 1
    }
}

/// Candidates are tested this many at a time (`fearless_simd::f32x8`, at the best SIMD level
/// the CPU has): a chunk's tests form one bit mask, and the chunk's lanes are appended whole
/// with the length advancing over the set bits only ([`Columns::push_masked`]), so the test
/// loops have no branch per candidate.
pub const LANES: usize = 8;

/// A run of [`Candidates`] of one tier (the near field, or one level's shell), which count
/// for a point with the weight of the tier's [`Band`] at their distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shell {
    pub start: usize,
    pub end: usize,
    pub band: Band,
}

/// Where the tangent planes of one near cell's points face: every point's unit normal lies
/// within the angle whose cosine and sine are `cos` and `sin` of `axis`, and every point
/// lies at most `lift` below the plane through the cell's centre with that point's normal
/// (`lift = max -n_p . (p - centre)`). A candidate at offset `v` from the centre is then at
/// most `|v| cos(max(0, angle(axis, v) - angle))` + `lift` above any point's tangent plane:
/// when that is not positive, no point of the cell takes it.
#[derive(Debug, Clone, Copy)]
struct NormalCone {
    axis: Vec3,
    cos: f32,
    sin: f32,
    lift: f32,
}

impl NormalCone {
    /// The cone of the points `cell` (around `centre`) with unit `normals`; `None` when they
    /// spread over a right angle or more (a crease or a tip: nothing is below every plane).
    fn of(cell: &[Vec3], normals: &[Vec3], centre: Vec3) -> Option<Self> {
        let axis = normals
            .iter()
            .fold(Vec3::ZERO, |a, n| a + *n)
            .try_normalize()?;
        let min_cos = normals.iter().map(|n| n.dot(axis)).fold(1.0f32, f32::min);
        // Widened a little against the rounding of the normals and of the bound.
        let angle = min_cos.clamp(-1.0, 1.0).acos() + 1e-4;
        if angle >= std::f32::consts::FRAC_PI_2 {
            return None;
        }
        let lift = cell
            .iter()
            .zip(normals)
            .map(|(p, n)| -n.dot(*p - centre))
            .fold(f32::NEG_INFINITY, f32::max);
        Some(NormalCone {
            axis,
            cos: angle.cos(),
            sin: angle.sin(),
            lift,
        })
    }
}

/// A near cell of the gathered group: its index, centroid and radius (the farthest its points
/// lie from the centroid).
#[derive(Debug, Clone, Copy)]
struct GroupCell {
    cell: usize,
    centre: Vec3,
    rho: f32,
}

/// Occluder candidates shared by the points of one near cell of `pyramid`, as arrays
/// (structure of arrays, so the per-point loop streams them), in runs of one shell each.
/// One per task: [`Candidates::gather`] refills it cell after cell.
#[derive(Debug, Clone)]
pub struct Candidates<'p> {
    pyramid: &'p Pyramid,
    /// The points' unit normals, in input order.
    normals: &'p [Vec3],
    columns: Columns,
    shells: Vec<Shell>,
    /// Per level, the representatives that some point of the current group of near cells can
    /// take by distance ([`Candidates::gather_group`]), in the level's grid order.
    group_levels: Vec<Columns>,
    /// The near cells of that group, each with its centroid and the farthest its points lie
    /// from it (what [`Candidates::gather`] filters around).
    group: Vec<GroupCell>,
    /// The unit normals of the cell being gathered.
    cell_normals: Vec<Vec3>,
}

impl<'p> Candidates<'p> {
    /// Candidates of `pyramid`'s points, whose unit `normals` (in input order) decide which
    /// candidates lie below every tangent plane of a cell.
    pub fn new(pyramid: &'p Pyramid, normals: &'p [Vec3]) -> Candidates<'p> {
        Candidates {
            pyramid,
            normals,
            columns: Columns::default(),
            shells: Vec::new(),
            group_levels: vec![Columns::default(); pyramid.levels.len()],
            group: Vec::new(),
            cell_normals: Vec::new(),
        }
    }

    fn clear(&mut self) {
        self.columns.clear();
        self.shells.clear();
    }

    /// Appends the points `run` of `from` whose squared distance to `centre` lies in
    /// `[keep_lo2, keep_hi2)` and that lie above the tangent plane of some point of the cell
    /// (see [`NormalCone`]; `centre` and `rho` are the cell's centroid and radius).
    #[inline(always)]
    fn extend_filtered<S: Simd>(
        simd: S,
        out: &mut Columns,
        from: &Columns,
        run: Range<usize>,
        (centre, rho): (Vec3, f32),
        (keep_lo2, keep_hi2): (f32, f32),
        cone: &NormalCone,
    ) {
        let (cx, cy, cz) = splat3(simd, centre);
        let (ax, ay, az) = splat3(simd, cone.axis);
        let (lo2, hi2) = (splat(simd, keep_lo2), splat(simd, keep_hi2));
        let (cos, lift) = (splat(simd, cone.cos), splat(simd, cone.lift));
        let sin2 = splat(simd, cone.sin * cone.sin);
        let zero = splat(simd, 0.0);
        // The bound and the points' own test round differently: keep what lies within a
        // relative 1e-5 of the plane, relative to the farthest a kept candidate can be.
        let slack = splat(simd, 1e-5 * (keep_hi2.max(0.0).sqrt() + rho) + 1e-30);
        for i in run.clone().step_by(LANES) {
            let (x, y, z, w) = from.lanes4(simd, i);
            let (dx, dy, dz) = (x - cx, y - cy, z - cz);
            // As Vec3::length_squared, term for term.
            let d2 = dx * dx + dy * dy + dz * dz;
            let a = dx * ax + dy * ay + dz * az;
            // Above some point's plane when a cos + b sin + lift > -slack, with
            // b = |v| sin(angle(axis, v)) = sqrt(d2 - a^2): that is b sin > r, compared
            // squared where r >= 0 (no square root).
            let r = -(a * cos + lift + slack);
            let above =
                a.simd_gt(zero) | r.simd_lt(zero) | ((d2 - a * a).max(zero) * sin2).simd_gt(r * r);
            let mask = (d2.simd_ge(lo2) & d2.simd_lt(hi2) & above).to_bitmask() as u32
                & first_lanes(run.end - i);
            out.push_masked(simd, (x, y, z, w), mask);
        }
    }

    /// Closes the run of candidates appended since the last shell as one shell of `band`.
    fn close_shell(&mut self, band: Band) {
        let start = self.shells.last().map_or(0, |s| s.end);
        let end = self.columns.len();
        if end > start {
            self.shells.push(Shell { start, end, band });
        }
    }

    /// How many candidates (in all shells).
    pub fn len(&self) -> usize {
        self.shells.last().map_or(0, |s| s.end)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The runs of one shell each, in order.
    pub fn shells(&self) -> &[Shell] {
        &self.shells
    }

    /// The coordinates, shell after shell.
    pub fn columns(&self) -> &Columns {
        &self.columns
    }

    /// Fills this with the candidates of every point of the near cell at `slot` of the cells
    /// last given to [`Candidates::gather_group`] (within `reach`, [`RadiusFade::reach`]): the
    /// grid lookups are done
    /// once per cell instead of once per point. The group's lists hold the levels'
    /// representatives this filters (the near field is looked up here), and the group has the
    /// cell's centroid and radius.
    ///
    /// Only candidates that some point of the cell can take are kept: with `centre` the
    /// cell's centroid and `rho` the distance from it to its farthest point, a point's
    /// distance to a candidate lies within `rho` of the centre's (triangle inequality), so a
    /// candidate whose centre distance is outside `[inner - rho, outer + rho)` is outside every
    /// point's shell. The boxes of the coarse levels are much larger than their shells, so
    /// this drops most of what the group's lists hold, and the per-point loop (which
    /// keeps its own exact shell test) gets the same answer from far fewer candidates. In the
    /// same pass, the candidates below every point's tangent plane are dropped too (a bound
    /// from the cone of the cell's normals, [`NormalCone`]): about half of the rest on a
    /// smooth surface.
    #[inline(always)]
    pub fn gather<S: Simd>(&mut self, simd: S, slot: usize, reach: f32) {
        self.clear();
        let GroupCell {
            cell: c,
            centre,
            rho,
        } = self.group[slot];
        let pyr = self.pyramid;
        let near = pyr.near_radius.min(reach);
        let pts = pyr.near.sorted_positions();
        let cell = &pts[pyr.near.cell_points(c)];
        // Rounding slack of the filter, relative to the distances compared.
        let slack = |d: f32| d * (1.0 + 1e-5) + 1e-30;
        let keep_hi = slack(near + rho);
        let order = &pyr.near.order()[pyr.near.cell_points(c)];
        let normals = self.normals;
        // Without a cone (normals over a right angle apart) every candidate passes the plane
        // test: an axis of zero and a lift of one make the bound 1. The cone is of the unit
        // normals: a point's plane test (e > 0) does not depend on its normal's length, so
        // a caller's unnormalised normals cannot make the bound drop what the point takes.
        self.cell_normals.clear();
        self.cell_normals.extend(
            order
                .iter()
                .map(|&i| normals[i as usize].normalize_or_zero()),
        );
        let cone = NormalCone::of(cell, &self.cell_normals, centre).unwrap_or(NormalCone {
            axis: Vec3::ZERO,
            cos: 0.0,
            sin: 0.0,
            lift: 1.0,
        });
        for run in pyr.near.neighbour_runs(c).iter() {
            Self::extend_filtered(
                simd,
                &mut self.columns,
                &pyr.near_columns,
                run.clone(),
                (centre, rho),
                (-1.0, keep_hi * keep_hi),
                &cone,
            );
        }
        self.close_shell(pyr.near_band);
        for (l, level) in pyr.levels.iter().enumerate() {
            if level.inner >= reach {
                break;
            }
            let outer = level.outer.min(reach);
            let (keep_lo, keep_hi) = level_keep(level, outer, rho);
            // From the group's list: every representative some point of the group can take by
            // distance, so scanning it here keeps what scanning the level's grid would.
            let from = &self.group_levels[l];
            Self::extend_filtered(
                simd,
                &mut self.columns,
                from,
                0..from.len(),
                (centre, rho),
                (keep_lo * keep_lo, keep_hi * keep_hi),
                &cone,
            );
            self.close_shell(level.band);
        }
    }
}

/// The distances from a near cell's centroid at which a representative of `level` (shell cut
/// at `outer`) can lie in the shell of a point of the cell, `rho` being the farthest the
/// cell's points lie from its centroid: the shell widened by `rho` (triangle inequality), with
/// a margin for rounding.
fn level_keep(level: &Level, outer: f32, rho: f32) -> (f32, f32) {
    (
        ((level.inner - rho) * (1.0 - 1e-5)).max(0.0),
        (outer + rho) * (1.0 + 1e-5) + 1e-30,
    )
}

impl Candidates<'_> {
    /// Per level, the representatives that some point of near cells `cells` can take by
    /// distance, for [`Candidates::gather`] of each of them to filter: the level's grid is
    /// scanned once per group instead of once per cell (neighbouring cells mostly need the
    /// same representatives).
    ///
    /// Exact: with `g` the group's centre and `d_c` the distance from it to cell `c`'s
    /// centroid, a representative that cell `c` keeps lies within `[lo_c, hi_c)` of that
    /// centroid (`level_keep`), so within `[lo_c - d_c, hi_c + d_c)` of `g`; the group keeps
    /// the union of those ranges (widened for rounding), in the level's grid order, which is
    /// the order a cell's own scan of the grid would give.
    #[inline(always)]
    pub fn gather_group<S: Simd>(&mut self, simd: S, cells: &[usize], reach: f32) {
        let pyr = self.pyramid;
        let pts = pyr.near.sorted_positions();
        // Per cell: centroid and the farthest its points lie from it.
        self.group.clear();
        self.group.extend(cells.iter().map(|&c| {
            let centre = pyr.cell_centroid(c);
            let rho = pts[pyr.near.cell_points(c)]
                .iter()
                .map(|p| (*p - centre).length())
                .fold(0.0f32, f32::max);
            GroupCell {
                cell: c,
                centre,
                rho,
            }
        }));
        let spans = &self.group;
        let g = spans.iter().fold(Vec3::ZERO, |a, s| a + s.centre) / spans.len().max(1) as f32;
        for (l, level) in pyr.levels.iter().enumerate() {
            let list = &mut self.group_levels[l];
            list.clear();
            if level.inner >= reach {
                continue;
            }
            let outer = level.outer.min(reach);
            let (mut lo, mut hi) = (f32::INFINITY, 0.0f32);
            for span in spans {
                let d = (span.centre - g).length();
                let (keep_lo, keep_hi) = level_keep(level, outer, span.rho);
                lo = lo.min(keep_lo - d);
                hi = hi.max(keep_hi + d);
            }
            // Margins relative to the largest distance compared, so that rounding never drops
            // what a cell keeps, however small the lower bound.
            let margin = 1e-4 * hi + 1e-30;
            let (lo, hi) = ((lo - margin).max(0.0), hi + margin);
            let (lo2, hi2) = (splat(simd, lo * lo), splat(simd, hi * hi));
            let (gx, gy, gz) = splat3(simd, g);
            let grid = &level.reps;
            let reach = Vec3::splat(hi);
            let (box_lo, box_hi) = (grid.cell_of(g - reach), grid.cell_of(g + reach));
            // Always inlined, as every closure that holds vector operations: compiled
            // apart, it would lose the kernel's target features.
            grid.for_each_run_in_box(
                box_lo,
                box_hi,
                #[inline(always)]
                |run| {
                    for i in run.clone().step_by(LANES) {
                        let (x, y, z, w) = level.columns.lanes4(simd, i);
                        let (dx, dy, dz) = (x - gx, y - gy, z - gz);
                        let d2 = dx * dx + dy * dy + dz * dz;
                        let mask = (d2.simd_ge(lo2) & d2.simd_lt(hi2)).to_bitmask() as u32
                            & first_lanes(run.end - i);
                        list.push_masked(simd, (x, y, z, w), mask);
                    }
                },
            );
        }
    }
}

impl Pyramid {
    /// The centroid of near cell `c`'s points: the centre of the gathering's distance filters
    /// for the cell, and of the levels' blocks the GPU driver looks up for it.
    pub fn cell_centroid(&self, c: usize) -> Vec3 {
        let cell = &self.near.sorted_positions()[self.near.cell_points(c)];
        cell.iter().fold(Vec3::ZERO, |a, p| a + *p) / cell.len().max(1) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every point within the radius is near some candidate of at least half weight: no
    /// surface is lost between shells (or in their ramps), whatever the radius.
    #[test]
    fn candidates_cover_every_point_within_the_radius() {
        let spacing = 0.01;
        let pts: Vec<Vec3> = (0..120 * 120)
            .map(|i| Vec3::new((i % 120) as f32, 0.0, (i / 120) as f32) * spacing)
            .collect();
        for radius in [0.03f32, 0.2, 0.7, f32::INFINITY] {
            let pyr = Pyramid::build(&pts, spacing, radius).unwrap();
            let p = Vec3::new(0.3, 0.0, 0.41);
            let mut cands = Vec::new();
            pyr.for_each_candidate(p, radius, |v, _, w| {
                if w >= 0.45 {
                    cands.push(p + v)
                }
            });
            for q in &pts {
                let d = (*q - p).length();
                if d >= radius || d < spacing {
                    continue;
                }
                // A candidate within a cell of the level that answers distance d.
                let tol = (d / RATIO * 1.8).max(spacing);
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

    /// Each point's bits, to compare points bit for bit.
    fn bits(v: &[Vec3]) -> Vec<[u32; 3]> {
        v.iter().map(|p| p.to_array().map(f32::to_bits)).collect()
    }

    /// The levels made over the near grid's order of the points are those made over the
    /// input order, bit for bit: each cell's members are summed in input order either way.
    /// (Another order changes the f64 sums' last bits, and so an f32 representative only
    /// rarely: `sorting_within_cells_keeps_the_cells` checks the order itself.)
    #[test]
    fn levels_do_not_depend_on_the_order_the_points_come_in() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // Around the origin, where sums of coordinates cancel and their rounding shows most.
        let pts: Vec<Vec3> = (0..30_000)
            .map(|_| {
                let (u, v): (f32, f32) = (rng.random(), rng.random());
                Vec3::new(u * 2.0 - 1.0, (u * 7.0).sin() * 0.2, v * 2.0 - 1.0)
            })
            .collect();
        let (spacing, radius) = (0.01, 0.6);
        let near = Grid::build(&pts, near_radius(spacing, radius).unwrap()).unwrap();
        let (min, max) = crate::geometry::bounds(&pts).unwrap();
        let diag = (max - min).length();
        let reach = RadiusFade::of(radius).reach;
        let plans = level_plans(diag, near.cell_size(), reach);
        let anchor = min - Vec3::splat(ANCHOR_OFFSET * top_cell(diag, reach));
        let identity: Vec<u32> = (0..pts.len() as u32).collect();
        let frame = GridFrame::anchored(&pts, anchor, plans[0].cell).unwrap();
        let all = |_, _| true;
        let by_input = represent(&pts, &identity, frame, &plans, spacing, all).unwrap();
        let by_near = represent(
            near.sorted_positions(),
            near.order(),
            frame,
            &plans,
            spacing,
            all,
        )
        .unwrap();
        assert!(by_input.iter().any(|(reps, _)| !reps.is_empty()));
        let level_bits = |levels: &[Reps]| {
            levels
                .iter()
                .map(|(q, w)| (bits(q), w.iter().map(|x| x.to_bits()).collect::<Vec<_>>()))
                .collect::<Vec<_>>()
        };
        assert!(level_bits(&by_input) == level_bits(&by_near));
    }

    /// A pyramid built from points it is given (and frees) is the one built from borrowed
    /// points, level for level and bit for bit, and gives the points back in their order.
    #[test]
    fn a_pyramid_of_owned_points_is_the_same_and_gives_them_back() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let pts: Vec<Vec3> = (0..20_000)
            .map(|_| {
                let (u, v): (f32, f32) = (rng.random(), rng.random());
                Vec3::new(u * 4.0, (u * 9.0).sin() * 0.3 + v * 0.01, v * 4.0)
            })
            .collect();
        for radius in [0.5, f32::INFINITY] {
            let borrowed = Pyramid::build(&pts, 0.02, radius).unwrap();
            let owned = Pyramid::build_owned(pts.clone(), 0.02, radius).unwrap();
            assert!(!owned.levels.is_empty());
            assert_eq!(owned.levels.len(), borrowed.levels.len());
            for (a, b) in owned.levels.iter().zip(&borrowed.levels) {
                assert!(bits(a.reps.sorted_positions()) == bits(b.reps.sorted_positions()));
                let weights = |l: &Level| {
                    (0..l.columns.len())
                        .map(|i| l.columns.weight(i).to_bits())
                        .collect::<Vec<_>>()
                };
                assert_eq!(weights(a), weights(b));
                assert_eq!((a.inner, a.outer), (b.inner, b.outer));
            }
            assert!(bits(&owned.into_points()) == bits(&pts));
        }
    }

    /// The radius's fade is a number in [0, 1] at any distance, for any radius f32 holds
    /// (its square may not fit), and for an infinite one.
    #[test]
    fn the_radius_fade_never_gives_nan() {
        let band = Band::new(0.0, 1e-3, 1e30, 3e30);
        for radius in [
            1e-30f32,
            1.0,
            1.84e19,
            1.9e19,
            1e30,
            f32::MAX,
            f32::INFINITY,
        ] {
            let fade = RadiusFade::of(radius);
            for d2 in [0.0f32, 1e-6, 1.0, 3.3e38, f32::MAX] {
                let w = tier_weight(&band, &fade, d2, 1.0);
                assert!(!w.is_nan() && w <= 1.0, "r {radius}, d2 {d2}: {w}");
            }
        }
    }

    /// The levels' presences and shells are continuous in the diagonal, the near field and
    /// the radius: where the level count changes, the level that appears has no weight.
    #[test]
    fn level_plans_change_continuously() {
        let near = 0.06;
        for reach in [0.2f32, 0.5, 1.3, f32::INFINITY] {
            let mut diag = 0.5f32;
            while diag < 50.0 {
                let a = level_plans(diag, near, reach);
                let b = level_plans(diag * (1.0 + 1e-6), near, reach);
                let weight = |plans: &[LevelPlan], cell: f32| {
                    plans
                        .iter()
                        .find(|p| (p.cell / cell - 1.0).abs() < 1e-3)
                        .map_or(0.0, |p| p.lambda)
                };
                for p in a.iter().chain(&b) {
                    let (wa, wb) = (weight(&a, p.cell), weight(&b, p.cell));
                    assert!(
                        (wa - wb).abs() < 1e-3,
                        "diag {diag}, reach {reach}: a level of cell {} weighs {wa} then {wb}",
                        p.cell
                    );
                }
                // Some level always covers what lies past the near field, up to the reach.
                if reach > near {
                    let top = a.iter().map(|p| p.outer).fold(near, f32::max);
                    assert!(top >= reach.min(diag), "diag {diag}, reach {reach}: {a:?}");
                }
                diag *= 1.07;
            }
        }
    }
}
