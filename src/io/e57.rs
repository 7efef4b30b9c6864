//! ASTM E57 scans, through the `e57` crate: every point cloud ("scan") of the file, each with
//! its pose (rotation and translation into the file's coordinates) applied, in file order.
//!
//! Spherical records are converted to Cartesian; points the file marks invalid are skipped.
//! Colours are normalised by the file's colour limits and taken as sRGB. Where a scan's
//! scanner position is known (it has a pose, or it stores spherical coordinates, whose origin
//! is the scanner) it is recorded per point in [`Scene::viewpoints`], and estimated normals are
//! turned toward it: a scan sees the side of a surface that faces its scanner. The scene is
//! Z up ([`Scene::up`]), as scans are.
//!
//! Hostile input: the header's lengths are checked against the bytes before the crate reads
//! anything, every page's CRC-32C is verified as it is read (a flipped byte is an error naming
//! the checksum), and a scan's declared record count is bounded by what its bytes can hold.
//! Before any point is read, every scan's prototype is checked for records that take no bits
//! (every field an Integer or ScaledInteger with minimum >= maximum): the `e57` crate fills
//! such fields without reading, and with no field that reads bits it fills without end (4 GB
//! in seconds). The scans' record counts are checked against the caller's [`DecodeLimits`].

use std::io::Cursor;

use glam::{DMat3, DQuat, DVec3, Vec3, Vec4};

use super::{DecodeLimits, IoError};
use crate::scene::{srgb_to_linear, Scene, SceneError, UpAxis};

/// E57's fixed page: 1020 bytes of data and a 4-byte CRC.
const PAGE: u64 = 1024;
const HEADER: usize = 48;

