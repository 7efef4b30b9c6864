//! The HTTP service benchmark (run by scripts/bench-service.sh): starts `aobake serve` (the
//! release binary), has N concurrent clients POST a 10k-point cloud to /v1/bake for a fixed
//! time, and prints throughput, p50 and p99 latency, and the server's peak RSS (VmHWM). Then the
//! overload run: 10x the clients against a small queue, checking that the server survives,
//! stays within its memory limits, completes every job it accepted and answers the rest 429.
//!
//! Loopback only; every loop is bounded in time and in count.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use clap::Parser;

#[derive(Parser)]
struct Args {
    /// The server binary.
    #[arg(long, default_value = "target/release/aobake")]
    server: PathBuf,
    /// Concurrent clients of the main run.
    #[arg(long, default_value_t = 8)]
    clients: usize,
    /// Seconds per run.
    #[arg(long, default_value_t = 30)]
    seconds: u64,
    /// Points of the cloud (sampled from the bunny, with normals).
    #[arg(long, default_value_t = 10_000)]
    points: usize,
    /// The server's --workers (default: its own, one per device).
    #[arg(long)]
    workers: Option<usize>,
    /// Skip the overload run.
    #[arg(long)]
    no_overload: bool,
    /// Overload: this many times the clients.
    #[arg(long, default_value_t = 10)]
    overload_factor: usize,
    /// Overload: the server's queue capacity.
    #[arg(long, default_value_t = 16)]
    overload_queue: usize,
    /// Overload: the server's --max-queued-bytes.
    #[arg(long, default_value_t = 8 << 20)]
    overload_queued_bytes: usize,
    /// More arguments for every `aobake serve` (e.g. `--server-arg=--data-dir=/tmp/d`).
    #[arg(long, allow_hyphen_values = true)]
    server_arg: Vec<String>,
    /// Worker processes (`aobake worker`) beside the server, for a server started with
    /// `--workers 0` and a shared --queue and --store.
    #[arg(long, default_value_t = 0)]
    worker_processes: usize,
    /// Arguments for every `aobake worker` (its --queue and --store, --workers, ...).
    #[arg(long, allow_hyphen_values = true)]
    worker_arg: Vec<String>,
}

/// At most this many requests per client and run, whatever the time.
const MAX_REQUESTS_PER_CLIENT: usize = 100_000;

struct Server {
    child: Child,
    base: String,
}

impl Server {
    fn start(bin: &PathBuf, extra: &[String]) -> Server {
        Server::start_as(bin, "serve", extra)
    }

    fn start_as(bin: &PathBuf, role: &str, extra: &[String]) -> Server {
        let mut child = Command::new(bin)
            .args([role, "--listen", "127.0.0.1:0"])
            .args(extra)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", bin.display()));
        let mut line = String::new();
        let stdout = child.stdout.take().expect("server stdout");
        BufReader::new(stdout)
            .read_line(&mut line)
            .expect("server address");
        let base = line.trim().rsplit(' ').next().unwrap_or("").to_string();
        assert!(
            base.starts_with("http://127.0.0.1:"),
            "server said {line:?}"
        );
        Server { child, base }
    }

