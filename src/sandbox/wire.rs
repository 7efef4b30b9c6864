//! What crosses the pipes of a decoder child: the job on its stdin ([`JobHeader`] and the model's
//! bytes), and on its stdout the answer, a decoded [`Scene`] or the reason it refused the model,
//! in a small binary layout the parent checks in full before trusting any of it.
//!
//! The job (little-endian): the 8-byte job magic, the format's name (a length byte and ASCII),
//! max points and max bytes (u64 each), the glTF base folder and the input file (each a u32
//! length, `u32::MAX` for none, and the path's bytes); then, when there is no input file, the
//! model's length (u64) and its bytes.
//!
//! The answer (the host's byte order: both ends are the same binary on the same machine, so the
//! arrays cross as they lie in memory): the 8-byte magic, a tag byte, then
//! - tag 0, a scene: origin (3 x f64), point count n (u64), triangle count t (u64), a flags byte
//!   (bit 0 normals, bit 1 colours, bit 2 viewpoints, bit 3 LAS records), the up axis byte (0
//!   none, 1 y, 2 z), the metres per unit (f64, NaN when none), then positions (n x 3 f32), normals (n x 3 f32), colours (n x 4 f32),
//!   viewpoints (n x 3 f32), each present only when its flag is set, triangles (t x 3 u32),
//!   and when bit 3 is set a LAS/LAZ input's records ([`LasSource`]): the point format (u8),
//!   the record length (u16), the global encoding and file source id (u16 each), scale and
//!   offset (3 x f64 each), the EXTRA_BYTES VLR's data (a u32 length and the bytes), the VLR
//!   count (u32) and each VLR (user id and description, each a length byte and UTF-8; the
//!   record id, u16; an EVLR byte; its data, a u64 length and the bytes), then the n records
//!   (n x the record length bytes);
//! - tag 1, a refusal: a class byte ([`RefusalClass`]), the message's length (u32) and its UTF-8.
//!
//! The parent treats the child as untrusted (it has just parsed hostile bytes): every length
//! is checked against the bytes present, positions must be finite and triangle indices in range,
//! the same invariants [`Scene::from_world`] establishes. The LAS records are checked the same
//! way: a known point format, a record length no shorter than the format's, finite non-zero
//! scales, exactly one record per point, and every length (VLR data, the records) against the
//! bytes that follow it before anything is allocated for it; the parent's allocations are then
//! bounded by the answer's size, which the parent caps ([`super`]).

use glam::{DVec3, Vec3, Vec4};

use crate::scene::{las_record_len, LasSource, LasVlr, Scene, UpAxis};

const MAGIC: &[u8; 8] = b"AOSCENE1";
const JOB_MAGIC: &[u8; 8] = b"AOJOB001";
const NO_PATH: u32 = u32::MAX;

/// A job as the child reads it, before the model's bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JobHeader {
    pub format: String,
    pub max_points: u64,
    pub max_bytes: u64,
    pub base_dir: Option<std::path::PathBuf>,
    /// The model's file; `None`: its bytes follow on stdin.
    pub input: Option<std::path::PathBuf>,
}

/// Encodes a job header; the model's bytes (when there is no input file) follow it, after
/// their length ([`encode_length`]).
pub fn encode_job(job: &JobHeader) -> Vec<u8> {
    use std::os::unix::ffi::OsStrExt;
    let mut out = Vec::with_capacity(64);
    out.extend_from_slice(JOB_MAGIC);
    let name = job.format.as_bytes();
    out.push(name.len().min(255) as u8);
    out.extend_from_slice(&name[..name.len().min(255)]);
    out.extend_from_slice(&job.max_points.to_le_bytes());
    out.extend_from_slice(&job.max_bytes.to_le_bytes());
    for path in [&job.base_dir, &job.input] {
        match path {
            Some(p) => {
                let b = p.as_os_str().as_bytes();
                out.extend_from_slice(&(b.len() as u32).to_le_bytes());
                out.extend_from_slice(b);
            }
            None => out.extend_from_slice(&NO_PATH.to_le_bytes()),
        }
    }
    out
}

/// The length before a model's bytes.
pub fn encode_length(len: usize) -> [u8; 8] {
    (len as u64).to_le_bytes()
}

