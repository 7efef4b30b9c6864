//! The source paper's estimator (J.-H. Kim 2025), as SPEC section 4 reads it.
//!
//! Per point P with normal n: the neighbours q with |q - P| < r (3x3x3 cells of a grid of cell
//! r); those above the tangent plane, `eps |q - P| < e <= band` with `e = n . (q - P)`; the
//! angle `theta = acos(e / |q - P|)` in degrees; the mean of the k smallest angles; then min-max
//! normalisation over the cloud, `t = (theta - min) / (max - min)`, where points with no valid
//! neighbour are fully open (t = 1).
//!
//! The inner loop compares `e^2 / d^2` (the squared cosine) instead of angles, so it needs no
//! square root or arc cosine per neighbour; only the k best of each point are converted.

use glam::Vec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::ao::AoError;
use crate::index::Grid;
use crate::progress::Observer;

/// A neighbour is above the plane only when `e > PLANE_EPS * |q - P|` (elevation above about
/// 0.06 degrees): coplanar neighbours stored in f32 must not count, or min-max normalisation
/// turns rounding noise into shading on flat regions.
pub const PLANE_EPS: f32 = 1e-3;
/// Most neighbours averaged per point.
pub const MAX_K_SMALLEST: usize = 16;
/// Cells per parallel task (and per progress report).
const CELLS_PER_TASK: usize = 512;

/// Upper bound of the plane test `e <= band` (`--plane-band`).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Serialize,
    Deserialize,
    Default,
    clap::ValueEnum,
    utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum PlaneBand {
    /// `e <= r`: the default, independent of the unit of length.
    #[default]
    Radius,
    /// `e <= 1` in world units, as the paper's pseudocode writes it.
    Literal,
}

/// The angle that maps to t = 1 (`--angle-max`: `data` or degrees). Read from text (the CLI's
/// flag and the HTTP query parameter) by its `FromStr`; the report writes it as serde derives.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum AngleMax {
    /// The cloud's largest angle (the default).
    #[default]
    Data,
    /// A fixed angle in degrees (the paper's Algorithm 4 uses 30).
    Fixed(f32),
}

impl std::str::FromStr for AngleMax {
    type Err = String;

    fn from_str(s: &str) -> Result<AngleMax, String> {
        match s.trim() {
            "data" => Ok(AngleMax::Data),
            deg => deg
                .parse()
                .map(AngleMax::Fixed)
                .map_err(|_| format!("{s:?} is not `data` or an angle in degrees")),
        }
    }
}

impl std::fmt::Display for AngleMax {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            AngleMax::Data => f.write_str("data"),
            AngleMax::Fixed(deg) => write!(f, "{deg}"),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PaperParams {
    pub band: PlaneBand,
    pub angle_max: AngleMax,
    /// Average of the k smallest angles (1 = the paper's smallest angle).
    pub k_smallest: usize,
}

impl Default for PaperParams {
    fn default() -> Self {
        PaperParams {
            band: PlaneBand::Radius,
            angle_max: AngleMax::Data,
            k_smallest: 1,
        }
    }
}

/// The estimator's output, in input order.
#[derive(Debug, Clone, PartialEq)]
pub struct PaperAo {
    /// Normalised t in [0, 1] per point (1 = open).
    pub t: Vec<f32>,
    /// Mean of the k smallest angles in degrees; `None` when no neighbour is above the plane.
    pub theta: Vec<Option<f32>>,
    /// The angles that map to t = 0 and t = 1 (`None` when no point has a valid neighbour).
    pub range: Option<(f32, f32)>,
}

/// Runs the estimator over the points of `grid`; `normals` are in input order, unit length.
pub fn paper_ao(
    grid: &Grid,
    normals: &[Vec3],
    radius: f32,
    params: &PaperParams,
    observer: &dyn Observer,
) -> Result<PaperAo, AoError> {
    check_params(radius, params)?;
    debug_assert!(radius <= grid.cell_size() * (1.0 + 1e-6));
    let pts = grid.sorted_positions();
    let order = grid.order();
    let sorted_normals: Vec<Vec3> = order.par_iter().map(|&i| normals[i as usize]).collect();
    let band = band_of(params, radius);
    let k = params.k_smallest;
    // Coordinates as three arrays: the k = 1 scan below is a branch-free max over contiguous
    // runs, which the compiler vectorises only over structure-of-arrays data.
    let soa = Soa {
        x: pts.par_iter().map(|p| p.x).collect(),
        y: pts.par_iter().map(|p| p.y).collect(),
        z: pts.par_iter().map(|p| p.z).collect(),
    };

    let cells = grid.cell_count();
    let tasks = cells.div_ceil(CELLS_PER_TASK);
    let done = std::sync::atomic::AtomicUsize::new(0);
    let per_task: Vec<Vec<(u32, f32)>> = (0..tasks)
        .into_par_iter()
        .map(|task| {
            if observer.cancelled() {
                return Err(AoError::Cancelled);
            }
            let cell_range = task * CELLS_PER_TASK..((task + 1) * CELLS_PER_TASK).min(cells);
            let mut out = Vec::new();
            let mut cursor = crate::index::grid::RunCursor::default();
            for c in cell_range {
                let runs = grid.neighbour_runs_sweep(c, &mut cursor);
                for j in grid.cell_points(c) {
                    let best = if k == 1 {
                        smallest_angle(&soa, &runs, pts[j], sorted_normals[j], radius, band)
                    } else {
                        smallest_angles(pts, &runs, pts[j], sorted_normals[j], radius, band, k)
                    };
                    out.push((order[j], best));
                }
            }
            let finished = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            observer.progress(finished as f32 / tasks as f32);
            Ok(out)
        })
        .collect::<Result<_, _>>()?;

    let mut theta = vec![None; pts.len()];
    for (i, best) in per_task.into_iter().flatten() {
        theta[i as usize] = best.is_finite().then_some(best);
    }
    Ok(normalise(theta, params))
}

/// Rejects a radius or parameters the estimator cannot run with (CPU and GPU paths alike).
pub(crate) fn check_params(radius: f32, params: &PaperParams) -> Result<(), AoError> {
    if !(radius > 0.0 && radius.is_finite()) {
        return Err(AoError::BadParameter(format!(
            "the paper's method needs a finite positive radius, got {radius}"
        )));
    }
    if params.k_smallest == 0 || params.k_smallest > MAX_K_SMALLEST {
        return Err(AoError::BadParameter(format!(
            "k-smallest must be in 1..={MAX_K_SMALLEST}, got {}",
            params.k_smallest
        )));
    }
    if let AngleMax::Fixed(a) = params.angle_max {
        if !(a > 0.0 && a <= 90.0) {
            return Err(AoError::BadParameter(format!(
                "angle max must be in (0, 90] degrees, got {a}"
            )));
        }
    }
    Ok(())
}

/// The plane test's upper bound `e <= band` in world units.
pub(crate) fn band_of(params: &PaperParams, radius: f32) -> f32 {
    match params.band {
        PlaneBand::Radius => radius,
        PlaneBand::Literal => 1.0,
    }
}

/// Mean angle (degrees) of neighbours given by their squared cosines (at least one).
#[inline]
pub(crate) fn mean_angle(cos2: &[f32]) -> f32 {
    let sum: f32 = cos2
        .iter()
        .map(|c2| c2.sqrt().min(1.0).acos().to_degrees())
        .sum();
    sum / cos2.len() as f32
}

/// Min-max normalisation of the angles (input order) into t, SPEC section 4.
pub(crate) fn normalise(theta: Vec<Option<f32>>, params: &PaperParams) -> PaperAo {
    let (lo, hi) = theta
        .iter()
        .flatten()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &t| {
            (lo.min(t), hi.max(t))
        });
    let range = (lo <= hi).then(|| match params.angle_max {
        AngleMax::Data => (lo, hi),
        AngleMax::Fixed(a) => (lo.min(a), a),
    });
    let t = theta
        .iter()
        .map(|th| match (th, range) {
            (Some(th), Some((lo, hi))) if hi - lo > 1e-6 => ((th - lo) / (hi - lo)).clamp(0.0, 1.0),
            // All valid angles equal: no contrast to normalise.
            _ => 1.0,
        })
        .collect();
    PaperAo { t, theta, range }
}

