//! Binary little-endian PLY output: [`write_points`] (positions, optional normals) is how the
//! benches hand a sampled cloud to `aobake bake` as a file; [`write_baked`] is the `.ply`
//! output of a bake, laid out for the point-cloud tools (CloudCompare, Open3D) that read it.

use std::io::Write;

use glam::{DVec3, Vec3};

use crate::io::{ColorDepth, IoError, PointAsset};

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
/// - `double x y z`: world coordinates (origin + position), so a georeferenced cloud keeps its
///   precision without a transform PLY could not carry;
/// - `float nx ny nz`: unit normals;
/// - `uchar red green blue` (the default) or `ushort red green blue` (with
///   [`ColorDepth::Sixteen`]): the baked colour, sRGB-encoded. Our colours are linear; PLY
///   readers take 8-bit colours as display values (CloudCompare, Open3D and MeshLab show the
///   bytes as they are), so both depths carry the sRGB transfer function of the linear colour,
///   scaled to 255 or 65535. 8-bit is the default because CloudCompare 2.11 keeps only the low
///   byte of a `ushort` colour (65500 shows as 220) and Open3D's legacy reader divides any
///   colour by 255;
/// - `float scalar_ao`: the AO before `value`, as glTF's `_AO`. The one name every tool sees:
///   CloudCompare loads `scalar_`-prefixed properties as scalar fields (this one as "ao") and
///   skips the others, Open3D's tensor reader (`o3d.t.io`) keeps every float property under its
///   own name. No second `ao` copy: CloudCompare would not load it, it would cost 4 bytes a
///   point, and two copies could disagree once one tool edits a scalar field;
/// - `float bent_nx bent_ny bent_nz` when the `bent_normals` effect ran (glTF's `_BENT_NORMAL`,
///   unit).
pub fn write_baked(asset: &PointAsset<'_>) -> Result<Vec<u8>, IoError> {
    let ply = BakedPly::new(asset)?;
    let mut out = Vec::with_capacity(ply.file_len());
    ply.write_to(&mut out)
        .map_err(|e| IoError::malformed(FORMAT, e.to_string()))?;
    Ok(out)
}

/// A baked point set checked for [`write_baked`]'s layout, written by [`BakedPly::write_to`]
/// as it goes: a large cloud's file is never whole in memory beside the points.
pub struct BakedPly<'a> {
    asset: &'a PointAsset<'a>,
    header: String,
    sixteen: bool,
    bytes: usize,
}

impl<'a> BakedPly<'a> {
    /// Every check of the output before a byte is written: the lengths agree, the origin and
    /// every world position are finite.
    pub fn new(asset: &'a PointAsset<'a>) -> Result<BakedPly<'a>, IoError> {
        if let Some(why) = asset.shape_error() {
            return Err(IoError::malformed(FORMAT, why));
        }
        let n = asset.positions.len();
        if !asset.origin.is_finite() {
            return Err(IoError::malformed(FORMAT, "the origin is not finite"));
        }
        if let Some(i) = (0..n).find(|&i| !world(asset, i).is_finite()) {
            return Err(IoError::malformed(
                FORMAT,
                format!("point {i} has a non-finite position"),
            ));
        }
        let sixteen = asset.write.color_depth == ColorDepth::Sixteen;
        let color_bytes = if sixteen { 6 } else { 3 };
        let header = baked_header(n as u64, sixteen, asset.bent_normals.is_some());
        let per = 24 + 12 + color_bytes + 4 + if asset.bent_normals.is_some() { 12 } else { 0 };
        let bytes = n
            .checked_mul(per)
            .and_then(|b| b.checked_add(header.len()))
            .ok_or_else(|| IoError::malformed(FORMAT, format!("{n} points is too many")))?;
        Ok(BakedPly {
            asset,
            header,
            sixteen,
            bytes,
        })
    }

    /// The file's length in bytes.
    pub fn file_len(&self) -> usize {
        self.bytes
    }

    /// Writes the file, a point at a time (give it a buffered writer).
    pub fn write_to(&self, w: &mut impl Write) -> std::io::Result<()> {
        w.write_all(self.header.as_bytes())?;
        write_rows(self.asset, self.sixteen, w)
    }
}

