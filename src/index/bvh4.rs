//! A 4-wide BVH for the CPU's rays, collapsed from the binary [`Bvh`].
//!
//! Why a second layout: a binary traversal tests one box per step and spends most of its time
//! on the loop around that test. Here a node holds its four children's boxes as structure of
//! arrays, so one step is one 4-lane slab test the compiler vectorises, and the tree is about
//! half as deep. The primitives and their leaf order are the binary BVH's, unchanged: every
//! leaf of this tree is a leaf of the binary one, so callers keep one primitive array for both
//! and the GPU, which traverses the binary nodes, traces exactly the same primitives.

use std::mem::MaybeUninit;

use glam::Vec3;

use crate::index::bvh::{Bvh, BvhNode, MAX_DEPTH};

/// Lanes per node.
const WIDTH: usize = 4;
/// `count` of a lane without a child.
const EMPTY: u32 = u32::MAX;
/// The exit distance is scaled up by `1 + 2 gamma(3)` (Ize 2013, "Robust BVH ray traversal"):
/// the entry and exit distances each carry a few roundings, and without the margin a ray that
/// crosses a flat box (a leaf of coplanar triangles) exactly through its edge can get an entry
/// a hair past its exit and skip a triangle that Moller-Trumbore hits, e.g. at a shared edge.
const CONSERVATIVE_EXIT: f32 =
    1.0 + 2.0 * (3.0 * f32::EPSILON / 2.0) / (1.0 - 3.0 * f32::EPSILON / 2.0);
/// Traversal stack: every visited node pushes at most `WIDTH - 1` more entries than it pops,
/// and the tree is no deeper than the binary one.
const STACK: usize = (WIDTH - 1) * MAX_DEPTH + 2;
/// About the most boxes beside an [`OriginCut`]'s path: a node holding the origin is opened
/// only while the boxes beside the path, plus four per node still to open, stay under this;
/// past it, such nodes stay boxes beside the path (still right: every ray meets them).
const CUT_LANES: usize = 64;
/// The most boxes beside a cut: an opening at `CUT_LANES - 1` adds a node of `WIDTH` lanes
/// while up to `WIDTH - 1` lanes of the node being read are still to come.
const CUT_MAX_SIDE: usize = CUT_LANES + 2 * WIDTH - 2;
/// A walk's stack: a walk from a cut starts with at most `CUT_MAX_SIDE` entries (its
/// stacked nodes are at depth 1 or more), then stacks at most `WIDTH - 1` per level.
const WALK_STACK: usize = STACK + CUT_MAX_SIDE;

/// One node: per lane a child box, then either an inner node (`count == 0`, `child` its index)
/// or a leaf (`count` primitives from `child`), or nothing (`count == EMPTY`, inverted box).
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(32))]
pub struct Bvh4Node {
    /// `bounds[axis]` is the lanes' lower bounds on that axis, `bounds[3 + axis]` the upper.
    pub bounds: [[f32; WIDTH]; 6],
    pub child: [u32; WIDTH],
    pub count: [u32; WIDTH],
}

/// The collapsed hierarchy; primitive `k` is the binary BVH's `k` (same leaf order).
#[derive(Debug, Clone)]
pub struct Bvh4 {
    pub nodes: Vec<Bvh4Node>,
    /// Whether any primitive exists (an empty tree has one node of empty lanes).
    has_prims: bool,
}

impl Bvh4 {
    /// Collapses `bvh`: each node takes its binary node's two children and keeps opening the
    /// inner child of largest surface area until it has four (the usual greedy collapse; the
    /// SAH already chose the splits).
    pub fn from_binary(bvh: &Bvh) -> Bvh4 {
        let mut nodes = vec![empty_node()];
        let has_prims = !bvh.order.is_empty();
        if !has_prims {
            return Bvh4 { nodes, has_prims };
        }
        let root = &bvh.nodes[0];
        if root.count > 0 {
            // A single leaf: one lane.
            set_lane(&mut nodes[0], 0, root, root.first, root.count);
            return Bvh4 { nodes, has_prims };
        }
        // (binary node whose children fill a 4-wide node, index of that 4-wide node)
        let mut todo = vec![(0usize, 0usize)];
        while let Some((binary, at)) = todo.pop() {
            let mut lanes: Vec<usize> = {
                let left = bvh.nodes[binary].first as usize;
                vec![left, left + 1]
            };
            while lanes.len() < WIDTH {
                let widest = lanes
                    .iter()
                    .enumerate()
                    .filter(|(_, &b)| bvh.nodes[b].count == 0)
                    .max_by(|a, b| area(&bvh.nodes[*a.1]).total_cmp(&area(&bvh.nodes[*b.1])));
                let Some((slot, &b)) = widest else { break };
                let left = bvh.nodes[b].first as usize;
                lanes[slot] = left;
                lanes.push(left + 1);
            }
            for (lane, &b) in lanes.iter().enumerate() {
                let node = &bvh.nodes[b];
                if node.count > 0 {
                    set_lane(&mut nodes[at], lane, node, node.first, node.count);
                } else {
                    let index = nodes.len();
                    nodes.push(empty_node());
                    set_lane(&mut nodes[at], lane, node, index as u32, 0);
                    todo.push((b, index));
                }
            }
        }
        Bvh4 { nodes, has_prims }
    }

