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
//! Prim's queue is a bucket queue over quantised weights rather than a binary heap: the tree is
//! then minimal up to the quantum (0.1 degree), which no orientation decision depends on, and
//! each push and pop is O(1) (a heap made this stage 20 times slower than the AO scan).

use std::ops::Range;

use glam::Vec3;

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
    graph: &impl Rows,
    positions: &[Vec3],
    normals: &mut [Vec3],
    fixed: Option<&[bool]>,
    up: Option<Vec3>,
) -> usize {
    if positions.is_empty() {
        return 0;
    }
    orient_on(graph, positions, normals, fixed);
    match up {
        Some(up) => face_up(graph, normals, fixed, up),
        None => 0,
    }
}

/// The propagation itself, over the symmetric graph.
fn orient_on(graph: &impl Rows, positions: &[Vec3], normals: &mut [Vec3], fixed: Option<&[bool]>) {
    orient_marked(
        graph,
        positions,
        normals,
        fixed,
        Marks::new(positions.len()),
    );
}

/// [`orient_on`] with the marks given (the tests give marks that queue every entry).
fn orient_marked(
    graph: &impl Rows,
    positions: &[Vec3],
    normals: &mut [Vec3],
    fixed: Option<&[bool]>,
    mut visited: Marks,
) {
    let n = positions.len();
    let mut heap = BucketQueue::new();

    if let Some(fixed) = fixed {
        for i in (0..n).filter(|&i| fixed[i]) {
            visited.visit(i);
            push_edges(graph, normals, &mut visited, i, &mut heap);
        }
        grow(graph, normals, &mut visited, &mut heap);
    }

    let centroid = positions.iter().copied().sum::<Vec3>() / n as f32;
    // Seeds farthest first; ties by index. Non-negative floats order like their bit patterns.
    let seed_key = |i: usize| {
        let d2 = (positions[i] - centroid).length_squared();
        (std::cmp::Reverse(d2.to_bits()), i as u32)
    };
    let mut seed_from = |seed: usize, visited: &mut Marks, heap: &mut BucketQueue| {
        let outward = positions[seed] - centroid;
        let along = normals[seed].dot(outward);
        if along < -1e-4 * outward.length()
            || (along.abs() <= 1e-4 * outward.length() && !canonical(normals[seed]))
        {
            normals[seed] = -normals[seed];
        }
        visited.visit(seed);
        push_edges(graph, normals, visited, seed, heap);
        grow(graph, normals, visited, heap);
    };
    // The farthest point usually reaches every other: only the points it leaves unvisited (a
    // cloud in pieces) are sorted for the next seeds, which is the order a sort of all points
    // would give them (measured: the sort of all 300 000 was a tenth of this stage).
    if let Some(first) = (0..n)
        .filter(|&i| !visited.visited(i))
        .min_by_key(|&i| seed_key(i))
    {
        seed_from(first, &mut visited, &mut heap);
    }
    let mut rest: Vec<_> = (0..n)
        .filter(|&i| !visited.visited(i))
        .map(seed_key)
        .collect();
    rest.sort_unstable();
    for (_, seed) in rest {
        if !visited.visited(seed as usize) {
            seed_from(seed as usize, &mut visited, &mut heap);
        }
    }
}

