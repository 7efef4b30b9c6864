//! Jobs and the store that keeps them: each job's state machine (queued, running, then one of
//! succeeded, failed or cancelled), its progress and cancel flag, and the finished jobs'
//! results, which are dropped `ttl` after the job ended (or earlier, oldest first, when the
//! stored results would exceed their byte budget).

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use axum::body::Bytes;
use serde::Serialize;
use tokio::sync::watch;
use utoipa::ToSchema;
use uuid::Uuid;

use super::problem::{ApiError, Problem};
use crate::gpu::{GpuAccess, GpuContext};
use crate::io::{InputFormat, OutputFormat};
use crate::options::BakeOptions;
use crate::plan::{Report, StageName};
use crate::progress::{Observer, Overall};

/// Locks a mutex even if a panicking worker poisoned it: every critical section here leaves
/// the data consistent before anything that can panic runs, so the data is still good.
pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Where a job is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl Status {
    pub fn is_finished(self) -> bool {
        matches!(self, Status::Succeeded | Status::Failed | Status::Cancelled)
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Status::Queued => "queued",
            Status::Running => "running",
            Status::Succeeded => "succeeded",
            Status::Failed => "failed",
            Status::Cancelled => "cancelled",
        }
    }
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
}

/// What a job bakes.
#[derive(Debug, Clone)]
pub struct JobSpec {
    pub input_format: InputFormat,
    pub output_format: OutputFormat,
    pub options: BakeOptions,
    pub hook: TestHook,
}

#[derive(Debug)]
struct State {
    status: Status,
    error: Option<ApiError>,
    report: Option<Report>,
    result: Option<Bytes>,
    finished_at: Option<Instant>,
}

/// One bake job.
#[derive(Debug)]
pub struct Job {
    pub id: Uuid,
    pub spec: JobSpec,
    /// Size of the input, counted against the queued-bytes limit until the job ends.
    pub input_len: usize,
    input: Mutex<Option<Bytes>>,
    cancel: AtomicBool,
    /// f32 bits of the progress in [0, 1]; positive floats order like their bits, so
    /// `fetch_max` keeps it monotonic when rayon threads report out of order.
    progress: AtomicU32,
    state: Mutex<State>,
    /// The status, for waiters (the synchronous bake) that need to know when it ends.
    status_tx: watch::Sender<Status>,
}

/// The JSON of `GET /v1/jobs/{id}`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct JobView {
    #[schema(value_type = String, format = "uuid")]
    pub id: Uuid,
    pub status: Status,
    /// Fraction of the bake done, in [0, 1].
    pub progress: f32,
    /// Why the job failed (or was cancelled by the service), as a problem object.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<Problem>,
    /// The stage report (SPEC section 8) of a succeeded job.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub report: Option<Report>,
}

/// A finished job's outcome, as the worker hands it over.
pub enum Outcome {
    Succeeded {
        result: Vec<u8>,
        report: Report,
    },
    Failed(ApiError),
    /// Stopped by its cancel flag; the reason when the service (not the client) cancelled it.
    Cancelled(Option<ApiError>),
}

impl Job {
    pub fn new(spec: JobSpec, input: Bytes) -> Arc<Job> {
        let (status_tx, _) = watch::channel(Status::Queued);
        Arc::new(Job {
            // UUID v4: 122 random bits, so one client cannot guess another's job (SPEC 7).
            id: Uuid::new_v4(),
            spec,
            input_len: input.len(),
            input: Mutex::new(Some(input)),
            cancel: AtomicBool::new(false),
            progress: AtomicU32::new(0f32.to_bits()),
            state: Mutex::new(State {
                status: Status::Queued,
                error: None,
                report: None,
                result: None,
                finished_at: None,
            }),
            status_tx,
        })
    }

    pub fn status(&self) -> Status {
        lock(&self.state).status
    }

    pub fn subscribe(&self) -> watch::Receiver<Status> {
        self.status_tx.subscribe()
    }

    pub fn cancel_requested(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }

    pub fn progress(&self) -> f32 {
        f32::from_bits(self.progress.load(Ordering::Relaxed))
    }

    pub fn set_progress(&self, fraction: f32) {
        let f = fraction.clamp(0.0, 1.0);
        self.progress.fetch_max(f.to_bits(), Ordering::Relaxed);
    }

    /// Queued to running, handing the worker the input (which the job no longer holds);
    /// `None`, and nothing changes, when it was cancelled first.
    pub fn start(&self) -> Option<Bytes> {
        let mut st = lock(&self.state);
        if st.status != Status::Queued {
            return None;
        }
        st.status = Status::Running;
        drop(st);
        self.status_tx.send_replace(Status::Running);
        Some(lock(&self.input).take().unwrap_or_default())
    }

    /// Asks the job to stop. A queued job is cancelled at once (true); a running one is
    /// flagged and the bake stops at its next check (false). No effect on a finished job.
    pub fn cancel(&self) -> bool {
        self.cancel.store(true, Ordering::Relaxed);
        let mut st = lock(&self.state);
        if st.status == Status::Queued {
            st.status = Status::Cancelled;
            st.finished_at = Some(Instant::now());
            drop(st);
            lock(&self.input).take();
            self.status_tx.send_replace(Status::Cancelled);
            return true;
        }
        false
    }

    /// Records the outcome; returns the final status, or `None` when the job had already
    /// finished (it is never overwritten).
    pub fn finish(&self, outcome: Outcome) -> Option<Status> {
        let mut st = lock(&self.state);
        if st.status.is_finished() {
            return None;
        }
        st.status = match outcome {
            Outcome::Succeeded { result, report } => {
                st.result = Some(Bytes::from(result));
                st.report = Some(report);
                self.set_progress(1.0);
                Status::Succeeded
            }
            Outcome::Failed(e) => {
                st.error = Some(e);
                Status::Failed
            }
            Outcome::Cancelled(why) => {
                st.error = why;
                Status::Cancelled
            }
        };
        st.finished_at = Some(Instant::now());
        let status = st.status;
        drop(st);
        lock(&self.input).take();
        self.status_tx.send_replace(status);
        Some(status)
    }

