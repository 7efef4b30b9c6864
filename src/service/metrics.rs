//! Prometheus metrics (SPEC section 7): jobs by outcome, queue depth, bake duration by method and
//! device, points baked; and connections by how they were opened or cut (SPEC section 10).
//!
//! Each service owns its recorder instead of installing a process-global one, so several services
//! in one process (the tests run many) neither clash at start nor mix their numbers.

use metrics::{Key, Label, Metadata, Recorder, Unit};
use metrics_exporter_prometheus::{
    Matcher, PrometheusBuilder, PrometheusHandle, PrometheusRecorder,
};

pub const JOBS_TOTAL: &str = "aobake_jobs_total";
pub const JOB_DURATION: &str = "aobake_job_duration_seconds";
pub const QUEUE_DEPTH: &str = "aobake_queue_depth";
pub const POINTS_TOTAL: &str = "aobake_points_total";
pub const WORKERS: &str = "aobake_workers";
pub const GPU_FALLBACKS: &str = "aobake_gpu_fallbacks_total";
pub const DECODE_FAILURES: &str = "aobake_decode_failures_total";
pub const CONNECTIONS_TOTAL: &str = "aobake_connections_total";
pub const RUNNING: &str = "aobake_jobs_running";
pub const LEASE_EXPIRIES: &str = "aobake_lease_expiries_total";
pub const RETRIES: &str = "aobake_job_retries_total";
pub const STALE_RESULTS: &str = "aobake_stale_results_total";
pub const ATTEMPTS: &str = "aobake_job_attempts";
pub const REUSED: &str = "aobake_results_reused_total";

/// Claims a committed job took (1: no worker was lost on it).
const ATTEMPT_BUCKETS: &[f64] = &[1.0, 2.0, 3.0, 5.0, 10.0];

/// Explicit buckets (seconds): from a 10k-point bake (a few ms) to a multi-million-point one.
const DURATION_BUCKETS: &[f64] = &[
    0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0,
];

static METADATA: Metadata<'static> =
    Metadata::new(module_path!(), metrics::Level::INFO, Some(module_path!()));

#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    #[error("metrics: {0}")]
    Build(#[from] metrics_exporter_prometheus::BuildError),
}

/// How a job (or a submission) ended, the `outcome` label of `aobake_jobs_total`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobOutcome {
    Succeeded,
    Failed,
    Cancelled,
    /// Refused at submission: queue full (429) or no worker (503).
    Rejected,
}

impl JobOutcome {
    fn label(self) -> &'static str {
        match self {
            JobOutcome::Succeeded => "succeeded",
            JobOutcome::Failed => "failed",
            JobOutcome::Cancelled => "cancelled",
            JobOutcome::Rejected => "rejected",
        }
    }
}

/// The `outcome` label of `aobake_connections_total`: a connection accepted, or why the server
/// cut one (a connection a client closes itself is not counted again).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConnOutcome {
    Accepted,
    /// No complete request head within the header timeout.
    HeaderTimeout,
    /// A keep-alive connection without a new request for the idle timeout.
    IdleTimeout,
    /// A request body slower than the body timeout or the minimum rate (answered 408).
    BodyTimeout,
    /// Closed at the connection cap to make room for a new one: it had waited longest for a
    /// request head.
    Shed,
    /// Still open when the shutdown grace ended.
    Shutdown,
    /// `accept` failed on the server's side (out of descriptors or memory).
    AcceptError,
}

impl ConnOutcome {
    pub const ALL: [ConnOutcome; 7] = [
        ConnOutcome::Accepted,
        ConnOutcome::HeaderTimeout,
        ConnOutcome::IdleTimeout,
        ConnOutcome::BodyTimeout,
        ConnOutcome::Shed,
        ConnOutcome::Shutdown,
        ConnOutcome::AcceptError,
    ];

    pub fn label(self) -> &'static str {
        match self {
            ConnOutcome::Accepted => "accepted",
            ConnOutcome::HeaderTimeout => "header_timeout",
            ConnOutcome::IdleTimeout => "idle_timeout",
            ConnOutcome::BodyTimeout => "body_timeout",
            ConnOutcome::Shed => "shed",
            ConnOutcome::Shutdown => "shutdown",
            ConnOutcome::AcceptError => "accept_error",
        }
    }
}

pub struct Metrics {
    recorder: PrometheusRecorder,
    handle: PrometheusHandle,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Metrics")
    }
}

