//! ASTM E57 scans, through the `e57` crate: every point cloud ("scan") of the file, each with
//! its pose (rotation and translation into the file's coordinates) applied, in file order.
//!
//! Spherical records are converted to Cartesian; points the file marks invalid are skipped.
//! Colours are normalised by the file's colour limits and taken as sRGB. Where a scan's
//! scanner position is known (it has a pose, or it stores spherical coordinates, whose origin
//! is the scanner) it is recorded per point in [`Scene::viewpoints`], and estimated normals are
//! turned toward it: a scan sees the side of a surface that faces its scanner. The scene is
//! Z up ([`Scene::up`]), as scans are.
//!
//! Hostile input: the header's lengths are checked against the bytes before the crate reads
//! anything, every page's CRC-32C is verified as it is read (a flipped byte is an error naming
//! the checksum), and a scan's declared record count is bounded by what its bytes can hold.
//! Before any point is read, every scan's prototype is checked for records that take no bits
//! (every field an Integer or ScaledInteger with minimum >= maximum): the `e57` crate fills
//! such fields without reading, and with no field that reads bits it fills without end (4 GB
//! in seconds). The scans' record counts are checked against the caller's [`DecodeLimits`].

use std::io::Cursor;

use glam::{DMat3, DQuat, DVec3, Vec3, Vec4};

use super::stream::ScanRun;
use super::{DecodeLimits, IoError};
use crate::scene::{srgb_to_linear, Scene, SceneError, UpAxis};

/// E57's fixed page: 1020 bytes of data and a 4-byte CRC.
const PAGE: u64 = 1024;
const HEADER: usize = 48;

