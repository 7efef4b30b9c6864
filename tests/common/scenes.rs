//! Scenes generated from SPEC section 2's closed forms, and helpers to load the real models.
#![allow(dead_code)]

use std::path::PathBuf;

use aobake::scene::Scene;
use glam::{DVec3, Vec3};

/// A real model shipped in `assets/` (assets/README.md says where each comes from).
pub fn asset(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("assets")
        .join(name)
}

/// The sample model shipped with the project.
pub fn bunny() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/bunny.ply")
}

pub fn cloud(world: Vec<DVec3>, normals: Option<Vec<Vec3>>) -> Scene {
    Scene::from_world(world, normals, None, vec![]).unwrap()
}

/// A square grid of `n x n` points with spacing `h` in the plane y = 0.
pub fn plane(n: usize, h: f64) -> Vec<DVec3> {
    (0..n * n)
        .map(|i| DVec3::new((i % n) as f64 * h, 0.0, (i / n) as f64 * h))
        .collect()
}

/// A floor (y = 0, x in (0, depth]) in front of a wall (x = 0, y in (0, height]), both with
/// spacing h and width 2 * half_width along z. Returns points, normals (floor +Y, wall +X)
/// and, for floor points, the distance to the wall (None for wall points).
pub fn floor_and_wall(
    h: f64,
    depth: f64,
    height: f64,
    half_width: f64,
) -> (Vec<DVec3>, Vec<Vec3>, Vec<Option<f64>>) {
    let mut pts = Vec::new();
    let mut normals = Vec::new();
    let mut dist = Vec::new();
    let nz = (2.0 * half_width / h).round() as i64;
    for iz in 0..=nz {
        let z = -half_width + iz as f64 * h;
        for ix in 1..=(depth / h).round() as i64 {
            let x = ix as f64 * h;
            pts.push(DVec3::new(x, 0.0, z));
            normals.push(Vec3::Y);
            dist.push(Some(x));
        }
        for iy in 1..=(height / h).round() as i64 {
            pts.push(DVec3::new(0.0, iy as f64 * h, z));
            normals.push(Vec3::X);
            dist.push(None);
        }
    }
    (pts, normals, dist)
}

/// `n` points on a sphere of radius r (Fibonacci spiral), and the outward normals.
pub fn sphere(n: usize, r: f64) -> (Vec<DVec3>, Vec<Vec3>) {
    let pts: Vec<DVec3> = (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let s = (1.0 - z * z).sqrt();
            let phi = i as f64 * 2.399_963_229_728_653;
            DVec3::new(s * phi.cos(), s * phi.sin(), z) * r
        })
        .collect();
    let normals = pts.iter().map(|p| p.normalize().as_vec3()).collect();
    (pts, normals)
}
