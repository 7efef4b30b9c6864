//! The GPU path (issue 5): every shader validates without a GPU; the paper kernel equals the
//! CPU path within the tolerance stated in docs/gpu.md; `--device` decides as
//! documented and a failing device never fails a job.
//!
//! Tests that need an adapter skip, saying so, only when there is none at all (CI installs
//! lavapipe, a Vulkan driver on the CPU, so they run there).

mod common;

use std::path::PathBuf;

use aobake::ao::paper::{self, PaperAo, PaperParams};
use aobake::ao::Method;
use aobake::geometry::sampling;
use aobake::gpu::{self, GpuContext, GpuError, Kernel};
use aobake::index::spacing;
use aobake::index::Grid;
use aobake::options::{BakeOptions, DeviceChoice};
use aobake::plan::{bake, Baked, StageName};
use aobake::progress::Silent;
use common::gpu::{gpu, repo_path};
use common::scenes;
use glam::{DVec3, Vec3};

fn bunny_path() -> PathBuf {
    repo_path("assets/bunny.ply")
}

/// Every file in shaders/.
fn shader_files() -> Vec<String> {
    let mut out: Vec<String> = std::fs::read_dir(repo_path("shaders"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|name| name.ends_with(".wgsl"))
        .collect();
    out.sort();
    out
}

/// The WGSL `kernel`'s driver compiles (shaders/common.wgsl, then its own file), parsed.
fn parse(kernel: Kernel) -> naga::Module {
    let src = gpu::shader_source(kernel);
    naga::front::wgsl::parse_str(src)
        .unwrap_or_else(|e| panic!("{}: {}", kernel.file(), e.emit_to_string(src)))
}

fn validate(label: &str, module: &naga::Module) {
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::default(),
    )
    .validate(module)
    .unwrap_or_else(|e| panic!("{label}: {e:?}"));
}

#[test]
fn every_shader_passes_naga_validation() {
    // Exactly the sources the drivers compile, each with every entry point they dispatch.
    for kernel in Kernel::ALL {
        let module = parse(kernel);
        validate(kernel.file(), &module);
        for entry in kernel.entry_points() {
            assert!(
                module.entry_points.iter().any(|e| e.name == *entry),
                "{}: no entry point {entry}",
                kernel.file()
            );
        }
    }
    // The shared file alone (it reads no binding), and no file in shaders/ that no kernel uses.
    let common = std::fs::read_to_string(repo_path("shaders/common.wgsl")).unwrap();
    let module = naga::front::wgsl::parse_str(&common)
        .unwrap_or_else(|e| panic!("common.wgsl: {}", e.emit_to_string(&common)));
    validate("common.wgsl", &module);
    let mut used: Vec<String> = Kernel::ALL.iter().map(|k| k.file().to_string()).collect();
    used.push("common.wgsl".into());
    used.sort();
    assert_eq!(shader_files(), used, "shaders/ against gpu::Kernel::ALL");
}

#[test]
fn shared_wgsl_is_written_once() {
    // cell_hash (the grid kernel fills its table with it, the normals kernel looks cells up
    // with it) and the others of common.wgsl live there alone, and reach each kernel once.
    let common = std::fs::read_to_string(repo_path("shaders/common.wgsl")).unwrap();
    for shared in ["fn cell_hash(", "fn invocation_index(", "struct CellRuns "] {
        assert!(common.contains(shared), "common.wgsl: {shared}");
        for kernel in Kernel::ALL {
            let own =
                std::fs::read_to_string(repo_path(&format!("shaders/{}", kernel.file()))).unwrap();
            assert!(
                !own.contains(shared),
                "{} defines {shared} again",
                kernel.file()
            );
            assert_eq!(gpu::shader_source(kernel).matches(shared).count(), 1);
        }
    }
}

