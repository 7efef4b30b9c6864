//! The GPU grid build (shaders/grid.wgsl) and PCA normals (shaders/normals.wgsl) against the
//! CPU's grid and normals, and the plan running them when the job's device is the GPU.
//!
//! Tests that need an adapter skip, saying so, only when there is none at all (CI installs
//! lavapipe, so they run there). naga validation of these shaders is tests/gpu.rs's
//! `every_shader_passes_naga_validation`, which validates the source of every kernel as its
//! driver compiles it (`gpu::shader_source`), and `shared_wgsl_is_written_once` checks that
//! the two kernels' cell hash is one text (shaders/common.wgsl).

mod common;

use std::collections::HashMap;

use aobake::ao::Method;
use aobake::geometry::sampling;
use aobake::gpu::{self, GpuContext, GpuError, Kernel};
use aobake::index::spacing;
use aobake::index::Grid;
use aobake::normals::orient::orient_normals;
use aobake::normals::pca;
use aobake::options::{BakeOptions, DeviceChoice};
use aobake::plan::{bake, Baked};
use aobake::progress::Silent;
use common::gpu::{gpu, repo_path};
use common::scenes;
use glam::{DVec3, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The size naga gives struct `name` in the WGSL `kernel`'s driver compiles.
fn struct_size(kernel: Kernel, name: &str) -> usize {
    let src = gpu::shader_source(kernel);
    let module = naga::front::wgsl::parse_str(src)
        .unwrap_or_else(|e| panic!("{}: {}", kernel.file(), e.emit_to_string(src)));
    let size = module
        .types
        .iter()
        .find(|(_, t)| t.name.as_deref() == Some(name))
        .map(|(_, t)| t.inner.size(module.to_ctx()) as usize)
        .unwrap_or_else(|| panic!("no struct {name} in {}", kernel.file()));
    size
}

#[test]
fn wgsl_structs_of_the_grid_and_normals_have_the_sizes_of_the_rust_ones() {
    use aobake::gpu::gpu_data;
    assert_eq!(
        struct_size(Kernel::Grid, "GridParams"),
        size_of::<gpu_data::GridParams>()
    );
    assert_eq!(
        struct_size(Kernel::Normals, "NormalsParams"),
        size_of::<gpu_data::NormalsParams>()
    );
}

/// Random points in a cube of side `scale` around `offset`, every tenth a duplicate.
fn random_points(n: usize, seed: u64, scale: f32, offset: Vec3) -> Vec<Vec3> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pts: Vec<Vec3> = (0..n)
        .map(|_| Vec3::new(rng.random(), rng.random(), rng.random()) * scale + offset)
        .collect();
    for i in (10..n).step_by(10) {
        pts[i] = pts[i / 3];
    }
    pts
}

/// The grid oracle: the same frame, and per cell (by its coordinates) the same set of points,
/// as the CPU grid; the GPU's cell order is a permutation whose cell ranges tile it. Order
/// within a cell is not compared (the GPU's is the order of its atomic counter).
fn assert_grid_matches(label: &str, ctx: &GpuContext, points: &[Vec3], cell: f32) {
    let cpu = Grid::build(points, cell).unwrap();
    let (gpu, stats) = gpu::grid::grid_cells(ctx, points, cell).unwrap();
    assert_eq!(gpu.frame, cpu.frame(), "{label}: frame");
    assert_eq!(gpu.cells.len(), cpu.cell_count(), "{label}: occupied cells");
    let mut want: HashMap<[u32; 3], Vec<u32>> = HashMap::new();
    for c in 0..cpu.cell_count() {
        let mut ids: Vec<u32> = cpu.order()[cpu.cell_points(c)].to_vec();
        ids.sort_unstable();
        want.insert(cpu.cell_coords(c).map(|x| x as u32), ids);
    }
    let mut covered = 0;
    let mut ranges: Vec<(u32, u32)> = Vec::new();
    for (coords, range) in &gpu.cells {
        let mut ids: Vec<u32> = gpu.order[range.start as usize..range.end as usize].to_vec();
        ids.sort_unstable();
        assert_eq!(want.get(coords), Some(&ids), "{label}: cell {coords:?}");
        covered += ids.len();
        ranges.push((range.start, range.end));
    }
    assert_eq!(covered, points.len(), "{label}: every point in one cell");
    ranges.sort_unstable();
    let mut at = 0;
    for (s, e) in ranges {
        assert_eq!(s, at, "{label}: ranges tile the cell order");
        at = e;
    }
    for (j, &i) in gpu.order.iter().enumerate() {
        assert_eq!(
            gpu.sorted[j].to_array().map(f32::to_bits),
            points[i as usize].to_array().map(f32::to_bits),
            "{label}: sorted position {j}"
        );
    }
    eprintln!(
        "{label}: {} points, {} cells, upload {:.1} ms, kernels {:.1} ms, readback {:.1} ms",
        points.len(),
        gpu.cells.len(),
        stats.upload_seconds * 1e3,
        stats.kernel_seconds * 1e3,
        stats.readback_seconds * 1e3
    );
}

