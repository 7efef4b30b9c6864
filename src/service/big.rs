//! Jobs too big to bake in memory (docs/out-of-core.md, "In the service"): the worker copies
//! the input blob into a work folder, bakes it out of core ([`plan::bake_file_tiled`]) and
//! uploads the result from its file, so that neither the input, the bake nor the result is
//! ever whole in memory.
//!
//! The worker never parses the copied file itself. Under `aobake serve` a child process of
//! aobake's own binary (the hidden `tiles-child` command) reads its header, decides whether the
//! bake fits in memory after all, and if not bakes it with the streamed readers; as every
//! decode does ([`crate::sandbox`]), a crash or a runaway ends the child, never the node with
//! its other jobs. The child limits its address space, open files and core dumps before it
//! reads a byte, and dies with the worker thread that started it. It writes its progress on
//! stdout as JSON lines (`{"stage": "ao"}`, `{"progress": 0.5}`) and ends with one line: its
//! report, its problem, or that the bake fits in memory (the worker then bakes the file in
//! memory, through the isolated decoder, which opens the file itself). The parent passes the
//! progress on to the job (it moves tile by tile) and kills the child when the job is
//! cancelled; the work folder is the parent's, removed whatever the child did.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{ExitCode, Stdio};
use std::sync::Mutex;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};

use super::jobs::{StoredSpec, TestHook};
use super::problem::{ApiError, Problem};
use crate::io::{InputFormat, OutputFormat};
use crate::plan::{self, BakeError, MemoryBudget, Report, IN_CORE_BYTES_PER_POINT};
use crate::progress::Observer;
use crate::stage::StageName;

/// The hidden subcommand that runs a tiled bake's child.
pub const COMMAND: &str = "tiles-child";

/// Points a byte of input may hold at most, per streamed format: binary PLY takes 12 bytes a
/// point and XYZ 6 (`0 0 0\n`), so one a byte bounds both; LAZ is refused beyond 64 a byte
/// (`io::las`). LAS takes 20 bytes a point, LAZ fewer: both are read as `Las`.
fn max_points_per_byte(format: InputFormat) -> Option<u64> {
    match format {
        InputFormat::Ply | InputFormat::Xyz => Some(1),
        InputFormat::Las => Some(64),
        // A scan may declare at most 8 records a byte (`io::e57`). Several scans may declare
        // more in all; such a file stays in memory, where the decoder's limits refuse it.
        InputFormat::E57 => Some(8),
        _ => None,
    }
}

/// The smallest tile a budget must hold beside [`plan::RESERVED_BYTES`]: 2^16 loaded points.
pub const LEAST_TILE_BYTES: u64 = (1 << 16) * plan::TILE_BYTES_PER_POINT;

/// Stderr kept from a child: the last bytes, the runtime's last words.
const STDERR_KEPT: usize = 16 << 10;
/// The longest line a child may write (a report is a few KB).
const MAX_LINE: u64 = 1 << 20;
/// How often a waiting parent looks at the job's cancel flag.
const CANCEL_POLL: Duration = Duration::from_millis(25);
/// Open files of a child: 256 tile files while binning, 256 results files while merging, the
/// input, the spill and the output.
const OPEN_FILES: u64 = 1024;
/// Address space of a child beside its budget: the binary, the threads' stacks, the
/// allocator's arenas (a 10^7-point tiled bake under 450 MiB peaks at 511 MiB of address
/// space and 336 MiB resident). Generous on purpose: the limit stops a runaway, the tiles keep
/// the budget.
const BASE_ADDRESS_SPACE: u64 = 1 << 30;
/// Address space a child may reserve per thread (glibc's arena of 64 MiB, a stack).
const THREAD_ADDRESS_SPACE: u64 = 128 << 20;
/// The child's wall-clock time: a minute, and 8 s a MiB of input (a 1.2 GB PLY of 10^8
/// points baked in 295 s on two cores; LAZ holds up to ten times the points a byte). A guard
/// against a runaway, far above any bake's time.
const WALL_TIME_BASE: Duration = Duration::from_secs(60);
const WALL_TIME_PER_MIB: Duration = Duration::from_secs(8);

