//! LAS and LAZ point clouds (ASPRS LAS 1.0 to 1.4; LAZ through the `las` crate's `laz`
//! feature), told apart by the header's point format, not by the extension.
//!
//! Coordinates are georeferenced: the crate applies each record's scale and offset in f64, and
//! [`Scene::from_world`] recentres them in f64 before anything becomes f32, so the offset lands
//! in the output's node translation (glTF) or `xformOp:translate` (USD) and a point at 1e6 m
//! keeps its sub-millimetre position. RGB (point formats 2, 3, 5, 7, 8, 10) becomes the colour:
//! LAS colours are 16-bit sRGB; a file whose every channel is at most 255 was written with
//! 8-bit values (a common writer habit) and is scaled by 255 instead.
//!
//! Hostile input: the header's point count is checked against the bytes present (uncompressed
//! records have a fixed length), and points are read in batches, so a header that lies about
//! its count gives an error naming both counts, never an allocation for the claimed count.
//! Before the `las` and `laz` crates see the bytes, [`prescan`] reads the fixed header fields
//! itself and checks what those crates would allocate from unchecked: the LAZ chunk table's
//! entry count (the `laz` crate reserves 16 bytes per claimed chunk, 64 GiB for 2^32-1) and the
//! first EVLR's 64-bit length (the `las` crate resizes a buffer to it). Both are bounded by the
//! file's size, and the declared point count by the caller's [`DecodeLimits`].

use std::io::Cursor;

use glam::{DVec3, Vec4};

use super::stream::{PointChunk, PointStream};
use super::{DecodeLimits, IoError, BYTES_PER_DECODED_POINT};
use crate::scene::{srgb_to_linear, LasSource, LasVlr, Scene, SceneError, UpAxis};

/// Points decoded per batch: bounds what one read allocates whatever the header claims.
const BATCH: u64 = 1 << 16;
/// A LAZ point takes at least this many compressed bits... in practice far more; the bound
/// only keeps a forged count from promising more points than any real file of that size holds.
const MAX_LAZ_POINTS_PER_BYTE: u64 = 64;

#[derive(Debug, thiserror::Error)]
pub enum LasError {
    #[error("invalid LAS/LAZ: {0}")]
    Read(String),
    #[error(
        "invalid LAS: the header declares {declared} points of {record} bytes, but the file \
         holds {available} bytes of point data (room for {fits})"
    )]
    CountMismatch {
        declared: u64,
        record: u64,
        available: u64,
        fits: u64,
    },
    #[error(
        "invalid LAS/LAZ: the header declares {declared} points, but the data ends after {read}"
    )]
    Truncated { declared: u64, read: u64 },
    #[error("invalid LAZ: the header declares {declared} points, more than {limit} could fit in {bytes} bytes")]
    ImplausibleCount {
        declared: u64,
        limit: u64,
        bytes: u64,
    },
    #[error(
        "invalid LAZ: the chunk table declares {chunks} chunks, more than the {bytes} bytes of \
         compressed point data can hold (every chunk takes at least one byte)"
    )]
    ImplausibleChunks { chunks: u64, bytes: u64 },
    #[error("invalid LAS/LAZ: {what} at byte {at} lies outside the {len}-byte file")]
    OutOfFile {
        what: &'static str,
        at: u64,
        len: u64,
    },
    #[error(
        "invalid LAS: EVLR {index} declares {declared} bytes of data, but only {available} \
         follow it in the file"
    )]
    ImplausibleEvlr {
        index: u32,
        declared: u64,
        available: u64,
    },
    #[error(
        "invalid LAS: the header declares {declared} points of {record} bytes after byte \
         {offset}, past any 64-bit file size"
    )]
    CountOverflow {
        declared: u64,
        record: u64,
        offset: u64,
    },
    #[error("invalid LAS/LAZ: the {what} crate failed on this file ({message})")]
    CratePanic { what: &'static str, message: String },
    #[error(transparent)]
    Scene(#[from] SceneError),
}

fn read_err(e: impl std::fmt::Display) -> LasError {
    LasError::Read(e.to_string())
}

fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// A LAS file's bytes at given offsets: the file held in memory, or one open on disk (an
/// out-of-core bake streams it), so that [`prescan`] reads only the fields it checks.
trait At {
    fn len(&self) -> u64;
    /// The `n` bytes at `at`, or `None` where they run past the end.
    fn bytes(&self, at: u64, n: usize) -> Option<Vec<u8>>;
}

/// A file held in memory.
struct InMemory<'b>(&'b [u8]);

