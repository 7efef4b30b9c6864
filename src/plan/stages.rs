//! The stages between decode and encode, each a method of [`Bake`]: the state one bake's
//! stages share, filled in as they run. A stage reads what earlier stages left and returns
//! its typed report; [`Bake::run`] is the dispatch the plan's stage list drives.

use std::time::Instant;

use glam::{DVec3, Vec3, Vec4};

use super::report::*;
use super::{BakeError, NormalSource, Plan};
use crate::ao::raycast::{RayJob, RayScene};
use crate::ao::{self, Method};
use crate::backend::{Backend, Backends, Cpu, HorizonJob, PaperJob, PcaNormals, RaycastJob};
use crate::effects::{self, GroundJob, GroundReport};
use crate::geometry::sampling;
use crate::index::grid::to_input_order;
use crate::index::spacing;
use crate::index::{CellOrder, Grid, Pyramid};
use crate::io::{InputData, PointAsset, WriteOptions};
use crate::normals::{
    self,
    orient::{orient_on_graph, NeighbourGraph},
};
use crate::options::{BakeOptions, Effect, RadiusSpec, DEFAULT_MESH_POINTS};
use crate::options::{
    DEFAULT_PAPER_RADIUS_SCALE, DEFAULT_SCAN_RADIUS_METRES, DEFAULT_SCENE_RADIUS,
};
use crate::progress::Observer;
use crate::scene::{LasSource, Scene, UpAxis};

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
    /// The up axis the bake used (`--up`, else the input's, else +Y).
    pub up: UpAxis,
    /// How the asset is to be written (colour depth, LAS shade).
    pub write: WriteOptions,
    /// The input's colours before shading (linear RGBA), when it had colours: a LAS output
    /// writes them as its RGB unless asked for the shade.
    pub input_colors: Option<Vec<Vec4>>,
    /// A LAS/LAZ input's own records, carried from decode to encode so that a LAS/LAZ output
    /// keeps every dimension; `None` for other inputs and for meshes (whose sampled points
    /// have no records).
    pub las: Option<Box<LasSource>>,
    /// Metres per unit the input declared (USD), which a USD output declares too.
    pub meters_per_unit: Option<f64>,
    pub report: Report,
}

impl Baked {
    /// What of the input a writer may keep beside the asset ([`crate::io::write_bytes_with`]).
    pub fn input(&self) -> InputData<'_> {
        InputData {
            colors: self.input_colors.as_deref(),
            las: self.las.as_deref(),
            meters_per_unit: self.meters_per_unit,
        }
    }

    pub fn asset<'a>(&'a self, extras: &'a serde_json::Value) -> PointAsset<'a> {
        PointAsset {
            origin: self.origin,
            positions: &self.positions,
            normals: &self.normals,
            colors: &self.colors,
            ao: &self.ao,
            bent_normals: self.bent_normals.as_deref(),
            up: self.up,
            extras,
            write: self.write,
        }
    }
}

/// A mesh kept for the stages that hit it (raycast's occluders, the ground's lowest point).
struct Mesh {
    vertices: Vec<Vec3>,
    triangles: Vec<[u32; 3]>,
}

/// The median spacing that the normals stage read off its k-nearest lists before freeing
/// them, and the seconds it took.
#[derive(Clone, Copy)]
struct KnnSpacing {
    spacing: Option<f32>,
    seconds: f64,
}

/// What the index stage builds for each estimator.
enum Index {
    /// A grid of cell r for the paper's 3x3x3 neighbourhoods.
    Paper { grid: Grid },
    /// The level-of-detail pyramid for scene-scale horizons. It holds the points (the bake's
    /// own positions are empty) until [`Bake::reclaim_positions`].
    Horizon { pyramid: Pyramid },
    /// Triangles (mesh input) or splats, in a BVH.
    Raycast { scene: RayScene },
}

/// Where device work runs: given by the caller, or chosen once the point count is known.
pub(super) enum Devices<'a> {
    Given(&'a Backends),
    Select,
}

