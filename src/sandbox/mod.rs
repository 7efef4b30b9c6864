//! Decoding untrusted bytes where a crash or a runaway cannot take the caller down.
//!
//! A reader that meets a hostile model can abort the process (an allocation of 64 GiB), overflow
//! its stack (nesting 2 000 deep) or run without end; none of those can be caught inside the
//! process, and in the service that process holds every other job. [`Decoder::Isolated`]
//! therefore decodes in a child process of aobake's own binary (the hidden `decode-child`
//! command, [`child`]), which limits itself before it reads a byte: address space, CPU time,
//! open files, no core dumps, no files written; USD's recursive parser runs on a thread with the
//! isolation's stack.
//! The parent adds a wall-clock limit and the job's cancel flag, and reads back the scene in
//! the checked layout of [`wire`]. Whatever the child does, the parent gets a [`DecodeError`]
//! that says which limit was exceeded, or that the decoder crashed, and carries on.
//!
//! [`Decoder::InProcess`] runs the same readers in the calling process: for embedding, tests,
//! and machines where spawning is not possible.

pub mod child;
pub mod wire;

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::io::{self, DecodeLimits, InputFormat, IoError};
use crate::progress::Observer;
use crate::scene::Scene;

pub use wire::RefusalClass;

/// Stderr kept from a child, enough for the runtime's last words.
const STDERR_KEPT: u64 = 16 << 10;
/// How often a waiting parent looks at the cancel flag.
const CANCEL_POLL: Duration = Duration::from_millis(25);
/// Address space a child needs beside the decode budget and the USD parse thread's stack: the
/// main thread's stack, the allocator's arenas, the runtime (the limit is set once the binary is
/// mapped, so that does not count). A child decoding a 10 000-point PLY runs under a 24 MiB
/// limit (measured with `aobake decode-child`); 64 MiB leaves room.
pub const BASE_ADDRESS_SPACE: u64 = 64 << 20;

/// Where and how decoding runs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Decoder {
    /// In the calling process: no protection against aborts, stack overflows or runaways.
    InProcess,
    /// In a child process with limits.
    Isolated(Isolation),
}

/// The limits of an isolated decoder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Isolation {
    /// aobake's own binary (it has the hidden `decode-child` command).
    pub program: PathBuf,
    /// Address space of the child beyond [`BASE_ADDRESS_SPACE`]: what decoding may allocate.
    pub memory_bytes: u64,
    /// CPU time of the child; `None`: unlimited.
    pub cpu_time: Option<Duration>,
    /// Wall-clock time the parent waits before it kills the child; `None`: unlimited.
    pub wall_time: Option<Duration>,
    /// Stack of the thread USD's recursive parser runs on (the other readers run on the
    /// child's main thread).
    pub stack_bytes: usize,
    /// Open files of the child (its stdin, stdout and stderr, the input file, a glTF's
    /// external buffers).
    pub open_files: u64,
    /// Keep a child started ahead for the next job (a service); a one-off bake (the CLI) does not.
    pub keep_spare: bool,
}

impl Isolation {
    /// Limits for `program` with the service's defaults: 1 GiB, 60 s of CPU and of wall time,
    /// a 64 MiB stack, 32 open files, a spare child kept ready.
    pub fn new(program: impl Into<PathBuf>) -> Isolation {
        Isolation {
            program: program.into(),
            memory_bytes: 1 << 30,
            cpu_time: Some(Duration::from_secs(60)),
            wall_time: Some(Duration::from_secs(60)),
            stack_bytes: 64 << 20,
            open_files: 32,
            keep_spare: true,
        }
    }
}

impl Isolation {
    /// The error of a child that cannot be run or talked to.
    fn spawn_error(&self, source: std::io::Error) -> DecodeError {
        DecodeError::Spawn {
            program: self.program.display().to_string(),
            source,
        }
    }
}

