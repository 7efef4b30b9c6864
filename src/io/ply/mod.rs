//! Stanford PLY reader: `ascii`, `binary_little_endian` and `binary_big_endian`, built on
//! ply-rs-bw.
//!
//! ply-rs-bw parses the header, and its `Parser<E>` reads the records into our own element types
//! (`generic::Vertex`, `generic::Face`, `generic::Skip` for everything else) rather than its
//! map of named properties, one record at a time, so nothing but our output is held in memory.
//! Only the properties we use are kept: vertex `x y z` (any scalar type), `nx ny nz`,
//! `red green blue [alpha]`, and the face list `vertex_indices` (or `vertex_index`, of any type);
//! unknown properties and elements are read and dropped.
//!
//! Around the crate:
//! - Before any record is read, every declared count is checked against the bytes present
//!   (`header::check_counts`), so a header claiming 10^12 vertices fails at once instead of
//!   looping or allocating (ply-rs-bw only caps what it preallocates).
//! - ply-rs-bw keeps elements and properties in maps by name, so a second element or property of
//!   the same name would silently replace the first and shift every later value: such headers
//!   are rejected (`header::check_unique_names`).
//! - Binary files take two fast paths: vertex elements whose properties all have a fixed size
//!   (the usual case) are decoded as fixed-stride records, and face elements whose only list is
//!   the index list are walked directly over the bytes (a 300k-point scan decodes in a few ms
//!   instead of tens). Both give results identical to ply-rs-bw's (tested).
//!
//! As in ply-rs-bw, an ASCII record is one line.
//!
//! The files, in the order a file is read:
//! - `mod.rs`: the entry point, [`read`]: header, then the body reader, then the [`Scene`].
//! - `header.rs`: parsing the header with ply-rs-bw, the property types, and the checks made
//!   before any record is read (unique names, counts that fit in the body).
//! - `decode.rs`: which vertex properties are kept and where they go, the cursor over the body,
//!   and the body reader that reads each element by the fast or the generic path.
//! - `generic.rs`: the generic path, one record at a time through ply-rs-bw's parser into our
//!   element types (every encoding, ASCII included).
//! - `fast.rs`: the binary fast paths (fixed-stride vertex records, faces walked over the bytes).
//! - `tests.rs`: the reader's tests, most comparing the fast path with the generic one.

mod decode;
mod fast;
mod generic;
mod header;
mod stream;

pub use stream::PlyPoints;

use ply_rs_bw::ply::Encoding as PlyEncoding;

use crate::io::IoError;
use crate::scene::Scene;
use decode::{Body, BodyReader, VertexLayout};
use header::{check_counts, is_index_list, parse_header, Element, Encoding, Kind};

const FORMAT: &str = "PLY";

fn malformed(message: impl Into<String>) -> IoError {
    IoError::malformed(FORMAT, message)
}

/// Reads a PLY file held in memory.
pub fn read(bytes: &[u8]) -> Result<Scene, IoError> {
    read_impl(bytes, true)
}

/// `fast` allows the binary fast paths; tests turn it off to compare with ply-rs-bw alone.
fn read_impl(bytes: &[u8], fast: bool) -> Result<Scene, IoError> {
    let (header, body_start) = parse_header(bytes)?;
    let body = &bytes[body_start..];
    let encoding = match header.encoding {
        PlyEncoding::Ascii => Encoding::Ascii,
        PlyEncoding::BinaryLittleEndian => Encoding::LittleEndian,
        PlyEncoding::BinaryBigEndian => Encoding::BigEndian,
    };
    let elements = header
        .elements
        .values()
        .map(Element::new)
        .collect::<Result<Vec<_>, _>>()?;
    check_counts(encoding, &elements, body.len())?;

    let vertex_element = elements
        .iter()
        .position(|e| e.def.name == "vertex")
        .ok_or_else(|| malformed("the header declares no 'vertex' element"))?;
    let layout = VertexLayout::new(&elements[vertex_element])?;
    // The `face` element, when it has a vertex index list (else it is skipped like any other).
    let faces = elements.iter().enumerate().find_map(|(e, element)| {
        if element.def.name != "face" {
            return None;
        }
        element
            .properties
            .iter()
            .position(|p| matches!(p.kind, Kind::List { .. }) && is_index_list(&p.name))
            .map(|p| (e, p))
    });
    let reader = BodyReader {
        elements: &elements,
        vertex_element,
        layout: &layout,
        faces,
        fast,
    };
    let header_lines = bytes[..body_start].iter().filter(|&&b| b == b'\n').count();
    let mut body = match encoding {
        Encoding::Ascii => Body::Ascii {
            rest: body,
            line: header_lines,
        },
        Encoding::LittleEndian | Encoding::BigEndian => Body::Binary {
            bytes: body,
            pos: 0,
            offset: body_start,
            big_endian: encoding == Encoding::BigEndian,
        },
    };
    let decoded = reader.decode(&mut body)?;
    Ok(Scene::from_world(
        decoded.positions,
        decoded.normals,
        decoded.colors,
        decoded.triangles,
    )?)
}

#[cfg(test)]
mod tests;
