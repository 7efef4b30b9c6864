//! PCA normals on the GPU: drives `shaders/normals.wgsl` over a grid built by
//! `shaders/grid.wgsl` ([`super::grid`]).
//!
//! The grid's cell size is the CPU's k-nearest grid's ([`spacing::knn_grid`]): a first guess
//! from the bounding box, corrected once from the occupied cells the device counted. Then one
//! invocation per point (in cell order) finds its `k - 1` nearest other points by the CPU's
//! ring search and writes the unit smallest eigenvector of their covariance, and the
//! neighbours' input indices for the orientation, which stays the CPU's minimum spanning tree
//! (src/normals/orient.rs): it is a sequential walk over the whole cloud.
//!
//! Results come back in input order. Outputs over `max_binding_bytes` run in chunks of points
//! (the grid itself must fit one binding per buffer, see [`super::grid`]).

use std::time::Instant;

use glam::Vec3;
use wgpu::util::DeviceExt;

use super::gpu_data::NormalsParams;
use super::grid::{build_on_device, upload_positions, DeviceGrid};
use super::{GpuContext, GpuError, GpuStats};
use crate::ao::AoError;
use crate::geometry::spacing;
use crate::index::grid::MAX_KNN_RINGS;
use crate::index::GridFrame;
use crate::progress::Observer;

/// Invocations per workgroup; `WORKGROUP` in shaders/normals.wgsl.
const WORKGROUP: u32 = 64;
/// Neighbour slots the kernel holds per point (`MAX_SLOTS` in shaders/normals.wgsl):
/// normals_k is at most 64.
pub const MAX_SLOTS: usize = 63;

/// The compiled kernel and its bind group layout, made once per [`GpuContext`].
pub struct NormalsPipeline {
    layout: wgpu::BindGroupLayout,
    pipeline: wgpu::ComputePipeline,
}

impl NormalsPipeline {
    pub(crate) fn new(ctx: &GpuContext) -> Result<NormalsPipeline, GpuError> {
        // Bindings 1..=7: sorted, cells, owners, counts, starts (read); normals, neighbours.
        let (layout, mut pipelines) = ctx.compute_pipeline_with(
            "normals.wgsl",
            include_str!("../../shaders/normals.wgsl"),
            &["pca_normals"],
            &[true, true, true, true, true, false, false],
        )?;
        let pipeline = pipelines
            .pop()
            .ok_or_else(|| GpuError::Internal("normals pipeline missing".into()))?;
        Ok(NormalsPipeline { layout, pipeline })
    }
}

/// Unoriented PCA normals and the k-nearest lists they came from, in input order.
#[derive(Debug, Clone, PartialEq)]
pub struct GpuPcaNormals {
    /// Unit normals, input order.
    pub normals: Vec<Vec3>,
    /// `k` slots per point: input indices of its nearest other points, nearest first (ties by
    /// input index); `u32::MAX` where the cloud has fewer points.
    pub neighbours: Vec<u32>,
    pub k: usize,
    /// Occupied cells of the grid the search used.
    pub cells: usize,
}

/// [`crate::normals::pca::pca_normals`] on the GPU: the normal of every point from its `k`
/// nearest neighbours (itself included), unoriented, in input order.
pub fn pca_normals(
    ctx: &GpuContext,
    points: &[Vec3],
    k: usize,
    observer: &dyn Observer,
) -> Result<(GpuPcaNormals, GpuStats), GpuError> {
    pca_normals_chunked(ctx, points, k, observer, ctx.max_binding_bytes())
}

