//! The raycast estimator on the GPU: drives `shaders/raycast.wgsl`.
//!
//! The scene is the CPU's [`RayScene`]: its BVH nodes (already `#[repr(C)]`, 32 bytes), the
//! leaf order and the primitives go up as they are. Per point, what the CPU derives from a
//! 64-bit hash or an f64 (the rotation of the ray set, the Hammersley base) and the tangent
//! basis are computed here with the CPU path's own functions, so the kernel's rays start from
//! the same numbers; only sin, cos and the square roots of the directions are the GPU's.

use std::ops::Range;

use bytemuck::Zeroable;
use glam::Vec3;
use rayon::prelude::*;

use super::dispatch::{self, Binding, ChunkedKernel, Dispatcher};
use super::gpu_data::{Prim, RayParams, RayPoint};
use super::{GpuContext, GpuError, GpuStats, Kernel};
use crate::ao::raycast::{self as cpu, Prims, RayAo, RayScene};
use crate::progress::Observer;

/// [`crate::ao::raycast::raycast_ao`] on the GPU, without bent normals (the `bent_normals`
/// effect's pass stays on the CPU).
pub fn raycast_ao(
    ctx: &GpuContext,
    scene: &RayScene,
    job: &cpu::RayJob<'_>,
    observer: &dyn Observer,
) -> Result<(RayAo, GpuStats), GpuError> {
    raycast_ao_chunked(ctx, scene, job, observer, ctx.max_binding_bytes())
}

/// [`raycast_ao`] with the points in chunks of at most `max_binding_bytes` (tests use small
/// ones to check that chunking changes nothing); the scene is bound whole, within the device's
/// own limit.
pub fn raycast_ao_chunked(
    ctx: &GpuContext,
    scene: &RayScene,
    job: &cpu::RayJob<'_>,
    observer: &dyn Observer,
    max_binding_bytes: u64,
) -> Result<(RayAo, GpuStats), GpuError> {
    let (points, normals) = (job.points, job.normals);
    cpu::check_params(job.rays, job.radius, points.len(), normals.len())?;
    if scene.ground.is_some() && !points.is_empty() {
        return Err(GpuError::Unsupported("the ground plane in raycast".into()));
    }
    let (ao, stats) = dispatch::run(
        ctx,
        observer,
        max_binding_bytes,
        GpuStats::default(),
        |_| RayKernel::new(ctx, scene, job),
    )?;
    let bent_normals = None;
    Ok((RayAo { ao, bent_normals }, stats))
}

/// One job: the CPU's scene as the kernel reads it, the ray set, and the points (in input
/// order: the BVH, not the points, is what rays walk).
struct RayKernel<'a> {
    scene: &'a RayScene,
    points: &'a [Vec3],
    normals: &'a [Vec3],
    radius: f32,
    rays: usize,
    seed: u64,
    prims: Vec<Prim>,
    /// Each point's own splat radius, when the splats are these points'.
    splat_radius: Option<&'a [f32]>,
    /// The CPU's ray set: (first coordinate, cos, sin of the base azimuth, 0) per ray.
    base: Vec<[f32; 4]>,
}

impl<'a> RayKernel<'a> {
    fn new(
        ctx: &GpuContext,
        scene: &'a RayScene,
        job: &cpu::RayJob<'a>,
    ) -> Result<RayKernel<'a>, GpuError> {
        let cpu::RayJob {
            points,
            normals,
            radius,
            rays,
            seed,
        } = *job;
        let (prims, splat_radius): (Vec<Prim>, Option<&[f32]>) = match &scene.prims {
            // The CPU keeps primitives in the BVH's leaf order; they go up as they are, and
            // the kernel indexes them by leaf position (`order` only names a splat's owner).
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
        if !points.is_empty() {
            for (what, bytes) in [
                (
                    "BVH nodes",
                    std::mem::size_of_val(scene.bvh.nodes.as_slice()),
                ),
                ("primitives", std::mem::size_of_val(prims.as_slice())),
            ] {
                let limit = ctx.max_binding_bytes();
                if bytes as u64 > limit {
                    return Err(GpuError::TooLarge(format!(
                        "{what}: {bytes} bytes over the {limit}-byte binding limit"
                    )));
                }
            }
        }
        let base = cpu::RaySet::new(rays)
            .bases()
            .iter()
            .map(|&[u, c, s]| [u, c, s, 0.0])
            .collect();
        Ok(RayKernel {
            scene,
            points,
            normals,
            radius,
            rays,
            seed,
            prims,
            splat_radius,
            base,
        })
    }
}

