//! LAS 1.4 and LAZ output (SPEC section 9), through the `las` crate: scans go back to the tools
//! that made them.
//!
//! **A LAS/LAZ input** ([`InputData::las`]): every input record is written back byte for byte,
//! in input order, with the input's scale, offset, point format, global encoding, file source
//! id and VLRs/EVLRs (the CRS among them; laszip's and COPC's, which describe the input's
//! compressed layout, are not kept). Intensity, returns, classification and its flags, scan
//! angle, user data, point source id, GPS time, RGB, NIR, waveform packets and the input's own
//! extra bytes are therefore identical; the integer coordinates too, so no position moves.
//! The AO is appended to each record as one more extra-bytes dimension, `ao` (f32, 0 fully
//! occluded to 1 open, before `value` is applied, as glTF's `_AO`), after the input's own extra
//! bytes, and described in the EXTRA_BYTES VLR after the input's own descriptions. Where the
//! input's descriptions do not cover its extra bytes exactly, they are completed (or, when they
//! do not parse or describe more bytes than there are, replaced) by "undocumented extra bytes"
//! descriptors (data type 0), so that `ao`'s descriptor always lands on `ao`'s bytes.
//!
//! The point format is the input's: a legacy format (0 to 5) is valid in LAS 1.4 and already
//! holds what the input had. It is raised only to carry RGB that the input lacks when the shade
//! is asked for ([`WriteOptions::rgb_shade`]): 0 to 2, 1 to 3, 4 to 5, 6 to 7, 9 to 10 (which
//! also adds NIR, written as 0), the RGB inserted where the format puts it.
//!
//! **Any other input** (PLY, glTF, E57, USD, meshes...): point format 6 (7 with RGB) with the
//! XYZ, return 1 of 1, and `ao`. The offset is the asset's origin (the bounding-box centre the
//! positions are relative to) and one scale for the three axes, a power of ten chosen from the
//! extent so that the farthest point needs about 2^30 steps: the rounding error is then about
//! 2^-31 of the extent, 128 times finer than the f32 positions it comes from, far below any
//! point spacing. RGB is the input's colours when it had some.
//!
//! **RGB.** Without `rgb_shade`, RGB is what the input had (a LAS input's bytes; others' colours
//! encoded as 16-bit sRGB). With it, RGB is the baked shade: the asset's colour (the input
//! colour, white when none, times the brightness) encoded as 16-bit sRGB, `round(65535 *
//! srgb(c))`, as LAS colours are.

use std::io::Cursor;

use las::point::Format;
use las::raw;
use las::{Builder, GpsTimeType, PointDataBuilder, Transform, Vector, Version, Vlr, Writer};

use super::las::{EXTRA_BYTES_RECORD_ID, EXTRA_BYTES_USER_ID};
use super::ply_out::linear_to_srgb;
use super::{InputData, IoError, PointAsset};
use crate::scene::{las_record_len, LasSource};

/// Why a LAS/LAZ output could not be written.
#[derive(Debug, thiserror::Error)]
pub enum LasWriteError {
    #[error("LAS output: {0}")]
    Asset(String),
    #[error(
        "LAS output: the input's {records} LAS records do not match the {points} baked points"
    )]
    RecordCount { records: usize, points: usize },
    #[error("LAS output: the input's LAS records are not of their point format {0}")]
    Records(u8),
    #[error("LAS output: the {what} crate failed ({message})")]
    Crate { what: &'static str, message: String },
}

fn crate_err(e: impl std::fmt::Display) -> LasWriteError {
    LasWriteError::Crate {
        what: "las",
        message: e.to_string(),
    }
}

/// Bytes of the `ao` dimension: one f32.
const AO_BYTES: u16 = 4;
/// An EXTRA_BYTES descriptor (LAS 1.4 R15).
const DESCRIPTOR: usize = 192;