/// [`pca_normals`] with outputs of at most `max_binding_bytes` per dispatch (tests use small
/// ones to check that chunks change nothing).
pub fn pca_normals_chunked(
    ctx: &GpuContext,
    points: &[Vec3],
    k: usize,
    observer: &dyn Observer,
    max_binding_bytes: u64,
) -> Result<(GpuPcaNormals, GpuStats), GpuError> {
    let slots = k.max(2) - 1;
    if slots > MAX_SLOTS {
        return Err(AoError::BadParameter(format!(
            "normals k must be at most {}, got {k}",
            MAX_SLOTS + 1
        ))
        .into());
    }
    let n = points.len();
    let mut stats = GpuStats::default();
    let positions = upload_positions(ctx, points, &mut stats)?;
    // The CPU's k-nearest grid (spacing::knn_grid): guess, build, correct once from the
    // occupancy.
    let grid = match spacing::knn_cell_guess(points) {
        None => build_on_device(ctx, &positions, n, GridFrame::new(points, 1.0)?, &mut stats)?,
        Some(cell) => {
            let first = build_on_device(
                ctx,
                &positions,
                n,
                GridFrame::new(points, cell)?,
                &mut stats,
            )?;
            match spacing::knn_cell_correction(cell, n, first.occupied as usize, k) {
                None => first,
                Some(corrected) => {
                    drop(first);
                    let frame = GridFrame::new(points, corrected)?;
                    build_on_device(ctx, &positions, n, frame, &mut stats)?
                }
            }
        }
    };
    drop(positions);
    if observer.cancelled() {
        return Err(AoError::Cancelled.into());
    }

    let per_point = (slots as u64 * 4).max(16);
    let chunk = (max_binding_bytes / per_point).clamp(1, n.max(1) as u64) as usize;
    let mut sorted_normals: Vec<Vec3> = Vec::with_capacity(n);
    let mut sorted_neighbours: Vec<u32> = Vec::with_capacity(n * slots);
    let mut base = 0;
    while base < n {
        if observer.cancelled() {
            return Err(AoError::Cancelled.into());
        }
        let count = chunk.min(n - base);
        let (normals, neighbours) = run_chunk(ctx, &grid, slots, base, count, &mut stats)?;
        sorted_normals.extend(normals);
        sorted_neighbours.extend(neighbours);
        base += count;
        stats.chunks += 1;
        observer.progress(base as f32 / n as f32);
    }

    // Cell order to input order.
    let t0 = Instant::now();
    let mut read = GpuStats::default();
    let order = read_order(ctx, &grid, &mut read)?;
    stats.kernel_seconds += read.kernel_seconds;
    stats.readback_seconds += read.readback_seconds;
    let mut normals = vec![Vec3::Z; n];
    let mut neighbours = vec![u32::MAX; n * slots];
    for (j, &i) in order.iter().enumerate() {
        let i = i as usize;
        if i >= n {
            return Err(GpuError::Readback(format!("input index {i} of {n} points")));
        }
        normals[i] = sorted_normals[j];
        neighbours[i * slots..(i + 1) * slots]
            .copy_from_slice(&sorted_neighbours[j * slots..(j + 1) * slots]);
    }
    stats.readback_seconds += t0.elapsed().as_secs_f64();
    Ok((
        GpuPcaNormals {
            normals,
            neighbours,
            k: slots,
            cells: grid.occupied as usize,
        },
        stats,
    ))
}

/// The input index of each point in the grid's cell order.
fn read_order(
    ctx: &GpuContext,
    grid: &DeviceGrid,
    stats: &mut GpuStats,
) -> Result<Vec<u32>, GpuError> {
    let bytes = ctx.read_buffers(&[(&grid.sorted, grid.points as u64 * 16)], stats)?;
    let sorted: Vec<[u32; 4]> = bytes
        .first()
        .map(|b| bytemuck::pod_collect_to_vec(b))
        .ok_or_else(|| GpuError::Readback("sorted points".into()))?;
    Ok(sorted.iter().map(|v| v[3]).collect())
}

/// Normals and neighbour lists of the `count` points from `base` in cell order.
fn run_chunk(
    ctx: &GpuContext,
    grid: &DeviceGrid,
    slots: usize,
    base: usize,
    count: usize,
    stats: &mut GpuStats,
) -> Result<(Vec<Vec3>, Vec<u32>), GpuError> {
    let pipeline = ctx.normals_pipeline()?;
    let device = ctx.device();
    let t0 = Instant::now();
    let (gx, gy) = ctx.workgroups_2d(count as u64, WORKGROUP)?;
    let frame = grid.frame;
    let params = NormalsParams {
        min: frame.min.to_array(),
        inv_cell: frame.inv_cell,
        dims: frame.dims.map(|d| d as u32),
        points: grid.points,
        cell: frame.cell,
        mask: grid.slots - 1,
        slots: slots as u32,
        groups_x: gx,
        base: base as u32,
        count: count as u32,
        max_rings: MAX_KNN_RINGS as u32,
        _pad: 0,
    };
    let normal_bytes = count as u64 * 16;
    let neighbour_bytes = (count * slots) as u64 * 4;
    let (normals, neighbours) = ctx.scoped(|| {
        let uniform = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("normals params"),
            contents: bytemuck::bytes_of(&params),
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let output = |label, bytes: u64| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: bytes.max(4),
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            })
        };
        let normals = output("normals", normal_bytes);
        let neighbours = output("neighbours", neighbour_bytes);
        let buffers = [
            &uniform,
            &grid.sorted,
            &grid.cells,
            &grid.owners,
            &grid.counts,
            &grid.starts,
            &normals,
            &neighbours,
        ];
        let bind_group = ctx.bind_group(&pipeline.layout, &buffers);
        let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("pca normals"),
        });
        {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: None,
                timestamp_writes: None,
            });
            pass.set_pipeline(&pipeline.pipeline);
            pass.set_bind_group(0, &bind_group, &[]);
            pass.dispatch_workgroups(gx, gy, 1);
        }
        ctx.queue().submit([encoder.finish()]);
        Ok((normals, neighbours))
    })?;
    stats.upload_seconds += t0.elapsed().as_secs_f64();
    let bytes = ctx.read_buffers(
        &[(&normals, normal_bytes), (&neighbours, neighbour_bytes)],
        stats,
    )?;
    let [normal_bytes, neighbour_bytes] = bytes.as_slice() else {
        return Err(GpuError::Readback("normals buffers".into()));
    };
    let normals: Vec<[f32; 4]> = bytemuck::pod_collect_to_vec(normal_bytes);
    Ok((
        normals
            .iter()
            .map(|v| Vec3::new(v[0], v[1], v[2]))
            .collect(),
        bytemuck::pod_collect_to_vec(neighbour_bytes),
    ))
}
