//! File formats: every reader decodes into a [`Scene`]; the writers encode a baked [`PointAsset`].
//!
//! Formats are picked by file extension (CLI) or media type (HTTP). Readers never trust a count
//! in a header: a declared count is checked against the bytes present before anything is
//! allocated for it.

pub mod e57;
pub mod gltf_in;
pub mod gltf_out;
pub mod las;
pub mod las_out;
mod limits;
pub mod obj;
pub mod ply;
pub mod ply_out;
pub mod stream;
#[cfg(test)]
mod test_asset;
pub mod tiles_out;
pub mod usd_in;
pub mod usd_out;
pub mod xyz;

use std::path::Path;

use glam::{DVec3, Vec3, Vec4};

use crate::scene::{LasSource, Scene, SceneError, UpAxis};

/// Everything that can go wrong while reading or writing a model.
#[derive(Debug, thiserror::Error)]
pub enum IoError {
    #[error(
        "unsupported input format {0:?} (expected .glb, .gltf, .ply, .obj, .xyz, .txt, .usd, \
         .usda, .usdc, .usdz, .las, .laz or .e57)"
    )]
    UnknownInputFormat(String),
    #[error(
        "unsupported output format {0:?} (expected .glb, .gltf, .ply, .usda, .usdz, .las, .laz \
         or .json for a 3D Tiles tileset)"
    )]
    UnknownOutputFormat(String),
    #[error("cannot read {path}: {source}")]
    File {
        path: String,
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
    #[error("invalid {format}: {message}")]
    Malformed {
        format: &'static str,
        message: String,
    },
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error(transparent)]
    UsdIn(#[from] usd_in::UsdReadError),
    #[error(transparent)]
    UsdOut(#[from] usd_out::UsdWriteError),
    #[error(transparent)]
    Las(#[from] las::LasError),
    #[error(transparent)]
    LasOut(#[from] las_out::LasWriteError),
    #[error(transparent)]
    E57(#[from] e57::E57Error),
    #[error(transparent)]
    Tiles(#[from] tiles_out::TilesError),
    /// A declared (or decoded) point count above [`DecodeLimits::max_points`]; `what` names
    /// where the count comes from ("the LAZ header").
    #[error("{what} declares {points} points, more than the limit of {limit}")]
    TooManyPoints {
        what: String,
        points: u64,
        limit: u64,
    },
    /// Decoding would take more memory than [`DecodeLimits::max_bytes`]; `what` names what
    /// would be decoded.
    #[error("decoding {what} takes about {bytes} bytes, more than the decode budget of {limit}")]
    OverBudget {
        what: String,
        bytes: u64,
        limit: u64,
    },
}

/// What decoding one input may cost, checked by the readers against the counts and sizes their
/// headers declare before anything is allocated or inflated for them (SPEC section 10:
/// untrusted bytes never take down a process that holds other jobs). Exceeding one is
/// [`IoError::TooManyPoints`] or [`IoError::OverBudget`] (HTTP 413).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// The most points (or mesh vertices) one input may hold.
    pub max_points: usize,
    /// The decode memory budget, in bytes: what the decoded scene and the reader's working
    /// buffers may take, estimated from the header before decoding.
    pub max_bytes: usize,
    /// The stack of the thread a recursive parser (USD's) runs on, whatever thread calls it;
    /// an isolated decoder passes its own stack limit.
    pub stack_bytes: usize,
}

/// The parse stack of [`DecodeLimits`] unless told otherwise: far more than the nesting the
/// USD reader admits takes (usd_in.rs); only touched pages cost memory.
pub const DEFAULT_PARSE_STACK: usize = 64 << 20;

/// Memory one decoded point costs while a reader builds a [`Scene`]: the f64 world position
/// (24) the readers collect, then the scene's f32 position (12), normal (12), colour (16) and
/// viewpoint (12), with room for a reader's per-point temporaries. An estimate, used to
/// refuse before decoding, not an accounting.
pub const BYTES_PER_DECODED_POINT: u64 = 96;

impl DecodeLimits {
    /// No limits: what `read_bytes` and `read_path` use (the CLI reads the user's own files).
    pub const UNLIMITED: DecodeLimits = DecodeLimits {
        max_points: usize::MAX,
        max_bytes: usize::MAX,
        stack_bytes: DEFAULT_PARSE_STACK,
    };

    /// Refuses `points` above `max_points`; `what` names the source ("the LAZ header").
    pub fn check_points(&self, what: &str, points: u64) -> Result<(), IoError> {
        let limit = self.max_points as u64;
        if points > limit {
            return Err(IoError::TooManyPoints {
                what: what.to_string(),
                points,
                limit,
            });
        }
        Ok(())
    }

    /// Refuses a decode estimated at `bytes` above `max_bytes`; `what` names what is decoded.
    pub fn check_bytes(&self, what: &str, bytes: u64) -> Result<(), IoError> {
        let limit = self.max_bytes as u64;
        if bytes > limit {
            return Err(IoError::OverBudget {
                what: what.to_string(),
                bytes,
                limit,
            });
        }
        Ok(())
    }

    /// [`Self::check_bytes`] for `points` decoded points ([`BYTES_PER_DECODED_POINT`] each).
    pub fn check_decode(&self, what: &str, points: u64) -> Result<(), IoError> {
        self.check_bytes(what, points.saturating_mul(BYTES_PER_DECODED_POINT))
    }
}

impl Default for DecodeLimits {
    /// 5 million points and a 2 GiB decode budget: what one job of the service may decode.
    fn default() -> DecodeLimits {
        DecodeLimits {
            max_points: 5_000_000,
            max_bytes: 2 << 30,
            stack_bytes: DEFAULT_PARSE_STACK,
        }
    }
}

impl IoError {
    pub(crate) fn malformed(format: &'static str, message: impl Into<String>) -> IoError {
        IoError::Malformed {
            format,
            message: message.into(),
        }
    }
}

/// Input formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputFormat {
    Glb,
    Gltf,
    Ply,
    Obj,
    Xyz,
    /// `.usd`: text or binary, told apart by the crate file's magic.
    Usd,
    Usda,
    Usdc,
    Usdz,
    /// LAS, or LAZ (its compressed form): the reader tells them apart by the header.
    Las,
    E57,
}

impl InputFormat {
    /// Every format, for names and tests.
    pub const ALL: [InputFormat; 11] = [
        InputFormat::Glb,
        InputFormat::Gltf,
        InputFormat::Ply,
        InputFormat::Obj,
        InputFormat::Xyz,
        InputFormat::Usd,
        InputFormat::Usda,
        InputFormat::Usdc,
        InputFormat::Usdz,
        InputFormat::Las,
        InputFormat::E57,
    ];

    /// The format's name: its usual extension (`las` covers LAZ).
    pub fn name(self) -> &'static str {
        match self {
            InputFormat::Glb => "glb",
            InputFormat::Gltf => "gltf",
            InputFormat::Ply => "ply",
            InputFormat::Obj => "obj",
            InputFormat::Xyz => "xyz",
            InputFormat::Usd => "usd",
            InputFormat::Usda => "usda",
            InputFormat::Usdc => "usdc",
            InputFormat::Usdz => "usdz",
            InputFormat::Las => "las",
            InputFormat::E57 => "e57",
        }
    }

    /// Every name a `format` may be given as: the formats' names, and `laz` for LAS.
    pub fn names() -> Vec<&'static str> {
        let mut names: Vec<&'static str> = InputFormat::ALL.iter().map(|f| f.name()).collect();
        names.push("laz");
        names
    }

    /// The format of [`InputFormat::name`].
    pub fn from_name(name: &str) -> Option<InputFormat> {
        InputFormat::ALL.into_iter().find(|f| f.name() == name)
    }

    /// The format named by a file extension (case-insensitive).
    pub fn from_path(path: &Path) -> Result<InputFormat, IoError> {
        let ext = extension(path);
        match ext.as_str() {
            "glb" => Ok(InputFormat::Glb),
            "gltf" => Ok(InputFormat::Gltf),
            "ply" => Ok(InputFormat::Ply),
            "obj" => Ok(InputFormat::Obj),
            "xyz" | "txt" => Ok(InputFormat::Xyz),
            "usd" => Ok(InputFormat::Usd),
            "usda" => Ok(InputFormat::Usda),
            "usdc" => Ok(InputFormat::Usdc),
            "usdz" => Ok(InputFormat::Usdz),
            "las" | "laz" => Ok(InputFormat::Las),
            "e57" => Ok(InputFormat::E57),
            _ => Err(IoError::UnknownInputFormat(ext)),
        }
    }
}

/// Output formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputFormat {
    /// Binary glTF, one file.
    Glb,
    /// glTF JSON with the buffer embedded as a data URI, one file (the HTTP API's `gltf`; the
    /// CLI writes a `.gltf` with a separate `.bin`, see [`gltf_out::write_gltf_external`]).
    Gltf,
    /// Binary little-endian PLY: normals, 8-bit sRGB colours (16-bit on request), `scalar_ao`.
    Ply,
    /// USD text: one UsdGeomPoints prim.
    Usda,
    /// A USDZ package holding the `.usda` layer.
    Usdz,
    /// LAS 1.4: a LAS/LAZ input's records kept, the AO as the extra-bytes dimension `ao`.
    Las,
    /// LAZ: the same, compressed.
    Laz,
}

