//! A binary PLY of points read a chunk at a time ([`PlyPoints`]): what an out-of-core bake
//! streams, more than once, instead of holding the file and its points.
//!
//! The records are the fast path's fixed-stride vertices (`fast.rs`), decoded by the same code,
//! so a chunk holds exactly what [`super::read`] would give for those points before
//! [`crate::scene::Scene::from_world`].

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;

use ply_rs_bw::ply::Encoding as PlyEncoding;

use super::decode::{Decoded, VertexLayout};
use super::fast::{records, vertex_fields};
use super::header::{check_counts, parse_header, Element, Encoding, Scalar};
use super::malformed;
use crate::io::stream::{PointChunk, PointStream};
use crate::io::IoError;

fn read_error(path: &Path, source: std::io::Error) -> IoError {
    IoError::File {
        path: path.display().to_string(),
        source,
    }
}

/// A header longer than this is not a point cloud's (ply-rs-bw reads any length).
const MAX_HEADER: u64 = 1 << 20;

/// An open binary PLY whose first element is `vertex` with fixed-size properties, and which
/// has no faces: the points are read a chunk at a time, from the start again on
/// [`PlyPoints::rewind`].
#[derive(Debug)]
pub struct PlyPoints {
    file: BufReader<File>,
    body_start: u64,
    count: u64,
    left: u64,
    stride: usize,
    fields: Vec<(usize, Scalar, usize)>,
    layout: VertexLayout,
    big_endian: bool,
    buffer: Vec<u8>,
}

impl PlyPoints {
    /// Opens `path` and checks its header: every count fits in the file, the vertices come
    /// first with fixed-size properties, no element holds faces.
    pub fn open(path: &Path) -> Result<PlyPoints, IoError> {
        let file = File::open(path).map_err(|e| read_error(path, e))?;
        let len = file.metadata().map_err(|e| read_error(path, e))?.len();
        let mut head = Vec::new();
        (&file)
            .take(len.min(MAX_HEADER))
            .read_to_end(&mut head)
            .map_err(|e| read_error(path, e))?;
        let (header, body_start) = parse_header(&head)?;
        let big_endian = match header.encoding {
            PlyEncoding::Ascii => {
                return Err(malformed(
                    "an out-of-core bake streams binary PLY; this one is ASCII",
                ))
            }
            PlyEncoding::BinaryLittleEndian => false,
            PlyEncoding::BinaryBigEndian => true,
        };
        let elements = header
            .elements
            .values()
            .map(Element::new)
            .collect::<Result<Vec<_>, _>>()?;
        let body_len = usize::try_from(len - body_start as u64).unwrap_or(usize::MAX);
        let encoding = if big_endian {
            Encoding::BigEndian
        } else {
            Encoding::LittleEndian
        };
        check_counts(encoding, &elements, body_len)?;
        let vertex = match elements.first() {
            Some(e) if e.def.name == "vertex" => e,
            _ => return Err(malformed("an out-of-core bake needs the vertices first")),
        };
        if elements[1..]
            .iter()
            .any(|e| e.def.name == "face" && e.count > 0)
        {
            return Err(malformed(
                "an out-of-core bake takes points; this PLY has faces (a mesh is sampled in memory)",
            ));
        }
        let stride = vertex.fixed_stride().ok_or_else(|| {
            malformed("an out-of-core bake needs vertex records of fixed size (no lists)")
        })?;
        let layout = VertexLayout::new(vertex)?;
        let fields = vertex_fields(vertex, &layout);
        let mut points = PlyPoints {
            file: BufReader::with_capacity(1 << 20, file),
            body_start: body_start as u64,
            count: vertex.count,
            left: vertex.count,
            stride,
            fields,
            layout,
            big_endian,
            buffer: Vec::new(),
        };
        points.rewind()?;
        Ok(points)
    }

    pub fn has_colors(&self) -> bool {
        self.layout.colors
    }
}

impl PointStream for PlyPoints {
    fn count_hint(&self) -> u64 {
        self.count
    }

    fn has_normals(&self) -> bool {
        self.layout.normals
    }

    fn rewind(&mut self) -> Result<(), IoError> {
        self.file
            .seek(SeekFrom::Start(self.body_start))
            .map_err(|e| malformed(format!("seeking to the vertex data: {e}")))?;
        self.left = self.count;
        Ok(())
    }

    fn next_chunk(&mut self, max: usize) -> Result<Option<PointChunk>, IoError> {
        let n = self.left.min(max as u64) as usize;
        if n == 0 {
            return Ok(None);
        }
        self.buffer.resize(n * self.stride, 0);
        self.file
            .read_exact(&mut self.buffer)
            .map_err(|e| malformed(format!("reading vertex data: {e}")))?;
        let mut out = Decoded::with_vertices(&self.layout, n);
        records(
            &self.buffer,
            self.stride,
            &self.fields,
            (&self.layout, self.big_endian),
            &mut out,
        )
        .map_err(malformed)?;
        self.left -= n as u64;
        Ok(Some(PointChunk {
            positions: out.positions,
            normals: out.normals,
            colors: out.colors,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::ply_out::write_points;
    use glam::{DVec3, Vec3};

    /// Chunks of any size give the points [`super::super::read`] gives.
    #[test]
    fn chunks_are_the_whole_reads_points() {
        let positions: Vec<Vec3> = (0..1000)
            .map(|i| Vec3::new(i as f32 * 0.5, (i % 7) as f32, -(i as f32)))
            .collect();
        let normals: Vec<Vec3> = (0..1000)
            .map(|i| Vec3::new(0.0, (i % 2) as f32, 1.0))
            .collect();
        let origin = DVec3::new(1e5, -3.0, 2.5);
        let bytes = write_points(origin, &positions, Some(&normals));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.ply");
        std::fs::write(&path, &bytes).unwrap();
        let whole = super::super::read(&bytes).unwrap();
        let mut stream = PlyPoints::open(&path).unwrap();
        assert_eq!(stream.count_hint(), 1000);
        assert!(stream.has_normals() && !stream.has_colors());
        for chunk in [1usize, 333, 5000] {
            stream.rewind().unwrap();
            let mut got = Vec::new();
            let mut got_normals = Vec::new();
            while let Some(c) = stream.next_chunk(chunk).unwrap() {
                got.extend(c.positions);
                got_normals.extend(c.normals.unwrap());
            }
            let recentred: Vec<Vec3> = got.iter().map(|p| (*p - whole.origin).as_vec3()).collect();
            assert_eq!(recentred, whole.positions);
            assert_eq!(Some(got_normals), whole.normals);
        }
    }

    /// What the stream cannot take is refused with a reason: ASCII, faces, a short body.
    #[test]
    fn other_plys_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.ply");
        let ascii = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n";
        std::fs::write(&path, ascii).unwrap();
        assert!(PlyPoints::open(&path)
            .unwrap_err()
            .to_string()
            .contains("ASCII"));
        let mut mesh = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n".to_vec();
        mesh.extend(std::iter::repeat_n(0u8, 36));
        mesh.push(3);
        for i in 0..3i32 {
            mesh.extend(i.to_le_bytes());
        }
        std::fs::write(&path, &mesh).unwrap();
        assert!(PlyPoints::open(&path)
            .unwrap_err()
            .to_string()
            .contains("faces"));
        let short = b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0";
        std::fs::write(&path, short).unwrap();
        assert!(PlyPoints::open(&path).is_err());
    }
}