/// [`write_baked`]'s header for `n` points.
fn baked_header(n: u64, sixteen: bool, bent: bool) -> String {
    let color_type = if sixteen { "ushort" } else { "uchar" };
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by aobake {}\n\
         element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n\
         property float nx\nproperty float ny\nproperty float nz\n\
         property {color_type} red\nproperty {color_type} green\nproperty {color_type} blue\n\
         property float scalar_ao\n",
        env!("CARGO_PKG_VERSION"),
    );
    if bent {
        header.push_str("property float bent_nx\nproperty float bent_ny\nproperty float bent_nz\n");
    }
    header.push_str("end_header\n");
    header
}

/// [`write_baked`]'s rows of the points of `asset`, in order.
fn write_rows(asset: &PointAsset<'_>, sixteen: bool, w: &mut impl Write) -> std::io::Result<()> {
    for i in 0..asset.positions.len() {
        for v in world(asset, i).to_array() {
            w.write_all(&v.to_le_bytes())?;
        }
        for v in super::unit_normal(asset.normals[i]).to_array() {
            w.write_all(&v.to_le_bytes())?;
        }
        let c = asset.colors[i];
        for v in [c.x, c.y, c.z] {
            let s = if v.is_finite() {
                linear_to_srgb(v.clamp(0.0, 1.0))
            } else {
                1.0
            };
            if sixteen {
                w.write_all(&((s * 65535.0).round() as u16).to_le_bytes())?;
            } else {
                w.write_all(&[(s * 255.0).round() as u8])?;
            }
        }
        let a = asset.ao[i];
        let a = if a.is_finite() {
            a.clamp(0.0, 1.0)
        } else {
            1.0
        };
        w.write_all(&a.to_le_bytes())?;
        if let Some(bent) = asset.bent_normals {
            for v in super::unit_normal(bent[i]).to_array() {
                w.write_all(&v.to_le_bytes())?;
            }
        }
    }
    Ok(())
}

/// A baked `.ply` written a chunk of points at a time, in [`write_baked`]'s layout: what an
/// out-of-core bake writes as its tiles' results come back in input order.
#[derive(Debug, Clone, Copy)]
pub struct PlyChunks {
    total: u64,
    written: u64,
    sixteen: bool,
    bent: bool,
}

impl PlyChunks {
    /// Writes the header of a file of `total` points, with the `_BENT_NORMAL` columns when
    /// `bent`.
    pub fn start(
        total: u64,
        depth: ColorDepth,
        bent: bool,
        w: &mut impl Write,
    ) -> std::io::Result<PlyChunks> {
        let sixteen = depth == ColorDepth::Sixteen;
        w.write_all(baked_header(total, sixteen, bent).as_bytes())?;
        Ok(PlyChunks {
            total,
            written: 0,
            sixteen,
            bent,
        })
    }

    /// Writes the rows of the next points, after checking them as [`BakedPly::new`] does.
    pub fn write(&mut self, asset: &PointAsset<'_>, w: &mut impl Write) -> Result<(), IoError> {
        if let Some(why) = asset.shape_error() {
            return Err(IoError::malformed(FORMAT, why));
        }
        let n = asset.positions.len() as u64;
        if asset.bent_normals.is_some() != self.bent || self.written + n > self.total {
            return Err(IoError::malformed(
                FORMAT,
                "a chunk does not fit the header",
            ));
        }
        if let Some(i) = (0..asset.positions.len()).find(|&i| !world(asset, i).is_finite()) {
            return Err(IoError::malformed(
                FORMAT,
                format!(
                    "point {} has a non-finite position",
                    self.written + i as u64
                ),
            ));
        }
        write_rows(asset, self.sixteen, w)
            .map_err(|e| IoError::malformed(FORMAT, e.to_string()))?;
        self.written += n;
        Ok(())
    }

