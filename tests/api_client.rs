//! Issue 19: the committed OpenAPI document makes a working generated client. The real
//! generator, openapi-python-client (PyPI), turns openapi/openapi.yaml into a package; a
//! script then drives a real server on loopback through that package's own functions only
//! (tests/support/api_client.py): submit, poll, fetch, and a synchronous bake.
//!
//! Skips (saying why) when python3 or openapi-python-client is missing, except under
//! `AOBAKE_REQUIRE_PY=1` (set by .ci/run), where that is a failure. `AOBAKE_PYTHON` names
//! another interpreter.

mod common;

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;
use std::time::Instant;

use aobake::sandbox::{Decoder, Isolation};
use aobake::service::pool::GpuWorkers;
use aobake::service::{Server, ServiceConfig};
use common::python::{self, python};
use serde_json::Value;

/// Whether the generator and what its clients import are there, else the test skips.
fn have_generator() -> bool {
    python::have(
        "openapi_python_client, httpx, attrs, dateutil",
        "openapi-python-client",
    )
}

fn document() -> Value {
    let yaml = aobake::service::openapi().to_json().unwrap();
    serde_json::from_str(&yaml).unwrap()
}

/// Every `$ref` in `v`, as found.
fn refs<'a>(v: &'a Value, out: &mut Vec<&'a str>) {
    match v {
        Value::Object(map) => {
            for (k, v) in map {
                match (k.as_str(), v) {
                    ("$ref", Value::String(r)) => out.push(r),
                    _ => refs(v, out),
                }
            }
        }
        Value::Array(items) => items.iter().for_each(|v| refs(v, out)),
        _ => {}
    }
}

/// What generators need of the document, checked without one: no dangling reference (the
/// option enums' schemas were missing, so no generator could type the parameters), model
/// bodies that are required binary strings for every media type, octet-stream and multipart
/// among them, binary assets, enums for `output` and `format`, and 405 on every operation.
#[test]
fn the_document_describes_bodies_assets_choices_and_405() {
    let doc = document();
    let mut found = Vec::new();
    refs(&doc, &mut found);
    assert!(!found.is_empty());
    for r in found {
        let name = r
            .strip_prefix("#/components/schemas/")
            .unwrap_or_else(|| panic!("unexpected reference {r}"));
        assert!(
            doc["components"]["schemas"].get(name).is_some(),
            "{r} does not resolve"
        );
    }
    let binary = |content: &Value, media: &str| {
        assert_eq!(content[media]["schema"]["type"], "string", "{media}");
        assert_eq!(content[media]["schema"]["format"], "binary", "{media}");
    };
    for path in ["/v1/jobs", "/v1/bake"] {
        let op = &doc["paths"][path]["post"];
        let body = &op["requestBody"];
        assert_eq!(body["required"], true, "{path}");
        let content = &body["content"];
        for media in [
            "application/octet-stream",
            "application/x-ply",
            "model/gltf-binary",
            "application/vnd.laszip",
        ] {
            binary(content, media);
        }
        let multipart = &content["multipart/form-data"]["schema"];
        assert_eq!(multipart["required"], serde_json::json!(["file"]));
        let file = &multipart["properties"]["file"];
        assert_eq!(
            (&file["type"], &file["format"]),
            (&"string".into(), &"binary".into())
        );
        let params = op["parameters"].as_array().unwrap();
        for (name, member) in [("output", "glb"), ("format", "laz"), ("format", "ply")] {
            let p = params.iter().find(|p| p["name"] == name).unwrap();
            let choices = p["schema"]["enum"].as_array().unwrap();
            assert!(choices.iter().any(|c| c == member), "{name}: {choices:?}");
        }
    }
    for (path, method) in [("/v1/bake", "post"), ("/v1/jobs/{id}/result", "get")] {
        let content = &doc["paths"][path][method]["responses"]["200"]["content"];
        let types: Vec<&String> = content.as_object().unwrap().keys().collect();
        // Generators read the first type they know: bytes, not JSON.
        assert_eq!(types[0], "application/octet-stream", "{path}");
        for media in [
            "model/gltf-binary",
            "application/x-ply",
            "model/vnd.usdz+zip",
        ] {
            binary(content, media);
        }
    }
    let mut operations = 0;
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            assert!(
                op["responses"].get("405").is_some(),
                "{method} {path}: no 405"
            );
            operations += 1;
        }
    }
    assert_eq!(operations, 10);
}

#[test]
fn a_generated_python_client_submits_polls_and_fetches() {
    if !have_generator() {
        return;
    }
    let start = Instant::now();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let package = dir.path().join("aobake_client");
    let gen = Command::new(python())
        .args(["-m", "openapi_python_client", "generate", "--meta", "none"])
        .arg("--path")
        .arg(root.join("openapi/openapi.yaml"))
        .arg("--output-path")
        .arg(&package)
        .output()
        .expect("cannot run openapi-python-client");
    let log = format!(
        "{}{}",
        String::from_utf8_lossy(&gen.stdout),
        String::from_utf8_lossy(&gen.stderr)
    );
    assert!(gen.status.success(), "openapi-python-client failed:\n{log}");
    // Every endpoint generated; the only warnings are the model media types the generator
    // has no body kind for (it sends files as octet-stream or multipart, which are listed).
    assert!(!log.contains("will not be generated"), "{log}");
    assert!(!log.contains("Could not find reference"), "{log}");
    let warnings: BTreeSet<&str> = log
        .lines()
        .filter(|l| {
            let l = l.trim();
            !l.is_empty()
                && !l.starts_with("WARNING parsing")
                && !l.starts_with("Generating")
                && !l.starts_with("Warning(s) encountered")
                && !l.starts_with("If you believe")
        })
        .filter(|l| !l.trim_start().starts_with(['{', '}', '"', '[', ']']))
        .collect();
    for w in &warnings {
        assert!(
            w.starts_with("Unsupported content type"),
            "unexpected generator output {w:?}:\n{log}"
        );
    }
    let generated = start.elapsed();

    let server = Server::start(ServiceConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        gpu_workers: GpuWorkers::None,
        decoder: Decoder::Isolated(Isolation::new(env!("CARGO_BIN_EXE_aobake"))),
        ..ServiceConfig::default()
    })
    .expect("the service starts");
    let run = Command::new(python())
        .arg(root.join("tests/support/api_client.py"))
        .arg(server.url(""))
        .arg(dir.path())
        .arg(common::scenes::bunny())
        .output()
        .expect("cannot run python3");
    assert!(
        run.status.success(),
        "the generated client failed:\n{}{}",
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr)
    );
    let out: Value = serde_json::from_slice(&run.stdout).unwrap_or_else(|e| {
        panic!("{e}: {}", String::from_utf8_lossy(&run.stdout));
    });
    assert_eq!(out["job_status"], "succeeded", "{out}");
    assert_eq!(out["job_method"], "paper", "{out}");
    assert_eq!(out["job_points"], 2000, "{out}");
    assert_eq!(out["job_result_magic"], "glTF", "{out}");
    assert_eq!(out["sync_result_magic"], "glTF", "{out}");
    assert_eq!(out["unknown_status"], 415, "{out}");
    eprintln!(
        "generated the client in {:.1} s, drove the service in {:.1} s",
        generated.as_secs_f64(),
        start.elapsed().as_secs_f64() - generated.as_secs_f64()
    );
    server.shutdown().unwrap();
}
