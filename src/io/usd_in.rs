//! USD input (`.usda`, `.usdc`, `.usdz`, `.usd`) through the pure-Rust `openusd` crate.
//!
//! What is read: the root layer's `def` prims of type `Mesh` and `Points` (inactive prims, and
//! everything under a `class` or `over` prim, are skipped), each with the world transform of
//! its `xformOp`s composed down the hierarchy (`translate`, `scale`, `rotateX/Y/Z`, the six
//! `rotateXYZ`-style orders, `orient`, `transform`, `!invert!` ops, `!resetXformStack!`).
//! Meshes: `points`, `faceVertexCounts` and `faceVertexIndices`, polygons fan-triangulated.
//! Points: `points`, `normals` (transformed by the inverse transpose) and
//! `primvars:displayColor` (vertex or varying interpolation, or a constant colour; indexed
//! primvars expanded). An attribute with only time samples takes its earliest sample. The
//! stage's `upAxis` becomes [`Scene::up`]. Composition arcs (sublayers, references, payloads,
//! variants) are not followed: a file that needs them to show geometry reads as the geometry
//! its root layer defines itself (an error when that is none).
//!
//! A scene holds either a mesh or a point cloud: meshes are merged into one mesh, point prims
//! into one cloud; a stage with both is an error that says so.
//!
//! Hostile input: a `.usdz` is opened with our own checks first (a zip whose root layer's
//! declared size exceeds [`MAX_LAYER_BYTES`], the decode budget or the ratio bound, a
//! compression method other than stored or deflate, or that is not a zip at all, is an error
//! before anything is inflated, and inflation stops one byte past the declared size, so a
//! lying size is caught). USD text is pre-scanned for its bracket nesting before the parser
//! sees it: the `openusd` parser recurses once per nested prim, dictionary, array or tuple;
//! (measured with openusd 0.6 optimised) 2 000 levels overflow a 2 MiB stack (a tokio
//! worker's, a test thread's) and 20 000 an 8 MiB main thread: an abort, not a panic. Text
//! nested deeper than [`MAX_NESTING`] is refused. Parsing and the layer walk run on a thread of our own with a
//! [`DecodeLimits::stack_bytes`] stack (64 MiB by default, whatever thread calls us, a tokio worker's 2 MiB included) and under
//! `catch_unwind`, so a defect in the parser surfaces as an error, not as a crash. Face counts
//! are checked against the index array before any triangle is allocated.
//!
//! Not bounded here: the crate (`.usdc`) reader decodes a dictionary value by recursing into
//! its entries, and an entry may point back at its own dictionary, so a crafted `.usdc` can
//! still recurse without end; only a fix in `openusd` can bound it (docs/upstream).

use std::io::{Cursor, Read};
use std::panic::{catch_unwind, AssertUnwindSafe};

use glam::{DMat3, DMat4, DQuat, DVec3, Vec3, Vec4};
use openusd::sdf::{self, AbstractData, SpecType, Specifier, Value};

use super::{DecodeLimits, IoError};
use crate::scene::UpAxis;
use crate::scene::{Scene, SceneError};

/// The largest root layer a `.usdz` may inflate to.
pub const MAX_LAYER_BYTES: u64 = 256 << 20;
/// A deflated entry may inflate at most this many times its compressed size. USDZ layers are
/// meant to be stored, not deflated; real USD text deflates by 5 to 20 times, while a zip
/// bomb's run of one byte deflates by about 1000.
pub const MAX_INFLATE_RATIO: u64 = 100;
/// The deepest bracket nesting (prims, dictionaries, arrays, tuples, metadata) USD text may
/// have. Real layers nest prims a few dozen deep; the parser takes one or more stack frames
/// per level.
pub const MAX_NESTING: usize = 200;
/// The deepest nesting of arrays (`[` among the open brackets) USD text may have. `openusd`
/// turns each nested array in metadata into a string through `Debug`, escaping the quotes of
/// the level below again, so the work doubles with every level (`usda/parser.rs`,
/// `parse_property_metadata_value`; measured in the test profile: 8 levels 16 us, 18 levels
/// 5 ms, so 30 would take about 20 s). USD's value types are arrays of scalars or tuples,
/// never arrays of arrays; only metadata and dictionaries nest them, and not deeply.
pub const MAX_ARRAY_NESTING: usize = 8;
/// Memory parsing USD text takes per byte of text, an estimate from measurement (a 256 MiB
/// layer of points peaked at 2.7 GB): checked against the decode budget before parsing.
pub const TEXT_BYTES_PER_BYTE: u64 = 10;
/// The same for crate files, whose arrays are stored raw: the layer, its decoded arrays and
/// the scene built from them.
pub const CRATE_BYTES_PER_BYTE: u64 = 4;

#[derive(Debug, thiserror::Error)]
pub enum UsdReadError {
    #[error("invalid USD: {0}")]
    Parse(String),
    #[error("invalid USDZ: {0}")]
    Package(String),
    #[error(
        "invalid USD: brackets nested deeper than {limit} (prims, dictionaries, arrays or tuples)"
    )]
    TooDeep { limit: usize },
    #[error("invalid USD: arrays nested deeper than {limit} (`[` inside `[`)")]
    ArraysTooDeep { limit: usize },
    #[error("invalid USD: {prim}: {message}")]
    Prim { prim: String, message: String },
    #[error(
        "USD stage has no Mesh or Points prim with points (composition arcs are not followed)"
    )]
    NoGeometry,
    #[error("USD stage mixes Mesh prims ({meshes}) and Points prims ({points}); bake one kind at a time")]
    Mixed { meshes: usize, points: usize },
    #[error(transparent)]
    Scene(#[from] SceneError),
}