/// Encodes a baked point set as LAS 1.4 (`compressed`: LAZ).
pub fn write(
    asset: &PointAsset<'_>,
    input: &InputData<'_>,
    compressed: bool,
) -> Result<Vec<u8>, IoError> {
    let n = asset.ao.len();
    if n == 0 {
        return Err(LasWriteError::Asset("no points to write".into()).into());
    }
    for (name, len) in [
        ("positions", asset.positions.len()),
        ("colors", asset.colors.len()),
        ("input colours", input.colors.map_or(n, <[_]>::len)),
    ] {
        if len != n {
            return Err(
                LasWriteError::Asset(format!("{name} has {len} entries for {n} points")).into(),
            );
        }
    }
    let (mut format, transforms, mut builder, records) = match input.las {
        Some(src) => keep_records(asset, src)?,
        None => new_records(asset, input)?,
    };
    format.is_compressed = compressed;
    builder.point_format = format;
    builder.transforms = transforms;
    builder.generating_software = concat!("aobake ", env!("CARGO_PKG_VERSION")).into();
    let header = builder.into_header().map_err(crate_err)?;
    let mut uncompressed = format;
    uncompressed.is_compressed = false;
    let points = PointDataBuilder::new()
        .with_format(uncompressed)
        .with_transforms(transforms)
        .build_from_bytes(records)
        .map_err(crate_err)?;
    let mut writer = Writer::new(Cursor::new(Vec::new()), header).map_err(crate_err)?;
    writer.write_points(&points).map_err(crate_err)?;
    Ok(writer.into_inner().map_err(crate_err)?.into_inner())
}

/// The shade of point `i` as 16-bit sRGB, little-endian R, G, B.
fn shade_rgb(asset: &PointAsset<'_>, i: usize) -> [u8; 6] {
    rgb16(asset.colors[i].truncate().to_array())
}

/// A linear colour as 16-bit sRGB (a non-finite channel is white), little-endian R, G, B.
fn rgb16(linear: [f32; 3]) -> [u8; 6] {
    let mut out = [0u8; 6];
    for (k, v) in linear.into_iter().enumerate() {
        let s = if v.is_finite() {
            linear_to_srgb(v.clamp(0.0, 1.0))
        } else {
            1.0
        };
        let q = (s * 65535.0).round() as u16;
        out[2 * k..2 * k + 2].copy_from_slice(&q.to_le_bytes());
    }
    out
}

fn ao_bytes(a: f32) -> [u8; 4] {
    let a = if a.is_finite() {
        a.clamp(0.0, 1.0)
    } else {
        1.0
    };
    a.to_le_bytes()
}

type Parts = (Format, Vector<Transform>, Builder, Vec<u8>);

/// A LAS 1.4 header builder with the EXTRA_BYTES VLR `descriptors`.
fn builder_with(descriptors: Vec<u8>) -> Builder {
    let mut b = Builder::from((1, 4));
    b.version = Version::new(1, 4);
    b.vlrs.push(Vlr {
        user_id: EXTRA_BYTES_USER_ID.into(),
        record_id: EXTRA_BYTES_RECORD_ID,
        description: "Extra Bytes Record".into(),
        data: descriptors,
    });
    b
}

