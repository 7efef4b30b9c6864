//! Runs the built `aobake` binary, as a user would.
#![allow(dead_code)]

use std::process::{Command, Output};

/// `aobake ARGS`, with its exit status and output (no backtraces: errors are one line).
pub fn aobake(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_aobake"))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("cannot run aobake")
}
