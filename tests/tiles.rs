//! 3D Tiles 1.1 output (issue 20 item 4, SPEC section 9): `aobake bake INPUT -o tileset.json`.
//!
//! On a real bake of a cloud of 300 000 points (several levels at the CLI's 50 000 points a
//! tile) and a deeper tree from the library: the 3D Tiles rules a viewer relies on (every tile
//! has a box and an error, errors fall toward the leaves and are 0 there, ADD refinement at
//! the root, every content URI exists, each child's box lies within its parent's and each
//! tile's points within its box), the Khronos glTF-Validator on every tile (no errors, no
//! warnings; skipped without `npm ci` in tests/support unless AOBAKE_REQUIRE_VALIDATOR=1), and
//! the union of all tiles' points equal to the in-core `.glb` bake's points and AO (positions
//! to within each tile's quantization step). A Z-up input (as LAS/LAZ/E57 are) and its Y-up
//! twin give the same tileset in the same Z-up frame; a re-bake leaves exactly one tiles
//! folder, and a failed one leaves the tileset as it was.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use aobake::io::tiles_out::{self, TileOptions};
use aobake::options::BakeOptions;
use aobake::scene::{Scene, UpAxis};
use aobake::{Baked, Silent};
use common::cli::aobake;
use glam::{DMat4, DVec3, Vec3};
use serde_json::Value;

// ---------------------------------------------------------------------------------------------
// Inputs

/// A wavy terrain of `nx * nz` points (Y up, spacing 1 cm) with a ridge that occludes, far from
/// the origin like a georeferenced scan, and its analytic normals.
fn terrain(nx: usize, nz: usize) -> (Vec<DVec3>, Vec<Vec3>) {
    let offset = DVec3::new(350_000.0, 120.0, -4_200_000.0);
    let height = |x: f64, z: f64| {
        0.05 * (x * 9.0).sin() * (z * 7.0).cos() + 0.4 * (-((x - 2.0) * 4.0).powi(2)).exp()
    };
    let mut points = Vec::with_capacity(nx * nz);
    let mut normals = Vec::with_capacity(nx * nz);
    for iz in 0..nz {
        for ix in 0..nx {
            let (x, z) = (ix as f64 * 0.01, iz as f64 * 0.01);
            let e = 1e-4;
            let dx = (height(x + e, z) - height(x - e, z)) / (2.0 * e);
            let dz = (height(x, z + e) - height(x, z - e)) / (2.0 * e);
            points.push(offset + DVec3::new(x, height(x, z), z));
            normals.push(DVec3::new(-dx, 1.0, -dz).normalize().as_vec3());
        }
    }
    (points, normals)
}

fn write_xyz(path: &Path, points: &[DVec3], normals: &[Vec3]) {
    let mut text = String::with_capacity(points.len() * 64);
    for (p, n) in points.iter().zip(normals) {
        text.push_str(&format!(
            "{:.5} {:.5} {:.5} {} {} {}\n",
            p.x, p.y, p.z, n.x, n.y, n.z
        ));
    }
    std::fs::write(path, text).unwrap();
}

/// `aobake bake INPUT -o OUTPUT` with the paper's method (a neighbourhood method: fast), on the
/// CPU; panics with the stderr on failure.
fn bake_cli(input: &Path, output: &Path) {
    let out = aobake(&[
        "bake",
        input.to_str().unwrap(),
        "-o",
        output.to_str().unwrap(),
        "--method",
        "paper",
        "--device",
        "cpu",
    ]);
    assert!(
        out.status.success(),
        "bake -o {}: {}",
        output.display(),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// One bake of the 300 000-point terrain, through the CLI, to a tileset and to a `.glb`, shared
/// by the tests that read them.
struct CliBake {
    _dir: tempfile::TempDir,
    tileset: PathBuf,
    glb: PathBuf,
}

fn cli_bake() -> &'static CliBake {
    static BAKE: OnceLock<CliBake> = OnceLock::new();
    BAKE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("terrain.xyz");
        let (points, normals) = terrain(600, 500);
        write_xyz(&input, &points, &normals);
        let out = dir.path().join("out");
        std::fs::create_dir(&out).unwrap();
        let tileset = out.join("tileset.json");
        let glb = dir.path().join("terrain.glb");
        bake_cli(&input, &tileset);
        bake_cli(&input, &glb);
        CliBake {
            _dir: dir,
            tileset,
            glb,
        }
    })
}

