//! Horizon and raycast against the closed forms of SPEC section 2, the BVH against every
//! triangle, and the hard cases of ray geometry.

use aobake::ao::raycast::{raycast_ao, RayJob, RayScene};
use aobake::bench::accuracy::{run_setting, Errors, Setting};
use aobake::geometry::closed_form::{self, ClosedFormScene};
use aobake::progress::Silent;
use glam::Vec3;

/// The estimate and the truth over the points that have one.
fn errors(scene: &ClosedFormScene, setting: Setting) -> (Errors, f64) {
    let (ao, _) = run_setting(
        setting,
        &scene.points,
        &scene.normals,
        Some((&scene.vertices, &scene.triangles)),
        scene.radius,
        1,
    )
    .unwrap();
    assert!(ao.iter().all(|a| a.is_finite() && (0.0..=1.0).contains(a)));
    let idx = scene.evaluated();
    let got: Vec<f32> = idx.iter().map(|&i| ao[i]).collect();
    let truth: Vec<f32> = idx.iter().map(|&i| scene.truth[i].unwrap()).collect();
    // The mean binomial standard deviation of plain random rays at this K, if a ray setting.
    let k = match setting {
        Setting::RaycastMesh { rays } | Setting::RaycastSplats { rays } => rays as f64,
        _ => f64::INFINITY,
    };
    let binomial = truth
        .iter()
        .map(|&t| (t as f64 * (1.0 - t as f64) / k).sqrt())
        .sum::<f64>()
        / truth.len() as f64;
    (Errors::of(&got, &truth), binomial)
}

fn scenes() -> Vec<ClosedFormScene> {
    let mut v = Vec::new();
    for r in [0.5f32, 1.0, 2.0] {
        v.push(closed_form::floor_and_wall(r, 4000, 3).unwrap());
    }
    for r in [0.5f32, 1.0, 1.6, 2.0] {
        v.push(closed_form::sphere_inside(r, 3000, 4).unwrap());
    }
    v.push(closed_form::sphere_outside(1.0, 2000, 5).unwrap());
    v.push(closed_form::plane(1.0, 2000, 6).unwrap());
    v.push(closed_form::cube_outside(1.0, 2000, 7).unwrap());
    v
}

#[test]
fn raycast_against_the_mesh_meets_the_closed_forms() {
    for scene in scenes() {
        let (e, binomial) = errors(&scene, Setting::RaycastMesh { rays: 1024 });
        println!(
            "{}: MAE {:.4} (binomial sd of random rays {:.4})",
            scene.name, e.mae, binomial
        );
        assert!(e.mae <= 0.01, "{}: MAE {}", scene.name, e.mae);
        // Stratified rays sit at or below the noise of plain random rays; the faceted sphere
        // adds a bias of its own (a few 1e-3), allowed for here.
        assert!(
            e.mae <= binomial + 0.004,
            "{}: MAE {} vs {binomial}",
            scene.name,
            e.mae
        );
    }
}

#[test]
fn raycast_against_splats_meets_the_closed_forms() {
    for r in [0.5f32, 1.0] {
        let scene = closed_form::floor_and_wall(r, 60_000, 7).unwrap();
        let (e, _) = errors(&scene, Setting::RaycastSplats { rays: 256 });
        println!("{}: splats MAE {:.4}", scene.name, e.mae);
        assert!(e.mae <= 0.03, "{}: MAE {}", scene.name, e.mae);
    }
    let scene = closed_form::sphere_inside(1.0, 40_000, 8).unwrap();
    let (e, _) = errors(&scene, Setting::RaycastSplats { rays: 256 });
    println!("{}: splats MAE {:.4}", scene.name, e.mae);
    assert!(e.mae <= 0.03, "{}: MAE {}", scene.name, e.mae);
}

/// Raycast on the points' own splats at 256 rays, up to `radius`.
fn splat_ao(points: &[Vec3], normals: &[Vec3], radius: f32, seed: u64) -> Vec<f32> {
    run_setting(
        Setting::RaycastSplats { rays: 256 },
        points,
        normals,
        None,
        radius,
        seed,
    )
    .unwrap()
    .0
}

/// Mean and smallest AO of `ao`.
fn mean_and_darkest(ao: &[f32]) -> (f64, f32) {
    let mean = ao.iter().map(|&a| a as f64).sum::<f64>() / ao.len() as f64;
    (mean, ao.iter().copied().fold(1.0f32, f32::min))
}

