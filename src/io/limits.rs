//! Header-only checks of [`DecodeLimits`] for the formats whose readers do not take limits
//! themselves (glTF, PLY): the counts their headers declare are read without decoding
//! anything and refused before the reader allocates for them.
//!
//! These are estimates from declared counts; what a header does not declare (an OBJ's or
//! XYZ's lines) is bounded by the input's own size and by the decoded-count check in
//! [`super::read_bytes_limited`].

use super::{DecodeLimits, InputFormat, IoError, BYTES_PER_DECODED_POINT};

/// The PLY header ends within this many bytes, or it is not one this check reads (the reader
/// then reports it).
const MAX_PLY_HEADER: usize = 1 << 20;
/// Memory a decoded face takes at least (a fan-triangulated polygon: one `[u32; 3]` triangle,
/// with the reader's list buffer).
const BYTES_PER_FACE: u64 = 32;

/// Checks a PLY header's `element vertex N` and `element face N` against `limits`.
pub(crate) fn check_ply(bytes: &[u8], limits: &DecodeLimits) -> Result<(), IoError> {
    let head = &bytes[..bytes.len().min(MAX_PLY_HEADER)];
    let Some(end) = head.windows(10).position(|w| w == b"end_header") else {
        return Ok(()); // not a header this check can read: the reader says why
    };
    let text = String::from_utf8_lossy(&head[..end]);
    let (mut vertices, mut faces) = (0u64, 0u64);
    for line in text.lines() {
        let mut words = line.split_whitespace();
        if words.next() != Some("element") {
            continue;
        }
        let name = words.next().unwrap_or("");
        let Some(count) = words.next().and_then(|c| c.parse::<u64>().ok()) else {
            continue;
        };
        match name {
            "vertex" => vertices = vertices.saturating_add(count),
            "face" => faces = faces.saturating_add(count),
            _ => {}
        }
    }
    limits.check_points("the PLY header", vertices)?;
    let bytes = vertices
        .saturating_mul(BYTES_PER_DECODED_POINT)
        .saturating_add(faces.saturating_mul(BYTES_PER_FACE));
    limits.check_bytes(
        &format!("the {vertices} vertices and {faces} faces the PLY header declares"),
        bytes,
    )
}

/// The JSON of a `.glb` (its first chunk) or a `.gltf` (all of it).
fn gltf_json(bytes: &[u8], format: InputFormat) -> Option<&[u8]> {
    if format == InputFormat::Glb || bytes.starts_with(b"glTF") {
        // 12-byte header, then the first chunk: u32 length, u32 type ("JSON"), data.
        let len = u32::from_le_bytes(bytes.get(12..16)?.try_into().ok()?) as usize;
        if bytes.get(16..20)? != b"JSON" {
            return None;
        }
        bytes.get(20..20usize.checked_add(len)?)
    } else {
        Some(bytes)
    }
}

/// Checks the accessor counts a glTF declares: the points (POSITION accessors of every mesh,
/// once per node that instances it) against `max_points`, and those with the index
/// accessors' memory against `max_bytes`.
pub(crate) fn check_gltf(
    bytes: &[u8],
    format: InputFormat,
    limits: &DecodeLimits,
) -> Result<(), IoError> {
    let Some(json) = gltf_json(bytes, format) else {
        return Ok(()); // the reader reports a malformed container
    };
    let Ok(doc) = serde_json::from_slice::<serde_json::Value>(json) else {
        return Ok(()); // the reader reports malformed JSON
    };
    let empty = Vec::new();
    let list = |key: &str| doc.get(key).and_then(|v| v.as_array()).unwrap_or(&empty);
    let accessors = list("accessors");
    let count = |index: Option<&serde_json::Value>| -> u64 {
        index
            .and_then(|i| i.as_u64())
            .and_then(|i| accessors.get(usize::try_from(i).ok()?))
            .and_then(|a| a.get("count"))
            .and_then(|c| c.as_u64())
            .unwrap_or(0)
    };
    let meshes = list("meshes");
    // How many nodes instance each mesh (at least once: the reader may read unplaced meshes).
    let mut uses = vec![0u64; meshes.len()];
    for node in list("nodes") {
        if let Some(m) = node.get("mesh").and_then(|m| m.as_u64()) {
            if let Some(u) = usize::try_from(m).ok().and_then(|m| uses.get_mut(m)) {
                *u = u.saturating_add(1);
            }
        }
    }
    let (mut points, mut indices) = (0u64, 0u64);
    for (mesh, &n) in meshes.iter().zip(&uses) {
        let n = n.max(1);
        let prims = mesh.get("primitives").and_then(|p| p.as_array());
        for prim in prims.unwrap_or(&empty) {
            let position = prim.get("attributes").and_then(|a| a.get("POSITION"));
            points = points.saturating_add(count(position).saturating_mul(n));
            indices = indices.saturating_add(count(prim.get("indices")).saturating_mul(n));
        }
    }
    limits.check_points("the glTF's POSITION accessors", points)?;
    let bytes = points
        .saturating_mul(BYTES_PER_DECODED_POINT)
        .saturating_add(indices.saturating_mul(4));
    limits.check_bytes(
        &format!("the {points} vertices and {indices} indices the glTF's accessors declare"),
        bytes,
    )
}
