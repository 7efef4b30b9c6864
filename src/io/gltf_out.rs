//! glTF 2.0 writer for a baked point set (SPEC section 5).
//!
//! Layout: one scene, one node (translation = the asset's origin, written as f64 so a large
//! offset keeps its precision), one mesh with one `POINTS` primitive and an unlit material.
//! Attributes, each in its own tightly packed, 4-byte aligned buffer view (target
//! `ARRAY_BUFFER`) of a single buffer:
//! `POSITION` (VEC3 float, min/max from the data), `NORMAL` (VEC3 float, unit length),
//! `COLOR_0` (VEC4 float, linear RGBA) and `_AO` (SCALAR float).
//!
//! Values are made valid rather than trusted: normals are renormalised (a zero or non-finite
//! normal becomes +Z, (0, 0, 1), since glTF requires unit normals), colours and AO are clamped
//! to [0, 1]. Non-finite positions, colours, AO or origin are errors (they would mean a bug
//! upstream, and glTF cannot hold them), as are slices of different lengths and an empty set.
//!
//! The JSON is built with `serde_json` rather than `gltf::json`'s structs because those hold
//! the node translation as f32; the output is checked by the Khronos glTF-Validator in
//! `tests/gltf_validator.rs`.

use std::io::Write;

use base64::Engine as _;
use glam::{Vec3, Vec4};
use serde_json::{json, Value};

use crate::io::{IoError, PointAsset};

const FORMAT: &str = "glTF output";
pub(crate) const ARRAY_BUFFER: u32 = 34962;
pub(crate) const FLOAT: u32 = 5126;
pub(crate) const POINTS: u32 = 0;
pub(crate) const UNLIT: &str = "KHR_materials_unlit";
/// `asset.generator` of every output.
pub(crate) const GENERATOR: &str = concat!("aobake ", env!("CARGO_PKG_VERSION"));

fn bad(msg: impl Into<String>) -> IoError {
    IoError::malformed(FORMAT, msg)
}

/// Encodes the asset as binary glTF (`.glb`), in memory: one buffer the size of the file.
pub fn write_glb(asset: &PointAsset<'_>) -> Result<Vec<u8>, IoError> {
    let glb = Glb::new(asset)?;
    let mut out = Vec::with_capacity(glb.file_len());
    glb.write_to(&mut out).map_err(|e| bad(e.to_string()))?;
    Ok(out)
}

/// A `.glb` of an asset, checked and laid out, ready to be written to any writer without
/// building its buffer in memory (the attributes are encoded as they are written): a file
/// output then needs no memory of its own size.
pub struct Glb<'a> {
    asset: &'a PointAsset<'a>,
    json: Vec<u8>,
    bin_len: usize,
}

impl<'a> Glb<'a> {
    /// Checks the asset ([`check_asset`]) and makes the JSON chunk: every error comes here,
    /// before a byte is written.
    pub fn new(asset: &'a PointAsset<'a>) -> Result<Glb<'a>, IoError> {
        let views = buffer_layout(asset)?;
        let bin_len = views.last().map_or(0, |v| v.offset + v.length);
        let doc = document(asset, &views, bin_len, None)?;
        let json = json_chunk(&doc)?;
        let glb = Glb {
            asset,
            json,
            bin_len,
        };
        u32::try_from(glb.file_len()).map_err(|_| {
            bad(format!(
                "{} bytes is too large for a GLB (limit 4 GiB)",
                glb.file_len()
            ))
        })?;
        Ok(glb)
    }

    /// Bytes of the whole file.
    pub fn file_len(&self) -> usize {
        12 + 8 + self.json.len() + 8 + self.bin_len
    }

    /// Writes the file: the 12-byte header, the JSON chunk, then the BIN chunk attribute by
    /// attribute through a small buffer (the attributes are all f32, so the chunk needs no
    /// padding).
    pub fn write_to(&self, w: &mut impl Write) -> std::io::Result<()> {
        w.write_all(&glb_header(self.file_len(), self.json.len()))?;
        w.write_all(&self.json)?;
        w.write_all(&(self.bin_len as u32).to_le_bytes())?;
        w.write_all(b"BIN\0")?;
        write_buffer(self.asset, w)
    }
}

