// The paper's estimator (src/ao/paper.rs), one invocation per point.
//
// Driven by src/gpu/paper.rs. The grid is built on the CPU: points in cell order, and for each
// cell the up to nine contiguous runs of points covering its 3x3x3 neighbour cells. A chunk of
// cells is uploaded with its window of points (every point its runs reach), rebased so that
// runs index the window directly.
//
// Each point writes the k largest squared cosines e^2 / d^2 of its valid neighbours, in
// descending order (0 for missing ones); the CPU turns them into angles (acos, degrees) and
// normalises, exactly as its own path does, so that only the arithmetic of the loop below can
// differ between the two.
//
// The tests mirror the CPU's term for term and in the same order:
//   d2 < r^2, e > 0, e <= band, e^2 > eps^2 d^2   with   e = n . (q - p),
// written without fused operations on purpose (a driver may still contract them).

struct PaperParams {
    radius2: f32,
    band: f32,
    eps2: f32,
    points: u32,
    own_base: u32,
    groups_x: u32,
    k: u32,
    _pad: u32,
}

struct Point {
    position: vec3<f32>,
    // Chunk-local cell of the chunk's own points; u32 max for neighbours outside the chunk.
    cell: u32,
}

// CellRuns, invocation_index: shaders/common.wgsl, composed in front of this file.

const WORKGROUP: u32 = 64u;
// src/ao/paper.rs MAX_K_SMALLEST.
const MAX_K: u32 = 16u;

@group(0) @binding(0) var<uniform> params: PaperParams;
@group(0) @binding(1) var<storage, read> window: array<Point>;
@group(0) @binding(2) var<storage, read> normals: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> cells: array<CellRuns>;
@group(0) @binding(4) var<storage, read_write> best: array<f32>;

// The own point of this invocation, or the point count when there is none (the dispatch is
// rounded up to whole workgroups and to a 2-D grid).
fn own_index(wg: vec3<u32>, local: u32) -> u32 {
    return invocation_index(wg, local, params.groups_x, WORKGROUP);
}

// k = 1: the largest squared cosine, branch-free in the loop like the CPU's.
@compute @workgroup_size(64)
fn smallest(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) local: u32,
) {
    let i = own_index(wg, local);
    if (i >= params.points) {
        return;
    }
    let me = window[params.own_base + i];
    let p = me.position;
    let n = normals[i].xyz;
    var top = 0.0;
    for (var r = 0u; r < 9u; r += 1u) {
        let run = cells[me.cell].runs[r];
        for (var j = run.x; j < run.y; j += 1u) {
            let q = window[j].position;
            let dx = q.x - p.x;
            let dy = q.y - p.y;
            let dz = q.z - p.z;
            let d2 = dx * dx + dy * dy + dz * dz;
            let e = n.x * dx + n.y * dy + n.z * dz;
            let valid = (d2 < params.radius2) & (e > 0.0) & (e <= params.band)
                & (e * e > params.eps2 * d2);
            // d2 > 0 wherever valid holds; the division of an invalid pair is discarded.
            top = max(top, select(0.0, e * e / d2, valid));
        }
    }
    best[i] = top;
}

// k > 1: the k largest squared cosines, kept sorted by insertion as the CPU does.
@compute @workgroup_size(64)
fn k_smallest(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) local: u32,
) {
    let i = own_index(wg, local);
    if (i >= params.points) {
        return;
    }
    let k = min(params.k, MAX_K);
    let me = window[params.own_base + i];
    let p = me.position;
    let n = normals[i].xyz;
    var top: array<f32, 16>;
    var count = 0u;
    for (var r = 0u; r < 9u; r += 1u) {
        let run = cells[me.cell].runs[r];
        for (var j = run.x; j < run.y; j += 1u) {
            let q = window[j].position;
            let dx = q.x - p.x;
            let dy = q.y - p.y;
            let dz = q.z - p.z;
            let d2 = dx * dx + dy * dy + dz * dz;
            let e = n.x * dx + n.y * dy + n.z * dz;
            if (d2 < params.radius2 && e > 0.0 && e <= params.band
                && e * e > params.eps2 * d2) {
                let c2 = e * e / d2;
                if (count < k) {
                    count += 1u;
                } else if (c2 <= top[k - 1u]) {
                    continue;
                }
                var at = count - 1u;
                while (at > 0u && top[at - 1u] < c2) {
                    top[at] = top[at - 1u];
                    at -= 1u;
                }
                top[at] = c2;
            }
        }
    }
    for (var s = 0u; s < k; s += 1u) {
        best[i * k + s] = select(0.0, top[s], s < count);
    }
}