#[test]
fn the_gpu_grid_has_the_cpu_grids_cells() {
    let Some(ctx) = gpu() else { return };
    let far = Vec3::new(1e6, -1e6, 1e6);
    let collinear: Vec<Vec3> = (0..1000)
        .map(|i| Vec3::new(i as f32 * 0.1, i as f32 * 0.2, -(i as f32) * 0.05))
        .collect();
    let coplanar: Vec<Vec3> = (0..2500)
        .map(|i| Vec3::new((i % 50) as f32, 3.0, (i / 50) as f32))
        .collect();
    let mut two_clusters = random_points(500, 3, 1e-2, Vec3::ZERO);
    two_clusters.extend(random_points(500, 4, 1e-2, Vec3::splat(1e7)));
    let cases: Vec<(&str, Vec<Vec3>, f32)> = vec![
        (
            "random with duplicates",
            random_points(20_000, 1, 1.0, Vec3::ZERO),
            0.02,
        ),
        ("single point", vec![Vec3::new(1.0, 2.0, 3.0)], 0.5),
        ("identical", vec![Vec3::new(5.0, -1.0, 2.0); 10_000], 0.5),
        ("collinear", collinear, 0.3),
        ("coplanar", coplanar, 1.5),
        // Cells snap to the coordinates' f32 resolution: 1e6 from the origin a cell of 1e-2
        // is 170 ULP wide.
        (
            "1e6 from the origin",
            random_points(20_000, 2, 10.0, far),
            0.05,
        ),
        (
            "1e-3 scale",
            random_points(20_000, 5, 1e-3, Vec3::ZERO),
            2e-5,
        ),
        // A cell of 1e-3 over an extent of 1e7: the frame grows the cell (2^21 per axis), and
        // almost all of the 2^63 cells are empty: the hash table holds the occupied ones.
        ("huge sparse extent", two_clusters, 1e-3),
    ];
    for (label, points, cell) in cases {
        assert_grid_matches(label, &ctx, &points, cell);
    }
}

#[test]
fn the_gpu_prefix_sum_covers_millions_of_slots() {
    let Some(ctx) = gpu() else { return };
    // 1.1M points: 4M slots, a level of 1024 block sums above them.
    let points = random_points(1_100_000, 11, 1.0, Vec3::ZERO);
    assert_grid_matches("1.1M points", &ctx, &points, 0.004);
    // A real surface at the k-nearest grid's cell: a handful of points per cell.
    let bunny = bunny_points(300_000, 2);
    let cell = spacing::knn_cell_guess(&bunny).unwrap();
    assert_grid_matches("bunny 300k", &ctx, &bunny, cell);
}

/// Angle in degrees between two unoriented normals, in f64 and by atan2 (acos of an f32 dot
/// cannot resolve angles under 0.03 degrees).
fn angle_deg(a: Vec3, b: Vec3) -> f32 {
    let (a, b) = (a.as_dvec3().normalize(), b.as_dvec3().normalize());
    a.cross(b).length().atan2(a.dot(b).abs()).to_degrees() as f32
}

/// The CPU's PCA normals and neighbour lists in input order, unoriented.
fn cpu_pca(points: &[Vec3], k: usize) -> (Vec<Vec3>, Grid, pca::PcaNormals) {
    let grid = spacing::knn_grid(points, k).unwrap();
    let pca = pca::pca_normals(&grid, k);
    let mut normals = vec![Vec3::ZERO; points.len()];
    for (j, &i) in grid.order().iter().enumerate() {
        normals[i as usize] = pca.normals[j];
    }
    (normals, grid, pca)
}

