//! A bounding volume hierarchy for rays: binned SAH build (Wald 2007), flat nodes, any-hit
//! traversal with a maximum distance.
//!
//! The layout is the one a GPU kernel can take as it is: `#[repr(C)]` nodes of 32 bytes (bounds,
//! then the first child or first primitive, then the primitive count, 0 for inner nodes), and
//! primitives reordered so that every leaf is one contiguous range.
//!
//! Why our own and not a crate: the traversal must be the same on the CPU and in WGSL, over the
//! same flat arrays, and the only query needed is "is anything hit closer than t_max"; a
//! binned-SAH builder and a stack traversal are a couple of hundred lines, measured in docs/benchmarks.md.

use glam::{Vec3, Vec3A};

/// Bins per axis of the SAH sweep.
const BINS: usize = 16;
/// Largest leaf.
const MAX_LEAF: usize = 4;
/// Traversal stack depth; the build stops splitting at this depth.
pub const MAX_DEPTH: usize = 60;

/// One node: `first` is the left child (right = left + 1) when `count == 0`, else the first
/// primitive of the leaf.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BvhNode {
    pub min: [f32; 3],
    pub first: u32,
    pub max: [f32; 3],
    pub count: u32,
}

const _: () = assert!(std::mem::size_of::<BvhNode>() == 32);

/// The hierarchy; `order[i]` is the caller's index of the i-th primitive in leaf order.
#[derive(Debug, Clone)]
pub struct Bvh {
    pub nodes: Vec<BvhNode>,
    pub order: Vec<u32>,
}

#[derive(Clone, Copy)]
struct Aabb {
    min: Vec3,
    max: Vec3,
}

impl Aabb {
    const EMPTY: Aabb = Aabb {
        min: Vec3::splat(f32::INFINITY),
        max: Vec3::splat(f32::NEG_INFINITY),
    };
    fn grow(&mut self, o: &Aabb) {
        self.min = self.min.min(o.min);
        self.max = self.max.max(o.max);
    }
    fn area(&self) -> f32 {
        let e = (self.max - self.min).max(Vec3::ZERO);
        e.x * e.y + e.y * e.z + e.z * e.x
    }
}

impl Bvh {
    /// Builds over primitives given by their bounds `(min, max)`. Non-finite bounds are the
    /// caller's error; they are dropped here (such a primitive is never hit).
    pub fn build(bounds: &[(Vec3, Vec3)]) -> Bvh {
        let mut prims: Vec<(Aabb, Vec3, u32)> = bounds
            .iter()
            .enumerate()
            .filter(|(_, (lo, hi))| lo.is_finite() && hi.is_finite())
            .map(|(i, &(min, max))| (Aabb { min, max }, (min + max) * 0.5, i as u32))
            .collect();
        let mut nodes = Vec::with_capacity(2 * prims.len().max(1));
        nodes.push(BvhNode {
            min: [0.0; 3],
            first: 0,
            max: [0.0; 3],
            count: 0,
        });
        if prims.is_empty() {
            // An empty leaf with inverted bounds: nothing is ever hit.
            nodes[0].min = [f32::INFINITY; 3];
            nodes[0].max = [f32::NEG_INFINITY; 3];
            return Bvh {
                nodes,
                order: Vec::new(),
            };
        }
        let n = prims.len();
        split(&mut nodes, 0, &mut prims, 0, n, 0);
        Bvh {
            nodes,
            order: prims.iter().map(|p| p.2).collect(),
        }
    }

    /// True when `hit(k)` holds for a primitive whose leaf box the ray meets within
    /// `[0, t_max]`. `k` is the primitive's position in leaf order (`order[k]` is the caller's
    /// index): callers keep their primitive data in leaf order so a leaf is one contiguous
    /// read. Children are tested before they are pushed, so a missed box costs no stack trip.
    #[inline]
    pub fn any_hit(
        &self,
        origin: Vec3,
        dir: Vec3,
        t_max: f32,
        mut hit: impl FnMut(usize) -> bool,
    ) -> bool {
        if self.order.is_empty() {
            return false;
        }
        let inv = safe_inverse(dir);
        let origin = Vec3A::from(origin);
        if !slab(&self.nodes[0], origin, inv, t_max) {
            return false;
        }
        let mut stack = [0u32; MAX_DEPTH + 4];
        let mut top = 1usize;
        while top > 0 {
            top -= 1;
            let node = &self.nodes[stack[top] as usize];
            if node.count > 0 {
                let first = node.first as usize;
                for k in first..first + node.count as usize {
                    if hit(k) {
                        return true;
                    }
                }
                continue;
            }
            let left = node.first as usize;
            for child in [left + 1, left] {
                if top < stack.len() && slab(&self.nodes[child], origin, inv, t_max) {
                    stack[top] = child as u32;
                    top += 1;
                }
            }
        }
        false
    }
}

