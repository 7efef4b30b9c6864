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

use std::time::{Duration, Instant};

use aobake::ao::raycast::RayScene;
use aobake::bench::rays::{TracerArgs, TracerRays};
use clap::Parser;
use glam::Vec3A;
use obvhs::cwbvh::builder::build_cwbvh_from_tris;
use obvhs::ray::Ray;
use obvhs::rt_triangle::RtTriangle;
use obvhs::triangle::Triangle;
use obvhs::BvhBuildParams;

#[derive(Parser)]
struct Args {
    #[command(flatten)]
    tracer: TracerArgs,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse().tracer;
    let (scene, rays) = args.load()?;
    println!("{}", args.describe(&scene, &rays));
    println!("{}", TracerRays::HEADER);
    let report =
        |name: &str, build: Duration, traced: (Vec<bool>, Duration), reference: Option<&[bool]>| {
            println!("{}", rays.row(name, build, &traced, reference));
            traced.0
        };

    let start = Instant::now();
    let ours = RayScene::triangles(&scene.positions, &scene.triangles)?;
    let ours_build = start.elapsed();
    let t_max = rays.t_max;
    let reference = report(
        "aobake per ray",
        ours_build,
        rays.trace_per_ray(&ours, args.runs),
        None,
    );
    let cut_pairs = rays.trace_cut_pairs(&ours, args.runs);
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
            rays.trace(args.runs, 1, |i, out| {
                let origin = Vec3A::from(rays.origins[i]);
                let dirs = &rays.dirs[i * rays.per_point..][..out.len()];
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
