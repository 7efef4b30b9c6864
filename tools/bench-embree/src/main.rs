//! aobake's raycast against native Embree 3 on the same occlusion rays: the comparison issue 22
//! asks for, in place of the Python wrapper `embreex` (docs/benchmarks.md, "Raycast against
//! native Embree").
//!
//! The rays are `aobake::bench::rays::TracerRays`, as examples/bench_bvh_crates.rs traces
//! them: the mesh sampled uniformly by area (seed 1), each point casting K of aobake's
//! cosine-weighted rays from `p + 1e-5 diag n`, up to a quarter of the diagonal, points in grid
//! order, all made before the clock starts; both BVHs are built before it too.
//! Rayon runs tasks of 256 points over all cores (`RAYON_NUM_THREADS=1` for one). Tracers:
//!
//! - `aobake cut+pairs`: the estimator's path (each point's cut of the tree, then its rays two
//!   at a time, `RayScene::origin_cut` and `RayScene::occluded_n`);
//! - `aobake per ray`: each ray alone from the root (`RayScene::occluded`), the reference;
//! - `embree occluded1M`: `rtcOccluded1M` over the rays of `--points-per-call` points a call,
//!   with the incoherent flag (the stream API Embree recommends for secondary rays), with its
//!   BVH built at medium quality and at high.
//!
//! Each prints its build time, the best of `--runs` trace times, rays per second, the fraction
//! occluded, and on how many rays it differs from the reference (rays that graze an edge).
//!
//!     cargo run --release --manifest-path tools/bench-embree/Cargo.toml -- \
//!         [--model assets/bunny.ply] [--points 100000] [--rays 64] [--runs 3]

use std::time::Instant;

use anyhow::{ensure, Context};
use aobake::ao::raycast::RayScene;
use aobake::bench::rays::{TracerArgs, TracerRays};
use clap::Parser;
use embree3::sys;
use glam::Vec3;

#[derive(Parser)]
struct Args {
    #[command(flatten)]
    tracer: TracerArgs,
    /// Points whose rays go to Embree in one `rtcOccluded1M` call.
    #[arg(long, default_value_t = 16)]
    points_per_call: usize,
    /// Run only one side (to profile it alone, e.g. under `perf stat`); the reference
    /// (`aobake per ray`) runs always.
    #[arg(long, value_enum)]
    only: Option<Side>,
}

#[derive(Clone, Copy, PartialEq, clap::ValueEnum)]
enum Side {
    Aobake,
    Embree,
}

/// An Embree device and its committed scene of one triangle mesh.
struct Embree {
    device: sys::RTCDevice,
    scene: sys::RTCScene,
}

// SAFETY: a committed Embree scene may be queried from any number of threads at once (Embree's
// API documentation, rtcIntersect/rtcOccluded); it is released once, in Drop.
unsafe impl Send for Embree {}
unsafe impl Sync for Embree {}

impl Embree {
    fn build(
        positions: &[Vec3],
        triangles: &[[u32; 3]],
        quality: sys::RTCBuildQuality,
    ) -> anyhow::Result<Embree> {
        // SAFETY: plain Embree calls in the order its tutorials make them; the buffers Embree
        // allocates are written within their item counts (it pads the vertex buffer itself).
        unsafe {
            let device = sys::rtcNewDevice(c"verbose=0".as_ptr());
            ensure!(!device.is_null(), "rtcNewDevice failed");
            let scene = sys::rtcNewScene(device);
            sys::rtcSetSceneBuildQuality(scene, quality);
            let geometry = sys::rtcNewGeometry(device, sys::RTCGeometryType::TRIANGLE);
            sys::rtcSetGeometryBuildQuality(geometry, quality);
            let vertices = sys::rtcSetNewGeometryBuffer(
                geometry,
                sys::RTCBufferType::VERTEX,
                0,
                sys::RTCFormat::FLOAT3,
                12,
                positions.len(),
            ) as *mut [f32; 3];
            let indices = sys::rtcSetNewGeometryBuffer(
                geometry,
                sys::RTCBufferType::INDEX,
                0,
                sys::RTCFormat::UINT3,
                12,
                triangles.len(),
            ) as *mut [u32; 3];
            ensure!(
                !vertices.is_null() && !indices.is_null(),
                "rtcSetNewGeometryBuffer failed"
            );
            for (i, p) in positions.iter().enumerate() {
                vertices.add(i).write(p.to_array());
            }
            for (i, t) in triangles.iter().enumerate() {
                indices.add(i).write(*t);
            }
            sys::rtcCommitGeometry(geometry);
            sys::rtcAttachGeometry(scene, geometry);
            sys::rtcReleaseGeometry(geometry);
            sys::rtcCommitScene(scene);
            Ok(Embree { device, scene })
        }
    }