/// The angle distribution between the CPU's and the GPU's unoriented normals: fraction of
/// points within 0.001, 0.01 and 1 degree, the median and the worst.
fn angle_distribution(cpu: &[Vec3], gpu: &[Vec3]) -> ([f64; 3], f32, f32) {
    let mut angles: Vec<f32> = cpu
        .iter()
        .zip(gpu)
        .map(|(a, b)| angle_deg(*a, *b))
        .collect();
    let within = |t: f32| angles.iter().filter(|a| **a <= t).count() as f64 / angles.len() as f64;
    let fractions = [within(0.001), within(0.01), within(1.0)];
    angles.sort_by(f32::total_cmp);
    (
        fractions,
        angles[angles.len() / 2],
        angles[angles.len() - 1],
    )
}

fn bunny_points(n: usize, seed: u64) -> Vec<Vec3> {
    let scene = aobake::io::read_path(&repo_path("assets/bunny.ply")).unwrap();
    sampling::sample_mesh(&scene, n, seed).unwrap().positions
}

/// The tolerance for PCA normals: |dot| >= cos(1 degree) for at least 99.5% of the points.
///
/// Both sides take the same k-nearest offsets (q - p in f32); the CPU accumulates them and
/// solves in f64, the GPU in f32. The eigenvector then moves by about f32 epsilon times
/// lambda_max / (lambda_1 - lambda_0), under 0.001 degree where the neighbourhood is a
/// surface; it is large only where the two smallest eigenvalues nearly coincide (no
/// preferred normal at all), and there f32 and f64 may pick different vectors. A neighbour
/// tied in distance with the k-th (within a rounding) may also be swapped for another.
const NORMAL_DEG: f32 = 1.0;
const NORMAL_FRACTION: f64 = 0.995;

#[test]
fn pca_normals_on_the_gpu_match_the_cpu_on_the_bunny() {
    let Some(ctx) = gpu() else { return };
    let points = bunny_points(50_000, 7);
    for k in [aobake::normals::DEFAULT_PCA_K, 24] {
        let (cpu, _, _) = cpu_pca(&points, k);
        let (gpu, stats) = gpu::normals::pca_normals(&ctx, &points, k, &Silent).unwrap();
        assert_eq!(stats.chunks, 1);
        assert!(gpu.normals.iter().all(|n| (n.length() - 1.0).abs() < 1e-4));
        let (within, median, worst) = angle_distribution(&cpu, &gpu.normals);
        eprintln!(
            "bunny k={k}: {} points, within 0.001 deg {:.4}%, 0.01 deg {:.4}%, 1 deg {:.4}%, median {median:.2e} deg, worst {worst:.3e} deg",
            points.len(),
            within[0] * 100.0,
            within[1] * 100.0,
            within[2] * 100.0
        );
        assert!(within[2] >= NORMAL_FRACTION, "k={k}: {within:?}");
        // f32 rounding alone, measured 2e-4 degrees on lavapipe: far above it, something
        // other than rounding differs.
        assert!(median <= 0.01, "k={k}: median {median} degrees");
    }
}

#[test]
fn oriented_gpu_normals_point_the_cpus_way_on_the_bunny() {
    let Some(ctx) = gpu() else { return };
    let points = bunny_points(50_000, 8);
    let k = aobake::normals::DEFAULT_PCA_K;
    let (_, grid, mut cpu) = cpu_pca(&points, k);
    orient_normals(
        grid.sorted_positions(),
        &mut cpu.normals,
        &cpu.neighbours,
        cpu.k,
        None,
    );
    let mut cpu_in = vec![Vec3::ZERO; points.len()];
    for (j, &i) in grid.order().iter().enumerate() {
        cpu_in[i as usize] = cpu.normals[j];
    }
    let (mut gpu, _) = gpu::normals::pca_normals(&ctx, &points, k, &Silent).unwrap();
    orient_normals(&points, &mut gpu.normals, &gpu.neighbours, gpu.k, None);
    let same = cpu_in
        .iter()
        .zip(&gpu.normals)
        .filter(|(a, b)| a.dot(**b) > 0.0)
        .count();
    let fraction = same as f64 / points.len() as f64;
    eprintln!(
        "bunny oriented: {same} of {} point the same way ({:.4}%)",
        points.len(),
        fraction * 100.0
    );
    assert!(fraction >= 0.999, "{fraction}");
}

