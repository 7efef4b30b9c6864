//! Wavefront OBJ reader, built on tobj: `v` (with optional `r g b`), `vn` and `f` lines; all
//! objects and groups merged into one mesh, or a point cloud when there are no faces.
//!
//! tobj parses the file (with its `use_f64` feature, so UTM-sized coordinates keep their
//! centimetres until [`Scene`] recentres them) with `triangulate` and `single_index`: every
//! distinct (position, texture coordinate, normal) corner becomes one vertex, so a vertex used with
//! two normals (a hard edge) comes out twice and normals always align with positions. tobj keeps
//! only the vertices faces use, numbered in the order faces first use them; faces of 1 or 2
//! corners, lines (`l`), texture coordinates and materials are ignored.
//!
//! A quick pass over the lines comes first, because tobj trusts its input in ways a reader of
//! untrusted files cannot:
//! - it resolves face indices with unchecked arithmetic (a relative index that reaches below the
//!   first element wraps, and `vt * 2 + 1` / `vn * 3 + 2` then overflow: a panic in debug
//!   builds), so every index is checked here first, with the line number in the error;
//! - it pairs colours with `v` lines and normals with face corners by position in its own lists,
//!   so a file where only some `v` lines carry a colour, or only some corners a normal, would
//!   come out shifted or rejected; such files (and files whose faces refer to vertices defined
//!   in a later group) are handed to tobj in a normalised copy (see [`normalised`]);
//! - it reads no vertex that no face uses, so a file without faces (a point cloud, perhaps with
//!   one `vn` per `v`) is read by the small `v`/`vn` reader [`read_points`] instead;
//! - its errors carry no line number, so when it rejects a file the line is found by
//!   [`diagnose`].

use std::collections::HashMap;

use glam::{DVec3, Vec3, Vec4};

use crate::io::{dvec3, IoError};
use crate::scene::{srgb_to_linear, Scene};

const FORMAT: &str = "OBJ";

fn malformed(message: impl Into<String>) -> IoError {
    IoError::malformed(FORMAT, message)
}

/// The largest index seen before its element was defined, and the line it was on: OBJ allows
/// forward references, so they can only be checked once the whole file is read.
#[derive(Debug, Default)]
struct Forward(Option<(u32, usize)>);

impl Forward {
    fn note(&mut self, index: u32, defined: usize, line: usize) {
        if index as usize >= defined && self.0.is_none_or(|(max, _)| index > max) {
            self.0 = Some((index, line));
        }
    }

    fn check(&self, what: &str, count: usize) -> Result<(), IoError> {
        match self.0 {
            Some((index, line)) if index as usize >= count => Err(malformed(format!(
                "line {line}: {what} {} does not exist (the file has {count})",
                u64::from(index) + 1
            ))),
            _ => Ok(()),
        }
    }
}

/// What the first pass learnt about a file whose every face index has been checked.
#[derive(Debug, Default)]
struct Survey {
    positions: usize,
    /// `v` lines with a colour (`v x y z r g b`).
    colored: usize,
    texcoords: usize,
    normals: usize,
    /// Faces of at least 3 corners.
    faces: usize,
    /// Whether corners of such faces name a normal, and whether some do not.
    corners_with_normal: bool,
    corners_without_normal: bool,
    /// Some index refers to an element defined further down.
    forward: bool,
    /// `o` or `g` lines: tobj starts a new model at each.
    groups: bool,
    /// Lines tobj must not see: `l` (tobj would read a polyline of 3 or more points as a polygon),
    /// `f` without corners, bare `usemtl` (tobj rejects them), and lines that are not UTF-8 text
    /// but carry no geometry (comments or names in another encoding: tobj rejects the file).
    drop_lines: bool,
}

impl Survey {
    fn mixed_colors(&self) -> bool {
        self.colored > 0 && self.colored < self.positions
    }

    fn mixed_normals(&self) -> bool {
        self.corners_with_normal && self.corners_without_normal
    }

    /// Whether tobj must be given a normalised copy of the file instead of the file itself.
    fn needs_copy(&self) -> bool {
        self.mixed_colors()
            || self.mixed_normals()
            || (self.forward && self.groups)
            || self.drop_lines
    }
}

