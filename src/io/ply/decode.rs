//! Decoding the body: which vertex properties are kept and where they go, the cursor over the
//! body, and the plan that reads each element by the fast path when it can and by the generic
//! one otherwise.

use glam::{DVec3, Vec3, Vec4};

use super::fast::{self, BinaryFaces};
use super::generic::{Face, Skip, Vertex};
use super::header::{one_line, Element, Kind, Scalar};
use super::malformed;
use crate::io::{dvec3, IoError};
use crate::scene::srgb_to_linear;

// ---------------------------------------------------------------------------------------------
// Which vertex properties we keep

/// Slots of the per-vertex value array.
const X: usize = 0;
const NX: usize = 3;
const RED: usize = 6;
const ALPHA: usize = 9;
pub(super) const SLOTS: usize = 10;
const NAMES: [&str; SLOTS] = [
    "x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "alpha",
];

pub(super) fn slot(name: &str) -> Option<usize> {
    NAMES.iter().position(|n| *n == name)
}

#[derive(Debug)]
pub(super) struct VertexLayout {
    /// For each property of the vertex element, the slot its value goes to (None: skipped).
    pub(super) slots: Vec<Option<usize>>,
    pub(super) normals: bool,
    pub(super) colors: bool,
    alpha: bool,
    /// Divisor bringing each colour channel (r, g, b, a) to [0, 1]: 1 for floats, the type's
    /// maximum for integers.
    color_scale: [f64; 4],
    /// Which of r, g, b are `uchar`, and their 256 linear values: a table lookup instead of
    /// `srgb_to_linear` (a `powf`) per channel per point, with the same results.
    uchar_channels: [bool; 3],
    uchar_linear: Box<[f32; 256]>,
}

impl VertexLayout {
    pub(super) fn new(element: &Element) -> Result<VertexLayout, IoError> {
        let mut slots = vec![None; element.properties.len()];
        let mut found = [false; SLOTS];
        let mut color_scale = [255.0; 4];
        let mut uchar_channels = [false; 3];
        for (p, property) in element.properties.iter().enumerate() {
            let Some(slot) = slot(&property.name) else {
                continue;
            };
            let Kind::Scalar(ty) = property.kind else {
                return Err(malformed(format!(
                    "vertex property '{}' is a list, expected a scalar",
                    property.name
                )));
            };
            found[slot] = true;
            slots[p] = Some(slot);
            if (RED..RED + 3).contains(&slot) {
                uchar_channels[slot - RED] = ty == Scalar::U8;
            }
            if slot >= RED {
                color_scale[slot - RED] = match ty {
                    Scalar::F32 | Scalar::F64 => 1.0,
                    Scalar::U16 | Scalar::I16 => 65535.0,
                    Scalar::U32 | Scalar::I32 => f64::from(u32::MAX),
                    Scalar::U8 | Scalar::I8 => 255.0,
                };
            }
        }
        if !found[X..X + 3].iter().all(|&f| f) {
            return Err(malformed("the vertex element lacks an x, y or z property"));
        }
        Ok(VertexLayout {
            slots,
            normals: found[NX..NX + 3].iter().all(|&f| f),
            colors: found[RED..RED + 3].iter().all(|&f| f),
            alpha: found[ALPHA],
            color_scale,
            uchar_channels,
            uchar_linear: Box::new(std::array::from_fn(|i| {
                srgb_to_linear((i as f64 / 255.0) as f32)
            })),
        })
    }
}

/// Decoded vertex and face data, ready for [`Scene::from_world`].
#[derive(Debug, Default)]
pub(super) struct Decoded {
    pub(super) positions: Vec<DVec3>,
    pub(super) normals: Option<Vec<Vec3>>,
    pub(super) colors: Option<Vec<Vec4>>,
    pub(super) triangles: Vec<[u64; 3]>,
}