    /// The server's VmHWM (peak resident set) in MiB.
    fn peak_rss_mib(&self) -> f64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id()))
            .unwrap_or_default();
        status
            .lines()
            .find_map(|l| l.strip_prefix("VmHWM:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
            .map_or(f64::NAN, |kb| kb / 1024.0)
    }

    /// CPU seconds (user + system) the server has used.
    fn cpu_seconds(&self) -> f64 {
        cpu_seconds(&format!("/proc/{}/stat", self.child.id()))
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().ok().flatten().is_none()
    }

    fn metric(&self, agent: &ureq::Agent, line_start: &str) -> Option<f64> {
        let text = agent
            .get(format!("{}/metrics", self.base))
            .call()
            .ok()?
            .body_mut()
            .read_to_string()
            .ok()?;
        text.lines()
            .find(|l| l.starts_with(line_start))
            .and_then(|l| l.rsplit(' ').next())
            .and_then(|v| v.parse().ok())
    }

    fn stop(mut self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let until = Instant::now() + Duration::from_secs(60);
        while self.alive() && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// utime + stime of a /proc/.../stat file, in seconds (clock ticks of 1/100 s on Linux).
fn cpu_seconds(stat_path: &str) -> f64 {
    let stat = std::fs::read_to_string(stat_path).unwrap_or_default();
    // Fields after the command name, which is in parentheses and may hold spaces.
    let rest = stat.rsplit_once(')').map_or("", |r| r.1);
    let f: Vec<f64> = rest
        .split_whitespace()
        .filter_map(|v| v.parse().ok())
        .collect();
    // utime and stime are fields 14 and 15 of the line, 12 and 13 after the name and state.
    f.get(10)
        .zip(f.get(11))
        .map_or(f64::NAN, |(u, s)| (u + s) / 100.0)
}

/// Busy CPU seconds of the whole machine so far (all cores; /proc/stat, 1/100 s ticks).
fn machine_busy_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let f: Vec<f64> = stat
        .lines()
        .next()
        .unwrap_or("")
        .split_whitespace()
        .skip(1)
        .filter_map(|v| v.parse().ok())
        .collect();
    // user nice system idle iowait irq softirq steal: all but idle and iowait.
    [0, 1, 2, 5, 6, 7]
        .iter()
        .filter_map(|&i| f.get(i))
        .sum::<f64>()
        / 100.0
}

/// CPU accounting of a run: who used the cores.
struct CpuUse {
    server: f64,
    client: f64,
    machine: f64,
}

impl CpuUse {
    fn now(server: &Server) -> CpuUse {
        CpuUse {
            server: server.cpu_seconds(),
            client: cpu_seconds("/proc/self/stat"),
            machine: machine_busy_seconds(),
        }
    }

    /// "server S s, clients C s, other processes O s of T core-seconds" since `start`.
    fn since(&self, start: &CpuUse, seconds: u64, cores: usize) -> String {
        let server = self.server - start.server;
        let client = self.client - start.client;
        let others = (self.machine - start.machine - server - client).max(0.0);
        format!(
            "CPU: server {server:.1} s, clients {client:.1} s, other processes {others:.1} s of {} core-s",
            seconds as usize * cores
        )
    }
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .into()
}

/// One request's outcome: latency, and the status (0: a transport error).
type Sample = (Duration, u16);

/// `clients` threads POST `body` to /v1/bake until `seconds` pass; on 429 a client waits
/// `backoff` and tries again.
fn load(
    base: &str,
    body: &Arc<Vec<u8>>,
    clients: usize,
    seconds: u64,
    backoff: Duration,
) -> Vec<Sample> {
    let stop = Arc::new(AtomicBool::new(false));
    let url = format!("{base}/v1/bake");
    let threads: Vec<_> = (0..clients)
        .map(|_| {
            let (url, body, stop) = (url.clone(), body.clone(), stop.clone());
            std::thread::spawn(move || {
                let agent = agent();
                let mut out = Vec::new();
                while !stop.load(Ordering::Relaxed) && out.len() < MAX_REQUESTS_PER_CLIENT {
                    let t0 = Instant::now();
                    let status = match agent
                        .post(&url)
                        .header("Content-Type", "application/x-ply")
                        .send(&body[..])
                    {
                        Ok(mut r) => {
                            let s = r.status().as_u16();
                            let ok = r.body_mut().with_config().limit(64 << 20).read_to_vec();
                            match ok {
                                Ok(b) if s != 200 || &b[..4.min(b.len())] == b"glTF" => s,
                                _ => 0,
                            }
                        }
                        Err(_) => 0,
                    };
                    out.push((t0.elapsed(), status));
                    if status == 429 {
                        std::thread::sleep(backoff);
                    }
                }
                out
            })
        })
        .collect();
    std::thread::sleep(Duration::from_secs(seconds));
    stop.store(true, Ordering::Relaxed);
    threads
        .into_iter()
        .flat_map(|t| t.join().unwrap_or_default())
        .collect()
}

fn percentile(sorted: &[Duration], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i].as_secs_f64() * 1e3
}

fn summarize(samples: &[Sample]) -> (usize, usize, usize, f64, f64) {
    let mut ok: Vec<Duration> = samples.iter().filter(|s| s.1 == 200).map(|s| s.0).collect();
    ok.sort();
    let rejected = samples.iter().filter(|s| s.1 == 429).count();
    let other = samples.len() - ok.len() - rejected;
    (
        ok.len(),
        rejected,
        other,
        percentile(&ok, 0.5),
        percentile(&ok, 0.99),
    )
}

fn probe_ready(base: &str) -> u16 {
    match agent().get(format!("{base}/readyz")).call() {
        Ok(r) => r.status().as_u16(),
        Err(ureq::Error::StatusCode(code)) => code,
        Err(_) => 0,
    }
}

