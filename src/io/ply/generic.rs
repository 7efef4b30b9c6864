//! The generic path: one record at a time through ply-rs-bw's parser, into our own element types
//! rather than its map of named properties. It reads every encoding (ASCII only this way) and
//! every element the fast paths do not take.

use std::io::ErrorKind;

use ply_rs_bw::parser::{ParseError, Parser};
use ply_rs_bw::ply::{BeginList, ElementDef, PropertyAccess, PropertyAccessResult};

use super::decode::{checked_vertex, slot, Body, SLOTS, TRUNCATED};
use super::header::{is_index_list, is_newline, one_line};

impl Body<'_> {
    /// Reads the next record of `def` with ply-rs-bw.
    pub(super) fn record<E: PropertyAccess>(&mut self, def: &ElementDef) -> Result<E, String> {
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
}

/// A vertex record: the values of the properties we keep, widened to f64 (exact for every PLY
/// type), by slot. Other properties, lists included, are read and dropped.
pub(super) struct Vertex(pub(super) [f64; SLOTS]);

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
pub(super) struct Face {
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
    pub(super) fn polygon(
        &self,
        f: u64,
        vertex_count: u64,
        polygon: &mut Vec<u64>,
    ) -> Result<(), String> {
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
pub(super) struct Skip;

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
