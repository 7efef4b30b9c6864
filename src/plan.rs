//! The plan of a bake: which stages run, in which order, and the report they leave.
//!
//! A stage runs only when something needs it (SPEC section 8): `sample` only for mesh input,
//! `normals` only when the input has none or others are asked for, `index` whenever the
//! estimator needs neighbours. `decode` and `encode` are run by [`bake_file`] (or the service)
//! around [`bake`]. Every stage is a `tracing` span and a timed entry of the [`Report`].

use std::path::Path;
use std::time::Instant;

use glam::{DVec3, Vec3, Vec4};
use serde::{Deserialize, Serialize};

use crate::ao::raycast::RayScene;
use crate::ao::{self, paper::PaperParams, AoError, Method};
use crate::effects;
use crate::geometry::{sampling, spacing};
use crate::gpu;
use crate::index::{Grid, GridError, Pyramid};
use crate::io::{self, DecodeLimits, IoError, PointAsset};
use crate::normals::{self, orient::orient_normals, NormalsMode};
use crate::options::{DeviceChoice, Effects, UpAxis};
use crate::progress::Observer;
use crate::sandbox::{DecodeError, DecodeJob, Decoder, Input};
use crate::scene::Scene;

/// Default multiple of the median spacing for the paper's neighbourhood radius.
pub const DEFAULT_PAPER_RADIUS_SCALE: f32 = 3.0;
/// Points sampled from a mesh when `--points` is not given.
pub const DEFAULT_MESH_POINTS: usize = 100_000;
/// Rays per point for `raycast` when `--rays` is not given.
pub const DEFAULT_RAYS: usize = 64;
/// Azimuth sectors for `horizon` when `--sectors` is not given.
pub const DEFAULT_SECTORS: usize = 8;
/// Default radius of horizon and raycast, as a fraction of the bounding-box diagonal.
pub const DEFAULT_SCENE_RADIUS: f32 = 0.25;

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
    BadOption(String),
    /// The input (or the sample count asked of a mesh) exceeds the caller's point limit.
    #[error("{points} points exceed the limit of {limit}")]
    TooManyPoints { points: usize, limit: usize },
}

/// How the neighbourhood radius is given.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RadiusSpec {
    /// World units.
    Absolute(f32),
    /// A multiple of the median nearest-neighbour spacing.
    Scale(f32),
}

/// Everything a bake needs to know besides the input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BakeOptions {
    pub method: Method,
    /// `None` takes the method's default.
    pub radius: Option<RadiusSpec>,
    /// AO intensity in [0, 1].
    pub value: f32,
    /// Points to sample from a mesh.
    pub points: Option<usize>,
    pub seed: u64,
    pub normals: NormalsMode,
    /// Neighbours per point for PCA normals.
    pub normals_k: usize,
    pub paper: PaperParams,
    /// Rays per point for `raycast`.
    pub rays: usize,
    /// Azimuth sectors for `horizon`.
    pub sectors: usize,
    pub effects: Effects,
    /// The ground effect's up axis; `None` follows the input (USD's `upAxis`), else +Y.
    pub up: Option<UpAxis>,
    pub device: DeviceChoice,
    /// Which GPU the bake may use: set by the caller (the service pins each worker's adapter),
    /// never by a request.
    #[serde(skip)]
    pub gpu: gpu::GpuAccess,
}

impl Default for BakeOptions {
    fn default() -> Self {
        BakeOptions {
            method: Method::default(),
            radius: None,
            value: 1.0,
            points: None,
            seed: 0,
            normals: NormalsMode::Auto,
            normals_k: normals::DEFAULT_PCA_K,
            paper: PaperParams::default(),
            rays: DEFAULT_RAYS,
            sectors: DEFAULT_SECTORS,
            effects: Effects::default(),
            up: None,
            device: DeviceChoice::Auto,
            gpu: gpu::GpuAccess::Preferred,
        }
    }
}

impl BakeOptions {
    /// Rejects options no bake can run with, before any work is done.
    pub fn validate(&self) -> Result<(), BakeError> {
        if !(0.0..=1.0).contains(&self.value) {
            return Err(BakeError::BadOption(format!(
                "value must be in [0, 1], got {}",
                self.value
            )));
        }
        match self.radius {
            Some(RadiusSpec::Absolute(r))
                if !(r > 0.0 && (r.is_finite() || self.method.allows_infinite_radius())) =>
            {
                return Err(BakeError::BadOption(format!(
                    "radius must be positive{} for the {} method, got {r}",
                    if self.method.allows_infinite_radius() {
                        ""
                    } else {
                        " and finite"
                    },
                    self.method.name()
                )));
            }
            Some(RadiusSpec::Scale(r)) if !(r > 0.0 && r.is_finite()) => {
                return Err(BakeError::BadOption(format!(
                    "radius must be positive and finite for the {} method, got {r}",
                    self.method.name()
                )));
            }
            _ => {}
        }
        if !(1..=65_536).contains(&self.rays) {
            return Err(BakeError::BadOption(format!(
                "rays must be in 1..=65536, got {}",
                self.rays
            )));
        }
        if !(1..=256).contains(&self.sectors) {
            return Err(BakeError::BadOption(format!(
                "sectors must be in 1..=256, got {}",
                self.sectors
            )));
        }
        if !(1..=crate::ao::paper::MAX_K_SMALLEST).contains(&self.paper.k_smallest) {
            return Err(BakeError::BadOption(format!(
                "k-smallest must be in 1..={}, got {}",
                crate::ao::paper::MAX_K_SMALLEST,
                self.paper.k_smallest
            )));
        }
        if self.points == Some(0) {
            return Err(BakeError::BadOption("points must be at least 1".into()));
        }
        if !(3..=64).contains(&self.normals_k) {
            return Err(BakeError::BadOption(format!(
                "normals-k must be in 3..=64, got {}",
                self.normals_k
            )));
        }
        Ok(())
    }
}

