//! File formats: every reader decodes into a [`Scene`]; the writers encode a baked [`PointAsset`].
//!
//! Formats are picked by file extension (CLI) or media type (HTTP). Readers never trust a count
//! in a header: a declared count is checked against the bytes present before anything is
//! allocated for it.

pub mod gltf_in;
pub mod gltf_out;
pub mod obj;
pub mod ply;
pub mod ply_out;
pub mod xyz;

use std::path::Path;

use glam::{DVec3, Vec3, Vec4};

use crate::scene::{Scene, SceneError};

/// Everything that can go wrong while reading or writing a model.
#[derive(Debug, thiserror::Error)]
pub enum IoError {
    #[error("unsupported input format {0:?} (expected .glb, .gltf, .ply, .obj, .xyz or .txt)")]
    UnknownInputFormat(String),
    #[error("unsupported output format {0:?} (expected .glb or .gltf)")]
    UnknownOutputFormat(String),
    #[error("cannot read {path}: {source}")]
    File {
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
}

impl InputFormat {
    /// The format named by a file extension (case-insensitive).
    pub fn from_path(path: &Path) -> Result<InputFormat, IoError> {
        let ext = extension(path);
        match ext.as_str() {
            "glb" => Ok(InputFormat::Glb),
            "gltf" => Ok(InputFormat::Gltf),
            "ply" => Ok(InputFormat::Ply),
            "obj" => Ok(InputFormat::Obj),
            "xyz" | "txt" => Ok(InputFormat::Xyz),
            _ => Err(IoError::UnknownInputFormat(ext)),
        }
    }
}

/// Output formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputFormat {
    /// Binary glTF, one file.
    Glb,
    /// glTF JSON with the buffer embedded as a data URI, one file.
    Gltf,
}

impl OutputFormat {
    pub fn from_path(path: &Path) -> Result<OutputFormat, IoError> {
        let ext = extension(path);
        match ext.as_str() {
            "glb" => Ok(OutputFormat::Glb),
            "gltf" => Ok(OutputFormat::Gltf),
            _ => Err(IoError::UnknownOutputFormat(ext)),
        }
    }
}

fn extension(path: &Path) -> String {
    path.extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase()
}

/// Decodes a model held in memory. `base_dir` resolves external buffers of a `.gltf`.
pub fn read_bytes(
    bytes: &[u8],
    format: InputFormat,
    base_dir: Option<&Path>,
) -> Result<Scene, IoError> {
    match format {
        InputFormat::Glb | InputFormat::Gltf => gltf_in::read(bytes, base_dir),
        InputFormat::Ply => ply::read(bytes),
        InputFormat::Obj => obj::read(bytes),
        InputFormat::Xyz => xyz::read(bytes),
    }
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
    /// Recorded under `extras.aobake` on the mesh: method, parameters, stage report.
    pub extras: &'a serde_json::Value,
}

/// Encodes a baked point set.
pub fn write_bytes(asset: &PointAsset<'_>, format: OutputFormat) -> Result<Vec<u8>, IoError> {
    match format {
        OutputFormat::Glb => gltf_out::write_glb(asset),
        OutputFormat::Gltf => gltf_out::write_gltf_embedded(asset),
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder, renamed into place:
/// readers of `path` see the old file or the whole new one, never a part.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    use std::io::Write;
    let file_err = |source| IoError::File {
        path: path.display().to_string(),
        source,
    };
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("output");
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(file_err)
}

/// Helper shared by the readers: a world position from three f64 values.
pub(crate) fn dvec3(x: f64, y: f64, z: f64) -> DVec3 {
    DVec3::new(x, y, z)
}
