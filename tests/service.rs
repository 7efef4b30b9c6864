//! The HTTP service over real HTTP on loopback (SPEC section 7): a server on 127.0.0.1:0 per
//! test, a real client (ureq). No test asserts a timing; waits are polls with a generous bound.

mod common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use aobake::sandbox::{Decoder, Isolation};
use aobake::service::pool::GpuWorkers;
use aobake::service::{Server, ServiceConfig};
use common::{glb, validator};
use serde_json::Value;

const XYZ: &str = "text/plain";
const PLY: &str = "application/x-ply";

/// The job store of every server here: a fresh SQLite file (the default), or with
/// `AOBAKE_TEST_QUEUE=postgres` a fresh database of one throwaway PostgreSQL cluster, so that
/// the SPEC section 7 tests run on both engines (CI runs both).
fn test_store() -> Option<aobake::store::StoreConfig> {
    if std::env::var("AOBAKE_TEST_QUEUE").ok()? != "postgres" {
        return None;
    }
    let pg = common::servers::Postgres::shared()
        .expect("AOBAKE_TEST_QUEUE=postgres needs PostgreSQL (apt-get install -y postgresql)");
    // Inside the cluster's folder, removed with it at exit.
    let blobs = pg.dir().join(format!("blobs-{}", uuid::Uuid::new_v4()));
    Some(aobake::store::StoreConfig {
        queue: pg.fresh_database(),
        blobs: blobs.display().to_string(),
        max_attempts: 3,
        lease: Duration::from_secs(10),
    })
}

fn config() -> ServiceConfig {
    ServiceConfig {
        store: test_store(),
        listen: "127.0.0.1:0".parse().unwrap(),
        test_hooks: true,
        // The same pool whatever GPUs the machine has; the GPU workers have their own tests.
        gpu_workers: GpuWorkers::None,
        // Every model decoded the way `aobake serve` decodes it: in a child of the real binary.
        decoder: Decoder::Isolated(Isolation::new(env!("CARGO_BIN_EXE_aobake"))),
        ..ServiceConfig::default()
    }
}

fn start(config: ServiceConfig) -> Server {
    Server::start(config).expect("the service starts")
}

/// A response, read whole.
struct Resp {
    status: u16,
    headers: ureq::http::HeaderMap,
    body: Vec<u8>,
}

impl Resp {
    fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| {
            panic!(
                "{} is not JSON ({e}): {}",
                self.status,
                String::from_utf8_lossy(&self.body)
            )
        })
    }

    fn header(&self, name: &str) -> Option<&str> {
        self.headers.get(name).and_then(|v| v.to_str().ok())
    }

    /// Asserts an RFC 9457 problem with this status, and returns it.
    fn problem(&self, status: u16) -> Value {
        assert_eq!(
            self.status,
            status,
            "expected {status}, got {}: {}",
            self.status,
            String::from_utf8_lossy(&self.body)
        );
        assert_eq!(
            self.header("content-type"),
            Some("application/problem+json")
        );
        let p = self.json();
        assert_eq!(p["status"], status);
        for key in ["type", "title", "detail"] {
            assert!(p[key].is_string(), "problem without {key}: {p}");
        }
        p
    }
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(180)))
        .build()
        .into()
}

fn finish(resp: Result<ureq::http::Response<ureq::Body>, ureq::Error>) -> Resp {
    let mut resp = resp.expect("the request reaches the service");
    let status = resp.status().as_u16();
    let headers = resp.headers().clone();
    let body = resp
        .body_mut()
        .with_config()
        .limit(256 << 20)
        .read_to_vec()
        .expect("the body reads");
    // Every response carries a request id (SPEC: tracing with a request id on every response).
    assert!(
        headers.get("x-request-id").is_some(),
        "no x-request-id on a {status} response"
    );
    Resp {
        status,
        headers,
        body,
    }
}

fn get(url: &str) -> Resp {
    finish(agent().get(url).call())
}

fn delete(url: &str) -> Resp {
    finish(agent().delete(url).call())
}

fn post(url: &str, content_type: Option<&str>, body: &[u8]) -> Resp {
    let mut req = agent().post(url);
    if let Some(ct) = content_type {
        req = req.header("Content-Type", ct);
    }
    finish(req.send(body))
}

fn post_auth(url: &str, token: Option<&str>, body: &[u8]) -> Resp {
    let mut req = agent().post(url).header("Content-Type", XYZ);
    if let Some(t) = token {
        req = req.header("Authorization", &format!("Bearer {t}"));
    }
    finish(req.send(body))
}

/// A bumpy height field of about `n` points, as xyz text (positions only: normals are estimated).
fn cloud(n: usize) -> Vec<u8> {
    let side = (n as f64).sqrt().ceil() as usize;
    let mut s = String::new();
    for i in 0..n {
        let (x, z) = ((i % side) as f64 * 0.01, (i / side) as f64 * 0.01);
        let y = 0.05 * (x * 9.0).sin() * (z * 7.0).cos() + 0.001 * ((i * 7919) % 13) as f64;
        s.push_str(&format!("{x} {y} {z}\n"));
    }
    s.into_bytes()
}

fn bunny() -> Vec<u8> {
    std::fs::read(common::scenes::bunny()).unwrap()
}

/// Submits a job and returns its id.
fn submit(server: &Server, query: &str, ct: &str, body: &[u8]) -> String {
    let r = post(&server.url(&format!("/v1/jobs{query}")), Some(ct), body);
    assert_eq!(
        r.status,
        202,
        "submit: {}",
        String::from_utf8_lossy(&r.body)
    );
    let v = r.json();
    let id = v["id"].as_str().unwrap().to_string();
    assert_eq!(v["status"], "queued");
    assert_eq!(
        r.header("location"),
        Some(format!("/v1/jobs/{id}").as_str())
    );
    // UUID v4: version nibble 4, variant 10xx.
    let u = uuid::Uuid::parse_str(&id).unwrap();
    assert_eq!(u.get_version_num(), 4, "{id} is not a UUID v4");
    id
}

