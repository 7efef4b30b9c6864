//! The bounded job queue and the workers that drain it.
//!
//! Each worker is an OS thread bound to one [`Device`] and takes the oldest queued job that its
//! device can run, so CPU and (later) GPU workers share one queue and a job asking for
//! `device=cpu` never lands on a GPU. A CPU worker runs the CLI's plan inside its own rayon
//! pool. A worker that panics fails its job with a 500 problem and is replaced by a fresh
//! thread (with a fresh rayon pool): no job stays `running` and none is lost.
//!
//! Memory is bounded by the queue's capacity and by the bytes of the inputs of queued and
//! running jobs (`max_queued_bytes`); each job's own size by the body and point limits.

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use axum::body::Bytes;
use serde::Serialize;
use utoipa::ToSchema;

use super::jobs::{lock, Job, JobObserver, Outcome};
use super::metrics::{JobOutcome, Metrics};
use super::problem::ApiError;
use crate::ao::AoError;
use crate::gpu::{self, AdapterSummary, GpuAccess};
use crate::options::BakeOptions;
use crate::options::DeviceChoice;
use crate::plan::{self, BakeError};
use crate::sandbox::DecodeError;

/// What a worker computes on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Device {
    /// The CPU path: rayon over the worker's threads.
    Cpu,
    /// One wgpu adapter. Its worker runs the CPU stages (decode, normals, index, encode) on its
    /// own threads and the estimator on this adapter.
    Gpu(AdapterSummary),
}

impl Device {
    /// The name `/readyz`, the metrics and the logs use: `cpu`, or `gpu` and the adapter's
    /// place in wgpu's enumeration (`gpu0`, `gpu1`, ...).
    pub fn name(&self) -> String {
        match self {
            Device::Cpu => "cpu".into(),
            Device::Gpu(a) => format!("gpu{}", a.index),
        }
    }

    /// Whether a worker on this device may run a job that asked for `choice`: `auto` goes to
    /// the CPU and to hardware GPUs (whose worker still keeps a small job on the CPU, see
    /// [`crate::backend::select`]), never to a software adapter, which is slower than the CPU path.
    pub fn accepts(&self, choice: DeviceChoice) -> bool {
        match self {
            Device::Cpu => matches!(choice, DeviceChoice::Auto | DeviceChoice::Cpu),
            Device::Gpu(a) => {
                choice == DeviceChoice::Gpu || (choice == DeviceChoice::Auto && a.hardware)
            }
        }
    }

    /// The GPU a bake on this device may use.
    fn gpu_access(&self) -> GpuAccess {
        match self {
            Device::Cpu => GpuAccess::None,
            Device::Gpu(a) => GpuAccess::Adapter(a.index),
        }
    }
}

/// Which GPU adapters get a worker (`aobake serve --gpu-workers`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GpuWorkers {
    /// One worker per hardware GPU; software adapters (lavapipe) get none, since they are
    /// slower than the CPU path on the same cores.
    #[default]
    Hardware,
    /// One worker per adapter, software ones included (how CI tests the GPU workers).
    All,
    /// No GPU worker.
    None,
}

/// The devices found on this machine: the CPU, then the adapters `gpus` admits, in wgpu's
/// enumeration order.
pub fn discover_devices(gpus: GpuWorkers) -> Vec<Device> {
    let mut devices = vec![Device::Cpu];
    if gpus != GpuWorkers::None {
        let found = gpu::adapters();
        tracing::info!(adapters = ?found.iter().map(|a| &a.name).collect::<Vec<_>>(), "GPU adapters found");
        devices.extend(
            found
                .into_iter()
                .filter(|a| a.hardware || gpus == GpuWorkers::All)
                .map(Device::Gpu),
        );
    }
    devices
}

/// One worker to start.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WorkerSpec {
    pub device: Device,
    /// rayon threads of the worker (a GPU worker's CPU stages use them too).
    pub threads: usize,
}

/// The workers for `devices`: `cpu_workers` on the CPU (one by default) and one per GPU
/// adapter. All workers share the cores, so two workers on two cores get one thread each
/// rather than four threads fighting.
pub fn plan_workers(
    devices: &[Device],
    cpu_workers: Option<usize>,
    cores: usize,
) -> Vec<WorkerSpec> {
    let cpu = cpu_workers.unwrap_or(1);
    let devs: Vec<Device> = std::iter::repeat_n(Device::Cpu, cpu)
        .chain(
            devices
                .iter()
                .filter(|d| matches!(d, Device::Gpu(_)))
                .cloned(),
        )
        .collect();
    let threads = (cores / devs.len().max(1)).max(1);
    devs.into_iter()
        .map(|device| WorkerSpec { device, threads })
        .collect()
}

