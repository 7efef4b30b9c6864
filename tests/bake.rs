//! The library's bake: closed forms (SPEC section 2), invariance to units and offsets,
//! determinism across thread counts, and the stage plan (SPEC section 8).

mod common;

use std::sync::Arc;

use aobake::ao::horizon::HorizonAo;
use aobake::ao::paper::PaperAo;
use aobake::ao::raycast::RayAo;
use aobake::ao::{AoError, Method};
use aobake::backend::{
    Backend, BackendError, Backends, HorizonJob, PaperJob, PcaNormals, Ran, RaycastJob,
};
use aobake::gpu::GpuError;
use aobake::io;
use aobake::normals::NormalsMode;
use aobake::options::{BakeOptions, RadiusSpec};
use aobake::plan::{self, bake, Baked, Plan, Stage, StageName};
use aobake::progress::{Observer, Silent};
use aobake::scene::Scene;
use common::{scenes, stats};
use glam::DVec3;

/// The paper's method: these tests check issue 2's contract for it (the CLI default is
/// horizon, chosen from the accuracy bench).
fn paper_opts() -> BakeOptions {
    BakeOptions {
        method: aobake::ao::Method::Paper,
        ..Default::default()
    }
}

fn stage_names(b: &Baked) -> Vec<String> {
    b.report
        .stage_names()
        .iter()
        .map(|s| s.as_str().to_string())
        .collect()
}

#[test]
fn a_plane_is_fully_open_everywhere() {
    for normals in [NormalsMode::Pca, NormalsMode::Paper] {
        let scene = scenes::cloud(scenes::plane(60, 0.01), None);
        let opts = BakeOptions {
            normals,
            ..paper_opts()
        };
        let b = bake(scene, &opts, &Silent).unwrap();
        assert!(
            b.ao.iter().all(|a| *a == 1.0),
            "{normals:?}: {:?}",
            b.ao.iter().filter(|a| **a != 1.0).count()
        );
    }
}

#[test]
fn the_outside_of_a_sphere_is_fully_open() {
    let (pts, normals) = scenes::sphere(4000, 2.0);
    for given in [Some(normals), None] {
        let b = bake(scenes::cloud(pts.clone(), given), &paper_opts(), &Silent).unwrap();
        let closed = b.ao.iter().filter(|a| **a < 1.0).count();
        assert_eq!(closed, 0, "{closed} points shaded on a convex body");
    }
}

#[test]
fn ao_rises_with_the_distance_to_the_wall() {
    let (pts, normals, dist) = scenes::floor_and_wall(0.02, 0.5, 1.0, 0.5);
    let opts = BakeOptions {
        radius: Some(RadiusSpec::Absolute(0.6)),
        ..paper_opts()
    };
    let b = bake(scenes::cloud(pts, Some(normals)), &opts, &Silent).unwrap();
    let (d, ao): (Vec<f64>, Vec<f64>) = dist
        .iter()
        .zip(&b.ao)
        .filter_map(|(d, a)| d.map(|d| (d, *a as f64)))
        .unzip();
    let rho = stats::spearman(&d, &ao);
    assert!(rho > 0.9, "Spearman {rho}");
    // Right at the wall the floor is the most occluded point of the scene's floor.
    let nearest = d
        .iter()
        .zip(&ao)
        .filter(|(d, _)| **d < 0.03)
        .map(|(_, a)| *a)
        .fold(0.0, f64::max);
    let farthest = d
        .iter()
        .zip(&ao)
        .filter(|(d, _)| **d > 0.45)
        .map(|(_, a)| *a)
        .fold(1.0, f64::min);
    assert!(nearest < farthest, "{nearest} {farthest}");

    // With the default radius (a few spacings) the ranking holds where the wall is in reach.
    let (pts, normals, dist) = scenes::floor_and_wall(0.02, 0.5, 1.0, 0.5);
    let b = bake(scenes::cloud(pts, Some(normals)), &paper_opts(), &Silent).unwrap();
    let r = b.report.params["radius"].as_f64().unwrap();
    let (d, ao): (Vec<f64>, Vec<f64>) = dist
        .iter()
        .zip(&b.ao)
        .filter_map(|(d, a)| d.filter(|d| *d < r).map(|d| (d, *a as f64)))
        .unzip();
    assert!(d.len() > 50);
    let rho = stats::spearman(&d, &ao);
    assert!(rho > 0.9, "Spearman {rho} at the default radius {r}");
}

