//! LAS and LAZ point clouds (ASPRS LAS 1.0 to 1.4; LAZ through the `las` crate's `laz`
//! feature), told apart by the header's point format, not by the extension.
//!
//! Coordinates are georeferenced: the crate applies each record's scale and offset in f64, and
//! [`Scene::from_world`] recentres them in f64 before anything becomes f32, so the offset lands
//! in the output's node translation (glTF) or `xformOp:translate` (USD) and a point at 1e6 m
//! keeps its sub-millimetre position. RGB (point formats 2, 3, 5, 7, 8, 10) becomes the colour:
//! LAS colours are 16-bit sRGB; a file whose every channel is at most 255 was written with
//! 8-bit values (a common writer habit) and is scaled by 255 instead.
//!
//! Hostile input: the header's point count is checked against the bytes present (uncompressed
//! records have a fixed length), and points are read in batches, so a header that lies about
//! its count gives an error naming both counts, never an allocation for the claimed count.

use std::io::Cursor;

use glam::{DVec3, Vec4};

use crate::scene::{srgb_to_linear, Scene, SceneError};

/// Points decoded per batch: bounds what one read allocates whatever the header claims.
const BATCH: u64 = 1 << 16;
/// A LAZ point takes at least this many compressed bits... in practice far more; the bound
/// only keeps a forged count from promising more points than any real file of that size holds.
const MAX_LAZ_POINTS_PER_BYTE: u64 = 64;

#[derive(Debug, thiserror::Error)]
pub enum LasError {
    #[error("invalid LAS/LAZ: {0}")]
    Read(String),
    #[error(
        "invalid LAS: the header declares {declared} points of {record} bytes, but the file \
         holds {available} bytes of point data (room for {fits})"
    )]
    CountMismatch {
        declared: u64,
        record: u64,
        available: u64,
        fits: u64,
    },
    #[error(
        "invalid LAS/LAZ: the header declares {declared} points, but the data ends after {read}"
    )]
    Truncated { declared: u64, read: u64 },
    #[error("invalid LAZ: the header declares {declared} points, more than {limit} could fit in {bytes} bytes")]
    ImplausibleCount {
        declared: u64,
        limit: u64,
        bytes: u64,
    },
    #[error(transparent)]
    Scene(#[from] SceneError),
}

fn read_err(e: impl std::fmt::Display) -> LasError {
    LasError::Read(e.to_string())
}

