//! Big jobs in the service (src/service/big.rs): a streamed input larger than a worker's memory
//! budget is copied from the blob store into a work folder, baked out of core in a child of the
//! real binary, and its result uploaded from its file. Real HTTP on loopback, a real client
//! (ureq), the real blob stores (a folder; S3 through s3s-fs when it is installed). No test
//! asserts a timing; waits are polls with a generous bound.

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use aobake::plan::{self, Decoding, RESERVED_BYTES, TILE_BYTES_PER_POINT};
use aobake::progress::Silent;
use aobake::sandbox::{Decoder, Isolation};
use aobake::service::pool::GpuWorkers;
use aobake::service::{Server, ServiceConfig};
use common::{glb, validator};
use serde_json::Value;

const PLY: &str = "application/x-ply";

/// One test at a time: the cancel test counts this process's `tiles-child` children.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// This process's children running `aobake tiles-child`.
fn tiles_children() -> Vec<u32> {
    let me = std::process::id();
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
        // `pid (comm) state ppid ...`: the fields after the last ')'.
        let after = stat.rsplit_once(')').map_or("", |(_, a)| a);
        let ppid: Option<u32> = after.split_whitespace().nth(1).and_then(|p| p.parse().ok());
        let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        if ppid == Some(me) && String::from_utf8_lossy(&cmdline).contains("tiles-child") {
            found.push(pid);
        }
    }
    found
}
/// Points of the big cloud: past what the smallest budget bakes in memory (80 bytes a point).
const BIG: usize = 3_000_000;
/// The budget: the reserve and tiles of at most this many loaded points, so the cloud takes
/// several tiles.
const PER_TILE: u64 = 400_000;

fn budget() -> u64 {
    RESERVED_BYTES + PER_TILE * TILE_BYTES_PER_POINT
}

/// The bunny sampled to `count` points with normals, as binary PLY (in `dir`).
fn bunny_cloud(dir: &Path, count: usize) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mesh = aobake::io::read_path(&root.join("assets/bunny.ply")).unwrap();
    let s = aobake::geometry::sampling::sample_mesh(&mesh, count, 7).unwrap();
    let bytes = aobake::io::ply_out::write_points(mesh.origin, &s.positions, Some(&s.normals));
    let path = dir.join(format!("bunny-{count}.ply"));
    std::fs::write(&path, bytes).unwrap();
    path
}

/// A service that decodes and bakes big jobs the way `aobake serve` does, with its work
/// folders in `work`.
fn server(work: &Path) -> Server {
    Server::start(server_config(work)).expect("the service starts")
}

fn server_config(work: &Path) -> ServiceConfig {
    ServiceConfig {
        listen: "127.0.0.1:0".parse().unwrap(),
        gpu_workers: GpuWorkers::None,
        decoder: Decoder::Isolated(Isolation::new(env!("CARGO_BIN_EXE_aobake"))),
        memory_budget: Some(budget()),
        work_dir: Some(work.to_path_buf()),
        max_body: 256 << 20,
        max_queued_bytes: 1 << 30,
        max_points: 10_000_000,
        test_hooks: true,
        ..ServiceConfig::default()
    }
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(300)))
        .build()
        .into()
}

/// A response: its status and body.
fn read(resp: Result<ureq::http::Response<ureq::Body>, ureq::Error>) -> (u16, Vec<u8>) {
    let mut resp = resp.expect("the request reaches the service");
    let status = resp.status().as_u16();
    let body = resp
        .body_mut()
        .with_config()
        .limit(1 << 30)
        .read_to_vec()
        .expect("the body reads");
    (status, body)
}

fn json(body: &[u8]) -> Value {
    serde_json::from_slice(body)
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(body)))
}

fn submit(s: &Server, query: &str, body: &[u8]) -> String {
    let url = s.url(&format!("/v1/jobs{query}"));
    let (status, body) = read(agent().post(&url).header("Content-Type", PLY).send(body));
    assert_eq!(status, 202, "{}", String::from_utf8_lossy(&body));
    json(&body)["id"].as_str().unwrap().to_string()
}

