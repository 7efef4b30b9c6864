//! The horizon estimator is a continuous function of the points (issue 22): the same cloud
//! in another frame (scaled, moved) or under a jitter far below its spacing gives the same AO
//! within [`BOUND`] at every point.
//!
//! The cloud is the bunny sampled once, in its own frame, to 20 000 points; each frame is made
//! from those points' world coordinates in f64, as a reader would give them, so the only
//! difference between two bakes is the rounding of the local f32 coordinates (or the jitter).
//! The normals are the base frame's in every bake (normals are rotation-covariant, not
//! scale- or offset-dependent), so what is measured is the estimate alone.

use aobake::ao::horizon::horizon_ao;
use aobake::geometry::{diagonal, sampling::sample_mesh};
use aobake::index::{spacing::median_spacing, Grid, Pyramid};
use aobake::progress::Silent;
use aobake::scene::Scene;
use glam::{DMat3, DVec3, Vec3};
use rand::{Rng, SeedableRng};

/// What a frame may change at any point: issue 22 asks for 0.005; the estimate holds 1e-3
/// with a wide margin (2e-5 measured), so that a regression shows here long before that.
const BOUND: f32 = 1e-3;

/// A change of frame of world coordinates.
type Frame = fn(DVec3) -> DVec3;

struct Cloud {
    world: Vec<DVec3>,
    normals: Vec<Vec3>,
}

fn bunny(points: usize) -> Cloud {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/bunny.ply");
    let scene = aobake::io::read_path(std::path::Path::new(path)).unwrap();
    let samples = sample_mesh(&scene, points, 7).unwrap();
    let world = samples
        .positions
        .iter()
        .map(|p| scene.origin + p.as_dvec3())
        .collect();
    Cloud {
        world,
        normals: samples.normals,
    }
}

/// Horizon AO with the defaults' parameters (8 sectors, a quarter of the diagonal, the pyramid
/// on the median spacing) of `world`, with `normals`.
fn horizon(world: Vec<DVec3>, normals: &[Vec3]) -> Vec<f32> {
    let scene = Scene::from_world(world, None, None, Vec::new()).unwrap();
    let points = &scene.positions;
    let spacing = spacing_of(points);
    let radius = 0.25 * diagonal(points);
    let pyramid = Pyramid::build(points, spacing, radius).unwrap();
    horizon_ao(&pyramid, normals, radius, 8, false, &Silent)
        .unwrap()
        .ao
}

/// The median nearest-neighbour spacing, as the bake measures it.
fn spacing_of(points: &[Vec3]) -> f32 {
    let grid = Grid::build(points, diagonal(points) / 64.0).unwrap();
    median_spacing(points, &grid).unwrap()
}

/// Every named largest difference within [`BOUND`] (checked after all are printed).
fn assert_within_bound(worst: &[(&str, f32)]) {
    for (name, max) in worst {
        assert!(*max <= BOUND, "{name}: max |dAO| {max} over {BOUND}");
    }
}

/// Prints the largest and mean difference and how many points differ by more than 0.01 and
/// 0.02; returns the largest and the mean.
fn compare(name: &str, base: &[f32], got: &[f32]) -> (f32, f32) {
    let diffs: Vec<f32> = base.iter().zip(got).map(|(a, b)| (a - b).abs()).collect();
    let max = diffs.iter().copied().fold(0.0f32, f32::max);
    let over = |t: f32| diffs.iter().filter(|d| **d > t).count();
    let mean = diffs.iter().sum::<f32>() / diffs.len() as f32;
    println!(
        "{name}: max |dAO| {max:.5}, mean {mean:.2e}, {} over 0.01, {} over 0.02",
        over(0.01),
        over(0.02)
    );
    assert!(got.iter().all(|a| a.is_finite()), "{name}: a NaN");
    (max, mean)
}

fn transformed(cloud: &Cloud, mut f: impl FnMut(DVec3) -> DVec3) -> Vec<DVec3> {
    cloud.world.iter().map(|p| f(*p)).collect()
}

#[test]
fn horizon_is_the_same_in_every_frame() {
    let cloud = bunny(20_000);
    let base = horizon(cloud.world.clone(), &cloud.normals);
    assert!(base.iter().any(|a| *a < 0.5), "the bunny shades");
    let frames: [(&str, Frame); 5] = [
        ("scale 1e-3", |p| p * 1e-3),
        ("scale 1e3", |p| p * 1e3),
        ("offset 1e6", |p| p + DVec3::splat(1e6)),
        ("scale 0.37", |p| p * 0.37),
        ("scale 7.3", |p| p * 7.3),
    ];
    let mut worst = Vec::new();
    for (name, f) in &frames {
        let got = horizon(transformed(&cloud, f), &cloud.normals);
        worst.push((*name, compare(name, &base, &got).0));
    }
    assert_within_bound(&worst);
}

