//! The raycast estimator (SPEC section 3): K cosine-weighted rays per point up to distance r,
//! against the input triangles (mesh input) or against oriented disks ("splats") sized from
//! the local point spacing (point input), through a [`Bvh`] built once per bake.
//!
//! - **Rays.** A Hammersley set of K points mapped to the cosine-weighted hemisphere, shifted
//!   per point by a hash of (seed, point index) (a Cranley-Patterson rotation): stratified, so
//!   the error at K rays is well under the binomial `sqrt(AO (1 - AO) / K)` of plain random
//!   rays, decorrelated between neighbours, and deterministic for a seed whatever the threads.
//! - **Self-hits.** Origins move off the surface along the normal by a fraction of the scene's
//!   diagonal (triangles) or of the point's own splat radius (splats), and a point's own splat
//!   is skipped: both scale with the scene, so nothing depends on the unit of length. Splats
//!   centred below the origin's plane never count; of the others, those of the point's own
//!   sheet met within a splat radius are ignored, another sheet's count ([`SPLAT_T_MIN`],
//!   [`SPLAT_SHEET_COS`]).
//! - **AO** is the fraction of rays that reach distance r unblocked: with cosine-weighted
//!   directions that is the estimator of SPEC section 2's integral.

use glam::Vec3;
use rayon::prelude::*;

use crate::ao::AoError;
use crate::geometry::tangent_basis;
use crate::index::bvh4::OriginCut;
use crate::index::{Bvh, Bvh4, Grid, GridError};
use crate::progress::Observer;

/// Origin offset along the normal for mesh samples, as a fraction of the scene diagonal.
pub const TRIANGLE_OFFSET: f32 = 1e-5;
/// Origin offset along the normal for splats, as a fraction of the point's splat radius.
pub const SPLAT_OFFSET: f32 = 0.05;
/// Splat hits closer than this many splat radii (the point's own or the hit splat's, whichever
/// is larger) are ignored when the splat belongs to the point's own sheet
/// ([`SPLAT_SHEET_COS`]). Splats are larger than the spacing so that they close the surface,
/// which means that on a convex surface the neighbours' disks overlap the space just above the
/// point (at a height of about `radius^2 / 2R` for curvature radius R) and would block every
/// ray; nothing closer than the splat size is resolved by the samples anyway. A larger
/// neighbour (sparser samples beside a dense patch: radii vary by 4x on the airplane) sticks
/// out farther, so its own radius counts too: with the point's radius alone, 62 of the
/// airplane's 20 000 points came out dark on curved parts (AO 0.06 where the mesh gives 0.93;
/// largest error 0.87 -> 0.11 at 1024 rays, mean MAE of splats 0.0056 -> 0.0030).
///
/// At any distance, a splat whose centre lies below the ray origin's plane does not count.
/// The assumption: what lies above the plane is covered by splats centred above it, so a
/// disk centred below reaches above the plane either past the surface it samples (on a
/// convex edge, an overhang) or where others cover the surface too. Where they do not, what
/// is lost is a band less than the hit splat's radius above the plane (the foot of a wall
/// at a concave crease, seen by grazing rays whose cosine weight is small): the floor and
/// wall and the sphere's inside kept their errors to every digit of the bench. Counted
/// beyond the near distance, such overhangs darkened every convex edge (a cube seen from
/// outside: mean 0.990, darkest 0.86 where the truth is 1 everywhere; now 1 at every point)
/// and the airplane's curved parts (at 1024 rays MAE 0.0050 -> 0.0024, Spearman 0.912 ->
/// 0.985; bunny 0.0109 -> 0.0086, 0.985 -> 0.995).
pub const SPLAT_T_MIN: f32 = 1.0;
/// A near splat ([`SPLAT_T_MIN`]) still counts when it belongs to another sheet: its centre
/// lies above the ray origin along the point's normal (as for every splat that counts) and
/// its normal is more than 60 degrees from the point's (`|cos|` below this). Ignoring every
/// near hit left a point on the floor beside a wall (a concave crease) fully open: AO 1
/// where the closed form gives 0.5 (109 of the floor-and-wall scene's 8 880 evaluated points
/// off by more than 0.2). The own sheet's
/// splats have normals close to the point's, and a convex edge's other face lies below the
/// plane. Measured on the accuracy bench's cases at 256 rays: a 30-degree bound, or counting
/// any near splat whose centre is more than half a radius above the plane, also darkened
/// points of the bunny's bumpy base (largest error 0.36 -> 0.94); 60 degrees left the bunny,
/// the airplane and the spheres as they were. Left as a limitation: two parallel sheets facing
/// each other closer than a splat radius (a narrow slot) count as the point's own sheet.
pub const SPLAT_SHEET_COS: f32 = 0.5;
/// Splat radius = this times the distance to the `SPLAT_K`-th nearest neighbour: large enough
/// that a sampled surface has almost no holes for rays to leak through (under 1% uncovered for
/// a Poisson sampling), small enough not to stick out far past edges.
pub const SPLAT_SCALE: f32 = 1.2;
pub const SPLAT_K: usize = 4;
/// Points per parallel task (and per progress report).
const POINTS_PER_TASK: usize = 512;
/// Most rays per point.
pub const MAX_RAYS: usize = 65_536;

/// What rays can hit.
#[derive(Debug, Clone)]
pub(crate) enum Prims {
    /// Per triangle, in the BVH's leaf order: a vertex and two edges (Moller-Trumbore); the
    /// GPU reads these. `packets` holds the same triangles four to a packet for the CPU, one
    /// leaf per run of packets (the 4-wide tree's leaves point at packets, not triangles).
    Triangles {
        tri: Vec<[Vec3; 3]>,
        packets: Vec<Tri4>,
    },
    /// Per splat, in the BVH's leaf order: centre, unit normal, radius, and the point it
    /// belongs to (its index in the caller's order). `radius` keeps the caller's order too,
    /// for the ray origins.
    Splats {
        disk: Vec<(Vec3, Vec3, f32, u32)>,
        radius: Vec<f32>,
    },
}

/// A virtual infinite floor (the `ground` effect): the plane `up . x = height`, seen from above.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ground {
    pub up: Vec3,
    pub height: f32,
}

impl Ground {
    /// Whether the floor stops `origin + t dir` for some `0 < t < t_max` (it is seen from
    /// above only: a ray going up, or starting below it, passes).
    #[inline]
    pub fn stops(&self, origin: Vec3, dir: Vec3, t_max: f32) -> bool {
        let down = -dir.dot(self.up);
        down > 0.0 && {
            let t = (origin.dot(self.up) - self.height) / down;
            t > 0.0 && t < t_max
        }
    }
}