/// What to decode.
#[derive(Debug, Clone, Copy)]
pub enum Input<'a> {
    /// Bytes held in memory (an upload); an isolated child gets them on its stdin.
    Bytes(&'a [u8]),
    /// A file, read by whoever decodes (an isolated child opens it itself, so the parent never
    /// holds the raw bytes).
    File(&'a Path),
}

/// One decode.
#[derive(Debug, Clone, Copy)]
pub struct DecodeJob<'a> {
    pub input: Input<'a>,
    pub format: InputFormat,
    /// Resolves a `.gltf`'s external buffers; `None` refuses them (an upload is one file).
    pub base_dir: Option<&'a Path>,
    pub limits: DecodeLimits,
}

/// A limit an isolated decoder ran into.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Limit {
    Memory(u64),
    CpuTime(Duration),
    WallTime(Duration),
    Stack(usize),
}

impl std::fmt::Display for Limit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Limit::Memory(b) => write!(f, "memory limit of {} MiB", b >> 20),
            Limit::CpuTime(t) => write!(f, "CPU time limit of {} s", t.as_secs_f64()),
            Limit::WallTime(t) => write!(f, "time limit of {} s", t.as_secs_f64()),
            Limit::Stack(b) => write!(
                f,
                "stack limit of {} MiB (the model nests too deep)",
                b >> 20
            ),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    /// The reader refused the model (in this process).
    #[error(transparent)]
    Io(#[from] IoError),
    /// The reader refused the model (in the child).
    #[error("{message}")]
    Refused {
        class: RefusalClass,
        message: String,
    },
    #[error("decoding the model exceeded the {0}")]
    Limit(Limit),
    /// The child died another way: a bug in a reader, not a fault of the client's.
    #[error("the decoder crashed ({0})")]
    Crashed(String),
    #[error("cannot run the decoder {program}: {source}")]
    Spawn {
        program: String,
        source: std::io::Error,
    },
    #[error("cancelled")]
    Cancelled,
}

impl DecodeError {
    /// The `reason` label of `aobake_decode_failures_total`.
    pub fn reason(&self) -> &'static str {
        match self {
            DecodeError::Io(e) => DecodeError::reason_of(e),
            DecodeError::Refused { class, .. } => match class {
                RefusalClass::Invalid => "invalid",
                RefusalClass::TooLarge => "too_large",
            },
            DecodeError::Limit(Limit::Memory(_)) => "memory",
            DecodeError::Limit(Limit::CpuTime(_)) => "cpu_time",
            DecodeError::Limit(Limit::WallTime(_)) => "wall_time",
            DecodeError::Limit(Limit::Stack(_)) => "stack",
            DecodeError::Crashed(_) => "crashed",
            DecodeError::Spawn { .. } => "spawn",
            DecodeError::Cancelled => "cancelled",
        }
    }
}

impl DecodeError {
    /// The `reason` of a reader's own error.
    pub fn reason_of(e: &IoError) -> &'static str {
        match refusal_class(e) {
            RefusalClass::Invalid => "invalid",
            RefusalClass::TooLarge => "too_large",
        }
    }
}

/// How the API classes a reader's error: over a limit its headers showed, or unreadable.
pub fn refusal_class(e: &IoError) -> RefusalClass {
    match e {
        IoError::TooManyPoints { .. } | IoError::OverBudget { .. } => RefusalClass::TooLarge,
        _ => RefusalClass::Invalid,
    }
}

impl Decoder {
    /// Decodes `job`, stopping early (with [`DecodeError::Cancelled`]) when the observer asks.
    pub fn decode(
        &self,
        job: &DecodeJob<'_>,
        observer: &dyn Observer,
    ) -> Result<Scene, DecodeError> {
        match self {
            Decoder::InProcess => Ok(decode_here(job)?),
            Decoder::Isolated(iso) => decode_isolated(iso, job, observer),
        }
    }

    pub fn is_isolated(&self) -> bool {
        matches!(self, Decoder::Isolated(_))
    }
}

/// The readers, in this process.
pub(crate) fn decode_here(job: &DecodeJob<'_>) -> Result<Scene, IoError> {
    match job.input {
        Input::Bytes(bytes) => io::read_bytes_limited(bytes, job.format, job.base_dir, &job.limits),
        Input::File(path) => {
            let bytes = std::fs::read(path).map_err(|source| IoError::File {
                path: path.display().to_string(),
                source,
            })?;
            io::read_bytes_limited(&bytes, job.format, job.base_dir, &job.limits)
        }
    }
}