/// How the bytes are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Text,
    Crate,
    Package,
    /// `.usd`: binary when it starts with the crate magic, text otherwise.
    Detect,
}

const CRATE_MAGIC: &[u8] = b"PXR-USDC";

/// Reads a USD layer or package held in memory, with no decode limits.
pub fn read(bytes: &[u8], kind: Kind) -> Result<Scene, IoError> {
    read_limited(bytes, kind, &DecodeLimits::UNLIMITED)
}

/// Reads a USD layer or package held in memory under `limits`: a package's declared and
/// inflated layer size and a layer's parse estimate are checked against the decode budget,
/// text nesting against [`MAX_NESTING`], before the parser runs.
pub fn read_limited(bytes: &[u8], kind: Kind, limits: &DecodeLimits) -> Result<Scene, IoError> {
    let kind = match kind {
        Kind::Detect if bytes.starts_with(CRATE_MAGIC) => Kind::Crate,
        Kind::Detect if bytes.starts_with(b"PK\x03\x04") => Kind::Package,
        Kind::Detect => Kind::Text,
        k => k,
    };
    let owned;
    let (layer, kind) = match kind {
        Kind::Package => {
            let (name, data) = package_root_layer(bytes, limits)?;
            owned = data;
            let k =
                if name.to_ascii_lowercase().ends_with(".usdc") || owned.starts_with(CRATE_MAGIC) {
                    Kind::Crate
                } else {
                    Kind::Text
                };
            (owned.as_slice(), k)
        }
        k => (bytes, k),
    };
    let len = layer.len() as u64;
    let (name, factor) = match kind {
        Kind::Crate => ("USD crate layer", CRATE_BYTES_PER_BYTE),
        _ => ("USD text layer", TEXT_BYTES_PER_BYTE),
    };
    limits.check_bytes(
        &format!("the {len}-byte {name}"),
        len.saturating_mul(factor),
    )?;
    if kind == Kind::Crate {
        check_crate_sections(layer, limits)?;
    } else {
        let (depth, arrays) = depths(layer, MAX_NESTING);
        if depth > MAX_NESTING {
            return Err(UsdReadError::TooDeep { limit: MAX_NESTING }.into());
        }
        if arrays > MAX_ARRAY_NESTING {
            return Err(UsdReadError::ArraysTooDeep {
                limit: MAX_ARRAY_NESTING,
            }
            .into());
        }
    }
    Ok(on_parse_thread(limits.stack_bytes, || {
        guarded(|| parse_and_walk(layer, kind))
    })?)
}

/// Runs `f` on a thread with a stack of `stack_bytes` and waits for it.
fn on_parse_thread<T: Send>(
    stack_bytes: usize,
    f: impl FnOnce() -> Result<T, UsdReadError> + Send,
) -> Result<T, UsdReadError> {
    std::thread::scope(|scope| {
        let handle = std::thread::Builder::new()
            .name("usd-parse".into())
            .stack_size(stack_bytes)
            .spawn_scoped(scope, f)
            .map_err(|e| UsdReadError::Parse(format!("cannot start the parser thread ({e})")))?;
        handle
            .join()
            .unwrap_or_else(|_| Err(UsdReadError::Parse("the parser failed".into())))
    })
}

fn parse_and_walk(layer: &[u8], kind: Kind) -> Result<Scene, UsdReadError> {
    let data: Box<dyn AbstractData> = match kind {
        Kind::Crate => {
            if !layer.starts_with(CRATE_MAGIC) {
                return Err(UsdReadError::Parse(
                    "not a USD crate file (no PXR-USDC magic)".into(),
                ));
            }
            Box::new(
                openusd::usdc::CrateData::open(Cursor::new(layer), true)
                    .map_err(|e| UsdReadError::Parse(format!("{e:#}")))?,
            )
        }
        _ => {
            let text = std::str::from_utf8(layer)
                .map_err(|e| UsdReadError::Parse(format!("the text is not UTF-8 ({e})")))?;
            if !text.trim_start().starts_with("#usda") {
                return Err(UsdReadError::Parse(
                    "not a USD text layer (it must start with #usda)".into(),
                ));
            }
            Box::new(openusd::usda::parse(text).map_err(|e| UsdReadError::Parse(format!("{e:#}")))?)
        }
    };
    scene_from_layer(data.as_ref())
}

/// The deepest nesting of `()`, `[]` and `{}` in USD text, counted where the `openusd`
/// tokenizer sees brackets: outside strings (`"`, `'` and their triple forms), paths (`<>`),
/// asset paths (`@`, `@@@`) and comments (`#` to the end of the line, `/* */`). Stops at
/// `limit + 1`. An opener without its closer is not skipped (its brackets count), so the scan
/// never counts fewer levels than the parser would recurse; and once a closer is missing it
/// is not searched for again, which keeps the scan linear.
pub fn nesting_depth(text: &[u8], limit: usize) -> usize {
    depths(text, limit).0
}

/// The deepest nesting of `[]` in USD text (counting only the `[` among the open brackets),
/// scanned like [`nesting_depth`]; stops past `limit` of either kind.
pub fn array_nesting_depth(text: &[u8], limit: usize) -> usize {
    depths(text, limit).1
}