impl Decoded {
    pub(super) fn with_vertices(layout: &VertexLayout, count: usize) -> Decoded {
        Decoded {
            positions: Vec::with_capacity(count),
            normals: layout.normals.then(|| Vec::with_capacity(count)),
            colors: layout.colors.then(|| Vec::with_capacity(count)),
            triangles: Vec::new(),
        }
    }

    pub(super) fn push_vertex(&mut self, layout: &VertexLayout, v: &[f64; SLOTS]) {
        self.positions.push(dvec3(v[X], v[X + 1], v[X + 2]));
        if let Some(normals) = &mut self.normals {
            normals.push(DVec3::new(v[NX], v[NX + 1], v[NX + 2]).as_vec3());
        }
        if let Some(colors) = &mut self.colors {
            // Colour channels are sRGB-encoded; alpha is linear coverage and stays as it is.
            let channel = |i: usize| (v[RED + i] / layout.color_scale[i]) as f32;
            let linear = |i: usize| {
                if layout.uchar_channels[i] {
                    // A uchar value, exact in f64: the cast cannot leave 0..=255.
                    layout.uchar_linear[v[RED + i] as u8 as usize]
                } else {
                    srgb_to_linear(channel(i))
                }
            };
            let alpha = if layout.alpha { channel(3) } else { 1.0 };
            colors.push(Vec4::new(linear(0), linear(1), linear(2), alpha));
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The body

pub(super) const TRUNCATED: &str = "unexpected end of data (truncated file?)";

/// Where the body is being read.
pub(super) enum Body<'a> {
    /// One record per line.
    Ascii {
        /// The lines not yet read.
        rest: &'a [u8],
        /// The file line last read.
        line: usize,
    },
    Binary {
        bytes: &'a [u8],
        /// Bytes of `bytes` already read.
        pos: usize,
        /// Offset of `bytes` in the file.
        offset: usize,
        big_endian: bool,
    },
}

impl<'a> Body<'a> {
    fn is_binary(&self) -> bool {
        matches!(self, Body::Binary { .. })
    }

    /// Binary bodies only: the bytes not yet read and the byte order.
    fn rest(&self) -> Option<(&'a [u8], bool)> {
        match self {
            Body::Binary {
                bytes,
                pos,
                big_endian,
                ..
            } => Some((bytes.get(*pos..).unwrap_or_default(), *big_endian)),
            Body::Ascii { .. } => None,
        }
    }

    /// Binary bodies only: consumes the next `len` bytes.
    fn advance(&mut self, len: usize) -> Result<(), String> {
        if let Body::Binary { bytes, pos, .. } = self {
            match pos.checked_add(len).filter(|&end| end <= bytes.len()) {
                Some(end) => *pos = end,
                None => return Err(TRUNCATED.to_owned()),
            }
        }
        Ok(())
    }

    /// Bytes not yet read.
    fn remaining(&self) -> usize {
        match self {
            Body::Ascii { rest, .. } => rest.len(),
            Body::Binary { bytes, pos, .. } => bytes.len().saturating_sub(*pos),
        }
    }

    /// Where the reader is, for error messages.
    fn location(&self) -> String {
        match self {
            Body::Ascii { line, .. } => format!("line {line}"),
            Body::Binary { pos, offset, .. } => format!("byte {}", offset + pos),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Decoding the body

/// How the body is read: the elements in order, the vertex layout kept, and whether the
/// fixed-stride fast path applies.
pub(super) struct BodyReader<'h> {
    pub(super) elements: &'h [Element<'h>],
    pub(super) vertex_element: usize,
    pub(super) layout: &'h VertexLayout,
    /// (element, property) of the face index list.
    pub(super) faces: Option<(usize, usize)>,
    pub(super) fast: bool,
}

impl BodyReader<'_> {
    pub(super) fn decode(&self, body: &mut Body) -> Result<Decoded, IoError> {
        let vertex_count = self.elements[self.vertex_element].count;
        // check_counts bounded every count by the body length, so this cannot fail on a 64-bit
        // target; on a 32-bit one a huge count is still an error, not a truncation.
        let vertices = usize::try_from(vertex_count)
            .map_err(|_| malformed(format!("{vertex_count} vertices is too many")))?;
        let mut out = Decoded::with_vertices(self.layout, vertices);
        for (e, element) in self.elements.iter().enumerate() {
            // A binary record without properties is empty, however many there are; an ASCII one
            // is still a line.
            if element.count == 0 || (element.properties.is_empty() && body.is_binary()) {
                continue;
            }
            let result = if e == self.vertex_element {
                self.read_vertices(body, element, &mut out)
            } else if let Some((_, list)) = self.faces.filter(|&(f, _)| f == e) {
                self.read_faces(body, element, list, vertex_count, &mut out.triangles)
            } else {
                self.skip_element(body, element)
            };
            result.map_err(|message| {
                malformed(format!(
                    "element '{}' ({}): {message}",
                    element.def.name,
                    body.location()
                ))
            })?;
        }
        Ok(out)
    }

    fn read_vertices(
        &self,
        body: &mut Body,
        element: &Element,
        out: &mut Decoded,
    ) -> Result<(), String> {
        let layout = self.layout;
        if let (true, Some(stride), Some(rest)) = (self.fast, element.fixed_stride(), body.rest()) {
            let len = fast::vertices(element, stride, layout, rest, out)?;
            return body.advance(len);
        }
        for v in 0..element.count {
            let vertex: Vertex = body
                .record(element.def)
                .map_err(|e| format!("vertex {v}: {}", one_line(&e)))?;
            out.push_vertex(layout, &vertex.0);
        }
        Ok(())
    }

    /// Reads the face element, fan-triangulating polygons; faces of fewer than 3 vertices are
    /// skipped.
    fn read_faces(
        &self,
        body: &mut Body,
        element: &Element,
        list: usize,
        vertex_count: u64,
        triangles: &mut Vec<[u64; 3]>,
    ) -> Result<(), String> {
        // Most faces are triangles: reserve for that, but never more than the remaining bytes
        // could hold (a triangle takes at least 4 bytes, binary or ascii), whatever the header
        // says.
        let faces = usize::try_from(element.count).unwrap_or(usize::MAX);
        triangles.reserve(faces.min(body.remaining() / 4));
        if let (true, Some((bytes, big_endian))) = (self.fast, body.rest()) {
            if let Some(faces) = BinaryFaces::new(element, list, vertex_count, big_endian) {
                let used = faces.read(bytes, triangles)?;
                return body.advance(used);
            }
        }
        let mut polygon: Vec<u64> = Vec::new();
        for f in 0..element.count {
            let face: Face = body
                .record(element.def)
                .map_err(|e| format!("face {f}: {}", one_line(&e)))?;
            face.polygon(f, vertex_count, &mut polygon)?;
            fan(&polygon, triangles);
        }
        Ok(())
    }

    fn skip_element(&self, body: &mut Body, element: &Element) -> Result<(), String> {
        if let (true, true, Some(stride)) = (self.fast, body.is_binary(), element.fixed_stride()) {
            let len = usize::try_from(element.count)
                .ok()
                .and_then(|n| n.checked_mul(stride))
                .ok_or(TRUNCATED)?;
            return body.advance(len);
        }
        for r in 0..element.count {
            body.record::<Skip>(element.def)
                .map_err(|e| format!("record {r}: {}", one_line(&e)))?;
        }
        Ok(())
    }
}

pub(super) fn checked_vertex(face: u64, index: u64, vertex_count: u64) -> Result<u64, String> {
    if index >= vertex_count {
        return Err(format!(
            "face {face} refers to vertex {index}, but there are only {vertex_count} vertices"
        ));
    }
    Ok(index)
}

/// Appends the fan triangulation of a polygon (nothing for fewer than 3 vertices).
pub(super) fn fan(polygon: &[u64], triangles: &mut Vec<[u64; 3]>) {
    if let [first, rest @ ..] = polygon {
        triangles.extend(rest.windows(2).map(|w| [*first, w[0], w[1]]));
    }
}