/// Limits of the pool.
#[derive(Debug, Clone)]
pub struct PoolConfig {
    /// The devices found (those without a worker are listed too).
    pub devices: Vec<Device>,
    pub workers: Vec<WorkerSpec>,
    pub queue_capacity: usize,
    pub max_queued_bytes: usize,
    /// How each job's model is decoded (isolated in a child, in production) and within which
    /// limits (the point limit among them).
    pub decoding: plan::Decoding,
}

/// A device in `/readyz`.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct DeviceView {
    /// `cpu`, or `gpu0`, `gpu1`, ... (the adapter's place in wgpu's enumeration): the `device`
    /// label of the metrics.
    pub name: String,
    /// The GPU adapter's name, e.g. `NVIDIA H100 80GB HBM3` (absent for the CPU).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub adapter: Option<String>,
    /// The graphics API the adapter runs on, e.g. `vulkan` (absent for the CPU).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub backend: Option<String>,
    /// `discrete`, `integrated`, `virtual`, `cpu` (a software adapter such as lavapipe) or
    /// `other` (absent for the CPU).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub device_type: Option<String>,
    /// Workers bound to this device that are up.
    pub workers: usize,
    /// rayon threads per worker (CPU); 0 when the device has no worker.
    pub threads: usize,
}

/// A device without its workers counted yet.
fn view(device: &Device) -> DeviceView {
    let gpu = match device {
        Device::Cpu => None,
        Device::Gpu(a) => Some(a),
    };
    DeviceView {
        name: device.name(),
        adapter: gpu.map(|a| a.name.clone()),
        backend: gpu.map(|a| a.backend.to_string()),
        device_type: gpu.map(|a| a.device_type.to_string()),
        workers: 0,
        threads: 0,
    }
}

/// Input bytes counted against the byte budget for an upload not yet queued; released on drop.
#[derive(Debug)]
pub struct Reservation {
    inner: Arc<Inner>,
    bytes: usize,
}

impl Reservation {
    /// Counts `more` bytes (a body longer than declared, or one sent without a length);
    /// 429 when the budget has no room.
    pub fn grow(&mut self, more: usize) -> Result<(), ApiError> {
        let mut st = lock(&self.inner.state);
        if st.bytes.saturating_add(more) > self.inner.config.max_queued_bytes {
            drop(st);
            self.inner.metrics.job_finished(JobOutcome::Rejected);
            return Err(ApiError::QueueFull {
                retry_after_secs: 1,
            });
        }
        st.bytes += more;
        self.bytes += more;
        Ok(())
    }
}

impl Drop for Reservation {
    fn drop(&mut self) {
        if self.bytes > 0 {
            let mut st = lock(&self.inner.state);
            st.bytes = st.bytes.saturating_sub(self.bytes);
        }
    }
}

#[derive(Debug)]
struct QueueState {
    queue: VecDeque<Arc<Job>>,
    running: Vec<Arc<Job>>,
    /// Input bytes of queued and running jobs.
    bytes: usize,
    /// Per worker slot: whether its thread is up.
    live: Vec<bool>,
    accepting: bool,
    /// Workers exit instead of taking another job.
    stopping: bool,
    /// Moving average of bake seconds, for Retry-After.
    avg_seconds: f64,
}

#[derive(Debug)]
struct Inner {
    state: Mutex<QueueState>,
    wake: Condvar,
    config: PoolConfig,
    metrics: Arc<Metrics>,
}

/// The queue and its workers.
#[derive(Debug, Clone)]
pub struct Pool {
    inner: Arc<Inner>,
}

