//! The binary fast paths: vertex elements whose properties all have a fixed size are sliced as
//! fixed-stride records, and face elements whose only list is the index list are walked directly
//! over the bytes, instead of value by value through ply-rs-bw. Their results are identical to
//! the generic path's (tested in `tests.rs`).

use super::decode::{checked_vertex, fan, Decoded, VertexLayout, SLOTS, TRUNCATED};
use super::header::{Element, Kind, Property, Scalar};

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

/// Fixed-stride binary vertex records (`rest`: the body not yet read, and its byte order): sliced
/// instead of read value by value. Returns the bytes used.
pub(super) fn vertices(
    element: &Element,
    stride: usize,
    layout: &VertexLayout,
    (bytes, big_endian): (&[u8], bool),
    out: &mut Decoded,
) -> Result<usize, String> {
    let len = usize::try_from(element.count)
        .ok()
        .and_then(|n| n.checked_mul(stride))
        .ok_or(TRUNCATED)?;
    let block = bytes.get(..len).ok_or(TRUNCATED)?;
    let fields = vertex_fields(element, layout);
    records(block, stride, &fields, (layout, big_endian), out)?;
    Ok(len)
}

/// Where each kept property of a fixed-stride vertex record lies: (byte offset, type, slot).
pub(super) fn vertex_fields(
    element: &Element,
    layout: &VertexLayout,
) -> Vec<(usize, Scalar, usize)> {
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
    fields
}

/// Decodes whole records of `stride` bytes from `block` (its length a multiple of it) into
/// `out`.
pub(super) fn records(
    block: &[u8],
    stride: usize,
    fields: &[(usize, Scalar, usize)],
    (layout, big_endian): (&VertexLayout, bool),
    out: &mut Decoded,
) -> Result<(), String> {
    let mut values = [0.0f64; SLOTS];
    for record in block.chunks_exact(stride) {
        for &(offset, ty, slot) in fields {
            let field = record.get(offset..).unwrap_or_default();
            values[slot] = decode(ty, field, big_endian).ok_or(TRUNCATED)?;
        }
        out.push_vertex(layout, &values);
    }
    Ok(())
}

/// The fast path for binary faces whose only list is the index list (with an integer item type):
/// records are walked directly over the bytes instead of value by value.
pub(super) struct BinaryFaces {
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
    pub(super) fn new(
        element: &Element,
        list: usize,
        vertex_count: u64,
        big_endian: bool,
    ) -> Option<Self> {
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
    pub(super) fn read(
        &self,
        bytes: &[u8],
        triangles: &mut Vec<[u64; 3]>,
    ) -> Result<usize, String> {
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
