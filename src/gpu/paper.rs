//! The paper's estimator on the GPU: drives `shaders/paper.wgsl`.
//!
//! The grid (src/index/grid.rs) is built on the CPU as for the CPU path; what is uploaded is
//! what the kernel reads, per chunk of cells: its window of points (every point the chunk's
//! neighbour runs reach, in cell order), the normals of its own points and, per cell, the nine
//! runs rebased into the window. One invocation per own point writes its k largest squared
//! cosines; angles and the min-max normalisation are computed here with the CPU path's own
//! functions (src/ao/paper.rs), so both paths share everything but the neighbour loop.
//!
//! Chunks exist because one binding holds at most `max_storage_buffer_binding_size` bytes
//! (128 MiB on lavapipe: 8M points); a cloud that fits is one chunk, one dispatch.

use std::ops::Range;

use glam::Vec3;
use rayon::prelude::*;

use super::dispatch::{self, Binding, ChunkedKernel, Dispatcher};
use super::gpu_data::{self, CellRuns, Normal, Point};
use super::{GpuContext, GpuError, GpuStats, Kernel};
use crate::ao::paper::{self as cpu, PaperAo, PaperParams, PLANE_EPS};
use crate::ao::AoError;
use crate::index::grid::RunCursor;
use crate::index::Grid;
use crate::progress::Observer;

/// Cells per parallel task when the runs are gathered (as in the CPU path).
const CELLS_PER_TASK: usize = 512;

/// [`crate::ao::paper::paper_ao`] on the GPU: the same contract and output.
pub fn paper_ao(
    ctx: &GpuContext,
    grid: &Grid,
    normals: &[Vec3],
    radius: f32,
    params: &PaperParams,
    observer: &dyn Observer,
) -> Result<(PaperAo, GpuStats), GpuError> {
    paper_ao_chunked(
        ctx,
        grid,
        normals,
        radius,
        params,
        observer,
        ctx.max_binding_bytes(),
    )
}

/// [`paper_ao`] with chunks of at most `max_binding_bytes` per buffer (tests use small ones to
/// check that chunking changes nothing).
pub fn paper_ao_chunked(
    ctx: &GpuContext,
    grid: &Grid,
    normals: &[Vec3],
    radius: f32,
    params: &PaperParams,
    observer: &dyn Observer,
    max_binding_bytes: u64,
) -> Result<(PaperAo, GpuStats), GpuError> {
    cpu::check_params(radius, params)?;
    if normals.len() != grid.len() {
        return Err(AoError::BadParameter(format!(
            "{} normals for {} points",
            normals.len(),
            grid.len()
        ))
        .into());
    }
    let (theta, stats) = dispatch::run(
        ctx,
        observer,
        max_binding_bytes,
        GpuStats::default(),
        |_| {
            Ok(PaperJob {
                grid,
                normals,
                cells: cell_runs(grid),
                radius,
                band: cpu::band_of(params, radius),
                k: params.k_smallest,
            })
        },
    )?;
    Ok((cpu::normalise(theta, params), stats))
}

/// One job: the CPU grid, the normals and every cell's runs.
struct PaperJob<'a> {
    grid: &'a Grid,
    normals: &'a [Vec3],
    cells: Cells,
    radius: f32,
    band: f32,
    k: usize,
}

