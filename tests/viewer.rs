//! The viewer page at `/viewer` (issue 21): served by the real binary on loopback, driven in
//! headless Chromium by playwright-core (tests/support/viewer_check.mjs), which bakes the
//! bunny through the page with a bearer token and reads the canvas. Also: the committed
//! bundle is what `viewer/` builds, and the page is served without the token.
//!
//! Needs Node.js, `npm ci` in tests/support (playwright-core) and in viewer (esbuild, three),
//! and Chromium (`/usr/bin/chromium`, or `AOBAKE_CHROMIUM`); each missing part is a printed
//! skip, or a failure under `AOBAKE_REQUIRE_BROWSER=1` (CI).

mod common;

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use serde_json::Value;

use common::stats::spearman;

fn repo(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// `None` (and a printed reason) when a part is missing and not required.
fn skip(reason: &str) -> Option<()> {
    if std::env::var("AOBAKE_REQUIRE_BROWSER").is_ok_and(|v| v == "1") {
        panic!("the viewer test is required (AOBAKE_REQUIRE_BROWSER=1) but {reason}");
    }
    eprintln!("skipping the viewer test: {reason}");
    None
}

fn node() -> Option<String> {
    let node = std::env::var("AOBAKE_NODE").unwrap_or_else(|_| "node".into());
    match Command::new(&node).arg("--version").output() {
        Ok(out) if out.status.success() => Some(node),
        _ => skip(&format!("{node} (Node.js) is not on PATH")).map(|()| node),
    }
}

fn chromium() -> Option<String> {
    let path = std::env::var("AOBAKE_CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    if Path::new(&path).is_file() {
        Some(path)
    } else {
        skip(&format!("no Chromium at {path} (apt install chromium)")).map(|()| path)
    }
}

fn installed(dir: &str, package: &str) -> Option<()> {
    if repo(dir).join("node_modules").join(package).is_dir() {
        Some(())
    } else {
        skip(&format!(
            "{package} is not installed (npm ci --prefix {dir})"
        ))
    }
}

/// `aobake serve` on a free loopback port, with the test hooks and a token file.
struct Server {
    child: Child,
    base: String,
    _data: tempfile::TempDir,
}

impl Server {
    fn start(token: &str) -> Server {
        let data = tempfile::tempdir().unwrap();
        let tokens = data.path().join("tokens.txt");
        std::fs::write(&tokens, format!("{token}\n")).unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_aobake"))
            .args([
                "serve",
                "--listen",
                "127.0.0.1:0",
                "--test-hooks",
                "--auth-tokens",
            ])
            .arg(&tokens)
            .arg("--data-dir")
            .arg(data.path().join("data"))
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let base = line.trim().rsplit(' ').next().unwrap_or("").to_string();
        assert!(
            base.starts_with("http://127.0.0.1:"),
            "serve printed {line:?}"
        );
        Server {
            child,
            base,
            _data: data,
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn get(url: &str, encoding: &str) -> (u16, Vec<(String, String)>, Vec<u8>) {
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into();
    let mut resp = agent
        .get(url)
        .header("accept-encoding", encoding)
        .call()
        .unwrap();
    let headers = resp
        .headers()
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_str().unwrap_or("").to_string()))
        .collect();
    let mut body = Vec::new();
    resp.body_mut().as_reader().read_to_end(&mut body).unwrap();
    (resp.status().as_u16(), headers, body)
}

fn header<'a>(headers: &'a [(String, String)], name: &str) -> Option<&'a str> {
    headers
        .iter()
        .find(|(k, _)| k.eq_ignore_ascii_case(name))
        .map(|(_, v)| v.as_str())
}

#[test]
fn the_page_and_its_bundle_are_served_without_the_token() {
    let server = Server::start("s3cret-viewer-token");
    let (status, headers, body) = get(&format!("{}/viewer", server.base), "identity");
    assert_eq!(status, 200);
    assert!(header(&headers, "content-type")
        .unwrap()
        .starts_with("text/html"));
    let html = String::from_utf8(body).unwrap();
    assert!(html.contains("src=\"/viewer/viewer.js\""), "{html}");
    let csp = header(&headers, "content-security-policy").unwrap();
    assert!(csp.contains("script-src 'self'"), "{csp}");

    let committed = std::fs::read(repo("viewer/dist/viewer.js")).unwrap();
    let (status, headers, plain) = get(&format!("{}/viewer/viewer.js", server.base), "identity");
    assert_eq!(status, 200);
    assert_eq!(plain, committed);
    assert!(header(&headers, "content-type")
        .unwrap()
        .starts_with("text/javascript"));
    let (status, headers, gzip) = get(&format!("{}/viewer/viewer.js", server.base), "gzip");
    assert_eq!(status, 200);
    assert_eq!(header(&headers, "content-encoding"), Some("gzip"));
    assert!(gzip.len() < plain.len() / 2);
    // The API itself still needs the token.
    let (status, _, _) = get(&format!("{}/v1/jobs/0", server.base), "identity");
    assert_eq!(status, 401);
}

