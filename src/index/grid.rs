//! A sparse uniform grid over a point set.
//!
//! Points are stored in cell order (sorted by a 64-bit cell key, x fastest), so the three cells
//! `ix-1..=ix+1` of one row are contiguous in memory: a radius query over the 3x3x3 cells around
//! a point is nine contiguous runs. A table of where each row's occupied cells start finds
//! a run with a search over that row's few cells only (a binary search over every occupied
//! cell where the grid has too many rows for a table).
//!
//! Why sorted keys and not a dense counting sort: on a surface sampled at spacing s, a cell of a
//! few s leaves most cells of the bounding box empty (about 100 cells per point at r = 2 s on the
//! bunny), and clearing and scanning a dense array costs ten times the AO scan itself. Only
//! occupied cells are stored here.
//!
//! Cells per axis are capped at 2^21 (so the key fits 63 bits); when the extent would need more,
//! the cell grows. Queries stay exact because a cell is never smaller than the query radius.

use std::ops::Range;

use glam::Vec3;
use rayon::prelude::*;

/// Most cells along one axis (2^21, two spare for the clamped neighbours at both ends), so the
/// product of the three fits the 64-bit key.
const AXIS_BITS: u32 = 21;
const MAX_CELLS_PER_AXIS: f64 = ((1u64 << AXIS_BITS) - 3) as f64;
/// Rings of cells a k-nearest query walks before it scans all points instead: an isolated point
/// far from the rest would otherwise walk millions of empty shells.
pub const MAX_KNN_RINGS: i64 = 6;

#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum GridError {
    #[error("grid over an empty point set")]
    Empty,
    #[error("grid cell size must be positive and finite, got {0}")]
    BadCell(f32),
    #[error("point {0} has a non-finite coordinate")]
    NonFinite(usize),
    #[error("a grid's anchor {0} must be finite and at or below every point")]
    BadAnchor(String),
    /// A part of a scene holds its neighbours within `halo`, less than its near field needs.
    #[error("a tile's halo of {halo} is narrower than the near field of {needed}")]
    HaloTooSmall { halo: f32, needed: f32 },
}

/// Points in cell order, with the occupied cells' keys and ranges.
#[derive(Debug, Clone)]
pub struct Grid {
    cell: f32,
    inv_cell: f32,
    min: Vec3,
    dims: [i64; 3],
    /// `order[j]` is the input index of the j-th point in cell order.
    order: Vec<u32>,
    /// Positions in cell order.
    sorted: Vec<Vec3>,
    /// Keys of occupied cells, ascending.
    keys: Vec<u64>,
    /// `starts[c]..starts[c + 1]` are the points (in cell order) of cell `c`.
    starts: Vec<u32>,
    /// `rows[y + dims_y z]..rows[y + dims_y z + 1]` are the occupied cells (indices into
    /// `keys`) of row (y, z): a row's cells without a search over all keys. Empty when the
    /// grid has too many rows for a table (see [`row_table`]); rows are then searched.
    rows: Vec<u32>,
}

/// What is left of a [`Grid`] once nothing asks for its cells: the points in its cell order,
/// and each one's input index.
#[derive(Debug, Clone)]
pub struct CellOrder {
    order: Vec<u32>,
    sorted: Vec<Vec3>,
}

impl CellOrder {
    /// Positions in cell order.
    pub fn positions(&self) -> &[Vec3] {
        &self.sorted
    }

    /// Input index of each point in cell order.
    pub fn order(&self) -> &[u32] {
        &self.order
    }

    /// The points in the order they were given (the same values, bit for bit).
    pub fn into_points(self) -> Vec<Vec3> {
        let mut points = Vec::new();
        to_input_order(&self.order, &self.sorted, &mut points);
        points
    }
}

/// `out[order[j]] = sorted[j]`: values in a grid's cell order back to input order. `out` is
/// made here when it is not yet their length (a caller that leaves it empty until then keeps
/// it from being resident beside buffers freed before).
pub fn to_input_order<T: Copy + Default>(order: &[u32], sorted: &[T], out: &mut Vec<T>) {
    if out.len() != sorted.len() {
        *out = vec![T::default(); sorted.len()];
    }
    for (&i, &v) in order.iter().zip(sorted) {
        out[i as usize] = v;
    }
}

impl Grid {
    /// Builds a grid of cell size at least `cell` over `points`.
    pub fn build(points: &[Vec3], cell: f32) -> Result<Grid, GridError> {
        Grid::build_in(points, GridFrame::new(points, cell)?)
    }

    /// Builds a grid over `points` in `frame` (every point inside it, as [`GridFrame::new`]
    /// and [`GridFrame::anchored`] make it; a point outside would be counted in the nearest
    /// cell).
    pub fn build_in(points: &[Vec3], frame: GridFrame) -> Result<Grid, GridError> {
        if points.is_empty() {
            return Err(GridError::Empty);
        }
        let GridFrame {
            min,
            cell,
            inv_cell,
            dims,
        } = frame;
        // Sorted by cell key, ties by input index, so the layout (and every result) is the same
        // whatever the number of threads. Where the key and the index fit one u64 together
        // (any grid of fewer than 2^(64 - index bits) cells), they are sorted packed: half the
        // memory traffic of (key, index) pairs.
        let key_bits = bits_of((dims[0] * dims[1] * dims[2]) as u64 - 1);
        let index_bits = bits_of(points.len() as u64 - 1);
        let key = |p: &Vec3| key_of(cell_coords(*p, min, inv_cell, dims), dims);
        let (order, sorted_keys): (Vec<u32>, Vec<u64>) = if key_bits + index_bits <= 64 {
            let mut packed: Vec<u64> = points
                .par_iter()
                .enumerate()
                .map(|(i, p)| key(p) << index_bits | i as u64)
                .collect();
            // The input is in index order and the sort is stable: the key's bits are enough.
            radix_sort_by(&mut packed, index_bits..index_bits + key_bits, |v| *v);
            let index_mask = (1u64 << index_bits) - 1;
            packed
                .par_iter()
                .map(|v| ((v & index_mask) as u32, v >> index_bits))
                .unzip()
        } else {
            let mut keyed: Vec<(u64, u32)> = points
                .par_iter()
                .enumerate()
                .map(|(i, p)| (key(p), i as u32))
                .collect();
            radix_sort_by(&mut keyed, 0..key_bits, |p| p.0);
            keyed.par_iter().map(|&(k, i)| (i, k)).unzip()
        };
        let sorted: Vec<Vec3> = order.par_iter().map(|&i| points[i as usize]).collect();
        let mut keys = Vec::new();
        let mut starts = Vec::new();
        for (j, &k) in sorted_keys.iter().enumerate() {
            if keys.last() != Some(&k) {
                keys.push(k);
                starts.push(j as u32);
            }
        }
        starts.push(points.len() as u32);
        let rows = row_table(&keys, dims, points.len());
        Ok(Grid {
            cell,
            inv_cell,
            min,
            dims,
            order,
            sorted,
            keys,
            starts,
            rows,
        })
    }

