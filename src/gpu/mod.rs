//! The wgpu compute path (SPEC section 3): estimators as WGSL compute shaders (`shaders/`),
//! with results equal to the CPU path within a stated tolerance (docs/gpu.md).
//!
//! One [`GpuContext`] (adapter, device, queue, compiled pipelines) lives for the whole process
//! and is shared by every job ([`GpuContext::shared`]): opening a Vulkan device and compiling
//! shaders costs far more than a small bake. A job that fails on the GPU (device lost, out of
//! memory, a validation error) never fails the bake: the plan runs it again on the CPU and says
//! so in the report.

mod dispatch;
pub mod gpu_data;
pub mod grid;
pub mod horizon;
pub mod normals;
pub mod paper;
pub mod probe;
pub mod raycast;
mod shader;

pub use shader::{shader_source, Kernel};

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use crate::ao::AoError;

/// Why a GPU job failed. The variants that come from wgpu keep wgpu's error as their source
/// (with its own chain: the wgpu-core error under a validation error, say); their message
/// repeats its text, as most of our errors do, so that the message alone (a report's note)
/// says what happened. `Clone`: a context remembers a failed pipeline or adapter and hands the
/// same error to every later job.
#[derive(Debug, Clone, thiserror::Error)]
pub enum GpuError {
    #[error("no GPU adapter: {0}")]
    NoAdapter(#[source] Cause),
    #[error("the GPU device could not be opened: {0}")]
    Device(#[source] wgpu::RequestDeviceError),
    #[error("the GPU device was lost: {0}")]
    Lost(#[source] Cause),
    #[error("the GPU ran out of memory: {0}")]
    OutOfMemory(#[source] Arc<wgpu::Error>),
    #[error("GPU validation error: {0}")]
    Validation(#[source] Arc<wgpu::Error>),
    #[error("GPU internal error: {0}")]
    Internal(#[source] Cause),
    #[error("reading results back from the GPU failed: {0}")]
    Readback(#[source] Cause),
    #[error("the job does not fit the GPU's buffers: {0}")]
    TooLarge(String),
    #[error("not supported on the GPU yet: {0}")]
    Unsupported(String),
    /// The estimator's own errors (bad parameters, cancelled): the same on the CPU, so the
    /// plan passes them on instead of falling back.
    #[error(transparent)]
    Ao(#[from] AoError),
    /// A grid the input cannot have (empty, non-finite): the same on the CPU.
    #[error(transparent)]
    Grid(#[from] crate::index::GridError),
}

/// What a [`GpuError`] comes from: the wgpu error, where wgpu reported one (transparent: the
/// same message, and wgpu's own source under it), else what aobake found (no adapter of that
/// index, a device lost before the job, a readback of the wrong length).
#[derive(Debug, Clone, thiserror::Error)]
pub enum Cause {
    /// Caught by an error scope ([`GpuContext::scoped`]).
    #[error(transparent)]
    Scope(Arc<wgpu::Error>),
    #[error(transparent)]
    RequestAdapter(#[from] wgpu::RequestAdapterError),
    #[error(transparent)]
    Poll(Arc<wgpu::PollError>),
    #[error(transparent)]
    Map(#[from] wgpu::BufferAsyncError),
    #[error(transparent)]
    MapRange(#[from] wgpu::MapRangeError),
    /// Not from wgpu.
    #[error("{0}")]
    Aobake(String),
}

impl From<String> for Cause {
    fn from(s: String) -> Cause {
        Cause::Aobake(s)
    }
}

impl From<&str> for Cause {
    fn from(s: &str) -> Cause {
        Cause::Aobake(s.to_string())
    }
}

impl From<wgpu::PollError> for Cause {
    fn from(e: wgpu::PollError) -> Cause {
        Cause::Poll(Arc::new(e))
    }
}

/// The process's GPU: adapter, device and queue, and the pipelines compiled for it.
pub struct GpuContext {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    /// Set by the device-lost callback: the context is then dropped and a new one opened.
    lost: Arc<AtomicBool>,
    /// The pipelines, each compiled on first use.
    pipelines: shader::Pipelines,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.info.name)
            .field("backend", &self.info.backend)
            .field("device_type", &self.info.device_type)
            .finish()
    }
}

/// The shared context, or why there is none. A missing adapter is remembered (probing the
/// Vulkan loader again for every job would cost each job that much); a lost device is not.
static SHARED: Mutex<Option<Result<Arc<GpuContext>, GpuError>>> = Mutex::new(None);

/// The contexts of adapters opened by index ([`GpuContext::for_adapter`]).
static BY_ADAPTER: Mutex<BTreeMap<usize, Arc<GpuContext>>> = Mutex::new(BTreeMap::new());

/// The backends wgpu may use: all it was built with (Vulkan), or what `WGPU_BACKEND` names.
fn backends() -> wgpu::Backends {
    wgpu::Backends::all().with_env()
}

fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = backends();
    // No validation layers by default (they are for debugging wgpu, and slow);
    // WGPU_VALIDATION=1 and friends still switch them on.
    desc.flags = wgpu::InstanceFlags::empty().with_env();
    wgpu::Instance::new(desc)
}

/// One adapter found on this machine, as the service lists it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AdapterSummary {
    /// Its place in wgpu's enumeration, for [`GpuContext::for_adapter`].
    pub index: usize,
    pub name: String,
    /// "vulkan", ...
    pub backend: &'static str,
    /// "discrete", "integrated", "virtual", "cpu" (a software rasteriser) or "other".
    pub device_type: &'static str,
    /// A real GPU, not a software adapter running on the CPU cores.
    pub hardware: bool,
}

/// Every adapter wgpu finds, in its enumeration order.
pub fn adapters() -> Vec<AdapterSummary> {
    pollster::block_on(instance().enumerate_adapters(backends()))
        .iter()
        .enumerate()
        .map(|(index, a)| {
            let info = a.get_info();
            AdapterSummary {
                index,
                backend: info.backend.to_str(),
                device_type: device_type_name(info.device_type),
                hardware: is_hardware(info.device_type),
                name: info.name,
            }
        })
        .collect()
}

fn device_type_name(t: wgpu::DeviceType) -> &'static str {
    match t {
        wgpu::DeviceType::DiscreteGpu => "discrete",
        wgpu::DeviceType::IntegratedGpu => "integrated",
        wgpu::DeviceType::VirtualGpu => "virtual",
        wgpu::DeviceType::Cpu => "cpu",
        wgpu::DeviceType::Other => "other",
    }
}

/// Whether `t` is a hardware GPU, not a software rasteriser on the CPU (lavapipe, SwiftShader,
/// WARP report `DeviceType::Cpu`).
fn is_hardware(t: wgpu::DeviceType) -> bool {
    matches!(
        t,
        wgpu::DeviceType::DiscreteGpu
            | wgpu::DeviceType::IntegratedGpu
            | wgpu::DeviceType::VirtualGpu
    )
}

/// The preferred adapter: a high-performance one where there is a choice.
fn request_preferred() -> Result<wgpu::Adapter, GpuError> {
    pollster::block_on(instance().request_adapter(&wgpu::RequestAdapterOptions {
        power_preference: wgpu::PowerPreference::HighPerformance,
        force_fallback_adapter: false,
        compatible_surface: None,
        apply_limit_buckets: false,
    }))
    .map_err(|e| GpuError::NoAdapter(e.into()))
}

/// What the preferred adapter is, without a device opened on it ([`probe::answer`]).
fn preferred_adapter() -> Option<wgpu::AdapterInfo> {
    request_preferred().ok().map(|a| a.get_info())
}

impl GpuContext {
    /// Opens the preferred adapter (a high-performance one where there is a choice; Vulkan, or
    /// what `WGPU_BACKEND` names) and a device with the adapter's buffer-size limits.
    pub fn new() -> Result<GpuContext, GpuError> {
        GpuContext::open(request_preferred()?)
    }

    /// Opens a device on `adapter`, with the adapter's buffer-size limits.
    fn open(adapter: wgpu::Adapter) -> Result<GpuContext, GpuError> {
        let info = adapter.get_info();
        let supported = adapter.limits();
        // The defaults clamped to the adapter, then the adapter's own buffer sizes: the defaults
        // (128 MiB bindings, 256 MiB buffers) would chunk large clouds for nothing.
        let required_limits = wgpu::Limits {
            max_storage_buffer_binding_size: supported.max_storage_buffer_binding_size,
            max_buffer_size: supported.max_buffer_size,
            ..wgpu::Limits::default().or_worse_values_from(&supported)
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("aobake"),
            required_features: wgpu::Features::empty(),
            required_limits,
            ..Default::default()
        }))
        .map_err(GpuError::Device)?;
        let lost = Arc::new(AtomicBool::new(false));
        let flag = lost.clone();
        device.set_device_lost_callback(move |reason, message| {
            flag.store(true, Ordering::SeqCst);
            tracing::warn!(?reason, message, "GPU device lost");
        });
        // wgpu's default handler panics on an error no scope caught; a bake must not.
        device.on_uncaptured_error(Arc::new(|e: wgpu::Error| {
            tracing::error!(error = %e, "uncaptured GPU error");
        }));
        tracing::info!(adapter = info.name, backend = %info.backend, device_type = ?info.device_type, "GPU context opened");
        Ok(GpuContext {
            device,
            queue,
            info,
            lost,
            pipelines: shader::Pipelines::new(),
        })
    }

    /// The context of adapter `index` of [`adapters`], opened on first use and again after a
    /// device loss: a service worker bound to one GPU of several uses it.
    pub fn for_adapter(index: usize) -> Result<Arc<GpuContext>, GpuError> {
        let mut slots = BY_ADAPTER
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(ctx) = slots.get(&index).filter(|c| !c.is_lost()) {
            return Ok(ctx.clone());
        }
        let adapter = pollster::block_on(instance().enumerate_adapters(backends()))
            .into_iter()
            .nth(index)
            .ok_or_else(|| GpuError::NoAdapter(format!("no adapter number {index}").into()))?;
        let ctx = Arc::new(GpuContext::open(adapter)?);
        slots.insert(index, ctx.clone());
        Ok(ctx)
    }

    /// The process-wide context, opened on first use and again after a device loss.
    pub fn shared() -> Result<Arc<GpuContext>, GpuError> {
        let mut slot = SHARED
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        match slot.as_ref() {
            Some(Ok(ctx)) if !ctx.is_lost() => return Ok(ctx.clone()),
            Some(Err(e)) if matches!(e, GpuError::NoAdapter(_)) => return Err(e.clone()),
            _ => {}
        }
        let opened = GpuContext::new().map(Arc::new);
        *slot = Some(opened.clone());
        opened
    }

    pub fn adapter_name(&self) -> &str {
        &self.info.name
    }

    /// The backend's name ("vulkan", ...).
    pub fn backend(&self) -> &'static str {
        self.info.backend.to_str()
    }

    /// Whether the adapter is a hardware GPU, not a software rasteriser on the CPU (lavapipe,
    /// SwiftShader, WARP report `DeviceType::Cpu`).
    pub fn is_hardware(&self) -> bool {
        is_hardware(self.info.device_type)
    }

    /// The report's `device`: `gpu: ADAPTER (BACKEND)`.
    pub fn describe(&self) -> String {
        format!("gpu: {} ({})", self.info.name, self.backend())
    }

    /// Destroys the device and what it holds; the context then counts as lost (a service
    /// shutting a worker down, or a test of the loss path).
    pub fn destroy(&self) {
        self.device.destroy();
        self.lost.store(true, Ordering::SeqCst);
    }

    pub fn is_lost(&self) -> bool {
        self.lost.load(Ordering::SeqCst)
    }

    /// Largest storage buffer one binding may hold, in bytes.
    pub fn max_binding_bytes(&self) -> u64 {
        let limits = self.device.limits();
        limits
            .max_buffer_size
            .min(limits.max_storage_buffer_binding_size)
    }

    /// Most workgroups along one dimension of a dispatch.
    pub(crate) fn max_workgroups_per_dimension(&self) -> u32 {
        self.device.limits().max_compute_workgroups_per_dimension
    }

    /// The pipeline of `kernel`, compiled on first use.
    pub(crate) fn pipeline(&self, kernel: Kernel) -> Result<&shader::Pipeline, GpuError> {
        self.pipelines.get(self, kernel)
    }

    pub(crate) fn device(&self) -> &wgpu::Device {
        &self.device
    }

    pub(crate) fn queue(&self) -> &wgpu::Queue {
        &self.queue
    }

    /// The 2-D workgroup grid `(x, y)` covering `invocations` in workgroups of `workgroup`,
    /// each dimension under the device's limit.
    pub(crate) fn workgroups_2d(
        &self,
        invocations: u64,
        workgroup: u32,
    ) -> Result<(u32, u32), GpuError> {
        let groups = invocations.div_ceil(workgroup as u64).max(1);
        let limit = self.max_workgroups_per_dimension().max(1) as u64;
        let x = groups.min(limit);
        let y = groups.div_ceil(x);
        if y > limit {
            return Err(GpuError::TooLarge(format!(
                "{invocations} invocations exceed a {limit} x {limit} grid of workgroups"
            )));
        }
        Ok((x as u32, y as u32))
    }

    /// Copies each `(buffer, bytes)` into a mappable buffer and reads them all back with one
    /// submit and one wait.
    pub(crate) fn read_buffers(
        &self,
        buffers: &[(&wgpu::Buffer, u64)],
        stats: &mut GpuStats,
    ) -> Result<Vec<Vec<u8>>, GpuError> {
        let t0 = std::time::Instant::now();
        let staging = self.scoped(|| {
            let mut encoder = self
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
            let staging = self.copy_to_staging(&mut encoder, buffers.iter().copied());
            self.queue.submit([encoder.finish()]);
            Ok(staging)
        })?;
        stats.kernel_seconds += t0.elapsed().as_secs_f64();
        self.read_staging(&staging, stats)
    }

    /// Records copies of each `(buffer, bytes)` into a new mappable buffer, for
    /// [`GpuContext::read_staging`] once `encoder` is submitted.
    pub(crate) fn copy_to_staging<'a>(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        buffers: impl IntoIterator<Item = (&'a wgpu::Buffer, u64)>,
    ) -> Vec<(wgpu::Buffer, u64)> {
        buffers
            .into_iter()
            .map(|(buffer, bytes)| {
                let size = bytes.max(4).next_multiple_of(4);
                let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("readback"),
                    size,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                encoder.copy_buffer_to_buffer(buffer, 0, &staging, 0, size);
                (staging, bytes)
            })
            .collect()
    }

    /// Maps the submitted `(staging, bytes)` buffers, waits for the queue (kernel time) and
    /// copies their first `bytes` out (readback time).
    pub(crate) fn read_staging(
        &self,
        staging: &[(wgpu::Buffer, u64)],
        stats: &mut GpuStats,
    ) -> Result<Vec<Vec<u8>>, GpuError> {
        let t0 = std::time::Instant::now();
        let (tx, rx) = std::sync::mpsc::channel();
        for (s, _) in staging {
            let tx = tx.clone();
            s.map_async(wgpu::MapMode::Read, .., move |r| {
                // The receiver waits below; if it is gone the job has already failed.
                let _ = tx.send(r);
            });
        }
        drop(tx);
        self.wait()?;
        for _ in staging {
            rx.recv()
                .map_err(|_| GpuError::Readback("a map callback never ran".into()))?
                .map_err(|e| self.readback_failure(e))?;
        }
        stats.kernel_seconds += t0.elapsed().as_secs_f64();
        let t1 = std::time::Instant::now();
        let mut out = Vec::with_capacity(staging.len());
        for (s, bytes) in staging {
            let bytes = *bytes;
            let view = s
                .get_mapped_range(..bytes.max(4).next_multiple_of(4))
                .map_err(|e| GpuError::Readback(e.into()))?;
            out.push(view[..bytes as usize].to_vec());
            drop(view);
            s.unmap();
        }
        stats.readback_seconds += t1.elapsed().as_secs_f64();
        Ok(out)
    }

    /// Runs `f` inside out-of-memory, validation and internal error scopes, so that what the
    /// device rejects comes back as an error instead of reaching the uncaptured handler.
    pub(crate) fn scoped<T>(&self, f: impl FnOnce() -> Result<T, GpuError>) -> Result<T, GpuError> {
        if self.is_lost() {
            return Err(GpuError::Lost("lost before the job started".into()));
        }
        let internal = self.device.push_error_scope(wgpu::ErrorFilter::Internal);
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let out = f();
        let errors = [
            pollster::block_on(validation.pop()),
            pollster::block_on(oom.pop()),
            pollster::block_on(internal.pop()),
        ];
        if self.is_lost() {
            return Err(GpuError::Lost("lost during the job".into()));
        }
        match errors.into_iter().flatten().next() {
            Some(e @ wgpu::Error::OutOfMemory { .. }) => Err(GpuError::OutOfMemory(Arc::new(e))),
            Some(e @ wgpu::Error::Validation { .. }) => Err(GpuError::Validation(Arc::new(e))),
            Some(e @ wgpu::Error::Internal { .. }) => {
                Err(GpuError::Internal(Cause::Scope(Arc::new(e))))
            }
            None => out,
        }
    }

    /// A bind group of `buffers` at bindings 0, 1, ... of `layout`.
    pub(crate) fn bind_group(
        &self,
        layout: &wgpu::BindGroupLayout,
        buffers: &[&wgpu::Buffer],
    ) -> wgpu::BindGroup {
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .enumerate()
            .map(|(b, buf)| wgpu::BindGroupEntry {
                binding: b as u32,
                resource: buf.as_entire_binding(),
            })
            .collect();
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout,
            entries: &entries,
        })
    }