/// [`nesting_depth`] and [`array_nesting_depth`] in one scan.
fn depths(text: &[u8], limit: usize) -> (usize, usize) {
    /// The index just past the first `needle` at or after `from`.
    fn after(text: &[u8], from: usize, needle: &[u8]) -> Option<usize> {
        text.get(from..)?
            .windows(needle.len())
            .position(|w| w == needle)
            .map(|p| from + p + needle.len())
    }
    /// The index just past a `q`-quoted string with backslash escapes opened at `at`.
    fn string_end(text: &[u8], at: usize, q: u8) -> Option<usize> {
        let mut j = at + 1;
        while j < text.len() {
            match text[j] {
                b'\\' => j += 2,
                c if c == q => return Some(j + 1),
                _ => j += 1,
            }
        }
        None
    }
    // Per kind of skipped construct (the slots below): its closer was not found once, so it is
    // not found from any later opener either.
    let mut missing = [false; 8];
    let (mut deepest, mut i) = (0usize, 0usize);
    // The open brackets, innermost last (at most `limit + 1`), and how many of them are `[`.
    let mut open: Vec<u8> = Vec::new();
    let (mut squares, mut deepest_squares) = (0usize, 0usize);
    while i < text.len() {
        let rest = &text[i..];
        let slot = match text[i] {
            b @ (b'(' | b'[' | b'{') => {
                open.push(b);
                deepest = deepest.max(open.len());
                if b == b'[' {
                    squares += 1;
                    deepest_squares = deepest_squares.max(squares);
                }
                if deepest > limit {
                    return (deepest, deepest_squares);
                }
                i += 1;
                continue;
            }
            b')' | b']' | b'}' => {
                if open.pop() == Some(b'[') {
                    squares -= 1;
                }
                i += 1;
                continue;
            }
            b'#' => {
                let eol = rest.iter().position(|&b| b == b'\n' || b == b'\r');
                i = eol.map_or(text.len(), |p| i + p);
                continue;
            }
            b'"' if rest.starts_with(b"\"\"\"") => 0,
            b'\'' if rest.starts_with(b"'''") => 1,
            b'"' => 2,
            b'\'' => 3,
            b'/' if rest.starts_with(b"/*") => 4,
            b'<' => 5,
            b'@' if rest.starts_with(b"@@@") => 6,
            b'@' => 7,
            _ => {
                i += 1;
                continue;
            }
        };
        if missing[slot] {
            i += 1;
            continue;
        }
        let end = match slot {
            0 => after(text, i + 3, b"\"\"\""),
            1 => after(text, i + 3, b"'''"),
            2 => string_end(text, i, b'"'),
            3 => string_end(text, i, b'\''),
            4 => after(text, i + 2, b"*/"),
            5 => after(text, i + 1, b">"),
            6 => after(text, i + 3, b"@@@"),
            _ => after(text, i + 1, b"@"),
        };
        match end {
            Some(e) => i = e,
            None => {
                missing[slot] = true;
                i += 1;
            }
        }
    }
    (deepest, deepest_squares)
}

/// What one compressed block of a crate file may make `openusd` allocate per byte of it, the
/// bound [`check_crate_sections`] holds a declared count or size to. LZ4 inflates at most about
/// 255 times; an encoded integer takes at least 2 bits of the inflated data (4 per byte) and
/// `openusd` reserves 4.25 bytes per integer: 255 x 4 x 4.25, rounded up.
const CRATE_ALLOC_PER_BYTE: u64 = 4400;
/// Slack for the smallest blocks (headers of a few bytes that inflate to a few hundred).
const CRATE_ALLOC_SLACK: u64 = 4096;

