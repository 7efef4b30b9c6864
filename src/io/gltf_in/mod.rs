//! glTF 2.0 reader (`.glb` and `.gltf`) into a [`Scene`].
//!
//! What is read:
//! - the default scene (`scene`), else scene 0, else every root node when the file has no scenes;
//!   every mesh primitive reachable from it, with the node transforms applied in f64
//!   (world = parent * child). The node TRS / matrix values are re-read from the JSON as f64, so a
//!   large translation (a georeferenced scan) keeps its precision. Morph targets, skins and
//!   instancing extensions are ignored (the rest pose is read).
//! - modes `TRIANGLES`, `TRIANGLE_STRIP` and `TRIANGLE_FAN` become triangles (strip winding per the
//!   glTF spec, degenerate triangles of strips/fans dropped, corners swapped under a mirroring
//!   node transform so the winding still marks the front face); `POINTS`, `LINES`, `LINE_LOOP` and
//!   `LINE_STRIP` become points: the vertices the primitive draws (every vertex when it has no
//!   indices, the referenced ones when it does), in vertex order, each once.
//! - `POSITION` (float VEC3), `NORMAL` (float VEC3, transformed by the inverse transpose of the
//!   node matrix and renormalised; zero = "estimate"), `COLOR_0` (float or normalised
//!   u8/u16, RGB or RGBA; glTF colours are already linear). Sparse and normalised accessors are
//!   handled by the `gltf` crate's reader after every accessor range has been checked here.
//!
//! Merging rule: all primitives are merged into one scene. When any primitive yields at least one
//! triangle the scene is a mesh and only the triangle primitives are kept (point and line
//! primitives are dropped with a warning: a mesh is sampled by area, loose points would not
//! be). Otherwise every primitive contributes its points. An attribute present on only some of
//! the kept primitives is filled with white (colours) or zero normals (re-estimated) elsewhere.
//!
//! Buffers: the GLB `BIN` chunk, `data:` URIs (base64), or relative file paths resolved against
//! `base_dir`. Absolute paths, other URI schemes and paths with `..` are refused, and an external
//! buffer without a `base_dir` is an error. The path is then resolved with every symlink
//! followed (`std::fs::canonicalize`) and must still lie inside the real `base_dir` and be a
//! regular file: a symlink out of the folder is refused, one that stays inside it is allowed.
//! (Images are never read: the reader takes geometry and vertex colours only.)
//!
//! Bad input of any kind (truncated GLB, random bytes, accessor ranges outside their buffer,
//! out-of-range indices, unsupported required extensions) is an [`IoError`], never a panic:
//! every accessor is checked against its buffer before the `gltf` crate's reader (which indexes
//! and asserts) touches it.
//!
//! The files, in the order a file is read:
//! - `mod.rs`: the entry point, [`read`], and the container: the GLB chunks, the JSON document
//!   (checked before the `gltf` crate sees it), and the node transforms re-read as f64.
//! - `buffers.rs`: where each buffer's bytes come from (the BIN chunk, a data URI, or a file
//!   inside the glTF's folder, checked through symlinks).
//! - `accessors.rs`: each accessor checked against its buffer view and buffer (sparse accessors
//!   included), then read: positions, normals, colours (normalised integers to floats), indices.
//! - `primitives.rs`: the scene graph's mesh instances and world matrices, each primitive's mode
//!   into triangles or drawn points in world space, and the merging rule.
//! - `tests.rs`: the reader's tests, through [`read`] on hand-built and mutated files.

mod accessors;
mod buffers;
mod primitives;

use std::path::Path;

use glam::{DMat4, DQuat, DVec3};

use crate::io::IoError;
use crate::scene::Scene;
use buffers::load_buffers;
use primitives::{collect_instances, merge, read_primitive};

const FORMAT: &str = "glTF";

fn bad(msg: impl Into<String>) -> IoError {
    IoError::malformed(FORMAT, msg)
}