/// The lines of a file, numbered from 1.
fn lines(bytes: &[u8]) -> impl Iterator<Item = (usize, &[u8])> {
    bytes
        .split(|&b| b == b'\n')
        .enumerate()
        .map(|(i, l)| (i + 1, l))
}

/// Keywords of the lines whose content tobj reads as geometry.
fn is_geometry(keyword: &[u8]) -> bool {
    matches!(keyword, b"v" | b"vt" | b"vn" | b"f")
}

/// Checks every line tobj will read as geometry: vertex and normal arity, colour values, and
/// every face index against what is defined (forward references against the whole file).
fn survey(bytes: &[u8]) -> Result<Survey, IoError> {
    let mut s = Survey::default();
    let mut forward = [Forward::default(), Forward::default(), Forward::default()];
    for (number, line) in lines(bytes) {
        let error = |message: String| malformed(format!("line {number}: {message}"));
        let Ok(text) = std::str::from_utf8(line) else {
            let keyword = line.split(u8::is_ascii_whitespace).find(|t| !t.is_empty());
            if keyword.is_some_and(is_geometry) {
                return Err(error("the line is not UTF-8 text".into()));
            }
            s.drop_lines = true;
            continue;
        };
        // tobj splits on Unicode whitespace; so do we, so that both see the same tokens.
        let mut tokens = text.split_whitespace();
        match tokens.next() {
            Some("v") => {
                match tokens.clone().count() {
                    // `v x y z w`: tobj divides by w (0 is an error it reports).
                    3 | 4 => {}
                    6 => {
                        // tobj silently skips a colour that is not a number, which would shift
                        // every later colour: check them here.
                        for token in tokens.skip(3) {
                            number_in(token).map_err(error)?;
                        }
                        s.colored += 1;
                    }
                    count => {
                        return Err(error(format!(
                            "a vertex has 3 numbers (x y z), 4 (x y z w) or 6 (x y z r g b), \
                             found {count}"
                        )))
                    }
                }
                s.positions += 1;
            }
            Some("vt") => s.texcoords += 1,
            Some("vn") => {
                let count = tokens.count();
                if count != 3 {
                    return Err(error(format!(
                        "a normal has 3 numbers (x y z), found {count}"
                    )));
                }
                s.normals += 1;
            }
            Some("f") => {
                let defined = [s.positions, s.texcoords, s.normals];
                let mut corners = 0;
                let mut with_normal = false;
                let mut without_normal = false;
                for token in tokens {
                    let indices = corner(token, defined).map_err(error)?;
                    for ((index, defined), forward) in indices.iter().zip(defined).zip(&mut forward)
                    {
                        if let Some(index) = *index {
                            forward.note(index, defined, number);
                        }
                    }
                    with_normal |= indices[2].is_some();
                    without_normal |= indices[2].is_none();
                    corners += 1;
                }
                match corners {
                    0 => s.drop_lines = true,
                    1 | 2 => {} // a point or a line: tobj skips it (ignore_points, ignore_lines)
                    _ => {
                        s.faces += 1;
                        s.corners_with_normal |= with_normal;
                        s.corners_without_normal |= without_normal;
                    }
                }
            }
            Some("l") => s.drop_lines = true,
            Some("usemtl") if tokens.next().is_none() => s.drop_lines = true,
            Some("o" | "g") => s.groups = true,
            // vp, s, usemtl, mtllib, comments, free-form geometry ...
            _ => {}
        }
    }
    if s.positions == 0 {
        return Err(malformed("no vertices ('v' lines) found"));
    }
    let [v, vt, vn] = &forward;
    v.check("vertex", s.positions)?;
    vn.check("normal", s.normals)?;
    // tobj ignores texture coordinate indices when the file has none at all, and so do we.
    if s.texcoords > 0 {
        vt.check("texture coordinate", s.texcoords)?;
    }
    s.forward = forward.iter().any(|f| f.0.is_some());
    Ok(s)
}

fn number_in(token: &str) -> Result<f64, String> {
    token
        .parse::<f64>()
        .map_err(|_| format!("{token:?} is not a number"))
}