/// Checks the sizes and counts a crate file declares before `openusd` allocates them: the
/// table of contents and every section inside the file, every compressed block's size inside
/// the file, and what each block makes `openusd` allocate (a declared count or inflated size,
/// `vec![0; n]` before anything is read) within [`CRATE_ALLOC_PER_BYTE`] of the block's bytes
/// and the decode budget. The layout is openusd 0.6's `usdc/reader.rs` (crate versions 0.4.0
/// and later; older ones `openusd` refuses with a panic that [`guarded`] catches).
fn check_crate_sections(layer: &[u8], limits: &DecodeLimits) -> Result<(), IoError> {
    let len = layer.len() as u64;
    let bad = |m: String| UsdReadError::Parse(format!("crate file: {m}"));
    let u64_at = |at: u64, what: &str| -> Result<u64, UsdReadError> {
        usize::try_from(at)
            .ok()
            .and_then(|a| layer.get(a..a.checked_add(8)?))
            .map(|s| u64::from_le_bytes(s.try_into().unwrap()))
            .ok_or_else(|| {
                bad(format!(
                    "{what} at byte {at} lies outside the {len}-byte file"
                ))
            })
    };
    // Bootstrap: magic [8], version [8], TOC offset u64, reserved [8].
    if layer.len() < 32 || layer[8] == 0 && layer[9] < 4 {
        return Ok(()); // openusd reports it (or its unsupported version)
    }
    let toc = u64_at(16, "the table of contents offset")?;
    let count = u64_at(toc, "the table of contents")?;
    if count == 0 || count >= 64 {
        return Ok(()); // openusd refuses both before allocating
    }
    let mut total = 0u64;
    for i in 0..count {
        // A section: name [16], start u64, size u64.
        let at = toc + 8 + i * 32;
        let name_at = usize::try_from(at).unwrap_or(usize::MAX);
        let name = layer
            .get(name_at..name_at.saturating_add(16))
            .ok_or_else(|| bad(format!("section {i} lies outside the {len}-byte file")))?;
        let name = &name[..name.iter().position(|&b| b == 0).unwrap_or(16)];
        let start = u64_at(at + 16, "a section start")?;
        let size = u64_at(at + 24, "a section size")?;
        let end = start
            .checked_add(size)
            .filter(|&e| e <= len)
            .ok_or_else(|| {
                bad(format!(
                    "section {} ({size} bytes at byte {start}) runs past the {len}-byte file",
                    String::from_utf8_lossy(name)
                ))
            })?;
        let section = String::from_utf8_lossy(name).into_owned();
        let mut pos = start;
        let mut next = |what: &str| -> Result<u64, UsdReadError> {
            let v = u64_at(pos, what)?;
            pos += 8;
            Ok(v)
        };
        // A compressed block: its size u64, then its bytes; `alloc` is what openusd reserves
        // to inflate it.
        let block = |pos: &mut u64, alloc: u64, total: &mut u64| -> Result<(), UsdReadError> {
            let size = u64_at(*pos, "a compressed block's size")?;
            let data = *pos + 8;
            if size > end.saturating_sub(data) {
                return Err(bad(format!(
                    "a compressed block of {size} bytes at byte {data} runs past section \
                     {section}, which ends at byte {end}"
                )));
            }
            let most = size
                .saturating_mul(CRATE_ALLOC_PER_BYTE)
                .saturating_add(CRATE_ALLOC_SLACK);
            if alloc > most {
                return Err(bad(format!(
                    "section {section} declares {alloc} bytes inflated from a {size}-byte \
                     block (at most {most})"
                )));
            }
            *total = total.saturating_add(alloc).saturating_add(size);
            *pos = data + size;
            Ok(())
        };
        let ints = |n: u64| n.saturating_mul(17).div_ceil(4).saturating_add(4);
        match section.as_str() {
            "TOKENS" => {
                let _tokens = next("the token count")?;
                let inflated = next("the tokens' inflated size")?;
                block(&mut pos, inflated, &mut total)?;
            }
            "STRINGS" => {
                let n = next("the string count")?;
                if n.saturating_mul(4) > end.saturating_sub(pos) {
                    return Err(bad(format!(
                        "{n} strings do not fit in section STRINGS ({size} bytes)"
                    ))
                    .into());
                }
            }
            "FIELDS" => {
                let n = next("the field count")?;
                block(&mut pos, ints(n), &mut total)?;
                block(&mut pos, n.saturating_mul(8), &mut total)?;
            }
            "FIELDSETS" => {
                let n = next("the fieldset count")?;
                block(&mut pos, ints(n), &mut total)?;
            }
            "PATHS" => {
                let paths = next("the path count")?;
                let n = next("the encoded path count")?;
                // vec![Path::default(); paths]: bounded like the encoded ints that fill it.
                let most = size
                    .saturating_mul(CRATE_ALLOC_PER_BYTE)
                    .saturating_add(CRATE_ALLOC_SLACK);
                if paths > most {
                    return Err(bad(format!(
                        "section PATHS declares {paths} paths in {size} bytes"
                    ))
                    .into());
                }
                total = total.saturating_add(paths.saturating_mul(64));
                for _ in 0..3 {
                    block(&mut pos, ints(n), &mut total)?;
                }
            }
            "SPECS" => {
                let n = next("the spec count")?;
                for _ in 0..3 {
                    block(&mut pos, ints(n), &mut total)?;
                }
            }
            _ => {}
        }
    }
    limits.check_bytes("what the USD crate file's sections declare", total)
}

/// Runs `f`, turning a panic inside the parser into an error.
fn guarded<T>(f: impl FnOnce() -> Result<T, UsdReadError>) -> Result<T, UsdReadError> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(panic) => {
            let msg = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "the parser failed".into());
            Err(UsdReadError::Parse(msg))
        }
    }
}