/// The size naga gives struct `name` of `module` (from `file`).
fn struct_size(module: &naga::Module, file: &str, name: &str) -> usize {
    module
        .types
        .iter()
        .find(|(_, t)| t.name.as_deref() == Some(name))
        .map(|(_, t)| t.inner.size(module.to_ctx()) as usize)
        .unwrap_or_else(|| panic!("no struct {name} in {file}"))
}

#[test]
fn wgsl_structs_have_the_sizes_of_the_rust_ones() {
    use aobake::gpu::gpu_data;
    let paper = parse(Kernel::Paper);
    let size = |name: &str| struct_size(&paper, "paper.wgsl", name);
    assert_eq!(
        size("PaperParams"),
        size_of::<gpu_data::PaperParams>(),
        "PaperParams"
    );
    assert_eq!(size("Point"), size_of::<gpu_data::Point>(), "Point");
    assert_eq!(
        size("CellRuns"),
        size_of::<gpu_data::CellRuns>(),
        "CellRuns"
    );
    let raycast = parse(Kernel::Raycast);
    let size = |name: &str| struct_size(&raycast, "raycast.wgsl", name);
    assert_eq!(
        size("RayParams"),
        size_of::<gpu_data::RayParams>(),
        "RayParams"
    );
    assert_eq!(
        size("RayPoint"),
        size_of::<gpu_data::RayPoint>(),
        "RayPoint"
    );
}

/// The bunny sampled to `n` points with the mesh's normals, and the paper's default radius
/// (3 median spacings).
fn bunny(n: usize) -> (Vec<Vec3>, Vec<Vec3>, f32) {
    let scene = aobake::io::read_path(&bunny_path()).unwrap();
    let s = sampling::sample_mesh(&scene, n, 7).unwrap();
    let knn = spacing::knn_grid(&s.positions, 8).unwrap();
    let spacing = spacing::median_spacing(&s.positions, &knn).unwrap();
    (s.positions, s.normals, 3.0 * spacing)
}

/// The tolerance of docs/gpu.md: per point, theta within `THETA_DEG` degrees plus
/// what a few ULP of the squared cosine become through acos (the conversion's slope grows
/// as 1 / sin(theta) near 0); t within `T_ABS`; and at most `TIE_FRACTION` of the points may
/// differ more, for neighbours that sit on a test's boundary (d = r, e = band, e = eps d)
/// within rounding and so count on one side only.
const THETA_DEG: f32 = 1e-3;
const T_ABS: f32 = 1e-4;
const TIE_FRACTION: f64 = 1e-3;

fn theta_tolerance(theta: f32) -> f32 {
    // 8 ULP of c2 = cos^2: d(theta) = d(c2) / (2 cos sin) = 8 eps cos^2 / (2 cos sin).
    let rad = theta.to_radians();
    let slope = 4.0 * f32::EPSILON * rad.cos() / rad.sin().max(1e-6);
    THETA_DEG + slope.to_degrees()
}

/// Counts the points outside the tolerance, and the largest theta difference seen.
fn compare(cpu: &PaperAo, gpu: &PaperAo) -> (usize, f32) {
    assert_eq!(cpu.theta.len(), gpu.theta.len());
    let mut off = 0;
    let mut worst = 0.0f32;
    for i in 0..cpu.theta.len() {
        let theta_ok = match (cpu.theta[i], gpu.theta[i]) {
            (None, None) => true,
            (Some(a), Some(b)) => {
                worst = worst.max((a - b).abs());
                (a - b).abs() <= theta_tolerance(a)
            }
            _ => false,
        };
        if !theta_ok || (cpu.t[i] - gpu.t[i]).abs() > T_ABS {
            off += 1;
        }
    }
    (off, worst)
}