/// The occluders of a bake and their BVH.
#[derive(Debug, Clone)]
pub struct RayScene {
    /// The binary tree: the GPU kernel traverses its nodes.
    pub(crate) bvh: Bvh,
    /// The same tree collapsed 4-wide, over the same leaves: the CPU traverses it.
    pub(crate) bvh4: Bvh4,
    pub(crate) prims: Prims,
    pub(crate) diagonal: f32,
    pub ground: Option<Ground>,
}

/// The estimator's output, in the order of the points given.
#[derive(Debug, Clone, PartialEq)]
pub struct RayAo {
    pub ao: Vec<f32>,
    /// Mean unoccluded direction per point (unit), when asked for.
    pub bent_normals: Option<Vec<Vec3>>,
}

impl RayScene {
    /// The triangles of a mesh (indices into `positions`, checked).
    pub fn triangles(positions: &[Vec3], triangles: &[[u32; 3]]) -> Result<RayScene, AoError> {
        let n = positions.len();
        if let Some(t) = triangles
            .iter()
            .find(|t| t.iter().any(|&i| i as usize >= n))
        {
            return Err(AoError::BadParameter(format!(
                "triangle {t:?} refers past the {n} vertices"
            )));
        }
        let corner = |t: &[u32; 3], k: usize| positions[t[k] as usize];
        let bounds: Vec<(Vec3, Vec3)> = triangles
            .iter()
            .map(|t| {
                let (a, b, c) = (corner(t, 0), corner(t, 1), corner(t, 2));
                (a.min(b).min(c), a.max(b).max(c))
            })
            .collect();
        let bvh = Bvh::build(&bounds);
        let tri: Vec<[Vec3; 3]> = bvh
            .order
            .iter()
            .map(|&i| {
                let t = &triangles[i as usize];
                let a = corner(t, 0);
                [a, corner(t, 1) - a, corner(t, 2) - a]
            })
            .collect();
        let mut bvh4 = Bvh4::from_binary(&bvh);
        let mut packets = Vec::with_capacity(tri.len() / 2);
        bvh4.remap_leaves(|first, count| {
            let start = packets.len() as u32;
            let leaf = &tri[first as usize..(first + count) as usize];
            packets.extend(leaf.chunks(TRI4_WIDTH).map(Tri4::new));
            (start, packets.len() as u32 - start)
        });
        Ok(RayScene {
            bvh4,
            bvh,
            prims: Prims::Triangles { tri, packets },
            diagonal: crate::geometry::diagonal(positions),
            ground: None,
        })
    }

    /// The points' own splats: a disk per point, sized by [`splat_radii`] from the distance
    /// to its [`SPLAT_K`]-th nearest neighbour (what a bake of a point cloud traces against).
    pub fn own_splats(points: &[Vec3], normals: &[Vec3]) -> Result<RayScene, GridError> {
        let knn = crate::index::spacing::knn_grid(points, SPLAT_K + 1)?;
        let radii = splat_radii(points, &knn);
        Ok(RayScene::splats(points, normals, &radii))
    }

    /// Oriented disks at `points` with unit `normals` and the given radii.
    pub fn splats(points: &[Vec3], normals: &[Vec3], radii: &[f32]) -> RayScene {
        let bounds: Vec<(Vec3, Vec3)> = points
            .iter()
            .zip(normals)
            .zip(radii)
            .map(|((&c, &m), &r)| {
                // The exact box of a disk: half-extent r sqrt(1 - m_axis^2) per axis.
                let h = (Vec3::ONE - m * m).max(Vec3::ZERO).powf(0.5) * r;
                (c - h, c + h)
            })
            .collect();
        let bvh = Bvh::build(&bounds);
        let disk = bvh
            .order
            .iter()
            .map(|&i| {
                let i = i as usize;
                (points[i], normals[i], radii[i], i as u32)
            })
            .collect();
        RayScene {
            bvh4: Bvh4::from_binary(&bvh),
            bvh,
            prims: Prims::Splats {
                disk,
                radius: radii.to_vec(),
            },
            diagonal: crate::geometry::diagonal(points),
            ground: None,
        }
    }

    /// Primitives in the BVH.
    pub fn len(&self) -> usize {
        self.bvh.order.len()
    }

    pub fn is_empty(&self) -> bool {
        self.bvh.order.is_empty()
    }

    /// Nodes of the BVH.
    pub fn nodes(&self) -> usize {
        self.bvh.nodes.len()
    }

    pub fn is_mesh(&self) -> bool {
        matches!(self.prims, Prims::Triangles { .. })
    }

    /// Whether anything (but what `ignore` leaves out) blocks `origin + t dir` for
    /// `0 < t < t_max`. One ray, walked from the root: for a single query,
    /// and the reference the tests hold [`RayScene::occluded_n`] to (the estimator's rays go
    /// through that, from each point's cut).
    #[inline]
    pub fn occluded(&self, origin: Vec3, dir: Vec3, t_max: f32, ignore: &Ignore) -> bool {
        if self.ground.is_some_and(|g| g.stops(origin, dir, t_max)) {
            return true;
        }
        match &self.prims {
            Prims::Triangles { packets, .. } => {
                let ray = Ray4::new(origin, dir, t_max);
                self.bvh4.any_hit(origin, dir, t_max, |first, count| {
                    packets[first..first + count].iter().any(|p| p.hit(&ray))
                })
            }
            Prims::Splats { disk, .. } => self.bvh4.any_hit(origin, dir, t_max, |first, count| {
                disk[first..first + count].iter().any(|&(c, m, r, owner)| {
                    owner != ignore.skip && hit_disk(origin, dir, ignore, t_max, c, m, r)
                })
            }),
        }
    }
}

impl RayScene {
    /// The walk shared by every ray from `origin` up to `t_max` ([`Bvh4::origin_cut`]), for
    /// [`RayScene::occluded_n`].
    pub fn origin_cut(&self, origin: Vec3, t_max: f32, cut: &mut OriginCut) {
        self.bvh4.origin_cut(origin, t_max, cut);
    }

