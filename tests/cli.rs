//! The `aobake bake` command on real and hard input: valid glTF (Khronos validator) or one clear
//! line on stderr, a non-zero exit and no output file. Never a panic, a hang or a NaN.

mod common;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::{glb, scenes, validator};

use common::cli::{aobake, assert_no_repeats, assert_refused, assert_usage_error};

fn bake(input: &Path, output: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "bake",
        input.to_str().unwrap(),
        "-o",
        output.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    aobake(&args)
}

/// The bake succeeded, the file is valid glTF, and no attribute holds a NaN.
fn assert_baked(out: &Output, output: &Path, points: usize) -> glb::BakedPoints {
    assert!(
        out.status.success(),
        "bake failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    validator::assert_valid(output);
    let b = glb::read(output);
    assert_eq!(b.positions.len(), points);
    assert_eq!(b.ao.len(), points);
    assert!(b
        .ao
        .iter()
        .all(|a| a.is_finite() && (0.0..=1.0).contains(a)));
    assert!(b.normals.iter().flatten().all(|v| v.is_finite()));
    assert!(b.colors.iter().flatten().all(|v| v.is_finite()));
    for n in &b.normals {
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        assert!((len - 1.0).abs() < 1e-4, "normal length {len}");
    }
    b
}

fn xyz(points: &[[f64; 3]]) -> String {
    let mut s = String::new();
    for p in points {
        writeln!(s, "{} {} {}", p[0], p[1], p[2]).unwrap();
    }
    s
}

#[test]
fn bakes_the_bunny_mesh_with_a_report() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bunny.glb");
    let report = dir.path().join("report.json");
    let res = bake(
        &scenes::bunny(),
        &out,
        &[
            "--method",
            "paper",
            "--points",
            "20000",
            "--report",
            report.to_str().unwrap(),
        ],
    );
    let b = assert_baked(&res, &out, 20_000);
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let names: Vec<&str> = r["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["decode", "sample", "index", "ao", "encode"]);
    assert_eq!(r["method"], "paper");
    assert_eq!(r["points"], 20_000);
    // The asset carries the report too (without its own encode time).
    assert_eq!(b.extras["aobake"]["method"], "paper");
    assert_eq!(b.extras["aobake"]["stages"].as_array().unwrap().len(), 4);
    // Some points are occluded and some open: the bake did something.
    assert!(b.ao.iter().any(|a| *a < 0.5) && b.ao.contains(&1.0));
    // The .gltf form is valid too.
    let gltf = dir.path().join("bunny.gltf");
    let res = bake(&scenes::bunny(), &gltf, &["--points", "2000"]);
    assert!(res.status.success());
    validator::assert_valid(&gltf);
}

#[test]
fn point_order_units_and_offsets_are_kept() {
    let dir = tempfile::tempdir().unwrap();
    let pts: Vec<[f64; 3]> = (0..500)
        .map(|i| {
            [
                1.0e6 + (i % 25) as f64 * 0.01,
                2.0e6 + ((i * 7) % 13) as f64 * 0.003,
                (i / 25) as f64 * 0.01,
            ]
        })
        .collect();
    let input = dir.path().join("scan.xyz");
    std::fs::write(&input, xyz(&pts)).unwrap();
    let out = dir.path().join("scan.glb");
    let b = assert_baked(&bake(&input, &out, &[]), &out, pts.len());
    for (i, (p, q)) in pts.iter().zip(&b.positions).enumerate() {
        for a in 0..3 {
            let world = b.translation[a] as f64 + q[a] as f64;
            // The translation is stored as f32 by gltf's decomposition here, so allow its
            // rounding (0.06 at 1e6); the offset inside the file is exact f64.
            assert!(
                (world - p[a]).abs() < 0.2,
                "point {i} axis {a}: {world} vs {}",
                p[a]
            );
        }
    }
    // Local positions keep sub-millimetre detail relative to each other.
    let d = b.positions[1][0] - b.positions[0][0];
    assert!((d - 0.01).abs() < 1e-6, "{d}");
}

#[test]
fn degenerate_but_valid_inputs_give_valid_output() {
    let dir = tempfile::tempdir().unwrap();
    let cases: Vec<(&str, Vec<[f64; 3]>)> = vec![
        ("one", vec![[1.0, 2.0, 3.0]]),
        ("two", vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]),
        ("identical", vec![[5.0, -1.0, 2.0]; 10_000]),
        (
            "collinear",
            (0..1000)
                .map(|i| [i as f64 * 0.1, i as f64 * 0.2, -(i as f64) * 0.05])
                .collect(),
        ),
        (
            "flat",
            (0..2500)
                .map(|i| [(i % 50) as f64, 3.0, (i / 50) as f64])
                .collect(),
        ),
        (
            "tiny",
            (0..2000)
                .map(|i| {
                    [
                        (i % 40) as f64 * 1e-9,
                        ((i * 3) % 17) as f64 * 1e-9,
                        (i / 40) as f64 * 1e-9,
                    ]
                })
                .collect(),
        ),
    ];
    for (name, pts) in cases {
        let input = dir.path().join(format!("{name}.xyz"));
        std::fs::write(&input, xyz(&pts)).unwrap();
        for normals in ["pca", "paper"] {
            let out = dir.path().join(format!("{name}-{normals}.glb"));
            let b = assert_baked(
                &bake(&input, &out, &["--normals", normals]),
                &out,
                pts.len(),
            );
            if matches!(name, "identical" | "flat" | "one" | "two" | "collinear") {
                assert!(
                    b.ao.iter().all(|a| *a == 1.0),
                    "{name}/{normals}: nothing can occlude"
                );
            }
        }
    }
}