    /// True when `hit_leaf(first, count)` holds for a leaf whose box the ray meets within
    /// `[0, t_max]`. A leaf's `(first, count)` is its primitive range in leaf order, or what
    /// [`Bvh4::remap_leaves`] made of it. Over the binary tree's ranges it gives the same answer
    /// as [`Bvh::any_hit`] with `hit(k)` tested for each `k` of the range. One ray from the
    /// root; many rays from one origin take [`Bvh4::any_hit_from`].
    #[inline]
    pub fn any_hit(
        &self,
        origin: Vec3,
        dir: Vec3,
        t_max: f32,
        mut hit_leaf: impl FnMut(usize, usize) -> bool,
    ) -> bool {
        if !(self.has_prims && walkable(origin, dir)) {
            return false;
        }
        let mut walk = Walk::new(origin, dir, t_max);
        let mut stack = [const { MaybeUninit::<u32>::uninit() }; WALK_STACK];
        loop {
            if let Some(hit) = walk.step(&self.nodes, &mut stack, &mut hit_leaf) {
                return hit;
            }
        }
    }

    /// The part of every walk from `origin` (rays up to `t_max`) that does not depend on the
    /// ray's direction, into `cut`: a box that holds the origin is met by every ray from it
    /// (it enters at t = 0), so the nodes whose boxes hold the origin are opened once here,
    /// and a ray only tests what lies beside them ([`Bvh4::any_hit_from`]).
    ///
    /// Why: rays of AO start on the surface, inside the boxes of their own neighbourhood from
    /// the root down to a leaf. That descent is most of a short ray's walk (measured: a ray
    /// of length zero cost 55% of one of a quarter of the diagonal), and it is the same for
    /// all of a point's rays.
    ///
    /// The rays walked from the cut must have directions of length at most 1 (unit, as AO's
    /// are): boxes farther than `t_max` are dropped, which is right only when `t_max` bounds
    /// the distance a ray travels.
    pub fn origin_cut(&self, origin: Vec3, t_max: f32, cut: &mut OriginCut) {
        self.origin_cut_within(origin, t_max, cut, CUT_LANES);
    }

    /// [`Bvh4::origin_cut`] with `side_lanes` for [`CUT_LANES`] (the tests take a smaller
    /// bound to reach it on a small tree).
    fn origin_cut_within(&self, origin: Vec3, t_max: f32, cut: &mut OriginCut, side_lanes: usize) {
        cut.origin = origin;
        cut.t_max = t_max;
        cut.leaves.clear();
        cut.side.clear();
        cut.side_lanes = 0;
        // No ray meets anything when t_max is negative or NaN (their exits fail every test),
        // nor in an empty tree, and no ray from a non-finite origin is walked: the empty cut
        // answers that.
        if !(self.has_prims && t_max >= 0.0 && origin.is_finite()) {
            return;
        }
        let o = origin.to_array().map(f64::from);
        // A box farther than this from the origin is met by no ray: the slab test's entry
        // is at least the distance to the box (a margin far above its rounding). In f64, so
        // that squares of tiny lengths do not lose their precision to subnormals.
        let reach2 = (f64::from(t_max) * (1.0 + 1e-3)).powi(2);
        let open = &mut cut.open;
        open.clear();
        open.push(0);
        while let Some(n) = open.pop() {
            let node = &self.nodes[n as usize];
            for l in 0..WIDTH {
                if node.count[l] == EMPTY {
                    continue;
                }
                let (mut holds, mut d2) = (true, 0.0f64);
                for (a, &oa) in o.iter().enumerate() {
                    let (lo, hi) = (
                        f64::from(node.bounds[a][l]),
                        f64::from(node.bounds[3 + a][l]),
                    );
                    holds &= lo <= oa && oa <= hi;
                    d2 += (lo - oa).max(0.0).powi(2) + (oa - hi).max(0.0).powi(2);
                }
                if holds && node.count[l] > 0 {
                    cut.leaves.push((node.child[l], node.count[l]));
                } else if holds && cut.side_lanes + open.len() * WIDTH < side_lanes {
                    open.push(node.child[l]);
                } else if d2 <= reach2 || d2.is_nan() {
                    push_side(&mut cut.side, &mut cut.side_lanes, node, l);
                }
            }
        }
    }