/// A stage of the plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StageName {
    Decode,
    Sample,
    Normals,
    Index,
    Ao,
    Effect(Effect),
    Encode,
}

/// An extra effect's stage (SPEC section 8).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Effect {
    BentNormals,
    Ground,
    Multibounce,
}

impl StageName {
    pub fn as_str(self) -> &'static str {
        match self {
            StageName::Decode => "decode",
            StageName::Sample => "sample",
            StageName::Normals => "normals",
            StageName::Index => "index",
            StageName::Ao => "ao",
            StageName::Effect(Effect::BentNormals) => "bent_normals",
            StageName::Effect(Effect::Ground) => "ground",
            StageName::Effect(Effect::Multibounce) => "multibounce",
            StageName::Encode => "encode",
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
        let normal_source = match opts.normals {
            NormalsMode::Auto | NormalsMode::Keep if given && complete => NormalSource::Given,
            NormalsMode::Auto | NormalsMode::Keep if given => NormalSource::FillMissing,
            NormalsMode::Keep | NormalsMode::Auto | NormalsMode::Pca => NormalSource::Pca,
            NormalsMode::Paper => NormalSource::Paper,
        };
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
        for (on, effect) in [
            (opts.effects.bent_normals, Effect::BentNormals),
            (opts.effects.ground, Effect::Ground),
            (opts.effects.multibounce, Effect::Multibounce),
        ] {
            if on {
                stages.push(StageName::Effect(effect));
            }
        }
        Plan {
            stages,
            normal_source,
        }
    }
}

/// One timed stage of the report, with stage-specific details.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageReport {
    pub name: String,
    pub seconds: f64,
    #[serde(flatten)]
    pub details: serde_json::Map<String, serde_json::Value>,
}

/// The report of SPEC section 8.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub method: String,
    pub device: String,
    pub points: usize,
    pub params: serde_json::Value,
    pub stages: Vec<StageReport>,
}

impl Report {
    fn new(opts: &BakeOptions) -> Report {
        Report {
            method: opts.method.name().to_string(),
            device: "cpu".to_string(),
            points: 0,
            params: serde_json::json!({}),
            stages: Vec::new(),
        }
    }

    /// Seconds of the named stage, if it ran.
    pub fn seconds(&self, name: &str) -> Option<f64> {
        self.stages
            .iter()
            .find(|s| s.name == name)
            .map(|s| s.seconds)
    }
}

/// The result of a bake: one entry per output point (input order for point input).
#[derive(Debug, Clone, PartialEq)]
pub struct Baked {
    pub origin: DVec3,
    pub positions: Vec<Vec3>,
    pub normals: Vec<Vec3>,
    /// Final linear RGBA: the input colour (white when none) times the brightness.
    pub colors: Vec<Vec4>,
    /// AO in [0, 1] before `value` is applied (for `paper`, t).
    pub ao: Vec<f32>,
    /// The `bent_normals` effect's directions, when asked for.
    pub bent_normals: Option<Vec<Vec3>>,
    pub report: Report,
}

impl Baked {
    pub fn asset<'a>(&'a self, extras: &'a serde_json::Value) -> PointAsset<'a> {
        PointAsset {
            origin: self.origin,
            positions: &self.positions,
            normals: &self.normals,
            colors: &self.colors,
            ao: &self.ao,
            bent_normals: self.bent_normals.as_deref(),
            extras,
        }
    }
}

/// Runs `f` as the named stage: a tracing span, the observer told, the time recorded.
fn run_stage<T>(
    report: &mut Report,
    name: StageName,
    observer: &dyn Observer,
    f: impl FnOnce(&mut serde_json::Map<String, serde_json::Value>) -> Result<T, BakeError>,
) -> Result<T, BakeError> {
    let span = tracing::info_span!("stage", name = name.as_str());
    let _entered = span.enter();
    observer.stage(name.as_str());
    if observer.cancelled() {
        return Err(AoError::Cancelled.into());
    }
    let start = Instant::now();
    let mut details = serde_json::Map::new();
    let out = f(&mut details)?;
    let seconds = start.elapsed().as_secs_f64();
    tracing::info!(seconds, "stage done");
    report.stages.push(StageReport {
        name: name.as_str().to_string(),
        seconds,
        details,
    });
    Ok(out)
}