impl OutputFormat {
    /// Every output format.
    pub const ALL: [OutputFormat; 7] = [
        OutputFormat::Glb,
        OutputFormat::Gltf,
        OutputFormat::Ply,
        OutputFormat::Usda,
        OutputFormat::Usdz,
        OutputFormat::Las,
        OutputFormat::Laz,
    ];

    /// The format's name: its extension, and the HTTP API's `output` value.
    pub fn name(self) -> &'static str {
        match self {
            OutputFormat::Glb => "glb",
            OutputFormat::Gltf => "gltf",
            OutputFormat::Ply => "ply",
            OutputFormat::Usda => "usda",
            OutputFormat::Usdz => "usdz",
            OutputFormat::Las => "las",
            OutputFormat::Laz => "laz",
        }
    }

    pub fn from_path(path: &Path) -> Result<OutputFormat, IoError> {
        let ext = extension(path);
        OutputFormat::from_name(&ext).ok_or(IoError::UnknownOutputFormat(ext))
    }

    /// The format of [`OutputFormat::name`] (case-insensitive).
    pub fn from_name(name: &str) -> Option<OutputFormat> {
        let name = name.to_ascii_lowercase();
        OutputFormat::ALL.into_iter().find(|f| f.name() == name)
    }

    /// The media type of an encoded asset.
    pub fn media_type(self) -> &'static str {
        match self {
            OutputFormat::Glb => "model/gltf-binary",
            OutputFormat::Gltf => "model/gltf+json",
            OutputFormat::Ply => "application/x-ply",
            OutputFormat::Usda => "model/vnd.usda",
            OutputFormat::Usdz => "model/vnd.usdz+zip",
            OutputFormat::Las => "application/vnd.las",
            OutputFormat::Laz => "application/vnd.laszip",
        }
    }
}

