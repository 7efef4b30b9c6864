//! The pyramid of one part of a scene (a tile of an out-of-core bake), equal for that part's
//! points to the pyramid of the whole scene.
//!
//! A level's representative depends only on the points in its cell and on the lattice, which
//! comes from the scene's bounds, spacing and radius ([`SceneLattice`]). So a part that holds
//! its own points and every point within a `halo` of them (the "loaded" box) can make, itself,
//! every level whose cells near its points lie inside that box: the levels whose shell plus a
//! cell fits in the halo. The coarser levels have cells larger than any part; they are made
//! once for the whole scene by streaming every point through [`SceneReps`] (three passes, as
//! [`super::soft_nearest`] reads its members three times), and shared by all parts.
//!
//! Equal, not merely close: the near field is the points themselves within `near_radius`
//! (inside the halo), a part's own levels keep only cells wholly inside the loaded box (so every
//! representative is made from all of its cell's points, summed in input order as the whole
//! scene's are), and the estimator's result is a maximum over the candidates a point takes,
//! which does not depend on their order. The one difference is the scene levels' f64 sums, which
//! run in input order here and in the finest cells' order in [`super::represent`]: their last
//! bits, and now and then an f32 representative's, can differ.

use glam::{DVec3, Vec3};
use rayon::prelude::*;
use rustc_hash::FxHashMap;

use super::{
    face_weight, level_plans, level_shift, levels_of, near_band, near_radius, represent, top_cell,
    Band, Columns, LevelPlan, Pyramid, RadiusFade, Reps, ANCHOR_OFFSET,
};
use crate::index::{Grid, GridError, GridFrame};

/// Bytes a scene level's cell takes while the points stream through: its sums (72 bytes) and
/// key in a hash map of at most 7/8 load, with its control bytes.
pub const SCENE_CELL_BYTES: usize = 96;

/// Relative margin kept between what a part needs and its halo, against rounding.
const HALO_MARGIN: f32 = 1e-3;

/// The whole scene's lattice of levels and the split between the levels each part makes from
/// its own points (`local`, the finest) and those made once for the scene.
#[derive(Debug, Clone)]
pub struct SceneLattice {
    plans: Vec<LevelPlan>,
    /// The finest level's lattice over the whole scene (`None` without levels).
    frame: Option<GridFrame>,
    near_radius: f32,
    near_band: Band,
    spacing: f32,
    /// Levels `0..local` (finest first) are made by each part.
    local: usize,
}

impl SceneLattice {
    /// The lattice of a scene whose points lie in `[min, max]` (the f32 bounds the whole
    /// scene's pyramid would take), for parts that hold every point within `halo` of their own.
    /// Fails when the near field is wider than the halo.
    pub fn new(
        (min, max): (Vec3, Vec3),
        spacing: f32,
        radius: f32,
        halo: f32,
    ) -> Result<SceneLattice, GridError> {
        let near_radius = near_radius(spacing, radius)?;
        let usable = halo * (1.0 - HALO_MARGIN);
        if near_radius > usable {
            return Err(GridError::HaloTooSmall {
                halo,
                needed: near_radius,
            });
        }
        let reach = RadiusFade::of(radius).reach;
        let diag = (max - min).length().max(spacing);
        let plans = level_plans(diag, near_radius, reach);
        let anchor = min - Vec3::splat(ANCHOR_OFFSET * top_cell(diag, reach));
        let frame = match plans.first() {
            Some(finest) => Some(GridFrame::anchored(&[min, max], anchor, finest.cell)?),
            None => None,
        };
        // A cell within a shell of a part's point lies within shell + cell of the part (per
        // axis): inside the loaded box when that fits in the halo.
        let local = plans
            .iter()
            .take_while(|p| p.outer + p.cell * (1.0 + HALO_MARGIN) <= usable)
            .count();
        Ok(SceneLattice {
            plans,
            frame,
            near_radius,
            near_band: near_band(spacing, near_radius),
            spacing,
            local,
        })
    }

