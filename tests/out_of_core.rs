//! Out-of-core bakes (`--memory-budget`, src/plan/tiled): a cloud forced into many tiles is
//! baked point for point as the in-core bake bakes it.
//!
//! The clouds are the bunny (assets/bunny.ply) sampled by area with a fixed seed, written as
//! binary PLY; the outputs are read back as the `.ply` layout the writer documents.

use std::path::{Path, PathBuf};

use aobake::io::ply_out::write_points;
use aobake::options::BakeOptions;
use aobake::plan::{self, Decoding, MemoryBudget, Report, RESERVED_BYTES, TILE_BYTES_PER_POINT};
use aobake::progress::Silent;

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

/// The bunny sampled to `count` points, with normals or bare.
fn bunny_cloud(dir: &Path, count: usize, normals: bool) -> PathBuf {
    let mesh = aobake::io::read_path(&repo("assets/bunny.ply")).unwrap();
    let s = aobake::geometry::sampling::sample_mesh(&mesh, count, 7).unwrap();
    let bytes = write_points(mesh.origin, &s.positions, normals.then_some(&s.normals[..]));
    let path = dir.join(format!("bunny-{count}-{normals}.ply"));
    std::fs::write(&path, bytes).unwrap();
    path
}

/// A baked `.ply` (8-bit colours, no bent normals): positions, normals, AO.
struct Baked {
    positions: Vec<[f64; 3]>,
    normals: Vec<[f32; 3]>,
    ao: Vec<f32>,
}

fn read_baked(path: &Path) -> Baked {
    let bytes = std::fs::read(path).unwrap();
    let end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .unwrap()
        + 11;
    let f64_at = |b: &[u8], i: usize| f64::from_le_bytes(b[i..i + 8].try_into().unwrap());
    let f32_at = |b: &[u8], i: usize| f32::from_le_bytes(b[i..i + 4].try_into().unwrap());
    let mut out = Baked {
        positions: Vec::new(),
        normals: Vec::new(),
        ao: Vec::new(),
    };
    for r in bytes[end..].chunks_exact(24 + 12 + 3 + 4) {
        out.positions
            .push([f64_at(r, 0), f64_at(r, 8), f64_at(r, 16)]);
        out.normals
            .push([f32_at(r, 24), f32_at(r, 28), f32_at(r, 32)]);
        out.ao.push(f32_at(r, 39));
    }
    out
}

/// A budget that loads at most `points` a tile.
fn budget(points: u64) -> MemoryBudget {
    MemoryBudget {
        bytes: RESERVED_BYTES + points * TILE_BYTES_PER_POINT,
        work_dir: None,
    }
}

fn tiles(report: &Report) -> u64 {
    report.params["tiles"]["count"].as_u64().unwrap()
}

/// Bakes `input` in memory and in tiles; returns both outputs and the tiled report.
fn both(dir: &Path, input: &Path, per_tile: u64) -> (Baked, Baked, Report) {
    let opts = BakeOptions::default();
    let (a, b) = (dir.join("in-core.ply"), dir.join("tiled.ply"));
    plan::bake_file(input, &a, &opts, &Decoding::in_process(), &Silent).unwrap();
    let report = plan::bake_file_tiled(input, &b, &opts, &budget(per_tile), &Silent).unwrap();
    (read_baked(&a), read_baked(&b), report)
}

