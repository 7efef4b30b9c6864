//! A job as this node sees it: what it bakes ([`JobSpec`], stored as JSON in its row), how the
//! API shows it ([`JobView`], from its row), and a running attempt's live state on the worker
//! that holds it ([`RunningJob`]: the cancel flag the heartbeat sets, the progress it
//! publishes). The rows themselves are the job store's ([`crate::store`]).

use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use uuid::Uuid;

use super::problem::{ApiError, Problem};
use crate::gpu::{GpuAccess, GpuContext};
use crate::io::{InputFormat, OutputFormat};
use crate::options::{BakeOptions, BakeParams};
use crate::plan::StageName;
use crate::progress::{Observer, Overall};
use crate::store::{Claim, JobRow};

pub use crate::store::Status;

/// Locks a mutex even if a panicking worker poisoned it: every critical section here leaves
/// the data consistent before anything that can panic runs, so the data is still good.
pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// A hook only tests can switch on (`ServiceConfig::test_hooks`): without it the query
/// parameter that names one is an unknown option.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TestHook {
    #[default]
    None,
    /// The worker panics inside the bake.
    Panic,
    /// The bake stops at its first progress report until the job is cancelled (at most a
    /// minute): a job that is reliably `running`, for cancellation and queue tests.
    Hold,
    /// The bake pauses one second at its first progress report, then goes on: a job that
    /// is `running` long enough to be seen, and still ends by itself (shutdown tests).
    Pause,
    /// The worker's GPU device is destroyed as the ao stage starts, as a driver reset or a
    /// removed GPU would: the job must fall back to the CPU, and the next job open a fresh
    /// device.
    LoseGpu,
    /// An out-of-core bake's child process aborts as its ao stage starts (a reader that
    /// crashed): the job fails with a 500, the node and its other jobs go on. A bake in
    /// memory ignores it.
    AbortChild,
}

impl TestHook {
    pub const NAMES: [(&'static str, TestHook); 5] = [
        ("panic", TestHook::Panic),
        ("hold", TestHook::Hold),
        ("pause", TestHook::Pause),
        ("lose-gpu", TestHook::LoseGpu),
        ("abort-child", TestHook::AbortChild),
    ];

    pub fn from_name(name: &str) -> Option<TestHook> {
        TestHook::NAMES
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, h)| *h)
    }

    pub fn name(self) -> Option<&'static str> {
        TestHook::NAMES
            .iter()
            .find(|(_, h)| *h == self)
            .map(|(n, _)| *n)
    }
}

/// What a job bakes.
#[derive(Debug, Clone)]
pub struct JobSpec {
    pub input_format: InputFormat,
    pub output_format: OutputFormat,
    pub options: BakeOptions,
    pub hook: TestHook,
}

/// A job's spec as its row keeps it: the bake options as the request's own name/value
/// pairs, resolved again by the worker that claims it (one option model for every node).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredSpec {
    pub input: String,
    pub output: String,
    pub options: Vec<(String, String)>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hook: Option<String>,
}

impl StoredSpec {
    pub fn to_json(&self) -> String {
        // Strings and pairs of strings always serialise.
        serde_json::to_string(self).unwrap_or_default()
    }

    /// The spec a worker runs; a row this build cannot read is an internal error.
    pub fn resolve(json: &str) -> Result<JobSpec, ApiError> {
        let bad =
            |why: String| ApiError::Internal(format!("a job spec that cannot be read: {why}"));
        let stored: StoredSpec = serde_json::from_str(json).map_err(|e| bad(e.to_string()))?;
        let input_format = InputFormat::from_name(&stored.input)
            .ok_or_else(|| bad(format!("input format {:?}", stored.input)))?;
        let output_format = OutputFormat::from_name(&stored.output)
            .ok_or_else(|| bad(format!("output format {:?}", stored.output)))?;
        let options =
            BakeParams::from_pairs(stored.options.iter().map(|(k, v)| (k.as_str(), v.as_str())))
                .map_err(|e| bad(e.to_string()))?;
        let hook = match stored.hook.as_deref() {
            None => TestHook::None,
            Some(name) => TestHook::from_name(name).ok_or_else(|| bad(format!("hook {name:?}")))?,
        };
        Ok(JobSpec {
            input_format,
            output_format,
            options,
            hook,
        })
    }
}

/// The JSON of `GET /v1/jobs/{id}`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct JobView {
    #[schema(value_type = String, format = "uuid")]
    pub id: Uuid,
    pub status: Status,
    /// Fraction of the bake done, in [0, 1] (back to 0 when the job runs again after its
    /// worker was lost).
    pub progress: f32,
    /// Times a worker claimed the job (more than 1: a worker was lost and the job ran again).
    pub attempts: i64,
    /// Why the job failed (or was cancelled by the service), as a problem object.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<Problem>,
    /// The stage report (SPEC section 8) of a succeeded job.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub report: Option<serde_json::Value>,
}

impl JobView {
    /// The view of a row; its problem and report are JSON the service wrote.
    pub fn of(row: &JobRow) -> JobView {
        JobView {
            id: row.id,
            status: row.status,
            progress: row.progress.clamp(0.0, 1.0),
            attempts: row.attempt,
            error: row
                .error
                .as_deref()
                .and_then(|e| serde_json::from_str(e).ok()),
            report: row
                .report
                .as_deref()
                .and_then(|r| serde_json::from_str(r).ok()),
        }
    }
}

/// A succeeded bake's asset: in memory, or in a file of its work folder (a big job's).
pub enum Baked {
    Bytes(Vec<u8>),
    File {
        /// Holds the file; removed once the result is stored.
        spool: super::big::Spool,
        path: std::path::PathBuf,
    },
}

