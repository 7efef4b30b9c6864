//! The decoder child: `aobake decode-child ...`, started by [`super::Decoder::Isolated`], never
//! by a user. It limits itself before it reads a byte of a model, waits for one job on stdin (a spare child
//! waits until a job comes; stdin closing without one ends it quietly), decodes it (USD's
//! recursive parser on a thread with the isolation's stack), writes the [`super::wire`] answer
//! on stdout and exits 0. Any other exit (an abort, a signal, a stack overflow) is the parent's
//! to classify.

use std::io::Write;
use std::process::ExitCode;

use super::wire;
use super::{refusal_class, DecodeJob, Input, Isolation, BASE_ADDRESS_SPACE};
use crate::io::{DecodeLimits, InputFormat};

/// The hidden subcommand that runs a child.
pub const COMMAND: &str = "decode-child";

/// The child's command line: the limits it puts on itself. The job comes on stdin.
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct ChildArgs {
    /// The decode budget in bytes: RLIMIT_AS is this, the base ([`BASE_ADDRESS_SPACE`]) and,
    /// for USD, the parse thread's stack.
    #[arg(long)]
    pub memory_bytes: u64,
    /// RLIMIT_CPU in seconds.
    #[arg(long)]
    pub cpu_seconds: Option<u64>,
    #[arg(long)]
    pub stack_bytes: usize,
    /// RLIMIT_NOFILE.
    #[arg(long)]
    pub open_files: u64,
}

impl ChildArgs {
    pub(super) fn for_isolation(iso: &Isolation) -> ChildArgs {
        ChildArgs {
            memory_bytes: iso.memory_bytes,
            // RLIMIT_CPU counts whole seconds: round up, never to 0 (which would be no time).
            cpu_seconds: iso
                .cpu_time
                .map(|t| t.as_secs() + u64::from(t.subsec_nanos() > 0)),
            stack_bytes: iso.stack_bytes,
            open_files: iso.open_files,
        }
    }

    /// The arguments after [`COMMAND`], as clap parses them back.
    pub(super) fn to_args(&self) -> Vec<String> {
        let mut a = vec![
            format!("--memory-bytes={}", self.memory_bytes),
            format!("--stack-bytes={}", self.stack_bytes),
            format!("--open-files={}", self.open_files),
        ];
        if let Some(s) = self.cpu_seconds {
            a.push(format!("--cpu-seconds={s}"));
        }
        a
    }
}

#[derive(Debug, thiserror::Error)]
enum ChildError {
    #[error("unknown input format {0:?}")]
    Format(String),
    #[error("cannot set the {0} limit: {1}")]
    Limit(&'static str, std::io::Error),
    #[error("cannot read the job from stdin: {0}")]
    Stdin(std::io::Error),
    #[error("cannot write the answer: {0}")]
    Stdout(std::io::Error),
}

/// Runs the child. Exit 0 when an answer (a scene or a refusal) was written, or when no job
/// came.
pub fn run(args: ChildArgs) -> ExitCode {
    match serve(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("aobake decode-child: {e}");
            ExitCode::from(3)
        }
    }
}

fn serve(args: &ChildArgs) -> Result<(), ChildError> {
    limit_self(args)?;
    let mut stdin = std::io::stdin().lock();
    let Some(job) = wire::read_job(&mut stdin).map_err(ChildError::Stdin)? else {
        return Ok(());
    };
    let format = InputFormat::from_name(&job.format)
        .ok_or_else(|| ChildError::Format(job.format.clone()))?;
    // Set once the format is known (the header comes from the parent), before any byte of the
    // model is read: only USD reserves a parse stack.
    limit_address_space(args, format)?;
    let bytes = match &job.input {
        // The file is the reader's to open: its error is a refusal like any other.
        Some(_) => Vec::new(),
        None => wire::read_model(&mut stdin).map_err(ChildError::Stdin)?,
    };
    drop(stdin);
    let limits = DecodeLimits {
        max_points: usize::try_from(job.max_points).unwrap_or(usize::MAX),
        max_bytes: usize::try_from(job.max_bytes).unwrap_or(usize::MAX),
        stack_bytes: args.stack_bytes,
    };
    // On the main thread: the one reader that recurses deeply (USD's) runs on a thread of its
    // own with `limits.stack_bytes`, so no second large stack is reserved here.
    let decode = DecodeJob {
        input: match &job.input {
            Some(p) => Input::File(p),
            None => Input::Bytes(&bytes),
        },
        format,
        base_dir: job.base_dir.as_deref(),
        limits,
    };
    let answer = match super::decode_here(&decode) {
        Ok(scene) => wire::encode_scene(&scene),
        Err(e) => wire::encode_refusal(refusal_class(&e), &e.to_string()),
    };
    let mut out = std::io::stdout().lock();
    out.write_all(&answer)
        .and_then(|()| out.flush())
        .map_err(ChildError::Stdout)
}

/// The child's limits, set before any untrusted byte is read; hard limits equal the soft ones
/// (the CPU's hard limit one second later, so SIGXCPU comes first), so they cannot be raised.
/// Sets one limit of this process.
fn set_limit(
    name: &'static str,
    resource: libc::__rlimit_resource_t,
    soft: u64,
    hard: u64,
) -> Result<(), ChildError> {
    let lim = libc::rlimit {
        rlim_cur: soft as libc::rlim_t,
        rlim_max: hard as libc::rlim_t,
    };
    // SAFETY: setrlimit reads the struct we pass and changes only this process's limits.
    let rc = unsafe { libc::setrlimit(resource, &lim) };
    if rc == 0 {
        Ok(())
    } else {
        Err(ChildError::Limit(name, std::io::Error::last_os_error()))
    }
}

fn limit_self(args: &ChildArgs) -> Result<(), ChildError> {
    let set = set_limit;
    set("core", libc::RLIMIT_CORE, 0, 0)?;
    // Nothing is written to files: stdout is a pipe.
    set("file size", libc::RLIMIT_FSIZE, 0, 0)?;
    set(
        "open files",
        libc::RLIMIT_NOFILE,
        args.open_files,
        args.open_files,
    )?;
    if let Some(s) = args.cpu_seconds {
        set("CPU time", libc::RLIMIT_CPU, s.max(1), s.max(1) + 1)?;
    }
    Ok(())
}

/// RLIMIT_AS for a job of `format`: the budget, the base and, for USD, its parse stack.
fn limit_address_space(args: &ChildArgs, format: InputFormat) -> Result<(), ChildError> {
    let usd = matches!(
        format,
        InputFormat::Usd | InputFormat::Usda | InputFormat::Usdc | InputFormat::Usdz
    );
    let bytes = args
        .memory_bytes
        .saturating_add(BASE_ADDRESS_SPACE)
        .saturating_add(if usd { args.stack_bytes as u64 } else { 0 });
    set_limit("address space", libc::RLIMIT_AS, bytes, bytes)
}
