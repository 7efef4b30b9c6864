//! This node's workers and its view of the fleet's queue.
//!
//! The queue is the job store's ([`crate::store`]): each worker is an OS thread bound to one
//! [`Device`] that claims the oldest queued job its device can run (so a job asking for
//! `device=cpu` never lands on a GPU), holds it under a lease its heartbeat renews, and commits
//! the outcome only while its attempt still holds the job. A CPU worker runs the CLI's plan
//! inside its own rayon pool. A worker that panics fails its job with a 500 problem and is
//! replaced by a fresh thread; a worker whose process dies leaves a lease that expires, and the
//! job runs again elsewhere.
//!
//! Memory is bounded by the queue's capacity and by the bytes of the inputs of queued and
//! running jobs (`max_queued_bytes`, counted by the store, plus the bodies this node is
//! receiving); each job's own size by the body and point limits.

use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use bytes::Bytes;
use serde::{Deserialize, Serialize};
use tokio::runtime::Handle;
use tokio::sync::{broadcast, watch};
use utoipa::ToSchema;
use uuid::Uuid;

use super::big::{BigJobs, Spool, Tiled, TiledFailure};
use super::jobs::{lock, Baked, JobObserver, Outcome, RunningJob, StoredSpec};
use super::metrics::{JobOutcome, Metrics};
use super::problem::ApiError;
use crate::ao::AoError;
use crate::gpu::{self, AdapterSummary, GpuAccess};
use crate::io::InputFormat;
use crate::options::{BakeOptions, DeviceChoice};
use crate::plan::{self, BakeError};
use crate::sandbox::{DecodeError, Input};
use crate::store::{
    Blobs, Cancelled, Claim, Created, Finish, JobStore, Lease, NewJob, Reaped, StoreError,
};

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
    /// This node's id in the nodes table (and in its workers' names).
    pub node: String,
    /// `api` or `worker`.
    pub role: &'static str,
    /// How each job's model is decoded (isolated in a child, in production) and within which
    /// limits (the point limit among them).
    pub decoding: plan::Decoding,
    /// How jobs too big to bake in memory are baked.
    pub big: BigJobs,
}

/// A claimed job's input ([`Inner::fetch_input`]).
enum JobInput {
    Bytes(Bytes),
    Spooled(Spool),
}

/// A device in `/readyz`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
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
    /// The `device` choices its workers take (`auto`, `cpu`, `gpu`).
    #[serde(default)]
    pub accepts: Vec<String>,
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
        accepts: accepted_choices(device)
            .into_iter()
            .map(String::from)
            .collect(),
    }
}

/// The `device` choices a worker on `device` claims.
pub fn accepted_choices(device: &Device) -> Vec<&'static str> {
    [DeviceChoice::Auto, DeviceChoice::Cpu, DeviceChoice::Gpu]
        .into_iter()
        .filter(|c| device.accepts(*c))
        .map(DeviceChoice::name)
        .collect()
}

/// Input bytes of an upload this node is receiving, counted against the byte budget until
/// its job is queued (then the store counts them); released on drop.
#[derive(Debug)]
pub struct Reservation {
    inner: Arc<Inner>,
    bytes: usize,
}

impl Reservation {
    /// Counts `more` bytes as they arrive; 429 when the budget has no room.
    pub fn grow(&mut self, more: usize) -> Result<(), ApiError> {
        let mut st = lock(&self.inner.state);
        let stored = st.stored_bytes;
        if stored.saturating_add(st.uploading).saturating_add(more)
            > self.inner.config.max_queued_bytes
        {
            drop(st);
            self.inner.metrics.job_finished(JobOutcome::Rejected);
            return Err(ApiError::QueueFull {
                retry_after_secs: 1,
            });
        }
        st.uploading += more;
        self.bytes += more;
        Ok(())
    }
}

impl Drop for Reservation {
    fn drop(&mut self) {
        if self.bytes > 0 {
            let mut st = lock(&self.inner.state);
            st.uploading = st.uploading.saturating_sub(self.bytes);
        }
    }
}

