//! Binary little-endian PLY output: [`write_points`] (positions, optional normals) is how the
//! benches hand a sampled cloud to `aobake bake` as a file; [`write_baked`] is the `.ply`
//! output of a bake.

use glam::{DVec3, Vec3};

use crate::io::{IoError, PointAsset};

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

/// Encodes a baked point set as binary little-endian PLY, one vertex per point, in point order:
/// `double x y z` (world coordinates: origin + position, so a georeferenced cloud keeps its
/// precision without a transform PLY could not carry), `float nx ny nz` (unit), `ushort red
/// green blue` (the baked colour, sRGB-encoded over 16 bits as PLY colours are, so dark tones
/// do not band) and `float ao` (the AO before `value`, as glTF's `_AO`).
pub fn write_baked(asset: &PointAsset<'_>) -> Result<Vec<u8>, IoError> {
    let n = asset.positions.len();
    if n == 0 {
        return Err(IoError::malformed(FORMAT, "no points to write"));
    }
    for (name, len) in [
        ("normals", asset.normals.len()),
        ("colors", asset.colors.len()),
        ("ao", asset.ao.len()),
    ] {
        if len != n {
            return Err(IoError::malformed(
                FORMAT,
                format!("{name} has {len} entries for {n} points"),
            ));
        }
    }
    if !asset.origin.is_finite() {
        return Err(IoError::malformed(FORMAT, "the origin is not finite"));
    }
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by aobake {}\n\
         element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n\
         property float nx\nproperty float ny\nproperty float nz\n\
         property ushort red\nproperty ushort green\nproperty ushort blue\n\
         property float ao\nend_header\n",
        env!("CARGO_PKG_VERSION"),
    );
    const PER: usize = 24 + 12 + 6 + 4;
    let bytes = n
        .checked_mul(PER)
        .and_then(|b| b.checked_add(header.len()))
        .ok_or_else(|| IoError::malformed(FORMAT, format!("{n} points is too many")))?;
    let mut out = Vec::with_capacity(bytes);
    out.extend_from_slice(header.as_bytes());
    for i in 0..n {
        let w = asset.origin + asset.positions[i].as_dvec3();
        if !w.is_finite() {
            return Err(IoError::malformed(
                FORMAT,
                format!("point {i} has a non-finite position"),
            ));
        }
        for v in w.to_array() {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for v in super::unit_normal(asset.normals[i]).to_array() {
            out.extend_from_slice(&v.to_le_bytes());
        }
        let c = asset.colors[i];
        for v in [c.x, c.y, c.z] {
            let s = if v.is_finite() {
                linear_to_srgb(v.clamp(0.0, 1.0))
            } else {
                1.0
            };
            out.extend_from_slice(&((s * 65535.0).round() as u16).to_le_bytes());
        }
        let a = asset.ao[i];
        let a = if a.is_finite() {
            a.clamp(0.0, 1.0)
        } else {
            1.0
        };
        out.extend_from_slice(&a.to_le_bytes());
    }
    Ok(out)
}

const FORMAT: &str = "PLY output";

/// The inverse of [`crate::scene::srgb_to_linear`].
pub fn linear_to_srgb(c: f32) -> f32 {
    if c <= 0.003_130_8 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DVec3, Vec4};

    #[test]
    fn baked_ply_reads_back_with_world_positions_colours_and_normals() {
        let positions = vec![Vec3::new(0.25, -0.5, 0.0), Vec3::new(-0.25, 0.5, 1.0)];
        let normals = vec![Vec3::new(0.0, 0.0, 2.0), Vec3::X];
        let colors = vec![Vec4::new(0.5, 0.01, 1.0, 1.0), Vec4::splat(0.2)];
        let ao = vec![0.5, 0.75];
        let extras = serde_json::json!({});
        let asset = PointAsset {
            origin: DVec3::new(1.0e6, 2.0e6, 10.0),
            positions: &positions,
            normals: &normals,
            colors: &colors,
            ao: &ao,
            bent_normals: None,
            extras: &extras,
            write: crate::io::WriteOptions::default(),
        };
        let bytes = write_baked(&asset).unwrap();
        let s = crate::io::ply::read(&bytes).unwrap();
        let w = s.origin + s.positions[1].as_dvec3();
        assert!((w - DVec3::new(1.0e6 - 0.25, 2.0e6 + 0.5, 11.0)).length() < 1e-6);
        let n = s.normals.unwrap();
        assert_eq!(n[0], Vec3::Z);
        let c = s.colors.unwrap();
        assert!((c[0] - Vec4::new(0.5, 0.01, 1.0, 1.0)).abs().max_element() < 1e-4);
        assert!(bytes.windows(17).any(|w| w == b"property float ao"));
    }
}
