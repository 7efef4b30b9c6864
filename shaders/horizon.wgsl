// The horizon estimator (src/ao/horizon.rs), one invocation per point, S sectors.
//
// Driven by src/gpu/horizon.rs. The level-of-detail pyramid (src/index/pyramid.rs) is the
// CPU's: the near grid's points and every level's representatives (with their strengths in w)
// go up as one window, and per near cell and tier (near field, then each level whose shell
// starts inside the radius) the nine runs of the 3x3x3 block around the cell, which holds
// everything the CPU's gathering for that cell keeps; each point names its cell (the bits of
// position.w). So the kernel takes the CPU's candidates, with the CPU's weights: the tier's
// ramps and the radius's, times the strength; then e > 0 and e^2 > eps^2 d^2, the soft sector
// from the same polynomial atan2, the zenith's spread, and the largest weighted sin^2 per
// sector, term for term as src/ao/horizon.rs `contribution`.

struct HorizonParams {
    points: u32,
    tiers: u32,
    sectors: u32,
    groups_x: u32,
    // The radius's fade: (r_hi2 - d2) * k_r.
    r_hi2: f32,
    k_r: f32,
    _pad0: u32,
    _pad1: u32,
    // src/ao/horizon.rs SectorParams, field for field: sectors / (2 pi), PLANE_EPS^2, the
    // sectors and the last one's index as floats, the neighbour's share at a border (0 for one
    // sector), 1 / SECTOR_RAMP, 1 / ZENITH^2, 1 / sectors.
    scale: f32,
    eps2: f32,
    count: f32,
    last: f32,
    half: f32,
    inv_beta: f32,
    inv_gamma2: f32,
    inv_count: f32,
}

struct HorizonPoint {
    position: vec4<f32>,
    normal: vec4<f32>,
    t1: vec4<f32>,
    t2: vec4<f32>,
}

// CellRuns, invocation_index: shaders/common.wgsl, composed in front of this file.

const WORKGROUP: u32 = 64u;
// src/ao/horizon.rs MAX_SECTORS.
const MAX_SECTORS: u32 = 256u;
const PI: f32 = 3.141592653589793;
const FRAC_PI_2: f32 = 1.5707963267948966;

@group(0) @binding(0) var<uniform> params: HorizonParams;
@group(0) @binding(1) var<storage, read> window: array<vec4<f32>>;
// Per tier, its band: (lo2, k_in, hi2, k_out), the weight min((d2 - lo2) k_in, (hi2 - d2) k_out).
@group(0) @binding(2) var<storage, read> tiers: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> points: array<HorizonPoint>;
// Runs of the dispatch's near cell c in tier t at c * tiers + t, indices into the window.
@group(0) @binding(4) var<storage, read> runs: array<CellRuns>;
@group(0) @binding(5) var<storage, read_write> ao: array<f32>;

// src/ao/horizon.rs fast_atan2, term for term.
fn fast_atan2(y: f32, x: f32) -> f32 {
    let ax = abs(x);
    let ay = abs(y);
    let mx = max(ax, ay);
    if (mx == 0.0) {
        return 0.0;
    }
    let a = min(ax, ay) / mx;
    let s = a * a;
    var r = ((-0.043052727 * s + 0.15445188) * s - 0.326001) * s * a + a;
    if (ay > ax) {
        r = FRAC_PI_2 - r;
    }
    if (x < 0.0) {
        r = PI - r;
    }
    if (y < 0.0) {
        return -r;
    }
    return r;
}

@compute @workgroup_size(64)
fn horizon(
    @builtin(workgroup_id) wg: vec3<u32>,
    @builtin(local_invocation_index) local: u32,
) {
    let i = invocation_index(wg, local, params.groups_x, WORKGROUP);
    if (i >= params.points) {
        return;
    }
    let pt = points[i];
    let p = pt.position.xyz;
    let n = pt.normal.xyz;
    let t1 = pt.t1.xyz;
    let t2 = pt.t2.xyz;
    let sectors = min(params.sectors, MAX_SECTORS);
    var best: array<f32, 256>;
    var everywhere = 0.0;
    for (var t = 0u; t < params.tiers; t += 1u) {
        let band = tiers[t];
        let cell = runs[bitcast<u32>(pt.position.w) * params.tiers + t];
        for (var r = 0u; r < 9u; r += 1u) {
            let run = cell.runs[r];
            for (var j = run.x; j < run.y; j += 1u) {
                let q = window[j];
                let v = q.xyz - p;
                let d2 = v.x * v.x + v.y * v.y + v.z * v.z;
                let e = v.x * n.x + v.y * n.y + v.z * n.z;
                let f = min(min(min((d2 - band.x) * band.y, (band.z - d2) * band.w),
                                (params.r_hi2 - d2) * params.k_r), 1.0) * q.w;
                if (!(f > 0.0) || e <= 0.0 || e * e <= params.eps2 * d2) {
                    continue;
                }
                let along1 = v.x * t1.x + v.y * t1.y + v.z * t1.z;
                let along2 = v.x * t2.x + v.y * t2.y + v.z * t2.z;
                let s2raw = e * e / d2;
                let s2 = max(s2raw - params.eps2, 0.0) * f;
                let zeta = min(max(1.0 - (1.0 - s2raw) * params.inv_gamma2, 0.0), 1.0);
                let u = (fast_atan2(along2, along1) + PI) * params.scale;
                let k = min(f32(u32(max(u, 0.0))), params.last);
                let frac = min(max(u - k, 0.0), 1.0);
                let w = max(params.half - min(frac, 1.0 - frac) * params.inv_beta, 0.0);
                var nb = select(k + 1.0, k - 1.0, frac < 0.5);
                nb = select(nb, nb + params.count, nb < 0.0);
                nb = select(nb, nb - params.count, nb > params.last);
                let keep = 1.0 - zeta;
                let spread = zeta * params.inv_count;
                let ki = min(u32(k), sectors - 1u);
                let nbi = min(u32(nb), sectors - 1u);
                best[ki] = max(best[ki], s2 * (keep * (1.0 - w) + spread));
                best[nbi] = max(best[nbi], s2 * (keep * w + spread));
                everywhere = max(everywhere, s2 * spread);
            }
        }
    }
    var sum = 0.0;
    for (var k = 0u; k < sectors; k += 1u) {
        sum += min(max(best[k], everywhere), 1.0);
    }
    ao[i] = clamp(1.0 - sum / f32(sectors), 0.0, 1.0);
}
