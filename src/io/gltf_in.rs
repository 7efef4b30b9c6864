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

use std::path::{Component, Path, PathBuf};

use base64::Engine as _;
use glam::{DMat3, DMat4, DQuat, DVec3, Vec3, Vec4};
use gltf::accessor::{DataType, Dimensions};
use gltf::mesh::Mode;

use crate::io::IoError;
use crate::scene::Scene;

const FORMAT: &str = "glTF";

/// A view-less sparse accessor is all zeros except its sparse values, so its `count` is not
/// backed by bytes. Such a count may allocate at most this many bytes per input byte (plus a
/// MiB), so a tiny file cannot ask for gigabytes.
const SPARSE_ZERO_BYTES_PER_INPUT_BYTE: usize = 64;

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

// ---------------------------------------------------------------------------------------------
// Buffers

fn load_buffers(
    document: &gltf::Document,
    bin: Option<&[u8]>,
    base_dir: Option<&Path>,
) -> Result<Vec<Vec<u8>>, IoError> {
    let mut out = Vec::new();
    for buffer in document.buffers() {
        let i = buffer.index();
        let data = match buffer.source() {
            gltf::buffer::Source::Bin => bin
                .ok_or_else(|| {
                    bad(format!(
                        "buffer {i} refers to the GLB BIN chunk, which is missing"
                    ))
                })?
                .to_vec(),
            gltf::buffer::Source::Uri(uri) => read_uri(i, uri, base_dir)?,
        };
        if data.len() < buffer.length() {
            return Err(bad(format!(
                "buffer {i} declares {} bytes but holds {}",
                buffer.length(),
                data.len()
            )));
        }
        out.push(data);
    }
    Ok(out)
}

fn read_uri(index: usize, uri: &str, base_dir: Option<&Path>) -> Result<Vec<u8>, IoError> {
    if let Some(rest) = uri.strip_prefix("data:") {
        let (_, payload) = rest.split_once(";base64,").ok_or_else(|| {
            bad(format!(
                "buffer {index}: only base64 data URIs are supported"
            ))
        })?;
        return base64::engine::general_purpose::STANDARD
            .decode(payload.trim())
            .map_err(|e| bad(format!("buffer {index}: bad base64 data URI ({e})")));
    }
    let relative = safe_relative_path(uri)
        .map_err(|why| bad(format!("buffer {index}: refusing URI {uri:?}: {why}")))?;
    let base = base_dir.ok_or_else(|| {
        bad(format!(
            "buffer {index} is an external file ({uri:?}), but the glTF was not read from a \
             directory (use a .glb or embed the buffer as a data URI)"
        ))
    })?;
    let path = base.join(relative);
    let real = real_path_inside(base, &path).map_err(|source| IoError::File {
        path: path.display().to_string(),
        source,
    })?;
    std::fs::read(&real).map_err(|source| IoError::File {
        path: path.display().to_string(),
        source,
    })
}

/// `path`'s real location (every symlink followed), which must be a regular file inside the
/// real location of `base`. The lexical check of [`safe_relative_path`] alone is not enough: a
/// symlink inside the folder may point anywhere. A symlink whose target stays inside the folder
/// is allowed: it reads nothing the folder does not already hold.
fn real_path_inside(base: &Path, path: &Path) -> std::io::Result<PathBuf> {
    use std::io::{Error, ErrorKind};
    // `Path::parent` of a bare file name is "", which names the current folder.
    let base = if base.as_os_str().is_empty() {
        Path::new(".")
    } else {
        base
    };
    let real_base = std::fs::canonicalize(base)?;
    let real = std::fs::canonicalize(path)?;
    if !real.starts_with(&real_base) {
        return Err(Error::new(
            ErrorKind::PermissionDenied,
            format!(
                "it resolves to {}, outside the glTF's folder {} (through a symlink); \
                 refusing to read it",
                real.display(),
                real_base.display()
            ),
        ));
    }
    if !std::fs::metadata(&real)?.is_file() {
        return Err(Error::new(
            ErrorKind::InvalidInput,
            "not a regular file (a folder, device or pipe)",
        ));
    }
    Ok(real)
}

/// A URI reference as a relative path that stays inside the base directory.
fn safe_relative_path(uri: &str) -> Result<PathBuf, &'static str> {
    // A scheme ("file:", "http:", "C:" on Windows) is an absolute reference.
    if let Some(colon) = uri.find(':') {
        if !uri[..colon].contains('/') {
            return Err("only relative paths and data URIs are allowed");
        }
    }
    let uri = uri.split(['?', '#']).next().unwrap_or("");
    let decoded = percent_decode(uri).ok_or("bad percent-encoding")?;
    if decoded.is_empty() {
        return Err("empty path");
    }
    if decoded.starts_with('/') || decoded.starts_with('\\') || decoded.contains('\0') {
        return Err("absolute paths are not allowed");
    }
    let path = PathBuf::from(&decoded);
    for part in decoded.split(['/', '\\']) {
        if part == ".." {
            return Err("paths may not leave the glTF's directory");
        }
    }
    for component in path.components() {
        match component {
            Component::Normal(_) | Component::CurDir => {}
            Component::ParentDir => return Err("paths may not leave the glTF's directory"),
            Component::RootDir | Component::Prefix(_) => {
                return Err("absolute paths are not allowed")
            }
        }
    }
    Ok(path)
}

