//! aobake's k-nearest search (`Grid::knn_all`, what the PCA normals run) against a well-kept
//! Rust k-d tree crate, `kiddo` (its immutable trees and its bulk query API): the measurement
//! issue 22 asks for before keeping a k-NN search of our own (docs/benchmarks.md, "k nearest:
//! ours against kiddo").
//!
//! Two clouds: the bunny mesh sampled to `--points` points (aobake's sampler, seed 1), as the
//! paper table bakes it, and a seeded scan-like town tile (`--scan-points`: ground, box
//! buildings' walls and roofs, sampled by area with +-1 cm of noise;
//! `--scan-tilt` turns it off the axes). For each `k` of `--ks`
//! (neighbours besides the point itself: the normals stage at `--normals-k K` asks for K - 1),
//! every searcher finds the k nearest other points of every point, and each run times, in
//! turn (alternated, `--runs` rounds, the median reported; all on the same rayon pool of
//! `--threads` threads; `x ours` is the median over rounds of the round's total over ours):
//!
//! - `aobake grid`: the normals stage's own search, `spacing::knn_grid(points, k + 1)` (a grid
//!   sized for the k-nearest query, built twice when the first guess of its cell is off) and
//!   `Grid::knn_all(k)`; slots in cell order.
//! - `kiddo <tree>, input order`: the tree built over the points as given
//!   (`new_from_slice_parallel`) and `query_batch(points).nearest_n(k + 1)` (kiddo's bulk query,
//!   parallel over rayon, each point's own entry among its results), copied into k slots per
//!   point without the point itself: what would replace the grid outright.
//! - `kiddo <tree>, cell order`: the same over the grid's sorted positions, so queries that
//!   follow each other are near each other (the grid's build is counted): what
//!   `normals::pca::pca_normals`, which is handed the grid, would run instead of `knn_all`.
//!
//! Trees: `ImmutableKdTree<f32, 3>` (kiddo's recommended immutable tree: Eytzinger stems,
//! arena leaves of 32) and an Eytzinger tree with flat leaves of 32 (`FlatVec`), which built
//! fastest in a sweep of kiddo's leaf layouts and sizes.
//!
//! Checks, before any time is printed: on every point, the sorted squared distances of each
//! searcher's neighbours equal ours within f32 rounding (the neighbours themselves may differ
//! where distances tie), and on `--check-points` points spread over the cloud, both equal a
//! brute-force scan of all points.
//!
//!     cargo run --release --manifest-path tools/bench-knn-crates/Cargo.toml -- [--model assets/bunny.ply]
//!         [--points 300000] [--scan-points 1000000] [--ks 6,12,24] [--runs 5]

use std::num::NonZeroUsize;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, ensure, Context};
use aobake::index::{spacing, Grid};
use aobake::scene::Scene;
use clap::Parser;
use glam::{DVec3, Quat, Vec3};
use kiddo::kd_tree::KdTree;
use kiddo::leaf_strategy::FlatVec;
use kiddo::stem_strategy::Eytzinger;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

#[derive(Parser)]
struct Args {
    #[arg(long, default_value = "assets/bunny.ply")]
    model: PathBuf,
    /// Points sampled from the model (0: skip the model).
    #[arg(long, default_value_t = 300_000)]
    points: usize,
    /// Points of the scan-like town tile (0: skip it).
    #[arg(long, default_value_t = 1_000_000)]
    scan_points: usize,
    /// Degrees the town tile is turned about the axis (1, 1, 0), so that its ground, walls and
    /// roofs lie along no coordinate axis (0: as built, Z up).
    #[arg(long, default_value_t = 0.0)]
    scan_tilt: f32,
    /// Neighbours per point besides itself, one table row each.
    #[arg(long, value_delimiter = ',', default_value = "6,12,24")]
    ks: Vec<usize>,
    /// Timed rounds per k (every searcher once per round, in turn; medians are printed).
    #[arg(long, default_value_t = 5)]
    runs: usize,
    /// Threads of the rayon pool every searcher runs on.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Points checked against a brute-force scan, per cloud and k.
    #[arg(long, default_value_t = 2000)]
    check_points: usize,
    /// Time only aobake's grid, without checks or statistics (for a profiler).
    #[arg(long)]
    only_ours: bool,
}

