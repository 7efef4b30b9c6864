//! The skeleton every GPU driver runs, written once.
//!
//! A driver (paper, horizon, raycast, normals) states only what is its own, as a
//! [`ChunkedKernel`]: its shader, how its job splits into chunks whose buffers fit one binding
//! each, how one chunk's inputs are built and dispatched, and how the chunks' results go back
//! to input order. [`run`] does the rest, in this order:
//!
//! 1. the driver's setup (host-side: the arrays every chunk shares), timed as upload;
//! 2. the chunks, planned within the smaller of the caller's and the device's binding limit;
//!    none is the empty job, which compiles and dispatches nothing;
//! 3. the pipeline, compiled on the context's first use of the kernel;
//! 4. per chunk: a cancel check ([`Observer::cancelled`]), the driver's dispatch through a
//!    [`Dispatcher`] (buffers, one submit, readback), then [`Observer::progress`];
//! 5. the driver's `finish` (scatter to input order), timed as readback.
//!
//! [`GpuStats`] is kept here: chunks, and upload (building a chunk's arrays and buffers, up to
//! the submit), kernel (submit to results mapped) and readback (copying them out) seconds.

use std::time::Instant;

use super::shader::{Kernel, Pipeline};
use super::{Cause, GpuContext, GpuError, GpuStats};
use crate::ao::AoError;
use crate::progress::Observer;

/// A kernel's params struct (its uniform at binding 0, src/gpu/gpu_data.rs). Every kernel
/// indexes a 2-D grid of workgroups (`invocation_index` of shaders/common.wgsl), whose width
/// the dispatch writes in.
pub(crate) trait Params: bytemuck::Pod {
    fn set_groups_x(&mut self, groups_x: u32);
}

/// A storage binding of one dispatch; a dispatch's bindings follow its params, in the
/// kernel's binding order.
pub(crate) enum Binding<'a> {
    /// Host data, uploaded for this dispatch.
    Upload(&'a [u8]),
    /// A buffer already on the device (the normals kernel reads the grid the device built).
    Resident(&'a wgpu::Buffer),
    /// An output of this many bytes, read back after the dispatch.
    Output(u64),
}

/// What a driver states about its kernel; [`run`] does the rest.
pub(crate) trait ChunkedKernel {
    /// The shader it dispatches.
    const KERNEL: Kernel;
    /// One dispatch's share of the job (a range of points, or of cells with their window).
    type Chunk;
    /// What one chunk's outputs decode to.
    type Part;
    /// The job's result.
    type Output;

    /// The chunks, in order, each with every buffer within `max_binding_bytes`; none when the
    /// job is empty.
    fn chunks(&self, max_binding_bytes: u64) -> Result<Vec<Self::Chunk>, GpuError>;

    /// Builds one chunk's inputs and dispatches them ([`Dispatcher::dispatch`]).
    fn dispatch(
        &self,
        chunk: &Self::Chunk,
        gpu: &mut Dispatcher<'_>,
    ) -> Result<Self::Part, GpuError>;

    /// The job's result from its parts, in chunk order (typically: back to input order,
    /// [`to_input_order`]). May read more from the device, through `ctx` and `stats`.
    fn finish(
        self,
        parts: Vec<Self::Part>,
        ctx: &GpuContext,
        stats: &mut GpuStats,
    ) -> Result<Self::Output, GpuError>;
}

/// Runs the job that `setup` prepares on `ctx`, in chunks of at most `max_binding_bytes` per
/// buffer (and the device's own limit). `stats` holds what ran before (the normals' grid
/// build); setup time it does not account for itself counts as upload.
pub(crate) fn run<K: ChunkedKernel>(
    ctx: &GpuContext,
    observer: &dyn Observer,
    max_binding_bytes: u64,
    mut stats: GpuStats,
    setup: impl FnOnce(&mut GpuStats) -> Result<K, GpuError>,
) -> Result<(K::Output, GpuStats), GpuError> {
    let t0 = Instant::now();
    let before = stats.seconds();
    let job = setup(&mut stats)?;
    let chunks = job.chunks(max_binding_bytes.min(ctx.max_binding_bytes()))?;
    stats.upload_seconds += t0.elapsed().as_secs_f64() - (stats.seconds() - before);
    stats.chunks += chunks.len();

    let mut parts = Vec::with_capacity(chunks.len());
    if !chunks.is_empty() {
        let pipeline = ctx.pipeline(K::KERNEL)?;
        for (done, chunk) in chunks.iter().enumerate() {
            if observer.cancelled() {
                return Err(AoError::Cancelled.into());
            }
            let mut gpu = Dispatcher {
                ctx,
                pipeline,
                stats: &mut stats,
                started: Instant::now(),
            };
            parts.push(job.dispatch(chunk, &mut gpu)?);
            observer.progress((done + 1) as f32 / chunks.len() as f32);
        }
    }

    let t1 = Instant::now();
    let before = stats.seconds();
    let out = job.finish(parts, ctx, &mut stats)?;
    stats.readback_seconds += t1.elapsed().as_secs_f64() - (stats.seconds() - before);
    Ok((out, stats))
}

/// Values in a grid's (sorted) order put back in input order, `stride` per point: `order[j]`
/// is the input index of sorted point `j`. An index out of range (read back from a device)
/// is a readback error.
pub(crate) fn to_input_order<T: Copy>(
    order: &[u32],
    sorted: &[T],
    stride: usize,
    fill: T,
) -> Result<Vec<T>, GpuError> {
    let n = order.len();
    if sorted.len() != n * stride {
        return Err(GpuError::Readback(Cause::from(format!(
            "{} values for {n} points of {stride}",
            sorted.len()
        ))));
    }
    let mut out = vec![fill; n * stride];
    for (values, &i) in sorted.chunks_exact(stride.max(1)).zip(order) {
        let i = i as usize;
        let slot = out
            .get_mut(i * stride..(i + 1) * stride)
            .ok_or_else(|| GpuError::Readback(format!("input index {i} of {n} points").into()))?;
        slot.copy_from_slice(values);
    }
    Ok(out)
}

/// One chunk's use of the GPU, handed to [`ChunkedKernel::dispatch`]. The time from its
/// creation (the driver building the chunk's arrays) to the submit counts as upload.
pub(crate) struct Dispatcher<'a> {
    ctx: &'a GpuContext,
    pipeline: &'a Pipeline,
    stats: &'a mut GpuStats,
    started: Instant,
}