    /// [`Bvh4::any_hit`] from `cut`'s origin up to its `t_max` for each direction of `dirs`
    /// (`hit_leaf(ray, first, count)`), by the walks beside the cut
    /// ([`Bvh4::origin_cut`]), `N` of them interleaved node by node; the rays whose
    /// `traced` is false are not walked (and not hit).
    ///
    /// Why interleaved: one ray's walk is a chain of dependent steps (load a node, test its
    /// boxes, pick the next node, load it), so a single walk leaves the core waiting most of
    /// the time. The steps of different rays do not depend on each other, so the core
    /// overlaps them. Each ray's answer is the one [`Bvh4::any_hit`] gives it.
    #[inline]
    pub fn any_hit_from<const N: usize>(
        &self,
        cut: &OriginCut,
        dirs: [Vec3; N],
        traced: [bool; N],
        mut hit_leaf: impl FnMut(usize, usize, usize) -> bool,
    ) -> [bool; N] {
        const { assert!(N <= 32, "the walks still going are the bits of a u32") };
        debug_assert!(
            dirs.iter()
                .all(|d| d.is_nan() || d.length_squared() <= 1.0 + 1e-4),
            "walks from a cut need directions of length at most 1"
        );
        let mut hits = [false; N];
        let mut walks: [Walk; N] =
            std::array::from_fn(|k| Walk::new(cut.origin, dirs[k], cut.t_max));
        // Apart from the walks: moving a walk then moves a few words, not its stack.
        let mut stacks = [const { [const { MaybeUninit::<u32>::uninit() }; WALK_STACK] }; N];
        // Bit k: ray k's walk is still going.
        let mut going = 0u32;
        for (k, (walk, stack)) in walks.iter_mut().zip(&mut stacks).enumerate() {
            if traced[k] && walkable(cut.origin, dirs[k]) {
                match walk.start(cut, stack, &mut |first, count| hit_leaf(k, first, count)) {
                    Some(hit) => hits[k] = hit,
                    None => going |= 1 << k,
                }
            }
        }
        while going != 0 {
            for (k, (walk, stack)) in walks.iter_mut().zip(&mut stacks).enumerate() {
                if going & (1 << k) != 0 {
                    if let Some(hit) = walk.step(&self.nodes, stack, &mut |first, count| {
                        hit_leaf(k, first, count)
                    }) {
                        hits[k] = hit;
                        going &= !(1 << k);
                    }
                }
            }
        }
        hits
    }
}

/// What every ray from one origin meets ([`Bvh4::origin_cut`]): the leaves whose boxes hold
/// the origin, and the boxes beside the nodes that hold it, four to a node like the tree's.
#[derive(Debug, Clone)]
pub struct OriginCut {
    origin: Vec3,
    t_max: f32,
    leaves: Vec<(u32, u32)>,
    side: Vec<Bvh4Node>,
    side_lanes: usize,
    /// The nodes still to open, kept so that a cut per point allocates nothing.
    open: Vec<u32>,
}

impl Default for OriginCut {
    fn default() -> OriginCut {
        OriginCut {
            origin: Vec3::ZERO,
            t_max: 0.0,
            leaves: Vec::new(),
            side: Vec::new(),
            side_lanes: 0,
            open: Vec::new(),
        }
    }
}

impl OriginCut {
    /// Where the rays start.
    pub fn origin(&self) -> Vec3 {
        self.origin
    }

    /// How far they go.
    pub fn t_max(&self) -> f32 {
        self.t_max
    }
}