impl At for InMemory<'_> {
    fn len(&self) -> u64 {
        self.0.len() as u64
    }

    fn bytes(&self, at: u64, n: usize) -> Option<Vec<u8>> {
        let at = usize::try_from(at).ok()?;
        self.0.get(at..at.checked_add(n)?).map(<[u8]>::to_vec)
    }
}

/// A file and its length.
struct OnDisk<'f>(&'f std::fs::File, u64);

impl At for OnDisk<'_> {
    fn len(&self) -> u64 {
        self.1
    }

    fn bytes(&self, at: u64, n: usize) -> Option<Vec<u8>> {
        use std::os::unix::fs::FileExt;
        if at.checked_add(n as u64)? > self.1 {
            return None;
        }
        let mut b = vec![0u8; n];
        self.0.read_exact_at(&mut b, at).ok()?;
        Some(b)
    }
}

/// The 8 bytes at `at` as a little-endian u64, or `None` past the end.
fn u64_at(src: &dyn At, at: u64) -> Option<u64> {
    let b = src.bytes(at, 8)?;
    let mut a = [0u8; 8];
    a.copy_from_slice(&b);
    Some(u64::from_le_bytes(a))
}

/// What [`prescan`] read from the fixed header fields.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Prescan {
    /// The point count the `las` crate will use (LAS 1.4's 64-bit count, else the legacy one).
    pub declared: u64,
    pub compressed: bool,
    /// Bytes per point record, as the header declares it.
    pub record: u64,
}

/// laszip's VLR: user id "laszip encoded", record id 22204.
const LASZIP_USER_ID: &[u8] = b"laszip encoded";
const LASZIP_RECORD_ID: u16 = 22204;
/// laszip's compressor field: 1 is point-wise (one chunk, no chunk table).
const LASZIP_POINTWISE: u16 = 1;

/// Reads the header's fixed fields (and, for LAZ, the laszip VLR and the chunk table's entry
/// count) without the `las`/`laz` crates, and refuses what they would allocate unchecked: a
/// chunk table claiming more chunks than the compressed data has bytes, or a first EVLR longer
/// than the rest of the file. Field offsets are those of the LAS 1.0-1.4 specifications.
pub fn prescan(bytes: &[u8]) -> Result<Prescan, LasError> {
    prescan_at(&InMemory(bytes))
}

/// [`prescan`] of a file on disk: only the fields it checks are read.
pub fn prescan_file(file: &std::fs::File) -> Result<Prescan, LasError> {
    let len = file.metadata().map_err(read_err)?.len();
    prescan_at(&OnDisk(file, len))
}

