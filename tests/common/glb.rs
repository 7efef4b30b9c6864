//! Reads back what aobake wrote: the attributes of the single POINTS primitive.
#![allow(dead_code)]

use std::path::Path;

use gltf::mesh::Semantic;

/// Attributes of a baked asset, in file order.
#[derive(Debug, Clone, PartialEq)]
pub struct BakedPoints {
    pub translation: [f32; 3],
    pub positions: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub colors: Vec<[f32; 4]>,
    pub ao: Vec<f32>,
    pub extras: serde_json::Value,
}

fn floats(doc: &gltf::Document, blob: &[u8], accessor: &gltf::Accessor) -> Vec<f32> {
    let view = accessor.view().expect("accessor without a view");
    let start = view.offset() + accessor.offset();
    let n = accessor.count() * accessor.dimensions().multiplicity();
    let _ = doc;
    blob[start..start + 4 * n]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

pub fn read(path: &Path) -> BakedPoints {
    read_bytes(&std::fs::read(path).unwrap())
}

pub fn read_bytes(bytes: &[u8]) -> BakedPoints {
    let g = gltf::Gltf::from_slice(bytes).unwrap();
    let blob = g.blob.clone().expect("GLB without BIN chunk");
    let doc = &g.document;
    let node = doc.nodes().next().unwrap();
    let (translation, _, _) = node.transform().decomposed();
    let mesh = doc.meshes().next().unwrap();
    let prim = mesh.primitives().next().unwrap();
    assert_eq!(prim.mode(), gltf::mesh::Mode::Points);
    let mut out = BakedPoints {
        translation,
        positions: vec![],
        normals: vec![],
        colors: vec![],
        ao: vec![],
        extras: mesh
            .extras()
            .as_ref()
            .map(|r| serde_json::from_str(r.get()).unwrap())
            .unwrap_or(serde_json::Value::Null),
    };
    for (semantic, accessor) in prim.attributes() {
        let v = floats(doc, &blob, &accessor);
        match semantic {
            Semantic::Positions => {
                out.positions = v.chunks(3).map(|c| [c[0], c[1], c[2]]).collect()
            }
            Semantic::Normals => out.normals = v.chunks(3).map(|c| [c[0], c[1], c[2]]).collect(),
            Semantic::Colors(0) => {
                out.colors = v.chunks(4).map(|c| [c[0], c[1], c[2], c[3]]).collect()
            }
            Semantic::Extras(ref name) if name == "AO" => out.ao = v,
            _ => {}
        }
    }
    out
}