    /// The near field's radius (what the halo must cover at least).
    pub fn near_radius(&self) -> f32 {
        self.near_radius
    }

    /// How many levels there are, and how many of them each part makes itself.
    pub fn levels(&self) -> (usize, usize) {
        (self.plans.len(), self.local)
    }

    /// The finest scene level's cell (made by [`SceneReps`], not by the parts), if any: what
    /// bounds the scene levels' cells in memory.
    pub fn finest_scene_cell(&self) -> Option<f32> {
        self.plans.get(self.local).map(|p| p.cell)
    }

    /// The accumulators of the scene's own levels, to be given every point in input order
    /// once per pass ([`SceneReps::PASSES`]).
    pub fn scene_reps(&self) -> SceneReps {
        let levels = self.plans[self.local..]
            .iter()
            .map(|plan| {
                let shift = self.frame.as_ref().and_then(|f| level_shift(plan, f));
                SceneLevel {
                    plan: *plan,
                    shift,
                    inv_tau2: 1.0 / (self.spacing.max(plan.cell / 12.0) as f64).powi(2),
                    cells: FxHashMap::default(),
                }
            })
            .collect();
        SceneReps {
            frame: self.frame,
            levels,
            pass: 0,
        }
    }

    /// The pyramid of a part: `points` are every point of the scene inside `loaded` (the part's
    /// box widened by the halo on every side), in input order; `scene` is
    /// [`SceneReps::finish`]'s. For the points of the part, it offers what the whole scene's
    /// pyramid offers (module documentation).
    pub fn build_part(
        &self,
        points: Vec<Vec3>,
        loaded: (Vec3, Vec3),
        scene: &[Reps],
    ) -> Result<Pyramid, GridError> {
        let near = Grid::build(&points, self.near_radius)?;
        drop(points);
        let local = &self.plans[..self.local];
        let mut built = match self.frame {
            Some(frame) if !local.is_empty() => {
                let inside = |shift: u32, c: [i64; 3]| cell_inside(&frame, shift, c, loaded);
                let pts = near.sorted_positions();
                represent(pts, near.order(), frame, local, self.spacing, inside)?
            }
            _ => vec![(Vec::new(), Vec::new()); local.len()],
        };
        // Of the scene's levels, only the representatives some point of the loaded box can
        // take (within a shell's reach of it): the rest weigh nothing for the part's points.
        for (plan, (reps, strengths)) in self.plans[self.local..].iter().zip(scene) {
            let reach = Vec3::splat(plan.outer * (1.0 + HALO_MARGIN));
            let (lo, hi) = (loaded.0 - reach, loaded.1 + reach);
            built.push(
                reps.iter()
                    .zip(strengths)
                    .filter(|(q, _)| q.cmpge(lo).all() && q.cmple(hi).all())
                    .map(|(q, w)| (*q, *w))
                    .unzip(),
            );
        }
        let levels = levels_of(&self.plans, built, self.near_radius)?;
        Ok(Pyramid {
            near_columns: Columns::of(near.sorted_positions()),
            near,
            near_radius: self.near_radius,
            near_band: self.near_band,
            levels,
        })
    }
}

/// Whether the level cell at `coords` (the finest lattice's cells shifted by `shift`) lies
/// wholly inside `[lo, hi]`.
fn cell_inside(frame: &GridFrame, shift: u32, coords: [i64; 3], (lo, hi): (Vec3, Vec3)) -> bool {
    let size = frame.cell * (1u64 << shift) as f32;
    let corner = Vec3::from_array(coords.map(|c| c as f32));
    let a = frame.min + corner * size;
    let b = a + Vec3::splat(size);
    a.cmpge(lo).all() && b.cmple(hi).all()
}

/// One scene level's cells while the points stream through.
#[derive(Debug)]
struct SceneLevel {
    plan: LevelPlan,
    /// `None`: a level the lattice cannot hold (left out, as the whole scene's pyramid does).
    shift: Option<u32>,
    inv_tau2: f64,
    cells: FxHashMap<u64, CellSums>,
}