fn prescan_at(src: &dyn At) -> Result<Prescan, LasError> {
    let len = src.len();
    let bytes = &src.bytes(0, len.min(375) as usize).unwrap_or_default();
    if bytes.len() < 227 || &bytes[..4] != b"LASF" {
        return Err(LasError::Read(
            "not a LAS file (no LASF signature and 227-byte header)".into(),
        ));
    }
    let minor = bytes[25];
    let header_size = u64::from(u16_at(bytes, 94));
    let offset = u64::from(u32_at(bytes, 96));
    let vlr_count = u32_at(bytes, 100);
    let compressed = bytes[104] & 0x80 != 0;
    let legacy = u64::from(u32_at(bytes, 107));
    // LAS 1.4 (a 375-byte header): the first EVLR at 235, their count at 243, the 64-bit point
    // count at 247.
    // The `las` crate reads these fields for any minor version of 4 or more, whatever the
    // header size field says (a fuzz input with a header size of 0 had an EVLR of 30 GB).
    let v14 = minor >= 4 && bytes.len() >= 375;
    let declared = if v14 {
        u64_at(&InMemory(bytes), 247).unwrap_or(legacy)
    } else {
        legacy
    };
    // The `las` crate computes the end of the points as offset + count x record length in
    // u64, unchecked (`raw::Header::offset_to_end_of_points`): an overflow is a panic under
    // overflow checks and a wrapped size without. The 64-bit count is the one that can.
    let record = u64::from(u16_at(bytes, 105));
    let large = if v14 {
        u64_at(&InMemory(bytes), 247).unwrap_or(0)
    } else {
        0
    };
    for count in [declared, large] {
        if count
            .checked_mul(record)
            .and_then(|b| b.checked_add(offset))
            .is_none()
        {
            return Err(LasError::CountOverflow {
                declared: count,
                record,
                offset,
            });
        }
    }
    if v14 {
        let start = u64_at(&InMemory(bytes), 235).unwrap_or(0);
        let count = u32_at(bytes, 243);
        // Every EVLR, not only the first: the crate reads them all, each with a buffer resized
        // to its declared length. Each takes at least 60 bytes, so the walk ends at the file's
        // end whatever the count says.
        let mut start = start;
        for i in 0..if start > 0 { count } else { 0 } {
            // An EVLR header is 60 bytes; its data length is the u64 at +20.
            let declared = u64_at(src, start.saturating_add(20)).ok_or(LasError::OutOfFile {
                what: if i == 0 { "the first EVLR" } else { "an EVLR" },
                at: start,
                len,
            })?;
            let available = len.saturating_sub(start.saturating_add(60));
            if declared > available {
                return Err(LasError::ImplausibleEvlr {
                    index: i,
                    declared,
                    available,
                });
            }
            start = start + 60 + declared;
        }
    }
    if compressed {
        check_chunk_table(src, header_size, vlr_count, offset)?;
    }
    Ok(Prescan {
        declared,
        compressed,
        record,
    })
}

/// Finds the laszip VLR and checks the chunk table's entry count against the bytes between
/// the point data's start and the table, the way the `laz` crate locates the table: the i64 at
/// the start of the point data, or the file's last 8 bytes when that one was never updated.
fn check_chunk_table(
    src: &dyn At,
    header_size: u64,
    vlr_count: u32,
    offset: u64,
) -> Result<(), LasError> {
    let len = src.len();
    let mut at = header_size;
    let mut laszip = None;
    for _ in 0..vlr_count {
        // A VLR header is 54 bytes: reserved, user id [16], record id at +18, length at +20.
        let Some(h) = src.bytes(at, 54) else {
            return Err(LasError::OutOfFile {
                what: "a VLR",
                at,
                len,
            });
        };
        let data_len = u64::from(u16_at(&h, 20));
        if h[2..18].starts_with(LASZIP_USER_ID) && u16_at(&h, 18) == LASZIP_RECORD_ID {
            laszip = Some((at + 54, data_len));
            break;
        }
        at += 54 + data_len;
    }
    let Some((vlr, vlr_len)) = laszip else {
        return Err(LasError::Read(
            "a compressed point format without a laszip VLR".into(),
        ));
    };
    // The compressor is the first u16 of the VLR's data.
    let Some(data) = src.bytes(vlr, 2) else {
        return Err(LasError::OutOfFile {
            what: "the laszip VLR",
            at: vlr,
            len,
        });
    };
    if vlr_len < 2 || u16_at(&data, 0) == LASZIP_POINTWISE {
        return Ok(()); // one chunk: the crate reads no table
    }
    let mut table = u64_at(src, offset).ok_or(LasError::OutOfFile {
        what: "the chunk table offset",
        at: offset,
        len,
    })?;
    if table as i64 <= offset as i64 {
        table = u64_at(src, len.saturating_sub(8)).unwrap_or(0);
        if table as i64 <= offset as i64 {
            return Ok(()); // no table: the crate reports it missing
        }
    }
    // The table: a u32 version, then the u32 chunk count.
    let chunks = u64_at(src, table).ok_or(LasError::OutOfFile {
        what: "the chunk table",
        at: table,
        len,
    })? >> 32;
    let data = table.saturating_sub(offset + 8);
    if chunks > data {
        return Err(LasError::ImplausibleChunks {
            chunks,
            bytes: data,
        });
    }
    Ok(())
}

/// Reads a LAS or LAZ file held in memory, with no decode limits.
pub fn read(bytes: &[u8]) -> Result<Scene, IoError> {
    read_limited(bytes, &DecodeLimits::UNLIMITED)
}