/// Bakes AO into a decoded scene, following its [`Plan`].
pub fn bake(scene: Scene, opts: &BakeOptions, observer: &dyn Observer) -> Result<Baked, BakeError> {
    let mut report = Report::new(opts);
    bake_into(scene, opts, observer, &mut report)
}

fn bake_into(
    scene: Scene,
    opts: &BakeOptions,
    observer: &dyn Observer,
    report: &mut Report,
) -> Result<Baked, BakeError> {
    opts.validate()?;
    // The ground's up axis: the option's, else the input's (USD's upAxis), else +Y.
    let resolved;
    let opts = if opts.up.is_none() {
        resolved = BakeOptions {
            up: Some(scene.up.unwrap_or_default()),
            ..opts.clone()
        };
        &resolved
    } else {
        opts
    };
    let mut scene = scene;
    let plan = Plan::new(&scene, opts);
    let origin = scene.origin;
    // Scanner positions (E57) orient estimated normals; a mesh's samples have their own.
    let viewpoints = if scene.is_mesh() {
        None
    } else {
        scene.viewpoints.take()
    };

    // Sample (mesh input) or take the points as they are; raycast keeps the mesh to hit.
    let keep_mesh = opts.method == Method::Raycast || opts.effects.bent_normals;
    let (positions, given_normals, colors, mesh) = if scene.is_mesh() {
        let count = opts.points.unwrap_or(DEFAULT_MESH_POINTS);
        let s = run_stage(report, StageName::Sample, observer, |d| {
            let s = sampling::sample_mesh(&scene, count, opts.seed)?;
            d.insert("triangles".into(), scene.triangles.len().into());
            d.insert("points".into(), s.positions.len().into());
            Ok(s)
        })?;
        let mesh = if keep_mesh {
            Some((scene.positions, scene.triangles))
        } else {
            None
        };
        (s.positions, Some(s.normals), s.colors, mesh)
    } else {
        (scene.positions, scene.normals, scene.colors, None)
    };
    let n = positions.len();
    report.points = n;

    // The normals stage's k-nearest grid and lists, which the spacing reuses.
    let mut knn: Option<(Grid, Vec<u32>, usize)> = None;
    let mut normals: Vec<Vec3> = match (plan.normal_source, &given_normals) {
        (NormalSource::Given | NormalSource::FillMissing, Some(g)) => {
            g.iter().map(|v| v.normalize_or_zero()).collect()
        }
        _ => vec![Vec3::ZERO; n],
    };
    let mut index: Option<Index> = None;
    let mut spacing: Option<f32> = None;
    // Decided once, before the first stage that may run on the GPU (PCA normals, then the
    // estimator), so that opening the device (once per process) is timed as neither.
    let selection = gpu::select(opts.device, opts.method, n, opts.gpu);

    for stage in &plan.stages {
        match stage {
            StageName::Normals => run_stage(report, StageName::Normals, observer, |d| {
                match plan.normal_source {
                    NormalSource::Paper => {
                        let own;
                        let (grid, radius) = match &index {
                            Some(Index::Paper { grid, radius }) => (grid, *radius),
                            _ => {
                                // Another estimator: the paper's neighbourhood at its default.
                                let (r, _) =
                                    resolve_radius(&positions, opts, Method::Paper, knn.as_ref())?;
                                own = Grid::build(&positions, r)?;
                                (&own, r)
                            }
                        };
                        let (sorted, fallbacks) = normals::paper::paper_normals(grid, radius);
                        scatter(grid.order(), &sorted, &mut normals);
                        d.insert("estimator".into(), "paper".into());
                        d.insert("fallbacks".into(), fallbacks.into());
                    }
                    source => {
                        let fill = source == NormalSource::FillMissing;
                        if let gpu::Selection::Gpu(ctx) = &selection {
                            match gpu_pca_normals(
                                ctx,
                                &positions,
                                &mut normals,
                                fill,
                                opts,
                                observer,
                                d,
                            ) {
                                Ok(()) => return Ok(()),
                                // Bad parameters, a bad input or a cancel: the same on the CPU.
                                Err(gpu::GpuError::Ao(e)) => return Err(e.into()),
                                Err(gpu::GpuError::Grid(e)) => return Err(e.into()),
                                Err(e) => {
                                    tracing::warn!(error = %e, adapter = ctx.adapter_name(), "GPU normals failed: estimating them on the CPU");
                                    d.insert(
                                        "fallback".into(),
                                        format!("{e}: ran on the CPU").into(),
                                    );
                                }
                            }
                        } else if let gpu::Selection::Cpu { note: Some(note) } = &selection {
                            d.insert("fallback".into(), note.clone().into());
                        }
                        d.insert("device".into(), "cpu".into());
                        let t0 = Instant::now();
                        let grid = spacing::knn_grid(&positions, opts.normals_k)?;
                        let mut pca = normals::pca::pca_normals(&grid, opts.normals_k);
                        d.insert("pca_seconds".into(), t0.elapsed().as_secs_f64().into());
                        let fixed: Option<Vec<bool>> = fill.then(|| {
                            grid.order()
                                .iter()
                                .map(|&i| normals[i as usize] != Vec3::ZERO)
                                .collect()
                        });
                        if let Some(fixed) = &fixed {
                            for (j, &i) in grid.order().iter().enumerate() {
                                if fixed[j] {
                                    pca.normals[j] = normals[i as usize];
                                }
                            }
                            d.insert(
                                "estimated".into(),
                                fixed.iter().filter(|f| !**f).count().into(),
                            );
                        }
                        let t0 = Instant::now();
                        orient_normals(
                            grid.sorted_positions(),
                            &mut pca.normals,
                            &pca.neighbours,
                            pca.k,
                            fixed.as_deref(),
                        );
                        d.insert("orient_seconds".into(), t0.elapsed().as_secs_f64().into());
                        scatter(grid.order(), &pca.normals, &mut normals);
                        d.insert("estimator".into(), "pca".into());
                        d.insert("k".into(), opts.normals_k.into());
                        knn = Some((grid, pca.neighbours, pca.k));
                    }
                }
                if let Some(vp) = viewpoints.as_ref().filter(|v| v.len() == normals.len()) {
                    // Normals the input gave stay as they are.
                    let kept = |i: usize| {
                        plan.normal_source == NormalSource::FillMissing
                            && given_normals
                                .as_ref()
                                .is_some_and(|g| g.get(i).is_some_and(|n| *n != Vec3::ZERO))
                    };
                    let mut flipped = 0usize;
                    for (i, nrm) in normals.iter_mut().enumerate() {
                        let to_scanner = vp[i] - positions[i];
                        if !kept(i) && to_scanner.is_finite() && nrm.dot(to_scanner) < 0.0 {
                            *nrm = -*nrm;
                            flipped += 1;
                        }
                    }
                    d.insert("oriented".into(), "toward the scanner".into());
                    d.insert("flipped_toward_scanner".into(), flipped.into());
                }
                Ok(())
            })?,
            StageName::Index => {
                index = Some(run_stage(report, StageName::Index, observer, |d| {
                    let t0 = Instant::now();
                    let (radius, s) = resolve_radius(&positions, opts, opts.method, knn.as_ref())?;
                    // Nothing after the spacing reads the k-nearest grid and lists (k slots per
                    // point): free them before the estimator runs.
                    knn = None;
                    spacing = s;
                    d.insert("spacing_seconds".into(), t0.elapsed().as_secs_f64().into());
                    d.insert("radius".into(), radius.into());
                    if let Some(s) = s {
                        d.insert("spacing".into(), s.into());
                    }
                    let index = build_index(
                        opts.method,
                        &positions,
                        &normals,
                        mesh.as_ref(),
                        radius,
                        s,
                        d,
                    )?;
                    Ok(index)
                })?);
            }
            StageName::Ao | StageName::Effect(_) => {}
            StageName::Sample | StageName::Decode | StageName::Encode => {}
        }
    }

    let index = index
        .ok_or_else(|| BakeError::BadOption("internal: the plan has no index stage".into()))?;
    let radius = index.radius();
    report.params = serde_json::json!({
        "radius": if radius.is_finite() { serde_json::json!(radius) } else { serde_json::json!("inf") },
        "spacing": spacing,
        "radius_spec": opts.radius,
        "value": opts.value,
        "normals": opts.normals.name(),
        "seed": opts.seed,
        "points": opts.points,
        "effects": opts.effects.names(),
        "up": opts.up,
    });
    if let Some(params) = report.params.as_object_mut() {
        match opts.method {
            Method::Paper => {
                params.insert("plane_band".into(), serde_json::json!(opts.paper.band));
                params.insert("angle_max".into(), serde_json::json!(opts.paper.angle_max));
                params.insert("k_smallest".into(), opts.paper.k_smallest.into());
            }
            Method::Horizon => {
                params.insert("sectors".into(), opts.sectors.into());
            }
            Method::Raycast => {
                params.insert("rays".into(), opts.rays.into());
            }
        }
    }

    let mut device_used = None;
    let mut ao_values = run_stage(report, StageName::Ao, observer, |d| {
        if let gpu::Selection::Gpu(ctx) = &selection {
            let run = match &index {
                Index::Paper { grid, radius } => {
                    gpu::paper::paper_ao(ctx, grid, &normals, *radius, &opts.paper, observer).map(
                        |(r, stats)| {
                            paper_details(&r, d);
                            (r.t, stats)
                        },
                    )
                }
                Index::Raycast { scene, radius } => gpu::raycast::raycast_ao(
                    ctx, scene, &positions, &normals, *radius, opts.rays, opts.seed, observer,
                )
                .map(|(r, stats)| {
                    d.insert("rays_total".into(), (opts.rays * positions.len()).into());
                    (r.ao, stats)
                }),
                Index::Horizon { pyramid, radius } => gpu::horizon::horizon_ao(
                    ctx,
                    pyramid,
                    &positions,
                    &normals,
                    *radius,
                    opts.sectors,
                    observer,
                )
                .map(|(r, stats)| (r.ao, stats)),
            };
            match run {
                Ok((ao, stats)) => {
                    d.insert("device".into(), "gpu".into());
                    d.insert("adapter".into(), ctx.adapter_name().into());
                    d.insert("chunks".into(), stats.chunks.into());
                    d.insert("upload_seconds".into(), stats.upload_seconds.into());
                    d.insert("kernel_seconds".into(), stats.kernel_seconds.into());
                    d.insert("readback_seconds".into(), stats.readback_seconds.into());
                    device_used = Some(ctx.describe());
                    return Ok(ao);
                }
                // Bad parameters or a cancel would be the same on the CPU.
                Err(gpu::GpuError::Ao(e)) => return Err(e.into()),
                Err(e) => {
                    tracing::warn!(error = %e, adapter = ctx.adapter_name(), "GPU job failed: running it on the CPU");
                    d.insert("fallback".into(), format!("{e}: ran on the CPU").into());
                }
            }
        } else if let gpu::Selection::Cpu { note: Some(note) } = &selection {
            d.insert("fallback".into(), note.clone().into());
        }
        d.insert("device".into(), "cpu".into());
        estimate(&index, &positions, &normals, opts, false, observer, d).map(|(ao, _)| ao)
    })?;
    report.device = device_used.unwrap_or_else(|| "cpu".to_string());

    // Effects, each its own stage, in the order SPEC section 8 lists them.
    let mut bent_normals = None;
    if opts.effects.bent_normals {
        bent_normals = Some(run_stage(
            report,
            StageName::Effect(Effect::BentNormals),
            observer,
            |d| bent_normals_of(&index, &positions, &normals, opts, observer, d),
        )?);
    }
    if opts.effects.ground {
        run_stage(report, StageName::Effect(Effect::Ground), observer, |d| {
            let floor = mesh
                .as_ref()
                .map_or(positions.as_slice(), |m| m.0.as_slice());
            effects::ground(
                &index.view(),
                &positions,
                &normals,
                floor,
                &mut ao_values,
                opts,
                observer,
                d,
            )
        })?;
    }
    let albedo_bounce = opts.effects.multibounce;
    if albedo_bounce {
        run_stage(
            report,
            StageName::Effect(Effect::Multibounce),
            observer,
            |d| {
                d.insert("has_colours".into(), colors.is_some().into());
                Ok(())
            },
        )?;
    }

    let colors: Vec<Vec4> = ao_values
        .iter()
        .enumerate()
        .map(|(i, &a)| {
            let base = colors.as_ref().map_or(Vec4::ONE, |c| c[i]);
            if albedo_bounce {
                let ao3 = effects::multibounce(a, base.truncate());
                let b = ao3.map(|x| ao::brightness(x, opts.value));
                Vec4::new(base.x * b.x, base.y * b.y, base.z * b.z, 1.0)
            } else {
                let b = ao::brightness(a, opts.value);
                Vec4::new(base.x * b, base.y * b, base.z * b, 1.0)
            }
        })
        .collect();
    // Normals a stage could not orient or a file left at zero never reach the output.
    for nrm in &mut normals {
        *nrm = nrm.normalize_or(Vec3::Z);
    }
    Ok(Baked {
        origin,
        positions,
        normals,
        colors,
        ao: ao_values,
        bent_normals,
        report: report.clone(),
    })
}