#[test]
fn bad_input_is_one_line_and_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.glb");
    let write = |name: &str, bytes: &[u8]| {
        let p = dir.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    };
    // A valid GLB to truncate.
    let good = dir.path().join("good.glb");
    assert!(bake(&scenes::bunny(), &good, &["--points", "3000"])
        .status
        .success());
    let glb_bytes = std::fs::read(&good).unwrap();
    let ply_bytes = std::fs::read(scenes::bunny()).unwrap();
    let mut noise = Vec::new();
    let mut x = 0x2545_f491_4f6c_dd1du64;
    for _ in 0..4096 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        noise.push(x as u8);
    }
    let cases: Vec<(&str, PathBuf)> = vec![
        ("empty ply", write("empty.ply", b"")),
        ("empty xyz", write("empty.xyz", b"")),
        ("NaN", write("nan.xyz", b"0 0 0\n1 nan 0\n2 0 0\n")),
        ("Inf", write("inf.xyz", b"0 0 0\n1 0 inf\n2 0 0\n")),
        ("truncated glb", write("cut.glb", &glb_bytes[..glb_bytes.len() / 2])),
        ("truncated ply", write("cut.ply", &ply_bytes[..ply_bytes.len() / 2])),
        ("random ply", write("noise.ply", &noise)),
        ("random glb", write("noise.glb", &noise)),
        ("random gltf", write("noise.gltf", &noise)),
        ("random obj", write("noise.obj", &noise)),
        (
            "huge count",
            write(
                "huge.ply",
                b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0\0\0\0\0\0\0\0\0",
            ),
        ),
        (
            "index out of range",
            write(
                "badface.ply",
                b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n",
            ),
        ),
        ("unknown format", write("model.stl", b"solid x\nendsolid x\n")),
        // Regression: a cloud spanning 6e38 (finite, but its squared distances are not in
        // f32) panicked in the grid ("min > max" in a clamp); a mesh of the same span too.
        (
            "wider than f32 squares",
            write("span.xyz", b"-3e38 -3e38 0\n3e38 -3e38 0\n0 3e38 0\n0 0 1\n"),
        ),
        (
            "mesh wider than f32 squares",
            write(
                "span.obj",
                b"v -3e38 -3e38 0\nv 3e38 -3e38 0\nv 0 3e38 0\nf 1 2 3\n",
            ),
        ),
        ("missing file", dir.path().join("does-not-exist.ply")),
    ];
    for (what, input) in &cases {
        let started = std::time::Instant::now();
        assert_refused(&bake(input, &out, &[]), &out, what);
        // Not a timing assertion on speed, a guard against a hang or a 10^12 allocation.
        assert!(
            started.elapsed().as_secs() < 60,
            "{what}: took {:?}",
            started.elapsed()
        );
    }
    // Bad option values, also one line each. Regression: `--radius -1` read as a flag.
    let input = write("ok.xyz", b"0 0 0\n1 0 0\n0 1 0\n");
    for opts in [
        &["--value", "2"][..],
        &["--radius", "-1"],
        // The paper's method is a neighbourhood method: no infinite radius.
        &["--method", "paper", "--radius", "inf"],
        &["--k-smallest", "0"],
    ] {
        assert_refused(&bake(&input, &out, opts), &out, &format!("{opts:?}"));
    }
    // Values clap refuses: its whole message (which argument, the possible values), exit 2.
    for (opts, says) in [
        (
            &["--method", "magic"][..],
            "[possible values: paper, horizon, raycast]",
        ),
        (
            &["--effects", "ao,sparkle"],
            "known: ao, bent_normals, ground, multibounce",
        ),
        (&["--angle-max", "sideways"], "an angle in degrees"),
    ] {
        let res = bake(&input, &out, opts);
        assert_usage_error(&res, &out, &format!("{opts:?}"));
        let stderr = String::from_utf8_lossy(&res.stderr);
        assert!(stderr.contains(says), "{opts:?}: {stderr}");
    }
    // Regression: 10^12 points asked of a mesh ran out of memory and was killed without a
    // word; more than a bake can index is refused at once.
    let mesh = write("tri.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n");
    let res = bake(&mesh, &out, &["--points", "1000000000000"]);
    assert_refused(&res, &out, "10^12 points");
    assert!(String::from_utf8_lossy(&res.stderr).contains("--points"));
    // Regression: an output in a missing folder failed only after the whole bake, with
    // "cannot read" for a write. Now before any work, saying what is wrong.
    for (what, target) in [
        (
            "missing folder",
            dir.path().join("no-such-folder").join("x.glb"),
        ),
        ("a folder", {
            let folder = dir.path().join("folder.glb");
            std::fs::create_dir(&folder).unwrap();
            folder
        }),
    ] {
        let res = bake(&mesh, &target, &[]);
        let stderr = String::from_utf8_lossy(&res.stderr);
        assert!(!res.status.success(), "{what}");
        assert_eq!(stderr.trim_end().lines().count(), 1, "{what}: {stderr}");
        assert!(
            stderr.starts_with("aobake: cannot write"),
            "{what}: {stderr}"
        );
        assert_no_repeats(&stderr, what);
    }
    // A failed bake does not replace an existing output either.
    std::fs::write(&out, b"previous").unwrap();
    let res = bake(&cases[2].1, &out, &[]);
    assert!(!res.status.success());
    assert_eq!(std::fs::read(&out).unwrap(), b"previous");
}