/// Reads a LAS or LAZ file held in memory: the header is checked by [`prescan`] and its point
/// count against `limits` before the `las` crate allocates anything.
pub fn read_limited(bytes: &[u8], limits: &DecodeLimits) -> Result<Scene, IoError> {
    let pre = prescan(bytes)?;
    let what = if pre.compressed { "LAZ" } else { "LAS" };
    limits.check_points(&format!("the {what} header"), pre.declared)?;
    // Each point costs its decoded form and its record, kept for a LAS/LAZ output.
    limits.check_bytes(
        &format!("the {} points the {what} header declares", pre.declared),
        pre.declared
            .saturating_mul(BYTES_PER_DECODED_POINT.saturating_add(pre.record)),
    )?;
    Ok(guarded(|| decode(bytes))?)
}

/// Runs `f`, turning a panic inside the `las` or `laz` crate into an error. The `laz` crate
/// panics on chunk sizes that run past its buffer (`byteslice.rs`, "mid > len") while points
/// are read, which nothing short of decoding the chunk table and every chunk could foresee.
fn guarded<T>(f: impl FnOnce() -> Result<T, LasError>) -> Result<T, LasError> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(panic) => {
            let message = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a panic".into());
            Err(LasError::CratePanic {
                what: "las/laz",
                message,
            })
        }
    }
}

fn decode(bytes: &[u8]) -> Result<Scene, LasError> {
    let mut reader = las::Reader::new(Cursor::new(bytes.to_vec())).map_err(read_err)?;
    let header = reader.header().clone();
    let declared = header.number_of_points();
    let format = header.point_format();
    let record = u64::from(format.len());
    let total = bytes.len() as u64;
    if format.is_compressed {
        let limit = total.saturating_mul(MAX_LAZ_POINTS_PER_BYTE);
        if declared > limit {
            return Err(LasError::ImplausibleCount {
                declared,
                limit,
                bytes: total,
            });
        }
    } else {
        // Offset to point data: bytes 96..100 of every LAS header version.
        let offset = u64::from(u32::from_le_bytes([
            bytes[96], bytes[97], bytes[98], bytes[99],
        ]));
        let available = total.saturating_sub(offset);
        let fits = available.checked_div(record).unwrap_or(0);
        if declared > fits {
            return Err(LasError::CountMismatch {
                declared,
                record,
                available,
                fits,
            });
        }
    }
    let has_color = format.has_color;
    // Capacity from what the bytes can hold, not from the header alone.
    let capacity = usize::try_from(declared.min(total)).unwrap_or(0);
    let mut world: Vec<DVec3> = Vec::with_capacity(capacity);
    let mut rgb: Vec<[u16; 3]> = if has_color {
        Vec::with_capacity(capacity)
    } else {
        Vec::new()
    };
    // The records as the file holds them, for a LAS/LAZ output (`LasSource`): grown as the
    // batches come, from what the bytes can hold, so a LAZ header's count promises nothing.
    let record_len = usize::from(format.len());
    let mut records: Vec<u8> =
        Vec::with_capacity(capacity.saturating_mul(record_len).min(bytes.len()));
    let mut batch = las::PointDataBuilder::new().for_header(&header).build();
    let mut read = 0u64;
    while read < declared {
        let want = BATCH.min(declared - read);
        let got = match reader.fill_points(want, &mut batch) {
            Ok(n) => n,
            Err(_) => return Err(LasError::Truncated { declared, read }),
        };
        if got == 0 {
            return Err(LasError::Truncated { declared, read });
        }
        records.extend_from_slice(batch.raw_bytes());
        for p in batch.points() {
            let p = p.map_err(read_err)?;
            world.push(DVec3::new(p.x, p.y, p.z));
            if has_color {
                let c = p.color.unwrap_or(las::Color {
                    red: u16::MAX,
                    green: u16::MAX,
                    blue: u16::MAX,
                });
                rgb.push([c.red, c.green, c.blue]);
            }
        }
        read += got;
    }
    let colors = has_color.then(|| {
        let eight_bit = rgb.iter().all(|c| c.iter().all(|&v| v <= 255));
        let scale = if eight_bit { 255.0 } else { 65535.0 };
        rgb.iter()
            .map(|c| {
                let ch = |v: u16| srgb_to_linear((f64::from(v) / scale) as f32);
                Vec4::new(ch(c[0]), ch(c[1]), ch(c[2]), 1.0)
            })
            .collect()
    });
    let mut scene = Scene::from_world(world, None, colors, Vec::new())?;
    // Geospatial coordinates are Z up (SPEC section 8): the ground effect's floor lies under
    // the lowest Z unless `--up` says otherwise.
    scene.up = Some(UpAxis::Z);
    // Their coordinates are metres (projected CRSs in feet are the rare exception, which
    // `--radius` covers): the default radius of a scan is capped in metres.
    scene.meters_per_unit = Some(1.0);
    scene.las = Some(Box::new(source(bytes, &header, records)?));
    Ok(scene)
}