type Dist = SquaredEuclidean<f32>;
type FlatTree = KdTree<f32, u32, Eytzinger, FlatVec<f32, u32, 3, 32>, 3, 32>;

/// k nearest other points of every point: `k` slots per point, `u32::MAX` where unused.
struct Lists {
    /// The order of the points the slots follow: `order[j]` is the input index of slot row j
    /// (the grid's cell order, or the identity).
    order: Vec<u32>,
    /// Input indices of the neighbours.
    slots: Vec<u32>,
}

/// One searcher's times of one round, seconds.
#[derive(Clone, Copy, Default)]
struct Times {
    grid: f64,
    tree: f64,
    query: f64,
}

impl Times {
    fn total(&self) -> f64 {
        self.grid + self.tree + self.query
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Searcher {
    Ours,
    Kiddo { flat: bool, cell_order: bool },
}

impl Searcher {
    const ALL: [Searcher; 5] = [
        Searcher::Ours,
        Searcher::Kiddo {
            flat: false,
            cell_order: false,
        },
        Searcher::Kiddo {
            flat: false,
            cell_order: true,
        },
        Searcher::Kiddo {
            flat: true,
            cell_order: false,
        },
        Searcher::Kiddo {
            flat: true,
            cell_order: true,
        },
    ];

    fn name(self) -> String {
        match self {
            Searcher::Ours => "aobake grid + knn_all".into(),
            Searcher::Kiddo { flat, cell_order } => format!(
                "kiddo {}, {} order",
                if flat {
                    "FlatVec<32>"
                } else {
                    "ImmutableKdTree"
                },
                if cell_order { "cell" } else { "input" }
            ),
        }
    }

    /// Finds the k nearest other points of every point of `points`, timed.
    fn run(self, points: &[Vec3], k: usize) -> anyhow::Result<(Lists, Times)> {
        let mut times = Times::default();
        let start = Instant::now();
        match self {
            Searcher::Ours => {
                let grid = spacing::knn_grid(points, k + 1)?;
                times.grid = start.elapsed().as_secs_f64();
                let start = Instant::now();
                let mut slots = grid.knn_all(k);
                times.query = start.elapsed().as_secs_f64();
                // To input indices, outside the clock.
                let order = grid.order();
                for s in slots.iter_mut().filter(|s| **s != u32::MAX) {
                    *s = order[*s as usize];
                }
                Ok((
                    Lists {
                        order: order.to_vec(),
                        slots,
                    },
                    times,
                ))
            }
            Searcher::Kiddo { flat, cell_order } => {
                let (grid, coords) = if cell_order {
                    let grid = spacing::knn_grid(points, k + 1)?;
                    let coords: Vec<[f32; 3]> = grid
                        .sorted_positions()
                        .iter()
                        .map(|p| p.to_array())
                        .collect();
                    (Some(grid), coords)
                } else {
                    (None, points.iter().map(|p| p.to_array()).collect())
                };
                times.grid = start.elapsed().as_secs_f64();
                let (mut slots, tree, query) = if flat {
                    kiddo_lists(&coords, k, FlatTree::new_from_slice_parallel)?
                } else {
                    kiddo_lists(
                        &coords,
                        k,
                        ImmutableKdTree::<f32, 3>::new_from_slice_parallel,
                    )?
                };
                (times.tree, times.query) = (tree, query);
                let order = match grid {
                    // Cell-order indices to input indices, outside the clock.
                    Some(grid) => {
                        let order = grid.order().to_vec();
                        for s in slots.iter_mut().filter(|s| **s != u32::MAX) {
                            *s = order[*s as usize];
                        }
                        order
                    }
                    None => (0..points.len() as u32).collect(),
                };
                Ok((Lists { order, slots }, times))
            }
        }
    }
}

/// A kiddo tree over `coords` (built by `build`) and the k nearest other points of each, as
/// k slots per point (indices into `coords`); the seconds of the build and of the queries.
fn kiddo_lists<T, E: std::fmt::Debug>(
    coords: &[[f32; 3]],
    k: usize,
    build: impl FnOnce(&[[f32; 3]]) -> Result<T, E>,
) -> anyhow::Result<(Vec<u32>, f64, f64)>
where
    T: KiddoQuery,
{
    let start = Instant::now();
    let tree = build(coords).map_err(|e| anyhow::anyhow!("kiddo build: {e:?}"))?;
    let built = start.elapsed().as_secs_f64();
    let start = Instant::now();
    let slots = tree.knn_slots(coords, k);
    Ok((slots, built, start.elapsed().as_secs_f64()))
}

/// The bulk k-nearest query of both kiddo trees, into k slots per point without the point
/// itself (the first result whose item is the query's own index; where coincident points
/// make it not among the k + 1, the last result is dropped instead).
trait KiddoQuery {
    fn knn_slots(&self, coords: &[[f32; 3]], k: usize) -> Vec<u32>;
}

macro_rules! kiddo_query {
    ($tree:ty) => {
        impl KiddoQuery for $tree {
            fn knn_slots(&self, coords: &[[f32; 3]], k: usize) -> Vec<u32> {
                let n = NonZeroUsize::new(k + 1).expect("k + 1 > 0");
                let groups = self.query_batch(coords).nearest_n::<Dist>(n).execute();
                let mut slots = vec![u32::MAX; coords.len() * k];
                slots
                    .par_chunks_mut(k.max(1))
                    .enumerate()
                    .for_each(|(i, out)| {
                        let found = groups.get(i).unwrap_or(&[]);
                        let own = found.iter().position(|r| r.item as usize == i);
                        let others = found
                            .iter()
                            .enumerate()
                            .filter(|&(at, _)| Some(at) != own)
                            .map(|(_, r)| r.item);
                        for (slot, q) in out.iter_mut().zip(others) {
                            *slot = q;
                        }
                    });
                slots
            }
        }
    };
}
kiddo_query!(ImmutableKdTree<f32, 3>);
kiddo_query!(FlatTree);

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    ensure!(
        args.ks.iter().all(|&k| k >= 1),
        "every k must be at least 1"
    );
    rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads)
        .build_global()
        .context("the rayon pool")?;
    let mut clouds = Vec::new();
    if args.points > 0 {
        let scene = aobake::io::read_path(&args.model)?;
        if !scene.is_mesh() {
            bail!("{}: the bench needs a mesh", args.model.display());
        }
        let samples = aobake::geometry::sampling::sample_mesh(&scene, args.points, 1)?;
        clouds.push((
            format!("{} sampled", args.model.display()),
            samples.positions,
        ));
    }
    if args.scan_points > 0 {
        clouds.push((
            if args.scan_tilt == 0.0 {
                "scan-like town tile".to_string()
            } else {
                format!("town tile turned {} degrees", args.scan_tilt)
            },
            town(args.scan_points, 7, args.scan_tilt)?,
        ));
    }
    println!(
        "kiddo 6.3 against aobake's grid: {} threads, median of {} alternated rounds, ms",
        rayon::current_num_threads(),
        args.runs
    );
    println!();
    println!(
        "| cloud | points | k | searcher | grid | tree | queries | total | x ours | block candidates per point |"
    );
    println!("|---|---:|---:|---|---:|---:|---:|---:|---:|---:|");
    for (name, points) in &clouds {
        for &k in &args.ks {
            measure(name, points, k, &args)?;
        }
    }
    Ok(())
}