/// The first USD layer of a package (USDZ's root layer), inflated under the bounds above.
fn package_root_layer(bytes: &[u8], limits: &DecodeLimits) -> Result<(String, Vec<u8>), IoError> {
    let bad = |m: String| IoError::from(UsdReadError::Package(m));
    if !bytes.starts_with(b"PK") {
        return Err(bad("not a zip archive".into()));
    }
    let mut zip = zip::ZipArchive::new(Cursor::new(bytes))
        .map_err(|e| bad(format!("not a readable zip archive ({e})")))?;
    let mut chosen = None;
    for i in 0..zip.len() {
        let entry = zip
            .by_index_raw(i)
            .map_err(|e| bad(format!("entry {i}: {e}")))?;
        let name = entry.name().to_string();
        let lower = name.to_ascii_lowercase();
        if lower.ends_with(".usda") || lower.ends_with(".usdc") || lower.ends_with(".usd") {
            chosen = Some((i, name));
            break;
        }
    }
    let (index, name) = chosen.ok_or_else(|| bad("no .usda, .usdc or .usd layer inside".into()))?;
    let entry = zip
        .by_index(index)
        .map_err(|e| bad(format!("{name}: {e}")))?;
    let size = entry.size();
    let compressed = entry.compressed_size();
    // The declared size against the decode budget first: what exceeds it is too large (413)
    // whatever else is wrong with it. The layer itself and what parsing it takes both count.
    let factor = if name.to_ascii_lowercase().ends_with(".usdc") {
        CRATE_BYTES_PER_BYTE
    } else {
        TEXT_BYTES_PER_BYTE
    };
    limits.check_bytes(
        &format!("the USDZ layer {name}, which declares {size} bytes inflated,"),
        size.saturating_mul(factor),
    )?;
    match entry.compression() {
        zip::CompressionMethod::Stored => {
            if size > bytes.len() as u64 {
                return Err(bad(format!(
                    "{name} declares {size} bytes, more than the {}-byte package",
                    bytes.len()
                )));
            }
        }
        zip::CompressionMethod::Deflated => {
            if size > compressed.saturating_mul(MAX_INFLATE_RATIO) {
                return Err(bad(format!(
                    "{name} declares {size} bytes from {compressed} compressed (a zip bomb?)"
                )));
            }
        }
        other => {
            return Err(bad(format!(
                "{name} uses compression {other:?}; USDZ layers are stored (or deflated)"
            )))
        }
    }
    if size > MAX_LAYER_BYTES {
        return Err(bad(format!(
            "{name} declares {size} bytes, over the limit of {MAX_LAYER_BYTES}"
        )));
    }
    let mut out = Vec::with_capacity(usize::try_from(size).unwrap_or(0));
    // One byte past the declared size tells a lying size from an honest one: inflation never
    // produces more than `size + 1` bytes, whatever the header says.
    entry
        .take(size + 1)
        .read_to_end(&mut out)
        .map_err(|e| bad(format!("{name}: {e}")))?;
    if out.len() as u64 != size {
        return Err(bad(format!(
            "{name} inflates to more or fewer bytes than the {size} it declares"
        )));
    }
    Ok((name, out))
}

// ---------------------------------------------------------------------------------------------
// Layer walk

fn field(data: &dyn AbstractData, path: &sdf::Path, name: &str) -> Option<Value> {
    data.try_field(path, name)
        .ok()
        .flatten()
        .map(|c| c.into_owned())
}

/// An attribute's value: its default, else its earliest time sample; a blocked value is none.
fn attr(data: &dyn AbstractData, prim: &sdf::Path, name: &str) -> Option<Value> {
    let path = prim.append_property(name).ok()?;
    if !data.has_spec(&path) {
        return None;
    }
    let value = match field(data, &path, "default") {
        Some(v) => Some(v),
        None => match field(data, &path, "timeSamples") {
            Some(Value::TimeSamples(samples)) => samples
                .into_iter()
                .filter(|(t, _)| t.is_finite())
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .map(|(_, v)| v),
            _ => None,
        },
    };
    match value {
        Some(Value::ValueBlock) | Some(Value::None) => None,
        v => v,
    }
}

fn attr_meta(data: &dyn AbstractData, prim: &sdf::Path, name: &str, key: &str) -> Option<Value> {
    let path = prim.append_property(name).ok()?;
    field(data, &path, key)
}

fn token(v: &Value) -> Option<&str> {
    match v {
        Value::Token(t) => Some(t.as_str()),
        Value::String(s) => Some(s.as_str()),
        _ => None,
    }
}

fn vec3s(v: &Value) -> Option<Vec<DVec3>> {
    Some(match v {
        Value::Vec3fVec(a) => a
            .iter()
            .map(|p| DVec3::new(p.x.into(), p.y.into(), p.z.into()))
            .collect(),
        Value::Vec3dVec(a) => a.iter().map(|p| DVec3::new(p.x, p.y, p.z)).collect(),
        Value::Vec3hVec(a) => a
            .iter()
            .map(|p| DVec3::new(p.x.to_f64(), p.y.to_f64(), p.z.to_f64()))
            .collect(),
        _ => return None,
    })
}

fn vec3(v: &Value) -> Option<DVec3> {
    Some(match v {
        Value::Vec3f(p) => DVec3::new(p.x.into(), p.y.into(), p.z.into()),
        Value::Vec3d(p) => DVec3::new(p.x, p.y, p.z),
        Value::Vec3h(p) => DVec3::new(p.x.to_f64(), p.y.to_f64(), p.z.to_f64()),
        _ => return None,
    })
}

fn scalar(v: &Value) -> Option<f64> {
    Some(match v {
        Value::Float(x) => (*x).into(),
        Value::Double(x) => *x,
        Value::Half(x) => x.to_f64(),
        Value::Int(x) => (*x).into(),
        _ => return None,
    })
}

fn ints(v: &Value) -> Option<Vec<i64>> {
    Some(match v {
        Value::IntVec(a) => a.iter().map(|&i| i64::from(i)).collect(),
        Value::Int64Vec(a) => a.clone(),
        Value::UintVec(a) => a.iter().map(|&i| i64::from(i)).collect(),
        _ => return None,
    })
}

fn tokens(v: &Value) -> Option<Vec<String>> {
    match v {
        Value::TokenVec(a) => Some(a.iter().map(|t| t.as_str().to_string()).collect()),
        Value::StringVec(a) => Some(a.clone()),
        _ => None,
    }
}

fn rot(axis: char, degrees: f64) -> DMat4 {
    let a = degrees.to_radians();
    match axis {
        'X' => DMat4::from_rotation_x(a),
        'Y' => DMat4::from_rotation_y(a),
        _ => DMat4::from_rotation_z(a),
    }
}