/// What an output path names: one file of an [`OutputFormat`], or a 3D Tiles tileset (a
/// `.json`, usually `tileset.json`, with its tiles in a folder beside it). Tilesets are written
/// by the CLI only: the HTTP API returns one file, so [`OutputFormat`] has no tileset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputTarget {
    File(OutputFormat),
    Tileset,
}

impl OutputTarget {
    /// The target named by a path's extension (case-insensitive): `.json` is a tileset.
    pub fn from_path(path: &Path) -> Result<OutputTarget, IoError> {
        if extension(path) == "json" {
            return Ok(OutputTarget::Tileset);
        }
        OutputFormat::from_path(path).map(OutputTarget::File)
    }
}

fn extension(path: &Path) -> String {
    path.extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase()
}

/// Decodes a model held in memory, with no decode limits. `base_dir` resolves external
/// buffers of a `.gltf`.
pub fn read_bytes(
    bytes: &[u8],
    format: InputFormat,
    base_dir: Option<&Path>,
) -> Result<Scene, IoError> {
    read_bytes_limited(bytes, format, base_dir, &DecodeLimits::UNLIMITED)
}

/// Decodes a model held in memory under `limits`: each reader checks the counts and sizes its
/// header declares against them before decoding, and the decoded scene's point count is
/// checked once more at the end (for formats whose count is only known after parsing).
pub fn read_bytes_limited(
    bytes: &[u8],
    format: InputFormat,
    base_dir: Option<&Path>,
    limits: &DecodeLimits,
) -> Result<Scene, IoError> {
    let scene = match format {
        InputFormat::Glb | InputFormat::Gltf => {
            limits::check_gltf(bytes, format, limits)?;
            gltf_in::read(bytes, base_dir)?
        }
        InputFormat::Ply => {
            limits::check_ply(bytes, limits)?;
            ply::read(bytes)?
        }
        InputFormat::Obj => obj::read(bytes)?,
        InputFormat::Xyz => xyz::read(bytes)?,
        InputFormat::Usd => usd_in::read_limited(bytes, usd_in::Kind::Detect, limits)?,
        InputFormat::Usda => usd_in::read_limited(bytes, usd_in::Kind::Text, limits)?,
        InputFormat::Usdc => usd_in::read_limited(bytes, usd_in::Kind::Crate, limits)?,
        InputFormat::Usdz => usd_in::read_limited(bytes, usd_in::Kind::Package, limits)?,
        InputFormat::Las => las::read_limited(bytes, limits)?,
        InputFormat::E57 => e57::read_limited(bytes, limits)?,
    };
    limits.check_points("the decoded model", scene.positions.len() as u64)?;
    Ok(scene)
}

