//! Plain-old-data structs shared with the WGSL kernels, byte for byte.
//!
//! Each matches a struct of the same name in `shaders/*.wgsl`; the `const` asserts pin the
//! sizes that WGSL's layout rules give (a `vec3<f32>` is 16-byte aligned, so a position and a
//! `u32` share 16 bytes). A change on one side without the other fails to compile here or is
//! caught by the naga layout test in tests/gpu.rs.

use bytemuck::{Pod, Zeroable};

use crate::ao::horizon::SectorParams;

/// `PaperParams` of shaders/paper.wgsl (a uniform).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct PaperParams {
    /// Squared neighbourhood radius.
    pub radius2: f32,
    /// Upper bound of the plane test `e <= band`.
    pub band: f32,
    /// `PLANE_EPS^2`: a neighbour counts only when `e^2 > eps2 * d^2`.
    pub eps2: f32,
    /// Points this dispatch computes (the chunk's own points).
    pub points: u32,
    /// Where the chunk's own points start in its window of points.
    pub own_base: u32,
    /// Workgroups along x: the dispatch is a 2-D grid to stay under the per-dimension limit.
    pub groups_x: u32,
    /// Slots per point in the output (k of k-smallest).
    pub k: u32,
    pub _pad: u32,
}
const _: () = assert!(std::mem::size_of::<PaperParams>() == 32);

/// `Point` of shaders/paper.wgsl: a position and, for the chunk's own points, the chunk-local
/// index of its cell (`u32::MAX` for neighbours outside the chunk).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct Point {
    pub position: [f32; 3],
    pub cell: u32,
}
const _: () = assert!(std::mem::size_of::<Point>() == 16);

/// `CellRuns` of shaders/common.wgsl (read by paper.wgsl and horizon.wgsl): the up to nine contiguous runs (start, end) of points in
/// the chunk's window covering the 3x3x3 cells around one cell; unused runs are (0, 0).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct CellRuns {
    pub runs: [[u32; 2]; 9],
}
const _: () = assert!(std::mem::size_of::<CellRuns>() == 72);

/// A normal padded to WGSL's `vec4<f32>` (the kernel reads `.xyz`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct Normal {
    pub normal: [f32; 3],
    pub _pad: f32,
}
const _: () = assert!(std::mem::size_of::<Normal>() == 16);

/// `RayParams` of shaders/raycast.wgsl (a uniform).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct RayParams {
    /// How far rays reach (the radius; may be +inf).
    pub t_max: f32,
    pub rays: u32,
    /// Points of this dispatch.
    pub points: u32,
    /// Workgroups along x of the 2-D dispatch.
    pub groups_x: u32,
    /// 1 for splats, 0 for triangles.
    pub splats: u32,
    /// Primitives in the BVH (0: nothing is hit).
    pub prims: u32,
    /// The near-splat rule (src/ao/raycast.rs `SPLAT_SHEET_COS`, `SPLAT_T_MIN`).
    pub sheet_cos: f32,
    pub near_scale: f32,
}
const _: () = assert!(std::mem::size_of::<RayParams>() == 32);

/// `RayPoint` of shaders/raycast.wgsl: what the CPU prepares per point (see there).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct RayPoint {
    /// Origin off the surface, and the splat hits' t_min.
    pub origin: [f32; 4],
    /// Unit normal, and the ray set's rotation (first component).
    pub normal: [f32; 4],
    /// Tangent t1, and the rotation's second component.
    pub t1: [f32; 4],
    /// Tangent t2, and the bits of the primitive to skip (`u32::MAX`: none).
    pub t2: [f32; 4],
}
const _: () = assert!(std::mem::size_of::<RayPoint>() == 64);

/// One primitive of shaders/raycast.wgsl's `prims` (three `vec4<f32>`): a triangle's vertex
/// and two edges, or a splat's (centre, radius) and (normal, 0).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct Prim {
    pub a: [f32; 4],
    pub b: [f32; 4],
    pub c: [f32; 4],
}
const _: () = assert!(std::mem::size_of::<Prim>() == 48);

/// `HorizonParams` of shaders/horizon.wgsl (a uniform): the dispatch, the radius's fade and
/// the CPU kernel's sector constants.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct HorizonParams {
    /// Points of this dispatch.
    pub points: u32,
    /// Tiers of candidates per point (near field, then levels).
    pub tiers: u32,
    pub sectors: u32,
    /// Workgroups along x of the 2-D dispatch.
    pub groups_x: u32,
    /// The radius's fade: weight `(r_hi2 - d^2) k_r` (`f32::MAX` and 1 for an infinite
    /// radius, so that no infinity reaches the shader).
    pub r_hi2: f32,
    pub k_r: f32,
    pub _pad: [u32; 2],
    pub sector: SectorParams,
}
const _: () = assert!(std::mem::size_of::<HorizonParams>() == 64);

/// `HorizonPoint` of shaders/horizon.wgsl: position, normal and the CPU's tangent basis.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct HorizonPoint {
    /// Position, and in `w` the bits of the point's near cell within the dispatch (the index
    /// of its runs).
    pub position: [f32; 4],
    pub normal: [f32; 4],
    pub t1: [f32; 4],
    pub t2: [f32; 4],
}
const _: () = assert!(std::mem::size_of::<HorizonPoint>() == 64);

/// `GridParams` of shaders/grid.wgsl (a uniform): the CPU grid's frame, the hash table's size
/// and, for the prefix sum, the length of the level scanned.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct GridParams {
    pub min: [f32; 3],
    pub inv_cell: f32,
    pub dims: [u32; 3],
    pub points: u32,
    /// Slots of the hash table minus one (slots are a power of two).
    pub mask: u32,
    /// Workgroups along x of the 2-D dispatch.
    pub groups_x: u32,
    /// Elements of the scan level of this dispatch.
    pub scan_len: u32,
    pub _pad: u32,
}
const _: () = assert!(std::mem::size_of::<GridParams>() == 48);

/// `NormalsParams` of shaders/normals.wgsl (a uniform).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct NormalsParams {
    pub min: [f32; 3],
    pub inv_cell: f32,
    pub dims: [u32; 3],
    /// Points of the whole cloud.
    pub points: u32,
    pub cell: f32,
    /// Slots of the hash table minus one.
    pub mask: u32,
    /// Neighbours per point (normals_k - 1).
    pub slots: u32,
    /// Workgroups along x of the 2-D dispatch.
    pub groups_x: u32,
    /// First point (cell order) of this dispatch, and how many.
    pub base: u32,
    pub count: u32,
    /// Rings of cells walked before every point is scanned (the CPU's `MAX_KNN_RINGS`).
    pub max_rings: u32,
    pub _pad: u32,
}
const _: () = assert!(std::mem::size_of::<NormalsParams>() == 64);

macro_rules! params {
    ($($name:ident),*) => {$(
        impl super::dispatch::Params for $name {
            fn set_groups_x(&mut self, groups_x: u32) {
                self.groups_x = groups_x;
            }
        }
    )*};
}
params!(
    PaperParams,
    RayParams,
    HorizonParams,
    GridParams,
    NormalsParams
);