    /// A failed map of a readback buffer: a lost device says so, anything else is a readback
    /// error.
    fn readback_failure(&self, e: wgpu::BufferAsyncError) -> GpuError {
        if self.is_lost() {
            GpuError::Lost(e.into())
        } else {
            GpuError::Readback(e.into())
        }
    }

    /// Blocks until the queue's work is done.
    pub(crate) fn wait(&self) -> Result<(), GpuError> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| {
                if self.is_lost() {
                    GpuError::Lost(e.into())
                } else {
                    GpuError::Internal(e.into())
                }
            })
    }
}

/// What a GPU run measured, for the report.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GpuStats {
    pub chunks: usize,
    /// Building the chunks' arrays on the CPU and creating the buffers with them.
    pub upload_seconds: f64,
    /// From submit to the results mapped (the kernels run here).
    pub kernel_seconds: f64,
    /// Copying the results out of the mapped buffers, and back into input order.
    pub readback_seconds: f64,
}

impl GpuStats {
    /// Upload, kernel and readback seconds together.
    pub(crate) fn seconds(&self) -> f64 {
        self.upload_seconds + self.kernel_seconds + self.readback_seconds
    }
}

/// Which GPU a bake may use. Not a user option: the CLI uses the process's preferred adapter,
/// and the service pins each worker to its own (a CPU worker to none), so a job that asked for
/// `auto` on a CPU worker never takes a GPU from under its worker.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum GpuAccess {
    /// The process's preferred adapter ([`GpuContext::shared`]).
    #[default]
    Preferred,
    /// Adapter `index` of [`adapters`] ([`GpuContext::for_adapter`]).
    Adapter(usize),
    /// No GPU: everything on the CPU.
    None,
}

