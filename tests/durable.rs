//! Durable jobs over real HTTP on loopback (SPEC section 10), with the real binary as every
//! node: an embedded server killed with SIGKILL and restarted on its data folder; a fleet of
//! API and worker nodes on a throwaway PostgreSQL (tests/common/servers.rs; a printed skip
//! where PostgreSQL is not installed, a failure in CI) whose workers are killed mid-bake; and a
//! chaos run. No test asserts a timing; waits are polls with generous bounds.

mod common;

use std::collections::{HashMap, HashSet};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

use common::servers::{Postgres, S3};

/// One `aobake serve` or `aobake worker` process.
struct Node {
    child: Child,
    base: String,
}

impl Node {
    /// Starts `aobake <role> args...` on a free port and waits for its address.
    fn start(role: &str, args: &[&str]) -> Node {
        Node::start_with(role, args, &[])
    }

    /// [`Node::start`] with environment variables.
    fn start_with(role: &str, args: &[&str], env: &[(String, String)]) -> Node {
        let mut child = Command::new(env!("CARGO_BIN_EXE_aobake"))
            .envs(env.iter().map(|(k, v)| (k, v)))
            .arg(role)
            .args(["--listen", "127.0.0.1:0", "--log-format", "json"])
            .args(args)
            .stdout(Stdio::piped())
            // AOBAKE_TEST_NODE_LOGS=1 shows the nodes' logs.
            .stderr(if std::env::var_os("AOBAKE_TEST_NODE_LOGS").is_some() {
                Stdio::inherit()
            } else {
                Stdio::null()
            })
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let base = line.trim().rsplit(' ').next().unwrap_or("").to_string();
        assert!(base.starts_with("http://127.0.0.1:"), "{role}: {line:?}");
        Node { child, base }
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// SIGKILL: no shutdown, no cleanup, leases left behind.
    fn kill9(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Node {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .into()
}

fn call(
    resp: Result<ureq::http::Response<ureq::Body>, ureq::Error>,
) -> (u16, Vec<u8>, Option<String>) {
    match resp {
        Ok(mut r) => {
            let status = r.status().as_u16();
            let location = r
                .headers()
                .get("location")
                .and_then(|v| v.to_str().ok())
                .map(String::from);
            let body = r
                .body_mut()
                .with_config()
                .limit(256 << 20)
                .read_to_vec()
                .unwrap_or_default();
            (status, body, location)
        }
        // A node killed mid-request: no answer.
        Err(_) => (0, Vec::new(), None),
    }
}

fn get(url: &str) -> (u16, Vec<u8>) {
    let (s, b, _) = call(agent().get(url).call());
    (s, b)
}

fn get_json(url: &str) -> Value {
    let (s, b) = get(url);
    assert_eq!(s, 200, "{url}: {}", String::from_utf8_lossy(&b));
    serde_json::from_slice(&b).unwrap()
}

fn post(url: &str, key: Option<&str>, body: &[u8]) -> (u16, Value) {
    let mut req = agent().post(url).header("content-type", "text/plain");
    if let Some(k) = key {
        req = req.header("idempotency-key", k);
    }
    let (s, b, _) = call(req.send(body));
    (s, serde_json::from_slice(&b).unwrap_or(Value::Null))
}

fn submit(node: &Node, query: &str, body: &[u8]) -> String {
    let (s, v) = post(&node.url(&format!("/v1/jobs{query}")), None, body);
    assert_eq!(s, 202, "{v}");
    v["id"].as_str().unwrap().to_string()
}

/// A point cloud of `n` points; `seed` makes each body (and so each request) distinct.
fn cloud(n: usize, seed: usize) -> Vec<u8> {
    let side = (n as f64).sqrt().ceil() as usize;
    let mut s = format!("{} 0 0\n", seed as f64 * 1e-4 + 5.0);
    for i in 0..n {
        let (x, z) = ((i % side) as f64 * 0.01, (i / side) as f64 * 0.01);
        let y = 0.05 * (x * 9.0).sin() * (z * 7.0).cos() + 0.001 * ((i * 7919) % 13) as f64;
        s.push_str(&format!("{x} {y} {z}\n"));
    }
    s.into_bytes()
}

fn job(node: &Node, id: &str) -> Value {
    get_json(&node.url(&format!("/v1/jobs/{id}")))
}

/// Polls until `done(view)` (at most `secs`); returns the view.
fn wait(node: &Node, id: &str, secs: u64, done: impl Fn(&Value) -> bool) -> Value {
    let until = Instant::now() + Duration::from_secs(secs);
    loop {
        let v = job(node, id);
        if done(&v) {
            return v;
        }
        assert!(Instant::now() < until, "job {id}: {v}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn status_is(s: &'static str) -> impl Fn(&Value) -> bool {
    move |v| v["status"] == s
}

fn ended(v: &Value) -> bool {
    matches!(
        v["status"].as_str(),
        Some("succeeded" | "failed" | "cancelled")
    )
}

fn wait_ready(node: &Node) {
    let until = Instant::now() + Duration::from_secs(60);
    while get(&node.url("/readyz")).0 != 200 {
        assert!(Instant::now() < until, "{} never ready", node.base);
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn data_dir_args(dir: &Path) -> Vec<String> {
    vec!["--data-dir".into(), dir.display().to_string()]
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

#[test]
fn the_embedded_server_keeps_queued_and_finished_jobs_across_a_kill_9() {
    let dir = tempfile::tempdir().unwrap();
    let mut args = data_dir_args(dir.path());
    args.extend(["--test-hooks", "--workers", "1", "--lease", "1"].map(String::from));
    let node = Node::start("serve", &strs(&args));
    let done = submit(&node, "", &cloud(300, 1));
    wait(&node, &done, 120, status_is("succeeded"));
    let (s, before) = get(&node.url(&format!("/v1/jobs/{done}/result")));
    assert_eq!(s, 200);
    // The one worker holds this job; the next waits in the queue.
    let held = submit(&node, "?test-hook=hold", &cloud(300, 2));
    wait(&node, &held, 120, status_is("running"));
    let queued = submit(&node, "", &cloud(300, 3));
    assert_eq!(job(&node, &queued)["status"], "queued");
    node.kill9();

    let node = Node::start("serve", &strs(&args));
    // The finished job and its result are there, byte for byte.
    assert_eq!(job(&node, &done)["status"], "succeeded");
    let (s, after) = get(&node.url(&format!("/v1/jobs/{done}/result")));
    assert_eq!((s, &after), (200, &before));
    // The killed process's lease expires; the held job runs again (it holds again: a
    // second attempt), and a cancel ends it.
    let v = wait(&node, &held, 60, |v| {
        v["status"] == "running" && v["attempts"] == 2
    });
    assert_eq!(v["attempts"], 2, "{v}");
    let (s, _, _) = call(
        agent()
            .delete(&node.url(&format!("/v1/jobs/{held}")))
            .call(),
    );
    assert_eq!(s, 202);
    wait(&node, &held, 30, status_is("cancelled"));
    // The queued job was never lost: it runs now.
    let v = wait(&node, &queued, 120, ended);
    assert_eq!(v["status"], "succeeded", "{v}");
    assert_eq!(v["attempts"], 1, "{v}");
}

/// A fleet on one PostgreSQL and one shared blob folder.
struct Fleet {
    pg: Postgres,
    queue: String,
    blobs: tempfile::TempDir,
}

impl Fleet {
    fn start(name: &str) -> Option<Fleet> {
        let pg = Postgres::start()?;
        let queue = pg.create_database(name);
        Some(Fleet {
            pg,
            queue,
            blobs: tempfile::tempdir().unwrap(),
        })
    }

    fn args(&self, extra: &[&str]) -> Vec<String> {
        let mut a: Vec<String> = vec![
            "--queue".into(),
            self.queue.clone(),
            "--store".into(),
            self.blobs.path().display().to_string(),
            "--lease".into(),
            "1".into(),
            "--data-dir".into(),
            self.pg.dir().join("unused").display().to_string(),
        ];
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    }

    fn api(&self, extra: &[&str]) -> Node {
        let mut e = vec!["--workers", "0", "--test-hooks"];
        e.extend_from_slice(extra);
        Node::start("serve", &strs(&self.args(&e)))
    }

    fn worker(&self) -> Node {
        Node::start("worker", &strs(&self.args(&["--workers", "1"])))
    }
}

#[test]
fn api_and_worker_nodes_share_jobs_and_a_killed_workers_job_runs_again() {
    let Some(fleet) = Fleet::start("fleet") else {
        return;
    };
    let api = fleet.api(&[]);
    // No worker anywhere: 503, as SPEC section 7 says.
    let (s, v) = post(&api.url("/v1/jobs"), None, &cloud(300, 1));
    assert_eq!(s, 503, "{v}");
    assert_eq!(v["type"], "urn:aobake:problem:no-worker");

    let worker = fleet.worker();
    wait_ready(&api);
    let ready = get_json(&api.url("/readyz"));
    assert!(ready["nodes"].as_array().unwrap().len() >= 2, "{ready}");
    let worker_ready = get_json(&worker.url("/readyz"));
    assert_eq!(worker_ready["nodes"][0]["role"], "worker", "{worker_ready}");
    // A worker node serves no API.
    assert_eq!(get(&worker.url("/v1/jobs/x")).0, 404);

    // A job baked by the worker, its result served by the API node; the synchronous route
    // waits on the worker node's bake too.
    let body = cloud(300, 2);
    let id = submit(&api, "", &body);
    assert_eq!(wait(&api, &id, 120, ended)["status"], "succeeded");
    let (s, asset) = get(&api.url(&format!("/v1/jobs/{id}/result")));
    assert_eq!(s, 200);
    let (s, sync, _) = call(
        agent()
            .post(&api.url("/v1/bake"))
            .header("content-type", "text/plain")
            .send(&body[..]),
    );
    assert_eq!(s, 200);
    // The reports inside differ in their timings only.
    assert!(asset.starts_with(b"glTF") && sync.starts_with(b"glTF"));
    assert!(
        asset.len().abs_diff(sync.len()) < 64,
        "{} vs {}",
        asset.len(),
        sync.len()
    );

    // The worker is killed mid-bake; a new worker takes the job over once the lease expires.
    let held = submit(&api, "?test-hook=hold", &cloud(300, 3));
    wait(&api, &held, 120, status_is("running"));
    worker.kill9();
    let worker = fleet.worker();
    let v = wait(&api, &held, 60, |v| {
        v["status"] == "running" && v["attempts"] == 2
    });
    assert_eq!(v["attempts"], 2);
    // A cancel from the API node reaches the bake on the worker node (by NOTIFY, or by the
    // next heartbeat).
    let (s, _, _) = call(agent().delete(&api.url(&format!("/v1/jobs/{held}"))).call());
    assert_eq!(s, 202);
    wait(&api, &held, 10, status_is("cancelled"));
    let metrics = String::from_utf8(get(&api.url("/metrics")).1).unwrap();
    assert!(metrics.contains("aobake_lease_expiries_total"), "{metrics}");
    drop(worker);
}

#[test]
fn the_same_idempotency_key_and_body_give_one_job_and_another_body_is_422() {
    let Some(fleet) = Fleet::start("idem") else {
        return;
    };
    let api = fleet.api(&[]);
    let _worker = fleet.worker();
    wait_ready(&api);
    let url = api.url("/v1/jobs");
    let (s, first) = post(&url, Some("asset-42"), &cloud(300, 1));
    assert_eq!(s, 202, "{first}");
    let (s, again) = post(&url, Some("asset-42"), &cloud(300, 1));
    assert_eq!(s, 202, "{again}");
    assert_eq!(again["id"], first["id"]);
    let (s, other) = post(&url, Some("asset-42"), &cloud(300, 9));
    assert_eq!(s, 422, "{other}");
    assert_eq!(other["type"], "urn:aobake:problem:idempotency-key-reused");
    let (s, other) = post(
        &format!("{url}?method=horizon"),
        Some("asset-42"),
        &cloud(300, 1),
    );
    assert_eq!(s, 422, "other options: {other}");
}

#[test]
fn a_fleet_keeps_inputs_and_results_in_an_s3_compatible_store() {
    let Some(fleet) = Fleet::start("s3") else {
        return;
    };
    let Some(s3) = S3::start() else {
        return;
    };
    let store = s3.url("fleet");
    let env = s3.env();
    let args = |extra: &[&str]| {
        let mut a = fleet.args(extra);
        let i = a.iter().position(|x| x == "--store").unwrap();
        a[i + 1] = store.clone();
        a
    };
    let api = Node::start_with(
        "serve",
        &strs(&args(&["--workers", "0", "--test-hooks"])),
        &env,
    );
    let _worker = Node::start_with("worker", &strs(&args(&["--workers", "1"])), &env);
    wait_ready(&api);
    let ready = get_json(&api.url("/readyz"));
    assert_eq!(ready["store"]["blobs"], store.as_str(), "{ready}");
    // Larger than one multipart part (5 MiB): the upload goes up in parts.
    let big = cloud(400_000, 1);
    assert!(big.len() > 5 << 20, "{}", big.len());
    let id = submit(&api, "?radius=0.05", &big);
    let v = wait(&api, &id, 300, ended);
    assert_eq!(v["status"], "succeeded", "{v}");
    let (s, glb) = get(&api.url(&format!("/v1/jobs/{id}/result")));
    assert_eq!(s, 200);
    assert!(
        glb.starts_with(b"glTF"),
        "{:?}",
        String::from_utf8_lossy(&glb[..glb.len().min(300)])
    );
    // The result is an object in the bucket, under the prefix; the input is gone.
    let bucket = s3.root().join(S3::BUCKET).join("fleet");
    assert!(bucket.join("results").join(&id).is_dir(), "{bucket:?}");
    assert!(!bucket.join("inputs").join(&id).exists());
}

/// Sends a request head and part of its body to `base`, and leaves it hanging: an upload in
/// progress when its API node is killed.
fn start_partial_upload(base: &str) -> std::net::TcpStream {
    use std::io::Write;
    let addr = base.trim_start_matches("http://");
    let mut tcp = std::net::TcpStream::connect(addr).unwrap();
    let head = format!(
        "POST /v1/jobs HTTP/1.1\r\nHost: {addr}\r\nContent-Type: text/plain\r\n\
         Idempotency-Key: torn\r\nContent-Length: 100000\r\n\r\n"
    );
    tcp.write_all(head.as_bytes()).unwrap();
    tcp.write_all(&cloud(100, 0)[..1000]).unwrap();
    tcp
}

/// Two API nodes, three workers, 200 jobs; a worker killed mid-bake and an API node killed
/// mid-upload, both restarted. Every accepted job ends succeeded with one result, none stays
/// running, and duplicate Idempotency-Keys give one job.
#[test]
fn chaos_every_accepted_job_succeeds_exactly_once() {
    let Some(fleet) = Fleet::start("chaos") else {
        return;
    };
    const JOBS: usize = 200;
    let apis = [fleet.api(&[]), fleet.api(&[])];
    let mut workers: Vec<Node> = (0..3).map(|_| fleet.worker()).collect();
    wait_ready(&apis[0]);
    // Every worker mid-bake (each of these pauses a second in its bake) before the kill.
    let mut paused = Vec::new();
    for i in 0..3 {
        paused.push(submit(
            &apis[0],
            "?test-hook=pause",
            &cloud(200, 10_000 + i),
        ));
    }
    let until = Instant::now() + Duration::from_secs(60);
    while get_json(&apis[0].url("/readyz"))["queue"]["running"] != 3 {
        assert!(Instant::now() < until, "the paused jobs never all ran");
        std::thread::sleep(Duration::from_millis(20));
    }
    let bases: Vec<String> = apis.iter().map(|a| a.base.clone()).collect();
    // Clients submit through both API nodes; each job has a key, sent twice. Like a real
    // client, one retries a 429 or 503 later and a node that does not answer on the other.
    let submitter = std::thread::spawn(move || {
        let mut accepted: HashMap<String, String> = HashMap::new();
        for i in 0..JOBS {
            let key = format!("chaos-{i}");
            let body = cloud(200 + i % 50, i);
            for send in 0..2 {
                let until = Instant::now() + Duration::from_secs(120);
                let mut node = i + send;
                loop {
                    let base = &bases[node % 2];
                    let (s, v) = post(&format!("{base}/v1/jobs"), Some(&key), &body);
                    if s == 202 {
                        let id = v["id"].as_str().unwrap().to_string();
                        if let Some(prev) = accepted.insert(key.clone(), id.clone()) {
                            assert_eq!(prev, id, "one key gave two jobs");
                        }
                        break;
                    }
                    assert!(matches!(s, 0 | 429 | 503), "{s}: {v}");
                    assert!(Instant::now() < until, "job {i} never accepted");
                    node += 1;
                    std::thread::sleep(Duration::from_millis(100));
                }
            }
        }
        accepted
    });
    workers.remove(0).kill9();
    let [a0, a1] = apis;
    let torn = start_partial_upload(&a1.base);
    std::thread::sleep(Duration::from_millis(300));
    a1.kill9();
    drop(torn);
    std::thread::sleep(Duration::from_millis(500));
    workers.push(fleet.worker());
    let a1 = fleet.api(&[]);
    let accepted = submitter.join().unwrap();
    assert_eq!(accepted.len(), JOBS);
    let ids: HashSet<&String> = accepted.values().chain(&paused).collect();
    assert_eq!(
        ids.len(),
        accepted.len() + paused.len(),
        "two keys share a job"
    );
    let mut retried = 0;
    for (n, id) in ids.iter().enumerate() {
        let node = if n % 2 == 0 { &a0 } else { &a1 };
        let v = wait(node, id, 300, ended);
        assert_eq!(v["status"], "succeeded", "{v}");
        retried += usize::from(v["attempts"].as_i64().unwrap() > 1);
        let (s, glb) = get(&node.url(&format!("/v1/jobs/{id}/result")));
        assert_eq!(s, 200);
        assert!(glb.starts_with(b"glTF"));
        // One result per job: a discarded attempt leaves no blob.
        let results = fleet.blobs.path().join("results").join(id.as_str());
        let kept = std::fs::read_dir(&results).unwrap().count();
        assert_eq!(kept, 1, "{id}: {kept} results");
    }
    assert!(retried >= 1, "the killed worker's job did not run again");
    // The torn upload left no job.
    let (s, v) = post(&a0.url("/v1/jobs"), Some("torn"), &cloud(100, 0));
    assert_eq!(s, 202, "{v}");
    assert!(!ids.contains(&v["id"].as_str().unwrap().to_string()));
    let until = Instant::now() + Duration::from_secs(120);
    loop {
        let ready = get_json(&a0.url("/readyz"));
        if ready["queue"]["running"] == 0 && ready["queue"]["queued"] == 0 {
            break;
        }
        assert!(Instant::now() < until, "jobs stuck: {ready}");
        std::thread::sleep(Duration::from_millis(100));
    }
    eprintln!(
        "chaos: {} jobs accepted, {retried} ran more than once",
        ids.len()
    );
}