    /// [`RayScene::occluded`] for `N` rays from `cut`'s origin up to its `t_max`, traced
    /// together ([`Bvh4::any_hit_from`]: the walks of independent rays overlap in the core).
    #[inline]
    pub fn occluded_n<const N: usize>(
        &self,
        cut: &OriginCut,
        dirs: [Vec3; N],
        ignore: &Ignore,
    ) -> [bool; N] {
        let (origin, t_max) = (cut.origin(), cut.t_max());
        // The floor first: a ray it stops is not traced.
        let floored = dirs.map(|dir| self.ground.is_some_and(|g| g.stops(origin, dir, t_max)));
        let traced = floored.map(|f| !f);
        let hits = match &self.prims {
            Prims::Triangles { packets, .. } => {
                let ray4 = dirs.map(|d| Ray4::new(origin, d, t_max));
                self.bvh4
                    .any_hit_from(cut, dirs, traced, |k, first, count| {
                        packets[first..first + count]
                            .iter()
                            .any(|p| p.hit(&ray4[k]))
                    })
            }
            Prims::Splats { disk, .. } => {
                self.bvh4
                    .any_hit_from(cut, dirs, traced, |k, first, count| {
                        disk[first..first + count].iter().any(|&(c, m, r, owner)| {
                            owner != ignore.skip
                                && hit_disk(origin, dirs[k], ignore, t_max, c, m, r)
                        })
                    })
            }
        };
        std::array::from_fn(|k| floored[k] | hits[k])
    }
}

/// Rays of one point traced together by [`RayScene::occluded_n`] (measured with
/// `aobake bench rays`: 2 beats 1, 3, 4 and 8).
const RAYS_TOGETHER: usize = 2;

/// Triangles per packet.
const TRI4_WIDTH: usize = 4;

/// Four triangles as structure of arrays (`v0[axis][lane]`, likewise the edges), tested
/// against one ray in a single pass the compiler vectorises. Unused lanes are zero-area
/// triangles, which never hit.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C, align(16))]
pub(crate) struct Tri4 {
    v0: [[f32; TRI4_WIDTH]; 3],
    e1: [[f32; TRI4_WIDTH]; 3],
    e2: [[f32; TRI4_WIDTH]; 3],
}

/// A ray's components, ready for [`Tri4::hit`].
pub(crate) struct Ray4 {
    o: [f32; 3],
    d: [f32; 3],
    t_max: f32,
}

impl Ray4 {
    #[inline]
    fn new(o: Vec3, d: Vec3, t_max: f32) -> Ray4 {
        Ray4 {
            o: o.to_array(),
            d: d.to_array(),
            t_max,
        }
    }
}

impl Tri4 {
    /// Up to four triangles `[v0, e1, e2]`.
    fn new(tris: &[[Vec3; 3]]) -> Tri4 {
        let mut p = Tri4 {
            v0: [[0.0; TRI4_WIDTH]; 3],
            e1: [[0.0; TRI4_WIDTH]; 3],
            e2: [[0.0; TRI4_WIDTH]; 3],
        };
        for (l, [v0, e1, e2]) in tris.iter().take(TRI4_WIDTH).enumerate() {
            for a in 0..3 {
                p.v0[a][l] = v0[a];
                p.e1[a][l] = e1[a];
                p.e2[a][l] = e2[a];
            }
        }
        p
    }

    /// Whether the ray hits any of the four within `(0, t_max)`: [`moller_trumbore`] per lane,
    /// without branches, so the four lanes run as one.
    #[inline(always)]
    fn hit(&self, ray: &Ray4) -> bool {
        let mut any = false;
        for l in 0..TRI4_WIDTH {
            let v0 = [self.v0[0][l], self.v0[1][l], self.v0[2][l]];
            let e1 = [self.e1[0][l], self.e1[1][l], self.e1[2][l]];
            let e2 = [self.e2[0][l], self.e2[1][l], self.e2[2][l]];
            any |= moller_trumbore(ray.o, ray.d, ray.t_max, v0, e1, e2);
        }
        any
    }
}

#[inline(always)]
fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - b[1] * a[2],
        a[2] * b[0] - b[2] * a[0],
        a[0] * b[1] - b[0] * a[1],
    ]
}

#[inline(always)]
fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Moller-Trumbore as straight-line arithmetic: the one definition of a triangle hit, for the
/// scalar oracle and the packets alike (bit for bit the same result). The tests are combined
/// with `&`, not `&&` or `contains`, so that no branch breaks the four lanes apart.
#[allow(clippy::manual_range_contains)]
#[inline(always)]
fn moller_trumbore(
    o: [f32; 3],
    d: [f32; 3],
    t_max: f32,
    v0: [f32; 3],
    e1: [f32; 3],
    e2: [f32; 3],
) -> bool {
    let p = cross(d, e2);
    let det = dot(e1, p);
    let inv = 1.0 / det;
    let s = [o[0] - v0[0], o[1] - v0[1], o[2] - v0[2]];
    let u = dot(s, p) * inv;
    let q = cross(s, e1);
    let v = dot(d, q) * inv;
    let t = dot(e2, q) * inv;
    // Zero-area or edge-on triangles (det about 0) never hit: their area is zero. A NaN from
    // them fails every comparison below anyway.
    (det.abs() > f32::MIN_POSITIVE)
        & (u >= 0.0)
        & (u <= 1.0)
        & (v >= 0.0)
        & (u + v <= 1.0)
        & (t > 0.0)
        & (t < t_max)
}

#[cfg(test)]
fn hit_triangle(o: Vec3, d: Vec3, t_max: f32, v0: Vec3, e1: Vec3, e2: Vec3) -> bool {
    moller_trumbore(
        o.to_array(),
        d.to_array(),
        t_max,
        v0.to_array(),
        e1.to_array(),
        e2.to_array(),
    )
}

#[inline]
fn hit_disk(o: Vec3, d: Vec3, ignore: &Ignore, t_max: f32, c: Vec3, m: Vec3, r: f32) -> bool {
    // In a scene of own splats only (`t_min` > 0), a splat whose centre lies below the ray
    // origin's plane never counts (what lies above the plane is taken to be covered by splats
    // centred above it, SPLAT_T_MIN), which is known before the intersection.
    let own = ignore.t_min > 0.0;
    if own && (c - o).dot(ignore.normal) <= 0.0 {
        return false;
    }
    let denom = d.dot(m);
    if denom.abs() <= 1e-9 {
        return false;
    }
    let t = (c - o).dot(m) / denom;
    if !(t > 0.0 && t < t_max && (o + d * t - c).length_squared() <= r * r) {
        return false;
    }
    // A hit. Near means within the point's own splat radius or within the hit splat's,
    // whichever is larger; a near hit counts only on another sheet.
    !own || t > ignore.t_min.max(r * SPLAT_T_MIN) || m.dot(ignore.normal).abs() < SPLAT_SHEET_COS
}