/// Resolves a 1-based OBJ index (negative: relative to the `defined` elements so far) to 0-based.
fn resolve(token: &str, defined: usize, what: &str) -> Result<u32, String> {
    let index: i64 = token
        .parse()
        .map_err(|_| format!("{token:?} is not a {what} index"))?;
    let resolved = match index {
        0 => return Err(format!("{what} index 0 (OBJ indices start at 1)")),
        i if i > 0 => i - 1,
        i => i64::try_from(defined).unwrap_or(i64::MAX).saturating_add(i),
    };
    if resolved < 0 {
        return Err(format!(
            "relative {what} index {index}, but only {defined} are defined above"
        ));
    }
    // No file has 2^32 - 1 vertices; the bound keeps tobj's index arithmetic far from overflow.
    u32::try_from(resolved)
        .ok()
        .filter(|&r| r != u32::MAX)
        .ok_or_else(|| format!("{what} index {index} is too large"))
}

/// Parses a face corner (`v`, `v/vt`, `v//vn` or `v/vt/vn`) into 0-based (v, vt, vn) indices,
/// each resolved against the count of its kind defined so far.
fn corner(token: &str, defined: [usize; 3]) -> Result<[Option<u32>; 3], String> {
    let mut parts = token.split('/');
    let v = resolve(parts.next().unwrap_or_default(), defined[0], "vertex")?;
    let mut optional = |defined: usize, what: &str| match parts.next().filter(|p| !p.is_empty()) {
        Some(part) => resolve(part, defined, what).map(Some),
        None => Ok(None),
    };
    let vt = optional(defined[1], "texture coordinate")?;
    let vn = optional(defined[2], "normal")?;
    if parts.next().is_some() {
        return Err(format!(
            "{token:?} is not a face corner (v, v/vt, v//vn or v/vt/vn)"
        ));
    }
    Ok([Some(v), vt, vn])
}

/// Reads an OBJ file held in memory.
pub fn read(bytes: &[u8]) -> Result<Scene, IoError> {
    let survey = survey(bytes)?;
    if survey.faces == 0 {
        return read_points(bytes);
    }
    let copy = survey.needs_copy().then(|| normalised(bytes, &survey));
    let mut source: &[u8] = copy.as_deref().unwrap_or(bytes);
    let options = tobj::LoadOptions {
        triangulate: true,
        single_index: true,
        ignore_points: true,
        ignore_lines: true,
    };
    // Materials are not used: every `mtllib` resolves to an empty library, and nothing is opened.
    let (models, _materials) =
        tobj::load_obj_buf(&mut source, &options, |_| Ok((Vec::new(), HashMap::new())))
            .map_err(|error| diagnose(bytes, error))?;

    let count: usize = models.iter().map(|m| m.mesh.positions.len() / 3).sum();
    let mut positions: Vec<DVec3> = Vec::with_capacity(count);
    let any_normals = models.iter().any(|m| !m.mesh.normals.is_empty());
    let mut normals: Option<Vec<Vec3>> = any_normals.then(|| Vec::with_capacity(count));
    // sRGB colours as written; NaN marks a vertex without one (see `normalised`).
    let mut colors: Option<Vec<Vec3>> = (survey.colored > 0).then(|| Vec::with_capacity(count));
    let mut triangles: Vec<[u64; 3]> = Vec::new();
    for model in &models {
        let mesh = &model.mesh;
        let base = positions.len() as u64;
        let vertices = mesh.positions.len() / 3;
        positions.extend(
            mesh.positions
                .chunks_exact(3)
                .map(|p| dvec3(p[0], p[1], p[2])),
        );
        // single_index gives a model either a normal for every vertex (every corner of its faces
        // named one: after `normalised`, a mixed file is all or nothing) or none.
        if let Some(normals) = &mut normals {
            if mesh.normals.len() == mesh.positions.len() {
                normals.extend(
                    mesh.normals
                        .chunks_exact(3)
                        .map(|n| DVec3::new(n[0], n[1], n[2]).as_vec3()),
                );
            } else {
                normals.resize(normals.len() + vertices, Vec3::ZERO);
            }
        }
        if let Some(colors) = &mut colors {
            if mesh.vertex_color.len() == mesh.positions.len() {
                colors.extend(
                    mesh.vertex_color
                        .chunks_exact(3)
                        .map(|c| DVec3::new(c[0], c[1], c[2]).as_vec3()),
                );
            } else {
                colors.resize(colors.len() + vertices, Vec3::NAN);
            }
        }
        triangles.extend(
            mesh.indices
                .chunks_exact(3)
                .map(|t| [0, 1, 2].map(|k| base + u64::from(t[k]))),
        );
    }
    let colors = colors.map(|c| linear_colors(&c));
    Ok(Scene::from_world(positions, normals, colors, triangles)?)
}