/// Reads a job header from `r`; `Ok(None)` when `r` ends before the first byte (a spare child
/// whose parent went away without giving it a job).
pub fn read_job(r: &mut impl std::io::Read) -> std::io::Result<Option<JobHeader>> {
    use std::io::{Error, ErrorKind};
    use std::os::unix::ffi::OsStringExt;
    let mut magic = [0u8; 8];
    let mut got = 0;
    while got < magic.len() {
        match r.read(&mut magic[got..])? {
            0 if got == 0 => return Ok(None),
            0 => return Err(ErrorKind::UnexpectedEof.into()),
            n => got += n,
        }
    }
    if &magic != JOB_MAGIC {
        return Err(Error::new(ErrorKind::InvalidData, "not a job"));
    }
    let mut byte = [0u8; 1];
    r.read_exact(&mut byte)?;
    let mut name = vec![0u8; usize::from(byte[0])];
    r.read_exact(&mut name)?;
    let format = String::from_utf8(name).map_err(|e| Error::new(ErrorKind::InvalidData, e))?;
    let mut word = [0u8; 8];
    r.read_exact(&mut word)?;
    let max_points = u64::from_le_bytes(word);
    r.read_exact(&mut word)?;
    let max_bytes = u64::from_le_bytes(word);
    let mut path = || -> std::io::Result<Option<std::path::PathBuf>> {
        let mut len = [0u8; 4];
        r.read_exact(&mut len)?;
        let len = u32::from_le_bytes(len);
        if len == NO_PATH {
            return Ok(None);
        }
        if len > 1 << 16 {
            return Err(Error::new(ErrorKind::InvalidData, "path too long"));
        }
        let mut b = vec![0u8; len as usize];
        r.read_exact(&mut b)?;
        Ok(Some(std::ffi::OsString::from_vec(b).into()))
    };
    let base_dir = path()?;
    let input = path()?;
    Ok(Some(JobHeader {
        format,
        max_points,
        max_bytes,
        base_dir,
        input,
    }))
}

/// Reads a model's length and bytes from `r`.
pub fn read_model(r: &mut impl std::io::Read) -> std::io::Result<Vec<u8>> {
    let mut word = [0u8; 8];
    r.read_exact(&mut word)?;
    let len = u64::from_le_bytes(word);
    // The parent is trusted with the length, and the address-space limit bounds it anyway:
    // one allocation, filled by reads as large as the pipe delivers.
    let len = usize::try_from(len).map_err(|_| std::io::ErrorKind::InvalidData)?;
    let mut bytes = vec![0u8; len];
    r.read_exact(&mut bytes)?;
    Ok(bytes)
}
const TAG_SCENE: u8 = 0;
const TAG_REFUSAL: u8 = 1;

/// Why the child refused a model, as the HTTP API classes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RefusalClass {
    /// The model cannot be read or is invalid (422).
    Invalid = 0,
    /// The model is over a decode limit that its headers showed (413).
    TooLarge = 1,
}

/// What the child sends back.
#[derive(Debug, Clone, PartialEq)]
pub enum Answer {
    Scene(Scene),
    Refused {
        class: RefusalClass,
        message: String,
    },
}