/// laszip's and COPC's records describe the input's compressed layout (its chunks, its
/// octree), which a written file does not keep; the EXTRA_BYTES VLR is kept on its own.
fn kept_vlr(v: &las::Vlr) -> bool {
    let id = v.user_id.as_str();
    !(id == "laszip encoded" || id == "copc" || (id == EXTRA_BYTES_USER_ID && v.record_id == 4))
}

/// The EXTRA_BYTES VLR: user id "LASF_Spec", record id 4 (LAS 1.4 R15).
pub const EXTRA_BYTES_USER_ID: &str = "LASF_Spec";
pub const EXTRA_BYTES_RECORD_ID: u16 = 4;

/// What a LAS/LAZ output needs of the input: its records and the header fields that give them
/// their meaning.
fn source(bytes: &[u8], header: &las::Header, records: Vec<u8>) -> Result<LasSource, LasError> {
    let mut format = *header.point_format();
    format.is_compressed = false;
    let number = format.to_u8().map_err(read_err)?;
    let t = header.transforms();
    let extra_bytes_vlr = header
        .vlrs()
        .iter()
        .chain(header.evlrs())
        .find(|v| v.user_id == EXTRA_BYTES_USER_ID && v.record_id == EXTRA_BYTES_RECORD_ID)
        .map(|v| v.data.clone())
        .unwrap_or_default();
    let mut vlrs = Vec::new();
    for (extended, list) in [(false, header.vlrs()), (true, header.evlrs())] {
        for v in list.iter().filter(|v| kept_vlr(v)) {
            vlrs.push(LasVlr {
                user_id: v.user_id.clone(),
                record_id: v.record_id,
                description: v.description.clone(),
                extended,
                data: v.data.clone(),
            });
        }
    }
    Ok(LasSource {
        format: number,
        record_len: format.len(),
        scale: [t.x.scale, t.y.scale, t.z.scale],
        offset: [t.x.offset, t.y.offset, t.z.offset],
        // Bytes 4..8 of every LAS header: file source id, global encoding.
        file_source_id: u16_at(bytes, 4),
        global_encoding: u16_at(bytes, 6),
        extra_bytes_vlr,
        vlrs,
        records,
    })
}

/// A LAS or LAZ file read from disk in batches ([`PointStream`]): what an out-of-core bake
/// streams. The header is checked by [`prescan_file`] and the point count against the file as
/// [`read_limited`] checks them, and the crates run under [`guarded`]. Each point is what the
/// in-memory reader gives it; the colours come from the second pass on, since whether a file's
/// colours are 8-bit is known only once every point has been read.
pub struct LasPoints {
    reader: las::Reader,
    declared: u64,
    read: u64,
    batch: las::PointData,
    has_color: bool,
    /// The largest colour channel of the points read so far, while the first pass runs.
    largest_channel: u16,
    /// The colours' scale, once a whole pass has been read.
    scale: Option<f64>,
}

