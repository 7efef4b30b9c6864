//! The hostile models that used to abort the server or blow its memory (found on main
//! 3f67055, issue "hostile input never takes the service down"), sent as an operator's
//! attacker would: to the real `aobake serve` binary over HTTP on loopback, and to the real
//! `aobake bake`. Each gets one clear 4xx problem (or one line and exit 1), the server stays
//! up and serves the next bake, and its peak memory stays bounded by the configured limits.
//! The connection rows (slow headers, slow uploads, shutdown with partial requests) are in
//! tests/service.rs; the CLI file rows (symlinked buffers, planted temp files) in tests/cli.rs.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use common::cli::{aobake, assert_refused};
use common::hostile;

type Case = (&'static str, (Vec<u8>, &'static str, &'static str));

/// Every row: its name and (bytes, extension, content type).
fn cases() -> Vec<Case> {
    vec![
        (
            "LAZ chunk table of 2^32-1 chunks",
            hostile::laz_huge_chunk_table(),
        ),
        ("E57 of 0-bit fields", hostile::e57_zero_bit_fields()),
        (
            "usda prims nested 2000 deep",
            hostile::usda_nested_prims(2000),
        ),
        (
            "usda dictionary nested 2000 deep",
            hostile::usda_nested_dictionary(2000),
        ),
        (
            "LAZ of 60 M identical points",
            hostile::laz_60m_identical_points(),
        ),
        (
            "usdz whose layer inflates to 256 MiB",
            hostile::usdz_inflating_to(256 << 20),
        ),
    ]
}

/// `aobake serve` on a free port; killed on drop.
struct Serve {
    child: Child,
    base: String,
}

impl Serve {
    fn start() -> Serve {
        let mut child = Command::new(env!("CARGO_BIN_EXE_aobake"))
            .args(["serve", "--listen", "127.0.0.1:0", "--gpu-workers", "none"])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("aobake serve starts");
        let mut line = String::new();
        BufReader::new(child.stdout.take().expect("stdout"))
            .read_line(&mut line)
            .expect("the address is announced");
        let base = line.trim().rsplit(' ').next().unwrap_or("").to_string();
        assert!(base.starts_with("http://127.0.0.1:"), "{line}");
        Serve { child, base }
    }

    /// The process's peak resident memory (VmHWM), in MiB.
    fn peak_rss_mib(&self) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id()))
            .expect("the server is alive");
        let kb: u64 = status
            .lines()
            .find_map(|l| l.strip_prefix("VmHWM:"))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .expect("VmHWM");
        kb >> 10
    }

    fn post(&self, path: &str, content_type: &str, body: &[u8]) -> (u16, String, Vec<u8>) {
        let mut r = ureq::post(format!("{}{path}", self.base))
            .header("Content-Type", content_type)
            .config()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(120)))
            .build()
            .send(body)
            .expect("the server answers");
        let ct = r
            .headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string();
        (
            r.status().as_u16(),
            ct,
            r.body_mut()
                .with_config()
                .limit(64 << 20)
                .read_to_vec()
                .unwrap(),
        )
    }
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn small_cloud() -> Vec<u8> {
    let mut s = String::new();
    for i in 0..900 {
        let (x, z) = ((i % 30) as f64 * 0.03, (i / 30) as f64 * 0.03);
        s.push_str(&format!("{x} {} {z}\n", 0.1 * (x * 4.0).sin()));
    }
    s.into_bytes()
}

#[test]
fn every_hostile_model_gets_one_4xx_and_the_server_stays_up_small_and_serving() {
    let serve = Serve::start();
    let before = serve.peak_rss_mib();
    for (name, (bytes, _ext, content_type)) in cases() {
        let (status, ct, body) = serve.post("/v1/bake", content_type, &bytes);
        let text = String::from_utf8_lossy(&body);
        assert!(
            (400..500).contains(&status) && ct == "application/problem+json",
            "{name}: {status} {ct} {text}"
        );
        let problem: serde_json::Value = serde_json::from_slice(&body).expect("problem JSON");
        let detail = problem["detail"].as_str().unwrap_or_default();
        assert!(!detail.is_empty(), "{name}: {problem}");
        // The next bake is served normally, by the same process.
        let (status, ct, body) = serve.post("/v1/bake", "text/plain", &small_cloud());
        assert_eq!(
            (status, ct.as_str()),
            (200, "model/gltf-binary"),
            "after {name}: {}",
            String::from_utf8_lossy(&body)
        );
    }
    // The decoders ran in children: the server itself never held a decoded hostile model.
    // Its own peak stays far under the gigabytes the decode of these files used to take.
    let peak = serve.peak_rss_mib();
    assert!(
        peak < before + 200,
        "peak RSS {peak} MiB (at start {before} MiB)"
    );
    let mut r = ureq::get(format!("{}/metrics", serve.base))
        .call()
        .expect("metrics");
    let metrics = r.body_mut().read_to_string().unwrap();
    for series in [
        r#"aobake_decode_failures_total{format="las",reason="invalid"}"#,
        r#"aobake_decode_failures_total{format="e57",reason="invalid"}"#,
        r#"aobake_decode_failures_total{format="usda",reason="invalid"}"#,
        r#"aobake_decode_failures_total{format="las",reason="too_large"}"#,
        r#"aobake_decode_failures_total{format="usdz",reason="too_large"}"#,
    ] {
        assert!(metrics.contains(series), "no {series} in\n{metrics}");
    }
}

#[test]
fn every_hostile_model_given_to_the_cli_is_one_line_and_exit_1_and_no_file() {
    let dir = tempfile::tempdir().unwrap();
    for (name, (bytes, ext, _)) in cases() {
        let input = dir.path().join(format!("hostile.{ext}"));
        std::fs::write(&input, &bytes).unwrap();
        let output = dir.path().join("out.glb");
        let out = aobake(&[
            "bake",
            input.to_str().unwrap(),
            "-o",
            output.to_str().unwrap(),
        ]);
        assert_eq!(out.status.code(), Some(1), "{name}");
        assert_refused(&out, &output, name);
    }
}