/// Reads a model file, choosing the format by extension.
pub fn read_path(path: &Path) -> Result<Scene, IoError> {
    let format = InputFormat::from_path(path)?;
    let bytes = std::fs::read(path).map_err(|source| IoError::File {
        path: path.display().to_string(),
        source,
    })?;
    read_bytes(&bytes, format, path.parent())
}

/// A baked point set, ready to encode. All slices have one entry per point.
#[derive(Debug, Clone, Copy)]
pub struct PointAsset<'a> {
    /// World position of local (0, 0, 0): written as the node translation.
    pub origin: DVec3,
    pub positions: &'a [Vec3],
    /// Unit normals.
    pub normals: &'a [Vec3],
    /// Final linear RGBA colours (input colour times brightness).
    pub colors: &'a [Vec4],
    /// AO in [0, 1] before `value` is applied.
    pub ao: &'a [f32],
    /// The `bent_normals` effect's unit directions, written as `_BENT_NORMAL` when present.
    pub bent_normals: Option<&'a [Vec3]>,
    /// The up axis of the positions (the bake's: `--up`, else the input's, else +Y): USD's
    /// `upAxis`, and how a 3D Tiles output (Z up) turns the points upright.
    pub up: UpAxis,
    /// Recorded under `extras.aobake` on the mesh: method, parameters, stage report.
    pub extras: &'a serde_json::Value,
    pub write: WriteOptions,
}

impl PointAsset<'_> {
    /// Why the asset has no shape to write, in words: no points, or an attribute whose length
    /// is not the point count. The point writers (glTF, PLY, USD) refuse it first, each with
    /// its own error around these words.
    pub fn shape_error(&self) -> Option<String> {
        let n = self.positions.len();
        if n == 0 {
            return Some("no points to write".into());
        }
        [
            ("normals", self.normals.len()),
            ("colors", self.colors.len()),
            ("ao", self.ao.len()),
            ("bent normals", self.bent_normals.map_or(n, <[_]>::len)),
        ]
        .into_iter()
        .find(|&(_, len)| len != n)
        .map(|(name, len)| format!("{name} has {len} entries for {n} points"))
    }
}