/// How this node bakes the jobs that do not fit in memory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BigJobs {
    /// Memory one bake may use: a streamed input whose in-memory bake would need more is baked
    /// out of core within it. `None`: every job is baked in memory.
    pub budget: Option<u64>,
    /// Where the jobs' work folders go; `None`: the system's temporary folder.
    pub work_dir: Option<PathBuf>,
    /// Where the tiled bake runs.
    pub runner: Runner,
}

/// Where a tiled bake runs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Runner {
    /// In the worker's process (embedding, and services that decode in process).
    InProcess,
    /// In a child of aobake's own binary, with limits.
    Child(PathBuf),
}

/// A job's work folder, with its input copied in (named for its format, as the streamed
/// readers expect); removed with everything in it when dropped.
#[derive(Debug)]
pub struct Spool {
    dir: tempfile::TempDir,
    pub input: PathBuf,
}

impl Spool {
    /// Where the result of `format` goes.
    pub fn output(&self, format: OutputFormat) -> PathBuf {
        self.dir.path().join(format!("result.{}", format.name()))
    }
}

/// What a tiled bake left: the result file in the spool, and its report.
#[derive(Debug)]
pub struct TiledResult {
    pub spool: Spool,
    pub path: PathBuf,
    pub report: Report,
}

/// How a big job's bake ended.
#[derive(Debug)]
pub enum Tiled {
    Baked(TiledResult),
    /// The input fits the budget in memory after all: the spool goes back to the worker.
    Fits(Spool),
}

/// How a tiled bake ended other than with a result.
#[derive(Debug)]
pub enum TiledFailure {
    /// The job's problem, and the `reason` of a decode failure when the input was at fault.
    Failed(ApiError, Option<&'static str>),
    Cancelled,
}

impl BigJobs {
    /// Whether the tiled bake can read `format`.
    pub fn streams(format: InputFormat) -> bool {
        max_points_per_byte(format).is_some()
    }

    /// Whether an input blob of `len` bytes is to be copied into a file first: a format the
    /// tiled bake streams, large enough that its points might not fit the budget in memory.
    pub fn may_need_tiles(&self, format: InputFormat, len: u64) -> bool {
        let (Some(budget), Some(per_byte)) = (self.budget, max_points_per_byte(format)) else {
            return false;
        };
        len.saturating_mul(per_byte)
            .saturating_mul(IN_CORE_BYTES_PER_POINT)
            > budget
    }

    /// A fresh work folder for a job's input of `format`.
    pub fn spool(&self, format: InputFormat) -> std::io::Result<Spool> {
        let mut builder = tempfile::Builder::new();
        builder.prefix("aobake-job-");
        let dir = match &self.work_dir {
            Some(d) => builder.tempdir_in(d)?,
            None => builder.tempdir()?,
        };
        let input = dir.path().join(format!("input.{}", format.name()));
        Ok(Spool { dir, input })
    }

