//! The work files of an out-of-core bake, all in one temporary folder removed with it:
//!
//! - the **spill**: every point's recentred f32 position (and given normal) in input order, 12
//!   or 24 bytes a point, which the passes after the first read instead of parsing the input;
//! - one **tile file** per tile: every point the tile loads (its own and its halo's), in input
//!   order, as (input index with the core flag, position, given normal);
//! - one **normals file** per tile (estimated normals only): its own points' oriented normals;
//! - one **results file** per tile: its own points' (input index, normal, AO), in input order,
//!   which the encoder merges back into the input's order.

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use glam::Vec3;

use super::OutOfCoreError;

/// Bytes of the buffer of each open work file.
const BUFFER: usize = 64 << 10;
/// The input index's bit that marks a tile's own point (as opposed to its halo's).
const CORE: u64 = 1 << 63;

pub(super) fn create(path: &Path) -> Result<BufWriter<File>, OutOfCoreError> {
    let file = File::create(path).map_err(|e| OutOfCoreError::work(path, e))?;
    Ok(BufWriter::with_capacity(BUFFER, file))
}

pub(super) fn open(path: &Path) -> Result<BufReader<File>, OutOfCoreError> {
    let file = File::open(path).map_err(|e| OutOfCoreError::work(path, e))?;
    Ok(BufReader::with_capacity(BUFFER, file))
}

fn put_vec3(w: &mut impl Write, v: Vec3) -> std::io::Result<()> {
    for x in v.to_array() {
        w.write_all(&x.to_le_bytes())?;
    }
    Ok(())
}

fn vec3_at(b: &[u8]) -> Vec3 {
    let f = |i: usize| f32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
    Vec3::new(f(0), f(4), f(8))
}

fn u64_at(b: &[u8]) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[..8]);
    u64::from_le_bytes(a)
}

/// Reads records of `size` bytes, `max` at a time, calling `each` on every record's bytes;
/// `Ok(false)` at the end.
fn read_records(
    r: &mut impl Read,
    size: usize,
    max: usize,
    buf: &mut Vec<u8>,
    mut each: impl FnMut(&[u8]),
) -> std::io::Result<bool> {
    buf.resize(size * max, 0);
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..])? {
            0 => break,
            n => got += n,
        }
    }
    if got % size != 0 {
        return Err(std::io::Error::new(
            std::io::ErrorKind::UnexpectedEof,
            "a work file ends inside a record",
        ));
    }
    buf[..got].chunks_exact(size).for_each(&mut each);
    Ok(got > 0)
}

/// The spill: positions (and given normals) in input order.
#[derive(Debug, Clone)]
pub(super) struct Spill {
    pub path: PathBuf,
    pub normals: bool,
}

impl Spill {
    fn size(&self) -> usize {
        if self.normals {
            24
        } else {
            12
        }
    }

    pub(super) fn write(
        &self,
        w: &mut impl Write,
        positions: &[Vec3],
        normals: Option<&[Vec3]>,
    ) -> std::io::Result<()> {
        for (i, p) in positions.iter().enumerate() {
            put_vec3(w, *p)?;
            if let Some(n) = normals {
                put_vec3(w, n[i])?;
            }
        }
        Ok(())
    }

    /// Calls `each(first index, positions, normals)` on chunks of `chunk` points, in order.
    pub(super) fn for_each_chunk(
        &self,
        chunk: usize,
        mut each: impl FnMut(u64, &[Vec3], &[Vec3]) -> Result<(), OutOfCoreError>,
    ) -> Result<(), OutOfCoreError> {
        let mut r = open(&self.path)?;
        let (mut buf, mut first) = (Vec::new(), 0u64);
        let (mut positions, mut normals) = (Vec::with_capacity(chunk), Vec::new());
        let size = self.size();
        loop {
            positions.clear();
            normals.clear();
            let more = read_records(&mut r, size, chunk, &mut buf, |b| {
                positions.push(vec3_at(b));
                if size == 24 {
                    normals.push(vec3_at(&b[12..]));
                }
            })
            .map_err(|e| OutOfCoreError::work(&self.path, e))?;
            if !more {
                return Ok(());
            }
            each(first, &positions, &normals)?;
            first += positions.len() as u64;
        }
    }
}