/// Regression: splats met nearer than a splat radius were all ignored (so that a point's own
/// sheet does not block its rays), which left the points of the floor right beside the wall
/// open: AO 1 where the closed form gives 0.5 (112 of 8 880 points off by more than 0.2 here).
/// The wall's splats are another sheet (their normals 90 degrees from the floor's) and count;
/// a convex edge's other face, below the point's plane, still does not.
#[test]
fn splats_beside_a_wall_are_not_left_open() {
    let scene = closed_form::floor_and_wall(1.0, 20_000, 1).unwrap();
    let ao = splat_ao(&scene.points, &scene.normals, scene.radius, 1);
    let idx = scene.evaluated();
    let off: Vec<(f32, f32)> = idx
        .iter()
        .map(|&i| (scene.truth[i].unwrap(), ao[i]))
        .filter(|&(truth, got)| (got - truth).abs() > 0.3)
        .collect();
    let crease = idx
        .iter()
        .filter(|&&i| scene.truth[i].unwrap() < 0.52)
        .count();
    assert!(crease > 20, "only {crease} points at the crease");
    assert!(
        off.is_empty(),
        "{} points off by more than 0.3: {off:?}",
        off.len()
    );
}

/// Regression: a splat met beyond the near distance counted even when its centre lay below the
/// point's tangent plane, so the disks of a convex edge's other face, sticking out past the
/// edge, darkened the points along every edge of a cube seen from outside (AO 1 everywhere,
/// SPEC section 2): mean 0.990, darkest 0.86. A near splat counted without the test of its
/// side of the plane gives 0.974 and 0.32.
#[test]
fn overhanging_splats_do_not_darken_convex_edges() {
    let cube = closed_form::cube_outside(1.0, 20_000, 2).unwrap();
    // The faces' outward normals, as the sampler gives them.
    for (p, n) in cube.points.iter().zip(&cube.normals) {
        assert!((*p - Vec3::splat(0.5)).dot(*n) > 0.49, "{p} {n}");
    }
    let ao = splat_ao(&cube.points, &cube.normals, cube.radius, 2);
    let (mean, darkest) = mean_and_darkest(&ao);
    println!("cube: mean {mean}, darkest {darkest}");
    assert!(
        mean > 0.9999 && darkest > 0.99,
        "cube: mean {mean}, darkest {darkest}"
    );
}

/// Regression: a splat hit was near (and ignored when of the point's own sheet) only within
/// the point's own splat radius, so where the sampling is locally dense a sparser neighbour's
/// larger disk, which sticks out farther above a convex surface, darkened the dense patch (62
/// of the airplane's 20 000 points, AO 0.06 where the mesh gives 0.93). Here: the outside of a
/// sphere (AO 1 everywhere), sampled sparsely with one dense cap.
#[test]
fn a_sparser_neighbours_splat_does_not_darken_a_dense_patch() {
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f32 / (1u64 << 53) as f32
    };
    let mut points = Vec::new();
    let on_sphere = |z: f32, phi: f32| {
        let s = (1.0 - z * z).max(0.0).sqrt();
        Vec3::new(s * phi.cos(), s * phi.sin(), z)
    };
    for _ in 0..3000 {
        let (z, phi) = (2.0 * next() - 1.0, std::f32::consts::TAU * next());
        points.push(on_sphere(z, phi));
    }
    // The cap around +Z within 0.1 rad, 30 times denser.
    let dense = 800;
    for _ in 0..dense {
        let z = 1.0 - (1.0 - 0.1f32.cos()) * next();
        points.push(on_sphere(z, std::f32::consts::TAU * next()));
    }
    let normals = points.clone();
    let ao = splat_ao(&points, &normals, 1.0, 3);
    let (mean, darkest) = mean_and_darkest(&ao[ao.len() - dense..]);
    println!("dense cap: mean {mean}, darkest {darkest}");
    assert!(
        mean > 0.99 && darkest > 0.9,
        "dense cap: mean {mean}, darkest {darkest}"
    );
}