/// Reads a LAS or LAZ file held in memory.
pub fn read(bytes: &[u8]) -> Result<Scene, LasError> {
    if bytes.len() < 227 || &bytes[..4] != b"LASF" {
        return Err(LasError::Read(
            "not a LAS file (no LASF signature and 227-byte header)".into(),
        ));
    }
    let mut reader = las::Reader::new(Cursor::new(bytes.to_vec())).map_err(read_err)?;
    let header = reader.header().clone();
    let declared = header.number_of_points();
    let format = header.point_format();
    let record = u64::from(format.len());
    let total = bytes.len() as u64;
    if format.is_compressed {
        let limit = total.saturating_mul(MAX_LAZ_POINTS_PER_BYTE);
        if declared > limit {
            return Err(LasError::ImplausibleCount {
                declared,
                limit,
                bytes: total,
            });
        }
    } else {
        // Offset to point data: bytes 96..100 of every LAS header version.
        let offset = u64::from(u32::from_le_bytes([
            bytes[96], bytes[97], bytes[98], bytes[99],
        ]));
        let available = total.saturating_sub(offset);
        let fits = available.checked_div(record).unwrap_or(0);
        if declared > fits {
            return Err(LasError::CountMismatch {
                declared,
                record,
                available,
                fits,
            });
        }
    }
    let has_color = format.has_color;
    // Capacity from what the bytes can hold, not from the header alone.
    let capacity = usize::try_from(declared.min(total)).unwrap_or(0);
    let mut world: Vec<DVec3> = Vec::with_capacity(capacity);
    let mut rgb: Vec<[u16; 3]> = if has_color {
        Vec::with_capacity(capacity)
    } else {
        Vec::new()
    };
    let mut batch = las::PointDataBuilder::new().for_header(&header).build();
    let mut read = 0u64;
    while read < declared {
        let want = BATCH.min(declared - read);
        let got = match reader.fill_points(want, &mut batch) {
            Ok(n) => n,
            Err(_) => return Err(LasError::Truncated { declared, read }),
        };
        if got == 0 {
            return Err(LasError::Truncated { declared, read });
        }
        for p in batch.points() {
            let p = p.map_err(read_err)?;
            world.push(DVec3::new(p.x, p.y, p.z));
            if has_color {
                let c = p.color.unwrap_or(las::Color {
                    red: u16::MAX,
                    green: u16::MAX,
                    blue: u16::MAX,
                });
                rgb.push([c.red, c.green, c.blue]);
            }
        }
        read += got;
    }
    let colors = has_color.then(|| {
        let eight_bit = rgb.iter().all(|c| c.iter().all(|&v| v <= 255));
        let scale = if eight_bit { 255.0 } else { 65535.0 };
        rgb.iter()
            .map(|c| {
                let ch = |v: u16| srgb_to_linear((f64::from(v) / scale) as f32);
                Vec4::new(ch(c[0]), ch(c[1]), ch(c[2]), 1.0)
            })
            .collect()
    });
    Ok(Scene::from_world(world, None, colors, Vec::new())?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn las_bytes(points: &[(f64, f64, f64)], color: bool) -> Vec<u8> {
        let mut builder = las::Builder::from((1, 2));
        builder.point_format = las::point::Format::new(if color { 2 } else { 0 }).unwrap();
        builder.transforms = las::Vector {
            x: las::Transform {
                scale: 0.0001,
                offset: 1.0e6,
            },
            y: las::Transform {
                scale: 0.0001,
                offset: 2.0e6,
            },
            z: las::Transform {
                scale: 0.0001,
                offset: 0.0,
            },
        };
        let header = builder.into_header().unwrap();
        let mut w = las::Writer::new(Cursor::new(Vec::new()), header).unwrap();
        for &(x, y, z) in points {
            let mut p = las::Point {
                x,
                y,
                z,
                ..Default::default()
            };
            if color {
                p.color = Some(las::Color::new(65535, 0, 32768));
            }
            w.write_point(p).unwrap();
        }
        w.into_inner().unwrap().into_inner()
    }

    #[test]
    fn georeferenced_points_keep_their_tenth_of_a_millimetre() {
        let pts = [
            (1.0e6 + 0.1234, 2.0e6 + 5.0, 12.5),
            (1.0e6 + 0.1235, 2.0e6 + 5.0, 12.5),
            (1.0e6 + 3.0, 2.0e6 - 1.0, 10.0),
        ];
        let s = read(&las_bytes(&pts, true)).unwrap();
        for (i, &(x, y, z)) in pts.iter().enumerate() {
            let w = s.origin + s.positions[i].as_dvec3();
            assert!((w - DVec3::new(x, y, z)).length() < 2e-5, "{i}: {w}");
        }
        let c = s.colors.unwrap();
        assert!((c[0].x - 1.0).abs() < 1e-6 && c[0].y == 0.0);
    }

    #[test]
    fn a_lying_point_count_is_an_error() {
        let mut b = las_bytes(&[(1.0e6, 2.0e6, 0.0), (1.0e6, 2.0e6, 1.0)], false);
        // LAS 1.2 legacy point count at byte 107.
        b[107..111].copy_from_slice(&1_000_000_000u32.to_le_bytes());
        let e = read(&b).unwrap_err().to_string();
        assert!(e.contains("1000000000"), "{e}");
        // Fewer bytes than two records: truncated.
        let b = las_bytes(&[(1.0e6, 2.0e6, 0.0), (1.0e6, 2.0e6, 1.0)], false);
        assert!(read(&b[..b.len() - 5]).is_err());
        assert!(read(b"LASF").is_err());
        assert!(read(&[0u8; 400]).is_err());
    }
}
