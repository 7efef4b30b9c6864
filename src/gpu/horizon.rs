//! The horizon estimator on the GPU: drives `shaders/horizon.wgsl`.
//!
//! The pyramid is the CPU's: the near grid's points and each level's representatives go up as
//! one window, and per point and tier (the near field, then each level whose shell starts
//! inside the radius, as [`Pyramid::for_each_candidate`] visits them) the nine runs the CPU's
//! query of that point walks, found here with the grids' own searches. The kernel therefore
//! takes exactly the CPU's candidates; the tangent basis is the CPU's too.

use glam::Vec3;
use rayon::prelude::*;

use super::gpu_data::{CellRuns, HorizonParams, HorizonPoint};
use super::{GpuContext, GpuError, GpuStats};
use crate::ao::horizon::{tangent_basis, HorizonAo, PLANE_EPS};
use crate::ao::AoError;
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
    stats.upload_seconds += t0.elapsed().as_secs_f64();

    let mut ao = Vec::with_capacity(points.len());
    let chunks = points.len().div_ceil(per_chunk);
    for chunk in 0..chunks {
        if observer.cancelled() {
            return Err(AoError::Cancelled.into());
        }
        let t = std::time::Instant::now();
        let range = chunk * per_chunk..((chunk + 1) * per_chunk).min(points.len());
        let setup: Vec<HorizonPoint> = range
            .clone()
            .into_par_iter()
            .map(|i| {
                let n = normals[i];
                let (t1, t2) = tangent_basis(n);
                HorizonPoint {
                    position: points[i].extend(0.0).to_array(),
                    normal: n.extend(0.0).to_array(),
                    t1: t1.extend(0.0).to_array(),
                    t2: t2.extend(0.0).to_array(),
                }
            })
            .collect();
        let runs: Vec<CellRuns> = range
            .clone()
            .into_par_iter()
            .flat_map_iter(|i| {
                tiers.iter().map(move |tier| {
                    let mut cell = CellRuns { runs: [[0; 2]; 9] };
                    let found = tier.grid.neighbour_runs_of_point(points[i]);
                    for (slot, run) in cell.runs.iter_mut().zip(found.iter()) {
                        *slot = [tier.offset + run.start as u32, tier.offset + run.end as u32];
                    }
                    cell
                })
            })
            .collect();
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
                bytemuck::cast_slice(&runs),
            ],
            range.len() as u64 * 4,
            range.len() as u32,
            WORKGROUP,
            &mut stats,
        )?;
        ao.extend(bytemuck::pod_collect_to_vec::<u8, f32>(&out));
        observer.progress((chunk + 1) as f32 / chunks as f32);
    }
    stats.chunks = chunks;
    Ok((
        HorizonAo {
            ao,
            bent_normals: None,
        },
        stats,
    ))
}