impl LasPoints {
    pub fn open(path: &std::path::Path) -> Result<LasPoints, IoError> {
        let file = std::fs::File::open(path).map_err(|source| IoError::File {
            path: path.display().to_string(),
            source,
        })?;
        let pre = prescan_file(&file)?;
        let len = file.metadata().map_err(read_err)?.len();
        if pre.compressed {
            let limit = len.saturating_mul(MAX_LAZ_POINTS_PER_BYTE);
            if pre.declared > limit {
                return Err(LasError::ImplausibleCount {
                    declared: pre.declared,
                    limit,
                    bytes: len,
                }
                .into());
            }
        } else {
            let head = OnDisk(&file, len).bytes(96, 4).unwrap_or_default();
            let offset = head.get(..4).map_or(0, |_| u64::from(u32_at(&head, 0)));
            let available = len.saturating_sub(offset);
            let fits = available.checked_div(pre.record).unwrap_or(0);
            if pre.declared > fits {
                return Err(LasError::CountMismatch {
                    declared: pre.declared,
                    record: pre.record,
                    available,
                    fits,
                }
                .into());
            }
        }
        let reader = guarded(|| las::Reader::from_path(path).map_err(read_err))?;
        let header = reader.header().clone();
        if header.number_of_points() != pre.declared {
            return Err(LasError::Read(format!(
                "the header's point counts disagree ({} and {})",
                header.number_of_points(),
                pre.declared
            ))
            .into());
        }
        Ok(LasPoints {
            declared: pre.declared,
            read: 0,
            batch: las::PointDataBuilder::new().for_header(&header).build(),
            has_color: header.point_format().has_color,
            largest_channel: 0,
            scale: None,
            reader,
        })
    }

    /// Up to `want` more points, a batch at a time.
    fn read_points(&mut self, want: u64, chunk: &mut PointChunk) -> Result<(), LasError> {
        let mut left = want;
        while left > 0 {
            let (reader, batch) = (&mut self.reader, &mut self.batch);
            let n = BATCH.min(left);
            let got =
                guarded(|| reader.fill_points(n, batch).map_err(read_err)).map_err(
                    |e| match e {
                        LasError::CratePanic { .. } => e,
                        _ => LasError::Truncated {
                            declared: self.declared,
                            read: self.read,
                        },
                    },
                )?;
            if got == 0 {
                return Err(LasError::Truncated {
                    declared: self.declared,
                    read: self.read,
                });
            }
            for p in self.batch.points() {
                let p = p.map_err(read_err)?;
                chunk.positions.push(DVec3::new(p.x, p.y, p.z));
                if self.has_color {
                    let c = p.color.unwrap_or(las::Color {
                        red: u16::MAX,
                        green: u16::MAX,
                        blue: u16::MAX,
                    });
                    let rgb = [c.red, c.green, c.blue];
                    self.largest_channel = rgb.into_iter().fold(self.largest_channel, u16::max);
                    if let (Some(scale), Some(colors)) = (self.scale, chunk.colors.as_mut()) {
                        let ch = |v: u16| srgb_to_linear((f64::from(v) / scale) as f32);
                        colors.push(Vec4::new(ch(rgb[0]), ch(rgb[1]), ch(rgb[2]), 1.0));
                    }
                }
            }
            self.read += got;
            left = left.saturating_sub(got);
        }
        Ok(())
    }
}

impl PointStream for LasPoints {
    fn count_hint(&self) -> u64 {
        self.declared
    }

    fn has_normals(&self) -> bool {
        false
    }

    fn rewind(&mut self) -> Result<(), IoError> {
        if self.read == self.declared && self.scale.is_none() {
            // As the in-memory reader: 8-bit values when every channel is at most 255.
            self.scale = Some(if self.largest_channel <= 255 {
                255.0
            } else {
                65535.0
            });
        }
        let reader = &mut self.reader;
        guarded(|| reader.seek(0).map_err(read_err))?;
        self.read = 0;
        Ok(())
    }

    fn next_chunk(&mut self, max: usize) -> Result<Option<PointChunk>, IoError> {
        let want = (max as u64).min(self.declared.saturating_sub(self.read));
        if want == 0 {
            return Ok(None);
        }
        let mut chunk = PointChunk {
            colors: (self.has_color && self.scale.is_some()).then(Vec::new),
            ..PointChunk::default()
        };
        self.read_points(want, &mut chunk)?;
        Ok(Some(chunk))
    }

    fn up(&self) -> Option<UpAxis> {
        Some(UpAxis::Z)
    }

