//! A uniform grid built on the GPU: drives `shaders/grid.wgsl`.
//!
//! The frame (origin, cell size, cells per axis) is the CPU grid's ([`GridFrame`]), computed
//! here from the same bounding box, so every point lands in the same cell as on the CPU. The
//! cells themselves are counted, ordered and filled on the device: cell coordinates per point,
//! an open-addressing hash table of occupied cells (at least 2n slots, keyed by the full 3-D
//! coordinate) with a count per cell, an exclusive prefix sum of the counts over all slots in
//! as many levels of 4096 as the table needs, and a scatter of the points into cell order.
//!
//! What comes out stays on the device for the normals kernel ([`DeviceGrid`]);
//! [`DeviceGrid::read_back`] copies it to the host for tests and benches. Points within a cell
//! are in the order the device's atomic counter handed out ranks: not the input order, and not
//! the same from run to run (the CPU grid keeps input order within a cell). The set of points
//! of each cell is the CPU's.
//!
//! Limits: every buffer is one binding, so a cloud must fit 16 bytes per point (and a table of
//! up to 4n slots of 4 bytes) into `max_storage_buffer_binding_size`: 8M points on lavapipe's
//! 128 MiB. Larger clouds get [`GpuError::TooLarge`] and the plan runs them on the CPU.

use std::ops::Range;
use std::time::Instant;

use glam::Vec3;
use rayon::prelude::*;
use wgpu::util::DeviceExt;

use super::gpu_data::GridParams;
use super::{GpuContext, GpuError, GpuStats, Kernel};
use crate::index::GridFrame;

/// Elements one scan invocation sums serially, and per workgroup (`SCAN_PER_INVOCATION`,
/// `SCAN_BLOCK` in shaders/grid.wgsl).
const SCAN_PER_INVOCATION: u64 = 16;
const SCAN_BLOCK: u64 = Kernel::Grid.workgroup() as u64 * SCAN_PER_INVOCATION;
/// Smallest hash table: small clouds still get a table a scan level can cover.
const MIN_SLOTS: u64 = 256;

/// A grid on the device (buffers of one job), as shaders/normals.wgsl reads it.
pub struct DeviceGrid {
    pub frame: GridFrame,
    pub points: u32,
    /// Slots of the hash table (a power of two).
    pub slots: u32,
    /// Occupied cells.
    pub occupied: u32,
    /// Per point (input order): its cell's coordinates, `vec4<u32>`.
    pub(crate) cells: wgpu::Buffer,
    /// Per slot: 0, or the input index + 1 of the point that claimed it.
    pub(crate) owners: wgpu::Buffer,
    /// Per slot: its cell's points; one more word: the occupied cells.
    pub(crate) counts: wgpu::Buffer,
    /// Per slot: its cell's first point in cell order.
    pub(crate) starts: wgpu::Buffer,
    /// Per point in cell order: the position's bits and the input index, `vec4<u32>`.
    pub(crate) sorted: wgpu::Buffer,
}

/// A [`DeviceGrid`] copied to the host.
#[derive(Debug, Clone, PartialEq)]
pub struct GridCells {
    pub frame: GridFrame,
    /// The occupied cells (in the hash table's slot order): coordinates and their points'
    /// range in `sorted` / `order`.
    pub cells: Vec<([u32; 3], Range<u32>)>,
    /// Positions in cell order.
    pub sorted: Vec<Vec3>,
    /// Input index of each point in cell order.
    pub order: Vec<u32>,
}

/// The input positions on the device, as `vec4<f32>` (the w is unused).
pub(crate) fn upload_positions(
    ctx: &GpuContext,
    points: &[Vec3],
    stats: &mut GpuStats,
) -> Result<wgpu::Buffer, GpuError> {
    let t0 = Instant::now();
    check_fits(ctx, points.len())?;
    let padded: Vec<[f32; 4]> = points
        .par_iter()
        .map(|p| p.extend(0.0).to_array())
        .collect();
    let buffer = ctx.scoped(|| {
        Ok(ctx
            .device()
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("positions"),
                contents: bytemuck::cast_slice(&padded),
                usage: wgpu::BufferUsages::STORAGE,
            }))
    })?;
    stats.upload_seconds += t0.elapsed().as_secs_f64();
    Ok(buffer)
}

/// Slots of the hash table for `n` points: a power of two, at least twice `n`, so that linear
/// probing stays short (load factor at most 1/2).
fn table_slots(n: usize) -> u64 {
    ((2 * n as u64).max(MIN_SLOTS)).next_power_of_two()
}

