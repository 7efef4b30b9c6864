// PCA normals (src/normals/pca.rs) on the GPU, one invocation per point in cell order.
//
// Driven by src/gpu/normals.rs, over the grid shaders/grid.wgsl built: points in cell order
// with their input index, each point's cell, and the hash table of occupied cells (owner,
// count, first point).
//
// Per point: its `slots` (= normals_k - 1) nearest other points, as the CPU's Grid::knn_all
// finds them: rings of cells at Chebyshev distance 0, 1, 2, ... around the point's cell, until
// the list is full and the k-th distance is within the distance to the nearest face of the
// block visited so far that has cells behind it; past MAX_RINGS rings (an isolated point) all
// points are scanned. Ties are broken by the input index (the grid's order within a cell is
// not deterministic; the input index is), where the CPU breaks them by its cell order.
//
// The covariance is accumulated in f32 about the neighbourhood mean from offsets to the point
// (q - p, computed first: coordinates far from the origin lose nothing more than the input's
// own f32 rounding, exactly the offsets the CPU accumulates in f64), then its smallest
// eigenvector is found as src/geometry/eigen.rs does (closed-form eigenvalues, cross products
// of the rows of A - lambda I), with thresholds for f32 and the CPU's fallbacks: +Z when all
// eigenvalues are equal (a single point, coincident points), a vector orthogonal to the
// dominant direction when the smallest is repeated (collinear points).

struct NormalsParams {
    min: vec3<f32>,
    inv_cell: f32,
    dims: vec3<u32>,
    // Points of the whole cloud.
    points: u32,
    cell: f32,
    // Hash table slots minus one.
    mask: u32,
    // Neighbours per point (normals_k - 1), at most MAX_SLOTS.
    slots: u32,
    groups_x: u32,
    // The first point (cell order) of this dispatch, and how many.
    base: u32,
    count: u32,
    max_rings: u32,
    _pad: u32,
}

// cell_hash (the one shaders/grid.wgsl filled the table with), invocation_index:
// shaders/common.wgsl, composed in front of this file.

const WORKGROUP: u32 = 64u;
// normals_k is at most 64 (src/plan.rs validate).
const MAX_SLOTS: u32 = 63u;
const NONE: u32 = 0xFFFFFFFFu;
// Thresholds of the eigensolver for f32 (src/geometry/eigen.rs uses f64 ones; see there). On
// the matrix scaled to a largest entry of 1, f32 rounding leaves about 1e-7 in each entry:
// below ISOTROPIC the three eigenvalues are equal, below SPREAD relative to the largest
// there is no direction, and a null vector whose cross product is under NULL_SPACE * spread^2 is
// not one (its null space is numerically two-dimensional: collinear points).
const ISOTROPIC: f32 = 1e-6;
const SPREAD: f32 = 1e-5;
const NULL_SPACE: f32 = 1e-4;
const TWO_PI_3: f32 = 2.0943951;

@group(0) @binding(0) var<uniform> params: NormalsParams;
@group(0) @binding(1) var<storage, read> sorted: array<vec4<u32>>;
@group(0) @binding(2) var<storage, read> cells: array<vec4<u32>>;
@group(0) @binding(3) var<storage, read> owners: array<u32>;
@group(0) @binding(4) var<storage, read> counts: array<u32>;
@group(0) @binding(5) var<storage, read> starts: array<u32>;
// Per point of this dispatch: the unit normal (xyz; w 0).
@group(0) @binding(6) var<storage, read_write> normals: array<vec4<f32>>;
// Per point of this dispatch: `slots` input indices, nearest first; NONE where the cloud has
// fewer points.
@group(0) @binding(7) var<storage, read_write> neighbours: array<u32>;

// The current point's k-nearest list, sorted by (distance^2, input index).
var<private> best_d2: array<f32, 64>;
var<private> best_id: array<u32, 64>;
var<private> best_at: array<u32, 64>;
var<private> found: u32;

fn position(j: u32) -> vec3<f32> {
    return bitcast<vec3<f32>>(sorted[j].xyz);
}

// Whether (d2, id) orders before (e2, other).
fn before(d2: f32, id: u32, e2: f32, other: u32) -> bool {
    return d2 < e2 || (d2 == e2 && id < other);
}

// Inserts a candidate into the sorted list, keeping at most `slots` entries.
fn consider(d2: f32, id: u32, at: u32) {
    let slots = params.slots;
    if (found == slots) {
        if (!before(d2, id, best_d2[slots - 1u], best_id[slots - 1u])) {
            return;
        }
    } else {
        found += 1u;
    }
    var k = found - 1u;
    while (k > 0u && before(d2, id, best_d2[k - 1u], best_id[k - 1u])) {
        best_d2[k] = best_d2[k - 1u];
        best_id[k] = best_id[k - 1u];
        best_at[k] = best_at[k - 1u];
        k -= 1u;
    }
    best_d2[k] = d2;
    best_id[k] = id;
    best_at[k] = at;
}