/// What of the input a writer may keep beside the baked asset: its colours before shading and,
/// for a LAS/LAZ input, its point records; for a USD input, its unit. The LAS/LAZ writer reads
/// the records and colours, the USD writer the unit; the others write the [`PointAsset`] alone.
#[derive(Debug, Clone, Copy, Default)]
pub struct InputData<'a> {
    /// The input's linear RGBA colours, one per point, when it had colours.
    pub colors: Option<&'a [Vec4]>,
    /// A LAS/LAZ input's records, one per point in order.
    pub las: Option<&'a LasSource>,
    /// Metres per unit of the input's coordinates, when it declared them (USD).
    pub meters_per_unit: Option<f64>,
}

/// Bits per colour channel in PLY output (`--color-depth`): 8 by default, which every
/// point-cloud tool reads; 16 on request (dark tones band less).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
    utoipa::ToSchema,
)]
pub enum ColorDepth {
    #[default]
    #[value(name = "8")]
    #[serde(rename = "8")]
    Eight,
    #[value(name = "16")]
    #[serde(rename = "16")]
    Sixteen,
}

/// How a baked point set is written, beyond its format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WriteOptions {
    /// PLY: bits per colour channel.
    pub color_depth: ColorDepth,
    /// LAS/LAZ: write the baked shade into RGB (the AO is always its own `ao` dimension).
    pub rgb_shade: bool,
}

/// Encodes a baked point set from the asset alone (a LAS/LAZ output then holds XYZ, `ao`, and
/// RGB only with [`WriteOptions::rgb_shade`]); [`write_bytes_with`] keeps the input's records.
pub fn write_bytes(asset: &PointAsset<'_>, format: OutputFormat) -> Result<Vec<u8>, IoError> {
    write_bytes_with(asset, &InputData::default(), format)
}

/// Encodes a baked point set; a LAS/LAZ output keeps what `input` holds of the input (its
/// records, its colours).
pub fn write_bytes_with(
    asset: &PointAsset<'_>,
    input: &InputData<'_>,
    format: OutputFormat,
) -> Result<Vec<u8>, IoError> {
    match format {
        OutputFormat::Glb => gltf_out::write_glb(asset),
        OutputFormat::Gltf => gltf_out::write_gltf_embedded(asset),
        OutputFormat::Ply => ply_out::write_baked(asset),
        OutputFormat::Usda => Ok(usd_out::write(asset, usd_out::Kind::Text, input)?),
        OutputFormat::Usdz => Ok(usd_out::write(asset, usd_out::Kind::Package, input)?),
        OutputFormat::Las => las_out::write(asset, input, false),
        OutputFormat::Laz => las_out::write(asset, input, true),
    }
}

/// Fails early, before any work, when `path` cannot be an output file: its folder is
/// missing or not a folder, or the path is a folder itself.
pub fn check_output_path(path: &Path) -> Result<(), IoError> {
    use std::io::ErrorKind;
    let dir = output_folder(path);
    let problem = if !dir.is_dir() {
        Some((ErrorKind::NotFound, format!("no folder {}", dir.display())))
    } else if path.is_dir() {
        Some((ErrorKind::IsADirectory, "is a directory".to_string()))
    } else {
        None
    };
    match problem {
        Some((kind, p)) => Err(IoError::Write {
            path: path.display().to_string(),
            source: std::io::Error::new(kind, p),
        }),
        None => Ok(()),
    }
}

/// The folder an output file goes to (and its temporary file, [`write_atomic`]).
fn output_folder(path: &Path) -> &Path {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder, renamed into place:
/// readers of `path` see the old file or the whole new one, never a part.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    write_atomic_all(&[(path, bytes)])
}

