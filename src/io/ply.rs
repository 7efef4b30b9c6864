//! Stanford PLY reader: `ascii`, `binary_little_endian` and `binary_big_endian`, built on
//! ply-rs-bw.
//!
//! ply-rs-bw parses the header, and its `Parser<E>` reads the records into our own element types
//! ([`Vertex`], [`Face`], [`Skip`] for everything else) rather than its map of named properties,
//! one record at a time, so nothing but our output is held in memory. Only the properties we use
//! are kept: vertex `x y z` (any scalar type), `nx ny nz`, `red green blue [alpha]`, and the face
//! list `vertex_indices` (or `vertex_index`, of any type); unknown properties and elements are
//! read and dropped.
//!
//! Around the crate:
//! - Before any record is read, every declared count is checked against the bytes present
//!   ([`check_counts`]), so a header claiming 10^12 vertices fails at once instead of looping or
//!   allocating (ply-rs-bw only caps what it preallocates).
//! - ply-rs-bw keeps elements and properties in maps by name, so a second element or property of
//!   the same name would silently replace the first and shift every later value: such headers
//!   are rejected ([`check_unique_names`]).
//! - Binary files take two fast paths: vertex elements whose properties all have a fixed size
//!   (the usual case) are decoded as fixed-stride records, and face elements whose only list is
//!   the index list are walked directly over the bytes (a 300k-point scan decodes in a few ms
//!   instead of tens). Both give results identical to ply-rs-bw's (tested).
//!
//! As in ply-rs-bw, an ASCII record is one line.

use std::collections::HashSet;
use std::io::ErrorKind;

use glam::{DVec3, Vec3, Vec4};
use ply_rs_bw::parser::{ParseError, Parser, Reader};
use ply_rs_bw::ply::{
    BeginList, ElementDef, Encoding as PlyEncoding, Header, PropertyAccess, PropertyAccessResult,
    PropertyType, ScalarType,
};

use crate::io::{dvec3, IoError};
use crate::scene::{srgb_to_linear, Scene};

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
    let plan = Plan {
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
    let decoded = plan.decode(&mut body)?;
    Ok(Scene::from_world(
        decoded.positions,
        decoded.normals,
        decoded.colors,
        decoded.triangles,
    )?)
}

fn is_newline(b: &u8) -> bool {
    *b == b'\n'
}

fn is_index_list(name: &str) -> bool {
    name == "vertex_indices" || name == "vertex_index"
}

// ---------------------------------------------------------------------------------------------
// Header

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Encoding {
    Ascii,
    LittleEndian,
    BigEndian,
}

/// ply-rs-bw's scalar types, as a `Copy` type with sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scalar {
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

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    fn is_float(self) -> bool {
        matches!(self, Scalar::F32 | Scalar::F64)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Debug, Clone)]
struct Property {
    name: String,
    kind: Kind,
}

/// An element of the header, with its property types in a form the fast paths can use.
#[derive(Debug, Clone)]
struct Element<'h> {
    def: &'h ElementDef,
    count: u64,
    properties: Vec<Property>,
}