// The points (cell order) of cell c: [start, end), empty when the cell holds none.
fn cell_range(c: vec3<u32>) -> vec2<u32> {
    var slot = cell_hash(c) & params.mask;
    for (var probe = 0u; probe <= params.mask; probe += 1u) {
        let owner = owners[slot];
        if (owner == 0u) {
            break;
        }
        if (all(cells[owner - 1u].xyz == c)) {
            let start = starts[slot];
            return vec2<u32>(start, start + counts[slot]);
        }
        slot = (slot + 1u) & params.mask;
    }
    return vec2<u32>(0u, 0u);
}

fn scan_cell(c: vec3<i32>, p: vec3<f32>, me: u32) {
    let range = cell_range(vec3<u32>(c));
    for (var j = range.x; j < range.y; j += 1u) {
        let q = sorted[j];
        if (q.w != me) {
            let d = bitcast<vec3<f32>>(q.xyz) - p;
            consider(dot(d, d), q.w, j);
        }
    }
}

// The cells at Chebyshev distance exactly `ring` from c, within the grid.
fn visit_shell(c: vec3<i32>, ring: i32, p: vec3<f32>, me: u32) {
    let dims = vec3<i32>(params.dims);
    for (var dz = -ring; dz <= ring; dz += 1) {
        let z = c.z + dz;
        if (z < 0 || z >= dims.z) {
            continue;
        }
        for (var dy = -ring; dy <= ring; dy += 1) {
            let y = c.y + dy;
            if (y < 0 || y >= dims.y) {
                continue;
            }
            if (abs(dz) == ring || abs(dy) == ring) {
                let x1 = min(c.x + ring, dims.x - 1);
                for (var x = max(c.x - ring, 0); x <= x1; x += 1) {
                    scan_cell(vec3<i32>(x, y, z), p, me);
                }
            } else {
                if (c.x - ring >= 0) {
                    scan_cell(vec3<i32>(c.x - ring, y, z), p, me);
                }
                if (c.x + ring < dims.x) {
                    scan_cell(vec3<i32>(c.x + ring, y, z), p, me);
                }
            }
        }
    }
}

// Distance from p to the nearest face of the block of rings 0..=ring around c that has cells
// beyond it; +inf when the block covers the whole grid (the CPU's knn_rings bound).
fn block_bound(c: vec3<i32>, ring: i32, p: vec3<f32>) -> f32 {
    let dims = vec3<i32>(params.dims);
    let lo = params.min + vec3<f32>(c - vec3<i32>(ring)) * params.cell;
    let hi = lo + vec3<f32>(f32(2 * ring + 1) * params.cell);
    var bound = 3.4e38;
    var bounded = false;
    for (var a = 0; a < 3; a += 1) {
        if (c[a] - ring > 0) {
            bound = min(bound, p[a] - lo[a]);
            bounded = true;
        }
        if (c[a] + ring < dims[a] - 1) {
            bound = min(bound, hi[a] - p[a]);
            bounded = true;
        }
    }
    if (!bounded) {
        return -1.0;
    }
    return max(bound, 0.0);
}

// Symmetric 3x3 matrix rows.
fn rows_minus(a: mat3x3<f32>, shift: f32) -> mat3x3<f32> {
    return a - mat3x3<f32>(shift, 0.0, 0.0, 0.0, shift, 0.0, 0.0, 0.0, shift);
}

// A unit vector spanning the null space of A - lambda I when that space is one-dimensional,
// else the zero vector.
fn null_vector(a: mat3x3<f32>, lambda: f32, spread: f32) -> vec3<f32> {
    let m = rows_minus(a, lambda);
    let c0 = cross(m[0], m[1]);
    let c1 = cross(m[0], m[2]);
    let c2 = cross(m[1], m[2]);
    var best = c0;
    if (dot(c1, c1) > dot(best, best)) {
        best = c1;
    }
    if (dot(c2, c2) > dot(best, best)) {
        best = c2;
    }
    let len = sqrt(dot(best, best));
    if (len > NULL_SPACE * spread * spread) {
        return best / len;
    }
    return vec3<f32>(0.0);
}

// glam's any_orthonormal_vector (Duff et al. 2017), as the CPU's fallback uses it.
fn any_orthonormal(v: vec3<f32>) -> vec3<f32> {
    var sgn = 1.0;
    if (v.z < 0.0) {
        sgn = -1.0;
    }
    let a = -1.0 / (sgn + v.z);
    let b = v.x * v.y * a;
    return vec3<f32>(b, sgn + v.y * v.y * a, -v.y);
}