fn assert_parity(label: &str, cpu: &PaperAo, gpu: &PaperAo) {
    let (off, worst) = compare(cpu, gpu);
    let allowed = (cpu.theta.len() as f64 * TIE_FRACTION).floor() as usize;
    eprintln!(
        "{label}: {} points, {off} outside the tolerance (allowed {allowed}), largest |d theta| {worst:e} deg, range cpu {:?} gpu {:?}",
        cpu.theta.len(),
        cpu.range,
        gpu.range
    );
    assert!(off <= allowed, "{label}: {off} points differ");
    match (cpu.range, gpu.range) {
        (Some((a0, a1)), Some((b0, b1))) => {
            assert!(
                (a0 - b0).abs() <= theta_tolerance(a0) && (a1 - b1).abs() <= theta_tolerance(a1),
                "{label}: ranges {:?} vs {:?}",
                cpu.range,
                gpu.range
            );
        }
        (a, b) => assert_eq!(a, b, "{label}: ranges"),
    }
}

fn run_both(
    ctx: &GpuContext,
    positions: &[Vec3],
    normals: &[Vec3],
    radius: f32,
    params: &PaperParams,
) -> (PaperAo, PaperAo) {
    let grid = Grid::build(positions, radius).unwrap();
    let cpu = paper::paper_ao(&grid, normals, radius, params, &Silent).unwrap();
    let (gpu, stats) = gpu::paper::paper_ao(ctx, &grid, normals, radius, params, &Silent).unwrap();
    assert_eq!(stats.chunks, 1);
    (cpu, gpu)
}

#[test]
fn paper_kernel_matches_the_cpu_on_the_bunny() {
    let Some(ctx) = gpu() else { return };
    let (positions, normals, radius) = bunny(100_000);
    for k in [1, 4] {
        let params = PaperParams {
            k_smallest: k,
            ..Default::default()
        };
        let (cpu, gpu) = run_both(&ctx, &positions, &normals, radius, &params);
        let closed = cpu.theta.iter().filter(|t| t.is_some()).count();
        assert!(closed > 10_000, "the bunny has occluded points ({closed})");
        assert_parity(&format!("bunny k={k}"), &cpu, &gpu);
    }
}

#[test]
fn chunks_change_nothing() {
    let Some(ctx) = gpu() else { return };
    let (positions, normals, radius) = bunny(20_000);
    let grid = Grid::build(&positions, radius).unwrap();
    for k in [1, 3] {
        let params = PaperParams {
            k_smallest: k,
            ..Default::default()
        };
        let (whole, one) =
            gpu::paper::paper_ao(&ctx, &grid, &normals, radius, &params, &Silent).unwrap();
        assert_eq!(one.chunks, 1);
        // 64 KiB per buffer: 4096 window points, dozens of chunks.
        let (split, many) =
            gpu::paper::paper_ao_chunked(&ctx, &grid, &normals, radius, &params, &Silent, 65_536)
                .unwrap();
        assert!(many.chunks > 10, "{} chunks", many.chunks);
        // Every point sees the same neighbours in the same order: bit for bit.
        assert_eq!(whole, split, "k={k}");
    }
}

#[test]
fn a_cell_over_the_binding_limit_is_an_error_not_a_panic() {
    let Some(ctx) = gpu() else { return };
    let positions = vec![Vec3::ONE; 1000];
    let normals = vec![Vec3::Y; 1000];
    let grid = Grid::build(&positions, 0.1).unwrap();
    let r = gpu::paper::paper_ao_chunked(
        &ctx,
        &grid,
        &normals,
        0.1,
        &PaperParams::default(),
        &Silent,
        1024,
    );
    assert!(matches!(r, Err(GpuError::TooLarge(_))), "{r:?}");
}