/// sRGB colours (NaN: none given) to linear RGBA; a vertex without a colour is white.
fn linear_colors(colors: &[Vec3]) -> Vec<Vec4> {
    // OBJ colours are nominally in [0, 1]; some exporters write 0..255 instead.
    let scale = if colors.iter().any(|c| c.max_element() > 1.0) {
        1.0 / 255.0
    } else {
        1.0
    };
    colors
        .iter()
        .map(|&c| {
            if c.is_nan() {
                Vec4::ONE
            } else {
                (c * scale).map(srgb_to_linear).extend(1.0)
            }
        })
        .collect()
}

/// A copy of the file in the form tobj reads correctly; only called once [`survey`] has checked
/// every line tobj will read as geometry.
///
/// - `o`, `g`, `usemtl`, `mtllib` and `l` lines, `f` lines without corners and lines that are not
///   text are left out: every model is merged anyway, and one model lets faces refer to vertices
///   defined after them (tobj checks a model's indices when the next `o` or `g` starts).
/// - When only some `v` lines carry a colour, the others get `nan nan nan` (no colour; white in
///   the end): tobj stores one colour per coloured line and would pair them with the wrong
///   vertices. `v x y z w` has no room for a colour, so it becomes `v x/w y/w z/w nan nan nan`,
///   which is what tobj makes of it.
/// - When only some face corners name a normal, the others name a zero normal (unknown, to be
///   estimated) appended at the end: tobj stores normals only for corners naming one and would
///   pair them with the wrong vertices.
fn normalised(bytes: &[u8], survey: &Survey) -> Vec<u8> {
    use std::fmt::Write as _;
    let mixed_colors = survey.mixed_colors();
    let zero_normal = survey.mixed_normals().then_some(survey.normals + 1);
    let mut out = String::with_capacity(bytes.len() + bytes.len() / 8);
    for (_, line) in lines(bytes) {
        let Ok(text) = std::str::from_utf8(line) else {
            continue;
        };
        let mut tokens = text.split_whitespace();
        match tokens.next() {
            Some("o" | "g" | "usemtl" | "mtllib" | "l") => continue,
            Some("f") if tokens.clone().next().is_none() => continue,
            Some("v") if mixed_colors => {
                let values: Vec<&str> = tokens.collect();
                let numbers: Option<Vec<f64>> = values.iter().map(|v| v.parse().ok()).collect();
                match numbers.as_deref() {
                    Some([_, _, _]) => {
                        let _ = write!(out, "v {} nan nan nan", values.join(" "));
                    }
                    Some(&[x, y, z, w]) if w != 0.0 => {
                        let _ = write!(out, "v {} {} {} nan nan nan", x / w, y / w, z / w);
                    }
                    // Coloured, or an error tobj reports.
                    _ => out.push_str(text),
                }
            }
            Some("f") if zero_normal.is_some() => {
                let zero = zero_normal.unwrap_or_default();
                out.push('f');
                for token in tokens {
                    let mut parts = token.split('/');
                    let v = parts.next().unwrap_or_default();
                    let vt = parts.next().unwrap_or_default();
                    match parts.next().filter(|vn| !vn.is_empty()) {
                        Some(_) => {
                            let _ = write!(out, " {token}");
                        }
                        None => {
                            let _ = write!(out, " {v}/{vt}/{zero}");
                        }
                    }
                }
            }
            _ => out.push_str(text),
        }
        out.push('\n');
    }
    if zero_normal.is_some() {
        out.push_str("vn 0 0 0\n");
    }
    out.into_bytes()
}

