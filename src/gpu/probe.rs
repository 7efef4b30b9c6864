//! Whether the preferred adapter is a hardware GPU, asked of a child process, so that
//! `--device auto` loads no Vulkan driver into a process that will bake on the CPU.
//!
//! Loading the Vulkan loader and its drivers costs a process about 60 MB (lavapipe brings
//! LLVM), whether or not a device is then opened, and `auto` keeps the CPU on a software
//! adapter (`backend::select`, a layer above): on a machine without a GPU that was 6 bytes a point of
//! a 10^7-point bake (docs/benchmarks.md, "Memory per point"). A binary that answers
//! [`COMMAND`] (aobake does) names itself with [`set_program`]; then the first `auto` job of
//! the process runs `PROGRAM COMMAND`, which prints one [`Found`] word, and only a hardware
//! answer opens the adapter here. Without a program, or when the child gives no answer, the
//! adapter is opened here as before.

use std::io::Read;
use std::path::PathBuf;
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
    None,
}

impl Found {
    pub fn word(self) -> &'static str {
        match self {
            Found::Hardware => "hardware",
            Found::Software => "software",
            Found::None => "none",
        }
    }

    pub fn parse(word: &str) -> Option<Found> {
        [Found::Hardware, Found::Software, Found::None]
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

/// The preferred adapter as the child found it, asked once per process; `None` without a
/// program or an answer.
pub fn preferred() -> Option<Found> {
    *ANSWER.get_or_init(|| {
        let program = PROGRAM.get()?;
        let found = ask(program);
        if found.is_none() {
            tracing::warn!(program = %program.display(), "the GPU probe gave no answer; opening the adapter here");
        }
        found
    })
}

/// This process's answer, for [`COMMAND`]: the preferred adapter's type, no device opened.
pub fn answer() -> Found {
    match super::preferred_adapter() {
        Some(info) if super::is_hardware(info.device_type) => Found::Hardware,
        Some(_) => Found::Software,
        None => Found::None,
    }
}

/// Runs `program COMMAND` and reads its word, within [`TIMEOUT`].
fn ask(program: &PathBuf) -> Option<Found> {
    let mut child = Command::new(program)
        .arg(COMMAND)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .ok()?;
    let start = Instant::now();
    let status = loop {
        match child.try_wait() {
            Ok(Some(status)) => break status,
            Ok(None) if start.elapsed() < TIMEOUT => std::thread::sleep(Duration::from_millis(5)),
            _ => {
                let _ = child.kill();
                let _ = child.wait();
                return None;
            }
        }
    };
    let mut out = String::new();
    child.stdout.take()?.read_to_string(&mut out).ok()?;
    status.success().then(|| Found::parse(&out)).flatten()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn words_read_back_and_nothing_else_does() {
        for f in [Found::Hardware, Found::Software, Found::None] {
            assert_eq!(Found::parse(&format!("{}\n", f.word())), Some(f));
        }
        assert_eq!(Found::parse("gpu"), None);
        assert_eq!(Found::parse(""), None);
    }

    #[test]
    fn a_program_that_does_not_answer_gives_none() {
        assert_eq!(ask(&PathBuf::from("/bin/false")), None);
        assert_eq!(ask(&PathBuf::from("/nonexistent/aobake")), None);
    }
}
