//! What accuracy costs in time: every estimator setting against a reference, on the
//! closed-form scenes of SPEC section 2 and on real models (`aobake bench accuracy`).
//!
//! Each setting runs on points with known normals (the mesh's), so the table measures the
//! estimators and not the normal estimation. The reference is the closed form where there is
//! one, else raycast against the mesh with [`REFERENCE_RAYS`] rays.

use std::time::Instant;

use glam::Vec3;

use crate::ao::{self, horizon, raycast::RayScene};
use crate::geometry::spacing;
use crate::index::{Grid, Pyramid};
use crate::plan::BakeError;
use crate::progress::Silent;

/// Rays of the reference where no closed form exists.
pub const REFERENCE_RAYS: usize = 4096;

/// One estimator setting of the table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Setting {
    /// The paper's method at its default radius (3 spacings): it cannot take the scene's r.
    Paper,
    Horizon {
        sectors: usize,
    },
    /// Raycast against splats over the points (what a point cloud allows).
    RaycastSplats {
        rays: usize,
    },
    /// Raycast against the mesh (what a mesh input gets).
    RaycastMesh {
        rays: usize,
    },
}

impl Setting {
    pub fn label(&self) -> String {
        match self {
            Setting::Paper => "paper".into(),
            Setting::Horizon { sectors } => format!("horizon S={sectors}"),
            Setting::RaycastSplats { rays } => format!("raycast splats K={rays}"),
            Setting::RaycastMesh { rays } => format!("raycast mesh K={rays}"),
        }
    }

    /// The settings of the bench (issue 3): paper; horizon S = 4, 8, 16; raycast K = 16 to 1024.
    pub fn table() -> Vec<Setting> {
        let mut v = vec![Setting::Paper];
        v.extend([4, 8, 16].map(|sectors| Setting::Horizon { sectors }));
        v.extend([16, 64, 256, 1024].map(|rays| Setting::RaycastSplats { rays }));
        v.extend([16, 64, 256, 1024].map(|rays| Setting::RaycastMesh { rays }));
        v
    }
}

/// Runs a setting on `points` with unit `normals`; the mesh is needed for `RaycastMesh`.
/// Returns the AO per point and the seconds of index plus estimator.
pub fn run_setting(
    setting: Setting,
    points: &[Vec3],
    normals: &[Vec3],
    mesh: Option<(&[Vec3], &[[u32; 3]])>,
    radius: f32,
    seed: u64,
) -> Result<(Vec<f32>, f64), BakeError> {
    let start = Instant::now();
    let ao = match setting {
        Setting::Paper => {
            let knn = spacing::knn_grid(points, 8)?;
            let s = spacing::median_spacing(points, &knn).unwrap_or(radius * 1e-3);
            let r = crate::plan::DEFAULT_PAPER_RADIUS_SCALE * s;
            let grid = Grid::build(points, r)?;
            ao::paper::paper_ao(&grid, normals, r, &Default::default(), &Silent)?.t
        }
        Setting::Horizon { sectors } => {
            let knn = spacing::knn_grid(points, 8)?;
            let s = spacing::median_spacing(points, &knn).unwrap_or(radius * 1e-3);
            let pyramid = Pyramid::build(points, s, radius)?;
            horizon::horizon_ao(&pyramid, points, normals, radius, sectors, false, &Silent)?.ao
        }
        Setting::RaycastSplats { rays } => {
            let knn = spacing::knn_grid(points, ao::raycast::SPLAT_K + 1)?;
            let radii = ao::raycast::splat_radii(points, &knn);
            let scene = RayScene::splats(points, normals, &radii);
            ao::raycast::raycast_ao(&scene, points, normals, radius, rays, seed, false, &Silent)?.ao
        }
        Setting::RaycastMesh { rays } => {
            let (v, t) = mesh.ok_or_else(|| {
                BakeError::BadOption("raycast against the mesh needs a mesh".into())
            })?;
            let scene = RayScene::triangles(v, t)?;
            ao::raycast::raycast_ao(&scene, points, normals, radius, rays, seed, false, &Silent)?.ao
        }
    };
    Ok((ao, start.elapsed().as_secs_f64()))
}

/// Errors of an estimate against a reference, over the same points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Errors {
    pub mae: f64,
    pub rmse: f64,
    pub max: f64,
    pub spearman: f64,
}

impl Errors {
    pub fn of(estimate: &[f32], reference: &[f32]) -> Errors {
        let n = estimate.len().max(1) as f64;
        let mut abs_sum = 0.0;
        let mut sq_sum = 0.0;
        let mut max: f64 = 0.0;
        for (a, b) in estimate.iter().zip(reference) {
            let e = (*a as f64 - *b as f64).abs();
            abs_sum += e;
            sq_sum += e * e;
            max = max.max(e);
        }
        Errors {
            mae: abs_sum / n,
            rmse: (sq_sum / n).sqrt(),
            max,
            spearman: spearman(estimate, reference),
        }
    }

    /// Errors after the least-squares affine map of `estimate` onto `reference` (for the
    /// paper's min-max normalised values, which only rank points).
    pub fn after_affine_fit(estimate: &[f32], reference: &[f32]) -> Errors {
        let n = estimate.len().max(1) as f64;
        let mx = estimate.iter().map(|&x| x as f64).sum::<f64>() / n;
        let my = reference.iter().map(|&y| y as f64).sum::<f64>() / n;
        let (mut sxy, mut sxx) = (0.0, 0.0);
        for (x, y) in estimate.iter().zip(reference) {
            sxy += (*x as f64 - mx) * (*y as f64 - my);
            sxx += (*x as f64 - mx).powi(2);
        }
        let a = if sxx > 0.0 { sxy / sxx } else { 0.0 };
        let fitted: Vec<f32> = estimate
            .iter()
            .map(|&x| (my + a * (x as f64 - mx)) as f32)
            .collect();
        Errors::of(&fitted, reference)
    }
}

fn ranks(v: &[f32]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && v[idx[j + 1]] == v[idx[i]] {
            j += 1;
        }
        let mean = (i + j) as f64 / 2.0;
        for &k in &idx[i..=j] {
            r[k] = mean;
        }
        i = j + 1;
    }
    r
}

/// Spearman's rank correlation (ties get their mean rank); 1 when both are constant and
/// equal in rank, 0 when only one is constant.
pub fn spearman(a: &[f32], b: &[f32]) -> f64 {
    let (ra, rb) = (ranks(a), ranks(b));
    let n = ra.len().max(1) as f64;
    let ma = ra.iter().sum::<f64>() / n;
    let mb = rb.iter().sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in ra.iter().zip(&rb) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    if saa == 0.0 && sbb == 0.0 {
        1.0
    } else if saa == 0.0 || sbb == 0.0 {
        0.0
    } else {
        sab / (saa * sbb).sqrt()
    }
}