fn cloud(points: usize) -> Vec<u8> {
    let bunny = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/bunny.ply");
    let scene = aobake::io::read_path(&bunny).expect("the bunny reads");
    let s = aobake::geometry::sampling::sample_mesh(&scene, points, 1).expect("sampling");
    aobake::io::ply_out::write_points(scene.origin, &s.positions, Some(&s.normals))
}

fn main() {
    let args = Args::parse();
    let body = Arc::new(cloud(args.points));
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!(
        "aobake service benchmark: {} points (binary PLY with normals, {} bytes), {} cores, {} s per run",
        args.points,
        body.len(),
        cores,
        args.seconds
    );

    // The main run: default server settings (but --workers and --server-arg when given).
    let mut workers: Vec<String> = args
        .workers
        .map(|w| vec!["--workers".to_string(), w.to_string()])
        .unwrap_or_default();
    workers.extend(args.server_arg.iter().cloned());
    let server = Server::start(&args.server, &workers);
    let worker_nodes: Vec<Server> = (0..args.worker_processes)
        .map(|_| Server::start_as(&args.server, "worker", &args.worker_arg))
        .collect();
    let until = Instant::now() + Duration::from_secs(60);
    while probe_ready(&server.base) != 200 {
        assert!(Instant::now() < until, "the service never got ready");
        std::thread::sleep(Duration::from_millis(50));
    }
    let probe = agent();
    // Warm up (first-touch allocations) outside the measurement.
    for _ in 0..3 {
        let _ = probe
            .post(format!("{}/v1/bake", server.base))
            .header("Content-Type", "application/x-ply")
            .send(&body[..]);
    }
    let cpu0 = CpuUse::now(&server);
    let samples = load(
        &server.base,
        &body,
        args.clients,
        args.seconds,
        Duration::from_millis(100),
    );
    let cpu = CpuUse::now(&server).since(&cpu0, args.seconds, cores);
    let (ok, rejected, other, p50, p99) = summarize(&samples);
    let mut label = args
        .workers
        .map_or("default workers".to_string(), |w| format!("--workers {w}"));
    if args.worker_processes > 0 {
        label.push_str(&format!(", {} worker processes", args.worker_processes));
    }
    println!(
        "| {} clients, {label} | {:.1} bakes/s | p50 {:.1} ms | p99 {:.1} ms | {} ok, {} 429, {} other errors | peak RSS {:.0} MiB | {cpu} |",
        args.clients,
        ok as f64 / args.seconds as f64,
        p50,
        p99,
        ok,
        rejected,
        other,
        server.peak_rss_mib()
    );
    server.stop();
    for w in worker_nodes {
        w.stop();
    }

    if args.no_overload {
        return;
    }
    // Overload: 10x the clients against a small queue and byte budget. A client that gets 429
    // retries after 10 ms (far sooner than Retry-After), to keep the pressure on.
    let clients = args.clients * args.overload_factor;
    let mut extra = vec![
        "--queue-capacity".to_string(),
        args.overload_queue.to_string(),
        "--max-queued-bytes".to_string(),
        args.overload_queued_bytes.to_string(),
    ];
    extra.extend(workers);
    let mut server = Server::start(&args.server, &extra);
    let cpu0 = CpuUse::now(&server);
    let samples = load(
        &server.base,
        &body,
        clients,
        args.seconds,
        Duration::from_millis(10),
    );
    let cpu = CpuUse::now(&server).since(&cpu0, args.seconds, cores);
    let (ok, rejected, other, p50, p99) = summarize(&samples);
    let alive = server.alive()
        && probe
            .get(format!("{}/livez", server.base))
            .call()
            .is_ok_and(|r| r.status() == 200);
    let succeeded = server
        .metric(&probe, "aobake_jobs_total{outcome=\"succeeded\"}")
        .unwrap_or(f64::NAN);
    let failed = server
        .metric(&probe, "aobake_jobs_total{outcome=\"failed\"}")
        .unwrap_or(f64::NAN);
    println!(
        "| overload: {clients} clients, queue {}, max-queued-bytes {} MiB | {:.1} bakes/s | p50 {:.1} ms | p99 {:.1} ms | {ok} ok, {rejected} 429, {other} other errors | peak RSS {:.0} MiB | alive after: {alive} | server counted {succeeded} succeeded, {failed} failed (clients got {ok} assets) | {cpu} |",
        args.overload_queue,
        args.overload_queued_bytes >> 20,
        ok as f64 / args.seconds as f64,
        p50,
        p99,
        server.peak_rss_mib()
    );
    server.stop();
}
