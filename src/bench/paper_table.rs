//! `aobake bench paper-table`: the paper's timing table. A mesh sampled to several sizes, each
//! written as a point cloud without normals and baked with `paper`; the median time of the
//! normals and ao stages and of the whole bake (decode, index and encode too).

use std::path::PathBuf;
use std::time::Instant;

use super::{median_ms, read_mesh, BenchError, Writers};
use crate::geometry::sampling::sample_mesh;
use crate::options::{BakeOptions, DeviceChoice};
use crate::plan::{self, Decoding, StageName};
use crate::progress::Silent;

/// What to measure.
#[derive(Debug, Clone)]
pub struct PaperTableParams {
    /// The mesh to sample.
    pub model: PathBuf,
    /// Point counts, one row each.
    pub sizes: Vec<usize>,
    /// Runs per size (the median is reported; at least one runs).
    pub runs: usize,
    /// Where the estimator runs.
    pub device: DeviceChoice,
}

/// Writes the Markdown table to `out.table`, one row per size.
pub fn run(params: &PaperTableParams, out: Writers<'_>) -> Result<(), BenchError> {
    let PaperTableParams {
        model,
        sizes,
        runs,
        device,
    } = params;
    let runs = *runs;
    let table = out.table;
    let scene = read_mesh(
        model,
        "the paper table samples a mesh; this model has no triangles",
    )?;
    let dir = std::env::temp_dir().join(format!("aobake-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let threads = rayon::current_num_threads();
    writeln!(table, "aobake bench paper-table: {} sampled, point clouds without normals, {threads} threads, median of {runs} runs", model.display())?;
    writeln!(table)?;
    writeln!(table, "| points | device | normals (ms) | ao (ms) | whole bake (ms) | decode (ms) | index (ms) | encode (ms) |")?;
    writeln!(table, "|---:|---|---:|---:|---:|---:|---:|---:|")?;
    for &n in sizes {
        let samples = sample_mesh(&scene, n, 1)?;
        let input = dir.join(format!("points-{n}.ply"));
        let output = dir.join(format!("points-{n}.glb"));
        std::fs::write(
            &input,
            crate::io::ply_out::write_points(scene.origin, &samples.positions, None),
        )?;
        let opts = BakeOptions {
            method: crate::ao::Method::Paper,
            device: *device,
            ..Default::default()
        };
        let mut rows: Vec<[f64; 6]> = Vec::new();
        let mut used = String::new();
        for _ in 0..runs.max(1) {
            let start = Instant::now();
            let report = plan::bake_file(&input, &output, &opts, &Decoding::in_process(), &Silent)?;
            let whole = start.elapsed().as_secs_f64();
            used = report.device.clone();
            let s = |name| report.seconds(name).unwrap_or(0.0);
            rows.push([
                s(StageName::Normals),
                s(StageName::Ao),
                whole,
                s(StageName::Decode),
                s(StageName::Index),
                s(StageName::Encode),
            ]);
        }
        let median = |c: usize| median_ms(rows.iter().map(|r| r[c]).collect());
        writeln!(
            table,
            "| {n} | {used} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |",
            median(0),
            median(1),
            median(2),
            median(3),
            median(4),
            median(5)
        )?;
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
