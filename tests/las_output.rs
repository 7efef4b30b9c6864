//! LAS 1.4 / LAZ output (issue 19, SPEC section 9) read back by laspy (with lazrs for LAZ), the
//! reader scanning tools' users script with: every dimension of a LAS/LAZ input kept in input
//! order with its scale and offset, the AO as the extra-bytes dimension `ao` equal to glTF's
//! `_AO`, the shade in RGB on request; PLY and E57 inputs written as new LAS files; and the
//! geospatial inputs Z up for the ground effect (SPEC section 8).
//!
//! Fixtures are made by `tests/support/las_fixtures.py` at test time. Without laspy and lazrs a
//! test that needs them skips with the reason on stderr, unless `AOBAKE_REQUIRE_PY=1`.

mod common;

use std::path::Path;

use common::cli::aobake;
use common::python;
use serde_json::Value;

fn bake(input: &Path, output: &Path, extra: &[&str]) {
    let mut args = vec![
        "bake",
        input.to_str().unwrap(),
        "-o",
        output.to_str().unwrap(),
        "--device",
        "cpu",
        "--method",
        "horizon",
    ];
    args.extend_from_slice(extra);
    let out = aobake(&args);
    assert!(
        out.status.success(),
        "bake {} -o {} {extra:?}: {}",
        input.display(),
        output.display(),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn have_laspy() -> bool {
    python::have("laspy, lazrs", "laspy lazrs")
}

fn py(args: &[&str]) -> Value {
    python::fixture("las_fixtures.py", args)
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

fn f32s(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn triples(v: &Value) -> Vec<[f64; 3]> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|t| {
            let t = t.as_array().unwrap();
            [0, 1, 2].map(|k| t[k].as_f64().unwrap())
        })
        .collect()
}

fn linear_to_srgb(c: f32) -> f32 {
    if c <= 0.003_130_8 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

/// The shade of a glTF bake as LAS writes it: 16-bit sRGB.
fn shade16(color: [f32; 4]) -> [f64; 3] {
    [0, 1, 2].map(|k| (linear_to_srgb(color[k].clamp(0.0, 1.0)) * 65535.0).round() as f64)
}

/// Every dimension of the input is in the output, value for value and in order (laspy compares
/// the arrays, X/Y/Z as the stored integers); `skip` names those that are meant to change.
fn assert_kept(report: &Value, skip: &[&str], what: &str) {
    let kept = report["kept"].as_object().unwrap();
    assert!(kept.len() >= 17, "{what}: {kept:?}");
    for (dim, same) in kept {
        if !skip.contains(&dim.as_str()) {
            assert_eq!(same, &Value::Bool(true), "{what}: {dim} changed");
        }
    }
    assert_eq!(report["same_scales"], true, "{what}: scales");
    assert_eq!(report["same_offsets"], true, "{what}: offsets");
    assert_eq!(report["version"], "1.4", "{what}");
    assert_eq!(report["ao_dtype"], "float32", "{what}");
    let extra: Vec<&str> = report["extra_dims"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!(
        extra,
        ["reflectance", "ao"],
        "{what}: the input's dimension, then ao"
    );
    let vlrs = report["vlrs"].as_array().unwrap();
    assert!(
        vlrs.contains(&serde_json::json!(["aobake_test", 42])),
        "{what}: the input's VLR is kept: {vlrs:?}"
    );
}

#[test]
fn las_and_laz_output_keep_every_input_dimension_and_add_ao() {
    if !have_laspy() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (las, laz) = (dir.path().join("col.las"), dir.path().join("col.laz"));
    py(&["column", "7", p(&las), p(&laz)]);
    let glb = dir.path().join("col.glb");
    bake(&las, &glb, &[]);
    let g = common::glb::read(&glb);
    for (input, name) in [(&las, "out.las"), (&laz, "out.laz"), (&las, "cross.laz")] {
        let out = dir.path().join(name);
        bake(input, &out, &[]);
        let r = py(&["compare", p(input), p(&out)]);
        assert_kept(&r, &[], name);
        assert_eq!(r["format"], 7, "{name}: the input's point format");
        assert_eq!(
            f32s(&r["ao"]),
            g.ao,
            "{name}: ao is glTF's _AO, point for point"
        );
    }

    // With the shade: RGB is the glTF bake's colour as 16-bit sRGB, the rest unchanged. The
    // column is convex, so its AO is 1 all over; the ground's occlusion (it stands on its
    // base) darkens its foot, so that the shade differs from the input's RGB.
    let effects = ["--effects", "ao,ground"];
    let glb = dir.path().join("col-ground.glb");
    bake(&las, &glb, &effects);
    let g = common::glb::read(&glb);
    let shaded = dir.path().join("shaded.las");
    bake(&las, &shaded, &["--rgb-shade", effects[0], effects[1]]);
    let r = py(&["compare", p(&las), p(&shaded)]);
    assert_kept(&r, &["red", "green", "blue"], "shaded");
    let rgb = triples(&r["rgb"]);
    assert_eq!(rgb.len(), g.colors.len());
    for (i, c) in g.colors.iter().enumerate() {
        let want = shade16(*c);
        for k in 0..3 {
            assert!(
                (rgb[i][k] - want[k]).abs() <= 1.0,
                "point {i}: {rgb:?} vs {want:?}"
            );
        }
    }
    assert!(
        !r["kept"]["red"].as_bool().unwrap(),
        "the shade replaced RGB"
    );

    // Our own reader reads our output: the same points, the input's colours.
    let ours = aobake::io::read_path(&dir.path().join("out.laz")).unwrap();
    let input = aobake::io::read_path(&las).unwrap();
    assert_eq!(ours.origin, input.origin);
    assert_eq!(ours.positions, input.positions);
    assert_eq!(ours.colors, input.colors);
    assert_eq!(ours.up, Some(aobake::scene::UpAxis::Z));
}

/// A legacy format without RGB (1) with `--rgb-shade` is raised to the one with RGB (3), and
/// every dimension it had stays.
#[test]
fn the_shade_raises_a_format_without_rgb_to_its_twin_with_rgb() {
    if !have_laspy() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (las, laz) = (dir.path().join("f1.las"), dir.path().join("f1.laz"));
    py(&["column", "1", p(&las), p(&laz)]);
    let glb = dir.path().join("f1.glb");
    bake(&laz, &glb, &[]);
    let g = common::glb::read(&glb);
    let out = dir.path().join("f1-out.laz");
    bake(&laz, &out, &["--rgb-shade"]);
    let r = py(&["compare", p(&laz), p(&out)]);
    assert_kept(&r, &[], "format 1");
    assert_eq!(r["format"], 3);
    assert_eq!(f32s(&r["ao"]), g.ao);
    let rgb = triples(&r["rgb"]);
    for (i, c) in g.colors.iter().enumerate() {
        let want = shade16(*c);
        assert!(
            (0..3).all(|k| (rgb[i][k] - want[k]).abs() <= 1.0),
            "point {i}"
        );
    }
    // Without the shade the format stays 1: no RGB is made up.
    let plain = dir.path().join("f1-plain.las");
    bake(&las, &plain, &[]);
    let r = py(&["compare", p(&las), p(&plain)]);
    assert_kept(&r, &[], "format 1 plain");
    assert_eq!(r["format"], 1);
    assert_eq!(r["rgb"], Value::Null);
}

/// The column stands on its base along Z: a floor under the lowest Z darkens its foot, not one
/// side of it (which a +Y floor at the lowest Y did).
#[test]
fn las_input_is_z_up_for_the_ground_effect() {
    if !have_laspy() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (las, laz) = (dir.path().join("col.las"), dir.path().join("col.laz"));
    py(&["column", "7", p(&las), p(&laz)]);
    let darkening = |extra: &[&str], name: &str| {
        let plain = dir.path().join(format!("{name}-plain.glb"));
        let ground = dir.path().join(format!("{name}-ground.glb"));
        bake(&las, &plain, extra);
        let mut with_ground = vec!["--effects", "ao,ground"];
        with_ground.extend_from_slice(extra);
        bake(&las, &ground, &with_ground);
        let (a, b) = (common::glb::read(&plain), common::glb::read(&ground));
        // Mean darkening of the points within `band` of the extremes along each axis.
        let mut sums = [[0.0f64; 2]; 6];
        for i in 0..b.ao.len() {
            let d = f64::from(a.ao[i] - b.ao[i]);
            // Local coordinates: x, y in [-0.5, 0.5], z in [-2, 2] about the centre.
            let q = b.positions[i];
            let bands = [
                q[2] < -1.5,
                q[2] > 1.5,
                q[1] < -0.4 && q[2].abs() < 1.0,
                q[1] > 0.4 && q[2].abs() < 1.0,
                q[0] < -0.4 && q[2].abs() < 1.0,
                q[0] > 0.4 && q[2].abs() < 1.0,
            ];
            for (s, &inside) in sums.iter_mut().zip(&bands) {
                if inside {
                    s[0] += d;
                    s[1] += 1.0;
                }
            }
        }
        sums.map(|[s, n]| {
            assert!(n > 0.0);
            s / n
        })
    };
    let [foot, top, low_y, high_y, _, _] = darkening(&[], "auto");
    eprintln!("Z up: foot {foot:.4}, top {top:.4}, -Y side {low_y:.4}, +Y side {high_y:.4}");
    assert!(foot > 0.02, "the foot is darkened: {foot}");
    assert!(
        foot > 10.0 * top.max(1e-4),
        "the foot, not the top: {foot} vs {top}"
    );
    assert!(
        (low_y - high_y).abs() < 0.25 * foot,
        "both sides alike: {low_y} vs {high_y}"
    );
    // `--up y` overrides the input: the floor is then under the lowest Y.
    let [_, _, low_y, high_y, _, _] = darkening(&["--up", "y"], "y");
    assert!(
        low_y > 10.0 * high_y.max(1e-4),
        "--up y: {low_y} vs {high_y}"
    );
}

/// A PLY with colours becomes a LAS 1.4 of format 7: XYZ to well under the point spacing, RGB
/// the input's colours, `ao` glTF's `_AO`.
#[test]
fn ply_input_becomes_las_with_its_colours_and_ao() {
    if !have_laspy() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let ply = dir.path().join("cloud.ply");
    let mut text = String::new();
    let mut world = Vec::new();
    let mut rgb8 = Vec::new();
    for i in 0..30 {
        for j in 0..30 {
            let (x, y) = (1000.0 + f64::from(i) * 0.1, -20.0 + f64::from(j) * 0.1);
            let z = 5.0 + 0.3 * (f64::from(i) / 4.0).sin();
            let c = [(i * 8) as u8, (j * 8) as u8, 200u8];
            text.push_str(&format!("{x} {y} {z} {} {} {}\n", c[0], c[1], c[2]));
            world.push([x, y, z]);
            rgb8.push(c);
        }
    }
    let header = format!(
        "ply\nformat ascii 1.0\nelement vertex {}\nproperty double x\nproperty double y\n\
         property double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n\
         end_header\n",
        world.len()
    );
    std::fs::write(&ply, header + &text).unwrap();
    let out = dir.path().join("cloud.las");
    bake(&ply, &out, &[]);
    let glb = dir.path().join("cloud.glb");
    bake(&ply, &glb, &[]);
    let g = common::glb::read(&glb);
    let r = py(&["read", p(&out)]);
    assert_eq!(r["format"], 7);
    assert_eq!(r["version"], "1.4");
    assert_eq!(f32s(&r["ao"]), g.ao);
    let got = triples(&r["world"]);
    let worst = got
        .iter()
        .zip(&world)
        .map(|(a, b)| (0..3).map(|k| (a[k] - b[k]).abs()).fold(0.0, f64::max))
        .fold(0.0, f64::max);
    assert!(
        worst < 1e-5,
        "worst position error {worst} at a spacing of 0.1"
    );
    let rgb = triples(&r["rgb"]);
    for (i, c) in rgb8.iter().enumerate() {
        for k in 0..3 {
            let want = f64::from(c[k]) * 257.0;
            assert!(
                (rgb[i][k] - want).abs() <= 2.0,
                "point {i}: {:?} vs {c:?}",
                rgb[i]
            );
        }
    }
}

/// An E57 scan is Z up and becomes a LAS of format 6 (no colours) with `ao`.
#[test]
fn e57_input_is_z_up_and_becomes_las() {
    use e57::{E57Writer, Record, RecordValue};
    let dir = tempfile::tempdir().unwrap();
    let e57 = dir.path().join("scan.e57");
    let mut world = Vec::new();
    {
        let mut w = E57Writer::from_file(&e57, "aobake-las-test").unwrap();
        let prototype = vec![
            Record::CARTESIAN_X_F64,
            Record::CARTESIAN_Y_F64,
            Record::CARTESIAN_Z_F64,
        ];
        let mut pc = w.add_pointcloud("scan", prototype).unwrap();
        for i in 0..25 {
            for j in 0..25 {
                let (x, y) = (f64::from(i) * 0.04, f64::from(j) * 0.04);
                let z = 0.05 * (x * 5.0).sin();
                pc.add_point(vec![
                    RecordValue::Double(x),
                    RecordValue::Double(y),
                    RecordValue::Double(z),
                ])
                .unwrap();
                world.push([x, y, z]);
            }
        }
        pc.finalize().unwrap();
        w.finalize().unwrap();
    }
    assert_eq!(
        aobake::io::read_path(&e57).unwrap().up,
        Some(aobake::scene::UpAxis::Z)
    );
    let out = dir.path().join("scan.las");
    bake(&e57, &out, &[]);
    // Our reader: the same points.
    let s = aobake::io::read_path(&out).unwrap();
    assert_eq!(s.len(), world.len());
    for (i, w) in world.iter().enumerate() {
        let q = s.origin + s.positions[i].as_dvec3();
        assert!(
            (q - glam::DVec3::from_array(*w)).length() < 1e-6,
            "point {i}"
        );
    }
    if !have_laspy() {
        return;
    }
    let glb = dir.path().join("scan.glb");
    bake(&e57, &glb, &[]);
    let r = py(&["read", p(&out)]);
    assert_eq!(r["format"], 6);
    assert_eq!(r["rgb"], Value::Null);
    assert_eq!(f32s(&r["ao"]), common::glb::read(&glb).ao);
}