/// Decodes a `.glb` or `.gltf` (detected by the GLB magic, not by extension).
///
/// `base_dir` resolves external buffer files of a `.gltf`; `None` refuses them.
pub fn read(bytes: &[u8], base_dir: Option<&Path>) -> Result<Scene, IoError> {
    let (json_bytes, bin) = if bytes.starts_with(b"glTF") {
        split_glb(bytes)?
    } else {
        (bytes, None)
    };
    let json_bytes = trim_json(json_bytes);

    let root: gltf::json::Root = serde_json::from_slice(json_bytes)
        .map_err(|e| bad(format!("not a glTF JSON document ({e})")))?;
    // Node transforms again, as f64 (gltf-json stores them as f32).
    let raw: RawRoot = serde_json::from_slice(json_bytes)
        .map_err(|e| bad(format!("not a glTF JSON document ({e})")))?;
    let mut root = root;
    precheck(&mut root)?;
    let document = gltf::Document::from_json(root).map_err(describe_gltf_error)?;

    let buffers = load_buffers(&document, bin, base_dir)?;
    let input_len = bytes.len() + buffers.iter().map(Vec::len).sum::<usize>();

    let instances = collect_instances(&document, &raw)?;
    let mut prims = Vec::new();
    for (mesh, matrix) in instances {
        for primitive in mesh.primitives() {
            let label = format!("meshes[{}].primitives[{}]", mesh.index(), primitive.index());
            prims.push(read_primitive(
                &primitive, &label, &matrix, &buffers, input_len,
            )?);
        }
    }
    merge(prims)
}

// ---------------------------------------------------------------------------------------------
// Container and JSON

/// Splits a GLB into its JSON chunk and optional BIN chunk, checking every length.
fn split_glb(bytes: &[u8]) -> Result<(&[u8], Option<&[u8]>), IoError> {
    let u32_at = |at: usize| -> Option<u32> {
        bytes
            .get(at..at.checked_add(4)?)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    };
    let version = u32_at(4).ok_or_else(|| bad("GLB is truncated (no header)"))?;
    if version != 2 {
        return Err(bad(format!(
            "unsupported GLB version {version} (expected 2)"
        )));
    }
    let length = u32_at(8).ok_or_else(|| bad("GLB is truncated (no header)"))? as usize;
    if length < 12 {
        return Err(bad(format!("GLB header declares {length} bytes")));
    }
    if length > bytes.len() {
        return Err(bad(format!(
            "GLB is truncated: header declares {length} bytes, file has {}",
            bytes.len()
        )));
    }
    let bytes_end = length;
    // A chunk: its data, its type, and where the next one starts.
    type Chunk<'b> = Option<(&'b [u8], [u8; 4], usize)>;
    let chunk = |at: usize| -> Result<Chunk<'_>, IoError> {
        if at + 8 > bytes_end {
            return Ok(None);
        }
        let len = u32_at(at).ok_or_else(|| bad("GLB is truncated"))? as usize;
        let mut ty = [0u8; 4];
        ty.copy_from_slice(&bytes[at + 4..at + 8]);
        let start = at + 8;
        let end = start
            .checked_add(len)
            .filter(|&e| e <= bytes_end)
            .ok_or_else(|| {
                bad(format!(
                    "GLB is truncated: chunk {:?} declares {len} bytes, {} remain",
                    String::from_utf8_lossy(&ty),
                    bytes_end - start
                ))
            })?;
        Ok(Some((&bytes[start..end], ty, end)))
    };
    let (json, ty, mut next) = chunk(12)?.ok_or_else(|| bad("GLB has no JSON chunk"))?;
    if &ty != b"JSON" {
        return Err(bad("the first GLB chunk is not JSON"));
    }
    let mut bin = None;
    while let Some((data, ty, end)) = chunk(next)? {
        // Unknown chunk types are skipped, as the GLB spec asks; only the first BIN counts.
        if &ty == b"BIN\0" && bin.is_none() {
            bin = Some(data);
        }
        next = end;
    }
    Ok((json, bin))
}