/// SPEC's hard cases: the points, and normals chosen so that some neighbours are above the
/// plane where geometry allows (collinear points with a normal across the line, a tilted
/// normal on the flat grid).
fn hard_cases() -> Vec<(&'static str, Vec<Vec3>, Vec<Vec3>)> {
    let one = vec![Vec3::new(1.0, 2.0, 3.0)];
    let two = vec![Vec3::ZERO, Vec3::new(1.0, 0.0, 0.0)];
    let identical = vec![Vec3::new(5.0, -1.0, 2.0); 10_000];
    let collinear: Vec<Vec3> = (0..1000)
        .map(|i| Vec3::new(i as f32 * 0.1, i as f32 * 0.2, -(i as f32) * 0.05))
        .collect();
    let flat: Vec<Vec3> = (0..2500)
        .map(|i| Vec3::new((i % 50) as f32, 3.0, (i / 50) as f32))
        .collect();
    let tilted = Vec3::new(0.3, 1.0, 0.1).normalize();
    vec![
        ("one", one.clone(), vec![Vec3::Y; 1]),
        (
            "two",
            two.clone(),
            vec![Vec3::new(1.0, 1.0, 0.0).normalize(); 2],
        ),
        ("identical", identical.clone(), vec![Vec3::Y; 10_000]),
        (
            "collinear",
            collinear.clone(),
            vec![Vec3::new(0.0, 0.3, 1.0).normalize(); 1000],
        ),
        ("flat", flat.clone(), vec![Vec3::Y; 2500]),
        ("flat tilted", flat, vec![tilted; 2500]),
    ]
}

#[test]
fn paper_kernel_matches_the_cpu_on_the_hard_cases() {
    let Some(ctx) = gpu() else { return };
    for (name, positions, normals) in hard_cases() {
        let knn = spacing::knn_grid(&positions, 8).unwrap();
        let radius = spacing::median_spacing(&positions, &knn).map_or(1.0, |s| 3.0 * s);
        for k in [1, 4] {
            let params = PaperParams {
                k_smallest: k,
                ..Default::default()
            };
            let (cpu, gpu) = run_both(&ctx, &positions, &normals, radius, &params);
            // So few points that not one may differ.
            let (off, worst) = compare(&cpu, &gpu);
            assert_eq!(off, 0, "{name} k={k}: {off} differ (worst {worst})");
            assert_parity(&format!("{name} k={k}"), &cpu, &gpu);
        }
    }
}

fn bake_with(points: Vec<DVec3>, device: DeviceChoice, method: Method) -> Baked {
    let opts = BakeOptions {
        method,
        device,
        ..Default::default()
    };
    bake(scenes::cloud(points, None), &opts, &Silent).unwrap()
}

/// Every hard case baked through the plan with `method` on the CPU and on the GPU (which must
/// name itself in the report): (name, cpu, gpu).
fn hard_cases_on_both(ctx: &GpuContext, method: Method) -> Vec<(&'static str, Baked, Baked)> {
    hard_cases()
        .into_iter()
        .map(|(name, positions, _)| {
            let world: Vec<DVec3> = positions.iter().map(|p| p.as_dvec3()).collect();
            let on_gpu = bake_with(world.clone(), DeviceChoice::Gpu, method);
            let on_cpu = bake_with(world, DeviceChoice::Cpu, method);
            assert_eq!(on_gpu.report.device, ctx.describe(), "{name}");
            (name, on_cpu, on_gpu)
        })
        .collect()
}

fn ao_stage(b: &Baked) -> serde_json::Value {
    serde_json::to_value(b.report.stage(StageName::Ao).expect("an ao stage")).unwrap()
}

#[test]
fn device_gpu_bakes_on_the_gpu_and_names_it() {
    let Some(ctx) = gpu() else { return };
    let (pts, _) = scenes::sphere(3000, 2.0);
    let on_gpu = bake_with(pts.clone(), DeviceChoice::Gpu, Method::Paper);
    let on_cpu = bake_with(pts, DeviceChoice::Cpu, Method::Paper);
    assert_eq!(on_gpu.report.device, ctx.describe());
    assert!(on_gpu.report.device.starts_with("gpu: "));
    assert_eq!(ao_stage(&on_gpu)["device"], "gpu");
    assert_eq!(on_cpu.report.device, "cpu");
    let worst = on_gpu
        .ao
        .iter()
        .zip(&on_cpu.ao)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= T_ABS, "ao differs by {worst}");
}