/// A finished attempt's outcome, as the worker hands it over.
pub enum Outcome {
    Succeeded {
        result: Baked,
        report: crate::plan::Report,
    },
    Failed(ApiError),
    /// Stopped by its cancel flag; the reason when the service (not the client) cancelled it.
    Cancelled(Option<ApiError>),
}

/// An attempt a worker of this node holds.
#[derive(Debug)]
pub struct RunningJob {
    pub id: Uuid,
    /// The claim's fencing token.
    pub attempt: i64,
    pub spec: JobSpec,
    /// A client asked to cancel (seen by the heartbeat), or the service stops the bake.
    cancel: AtomicBool,
    /// This attempt no longer holds the job (its lease expired and another took it): what it
    /// makes is discarded.
    lost: AtomicBool,
    /// The service is shutting down: the job goes back to the queue rather than ending.
    release: AtomicBool,
    /// f32 bits of the progress in [0, 1]; positive floats order like their bits, so
    /// `fetch_max` keeps it monotonic when rayon threads report out of order.
    progress: AtomicU32,
}

impl RunningJob {
    pub fn new(claim: &Claim, spec: JobSpec) -> RunningJob {
        RunningJob {
            id: claim.id,
            attempt: claim.attempt,
            spec,
            cancel: AtomicBool::new(false),
            lost: AtomicBool::new(false),
            release: AtomicBool::new(false),
            progress: AtomicU32::new(0f32.to_bits()),
        }
    }

    pub fn cancel_requested(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    pub fn request_cancel(&self) {
        self.cancel.store(true, Ordering::Relaxed);
    }

    /// The lease is gone: stop, and keep nothing.
    pub fn mark_lost(&self) {
        self.lost.store(true, Ordering::Relaxed);
        self.request_cancel();
    }

    pub fn is_lost(&self) -> bool {
        self.lost.load(Ordering::Relaxed)
    }

    /// Shutdown: stop the bake and give the job back to the queue.
    pub fn release(&self) {
        self.release.store(true, Ordering::Relaxed);
        self.request_cancel();
    }

    pub fn is_released(&self) -> bool {
        self.release.load(Ordering::Relaxed)
    }

    pub fn progress(&self) -> f32 {
        f32::from_bits(self.progress.load(Ordering::Relaxed))
    }

    pub fn set_progress(&self, fraction: f32) {
        let f = fraction.clamp(0.0, 1.0);
        self.progress.fetch_max(f.to_bits(), Ordering::Relaxed);
    }
}

/// Observes a running bake for its job: progress across stages and the cancel flag.
pub struct JobObserver<'a> {
    job: &'a RunningJob,
    overall: Overall,
    paused: AtomicBool,
    /// The GPU of the worker running the job (for [`TestHook::LoseGpu`]).
    gpu: GpuAccess,
}

impl<'a> JobObserver<'a> {
    pub fn new(job: &'a RunningJob, gpu: GpuAccess) -> JobObserver<'a> {
        JobObserver {
            job,
            overall: Overall::default(),
            paused: AtomicBool::new(false),
            gpu,
        }
    }
}

impl Observer for JobObserver<'_> {
    fn stage(&self, name: StageName) {
        self.job.set_progress(self.overall.stage(name));
        if self.job.spec.hook == TestHook::Panic && name == StageName::Ao {
            panic!("test hook: a worker panics inside the bake");
        }
        if self.job.spec.hook == TestHook::LoseGpu && name == StageName::Ao {
            if let GpuAccess::Adapter(index) = self.gpu {
                if let Ok(ctx) = GpuContext::for_adapter(index) {
                    ctx.destroy();
                }
            }
        }
    }

    fn progress(&self, fraction: f32) {
        self.job.set_progress(self.overall.at(fraction));
        if self.job.spec.hook == TestHook::Pause && !self.paused.swap(true, Ordering::Relaxed) {
            std::thread::sleep(Duration::from_secs(1));
        }
        if self.job.spec.hook == TestHook::Hold {
            // Bounded: a forgotten held job frees its worker after a minute.
            let until = Instant::now() + Duration::from_secs(60);
            while !self.job.cancel_requested() && Instant::now() < until {
                std::thread::sleep(Duration::from_millis(5));
            }
        }
    }

    fn cancelled(&self) -> bool {
        self.job.cancel_requested()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stored_spec_resolves_to_the_options_it_was_made_from() {
        let stored = StoredSpec {
            input: "xyz".into(),
            output: "ply".into(),
            options: vec![
                ("method".into(), "horizon".into()),
                ("effects".into(), "ao,ground".into()),
            ],
            hook: Some("hold".into()),
        };
        let spec = StoredSpec::resolve(&stored.to_json()).unwrap();
        assert_eq!(spec.input_format, InputFormat::Xyz);
        assert_eq!(spec.output_format, OutputFormat::Ply);
        assert_eq!(spec.hook, TestHook::Hold);
        let want =
            BakeParams::from_pairs([("method", "horizon"), ("effects", "ao,ground")]).unwrap();
        assert_eq!(spec.options, want);
        for bad in [
            r#"{"input":"png","output":"glb","options":[]}"#,
            "{",
            r#"{"input":"xyz","output":"glb","options":[["radius","-1"]]}"#,
        ] {
            assert!(
                matches!(StoredSpec::resolve(bad), Err(ApiError::Internal(_))),
                "{bad}"
            );
        }
    }

    #[test]
    fn hook_names_round_trip() {
        for (name, hook) in TestHook::NAMES {
            assert_eq!(TestHook::from_name(name), Some(hook));
            assert_eq!(hook.name(), Some(name));
        }
        assert_eq!(TestHook::None.name(), None);
    }
}
