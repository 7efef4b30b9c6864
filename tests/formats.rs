//! The formats users have (issue 6): USD in and out (checked against Pixar's usd-core), LAS/LAZ
//! at georeferenced coordinates (made with laspy), E57 with two posed scans, PLY and .gltf+.bin
//! output, and hostile files of each kind; our PLY and USD opened by the tools their users have
//! (issue 19: usd-core's validators, CloudCompare, Open3D, plyfile).
//!
//! Fixtures are made at test time by `tests/support/formats_fixtures.py` (usd-core, laspy,
//! lazrs, open3d, plyfile) and by the `e57` crate's writer; nothing binary is committed.
//! Without the Python packages a test that needs them skips with the reason on stderr, unless
//! `AOBAKE_REQUIRE_PY=1` (set by .ci/run), where their absence is a failure; CloudCompare (and
//! xvfb-run) likewise with `AOBAKE_REQUIRE_CLOUDCOMPARE=1`.

// Parallel arrays (ours and the reference's) are compared index by index.
#![allow(clippy::needless_range_loop)]

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::validator;
use serde_json::Value;

use common::cli::aobake;
use common::python;

fn bake(input: &Path, output: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "bake",
        input.to_str().unwrap(),
        "-o",
        output.to_str().unwrap(),
        "--device",
        "cpu",
    ];
    args.extend_from_slice(extra);
    aobake(&args)
}

fn assert_ok(out: &Output, what: &str) {
    assert!(
        out.status.success(),
        "{what} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The bake failed with one line on stderr, a non-zero exit, no panic, and no output file.
fn assert_refused(out: &Output, output: &Path, what: &str) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "{what}: should fail");
    assert_ne!(out.status.code(), Some(101), "{what}: panicked: {stderr}");
    assert!(!stderr.contains("panicked"), "{what}: {stderr}");
    assert_eq!(stderr.trim_end().lines().count(), 1, "{what}: {stderr}");
    assert!(!output.exists(), "{what}: left an output file");
    let dir = output.parent().unwrap();
    let bin = output.with_extension("bin");
    assert!(!bin.exists(), "{what}: left {}", bin.display());
    let leftovers: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{what}: left {leftovers:?}");
    stderr
}

// ---------------------------------------------------------------------------------------------
// Python fixtures

/// Whether Python has `modules`, else the test skips (see tests/common/python.rs).
fn have_python(modules: &str) -> bool {
    python::have(modules, "usd-core laspy lazrs open3d plyfile")
}

