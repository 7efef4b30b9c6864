// A uniform grid built on the GPU: points in cell order and the range of every occupied cell.
//
// Driven by src/gpu/grid.rs, which runs the entry points below in this order:
//   cell_coords   per point: its cell (the CPU grid's frame and formula, src/index/grid.rs);
//   insert        per point: find or claim its cell's slot in an open-addressing hash table of
//                 2^b >= 2n slots keyed by the 3-D cell coordinate, count the cell (histogram
//                 with atomics) and keep the point's rank among the cell's points;
//   scan_blocks / add_block_sums   exclusive prefix sum of the slot counts, 4096 per
//                 workgroup, one level per 4096x fewer elements, for any number of slots;
//   scatter       per point: write it at its cell's start plus its rank.
//
// Why a hash table and not a dense array over the bounding box: a surface sampled at spacing s
// with cells of a few s leaves most of the box empty, and a box 1e7 cells wide does not fit in
// memory at all; the table holds only occupied cells, at most n.
//
// Collisions: a slot's owner is the first point (index + 1; 0 = empty) that claimed it; a point
// whose slot is owned by a point of another cell probes the next slot (linear probing). Keys
// are compared in full (all three coordinates), so a lookup visits exactly its own cell's points.
//
// Order within a cell is the order in which the atomic counter was incremented: not the input
// order, and not the same from run to run. Consumers (shaders/normals.wgsl) break every tie by
// the input index instead.

struct GridParams {
    min: vec3<f32>,
    inv_cell: f32,
    dims: vec3<u32>,
    points: u32,
    // Slots of the hash table minus one (a power of two minus one).
    mask: u32,
    groups_x: u32,
    // Elements of this scan level.
    scan_len: u32,
    _pad: u32,
}

// cell_hash (shared with shaders/normals.wgsl), invocation_index: shaders/common.wgsl,
// composed in front of this file.

const WORKGROUP: u32 = 256u;
// Elements of one scan level each invocation sums serially, and per workgroup.
const SCAN_PER_INVOCATION: u32 = 16u;
const SCAN_BLOCK: u32 = 4096u;

@group(0) @binding(0) var<uniform> params: GridParams;
@group(0) @binding(1) var<storage, read> positions: array<vec4<f32>>;
// Per point (input order): its cell's coordinates; w unused.
@group(0) @binding(2) var<storage, read_write> cells: array<vec4<u32>>;
// Per slot: 0 when empty, else the input index + 1 of the point that claimed it.
@group(0) @binding(3) var<storage, read_write> owners: array<atomic<u32>>;
// Per slot: the points of its cell; one extra counter at [mask + 1]: occupied cells.
@group(0) @binding(4) var<storage, read_write> counts: array<atomic<u32>>;
// Per point (input order): (slot, rank within the cell).
@group(0) @binding(5) var<storage, read_write> placement: array<vec2<u32>>;
// This scan level's elements (level 0: the slot counts, then their exclusive prefix sums, that
// is each cell's first point).
@group(0) @binding(6) var<storage, read_write> scan_data: array<u32>;
// The next level: one sum per block of SCAN_BLOCK of this level.
@group(0) @binding(7) var<storage, read_write> scan_sums: array<u32>;
// Per point in cell order: the position's bits and the input index.
@group(0) @binding(8) var<storage, read_write> sorted: array<vec4<u32>>;

var<workgroup> partial: array<u32, 256>;

fn linear_index(wg: vec3<u32>, local: u32) -> u32 {
    return invocation_index(wg, local, params.groups_x, WORKGROUP);
}

