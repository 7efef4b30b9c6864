//! Consistent normal orientation, after Hoppe et al. 1992.
//!
//! Normals are flipped to agree with their neighbours along a minimum spanning tree of the
//! symmetric k-nearest graph, with edge weight `1 - |n_i . n_j|`: the tree follows smooth
//! surface first and crosses creases last, where a flip decision is least reliable.
//!
//! Each connected component starts from its point farthest from the cloud's centroid, whose
//! normal is turned away from the centroid: on a closed surface that point is extreme, so its
//! outward side is known. Open sheets have no inside; there the rule still gives one consistent
//! side, and users with a preferred side pass their normals (`--normals keep`).
//! Points with a fixed normal (given by the input) are seeds that are never flipped.
//!
//! Where the up axis is known (a scan, or `--up`), it decides each component's side instead:
//! a scan is an open sheet whose farthest point is a corner of the ground, which the
//! centroid rule turns downward, so every ground normal would face the soil. A component
//! whose decisively vertical normals face down more than twice as often as up is flipped
//! whole (a closed object, whose top and bottom balance, keeps the centroid's outward side).
//!
//! The tree is grown in parallel, in two levels:
//! 1. The points (in the k-nearest grid's cell order, so a run of them is a slab of space)
//!    are cut into blocks of [`BLOCK`]. Each block grows its own trees by Prim, through the
//!    edges inside it that are light (normal lines within 20 degrees: [`LOCAL_CAP`]), and
//!    flips its normals along them.
//! 2. The stitch joins those trees by Kruskal over every other edge (heavy ones, and those
//!    between blocks), lightest first, keeping each tree's side relative to its root.
//!
//! The heavy edges taken are then those of one minimum tree over the whole graph (up to the
//! order of ties within a bucket): Kruskal over the whole graph, once it has taken the light
//! edges, has the components of the light subgraph, which the blocks' trees and the light
//! edges between them also make (a block's tree is a component of its light subgraph, so
//! every bridge inside a block is heavy); from there both take the same heavy edges in the
//! same order. Only the light edges taken may differ. The sides they give agree as long as
//! the light subgraph has no cycle that flips a normal going round it, which needs normals
//! turning by 180 degrees in steps of under 20: noise of a few spacings, where no tree
//! orients well (docs/benchmarks.md measures where the two differ). The blocks are a count of
//! points, not of threads, so the answer does not depend on the machine.
//!
//! Prim's queue is a bucket queue over quantised weights rather than a binary heap: the tree is
//! then minimal up to the quantum (0.1 degree), which no orientation decision depends on, and
//! each push and pop is O(1) (a heap made this stage 20 times slower than the AO scan).

use std::ops::Range;

use glam::Vec3;
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU8, Ordering::Relaxed};

/// Nearest neighbours per point that make edges of the graph (before symmetrisation).
pub const GRAPH_K: usize = 6;
/// Buckets of the priority queue: edge weights are quantised, linear in the angle between the
/// two normals (`sqrt(1 - |cos|)`), about 0.1 degree per bucket.
const BUCKETS: usize = 1024;

/// A normal this close to the up axis (the cosine) is "decisively" up or down.
pub const UP_DECISIVE: f32 = 0.5;

/// Orients `normals` in place. `neighbours` holds `k` slots per point (`u32::MAX` unused).
pub fn orient_normals(
    positions: &[Vec3],
    normals: &mut [Vec3],
    neighbours: &[u32],
    k: usize,
    fixed: Option<&[bool]>,
) {
    orient_normals_with_up(positions, normals, neighbours, k, fixed, None);
}

/// [`orient_normals`], then each component without a fixed normal turned to face `up` when
/// its normals say it faces down (module docs). Returns the points so turned.
pub fn orient_normals_with_up(
    positions: &[Vec3],
    normals: &mut [Vec3],
    neighbours: &[u32],
    k: usize,
    fixed: Option<&[bool]>,
    up: Option<Vec3>,
) -> usize {
    let graph = NeighbourGraph::from_lists(positions.len(), neighbours, k);
    orient_on_graph(&graph, positions, normals, fixed, up)
}

/// [`orient_normals_with_up`] over a graph built beforehand, so that a caller can free the
/// k-nearest lists (k slots per point) before the propagation's own buffers are made.
pub fn orient_on_graph(
    graph: &NeighbourGraph,
    positions: &[Vec3],
    normals: &mut [Vec3],
    fixed: Option<&[bool]>,
    up: Option<Vec3>,
) -> usize {
    orient_rows(graph, positions, normals, fixed, up)
}

/// [`orient_on_graph`] over any rows (the tests hold the graph to rows with every copy).
fn orient_rows(
    graph: &(impl Rows + Sync),
    positions: &[Vec3],
    normals: &mut [Vec3],
    fixed: Option<&[bool]>,
    up: Option<Vec3>,
) -> usize {
    orient_split(graph, positions, normals, fixed, up, SPLIT)
}

/// How the growth is split into blocks (module docs); the tests vary it.
#[derive(Clone, Copy, Debug)]
struct Split {
    /// Points per block, at most 2^16: a block numbers its trees in a `u16`.
    block: usize,
    /// The heaviest bucket a block grows through; heavier edges are left to the stitch.
    cap: u16,
    /// Whether entries that cannot win are left out of a block's queue (always, but in a
    /// test's reference).
    filter: bool,
}

/// Points per block: enough blocks for every core from a few hundred thousand points on, few
/// enough that the stitch is small (measured: docs/benchmarks.md).
const BLOCK: usize = 1 << 14;
const _: () = assert!(BLOCK <= 1 << 16);
/// `bucket_of(1 - cos 20 degrees)`: an edge whose normals lie further apart is a crease (or
/// noise), where the stitch decides in the order of one tree over the whole graph.
const LOCAL_CAP: u16 = 251;

const SPLIT: Split = Split {
    block: BLOCK,
    cap: LOCAL_CAP,
    filter: true,
};

/// The propagation over the symmetric graph, then each component turned by its seed's rule
/// (or by `up`, module docs); returns the points `up` turned.
fn orient_split(
    graph: &(impl Rows + Sync),
    positions: &[Vec3],
    normals: &mut [Vec3],
    fixed: Option<&[bool]>,
    up: Option<Vec3>,
    split: Split,
) -> usize {
    debug_assert!((1..=1 << 16).contains(&split.block), "{split:?}");
    if positions.is_empty() {
        return 0;
    }
    let centroid = positions.iter().copied().sum::<Vec3>() / positions.len() as f32;
    let (trees, pinned) = grow_blocks(graph, normals, fixed, split);
    let (tree_list, bridges) = survey(graph, positions, normals, &trees, centroid, up);
    let mut forest = stitch(&trees, &pinned, bridges);
    let (flips, turned) = decide_sides(&mut forest, &tree_list, normals, positions, centroid, up);
    turn_trees(normals, &trees, &flips);
    turned
}