/// PCA normals on the GPU (shaders/grid.wgsl and shaders/normals.wgsl), oriented on the CPU
/// as the CPU path orients its own; `normals` is written only when everything succeeded, so
/// a failure leaves it for the CPU path. `fill`: keep the non-zero given normals and orient the
/// estimated ones to agree with them.
fn gpu_pca_normals(
    ctx: &gpu::GpuContext,
    positions: &[Vec3],
    normals: &mut [Vec3],
    fill: bool,
    opts: &BakeOptions,
    observer: &dyn Observer,
    d: &mut Details,
) -> Result<(), gpu::GpuError> {
    let t0 = Instant::now();
    let (mut pca, stats) = gpu::normals::pca_normals(ctx, positions, opts.normals_k, observer)?;
    let pca_seconds = t0.elapsed().as_secs_f64();
    let fixed: Option<Vec<bool>> = fill.then(|| normals.iter().map(|n| *n != Vec3::ZERO).collect());
    if let Some(fixed) = &fixed {
        for (i, &keep) in fixed.iter().enumerate() {
            if keep {
                pca.normals[i] = normals[i];
            }
        }
        d.insert(
            "estimated".into(),
            fixed.iter().filter(|f| !**f).count().into(),
        );
    }
    let t0 = Instant::now();
    orient_normals(
        positions,
        &mut pca.normals,
        &pca.neighbours,
        pca.k,
        fixed.as_deref(),
    );
    d.insert("pca_seconds".into(), pca_seconds.into());
    d.insert("orient_seconds".into(), t0.elapsed().as_secs_f64().into());
    normals.copy_from_slice(&pca.normals);
    d.insert("estimator".into(), "pca".into());
    d.insert("k".into(), opts.normals_k.into());
    d.insert("device".into(), "gpu".into());
    d.insert("adapter".into(), ctx.adapter_name().into());
    d.insert("cells".into(), pca.cells.into());
    d.insert("chunks".into(), stats.chunks.into());
    d.insert("upload_seconds".into(), stats.upload_seconds.into());
    d.insert("kernel_seconds".into(), stats.kernel_seconds.into());
    d.insert("readback_seconds".into(), stats.readback_seconds.into());
    Ok(())
}

