//! The decoder child: `aobake decode-child ...`, started by [`super::Decoder::Isolated`], never
//! by a user. It limits itself before it reads a byte of the model, decodes on a thread with a
//! known stack, writes the [`super::wire`] answer on stdout and exits 0. Any other exit (an
//! abort, a signal, a stack overflow) is the parent's to classify.

use std::io::{Read, Write};
use std::path::PathBuf;
use std::process::ExitCode;

use super::wire;
use super::{refusal_class, DecodeJob, Input, Isolation, BASE_ADDRESS_SPACE};
use crate::io::{DecodeLimits, InputFormat};

/// The hidden subcommand that runs a child.
pub const COMMAND: &str = "decode-child";

/// The child's command line: the job and the limits it puts on itself.
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct ChildArgs {
    /// Input format (`InputFormat::name`).
    #[arg(long)]
    pub format: String,
    /// Read the model from this file instead of stdin.
    #[arg(long)]
    pub input: Option<PathBuf>,
    /// Folder of a `.gltf`'s external buffers.
    #[arg(long)]
    pub base_dir: Option<PathBuf>,
    #[arg(long)]
    pub max_points: usize,
    #[arg(long)]
    pub max_bytes: usize,
    /// RLIMIT_AS in bytes.
    #[arg(long)]
    pub address_space: u64,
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
    pub(super) fn for_job(iso: &Isolation, job: &DecodeJob<'_>) -> ChildArgs {
        ChildArgs {
            format: job.format.name().to_string(),
            input: match job.input {
                Input::File(p) => Some(p.to_path_buf()),
                Input::Bytes(_) => None,
            },
            base_dir: job.base_dir.map(PathBuf::from),
            max_points: job.limits.max_points,
            max_bytes: job.limits.max_bytes,
            address_space: iso
                .memory_bytes
                .saturating_add(iso.stack_bytes as u64)
                .saturating_add(BASE_ADDRESS_SPACE),
            // RLIMIT_CPU counts whole seconds: round up, never to 0 (which would be no time).
            cpu_seconds: iso
                .cpu_time
                .map(|t| t.as_secs() + u64::from(t.subsec_nanos() > 0)),
            stack_bytes: iso.stack_bytes,
            open_files: iso.open_files,
        }
    }

    /// The arguments after [`COMMAND`], as clap parses them back.
    pub(super) fn to_args(&self) -> Vec<std::ffi::OsString> {
        let mut a: Vec<std::ffi::OsString> = Vec::new();
        let mut push = |k: &str, v: std::ffi::OsString| {
            a.push(format!("--{k}").into());
            a.push(v);
        };
        push("format", self.format.clone().into());
        if let Some(p) = &self.input {
            push("input", p.clone().into());
        }
        if let Some(p) = &self.base_dir {
            push("base-dir", p.clone().into());
        }
        push("max-points", self.max_points.to_string().into());
        push("max-bytes", self.max_bytes.to_string().into());
        push("address-space", self.address_space.to_string().into());
        if let Some(s) = self.cpu_seconds {
            push("cpu-seconds", s.to_string().into());
        }
        push("stack-bytes", self.stack_bytes.to_string().into());
        push("open-files", self.open_files.to_string().into());
        a
    }
}

#[derive(Debug, thiserror::Error)]
enum ChildError {
    #[error("unknown input format {0:?}")]
    Format(String),
    #[error("cannot set the {0} limit: {1}")]
    Limit(&'static str, std::io::Error),
    #[error("cannot start the decode thread: {0}")]
    Thread(std::io::Error),
    #[error("cannot read the model from stdin: {0}")]
    Stdin(std::io::Error),
    #[error("cannot write the answer: {0}")]
    Stdout(std::io::Error),
    #[error("the reader panicked")]
    Panicked,
}

/// Runs the child. Exit 0 when an answer (a scene or a refusal) was written.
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
    let format = InputFormat::from_name(&args.format)
        .ok_or_else(|| ChildError::Format(args.format.clone()))?;
    limit_self(args)?;
    let bytes = match &args.input {
        // The file is the reader's to open: its error is a refusal like any other.
        Some(_) => Vec::new(),
        None => {
            let mut b = Vec::new();
            std::io::stdin()
                .lock()
                .read_to_end(&mut b)
                .map_err(ChildError::Stdin)?;
            b
        }
    };
    let limits = DecodeLimits {
        max_points: args.max_points,
        max_bytes: args.max_bytes,
    };
    let input_path = args.input.clone();
    let base_dir = args.base_dir.clone();
    let answer = std::thread::Builder::new()
        .name("decode".into())
        .stack_size(args.stack_bytes)
        .spawn(move || {
            let job = DecodeJob {
                input: match &input_path {
                    Some(p) => Input::File(p),
                    None => Input::Bytes(&bytes),
                },
                format,
                base_dir: base_dir.as_deref(),
                limits,
            };
            match super::decode_here(&job) {
                Ok(scene) => wire::encode_scene(&scene),
                Err(e) => wire::encode_refusal(refusal_class(&e), &e.to_string()),
            }
        })
        .map_err(ChildError::Thread)?
        .join()
        .map_err(|_| ChildError::Panicked)?;
    let mut out = std::io::stdout().lock();
    out.write_all(&answer)
        .and_then(|()| out.flush())
        .map_err(ChildError::Stdout)
}

/// The child's limits, set before any untrusted byte is read; hard limits equal the soft ones
/// (the CPU's hard limit one second later, so SIGXCPU comes first), so they cannot be raised.
fn limit_self(args: &ChildArgs) -> Result<(), ChildError> {
    let set = |name: &'static str, resource, soft: u64, hard: u64| {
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
    };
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
    set(
        "address space",
        libc::RLIMIT_AS,
        args.address_space,
        args.address_space,
    )?;
    Ok(())
}