/// Checks every searcher against ours (and both against brute force on a subset), then runs
/// the alternated rounds and prints one row per searcher.
fn measure(name: &str, points: &[Vec3], k: usize, args: &Args) -> anyhow::Result<()> {
    let searchers: &[Searcher] = if args.only_ours {
        &[Searcher::Ours]
    } else {
        &Searcher::ALL
    };
    if !args.only_ours {
        let (ours, _) = Searcher::Ours.run(points, k)?;
        let ours = by_input(points, &ours, k);
        brute_force_check(points, &ours.0, k, args.check_points)
            .with_context(|| format!("{name}, k = {k}: aobake grid against brute force"))?;
        for &s in &searchers[1..] {
            let (lists, _) = s.run(points, k)?;
            let theirs = by_input(points, &lists, k);
            let differ = compare(&ours, &theirs, k)
                .with_context(|| format!("{name}, k = {k}: {} against ours", s.name()))?;
            brute_force_check(points, &theirs.0, k, args.check_points)
                .with_context(|| format!("{name}, k = {k}: {} against brute force", s.name()))?;
            eprintln!(
                "{name}, k = {k}: {} finds our distances on all {} points (other neighbours \
                 at tied distances on {differ}); both agree with brute force on {} points",
                s.name(),
                points.len(),
                args.check_points.min(points.len())
            );
        }
    }
    let mut times: Vec<Vec<Times>> = vec![Vec::new(); searchers.len()];
    for _ in 0..args.runs.max(1) {
        for (s, t) in searchers.iter().zip(&mut times) {
            let (lists, time) = s.run(points, k)?;
            drop(lists);
            t.push(time);
        }
    }
    let (candidates, rings, per_cell) = if args.only_ours {
        (f64::NAN, f64::NAN, f64::NAN)
    } else {
        block_stats(points, k)?
    };
    eprintln!(
        "{name}, k = {k}: {per_cell:.2} points per occupied cell, {candidates:.1} candidates \
         per point in its 3x3x3 block, {:.2} % of points go on with the ring search",
        rings * 100.0
    );
    for (s, t) in searchers.iter().zip(&times) {
        let total = median(t.iter().map(Times::total));
        let ms = |f: fn(&Times) -> f64| median(t.iter().map(f)) * 1e3;
        let blank_or = |show: bool, v: f64| {
            if show {
                format!("{v:.1}")
            } else {
                String::new()
            }
        };
        let (ours, input_order) = (
            *s == Searcher::Ours,
            matches!(
                s,
                Searcher::Kiddo {
                    cell_order: false,
                    ..
                }
            ),
        );
        println!(
            "| {name} | {} | {k} | {} | {} | {} | {:.1} | {:.1} | {:.2} | {} |",
            points.len(),
            s.name(),
            blank_or(!input_order, ms(|t| t.grid)),
            blank_or(!ours, ms(|t| t.tree)),
            ms(|t| t.query),
            total * 1e3,
            // Each round's ratio to ours in that round, then their median: robust to the
            // machine's speed drifting between rounds.
            median(t.iter().zip(&times[0]).map(|(a, o)| a.total() / o.total())),
            blank_or(ours, candidates),
        );
    }
    Ok(())
}

