//! The horizon estimator (SPEC section 3): per point, S azimuth sectors of the tangent plane;
//! in each, the highest elevation h of an occluder within r; AO = mean over sectors of cos^2 h.
//!
//! Why cos^2: with elevation e measured from the tangent plane, a sector's cosine-weighted
//! solid angle above its horizon is `int_h^{pi/2} sin e cos e de = cos^2 h / 2`, against 1/2
//! for the open sector. That is exact for a height field seen through S sectors, and cheap:
//! the loop keeps, per sector, the largest `sin^2 e = e_n^2 / d^2` (no square root, no trig).
//!
//! Occluders come from a [`Pyramid`]: the points themselves near P, cells' representatives
//! farther out, so a scene-scale radius costs a few hundred candidates per point instead of
//! thousands. Each occluder's `sin^2 e` is weighted (its tier's and the radius's fades, its
//! strength) and shared between the two sectors nearest a border ([`SECTOR_RAMP`]) or spread
//! near the zenith ([`ZENITH`]), so the estimate is a continuous function of the points: a
//! change of frame or a jitter far below the spacing moves it by about its own size
//! (docs/estimators.md, "Continuity").

use std::ops::Range;
use std::sync::atomic::{AtomicU32, AtomicUsize, Ordering};

use glam::Vec3;
use rayon::prelude::*;

use crate::ao::AoError;
use crate::geometry::tangent_basis;
use crate::index::pyramid::{
    first_lanes, splat, splat3, Candidates, Columns, Lanes4, RadiusFade, LANES,
};
use crate::index::Pyramid;
use crate::progress::Observer;
use fearless_simd::prelude::*;
use fearless_simd::{dispatch, f32x8, i32x8, Level, Simd};

/// A neighbour counts as above the tangent plane only beyond this elevation (as the paper's
/// estimator, so coplanar f32 neighbours do not shade a flat region).
pub const PLANE_EPS: f32 = 1e-3;
/// Most sectors.
pub const MAX_SECTORS: usize = 256;

/// The estimator's output, in the order of the points given.
#[derive(Debug, Clone, PartialEq)]
pub struct HorizonAo {
    pub ao: Vec<f32>,
    /// Mean unoccluded direction per point (unit), when asked for.
    pub bent_normals: Option<Vec<Vec3>>,
}

/// atan2 to 2e-4 radians, a fraction of what one of 256 sectors spans: the scalar form of
/// [`fast_atan2_lanes`], which the tests hold the lanes to. shaders/horizon.wgsl has the same
/// polynomial, term for term. Its coefficients sum to pi/4 - 1 (a least-squares fit under that
/// constraint), so the two octants meet at |x| = |y| without a step: the azimuth is continuous.
#[cfg(test)]
fn fast_atan2(y: f32, x: f32) -> f32 {
    use std::f32::consts::{FRAC_PI_2, PI};
    let ax = x.abs();
    let ay = y.abs();
    let mx = ax.max(ay);
    let a = if mx == 0.0 { 0.0 } else { ax.min(ay) / mx };
    let s = a * a;
    let r = ((-0.043_052_727 * s + 0.154_451_88) * s - 0.326_001) * s * a + a;
    let r = if ay > ax { FRAC_PI_2 - r } else { r };
    let r = if x < 0.0 { PI - r } else { r };
    let r = if y < 0.0 { -r } else { r };
    if mx == 0.0 {
        0.0
    } else {
        r
    }
}

/// [`fast_atan2`] on [`LANES`] lanes: the same operations in the same order, so every lane
/// rounds exactly as the scalar function (a test checks it bit for bit).
#[inline(always)]
fn fast_atan2_lanes<S: Simd>(simd: S, y: f32x8<S>, x: f32x8<S>) -> f32x8<S> {
    use std::f32::consts::{FRAC_PI_2, PI};
    let zero = splat(simd, 0.0);
    let (ax, ay) = (x.abs(), y.abs());
    let mx = ax.max(ay);
    let flat = mx.simd_eq(zero);
    let a = flat.select(zero, ax.min(ay) / mx);
    let s = a * a;
    let r = ((splat(simd, -0.043_052_727) * s + splat(simd, 0.154_451_88)) * s
        - splat(simd, 0.326_001))
        * s
        * a
        + a;
    let r = ay.simd_gt(ax).select(splat(simd, FRAC_PI_2) - r, r);
    let r = x.simd_lt(zero).select(splat(simd, PI) - r, r);
    let r = y.simd_lt(zero).select(-r, r);
    flat.select(zero, r)
}

/// An occluder within `SECTOR_RAMP / 2` of a sector of a border shares its weight with the
/// sector across it (a trapezoid partition of unity: the neighbour's share grows linearly to
/// one half at the border), so an occluder crossing a border moves its weight instead of
/// jumping.
pub const SECTOR_RAMP: f32 = 0.5;
/// Occluders within this cosine of the zenith (elevation above about 78 degrees) spread over
/// every sector, fully at the zenith: there the azimuth turns fast with any rounding, and a
/// point straight above belongs to no sector more than another.
pub const ZENITH: f32 = 0.2;

