//! Golden outputs: every method, effect and normal estimator on the shipped models and the hard
//! cases, recorded before the bake core was restructured, so a refactoring that changes a
//! number (or the stages that run, or a report key) fails here.
//!
//! Each case keeps, per output array (`_AO`, `NORMAL`, `COLOR_0`, `_BENT_NORMAL`), an FNV-1a
//! hash of the f32 bits, the mean, and 16 probe values at evenly spaced points; and the stage
//! list with each stage's report keys. The stage lists and keys must match exactly. Arrays must
//! match bit for bit on the machine that recorded them (`AOBAKE_GOLDEN_EXACT=1`, how the
//! refactoring was checked); elsewhere a CPU with other vector units or another libm may round
//! an ulp differently, and an estimated normal near a tie can turn an ulp into a flip, so
//! there the probes must agree within 0.1 at worst and 0.01 on average, and the means within
//! 1e-3: loose for rounding, tight for a refactoring mistake, which moves whole arrays.
//!
//! `AOBAKE_GOLDEN_RECORD=1 cargo test --test golden` rewrites tests/data/golden.json: do that
//! only for an intended change of numbers, measured with the accuracy bench and explained in
//! the commit.

mod common;

use std::collections::BTreeMap;
use std::hash::Hasher;
use std::path::PathBuf;

use aobake::ao::Method;
use aobake::geometry::sampling::sample_mesh;
use aobake::options::{BakeOptions, BakeParams};
use aobake::plan::{self, Baked};
use aobake::progress::Silent;
use aobake::scene::Scene;
use glam::{DVec3, Vec3, Vec4};
use serde::{Deserialize, Serialize};

use common::scenes;