    /// Checks that every point the header declares was written.
    pub fn finish(self) -> Result<(), IoError> {
        if self.written != self.total {
            return Err(IoError::malformed(
                FORMAT,
                format!("{} of {} points written", self.written, self.total),
            ));
        }
        Ok(())
    }
}

/// Point `i`'s world coordinates.
fn world(asset: &PointAsset<'_>, i: usize) -> DVec3 {
    asset.origin + asset.positions[i].as_dvec3()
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
        let bent = [Vec3::new(0.0, 3.0, 0.0), Vec3::new(1.0, 1.0, 0.0)];
        let extras = serde_json::json!({});
        for (depth, ty, step) in [
            (ColorDepth::Eight, "uchar", 255.0),
            (ColorDepth::Sixteen, "ushort", 65535.0),
        ] {
            for bent_normals in [None, Some(&bent[..])] {
                let asset = PointAsset {
                    origin: DVec3::new(1.0e6, 2.0e6, 10.0),
                    positions: &positions,
                    normals: &normals,
                    colors: &colors,
                    ao: &ao,
                    bent_normals,
                    extras: &extras,
                    up: crate::scene::UpAxis::Y,
                    write: crate::io::WriteOptions {
                        color_depth: depth,
                        ..Default::default()
                    },
                };
                let bytes = write_baked(&asset).unwrap();
                let text = String::from_utf8_lossy(&bytes);
                assert!(text.contains(&format!("property {ty} red\n")), "{text}");
                assert!(text.contains("property float scalar_ao\n"), "{text}");
                assert!(!text.contains("property float ao\n"), "{text}");
                assert_eq!(
                    text.contains("property float bent_nx\n"),
                    bent_normals.is_some()
                );
                let s = crate::io::ply::read(&bytes).unwrap();
                let w = s.origin + s.positions[1].as_dvec3();
                assert!((w - DVec3::new(1.0e6 - 0.25, 2.0e6 + 0.5, 11.0)).length() < 1e-6);
                let n = s.normals.unwrap();
                assert_eq!(n[0], Vec3::Z);
                // Both depths hold sRGB values: within half a step of the linear colour's.
                let c = s.colors.unwrap();
                for (got, want) in c.iter().zip(&colors) {
                    for k in 0..3 {
                        let d = (linear_to_srgb(got[k]) - linear_to_srgb(want[k])).abs();
                        assert!(d <= 0.5 / step + 1e-5, "{depth:?}: {got} for {want}");
                    }
                }
            }
        }
    }

    #[test]
    fn eight_bit_colours_are_the_srgb_bytes_and_bent_normals_follow_the_ao() {
        let positions = vec![Vec3::ZERO];
        let normals = vec![Vec3::Z];
        // Linear 0.2158605 is sRGB 128 of 255; 0.0 and 1.0 are the ends.
        let colors = vec![Vec4::new(0.0, 0.215_860_5, 1.0, 1.0)];
        let ao = vec![0.25];
        let bent = vec![Vec3::new(0.0, 0.0, -2.0)];
        let extras = serde_json::json!({});
        let asset = PointAsset {
            origin: DVec3::ZERO,
            positions: &positions,
            normals: &normals,
            colors: &colors,
            ao: &ao,
            bent_normals: Some(&bent),
            extras: &extras,
            up: crate::scene::UpAxis::Y,
            write: crate::io::WriteOptions::default(),
        };
        let bytes = write_baked(&asset).unwrap();
        let body = &bytes[bytes.len() - (24 + 12 + 3 + 4 + 12)..];
        assert_eq!(&body[36..39], &[0, 128, 255]);
        assert_eq!(f32::from_le_bytes(body[39..43].try_into().unwrap()), 0.25);
        let bz = f32::from_le_bytes(body[51..55].try_into().unwrap());
        assert_eq!(bz, -1.0);
    }
}