/// The per-point constants of the soft sectors and the elevation weights: the CPU kernel's,
/// and the tail of the GPU's uniform (`HorizonParams` in src/gpu/gpu_data.rs and
/// shaders/horizon.wgsl, field for field).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct SectorParams {
    /// Sectors per radian.
    pub scale: f32,
    /// `PLANE_EPS^2`.
    pub eps2: f32,
    /// Sectors, as a float, and the last one's index.
    pub count: f32,
    pub last: f32,
    /// The neighbour's share at the border: 1/2, or 0 for a single sector.
    pub half: f32,
    /// `1 / SECTOR_RAMP`, `1 / ZENITH^2`, `1 / sectors`.
    pub inv_beta: f32,
    pub inv_gamma2: f32,
    pub inv_count: f32,
}
const _: () = assert!(std::mem::size_of::<SectorParams>() == 32);

impl SectorParams {
    pub fn new(sectors: usize) -> SectorParams {
        SectorParams {
            scale: sectors as f32 / std::f32::consts::TAU,
            eps2: PLANE_EPS * PLANE_EPS,
            count: sectors as f32,
            last: (sectors - 1) as f32,
            half: if sectors > 1 { 0.5 } else { 0.0 },
            inv_beta: 1.0 / SECTOR_RAMP,
            inv_gamma2: 1.0 / (ZENITH * ZENITH),
            inv_count: 1.0 / sectors as f32,
        }
    }
}

/// What one occluder gives the sectors: `own` to sector `k`, `other` to its neighbour `nb`
/// across the nearer border, and `all` to every sector (its share by the zenith blend).
#[cfg(test)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Contribution {
    pub k: usize,
    pub nb: usize,
    pub own: f32,
    pub other: f32,
    pub all: f32,
}

/// The scalar form of the kernel's second loop for one taken occluder at offset `v` of weight
/// `f` (the lanes compute the same operations in the same order).
#[cfg(test)]
pub(crate) fn contribution(
    v: Vec3,
    f: f32,
    (n, t1, t2): (Vec3, Vec3, Vec3),
    p: &SectorParams,
) -> Contribution {
    let along1 = v.x * t1.x + v.y * t1.y + v.z * t1.z;
    let along2 = v.x * t2.x + v.y * t2.y + v.z * t2.z;
    let d2 = v.x * v.x + v.y * v.y + v.z * v.z;
    let e = v.x * n.x + v.y * n.y + v.z * n.z;
    let s2raw = e * e / d2;
    let s2 = (s2raw - p.eps2).max(0.0) * f;
    let zeta = (1.0 - (1.0 - s2raw) * p.inv_gamma2).clamp(0.0, 1.0);
    let u = (fast_atan2(along2, along1) + std::f32::consts::PI) * p.scale;
    let k = ((u as i32).max(0) as f32).min(p.last);
    let t = (u - k).clamp(0.0, 1.0);
    let w = (p.half - t.min(1.0 - t) * p.inv_beta).max(0.0);
    let nb = if t < 0.5 { k - 1.0 } else { k + 1.0 };
    let nb = if nb < 0.0 { nb + p.count } else { nb };
    let nb = if nb > p.last { nb - p.count } else { nb };
    let (keep, spread) = (1.0 - zeta, zeta * p.inv_count);
    Contribution {
        k: k as usize,
        nb: nb as usize,
        own: s2 * (keep * (1.0 - w) + spread),
        other: s2 * (keep * w + spread),
        all: s2 * spread,
    }
}

/// [`Contribution`]s of [`LANES`] taken occluders, lane by lane.
#[derive(Debug, Clone, Copy, Default)]
struct ContributionLanes {
    k: [i32; LANES],
    nb: [i32; LANES],
    own: [f32; LANES],
    other: [f32; LANES],
    all: [f32; LANES],
}