/// With the input's normals, 5 million points in at least 8 tiles: the same positions and
/// normals, and the AO within 1e-4 at every point (the scene levels' sums may round apart),
/// equal bit for bit at nearly all (measured: all but a handful).
#[test]
fn five_million_points_in_tiles_bake_as_in_memory() {
    let dir = tempfile::tempdir().unwrap();
    let input = bunny_cloud(dir.path(), 5_000_000, true);
    let (core, tiled, report) = both(dir.path(), &input, 900_000);
    assert!(tiles(&report) >= 8, "{} tiles", tiles(&report));
    assert_eq!(core.positions, tiled.positions);
    assert_eq!(core.normals, tiled.normals);
    let diff: Vec<f32> = core
        .ao
        .iter()
        .zip(&tiled.ao)
        .map(|(a, b)| (a - b).abs())
        .collect();
    let worst = diff.iter().copied().fold(0.0, f32::max);
    let exact = diff.iter().filter(|d| **d == 0.0).count();
    assert!(worst <= 1e-4, "largest AO difference {worst}");
    assert!(
        exact as f64 >= 0.999 * diff.len() as f64,
        "{exact} exact of {}",
        diff.len()
    );
    // No work file is left beside the output.
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .filter(|n| n.to_string_lossy().starts_with('.'))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

/// A bare cloud: PCA normals per tile, turned to agree across tiles. They are the in-core
/// normals except where the two orientations pick different sides (measured: a few points in
/// 10^7), and the AO is equal wherever the normals are.
#[test]
fn a_bare_cloud_in_tiles_gets_the_in_memory_normals() {
    let dir = tempfile::tempdir().unwrap();
    let input = bunny_cloud(dir.path(), 1_000_000, false);
    let (core, tiled, report) = both(dir.path(), &input, 150_000);
    assert!(tiles(&report) >= 8, "{} tiles", tiles(&report));
    let n = core.ao.len();
    let same_normal: Vec<bool> = core
        .normals
        .iter()
        .zip(&tiled.normals)
        .map(|(a, b)| a == b)
        .collect();
    let differ = same_normal.iter().filter(|s| !**s).count();
    assert!(differ * 10_000 <= n, "{differ} normals of {n} differ");
    let worst = (0..n)
        .filter(|&i| same_normal[i])
        .map(|i| (core.ao[i] - tiled.ao[i]).abs())
        .fold(0.0, f32::max);
    assert!(
        worst <= 1e-4,
        "largest AO difference where the normals agree {worst}"
    );
}

/// What the tiled bake cannot do is one clear error, and no output file.
#[test]
fn what_tiles_cannot_bake_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let input = bunny_cloud(dir.path(), 20_000, false);
    let out = dir.path().join("out.ply");
    let opts = BakeOptions::default();
    let small = MemoryBudget {
        bytes: RESERVED_BYTES / 2,
        work_dir: None,
    };
    let err = plan::bake_file_tiled(&input, &out, &opts, &small, &Silent).unwrap_err();
    assert!(err.to_string().contains("memory budget"), "{err}");
    let raycast = BakeOptions {
        method: aobake::ao::Method::Raycast,
        ..BakeOptions::default()
    };
    let err = plan::bake_file_tiled(&input, &out, &raycast, &budget(5_000), &Silent).unwrap_err();
    assert!(err.to_string().contains("--method horizon"), "{err}");
    let glb = dir.path().join("out.glb");
    let err = plan::bake_file_tiled(&input, &glb, &opts, &budget(5_000), &Silent).unwrap_err();
    assert!(err.to_string().contains(".ply"), "{err}");
    // Denser than a tile may hold: one brick and its ring are more than 100 points.
    let err = plan::bake_file_tiled(&input, &out, &opts, &budget(100), &Silent).unwrap_err();
    assert!(err.to_string().contains("memory budget"), "{err}");
    assert!(!out.exists() && !glb.exists());
}

/// The CLI takes `--memory-budget` with a suffix and bakes a larger input in tiles.
#[test]
fn the_cli_bakes_out_of_core_under_a_budget() {
    let dir = tempfile::tempdir().unwrap();
    let input = bunny_cloud(dir.path(), 3_000_000, false);
    let out = dir.path().join("out.ply");
    let report = dir.path().join("report.json");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_aobake"))
        .args(["bake", "-q", "--memory-budget", "200M", "--report"])
        .arg(&report)
        .arg(&input)
        .arg("-o")
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let report: Report = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert!(tiles(&report) >= 2, "{} tiles", tiles(&report));
    assert_eq!(read_baked(&out).ao.len(), 3_000_000);
    let names: Vec<&str> = report
        .stages
        .iter()
        .map(|s| s.stage.name().as_str())
        .collect();
    assert_eq!(names, ["decode", "normals", "index", "ao", "encode"]);
}

/// An XYZ list streams too: the same bake as in memory, with its normals.
#[test]
fn an_xyz_list_bakes_in_tiles_as_in_memory() {
    let dir = tempfile::tempdir().unwrap();
    let mesh = aobake::io::read_path(&repo("assets/bunny.ply")).unwrap();
    let s = aobake::geometry::sampling::sample_mesh(&mesh, 200_000, 3).unwrap();
    let mut text = String::from("# x y z nx ny nz\n");
    for (p, n) in s.positions.iter().zip(&s.normals) {
        let w = mesh.origin + p.as_dvec3();
        text.push_str(&format!(
            "{} {} {} {} {} {}\n",
            w.x, w.y, w.z, n.x, n.y, n.z
        ));
    }
    let input = dir.path().join("bunny.xyz");
    std::fs::write(&input, text).unwrap();
    let (core, tiled, report) = both(dir.path(), &input, 40_000);
    assert!(tiles(&report) >= 4, "{} tiles", tiles(&report));
    assert_eq!(core.normals, tiled.normals);
    let worst = core
        .ao
        .iter()
        .zip(&tiled.ao)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(worst <= 1e-4, "largest AO difference {worst}");
}