    /// Whether each of `rays`' rays of `points` points from `first` on is occluded, by one
    /// `rtcOccluded1M` call.
    fn occluded(
        &self,
        rays: &TracerRays,
        first: usize,
        out: &mut [bool],
        stream: &mut Vec<sys::RTCRay>,
    ) {
        let k = rays.per_point;
        stream.clear();
        for (slot, _) in out.iter().enumerate() {
            let (o, d) = (rays.origins[first + slot / k], rays.dirs[first * k + slot]);
            stream.push(sys::RTCRay {
                org_x: o.x,
                org_y: o.y,
                org_z: o.z,
                tnear: 0.0,
                dir_x: d.x,
                dir_y: d.y,
                dir_z: d.z,
                time: 0.0,
                tfar: rays.t_max,
                mask: u32::MAX,
                id: slot as u32,
                flags: 0,
            });
        }
        let mut context = sys::RTCIntersectContext {
            flags: sys::RTCIntersectContextFlags::INCOHERENT,
            filter: None,
            instID: [u32::MAX],
        };
        // SAFETY: `stream` holds `len` initialised rays with the stride of `RTCRay`; the
        // scene is committed and lives as long as `self`.
        unsafe {
            sys::rtcOccluded1M(
                self.scene,
                &mut context,
                stream.as_mut_ptr(),
                stream.len() as u32,
                std::mem::size_of::<sys::RTCRay>(),
            );
        }
        // An occluded ray's tfar is set to -inf.
        for (hit, ray) in out.iter_mut().zip(stream.iter()) {
            *hit = ray.tfar == f32::NEG_INFINITY;
        }
    }
}

impl Drop for Embree {
    fn drop(&mut self) {
        // SAFETY: each handle was made by `build` and is released once.
        unsafe {
            sys::rtcReleaseScene(self.scene);
            sys::rtcReleaseDevice(self.device);
        }
    }
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    ensure!(
        args.points_per_call > 0,
        "--points-per-call must be positive"
    );
    let (scene, rays) = args.tracer.load()?;
    println!("{}", args.tracer.describe(&scene, &rays));
    println!("{}", TracerRays::HEADER);

    let start = Instant::now();
    let ours = RayScene::triangles(&scene.positions, &scene.triangles)?;
    let ours_build = start.elapsed();
    let per_ray = rays.trace_per_ray(&ours, args.tracer.runs);
    println!("{}", rays.row("aobake per ray", ours_build, &per_ray, None));
    let reference = per_ray.0;
    if args.only != Some(Side::Embree) {
        let cut_pairs = rays.trace_cut_pairs(&ours, args.tracer.runs);
        let row = rays.row("aobake cut+pairs", ours_build, &cut_pairs, Some(&reference));
        println!("{row}");
    }
    if args.only == Some(Side::Aobake) {
        return Ok(());
    }
    for (name, quality) in [
        ("medium", sys::RTCBuildQuality::MEDIUM),
        ("high", sys::RTCBuildQuality::HIGH),
    ] {
        let start = Instant::now();
        let embree = Embree::build(&scene.positions, &scene.triangles, quality)
            .context("building the Embree scene")?;
        let build = start.elapsed();
        let traced = rays.trace(args.tracer.runs, args.points_per_call, |first, out| {
            STREAM.with_borrow_mut(|stream| embree.occluded(&rays, first, out, stream));
        });
        let tracer = format!(
            "embree occluded1M, {name} build, {} points a call",
            args.points_per_call
        );
        println!("{}", rays.row(&tracer, build, &traced, Some(&reference)));
    }
    Ok(())
}

thread_local! {
    /// Each thread's ray stream, reused from call to call.
    static STREAM: std::cell::RefCell<Vec<sys::RTCRay>> = const { std::cell::RefCell::new(Vec::new()) };
}