/// [`contribution`] on [`LANES`] taken occluders: sector, neighbour and the three weights.
#[inline(always)]
fn contribution_lanes<S: Simd>(
    simd: S,
    (x, y, z, f): Lanes4<S>,
    (n, t1, t2): (Vec3, Vec3, Vec3),
    p: &SectorParams,
) -> ContributionLanes {
    let (zero, one) = (splat(simd, 0.0), splat(simd, 1.0));
    let (nx, ny, nz) = splat3(simd, n);
    let (t1x, t1y, t1z) = splat3(simd, t1);
    let (t2x, t2y, t2z) = splat3(simd, t2);
    let (last, count) = (splat(simd, p.last), splat(simd, p.count));
    let along1 = x * t1x + y * t1y + z * t1z;
    let along2 = x * t2x + y * t2y + z * t2z;
    let d2 = x * x + y * y + z * z;
    let e = x * nx + y * ny + z * nz;
    let s2raw = e * e / d2;
    let s2 = (s2raw - splat(simd, p.eps2)).max(zero) * f;
    let zeta = (one - (one - s2raw) * splat(simd, p.inv_gamma2))
        .max(zero)
        .min(one);
    let u = (fast_atan2_lanes(simd, along2, along1) + splat(simd, std::f32::consts::PI))
        * splat(simd, p.scale);
    let k = u
        .to_int::<i32x8<S>>()
        .max(i32x8::splat(simd, 0))
        .to_float::<f32x8<S>>()
        .min(last);
    let t = (u - k).max(zero).min(one);
    let w = (splat(simd, p.half) - t.min(one - t) * splat(simd, p.inv_beta)).max(zero);
    let nb = t.simd_lt(splat(simd, 0.5)).select(k - one, k + one);
    let nb = nb.simd_lt(zero).select(nb + count, nb);
    let nb = nb.simd_gt(last).select(nb - count, nb);
    let (keep, spread) = (one - zeta, zeta * splat(simd, p.inv_count));
    ContributionLanes {
        k: k.to_int::<i32x8<S>>().to_array(),
        nb: nb.to_int::<i32x8<S>>().to_array(),
        own: (s2 * (keep * (one - w) + spread)).to_array(),
        other: (s2 * (keep * w + spread)).to_array(),
        all: (s2 * spread).to_array(),
    }
}

/// Per-task buffers of [`sector_maxima`].
#[derive(Default)]
struct Scratch {
    /// The offsets of the candidates a point takes, and their weights.
    taken: Columns,
    contributions: Vec<ContributionLanes>,
}

/// The largest weighted `sin^2` of the elevation per sector over the candidates (0 where
/// none), into `best`. Explicit SIMD, [`LANES`] at a time: the weight of every candidate
/// (its tier's ramps, the radius's, its strength) and the plane test, shell by shell, into a
/// bit mask; the offsets of those that pass, packed with their weights (most do not: a point
/// sees a few dozen occluders among a few hundred candidates); the elevation and soft sector
/// of those (the polynomial atan2 with selects); then the maxima.
///
/// Every step is continuous in the offsets: a candidate enters where its weight is zero, a
/// sector border splits an occluder between two sectors, the zenith spreads it over all.
#[inline(always)]
fn sector_maxima<S: Simd>(
    simd: S,
    cands: &Candidates,
    (p, n): (Vec3, Vec3),
    (t1, t2): (Vec3, Vec3),
    (fade, params): (&RadiusFade, &SectorParams),
    scratch: &mut Scratch,
    best: &mut [f32],
) {
    let cols = cands.columns();
    let taken = &mut scratch.taken;
    taken.clear();
    let (px, py, pz) = splat3(simd, p);
    let (nx, ny, nz) = splat3(simd, n);
    let (zero, one, eps2) = (splat(simd, 0.0), splat(simd, 1.0), splat(simd, params.eps2));
    let (r2, kr) = (splat(simd, fade.hi2), splat(simd, fade.k));
    for shell in cands.shells() {
        let band = shell.band;
        let (lo2, k_in) = (splat(simd, band.lo2), splat(simd, band.k_in));
        let (hi2, k_out) = (splat(simd, band.hi2), splat(simd, band.k_out));
        for i in (shell.start..shell.end).step_by(LANES) {
            let (x, y, z, a) = cols.lanes4(simd, i);
            let (x, y, z) = (x - px, y - py, z - pz);
            let d2 = x * x + y * y + z * z;
            let e = x * nx + y * ny + z * nz;
            // As tier_weight, operation for operation.
            let f = ((d2 - lo2) * k_in)
                .min((hi2 - d2) * k_out)
                .min((r2 - d2) * kr)
                .min(one)
                * a;
            let take = f.simd_gt(zero) & e.simd_gt(zero) & (e * e).simd_gt(eps2 * d2);
            let mask = take.to_bitmask() as u32 & first_lanes(shell.end - i);
            taken.push_masked(simd, (x, y, z, f), mask);
        }
    }
    // The soft sector and weights of the taken offsets, LANES at a time (the lanes past the
    // last one are computed and never read).
    let m = taken.len();
    let chunks = m.div_ceil(LANES);
    scratch
        .contributions
        .resize(chunks, ContributionLanes::default());
    for (c, out) in scratch.contributions[..chunks].iter_mut().enumerate() {
        *out = contribution_lanes(simd, taken.lanes4(simd, c * LANES), (n, t1, t2), params);
    }
    best.iter_mut().for_each(|b| *b = 0.0);
    let mut everywhere = 0.0f32;
    for (c, lanes) in scratch.contributions[..chunks].iter().enumerate() {
        for i in 0..(m - c * LANES).min(LANES) {
            let (k, nb) = (lanes.k[i] as usize, lanes.nb[i] as usize);
            best[k] = best[k].max(lanes.own[i]);
            best[nb] = best[nb].max(lanes.other[i]);
            everywhere = everywhere.max(lanes.all[i]);
        }
    }
    best.iter_mut().for_each(|b| *b = b.max(everywhere));
}

