//! `aobake bench rays`: raycast throughput, occlusion rays per second against a mesh (the BVH
//! built before the clock starts), the figure compared with Embree by scripts/bench_embree.py.

use std::path::PathBuf;
use std::time::Instant;

use super::{read_mesh, BenchError, Writers};
use crate::ao::raycast::{raycast_ao, RayJob, RayScene};
use crate::progress::Silent;

/// What to measure.
#[derive(Debug, Clone)]
pub struct RaysParams {
    /// The mesh to sample and to cast against.
    pub model: PathBuf,
    /// Points sampled on the mesh, each casting `rays` rays.
    pub points: usize,
    pub rays: usize,
    /// Ray length as a fraction of the bounding-box diagonal; `f32::INFINITY`: unbounded.
    pub radius: f32,
    /// Runs (the best is reported; at least one runs).
    pub runs: usize,
}

/// Writes one JSON line to `out.table`: the model, the ray count and length, the BVH build
/// time, the best run's seconds and rays per second, the mean AO and the threads.
pub fn run(params: &RaysParams, out: Writers<'_>) -> Result<(), BenchError> {
    let RaysParams {
        model,
        points,
        rays,
        radius,
        runs,
    } = params;
    let (points, rays) = (*points, *rays);
    let scene = read_mesh(model, "the ray bench needs a mesh")?;
    let samples = crate::geometry::sampling::sample_mesh(&scene, points, 1)?;
    let diag = crate::geometry::diagonal(&scene.positions);
    let r = if *radius == f32::INFINITY {
        f32::INFINITY
    } else {
        radius * diag
    };
    let build = Instant::now();
    let rs = RayScene::triangles(&scene.positions, &scene.triangles)?;
    let build_s = build.elapsed().as_secs_f64();
    let mut best = f64::INFINITY;
    let mut mean_ao = 0.0;
    for _ in 0..(*runs).max(1) {
        let start = Instant::now();
        let ao = raycast_ao(
            &rs,
            &RayJob {
                points: &samples.positions,
                normals: &samples.normals,
                radius: r,
                rays,
                seed: 1,
            },
            false,
            &Silent,
        )?;
        best = best.min(start.elapsed().as_secs_f64());
        mean_ao = ao.ao.iter().map(|a| *a as f64).sum::<f64>() / ao.ao.len() as f64;
    }
    let total = (points * rays) as f64;
    writeln!(
        out.table,
        "{}",
        serde_json::json!({
            "model": model.display().to_string(),
            "triangles": scene.triangles.len(),
            "points": points,
            "rays_per_point": rays,
            "radius": if r.is_finite() { serde_json::json!(r) } else { serde_json::json!("inf") },
            "bvh_build_seconds": build_s,
            "seconds": best,
            "rays_per_second": total / best,
            "mean_ao": mean_ao,
            "threads": rayon::current_num_threads(),
        })
    )?;
    Ok(())
}
