//! Out-of-core bakes: an input larger than the memory budget is streamed, binned into tiles on
//! disk and baked tile by tile, each tile holding its neighbours' points within a halo, and
//! the scene's coarse levels made once for all ([`crate::index::pyramid::SceneLattice`]).
//!
//! The passes, each over a file read in order:
//!
//! 1. **decode**: the input, twice (its bounds, then every point recentred to f32 about the
//!    same origin an in-core bake takes, into the spill); the spill once to count points by
//!    brick and plan the tiles ([`layout`]), once more to write each tile's file.
//! 2. **normals**: each tile's PCA normals over the points it loads, oriented over its own
//!    graph and turned to agree with the tiles before it on their shared halo; each tile's
//!    share of the spacing's queries. The whole set is turned outward at the end if the point
//!    farthest from the centroid faces in (the in-core orientation's rule for its seed).
//! 3. **index**: the spacing, the radius, the lattice, and the scene's coarse levels (three
//!    passes over the spill); each tile's pyramid is made in the next pass.
//! 4. **ao**: each tile's pyramid and the AO of its own points, into its results file.
//! 5. **encode**: the input a last time (for its colours), merged with the results back into
//!    input order and written as it goes.
//!
//! With the input's normals, the AO equals an in-core bake's at every point, up to the
//! rounding of the coarse levels' sums (module documentation of the lattice; the tests hold it
//! to 1e-4 and count the exact points). Estimated normals are oriented per tile: they equal the
//! in-core ones wherever both orientations agree on a side (the tests count the points that
//! differ).

mod files;
mod layout;
mod tile;

use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::{DVec3, Vec3, Vec4};
use rayon::prelude::*;
use rustc_hash::FxHashMap;

use super::report::*;
use super::{BakeError, NormalSource};
use crate::ao::{self, Method};
use crate::backend::Placement;
use crate::index::pyramid::{SceneLattice, SceneReps, SCENE_CELL_BYTES};
use crate::index::spacing;
use crate::io::gltf_out::GlbChunks;
use crate::io::ply_out::PlyChunks;
use crate::io::stream::{open_stream, PointChunk, PointStream};
use crate::io::{self, OutputFormat, PointAsset};
use crate::normals::orient::UP_DECISIVE;
use crate::normals::NormalsMode;
use crate::options::BakeOptions;
use crate::progress::Observer;
use crate::scene::{clean_color, clean_normal, Scene};
use files::{Merged, Spill, TileWriter};
use layout::{Bricks, Layout};
use tile::{Agreement, AoJob, NormalsJob, SpacingQueries};

/// Bytes a point a tile loads costs at the tile's peak (its normals pass: the k-nearest grid,
/// lists and orientation: 101 measured at 1.6 x 10^7 points a tile, docs/benchmarks.md, "Out
/// of core").
pub const TILE_BYTES_PER_POINT: u64 = 112;
/// Bytes an out-of-core bake holds beside its largest tile: the program itself, the streamed
/// chunks of the input (2^20 points), the tile files' buffers, the scene's coarse levels, the
/// orientation's samples (about 85 MB measured at 10^7 points, docs/benchmarks.md).
pub const RESERVED_BYTES: u64 = 160 << 20;
/// Bytes a point of an in-core bake costs at its peak, the decode included (docs/benchmarks.md,
/// "Memory per point"): an input whose points cost more than the budget is baked in tiles.
pub const IN_CORE_BYTES_PER_POINT: u64 = 80;
/// The share of [`RESERVED_BYTES`] the scene's coarse levels may take.
const SCENE_LEVELS_BYTES: u64 = 64 << 20;
/// Spacing queries a tile may leave open (their nearest point beyond the halo), each then
/// measured against every point: a few outliers, not a cloud of them.
const MAX_OPEN_QUERIES: usize = 1024;
/// Points read or handled at once in every streamed pass.
const CHUNK: usize = 1 << 20;
/// Oriented normals kept for the tiles' agreement, at most (about 20 bytes each).
const AGREEMENT_SAMPLES: u64 = 1 << 20;
/// The first brick's side, as a fraction of the scene's diagonal (halved while a brick and its
/// ring hold more points than a tile may).
const FIRST_BRICK: f32 = 1.0 / 64.0;
/// Halvings of the brick tried before the budget is called too small.
const MAX_HALVINGS: u32 = 6;
/// Tile files written at once: the binning reads the spill once per this many tiles, so that
/// a scan of thousands of tiles stays under the usual limit of 1024 open files.
const OPEN_TILE_FILES: usize = 256;