/// Step 1: each block grows its own trees through its light edges, in parallel. Returns the
/// trees, and whether each block's tree 0 grew from fixed normals.
fn grow_blocks(
    graph: &(impl Rows + Sync),
    normals: &mut [Vec3],
    fixed: Option<&[bool]>,
    split: Split,
) -> (Trees, Vec<bool>) {
    let mut labels = vec![0u16; normals.len()];
    // Each worker reuses one scratch from block to block: allocated per block, the workers'
    // arenas kept about 8 bytes a point of the later stages resident at 10^7 points
    // (measured: docs/benchmarks.md).
    let grown: Vec<Grown> = normals
        .par_chunks_mut(split.block)
        .zip(labels.par_chunks_mut(split.block))
        .enumerate()
        .map_init(
            || (Marks::new(0, split.filter), BucketQueue::new()),
            |(marks, queue), (b, (normals, labels))| {
                marks.reset(normals.len());
                let scratch = (marks, queue);
                grow_block(
                    graph,
                    b * split.block,
                    normals,
                    labels,
                    fixed,
                    split,
                    scratch,
                )
            },
        )
        .collect();
    let pinned = grown.iter().map(|g| g.pinned).collect();
    (Trees::number(&grown, labels, split.block), pinned)
}

/// Step 2: what each tree holds, and the lightest edge between each pair of trees. The trees
/// are written into one array made here, and each worker gathers its blocks' bridges in one
/// list (allocations per block in the workers kept memory resident, as in step 1).
fn survey(
    graph: &(impl Rows + Sync),
    positions: &[Vec3],
    normals: &[Vec3],
    trees: &Trees,
    centroid: Vec3,
    up: Option<Vec3>,
) -> (Vec<Tree>, Vec<Bridge>) {
    let empty = Tree {
        seed: 0,
        seed_d2: 0,
        size: 0,
        up: 0,
        down: 0,
    };
    let blocks = trees.base.len() - 1;
    let mut tree_list = vec![empty; trees.base[blocks] as usize];
    let mut per_block = Vec::with_capacity(blocks);
    let mut rest = &mut tree_list[..];
    for b in 0..blocks {
        let (head, tail) = rest.split_at_mut((trees.base[b + 1] - trees.base[b]) as usize);
        per_block.push((b, head));
        rest = tail;
    }
    let reader = Survey {
        graph,
        positions,
        normals,
        trees,
        centroid,
        up,
    };
    let bridges = per_block
        .into_par_iter()
        .fold(
            || (Vec::new(), Vec::new()),
            |(mut block_bridges, mut all), (b, local)| {
                block_bridges.clear();
                reader.block(b, local, &mut block_bridges);
                all.extend_from_slice(&block_bridges);
                (block_bridges, all)
            },
        )
        .map(|(_, all)| all)
        .reduce(Vec::new, |mut a, b| {
            a.extend(b);
            a
        });
    (tree_list, bridges)
}

/// Step 3: Kruskal over the bridges, lightest first (ties by the trees' numbers), every tree
/// that holds a fixed normal joined to one anchor beforehand (as a growth from all of them at
/// once). The anchor is the last node of the forest.
fn stitch(trees: &Trees, pinned: &[bool], mut bridges: Vec<Bridge>) -> Forest {
    let count = *trees.base.last().unwrap_or(&0);
    let anchor = count;
    let mut forest = Forest::new(count as usize + 1);
    for (b, _) in pinned.iter().enumerate().filter(|(_, p)| **p) {
        forest.union(trees.base[b], anchor, false);
    }
    bridges.par_sort_unstable();
    for e in &bridges {
        forest.union(e.a, e.b, e.flip);
    }
    forest
}

/// Step 4: every point turned with its tree.
fn turn_trees(normals: &mut [Vec3], trees: &Trees, flips: &[bool]) {
    normals
        .par_chunks_mut(trees.block)
        .zip(trees.labels.par_chunks(trees.block))
        .enumerate()
        .for_each(|(b, (normals, labels))| {
            let base = trees.base[b] as usize;
            for (n, &t) in normals.iter_mut().zip(labels) {
                if flips[base + t as usize] {
                    *n = -*n;
                }
            }
        });
}

/// What a block's growth leaves besides its labels.
struct Grown {
    /// Trees grown in the block (up to 2^16).
    trees: u32,
    /// Whether tree 0 grew from the block's fixed normals.
    pinned: bool,
}

/// Every point's tree: a block's trees are numbered from `base[block]`.
struct Trees {
    base: Vec<u32>,
    labels: Vec<u16>,
    block: usize,
}

impl Trees {
    fn number(grown: &[Grown], labels: Vec<u16>, block: usize) -> Trees {
        let mut base = Vec::with_capacity(grown.len() + 1);
        let mut total = 0u32;
        for g in grown {
            base.push(total);
            total += g.trees;
        }
        base.push(total);
        Trees {
            base,
            labels,
            block,
        }
    }

    fn of(&self, i: usize) -> u32 {
        self.base[i / self.block] + self.labels[i] as u32
    }
}

/// One tree of a block's growth.
#[derive(Clone, Copy)]
struct Tree {
    /// Its point farthest from the centroid (the lowest index of a tie), the squared
    /// distance's bits (non-negative floats order like their bits).
    seed: u32,
    seed_d2: u32,
    size: u32,
    /// Its normals decisively up and down (along `up`), as the growth left them.
    up: u32,
    down: u32,
}

/// The lightest edge found between two trees `a < b`, and whether their normals disagree
/// across it. Ordered lightest first, then by the trees, so the stitch is deterministic.
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
struct Bridge {
    bucket: u16,
    a: u32,
    b: u32,
    flip: bool,
}

/// Grows the trees of the block starting at `lo` through its edges of at most `split.cap`,
/// flipping its normals to agree along them and labelling each point with its tree. The
/// growth from the block's fixed normals comes first, as tree 0.
fn grow_block(
    graph: &impl Rows,
    lo: usize,
    normals: &mut [Vec3],
    labels: &mut [u16],
    fixed: Option<&[bool]>,
    split: Split,
    (marks, queue): (&mut Marks, &mut BucketQueue),
) -> Grown {
    let len = normals.len();
    let mut block = Block {
        graph,
        lo,
        cap: split.cap,
        marks,
        normals,
        labels,
        queue,
    };
    // No list of the fixed points: a list per block was an allocation in a worker thread.
    let is_fixed = |i: usize| fixed.is_some_and(|f| f[lo + i]);
    let pinned = (0..len).any(is_fixed);
    let mut trees = 0u32;
    if pinned {
        for i in (0..len).filter(|&i| is_fixed(i)) {
            block.reach(i, 0);
        }
        block.grow(0);
        trees = 1;
    }
    for i in 0..len {
        if !block.marks.visited(i) {
            // At most `len` trees, and `len` is at most 2^16.
            let tree = trees as u16;
            block.reach(i, tree);
            block.grow(tree);
            trees += 1;
        }
    }
    Grown { trees, pinned }
}

/// A block's growth: lazy Prim over the block's light edges, in local indices.
struct Block<'a, G> {
    graph: &'a G,
    lo: usize,
    cap: u16,
    normals: &'a mut [Vec3],
    labels: &'a mut [u16],
    marks: &'a mut Marks,
    queue: &'a mut BucketQueue,
}