/// A cell's sums over its members (those of positive weight), pass by pass.
#[derive(Debug, Clone, Copy)]
struct CellSums {
    weight: f64,
    sum: DVec3,
    nearest: f64,
    total: f64,
    pos: DVec3,
}

/// The representatives of the scene's own levels (those no part makes), made from every point
/// of the scene in three streamed passes: the weighted centroid, the nearest member's distance
/// to it, the soft nearest ([`super::soft_nearest`]'s three readings of a cell's members).
#[derive(Debug)]
pub struct SceneReps {
    frame: Option<GridFrame>,
    levels: Vec<SceneLevel>,
    pass: usize,
}

impl SceneReps {
    /// Passes over every point that [`SceneReps::finish`] needs.
    pub const PASSES: usize = 3;

    /// Cells held so far, over every scene level (each about [`SCENE_CELL_BYTES`]).
    pub fn cells(&self) -> usize {
        self.levels.iter().map(|l| l.cells.len()).sum()
    }

    /// Whether there are levels to make at all (else the passes may be skipped).
    pub fn is_empty(&self) -> bool {
        self.levels.is_empty()
    }

    /// Takes some points of the current pass, in input order.
    pub fn add(&mut self, points: &[Vec3]) {
        let Some(frame) = self.frame else {
            return;
        };
        let pass = self.pass;
        self.levels.par_iter_mut().for_each(|level| {
            let Some(shift) = level.shift else {
                return;
            };
            let inv_cell = frame.inv_cell / (1u64 << shift) as f32;
            for &q in points {
                let coords = frame.cell_of(q).map(|x| x >> shift);
                let b = face_weight(q, frame.min, inv_cell, coords);
                if b <= 0.0 {
                    continue;
                }
                let [x, y, z] = coords.map(|c| c as u64);
                let key = z << 42 | y << 21 | x;
                level.add(pass, key, q, b);
            }
        });
    }

    /// Ends a pass over every point.
    pub fn next_pass(&mut self) {
        self.pass += 1;
    }

    /// The representatives and strengths of each scene level, coarser after finer (the
    /// levels [`SceneLattice::build_part`] adds after the part's own).
    pub fn finish(self) -> Vec<Reps> {
        self.levels.into_iter().map(SceneLevel::reps).collect()
    }
}

impl SceneLevel {
    #[inline]
    fn add(&mut self, pass: usize, key: u64, q: Vec3, b: f64) {
        let qd = q.as_dvec3();
        match pass {
            0 => {
                let s = self.cells.entry(key).or_insert(CellSums {
                    weight: 0.0,
                    sum: DVec3::ZERO,
                    nearest: f64::INFINITY,
                    total: 0.0,
                    pos: DVec3::ZERO,
                });
                s.weight += b;
                s.sum += qd * b;
            }
            1 => {
                if let Some(s) = self.cells.get_mut(&key) {
                    let m = s.sum / s.weight;
                    s.nearest = s.nearest.min((qd - m).length_squared());
                }
            }
            _ => {
                if let Some(s) = self.cells.get_mut(&key) {
                    let m = s.sum / s.weight;
                    let k = b * (-((qd - m).length_squared() - s.nearest) * self.inv_tau2).exp();
                    s.total += k;
                    s.pos += qd * k;
                }
            }
        }
    }

