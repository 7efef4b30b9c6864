//! The tiles of an out-of-core bake: boxes of bricks, each holding few enough points with its
//! halo that one tile's bake fits the memory budget.
//!
//! The scene's box is cut into cubic bricks whose side is the halo; a tile is a box of bricks,
//! found by cutting the scene's bricks in two at the median along the longest side until every
//! tile with its ring of halo bricks holds at most the budget's points. A point belongs to the
//! tile of its brick (its core) and is loaded by every tile whose halo ring covers its brick.

use glam::Vec3;
use rustc_hash::FxHashMap;

/// A box of bricks, inclusive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct BrickBox {
    lo: [i64; 3],
    hi: [i64; 3],
}

impl BrickBox {
    fn contains(&self, b: [i64; 3]) -> bool {
        (0..3).all(|a| self.lo[a] <= b[a] && b[a] <= self.hi[a])
    }

    fn grown(&self, by: i64) -> BrickBox {
        BrickBox {
            lo: self.lo.map(|x| x - by),
            hi: self.hi.map(|x| x + by),
        }
    }
}

/// One tile: its bricks and its points.
#[derive(Debug, Clone)]
pub(super) struct Tile {
    bricks: BrickBox,
    /// Points whose brick is the tile's.
    pub core: u64,
    /// Points the tile loads: its own and its halo's.
    pub loaded: u64,
}

/// What a brick holds and who needs it.
#[derive(Debug, Clone, Default)]
struct Brick {
    points: u64,
    /// The tile whose core it is.
    core: u32,
    /// Every tile that loads it (its core tile among them).
    loaded_by: Vec<u32>,
}

/// Why no layout fits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct TooDense {
    /// The most points one brick and its halo hold.
    pub points: u64,
    pub brick: f32,
}

/// The tiles of a scene.
#[derive(Debug, Clone)]
pub(super) struct Layout {
    min: Vec3,
    brick: f32,
    inv_brick: f32,
    dims: [i64; 3],
    bricks: FxHashMap<u64, Brick>,
    pub tiles: Vec<Tile>,
}

/// The bricks of side `brick` over the box from `min` of extent `extent`, and which holds `p`.
#[derive(Debug, Clone, Copy)]
pub(super) struct Bricks {
    min: Vec3,
    brick: f32,
    inv_brick: f32,
    dims: [i64; 3],
}

impl Bricks {
    pub(super) fn new((min, max): (Vec3, Vec3), brick: f32) -> Bricks {
        let dims = ((max - min) / brick).floor().as_i64vec3() + 1;
        Bricks {
            min,
            brick,
            inv_brick: 1.0 / brick,
            dims: dims.to_array(),
        }
    }

    fn of(&self, p: Vec3) -> [i64; 3] {
        let c = (p - self.min) * self.inv_brick;
        let at = |x: f32, n: i64| (x.floor() as i64).clamp(0, n - 1);
        [
            at(c.x, self.dims[0]),
            at(c.y, self.dims[1]),
            at(c.z, self.dims[2]),
        ]
    }

    fn key(&self, [x, y, z]: [i64; 3]) -> u64 {
        ((z as u64 * self.dims[1] as u64) + y as u64) * self.dims[0] as u64 + x as u64
    }

    fn coords(&self, k: u64) -> [i64; 3] {
        let (nx, ny) = (self.dims[0] as u64, self.dims[1] as u64);
        [
            (k % nx) as i64,
            ((k / nx) % ny) as i64,
            (k / (nx * ny)) as i64,
        ]
    }

    /// Counts `points` into `counts` by brick.
    pub(super) fn count(&self, points: &[Vec3], counts: &mut FxHashMap<u64, u64>) {
        for p in points {
            *counts.entry(self.key(self.of(*p))).or_insert(0) += 1;
        }
    }
}

impl Layout {
    /// Tiles over the bricks counted in `counts`, each loading at most `max_loaded` points
    /// with its halo of one brick; [`TooDense`] when one brick and its ring already hold more.
    pub(super) fn plan(
        bricks: Bricks,
        counts: FxHashMap<u64, u64>,
        max_loaded: u64,
    ) -> Result<Layout, TooDense> {
        let occupied: Vec<([i64; 3], u64)> = counts
            .iter()
            .map(|(&k, &n)| (bricks.coords(k), n))
            .collect();
        let all = BrickBox {
            lo: [0; 3],
            hi: bricks.dims.map(|d| d - 1),
        };
        let mut boxes = Vec::new();
        split(&occupied, all, max_loaded, &mut boxes).map_err(|points| TooDense {
            points,
            brick: bricks.brick,
        })?;
        let mut map: FxHashMap<u64, Brick> = counts
            .into_iter()
            .map(|(k, points)| {
                (
                    k,
                    Brick {
                        points,
                        ..Brick::default()
                    },
                )
            })
            .collect();
        let mut tiles = Vec::with_capacity(boxes.len());
        for (t, b) in boxes.iter().enumerate() {
            let ring = b.grown(1);
            let (mut core, mut loaded) = (0, 0);
            for (&k, brick) in map.iter_mut() {
                let c = bricks.coords(k);
                if ring.contains(c) {
                    brick.loaded_by.push(t as u32);
                    loaded += brick.points;
                    if b.contains(c) {
                        brick.core = t as u32;
                        core += brick.points;
                    }
                }
            }
            tiles.push(Tile {
                bricks: *b,
                core,
                loaded,
            });
        }
        Ok(Layout {
            min: bricks.min,
            brick: bricks.brick,
            inv_brick: bricks.inv_brick,
            dims: bricks.dims,
            bricks: map,
            tiles,
        })
    }