#[derive(Debug, thiserror::Error)]
pub enum E57Error {
    #[error("invalid E57: {0}")]
    Header(String),
    #[error("invalid E57: {0}")]
    Read(String),
    #[error(
        "invalid E57: scan {scan} declares {records} points, more than its {bytes} bytes can hold"
    )]
    ImplausibleCount {
        scan: usize,
        records: u64,
        bytes: u64,
    },
    #[error("invalid E57: scan {scan} ends after {read} of its {records} points")]
    Truncated {
        scan: usize,
        read: u64,
        records: u64,
    },
    #[error(
        "invalid E57: the records of scan {scan} take 0 bits (every field of its prototype is an \
         integer whose minimum is not below its maximum), so its points cannot be read"
    )]
    ZeroBitRecord { scan: usize },
    #[error("E57 has no Cartesian or spherical points")]
    NoCoordinates,
    #[error(transparent)]
    Scene(#[from] SceneError),
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

/// Checks the 48-byte file header (the start of `bytes`) against the file's `len` bytes.
fn check_header(bytes: &[u8], len: u64) -> Result<(), E57Error> {
    if bytes.len() < HEADER || &bytes[..8] != b"ASTM-E57" {
        return Err(E57Error::Header(
            "no ASTM-E57 signature (not an E57 file)".into(),
        ));
    }
    let phys_length = u64_at(bytes, 16);
    let xml_offset = u64_at(bytes, 24);
    let xml_length = u64_at(bytes, 32);
    let page = u64_at(bytes, 40);
    if page != PAGE {
        return Err(E57Error::Header(format!(
            "page size {page}, expected {PAGE}"
        )));
    }
    if phys_length != len {
        return Err(E57Error::Header(format!(
            "the header declares {phys_length} bytes, the file has {len} (truncated or padded)"
        )));
    }
    // The XML's logical length needs at least that many physical bytes (plus CRCs).
    if xml_offset >= len || xml_length > len - xml_offset {
        return Err(E57Error::Header(format!(
            "the XML section ({xml_length} bytes at {xml_offset}) lies outside the {len}-byte file"
        )));
    }
    Ok(())
}

/// The bits one value of a prototype field takes in the compressed vector, as the E57
/// standard (and the `e57` crate) count them: an integer with minimum >= maximum takes none.
fn field_bits(t: &e57::RecordDataType) -> u64 {
    match *t {
        e57::RecordDataType::Single { .. } => 32,
        e57::RecordDataType::Double { .. } => 64,
        e57::RecordDataType::ScaledInteger { min, max, .. }
        | e57::RecordDataType::Integer { min, max } => {
            let range = i128::from(max) - i128::from(min);
            if range > 0 {
                u64::from(range.ilog2()) + 1
            } else {
                0
            }
        }
    }
}

/// Reads an E57 file held in memory, with no decode limits.
pub fn read(bytes: &[u8]) -> Result<Scene, IoError> {
    read_limited(bytes, &DecodeLimits::UNLIMITED)
}

/// Reads an E57 file held in memory: the header, every scan's prototype and the scans' total
/// record count (against `limits`) are checked before any point is read.
pub fn read_limited(bytes: &[u8], limits: &DecodeLimits) -> Result<Scene, IoError> {
    check_header(bytes, bytes.len() as u64)?;
    let reader =
        e57::E57Reader::new(Cursor::new(bytes)).map_err(|e| E57Error::Read(e.to_string()))?;
    let total = check_scans(&reader.pointclouds())?;
    limits.check_points("the E57's scans", total)?;
    limits.check_decode(
        &format!("the {total} points the E57's scans declare"),
        total,
    )?;
    Ok(decode(reader, bytes.len() as u64)?)
}

/// Whether a scan holds points (Cartesian or spherical).
fn has_points(pc: &e57::PointCloud) -> bool {
    pc.has_cartesian() || pc.has_spherical()
}

/// The checks made of every scan's prototype before any point is read; the records the scans
/// declare in all.
fn check_scans(clouds: &[e57::PointCloud]) -> Result<u64, E57Error> {
    let mut total = 0u64;
    for (scan, pc) in clouds.iter().enumerate() {
        if !has_points(pc) {
            continue;
        }
        // A record of 0 bits cannot advance the reader: the crate would generate values for
        // it without end. Records that read at least one bit are bounded by the packet.
        if pc.records > 0 && pc.prototype.iter().all(|r| field_bits(&r.data_type) == 0) {
            return Err(E57Error::ZeroBitRecord { scan });
        }
        total = total.saturating_add(pc.records);
    }
    if !clouds.iter().any(has_points) {
        return Err(E57Error::NoCoordinates);
    }
    Ok(total)
}

/// Each record has at least one bit per field; a compressed vector of N points needs at least
/// N/8 bytes, so a scan that declares more than 8 points a byte of the file lies.
fn check_counts(clouds: &[e57::PointCloud], len: u64) -> Result<(), E57Error> {
    for (scan, pc) in clouds.iter().enumerate() {
        if has_points(pc) && pc.records > len.saturating_mul(8) {
            return Err(E57Error::ImplausibleCount {
                scan,
                records: pc.records,
                bytes: len,
            });
        }
    }
    Ok(())
}

/// A scan's pose (applied here, in f64, so that the scanner position takes the same one) and
/// its scanner position when it is known: it has a pose, or spherical coordinates, whose
/// origin is the scanner.
struct Pose {
    rotation: DMat3,
    translation: DVec3,
    scanner: Option<DVec3>,
}

impl Pose {
    fn of(pc: &e57::PointCloud) -> Pose {
        let (rotation, translation) = match &pc.transform {
            Some(t) => {
                let q = DQuat::from_xyzw(t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w);
                let q = if q.length() > 0.0 && q.is_finite() {
                    q.normalize()
                } else {
                    DQuat::IDENTITY
                };
                (
                    DMat3::from_quat(q),
                    DVec3::new(t.translation.x, t.translation.y, t.translation.z),
                )
            }
            None => (DMat3::IDENTITY, DVec3::ZERO),
        };
        let scanner = (pc.transform.is_some() || pc.has_spherical()).then_some(translation);
        Pose {
            rotation,
            translation,
            scanner,
        }
    }

    /// A point of the scan in the file's coordinates, with its colour (white when none);
    /// `None` for a point the file marks invalid.
    fn place(&self, p: e57::Point) -> Option<(DVec3, Vec4)> {
        let e57::CartesianCoordinate::Valid { x, y, z } = p.cartesian else {
            return None;
        };
        let color = p
            .color
            .map(|c| {
                Vec4::new(
                    srgb_to_linear(c.red),
                    srgb_to_linear(c.green),
                    srgb_to_linear(c.blue),
                    1.0,
                )
            })
            .unwrap_or(Vec4::ONE);
        Some((
            self.rotation * DVec3::new(x, y, z) + self.translation,
            color,
        ))
    }
}

/// Every point of scan `scan` in file order, handed to `each` with its colour; an error when
/// the scan ends before its declared records. `each` returns `false` to stop early.
fn read_scan<T: std::io::Read + std::io::Seek>(
    reader: &mut e57::E57Reader<T>,
    scan: usize,
    pc: &e57::PointCloud,
    mut each: impl FnMut(DVec3, Vec4) -> bool,
) -> Result<(), E57Error> {
    let pose = Pose::of(pc);
    let mut points = reader
        .pointcloud_simple(pc)
        .map_err(|e| E57Error::Read(format!("scan {scan}: {e}")))?;
    points.apply_pose(false);
    points.spherical_to_cartesian(true);
    points.normalize_color(true);
    let mut read = 0u64;
    for p in points {
        let p = p.map_err(|e| E57Error::Read(format!("scan {scan}: {e}")))?;
        read += 1;
        if let Some((position, color)) = pose.place(p) {
            if !each(position, color) {
                return Ok(());
            }
        }
    }
    if read < pc.records {
        return Err(E57Error::Truncated {
            scan,
            read,
            records: pc.records,
        });
    }
    Ok(())
}

fn decode(mut reader: e57::E57Reader<Cursor<&[u8]>>, len: u64) -> Result<Scene, E57Error> {
    let clouds = reader.pointclouds();
    check_counts(&clouds, len)?;
    let mut world: Vec<DVec3> = Vec::new();
    let mut colors: Vec<Vec4> = Vec::new();
    let mut any_color = false;
    let mut viewpoints: Vec<DVec3> = Vec::new();
    let mut any_viewpoint = false;
    for (scan, pc) in clouds.iter().enumerate() {
        if !has_points(pc) {
            continue;
        }
        let scanner = Pose::of(pc).scanner;
        any_viewpoint |= scanner.is_some();
        any_color |= pc.has_color();
        read_scan(&mut reader, scan, pc, |position, color| {
            world.push(position);
            colors.push(color);
            viewpoints.push(scanner.unwrap_or(DVec3::NAN));
            true
        })?;
    }
    let mut scene = Scene::from_world(world, None, any_color.then_some(colors), Vec::new())?;
    // E57 is a geospatial format: scanners and surveying tools write Z up (SPEC section 8), so
    // the ground effect puts its floor under the lowest Z unless `--up` says otherwise.
    scene.up = Some(UpAxis::Z);
    // Their coordinates are metres (projected CRSs in feet are the rare exception, which
    // `--radius` covers): the default radius of a scan is capped in metres.
    scene.meters_per_unit = Some(1.0);
    if any_viewpoint {
        let origin = scene.origin;
        scene.viewpoints = Some(
            viewpoints
                .iter()
                .map(|v| {
                    if v.is_finite() {
                        (*v - origin).as_vec3()
                    } else {
                        Vec3::NAN
                    }
                })
                .collect(),
        );
    }
    Ok(scene)
}

/// The longest XML section a streamed E57 may have: scanners write a few KB a scan.
const MAX_STREAMED_XML: u64 = 64 << 20;
/// Points a streamed chunk of an E57 holds at most.
const STREAM_CHUNK: usize = 1 << 16;
/// Chunks a reading thread may have ready ahead of the bake.
const STREAM_AHEAD: usize = 4;

/// A chunk of one scan: the scan, its points' positions and colours.
type ScanChunk = (usize, Vec<DVec3>, Vec<Vec4>);
/// What the reading thread sends: a chunk, or `None` once every scan has been read.
type Chunk = Result<Option<ScanChunk>, IoError>;

/// An E57 file read a chunk at a time ([`super::stream::PointStream`]), with the checks of
/// [`read_limited`] made when it is opened. The `e57` crate's scan reader borrows its file
/// reader, so each pass runs on a thread of its own that owns both and hands chunks over a
/// bounded channel (at most [`STREAM_AHEAD`] chunks wait); rewinding or dropping the stream
/// ends that thread at its next chunk.
pub struct E57Points {
    path: std::path::PathBuf,
    clouds: Vec<e57::PointCloud>,
    declared: u64,
    has_color: bool,
    any_scanner: bool,
    /// The scans' runs of points, as far as the first whole pass has read them.
    runs: Vec<ScanRun>,
    /// Whether a whole pass has been read (and `runs` is complete).
    runs_known: bool,
    /// Points handed out in this pass.
    given: u64,
    /// The scan of the last chunk handed out.
    last_scan: Option<usize>,
    pass: Option<std::sync::mpsc::Receiver<Chunk>>,
    /// The pass has handed out its last chunk.
    ended: bool,
    /// Points of a chunk beyond what the caller asked for, handed out next.
    pending: Option<ScanChunk>,
}

fn file_error(path: &std::path::Path, source: std::io::Error) -> IoError {
    IoError::File {
        path: path.display().to_string(),
        source,
    }
}

fn open_reader(
    path: &std::path::Path,
) -> Result<e57::E57Reader<std::io::BufReader<std::fs::File>>, IoError> {
    let file = std::fs::File::open(path).map_err(|e| file_error(path, e))?;
    Ok(e57::E57Reader::new(std::io::BufReader::new(file))
        .map_err(|e| E57Error::Read(e.to_string()))?)
}

impl E57Points {
    pub fn open(path: &std::path::Path) -> Result<E57Points, IoError> {
        let mut file = std::fs::File::open(path).map_err(|e| file_error(path, e))?;
        let len = file.metadata().map_err(|e| file_error(path, e))?.len();
        let mut head = Vec::with_capacity(HEADER);
        std::io::Read::read_to_end(
            &mut std::io::Read::take(&mut file, HEADER as u64),
            &mut head,
        )
        .map_err(|e| file_error(path, e))?;
        check_header(&head, len)?;
        // The XML is read whole, and a streamed file is not bounded by a decode budget.
        let xml_length = u64_at(&head, 32);
        if xml_length > MAX_STREAMED_XML {
            return Err(E57Error::Header(format!(
                "an XML section of {xml_length} bytes (at most {MAX_STREAMED_XML} are read)"
            ))
            .into());
        }
        let clouds = open_reader(path)?.pointclouds();
        let declared = check_scans(&clouds)?;
        check_counts(&clouds, len)?;
        Ok(E57Points {
            path: path.to_path_buf(),
            has_color: clouds.iter().any(|pc| has_points(pc) && pc.has_color()),
            any_scanner: clouds
                .iter()
                .any(|pc| has_points(pc) && Pose::of(pc).scanner.is_some()),
            clouds,
            declared,
            runs: Vec::new(),
            runs_known: false,
            given: 0,
            last_scan: None,
            pass: None,
            ended: false,
            pending: None,
        })
    }

    /// Records that scan `scan`'s points start here, on the first whole pass.
    fn note_run(&mut self, scan: usize) {
        if self.runs_known || self.last_scan == Some(scan) {
            return;
        }
        self.last_scan = Some(scan);
        let run = ScanRun {
            first: self.given,
            scanner: Pose::of(&self.clouds[scan]).scanner.unwrap_or(DVec3::NAN),
        };
        match self.runs.last_mut() {
            Some(r) if r.first == run.first => *r = run,
            _ => self.runs.push(run),
        }
    }

    /// A thread reading every scan in order into chunks.
    fn start_pass(&self) -> Result<std::sync::mpsc::Receiver<Chunk>, IoError> {
        let (send, receive) = std::sync::mpsc::sync_channel(STREAM_AHEAD);
        let (path, clouds) = (self.path.clone(), self.clouds.clone());
        let reading = std::thread::Builder::new().name("aobake-e57".into());
        let spawned = reading.spawn(move || {
            let mut reader = match open_reader(&path) {
                Ok(r) => r,
                Err(e) => {
                    let _ = send.send(Err(e));
                    return;
                }
            };
            for (scan, pc) in clouds.iter().enumerate().filter(|(_, pc)| has_points(pc)) {
                let (mut positions, mut colors) = (Vec::new(), Vec::new());
                let mut open = true;
                let read = read_scan(&mut reader, scan, pc, |p, c| {
                    positions.push(p);
                    colors.push(c);
                    if positions.len() == STREAM_CHUNK {
                        let chunk = (
                            scan,
                            std::mem::take(&mut positions),
                            std::mem::take(&mut colors),
                        );
                        open = send.send(Ok(Some(chunk))).is_ok();
                    }
                    open
                });
                let last = match read {
                    Err(e) => Err(e.into()),
                    Ok(()) if !open => return,
                    Ok(()) => Ok(Some((scan, positions, colors))),
                };
                let failed = last.is_err();
                if send.send(last).is_err() || failed {
                    return;
                }
            }
            let _ = send.send(Ok(None));
        });
        spawned.map_err(|e| file_error(&self.path, e))?;
        Ok(receive)
    }

    /// The next chunk of the pass (from one scan), `None` at its end.
    fn next_from_pass(&mut self) -> Chunk {
        if let Some(p) = self.pending.take() {
            return Ok(Some(p));
        }
        if self.ended {
            return Ok(None);
        }
        let pass = match &self.pass {
            Some(p) => p,
            None => self.pass.insert(self.start_pass()?),
        };
        match pass.recv() {
            Ok(Ok(None)) => {
                self.ended = true;
                Ok(None)
            }
            Ok(chunk) => chunk,
            // The thread ended without saying the pass was over: it panicked.
            Err(_) => {
                Err(E57Error::Read("the E57 reader stopped (a fault in the reader)".into()).into())
            }
        }
    }
}

impl super::stream::PointStream for E57Points {
    fn count_hint(&self) -> u64 {
        self.declared
    }

    fn has_normals(&self) -> bool {
        false
    }

    fn rewind(&mut self) -> Result<(), IoError> {
        // Dropping the receiver ends the thread at its next send.
        self.pass = None;
        self.ended = false;
        self.pending = None;
        self.given = 0;
        self.last_scan = None;
        if !self.runs_known {
            self.runs.clear();
        }
        Ok(())
    }

    fn next_chunk(&mut self, max: usize) -> Result<Option<super::stream::PointChunk>, IoError> {
        let max = max.max(1);
        let (scan, mut positions, mut colors) = loop {
            match self.next_from_pass()? {
                None => {
                    self.runs_known = true;
                    return Ok(None);
                }
                Some(c) if c.1.is_empty() => continue,
                Some(c) => break c,
            }
        };
        if positions.len() > max {
            self.pending = Some((scan, positions.split_off(max), colors.split_off(max)));
        }
        self.note_run(scan);
        self.given += positions.len() as u64;
        Ok(Some(super::stream::PointChunk {
            positions,
            normals: None,
            colors: self.has_color.then_some(colors),
        }))
    }

    fn up(&self) -> Option<UpAxis> {
        Some(UpAxis::Z)
    }

    fn meters_per_unit(&self) -> Option<f64> {
        Some(1.0)
    }

    fn scanners(&self) -> Option<&[ScanRun]> {
        (self.any_scanner && self.runs_known).then_some(&self.runs[..])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn not_e57_and_lying_headers_are_errors() {
        assert!(read(b"").is_err());
        assert!(read(&[0u8; 2048]).is_err());
        let mut b = vec![0u8; 2048];
        b[..8].copy_from_slice(b"ASTM-E57");
        b[40..48].copy_from_slice(&1024u64.to_le_bytes());
        b[16..24].copy_from_slice(&u64::MAX.to_le_bytes());
        let e = read(&b).unwrap_err().to_string();
        assert!(e.contains("declares"), "{e}");
        b[16..24].copy_from_slice(&2048u64.to_le_bytes());
        b[24..32].copy_from_slice(&1024u64.to_le_bytes());
        b[32..40].copy_from_slice(&(1u64 << 40).to_le_bytes());
        let e = read(&b).unwrap_err().to_string();
        assert!(e.contains("outside"), "{e}");
    }

    /// Three scans: a posed one of 70 000 points (more than a chunk of the reading thread),
    /// one with no points, one with no pose and an invalid point; 8-bit colours.
    fn three_scans(path: &std::path::Path) {
        use e57::{Quaternion, Record, RecordValue, Transform, Translation};
        let mut w = e57::E57Writer::from_file(path, "aobake-stream").unwrap();
        let sizes = [70_000usize, 0, 500];
        for (s, &n) in sizes.iter().enumerate() {
            let mut prototype = vec![
                Record::CARTESIAN_X_F64,
                Record::CARTESIAN_Y_F64,
                Record::CARTESIAN_Z_F64,
                Record::COLOR_RED_U8,
                Record::COLOR_GREEN_U8,
                Record::COLOR_BLUE_U8,
            ];
            if s == 2 {
                prototype.push(Record::CARTESIAN_INVALID_STATE);
            }
            let mut pc = w.add_pointcloud(&format!("scan-{s}"), prototype).unwrap();
            if s == 0 {
                pc.set_transform(Some(Transform {
                    rotation: Quaternion {
                        w: 0.0,
                        x: 0.0,
                        y: 0.0,
                        z: 1.0,
                    },
                    translation: Translation {
                        x: 10.0,
                        y: -3.0,
                        z: 1.5,
                    },
                }));
            }
            for i in 0..n {
                let t = i as f64 * 0.001;
                let mut v = vec![
                    RecordValue::Double(t.sin() + s as f64),
                    RecordValue::Double(t.cos()),
                    RecordValue::Double(t * 0.1),
                    RecordValue::Integer((i % 256) as i64),
                    RecordValue::Integer(7),
                    RecordValue::Integer(255),
                ];
                if s == 2 {
                    v.push(RecordValue::Integer(i64::from(i == 3) * 2));
                }
                pc.add_point(v).unwrap();
            }
            pc.finalize().unwrap();
        }
        w.finalize().unwrap();
    }

    /// Chunks of any size, pass after pass, give the points, colours and scanners of the
    /// whole read.
    #[test]
    fn e57_chunks_are_the_whole_reads_points() {
        use crate::io::stream::PointStream;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("scans.e57");
        three_scans(&path);
        let whole = read(&std::fs::read(&path).unwrap()).unwrap();
        assert_eq!(whole.len(), 70_000 + 499);
        let mut stream = E57Points::open(&path).unwrap();
        assert_eq!(stream.count_hint(), 70_500);
        assert!(stream.scanners().is_none(), "no pass read yet");
        for size in [1usize, 7, 1 << 16, 1 << 20] {
            stream.rewind().unwrap();
            let (mut positions, mut colors) = (Vec::new(), Vec::new());
            let mut passes = 0;
            while let Some(c) = stream.next_chunk(size).unwrap() {
                assert!(c.positions.len() <= size);
                positions.extend(c.positions);
                colors.extend(c.colors.unwrap());
                passes += 1;
                if size == 1 && passes > 100 {
                    // A pass cut short: the next rewind starts again.
                    break;
                }
            }
            if size == 1 {
                continue;
            }
            // The whole read recentres each point to f32 about its origin: so, exactly.
            let recentred: Vec<Vec3> = positions
                .iter()
                .map(|p| (*p - whole.origin).as_vec3())
                .collect();
            assert!(recentred == whole.positions);
            assert_eq!(Some(&colors), whole.colors.as_ref());
            let runs = stream.scanners().expect("a posed scan");
            assert_eq!(runs.len(), 2, "{runs:?}");
            assert_eq!(runs[0].first, 0);
            assert_eq!(runs[0].scanner, DVec3::new(10.0, -3.0, 1.5));
            assert_eq!(runs[1].first, 70_000);
            assert!(runs[1].scanner.is_nan());
        }
    }
}