/// The input's records, each with the AO appended (and the shade written or inserted as RGB).
fn keep_records(asset: &PointAsset<'_>, src: &LasSource) -> Result<Parts, IoError> {
    let n = asset.ao.len();
    let base = las_record_len(src.format).ok_or(LasWriteError::Records(src.format))?;
    let len = usize::from(src.record_len);
    if src.record_len < base || src.records.len() != len.saturating_mul(n) {
        return Err(LasWriteError::RecordCount {
            records: src.len(),
            points: n,
        }
        .into());
    }
    let extra = src.extra_bytes();
    let input_format = Format::new(src.format).map_err(crate_err)?;
    let shade = asset.write.rgb_shade;
    let add_rgb = shade && !input_format.has_color;
    let number = if add_rgb {
        match src.format {
            0 => 2,
            1 => 3,
            4 => 5,
            6 => 7,
            9 => 10,
            f => return Err(LasWriteError::Records(f).into()),
        }
    } else {
        src.format
    };
    let mut format = Format::new(number).map_err(crate_err)?;
    format.extra_bytes = extra
        .checked_add(AO_BYTES)
        .ok_or_else(|| LasWriteError::Asset("the records have too many extra bytes".into()))?;
    // RGB follows the GPS time (legacy formats) or starts at byte 30 (extended ones), NIR
    // follows RGB (format 8 and 10), and the extra bytes end the record (LAS 1.4 R15, the tables
    // of the point formats; the `las` crate's field order is the same).
    let color_at = if input_format.is_extended {
        30
    } else if input_format.has_gps_time {
        28
    } else {
        20
    };
    let add_nir = format.has_nir && !input_format.has_nir;
    let out_len = usize::from(format.len());
    let mut records = Vec::with_capacity(out_len.saturating_mul(n));
    for (i, rec) in src.records.chunks_exact(len).enumerate() {
        records.extend_from_slice(&rec[..color_at]);
        let rest = if add_rgb {
            records.extend_from_slice(&shade_rgb(asset, i));
            if add_nir {
                records.extend_from_slice(&[0, 0]);
            }
            color_at
        } else if shade {
            records.extend_from_slice(&shade_rgb(asset, i));
            color_at + 6
        } else {
            color_at
        };
        records.extend_from_slice(&rec[rest..]);
        records.extend_from_slice(&ao_bytes(asset.ao[i]));
    }
    let mut descriptors = input_descriptors(&src.extra_bytes_vlr, usize::from(extra));
    descriptors.extend_from_slice(&ao_descriptor());
    let mut b = builder_with(descriptors);
    b.gps_time_type = if src.global_encoding & 1 != 0 {
        GpsTimeType::Standard
    } else {
        GpsTimeType::Week
    };
    b.has_synthetic_return_numbers = src.global_encoding & 8 != 0;
    b.has_wkt_crs = src.global_encoding & 16 != 0;
    b.file_source_id = src.file_source_id;
    for v in &src.vlrs {
        let vlr = Vlr {
            user_id: v.user_id.clone(),
            record_id: v.record_id,
            description: v.description.clone(),
            data: v.data.clone(),
        };
        if v.extended {
            b.evlrs.push(vlr);
        } else {
            b.vlrs.push(vlr);
        }
    }
    let transforms = Vector {
        x: Transform {
            scale: src.scale[0],
            offset: src.offset[0],
        },
        y: Transform {
            scale: src.scale[1],
            offset: src.offset[1],
        },
        z: Transform {
            scale: src.scale[2],
            offset: src.offset[2],
        },
    };
    Ok((format, transforms, b, records))
}

/// Records of format 6 or 7 for an input without LAS records.
fn new_records(asset: &PointAsset<'_>, input: &InputData<'_>) -> Result<Parts, IoError> {
    let n = asset.ao.len();
    if !asset.origin.is_finite() {
        return Err(LasWriteError::Asset("the origin is not finite".into()).into());
    }
    let half = asset
        .positions
        .iter()
        .map(|p| f64::from(p.abs().max_element()))
        .fold(0.0f64, f64::max);
    if !half.is_finite() {
        return Err(LasWriteError::Asset("a position is not finite".into()).into());
    }
    let scale = scale_for(half);
    let rgb = asset.write.rgb_shade || input.colors.is_some();
    let mut format = Format::new(if rgb { 7 } else { 6 }).map_err(crate_err)?;
    format.extra_bytes = AO_BYTES;
    let mut records = Vec::with_capacity(usize::from(format.len()).saturating_mul(n));
    for i in 0..n {
        let q = |v: f32| (f64::from(v) / scale).round() as i32;
        let p = asset.positions[i];
        let color = rgb.then(|| {
            let c = if asset.write.rgb_shade {
                shade_rgb(asset, i)
            } else {
                input
                    .colors
                    .map_or([0xff; 6], |c| rgb16(c[i].truncate().to_array()))
            };
            let ch = |k: usize| u16::from_le_bytes([c[2 * k], c[2 * k + 1]]);
            las::Color::new(ch(0), ch(1), ch(2))
        });
        let point = raw::Point {
            x: q(p.x),
            y: q(p.y),
            z: q(p.z),
            // Return 1 of 1: a point of a surface, not of a pulse's returns.
            flags: raw::point::Flags::ThreeByte(0x11, 0, 0),
            gps_time: Some(0.0),
            color,
            extra_bytes: ao_bytes(asset.ao[i]).to_vec(),
            ..Default::default()
        };
        point.write_to(&mut records, &format).map_err(crate_err)?;
    }
    let t = |offset: f64| Transform { scale, offset };
    let transforms = Vector {
        x: t(asset.origin.x),
        y: t(asset.origin.y),
        z: t(asset.origin.z),
    };
    Ok((
        format,
        transforms,
        builder_with(ao_descriptor().to_vec()),
        records,
    ))
}