#[test]
fn horizon_is_the_same_under_a_jitter_below_the_spacing() {
    let cloud = bunny(20_000);
    let base = horizon(cloud.world.clone(), &cloud.normals);
    let scene = Scene::from_world(cloud.world.clone(), None, None, Vec::new()).unwrap();
    let spacing = spacing_of(&scene.positions) as f64;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut worst = Vec::new();
    // (a) Uniform in +-1e-6 of the spacing per coordinate, added in f64.
    let jittered = transformed(&cloud, |p| {
        p + DVec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        ) * (1e-6 * spacing)
    });
    let got = horizon(jittered, &cloud.normals);
    worst.push(("jitter 1e-6 s", compare("jitter 1e-6 s", &base, &got).0));
    // (b) Every local f32 coordinate one ulp up or down, at random: what a frame's rounding
    // does, without the frame.
    let origin = scene.origin;
    let nudged = scene
        .positions
        .iter()
        .map(|p| {
            let mut nudge = |x: f32| match rng.random_range(0..3) {
                0 => x.next_up(),
                1 => x.next_down(),
                _ => x,
            };
            origin + Vec3::new(nudge(p.x), nudge(p.y), nudge(p.z)).as_dvec3()
        })
        .collect();
    let got = horizon(nudged, &cloud.normals);
    worst.push(("one ulp", compare("one ulp", &base, &got).0));
    assert_within_bound(&worst);
}

/// Rotations by 90 degrees turn the tangent bases (a fixed formula of the normal, not
/// rotation-covariant), so the sectors' borders turn against the scene: measured and reported,
/// with a looser bound than the frames' (the estimate itself differs, not its rounding).
#[test]
fn horizon_under_quarter_turns_is_reported() {
    let cloud = bunny(20_000);
    let base = horizon(cloud.world.clone(), &cloud.normals);
    let centre = cloud.world.iter().fold(DVec3::ZERO, |a, p| a + *p) / cloud.world.len() as f64;
    let quarter = std::f64::consts::FRAC_PI_2;
    let turns = [
        ("quarter turn about x", DMat3::from_rotation_x(quarter)),
        ("quarter turn about y", DMat3::from_rotation_y(quarter)),
        ("quarter turn about z", DMat3::from_rotation_z(quarter)),
    ];
    for (name, m) in turns {
        let world = transformed(&cloud, |p| centre + m * (p - centre));
        let normals: Vec<Vec3> = cloud
            .normals
            .iter()
            .map(|n| (m * n.as_dvec3()).as_vec3())
            .collect();
        let (max, mean) = compare(name, &base, &horizon(world, &normals));
        // The sectors turn by up to half a sector against the scene: a different sampling of
        // the same horizon, not a different one.
        assert!(mean <= 0.02, "{name}: mean |dAO| {mean}, max {max}");
    }
}

/// Through the whole bake (the plan's own spacing, radius and pyramid), a scaled frame gives
/// the same `_AO` within the bound, with the normals that come with the points and with normals
/// the bake estimates (PCA, oriented: continuous too, except where an orientation ties, which
/// the bunny's do not).
#[test]
fn a_bake_through_the_plan_is_the_same_in_a_scaled_frame() {
    use aobake::options::BakeParams;
    let cloud = bunny(20_000);
    let bake = |world: Vec<DVec3>, normals: Option<Vec<Vec3>>, normals_option: &str| {
        let scene = Scene::from_world(world, normals, None, Vec::new()).unwrap();
        let opts = BakeParams::from_pairs([
            ("method", "horizon"),
            ("device", "cpu"),
            ("normals", normals_option),
        ])
        .unwrap();
        aobake::plan::bake(scene, &opts, &Silent).unwrap().ao
    };
    let scaled = transformed(&cloud, |p| p * 7.3);
    let base = bake(cloud.world.clone(), Some(cloud.normals.clone()), "auto");
    let got = bake(scaled.clone(), Some(cloud.normals.clone()), "auto");
    let given = compare("plan, given normals, scale 7.3", &base, &got).0;
    let base = bake(cloud.world.clone(), None, "pca");
    let got = bake(scaled, None, "pca");
    let pca = compare("plan, PCA normals, scale 7.3", &base, &got).0;
    assert_within_bound(&[("given normals", given), ("PCA normals", pca)]);
}
