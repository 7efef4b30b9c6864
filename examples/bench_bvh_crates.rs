//! aobake's BVH against a well-kept Rust BVH crate, `obvhs` (a PLOC-built compressed 8-wide
//! BVH with SIMD traversal), on the same occlusion rays: the measurement issue 3 asks for before
//! keeping a BVH of our own (docs/benchmarks.md, "Our BVH against obvhs").
//!
//! The mesh is sampled uniformly by area (aobake's sampler, seed 1); each point casts K
//! cosine-weighted rays (aobake's ray set, rotated per point) from `p + 1e-5 diag n`, up to a
//! quarter of the diagonal, as `scripts/bench_embree.py` does. The rays are generated before
//! the clock starts and every tracer reads the same ones, points in grid order, rayon over all
//! cores. Tracers:
//!
//! - `aobake cut+pairs`: the estimator's path (each point's cut of the tree, then its rays two
//!   at a time, `RayScene::origin_cut` and `RayScene::occluded_n`);
//! - `aobake per ray`: each ray alone from the root (`RayScene::occluded`);
//! - `obvhs <preset>`: `CwBvh::ray_traverse_miss` with obvhs's own triangle tests (its plain
//!   `Triangle` and its precomputed `RtTriangle`), triangles reordered to the BVH's primitive
//!   order, for three of its build presets (built with its `parallel` feature).
//!
//! Each prints its build time, the best of `--runs` trace times, rays per second, and how many
//! rays it finds occluded (the tracers must agree but for rays that graze an edge: the count of
//! rays on which each differs from `aobake per ray` is printed too).
//!
//!     cargo run --release --example bench_bvh_crates -- [--model assets/bunny.ply]
//!         [--points 100000] [--rays 64] [--runs 3]

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use aobake::ao::raycast::{rotation, Ignore, RayScene, RaySet, Turn};
use aobake::geometry::tangent_basis;
use aobake::index::bvh4::OriginCut;
use aobake::index::Grid;
use clap::Parser;
use glam::{Vec3, Vec3A};
use obvhs::cwbvh::builder::build_cwbvh_from_tris;
use obvhs::ray::Ray;
use obvhs::rt_triangle::RtTriangle;
use obvhs::triangle::Triangle;
use obvhs::BvhBuildParams;
use rayon::prelude::*;

#[derive(Parser)]
struct Args {
    #[arg(long, default_value = "assets/bunny.ply")]
    model: PathBuf,
    #[arg(long, default_value_t = 100_000)]
    points: usize,
    #[arg(long, default_value_t = 64)]
    rays: usize,
    /// Ray length as a fraction of the bounding-box diagonal.
    #[arg(long, default_value_t = 0.25)]
    radius: f32,
    /// Trace runs per tracer (the best is reported).
    #[arg(long, default_value_t = 3)]
    runs: usize,
}

/// Points per parallel task.
const POINTS_PER_TASK: usize = 256;

/// The rays every tracer reads: per point an origin, per point `rays` directions.
struct Rays {
    origins: Vec<Vec3>,
    dirs: Vec<Vec3>,
    per_point: usize,
    t_max: f32,
}

impl Rays {
    fn of_point(&self, i: usize) -> (Vec3, &[Vec3]) {
        let k = self.per_point;
        (self.origins[i], &self.dirs[i * k..(i + 1) * k])
    }

    /// Per ray whether it is occluded, traced by `trace(origin, dirs, out)` point by point, and
    /// the best time of `runs`.
    fn trace(
        &self,
        runs: usize,
        trace: impl Fn(Vec3, &[Vec3], &mut [bool]) + Sync,
    ) -> (Vec<bool>, Duration) {
        let mut hits = vec![false; self.dirs.len()];
        let mut best = Duration::MAX;
        for _ in 0..runs.max(1) {
            let start = Instant::now();
            hits.par_chunks_mut(POINTS_PER_TASK * self.per_point)
                .enumerate()
                .for_each(|(task, out)| {
                    for (j, out) in out.chunks_mut(self.per_point).enumerate() {
                        let (origin, dirs) = self.of_point(task * POINTS_PER_TASK + j);
                        trace(origin, dirs, out);
                    }
                });
            best = best.min(start.elapsed());
        }
        (hits, best)
    }
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let scene = aobake::io::read_path(&args.model)?;
    if !scene.is_mesh() {
        bail!("{}: the bench needs a mesh", args.model.display());
    }
    let samples = aobake::geometry::sampling::sample_mesh(&scene, args.points, 1)?;
    let diag = aobake::geometry::diagonal(&scene.positions);
    let rays = make_rays(&samples.positions, &samples.normals, diag, &args)?;
    let total = rays.dirs.len();
    println!(
        "{}: {} triangles, {} points x {} rays, length {:.4} ({} threads)",
        args.model.display(),
        scene.triangles.len(),
        rays.origins.len(),
        rays.per_point,
        rays.t_max,
        rayon::current_num_threads()
    );
    println!(
        "| tracer | build (s) | trace (s) | M rays/s | occluded | differ from `aobake per ray` |"
    );
    println!("|---|---:|---:|---:|---:|---:|");
    let report = |name: &str,
                  build: Duration,
                  (hits, time): (Vec<bool>, Duration),
                  reference: Option<&[bool]>| {
        let occluded = hits.iter().filter(|h| **h).count();
        let differ = reference.map_or(0, |r| r.iter().zip(&hits).filter(|(a, b)| a != b).count());
        println!(
            "| {name} | {:.3} | {:.3} | {:.2} | {:.4} | {differ} |",
            build.as_secs_f64(),
            time.as_secs_f64(),
            total as f64 / time.as_secs_f64() / 1e6,
            occluded as f64 / total as f64,
        );
        hits
    };

