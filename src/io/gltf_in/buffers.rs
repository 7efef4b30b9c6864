//! Where each buffer's bytes come from: the GLB `BIN` chunk, a base64 `data:` URI, or a relative
//! file path resolved against the glTF's folder. Absolute paths, other URI schemes and `..` are
//! refused, and the file's real path (every symlink followed) must stay inside the real folder.

use std::path::{Component, Path, PathBuf};

use base64::Engine as _;

use super::bad;
use crate::io::IoError;

pub(super) fn load_buffers(
    document: &gltf::Document,
    bin: Option<&[u8]>,
    base_dir: Option<&Path>,
) -> Result<Vec<Vec<u8>>, IoError> {
    let mut out = Vec::new();
    for buffer in document.buffers() {
        let i = buffer.index();
        let data = match buffer.source() {
            gltf::buffer::Source::Bin => bin
                .ok_or_else(|| {
                    bad(format!(
                        "buffer {i} refers to the GLB BIN chunk, which is missing"
                    ))
                })?
                .to_vec(),
            gltf::buffer::Source::Uri(uri) => read_uri(i, uri, base_dir)?,
        };
        if data.len() < buffer.length() {
            return Err(bad(format!(
                "buffer {i} declares {} bytes but holds {}",
                buffer.length(),
                data.len()
            )));
        }
        out.push(data);
    }
    Ok(out)
}

fn read_uri(index: usize, uri: &str, base_dir: Option<&Path>) -> Result<Vec<u8>, IoError> {
    if let Some(rest) = uri.strip_prefix("data:") {
        let (_, payload) = rest.split_once(";base64,").ok_or_else(|| {
            bad(format!(
                "buffer {index}: only base64 data URIs are supported"
            ))
        })?;
        return base64::engine::general_purpose::STANDARD
            .decode(payload.trim())
            .map_err(|e| bad(format!("buffer {index}: bad base64 data URI ({e})")));
    }
    let relative = safe_relative_path(uri)
        .map_err(|why| bad(format!("buffer {index}: refusing URI {uri:?}: {why}")))?;
    let base = base_dir.ok_or_else(|| {
        bad(format!(
            "buffer {index} is an external file ({uri:?}), but the glTF was not read from a \
             directory (use a .glb or embed the buffer as a data URI)"
        ))
    })?;
    let path = base.join(relative);
    let real = real_path_inside(base, &path).map_err(|source| IoError::File {
        path: path.display().to_string(),
        source,
    })?;
    std::fs::read(&real).map_err(|source| IoError::File {
        path: path.display().to_string(),
        source,
    })
}

/// `path`'s real location (every symlink followed), which must be a regular file inside the
/// real location of `base`. The lexical check of [`safe_relative_path`] alone is not enough: a
/// symlink inside the folder may point anywhere. A symlink whose target stays inside the folder
/// is allowed: it reads nothing the folder does not already hold.
fn real_path_inside(base: &Path, path: &Path) -> std::io::Result<PathBuf> {
    use std::io::{Error, ErrorKind};
    // `Path::parent` of a bare file name is "", which names the current folder.
    let base = if base.as_os_str().is_empty() {
        Path::new(".")
    } else {
        base
    };
    let real_base = std::fs::canonicalize(base)?;
    let real = std::fs::canonicalize(path)?;
    if !real.starts_with(&real_base) {
        return Err(Error::new(
            ErrorKind::PermissionDenied,
            format!(
                "it resolves to {}, outside the glTF's folder {} (through a symlink); \
                 refusing to read it",
                real.display(),
                real_base.display()
            ),
        ));
    }
    if !std::fs::metadata(&real)?.is_file() {
        return Err(Error::new(
            ErrorKind::InvalidInput,
            "not a regular file (a folder, device or pipe)",
        ));
    }
    Ok(real)
}

/// A URI reference as a relative path that stays inside the base directory.
fn safe_relative_path(uri: &str) -> Result<PathBuf, &'static str> {
    // A scheme ("file:", "http:", "C:" on Windows) is an absolute reference.
    if let Some(colon) = uri.find(':') {
        if !uri[..colon].contains('/') {
            return Err("only relative paths and data URIs are allowed");
        }
    }
    let uri = uri.split(['?', '#']).next().unwrap_or("");
    let decoded = percent_decode(uri).ok_or("bad percent-encoding")?;
    if decoded.is_empty() {
        return Err("empty path");
    }
    if decoded.starts_with('/') || decoded.starts_with('\\') || decoded.contains('\0') {
        return Err("absolute paths are not allowed");
    }
    let path = PathBuf::from(&decoded);
    for part in decoded.split(['/', '\\']) {
        if part == ".." {
            return Err("paths may not leave the glTF's directory");
        }
    }
    for component in path.components() {
        match component {
            Component::Normal(_) | Component::CurDir => {}
            Component::ParentDir => return Err("paths may not leave the glTF's directory"),
            Component::RootDir | Component::Prefix(_) => {
                return Err("absolute paths are not allowed")
            }
        }
    }
    Ok(path)
}

fn percent_decode(s: &str) -> Option<String> {
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' {
            let hex = bytes.get(i + 1..i + 3)?;
            let hex = std::str::from_utf8(hex).ok()?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}
