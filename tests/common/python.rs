//! Python-side checks: the interpreter (`AOBAKE_PYTHON`, else `python3`), whether it has the
//! packages a test needs (a missing one skips the test, saying why, unless
//! `AOBAKE_REQUIRE_PY=1`, set by .ci/run, makes it a failure), and the fixture scripts of
//! `tests/support/` that print JSON.
#![allow(dead_code)]

use std::path::Path;
use std::process::Command;

use serde_json::Value;

pub fn python() -> String {
    std::env::var("AOBAKE_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// Whether Python can `import modules` (comma separated); `false`, after saying why and how to
/// install them (`pip`), lets the test skip.
pub fn have(modules: &str, pip: &str) -> bool {
    let ok = Command::new(python())
        .args(["-c", &format!("import {modules}")])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        let reason = format!("{} cannot import {modules} (pip install {pip})", python());
        let required = std::env::var("AOBAKE_REQUIRE_PY").is_ok_and(|v| v == "1");
        assert!(!required, "AOBAKE_REQUIRE_PY=1 but {reason}");
        eprintln!("skipping: {reason}");
    }
    ok
}

/// Runs `tests/support/<script>` with `args`; its JSON is the last line of stdout (a library may
/// print warnings before it: Open3D does).
pub fn fixture(script: &str, args: &[&str]) -> Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/support")
        .join(script);
    let out = Command::new(python())
        .arg(&path)
        .args(args)
        .output()
        .expect("cannot run python3");
    assert!(
        out.status.success(),
        "{script} {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout.lines().rfind(|l| !l.trim().is_empty()).unwrap_or("");
    serde_json::from_str(last)
        .unwrap_or_else(|e| panic!("{script} {args:?} printed no JSON ({e}): {stdout}"))
}