    let start = Instant::now();
    let ours = RayScene::triangles(&scene.positions, &scene.triangles)?;
    let ours_build = start.elapsed();
    let t_max = rays.t_max;
    let per_ray = rays.trace(args.runs, |o, dirs, out| {
        for (d, hit) in dirs.iter().zip(out) {
            *hit = ours.occluded(o, *d, t_max, &Ignore::NOTHING);
        }
    });
    let reference = report("aobake per ray", ours_build, per_ray, None);
    let cut_pairs = rays.trace(args.runs, |o, dirs, out| {
        let mut cut = OriginCut::default();
        ours.origin_cut(o, t_max, &mut cut);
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
    });
    report("aobake cut+pairs", ours_build, cut_pairs, Some(&reference));

    let tris: Vec<Triangle> = scene
        .triangles
        .iter()
        .map(|t| {
            let v = |i: u32| Vec3A::from(scene.positions[i as usize]);
            Triangle {
                v0: v(t[0]),
                v1: v(t[1]),
                v2: v(t[2]),
            }
        })
        .collect();
    for (name, params) in [
        ("fast_build", BvhBuildParams::fast_build()),
        ("medium_build", BvhBuildParams::medium_build()),
        ("slow_build", BvhBuildParams::slow_build()),
    ] {
        let start = Instant::now();
        let bvh = build_cwbvh_from_tris(&tris, params, &mut Duration::default());
        // In the BVH's primitive order, as obvhs's own examples do (no index lookup per
        // test), both as plain triangles and as its precomputed `RtTriangle`s (the form its
        // demoscene example traces).
        let ordered: Vec<Triangle> = bvh
            .primitive_indices
            .iter()
            .map(|&i| tris[i as usize])
            .collect();
        let build = start.elapsed();
        let precomputed: Vec<RtTriangle> = ordered.iter().map(RtTriangle::from).collect();
        let trace = |intersect: &(dyn Fn(&Ray, usize) -> f32 + Sync)| {
            rays.trace(args.runs, |o, dirs, out| {
                let origin = Vec3A::from(o);
                for (d, hit) in dirs.iter().zip(out) {
                    let ray = Ray::new(origin, Vec3A::from(*d), 0.0, t_max);
                    *hit = !bvh.ray_traverse_miss(ray, intersect);
                }
            })
        };
        let plain = trace(&|ray, id| ordered[id].intersect(ray));
        report(
            &format!("obvhs {name}, Triangle"),
            build,
            plain,
            Some(&reference),
        );
        let rt = trace(&|ray, id| precomputed[id].intersect(ray));
        report(
            &format!("obvhs {name}, RtTriangle"),
            build,
            rt,
            Some(&reference),
        );
    }
    Ok(())
}

/// The points in grid order (a 64th of the diagonal, as the estimator orders them), and their
/// rays: aobake's cosine-weighted set, rotated per point (seed 1).
fn make_rays(points: &[Vec3], normals: &[Vec3], diag: f32, args: &Args) -> anyhow::Result<Rays> {
    let order = Grid::build(points, diag / 64.0)
        .context("ordering the points")?
        .order()
        .to_vec();
    let set = RaySet::new(args.rays);
    let mut origins = Vec::with_capacity(points.len());
    let mut dirs = Vec::with_capacity(points.len() * args.rays);
    for (k, &i) in order.iter().enumerate() {
        let (p, n) = (points[i as usize], normals[i as usize]);
        let (t1, t2) = tangent_basis(n);
        origins.push(p + n * (1e-5 * diag));
        let turn = Turn::of(rotation(1, k));
        dirs.extend((0..args.rays).map(|j| set.direction((n, t1, t2), j, turn)));
    }
    Ok(Rays {
        origins,
        dirs,
        per_point: args.rays,
        t_max: args.radius * diag,
    })
}