#[derive(Debug, thiserror::Error)]
pub enum OutOfCoreError {
    /// An input, output or option the tiled bake does not take (yet).
    #[error("an out-of-core bake {0}")]
    Unsupported(String),
    #[error("the memory budget of {budget} bytes cannot hold this bake: {why}")]
    Budget { budget: u64, why: String },
    #[error("work file {path}: {source}")]
    Work {
        path: String,
        source: std::io::Error,
    },
    #[error(transparent)]
    Io(#[from] io::IoError),
    #[error(transparent)]
    Scene(#[from] crate::scene::SceneError),
    #[error("spatial index: {0}")]
    Grid(#[from] crate::index::GridError),
    #[error("{0}")]
    Ao(#[from] ao::AoError),
    #[error(transparent)]
    Backend(#[from] crate::backend::BackendError),
    #[error("internal error: {0}")]
    Internal(String),
}

impl OutOfCoreError {
    fn work(path: &Path, source: std::io::Error) -> OutOfCoreError {
        OutOfCoreError::Work {
            path: path.display().to_string(),
            source,
        }
    }
}

/// How much memory a bake may use, and where its work files go.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MemoryBudget {
    pub bytes: u64,
    /// The work files' folder (default: the output's).
    pub work_dir: Option<PathBuf>,
    /// Most points the bake takes (the service's `--max-points`), counted in the first pass;
    /// `None`: any number.
    pub max_points: Option<u64>,
}

/// Whether `input` should be baked out of core into `output` under `budget`: a file that can
/// be streamed (binary PLY of points, XYZ, LAS, LAZ, E57) whose in-core bake would need more. A
/// file whose count is only estimated (XYZ) goes to tiles only when the tiled bake takes the
/// request, so that an estimate never turns a bake that fits into an error. Anything else (or a
/// file that cannot be opened) is the in-core bake's, which reports its own errors.
pub fn needs_tiles(input: &Path, output: &Path, opts: &BakeOptions, budget: &MemoryBudget) -> bool {
    tiled_points(input, output, opts, budget).is_some()
}

/// [`needs_tiles`], with the input's point count (estimated for XYZ) when it does.
pub fn tiled_points(
    input: &Path,
    output: &Path,
    opts: &BakeOptions,
    budget: &MemoryBudget,
) -> Option<u64> {
    let Ok(Some(stream)) = open_stream(input) else {
        return None;
    };
    let count = stream.count_hint();
    let over = count.saturating_mul(IN_CORE_BYTES_PER_POINT) > budget.bytes;
    (over && (stream.count_is_exact() || check_supported(output, opts).is_ok())).then_some(count)
}

/// The bake of `input` into `output` in tiles, within `budget` (module documentation).
pub fn bake_file_tiled(
    input: &Path,
    output: &Path,
    opts: &BakeOptions,
    budget: &MemoryBudget,
    observer: &dyn Observer,
) -> Result<Report, BakeError> {
    opts.validate()?;
    io::check_output_path(output)?;
    check_supported(output, opts)?;
    let dir = match &budget.work_dir {
        Some(d) => d.clone(),
        None => output
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .map_or_else(|| PathBuf::from("."), Path::to_path_buf),
    };
    let work = tempfile::Builder::new()
        .prefix(".aobake-tiles-")
        .tempdir_in(&dir)
        .map_err(|e| OutOfCoreError::work(&dir, e))?;
    let mut run = Tiled {
        opts,
        budget: budget.bytes,
        max_points: budget.max_points,
        work: work.path().to_path_buf(),
        observer,
        report: Report::new(opts),
    };
    match run.bake(input, output) {
        Ok(()) => Ok(run.report),
        // A cancel reads as an in-memory bake's, whichever pass it stopped.
        Err(BakeError::OutOfCore(OutOfCoreError::Ao(ao::AoError::Cancelled))) => {
            Err(BakeError::Ao(ao::AoError::Cancelled))
        }
        Err(e) => Err(e),
    }
}

/// What an out-of-core bake takes: horizon, `.ply` or `.glb` output, AO alone, normals given
/// or PCA.
fn check_supported(output: &Path, opts: &BakeOptions) -> Result<(), OutOfCoreError> {
    let format = io::OutputFormat::from_path(output)?;
    let why = if !matches!(format, OutputFormat::Ply | OutputFormat::Glb) {
        Some(format!("writes .ply or .glb (not .{})", format.name()))
    } else if opts.method != Method::Horizon {
        Some(format!(
            "runs --method horizon (not {})",
            opts.method.name()
        ))
    } else if opts.effects.ground || opts.effects.multibounce || opts.effects.bent_normals {
        Some("bakes the ao effect alone".into())
    } else if opts.normals == NormalsMode::Paper {
        Some("estimates PCA normals (not the paper's)".into())
    } else {
        None
    };
    match why {
        Some(w) => Err(OutOfCoreError::Unsupported(format!(
            "{w}; raise --memory-budget to bake in memory"
        ))),
        None => Ok(()),
    }
}

/// What the first pass learns of the input.
struct Scan {
    count: u64,
    origin: DVec3,
    /// Normals in the file, and whether every one is usable.
    normals: Option<bool>,
    /// The up axis the user or the format names (estimated normals face it).
    up: Option<crate::scene::UpAxis>,
    meters_per_unit: Option<f64>,
    /// Runs of points (first input index, scanner position recentred; NaN where unknown) for an
    /// input that records its scanners (E57).
    scanners: Option<Vec<(u64, Vec3)>>,
}

/// What the spill pass learns: the f32 bounds and the centroid of the recentred points.
struct Spilled {
    spill: Spill,
    bounds: (Vec3, Vec3),
    centroid: Vec3,
}

/// The farthest point from the centroid (whose normal decides the whole set's side).
#[derive(Clone, Copy)]
struct Farthest {
    index: u64,
    position: Vec3,
    d2: f32,
}

/// What the decode stage leaves.
struct Decoded {
    scan: Scan,
    source: NormalSource,
    spilled: Spilled,
    layout: Layout,
    farthest: Farthest,
}

/// What the index stage's shared part leaves.
struct Index {
    spacing: f32,
    radius: f32,
    lattice: SceneLattice,
    scene_levels: Vec<crate::index::pyramid::Reps>,
    scene_cells: usize,
    spacing_seconds: f64,
}

impl Farthest {
    /// Keeps `p` (point `index`) when it lies farther from `centroid` than the point kept.
    fn offer(&mut self, index: u64, p: Vec3, centroid: Vec3) {
        let d2 = (p - centroid).length_squared();
        if d2 > self.d2 {
            *self = Farthest {
                index,
                position: p,
                d2,
            };
        }
    }
}

/// One out-of-core bake's state.
struct Tiled<'a> {
    opts: &'a BakeOptions,
    budget: u64,
    max_points: Option<u64>,
    work: PathBuf,
    observer: &'a dyn Observer,
    report: Report,
}

/// The per-stage seconds, summed over the tiles.
#[derive(Default)]
struct Seconds {
    index: f64,
    ao: f64,
}

impl Tiled<'_> {
    fn bake(&mut self, input: &Path, output: &Path) -> Result<(), BakeError> {
        let mut points = open_stream(input)?.ok_or_else(|| {
            OutOfCoreError::Unsupported(
                "streams binary PLY, XYZ, LAS, LAZ and E57; raise --memory-budget to bake in memory"
                    .into(),
            )
        })?;
        let points = points.as_mut();
        let decoded = self.decode(points)?;
        let (queries, turn_all) = self.normals_stage(&decoded)?;
        let t0 = Instant::now();
        self.observer.stage(StageName::Index);
        let index = self.index(&decoded, queries)?;
        let mut seconds = Seconds {
            index: t0.elapsed().as_secs_f64(),
            ao: 0.0,
        };
        self.observer.stage(StageName::Ao);
        let job = AoJob {
            lattice: &index.lattice,
            scene_levels: &index.scene_levels,
            radius: index.radius,
            sectors: self.opts.sectors,
        };
        let results = self.ao(&decoded, turn_all, job, &mut seconds)?;
        self.report_index_and_ao(&decoded, &index, seconds);
        let t0 = Instant::now();
        self.observer.stage(StageName::Encode);
        let scan = (&decoded.scan, decoded.spilled.bounds);
        let bytes = self.encode(points, scan, &results, output)?;
        self.push(Stage::Encode(EncodeReport { bytes }), t0);
        Ok(())
    }

    /// The decode stage: the input's two passes, the tiles planned and binned.
    fn decode(&mut self, points: &mut dyn PointStream) -> Result<Decoded, BakeError> {
        let t0 = Instant::now();
        self.observer.stage(StageName::Decode);
        let scan = scan(points)?;
        if let Some(limit) = self.max_points.filter(|&m| scan.count > m) {
            return Err(BakeError::TooManyPoints {
                points: usize::try_from(scan.count).unwrap_or(usize::MAX),
                limit: usize::try_from(limit).unwrap_or(usize::MAX),
            });
        }
        // The in-memory rule; the paper's normals were refused before (`check_supported`).
        let complete = scan.normals == Some(true);
        let source = NormalSource::of(self.opts.normals, scan.normals.is_some(), complete);
        let spilled = self.spill(points, &scan, source != NormalSource::Pca)?;
        let layout = self.plan_tiles(&spilled, scan.count)?;
        let farthest = self.bin(&spilled, &layout)?;
        self.push(
            Stage::Decode(DecodeReport {
                isolated: false,
                vertices: scan.count as usize,
                triangles: 0,
            }),
            t0,
        );
        Ok(Decoded {
            scan,
            source,
            spilled,
            layout,
            farthest,
        })
    }

    /// The normals stage where normals are estimated (else only the spacing's queries, which
    /// the index stage's time does not include then): the queries, and whether every normal
    /// is to be turned over.
    fn normals_stage(&mut self, d: &Decoded) -> Result<(SpacingQueries, bool), OutOfCoreError> {
        let t0 = Instant::now();
        let mut queries = SpacingQueries::default();
        if d.source == NormalSource::Given {
            let stride = spacing::query_stride(d.scan.count as usize) as u64;
            for t in 0..d.layout.tiles.len() {
                let tile = self.load(&d.layout, t, true)?;
                tile::spacing_only(&tile, stride, d.layout.halo(), &mut queries)?;
            }
            return Ok((queries, false));
        }
        self.observer.stage(StageName::Normals);
        let up = self.opts.up.or(d.scan.up);
        let turn = self.normals(d, up, &mut queries)?;
        let mut report = NormalsReport::new(NormalEstimator::Pca);
        report.k = Some(self.opts.normals_k);
        report.placement = Some(cpu());
        self.push(Stage::Normals(report), t0);
        Ok((queries, turn))
    }

    /// The index stage's shared part: the spacing, the radius (the in-memory defaults), the
    /// lattice and the scene's coarse levels.
    fn index(&self, d: &Decoded, queries: SpacingQueries) -> Result<Index, OutOfCoreError> {
        let t0 = Instant::now();
        let spacing = self.spacing(queries, &d.spilled)?;
        let bounds = d.spilled.bounds;
        let diag = (bounds.1 - bounds.0).length();
        let radius = super::stages::radius_of(
            self.opts.radius,
            self.opts.method,
            spacing,
            (diag, d.scan.meters_per_unit),
        );
        let lattice = SceneLattice::new(bounds, spacing, radius, d.layout.halo())
            .map_err(|e| self.too_small(e.to_string()))?;
        let (scene_levels, scene_cells) =
            scene_levels(&lattice, &d.spilled.spill, SCENE_LEVELS_BYTES)?;
        Ok(Index {
            spacing,
            radius,
            lattice,
            scene_levels,
            scene_cells,
            spacing_seconds: t0.elapsed().as_secs_f64(),
        })
    }

    /// The index and ao stages' reports (their times summed over the tiles) and the params,
    /// with the tiles'.
    fn report_index_and_ao(&mut self, d: &Decoded, index: &Index, seconds: Seconds) {
        let (levels, local_levels) = index.lattice.levels();
        self.report.stages.push(StageReport {
            stage: Stage::Index(IndexReport {
                radius: index.radius,
                spacing: Some(index.spacing),
                spacing_seconds: index.spacing_seconds,
                kind: IndexKind::Pyramid { levels },
            }),
            seconds: seconds.index,
        });
        self.report.stages.push(StageReport {
            stage: Stage::Ao(AoReport {
                placement: cpu(),
                open_points: None,
                angle_min: None,
                angle_max: None,
                rays_total: None,
            }),
            seconds: seconds.ao,
        });
        self.report.points = d.scan.count as usize;
        self.report.params = params(self.opts, index.radius, Some(index.spacing));
        let tiles = &d.layout.tiles;
        if let Some(p) = self.report.params.as_object_mut() {
            p.insert(
                "tiles".into(),
                serde_json::json!({
                    "count": tiles.len(),
                    "halo": d.layout.halo(),
                    "largest_loaded": tiles.iter().map(|t| t.loaded).max(),
                    "loaded": tiles.iter().map(|t| t.loaded).sum::<u64>(),
                    "memory_budget": self.budget,
                    "local_levels": local_levels,
                    "scene_cells": index.scene_cells,
                }),
            );
        }
    }

    fn push(&mut self, stage: Stage, t0: Instant) {
        let seconds = t0.elapsed().as_secs_f64();
        tracing::info!(name = stage.name().as_str(), seconds, "stage done");
        self.report.stages.push(StageReport { stage, seconds });
    }

    fn too_small(&self, why: String) -> OutOfCoreError {
        OutOfCoreError::Budget {
            budget: self.budget,
            why,
        }
    }

    fn path(&self, name: &str, t: usize) -> PathBuf {
        self.work.join(format!("{name}-{t}.bin"))
    }

    /// Pass two over the input: every point recentred to f32 into the spill, with the bounds
    /// and centroid of the recentred points.
    fn spill(
        &self,
        points: &mut dyn PointStream,
        scan: &Scan,
        keep_normals: bool,
    ) -> Result<Spilled, OutOfCoreError> {
        let spill = Spill {
            path: self.work.join("spill.bin"),
            normals: keep_normals,
        };
        let mut w = files::create(&spill.path)?;
        points.rewind()?;
        let (mut lo, mut hi) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
        let mut sum = DVec3::ZERO;
        while let Some(chunk) = points.next_chunk(CHUNK)? {
            let positions: Vec<Vec3> = chunk
                .positions
                .iter()
                .map(|p| (*p - scan.origin).as_vec3())
                .collect();
            for p in &positions {
                (lo, hi) = (lo.min(*p), hi.max(*p));
                sum += p.as_dvec3();
            }
            let normals: Option<Vec<Vec3>> = chunk
                .normals
                .filter(|_| keep_normals)
                .map(|ns| ns.into_iter().map(clean_normal).collect());
            spill
                .write(&mut w, &positions, normals.as_deref())
                .map_err(|e| OutOfCoreError::work(&spill.path, e))?;
        }
        std::io::Write::flush(&mut w).map_err(|e| OutOfCoreError::work(&spill.path, e))?;
        Ok(Spilled {
            spill,
            bounds: (lo, hi),
            centroid: (sum / scan.count.max(1) as f64).as_vec3(),
        })
    }

    /// The tiles: bricks of a sixty-fourth of the diagonal, halved while a brick with its
    /// ring holds more points than a tile may load.
    fn plan_tiles(&self, spilled: &Spilled, count: u64) -> Result<Layout, OutOfCoreError> {
        let room = self.budget.checked_sub(RESERVED_BYTES).ok_or_else(|| {
            self.too_small(format!(
                "it is below the {RESERVED_BYTES} bytes every tiled bake holds"
            ))
        })?;
        // A tile's grids index its points with u32.
        let max_loaded = (room / TILE_BYTES_PER_POINT).min(u64::from(u32::MAX / 2));
        let diag = (spilled.bounds.1 - spilled.bounds.0).length();
        let mut brick = (diag * FIRST_BRICK).max(f32::MIN_POSITIVE);
        for _ in 0..=MAX_HALVINGS {
            let bricks = Bricks::new(spilled.bounds, brick);
            let mut counts = FxHashMap::default();
            spilled.spill.for_each_chunk(CHUNK, |_, positions, _| {
                bricks.count(positions, &mut counts);
                Ok(())
            })?;
            match Layout::plan(bricks, counts, max_loaded) {
                Ok(layout) => {
                    tracing::info!(tiles = layout.tiles.len(), brick, count, "tiles planned");
                    return Ok(layout);
                }
                Err(dense) => {
                    tracing::info!(points = dense.points, brick, "a brick too dense, halving");
                    brick *= 0.5;
                }
            }
        }
        Err(self.too_small(format!(
            "a tile of {max_loaded} points cannot hold this cloud's densest part"
        )))
    }

    /// The spill once more (once per [`OPEN_TILE_FILES`] tiles): each point into the file of
    /// every tile that loads it. Returns the point farthest from the centroid.
    fn bin(&self, spilled: &Spilled, layout: &Layout) -> Result<Farthest, OutOfCoreError> {
        let mut far = Farthest {
            index: 0,
            position: Vec3::ZERO,
            d2: -1.0,
        };
        let count = layout.tiles.len();
        for group in (0..count).step_by(OPEN_TILE_FILES) {
            let tiles = group..(group + OPEN_TILE_FILES).min(count);
            self.bin_group(spilled, layout, tiles, &mut far)?;
        }
        Ok(far)
    }

    /// [`Tiled::bin`] for the tiles `tiles`.
    fn bin_group(
        &self,
        spilled: &Spilled,
        layout: &Layout,
        tiles: std::ops::Range<usize>,
        far: &mut Farthest,
    ) -> Result<(), OutOfCoreError> {
        let normals = spilled.spill.normals;
        let mut writers: Vec<TileWriter> = tiles
            .clone()
            .map(|t| TileWriter::create(&self.path("tile", t), normals))
            .collect::<Result<_, _>>()?;
        let work = &self.work;
        spilled
            .spill
            .for_each_chunk(CHUNK, |first, positions, given| {
                for (i, p) in positions.iter().enumerate() {
                    let index = first + i as u64;
                    if tiles.start == 0 {
                        far.offer(index, *p, spilled.centroid);
                    }
                    let core = layout.core_of(*p);
                    let n = given.get(i).copied().unwrap_or(Vec3::ZERO);
                    for &t in layout.loaded_by(*p) {
                        let Some(w) = (t as usize)
                            .checked_sub(tiles.start)
                            .and_then(|k| writers.get_mut(k))
                        else {
                            continue;
                        };
                        w.push(index, core == Some(t), *p, n)
                            .map_err(|e| OutOfCoreError::work(work, e))?;
                    }
                }
                Ok(())
            })?;
        for w in writers {
            w.finish().map_err(|e| OutOfCoreError::work(work, e))?;
        }
        Ok(())
    }

    fn load(
        &self,
        layout: &Layout,
        t: usize,
        normals: bool,
    ) -> Result<files::TilePoints, OutOfCoreError> {
        files::read_tile(&self.path("tile", t), normals, layout.tiles[t].loaded)
    }

    /// Pass one over the tiles: their normals, into each tile's normals file, and whether the
    /// whole set must be turned over (its farthest point faces in).
    fn normals(
        &self,
        d: &Decoded,
        up: Option<crate::scene::UpAxis>,
        queries: &mut SpacingQueries,
    ) -> Result<bool, OutOfCoreError> {
        let (layout, source) = (&d.layout, d.source);
        let (far, spilled) = (&d.farthest, &d.spilled);
        let count: u64 = layout.tiles.iter().map(|t| t.core).sum();
        let mut agreement = Agreement {
            stride: count.div_ceil(AGREEMENT_SAMPLES).max(1),
            kept: FxHashMap::default(),
        };
        let job = NormalsJob {
            k: self.opts.normals_k,
            fill: source == NormalSource::FillMissing,
            // The up axis decides the whole set's side at the end, as for one component in
            // memory: a tile's piece of a closed surface says nothing about up.
            up: None,
            spacing_stride: spacing::query_stride(count as usize) as u64,
            halo: layout.halo(),
        };
        let mut far_normal = None;
        for t in 0..layout.tiles.len() {
            if self.observer.cancelled() {
                return Err(ao::AoError::Cancelled.into());
            }
            let tile = self.load(layout, t, source == NormalSource::FillMissing)?;
            let (tile, normals) = tile::estimate_normals(tile, job, &mut agreement, queries)?;
            if let Some(i) = tile
                .index
                .iter()
                .zip(&tile.core)
                .position(|(&x, &c)| c && x == far.index)
            {
                let own = tile.core[..i].iter().filter(|&&c| c).count();
                far_normal = normals.normals.get(own).copied();
            }
            files::write_normals(&self.path("normals", t), &normals.normals)?;
            tracing::debug!(tile = t, turned = normals.turned, "tile normals");
            self.observer
                .progress((t + 1) as f32 / layout.tiles.len() as f32);
        }
        if source != NormalSource::Pca {
            return Ok(false);
        }
        let outward = far.position - spilled.centroid;
        let turn = far_normal.is_some_and(|n| n.dot(outward) < 0.0);
        let Some(up) = up else {
            return Ok(turn);
        };
        // In memory, a component whose decisively vertical normals face down more than twice
        // as often as up is turned over (src/normals/orient.rs).
        let (mut facing_up, mut facing_down) = (0u64, 0u64);
        for (t, tile) in layout.tiles.iter().enumerate() {
            for n in files::read_normals(&self.path("normals", t), tile.core as usize)? {
                let c = n.dot(up.vector()) * if turn { -1.0 } else { 1.0 };
                facing_up += (c > UP_DECISIVE) as u64;
                facing_down += (c < -UP_DECISIVE) as u64;
            }
        }
        Ok(turn != (facing_down > 2 * facing_up))
    }

    /// The median spacing from the tiles' queries, the ones no tile could answer measured
    /// against every point.
    fn spacing(
        &self,
        mut queries: SpacingQueries,
        spilled: &Spilled,
    ) -> Result<f32, OutOfCoreError> {
        if queries.open.len() > MAX_OPEN_QUERIES {
            return Err(self.too_small(format!(
                "{} of the spacing's query points have no neighbour within a tile's halo (a \
                 cloud this sparse needs tiles with wider halos)",
                queries.open.len()
            )));
        }
        if !queries.open.is_empty() {
            let mut best = vec![f32::INFINITY; queries.open.len()];
            spilled.spill.for_each_chunk(CHUNK, |_, positions, _| {
                best.par_iter_mut()
                    .zip(&queries.open)
                    .for_each(|(b, (_, q))| {
                        for p in positions {
                            let d2 = (*p - *q).length_squared();
                            if d2 > 0.0 && d2 < *b {
                                *b = d2;
                            }
                        }
                    });
                Ok(())
            })?;
            queries
                .distances
                .extend(best.into_iter().filter(|d| d.is_finite()).map(f32::sqrt));
        }
        spacing::median_of(queries.distances).ok_or_else(|| {
            OutOfCoreError::Unsupported("needs points at more than one place".into())
        })
    }

    /// Pass two over the tiles: each tile's AO, into its results file.
    fn ao(
        &self,
        d: &Decoded,
        turn_all: bool,
        job: AoJob,
        seconds: &mut Seconds,
    ) -> Result<Vec<PathBuf>, OutOfCoreError> {
        let (layout, source) = (&d.layout, d.source);
        let given = source == NormalSource::Given;
        // The tile files hold the input's normals whenever the bake keeps any of them.
        let with_normals = source != NormalSource::Pca;
        let mut results = Vec::with_capacity(layout.tiles.len());
        for t in 0..layout.tiles.len() {
            if self.observer.cancelled() {
                return Err(ao::AoError::Cancelled.into());
            }
            let t0 = Instant::now();
            let tile = self.load(layout, t, with_normals)?;
            let own: Vec<Vec3> = if given {
                tile.normals
                    .iter()
                    .zip(&tile.core)
                    .filter(|(_, &c)| c)
                    .map(|(n, _)| n.normalize_or_zero())
                    .collect()
            } else {
                let n =
                    files::read_normals(&self.path("normals", t), layout.tiles[t].core as usize)?;
                let mut n: Vec<Vec3> = if turn_all {
                    n.into_iter().map(|v| -v).collect()
                } else {
                    n
                };
                if let Some(runs) = d
                    .scan
                    .scanners
                    .as_deref()
                    .filter(|_| source == NormalSource::Pca)
                {
                    turn_toward_scanners(&mut n, &tile, runs);
                }
                n
            };
            let (lo, hi) = layout.loaded_box(t);
            // Inside by more than the rounding of a point's brick (relative to the halo, and
            // to the coordinates' own f32 resolution).
            let scale = lo.abs().max(hi.abs()).max_element();
            let margin = Vec3::splat((layout.halo() * 1e-4).max(scale * 1e-6));
            seconds.index += t0.elapsed().as_secs_f64();
            let t0 = Instant::now();
            let baked = tile::bake_ao(tile, &own, (lo + margin, hi - margin), &job)?;
            let path = self.path("results", t);
            files::write_results(&path, &baked)?;
            results.push(path);
            seconds.ao += t0.elapsed().as_secs_f64();
            self.observer
                .progress((t + 1) as f32 / layout.tiles.len() as f32);
        }
        Ok(results)
    }

    /// The input a last time, merged with the results into the output (`.ply` rows, or a
    /// `.glb`'s sections in a buffer file), written to a temporary file renamed into place.
    /// Returns the bytes written.
    fn encode(
        &self,
        points: &mut dyn PointStream,
        (scan, bounds): (&Scan, (Vec3, Vec3)),
        results: &[PathBuf],
        output: &Path,
    ) -> Result<usize, OutOfCoreError> {
        let tmp = io::temp_file_beside(output).map_err(|e| OutOfCoreError::work(output, e))?;
        let write_err = |e: std::io::Error| OutOfCoreError::work(output, e);
        let mut w = std::io::BufWriter::with_capacity(1 << 20, tmp.as_file());
        let mut out = match io::OutputFormat::from_path(output)? {
            OutputFormat::Glb => {
                let bin = tempfile::tempfile_in(&self.work).map_err(write_err)?;
                let total = usize::try_from(scan.count).unwrap_or(usize::MAX);
                Output::Glb(GlbChunks::new(total, bounds, scan.origin)?, bin)
            }
            _ => Output::Ply(
                PlyChunks::start(scan.count, self.opts.write.color_depth, false, &mut w)
                    .map_err(write_err)?,
            ),
        };
        let results = files::merge_down(results.to_vec(), OPEN_TILE_FILES, &self.work)?;
        let mut merged = Merged::open(&results)?;
        points.rewind()?;
        let mut next = 0u64;
        let extras = serde_json::Value::Null;
        while let Some(chunk) = points.next_chunk(CHUNK)? {
            let shaded = self.shade(&chunk, scan.origin, &mut merged, &mut next)?;
            let asset = PointAsset {
                origin: scan.origin,
                positions: &shaded.positions,
                normals: &shaded.normals,
                colors: &shaded.colors,
                ao: &shaded.ao,
                bent_normals: None,
                up: self.opts.up.unwrap_or_default(),
                extras: &extras,
                write: self.opts.write,
            };
            match &mut out {
                Output::Ply(ply) => ply.write(&asset, &mut w)?,
                Output::Glb(glb, bin) => glb.write(&asset, bin)?,
            }
        }
        match out {
            Output::Ply(ply) => ply.finish()?,
            Output::Glb(glb, mut bin) => {
                // The report so far, as an in-memory bake embeds it (its stages up to `ao`).
                let report = serde_json::to_value(&self.report)
                    .map_err(|e| OutOfCoreError::Internal(e.to_string()))?;
                glb.finish(&report, &mut bin, &mut w)?;
            }
        }
        std::io::Write::flush(&mut w).map_err(write_err)?;
        drop(w);
        let bytes = tmp.as_file().metadata().map_err(write_err)?.len() as usize;
        tmp.persist(output)
            .map_err(|e| OutOfCoreError::work(output, e.error))?;
        Ok(bytes)
    }

    /// One chunk of the output: positions recentred as the spill's, the results in order,
    /// the colours shaded.
    fn shade(
        &self,
        chunk: &PointChunk,
        origin: DVec3,
        merged: &mut Merged,
        next: &mut u64,
    ) -> Result<Shaded, OutOfCoreError> {
        let n = chunk.positions.len();
        let mut out = Shaded {
            positions: Vec::with_capacity(n),
            normals: Vec::with_capacity(n),
            colors: Vec::with_capacity(n),
            ao: Vec::with_capacity(n),
        };
        for (i, p) in chunk.positions.iter().enumerate() {
            let r = merged
                .next()?
                .filter(|r| r.index == *next)
                .ok_or_else(|| OutOfCoreError::Internal(format!("no result for point {next}")))?;
            *next += 1;
            let base = chunk
                .colors
                .as_ref()
                .map_or(Vec4::ONE, |c| clean_color(c[i]));
            let b = ao::brightness(r.ao, self.opts.value);
            out.positions.push((*p - origin).as_vec3());
            out.normals.push(r.normal);
            out.colors
                .push(Vec4::new(base.x * b, base.y * b, base.z * b, 1.0));
            out.ao.push(r.ao);
        }
        Ok(out)
    }
}

/// The output being written.
enum Output {
    Ply(PlyChunks),
    /// The `.glb`'s layout and its buffer's file.
    Glb(GlbChunks, std::fs::File),
}

struct Shaded {
    positions: Vec<Vec3>,
    normals: Vec<Vec3>,
    colors: Vec<Vec4>,
    ao: Vec<f32>,
}

fn cpu() -> Placement {
    Placement {
        device: "cpu".into(),
        adapter: None,
        gpu: None,
        fallback: None,
        describe: "cpu".into(),
    }
}

/// Pass one over the input: the count, the origin (the bounds' centre, as
/// [`Scene::from_world`] takes it) and whether the file's normals are all usable. A
/// non-finite position is refused as the in-core reader refuses it.
fn scan(points: &mut dyn PointStream) -> Result<Scan, OutOfCoreError> {
    let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
    let mut count = 0u64;
    let mut complete = true;
    while let Some(chunk) = points.next_chunk(CHUNK)? {
        for (i, p) in chunk.positions.iter().enumerate() {
            if !p.is_finite() {
                return Err(crate::scene::SceneError::NonFinitePosition {
                    index: count as usize + i,
                    value: format!("{} {} {}", p.x, p.y, p.z),
                }
                .into());
            }
            (lo, hi) = (lo.min(*p), hi.max(*p));
        }
        if let Some(ns) = &chunk.normals {
            complete &= ns.iter().all(|n| clean_normal(*n).length_squared() > 0.0);
        }
        count += chunk.positions.len() as u64;
    }
    if count == 0 {
        return Err(crate::scene::SceneError::Empty.into());
    }
    let origin = Scene::origin_of(lo, hi)?;
    // Recentred as in memory (`io::e57`), so that a point's way to its scanner is the same f32.
    let scanners = points.scanners().map(|runs| {
        runs.iter()
            .map(|r| (r.first, (r.scanner - origin).as_vec3()))
            .collect()
    });
    Ok(Scan {
        count,
        origin,
        normals: points.has_normals().then_some(complete),
        up: points.up(),
        meters_per_unit: points.meters_per_unit(),
        scanners,
    })
}

/// Turns a tile's estimated normals of its own points toward the scanner that saw each, as an
/// in-memory bake does after orienting them (`plan::stages`): where the scanner is known,
/// the side is the scanner's, whatever the orientation chose.
fn turn_toward_scanners(own: &mut [Vec3], tile: &files::TilePoints, runs: &[(u64, Vec3)]) {
    let points = tile.index.iter().zip(&tile.positions).zip(&tile.core);
    let own_points = points.filter(|(_, &core)| core).map(|(ip, _)| ip);
    for (n, (&index, &p)) in own.iter_mut().zip(own_points) {
        let run = runs.partition_point(|(first, _)| *first <= index);
        let Some(&(_, scanner)) = run.checked_sub(1).and_then(|r| runs.get(r)) else {
            continue;
        };
        let to_scanner = scanner - p;
        if to_scanner.is_finite() && n.dot(to_scanner) < 0.0 {
            *n = -*n;
        }
    }
}

/// The scene's coarse levels: every point through [`SceneReps`], pass after pass. Their cells
/// live beside every tile's bake, so they must fit in `limit` bytes (a share of
/// [`RESERVED_BYTES`]); counted as the first pass makes them.
fn scene_levels(
    lattice: &SceneLattice,
    spill: &Spill,
    limit: u64,
) -> Result<(Vec<crate::index::pyramid::Reps>, usize), OutOfCoreError> {
    let mut reps = lattice.scene_reps();
    if !reps.is_empty() {
        for _ in 0..SceneReps::PASSES {
            spill.for_each_chunk(CHUNK, |_, positions, _| {
                reps.add(positions);
                let bytes = (reps.cells() * SCENE_CELL_BYTES) as u64;
                if bytes > limit {
                    return Err(OutOfCoreError::Unsupported(format!(
                        "needs more than {limit} bytes for the scene's coarse levels ({} cells \
                         so far): give it a larger --memory-budget, whose tiles have wider halos",
                        reps.cells()
                    )));
                }
                Ok(())
            })?;
            reps.next_pass();
        }
    }
    let cells = reps.cells();
    Ok((reps.finish(), cells))
}