    /// The cell size actually used (at least the one asked for).
    pub fn cell_size(&self) -> f32 {
        self.cell
    }

    /// The frame (origin, cell size, cells per axis) the cells are counted in.
    pub fn frame(&self) -> GridFrame {
        GridFrame {
            min: self.min,
            cell: self.cell,
            inv_cell: self.inv_cell,
            dims: self.dims,
        }
    }

    /// The integer coordinates of occupied cell `c` in [`Grid::frame`].
    pub fn cell_coords(&self, c: usize) -> [i64; 3] {
        decode_key(self.keys[c], self.dims)
    }

    pub fn len(&self) -> usize {
        self.sorted.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sorted.is_empty()
    }

    /// Number of occupied cells.
    pub fn cell_count(&self) -> usize {
        self.keys.len()
    }

    /// Positions in cell order.
    pub fn sorted_positions(&self) -> &[Vec3] {
        &self.sorted
    }

    /// Input index of each point in cell order.
    pub fn order(&self) -> &[u32] {
        &self.order
    }

    /// Reorders each cell's points (positions and order together) by `key` of their index
    /// in the slice the grid was built from.
    pub fn sort_within_cells(&mut self, key: impl Fn(u32) -> u32 + Sync) {
        // Tasks of CELLS_PER_TASK cells, each its own stretch of both arrays.
        const CELLS_PER_TASK: usize = 256;
        let starts = &self.starts;
        let mut tasks = Vec::with_capacity(self.keys.len().div_ceil(CELLS_PER_TASK));
        let (mut order, mut sorted) = (&mut self.order[..], &mut self.sorted[..]);
        for first in (0..self.keys.len()).step_by(CELLS_PER_TASK) {
            let cells = first..(first + CELLS_PER_TASK).min(self.keys.len());
            let len = (starts[cells.end] - starts[cells.start]) as usize;
            let (o, rest_o) = order.split_at_mut(len);
            let (p, rest_p) = sorted.split_at_mut(len);
            (order, sorted) = (rest_o, rest_p);
            tasks.push((cells, o, p));
        }
        tasks.into_par_iter().for_each_init(
            Vec::new,
            |run: &mut Vec<(u32, u32, Vec3)>, (cells, o, p)| {
                let base = starts[cells.start] as usize;
                for c in cells {
                    let r = starts[c] as usize - base..starts[c + 1] as usize - base;
                    run.clear();
                    // Each key once (the caller's may be a random access), stable on ties.
                    let members = o[r.clone()].iter().zip(&p[r.clone()]);
                    run.extend(members.map(|(&j, &q)| (key(j), j, q)));
                    run.sort_by_key(|&(k, _, _)| k);
                    for (slot, &(_, j, q)) in r.zip(run.iter()) {
                        (o[slot], p[slot]) = (j, q);
                    }
                }
            },
        );
    }

    /// The points in the order they were given (the same values, bit for bit), the grid given
    /// up.
    pub fn into_points(self) -> Vec<Vec3> {
        self.into_cell_order().into_points()
    }

    /// The points in cell order and the way back, without the cells (a few bytes a point
    /// that nothing reads once the last query is done).
    pub fn into_cell_order(self) -> CellOrder {
        CellOrder {
            order: self.order,
            sorted: self.sorted,
        }
    }

    /// Range (in cell order) of the points of occupied cell `c`.
    pub fn cell_points(&self, c: usize) -> Range<usize> {
        self.starts[c] as usize..self.starts[c + 1] as usize
    }

    /// Up to nine contiguous runs (in cell order) covering the 3x3x3 cells around occupied
    /// cell `c`. Every point within one cell size of any point of `c` lies in these runs.
    pub fn neighbour_runs(&self, c: usize) -> NeighbourRuns {
        let coords = decode_key(self.keys[c], self.dims);
        self.runs_around(coords)
    }

    /// Like [`Grid::neighbour_runs`], for cells visited in ascending order with one cursor
    /// (start each sweep with `RunCursor::default()`).
    pub fn neighbour_runs_sweep(&self, c: usize, cursor: &mut RunCursor) -> NeighbourRuns {
        let [x, y, z] = decode_key(self.keys[c], self.dims);
        let mut runs = NeighbourRuns::default();
        for dz in -1..=1 {
            let cz = z + dz;
            if cz < 0 || cz >= self.dims[2] {
                continue;
            }
            for dy in -1..=1 {
                let cy = y + dy;
                if cy < 0 || cy >= self.dims[1] {
                    continue;
                }
                let lo = key_of([(x - 1).max(0), cy, cz], self.dims);
                let hi = key_of([(x + 1).min(self.dims[0] - 1), cy, cz], self.dims);
                let slot = &mut cursor.pos[((dz + 1) * 3 + dy + 1) as usize];
                let first = gallop(&self.keys, *slot, lo);
                *slot = first;
                let mut last = first;
                while last < self.keys.len() && self.keys[last] <= hi {
                    last += 1;
                }
                let r = self.starts[first] as usize..self.starts[last] as usize;
                if !r.is_empty() {
                    runs.push(r);
                }
            }
        }
        runs
    }