    fn bricks(&self) -> Bricks {
        Bricks {
            min: self.min,
            brick: self.brick,
            inv_brick: self.inv_brick,
            dims: self.dims,
        }
    }

    /// The halo: every point within it of a tile's box (per axis) is loaded by the tile.
    pub(super) fn halo(&self) -> f32 {
        self.brick
    }

    /// The tile whose core holds `p` (a point of the scene the layout was planned over).
    pub(super) fn core_of(&self, p: Vec3) -> Option<u32> {
        let b = self.bricks();
        self.bricks.get(&b.key(b.of(p))).map(|brick| brick.core)
    }

    /// The tiles that load `p`.
    pub(super) fn loaded_by(&self, p: Vec3) -> &[u32] {
        let b = self.bricks();
        self.bricks
            .get(&b.key(b.of(p)))
            .map_or(&[], |brick| brick.loaded_by.as_slice())
    }

    /// The box tile `t` loads (its bricks and their ring), in scene coordinates: every point
    /// of the scene inside it is loaded.
    pub(super) fn loaded_box(&self, t: usize) -> (Vec3, Vec3) {
        let ring = self.tiles[t].bricks.grown(1);
        let corner = |c: [i64; 3]| self.min + Vec3::from_array(c.map(|x| x as f32)) * self.brick;
        (corner(ring.lo), corner(ring.hi.map(|x| x + 1)))
    }
}

/// Points of `occupied` bricks inside `b`.
fn points_in(occupied: &[([i64; 3], u64)], b: &BrickBox) -> u64 {
    occupied
        .iter()
        .filter(|(c, _)| b.contains(*c))
        .map(|(_, n)| n)
        .sum()
}

/// Cuts `b` until every box's ring holds at most `max` points; the boxes that hold points
/// go to `out`. `Err` with the points of a single brick's ring that holds more.
fn split(
    occupied: &[([i64; 3], u64)],
    b: BrickBox,
    max: u64,
    out: &mut Vec<BrickBox>,
) -> Result<(), u64> {
    let inside: Vec<([i64; 3], u64)> = occupied
        .iter()
        .copied()
        .filter(|(c, _)| b.grown(1).contains(*c))
        .collect();
    let own = points_in(&inside, &b);
    if own == 0 {
        return Ok(());
    }
    let loaded = points_in(&inside, &b.grown(1));
    if loaded <= max {
        out.push(b);
        return Ok(());
    }
    // The longest side in bricks; a single brick cannot be cut.
    let axis = (0..3).max_by_key(|&a| b.hi[a] - b.lo[a]).unwrap_or(0);
    if b.hi[axis] == b.lo[axis] {
        return Err(loaded);
    }
    // The cut where half the box's own points lie below (within the box, never empty).
    let mut along: Vec<(i64, u64)> = inside
        .iter()
        .filter(|(c, _)| b.contains(*c))
        .map(|(c, n)| (c[axis], *n))
        .collect();
    along.sort_unstable();
    let mut below = 0;
    let mut cut = b.lo[axis];
    for (x, n) in &along {
        if below + n > own / 2 && *x > b.lo[axis] {
            break;
        }
        below += n;
        cut = *x;
    }
    let cut = cut.clamp(b.lo[axis], b.hi[axis] - 1);
    let (mut first, mut second) = (b, b);
    first.hi[axis] = cut;
    second.lo[axis] = cut + 1;
    split(&inside, first, max, out)?;
    split(&inside, second, max, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every point has one core tile, which loads it; a tile loads every point within a halo
    /// of its box; no tile loads more than asked.
    #[test]
    fn tiles_cover_the_scene_within_the_budget() {
        let pts: Vec<Vec3> = (0..40_000)
            .map(|i| {
                let t = i as f32 * 0.618_034;
                Vec3::new(t.fract() * 4.0, (t * 7.3).fract(), (t * 1.7).sin() * 2.0)
            })
            .collect();
        let (min, max) = crate::geometry::bounds(&pts).unwrap();
        let bricks = Bricks::new((min, max), 0.25);
        let mut counts = FxHashMap::default();
        bricks.count(&pts, &mut counts);
        let layout = Layout::plan(bricks, counts, 12_000).unwrap();
        assert!(layout.tiles.len() >= 4, "{} tiles", layout.tiles.len());
        let mut loaded = vec![0u64; layout.tiles.len()];
        for p in &pts {
            let core = layout.core_of(*p).unwrap();
            let by = layout.loaded_by(*p);
            assert!(by.contains(&core));
            for &t in by {
                loaded[t as usize] += 1;
            }
            // Every tile whose halo box holds p loads it.
            for t in 0..layout.tiles.len() {
                let (lo, hi) = layout.loaded_box(t);
                let shrunk = (lo + Vec3::splat(1e-4), hi - Vec3::splat(1e-4));
                if p.cmpge(shrunk.0).all() && p.cmple(shrunk.1).all() {
                    assert!(by.contains(&(t as u32)), "{p} in tile {t}'s box");
                }
            }
        }
        for (t, tile) in layout.tiles.iter().enumerate() {
            assert_eq!(tile.loaded, loaded[t]);
            assert!(tile.loaded <= 12_000);
        }
        assert_eq!(layout.tiles.iter().map(|t| t.core).sum::<u64>(), 40_000);
    }

    /// A brick whose ring holds more than the budget is refused.
    #[test]
    fn a_brick_denser_than_the_budget_is_too_dense() {
        let pts = vec![Vec3::ZERO; 100];
        let bricks = Bricks::new((Vec3::ZERO, Vec3::ONE), 0.5);
        let mut counts = FxHashMap::default();
        bricks.count(&pts, &mut counts);
        let err = Layout::plan(bricks, counts, 50).unwrap_err();
        assert_eq!(err.points, 100);
    }
}