/// Splat radii for a point cloud: [`SPLAT_SCALE`] times the distance to the [`SPLAT_K`]-th
/// nearest distinct neighbour, capped at four times the median so a stray point does not
/// become a wall.
pub fn splat_radii(points: &[Vec3], knn: &Grid) -> Vec<f32> {
    let order = knn.order();
    let sorted = knn.sorted_positions();
    let mut by_sorted: Vec<f32> = (0..sorted.len())
        .into_par_iter()
        .map_init(Vec::new, |out, j| {
            knn.knn(sorted[j], SPLAT_K, 0.0, out);
            out.last().map_or(0.0, |(d2, _)| d2.sqrt())
        })
        .collect();
    let mut radii = vec![0.0f32; points.len()];
    for (j, &i) in order.iter().enumerate() {
        radii[i as usize] = by_sorted[j];
    }
    let positive: Vec<f32> = {
        by_sorted.retain(|r| *r > 0.0);
        by_sorted
    };
    let median = if positive.is_empty() {
        (crate::geometry::diagonal(points) * 1e-3).max(f32::MIN_POSITIVE)
    } else {
        let mut v = positive;
        let mid = v.len() / 2;
        *v.select_nth_unstable_by(mid, f32::total_cmp).1
    };
    for r in &mut radii {
        let base = if *r > 0.0 { *r } else { median };
        *r = SPLAT_SCALE * base.min(4.0 * median);
    }
    radii
}

/// Van der Corput radical inverse in base 2.
#[inline]
pub(crate) fn radical_inverse(i: u32) -> f32 {
    (i.reverse_bits() as f64 / 4_294_967_296.0) as f32
}

/// A 64-bit mix (SplitMix64's finaliser): the per-point rotation of the ray set.
#[inline]
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The K cosine-weighted directions shared by every point, before a point's rotation: per ray
/// j, the stratified first coordinate `(j + 0.5) / K` and the azimuth of the radical inverse of
/// j as a unit vector. A point rotates the azimuths by one angle (its `rot.1` turn) with one
/// angle addition per ray, instead of a sine and a cosine per ray (they were a tenth of
/// raycast's time).
#[derive(Debug, Clone)]
pub struct RaySet {
    /// (first coordinate, cos, sin) per ray.
    base: Vec<[f32; 3]>,
}

impl RaySet {
    pub fn new(rays: usize) -> RaySet {
        RaySet {
            base: (0..rays).map(|j| ray_base(j, rays)).collect(),
        }
    }

    /// The rays' bases, for the GPU kernel (which rotates them the same way).
    pub(crate) fn bases(&self) -> &[[f32; 3]] {
        &self.base
    }

    /// Ray j of the point whose frame is `(n, t1, t2)`, turned by `turn`.
    #[inline]
    pub fn direction(&self, (n, t1, t2): (Vec3, Vec3, Vec3), j: usize, turn: Turn) -> Vec3 {
        rotated(self.base[j], (n, t1, t2), turn)
    }
}

#[inline]
fn ray_base(j: usize, rays: usize) -> [f32; 3] {
    let (s, c) = (std::f32::consts::TAU * radical_inverse(j as u32)).sin_cos();
    [(j as f32 + 0.5) / rays as f32, c, s]
}

/// A point's rotation of the ray set (see [`rotation`]), ready to apply: the shift of the
/// first coordinate, and the azimuth turn as a unit vector (one sine and cosine per point).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Turn {
    shift: f32,
    cos: f32,
    sin: f32,
}

impl Turn {
    #[inline]
    pub fn of(rot: (f32, f32)) -> Turn {
        let (sin, cos) = (std::f32::consts::TAU * rot.1).sin_cos();
        Turn {
            shift: rot.0,
            cos,
            sin,
        }
    }
}

#[inline]
fn rotated([base, c, s]: [f32; 3], (n, t1, t2): (Vec3, Vec3, Vec3), turn: Turn) -> Vec3 {
    let u1 = (base + turn.shift).fract();
    let r = u1.sqrt();
    let z = (1.0 - u1).max(0.0).sqrt();
    // cos and sin of (ray azimuth + point turn).
    let cos = c * turn.cos - s * turn.sin;
    let sin = s * turn.cos + c * turn.sin;
    (t1 * (r * cos) + t2 * (r * sin) + n * z).normalize_or(n)
}

/// The j-th of K cosine-weighted directions around `n`, rotated by `rot`: the same direction
/// as [`RaySet::direction`], without a table (for a few rays).
#[inline]
pub fn ray_direction(n: Vec3, t1: Vec3, t2: Vec3, j: usize, k: usize, rot: (f32, f32)) -> Vec3 {
    rotated(ray_base(j, k), (n, t1, t2), Turn::of(rot))
}

/// The per-point rotation of the ray set.
#[inline]
pub fn rotation(seed: u64, i: usize) -> (f32, f32) {
    let h = mix(seed ^ mix(i as u64 + 0x9e37_79b9_7f4a_7c15));
    (
        (h >> 40) as f32 / (1u64 << 24) as f32,
        ((h >> 16) & 0xff_ffff) as f32 / (1u64 << 24) as f32,
    )
}

/// Where point i's rays start and what they ignore: the one definition shared by the AO pass,
/// the ground effect and the GPU kernel's setup, so that all three trace the same rays.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RayFrame {
    pub origin: Vec3,
    pub n: Vec3,
    pub t1: Vec3,
    pub t2: Vec3,
    /// The per-point rotation of the ray set.
    pub rot: (f32, f32),
    /// The point's own splat (`u32::MAX`: none).
    pub skip: u32,
    /// The point's own splat radius times [`SPLAT_T_MIN`] (0 without own splats): when
    /// positive, splats centred below the origin's plane never count, and hits nearer than
    /// this or than the hit splat's radius are ignored when the splat belongs to the point's
    /// own sheet ([`Ignore`], [`SPLAT_SHEET_COS`]).
    pub t_min: f32,
}

impl RayFrame {
    /// What this point's rays do not count as hits.
    pub fn ignore(&self) -> Ignore {
        Ignore {
            skip: self.skip,
            t_min: self.t_min,
            normal: self.n,
        }
    }
}

/// What a ray does not count as a hit: primitive `skip` (a point's own splat) and, when
/// `t_min` > 0 (the point's splat radius), splats centred below the origin's plane along
/// `normal` at any distance, and splats met nearer than `t_min` or than their own radius that
/// belong to the point's own sheet, judged by their normal ([`SPLAT_T_MIN`],
/// [`SPLAT_SHEET_COS`]). A scene of splats that are not the traced points' own (other points,
/// or radii of another length) gets `t_min` 0 from [`RayScene::frame`]: every disk hit counts
/// then. `t_min` > 0 is what marks own splats, so [`SPLAT_T_MIN`] must stay positive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ignore {
    pub skip: u32,
    pub t_min: f32,
    pub normal: Vec3,
}