#[test]
fn auto_keeps_small_jobs_and_software_adapters_on_the_cpu() {
    let (pts, _) = scenes::sphere(2000, 2.0);
    let b = bake_with(pts, DeviceChoice::Auto, Method::Paper);
    assert_eq!(b.report.device, "cpu");
    assert!(!ao_stage(&b).as_object().unwrap().contains_key("fallback"));
    let Some(ctx) = gpu() else { return };
    let big = aobake::backend::select(
        DeviceChoice::Auto,
        Method::Paper,
        aobake::backend::auto_min_points(),
        gpu::GpuAccess::Preferred,
    );
    match big.primary().adapter() {
        Some(_) => assert!(ctx.is_hardware()),
        None => {
            assert!(!ctx.is_hardware());
            assert_eq!(big.note(), None);
        }
    }
}

#[test]
fn a_lost_device_is_an_error_not_a_panic() {
    // A context of its own: destroying the shared one would fail the other tests.
    if gpu().is_none() {
        return;
    }
    let ctx = GpuContext::new().unwrap();
    let (positions, normals, radius) = bunny(2000);
    let grid = Grid::build(&positions, radius).unwrap();
    let params = PaperParams::default();
    assert!(gpu::paper::paper_ao(&ctx, &grid, &normals, radius, &params, &Silent).is_ok());
    ctx.destroy();
    let r = gpu::paper::paper_ao(&ctx, &grid, &normals, radius, &params, &Silent);
    assert!(
        matches!(r, Err(GpuError::Lost(_) | GpuError::Validation(_))),
        "{r:?}"
    );
}

/// Raycast's tolerance (docs/gpu.md): the rays start from the same numbers, but WGSL's
/// sin and cos are less exact than the CPU's (absolute error up to 2^-11 near +-pi), so a ray
/// that grazes an edge may hit on one side and miss on the other: per point, AO may differ by
/// a few rays out of K; over the cloud the mean difference stays far below one ray.
fn assert_ray_parity(label: &str, rays: usize, cpu: &[f32], gpu: &[f32]) {
    assert_eq!(cpu.len(), gpu.len());
    let diffs: Vec<f32> = cpu.iter().zip(gpu).map(|(a, b)| (a - b).abs()).collect();
    let one_ray = 1.0 / rays as f32;
    let differing = diffs.iter().filter(|d| **d > 0.0).count();
    let over_two_rays = diffs.iter().filter(|d| **d > 2.5 * one_ray).count();
    let mean = diffs.iter().sum::<f32>() / diffs.len().max(1) as f32;
    eprintln!(
        "{label}: {} points, {differing} differ at all, {over_two_rays} by more than two rays, mean |d ao| {mean:e} (one ray {one_ray:e})",
        cpu.len()
    );
    assert!(
        differing as f64 <= 0.05 * cpu.len() as f64,
        "{label}: {differing} differ"
    );
    assert!(
        over_two_rays as f64 <= 0.002 * cpu.len() as f64,
        "{label}: {over_two_rays} by > 2 rays"
    );
    assert!(mean <= 0.05 * one_ray, "{label}: mean {mean}");
}