    fn reps(self) -> Reps {
        let mut cells: Vec<(u64, CellSums)> = self.cells.into_iter().collect();
        cells.sort_unstable_by_key(|(key, _)| *key);
        let lambda = self.plan.lambda;
        cells
            .into_iter()
            .filter(|(_, s)| s.weight > 0.0 && s.total > 0.0 && s.weight as f32 > 0.0)
            .map(|(_, s)| {
                (
                    (s.pos / s.total).as_vec3(),
                    (s.weight as f32).min(1.0) * lambda,
                )
            })
            .unzip()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A wavy sheet with a wall: points whose levels matter at every scale.
    fn scene(count: usize) -> Vec<Vec3> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        (0..count)
            .map(|i| {
                let (u, v): (f32, f32) = (rng.random(), rng.random());
                if i % 5 == 0 {
                    Vec3::new(0.3, v * 0.6, u * 2.0 - 1.0)
                } else {
                    Vec3::new(
                        u * 2.0 - 1.0,
                        (u * 5.0).sin() * (v * 3.0).cos() * 0.1,
                        v * 2.0 - 1.0,
                    )
                }
            })
            .collect()
    }

    /// Every candidate a part's point gets from the part's pyramid is one the whole scene's
    /// pyramid gives it, with the same weight, and the other way round: the part's own levels
    /// equal the scene's bit for bit, the scene levels within a rounding of the sums.
    #[test]
    fn a_part_offers_its_points_what_the_whole_scene_offers() {
        let pts = scene(60_000);
        let (spacing, radius) = (0.012, 0.9);
        let whole = Pyramid::build(&pts, spacing, radius).unwrap();
        let bounds = crate::geometry::bounds(&pts).unwrap();
        let halo = 0.35;
        let lattice = SceneLattice::new(bounds, spacing, radius, halo).unwrap();
        let (levels, local) = lattice.levels();
        assert!(
            local >= 2 && levels > local,
            "{local} of {levels} levels local"
        );
        let mut reps = lattice.scene_reps();
        for _ in 0..SceneReps::PASSES {
            for chunk in pts.chunks(7_000) {
                reps.add(chunk);
            }
            reps.next_pass();
        }
        let scene_levels = reps.finish();
        // The part: x below -0.2, and its loaded box.
        let part = (Vec3::new(-2.0, -2.0, -2.0), Vec3::new(-0.2, 2.0, 2.0));
        let loaded = (part.0 - Vec3::splat(halo), part.1 + Vec3::splat(halo));
        let inside = |p: Vec3, (lo, hi): (Vec3, Vec3)| p.cmpge(lo).all() && p.cmple(hi).all();
        let held: Vec<Vec3> = pts.iter().copied().filter(|p| inside(*p, loaded)).collect();
        let pyr = lattice.build_part(held, loaded, &scene_levels).unwrap();
        let candidates = |pyr: &Pyramid, p: Vec3| {
            let mut c = Vec::new();
            pyr.for_each_candidate(p, radius, |v, _, w| {
                let q = p + v;
                c.push([q.x, q.y, q.z, w])
            });
            c.sort_by(|a, b| a.partial_cmp(b).unwrap());
            c
        };
        let (mut same, mut close) = (0, 0);
        for p in pts.iter().copied().filter(|p| inside(*p, part)).step_by(97) {
            let (a, b) = (candidates(&whole, p), candidates(&pyr, p));
            if a == b {
                same += 1;
                continue;
            }
            assert_eq!(a.len(), b.len(), "at {p}");
            for (x, y) in a.iter().zip(&b) {
                let off = x
                    .iter()
                    .zip(y)
                    .map(|(u, v)| (u - v).abs())
                    .fold(0.0, f32::max);
                assert!(off < 1e-5, "at {p}: {x:?} against {y:?}");
            }
            close += 1;
        }
        // Measured: every sampled point identical (the scene levels' sums rarely round apart).
        assert!(
            same > 0 && close * 20 <= same,
            "{same} identical, {close} within rounding"
        );
    }

    /// A halo narrower than the near field is refused.
    #[test]
    fn a_halo_narrower_than_the_near_field_is_refused() {
        let bounds = (Vec3::ZERO, Vec3::ONE);
        let err = SceneLattice::new(bounds, 0.01, 0.5, 0.05).unwrap_err();
        assert!(matches!(err, GridError::HaloTooSmall { .. }), "{err}");
    }
}
