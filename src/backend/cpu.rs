//! The CPU backend: the estimators and PCA of `ao` and `normals`, on rayon's pool.

use glam::Vec3;

use super::{Backend, BackendError, HorizonJob, PaperJob, PcaNormals, Ran, RaycastJob};
use crate::ao::horizon::HorizonAo;
use crate::ao::paper::PaperAo;
use crate::ao::raycast::RayAo;
use crate::index::spacing;
use crate::progress::Observer;

/// The CPU: always there, the fallback of every device.
#[derive(Debug, Clone, Copy, Default)]
pub struct Cpu;

impl Backend for Cpu {
    fn describe(&self) -> String {
        "cpu".into()
    }

    fn adapter(&self) -> Option<String> {
        None
    }

    /// In the k-nearest grid's order, which the orientation and the spacing then reuse; the
    /// grid takes the points.
    fn pca_normals(
        &self,
        positions: &mut Vec<Vec3>,
        k: usize,
        _observer: &dyn Observer,
    ) -> Result<Ran<PcaNormals>, BackendError> {
        let grid = spacing::knn_grid(positions, k)?;
        *positions = Vec::new();
        // The orientation reads the first GRAPH_K slots, the spacing the first at a positive
        // distance (or asks the grid again): fewer slots, the same results.
        let keep = crate::normals::orient::GRAPH_K;
        let pca = crate::normals::pca::pca_normals_keeping(&grid, k, keep);
        Ok(Ran::cpu(PcaNormals {
            grid: Some(grid),
            normals: pca.normals,
            neighbours: pca.neighbours,
            k: pca.k,
            cells: None,
        }))
    }

    fn paper_ao(
        &self,
        job: &PaperJob<'_>,
        observer: &dyn Observer,
    ) -> Result<Ran<PaperAo>, BackendError> {
        let r =
            crate::ao::paper::paper_ao(job.grid, job.normals, job.radius, job.params, observer)?;
        Ok(Ran::cpu(r))
    }

    fn horizon_ao(
        &self,
        job: &HorizonJob<'_>,
        observer: &dyn Observer,
    ) -> Result<Ran<HorizonAo>, BackendError> {
        let r = crate::ao::horizon::horizon_ao(
            job.pyramid,
            job.normals,
            job.radius,
            job.sectors,
            job.bent_normals,
            observer,
        )?;
        Ok(Ran::cpu(r))
    }

    fn raycast_ao(
        &self,
        job: &RaycastJob<'_>,
        observer: &dyn Observer,
    ) -> Result<Ran<RayAo>, BackendError> {
        let r = crate::ao::raycast::raycast_ao(job.scene, &job.rays, job.bent_normals, observer)?;
        Ok(Ran::cpu(r))
    }
}
