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

use glam::Vec3;

/// Nearest neighbours per point that make edges of the graph (before symmetrisation).
const GRAPH_K: usize = 6;
/// Buckets of the priority queue: edge weights are quantised, linear in the angle between the
/// two normals (`sqrt(1 - |cos|)`), about 0.1 degree per bucket.
const BUCKETS: usize = 1024;

/// A normal this close to the up axis (the cosine) is "decisively" up or down.
const UP_DECISIVE: f32 = 0.5;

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
    let n = positions.len();
    if n == 0 {
        return 0;
    }
    let graph = &symmetric_adjacency(n, neighbours, k, GRAPH_K.min(k));
    orient_on(graph, positions, normals, fixed);
    match up {
        Some(up) => face_up(graph, normals, fixed, up),
        None => 0,
    }
}

/// The propagation itself, over the symmetric graph.
fn orient_on(graph: &Csr, positions: &[Vec3], normals: &mut [Vec3], fixed: Option<&[bool]>) {
    let n = positions.len();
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

/// Flips every connected component (of the orientation graph) that faces down and holds no
/// fixed normal; returns the points flipped.
fn face_up(graph: &Csr, normals: &mut [Vec3], fixed: Option<&[bool]>, up: Vec3) -> usize {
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
            for &j in graph.row(i) {
                if component[j as usize] == u32::MAX {
                    component[j as usize] = start as u32;
                    members.push(j);
                }
            }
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