/// The runtime that drives every child's pipes, clock and reaping: one per process, so that a
/// spare child spawned for one bake can serve the next (a tokio child belongs to the runtime
/// that spawned it). Bakes run on plain threads (a CLI thread, a service worker) and block on it.
fn runtime() -> std::io::Result<&'static tokio::runtime::Runtime> {
    static RUNTIME: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    if let Some(rt) = RUNTIME.get() {
        return Ok(rt);
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("aobake-decoders")
        .enable_all()
        .build()?;
    // Two threads may race to build it: the loser's runtime is dropped unused.
    Ok(RUNTIME.get_or_init(|| rt))
}

/// Children started ahead, each waiting for one job: a job takes one and a replacement is
/// started beside it, so the start of a process (about 2 ms) is off the job's path.
static SPARES: Mutex<Vec<(Isolation, tokio::process::Child)>> = Mutex::new(Vec::new());

fn spawn_child(iso: &Isolation) -> std::io::Result<tokio::process::Child> {
    tokio::process::Command::new(&iso.program)
        .arg(child::COMMAND)
        .args(child::ChildArgs::for_isolation(iso).to_args())
        .env_clear()
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
}

/// A child for one job: a live spare if there is one, else a new one; and, when the isolation
/// keeps spares, a replacement started in the background.
fn take_child(iso: &Isolation) -> std::io::Result<tokio::process::Child> {
    let spare = {
        let mut spares = SPARES
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let mut found = None;
        while let Some(i) = spares.iter().position(|(s, _)| s == iso) {
            let (_, mut c) = spares.swap_remove(i);
            // A spare that died while waiting (killed from outside) is reaped, not used.
            if matches!(c.try_wait(), Ok(None)) {
                found = Some(c);
                break;
            }
        }
        found
    };
    let child = match spare {
        Some(c) => c,
        None => spawn_child(iso)?,
    };

    if iso.keep_spare {
        let iso = iso.clone();
        tokio::spawn(async move {
            match spawn_child(&iso) {
                Ok(c) => SPARES
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .push((iso, c)),
                Err(e) => tracing::warn!(error = %e, "cannot start a spare decoder"),
            }
        });
    }
    Ok(child)
}

fn decode_isolated(
    iso: &Isolation,
    job: &DecodeJob<'_>,
    observer: &dyn Observer,
) -> Result<Scene, DecodeError> {
    let spawn_error = |source| iso.spawn_error(source);
    if tokio::runtime::Handle::try_current().is_ok() {
        // Blocking on the decoders' runtime from inside another would panic.
        return Err(spawn_error(std::io::Error::other(
            "an isolated decode was started from async code; run it on a blocking thread",
        )));
    }
    let rt = runtime().map_err(spawn_error)?;
    let child = {
        let _entered = rt.enter();
        take_child(iso).map_err(spawn_error)?
    };
    rt.block_on(run_child(iso, child, job, observer))
}