/// The library's bake of `scene` with the paper's method on the CPU.
fn bake_lib(scene: Scene) -> Baked {
    let opts = BakeOptions {
        method: aobake::ao::Method::Paper,
        device: aobake::options::DeviceChoice::Cpu,
        ..Default::default()
    };
    aobake::bake(scene, &opts, &Silent).unwrap()
}

fn write_lib(baked: &Baked, path: &Path, tile_points: usize) -> tiles_out::Written {
    let extras = serde_json::to_value(&baked.report).unwrap();
    tiles_out::write_tileset(&baked.asset(&extras), path, &TileOptions { tile_points }).unwrap()
}

// ---------------------------------------------------------------------------------------------
// Reading a GLB back: every accessor decoded as the glTF spec says (stride, normalization)

struct Glb {
    doc: Value,
    bin: Vec<u8>,
}

fn read_glb(path: &Path) -> Glb {
    let b = std::fs::read(path).unwrap();
    let u32_at = |at: usize| u32::from_le_bytes(b[at..at + 4].try_into().unwrap()) as usize;
    assert_eq!(&b[..4], b"glTF", "{}", path.display());
    let json_len = u32_at(12);
    let doc = serde_json::from_slice(&b[20..20 + json_len]).unwrap();
    let bin_at = 20 + json_len;
    let bin = b[bin_at + 8..bin_at + 8 + u32_at(bin_at)].to_vec();
    Glb { doc, bin }
}

impl Glb {
    /// The accessor of the first primitive's attribute `name`, as f64 values per element.
    fn attribute(&self, name: &str) -> Vec<Vec<f64>> {
        let index = self.doc["meshes"][0]["primitives"][0]["attributes"][name]
            .as_u64()
            .unwrap_or_else(|| panic!("no attribute {name}")) as usize;
        let a = &self.doc["accessors"][index];
        let view = &self.doc["bufferViews"][a["bufferView"].as_u64().unwrap() as usize];
        let comps = match a["type"].as_str().unwrap() {
            "SCALAR" => 1,
            "VEC3" => 3,
            "VEC4" => 4,
            t => panic!("type {t}"),
        };
        let (size, read): (usize, fn(&[u8]) -> f64) = match a["componentType"].as_u64().unwrap() {
            5126 => (4, |c| f64::from(f32::from_le_bytes(c.try_into().unwrap()))),
            5123 => (2, |c| f64::from(u16::from_le_bytes(c.try_into().unwrap()))),
            5120 => (1, |c| f64::from(c[0] as i8)),
            t => panic!("component type {t}"),
        };
        let normalized = a["normalized"] == true;
        let norm = match (normalized, a["componentType"].as_u64().unwrap()) {
            (true, 5123) => 65535.0,
            (true, 5120) => 127.0,
            _ => 1.0,
        };
        // glTF 2.0, 3.11: a normalized signed value is max(c / 127, -1).
        let floor = if normalized { -1.0 } else { f64::NEG_INFINITY };
        let stride = view["byteStride"]
            .as_u64()
            .map_or(size * comps, |s| s as usize);
        let start = view["byteOffset"].as_u64().unwrap_or(0) as usize
            + a["byteOffset"].as_u64().unwrap_or(0) as usize;
        (0..a["count"].as_u64().unwrap() as usize)
            .map(|i| {
                (0..comps)
                    .map(|c| {
                        let at = start + i * stride + c * size;
                        (read(&self.bin[at..at + size]) / norm).max(floor)
                    })
                    .collect()
            })
            .collect()
    }

