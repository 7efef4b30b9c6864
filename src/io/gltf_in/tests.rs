use std::path::Path;

use base64::Engine as _;
use glam::{DVec3, Vec3, Vec4};
use serde_json::{json, Value};

use super::*;
use crate::io::{gltf_out, PointAsset};

/// Builds small glTF documents: accessors over one buffer.
#[derive(Default)]
struct Builder {
    bin: Vec<u8>,
    views: Vec<Value>,
    accessors: Vec<Value>,
}

impl Builder {
    fn view(&mut self, bytes: &[u8]) -> usize {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        self.views.push(json!({
            "buffer": 0, "byteOffset": self.bin.len(), "byteLength": bytes.len()
        }));
        self.bin.extend_from_slice(bytes);
        self.views.len() - 1
    }

    fn floats(&mut self, data: &[f32], ty: &str) -> usize {
        let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        let width = match ty {
            "SCALAR" => 1,
            "VEC3" => 3,
            _ => 4,
        };
        let view = self.view(&bytes);
        self.accessor(json!({
            "bufferView": view, "componentType": 5126, "count": data.len() / width, "type": ty
        }))
    }

    fn positions(&mut self, data: &[[f32; 3]]) -> usize {
        let flat: Vec<f32> = data.iter().flatten().copied().collect();
        let a = self.floats(&flat, "VEC3");
        let (lo, hi) = data.iter().fold(
            ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]),
            |(mut lo, mut hi), p| {
                for k in 0..3 {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                }
                (lo, hi)
            },
        );
        self.accessors[a]["min"] = json!(lo);
        self.accessors[a]["max"] = json!(hi);
        a
    }

    fn indices_u16(&mut self, data: &[u16]) -> usize {
        let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = self.view(&bytes);
        self.accessor(json!({
            "bufferView": view, "componentType": 5123, "count": data.len(), "type": "SCALAR"
        }))
    }

    fn accessor(&mut self, a: Value) -> usize {
        self.accessors.push(a);
        self.accessors.len() - 1
    }

    /// The document with `rest` (meshes, nodes, scenes...) merged in.
    fn json(&self, rest: Value, buffer: Value) -> Value {
        let mut doc = json!({
            "asset": {"version": "2.0"},
            "accessors": self.accessors,
            "bufferViews": self.views,
            "buffers": [buffer],
        });
        for (k, v) in rest.as_object().unwrap() {
            doc[k] = v.clone();
        }
        doc
    }

    /// A `.gltf` with the buffer as a data URI.
    fn gltf(&self, rest: Value) -> Vec<u8> {
        let uri = format!(
            "data:application/octet-stream;base64,{}",
            base64::engine::general_purpose::STANDARD.encode(&self.bin)
        );
        let doc = self.json(rest, json!({"byteLength": self.bin.len(), "uri": uri}));
        serde_json::to_vec(&doc).unwrap()
    }

    /// A `.glb`.
    fn glb(&self, rest: Value) -> Vec<u8> {
        let doc = self.json(rest, json!({"byteLength": self.bin.len()}));
        glb_bytes(&serde_json::to_vec(&doc).unwrap(), &self.bin)
    }
}

fn glb_bytes(json: &[u8], bin: &[u8]) -> Vec<u8> {
    let mut json = json.to_vec();
    while !json.len().is_multiple_of(4) {
        json.push(b' ');
    }
    let mut bin = bin.to_vec();
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let total = 12 + 8 + json.len() + 8 + bin.len();
    let mut out = Vec::new();
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&json);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(&bin);
    out
}

