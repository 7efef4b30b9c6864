//! The PLY header: parsed by ply-rs-bw, its property types in a form the fast paths can use, and
//! the checks made before any record is read.

use std::collections::HashSet;

use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{ElementDef, Header, PropertyType, ScalarType};

use super::generic::Skip;
use super::malformed;
use crate::io::IoError;

pub(super) fn is_newline(b: &u8) -> bool {
    *b == b'\n'
}

pub(super) fn is_index_list(name: &str) -> bool {
    name == "vertex_indices" || name == "vertex_index"
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Encoding {
    Ascii,
    LittleEndian,
    BigEndian,
}

/// ply-rs-bw's scalar types, as a `Copy` type with sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn of(ty: &ScalarType) -> Scalar {
        match ty {
            ScalarType::Char => Scalar::I8,
            ScalarType::UChar => Scalar::U8,
            ScalarType::Short => Scalar::I16,
            ScalarType::UShort => Scalar::U16,
            ScalarType::Int => Scalar::I32,
            ScalarType::UInt => Scalar::U32,
            ScalarType::Float => Scalar::F32,
            ScalarType::Double => Scalar::F64,
        }
    }

    pub(super) fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    pub(super) fn is_float(self) -> bool {
        matches!(self, Scalar::F32 | Scalar::F64)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Debug, Clone)]
pub(super) struct Property {
    pub(super) name: String,
    pub(super) kind: Kind,
}

/// An element of the header, with its property types in a form the fast paths can use.
#[derive(Debug, Clone)]
pub(super) struct Element<'h> {
    pub(super) def: &'h ElementDef,
    pub(super) count: u64,
    pub(super) properties: Vec<Property>,
}

impl<'h> Element<'h> {
    pub(super) fn new(def: &'h ElementDef) -> Result<Element<'h>, IoError> {
        let properties = def
            .properties
            .values()
            .map(|p| {
                let kind = match &p.data_type {
                    PropertyType::Scalar(ty) => Kind::Scalar(Scalar::of(ty)),
                    PropertyType::List(count, item) => {
                        let count = Scalar::of(count);
                        if count.is_float() {
                            return Err(malformed(format!(
                                "element '{}': the count of list '{}' must have an integer type",
                                def.name, p.name
                            )));
                        }
                        Kind::List {
                            count,
                            item: Scalar::of(item),
                        }
                    }
                };
                Ok(Property {
                    name: p.name.clone(),
                    kind,
                })
            })
            .collect::<Result<_, _>>()?;
        Ok(Element {
            def,
            count: def.count as u64,
            properties,
        })
    }

    /// Bytes of one record when every property has a fixed size (no lists).
    pub(super) fn fixed_stride(&self) -> Option<usize> {
        self.properties
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => Some(s.size()),
                Kind::List { .. } => None,
            })
            .sum()
    }
}

/// Parses the header with ply-rs-bw; returns it and the offset of the first body byte.
pub(super) fn parse_header(bytes: &[u8]) -> Result<(Header, usize), IoError> {
    if !bytes.starts_with(b"ply") {
        return Err(malformed("not a PLY file (it does not start with 'ply')"));
    }
    let mut reader = Reader::new(bytes);
    let header = Parser::<Skip>::new()
        .read_header(&mut reader)
        .map_err(|e| malformed(format!("header: {}", one_line(&e))))?;
    let body_start = bytes.len() - reader.get_ref().len();
    check_unique_names(&bytes[..body_start], &header)?;
    Ok((header, body_start))
}

/// ply-rs-bw's messages span lines (and quote the offending input); errors here are one line.
pub(super) fn one_line(error: &dyn std::fmt::Display) -> String {
    let text = error
        .to_string()
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join("; ");
    // ply-rs-bw ends its messages with its parser's internal state ("; Error: ParseError {
    // location: .., expected: .. }"), which says nothing the line and its text do not.
    let text = match text.find("; Error: ") {
        Some(end) => text[..end].to_string(),
        None => text,
    };
    match text.char_indices().nth(240) {
        Some((end, _)) => format!("{}...", &text[..end]),
        None => text,
    }
}

/// Rejects two elements, or two properties of one element, with the same name: ply-rs-bw keeps
/// them in maps by name, so the second would replace the first and shift every later value.
///
/// ply-rs-bw has accepted every header line, so the first word of a line says what it declares.
fn check_unique_names(header_text: &[u8], header: &Header) -> Result<(), IoError> {
    let declared_properties: usize = header.elements.values().map(|e| e.properties.len()).sum();
    let mut elements = HashSet::new();
    let mut properties = HashSet::new();
    let mut element = "";
    let mut property_lines = 0;
    for line in header_text.split(is_newline) {
        let mut words = std::str::from_utf8(line)
            .unwrap_or_default()
            .split_ascii_whitespace();
        match words.next() {
            Some("element") => {
                element = words.next().unwrap_or_default();
                if !elements.insert(element) {
                    return Err(malformed(format!(
                        "the header declares element '{element}' twice"
                    )));
                }
                properties.clear();
            }
            Some("property") => {
                property_lines += 1;
                let name = words.next_back().unwrap_or_default();
                if !properties.insert(name) {
                    return Err(malformed(format!(
                        "element '{element}' declares property '{name}' twice"
                    )));
                }
            }
            _ => {}
        }
    }
    // Whatever the header's spelling, ply-rs-bw must hold every declaration.
    if elements.len() != header.elements.len() || property_lines != declared_properties {
        return Err(malformed(
            "the header declares an element or a property twice",
        ));
    }
    Ok(())
}

/// Rejects a header whose declared counts cannot fit in the body, before anything is read.
///
/// Binary: every record takes at least its scalars plus its list counts. ASCII: every record is a
/// line, every scalar and list count a token of at least one byte followed by a separator or the
/// newline, so a record takes at least max(2 * properties, 1) bytes. Counts are multiplied in
/// u128, so no declared count can overflow the check.
pub(super) fn check_counts(
    encoding: Encoding,
    elements: &[Element],
    body_len: usize,
) -> Result<(), IoError> {
    let available = body_len as u128;
    let mut needed: u128 = 0;
    for element in elements {
        let per_record: u128 = match encoding {
            Encoding::Ascii => (2 * element.properties.len() as u128).max(1),
            Encoding::LittleEndian | Encoding::BigEndian => element
                .properties
                .iter()
                .map(|p| match p.kind {
                    Kind::Scalar(s) => s.size() as u128,
                    Kind::List { count, .. } => count.size() as u128,
                })
                .sum(),
        };
        needed += per_record * u128::from(element.count);
        // The last ASCII line needs no newline.
        let slack = u128::from(encoding == Encoding::Ascii);
        if needed > available + slack {
            return Err(malformed(format!(
                "the header declares {} '{}' elements, more than the {} bytes of data can hold \
                 (truncated file or corrupt header)",
                element.count, element.def.name, body_len
            )));
        }
    }
    Ok(())
}