fn bunny_cloud(points: usize) -> Scene {
    let mesh = io::read_path(&scenes::bunny()).unwrap();
    let s = aobake::geometry::sampling::sample_mesh(&mesh, points, 3).unwrap();
    let world = s
        .positions
        .iter()
        .map(|p| mesh.origin + p.as_dvec3())
        .collect();
    Scene::from_world(world, None, None, vec![]).unwrap()
}

fn transformed(scene: &Scene, scale: f64, offset: f64) -> Scene {
    let world = scene
        .positions
        .iter()
        .map(|p| (scene.origin + p.as_dvec3()) * scale + DVec3::splat(offset))
        .collect();
    Scene::from_world(world, None, None, vec![]).unwrap()
}

#[test]
fn ao_does_not_depend_on_units_or_offsets() {
    let base = bunny_cloud(20_000);
    let reference = bake(base.clone(), &paper_opts(), &Silent).unwrap();
    for (scale, offset) in [(1.0, 1e6), (1e-3, 0.0), (1e3, 0.0), (1e3, 1e6)] {
        let b = bake(transformed(&base, scale, offset), &paper_opts(), &Silent).unwrap();
        let mean = reference
            .ao
            .iter()
            .zip(&b.ao)
            .map(|(a, c)| (a - c).abs() as f64)
            .sum::<f64>()
            / b.ao.len() as f64;
        assert!(
            mean < 1e-3,
            "scale {scale}, offset {offset}: mean |dAO| = {mean}"
        );
        assert!(
            (b.origin - reference.origin * scale - DVec3::splat(offset)).length()
                < 1e-6 * (scale + offset)
        );
    }
}

fn without_timings(mut b: Baked) -> Baked {
    b.report.zero_timings();
    b
}

/// Equal, field by field (so a failure names the field instead of printing every point).
fn assert_same(a: &Baked, b: &Baked, what: &str) {
    assert!(a.positions == b.positions, "{what}: positions differ");
    assert!(a.normals == b.normals, "{what}: normals differ");
    assert!(a.colors == b.colors, "{what}: colours differ");
    assert!(a.ao == b.ao, "{what}: AO differs");
    assert_eq!(a.origin, b.origin, "{what}");
    assert_eq!(a.report, b.report, "{what}");
}

#[test]
fn same_input_and_seed_give_identical_attributes_on_1_and_2_threads() {
    let mesh = io::read_path(&scenes::bunny()).unwrap();
    let opts = BakeOptions {
        points: Some(30_000),
        seed: 9,
        ..paper_opts()
    };
    let run = |threads: usize, scene: Scene, opts: &BakeOptions| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        without_timings(pool.install(|| bake(scene, opts, &Silent).unwrap()))
    };
    assert_same(
        &run(1, mesh.clone(), &opts),
        &run(2, mesh.clone(), &opts),
        "mesh",
    );
    let cloud = bunny_cloud(20_000);
    for normals in [NormalsMode::Pca, NormalsMode::Paper] {
        let o = BakeOptions {
            normals,
            ..paper_opts()
        };
        assert_same(
            &run(1, cloud.clone(), &o),
            &run(2, cloud.clone(), &o),
            normals.name(),
        );
    }
    // And a different seed gives different points.
    let other = BakeOptions {
        seed: 10,
        ..opts.clone()
    };
    assert!(run(2, mesh.clone(), &opts).positions != run(2, mesh, &other).positions);
}