impl<'h> Element<'h> {
    fn new(def: &'h ElementDef) -> Result<Element<'h>, IoError> {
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
    fn fixed_stride(&self) -> Option<usize> {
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
fn parse_header(bytes: &[u8]) -> Result<(Header, usize), IoError> {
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
fn one_line(error: &dyn std::fmt::Display) -> String {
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
fn check_counts(encoding: Encoding, elements: &[Element], body_len: usize) -> Result<(), IoError> {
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

// ---------------------------------------------------------------------------------------------
// Which vertex properties we keep

/// Slots of the per-vertex value array.
const X: usize = 0;
const NX: usize = 3;
const RED: usize = 6;
const ALPHA: usize = 9;
const SLOTS: usize = 10;
const NAMES: [&str; SLOTS] = [
    "x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "alpha",
];

fn slot(name: &str) -> Option<usize> {
    NAMES.iter().position(|n| *n == name)
}

#[derive(Debug)]
struct VertexLayout {
    /// For each property of the vertex element, the slot its value goes to (None: skipped).
    slots: Vec<Option<usize>>,
    normals: bool,
    colors: bool,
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
    fn new(element: &Element) -> Result<VertexLayout, IoError> {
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
struct Decoded {
    positions: Vec<DVec3>,
    normals: Option<Vec<Vec3>>,
    colors: Option<Vec<Vec4>>,
    triangles: Vec<[u64; 3]>,
}

impl Decoded {
    fn with_vertices(layout: &VertexLayout, count: usize) -> Decoded {
        Decoded {
            positions: Vec::with_capacity(count),
            normals: layout.normals.then(|| Vec::with_capacity(count)),
            colors: layout.colors.then(|| Vec::with_capacity(count)),
            triangles: Vec::new(),
        }
    }

    fn push_vertex(&mut self, layout: &VertexLayout, v: &[f64; SLOTS]) {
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
// Element types for ply-rs-bw's parser

/// A vertex record: the values of the properties we keep, widened to f64 (exact for every PLY
/// type), by slot. Other properties, lists included, are read and dropped.
struct Vertex([f64; SLOTS]);

impl Vertex {
    fn set(&mut self, name: &str, value: f64) -> PropertyAccessResult {
        match slot(name) {
            Some(s) => {
                self.0[s] = value;
                PropertyAccessResult::Set
            }
            None => PropertyAccessResult::Ignored,
        }
    }
}

impl PropertyAccess for Vertex {
    fn new() -> Self {
        Vertex([0.0; SLOTS])
    }
    fn set_char(&mut self, name: &str, value: i8) -> PropertyAccessResult {
        self.set(name, f64::from(value))
    }
    fn set_uchar(&mut self, name: &str, value: u8) -> PropertyAccessResult {
        self.set(name, f64::from(value))
    }
    fn set_short(&mut self, name: &str, value: i16) -> PropertyAccessResult {
        self.set(name, f64::from(value))
    }
    fn set_ushort(&mut self, name: &str, value: u16) -> PropertyAccessResult {
        self.set(name, f64::from(value))
    }
    fn set_int(&mut self, name: &str, value: i32) -> PropertyAccessResult {
        self.set(name, f64::from(value))
    }
    fn set_uint(&mut self, name: &str, value: u32) -> PropertyAccessResult {
        self.set(name, f64::from(value))
    }
    fn set_float(&mut self, name: &str, value: f32) -> PropertyAccessResult {
        self.set(name, f64::from(value))
    }
    fn set_double(&mut self, name: &str, value: f64) -> PropertyAccessResult {
        self.set(name, value)
    }
}

/// The vertex index list of a face record, in its declared item type.
#[derive(Debug, Default)]
enum Indices {
    #[default]
    None,
    I8(Vec<i8>),
    U8(Vec<u8>),
    I16(Vec<i16>),
    U16(Vec<u16>),
    I32(Vec<i32>),
    U32(Vec<u32>),
    F32(Vec<f32>),
    F64(Vec<f64>),
}

/// A face record: its vertex index list, filled in place by ply-rs-bw; other properties, lists
/// included, are read and dropped.
#[derive(Debug, Default)]
struct Face {
    indices: Indices,
}

/// `begin_list_*` for [`Face`]: the first index list is filled in place, other lists go through
/// the default setter, which drops them.
macro_rules! begin_list {
    ($($method:ident, $t:ty, $variant:ident;)*) => {$(
        fn $method(&mut self, name: &str, _len: usize) -> BeginList<'_, $t> {
            if !is_index_list(name) || !matches!(self.indices, Indices::None) {
                return BeginList::UseSetter;
            }
            self.indices = Indices::$variant(Vec::new());
            match &mut self.indices {
                Indices::$variant(list) => BeginList::Fill(list),
                _ => BeginList::UseSetter,
            }
        }
    )*};
}

impl PropertyAccess for Face {
    fn new() -> Self {
        Face::default()
    }
    begin_list! {
        begin_list_char, i8, I8;
        begin_list_uchar, u8, U8;
        begin_list_short, i16, I16;
        begin_list_ushort, u16, U16;
        begin_list_int, i32, I32;
        begin_list_uint, u32, U32;
        begin_list_float, f32, F32;
        begin_list_double, f64, F64;
    }
}

impl Face {
    /// The face's vertex indices, checked against the vertex count, into `polygon`.
    fn polygon(&self, f: u64, vertex_count: u64, polygon: &mut Vec<u64>) -> Result<(), String> {
        polygon.clear();
        let integer = |index: i64| {
            let index = u64::try_from(index)
                .map_err(|_| format!("face {f}: vertex index {index} is negative"))?;
            checked_vertex(f, index, vertex_count)
        };
        let float = |index: f64| {
            let index = non_negative_integer(index, "vertex index")
                .map_err(|e| format!("face {f}: {}", one_line(&e)))?;
            checked_vertex(f, index, vertex_count)
        };
        macro_rules! each {
            ($list:expr, $convert:expr, $widen:path) => {
                for &index in $list {
                    polygon.push($convert($widen(index))?);
                }
            };
        }
        match &self.indices {
            Indices::None => {}
            Indices::I8(l) => each!(l, integer, i64::from),
            Indices::U8(l) => each!(l, integer, i64::from),
            Indices::I16(l) => each!(l, integer, i64::from),
            Indices::U16(l) => each!(l, integer, i64::from),
            Indices::I32(l) => each!(l, integer, i64::from),
            Indices::U32(l) => each!(l, integer, i64::from),
            Indices::F32(l) => each!(l, float, f64::from),
            Indices::F64(l) => each!(l, float, f64::from),
        }
        Ok(())
    }
}

/// Any other element: every value is read and dropped.
struct Skip;

impl PropertyAccess for Skip {
    fn new() -> Self {
        Skip
    }
}

/// A list count or vertex index read as f64: it must be a non-negative integer.
fn non_negative_integer(value: f64, what: &str) -> Result<u64, String> {
    if value < 0.0 {
        return Err(format!("{what} {value} is negative"));
    }
    // The cast saturates (NaN gives 0), so the round trip fails for NaN and fractions.
    let integer = value as u64;
    if integer as f64 != value {
        return Err(format!("{what} {value} is not an integer"));
    }
    Ok(integer)
}

// ---------------------------------------------------------------------------------------------
// The body

const TRUNCATED: &str = "unexpected end of data (truncated file?)";

/// Where the body is being read.
enum Body<'a> {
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
    /// Reads the next record of `def` with ply-rs-bw.
    fn record<E: PropertyAccess>(&mut self, def: &ElementDef) -> Result<E, String> {
        let parser = Parser::<E>::new();
        let describe = |e: ParseError| match e.kind() {
            ErrorKind::UnexpectedEof => TRUNCATED.to_owned(),
            _ => one_line(&e),
        };
        match self {
            Body::Ascii { rest, line } => {
                if rest.is_empty() {
                    return Err(TRUNCATED.to_owned());
                }
                let end = rest.iter().position(is_newline).unwrap_or(rest.len());
                let text = &rest[..end];
                *rest = rest.get(end + 1..).unwrap_or_default();
                *line += 1;
                let text = std::str::from_utf8(text).map_err(|_| "the line is not text")?;
                parser.read_ascii_element(text, def).map_err(describe)
            }
            Body::Binary {
                bytes,
                pos,
                big_endian,
                ..
            } => {
                let mut rest = bytes.get(*pos..).unwrap_or_default();
                let before = rest.len();
                let record = if *big_endian {
                    parser.read_big_endian_element(&mut rest, def)
                } else {
                    parser.read_little_endian_element(&mut rest, def)
                };
                *pos += before - rest.len();
                record.map_err(describe)
            }
        }
    }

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

struct Plan<'h> {
    elements: &'h [Element<'h>],
    vertex_element: usize,
    layout: &'h VertexLayout,
    /// (element, property) of the face index list.
    faces: Option<(usize, usize)>,
    fast: bool,
}

impl Plan<'_> {
    fn decode(&self, body: &mut Body) -> Result<Decoded, IoError> {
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
        if let (true, Some(stride), Some((bytes, big_endian))) =
            (self.fast, element.fixed_stride(), body.rest())
        {
            // Fixed-stride binary records: slice them instead of reading value by value.
            let len = usize::try_from(element.count)
                .ok()
                .and_then(|n| n.checked_mul(stride))
                .ok_or(TRUNCATED)?;
            let block = bytes.get(..len).ok_or(TRUNCATED)?;
            let mut fields = Vec::new();
            let mut offset = 0;
            for (property, slot) in element.properties.iter().zip(&layout.slots) {
                if let Kind::Scalar(ty) = property.kind {
                    if let Some(slot) = slot {
                        fields.push((offset, ty, *slot));
                    }
                    offset += ty.size();
                }
            }
            let mut values = [0.0f64; SLOTS];
            for record in block.chunks_exact(stride) {
                for &(offset, ty, slot) in &fields {
                    let field = record.get(offset..).unwrap_or_default();
                    values[slot] = decode(ty, field, big_endian).ok_or(TRUNCATED)?;
                }
                out.push_vertex(layout, &values);
            }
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

fn checked_vertex(face: u64, index: u64, vertex_count: u64) -> Result<u64, String> {
    if index >= vertex_count {
        return Err(format!(
            "face {face} refers to vertex {index}, but there are only {vertex_count} vertices"
        ));
    }
    Ok(index)
}

/// Appends the fan triangulation of a polygon (nothing for fewer than 3 vertices).
fn fan(polygon: &[u64], triangles: &mut Vec<[u64; 3]>) {
    if let [first, rest @ ..] = polygon {
        triangles.extend(rest.windows(2).map(|w| [*first, w[0], w[1]]));
    }
}

// ---------------------------------------------------------------------------------------------
// The binary fast paths

/// Reads one `$t` from the start of `$b` in the given byte order and widens it with `$widen`;
/// `None` (from the enclosing function) when `$b` is too short.
macro_rules! number {
    ($t:ty, $b:expr, $big:expr, $widen:path) => {{
        let raw = $b.get(..std::mem::size_of::<$t>())?.try_into().ok()?;
        $widen(if $big {
            <$t>::from_be_bytes(raw)
        } else {
            <$t>::from_le_bytes(raw)
        })
    }};
}

/// Decodes one binary value from the start of `b`; `None` when `b` is too short.
#[inline]
fn decode(ty: Scalar, b: &[u8], big_endian: bool) -> Option<f64> {
    Some(match ty {
        Scalar::I8 => number!(i8, b, big_endian, f64::from),
        Scalar::U8 => number!(u8, b, big_endian, f64::from),
        Scalar::I16 => number!(i16, b, big_endian, f64::from),
        Scalar::U16 => number!(u16, b, big_endian, f64::from),
        Scalar::I32 => number!(i32, b, big_endian, f64::from),
        Scalar::U32 => number!(u32, b, big_endian, f64::from),
        Scalar::F32 => number!(f32, b, big_endian, f64::from),
        Scalar::F64 => number!(f64, b, big_endian, f64::from),
    })
}

/// Decodes one binary integer from the start of `b`; `None` when `b` is too short or `ty` is a
/// float type.
#[inline]
fn decode_integer(ty: Scalar, b: &[u8], big_endian: bool) -> Option<i64> {
    Some(match ty {
        Scalar::I8 => number!(i8, b, big_endian, i64::from),
        Scalar::U8 => number!(u8, b, big_endian, i64::from),
        Scalar::I16 => number!(i16, b, big_endian, i64::from),
        Scalar::U16 => number!(u16, b, big_endian, i64::from),
        Scalar::I32 => number!(i32, b, big_endian, i64::from),
        Scalar::U32 => number!(u32, b, big_endian, i64::from),
        Scalar::F32 | Scalar::F64 => return None,
    })
}

/// The fast path for binary faces whose only list is the index list (with an integer item type):
/// records are walked directly over the bytes instead of value by value.
struct BinaryFaces {
    count: u64,
    /// Bytes of the scalar properties before and after the list in each record.
    before: usize,
    after: usize,
    count_type: Scalar,
    item_type: Scalar,
    vertex_count: u64,
    big_endian: bool,
}

impl BinaryFaces {
    fn new(element: &Element, list: usize, vertex_count: u64, big_endian: bool) -> Option<Self> {
        let Kind::List { count, item } = element.properties.get(list)?.kind else {
            return None;
        };
        if item.is_float() {
            return None;
        }
        let scalar_bytes = |properties: &[Property]| {
            properties
                .iter()
                .map(|p| match p.kind {
                    Kind::Scalar(s) => Some(s.size()),
                    Kind::List { .. } => None,
                })
                .sum::<Option<usize>>()
        };
        Some(BinaryFaces {
            count: element.count,
            before: scalar_bytes(&element.properties[..list])?,
            after: scalar_bytes(&element.properties[list + 1..])?,
            count_type: count,
            item_type: item,
            vertex_count,
            big_endian,
        })
    }

    /// Reads all faces from the start of `bytes`; returns the number of bytes used.
    fn read(&self, bytes: &[u8], triangles: &mut Vec<[u64; 3]>) -> Result<usize, String> {
        let item_size = self.item_type.size();
        let mut polygon: Vec<u64> = Vec::new();
        let mut pos = 0usize;
        for f in 0..self.count {
            pos = pos.saturating_add(self.before);
            let n = bytes
                .get(pos..)
                .and_then(|b| decode_integer(self.count_type, b, self.big_endian))
                .ok_or(TRUNCATED)?;
            let n = usize::try_from(n).map_err(|_| format!("list count {n} is negative"))?;
            pos += self.count_type.size();
            let items = n
                .checked_mul(item_size)
                .and_then(|len| bytes.get(pos..pos.checked_add(len)?))
                .ok_or_else(|| format!("a list of {n} items runs past the end of the data"))?;
            pos += items.len() + self.after;
            let vertex = |raw: &[u8]| {
                let index =
                    decode_integer(self.item_type, raw, self.big_endian).ok_or(TRUNCATED)?;
                let index = u64::try_from(index)
                    .map_err(|_| format!("face {f}: vertex index {index} is negative"))?;
                checked_vertex(f, index, self.vertex_count)
            };
            if n == 3 {
                // The common case, without the polygon buffer.
                let (a, rest) = items.split_at(item_size);
                let (b, c) = rest.split_at(item_size);
                triangles.push([vertex(a)?, vertex(b)?, vertex(c)?]);
                continue;
            }
            polygon.clear();
            for raw in items.chunks_exact(item_size) {
                polygon.push(vertex(raw)?);
            }
            fan(&polygon, triangles);
        }
        if pos > bytes.len() {
            return Err(TRUNCATED.to_owned()); // the trailing scalars of the last face
        }
        Ok(pos)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    /// One vertex property of a hand-built test file.
    #[derive(Clone, Copy)]
    enum Value {
        F32(f32),
        F64(f64),
        I32(i32),
        I16(i16),
        U8(u8),
    }

    /// Writes `values` in the given encoding (each row is one element record).
    fn body(encoding: Encoding, rows: &[Vec<Value>]) -> Vec<u8> {
        let mut out = Vec::new();
        for row in rows {
            let mut words = Vec::new();
            for value in row {
                match encoding {
                    Encoding::Ascii => words.push(match value {
                        Value::F32(v) => v.to_string(),
                        Value::F64(v) => v.to_string(),
                        Value::I32(v) => v.to_string(),
                        Value::I16(v) => v.to_string(),
                        Value::U8(v) => v.to_string(),
                    }),
                    Encoding::LittleEndian => match value {
                        Value::F32(v) => out.extend(v.to_le_bytes()),
                        Value::F64(v) => out.extend(v.to_le_bytes()),
                        Value::I32(v) => out.extend(v.to_le_bytes()),
                        Value::I16(v) => out.extend(v.to_le_bytes()),
                        Value::U8(v) => out.push(*v),
                    },
                    Encoding::BigEndian => match value {
                        Value::F32(v) => out.extend(v.to_be_bytes()),
                        Value::F64(v) => out.extend(v.to_be_bytes()),
                        Value::I32(v) => out.extend(v.to_be_bytes()),
                        Value::I16(v) => out.extend(v.to_be_bytes()),
                        Value::U8(v) => out.push(*v),
                    },
                }
            }
            if encoding == Encoding::Ascii {
                out.extend(words.join(" ").bytes());
                out.push(b'\n');
            }
        }
        out
    }

    fn file(encoding: Encoding, header: &str, rows: &[Vec<Value>]) -> Vec<u8> {
        let format = match encoding {
            Encoding::Ascii => "ascii",
            Encoding::LittleEndian => "binary_little_endian",
            Encoding::BigEndian => "binary_big_endian",
        };
        let mut out =
            format!("ply\nformat {format} 1.0\ncomment test\n{header}end_header\n").into_bytes();
        out.extend(body(encoding, rows));
        out
    }

    const ENCODINGS: [Encoding; 3] = [Encoding::Ascii, Encoding::LittleEndian, Encoding::BigEndian];

    /// A unit quad (two triangles after the fan) with normals, colours and an ignored property.
    const QUAD_HEADER: &str = "element vertex 4\nproperty float x\nproperty float y\n\
        property float z\nproperty float nx\nproperty float ny\nproperty float nz\n\
        property uchar red\nproperty uchar green\nproperty uchar blue\nproperty float quality\n\
        element face 1\nproperty list uchar int vertex_indices\n";

    fn quad_rows() -> Vec<Vec<Value>> {
        use Value::*;
        let corners = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
        let mut rows: Vec<Vec<Value>> = corners
            .iter()
            .map(|&[x, y]| {
                vec![
                    F32(x),
                    F32(y),
                    F32(2.5),
                    F32(0.0),
                    F32(0.0),
                    F32(1.0),
                    U8(255),
                    U8(128),
                    U8(0),
                    F32(7.0),
                ]
            })
            .collect();
        rows.push(vec![U8(4), I32(0), I32(1), I32(2), I32(3)]);
        rows
    }

    #[test]
    fn ascii_and_both_endiannesses_agree() {
        let scenes: Vec<Scene> = ENCODINGS
            .iter()
            .map(|&e| read(&file(e, QUAD_HEADER, &quad_rows())).unwrap())
            .collect();
        let s = &scenes[0];
        assert_eq!(s.len(), 4);
        assert_eq!(s.triangles, vec![[0, 1, 2], [0, 2, 3]]);
        assert_eq!(s.origin, DVec3::new(0.5, 0.5, 2.5));
        assert_eq!(s.positions[2], Vec3::new(0.5, 0.5, 0.0));
        assert_eq!(s.normals.as_ref().unwrap()[1], Vec3::Z);
        let c = s.colors.as_ref().unwrap()[0];
        assert_eq!(c.x, 1.0);
        // sRGB 128/255 is linear 0.2158605.
        assert!((c.y - 0.215_860_5).abs() < 1e-6, "{}", c.y);
        assert_eq!(c.z, 0.0);
        assert_eq!(c.w, 1.0);
        assert_eq!(&scenes[1], s);
        assert_eq!(&scenes[2], s);
    }

    #[test]
    fn fast_and_generic_paths_agree() {
        for e in [Encoding::LittleEndian, Encoding::BigEndian] {
            let bytes = file(e, QUAD_HEADER, &quad_rows());
            assert_eq!(
                read_impl(&bytes, true).unwrap(),
                read_impl(&bytes, false).unwrap()
            );
        }
        let bunny = std::fs::read(data("bunny.ply")).unwrap();
        assert_eq!(
            read_impl(&bunny, true).unwrap(),
            read_impl(&bunny, false).unwrap()
        );
    }

    #[test]
    fn lists_and_other_elements_are_skipped() {
        use Value::*;
        // A list inside the vertex element, a second list after the indices and an unknown
        // element between vertices and faces: the fast paths do not apply, the generic one must.
        let header = "element vertex 3\nproperty float x\nproperty list uchar short tags\n\
            property float y\nproperty float z\nelement edge 2\nproperty int a\nproperty int b\n\
            element face 1\nproperty list uchar uint vertex_indices\n\
            property list uchar float texcoord\n";
        let mut rows: Vec<Vec<Value>> = Vec::new();
        for i in 0..3u8 {
            let mut row = vec![F32(f32::from(i)), U8(i)];
            row.extend((0..i).map(|t| I16(-300 * i16::from(t))));
            row.extend([F32(1.0), F32(-f32::from(i))]);
            rows.push(row);
        }
        rows.push(vec![I32(0), I32(1)]);
        rows.push(vec![I32(1), I32(2)]);
        rows.push(vec![
            U8(3),
            I32(2),
            I32(1),
            I32(0),
            U8(2),
            F32(0.5),
            F32(0.5),
        ]);
        let scenes: Vec<Scene> = ENCODINGS
            .iter()
            .map(|&e| {
                let bytes = file(e, header, &rows);
                let fast = read_impl(&bytes, true).unwrap();
                assert_eq!(fast, read_impl(&bytes, false).unwrap(), "{e:?}");
                fast
            })
            .collect();
        assert_eq!(scenes[0].triangles, vec![[2, 1, 0]]);
        let p = &scenes[0].positions;
        assert_eq!(p[2] - p[0], Vec3::new(2.0, 0.0, -2.0));
        assert_eq!(scenes[1], scenes[0]);
        assert_eq!(scenes[2], scenes[0]);
    }

    #[test]
    fn double_and_int_vertices_and_float_colours_with_alpha() {
        use Value::*;
        let header = "element vertex 2\nproperty double x\nproperty int y\nproperty uchar z\n\
            property float red\nproperty float green\nproperty float blue\nproperty uchar alpha\n";
        let rows = vec![
            vec![
                F64(1e6 + 0.001),
                I32(-3),
                U8(200),
                F32(1.0),
                F32(0.5),
                F32(0.0),
                U8(51),
            ],
            vec![
                F64(1e6 - 0.001),
                I32(5),
                U8(0),
                F32(0.0),
                F32(0.0),
                F32(0.0),
                U8(255),
            ],
        ];
        for e in ENCODINGS {
            let s = read(&file(e, header, &rows)).unwrap();
            assert_eq!(s.origin, DVec3::new(1e6, 1.0, 100.0), "{e:?}");
            assert!((s.positions[0].x - 0.001).abs() < 1e-9);
            assert_eq!(s.positions[0].y, -4.0);
            assert_eq!(s.positions[1].z, -100.0);
            assert!(s.normals.is_none() && s.triangles.is_empty());
            let c = s.colors.as_ref().unwrap()[0];
            assert!((c.y - 0.214_041_1).abs() < 1e-6, "{}", c.y); // sRGB 0.5
            assert!((c.w - 0.2).abs() < 1e-6, "alpha stays linear: {}", c.w);
        }
    }

    #[test]
    fn vertex_index_name_polygons_and_short_faces() {
        use Value::*;
        // A pentagon (3 triangles) and a 2-vertex face (skipped), with scalars around the list.
        let header = "element vertex 5\nproperty float x\nproperty float y\nproperty float z\n\
            element face 3\nproperty uchar flags\nproperty list uchar int vertex_index\n\
            property float quality\n";
        let mut rows: Vec<Vec<Value>> = (0..5)
            .map(|i| vec![F32(i as f32), F32(0.0), F32(0.0)])
            .collect();
        rows.push(vec![
            U8(9),
            U8(5),
            I32(0),
            I32(1),
            I32(2),
            I32(3),
            I32(4),
            F32(0.5),
        ]);
        rows.push(vec![U8(9), U8(2), I32(0), I32(1), F32(0.5)]);
        rows.push(vec![U8(9), U8(3), I32(4), I32(3), I32(2), F32(0.5)]);
        for e in ENCODINGS {
            let s = read(&file(e, header, &rows)).unwrap();
            assert_eq!(
                s.triangles,
                vec![[0, 1, 2], [0, 2, 3], [0, 3, 4], [4, 3, 2]],
                "{e:?}"
            );
        }
    }

    #[test]
    fn huge_declared_counts_fail_fast() {
        for e in ENCODINGS {
            for header in [
                "element vertex 1000000000000\nproperty float x\nproperty float y\nproperty float z\n",
                "element vertex 18446744073709551615\nproperty uchar x\nproperty uchar y\nproperty uchar z\n",
                "element vertex 1\nproperty float x\nproperty float y\nproperty float z\n\
                 element face 1000000000000\nproperty list uchar int vertex_indices\n",
            ] {
                let bytes = file(e, header, &[vec![Value::F32(0.0); 3]]);
                let start = Instant::now();
                let err = read(&bytes).unwrap_err().to_string();
                assert!(err.contains("more than"), "{e:?}: {err}");
                assert!(start.elapsed().as_millis() < 100);
            }
        }
    }

    #[test]
    fn huge_list_count_is_an_error() {
        // The face count fits, but one face claims 2^31 indices.
        let mut bytes = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n\
            property float x\nproperty float y\nproperty float z\n\
            element face 1\nproperty list int int vertex_indices\nend_header\n"
            .to_vec();
        bytes.extend([0u8; 12]);
        bytes.extend(i32::MAX.to_le_bytes());
        bytes.extend([0u8; 16]);
        let err = read(&bytes).unwrap_err().to_string();
        assert!(err.contains("runs past the end"), "{err}");
        // ply-rs-bw alone reads items until the data ends (it caps what it preallocates).
        let err = read_impl(&bytes, false).unwrap_err().to_string();
        assert!(err.contains("end of data"), "{err}");
    }

    #[test]
    fn empty_elements_and_duplicate_names() {
        let xyz = "element vertex 1\nproperty float x\nproperty float y\nproperty float z\n";
        // Records without properties take no bytes in binary, a line each in ascii.
        let empty = format!("{xyz}element nothing 1000000000000\n");
        let start = Instant::now();
        let s = read(&file(
            Encoding::LittleEndian,
            &empty,
            &[vec![Value::F32(1.0); 3]],
        ))
        .unwrap();
        assert_eq!(s.len(), 1);
        assert!(start.elapsed().as_millis() < 100);
        let err = read(&file(Encoding::Ascii, &empty, &[vec![Value::F32(1.0); 3]]))
            .unwrap_err()
            .to_string();
        assert!(err.contains("more than"), "{err}");
        let s = read(&file(
            Encoding::Ascii,
            &format!("{xyz}element nothing 2\n"),
            &[vec![Value::F32(1.0); 3], vec![], vec![]],
        ))
        .unwrap();
        assert_eq!(s.len(), 1);
        // ply-rs-bw keeps names in maps: a second declaration would replace the first.
        for (header, expect) in [
            (format!("{xyz}{xyz}"), "element 'vertex' twice"),
            (format!("{xyz}property float x\n"), "property 'x' twice"),
            (
                format!("{xyz}element face 0\nproperty uchar x\nproperty uchar x\n"),
                "element 'face' declares property 'x' twice",
            ),
        ] {
            for e in ENCODINGS {
                let err = read(&file(e, &header, &[vec![Value::F32(1.0); 3]]))
                    .unwrap_err()
                    .to_string();
                assert!(err.contains(expect), "{e:?}: {err}");
            }
        }
        // Duplicate names in different elements are fine.
        let header = format!("{xyz}element other 0\nproperty float x\n");
        assert!(read(&file(Encoding::Ascii, &header, &[vec![Value::F32(1.0); 3]])).is_ok());
    }

    #[test]
    fn truncated_files_are_errors() {
        for e in ENCODINGS {
            let bytes = file(e, QUAD_HEADER, &quad_rows());
            let header_end = bytes
                .windows(11)
                .position(|w| w == b"end_header\n")
                .unwrap()
                + 11;
            // Every cut that removes data is an error (ascii may lose just the final newline).
            let last = if e == Encoding::Ascii {
                bytes.len() - 1
            } else {
                bytes.len()
            };
            for cut in 0..last {
                for fast in [true, false] {
                    assert!(
                        read_impl(&bytes[..cut], fast).is_err(),
                        "{e:?} cut at {cut} (header ends {header_end}), fast {fast}"
                    );
                }
            }
        }
    }

    #[test]
    fn empty_and_random_bytes_are_errors() {
        assert!(read(b"").is_err());
        assert!(read(b"ply\n").is_err());
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut random = Vec::new();
        for _ in 0..4096 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            random.push(state as u8);
        }
        assert!(read(&random).is_err());
        // A valid header over random data: an error or a scene, never a panic.
        let mut bytes = file(Encoding::LittleEndian, QUAD_HEADER, &[]);
        bytes.extend(&random);
        let _ = read(&bytes);
        let mut bytes = file(Encoding::Ascii, QUAD_HEADER, &[]);
        bytes.extend(&random);
        assert!(read(&bytes).is_err());
    }

    #[test]
    fn bad_face_indices_are_errors() {
        use Value::*;
        let header = "element vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
            element face 1\nproperty list uchar int vertex_indices\n";
        let vertices: Vec<Vec<Value>> = (0..3)
            .map(|i| vec![F32(i as f32), F32(i as f32 * i as f32), F32(0.0)])
            .collect();
        for (index, expect) in [(3, "only 3 vertices"), (-1, "negative")] {
            let mut rows = vertices.clone();
            rows.push(vec![U8(3), I32(0), I32(1), I32(index)]);
            for e in ENCODINGS {
                let err = read(&file(e, header, &rows)).unwrap_err().to_string();
                assert!(err.contains(expect), "{e:?}: {err}");
            }
        }
    }

    #[test]
    fn header_errors() {
        let missing_z = "element vertex 1\nproperty float x\nproperty float y\n";
        let err = read(&file(
            Encoding::Ascii,
            missing_z,
            &[vec![Value::F32(0.0); 2]],
        ))
        .unwrap_err()
        .to_string();
        assert!(err.contains("x, y or z"), "{err}");
        assert!(read(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n").is_err());
        assert!(read(b"ply\nformat ascii 1.0\nproperty float x\nend_header\n").is_err());
        assert!(read(b"ply\nformat xml 1.0\nend_header\n").is_err());
        assert!(read(b"ply\nelement vertex 0\nend_header\n").is_err());
        let err = read(b"ply\nformat ascii 1.0\nend_header\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("no 'vertex'"), "{err}");
        // ply-rs-bw's messages span lines; ours are one line each.
        for bytes in [
            &b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"[..],
            b"ply\nformat ascii 1.0\nproperty float x\nend_header\n",
            b"ply\nformat xml 1.0\nend_header\n",
            b"ply\nelement vertex 0\nend_header\n",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty list float int x\nend_header\n",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
              property float z\nend_header\n1 2 three\n",
        ] {
            let err = read(bytes).unwrap_err().to_string();
            assert!(!err.contains('\n'), "{err}");
        }
    }

    fn data(name: &str) -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("assets")
            .join(name)
    }

    /// The bunny (binary) and the same data written as ascii read the same.
    #[test]
    fn ascii_bunny_equals_binary_bunny() {
        let bunny = read(&std::fs::read(data("bunny.ply")).unwrap()).unwrap();
        let mut text = format!(
            "ply\nformat ascii 1.0\nelement vertex {}\nproperty double x\nproperty double y\n\
             property double z\nelement face {}\nproperty list uchar int vertex_indices\n\
             end_header\n",
            bunny.len(),
            bunny.triangles.len()
        );
        for p in &bunny.positions {
            let w = p.as_dvec3() + bunny.origin;
            text.push_str(&format!("{} {} {}\n", w.x, w.y, w.z));
        }
        for [a, b, c] in &bunny.triangles {
            text.push_str(&format!("3 {a} {b} {c}\n"));
        }
        assert_eq!(read(text.as_bytes()).unwrap(), bunny);
    }

    /// A binary PLY of `n` points with normals and colours, as scanners write them.
    fn scan(n: usize) -> Vec<u8> {
        let mut bytes = format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\n\
             property float y\nproperty float z\nproperty float nx\nproperty float ny\n\
             property float nz\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n\
             end_header\n"
        )
        .into_bytes();
        for i in 0..n {
            let t = i as f32 * 0.001;
            for v in [t.cos(), t.sin(), t, 0.0, 0.0, 1.0] {
                bytes.extend(v.to_le_bytes());
            }
            bytes.extend([(i % 256) as u8, 128, 7]);
        }
        bytes
    }

    /// Timing of a 300k-point binary scan, fast path and ply-rs-bw alone:
    /// `cargo test --lib io::ply::tests::decode_timing -- --ignored --nocapture`.
    #[test]
    #[ignore = "timing, run by hand"]
    fn decode_timing() {
        let bytes = scan(300_000);
        for fast in [true, false] {
            let mut best = f64::INFINITY;
            for _ in 0..5 {
                let start = Instant::now();
                let s = read_impl(&bytes, fast).unwrap();
                best = best.min(start.elapsed().as_secs_f64());
                assert_eq!(s.len(), 300_000);
            }
            println!(
                "300k-point binary PLY, fast path {fast}: {:.2} ms",
                best * 1e3
            );
        }
        assert_eq!(
            read_impl(&bytes, true).unwrap(),
            read_impl(&bytes, false).unwrap()
        );
    }

    #[test]
    fn real_models_load_with_their_counts() {
        for (name, vertices, faces) in [("bunny.ply", 28088, 56172), ("airplane.ply", 5400, 10796)]
        {
            let s = read(&std::fs::read(data(name)).unwrap()).unwrap();
            assert_eq!((s.len(), s.triangles.len()), (vertices, faces), "{name}");
        }
    }
}