/// The local transform of a prim (column-vector convention: world = parent * local), and
/// whether it resets the inherited stack.
fn local_xform(data: &dyn AbstractData, prim: &sdf::Path) -> Result<(DMat4, bool), UsdReadError> {
    let Some(order) = attr(data, prim, "xformOpOrder").and_then(|v| tokens(&v)) else {
        return Ok((DMat4::IDENTITY, false));
    };
    let err = |m: String| UsdReadError::Prim {
        prim: prim.as_str().to_string(),
        message: m,
    };
    let mut m = DMat4::IDENTITY;
    let mut reset = false;
    for op in &order {
        if op == "!resetXformStack!" {
            m = DMat4::IDENTITY;
            reset = true;
            continue;
        }
        let (invert, name) = match op.strip_prefix("!invert!") {
            Some(rest) => (true, rest),
            None => (false, op.as_str()),
        };
        let kind = name
            .strip_prefix("xformOp:")
            .and_then(|r| r.split(':').next())
            .ok_or_else(|| err(format!("{name:?} is not an xformOp")))?;
        let value = attr(data, prim, name)
            .ok_or_else(|| err(format!("{name} is in xformOpOrder but has no value")))?;
        let need3 = || vec3(&value).ok_or_else(|| err(format!("{name} is not a 3-vector")));
        let need1 = || scalar(&value).ok_or_else(|| err(format!("{name} is not a number")));
        let t = match kind {
            "translate" => DMat4::from_translation(need3()?),
            "scale" => DMat4::from_scale(need3()?),
            "rotateX" => rot('X', need1()?),
            "rotateY" => rot('Y', need1()?),
            "rotateZ" => rot('Z', need1()?),
            k if k.len() == 9 && k.starts_with("rotate") => {
                let v = need3()?;
                let mut r = DMat4::IDENTITY;
                // rotateABC: A first, then B, then C (column vectors: C * B * A).
                for axis in k[6..].chars() {
                    let angle = v.to_array()[match axis {
                        'X' => 0,
                        'Y' => 1,
                        'Z' => 2,
                        _ => return Err(err(format!("unknown rotation order {k}"))),
                    }];
                    r = rot(axis, angle) * r;
                }
                r
            }
            "orient" => {
                let q = match &value {
                    Value::Quatf(q) => {
                        DQuat::from_xyzw(q.x.into(), q.y.into(), q.z.into(), q.w.into())
                    }
                    Value::Quatd(q) => DQuat::from_xyzw(q.x, q.y, q.z, q.w),
                    Value::Quath(q) => {
                        DQuat::from_xyzw(q.x.to_f64(), q.y.to_f64(), q.z.to_f64(), q.w.to_f64())
                    }
                    _ => return Err(err(format!("{name} is not a quaternion"))),
                };
                if q.length().partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
                    return Err(err(format!("{name} is a zero quaternion")));
                }
                DMat4::from_quat(q.normalize())
            }
            "transform" => match &value {
                // USD matrices act on row vectors: their rows are our columns.
                Value::Matrix4d(mat) => DMat4::from_cols_array(&mat.0),
                _ => return Err(err(format!("{name} is not a matrix4d"))),
            },
            other => return Err(err(format!("unsupported xformOp type {other:?}"))),
        };
        let t = if invert {
            let det = t.determinant();
            if det == 0.0 || !det.is_finite() {
                return Err(err(format!("{op} cannot be inverted")));
            }
            t.inverse()
        } else {
            t
        };
        m *= t;
    }
    Ok((m, reset))
}

/// Whether a prim is a `def` that is active.
fn defined_and_active(data: &dyn AbstractData, path: &sdf::Path) -> bool {
    let def = match field(data, path, "specifier") {
        Some(Value::Specifier(s)) => s == Specifier::Def,
        _ => false,
    };
    let active = !matches!(field(data, path, "active"), Some(Value::Bool(false)));
    def && active
}

/// A prim's world transform: the xforms of it and its ancestors, up to a reset.
fn world_xform(data: &dyn AbstractData, path: &sdf::Path) -> Result<DMat4, UsdReadError> {
    let mut chain: Vec<sdf::Path> = Vec::new();
    let mut p = Some(path.clone());
    while let Some(cur) = p {
        if cur.is_abs_root() || cur.is_empty() {
            break;
        }
        p = cur.parent();
        chain.push(cur);
        if chain.len() > 4096 {
            return Err(UsdReadError::Prim {
                prim: path.as_str().to_string(),
                message: "nested more than 4096 prims deep".into(),
            });
        }
    }
    let mut m = DMat4::IDENTITY;
    for prim in chain.iter().rev() {
        let (local, reset) = local_xform(data, prim)?;
        m = if reset { local } else { m * local };
    }
    Ok(m)
}

