//! Backends: where the stages that can run on a device run.
//!
//! The CPU (rayon) and each wgpu adapter implement one trait, [`Backend`], for the work a
//! device can take: PCA normals and the three estimators. [`Backends`] pairs the backend a job
//! was given with the CPU, and [`Backends::run`] is the one place that decides what a failure
//! means: a device failure (lost device, out of memory, a job too large for its buffers) runs
//! the work again on the CPU and says so in the stage's [`Placement`]; a domain error (bad
//! parameters, a cancel, an input no grid can hold) would be the same on any device and is
//! passed on.
//!
//! Layer: above `gpu` and the CPU estimators, below `plan`. A test can hand the plan its own
//! backend (one that fails, say) through [`Backends::new`].

mod cpu;
mod gpu;
mod select;

use std::sync::Arc;

use glam::Vec3;
use serde::{Deserialize, Serialize};

use crate::ao::horizon::HorizonAo;
use crate::ao::paper::{PaperAo, PaperParams};
use crate::ao::raycast::{RayAo, RayJob, RayScene};
use crate::ao::AoError;
use crate::gpu::{GpuError, GpuStats};
use crate::index::{Grid, GridError, Pyramid};
use crate::progress::Observer;

pub use cpu::Cpu;
pub use gpu::Gpu;
pub use select::{auto_min_points, has_kernel, select, AUTO_MIN_POINTS};

/// Why work failed on a backend.
#[derive(Debug, Clone, thiserror::Error)]
pub enum BackendError {
    /// The estimator refused its parameters, or the job was cancelled: the same on any device.
    #[error(transparent)]
    Ao(#[from] AoError),
    /// The input cannot be indexed (empty, non-finite): the same on any device.
    #[error(transparent)]
    Grid(#[from] GridError),
    /// The device failed; the work may run elsewhere.
    #[error(transparent)]
    Device(GpuError),
}

impl From<GpuError> for BackendError {
    /// The one classification of GPU errors: the estimator's and the grid's own errors are
    /// domain errors, everything else is the device's.
    fn from(e: GpuError) -> BackendError {
        match e {
            GpuError::Ao(e) => BackendError::Ao(e),
            GpuError::Grid(e) => BackendError::Grid(e),
            e => BackendError::Device(e),
        }
    }
}

/// Unoriented PCA normals and the k-nearest lists they came from.
#[derive(Debug, Clone)]
pub struct PcaNormals {
    /// The k-nearest grid the CPU searched: when set, `normals` and `neighbours` are in its
    /// order (`grid.order()[j]` is the input index of entry j) and the spacing reuses it;
    /// when `None`, both are in input order.
    pub grid: Option<Grid>,
    pub normals: Vec<Vec3>,
    /// `k` slots per point, indices in the same order as `normals`; `u32::MAX` when unused.
    pub neighbours: Vec<u32>,
    pub k: usize,
    /// Occupied cells of the device's own grid, when it reports them.
    pub cells: Option<usize>,
}

/// The paper estimator's job.
#[derive(Debug, Clone, Copy)]
pub struct PaperJob<'a> {
    pub grid: &'a Grid,
    /// Normals in input order.
    pub normals: &'a [Vec3],
    pub radius: f32,
    pub params: &'a PaperParams,
}

/// The horizon estimator's job.
#[derive(Debug, Clone, Copy)]
pub struct HorizonJob<'a> {
    pub pyramid: &'a Pyramid,
    pub normals: &'a [Vec3],
    pub radius: f32,
    pub sectors: usize,
    /// Track the mean open direction too (only the CPU does).
    pub bent_normals: bool,
}

/// The raycast estimator's job.
#[derive(Debug, Clone, Copy)]
pub struct RaycastJob<'a> {
    pub scene: &'a RayScene,
    pub rays: RayJob<'a>,
    /// Track the mean open direction too (only the CPU does).
    pub bent_normals: bool,
}

/// What a backend produced, and what its device measured.
#[derive(Debug, Clone)]
pub struct Ran<T> {
    pub output: T,
    pub gpu: Option<GpuStats>,
}

