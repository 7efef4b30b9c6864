//! A scan-like point cloud for README's second picture: a courtyard (ground, walls with a
//! gateway, crates and a row of columns) seen by a terrestrial laser scanner from two
//! stations. Each station casts rays on an azimuth-elevation grid with a little angular jitter
//! and keeps the nearest hit with Gaussian range noise, so the cloud has what real scans have:
//! shadows behind objects, density falling with range, a noisy surface. The points are then
//! thinned to one per voxel (as scans usually are before processing) and written as binary PLY
//! with positions only, no normals, Z up. The same seed gives the same file.
//!
//!     cargo run --release --example scan_scene -- /tmp/scan.ply
//!     aobake render /tmp/scan.ply -o docs/pictures/scan-compare.png \
//!         --compare paper,horizon,raycast --views iso,top --size 320x320 --up z

use std::collections::HashSet;
use std::path::PathBuf;

use clap::Parser;
use glam::{DVec3, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Parser)]
struct Args {
    /// Where the PLY goes [default: aobake-scan.ply in the temporary folder].
    path: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Angular step of the scanner in degrees (both axes).
    #[arg(long, default_value_t = 0.1)]
    step: f32,
    /// Range noise, one standard deviation in metres.
    #[arg(long, default_value_t = 0.006)]
    noise: f32,
    /// Side of the thinning voxel in metres.
    #[arg(long, default_value_t = 0.05)]
    voxel: f32,
}

/// What the scanner sees: axis-aligned boxes and vertical columns standing on the ground.
enum Shape {
    Box { lo: Vec3, hi: Vec3 },
    Column { x: f32, y: f32, r: f32, h: f32 },
}

/// The courtyard, 24 m x 16 m, in metres with z up: the ground; a building's walls 4 m high on
/// the north and west sides and a parapet 1 m high on the south and east sides (a 4 m gateway
/// in the east one), so that a view from the south-east sees in; a kiosk, a portico of columns
/// along the north wall, crates and a bench.
fn courtyard() -> Vec<Shape> {
    let b = |lo: [f32; 3], hi: [f32; 3]| Shape::Box {
        lo: Vec3::from(lo),
        hi: Vec3::from(hi),
    };
    let mut s = vec![
        b([-14.0, -10.0, -0.3], [14.0, 10.0, 0.0]),
        b([-12.4, 8.0, 0.0], [12.4, 8.4, 4.0]),
        b([-12.4, -8.0, 0.0], [-12.0, 8.0, 4.0]),
        b([-12.4, -8.4, 0.0], [12.4, -8.0, 1.0]),
        b([12.0, -8.0, 0.0], [12.4, -2.0, 1.0]),
        b([12.0, 2.0, 0.0], [12.4, 8.0, 1.0]),
        // The kiosk, a crate alone, a stack of two, a long low one, a bench.
        b([-1.0, 2.0, 0.0], [2.0, 4.0, 2.5]),
        b([-3.0, -4.5, 0.0], [-2.0, -3.5, 1.0]),
        b([4.0, -5.5, 0.0], [5.6, -4.3, 1.2]),
        b([4.3, -5.2, 1.2], [5.2, -4.5, 2.0]),
        b([-9.0, 1.0, 0.0], [-6.0, 2.0, 0.8]),
        b([6.0, 4.0, 0.4], [9.0, 4.5, 0.5]),
        b([6.2, 4.1, 0.0], [6.4, 4.4, 0.4]),
        b([8.6, 4.1, 0.0], [8.8, 4.4, 0.4]),
    ];
    for i in 0..6 {
        let x = -10.0 + 4.0 * i as f32;
        s.push(Shape::Column {
            x,
            y: 6.0,
            r: 0.3,
            h: 4.0,
        });
    }
    s
}

/// Distance along the unit ray `o + t d` to the first hit of `shape`, if any.
fn hit(shape: &Shape, o: Vec3, d: Vec3) -> Option<f32> {
    match *shape {
        Shape::Box { lo, hi } => {
            let inv = d.recip();
            let (a, b) = ((lo - o) * inv, (hi - o) * inv);
            let near = a.min(b).max_element();
            let far = a.max(b).min_element();
            (near <= far && near > 1e-4).then_some(near)
        }
        Shape::Column { x, y, r, h } => {
            // The side of a vertical cylinder (its top is above the scanner, never seen).
            let (px, py) = (o.x - x, o.y - y);
            let qa = d.x * d.x + d.y * d.y;
            let qb = 2.0 * (px * d.x + py * d.y);
            let qc = px * px + py * py - r * r;
            let disc = qb * qb - 4.0 * qa * qc;
            if qa < 1e-12 || disc < 0.0 {
                return None;
            }
            let t = (-qb - disc.sqrt()) / (2.0 * qa);
            let z = o.z + t * d.z;
            (t > 1e-4 && (0.0..=h).contains(&z)).then_some(t)
        }
    }
}

/// A standard normal sample (Box-Muller).
fn gaussian(rng: &mut ChaCha8Rng) -> f32 {
    let u: f32 = rng.random_range(f32::EPSILON..1.0);
    let v: f32 = rng.random();
    (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
}

/// One station's scan: rays from `origin` every `step` degrees in azimuth and from 70 degrees
/// below to 45 above the horizon, each jittered by a tenth of a step; the nearest hit within
/// 60 m, moved along the ray by the range noise.
fn scan(shapes: &[Shape], origin: Vec3, args: &Args, rng: &mut ChaCha8Rng) -> Vec<Vec3> {
    let mut points = Vec::new();
    let step = args.step.to_radians();
    let azimuths = (360.0 / args.step).round() as usize;
    let elevations = (115.0 / args.step).round() as usize;
    for i in 0..azimuths {
        for j in 0..elevations {
            let az = i as f32 * step + 0.1 * step * gaussian(rng);
            let el = (-70f32).to_radians() + j as f32 * step + 0.1 * step * gaussian(rng);
            let d = Vec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            let t = shapes
                .iter()
                .filter_map(|s| hit(s, origin, d))
                .reduce(f32::min);
            if let Some(t) = t.filter(|t| *t < 60.0) {
                points.push(origin + d * (t + args.noise * gaussian(rng)));
            }
        }
    }
    points
}

/// Keeps the first point of each voxel of side `voxel`, in order.
fn thin(points: Vec<Vec3>, voxel: f32) -> Vec<Vec3> {
    let mut seen = HashSet::new();
    points
        .into_iter()
        .filter(|p| seen.insert((*p / voxel).floor().as_ivec3().to_array()))
        .collect()
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    anyhow::ensure!(
        args.step > 0.01 && args.voxel > 0.0 && args.noise >= 0.0,
        "--step must be over 0.01 degrees, --voxel positive, --noise not negative"
    );
    let path = args
        .path
        .clone()
        .unwrap_or_else(|| std::env::temp_dir().join("aobake-scan.ply"));
    let shapes = courtyard();
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let mut points = Vec::new();
    for station in [Vec3::new(-5.0, -2.0, 1.6), Vec3::new(6.0, 1.5, 1.6)] {
        points.extend(scan(&shapes, station, &args, &mut rng));
    }
    let scanned = points.len();
    let points = thin(points, args.voxel);
    let ply = aobake::io::ply_out::write_points(DVec3::ZERO, &points, None);
    aobake::io::write_atomic(&path, &ply)?;
    println!(
        "{}: {} points ({scanned} scanned, thinned to one per {} m voxel)",
        path.display(),
        points.len(),
        args.voxel
    );
    Ok(())
}
