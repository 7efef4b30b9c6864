//! Out-of-core bakes (`--memory-budget`, src/plan/tiled): a cloud forced into many tiles is
//! baked point for point as the in-core bake bakes it.
//!
//! The clouds are the bunny (assets/bunny.ply) sampled by area with a fixed seed, written as
//! binary PLY; the outputs are read back as the `.ply` layout the writer documents.

mod common;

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
    colors: Vec<[u8; 3]>,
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
        colors: Vec::new(),
        ao: Vec::new(),
    };
    for r in bytes[end..].chunks_exact(24 + 12 + 3 + 4) {
        out.positions
            .push([f64_at(r, 0), f64_at(r, 8), f64_at(r, 16)]);
        out.normals
            .push([f32_at(r, 24), f32_at(r, 28), f32_at(r, 32)]);
        out.colors.push([r[36], r[37], r[38]]);
        out.ao.push(f32_at(r, 39));
    }
    out
}

/// How far a tiled bake is from the in-memory one when normals may be turned: the points
/// whose normals differ, and the largest AO difference where they agree.
fn agreement(core: &Baked, tiled: &Baked) -> (usize, f32) {
    let same = |i: usize| core.normals[i] == tiled.normals[i];
    let n = core.ao.len();
    let differ = (0..n).filter(|&i| !same(i)).count();
    let worst = (0..n)
        .filter(|&i| same(i))
        .map(|i| (core.ao[i] - tiled.ao[i]).abs())
        .fold(0.0, f32::max);
    (differ, worst)
}

