//! Point files read a chunk at a time, from the start again as often as needed: what an
//! out-of-core bake streams instead of holding the file and its points. Each reader gives, for
//! each point, exactly what its in-memory reader gives before
//! [`crate::scene::Scene::from_world`].

use std::fs::File;
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom};
use std::path::Path;

use glam::{DVec3, Vec3, Vec4};

use super::{dvec3, InputFormat, IoError};
use crate::scene::UpAxis;

/// Points of one chunk, in file order.
#[derive(Debug, Clone, Default)]
pub struct PointChunk {
    pub positions: Vec<DVec3>,
    pub normals: Option<Vec<Vec3>>,
    pub colors: Option<Vec<Vec4>>,
}

/// A run of points in file order seen from one scanner: the first point's index and the
/// scanner's position in the file's coordinates (NaN where the scan does not know it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanRun {
    pub first: u64,
    pub scanner: DVec3,
}

/// A point file read in chunks.
pub trait PointStream {
    /// The points the file holds, or an estimate where the format does not say (XYZ: from the
    /// length of its first lines).
    fn count_hint(&self) -> u64;
    /// Whether [`PointStream::count_hint`] is the file's own count.
    fn count_is_exact(&self) -> bool {
        true
    }
    fn has_normals(&self) -> bool;
    /// Back to the first point.
    fn rewind(&mut self) -> Result<(), IoError>;
    /// The next `max` points at most; `None` after the last.
    fn next_chunk(&mut self, max: usize) -> Result<Option<PointChunk>, IoError>;
    /// The up axis the format declares (Z for the geospatial formats).
    fn up(&self) -> Option<UpAxis> {
        None
    }
    /// Metres per unit the format declares.
    fn meters_per_unit(&self) -> Option<f64> {
        None
    }
    /// Where the points' scanners stood, for a format that records them (E57), once a whole
    /// pass has been read: runs of points in file order. Estimated normals are turned toward
    /// them, as in memory.
    fn scanners(&self) -> Option<&[ScanRun]> {
        None
    }
}

/// The stream of `path` when its format can be streamed (binary PLY of points, XYZ, LAS, LAZ
/// and E57); `None` for every other input, which is read whole.
pub fn open_stream(path: &Path) -> Result<Option<Box<dyn PointStream>>, IoError> {
    Ok(match InputFormat::from_path(path)? {
        InputFormat::Ply => Some(Box::new(super::ply::PlyPoints::open(path)?)),
        InputFormat::Xyz => Some(Box::new(XyzPoints::open(path)?)),
        InputFormat::Las => Some(Box::new(super::las::LasPoints::open(path)?)),
        InputFormat::E57 => Some(Box::new(super::e57::E57Points::open(path)?)),
        _ => None,
    })
}

fn read_error(path: &Path, source: std::io::Error) -> IoError {
    IoError::File {
        path: path.display().to_string(),
        source,
    }
}

/// The longest XYZ line read.
const MAX_XYZ_LINE: usize = 1 << 16;
/// Bytes of the start of an XYZ file whose lines estimate its point count.
const XYZ_SAMPLE: u64 = 1 << 20;

/// An XYZ list read a line at a time ([`super::xyz`]'s rules).
pub struct XyzPoints {
    path: std::path::PathBuf,
    file: BufReader<File>,
    columns: Option<usize>,
    line: usize,
    buffer: Vec<u8>,
    /// Points estimated from the first [`XYZ_SAMPLE`] bytes' lines.
    estimate: u64,
}

impl XyzPoints {
    /// Opens `path`; the first data row fixes whether the list has normals.
    pub fn open(path: &Path) -> Result<XyzPoints, IoError> {
        let file = File::open(path).map_err(|e| read_error(path, e))?;
        let len = file.metadata().map_err(|e| read_error(path, e))?.len();
        let mut points = XyzPoints {
            path: path.to_path_buf(),
            file: BufReader::with_capacity(1 << 20, file),
            columns: None,
            line: 0,
            buffer: Vec::new(),
            estimate: 0,
        };
        // The first data row, for its columns; the first lines, for the count.
        points.next_values()?;
        points.rewind()?;
        let (mut bytes, mut rows) = (0u64, 0u64);
        while bytes < XYZ_SAMPLE && points.line_read()? {
            bytes += points.buffer.len() as u64;
            rows += 1;
        }
        points.estimate = len.saturating_mul(rows) / bytes.max(1);
        points.rewind()?;
        Ok(points)
    }

