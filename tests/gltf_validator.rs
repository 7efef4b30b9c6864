//! Every kind of output the writer produces passes the Khronos glTF-Validator with no errors and
//! no warnings (SPEC section 5). Skipped without Node.js / `npm ci` in tests/support unless
//! AOBAKE_REQUIRE_VALIDATOR=1.

mod common;

use std::path::Path;

use aobake::io::{gltf_out, PointAsset};
use glam::{DVec3, Vec3, Vec4};
use serde_json::json;

struct Points {
    origin: DVec3,
    positions: Vec<Vec3>,
    normals: Vec<Vec3>,
    colors: Vec<Vec4>,
    ao: Vec<f32>,
    extras: serde_json::Value,
}

impl Points {
    fn new(origin: DVec3, positions: Vec<Vec3>) -> Points {
        let n = positions.len();
        let ao: Vec<f32> = (0..n).map(|i| (i as f32 + 0.5) / n as f32).collect();
        Points {
            origin,
            normals: (0..n)
                .map(|i| Vec3::new(i as f32, 1.0, 2.0).normalize())
                .collect(),
            colors: ao.iter().map(|&a| Vec4::new(a, a * 0.5, a, 1.0)).collect(),
            ao,
            positions,
            extras: json!({
                "method": "horizon",
                "device": "cpu",
                "points": n,
                "params": {"radius": 0.5, "value": 1.0},
                "stages": [{"name": "decode", "seconds": 0.001}, {"name": "ao", "seconds": 0.01}],
            }),
        }
    }

    fn asset(&self) -> PointAsset<'_> {
        PointAsset {
            origin: self.origin,
            positions: &self.positions,
            normals: &self.normals,
            colors: &self.colors,
            ao: &self.ao,
            bent_normals: None,
            extras: &self.extras,
            up: aobake::scene::UpAxis::Y,
            write: aobake::io::WriteOptions::default(),
        }
    }
}

fn grid(n: usize) -> Vec<Vec3> {
    (0..n)
        .map(|i| {
            Vec3::new(
                (i % 7) as f32 * 0.1,
                (i / 7) as f32 * 0.1,
                (i % 3) as f32 * 0.01,
            )
        })
        .collect()
}

fn check(dir: &Path, name: &str, bytes: &[u8]) {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    if let Some(report) = common::validator::assert_valid(&path) {
        let warnings = common::validator::messages(&report, 1);
        assert!(
            warnings.is_empty(),
            "{name}: validator warnings:\n  {}",
            warnings.join("\n  ")
        );
    }
}

#[test]
fn glb_with_a_few_points_is_valid() {
    let dir = tempfile::tempdir().unwrap();
    let pts = Points::new(DVec3::new(1.0, 2.0, 3.0), grid(20));
    check(
        dir.path(),
        "few.glb",
        &gltf_out::write_glb(&pts.asset()).unwrap(),
    );
}

#[test]
fn single_point_is_valid() {
    let dir = tempfile::tempdir().unwrap();
    let pts = Points::new(DVec3::ZERO, vec![Vec3::ZERO]);
    check(
        dir.path(),
        "one.glb",
        &gltf_out::write_glb(&pts.asset()).unwrap(),
    );
    check(
        dir.path(),
        "one.gltf",
        &gltf_out::write_gltf_embedded(&pts.asset()).unwrap(),
    );
}

#[test]
fn far_origin_is_valid() {
    let dir = tempfile::tempdir().unwrap();
    let mut pts = Points::new(DVec3::new(1.0e6 + 0.123, -2.5e6, 431.0625), grid(50));
    // A zero normal is replaced by +Z, so it must still pass the unit-length check.
    pts.normals[3] = Vec3::ZERO;
    check(
        dir.path(),
        "far.glb",
        &gltf_out::write_glb(&pts.asset()).unwrap(),
    );
}

#[test]
fn embedded_gltf_is_valid() {
    let dir = tempfile::tempdir().unwrap();
    let pts = Points::new(DVec3::new(-4.0, 0.5, 10.0), grid(33));
    check(
        dir.path(),
        "embedded.gltf",
        &gltf_out::write_gltf_embedded(&pts.asset()).unwrap(),
    );
}

/// The harness itself: a broken file must be reported, so a passing test means something.
#[test]
fn the_validator_reports_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("broken.gltf");
    std::fs::write(
        &path,
        r#"{"asset":{"version":"2.0"},"meshes":[{"primitives":[{"attributes":{"POSITION":5}}]}]}"#,
    )
    .unwrap();
    if let Some(report) = common::validator::validate(&path) {
        assert!(
            report["issues"]["numErrors"].as_u64().unwrap() >= 1,
            "{report}"
        );
    }
}