fn fixture(args: &[&str]) -> Value {
    python::fixture("formats_fixtures.py", args)
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

// ---------------------------------------------------------------------------------------------
// Reading our glTF with the node translation in f64

struct Glb {
    translation: [f64; 3],
    positions: Vec<[f32; 3]>,
    colors: Vec<[f32; 4]>,
    ao: Vec<f32>,
    normals: Vec<[f32; 3]>,
    /// `_BENT_NORMAL`, empty without the bent_normals effect.
    bent_normals: Vec<[f32; 3]>,
    json: Value,
}

impl Glb {
    fn world(&self, i: usize) -> [f64; 3] {
        let q = self.positions[i];
        [
            self.translation[0] + f64::from(q[0]),
            self.translation[1] + f64::from(q[1]),
            self.translation[2] + f64::from(q[2]),
        ]
    }
}

fn floats(bin: &[u8], json: &Value, accessor: usize) -> Vec<f32> {
    let a = &json["accessors"][accessor];
    let v = &json["bufferViews"][a["bufferView"].as_u64().unwrap() as usize];
    let start = v["byteOffset"].as_u64().unwrap_or(0) as usize;
    let len = v["byteLength"].as_u64().unwrap() as usize;
    bin[start..start + len]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn parse_gltf(json: Value, bin: &[u8]) -> Glb {
    let node = &json["nodes"][0];
    let translation = match node["translation"].as_array() {
        Some(t) => [
            t[0].as_f64().unwrap(),
            t[1].as_f64().unwrap(),
            t[2].as_f64().unwrap(),
        ],
        None => [0.0; 3],
    };
    let attrs = json["meshes"][0]["primitives"][0]["attributes"].clone();
    let get = |name: &str| floats(bin, &json, attrs[name].as_u64().unwrap() as usize);
    let pos = get("POSITION");
    let nrm = get("NORMAL");
    let col = get("COLOR_0");
    let ao = get("_AO");
    let bent = match attrs["_BENT_NORMAL"].as_u64() {
        Some(a) => floats(bin, &json, a as usize),
        None => Vec::new(),
    };
    Glb {
        translation,
        positions: pos.chunks(3).map(|c| [c[0], c[1], c[2]]).collect(),
        normals: nrm.chunks(3).map(|c| [c[0], c[1], c[2]]).collect(),
        colors: col.chunks(4).map(|c| [c[0], c[1], c[2], c[3]]).collect(),
        ao,
        bent_normals: bent.chunks(3).map(|c| [c[0], c[1], c[2]]).collect(),
        json,
    }
}

fn read_glb(path: &Path) -> Glb {
    let b = std::fs::read(path).unwrap();
    assert_eq!(&b[..4], b"glTF");
    let json_len = u32::from_le_bytes(b[12..16].try_into().unwrap()) as usize;
    let json: Value = serde_json::from_slice(&b[20..20 + json_len]).unwrap();
    let bin = &b[20 + json_len + 8..];
    parse_gltf(json, bin)
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn vec3s(v: &Value) -> Vec<[f64; 3]> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|p| {
            let p = p.as_array().unwrap();
            [
                p[0].as_f64().unwrap(),
                p[1].as_f64().unwrap(),
                p[2].as_f64().unwrap(),
            ]
        })
        .collect()
}

fn linear_to_srgb(c: f64) -> f64 {
    if c <= 0.003_130_8 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

/// The sRGB value of a linear colour channel over `scale` (255 or 65535), unrounded: a byte
/// written for it is within half a step (and a little, for f32 against f64 at a half).
fn srgb_at(linear: f32, scale: f64) -> f64 {
    linear_to_srgb(f64::from(linear).clamp(0.0, 1.0)) * scale
}

/// `got` is `srgb_at(linear, scale)` rounded, either way at an exact half.
fn assert_srgb(got: f64, linear: f32, scale: f64, what: &str) {
    let want = srgb_at(linear, scale);
    assert!(
        (got - want).abs() <= 0.5 + 1e-2,
        "{what}: {got}, the sRGB value of linear {linear} is {want} of {scale}"
    );
}

fn srgb_to_linear(c: f64) -> f64 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

// ---------------------------------------------------------------------------------------------
// USD in

#[test]
fn usd_points_from_usd_core_keep_transforms_order_colours_and_up_axis() {
    if !have_python("pxr") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    for ext in ["usda", "usdc"] {
        let input = dir.path().join(format!("points.{ext}"));
        let expected = fixture(&["usd-points", p(&input)]);
        let world = vec3s(&expected["world"]);
        let colors = vec3s(&expected["colors"]);
        assert_eq!(expected["up"], "Z");
        let out = dir.path().join(format!("points-{ext}.glb"));
        // value 0: the colour is the input colour exactly, whatever the AO.
        let res = bake(&input, &out, &["--value", "0", "--method", "horizon"]);
        assert_ok(&res, ext);
        validator::assert_valid(&out);
        let g = read_glb(&out);
        assert_eq!(
            g.positions.len(),
            world.len(),
            "{ext}: the inactive prim is not read"
        );
        for (i, w) in world.iter().enumerate() {
            let d = dist(g.world(i), *w);
            assert!(
                d < 1e-5,
                "{ext}: point {i} at {:?}, usd-core says {w:?}",
                g.world(i)
            );
            for k in 0..3 {
                assert!(
                    (f64::from(g.colors[i][k]) - colors[i][k]).abs() < 1e-6,
                    "{ext}: colour {i}"
                );
            }
        }
        // Normals (0, 0, 1) given in the file, transformed by the prims' rotations: all the
        // same direction, the plane's, and not the file's raw +Z.
        let n0 = g.normals[0];
        assert!(g
            .normals
            .iter()
            .all(|n| (n[0] * n0[0] + n[1] * n0[1] + n[2] * n0[2]) > 0.999));
        assert!(n0[2] < 0.99, "normals were not transformed: {n0:?}");
        // The stage's upAxis Z is the ground effect's up, as the report says.
        assert_eq!(g.json["meshes"][0]["extras"]["aobake"]["params"]["up"], "z");
    }
    // --up overrides the stage.
    let input = dir.path().join("points.usda");
    let out = dir.path().join("up.glb");
    assert_ok(
        &bake(&input, &out, &["--up", "y", "--effects", "ao,ground"]),
        "up",
    );
    assert_eq!(
        read_glb(&out).json["meshes"][0]["extras"]["aobake"]["params"]["up"],
        "y"
    );
}

/// Every sample lies on the quad usd-core places in the world.
fn assert_on_quad(g: &Glb, corners: &[[f64; 3]], what: &str) {
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let (o, u, v) = (
        corners[0],
        sub(corners[1], corners[0]),
        sub(corners[3], corners[0]),
    );
    let (uu, vv) = (dot(u, u), dot(v, v));
    assert!(dot(u, v).abs() < 1e-9, "the fixture's quad is a rectangle");
    let mut seen_u = (f64::MAX, f64::MIN);
    for i in 0..g.positions.len() {
        let d = sub(g.world(i), o);
        let (a, b) = (dot(d, u) / uu, dot(d, v) / vv);
        let off = sub(
            d,
            [
                a * u[0] + b * v[0],
                a * u[1] + b * v[1],
                a * u[2] + b * v[2],
            ],
        );
        let off = dot(off, off).sqrt();
        assert!(
            off < 1e-4,
            "{what}: sample {i} is {off} off the quad's plane"
        );
        assert!(
            (-1e-5..=1.0 + 1e-5).contains(&a) && (-1e-5..=1.0 + 1e-5).contains(&b),
            "{what}: sample {i} at ({a}, {b}) is outside the quad"
        );
        seen_u = (seen_u.0.min(a), seen_u.1.max(a));
    }
    assert!(
        seen_u.0 < 0.05 && seen_u.1 > 0.95,
        "{what}: samples cover the quad"
    );
}

#[test]
fn usd_meshes_from_usd_core_are_sampled_on_the_transformed_surface_usdc_and_usdz() {
    if !have_python("pxr") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let usdc = dir.path().join("quad.usdc");
    let expected = fixture(&["usd-mesh", p(&usdc)]);
    let corners = vec3s(&expected["corners"]);
    let usdz = dir.path().join("quad.usdz");
    assert_eq!(fixture(&["usdz", p(&usdc), p(&usdz)])["ok"], true);
    for input in [&usdc, &usdz] {
        let out = dir.path().join("quad.glb");
        assert_ok(&bake(input, &out, &["--points", "3000"]), p(input));
        validator::assert_valid(&out);
        let g = read_glb(&out);
        assert_eq!(g.positions.len(), 3000);
        assert_on_quad(&g, &corners, p(input));
    }
}

// ---------------------------------------------------------------------------------------------
// USD out, opened by usd-core

#[test]
fn usd_written_by_aobake_is_read_by_usd_core_value_by_value() {
    if !have_python("pxr") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // A cloud far from the origin, so the translate op must carry the offset in double.
    let mut xyz = String::new();
    for i in 0..40 {
        for j in 0..40 {
            let (x, y) = (f64::from(i) * 0.02, f64::from(j) * 0.02);
            let z = 0.05 * (x * 7.0).sin() * (y * 5.0).cos();
            xyz.push_str(&format!("{} {} {}\n", 5.0e5 + x, 4.0e6 + y, 300.0 + z));
        }
    }
    let input = dir.path().join("far.xyz");
    std::fs::write(&input, xyz).unwrap();
    let glb = dir.path().join("far.glb");
    assert_ok(&bake(&input, &glb, &["--value", "0.8"]), "glb");
    let g = read_glb(&glb);
    for ext in ["usda", "usdz"] {
        let out = dir.path().join(format!("far.{ext}"));
        assert_ok(&bake(&input, &out, &["--value", "0.8"]), ext);
        let u = fixture(&["usd-read", p(&out)]);
        assert_eq!(u["count"], 1600, "{ext}");
        assert_eq!(u["path"], "/aobake");
        assert_eq!(u["default_prim"], "/aobake");
        assert_eq!(u["up"], "Y");
        assert_eq!(u["display_color_interpolation"], "vertex");
        assert_eq!(u["display_color_type"], "color3f[]");
        assert_eq!(u["ao_interpolation"], "vertex");
        assert_eq!(u["ao_type"], "float[]");
        assert_eq!(u["widths_interpolation"], "vertex");
        assert_eq!(u["ops"][0][0], "xformOp:translate");
        assert_eq!(
            u["ops"][0][1], true,
            "{ext}: the translate op is double precision"
        );
        let report: Value =
            serde_json::from_str(u["custom_data"]["aobake"].as_str().unwrap()).unwrap();
        assert_eq!(
            report["method"],
            g.json["meshes"][0]["extras"]["aobake"]["method"]
        );
        let world = vec3s(&u["world"]);
        let colors = vec3s(&u["display_color"]);
        let normals = vec3s(&u["normals"]);
        let ao: Vec<f64> = u["ao"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let widths: Vec<f64> = u["widths"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        for i in 0..1600 {
            let d = dist(world[i], g.world(i));
            assert!(d < 1e-6, "{ext}: point {i} is {d} from the glTF's");
            // Both are f32 values: equal as f32 (the JSON between may not round-trip the last
            // bit of a double).
            assert_eq!(ao[i] as f32, g.ao[i], "{ext}: ao {i}");
            for k in 0..3 {
                assert_eq!(colors[i][k] as f32, g.colors[i][k], "{ext}: colour {i}");
                assert!((normals[i][k] - f64::from(g.normals[i][k])).abs() < 1e-6);
            }
            // The grid spacing is 0.02: every point's nearest neighbour is there.
            assert!(
                (widths[i] - 0.02).abs() < 1e-3,
                "{ext}: width {i} = {}",
                widths[i]
            );
        }
    }
}

/// Issue 19: usd-core's validators (all of them, as `usdchecker` runs them) find no error in
/// our USD; `metersPerUnit` is authored as 1 (glTF's metre: unauthored, usd-core and Blender
/// take centimetres), `upAxis` is kept, and the Points prim's `extent` is what usd-core
/// computes from its points and widths, placed in the world by the translate (the cloud sits at
/// 5e5 m, so an extent that left out or doubled the offset would be far off).
#[test]
fn usd_output_passes_usd_core_validation_with_units_and_extent() {
    if !have_python("pxr") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut xyz = String::new();
    for i in 0..30 {
        for j in 0..30 {
            let (x, y) = (f64::from(i) * 0.02, f64::from(j) * 0.03);
            let z = 0.05 * (x * 7.0).sin() * (y * 5.0).cos();
            xyz.push_str(&format!("{} {} {}\n", 5.0e5 + x, 4.0e6 + y, 300.0 + z));
        }
    }
    let input = dir.path().join("far.xyz");
    std::fs::write(&input, xyz).unwrap();
    for (ext, extra, up) in [
        ("usda", &[][..], "Y"),
        ("usdz", &[][..], "Y"),
        (
            "usda",
            &["--up", "z", "--effects", "ao,bent_normals"][..],
            "Z",
        ),
    ] {
        let out = dir.path().join(format!("far.{ext}"));
        assert_ok(&bake(&input, &out, extra), ext);
        let v = fixture(&["usd-validate", p(&out)]);
        let what = format!("{ext} {extra:?}");
        assert!(v["validators"].as_u64().unwrap() > 10, "{what}: {v}");
        let errors: Vec<&Value> = v["issues"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|e| e["type"] == "Error")
            .collect();
        assert!(errors.is_empty(), "{what}: usd-core reports {errors:?}");
        assert_eq!(v["meters_per_unit_authored"], true, "{what}");
        assert_eq!(v["meters_per_unit"], 1.0, "{what}");
        assert_eq!(v["up_authored"], true, "{what}");
        assert_eq!(v["up"], up, "{what}");
        assert_eq!(v["extent_authored"], true, "{what}");
        let extent = vec3s(&v["extent"]);
        let computed = vec3s(&v["computed_extent"]);
        for c in 0..2 {
            assert!(
                dist(extent[c], computed[c]) < 1e-6,
                "{what}: extent {extent:?}, usd-core computes {computed:?}"
            );
        }
        // World bound (from the authored extent) = the world points' bounds grown by at most
        // half a width (the grid's spacing, 0.02 to 0.03).
        let bound = vec3s(&v["world_bound"]);
        let points = vec3s(&v["world_points"]);
        for k in 0..3 {
            let (lo, hi) = (points[0][k] - bound[0][k], bound[1][k] - points[1][k]);
            assert!(
                (0.0..0.02).contains(&lo) && (0.0..0.02).contains(&hi),
                "{what}: axis {k}: world bound {bound:?} around points {points:?}"
            );
        }
    }
}

// ---------------------------------------------------------------------------------------------
// LAS and LAZ

#[test]
fn las_at_a_million_metres_keeps_sub_millimetre_positions_and_laz_equals_las() {
    if !have_python("laspy, lazrs") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let las = dir.path().join("scan.las");
    let laz = dir.path().join("scan.laz");
    let expected = fixture(&["las", p(&las), p(&laz)]);
    let world = vec3s(&expected["world"]);
    let rgb = vec3s(&expected["rgb"]);
    let out_las = dir.path().join("las.glb");
    let out_laz = dir.path().join("laz.glb");
    assert_ok(&bake(&las, &out_las, &["--method", "horizon"]), "las");
    assert_ok(&bake(&laz, &out_laz, &["--method", "horizon"]), "laz");
    validator::assert_valid(&out_las);
    let a = read_glb(&out_las);
    let b = read_glb(&out_laz);
    assert!(
        a.translation[0] > 9.9e5,
        "the offset is the node's translation"
    );
    let mut worst = 0.0f64;
    for (i, w) in world.iter().enumerate() {
        worst = worst.max(dist(a.world(i), *w));
        // Value 1 (default): colour = linear(input) * AO.
        for k in 0..3 {
            let lin = srgb_to_linear(rgb[i][k] / 65535.0);
            let want = lin * f64::from(a.ao[i]);
            assert!(
                (f64::from(a.colors[i][k]) - want).abs() < 1e-4,
                "colour {i}"
            );
        }
    }
    assert!(worst < 1e-3, "worst position error {worst} m");
    eprintln!("LAS at 1e6 m: worst position error {worst:e} m");
    // The LAZ twin reads the same, so it bakes the same.
    assert_eq!(a.translation, b.translation);
    assert_eq!(a.positions, b.positions);
    assert_eq!(a.colors, b.colors);
    assert_eq!(a.ao, b.ao);

    // The same through USD and PLY output: the offset survives every writer.
    let ply = dir.path().join("scan.ply");
    assert_ok(&bake(&las, &ply, &["--method", "horizon"]), "ply");
    let s = aobake::io::read_path(&ply).unwrap();
    for (i, w) in world.iter().enumerate() {
        let q = s.origin + s.positions[i].as_dvec3();
        assert!(dist([q.x, q.y, q.z], *w) < 1e-3, "ply point {i}");
    }
}

#[test]
fn a_las_whose_header_lies_about_its_point_count_is_refused() {
    if !have_python("laspy, lazrs") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let las = dir.path().join("scan.las");
    let laz = dir.path().join("scan.laz");
    fixture(&["las", p(&las), p(&laz)]);
    let bytes = std::fs::read(&las).unwrap();
    let out = dir.path().join("out.glb");
    // The legacy point count of a LAS 1.2 header: 4 bytes at 107.
    for (name, count, file) in [
        ("more.las", 3_000_000_000u32, &bytes),
        ("one-more.las", 3601, &bytes),
    ] {
        let mut b = file.clone();
        b[107..111].copy_from_slice(&count.to_le_bytes());
        let path = dir.path().join(name);
        std::fs::write(&path, &b).unwrap();
        let err = assert_refused(&bake(&path, &out, &[]), &out, name);
        assert!(err.contains(&count.to_string()), "{name}: {err}");
    }
    // LAZ: the count is checked against what decompresses.
    let mut b = std::fs::read(&laz).unwrap();
    b[107..111].copy_from_slice(&4000u32.to_le_bytes());
    let path = dir.path().join("more.laz");
    std::fs::write(&path, &b).unwrap();
    assert_refused(&bake(&path, &out, &[]), &out, "more.laz");
    // Truncated.
    let path = dir.path().join("short.las");
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    assert_refused(&bake(&path, &out, &[]), &out, "short.las");
}

// ---------------------------------------------------------------------------------------------
// E57

/// Two scans of a 1 m plane, each 2 m from its scanner: scan A's pose is a translation (the
/// scanner above the plane), scan B's a half turn about X and a translation (the scanner
/// below its plane). Returns the file and the world positions in order.
fn two_scan_e57(path: &Path) -> Vec<[f64; 3]> {
    use e57::{E57Writer, Quaternion, Record, RecordValue, Transform, Translation};
    let mut w = E57Writer::from_file(path, "aobake-test-file").unwrap();
    let mut expected = Vec::new();
    let poses = [
        (
            Quaternion {
                w: 1.0,
                x: 0.0,
                y: 0.0,
                z: 0.0,
            },
            [10.0, 0.0, 5.0],
        ),
        (
            Quaternion {
                w: 0.0,
                x: 1.0,
                y: 0.0,
                z: 0.0,
            },
            [20.0, 0.0, 0.0],
        ),
    ];
    for (s, (q, t)) in poses.iter().enumerate() {
        let prototype = vec![
            Record::CARTESIAN_X_F64,
            Record::CARTESIAN_Y_F64,
            Record::CARTESIAN_Z_F64,
        ];
        let mut pc = w.add_pointcloud(&format!("scan-{s}"), prototype).unwrap();
        pc.set_transform(Some(Transform {
            rotation: q.clone(),
            translation: Translation {
                x: t[0],
                y: t[1],
                z: t[2],
            },
        }));
        for i in 0..30 {
            for j in 0..30 {
                let (x, y) = (f64::from(i) / 29.0 - 0.5, f64::from(j) / 29.0 - 0.5);
                let z = -2.0 + 0.01 * (x * 6.0).sin();
                pc.add_point(vec![
                    RecordValue::Double(x),
                    RecordValue::Double(y),
                    RecordValue::Double(z),
                ])
                .unwrap();
                // Rotation: identity, or a half turn about X (y -> -y, z -> -z).
                let r = if s == 0 { [x, y, z] } else { [x, -y, -z] };
                expected.push([r[0] + t[0], r[1] + t[1], r[2] + t[2]]);
            }
        }
        pc.finalize().unwrap();
    }
    w.finalize().unwrap();
    expected
}

#[test]
fn e57_reads_every_scan_with_its_pose_and_turns_normals_toward_the_scanner() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("two.e57");
    let expected = two_scan_e57(&input);
    let out = dir.path().join("two.glb");
    assert_ok(&bake(&input, &out, &["--method", "horizon"]), "e57");
    validator::assert_valid(&out);
    let g = read_glb(&out);
    assert_eq!(g.positions.len(), expected.len());
    for (i, e) in expected.iter().enumerate() {
        assert!(
            dist(g.world(i), *e) < 1e-5,
            "point {i}: {:?} vs {e:?}",
            g.world(i)
        );
    }
    // Scan A's scanner is above its plane (world z 3, scanner at 5): normals up; scan B's is
    // below (plane at z 2, scanner at 0): normals down.
    let half = expected.len() / 2;
    assert!(
        g.normals[..half].iter().all(|n| n[2] > 0.9),
        "scan A faces its scanner"
    );
    assert!(
        g.normals[half..].iter().all(|n| n[2] < -0.9),
        "scan B faces its scanner"
    );
    let normals_stage = g.json["meshes"][0]["extras"]["aobake"]["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "normals")
        .cloned()
        .unwrap();
    assert_eq!(normals_stage["oriented"], "toward the scanner");
}

#[test]
fn an_e57_with_a_broken_checksum_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.e57");
    two_scan_e57(&good);
    let bytes = std::fs::read(&good).unwrap();
    let out = dir.path().join("out.glb");
    // A byte inside the first data page after the header, and one in the XML's page.
    for (name, at) in [("data.e57", 100usize), ("late.e57", bytes.len() - 200)] {
        let mut b = bytes.clone();
        b[at] ^= 0x5a;
        let path = dir.path().join(name);
        std::fs::write(&path, &b).unwrap();
        let err = assert_refused(&bake(&path, &out, &[]), &out, name).to_lowercase();
        assert!(
            err.contains("crc") || err.contains("checksum"),
            "{name}: {err}"
        );
    }
    // A header that lies about the file length.
    let mut b = bytes.clone();
    b[16..24].copy_from_slice(&(1u64 << 50).to_le_bytes());
    let path = dir.path().join("long.e57");
    std::fs::write(&path, &b).unwrap();
    assert_refused(&bake(&path, &out, &[]), &out, "long.e57");
}

// ---------------------------------------------------------------------------------------------
// Hostile USD

#[test]
fn hostile_usd_files_are_refused_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.glb");
    let write = |name: &str, bytes: &[u8]| -> PathBuf {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        path
    };
    let noise: Vec<u8> = (0..4096u32)
        .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
        .collect();
    let cases = [
        write("not-a-zip.usdz", b"#usda 1.0\ndef Points \"P\" {}\n"),
        write("noise.usdz", &noise),
        write("noise.usdc", &noise),
        write("noise.usda", &noise),
        write("empty.usda", b""),
        write("no-geometry.usda", b"#usda 1.0\ndef Xform \"W\" {}\n"),
        write(
            "nan.usda",
            b"#usda 1.0\ndef Points \"P\" { point3f[] points = [(0, 0, 0), (nan, 0, 0)] }\n",
        ),
        write(
            "bad-index.usda",
            b"#usda 1.0\ndef Mesh \"M\" { int[] faceVertexCounts = [3]\n int[] faceVertexIndices = [0, 1, 7]\n point3f[] points = [(0,0,0), (1,0,0), (0,1,0)] }\n",
        ),
        write(
            "lying-counts.usda",
            b"#usda 1.0\ndef Mesh \"M\" { int[] faceVertexCounts = [2000000000, 2000000000]\n int[] faceVertexIndices = [0, 1, 2]\n point3f[] points = [(0,0,0), (1,0,0), (0,1,0)] }\n",
        ),
        write("truncated.usda", b"#usda 1.0\ndef Points \"P\" { point3f[] points = [(0, 0, 0), (1,"),
    ];
    for path in &cases {
        assert_refused(&bake(path, &out, &[]), &out, p(path));
    }
    // A crate file cut short: made by usd-core, then truncated at several places.
    if !have_python("pxr") {
        return;
    }
    let usdc = dir.path().join("quad.usdc");
    fixture(&["usd-mesh", p(&usdc)]);
    let whole = std::fs::read(&usdc).unwrap();
    std::fs::remove_file(&usdc).unwrap();
    for cut in [16, 88, whole.len() / 2, whole.len() - 8] {
        let path = write("cut.usdc", &whole[..cut]);
        assert_refused(&bake(&path, &out, &[]), &out, &format!("usdc cut at {cut}"));
    }
}

#[test]
fn a_usdz_zip_bomb_is_refused_before_it_is_inflated() {
    if !have_python("zipfile") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let bomb = dir.path().join("bomb.usdz");
    fixture(&["zip-bomb", p(&bomb)]);
    assert!(std::fs::metadata(&bomb).unwrap().len() < 1 << 20);
    let out = dir.path().join("out.glb");
    let err = assert_refused(&bake(&bomb, &out, &[]), &out, "bomb");
    assert!(err.contains("zip bomb"), "{err}");
    // A stored entry that declares more bytes than the package holds.
    let mut forged = std::fs::read(&bomb).unwrap();
    // Local header: method at 8 (0 = stored), uncompressed size at 22; the central directory
    // keeps the deflate method, so the reader meets a mismatch or the size check first.
    forged[8] = 0;
    forged[22..26].copy_from_slice(&u32::MAX.to_le_bytes());
    let path = dir.path().join("forged.usdz");
    std::fs::write(&path, &forged).unwrap();
    assert_refused(&bake(&path, &out, &[]), &out, "forged");
}

// ---------------------------------------------------------------------------------------------
// PLY and .gltf + .bin output

#[test]
fn ply_output_reads_back_with_positions_colours_normals_and_ao() {
    let dir = tempfile::tempdir().unwrap();
    let mut xyz = String::new();
    for i in 0..30 {
        for j in 0..30 {
            let (x, y) = (f64::from(i) * 0.1, f64::from(j) * 0.1);
            xyz.push_str(&format!("{} {} {}\n", 1.0e6 + x, y, 0.3 * (x * 2.0).sin()));
        }
    }
    let input = dir.path().join("in.xyz");
    std::fs::write(&input, xyz).unwrap();
    let glb = dir.path().join("out.glb");
    let ply = dir.path().join("out.ply");
    assert_ok(&bake(&input, &glb, &[]), "glb");
    assert_ok(&bake(&input, &ply, &[]), "ply");
    let g = read_glb(&glb);
    let bytes = std::fs::read(&ply).unwrap();
    let header_end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .unwrap()
        + 11;
    let header = std::str::from_utf8(&bytes[..header_end]).unwrap();
    assert!(header.contains("element vertex 900"));
    assert!(header.contains("property uchar red\n"), "{header}");
    assert!(header.contains("property float scalar_ao\n"), "{header}");
    assert!(!header.contains("bent_nx"), "{header}");
    // Our own reader takes it back (positions, normals, colours).
    let s = aobake::io::read_path(&ply).unwrap();
    assert_eq!(s.len(), 900);
    let normals = s.normals.as_ref().unwrap();
    let colors = s.colors.as_ref().unwrap();
    let body = &bytes[header_end..];
    // double x y z, float nx ny nz, uchar red green blue, float scalar_ao.
    const PER: usize = 24 + 12 + 3 + 4;
    assert_eq!(body.len(), 900 * PER);
    for i in 0..900 {
        let q = s.origin + s.positions[i].as_dvec3();
        assert!(dist([q.x, q.y, q.z], g.world(i)) < 1e-6, "point {i}");
        let rec = &body[i * PER..(i + 1) * PER];
        let ao = f32::from_le_bytes(rec[39..43].try_into().unwrap());
        assert_eq!(ao, g.ao[i], "ao {i}");
        for k in 0..3 {
            assert!((normals[i][k] - g.normals[i][k]).abs() < 1e-6);
            // 8-bit sRGB: the byte is the linear colour's, and reads back as that byte.
            assert_srgb(f64::from(rec[36 + k]), g.colors[i][k], 255.0, "colour");
            let back = linear_to_srgb(f64::from(colors[i][k])) * 255.0;
            assert!((back - f64::from(rec[36 + k])).abs() < 1e-3, "colour {i}");
        }
    }
}

/// A coloured cloud far from the origin (1e6 m in x), baked to glTF (the reference values) and
/// to PLY with the given extra arguments: (glTF, PLY path).
fn coloured_cloud(dir: &Path, name: &str, extra: &[&str]) -> (Glb, PathBuf) {
    let input = dir.join("coloured.ply");
    if !input.exists() {
        let mut ply = String::from(
            "ply\nformat ascii 1.0\nelement vertex 900\nproperty double x\nproperty double y\n\
             property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n\
             end_header\n",
        );
        for i in 0..30 {
            for j in 0..30 {
                let (x, y) = (f64::from(i) * 0.1, f64::from(j) * 0.1);
                let z = 0.3 * (x * 2.0).sin() * (y * 1.5).cos();
                // Dark to bright in red, bright to dark in green: every byte value is exercised
                // across both ends of the sRGB curve.
                let (r, gr, b) = (i * 255 / 29, 255 - j * 255 / 29, (i * j) % 256);
                ply.push_str(&format!("{} {y} {z} {r} {gr} {b}\n", 1.0e6 + x));
            }
        }
        std::fs::write(&input, ply).unwrap();
    }
    let glb = dir.join(format!("{name}.glb"));
    let out = dir.join(format!("{name}.ply"));
    assert_ok(&bake(&input, &glb, extra), "glb");
    assert_ok(&bake(&input, &out, extra), "ply");
    (read_glb(&glb), out)
}

fn cloudcompare_required() -> bool {
    std::env::var("AOBAKE_REQUIRE_CLOUDCOMPARE").is_ok_and(|v| v == "1")
}

/// Whether CloudCompare and xvfb-run are on PATH; `false` (after saying why) lets the test skip,
/// unless AOBAKE_REQUIRE_CLOUDCOMPARE=1 (set by .ci/run).
fn have_cloudcompare() -> bool {
    let found = |tool: &str| {
        std::env::var_os("PATH")
            .is_some_and(|path| std::env::split_paths(&path).any(|d| d.join(tool).is_file()))
    };
    let ok = found("CloudCompare") && found("xvfb-run");
    if !ok {
        let reason = "CloudCompare or xvfb-run is not on PATH (apt-get install cloudcompare xvfb)";
        assert!(
            !cloudcompare_required(),
            "AOBAKE_REQUIRE_CLOUDCOMPARE=1 but {reason}"
        );
        eprintln!("skipping: {reason}");
    }
    ok
}

/// Runs `command`, killing it after `limit`; its output.
fn run_with_limit(command: &mut Command, limit: std::time::Duration) -> Output {
    let mut child = command
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("cannot start the command");
    let start = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > limit {
            child.kill().unwrap();
            let out = child.wait_with_output().unwrap();
            panic!(
                "{command:?} ran past {limit:?}: {}",
                String::from_utf8_lossy(&out.stdout)
            );
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

/// Issue 19: CloudCompare (Debian's 2.11, headless under xvfb, in its command-line mode) loads
/// our PLY with the colours we wrote (8-bit sRGB of the baked linear colour, within 1 of 255;
/// 16-bit colours came back as their low byte) and the AO as a scalar field named "ao" with our
/// values (a property without the `scalar_` prefix is not loaded), bent normals beside them.
#[test]
fn ply_output_opens_in_cloudcompare_with_its_colours_and_the_ao_scalar_field() {
    if !have_cloudcompare() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (g, ply) = coloured_cloud(dir.path(), "cc", &["--effects", "ao,bent_normals"]);
    let asc = dir.path().join("cc.asc");
    let started = std::time::Instant::now();
    let out = run_with_limit(
        Command::new("xvfb-run")
            // The shift a user confirms in the GUI: without it the command line keeps f32
            // coordinates at 1e6 m (6 cm steps).
            .args(["-a", "CloudCompare", "-SILENT", "-AUTO_SAVE", "OFF"])
            .args(["-O", "-GLOBAL_SHIFT", "AUTO"])
            .arg(&ply)
            .args(["-C_EXPORT_FMT", "ASC", "-ADD_HEADER", "-PREC", "12"])
            .args(["-SAVE_CLOUDS", "FILE"])
            .arg(&asc),
        std::time::Duration::from_secs(60),
    );
    let log =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && asc.exists(), "CloudCompare: {log}");
    eprintln!("CloudCompare took {:?}", started.elapsed());
    let text = std::fs::read_to_string(&asc).unwrap();
    let mut lines = text.lines();
    let columns: Vec<&str> = lines
        .next()
        .unwrap()
        .trim_start_matches("//")
        .split_whitespace()
        .collect();
    let col = |name: &str| {
        columns
            .iter()
            .position(|c| *c == name)
            .unwrap_or_else(|| panic!("CloudCompare exported no {name}: {columns:?}\n{log}"))
    };
    let (x, r, ao) = (col("X"), col("R"), col("ao"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 900);
    for (i, row) in rows.iter().enumerate() {
        let w = g.world(i);
        // CloudCompare keeps a shifted copy in f32; back in world coordinates within 1 mm.
        assert!(
            dist([row[x], row[x + 1], row[x + 2]], w) < 1e-3,
            "point {i}: {row:?} vs {w:?}"
        );
        for k in 0..3 {
            let want = srgb_at(g.colors[i][k], 255.0);
            assert!(
                (row[r + k] - want).abs() <= 1.0,
                "point {i} channel {k}: CloudCompare shows {}, the colour is {want} of 255",
                row[r + k]
            );
        }
        assert!(
            (row[ao] - f64::from(g.ao[i])).abs() < 1e-6,
            "point {i}: scalar field ao {} vs {}",
            row[ao],
            g.ao[i]
        );
    }
    // The colours are not all one value (the check above would pass on a flat cloud too).
    let reds: std::collections::BTreeSet<i64> = rows.iter().map(|row| row[r] as i64).collect();
    assert!(reds.len() > 20, "{reds:?}");
}

/// Issue 19: Open3D's legacy reader (`o3d.io`) gets our colours as the 8-bit sRGB values over
/// 255 (it divided 16-bit ones by 255 too: up to 257), and the tensor reader (`o3d.t.io`)
/// gets the AO as `scalar_ao` and the bent normals as `bent_nx bent_ny bent_nz`, all float32.
/// With `--color-depth 16` plyfile (a second, independent reader) reads `ushort` colours: the
/// 16-bit sRGB values, the same curve as the 8-bit ones.
#[test]
fn ply_output_opens_in_open3d_and_plyfile_with_colours_ao_and_bent_normals() {
    if !have_python("open3d, plyfile") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (g, ply) = coloured_cloud(dir.path(), "o3d", &["--effects", "ao,bent_normals"]);
    let started = std::time::Instant::now();
    let o = fixture(&["ply-open3d", p(&ply)]);
    eprintln!("Open3D took {:?}", started.elapsed());
    let points = vec3s(&o["legacy_points"]);
    let colors = vec3s(&o["legacy_colors"]);
    let normals = vec3s(&o["legacy_normals"]);
    assert_eq!(points.len(), 900);
    assert_eq!(
        colors.len(),
        900,
        "Open3D's legacy reader loaded no colours"
    );
    let t = &o["tensor"];
    let loaded: Vec<&String> = t.as_object().unwrap().keys().collect();
    for (name, dtype) in [
        ("scalar_ao", "float32"),
        ("bent_nx", "float32"),
        ("bent_ny", "float32"),
        ("bent_nz", "float32"),
        ("colors", "uint8"),
    ] {
        assert_eq!(t[name]["dtype"], dtype, "{name}: Open3D loaded {loaded:?}");
    }
    let column = |name: &str| -> Vec<f64> {
        t[name]["values"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v[0].as_f64().unwrap())
            .collect()
    };
    let ao = column("scalar_ao");
    let bent = [column("bent_nx"), column("bent_ny"), column("bent_nz")];
    let tensor_colors = &t["colors"]["values"];
    assert_eq!(g.bent_normals.len(), 900);
    for i in 0..900 {
        assert!(dist(points[i], g.world(i)) < 1e-6, "point {i}");
        assert_eq!(ao[i] as f32, g.ao[i], "ao {i}");
        for k in 0..3 {
            let c = g.colors[i][k];
            assert_srgb(colors[i][k] * 255.0, c, 255.0, "Open3D legacy colour");
            let byte = tensor_colors[i][k].as_f64().unwrap();
            assert_srgb(byte, c, 255.0, "Open3D tensor colour");
            // The legacy reader's float is the byte over 255.
            assert!((colors[i][k] * 255.0 - byte).abs() < 1e-6);
            assert!((normals[i][k] - f64::from(g.normals[i][k])).abs() < 1e-6);
            assert_eq!(bent[k][i] as f32, g.bent_normals[i][k], "bent normal {i}");
        }
    }

    // 16-bit on request: `ushort` colours, sRGB over 65535, read by plyfile.
    let (g16, ply16) = coloured_cloud(dir.path(), "deep", &["--color-depth", "16"]);
    let v = fixture(&["ply-plyfile", p(&ply16)]);
    let props: Vec<(String, String)> = v["properties"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p[0].as_str().unwrap().into(), p[1].as_str().unwrap().into()))
        .collect();
    let names: Vec<&str> = props.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            "x",
            "y",
            "z",
            "nx",
            "ny",
            "nz",
            "red",
            "green",
            "blue",
            "scalar_ao"
        ]
    );
    for (name, ty) in &props {
        let want = match name.as_str() {
            "x" | "y" | "z" => "f8",
            "red" | "green" | "blue" => "u2",
            _ => "f4",
        };
        assert_eq!(ty, want, "{name}");
    }
    let values = &v["values"];
    for (k, channel) in ["red", "green", "blue"].into_iter().enumerate() {
        for i in 0..900 {
            let got = values[channel][i].as_f64().unwrap();
            assert_srgb(got, g16.colors[i][k], 65535.0, channel);
        }
    }
    for i in 0..900 {
        assert_eq!(values["scalar_ao"][i].as_f64().unwrap() as f32, g16.ao[i]);
    }
}

#[test]
fn gltf_output_is_json_with_a_separate_bin_that_passes_the_validator() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.xyz");
    let mut xyz = String::new();
    for i in 0..400 {
        let (x, y) = (f64::from(i % 20) * 0.05, f64::from(i / 20) * 0.05);
        xyz.push_str(&format!("{} {} {}\n", 3.0e5 + x, y, 0.1 * (x * 3.0).cos()));
    }
    std::fs::write(&input, xyz).unwrap();
    let gltf = dir.path().join("model.gltf");
    assert_ok(&bake(&input, &gltf, &[]), "gltf");
    let bin = dir.path().join("model.bin");
    assert!(bin.exists(), "the buffer is a separate .bin");
    validator::assert_valid(&gltf);
    let json: Value = serde_json::from_slice(&std::fs::read(&gltf).unwrap()).unwrap();
    assert_eq!(json["buffers"][0]["uri"], "model.bin");
    let bin_bytes = std::fs::read(&bin).unwrap();
    assert_eq!(json["buffers"][0]["byteLength"], bin_bytes.len());
    let g = parse_gltf(json, &bin_bytes);
    let glb = dir.path().join("model.glb");
    assert_ok(&bake(&input, &glb, &[]), "glb");
    let b = read_glb(&glb);
    assert_eq!(
        (g.translation, &g.positions, &g.ao),
        (b.translation, &b.positions, &b.ao)
    );
    // A failed bake to .gltf leaves neither file.
    let bad = dir.path().join("bad.xyz");
    std::fs::write(&bad, "1 2 nan\n").unwrap();
    let out = dir.path().join("bad.gltf");
    assert_refused(&bake(&bad, &out, &[]), &out, "bad gltf");
    assert!(!dir.path().join("bad.bin").exists());
}