/// Refuses a cloud whose buffers would not fit one binding each.
fn check_fits(ctx: &GpuContext, n: usize) -> Result<(), GpuError> {
    let largest = (n as u64 * 16).max(table_slots(n) * 4 + 4);
    if largest > ctx.max_binding_bytes() || n >= u32::MAX as usize / 2 {
        return Err(GpuError::TooLarge(format!(
            "{n} points need {largest}-byte grid buffers, over the {}-byte binding limit",
            ctx.max_binding_bytes()
        )));
    }
    Ok(())
}

/// Builds the grid of `frame` over the `n` points in `positions` (see [`upload_positions`]).
pub(crate) fn build_on_device(
    ctx: &GpuContext,
    positions: &wgpu::Buffer,
    n: usize,
    frame: GridFrame,
    stats: &mut GpuStats,
) -> Result<DeviceGrid, GpuError> {
    check_fits(ctx, n)?;
    let pipeline = ctx.pipeline(Kernel::Grid)?;
    let device = ctx.device();
    let t0 = Instant::now();
    let slots = table_slots(n);
    let storage = |label: &str, bytes: u64| {
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(4),
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    };
    let base = GridParams {
        min: frame.min.to_array(),
        inv_cell: frame.inv_cell,
        dims: frame.dims.map(|d| d as u32),
        points: n as u32,
        mask: (slots - 1) as u32,
        groups_x: 0,
        scan_len: 0,
        _pad: 0,
    };
    let grid = ctx.scoped(|| {
        // New buffers are zeroed by wgpu: empty slots, zero counts.
        let cells = storage("cells", n as u64 * 16);
        let owners = storage("owners", slots * 4);
        let counts = storage("counts", slots * 4 + 4);
        let placement = storage("placement", n as u64 * 8);
        let sorted = storage("sorted", n as u64 * 16);
        // The scan's levels: the slots (each cell's first point, `starts`), then one sum per
        // SCAN_BLOCK, down to one block; the last level's block total (n) goes to `total`.
        let starts = storage("starts", slots * 4);
        let mut levels = vec![(&starts, slots)];
        let mut upper = Vec::new();
        let mut len = slots;
        while len > SCAN_BLOCK {
            len = len.div_ceil(SCAN_BLOCK);
            upper.push((storage("scan level", len * 4), len));
        }
        levels.extend(upper.iter().map(|(buffer, len)| (buffer, *len)));
        let total = storage("scan total", 4);

        let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("grid build"),
        });
        // Every step binds the same buffers but the two of its scan level (data, sums).
        let step = |encoder: &mut wgpu::CommandEncoder,
                    entry: &str,
                    invocations: u64,
                    scan_len: u64,
                    scan: (&wgpu::Buffer, &wgpu::Buffer)|
         -> Result<(), GpuError> {
            let params = GridParams {
                scan_len: scan_len as u32,
                ..base
            };
            let storage = [
                positions, &cells, &owners, &counts, &placement, scan.0, scan.1, &sorted,
            ];
            pipeline.encode(ctx, encoder, entry, params, invocations, &storage)
        };
        let level0 = (&starts, &total);
        step(&mut encoder, "cell_coords", n as u64, 0, level0)?;
        step(&mut encoder, "insert", n as u64, 0, level0)?;
        // The counts become level 0 of the scan (and stay as each cell's length).
        encoder.copy_buffer_to_buffer(&counts, 0, &starts, 0, slots * 4);
        // Up the levels: each block's exclusive sums in place, its total one level up.
        for (l, &(data, len)) in levels.iter().enumerate() {
            let sums = levels.get(l + 1).map_or(&total, |next| next.0);
            step(
                &mut encoder,
                "scan_blocks",
                len.div_ceil(SCAN_PER_INVOCATION),
                len,
                (data, sums),
            )?;
        }
        // Down again: every element gets the sum of the blocks before its own.
        for pair in levels.windows(2).rev() {
            let [(data, len), (sums, _)] = pair else {
                continue;
            };
            step(&mut encoder, "add_block_sums", *len, *len, (data, sums))?;
        }
        step(&mut encoder, "scatter", n as u64, 0, level0)?;
        ctx.queue().submit([encoder.finish()]);
        Ok(DeviceGrid {
            frame,
            points: n as u32,
            slots: slots as u32,
            occupied: 0,
            cells,
            owners,
            counts,
            starts,
            sorted,
        })
    })?;
    stats.upload_seconds += t0.elapsed().as_secs_f64();
    // The occupied-cell count (the last word of `counts`) decides the k-nearest grid's cell
    // size; reading it also waits for the build, so all of it counts as kernel time (a
    // software driver may run the work in the copy's submit or in the error scopes' pops).
    let t1 = Instant::now();
    let mut waited = GpuStats::default();
    let counter = read_counter(ctx, &grid.counts, slots * 4, &mut waited)?;
    stats.kernel_seconds += t1.elapsed().as_secs_f64() - waited.readback_seconds;
    stats.readback_seconds += waited.readback_seconds;
    Ok(DeviceGrid {
        occupied: counter,
        ..grid
    })
}