impl Dispatcher<'_> {
    /// Runs entry point `entry` over `invocations` with `params` and `bindings`, and returns
    /// what each [`Binding::Output`] holds, in order.
    pub(crate) fn dispatch<P: Params>(
        &mut self,
        entry: &str,
        params: P,
        invocations: u32,
        bindings: &[Binding<'_>],
    ) -> Result<Outputs, GpuError> {
        use wgpu::util::DeviceExt;
        let ctx = self.ctx;
        let device = ctx.device();
        let staging = ctx.scoped(|| {
            // Uploads and outputs are this dispatch's; resident buffers are the caller's.
            let owned: Vec<Option<wgpu::Buffer>> = bindings
                .iter()
                .map(|b| match *b {
                    Binding::Upload(contents) => Some(device.create_buffer_init(
                        &wgpu::util::BufferInitDescriptor {
                            label: None,
                            contents,
                            usage: wgpu::BufferUsages::STORAGE,
                        },
                    )),
                    // A zero-sized binding is invalid: outputs hold at least one word.
                    Binding::Output(bytes) => Some(device.create_buffer(&wgpu::BufferDescriptor {
                        label: Some("output"),
                        size: bytes.max(4),
                        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
                        mapped_at_creation: false,
                    })),
                    Binding::Resident(_) => None,
                })
                .collect();
            let storage: Vec<&wgpu::Buffer> = bindings
                .iter()
                .zip(&owned)
                .filter_map(|(b, own)| match b {
                    Binding::Resident(buffer) => Some(*buffer),
                    _ => own.as_ref(),
                })
                .collect();
            let mut encoder =
                device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
            self.pipeline.encode(
                ctx,
                &mut encoder,
                entry,
                params,
                invocations as u64,
                &storage,
            )?;
            let outputs = bindings.iter().zip(&owned).filter_map(|(b, own)| match b {
                Binding::Output(bytes) => own.as_ref().map(|o| (o, *bytes)),
                _ => None,
            });
            let staging = ctx.copy_to_staging(&mut encoder, outputs);
            ctx.queue().submit([encoder.finish()]);
            Ok(staging)
        })?;
        self.stats.upload_seconds += self.started.elapsed().as_secs_f64();
        let out = ctx.read_staging(&staging, self.stats);
        // A second dispatch of the same chunk times its own upload.
        self.started = Instant::now();
        Ok(Outputs(out?.into_iter()))
    }
}

/// The outputs of one dispatch, taken in binding order.
pub(crate) struct Outputs(std::vec::IntoIter<Vec<u8>>);

impl Outputs {
    /// The next output, as `T`s (copied out rather than cast in place: the mapping's
    /// alignment is the driver's).
    pub(crate) fn take<T: bytemuck::Pod>(&mut self) -> Result<Vec<T>, GpuError> {
        self.0
            .next()
            .map(|bytes| bytemuck::pod_collect_to_vec(&bytes))
            .ok_or_else(|| GpuError::Internal("more outputs taken than bound".into()))
    }
}

impl Pipeline {
    /// Records one pass of entry point `entry` over `invocations` into `encoder`: `params`
    /// (with the grid's width written in) at binding 0, `storage` at bindings 1, 2, ...
    pub(crate) fn encode<P: Params>(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        entry: &str,
        mut params: P,
        invocations: u64,
        storage: &[&wgpu::Buffer],
    ) -> Result<(), GpuError> {
        use wgpu::util::DeviceExt;
        let pipeline = self.entry(entry)?;
        let (groups_x, groups_y) = ctx.workgroups_2d(invocations, self.kernel.workgroup())?;
        params.set_groups_x(groups_x);
        let uniform = ctx
            .device()
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("params"),
                contents: bytemuck::bytes_of(&params),
                usage: wgpu::BufferUsages::UNIFORM,
            });
        let mut buffers = vec![&uniform];
        buffers.extend_from_slice(storage);
        let bind_group = ctx.bind_group(&self.layout, &buffers);
        // One pass per dispatch: passes are ordered, and each sees the previous one's writes.
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: None,
            timestamp_writes: None,
        });
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        pass.dispatch_workgroups(groups_x, groups_y, 1);
        Ok(())
    }
}
