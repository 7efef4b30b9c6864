//! The horizon estimator on the GPU: drives `shaders/horizon.wgsl`.
//!
//! The pyramid is the CPU's: the near grid's points and each level's representatives go up as
//! one window, and per near cell and tier (the near field, then each level whose shell starts
//! inside the radius) the nine runs of the 3x3x3 block around the cell (near field) or its
//! centroid (levels), found here with the grids' own searches once per cell rather than once
//! per point. That block holds every candidate the CPU's gathering keeps for the cell
//! ([`Candidates::gather`](crate::index::pyramid::Candidates::gather) keeps only
//! representatives within the cell's radius plus the shell's, which a level's cell exceeds).
//! Points go in the grid's order and name their cell; the kernel applies each point's own
//! shell and plane tests, so it takes exactly the CPU's candidates; the tangent basis is the
//! CPU's too.

use std::ops::Range;

use glam::Vec3;
use rayon::prelude::*;

use super::dispatch::{self, Binding, ChunkedKernel, Dispatcher};
use super::gpu_data::{CellRuns, HorizonParams, HorizonPoint};
use super::{GpuContext, GpuError, GpuStats, Kernel};
use crate::ao::horizon::{HorizonAo, SectorParams};
use crate::geometry::tangent_basis;
use crate::index::pyramid::{Band, Columns, RadiusFade};
use crate::index::{Grid, Pyramid};
use crate::progress::Observer;

/// One tier of candidates: a grid, its points' strengths (the grid's order), where its points
/// start in the window, and its shell.
struct Tier<'a> {
    grid: &'a Grid,
    strengths: &'a Columns,
    offset: u32,
    band: Band,
}

/// [`crate::ao::horizon::horizon_ao`] on the GPU, without bent normals.
pub fn horizon_ao(
    ctx: &GpuContext,
    pyramid: &Pyramid,
    normals: &[Vec3],
    radius: f32,
    sectors: usize,
    observer: &dyn Observer,
) -> Result<(HorizonAo, GpuStats), GpuError> {
    let max_binding_bytes = ctx.max_binding_bytes();
    horizon_ao_chunked(
        ctx,
        pyramid,
        normals,
        radius,
        sectors,
        observer,
        max_binding_bytes,
    )
}

/// [`horizon_ao`] with the points in chunks of at most `max_binding_bytes` per buffer.
pub fn horizon_ao_chunked(
    ctx: &GpuContext,
    pyramid: &Pyramid,
    normals: &[Vec3],
    radius: f32,
    sectors: usize,
    observer: &dyn Observer,
    max_binding_bytes: u64,
) -> Result<(HorizonAo, GpuStats), GpuError> {
    let points = pyramid.near.len();
    crate::ao::horizon::check_params(sectors, radius, points, normals.len())?;
    let (ao, stats) = dispatch::run(
        ctx,
        observer,
        max_binding_bytes,
        GpuStats::default(),
        |_| HorizonJob::new(ctx, pyramid, normals, radius, sectors),
    )?;
    let bent_normals = None;
    Ok((HorizonAo { ao, bent_normals }, stats))
}

/// One job: the window of the pyramid's points, the tiers' shells, and per near cell and tier
/// the runs of candidates; points go in the grid's order (neighbours in one workgroup read the
/// same runs).
struct HorizonJob<'a> {
    grid: &'a Grid,
    normals: &'a [Vec3],
    sectors: usize,
    fade: RadiusFade,
    tiers: usize,
    window: Vec<[f32; 4]>,
    shells: Vec<[f32; 4]>,
    /// `tiers` runs per near cell.
    runs: Vec<CellRuns>,
    /// The near cell of each point, in the grid's (sorted) order.
    cell_of: Vec<u32>,
}

impl<'a> HorizonJob<'a> {
    fn new(
        ctx: &GpuContext,
        pyramid: &'a Pyramid,
        normals: &'a [Vec3],
        radius: f32,
        sectors: usize,
    ) -> Result<HorizonJob<'a>, GpuError> {
        // The tiers in the CPU's order: near field, then the levels until one starts at or
        // beyond the radius's reach.
        let reach = RadiusFade::of(radius).reach;
        let mut tiers = vec![Tier {
            grid: &pyramid.near,
            strengths: &pyramid.near_columns,
            offset: 0,
            band: pyramid.near_band,
        }];
        let mut offset = pyramid.near.len() as u32;
        for level in &pyramid.levels {
            if level.inner >= reach {
                break;
            }
            tiers.push(Tier {
                grid: &level.reps,
                strengths: &level.columns,
                offset,
                band: level.band,
            });
            offset += level.reps.len() as u32;
        }
        let window: Vec<[f32; 4]> = tiers
            .iter()
            .flat_map(|t| {
                t.grid
                    .sorted_positions()
                    .iter()
                    .enumerate()
                    .map(|(j, p)| p.extend(t.strengths.weight(j)).to_array())
            })
            .collect();
        let shells: Vec<[f32; 4]> = tiers
            .iter()
            .map(|t| [t.band.lo2, t.band.k_in, t.band.hi2, t.band.k_out])
            .collect();
        // The window is bound whole, within the device's own limit.
        let limit = ctx.max_binding_bytes();
        if std::mem::size_of_val(window.as_slice()) as u64 > limit {
            return Err(GpuError::TooLarge(format!(
                "the pyramid's {} points over the {limit}-byte binding limit",
                window.len()
            )));
        }