impl Ignore {
    /// Every hit counts.
    pub const NOTHING: Ignore = Ignore {
        skip: u32::MAX,
        t_min: 0.0,
        normal: Vec3::Z,
    };
}

impl RayScene {
    /// The splat radii in the points' order when the splats are these points' own (point i
    /// owns splat i), else `None` (triangles, or other points).
    pub(crate) fn own_splat_radii(&self, points: usize) -> Option<&[f32]> {
        match &self.prims {
            Prims::Splats { radius, .. } if radius.len() == points => Some(radius),
            _ => None,
        }
    }

    /// The frame of point `p` (index `i`, unit normal `n`); `own` from
    /// [`RayScene::own_splat_radii`].
    #[inline]
    pub(crate) fn frame(
        &self,
        own: Option<&[f32]>,
        i: usize,
        p: Vec3,
        n: Vec3,
        seed: u64,
    ) -> RayFrame {
        let (offset, skip, t_min) = match own {
            Some(r) => (r[i] * SPLAT_OFFSET, i as u32, r[i] * SPLAT_T_MIN),
            None => (self.diagonal * TRIANGLE_OFFSET, u32::MAX, 0.0),
        };
        let (t1, t2) = tangent_basis(n);
        RayFrame {
            origin: p + n * offset,
            n,
            t1,
            t2,
            rot: rotation(seed, i),
            skip,
            t_min,
        }
    }
}

/// The parameter checks of raycast, shared by the CPU and GPU paths.
pub(crate) fn check_params(
    rays: usize,
    radius: f32,
    points: usize,
    normals: usize,
) -> Result<(), AoError> {
    if !(1..=MAX_RAYS).contains(&rays) {
        return Err(AoError::BadParameter(format!(
            "rays must be in 1..={MAX_RAYS}, got {rays}"
        )));
    }
    if radius.is_nan() || radius <= 0.0 {
        return Err(AoError::BadParameter(format!(
            "raycast needs a positive radius, got {radius}"
        )));
    }
    if normals != points {
        return Err(AoError::BadParameter(format!(
            "{normals} normals for {points} points"
        )));
    }
    Ok(())
}

/// Where rays start and how they go: `rays` rays from each of `points` (unit `normals`), up to
/// `radius` (may be inf), their directions rotated per point from `seed`. For a splat scene
/// built from these same points, `points[i]` owns splat i.
#[derive(Debug, Clone, Copy)]
pub struct RayJob<'a> {
    pub points: &'a [Vec3],
    pub normals: &'a [Vec3],
    pub radius: f32,
    pub rays: usize,
    pub seed: u64,
}

/// Raycast AO of the job's points against `scene`; their mean open directions too when
/// `want_bent`.
pub fn raycast_ao(
    scene: &RayScene,
    job: &RayJob<'_>,
    want_bent: bool,
    observer: &dyn Observer,
) -> Result<RayAo, AoError> {
    let RayJob {
        points,
        normals,
        radius,
        rays,
        seed,
    } = *job;
    check_params(rays, radius, points.len(), normals.len())?;
    let own = scene.own_splat_radii(points.len());
    let set = RaySet::new(rays);
    let order = spatial_order(points);
    let tasks = points.len().div_ceil(POINTS_PER_TASK);
    let done = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<Vec<(f32, Vec3)>> = (0..tasks)
        .into_par_iter()
        .map(|task| {
            if observer.cancelled() {
                return Err(AoError::Cancelled);
            }
            let range = task * POINTS_PER_TASK..((task + 1) * POINTS_PER_TASK).min(points.len());
            let mut out = Vec::with_capacity(range.len());
            let mut cut = OriginCut::default();
            for &i in &order[range] {
                let i = i as usize;
                let f = scene.frame(own, i, points[i], normals[i], seed);
                let mut open = 0usize;
                let mut bent = Vec3::ZERO;
                let turn = Turn::of(f.rot);
                let frame = (f.n, f.t1, f.t2);
                scene.origin_cut(f.origin, radius, &mut cut);
                let mut count = |d: Vec3, hit: bool| {
                    if !hit {
                        open += 1;
                        bent += d;
                    }
                };
                let together = rays / RAYS_TOGETHER * RAYS_TOGETHER;
                for j in (0..together).step_by(RAYS_TOGETHER) {
                    let dirs: [Vec3; RAYS_TOGETHER] =
                        std::array::from_fn(|k| set.direction(frame, j + k, turn));
                    let hits = scene.occluded_n(&cut, dirs, &f.ignore());
                    dirs.into_iter().zip(hits).for_each(|(d, h)| count(d, h));
                }
                for j in together..rays {
                    let d = set.direction(frame, j, turn);
                    let [hit] = scene.occluded_n(&cut, [d], &f.ignore());
                    count(d, hit);
                }
                out.push((open as f32 / rays as f32, bent.normalize_or(f.n)));
            }
            let finished = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            observer.progress(finished as f32 / tasks.max(1) as f32);
            Ok(out)
        })
        .collect::<Result<_, _>>()?;
    let mut flat = vec![(0.0, Vec3::ZERO); points.len()];
    for (&i, r) in order.iter().zip(results.into_iter().flatten()) {
        flat[i as usize] = r;
    }
    Ok(RayAo {
        ao: flat.iter().map(|r| r.0).collect(),
        bent_normals: want_bent.then(|| flat.iter().map(|r| r.1).collect()),
    })
}

/// The points' indices in the order of the cells of a grid (a 64th of the diagonal) that
/// holds them: a point's rays then walk much of the tree its predecessor's walked, which is
/// still in cache (measured with `aobake bench rays`: 3 to 5% faster on the bunny, whose
/// samples come in random order). Input order when no such grid can be built (no extent).
fn spatial_order(points: &[Vec3]) -> Vec<u32> {
    let cell = crate::geometry::diagonal(points) / 64.0;
    Grid::build(points, cell).map_or_else(
        |_| (0..points.len() as u32).collect(),
        |grid| grid.order().to_vec(),
    )
}

