//! The benchmark harnesses behind `aobake bench`: a layer above [`crate::plan`] that may use
//! any module of the library, and that no module below it uses.
//!
//! Each harness takes a small params struct and writes what it measures to [`Writers`]: the
//! table or JSON line that docs/benchmarks.md quotes to `table`, notes (a skipped model, a GPU
//! that cannot open) to `notes`. The CLI passes stdout and stderr; tests pass buffers.
//!
//! - [`paper_table`]: the paper's timing table, whole bakes of a sampled mesh per size.
//! - [`normals`]: the grid build and PCA normals, CPU against GPU.
//! - [`rays`]: raycast throughput against a mesh, one JSON line.
//! - [`accuracy`]: every estimator setting against closed forms and raycast on the mesh; its
//!   plot's labels are placed by [`labels`], its error maps drawn by [`error_map`].
//! - [`store`]: the durable job store's cost per job and its claims per second.

pub mod accuracy;
pub mod error_map;
pub mod labels;
pub mod normals;
pub mod paper_table;
pub mod rays;
pub mod store;

use std::path::Path;

use crate::ao::AoError;
use crate::geometry::sampling::SamplingError;
use crate::gpu::GpuError;
use crate::index::GridError;
use crate::io::IoError;
use crate::plan::BakeError;
use crate::scene::Scene;