fn percent_decode(s: &str) -> Option<String> {
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' {
            let hex = bytes.get(i + 1..i + 3)?;
            let hex = std::str::from_utf8(hex).ok()?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

// ---------------------------------------------------------------------------------------------
// Scene graph

/// Every mesh instance of the chosen scene with its world matrix.
fn collect_instances<'a>(
    document: &'a gltf::Document,
    raw: &RawRoot,
) -> Result<Vec<(gltf::Mesh<'a>, DMat4)>, IoError> {
    let node_count = document.nodes().len();
    let roots: Vec<gltf::Node<'a>> = match document
        .default_scene()
        .or_else(|| document.scenes().next())
    {
        Some(scene) => scene.nodes().collect(),
        None => {
            let mut is_child = vec![false; node_count];
            for node in document.nodes() {
                for child in node.children() {
                    is_child[child.index()] = true;
                }
            }
            document.nodes().filter(|n| !is_child[n.index()]).collect()
        }
    };
    let local = |node: &gltf::Node<'_>| -> DMat4 {
        match raw.nodes.get(node.index()) {
            Some(r) if raw.nodes.len() == node_count => r.local_matrix(),
            _ => glam::Mat4::from_cols_array_2d(&node.transform().matrix()).as_dmat4(),
        }
    };
    // Iterative depth-first walk: no recursion to overflow, and a node reached twice (a cycle,
    // or a node with two parents, both invalid glTF) is an error rather than a loop.
    let mut seen = vec![false; node_count];
    let mut stack: Vec<(gltf::Node<'a>, DMat4)> = roots
        .into_iter()
        .rev()
        .map(|n| (n, DMat4::IDENTITY))
        .collect();
    let mut out = Vec::new();
    while let Some((node, parent)) = stack.pop() {
        let i = node.index();
        if seen[i] {
            return Err(bad(format!(
                "the node hierarchy is not a tree (node {i} is reached twice)"
            )));
        }
        seen[i] = true;
        let world = parent * local(&node);
        if let Some(mesh) = node.mesh() {
            out.push((mesh, world));
        }
        let children: Vec<_> = node.children().collect();
        for child in children.into_iter().rev() {
            stack.push((child, world));
        }
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// Primitives

/// One primitive in world space. `triangles` is `None` for a point (or line) primitive.
struct Prim {
    world: Vec<DVec3>,
    normals: Option<Vec<Vec3>>,
    colors: Option<Vec<Vec4>>,
    triangles: Option<Vec<[u32; 3]>>,
    /// For point primitives: the vertices it draws (sorted, unique); `None` = all.
    drawn: Option<Vec<u32>>,
}

fn read_primitive(
    primitive: &gltf::Primitive<'_>,
    label: &str,
    matrix: &DMat4,
    buffers: &[Vec<u8>],
    input_len: usize,
) -> Result<Prim, IoError> {
    let position = primitive
        .get(&gltf::Semantic::Positions)
        .ok_or_else(|| bad(format!("{label} has no POSITION")))?;
    expect_type(&position, "POSITION", &[DataType::F32], &[Dimensions::Vec3])?;
    check_accessor(&position, "POSITION", buffers, input_len)?;
    let count = position.count();

    let normal = primitive.get(&gltf::Semantic::Normals);
    if let Some(a) = &normal {
        expect_type(a, "NORMAL", &[DataType::F32], &[Dimensions::Vec3])?;
        check_accessor(a, "NORMAL", buffers, input_len)?;
        expect_count(a, "NORMAL", count)?;
    }
    let color = primitive.get(&gltf::Semantic::Colors(0));
    if let Some(a) = &color {
        expect_type(
            a,
            "COLOR_0",
            &[DataType::U8, DataType::U16, DataType::F32],
            &[Dimensions::Vec3, Dimensions::Vec4],
        )?;
        check_accessor(a, "COLOR_0", buffers, input_len)?;
        expect_count(a, "COLOR_0", count)?;
    }
    let indices_accessor = primitive.indices();
    if let Some(a) = &indices_accessor {
        expect_type(
            a,
            "indices",
            &[DataType::U8, DataType::U16, DataType::U32],
            &[Dimensions::Scalar],
        )?;
        check_accessor(a, "indices", buffers, input_len)?;
    }

    let reader = primitive.reader(|b| buffers.get(b.index()).map(Vec::as_slice));
    let unreadable = |what: &str| bad(format!("cannot read {what} of {label}"));

    let positions: Vec<[f32; 3]> = reader
        .read_positions()
        .ok_or_else(|| unreadable("POSITION"))?
        .collect();
    if positions.len() != count {
        return Err(unreadable("POSITION"));
    }
    let world: Vec<DVec3> = positions
        .iter()
        .map(|p| matrix.transform_point3(Vec3::from_array(*p).as_dvec3()))
        .collect();

    let normals = match normal {
        Some(_) => {
            let ns: Vec<[f32; 3]> = reader
                .read_normals()
                .ok_or_else(|| unreadable("NORMAL"))?
                .collect();
            if ns.len() != count {
                return Err(unreadable("NORMAL"));
            }
            let m3 = DMat3::from_mat4(*matrix);
            let det = m3.determinant();
            let normal_matrix = if det.is_finite() && det.abs() > 1e-300 {
                m3.inverse().transpose()
            } else {
                DMat3::ZERO
            };
            Some(
                ns.iter()
                    .map(|n| {
                        let v = normal_matrix * Vec3::from_array(*n).as_dvec3();
                        let len = v.length();
                        if len.is_finite() && len > 1e-300 {
                            (v / len).as_vec3()
                        } else {
                            Vec3::ZERO
                        }
                    })
                    .collect(),
            )
        }
        None => None,
    };

    let colors = match color {
        Some(_) => {
            let cs: Vec<Vec4> = reader
                .read_colors(0)
                .ok_or_else(|| unreadable("COLOR_0"))?
                .into_rgba_f32()
                .map(Vec4::from_array)
                .collect();
            if cs.len() != count {
                return Err(unreadable("COLOR_0"));
            }
            Some(cs)
        }
        None => None,
    };

    let indices: Option<Vec<u32>> = match &indices_accessor {
        Some(a) => {
            let is: Vec<u32> = reader
                .read_indices()
                .ok_or_else(|| unreadable("indices"))?
                .into_u32()
                .collect();
            if is.len() != a.count() {
                return Err(unreadable("indices"));
            }
            if let Some((k, &v)) = is.iter().enumerate().find(|(_, &v)| v as usize >= count) {
                return Err(bad(format!(
                    "index {k} of {label} is {v}, but the primitive has {count} vertices"
                )));
            }
            Some(is)
        }
        None => None,
    };
    // The draw sequence: the indices, or 0..count.
    let seq = |k: usize| -> u32 {
        match &indices {
            Some(is) => is[k],
            None => k as u32,
        }
    };
    let seq_len = indices.as_ref().map_or(count, Vec::len);

    let mut triangles: Option<Vec<[u32; 3]>> = None;
    let mut drawn = None;
    match primitive.mode() {
        Mode::Triangles => {
            triangles = Some(
                (0..seq_len / 3)
                    .map(|t| [seq(3 * t), seq(3 * t + 1), seq(3 * t + 2)])
                    .collect(),
            );
        }
        Mode::TriangleStrip => {
            // glTF: p_i = {v_i, v_(i+1+i%2), v_(i+2-i%2)}.
            triangles = Some(
                (0..seq_len.saturating_sub(2))
                    .map(|i| [seq(i), seq(i + 1 + i % 2), seq(i + 2 - i % 2)])
                    .filter(non_degenerate)
                    .collect(),
            );
        }
        Mode::TriangleFan => {
            // glTF: p_i = {v_(i+1), v_(i+2), v_0}.
            triangles = Some(
                (0..seq_len.saturating_sub(2))
                    .map(|i| [seq(i + 1), seq(i + 2), seq(0)])
                    .filter(non_degenerate)
                    .collect(),
            );
        }
        Mode::Points | Mode::Lines | Mode::LineLoop | Mode::LineStrip => {
            if let Some(is) = &indices {
                let mut used = vec![false; count];
                for &v in is {
                    used[v as usize] = true;
                }
                drawn = Some((0..count as u32).filter(|&v| used[v as usize]).collect());
            }
        }
    }
    // A mirroring transform reverses the winding (glTF: the front face flips when the
    // determinant is negative); swap two corners so the winding keeps meaning "front".
    if DMat3::from_mat4(*matrix).determinant() < 0.0 {
        if let Some(tris) = &mut triangles {
            for t in tris.iter_mut() {
                t.swap(1, 2);
            }
        }
    }
    Ok(Prim {
        world,
        normals,
        colors,
        triangles,
        drawn,
    })
}

fn non_degenerate(t: &[u32; 3]) -> bool {
    t[0] != t[1] && t[1] != t[2] && t[0] != t[2]
}

fn expect_type(
    accessor: &gltf::Accessor<'_>,
    what: &str,
    types: &[DataType],
    dims: &[Dimensions],
) -> Result<(), IoError> {
    let (t, d) = (accessor.data_type(), accessor.dimensions());
    if types.contains(&t) && dims.contains(&d) {
        Ok(())
    } else {
        Err(bad(format!(
            "{what} accessor {} is {d:?} of {t:?}, which is not supported (expected {dims:?} of {types:?})",
            accessor.index()
        )))
    }
}

fn expect_count(accessor: &gltf::Accessor<'_>, what: &str, count: usize) -> Result<(), IoError> {
    if accessor.count() == count {
        Ok(())
    } else {
        Err(bad(format!(
            "{what} accessor {} has {} entries for {count} positions",
            accessor.index(),
            accessor.count()
        )))
    }
}

/// Checks that everything the `gltf` reader will slice lies inside its buffer view and buffer,
/// with strides no smaller than an element: past this, its reader cannot panic.
fn check_accessor(
    accessor: &gltf::Accessor<'_>,
    what: &str,
    buffers: &[Vec<u8>],
    input_len: usize,
) -> Result<(), IoError> {
    let ctx = |msg: String| bad(format!("{what} accessor {}: {msg}", accessor.index()));
    let count = accessor.count();
    let elem = accessor.size();
    if count == 0 {
        return Err(ctx("count is 0".into()));
    }
    match accessor.view() {
        Some(view) => check_range(&view, accessor.offset(), elem, count, buffers).map_err(ctx)?,
        None if accessor.sparse().is_some() => {
            let limit = input_len
                .saturating_mul(SPARSE_ZERO_BYTES_PER_INPUT_BYTE)
                .saturating_add(1 << 20);
            if count.saturating_mul(elem) > limit {
                return Err(ctx(format!(
                    "a sparse accessor without data declares {count} elements, too many for a {input_len}-byte input"
                )));
            }
        }
        None => return Err(ctx("it has neither a bufferView nor sparse data".into())),
    }
    if let Some(sparse) = accessor.sparse() {
        let n = sparse.count();
        if n == 0 || n > count {
            return Err(ctx(format!("sparse count {n} for {count} elements")));
        }
        let indices = sparse.indices();
        check_range(
            &indices.view(),
            indices.offset(),
            indices.index_type().size(),
            n,
            buffers,
        )
        .map_err(|m| ctx(format!("sparse indices: {m}")))?;
        let values = sparse.values();
        check_range(&values.view(), values.offset(), elem, n, buffers)
            .map_err(|m| ctx(format!("sparse values: {m}")))?;
    }
    Ok(())
}

fn check_range(
    view: &gltf::buffer::View<'_>,
    offset: usize,
    elem: usize,
    count: usize,
    buffers: &[Vec<u8>],
) -> Result<(), String> {
    let stride = view.stride().unwrap_or(elem);
    if stride < elem {
        return Err(format!(
            "bufferView {} has byteStride {stride}, smaller than an element ({elem} bytes)",
            view.index()
        ));
    }
    let end = stride
        .checked_mul(count - 1)
        .and_then(|x| x.checked_add(elem))
        .and_then(|x| x.checked_add(offset));
    match end {
        Some(end) if end <= view.length() => {}
        _ => {
            return Err(format!(
                "{count} elements at offset {offset} (stride {stride}) do not fit in bufferView {} ({} bytes)",
                view.index(),
                view.length()
            ))
        }
    }
    let buffer = view.buffer();
    let have = buffers.get(buffer.index()).map_or(0, Vec::len);
    match view.offset().checked_add(view.length()) {
        Some(end) if end <= have => Ok(()),
        _ => Err(format!(
            "bufferView {} (offset {}, {} bytes) lies outside buffer {} ({have} bytes)",
            view.index(),
            view.offset(),
            view.length(),
            buffer.index()
        )),
    }
}

// ---------------------------------------------------------------------------------------------
// Merge

fn merge(prims: Vec<Prim>) -> Result<Scene, IoError> {
    let is_mesh = prims
        .iter()
        .any(|p| p.triangles.as_ref().is_some_and(|t| !t.is_empty()));
    let kept: Vec<Prim> = if is_mesh {
        let before = prims.len();
        let kept: Vec<Prim> = prims
            .into_iter()
            .filter(|p| p.triangles.is_some())
            .collect();
        if kept.len() < before {
            tracing::warn!(
                dropped = before - kept.len(),
                "glTF mixes triangle and point/line primitives; the point/line primitives are ignored"
            );
        }
        kept
    } else {
        prims
    };
    let any_normals = kept.iter().any(|p| p.normals.is_some());
    let any_colors = kept.iter().any(|p| p.colors.is_some());
    let mut world = Vec::new();
    let mut normals = any_normals.then(Vec::new);
    let mut colors = any_colors.then(Vec::new);
    let mut triangles: Vec<[u64; 3]> = Vec::new();
    for p in kept {
        let base = world.len() as u64;
        let all: Vec<u32>;
        let order: &[u32] = match &p.drawn {
            Some(drawn) if !is_mesh => drawn,
            _ => {
                all = (0..p.world.len() as u32).collect();
                &all
            }
        };
        for &v in order {
            let i = v as usize;
            world.push(p.world[i]);
            if let Some(out) = &mut normals {
                out.push(p.normals.as_ref().map_or(Vec3::ZERO, |ns| ns[i]));
            }
            if let Some(out) = &mut colors {
                out.push(p.colors.as_ref().map_or(Vec4::ONE, |cs| cs[i]));
            }
        }
        if is_mesh {
            if let Some(tris) = &p.triangles {
                triangles.extend(
                    tris.iter()
                        .map(|t| [base + t[0] as u64, base + t[1] as u64, base + t[2] as u64]),
                );
            }
        }
    }
    Ok(Scene::from_world(world, normals, colors, triangles)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::{gltf_out, PointAsset};
    use serde_json::{json, Value};

    /// Builds small glTF documents: accessors over one buffer.
    #[derive(Default)]
    struct Builder {
        bin: Vec<u8>,
        views: Vec<Value>,
        accessors: Vec<Value>,
    }

    impl Builder {
        fn view(&mut self, bytes: &[u8]) -> usize {
            while !self.bin.len().is_multiple_of(4) {
                self.bin.push(0);
            }
            self.views.push(json!({
                "buffer": 0, "byteOffset": self.bin.len(), "byteLength": bytes.len()
            }));
            self.bin.extend_from_slice(bytes);
            self.views.len() - 1
        }

        fn floats(&mut self, data: &[f32], ty: &str) -> usize {
            let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
            let width = match ty {
                "SCALAR" => 1,
                "VEC3" => 3,
                _ => 4,
            };
            let view = self.view(&bytes);
            self.accessor(json!({
                "bufferView": view, "componentType": 5126, "count": data.len() / width, "type": ty
            }))
        }

        fn positions(&mut self, data: &[[f32; 3]]) -> usize {
            let flat: Vec<f32> = data.iter().flatten().copied().collect();
            let a = self.floats(&flat, "VEC3");
            let (lo, hi) = data.iter().fold(
                ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]),
                |(mut lo, mut hi), p| {
                    for k in 0..3 {
                        lo[k] = lo[k].min(p[k]);
                        hi[k] = hi[k].max(p[k]);
                    }
                    (lo, hi)
                },
            );
            self.accessors[a]["min"] = json!(lo);
            self.accessors[a]["max"] = json!(hi);
            a
        }

        fn indices_u16(&mut self, data: &[u16]) -> usize {
            let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
            let view = self.view(&bytes);
            self.accessor(json!({
                "bufferView": view, "componentType": 5123, "count": data.len(), "type": "SCALAR"
            }))
        }

        fn accessor(&mut self, a: Value) -> usize {
            self.accessors.push(a);
            self.accessors.len() - 1
        }

        /// The document with `rest` (meshes, nodes, scenes...) merged in.
        fn json(&self, rest: Value, buffer: Value) -> Value {
            let mut doc = json!({
                "asset": {"version": "2.0"},
                "accessors": self.accessors,
                "bufferViews": self.views,
                "buffers": [buffer],
            });
            for (k, v) in rest.as_object().unwrap() {
                doc[k] = v.clone();
            }
            doc
        }

        /// A `.gltf` with the buffer as a data URI.
        fn gltf(&self, rest: Value) -> Vec<u8> {
            let uri = format!(
                "data:application/octet-stream;base64,{}",
                base64::engine::general_purpose::STANDARD.encode(&self.bin)
            );
            let doc = self.json(rest, json!({"byteLength": self.bin.len(), "uri": uri}));
            serde_json::to_vec(&doc).unwrap()
        }

        /// A `.glb`.
        fn glb(&self, rest: Value) -> Vec<u8> {
            let doc = self.json(rest, json!({"byteLength": self.bin.len()}));
            glb_bytes(&serde_json::to_vec(&doc).unwrap(), &self.bin)
        }
    }

    fn glb_bytes(json: &[u8], bin: &[u8]) -> Vec<u8> {
        let mut json = json.to_vec();
        while !json.len().is_multiple_of(4) {
            json.push(b' ');
        }
        let mut bin = bin.to_vec();
        while !bin.len().is_multiple_of(4) {
            bin.push(0);
        }
        let total = 12 + 8 + json.len() + 8 + bin.len();
        let mut out = Vec::new();
        out.extend_from_slice(b"glTF");
        out.extend_from_slice(&2u32.to_le_bytes());
        out.extend_from_slice(&(total as u32).to_le_bytes());
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(b"JSON");
        out.extend_from_slice(&json);
        out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(&bin);
        out
    }

    /// One mesh with the given primitives, on one node, in one scene.
    fn single(primitives: Value) -> Value {
        json!({
            "meshes": [{"primitives": primitives}],
            "nodes": [{"mesh": 0}],
            "scenes": [{"nodes": [0]}],
            "scene": 0,
        })
    }

    fn world(scene: &Scene) -> Vec<DVec3> {
        scene
            .positions
            .iter()
            .map(|p| scene.origin + p.as_dvec3())
            .collect()
    }

    fn close(a: DVec3, b: DVec3, tol: f64) -> bool {
        (a - b).length() <= tol
    }

    fn err(bytes: &[u8], base: Option<&Path>) -> String {
        match read(bytes, base) {
            Ok(_) => panic!("expected an error"),
            Err(e) => e.to_string(),
        }
    }

    fn written() -> (DVec3, Vec<Vec3>, Vec<Vec3>, Vec<Vec4>, Vec<f32>) {
        let origin = DVec3::new(1.0e6 + 0.25, -3.0e5, 12.5);
        let positions = vec![
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(1.5, -2.0, 0.001),
            Vec3::new(-0.75, 3.0, 4.0),
        ];
        let normals = vec![Vec3::X, Vec3::new(0.0, 0.6, 0.8), Vec3::NEG_Z];
        let colors = vec![
            Vec4::new(1.0, 0.5, 0.25, 1.0),
            Vec4::new(0.0, 0.0, 0.0, 1.0),
            Vec4::new(0.1, 0.2, 0.3, 1.0),
        ];
        let ao = vec![0.0, 0.5, 1.0];
        (origin, positions, normals, colors, ao)
    }

    #[test]
    fn round_trip_through_the_writer() {
        let (origin, positions, normals, colors, ao) = written();
        let extras = json!({"method": "test"});
        let asset = PointAsset {
            origin,
            positions: &positions,
            normals: &normals,
            colors: &colors,
            ao: &ao,
            bent_normals: None,
            extras: &extras,
        };
        for bytes in [
            gltf_out::write_glb(&asset).unwrap(),
            gltf_out::write_gltf_embedded(&asset).unwrap(),
        ] {
            let scene = read(&bytes, None).unwrap();
            assert!(!scene.is_mesh());
            let got = world(&scene);
            assert_eq!(got.len(), 3);
            for (g, p) in got.iter().zip(&positions) {
                // Millimetre-exact at 1e6: the translation is f64 in the JSON and read as f64.
                assert!(close(*g, origin + p.as_dvec3(), 1e-6), "{g} vs {p}");
            }
            let ns = scene.normals.as_ref().unwrap();
            for (a, b) in ns.iter().zip(&normals) {
                assert!((*a - *b).length() < 1e-6);
            }
            assert_eq!(scene.colors.as_ref().unwrap(), &colors);
        }
    }

    #[test]
    fn node_hierarchy_transforms_positions_and_normals() {
        let mut b = Builder::default();
        let pos = b.positions(&[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let nrm = b.floats(
            &[s as f32, s as f32, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0],
            "VEC3",
        );
        let h = (std::f64::consts::FRAC_PI_4).sin();
        let doc = json!({
            "meshes": [{"primitives": [{"attributes": {"POSITION": pos, "NORMAL": nrm}, "mode": 0}]}],
            "nodes": [
                // Parent: translate (10, 0, 0), rotate 90 degrees about +Z.
                {"children": [1], "translation": [10.0, 0.0, 0.0], "rotation": [0.0, 0.0, h, h]},
                // Child: scale (2, 1, 1).
                {"mesh": 0, "scale": [2.0, 1.0, 1.0]},
            ],
            "scenes": [{"nodes": [0]}],
        });
        let scene = read(&b.gltf(doc), None).unwrap();
        let got = world(&scene);
        // p -> scale -> rotate (x, y) -> (-y, x) -> translate.
        let expected = [
            DVec3::new(10.0, 2.0, 0.0),
            DVec3::new(9.0, 0.0, 0.0),
            DVec3::new(10.0, 0.0, 1.0),
        ];
        for (g, e) in got.iter().zip(expected) {
            assert!(close(*g, e, 1e-6), "{g} vs {e}");
        }
        // Normal (1, 1, 0)/sqrt2 under inverse-transpose of scale (2,1,1): (0.5, 1, 0), then
        // rotated: (-1, 0.5, 0), normalised.
        let n0 = scene.normals.as_ref().unwrap()[0];
        let e = Vec3::new(-1.0, 0.5, 0.0).normalize();
        assert!((n0 - e).length() < 1e-5, "{n0} vs {e}");
        assert!((scene.normals.as_ref().unwrap()[1] - Vec3::Z).length() < 1e-6);
    }

    #[test]
    fn matrix_nodes_and_no_scene_use_root_nodes() {
        let mut b = Builder::default();
        let pos = b.positions(&[[1.0, 2.0, 3.0]]);
        // No "scenes": every root node counts; node 1 (a root) uses a column-major matrix.
        let doc = json!({
            "meshes": [{"primitives": [{"attributes": {"POSITION": pos}, "mode": 0}]}],
            "nodes": [
                {"mesh": 0},
                {"mesh": 0, "matrix": [1,0,0,0, 0,1,0,0, 0,0,1,0, 100.5,0,0,1]},
            ],
        });
        let scene = read(&b.gltf(doc), None).unwrap();
        let got = world(&scene);
        assert_eq!(got.len(), 2);
        assert!(close(got[0], DVec3::new(1.0, 2.0, 3.0), 1e-9));
        assert!(close(got[1], DVec3::new(101.5, 2.0, 3.0), 1e-9));
    }

    #[test]
    fn strips_and_fans_triangulate_with_consistent_winding() {
        // A strip over a 2x3 grid of vertices in the z = 0 plane (zig-zag order), and a fan.
        let strip_pts = [
            [0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [2.0, 0.0, 0.0],
            [2.0, 1.0, 0.0],
        ];
        let fan_pts = [
            [0.0, 0.0, 5.0],
            [1.0, 0.0, 5.0],
            [1.0, 1.0, 5.0],
            [0.0, 1.0, 5.0],
            [-1.0, 0.0, 5.0],
        ];
        let mut b = Builder::default();
        let strip = b.positions(&strip_pts);
        let fan = b.positions(&fan_pts);
        let doc = single(json!([
            {"attributes": {"POSITION": strip}, "mode": 5},
            {"attributes": {"POSITION": fan}, "mode": 6},
        ]));
        let scene = read(&b.glb(doc), None).unwrap();
        assert!(scene.is_mesh());
        assert_eq!(
            scene.triangles,
            vec![
                [0, 1, 2],
                [1, 3, 2],
                [2, 3, 4],
                [3, 5, 4],
                // The fan's vertices start at 6: {v_(i+1), v_(i+2), v_0}.
                [7, 8, 6],
                [8, 9, 6],
                [9, 10, 6],
            ]
        );
        let normal = |t: &[u32; 3]| {
            let p = |i: u32| scene.positions[i as usize];
            (p(t[1]) - p(t[0])).cross(p(t[2]) - p(t[0])).normalize()
        };
        let strip_n: Vec<Vec3> = scene.triangles[..4].iter().map(normal).collect();
        assert!(
            strip_n.iter().all(|n| (*n - strip_n[0]).length() < 1e-6),
            "{strip_n:?}"
        );
        let fan_n: Vec<Vec3> = scene.triangles[4..].iter().map(normal).collect();
        assert!(
            fan_n.iter().all(|n| (*n - Vec3::Z).length() < 1e-6),
            "{fan_n:?}"
        );
    }

    #[test]
    fn mirroring_transforms_keep_the_front_face() {
        let mut b = Builder::default();
        let pos = b.positions(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
        let doc = json!({
            "meshes": [{"primitives": [{"attributes": {"POSITION": pos}}]}],
            "nodes": [{"mesh": 0, "scale": [-1.0, 1.0, 1.0]}],
            "scenes": [{"nodes": [0]}],
        });
        let scene = read(&b.gltf(doc), None).unwrap();
        let t = scene.triangles[0];
        let p = |i: u32| scene.positions[i as usize];
        let n = (p(t[1]) - p(t[0])).cross(p(t[2]) - p(t[0]));
        // The front face of a CCW triangle facing +Z still faces +Z after mirroring x.
        assert!(n.z > 0.0, "{n}");
    }

    #[test]
    fn indexed_strip_drops_degenerate_triangles() {
        let mut b = Builder::default();
        let pos = b.positions(&[
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [1.0, 1.0, 0.0],
        ]);
        let idx = b.indices_u16(&[0, 1, 2, 2, 3]);
        let doc = single(json!([{"attributes": {"POSITION": pos}, "indices": idx, "mode": 5}]));
        let scene = read(&b.gltf(doc), None).unwrap();
        // (0,1,2) kept; (1,2,2) and (2,2,3) degenerate.
        assert_eq!(scene.triangles, vec![[0, 1, 2]]);
    }

    #[test]
    fn sparse_accessors_are_applied() {
        let mut b = Builder::default();
        let base = b.positions(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]);
        let idx_view = b.view(&1u16.to_le_bytes());
        let val_view = b.view(&[5.0f32, 5.0, 5.0].map(f32::to_le_bytes).concat());
        b.accessors[base]["sparse"] = json!({
            "count": 1,
            "indices": {"bufferView": idx_view, "componentType": 5123},
            "values": {"bufferView": val_view},
        });
        b.accessors[base]["max"] = json!([5.0, 5.0, 5.0]);
        // And a view-less sparse colour accessor: zeros except element 2.
        let cidx = b.view(&[2u8]);
        let cval = b.view(&[0.5f32, 0.25, 1.0].map(f32::to_le_bytes).concat());
        let col = b.accessor(json!({
            "componentType": 5126, "count": 3, "type": "VEC3",
            "sparse": {
                "count": 1,
                "indices": {"bufferView": cidx, "componentType": 5121},
                "values": {"bufferView": cval},
            }
        }));
        let doc = single(json!([{"attributes": {"POSITION": base, "COLOR_0": col}, "mode": 0}]));
        let scene = read(&b.glb(doc), None).unwrap();
        let got = world(&scene);
        assert!(close(got[0], DVec3::ZERO, 1e-9));
        assert!(close(got[1], DVec3::splat(5.0), 1e-9));
        assert!(close(got[2], DVec3::new(2.0, 0.0, 0.0), 1e-9));
        let c = scene.colors.unwrap();
        assert_eq!(c[0], Vec4::new(0.0, 0.0, 0.0, 1.0));
        assert_eq!(c[2], Vec4::new(0.5, 0.25, 1.0, 1.0));
    }

    #[test]
    fn normalized_u8_colours_and_partial_attributes() {
        let mut b = Builder::default();
        let p0 = b.positions(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]);
        let cv = b.view(&[255, 0, 51, 255, 0, 255, 0, 255]);
        let c0 = b.accessor(json!({
            "bufferView": cv, "componentType": 5121, "normalized": true, "count": 2, "type": "VEC4"
        }));
        let p1 = b.positions(&[[0.0, 1.0, 0.0]]);
        let n1 = b.floats(&[0.0, 0.0, 2.0], "VEC3");
        let doc = single(json!([
            {"attributes": {"POSITION": p0, "COLOR_0": c0}, "mode": 0},
            {"attributes": {"POSITION": p1, "NORMAL": n1}, "mode": 0},
        ]));
        let scene = read(&b.gltf(doc), None).unwrap();
        let c = scene.colors.unwrap();
        assert!((c[0] - Vec4::new(1.0, 0.0, 0.2, 1.0)).abs().max_element() < 1e-6);
        assert_eq!(c[2], Vec4::ONE, "missing colours are white");
        let n = scene.normals.unwrap();
        assert_eq!(n[0], Vec3::ZERO, "missing normals are zero (estimate)");
        assert_eq!(n[2], Vec3::Z, "normals are renormalised");
    }

    #[test]
    fn mixed_primitives_keep_the_triangles() {
        let mut b = Builder::default();
        let tri = b.positions(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
        let pts = b.positions(&[[9.0, 9.0, 9.0]]);
        let doc = single(json!([
            {"attributes": {"POSITION": pts}, "mode": 0},
            {"attributes": {"POSITION": tri}},
        ]));
        let scene = read(&b.gltf(doc), None).unwrap();
        assert_eq!(scene.len(), 3);
        assert_eq!(scene.triangles, vec![[0, 1, 2]]);
    }

    #[test]
    fn indexed_points_and_lines_give_the_drawn_vertices_in_order() {
        let mut b = Builder::default();
        let pos = b.positions(&[
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [3.0, 0.0, 0.0],
        ]);
        let idx = b.indices_u16(&[3, 1, 3]);
        let doc = single(json!([{"attributes": {"POSITION": pos}, "indices": idx, "mode": 1}]));
        let scene = read(&b.gltf(doc), None).unwrap();
        let xs: Vec<f64> = world(&scene).iter().map(|p| p.x).collect();
        assert_eq!(xs, vec![1.0, 3.0]);
    }

    fn valid_glb() -> Vec<u8> {
        let (origin, positions, normals, colors, ao) = written();
        let extras = json!({});
        gltf_out::write_glb(&PointAsset {
            origin,
            positions: &positions,
            normals: &normals,
            colors: &colors,
            ao: &ao,
            bent_normals: None,
            extras: &extras,
        })
        .unwrap()
    }

    #[test]
    fn truncated_glb_is_an_error() {
        let bytes = valid_glb();
        for len in 0..bytes.len() {
            assert!(read(&bytes[..len], None).is_err(), "prefix of {len} bytes");
        }
        assert!(err(&bytes[..bytes.len() - 4], None).contains("truncated"));
    }

    /// xorshift64*, deterministic.
    fn rng(seed: u64) -> impl FnMut() -> u64 {
        let mut s = seed | 1;
        move || {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            s.wrapping_mul(0x2545_F491_4F6C_DD1D)
        }
    }

    #[test]
    fn random_bytes_are_an_error() {
        let mut next = rng(7);
        for round in 0..500 {
            let len = (next() % 300) as usize;
            let mut bytes: Vec<u8> = (0..len).map(|_| next() as u8).collect();
            if round % 2 == 0 && bytes.len() >= 12 {
                bytes[..4].copy_from_slice(b"glTF");
                bytes[4..8].copy_from_slice(&2u32.to_le_bytes());
                bytes[8..12].copy_from_slice(&(len as u32).to_le_bytes());
            }
            assert!(read(&bytes, None).is_err());
        }
    }

    #[test]
    fn mutated_files_never_panic() {
        let mut b = Builder::default();
        let pos = b.positions(&[
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [1.0, 1.0, 0.0],
        ]);
        let idx = b.indices_u16(&[0, 1, 2, 2, 1, 3]);
        let doc = single(json!([{"attributes": {"POSITION": pos}, "indices": idx}]));
        let gltf_json = b.gltf(doc.clone());
        let seeds = [valid_glb(), b.glb(doc), gltf_json];
        let mut next = rng(42);
        for seed in &seeds {
            for _ in 0..1500 {
                let mut bytes = seed.clone();
                for _ in 0..1 + next() % 4 {
                    let at = (next() as usize) % bytes.len();
                    match next() % 3 {
                        0 => bytes[at] ^= 1 << (next() % 8),
                        // Digits are where counts, offsets and indices live.
                        1 => bytes[at] = b"0123456789"[(next() % 10) as usize],
                        _ => bytes[at] = next() as u8,
                    }
                }
                let _ = read(&bytes, None);
            }
        }
    }

    /// Replaces random numbers of the JSON with edge values (counts, offsets, strides, indices,
    /// modes, component types), in .gltf and .glb form: every result is Ok or Err, none panics.
    #[test]
    fn json_number_mutations_never_panic() {
        fn numbers(v: &Value, path: String, out: &mut Vec<String>) {
            match v {
                Value::Number(_) => out.push(path),
                Value::Array(a) => {
                    for (i, x) in a.iter().enumerate() {
                        numbers(x, format!("{path}/{i}"), out);
                    }
                }
                Value::Object(o) => {
                    for (k, x) in o {
                        numbers(x, format!("{path}/{k}"), out);
                    }
                }
                _ => {}
            }
        }
        const EDGE: [i64; 16] = [
            0,
            1,
            2,
            3,
            4,
            5,
            6,
            7,
            12,
            255,
            5121,
            5125,
            65535,
            1 << 31,
            (1 << 32) - 1,
            -1,
        ];
        let mut b = Builder::default();
        let pos = b.positions(&[
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [1.0, 1.0, 0.0],
        ]);
        let idx = b.indices_u16(&[0, 1, 2, 2, 1, 3]);
        let nrm = b.floats(&[0.0, 0.0, 1.0].repeat(4), "VEC3");
        let sidx = b.view(&[1u8, 3]);
        let sval = b.view(&[1.0f32; 6].map(f32::to_le_bytes).concat());
        b.accessors[nrm]["sparse"] = json!({
            "count": 2,
            "indices": {"bufferView": sidx, "componentType": 5121},
            "values": {"bufferView": sval},
        });
        let doc = json!({
            "meshes": [{"primitives": [
                {"attributes": {"POSITION": pos, "NORMAL": nrm}, "indices": idx, "mode": 4},
                {"attributes": {"POSITION": pos}, "mode": 0},
            ]}],
            "nodes": [{"children": [1], "translation": [1.0, 2.0, 3.0]}, {"mesh": 0}],
            "scenes": [{"nodes": [0]}],
            "scene": 0,
        });
        let mut next = rng(99);
        for round in 0..3000 {
            let mut doc = b.json(doc.clone(), json!({"byteLength": b.bin.len()}));
            let mut nums = Vec::new();
            numbers(&doc, String::new(), &mut nums);
            for _ in 0..1 + next() % 3 {
                let at = &nums[(next() as usize) % nums.len()];
                if let Some(v) = doc.pointer_mut(at) {
                    *v = json!(EDGE[(next() % 16) as usize]);
                }
            }
            let json_bytes = serde_json::to_vec(&doc).unwrap();
            let bytes = if round % 2 == 0 {
                glb_bytes(&json_bytes, &b.bin)
            } else {
                let uri = format!(
                    "data:application/octet-stream;base64,{}",
                    base64::engine::general_purpose::STANDARD.encode(&b.bin)
                );
                doc["buffers"][0]["uri"] = json!(uri);
                serde_json::to_vec(&doc).unwrap()
            };
            let _ = read(&bytes, None);
        }
    }

    #[test]
    fn bad_ranges_and_indices_are_errors() {
        let base = |b: &mut Builder| b.positions(&[[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);

        // Index out of range.
        let mut b = Builder::default();
        let pos = base(&mut b);
        let idx = b.indices_u16(&[0, 1, 3]);
        let doc = single(json!([{"attributes": {"POSITION": pos}, "indices": idx}]));
        assert!(err(&b.glb(doc), None).contains("index 2"));

        // Accessor past the end of its view.
        let mut b = Builder::default();
        let pos = base(&mut b);
        b.accessors[pos]["count"] = json!(4);
        let doc = single(json!([{"attributes": {"POSITION": pos}, "mode": 0}]));
        assert!(err(&b.glb(doc), None).contains("do not fit"));

        // View past the end of its buffer (the buffer length claims less than the view needs).
        let mut b = Builder::default();
        let pos = base(&mut b);
        b.views[0]["byteOffset"] = json!(8);
        let doc = single(json!([{"attributes": {"POSITION": pos}, "mode": 0}]));
        assert!(err(&b.glb(doc), None).contains("outside buffer"));

        // Stride smaller than an element.
        let mut b = Builder::default();
        let pos = base(&mut b);
        b.views[0]["byteStride"] = json!(4);
        let doc = single(json!([{"attributes": {"POSITION": pos}, "mode": 0}]));
        assert!(err(&b.glb(doc), None).contains("byteStride"));

        // POSITION pointing at a missing accessor (gltf's own validation would index it).
        let b = Builder::default();
        let doc = single(json!([{"attributes": {"POSITION": 7}, "mode": 0}]));
        assert!(err(&b.gltf(doc), None).contains("accessor 7"));

        // Wrong component type for POSITION.
        let mut b = Builder::default();
        let pos = base(&mut b);
        b.accessors[pos]["componentType"] = json!(5123);
        let doc = single(json!([{"attributes": {"POSITION": pos}, "mode": 0}]));
        assert!(err(&b.glb(doc), None).contains("not supported"));

        // A node cycle.
        let mut b = Builder::default();
        let pos = base(&mut b);
        let doc = json!({
            "meshes": [{"primitives": [{"attributes": {"POSITION": pos}, "mode": 0}]}],
            "nodes": [{"children": [1]}, {"children": [0], "mesh": 0}],
            "scenes": [{"nodes": [0]}],
        });
        assert!(err(&b.glb(doc), None).contains("not a tree"));

        // A required extension this reader cannot decode.
        let mut b = Builder::default();
        let pos = base(&mut b);
        let mut doc = single(json!([{"attributes": {"POSITION": pos}, "mode": 0}]));
        doc["extensionsUsed"] = json!(["KHR_draco_mesh_compression"]);
        doc["extensionsRequired"] = json!(["KHR_draco_mesh_compression"]);
        assert!(err(&b.glb(doc), None).contains("extensionsRequired"));
    }

    #[test]
    fn missing_position_bounds_are_tolerated() {
        let mut b = Builder::default();
        let pos = b.positions(&[[1.0, 2.0, 3.0]]);
        b.accessors[pos].as_object_mut().unwrap().remove("min");
        b.accessors[pos].as_object_mut().unwrap().remove("max");
        let doc = single(json!([{"attributes": {"POSITION": pos}, "mode": 0}]));
        assert_eq!(read(&b.gltf(doc), None).unwrap().len(), 1);
    }

    /// A `.gltf` whose one buffer is the file `uri`.
    fn external(uri: &str) -> (Vec<u8>, Vec<u8>) {
        let mut b = Builder::default();
        let pos = b.positions(&[[0.0; 3], [1.0, 0.0, 0.0]]);
        let doc = b.json(
            single(json!([{"attributes": {"POSITION": pos}, "mode": 0}])),
            json!({"byteLength": b.bin.len(), "uri": uri}),
        );
        (serde_json::to_vec(&doc).unwrap(), b.bin.clone())
    }

    #[test]
    fn external_buffers_resolve_inside_base_dir_only() {
        let dir = tempfile::tempdir().unwrap();
        let inner = dir.path().join("model");
        std::fs::create_dir(&inner).unwrap();

        let (doc, bin) = external("data%20file.bin");
        std::fs::write(inner.join("data file.bin"), &bin).unwrap();
        assert_eq!(read(&doc, Some(&inner)).unwrap().len(), 2);
        assert!(err(&doc, None).contains("external file"));

        std::fs::write(dir.path().join("secret.bin"), &bin).unwrap();
        for uri in [
            "../secret.bin",
            "sub/../../secret.bin",
            "%2E%2E/secret.bin",
            "..\\secret.bin",
        ] {
            let (doc, _) = external(uri);
            assert!(err(&doc, Some(&inner)).contains("leave"), "{uri}");
        }
        let abs = dir.path().join("secret.bin").display().to_string();
        for uri in [
            abs.as_str(),
            "/etc/passwd",
            "file:///etc/passwd",
            "C:/x.bin",
            "http://x/y.bin",
        ] {
            let (doc, _) = external(uri);
            assert!(err(&doc, Some(&inner)).contains("refusing"), "{uri}");
        }
        let (doc, _) = external("missing.bin");
        assert!(err(&doc, Some(&inner)).contains("missing.bin"));
    }

    /// Symlinks are followed before the inside-the-folder check: one out of the folder (to a
    /// file, or a linked sub-folder) is refused, one whose target stays inside is read.
    #[cfg(unix)]
    #[test]
    fn external_buffers_through_symlinks_must_stay_inside() {
        use std::os::unix::fs::symlink;
        let dir = tempfile::tempdir().unwrap();
        let inner = dir.path().join("model");
        let outside = dir.path().join("outside");
        std::fs::create_dir(&inner).unwrap();
        std::fs::create_dir(&outside).unwrap();
        let (doc, bin) = external("link.bin");
        std::fs::write(outside.join("secret.bin"), &bin).unwrap();

        symlink(outside.join("secret.bin"), inner.join("link.bin")).unwrap();
        let e = err(&doc, Some(&inner));
        assert!(e.contains("outside the glTF's folder"), "{e}");
        symlink(&outside, inner.join("sub")).unwrap();
        let (doc_sub, _) = external("sub/secret.bin");
        let e = err(&doc_sub, Some(&inner));
        assert!(e.contains("outside the glTF's folder"), "{e}");
        // Relative links resolve the same way.
        std::fs::remove_file(inner.join("link.bin")).unwrap();
        symlink("../outside/secret.bin", inner.join("link.bin")).unwrap();
        assert!(err(&doc, Some(&inner)).contains("outside the glTF's folder"));

        // Inside: allowed, also when the base folder itself is reached through a symlink.
        std::fs::remove_file(inner.join("link.bin")).unwrap();
        std::fs::create_dir(inner.join("data")).unwrap();
        std::fs::write(inner.join("data/real.bin"), &bin).unwrap();
        symlink("data/real.bin", inner.join("link.bin")).unwrap();
        assert_eq!(read(&doc, Some(&inner)).unwrap().len(), 2);
        symlink(&inner, dir.path().join("model-link")).unwrap();
        assert_eq!(
            read(&doc, Some(&dir.path().join("model-link")))
                .unwrap()
                .len(),
            2
        );

        // A folder is not a buffer.
        let (doc_dir, _) = external("data");
        assert!(err(&doc_dir, Some(&inner)).contains("regular file"));
    }

    #[test]
    fn glb_without_bin_chunk_for_bin_buffer_is_an_error() {
        let mut b = Builder::default();
        let pos = b.positions(&[[0.0; 3]]);
        let doc = b.json(
            single(json!([{"attributes": {"POSITION": pos}, "mode": 0}])),
            json!({"byteLength": b.bin.len()}),
        );
        let json_bytes = serde_json::to_vec(&doc).unwrap();
        let mut bytes = glb_bytes(&json_bytes, &[]);
        // Drop the (empty) BIN chunk.
        bytes.truncate(bytes.len() - 8);
        let len = bytes.len() as u32;
        bytes[8..12].copy_from_slice(&len.to_le_bytes());
        assert!(err(&bytes, None).contains("BIN"));
    }
}
