//! The plan of a bake: which stages run, in which order, and the report they leave.
//!
//! A stage runs only when something needs it (SPEC section 8): `sample` only for mesh input,
//! `normals` only when the input has none or others are asked for, `index` whenever the
//! estimator needs neighbours, each effect only when asked for. [`Plan::new`] decides the list
//! from the input and the options; [`bake`] runs exactly that list, each stage a method of the
//! bake's state (`stages.rs`) timed by [`run_stage`] as a `tracing` span and an entry of the
//! [`Report`]. The runners in `run.rs` add `decode` before and `encode` after.
//!
//! Layer: above `backend` (where device work runs) and the estimators; below the CLI, the
//! service and the benches.

mod report;
mod run;
mod stages;
mod tiled;

use std::time::Instant;

use crate::ao::{AoError, Method};
use crate::backend::{BackendError, Backends};
use crate::geometry::sampling;
use crate::gpu::GpuError;
use crate::index::GridError;
use crate::io::IoError;
use crate::normals::NormalsMode;
use crate::options::{BakeOptions, OptionError};
use crate::progress::Observer;
use crate::sandbox::DecodeError;
use crate::scene::Scene;

pub use report::{
    AoReport, BentNormalsReport, DecodeReport, EncodeReport, IndexKind, IndexReport,
    MultibounceReport, NormalEstimator, NormalsReport, Occluders, Report, SampleReport, Stage,
    StageName, StageReport,
};
pub use run::{bake_bytes, bake_file, bake_to_bytes, Decoding};
pub use stages::Baked;
pub use tiled::{
    bake_file_tiled, needs_tiles, tiled_points, MemoryBudget, OutOfCoreError,
    IN_CORE_BYTES_PER_POINT, RESERVED_BYTES, TILE_BYTES_PER_POINT,
};

