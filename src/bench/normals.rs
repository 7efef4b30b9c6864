//! `aobake bench normals`: the GPU grid build and PCA normals (shaders/grid.wgsl,
//! shaders/normals.wgsl) against the CPU's, on a mesh sampled to several sizes; median time of
//! each, the GPU's including upload and readback. The CPU columns run without a GPU.

use std::path::PathBuf;
use std::time::Instant;

use super::{median_ms, read_mesh, BenchError, Writers};
use crate::geometry::sampling::sample_mesh;
use crate::index::spacing;
use crate::progress::Silent;

/// What to measure.
#[derive(Debug, Clone)]
pub struct NormalsParams {
    /// The mesh to sample.
    pub model: PathBuf,
    /// Point counts, one row each.
    pub sizes: Vec<usize>,
    /// Runs per size (the median is reported; at least one runs).
    pub runs: usize,
    /// Neighbours per point, 3 to 64.
    pub k: usize,
}

/// Writes the Markdown table to `out.table`, one row per size; when no GPU opens, says so in
/// `out.notes` and leaves the GPU columns empty (NaN).
pub fn run(params: &NormalsParams, out: Writers<'_>) -> Result<(), BenchError> {
    let NormalsParams {
        model,
        sizes,
        runs,
        k,
    } = params;
    let (runs, k) = (*runs, *k);
    let table = out.table;
    let scene = read_mesh(model, "the normals bench samples a mesh")?;
    if !(3..=64).contains(&k) {
        return Err(BenchError::BadParam(format!(
            "k must be in 3..=64, got {k}"
        )));
    }
    let ctx = match crate::gpu::GpuContext::shared() {
        Ok(ctx) => Some(ctx),
        Err(e) => {
            writeln!(out.notes, "aobake: {e}: GPU columns left empty")?;
            None
        }
    };
    let device = ctx.as_ref().map_or("none".to_string(), |c| c.describe());
    writeln!(
        table,
        "aobake bench normals: {} sampled, k = {k}, {} threads, median of {runs} runs; GPU: {device}",
        model.display(),
        rayon::current_num_threads()
    )?;
    writeln!(table)?;
    writeln!(
        table,
        "| points | grid cpu (ms) | grid gpu (ms) | pca normals cpu (ms) | pca normals gpu (ms) | orientation cpu (ms) |"
    )?;
    writeln!(table, "|---:|---:|---:|---:|---:|---:|")?;
    for &n in sizes {
        let points = sample_mesh(&scene, n, 1)?.positions;
        let cell = spacing::knn_cell_guess(&points).unwrap_or(1.0);
        let (mut grid_cpu, mut grid_gpu, mut pca_cpu, mut pca_gpu, mut orient_cpu) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..runs.max(1) {
            let t = Instant::now();
            let grid = crate::index::Grid::build(&points, cell)?;
            grid_cpu.push(t.elapsed().as_secs_f64());
            drop(grid);
            let t = Instant::now();
            let grid = spacing::knn_grid(&points, k)?;
            let mut pca = crate::normals::pca::pca_normals(&grid, k);
            pca_cpu.push(t.elapsed().as_secs_f64());
            // The orientation (a minimum spanning tree, grown in blocks and stitched) after the CPU's PCA, as a bake
            // runs it after either device's.
            let t = Instant::now();
            crate::normals::orient::orient_normals(
                grid.sorted_positions(),
                &mut pca.normals,
                &pca.neighbours,
                pca.k,
                None,
            );
            orient_cpu.push(t.elapsed().as_secs_f64());
            drop(pca);
            if let Some(ctx) = &ctx {
                let t = Instant::now();
                let (_, stats) = crate::gpu::grid::build_and_wait(ctx, &points, cell)?;
                grid_gpu.push(t.elapsed().as_secs_f64());
                tracing::debug!(?stats, "GPU grid build");
                let t = Instant::now();
                crate::gpu::normals::pca_normals(ctx, &points, k, &Silent)?;
                pca_gpu.push(t.elapsed().as_secs_f64());
            }
        }
        writeln!(
            table,
            "| {n} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |",
            median_ms(grid_cpu),
            median_ms(grid_gpu),
            median_ms(pca_cpu),
            median_ms(pca_gpu),
            median_ms(orient_cpu)
        )?;
    }
    Ok(())
}