/// One mesh with the given primitives, on one node, in one scene.
fn single(primitives: Value) -> Value {
    json!({
        "meshes": [{"primitives": primitives}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
        "scene": 0,
    })
}

fn world(scene: &Scene) -> Vec<DVec3> {
    scene
        .positions
        .iter()
        .map(|p| scene.origin + p.as_dvec3())
        .collect()
}

fn close(a: DVec3, b: DVec3, tol: f64) -> bool {
    (a - b).length() <= tol
}

fn err(bytes: &[u8], base: Option<&Path>) -> String {
    match read(bytes, base) {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

fn written() -> (DVec3, Vec<Vec3>, Vec<Vec3>, Vec<Vec4>, Vec<f32>) {
    let origin = DVec3::new(1.0e6 + 0.25, -3.0e5, 12.5);
    let positions = vec![
        Vec3::new(0.0, 0.0, 0.0),
        Vec3::new(1.5, -2.0, 0.001),
        Vec3::new(-0.75, 3.0, 4.0),
    ];
    let normals = vec![Vec3::X, Vec3::new(0.0, 0.6, 0.8), Vec3::NEG_Z];
    let colors = vec![
        Vec4::new(1.0, 0.5, 0.25, 1.0),
        Vec4::new(0.0, 0.0, 0.0, 1.0),
        Vec4::new(0.1, 0.2, 0.3, 1.0),
    ];
    let ao = vec![0.0, 0.5, 1.0];
    (origin, positions, normals, colors, ao)
}

#[test]
fn round_trip_through_the_writer() {
    let (origin, positions, normals, colors, ao) = written();
    let extras = json!({"method": "test"});
    let asset = PointAsset {
        origin,
        positions: &positions,
        normals: &normals,
        colors: &colors,
        ao: &ao,
        bent_normals: None,
        extras: &extras,
        up: crate::scene::UpAxis::Y,
        write: crate::io::WriteOptions::default(),
    };
    for bytes in [
        gltf_out::write_glb(&asset).unwrap(),
        gltf_out::write_gltf_embedded(&asset).unwrap(),
    ] {
        let scene = read(&bytes, None).unwrap();
        assert!(!scene.is_mesh());
        let got = world(&scene);
        assert_eq!(got.len(), 3);
        for (g, p) in got.iter().zip(&positions) {
            // Millimetre-exact at 1e6: the translation is f64 in the JSON and read as f64.
            assert!(close(*g, origin + p.as_dvec3(), 1e-6), "{g} vs {p}");
        }
        let ns = scene.normals.as_ref().unwrap();
        for (a, b) in ns.iter().zip(&normals) {
            assert!((*a - *b).length() < 1e-6);
        }
        assert_eq!(scene.colors.as_ref().unwrap(), &colors);
    }
}

#[test]
fn node_hierarchy_transforms_positions_and_normals() {
    let mut b = Builder::default();
    let pos = b.positions(&[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
    let s = std::f64::consts::FRAC_1_SQRT_2;
    let nrm = b.floats(
        &[s as f32, s as f32, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0],
        "VEC3",
    );
    let h = (std::f64::consts::FRAC_PI_4).sin();
    let doc = json!({
        "meshes": [{"primitives": [{"attributes": {"POSITION": pos, "NORMAL": nrm}, "mode": 0}]}],
        "nodes": [
            // Parent: translate (10, 0, 0), rotate 90 degrees about +Z.
            {"children": [1], "translation": [10.0, 0.0, 0.0], "rotation": [0.0, 0.0, h, h]},
            // Child: scale (2, 1, 1).
            {"mesh": 0, "scale": [2.0, 1.0, 1.0]},
        ],
        "scenes": [{"nodes": [0]}],
    });
    let scene = read(&b.gltf(doc), None).unwrap();
    let got = world(&scene);
    // p -> scale -> rotate (x, y) -> (-y, x) -> translate.
    let expected = [
        DVec3::new(10.0, 2.0, 0.0),
        DVec3::new(9.0, 0.0, 0.0),
        DVec3::new(10.0, 0.0, 1.0),
    ];
    for (g, e) in got.iter().zip(expected) {
        assert!(close(*g, e, 1e-6), "{g} vs {e}");
    }
    // Normal (1, 1, 0)/sqrt2 under inverse-transpose of scale (2,1,1): (0.5, 1, 0), then
    // rotated: (-1, 0.5, 0), normalised.
    let n0 = scene.normals.as_ref().unwrap()[0];
    let e = Vec3::new(-1.0, 0.5, 0.0).normalize();
    assert!((n0 - e).length() < 1e-5, "{n0} vs {e}");
    assert!((scene.normals.as_ref().unwrap()[1] - Vec3::Z).length() < 1e-6);
}

#[test]
fn matrix_nodes_and_no_scene_use_root_nodes() {
    let mut b = Builder::default();
    let pos = b.positions(&[[1.0, 2.0, 3.0]]);
    // No "scenes": every root node counts; node 1 (a root) uses a column-major matrix.
    let doc = json!({
        "meshes": [{"primitives": [{"attributes": {"POSITION": pos}, "mode": 0}]}],
        "nodes": [
            {"mesh": 0},
            {"mesh": 0, "matrix": [1,0,0,0, 0,1,0,0, 0,0,1,0, 100.5,0,0,1]},
        ],
    });
    let scene = read(&b.gltf(doc), None).unwrap();
    let got = world(&scene);
    assert_eq!(got.len(), 2);
    assert!(close(got[0], DVec3::new(1.0, 2.0, 3.0), 1e-9));
    assert!(close(got[1], DVec3::new(101.5, 2.0, 3.0), 1e-9));
}

#[test]
fn strips_and_fans_triangulate_with_consistent_winding() {
    // A strip over a 2x3 grid of vertices in the z = 0 plane (zig-zag order), and a fan.
    let strip_pts = [
        [0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, 1.0, 0.0],
        [2.0, 0.0, 0.0],
        [2.0, 1.0, 0.0],
    ];
    let fan_pts = [
        [0.0, 0.0, 5.0],
        [1.0, 0.0, 5.0],
        [1.0, 1.0, 5.0],
        [0.0, 1.0, 5.0],
        [-1.0, 0.0, 5.0],
    ];
    let mut b = Builder::default();
    let strip = b.positions(&strip_pts);
    let fan = b.positions(&fan_pts);
    let doc = single(json!([
        {"attributes": {"POSITION": strip}, "mode": 5},
        {"attributes": {"POSITION": fan}, "mode": 6},
    ]));
    let scene = read(&b.glb(doc), None).unwrap();
    assert!(scene.is_mesh());
    assert_eq!(
        scene.triangles,
        vec![
            [0, 1, 2],
            [1, 3, 2],
            [2, 3, 4],
            [3, 5, 4],
            // The fan's vertices start at 6: {v_(i+1), v_(i+2), v_0}.
            [7, 8, 6],
            [8, 9, 6],
            [9, 10, 6],
        ]
    );
    let normal = |t: &[u32; 3]| {
        let p = |i: u32| scene.positions[i as usize];
        (p(t[1]) - p(t[0])).cross(p(t[2]) - p(t[0])).normalize()
    };
    let strip_n: Vec<Vec3> = scene.triangles[..4].iter().map(normal).collect();
    assert!(
        strip_n.iter().all(|n| (*n - strip_n[0]).length() < 1e-6),
        "{strip_n:?}"
    );
    let fan_n: Vec<Vec3> = scene.triangles[4..].iter().map(normal).collect();
    assert!(
        fan_n.iter().all(|n| (*n - Vec3::Z).length() < 1e-6),
        "{fan_n:?}"
    );
}

#[test]
fn mirroring_transforms_keep_the_front_face() {
    let mut b = Builder::default();
    let pos = b.positions(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
    let doc = json!({
        "meshes": [{"primitives": [{"attributes": {"POSITION": pos}}]}],
        "nodes": [{"mesh": 0, "scale": [-1.0, 1.0, 1.0]}],
        "scenes": [{"nodes": [0]}],
    });
    let scene = read(&b.gltf(doc), None).unwrap();
    let t = scene.triangles[0];
    let p = |i: u32| scene.positions[i as usize];
    let n = (p(t[1]) - p(t[0])).cross(p(t[2]) - p(t[0]));
    // The front face of a CCW triangle facing +Z still faces +Z after mirroring x.
    assert!(n.z > 0.0, "{n}");
}

#[test]
fn indexed_strip_drops_degenerate_triangles() {
    let mut b = Builder::default();
    let pos = b.positions(&[
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [1.0, 1.0, 0.0],
    ]);
    let idx = b.indices_u16(&[0, 1, 2, 2, 3]);
    let doc = single(json!([{"attributes": {"POSITION": pos}, "indices": idx, "mode": 5}]));
    let scene = read(&b.gltf(doc), None).unwrap();
    // (0,1,2) kept; (1,2,2) and (2,2,3) degenerate.
    assert_eq!(scene.triangles, vec![[0, 1, 2]]);
}

#[test]
fn sparse_accessors_are_applied() {
    let mut b = Builder::default();
    let base = b.positions(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]);
    let idx_view = b.view(&1u16.to_le_bytes());
    let val_view = b.view(&[5.0f32, 5.0, 5.0].map(f32::to_le_bytes).concat());
    b.accessors[base]["sparse"] = json!({
        "count": 1,
        "indices": {"bufferView": idx_view, "componentType": 5123},
        "values": {"bufferView": val_view},
    });
    b.accessors[base]["max"] = json!([5.0, 5.0, 5.0]);
    // And a view-less sparse colour accessor: zeros except element 2.
    let cidx = b.view(&[2u8]);
    let cval = b.view(&[0.5f32, 0.25, 1.0].map(f32::to_le_bytes).concat());
    let col = b.accessor(json!({
        "componentType": 5126, "count": 3, "type": "VEC3",
        "sparse": {
            "count": 1,
            "indices": {"bufferView": cidx, "componentType": 5121},
            "values": {"bufferView": cval},
        }
    }));
    let doc = single(json!([{"attributes": {"POSITION": base, "COLOR_0": col}, "mode": 0}]));
    let scene = read(&b.glb(doc), None).unwrap();
    let got = world(&scene);
    assert!(close(got[0], DVec3::ZERO, 1e-9));
    assert!(close(got[1], DVec3::splat(5.0), 1e-9));
    assert!(close(got[2], DVec3::new(2.0, 0.0, 0.0), 1e-9));
    let c = scene.colors.unwrap();
    assert_eq!(c[0], Vec4::new(0.0, 0.0, 0.0, 1.0));
    assert_eq!(c[2], Vec4::new(0.5, 0.25, 1.0, 1.0));
}

#[test]
fn normalized_u8_colours_and_partial_attributes() {
    let mut b = Builder::default();
    let p0 = b.positions(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]);
    let cv = b.view(&[255, 0, 51, 255, 0, 255, 0, 255]);
    let c0 = b.accessor(json!({
        "bufferView": cv, "componentType": 5121, "normalized": true, "count": 2, "type": "VEC4"
    }));
    let p1 = b.positions(&[[0.0, 1.0, 0.0]]);
    let n1 = b.floats(&[0.0, 0.0, 2.0], "VEC3");
    let doc = single(json!([
        {"attributes": {"POSITION": p0, "COLOR_0": c0}, "mode": 0},
        {"attributes": {"POSITION": p1, "NORMAL": n1}, "mode": 0},
    ]));
    let scene = read(&b.gltf(doc), None).unwrap();
    let c = scene.colors.unwrap();
    assert!((c[0] - Vec4::new(1.0, 0.0, 0.2, 1.0)).abs().max_element() < 1e-6);
    assert_eq!(c[2], Vec4::ONE, "missing colours are white");
    let n = scene.normals.unwrap();
    assert_eq!(n[0], Vec3::ZERO, "missing normals are zero (estimate)");
    assert_eq!(n[2], Vec3::Z, "normals are renormalised");
}

#[test]
fn mixed_primitives_keep_the_triangles() {
    let mut b = Builder::default();
    let tri = b.positions(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
    let pts = b.positions(&[[9.0, 9.0, 9.0]]);
    let doc = single(json!([
        {"attributes": {"POSITION": pts}, "mode": 0},
        {"attributes": {"POSITION": tri}},
    ]));
    let scene = read(&b.gltf(doc), None).unwrap();
    assert_eq!(scene.len(), 3);
    assert_eq!(scene.triangles, vec![[0, 1, 2]]);
}

#[test]
fn indexed_points_and_lines_give_the_drawn_vertices_in_order() {
    let mut b = Builder::default();
    let pos = b.positions(&[
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [2.0, 0.0, 0.0],
        [3.0, 0.0, 0.0],
    ]);
    let idx = b.indices_u16(&[3, 1, 3]);
    let doc = single(json!([{"attributes": {"POSITION": pos}, "indices": idx, "mode": 1}]));
    let scene = read(&b.gltf(doc), None).unwrap();
    let xs: Vec<f64> = world(&scene).iter().map(|p| p.x).collect();
    assert_eq!(xs, vec![1.0, 3.0]);
}

fn valid_glb() -> Vec<u8> {
    let (origin, positions, normals, colors, ao) = written();
    let extras = json!({});
    gltf_out::write_glb(&PointAsset {
        origin,
        positions: &positions,
        normals: &normals,
        colors: &colors,
        ao: &ao,
        bent_normals: None,
        extras: &extras,
        up: crate::scene::UpAxis::Y,
        write: crate::io::WriteOptions::default(),
    })
    .unwrap()
}

#[test]
fn truncated_glb_is_an_error() {
    let bytes = valid_glb();
    for len in 0..bytes.len() {
        assert!(read(&bytes[..len], None).is_err(), "prefix of {len} bytes");
    }
    assert!(err(&bytes[..bytes.len() - 4], None).contains("truncated"));
}

/// xorshift64*, deterministic.
fn rng(seed: u64) -> impl FnMut() -> u64 {
    let mut s = seed | 1;
    move || {
        s ^= s >> 12;
        s ^= s << 25;
        s ^= s >> 27;
        s.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
}

#[test]
fn random_bytes_are_an_error() {
    let mut next = rng(7);
    for round in 0..500 {
        let len = (next() % 300) as usize;
        let mut bytes: Vec<u8> = (0..len).map(|_| next() as u8).collect();
        if round % 2 == 0 && bytes.len() >= 12 {
            bytes[..4].copy_from_slice(b"glTF");
            bytes[4..8].copy_from_slice(&2u32.to_le_bytes());
            bytes[8..12].copy_from_slice(&(len as u32).to_le_bytes());
        }
        assert!(read(&bytes, None).is_err());
    }
}

#[test]
fn mutated_files_never_panic() {
    let mut b = Builder::default();
    let pos = b.positions(&[
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [1.0, 1.0, 0.0],
    ]);
    let idx = b.indices_u16(&[0, 1, 2, 2, 1, 3]);
    let doc = single(json!([{"attributes": {"POSITION": pos}, "indices": idx}]));
    let gltf_json = b.gltf(doc.clone());
    let seeds = [valid_glb(), b.glb(doc), gltf_json];
    let mut next = rng(42);
    for seed in &seeds {
        for _ in 0..1500 {
            let mut bytes = seed.clone();
            for _ in 0..1 + next() % 4 {
                let at = (next() as usize) % bytes.len();
                match next() % 3 {
                    0 => bytes[at] ^= 1 << (next() % 8),
                    // Digits are where counts, offsets and indices live.
                    1 => bytes[at] = b"0123456789"[(next() % 10) as usize],
                    _ => bytes[at] = next() as u8,
                }
            }
            let _ = read(&bytes, None);
        }
    }
}

/// Replaces random numbers of the JSON with edge values (counts, offsets, strides, indices,
/// modes, component types), in .gltf and .glb form: every result is Ok or Err, none panics.
#[test]
fn json_number_mutations_never_panic() {
    fn numbers(v: &Value, path: String, out: &mut Vec<String>) {
        match v {
            Value::Number(_) => out.push(path),
            Value::Array(a) => {
                for (i, x) in a.iter().enumerate() {
                    numbers(x, format!("{path}/{i}"), out);
                }
            }
            Value::Object(o) => {
                for (k, x) in o {
                    numbers(x, format!("{path}/{k}"), out);
                }
            }
            _ => {}
        }
    }
    const EDGE: [i64; 16] = [
        0,
        1,
        2,
        3,
        4,
        5,
        6,
        7,
        12,
        255,
        5121,
        5125,
        65535,
        1 << 31,
        (1 << 32) - 1,
        -1,
    ];
    let mut b = Builder::default();
    let pos = b.positions(&[
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [1.0, 1.0, 0.0],
    ]);
    let idx = b.indices_u16(&[0, 1, 2, 2, 1, 3]);
    let nrm = b.floats(&[0.0, 0.0, 1.0].repeat(4), "VEC3");
    let sidx = b.view(&[1u8, 3]);
    let sval = b.view(&[1.0f32; 6].map(f32::to_le_bytes).concat());
    b.accessors[nrm]["sparse"] = json!({
        "count": 2,
        "indices": {"bufferView": sidx, "componentType": 5121},
        "values": {"bufferView": sval},
    });
    let doc = json!({
        "meshes": [{"primitives": [
            {"attributes": {"POSITION": pos, "NORMAL": nrm}, "indices": idx, "mode": 4},
            {"attributes": {"POSITION": pos}, "mode": 0},
        ]}],
        "nodes": [{"children": [1], "translation": [1.0, 2.0, 3.0]}, {"mesh": 0}],
        "scenes": [{"nodes": [0]}],
        "scene": 0,
    });
    let mut next = rng(99);
    for round in 0..3000 {
        let mut doc = b.json(doc.clone(), json!({"byteLength": b.bin.len()}));
        let mut nums = Vec::new();
        numbers(&doc, String::new(), &mut nums);
        for _ in 0..1 + next() % 3 {
            let at = &nums[(next() as usize) % nums.len()];
            if let Some(v) = doc.pointer_mut(at) {
                *v = json!(EDGE[(next() % 16) as usize]);
            }
        }
        let json_bytes = serde_json::to_vec(&doc).unwrap();
        let bytes = if round % 2 == 0 {
            glb_bytes(&json_bytes, &b.bin)
        } else {
            let uri = format!(
                "data:application/octet-stream;base64,{}",
                base64::engine::general_purpose::STANDARD.encode(&b.bin)
            );
            doc["buffers"][0]["uri"] = json!(uri);
            serde_json::to_vec(&doc).unwrap()
        };
        let _ = read(&bytes, None);
    }
}

#[test]
fn bad_ranges_and_indices_are_errors() {
    let base = |b: &mut Builder| b.positions(&[[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);

    // Index out of range.
    let mut b = Builder::default();
    let pos = base(&mut b);
    let idx = b.indices_u16(&[0, 1, 3]);
    let doc = single(json!([{"attributes": {"POSITION": pos}, "indices": idx}]));
    assert!(err(&b.glb(doc), None).contains("index 2"));

    // Accessor past the end of its view.
    let mut b = Builder::default();
    let pos = base(&mut b);
    b.accessors[pos]["count"] = json!(4);
    let doc = single(json!([{"attributes": {"POSITION": pos}, "mode": 0}]));
    assert!(err(&b.glb(doc), None).contains("do not fit"));

    // View past the end of its buffer (the buffer length claims less than the view needs).
    let mut b = Builder::default();
    let pos = base(&mut b);
    b.views[0]["byteOffset"] = json!(8);
    let doc = single(json!([{"attributes": {"POSITION": pos}, "mode": 0}]));
    assert!(err(&b.glb(doc), None).contains("outside buffer"));

    // Stride smaller than an element.
    let mut b = Builder::default();
    let pos = base(&mut b);
    b.views[0]["byteStride"] = json!(4);
    let doc = single(json!([{"attributes": {"POSITION": pos}, "mode": 0}]));
    assert!(err(&b.glb(doc), None).contains("byteStride"));

    // POSITION pointing at a missing accessor (gltf's own validation would index it).
    let b = Builder::default();
    let doc = single(json!([{"attributes": {"POSITION": 7}, "mode": 0}]));
    assert!(err(&b.gltf(doc), None).contains("accessor 7"));

    // Wrong component type for POSITION.
    let mut b = Builder::default();
    let pos = base(&mut b);
    b.accessors[pos]["componentType"] = json!(5123);
    let doc = single(json!([{"attributes": {"POSITION": pos}, "mode": 0}]));
    assert!(err(&b.glb(doc), None).contains("not supported"));

    // A node cycle.
    let mut b = Builder::default();
    let pos = base(&mut b);
    let doc = json!({
        "meshes": [{"primitives": [{"attributes": {"POSITION": pos}, "mode": 0}]}],
        "nodes": [{"children": [1]}, {"children": [0], "mesh": 0}],
        "scenes": [{"nodes": [0]}],
    });
    assert!(err(&b.glb(doc), None).contains("not a tree"));

    // A required extension this reader cannot decode.
    let mut b = Builder::default();
    let pos = base(&mut b);
    let mut doc = single(json!([{"attributes": {"POSITION": pos}, "mode": 0}]));
    doc["extensionsUsed"] = json!(["KHR_draco_mesh_compression"]);
    doc["extensionsRequired"] = json!(["KHR_draco_mesh_compression"]);
    assert!(err(&b.glb(doc), None).contains("extensionsRequired"));
}

#[test]
fn missing_position_bounds_are_tolerated() {
    let mut b = Builder::default();
    let pos = b.positions(&[[1.0, 2.0, 3.0]]);
    b.accessors[pos].as_object_mut().unwrap().remove("min");
    b.accessors[pos].as_object_mut().unwrap().remove("max");
    let doc = single(json!([{"attributes": {"POSITION": pos}, "mode": 0}]));
    assert_eq!(read(&b.gltf(doc), None).unwrap().len(), 1);
}

/// A `.gltf` whose one buffer is the file `uri`.
fn external(uri: &str) -> (Vec<u8>, Vec<u8>) {
    let mut b = Builder::default();
    let pos = b.positions(&[[0.0; 3], [1.0, 0.0, 0.0]]);
    let doc = b.json(
        single(json!([{"attributes": {"POSITION": pos}, "mode": 0}])),
        json!({"byteLength": b.bin.len(), "uri": uri}),
    );
    (serde_json::to_vec(&doc).unwrap(), b.bin.clone())
}

#[test]
fn external_buffers_resolve_inside_base_dir_only() {
    let dir = tempfile::tempdir().unwrap();
    let inner = dir.path().join("model");
    std::fs::create_dir(&inner).unwrap();

    let (doc, bin) = external("data%20file.bin");
    std::fs::write(inner.join("data file.bin"), &bin).unwrap();
    assert_eq!(read(&doc, Some(&inner)).unwrap().len(), 2);
    assert!(err(&doc, None).contains("external file"));

    std::fs::write(dir.path().join("secret.bin"), &bin).unwrap();
    for uri in [
        "../secret.bin",
        "sub/../../secret.bin",
        "%2E%2E/secret.bin",
        "..\\secret.bin",
    ] {
        let (doc, _) = external(uri);
        assert!(err(&doc, Some(&inner)).contains("leave"), "{uri}");
    }
    let abs = dir.path().join("secret.bin").display().to_string();
    for uri in [
        abs.as_str(),
        "/etc/passwd",
        "file:///etc/passwd",
        "C:/x.bin",
        "http://x/y.bin",
    ] {
        let (doc, _) = external(uri);
        assert!(err(&doc, Some(&inner)).contains("refusing"), "{uri}");
    }
    let (doc, _) = external("missing.bin");
    assert!(err(&doc, Some(&inner)).contains("missing.bin"));
}

/// Symlinks are followed before the inside-the-folder check: one out of the folder (to a
/// file, or a linked sub-folder) is refused, one whose target stays inside is read.
#[cfg(unix)]
#[test]
fn external_buffers_through_symlinks_must_stay_inside() {
    use std::os::unix::fs::symlink;
    let dir = tempfile::tempdir().unwrap();
    let inner = dir.path().join("model");
    let outside = dir.path().join("outside");
    std::fs::create_dir(&inner).unwrap();
    std::fs::create_dir(&outside).unwrap();
    let (doc, bin) = external("link.bin");
    std::fs::write(outside.join("secret.bin"), &bin).unwrap();

    symlink(outside.join("secret.bin"), inner.join("link.bin")).unwrap();
    let e = err(&doc, Some(&inner));
    assert!(e.contains("outside the glTF's folder"), "{e}");
    symlink(&outside, inner.join("sub")).unwrap();
    let (doc_sub, _) = external("sub/secret.bin");
    let e = err(&doc_sub, Some(&inner));
    assert!(e.contains("outside the glTF's folder"), "{e}");
    // Relative links resolve the same way.
    std::fs::remove_file(inner.join("link.bin")).unwrap();
    symlink("../outside/secret.bin", inner.join("link.bin")).unwrap();
    assert!(err(&doc, Some(&inner)).contains("outside the glTF's folder"));

    // Inside: allowed, also when the base folder itself is reached through a symlink.
    std::fs::remove_file(inner.join("link.bin")).unwrap();
    std::fs::create_dir(inner.join("data")).unwrap();
    std::fs::write(inner.join("data/real.bin"), &bin).unwrap();
    symlink("data/real.bin", inner.join("link.bin")).unwrap();
    assert_eq!(read(&doc, Some(&inner)).unwrap().len(), 2);
    symlink(&inner, dir.path().join("model-link")).unwrap();
    assert_eq!(
        read(&doc, Some(&dir.path().join("model-link")))
            .unwrap()
            .len(),
        2
    );

    // A folder is not a buffer.
    let (doc_dir, _) = external("data");
    assert!(err(&doc_dir, Some(&inner)).contains("regular file"));
}

#[test]
fn glb_without_bin_chunk_for_bin_buffer_is_an_error() {
    let mut b = Builder::default();
    let pos = b.positions(&[[0.0; 3]]);
    let doc = b.json(
        single(json!([{"attributes": {"POSITION": pos}, "mode": 0}])),
        json!({"byteLength": b.bin.len()}),
    );
    let json_bytes = serde_json::to_vec(&doc).unwrap();
    let mut bytes = glb_bytes(&json_bytes, &[]);
    // Drop the (empty) BIN chunk.
    bytes.truncate(bytes.len() - 8);
    let len = bytes.len() as u32;
    bytes[8..12].copy_from_slice(&len.to_le_bytes());
    assert!(err(&bytes, None).contains("BIN"));
}
