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

use glam::Vec3;
use rayon::prelude::*;

use super::gpu_data::{CellRuns, HorizonParams, HorizonPoint};
use super::{GpuContext, GpuError, GpuStats};
use crate::ao::horizon::{HorizonAo, PLANE_EPS};
use crate::ao::AoError;
use crate::geometry::tangent_basis;
use crate::index::{Grid, Pyramid};
use crate::progress::Observer;

/// Invocations per workgroup; `WORKGROUP` in shaders/horizon.wgsl.
const WORKGROUP: u32 = 64;

/// The compiled kernel and its bind group layout, made once per [`GpuContext`].
pub struct HorizonPipeline {
    layout: wgpu::BindGroupLayout,
    pipeline: wgpu::ComputePipeline,
}

impl HorizonPipeline {
    pub(crate) fn new(ctx: &GpuContext) -> Result<HorizonPipeline, GpuError> {
        let (layout, mut pipelines) = ctx.compute_pipeline(
            "horizon.wgsl",
            include_str!("../../shaders/horizon.wgsl"),
            &["horizon"],
            4,
        )?;
        let pipeline = pipelines
            .pop()
            .ok_or_else(|| GpuError::Internal("horizon pipeline missing".into()))?;
        Ok(HorizonPipeline { layout, pipeline })
    }
}

/// One tier of candidates: a grid, where its points start in the window, and its shell.
struct Tier<'a> {
    grid: &'a Grid,
    offset: u32,
    inner: f32,
    outer: f32,
}

/// [`crate::ao::horizon::horizon_ao`] on the GPU, without bent normals.
#[allow(clippy::too_many_arguments)]
pub fn horizon_ao(
    ctx: &GpuContext,
    pyramid: &Pyramid,
    points: &[Vec3],
    normals: &[Vec3],
    radius: f32,
    sectors: usize,
    observer: &dyn Observer,
) -> Result<(HorizonAo, GpuStats), GpuError> {
    horizon_ao_chunked(
        ctx,
        pyramid,
        points,
        normals,
        radius,
        sectors,
        observer,
        ctx.max_binding_bytes(),
    )
}