        // The runs of each near cell and tier: the near grid's 3x3x3 block around the cell,
        // and each level's block around the cell's centroid (every point's shell lies in it,
        // and so does every representative the CPU's gathering keeps for the cell). One set
        // per cell, shared by its points: the runs are the setup's cost (a search per row),
        // and a cell holds several points.
        let grid = &pyramid.near;
        let cells = grid.cell_count();
        let runs: Vec<CellRuns> = (0..cells)
            .into_par_iter()
            .flat_map_iter(|c| {
                let centre = pyramid.cell_centroid(c);
                tiers.iter().enumerate().map(move |(t, tier)| {
                    let found = if t == 0 {
                        tier.grid.neighbour_runs(c)
                    } else {
                        tier.grid.neighbour_runs_of_point(centre)
                    };
                    let mut out = CellRuns { runs: [[0; 2]; 9] };
                    for (slot, run) in out.runs.iter_mut().zip(found.iter()) {
                        *slot = [tier.offset + run.start as u32, tier.offset + run.end as u32];
                    }
                    out
                })
            })
            .collect();
        let mut cell_of = vec![0u32; grid.len()];
        for c in 0..cells {
            cell_of[grid.cell_points(c)].fill(c as u32);
        }
        Ok(HorizonJob {
            grid,
            normals,
            sectors,
            fade: RadiusFade::of(radius),
            tiers: tiers.len(),
            window,
            shells,
            runs,
            cell_of,
        })
    }
}

impl ChunkedKernel for HorizonJob<'_> {
    const KERNEL: Kernel = Kernel::Horizon;
    /// Points in the grid's order.
    type Chunk = Range<usize>;
    /// Their AO.
    type Part = Vec<f32>;
    /// AO in input order.
    type Output = Vec<f32>;

    fn chunks(&self, max_binding_bytes: u64) -> Result<Vec<Range<usize>>, GpuError> {
        let per_point = (self.tiers * std::mem::size_of::<CellRuns>())
            .max(std::mem::size_of::<HorizonPoint>()) as u64;
        let per_chunk = (max_binding_bytes / per_point).max(1) as usize;
        let n = self.grid.len();
        Ok((0..n.div_ceil(per_chunk))
            .map(|c| c * per_chunk..((c + 1) * per_chunk).min(n))
            .collect())
    }

    /// Uploads the chunk's points (with the CPU's tangent basis and their cell among the
    /// chunk's) and the runs of the cells it touches; the window and shells go up whole.
    fn dispatch(
        &self,
        range: &Range<usize>,
        gpu: &mut Dispatcher<'_>,
    ) -> Result<Vec<f32>, GpuError> {
        let pts = self.grid.sorted_positions();
        let order = self.grid.order();
        let first_cell = self.cell_of[range.start] as usize;
        let last_cell = self.cell_of[range.end - 1] as usize;
        let setup: Vec<HorizonPoint> = range
            .clone()
            .into_par_iter()
            .map(|j| {
                let n = self.normals[order[j] as usize];
                let (t1, t2) = tangent_basis(n);
                let local = self.cell_of[j] - first_cell as u32;
                HorizonPoint {
                    position: pts[j].extend(f32::from_bits(local)).to_array(),
                    normal: n.extend(0.0).to_array(),
                    t1: t1.extend(0.0).to_array(),
                    t2: t2.extend(0.0).to_array(),
                }
            })
            .collect();
        let chunk_runs = &self.runs[first_cell * self.tiers..(last_cell + 1) * self.tiers];
        let params = HorizonParams {
            points: range.len() as u32,
            tiers: self.tiers as u32,
            sectors: self.sectors as u32,
            groups_x: 0,
            r_hi2: self.fade.hi2.min(f32::MAX),
            k_r: self.fade.k,
            _pad: [0; 2],
            sector: SectorParams::new(self.sectors),
        };
        gpu.dispatch(
            "horizon",
            params,
            range.len() as u32,
            &[
                Binding::Upload(bytemuck::cast_slice(&self.window)),
                Binding::Upload(bytemuck::cast_slice(&self.shells)),
                Binding::Upload(bytemuck::cast_slice(&setup)),
                Binding::Upload(bytemuck::cast_slice(chunk_runs)),
                Binding::Output(range.len() as u64 * 4),
            ],
        )?
        .take()
    }

    fn finish(
        self,
        parts: Vec<Vec<f32>>,
        _: &GpuContext,
        _: &mut GpuStats,
    ) -> Result<Vec<f32>, GpuError> {
        dispatch::to_input_order(self.grid.order(), &parts.concat(), 1, 1.0)
    }
}