#[test]
fn stages_that_nothing_needs_do_not_run() {
    use StageName::*;
    let (pts, normals) = scenes::sphere(500, 1.0);
    let mesh = io::read_path(&scenes::bunny()).unwrap();
    let cases: Vec<(Scene, NormalsMode, Vec<StageName>)> = vec![
        (
            scenes::cloud(pts.clone(), None),
            NormalsMode::Auto,
            vec![Normals, Index, Ao],
        ),
        (
            scenes::cloud(pts.clone(), Some(normals.clone())),
            NormalsMode::Auto,
            vec![Index, Ao],
        ),
        (
            scenes::cloud(pts.clone(), Some(normals.clone())),
            NormalsMode::Keep,
            vec![Index, Ao],
        ),
        (
            scenes::cloud(pts.clone(), Some(normals.clone())),
            NormalsMode::Pca,
            vec![Normals, Index, Ao],
        ),
        (
            scenes::cloud(pts.clone(), None),
            NormalsMode::Paper,
            vec![Index, Normals, Ao],
        ),
        (mesh.clone(), NormalsMode::Auto, vec![Sample, Index, Ao]),
        (mesh, NormalsMode::Pca, vec![Sample, Normals, Index, Ao]),
    ];
    for (scene, normals, want) in cases {
        let opts = BakeOptions {
            normals,
            points: Some(2000),
            ..paper_opts()
        };
        assert_eq!(Plan::new(&scene, &opts).stages, want, "{normals:?}");
        let b = bake(scene, &opts, &Silent).unwrap();
        let names: Vec<&str> = want.iter().map(|s| s.as_str()).collect();
        assert_eq!(stage_names(&b), names);
        assert!(b.report.stages.iter().all(|s| s.seconds >= 0.0));
    }
}

#[test]
fn zero_given_normals_are_estimated_and_oriented_like_their_neighbours() {
    let (pts, mut normals) = scenes::sphere(3000, 1.0);
    for n in normals.iter_mut().step_by(5) {
        *n = glam::Vec3::ZERO;
    }
    let given = normals.clone();
    let b = bake(
        scenes::cloud(pts.clone(), Some(normals)),
        &paper_opts(),
        &Silent,
    )
    .unwrap();
    assert_eq!(stage_names(&b), ["normals", "index", "ao"]);
    let Stage::Normals(normals) = &b.report.stages[0].stage else {
        panic!("the first stage is normals")
    };
    assert_eq!(normals.estimated, Some(600));
    for (i, (p, n)) in pts.iter().zip(&b.normals).enumerate() {
        assert!(n.dot(p.normalize().as_vec3()) > 0.9, "{i}");
        if given[i] != glam::Vec3::ZERO {
            assert!(
                (*n - given[i].normalize()).length() < 1e-6,
                "{i}: given normals are kept"
            );
        }
    }
}

#[test]
fn pca_normals_agree_with_the_mesh_on_real_models() {
    // The bunny and the airplane (thin wings, concave joints) sampled with their face normals
    // as the truth: estimated and oriented normals must point the same way almost everywhere.
    for (path, min_agree) in [
        (scenes::bunny(), 0.999),
        (scenes::asset("airplane.ply"), 0.999),
    ] {
        let mesh = io::read_path(&path).unwrap();
        let s = aobake::geometry::sampling::sample_mesh(&mesh, 50_000, 5).unwrap();
        let world = s
            .positions
            .iter()
            .map(|p| mesh.origin + p.as_dvec3())
            .collect();
        let cloud = Scene::from_world(world, None, None, vec![]).unwrap();
        let b = bake(
            cloud,
            &BakeOptions {
                normals: NormalsMode::Pca,
                ..paper_opts()
            },
            &Silent,
        )
        .unwrap();
        let agree = b
            .normals
            .iter()
            .zip(&s.normals)
            .filter(|(e, t)| e.dot(**t) > 0.0)
            .count();
        let frac = agree as f64 / s.normals.len() as f64;
        let aligned = b
            .normals
            .iter()
            .zip(&s.normals)
            .filter(|(e, t)| e.dot(**t).abs() > 0.9)
            .count();
        eprintln!(
            "{}: {frac:.4} oriented like the mesh, {:.4} within 25 degrees",
            path.display(),
            aligned as f64 / s.normals.len() as f64
        );
        assert!(
            frac >= min_agree,
            "{}: only {frac:.4} oriented like the mesh",
            path.display()
        );
    }
}