impl<T> Ran<T> {
    fn cpu(output: T) -> Ran<T> {
        Ran { output, gpu: None }
    }
}

/// A device that can run the stages a device can run.
pub trait Backend: Send + Sync {
    /// The device for reports: `cpu`, or `gpu (<adapter>, <api>)`.
    fn describe(&self) -> String;
    /// The adapter's name, for a GPU.
    fn adapter(&self) -> Option<String>;
    /// PCA normals of every point from its `k` nearest neighbours (itself included). A
    /// backend that holds the points in a grid of its own ([`PcaNormals::grid`]) takes them,
    /// leaving `positions` empty, so that they are not resident twice through the stage.
    fn pca_normals(
        &self,
        positions: &mut Vec<Vec3>,
        k: usize,
        observer: &dyn Observer,
    ) -> Result<Ran<PcaNormals>, BackendError>;
    fn paper_ao(
        &self,
        job: &PaperJob<'_>,
        observer: &dyn Observer,
    ) -> Result<Ran<PaperAo>, BackendError>;
    fn horizon_ao(
        &self,
        job: &HorizonJob<'_>,
        observer: &dyn Observer,
    ) -> Result<Ran<HorizonAo>, BackendError>;
    fn raycast_ao(
        &self,
        job: &RaycastJob<'_>,
        observer: &dyn Observer,
    ) -> Result<Ran<RayAo>, BackendError>;
}

/// What a GPU run measured, as the report shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GpuRun {
    pub chunks: usize,
    pub upload_seconds: f64,
    pub kernel_seconds: f64,
    pub readback_seconds: f64,
}

impl From<GpuStats> for GpuRun {
    fn from(s: GpuStats) -> GpuRun {
        GpuRun {
            chunks: s.chunks,
            upload_seconds: s.upload_seconds,
            kernel_seconds: s.kernel_seconds,
            readback_seconds: s.readback_seconds,
        }
    }
}

/// Where a stage's device work ran, for its report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Placement {
    /// `cpu` or `gpu`.
    pub device: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adapter: Option<String>,
    #[serde(flatten, default, skip_serializing_if = "Option::is_none")]
    pub gpu: Option<GpuRun>,
    /// Why the work ran on the CPU although a GPU was asked for or failed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fallback: Option<String>,
    /// The device as the report's top-level `device` names it.
    #[serde(skip)]
    pub describe: String,
}

/// The backend a job was given, and the CPU to fall back on.
#[derive(Clone)]
pub struct Backends {
    primary: Arc<dyn Backend>,
    cpu: Arc<dyn Backend>,
    /// Why the primary is the CPU although a GPU was asked for.
    note: Option<String>,
}

impl std::fmt::Debug for Backends {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Backends")
            .field("primary", &self.primary.describe())
            .field("note", &self.note)
            .finish()
    }
}

impl Backends {
    /// `primary` first, the CPU when its device fails.
    pub fn new(primary: Arc<dyn Backend>) -> Backends {
        Backends {
            primary,
            cpu: Arc::new(Cpu),
            note: None,
        }
    }

    /// The CPU alone; `note` says why when a GPU was asked for.
    pub fn cpu_only(note: Option<String>) -> Backends {
        Backends {
            primary: Arc::new(Cpu),
            cpu: Arc::new(Cpu),
            note,
        }
    }

    /// The backend device work tries first.
    pub fn primary(&self) -> &dyn Backend {
        self.primary.as_ref()
    }

    /// Why the primary is the CPU although a GPU was asked for.
    pub fn note(&self) -> Option<&str> {
        self.note.as_deref()
    }

    /// The CPU backend, for work only the CPU does.
    pub fn cpu(&self) -> &dyn Backend {
        self.cpu.as_ref()
    }