    /// The single node's translation and uniform scale.
    fn node(&self) -> (DVec3, f64) {
        let node = &self.doc["nodes"][0];
        assert!(node.get("rotation").is_none() && node.get("matrix").is_none());
        let v = |k: &str, d: f64| -> Vec<f64> {
            node[k].as_array().map_or(vec![d; 3], |a| {
                a.iter().map(|x| x.as_f64().unwrap()).collect()
            })
        };
        let (t, s) = (v("translation", 0.0), v("scale", 1.0));
        assert!(s[0] == s[1] && s[1] == s[2], "uniform scale: {s:?}");
        (DVec3::new(t[0], t[1], t[2]), s[0])
    }
}

fn dvec(v: &[f64]) -> DVec3 {
    DVec3::new(v[0], v[1], v[2])
}

/// The viewer's turn of glTF content from Y up to the tileset's Z up.
fn y_up_to_z_up(g: DVec3) -> DVec3 {
    DVec3::new(g.x, -g.z, g.y)
}

// ---------------------------------------------------------------------------------------------
// Walking a tileset

/// Baked points in one frame: positions, unit normals, AO, colours.
#[derive(Default)]
struct Points {
    world: Vec<DVec3>,
    normals: Vec<DVec3>,
    ao: Vec<f64>,
    colors: Vec<[f64; 4]>,
    /// Per point: how far its position may be from the baked one (its tile's step).
    tolerance: Vec<f64>,
}

/// One tile as found: its JSON, its depth and the transform down to it.
struct Tile {
    json: Value,
    depth: usize,
    transform: DMat4,
    parent_box: Option<Vec<f64>>,
}

