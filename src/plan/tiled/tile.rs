//! One tile's work: its normals (pass one) and its AO (pass two), over the points it loads.

use glam::Vec3;
use rustc_hash::FxHashMap;

use super::files::{PointResult, TilePoints};
use super::OutOfCoreError;
use crate::ao::horizon::horizon_ao_of;
use crate::backend::{Backend, Cpu, PcaNormals};
use crate::index::grid::to_input_order;
use crate::index::pyramid::{Reps, SceneLattice};
use crate::index::spacing;
use crate::normals::orient::{orient_on_graph, NeighbourGraph};
use crate::progress::Silent;

/// What the normals pass learns from one tile.
#[derive(Debug, Default)]
pub(super) struct TileNormals {
    /// The tile's own points' normals, oriented, in input order.
    pub normals: Vec<Vec3>,
    /// Whether the tile's normals were turned over to agree with the tiles before it.
    pub turned: bool,
}

/// Spacing queries of a tile: the distance to the nearest point at a positive distance, for
/// the tile's own points at the spacing's stride; those farther than the halo may have their
/// nearest point outside the tile and are measured against the whole scene later.
#[derive(Debug, Default)]
pub(super) struct SpacingQueries {
    pub distances: Vec<f32>,
    /// (input index, position) of the queries the tile cannot answer.
    pub open: Vec<(u64, Vec3)>,
}

impl SpacingQueries {
    /// The queries of `tile` over a grid of its points (`grid.order()` indexes `tile`).
    pub(super) fn ask(
        &mut self,
        tile: &TilePoints,
        grid: &crate::index::Grid,
        stride: u64,
        halo: f32,
    ) {
        let sorted = grid.sorted_positions();
        let mut asked: Vec<(u64, f32, Vec3)> = Vec::new();
        for (j, &i) in grid.order().iter().enumerate() {
            let i = i as usize;
            if tile.core[i] && tile.index[i].is_multiple_of(stride) {
                let p = sorted[j];
                let d = spacing::nearest_positive(grid, p).unwrap_or(f32::INFINITY);
                asked.push((tile.index[i], d, p));
            }
        }
        for (index, d, p) in asked {
            if d < halo {
                self.distances.push(d);
            } else {
                self.open.push((index, p));
            }
        }
    }
}

/// Oriented normals kept at a stride of the input order, from the tiles done so far: a new
/// tile turns its normals over when they disagree with these on its halo.
#[derive(Debug, Default)]
pub(super) struct Agreement {
    pub stride: u64,
    pub kept: FxHashMap<u64, Vec3>,
}

impl Agreement {
    /// Turns `normals` (of `tile`'s points, input order) over when more of the kept normals
    /// of its halo disagree than agree; returns whether it did.
    fn agree(&self, tile: &TilePoints, normals: &mut [Vec3]) -> bool {
        let (mut agree, mut disagree) = (0usize, 0usize);
        for (i, &index) in tile.index.iter().enumerate() {
            if tile.core[i] || !index.is_multiple_of(self.stride) {
                continue;
            }
            if let Some(kept) = self.kept.get(&index) {
                if kept.dot(normals[i]) >= 0.0 {
                    agree += 1;
                } else {
                    disagree += 1;
                }
            }
        }
        let turn = disagree > agree;
        if turn {
            normals.iter_mut().for_each(|n| *n = -*n);
        }
        turn
    }

    fn keep(&mut self, tile: &TilePoints, normals: &[Vec3]) {
        for (i, &index) in tile.index.iter().enumerate() {
            if tile.core[i] && index.is_multiple_of(self.stride) {
                self.kept.insert(index, normals[i]);
            }
        }
    }
}

/// How a tile's normals are made.
#[derive(Debug, Clone, Copy)]
pub(super) struct NormalsJob {
    pub k: usize,
    /// Keep the given non-zero normals (and orient the others to them).
    pub fill: bool,
    pub up: Option<Vec3>,
    pub spacing_stride: u64,
    pub halo: f32,
}