/// An answer that breaks the layout: the child is broken or was subverted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("the decoder's answer is malformed: {0}")]
pub struct WireError(pub &'static str);

/// Encodes a scene.
pub fn encode_scene(scene: &Scene) -> Vec<u8> {
    let n = scene.positions.len();
    let mut out = Vec::with_capacity(64 + n * (12 + 12 + 16 + 12) + scene.triangles.len() * 12);
    out.extend_from_slice(MAGIC);
    out.push(TAG_SCENE);
    for c in scene.origin.to_array() {
        out.extend_from_slice(&c.to_ne_bytes());
    }
    out.extend_from_slice(&(n as u64).to_ne_bytes());
    out.extend_from_slice(&(scene.triangles.len() as u64).to_ne_bytes());
    let flags = u8::from(scene.normals.is_some())
        | u8::from(scene.colors.is_some()) << 1
        | u8::from(scene.viewpoints.is_some()) << 2
        | u8::from(scene.las.is_some()) << 3;
    out.push(flags);
    out.push(match scene.up {
        None => 0,
        Some(UpAxis::Y) => 1,
        Some(UpAxis::Z) => 2,
    });
    // NaN: the input declares no unit.
    out.extend_from_slice(&scene.meters_per_unit.unwrap_or(f64::NAN).to_ne_bytes());
    push_floats(&mut out, bytemuck::cast_slice(&scene.positions));
    if let Some(v) = &scene.normals {
        push_floats(&mut out, bytemuck::cast_slice(v));
    }
    if let Some(v) = &scene.colors {
        push_floats(&mut out, bytemuck::cast_slice(v));
    }
    if let Some(v) = &scene.viewpoints {
        push_floats(&mut out, bytemuck::cast_slice(v));
    }
    out.extend_from_slice(bytemuck::cast_slice(&scene.triangles));
    if let Some(las) = &scene.las {
        encode_las(&mut out, las);
    }
    out
}

/// The strings of a VLR longer than LAS allows are cut (at a character boundary): the child's
/// reader never makes one, and the parent refuses them.
fn push_short_str(out: &mut Vec<u8>, s: &str, max: usize) {
    let mut end = s.len().min(max);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    out.push(end as u8);
    out.extend_from_slice(&s.as_bytes()[..end]);
}

fn encode_las(out: &mut Vec<u8>, las: &LasSource) {
    out.reserve(64 + las.extra_bytes_vlr.len() + las.records.len());
    out.push(las.format);
    out.extend_from_slice(&las.record_len.to_ne_bytes());
    out.extend_from_slice(&las.global_encoding.to_ne_bytes());
    out.extend_from_slice(&las.file_source_id.to_ne_bytes());
    for v in las.scale.iter().chain(&las.offset) {
        out.extend_from_slice(&v.to_ne_bytes());
    }
    out.extend_from_slice(&(las.extra_bytes_vlr.len() as u32).to_ne_bytes());
    out.extend_from_slice(&las.extra_bytes_vlr);
    out.extend_from_slice(&(las.vlrs.len() as u32).to_ne_bytes());
    for v in &las.vlrs {
        push_short_str(out, &v.user_id, VLR_USER_ID);
        out.extend_from_slice(&v.record_id.to_ne_bytes());
        push_short_str(out, &v.description, VLR_DESCRIPTION);
        out.push(u8::from(v.extended));
        out.extend_from_slice(&(v.data.len() as u64).to_ne_bytes());
        out.extend_from_slice(&v.data);
    }
    out.extend_from_slice(&las.records);
}

/// The longest user id and description of a VLR (LAS 1.4 R15).
const VLR_USER_ID: usize = 16;
const VLR_DESCRIPTION: usize = 32;

fn push_floats(out: &mut Vec<u8>, values: &[f32]) {
    out.extend_from_slice(bytemuck::cast_slice(values));
}

/// Encodes a refusal.
pub fn encode_refusal(class: RefusalClass, message: &str) -> Vec<u8> {
    let mut out = Vec::with_capacity(16 + message.len());
    out.extend_from_slice(MAGIC);
    out.push(TAG_REFUSAL);
    out.push(class as u8);
    out.extend_from_slice(&(message.len() as u32).to_ne_bytes());
    out.extend_from_slice(message.as_bytes());
    out
}

/// A cursor over the answer that fails instead of reading past the end.
struct Reader<'a> {
    bytes: &'a [u8],
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], WireError> {
        if n > self.bytes.len() {
            return Err(WireError("it ends early"));
        }
        let (head, rest) = self.bytes.split_at(n);
        self.bytes = rest;
        Ok(head)
    }

    fn u8(&mut self) -> Result<u8, WireError> {
        Ok(self.take(1)?[0])
    }

    fn u16(&mut self) -> Result<u16, WireError> {
        let b = self.take(2)?;
        Ok(u16::from_ne_bytes([b[0], b[1]]))
    }

    /// A string of at most `max` bytes after its length byte.
    fn short_str(&mut self, max: usize) -> Result<String, WireError> {
        let len = usize::from(self.u8()?);
        if len > max {
            return Err(WireError("a VLR string is longer than LAS allows"));
        }
        std::str::from_utf8(self.take(len)?)
            .map(str::to_string)
            .map_err(|_| WireError("a VLR string is not UTF-8"))
    }

    /// `len` bytes, checked against the bytes left (a u64 length from the child).
    fn bytes(&mut self, len: u64) -> Result<Vec<u8>, WireError> {
        let len = usize::try_from(len).map_err(|_| WireError("a length past the address space"))?;
        Ok(self.take(len)?.to_vec())
    }

    fn u32(&mut self) -> Result<u32, WireError> {
        let b = self.take(4)?;
        Ok(u32::from_ne_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self) -> Result<u64, WireError> {
        let mut a = [0u8; 8];
        a.copy_from_slice(self.take(8)?);
        Ok(u64::from_ne_bytes(a))
    }

    fn f64(&mut self) -> Result<f64, WireError> {
        Ok(f64::from_bits(self.u64()?))
    }

    /// `count` values of `T`, checked against the bytes left before anything is allocated,
    /// and copied out (the answer's bytes have no alignment).
    fn array<T: bytemuck::Pod>(&mut self, count: usize) -> Result<Vec<T>, WireError> {
        let len = count
            .checked_mul(std::mem::size_of::<T>())
            .filter(|&len| len <= self.bytes.len())
            .ok_or(WireError("an array is longer than the answer"))?;
        Ok(bytemuck::pod_collect_to_vec(self.take(len)?))
    }
}

