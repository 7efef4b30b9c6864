//! The isolated decoder (src/sandbox) over real HTTP on loopback and through the real CLI: a
//! decoder that runs out of memory, overflows its stack, runs past its time or crashes fails
//! its job with a clear problem, and the server (its workers, its other jobs) goes on.
//!
//! The limits are set tight so that ordinary models reach them; the hostile models of the
//! issue that found these faults are in tests/hostile.rs.

mod common;

use std::io::Write;
use std::path::Path;
use std::time::Duration;

use aobake::sandbox::{Decoder, Isolation};
use aobake::service::pool::GpuWorkers;
use aobake::service::{Server, ServiceConfig};
use common::cli::{aobake, assert_refused};

const AOBAKE: &str = env!("CARGO_BIN_EXE_aobake");

fn server(isolation: Isolation) -> Server {
    Server::start(ServiceConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        gpu_workers: GpuWorkers::None,
        decoder: Decoder::Isolated(isolation),
        ..ServiceConfig::default()
    })
    .expect("the service starts")
}

struct Resp {
    status: u16,
    content_type: String,
    body: Vec<u8>,
}

impl Resp {
    fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }

    /// Asserts a problem+json of `status` and returns its detail.
    fn problem(&self, status: u16) -> String {
        assert_eq!(
            (self.status, self.content_type.as_str()),
            (status, "application/problem+json"),
            "{}",
            String::from_utf8_lossy(&self.body)
        );
        self.json()["detail"]
            .as_str()
            .unwrap_or_default()
            .to_string()
    }
}

fn request(req: ureq::RequestBuilder<ureq::typestate::WithBody>, body: &[u8]) -> Resp {
    let mut r = req
        .config()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .send(body)
        .expect("the request reaches the service");
    Resp {
        status: r.status().as_u16(),
        content_type: r
            .headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string(),
        body: r.body_mut().read_to_vec().expect("the body reads"),
    }
}

fn bake(s: &Server, content_type: &str, body: &[u8]) -> Resp {
    request(
        ureq::post(s.url("/v1/bake")).header("Content-Type", content_type),
        body,
    )
}

fn metrics(s: &Server) -> String {
    ureq::get(s.url("/metrics"))
        .call()
        .expect("metrics answer")
        .body_mut()
        .read_to_string()
        .expect("metrics read")
}

/// A small height field as xyz text: bakes in well under a second.
fn small_cloud() -> Vec<u8> {
    let mut s = String::new();
    for i in 0..400 {
        let (x, z) = ((i % 20) as f64 * 0.05, (i / 20) as f64 * 0.05);
        let y = 0.1 * (x * 5.0).sin() * (z * 3.0).cos();
        s.push_str(&format!("{x} {y} {z}\n"));
    }
    s.into_bytes()
}

/// An xyz text of `n` points (a few bytes each) whose decode needs tens of bytes per point.
fn big_cloud(n: usize) -> Vec<u8> {
    let mut s = String::with_capacity(n * 12);
    for i in 0..n {
        s.push_str(&format!("{} {} 0\n", i % 1000, i / 1000));
    }
    s.into_bytes()
}

/// After a failed job, the server still bakes.
fn assert_still_bakes(s: &Server) {
    let r = bake(s, "text/plain", &small_cloud());
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(r.content_type, "model/gltf-binary");
}