/// The power of ten that puts `half` (the largest coordinate about the offset) at about 2^30
/// steps, inside the i32 range with room to spare.
fn scale_for(half: f64) -> f64 {
    if half <= 0.0 {
        return 1e-3;
    }
    let mut scale = 10f64.powf((half / f64::from(1u32 << 30)).log10().ceil());
    // log10 may round below an exact power of ten: keep every coordinate within 2^31 - 2.
    while half / scale > f64::from(i32::MAX - 1) {
        scale *= 10.0;
    }
    scale
}

/// The descriptor of `ao`: an f32 (data type 9) named `ao`, with its range 0 to 1 given (the
/// options' min and max bits; for a floating type they are stored as doubles).
fn ao_descriptor() -> [u8; DESCRIPTOR] {
    let mut d = [0u8; DESCRIPTOR];
    d[2] = 9;
    d[3] = 0b110;
    d[4..6].copy_from_slice(b"ao");
    d[64..72].copy_from_slice(&0.0f64.to_le_bytes());
    d[88..96].copy_from_slice(&1.0f64.to_le_bytes());
    let text = b"ambient occlusion, 1 = open";
    d[160..160 + text.len()].copy_from_slice(text);
    d
}

/// The bytes of one value of an EXTRA_BYTES data type: 1 to 10 are the scalars, 11 to 30 the
/// deprecated 2- and 3-element arrays of them, 0 "undocumented" with its size in `options`.
fn descriptor_len(data_type: u8, options: u8) -> Option<usize> {
    const SIZES: [usize; 10] = [1, 1, 2, 2, 4, 4, 8, 8, 4, 8];
    match data_type {
        0 => Some(usize::from(options)),
        1..=30 => {
            let t = usize::from(data_type - 1);
            Some(SIZES[t % 10] * (t / 10 + 1))
        }
        _ => None,
    }
}