fn scatter(order: &[u32], sorted: &[Vec3], out: &mut [Vec3]) {
    for (j, &i) in order.iter().enumerate() {
        out[i as usize] = sorted[j];
    }
}

/// The radius of `method` in world units, and the median spacing when it was measured.
///
/// Defaults (SPEC section 6) never depend on the unit of length: the paper's method is a
/// neighbourhood method, `DEFAULT_PAPER_RADIUS_SCALE` spacings; horizon and raycast see
/// occluders at scene scale, `DEFAULT_SCENE_RADIUS` times the bounding-box diagonal.
fn resolve_radius(
    positions: &[Vec3],
    opts: &BakeOptions,
    method: Method,
    knn: Option<&(Grid, Vec<u32>, usize)>,
) -> Result<(f32, Option<f32>), BakeError> {
    // Horizon needs the spacing for its finest level whatever the radius; otherwise only a
    // radius given in spacings (or the paper's default) does.
    let needs_spacing = matches!(
        (opts.radius, method),
        (_, Method::Horizon) | (Some(RadiusSpec::Scale(_)), _) | (None, Method::Paper)
    );
    let spacing = if needs_spacing {
        match knn {
            Some((grid, neighbours, k)) => spacing::median_spacing_from_lists(
                positions,
                grid,
                spacing::KnnLists { neighbours, k: *k },
            ),
            None => spacing::median_spacing(positions, &spacing::knn_grid(positions, 8)?),
        }
    } else {
        None
    };
    // All points coincide: any radius gives the same (empty) neighbourhoods; use one that the
    // grid accepts.
    let unit = spacing.unwrap_or_else(|| {
        let scale = positions
            .first()
            .map_or(1.0, |p| p.abs().max_element())
            .max(1.0);
        scale * 1e-3
    });
    let diag = crate::geometry::diagonal(positions);
    let radius = match (opts.radius, method) {
        (Some(RadiusSpec::Absolute(r)), _) => r,
        (Some(RadiusSpec::Scale(s)), _) => s * unit,
        (None, Method::Paper) => DEFAULT_PAPER_RADIUS_SCALE * unit,
        (None, _) if diag > 0.0 => DEFAULT_SCENE_RADIUS * diag,
        (None, _) => unit,
    };
    Ok((radius, spacing))
}

