//! Placeholder being written.
use std::path::Path;

use crate::io::IoError;
use crate::scene::Scene;

pub fn read(_bytes: &[u8], _base_dir: Option<&Path>) -> Result<Scene, IoError> {
    Err(IoError::malformed("glTF", "reader not written yet"))
}