fn median(values: impl Iterator<Item = f64>) -> f64 {
    let mut v: Vec<f64> = values.collect();
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Per input point, k slots each: the ascending squared distances of its listed neighbours
/// (`INFINITY` for unused slots), computed the same way for every searcher, and the
/// neighbours' input indices, ascending.
fn by_input(points: &[Vec3], lists: &Lists, k: usize) -> (Vec<f32>, Vec<u32>) {
    let mut dists = vec![f32::INFINITY; points.len() * k];
    let mut sets = vec![u32::MAX; points.len() * k];
    for (row, &i) in lists.order.iter().enumerate() {
        let (p, at) = (points[i as usize], i as usize * k..(i as usize + 1) * k);
        let listed = &lists.slots[row * k..(row + 1) * k];
        let (d, set) = (&mut dists[at.clone()], &mut sets[at]);
        set.copy_from_slice(listed);
        set.sort_unstable();
        for (d, &q) in d.iter_mut().zip(listed) {
            if q != u32::MAX {
                *d = (points[q as usize] - p).length_squared();
            }
        }
        d.sort_by(f32::total_cmp);
    }
    (dists, sets)
}

/// Whether two squared distances are equal but for f32 rounding of the difference and squares.
fn same_distance(a: f32, b: f32) -> bool {
    a == b || (a - b).abs() <= 4.0 * f32::EPSILON * a.max(b)
}

/// Fails where any point's sorted distances differ beyond rounding; returns on how many points
/// the neighbours differ all the same (ties, or distances equal to rounding, broken otherwise).
fn compare(
    ours: &(Vec<f32>, Vec<u32>),
    theirs: &(Vec<f32>, Vec<u32>),
    k: usize,
) -> anyhow::Result<usize> {
    for (i, (a, b)) in ours.0.chunks(k).zip(theirs.0.chunks(k)).enumerate() {
        if let Some(at) = (0..k).find(|&j| !same_distance(a[j], b[j])) {
            bail!(
                "point {i}: neighbour {at} at squared distance {} against {}",
                a[at],
                b[at]
            );
        }
    }
    Ok(ours
        .1
        .chunks(k)
        .zip(theirs.1.chunks(k))
        .filter(|(a, b)| a != b)
        .count())
}

/// Compares the listed distances of `count` points spread over the cloud with the k smallest
/// of a scan over every other point.
fn brute_force_check(points: &[Vec3], dists: &[f32], k: usize, count: usize) -> anyhow::Result<()> {
    let n = points.len();
    let step = (n / count.max(1)).max(1);
    let queries: Vec<usize> = (0..n).step_by(step).take(count).collect();
    queries.par_iter().try_for_each(|&i| {
        let p = points[i];
        let mut all: Vec<f32> = points
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i)
            .map(|(_, q)| (*q - p).length_squared())
            .collect();
        let kk = k.min(all.len());
        if kk > 0 && kk < all.len() {
            all.select_nth_unstable_by(kk - 1, f32::total_cmp);
        }
        all.truncate(kk);
        all.sort_by(f32::total_cmp);
        all.resize(k, f32::INFINITY);
        let listed = &dists[i * k..(i + 1) * k];
        match (0..k).find(|&j| !same_distance(all[j], listed[j])) {
            Some(at) => bail!(
                "point {i}: neighbour {at} at squared distance {} against brute force {}",
                listed[at],
                all[at]
            ),
            None => Ok(()),
        }
    })
}