/// Appends lane `lane` of `from` to the boxes beside a cut, four to a node.
fn push_side(side: &mut Vec<Bvh4Node>, lanes: &mut usize, from: &Bvh4Node, lane: usize) {
    let at = *lanes % WIDTH;
    if at == 0 {
        side.push(empty_node());
    }
    let last = side.len() - 1;
    let to = &mut side[last];
    for b in 0..6 {
        to.bounds[b][at] = from.bounds[b][lane];
    }
    to.child[at] = from.child[lane];
    to.count[at] = from.count[lane];
    *lanes += 1;
}

/// One ray's walk down a [`Bvh4`]: its slopes, the depth of its stack (kept by the caller),
/// the node it visits next.
struct Walk {
    inv: [f32; 3],
    o: [f32; 3],
    /// Per axis, which bound the ray meets first: the lower one when it moves up the axis.
    near: [usize; 3],
    far: [usize; 3],
    t_max: f32,
    top: usize,
    current: u32,
}

impl Walk {
    #[inline(always)]
    fn new(origin: Vec3, dir: Vec3, t_max: f32) -> Walk {
        // Plain reciprocals, infinities included: a box face that contains the ray's origin
        // on an axis the ray does not move along gives 0 * inf = NaN, which the min and max
        // below skip, so the ray counts as inside that slab (the faces belong to the box). The
        // binary tree's finite stand-in slope instead lets such a ray leave at t = 0 and miss
        // a triangle on the face, e.g. an axis-aligned ray down a mesh's boundary edge.
        let inv = [1.0 / dir.x, 1.0 / dir.y, 1.0 / dir.z];
        Walk {
            inv,
            o: [origin.x, origin.y, origin.z],
            near: std::array::from_fn(|a| if inv[a] < 0.0 { 3 + a } else { a }),
            far: std::array::from_fn(|a| if inv[a] < 0.0 { a } else { 3 + a }),
            t_max,
            top: 0,
            current: 0,
        }
    }

    /// Visits the current node: `Some(true)` when a leaf it meets is hit, `Some(false)` when
    /// nothing is left to visit, `None` to go on with the next node.
    ///
    /// Leaves are tested as soon as their box is met (any hit ends the query, so there is no
    /// reason to defer them); of the inner children met, the nearest is visited next and the
    /// others are stacked: occluders near the origin end most shadow rays early. (Sorting the
    /// stacked ones farthest first as well measured 5% slower: most shadow rays are
    /// unoccluded and visit every box they meet, in whatever order.)
    #[inline(always)]
    fn step(
        &mut self,
        nodes: &[Bvh4Node],
        stack: &mut [MaybeUninit<u32>; WALK_STACK],
        hit_leaf: &mut impl FnMut(usize, usize) -> bool,
    ) -> Option<bool> {
        let node = &nodes[self.current as usize];
        let (met, inner, enter) = self.lanes_met(node);
        if any_leaf_hit(node, met & !inner, hit_leaf) {
            return Some(true);
        }
        let inner = met & inner;
        if inner == 0 {
            return self.pop(stack);
        }
        let mut nearest = inner.trailing_zeros() as usize;
        let mut others = inner & (inner - 1);
        while others != 0 {
            let l = others.trailing_zeros() as usize;
            others &= others - 1;
            if enter[l] < enter[nearest] {
                nearest = l;
            }
        }
        self.push(stack, node, inner & !(1 << nearest));
        self.current = node.child[nearest];
        None
    }

    /// Begins the walk from `cut` (made for this ray's origin and length): tests the
    /// leaves that hold the origin and the boxes beside them, and stacks the inner nodes
    /// met; then as [`Walk::step`].
    #[inline(always)]
    fn start(
        &mut self,
        cut: &OriginCut,
        stack: &mut [MaybeUninit<u32>; WALK_STACK],
        hit_leaf: &mut impl FnMut(usize, usize) -> bool,
    ) -> Option<bool> {
        for &(first, count) in &cut.leaves {
            if hit_leaf(first as usize, count as usize) {
                return Some(true);
            }
        }
        for node in &cut.side {
            let (met, inner, _) = self.lanes_met(node);
            if any_leaf_hit(node, met & !inner, hit_leaf) {
                return Some(true);
            }
            self.push(stack, node, met & inner);
        }
        self.pop(stack)
    }