#[test]
fn every_method_and_effect_bakes_a_valid_asset_with_its_stages() {
    let dir = tempfile::tempdir().unwrap();
    for (method, extra) in [
        ("paper", vec![]),
        ("horizon", vec!["--sectors", "6"]),
        ("raycast", vec!["--rays", "16"]),
        ("raycast", vec!["--rays", "8", "--radius", "inf"]),
    ] {
        // The mesh (raycast hits triangles) and its vertices as a point cloud (splats).
        for input in [scenes::bunny(), scenes::asset("airplane.ply")] {
            let out = dir.path().join(format!("{method}.glb"));
            let report = dir.path().join("report.json");
            let mut args = vec![
                "--method",
                method,
                "--points",
                "3000",
                "--effects",
                "bent_normals,ground,multibounce",
                "--report",
                report.to_str().unwrap(),
            ];
            args.extend(&extra);
            let res = bake(&input, &out, &args);
            let b = assert_baked(&res, &out, 3000);
            let r: serde_json::Value =
                serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
            let names: Vec<&str> = r["stages"]
                .as_array()
                .unwrap()
                .iter()
                .map(|s| s["name"].as_str().unwrap())
                .collect();
            assert_eq!(
                names,
                [
                    "decode",
                    "sample",
                    "index",
                    "ao",
                    "bent_normals",
                    "ground",
                    "multibounce",
                    "encode"
                ],
                "{method}"
            );
            assert_eq!(r["method"], method);
            // Occlusion somewhere, openness somewhere.
            assert!(b.ao.iter().any(|a| *a < 0.9) && b.ao.iter().any(|a| *a > 0.9));
            let doc = gltf::Gltf::open(&out).unwrap();
            let prim = doc.meshes().next().unwrap().primitives().next().unwrap();
            assert!(
                prim.attributes()
                    .any(|(s, _)| s == gltf::Semantic::Extras("BENT_NORMAL".into())),
                "{method}: no _BENT_NORMAL"
            );
        }
    }
    // A point cloud input gets splats for raycast.
    let xyz_in = dir.path().join("pts.xyz");
    // A floor and a wall, with normals facing into the corner (PCA would orient an open
    // sheet's normals away from the centroid: an open L has no inside).
    let mut text = String::new();
    for i in 0..900 {
        let (a, b) = ((i % 30) as f64, (i / 30) as f64);
        writeln!(text, "{a} 0 {b} 0 1 0").unwrap();
        writeln!(text, "0 {} {b} 1 0 0", a + 1.0).unwrap();
    }
    std::fs::write(&xyz_in, text).unwrap();
    let out = dir.path().join("pts.glb");
    let report = dir.path().join("pts.json");
    let res = bake(
        &xyz_in,
        &out,
        &[
            "--method",
            "raycast",
            "--rays",
            "32",
            "--report",
            report.to_str().unwrap(),
        ],
    );
    let b = assert_baked(&res, &out, 1800);
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r["stages"][1]["name"], "index", "{r}");
    assert_eq!(r["stages"][1]["occluders"], "splats", "{r}");
    assert!(b.ao.iter().any(|a| *a < 0.7));
    // Unknown effects and methods are usage errors naming the argument.
    let never = out.with_file_name("never-written.glb");
    for bad in [["--effects", "ao,sparkles"], ["--method", "magic"]] {
        let res = bake(&xyz_in, &never, &bad);
        assert_usage_error(&res, &never, &format!("{bad:?}"));
        assert!(String::from_utf8_lossy(&res.stderr).contains(bad[0]));
    }
}