fn read_tileset(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

fn walk(doc: &Value) -> Vec<Tile> {
    fn visit(
        t: &Value,
        depth: usize,
        parent: &DMat4,
        parent_box: Option<Vec<f64>>,
        out: &mut Vec<Tile>,
    ) {
        let transform = match t["transform"].as_array() {
            Some(m) => {
                let m: Vec<f64> = m.iter().map(|x| x.as_f64().unwrap()).collect();
                *parent * DMat4::from_cols_slice(&m)
            }
            None => *parent,
        };
        let own_box = box_of(t);
        for c in t["children"].as_array().into_iter().flatten() {
            visit(c, depth + 1, &transform, Some(own_box.clone()), out);
        }
        out.push(Tile {
            json: t.clone(),
            depth,
            transform,
            parent_box,
        });
    }
    let mut out = Vec::new();
    visit(&doc["root"], 0, &DMat4::IDENTITY, None, &mut out);
    out
}

fn box_of(tile: &Value) -> Vec<f64> {
    let b: Vec<f64> = tile["boundingVolume"]["box"]
        .as_array()
        .expect("every tile has a boundingVolume box")
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(b.len(), 12);
    b
}

/// Whether `p` lies in the oriented box `b` (centre, three half-axes), within `eps`.
fn in_box(b: &[f64], p: DVec3, eps: f64) -> bool {
    let c = dvec(&b[0..3]);
    (0..3).all(|k| {
        let axis = dvec(&b[3 + 3 * k..6 + 3 * k]);
        let len2 = axis.length_squared();
        (p - c).dot(axis).abs() <= len2 + eps * len2.sqrt()
    })
}

fn corners(b: &[f64]) -> Vec<DVec3> {
    let c = dvec(&b[0..3]);
    let axes = [dvec(&b[3..6]), dvec(&b[6..9]), dvec(&b[9..12])];
    (0..8)
        .map(|i| {
            (0..3).fold(c, |p, k| {
                if i & (1 << k) != 0 {
                    p + axes[k]
                } else {
                    p - axes[k]
                }
            })
        })
        .collect()
}

/// The points of one tile in the tileset's frame.
fn tile_points(glb: &Glb, transform: &DMat4) -> Points {
    let (t, s) = glb.node();
    let step = s / 65535.0;
    let world: Vec<DVec3> = glb
        .attribute("POSITION")
        .iter()
        .map(|q| transform.transform_point3(y_up_to_z_up(t + dvec(q) * s)))
        .collect();
    let normals = glb
        .attribute("NORMAL")
        .iter()
        .map(|n| {
            transform
                .transform_vector3(y_up_to_z_up(dvec(n)))
                .normalize()
        })
        .collect();
    Points {
        tolerance: vec![step; world.len()],
        world,
        normals,
        ao: ao_of(glb),
        colors: colors_of(glb),
    }
}

/// The `_AO` of a GLB's points.
fn ao_of(glb: &Glb) -> Vec<f64> {
    glb.attribute("_AO").iter().map(|a| a[0]).collect()
}

/// The `COLOR_0` of a GLB's points, RGBA.
fn colors_of(glb: &Glb) -> Vec<[f64; 4]> {
    glb.attribute("COLOR_0")
        .iter()
        .map(|c| [c[0], c[1], c[2], c[3]])
        .collect()
}

/// Checks the 3D Tiles 1.1 rules on the tileset at `path` and returns the union of its tiles'
/// points and its depth (levels below the root).
fn check_tileset(path: &Path) -> (Points, usize) {
    let doc = read_tileset(path);
    assert_eq!(doc["asset"]["version"], "1.1");
    assert_eq!(doc["root"]["refine"], "ADD", "refine at the root");
    let top = doc["geometricError"]
        .as_f64()
        .expect("tileset geometricError");
    assert!(top >= doc["root"]["geometricError"].as_f64().unwrap());
    let dir = path.parent().unwrap();
    let mut union = Points::default();
    let mut folders = std::collections::BTreeSet::new();
    let tiles = walk(&doc);
    for tile in &tiles {
        let t = &tile.json;
        let error = t["geometricError"]
            .as_f64()
            .expect("every tile has a geometricError");
        assert!(error >= 0.0);
        let children = t["children"].as_array().cloned().unwrap_or_default();
        if children.is_empty() {
            assert_eq!(error, 0.0, "a leaf's error is 0");
        }
        for c in &children {
            let ce = c["geometricError"].as_f64().unwrap();
            assert!(
                ce < error,
                "errors fall toward the leaves: {ce} under {error}"
            );
        }
        let own = box_of(t);
        if let Some(parent) = &tile.parent_box {
            for corner in corners(&own) {
                assert!(
                    in_box(parent, corner, 1e-9),
                    "a child's box is within its parent's"
                );
            }
        }
        let uri = t["content"]["uri"]
            .as_str()
            .expect("every tile has content here");
        assert!(!uri.contains(".."), "{uri}");
        folders.insert(uri.split('/').next().unwrap().to_string());
        let file = dir.join(uri);
        assert!(file.is_file(), "content {uri} exists");
        let points = tile_points(&read_glb(&file), &tile.transform);
        // The box is in the frame of the tile's transform, without it.
        let local = tile.transform.inverse();
        for p in &points.world {
            assert!(
                in_box(&own, local.transform_point3(*p), 1e-6),
                "{uri}: a point outside its box"
            );
        }
        append(&mut union, points);
    }
    assert_eq!(folders.len(), 1, "one tiles folder: {folders:?}");
    let depth = tiles.iter().map(|t| t.depth).max().unwrap();
    (union, depth)
}

fn append(all: &mut Points, p: Points) {
    all.world.extend(p.world);
    all.normals.extend(p.normals);
    all.ao.extend(p.ao);
    all.colors.extend(p.colors);
    all.tolerance.extend(p.tolerance);
}

/// Every tile of the tileset at `path` through the Khronos glTF-Validator: no errors and no
/// warnings (the `.glb` writer's own bar, tests/gltf_validator.rs).
fn validate_tiles(path: &Path) {
    let doc = read_tileset(path);
    let dir = path.parent().unwrap();
    let files: Vec<PathBuf> = walk(&doc)
        .iter()
        .map(|t| dir.join(t.json["content"]["uri"].as_str().unwrap()))
        .collect();
    std::thread::scope(|s| {
        for half in files.chunks(files.len().div_ceil(2)) {
            s.spawn(move || {
                for f in half {
                    if let Some(report) = common::validator::assert_valid(f) {
                        let warnings = common::validator::messages(&report, 1);
                        assert!(warnings.is_empty(), "{}: {warnings:?}", f.display());
                    }
                }
            });
        }
    });
}

/// Asserts that `got` holds exactly the points of `want`, each once: position within the
/// tile's quantization step, the same AO (stored as f32), the colour within half a 16-bit
/// step, the normal within its 8-bit components' rounding (half of 1/127 each: under 0.4
/// degrees).
fn assert_same_points(got: &Points, want: &Points) {
    assert_eq!(got.world.len(), want.world.len(), "point count");
    let cell = got.tolerance.iter().cloned().fold(0.0, f64::max) * 2.0;
    let key = |p: DVec3| ((p / cell).floor().as_i64vec3()).to_array();
    let mut grid: HashMap<[i64; 3], Vec<usize>> = HashMap::new();
    for (i, p) in got.world.iter().enumerate() {
        grid.entry(key(*p)).or_default().push(i);
    }
    let mut used = vec![false; got.world.len()];
    for (j, w) in want.world.iter().enumerate() {
        let k = key(*w);
        let found = neighbours(k).into_iter().find_map(|nk| {
            grid.get(&nk)?.iter().copied().find(|&i| {
                !used[i]
                    && (got.world[i] - *w).abs().max_element() <= got.tolerance[i] + 1e-9
                    && got.ao[i] == want.ao[j]
            })
        });
        let i = found
            .unwrap_or_else(|| panic!("baked point {j} at {w} (AO {}) is in no tile", want.ao[j]));
        used[i] = true;
        let cos = got.normals[i].dot(want.normals[j].normalize());
        assert!(cos > 0.99997, "normal of point {j}: cos {cos}");
        for c in 0..4 {
            let d = (got.colors[i][c] - want.colors[j][c]).abs();
            assert!(d <= 0.5 / 65535.0 + 1e-7, "colour of point {j}: {d}");
        }
    }
}

fn neighbours(k: [i64; 3]) -> Vec<[i64; 3]> {
    let mut out = Vec::with_capacity(27);
    for dx in -1..=1 {
        for dy in -1..=1 {
            for dz in -1..=1 {
                out.push([k[0] + dx, k[1] + dy, k[2] + dz]);
            }
        }
    }
    out
}

/// A `.glb` bake's points turned into the tileset's frame (it is of a Y-up input).
fn glb_points(path: &Path) -> Points {
    let glb = read_glb(path);
    let (t, s) = glb.node();
    assert_eq!(s, 1.0);
    let world: Vec<DVec3> = glb
        .attribute("POSITION")
        .iter()
        .map(|p| y_up_to_z_up(t + dvec(p)))
        .collect();
    Points {
        tolerance: vec![0.0; world.len()],
        world,
        normals: glb
            .attribute("NORMAL")
            .iter()
            .map(|n| y_up_to_z_up(dvec(n)))
            .collect(),
        ao: ao_of(&glb),
        colors: colors_of(&glb),
    }
}

/// A library bake's points in the tileset's frame: Z-up inputs as they are, Y-up ones turned.
fn baked_points(b: &Baked) -> Points {
    let frame = |v: DVec3| match b.up {
        UpAxis::Z => v,
        UpAxis::Y => y_up_to_z_up(v),
    };
    let n = b.positions.len();
    Points {
        world: b
            .positions
            .iter()
            .map(|p| frame(b.origin + p.as_dvec3()))
            .collect(),
        normals: b.normals.iter().map(|v| frame(v.as_dvec3())).collect(),
        ao: b.ao.iter().map(|&a| f64::from(a.clamp(0.0, 1.0))).collect(),
        colors: b
            .colors
            .iter()
            .map(|c| {
                c.clamp(glam::Vec4::ZERO, glam::Vec4::ONE)
                    .as_dvec4()
                    .to_array()
            })
            .collect(),
        tolerance: vec![0.0; n],
    }
}

fn tiles_folders(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("tiles-"))
        .collect();
    names.sort();
    names
}