    /// The runs covering the 3x3x3 cells around the cell that holds `p`.
    pub fn neighbour_runs_of_point(&self, p: Vec3) -> NeighbourRuns {
        self.runs_around(self.cell_of(p))
    }

    /// The integer coordinates of the cell that holds `p` (clamped into the grid).
    pub fn cell_of(&self, p: Vec3) -> [i64; 3] {
        cell_coords(p, self.min, self.inv_cell, self.dims)
    }

    fn runs_around(&self, [x, y, z]: [i64; 3]) -> NeighbourRuns {
        // Three cells per axis: always a box runs_in_box takes.
        self.runs_in_box([x - 1, y - 1, z - 1], [x + 1, y + 1, z + 1])
            .unwrap_or_default()
    }

    /// The runs covering the cells from `lo` to `hi` (inclusive, clamped into the grid):
    /// one run per row, so at most three cells along y and along z (`None` beyond that).
    /// A ball smaller than a cell around a point needs two cells per axis more often than
    /// three, so its box holds fewer points than the 3x3x3 block around the point's cell.
    pub fn runs_in_box(&self, lo: [i64; 3], hi: [i64; 3]) -> Option<NeighbourRuns> {
        let lo: [i64; 3] = std::array::from_fn(|a| lo[a].max(0));
        let hi: [i64; 3] = std::array::from_fn(|a| hi[a].min(self.dims[a] - 1));
        if hi[1] - lo[1] > 2 || hi[2] - lo[2] > 2 {
            return None;
        }
        let mut runs = NeighbourRuns::default();
        self.for_each_run_in_box(lo, hi, |r| runs.push(r));
        Some(runs)
    }

    /// Calls `f` with the runs covering the cells from `lo` to `hi` (inclusive, clamped into
    /// the grid), one per row with points, in cell order: [`Grid::runs_in_box`] for boxes of
    /// any size. Always inlined: a SIMD caller's `f` must compile inside the caller, where its
    /// target features are enabled, or each of its vector operations becomes a call.
    #[inline(always)]
    pub fn for_each_run_in_box(&self, lo: [i64; 3], hi: [i64; 3], mut f: impl FnMut(Range<usize>)) {
        let lo: [i64; 3] = std::array::from_fn(|a| lo[a].max(0));
        let hi: [i64; 3] = std::array::from_fn(|a| hi[a].min(self.dims[a] - 1));
        // A box wholly outside the grid along x holds nothing (and its keys would name
        // another row).
        if lo[0] > hi[0] {
            return;
        }
        for cz in lo[2]..=hi[2] {
            for cy in lo[1]..=hi[1] {
                let from = key_of([lo[0], cy, cz], self.dims);
                let to = key_of([hi[0], cy, cz], self.dims);
                let r = self.row_range(from, to);
                if !r.is_empty() {
                    f(r);
                }
            }
        }
    }

    /// Points (in cell order) of the occupied cells with keys in `lo..=hi`, two keys of one
    /// row.
    fn row_range(&self, lo: u64, hi: u64) -> Range<usize> {
        let (first, last) = if self.rows.is_empty() {
            let first = self.keys.partition_point(|&k| k < lo);
            let mut last = first;
            while last < self.keys.len() && self.keys[last] <= hi {
                last += 1;
            }
            (first, last)
        } else {
            let row = (lo / self.dims[0] as u64) as usize;
            debug_assert_eq!(row, (hi / self.dims[0] as u64) as usize);
            let (a, b) = (self.rows[row] as usize, self.rows[row + 1] as usize);
            let cells = &self.keys[a..b];
            (
                a + cells.partition_point(|&k| k < lo),
                a + cells.partition_point(|&k| k <= hi),
            )
        };
        self.starts[first] as usize..self.starts[last] as usize
    }

    /// Calls `f(j, d2)` for every point (by cell-order index `j`) with squared distance
    /// `d2 < radius^2` from `p`. `radius` must not exceed the cell size.
    pub fn for_each_within(&self, p: Vec3, radius: f32, mut f: impl FnMut(usize, f32)) {
        debug_assert!(radius <= self.cell * (1.0 + 1e-6));
        let r2 = radius * radius;
        for run in self.neighbour_runs_of_point(p).iter() {
            for j in run.clone() {
                let d2 = (self.sorted[j] - p).length_squared();
                if d2 < r2 {
                    f(j, d2);
                }
            }
        }
    }

    /// The `k` nearest points to `p` (cell-order indices, ascending squared distance), among
    /// those with squared distance greater than `min_d2` (pass -1 to include coincident
    /// points, 0 to skip points at the very same position). Ties break by cell-order index.
    pub fn knn(&self, p: Vec3, k: usize, min_d2: f32, out: &mut Vec<(f32, u32)>) {
        out.clear();
        self.knn_rings(p, k, min_d2, u32::MAX, 0, out);
    }

    /// Ring search from `first_ring` on, with `out` holding the best of the rings before it;
    /// the point with cell-order index `skip` is left out.
    fn knn_rings(
        &self,
        p: Vec3,
        k: usize,
        min_d2: f32,
        skip: u32,
        first_ring: i64,
        out: &mut Vec<(f32, u32)>,
    ) {
        if k == 0 {
            return;
        }
        let c = cell_coords(p, self.min, self.inv_cell, self.dims);
        let mut ring = first_ring;
        loop {
            if ring > MAX_KNN_RINGS {
                self.knn_scan_all(p, k, min_d2, skip, out);
                return;
            }
            self.visit_shell(c, ring, |range| {
                for j in range {
                    let d2 = (self.sorted[j] - p).length_squared();
                    if d2 > min_d2 && j as u32 != skip {
                        insert_sorted(out, k, (d2, j as u32));
                    }
                }
            });
            // Any point not visited yet lies beyond a face of the block of cells visited so
            // far that has cells behind it; faces at the grid's edge bound nothing.
            let lo = self.min
                + Vec3::new(
                    (c[0] - ring) as f32,
                    (c[1] - ring) as f32,
                    (c[2] - ring) as f32,
                ) * self.cell;
            let hi = lo + Vec3::splat((2 * ring + 1) as f32 * self.cell);
            let mut bound = f32::INFINITY;
            for a in 0..3 {
                if c[a] - ring > 0 {
                    bound = bound.min(p[a] - lo[a]);
                }
                if c[a] + ring < self.dims[a] - 1 {
                    bound = bound.min(hi[a] - p[a]);
                }
            }
            if bound == f32::INFINITY || (out.len() == k && out[k - 1].0 <= bound.max(0.0).powi(2))
            {
                return;
            }
            ring += 1;
        }
    }