impl<G: Rows> Block<'_, G> {
    /// Pops the lightest edge to an unvisited point and orients it from its parent.
    fn grow(&mut self, tree: u16) {
        while let Some(entry) = self.queue.pop() {
            let node = (entry & NODE_MASK) as usize;
            if self.marks.visited(node) {
                continue;
            }
            if entry & FLIP != 0 {
                self.normals[node] = -self.normals[node];
            }
            self.reach(node, tree);
        }
    }

    fn reach(&mut self, node: usize, tree: u16) {
        self.marks.visit(node);
        self.labels[node] = tree;
        self.push_edges(node);
    }

    /// Queues the light edges from `from` to its unvisited neighbours in the block. The
    /// weight is computed here, at the push, not for every adjacency entry up front: it
    /// ignores the normals' signs (which the growth flips), and a pass over all entries took
    /// as long as the pushes' own dot products and roots, which reach only the entries whose
    /// far end is still unvisited (measured: docs/benchmarks.md). The flip is decided here
    /// too: `from` is final, and `to`'s normal changes only when `to` is visited, so the sign
    /// of their dot product at the pop is the sign now.
    fn push_edges(&mut self, from: usize) {
        let Block {
            graph,
            lo,
            cap,
            normals,
            marks,
            queue,
            ..
        } = self;
        let (lo, cap, len) = (*lo, *cap, normals.len());
        let nf = normals[from];
        graph.for_each_in_row(lo + from, |to| {
            let Some(to) = (to as usize).checked_sub(lo).filter(|&t| t < len) else {
                return;
            };
            if !marks.visited(to) {
                let cos = nf.dot(normals[to]);
                let bucket = bucket_of(1.0 - cos.abs().min(1.0));
                if bucket <= cap && marks.offer(to, bucket) {
                    queue.push(bucket, to as u32 | if cos < 0.0 { FLIP } else { 0 });
                }
            }
        });
    }
}

/// What [`survey`] reads.
struct Survey<'a, G> {
    graph: &'a G,
    positions: &'a [Vec3],
    normals: &'a [Vec3],
    trees: &'a Trees,
    centroid: Vec3,
    up: Option<Vec3>,
}

impl<G: Rows> Survey<'_, G> {
    /// Block `b`'s trees into `local`, and into `bridges` the lightest edge from each of them
    /// to each other tree it touches, each edge seen from its lower end.
    fn block(&self, b: usize, local: &mut [Tree], bridges: &mut Vec<Bridge>) {
        let (trees, normals) = (self.trees, self.normals);
        let lo = b * trees.block;
        let hi = (lo + trees.block).min(self.positions.len());
        let base = trees.base[b];
        for x in lo..hi {
            let t = trees.labels[x] as usize;
            let tree = &mut local[t];
            let d2 = (self.positions[x] - self.centroid)
                .length_squared()
                .to_bits();
            if tree.size == 0 || d2 > tree.seed_d2 {
                (tree.seed, tree.seed_d2) = (x as u32, d2);
            }
            tree.size += 1;
            if let Some(up) = self.up {
                let c = normals[x].dot(up);
                tree.up += (c > UP_DECISIVE) as u32;
                tree.down += (c < -UP_DECISIVE) as u32;
            }
            let gx = base + t as u32;
            self.graph.for_each_in_row(x, |y| {
                if y as usize <= x {
                    return;
                }
                let gy = trees.of(y as usize);
                if gy != gx {
                    let cos = normals[x].dot(normals[y as usize]);
                    bridges.push(Bridge {
                        bucket: bucket_of(1.0 - cos.abs().min(1.0)),
                        a: gx.min(gy),
                        b: gx.max(gy),
                        flip: cos < 0.0,
                    });
                }
            });
        }
        // Only the lightest edge between two trees can join them in a minimum tree.
        bridges.sort_unstable_by_key(|e| (e.a, e.b, e.bucket, e.flip));
        bridges.dedup_by_key(|e| (e.a, e.b));
    }
}

/// Whether each tree's normals turn, and the points `up` turned: each component (a root of
/// the stitched forest without a fixed normal) takes its side from its farthest point, as the
/// module docs say, then from `up`. The component of fixed normals keeps the anchor's side.
fn decide_sides(
    forest: &mut Forest,
    trees: &[Tree],
    normals: &[Vec3],
    positions: &[Vec3],
    centroid: Vec3,
    up: Option<Vec3>,
) -> (Vec<bool>, usize) {
    let anchor = trees.len() as u32;
    let to_root: Vec<(u32, bool)> = (0..anchor).map(|t| forest.find(t)).collect();
    let (anchor_root, anchor_parity) = forest.find(anchor);
    let mut root_flip = seed_sides(trees, &to_root, normals, positions, centroid);
    // The anchor need not have stayed a root: its component turns so that it keeps its side.
    root_flip[anchor_root as usize] = anchor_parity;
    let turned = up.map_or(0, |_| face_up(trees, &to_root, anchor_root, &mut root_flip));
    let flips = to_root
        .iter()
        .map(|&(root, parity)| parity ^ root_flip[root as usize])
        .collect();
    (flips, turned)
}

/// Per root (indexed as the forest), whether its component turns by the seed rule: its
/// farthest point from the centroid (the lowest index of a tie) faces away from it.
fn seed_sides(
    trees: &[Tree],
    to_root: &[(u32, bool)],
    normals: &[Vec3],
    positions: &[Vec3],
    centroid: Vec3,
) -> Vec<bool> {
    const NONE: u32 = u32::MAX;
    let mut seed_tree = vec![NONE; trees.len() + 1];
    for (t, &(root, _)) in to_root.iter().enumerate() {
        let slot = &mut seed_tree[root as usize];
        let key = |t: usize| (trees[t].seed_d2, std::cmp::Reverse(trees[t].seed));
        if *slot == NONE || key(t) > key(*slot as usize) {
            *slot = t as u32;
        }
    }
    seed_tree
        .iter()
        .map(|&t| {
            if t == NONE {
                return false;
            }
            let p = trees[t as usize].seed as usize;
            let n = if to_root[t as usize].1 {
                -normals[p]
            } else {
                normals[p]
            };
            let outward = positions[p] - centroid;
            let along = n.dot(outward);
            along < -1e-4 * outward.length()
                || (along.abs() <= 1e-4 * outward.length() && !canonical(n))
        })
        .collect()
}

/// Turns each component but the anchor's whose decisively vertical normals (with the turns so
/// far) face down more than twice as often as up; returns the points so turned.
fn face_up(
    trees: &[Tree],
    to_root: &[(u32, bool)],
    anchor_root: u32,
    root_flip: &mut [bool],
) -> usize {
    // Per root: normals up, normals down, points.
    let mut votes = vec![[0u32; 3]; root_flip.len()];
    for (tree, &(root, parity)) in trees.iter().zip(to_root) {
        let (u, d) = if parity ^ root_flip[root as usize] {
            (tree.down, tree.up)
        } else {
            (tree.up, tree.down)
        };
        let v = &mut votes[root as usize];
        *v = [v[0] + u, v[1] + d, v[2] + tree.size];
    }
    let mut turned = 0;
    for (root, &[u, d, size]) in votes.iter().enumerate() {
        if root as u32 != anchor_root && size > 0 && d > 2 * u {
            root_flip[root] = !root_flip[root];
            turned += size as usize;
        }
    }
    turned
}