/// [`write_atomic`] for files that belong together (a `.gltf` and its `.bin`): every file is
/// written in full to a temporary file first, and only then are they renamed into place, the
/// first one last (the `.gltf` that refers to the others). A failure before the renames leaves
/// no file behind.
///
/// Each temporary file is created exclusively (`O_EXCL`, through the `tempfile` crate) under a
/// random name `.NAME.XXXXXX.tmp` in the output's folder: a file or symlink planted at a
/// predictable name is never opened, truncated or followed. The rename replaces a symlink at
/// the output path itself (it does not write through it). New files get the usual `0666 &
/// !umask` mode, as `File::create` would give, not the temporary file's private `0600`.
pub fn write_atomic_all(files: &[(&Path, &[u8])]) -> Result<(), IoError> {
    use std::io::Write;
    let mut temps: Vec<tempfile::NamedTempFile> = Vec::with_capacity(files.len());
    for (path, bytes) in files {
        let result = (|| {
            let mut tmp = temp_file_beside(path)?;
            tmp.write_all(bytes)?;
            tmp.as_file().sync_all()?;
            Ok(tmp)
        })();
        match result {
            // Dropping `temps` on the error paths deletes every temporary file.
            Ok(tmp) => temps.push(tmp),
            Err(source) => {
                return Err(IoError::Write {
                    path: path.display().to_string(),
                    source,
                })
            }
        }
    }
    for (i, tmp) in temps.into_iter().enumerate().rev() {
        // On failure the temporary file comes back in the error and is deleted with it, and so
        // are the ones not yet renamed (the rest of the iterator); files renamed already stay.
        tmp.persist(files[i].0).map_err(|e| IoError::Write {
            path: files[i].0.display().to_string(),
            source: e.error,
        })?;
    }
    Ok(())
}

/// [`write_atomic`] of a file that `write` streams (through a buffered writer) instead of
/// bytes made beforehand: an output that is never whole in memory. On any error of `write`
/// the temporary file is deleted and `path` is untouched.
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut std::io::BufWriter<&std::fs::File>) -> std::io::Result<()>,
) -> Result<(), IoError> {
    use std::io::Write;
    let result = (|| {
        let tmp = temp_file_beside(path)?;
        let mut w = std::io::BufWriter::with_capacity(1 << 20, tmp.as_file());
        write(&mut w)?;
        w.flush()?;
        drop(w);
        tmp.as_file().sync_all()?;
        Ok(tmp)
    })();
    let tmp = result.map_err(|source| IoError::Write {
        path: path.display().to_string(),
        source,
    })?;
    tmp.persist(path).map_err(|e| IoError::Write {
        path: path.display().to_string(),
        source: e.error,
    })?;
    Ok(())
}

/// A new temporary file `.NAME.XXXXXX.tmp` in `path`'s folder ([`write_atomic_all`] says why
/// so), with the mode `File::create` would give.
pub fn temp_file_beside(path: &Path) -> std::io::Result<tempfile::NamedTempFile> {
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("output");
    let prefix = format!(".{name}.");
    let mut builder = tempfile::Builder::new();
    builder.prefix(&prefix).suffix(".tmp");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o666));
    }
    builder.tempfile_in(output_folder(path))
}

/// Helper shared by the readers: a world position from three f64 values.
/// A unit normal for the writers: renormalised in f64, with +Z standing in for a zero or
/// non-finite one, so no output carries a NaN or a non-unit normal.
pub(crate) fn unit_normal(n: glam::Vec3) -> glam::Vec3 {
    let d = n.as_dvec3();
    let len = d.length();
    if len.is_finite() && len > 1e-12 {
        (d / len).as_vec3()
    } else {
        glam::Vec3::Z
    }
}