    /// Reads the next line; `false` at the end of the file. A line longer than
    /// [`MAX_XYZ_LINE`] is an error (no point list has one; a file without newlines would
    /// otherwise be read whole).
    fn line_read(&mut self) -> Result<bool, IoError> {
        self.buffer.clear();
        let n = (&mut self.file)
            .take(MAX_XYZ_LINE as u64 + 1)
            .read_until(b'\n', &mut self.buffer)
            .map_err(|e| read_error(&self.path, e))?;
        self.line += 1;
        if n > MAX_XYZ_LINE {
            return Err(IoError::malformed(
                "XYZ",
                format!("line {} is longer than {MAX_XYZ_LINE} bytes", self.line),
            ));
        }
        Ok(n > 0)
    }

    /// The next data row's values (`None` at the end).
    fn next_values(&mut self) -> Result<Option<[f64; 6]>, IoError> {
        loop {
            if !self.line_read()? {
                return Ok(None);
            }
            let line = std::mem::take(&mut self.buffer);
            let parsed = super::xyz::parse_line(&line, self.line, &mut self.columns);
            self.buffer = line;
            if let Some(values) = parsed? {
                return Ok(Some(values));
            }
        }
    }
}

impl PointStream for XyzPoints {
    fn count_hint(&self) -> u64 {
        self.estimate
    }

    fn count_is_exact(&self) -> bool {
        false
    }

    fn has_normals(&self) -> bool {
        self.columns == Some(6)
    }

    fn rewind(&mut self) -> Result<(), IoError> {
        self.file
            .seek(SeekFrom::Start(0))
            .map_err(|e| read_error(&self.path, e))?;
        self.line = 0;
        Ok(())
    }

    fn next_chunk(&mut self, max: usize) -> Result<Option<PointChunk>, IoError> {
        let mut chunk = PointChunk {
            normals: self.has_normals().then(Vec::new),
            ..PointChunk::default()
        };
        while chunk.positions.len() < max {
            let Some(v) = self.next_values()? else {
                break;
            };
            chunk.positions.push(dvec3(v[0], v[1], v[2]));
            if let Some(normals) = &mut chunk.normals {
                normals.push(DVec3::new(v[3], v[4], v[5]).as_vec3());
            }
        }
        Ok((!chunk.positions.is_empty()).then_some(chunk))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Chunks of any size give the points the whole read gives, comments and all.
    #[test]
    fn xyz_chunks_are_the_whole_reads_points() {
        let text = b"# scan\n//X Y Z NX NY NZ\n1 2 3 0 0 1\n\n4,5,6, 1,0,0\n7 8 9 0 1 0 # c\n";
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.xyz");
        std::fs::write(&path, text).unwrap();
        let whole = super::super::xyz::read(text).unwrap();
        let mut stream = XyzPoints::open(&path).unwrap();
        assert!(stream.has_normals());
        for size in [1usize, 2, 10] {
            stream.rewind().unwrap();
            let (mut got, mut normals) = (Vec::new(), Vec::new());
            while let Some(c) = stream.next_chunk(size).unwrap() {
                got.extend(c.positions);
                normals.extend(c.normals.unwrap());
            }
            let recentred: Vec<Vec3> = got.iter().map(|p| (*p - whole.origin).as_vec3()).collect();
            assert_eq!(recentred, whole.positions);
            assert_eq!(Some(normals), whole.normals);
        }
        std::fs::write(&path, b"1 2 3\n4 5\n").unwrap();
        let mut bad = XyzPoints::open(&path).unwrap();
        let err = bad.next_chunk(10).unwrap_err().to_string();
        assert!(err.contains("line 2"), "{err}");
    }
}