impl Pool {
    /// Starts the workers. A worker that cannot start is logged and stays down (`/readyz`
    /// shows it, and a job no worker can run gets 503).
    pub fn start(config: PoolConfig, metrics: Arc<Metrics>) -> Pool {
        let slots = config.workers.len();
        let inner = Arc::new(Inner {
            state: Mutex::new(QueueState {
                queue: VecDeque::new(),
                running: Vec::new(),
                bytes: 0,
                live: vec![false; slots],
                accepting: true,
                stopping: false,
                avg_seconds: 0.05,
            }),
            wake: Condvar::new(),
            config,
            metrics,
        });
        for d in &inner.config.devices {
            if matches!(d, Device::Gpu(_)) {
                // A dashboard sees a zero rather than no series.
                inner.metrics.gpu_fallbacks(&d.name(), 0);
            }
        }
        for slot in 0..slots {
            spawn_worker(&inner, slot);
        }
        inner.publish_workers(&lock(&inner.state));
        Pool { inner }
    }

    /// Why a job asking for `choice` cannot be admitted now, if it cannot: 503 when the
    /// service is stopping or no live worker can run it, 429 (with a retry delay) when the
    /// queue is full or `extra` more input bytes would pass the byte budget.
    fn refusal(&self, st: &QueueState, choice: DeviceChoice, extra: usize) -> Option<ApiError> {
        let inner = &self.inner;
        if !st.accepting {
            return Some(ApiError::ShuttingDown);
        }
        let able = inner
            .config
            .workers
            .iter()
            .zip(&st.live)
            .filter(|(w, live)| **live && w.device.accepts(choice))
            .count();
        if able == 0 {
            return Some(ApiError::NoWorker(format!(
                "no worker is up that can run device={}",
                match choice {
                    DeviceChoice::Auto => "auto",
                    DeviceChoice::Cpu => "cpu",
                    DeviceChoice::Gpu => "gpu",
                }
            )));
        }
        if st.queue.len() >= inner.config.queue_capacity
            || st.bytes.saturating_add(extra) > inner.config.max_queued_bytes
        {
            // The time the jobs ahead need on the workers that can take this one.
            let ahead = (st.queue.len() + st.running.len()) as f64;
            let secs = (st.avg_seconds * ahead / able as f64)
                .ceil()
                .clamp(1.0, 60.0);
            return Some(ApiError::QueueFull {
                retry_after_secs: secs as u64,
            });
        }
        None
    }

    fn refused<T>(&self, e: ApiError) -> Result<T, ApiError> {
        self.inner.metrics.job_finished(JobOutcome::Rejected);
        Err(e)
    }

    /// Admits an upload for a job asking for `choice` with `bytes` counted at once (the
    /// routes pass 0 and [`Reservation::grow`] adds the body's bytes as they arrive, so that a
    /// declared length alone holds nothing), or says why not. The bytes count against
    /// `max_queued_bytes` from now until the job ends, so bodies being received are bounded
    /// with the queued and running inputs.
    pub fn reserve(&self, bytes: usize, choice: DeviceChoice) -> Result<Reservation, ApiError> {
        let mut st = lock(&self.inner.state);
        if let Some(e) = self.refusal(&st, choice, bytes) {
            return self.refused(e);
        }
        st.bytes += bytes;
        Ok(Reservation {
            inner: self.inner.clone(),
            bytes,
        })
    }

    /// Queues a job whose input was received under `reservation`, or says why not (as
    /// [`Pool::reserve`]; the bytes were checked then).
    pub fn submit(&self, job: Arc<Job>, mut reservation: Reservation) -> Result<(), ApiError> {
        let inner = &self.inner;
        let mut st = lock(&inner.state);
        if let Some(e) = self.refusal(&st, job.spec.options.device, 0) {
            drop(st);
            return self.refused(e);
        }
        // The reservation becomes the job's: released when the job ends.
        st.bytes = st.bytes - reservation.bytes.min(st.bytes) + job.input_len;
        reservation.bytes = 0;
        st.queue.push_back(job);
        inner.metrics.set_queue_depth(st.queue.len());
        drop(st);
        // Workers differ by device: wake them all, the able ones take it.
        inner.wake.notify_all();
        Ok(())
    }

    /// Cancels a job: at once when queued (it leaves the queue), by its flag when running.
    pub fn cancel(&self, job: &Arc<Job>) {
        if job.cancel() {
            self.inner.metrics.job_finished(JobOutcome::Cancelled);
            let mut st = lock(&self.inner.state);
            // A worker that took it meanwhile found it cancelled and released it instead.
            if let Some(pos) = st.queue.iter().position(|j| Arc::ptr_eq(j, job)) {
                st.queue.remove(pos);
                st.bytes = st.bytes.saturating_sub(job.input_len);
                self.inner.metrics.set_queue_depth(st.queue.len());
            }
        }
    }