/// What a tile loads.
#[derive(Debug, Clone, Default)]
pub(super) struct TilePoints {
    /// Input indices, ascending.
    pub index: Vec<u64>,
    /// Whether each is the tile's own.
    pub core: Vec<bool>,
    pub positions: Vec<Vec3>,
    /// Given normals (empty without).
    pub normals: Vec<Vec3>,
}

/// A tile's file of loaded points.
pub(super) struct TileWriter {
    w: BufWriter<File>,
    normals: bool,
}

impl TileWriter {
    pub(super) fn create(path: &Path, normals: bool) -> Result<TileWriter, OutOfCoreError> {
        Ok(TileWriter {
            w: create(path)?,
            normals,
        })
    }

    pub(super) fn push(&mut self, index: u64, core: bool, p: Vec3, n: Vec3) -> std::io::Result<()> {
        let flagged = if core { index | CORE } else { index };
        self.w.write_all(&flagged.to_le_bytes())?;
        put_vec3(&mut self.w, p)?;
        if self.normals {
            put_vec3(&mut self.w, n)?;
        }
        Ok(())
    }

    pub(super) fn finish(mut self) -> std::io::Result<()> {
        self.w.flush()
    }
}

/// Reads a tile's file back.
pub(super) fn read_tile(
    path: &Path,
    normals: bool,
    count: u64,
) -> Result<TilePoints, OutOfCoreError> {
    let mut r = open(path)?;
    let n = usize::try_from(count).unwrap_or(usize::MAX);
    let mut t = TilePoints {
        index: Vec::with_capacity(n),
        core: Vec::with_capacity(n),
        positions: Vec::with_capacity(n),
        normals: Vec::with_capacity(if normals { n } else { 0 }),
    };
    let size = if normals { 32 } else { 20 };
    let mut buf = Vec::new();
    while read_records(&mut r, size, 1 << 16, &mut buf, |b| {
        let flagged = u64_at(b);
        t.index.push(flagged & !CORE);
        t.core.push(flagged & CORE != 0);
        t.positions.push(vec3_at(&b[8..]));
        if normals {
            t.normals.push(vec3_at(&b[20..]));
        }
    })
    .map_err(|e| OutOfCoreError::work(path, e))?
    {}
    if t.index.len() as u64 != count {
        return Err(OutOfCoreError::Internal(format!(
            "tile file {} holds {} of {count} points",
            path.display(),
            t.index.len()
        )));
    }
    Ok(t)
}

/// Writes a file of normals.
pub(super) fn write_normals(path: &Path, normals: &[Vec3]) -> Result<(), OutOfCoreError> {
    let mut w = create(path)?;
    let mut write = || -> std::io::Result<()> {
        for n in normals {
            put_vec3(&mut w, *n)?;
        }
        w.flush()
    };
    write().map_err(|e| OutOfCoreError::work(path, e))
}

/// Reads a file of `count` normals.
pub(super) fn read_normals(path: &Path, count: usize) -> Result<Vec<Vec3>, OutOfCoreError> {
    let mut r = open(path)?;
    let mut out = Vec::with_capacity(count);
    let mut buf = Vec::new();
    while read_records(&mut r, 12, 1 << 16, &mut buf, |b| out.push(vec3_at(b)))
        .map_err(|e| OutOfCoreError::work(path, e))?
    {}
    if out.len() != count {
        return Err(OutOfCoreError::Internal(format!(
            "normals file {} holds {} of {count}",
            path.display(),
            out.len()
        )));
    }
    Ok(out)
}

/// One point's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct PointResult {
    pub index: u64,
    pub normal: Vec3,
    pub ao: f32,
}

const RESULT: usize = 8 + 12 + 4;

pub(super) fn write_results(path: &Path, results: &[PointResult]) -> Result<(), OutOfCoreError> {
    let mut w = create(path)?;
    let mut write = || -> std::io::Result<()> {
        for r in results {
            w.write_all(&r.index.to_le_bytes())?;
            put_vec3(&mut w, r.normal)?;
            w.write_all(&r.ao.to_le_bytes())?;
        }
        w.flush()
    };
    write().map_err(|e| OutOfCoreError::work(path, e))
}

