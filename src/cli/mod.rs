//! The command line's own code, above the library: `aobake bake` for one model or a batch,
//! and its progress display. main.rs parses the arguments and dispatches here.

pub mod bake;
pub mod bar;

/// A usage error: exit status 2, as clap's own (SPEC section 6).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);