    /// Runs `work` on the primary backend; when its device fails, warns and runs it on the
    /// CPU, noting why. Domain errors are returned as they are.
    pub fn run<T>(
        &self,
        what: &str,
        mut work: impl FnMut(&dyn Backend) -> Result<Ran<T>, BackendError>,
    ) -> Result<(T, Placement), BackendError> {
        let primary = self.primary.as_ref();
        let fallback = match work(primary) {
            Ok(ran) => return Ok((ran.output, placement(primary, ran.gpu, self.note.clone()))),
            Err(BackendError::Device(e)) => {
                let device = primary.describe();
                tracing::warn!(error = %e, device, "{what} failed on the device: running it on the CPU");
                format!("{e}: ran on the CPU")
            }
            Err(e) => return Err(e),
        };
        let ran = work(self.cpu())?;
        Ok((ran.output, placement(self.cpu(), ran.gpu, Some(fallback))))
    }
}

fn placement(backend: &dyn Backend, gpu: Option<GpuStats>, fallback: Option<String>) -> Placement {
    let adapter = backend.adapter();
    Placement {
        device: if adapter.is_some() { "gpu" } else { "cpu" }.to_string(),
        adapter,
        gpu: gpu.map(GpuRun::from),
        fallback,
        describe: backend.describe(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::progress::Silent;

    /// A device that fails every job the way a lost GPU does, or with a domain error.
    struct Failing(BackendError);

    impl Backend for Failing {
        fn describe(&self) -> String {
            "gpu (failing, test)".into()
        }
        fn adapter(&self) -> Option<String> {
            Some("failing".into())
        }
        fn pca_normals(
            &self,
            _: &mut Vec<Vec3>,
            _: usize,
            _: &dyn Observer,
        ) -> Result<Ran<PcaNormals>, BackendError> {
            Err(self.0.clone())
        }
        fn paper_ao(
            &self,
            _: &PaperJob<'_>,
            _: &dyn Observer,
        ) -> Result<Ran<PaperAo>, BackendError> {
            Err(self.0.clone())
        }
        fn horizon_ao(
            &self,
            _: &HorizonJob<'_>,
            _: &dyn Observer,
        ) -> Result<Ran<HorizonAo>, BackendError> {
            Err(self.0.clone())
        }
        fn raycast_ao(
            &self,
            _: &RaycastJob<'_>,
            _: &dyn Observer,
        ) -> Result<Ran<RayAo>, BackendError> {
            Err(self.0.clone())
        }
    }

    fn cloud() -> Vec<Vec3> {
        (0..200)
            .map(|i| {
                Vec3::new(
                    (i % 20) as f32 * 0.1,
                    ((i * 7) % 5) as f32 * 0.01,
                    (i / 20) as f32 * 0.1,
                )
            })
            .collect()
    }

    #[test]
    fn a_device_failure_runs_on_the_cpu_with_a_note() {
        let lost = BackendError::from(GpuError::Lost("test".into()));
        let b = Backends::new(Arc::new(Failing(lost)));
        let mut points = cloud();
        let n = points.len();
        let (pca, placed) = b
            .run("normals", |be| be.pca_normals(&mut points, 8, &Silent))
            .unwrap();
        assert_eq!(pca.normals.len(), n);
        assert_eq!(placed.device, "cpu");
        assert!(placed.fallback.unwrap().contains("lost"));
        assert_eq!(placed.describe, "cpu");
    }

    #[test]
    fn a_domain_error_is_not_retried() {
        for e in [
            BackendError::from(GpuError::Ao(AoError::Cancelled)),
            BackendError::from(GpuError::Ao(AoError::BadParameter("k".into()))),
        ] {
            let b = Backends::new(Arc::new(Failing(e.clone())));
            let mut points = cloud();
            let got = b.run("normals", |be| be.pca_normals(&mut points, 8, &Silent));
            let got = got.unwrap_err();
            assert!(matches!(got, BackendError::Ao(_)), "{got}");
            assert_eq!(got.to_string(), e.to_string());
        }
    }

    #[test]
    fn the_cpu_alone_keeps_its_note() {
        let b = Backends::cpu_only(Some("no adapter: ran on the CPU".into()));
        let mut points = cloud();
        let (_, placed) = b
            .run("normals", |be| be.pca_normals(&mut points, 8, &Silent))
            .unwrap();
        assert_eq!(placed.device, "cpu");
        assert_eq!(
            placed.fallback.as_deref(),
            Some("no adapter: ran on the CPU")
        );
        assert!(placed.gpu.is_none() && placed.adapter.is_none());
    }
}