pub(crate) fn dvec3(x: f64, y: f64, z: f64) -> DVec3 {
    DVec3::new(x, y, z)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_files(dir: &Path) -> Vec<std::path::PathBuf> {
        std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.to_string_lossy().ends_with(".tmp"))
            .collect()
    }

    /// Regression: the temporary file was `.NAME.PID.tmp`, opened with truncate and without
    /// exclusive create, so a symlink planted at that name made the writer overwrite the
    /// symlink's target (and then renamed the symlink into place as the output).
    #[cfg(unix)]
    #[test]
    fn planted_symlinks_at_temporary_names_are_not_followed() {
        let dir = tempfile::tempdir().unwrap();
        let victim = dir.path().join("victim.txt");
        std::fs::write(&victim, b"keep me").unwrap();
        let out = dir.path().join("out.glb");
        let bin = dir.path().join("out.bin");
        let mut planted = Vec::new();
        for name in ["out.glb", "out.bin"] {
            // The old predictable name, for this very process, and a few plausible others.
            for middle in [std::process::id().to_string(), "0".into(), "tmp".into()] {
                let link = dir.path().join(format!(".{name}.{middle}.tmp"));
                std::os::unix::fs::symlink(&victim, &link).unwrap();
                planted.push(link);
            }
        }
        write_atomic_all(&[(&out, b"gltf"), (&bin, b"binary")]).unwrap();
        assert_eq!(std::fs::read(&victim).unwrap(), b"keep me");
        assert_eq!(std::fs::read(&out).unwrap(), b"gltf");
        assert_eq!(std::fs::read(&bin).unwrap(), b"binary");
        assert!(!std::fs::symlink_metadata(&out).unwrap().is_symlink());
        for link in &planted {
            assert!(std::fs::symlink_metadata(link).unwrap().is_symlink());
        }
        // A symlink at the output path itself is replaced, not written through.
        std::fs::remove_file(&out).unwrap();
        std::os::unix::fs::symlink(&victim, &out).unwrap();
        write_atomic(&out, b"new").unwrap();
        assert_eq!(std::fs::read(&victim).unwrap(), b"keep me");
        assert!(!std::fs::symlink_metadata(&out).unwrap().is_symlink());
        assert_eq!(std::fs::read(&out).unwrap(), b"new");
    }

    #[test]
    fn a_failed_group_write_leaves_no_file_behind() {
        let dir = tempfile::tempdir().unwrap();
        let first = dir.path().join("scene.gltf");
        let second = dir.path().join("missing-folder").join("scene.bin");
        let e = write_atomic_all(&[(&first, b"json"), (&second, b"bin")]).unwrap_err();
        assert!(e.to_string().contains("scene.bin"), "{e}");
        assert!(!first.exists());
        assert!(temp_files(dir.path()).is_empty());

        // And a success leaves no temporary file either, and overwrites an old output.
        std::fs::write(&first, b"old").unwrap();
        write_atomic(&first, b"new").unwrap();
        assert_eq!(std::fs::read(&first).unwrap(), b"new");
        assert!(temp_files(dir.path()).is_empty());
    }

    /// A streamed write that fails part way leaves the old output as it was and no temporary
    /// file; one that succeeds replaces it whole.
    #[test]
    fn a_failed_streamed_write_leaves_the_old_file() {
        use std::io::Write;
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out.glb");
        std::fs::write(&out, b"old").unwrap();
        let e = write_atomic_with(&out, |w| {
            w.write_all(&[7u8; 3 << 20])?;
            Err(std::io::Error::other("the encoder gave up"))
        })
        .unwrap_err();
        assert!(
            e.to_string().contains("out.glb") && e.to_string().contains("gave up"),
            "{e}"
        );
        assert_eq!(std::fs::read(&out).unwrap(), b"old");
        assert!(temp_files(dir.path()).is_empty());
        write_atomic_with(&out, |w| w.write_all(b"new")).unwrap();
        assert_eq!(std::fs::read(&out).unwrap(), b"new");
        assert!(temp_files(dir.path()).is_empty());
    }

    /// The output gets the mode `File::create` gives (0666 less the umask), not the temporary
    /// file's private 0600.
    #[cfg(unix)]
    #[test]
    fn outputs_get_the_usual_mode() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let reference = dir.path().join("reference");
        std::fs::File::create(&reference).unwrap();
        let out = dir.path().join("out.ply");
        write_atomic(&out, b"ply").unwrap();
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&out), mode(&reference));
    }
}
