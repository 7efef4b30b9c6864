//! Runs the Khronos glTF-Validator (npm package `gltf-validator`, installed in tests/support)
//! over a file written by a test.
//!
//! Without `node` or without `npm ci` having been run in tests/support the check is skipped
//! with a message on stderr, so `cargo test` works on a bare machine; with
//! `AOBAKE_REQUIRE_VALIDATOR=1` (CI) a missing validator is a test failure instead.
#![allow(dead_code)] // each integration test uses a different subset

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

/// The directory holding package.json, validate_gltf.mjs and node_modules.
pub fn support_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join("support")
}

fn required() -> bool {
    std::env::var("AOBAKE_REQUIRE_VALIDATOR").is_ok_and(|v| v == "1")
}

fn skip(reason: &str) -> Option<Value> {
    if required() {
        panic!("glTF-Validator is required (AOBAKE_REQUIRE_VALIDATOR=1) but {reason}");
    }
    eprintln!("skipping glTF-Validator check: {reason}");
    None
}

/// The validator's report for `path`, or `None` (with the reason on stderr) when the validator
/// is not available and not required.
pub fn validate(path: &Path) -> Option<Value> {
    let dir = support_dir();
    let node = std::env::var_os("AOBAKE_NODE").unwrap_or_else(|| "node".into());
    match Command::new(&node).arg("--version").output() {
        Ok(out) if out.status.success() => {}
        _ => return skip(&format!("{node:?} (Node.js) is not on PATH")),
    }
    if !dir.join("node_modules").join("gltf-validator").is_dir() {
        return skip(&format!(
            "the npm package gltf-validator is not installed (run `npm ci` in {})",
            dir.display()
        ));
    }
    let out = Command::new(&node)
        .arg(dir.join("validate_gltf.mjs"))
        .arg(path)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {node:?}: {e}"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "glTF-Validator could not validate {}: {}\n{stderr}",
        path.display(),
        out.status
    );
    let report: Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "glTF-Validator printed no JSON report for {} ({e}):\n{}\n{stderr}",
            path.display(),
            String::from_utf8_lossy(&out.stdout)
        )
    });
    Some(report)
}

/// The issues of a report with the given severity (0 error, 1 warning, 2 info, 3 hint), one
/// line each: `CODE at POINTER: message`.
pub fn messages(report: &Value, severity: u64) -> Vec<String> {
    report["issues"]["messages"]
        .as_array()
        .map(|ms| {
            ms.iter()
                .filter(|m| m["severity"].as_u64() == Some(severity))
                .map(|m| {
                    format!(
                        "{} at {}: {}",
                        m["code"].as_str().unwrap_or("?"),
                        m["pointer"].as_str().unwrap_or("-"),
                        m["message"].as_str().unwrap_or("")
                    )
                })
                .collect()
        })
        .unwrap_or_default()
}

fn count(report: &Value, key: &str) -> u64 {
    report["issues"][key]
        .as_u64()
        .unwrap_or_else(|| panic!("validator report has no issues.{key}: {report}"))
}

/// Asserts that the validator finds no errors in `path` (skips when it is unavailable and not
/// required). Warnings and infos are printed, not failed on; returns the report when it ran.
pub fn assert_valid(path: &Path) -> Option<Value> {
    let report = validate(path)?;
    let errors = count(&report, "numErrors");
    let warnings = count(&report, "numWarnings");
    let infos = count(&report, "numInfos");
    assert!(
        errors == 0,
        "glTF-Validator: {errors} error(s) in {}:\n  {}",
        path.display(),
        messages(&report, 0).join("\n  ")
    );
    eprintln!(
        "glTF-Validator: {}: 0 errors, {warnings} warnings, {infos} infos",
        path.display()
    );
    for line in messages(&report, 1).iter().chain(&messages(&report, 2)) {
        eprintln!("  {line}");
    }
    Some(report)
}
