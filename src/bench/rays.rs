//! `aobake bench rays`: raycast throughput, occlusion rays per second against a mesh (the BVH
//! built before the clock starts), the figure compared with Embree by scripts/bench_embree.py.
//!
//! Also [`TracerRays`], the one set of occlusion rays that the tracer comparisons trace with
//! every tracer (examples/bench_bvh_crates.rs against obvhs, tools/bench-embree against native
//! Embree).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use glam::Vec3;
use rayon::prelude::*;

use super::{read_mesh, BenchError, Writers};
use crate::ao::raycast::{raycast_ao, rotation, Ignore, RayJob, RayScene, RaySet, Turn};
use crate::geometry::tangent_basis;
use crate::index::bvh4::OriginCut;
use crate::index::Grid;
use crate::progress::Silent;
use crate::scene::Scene;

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

/// The tracer comparisons' options, flattened into each program's parser.
#[derive(Debug, Clone, clap::Args)]
pub struct TracerArgs {
    /// The mesh to sample and to trace against.
    #[arg(long, default_value = "assets/bunny.ply")]
    pub model: PathBuf,
    /// Points sampled on the mesh.
    #[arg(long, default_value_t = 100_000)]
    pub points: usize,
    /// Rays per point.
    #[arg(long, default_value_t = 64)]
    pub rays: usize,
    /// Ray length as a fraction of the bounding-box diagonal.
    #[arg(long, default_value_t = 0.25)]
    pub radius: f32,
    /// Trace runs per tracer (the best is reported).
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
}

impl TracerArgs {
    /// The mesh, and its rays as [`TracerRays::on_mesh`] makes them.
    pub fn load(&self) -> Result<(Scene, TracerRays), BenchError> {
        let scene = read_mesh(&self.model, "the tracers need triangles to trace against")?;
        let rays = TracerRays::on_mesh(&scene, self.points, self.rays, self.radius)?;
        Ok((scene, rays))
    }

    /// The line that heads a comparison's table: the mesh, the rays and the threads.
    pub fn describe(&self, scene: &Scene, rays: &TracerRays) -> String {
        format!(
            "{}: {} triangles, {} points x {} rays, length {:.4} ({} threads)",
            self.model.display(),
            scene.triangles.len(),
            rays.origins.len(),
            rays.per_point,
            rays.t_max,
            rayon::current_num_threads()
        )
    }
}

/// Points per parallel task of [`TracerRays::trace`].
const POINTS_PER_TASK: usize = 256;

/// Occlusion rays made before any clock starts: the mesh sampled uniformly by area (seed 1),
/// the points in grid order (a 64th of the diagonal, as the estimator orders them), each
/// casting `per_point` of aobake's cosine-weighted rays (rotated per point, seed 1) from
/// `p + 1e-5 diag n`, `t_max` long.
pub struct TracerRays {
    pub origins: Vec<Vec3>,
    pub dirs: Vec<Vec3>,
    pub per_point: usize,
    pub t_max: f32,
}

impl TracerRays {
    /// `points` points of `scene`'s mesh, `per_point` rays each, `radius` diagonals long.
    pub fn on_mesh(
        scene: &Scene,
        points: usize,
        per_point: usize,
        radius: f32,
    ) -> Result<TracerRays, BenchError> {
        let samples = crate::geometry::sampling::sample_mesh(scene, points, 1)?;
        let diag = crate::geometry::diagonal(&scene.positions);
        let grid = Grid::build(&samples.positions, diag / 64.0)?;
        let set = RaySet::new(per_point);
        let mut origins = Vec::with_capacity(points);
        let mut dirs = Vec::with_capacity(points * per_point);
        for (k, &i) in grid.order().iter().enumerate() {
            let (p, n) = (samples.positions[i as usize], samples.normals[i as usize]);
            let (t1, t2) = tangent_basis(n);
            origins.push(p + n * (1e-5 * diag));
            let turn = Turn::of(rotation(1, k));
            dirs.extend((0..per_point).map(|j| set.direction((n, t1, t2), j, turn)));
        }
        Ok(TracerRays {
            origins,
            dirs,
            per_point,
            t_max: radius * diag,
        })
    }