/// What the index stage builds for each estimator.
enum Index {
    /// A grid of cell r for the paper's 3x3x3 neighbourhoods.
    Paper { grid: Grid, radius: f32 },
    /// The level-of-detail pyramid for scene-scale horizons.
    Horizon { pyramid: Pyramid, radius: f32 },
    /// Triangles (mesh input) or splats, in a BVH.
    Raycast { scene: RayScene, radius: f32 },
}

/// What the effects need to know of the index: the radius, and the rays' scene if any.
pub(crate) struct IndexRef<'a> {
    pub radius: f32,
    pub rays: Option<&'a RayScene>,
}

impl Index {
    fn view(&self) -> IndexRef<'_> {
        IndexRef {
            radius: self.radius(),
            rays: match self {
                Index::Raycast { scene, .. } => Some(scene),
                _ => None,
            },
        }
    }

    fn radius(&self) -> f32 {
        match self {
            Index::Paper { radius, .. }
            | Index::Horizon { radius, .. }
            | Index::Raycast { radius, .. } => *radius,
        }
    }
}

type Details = serde_json::Map<String, serde_json::Value>;

fn build_index(
    method: Method,
    positions: &[Vec3],
    normals: &[Vec3],
    mesh: Option<&(Vec<Vec3>, Vec<[u32; 3]>)>,
    radius: f32,
    spacing: Option<f32>,
    d: &mut Details,
) -> Result<Index, BakeError> {
    Ok(match method {
        Method::Paper => {
            let grid = Grid::build(positions, radius)?;
            d.insert("cells".into(), grid.cell_count().into());
            Index::Paper { grid, radius }
        }
        Method::Horizon => {
            let base = spacing.unwrap_or(radius.min(1.0));
            let pyramid = Pyramid::build(positions, base, radius)?;
            d.insert("levels".into(), pyramid.levels.len().into());
            Index::Horizon { pyramid, radius }
        }
        Method::Raycast => {
            let scene = ray_scene(positions, normals, mesh)?;
            d.insert(
                "occluders".into(),
                if scene.is_mesh() {
                    "triangles"
                } else {
                    "splats"
                }
                .into(),
            );
            d.insert("primitives".into(), scene.len().into());
            d.insert("bvh_nodes".into(), scene.nodes().into());
            Index::Raycast { scene, radius }
        }
    })
}