/// A union-find over trees that keeps, for each, whether its normals disagree with its
/// parent's: joining two trees across an edge fixes their relative side.
struct Forest {
    parent: Vec<u32>,
    /// Whether a tree's side is the opposite of its parent's.
    parity: Vec<bool>,
    rank: Vec<u8>,
}

impl Forest {
    fn new(n: usize) -> Forest {
        Forest {
            parent: (0..n as u32).collect(),
            parity: vec![false; n],
            rank: vec![0; n],
        }
    }

    /// The root of `x`, and whether `x`'s side is the opposite of the root's (the path is then
    /// pointed at the root).
    fn find(&mut self, x: u32) -> (u32, bool) {
        let mut root = x;
        let mut parity = false;
        while self.parent[root as usize] != root {
            parity ^= self.parity[root as usize];
            root = self.parent[root as usize];
        }
        // Point the path at the root, each node with its parity to it.
        let (mut node, mut to_root) = (x, parity);
        while node != root && self.parent[node as usize] != root {
            let next = self.parent[node as usize];
            let next_parity = to_root ^ self.parity[node as usize];
            self.parent[node as usize] = root;
            self.parity[node as usize] = to_root;
            (node, to_root) = (next, next_parity);
        }
        (root, parity)
    }

    /// Joins the sets of `a` and `b`, whose sides differ by `flip`; false when joined already.
    fn union(&mut self, a: u32, b: u32, flip: bool) -> bool {
        let ((ra, pa), (rb, pb)) = (self.find(a), self.find(b));
        if ra == rb {
            return false;
        }
        let (low, high) = if self.rank[ra as usize] < self.rank[rb as usize] {
            (ra, rb)
        } else {
            (rb, ra)
        };
        self.parent[low as usize] = high;
        self.parity[low as usize] = pa ^ pb ^ flip;
        if self.rank[ra as usize] == self.rank[rb as usize] {
            self.rank[high as usize] += 1;
        }
        true
    }
}

/// True when the largest component of `n` is positive: a sign rule for normals that no
/// position can orient (a flat sheet through the centroid).
pub fn canonical(n: Vec3) -> bool {
    let a = n.abs();
    if a.x >= a.y && a.x >= a.z {
        n.x >= 0.0
    } else if a.y >= a.z {
        n.y >= 0.0
    } else {
        n.z >= 0.0
    }
}

/// Per point, one byte: visited, or the lowest bucket (coarsened by [`MARK_SHIFT`]) of the
/// entries queued for it.
///
/// The queue pops the lowest bucket first, so an entry in a higher bucket than one already
/// queued for the same point can never be the one that reaches it (it would be popped stale):
/// it is not queued. The growth is the same, entry for entry that reaches a point (within a
/// bucket the later of two entries still pops first, and an entry of an equal coarse bucket is
/// queued); the queue holds fewer stale entries.
struct Marks {
    marks: Vec<u8>,
    /// Whether entries that cannot win are left out (always, but in the tests' reference).
    filter: bool,
}

/// Buckets per mark: `2^MARK_SHIFT`, so that a mark fits a byte.
const MARK_SHIFT: u32 = 3;
/// A visited point's mark.
const VISITED: u8 = u8::MAX;
/// The mark of a point with no entry queued: above every coarse bucket.
const UNQUEUED: u8 = (BUCKETS >> MARK_SHIFT) as u8;
const _: () = assert!(BUCKETS >> MARK_SHIFT < VISITED as usize);

impl Marks {
    fn new(n: usize, filter: bool) -> Marks {
        Marks {
            marks: vec![UNQUEUED; n],
            filter,
        }
    }

    /// Marks for `n` points, none queued.
    fn reset(&mut self, n: usize) {
        self.marks.clear();
        self.marks.resize(n, UNQUEUED);
    }

    fn visited(&self, i: usize) -> bool {
        self.marks[i] == VISITED
    }

    fn visit(&mut self, i: usize) {
        self.marks[i] = VISITED;
    }

    /// Whether an entry in `bucket` for unvisited point `i` may reach it: no lower one is
    /// queued. Records it.
    fn offer(&mut self, i: usize, bucket: u16) -> bool {
        let coarse = (bucket >> MARK_SHIFT) as u8;
        let lowest = &mut self.marks[i];
        if self.filter && coarse > *lowest {
            return false;
        }
        *lowest = coarse;
        true
    }
}

/// The bucket of an edge weight `1 - |cos|`: linear in the angle (`sqrt(1 - |cos|)`).
fn bucket_of(weight: f32) -> u16 {
    ((weight.max(0.0).sqrt() * (BUCKETS - 1) as f32) as usize).min(BUCKETS - 1) as u16
}

/// A graph slot's flag: the slot is of its row's second run (points are fewer than 2^31).
const LATER: u32 = 1 << 31;

/// Entries a drained bucket may keep room for (16 KiB).
const RELEASE_ABOVE: usize = 4096;

/// A queue entry's flag: the node's normal is flipped when it is reached (a bake has fewer
/// than 2^31 points).
const FLIP: u32 = 1 << 31;
/// A queue entry's node.
const NODE_MASK: u32 = FLIP - 1;

/// A monotone priority queue of entries (a node and its [`FLIP`] flag) by quantised weight;
/// LIFO within a bucket. Four bytes an entry; at its high water, about a quarter of an entry
/// per point ([`Marks`] keeps the entries that cannot win out; docs/benchmarks.md).
struct BucketQueue {
    buckets: Vec<Vec<u32>>,
    cursor: usize,
}

impl BucketQueue {
    fn new() -> BucketQueue {
        BucketQueue {
            buckets: vec![Vec::new(); BUCKETS],
            cursor: BUCKETS,
        }
    }

    fn push(&mut self, bucket: u16, entry: u32) {
        let b = bucket as usize;
        self.buckets[b].push(entry);
        self.cursor = self.cursor.min(b);
    }

    fn pop(&mut self) -> Option<u32> {
        while self.cursor < BUCKETS {
            let bucket = &mut self.buckets[self.cursor];
            if let Some(item) = bucket.pop() {
                return Some(item);
            }
            // A drained bucket gives its memory back: the buckets fill at different times, and
            // kept, their high waters add up to three times the queue's (counted at 10^6
            // points: room for 0.87 entries a point against 0.27 at once; freed, 0.45).
            if bucket.capacity() > RELEASE_ABOVE {
                *bucket = Vec::new();
            }
            self.cursor += 1;
        }
        None
    }
}

/// The symmetric k-nearest graph of the orientation: every edge of the first [`GRAPH_K`]
/// nearest of each point in both directions (a point that no one lists among its nearest must
/// still be reachable from its own neighbours).
///
/// A point's row is, in order: the points before it that list it, its own nearest, the points
/// after it that list it. A mutual pair (each among the other's nearest) would appear twice in
/// each of its rows; only the later of the two copies is kept. Both copies are pushed by one
/// [`Block::push_edges`] with one weight, and the queue pops the later first (LIFO), which leaves the
/// earlier stale: dropping it changes no orientation.
///
/// Stored without a second copy of the lists: the lists themselves (the forward edges, each
/// row's put in the order it is visited), and only the reverse edges that are not mutual (on
/// sampled and scanned surfaces, about one in six), ascending per point. 30 bytes a point
/// where rows of both directions took 56 beside the lists.
pub struct NeighbourGraph {
    /// Slots per point.
    used: usize,
    /// `used` slots per point: the point's own nearest that its row keeps in place (nearest
    /// first), then its mutual ones after it (ascending, flagged [`LATER`]), then `u32::MAX`.
    forward: Vec<u32>,
    /// The points that list x and that x does not list: `reverse[reverse_starts.range(x)]`,
    /// ascending.
    reverse_starts: ReverseStarts,
    reverse: Vec<u32>,
}