struct Soa {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
}

/// The smallest angle (degrees) from `p` to its valid neighbours, or infinity: the k = 1 case
/// of [`smallest_angles`], written without branches in the loop (the same tests, combined
/// with `&`, select the candidate's squared cosine or 0).
#[inline]
fn smallest_angle(
    soa: &Soa,
    runs: &crate::index::grid::NeighbourRuns,
    p: Vec3,
    n: Vec3,
    radius: f32,
    band: f32,
) -> f32 {
    let r2 = radius * radius;
    let eps2 = PLANE_EPS * PLANE_EPS;
    let mut best = 0.0f32;
    for run in runs.iter() {
        let (xs, ys, zs) = (
            &soa.x[run.clone()],
            &soa.y[run.clone()],
            &soa.z[run.clone()],
        );
        for ((&x, &y), &z) in xs.iter().zip(ys).zip(zs) {
            let (dx, dy, dz) = (x - p.x, y - p.y, z - p.z);
            let d2 = dx * dx + dy * dy + dz * dz;
            let e = n.x * dx + n.y * dy + n.z * dz;
            let valid = (d2 < r2) & (e > 0.0) & (e <= band) & (e * e > eps2 * d2);
            // d2 > 0 wherever valid holds (e > 0 needs a non-zero offset).
            let c2 = if valid { e * e / d2 } else { 0.0 };
            best = best.max(c2);
        }
    }
    if best > 0.0 {
        mean_angle(&[best])
    } else {
        f32::INFINITY
    }
}

/// Mean of the k smallest angles (degrees) from `p` to its valid neighbours, or infinity.
#[inline]
fn smallest_angles(
    pts: &[Vec3],
    runs: &crate::index::grid::NeighbourRuns,
    p: Vec3,
    n: Vec3,
    radius: f32,
    band: f32,
    k: usize,
) -> f32 {
    let r2 = radius * radius;
    let eps2 = PLANE_EPS * PLANE_EPS;
    // The k largest squared cosines, descending.
    let mut best = [0.0f32; MAX_K_SMALLEST];
    let mut count = 0usize;
    for run in runs.iter() {
        for q in &pts[run.clone()] {
            let d = *q - p;
            let d2 = d.length_squared();
            let e = n.dot(d);
            if d2 < r2 && e > 0.0 && e <= band && e * e > eps2 * d2 {
                let c2 = e * e / d2;
                if count < k {
                    count += 1;
                } else if c2 <= best[k - 1] {
                    continue;
                }
                let mut at = count - 1;
                while at > 0 && best[at - 1] < c2 {
                    best[at] = best[at - 1];
                    at -= 1;
                }
                best[at] = c2;
            }
        }
    }
    if count == 0 {
        return f32::INFINITY;
    }
    mean_angle(&best[..count])
}