    /// The devices with their live workers, for `/readyz`.
    pub fn devices(&self) -> Vec<DeviceView> {
        let st = lock(&self.inner.state);
        // Every device found, with or without workers, so /readyz shows what is missing.
        let mut out: Vec<DeviceView> = self.inner.config.devices.iter().map(view).collect();
        for (w, live) in self.inner.config.workers.iter().zip(&st.live) {
            let name = w.device.name();
            let i = match out.iter().position(|d| d.name == name) {
                Some(i) => i,
                None => {
                    out.push(view(&w.device));
                    out.len() - 1
                }
            };
            out[i].workers += usize::from(*live);
            out[i].threads = w.threads;
        }
        out
    }

    pub fn live_workers(&self) -> usize {
        lock(&self.inner.state).live.iter().filter(|l| **l).count()
    }

    pub fn accepting(&self) -> bool {
        lock(&self.inner.state).accepting
    }

    /// (queued, running) jobs.
    pub fn depth(&self) -> (usize, usize) {
        let st = lock(&self.inner.state);
        (st.queue.len(), st.running.len())
    }

    pub fn capacity(&self) -> usize {
        self.inner.config.queue_capacity
    }

    /// Shutdown, step 1: refuse new jobs and cancel the queued ones (they would not start
    /// before the grace period ends); running jobs go on.
    pub fn stop_accepting(&self) {
        let mut st = lock(&self.inner.state);
        st.accepting = false;
        let queued: Vec<Arc<Job>> = st.queue.drain(..).collect();
        for job in &queued {
            st.bytes = st.bytes.saturating_sub(job.input_len);
            job.cancel_with(ApiError::ShuttingDown);
            self.inner.metrics.job_finished(JobOutcome::Cancelled);
        }
        self.inner.metrics.set_queue_depth(0);
        st.stopping = true;
        drop(st);
        // Idle workers exit now; busy ones after their job.
        self.inner.wake.notify_all();
    }

    /// Shutdown, step 2 (the grace period is over): flag the running jobs; each bake stops at
    /// its next check and the job ends `cancelled`.
    pub fn cancel_running(&self) {
        let st = lock(&self.inner.state);
        for job in &st.running {
            job.cancel_with(ApiError::ShuttingDown);
        }
    }
}

impl Inner {
    fn publish_workers(&self, st: &QueueState) {
        let mut names: Vec<String> = self.config.devices.iter().map(Device::name).collect();
        for w in &self.config.workers {
            if !names.contains(&w.device.name()) {
                names.push(w.device.name());
            }
        }
        for name in names {
            let n = self
                .config
                .workers
                .iter()
                .zip(&st.live)
                .filter(|(w, live)| **live && w.device.name() == name)
                .count();
            self.metrics.set_workers(&name, n);
        }
    }

    /// Blocks until a job this device can run is queued (and hands over its input), or
    /// returns `None` when the pool stops.
    fn next_job(&self, device: &Device) -> Option<(Arc<Job>, Bytes)> {
        let mut st = lock(&self.state);
        loop {
            if st.stopping {
                return None;
            }
            if let Some(pos) = st
                .queue
                .iter()
                .position(|j| device.accepts(j.spec.options.device))
            {
                let job = st.queue.remove(pos)?;
                self.metrics.set_queue_depth(st.queue.len());
                match job.start() {
                    Some(input) => {
                        st.running.push(job.clone());
                        return Some((job, input));
                    }
                    // Cancelled between the check and here: it was the queue's to release.
                    None => st.bytes = st.bytes.saturating_sub(job.input_len),
                }
                continue;
            }
            st = self
                .wake
                .wait(st)
                .unwrap_or_else(std::sync::PoisonError::into_inner);
        }
    }

    /// A job left the worker (done or failed by a panic): release its bytes and slot.
    fn job_done(&self, job: &Arc<Job>, seconds: Option<f64>) {
        let mut st = lock(&self.state);
        st.running.retain(|j| !Arc::ptr_eq(j, job));
        st.bytes = st.bytes.saturating_sub(job.input_len);
        if let Some(s) = seconds {
            st.avg_seconds = 0.8 * st.avg_seconds + 0.2 * s;
        }
    }