impl NeighbourGraph {
    /// The graph of `n` points' k-nearest lists (`k` slots per point, nearest first,
    /// `u32::MAX` unused), of which the first [`GRAPH_K`] make edges. `n` is below 2^31, the
    /// queue's bits of node ([`crate::geometry::MAX_POINTS`]).
    pub fn from_lists(n: usize, neighbours: &[u32], k: usize) -> NeighbourGraph {
        NeighbourGraph::from_owned_lists(n, neighbours.to_vec(), k)
    }

    /// [`NeighbourGraph::from_lists`] from lists the caller gives up: they are cut to their
    /// first [`GRAPH_K`] slots in place, shrunk, and kept as the forward edges.
    pub fn from_owned_lists(n: usize, mut forward: Vec<u32>, k: usize) -> NeighbourGraph {
        debug_assert!(n < FLIP as usize);
        let used = GRAPH_K.min(k);
        if used < k {
            // Slot c of point i moves from i * k + c to i * used + c, never ahead of a read.
            for i in 0..n {
                forward.copy_within(i * k..i * k + used, i * used);
            }
            forward.truncate(n * used);
            forward.shrink_to_fit();
        }
        for (i, row) in forward.chunks_mut(used.max(1)).enumerate() {
            for q in row.iter_mut().filter(|q| **q as usize == i) {
                *q = u32::MAX;
            }
        }
        let row = |i: usize| &forward[i * used..(i + 1) * used];
        let lists = |j: u32, i: usize| row(j as usize).contains(&(i as u32));
        let mut mutual = vec![0u8; n];
        mutual
            .par_iter_mut()
            .enumerate()
            .with_min_len(PAR_POINTS)
            .for_each(|(i, bits)| {
                for (c, &j) in row(i).iter().enumerate().filter(|(_, &j)| j != u32::MAX) {
                    if lists(j, i) {
                        *bits |= 1 << c;
                    }
                }
            });
        // Every non-mutual edge (i lists j, j does not list i), in parallel.
        let non_mutual = |f: &(dyn Fn(usize, u32) + Sync)| {
            mutual
                .par_iter()
                .enumerate()
                .with_min_len(PAR_POINTS)
                .for_each(|(i, &bits)| {
                    for (c, &j) in row(i).iter().enumerate().filter(|(_, &j)| j != u32::MAX) {
                        if bits & (1 << c) == 0 {
                            f(j as usize, i as u32);
                        }
                    }
                });
        };
        let (reverse_starts, reverse) = ReverseStarts::fill(n, non_mutual);
        // Each row's forward part in the order it is visited: the slots kept where they are,
        // then the mutual ones after the point, ascending (merged with the later reverse
        // edges), flagged [`LATER`].
        forward
            .par_chunks_mut(used.max(1))
            .zip(mutual.par_iter())
            .enumerate()
            .with_min_len(PAR_POINTS)
            .for_each(|(i, (row, bits))| {
                let (mut kept, mut later) = ([u32::MAX; GRAPH_K], [u32::MAX; GRAPH_K]);
                let (mut nk, mut nl) = (0, 0);
                for (c, &y) in row.iter().enumerate().filter(|(_, &y)| y != u32::MAX) {
                    if *bits & (1 << c) != 0 && y as usize > i {
                        later[nl] = y;
                        nl += 1;
                    } else {
                        kept[nk] = y;
                        nk += 1;
                    }
                }
                later[..nl].sort_unstable();
                let ordered = kept[..nk]
                    .iter()
                    .copied()
                    .chain(later[..nl].iter().map(|&y| y | LATER));
                for (slot, y) in row
                    .iter_mut()
                    .zip(ordered.chain(std::iter::repeat(u32::MAX)))
                {
                    *slot = y;
                }
            });
        NeighbourGraph {
            used,
            forward,
            reverse_starts,
            reverse,
        }
    }

    /// Entries over all rows (each kept edge counted from both ends).
    pub fn entries(&self) -> usize {
        let forward = self.forward.iter().filter(|&&q| q != u32::MAX).count();
        forward + self.reverse.len()
    }
}

/// Points per task of the graph's parallel passes.
const PAR_POINTS: usize = 4096;

/// `n` atomics at zero.
fn atomics<A: Default>(n: usize) -> Vec<A> {
    (0..n).map(|_| A::default()).collect()
}

/// Points per block of [`ReverseStarts::Blocked`].
const REVERSE_BLOCK: usize = 16;

/// Where each point's run of reverse edges starts.
enum ReverseStarts {
    /// Every [`REVERSE_BLOCK`]th point's start, then each point's offset from its block's:
    /// 1.25 bytes a point where a start a point took 4. The blocks end with the total.
    Blocked { blocks: Vec<u32>, offsets: Vec<u8> },
    /// A start a point and the total, where a block's offsets do not fit a byte (points that
    /// hundreds of others list: many duplicates of one position).
    Plain(Vec<u32>),
}

impl ReverseStarts {
    /// The starts of the runs that `each(f)` hands edge by edge, `f(j, i)` for i in j's run,
    /// from several threads at once, and the runs filled, each sorted ascending (`each` is
    /// called twice, or three times where the blocked starts do not fit).
    fn fill(n: usize, each: impl Fn(&(dyn Fn(usize, u32) + Sync))) -> (ReverseStarts, Vec<u32>) {
        let starts = ReverseStarts::blocked(n, &each).unwrap_or_else(|| {
            let counts: Vec<AtomicU32> = atomics(n);
            each(&|j, _| {
                counts[j].fetch_add(1, Relaxed);
            });
            let mut starts = Vec::with_capacity(n + 1);
            let mut total = 0u32;
            starts.push(total);
            for c in counts {
                total += c.into_inner();
                starts.push(total);
            }
            ReverseStarts::Plain(starts)
        });
        let reverse: Vec<AtomicU32> = atomics(starts.start(n));
        let place = |j: usize, at: usize, i: u32| reverse[starts.start(j) + at].store(i, Relaxed);
        match &starts {
            ReverseStarts::Blocked { .. } => {
                // A run is at most 255 long here: a byte a point counts its filling.
                let filled: Vec<AtomicU8> = atomics(n);
                each(&|j, i| place(j, filled[j].fetch_add(1, Relaxed) as usize, i));
            }
            ReverseStarts::Plain(_) => {
                let filled: Vec<AtomicU32> = atomics(n);
                each(&|j, i| place(j, filled[j].fetch_add(1, Relaxed) as usize, i));
            }
        }
        // The same layout: std collects this in place (no second array), though it does not
        // promise to.
        let mut reverse: Vec<u32> = reverse.into_iter().map(AtomicU32::into_inner).collect();
        // The threads filled each run in any order.
        let mut chunks = Vec::with_capacity(n.div_ceil(PAR_POINTS));
        let mut rest = &mut reverse[..];
        for first in (0..n).step_by(PAR_POINTS) {
            let end = (first + PAR_POINTS).min(n);
            let (chunk, tail) = rest.split_at_mut(starts.start(end) - starts.start(first));
            chunks.push((first..end, chunk));
            rest = tail;
        }
        chunks.into_par_iter().for_each(|(points, chunk)| {
            let base = starts.start(points.start);
            for x in points {
                let run = starts.range(x);
                chunk[run.start - base..run.end - base].sort_unstable();
            }
        });
        (starts, reverse)
    }