/// Finds the line behind an error tobj reported without one.
fn diagnose(bytes: &[u8], error: tobj::LoadError) -> IoError {
    for (number, line) in lines(bytes) {
        let Ok(text) = std::str::from_utf8(line) else {
            continue;
        };
        let mut tokens = text.split_whitespace();
        let (keyword, needed) = match tokens.next() {
            Some(k @ "v") => (k, 3),
            Some(k @ "vn") => (k, 3),
            Some(k @ "vt") => (k, 2),
            _ => continue,
        };
        let values: Vec<&str> = tokens.collect();
        let problem = match values.iter().find_map(|v| number_in(v).err()) {
            Some(not_a_number) => Some(not_a_number),
            None if values.len() < needed => Some(format!(
                "'{keyword}' needs {needed} numbers, found {}",
                values.len()
            )),
            None if keyword == "v" && values.len() == 4 && number_in(values[3]) == Ok(0.0) => {
                Some("the weight w of a vertex is 0".to_owned())
            }
            None => None,
        };
        if let Some(problem) = problem {
            return malformed(format!("line {number}: {problem}"));
        }
    }
    malformed(error.to_string())
}

/// Reads a file without faces: tobj keeps only the vertices faces use, so it would read nothing.
/// Positions (`v`, with tobj's reading of `v x y z w` as x/w y/w z/w) and colours in file order;
/// `vn` lines, when there is one per `v`, are per-point normals (as point cloud exporters write
/// them). [`survey`] has checked the arity of every line.
fn read_points(bytes: &[u8]) -> Result<Scene, IoError> {
    let mut positions: Vec<DVec3> = Vec::new();
    let mut colors: Vec<Vec3> = Vec::new();
    let mut any_color = false;
    let mut normals: Vec<Vec3> = Vec::new();
    for (number, line) in lines(bytes) {
        let error = |message: String| malformed(format!("line {number}: {message}"));
        let Ok(text) = std::str::from_utf8(line) else {
            continue;
        };
        let mut tokens = text.split_whitespace();
        let keyword = tokens.next();
        if !matches!(keyword, Some("v" | "vn")) {
            continue;
        }
        let values = tokens.map(number_in).collect::<Result<Vec<f64>, _>>();
        match (keyword, values.map_err(error)?.as_slice()) {
            (Some("v"), &[x, y, z]) => {
                positions.push(dvec3(x, y, z));
                colors.push(Vec3::NAN);
            }
            (Some("v"), &[x, y, z, w]) => {
                if w == 0.0 {
                    return Err(error("the weight w of a vertex is 0".into()));
                }
                positions.push(dvec3(x / w, y / w, z / w));
                colors.push(Vec3::NAN);
            }
            (Some("v"), &[x, y, z, r, g, b]) => {
                positions.push(dvec3(x, y, z));
                colors.push(DVec3::new(r, g, b).as_vec3());
                any_color = true;
            }
            (Some("vn"), &[x, y, z]) => normals.push(DVec3::new(x, y, z).as_vec3()),
            // survey() rejected every other arity.
            (_, values) => {
                return Err(error(format!("unexpected {} numbers", values.len())));
            }
        }
    }
    let normals = (normals.len() == positions.len()).then_some(normals);
    let colors = any_color.then(|| linear_colors(&colors));
    Ok(Scene::from_world(positions, normals, colors, Vec::new())?)
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::SceneError;

    /// A unit cube: 8 positions, 6 face normals, quads (12 triangles), one face with negative
    /// (relative) indices. Each corner has 3 normals, so it is split into 3 vertices.
    const CUBE: &str = "# cube\nmtllib cube.mtl\no cube\n\
        v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\n\
        vn 0 0 -1\nvn 0 0 1\nvn 0 -1 0\nvn 0 1 0\nvn -1 0 0\nvn 1 0 0\n\
        vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n\
        usemtl red\ns off\n\
        f 1/1/1 4/4/1 3/3/1 2/2/1\nf 5//2 6//2 7//2 8//2\nf 1//3 2//3 6//3 5//3\n\
        g top\nf 4//4 8//4 7//4 3//4\nf 1//5 5//5 8//5 4//5\nf -7//-1 -6//-1 -2//-1 -3//-1\n";

    #[test]
    fn cube_with_normals() {
        let s = read(CUBE.as_bytes()).unwrap();
        assert_eq!(s.triangles.len(), 12);
        assert_eq!(s.len(), 24, "each corner once per normal");
        assert_eq!(s.origin, DVec3::splat(0.5));
        let normals = s.normals.as_ref().unwrap();
        for t in &s.triangles {
            let [a, b, c] = t.map(|i| s.positions[i as usize]);
            let face_normal = (b - a).cross(c - a).normalize();
            for &i in t {
                // Every corner's normal is its face's normal, and the winding is outward.
                assert!((normals[i as usize] - face_normal).length() < 1e-6, "{t:?}");
            }
        }
        // The first quad, fan-triangulated from its first corner, keeps the input order (tobj
        // numbers vertices by first use, so compare the corners' positions).
        let corners =
            |t: usize| s.triangles[t].map(|i| s.positions[i as usize] + s.origin.as_vec3());
        let (v1, v2, v3, v4) = (Vec3::ZERO, Vec3::X, Vec3::new(1.0, 1.0, 0.0), Vec3::Y);
        assert_eq!(corners(0), [v1, v4, v3]);
        assert_eq!(corners(1), [v1, v3, v2]);
        assert!(s.colors.is_none());
    }

    #[test]
    fn points_only() {
        let s = read(b"v 1 2 3\nv 4 5 6 1.0\r\nv -1 -1 -1\n").unwrap();
        assert_eq!(s.len(), 3);
        assert!(!s.is_mesh() && s.normals.is_none());
        assert_eq!(
            s.positions[1] + s.origin.as_vec3(),
            Vec3::new(4.0, 5.0, 6.0)
        );
        // Per-point normals when there is one `vn` per `v`.
        let s = read(b"v 0 0 0\nvn 0 0 1\nv 1 0 0\nvn 1 0 0\n").unwrap();
        assert_eq!(s.normals, Some(vec![Vec3::Z, Vec3::X]));
    }

    #[test]
    fn large_coordinates_keep_their_precision() {
        let s = read(b"v 500000.001 5000000 10\nv 500000.003 5000000.002 10\nf 1 2 1\n").unwrap();
        assert!(
            (s.origin - DVec3::new(500000.002, 5000000.001, 10.0))
                .abs()
                .max_element()
                < 1e-9
        );
        assert!(
            (s.positions[0].x + 0.001).abs() < 1e-6,
            "{}",
            s.positions[0].x
        );
    }

    #[test]
    fn vertex_colours_are_srgb() {
        let s = read(b"v 0 0 0 1 0.5 0\nv 1 0 0\nv 0 1 0 0 0 0\nf 1 2 3\n").unwrap();
        let c = s.colors.unwrap();
        assert_eq!(c[0].x, 1.0);
        assert!((c[0].y - 0.214_041_1).abs() < 1e-6, "{}", c[0].y);
        assert_eq!(c[1], Vec4::ONE, "a vertex without colour is white");
        assert_eq!(c[2], Vec4::new(0.0, 0.0, 0.0, 1.0));
        let c = read(b"v 0 0 0 255 0 0\n").unwrap().colors.unwrap();
        assert_eq!(c[0], Vec4::new(1.0, 0.0, 0.0, 1.0), "0..255 colours");
    }

    #[test]
    fn forward_references_and_mixed_normals() {
        // Faces before their vertices are legal; a corner without a normal gets a zero one
        // (unknown, estimated later). Vertex 4, which no face uses, is not read (tobj keeps only
        // the vertices of faces).
        let s = read(b"vn 0 0 1\nf 1//1 2 3\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 5 5 5\n").unwrap();
        assert_eq!(s.triangles, vec![[0, 1, 2]]);
        let world: Vec<Vec3> = s
            .positions
            .iter()
            .map(|p| *p + s.origin.as_vec3())
            .collect();
        assert_eq!(world, vec![Vec3::ZERO, Vec3::X, Vec3::Y]);
        assert_eq!(s.normals.unwrap(), vec![Vec3::Z, Vec3::ZERO, Vec3::ZERO]);
        // The same across groups (tobj alone checks a group's indices when the next starts),
        // with the normals of the later group's corners in their places.
        let s = read(
            b"g a\nf 1 2 3\ng b\nf 1//1 3//1 4//1\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvn 0 0 1\n",
        )
        .unwrap();
        assert_eq!(s.triangles.len(), 2);
        let normals = s.normals.unwrap();
        for (t, expect) in s.triangles.iter().zip([Vec3::ZERO, Vec3::Z]) {
            for &i in t {
                assert_eq!(normals[i as usize], expect, "{t:?}");
            }
        }
        assert_eq!(
            s.positions[s.triangles[1][2] as usize] + s.origin.as_vec3(),
            Vec3::new(1.0, 1.0, 0.0)
        );
    }

    #[test]
    fn relative_and_texture_indices_are_checked_before_tobj() {
        // tobj would wrap these indices and overflow in its bounds checks.
        let head = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\n";
        for (face, expect) in [
            (
                "f 1/-2/1 2/1/1 3/1/1",
                "line 6: relative texture coordinate index -2",
            ),
            ("f 1/1/-2 2/1/1 3/1/1", "line 6: relative normal index -2"),
            (
                "f 1/1/1 2/-9223372036854775808/1 3/1/1",
                "relative texture coordinate index",
            ),
            ("f 1/1/0 2/1/1 3/1/1", "line 6: normal index 0"),
            ("f 1/0/1 2/1/1 3/1/1", "line 6: texture coordinate index 0"),
            (
                "f 1/2/1 2/1/1 3/1/1",
                "line 6: texture coordinate 2 does not exist",
            ),
            (
                "f 1/1/1 2/1/4294967295 3/1/1",
                "line 6: normal 4294967295 does not exist",
            ),
            ("l 1 2 3\nf 1 2 -9", "line 7: relative vertex index -9"),
        ] {
            let err = read(format!("{head}{face}\n").as_bytes())
                .unwrap_err()
                .to_string();
            assert!(err.contains(expect), "{face}: {err}");
        }
        // Texture coordinate indices in a file without any are ignored, as tobj does.
        assert_eq!(
            read(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/7 2/7 3/7\n")
                .unwrap()
                .triangles
                .len(),
            1
        );
    }

    #[test]
    fn errors_found_by_tobj_name_their_line() {
        for (obj, expect) in [
            (
                &b"v 0 0 0\nv 1 0 zero\nv 0 1 0\nf 1 2 3\n"[..],
                "line 2: \"zero\" is not a number",
            ),
            (
                b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0\nf 1 2 3\n",
                "line 4: 'vt' needs 2 numbers",
            ),
            (
                b"v 0 0 0\nv 1 0 0\nv 0 1 0 0\nf 1 2 3\n",
                "line 3: the weight w of a vertex is 0",
            ),
            (
                b"v 0 0 0 1 0 x\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
                "line 1: \"x\" is not a number",
            ),
            (
                b"v 0 0 0\nv 1 0 0\nvn 0 0 one\nv 0 1 0\nf 1 2 3\n",
                "line 3: \"one\" is not a number",
            ),
            (
                b"v 0 0 0\nv 1 \xe9 0\nf 1 2 3\n",
                "line 2: the line is not UTF-8 text",
            ),
            (b"v 0 0 0 0\n", "line 1: the weight w of a vertex is 0"),
        ] {
            let err = read(obj).unwrap_err().to_string();
            assert!(
                err.contains(expect),
                "{:?}: {err}",
                String::from_utf8_lossy(obj)
            );
        }
    }

    #[test]
    fn lines_tobj_must_not_see_are_left_out() {
        // A Latin-1 comment and group name, a polyline, an empty face and a bare usemtl.
        let s = read(
            b"# caf\xe9\ng caf\xe9\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 9 9 9\nl 1 2 3 4\nf\nusemtl\nf 1 2 3\n",
        )
        .unwrap();
        assert_eq!(s.triangles, vec![[0, 1, 2]]);
        assert_eq!(s.len(), 3);
    }

    #[test]
    fn mixed_colours_with_weights_and_0_to_255() {
        let s = read(b"v 0 0 0 255 0 0\nv 2 0 0 2\nv 0 1 0\nf 1 2 3\n").unwrap();
        let world: Vec<Vec3> = s
            .positions
            .iter()
            .map(|p| *p + s.origin.as_vec3())
            .collect();
        assert_eq!(
            world,
            vec![Vec3::ZERO, Vec3::X, Vec3::Y],
            "v 2 0 0 2 is (1, 0, 0)"
        );
        let c = s.colors.unwrap();
        assert_eq!(c, vec![Vec4::new(1.0, 0.0, 0.0, 1.0), Vec4::ONE, Vec4::ONE]);
        // The same weight in a point cloud.
        let s = read(b"v 2 0 0 2\nv 0 0 0\n").unwrap();
        assert_eq!(s.positions[0] + s.origin.as_vec3(), Vec3::X);
    }

    #[test]
    fn bad_input_is_an_error_with_its_line() {
        for (obj, expect) in [
            (
                &b"v 0 0 0\nv 1 0 0\nf 1 2 3\n"[..],
                "line 3: vertex 3 does not exist",
            ),
            (
                b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -4\n",
                "line 4: relative vertex index -4",
            ),
            (b"v 0 0 0\nf 0 1 1\n", "line 2: vertex index 0"),
            (
                b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1//2 2 3\nvn 0 0 1\n",
                "line 4: normal 2",
            ),
            (b"v 0 0 zero\n", "line 1: \"zero\" is not a number"),
            (b"v 0 0\n", "line 1: a vertex has 3 numbers"),
            (b"v 0 0 0\nvn 0 1\n", "line 2: a normal has 3 numbers"),
            (
                b"v 0 0 0\nf 1/1/1/1 1 1\n",
                "line 2: \"1/1/1/1\" is not a face corner",
            ),
            (b"v 0 0 0\nf 1 x 1\n", "line 2: \"x\" is not a vertex index"),
            (
                b"v 0 0 0\nf 1 99999999999999999999 1\n",
                "is not a vertex index",
            ),
            (
                b"v 0 0 0\nf 1 -9223372036854775808 1\n",
                "relative vertex index",
            ),
            (b"v 0 0 0\nf 1 4294967296 1\n", "too large"),
            (b"", "no vertices"),
            (b"o nothing here\ng\n", "no vertices"),
        ] {
            let err = read(obj).unwrap_err().to_string();
            assert!(
                err.contains(expect),
                "{:?}: {err}",
                String::from_utf8_lossy(obj)
            );
        }
        assert!(matches!(
            read(b"v nan 0 0\n"),
            Err(IoError::Scene(SceneError::NonFinitePosition { .. }))
        ));
    }

    #[test]
    fn random_files_never_panic() {
        // Random mixes of the lines tobj reads, with small, relative and extreme indices: every
        // one is an error or a scene, never a panic or an overflow inside tobj.
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = move |n: u64| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state % n
        };
        let index = |r: u64| match r {
            0 => "-9223372036854775808".to_owned(),
            1 => "4294967295".to_owned(),
            2 => "0".to_owned(),
            r => (r as i64 - 9).to_string(),
        };
        for _ in 0..3000 {
            let mut obj = String::new();
            for _ in 0..next(12) {
                match next(9) {
                    0 | 1 => obj.push_str("v 0 1 2\n"),
                    2 => obj.push_str("v 0 1 2 0.5 0.5 0.5\n"),
                    3 => obj.push_str("vt 0 1\n"),
                    4 => obj.push_str("vn 0 0 1\n"),
                    5 => obj.push_str(["g x\n", "l 1 2 3\n", "v 1 2 3 2\n"][next(3) as usize]),
                    _ => {
                        obj.push('f');
                        for _ in 0..next(6) {
                            let (v, vt, vn) = (index(next(18)), index(next(18)), index(next(18)));
                            obj.push_str(&match next(4) {
                                0 => format!(" {v}"),
                                1 => format!(" {v}/{vt}"),
                                2 => format!(" {v}//{vn}"),
                                _ => format!(" {v}/{vt}/{vn}"),
                            });
                        }
                        obj.push('\n');
                    }
                }
            }
            if let Ok(s) = read(obj.as_bytes()) {
                let n = s.len() as u32;
                assert!(s.triangles.iter().flatten().all(|&i| i < n), "{obj}");
            }
        }
    }

    #[test]
    fn garbage_is_an_error() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut random = Vec::new();
        for _ in 0..4096 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            random.push(state as u8);
        }
        assert!(read(&random).is_err());
        // Garbage after valid vertices: whatever it is, an error or a scene, never a panic.
        for prefix in [
            &b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf "[..],
            b"v 1 2 3\nv ",
        ] {
            for cut in 0..64 {
                let bytes = [prefix, &random[cut * 7..cut * 7 + 40]].concat();
                let _ = read(&bytes);
            }
        }
    }
}