async fn run_child(
    iso: &Isolation,
    mut proc: tokio::process::Child,
    job: &DecodeJob<'_>,
    observer: &dyn Observer,
) -> Result<Scene, DecodeError> {
    let spawn_error = |source| iso.spawn_error(source);
    let (Some(mut stdin), Some(stdout), Some(stderr)) =
        (proc.stdin.take(), proc.stdout.take(), proc.stderr.take())
    else {
        return Err(DecodeError::Crashed("no pipes to the decoder".into()));
    };
    widen_pipe(&stdin);
    widen_pipe(&stdout);
    let header = wire::encode_job(&wire::JobHeader {
        format: job.format.name().to_string(),
        max_points: job.limits.max_points as u64,
        max_bytes: job.limits.max_bytes as u64,
        base_dir: job.base_dir.map(PathBuf::from),
        input: match job.input {
            Input::File(p) => Some(p.to_path_buf()),
            Input::Bytes(_) => None,
        },
    });
    // The answer holds at most the decoded scene, which the budget bounds.
    let answer_limit = iso.memory_bytes.saturating_add(1 << 20);
    let feed = async move {
        // A child that stops reading (it died, or refused early) closes the pipe: not an
        // error of ours, its exit status says what happened.
        let _ = stdin.write_all(&header).await;
        if let Input::Bytes(bytes) = job.input {
            let _ = stdin.write_all(&wire::encode_length(bytes.len())).await;
            let _ = stdin.write_all(bytes).await;
        }
        drop(stdin);
    };
    let read_answer = async {
        let mut out: Vec<u8> = Vec::new();
        let r = stdout.take(answer_limit + 1).read_to_end(&mut out).await;
        r.map(|_| out)
    };
    let read_stderr = async {
        let mut err: Vec<u8> = Vec::new();
        let _ = stderr.take(STDERR_KEPT).read_to_end(&mut err).await;
        err
    };
    let exchange = async {
        let ((), answer, err) = tokio::join!(feed, read_answer, read_stderr);
        let status = proc.wait().await;
        (answer, err, status)
    };
    let cancelled = async {
        let mut tick = tokio::time::interval(CANCEL_POLL);
        loop {
            tick.tick().await;
            if observer.cancelled() {
                return;
            }
        }
    };
    let timeout = async {
        match iso.wall_time {
            Some(t) => tokio::time::sleep(t).await,
            None => std::future::pending().await,
        }
    };
    let stopped = tokio::select! {
        done = exchange => Ok(done),
        () = cancelled => Err(DecodeError::Cancelled),
        () = timeout => Err(DecodeError::Limit(Limit::WallTime(iso.wall_time.unwrap_or_default()))),
    };
    let (answer, err, status) = match stopped {
        Ok(done) => done,
        Err(e) => {
            // Killed and reaped here, so no child outlives its job, not even as a zombie.
            let _ = proc.kill().await;
            return Err(e);
        }
    };
    let status = status.map_err(spawn_error)?;
    let err = String::from_utf8_lossy(&err);
    if !status.success() {
        return Err(classify_death(iso, status, &err));
    }
    let answer = answer.map_err(spawn_error)?;
    if answer.len() as u64 > answer_limit {
        return Err(DecodeError::Limit(Limit::Memory(iso.memory_bytes)));
    }
    match wire::decode(&answer) {
        Ok(wire::Answer::Scene(scene)) => Ok(scene),
        Ok(wire::Answer::Refused { class, message }) => {
            Err(DecodeError::Refused { class, message })
        }
        Err(e) => Err(DecodeError::Crashed(e.to_string())),
    }
}

/// Asks for a 1 MiB pipe buffer (Linux's default ceiling for unprivileged processes) instead
/// of 64 KiB: a model and its answer then cross in a few wakeups instead of dozens. Best
/// effort: where it is refused, the default buffer works, only slower.
fn widen_pipe(pipe: &impl std::os::fd::AsRawFd) {
    #[cfg(target_os = "linux")]
    // SAFETY: fcntl on a descriptor we own; F_SETPIPE_SZ only resizes the pipe's buffer.
    unsafe {
        libc::fcntl(pipe.as_raw_fd(), libc::F_SETPIPE_SZ, 1 << 20);
    }
}

/// Why a child that did not answer died: a limit it hit, told by its signal or by the Rust
/// runtime's last words on stderr, or a crash.
fn classify_death(iso: &Isolation, status: std::process::ExitStatus, stderr: &str) -> DecodeError {
    use std::os::unix::process::ExitStatusExt;
    let signal = status.signal();
    if stderr.contains("memory allocation of") || stderr.contains("out of memory") {
        return DecodeError::Limit(Limit::Memory(iso.memory_bytes));
    }
    if stderr.contains("has overflowed its stack") {
        return DecodeError::Limit(Limit::Stack(iso.stack_bytes));
    }
    if signal == Some(libc::SIGXCPU) {
        return DecodeError::Limit(Limit::CpuTime(iso.cpu_time.unwrap_or_default()));
    }
    // The last line says what the runtime saw (a panic's location, a signal); it is logged,
    // not sent to the client, since a panic message may quote the model.
    let last = stderr
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("");
    tracing::warn!(%status, stderr = last, "the decoder died");
    DecodeError::Crashed(match signal {
        Some(s) => format!("signal {s}"),
        None => status.to_string(),
    })
}