/// Strips a UTF-8 byte order mark and trailing padding (spaces, and the NULs some exporters
/// write instead) from a JSON chunk.
fn trim_json(mut json: &[u8]) -> &[u8] {
    if let Some(rest) = json.strip_prefix(b"\xEF\xBB\xBF") {
        json = rest;
    }
    while let Some((last, rest)) = json.split_last() {
        if matches!(last, 0 | b' ' | b'\n' | b'\r' | b'\t') {
            json = rest;
        } else {
            break;
        }
    }
    json
}

/// Checks what `gltf`'s own validation would index without checking (it looks up the POSITION
/// accessor of every primitive by index), and fills in a missing or malformed POSITION min/max:
/// glTF requires them, but this reader never uses them and many exporters omit them.
fn precheck(root: &mut gltf::json::Root) -> Result<(), IoError> {
    let mut position_accessors = Vec::new();
    for (m, mesh) in root.meshes.iter().enumerate() {
        for (p, prim) in mesh.primitives.iter().enumerate() {
            for (semantic, index) in &prim.attributes {
                if index.value() >= root.accessors.len() {
                    return Err(bad(format!(
                        "meshes[{m}].primitives[{p}].attributes.{} refers to accessor {}, but there are {}",
                        semantic_name(semantic),
                        index.value(),
                        root.accessors.len()
                    )));
                }
                if matches!(
                    semantic,
                    gltf::json::validation::Checked::Valid(gltf::Semantic::Positions)
                ) {
                    position_accessors.push(index.value());
                }
            }
        }
    }
    let is_vec3 = |v: &Option<serde_json::Value>| {
        v.as_ref()
            .is_some_and(|v| serde_json::from_value::<[f32; 3]>(v.clone()).is_ok())
    };
    for i in position_accessors {
        let accessor = &mut root.accessors[i];
        if !is_vec3(&accessor.min) {
            accessor.min = Some(serde_json::json!([0.0, 0.0, 0.0]));
        }
        if !is_vec3(&accessor.max) {
            accessor.max = Some(serde_json::json!([0.0, 0.0, 0.0]));
        }
    }
    Ok(())
}

fn semantic_name(semantic: &gltf::json::validation::Checked<gltf::Semantic>) -> String {
    match semantic {
        gltf::json::validation::Checked::Valid(s) => s.to_string(),
        gltf::json::validation::Checked::Invalid => "(invalid)".to_string(),
    }
}

fn describe_gltf_error(e: gltf::Error) -> IoError {
    match e {
        gltf::Error::Validation(errors) => {
            let shown: Vec<String> = errors
                .iter()
                .take(5)
                .map(|(path, err)| format!("{path}: {err}"))
                .collect();
            let more = if errors.len() > 5 {
                format!(" (and {} more)", errors.len() - 5)
            } else {
                String::new()
            };
            bad(format!("invalid document: {}{more}", shown.join("; ")))
        }
        other => bad(other.to_string()),
    }
}

#[derive(serde::Deserialize, Default)]
struct RawRoot {
    #[serde(default)]
    nodes: Vec<RawNode>,
}

#[derive(serde::Deserialize, Default)]
struct RawNode {
    matrix: Option<[f64; 16]>,
    translation: Option<[f64; 3]>,
    rotation: Option<[f64; 4]>,
    scale: Option<[f64; 3]>,
}

impl RawNode {
    fn local_matrix(&self) -> DMat4 {
        if let Some(m) = &self.matrix {
            return DMat4::from_cols_array(m);
        }
        let t = self.translation.map_or(DVec3::ZERO, DVec3::from_array);
        let s = self.scale.map_or(DVec3::ONE, DVec3::from_array);
        let r = self.rotation.map_or(DQuat::IDENTITY, |[x, y, z, w]| {
            let q = DQuat::from_xyzw(x, y, z, w);
            let len = q.length();
            if len.is_finite() && len > 0.0 {
                q / len
            } else {
                DQuat::IDENTITY
            }
        });
        DMat4::from_scale_rotation_translation(s, r, t)
    }
}

#[cfg(test)]
mod tests;