/// Colours of a primvar over `n` points: vertex/varying (one per point) or constant (one for
/// all), indexed or not. Other interpolations are ignored (they do not belong to points).
fn display_colors(data: &dyn AbstractData, prim: &sdf::Path, n: usize) -> Option<Vec<Vec4>> {
    let name = "primvars:displayColor";
    let values = vec3s(&attr(data, prim, name)?)?;
    let interp = attr_meta(data, prim, name, "interpolation");
    let interp = interp
        .as_ref()
        .and_then(token)
        .unwrap_or("constant")
        .to_string();
    let values: Vec<DVec3> =
        match attr(data, prim, "primvars:displayColor:indices").and_then(|v| ints(&v)) {
            Some(idx) => {
                let mut out = Vec::with_capacity(idx.len().min(n.saturating_add(1)));
                for i in idx {
                    out.push(*usize::try_from(i).ok().and_then(|i| values.get(i))?);
                }
                out
            }
            None => values,
        };
    let color = |c: &DVec3| Vec4::new(c.x as f32, c.y as f32, c.z as f32, 1.0);
    match interp.as_str() {
        "vertex" | "varying" if values.len() == n => Some(values.iter().map(color).collect()),
        "constant" if values.len() == 1 => Some(vec![color(&values[0]); n]),
        _ if values.len() == 1 => Some(vec![color(&values[0]); n]),
        _ => None,
    }
}

#[derive(Default)]
struct Gathered {
    world: Vec<DVec3>,
    normals: Vec<Vec3>,
    any_normals: bool,
    colors: Vec<Vec4>,
    any_colors: bool,
    triangles: Vec<[u64; 3]>,
    meshes: usize,
    point_prims: usize,
}

fn scene_from_layer(data: &dyn AbstractData) -> Result<Scene, UsdReadError> {
    let root = sdf::Path::abs_root();
    let up = field(data, &root, "upAxis").and_then(|v| {
        token(&v).and_then(|t| match t {
            "Y" | "y" => Some(UpAxis::Y),
            "Z" | "z" => Some(UpAxis::Z),
            _ => None,
        })
    });
    let meters_per_unit = field(data, &root, "metersPerUnit").and_then(|v| match v {
        Value::Double(m) if m.is_finite() && m > 0.0 => Some(m),
        Value::Float(m) if m.is_finite() && m > 0.0 => Some(f64::from(m)),
        _ => None,
    });
    let mut paths: Vec<sdf::Path> = data
        .spec_paths()
        .into_iter()
        .filter(|p| data.spec_type(p) == Some(SpecType::Prim))
        .filter(|p| !p.contains_prim_variant_selection())
        .collect();
    // Deterministic order: the file's order is not kept by every layer type, so sort by path.
    paths.sort_by(|a, b| a.as_str().cmp(b.as_str()));
    let mut g = Gathered::default();
    for path in &paths {
        let ty = field(data, path, "typeName");
        let ty = ty.as_ref().and_then(token).unwrap_or("");
        if ty != "Mesh" && ty != "Points" {
            continue;
        }
        // The prim and every ancestor must be active defs (not class or over).
        let mut ok = true;
        let mut p = Some(path.clone());
        while let Some(cur) = p {
            if cur.is_abs_root() || cur.is_empty() {
                break;
            }
            if !defined_and_active(data, &cur) {
                ok = false;
                break;
            }
            p = cur.parent();
        }
        if !ok {
            continue;
        }
        let prim_err = |m: String| UsdReadError::Prim {
            prim: path.as_str().to_string(),
            message: m,
        };
        let Some(points) = attr(data, path, "points") else {
            continue;
        };
        let points =
            vec3s(&points).ok_or_else(|| prim_err("points is not a point3 array".into()))?;
        if points.is_empty() {
            continue;
        }
        let m = world_xform(data, path)?;
        let base = g.world.len() as u64;
        let n = points.len();
        g.world
            .extend(points.iter().map(|p| m.transform_point3(*p)));
        if ty == "Mesh" {
            g.meshes += 1;
            let counts = attr(data, path, "faceVertexCounts")
                .and_then(|v| ints(&v))
                .ok_or_else(|| prim_err("a Mesh without faceVertexCounts".into()))?;
            let indices = attr(data, path, "faceVertexIndices")
                .and_then(|v| ints(&v))
                .ok_or_else(|| prim_err("a Mesh without faceVertexIndices".into()))?;
            let mut total: u64 = 0;
            for &c in &counts {
                if c < 0 {
                    return Err(prim_err(format!("a face has {c} vertices")));
                }
                total = total.saturating_add(c as u64);
            }
            if total != indices.len() as u64 {
                return Err(prim_err(format!(
                    "faceVertexCounts sum to {total}, but faceVertexIndices has {}",
                    indices.len()
                )));
            }
            let mut at = 0usize;
            for &c in &counts {
                let c = c as usize;
                let face = &indices[at..at + c];
                at += c;
                for k in 1..c.saturating_sub(1) {
                    let mut tri = [0u64; 3];
                    for (slot, &i) in tri.iter_mut().zip([face[0], face[k], face[k + 1]].iter()) {
                        if i < 0 || i as u64 >= n as u64 {
                            return Err(prim_err(format!(
                                "face vertex index {i} is out of range for {n} points"
                            )));
                        }
                        *slot = base + i as u64;
                    }
                    g.triangles.push(tri);
                }
            }
        } else {
            g.point_prims += 1;
            let normal_m = DMat3::from_mat4(m).inverse().transpose();
            let normals = attr(data, path, "normals")
                .or_else(|| attr(data, path, "primvars:normals"))
                .and_then(|v| vec3s(&v))
                .filter(|ns| ns.len() == n);
            match normals {
                Some(ns) => {
                    g.any_normals = true;
                    g.normals.extend(ns.iter().map(|v| {
                        let t = normal_m * *v;
                        if t.is_finite() {
                            t.normalize_or_zero().as_vec3()
                        } else {
                            Vec3::ZERO
                        }
                    }));
                }
                None => g.normals.extend(std::iter::repeat_n(Vec3::ZERO, n)),
            }
        }
        match display_colors(data, path, n) {
            Some(cs) => {
                g.any_colors = true;
                g.colors.extend(cs);
            }
            None => g.colors.extend(std::iter::repeat_n(Vec4::ONE, n)),
        }
    }
    if g.meshes > 0 && g.point_prims > 0 {
        return Err(UsdReadError::Mixed {
            meshes: g.meshes,
            points: g.point_prims,
        });
    }
    if g.world.is_empty() {
        return Err(UsdReadError::NoGeometry);
    }
    let normals = (g.point_prims > 0 && g.any_normals).then_some(g.normals);
    let colors = g.any_colors.then_some(g.colors);
    let mut scene = Scene::from_world(g.world, normals, colors, g.triangles)?;
    scene.up = up;
    scene.meters_per_unit = meters_per_unit;
    Ok(scene)
}