#[test]
fn gpu_normals_are_finite_and_match_on_the_hard_cases() {
    let Some(ctx) = gpu() else { return };
    let k = aobake::normals::DEFAULT_PCA_K;
    let line = Vec3::new(0.1, 0.2, -0.05).normalize();
    let collinear: Vec<Vec3> = (0..1000)
        .map(|i| Vec3::new(i as f32 * 0.1, i as f32 * 0.2, -(i as f32) * 0.05))
        .collect();
    let flat: Vec<Vec3> = (0..2500)
        .map(|i| Vec3::new((i % 50) as f32, 3.0, (i / 50) as f32))
        .collect();
    let sphere = |scale: f32, offset: Vec3| -> Vec<Vec3> {
        (0..4000)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f32 + 0.5) / 4000.0;
                let r = (1.0 - z * z).sqrt();
                let phi = i as f32 * 2.399_963;
                Vec3::new(r * phi.cos(), r * phi.sin(), z) * scale + offset
            })
            .collect()
    };
    let mut sparse_tail = random_points(2000, 9, 1.0, Vec3::ZERO);
    sparse_tail.extend((0..50).map(|i| Vec3::new(5.0 + i as f32 * 0.3, 0.0, 0.0)));
    // (label, points, how the normals are checked)
    enum Check {
        /// Within NORMAL_DEG of the CPU's for every point.
        Cpu,
        /// Orthogonal to this line (any such vector is a PCA normal of collinear points).
        Across(Vec3),
        /// +Z, the fallback of coincident points, as the CPU's.
        Z,
    }
    let cases: Vec<(&str, Vec<Vec3>, Check)> = vec![
        ("one", vec![Vec3::new(1.0, 2.0, 3.0)], Check::Z),
        ("two", vec![Vec3::ZERO, Vec3::X], Check::Across(Vec3::X)),
        (
            "identical",
            vec![Vec3::new(5.0, -1.0, 2.0); 10_000],
            Check::Z,
        ),
        ("collinear", collinear, Check::Across(line)),
        ("flat", flat, Check::Cpu),
        ("sphere", sphere(5.0, Vec3::ZERO), Check::Cpu),
        // f32 spacing 1e6 from the origin is 0.06: a sphere of radius 1000 sampled at 56
        // units keeps its shape; the offsets q - p are exact, so the normals are.
        (
            "sphere 1e6 from the origin",
            sphere(1000.0, Vec3::splat(1e6)),
            Check::Cpu,
        ),
        ("sphere at 1e-3 scale", sphere(1e-3, Vec3::ZERO), Check::Cpu),
        ("sparse tail", sparse_tail, Check::Cpu),
    ];
    for (label, points, check) in cases {
        let (cpu, _, _) = cpu_pca(&points, k);
        let (gpu, _) = gpu::normals::pca_normals(&ctx, &points, k, &Silent).unwrap();
        assert!(
            gpu.normals
                .iter()
                .all(|n| n.is_finite() && (n.length() - 1.0).abs() < 1e-4),
            "{label}: not unit"
        );
        let (within, median, worst) = angle_distribution(&cpu, &gpu.normals);
        eprintln!(
            "{label}: within 1 deg of the CPU {:.3}%, median {median:.2e} deg, worst {worst:.3e} deg",
            within[2] * 100.0
        );
        match check {
            Check::Cpu => {
                assert!(worst <= NORMAL_DEG, "{label}: worst {worst}")
            }
            Check::Across(line) => {
                for (i, n) in gpu.normals.iter().enumerate() {
                    assert!(
                        n.dot(line).abs() < 1e-3,
                        "{label} {i}: {n} not across {line}"
                    );
                }
            }
            Check::Z => {
                assert!(gpu.normals.iter().all(|n| *n == Vec3::Z), "{label}");
                assert!(cpu.iter().all(|n| *n == Vec3::Z), "{label}: cpu");
            }
        }
    }
}

