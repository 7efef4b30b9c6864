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

use std::ops::Range;

use glam::Vec3;

use super::dispatch::{self, Binding, ChunkedKernel, Dispatcher};
use super::gpu_data::NormalsParams;
use super::grid::{build_on_device, upload_positions, DeviceGrid};
use super::{GpuContext, GpuError, GpuStats, Kernel};
use crate::ao::AoError;
use crate::index::grid::MAX_KNN_RINGS;
use crate::index::spacing;
use crate::index::GridFrame;
use crate::progress::Observer;

/// Neighbour slots the kernel holds per point (`MAX_SLOTS` in shaders/normals.wgsl):
/// normals_k is at most 64.
pub const MAX_SLOTS: usize = 63;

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
    let (out, stats) = dispatch::run(
        ctx,
        observer,
        max_binding_bytes,
        GpuStats::default(),
        |stats| {
            Ok(NormalsJob {
                grid: knn_grid_on_device(ctx, points, k, stats)?,
                slots,
            })
        },
    )?;
    Ok((out, stats))
}

/// The CPU's k-nearest grid (spacing::knn_grid) built on the device: guess, build, correct
/// once from the occupancy.
fn knn_grid_on_device(
    ctx: &GpuContext,
    points: &[Vec3],
    k: usize,
    stats: &mut GpuStats,
) -> Result<DeviceGrid, GpuError> {
    let n = points.len();
    let positions = upload_positions(ctx, points, stats)?;
    let frame = match spacing::knn_cell_guess(points) {
        None => GridFrame::new(points, 1.0)?,
        Some(cell) => {
            let first = build_on_device(ctx, &positions, n, GridFrame::new(points, cell)?, stats)?;
            match spacing::knn_cell_correction(cell, n, first.occupied as usize, k) {
                None => return Ok(first),
                Some(corrected) => GridFrame::new(points, corrected)?,
            }
        }
    };
    build_on_device(ctx, &positions, n, frame, stats)
}

/// One job: the grid on the device, and the neighbour slots per point.
struct NormalsJob {
    grid: DeviceGrid,
    slots: usize,
}

impl ChunkedKernel for NormalsJob {
    const KERNEL: Kernel = Kernel::Normals;
    /// Points in the grid's cell order.
    type Chunk = Range<usize>;
    /// Their normals and `slots` neighbours each.
    type Part = (Vec<Vec3>, Vec<u32>);
    type Output = GpuPcaNormals;

    /// Every point reads the whole grid: only the outputs are chunked.
    fn chunks(&self, max_binding_bytes: u64) -> Result<Vec<Range<usize>>, GpuError> {
        let n = self.grid.points as usize;
        let per_point = (self.slots as u64 * 4).max(16);
        let per_chunk = (max_binding_bytes / per_point).clamp(1, n.max(1) as u64) as usize;
        Ok((0..n.div_ceil(per_chunk))
            .map(|c| c * per_chunk..((c + 1) * per_chunk).min(n))
            .collect())
    }

    fn dispatch(
        &self,
        range: &Range<usize>,
        gpu: &mut Dispatcher<'_>,
    ) -> Result<Self::Part, GpuError> {
        let (grid, slots) = (&self.grid, self.slots);
        let frame = grid.frame;
        let params = NormalsParams {
            min: frame.min.to_array(),
            inv_cell: frame.inv_cell,
            dims: frame.dims.map(|d| d as u32),
            points: grid.points,
            cell: frame.cell,
            mask: grid.slots - 1,
            slots: slots as u32,
            groups_x: 0,
            base: range.start as u32,
            count: range.len() as u32,
            max_rings: MAX_KNN_RINGS as u32,
            _pad: 0,
        };
        let mut out = gpu.dispatch(
            "pca_normals",
            params,
            range.len() as u32,
            &[
                Binding::Resident(&grid.sorted),
                Binding::Resident(&grid.cells),
                Binding::Resident(&grid.owners),
                Binding::Resident(&grid.counts),
                Binding::Resident(&grid.starts),
                Binding::Output(range.len() as u64 * 16),
                Binding::Output((range.len() * slots) as u64 * 4),
            ],
        )?;
        let normals: Vec<[f32; 4]> = out.take()?;
        let normals = normals
            .iter()
            .map(|v| Vec3::new(v[0], v[1], v[2]))
            .collect();
        Ok((normals, out.take()?))
    }

    /// Cell order to input order, by the input index the grid keeps with each sorted point.
    fn finish(
        self,
        parts: Vec<Self::Part>,
        ctx: &GpuContext,
        stats: &mut GpuStats,
    ) -> Result<GpuPcaNormals, GpuError> {
        let (grid, slots) = (&self.grid, self.slots);
        let (normals, neighbours): (Vec<Vec<Vec3>>, Vec<Vec<u32>>) = parts.into_iter().unzip();
        let order = read_order(ctx, grid, stats)?;
        Ok(GpuPcaNormals {
            normals: dispatch::to_input_order(&order, &normals.concat(), 1, Vec3::Z)?,
            neighbours: dispatch::to_input_order(&order, &neighbours.concat(), slots, u32::MAX)?,
            k: slots,
            cells: grid.occupied as usize,
        })
    }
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
