// The raycast estimator (src/ao/raycast.rs), one invocation per point, K rays each.
//
// Driven by src/gpu/raycast.rs. The BVH is the CPU's (src/index/bvh.rs), uploaded as it is:
// 32-byte nodes and the leaf-order primitive indices. Everything per point that involves a
// hash or f64 (the ray set's rotation, the Hammersley base points) or a branch on the sign
// of -0.0 (the tangent basis) is computed on the CPU and uploaded, so the GPU computes only
// the directions (sqrt, sin, cos: WGSL's sin and cos are less exact than the CPU's, which is
// what the parity tolerance is about), the traversal and the hit tests, written as the CPU's.

struct RayParams {
    // Rays reach t_max = the estimator's radius (may be +inf).
    t_max: f32,
    rays: u32,
    points: u32,
    groups_x: u32,
    // 0: triangles (Moller-Trumbore), 1: splats (oriented disks).
    splats: u32,
    // Primitives in the BVH (0: nothing is ever hit).
    prims: u32,
    // When t_min > 0 (own splats), a splat counts only with its centre above the origin
    // along the normal, and a near one (t <= max(t_min, its radius * near_scale)) only when
    // it is another sheet: its normal's |cos| to the point's below this (src/ao/raycast.rs,
    // SPLAT_SHEET_COS).
    sheet_cos: f32,
    // Near is within max(t_min, the hit splat's radius times this) when t_min > 0
    // (SPLAT_T_MIN).
    near_scale: f32,
}

struct BvhNode {
    min: vec3<f32>,
    // Left child (right = left + 1) when count == 0, else the leaf's first primitive.
    first: u32,
    max: vec3<f32>,
    count: u32,
}

struct RayPoint {
    // Ray origin (already moved off the surface) and the splat hits' t_min.
    origin: vec4<f32>,
    // Unit normal and the rotation's first component.
    normal: vec4<f32>,
    // Tangent basis t1 and the rotation's second component.
    t1: vec4<f32>,
    // Tangent basis t2 and, as bits, the primitive to skip (own splat; u32 max for none).
    t2: vec4<f32>,
}

// invocation_index: shaders/common.wgsl, composed in front of this file.

const WORKGROUP: u32 = 64u;
// src/index/bvh.rs MAX_DEPTH + 4.
const STACK: u32 = 64u;
const TAU: f32 = 6.283185307179586;
const MIN_POSITIVE: f32 = 1.17549435e-38;

@group(0) @binding(0) var<uniform> params: RayParams;
@group(0) @binding(1) var<storage, read> nodes: array<BvhNode>;
@group(0) @binding(2) var<storage, read> order: array<u32>;
// Three vec4 per primitive: triangles (v0, e1, e2); splats ((centre, radius), (normal, 0), 0).
@group(0) @binding(3) var<storage, read> prims: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> points: array<RayPoint>;
// Per ray j: ((j + 0.5) / K, cos and sin of 2 pi times the radical inverse of j, 0): the CPU's
// RaySet (src/ao/raycast.rs), rotated per point the same way.
@group(0) @binding(5) var<storage, read> base: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> open: array<u32>;

fn slab(node: BvhNode, o: vec3<f32>, inv: vec3<f32>, t_max: f32) -> bool {
    let t0 = (node.min - o) * inv;
    let t1 = (node.max - o) * inv;
    let lo = min(t0, t1);
    let hi = max(t0, t1);
    let enter = max(max(max(lo.x, lo.y), lo.z), 0.0);
    let exit = min(min(min(hi.x, hi.y), hi.z), t_max);
    return enter <= exit;
}

fn hit_triangle(o: vec3<f32>, d: vec3<f32>, t_max: f32, at: u32) -> bool {
    let v0 = prims[3u * at].xyz;
    let e1 = prims[3u * at + 1u].xyz;
    let e2 = prims[3u * at + 2u].xyz;
    let p = cross(d, e2);
    let det = dot(e1, p);
    if (abs(det) <= MIN_POSITIVE) {
        return false;
    }
    let inv = 1.0 / det;
    let s = o - v0;
    let u = dot(s, p) * inv;
    if (!(u >= 0.0 && u <= 1.0)) {
        return false;
    }
    let q = cross(s, e1);
    let v = dot(d, q) * inv;
    if (v < 0.0 || u + v > 1.0) {
        return false;
    }
    let t = dot(e2, q) * inv;
    return t > 0.0 && t < t_max;
}