    /// Cancels a job on behalf of the service (shutdown), with the reason in its `error`.
    pub fn cancel_with(&self, why: ApiError) {
        self.cancel.store(true, Ordering::Relaxed);
        let mut st = lock(&self.state);
        if st.status == Status::Queued {
            st.status = Status::Cancelled;
            st.error = Some(why);
            st.finished_at = Some(Instant::now());
            drop(st);
            lock(&self.input).take();
            self.status_tx.send_replace(Status::Cancelled);
        }
    }

    pub fn view(&self) -> JobView {
        let st = lock(&self.state);
        JobView {
            id: self.id,
            status: st.status,
            progress: self.progress(),
            error: st.error.as_ref().map(ApiError::problem),
            report: st.report.clone(),
        }
    }

    /// The result and the output format, or the state that has none.
    pub fn result(&self) -> Result<(Bytes, OutputFormat), ApiError> {
        let st = lock(&self.state);
        match (&st.result, st.status) {
            (Some(bytes), _) => Ok((bytes.clone(), self.spec.output_format)),
            (None, status) => Err(ApiError::NotDone(status.as_str())),
        }
    }

    /// The error of a failed job.
    pub fn error(&self) -> Option<ApiError> {
        lock(&self.state).error.clone()
    }

    fn result_len(&self) -> usize {
        lock(&self.state).result.as_ref().map_or(0, |r| r.len())
    }

    fn finished_at(&self) -> Option<Instant> {
        lock(&self.state).finished_at
    }
}

/// Observes a running bake for its job: progress across stages and the cancel flag.
pub struct JobObserver<'a> {
    job: &'a Job,
    overall: Overall,
    paused: AtomicBool,
    /// The GPU of the worker running the job (for [`TestHook::LoseGpu`]).
    gpu: GpuAccess,
}

impl<'a> JobObserver<'a> {
    pub fn new(job: &'a Job, gpu: GpuAccess) -> JobObserver<'a> {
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

/// The jobs clients can see, by id.
#[derive(Debug)]
pub struct JobStore {
    jobs: Mutex<HashMap<Uuid, Arc<Job>>>,
    ttl: Duration,
    max_result_bytes: usize,
}

impl JobStore {
    pub fn new(ttl: Duration, max_result_bytes: usize) -> JobStore {
        JobStore {
            jobs: Mutex::new(HashMap::new()),
            ttl,
            max_result_bytes,
        }
    }

    pub fn insert(&self, job: Arc<Job>) {
        lock(&self.jobs).insert(job.id, job);
    }

    pub fn get(&self, id: &Uuid) -> Option<Arc<Job>> {
        lock(&self.jobs).get(id).cloned()
    }

    pub fn remove(&self, id: &Uuid) -> Option<Arc<Job>> {
        lock(&self.jobs).remove(id)
    }

    pub fn len(&self) -> usize {
        lock(&self.jobs).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Drops finished jobs older than the TTL, then the oldest finished ones while the stored
    /// results exceed their budget. Returns how many were dropped.
    pub fn expire(&self, now: Instant) -> usize {
        let mut jobs = lock(&self.jobs);
        let before = jobs.len();
        jobs.retain(|_, j| {
            j.finished_at()
                .is_none_or(|t| now.saturating_duration_since(t) < self.ttl)
        });
        let mut finished: Vec<(Instant, Uuid, usize)> = jobs
            .values()
            .filter_map(|j| j.finished_at().map(|t| (t, j.id, j.result_len())))
            .collect();
        let mut total: usize = finished.iter().map(|f| f.2).sum();
        if total > self.max_result_bytes {
            finished.sort_by_key(|f| f.0);
            for (_, id, len) in finished {
                if total <= self.max_result_bytes {
                    break;
                }
                jobs.remove(&id);
                total -= len;
            }
        }
        before - jobs.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job() -> Arc<Job> {
        Job::new(
            JobSpec {
                input_format: InputFormat::Xyz,
                output_format: OutputFormat::Glb,
                options: BakeOptions::default(),
                hook: TestHook::None,
            },
            Bytes::from_static(b"0 0 0\n"),
        )
    }

    #[test]
    fn a_cancelled_queued_job_never_starts_and_finished_jobs_stay_finished() {
        let j = job();
        assert!(j.cancel());
        assert_eq!(j.status(), Status::Cancelled);
        assert!(j.start().is_none());
        assert_eq!(
            j.finish(Outcome::Failed(ApiError::Internal("x".into()))),
            None
        );
        assert_eq!(j.status(), Status::Cancelled);

        let j = job();
        assert!(j.start().is_some());
        assert!(!j.cancel(), "a running job is only flagged");
        assert!(j.cancel_requested());
        assert_eq!(j.finish(Outcome::Cancelled(None)), Some(Status::Cancelled));
    }

    #[test]
    fn expiry_drops_old_finished_jobs_and_keeps_unfinished_ones() {
        let store = JobStore::new(Duration::from_secs(10), usize::MAX);
        let (a, b) = (job(), job());
        store.insert(a.clone());
        store.insert(b.clone());
        a.cancel();
        assert_eq!(store.expire(Instant::now()), 0);
        assert_eq!(store.expire(Instant::now() + Duration::from_secs(11)), 1);
        assert!(store.get(&a.id).is_none() && store.get(&b.id).is_some());
    }
}