/// A `.gltf` of `points` as POINTS whose one buffer is the external file `uri`, and that
/// buffer's bytes.
fn gltf_with_external_buffer(points: &[[f32; 3]], uri: &str) -> (Vec<u8>, Vec<u8>) {
    let bin: Vec<u8> = points
        .iter()
        .flatten()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let (mut min, mut max) = ([f32::MAX; 3], [f32::MIN; 3]);
    for p in points {
        for a in 0..3 {
            min[a] = min[a].min(p[a]);
            max[a] = max[a].max(p[a]);
        }
    }
    let doc = serde_json::json!({
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": bin.len(), "uri": uri}],
        "bufferViews": [{"buffer": 0, "byteLength": bin.len()}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": points.len(),
                       "type": "VEC3", "min": min, "max": max}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "mode": 0}]}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
        "scene": 0
    });
    (serde_json::to_vec(&doc).unwrap(), bin)
}

fn grid(n: usize) -> Vec<[f32; 3]> {
    (0..n * n)
        .map(|i| [(i % n) as f32 * 0.1, (i / n) as f32 * 0.1, 0.0])
        .collect()
}

/// Issue 16: a `.gltf` whose buffer URI is a symlink out of its folder. The URI check was
/// lexical only, so the outside file's bytes were read and baked into the output. Symlinks
/// whose target stays inside the folder are allowed (documented in src/io/gltf_in.rs).
#[cfg(unix)]
#[test]
fn gltf_buffers_through_symlinks_must_stay_in_the_folder() {
    use std::os::unix::fs::symlink;
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    let outside = dir.path().join("outside");
    std::fs::create_dir(&model).unwrap();
    std::fs::create_dir(&outside).unwrap();
    let pts = grid(10);
    let (doc, bin) = gltf_with_external_buffer(&pts, "points.bin");
    std::fs::write(outside.join("secret.bin"), &bin).unwrap();
    let input = model.join("scan.gltf");
    std::fs::write(&input, &doc).unwrap();
    let out = dir.path().join("out.glb");

    // Out of the folder: to a file, relative or absolute, or through a linked sub-folder.
    symlink("../outside/secret.bin", model.join("points.bin")).unwrap();
    let res = bake(&input, &out, &[]);
    assert_refused(&res, &out, "relative symlink out");
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(stderr.contains("outside the glTF's folder"), "{stderr}");
    std::fs::remove_file(model.join("points.bin")).unwrap();
    symlink(outside.join("secret.bin"), model.join("points.bin")).unwrap();
    assert_refused(&bake(&input, &out, &[]), &out, "absolute symlink out");
    symlink(&outside, model.join("sub")).unwrap();
    let (doc_sub, _) = gltf_with_external_buffer(&pts, "sub/secret.bin");
    let input_sub = model.join("sub.gltf");
    std::fs::write(&input_sub, &doc_sub).unwrap();
    assert_refused(&bake(&input_sub, &out, &[]), &out, "linked folder out");

    // Inside: a symlink to a file in a sub-folder of the model's folder is read.
    std::fs::remove_file(model.join("points.bin")).unwrap();
    std::fs::create_dir(model.join("data")).unwrap();
    std::fs::write(model.join("data/real.bin"), &bin).unwrap();
    symlink("data/real.bin", model.join("points.bin")).unwrap();
    assert_baked(&bake(&input, &out, &[]), &out, pts.len());
}