    /// The `k` nearest other points of every point, in cell order: `k` slots per point
    /// (cell-order indices, nearest first, ties by index; the point itself excluded, coincident
    /// points included), `u32::MAX` where the set has fewer than `k + 1` points.
    ///
    /// Cell by cell: the 3x3x3 runs are found once per cell and scanned for each of its points;
    /// a point whose k-th neighbour may lie outside that block (farther than the block's
    /// nearest face) is finished by the ring search of [`Grid::knn`].
    pub fn knn_all(&self, k: usize) -> Vec<u32> {
        self.knn_each(k, k, |_, _| ()).0
    }

    /// [`Grid::knn_all`]'s search, handing each point's `k` nearest (`(squared distance,
    /// index)`, nearest first; fewer where the set is smaller) to `each` with the point's
    /// cell-order index, and keeping only the first `keep` slots of each list: a caller that
    /// needs all `k` once (a normal) and fewer after never holds `k` slots per point. Returns
    /// the kept slots and `each`'s results, in cell order.
    pub fn knn_each<T: Default + Clone + Send>(
        &self,
        k: usize,
        keep: usize,
        each: impl Fn(usize, &[(f32, u32)]) -> T + Sync,
    ) -> (Vec<u32>, Vec<T>) {
        let n = self.len();
        let keep = keep.min(k);
        let mut out = vec![u32::MAX; n * keep];
        let mut results = vec![T::default(); n];
        if k == 0 {
            return (out, results);
        }
        let cells = self.cell_count();
        let per_task = 256;
        // Split the outputs at task boundaries so each task writes its own points' slots.
        let mut slices = Vec::with_capacity(cells.div_ceil(per_task));
        let (mut rest, mut rest_results) = (out.as_mut_slice(), results.as_mut_slice());
        for c0 in (0..cells).step_by(per_task) {
            let c1 = (c0 + per_task).min(cells);
            let points = (self.starts[c1] - self.starts[c0]) as usize;
            let (head, tail) = rest.split_at_mut(points * keep);
            let (head_results, tail_results) = rest_results.split_at_mut(points);
            slices.push((c0..c1, head, head_results));
            rest = tail;
            rest_results = tail_results;
        }
        slices
            .into_par_iter()
            .for_each(|(cell_range, slots, results)| {
                let base = self.starts[cell_range.start] as usize;
                let (mut keys, mut best): (Vec<u64>, Vec<(f32, u32)>) = (Vec::new(), Vec::new());
                let mut cursor = RunCursor::default();
                for c in cell_range {
                    let runs = self.neighbour_runs_sweep(c, &mut cursor);
                    let coords = decode_key(self.keys[c], self.dims);
                    let lo = self.min
                        + Vec3::new(
                            (coords[0] - 1) as f32,
                            (coords[1] - 1) as f32,
                            (coords[2] - 1) as f32,
                        ) * self.cell;
                    let hi = lo + Vec3::splat(3.0 * self.cell);
                    for j in self.cell_points(c) {
                        self.block_knn(j, k, &runs, &mut keys, &mut best);
                        let bound = self.block_face_distance(self.sorted[j], coords, lo, hi);
                        if best.len() < k || best[k - 1].0 > bound * bound {
                            // The block may miss nearer points: go on with the rings around it.
                            self.knn_rings(self.sorted[j], k, -1.0, j as u32, 2, &mut best);
                        }
                        let at = (j - base) * keep;
                        for (slot, &(_, q)) in slots[at..at + keep].iter_mut().zip(best.iter()) {
                            *slot = q;
                        }
                        results[j - base] = each(j, &best[..best.len().min(k)]);
                    }
                }
            });
        (out, results)
    }

    /// The `k` nearest of point `j` within the block `runs` into `best`, nearest first.
    ///
    /// Every candidate of the block, then the k best by a selection and a sort of those k:
    /// cheaper than keeping a sorted list through the scan (which inserted about half of the
    /// block's candidates, shifting the list each time). Each candidate is one u64, its squared
    /// distance's bits above its index: non-negative floats order as their bits, so the
    /// integer order is (distance, index), and keys are unique, so the result is that of a
    /// full sort.
    #[inline]
    fn block_knn(
        &self,
        j: usize,
        k: usize,
        runs: &NeighbourRuns,
        keys: &mut Vec<u64>,
        best: &mut Vec<(f32, u32)>,
    ) {
        let p = self.sorted[j];
        keys.clear();
        for run in runs.iter() {
            keys.extend(run.clone().filter(|&q| q != j).map(|q| {
                let d2 = (self.sorted[q] - p).length_squared();
                (d2.to_bits() as u64) << 32 | q as u64
            }));
        }
        if keys.len() > k {
            keys.select_nth_unstable(k - 1);
            keys.truncate(k);
        }
        keys.sort_unstable();
        best.clear();
        best.extend(
            keys.iter()
                .map(|&key| (f32::from_bits((key >> 32) as u32), key as u32)),
        );
    }

    /// Distance from `p` to the nearest face of the 3x3x3 block `lo..hi` around cell `coords`
    /// that has cells beyond it (faces at the grid's edge bound nothing).
    fn block_face_distance(&self, p: Vec3, coords: [i64; 3], lo: Vec3, hi: Vec3) -> f32 {
        let mut bound = f32::INFINITY;
        for a in 0..3 {
            if coords[a] - 1 > 0 {
                bound = bound.min(p[a] - lo[a]);
            }
            if coords[a] + 2 < self.dims[a] {
                bound = bound.min(hi[a] - p[a]);
            }
        }
        bound.max(0.0)
    }