impl GpuAccess {
    /// The context of the adapter this access names.
    pub fn context(self) -> Result<Arc<GpuContext>, GpuError> {
        match self {
            GpuAccess::Preferred => GpuContext::shared(),
            GpuAccess::Adapter(index) => GpuContext::for_adapter(index),
            GpuAccess::None => Err(GpuError::NoAdapter("this worker has no GPU".into())),
        }
    }
}

#[cfg(test)]
mod tests {
    use std::error::Error as _;

    use super::*;

    #[test]
    fn errors_from_wgpu_keep_it_as_their_source() {
        let wgpu_error = wgpu::Error::Validation {
            source: Box::new(std::fmt::Error),
            description: "Buffer is too small".into(),
        };
        let e = GpuError::Validation(Arc::new(wgpu_error));
        assert_eq!(e.to_string(), "GPU validation error: Buffer is too small");
        let source = e.source().expect("a source");
        assert!(source.downcast_ref::<Arc<wgpu::Error>>().is_some());
        // wgpu's own chain goes on under it.
        assert!(source.source().is_some_and(|s| s.is::<std::fmt::Error>()));

        let e = GpuError::Readback(Cause::Map(wgpu::BufferAsyncError));
        let source = e.source().expect("a source");
        assert!(matches!(
            source.downcast_ref::<Cause>(),
            Some(Cause::Map(wgpu::BufferAsyncError))
        ));
        assert_eq!(
            e.to_string(),
            format!(
                "reading results back from the GPU failed: {}",
                wgpu::BufferAsyncError
            )
        );
        // Still Clone, for the errors a context keeps (a pipeline that failed to compile).
        assert_eq!(e.clone().to_string(), e.to_string());
    }
}