/// The GLB container of a glTF document and its one binary buffer: the 12-byte header, the
/// JSON chunk padded with spaces and the BIN chunk padded with zeros to 4 bytes, as the GLB
/// layout asks. Shared with the 3D Tiles writer, whose tiles are GLBs.
pub(crate) fn glb_container(doc: &Value, bin: Vec<u8>) -> Result<Vec<u8>, IoError> {
    let json_bytes = json_chunk(doc)?;
    let mut bin_padded = bin;
    while !bin_padded.len().is_multiple_of(4) {
        bin_padded.push(0);
    }
    let total = 12 + 8 + json_bytes.len() + 8 + bin_padded.len();
    u32::try_from(total).map_err(|_| {
        bad(format!(
            "{total} bytes is too large for a GLB (limit 4 GiB)"
        ))
    })?;
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(&glb_header(total, json_bytes.len()));
    out.extend_from_slice(&json_bytes);
    out.extend_from_slice(&(bin_padded.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(&bin_padded);
    Ok(out)
}

/// The document as a GLB's JSON chunk: padded with spaces to 4 bytes.
fn json_chunk(doc: &Value) -> Result<Vec<u8>, IoError> {
    let mut json_bytes = serde_json::to_vec(doc).map_err(|e| bad(e.to_string()))?;
    while !json_bytes.len().is_multiple_of(4) {
        json_bytes.push(b' ');
    }
    Ok(json_bytes)
}

/// The GLB header and the JSON chunk's header (lengths checked to fit by the callers).
fn glb_header(total: usize, json_len: usize) -> [u8; 20] {
    let mut h = [0u8; 20];
    h[0..4].copy_from_slice(b"glTF");
    h[4..8].copy_from_slice(&2u32.to_le_bytes());
    h[8..12].copy_from_slice(&(total as u32).to_le_bytes());
    h[12..16].copy_from_slice(&(json_len as u32).to_le_bytes());
    h[16..20].copy_from_slice(b"JSON");
    h
}

/// Encodes the asset as glTF JSON (`.gltf`) with its one buffer embedded as a base64 data URI.
pub fn write_gltf_embedded(asset: &PointAsset<'_>) -> Result<Vec<u8>, IoError> {
    let (bin, views) = encode_buffer(asset)?;
    let uri = format!(
        "data:application/octet-stream;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(&bin)
    );
    let doc = document(asset, &views, bin.len(), Some(uri))?;
    let mut out = serde_json::to_vec_pretty(&doc).map_err(|e| bad(e.to_string()))?;
    out.push(b'\n');
    Ok(out)
}

/// Encodes the asset as glTF JSON (`.gltf`) whose buffer is the separate file `bin_uri` (a
/// name relative to the `.gltf`, e.g. `model.bin`): returns the JSON and the buffer's bytes.
/// The URI is percent-encoded where glTF's URI rules need it.
pub fn write_gltf_external(
    asset: &PointAsset<'_>,
    bin_uri: &str,
) -> Result<(Vec<u8>, Vec<u8>), IoError> {
    let (bin, views) = encode_buffer(asset)?;
    let doc = document(asset, &views, bin.len(), Some(uri_escape(bin_uri)))?;
    let mut out = serde_json::to_vec_pretty(&doc).map_err(|e| bad(e.to_string()))?;
    out.push(b'\n');
    Ok((out, bin))
}

/// Percent-encodes what a relative URI reference cannot hold as is (RFC 3986 unreserved
/// characters stay).
fn uri_escape(name: &str) -> String {
    let mut out = String::with_capacity(name.len());
    for b in name.bytes() {
        if b.is_ascii_alphanumeric() || matches!(b, b'-' | b'.' | b'_' | b'~') {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

/// One attribute's place in the buffer.
struct ViewInfo {
    offset: usize,
    length: usize,
}

/// What every writer of glTF (a `.glb`, a 3D Tiles tile) refuses: an empty set, slices of
/// different lengths, and a non-finite origin, position, colour or AO (a bug upstream, which
/// glTF cannot hold).
pub(crate) fn check_asset(asset: &PointAsset<'_>) -> Result<(), IoError> {
    if let Some(why) = asset.shape_error() {
        return Err(bad(why));
    }
    if !asset.origin.is_finite() {
        return Err(bad(format!("the origin {} is not finite", asset.origin)));
    }
    if let Some(i) = asset.positions.iter().position(|p| !p.is_finite()) {
        return Err(bad(format!(
            "point {i} has a non-finite position {}",
            asset.positions[i]
        )));
    }
    if let Some(i) = asset.colors.iter().position(|c| !c.is_finite()) {
        return Err(bad(format!(
            "point {i} has a non-finite colour {}",
            asset.colors[i]
        )));
    }
    if let Some(i) = asset.ao.iter().position(|a| !a.is_finite()) {
        return Err(bad(format!(
            "point {i} has a non-finite AO {}",
            asset.ao[i]
        )));
    }
    Ok(())
}

/// Checks the asset and packs the four attributes into one little-endian buffer, in the order
/// POSITION, NORMAL, COLOR_0, _AO (and _BENT_NORMAL).
fn encode_buffer(asset: &PointAsset<'_>) -> Result<(Vec<u8>, Vec<ViewInfo>), IoError> {
    let views = buffer_layout(asset)?;
    let len = views.last().map_or(0, |v| v.offset + v.length);
    let mut bin = Vec::with_capacity(len);
    write_buffer(asset, &mut bin).map_err(|e| bad(e.to_string()))?;
    Ok((bin, views))
}

/// Checks the asset and places its attributes in the buffer: 12, 12, 16 and 4 bytes a point
/// (and 12 for bent normals), one after the other.
fn buffer_layout(asset: &PointAsset<'_>) -> Result<Vec<ViewInfo>, IoError> {
    check_asset(asset)?;
    layout_of(asset.positions.len(), asset.bent_normals.is_some())
}

/// The buffer's views for `n` points: [`buffer_layout`] without the asset.
fn layout_of(n: usize, bent: bool) -> Result<Vec<ViewInfo>, IoError> {
    let mut widths = vec![12, 12, 16, 4];
    if bent {
        widths.push(12);
    }
    let bytes = n
        .checked_mul(widths.iter().sum())
        .filter(|&b| b <= u32::MAX as usize)
        .ok_or_else(|| bad(format!("{n} points is too many for one glTF buffer")))?;
    let mut offset = 0;
    let views = widths
        .iter()
        .map(|w| {
            let view = ViewInfo {
                offset,
                length: n * w,
            };
            offset += n * w;
            view
        })
        .collect();
    debug_assert_eq!(offset, bytes);
    Ok(views)
}

/// Writes the attributes in [`buffer_layout`]'s order, little-endian, through a buffer of
/// [`CHUNK`] bytes.
fn write_buffer(asset: &PointAsset<'_>, w: &mut impl Write) -> std::io::Result<()> {
    let mut chunk = Vec::with_capacity(CHUNK + 16);
    let mut section = |values: &mut dyn Iterator<Item = [f32; 4]>, width: usize| {
        for v in values {
            put(&mut chunk, &v[..width]);
            if chunk.len() >= CHUNK {
                w.write_all(&chunk)?;
                chunk.clear();
            }
        }
        w.write_all(&chunk)?;
        chunk.clear();
        Ok::<(), std::io::Error>(())
    };
    let v3 = |v: Vec3| v.extend(0.0).to_array();
    section(&mut asset.positions.iter().map(|p| v3(*p)), 3)?;
    section(
        &mut asset.normals.iter().map(|n| v3(super::unit_normal(*n))),
        3,
    )?;
    section(
        &mut asset
            .colors
            .iter()
            .map(|c| c.clamp(Vec4::ZERO, Vec4::ONE).to_array()),
        4,
    )?;
    section(
        &mut asset.ao.iter().map(|a| [a.clamp(0.0, 1.0), 0.0, 0.0, 0.0]),
        1,
    )?;
    if let Some(bent) = asset.bent_normals {
        section(&mut bent.iter().map(|d| v3(super::unit_normal(*d))), 3)?;
    }
    Ok(())
}

/// Bytes [`write_buffer`] encodes before each write.
const CHUNK: usize = 64 << 10;

/// Appends floats little-endian, as glTF stores them.
pub(crate) fn put(buf: &mut Vec<u8>, values: &[f32]) {
    for v in values {
        buf.extend_from_slice(&v.to_le_bytes());
    }
}

/// Accessor min/max of the positions, as the f32 values stored.
fn bounds(positions: &[Vec3]) -> (Vec3, Vec3) {
    positions.iter().fold(
        (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
        |(lo, hi), p| (lo.min(*p), hi.max(*p)),
    )
}

/// The one material of every output: unlit (`KHR_materials_unlit`, named in `extensionsUsed`),
/// white, so viewers show the baked `COLOR_0` as it is.
pub(crate) fn unlit_material() -> Value {
    json!({
        "name": "aobake unlit",
        "pbrMetallicRoughness": {
            "baseColorFactor": [1.0, 1.0, 1.0, 1.0],
            "metallicFactor": 0.0,
            "roughnessFactor": 1.0,
        },
        "extensions": { UNLIT: {} },
    })
}

fn document(
    asset: &PointAsset<'_>,
    views: &[ViewInfo],
    buffer_len: usize,
    uri: Option<String>,
) -> Result<Value, IoError> {
    let shape = Shape {
        points: asset.positions.len(),
        bounds: bounds(asset.positions),
        origin: asset.origin,
        extras: asset.extras,
    };
    document_of(&shape, views, buffer_len, uri)
}

/// What the document says of the points besides their buffer: their count, the positions'
/// bounds (as stored), the origin and the report.
struct Shape<'a> {
    points: usize,
    bounds: (Vec3, Vec3),
    origin: glam::DVec3,
    extras: &'a Value,
}

fn document_of(
    shape: &Shape<'_>,
    views: &[ViewInfo],
    buffer_len: usize,
    uri: Option<String>,
) -> Result<Value, IoError> {
    let n = shape.points;
    let (lo, hi) = shape.bounds;
    let f = |x: f32| Value::from(f64::from(x));
    let buffer_views: Vec<Value> = views
        .iter()
        .map(|v| {
            json!({
                "buffer": 0,
                "byteOffset": v.offset,
                "byteLength": v.length,
                "target": ARRAY_BUFFER,
            })
        })
        .collect();
    let accessor = |view: usize, ty: &str| {
        json!({
            "bufferView": view,
            "byteOffset": 0,
            "componentType": FLOAT,
            "count": n,
            "type": ty,
        })
    };
    let mut position = accessor(0, "VEC3");
    position["min"] = json!([f(lo.x), f(lo.y), f(lo.z)]);
    position["max"] = json!([f(hi.x), f(hi.y), f(hi.z)]);
    let mut accessors = vec![
        position,
        accessor(1, "VEC3"),
        accessor(2, "VEC4"),
        accessor(3, "SCALAR"),
    ];
    let mut attributes = json!({
        "POSITION": 0,
        "NORMAL": 1,
        "COLOR_0": 2,
        "_AO": 3,
    });
    if views.len() > 4 {
        accessors.push(accessor(4, "VEC3"));
        attributes["_BENT_NORMAL"] = json!(4);
    }
    let mut buffer = json!({ "byteLength": buffer_len });
    if let Some(uri) = uri {
        buffer["uri"] = Value::String(uri);
    }
    let o = shape.origin;
    let mut node = json!({ "mesh": 0 });
    if o.x != 0.0 || o.y != 0.0 || o.z != 0.0 {
        node["translation"] = json!([o.x, o.y, o.z]);
    }
    Ok(json!({
        "asset": {
            "version": "2.0",
            "generator": GENERATOR,
        },
        "extensionsUsed": [UNLIT],
        "scene": 0,
        "scenes": [{ "nodes": [0] }],
        "nodes": [node],
        "meshes": [{
            "primitives": [{
                "attributes": attributes,
                "material": 0,
                "mode": POINTS,
            }],
            "extras": { "aobake": shape.extras.clone() },
        }],
        "materials": [unlit_material()],
        "accessors": accessors,
        "bufferViews": buffer_views,
        "buffers": [buffer],
    }))
}

/// A `.glb` written a chunk of points at a time (an out-of-core bake's output, whose points
/// come back in order and are never all in memory): each chunk's attributes go to their place
/// in each section of the buffer, held in a file (`bin`); [`GlbChunks::finish`] then writes
/// the header, the JSON (with the report, known only at the end) and copies the buffer after
/// it.
pub struct GlbChunks {
    total: usize,
    views: Vec<ViewInfo>,
    bounds: (Vec3, Vec3),
    origin: glam::DVec3,
    written: usize,
}

impl GlbChunks {
    /// A buffer for `total` points whose stored positions lie in `bounds`.
    pub fn new(
        total: usize,
        bounds: (Vec3, Vec3),
        origin: glam::DVec3,
    ) -> Result<GlbChunks, IoError> {
        let views = layout_of(total, false)?;
        let bin_len = views.last().map_or(0, |v| v.offset + v.length);
        // The JSON takes well under a megabyte: the whole file must fit in 4 GiB.
        if bin_len + (1 << 20) > u32::MAX as usize {
            return Err(bad(format!(
                "{total} points is too many for a GLB (limit 4 GiB)"
            )));
        }
        Ok(GlbChunks {
            total,
            views,
            bounds,
            origin,
            written: 0,
        })
    }

    /// Writes the next points' attributes into `bin`, checked as [`Glb::new`] checks an asset.
    pub fn write(&mut self, asset: &PointAsset<'_>, bin: &std::fs::File) -> Result<(), IoError> {
        use std::os::unix::fs::FileExt;
        check_asset(asset)?;
        let n = asset.positions.len();
        if asset.bent_normals.is_some() || self.written + n > self.total {
            return Err(bad("a chunk does not fit the buffer"));
        }
        let v3 = |v: Vec3| v.to_array();
        let sections: [(usize, Vec<f32>); 4] = [
            (12, asset.positions.iter().flat_map(|p| v3(*p)).collect()),
            (
                12,
                asset
                    .normals
                    .iter()
                    .flat_map(|n| v3(super::unit_normal(*n)))
                    .collect(),
            ),
            (
                16,
                asset
                    .colors
                    .iter()
                    .flat_map(|c| c.clamp(Vec4::ZERO, Vec4::ONE).to_array())
                    .collect(),
            ),
            (4, asset.ao.iter().map(|a| a.clamp(0.0, 1.0)).collect()),
        ];
        let mut bytes = Vec::new();
        for ((width, values), view) in sections.iter().zip(&self.views) {
            bytes.clear();
            put(&mut bytes, values);
            let at = (view.offset + self.written * width) as u64;
            bin.write_all_at(&bytes, at)
                .map_err(|e| bad(format!("writing the buffer: {e}")))?;
        }
        self.written += n;
        Ok(())
    }

    /// Writes the whole `.glb` to `w`: the header, the JSON with `extras`, then the buffer
    /// copied from `bin`.
    pub fn finish(
        self,
        extras: &Value,
        bin: &mut std::fs::File,
        w: &mut impl Write,
    ) -> Result<(), IoError> {
        if self.written != self.total {
            return Err(bad(format!(
                "{} of {} points written",
                self.written, self.total
            )));
        }
        let bin_len = self.views.last().map_or(0, |v| v.offset + v.length);
        let shape = Shape {
            points: self.total,
            bounds: self.bounds,
            origin: self.origin,
            extras,
        };
        let json = json_chunk(&document_of(&shape, &self.views, bin_len, None)?)?;
        let total = 12 + 8 + json.len() + 8 + bin_len;
        u32::try_from(total).map_err(|_| {
            bad(format!(
                "{total} bytes is too large for a GLB (limit 4 GiB)"
            ))
        })?;
        let io = |e: std::io::Error| bad(format!("writing the file: {e}"));
        w.write_all(&glb_header(total, json.len())).map_err(io)?;
        w.write_all(&json).map_err(io)?;
        w.write_all(&(bin_len as u32).to_le_bytes()).map_err(io)?;
        w.write_all(b"BIN\0").map_err(io)?;
        use std::io::Seek;
        bin.seek(std::io::SeekFrom::Start(0)).map_err(io)?;
        let copied =
            std::io::copy(&mut std::io::Read::take(&mut *bin, bin_len as u64), w).map_err(io)?;
        if copied != bin_len as u64 {
            return Err(bad(format!("the buffer holds {copied} of {bin_len} bytes")));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DVec3;

    use crate::io::test_asset::Data;

    fn data() -> Data {
        Data {
            positions: vec![
                Vec3::new(-1.0, 0.5, 2.0),
                Vec3::new(3.0, -4.0, 0.25),
                Vec3::ZERO,
            ],
            normals: vec![
                Vec3::new(0.0, 0.0, 2.0),
                Vec3::ZERO,
                Vec3::new(1.0, 1.0, 0.0),
            ],
            colors: vec![
                Vec4::new(0.5, 0.5, 0.5, 1.0),
                Vec4::new(2.0, -1.0, 0.0, 1.0),
                Vec4::ONE,
            ],
            ao: vec![0.25, 1.5, 0.0],
            extras: json!({"method": "paper", "stages": [{"name": "ao", "seconds": 0.5}]}),
        }
    }

    fn asset(d: &Data, origin: DVec3) -> PointAsset<'_> {
        d.asset(origin, crate::scene::UpAxis::Y)
    }

    /// The streamed GLB (its attributes encoded chunk by chunk as they are written) is, byte
    /// for byte, the container of the whole buffer made in memory, across many chunks and with
    /// bent normals.
    #[test]
    fn the_streamed_glb_is_the_container_of_the_whole_buffer() {
        let n = 20_000;
        let f = |i: usize, k: f32| (i as f32 * 0.37 + k).sin();
        let d = Data {
            positions: (0..n)
                .map(|i| Vec3::new(f(i, 0.0), f(i, 1.0), f(i, 2.0)))
                .collect(),
            normals: (0..n)
                .map(|i| Vec3::new(f(i, 3.0), 1.0, f(i, 4.0)))
                .collect(),
            colors: (0..n)
                .map(|i| Vec4::new(f(i, 5.0), 0.5, 1.5, 1.0))
                .collect(),
            ao: (0..n).map(|i| f(i, 6.0)).collect(),
            extras: json!({"method": "horizon"}),
        };
        let bent: Vec<Vec3> = (0..n).map(|i| Vec3::new(1.0, f(i, 7.0), 0.0)).collect();
        for bent in [None, Some(&bent[..])] {
            let mut a = asset(&d, DVec3::new(10.0, 0.0, -5.0));
            a.bent_normals = bent;
            let (bin, views) = encode_buffer(&a).unwrap();
            assert!(bin.len() > 8 * CHUNK);
            let reference =
                glb_container(&document(&a, &views, bin.len(), None).unwrap(), bin).unwrap();
            let glb = Glb::new(&a).unwrap();
            let mut streamed = Vec::new();
            glb.write_to(&mut streamed).unwrap();
            assert_eq!(glb.file_len(), reference.len());
            assert!(streamed == reference);
            assert!(write_glb(&a).unwrap() == reference);
        }
    }

    fn u32_at(b: &[u8], at: usize) -> usize {
        u32::from_le_bytes(b[at..at + 4].try_into().unwrap()) as usize
    }

    fn floats(bytes: &[u8]) -> Vec<f32> {
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }

    /// The JSON and BIN chunks of a GLB, checking the container's layout rules on the way.
    fn chunks(glb: &[u8]) -> (Value, Vec<u8>) {
        assert_eq!(&glb[..4], b"glTF");
        assert_eq!(u32_at(glb, 4), 2);
        assert_eq!(u32_at(glb, 8), glb.len());
        let json_len = u32_at(glb, 12);
        assert_eq!(&glb[16..20], b"JSON");
        assert_eq!(json_len % 4, 0);
        let json = &glb[20..20 + json_len];
        let bin_at = 20 + json_len;
        let bin_len = u32_at(glb, bin_at);
        assert_eq!(&glb[bin_at + 4..bin_at + 8], b"BIN\0");
        assert_eq!(bin_len % 4, 0);
        assert_eq!(bin_at + 8 + bin_len, glb.len());
        let doc: Value = serde_json::from_slice(json).unwrap();
        (doc, glb[bin_at + 8..].to_vec())
    }

    #[test]
    fn glb_follows_the_spec_layout() {
        let d = data();
        let origin = DVec3::new(1.0e6 + 0.123, -2.0e6 + 0.001, 0.5);
        let glb = write_glb(&asset(&d, origin)).unwrap();
        let (doc, bin) = chunks(&glb);

        assert_eq!(doc["asset"]["version"], "2.0");
        assert_eq!(
            doc["asset"]["generator"],
            format!("aobake {}", env!("CARGO_PKG_VERSION"))
        );
        assert_eq!(doc["scenes"].as_array().unwrap().len(), 1);
        assert_eq!(doc["nodes"].as_array().unwrap().len(), 1);
        assert_eq!(doc["meshes"].as_array().unwrap().len(), 1);
        let t: Vec<f64> = doc["nodes"][0]["translation"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(
            t,
            vec![origin.x, origin.y, origin.z],
            "translation is exact f64"
        );
        let prims = doc["meshes"][0]["primitives"].as_array().unwrap();
        assert_eq!(prims.len(), 1);
        assert_eq!(prims[0]["mode"], 0);
        assert_eq!(doc["meshes"][0]["extras"]["aobake"], d.extras);
        assert_eq!(doc["extensionsUsed"], json!(["KHR_materials_unlit"]));
        assert_eq!(
            doc["materials"][0]["extensions"]["KHR_materials_unlit"],
            json!({})
        );
        assert_eq!(doc["buffers"][0]["byteLength"], bin.len());
        assert!(doc["buffers"][0].get("uri").is_none());

        let attr = |name: &str| -> (Value, Vec<f32>) {
            let a =
                doc["accessors"][prims[0]["attributes"][name].as_u64().unwrap() as usize].clone();
            let v = &doc["bufferViews"][a["bufferView"].as_u64().unwrap() as usize];
            assert_eq!(v["target"], 34962);
            let off = v["byteOffset"].as_u64().unwrap() as usize;
            assert_eq!(off % 4, 0);
            let len = v["byteLength"].as_u64().unwrap() as usize;
            assert_eq!(a["componentType"], 5126);
            assert_eq!(a["count"], 3);
            (a, floats(&bin[off..off + len]))
        };
        let (pa, pos) = attr("POSITION");
        assert_eq!(pa["type"], "VEC3");
        assert_eq!(pa["min"], json!([-1.0, -4.0, 0.0]));
        assert_eq!(pa["max"], json!([3.0, 0.5, 2.0]));
        assert_eq!(pos, vec![-1.0, 0.5, 2.0, 3.0, -4.0, 0.25, 0.0, 0.0, 0.0]);
        let (na, nrm) = attr("NORMAL");
        assert_eq!(na["type"], "VEC3");
        // (0,0,2) renormalised, zero -> +Z, (1,1,0) renormalised.
        let s = std::f32::consts::FRAC_1_SQRT_2;
        let expect = [0.0, 0.0, 1.0, 0.0, 0.0, 1.0, s, s, 0.0];
        assert!(
            nrm.iter().zip(expect).all(|(a, b)| (a - b).abs() < 1e-6),
            "{nrm:?}"
        );
        let (ca, col) = attr("COLOR_0");
        assert_eq!(ca["type"], "VEC4");
        assert_eq!(
            &col[4..8],
            &[1.0, 0.0, 0.0, 1.0],
            "colours are clamped to [0, 1]"
        );
        let (aa, ao) = attr("_AO");
        assert_eq!(aa["type"], "SCALAR");
        assert_eq!(ao, vec![0.25, 1.0, 0.0]);
    }

    #[test]
    fn json_padding_is_spaces() {
        // Four extras lengths: every JSON length modulo 4.
        for extras in ["", "x", "xy", "xyz"] {
            let d2 = Data {
                extras: json!(extras),
                ..data()
            };
            let glb = write_glb(&asset(&d2, DVec3::ZERO)).unwrap();
            let json_len = u32_at(&glb, 12);
            let json = &glb[20..20 + json_len];
            let end = json.iter().rposition(|&c| c == b'}').unwrap();
            assert!(json[end + 1..].iter().all(|&c| c == b' '));
            chunks(&glb);
        }
    }

    #[test]
    fn embedded_gltf_carries_its_buffer() {
        let d = data();
        let bytes = write_gltf_embedded(&asset(&d, DVec3::new(5.0, 6.0, 7.0))).unwrap();
        let doc: Value = serde_json::from_slice(&bytes).unwrap();
        let uri = doc["buffers"][0]["uri"].as_str().unwrap();
        let b64 = uri
            .strip_prefix("data:application/octet-stream;base64,")
            .unwrap();
        let bin = base64::engine::general_purpose::STANDARD
            .decode(b64)
            .unwrap();
        assert_eq!(doc["buffers"][0]["byteLength"], bin.len());
        assert_eq!(bin.len(), 3 * (12 + 12 + 16 + 4));
        assert_eq!(doc["nodes"][0]["translation"], json!([5.0, 6.0, 7.0]));
    }

    #[test]
    fn the_gltf_crate_accepts_the_output() {
        let d = data();
        for bytes in [
            write_glb(&asset(&d, DVec3::ONE)).unwrap(),
            write_gltf_embedded(&asset(&d, DVec3::ONE)).unwrap(),
        ] {
            let g = gltf::Gltf::from_slice(&bytes).unwrap();
            let prim = g.meshes().next().unwrap().primitives().next().unwrap();
            assert_eq!(prim.mode(), gltf::mesh::Mode::Points);
            assert!(prim.material().unlit());
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        let d = data();
        let mut short = data();
        short.ao.pop();
        assert!(write_glb(&asset(&short, DVec3::ZERO)).is_err());
        let mut short = data();
        short.normals.pop();
        assert!(write_gltf_embedded(&asset(&short, DVec3::ZERO)).is_err());
        let empty = Data {
            positions: vec![],
            normals: vec![],
            colors: vec![],
            ao: vec![],
            extras: json!(null),
        };
        assert!(write_glb(&asset(&empty, DVec3::ZERO)).is_err());
        let mut nan = data();
        nan.positions[1].y = f32::NAN;
        assert!(write_glb(&asset(&nan, DVec3::ZERO)).is_err());
        let mut nan = data();
        nan.colors[0].x = f32::INFINITY;
        assert!(write_glb(&asset(&nan, DVec3::ZERO)).is_err());
        assert!(write_glb(&asset(&d, DVec3::new(f64::NAN, 0.0, 0.0))).is_err());
    }
}