/// Decodes and checks an answer.
pub fn decode(bytes: &[u8]) -> Result<Answer, WireError> {
    let mut r = Reader { bytes };
    if r.take(MAGIC.len())? != MAGIC {
        return Err(WireError("no magic"));
    }
    let answer = match r.u8()? {
        TAG_SCENE => Answer::Scene(decode_scene(&mut r)?),
        TAG_REFUSAL => {
            let class = match r.u8()? {
                0 => RefusalClass::Invalid,
                1 => RefusalClass::TooLarge,
                _ => return Err(WireError("unknown refusal class")),
            };
            let len = r.u32()? as usize;
            let message = std::str::from_utf8(r.take(len)?)
                .map_err(|_| WireError("the message is not UTF-8"))?
                .to_string();
            Answer::Refused { class, message }
        }
        _ => return Err(WireError("unknown tag")),
    };
    if !r.bytes.is_empty() {
        return Err(WireError("bytes after the end"));
    }
    Ok(answer)
}

fn decode_scene(r: &mut Reader<'_>) -> Result<Scene, WireError> {
    let origin = DVec3::new(r.f64()?, r.f64()?, r.f64()?);
    let n = usize::try_from(r.u64()?).map_err(|_| WireError("point count"))?;
    let t = usize::try_from(r.u64()?).map_err(|_| WireError("triangle count"))?;
    let flags = r.u8()?;
    let up = match r.u8()? {
        0 => None,
        1 => Some(UpAxis::Y),
        2 => Some(UpAxis::Z),
        _ => return Err(WireError("unknown up axis")),
    };
    let meters_per_unit = match r.f64()? {
        m if m.is_nan() => None,
        m if m.is_finite() && m > 0.0 => Some(m),
        _ => return Err(WireError("metres per unit neither positive nor absent")),
    };
    if !origin.is_finite() || n == 0 || flags > 0b1111 {
        return Err(WireError("bad scene header"));
    }
    let positions: Vec<Vec3> = r.array(n)?;
    if positions.iter().any(|p| !p.is_finite()) {
        return Err(WireError("a position is not finite"));
    }
    let normals = (flags & 1 != 0).then(|| r.array::<Vec3>(n)).transpose()?;
    let colors = (flags & 2 != 0).then(|| r.array::<Vec4>(n)).transpose()?;
    let viewpoints = (flags & 4 != 0).then(|| r.array::<Vec3>(n)).transpose()?;
    let triangles: Vec<[u32; 3]> = r.array(t)?;
    if triangles.iter().flatten().any(|&i| i as usize >= n) {
        return Err(WireError("a triangle index is out of range"));
    }
    let las = (flags & 8 != 0)
        .then(|| decode_las(r, n).map(Box::new))
        .transpose()?;
    if las.is_some() && t > 0 {
        return Err(WireError("a mesh with LAS records"));
    }
    Ok(Scene {
        origin,
        positions,
        normals,
        colors,
        triangles,
        up,
        viewpoints,
        meters_per_unit,
        las,
    })
}

