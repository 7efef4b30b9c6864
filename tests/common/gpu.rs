//! What the GPU test files share: the process's context (or why there is none) and paths of
//! the checkout.
#![allow(dead_code)]

use std::path::PathBuf;
use std::sync::Arc;

use aobake::gpu::{GpuContext, GpuError};

/// The shared context, or `None` (with the reason printed) when no adapter exists.
pub fn gpu() -> Option<Arc<GpuContext>> {
    match GpuContext::shared() {
        Ok(ctx) => Some(ctx),
        Err(GpuError::NoAdapter(e)) => {
            eprintln!("skipping: no GPU adapter on this machine ({e})");
            None
        }
        Err(e) => panic!("an adapter exists but the device failed: {e}"),
    }
}

/// A file of the checkout: relative to the working directory when it is there (cargo runs
/// tests from the package root; scripts/device_bench.sh runs the prebuilt binary from the
/// root of a checkout elsewhere), else where this test was built.
pub fn repo_path(rel: &str) -> PathBuf {
    let here = PathBuf::from(rel);
    if here.exists() {
        here
    } else {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
    }
}