/// The word at byte `offset` of `buffer`.
fn read_counter(
    ctx: &GpuContext,
    buffer: &wgpu::Buffer,
    offset: u64,
    stats: &mut GpuStats,
) -> Result<u32, GpuError> {
    let device = ctx.device();
    let word = ctx.scoped(|| {
        let word = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("counter"),
            size: 4,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut encoder =
            device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        encoder.copy_buffer_to_buffer(buffer, offset, &word, 0, 4);
        ctx.queue().submit([encoder.finish()]);
        Ok(word)
    })?;
    let bytes = ctx.read_buffers(&[(&word, 4)], stats)?;
    bytes
        .first()
        .and_then(|b| b.get(..4))
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .ok_or_else(|| GpuError::Readback("counter".into()))
}

impl DeviceGrid {
    /// The grid copied to the host.
    pub fn read_back(&self, ctx: &GpuContext, stats: &mut GpuStats) -> Result<GridCells, GpuError> {
        let n = self.points as u64;
        let slots = self.slots as u64;
        let bytes = ctx.read_buffers(
            &[
                (&self.cells, n * 16),
                (&self.owners, slots * 4),
                (&self.counts, slots * 4),
                (&self.starts, slots * 4),
                (&self.sorted, n * 16),
            ],
            stats,
        )?;
        let [cells, owners, counts, starts, sorted] = bytes.as_slice() else {
            return Err(GpuError::Readback("grid buffers".into()));
        };
        let cells: Vec<[u32; 4]> = bytemuck::pod_collect_to_vec(cells);
        let owners: Vec<u32> = bytemuck::pod_collect_to_vec(owners);
        let counts: Vec<u32> = bytemuck::pod_collect_to_vec(counts);
        let starts: Vec<u32> = bytemuck::pod_collect_to_vec(starts);
        let sorted: Vec<[u32; 4]> = bytemuck::pod_collect_to_vec(sorted);
        let mut occupied = Vec::new();
        for s in 0..slots as usize {
            if owners[s] == 0 {
                continue;
            }
            let owner = cells.get(owners[s] as usize - 1).ok_or_else(|| {
                GpuError::Readback(format!("slot {s}: owner out of range").into())
            })?;
            occupied.push((
                [owner[0], owner[1], owner[2]],
                starts[s]..starts[s] + counts[s],
            ));
        }
        Ok(GridCells {
            frame: self.frame,
            cells: occupied,
            sorted: sorted
                .iter()
                .map(|v| {
                    Vec3::new(
                        f32::from_bits(v[0]),
                        f32::from_bits(v[1]),
                        f32::from_bits(v[2]),
                    )
                })
                .collect(),
            order: sorted.iter().map(|v| v[3]).collect(),
        })
    }
}

/// Builds the grid of cell size at least `cell` over `points` on the GPU (the CPU grid's
/// frame, [`GridFrame::new`]) and copies it back: what tests compare with the CPU grid.
pub fn grid_cells(
    ctx: &GpuContext,
    points: &[Vec3],
    cell: f32,
) -> Result<(GridCells, GpuStats), GpuError> {
    let frame = GridFrame::new(points, cell)?;
    let mut stats = GpuStats::default();
    let positions = upload_positions(ctx, points, &mut stats)?;
    let grid = build_on_device(ctx, &positions, points.len(), frame, &mut stats)?;
    let cells = grid.read_back(ctx, &mut stats)?;
    stats.chunks = 1;
    Ok((cells, stats))
}

/// Builds the grid of cell size at least `cell` over `points` on the GPU and waits for it,
/// reading back only the occupied-cell count (what the normals path does before its kernel):
/// for benches.
pub fn build_and_wait(
    ctx: &GpuContext,
    points: &[Vec3],
    cell: f32,
) -> Result<(usize, GpuStats), GpuError> {
    let frame = GridFrame::new(points, cell)?;
    let mut stats = GpuStats::default();
    let positions = upload_positions(ctx, points, &mut stats)?;
    let grid = build_on_device(ctx, &positions, points.len(), frame, &mut stats)?;
    stats.chunks = 1;
    Ok((grid.occupied as usize, stats))
}
