//! Placeholder being written.
use crate::io::{IoError, PointAsset};

pub fn write_glb(_asset: &PointAsset<'_>) -> Result<Vec<u8>, IoError> {
    Err(IoError::malformed("glTF", "writer not written yet"))
}

pub fn write_gltf_embedded(_asset: &PointAsset<'_>) -> Result<Vec<u8>, IoError> {
    Err(IoError::malformed("glTF", "writer not written yet"))
}