const PROBES: usize = 16;
/// Points sampled from each mesh (small, so that the whole table runs in seconds).
const SAMPLES: usize = 1500;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct ArrayPrint {
    hash: String,
    mean: f64,
    probes: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct CasePrint {
    /// Each stage that ran, with its report keys: `name: key,key,...`.
    stages: Vec<String>,
    ao: ArrayPrint,
    normal: ArrayPrint,
    color: ArrayPrint,
    bent_normal: Option<ArrayPrint>,
}

fn print_of(values: &[f32], width: usize) -> ArrayPrint {
    let mut h = fnv::FnvHasher::default();
    for v in values {
        h.write(&v.to_bits().to_le_bytes());
    }
    let n = values.len() / width;
    let probes = (0..PROBES.min(n))
        .flat_map(|j| {
            let i = j * n / PROBES.min(n);
            values[i * width..(i + 1) * width].iter().copied()
        })
        .collect();
    let mean = values.iter().map(|&v| v as f64).sum::<f64>() / values.len().max(1) as f64;
    ArrayPrint {
        hash: format!("{:016x}", h.finish()),
        mean,
        probes,
    }
}

fn flat3(v: &[Vec3]) -> Vec<f32> {
    v.iter().flat_map(|p| p.to_array()).collect()
}

fn flat4(v: &[Vec4]) -> Vec<f32> {
    v.iter().flat_map(|p| p.to_array()).collect()
}

fn case_print(baked: &Baked) -> CasePrint {
    let stages = baked
        .report
        .stages
        .iter()
        .map(|s| {
            let report = serde_json::to_value(s).expect("a stage report is JSON");
            let mut keys: Vec<String> = report
                .as_object()
                .map(|o| {
                    o.keys()
                        .filter(|k| !matches!(k.as_str(), "name" | "seconds"))
                        .cloned()
                        .collect()
                })
                .unwrap_or_default();
            keys.sort();
            let name = report["name"].as_str().unwrap_or("?").to_string();
            format!("{name}: {}", keys.join(","))
        })
        .collect();
    CasePrint {
        stages,
        ao: print_of(&baked.ao, 1),
        normal: print_of(&flat3(&baked.normals), 3),
        color: print_of(&flat4(&baked.colors), 4),
        bent_normal: baked
            .bent_normals
            .as_deref()
            .map(|b| print_of(&flat3(b), 3)),
    }
}

fn asset(name: &str) -> Scene {
    aobake::io::read_path(&scenes::asset(name)).expect("a shipped model loads")
}

/// Points sampled from a mesh, as a bare cloud (no normals) with the mesh's colours if any.
fn bare_cloud(mesh: &Scene, count: usize, colours: bool) -> Scene {
    let s = sample_mesh(mesh, count, 7).expect("the mesh samples");
    let world = s
        .positions
        .iter()
        .map(|p| mesh.origin + p.as_dvec3())
        .collect();
    let colors = colours.then(|| {
        s.positions
            .iter()
            .map(|p| {
                let c =
                    (p.normalize_or_zero() * 0.5 + Vec3::splat(0.5)).clamp(Vec3::ZERO, Vec3::ONE);
                c.extend(1.0)
            })
            .collect()
    });
    Scene::from_world(world, None, colors, vec![]).expect("a sampled cloud is valid")
}

/// The scenes: the shipped meshes, bare clouds from them, and the hard cases of the brief.
fn scenes() -> Vec<(&'static str, Scene)> {
    let bunny = asset("bunny.ply");
    let airplane = asset("airplane.ply");
    let (fw, fw_normals, _) = scenes::floor_and_wall(0.05, 1.0, 1.0, 0.5);
    let (sphere, _) = scenes::sphere(800, 1.0);
    let plane = scenes::plane(24, 0.1);
    let mut duplicates = scenes::plane(12, 0.1);
    duplicates.extend(duplicates.clone());
    duplicates.extend(scenes::plane(6, 0.1).iter().map(|p| *p + DVec3::Y * 0.2));
    let far: Vec<DVec3> = fw.iter().map(|p| *p + DVec3::new(1e6, -2e6, 5e5)).collect();
    let tiny: Vec<DVec3> = fw.iter().map(|p| *p * 1e-4).collect();
    vec![
        ("bunny_mesh", bunny.clone()),
        ("airplane_mesh", airplane.clone()),
        ("bunny_bare", bare_cloud(&bunny, SAMPLES, false)),
        ("bunny_coloured", bare_cloud(&bunny, SAMPLES, true)),
        (
            "floor_wall_normals",
            Scene::from_world(fw.clone(), Some(fw_normals), None, vec![]).unwrap(),
        ),
        ("floor_wall_bare", scenes::cloud(fw, None)),
        ("sphere_bare", scenes::cloud(sphere, None)),
        ("coplanar", scenes::cloud(plane, None)),
        ("duplicates", scenes::cloud(duplicates, None)),
        ("far_offset", scenes::cloud(far, None)),
        ("tiny_scale", scenes::cloud(tiny, None)),
        (
            "single_point",
            scenes::cloud(vec![DVec3::new(1.0, 2.0, 3.0)], None),
        ),
    ]
}

/// The option sets each scene is baked with.
fn variants() -> Vec<(String, BakeOptions)> {
    let mut v = Vec::new();
    for method in [Method::Paper, Method::Horizon, Method::Raycast] {
        for effects in [
            "ao",
            "bent_normals",
            "ground",
            "multibounce",
            "bent_normals,ground,multibounce",
        ] {
            let opts = BakeParams::from_pairs([
                ("method", method.name()),
                ("effects", effects),
                ("device", "cpu"),
                ("points", &SAMPLES.to_string()),
                ("rays", "32"),
            ])
            .expect("valid options");
            v.push((format!("{}/{effects}", method.name()), opts));
        }
        for normals in ["pca", "paper"] {
            let opts = BakeParams::from_pairs([
                ("method", method.name()),
                ("normals", normals),
                ("device", "cpu"),
                ("points", &SAMPLES.to_string()),
                ("rays", "32"),
            ])
            .expect("valid options");
            v.push((format!("{}/normals={normals}", method.name()), opts));
        }
    }
    for (name, pairs) in [
        (
            "paper/literal-band,k3,angle30",
            vec![
                ("plane-band", "literal"),
                ("k-smallest", "3"),
                ("angle-max", "30"),
            ],
        ),
        (
            "horizon/radius-inf,sectors16",
            vec![("method", "horizon"), ("radius", "inf"), ("sectors", "16")],
        ),
        (
            "horizon/radius-scale6,value0.5",
            vec![
                ("method", "horizon"),
                ("radius-scale", "6"),
                ("value", "0.5"),
            ],
        ),
        (
            "raycast/radius-inf,up-z,ground",
            vec![
                ("method", "raycast"),
                ("radius", "inf"),
                ("up", "z"),
                ("effects", "ground"),
            ],
        ),
    ] {
        let mut pairs = pairs;
        pairs.extend([("device", "cpu"), ("rays", "32")]);
        if !pairs.iter().any(|(k, _)| *k == "method") {
            pairs.push(("method", "paper"));
        }
        let points = SAMPLES.to_string();
        pairs.push(("points", &points));
        let opts = BakeParams::from_pairs(pairs.iter().copied()).expect("valid options");
        v.push((name.to_string(), opts));
    }
    v
}

fn golden_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/golden.json")
}

