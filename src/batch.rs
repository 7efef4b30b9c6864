//! Many models in one run (`aobake bake INPUT... --out-dir DIR`): the inputs expanded to one
//! (input, output) pair per model, then baked a few at a time, each failure its own result so
//! that one bad file never stops the others.
//!
//! Inputs are files, folders (every model under them, by extension, subfolders kept in the
//! output) and glob patterns (`'scans/**/*.laz'`, for shells that do not expand them). Two
//! inputs that would write the same output are refused before anything runs.
//!
//! Layer: above `plan`, beside `bench` and `service`.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Instant, SystemTime};

use serde::Serialize;

use crate::io::{InputFormat, OutputFormat};
use crate::options::BakeOptions;
use crate::plan::{self, Decoding, MemoryBudget};
use crate::progress::Silent;

/// Inputs that cannot make a batch: a usage error, reported before any bake.
#[derive(Debug, thiserror::Error)]
pub enum BatchError {
    #[error("{0}: no such file, folder or pattern match")]
    NotFound(String),
    #[error("{pattern}: not a valid pattern: {reason}")]
    Pattern { pattern: String, reason: String },
    #[error("{0}: no model in it (known extensions: {known})", known = known_extensions())]
    Empty(String),
    #[error("{first} and {second} would both be written to {output}")]
    Collision {
        first: String,
        second: String,
        output: String,
    },
    #[error("cannot read the folder {path}: {source}")]
    Folder {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

fn known_extensions() -> String {
    let mut names = InputFormat::names();
    names.push("txt");
    names.join(", ")
}

/// One model of a batch and where its result goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Item {
    pub input: PathBuf,
    pub output: PathBuf,
}

/// Expands `inputs` to the items of a batch writing files of `extension` (an output format's
/// name: `glb`, `ply`, ...) under `out_dir`.
pub fn expand(
    inputs: &[PathBuf],
    out_dir: &Path,
    extension: &str,
) -> Result<Vec<Item>, BatchError> {
    let mut items: Vec<Item> = Vec::new();
    for input in inputs {
        for (file, relative) in models_of(input)? {
            let output = out_dir.join(relative).with_extension(extension);
            if let Some(other) = items.iter().find(|i| i.output == output) {
                return Err(BatchError::Collision {
                    first: other.input.display().to_string(),
                    second: file.display().to_string(),
                    output: output.display().to_string(),
                });
            }
            items.push(Item {
                input: file,
                output,
            });
        }
    }
    Ok(items)
}

/// The models one input names, each with its path relative to the output folder.
fn models_of(input: &Path) -> Result<Vec<(PathBuf, PathBuf)>, BatchError> {
    let shown = input.display().to_string();
    if input.is_dir() {
        let pattern = input.join("**").join("*");
        let files = matches(&pattern.to_string_lossy())?;
        let models: Vec<_> = files
            .into_iter()
            .filter(|f| f.is_file() && InputFormat::from_path(f).is_ok())
            .filter_map(|f| {
                let relative = f.strip_prefix(input).ok()?.to_path_buf();
                Some((f, relative))
            })
            .collect();
        if models.is_empty() {
            return Err(BatchError::Empty(shown));
        }
        return Ok(models);
    }
    if input.exists() {
        return Ok(vec![(input.to_path_buf(), file_name(input))]);
    }
    let looks_like_a_pattern = shown.contains(['*', '?', '[']);
    if !looks_like_a_pattern {
        return Err(BatchError::NotFound(shown));
    }
    let files: Vec<_> = matches(&shown)?
        .into_iter()
        .filter(|f| f.is_file())
        .map(|f| {
            let name = file_name(&f);
            (f, name)
        })
        .collect();
    if files.is_empty() {
        return Err(BatchError::NotFound(shown));
    }
    Ok(files)
}

fn file_name(path: &Path) -> PathBuf {
    path.file_name()
        .map_or_else(|| path.to_path_buf(), PathBuf::from)
}

/// The paths a glob pattern matches, sorted.
fn matches(pattern: &str) -> Result<Vec<PathBuf>, BatchError> {
    let paths = glob::glob(pattern).map_err(|e| BatchError::Pattern {
        pattern: pattern.to_string(),
        reason: e.to_string(),
    })?;
    let mut out = Vec::new();
    for p in paths {
        match p {
            Ok(p) => out.push(p),
            Err(e) => {
                let path = e.path().display().to_string();
                return Err(BatchError::Folder {
                    path,
                    source: e.into(),
                });
            }
        }
    }
    out.sort();
    Ok(out)
}

/// What became of one model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Ok,
    Failed,
    /// `--skip-existing`: the output was newer than the input.
    Skipped,
}

/// One model's result: a JSON line of `--json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Outcome {
    pub input: PathBuf,
    pub output: PathBuf,
    pub status: Status,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub points: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seconds: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The bake's report, when it ran.
    #[serde(skip)]
    pub report: Option<plan::Report>,
}

