//! `aobake bake`: one model to one output (`-o`), or many to a folder (`--out-dir`), with a
//! summary line per model on stderr (unless `--quiet`) and, with `--json`, one JSON line per
//! model on stdout.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;

use super::bar::{files_bar, StageBar};
use super::UsageError;
use aobake::batch::{self, Item, Outcome, Status};
use aobake::options::BakeOptions;
use aobake::plan::{self, Decoding, MemoryBudget};
use aobake::progress::{Observer, Silent};

/// Where results go.
pub enum Target {
    /// `-o FILE`: one input.
    File(PathBuf),
    /// `--out-dir DIR`: every model of the inputs, as files of this extension (a format name).
    Folder { dir: PathBuf, extension: String },
}

/// A parsed `aobake bake`.
pub struct BakeJob {
    pub inputs: Vec<PathBuf>,
    pub target: Target,
    pub options: BakeOptions,
    pub decoding: Decoding,
    /// Memory the bake may use: a larger streamable input is baked out of core.
    pub budget: MemoryBudget,
    pub report: Option<PathBuf>,
    pub jobs: usize,
    pub json: bool,
    pub skip_existing: bool,
    pub quiet: bool,
}

/// Runs the bake: exit 0 when every model baked (or was up to date), 1 when some failed.
pub fn run(job: BakeJob) -> anyhow::Result<ExitCode> {
    match &job.target {
        Target::File(output) => one(&job, output),
        Target::Folder { dir, extension } => {
            let items = batch::expand(&job.inputs, dir, extension)
                .map_err(|e| UsageError(e.to_string()))?;
            many(&job, &items)
        }
    }
}

/// `-o FILE`: the bake with a progress bar, its report, and one summary line.
fn one(job: &BakeJob, output: &Path) -> anyhow::Result<ExitCode> {
    let [input] = job.inputs.as_slice() else {
        return Err(UsageError(format!(
            "-o names one output for {} inputs: use --out-dir DIR for several",
            job.inputs.len()
        ))
        .into());
    };
    if input.is_dir() {
        return Err(UsageError(format!(
            "{} is a directory: use --out-dir DIR to bake the models in it",
            input.display()
        ))
        .into());
    }
    let item = Item {
        input: input.clone(),
        output: output.to_path_buf(),
    };
    if job.skip_existing && batch::up_to_date(&item.input, &item.output) {
        return finish(job, &[skipped(&item)]);
    }
    let bar = StageBar::on_terminal(job.quiet);
    let observer: &dyn Observer = match &bar {
        Some(b) => b,
        None => &Silent,
    };
    let start = Instant::now();
    let result = if plan::needs_tiles(input, output, &job.options, &job.budget) {
        plan::bake_file_tiled(input, output, &job.options, &job.budget, observer)
    } else {
        plan::bake_file(input, output, &job.options, &job.decoding, observer)
    };
    if let Some(b) = &bar {
        b.finish();
    }
    let report = result?;
    if let Some(path) = &job.report {
        let json = serde_json::to_vec_pretty(&report)?;
        aobake::io::write_atomic(path, &json)?;
    }
    let outcome = Outcome {
        input: item.input,
        output: item.output,
        status: Status::Ok,
        points: Some(report.points),
        seconds: Some(start.elapsed().as_secs_f64()),
        error: None,
        report: Some(report),
    };
    finish(job, &[outcome])
}

fn skipped(item: &Item) -> Outcome {
    Outcome {
        input: item.input.clone(),
        output: item.output.clone(),
        status: Status::Skipped,
        points: None,
        seconds: None,
        error: None,
        report: None,
    }
}

/// `--out-dir DIR`: every model, `--jobs` at a time, past failures.
fn many(job: &BakeJob, items: &[Item]) -> anyhow::Result<ExitCode> {
    if job.report.is_some() {
        return Err(
            UsageError("--report takes one input; with --out-dir use --json".into()).into(),
        );
    }
    let bar = files_bar(job.quiet, items.len());
    // Each model's share of the budget, as each model's decoder has its share of the memory.
    let budget = MemoryBudget {
        bytes: job.budget.bytes / job.jobs.max(1) as u64,
        ..job.budget.clone()
    };
    let run = batch::Run {
        options: &job.options,
        decoding: &job.decoding,
        budget: &budget,
        jobs: job.jobs,
        skip_existing: job.skip_existing,
    };
    let done = |outcome: &Outcome| {
        let line = summary(outcome);
        match (&bar, line) {
            (Some(bar), Some(line)) => bar.println(line),
            (None, Some(line)) => eprintln!("{line}"),
            _ => {}
        }
        if job.json {
            print_json(outcome);
        }
        if let Some(bar) = &bar {
            bar.inc(1);
        }
    };
    let outcomes = batch::run(items, &run, &done);
    if let Some(bar) = &bar {
        bar.finish_and_clear();
    }
    let count = |s| outcomes.iter().filter(|o| o.status == s).count();
    if !job.quiet {
        eprintln!(
            "aobake: {} baked, {} failed, {} up to date",
            count(Status::Ok),
            count(Status::Failed),
            count(Status::Skipped)
        );
    }
    Ok(exit_code(&outcomes))
}

/// The summary lines and JSON lines of a run, and its exit status.
fn finish(job: &BakeJob, outcomes: &[Outcome]) -> anyhow::Result<ExitCode> {
    for outcome in outcomes {
        if let Some(line) = summary(outcome).filter(|_| !job.quiet) {
            eprintln!("{line}");
        }
        if job.json {
            print_json(outcome);
        }
    }
    Ok(exit_code(outcomes))
}

fn exit_code(outcomes: &[Outcome]) -> ExitCode {
    if outcomes.iter().any(|o| o.status == Status::Failed) {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    }
}

/// One line of stderr for a model.
fn summary(outcome: &Outcome) -> Option<String> {
    let (input, output) = (outcome.input.display(), outcome.output.display());
    Some(match outcome.status {
        Status::Ok => format!(
            "aobake: {output}: {} points in {:.2} s",
            outcome.points.unwrap_or(0),
            outcome.seconds.unwrap_or(0.0)
        ),
        Status::Skipped => format!("aobake: {output}: up to date, skipped"),
        Status::Failed => format!(
            "aobake: {input}: {}",
            outcome.error.as_deref().unwrap_or("failed")
        ),
    })
}

fn print_json(outcome: &Outcome) {
    let line = serde_json::to_string(outcome)
        .context("an outcome is JSON")
        .unwrap_or_else(|e| format!("{{\"error\": {:?}}}", e.to_string()));
    let mut out = std::io::stdout().lock();
    // A closed stdout (a pipe to `head`) is not the bake's failure.
    let _ = writeln!(out, "{line}");
}