/// The input's descriptors, completed to describe exactly `extra` bytes: kept as they are when
/// they do; followed by undocumented ones for bytes they leave out; replaced by undocumented
/// ones when they cannot be parsed or describe more bytes than there are.
fn input_descriptors(vlr: &[u8], extra: usize) -> Vec<u8> {
    let described = vlr
        .len()
        .is_multiple_of(DESCRIPTOR)
        .then(|| {
            vlr.chunks_exact(DESCRIPTOR)
                .map(|d| descriptor_len(d[2], d[3]))
                .sum::<Option<usize>>()
        })
        .flatten();
    let (mut out, covered) = match described {
        Some(len) if len <= extra => (vlr.to_vec(), len),
        _ => (Vec::new(), 0),
    };
    let mut gap = extra - covered;
    while gap > 0 {
        let chunk = gap.min(255);
        let mut d = [0u8; DESCRIPTOR];
        d[3] = chunk as u8;
        let name = format!("undocumented_{}", out.len() / DESCRIPTOR);
        d[4..4 + name.len()].copy_from_slice(name.as_bytes());
        out.extend_from_slice(&d);
        gap -= chunk;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::WriteOptions;
    use glam::{DVec3, Vec3, Vec4};

    #[test]
    fn scales_are_powers_of_ten_that_fit_the_extent() {
        for half in [1e-6, 0.5, 1.0, 7.3, 1e3, 1.0737e3, 5e5, 1e9] {
            let s = scale_for(half);
            let steps = half / s;
            assert!(steps <= f64::from(i32::MAX - 1), "{half}: {s}");
            assert!(steps > 1e8 / 1.1, "{half}: {s} gives {steps} steps");
            let e = s.log10();
            assert!((e - e.round()).abs() < 1e-9, "{s} is a power of ten");
        }
        assert_eq!(scale_for(0.0), 1e-3);
    }

    #[test]
    fn descriptors_are_completed_to_cover_the_extra_bytes() {
        // One u16 described, four bytes present: an undocumented descriptor of 2 follows.
        let mut d = [0u8; DESCRIPTOR];
        d[2] = 3;
        let out = input_descriptors(&d, 4);
        assert_eq!(out.len(), 2 * DESCRIPTOR);
        assert_eq!(&out[..DESCRIPTOR], &d[..]);
        assert_eq!((out[DESCRIPTOR + 2], out[DESCRIPTOR + 3]), (0, 2));
        // Exactly covered: unchanged.
        assert_eq!(input_descriptors(&d, 2), d.to_vec());
        // More described than present, or garbage: replaced.
        let out = input_descriptors(&d, 1);
        assert_eq!((out.len(), out[2], out[3]), (DESCRIPTOR, 0, 1));
        assert_eq!(input_descriptors(&[1, 2, 3], 0), Vec::<u8>::new());
        assert_eq!(input_descriptors(&[], 300).len(), 2 * DESCRIPTOR);
        assert_eq!(descriptor_len(30, 0), Some(24));
        assert_eq!(descriptor_len(11, 0), Some(2));
    }

    fn asset_parts() -> (Vec<Vec3>, Vec<Vec4>, Vec<f32>, serde_json::Value) {
        let positions = vec![Vec3::new(0.25, -0.5, 0.0), Vec3::new(-0.25, 0.5, 1.0)];
        let colors = vec![Vec4::new(0.5, 0.01, 1.0, 1.0), Vec4::splat(0.2)];
        (positions, colors, vec![0.5, 0.75], serde_json::json!({}))
    }

    #[test]
    fn a_cloud_without_records_reads_back_with_our_reader() {
        let (positions, colors, ao, extras) = asset_parts();
        let normals = vec![Vec3::Z; 2];
        let asset = PointAsset {
            origin: DVec3::new(1.0e6, 2.0e6, 10.0),
            positions: &positions,
            normals: &normals,
            colors: &colors,
            ao: &ao,
            bent_normals: None,
            extras: &extras,
            up: crate::scene::UpAxis::Z,
            write: WriteOptions {
                rgb_shade: true,
                ..WriteOptions::default()
            },
        };
        for compressed in [false, true] {
            let bytes = write(&asset, &InputData::default(), compressed).unwrap();
            let s = crate::io::las::read(&bytes).unwrap();
            for (i, p) in positions.iter().enumerate() {
                let w = s.origin + s.positions[i].as_dvec3();
                assert!((w - (asset.origin + p.as_dvec3())).length() < 1e-6, "{w}");
            }
            let c = s.colors.unwrap();
            assert!((c[0] - colors[0]).abs().max_element() < 1e-4, "{}", c[0]);
            let las = s.las.unwrap();
            assert_eq!((las.format, las.extra_bytes()), (7, 4));
            let rec = &las.records[las.records.len() - 4..];
            assert_eq!(f32::from_le_bytes(rec.try_into().unwrap()), 0.75);
        }
    }

    #[test]
    fn records_that_do_not_match_the_points_are_an_error() {
        let (positions, colors, ao, extras) = asset_parts();
        let normals = vec![Vec3::Z; 2];
        let asset = PointAsset {
            origin: DVec3::ZERO,
            positions: &positions,
            normals: &normals,
            colors: &colors,
            ao: &ao,
            bent_normals: None,
            extras: &extras,
            up: crate::scene::UpAxis::Z,
            write: WriteOptions::default(),
        };
        let src = LasSource {
            format: 0,
            record_len: 20,
            scale: [0.01; 3],
            offset: [0.0; 3],
            global_encoding: 0,
            file_source_id: 0,
            extra_bytes_vlr: Vec::new(),
            vlrs: Vec::new(),
            records: vec![0; 20 * 3],
        };
        let input = InputData {
            colors: None,
            las: Some(&src),
            meters_per_unit: None,
        };
        let e = write(&asset, &input, false).unwrap_err().to_string();
        assert!(e.contains("3 LAS records") && e.contains("2 baked"), "{e}");
    }
}