/// The parameter checks of horizon, shared by the CPU and GPU paths.
pub(crate) fn check_params(
    sectors: usize,
    radius: f32,
    points: usize,
    normals: usize,
) -> Result<(), AoError> {
    if !(1..=MAX_SECTORS).contains(&sectors) {
        return Err(AoError::BadParameter(format!(
            "sectors must be in 1..={MAX_SECTORS}, got {sectors}"
        )));
    }
    if radius.is_nan() || radius <= 0.0 {
        return Err(AoError::BadParameter(format!(
            "horizon needs a positive radius, got {radius}"
        )));
    }
    if normals != points {
        return Err(AoError::BadParameter(format!(
            "{normals} normals for {points} points"
        )));
    }
    Ok(())
}

/// Horizon AO of the pyramid's points (unit `normals` in input order) within `radius`.
///
/// Points are visited by groups of neighbouring cells of the pyramid's near grid: a group
/// scans the levels' grids once ([`Candidates::gather_group`]), each of its cells filters
/// the group's lists and gathers its near field ([`Candidates::gather`]), and the per-point
/// loop then only measures.
pub fn horizon_ao(
    pyramid: &Pyramid,
    normals: &[Vec3],
    radius: f32,
    sectors: usize,
    want_bent: bool,
    observer: &dyn Observer,
) -> Result<HorizonAo, AoError> {
    CellJob::all(pyramid, normals, (radius, sectors, want_bent)).run(Level::new(), observer)
}

/// [`horizon_ao`] of only the points `wanted` marks (by input index; the others keep AO 1 and
/// no bent normal): a tile of an out-of-core bake holds its neighbours' points as occluders
/// and estimates its own.
pub fn horizon_ao_of(
    pyramid: &Pyramid,
    normals: &[Vec3],
    (radius, sectors, want_bent): (f32, usize, bool),
    wanted: &[bool],
    observer: &dyn Observer,
) -> Result<HorizonAo, AoError> {
    if wanted.len() != pyramid.near.len() {
        return Err(AoError::BadParameter(format!(
            "{} points marked of {}",
            wanted.len(),
            pyramid.near.len()
        )));
    }
    CellJob {
        wanted: Some(wanted),
        ..CellJob::all(pyramid, normals, (radius, sectors, want_bent))
    }
    .run(Level::new(), observer)
}

/// What every near cell's loop reads.
struct CellJob<'a> {
    pyramid: &'a Pyramid,
    normals: &'a [Vec3],
    radius: f32,
    sectors: usize,
    want_bent: bool,
    /// The points to estimate, by input index (all when `None`).
    wanted: Option<&'a [bool]>,
}

impl<'a> CellJob<'a> {
    /// The job of every point.
    fn all(
        pyramid: &'a Pyramid,
        normals: &'a [Vec3],
        (radius, sectors, want_bent): (f32, usize, bool),
    ) -> CellJob<'a> {
        CellJob {
            pyramid,
            normals,
            radius,
            sectors,
            want_bent,
            wanted: None,
        }
    }
}

/// The near cells in groups of neighbours (the cells of one block of `2^GROUP_SHIFT` near
/// cells per axis), each group's cells in ascending order: a group gathers the levels'
/// representatives once for all its cells ([`Candidates::gather_group`]).
struct CellGroups {
    cells: Vec<usize>,
    /// Group g is `cells[starts[g]..starts[g + 1]]`.
    starts: Vec<usize>,
}

/// Near cells per group and axis: `2^GROUP_SHIFT`.
const GROUP_SHIFT: u32 = 2;
/// Groups per parallel task (and per progress report).
const GROUPS_PER_TASK: usize = 32;

impl CellGroups {
    /// The groups of the cells that hold a point `wanted` marks (every cell without it).
    fn of(grid: &crate::index::Grid, wanted: Option<&[bool]>) -> CellGroups {
        // A block's key, z major: blocks per axis are at most the grid's cells per axis, so
        // the key is at most the grid's largest cell key.
        let [bx, by, _] = grid.frame().dims.map(|d| ((d >> GROUP_SHIFT) + 1) as u64);
        let block = |c: usize| {
            let [x, y, z] = grid.cell_coords(c).map(|v| (v >> GROUP_SHIFT) as u64);
            (z * by + y) * bx + x
        };
        // Sorted by block, then cell: each group's cells stay in ascending order. A key and a
        // cell take 16 bytes a cell (the near grid has a cell for every few points).
        let order = grid.order();
        let holds_wanted = |c: usize| {
            wanted.is_none_or(|w| order[grid.cell_points(c)].iter().any(|&i| w[i as usize]))
        };
        let mut keyed: Vec<(u64, u32)> = (0..grid.cell_count())
            .into_par_iter()
            .filter(|&c| holds_wanted(c))
            .map(|c| (block(c), c as u32))
            .collect();
        keyed.par_sort_unstable();
        let mut starts: Vec<usize> = (0..keyed.len())
            .filter(|&i| i == 0 || keyed[i].0 != keyed[i - 1].0)
            .collect();
        starts.push(keyed.len());
        let cells = keyed.iter().map(|&(_, c)| c as usize).collect();
        CellGroups { cells, starts }
    }

