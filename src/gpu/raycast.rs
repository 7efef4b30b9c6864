//! The raycast estimator on the GPU: drives `shaders/raycast.wgsl`.
//!
//! The scene is the CPU's [`RayScene`]: its BVH nodes (already `#[repr(C)]`, 32 bytes), the
//! leaf order and the primitives go up as they are. Per point, what the CPU derives from a
//! 64-bit hash or an f64 (the rotation of the ray set, the Hammersley base) and the tangent
//! basis are computed here with the CPU path's own functions, so the kernel's rays start from
//! the same numbers; only sin, cos and the square roots of the directions are the GPU's.

use bytemuck::Zeroable;
use glam::Vec3;
use rayon::prelude::*;

use super::gpu_data::{Prim, RayParams, RayPoint};
use super::{GpuContext, GpuError, GpuStats};
use crate::ao::raycast::{self as cpu, Prims, RayAo, RayScene};
use crate::ao::AoError;
use crate::progress::Observer;

/// Invocations per workgroup; `WORKGROUP` in shaders/raycast.wgsl.
const WORKGROUP: u32 = 64;

/// The compiled kernel and its bind group layout, made once per [`GpuContext`].
pub struct RayPipeline {
    layout: wgpu::BindGroupLayout,
    pipeline: wgpu::ComputePipeline,
}

impl RayPipeline {
    pub(crate) fn new(ctx: &GpuContext) -> Result<RayPipeline, GpuError> {
        let (layout, mut pipelines) = ctx.compute_pipeline(
            "raycast.wgsl",
            include_str!("../../shaders/raycast.wgsl"),
            &["raycast"],
            5,
        )?;
        let pipeline = pipelines
            .pop()
            .ok_or_else(|| GpuError::Internal("raycast pipeline missing".into()))?;
        Ok(RayPipeline { layout, pipeline })
    }
}

/// [`crate::ao::raycast::raycast_ao`] on the GPU, without bent normals (the `bent_normals`
/// effect's pass stays on the CPU).
#[allow(clippy::too_many_arguments)]
pub fn raycast_ao(
    ctx: &GpuContext,
    scene: &RayScene,
    points: &[Vec3],
    normals: &[Vec3],
    radius: f32,
    rays: usize,
    seed: u64,
    observer: &dyn Observer,
) -> Result<(RayAo, GpuStats), GpuError> {
    raycast_ao_chunked(
        ctx,
        scene,
        points,
        normals,
        radius,
        rays,
        seed,
        observer,
        ctx.max_binding_bytes(),
    )
}