#[test]
fn horizon_meets_the_floor_and_wall() {
    for r in [0.25f32, 0.5, 1.0] {
        let scene = closed_form::floor_and_wall(r, 60_000, 9).unwrap();
        let (e, _) = errors(&scene, Setting::Horizon { sectors: 8 });
        println!("{}: horizon MAE {:.4}", scene.name, e.mae);
        assert!(e.mae <= 0.08, "{}: MAE {}", scene.name, e.mae);
    }
    // Open scenes stay open.
    for scene in [
        closed_form::plane(1.0, 20_000, 10).unwrap(),
        closed_form::sphere_outside(1.0, 20_000, 11).unwrap(),
    ] {
        let (e, _) = errors(&scene, Setting::Horizon { sectors: 8 });
        assert!(e.mae <= 0.02, "{}: MAE {}", scene.name, e.mae);
    }
}

/// Rays along edges, through vertices, grazing, zero-area triangles, points on a wall, r -> 0,
/// r = inf and K = 1: finite AO in [0, 1], no panic.
#[test]
fn ray_geometry_hard_cases_stay_finite() {
    // A unit cube's faces, plus zero-area triangles (a repeated vertex and collinear corners).
    let v: Vec<Vec3> = (0..8)
        .map(|i| Vec3::new((i & 1) as f32, ((i >> 1) & 1) as f32, ((i >> 2) & 1) as f32))
        .chain([Vec3::new(0.5, 0.5, 0.5), Vec3::new(0.6, 0.5, 0.5)])
        .collect();
    let mut t: Vec<[u32; 3]> = vec![
        [0, 1, 3],
        [0, 3, 2],
        [4, 7, 5],
        [4, 6, 7],
        [0, 4, 5],
        [0, 5, 1],
        [2, 3, 7],
        [2, 7, 6],
        [0, 2, 6],
        [0, 6, 4],
        [1, 5, 7],
        [1, 7, 3],
    ];
    t.push([8, 8, 9]);
    t.push([0, 1, 1]);
    let scene = RayScene::triangles(&v, &t).unwrap();
    // Points at vertices, on edges, on faces and at the cube's centre, with normals along
    // axes and diagonals (grazing the faces).
    let points = vec![
        Vec3::ZERO,
        Vec3::new(0.5, 0.0, 0.0),
        Vec3::new(0.5, 0.5, 0.0),
        Vec3::splat(0.5),
        Vec3::new(1.0, 1.0, 1.0),
    ];
    let normals = vec![
        Vec3::X,
        Vec3::new(0.0, 1.0, 1.0).normalize(),
        Vec3::Z,
        Vec3::ONE.normalize(),
        -Vec3::ONE.normalize(),
    ];
    for radius in [1e-9f32, 1e-3, 1.0, f32::INFINITY] {
        for rays in [1usize, 7, 64] {
            let ao = raycast_ao(
                &scene,
                &RayJob {
                    points: &points,
                    normals: &normals,
                    radius,
                    rays,
                    seed: 3,
                },
                true,
                &Silent,
            )
            .unwrap();
            assert!(ao
                .ao
                .iter()
                .all(|a| a.is_finite() && (0.0..=1.0).contains(a)));
            assert!(ao.bent_normals.unwrap().iter().all(|b| b.is_finite()));
        }
    }
    // Inside the closed cube with r = inf every ray is blocked.
    let inside = raycast_ao(
        &scene,
        &RayJob {
            points: &[Vec3::splat(0.5)],
            normals: &[Vec3::Y],
            radius: f32::INFINITY,
            rays: 64,
            seed: 1,
        },
        false,
        &Silent,
    )
    .unwrap();
    assert_eq!(inside.ao, vec![0.0]);
    // Bad parameters are errors, not panics.
    assert!(raycast_ao(
        &scene,
        &RayJob {
            points: &points,
            normals: &normals,
            radius: 1.0,
            rays: 0,
            seed: 1
        },
        false,
        &Silent
    )
    .is_err());
    assert!(raycast_ao(
        &scene,
        &RayJob {
            points: &points,
            normals: &normals,
            radius: f32::NAN,
            rays: 8,
            seed: 1
        },
        false,
        &Silent
    )
    .is_err());
    assert!(RayScene::triangles(&v, &[[0, 1, 99]]).is_err());
    // Fewer normals than points: an error (it used to index out of bounds).
    assert!(raycast_ao(
        &scene,
        &RayJob {
            points: &points,
            normals: &normals[..2],
            radius: 1.0,
            rays: 8,
            seed: 1
        },
        false,
        &Silent
    )
    .is_err());
}