    fn len(&self) -> usize {
        self.starts.len() - 1
    }

    fn group(&self, g: usize) -> &[usize] {
        &self.cells[self.starts[g]..self.starts[g + 1]]
    }
}

impl CellJob<'_> {
    /// [`horizon_ao`] with the kernel compiled for SIMD `level` (the tests run every level
    /// the CPU has and hold them to one answer, bit for bit).
    fn run(&self, level: Level, observer: &dyn Observer) -> Result<HorizonAo, AoError> {
        let grid = &self.pyramid.near;
        check_params(self.sectors, self.radius, grid.len(), self.normals.len())?;
        let groups = CellGroups::of(grid, self.wanted);
        let tasks = groups.len().div_ceil(GROUPS_PER_TASK);
        let done = AtomicUsize::new(0);
        // Each point's results go straight to its input index (every index is written once,
        // by the task of its cell), as relaxed atomic stores, which are plain stores: no
        // per-task lists beside the output.
        let out = Output::new(grid.len(), self.want_bent);
        (0..tasks).into_par_iter().try_for_each(|task| {
            if observer.cancelled() {
                return Err(AoError::Cancelled);
            }
            let range = task * GROUPS_PER_TASK..((task + 1) * GROUPS_PER_TASK).min(groups.len());
            // The kernel is compiled for every SIMD level fearless_simd knows; `level`'s
            // runs (the CPU's best, from horizon_ao).
            dispatch!(level, simd => self.groups_ao(simd, &groups, range, &out));
            let finished = done.fetch_add(1, Ordering::Relaxed) + 1;
            observer.progress(finished as f32 / tasks.max(1) as f32);
            Ok(())
        })?;
        Ok(out.into_results())
    }

    /// The AO (and bent normal) of every point of the cell groups `range`, into `out`.
    #[inline(always)]
    fn groups_ao<S: Simd>(&self, simd: S, groups: &CellGroups, range: Range<usize>, out: &Output) {
        let grid = &self.pyramid.near;
        let (pts, order) = (grid.sorted_positions(), grid.order());
        let sectors = self.sectors;
        let params = SectorParams::new(sectors);
        let fade = RadiusFade::of(self.radius);
        let mut best = vec![0.0f32; sectors];
        let mut cands = Candidates::new(self.pyramid, self.normals);
        let mut scratch = Scratch::default();
        for g in range {
            let cells = groups.group(g);
            cands.gather_group(simd, cells, fade.reach);
            for (slot, &c) in cells.iter().enumerate() {
                cands.gather(simd, slot, fade.reach);
                for j in grid.cell_points(c) {
                    let p = pts[j];
                    let i = order[j];
                    if self.wanted.is_some_and(|w| !w[i as usize]) {
                        continue;
                    }
                    let n = self.normals[i as usize];
                    let (t1, t2) = tangent_basis(n);
                    sector_maxima(
                        simd,
                        &cands,
                        (p, n),
                        (t1, t2),
                        (&fade, &params),
                        &mut scratch,
                        &mut best,
                    );
                    let ao = 1.0 - best.iter().map(|s| s.min(1.0)).sum::<f32>() / sectors as f32;
                    out.set_ao(i, ao.clamp(0.0, 1.0));
                    if self.want_bent {
                        out.set_bent(i, bent_from_sectors(&best, n, t1, t2));
                    }
                }
            }
        }
    }
}

/// The estimator's output while the tasks fill it, by input index.
struct Output {
    ao: Vec<AtomicU32>,
    bent: Option<Vec<[AtomicU32; 3]>>,
}

impl Output {
    fn new(n: usize, want_bent: bool) -> Output {
        let bits = |v: f32| AtomicU32::new(v.to_bits());
        Output {
            ao: (0..n).map(|_| bits(1.0)).collect(),
            bent: want_bent.then(|| (0..n).map(|_| [bits(0.0), bits(0.0), bits(0.0)]).collect()),
        }
    }

    fn set_ao(&self, i: u32, ao: f32) {
        self.ao[i as usize].store(ao.to_bits(), Ordering::Relaxed);
    }

    fn set_bent(&self, i: u32, d: Vec3) {
        if let Some(bent) = &self.bent {
            for (slot, v) in bent[i as usize].iter().zip(d.to_array()) {
                slot.store(v.to_bits(), Ordering::Relaxed);
            }
        }
    }

    /// The plain vectors, in place (an atomic has its value's size and alignment).
    fn into_results(self) -> HorizonAo {
        let f = |a: AtomicU32| f32::from_bits(a.into_inner());
        HorizonAo {
            ao: self.ao.into_iter().map(f).collect(),
            bent_normals: self
                .bent
                .map(|b| b.into_iter().map(|v| Vec3::from_array(v.map(f))).collect()),
        }
    }
}

