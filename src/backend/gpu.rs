//! A wgpu adapter as a backend: the drivers of `gpu`, one per stage.

use std::sync::Arc;

use glam::Vec3;

use super::{Backend, BackendError, HorizonJob, PaperJob, PcaNormals, Ran, RaycastJob};
use crate::ao::horizon::HorizonAo;
use crate::ao::paper::PaperAo;
use crate::ao::raycast::RayAo;
use crate::gpu::{self, GpuContext, GpuError};
use crate::progress::Observer;

/// One GPU adapter's context.
pub struct Gpu {
    ctx: Arc<GpuContext>,
}

impl Gpu {
    pub fn new(ctx: Arc<GpuContext>) -> Gpu {
        Gpu { ctx }
    }
}

/// Bent normals are a CPU pass (the `bent_normals` effect asks the CPU for them).
fn no_bent_normals(wanted: bool) -> Result<(), BackendError> {
    if wanted {
        return Err(GpuError::Unsupported("bent normals".into()).into());
    }
    Ok(())
}

impl Backend for Gpu {
    fn describe(&self) -> String {
        self.ctx.describe()
    }

    fn adapter(&self) -> Option<String> {
        Some(self.ctx.adapter_name().to_string())
    }

    /// In input order; the points stay with the caller.
    fn pca_normals(
        &self,
        positions: &mut Vec<Vec3>,
        k: usize,
        observer: &dyn Observer,
    ) -> Result<Ran<PcaNormals>, BackendError> {
        let (pca, stats) = gpu::normals::pca_normals(&self.ctx, positions, k, observer)?;
        Ok(Ran {
            output: PcaNormals {
                grid: None,
                normals: pca.normals,
                neighbours: pca.neighbours,
                k: pca.k,
                cells: Some(pca.cells),
            },
            gpu: Some(stats),
        })
    }

    fn paper_ao(
        &self,
        job: &PaperJob<'_>,
        observer: &dyn Observer,
    ) -> Result<Ran<PaperAo>, BackendError> {
        let (output, stats) = gpu::paper::paper_ao(
            &self.ctx,
            job.grid,
            job.normals,
            job.radius,
            job.params,
            observer,
        )?;
        Ok(Ran {
            output,
            gpu: Some(stats),
        })
    }

    fn horizon_ao(
        &self,
        job: &HorizonJob<'_>,
        observer: &dyn Observer,
    ) -> Result<Ran<HorizonAo>, BackendError> {
        no_bent_normals(job.bent_normals)?;
        let (output, stats) = gpu::horizon::horizon_ao(
            &self.ctx,
            job.pyramid,
            job.normals,
            job.radius,
            job.sectors,
            observer,
        )?;
        Ok(Ran {
            output,
            gpu: Some(stats),
        })
    }

    fn raycast_ao(
        &self,
        job: &RaycastJob<'_>,
        observer: &dyn Observer,
    ) -> Result<Ran<RayAo>, BackendError> {
        no_bent_normals(job.bent_normals)?;
        let (output, stats) = gpu::raycast::raycast_ao(&self.ctx, job.scene, &job.rays, observer)?;
        Ok(Ran {
            output,
            gpu: Some(stats),
        })
    }
}