// ---------------------------------------------------------------------------------------------
// Tests

#[test]
fn a_cli_tileset_follows_the_3d_tiles_rules_and_holds_the_glb_bake() {
    let bake = cli_bake();
    let (got, depth) = check_tileset(&bake.tileset);
    assert!(
        depth >= 2,
        "300 000 points at 50 000 a tile: several levels, got {depth}"
    );
    assert_same_points(&got, &glb_points(&bake.glb));
    // The report once, in the tileset; the root carries the scan's offset.
    let doc = read_tileset(&bake.tileset);
    assert_eq!(doc["asset"]["extras"]["aobake"]["method"], "paper");
    let m = doc["root"]["transform"]
        .as_array()
        .expect("a root transform");
    let t = DVec3::new(
        m[12].as_f64().unwrap(),
        m[13].as_f64().unwrap(),
        m[14].as_f64().unwrap(),
    );
    // The terrain's centre (Y up) turned to Z up: (x, y, z) -> (x, -z, y).
    let want = DVec3::new(350_003.0, 4_199_997.5, 120.2);
    assert!((t - want).abs().max_element() < 0.1, "{t}");
}

#[test]
fn every_tile_of_a_cli_tileset_passes_the_gltf_validator() {
    validate_tiles(&cli_bake().tileset);
}