/// A budget that loads at most `points` a tile.
fn budget(points: u64) -> MemoryBudget {
    MemoryBudget {
        bytes: RESERVED_BYTES + points * TILE_BYTES_PER_POINT,
        work_dir: None,
        max_points: None,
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
    let (differ, worst) = agreement(&core, &tiled);
    assert!(differ * 10_000 <= n, "{differ} normals of {n} differ");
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
        max_points: None,
    };
    let err = plan::bake_file_tiled(&input, &out, &opts, &small, &Silent).unwrap_err();
    assert!(err.to_string().contains("memory budget"), "{err}");
    let raycast = BakeOptions {
        method: aobake::ao::Method::Raycast,
        ..BakeOptions::default()
    };
    let err = plan::bake_file_tiled(&input, &out, &raycast, &budget(5_000), &Silent).unwrap_err();
    assert!(err.to_string().contains("--method horizon"), "{err}");
    let glb = dir.path().join("out.usda");
    let err = plan::bake_file_tiled(&input, &glb, &opts, &budget(5_000), &Silent).unwrap_err();
    assert!(err.to_string().contains(".ply or .glb"), "{err}");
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
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_aobake"))
        .args(["bake", "-q", "--memory-budget", "200M", "--report"])
        .arg(&report)
        .arg(&input)
        .arg("-o")
        .arg(&out)
        .spawn()
        .unwrap();
    // The acceptance point: the bake's peak RSS within its budget (and a real reading).
    let (code, peak) = wait_with_peak_rss(child);
    assert_eq!(code, 0);
    assert!(peak > 0, "no VmHWM read");
    assert!(
        peak <= 200 << 20,
        "peak RSS {peak} bytes over the 200 MiB budget"
    );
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

/// The bunny as a LAS or LAZ scan: Z up, georeferenced far from the origin, 16-bit colours.
fn bunny_las(dir: &Path, count: usize, laz: bool) -> PathBuf {
    let mesh = aobake::io::read_path(&repo("assets/bunny.ply")).unwrap();
    let s = aobake::geometry::sampling::sample_mesh(&mesh, count, 5).unwrap();
    let mut builder = las::Builder::from((1, 4));
    builder.point_format = las::point::Format::new(2).unwrap();
    builder.point_format.is_compressed = laz;
    let t = |offset| las::Transform {
        scale: 1e-6,
        offset,
    };
    builder.transforms = las::Vector {
        x: t(5.0e5),
        y: t(4.0e6),
        z: t(100.0),
    };
    let path = dir.join(if laz { "bunny.laz" } else { "bunny.las" });
    let mut w = las::Writer::from_path(&path, builder.into_header().unwrap()).unwrap();
    for (i, p) in s.positions.iter().enumerate() {
        let w64 = mesh.origin + p.as_dvec3();
        let c = (i % 60_000) as u16;
        w.write_point(las::Point {
            // Z up: the bunny's Y becomes the height.
            x: 5.0e5 + w64.x,
            y: 4.0e6 - w64.z,
            z: 100.0 + w64.y,
            color: Some(las::Color::new(c, 65_535 - c, 30_000)),
            ..Default::default()
        })
        .unwrap();
    }
    w.close().unwrap();
    path
}

/// LAS and LAZ stream by batches: the normals (oriented with Z, the geospatial up) are the
/// in-memory ones (measured: every one), and the AO and colours are the in-memory bake's
/// wherever the normals are.
#[test]
fn las_and_laz_bake_in_tiles_as_in_memory() {
    let dir = tempfile::tempdir().unwrap();
    for laz in [false, true] {
        let input = bunny_las(dir.path(), 300_000, laz);
        let (core, tiled, report) = both(dir.path(), &input, 60_000);
        assert_scan_agrees(&core, &tiled, &report, &format!("laz {laz}"));
    }
}

/// A scan baked in 4 tiles or more against the in-memory bake: the same positions, at most
/// 0.1% of the normals apart, the AO within 1e-4 where they agree, and the colours' shade the
/// same wherever the AO is (a LAS's colour scale is known after the first pass).
fn assert_scan_agrees(core: &Baked, tiled: &Baked, report: &Report, what: &str) {
    assert!(tiles(report) >= 4, "{what}: {} tiles", tiles(report));
    assert_eq!(core.positions, tiled.positions, "{what}");
    let n = core.ao.len();
    let (differ, worst) = agreement(core, tiled);
    assert!(
        differ * 1_000 <= n,
        "{what}: {differ} normals of {n} differ"
    );
    assert!(
        worst <= 1e-4,
        "{what}: largest AO difference where the normals agree {worst}"
    );
    let shade_differs = (0..n)
        .filter(|&i| core.ao[i] == tiled.ao[i] && core.colors[i] != tiled.colors[i])
        .count();
    assert_eq!(shade_differs, 0, "{what}");
}

/// The bunny as an E57 of three scans: the half with x below the centre seen by a scanner on
/// its left (a translation), the other half by one on its right (a half turn about Z and a
/// translation), and every tenth point as a scan with no pose, whose scanner is unknown. 8-bit
/// colours. Z up, far from the origin.
fn bunny_e57(dir: &Path, count: usize) -> PathBuf {
    use e57::{Quaternion, Record, RecordValue, Transform, Translation};
    let mesh = aobake::io::read_path(&repo("assets/bunny.ply")).unwrap();
    let s = aobake::geometry::sampling::sample_mesh(&mesh, count, 9).unwrap();
    let world: Vec<glam::DVec3> = s
        .positions
        .iter()
        .map(|p| {
            let w = mesh.origin + p.as_dvec3();
            glam::DVec3::new(3.0e5 + w.x, 5.0e6 - w.z, 50.0 + w.y)
        })
        .collect();
    let centre = world.iter().copied().sum::<glam::DVec3>() / world.len() as f64;
    let unit = Quaternion {
        w: 1.0,
        x: 0.0,
        y: 0.0,
        z: 0.0,
    };
    let half_turn = Quaternion {
        w: 0.0,
        x: 0.0,
        y: 0.0,
        z: 1.0,
    };
    let scans = [
        (Some((unit, centre - glam::DVec3::X * 0.5)), 0),
        (Some((half_turn, centre + glam::DVec3::X * 0.5)), 1),
        (None, 2),
    ];
    let path = dir.join("bunny.e57");
    let mut w = e57::E57Writer::from_file(&path, "aobake-out-of-core").unwrap();
    for (pose, which) in scans {
        let prototype = vec![
            Record::CARTESIAN_X_F64,
            Record::CARTESIAN_Y_F64,
            Record::CARTESIAN_Z_F64,
            Record::COLOR_RED_U8,
            Record::COLOR_GREEN_U8,
            Record::COLOR_BLUE_U8,
        ];
        let mut pc = w
            .add_pointcloud(&format!("scan-{which}"), prototype)
            .unwrap();
        let translation = pose.as_ref().map_or(glam::DVec3::ZERO, |p| p.1);
        if let Some((rotation, t)) = &pose {
            pc.set_transform(Some(Transform {
                rotation: rotation.clone(),
                translation: Translation {
                    x: t.x,
                    y: t.y,
                    z: t.z,
                },
            }));
        }
        for (i, p) in world.iter().enumerate() {
            let scan = match i % 10 {
                0 => 2,
                _ if p.x < centre.x => 0,
                _ => 1,
            };
            if scan != which {
                continue;
            }
            // The scan's own coordinates: its pose undone (the half turn negates x and y).
            let mut local = *p - translation;
            if which == 1 {
                local = glam::DVec3::new(-local.x, -local.y, local.z);
            }
            let c = (i % 256) as i64;
            pc.add_point(vec![
                RecordValue::Double(local.x),
                RecordValue::Double(local.y),
                RecordValue::Double(local.z),
                RecordValue::Integer(c),
                RecordValue::Integer(255 - c),
                RecordValue::Integer(128),
            ])
            .unwrap();
        }
        pc.finalize().unwrap();
    }
    w.finalize().unwrap();
    path
}

/// An E57 streams scan by scan: the positions, colours and normals (turned toward each scan's
/// scanner where it is known, oriented per tile where it is not) are the in-memory bake's, and
/// so is the AO wherever the normals are.
#[test]
fn an_e57_bakes_in_tiles_as_in_memory() {
    let dir = tempfile::tempdir().unwrap();
    let input = bunny_e57(dir.path(), 300_000);
    let (core, tiled, report) = both(dir.path(), &input, 60_000);
    assert_eq!(core.positions.len(), 300_000);
    assert_scan_agrees(&core, &tiled, &report, "e57");
    let n = core.ao.len();
    // The scanners decided the side: most normals of the two posed halves face their scanner.
    let scene = aobake::io::read_path(&input).unwrap();
    let vp = scene
        .viewpoints
        .as_ref()
        .expect("the posed scans know their scanners");
    let facing = (0..n)
        .filter(|&i| vp[i].is_finite())
        .filter(|&i| glam::Vec3::from(tiled.normals[i]).dot(vp[i] - scene.positions[i]) >= 0.0)
        .count();
    let posed = vp.iter().filter(|v| v.is_finite()).count();
    assert!(posed > n / 2, "{posed} posed points");
    assert_eq!(
        facing, posed,
        "every posed point's normal faces its scanner"
    );
}

/// Hostile files are one clear error each, with no output and no work files left: a header
/// that claims more points than the file holds, a NaN coordinate, a bad line deep in an XYZ
/// list, a LAS cut short, E57 records of no bits and an E57 page that fails its checksum.
#[test]
fn hostile_streamed_inputs_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.ply");
    let opts = BakeOptions::default();
    let bake = |input: &Path| {
        plan::bake_file_tiled(input, &out, &opts, &budget(10_000), &Silent)
            .unwrap_err()
            .to_string()
    };
    let header = |count: u64| {
        format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex {count}\nproperty float x\n\
             property float y\nproperty float z\nend_header\n"
        )
        .into_bytes()
    };
    let huge = dir.path().join("huge.ply");
    let mut bytes = header(1_000_000_000_000);
    bytes.extend([0u8; 120]);
    std::fs::write(&huge, bytes).unwrap();
    assert!(bake(&huge).contains("header declares"), "{}", bake(&huge));
    let nan = dir.path().join("nan.ply");
    let mut bytes = header(3);
    for v in [0.0f32, 0.0, 0.0, 1.0, f32::NAN, 0.0, 2.0, 0.0, 1.0] {
        bytes.extend(v.to_le_bytes());
    }
    std::fs::write(&nan, bytes).unwrap();
    assert!(bake(&nan).contains("non-finite"), "{}", bake(&nan));
    let xyz = dir.path().join("bad.xyz");
    let mut text: String = (0..5000).map(|i| format!("{i} {} 0\n", i % 7)).collect();
    text.push_str("1 2 three\n");
    std::fs::write(&xyz, text).unwrap();
    assert!(bake(&xyz).contains("line 5001"), "{}", bake(&xyz));
    let las = bunny_las(dir.path(), 20_000, false);
    let whole = std::fs::read(&las).unwrap();
    std::fs::write(&las, &whole[..whole.len() / 2]).unwrap();
    assert!(bake(&las).contains("LAS"), "{}", bake(&las));
    // An E57 whose records take no bits (refused when opened), and one with a byte flipped
    // deep in its points (refused by the page's checksum while the scan streams).
    let (zero_bits, _, _) = common::hostile::e57_zero_bit_fields();
    let zero = dir.path().join("zero.e57");
    std::fs::write(&zero, zero_bits).unwrap();
    assert!(bake(&zero).contains("0 bits"), "{}", bake(&zero));
    let e57 = bunny_e57(dir.path(), 20_000);
    let mut bytes = std::fs::read(&e57).unwrap();
    let at = bytes.len() / 2;
    bytes[at] ^= 0x5a;
    std::fs::write(&e57, bytes).unwrap();
    assert!(bake(&e57).contains("E57"), "{}", bake(&e57));
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.') || n == "out.ply")
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