#[test]
fn raycast_kernel_matches_the_cpu_on_triangles_and_splats() {
    use aobake::ao::raycast::{self, RayJob, RayScene};
    let Some(ctx) = gpu() else { return };
    let mesh = aobake::io::read_path(&bunny_path()).unwrap();
    let s = sampling::sample_mesh(&mesh, 4000, 3).unwrap();
    let verts: Vec<Vec3> = mesh.positions.clone();
    let diag = aobake::geometry::diagonal(&s.positions);
    let radius = 0.25 * diag;
    let rays = 32;
    let triangles = RayScene::triangles(&verts, &mesh.triangles).unwrap();
    let splats = RayScene::own_splats(&s.positions, &s.normals).unwrap();
    // A floor meeting a wall as splats: the wall's splats beside a floor point are met nearer
    // than a splat radius and count (another sheet), which both kernels must decide alike.
    let corner = aobake::geometry::closed_form::floor_and_wall(1.0, 4000, 3).unwrap();
    let corner_splats = RayScene::own_splats(&corner.points, &corner.normals).unwrap();
    // A cube seen from outside as splats (AO 1 everywhere): the disks of a face's neighbour
    // stick out past each edge, centred below the point's plane, and count for neither kernel.
    let cube = aobake::geometry::closed_form::cube_outside(1.0, 4000, 3).unwrap();
    let cube_splats = RayScene::own_splats(&cube.points, &cube.normals).unwrap();
    let shades = true;
    for (label, scene, points, normals, radius, shading) in [
        (
            "triangles",
            &triangles,
            &s.positions,
            &s.normals,
            radius,
            shades,
        ),
        ("splats", &splats, &s.positions, &s.normals, radius, shades),
        (
            "floor and wall splats",
            &corner_splats,
            &corner.points,
            &corner.normals,
            corner.radius,
            shades,
        ),
        (
            "cube splats",
            &cube_splats,
            &cube.points,
            &cube.normals,
            cube.radius,
            !shades,
        ),
    ] {
        let cpu = raycast::raycast_ao(
            scene,
            &RayJob {
                points,
                normals,
                radius,
                rays,
                seed: 9,
            },
            false,
            &Silent,
        )
        .unwrap();
        let job = RayJob {
            points,
            normals,
            radius,
            rays,
            seed: 9,
        };
        let (gpu, stats) = gpu::raycast::raycast_ao(&ctx, scene, &job, &Silent).unwrap();
        assert_eq!(stats.chunks, 1);
        let shaded = cpu.ao.iter().filter(|a| **a < 1.0).count();
        if shading {
            assert!(shaded > 200, "{label}: the scene shades ({shaded})");
        } else {
            // Open everywhere: both kernels exactly, not within the parity's tolerance.
            let gpu_shaded = gpu.ao.iter().filter(|a| **a < 1.0).count();
            assert_eq!((shaded, gpu_shaded), (0, 0), "{label}: (cpu, gpu) shaded");
        }
        assert_ray_parity(label, rays, &cpu.ao, &gpu.ao);
        // Chunks of 64 KiB (1024 points) change nothing.
        let (split, many) =
            gpu::raycast::raycast_ao_chunked(&ctx, scene, &job, &Silent, 65_536).unwrap();
        assert_eq!(many.chunks, 4);
        assert_eq!(split.ao, gpu.ao, "{label}: chunked");
    }
}

#[test]
fn raycast_on_the_gpu_matches_the_cpu_on_the_hard_cases_through_the_plan() {
    let Some(ctx) = gpu() else { return };
    for (name, on_cpu, on_gpu) in hard_cases_on_both(&ctx, Method::Raycast) {
        assert_ray_parity(name, aobake::options::DEFAULT_RAYS, &on_cpu.ao, &on_gpu.ao);
    }
}

/// Horizon's tolerance (docs/gpu.md): the same candidates and weights in f32, and an estimate
/// that is continuous in its inputs (issue 22: no sector border, shell edge or radius cuts a
/// contribution off), so a device that fuses or rounds the arithmetic differently moves the AO
/// by about its rounding: every point within 1e-4, the mean under 1e-5.
fn assert_horizon_parity(label: &str, cpu: &[f32], gpu: &[f32]) {
    assert_eq!(cpu.len(), gpu.len());
    let diffs: Vec<f32> = cpu.iter().zip(gpu).map(|(a, b)| (a - b).abs()).collect();
    let worst = diffs.iter().copied().fold(0.0f32, f32::max);
    let mean = diffs.iter().sum::<f32>() / diffs.len().max(1) as f32;
    eprintln!(
        "{label}: {} points, largest |d ao| {worst:e}, mean {mean:e}",
        cpu.len()
    );
    assert!(worst <= 1e-4, "{label}: a point differs by {worst}");
    assert!(mean <= 1e-5, "{label}: mean {mean}");
}

