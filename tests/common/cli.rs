//! Runs the built `aobake` binary, as a user would.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// `aobake ARGS`, with its exit status and output (no backtraces: errors are one line).
pub fn aobake(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_aobake"))
        .args(args)
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("cannot run aobake")
}

/// The bake failed with one line on stderr, a non-zero exit, no panic, and no output file.
pub fn assert_refused(out: &Output, output: &Path, what: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{what}: should fail");
    assert_ne!(out.status.code(), Some(101), "{what}: panicked: {stderr}");
    assert!(!stderr.contains("panicked"), "{what}: {stderr}");
    assert_eq!(
        stderr.trim_end().lines().count(),
        1,
        "{what}: not one line: {stderr:?}"
    );
    assert!(stderr.starts_with("aobake: "), "{what}: {stderr}");
    assert_no_repeats(&stderr, what);
    assert!(!output.exists(), "{what}: left an output file");
    let leftovers: Vec<PathBuf> = std::fs::read_dir(output.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(
        leftovers.is_empty(),
        "{what}: temporary files left: {leftovers:?}"
    );
}

/// A usage error (a bad flag or value clap itself refuses): exit 2, clap's whole message under
/// our name (the first line names the argument; possible values and tips follow), no panic,
/// no output file.
pub fn assert_usage_error(out: &Output, output: &Path, what: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{what}: {stderr}");
    assert!(stderr.starts_with("aobake: "), "{what}: {stderr}");
    assert!(!stderr.contains("panicked"), "{what}: {stderr}");
    assert!(!output.exists(), "{what}: left an output file");
}

/// Regression: an error's cause was printed twice, once in the error's own message and once
/// more as the next link of the chain ("cannot read X: No such file or directory (os error
/// 2): No such file or directory (os error 2)").
pub fn assert_no_repeats(stderr: &str, what: &str) {
    let parts: Vec<&str> = stderr.trim_end().split(": ").collect();
    for (i, p) in parts.iter().enumerate() {
        assert!(
            p.len() < 12 || !parts[i + 1..].contains(p),
            "{what}: {p:?} repeated in {stderr:?}"
        );
    }
}