    /// Stacks the children of `node` in the lanes of `lanes`.
    #[inline(always)]
    fn push(&mut self, stack: &mut [MaybeUninit<u32>; WALK_STACK], node: &Bvh4Node, lanes: u32) {
        let mut lanes = lanes;
        while lanes != 0 {
            let l = lanes.trailing_zeros() as usize;
            lanes &= lanes - 1;
            // At most CUT_MAX_SIDE entries from a cut, then at most WIDTH - 1 per level of a
            // tree no deeper than MAX_DEPTH: the stack cannot overflow (a dropped entry would
            // be a wrong answer, hence the debug assertion); the check keeps an overflow from
            // being an unchecked write.
            debug_assert!(self.top < WALK_STACK, "walk stack overflow");
            if self.top < WALK_STACK {
                stack[self.top].write(node.child[l]);
                self.top += 1;
            }
        }
    }

    /// Goes on with the last stacked node: `Some(false)` when there is none.
    #[inline(always)]
    fn pop(&mut self, stack: &[MaybeUninit<u32>; WALK_STACK]) -> Option<bool> {
        if self.top == 0 {
            return Some(false);
        }
        self.top -= 1;
        // SAFETY: entries below `top` were written by `push`. Only those are ever read, so
        // the stack need not be cleared for every ray.
        self.current = unsafe { stack[self.top].assume_init() };
        None
    }

    /// The lanes of `node` whose boxes the ray meets, its inner lanes (as bit masks), and
    /// each lane's entry distance.
    #[inline(always)]
    fn lanes_met(&self, node: &Bvh4Node) -> (u32, u32, [f32; WIDTH]) {
        let mut enter = [0.0f32; WIDTH];
        let mut exit = [self.t_max; WIDTH];
        for a in 0..3 {
            let (lo, hi) = (&node.bounds[self.near[a]], &node.bounds[self.far[a]]);
            for l in 0..WIDTH {
                enter[l] = max_skipping_nan(enter[l], (lo[l] - self.o[a]) * self.inv[a]);
                exit[l] = min_skipping_nan(exit[l], (hi[l] - self.o[a]) * self.inv[a]);
            }
        }
        // Lane masks, as bits: which boxes the ray meets, which lanes are inner nodes.
        // Empty lanes have inverted boxes, which no ray with a finite origin and a direction
        // without NaN meets (the callers walk no other ray: a NaN slab is skipped, so such a
        // ray would meet an empty lane and hand `hit_leaf` a count of u32::MAX). Masking
        // them here instead cost 10% of the rays per second.
        let mut met = 0u32;
        let mut inner = 0u32;
        for l in 0..WIDTH {
            met |= u32::from(enter[l] <= exit[l] * CONSERVATIVE_EXIT) << l;
            inner |= u32::from(node.count[l] == 0) << l;
        }
        (met, inner, enter)
    }
}

/// Whether a ray is walked at all: one from a non-finite origin or with a NaN in its
/// direction is undefined and hits nothing (infinite components are fine: a ray along an
/// axis has them in its slopes).
#[inline(always)]
fn walkable(origin: Vec3, dir: Vec3) -> bool {
    origin.is_finite() && !dir.is_nan()
}

/// Whether `hit_leaf` holds for a leaf of `node` in the lanes of `lanes`, tested in lane
/// order up to the first hit.
#[inline(always)]
fn any_leaf_hit(
    node: &Bvh4Node,
    mut lanes: u32,
    hit_leaf: &mut impl FnMut(usize, usize) -> bool,
) -> bool {
    while lanes != 0 {
        let l = lanes.trailing_zeros() as usize;
        lanes &= lanes - 1;
        if hit_leaf(node.child[l] as usize, node.count[l] as usize) {
            return true;
        }
    }
    false
}

/// The larger of `acc` and `t`, keeping `acc` when `t` is NaN; one `maxps` (Rust's `f32::max`
/// also skips NaN but with extra instructions for NaN in either operand).
#[inline(always)]
fn max_skipping_nan(acc: f32, t: f32) -> f32 {
    if t > acc {
        t
    } else {
        acc
    }
}

#[inline(always)]
fn min_skipping_nan(acc: f32, t: f32) -> f32 {
    if t < acc {
        t
    } else {
        acc
    }
}

impl Bvh4 {
    /// Replaces every leaf's `(first, count)` by `f(first, count)`, visiting leaves in node
    /// order: a caller that repacks its primitives (e.g. into SIMD packets) in that order gets
    /// them in the order traversal meets them.
    pub fn remap_leaves(&mut self, mut f: impl FnMut(u32, u32) -> (u32, u32)) {
        for node in &mut self.nodes {
            for l in 0..WIDTH {
                let count = node.count[l];
                if count != 0 && count != EMPTY {
                    let (first, count) = f(node.child[l], count);
                    node.child[l] = first;
                    node.count[l] = count;
                }
            }
        }
    }
}