/// The cosine-weighted mean direction of the open part of each sector, summed over sectors.
/// In a sector of azimuth phi with horizon h, the open directions have elevations h..pi/2;
/// their cosine-weighted mean has normal component `int sin^2 e cos e` and tangential component
/// `int sin e cos^2 e` (times the sector's mean azimuth direction).
fn bent_from_sectors(best: &[f32], n: Vec3, t1: Vec3, t2: Vec3) -> Vec3 {
    let s = best.len() as f32;
    let mut sum = Vec3::ZERO;
    for (k, &s2) in best.iter().enumerate() {
        let sh = s2.min(1.0).sqrt();
        let ch = (1.0 - sh * sh).max(0.0).sqrt();
        let up = (1.0 - sh * sh * sh) / 3.0;
        let side = ch * ch * ch / 3.0;
        let phi = (k as f32 + 0.5) / s * std::f32::consts::TAU - std::f32::consts::PI;
        let dir = t1 * phi.cos() + t2 * phi.sin();
        // The azimuth average of cos over a sector of width 2pi/S.
        let wedge = if best.len() > 1 {
            (std::f32::consts::PI / s).sin() / (std::f32::consts::PI / s)
        } else {
            0.0
        };
        sum += n * up + dir * side * wedge;
    }
    sum.normalize_or(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_atan2_is_close() {
        for i in 0..1000 {
            let a = i as f32 * 0.0131 - 6.5;
            let (y, x) = (a.sin() * 3.0, a.cos() * 3.0);
            assert!((fast_atan2(y, x) - y.atan2(x)).abs() < 2e-4, "{a}");
        }
        assert_eq!(fast_atan2(0.0, 0.0), 0.0);
    }

    /// The two octants of the polynomial meet at the diagonals: crossing |x| = |y| moves the
    /// azimuth by its rounding, not by a step (the old coefficients stepped by 4e-4 rad).
    #[test]
    fn fast_atan2_is_continuous_across_the_diagonals() {
        for (sy, sx) in [(1.0f32, 1.0f32), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
            let (below, above) = (1.0f32.next_down(), 1.0f32.next_up());
            let a = fast_atan2(sy * below, sx);
            let b = fast_atan2(sy * above, sx);
            assert!((a - b).abs() < 1e-6, "({sy}, {sx}): {a} against {b}");
            let on = fast_atan2(sy, sx);
            assert!((on - sy.atan2(sx)).abs() < 1e-6, "({sy}, {sx}): {on}");
        }
    }

    /// The lanes compute exactly what the scalar form does (the GPU kernel has the scalar
    /// polynomial term for term), on every quadrant, the axes, zero and tiny values.
    #[test]
    fn lanes_equal_the_scalar_form_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        // (y, x): the axes, the diagonals (where the octant select decides), zeros, then
        // random magnitudes over ten decades.
        let mut pairs: Vec<(f32, f32)> = Vec::new();
        for v in [1.0f32, 0.3, 1e-20, 7e5] {
            for (sy, sx) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
                pairs.extend([(sy * v, sx * v), (sy * v, 0.0), (0.0, sx * v)]);
            }
        }
        pairs.extend([(0.0, 0.0), (-0.0, 0.0), (0.0, -0.0), (-0.0, -0.0)]);
        let mut magnitude = || (rng.random::<f32>() - 0.5) * 10f32.powi(rng.random_range(-6..4));
        while pairs.len() < 4096 {
            let pair = (magnitude(), magnitude());
            pairs.push(pair);
        }
        #[inline(always)]
        fn check<S: Simd>(simd: S, pairs: &[(f32, f32)]) {
            // Offsets whose tangent coordinates are the pairs (the basis is the axes), at an
            // elevation of its own; the zenith (no tangent part) and steep ones included.
            let basis = (Vec3::Z, Vec3::X, Vec3::Y);
            let offset = |&(y, x): &(f32, f32), k: usize| {
                Vec3::new(
                    x,
                    y,
                    [0.3, 1e-3, 5.0, 1e-6][k % 4] * (x.abs() + y.abs() + 1e-3),
                )
            };
            for sectors in [1usize, 8, 256] {
                let params = SectorParams::new(sectors);
                for chunk in pairs.chunks_exact(LANES) {
                    let ys = f32x8::from_fn(simd, |k| chunk[k].0);
                    let xs = f32x8::from_fn(simd, |k| chunk[k].1);
                    let got = fast_atan2_lanes(simd, ys, xs).to_array();
                    let v: Vec<Vec3> = chunk
                        .iter()
                        .enumerate()
                        .map(|(k, p)| offset(p, k))
                        .collect();
                    let f = |k: usize| 0.25 + k as f32 * 0.1;
                    let lanes = (
                        f32x8::from_fn(simd, |k| v[k].x),
                        f32x8::from_fn(simd, |k| v[k].y),
                        f32x8::from_fn(simd, |k| v[k].z),
                        f32x8::from_fn(simd, f),
                    );
                    let got_lanes = contribution_lanes(simd, lanes, basis, &params);
                    for (k, &(y, x)) in chunk.iter().enumerate() {
                        let want = fast_atan2(y, x);
                        assert_eq!(got[k].to_bits(), want.to_bits(), "atan2({y}, {x})");
                        let c = contribution(v[k], f(k), basis, &params);
                        let lane = Contribution {
                            k: got_lanes.k[k] as usize,
                            nb: got_lanes.nb[k] as usize,
                            own: got_lanes.own[k],
                            other: got_lanes.other[k],
                            all: got_lanes.all[k],
                        };
                        assert_eq!(lane, c, "{sectors} sectors, offset {}", v[k]);
                        assert!(c.k < sectors && c.nb < sectors, "{c:?}");
                    }
                }
            }
        }
        for level in simd_levels() {
            dispatch!(level, simd => check(simd, &pairs));
        }
    }

    /// The SIMD levels whose kernels differ on this machine: the best one, and below it
    /// (x86) SSE2, SSE4.2 and AVX2 where the CPU has them, kept only when the kernel that
    /// actually runs for them is distinct (a build whose baseline already has AVX2 runs the
    /// AVX2 kernel for every lower level).
    fn simd_levels() -> Vec<Level> {
        let best = Level::new();
        #[allow(unused_mut)]
        let mut candidates = vec![best];
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        candidates.extend(
            [
                best.as_sse2().map(|t| t.level()),
                best.as_sse4_2().map(|t| t.level()),
                best.as_avx2().map(|t| t.level()),
            ]
            .into_iter()
            .flatten(),
        );
        let mut levels: Vec<Level> = Vec::new();
        for level in candidates {
            let runs = dispatch!(level, simd => simd.level());
            if !levels
                .iter()
                .any(|l| std::mem::discriminant(l) == std::mem::discriminant(&runs))
            {
                levels.push(runs);
            }
        }
        levels
    }

    /// Each SIMD level's kernel (different instructions: AVX2 packs the taken lanes by a
    /// permutation, SSE2 by a scalar loop) gives the same AO, bit for bit, as the best level's.
    #[test]
    fn every_simd_level_gives_the_same_ao() {
        let (pts, normals) = wavy_sheet(4000, 21);
        let radius = 0.9;
        let pyr = Pyramid::build(&pts, 0.01, radius).unwrap();
        assert!(pyr.levels.len() >= 2, "levels {}", pyr.levels.len());
        let job = CellJob::all(&pyr, &normals, (radius, 8, true));
        let levels = simd_levels();
        // On an x86-64 CPU with AVX2 and a build without it in the baseline, the AVX2 kernel
        // (packing by permutation) and the SSE ones (the scalar loop) both run here.
        #[cfg(all(target_arch = "x86_64", not(target_feature = "avx2")))]
        if Level::new().as_avx2().is_some() {
            assert!(
                levels.len() >= 2,
                "AVX2 and SSE2 kernels both run: {levels:?}"
            );
        }
        let want = job.run(levels[0], &crate::progress::Silent).unwrap();
        let lowest = want.ao.iter().copied().fold(1.0f32, f32::min);
        assert!(lowest < 0.75, "the surface shades: lowest AO {lowest}");
        for &level in &levels[1..] {
            let got = job.run(level, &crate::progress::Silent).unwrap();
            let differ: Vec<usize> = (0..want.ao.len())
                .filter(|&i| got.ao[i].to_bits() != want.ao[i].to_bits())
                .collect();
            assert!(
                differ.is_empty(),
                "{level:?}: {} points differ, the first {:?}",
                differ.len(),
                differ.first().map(|&i| (i, got.ao[i], want.ao[i]))
            );
            assert_eq!(got.bent_normals, want.bent_normals, "{level:?}");
        }
    }

    /// Brute force: the estimator's formula over every point, no pyramid: the near field's
    /// fade-in by `spacing`, the radius's fade, the plane's, the soft sectors and the zenith.
    fn brute(points: &[Vec3], normals: &[Vec3], (r, spacing): (f32, f32), s: usize) -> Vec<f32> {
        let params = SectorParams::new(s);
        let fade = RadiusFade::of(r);
        let (lo, full) = (0.5 * spacing, 0.75 * spacing);
        points
            .iter()
            .zip(normals)
            .map(|(&p, &n)| {
                let (t1, t2) = tangent_basis(n);
                let mut best = vec![0.0f32; s];
                let mut everywhere = 0.0f32;
                for &q in points {
                    let v = q - p;
                    let d2 = v.length_squared();
                    let e = v.dot(n);
                    let f = ((d2 - lo * lo) / (full * full - lo * lo))
                        .min((fade.hi2 - d2) * fade.k)
                        .min(1.0);
                    if f <= 0.0 || e <= 0.0 || e * e <= params.eps2 * d2 {
                        continue;
                    }
                    let c = contribution(v, f, (n, t1, t2), &params);
                    best[c.k] = best[c.k].max(c.own);
                    best[c.nb] = best[c.nb].max(c.other);
                    everywhere = everywhere.max(c.all);
                }
                let sum: f32 = best.iter().map(|b| b.max(everywhere).min(1.0)).sum();
                (1.0 - sum / s as f32).clamp(0.0, 1.0)
            })
            .collect()
    }

    /// `count` points of a wavy sheet with a bump over [-1, 1]^2 (y up), so that every
    /// azimuth sees occluders at every distance, and its unit normals (of the waves; the bump
    /// is left out, which the tests do not mind: any unit normals will do).
    fn wavy_sheet(count: usize, seed: u64) -> (Vec<Vec3>, Vec<Vec3>) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let pts: Vec<Vec3> = (0..count)
            .map(|_| {
                let (x, z) = (
                    rng.random::<f32>() * 2.0 - 1.0,
                    rng.random::<f32>() * 2.0 - 1.0,
                );
                Vec3::new(
                    x,
                    0.3 * (3.0 * x).sin() * (2.0 * z).cos() + 0.5 * (-8.0 * (x * x + z * z)).exp(),
                    z,
                )
            })
            .collect();
        let normals = pts
            .iter()
            .map(|p| {
                Vec3::new(
                    -0.9 * (3.0 * p.x).cos() * (2.0 * p.z).cos(),
                    1.0,
                    0.6 * (3.0 * p.x).sin() * (2.0 * p.z).sin(),
                )
                .normalize()
            })
            .collect();
        (pts, normals)
    }

    /// The gathering (the levels scanned per group of cells, each cell filtering the group's
    /// lists by distance to its centroid and by the cone of its normals) must
    /// hand every point each candidate that its own per-point query of the pyramid finds:
    /// equal to a per-point evaluation through [`Pyramid::for_each_candidate`], on a curved
    /// surface with all levels in use and with the radius cutting a level's shell.
    #[test]
    fn cell_gathering_equals_the_per_point_query() {
        let (pts, normals) = wavy_sheet(6000, 9);
        // Also with normals of lengths 0.5 to 2.9: the per-cell plane filter must not drop
        // what a point's own test (whose sign ignores the length) takes.
        let scaled: Vec<Vec3> = normals
            .iter()
            .enumerate()
            .map(|(i, n)| *n * (0.5 + (i % 7) as f32 * 0.4))
            .collect();
        // The base cell, below the points' own spacing (about 0.026), so that three levels
        // answer the smallest radius.
        let base = 0.005;
        for (normals, radius) in [&normals, &scaled]
            .into_iter()
            .flat_map(|n| [0.37f32, 1.3, f32::INFINITY].map(|r| (n, r)))
        {
            let pyr = Pyramid::build(&pts, base, radius).unwrap();
            assert!(pyr.levels.len() >= 3, "levels {}", pyr.levels.len());
            let sectors = 8;
            let got = horizon_ao(
                &pyr,
                normals,
                radius,
                sectors,
                false,
                &crate::progress::Silent,
            )
            .unwrap()
            .ao;
            let params = SectorParams::new(sectors);
            for (i, (&p, &n)) in pts.iter().zip(normals).enumerate() {
                let (t1, t2) = tangent_basis(n);
                let mut best = [0.0f32; 8];
                let mut everywhere = 0.0f32;
                pyr.for_each_candidate(p, radius, |v, d2, w| {
                    let e = v.dot(n);
                    if e > 0.0 && e * e > params.eps2 * d2 {
                        let c = contribution(v, w, (n, t1, t2), &params);
                        best[c.k] = best[c.k].max(c.own);
                        best[c.nb] = best[c.nb].max(c.other);
                        everywhere = everywhere.max(c.all);
                    }
                });
                let sum: f32 = best.iter().map(|b| b.max(everywhere).min(1.0)).sum();
                let want = (1.0 - sum / 8.0).clamp(0.0, 1.0);
                assert!(
                    (got[i] - want).abs() < 1e-6,
                    "r {radius}, point {i}: {} != {want}",
                    got[i]
                );
            }
            assert!(
                got.iter().any(|a| *a < 0.8),
                "r {radius}: the surface shades"
            );
        }
    }

    /// With the radius inside the near field, the pyramid is exact: equal to brute force.
    #[test]
    fn near_field_equals_brute_force() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut pts: Vec<Vec3> = (0..1500)
            .map(|_| Vec3::new(rng.random(), rng.random::<f32>() * 0.3, rng.random()))
            .collect();
        let dup = pts[..100].to_vec();
        pts.extend(dup);
        let normals: Vec<Vec3> = (0..pts.len())
            .map(|_| {
                Vec3::new(rng.random::<f32>() - 0.5, 1.0, rng.random::<f32>() - 0.5).normalize()
            })
            .collect();
        let (r, spacing) = (0.05, 0.01);
        let pyr = Pyramid::build(&pts, spacing, r).unwrap();
        assert!(pyr.levels.is_empty());
        let got = horizon_ao(&pyr, &normals, r, 8, false, &crate::progress::Silent)
            .unwrap()
            .ao;
        let want = brute(&pts, &normals, (r, spacing), 8);
        let worst = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "largest difference {worst}");
        assert!(want.iter().any(|a| *a < 0.9), "the cloud shades");
    }
}