#[test]
fn the_committed_bundle_is_what_the_sources_build() {
    let Some(node) = node() else { return };
    let Some(()) = installed("viewer", "esbuild") else {
        return;
    };
    let out = tempfile::tempdir().unwrap();
    let built = out.path().join("viewer.js");
    let run = Command::new(&node)
        .arg(repo("viewer/build.mjs"))
        .arg(&built)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let committed = std::fs::read(repo("viewer/dist/viewer.js")).unwrap();
    assert!(
        std::fs::read(&built).unwrap() == committed,
        "viewer/dist/viewer.js is stale: run `node viewer/build.mjs` and commit it"
    );
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// The canvas shows the bake: covered, and darker where the AO is low.
fn assert_shows_the_ao(m: &Value, what: &str) {
    let covered = m["covered"].as_f64().unwrap();
    assert!(covered > 0.05, "{what}: only {covered} of the canvas drawn");
    let (ao, lum) = (floats(&m["ao"]), floats(&m["luminance"]));
    assert!(ao.len() > 300, "{what}: {} facing points in view", ao.len());
    let rho = spearman(&ao, &lum);
    eprintln!(
        "{what}: {covered:.3} covered, {} points, Spearman {rho:.3}",
        ao.len()
    );
    assert!(rho > 0.5, "{what}: Spearman(AO, luminance) = {rho}");
    let mut order: Vec<usize> = (0..ao.len()).collect();
    order.sort_by(|&a, &b| ao[a].total_cmp(&ao[b]));
    let tenth = ao.len() / 10;
    let mean = |ids: &[usize]| ids.iter().map(|&i| lum[i]).sum::<f64>() / ids.len() as f64;
    let (dark, open) = (mean(&order[..tenth]), mean(&order[ao.len() - tenth..]));
    assert!(
        dark + 0.1 < open,
        "{what}: lowest-AO tenth {dark}, highest {open}"
    );
}

/// The report without the per-point arrays, for failure messages.
fn summary(report: &Value) -> String {
    let mut short = report.clone();
    for key in ["baked", "ao", "input", "small", "reopened_ao"] {
        if let Some(m) = short.get_mut(key).and_then(Value::as_object_mut) {
            m.remove("ao");
            m.remove("luminance");
        }
    }
    short.to_string()
}

#[test]
fn the_viewer_bakes_the_bunny_and_draws_its_ao() {
    let Some(node) = node() else { return };
    let Some(browser) = chromium() else { return };
    let Some(()) = installed("tests/support", "playwright-core") else {
        return;
    };
    let token = "s3cret-viewer-token";
    let server = Server::start(token);
    let out = Command::new(&node)
        .arg(repo("tests/support/viewer_check.mjs"))
        .arg(&server.base)
        .arg(repo("assets/bunny.ply"))
        .arg(&browser)
        .arg(token)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "viewer_check.mjs: {}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(
        report["errors"],
        serde_json::json!([]),
        "{}",
        summary(&report)
    );
    let refused = report["without_token"].as_str().unwrap();
    assert!(refused.starts_with("401"), "{refused}");
    assert_eq!(
        report["saw_running"], true,
        "the page never showed the running job"
    );
    let status = report["status"].as_str().unwrap();
    assert!(
        status.starts_with("succeeded: 20000 points, horizon"),
        "{status}"
    );
    assert_eq!(report["progress"], 1.0);
    assert_eq!(report["shown"], report["job"]);

    assert_shows_the_ao(&report["ao"], "the _AO channel");
    // No input colours: the baked colour is the brightness, which is the AO at value 1.
    assert_shows_the_ao(&report["baked"], "the baked channel");
    let input = floats(&report["input"]["luminance"]);
    let white = input.iter().filter(|&&l| l > 0.95).count();
    assert!(
        white * 10 > input.len() * 9,
        "the input channel is not the bunny's white"
    );
    let small = report["small"]["covered"].as_f64().unwrap();
    assert!(small < report["ao"]["covered"].as_f64().unwrap());

    assert_eq!(report["reopened"], report["job"]);
    assert_shows_the_ao(&report["reopened_ao"], "the job opened by its id");
}