// The CPU's cell_coords: floor((p - min) * inv_cell), clamped into the grid. The same two
// rounded f32 operations, so the same cell.
@compute @workgroup_size(256)
fn cell_coords(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) local: u32,
) {
    let i = linear_index(wg, local);
    if (i >= params.points) {
        return;
    }
    let c = floor((positions[i].xyz - params.min) * params.inv_cell);
    // Clamped in f32 first: a float-to-integer conversion out of range is not portable.
    let top = vec3<f32>(params.dims - vec3<u32>(1u));
    let clamped = clamp(c, vec3<f32>(0.0), top);
    cells[i] = vec4<u32>(vec3<u32>(clamped), 0u);
}

@compute @workgroup_size(256)
fn insert(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) local: u32,
) {
    let i = linear_index(wg, local);
    if (i >= params.points) {
        return;
    }
    let key = cells[i].xyz;
    var slot = cell_hash(key) & params.mask;
    // The table has at least twice as many slots as points, so probing ends long before it
    // wraps around; the bound only guards against a bug hanging the device.
    for (var probe = 0u; probe <= params.mask; probe += 1u) {
        let claim = atomicCompareExchangeWeak(&owners[slot], 0u, i + 1u);
        if (claim.exchanged) {
            atomicAdd(&counts[params.mask + 1u], 1u);
            break;
        }
        if (claim.old_value == 0u) {
            // A weak exchange may fail spuriously on an empty slot: try the same slot again.
            continue;
        }
        if (all(cells[claim.old_value - 1u].xyz == key)) {
            break;
        }
        slot = (slot + 1u) & params.mask;
    }
    let rank = atomicAdd(&counts[slot], 1u);
    placement[i] = vec2<u32>(slot, rank);
}

// Exclusive prefix sum of each block of SCAN_BLOCK elements in place, and the block's total
// into scan_sums. Each invocation scans SCAN_PER_INVOCATION consecutive elements on its own,
// then the workgroup scans the 256 invocation totals (Hillis-Steele in workgroup memory): 16
// barriers per 4096 elements rather than per 256, which matters where a barrier is expensive
// (lavapipe switches every invocation's coroutine at each one).
@compute @workgroup_size(256)
fn scan_blocks(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) local: u32,
) {
    let block = wg.y * params.groups_x + wg.x;
    let first = block * SCAN_BLOCK + local * SCAN_PER_INVOCATION;
    var before: array<u32, 16>;
    var own = 0u;
    for (var e = 0u; e < SCAN_PER_INVOCATION; e += 1u) {
        before[e] = own;
        if (first + e < params.scan_len) {
            own += scan_data[first + e];
        }
    }
    partial[local] = own;
    workgroupBarrier();
    for (var offset = 1u; offset < WORKGROUP; offset = offset << 1u) {
        var left = 0u;
        if (local >= offset) {
            left = partial[local - offset];
        }
        workgroupBarrier();
        partial[local] = partial[local] + left;
        workgroupBarrier();
    }
    let base = partial[local] - own;
    for (var e = 0u; e < SCAN_PER_INVOCATION; e += 1u) {
        if (first + e < params.scan_len) {
            scan_data[first + e] = base + before[e];
        }
    }
    // Only real blocks: a 2-D dispatch may round up past the last one, and an out-of-range
    // write is clamped onto the last element by the bounds checks, not dropped.
    if (local == WORKGROUP - 1u && block * SCAN_BLOCK < params.scan_len) {
        scan_sums[block] = partial[local];
    }
}

// Adds to every element of a level the exclusive prefix sum of its block (the next level,
// already scanned); one invocation per element.
@compute @workgroup_size(256)
fn add_block_sums(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) local: u32,
) {
    let i = linear_index(wg, local);
    if (i < params.scan_len) {
        scan_data[i] = scan_data[i] + scan_sums[i / SCAN_BLOCK];
    }
}

@compute @workgroup_size(256)
fn scatter(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) local: u32,
) {
    let i = linear_index(wg, local);
    if (i >= params.points) {
        return;
    }
    let at = placement[i];
    let dst = scan_data[at.x] + at.y;
    sorted[dst] = vec4<u32>(bitcast<vec3<u32>>(positions[i].xyz), i);
}