/// One bake's state.
pub(super) struct Bake<'a> {
    opts: BakeOptions,
    plan: Plan,
    observer: &'a dyn Observer,
    devices: Devices<'a>,
    selected: Option<Backends>,
    /// A mesh input until the sample stage turns it into points.
    unsampled: Option<Scene>,
    origin: DVec3,
    /// In input order; empty while the horizon index holds them ([`Index::Horizon`]).
    positions: Vec<Vec3>,
    /// How many points the stages after `sample` work on.
    points: usize,
    /// The input's own normals, kept only where the normals stage fills the missing ones.
    given_normals: Option<Vec<Vec3>>,
    colors: Option<Vec<Vec4>>,
    mesh: Option<Mesh>,
    /// Scanner positions (E57), which estimated normals are turned toward.
    viewpoints: Option<Vec<Vec3>>,
    /// A LAS/LAZ input's records, untouched until encode.
    las: Option<Box<LasSource>>,
    /// The input's declared unit: caps the default radius of scans, and is written out.
    meters_per_unit: Option<f64>,
    /// The up axis the user or the input named (none for glTF's mere convention): the side
    /// orientation turns open sheets to.
    up_prior: Option<UpAxis>,
    normals: Vec<Vec3>,
    knn_spacing: Option<KnnSpacing>,
    index: Option<Index>,
    /// The radius the index stage resolved (the index's, and the effects' after it).
    radius: Option<f32>,
    spacing: Option<f32>,
    ao: Vec<f32>,
    bent_normals: Option<Vec<Vec3>>,
    /// The `multibounce` effect's per-channel AO.
    multibounce: Option<Vec<Vec3>>,
}