/// Why a bench stopped. Wrapped errors keep their own message, so the CLI's line is the one it
/// printed when the harnesses lived in main.rs.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The model could not be read.
    #[error(transparent)]
    Model(#[from] IoError),
    /// The model has no triangles; `why` says what the bench needs them for.
    #[error("{path}: {why}")]
    NotAMesh { path: String, why: &'static str },
    /// A parameter out of its range.
    #[error("{0}")]
    BadParam(String),
    #[error(transparent)]
    Bake(#[from] BakeError),
    #[error(transparent)]
    Sampling(#[from] SamplingError),
    #[error(transparent)]
    Grid(#[from] GridError),
    #[error(transparent)]
    Ao(#[from] AoError),
    #[error(transparent)]
    Gpu(#[from] GpuError),
    /// Drawing the accuracy plot.
    #[error("plot: {0}")]
    Plot(String),
    #[error(transparent)]
    Labels(#[from] labels::LabelError),
    #[error(transparent)]
    ErrorMap(#[from] error_map::ErrorMapError),
    /// A temporary file, or the output writers.
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

/// Where a harness writes: `table` gets the results (stdout for the CLI), `notes` what the
/// user should know about the run (stderr).
pub struct Writers<'a> {
    pub table: &'a mut dyn std::io::Write,
    pub notes: &'a mut dyn std::io::Write,
}

/// Reads `path`, which must be a mesh; `why` ends the error when it is not.
fn read_mesh(path: &Path, why: &'static str) -> Result<Scene, BenchError> {
    let scene = crate::io::read_path(path)?;
    if !scene.is_mesh() {
        return Err(BenchError::NotAMesh {
            path: path.display().to_string(),
            why,
        });
    }
    Ok(scene)
}

/// The median of `v` (the upper one of an even count) in milliseconds; NaN when empty.
fn median_ms(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).map_or(f64::NAN, |s| s * 1e3)
}

/// The CPU model and thread count, for benchmark reports.
pub fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    format!(
        "{cpu}, {} threads, no GPU used",
        rayon::current_num_threads()
    )
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::*;

    fn bunny() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/bunny.ply")
    }

    /// Runs a harness into buffers; returns its result, the table and the notes.
    fn capture(
        run: impl FnOnce(Writers<'_>) -> Result<(), BenchError>,
    ) -> (Result<(), BenchError>, String, String) {
        let (mut table, mut notes) = (Vec::new(), Vec::new());
        let result = run(Writers {
            table: &mut table,
            notes: &mut notes,
        });
        let text = |b: Vec<u8>| String::from_utf8(b).unwrap();
        (result, text(table), text(notes))
    }

    #[test]
    fn paper_table_writes_a_header_and_a_row_per_size() {
        let params = paper_table::PaperTableParams {
            model: bunny(),
            sizes: vec![300, 400],
            runs: 1,
            device: crate::options::DeviceChoice::Cpu,
        };
        let (result, table, _) = capture(|out| paper_table::run(&params, out));
        result.unwrap();
        let lines: Vec<&str> = table.lines().collect();
        assert!(
            lines[0].starts_with("aobake bench paper-table: "),
            "{table}"
        );
        assert_eq!(lines[1], "");
        assert!(lines[2].starts_with("| points | device | normals (ms) |"));
        assert_eq!(lines[3], "|---:|---|---:|---:|---:|---:|---:|---:|");
        assert!(lines[4].starts_with("| 300 | cpu | "), "{}", lines[4]);
        assert!(lines[5].starts_with("| 400 | cpu | "), "{}", lines[5]);
        assert_eq!(lines.len(), 6);
    }

    /// The tracer comparisons' ray set: the estimator's path answers as each ray from the root,
    /// and a trace in groups hands every point to its closure once, at its rays' slots.
    #[test]
    fn tracer_rays_cut_pairs_answer_as_rays_from_the_root() {
        let scene = read_mesh(&bunny(), "a mesh").unwrap();
        let rays = rays::TracerRays::on_mesh(&scene, 700, 9, 0.25).unwrap();
        assert_eq!(rays.dirs.len(), 700 * 9);
        let ours =
            crate::ao::raycast::RayScene::triangles(&scene.positions, &scene.triangles).unwrap();
        let (from_root, _) = rays.trace_per_ray(&ours, 1);
        let (cut_pairs, _) = rays.trace_cut_pairs(&ours, 1);
        assert!(from_root == cut_pairs);
        assert!(from_root.iter().any(|h| *h) && from_root.iter().any(|h| !*h));
        let seen: Vec<std::sync::atomic::AtomicU32> =
            (0..700).map(|_| Default::default()).collect();
        let (_, _) = rays.trace(1, 16, |first, out| {
            assert_eq!(out.len() % 9, 0);
            for count in &seen[first..first + out.len() / 9] {
                count.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        });
        assert!(seen
            .iter()
            .all(|c| c.load(std::sync::atomic::Ordering::Relaxed) == 1));
        let row = rays.row(
            "x",
            std::time::Duration::ZERO,
            &(cut_pairs, std::time::Duration::from_secs(1)),
            Some(&from_root),
        );
        assert!(row.ends_with("| 0 |"), "{row}");
    }

    #[test]
    fn rays_writes_one_json_line() {
        let params = rays::RaysParams {
            model: bunny(),
            points: 200,
            rays: 4,
            radius: f32::INFINITY,
            runs: 1,
        };
        let (result, table, _) = capture(|out| rays::run(&params, out));
        result.unwrap();
        assert_eq!(table.lines().count(), 1);
        let line: serde_json::Value = serde_json::from_str(&table).unwrap();
        assert_eq!(line["radius"], "inf");
        assert_eq!(line["points"], 200);
        assert_eq!(line["rays_per_point"], 4);
        assert!(line["rays_per_second"].as_f64().unwrap() > 0.0);
    }

    #[test]
    fn bad_params_and_point_clouds_are_errors_before_any_output() {
        let params = normals::NormalsParams {
            model: bunny(),
            sizes: vec![100],
            runs: 1,
            k: 2,
        };
        let (result, table, _) = capture(|out| normals::run(&params, out));
        assert_eq!(
            result.unwrap_err().to_string(),
            "k must be in 3..=64, got 2"
        );
        assert!(table.is_empty());

        let dir = tempfile::tempdir().unwrap();
        let cloud = dir.path().join("cloud.xyz");
        std::fs::write(&cloud, "0 0 0\n1 0 0\n0 1 0\n0 0 1\n").unwrap();
        let params = rays::RaysParams {
            model: cloud.clone(),
            points: 10,
            rays: 4,
            radius: 0.25,
            runs: 1,
        };
        let (result, table, _) = capture(|out| rays::run(&params, out));
        let e = result.unwrap_err();
        assert!(matches!(e, BenchError::NotAMesh { .. }));
        assert_eq!(
            e.to_string(),
            format!("{}: the ray bench needs a mesh", cloud.display())
        );
        assert!(table.is_empty());
    }

    #[test]
    fn accuracy_notes_a_missing_model() {
        let dir = tempfile::tempdir().unwrap();
        let params = accuracy::AccuracyParams {
            out: dir.path().join("out"),
            models: vec![dir.path().join("missing.ply")],
            points: 200,
            seed: 1,
        };
        let (result, table, notes) = capture(|out| accuracy::run(&params, out));
        result.unwrap();
        assert_eq!(
            notes,
            format!(
                "aobake: skipping {} (not found)\n",
                dir.path().join("missing.ply").display()
            )
        );
        assert!(table.starts_with("# aobake bench accuracy"), "{table}");
        assert!(dir.path().join("out/accuracy.md").exists());
    }
}