/// What `knn_all` scans, in the grid the normals stage builds for k: the mean number of other
/// points in the 3x3x3 block of cells around each point's cell (its candidates before any ring
/// search), the share of points whose k-th neighbour lies beyond the block's nearest inner
/// face (those go on with the ring search), and the mean points per occupied cell.
fn block_stats(points: &[Vec3], k: usize) -> anyhow::Result<(f64, f64, f64)> {
    let grid: Grid = spacing::knn_grid(points, k + 1)?;
    let lists = grid.knn_all(k);
    let frame = grid.frame();
    let pts = grid.sorted_positions();
    let (candidates, rings): (usize, usize) = (0..grid.cell_count())
        .into_par_iter()
        .map(|c| {
            let block: usize = grid.neighbour_runs(c).iter().map(|r| r.len()).sum();
            let coords = grid.cell_coords(c);
            let lo = frame.min + Vec3::from_array(coords.map(|v| (v - 1) as f32)) * frame.cell;
            let hi = lo + Vec3::splat(3.0 * frame.cell);
            let rings = grid
                .cell_points(c)
                .filter(|&j| {
                    let p = pts[j];
                    let mut bound = f32::INFINITY;
                    for a in 0..3 {
                        if coords[a] - 1 > 0 {
                            bound = bound.min(p[a] - lo[a]);
                        }
                        if coords[a] + 2 < frame.dims[a] {
                            bound = bound.min(hi[a] - p[a]);
                        }
                    }
                    let bound = bound.max(0.0);
                    let last = lists[(j + 1) * k - 1];
                    last == u32::MAX || (pts[last as usize] - p).length_squared() > bound * bound
                })
                .count();
            (grid.cell_points(c).len() * (block - 1), rings)
        })
        .reduce(|| (0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
    let n = points.len() as f64;
    Ok((
        candidates as f64 / n,
        rings as f64 / n,
        n / grid.cell_count() as f64,
    ))
}

/// A seeded scan-like town tile of about `count` points: 8 x 8 blocks of 50 m with streets,
/// most blocks one box building 6 to 30 m high (walls and a flat roof, no ground under it),
/// a quarter of them open plazas; sampled uniformly by area with aobake's sampler, then uniform
/// noise of +-1 cm on each coordinate, then turned `tilt_degrees` about (1, 1, 0).
fn town(count: usize, seed: u64, tilt_degrees: f32) -> anyhow::Result<Vec<Vec3>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut world: Vec<DVec3> = Vec::new();
    let mut triangles: Vec<[u64; 3]> = Vec::new();
    let mut quad = |corners: [DVec3; 4]| {
        let base = world.len() as u64;
        world.extend(corners);
        triangles.push([base, base + 1, base + 2]);
        triangles.push([base, base + 2, base + 3]);
    };
    let flat = |x0: f64, y0: f64, x1: f64, y1: f64, z: f64| {
        [
            DVec3::new(x0, y0, z),
            DVec3::new(x1, y0, z),
            DVec3::new(x1, y1, z),
            DVec3::new(x0, y1, z),
        ]
    };
    let (block, street) = (50.0, 12.0);
    for bx in 0..8 {
        for by in 0..8 {
            let (bx, by) = (bx as f64 * block, by as f64 * block);
            if rng.random::<f64>() < 0.25 {
                quad(flat(bx, by, bx + block, by + block, 0.0));
                continue;
            }
            let room = block - street;
            let (w, d) = (
                10.0 + rng.random::<f64>() * (room - 10.0),
                10.0 + rng.random::<f64>() * (room - 10.0),
            );
            let x0 = bx + street / 2.0 + rng.random::<f64>() * (room - w);
            let y0 = by + street / 2.0 + rng.random::<f64>() * (room - d);
            let (x1, y1) = (x0 + w, y0 + d);
            let h = 6.0 + rng.random::<f64>() * 24.0;
            // The ground around the footprint, as four rectangles.
            quad(flat(bx, by, bx + block, y0, 0.0));
            quad(flat(bx, y1, bx + block, by + block, 0.0));
            quad(flat(bx, y0, x0, y1, 0.0));
            quad(flat(x1, y0, bx + block, y1, 0.0));
            quad(flat(x0, y0, x1, y1, h));
            let c = [
                DVec3::new(x0, y0, 0.0),
                DVec3::new(x1, y0, 0.0),
                DVec3::new(x1, y1, 0.0),
                DVec3::new(x0, y1, 0.0),
            ];
            for a in 0..4 {
                let (p, q) = (c[a], c[(a + 1) % 4]);
                let up = DVec3::new(0.0, 0.0, h);
                quad([p, q, q + up, p + up]);
            }
        }
    }
    let scene = Scene::from_world(world, None, None, triangles)?;
    let samples = aobake::geometry::sampling::sample_mesh(&scene, count, seed)?;
    let mut noise = || (rng.random::<f32>() - 0.5) * 0.02;
    let turn = Quat::from_axis_angle(
        Vec3::new(1.0, 1.0, 0.0).normalize(),
        tilt_degrees.to_radians(),
    );
    Ok(samples
        .positions
        .into_iter()
        .map(|p| turn * (p + Vec3::new(noise(), noise(), noise())))
        .collect())
}