#[test]
fn a_deeper_tree_from_the_library_holds_every_baked_point() {
    // A strip 6 m long at 1 cm spacing: many points per root cell, so the tree goes deep.
    let (points, normals) = terrain(600, 100);
    let baked = bake_lib(common::scenes::cloud(points, Some(normals)));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tileset.json");
    let written = write_lib(&baked, &path, 2000);
    let (got, depth) = check_tileset(&path);
    assert!(
        depth >= 3,
        "60 000 points at 2 000 a tile: got {depth} levels"
    );
    assert_eq!(written.tiles, walk(&read_tileset(&path)).len());
    assert_same_points(&got, &baked_points(&baked));
    validate_tiles(&path);
}

/// A Z-up scan (as LAS, LAZ and E57 inputs are) and the same scan with Y up give one tileset:
/// the same points in the same Z-up frame, the floor's normals along +Z in both.
#[test]
fn a_z_up_input_stays_z_up_and_a_y_up_one_is_stood_up() {
    // A floor at z = 150 with a wall along x = 0, georeferenced like a UTM scan.
    let offset = DVec3::new(500_000.0, 4_200_000.0, 150.0);
    let mut z_up = Vec::new();
    let mut z_normals = Vec::new();
    for i in 0..120 {
        for j in 0..120 {
            z_up.push(offset + DVec3::new(0.02 + i as f64 * 0.02, j as f64 * 0.02, 0.0));
            z_normals.push(Vec3::Z);
        }
        for k in 0..40 {
            z_up.push(offset + DVec3::new(0.0, i as f64 * 0.02, 0.02 + k as f64 * 0.02));
            z_normals.push(Vec3::X);
        }
    }
    // The twin in glTF's convention: Z up becomes Y up, (x, y, z) -> (x, z, -y).
    let twin = |v: DVec3| DVec3::new(v.x, v.z, -v.y);
    let y_up: Vec<DVec3> = z_up.iter().map(|&p| twin(p)).collect();
    let y_normals: Vec<Vec3> = z_normals
        .iter()
        .map(|n| twin(n.as_dvec3()).as_vec3())
        .collect();
    let mut scene = common::scenes::cloud(z_up.clone(), Some(z_normals.clone()));
    scene.up = Some(UpAxis::Z); // what the LAS, LAZ and E57 readers set
    let baked_z = bake_lib(scene);
    let baked_y = bake_lib(common::scenes::cloud(y_up, Some(y_normals)));
    assert_eq!((baked_z.up, baked_y.up), (UpAxis::Z, UpAxis::Y));

    let dir = tempfile::tempdir().unwrap();
    let mut roots = Vec::new();
    for (name, baked) in [("z", &baked_z), ("y", &baked_y)] {
        let sub = dir.path().join(name);
        std::fs::create_dir(&sub).unwrap();
        let path = sub.join("tileset.json");
        write_lib(baked, &path, 3000);
        let (got, _) = check_tileset(&path);
        // Both hold the Z-up scan's own coordinates, whatever the input's up.
        let want = Points {
            world: z_up.clone(),
            normals: z_normals.iter().map(|n| n.as_dvec3()).collect(),
            ..baked_points(baked)
        };
        assert_same_points(&got, &want);
        let floor_up = got.normals.iter().filter(|n| n.z > 0.999).count();
        assert_eq!(floor_up, 120 * 120, "{name}: the floor faces +Z");
        roots.push(read_tileset(&path)["root"].clone());
    }
    let t = |r: &Value| -> Vec<f64> {
        let m = r["transform"].as_array().unwrap();
        m.iter().map(|x| x.as_f64().unwrap()).collect()
    };
    assert_eq!(t(&roots[0]), t(&roots[1]), "the same root transform");
    assert!(
        (t(&roots[0])[14] - 150.4).abs() < 0.5,
        "the offset stays Z up"
    );
    let (bz, by) = (box_of(&roots[0]), box_of(&roots[1]));
    assert!(
        bz.iter().zip(&by).all(|(a, b)| (a - b).abs() < 1e-6),
        "{bz:?} {by:?}"
    );
}

