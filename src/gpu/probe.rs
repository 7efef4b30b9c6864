//! Whether the preferred adapter is a hardware GPU, asked of a child process, so that
//! `--device auto` loads no Vulkan driver into a process that will bake on the CPU.
//!
//! Loading the Vulkan loader and its drivers costs a process about 60 MB (lavapipe brings
//! LLVM), whether or not a device is then opened, and `auto` keeps the CPU on a software
//! adapter (`backend::select`, a layer above): on a machine without a GPU that was 6 bytes a
//! point of a 10^7-point bake (docs/benchmarks.md, "Memory per point"). A binary that answers
//! [`COMMAND`] (aobake does) names itself with [`set_program`]; then the first `auto` job of
//! the process runs `PROGRAM COMMAND`, which prints one [`Found`] word, and only a hardware
//! answer opens the adapter here. Without a program, or where the program cannot be started,
//! the adapter is opened here as before; a child that crashes, hangs or answers nonsense is
//! taken as no adapter (the driver it loaded would do the same here).

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// The hidden CLI command that prints the probe's answer.
pub const COMMAND: &str = "gpu-probe";

/// How long the child may take (opening a driver takes well under a second; a hung one must
/// not hold a bake).
const TIMEOUT: Duration = Duration::from_secs(20);

/// What the preferred adapter is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Found {
    Hardware,
    /// A software rasteriser on the CPU (lavapipe, SwiftShader, WARP).
    Software,
    /// No adapter.
    NoAdapter,
}

impl Found {
    pub fn word(self) -> &'static str {
        match self {
            Found::Hardware => "hardware",
            Found::Software => "software",
            Found::NoAdapter => "none",
        }
    }

    pub fn parse(word: &str) -> Option<Found> {
        [Found::Hardware, Found::Software, Found::NoAdapter]
            .into_iter()
            .find(|f| f.word() == word.trim())
    }
}

static PROGRAM: OnceLock<PathBuf> = OnceLock::new();
static ANSWER: OnceLock<Option<Found>> = OnceLock::new();

/// Names the binary that answers [`COMMAND`]: this process's own, for aobake. Later calls
/// change nothing.
pub fn set_program(program: PathBuf) {
    let _ = PROGRAM.set(program);
}

/// The preferred adapter as the child found it, asked once per process (so a program must be
/// set before the first `auto` job); `None` without a program or where it cannot be started.
pub fn preferred() -> Option<Found> {
    *ANSWER.get_or_init(|| {
        let program = PROGRAM.get()?;
        let found = ask(program);
        if found.is_none() {
            tracing::warn!(program = %program.display(), "the GPU probe could not start; opening the adapter here");
        }
        found
    })
}

/// This process's answer, for [`COMMAND`]: the preferred adapter's type, no device opened.
pub fn answer() -> Found {
    match super::preferred_adapter() {
        Some(info) if super::is_hardware(info.device_type) => Found::Hardware,
        Some(_) => Found::Software,
        None => Found::NoAdapter,
    }
}

/// Runs `program COMMAND` and reads its word, within [`TIMEOUT`]: `None` when it cannot be
/// started; no adapter when it fails, hangs or answers something else.
fn ask(program: &Path) -> Option<Found> {
    let mut child = Command::new(program)
        .arg(COMMAND)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .ok()?;
    // Read as it comes, so that a chatty child never blocks on a full pipe.
    let mut stdout = child.stdout.take()?;
    let reader = std::thread::spawn(move || {
        let mut out = String::new();
        let _ = stdout.read_to_string(&mut out);
        out
    });
    let start = Instant::now();
    let ok = loop {
        match child.try_wait() {
            Ok(Some(status)) => break status.success(),
            Ok(None) if start.elapsed() < TIMEOUT => std::thread::sleep(Duration::from_millis(5)),
            _ => {
                let _ = child.kill();
                let _ = child.wait();
                break false;
            }
        }
    };
    let out = reader.join().unwrap_or_default();
    let found = ok
        .then(|| out.lines().last().and_then(Found::parse))
        .flatten();
    if found.is_none() {
        tracing::warn!(program = %program.display(), "the GPU probe failed; keeping the CPU");
    }
    Some(found.unwrap_or(Found::NoAdapter))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn words_read_back_and_nothing_else_does() {
        for f in [Found::Hardware, Found::Software, Found::NoAdapter] {
            assert_eq!(Found::parse(&format!("{}\n", f.word())), Some(f));
        }
        assert_eq!(Found::parse("gpu"), None);
        assert_eq!(Found::parse(""), None);
    }

    #[test]
    fn a_program_that_fails_means_no_adapter_and_one_that_cannot_start_none() {
        assert_eq!(ask(Path::new("/bin/false")), Some(Found::NoAdapter));
        assert_eq!(ask(Path::new("/bin/true")), Some(Found::NoAdapter));
        assert_eq!(ask(Path::new("/nonexistent/aobake")), None);
    }
}