/// A device that fails every job with the error `fail` makes: a lost device, as a GPU's when
/// its driver resets, or an error of the job itself.
struct Failing(fn() -> BackendError);

fn lost() -> BackendError {
    GpuError::Lost("lost for the test".into()).into()
}

fn cancelled() -> BackendError {
    AoError::Cancelled.into()
}

impl Backend for Failing {
    fn describe(&self) -> String {
        "gpu (failing, test)".into()
    }
    fn adapter(&self) -> Option<String> {
        Some("failing".into())
    }
    fn pca_normals(
        &self,
        _: &mut Vec<glam::Vec3>,
        _: usize,
        _: &dyn Observer,
    ) -> Result<Ran<PcaNormals>, BackendError> {
        Err((self.0)())
    }
    fn paper_ao(&self, _: &PaperJob<'_>, _: &dyn Observer) -> Result<Ran<PaperAo>, BackendError> {
        Err((self.0)())
    }
    fn horizon_ao(
        &self,
        _: &HorizonJob<'_>,
        _: &dyn Observer,
    ) -> Result<Ran<HorizonAo>, BackendError> {
        Err((self.0)())
    }
    fn raycast_ao(&self, _: &RaycastJob<'_>, _: &dyn Observer) -> Result<Ran<RayAo>, BackendError> {
        Err((self.0)())
    }
}

/// The fallback is decided in one place: a device lost under every stage that runs on it
/// gives the CPU's result, with the note in each of those stages and the CPU as the device.
#[test]
fn a_lost_device_falls_back_to_the_cpus_result_in_every_device_stage() {
    let backends = Backends::new(Arc::new(Failing(lost)));
    for method in Method::ALL {
        let opts = BakeOptions {
            method,
            rays: 16,
            ..Default::default()
        };
        let on_cpu = bake(bunny_cloud(3000), &opts, &Silent).unwrap();
        let fell_back = plan::bake_with(bunny_cloud(3000), &opts, &backends, &Silent).unwrap();
        assert_eq!(fell_back.ao, on_cpu.ao, "{method:?}");
        assert_eq!(fell_back.normals, on_cpu.normals, "{method:?}");
        assert_eq!(fell_back.report.device, "cpu");
        for stage in [StageName::Normals, StageName::Ao] {
            let s = fell_back.report.stage(stage).unwrap();
            let placement = s.stage.placement().unwrap();
            assert_eq!(placement.device, "cpu", "{stage}");
            let note = placement.fallback.as_deref().unwrap_or("");
            assert!(note.contains("lost for the test"), "{stage}: {note:?}");
        }
        assert_eq!(
            fell_back.report.gpu_fallback(),
            Some("the GPU device was lost: lost for the test: ran on the CPU")
        );
    }
}

/// Errors of the job itself are not the device's: a cancel is not retried on the CPU.
#[test]
fn a_cancelled_job_is_not_retried_on_the_cpu() {
    let backends = Backends::new(Arc::new(Failing(cancelled)));
    let got = plan::bake_with(
        bunny_cloud(500),
        &BakeOptions::default(),
        &backends,
        &Silent,
    );
    assert!(
        matches!(got, Err(plan::BakeError::Ao(AoError::Cancelled))),
        "{got:?}"
    );
}