#[derive(Debug, thiserror::Error)]
pub enum BakeError {
    #[error(transparent)]
    Io(#[from] IoError),
    #[error(transparent)]
    Sampling(#[from] sampling::SamplingError),
    #[error("spatial index: {0}")]
    Grid(#[from] GridError),
    #[error("{0}")]
    Ao(#[from] AoError),
    /// The isolated decoder refused the model, hit a limit or crashed.
    #[error(transparent)]
    Decode(DecodeError),
    #[error("invalid option: {0}")]
    BadOption(#[from] OptionError),
    /// The input (or the sample count asked of a mesh) exceeds the caller's point limit.
    #[error("{points} points exceed the limit of {limit}")]
    TooManyPoints { points: usize, limit: usize },
    /// The CPU, which every device falls back on, reported a device failure.
    #[error("the device failed: {0}")]
    Device(#[source] GpuError),
    /// An out-of-core bake could not run (an input or option it does not take, a budget too
    /// small, a work file that could not be written).
    #[error(transparent)]
    OutOfCore(#[from] OutOfCoreError),
    /// A bug: an invariant of the plan broke (HTTP 500, never the client's fault).
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<BackendError> for BakeError {
    fn from(e: BackendError) -> BakeError {
        match e {
            BackendError::Ao(e) => BakeError::Ao(e),
            BackendError::Grid(e) => BakeError::Grid(e),
            BackendError::Device(e) => BakeError::Device(e),
        }
    }
}

/// What normals the bake will end up with, decided from the input and the options.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum NormalSource {
    /// Given (or interpolated from the mesh) and complete: no stage.
    Given,
    /// Given, with some zero ones to estimate.
    FillMissing,
    Pca,
    Paper,
}

impl NormalSource {
    /// The source for `mode`, when the input has normals (`given`) and all of them are
    /// usable (`complete`).
    fn of(mode: NormalsMode, given: bool, complete: bool) -> NormalSource {
        match mode {
            NormalsMode::Auto | NormalsMode::Keep if given && complete => NormalSource::Given,
            NormalsMode::Auto | NormalsMode::Keep if given => NormalSource::FillMissing,
            NormalsMode::Keep | NormalsMode::Auto | NormalsMode::Pca => NormalSource::Pca,
            NormalsMode::Paper => NormalSource::Paper,
        }
    }
}

/// The stages [`bake`] will run for this input, in order (without decode and encode).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Plan {
    pub stages: Vec<StageName>,
    normal_source: NormalSource,
}

impl Plan {
    pub fn new(scene: &Scene, opts: &BakeOptions) -> Plan {
        let mesh = scene.is_mesh();
        // Mesh samples always get a normal (interpolated or the face's); points have what the
        // file gave.
        let given = mesh || scene.normals.is_some();
        let complete = mesh
            || scene
                .normals
                .as_ref()
                .is_some_and(|ns| ns.iter().all(|n| n.length_squared() > 0.0));
        let normal_source = NormalSource::of(opts.normals, given, complete);
        let mut stages = Vec::new();
        if mesh {
            stages.push(StageName::Sample);
        }
        match normal_source {
            NormalSource::Given => stages.push(StageName::Index),
            // The paper's normals use the paper estimator's radius grid: build it first.
            NormalSource::Paper if opts.method == Method::Paper => {
                stages.extend([StageName::Index, StageName::Normals])
            }
            _ => stages.extend([StageName::Normals, StageName::Index]),
        }
        stages.push(StageName::Ao);
        stages.extend(opts.effects.list().map(StageName::Effect));
        Plan {
            stages,
            normal_source,
        }
    }
}

/// Runs `stage` as the named stage: a tracing span, the observer told, the time recorded
/// with the stage's own report.
fn run_stage<T>(
    report: &mut Report,
    name: StageName,
    observer: &dyn Observer,
    stage: impl FnOnce() -> Result<(T, Stage), BakeError>,
) -> Result<T, BakeError> {
    let span = tracing::info_span!("stage", name = name.as_str());
    let _entered = span.enter();
    observer.stage(name);
    if observer.cancelled() {
        return Err(AoError::Cancelled.into());
    }
    let start = Instant::now();
    let (out, stage) = stage()?;
    release_freed_memory();
    let seconds = start.elapsed().as_secs_f64();
    tracing::info!(seconds, "stage done");
    report.stages.push(StageReport { stage, seconds });
    Ok(out)
}

/// Gives the memory that a stage freed back to the system. glibc's allocator keeps freed
/// blocks below its mmap threshold, which rises with every large block freed (up to 32 MiB),
/// for reuse: at 10^7 points, 8 bytes a point of the index stage's buffers stayed resident
/// through the estimate (docs/benchmarks.md, "Memory per point"). Trimming once a stage is
/// over keeps the allocator's reuse inside a stage (a fixed threshold, which maps every large
/// block afresh, made a 300 000-point bake 5% slower).
fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns free memory of the allocator's heaps to the system.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Bakes AO into a decoded scene, following its [`Plan`], on the devices the options ask for.
///
/// The final shading (brightness times the input colour, one multiply a point) runs after
/// the last stage; the runners time it as part of `encode`.
pub fn bake(scene: Scene, opts: &BakeOptions, observer: &dyn Observer) -> Result<Baked, BakeError> {
    let mut report = Report::new(opts);
    let bake = bake_stages(scene, opts, stages::Devices::Select, observer, &mut report)?;
    Ok(bake.finish(report))
}

/// [`bake`] on the given backends instead of the ones the options would choose: for callers
/// that pin a device, and for tests that hand in a failing one.
pub fn bake_with(
    scene: Scene,
    opts: &BakeOptions,
    backends: &Backends,
    observer: &dyn Observer,
) -> Result<Baked, BakeError> {
    let mut report = Report::new(opts);
    let devices = stages::Devices::Given(backends);
    let bake = bake_stages(scene, opts, devices, observer, &mut report)?;
    Ok(bake.finish(report))
}

/// Runs the plan's stages, filling `report`; the state is left ready to finish.
fn bake_stages<'a>(
    scene: Scene,
    opts: &BakeOptions,
    devices: stages::Devices<'a>,
    observer: &'a dyn Observer,
    report: &mut Report,
) -> Result<stages::Bake<'a>, BakeError> {
    opts.validate()?;
    // Orientation trusts only an up axis someone named: the option's or the input's.
    let up_prior = opts.up.or(scene.up);
    // The ground's up axis: the option's, else the input's (USD's upAxis), else +Y.
    let opts = BakeOptions {
        up: Some(opts.up.or(scene.up).unwrap_or_default()),
        ..opts.clone()
    };
    let plan = Plan::new(&scene, &opts);
    let mut bake = stages::Bake::new(scene, opts, plan, observer, devices);
    bake.set_up_prior(up_prior);
    for stage in bake.stages() {
        bake.prepare(stage);
        run_stage(report, stage, observer, || Ok(((), bake.run(stage)?)))?;
    }
    report.points = bake.points();
    report.device = report
        .stage(StageName::Ao)
        .and_then(|s| s.stage.placement())
        .map_or_else(|| "cpu".to_string(), |p| p.describe.clone());
    if let Some((radius, spacing)) = bake.resolved() {
        report.params = report::params(bake.opts(), radius, spacing);
    }
    Ok(bake)
}