#[test]
fn a_decoder_past_its_memory_limit_fails_the_job_with_422_and_the_next_bake_runs() {
    let s = server(Isolation {
        memory_bytes: 24 << 20,
        ..Isolation::new(AOBAKE)
    });
    // 2 M points in 14 MB of text: the decoded positions alone (f64) take 48 MB.
    let detail = bake(&s, "text/plain", &big_cloud(2_000_000)).problem(422);
    assert!(detail.contains("memory limit of 24 MiB"), "{detail}");
    assert_still_bakes(&s);
    let m = metrics(&s);
    assert!(
        m.contains(r#"aobake_decode_failures_total{format="xyz",reason="memory"} 1"#),
        "{m}"
    );
}

#[test]
fn a_decoder_that_overflows_its_stack_fails_the_job_with_422_naming_the_stack() {
    // A stack too small for the USD parser's recursion at a depth every bound allows.
    let s = server(Isolation {
        stack_bytes: 32 << 10,
        ..Isolation::new(AOBAKE)
    });
    let mut usda = String::from("#usda 1.0\n");
    let depth = 40;
    for i in 0..depth {
        usda.push_str(&format!("def Xform \"X{i}\" {{\n"));
    }
    usda.push_str("def Points \"P\" { point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)] }\n");
    usda.push_str(&"}\n".repeat(depth));
    let detail = bake(&s, "model/vnd.usda", usda.as_bytes()).problem(422);
    assert!(detail.contains("stack limit"), "{detail}");
    assert_still_bakes(&s);
    assert!(metrics(&s).contains(r#"aobake_decode_failures_total{format="usda",reason="stack"} 1"#));
}

#[test]
fn a_decoder_past_its_time_is_killed_and_the_job_fails_with_422() {
    let s = server(Isolation {
        wall_time: Some(Duration::from_millis(1)),
        ..Isolation::new(AOBAKE)
    });
    let detail = bake(&s, "text/plain", &big_cloud(200_000)).problem(422);
    assert!(detail.contains("time limit of 0.001 s"), "{detail}");
    assert!(
        metrics(&s).contains(r#"aobake_decode_failures_total{format="xyz",reason="wall_time"} 1"#)
    );
}

/// A decoder program whose first child crashes (SIGSEGV) once it is given a job, and whose
/// later children are the real decoder.
fn crashing_decoder(dir: &Path) -> std::path::PathBuf {
    let path = dir.join("decoder.sh");
    let ticket = dir.join("crashed");
    let mut f = std::fs::File::create(&path).unwrap();
    writeln!(
        f,
        "#!/bin/sh\nif mkdir '{}' 2>/dev/null; then head -c 1 >/dev/null; kill -SEGV $$; fi\nexec {AOBAKE} \"$@\"",
        ticket.display()
    )
    .unwrap();
    drop(f);
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).unwrap();
    path
}

#[test]
fn a_decoder_that_crashes_fails_the_job_with_500_and_the_worker_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let s = server(Isolation::new(crashing_decoder(dir.path())));
    let obj = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
    // The crashing child is the first started; a spare started beside it may take the
    // first job, so the crash comes with the first or the second.
    let first = bake(&s, "model/obj", obj);
    let crashed = if first.status == 500 {
        first
    } else {
        assert_eq!(
            first.status,
            200,
            "{}",
            String::from_utf8_lossy(&first.body)
        );
        bake(&s, "model/obj", obj)
    };
    let detail = crashed.problem(500);
    assert!(
        detail.contains("the decoder crashed (signal 11)"),
        "{detail}"
    );
    // The same worker takes the next job.
    assert_still_bakes(&s);
    let m = metrics(&s);
    assert!(
        m.contains(r#"aobake_decode_failures_total{format="obj",reason="crashed"} 1"#),
        "{m}"
    );
    assert!(m.contains(r#"aobake_workers{device="cpu"} 1"#), "{m}");
}

#[test]
fn a_job_cancelled_while_decoding_ends_cancelled_and_its_decoder_is_killed() {
    let dir = tempfile::tempdir().unwrap();
    // A decoder that takes its job and never answers, so the job stays in decode until
    // cancelled; a spare waits in `head` for a job before it writes its pid.
    let path = dir.path().join("slow.sh");
    std::fs::write(
        &path,
        "#!/bin/sh\nhead -c 1 >/dev/null\necho $$ > \"$(dirname \"$0\")/pid\"\nexec sleep 600\n",
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).unwrap();
    let s = server(Isolation::new(&path));
    let r = request(
        ureq::post(s.url("/v1/jobs")).header("Content-Type", "text/plain"),
        &small_cloud(),
    );
    assert_eq!(r.status, 202);
    let id = r.json()["id"].as_str().unwrap().to_string();
    let pid_file = dir.path().join("pid");
    let pid = wait_for("the decoder's pid", || {
        std::fs::read_to_string(&pid_file)
            .ok()
            .filter(|p| p.ends_with('\n'))
    });
    let del = ureq::delete(s.url(&format!("/v1/jobs/{id}")))
        .call()
        .expect("delete answers");
    assert_eq!(del.status().as_u16(), 202);
    wait_for("the job to end cancelled", || {
        let mut r = ureq::get(s.url(&format!("/v1/jobs/{id}"))).call().ok()?;
        let v: serde_json::Value =
            serde_json::from_slice(&r.body_mut().read_to_vec().ok()?).ok()?;
        (v["status"] == "cancelled").then_some(())
    });
    // The child is gone (killed and reaped), not left sleeping.
    let proc = format!("/proc/{}", pid.trim());
    wait_for("the decoder to be gone", || {
        (!Path::new(&proc).exists()).then_some(())
    });
}

fn wait_for<T>(what: &str, mut f: impl FnMut() -> Option<T>) -> T {
    for _ in 0..600 {
        if let Some(v) = f() {
            return v;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("gave up waiting for {what}");
}

#[test]
fn the_cli_decodes_in_a_child_and_a_crash_is_one_line_with_exit_1() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("cloud.xyz");
    std::fs::write(&input, big_cloud(2_000_000)).unwrap();
    let output = dir.path().join("out.glb");
    let out = aobake(&[
        "bake",
        input.to_str().unwrap(),
        "-o",
        output.to_str().unwrap(),
        "--decode-memory",
        &(24u64 << 20).to_string(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert_refused(&out, &output, "a model over the decode memory");
    assert!(stderr.contains("memory limit of 24 MiB"), "{stderr}");
    // The same file bakes in the child with the default budget, and the report says so.
    let report = dir.path().join("report.json");
    let small = dir.path().join("small.xyz");
    std::fs::write(&small, small_cloud()).unwrap();
    let out = aobake(&[
        "bake",
        small.to_str().unwrap(),
        "-o",
        output.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r["stages"][0]["name"], "decode");
    assert_eq!(r["stages"][0]["isolated"], true);
}