    /// Runs one job on this worker's rayon pool: the CLI's plan, with the point limit.
    fn run(&self, job: &Arc<Job>, input: Bytes, pool: &rayon::ThreadPool, device: &Device) {
        let start = Instant::now();
        let observer = JobObserver::new(job, device.gpu_access());
        let spec = &job.spec;
        let options = BakeOptions {
            gpu: device.gpu_access(),
            ..spec.options.clone()
        };
        let result = pool.install(|| {
            plan::bake_bytes(
                &input,
                spec.input_format,
                // A request is one file: external buffers of a .gltf are refused.
                None,
                spec.output_format,
                &options,
                &self.config.decoding,
                &observer,
            )
        });
        drop(input);
        let seconds = start.elapsed().as_secs_f64();
        let outcome = match result {
            Ok((bytes, report)) => {
                // The device that ran the estimator: a GPU worker keeps a small `auto` job on
                // the CPU, and a failed GPU run falls back to it.
                let ran_on = if report.device.starts_with("gpu") {
                    device.name()
                } else {
                    "cpu".to_string()
                };
                if let Some(reason) = report.gpu_fallback() {
                    tracing::warn!(job = %job.id, device = %device.name(), reason, "the GPU failed; the job ran on the CPU");
                    self.metrics.gpu_fallbacks(&device.name(), 1);
                }
                self.metrics
                    .job_duration(spec.options.method.name(), &ran_on, seconds);
                self.metrics.points(report.points);
                Outcome::Succeeded {
                    result: bytes,
                    report,
                }
            }
            Err(BakeError::Ao(AoError::Cancelled)) => {
                let stopping = lock(&self.state).stopping;
                Outcome::Cancelled(stopping.then_some(ApiError::ShuttingDown))
            }
            Err(e) => {
                if let Some(reason) = decode_failure(&e) {
                    self.metrics
                        .decode_failure(spec.input_format.name(), reason);
                }
                if let BakeError::Decode(
                    d @ (DecodeError::Crashed(_) | DecodeError::Spawn { .. }),
                ) = &e
                {
                    tracing::error!(job = %job.id, error = %d, "the decoder failed; the job fails, the worker goes on");
                }
                Outcome::Failed(ApiError::from(e))
            }
        };
        // The slot and bytes first: whoever the outcome wakes sees the pool without this job.
        self.job_done(job, Some(seconds));
        // Counted before the outcome is published, so a client that has its answer also
        // finds it in /metrics. A running job's outcome is never refused (only a worker
        // finishes a running job).
        self.metrics.job_finished(match &outcome {
            Outcome::Succeeded { .. } => JobOutcome::Succeeded,
            Outcome::Cancelled(_) => JobOutcome::Cancelled,
            Outcome::Failed(_) => JobOutcome::Failed,
        });
        if let Some(status) = job.finish(outcome) {
            tracing::info!(job = %job.id, status = status.as_str(), seconds, device = %device.name(), "job finished");
        }
    }
}

/// The `reason` of a failed decode, when the bake failed there.
fn decode_failure(e: &BakeError) -> Option<&'static str> {
    match e {
        BakeError::Decode(d) => Some(d.reason()),
        BakeError::Io(io) => Some(DecodeError::reason_of(io)),
        BakeError::TooManyPoints { .. } => Some("too_large"),
        _ => None,
    }
}

fn spawn_worker(inner: &Arc<Inner>, slot: usize) {
    let me = inner.clone();
    let spawned = thread::Builder::new()
        .name(format!("aobake-worker-{slot}"))
        .spawn(move || worker_main(me, slot));
    let mut st = lock(&inner.state);
    match spawned {
        Ok(_) => st.live[slot] = true,
        Err(e) => {
            st.live[slot] = false;
            tracing::error!(slot, error = %e, "cannot start a worker thread");
        }
    }
    inner.publish_workers(&st);
}

/// Marks the worker's slot down when its thread ends, and when it ends by a panic fails the job
/// it was running (500) and starts a replacement in the same slot.
struct WorkerGuard {
    inner: Arc<Inner>,
    slot: usize,
    job: Option<Arc<Job>>,
}