    /// The blocked starts, or `None` where a run or a block's offsets do not fit a byte.
    fn blocked(n: usize, each: &impl Fn(&(dyn Fn(usize, u32) + Sync))) -> Option<ReverseStarts> {
        let counts: Vec<AtomicU8> = atomics(n);
        let overflow = AtomicBool::new(false);
        each(&|j, _| {
            if counts[j].fetch_add(1, Relaxed) == u8::MAX {
                overflow.store(true, Relaxed);
            }
        });
        if overflow.into_inner() {
            return None;
        }
        let mut offsets: Vec<u8> = counts.into_iter().map(AtomicU8::into_inner).collect();
        let mut blocks = Vec::with_capacity(n.div_ceil(REVERSE_BLOCK) + 1);
        let mut total = 0u32;
        for (x, slot) in offsets.iter_mut().enumerate() {
            if x % REVERSE_BLOCK == 0 {
                blocks.push(total);
            }
            let count = *slot;
            *slot = u8::try_from(total - blocks[x / REVERSE_BLOCK]).ok()?;
            total += count as u32;
        }
        blocks.push(total);
        Some(ReverseStarts::Blocked { blocks, offsets })
    }

    /// Where point x's run starts (x = n: the end of the last).
    fn start(&self, x: usize) -> usize {
        match self {
            ReverseStarts::Blocked { blocks, offsets } => match offsets.get(x) {
                Some(&o) => blocks[x / REVERSE_BLOCK] as usize + o as usize,
                None => blocks[blocks.len() - 1] as usize,
            },
            ReverseStarts::Plain(starts) => starts[x] as usize,
        }
    }

    fn range(&self, x: usize) -> Range<usize> {
        self.start(x)..self.start(x + 1)
    }
}

/// The rows of a graph, as the propagation visits them.
trait Rows {
    /// Calls `f` on each entry of point x's row, in order.
    fn for_each_in_row(&self, x: usize, f: impl FnMut(u32));
}

impl Rows for NeighbourGraph {
    /// In the order of the type's docs: the non-mutual points before x that list it, x's own
    /// nearest but its mutual ones after x, then the points after x that list it (mutual or
    /// not), ascending.
    fn for_each_in_row(&self, x: usize, mut f: impl FnMut(u32)) {
        let xi = x as u32;
        let reverse = &self.reverse[self.reverse_starts.range(x)];
        let split = reverse.partition_point(|&i| i < xi);
        reverse[..split].iter().for_each(|&i| f(i));
        let row = &self.forward[x * self.used..(x + 1) * self.used];
        // The first run ends at the first flagged slot (`u32::MAX` is flagged too).
        let early = row.iter().take_while(|&&y| y & LATER == 0).count();
        row[..early].iter().for_each(|&y| f(y));
        // Merge of two ascending runs (a point is in at most one of them).
        let mut tail = reverse[split..].iter().copied().peekable();
        for y in row[early..]
            .iter()
            .take_while(|&&y| y != u32::MAX)
            .map(|&y| y & !LATER)
        {
            while let Some(q) = tail.next_if(|&q| q < y) {
                f(q);
            }
            f(y);
        }
        tail.for_each(f);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::index::Grid;
    use crate::normals::pca::pca_normals;

    fn fibonacci_sphere(n: usize, r: f32) -> Vec<Vec3> {
        (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
                let s = (1.0 - z * z).sqrt();
                let phi = i as f32 * 2.399_963;
                Vec3::new(s * phi.cos(), s * phi.sin(), z) * r
            })
            .collect()
    }

    #[test]
    fn sphere_and_torus_normals_all_point_outward() {
        let sphere = fibonacci_sphere(3000, 2.0);
        let grid = Grid::build(&sphere, 0.3).unwrap();
        let mut pca = pca_normals(&grid, 12);
        orient_normals(
            grid.sorted_positions(),
            &mut pca.normals,
            &pca.neighbours,
            pca.k,
            None,
        );
        for (p, n) in grid.sorted_positions().iter().zip(&pca.normals) {
            assert!(n.dot(*p) > 0.0, "{p} {n}");
        }
        // A torus is not star-shaped from its centroid: only propagation gets it right.
        let (big, small) = (3.0f32, 1.0f32);
        let mut torus = Vec::new();
        for i in 0..160 {
            for j in 0..40 {
                let (u, v) = (
                    i as f32 / 160.0 * std::f32::consts::TAU,
                    j as f32 / 40.0 * std::f32::consts::TAU,
                );
                torus.push(Vec3::new(
                    (big + small * v.cos()) * u.cos(),
                    (big + small * v.cos()) * u.sin(),
                    small * v.sin(),
                ));
            }
        }
        let grid = Grid::build(&torus, 0.4).unwrap();
        let mut pca = pca_normals(&grid, 12);
        orient_normals(
            grid.sorted_positions(),
            &mut pca.normals,
            &pca.neighbours,
            pca.k,
            None,
        );
        for (p, n) in grid.sorted_positions().iter().zip(&pca.normals) {
            let ring = Vec3::new(p.x, p.y, 0.0).normalize() * big;
            assert!(n.dot(*p - ring) > 0.0, "{p} {n}");
        }
    }

    /// Rows with every listed edge in both directions, mutual pairs twice: how the rows were
    /// built before only the later copy was kept, the oracle of the test below.
    struct FullRows(Vec<Vec<u32>>);

    impl Rows for FullRows {
        fn for_each_in_row(&self, x: usize, f: impl FnMut(u32)) {
            self.0[x].iter().copied().for_each(f);
        }
    }

    /// The rows with every copy and the graph, after checking that each row of the graph is
    /// the full one less the earlier copy of each pair.
    fn graphs_of(n: usize, neighbours: &[u32], k: usize) -> (FullRows, NeighbourGraph) {
        let full = rows_with_duplicates(n, neighbours, k);
        let dedup = NeighbourGraph::from_lists(n, neighbours, k);
        for x in 0..n {
            let mut kept = Vec::new();
            dedup.for_each_in_row(x, |q| kept.push(q));
            let row = &full.0[x];
            let later: Vec<u32> = (0..row.len())
                .filter(|&c| !row[c + 1..].contains(&row[c]))
                .map(|c| row[c])
                .collect();
            assert_eq!(kept, later, "row {x}");
        }
        (full, dedup)
    }