/// Polls a job until it ends (at most five minutes): its last view, and every progress it
/// showed while it ran.
fn wait(s: &Server, id: &str) -> (Value, Vec<f64>) {
    let until = Instant::now() + Duration::from_secs(300);
    let mut seen: Vec<f64> = Vec::new();
    loop {
        let (status, body) = read(agent().get(&s.url(&format!("/v1/jobs/{id}"))).call());
        assert_eq!(status, 200);
        let v = json(&body);
        let p = v["progress"].as_f64().unwrap();
        if let Some(&last) = seen.last() {
            assert!(p >= last, "progress went back: {last} -> {p}");
        }
        if seen.last() != Some(&p) {
            seen.push(p);
        }
        if ["succeeded", "failed", "cancelled"].contains(&v["status"].as_str().unwrap()) {
            return (v, seen);
        }
        assert!(Instant::now() < until, "job {id} stuck: {v}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// What is left in a work folder.
fn left_in(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect()
}

/// The in-memory bake of `input` to a `.glb`, read back.
fn in_memory(dir: &Path, input: &Path) -> glb::BakedPoints {
    let out = dir.join("in-memory.glb");
    plan::bake_file(
        input,
        &out,
        &aobake::options::BakeOptions::default(),
        &Decoding::in_process(),
        &Silent,
    )
    .unwrap();
    glb::read(&out)
}

/// A big job through the whole path: the result equals the in-memory bake within the
/// out-of-core tolerance (docs/out-of-core.md), progress moves tile by tile, the report says
/// tiles, and no work file is left.
#[test]
fn a_big_job_is_baked_in_tiles_and_equals_the_in_memory_bake() {
    let _one = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let work = dir.path().join("work");
    std::fs::create_dir(&work).unwrap();
    let input = bunny_cloud(dir.path(), BIG);
    let s = server(&work);
    let id = submit(&s, "", &std::fs::read(&input).unwrap());
    let (v, progress) = wait(&s, &id);
    assert_eq!(v["status"], "succeeded", "{v}");
    let tiles = v["report"]["params"]["tiles"]["count"].as_u64().unwrap();
    assert!(tiles >= 4, "{tiles} tiles: {v}");
    let stages: Vec<&str> = v["report"]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|st| st["name"].as_str().unwrap())
        .collect();
    assert_eq!(stages, ["decode", "index", "ao", "encode"], "{v}");
    // The normals pass is skipped (the input has normals); the AO pass reports after each
    // tile. Two values at least, even where the bake takes only a few heartbeats.
    let running: Vec<&f64> = progress.iter().filter(|&&p| p > 0.0 && p < 1.0).collect();
    assert!(
        running.len() >= 2,
        "progress seen while running: {progress:?}"
    );

    let (status, baked) = read(agent().get(&s.url(&format!("/v1/jobs/{id}/result"))).call());
    assert_eq!(status, 200);
    let got = dir.path().join("service.glb");
    std::fs::write(&got, &baked).unwrap();
    let tiled = glb::read(&got);
    let core = in_memory(dir.path(), &input);
    assert_eq!(tiled.positions, core.positions);
    assert_eq!(tiled.normals, core.normals);
    let exact = (0..BIG).filter(|&i| tiled.ao[i] == core.ao[i]).count();
    let worst = (0..BIG)
        .map(|i| (tiled.ao[i] - core.ao[i]).abs())
        .fold(0.0, f32::max);
    assert!(worst <= 1e-4, "largest AO difference {worst}");
    assert!(exact as f64 >= 0.999 * BIG as f64, "{exact} of {BIG} exact");
    if let Some(report) = validator::validate(&got) {
        assert_eq!(validator::messages(&report, 0), Vec::<String>::new());
    }
    assert_eq!(left_in(&work), Vec::<PathBuf>::new());
}

/// A binary PLY of `count` points (f32 positions on a bumpy sheet) with a NaN at point `nan`.
fn sheet_with_nan(count: usize, nan: usize) -> Vec<u8> {
    let head = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {count}\nproperty float x\n\
         property float y\nproperty float z\nend_header\n"
    );
    let mut out = head.into_bytes();
    let side = (count as f64).sqrt().ceil() as usize;
    for i in 0..count {
        let (x, y) = ((i % side) as f32 * 0.01, (i / side) as f32 * 0.01);
        let z = if i == nan {
            f32::NAN
        } else {
            0.05 * (x * 9.0).sin()
        };
        for v in [x, y, z] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

#[test]
fn hostile_and_unsupported_big_jobs_fail_clearly_and_the_worker_goes_on() {
    let _one = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let work = dir.path().join("work");
    std::fs::create_dir(&work).unwrap();
    let s = server(&work);
    let big = sheet_with_nan(BIG, BIG / 2);

    // A NaN halfway through: the streamed reader refuses it, the job fails with 422.
    let id = submit(&s, "", &big);
    let (v, _) = wait(&s, &id);
    assert_eq!(v["status"], "failed", "{v}");
    assert_eq!(v["error"]["status"], 422, "{v}");
    let detail = v["error"]["detail"].as_str().unwrap();
    assert!(
        detail.contains("finite") || detail.contains("NaN"),
        "{detail}"
    );

    // What the tiled bake does not take is a 413 naming what to change.
    let id = submit(&s, "?method=raycast", &sheet_with_nan(BIG, usize::MAX));
    let (v, _) = wait(&s, &id);
    assert_eq!(v["status"], "failed", "{v}");
    assert_eq!(v["error"]["status"], 413, "{v}");
    let detail = v["error"]["detail"].as_str().unwrap();
    assert!(detail.contains("--method horizon"), "{detail}");

    // A header that lies about its count: the child finds the file unreadable as a stream
    // and hands it back, and the isolated decoder refuses it as it refuses any upload.
    let mut lying = sheet_with_nan(BIG / 4, usize::MAX);
    let at = lying.windows(7).position(|w| w == b"vertex ").unwrap() + 7;
    lying.splice(
        at..at + (BIG / 4).to_string().len(),
        b"4000000000".iter().copied(),
    );
    let id = submit(&s, "", &lying);
    let (v, _) = wait(&s, &id);
    assert_eq!(v["status"], "failed", "{v}");
    let status = v["error"]["status"].as_u64().unwrap();
    assert!(status == 413 || status == 422, "{v}");

    // More points than the service takes: 413 before any bake.
    let small = Server::start(ServiceConfig {
        max_points: 1_000_000,
        ..server_config(&work)
    })
    .unwrap();
    let id = submit(&small, "", &sheet_with_nan(BIG, usize::MAX));
    let (v, _) = wait(&small, &id);
    assert_eq!(v["error"]["status"], 413, "{v}");

    // A child that crashes fails its job with a 500; the node goes on.
    let id = submit(
        &s,
        "?test-hook=abort-child",
        &sheet_with_nan(BIG, usize::MAX),
    );
    let (v, _) = wait(&s, &id);
    assert_eq!(v["status"], "failed", "{v}");
    assert_eq!(v["error"]["status"], 500, "{v}");
    let detail = v["error"]["detail"].as_str().unwrap();
    assert!(detail.contains("crashed (signal 6)"), "{detail}");

    // The worker goes on: a small job bakes.
    let id = submit(&s, "", &sheet_with_nan(10_000, usize::MAX));
    let (v, _) = wait(&s, &id);
    assert_eq!(v["status"], "succeeded", "{v}");
    assert_eq!(left_in(&work), Vec::<PathBuf>::new());
    let (_, metrics) = read(agent().get(&s.url("/metrics")).call());
    let metrics = String::from_utf8_lossy(&metrics);
    assert!(
        metrics
            .lines()
            .any(|l| l.starts_with("aobake_decode_failures_total") && l.contains("invalid")),
        "{metrics}"
    );
}

/// Cancels a big job once its bake has moved, on `s`; its folder in `work` must go.
fn cancel_while_running(s: &Server, work: &Path) {
    let id = submit(s, "", &sheet_with_nan(BIG, usize::MAX));
    let url = s.url(&format!("/v1/jobs/{id}"));
    // Cancelled once the bake has moved (the child is running).
    let until = Instant::now() + Duration::from_secs(120);
    loop {
        let (_, body) = read(agent().get(&url).call());
        if json(&body)["progress"].as_f64().unwrap() > 0.0 {
            break;
        }
        assert!(Instant::now() < until, "the job never ran");
        std::thread::sleep(Duration::from_millis(10));
    }
    let (status, _) = read(agent().delete(&url).call());
    assert!(status == 200 || status == 202, "cancel: {status}");
    let (v, _) = wait(s, &id);
    assert_eq!(v["status"], "cancelled", "{v}");
    // The spool goes once the child has been killed and reaped.
    let until = Instant::now() + Duration::from_secs(30);
    while !left_in(work).is_empty() {
        assert!(Instant::now() < until, "left: {:?}", left_in(work));
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_cancelled_big_job_stops_its_child_and_leaves_no_files() {
    let _one = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let work = dir.path().join("work");
    std::fs::create_dir(&work).unwrap();
    let s = server(&work);
    cancel_while_running(&s, &work);
    assert_eq!(
        tiles_children(),
        Vec::<u32>::new(),
        "the child outlived its job"
    );
}

/// A service that decodes in process bakes big jobs in process too, and cancels them as a
/// cancel, not a failure.
#[test]
fn a_big_job_in_process_is_cancelled_as_a_cancel() {
    let _one = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let work = dir.path().join("work");
    std::fs::create_dir(&work).unwrap();
    let s = Server::start(ServiceConfig {
        decoder: Decoder::InProcess,
        ..server_config(&work)
    })
    .unwrap();
    cancel_while_running(&s, &work);
    assert_eq!(tiles_children(), Vec::<u32>::new());
    let id = submit(&s, "", &sheet_with_nan(BIG, usize::MAX));
    let (v, _) = wait(&s, &id);
    assert_eq!(v["status"], "succeeded", "{v}");
    assert!(
        v["report"]["params"]["tiles"]["count"].as_u64().unwrap() >= 2,
        "{v}"
    );
}
