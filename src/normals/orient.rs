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
//! Prim's queue is a bucket queue over quantised weights rather than a binary heap: the tree is
//! then minimal up to the quantum (0.1 degree), which no orientation decision depends on, and
//! each push and pop is O(1) (a heap made this stage 20 times slower than the AO scan).

use glam::Vec3;

/// Nearest neighbours per point that make edges of the graph (before symmetrisation).
const GRAPH_K: usize = 6;
/// Buckets of the priority queue: edge weights are quantised, linear in the angle between the
/// two normals (`sqrt(1 - |cos|)`), about 0.1 degree per bucket.
const BUCKETS: usize = 1024;

/// Orients `normals` in place. `neighbours` holds `k` slots per point (`u32::MAX` unused).
pub fn orient_normals(
    positions: &[Vec3],
    normals: &mut [Vec3],
    neighbours: &[u32],
    k: usize,
    fixed: Option<&[bool]>,
) {
    let n = positions.len();
    if n == 0 {
        return;
    }
    let graph = &symmetric_adjacency(n, neighbours, k, GRAPH_K.min(k));
    let mut visited = vec![false; n];
    let mut heap = BucketQueue::new();

    if let Some(fixed) = fixed {
        for i in (0..n).filter(|&i| fixed[i]) {
            visited[i] = true;
            push_edges(graph, normals, &visited, i, &mut heap);
        }
        grow(graph, normals, &mut visited, &mut heap);
    }

    let centroid = positions.iter().copied().sum::<Vec3>() / n as f32;
    // Seeds farthest first; ties by index. Non-negative floats order like their bit patterns.
    let seed_key = |i: usize| {
        let d2 = (positions[i] - centroid).length_squared();
        (std::cmp::Reverse(d2.to_bits()), i as u32)
    };
    let mut seed_from = |seed: usize, visited: &mut Vec<bool>, heap: &mut BucketQueue| {
        let outward = positions[seed] - centroid;
        let along = normals[seed].dot(outward);
        if along < -1e-4 * outward.length()
            || (along.abs() <= 1e-4 * outward.length() && !canonical(normals[seed]))
        {
            normals[seed] = -normals[seed];
        }
        visited[seed] = true;
        push_edges(graph, normals, visited, seed, heap);
        grow(graph, normals, visited, heap);
    };
    // The farthest point usually reaches every other: only the points it leaves unvisited (a
    // cloud in pieces) are sorted for the next seeds, which is the order a sort of all points
    // would give them (measured: the sort of all 300 000 was a tenth of this stage).
    if let Some(first) = (0..n).filter(|&i| !visited[i]).min_by_key(|&i| seed_key(i)) {
        seed_from(first, &mut visited, &mut heap);
    }
    let mut rest: Vec<_> = (0..n).filter(|&i| !visited[i]).map(seed_key).collect();
    rest.sort_unstable();
    for (_, seed) in rest {
        if !visited[seed as usize] {
            seed_from(seed as usize, &mut visited, &mut heap);
        }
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

/// Lazy Prim: pop the lightest edge to an unvisited point, orient it from its parent.
fn grow(graph: &Csr, normals: &mut [Vec3], visited: &mut [bool], heap: &mut BucketQueue) {
    while let Some((node, parent)) = heap.pop() {
        let node = node as usize;
        if visited[node] {
            continue;
        }
        visited[node] = true;
        if normals[node].dot(normals[parent as usize]) < 0.0 {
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
fn push_edges(
    adjacency: &Csr,
    normals: &[Vec3],
    visited: &[bool],
    from: usize,
    heap: &mut BucketQueue,
) {
    let nf = normals[from];
    for &to in adjacency.row(from) {
        if !visited[to as usize] {
            let bucket = bucket_of(1.0 - nf.dot(normals[to as usize]).abs().min(1.0));
            heap.push(bucket, to, from as u32);
        }
    }
}

/// The bucket of an edge weight `1 - |cos|`: linear in the angle (`sqrt(1 - |cos|)`).
fn bucket_of(weight: f32) -> u16 {
    ((weight.max(0.0).sqrt() * (BUCKETS - 1) as f32) as usize).min(BUCKETS - 1) as u16
}

/// A monotone priority queue of (node, parent) by quantised weight; LIFO within a bucket.
struct BucketQueue {
    buckets: Vec<Vec<(u32, u32)>>,
    cursor: usize,
}

impl BucketQueue {
    fn new() -> BucketQueue {
        BucketQueue {
            buckets: vec![Vec::new(); BUCKETS],
            cursor: BUCKETS,
        }
    }

    fn push(&mut self, bucket: u16, node: u32, parent: u32) {
        let b = bucket as usize;
        self.buckets[b].push((node, parent));
        self.cursor = self.cursor.min(b);
    }

    fn pop(&mut self) -> Option<(u32, u32)> {
        while self.cursor < BUCKETS {
            if let Some(item) = self.buckets[self.cursor].pop() {
                return Some(item);
            }
            self.cursor += 1;
        }
        None
    }
}

/// Compressed adjacency lists.
struct Csr {
    offsets: Vec<u32>,
    targets: Vec<u32>,
}

impl Csr {
    fn span(&self, i: usize) -> std::ops::Range<usize> {
        self.offsets[i] as usize..self.offsets[i + 1] as usize
    }

    fn row(&self, i: usize) -> &[u32] {
        &self.targets[self.span(i)]
    }
}

/// The k-nearest graph with every edge in both directions (a point that no one lists among
/// its nearest must still be reachable from its own neighbours).
fn symmetric_adjacency(n: usize, neighbours: &[u32], k: usize, used: usize) -> Csr {
    let mut degree = vec![0u32; n + 1];
    let edges = |i: usize| {
        neighbours[i * k..i * k + used]
            .iter()
            .copied()
            .filter(move |&j| j != u32::MAX && j as usize != i)
    };
    for i in 0..n {
        for j in edges(i) {
            degree[i] += 1;
            degree[j as usize] += 1;
        }
    }
    let mut offsets = vec![0u32; n + 1];
    for i in 0..n {
        offsets[i + 1] = offsets[i] + degree[i];
    }
    let mut fill = offsets.clone();
    let mut targets = vec![0u32; offsets[n] as usize];
    for i in 0..n {
        for j in edges(i) {
            targets[fill[i] as usize] = j;
            fill[i] += 1;
            targets[fill[j as usize] as usize] = i as u32;
            fill[j as usize] += 1;
        }
    }
    Csr { offsets, targets }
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
}