#[derive(Debug, thiserror::Error)]
pub enum E57Error {
    #[error("invalid E57: {0}")]
    Header(String),
    #[error("invalid E57: {0}")]
    Read(String),
    #[error(
        "invalid E57: scan {scan} declares {records} points, more than its {bytes} bytes can hold"
    )]
    ImplausibleCount {
        scan: usize,
        records: u64,
        bytes: u64,
    },
    #[error("invalid E57: scan {scan} ends after {read} of its {records} points")]
    Truncated {
        scan: usize,
        read: u64,
        records: u64,
    },
    #[error(
        "invalid E57: the records of scan {scan} take 0 bits (every field of its prototype is an \
         integer whose minimum is not below its maximum), so its points cannot be read"
    )]
    ZeroBitRecord { scan: usize },
    #[error("E57 has no Cartesian or spherical points")]
    NoCoordinates,
    #[error(transparent)]
    Scene(#[from] SceneError),
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

/// Checks the 48-byte file header against the bytes present.
fn check_header(bytes: &[u8]) -> Result<(), E57Error> {
    if bytes.len() < HEADER || &bytes[..8] != b"ASTM-E57" {
        return Err(E57Error::Header(
            "no ASTM-E57 signature (not an E57 file)".into(),
        ));
    }
    let len = bytes.len() as u64;
    let phys_length = u64_at(bytes, 16);
    let xml_offset = u64_at(bytes, 24);
    let xml_length = u64_at(bytes, 32);
    let page = u64_at(bytes, 40);
    if page != PAGE {
        return Err(E57Error::Header(format!(
            "page size {page}, expected {PAGE}"
        )));
    }
    if phys_length != len {
        return Err(E57Error::Header(format!(
            "the header declares {phys_length} bytes, the file has {len} (truncated or padded)"
        )));
    }
    // The XML's logical length needs at least that many physical bytes (plus CRCs).
    if xml_offset >= len || xml_length > len - xml_offset {
        return Err(E57Error::Header(format!(
            "the XML section ({xml_length} bytes at {xml_offset}) lies outside the {len}-byte file"
        )));
    }
    Ok(())
}

/// The bits one value of a prototype field takes in the compressed vector, as the E57
/// standard (and the `e57` crate) count them: an integer with minimum >= maximum takes none.
fn field_bits(t: &e57::RecordDataType) -> u64 {
    match *t {
        e57::RecordDataType::Single { .. } => 32,
        e57::RecordDataType::Double { .. } => 64,
        e57::RecordDataType::ScaledInteger { min, max, .. }
        | e57::RecordDataType::Integer { min, max } => {
            let range = i128::from(max) - i128::from(min);
            if range > 0 {
                u64::from(range.ilog2()) + 1
            } else {
                0
            }
        }
    }
}

/// Reads an E57 file held in memory, with no decode limits.
pub fn read(bytes: &[u8]) -> Result<Scene, IoError> {
    read_limited(bytes, &DecodeLimits::UNLIMITED)
}

/// Reads an E57 file held in memory: the header, every scan's prototype and the scans' total
/// record count (against `limits`) are checked before any point is read.
pub fn read_limited(bytes: &[u8], limits: &DecodeLimits) -> Result<Scene, IoError> {
    check_header(bytes)?;
    let reader =
        e57::E57Reader::new(Cursor::new(bytes)).map_err(|e| E57Error::Read(e.to_string()))?;
    let clouds = reader.pointclouds();
    let mut total = 0u64;
    for (scan, pc) in clouds.iter().enumerate() {
        if !pc.has_cartesian() && !pc.has_spherical() {
            continue;
        }
        // A record of 0 bits cannot advance the reader: the crate would generate values for
        // it without end. Records that read at least one bit are bounded by the packet.
        if pc.records > 0 && pc.prototype.iter().all(|r| field_bits(&r.data_type) == 0) {
            return Err(E57Error::ZeroBitRecord { scan }.into());
        }
        total = total.saturating_add(pc.records);
    }
    limits.check_points("the E57's scans", total)?;
    limits.check_decode(
        &format!("the {total} points the E57's scans declare"),
        total,
    )?;
    Ok(decode(reader, bytes.len() as u64)?)
}

fn decode(mut reader: e57::E57Reader<Cursor<&[u8]>>, len: u64) -> Result<Scene, E57Error> {
    let clouds = reader.pointclouds();
    let mut world: Vec<DVec3> = Vec::new();
    let mut colors: Vec<Vec4> = Vec::new();
    let mut any_color = false;
    let mut viewpoints: Vec<DVec3> = Vec::new();
    let mut any_viewpoint = false;
    for (scan, pc) in clouds.iter().enumerate() {
        if !pc.has_cartesian() && !pc.has_spherical() {
            continue;
        }
        // Each record has at least one bit per field; a compressed vector of N points needs at
        // least N/8 bytes, so a count beyond 8 points per byte of the file is a lie.
        if pc.records > len.saturating_mul(8) {
            return Err(E57Error::ImplausibleCount {
                scan,
                records: pc.records,
                bytes: len,
            });
        }
        let (rotation, translation) = match &pc.transform {
            Some(t) => {
                let q = DQuat::from_xyzw(t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w);
                let q = if q.length() > 0.0 && q.is_finite() {
                    q.normalize()
                } else {
                    DQuat::IDENTITY
                };
                (
                    DMat3::from_quat(q),
                    DVec3::new(t.translation.x, t.translation.y, t.translation.z),
                )
            }
            None => (DMat3::IDENTITY, DVec3::ZERO),
        };
        let scanner = (pc.transform.is_some() || pc.has_spherical()).then_some(translation);
        any_viewpoint |= scanner.is_some();
        let has_color = pc.has_color();
        any_color |= has_color;
        let mut points = reader
            .pointcloud_simple(pc)
            .map_err(|e| E57Error::Read(format!("scan {scan}: {e}")))?;
        // The pose is applied here, in f64, so that the scanner position uses the same one.
        points.apply_pose(false);
        points.spherical_to_cartesian(true);
        points.normalize_color(true);
        let mut read = 0u64;
        for p in points {
            let p = p.map_err(|e| E57Error::Read(format!("scan {scan}: {e}")))?;
            read += 1;
            let e57::CartesianCoordinate::Valid { x, y, z } = p.cartesian else {
                continue;
            };
            world.push(rotation * DVec3::new(x, y, z) + translation);
            let c = p
                .color
                .map(|c| {
                    Vec4::new(
                        srgb_to_linear(c.red),
                        srgb_to_linear(c.green),
                        srgb_to_linear(c.blue),
                        1.0,
                    )
                })
                .unwrap_or(Vec4::ONE);
            colors.push(c);
            viewpoints.push(scanner.unwrap_or(DVec3::NAN));
        }
        if read < pc.records {
            return Err(E57Error::Truncated {
                scan,
                read,
                records: pc.records,
            });
        }
    }
    if world.is_empty()
        && clouds
            .iter()
            .all(|pc| !pc.has_cartesian() && !pc.has_spherical())
    {
        return Err(E57Error::NoCoordinates);
    }
    let mut scene = Scene::from_world(world, None, any_color.then_some(colors), Vec::new())?;
    // E57 is a geospatial format: scanners and surveying tools write Z up (SPEC section 8), so
    // the ground effect puts its floor under the lowest Z unless `--up` says otherwise.
    scene.up = Some(UpAxis::Z);
    // Their coordinates are metres (projected CRSs in feet are the rare exception, which
    // `--radius` covers): the default radius of a scan is capped in metres.
    scene.meters_per_unit = Some(1.0);
    if any_viewpoint {
        let origin = scene.origin;
        scene.viewpoints = Some(
            viewpoints
                .iter()
                .map(|v| {
                    if v.is_finite() {
                        (*v - origin).as_vec3()
                    } else {
                        Vec3::NAN
                    }
                })
                .collect(),
        );
    }
    Ok(scene)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn not_e57_and_lying_headers_are_errors() {
        assert!(read(b"").is_err());
        assert!(read(&[0u8; 2048]).is_err());
        let mut b = vec![0u8; 2048];
        b[..8].copy_from_slice(b"ASTM-E57");
        b[40..48].copy_from_slice(&1024u64.to_le_bytes());
        b[16..24].copy_from_slice(&u64::MAX.to_le_bytes());
        let e = read(&b).unwrap_err().to_string();
        assert!(e.contains("declares"), "{e}");
        b[16..24].copy_from_slice(&2048u64.to_le_bytes());
        b[24..32].copy_from_slice(&1024u64.to_le_bytes());
        b[32..40].copy_from_slice(&(1u64 << 40).to_le_bytes());
        let e = read(&b).unwrap_err().to_string();
        assert!(e.contains("outside"), "{e}");
    }
}