/// Issue 16: the temporary output was `.NAME.PID.tmp`, opened with truncate and without
/// exclusive create: a symlink planted there made the bake overwrite the link's target (and
/// left the output a symlink). Symlinks are planted at that name for the pids the child is
/// likely to get, and for its real pid right after it starts (it writes only after baking).
#[cfg(unix)]
#[test]
fn planted_symlinks_at_temporary_names_are_not_followed() {
    use std::os::unix::fs::symlink;
    let dir = tempfile::tempdir().unwrap();
    let victim = dir.path().join("victim.txt");
    std::fs::write(&victim, b"keep me").unwrap();
    let input = dir.path().join("scan.xyz");
    let pts: Vec<[f64; 3]> = grid(30)
        .iter()
        .map(|p| [p[0] as f64, p[1] as f64, ((p[0] * 3.0).sin() * 0.1) as f64])
        .collect();
    std::fs::write(&input, xyz(&pts)).unwrap();
    let out = dir.path().join("out.glb");
    let plant = |pid: u32| {
        let link = dir.path().join(format!(".out.glb.{pid}.tmp"));
        let _ = symlink(&victim, link);
    };
    // The last pid the kernel gave out is the fifth field of /proc/loadavg.
    let last_pid: u32 = std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().nth(4)?.parse().ok())
        .unwrap_or(0);
    for pid in last_pid + 1..last_pid + 2000 {
        plant(pid);
    }
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_aobake"))
        .args(["bake", input.to_str().unwrap(), "-o", out.to_str().unwrap()])
        .env("RUST_BACKTRACE", "0")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    plant(child.id());
    let res = child.wait_with_output().unwrap();
    assert_eq!(
        std::fs::read(&victim).unwrap(),
        b"keep me",
        "followed a symlink"
    );
    assert!(!std::fs::symlink_metadata(&out).unwrap().is_symlink());
    assert_baked(&res, &out, pts.len());
}

/// A point cloud of `n` points on a wavy sheet, as XYZ text.
fn sheet_xyz(n: usize) -> Vec<u8> {
    let side = (n as f64).sqrt().ceil() as usize;
    let mut text = String::new();
    for i in 0..n {
        let (x, z) = ((i % side) as f64 * 0.01, (i / side) as f64 * 0.01);
        text.push_str(&format!("{x} {} {z}\n", (x * 20.0).sin() * 0.02));
    }
    text.into_bytes()
}