    /// Points that hundreds of others list (400 copies of one position beside a sphere) have
    /// runs of reverse edges too long for the blocked starts: the plain ones hold them, and
    /// every row is still the full one deduplicated.
    #[test]
    fn points_listed_by_hundreds_keep_their_reverse_edges() {
        let mut pts = fibonacci_sphere(2000, 2.0);
        pts.extend(std::iter::repeat_n(Vec3::new(0.0, 2.0, 0.0), 400));
        let grid = Grid::build(&pts, 0.25).unwrap();
        let pca = pca_normals(&grid, 12);
        let (_, graph) = graphs_of(pts.len(), &pca.neighbours, pca.k);
        assert!(matches!(graph.reverse_starts, ReverseStarts::Plain(_)));
    }

    /// Each vector's bits, to compare vectors bit for bit.
    fn bits(v: &[Vec3]) -> Vec<[u32; 3]> {
        v.iter().map(|n| n.to_array().map(f32::to_bits)).collect()
    }

    fn rows_with_duplicates(n: usize, neighbours: &[u32], k: usize) -> FullRows {
        let used = GRAPH_K.min(k);
        let mut rows = vec![Vec::new(); n];
        for i in 0..n {
            for &j in &neighbours[i * k..i * k + used] {
                if j != u32::MAX && j as usize != i {
                    rows[i].push(j);
                    rows[j as usize].push(i as u32);
                }
            }
        }
        FullRows(rows)
    }