#[derive(Debug)]
struct LocalState {
    /// Attempts this node's workers hold.
    running: Vec<Arc<RunningJob>>,
    /// Per worker slot: whether its thread is up.
    live: Vec<bool>,
    accepting: bool,
    /// Workers exit instead of claiming another job.
    stopping: bool,
    /// Bytes of bodies this node is receiving.
    uploading: usize,
    /// Input bytes of the store's queued and running jobs, as last read.
    stored_bytes: usize,
    /// Moving average of bake seconds, for Retry-After.
    avg_seconds: f64,
    /// The fleet's live devices, as the nodes table said at the last look.
    fleet: Vec<NodeView>,
}

#[derive(Debug)]
struct Inner {
    state: Mutex<LocalState>,
    config: PoolConfig,
    metrics: Arc<Metrics>,
    store: JobStore,
    runtime: Handle,
    /// Bumped whenever a job may have become claimable (a submission here, a NOTIFY, a
    /// requeue): idle workers wait on it, with a poll as the fallback.
    wake: watch::Sender<u64>,
    /// The ids of jobs this node's workers finished, for its synchronous waiters.
    done: broadcast::Sender<Uuid>,
}

/// This node's workers, and its view of the fleet's queue.
#[derive(Debug, Clone)]
pub struct Pool {
    inner: Arc<Inner>,
}

/// How long an idle worker waits for a wake-up before it looks at the queue again.
const IDLE_POLL: Duration = Duration::from_millis(1000);

/// A node is live while it said so within this.
pub const NODE_TIMEOUT: Duration = Duration::from_secs(5);