// The unit eigenvector of the smallest eigenvalue of the symmetric `a` (src/geometry/eigen.rs
// smallest_eigenvector, in f32).
fn smallest_eigenvector(a_in: mat3x3<f32>) -> vec3<f32> {
    let z = vec3<f32>(0.0, 0.0, 1.0);
    let scale = max(max(max(abs(a_in[0][0]), abs(a_in[0][1])), max(abs(a_in[0][2]), abs(a_in[1][1]))),
        max(abs(a_in[1][2]), abs(a_in[2][2])));
    // Zero (coincident points) or not finite: no direction.
    if (!(scale > 0.0 && scale < 3.4e38)) {
        return z;
    }
    let a = a_in * (1.0 / scale);
    let q = (a[0][0] + a[1][1] + a[2][2]) / 3.0;
    let off = a[0][1] * a[0][1] + a[0][2] * a[0][2] + a[1][2] * a[1][2];
    let p2 = (a[0][0] - q) * (a[0][0] - q) + (a[1][1] - q) * (a[1][1] - q)
        + (a[2][2] - q) * (a[2][2] - q) + 2.0 * off;
    let p = sqrt(p2 / 6.0);
    if (p < ISOTROPIC) {
        return z;
    }
    let b = rows_minus(a, q) * (1.0 / p);
    let det = dot(b[0], cross(b[1], b[2]));
    let phi = acos(clamp(det / 2.0, -1.0, 1.0)) / 3.0;
    let largest = q + 2.0 * p * cos(phi);
    let smallest = q + 2.0 * p * cos(phi + TWO_PI_3);
    let spread = largest - smallest;
    if (!(spread > SPREAD * abs(largest))) {
        return z;
    }
    let v = null_vector(a, smallest, spread);
    if (dot(v, v) > 0.0) {
        return v;
    }
    // Smallest eigenvalue repeated: the complement of the dominant direction.
    var dominant = null_vector(a, largest, spread);
    if (dot(dominant, dominant) == 0.0) {
        dominant = vec3<f32>(1.0, 0.0, 0.0);
    }
    return any_orthonormal(dominant);
}

@compute @workgroup_size(64)
fn pca_normals(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) local: u32,
) {
    let t = invocation_index(wg, local, params.groups_x, WORKGROUP);
    if (t >= params.count) {
        return;
    }
    let j = params.base + t;
    let own = sorted[j];
    let p = bitcast<vec3<f32>>(own.xyz);
    let me = own.w;
    let c = vec3<i32>(cells[me].xyz);
    let slots = min(params.slots, MAX_SLOTS);
    found = 0u;

    var done = false;
    for (var ring = 0; ring <= i32(params.max_rings); ring += 1) {
        visit_shell(c, ring, p, me);
        let bound = block_bound(c, ring, p);
        if (bound < 0.0 || (found == slots && best_d2[slots - 1u] <= bound * bound)) {
            done = true;
            break;
        }
    }
    if (!done) {
        // An isolated point: every point, as the CPU's knn_scan_all.
        found = 0u;
        for (var q = 0u; q < params.points; q += 1u) {
            let other = sorted[q];
            if (other.w != me) {
                let d = bitcast<vec3<f32>>(other.xyz) - p;
                consider(dot(d, d), other.w, q);
            }
        }
    }

    // Offsets from p; p itself contributes the zero offset.
    var sum = vec3<f32>(0.0);
    for (var s = 0u; s < found; s += 1u) {
        sum += position(best_at[s]) - p;
    }
    let mean = sum / f32(found + 1u);
    var cov = mat3x3<f32>(vec3<f32>(0.0), vec3<f32>(0.0), vec3<f32>(0.0));
    cov += outer(-mean, -mean);
    for (var s = 0u; s < found; s += 1u) {
        let d = position(best_at[s]) - p - mean;
        cov += outer(d, d);
    }
    let n = smallest_eigenvector(cov);
    let len = length(n);
    var unit = vec3<f32>(0.0, 0.0, 1.0);
    if (len > 0.0 && len < 3.4e38) {
        unit = n / len;
    }
    normals[t] = vec4<f32>(unit, 0.0);
    for (var s = 0u; s < params.slots; s += 1u) {
        var id = NONE;
        if (s < found) {
            id = best_id[s];
        }
        neighbours[t * params.slots + s] = id;
    }
}

// d d^T.
fn outer(a: vec3<f32>, b: vec3<f32>) -> mat3x3<f32> {
    return mat3x3<f32>(a * b.x, a * b.y, a * b.z);
}
