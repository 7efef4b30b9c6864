//! Binary little-endian PLY output of a point set (positions, optional normals): how the
//! benches hand a sampled cloud to `aobake bake` as a file.

use glam::{DVec3, Vec3};

/// Encodes points (world = origin + position, written as f32) and optional normals.
pub fn write_points(origin: DVec3, positions: &[Vec3], normals: Option<&[Vec3]>) -> Vec<u8> {
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by aobake {}\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n",
        env!("CARGO_PKG_VERSION"),
        positions.len()
    );
    if normals.is_some() {
        header.push_str("property float nx\nproperty float ny\nproperty float nz\n");
    }
    header.push_str("end_header\n");
    let per = if normals.is_some() { 24 } else { 12 };
    let mut out = Vec::with_capacity(header.len() + per * positions.len());
    out.extend_from_slice(header.as_bytes());
    for (i, p) in positions.iter().enumerate() {
        let w = (origin + p.as_dvec3()).as_vec3();
        for v in w.to_array() {
            out.extend_from_slice(&v.to_le_bytes());
        }
        if let Some(ns) = normals {
            for v in ns[i].to_array() {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
    }
    out
}