impl ChunkedKernel for PaperJob<'_> {
    const KERNEL: Kernel = Kernel::Paper;
    type Chunk = Chunk;
    /// The mean angle of each own point (cell order), `None` without a valid neighbour.
    type Part = Vec<Option<f32>>;
    /// Theta in input order.
    type Output = Vec<Option<f32>>;

    fn chunks(&self, max_binding_bytes: u64) -> Result<Vec<Chunk>, GpuError> {
        plan_chunks(self.grid, &self.cells, self.k, max_binding_bytes)
    }

    /// Uploads one chunk (its window of points, its own points' normals, its cells' runs
    /// rebased into the window) and reads back `k` slots per own point.
    fn dispatch(&self, chunk: &Chunk, gpu: &mut Dispatcher<'_>) -> Result<Self::Part, GpuError> {
        let (grid, k) = (self.grid, self.k);
        let lo = chunk.window.start;
        let own =
            grid.cell_points(chunk.cells.start).start..grid.cell_points(chunk.cells.end - 1).end;
        let sorted = grid.sorted_positions();
        let order = grid.order();
        let mut window: Vec<Point> = sorted[chunk.window.start as usize..chunk.window.end as usize]
            .par_iter()
            .map(|p| Point {
                position: p.to_array(),
                cell: u32::MAX,
            })
            .collect();
        for (local, c) in chunk.cells.clone().enumerate() {
            for j in grid.cell_points(c) {
                window[j - lo as usize].cell = local as u32;
            }
        }
        let own_normals: Vec<Normal> = order[own.clone()]
            .par_iter()
            .map(|&i| Normal {
                normal: self.normals[i as usize].to_array(),
                _pad: 0.0,
            })
            .collect();
        let runs: Vec<CellRuns> = self.cells.runs[chunk.cells.clone()]
            .iter()
            .map(|runs| CellRuns {
                runs: runs.map(|[s, e]| if e > s { [s - lo, e - lo] } else { [0, 0] }),
            })
            .collect();
        let points = own.len() as u32;
        let params = gpu_data::PaperParams {
            radius2: self.radius * self.radius,
            band: self.band,
            eps2: PLANE_EPS * PLANE_EPS,
            points,
            own_base: own.start as u32 - lo,
            groups_x: 0,
            k: k as u32,
            _pad: 0,
        };
        let slots: Vec<f32> = gpu
            .dispatch(
                if k == 1 { "smallest" } else { "k_smallest" },
                params,
                points,
                &[
                    Binding::Upload(bytemuck::cast_slice(&window)),
                    Binding::Upload(bytemuck::cast_slice(&own_normals)),
                    Binding::Upload(bytemuck::cast_slice(&runs)),
                    Binding::Output(own.len() as u64 * k as u64 * 4),
                ],
            )?
            .take()?;
        Ok(slots
            .chunks_exact(k)
            .map(|best| {
                // Slots are descending with zeros for missing neighbours (a valid one has
                // c2 > PLANE_EPS^2 > 0).
                let count = best.iter().take_while(|c2| **c2 > 0.0).count();
                (count > 0).then(|| cpu::mean_angle(&best[..count]))
            })
            .collect())
    }

    /// The chunks' own points tile the cell order: together, theta in cell order.
    fn finish(
        self,
        parts: Vec<Self::Part>,
        _: &GpuContext,
        _: &mut GpuStats,
    ) -> Result<Self::Output, GpuError> {
        dispatch::to_input_order(self.grid.order(), &parts.concat(), 1, None)
    }
}

/// The nine runs `[start, end)` of one cell (absolute point indices in cell order; unused
/// ones are `[0, 0]`).
type Runs = [[u32; 2]; 9];

/// The runs of every occupied cell, and the window `lo..hi` of points they span.
struct Cells {
    runs: Vec<Runs>,
    window: Vec<Range<u32>>,
}

fn cell_runs(grid: &Grid) -> Cells {
    let count = grid.cell_count();
    let per_task: Vec<Vec<(Runs, Range<u32>)>> = (0..count.div_ceil(CELLS_PER_TASK))
        .into_par_iter()
        .map(|task| {
            let range = task * CELLS_PER_TASK..((task + 1) * CELLS_PER_TASK).min(count);
            let mut cursor = RunCursor::default();
            range
                .map(|c| {
                    let mut runs = [[0u32; 2]; 9];
                    let (mut lo, mut hi) = (u32::MAX, 0u32);
                    for (slot, run) in runs
                        .iter_mut()
                        .zip(grid.neighbour_runs_sweep(c, &mut cursor).iter())
                    {
                        *slot = [run.start as u32, run.end as u32];
                        lo = lo.min(run.start as u32);
                        hi = hi.max(run.end as u32);
                    }
                    (runs, lo..hi)
                })
                .collect()
        })
        .collect();
    let (runs, window) = per_task.into_iter().flatten().unzip();
    Cells { runs, window }
}

/// A chunk: a range of cells, and the window of points their runs reach.
#[derive(Debug)]
struct Chunk {
    cells: Range<usize>,
    window: Range<u32>,
}

/// Greedy chunks in cell order, each buffer within `max_bytes`.
fn plan_chunks(
    grid: &Grid,
    cells: &Cells,
    k: usize,
    max_bytes: u64,
) -> Result<Vec<Chunk>, GpuError> {
    let fits = |c: &Range<usize>, window: &Range<u32>| {
        let own = (grid.cell_points(c.end - 1).end - grid.cell_points(c.start).start) as u64;
        let window_bytes = (window.end - window.start) as u64 * size_of::<Point>() as u64;
        let cell_bytes = c.len() as u64 * size_of::<CellRuns>() as u64;
        let normal_bytes = own * size_of::<Normal>() as u64;
        let out_bytes = own * k as u64 * 4;
        window_bytes
            .max(cell_bytes)
            .max(normal_bytes)
            .max(out_bytes)
            <= max_bytes
    };
    let mut chunks: Vec<Chunk> = Vec::new();
    for c in 0..cells.runs.len() {
        let w = cells.window[c].clone();
        if let Some(last) = chunks.last_mut() {
            let window = last.window.start.min(w.start)..last.window.end.max(w.end);
            if fits(&(last.cells.start..c + 1), &window) {
                last.cells.end = c + 1;
                last.window = window;
                continue;
            }
        }
        if !fits(&(c..c + 1), &w) {
            return Err(GpuError::TooLarge(format!(
                "one cell's neighbourhood holds {} points, over the {max_bytes}-byte binding limit",
                w.end - w.start
            )));
        }
        chunks.push(Chunk {
            cells: c..c + 1,
            window: w,
        });
    }
    Ok(chunks)
}