    /// Per ray whether it is occluded, as `trace(first point, out)` answers for runs of up to
    /// `group` points (`out`: their rays' slots), over rayon tasks of 256 points; and the best
    /// time of `runs`.
    pub fn trace(
        &self,
        runs: usize,
        group: usize,
        trace: impl Fn(usize, &mut [bool]) + Sync,
    ) -> (Vec<bool>, Duration) {
        let mut hits = vec![false; self.dirs.len()];
        let mut best = Duration::MAX;
        let k = self.per_point;
        let group = group.max(1);
        for _ in 0..runs.max(1) {
            let start = Instant::now();
            hits.par_chunks_mut(POINTS_PER_TASK * k)
                .enumerate()
                .for_each(|(task, out)| {
                    for (g, out) in out.chunks_mut(group * k).enumerate() {
                        trace(task * POINTS_PER_TASK + g * group, out);
                    }
                });
            best = best.min(start.elapsed());
        }
        (hits, best)
    }

    /// [`TracerRays::trace`] with our tracer, each ray alone from the root
    /// (`RayScene::occluded`).
    pub fn trace_per_ray(&self, ours: &RayScene, runs: usize) -> (Vec<bool>, Duration) {
        let k = self.per_point;
        self.trace(runs, 1, |i, out| {
            for (j, hit) in out.iter_mut().enumerate() {
                let d = self.dirs[i * k + j];
                *hit = ours.occluded(self.origins[i], d, self.t_max, &Ignore::NOTHING);
            }
        })
    }

    /// [`TracerRays::trace`] with the estimator's path: each point's cut of the tree, then its
    /// rays two at a time (`RayScene::origin_cut`, `RayScene::occluded_n`).
    pub fn trace_cut_pairs(&self, ours: &RayScene, runs: usize) -> (Vec<bool>, Duration) {
        let k = self.per_point;
        self.trace(runs, 1, |i, out| {
            let dirs = &self.dirs[i * k..i * k + out.len()];
            let mut cut = OriginCut::default();
            ours.origin_cut(self.origins[i], self.t_max, &mut cut);
            let mut pairs = dirs.chunks_exact(2);
            let mut at = 0;
            for pair in pairs.by_ref() {
                let [a, b] = ours.occluded_n(&cut, [pair[0], pair[1]], &Ignore::NOTHING);
                (out[at], out[at + 1]) = (a, b);
                at += 2;
            }
            for d in pairs.remainder() {
                [out[at]] = ours.occluded_n(&cut, [*d], &Ignore::NOTHING);
            }
        })
    }

    /// A markdown row: the tracer, its build and trace times, rays per second, the fraction
    /// occluded, and on how many rays it differs from `reference`.
    pub fn row(
        &self,
        tracer: &str,
        build: Duration,
        (hits, time): &(Vec<bool>, Duration),
        reference: Option<&[bool]>,
    ) -> String {
        let total = self.dirs.len() as f64;
        let occluded = hits.iter().filter(|h| **h).count() as f64;
        let differ = reference.map_or(0, |r| r.iter().zip(hits).filter(|(a, b)| a != b).count());
        format!(
            "| {tracer} | {:.3} | {:.3} | {:.2} | {:.4} | {differ} |",
            build.as_secs_f64(),
            time.as_secs_f64(),
            total / time.as_secs_f64() / 1e6,
            occluded / total,
        )
    }

    /// The header of [`TracerRays::row`]'s table.
    pub const HEADER: &'static str = "| tracer | build (s) | trace (s) | M rays/s | occluded | differ from `aobake per ray` |\n|---|---:|---:|---:|---:|---:|";
}