    /// Bakes the spooled input in tiles when it needs them: `stored` is the job's spec as its
    /// row holds it (the child resolves it again), `threads` the worker's share of the cores,
    /// `max_points` the service's limit.
    pub fn bake(
        &self,
        spool: Spool,
        stored: &str,
        (output, max_points): (OutputFormat, usize),
        threads: usize,
        observer: &dyn Observer,
        runtime: &tokio::runtime::Handle,
    ) -> Result<Tiled, TiledFailure> {
        let path = spool.output(output);
        let job = ChildJob {
            input: spool.input.clone(),
            output: path.clone(),
            work_dir: spool.dir.path().to_path_buf(),
            budget: self.budget.unwrap_or(u64::MAX),
            max_points: max_points as u64,
            spec: stored.to_string(),
        };
        let end = match &self.runner {
            Runner::InProcess => job.run(observer)?,
            Runner::Child(program) => {
                runtime.block_on(run_child(program, &job, threads, observer))?
            }
        };
        Ok(match end {
            End::Fits => Tiled::Fits(spool),
            End::Baked(report) => Tiled::Baked(TiledResult {
                spool,
                path,
                report,
            }),
        })
    }
}

/// One tiled bake, as the parent hands it to the child on its stdin.
#[derive(Debug, Serialize, Deserialize)]
struct ChildJob {
    input: PathBuf,
    output: PathBuf,
    work_dir: PathBuf,
    budget: u64,
    max_points: u64,
    /// The job's [`StoredSpec`] JSON.
    spec: String,
}

/// How a child's job ended well.
enum End {
    Baked(Report),
    Fits,
}

/// A line of the child's stdout.
#[derive(Debug, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
enum Line {
    Stage(String),
    Progress(f32),
    Report(Box<Report>),
    /// The bake fits in memory: nothing was baked.
    Fits,
    Failed {
        problem: Problem,
        reason: Option<String>,
    },
}

impl ChildJob {
    /// The bake itself, when it needs tiles: its report, or how it failed.
    fn run(&self, observer: &dyn Observer) -> Result<End, TiledFailure> {
        let spec = StoredSpec::resolve(&self.spec).map_err(|e| TiledFailure::Failed(e, None))?;
        let budget = MemoryBudget {
            bytes: self.budget,
            work_dir: Some(self.work_dir.clone()),
            max_points: Some(self.max_points),
        };
        let opts = &spec.options;
        if plan::tiled_points(&self.input, &self.output, opts, &budget).is_none() {
            return Ok(End::Fits);
        }
        match plan::bake_file_tiled(&self.input, &self.output, opts, &budget, observer) {
            Ok(report) => Ok(End::Baked(report)),
            Err(BakeError::Ao(crate::ao::AoError::Cancelled)) => Err(TiledFailure::Cancelled),
            Err(e) => {
                let reason = super::pool::decode_failure(&e);
                Err(TiledFailure::Failed(ApiError::from(e), reason))
            }
        }
    }
}

/// The child's command line: the limits it puts on itself. The job comes on stdin.
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct ChildArgs {
    /// RLIMIT_AS in bytes.
    #[arg(long)]
    pub address_space: u64,
    /// RLIMIT_NOFILE.
    #[arg(long)]
    pub open_files: u64,
}

/// Writes the child's lines on stdout, one JSON object a line.
struct LineObserver {
    out: Mutex<std::io::Stdout>,
    hook: TestHook,
}

impl LineObserver {
    fn send(&self, line: &Line) {
        if let Ok(text) = serde_json::to_string(line) {
            let mut out = self.out.lock().unwrap_or_else(|e| e.into_inner());
            // A parent that stopped reading has killed this child, or is about to.
            let _ = writeln!(out, "{text}").and_then(|()| out.flush());
        }
    }
}

impl Observer for LineObserver {
    fn stage(&self, name: StageName) {
        if self.hook == TestHook::AbortChild && name == StageName::Ao {
            std::process::abort();
        }
        self.send(&Line::Stage(name.as_str().to_string()));
    }