/// A scan-like LAS tile (metres, Z up, a projected CRS's offsets): 160 m of ground with a
/// 12 m building, no normals. Written with the `las` crate as a scanner's software would.
fn las_scan(path: &std::path::Path) {
    use las::{Builder, Point, Transform, Vector, Writer};
    let mut builder = Builder::from((1, 4));
    builder.point_format = las::point::Format::new(0).unwrap();
    let t = |offset| Transform {
        scale: 0.001,
        offset,
    };
    builder.transforms = Vector {
        x: t(500_000.0),
        y: t(4_000_000.0),
        z: t(0.0),
    };
    let header = builder.into_header().unwrap();
    let mut writer = Writer::from_path(path, header).unwrap();
    let mut put = |x: f64, y: f64, z: f64| {
        let point = Point {
            x: 500_000.0 + x,
            y: 4_000_000.0 + y,
            z,
            ..Default::default()
        };
        writer.write_point(point).unwrap();
    };
    let inside = |x: f64, y: f64| (70.0..90.0).contains(&x) && (70.0..90.0).contains(&y);
    for i in 0..320 {
        for j in 0..320 {
            let (x, y) = (i as f64 * 0.5, j as f64 * 0.5);
            if !inside(x, y) {
                put(x, y, 0.0);
            }
        }
    }
    for k in 0..160 {
        let s = 70.0 + k as f64 * 0.125;
        for h in 1..24 {
            let z = h as f64 * 0.5;
            put(s, 70.0, z);
            put(s, 90.0, z);
            put(70.0, s, z);
            put(90.0, s, z);
        }
    }
    writer.close().unwrap();
}

/// Issue 20, item 3: a scan's default radius is 10 m, not a quarter of its diagonal, and its
/// estimated normals face the sky (the centroid rule alone turns an open ground sheet down).
#[test]
fn a_las_scan_gets_a_ten_metre_radius_and_normals_facing_up() {
    let dir = tempfile::tempdir().unwrap();
    let (input, output, report) = (
        dir.path().join("scan.las"),
        dir.path().join("scan.glb"),
        dir.path().join("scan.json"),
    );
    las_scan(&input);
    let out = common::cli::aobake(&[
        "bake",
        input.to_str().unwrap(),
        "-o",
        output.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(report["method"], "horizon");
    assert_eq!(report["params"]["radius"], 10.0, "{}", report["params"]);
    let normals = &report["stages"][1];
    assert_eq!(normals["name"], "normals");
    assert!(normals["turned_up"].as_u64().unwrap() > 0, "{normals}");

    let baked = common::glb::read(&output);
    // Local metres: the node's translation holds the projected CRS's offset.
    let t = baked.translation.map(f64::from);
    let local = |i: usize| {
        let p = baked.positions[i].map(f64::from);
        (
            p[0] + t[0] - 500_000.0,
            p[1] + t[1] - 4_000_000.0,
            p[2] + t[2],
        )
    };
    let near_building = |x: f64, y: f64| (68.0..92.0).contains(&x) && (68.0..92.0).contains(&y);
    let ground: Vec<usize> = (0..baked.positions.len())
        .filter(|&i| {
            let (x, y, z) = local(i);
            z.abs() < 0.01 && !near_building(x, y)
        })
        .collect();
    assert!(ground.len() > 90_000, "{} ground points", ground.len());
    let up = ground
        .iter()
        .filter(|&&i| baked.normals[i][2] > 0.99)
        .count();
    assert_eq!(up, ground.len(), "ground normals facing up");
    // Within 10 m of a wall the ground is shaded; 40 m away it is open.
    let ao_at = |x: f64, y: f64| {
        let d = |i: usize| {
            let (px, py, _) = local(i);
            (px - x).powi(2) + (py - y).powi(2)
        };
        let nearest = ground
            .iter()
            .copied()
            .min_by(|&a, &b| d(a).total_cmp(&d(b)));
        baked.ao[nearest.unwrap()]
    };
    let (foot, open) = (ao_at(80.0, 67.0), ao_at(80.0, 30.0));
    assert!(
        foot < 0.8 && open > 0.99,
        "AO at the wall's foot {foot}, 40 m away {open}"
    );
}