fn compute() -> BTreeMap<String, Result<CasePrint, String>> {
    let mut out = BTreeMap::new();
    for (scene_name, scene) in scenes() {
        for (variant, opts) in variants() {
            let key = format!("{scene_name} {variant}");
            let result = plan::bake(scene.clone(), &opts, &Silent)
                .map(|b| case_print(&b))
                .map_err(|e| e.to_string());
            out.insert(key, result);
        }
    }
    out
}

fn close(name: &str, got: &ArrayPrint, want: &ArrayPrint, exact: bool) -> Result<(), String> {
    if got.hash == want.hash {
        return Ok(());
    }
    if exact {
        return Err(format!(
            "{name}: bits differ (hash {} != {})",
            got.hash, want.hash
        ));
    }
    if got.probes.len() != want.probes.len() {
        return Err(format!(
            "{name}: {} probes, recorded {}",
            got.probes.len(),
            want.probes.len()
        ));
    }
    let diffs: Vec<f32> = got
        .probes
        .iter()
        .zip(&want.probes)
        .map(|(a, b)| (a - b).abs())
        .collect();
    let max = diffs.iter().copied().fold(0.0f32, f32::max);
    let mean = diffs.iter().sum::<f32>() / diffs.len().max(1) as f32;
    if !(max <= 0.1 && mean <= 0.01 && (got.mean - want.mean).abs() <= 1e-3) {
        return Err(format!(
            "{name}: probes differ by up to {max} (mean {mean}), mean {} against {}",
            got.mean, want.mean
        ));
    }
    Ok(())
}

fn compare(
    got: &Result<CasePrint, String>,
    want: &Result<CasePrint, String>,
    exact: bool,
) -> Result<(), String> {
    match (got, want) {
        (Err(g), Err(w)) if g == w => Ok(()),
        (Ok(g), Ok(w)) => {
            if g.stages != w.stages {
                return Err(format!("stages {:?}, recorded {:?}", g.stages, w.stages));
            }
            close("_AO", &g.ao, &w.ao, exact)?;
            close("NORMAL", &g.normal, &w.normal, exact)?;
            close("COLOR_0", &g.color, &w.color, exact)?;
            match (&g.bent_normal, &w.bent_normal) {
                (Some(g), Some(w)) => close("_BENT_NORMAL", g, w, exact),
                (None, None) => Ok(()),
                _ => Err("_BENT_NORMAL present in one and not the other".into()),
            }
        }
        (g, w) => Err(format!("got {g:?}, recorded {w:?}")),
    }
}

#[test]
fn outputs_match_the_recording() {
    let got = compute();
    let path = golden_path();
    if std::env::var_os("AOBAKE_GOLDEN_RECORD").is_some() {
        // One case a line, so that a diff names the cases that changed.
        let lines: Vec<String> = got
            .iter()
            .map(|(k, v)| {
                let k = serde_json::to_string(k).expect("serialisable");
                let v = serde_json::to_string(v).expect("serialisable");
                format!("{k}: {v}")
            })
            .collect();
        let json = format!("{{\n{}\n}}\n", lines.join(",\n"));
        std::fs::write(&path, json).expect("write the recording");
        eprintln!("recorded {} cases in {}", got.len(), path.display());
        return;
    }
    let text = std::fs::read_to_string(&path).expect("tests/data/golden.json is committed");
    let want: BTreeMap<String, Result<CasePrint, String>> =
        serde_json::from_str(&text).expect("the recording parses");
    let exact = std::env::var_os("AOBAKE_GOLDEN_EXACT").is_some();
    let mut failures = Vec::new();
    for (key, w) in &want {
        match got.get(key) {
            None => failures.push(format!("{key}: not computed any more")),
            Some(g) => {
                if let Err(e) = compare(g, w, exact) {
                    failures.push(format!("{key}: {e}"));
                }
            }
        }
    }
    for key in got.keys().filter(|k| !want.contains_key(*k)) {
        failures.push(format!("{key}: not in the recording"));
    }
    assert!(
        failures.is_empty(),
        "{} of {} cases differ from tests/data/golden.json:\n{}",
        failures.len(),
        want.len(),
        failures.join("\n")
    );
}