    /// Dropping the earlier copy of each mutual pair changes no normal, bit for bit, on a
    /// noisy surface with creases (where the queue's order decides), with fixed normals and
    /// with an up prior; and it drops entries.
    #[test]
    fn the_deduplicated_graph_orients_as_the_full_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut pts = fibonacci_sphere(4000, 2.0);
        for i in 0..60 {
            for j in 0..60 {
                pts.push(Vec3::new(i as f32 * 0.1 - 3.0, -2.5, j as f32 * 0.1 - 3.0));
            }
        }
        for p in &mut pts {
            *p += Vec3::new(rng.random(), rng.random(), rng.random()) * 0.02;
        }
        let grid = Grid::build(&pts, 0.25).unwrap();
        let pca = pca_normals(&grid, 12);
        let n = pts.len();
        let (full, dedup) = graphs_of(n, &pca.neighbours, pca.k);
        assert!(matches!(
            dedup.reverse_starts,
            ReverseStarts::Blocked { .. }
        ));
        let full_entries: usize = full.0.iter().map(Vec::len).sum();
        assert!(dedup.entries() < full_entries * 3 / 4);
        let mut fixed = vec![false; n];
        fixed[17] = true;
        for (fixed, up) in [(None, None), (Some(&fixed[..]), Some(Vec3::Y))] {
            let (mut a, mut b) = (pca.normals.clone(), pca.normals.clone());
            let positions = grid.sorted_positions();
            let ta = orient_rows(&full, positions, &mut a, fixed, up);
            let tb = orient_rows(&dedup, positions, &mut b, fixed, up);
            assert_eq!(ta, tb);
            assert!(bits(&a) == bits(&b));
        }
    }

    /// Leaving out the entries that cannot win changes no normal, bit for bit, against the
    /// plain lazy growth that queues every edge: on a noisy creased surface, with fixed
    /// normals, and from random normals (where the growth's order decides most flips; leaving
    /// out an entry of an equal coarse bucket fails there).
    #[test]
    fn leaving_out_entries_that_cannot_win_changes_no_normal() {
        use rand::{Rng, SeedableRng};
        let (grid, estimated, graph) = creased(11, 3000, 50, 0.12, 0.03);
        let n = estimated.len();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
        let mut fixed = vec![false; n];
        fixed[5] = true;
        fixed[n - 7] = true;
        // Besides the estimate, normals in random directions: neighbours disagree everywhere,
        // so the order of the growth decides most flips.
        let random: Vec<Vec3> = (0..n)
            .map(|_| {
                let v = Vec3::new(rng.random(), rng.random(), rng.random()) - 0.5;
                v.normalize_or(Vec3::Z)
            })
            .collect();
        // One block without a cap is one growth over the whole graph; the default split has
        // fewer entries queued in each block.
        for split in [whole_graph_split(n), SPLIT] {
            for (start, fixed) in [
                (&estimated, None),
                (&estimated, Some(&fixed[..])),
                (&random, None),
            ] {
                let (mut a, mut b) = (start.clone(), start.clone());
                let positions = grid.sorted_positions();
                orient_split(&graph, positions, &mut a, fixed, None, split);
                let every = Split {
                    filter: false,
                    ..split
                };
                orient_split(&graph, positions, &mut b, fixed, None, every);
                assert!(bits(&a) == bits(&b));
                // Not a vacuous check: the growth flipped some normals.
                assert!(a.iter().zip(start).any(|(x, y)| x != y));
            }
        }
    }

    /// A noisy sphere beside a wavy, creased sheet, and its unoriented PCA normals.
    fn creased_scene(seed: u64) -> (Grid, Vec<Vec3>, NeighbourGraph) {
        creased(seed, 6000, 80, 0.09, 0.02)
    }

    /// A Fibonacci sphere of `sphere` points (radius 2) beside a `side` x `side` sheet at
    /// `step`, creased by `|sin|`, all moved by uniform noise of `noise`; the points' grid, their
    /// unoriented PCA normals and the graph.
    fn creased(
        seed: u64,
        sphere: usize,
        side: usize,
        step: f32,
        noise: f32,
    ) -> (Grid, Vec<Vec3>, NeighbourGraph) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut pts = fibonacci_sphere(sphere, 2.0);
        let half = side as f32 * step / 2.0;
        for i in 0..side {
            for j in 0..side {
                let (x, z) = (i as f32 * step - half, j as f32 * step - half);
                pts.push(Vec3::new(x, -2.5 + 0.3 * (x * 2.0).sin().abs(), z));
            }
        }
        for p in &mut pts {
            *p += Vec3::new(rng.random(), rng.random(), rng.random()) * noise;
        }
        let grid = Grid::build(&pts, 0.25).unwrap();
        let pca = pca_normals(&grid, 12);
        let graph = NeighbourGraph::from_lists(pts.len(), &pca.neighbours, pca.k);
        (grid, pca.normals, graph)
    }

    /// The blocks grow in parallel, but their number is the points' and not the threads':
    /// one thread and four give the same normals, bit for bit.
    #[test]
    fn the_orientation_does_not_depend_on_the_threads() {
        let (grid, normals, _) = creased_scene(3);
        let pca = pca_normals(&grid, 12);
        let split = Split {
            block: 700,
            ..SPLIT
        };
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let mut out = normals.clone();
            let positions = grid.sorted_positions();
            pool.install(|| {
                // The graph's parallel build too.
                let graph = NeighbourGraph::from_lists(positions.len(), &pca.neighbours, pca.k);
                orient_split(&graph, positions, &mut out, None, Some(Vec3::Y), split)
            });
            out
        };
        let one = run(1);
        assert!(bits(&one) == bits(&run(4)));
        assert!(one.iter().zip(&normals).any(|(a, b)| a != b));
    }

    /// Blocks of a few hundred points, stitched, orient as one growth over the whole graph:
    /// every decision across a heavy edge is the whole tree's, and the light ones agree.
    #[test]
    fn small_blocks_orient_as_one_growth_over_the_whole_graph() {
        let (grid, normals, graph) = creased_scene(5);
        let positions = grid.sorted_positions();
        let whole = whole_graph_split(normals.len());
        for up in [None, Some(Vec3::Y)] {
            let mut reference = normals.clone();
            let turned = orient_split(&graph, positions, &mut reference, None, up, whole);
            for block in [64, 300, BLOCK] {
                let mut blocks = normals.clone();
                let split = Split { block, ..SPLIT };
                let blocks_turned = orient_split(&graph, positions, &mut blocks, None, up, split);
                assert!(
                    bits(&blocks) == bits(&reference),
                    "blocks of {block}, up {up:?}"
                );
                assert_eq!(blocks_turned, turned);
            }
        }
    }

    /// One block without a cap: a single growth over the whole graph, as before the blocks.
    fn whole_graph_split(n: usize) -> Split {
        Split {
            block: n.next_power_of_two().min(1 << 16),
            cap: BUCKETS as u16 - 1,
            filter: true,
        }
    }

    /// Fixed normals scattered over many blocks keep their sides, and decide every other:
    /// given the opposite of what the centroid rule chooses, they turn the whole scene.
    #[test]
    fn fixed_normals_in_many_blocks_keep_their_side() {
        let (grid, normals, graph) = creased_scene(13);
        let positions = grid.sorted_positions();
        let n = normals.len();
        let mut free = normals.clone();
        orient_split(
            &graph,
            positions,
            &mut free,
            None,
            None,
            whole_graph_split(n),
        );
        let fixed: Vec<bool> = (0..n).map(|i| i % 97 == 0).collect();
        let mut given = normals.clone();
        for i in (0..n).filter(|&i| fixed[i]) {
            given[i] = -free[i];
        }
        let opposite: Vec<Vec3> = free.iter().map(|v| -*v).collect();
        for split in [whole_graph_split(n), Split { block: 64, ..SPLIT }, SPLIT] {
            let mut out = given.clone();
            orient_split(
                &graph,
                positions,
                &mut out,
                Some(&fixed),
                Some(Vec3::Y),
                split,
            );
            assert!(bits(&out) == bits(&opposite), "{split:?}");
        }
    }

    /// The forest's parities against the sides they were made from: random sides, joined
    /// across random pairs, give every pair of one set the relation of its sides.
    #[test]
    fn the_stitch_keeps_every_relative_side() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let n = 300;
        let sides: Vec<bool> = (0..n).map(|_| rng.random()).collect();
        let mut forest = Forest::new(n);
        let mut joined = 0;
        for _ in 0..250 {
            let (a, b) = (rng.random_range(0..n), rng.random_range(0..n));
            joined += forest.union(a as u32, b as u32, sides[a] ^ sides[b]) as usize;
        }
        assert!(joined > 100);
        let found: Vec<(u32, bool)> = (0..n as u32).map(|x| forest.find(x)).collect();
        let mut pairs = 0;
        for a in 0..n {
            for b in 0..n {
                if found[a].0 == found[b].0 {
                    assert_eq!(found[a].1 ^ found[b].1, sides[a] ^ sides[b], "{a} {b}");
                    pairs += 1;
                }
            }
        }
        assert!(pairs > 2 * n);
    }

    #[test]
    fn the_cap_is_twenty_degrees() {
        assert_eq!(bucket_of(1.0 - 20f32.to_radians().cos()), LOCAL_CAP);
    }

    #[test]
    fn fixed_normals_decide_their_neighbours() {
        // A flat sheet: with one fixed downward normal, every estimated one follows it.
        let pts: Vec<Vec3> = (0..400)
            .map(|i| Vec3::new((i % 20) as f32, 0.0, (i / 20) as f32))
            .collect();
        let grid = Grid::build(&pts, 1.5).unwrap();
        let mut pca = pca_normals(&grid, 8);
        let mut fixed = vec![false; pts.len()];
        fixed[123] = true;
        pca.normals[123] = -Vec3::Y;
        orient_normals(
            grid.sorted_positions(),
            &mut pca.normals,
            &pca.neighbours,
            pca.k,
            Some(&fixed),
        );
        assert!(pca.normals.iter().all(|n| n.y < -0.99));
    }

    /// A ground sheet with a wall, as a scan sees them: the centroid rule turns the ground
    /// down (its farthest point is a ground corner below the centroid); the up prior turns
    /// the whole sheet up, and a fixed normal still wins over it.
    #[test]
    fn a_known_up_turns_a_scan_to_face_the_sky() {
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                pts.push(Vec3::new(i as f32, j as f32, 0.0));
            }
        }
        for i in 0..40 {
            for h in 1..10 {
                pts.push(Vec3::new(i as f32, 20.0, h as f32));
            }
        }
        let grid = Grid::build(&pts, 1.5).unwrap();
        let pca = pca_normals(&grid, 8);
        let ground = |p: &Vec3| p.z == 0.0 && (p.y - 20.0).abs() > 2.0;
        let sorted = grid.sorted_positions();
        let oriented = |up: Option<Vec3>, fixed: Option<&[bool]>| {
            let mut normals = pca.normals.clone();
            let turned =
                orient_normals_with_up(sorted, &mut normals, &pca.neighbours, pca.k, fixed, up);
            (normals, turned)
        };
        let (plain, none) = oriented(None, None);
        assert_eq!(none, 0);
        assert!(sorted
            .iter()
            .zip(&plain)
            .filter(|(p, _)| ground(p))
            .all(|(_, n)| n.z < -0.99));
        let (faced, turned) = oriented(Some(Vec3::Z), None);
        assert_eq!(turned, pts.len());
        assert!(sorted
            .iter()
            .zip(&faced)
            .filter(|(p, _)| ground(p))
            .all(|(_, n)| n.z > 0.99));
        // Oriented again from the result: the same normals.
        let mut again = faced.clone();
        orient_normals_with_up(
            sorted,
            &mut again,
            &pca.neighbours,
            pca.k,
            None,
            Some(Vec3::Z),
        );
        assert!(again == faced);

        let mut fixed = vec![false; pts.len()];
        let pin = sorted.iter().position(ground).unwrap();
        fixed[pin] = true;
        let mut normals = pca.normals.clone();
        normals[pin] = -Vec3::Z;
        let turned = orient_normals_with_up(
            sorted,
            &mut normals,
            &pca.neighbours,
            pca.k,
            Some(&fixed),
            Some(Vec3::Z),
        );
        assert_eq!(turned, 0);
        assert!(normals[pin].z < -0.99);
    }

    /// A closed sphere: top and bottom balance, the outward normals stay outward.
    #[test]
    fn a_closed_surface_keeps_its_outward_normals_under_an_up_prior() {
        let sphere = fibonacci_sphere(3000, 2.0);
        let grid = Grid::build(&sphere, 0.3).unwrap();
        let mut pca = pca_normals(&grid, 12);
        let turned = orient_normals_with_up(
            grid.sorted_positions(),
            &mut pca.normals,
            &pca.neighbours,
            pca.k,
            None,
            Some(Vec3::Z),
        );
        assert_eq!(turned, 0);
        for (p, n) in grid.sorted_positions().iter().zip(&pca.normals) {
            assert!(n.dot(*p) > 0.0, "{p} {n}");
        }
    }
}