impl Drop for WorkerGuard {
    fn drop(&mut self) {
        if thread::panicking() {
            if let Some(job) = self.job.take() {
                tracing::error!(job = %job.id, slot = self.slot, "a worker panicked during the job; the job fails and the worker is replaced");
                self.inner.job_done(&job, None);
                self.inner.metrics.job_finished(JobOutcome::Failed);
                job.finish(Outcome::Failed(ApiError::Internal(
                    "the worker running this job failed (an internal error); the job was not \
                     completed and the worker has been replaced"
                        .into(),
                )));
            }
            let stopping = lock(&self.inner.state).stopping;
            if !stopping {
                spawn_worker(&self.inner, self.slot);
                return;
            }
        }
        let mut st = lock(&self.inner.state);
        st.live[self.slot] = false;
        self.inner.publish_workers(&st);
    }
}

fn worker_main(inner: Arc<Inner>, slot: usize) {
    let spec = inner.config.workers[slot].clone();
    let mut guard = WorkerGuard {
        inner: inner.clone(),
        slot,
        job: None,
    };
    let pool = match rayon::ThreadPoolBuilder::new()
        .num_threads(spec.threads)
        .thread_name(move |i| format!("aobake-w{slot}-rayon-{i}"))
        .build()
    {
        Ok(p) => p,
        Err(e) => {
            tracing::error!(slot, error = %e, "cannot start the worker's threads");
            return;
        }
    };
    tracing::debug!(
        slot,
        device = %spec.device.name(),
        threads = spec.threads,
        "worker up"
    );
    while let Some((job, input)) = inner.next_job(&spec.device) {
        guard.job = Some(job.clone());
        inner.run(&job, input, &pool, &spec.device);
        guard.job = None;
    }
}

/// Waits (polling, from async code) until no job runs or `timeout` passes; true when idle.
pub async fn wait_idle(pool: &Pool, timeout: Duration) -> bool {
    let until = Instant::now() + timeout;
    loop {
        if pool.depth().1 == 0 {
            return true;
        }
        if Instant::now() >= until {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Waits until every worker thread has ended or `timeout` passes; true when all ended.
pub async fn wait_stopped(pool: &Pool, timeout: Duration) -> bool {
    let until = Instant::now() + timeout;
    loop {
        if pool.live_workers() == 0 {
            return true;
        }
        if Instant::now() >= until {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn adapter(index: usize, hardware: bool) -> Device {
        Device::Gpu(AdapterSummary {
            index,
            name: format!("test adapter {index}"),
            backend: "vulkan",
            device_type: if hardware { "discrete" } else { "cpu" },
            hardware,
        })
    }

    #[test]
    fn one_cpu_worker_by_default_and_one_per_gpu_sharing_the_cores() {
        let cpu = [Device::Cpu];
        assert_eq!(
            plan_workers(&cpu, None, 2),
            vec![WorkerSpec {
                device: Device::Cpu,
                threads: 2
            }]
        );
        let w = plan_workers(&cpu, Some(2), 2);
        assert_eq!(w.len(), 2);
        assert!(w.iter().all(|w| w.threads == 1));
        assert!(plan_workers(&cpu, Some(0), 2).is_empty());

        let two_gpus = [Device::Cpu, adapter(0, true), adapter(1, true)];
        let w = plan_workers(&two_gpus, None, 16);
        let names: Vec<String> = w.iter().map(|w| w.device.name()).collect();
        assert_eq!(names, ["cpu", "gpu0", "gpu1"]);
        assert!(w.iter().all(|w| w.threads == 5), "{w:?}");
        // GPU workers without CPU workers.
        let w = plan_workers(&two_gpus, Some(0), 16);
        assert_eq!(w.len(), 2);
        assert!(w.iter().all(|w| w.threads == 8));
    }

    #[test]
    fn auto_jobs_go_to_the_cpu_and_hardware_gpus_never_to_a_software_adapter() {
        use DeviceChoice::*;
        let cases = [
            (Device::Cpu, [true, true, false]),
            (adapter(0, true), [true, false, true]),
            (adapter(1, false), [false, false, true]),
        ];
        for (device, expect) in cases {
            let got = [Auto, Cpu, Gpu].map(|c| device.accepts(c));
            assert_eq!(got, expect, "{device:?}");
        }
        assert_eq!(Device::Cpu.gpu_access(), GpuAccess::None);
        assert_eq!(adapter(1, false).gpu_access(), GpuAccess::Adapter(1));
    }
}