/// [`raycast_ao`] with the points in chunks of at most `max_binding_bytes` (tests use small
/// ones to check that chunking changes nothing); the scene is bound whole, within the device's
/// own limit.
#[allow(clippy::too_many_arguments)]
pub fn raycast_ao_chunked(
    ctx: &GpuContext,
    scene: &RayScene,
    points: &[Vec3],
    normals: &[Vec3],
    radius: f32,
    rays: usize,
    seed: u64,
    observer: &dyn Observer,
    max_binding_bytes: u64,
) -> Result<(RayAo, GpuStats), GpuError> {
    cpu::check_params(rays, radius, points.len(), normals.len())?;
    if points.is_empty() {
        return Ok((
            RayAo {
                ao: Vec::new(),
                bent_normals: None,
            },
            GpuStats::default(),
        ));
    }
    if scene.ground.is_some() {
        return Err(GpuError::Unsupported("the ground plane in raycast".into()));
    }
    let pipeline = ctx.ray_pipeline()?;
    let mut stats = GpuStats::default();
    let t0 = std::time::Instant::now();

    let (prims, splat_radius): (Vec<Prim>, Option<&[f32]>) = match &scene.prims {
        // The CPU keeps primitives in the BVH's leaf order; they go up as they are, and the
        // kernel indexes them by leaf position (`order` only names a splat's owner).
        Prims::Triangles { tri, .. } => (
            tri.iter()
                .map(|[v0, e1, e2]| Prim {
                    a: v0.extend(0.0).to_array(),
                    b: e1.extend(0.0).to_array(),
                    c: e2.extend(0.0).to_array(),
                })
                .collect(),
            None,
        ),
        Prims::Splats { disk, .. } => (
            disk.iter()
                .map(|(c, m, r, _)| Prim {
                    a: c.extend(*r).to_array(),
                    b: m.extend(0.0).to_array(),
                    c: [0.0; 4],
                })
                .collect(),
            // Point i owns splat i only when the splats are these points' (as on the CPU).
            scene.own_splat_radii(points.len()),
        ),
    };
    let nodes = &scene.bvh.nodes;
    let order = &scene.bvh.order;
    for (what, bytes) in [
        ("BVH nodes", std::mem::size_of_val(nodes.as_slice())),
        ("primitives", std::mem::size_of_val(prims.as_slice())),
    ] {
        let limit = ctx.max_binding_bytes();
        if bytes as u64 > limit {
            return Err(GpuError::TooLarge(format!(
                "{what}: {bytes} bytes over the {limit}-byte binding limit"
            )));
        }
    }
    // The CPU's ray set: (first coordinate, cos, sin of the base azimuth, 0) per ray.
    let base: Vec<[f32; 4]> = cpu::RaySet::new(rays)
        .bases()
        .iter()
        .map(|&[u, c, s]| [u, c, s, 0.0])
        .collect();
    let per_chunk = (max_binding_bytes.min(ctx.max_binding_bytes())
        / std::mem::size_of::<RayPoint>() as u64)
        .max(1) as usize;
    stats.upload_seconds += t0.elapsed().as_secs_f64();

    let mut ao = Vec::with_capacity(points.len());
    let chunks = points.len().div_ceil(per_chunk).max(1);
    for chunk in 0..chunks {
        if observer.cancelled() {
            return Err(AoError::Cancelled.into());
        }
        let t = std::time::Instant::now();
        let range = chunk * per_chunk..((chunk + 1) * per_chunk).min(points.len());
        let setup: Vec<RayPoint> = range
            .clone()
            .into_par_iter()
            .map(|i| {
                let f = scene.frame(splat_radius, i, points[i], normals[i], seed);
                RayPoint {
                    origin: f.origin.extend(f.t_min).to_array(),
                    normal: f.n.extend(f.rot.0).to_array(),
                    t1: f.t1.extend(f.rot.1).to_array(),
                    t2: f.t2.extend(f32::from_bits(f.skip)).to_array(),
                }
            })
            .collect();
        let mut uniform = RayParams {
            t_max: radius,
            rays: rays as u32,
            points: range.len() as u32,
            groups_x: 0,
            splats: u32::from(matches!(scene.prims, Prims::Splats { .. })),
            prims: order.len() as u32,
            sheet_cos: crate::ao::raycast::SPLAT_SHEET_COS,
            near_scale: crate::ao::raycast::SPLAT_T_MIN,
        };
        stats.upload_seconds += t.elapsed().as_secs_f64();
        // Storage bindings may not be empty: an empty scene still uploads one node and one
        // primitive (the kernel reads none when `prims` is 0).
        let dummy_order = [0u32];
        let dummy_prim = [Prim::zeroed()];
        let out = ctx.dispatch(
            &pipeline.layout,
            &pipeline.pipeline,
            bytemuck::bytes_of_mut(&mut uniform),
            std::mem::offset_of!(RayParams, groups_x),
            &[
                bytemuck::cast_slice(nodes),
                bytemuck::cast_slice(if order.is_empty() {
                    &dummy_order
                } else {
                    order
                }),
                bytemuck::cast_slice(if prims.is_empty() {
                    &dummy_prim
                } else {
                    &prims
                }),
                bytemuck::cast_slice(&setup),
                bytemuck::cast_slice(&base),
            ],
            range.len() as u64 * 4,
            range.len() as u32,
            WORKGROUP,
            &mut stats,
        )?;
        let open: Vec<u32> = bytemuck::pod_collect_to_vec(&out);
        ao.extend(open.iter().map(|&o| o as f32 / rays as f32));
        observer.progress((chunk + 1) as f32 / chunks as f32);
    }
    stats.chunks = chunks;
    Ok((
        RayAo {
            ao,
            bent_normals: None,
        },
        stats,
    ))
}
