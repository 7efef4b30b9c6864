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

use std::ops::Range;

use fearless_simd::prelude::*;
use fearless_simd::{f32x8, mask32x8, Simd};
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
    /// Their coordinates in the grid's order.
    pub columns: Columns,
    pub inner: f32,
    pub outer: f32,
}

/// The points (near field) and the levels of representatives above them.
#[derive(Debug, Clone)]
pub struct Pyramid {
    /// The input points, in a grid whose cell is `near_radius`.
    pub near: Grid,
    /// Their coordinates in the grid's order.
    pub near_columns: Columns,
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
        // Representatives of the level below (positions, weights): the points themselves,
        // of weight 1, below the first level.
        let ones = vec![1.0f32; points.len()];
        let mut reps: (Vec<Vec3>, Vec<f32>) = (Vec::new(), Vec::new());
        while covered < reach && levels.len() < MAX_LEVELS {
            let below = if levels.is_empty() {
                (points, ones.as_slice())
            } else {
                (reps.0.as_slice(), reps.1.as_slice())
            };
            reps = coarsen(below, cell)?;
            let outer = RATIO * cell;
            let inner = (covered - 0.87 * cell).max(0.0);
            // The cell also covers a near cell's extent, so that one 3x3x3 block around a
            // near cell's centre holds the shell of every point in that near cell.
            let grid = Grid::build(&reps.0, outer + NEAR_CELL_REACH * near_radius)?;
            levels.push(Level {
                columns: Columns::of(grid.sorted_positions()),
                reps: grid,
                inner,
                outer,
            });
            covered = outer;
            cell *= 2.0;
        }
        Ok(Pyramid {
            near_columns: Columns::of(near.sorted_positions()),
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

/// Coordinates of points, one array per axis (what the 8-lane tests load), with
/// [`LANES`] slots of slack beyond the length: a run's last chunk is loaded whole (and
/// masked), and a chunk's kept lanes are appended by writing all of its lanes (branch-free)
/// and advancing the length over the kept ones only.
#[derive(Debug, Clone)]
pub struct Columns {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    len: usize,
}

impl Default for Columns {
    fn default() -> Columns {
        Columns {
            x: vec![0.0; LANES],
            y: vec![0.0; LANES],
            z: vec![0.0; LANES],
            len: 0,
        }
    }
}

impl Columns {
    fn of(points: &[Vec3]) -> Columns {
        let padded = |axis: fn(&Vec3) -> f32| {
            let mut v: Vec<f32> = points.iter().map(axis).collect();
            v.resize(points.len() + LANES, 0.0);
            v
        };
        Columns {
            x: padded(|p| p.x),
            y: padded(|p| p.y),
            z: padded(|p| p.z),
            len: points.len(),
        }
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

    /// Lanes `i..i + LANES` of each axis (`i <= len`; lanes past the length hold anything).
    #[inline(always)]
    pub fn lanes<S: Simd>(&self, simd: S, i: usize) -> (f32x8<S>, f32x8<S>, f32x8<S>) {
        (
            f32x8::from_slice(simd, &self.x[i..i + LANES]),
            f32x8::from_slice(simd, &self.y[i..i + LANES]),
            f32x8::from_slice(simd, &self.z[i..i + LANES]),
        )
    }

    /// Appends the lanes of `(x, y, z)` whose bit is set in `mask`, in lane order.
    #[inline(always)]
    pub fn push_masked<S: Simd>(
        &mut self,
        simd: S,
        (x, y, z): (f32x8<S>, f32x8<S>, f32x8<S>),
        mask: u32,
    ) {
        if mask == 0 {
            return;
        }
        let need = self.len + 2 * LANES;
        if self.x.len() < need {
            let grown = need.max(2 * self.x.len());
            for v in [&mut self.x, &mut self.y, &mut self.z] {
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
            self.len += mask.count_ones() as usize;
            return;
        }
        // Each lane is written to the next free slot, in lane order, and the length advances
        // over the set lanes only: an unset lane is overwritten by the next lane (or lies past
        // the length).
        let (x, y, z) = (x.to_array(), y.to_array(), z.to_array());
        let (dx, dy, dz) = (
            &mut self.x[at..at + LANES],
            &mut self.y[at..at + LANES],
            &mut self.z[at..at + LANES],
        );
        let mut n = 0usize;
        for k in 0..LANES {
            // n <= k < LANES: the mask only spares the bounds check.
            dx[n & (LANES - 1)] = x[k];
            dy[n & (LANES - 1)] = y[k];
            dz[n & (LANES - 1)] = z[k];
            n += ((mask >> k) & 1) as usize;
        }
        self.len += n;
    }
}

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

/// A run of [`Candidates`] that count for a point only at squared distances in `[lo2, hi2)`:
/// the near field, or one level's shell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shell {
    pub start: usize,
    pub end: usize,
    pub lo2: f32,
    pub hi2: f32,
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
            let (x, y, z) = from.lanes(simd, i);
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
            out.push_masked(simd, (x, y, z), mask);
        }
    }

    /// Closes the run of candidates appended since the last shell as one shell.
    fn close_shell(&mut self, lo2: f32, hi2: f32) {
        let start = self.shells.last().map_or(0, |s| s.end);
        let end = self.columns.len();
        if end > start {
            self.shells.push(Shell {
                start,
                end,
                lo2,
                hi2,
            });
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
    /// last given to [`Candidates::gather_group`] (within `radius`): the grid lookups are done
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
    pub fn gather<S: Simd>(&mut self, simd: S, slot: usize, radius: f32) {
        self.clear();
        let GroupCell {
            cell: c,
            centre,
            rho,
        } = self.group[slot];
        let pyr = self.pyramid;
        let near = pyr.near_radius.min(radius);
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
        self.close_shell(-1.0, near * near);
        for (l, level) in pyr.levels.iter().enumerate() {
            if level.inner >= radius {
                break;
            }
            let outer = level.outer.min(radius);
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
            self.close_shell(level.inner * level.inner, outer * outer);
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
    pub fn gather_group<S: Simd>(&mut self, simd: S, cells: &[usize], radius: f32) {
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
            if level.inner >= radius {
                continue;
            }
            let outer = level.outer.min(radius);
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
                        let (x, y, z) = level.columns.lanes(simd, i);
                        let (dx, dy, dz) = (x - gx, y - gy, z - gz);
                        let d2 = dx * dx + dy * dy + dz * dz;
                        let mask = (d2.simd_ge(lo2) & d2.simd_lt(hi2)).to_bitmask() as u32
                            & first_lanes(run.end - i);
                        list.push_masked(simd, (x, y, z), mask);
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

/// One representative per occupied cell of size `cell`: the member nearest the cell's weighted
/// centroid, carrying the cell's weight. A real surface point, not the centroid itself: the
/// centroid of a curved patch lies off the surface, on the concave side, where it would stand
/// in front of a viewer inside the curve and add occlusion that is not there.
///
/// Reads the positions in the grid's cell order (contiguous per cell) and the weights through
/// the grid's order: the same sums in the same order as reading both by input index, at a
/// fraction of the random reads.
fn coarsen(
    (positions, weights): (&[Vec3], &[f32]),
    cell: f32,
) -> Result<(Vec<Vec3>, Vec<f32>), GridError> {
    let grid = Grid::build(positions, cell)?;
    let (sorted, order) = (grid.sorted_positions(), grid.order());
    let reps: Vec<(Vec3, f32)> = (0..grid.cell_count())
        .into_par_iter()
        .map(|c| {
            let members = grid.cell_points(c);
            let mut sum = glam::DVec3::ZERO;
            let mut w = 0.0f64;
            for j in members.clone() {
                let wj = weights[order[j] as usize];
                sum += sorted[j].as_dvec3() * wj as f64;
                w += wj as f64;
            }
            let centroid = (sum / w).as_vec3();
            let nearest = sorted[members]
                .iter()
                .copied()
                .min_by(|a, b| {
                    (*a - centroid)
                        .length_squared()
                        .total_cmp(&(*b - centroid).length_squared())
                })
                .unwrap_or(centroid);
            (nearest, w as f32)
        })
        .collect();
    Ok(reps.into_iter().unzip())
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