#[test]
fn gpu_neighbours_are_the_k_nearest() {
    let Some(ctx) = gpu() else { return };
    // Distinct random points (no ties): the lists must be exactly the brute-force ones.
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let mut points: Vec<Vec3> = (0..3000)
        .map(|_| Vec3::new(rng.random(), rng.random(), rng.random()))
        .collect();
    points.extend((0..30).map(|i| Vec3::new(4.0 + i as f32 * 0.7, 0.5, 0.5)));
    let k = 9;
    let (gpu, _) = gpu::normals::pca_normals(&ctx, &points, k, &Silent).unwrap();
    for (i, p) in points.iter().enumerate().step_by(7) {
        let mut want: Vec<(f32, u32)> = (0..points.len())
            .filter(|&q| q != i)
            .map(|q| ((points[q] - *p).length_squared(), q as u32))
            .collect();
        want.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let want: Vec<u32> = want[..k - 1].iter().map(|w| w.1).collect();
        assert_eq!(
            &gpu.neighbours[i * (k - 1)..(i + 1) * (k - 1)],
            want.as_slice(),
            "point {i}"
        );
    }
}

#[test]
fn normals_chunks_change_nothing() {
    let Some(ctx) = gpu() else { return };
    let points = bunny_points(10_000, 3);
    let k = aobake::normals::DEFAULT_PCA_K;
    let (whole, one) = gpu::normals::pca_normals(&ctx, &points, k, &Silent).unwrap();
    assert_eq!(one.chunks, 1);
    let (split, many) =
        gpu::normals::pca_normals_chunked(&ctx, &points, k, &Silent, 16 * 1024).unwrap();
    assert!(many.chunks > 10, "{} chunks", many.chunks);
    assert_eq!(whole, split);
}

#[test]
fn a_lost_device_fails_the_gpu_normals_cleanly() {
    if gpu().is_none() {
        return;
    }
    let ctx = GpuContext::new().unwrap();
    let points = bunny_points(2000, 4);
    assert!(gpu::normals::pca_normals(&ctx, &points, 12, &Silent).is_ok());
    ctx.destroy();
    let r = gpu::normals::pca_normals(&ctx, &points, 12, &Silent);
    assert!(
        matches!(r, Err(GpuError::Lost(_) | GpuError::Validation(_))),
        "{r:?}"
    );
}

fn bake_points(points: &[Vec3], device: DeviceChoice, method: Method) -> Baked {
    let world: Vec<DVec3> = points.iter().map(|p| p.as_dvec3()).collect();
    let opts = BakeOptions {
        method,
        device,
        ..Default::default()
    };
    bake(scenes::cloud(world, None), &opts, &Silent).unwrap()
}

fn stage(b: &Baked, name: &str) -> serde_json::Value {
    let stage = b
        .report
        .stages
        .iter()
        .find(|s| s.stage.name().as_str() == name);
    serde_json::to_value(stage.unwrap_or_else(|| panic!("no {name} stage"))).unwrap()
}

#[test]
fn the_plan_estimates_normals_on_the_gpu_with_the_ao() {
    let Some(ctx) = gpu() else { return };
    let points = bunny_points(20_000, 5);
    for method in [Method::Paper, Method::Horizon] {
        let on_gpu = bake_points(&points, DeviceChoice::Gpu, method);
        let on_cpu = bake_points(&points, DeviceChoice::Cpu, method);
        let normals = stage(&on_gpu, "normals");
        assert_eq!(normals["device"], "gpu", "{normals:?}");
        assert_eq!(normals["adapter"], ctx.adapter_name());
        assert!(!normals.as_object().unwrap().contains_key("fallback"));
        assert_eq!(stage(&on_cpu, "normals")["device"], "cpu");
        assert_eq!(on_gpu.report.device, ctx.describe());
        let flipped = on_gpu
            .normals
            .iter()
            .zip(&on_cpu.normals)
            .filter(|(a, b)| a.dot(**b) <= 0.0)
            .count();
        let diffs: Vec<f32> = on_gpu
            .ao
            .iter()
            .zip(&on_cpu.ao)
            .map(|(a, b)| (a - b).abs())
            .collect();
        let mean = diffs.iter().sum::<f32>() / diffs.len() as f32;
        let over = diffs.iter().filter(|d| **d > 1e-3).count();
        eprintln!(
            "{}: {flipped} normals flipped, mean |d ao| {mean:e}, {over} points over 1e-3",
            method.name()
        );
        assert!(
            flipped as f64 <= 0.001 * points.len() as f64,
            "{flipped} flipped"
        );
        // The estimators' own GPU tolerances assume the same normals; these differ by f32
        // rounding (and a rare flip), so AO is compared as a whole.
        assert!(mean <= 1e-3, "{}: mean {mean}", method.name());
        assert!(
            over as f64 <= 0.01 * points.len() as f64,
            "{}: {over}",
            method.name()
        );
    }
}