impl Pool {
    /// Starts the workers on their threads; `runtime` runs their store calls. A worker that
    /// cannot start is logged and stays down (`/readyz` shows it).
    pub fn start(
        config: PoolConfig,
        metrics: Arc<Metrics>,
        store: JobStore,
        runtime: Handle,
    ) -> Pool {
        let slots = config.workers.len();
        let inner = Arc::new(Inner {
            state: Mutex::new(LocalState {
                running: Vec::new(),
                live: vec![false; slots],
                accepting: true,
                stopping: false,
                uploading: 0,
                stored_bytes: 0,
                avg_seconds: 0.05,
                fleet: Vec::new(),
            }),
            wake: watch::channel(0).0,
            done: broadcast::channel(1024).0,
            config,
            metrics,
            store,
            runtime,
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

    pub fn store(&self) -> &JobStore {
        &self.inner.store
    }

    pub fn node(&self) -> &str {
        &self.inner.config.node
    }

    /// Why a job asking for `choice` cannot be admitted now, if it cannot: 503 when this node
    /// is stopping or no live worker of the fleet can run it, 429 (with a retry delay) when the
    /// queue is full or `extra` more input bytes would pass the byte budget.
    async fn refusal(&self, choice: DeviceChoice, extra: usize) -> Result<(), ApiError> {
        let depth = self.inner.store.depth().await.map_err(store_error)?;
        let inner = &self.inner;
        inner.metrics.set_queue_depth(depth.queued as usize);
        inner.metrics.set_running(depth.running as usize);
        let mut st = lock(&inner.state);
        st.stored_bytes = depth.bytes as usize;
        if !st.accepting {
            return Err(ApiError::ShuttingDown);
        }
        let able = self.able_workers(&st, choice);
        if able == 0 {
            return Err(ApiError::NoWorker(format!(
                "no worker is up that can run device={}",
                choice.name()
            )));
        }
        let bytes = st
            .stored_bytes
            .saturating_add(st.uploading)
            .saturating_add(extra);
        if depth.queued as usize >= inner.config.queue_capacity
            || bytes > inner.config.max_queued_bytes
        {
            // The time the jobs ahead need on the workers that can take this one.
            let ahead = (depth.queued + depth.running) as f64;
            let secs = (st.avg_seconds * ahead / able as f64)
                .ceil()
                .clamp(1.0, 60.0);
            return Err(ApiError::QueueFull {
                retry_after_secs: secs as u64,
            });
        }
        Ok(())
    }

    /// Live workers, here and on the other nodes, that can run `choice`.
    fn able_workers(&self, st: &LocalState, choice: DeviceChoice) -> usize {
        let here = self
            .inner
            .config
            .workers
            .iter()
            .zip(&st.live)
            .filter(|(w, live)| **live && w.device.accepts(choice))
            .count();
        let elsewhere: usize = st
            .fleet
            .iter()
            .filter(|n| n.id != self.inner.config.node)
            .flat_map(|n| &n.devices)
            .filter(|d| d.accepts.iter().any(|a| a == choice.name()))
            .map(|d| d.workers)
            .sum();
        here + elsewhere
    }

    fn refused<T>(&self, e: ApiError) -> Result<T, ApiError> {
        self.inner.metrics.job_finished(JobOutcome::Rejected);
        Err(e)
    }

    /// Admits an upload for a job asking for `choice`, or says why not. The routes pass 0
    /// bytes and [`Reservation::grow`] adds the body's bytes as they arrive, so that a
    /// declared length alone holds nothing.
    pub async fn reserve(
        &self,
        bytes: usize,
        choice: DeviceChoice,
    ) -> Result<Reservation, ApiError> {
        if let Err(e) = self.refusal(choice, bytes).await {
            return self.refused(e);
        }
        let mut reservation = Reservation {
            inner: self.inner.clone(),
            bytes: 0,
        };
        reservation.grow(bytes)?;
        Ok(reservation)
    }

    /// Queues a job whose input is in the blob store (received under `reservation`), or says
    /// why not (as [`Pool::reserve`]).
    pub async fn submit(
        &self,
        job: &NewJob,
        choice: DeviceChoice,
        reservation: Reservation,
    ) -> Result<Created, ApiError> {
        // A retry of an accepted submission gets its job even when the queue is full now.
        if let Some(key) = &job.idempotency_key {
            let known = self
                .inner
                .store
                .by_idempotency_key(key, &job.request_hash)
                .await;
            if let Some(found) = known.map_err(store_error)? {
                return Ok(found);
            }
        }
        if let Err(e) = self.refusal(choice, 0).await {
            return self.refused(e);
        }
        let created = self.inner.store.create(job).await.map_err(store_error)?;
        drop(reservation);
        if matches!(created, Created::New(_)) {
            self.wake();
        }
        Ok(created)
    }

    /// Tells idle workers here that a job may be waiting.
    pub fn wake(&self) {
        self.inner.wake.send_modify(|n| *n = n.wrapping_add(1));
    }

    /// The ids of the jobs that finish from now on (here, or elsewhere as NOTIFY says).
    pub fn finished(&self) -> broadcast::Receiver<Uuid> {
        self.inner.done.subscribe()
    }

    /// A job ended on another node.
    pub fn announce_finished(&self, id: Uuid) {
        let _ = self.inner.done.send(id);
    }

    /// Cancels a job: at once when queued, by its worker's next heartbeat when running (at
    /// once when that worker is on this node).
    pub async fn cancel(&self, id: Uuid) -> Result<Cancelled, ApiError> {
        let cancelled = self
            .inner
            .store
            .cancel(id, None)
            .await
            .map_err(store_error)?;
        match cancelled {
            Cancelled::Now => {
                self.inner.metrics.job_finished(JobOutcome::Cancelled);
                let _ = self.inner.store.drop_input(id).await;
            }
            Cancelled::Requested => self.cancel_local(id),
            _ => {}
        }
        Ok(cancelled)
    }

    /// Flags a job running on this node (a cancel request seen in the store).
    pub fn cancel_local(&self, id: Uuid) {
        for job in lock(&self.inner.state)
            .running
            .iter()
            .filter(|j| j.id == id)
        {
            job.request_cancel();
        }
    }

    /// The devices of this node's workers, for the nodes table.
    pub fn local_devices(&self) -> Vec<DeviceView> {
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

    /// The live nodes of the fleet, this one first (as it is now; the others as the table
    /// said at the last look).
    pub fn nodes(&self) -> Vec<NodeView> {
        let me = NodeView {
            id: self.inner.config.node.clone(),
            role: self.inner.config.role.to_string(),
            devices: self.local_devices(),
        };
        let st = lock(&self.inner.state);
        std::iter::once(me)
            .chain(
                st.fleet
                    .iter()
                    .filter(|n| n.id != self.inner.config.node)
                    .cloned(),
            )
            .collect()
    }

    /// Says in the nodes table that this node is up, reads the others, and sends expired
    /// leases back to the queue. Every node does this each second.
    pub async fn tend(&self) -> Result<(), StoreError> {
        let inner = &self.inner;
        let devices = self.local_devices();
        let workers: usize = devices.iter().map(|d| d.workers).sum();
        let json = serde_json::to_string(&devices).unwrap_or_else(|_| "[]".into());
        inner
            .store
            .register_node(&inner.config.node, inner.config.role, &json, workers)
            .await?;
        let rows = inner.store.live_nodes(NODE_TIMEOUT).await?;
        let fleet: Vec<NodeView> = rows
            .into_iter()
            .map(|r| NodeView {
                devices: serde_json::from_str(&r.devices).unwrap_or_default(),
                id: r.id,
                role: r.role,
            })
            .collect();
        lock(&inner.state).fleet = fleet;
        let max = inner.store.max_attempts;
        let reaped = inner
            .store
            .reap(|attempts| {
                problem_json(&ApiError::Internal(format!(
                    "the job's worker was lost {attempts} times (its lease expired each time, \
                     as when the process is killed); after {max} attempts the job fails"
                )))
            })
            .await?;
        if reaped != Reaped::default() {
            tracing::warn!(
                requeued = reaped.requeued,
                failed = reaped.failed,
                cancelled = reaped.cancelled,
                "expired leases"
            );
            inner
                .metrics
                .lease_expiries(reaped.requeued + reaped.failed + reaped.cancelled);
            inner.metrics.retries(reaped.requeued);
            for _ in 0..reaped.failed {
                inner.metrics.job_finished(JobOutcome::Failed);
            }
            for _ in 0..reaped.cancelled {
                inner.metrics.job_finished(JobOutcome::Cancelled);
            }
            if reaped.requeued > 0 {
                self.wake();
            }
        }
        let depth = inner.store.depth().await?;
        inner.metrics.set_queue_depth(depth.queued as usize);
        inner.metrics.set_running(depth.running as usize);
        Ok(())
    }

    /// The fleet's live devices, merged by name and adapter, for `/readyz`.
    pub fn devices(&self) -> Vec<DeviceView> {
        let mut out: Vec<DeviceView> = Vec::new();
        for d in self.nodes().into_iter().flat_map(|n| n.devices) {
            match out
                .iter_mut()
                .find(|o| o.name == d.name && o.adapter == d.adapter)
            {
                Some(o) => o.workers += d.workers,
                None => out.push(d),
            }
        }
        out
    }

    /// Live workers of this node.
    pub fn live_workers(&self) -> usize {
        lock(&self.inner.state).live.iter().filter(|l| **l).count()
    }

    pub fn accepting(&self) -> bool {
        lock(&self.inner.state).accepting
    }

    /// Attempts this node's workers hold.
    pub fn running_here(&self) -> usize {
        lock(&self.inner.state).running.len()
    }

    pub fn capacity(&self) -> usize {
        self.inner.config.queue_capacity
    }

    /// Shutdown, step 1: refuse new jobs and stop claiming; queued jobs stay in the store for
    /// the next start (or another node); running jobs go on.
    pub fn stop_accepting(&self) {
        let mut st = lock(&self.inner.state);
        st.accepting = false;
        st.stopping = true;
        drop(st);
        // Idle workers exit now; busy ones after their job.
        self.wake();
    }

    /// Shutdown, step 2 (the grace period is over): stop the running bakes and give their
    /// jobs back to the queue, without spending one of their attempts.
    pub fn release_running(&self) {
        for job in &lock(&self.inner.state).running {
            job.release();
        }
    }
}

/// A node in `/readyz`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct NodeView {
    pub id: String,
    /// `api` (serves the API, perhaps with local workers) or `worker`.
    pub role: String,
    pub devices: Vec<DeviceView>,
}

/// A store failure as the API's: the job store or the blob store did not answer.
pub fn store_error(e: StoreError) -> ApiError {
    tracing::error!(error = %e, "the job store failed");
    ApiError::StoreUnavailable(e.to_string())
}

/// An API problem as the JSON a row keeps.
pub fn problem_json(e: &ApiError) -> String {
    serde_json::to_string(&e.problem()).unwrap_or_default()
}

impl Inner {
    fn publish_workers(&self, st: &LocalState) {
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

    fn stopping(&self) -> bool {
        lock(&self.state).stopping
    }

    /// Claims the next job this device can run, waiting while there is none; `None` when the
    /// pool stops.
    fn next_claim(&self, worker: &str, accepts: &[&'static str]) -> Option<Claim> {
        let mut wake = self.wake.subscribe();
        loop {
            if self.stopping() {
                return None;
            }
            wake.borrow_and_update();
            match self.runtime.block_on(self.store.claim(worker, accepts)) {
                Ok(Some(claim)) => return Some(claim),
                Ok(None) => {}
                Err(e) => {
                    tracing::error!(worker, error = %e, "cannot claim from the job store; retrying");
                }
            }
            self.runtime.block_on(async {
                let _ = tokio::time::timeout(IDLE_POLL, wake.changed()).await;
            });
        }
    }

    /// Runs one claimed attempt to its end: the input from the blob store, the bake under a
    /// heartbeat, the outcome committed only while the attempt holds the job.
    fn run_claim(
        &self,
        claim: Claim,
        pool: &rayon::ThreadPool,
        device: &Device,
        guard: &mut WorkerGuard,
    ) {
        let spec = match StoredSpec::resolve(&claim.spec) {
            Ok(spec) => spec,
            Err(e) => {
                self.commit_failure(&claim, e);
                return;
            }
        };
        let job = Arc::new(RunningJob::new(&claim, spec));
        lock(&self.state).running.push(job.clone());
        guard.job = Some(job.clone());
        // From the claim to the commit, blob transfers included: a slow store must not let
        // the lease expire under a live worker.
        let heartbeat = self
            .runtime
            .spawn(heartbeat(self.store.clone(), job.clone()));
        guard.heartbeat = Some(heartbeat.abort_handle());
        let input = match self.fetch_input(&claim, job.spec.input_format) {
            Ok(input) => input,
            Err(e) => {
                heartbeat.abort();
                guard.heartbeat = None;
                self.input_unreadable(&claim, e);
                guard.job = None;
                self.job_done(&job, None);
                return;
            }
        };
        let start = Instant::now();
        let outcome = match input {
            JobInput::Spooled(spool) => self.bake_spooled(&job, &claim.spec, spool, pool, device),
            JobInput::Bytes(bytes) => self.bake(&job, Input::Bytes(&bytes), pool, device),
        };
        let seconds = start.elapsed().as_secs_f64();
        self.settle(&job, outcome, device, seconds);
        heartbeat.abort();
        guard.heartbeat = None;
        guard.job = None;
        self.job_done(&job, Some(seconds));
    }

    /// A claimed job's input: in memory, or copied into a work folder when it is a streamed
    /// format large enough that it may not fit the memory budget.
    fn fetch_input(&self, claim: &Claim, format: InputFormat) -> Result<JobInput, StoreError> {
        let blobs = &self.store.blobs;
        let big = &self.config.big;
        if BigJobs::streams(format) {
            let len = self.runtime.block_on(blobs.len(&claim.input_key))?;
            if big.may_need_tiles(format, len) {
                let spool = big.spool(format).map_err(StoreError::Spool)?;
                self.runtime
                    .block_on(blobs.download(&claim.input_key, &spool.input))?;
                return Ok(JobInput::Spooled(spool));
            }
        }
        Ok(JobInput::Bytes(
            self.runtime.block_on(blobs.get(&claim.input_key))?,
        ))
    }

    /// A spooled input: baked in tiles when its in-memory bake would need more than the
    /// budget (the child decides, from the file's header), else in memory from the file.
    fn bake_spooled(
        &self,
        job: &RunningJob,
        stored: &str,
        spool: Spool,
        pool: &rayon::ThreadPool,
        device: &Device,
    ) -> Outcome {
        let spec = &job.spec;
        let observer = JobObserver::new(job, device.gpu_access());
        let threads = pool.current_num_threads();
        let limits = (spec.output_format, self.config.decoding.limits.max_points);
        let baked = pool.install(|| {
            let big = &self.config.big;
            big.bake(spool, stored, limits, threads, &observer, &self.runtime)
        });
        match baked {
            Ok(Tiled::Baked(r)) => Outcome::Succeeded {
                result: Baked::File {
                    spool: r.spool,
                    path: r.path,
                },
                report: r.report,
            },
            Ok(Tiled::Fits(spool)) => self.bake(job, Input::File(&spool.input), pool, device),
            Err(TiledFailure::Cancelled) => Outcome::Cancelled(None),
            Err(TiledFailure::Failed(e, reason)) => {
                if let Some(reason) = reason {
                    self.metrics
                        .decode_failure(spec.input_format.name(), reason);
                }
                Outcome::Failed(e)
            }
        }
    }

    /// A claim that cannot even start (an unreadable spec, a missing input) fails at once.
    fn commit_failure(&self, claim: &Claim, e: ApiError) {
        let finish = Finish::Failed {
            error: problem_json(&e),
        };
        if let Ok(true) = self
            .runtime
            .block_on(self.store.finish(claim.id, claim.attempt, &finish))
        {
            self.metrics.job_finished(JobOutcome::Failed);
            let _ = self.runtime.block_on(self.store.drop_input(claim.id));
            let _ = self.done.send(claim.id);
        }
    }

    /// The input blob is gone or cannot be copied into a work folder (the job fails), or the
    /// store did not answer (nothing is committed: the lease expires and the job runs again,
    /// spending an attempt).
    fn input_unreadable(&self, claim: &Claim, e: StoreError) {
        tracing::error!(job = %claim.id, error = %e, "cannot read the job's input");
        let why = match e {
            StoreError::Blob(object_store::Error::NotFound { .. }) => {
                format!("the job's input is missing from the blob store: {e}")
            }
            // The work folder (a full disk, a --work-dir that cannot be written): another
            // attempt on this node would fail the same way.
            StoreError::Spool(_) => format!("cannot copy the job's input into a work folder: {e}"),
            _ => return,
        };
        self.commit_failure(claim, ApiError::Internal(why));
    }

    /// The bake itself, on this worker's rayon pool: the CLI's plan, with the point limit.
    fn bake(
        &self,
        job: &RunningJob,
        input: Input<'_>,
        pool: &rayon::ThreadPool,
        device: &Device,
    ) -> Outcome {
        let observer = JobObserver::new(job, device.gpu_access());
        let spec = &job.spec;
        let options = BakeOptions {
            gpu: device.gpu_access(),
            ..spec.options.clone()
        };
        let result = pool.install(|| {
            plan::bake_to_bytes(
                input,
                spec.input_format,
                // A request is one file: external buffers of a .gltf are refused.
                None,
                spec.output_format,
                &options,
                &self.config.decoding,
                &observer,
            )
        });
        match result {
            Ok((bytes, report)) => Outcome::Succeeded {
                result: Baked::Bytes(bytes),
                report,
            },
            Err(BakeError::Ao(AoError::Cancelled)) => Outcome::Cancelled(None),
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
        }
    }

    /// Commits an attempt's outcome, fenced by its attempt number; a lost or released
    /// attempt commits nothing.
    fn settle(&self, job: &RunningJob, outcome: Outcome, device: &Device, seconds: f64) {
        if job.is_lost() {
            tracing::warn!(job = %job.id, attempt = job.attempt, "the lease was lost during the bake: its result is discarded");
            self.metrics.stale_results(1);
            return;
        }
        if job.is_released() && matches!(outcome, Outcome::Cancelled(_)) {
            match self
                .runtime
                .block_on(self.store.release(job.id, job.attempt))
            {
                Ok(_) => {
                    tracing::info!(job = %job.id, "shutting down: the job goes back to the queue")
                }
                Err(e) => {
                    tracing::error!(job = %job.id, error = %e, "cannot release the job; its lease will expire")
                }
            }
            return;
        }
        let (finish, kind) = match self.finish_of(job, outcome, device, seconds) {
            Some(f) => f,
            // The result could not be stored: the lease expires and another attempt runs.
            None => return,
        };
        match self
            .runtime
            .block_on(self.store.finish(job.id, job.attempt, &finish))
        {
            Ok(true) => {
                self.metrics.job_finished(kind);
                self.metrics.attempts(job.attempt);
                if let Err(e) = self.runtime.block_on(self.store.drop_input(job.id)) {
                    tracing::warn!(job = %job.id, error = %e, "cannot delete the job's input blob");
                }
                tracing::info!(job = %job.id, status = ?kind, seconds, attempt = job.attempt, device = %device.name(), "job finished");
                let _ = self.done.send(job.id);
            }
            Ok(false) => {
                tracing::warn!(job = %job.id, attempt = job.attempt, "a later attempt holds the job: this result is discarded");
                self.metrics.stale_results(1);
                if let Finish::Succeeded { result_key, .. } = &finish {
                    let _ = self.runtime.block_on(self.store.blobs.delete(result_key));
                }
            }
            Err(e) => {
                tracing::error!(job = %job.id, error = %e, "cannot commit the outcome; the lease will expire and the job runs again");
            }
        }
    }

    /// What to commit for `outcome` (the result blob written first, under this attempt's key).
    fn finish_of(
        &self,
        job: &RunningJob,
        outcome: Outcome,
        device: &Device,
        seconds: f64,
    ) -> Option<(Finish, JobOutcome)> {
        Some(match outcome {
            Outcome::Succeeded { result, report } => {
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
                    .job_duration(job.spec.options.method.name(), &ran_on, seconds);
                self.metrics.points(report.points);
                let key = Blobs::result_key(job.id, job.attempt);
                let blobs = &self.store.blobs;
                let stored = match result {
                    Baked::Bytes(bytes) => {
                        let len = bytes.len() as u64;
                        let put = blobs.put(&key, Bytes::from(bytes));
                        self.runtime.block_on(put).map(|()| len)
                    }
                    // The spool (and the file in it) goes once the upload ends.
                    Baked::File {
                        spool: _spool,
                        path,
                    } => self.runtime.block_on(blobs.upload(&key, &path)),
                };
                let len = match stored {
                    Ok(len) => len,
                    Err(e) => {
                        tracing::error!(job = %job.id, error = %e, "cannot store the result; the lease will expire and the job runs again");
                        return None;
                    }
                };
                let report = serde_json::to_string(&report).unwrap_or_else(|_| "{}".into());
                (
                    Finish::Succeeded {
                        result_key: key,
                        result_len: len,
                        report,
                    },
                    JobOutcome::Succeeded,
                )
            }
            Outcome::Failed(e) => (
                Finish::Failed {
                    error: problem_json(&e),
                },
                JobOutcome::Failed,
            ),
            Outcome::Cancelled(why) => (
                Finish::Cancelled {
                    error: why.as_ref().map(problem_json),
                },
                JobOutcome::Cancelled,
            ),
        })
    }

    /// An attempt left the worker (done, or failed by a panic): free its slot.
    fn job_done(&self, job: &Arc<RunningJob>, seconds: Option<f64>) {
        let mut st = lock(&self.state);
        st.running.retain(|j| !Arc::ptr_eq(j, job));
        if let Some(s) = seconds {
            st.avg_seconds = 0.8 * st.avg_seconds + 0.2 * s;
        }
    }
}

/// Renews a running attempt's lease and publishes its progress, often enough that a cancel
/// from any API node reaches the bake within a second; marks the attempt lost when another
/// holds the job.
async fn heartbeat(store: JobStore, job: Arc<RunningJob>) {
    let every = (store.lease / 3).min(Duration::from_millis(300));
    loop {
        tokio::time::sleep(every).await;
        match store.heartbeat(job.id, job.attempt, job.progress()).await {
            Ok(Lease::Held { cancel }) => {
                if cancel {
                    job.request_cancel();
                }
            }
            Ok(Lease::Lost) => {
                job.mark_lost();
                return;
            }
            Err(e) => tracing::warn!(job = %job.id, error = %e, "heartbeat failed; retrying"),
        }
    }
}

/// The `reason` of a failed decode, when the bake failed there.
pub(super) fn decode_failure(e: &BakeError) -> Option<&'static str> {
    match e {
        BakeError::Decode(d) => Some(d.reason()),
        BakeError::Io(io) | BakeError::OutOfCore(plan::OutOfCoreError::Io(io)) => {
            Some(DecodeError::reason_of(io))
        }
        // The tiled bake's first pass refuses what the in-memory readers refuse (a NaN).
        BakeError::OutOfCore(plan::OutOfCoreError::Scene(_)) => Some("invalid"),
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
    job: Option<Arc<RunningJob>>,
    /// The running job's heartbeat: stopped first when the worker panics.
    heartbeat: Option<tokio::task::AbortHandle>,
}

impl Drop for WorkerGuard {
    fn drop(&mut self) {
        if let Some(h) = self.heartbeat.take() {
            h.abort();
        }
        if thread::panicking() {
            if let Some(job) = self.job.take() {
                tracing::error!(job = %job.id, slot = self.slot, "a worker panicked during the job; the job fails and the worker is replaced");
                self.inner.job_done(&job, None);
                let e = ApiError::Internal(
                    "the worker running this job failed (an internal error); the job was not \
                     completed and the worker has been replaced"
                        .into(),
                );
                let finish = Finish::Failed {
                    error: problem_json(&e),
                };
                if let Ok(true) = self.inner.runtime.block_on(self.inner.store.finish(
                    job.id,
                    job.attempt,
                    &finish,
                )) {
                    self.inner.metrics.job_finished(JobOutcome::Failed);
                    let _ = self
                        .inner
                        .runtime
                        .block_on(self.inner.store.drop_input(job.id));
                    let _ = self.inner.done.send(job.id);
                }
            }
            if !self.inner.stopping() {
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
        heartbeat: None,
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
    let accepts = accepted_choices(&spec.device);
    let name = format!("{}/{slot}", inner.config.node);
    tracing::debug!(slot, device = %spec.device.name(), threads = spec.threads, "worker up");
    while let Some(claim) = inner.next_claim(&name, &accepts) {
        inner.run_claim(claim, &pool, &spec.device, &mut guard);
    }
}

/// Waits (polling, from async code) until this node's workers hold no job or `timeout`
/// passes; true when idle.
pub async fn wait_idle(pool: &Pool, timeout: Duration) -> bool {
    let until = Instant::now() + timeout;
    loop {
        if pool.running_here() == 0 {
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