/// A `.glb`'s JSON and its buffer's views as (offset, length).
fn glb_sections(path: &Path) -> (serde_json::Value, Vec<Vec<u8>>) {
    let b = std::fs::read(path).unwrap();
    let u32_at = |i: usize| u32::from_le_bytes(b[i..i + 4].try_into().unwrap()) as usize;
    let json_len = u32_at(12);
    let doc: serde_json::Value = serde_json::from_slice(&b[20..20 + json_len]).unwrap();
    let bin = 20 + json_len + 8;
    let views = doc["bufferViews"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| {
            let (o, l) = (
                v["byteOffset"].as_u64().unwrap() as usize,
                v["byteLength"].as_u64().unwrap() as usize,
            );
            b[bin + o..bin + o + l].to_vec()
        })
        .collect();
    (doc, views)
}

/// A `.glb` out of core: its positions, normals and colours are the in-memory bake's byte for
/// byte, its `_AO` within 1e-4, its report embedded, and the Khronos validator accepts it.
#[test]
fn a_glb_in_tiles_is_the_in_memory_glb() {
    let dir = tempfile::tempdir().unwrap();
    let input = bunny_cloud(dir.path(), 400_000, true);
    let opts = BakeOptions::default();
    let (a, b) = (dir.path().join("in-core.glb"), dir.path().join("tiled.glb"));
    plan::bake_file(&input, &a, &opts, &Decoding::in_process(), &Silent).unwrap();
    let report = plan::bake_file_tiled(&input, &b, &opts, &budget(80_000), &Silent).unwrap();
    assert!(tiles(&report) >= 4, "{} tiles", tiles(&report));
    let ((doc_a, core), (doc_b, tiled)) = (glb_sections(&a), glb_sections(&b));
    assert_eq!(doc_a["accessors"], doc_b["accessors"]);
    assert_eq!(doc_a["nodes"], doc_b["nodes"]);
    assert_eq!(&core[..3], &tiled[..3], "positions, normals and colours");
    let floats = |v: &[u8]| -> Vec<f32> {
        v.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    let worst = floats(&core[3])
        .iter()
        .zip(floats(&tiled[3]))
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    assert!(worst <= 1e-4, "largest AO difference {worst}");
    let embedded = &doc_b["meshes"][0]["extras"]["aobake"];
    assert_eq!(embedded["params"]["tiles"]["count"], tiles(&report));
    if let Some(report) = common::validator::assert_valid(&b) {
        let warnings = common::validator::messages(&report, 1);
        assert!(warnings.is_empty(), "validator warnings: {warnings:?}");
    }
}

/// Normals given at most points and missing (zero) at some: the missing ones are estimated and
/// oriented to the given ones, as in memory, and the AO follows.
#[test]
fn missing_normals_are_filled_in_tiles_as_in_memory() {
    let dir = tempfile::tempdir().unwrap();
    let mesh = aobake::io::read_path(&repo("assets/bunny.ply")).unwrap();
    let s = aobake::geometry::sampling::sample_mesh(&mesh, 300_000, 9).unwrap();
    let normals: Vec<glam::Vec3> = s
        .normals
        .iter()
        .enumerate()
        .map(|(i, n)| if i % 20 == 0 { glam::Vec3::ZERO } else { *n })
        .collect();
    let input = dir.path().join("some-normals.ply");
    std::fs::write(
        &input,
        write_points(mesh.origin, &s.positions, Some(&normals)),
    )
    .unwrap();
    let (core, tiled, report) = both(dir.path(), &input, 60_000);
    assert!(tiles(&report) >= 4, "{} tiles", tiles(&report));
    let n = core.ao.len();
    let (differ, worst) = agreement(&core, &tiled);
    assert!(differ * 1_000 <= n, "{differ} normals of {n} differ");
    assert!(
        worst <= 1e-4,
        "largest AO difference where the normals agree {worst}"
    );
}

/// Waits for `child`: its exit code and its peak RSS in bytes, the largest `VmHWM` of
/// /proc/PID/status read every 10 ms while it runs (the high-water mark of its own memory
/// since its exec). Not `wait4`'s `ru_maxrss`: a child spawned with vfork records this test
/// process's own peak as its own at exec (measured: 615 MB while the 5-million-point test ran
/// beside it).
fn wait_with_peak_rss(mut child: std::process::Child) -> (i32, u64) {
    let status_path = format!("/proc/{}/status", child.id());
    let mut peak = 0u64;
    loop {
        if let Ok(text) = std::fs::read_to_string(&status_path) {
            let hwm = text
                .lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok());
            peak = peak.max(hwm.unwrap_or(0) * 1024);
        }
        if let Some(status) = child.try_wait().unwrap() {
            return (status.code().unwrap_or(-1), peak);
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
}