#[test]
fn a_rebake_leaves_one_tiles_folder_and_a_failed_one_leaves_the_tileset() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("small.xyz");
    let (points, normals) = terrain(80, 60);
    write_xyz(&input, &points, &normals);
    let path = dir.path().join("tileset.json");
    bake_cli(&input, &path);
    let first = tiles_folders(dir.path());
    bake_cli(&input, &path);
    let second = tiles_folders(dir.path());
    assert_eq!(second.len(), 1, "{second:?}");
    assert_ne!(first, second, "a new folder each bake");
    let uri = read_tileset(&path)["root"]["content"]["uri"]
        .as_str()
        .unwrap()
        .to_string();
    assert!(uri.starts_with(&format!("{}/", second[0])), "{uri}");
    check_tileset(&path);

    // A bake that fails (a non-finite coordinate) leaves the tileset and its folder alone.
    let before = std::fs::read(&path).unwrap();
    let bad = dir.path().join("bad.xyz");
    std::fs::write(&bad, "0 0 0\n1 nan 0\n0 1 0\n").unwrap();
    let out = aobake(&["bake", bad.to_str().unwrap(), "-o", path.to_str().unwrap()]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(stderr.trim().lines().count(), 1, "one line: {stderr}");
    assert_eq!(std::fs::read(&path).unwrap(), before);
    assert_eq!(tiles_folders(dir.path()), second);
    let entries = std::fs::read_dir(dir.path()).unwrap().count();
    assert_eq!(
        entries, 4,
        "small.xyz, bad.xyz, tileset.json, its folder, nothing else"
    );
}
