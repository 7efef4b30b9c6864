//! Accessors: each one checked against its buffer view and buffer before the `gltf` crate's
//! reader (which indexes and asserts) touches it, sparse accessors included, then read: positions,
//! normals, colours (normalised integers to floats, RGB to RGBA) and indices (checked against
//! the vertex count).

use glam::Vec4;
use gltf::accessor::{DataType, Dimensions};

use super::bad;
use crate::io::IoError;

/// A view-less sparse accessor is all zeros except its sparse values, so its `count` is not
/// backed by bytes. Such a count may allocate at most this many bytes per input byte (plus a
/// MiB), so a tiny file cannot ask for gigabytes.
const SPARSE_ZERO_BYTES_PER_INPUT_BYTE: usize = 64;

/// A primitive's attributes and indices as read, in the primitive's local space; every
/// attribute has one entry per position.
pub(super) struct Attributes {
    pub(super) positions: Vec<[f32; 3]>,
    pub(super) normals: Option<Vec<[f32; 3]>>,
    pub(super) colors: Option<Vec<Vec4>>,
    pub(super) indices: Option<Vec<u32>>,
}

/// Checks and reads the accessors of `primitive` (`label` names it in errors); `input_len` bounds
/// what a sparse accessor without data may allocate.
pub(super) fn read_attributes(
    primitive: &gltf::Primitive<'_>,
    label: &str,
    buffers: &[Vec<u8>],
    input_len: usize,
) -> Result<Attributes, IoError> {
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

    let normals = match normal {
        Some(_) => {
            let ns: Vec<[f32; 3]> = reader
                .read_normals()
                .ok_or_else(|| unreadable("NORMAL"))?
                .collect();
            if ns.len() != count {
                return Err(unreadable("NORMAL"));
            }
            Some(ns)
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
    Ok(Attributes {
        positions,
        normals,
        colors,
        indices,
    })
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