/// How a batch runs.
pub struct Run<'a> {
    pub options: &'a BakeOptions,
    pub decoding: &'a Decoding,
    /// Each model's memory: a larger streamable input is baked out of core
    /// ([`plan::needs_tiles`]).
    pub budget: &'a MemoryBudget,
    /// Models baked at once (each bake uses every core of the pool it runs in).
    pub jobs: usize,
    /// Leave an output that is newer than its input as it is.
    pub skip_existing: bool,
}

/// Bakes every item, `run.jobs` at a time; `done` hears of each outcome as it happens (in
/// completion order). The outcomes come back in the items' order.
pub fn run(items: &[Item], run: &Run<'_>, done: &(dyn Fn(&Outcome) + Sync)) -> Vec<Outcome> {
    let next = AtomicUsize::new(0);
    let outcomes: Mutex<Vec<Option<Outcome>>> = Mutex::new(vec![None; items.len()]);
    std::thread::scope(|scope| {
        for _ in 0..run.jobs.clamp(1, items.len().max(1)) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(item) = items.get(i) else { break };
                let outcome = bake_one(item, run);
                done(&outcome);
                if let Ok(mut all) = outcomes.lock() {
                    all[i] = Some(outcome);
                }
            });
        }
    });
    let all = outcomes.into_inner().unwrap_or_else(|e| e.into_inner());
    all.into_iter().flatten().collect()
}

fn bake_one(item: &Item, run: &Run<'_>) -> Outcome {
    let mut outcome = Outcome {
        input: item.input.clone(),
        output: item.output.clone(),
        status: Status::Ok,
        points: None,
        seconds: None,
        error: None,
        report: None,
    };
    if run.skip_existing && up_to_date(&item.input, &item.output) {
        outcome.status = Status::Skipped;
        return outcome;
    }
    if let Some(dir) = item.output.parent().filter(|d| !d.as_os_str().is_empty()) {
        if let Err(e) = std::fs::create_dir_all(dir) {
            outcome.status = Status::Failed;
            outcome.error = Some(format!("cannot make the folder {}: {e}", dir.display()));
            return outcome;
        }
    }
    let start = Instant::now();
    let result = if plan::needs_tiles(&item.input, &item.output, run.options, run.budget) {
        plan::bake_file_tiled(&item.input, &item.output, run.options, run.budget, &Silent)
    } else {
        plan::bake_file(
            &item.input,
            &item.output,
            run.options,
            run.decoding,
            &Silent,
        )
    };
    outcome.seconds = Some(start.elapsed().as_secs_f64());
    match result {
        Ok(report) => {
            outcome.points = Some(report.points);
            outcome.report = Some(report);
        }
        Err(e) => {
            outcome.status = Status::Failed;
            outcome.error = Some(e.to_string());
        }
    }
    outcome
}

/// Whether `output` (and a `.gltf`'s `.bin`) exists and is at least as new as `input`.
pub fn up_to_date(input: &Path, output: &Path) -> bool {
    let modified = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    let Some(source) = modified(input) else {
        return false;
    };
    let newer = |p: &Path| modified(p).is_some_and(|t: SystemTime| t >= source);
    let bin_ok = !matches!(OutputFormat::from_path(output), Ok(OutputFormat::Gltf))
        || newer(&output.with_extension("bin"));
    newer(output) && bin_ok
}

#[cfg(test)]
mod tests {
    use super::*;

    fn touch(path: &Path) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, b"x").unwrap();
    }

    #[test]
    fn folders_and_patterns_expand_to_models_keeping_subfolders() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        for f in [
            "scans/a.laz",
            "scans/deep/b.ply",
            "scans/notes.txt.bak",
            "c.obj",
        ] {
            touch(&root.join(f));
        }
        let out = root.join("out");
        let items = expand(&[root.join("scans"), root.join("*.obj")], &out, "glb").unwrap();
        let outputs: Vec<_> = items.iter().map(|i| i.output.clone()).collect();
        assert_eq!(
            outputs,
            [out.join("a.glb"), out.join("deep/b.glb"), out.join("c.glb")]
        );
    }

    #[test]
    fn two_inputs_for_one_output_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        for f in ["x/m.ply", "y/m.ply"] {
            touch(&dir.path().join(f));
        }
        let inputs = [dir.path().join("x/m.ply"), dir.path().join("y/m.ply")];
        let e = expand(&inputs, dir.path(), "glb").unwrap_err();
        assert!(matches!(e, BatchError::Collision { .. }), "{e}");
        let e = expand(&[dir.path().join("nothing*.ply")], dir.path(), "glb");
        assert!(matches!(e, Err(BatchError::NotFound(_))));
        let empty = dir.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        let e = expand(&[empty], dir.path(), "glb");
        assert!(matches!(e, Err(BatchError::Empty(_))));
    }
}