/// The input triangles when there are some, else splats over the points.
fn ray_scene(
    positions: &[Vec3],
    normals: &[Vec3],
    mesh: Option<&(Vec<Vec3>, Vec<[u32; 3]>)>,
) -> Result<RayScene, BakeError> {
    Ok(match mesh {
        Some((verts, tris)) => RayScene::triangles(verts, tris)?,
        None => RayScene::own_splats(positions, normals)?,
    })
}

/// Runs the estimator of `index`; bent normals too when `want_bent` (horizon and raycast).
fn estimate(
    index: &Index,
    positions: &[Vec3],
    normals: &[Vec3],
    opts: &BakeOptions,
    want_bent: bool,
    observer: &dyn Observer,
    d: &mut Details,
) -> Result<(Vec<f32>, Option<Vec<Vec3>>), BakeError> {
    Ok(match index {
        Index::Paper { grid, radius } => {
            let r = ao::paper::paper_ao(grid, normals, *radius, &opts.paper, observer)?;
            paper_details(&r, d);
            (r.t, None)
        }
        Index::Horizon { pyramid, radius } => {
            let r = ao::horizon::horizon_ao(
                pyramid,
                normals,
                *radius,
                opts.sectors,
                want_bent,
                observer,
            )?;
            (r.ao, r.bent_normals)
        }
        Index::Raycast { scene, radius } => {
            let r = ao::raycast::raycast_ao(
                scene, positions, normals, *radius, opts.rays, opts.seed, want_bent, observer,
            )?;
            d.insert("rays_total".into(), (opts.rays * positions.len()).into());
            (r.ao, r.bent_normals)
        }
    })
}

/// The paper estimator's report details, whichever device ran it.
fn paper_details(r: &ao::paper::PaperAo, d: &mut Details) {
    let open = r.theta.iter().filter(|t| t.is_none()).count();
    d.insert("open_points".into(), open.into());
    if let Some((lo, hi)) = r.range {
        d.insert("angle_min".into(), lo.into());
        d.insert("angle_max".into(), hi.into());
    }
}

/// The `bent_normals` effect: the estimator's mean open direction (horizon and raycast run a
/// second pass that tracks directions); the paper's method has none, so its bent normals come
/// from a horizon pass over the same neighbourhood radius.
fn bent_normals_of(
    index: &Index,
    positions: &[Vec3],
    normals: &[Vec3],
    opts: &BakeOptions,
    observer: &dyn Observer,
    d: &mut Details,
) -> Result<Vec<Vec3>, BakeError> {
    let pass = |index: &Index, d: &mut Details| {
        estimate(index, positions, normals, opts, true, observer, d)?
            .1
            .ok_or_else(|| BakeError::BadOption("internal: no bent normals".into()))
    };
    match index {
        Index::Paper { grid, radius } => {
            d.insert("from".into(), "horizon".into());
            let pyramid = Pyramid::build(positions, grid.cell_size() / 4.0, *radius)?;
            pass(
                &Index::Horizon {
                    pyramid,
                    radius: *radius,
                },
                d,
            )
        }
        other => pass(other, d),
    }
}

/// How the decode stage runs: in this process or in an isolated child ([`Decoder`]), within
/// which limits. The service isolates every job; the CLI isolates unless told not to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Decoding {
    pub decoder: Decoder,
    pub limits: DecodeLimits,
}

impl Decoding {
    /// In this process, without limits: for embedding and benchmarks of the bake itself.
    pub fn in_process() -> Decoding {
        Decoding {
            decoder: Decoder::InProcess,
            limits: DecodeLimits::UNLIMITED,
        }
    }
}

/// Decodes `bytes`, bakes them and encodes the asset: the whole job of the service, with the
/// report of every stage (`decode` to `encode`). `base_dir` resolves external buffers of a
/// `.gltf` (the service passes `None`: a request holds one file). A job of more points than
/// `decoding.limits` allows (the input's, or the samples asked of a mesh) is refused right after
/// decoding, before any per-point stage allocates.
pub fn bake_bytes(
    bytes: &[u8],
    in_format: io::InputFormat,
    base_dir: Option<&Path>,
    out_format: io::OutputFormat,
    opts: &BakeOptions,
    decoding: &Decoding,
    observer: &dyn Observer,
) -> Result<(Vec<u8>, Report), BakeError> {
    let job = DecodeJob {
        input: Input::Bytes(bytes),
        format: in_format,
        base_dir,
        limits: decoding.limits,
    };
    bake_and_encode(&job, &decoding.decoder, opts, observer, |asset| {
        let out = io::write_bytes(asset, out_format)?;
        let len = out.len();
        Ok((out, len))
    })
}