#[cfg(test)]
mod tests {
    use super::*;

    const POINTS: &str = r#"#usda 1.0
(
    upAxis = "Z"
)

def Xform "World"
{
    double3 xformOp:translate = (10, 0, 0)
    float xformOp:rotateZ = 90
    uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateZ"]

    def Points "Cloud"
    {
        point3f[] points = [(1, 0, 0), (0, 2, 0)]
        normal3f[] normals = [(1, 0, 0), (0, 1, 0)]
        color3f[] primvars:displayColor = [(1, 0, 0), (0, 1, 0)] (
            interpolation = "vertex"
        )
        float3 xformOp:scale = (2, 2, 2)
        uniform token[] xformOpOrder = ["xformOp:scale"]
    }
}
"#;

    #[test]
    fn points_with_transforms_normals_colours_and_up_axis() {
        let s = read(POINTS.as_bytes(), Kind::Text).unwrap();
        let w: Vec<DVec3> = s
            .positions
            .iter()
            .map(|p| s.origin + p.as_dvec3())
            .collect();
        // (1,0,0) scaled by 2, rotated 90 degrees about Z, translated by 10 in x.
        assert!((w[0] - DVec3::new(10.0, 2.0, 0.0)).length() < 1e-5, "{w:?}");
        assert!((w[1] - DVec3::new(6.0, 0.0, 0.0)).length() < 1e-5, "{w:?}");
        let n = s.normals.unwrap();
        assert!((n[0] - Vec3::Y).length() < 1e-5 && (n[1] + Vec3::X).length() < 1e-5);
        assert_eq!(s.colors.unwrap()[1], Vec4::new(0.0, 1.0, 0.0, 1.0));
        assert_eq!(s.up, Some(UpAxis::Z));
    }

    #[test]
    fn mesh_faces_are_fan_triangulated_and_checked() {
        let mesh = r#"#usda 1.0
def Mesh "Quad"
{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
}
"#;
        let s = read(mesh.as_bytes(), Kind::Text).unwrap();
        assert_eq!(s.triangles, vec![[0, 1, 2], [0, 2, 3]]);
        let bad = mesh.replace("[0, 1, 2, 3]", "[0, 1, 2, 9]");
        assert!(read(bad.as_bytes(), Kind::Text).is_err());
        let bad = mesh.replace("[4]", "[5]");
        let e = read(bad.as_bytes(), Kind::Text).unwrap_err().to_string();
        assert!(e.contains("sum to 5"), "{e}");
    }

    #[test]
    fn garbage_is_an_error_not_a_panic() {
        for b in [
            &b""[..],
            b"#usda 1.0\n",
            b"PXR-USDC\0\0\0\0",
            b"PK\x03\x04junk",
            b"\xff\xfe",
        ] {
            assert!(read(b, Kind::Detect).is_err());
            assert!(read(b, Kind::Package).is_err());
            assert!(read(b, Kind::Crate).is_err());
        }
    }

    #[test]
    fn nesting_is_counted_outside_strings_paths_and_comments_only() {
        assert_eq!(nesting_depth(b"{ [ ( ) ] }", 200), 3);
        assert_eq!(nesting_depth(br#"{ "{{{" '{{' """{{""" '''{''' }"#, 200), 1);
        assert_eq!(
            nesting_depth(b"{ </a{b}> @{{@ @@@{{@@@ # {{{\n /* {{ */ }", 200),
            1
        );
        // An escaped quote does not end a string.
        assert_eq!(nesting_depth(br#"{ "a\"{{" }"#, 200), 1);
        // An opener without its closer skips nothing: its brackets count.
        assert_eq!(nesting_depth(b"\"{{{", 200), 3);
        assert_eq!(nesting_depth(b"< {{ @ {", 200), 3);
        // Counting stops past the limit.
        assert_eq!(nesting_depth(&[b'['; 10_000], 200), 201);
        // Arrays count only the `[` among the open brackets.
        assert_eq!(array_nesting_depth(b"[ ( [ { [ ] } ] ) ] [ ]", 200), 3);
        assert_eq!(array_nesting_depth(br#"( { ( "[[[" ) } )"#, 200), 0);
        let text = format!(
            "#usda 1.0\n(\n  doc = {}\n)\n",
            "[".repeat(9) + &"]".repeat(9)
        );
        let e = read(text.as_bytes(), Kind::Text).unwrap_err().to_string();
        assert!(e.contains("arrays nested deeper than 8"), "{e}");
    }
}