#[inline]
fn slab(node: &BvhNode, o: Vec3A, inv: Vec3A, t_max: f32) -> bool {
    let t0 = (Vec3A::from_array(node.min) - o) * inv;
    let t1 = (Vec3A::from_array(node.max) - o) * inv;
    let enter = t0.min(t1).max_element().max(0.0);
    let exit = t0.max(t1).min_element().min(t_max);
    enter <= exit
}

/// `1 / dir` without infinities: a zero component becomes a huge finite slope, so that a box
/// face through the origin gives 0 * slope = 0 instead of NaN (SIMD min/max do not skip NaN).
#[inline]
pub(crate) fn safe_inverse(dir: Vec3) -> Vec3A {
    let tiny = 1e-30f32;
    let d = Vec3A::from(dir);
    let fixed = Vec3A::select(
        d.abs().cmplt(Vec3A::splat(tiny)),
        Vec3A::splat(tiny).copysign(d),
        d,
    );
    fixed.recip()
}

fn split(
    nodes: &mut Vec<BvhNode>,
    at: usize,
    prims: &mut [(Aabb, Vec3, u32)],
    start: usize,
    end: usize,
    depth: usize,
) {
    let mut bounds = Aabb::EMPTY;
    let mut centroids = Aabb::EMPTY;
    for p in &prims[start..end] {
        bounds.grow(&p.0);
        centroids.grow(&Aabb { min: p.1, max: p.1 });
    }
    let leaf = |nodes: &mut Vec<BvhNode>| {
        nodes[at] = BvhNode {
            min: bounds.min.into(),
            first: start as u32,
            max: bounds.max.into(),
            count: (end - start) as u32,
        };
    };
    let count = end - start;
    if count <= MAX_LEAF || depth >= MAX_DEPTH {
        leaf(nodes);
        return;
    }
    // The SAH over binned centroids on each axis.
    let extent = centroids.max - centroids.min;
    let mut best: Option<(f32, usize, usize)> = None;
    for axis in 0..3 {
        if extent[axis].is_nan() || extent[axis] <= 0.0 {
            continue;
        }
        let scale = BINS as f32 / extent[axis];
        let mut bins = [(Aabb::EMPTY, 0usize); BINS];
        for p in &prims[start..end] {
            let b = (((p.1[axis] - centroids.min[axis]) * scale) as usize).min(BINS - 1);
            bins[b].0.grow(&p.0);
            bins[b].1 += 1;
        }
        let mut right_area = [0.0f32; BINS];
        let mut right_count = [0usize; BINS];
        let mut acc = Aabb::EMPTY;
        let mut c = 0;
        for b in (1..BINS).rev() {
            acc.grow(&bins[b].0);
            c += bins[b].1;
            right_area[b] = acc.area();
            right_count[b] = c;
        }
        let mut acc = Aabb::EMPTY;
        let mut c = 0;
        for b in 0..BINS - 1 {
            acc.grow(&bins[b].0);
            c += bins[b].1;
            if c == 0 || right_count[b + 1] == 0 {
                continue;
            }
            let cost = acc.area() * c as f32 + right_area[b + 1] * right_count[b + 1] as f32;
            if best.is_none_or(|(bc, _, _)| cost < bc) {
                best = Some((cost, axis, b));
            }
        }
    }
    let leaf_cost = bounds.area() * count as f32;
    let Some((cost, axis, bin)) = best else {
        // All centroids coincide: split in the middle of the list to keep leaves small.
        if count > 4 * MAX_LEAF {
            let halves = Halves {
                start,
                mid: start + count / 2,
                end,
            };
            children(nodes, at, prims, halves, bounds, depth);
        } else {
            leaf(nodes);
        }
        return;
    };
    if cost >= leaf_cost && count <= 4 * MAX_LEAF {
        leaf(nodes);
        return;
    }
    let scale = BINS as f32 / extent[axis];
    let lo = centroids.min[axis];
    let mid = start
        + partition(&mut prims[start..end], |p| {
            (((p.1[axis] - lo) * scale) as usize).min(BINS - 1) <= bin
        });
    children(nodes, at, prims, Halves { start, mid, end }, bounds, depth);
}