/// Polls the job until `done(status)` holds (at most two minutes); returns its last view.
fn poll(server: &Server, id: &str, done: impl Fn(&str) -> bool) -> Value {
    let until = Instant::now() + Duration::from_secs(120);
    let mut last_progress = 0.0;
    loop {
        let r = get(&server.url(&format!("/v1/jobs/{id}")));
        assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
        let v = r.json();
        let p = v["progress"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&p), "progress {p}");
        assert!(
            p >= last_progress,
            "progress went back: {last_progress} -> {p}"
        );
        last_progress = p;
        if done(v["status"].as_str().unwrap()) {
            return v;
        }
        assert!(Instant::now() < until, "job {id} stuck: {v}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn finished(s: &str) -> bool {
    matches!(s, "succeeded" | "failed" | "cancelled")
}

fn write_tmp(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// The asset is a valid glTF of `points` points (Khronos validator, then our reader for GLB,
/// the POSITION accessor's count for glTF JSON).
fn assert_asset(bytes: &[u8], name: &str, points: usize) {
    let dir = tempfile::tempdir().unwrap();
    let path = write_tmp(dir.path(), name, bytes);
    validator::assert_valid(&path);
    if name.ends_with(".glb") {
        let b = glb::read(&path);
        assert_eq!(b.positions.len(), points);
        assert!(b
            .ao
            .iter()
            .all(|a| a.is_finite() && (0.0..=1.0).contains(a)));
    } else {
        let doc: Value = serde_json::from_slice(bytes).unwrap();
        let position = &doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"];
        let count = &doc["accessors"][position.as_u64().unwrap() as usize]["count"];
        assert_eq!(count.as_u64(), Some(points as u64));
    }
}

/// Sends raw bytes (for bodies a well-behaved client would not send) and reads the answer to
/// the end: (status, the whole response as text).
fn raw(server: &Server, request: &[u8]) -> (u16, String) {
    use std::io::{Read, Write};
    let mut tcp = std::net::TcpStream::connect(server.addr).unwrap();
    tcp.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    // The server may answer and close before taking all of it: that is the point.
    let _ = tcp.write_all(request);
    let mut out = Vec::new();
    let _ = tcp.read_to_end(&mut out);
    let text = String::from_utf8_lossy(&out).to_string();
    let status = text
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    assert!(
        text.to_ascii_lowercase().contains("x-request-id:"),
        "no request id: {text}"
    );
    (status, text)
}

#[test]
fn ops_endpoints_answer() {
    let s = start(config());
    for path in ["/livez", "/healthz"] {
        let r = get(&s.url(path));
        assert_eq!(r.status, 200);
        assert_eq!(r.json()["status"], "ok");
    }
    let r = get(&s.url("/readyz"));
    assert_eq!(r.status, 200);
    let v = r.json();
    assert_eq!(v["ready"], true);
    assert_eq!(v["devices"][0]["name"], "cpu");
    assert!(v["devices"][0]["workers"].as_u64().unwrap() >= 1);

    // One job, so the duration histogram and the points counter have samples.
    let r = post(&s.url("/v1/bake"), Some(XYZ), &cloud(500));
    assert_eq!(r.status, 200);
    let r = get(&s.url("/metrics"));
    assert_eq!(r.status, 200);
    let text = String::from_utf8(r.body).unwrap();
    for needle in [
        "aobake_jobs_total{outcome=\"succeeded\"} 1",
        // No method named: the CLI's default, horizon.
        "aobake_job_duration_seconds_bucket{method=\"horizon\",device=\"cpu\",le=\"0.005\"}",
        "aobake_job_duration_seconds_count{method=\"horizon\",device=\"cpu\"} 1",
        "aobake_queue_depth 0",
        "aobake_points_total 500",
    ] {
        assert!(text.contains(needle), "no {needle:?} in:\n{text}");
    }

    let r = get(&s.url("/openapi.json"));
    assert_eq!(r.status, 200);
    let doc = r.json();
    assert_eq!(doc["openapi"], "3.1.0");

    // Unknown routes and methods are problems too.
    get(&s.url("/v2/nothing")).problem(404);
    finish(agent().put(&s.url("/livez")).send(&b""[..])).problem(405);
    s.shutdown().unwrap();
}

#[test]
fn the_committed_openapi_document_is_the_generated_one() {
    let generated = aobake::service::openapi().to_yaml().unwrap();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi/openapi.yaml");
    if std::env::var("AOBAKE_UPDATE_OPENAPI").is_ok_and(|v| v == "1") {
        std::fs::write(&path, &generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "openapi/openapi.yaml differs from the routes' annotations; regenerate it with \
         AOBAKE_UPDATE_OPENAPI=1 cargo test --test service the_committed_openapi"
    );
}

/// Every operation of the served document exists on the live server and answers one of the
/// statuses the document lists for it; and the document's query parameters are the CLI's
/// option names.
#[test]
fn the_live_routes_and_the_document_agree() {
    let s = start(config());
    let doc = get(&s.url("/openapi.json")).json();
    let paths = doc["paths"].as_object().unwrap();
    let expected = [
        "/v1/jobs",
        "/v1/jobs/{id}",
        "/v1/jobs/{id}/result",
        "/v1/bake",
        "/livez",
        "/healthz",
        "/readyz",
        "/metrics",
        "/openapi.json",
    ];
    let mut listed: Vec<&str> = paths.keys().map(String::as_str).collect();
    listed.sort_unstable();
    let mut want = expected.to_vec();
    want.sort_unstable();
    assert_eq!(listed, want);

    // A real job id, so the id routes answer from a job rather than 404.
    let id = submit(&s, "", XYZ, &cloud(300));
    poll(&s, &id, finished);
    let mut operations = 0;
    for (path, item) in paths {
        for (method, op) in item.as_object().unwrap() {
            let url = s.url(&path.replace("{id}", &id));
            let r = match method.as_str() {
                "get" => get(&url),
                "post" => post(&url, Some(XYZ), &cloud(300)),
                // Last: it deletes the job the other routes use.
                "delete" => continue,
                other => panic!("unexpected method {other} for {path}"),
            };
            let documented: Vec<&String> = op["responses"].as_object().unwrap().keys().collect();
            assert!(
                documented.iter().any(|c| **c == r.status.to_string()),
                "{method} {path} answered {}, documented: {documented:?}",
                r.status
            );
            operations += 1;
        }
    }
    let r = delete(&s.url(&format!("/v1/jobs/{id}")));
    let documented = doc["paths"]["/v1/jobs/{id}"]["delete"]["responses"]
        .as_object()
        .unwrap();
    assert!(documented.contains_key(&r.status.to_string()));
    assert_eq!(operations + 1, 10);

    let mut params: Vec<String> = doc["paths"]["/v1/jobs"]["post"]["parameters"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            assert_eq!(p["in"], "query");
            p["name"].as_str().unwrap().to_string()
        })
        .collect();
    params.sort();
    let mut names: Vec<String> = aobake::options::BakeParams::names()
        .iter()
        .cloned()
        .chain(["output".to_string(), "format".to_string()])
        .collect();
    names.sort();
    assert_eq!(params, names);
}

#[test]
fn a_job_is_polled_to_succeeded_and_its_result_is_valid_gltf() {
    let s = start(config());
    let id = submit(&s, "?points=4000&seed=3", PLY, &bunny());
    let v = poll(&s, &id, finished);
    assert_eq!(v["status"], "succeeded", "{v}");
    assert_eq!(v["progress"], 1.0);
    let report = &v["report"];
    // The service's defaults are the CLI's (a regression: the service defaulted to paper).
    assert_eq!(report["method"], "horizon");
    assert_eq!(report["device"], "cpu");
    assert_eq!(report["points"], 4000);
    let stages: Vec<&str> = report["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(stages.first(), Some(&"decode"));
    assert_eq!(stages.last(), Some(&"encode"));
    assert!(v.get("error").is_none());

    let r = get(&s.url(&format!("/v1/jobs/{id}/result")));
    assert_eq!(r.status, 200);
    assert_eq!(r.header("content-type"), Some("model/gltf-binary"));
    assert_asset(&r.body, "job.glb", 4000);

    // The same through the synchronous route, as embedded-buffer glTF JSON.
    let r = post(
        &s.url("/v1/bake?points=3000&output=gltf"),
        Some(PLY),
        &bunny(),
    );
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(r.header("content-type"), Some("model/gltf+json"));
    assert_asset(&r.body, "sync.gltf", 3000);

    // Point input keeps its points.
    let r = post(&s.url("/v1/bake"), Some(XYZ), &cloud(2000));
    assert_eq!(r.status, 200);
    assert_asset(&r.body, "cloud.glb", 2000);
}

#[test]
fn bad_requests_get_the_spec_statuses_as_problem_json() {
    let s = start(ServiceConfig {
        max_body: 64 << 10,
        max_points: 3000,
        ..config()
    });
    let body = cloud(400);
    let bake = |query: &str, ct: Option<&str>, body: &[u8]| {
        post(&s.url(&format!("/v1/bake{query}")), ct, body)
    };
    // 400: unknown method or effect, negative radius, value outside [0, 1], unknown option.
    for q in [
        "?method=magic",
        "?effects=ao,sparkles",
        "?radius=-1",
        // Both radii (the CLI refuses the pair; the API took the last one).
        "?radius=1&radius-scale=2",
        "?value=1.5",
        "?value=-0.1",
        "?colour=red",
        "?output=png",
        "?test-hook=explode",
    ] {
        let p = bake(q, Some(XYZ), &body).problem(400);
        assert_eq!(p["type"], "urn:aobake:problem:bad-option", "{q}");
        // The jobs route checks the same before queueing.
        post(&s.url(&format!("/v1/jobs{q}")), Some(XYZ), &body).problem(400);
    }
    // 413: a body over --max-body, declared (refused before it is read) or streamed
    // (refused once past the limit); points over --max-points, asked or decoded.
    let (status, text) = raw(
        &s,
        format!(
            "POST /v1/bake HTTP/1.1\r\nHost: x\r\nContent-Type: text/plain\r\n\
             Content-Length: {}\r\nConnection: close\r\n\r\n",
            1u64 << 40
        )
        .as_bytes(),
    );
    assert_eq!(status, 413, "{text}");
    assert!(text.contains("urn:aobake:problem:too-large"), "{text}");
    let mut chunked = b"POST /v1/bake HTTP/1.1\r\nHost: x\r\nContent-Type: text/plain\r\n\
        Transfer-Encoding: chunked\r\nConnection: close\r\n\r\n"
        .to_vec();
    let chunk = vec![b' '; (64 << 10) + 1];
    chunked.extend_from_slice(format!("{:x}\r\n", chunk.len()).as_bytes());
    chunked.extend_from_slice(&chunk);
    chunked.extend_from_slice(b"\r\n0\r\n\r\n");
    let (status, text) = raw(&s, &chunked);
    assert_eq!(status, 413, "{text}");
    let triangle = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
    bake("?points=3001", Some("model/obj"), triangle).problem(413);
    // Errors found before the body is used still let a large body be sent whole.
    bake("?method=magic", Some(PLY), &vec![b' '; 60 << 10]).problem(400);
    bake("", Some(XYZ), &cloud(3001)).problem(413);
    // 415: no Content-Type, an unknown one.
    bake("", None, &body).problem(415);
    bake("", Some("image/png"), &body).problem(415);
    // 422: a known format whose bytes are not that format.
    bake("", Some("model/vnd.usda"), &body).problem(422);
    bake("", Some("model/vnd.usdz+zip"), &body).problem(422);
    bake("", Some("application/vnd.las"), &body).problem(422);
    bake("", Some("application/e57"), &body).problem(422);
    // 422: unreadable bytes, NaN coordinates, out-of-range indices.
    bake("", Some(PLY), b"ply\nformat nonsense\n").problem(422);
    bake("", Some("model/gltf-binary"), b"glTF\x02\0\0\0garbage").problem(422);
    bake("", Some(XYZ), b"0 0 0\n1 nan 0\n0 1 0\n").problem(422);
    // A cloud wider than f32's squared distances: a worker panicked (500) before.
    bake(
        "",
        Some(XYZ),
        b"-3e38 -3e38 0\n3e38 -3e38 0\n0 3e38 0\n0 0 1\n",
    )
    .problem(422);
    bake(
        "",
        Some("model/obj"),
        b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n",
    )
    .problem(422);
    // The same model failing as a job: the job fails with the problem in `error`.
    let id = submit(&s, "", XYZ, b"0 0 0\n1 inf 0\n0 1 0\n");
    let v = poll(&s, &id, finished);
    assert_eq!(v["status"], "failed");
    assert_eq!(v["error"]["status"], 422);
    get(&s.url(&format!("/v1/jobs/{id}/result"))).problem(409);
    // 404: unknown and malformed ids.
    let unknown = uuid::Uuid::new_v4();
    get(&s.url(&format!("/v1/jobs/{unknown}"))).problem(404);
    get(&s.url(&format!("/v1/jobs/{unknown}/result"))).problem(404);
    delete(&s.url(&format!("/v1/jobs/{unknown}"))).problem(404);
    get(&s.url("/v1/jobs/1")).problem(404);
    // A bad request never takes a worker down.
    let r = bake("", Some(XYZ), &body);
    assert_eq!(r.status, 200);
}

/// A multipart part: name, file name, Content-Type, bytes.
type Part<'a> = (&'a str, Option<&'a str>, Option<&'a str>, &'a [u8]);

/// A multipart/form-data body of these parts, and its Content-Type.
fn multipart(parts: &[Part]) -> (String, Vec<u8>) {
    let boundary = "aobake-test-boundary";
    let mut body = Vec::new();
    for (name, file, ct, bytes) in parts {
        body.extend_from_slice(format!("--{boundary}\r\n").as_bytes());
        let mut disposition = format!("Content-Disposition: form-data; name=\"{name}\"");
        if let Some(file) = file {
            disposition.push_str(&format!("; filename=\"{file}\""));
        }
        body.extend_from_slice(format!("{disposition}\r\n").as_bytes());
        if let Some(ct) = ct {
            body.extend_from_slice(format!("Content-Type: {ct}\r\n").as_bytes());
        }
        body.extend_from_slice(b"\r\n");
        body.extend_from_slice(bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

/// Issue 19: bodies as generated clients send them. `application/octet-stream` with the format
/// recognised from the bytes or named by `format` (which also overrides a model type), and
/// multipart with one part, under the same limits as a raw body; a 405 is problem+json with
/// `Allow`.
#[test]
fn octet_stream_and_multipart_bodies_bake_with_the_format_named_or_recognised() {
    const OCTET: &str = "application/octet-stream";
    let s = start(ServiceConfig {
        max_body: 4 << 20,
        ..config()
    });
    let bake = |query: &str, ct: Option<&str>, body: &[u8]| {
        post(&s.url(&format!("/v1/bake{query}")), ct, body)
    };
    // Recognised: PLY by its magic, XYZ and OBJ by their first statement.
    let ply = bunny();
    let r = bake("?points=1000", Some(OCTET), &ply);
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_asset(&r.body, "sniffed-ply.glb", 1000);
    let r = bake("", Some(OCTET), &cloud(500));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_asset(&r.body, "sniffed-xyz.glb", 500);
    let triangle = b"# a triangle\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
    let r = bake("?points=300", Some(OCTET), triangle);
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    // Named: `format` for bytes that show nothing, and over a model type (and a missing one).
    let p = bake("", Some(OCTET), b"\x89PNG\r\n\x1a\n").problem(415);
    assert!(p["detail"].as_str().unwrap().contains("`format`"), "{p}");
    let r = bake("?points=300&format=obj", Some("text/plain"), triangle);
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let r = bake("?format=xyz", None, &cloud(400));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    // The named format is the one read: these bytes are no E57.
    bake("?format=e57", Some(OCTET), &ply).problem(422);
    let p = bake("?format=png", Some(OCTET), &ply).problem(400);
    assert!(p["detail"].as_str().unwrap().contains("laz"), "{p}");

    // Multipart: the part's file name, its own type, its bytes; `format` over all of them.
    for (file, ct) in [
        (Some("bunny.ply"), None),
        (None, Some("application/x-ply")),
        (Some("blob"), Some(OCTET)),
    ] {
        let (mct, body) = multipart(&[("file", file, ct, &ply)]);
        let r = bake("?points=800", Some(&mct), &body);
        assert_eq!(
            r.status,
            200,
            "{file:?} {ct:?}: {}",
            String::from_utf8_lossy(&r.body)
        );
        assert_asset(&r.body, "multipart.glb", 800);
    }
    let (mct, body) = multipart(&[("file", Some("cloud.ply"), None, &cloud(300))]);
    let r = bake("?format=xyz", Some(&mct), &body);
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    // As a job, fetched as bytes when the client asks for them.
    let (mct, body) = multipart(&[("model", Some("bunny.ply"), None, &ply)]);
    let id = submit(&s, "?points=700", &mct, &body);
    assert_eq!(poll(&s, &id, finished)["status"], "succeeded");
    let r = finish(
        agent()
            .get(&s.url(&format!("/v1/jobs/{id}/result")))
            .header("Accept", OCTET)
            .call(),
    );
    assert_eq!(r.header("content-type"), Some(OCTET));
    assert_asset(&r.body, "job.glb", 700);
    let r = get(&s.url(&format!("/v1/jobs/{id}/result")));
    assert_eq!(r.header("content-type"), Some("model/gltf-binary"));
    // Refused: two parts, no part, no boundary, a malformed body; over --max-body.
    let (mct, body) = multipart(&[("file", None, None, &ply), ("more", None, None, b"x")]);
    bake("", Some(&mct), &body).problem(400);
    let (mct, body) = multipart(&[]);
    bake("", Some(&mct), &body).problem(400);
    bake("", Some("multipart/form-data"), &ply).problem(400);
    bake("", Some("multipart/form-data; boundary=zz"), &ply).problem(400);
    let big = vec![b'0'; (4 << 20) + 1];
    // Streamed without a length, past the limit (a declared one is refused unread, as for
    // any body).
    let (mct, body) = multipart(&[("file", Some("big.xyz"), None, &big)]);
    let mut chunked = format!(
        "POST /v1/bake HTTP/1.1\r\nHost: x\r\nContent-Type: {mct}\r\n\
         Transfer-Encoding: chunked\r\nConnection: close\r\n\r\n"
    )
    .into_bytes();
    for piece in body.chunks(64 << 10) {
        chunked.extend_from_slice(format!("{:x}\r\n", piece.len()).as_bytes());
        chunked.extend_from_slice(piece);
        chunked.extend_from_slice(b"\r\n");
    }
    chunked.extend_from_slice(b"0\r\n\r\n");
    let (status, text) = raw(&s, &chunked);
    assert_eq!(status, 413, "{text}");

    // 405, documented on every operation: problem+json with the path's methods.
    let r = finish(agent().put(&s.url("/v1/bake")).send(&b""[..]));
    assert_eq!(r.header("allow"), Some("POST"));
    r.problem(405);
    // A bad request never takes a worker down.
    let r = bake("", Some(OCTET), &cloud(300));
    assert_eq!(r.status, 200);
}

/// USD in, USD and PLY out (issue 6): the media types, `output` on both routes, the result's
/// Content-Type, and the values read back.
#[test]
fn usd_in_and_usd_ply_out_over_http() {
    let s = start(config());
    let mut usda = String::from(
        "#usda 1.0\n(\n    upAxis = \"Z\"\n)\ndef Points \"P\"\n{\n    point3f[] points = [",
    );
    for i in 0..300 {
        let (x, y) = (f64::from(i % 20) * 0.05, f64::from(i / 20) * 0.05);
        usda.push_str(&format!("({x}, {y}, {}), ", 0.1 * (x * 4.0).sin()));
    }
    usda.push_str("]\n    double3 xformOp:translate = (1000000, 0, 0)\n    uniform token[] xformOpOrder = [\"xformOp:translate\"]\n}\n");
    let body = usda.into_bytes();
    // Synchronous, USD text out.
    let r = post(
        &s.url("/v1/bake?output=usda"),
        Some("model/vnd.usda"),
        &body,
    );
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(r.header("content-type"), Some("model/vnd.usda"));
    let scene = aobake::io::usd_in::read(&r.body, aobake::io::usd_in::Kind::Text).unwrap();
    assert_eq!(scene.len(), 300);
    assert!(
        (scene.origin.x - 1.0e6 - 0.475).abs() < 1e-6,
        "{}",
        scene.origin
    );
    assert_eq!(scene.up, Some(aobake::scene::UpAxis::Z));
    // A job whose result is a USDZ package, and one whose result is PLY.
    for (output, media) in [("usdz", "model/vnd.usdz+zip"), ("ply", "application/x-ply")] {
        let id = submit(&s, &format!("?output={output}"), "model/vnd.usda", &body);
        let v = poll(&s, &id, finished);
        assert_eq!(v["status"], "succeeded", "{v}");
        let r = get(&s.url(&format!("/v1/jobs/{id}/result")));
        assert_eq!(r.status, 200);
        assert_eq!(r.header("content-type"), Some(media));
        let format = if output == "ply" {
            aobake::io::InputFormat::Ply
        } else {
            aobake::io::InputFormat::Usdz
        };
        let back = aobake::io::read_bytes(&r.body, format, None).unwrap();
        assert_eq!(back.len(), 300, "{output}");
    }
    // A USDZ input, and an unknown output.
    let usdz = post(
        &s.url("/v1/bake?output=usdz"),
        Some("model/vnd.usda"),
        &body,
    )
    .body;
    let r = post(&s.url("/v1/bake"), Some("model/vnd.usdz+zip"), &usdz);
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_asset(&r.body, "from-usdz.glb", 300);
    post(&s.url("/v1/bake?output=fbx"), Some("model/vnd.usda"), &body).problem(400);
    s.shutdown().unwrap();
}

#[test]
fn test_hooks_are_unknown_options_in_production() {
    let s = start(ServiceConfig {
        test_hooks: false,
        ..config()
    });
    let p = post(&s.url("/v1/bake?test-hook=panic"), Some(XYZ), &cloud(300)).problem(400);
    assert!(
        p["detail"].as_str().unwrap().contains("unknown option"),
        "{p}"
    );
}

/// Waits until the job is running (a held job stays so until cancelled).
fn wait_running(s: &Server, id: &str) {
    let v = poll(s, id, |st| st != "queued");
    assert_eq!(v["status"], "running", "{v}");
}

#[test]
fn queue_overflow_gets_429_with_retry_after_and_accepted_jobs_complete() {
    let s = start(ServiceConfig {
        workers: Some(1),
        queue_capacity: 1,
        ..config()
    });
    let body = cloud(400);
    let held = submit(&s, "?test-hook=hold", XYZ, &body);
    wait_running(&s, &held);
    let queued = submit(&s, "", XYZ, &body);
    for route in ["/v1/jobs", "/v1/bake"] {
        let r = post(&s.url(route), Some(XYZ), &body);
        let p = r.problem(429);
        assert_eq!(p["type"], "urn:aobake:problem:queue-full");
        let after: u64 = r.header("retry-after").unwrap().parse().unwrap();
        assert!(after >= 1);
    }
    let m = String::from_utf8(get(&s.url("/metrics")).body).unwrap();
    assert!(m.contains("aobake_queue_depth 1"), "{m}");
    assert!(
        m.contains("aobake_jobs_total{outcome=\"rejected\"} 2"),
        "{m}"
    );
    // Free the worker: the queued job runs to the end.
    delete(&s.url(&format!("/v1/jobs/{held}")));
    assert_eq!(poll(&s, &held, finished)["status"], "cancelled");
    assert_eq!(poll(&s, &queued, finished)["status"], "succeeded");
}

#[test]
fn queued_input_bytes_are_bounded() {
    let body = cloud(2000);
    let s = start(ServiceConfig {
        workers: Some(1),
        max_queued_bytes: body.len() * 3 / 2,
        ..config()
    });
    let held = submit(&s, "?test-hook=hold", XYZ, &body);
    wait_running(&s, &held);
    // The running job's input still counts: a second one would pass the byte budget, whether
    // its length is declared (refused before it is stored) or not (refused as it arrives).
    post(&s.url("/v1/jobs"), Some(XYZ), &body).problem(429);
    let mut chunked = b"POST /v1/jobs HTTP/1.1\r\nHost: x\r\nContent-Type: text/plain\r\n\
        Transfer-Encoding: chunked\r\nConnection: close\r\n\r\n"
        .to_vec();
    chunked.extend_from_slice(format!("{:x}\r\n", body.len()).as_bytes());
    chunked.extend_from_slice(&body);
    chunked.extend_from_slice(b"\r\n0\r\n\r\n");
    let (status, text) = raw(&s, &chunked);
    assert_eq!(status, 429, "{text}");
    assert!(text.to_ascii_lowercase().contains("retry-after:"), "{text}");
    delete(&s.url(&format!("/v1/jobs/{held}")));
    poll(&s, &held, finished);
    let id = submit(&s, "", XYZ, &body);
    assert_eq!(poll(&s, &id, finished)["status"], "succeeded");
}

#[test]
fn jobs_are_cancelled_while_queued_and_while_running() {
    let s = start(ServiceConfig {
        workers: Some(1),
        ..config()
    });
    let body = cloud(400);
    let running = submit(&s, "?test-hook=hold", XYZ, &body);
    wait_running(&s, &running);
    let queued = submit(&s, "", XYZ, &body);
    get(&s.url(&format!("/v1/jobs/{running}/result"))).problem(409);

    let r = delete(&s.url(&format!("/v1/jobs/{queued}")));
    assert_eq!(r.status, 200);
    assert_eq!(r.json()["status"], "cancelled");
    let r = delete(&s.url(&format!("/v1/jobs/{running}")));
    assert_eq!(r.status, 202);
    // The held bake sees its flag at the next chunk and stops.
    let v = poll(&s, &running, finished);
    assert_eq!(v["status"], "cancelled", "{v}");
    assert!(
        v.get("error").is_none(),
        "a client's cancel is no error: {v}"
    );
    get(&s.url(&format!("/v1/jobs/{running}/result"))).problem(409);
    get(&s.url(&format!("/v1/jobs/{queued}/result"))).problem(409);
    // Deleting a finished job deletes it.
    assert_eq!(delete(&s.url(&format!("/v1/jobs/{running}"))).status, 204);
    get(&s.url(&format!("/v1/jobs/{running}"))).problem(404);
    // The worker is free again.
    let id = submit(&s, "", XYZ, &body);
    assert_eq!(poll(&s, &id, finished)["status"], "succeeded");
    let m = String::from_utf8(get(&s.url("/metrics")).body).unwrap();
    assert!(
        m.contains("aobake_jobs_total{outcome=\"cancelled\"} 2"),
        "{m}"
    );
}

#[test]
fn finished_jobs_expire_after_the_ttl() {
    let s = start(ServiceConfig {
        result_ttl: Duration::from_secs(1),
        ..config()
    });
    let id = submit(&s, "", XYZ, &cloud(300));
    assert_eq!(poll(&s, &id, finished)["status"], "succeeded");
    let until = Instant::now() + Duration::from_secs(60);
    loop {
        let r = get(&s.url(&format!("/v1/jobs/{id}")));
        if r.status == 404 {
            r.problem(404);
            break;
        }
        assert_eq!(r.status, 200);
        assert!(
            Instant::now() < until,
            "the job outlived its TTL by a minute"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    get(&s.url(&format!("/v1/jobs/{id}/result"))).problem(404);
}

#[test]
fn a_panicking_worker_fails_its_job_with_500_and_is_replaced() {
    let s = start(ServiceConfig {
        workers: Some(1),
        ..config()
    });
    let body = cloud(400);
    let id = submit(&s, "?test-hook=panic", XYZ, &body);
    let v = poll(&s, &id, finished);
    assert_eq!(v["status"], "failed", "{v}");
    assert_eq!(v["error"]["status"], 500);
    assert_eq!(v["error"]["type"], "urn:aobake:problem:internal");
    post(&s.url("/v1/bake?test-hook=panic"), Some(XYZ), &body).problem(500);
    // The one worker was replaced: the next jobs succeed.
    let next = submit(&s, "", XYZ, &body);
    assert_eq!(poll(&s, &next, finished)["status"], "succeeded");
    assert_eq!(post(&s.url("/v1/bake"), Some(XYZ), &body).status, 200);
    let ready = get(&s.url("/readyz")).json();
    assert_eq!(ready["devices"][0]["workers"], 1);
    assert_eq!(ready["queue"]["running"], 0);
}

#[test]
fn sixteen_concurrent_clients_all_get_their_asset() {
    let s = start(config());
    let url = s.url("/v1/bake");
    let clients: Vec<_> = (0..16)
        .map(|c| {
            let url = url.clone();
            std::thread::spawn(move || {
                let n = 500 + 37 * c;
                let body = cloud(n);
                for _ in 0..2 {
                    let r = post(&url, Some(XYZ), &body);
                    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
                    assert_eq!(&r.body[..4], b"glTF");
                }
                (n, post(&url, Some(XYZ), &body).body)
            })
        })
        .collect();
    for c in clients {
        let (n, asset) = c.join().expect("a client thread");
        let dir = tempfile::tempdir().unwrap();
        let b = glb::read(&write_tmp(dir.path(), "c.glb", &asset));
        assert_eq!(b.positions.len(), n, "a client got another client's asset");
    }
    let m = String::from_utf8(get(&s.url("/metrics")).body).unwrap();
    assert!(
        m.contains("aobake_jobs_total{outcome=\"succeeded\"} 48"),
        "{m}"
    );
}

#[test]
fn no_worker_for_the_job_is_503() {
    let s = start(ServiceConfig {
        workers: Some(0),
        ..config()
    });
    let r = get(&s.url("/readyz"));
    assert_eq!(r.status, 503);
    let v = r.json();
    assert_eq!(v["ready"], false);
    assert_eq!(v["devices"][0]["name"], "cpu");
    assert_eq!(v["devices"][0]["workers"], 0);
    let p = post(&s.url("/v1/jobs"), Some(XYZ), &cloud(300)).problem(503);
    assert_eq!(p["type"], "urn:aobake:problem:no-worker");
    drop(s);
    // No GPU worker on this build: a job that needs one cannot be served.
    let s = start(config());
    post(&s.url("/v1/bake?device=gpu"), Some(XYZ), &cloud(300)).problem(503);
    assert_eq!(
        post(&s.url("/v1/bake?device=cpu"), Some(XYZ), &cloud(300)).status,
        200
    );
}

#[test]
fn bearer_tokens_guard_the_v1_routes_and_reload() {
    let dir = tempfile::tempdir().unwrap();
    let tokens = write_tmp(dir.path(), "tokens", b"# ops\nsecret-one\n");
    let s = start(ServiceConfig {
        auth_tokens: Some(tokens.clone()),
        ..config()
    });
    let body = cloud(300);
    let url = s.url("/v1/bake");
    let r = post_auth(&url, None, &body);
    r.problem(401);
    assert!(r.header("www-authenticate").is_some());
    post_auth(&url, Some("secret-on"), &body).problem(401);
    assert_eq!(post_auth(&url, Some("secret-one"), &body).status, 200);
    get(&s.url(&format!("/v1/jobs/{}", uuid::Uuid::new_v4()))).problem(401);
    for open in ["/livez", "/healthz", "/readyz", "/metrics", "/openapi.json"] {
        assert_eq!(get(&s.url(open)).status, 200, "{open}");
    }
    std::fs::write(&tokens, "secret-two\n").unwrap();
    s.reload_tokens();
    post_auth(&url, Some("secret-one"), &body).problem(401);
    assert_eq!(post_auth(&url, Some("secret-two"), &body).status, 200);
}

#[test]
fn shutdown_lets_a_running_job_finish_within_the_grace_period() {
    let s = start(ServiceConfig {
        workers: Some(1),
        shutdown_grace: Duration::from_secs(120),
        ..config()
    });
    let url = s.url("/v1/bake?test-hook=pause");
    let client = std::thread::spawn(move || post(&url, Some(XYZ), &cloud(2000)));
    let until = Instant::now() + Duration::from_secs(60);
    while get(&s.url("/readyz")).json()["queue"]["running"] != 1 {
        assert!(
            Instant::now() < until,
            "the paused job was never seen running"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    // Shutdown begins while the job runs; the job still completes and its client gets it.
    let stopping = std::thread::spawn(move || s.shutdown());
    let r = client.join().unwrap();
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    assert_asset(&r.body, "grace.glb", 2000);
    stopping.join().unwrap().unwrap();
}

/// The binary: SIGHUP re-reads the tokens; SIGTERM lets the running job go on for the grace
/// period, then cancels it cleanly (its client gets a 503 problem) and the process exits 0.
#[cfg(unix)]
#[test]
fn the_binary_reloads_on_sighup_and_shuts_down_gracefully_on_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let tokens = write_tmp(dir.path(), "tokens", b"old\n");
    let mut child = Command::new(env!("CARGO_BIN_EXE_aobake"))
        .args(["serve", "--listen", "127.0.0.1:0", "--test-hooks"])
        .args(["--shutdown-grace", "1", "--log-format", "json"])
        .arg("--data-dir")
        .arg(dir.path().join("data"))
        .arg("--auth-tokens")
        .arg(&tokens)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let base = line.trim().rsplit(' ').next().unwrap().to_string();
    assert!(base.starts_with("http://127.0.0.1:"), "{line}");
    let signal = |sig: &str| {
        let ok = Command::new("kill")
            .args([sig, &child.id().to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill {sig}");
    };
    // The handlers are in place once the address is announced: a SIGHUP at once must not
    // end the process (the default action).
    signal("-HUP");
    let url = format!("{base}/v1/bake");
    assert_eq!(post_auth(&url, Some("old"), &cloud(300)).status, 200);
    std::fs::write(&tokens, "new\n").unwrap();
    signal("-HUP");
    let until = Instant::now() + Duration::from_secs(30);
    while post_auth(&url, Some("new"), &cloud(300)).status != 200 {
        assert!(Instant::now() < until, "SIGHUP did not reload the tokens");
        std::thread::sleep(Duration::from_millis(50));
    }
    post_auth(&url, Some("old"), &cloud(300)).problem(401);

    let held_url = format!("{url}?test-hook=hold");
    let client = std::thread::spawn(move || post_auth(&held_url, Some("new"), &cloud(300)));
    let until = Instant::now() + Duration::from_secs(60);
    while get(&format!("{base}/readyz")).json()["queue"]["running"] != 1 {
        assert!(Instant::now() < until, "the held job never ran");
        std::thread::sleep(Duration::from_millis(20));
    }
    signal("-TERM");
    let p = client.join().unwrap().problem(503);
    assert_eq!(p["type"], "urn:aobake:problem:shutting-down");
    let until = Instant::now() + Duration::from_secs(60);
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            assert!(status.success(), "exit {status}");
            break;
        }
        assert!(
            Instant::now() < until,
            "the service did not exit after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The ao stage of a job's report (its details are fields of the stage).
fn ao_details(report: &Value) -> &Value {
    report["stages"]
        .as_array()
        .and_then(|st| st.iter().find(|s| s["name"] == "ao"))
        .unwrap_or_else(|| panic!("no ao stage in {report}"))
}

/// The GPU tests share the process's device per adapter, and one of them destroys it: they
/// take turns.
static GPU_TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The adapters wgpu finds, or `None` (with the reason printed) where there is none at all.
fn gpu_adapters() -> Option<Vec<aobake::gpu::AdapterSummary>> {
    let found = aobake::gpu::adapters();
    if found.is_empty() {
        eprintln!(
            "skipped: no GPU adapter at all (Debian's mesa-vulkan-drivers gives lavapipe, which \
             .ci/run installs)"
        );
        return None;
    }
    Some(found)
}

#[test]
fn every_adapter_gets_a_worker_that_readyz_names_and_device_gpu_jobs_run_on() {
    let _turn = GPU_TURN.lock().unwrap_or_else(|p| p.into_inner());
    let Some(adapters) = gpu_adapters() else {
        return;
    };
    let s = start(ServiceConfig {
        gpu_workers: GpuWorkers::All,
        ..config()
    });
    let v = get(&s.url("/readyz")).json();
    let devices = v["devices"].as_array().unwrap();
    assert_eq!(devices.len(), 1 + adapters.len(), "{v}");
    assert_eq!(devices[0]["name"], "cpu");
    assert!(devices[0].get("adapter").is_none(), "{v}");
    for a in &adapters {
        let name = format!("gpu{}", a.index);
        let d = devices
            .iter()
            .find(|d| d["name"] == name.as_str())
            .unwrap_or_else(|| panic!("no {name} in {v}"));
        assert_eq!(d["adapter"], a.name.as_str(), "{v}");
        assert_eq!(d["backend"], a.backend, "{v}");
        assert_eq!(d["device_type"], a.device_type, "{v}");
        assert_eq!(d["workers"], 1, "{v}");
    }

    // device=gpu runs on a GPU worker, and the report names its adapter.
    let id = submit(&s, "?device=gpu&method=paper", XYZ, &cloud(3000));
    let v = poll(&s, &id, finished);
    assert_eq!(v["status"], "succeeded", "{v}");
    let report = &v["report"];
    let device = report["device"].as_str().unwrap();
    assert!(
        adapters
            .iter()
            .any(|a| device == format!("gpu: {} ({})", a.name, a.backend)),
        "{device}"
    );
    assert_eq!(ao_details(report)["device"], "gpu", "{report}");
    assert!(ao_details(report).get("fallback").is_none(), "{report}");

    // auto stays off software adapters: on lavapipe it runs on the CPU worker.
    if adapters.iter().all(|a| !a.hardware) {
        let id = submit(&s, "?method=paper", XYZ, &cloud(3000));
        let v = poll(&s, &id, finished);
        assert_eq!(v["report"]["device"], "cpu", "{v}");
    }

    let m = String::from_utf8(get(&s.url("/metrics")).body).unwrap();
    for a in &adapters {
        let needle = format!("aobake_workers{{device=\"gpu{}\"}} 1", a.index);
        assert!(m.contains(&needle), "no {needle:?} in:\n{m}");
        let needle = format!("aobake_gpu_fallbacks_total{{device=\"gpu{}\"}} 0", a.index);
        assert!(m.contains(&needle), "no {needle:?} in:\n{m}");
    }
    assert!(
        m.contains("aobake_job_duration_seconds_count{method=\"paper\",device=\"gpu"),
        "{m}"
    );
}

#[test]
fn a_gpu_lost_mid_job_falls_back_to_the_cpu_and_the_next_job_gets_a_fresh_device() {
    let _turn = GPU_TURN.lock().unwrap_or_else(|p| p.into_inner());
    let Some(adapters) = gpu_adapters() else {
        return;
    };
    // One GPU worker and no CPU worker, so every job below runs on that worker.
    let s = start(ServiceConfig {
        workers: Some(0),
        gpu_workers: GpuWorkers::All,
        ..config()
    });
    let gpu0 = format!("gpu{}", adapters[0].index);
    let body = cloud(3000);
    let id = submit(
        &s,
        "?device=gpu&method=paper&test-hook=lose-gpu",
        XYZ,
        &body,
    );
    let lost = poll(&s, &id, finished);
    assert_eq!(lost["status"], "succeeded", "the job must not fail: {lost}");
    assert_eq!(lost["report"]["device"], "cpu", "{lost}");
    let note = ao_details(&lost["report"])["fallback"]
        .as_str()
        .unwrap_or_else(|| panic!("no fallback note: {lost}"));
    assert!(note.contains("ran on the CPU"), "{note}");

    let id = submit(&s, "?device=gpu&method=paper", XYZ, &body);
    let again = poll(&s, &id, finished);
    assert_eq!(again["status"], "succeeded", "{again}");
    assert_eq!(ao_details(&again["report"])["device"], "gpu", "{again}");
    assert!(
        again["report"]["device"]
            .as_str()
            .unwrap()
            .starts_with("gpu: "),
        "{again}"
    );

    // The same bake either way: the paper's values are within the parity tolerance, and the
    // point count and order are the input's.
    let glb_lost = get(&s.url(&format!("/v1/jobs/{}/result", lost["id"].as_str().unwrap())));
    let glb_again = get(&s.url(&format!(
        "/v1/jobs/{}/result",
        again["id"].as_str().unwrap()
    )));
    let (a, b) = (
        glb::read_bytes(&glb_lost.body).ao,
        glb::read_bytes(&glb_again.body).ao,
    );
    assert_eq!(a.len(), 3000);
    assert_eq!(a.len(), b.len());
    let worst = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= 1e-3, "cpu vs gpu differ by {worst}");

    let m = String::from_utf8(get(&s.url("/metrics")).body).unwrap();
    let needle = format!("aobake_gpu_fallbacks_total{{device=\"{gpu0}\"}} 1");
    assert!(m.contains(&needle), "no {needle:?} in:\n{m}");
}

// Connections (SPEC section 10: header, body and idle timeouts, a cap, a bounded shutdown).
// The attackers are raw sockets; the normal clients are ureq. Timeouts are configured short and
// the bounds on what they must cause are generous.

/// A metric's value from `/metrics` (`series` with its labels, as the exposition writes it).
fn metric(server: &Server, series: &str) -> f64 {
    let text = String::from_utf8(get(&server.url("/metrics")).body).unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.trim().parse().ok())
        .unwrap_or_else(|| panic!("no {series} in {text}"))
}

/// Whether the server closes `tcp` (end of stream, or a reset) within `within`; what it sends
/// before that is read and ignored.
fn closed_by_server(tcp: &mut std::net::TcpStream, within: Duration) -> bool {
    use std::io::Read;
    let until = Instant::now() + within;
    let mut buf = [0u8; 4096];
    while Instant::now() < until {
        tcp.set_read_timeout(Some(Duration::from_millis(250)))
            .unwrap();
        match tcp.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => {}
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return true,
        }
    }
    false
}

/// Reads one response with a `Content-Length` from a raw connection: (status, head, body).
fn read_response(tcp: &mut std::net::TcpStream) -> (u16, String, Vec<u8>) {
    use std::io::Read;
    tcp.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let mut data = Vec::new();
    let mut byte = [0u8; 1];
    while !data.ends_with(b"\r\n\r\n") {
        let n = tcp.read(&mut byte).expect("the response head");
        assert!(n == 1, "the connection closed in the head: {data:?}");
        data.push(byte[0]);
    }
    let head = String::from_utf8_lossy(&data).to_ascii_lowercase();
    let len: usize = head
        .lines()
        .find_map(|l| l.strip_prefix("content-length:"))
        .map_or(0, |v| v.trim().parse().unwrap());
    let mut body = vec![0u8; len];
    tcp.read_exact(&mut body).unwrap();
    let status = head.split(' ').nth(1).unwrap().parse().unwrap();
    (status, head, body)
}

/// Slowloris: connections that never finish their request head, three times the connection
/// cap. A normal client still gets `/livez` and a bake at once, and every slow connection is
/// closed: shed to make room, or after the header timeout.
#[test]
fn slow_header_connections_keep_no_client_out_and_are_closed() {
    use std::io::Write;
    let s = start(ServiceConfig {
        max_connections: 8,
        header_timeout: Duration::from_secs(2),
        ..config()
    });
    let mut slow: Vec<std::net::TcpStream> = (0..24)
        .map(|_| {
            let mut tcp = std::net::TcpStream::connect(s.addr).unwrap();
            tcp.write_all(b"GET /livez HTTP/1.1\r\nHost: x\r\nX-Slow: ")
                .unwrap();
            tcp
        })
        .collect();
    assert_eq!(get(&s.url("/livez")).status, 200);
    let r = post(&s.url("/v1/bake"), Some(XYZ), &cloud(300));
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    for (i, tcp) in slow.iter_mut().enumerate() {
        assert!(
            closed_by_server(tcp, Duration::from_secs(60)),
            "slow-header connection {i} is still open"
        );
    }
    // Each slow connection went one of the two ways; the cap shed some of them.
    let shed = metric(&s, "aobake_connections_total{outcome=\"shed\"}");
    let timed_out = metric(&s, "aobake_connections_total{outcome=\"header_timeout\"}");
    assert!(
        shed >= 1.0 && shed + timed_out >= 24.0,
        "shed {shed}, timed out {timed_out}"
    );
}

/// Uploads that declare 64 MiB each (eight of them: the whole default `--max-queued-bytes`)
/// and send a byte at a time hold no byte budget they have not sent, so a small job is
/// accepted beside them; and they are cut with a 408 problem once under the minimum rate.
#[test]
fn slow_uploads_declaring_64_mib_hold_no_budget_and_get_408() {
    use std::io::{Read, Write};
    let s = start(ServiceConfig {
        body_timeout: Duration::from_secs(2),
        min_body_rate: 1000,
        ..config()
    });
    let declared = 64usize << 20;
    assert_eq!(declared, ServiceConfig::default().max_body);
    let slow: Vec<(std::net::TcpStream, std::thread::JoinHandle<()>)> = (0..8)
        .map(|_| {
            let mut tcp = std::net::TcpStream::connect(s.addr).unwrap();
            let head = format!(
                "POST /v1/jobs HTTP/1.1\r\nHost: x\r\nContent-Type: text/plain\r\n\
                 Content-Length: {declared}\r\n\r\n0 0 0\n"
            );
            tcp.write_all(head.as_bytes()).unwrap();
            let mut writer = tcp.try_clone().unwrap();
            // About 10 bytes a second, until the server hangs up.
            let trickle = std::thread::spawn(move || {
                for _ in 0..600 {
                    if writer.write_all(b" ").is_err() {
                        return;
                    }
                    std::thread::sleep(Duration::from_millis(100));
                }
            });
            (tcp, trickle)
        })
        .collect();
    // A moment for the server to take the eight heads in (on the old code their declared
    // lengths were reserved then, and the job below got 429).
    std::thread::sleep(Duration::from_millis(500));
    let id = submit(&s, "", XYZ, &cloud(300));
    assert_eq!(poll(&s, &id, finished)["status"], "succeeded");
    for (i, (mut tcp, trickle)) in slow.into_iter().enumerate() {
        tcp.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
        let mut out = Vec::new();
        // The server may reset the connection after its answer (the body is left unread):
        // what came before the reset is kept.
        let _ = tcp.read_to_end(&mut out);
        let text = String::from_utf8_lossy(&out).to_string();
        assert!(
            text.starts_with("HTTP/1.1 408"),
            "slow upload {i}: {text:?}"
        );
        let body = text.split("\r\n\r\n").nth(1).unwrap_or("");
        let p: Value = serde_json::from_str(body).unwrap_or_else(|e| panic!("{e}: {text}"));
        assert_eq!(p["type"], "urn:aobake:problem:request-timeout", "{p}");
        trickle.join().unwrap();
    }
    assert!(metric(&s, "aobake_connections_total{outcome=\"body_timeout\"}") >= 8.0);
}

/// `Server::shutdown` (SIGTERM's path) returns once the grace has passed, although clients
/// still hold a request head and a request body half sent; their connections are dropped.
#[test]
fn shutdown_returns_after_the_grace_although_clients_hold_partial_requests() {
    use std::io::Write;
    let s = start(ServiceConfig {
        shutdown_grace: Duration::from_secs(1),
        header_timeout: Duration::from_secs(600),
        body_timeout: Duration::from_secs(600),
        ..config()
    });
    let mut head = std::net::TcpStream::connect(s.addr).unwrap();
    head.write_all(b"GET /livez HTTP/1.1\r\nHost: x\r\n")
        .unwrap();
    let mut body = std::net::TcpStream::connect(s.addr).unwrap();
    body.write_all(
        b"POST /v1/jobs HTTP/1.1\r\nHost: x\r\nContent-Type: text/plain\r\n\
          Content-Length: 100000\r\n\r\n0 0 0\n",
    )
    .unwrap();
    // Both requests are in: the server has answered a request sent after them.
    assert_eq!(get(&s.url("/livez")).status, 200);
    let (done_tx, done_rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = done_tx.send(s.shutdown());
    });
    let stopped = done_rx
        .recv_timeout(Duration::from_secs(60))
        .expect("shutdown did not return while clients held partial requests");
    stopped.unwrap();
    assert!(closed_by_server(&mut head, Duration::from_secs(10)));
    assert!(closed_by_server(&mut body, Duration::from_secs(10)));
}

/// A kept-alive connection serves several requests, then is closed once it has been idle for
/// the idle timeout (here far shorter than the header timeout, so it is the idle one).
#[test]
fn an_idle_kept_alive_connection_is_closed_after_the_idle_timeout() {
    use std::io::Write;
    let s = start(ServiceConfig {
        idle_timeout: Duration::from_secs(1),
        header_timeout: Duration::from_secs(600),
        ..config()
    });
    let mut tcp = std::net::TcpStream::connect(s.addr).unwrap();
    for _ in 0..2 {
        tcp.write_all(b"GET /livez HTTP/1.1\r\nHost: x\r\n\r\n")
            .unwrap();
        let (status, head, body) = read_response(&mut tcp);
        assert_eq!(status, 200, "{head}");
        assert!(!head.contains("connection: close"), "{head}");
        assert_eq!(
            serde_json::from_slice::<Value>(&body).unwrap()["status"],
            "ok"
        );
    }
    assert!(
        closed_by_server(&mut tcp, Duration::from_secs(60)),
        "the idle connection is still open"
    );
    assert!(metric(&s, "aobake_connections_total{outcome=\"idle_timeout\"}") >= 1.0);
}