/// The records of a LAS/LAZ input, one per point of the scene's `n`.
fn decode_las(r: &mut Reader<'_>, n: usize) -> Result<LasSource, WireError> {
    let format = r.u8()?;
    let record_len = r.u16()?;
    let base = las_record_len(format).ok_or(WireError("unknown LAS point format"))?;
    if record_len < base {
        return Err(WireError("a LAS record shorter than its format"));
    }
    let global_encoding = r.u16()?;
    let file_source_id = r.u16()?;
    let mut scale = [0.0; 3];
    let mut offset = [0.0; 3];
    for v in scale.iter_mut().chain(&mut offset) {
        *v = r.f64()?;
    }
    if scale.iter().any(|s| !s.is_finite() || *s == 0.0) || offset.iter().any(|o| !o.is_finite()) {
        return Err(WireError("a LAS scale or offset is not finite"));
    }
    let len = r.u32()?;
    let extra_bytes_vlr = r.bytes(u64::from(len))?;
    // The count is not trusted for a capacity: each VLR takes at least 13 bytes, so a count
    // larger than the answer ends in "it ends early".
    let count = r.u32()?;
    let mut vlrs = Vec::new();
    for _ in 0..count {
        let user_id = r.short_str(VLR_USER_ID)?;
        let record_id = r.u16()?;
        let description = r.short_str(VLR_DESCRIPTION)?;
        let extended = match r.u8()? {
            0 => false,
            1 => true,
            _ => return Err(WireError("a VLR's EVLR byte is neither 0 nor 1")),
        };
        let len = r.u64()?;
        let data = r.bytes(len)?;
        if !extended && data.len() > usize::from(u16::MAX) {
            return Err(WireError("a VLR longer than 65535 bytes"));
        }
        vlrs.push(LasVlr {
            user_id,
            record_id,
            description,
            extended,
            data,
        });
    }
    let len = n
        .checked_mul(usize::from(record_len))
        .ok_or(WireError("the LAS records are longer than the answer"))?;
    let records = r.bytes(len as u64)?;
    Ok(LasSource {
        format,
        record_len,
        scale,
        offset,
        global_encoding,
        file_source_id,
        extra_bytes_vlr,
        vlrs,
        records,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> Scene {
        Scene {
            origin: DVec3::new(1e6, -2.5, 3.0),
            positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y],
            normals: Some(vec![Vec3::Z; 3]),
            colors: Some(vec![Vec4::new(0.1, 0.2, 0.3, 1.0); 3]),
            triangles: vec![[0, 1, 2]],
            up: Some(UpAxis::Z),
            viewpoints: None,
            meters_per_unit: Some(0.01),
            las: None,
        }
    }

    /// A point cloud with LAS records: format 1 (28 bytes) and 2 extra bytes each.
    fn las_scene() -> Scene {
        let mut s = scene();
        s.triangles.clear();
        s.normals = None;
        s.las = Some(Box::new(LasSource {
            format: 1,
            record_len: 30,
            scale: [0.001, 0.001, 0.01],
            offset: [1e6, 2e6, 0.0],
            global_encoding: 1,
            file_source_id: 7,
            extra_bytes_vlr: vec![5; 192],
            vlrs: vec![
                LasVlr {
                    user_id: "LASF_Projection".into(),
                    record_id: 2112,
                    description: "OGC WKT".into(),
                    extended: false,
                    data: b"PROJCS[...]".to_vec(),
                },
                LasVlr {
                    user_id: "aobake".into(),
                    record_id: 1,
                    description: String::new(),
                    extended: true,
                    data: vec![9; 70_000],
                },
            ],
            records: (0..90u8).collect(),
        }));
        s
    }

    #[test]
    fn a_scene_and_a_refusal_round_trip() {
        let s = scene();
        assert_eq!(decode(&encode_scene(&s)), Ok(Answer::Scene(s)));
        let unitless = Scene {
            meters_per_unit: None,
            ..scene()
        };
        assert_eq!(
            decode(&encode_scene(&unitless)),
            Ok(Answer::Scene(unitless))
        );
        let r = encode_refusal(RefusalClass::TooLarge, "too many points");
        assert_eq!(
            decode(&r),
            Ok(Answer::Refused {
                class: RefusalClass::TooLarge,
                message: "too many points".into()
            })
        );
    }

    #[test]
    fn las_records_round_trip_and_every_truncation_is_refused() {
        let s = las_scene();
        let bytes = encode_scene(&s);
        assert_eq!(decode(&bytes), Ok(Answer::Scene(s)));
        for len in 0..bytes.len() {
            assert!(decode(&bytes[..len]).is_err(), "accepted {len} bytes");
        }
    }

    /// A child that lies about a length gets an error, never an allocation for the length:
    /// each one is checked against the bytes that follow it.
    #[test]
    fn a_lying_child_cannot_make_the_parent_allocate_for_las_lengths() {
        let s = las_scene();
        let bytes = encode_scene(&s);
        // The LAS block starts after the scene's header (8 + 1 + 24 + 16 + 2 + 8), the
        // positions (3 x 12) and colours (3 x 16).
        let las = 8 + 1 + 24 + 16 + 2 + 8 + 36 + 48;
        assert_eq!(bytes[las], 1, "the point format");
        let extra_len = las + 1 + 2 + 2 + 2 + 48;
        let vlr_count = extra_len + 4 + 192;
        let first_vlr_data = vlr_count + 4 + 1 + 15 + 2 + 1 + 7 + 1;
        let lies: [(usize, &[u8], &str); 6] = [
            (extra_len, &u32::MAX.to_ne_bytes(), "EXTRA_BYTES length"),
            (vlr_count, &u32::MAX.to_ne_bytes(), "VLR count"),
            (first_vlr_data, &u64::MAX.to_ne_bytes(), "VLR data length"),
            (
                first_vlr_data,
                &(1u64 << 40).to_ne_bytes(),
                "VLR data length",
            ),
            (las + 1, &u16::MAX.to_ne_bytes(), "record length"),
            (
                las + 1,
                &20u16.to_ne_bytes(),
                "record length below the format's",
            ),
        ];
        for (at, value, what) in lies {
            let mut b = bytes.clone();
            b[at..at + value.len()].copy_from_slice(value);
            assert!(decode(&b).is_err(), "accepted a lying {what}");
        }
        // An unknown format, a zero scale, LAS records on a mesh.
        let mut b = bytes.clone();
        b[las] = 11;
        assert_eq!(decode(&b), Err(WireError("unknown LAS point format")));
        let mut b = bytes.clone();
        b[las + 7..las + 15].copy_from_slice(&0.0f64.to_ne_bytes());
        assert!(decode(&b).is_err());
        let mut m = las_scene();
        m.triangles = vec![[0, 1, 2]];
        assert_eq!(
            decode(&encode_scene(&m)),
            Err(WireError("a mesh with LAS records"))
        );
        // One record too few for the points.
        let mut short = las_scene();
        if let Some(l) = &mut short.las {
            l.records.truncate(60);
        }
        assert!(decode(&encode_scene(&short)).is_err());
    }

    #[test]
    fn a_job_round_trips_and_an_empty_stdin_is_no_job() {
        let job = JobHeader {
            format: "ply".into(),
            max_points: 7,
            max_bytes: 1 << 40,
            base_dir: Some("/tmp/some dir".into()),
            input: None,
        };
        let mut bytes = encode_job(&job);
        bytes.extend_from_slice(&encode_length(3));
        bytes.extend_from_slice(b"abc");
        let mut r = bytes.as_slice();
        assert_eq!(read_job(&mut r).unwrap(), Some(job));
        assert_eq!(read_model(&mut r).unwrap(), b"abc");
        assert_eq!(read_job(&mut &b""[..]).unwrap(), None);
        assert!(read_job(&mut &b"AOJOB0"[..]).is_err());
    }

    #[test]
    fn every_truncation_and_a_trailing_byte_are_refused() {
        let bytes = encode_scene(&scene());
        for len in 0..bytes.len() {
            assert!(decode(&bytes[..len]).is_err(), "accepted {len} bytes");
        }
        let mut long = bytes.clone();
        long.push(0);
        assert!(decode(&long).is_err());
    }

    #[test]
    fn a_lying_child_cannot_smuggle_bad_geometry() {
        let mut s = scene();
        s.triangles = vec![[0, 1, 3]];
        assert_eq!(
            decode(&encode_scene(&s)),
            Err(WireError("a triangle index is out of range"))
        );
        let mut s = scene();
        s.positions[1].x = f32::NAN;
        assert!(decode(&encode_scene(&s)).is_err());
        // A count that promises more than the bytes hold is refused before any allocation.
        let mut bytes = encode_scene(&scene());
        bytes[8 + 1 + 24..8 + 1 + 32].copy_from_slice(&u64::MAX.to_ne_bytes());
        assert!(decode(&bytes).is_err());
    }
}
