//! Placeholder being written.
use crate::io::IoError;
use crate::scene::Scene;

pub fn read(_bytes: &[u8]) -> Result<Scene, IoError> {
    Err(IoError::malformed("xyz", "reader not written yet"))
}