fn area(n: &BvhNode) -> f32 {
    let e = (Vec3::from_array(n.max) - Vec3::from_array(n.min)).max(Vec3::ZERO);
    e.x * e.y + e.y * e.z + e.z * e.x
}

fn empty_node() -> Bvh4Node {
    Bvh4Node {
        bounds: [
            [f32::INFINITY; WIDTH],
            [f32::INFINITY; WIDTH],
            [f32::INFINITY; WIDTH],
            [f32::NEG_INFINITY; WIDTH],
            [f32::NEG_INFINITY; WIDTH],
            [f32::NEG_INFINITY; WIDTH],
        ],
        child: [0; WIDTH],
        count: [EMPTY; WIDTH],
    }
}

fn set_lane(node: &mut Bvh4Node, lane: usize, from: &BvhNode, child: u32, count: u32) {
    for a in 0..3 {
        node.bounds[a][lane] = from.min[a];
        node.bounds[3 + a][lane] = from.max[a];
    }
    node.child[lane] = child;
    node.count[lane] = count;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::index::bvh::safe_inverse;
    use rand::{Rng, SeedableRng};

    fn random_boxes(rng: &mut impl Rng, n: usize, size: f32) -> Vec<(Vec3, Vec3)> {
        (0..n)
            .map(|_| {
                let c = Vec3::new(rng.random(), rng.random(), rng.random()) * 10.0;
                let h = Vec3::new(rng.random(), rng.random(), rng.random()) * size;
                (c - h, c + h)
            })
            .collect()
    }

    /// The 4-wide tree answers exactly as the binary tree and as a scan of every box, for
    /// predicates that accept one primitive (early exit) or none (full walks).
    #[test]
    fn equals_the_binary_tree_and_a_scan() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        for (n, size) in [(1, 0.5), (3, 0.5), (5, 0.3), (200, 0.4), (3000, 0.2)] {
            let boxes = random_boxes(&mut rng, n, size);
            let bvh = Bvh::build(&boxes);
            let wide = Bvh4::from_binary(&bvh);
            let enters = |i: usize, o: Vec3, d: Vec3, t_max: f32| {
                let (lo, hi) = boxes[i];
                let inv = safe_inverse(d);
                let t0 = (glam::Vec3A::from(lo) - glam::Vec3A::from(o)) * inv;
                let t1 = (glam::Vec3A::from(hi) - glam::Vec3A::from(o)) * inv;
                t0.min(t1).max_element().max(0.0) <= t0.max(t1).min_element().min(t_max)
            };
            for q in 0..2000 {
                let o = Vec3::new(rng.random(), rng.random(), rng.random()) * 10.0;
                // Some rays along the axes, so zero direction components are covered.
                let d = if q % 10 == 0 {
                    [Vec3::X, -Vec3::Y, Vec3::Z][q % 3]
                } else {
                    Vec3::new(
                        rng.random::<f32>() - 0.5,
                        rng.random::<f32>() - 0.5,
                        rng.random::<f32>() - 0.5,
                    )
                    .normalize()
                };
                let t_max = if q % 7 == 0 {
                    f32::INFINITY
                } else {
                    rng.random::<f32>() * 3.0
                };
                let target = rng.random_range(0..boxes.len());
                let accept = |i: usize| i <= target && enters(i, o, d, t_max);
                let want = (0..=target).any(|i| enters(i, o, d, t_max));
                let binary = bvh.any_hit(o, d, t_max, |k| accept(bvh.order[k] as usize));
                let got = wide.any_hit(o, d, t_max, |first, count| {
                    (first..first + count).any(|k| accept(bvh.order[k] as usize))
                });
                assert_eq!(binary, want);
                assert_eq!(got, want, "n {n} ray {q}");
            }
        }
    }

    /// Walks from an origin's cut, interleaved one, two and three at a time, answer each ray
    /// as its walk alone from the root does, whichever rays are left out, whichever walk
    /// ends first, whatever the ray's length (the cut drops the boxes out of reach).
    #[test]
    fn walks_from_a_cut_answer_as_walks_from_the_root() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(23);
        let boxes = random_boxes(&mut rng, 2000, 0.2);
        let bvh = Bvh::build(&boxes);
        let wide = Bvh4::from_binary(&bvh);
        let dir = |rng: &mut rand_chacha::ChaCha8Rng| {
            Vec3::new(
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
            )
            .normalize()
        };
        // A leaf counts as hit when it holds a primitive whose caller index plus the ray's
        // number is a multiple of 7: some walks end at their first leaf, others walk the
        // whole tree, and the rays of one call differ.
        let accept = |first: usize, count: usize, salt: usize| {
            (first..first + count).any(|k| (bvh.order[k] as usize + salt).is_multiple_of(7))
        };
        let (mut hits, mut opened) = (0, 0);
        let mut cut = OriginCut::default();
        for q in 0..3000 {
            let t_max = if q % 5 == 0 {
                f32::INFINITY
            } else {
                rng.random::<f32>() * 6.0
            };
            let o = Vec3::new(rng.random(), rng.random(), rng.random()) * 10.0;
            let dirs = [dir(&mut rng), dir(&mut rng), dir(&mut rng)];
            let traced = [q % 4 != 1, q % 4 != 2, q % 4 != 3];
            let alone: Vec<bool> = (0..3)
                .map(|k| traced[k] && wide.any_hit(o, dirs[k], t_max, |f, c| accept(f, c, k)))
                .collect();
            // Every other cut with a small bound, so that nodes holding the origin are also
            // left beside the cut.
            let bound = if q % 2 == 0 { CUT_LANES } else { 4 };
            wide.origin_cut_within(o, t_max, &mut cut, bound);
            opened += cut.leaves.len();
            let three = wide.any_hit_from(&cut, dirs, traced, |k, f, c| accept(f, c, k));
            let two = wide.any_hit_from(
                &cut,
                [dirs[0], dirs[1]],
                [traced[0], traced[1]],
                |k, f, c| accept(f, c, k),
            );
            let one = wide.any_hit_from(&cut, [dirs[0]], [traced[0]], |k, f, c| accept(f, c, k));
            assert_eq!(three.to_vec(), alone, "ray {q}");
            assert_eq!(two.to_vec(), alone[..2], "ray {q}");
            assert_eq!(one.to_vec(), alone[..1], "ray {q}");
            hits += alone.iter().filter(|h| **h).count();
        }
        assert!(hits > 1000 && hits < 8000, "{hits}");
        // Many origins lie in leaf boxes, so the cut's own leaves are exercised.
        assert!(opened > 300, "{opened}");
    }

    /// An origin inside 20 000 coincident boxes (every node of the tree holds it): the cut
    /// stays within its bound, whether the bound stops the opening (a small one) or not (the
    /// real one, which this tree does not reach), and the answers equal the walk from the
    /// root whichever leaf holds the only primitive that counts.
    #[test]
    fn a_cut_through_coincident_boxes_is_bounded_and_exact() {
        let boxes = vec![(Vec3::ZERO, Vec3::ONE); 20_000];
        let bvh = Bvh::build(&boxes);
        let wide = Bvh4::from_binary(&bvh);
        let mut cut = OriginCut::default();
        let o = Vec3::splat(0.5);
        for bound in [CUT_LANES, 8, 1] {
            wide.origin_cut_within(o, 3.0, &mut cut, bound);
            assert!(
                cut.side_lanes <= bound + 2 * WIDTH - 2,
                "{}",
                cut.side_lanes
            );
            assert!(cut.side_lanes <= CUT_MAX_SIDE);
            // Below the real bound, nodes that hold the origin stay beside the cut.
            assert_eq!(cut.side_lanes > 0, bound < CUT_LANES, "bound {bound}");
            for target in [0usize, 1, 5000, 19_999, 20_000] {
                let accept = |first: usize, count: usize| {
                    (first..first + count).any(|k| bvh.order[k] as usize == target)
                };
                let from_root = wide.any_hit(o, Vec3::X, 3.0, accept);
                let [from_cut] = wide.any_hit_from(&cut, [Vec3::X], [true], |_, f, c| accept(f, c));
                assert_eq!(from_cut, from_root, "bound {bound}, target {target}");
                assert_eq!(from_cut, target < 20_000);
            }
        }
    }

    /// Rays with a NaN in their direction, or from a non-finite origin, hit nothing (they
    /// would otherwise meet the empty lanes' inverted boxes and hand `hit_leaf` the count
    /// u32::MAX), from the root and from a cut.
    #[test]
    fn rays_with_nan_hit_nothing_and_never_reach_an_empty_lane() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // 7 boxes: the collapsed tree has empty lanes.
        let boxes = random_boxes(&mut rng, 7, 0.5);
        let wide = Bvh4::from_binary(&Bvh::build(&boxes));
        assert!(wide.nodes.iter().any(|n| n.count.contains(&EMPTY)));
        let leaf = |_: usize, count: usize| {
            assert!(count < 1000, "an empty lane taken for a leaf");
            true
        };
        let mut cut = OriginCut::default();
        for (o, d) in [
            (Vec3::splat(5.0), Vec3::new(f32::NAN, 0.0, 0.0)),
            (Vec3::splat(5.0), Vec3::NAN),
            (Vec3::new(f32::NAN, 5.0, 5.0), Vec3::X),
            (Vec3::new(f32::INFINITY, 5.0, 5.0), -Vec3::X),
        ] {
            assert!(!wide.any_hit(o, d, 100.0, leaf), "{o} {d}");
            wide.origin_cut(o, 100.0, &mut cut);
            let [hit] = wide.any_hit_from(&cut, [d], [true], |_, f, c| leaf(f, c));
            assert!(!hit, "{o} {d}");
        }
    }

    /// Lengths at the edges: a ray of length 1e-22 (whose squared reach is subnormal in f32)
    /// from inside a box meets it, from outside does not, as from the root; a negative or NaN
    /// length meets nothing.
    #[test]
    fn a_cut_for_tiny_negative_and_nan_lengths_answers_as_the_root() {
        let boxes = [
            (Vec3::ZERO, Vec3::splat(1e-20)),
            (Vec3::splat(2e-20), Vec3::splat(3e-20)),
        ];
        let bvh = Bvh::build(&boxes);
        let wide = Bvh4::from_binary(&bvh);
        let mut cut = OriginCut::default();
        for o in [
            Vec3::splat(5e-21),
            Vec3::new(1.05e-20, 5e-21, 5e-21),
            Vec3::splat(-1.0),
        ] {
            for t_max in [1e-22f32, 1e-21, -1.0, f32::NAN, f32::INFINITY] {
                wide.origin_cut(o, t_max, &mut cut);
                for d in [Vec3::X, -Vec3::X, Vec3::ONE.normalize()] {
                    let from_root = wide.any_hit(o, d, t_max, |_, _| true);
                    let [from_cut] = wide.any_hit_from(&cut, [d], [true], |_, _, _| true);
                    assert_eq!(from_cut, from_root, "origin {o}, t_max {t_max}, dir {d}");
                }
            }
        }
    }

    /// Every primitive is in exactly one leaf lane, so nothing is lost or tested twice.
    #[test]
    fn leaves_cover_every_primitive_once() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let boxes = random_boxes(&mut rng, 5000, 0.1);
        let bvh = Bvh::build(&boxes);
        let wide = Bvh4::from_binary(&bvh);
        let mut seen = vec![0u32; boxes.len()];
        for node in &wide.nodes {
            for l in 0..WIDTH {
                if node.count[l] != 0 && node.count[l] != EMPTY {
                    let first = node.child[l] as usize;
                    for s in &mut seen[first..first + node.count[l] as usize] {
                        *s += 1;
                    }
                }
            }
        }
        assert!(seen.iter().all(|&s| s == 1));
        // A binary tree of L leaves has 2L - 1 nodes, a full 4-wide one about L / 3 (leaves
        // at uneven depths leave some lanes empty): check that the collapse widened the tree.
        assert!(
            wide.nodes.len() * 3 < bvh.nodes.len(),
            "{} of {}",
            wide.nodes.len(),
            bvh.nodes.len()
        );
    }

    #[test]
    fn degenerate_inputs() {
        let empty = Bvh4::from_binary(&Bvh::build(&[]));
        assert!(!empty.any_hit(Vec3::ZERO, Vec3::X, f32::INFINITY, |_, _| true));
        let same = Bvh4::from_binary(&Bvh::build(&vec![(Vec3::ONE, Vec3::ONE); 1000]));
        assert!(same.any_hit(Vec3::ZERO, Vec3::ONE.normalize(), 10.0, |_, _| true));
        assert!(!same.any_hit(Vec3::ZERO, -Vec3::ONE.normalize(), 10.0, |_, _| true));
        let one = Bvh4::from_binary(&Bvh::build(&[(
            Vec3::new(1.0, -1.0, -1.0),
            Vec3::new(2.0, 1.0, 1.0),
        )]));
        assert!(one.any_hit(Vec3::ZERO, Vec3::X, 5.0, |_, _| true));
        assert!(!one.any_hit(Vec3::ZERO, Vec3::X, 0.5, |_, _| true));
    }
}