fn hit_disk(o: vec3<f32>, d: vec3<f32>, n: vec3<f32>, t_min: f32, t_max: f32, at: u32) -> bool {
    let cr = prims[3u * at];
    // Own splats only (t_min > 0): a splat centred below the origin's plane reaches above it
    // only by its overhang and never counts.
    let own = t_min > 0.0;
    if (own && dot(cr.xyz - o, n) <= 0.0) {
        return false;
    }
    let m = prims[3u * at + 1u].xyz;
    let denom = dot(d, m);
    if (abs(denom) <= 1e-9) {
        return false;
    }
    let t = dot(cr.xyz - o, m) / denom;
    let off = o + d * t - cr.xyz;
    if (!(t > 0.0 && t < t_max && dot(off, off) <= cr.w * cr.w)) {
        return false;
    }
    // A hit. Near: within the point's own splat radius or the hit splat's, whichever is
    // larger; a near hit counts only on another sheet.
    return !own || t > max(t_min, cr.w * params.near_scale) || abs(dot(m, n)) < params.sheet_cos;
}

// Whether anything but primitive `skip` blocks o + t d for 0 < t < t_max (with own splats,
// t_min > 0: splats centred below the plane of normal n, and near splats of the point's own
// sheet, left out: hit_disk).
fn occluded(o: vec3<f32>, d: vec3<f32>, n: vec3<f32>, t_max: f32, skip: u32, t_min: f32) -> bool {
    if (params.prims == 0u) {
        return false;
    }
    let inv = 1.0 / d;
    var stack: array<u32, 64>;
    stack[0] = 0u;
    var top = 1u;
    while (top > 0u) {
        top -= 1u;
        let node = nodes[stack[top]];
        if (!slab(node, o, inv, t_max)) {
            continue;
        }
        if (node.count > 0u) {
            for (var k = node.first; k < node.first + node.count; k += 1u) {
                // Primitives are stored in leaf order; `order` names a splat's owner.
                if (params.splats == 0u) {
                    if (hit_triangle(o, d, t_max, k)) {
                        return true;
                    }
                } else if (order[k] != skip && hit_disk(o, d, n, t_min, t_max, k)) {
                    return true;
                }
            }
        } else if (top + 2u <= STACK) {
            stack[top] = node.first;
            stack[top + 1u] = node.first + 1u;
            top += 2u;
        }
    }
    return false;
}

@compute @workgroup_size(64)
fn raycast(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) local: u32,
) {
    let i = invocation_index(wg, local, params.groups_x, WORKGROUP);
    if (i >= params.points) {
        return;
    }
    let pt = points[i];
    let o = pt.origin.xyz;
    let t_min = pt.origin.w;
    let n = pt.normal.xyz;
    let t1 = pt.t1.xyz;
    let t2 = pt.t2.xyz;
    let rot = vec2<f32>(pt.normal.w, pt.t1.w);
    let skip = bitcast<u32>(pt.t2.w);
    var count = 0u;
    // The point's azimuth turn, added to each ray's by the angle-addition formulas.
    let tc = cos(TAU * rot.y);
    let ts = sin(TAU * rot.y);
    for (var j = 0u; j < params.rays; j += 1u) {
        let b = base[j];
        let u1 = fract(b.x + rot.x);
        let r = sqrt(u1);
        let z = sqrt(max(1.0 - u1, 0.0));
        let c = b.y * tc - b.z * ts;
        let s = b.z * tc + b.y * ts;
        let v = t1 * (r * c) + t2 * (r * s) + n * z;
        let len2 = dot(v, v);
        let d = select(n, v * inverseSqrt(len2), len2 > 0.0);
        if (!occluded(o, d, n, params.t_max, skip, t_min)) {
            count += 1u;
        }
    }
    open[i] = count;
}