    fn knn_scan_all(&self, p: Vec3, k: usize, min_d2: f32, skip: u32, out: &mut Vec<(f32, u32)>) {
        out.clear();
        for (j, q) in self.sorted.iter().enumerate() {
            let d2 = (*q - p).length_squared();
            if d2 > min_d2 && j as u32 != skip {
                insert_sorted(out, k, (d2, j as u32));
            }
        }
    }

    /// Calls `f` with the point ranges of the occupied cells at Chebyshev distance exactly
    /// `ring` from cell `c`.
    fn visit_shell(&self, c: [i64; 3], ring: i64, mut f: impl FnMut(Range<usize>)) {
        for dz in -ring..=ring {
            let z = c[2] + dz;
            if z < 0 || z >= self.dims[2] {
                continue;
            }
            for dy in -ring..=ring {
                let y = c[1] + dy;
                if y < 0 || y >= self.dims[1] {
                    continue;
                }
                if dz.abs() == ring || dy.abs() == ring {
                    let lo = [(c[0] - ring).max(0), y, z];
                    let hi = [(c[0] + ring).min(self.dims[0] - 1), y, z];
                    if lo[0] <= hi[0] {
                        f(self.row_range(key_of(lo, self.dims), key_of(hi, self.dims)));
                    }
                } else {
                    for x in [c[0] - ring, c[0] + ring] {
                        if x >= 0 && x < self.dims[0] {
                            let k = key_of([x, y, z], self.dims);
                            f(self.row_range(k, k));
                        }
                    }
                }
            }
        }
    }
}

/// Where a grid's cells lie: the origin (the points' minimum corner), the cell size actually
/// used and the cells per axis. Computed once here for the CPU grid and the GPU's
/// (src/gpu/grid.rs), so both put every point in the same cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridFrame {
    pub min: Vec3,
    pub cell: f32,
    pub inv_cell: f32,
    pub dims: [i64; 3],
}

impl GridFrame {
    /// The frame of a grid of cell size at least `cell` over `points`.
    pub fn new(points: &[Vec3], cell: f32) -> Result<GridFrame, GridError> {
        let (min, max) = checked_bounds(points, cell)?;
        Ok(GridFrame::spanning(min, min, max, cell))
    }

    /// The frame of cells from `anchor` over the box `[min, max]` (`anchor <= min`): the cell
    /// grows when the extent would need more cells than the key holds, and is kept above the
    /// f32 resolution of the coordinates so that keys are stable.
    fn spanning(anchor: Vec3, min: Vec3, max: Vec3, cell: f32) -> GridFrame {
        let extent = (max - anchor).max_element() as f64;
        let resolution =
            (min.abs().max(max.abs()).max_element() as f64 * 1e-6).max(f64::MIN_POSITIVE);
        let cell = (cell as f64)
            .max(extent / MAX_CELLS_PER_AXIS)
            .max(resolution) as f32;
        let inv_cell = 1.0 / cell;
        let dims_f = ((max - anchor) * inv_cell).floor() + Vec3::ONE;
        GridFrame {
            min: anchor,
            cell,
            inv_cell,
            dims: [dims_f.x as i64, dims_f.y as i64, dims_f.z as i64],
        }
    }

    /// The cell holding `p` (clamped into the grid).
    pub fn cell_of(&self, p: Vec3) -> [i64; 3] {
        cell_coords(p, self.min, self.inv_cell, self.dims)
    }

    /// The frame of cells of size at least `cell` counted from `anchor`, which lies at or
    /// below every point's coordinates (a lattice that does not depend on where the points'
    /// minimum falls); the cell grows as in [`GridFrame::new`].
    pub fn anchored(points: &[Vec3], anchor: Vec3, cell: f32) -> Result<GridFrame, GridError> {
        let (min, max) = checked_bounds(points, cell)?;
        if !anchor.is_finite() || anchor.cmpgt(min).any() {
            return Err(GridError::BadAnchor(anchor.to_string()));
        }
        Ok(GridFrame::spanning(anchor, min, max, cell))
    }
}