    fn progress(&self, fraction: f32) {
        self.send(&Line::Progress(fraction));
    }
}

/// Runs the child: exit 0 when its last line (a report, a problem, or that the bake fits)
/// was written.
pub fn child_main(args: ChildArgs) -> ExitCode {
    die_with_parent();
    if let Err(e) = limit_self(&args) {
        eprintln!("aobake {COMMAND}: cannot set the {e}");
        return ExitCode::from(3);
    }
    let mut text = String::new();
    if let Err(e) = std::io::stdin()
        .lock()
        .take(1 << 20)
        .read_to_string(&mut text)
    {
        eprintln!("aobake {COMMAND}: cannot read the job: {e}");
        return ExitCode::from(3);
    }
    let job: ChildJob = match serde_json::from_str(&text) {
        Ok(j) => j,
        Err(e) => {
            eprintln!("aobake {COMMAND}: a job that cannot be read: {e}");
            return ExitCode::from(3);
        }
    };
    let observer = LineObserver {
        out: Mutex::new(std::io::stdout()),
        // The parent only lets hooks into a spec when the service runs with test hooks.
        hook: StoredSpec::resolve(&job.spec).map_or(TestHook::None, |s| s.hook),
    };
    let last = match job.run(&observer) {
        Ok(End::Baked(report)) => Line::Report(Box::new(report)),
        Ok(End::Fits) => Line::Fits,
        Err(TiledFailure::Failed(e, reason)) => Line::Failed {
            problem: e.problem(),
            reason: reason.map(str::to_string),
        },
        // Nothing cancels a child but its parent, which kills it.
        Err(TiledFailure::Cancelled) => Line::Failed {
            problem: ApiError::ShuttingDown.problem(),
            reason: None,
        },
    };
    observer.send(&last);
    ExitCode::SUCCESS
}

/// A child outlives no worker: if the thread that started it ends (its process killed), the
/// kernel kills the child, so that no bake goes on for a job another node has taken.
fn die_with_parent() {
    #[cfg(target_os = "linux")]
    // SAFETY: prctl(PR_SET_PDEATHSIG) only sets the signal this process gets at its parent's
    // death.
    unsafe {
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
    }
}

/// The child's limits, set before the input is opened; hard limits equal the soft ones, so
/// they cannot be raised again.
fn limit_self(args: &ChildArgs) -> Result<(), String> {
    let set = |name: &str, resource: libc::__rlimit_resource_t, value: u64| {
        let lim = libc::rlimit {
            rlim_cur: value as libc::rlim_t,
            rlim_max: value as libc::rlim_t,
        };
        // SAFETY: setrlimit reads the struct we pass and changes only this process's limits.
        let rc = unsafe { libc::setrlimit(resource, &lim) };
        match rc {
            0 => Ok(()),
            _ => Err(format!("{name} limit: {}", std::io::Error::last_os_error())),
        }
    };
    set("core", libc::RLIMIT_CORE, 0)?;
    set("open files", libc::RLIMIT_NOFILE, args.open_files)?;
    set("address space", libc::RLIMIT_AS, args.address_space)
}

/// The parent's side: the child started, fed its job, its lines passed on to `observer`, and
/// killed (and reaped) when the job is cancelled.
async fn run_child(
    program: &Path,
    job: &ChildJob,
    threads: usize,
    observer: &dyn Observer,
) -> Result<End, TiledFailure> {
    let mut child = spawn_child(program, job.budget, threads)?;
    let (Some(mut stdin), Some(stdout), Some(stderr)) =
        (child.stdin.take(), child.stdout.take(), child.stderr.take())
    else {
        return Err(internal("no pipes to the out-of-core bake".into()));
    };
    let text = serde_json::to_vec(job).map_err(|e| internal(e.to_string()))?;
    let feed = async move {
        // A child that died early closes the pipe; its exit status says why.
        let _ = stdin.write_all(&text).await;
        drop(stdin);
    };
    let exchange = async {
        let ((), last, err) = tokio::join!(feed, follow(stdout, observer), tail(stderr));
        (last, err, child.wait().await)
    };
    let limit = wall_time(&job.input);
    let stopped = tokio::select! {
        done = exchange => Ok(done),
        () = cancel_asked(observer) => Err(TiledFailure::Cancelled),
        () = tokio::time::sleep(limit) => Err(TiledFailure::Failed(
            ApiError::Unprocessable(format!(
                "the out-of-core bake exceeded its time limit of {} s",
                limit.as_secs()
            )),
            Some("wall_time"),
        )),
    };
    let (last, err, status) = match stopped {
        Ok(done) => done,
        Err(e) => {
            // Killed and reaped before the work folder goes.
            let _ = child.kill().await;
            return Err(e);
        }
    };
    match last {
        Some(Line::Report(report)) => Ok(End::Baked(*report)),
        Some(Line::Fits) => Ok(End::Fits),
        Some(Line::Failed { problem, reason }) => {
            let reason = reason.as_deref().and_then(known_reason);
            Err(TiledFailure::Failed(ApiError::Recorded(problem), reason))
        }
        _ => Err(death(status, &String::from_utf8_lossy(&err), job.budget)),
    }
}

/// [`WALL_TIME_BASE`] and [`WALL_TIME_PER_MIB`] for the file `input`.
fn wall_time(input: &Path) -> Duration {
    let mib = std::fs::metadata(input).map_or(0, |m| m.len() >> 20);
    WALL_TIME_BASE
        .saturating_add(WALL_TIME_PER_MIB.saturating_mul(u32::try_from(mib).unwrap_or(u32::MAX)))
}

fn internal(why: String) -> TiledFailure {
    TiledFailure::Failed(ApiError::Internal(why), None)
}

/// The child, with its limits on its command line and the worker's share of the cores.
fn spawn_child(
    program: &Path,
    budget: u64,
    threads: usize,
) -> Result<tokio::process::Child, TiledFailure> {
    let address_space = budget
        .saturating_add(BASE_ADDRESS_SPACE)
        .saturating_add(THREAD_ADDRESS_SPACE.saturating_mul(threads as u64));
    tokio::process::Command::new(program)
        .arg(COMMAND)
        .arg(format!("--address-space={address_space}"))
        .arg(format!("--open-files={OPEN_FILES}"))
        .env_clear()
        .env("RAYON_NUM_THREADS", threads.max(1).to_string())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .map_err(|e| internal(format!("cannot run {}: {e}", program.display())))
}

/// The child's lines: progress passed on to `observer`; the last other line. A line longer
/// than [`MAX_LINE`] ends the reading (a child that writes one is broken).
async fn follow(stdout: tokio::process::ChildStdout, observer: &dyn Observer) -> Option<Line> {
    let mut reader = BufReader::new(stdout);
    let mut last = None;
    let mut buffer = Vec::new();
    loop {
        buffer.clear();
        let read = (&mut reader)
            .take(MAX_LINE)
            .read_until(b'\n', &mut buffer)
            .await;
        match read {
            Ok(0) | Err(_) => return last,
            Ok(_) if buffer.last() != Some(&b'\n') && buffer.len() as u64 == MAX_LINE => {
                return None
            }
            Ok(_) => {}
        }
        match serde_json::from_slice::<Line>(&buffer) {
            Ok(Line::Stage(name)) => {
                if let Some(stage) = StageName::from_name(&name) {
                    observer.stage(stage);
                }
            }
            Ok(Line::Progress(f)) => observer.progress(f),
            Ok(end) => last = Some(end),
            Err(_) => {}
        }
    }
}

/// The last [`STDERR_KEPT`] bytes of the child's stderr, read to its end (so that the child
/// never writes into a closed pipe).
async fn tail(mut stderr: tokio::process::ChildStderr) -> Vec<u8> {
    let mut kept = Vec::new();
    let mut chunk = vec![0u8; 4096];
    while let Ok(n @ 1..) = stderr.read(&mut chunk).await {
        kept.extend_from_slice(&chunk[..n]);
        if kept.len() > 2 * STDERR_KEPT {
            kept.drain(..kept.len() - STDERR_KEPT);
        }
    }
    let from = kept.len().saturating_sub(STDERR_KEPT);
    kept.split_off(from)
}

/// Returns once the job's cancel flag is up.
async fn cancel_asked(observer: &dyn Observer) {
    let mut tick = tokio::time::interval(CANCEL_POLL);
    loop {
        tick.tick().await;
        if observer.cancelled() {
            return;
        }
    }
}

/// The decode-failure reasons a child may name, as the metrics label them.
fn known_reason(reason: &str) -> Option<&'static str> {
    ["invalid", "too_large", "wall_time"]
        .into_iter()
        .find(|r| *r == reason)
}

/// Why a child died without its last line: its memory limit (a `422` saying so, as a
/// decoder's), or a crash (ours: a `500`).
fn death(
    status: std::io::Result<std::process::ExitStatus>,
    stderr: &str,
    budget: u64,
) -> TiledFailure {
    use std::os::unix::process::ExitStatusExt;
    if stderr.contains("memory allocation of") || stderr.contains("out of memory") {
        let why = format!(
            "the out-of-core bake exceeded its memory limit (a budget of {} MiB)",
            budget >> 20
        );
        return TiledFailure::Failed(ApiError::Unprocessable(why), Some("memory"));
    }
    let last = stderr
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("");
    tracing::warn!(stderr = last, "the out-of-core bake died");
    internal(match status {
        Ok(s) if s.success() => "the out-of-core bake ended without an answer".into(),
        Ok(s) => match s.signal() {
            Some(sig) => format!("the out-of-core bake crashed (signal {sig})"),
            None => format!("the out-of-core bake crashed ({s})"),
        },
        Err(e) => format!("the out-of-core bake could not be waited for: {e}"),
    })
}