/// A node's primitives `start..end`, split at `mid` between its two children.
struct Halves {
    start: usize,
    mid: usize,
    end: usize,
}

/// Makes node `at` an inner node over `bounds` and splits each half further.
fn children(
    nodes: &mut Vec<BvhNode>,
    at: usize,
    prims: &mut [(Aabb, Vec3, u32)],
    halves: Halves,
    bounds: Aabb,
    depth: usize,
) {
    let Halves { start, mid, end } = halves;
    let left = nodes.len();
    let blank = BvhNode {
        min: [0.0; 3],
        first: 0,
        max: [0.0; 3],
        count: 0,
    };
    nodes.push(blank);
    nodes.push(blank);
    nodes[at] = BvhNode {
        min: bounds.min.into(),
        first: left as u32,
        max: bounds.max.into(),
        count: 0,
    };
    split(nodes, left, prims, start, mid, depth + 1);
    split(nodes, left + 1, prims, mid, end, depth + 1);
}

fn partition<T>(v: &mut [T], pred: impl Fn(&T) -> bool) -> usize {
    let mut i = 0;
    for j in 0..v.len() {
        if pred(&v[j]) {
            v.swap(i, j);
            i += 1;
        }
    }
    i
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Any-hit over the BVH equals a scan of every box the ray enters.
    #[test]
    fn traversal_finds_what_a_scan_finds() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let boxes: Vec<(Vec3, Vec3)> = (0..3000)
            .map(|_| {
                let c = Vec3::new(rng.random(), rng.random(), rng.random()) * 10.0;
                let h = Vec3::new(rng.random(), rng.random(), rng.random()) * 0.2;
                (c - h, c + h)
            })
            .collect();
        let bvh = Bvh::build(&boxes);
        for _ in 0..2000 {
            let o = Vec3::new(rng.random(), rng.random(), rng.random()) * 10.0;
            let d = Vec3::new(
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
            )
            .normalize();
            let t_max = rng.random::<f32>() * 3.0;
            let target = rng.random_range(0..boxes.len()) as u32;
            // Ask whether the ray's segment enters box `target` (or, for the scan, any box
            // with an index below it), so the test exercises early exit and full walks.
            let enters = |i: u32| {
                let (lo, hi) = boxes[i as usize];
                let node = BvhNode {
                    min: lo.into(),
                    first: 0,
                    max: hi.into(),
                    count: 1,
                };
                slab(&node, Vec3A::from(o), safe_inverse(d), t_max)
            };
            let want = (0..=target).any(enters);
            let got = bvh.any_hit(o, d, t_max, |k| {
                let i = bvh.order[k];
                i <= target && enters(i)
            });
            assert_eq!(got, want);
        }
    }

    #[test]
    fn degenerate_inputs() {
        let same = vec![(Vec3::ONE, Vec3::ONE); 1000];
        let bvh = Bvh::build(&same);
        assert!(bvh.any_hit(Vec3::ZERO, Vec3::ONE.normalize(), 10.0, |_| true));
        assert!(!bvh.any_hit(Vec3::ZERO, -Vec3::ONE.normalize(), 10.0, |_| true));
        let empty = Bvh::build(&[]);
        assert!(!empty.any_hit(Vec3::ZERO, Vec3::X, f32::INFINITY, |_| true));
        // Axis-aligned rays (zero direction components) still find boxes.
        let one = Bvh::build(&[(Vec3::new(1.0, -1.0, -1.0), Vec3::new(2.0, 1.0, 1.0))]);
        assert!(one.any_hit(Vec3::ZERO, Vec3::X, 5.0, |_| true));
        assert!(!one.any_hit(Vec3::ZERO, Vec3::X, 0.5, |_| true));
    }
}