/// The decode stage: the scene, and the stage's details.
fn decode_stage(
    job: &DecodeJob<'_>,
    decoder: &Decoder,
    opts: &BakeOptions,
    observer: &dyn Observer,
    report: &mut Report,
) -> Result<Scene, BakeError> {
    run_stage(report, StageName::Decode, observer, |d| {
        let s = decoder.decode(job, observer).map_err(|e| match e {
            DecodeError::Io(e) => BakeError::Io(e),
            DecodeError::Cancelled => BakeError::Ao(AoError::Cancelled),
            e => BakeError::Decode(e),
        })?;
        let points = if s.is_mesh() {
            opts.points.unwrap_or(DEFAULT_MESH_POINTS)
        } else {
            s.len()
        };
        let limit = job.limits.max_points;
        if points > limit {
            return Err(BakeError::TooManyPoints { points, limit });
        }
        d.insert("isolated".into(), decoder.is_isolated().into());
        d.insert("vertices".into(), s.len().into());
        d.insert("triangles".into(), s.triangles.len().into());
        Ok(s)
    })
}

/// Decodes, bakes and hands the asset to `encode`, which returns what it made and its size in
/// bytes (for the report's `encode` stage).
fn bake_and_encode<T>(
    job: &DecodeJob<'_>,
    decoder: &Decoder,
    opts: &BakeOptions,
    observer: &dyn Observer,
    encode: impl FnOnce(&PointAsset<'_>) -> Result<(T, usize), IoError>,
) -> Result<(T, Report), BakeError> {
    opts.validate()?;
    let mut report = Report::new(opts);
    let scene = decode_stage(job, decoder, opts, observer, &mut report)?;
    let baked = bake_into(scene, opts, observer, &mut report)?;
    let mut report = baked.report.clone();
    observer.stage(StageName::Encode.as_str());
    if observer.cancelled() {
        return Err(AoError::Cancelled.into());
    }
    let start = Instant::now();
    let span = tracing::info_span!("stage", name = "encode");
    let entered = span.enter();
    // The encode stage's own time cannot be inside the file it writes; the report embedded in
    // the asset lists the stages up to the last effect, the returned report includes encode.
    let extras = serde_json::to_value(&report).map_err(|e| BakeError::BadOption(e.to_string()))?;
    let (out, len) = encode(&baked.asset(&extras))?;
    let seconds = start.elapsed().as_secs_f64();
    tracing::info!(seconds, "stage done");
    drop(entered);
    report.stages.push(StageReport {
        name: StageName::Encode.as_str().into(),
        seconds,
        details: serde_json::Map::from_iter([("bytes".to_string(), len.into())]),
    });
    Ok((out, report))
}

/// Reads `input`, bakes it and writes `output` atomically (a temporary file renamed into
/// place, so a failed bake leaves no partial file). The decode stage's time includes the read,
/// the encode stage's the write. A `.gltf` output is JSON with its buffer in a separate `.bin`
/// beside it (same stem), both written in full before either is renamed into place.
pub fn bake_file(
    input: &Path,
    output: &Path,
    opts: &BakeOptions,
    decoding: &Decoding,
    observer: &dyn Observer,
) -> Result<Report, BakeError> {
    opts.validate()?;
    let out_format = io::OutputFormat::from_path(output)?;
    let in_format = io::InputFormat::from_path(input)?;
    io::check_output_path(output)?;
    let job = DecodeJob {
        input: Input::File(input),
        format: in_format,
        base_dir: input.parent(),
        limits: decoding.limits,
    };
    let decoder = &decoding.decoder;
    let start;
    let mut report;
    if out_format == io::OutputFormat::Gltf {
        let stem = output
            .file_stem()
            .and_then(|s| s.to_str())
            .filter(|s| !s.is_empty())
            .unwrap_or("asset");
        let bin_name = format!("{stem}.bin");
        let bin_path = output.with_file_name(&bin_name);
        let ((json, bin), r) = bake_and_encode(&job, decoder, opts, observer, |asset| {
            let (json, bin) = io::gltf_out::write_gltf_external(asset, &bin_name)?;
            let len = json.len() + bin.len();
            Ok(((json, bin), len))
        })?;
        report = r;
        start = Instant::now();
        io::write_atomic_all(&[(output, &json), (&bin_path, &bin)])?;
    } else {
        let (out, r) = bake_and_encode(&job, decoder, opts, observer, |asset| {
            let out = io::write_bytes(asset, out_format)?;
            let len = out.len();
            Ok((out, len))
        })?;
        report = r;
        start = Instant::now();
        io::write_atomic(output, &out)?;
    }
    if let Some(encode) = report.stages.last_mut() {
        encode.seconds += start.elapsed().as_secs_f64();
    }
    Ok(report)
}