impl<'a> Bake<'a> {
    pub(super) fn new(
        scene: Scene,
        opts: BakeOptions,
        plan: Plan,
        observer: &'a dyn Observer,
        devices: Devices<'a>,
    ) -> Bake<'a> {
        let mut bake = Bake {
            opts,
            plan,
            observer,
            devices,
            selected: None,
            unsampled: None,
            origin: scene.origin,
            positions: Vec::new(),
            points: 0,
            given_normals: None,
            colors: None,
            mesh: None,
            viewpoints: None,
            las: None,
            normals: Vec::new(),
            knn_spacing: None,
            index: None,
            radius: None,
            spacing: None,
            ao: Vec::new(),
            bent_normals: None,
            multibounce: None,
            meters_per_unit: scene.meters_per_unit,
            up_prior: None,
        };
        if scene.is_mesh() {
            bake.unsampled = Some(scene);
        } else {
            bake.viewpoints = scene.viewpoints;
            bake.las = scene.las;
            bake.set_points(scene.positions, scene.normals, scene.colors);
        }
        bake
    }

    /// Points to bake, and the normals the plan starts from: the given ones, else none yet.
    fn set_points(
        &mut self,
        positions: Vec<Vec3>,
        normals: Option<Vec<Vec3>>,
        colors: Option<Vec<Vec4>>,
    ) {
        // The given normals are kept beside the working ones only where the normals stage
        // fills the missing ones (which ones were given is read after): 12 bytes a point.
        (self.normals, self.given_normals) = match (self.plan.normal_source, normals) {
            (NormalSource::Given, Some(mut given)) => {
                given.iter_mut().for_each(|v| *v = v.normalize_or_zero());
                (given, None)
            }
            (NormalSource::FillMissing, Some(given)) => (
                given.iter().map(|v| v.normalize_or_zero()).collect(),
                Some(given),
            ),
            // Made by the normals stage once its own buffers are freed ([`to_input_order`]).
            _ => (Vec::new(), None),
        };
        self.points = positions.len();
        self.positions = positions;
        self.colors = colors;
    }

    /// Orient estimated normals to face `up` where a component's normals face down.
    pub(super) fn set_up_prior(&mut self, up: Option<UpAxis>) {
        self.up_prior = up;
    }

    /// The options, the up axis resolved.
    pub(super) fn opts(&self) -> &BakeOptions {
        &self.opts
    }

    /// The stages to run, in order.
    pub(super) fn stages(&self) -> Vec<StageName> {
        self.plan.stages.clone()
    }

    /// Points the stages after `sample` work on.
    pub(super) fn points(&self) -> usize {
        self.points
    }

    /// The positions back from the horizon index, which holds them from the index stage on
    /// (so that they are not resident twice while the levels and the estimate are); the
    /// index is freed. Nothing when the bake holds them.
    fn reclaim_positions(&mut self) {
        if self.positions.is_empty() && matches!(self.index, Some(Index::Horizon { .. })) {
            if let Some(Index::Horizon { pyramid, .. }) = self.index.take() {
                self.positions = pyramid.into_points();
            }
        }
    }

    /// The backends, chosen once before the first stage that may use a device, so that
    /// opening the device (once per process) is timed as no stage.
    pub(super) fn prepare(&mut self, stage: StageName) {
        let uses_device = matches!(stage, StageName::Normals | StageName::Ao);
        if uses_device && self.selected.is_none() {
            let o = &self.opts;
            self.selected = Some(match &self.devices {
                Devices::Given(b) => (*b).clone(),
                Devices::Select => crate::backend::select(o.device, o.method, self.points(), o.gpu),
            });
        }
    }

    fn backends(&self) -> Result<&Backends, BakeError> {
        self.selected
            .as_ref()
            .ok_or_else(|| BakeError::Internal("no backends chosen before a device stage".into()))
    }

    fn radius(&self) -> Result<f32, BakeError> {
        self.radius
            .ok_or_else(|| BakeError::Internal("the plan has no index stage before it".into()))
    }

    fn index(&self) -> Result<&Index, BakeError> {
        self.index
            .as_ref()
            .ok_or_else(|| BakeError::Internal("the plan has no index stage before it".into()))
    }

    /// Runs one stage of the plan.
    pub(super) fn run(&mut self, stage: StageName) -> Result<Stage, BakeError> {
        Ok(match stage {
            StageName::Sample => Stage::Sample(self.sample()?),
            StageName::Normals => Stage::Normals(self.normals()?),
            StageName::Index => Stage::Index(self.build_index()?),
            StageName::Ao => Stage::Ao(self.estimate()?),
            StageName::Effect(Effect::BentNormals) => Stage::BentNormals(self.bent_normals()?),
            StageName::Effect(Effect::Ground) => Stage::Ground(self.ground()?),
            StageName::Effect(Effect::Multibounce) => Stage::Multibounce(self.multibounce()),
            StageName::Decode | StageName::Encode => {
                return Err(BakeError::Internal(format!("{stage} is not a bake stage")))
            }
        })
    }

    /// `sample`: points uniformly by area over the mesh; raycast and bent normals keep the
    /// mesh to hit.
    fn sample(&mut self) -> Result<SampleReport, BakeError> {
        let scene = self
            .unsampled
            .take()
            .ok_or_else(|| BakeError::Internal("sample stage without a mesh".into()))?;
        let count = self.opts.points.unwrap_or(DEFAULT_MESH_POINTS);
        let s = sampling::sample_mesh(&scene, count, self.opts.seed)?;
        let report = SampleReport {
            triangles: scene.triangles.len(),
            points: s.positions.len(),
        };
        if self.opts.method == Method::Raycast || self.opts.effects.bent_normals {
            self.mesh = Some(Mesh {
                vertices: scene.positions,
                triangles: scene.triangles,
            });
        }
        self.set_points(s.positions, Some(s.normals), s.colors);
        Ok(report)
    }

    /// `normals`: estimated (PCA or the paper's), then turned toward the scanner when the
    /// input knows where it stood.
    fn normals(&mut self) -> Result<NormalsReport, BakeError> {
        let mut report = match self.plan.normal_source {
            NormalSource::Paper => self.paper_normals()?,
            source => self.pca_normals(source == NormalSource::FillMissing)?,
        };
        if let Some(flipped) = self.turn_toward_scanners() {
            report.oriented = Some("toward the scanner".into());
            report.flipped_toward_scanner = Some(flipped);
        }
        Ok(report)
    }

    fn paper_normals(&mut self) -> Result<NormalsReport, BakeError> {
        let own;
        let (grid, radius) = match (&self.index, self.radius) {
            (Some(Index::Paper { grid }), Some(radius)) => (grid, radius),
            _ => {
                // Another estimator: the paper's neighbourhood at its default.
                let (r, _) =
                    resolve_radius(&self.positions, &self.opts, Method::Paper, None, None)?;
                own = Grid::build(&self.positions, r)?;
                (&own, r)
            }
        };
        let (sorted, fallbacks) = normals::paper::paper_normals(grid, radius);
        to_input_order(grid.order(), &sorted, &mut self.normals);
        let mut report = NormalsReport::new(NormalEstimator::Paper);
        report.fallbacks = Some(fallbacks);
        Ok(report)
    }

    /// PCA on the device, oriented on the CPU. `fill`: keep the non-zero given normals and
    /// orient the estimated ones to agree with them.
    fn pca_normals(&mut self, fill: bool) -> Result<NormalsReport, BakeError> {
        let k = self.opts.normals_k;
        let t0 = Instant::now();
        let observer = self.observer;
        // The CPU's grid takes the points (and they are made again from it after the
        // orientation); a device leaves them.
        let backends = self.backends()?.clone();
        let mut positions = std::mem::take(&mut self.positions);
        let ran = backends.run("PCA normals", |b| {
            b.pca_normals(&mut positions, k, observer)
        });
        self.positions = positions;
        let (pca, placement) = ran?;
        let pca_seconds = t0.elapsed().as_secs_f64();
        let PcaNormals {
            grid,
            mut normals,
            neighbours,
            k: slots,
            cells,
        } = pca;
        // The points are with the grid, or still here: never neither.
        let held = grid.as_ref().map_or(self.positions.len(), Grid::len);
        if held != self.points {
            return Err(BakeError::Internal(format!(
                "the normals backend holds {held} of {} points",
                self.points
            )));
        }
        let order = grid.as_ref().map(Grid::order);
        let input_index = |j: usize| order.map_or(j, |o| o[j] as usize);
        let fixed: Option<Vec<bool>> = fill.then(|| {
            (0..normals.len())
                .map(|j| self.normals[input_index(j)] != Vec3::ZERO)
                .collect()
        });
        let mut report = NormalsReport::new(NormalEstimator::Pca);
        if let Some(fixed) = &fixed {
            for (j, &keep) in fixed.iter().enumerate() {
                if keep {
                    normals[j] = self.normals[input_index(j)];
                }
            }
            report.estimated = Some(fixed.iter().filter(|f| !**f).count());
        }
        // The lists are the largest buffer of the stage (k slots per point): the spacing the
        // index stage needs is read off them, and the orientation's graph built from them,
        // before its queue is made.
        let wanted = grid
            .as_ref()
            .filter(|_| needs_spacing(&self.opts, self.opts.method));
        self.knn_spacing = wanted.map(|grid| {
            let t0 = Instant::now();
            let lists = spacing::KnnLists {
                neighbours: &neighbours,
                k: slots,
            };
            let spacing = spacing::median_spacing_from_lists(grid, lists);
            KnnSpacing {
                spacing,
                seconds: t0.elapsed().as_secs_f64(),
            }
        });
        // The spacing was the cells' last reader: only the points' cell order stays.
        let cell_order = grid.map(Grid::into_cell_order);
        let t0 = Instant::now();
        let graph = NeighbourGraph::from_owned_lists(normals.len(), neighbours, slots);
        let work_positions = cell_order
            .as_ref()
            .map_or(self.positions.as_slice(), CellOrder::positions);
        let turned = orient_on_graph(
            &graph,
            work_positions,
            &mut normals,
            fixed.as_deref(),
            self.up_prior.map(UpAxis::vector),
        );
        drop(graph);
        report.turned_up = self.up_prior.map(|_| turned);
        report.orient_seconds = Some(t0.elapsed().as_secs_f64());
        match cell_order {
            Some(cells) => {
                to_input_order(cells.order(), &normals, &mut self.normals);
                drop(normals);
                self.positions = cells.into_points();
            }
            None => self.normals = normals,
        }
        report.k = Some(k);
        report.pca_seconds = Some(pca_seconds);
        report.cells = cells;
        report.placement = Some(placement);
        Ok(report)
    }

    /// Turns estimated normals toward the scanner that saw each point; normals the input
    /// gave stay as they are. The number flipped, when the input has scanner positions.
    fn turn_toward_scanners(&mut self) -> Option<usize> {
        let vp = self
            .viewpoints
            .as_ref()
            .filter(|v| v.len() == self.normals.len())?;
        let fill = self.plan.normal_source == NormalSource::FillMissing;
        let given = self.given_normals.as_deref();
        let kept =
            |i: usize| fill && given.is_some_and(|g| g.get(i).is_some_and(|n| *n != Vec3::ZERO));
        let mut flipped = 0usize;
        for (i, nrm) in self.normals.iter_mut().enumerate() {
            let to_scanner = vp[i] - self.positions[i];
            if !kept(i) && to_scanner.is_finite() && nrm.dot(to_scanner) < 0.0 {
                *nrm = -*nrm;
                flipped += 1;
            }
        }
        Some(flipped)
    }

    /// `index`: the radius resolved, and the estimator's structure built over the points.
    fn build_index(&mut self) -> Result<IndexReport, BakeError> {
        let t0 = Instant::now();
        let method = self.opts.method;
        let (radius, spacing) = resolve_radius(
            &self.positions,
            &self.opts,
            method,
            self.knn_spacing,
            self.meters_per_unit,
        )?;
        self.spacing = spacing;
        // The spacing read off the normals' lists counts here, where it is used.
        let spacing_seconds =
            t0.elapsed().as_secs_f64() + self.knn_spacing.take().map_or(0.0, |k| k.seconds);
        let (index, kind) = match method {
            Method::Paper => {
                let grid = Grid::build(&self.positions, radius)?;
                let cells = grid.cell_count();
                (Index::Paper { grid }, IndexKind::Grid { cells })
            }
            Method::Horizon => {
                let base = spacing.unwrap_or(radius.min(1.0));
                // Nothing but the estimator and the bent normals reads the points until
                // `reclaim_positions`: the pyramid's near grid holds them meanwhile.
                let positions = std::mem::take(&mut self.positions);
                let pyramid = Pyramid::build_owned(positions, base, radius)?;
                let levels = pyramid.levels.len();
                (Index::Horizon { pyramid }, IndexKind::Pyramid { levels })
            }
            Method::Raycast => {
                let scene = match &self.mesh {
                    Some(m) => RayScene::triangles(&m.vertices, &m.triangles)?,
                    None => RayScene::own_splats(&self.positions, &self.normals)?,
                };
                let kind = IndexKind::Bvh {
                    occluders: if scene.is_mesh() {
                        Occluders::Triangles
                    } else {
                        Occluders::Splats
                    },
                    primitives: scene.len(),
                    bvh_nodes: scene.nodes(),
                };
                (Index::Raycast { scene }, kind)
            }
        };
        self.index = Some(index);
        self.radius = Some(radius);
        Ok(IndexReport {
            radius,
            spacing,
            spacing_seconds,
            kind,
        })
    }

    /// `ao`: the estimator, on the job's device.
    fn estimate(&mut self) -> Result<AoReport, BakeError> {
        let (opts, observer) = (&self.opts, self.observer);
        let (points, normals) = (self.points, &self.normals);
        let backends = self.backends()?;
        let radius = self.radius()?;
        let (ao, report) = match self.index()? {
            Index::Paper { grid } => {
                let job = PaperJob {
                    grid,
                    normals,
                    radius,
                    params: &opts.paper,
                };
                let (r, placement) =
                    backends.run("the paper estimator", |b| b.paper_ao(&job, observer))?;
                let mut report = AoReport::at(placement);
                report.open_points = Some(r.theta.iter().filter(|t| t.is_none()).count());
                if let Some((lo, hi)) = r.range {
                    report.angle_min = Some(lo);
                    report.angle_max = Some(hi);
                }
                (r.t, report)
            }
            Index::Horizon { pyramid } => {
                let job = HorizonJob {
                    pyramid,
                    normals,
                    radius,
                    sectors: opts.sectors,
                    bent_normals: false,
                };
                let (r, placement) =
                    backends.run("the horizon estimator", |b| b.horizon_ao(&job, observer))?;
                (r.ao, AoReport::at(placement))
            }
            Index::Raycast { scene } => {
                let job = self.ray_job(scene, radius, false);
                let (r, placement) =
                    backends.run("the raycast estimator", |b| b.raycast_ao(&job, observer))?;
                let mut report = AoReport::at(placement);
                report.rays_total = Some(opts.rays * points);
                (r.ao, report)
            }
        };
        self.ao = ao;
        Ok(report)
    }

    fn ray_job<'s>(
        &'s self,
        scene: &'s RayScene,
        radius: f32,
        bent_normals: bool,
    ) -> RaycastJob<'s> {
        RaycastJob {
            scene,
            rays: RayJob {
                points: &self.positions,
                normals: &self.normals,
                radius,
                rays: self.opts.rays,
                seed: self.opts.seed,
            },
            bent_normals,
        }
    }

    /// `bent_normals`: the estimator's mean open direction, from a second pass on the CPU
    /// that tracks directions; the paper's method has none, so its bent normals come from a
    /// horizon pass over the same neighbourhood radius.
    fn bent_normals(&mut self) -> Result<BentNormalsReport, BakeError> {
        let mut report = BentNormalsReport {
            from: None,
            rays_total: None,
        };
        let radius = self.radius()?;
        let bent = match self.index()? {
            Index::Paper { grid } => {
                report.from = Some(Method::Horizon);
                // The points' spacing when the index stage measured it (the paper's radius is a
                // multiple of it), else a quarter of the grid's cell, about the same.
                let spacing = self.spacing.unwrap_or(grid.cell_size() / 4.0);
                let pyramid = Pyramid::build(&self.positions, spacing, radius)?;
                Cpu.horizon_ao(&self.bent_horizon_job(&pyramid, radius), self.observer)?
                    .output
                    .bent_normals
            }
            Index::Horizon { pyramid } => {
                Cpu.horizon_ao(&self.bent_horizon_job(pyramid, radius), self.observer)?
                    .output
                    .bent_normals
            }
            Index::Raycast { scene } => {
                report.rays_total = Some(self.opts.rays * self.points);
                let job = self.ray_job(scene, radius, true);
                Cpu.raycast_ao(&job, self.observer)?.output.bent_normals
            }
        };
        self.bent_normals =
            Some(bent.ok_or_else(|| BakeError::Internal("the pass gave no bent normals".into()))?);
        Ok(report)
    }

    fn bent_horizon_job<'s>(&'s self, pyramid: &'s Pyramid, radius: f32) -> HorizonJob<'s> {
        HorizonJob {
            pyramid,
            normals: &self.normals,
            radius,
            sectors: self.opts.sectors,
            bent_normals: true,
        }
    }

    /// `ground`: a virtual floor at the lowest point occludes like geometry.
    fn ground(&mut self) -> Result<GroundReport, BakeError> {
        // The horizon index is freed here: the only later stage, multibounce, reads the AO
        // alone (`Effect::ALL`'s order), and a stage that asked for the index after this one
        // would get an internal error, not a wrong answer.
        self.reclaim_positions();
        let radius = self.radius()?;
        let mut ao = std::mem::take(&mut self.ao);
        let job = GroundJob {
            positions: &self.positions,
            normals: &self.normals,
            floor_points: self.mesh.as_ref().map_or(&self.positions, |m| &m.vertices),
            up: self.opts.up.unwrap_or_default(),
            radius,
            rays: match &self.index {
                Some(Index::Raycast { scene, .. }) => Some(scene),
                _ => None,
            },
            rays_per_point: self.opts.rays,
            seed: self.opts.seed,
        };
        let report = effects::ground(&job, &mut ao, self.observer);
        self.ao = ao;
        Ok(report?)
    }

    /// `multibounce`: the AO brightened per channel by the input colours' albedo.
    fn multibounce(&mut self) -> MultibounceReport {
        self.multibounce = Some(effects::multibounce_all(&self.ao, self.colors.as_deref()));
        MultibounceReport {
            has_colours: self.colors.is_some(),
        }
    }

    /// The radius the bake ran with and the spacing it measured, for the report's params.
    pub(super) fn resolved(&self) -> Option<(f32, Option<f32>)> {
        self.radius.map(|r| (r, self.spacing))
    }

    /// The output: brightness `1 - value (1 - AO)` (per channel after multibounce) times the
    /// input colour, and every normal of unit length.
    pub(super) fn finish(mut self, report: Report) -> Baked {
        // Nothing reads the estimator's index or the mesh after the effects: freed before the
        // colours are made, which would otherwise sit beside them (the pyramid of horizon is
        // about 30 bytes a point).
        self.reclaim_positions();
        self.index = None;
        self.mesh = None;
        let value = self.opts.value;
        let colors = self
            .ao
            .iter()
            .enumerate()
            .map(|(i, &a)| {
                let base = self.colors.as_ref().map_or(Vec4::ONE, |c| c[i]);
                match &self.multibounce {
                    Some(per_channel) => {
                        let b = per_channel[i].map(|x| ao::brightness(x, value));
                        Vec4::new(base.x * b.x, base.y * b.y, base.z * b.z, 1.0)
                    }
                    None => shade(base, a, value),
                }
            })
            .collect();
        // Normals a stage could not orient or a file left at zero never reach the output.
        let normals = self
            .normals
            .into_iter()
            .map(|n| n.normalize_or(Vec3::Z))
            .collect();
        Baked {
            origin: self.origin,
            positions: self.positions,
            normals,
            colors,
            ao: self.ao,
            bent_normals: self.bent_normals,
            up: self.opts.up.unwrap_or_default(),
            write: self.opts.write,
            input_colors: self.colors,
            las: self.las,
            meters_per_unit: self.meters_per_unit,
            report,
        }
    }
}

