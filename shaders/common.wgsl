// What several kernels share, written once. src/gpu/shader.rs puts this file in front of each
// kernel's own file (`aobake::gpu::shader_source`), and the tests validate those composed
// sources, which are exactly what the drivers compile. Nothing here reads a binding: every
// input comes in as an argument, so this file validates on its own too.

// The index of this invocation in a 2-D grid of workgroups of `workgroup` invocations,
// `groups_x` wide (src/gpu/dispatch.rs splits a dispatch this way to stay under the device's
// per-dimension limit, and writes `groups_x` into each kernel's params). Past the end of the
// work when the dispatch was rounded up to whole workgroups and rows: kernels check it.
fn invocation_index(wg: vec3<u32>, local: u32, groups_x: u32, workgroup: u32) -> u32 {
    return (wg.y * groups_x + wg.x) * workgroup + local;
}

// The hash of a cell's coordinates: where shaders/grid.wgsl puts a cell in its open-addressing
// table, and where shaders/normals.wgsl looks it up (one definition, so the two cannot differ).
fn cell_hash(c: vec3<u32>) -> u32 {
    var h = (c.x * 0x9E3779B1u) ^ (c.y * 0x85EBCA77u) ^ (c.z * 0xC2B2AE3Du);
    h = h ^ (h >> 16u);
    h = h * 0x7FEB352Du;
    h = h ^ (h >> 15u);
    h = h * 0x846CA68Bu;
    h = h ^ (h >> 16u);
    return h;
}

// The up to nine contiguous runs [x, y) of points covering the 3x3x3 cells around one cell
// (shaders/paper.wgsl, shaders/horizon.wgsl; `CellRuns` of src/gpu/gpu_data.rs). Unused runs
// are empty.
struct CellRuns {
    runs: array<vec2<u32>, 9>,
}