/// [`horizon_ao`] with the points in chunks of at most `max_binding_bytes` per buffer.
#[allow(clippy::too_many_arguments)]
pub fn horizon_ao_chunked(
    ctx: &GpuContext,
    pyramid: &Pyramid,
    points: &[Vec3],
    normals: &[Vec3],
    radius: f32,
    sectors: usize,
    observer: &dyn Observer,
    max_binding_bytes: u64,
) -> Result<(HorizonAo, GpuStats), GpuError> {
    crate::ao::horizon::check_params(sectors, radius, points.len(), normals.len())?;
    if pyramid.near.len() != points.len() {
        return Err(AoError::BadParameter(format!(
            "a pyramid of {} points for {} points",
            pyramid.near.len(),
            points.len()
        ))
        .into());
    }
    let mut stats = GpuStats::default();
    if points.is_empty() {
        let ao = HorizonAo {
            ao: Vec::new(),
            bent_normals: None,
        };
        return Ok((ao, stats));
    }
    let pipeline = ctx.horizon_pipeline()?;
    let t0 = std::time::Instant::now();

    // The tiers in the CPU's order: near field (no inner bound), then the levels until one
    // starts at or beyond the radius.
    let mut tiers = vec![Tier {
        grid: &pyramid.near,
        offset: 0,
        inner: 0.0,
        outer: pyramid.near_radius.min(radius),
    }];
    let mut offset = pyramid.near.len() as u32;
    for level in &pyramid.levels {
        if level.inner >= radius {
            break;
        }
        tiers.push(Tier {
            grid: &level.reps,
            offset,
            inner: level.inner,
            outer: level.outer.min(radius),
        });
        offset += level.reps.len() as u32;
    }
    let window: Vec<[f32; 4]> = tiers
        .iter()
        .flat_map(|t| {
            t.grid
                .sorted_positions()
                .iter()
                .map(|p| p.extend(0.0).to_array())
        })
        .collect();
    let shells: Vec<[f32; 4]> = tiers
        .iter()
        .map(|t| [t.inner * t.inner, t.outer * t.outer, 0.0, 0.0])
        .collect();
    let limit = ctx.max_binding_bytes();
    if std::mem::size_of_val(window.as_slice()) as u64 > limit {
        return Err(GpuError::TooLarge(format!(
            "the pyramid's {} points over the {limit}-byte binding limit",
            window.len()
        )));
    }
    let per_point = (tiers.len() * std::mem::size_of::<CellRuns>())
        .max(std::mem::size_of::<HorizonPoint>()) as u64;
    let per_chunk = (max_binding_bytes.min(limit) / per_point).max(1) as usize;

    // The runs of each near cell and tier: the near grid's 3x3x3 block around the cell, and
    // each level's block around the cell's centroid (every point's shell lies in it, and so
    // does every representative the CPU's gathering keeps for the cell). One set per cell,
    // shared by its points: the runs are the setup's cost (a search per row), and a cell
    // holds several points.
    let grid = &pyramid.near;
    let pts = grid.sorted_positions();
    let order = grid.order();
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
    // The near cell of each point, in the grid's (sorted) order.
    let mut cell_of = vec![0u32; pts.len()];
    for c in 0..cells {
        cell_of[grid.cell_points(c)].fill(c as u32);
    }
    stats.upload_seconds += t0.elapsed().as_secs_f64();

    // Points go in the grid's order (neighbours in one workgroup read the same runs), in
    // chunks of at most `per_chunk` points, each with the runs of the cells it touches.
    let mut sorted_ao = Vec::with_capacity(pts.len());
    let chunks = pts.len().div_ceil(per_chunk);
    for chunk in 0..chunks {
        if observer.cancelled() {
            return Err(AoError::Cancelled.into());
        }
        let t = std::time::Instant::now();
        let range = chunk * per_chunk..((chunk + 1) * per_chunk).min(pts.len());
        let first_cell = cell_of[range.start] as usize;
        let last_cell = cell_of[range.end - 1] as usize;
        let setup: Vec<HorizonPoint> = range
            .clone()
            .into_par_iter()
            .map(|j| {
                let n = normals[order[j] as usize];
                let (t1, t2) = tangent_basis(n);
                let local = cell_of[j] - first_cell as u32;
                HorizonPoint {
                    position: pts[j].extend(f32::from_bits(local)).to_array(),
                    normal: n.extend(0.0).to_array(),
                    t1: t1.extend(0.0).to_array(),
                    t2: t2.extend(0.0).to_array(),
                }
            })
            .collect();
        let chunk_runs = &runs[first_cell * tiers.len()..(last_cell + 1) * tiers.len()];
        let mut uniform = HorizonParams {
            points: range.len() as u32,
            tiers: tiers.len() as u32,
            sectors: sectors as u32,
            groups_x: 0,
            scale: sectors as f32 / std::f32::consts::TAU,
            eps2: PLANE_EPS * PLANE_EPS,
            _pad: [0; 2],
        };
        stats.upload_seconds += t.elapsed().as_secs_f64();
        let out = ctx.dispatch(
            &pipeline.layout,
            &pipeline.pipeline,
            bytemuck::bytes_of_mut(&mut uniform),
            std::mem::offset_of!(HorizonParams, groups_x),
            &[
                bytemuck::cast_slice(&window),
                bytemuck::cast_slice(&shells),
                bytemuck::cast_slice(&setup),
                bytemuck::cast_slice(chunk_runs),
            ],
            range.len() as u64 * 4,
            range.len() as u32,
            WORKGROUP,
            &mut stats,
        )?;
        sorted_ao.extend(bytemuck::pod_collect_to_vec::<u8, f32>(&out));
        observer.progress((chunk + 1) as f32 / chunks as f32);
    }
    stats.chunks = chunks;
    let mut ao = vec![1.0f32; pts.len()];
    for (j, a) in sorted_ao.into_iter().enumerate() {
        ao[order[j] as usize] = a;
    }
    Ok((
        HorizonAo {
            ao,
            bent_normals: None,
        },
        stats,
    ))
}