/// For the `ground` effect: per point, the fraction of the AO pass's rays that the geometry
/// let through but the floor `ground` stops within `radius` (same rays: same seed, same
/// rotation, same origins).
pub fn floor_losses(
    scene: &RayScene,
    job: &RayJob<'_>,
    ground: Ground,
    observer: &dyn Observer,
) -> Result<Vec<f32>, AoError> {
    let RayJob {
        points,
        normals,
        radius,
        rays,
        seed,
    } = *job;
    let own = scene.own_splat_radii(points.len());
    let set = RaySet::new(rays);
    let tasks = points.len().div_ceil(POINTS_PER_TASK);
    let out: Vec<Vec<f32>> = (0..tasks)
        .into_par_iter()
        .map(|task| {
            if observer.cancelled() {
                return Err(AoError::Cancelled);
            }
            let range = task * POINTS_PER_TASK..((task + 1) * POINTS_PER_TASK).min(points.len());
            let (mut cut, mut floored) = (OriginCut::default(), Vec::with_capacity(rays));
            Ok(range
                .map(|i| {
                    let f = scene.frame(own, i, points[i], normals[i], seed);
                    let turn = Turn::of(f.rot);
                    // The rays the floor stops, traced against the geometry as the AO pass
                    // traces them: two at a time from the point's cut.
                    floored.clear();
                    floored.extend(
                        (0..rays)
                            .map(|j| set.direction((f.n, f.t1, f.t2), j, turn))
                            .filter(|&d| ground.stops(f.origin, d, radius)),
                    );
                    scene.origin_cut(f.origin, radius, &mut cut);
                    let mut lost = 0usize;
                    let mut together = floored.chunks_exact(RAYS_TOGETHER);
                    for chunk in together.by_ref() {
                        let dirs: [Vec3; RAYS_TOGETHER] = std::array::from_fn(|k| chunk[k]);
                        let hits = scene.occluded_n(&cut, dirs, &f.ignore());
                        lost += hits.iter().filter(|h| !**h).count();
                    }
                    for &d in together.remainder() {
                        let [hit] = scene.occluded_n(&cut, [d], &f.ignore());
                        lost += usize::from(!hit);
                    }
                    lost as f32 / rays as f32
                })
                .collect())
        })
        .collect::<Result<_, _>>()?;
    Ok(out.into_iter().flatten().collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The near-splat rule, splat by splat, for a point on a floor (normal +Y, own splat radius
    /// 0.1, origin lifted by [`SPLAT_OFFSET`]): each ray does hit its disk (checked with
    /// nothing ignored), and the rule keeps only the other sheet's near hit. Fails when the
    /// side-of-plane test or the normal test is dropped, or near is the point's radius alone.
    #[test]
    fn splats_count_above_the_plane_and_near_ones_only_on_another_sheet() {
        let n = Vec3::Y;
        let o = n * (0.1 * SPLAT_OFFSET);
        let ignore = Ignore {
            skip: u32::MAX,
            t_min: 0.1 * SPLAT_T_MIN,
            normal: n,
        };
        let cases = [
            // The floor's own neighbour, coplanar: ignored.
            (
                "floor",
                Vec3::new(1.0, -0.1, 0.0),
                Vec3::new(0.05, 0.0, 0.0),
                Vec3::Y,
                0.1,
                false,
            ),
            // A wall beside the point (normal -X), centre above the floor: counts.
            (
                "wall",
                Vec3::new(1.0, 0.1, 0.0),
                Vec3::new(0.03, 0.04, 0.0),
                -Vec3::X,
                0.1,
                true,
            ),
            // The other face below a convex edge (normal +X), centre below the floor: ignored.
            (
                "edge",
                Vec3::new(1.0, -0.05, 0.0),
                Vec3::new(0.03, -0.04, 0.0),
                Vec3::X,
                0.1,
                false,
            ),
            // A concave bowl's neighbour, above the plane but tilted 11 degrees: ignored.
            (
                "bowl",
                Vec3::new(1.0, 0.05, 0.0),
                Vec3::new(0.06, 0.01, 0.0),
                Vec3::new(-0.2, 1.0, 0.0).normalize(),
                0.1,
                false,
            ),
            // A larger neighbour's disk met beyond the point's radius but within its own
            // (radius 0.4, hit at t ~ 0.2): near, its own sheet, ignored.
            (
                "large",
                Vec3::new(1.0, -0.025, 0.0),
                Vec3::new(0.3, 0.0, 0.0),
                Vec3::Y,
                0.4,
                false,
            ),
            // Far (t ~ 1, ten radii): a convex edge's other face (normal +X), centre below the
            // plane, met where its disk sticks out above the plane: an overhang, ignored.
            (
                "overhang",
                Vec3::new(1.0, 0.01, 0.0),
                Vec3::new(1.0, -0.05, 0.0),
                Vec3::X,
                0.1,
                false,
            ),
            // Far: a wall (normal -X), centre above the plane: counts.
            (
                "far wall",
                Vec3::new(1.0, 0.01, 0.0),
                Vec3::new(1.0, 0.05, 0.0),
                -Vec3::X,
                0.1,
                true,
            ),
            // Far: the far side of a concave bowl, nearly the point's own orientation, centre
            // above the plane: counts (the near rule is for near hits only).
            (
                "far bowl",
                Vec3::new(1.0, 0.2, 0.0),
                Vec3::new(1.0, 0.205, 0.0),
                Vec3::new(-0.3, 1.0, 0.0).normalize(),
                0.1,
                true,
            ),
        ];
        for (name, d, c, m, r, counts) in cases {
            let d = d.normalize();
            assert!(
                hit_disk(o, d, &Ignore::NOTHING, 10.0, c, m, r),
                "{name}: misses"
            );
            assert_eq!(hit_disk(o, d, &ignore, 10.0, c, m, r), counts, "{name}");
        }
    }

    fn quad(lo: Vec3, u: Vec3, v: Vec3) -> ([Vec3; 4], [[u32; 3]; 2]) {
        ([lo, lo + u, lo + u + v, lo + v], [[0, 1, 2], [0, 2, 3]])
    }

    #[test]
    fn the_directions_are_cosine_weighted() {
        // E[cos] under cosine weighting is 2/3; E[cos^2] = 1/2.
        let n = Vec3::new(0.2, 0.9, -0.3).normalize();
        let (t1, t2) = tangent_basis(n);
        let k = 4096;
        let (mut c1, mut c2) = (0.0f64, 0.0f64);
        for j in 0..k {
            let d = ray_direction(n, t1, t2, j, k, rotation(7, 3));
            assert!((d.length() - 1.0).abs() < 1e-5 && d.dot(n) >= 0.0);
            c1 += d.dot(n) as f64;
            c2 += (d.dot(n) as f64).powi(2);
        }
        assert!(
            (c1 / k as f64 - 2.0 / 3.0).abs() < 2e-3,
            "{}",
            c1 / k as f64
        );
        assert!((c2 / k as f64 - 0.5).abs() < 2e-3);
    }

    /// `n` random triangles in the unit cube, each shrunk around its first corner so the
    /// scene is not a solid wall: vertices, triangles, and every triangle as `[v0, e1, e2]`
    /// in the caller's order (for the oracle that tests them all, straight from the
    /// vertices).
    #[allow(clippy::type_complexity)]
    fn small_random_triangles(
        rng: &mut rand_chacha::ChaCha8Rng,
        n: u32,
    ) -> (Vec<Vec3>, Vec<[u32; 3]>, Vec<[Vec3; 3]>) {
        use rand::Rng;
        let verts: Vec<Vec3> = (0..3 * n)
            .map(|_| Vec3::new(rng.random(), rng.random(), rng.random()))
            .collect();
        let verts: Vec<Vec3> = verts
            .chunks(3)
            .flat_map(|c| [c[0], c[0] + (c[1] - c[0]) * 0.2, c[0] + (c[2] - c[0]) * 0.2])
            .collect();
        let tris: Vec<[u32; 3]> = (0..n).map(|t| [3 * t, 3 * t + 1, 3 * t + 2]).collect();
        let all = tris
            .iter()
            .map(|t| {
                let a = verts[t[0] as usize];
                [a, verts[t[1] as usize] - a, verts[t[2] as usize] - a]
            })
            .collect();
        (verts, tris, all)
    }

    /// A brute-force oracle (every triangle, no BVH) equals the BVH path.
    #[test]
    fn bvh_equals_every_triangle() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let (verts, tris, all) = small_random_triangles(&mut rng, 200);
        let scene = RayScene::triangles(&verts, &tris).unwrap();
        let mut hits = 0;
        for _ in 0..3000 {
            let o = Vec3::new(rng.random(), rng.random(), rng.random());
            let d = Vec3::new(
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
            )
            .normalize();
            let t_max = if rng.random::<bool>() {
                f32::INFINITY
            } else {
                rng.random()
            };
            let want = all
                .iter()
                .any(|&[v0, e1, e2]| hit_triangle(o, d, t_max, v0, e1, e2));
            assert_eq!(scene.occluded(o, d, t_max, &Ignore::NOTHING), want);
            hits += want as usize;
        }
        assert!(hits > 300 && hits < 2700, "{hits}");
    }

    /// Rays traced together (two walks interleaved, from the cut of their origin:
    /// [`RayScene::occluded_n`]) against every triangle, and against the same rays traced
    /// alone from the root, with the ground effect's floor (which stops some rays before they
    /// are traced) and with splats. Origins lie inside the scene's boxes, so the cuts open
    /// nodes.
    #[test]
    fn rays_traced_together_equal_every_triangle_and_rays_alone() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
        let (verts, tris, all) = small_random_triangles(&mut rng, 300);
        let mut mesh = RayScene::triangles(&verts, &tris).unwrap();
        let normals: Vec<Vec3> = (0..verts.len())
            .map(|_| {
                Vec3::new(
                    rng.random::<f32>() - 0.5,
                    rng.random(),
                    rng.random::<f32>() - 0.5,
                )
                .normalize()
            })
            .collect();
        let splats = RayScene::splats(&verts, &normals, &vec![0.02; verts.len()]);
        let ray = |rng: &mut rand_chacha::ChaCha8Rng| {
            Vec3::new(
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
            )
            .normalize()
        };
        let (mut hit, mut open) = (0, 0);
        for ground in [None, Some(0.3)] {
            mesh.ground = ground.map(|height| Ground {
                up: Vec3::Y,
                height,
            });
            for q in 0..2000 {
                let o = Vec3::new(rng.random(), rng.random(), rng.random());
                let dirs = [ray(&mut rng), ray(&mut rng)];
                let t_max = if q % 3 == 0 {
                    f32::INFINITY
                } else {
                    rng.random()
                };
                let mut cut = OriginCut::default();
                mesh.origin_cut(o, t_max, &mut cut);
                let together = mesh.occluded_n(&cut, dirs, &Ignore::NOTHING);
                for (k, d) in dirs.into_iter().enumerate() {
                    let floor = ground.is_some_and(|h| d.y < 0.0 && (o.y - h) / -d.y < t_max);
                    let want = (floor && o.y > ground.unwrap_or(0.0))
                        || all
                            .iter()
                            .any(|&[v0, e1, e2]| hit_triangle(o, d, t_max, v0, e1, e2));
                    assert_eq!(together[k], want, "ray {q}.{k}");
                    assert_eq!(mesh.occluded(o, d, t_max, &Ignore::NOTHING), want);
                    if want {
                        hit += 1;
                    } else {
                        open += 1;
                    }
                }
                let ignore = Ignore {
                    skip: rng.random_range(0..verts.len() as u32),
                    t_min: 0.001,
                    normal: ray(&mut rng),
                };
                splats.origin_cut(o, t_max, &mut cut);
                let together = splats.occluded_n(&cut, dirs, &ignore);
                for (k, d) in dirs.into_iter().enumerate() {
                    assert_eq!(together[k], splats.occluded(o, d, t_max, &ignore));
                }
            }
        }
        // Both answers are common, so a walk that always misses or always hits would fail.
        assert!(hit > 1000 && open > 1000, "{hit} hit, {open} open");
    }

    /// The 4-wide tree and the triangle packets against every triangle, on the rays that
    /// break traversals: aimed exactly at shared vertices and edges of a tessellated grid,
    /// grazing along its plane, axis-aligned, and ending just short of or just past it.
    #[test]
    fn packets_equal_every_triangle_on_edges_vertices_and_grazing_rays() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(23);
        // A 24 x 24 grid of unit squares in z = 0, two triangles each, plus a tilted copy.
        let n = 24u32;
        let mut verts = Vec::new();
        for tilt in [0.0f32, 0.7] {
            for j in 0..=n {
                for i in 0..=n {
                    let (x, y) = (i as f32, j as f32);
                    verts.push(Vec3::new(x, y, tilt * x + 5.0 * tilt));
                }
            }
        }
        let mut tris = Vec::new();
        for base in [0, (n + 1) * (n + 1)] {
            for j in 0..n {
                for i in 0..n {
                    let a = base + j * (n + 1) + i;
                    tris.push([a, a + 1, a + n + 2]);
                    tris.push([a, a + n + 2, a + n + 1]);
                }
            }
        }
        let scene = RayScene::triangles(&verts, &tris).unwrap();
        let all: Vec<[Vec3; 3]> = tris
            .iter()
            .map(|t| {
                let a = verts[t[0] as usize];
                [a, verts[t[1] as usize] - a, verts[t[2] as usize] - a]
            })
            .collect();
        let (mut checked, mut hits) = (0, 0);
        for q in 0..6000 {
            let i = rng.random_range(0..=n) as f32;
            let j = rng.random_range(0..=n) as f32;
            // Targets on vertices, on edge midpoints (horizontal, vertical, diagonal), or
            // anywhere.
            let target = match q % 5 {
                0 => Vec3::new(i, j, 0.0),
                1 => Vec3::new(i + 0.5, j, 0.0),
                2 => Vec3::new(i, j + 0.5, 0.0),
                3 => Vec3::new(i + 0.5, j + 0.5, 0.0),
                _ => Vec3::new(
                    rng.random::<f32>() * n as f32,
                    rng.random::<f32>() * n as f32,
                    0.0,
                ),
            };
            let (o, d) = match q % 3 {
                // From above or below, at any angle.
                0 => {
                    let o = target
                        + Vec3::new(
                            rng.random::<f32>() - 0.5,
                            rng.random::<f32>() - 0.5,
                            if rng.random::<bool>() { 1.0 } else { -1.0 },
                        ) * 3.0;
                    (o, (target - o).normalize())
                }
                // Straight down the z axis (zero x and y components).
                1 => (target + Vec3::Z * 2.0, -Vec3::Z),
                // Grazing: in or just above the plane.
                _ => {
                    let lift = [0.0, 1e-6, 1e-3][q % 3];
                    let o = target + Vec3::new(-3.0, -2.0, lift);
                    (o, (target + Vec3::new(0.0, 0.0, lift) - o).normalize())
                }
            };
            let dist = (target - o).length();
            let t_max = match q % 4 {
                0 => f32::INFINITY,
                1 => dist * (1.0 - 1e-6),
                2 => dist * (1.0 + 1e-6),
                _ => dist * 2.0,
            };
            let want = all
                .iter()
                .any(|&[v0, e1, e2]| hit_triangle(o, d, t_max, v0, e1, e2));
            assert_eq!(
                scene.occluded(o, d, t_max, &Ignore::NOTHING),
                want,
                "ray {q}: {o} {d} {t_max}"
            );
            checked += 1;
            hits += want as usize;
        }
        assert!(
            hits > checked / 5 && hits < checked * 4 / 5,
            "{hits} of {checked}"
        );
    }

    /// The ground effect's losses (rays the floor stops and the geometry let through), traced
    /// from each point's cut two at a time, equal the count over the same rays traced one by
    /// one from the root; points above and below a wall of triangles that hides part of the
    /// floor, with an odd and an even number of rays.
    #[test]
    fn floor_losses_equal_the_rays_traced_one_by_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(31);
        let (w, wt) = quad(
            Vec3::new(0.0, 0.2, -1.0),
            Vec3::new(0.0, 0.0, 2.0),
            Vec3::new(0.0, 1.0, 0.0),
        );
        let scene = RayScene::triangles(&w, &wt).unwrap();
        let ground = Ground {
            up: Vec3::Y,
            height: 0.0,
        };
        let pts: Vec<Vec3> = (0..200)
            .map(|_| {
                Vec3::new(
                    rng.random::<f32>() - 0.7,
                    rng.random(),
                    rng.random::<f32>() - 0.5,
                )
            })
            .collect();
        let normals: Vec<Vec3> = pts
            .iter()
            .map(|_| {
                Vec3::new(rng.random::<f32>() - 0.5, -0.3, rng.random::<f32>() - 0.5).normalize()
            })
            .collect();
        for rays in [7usize, 64] {
            let got = floor_losses(
                &scene,
                &RayJob {
                    points: &pts,
                    normals: &normals,
                    radius: 1.5,
                    rays,
                    seed: 3,
                },
                ground,
                &crate::progress::Silent,
            )
            .unwrap();
            let set = RaySet::new(rays);
            let mut some = 0;
            for (i, (&p, &n)) in pts.iter().zip(&normals).enumerate() {
                let f = scene.frame(None, i, p, n, 3);
                let turn = Turn::of(f.rot);
                let lost = (0..rays)
                    .filter(|&j| {
                        let d = set.direction((f.n, f.t1, f.t2), j, turn);
                        ground.stops(f.origin, d, 1.5)
                            && !scene.occluded(f.origin, d, 1.5, &Ignore::NOTHING)
                    })
                    .count();
                assert_eq!(got[i], lost as f32 / rays as f32, "point {i}, {rays} rays");
                some += usize::from(lost > 0 && lost < rays);
            }
            // The wall hides part of the floor from many points: the count is not trivial.
            assert!(some > 20, "{some}");
        }
    }

    /// Floor and wall meshes: raycast against the mesh matches the closed form of SPEC 2.
    #[test]
    fn floor_beside_a_wall_matches_the_closed_form() {
        let big = 1000.0;
        let (f, ft) = quad(
            Vec3::new(-big, 0.0, -big),
            Vec3::new(2.0 * big, 0.0, 0.0),
            Vec3::new(0.0, 0.0, 2.0 * big),
        );
        let (w, wt) = quad(
            Vec3::new(0.0, 0.0, -big),
            Vec3::new(0.0, 0.0, 2.0 * big),
            Vec3::new(0.0, big, 0.0),
        );
        let mut verts = f.to_vec();
        verts.extend(w);
        let mut tris = ft.to_vec();
        tris.extend(wt.iter().map(|t| t.map(|i| i + 4)));
        let scene = RayScene::triangles(&verts, &tris).unwrap();
        let r = 1.0f32;
        let pts: Vec<Vec3> = (0..50)
            .map(|i| Vec3::new(-(i as f32) * 0.025 - 0.001, 0.0, 0.3))
            .collect();
        let normals = vec![Vec3::Y; pts.len()];
        let got = raycast_ao(
            &scene,
            &RayJob {
                points: &pts,
                normals: &normals,
                radius: r,
                rays: 1024,
                seed: 1,
            },
            false,
            &crate::progress::Silent,
        )
        .unwrap();
        let mut err = 0.0;
        for (p, ao) in pts.iter().zip(&got.ao) {
            let a = (-p.x / r).min(1.0);
            let want = 1.0 - (a.acos() - a * (1.0 - a * a).sqrt()) / std::f32::consts::PI;
            err += (ao - want).abs();
        }
        assert!(
            err / (pts.len() as f32) < 0.01,
            "MAE {}",
            err / pts.len() as f32
        );
    }
}