/// Batch baking for pipelines (issue 19, row 7): folders and patterns in, one output per
/// model under --out-dir (subfolders kept), past a bad file, one JSON line per model, exit 1
/// when some failed; --skip-existing leaves up-to-date outputs; usage errors exit 2.
#[test]
fn a_batch_bakes_folders_and_patterns_past_a_bad_file() {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    std::fs::create_dir_all(models.join("deep")).unwrap();
    std::fs::write(models.join("a.xyz"), sheet_xyz(400)).unwrap();
    std::fs::write(models.join("deep/b.xyz"), sheet_xyz(300)).unwrap();
    std::fs::write(
        models.join("broken.ply"),
        b"ply\nformat ascii 1.0\nelement vertex 9\n",
    )
    .unwrap();
    std::fs::write(dir.path().join("c.xyz"), sheet_xyz(200)).unwrap();
    let out = dir.path().join("out");
    let pattern = dir.path().join("*.xyz");
    let run = |extra: &[&str]| {
        let mut args = vec![
            "bake",
            models.to_str().unwrap(),
            pattern.to_str().unwrap(),
            "--out-dir",
            out.to_str().unwrap(),
            "--json",
            "--jobs",
            "2",
            "--method",
            "paper",
        ];
        args.extend_from_slice(extra);
        aobake(&args)
    };
    let res = run(&[]);
    assert_eq!(
        res.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&res.stderr)
    );
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&res.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 4, "{lines:?}");
    let status = |name: &str| {
        lines
            .iter()
            .find(|l| l["input"].as_str().unwrap().ends_with(name))
            .map(|l| l["status"].as_str().unwrap().to_string())
    };
    assert_eq!(status("a.xyz").as_deref(), Some("ok"));
    assert_eq!(status("b.xyz").as_deref(), Some("ok"));
    assert_eq!(status("c.xyz").as_deref(), Some("ok"));
    assert_eq!(status("broken.ply").as_deref(), Some("failed"));
    let failed = lines.iter().find(|l| l["status"] == "failed").unwrap();
    assert!(
        failed["error"].as_str().unwrap().contains("PLY"),
        "{failed}"
    );
    for (file, points) in [("a.glb", 400), ("deep/b.glb", 300), ("c.glb", 200)] {
        let baked = glb::read(&out.join(file));
        assert_eq!(baked.ao.len(), points, "{file}");
    }
    assert!(!out.join("broken.glb").exists());
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(
        stderr.contains("3 baked, 1 failed, 0 up to date"),
        "{stderr}"
    );
    // Again with --skip-existing: the three are up to date, the bad one fails again.
    let again = run(&["--skip-existing"]);
    assert_eq!(again.status.code(), Some(1));
    let stdout = String::from_utf8_lossy(&again.stdout);
    assert_eq!(stdout.matches("\"skipped\"").count(), 3, "{stdout}");
    // Usage errors: -o with several inputs, two inputs for one output, an unknown format.
    let c = dir.path().join("c.xyz");
    let other = dir.path().join("other");
    std::fs::create_dir(&other).unwrap();
    std::fs::write(other.join("c.xyz"), sheet_xyz(10)).unwrap();
    let (c, oc, o) = (
        c.to_str().unwrap(),
        other.join("c.xyz"),
        out.to_str().unwrap(),
    );
    for (args, says) in [
        (vec!["bake", c, c, "-o", "x.glb"], "use --out-dir"),
        (
            vec!["bake", c, oc.to_str().unwrap(), "--out-dir", o],
            "would both be written",
        ),
        (
            vec!["bake", c, "--out-dir", o, "--format", "stl"],
            "--format stl",
        ),
        (
            vec!["bake", "no-such-model.ply", "--out-dir", o],
            "no such file",
        ),
    ] {
        let res = aobake(&args);
        let stderr = String::from_utf8_lossy(&res.stderr);
        assert_eq!(res.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains(says), "{args:?}: {stderr}");
    }
}

/// CLI messages (issue 19, row 6): one summary line after a bake unless --quiet; a folder
/// given as input or output "is a directory"; clap's whole message for a missing argument;
/// no Mesa warning about XDG_RUNTIME_DIR when the GPU is probed.
#[test]
fn messages_say_what_happened_and_nothing_else() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("sheet.xyz");
    std::fs::write(&input, sheet_xyz(500)).unwrap();
    let out = dir.path().join("sheet.glb");
    let res = Command::new(env!("CARGO_BIN_EXE_aobake"))
        .args([
            "bake",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--device",
            "gpu",
        ])
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(res.status.success(), "{stderr}");
    assert!(!stderr.contains("XDG_RUNTIME_DIR"), "{stderr}");
    let summary = format!("aobake: {}: 500 points in ", out.display());
    assert!(stderr.lines().any(|l| l.starts_with(&summary)), "{stderr}");
    let quiet = bake(&input, &out, &["--quiet"]);
    assert!(quiet.status.success());
    assert_eq!(String::from_utf8_lossy(&quiet.stderr), "");
    // Folders where files belong.
    let folder_in = bake(dir.path(), &out, &[]);
    assert_refused(
        &folder_in,
        &dir.path().join("never.glb"),
        "a folder as input",
    );
    assert!(String::from_utf8_lossy(&folder_in.stderr).contains("is a directory"));
    assert_eq!(folder_in.status.code(), Some(2));
    let folder_out = bake(&input, dir.path(), &[]);
    assert!(String::from_utf8_lossy(&folder_out.stderr).contains("is a directory"));
    // A missing argument: clap's message, with the usage line.
    let missing = aobake(&["bake", input.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&missing.stderr);
    assert_eq!(missing.status.code(), Some(2));
    assert!(
        stderr.contains("--output") && stderr.contains("Usage:"),
        "{stderr}"
    );
}