/// The bounds of `points`, after checking that there are some, that they are finite and that
/// `cell` is a positive finite size.
fn checked_bounds(points: &[Vec3], cell: f32) -> Result<(Vec3, Vec3), GridError> {
    if points.is_empty() {
        return Err(GridError::Empty);
    }
    if !(cell.is_finite() && cell > 0.0) {
        return Err(GridError::BadCell(cell));
    }
    if let Some(i) = points.iter().position(|p| !p.is_finite()) {
        return Err(GridError::NonFinite(i));
    }
    Ok(points
        .par_iter()
        .fold(
            || (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
            |(lo, hi), p| (lo.min(*p), hi.max(*p)),
        )
        .reduce(
            || (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
            |a, b| (a.0.min(b.0), a.1.max(b.1)),
        ))
}

/// Insert into a list kept sorted by (distance, index), truncated to `k` entries. Linear from
/// the end: candidates mostly land near the tail, and a shift of a few entries beats a binary
/// search plus `Vec::insert`.
#[inline]
fn insert_sorted(out: &mut Vec<(f32, u32)>, k: usize, item: (f32, u32)) {
    if out.len() == k {
        match out.last() {
            Some(last) if item < *last => {
                out.pop();
            }
            _ => return,
        }
    }
    out.push(item);
    let mut i = out.len() - 1;
    while i > 0 && out[i - 1] > item {
        out[i] = out[i - 1];
        i -= 1;
    }
    out[i] = item;
}

/// Positions in the occupied-cell list of the nine neighbour rows, for a sweep over cells in
/// ascending order: each row's first key only grows from one cell to the next, so the search
/// gallops forward from where it last stopped instead of starting a binary search over all
/// cells (which missed the cache on every step).
#[derive(Debug, Clone, Default)]
pub struct RunCursor {
    pos: [usize; 9],
}

/// Up to nine point ranges, without allocating.
#[derive(Debug, Clone, Default)]
pub struct NeighbourRuns {
    runs: [Range<usize>; 9],
    len: usize,
}

impl NeighbourRuns {
    fn push(&mut self, r: Range<usize>) {
        self.runs[self.len] = r;
        self.len += 1;
    }

    pub fn iter(&self) -> impl Iterator<Item = &Range<usize>> {
        self.runs[..self.len].iter()
    }
}

/// The first index at or after `from` whose key is not below `target` (keys ascending).
#[inline]
fn gallop(keys: &[u64], from: usize, target: u64) -> usize {
    let mut lo = from.min(keys.len());
    if lo == keys.len() || keys[lo] >= target {
        return lo;
    }
    let mut step = 1;
    while lo + step < keys.len() && keys[lo + step] < target {
        lo += step;
        step *= 2;
    }
    let hi = (lo + step).min(keys.len());
    lo + 1 + keys[lo + 1..hi].partition_point(|&k| k < target)
}

fn cell_coords(p: Vec3, min: Vec3, inv_cell: f32, dims: [i64; 3]) -> [i64; 3] {
    let c = (p - min) * inv_cell;
    // Truncation, not floor(): floor is a libm call on x86-64's SSE2 baseline (no rounding
    // instruction), and this runs per point of every grid build and per level of every
    // horizon cell (measured: the index stage 8% faster). The same cell for every f32: the
    // two differ only below zero, which the clamp takes to cell 0 either way (NaN gives 0
    // too).
    let cell = |x: f32, n: i64| (x as i64).clamp(0, n - 1);
    [cell(c.x, dims[0]), cell(c.y, dims[1]), cell(c.z, dims[2])]
}

/// The cell's linear index, z slowest and x fastest: rows of constant (y, z) are contiguous,
/// and the key is as short as the grid allows (fewer radix passes).
fn key_of([x, y, z]: [i64; 3], dims: [i64; 3]) -> u64 {
    ((z as u64 * dims[1] as u64) + y as u64) * dims[0] as u64 + x as u64
}

fn decode_key(k: u64, dims: [i64; 3]) -> [i64; 3] {
    let (nx, ny) = (dims[0] as u64, dims[1] as u64);
    [
        (k % nx) as i64,
        ((k / nx) % ny) as i64,
        (k / (nx * ny)) as i64,
    ]
}

/// Bits per radix pass: 2^11 counters stay in L1.
const RADIX_BITS: u32 = 11;

/// Bits needed to write `v` (0 for 0).
fn bits_of(v: u64) -> u32 {
    64 - v.leading_zeros()
}

/// Sorts `items` by the bits `bits` of `key(item)` with an LSD radix sort: one counting sort per
/// digit of at most [`RADIX_BITS`] (as few digits as the range needs, of equal width), the
/// counts of every digit taken in one pass. Stable, so items of equal key keep their order.
fn radix_sort_by<T: Copy + Default>(items: &mut Vec<T>, bits: Range<u32>, key: impl Fn(&T) -> u64) {
    let span = bits.end.saturating_sub(bits.start);
    if span == 0 || items.len() < 2 {
        return;
    }
    let passes = span.div_ceil(RADIX_BITS);
    let width = span.div_ceil(passes);
    let mask = (1u64 << width) - 1;
    let shifts: Vec<u32> = (0..passes).map(|p| bits.start + p * width).collect();
    let mut counts = vec![vec![0usize; 1 << width]; passes as usize];
    for item in items.iter() {
        let k = key(item);
        for (count, &shift) in counts.iter_mut().zip(&shifts) {
            count[((k >> shift) & mask) as usize] += 1;
        }
    }
    let mut scratch = vec![T::default(); items.len()];
    for (count, &shift) in counts.iter_mut().zip(&shifts) {
        // A digit that every item shares moves nothing.
        if count.contains(&items.len()) {
            continue;
        }
        let mut total = 0;
        for c in count.iter_mut() {
            let n = *c;
            *c = total;
            total += n;
        }
        for item in items.iter() {
            let d = ((key(item) >> shift) & mask) as usize;
            scratch[count[d]] = *item;
            count[d] += 1;
        }
        std::mem::swap(items, &mut scratch);
    }
}

/// Rows of a grid beyond which no row table is built: per point, at most this many table
/// entries (4 bytes each, against the 16 bytes per point of positions and order).
const ROWS_PER_POINT: usize = 4;

/// The row table of [`Grid::rows`] over occupied-cell `keys` (ascending), or an empty one when
/// the grid's rows outnumber its points `ROWS_PER_POINT` times (a sparse cloud over a huge
/// extent): most of such a table would be empty rows.
fn row_table(keys: &[u64], dims: [i64; 3], points: usize) -> Vec<u32> {
    let rows = (dims[1] * dims[2]) as usize;
    if rows > (ROWS_PER_POINT * points).max(1 << 12) {
        return Vec::new();
    }
    let mut table = Vec::with_capacity(rows + 1);
    let mut c = 0;
    for row in 0..=rows as u64 {
        while c < keys.len() && keys[c] / (dims[0] as u64) < row {
            c += 1;
        }
        table.push(c as u32);
    }
    table
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Sorting within cells reorders each cell's points by the key, moves no point to
    /// another cell, and keeps positions and order together.
    #[test]
    fn sorting_within_cells_keeps_the_cells() {
        let pts = random_points(5000, 9, 1.0, 0.0);
        let mut grid = Grid::build(&pts, 0.05).unwrap();
        let before: Vec<Vec<u32>> = (0..grid.cell_count())
            .map(|c| {
                let mut o = grid.order()[grid.cell_points(c)].to_vec();
                o.sort_unstable();
                o
            })
            .collect();
        let key = |i: u32| i.wrapping_mul(2_654_435_761);
        grid.sort_within_cells(key);
        assert!(before.iter().any(|o| o.len() > 2));
        for (c, members) in before.iter().enumerate() {
            let now = &grid.order()[grid.cell_points(c)];
            assert!(now.windows(2).all(|w| key(w[0]) <= key(w[1])), "cell {c}");
            let mut sorted = now.to_vec();
            sorted.sort_unstable();
            assert_eq!(&sorted, members);
        }
        for (&i, p) in grid.order().iter().zip(grid.sorted_positions()) {
            assert_eq!(pts[i as usize], *p);
        }
    }

    fn random_points(n: usize, seed: u64, scale: f32, offset: f32) -> Vec<Vec3> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut pts: Vec<Vec3> = (0..n)
            .map(|_| {
                Vec3::new(rng.random(), rng.random(), rng.random()) * scale + Vec3::splat(offset)
            })
            .collect();
        // Duplicates: every tenth point repeats an earlier one.
        for i in (10..n).step_by(10) {
            pts[i] = pts[i / 3];
        }
        pts
    }

    fn brute_within(points: &[Vec3], p: Vec3, r: f32) -> Vec<u32> {
        let mut v: Vec<u32> = (0..points.len() as u32)
            .filter(|&i| (points[i as usize] - p).length_squared() < r * r)
            .collect();
        v.sort();
        v
    }

    fn check_radius(points: &[Vec3], r: f32) {
        let grid = Grid::build(points, r).unwrap();
        for (i, p) in points.iter().enumerate() {
            let mut got = Vec::new();
            grid.for_each_within(*p, r, |j, _| got.push(grid.order()[j]));
            got.sort();
            assert_eq!(got, brute_within(points, *p, r), "point {i}");
        }
    }

    #[test]
    fn radius_queries_equal_brute_force_with_duplicates() {
        for (n, scale, offset) in [
            (2000, 1.0, 0.0),
            (1500, 1e-6, 0.0),
            (1500, 1e7, 0.0),
            (800, 1.0, 1e3),
        ] {
            let pts = random_points(n, n as u64, scale, offset);
            for r in [0.01, 0.05, 0.2, 2.0] {
                check_radius(&pts, r * scale);
            }
        }
    }

    #[test]
    fn knn_equals_brute_force_with_duplicates() {
        let pts = random_points(2000, 7, 1.0, 0.0);
        for cell in [0.003, 0.05, 0.5, 5.0] {
            let grid = Grid::build(&pts, cell).unwrap();
            let mut out = Vec::new();
            for (i, p) in pts.iter().enumerate().step_by(3) {
                for (k, min_d2) in [(1, 0.0), (8, -1.0), (16, 0.0)] {
                    grid.knn(*p, k, min_d2, &mut out);
                    let got: Vec<f32> = out.iter().map(|x| x.0).collect();
                    let mut want: Vec<f32> = pts
                        .iter()
                        .map(|q| (*q - *p).length_squared())
                        .filter(|&d2| d2 > min_d2)
                        .collect();
                    want.sort_by(f32::total_cmp);
                    want.truncate(k);
                    assert_eq!(got, want, "point {i}, k {k}, cell {cell}");
                }
            }
        }
    }

    #[test]
    fn cell_coords_equal_floor_then_clamp() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let dims = [7, 1 << 20, i64::MAX / 2];
        let mut xs: Vec<f32> = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            6.999_999,
            7.0,
            -1e-30,
            1e-30,
            16_777_217.0,
            -16_777_217.0,
            3e9,
            -3e9,
            1e30,
            -1e30,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ];
        xs.extend(
            (0..10_000).map(|_| (rng.random::<f32>() - 0.5) * 10f32.powi(rng.random_range(-3..12))),
        );
        for &x in &xs {
            let got = cell_coords(Vec3::splat(x), Vec3::ZERO, 1.0, dims);
            for a in 0..3 {
                let want = (x.floor() as i64).clamp(0, dims[a] - 1);
                assert_eq!(got[a], want, "x {x}, axis {a}");
            }
        }
    }

    #[test]
    fn radix_sort_equals_a_comparison_sort() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for bits in [0u32, 5, 11, 12, 22, 23, 33, 63, 64] {
            // Few distinct keys too, so that ties must keep their order.
            for distinct in [u64::MAX, 7] {
                let random_key = |rng: &mut ChaCha8Rng| {
                    let k = if bits == 0 {
                        0
                    } else {
                        rng.random::<u64>() >> (64 - bits)
                    };
                    if distinct == u64::MAX {
                        k
                    } else {
                        k % distinct
                    }
                };
                // (key, index) pairs, as the wide grids sort them.
                let mut pairs: Vec<(u64, u32)> =
                    (0..5000).map(|i| (random_key(&mut rng), i)).collect();
                let mut want = pairs.clone();
                want.sort();
                radix_sort_by(&mut pairs, 0..bits, |p| p.0);
                assert_eq!(pairs, want, "{bits} bits, {distinct} distinct");
                // Keys packed above 13 index bits, sorted on the key's bits only.
                if bits <= 51 {
                    let mut packed: Vec<u64> = (0..5000u64)
                        .map(|i| random_key(&mut rng) << 13 | i)
                        .collect();
                    let mut want = packed.clone();
                    want.sort();
                    radix_sort_by(&mut packed, 13..13 + bits, |v| *v);
                    assert_eq!(packed, want, "packed, {bits} bits, {distinct} distinct");
                }
            }
        }
    }

    /// The row table gives the same runs as a search over all keys, and is left out (searches
    /// instead) where the grid has many more rows than points.
    #[test]
    fn row_table_runs_equal_searched_runs() {
        let pts = random_points(3000, 6, 1.0, 0.0);
        for cell in [0.02, 0.1, 0.5] {
            let grid = Grid::build(&pts, cell).unwrap();
            assert!(!grid.rows.is_empty(), "cell {cell}");
            let searched = Grid {
                rows: Vec::new(),
                ..grid.clone()
            };
            for c in 0..grid.cell_count() {
                let a: Vec<_> = grid.neighbour_runs(c).iter().cloned().collect();
                let b: Vec<_> = searched.neighbour_runs(c).iter().cloned().collect();
                assert_eq!(a, b, "cell {cell}, {c}");
            }
            let (mut a, mut b) = (Vec::new(), Vec::new());
            for p in pts.iter().step_by(37) {
                grid.knn(*p, 5, 0.0, &mut a);
                searched.knn(*p, 5, 0.0, &mut b);
                assert_eq!(a, b);
            }
        }
        // Two points 1e6 apart with tiny cells: the cell grows to the coordinates' f32
        // resolution (1), so a million cells per axis and 1e12 rows: no table.
        let far = [Vec3::ZERO, Vec3::splat(1e6)];
        let grid = Grid::build(&far, 1e-3).unwrap();
        assert!(grid.rows.is_empty());
        assert_eq!(grid.cell_count(), 2);
    }

    /// A grid whose cell keys and point indices do not fit one u64 together sorts (key,
    /// index) pairs instead: the same layout, by cell and then by input index.
    #[test]
    fn wide_keys_sort_as_pairs() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        // Two clusters a unit apart with micrometre cells: a million cells per axis (60 key
        // bits) and 64 points (6 index bits).
        let pts: Vec<Vec3> = (0..64)
            .map(|i| {
                let jitter = Vec3::new(rng.random(), rng.random(), rng.random()) * 3e-6;
                Vec3::splat((i % 2) as f32) + jitter
            })
            .collect();
        let grid = Grid::build(&pts, 1e-6).unwrap();
        let cells = (grid.dims[0] * grid.dims[1] * grid.dims[2]) as u64;
        assert!(bits_of(cells - 1) + bits_of(pts.len() as u64 - 1) > 64);
        let key = |i: u32| key_of(grid.cell_of(pts[i as usize]), grid.dims);
        let mut want: Vec<u32> = (0..pts.len() as u32).collect();
        want.sort_by_key(|&i| (key(i), i));
        assert_eq!(grid.order(), want);
        // And its queries equal brute force.
        let r = grid.cell_size();
        for (j, p) in grid.sorted_positions().iter().enumerate() {
            let mut got = Vec::new();
            grid.for_each_within(*p, r, |q, _| got.push(q));
            got.sort();
            let want: Vec<usize> = (0..pts.len())
                .filter(|&q| (grid.sorted_positions()[q] - *p).length_squared() < r * r)
                .collect();
            assert_eq!(got, want, "point {j}");
        }
    }

    #[test]
    fn sweep_runs_equal_searched_runs() {
        let pts = random_points(3000, 5, 1.0, 0.0);
        for cell in [0.02, 0.1, 0.5] {
            let grid = Grid::build(&pts, cell).unwrap();
            let mut cursor = RunCursor::default();
            for c in 0..grid.cell_count() {
                let a: Vec<_> = grid.neighbour_runs(c).iter().cloned().collect();
                let b: Vec<_> = grid
                    .neighbour_runs_sweep(c, &mut cursor)
                    .iter()
                    .cloned()
                    .collect();
                assert_eq!(a, b, "cell {c}");
            }
        }
    }

    #[test]
    fn knn_all_equals_brute_force() {
        let mut pts = random_points(2000, 9, 1.0, 0.0);
        pts.extend((0..50).map(|i| Vec3::new(5.0 + i as f32 * 0.3, 0.0, 0.0))); // sparse tail
        for cell in [0.01, 0.05, 0.3] {
            let grid = Grid::build(&pts, cell).unwrap();
            let k = 11;
            let all = grid.knn_all(k);
            let sorted = grid.sorted_positions();
            for j in (0..pts.len()).step_by(3) {
                let mut want: Vec<(f32, u32)> = (0..pts.len())
                    .filter(|&q| q != j)
                    .map(|q| ((sorted[q] - sorted[j]).length_squared(), q as u32))
                    .collect();
                want.sort_by(|a, b| a.partial_cmp(b).unwrap());
                // The same points in the same order: by distance, ties (the duplicates) by
                // index.
                let want: Vec<u32> = want[..k].iter().map(|w| w.1).collect();
                assert_eq!(&all[j * k..(j + 1) * k], want, "point {j}, cell {cell}");
            }
        }
        let three = [Vec3::ZERO, Vec3::X, Vec3::Y];
        let g = Grid::build(&three, 0.5).unwrap();
        let all = g.knn_all(4);
        assert_eq!(all.iter().filter(|&&q| q != u32::MAX).count(), 6);
    }

    #[test]
    fn thousands_of_identical_points_share_one_cell() {
        let pts = vec![Vec3::new(3.0, -2.0, 1e6); 10_000];
        let grid = Grid::build(&pts, 0.5).unwrap();
        assert_eq!(grid.cell_count(), 1);
        let mut n = 0;
        grid.for_each_within(pts[0], 0.5, |_, _| n += 1);
        assert_eq!(n, 10_000);
        let mut out = Vec::new();
        grid.knn(pts[0], 4, 0.0, &mut out);
        assert!(out.is_empty(), "no point at a positive distance");
    }

    #[test]
    fn tiny_cell_over_huge_extent_stays_exact() {
        // Two clusters 1e7 apart with a 1e-3 query radius: the key would overflow, so the
        // cell grows, and the answers must not change.
        let mut pts = random_points(500, 3, 1e-2, 0.0);
        pts.extend(random_points(500, 4, 1e-2, 1e7));
        let grid = Grid::build(&pts, 1e-3).unwrap();
        assert!(grid.cell_size() >= 1e7 / MAX_CELLS_PER_AXIS as f32);
        let r = 1e-3;
        for p in pts.iter().step_by(7) {
            let mut got = Vec::new();
            grid.for_each_within(*p, r, |j, _| got.push(grid.order()[j]));
            got.sort();
            assert_eq!(got, brute_within(&pts, *p, r));
        }
        // An isolated point's nearest neighbours are found across the gap.
        let mut out = Vec::new();
        let lone = [Vec3::ZERO, Vec3::splat(1e7)];
        let g2 = Grid::build(&lone, 1.0).unwrap();
        g2.knn(lone[0], 1, 0.0, &mut out);
        assert_eq!(out.len(), 1);
    }

    #[test]
    fn rejects_bad_input() {
        assert_eq!(Grid::build(&[], 1.0).unwrap_err(), GridError::Empty);
        assert!(matches!(
            Grid::build(&[Vec3::ZERO], 0.0),
            Err(GridError::BadCell(_))
        ));
        assert_eq!(
            Grid::build(&[Vec3::ZERO, Vec3::NAN], 1.0).unwrap_err(),
            GridError::NonFinite(1)
        );
    }
}