#[test]
fn horizon_kernel_matches_the_cpu_on_the_bunny() {
    use aobake::ao::horizon;
    use aobake::index::Pyramid;
    let Some(ctx) = gpu() else { return };
    let mesh = aobake::io::read_path(&bunny_path()).unwrap();
    let s = sampling::sample_mesh(&mesh, 20_000, 5).unwrap();
    let knn = spacing::knn_grid(&s.positions, 8).unwrap();
    let h = spacing::median_spacing(&s.positions, &knn).unwrap();
    let diag = aobake::geometry::diagonal(&s.positions);
    for (radius, sectors) in [(0.25 * diag, 8), (3.0 * h, 16), (f32::INFINITY, 8)] {
        let pyramid = Pyramid::build(&s.positions, h, radius).unwrap();
        let label = format!("r={radius} S={sectors} levels={}", pyramid.levels.len());
        let cpu =
            horizon::horizon_ao(&pyramid, &s.normals, radius, sectors, false, &Silent).unwrap();
        let (gpu, stats) =
            gpu::horizon::horizon_ao(&ctx, &pyramid, &s.normals, radius, sectors, &Silent).unwrap();
        assert_eq!(stats.chunks, 1);
        let shaded = cpu.ao.iter().filter(|a| **a < 0.99).count();
        assert!(shaded > 200, "{label}: the scene shades ({shaded})");
        assert_horizon_parity(&label, &cpu.ao, &gpu.ao);
        let (split, many) = gpu::horizon::horizon_ao_chunked(
            &ctx,
            &pyramid,
            &s.normals,
            radius,
            sectors,
            &Silent,
            1 << 18,
        )
        .unwrap();
        assert!(many.chunks > 1, "{label}: {} chunks", many.chunks);
        assert_eq!(split.ao, gpu.ao, "{label}: chunked");
    }
}

#[test]
fn horizon_on_the_gpu_matches_the_cpu_on_the_hard_cases_through_the_plan() {
    let Some(ctx) = gpu() else { return };
    for (name, on_cpu, on_gpu) in hard_cases_on_both(&ctx, Method::Horizon) {
        assert_horizon_parity(name, &on_cpu.ao, &on_gpu.ao);
    }
}

#[test]
fn the_cli_bakes_every_method_on_the_gpu_into_valid_gltf() {
    let Some(ctx) = gpu() else { return };
    let dir = tempfile::tempdir().unwrap();
    for method in ["paper", "horizon", "raycast"] {
        let out = dir.path().join(format!("{method}.glb"));
        let report = dir.path().join(format!("{method}.json"));
        // AOBAKE_BIN: the prebuilt binary beside a prebuilt test (scripts/device_bench.sh).
        let exe = std::env::var_os("AOBAKE_BIN").map_or_else(
            || PathBuf::from(env!("CARGO_BIN_EXE_aobake")),
            PathBuf::from,
        );
        let run = std::process::Command::new(exe)
            .args(["bake", bunny_path().to_str().unwrap(), "-o"])
            .arg(&out)
            .args([
                "--method", method, "--points", "3000", "--rays", "16", "--device", "gpu",
            ])
            .arg("--report")
            .arg(&report)
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "{method}: {}",
            String::from_utf8_lossy(&run.stderr)
        );
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
        assert_eq!(report["device"], ctx.describe(), "{method}");
        common::validator::assert_valid(&out);
        let baked = common::glb::read(&out);
        assert_eq!(baked.ao.len(), 3000);
        assert!(baked.ao.iter().all(|a| (0.0..=1.0).contains(a)), "{method}");
    }
}