/// The baked colour of a point of colour `base` (linear RGBA) and AO `ao`: each channel times
/// the brightness, opaque.
pub(super) fn shade(base: Vec4, ao: f32, value: f32) -> Vec4 {
    let b = ao::brightness(ao, value);
    Vec4::new(base.x * b, base.y * b, base.z * b, 1.0)
}

impl AoReport {
    fn at(placement: crate::backend::Placement) -> AoReport {
        AoReport {
            placement,
            open_points: None,
            angle_min: None,
            angle_max: None,
            rays_total: None,
        }
    }
}

/// The radius of `method` in world units, and the median spacing when it was measured.
///
/// Defaults (SPEC section 6) never depend on the unit of length: the paper's method is a
/// neighbourhood method, `DEFAULT_PAPER_RADIUS_SCALE` spacings; horizon and raycast see
/// occluders at scene scale, `DEFAULT_SCENE_RADIUS` times the bounding-box diagonal, but no
/// farther than `DEFAULT_SCAN_RADIUS_METRES` where the input declares its unit (a scan: LAS,
/// LAZ and E57 are in metres; USD's metersPerUnit), so that a 2 km tile is shaded at the
/// scale of its buildings, not of its horizon (docs/benchmarks.md, "The default radius of
/// scans").
fn resolve_radius(
    positions: &[Vec3],
    opts: &BakeOptions,
    method: Method,
    knn_spacing: Option<KnnSpacing>,
    meters_per_unit: Option<f64>,
) -> Result<(f32, Option<f32>), BakeError> {
    let spacing = if needs_spacing(opts, method) {
        match knn_spacing {
            Some(known) => known.spacing,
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
    let radius = radius_of(opts.radius, method, unit, (diag, meters_per_unit));
    Ok((radius, spacing))
}

/// The radius `spec` asks for, or `method`'s default: `unit` is the spacing (or its stand-in),
/// `diag` the scene's diagonal and `meters_per_unit` the unit the input declared.
pub(super) fn radius_of(
    spec: Option<RadiusSpec>,
    method: Method,
    unit: f32,
    (diag, meters_per_unit): (f32, Option<f64>),
) -> f32 {
    match (spec, method) {
        (Some(RadiusSpec::Absolute(r)), _) => r,
        (Some(RadiusSpec::Scale(s)), _) => s * unit,
        (None, Method::Paper) => DEFAULT_PAPER_RADIUS_SCALE * unit,
        (None, _) if diag > 0.0 => scene_radius(diag, meters_per_unit),
        (None, _) => unit,
    }
}

/// Whether the index stage needs the median spacing: horizon for its finest level whatever
/// the radius; otherwise only a radius given in spacings (or the paper's default).
fn needs_spacing(opts: &BakeOptions, method: Method) -> bool {
    matches!(
        (opts.radius, method),
        (_, Method::Horizon) | (Some(RadiusSpec::Scale(_)), _) | (None, Method::Paper)
    )
}

/// The default radius of horizon and raycast for a scene of diagonal `diag`.
fn scene_radius(diag: f32, meters_per_unit: Option<f64>) -> f32 {
    let scene = DEFAULT_SCENE_RADIUS * diag;
    match meters_per_unit {
        Some(m) if m.is_finite() && m > 0.0 => {
            scene.min((f64::from(DEFAULT_SCAN_RADIUS_METRES) / m) as f32)
        }
        _ => scene,
    }
}