impl Metrics {
    pub fn new() -> Result<Metrics, MetricsError> {
        let recorder = PrometheusBuilder::new()
            .set_buckets_for_metric(Matcher::Full(JOB_DURATION.into()), DURATION_BUCKETS)?
            .set_buckets_for_metric(Matcher::Full(ATTEMPTS.into()), ATTEMPT_BUCKETS)?
            .build_recorder();
        let handle = recorder.handle();
        recorder.describe_counter(
            JOBS_TOTAL.into(),
            None,
            "Jobs by outcome (rejected: refused with 429 or 503 at submission)".into(),
        );
        recorder.describe_histogram(
            JOB_DURATION.into(),
            Some(Unit::Seconds),
            "Bake duration on a worker, by method and device".into(),
        );
        recorder.describe_gauge(
            QUEUE_DEPTH.into(),
            None,
            "Jobs waiting for a worker, in the whole job store (every node sees the same)".into(),
        );
        recorder.describe_gauge(
            RUNNING.into(),
            None,
            "Jobs a worker holds, in the whole job store".into(),
        );
        recorder.describe_counter(
            LEASE_EXPIRIES.into(),
            None,
            "Leases this node's reaper found expired (a worker died or stalled)".into(),
        );
        recorder.describe_counter(
            RETRIES.into(),
            None,
            "Jobs this node's reaper sent back to the queue for another attempt".into(),
        );
        recorder.describe_counter(
            STALE_RESULTS.into(),
            None,
            "Outcomes of this node's workers discarded because a later attempt held the job".into(),
        );
        recorder.describe_histogram(
            ATTEMPTS.into(),
            None,
            "Claims each job committed by this node's workers took".into(),
        );
        recorder.describe_counter(
            REUSED.into(),
            None,
            "Submissions answered with an earlier job's result (same input and options)".into(),
        );
        recorder.describe_counter(POINTS_TOTAL.into(), None, "Points baked".into());
        recorder.describe_gauge(WORKERS.into(), None, "Live workers by device".into());
        recorder.describe_counter(
            GPU_FALLBACKS.into(),
            None,
            "Jobs a GPU worker ran on the CPU because the GPU failed (device lost, out of memory, \
             a validation error) or could not be opened"
                .into(),
        );
        recorder.describe_counter(
            DECODE_FAILURES.into(),
            None,
            "Models the decoder refused or failed on, by input format and reason (invalid, \
             too_large, memory, cpu_time, wall_time, stack, crashed, spawn)"
                .into(),
        );
        recorder.describe_counter(
            CONNECTIONS_TOTAL.into(),
            None,
            "Connections accepted, and those the server cut, by outcome (header_timeout, \
             idle_timeout, body_timeout, shed at the connection cap, shutdown at the end of the \
             grace, accept_error)"
                .into(),
        );
        let m = Metrics { recorder, handle };
        for o in ConnOutcome::ALL {
            m.connection(o, 0);
        }
        // Every outcome from the start, so a dashboard sees zeros rather than no series.
        for o in [
            JobOutcome::Succeeded,
            JobOutcome::Failed,
            JobOutcome::Cancelled,
            JobOutcome::Rejected,
        ] {
            m.counter(JOBS_TOTAL, vec![Label::new("outcome", o.label())])
                .increment(0);
        }
        m.set_queue_depth(0);
        m.set_running(0);
        m.counter(POINTS_TOTAL, vec![]).increment(0);
        for name in [LEASE_EXPIRIES, RETRIES, STALE_RESULTS, REUSED] {
            m.counter(name, vec![]).increment(0);
        }
        Ok(m)
    }

    fn counter(&self, name: &'static str, labels: Vec<Label>) -> metrics::Counter {
        self.recorder
            .register_counter(&Key::from_parts(name, labels), &METADATA)
    }

    pub fn job_finished(&self, outcome: JobOutcome) {
        self.counter(JOBS_TOTAL, vec![Label::new("outcome", outcome.label())])
            .increment(1);
    }

    pub fn job_duration(&self, method: &str, device: &str, seconds: f64) {
        let key = Key::from_parts(
            JOB_DURATION,
            vec![
                Label::new("method", method.to_string()),
                Label::new("device", device.to_string()),
            ],
        );
        self.recorder
            .register_histogram(&key, &METADATA)
            .record(seconds);
    }

    /// `n` more connections with this outcome (0 registers the series).
    pub fn connection(&self, outcome: ConnOutcome, n: u64) {
        self.counter(
            CONNECTIONS_TOTAL,
            vec![Label::new("outcome", outcome.label())],
        )
        .increment(n);
    }

    pub fn points(&self, n: usize) {
        self.counter(POINTS_TOTAL, vec![]).increment(n as u64);
    }

    pub fn set_queue_depth(&self, depth: usize) {
        self.recorder
            .register_gauge(&Key::from_name(QUEUE_DEPTH), &METADATA)
            .set(depth as f64);
    }

    pub fn set_running(&self, n: usize) {
        self.recorder
            .register_gauge(&Key::from_name(RUNNING), &METADATA)
            .set(n as f64);
    }

    pub fn lease_expiries(&self, n: u64) {
        self.counter(LEASE_EXPIRIES, vec![]).increment(n);
    }

    pub fn retries(&self, n: u64) {
        self.counter(RETRIES, vec![]).increment(n);
    }

    pub fn stale_results(&self, n: u64) {
        self.counter(STALE_RESULTS, vec![]).increment(n);
    }

    pub fn reused(&self) {
        self.counter(REUSED, vec![]).increment(1);
    }

    pub fn attempts(&self, attempt: i64) {
        self.recorder
            .register_histogram(&Key::from_name(ATTEMPTS), &METADATA)
            .record(attempt as f64);
    }

    /// `n` more jobs of a GPU worker fell back to the CPU (0 registers the series).
    pub fn gpu_fallbacks(&self, device: &str, n: u64) {
        self.counter(
            GPU_FALLBACKS,
            vec![Label::new("device", device.to_string())],
        )
        .increment(n);
    }

    /// A decode of a `format` model failed for `reason` ([`crate::sandbox::DecodeError::reason`]).
    pub fn decode_failure(&self, format: &str, reason: &str) {
        self.counter(
            DECODE_FAILURES,
            vec![
                Label::new("format", format.to_string()),
                Label::new("reason", reason.to_string()),
            ],
        )
        .increment(1);
    }

    pub fn set_workers(&self, device: &str, n: usize) {
        let key = Key::from_parts(WORKERS, vec![Label::new("device", device.to_string())]);
        self.recorder.register_gauge(&key, &METADATA).set(n as f64);
    }

    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        self.handle.render()
    }

    /// Drains histogram samples into their buckets so memory does not grow between scrapes.
    pub fn upkeep(&self) {
        self.handle.run_upkeep();
    }
}