/// Flips every connected component (of the orientation graph) that faces down and holds no
/// fixed normal; returns the points flipped.
fn face_up(graph: &impl Rows, normals: &mut [Vec3], fixed: Option<&[bool]>, up: Vec3) -> usize {
    let n = normals.len();
    let mut component = vec![u32::MAX; n];
    let mut members = Vec::new();
    let mut turned = 0;
    for start in 0..n {
        if component[start] != u32::MAX {
            continue;
        }
        component[start] = start as u32;
        members.clear();
        members.push(start as u32);
        let mut next = 0;
        while next < members.len() {
            let i = members[next] as usize;
            next += 1;
            graph.for_each_in_row(i, |j| {
                if component[j as usize] == u32::MAX {
                    component[j as usize] = start as u32;
                    members.push(j);
                }
            });
        }
        let pinned = fixed.is_some_and(|f| members.iter().any(|&i| f[i as usize]));
        let (facing_up, facing_down) = members.iter().fold((0usize, 0usize), |(u, d), &i| {
            let c = normals[i as usize].dot(up);
            (
                u + (c > UP_DECISIVE) as usize,
                d + (c < -UP_DECISIVE) as usize,
            )
        });
        if !pinned && facing_down > 2 * facing_up {
            for &i in &members {
                normals[i as usize] = -normals[i as usize];
            }
            turned += members.len();
        }
    }
    turned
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

/// Lazy Prim: pop the lightest edge to an unvisited point, orient it from its parent.
fn grow(graph: &impl Rows, normals: &mut [Vec3], visited: &mut Marks, heap: &mut BucketQueue) {
    while let Some(entry) = heap.pop() {
        let node = (entry & NODE_MASK) as usize;
        if visited.visited(node) {
            continue;
        }
        visited.visit(node);
        if entry & FLIP != 0 {
            normals[node] = -normals[node];
        }
        push_edges(graph, normals, visited, node, heap);
    }
}

/// Queues the edges from `from` to its unvisited neighbours. The weight is computed here, at
/// the push, not for every adjacency entry up front: it ignores the normals' signs (which the
/// growth flips), and a parallel pass over all 3.6 million entries of a 300 000-point cloud
/// (with its 7 MB array) took as long as the pushes' own dot products and roots, which reach
/// only the entries whose far end is still unvisited (measured: docs/benchmarks.md).
/// The flip is decided here too: `from` is final, and `to`'s normal changes only when `to`
/// is visited, so the sign of their dot product at the pop is the sign now.
fn push_edges(
    adjacency: &impl Rows,
    normals: &[Vec3],
    visited: &mut Marks,
    from: usize,
    heap: &mut BucketQueue,
) {
    let nf = normals[from];
    adjacency.for_each_in_row(from, |to| {
        if !visited.visited(to as usize) {
            let cos = nf.dot(normals[to as usize]);
            let bucket = bucket_of(1.0 - cos.abs().min(1.0));
            if visited.offer(to as usize, bucket) {
                heap.push(bucket, to | if cos < 0.0 { FLIP } else { 0 });
            }
        }
    });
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
    fn new(n: usize) -> Marks {
        Marks {
            marks: vec![UNQUEUED; n],
            filter: true,
        }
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
/// [`push_edges`] with one weight, and the queue pops the later first (LIFO), which leaves the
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
        for (i, bits) in mutual.iter_mut().enumerate() {
            for (c, &j) in row(i).iter().enumerate().filter(|(_, &j)| j != u32::MAX) {
                if lists(j, i) {
                    *bits |= 1 << c;
                }
            }
        }
        // Every non-mutual edge (i lists j, j does not list i), in ascending i.
        let non_mutual = |f: &mut dyn FnMut(usize, u32)| {
            for (i, &bits) in mutual.iter().enumerate() {
                for (c, &j) in row(i).iter().enumerate().filter(|(_, &j)| j != u32::MAX) {
                    if bits & (1 << c) == 0 {
                        f(j as usize, i as u32);
                    }
                }
            }
        };
        let (reverse_starts, reverse) = ReverseStarts::fill(n, non_mutual);
        // Each row's forward part in the order it is visited: the slots kept where they are,
        // then the mutual ones after the point, ascending (merged with the later reverse
        // edges), flagged [`LATER`].
        for (i, bits) in mutual.iter().enumerate() {
            let row = &mut forward[i * used..(i + 1) * used];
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
        }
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
    /// and the runs filled in the order handed (`each` is called twice, or three times where
    /// the blocked starts do not fit).
    fn fill(n: usize, each: impl Fn(&mut dyn FnMut(usize, u32))) -> (ReverseStarts, Vec<u32>) {
        let starts = ReverseStarts::blocked(n, &each).unwrap_or_else(|| {
            let mut starts = vec![0u32; n + 1];
            each(&mut |j, _| starts[j + 1] += 1);
            for x in 0..n {
                starts[x + 1] += starts[x];
            }
            ReverseStarts::Plain(starts)
        });
        let mut reverse = vec![0u32; starts.start(n)];
        match &starts {
            ReverseStarts::Blocked { .. } => {
                // A run is at most 255 long here: a byte a point counts its filling.
                let mut filled = vec![0u8; n];
                each(&mut |j, i| {
                    reverse[starts.start(j) + filled[j] as usize] = i;
                    filled[j] += 1;
                });
            }
            ReverseStarts::Plain(_) => {
                let mut filled = vec![0u32; n];
                each(&mut |j, i| {
                    reverse[starts.start(j) + filled[j] as usize] = i;
                    filled[j] += 1;
                });
            }
        }
        (starts, reverse)
    }

    /// The blocked starts, or `None` where a run or a block's offsets do not fit a byte.
    fn blocked(n: usize, each: &impl Fn(&mut dyn FnMut(usize, u32))) -> Option<ReverseStarts> {
        let mut offsets = vec![0u8; n];
        let mut fits = true;
        each(&mut |j, _| match offsets[j].checked_add(1) {
            Some(c) => offsets[j] = c,
            None => fits = false,
        });
        if !fits {
            return None;
        }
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
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut pts = fibonacci_sphere(3000, 2.0);
        for i in 0..50 {
            for j in 0..50 {
                let (x, z) = (i as f32 * 0.12 - 3.0, j as f32 * 0.12 - 3.0);
                pts.push(Vec3::new(x, -2.5 + 0.3 * (x * 2.0).sin().abs(), z));
            }
        }
        for p in &mut pts {
            *p += Vec3::new(rng.random(), rng.random(), rng.random()) * 0.03;
        }
        let grid = Grid::build(&pts, 0.25).unwrap();
        let pca = pca_normals(&grid, 12);
        let n = pts.len();
        let graph = NeighbourGraph::from_lists(n, &pca.neighbours, pca.k);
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
        for (start, fixed) in [
            (&pca.normals, None),
            (&pca.normals, Some(&fixed[..])),
            (&random, None),
        ] {
            let (mut a, mut b) = (start.clone(), start.clone());
            let positions = grid.sorted_positions();
            orient_on(&graph, positions, &mut a, fixed);
            let every = Marks {
                filter: false,
                ..Marks::new(n)
            };
            orient_marked(&graph, positions, &mut b, fixed, every);
            assert!(bits(&a) == bits(&b));
            // Not a vacuous check: the growth flipped some normals.
            assert!(a.iter().zip(start).any(|(x, y)| x != y));
        }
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