impl ChunkedKernel for RayKernel<'_> {
    const KERNEL: Kernel = Kernel::Raycast;
    /// Points, in input order.
    type Chunk = Range<usize>;
    /// Their AO.
    type Part = Vec<f32>;
    /// AO in input order.
    type Output = Vec<f32>;

    fn chunks(&self, max_binding_bytes: u64) -> Result<Vec<Range<usize>>, GpuError> {
        let per_chunk =
            (max_binding_bytes / std::mem::size_of::<RayPoint>() as u64).max(1) as usize;
        let n = self.points.len();
        Ok((0..n.div_ceil(per_chunk))
            .map(|c| c * per_chunk..((c + 1) * per_chunk).min(n))
            .collect())
    }

    /// Uploads the chunk's points, each with what the CPU derives for it (origin, tangent
    /// basis, the ray set's rotation, the primitive to skip); the scene goes up whole.
    fn dispatch(
        &self,
        range: &Range<usize>,
        gpu: &mut Dispatcher<'_>,
    ) -> Result<Vec<f32>, GpuError> {
        let scene = self.scene;
        let setup: Vec<RayPoint> = range
            .clone()
            .into_par_iter()
            .map(|i| {
                let f = scene.frame(
                    self.splat_radius,
                    i,
                    self.points[i],
                    self.normals[i],
                    self.seed,
                );
                RayPoint {
                    origin: f.origin.extend(f.t_min).to_array(),
                    normal: f.n.extend(f.rot.0).to_array(),
                    t1: f.t1.extend(f.rot.1).to_array(),
                    t2: f.t2.extend(f32::from_bits(f.skip)).to_array(),
                }
            })
            .collect();
        let order = &scene.bvh.order;
        let params = RayParams {
            t_max: self.radius,
            rays: self.rays as u32,
            points: range.len() as u32,
            groups_x: 0,
            splats: u32::from(matches!(scene.prims, Prims::Splats { .. })),
            prims: order.len() as u32,
            sheet_cos: cpu::SPLAT_SHEET_COS,
            near_scale: cpu::SPLAT_T_MIN,
        };
        // Storage bindings may not be empty: an empty scene still uploads one node and one
        // primitive (the kernel reads none when `prims` is 0).
        let dummy_order = [0u32];
        let dummy_prim = [Prim::zeroed()];
        let open: Vec<u32> = gpu
            .dispatch(
                "raycast",
                params,
                range.len() as u32,
                &[
                    Binding::Upload(bytemuck::cast_slice(&scene.bvh.nodes)),
                    Binding::Upload(bytemuck::cast_slice(if order.is_empty() {
                        &dummy_order
                    } else {
                        order
                    })),
                    Binding::Upload(bytemuck::cast_slice(if self.prims.is_empty() {
                        &dummy_prim
                    } else {
                        &self.prims
                    })),
                    Binding::Upload(bytemuck::cast_slice(&setup)),
                    Binding::Upload(bytemuck::cast_slice(&self.base)),
                    Binding::Output(range.len() as u64 * 4),
                ],
            )?
            .take()?;
        Ok(open.iter().map(|&o| o as f32 / self.rays as f32).collect())
    }

    /// The points went in input order.
    fn finish(
        self,
        parts: Vec<Vec<f32>>,
        _: &GpuContext,
        _: &mut GpuStats,
    ) -> Result<Vec<f32>, GpuError> {
        Ok(parts.concat())
    }
}