    fn meters_per_unit(&self) -> Option<f64> {
        Some(1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn las_bytes(points: &[(f64, f64, f64)], color: bool) -> Vec<u8> {
        let mut builder = las::Builder::from((1, 2));
        builder.point_format = las::point::Format::new(if color { 2 } else { 0 }).unwrap();
        builder.transforms = las::Vector {
            x: las::Transform {
                scale: 0.0001,
                offset: 1.0e6,
            },
            y: las::Transform {
                scale: 0.0001,
                offset: 2.0e6,
            },
            z: las::Transform {
                scale: 0.0001,
                offset: 0.0,
            },
        };
        let header = builder.into_header().unwrap();
        let mut w = las::Writer::new(Cursor::new(Vec::new()), header).unwrap();
        for &(x, y, z) in points {
            let mut p = las::Point {
                x,
                y,
                z,
                ..Default::default()
            };
            if color {
                p.color = Some(las::Color::new(65535, 0, 32768));
            }
            w.write_point(p).unwrap();
        }
        w.into_inner().unwrap().into_inner()
    }

    #[test]
    fn georeferenced_points_keep_their_tenth_of_a_millimetre() {
        let pts = [
            (1.0e6 + 0.1234, 2.0e6 + 5.0, 12.5),
            (1.0e6 + 0.1235, 2.0e6 + 5.0, 12.5),
            (1.0e6 + 3.0, 2.0e6 - 1.0, 10.0),
        ];
        let s = read(&las_bytes(&pts, true)).unwrap();
        for (i, &(x, y, z)) in pts.iter().enumerate() {
            let w = s.origin + s.positions[i].as_dvec3();
            assert!((w - DVec3::new(x, y, z)).length() < 2e-5, "{i}: {w}");
        }
        let c = s.colors.unwrap();
        assert!((c[0].x - 1.0).abs() < 1e-6 && c[0].y == 0.0);
    }

    #[test]
    fn a_lying_point_count_is_an_error() {
        let mut b = las_bytes(&[(1.0e6, 2.0e6, 0.0), (1.0e6, 2.0e6, 1.0)], false);
        // LAS 1.2 legacy point count at byte 107.
        b[107..111].copy_from_slice(&1_000_000_000u32.to_le_bytes());
        let e = read(&b).unwrap_err().to_string();
        assert!(e.contains("1000000000"), "{e}");
        // Fewer bytes than two records: truncated.
        let b = las_bytes(&[(1.0e6, 2.0e6, 0.0), (1.0e6, 2.0e6, 1.0)], false);
        assert!(read(&b[..b.len() - 5]).is_err());
        assert!(read(b"LASF").is_err());
        assert!(read(&[0u8; 400]).is_err());
    }

    #[test]
    fn an_evlr_longer_than_the_file_is_refused_before_the_crate_reads_it() {
        let mut builder = las::Builder::from((1, 4));
        builder.evlrs.push(las::Vlr {
            user_id: "aobake".into(),
            record_id: 1,
            description: "test".into(),
            data: vec![7; 100],
        });
        let header = builder.into_header().unwrap();
        let mut w = las::Writer::new(Cursor::new(Vec::new()), header).unwrap();
        w.write_point(las::Point::default()).unwrap();
        let mut b = w.into_inner().unwrap().into_inner();
        assert!(read(&b).is_ok());
        let start = usize::try_from(u64_at(&InMemory(&b), 235).unwrap()).unwrap();
        b[start + 20..start + 28].copy_from_slice(&(1u64 << 40).to_le_bytes());
        let e = read(&b).unwrap_err();
        assert!(
            matches!(
                e,
                IoError::Las(LasError::ImplausibleEvlr {
                    index: 0,
                    declared: 1_099_511_627_776,
                    available: 100
                })
            ),
            "{e:?}"
        );
    }

    #[test]
    fn the_header_point_count_is_checked_against_the_limits() {
        let b = las_bytes(&[(1.0e6, 2.0e6, 0.0), (1.0e6, 2.0e6, 1.0)], false);
        let limits = DecodeLimits {
            max_points: 1,
            ..DecodeLimits::default()
        };
        let e = read_limited(&b, &limits).unwrap_err().to_string();
        assert_eq!(
            e,
            "the LAS header declares 2 points, more than the limit of 1"
        );
        assert!(read_limited(&b, &DecodeLimits::default()).is_ok());
    }
}