/// Pass one over a tile: PCA normals of every loaded point, oriented over the tile's graph and
/// turned to agree with the tiles before it; the spacing queries of its own points.
pub(super) fn estimate_normals(
    tile: TilePoints,
    job: NormalsJob,
    agreement: &mut Agreement,
    queries: &mut SpacingQueries,
) -> Result<(TilePoints, TileNormals), OutOfCoreError> {
    let mut tile = tile;
    let mut positions = std::mem::take(&mut tile.positions);
    let ran = Cpu.pca_normals(&mut positions, job.k, &Silent)?;
    let PcaNormals {
        grid,
        mut normals,
        neighbours,
        k: slots,
        ..
    } = ran.output;
    let grid =
        grid.ok_or_else(|| OutOfCoreError::Internal("the CPU gave no k-nearest grid".into()))?;
    queries.ask(&tile, &grid, job.spacing_stride, job.halo);
    let order = grid.order();
    let fixed: Option<Vec<bool>> = job.fill.then(|| {
        order
            .iter()
            .map(|&i| tile.normals[i as usize] != Vec3::ZERO)
            .collect()
    });
    if let Some(fixed) = &fixed {
        for (j, &keep) in fixed.iter().enumerate() {
            if keep {
                normals[j] = tile.normals[order[j] as usize].normalize_or_zero();
            }
        }
    }
    let cells = grid.into_cell_order();
    let graph = NeighbourGraph::from_owned_lists(normals.len(), neighbours, slots);
    orient_on_graph(
        &graph,
        cells.positions(),
        &mut normals,
        fixed.as_deref(),
        job.up,
    );
    drop(graph);
    let mut in_order = Vec::new();
    to_input_order(cells.order(), &normals, &mut in_order);
    drop(normals);
    tile.positions = cells.into_points();
    // Given normals and an up axis decide the side themselves; otherwise the tiles agree.
    let has_fixed = fixed.is_some_and(|f| f.iter().any(|&x| x));
    let turned = !has_fixed && job.up.is_none() && agreement.agree(&tile, &mut in_order);
    agreement.keep(&tile, &in_order);
    let own = in_order
        .iter()
        .zip(&tile.core)
        .filter(|(_, &core)| core)
        .map(|(n, _)| *n)
        .collect();
    Ok((
        tile,
        TileNormals {
            normals: own,
            turned,
        },
    ))
}

/// The spacing queries of a tile whose normals are given (no k-nearest search ran).
pub(super) fn spacing_only(
    tile: &TilePoints,
    stride: u64,
    halo: f32,
    queries: &mut SpacingQueries,
) -> Result<(), OutOfCoreError> {
    let grid = spacing::knn_grid(&tile.positions, 8)?;
    queries.ask(tile, &grid, stride, halo);
    Ok(())
}

/// What pass two needs besides the tile and its loaded box.
pub(super) struct AoJob<'a> {
    pub lattice: &'a SceneLattice,
    pub scene_levels: &'a [Reps],
    pub radius: f32,
    pub sectors: usize,
}

/// Pass two over a tile: its pyramid (its own levels and the scene's) and the AO of its own
/// points, whose `own_normals` (input order) are the final ones; the halo's normals are not
/// needed (a point's AO reads only its own normal, and the gathering's cone bound stays
/// conservative with a halo point's normal left at zero).
pub(super) fn bake_ao(
    tile: TilePoints,
    own_normals: &[Vec3],
    loaded_box: (Vec3, Vec3),
    job: &AoJob,
) -> Result<Vec<PointResult>, OutOfCoreError> {
    let mut normals = vec![Vec3::ZERO; tile.index.len()];
    let mut own = own_normals.iter();
    for (slot, &core) in normals.iter_mut().zip(&tile.core) {
        if core {
            *slot = *own
                .next()
                .ok_or_else(|| OutOfCoreError::Internal("fewer normals than points".into()))?;
        }
    }
    let pyramid = job
        .lattice
        .build_part(tile.positions, loaded_box, job.scene_levels)?;
    let ao = horizon_ao_of(
        &pyramid,
        &normals,
        (job.radius, job.sectors, false),
        &tile.core,
        &Silent,
    )?;
    Ok(tile
        .index
        .iter()
        .zip(&tile.core)
        .zip(normals.iter().zip(&ao.ao))
        .filter(|((_, &core), _)| core)
        .map(|((&index, _), (n, &a))| PointResult {
            index,
            normal: n.normalize_or(Vec3::Z),
            ao: a,
        })
        .collect())
}