/// Merges results files until at most `max` are left (each pass merges `max` at a time into
/// one file of the same layout), so that the final merge keeps at most `max` files open.
pub(super) fn merge_down(
    mut paths: Vec<PathBuf>,
    max: usize,
    dir: &Path,
) -> Result<Vec<PathBuf>, OutOfCoreError> {
    let mut round = 0;
    while paths.len() > max.max(2) {
        let mut merged_paths = Vec::new();
        for (g, group) in paths.chunks(max.max(2)).enumerate() {
            let path = dir.join(format!("merged-{round}-{g}.bin"));
            let mut w = create(&path)?;
            let mut merged = Merged::open(group)?;
            let mut write = |r: PointResult| -> std::io::Result<()> {
                w.write_all(&r.index.to_le_bytes())?;
                put_vec3(&mut w, r.normal)?;
                w.write_all(&r.ao.to_le_bytes())
            };
            while let Some(r) = merged.next()? {
                write(r).map_err(|e| OutOfCoreError::work(&path, e))?;
            }
            w.flush().map_err(|e| OutOfCoreError::work(&path, e))?;
            for p in group {
                let _ = std::fs::remove_file(p);
            }
            merged_paths.push(path);
        }
        paths = merged_paths;
        round += 1;
    }
    Ok(paths)
}

/// The tiles' results merged into input order: each tile's file is in input order, and every
/// point is in exactly one, so the next point is the smallest head (a heap of the heads).
pub(super) struct Merged {
    readers: Vec<BufReader<File>>,
    heads: Vec<Option<PointResult>>,
    order: BinaryHeap<Reverse<(u64, usize)>>,
}

impl Merged {
    pub(super) fn open(paths: &[PathBuf]) -> Result<Merged, OutOfCoreError> {
        let mut m = Merged {
            readers: paths.iter().map(|p| open(p)).collect::<Result<_, _>>()?,
            heads: vec![None; paths.len()],
            order: BinaryHeap::with_capacity(paths.len()),
        };
        for t in 0..paths.len() {
            m.advance(t)?;
        }
        Ok(m)
    }

    fn advance(&mut self, t: usize) -> Result<(), OutOfCoreError> {
        let mut b = [0u8; RESULT];
        self.heads[t] = match self.readers[t].read_exact(&mut b) {
            Ok(()) => Some(PointResult {
                index: u64_at(&b),
                normal: vec3_at(&b[8..]),
                ao: f32::from_le_bytes([b[20], b[21], b[22], b[23]]),
            }),
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => None,
            Err(e) => return Err(OutOfCoreError::Internal(format!("reading results: {e}"))),
        };
        if let Some(h) = self.heads[t] {
            self.order.push(Reverse((h.index, t)));
        }
        Ok(())
    }

    /// The result of the next point in input order.
    pub(super) fn next(&mut self) -> Result<Option<PointResult>, OutOfCoreError> {
        let Some(Reverse((_, t))) = self.order.pop() else {
            return Ok(None);
        };
        let out = self.heads[t];
        self.advance(t)?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Results spread over many files come back in input order, merged a few at a time.
    #[test]
    fn many_results_files_merge_into_input_order() {
        let dir = tempfile::tempdir().unwrap();
        let files = 11;
        let paths: Vec<PathBuf> = (0..files)
            .map(|f| {
                let path = dir.path().join(format!("results-{f}.bin"));
                let mine: Vec<PointResult> = (0..500u64)
                    .filter(|i| (i * 7 + i / 3) % files as u64 == f as u64)
                    .map(|i| PointResult {
                        index: i,
                        normal: Vec3::new(i as f32, 0.0, 1.0),
                        ao: i as f32 / 500.0,
                    })
                    .collect();
                write_results(&path, &mine).unwrap();
                path
            })
            .collect();
        let left = merge_down(paths, 3, dir.path()).unwrap();
        assert!(left.len() <= 3, "{} files left", left.len());
        let mut merged = Merged::open(&left).unwrap();
        for i in 0..500u64 {
            let r = merged.next().unwrap().unwrap();
            assert_eq!((r.index, r.ao), (i, i as f32 / 500.0));
        }
        assert!(merged.next().unwrap().is_none());
    }
}
