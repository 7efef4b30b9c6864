//! From the scene graph to one scene: the mesh instances of the chosen scene with their world
//! matrices, each primitive's mode into triangles (winding kept under mirroring transforms) or
//! the points it draws, in world space, and the rule that merges the primitives.

use glam::{DMat3, DMat4, DVec3, Vec3, Vec4};
use gltf::mesh::Mode;

use super::accessors::{read_attributes, Attributes};
use super::{bad, RawRoot};
use crate::io::IoError;
use crate::scene::Scene;

// ---------------------------------------------------------------------------------------------
// Scene graph

/// Every mesh instance of the chosen scene with its world matrix.
pub(super) fn collect_instances<'a>(
    document: &'a gltf::Document,
    raw: &RawRoot,
) -> Result<Vec<(gltf::Mesh<'a>, DMat4)>, IoError> {
    let node_count = document.nodes().len();
    let roots: Vec<gltf::Node<'a>> = match document
        .default_scene()
        .or_else(|| document.scenes().next())
    {
        Some(scene) => scene.nodes().collect(),
        None => {
            let mut is_child = vec![false; node_count];
            for node in document.nodes() {
                for child in node.children() {
                    is_child[child.index()] = true;
                }
            }
            document.nodes().filter(|n| !is_child[n.index()]).collect()
        }
    };
    let local = |node: &gltf::Node<'_>| -> DMat4 {
        match raw.nodes.get(node.index()) {
            Some(r) if raw.nodes.len() == node_count => r.local_matrix(),
            _ => glam::Mat4::from_cols_array_2d(&node.transform().matrix()).as_dmat4(),
        }
    };
    // Iterative depth-first walk: no recursion to overflow, and a node reached twice (a cycle,
    // or a node with two parents, both invalid glTF) is an error rather than a loop.
    let mut seen = vec![false; node_count];
    let mut stack: Vec<(gltf::Node<'a>, DMat4)> = roots
        .into_iter()
        .rev()
        .map(|n| (n, DMat4::IDENTITY))
        .collect();
    let mut out = Vec::new();
    while let Some((node, parent)) = stack.pop() {
        let i = node.index();
        if seen[i] {
            return Err(bad(format!(
                "the node hierarchy is not a tree (node {i} is reached twice)"
            )));
        }
        seen[i] = true;
        let world = parent * local(&node);
        if let Some(mesh) = node.mesh() {
            out.push((mesh, world));
        }
        let children: Vec<_> = node.children().collect();
        for child in children.into_iter().rev() {
            stack.push((child, world));
        }
    }
    Ok(out)
}
// ---------------------------------------------------------------------------------------------
// Primitives

/// One primitive in world space. `triangles` is `None` for a point (or line) primitive.
pub(super) struct Prim {
    world: Vec<DVec3>,
    normals: Option<Vec<Vec3>>,
    colors: Option<Vec<Vec4>>,
    triangles: Option<Vec<[u32; 3]>>,
    /// For point primitives: the vertices it draws (sorted, unique); `None` = all.
    drawn: Option<Vec<u32>>,
}

pub(super) fn read_primitive(
    primitive: &gltf::Primitive<'_>,
    label: &str,
    matrix: &DMat4,
    buffers: &[Vec<u8>],
    input_len: usize,
) -> Result<Prim, IoError> {
    let Attributes {
        positions,
        normals,
        colors,
        indices,
    } = read_attributes(primitive, label, buffers, input_len)?;
    let count = positions.len();
    let world: Vec<DVec3> = positions
        .iter()
        .map(|p| matrix.transform_point3(Vec3::from_array(*p).as_dvec3()))
        .collect();

    let normals = normals.map(|ns| {
        let m3 = DMat3::from_mat4(*matrix);
        let det = m3.determinant();
        let normal_matrix = if det.is_finite() && det.abs() > 1e-300 {
            m3.inverse().transpose()
        } else {
            DMat3::ZERO
        };
        ns.iter()
            .map(|n| {
                let v = normal_matrix * Vec3::from_array(*n).as_dvec3();
                let len = v.length();
                if len.is_finite() && len > 1e-300 {
                    (v / len).as_vec3()
                } else {
                    Vec3::ZERO
                }
            })
            .collect()
    });

    // The draw sequence: the indices, or 0..count.
    let seq = |k: usize| -> u32 {
        match &indices {
            Some(is) => is[k],
            None => k as u32,
        }
    };
    let seq_len = indices.as_ref().map_or(count, Vec::len);

    let mut triangles: Option<Vec<[u32; 3]>> = None;
    let mut drawn = None;
    match primitive.mode() {
        Mode::Triangles => {
            triangles = Some(
                (0..seq_len / 3)
                    .map(|t| [seq(3 * t), seq(3 * t + 1), seq(3 * t + 2)])
                    .collect(),
            );
        }
        Mode::TriangleStrip => {
            // glTF: p_i = {v_i, v_(i+1+i%2), v_(i+2-i%2)}.
            triangles = Some(
                (0..seq_len.saturating_sub(2))
                    .map(|i| [seq(i), seq(i + 1 + i % 2), seq(i + 2 - i % 2)])
                    .filter(non_degenerate)
                    .collect(),
            );
        }
        Mode::TriangleFan => {
            // glTF: p_i = {v_(i+1), v_(i+2), v_0}.
            triangles = Some(
                (0..seq_len.saturating_sub(2))
                    .map(|i| [seq(i + 1), seq(i + 2), seq(0)])
                    .filter(non_degenerate)
                    .collect(),
            );
        }
        Mode::Points | Mode::Lines | Mode::LineLoop | Mode::LineStrip => {
            if let Some(is) = &indices {
                let mut used = vec![false; count];
                for &v in is {
                    used[v as usize] = true;
                }
                drawn = Some((0..count as u32).filter(|&v| used[v as usize]).collect());
            }
        }
    }
    // A mirroring transform reverses the winding (glTF: the front face flips when the
    // determinant is negative); swap two corners so the winding keeps meaning "front".
    if DMat3::from_mat4(*matrix).determinant() < 0.0 {
        if let Some(tris) = &mut triangles {
            for t in tris.iter_mut() {
                t.swap(1, 2);
            }
        }
    }
    Ok(Prim {
        world,
        normals,
        colors,
        triangles,
        drawn,
    })
}

fn non_degenerate(t: &[u32; 3]) -> bool {
    t[0] != t[1] && t[1] != t[2] && t[0] != t[2]
}
// ---------------------------------------------------------------------------------------------
// Merge

pub(super) fn merge(prims: Vec<Prim>) -> Result<Scene, IoError> {
    let is_mesh = prims
        .iter()
        .any(|p| p.triangles.as_ref().is_some_and(|t| !t.is_empty()));
    let kept: Vec<Prim> = if is_mesh {
        let before = prims.len();
        let kept: Vec<Prim> = prims
            .into_iter()
            .filter(|p| p.triangles.is_some())
            .collect();
        if kept.len() < before {
            tracing::warn!(
                dropped = before - kept.len(),
                "glTF mixes triangle and point/line primitives; the point/line primitives are ignored"
            );
        }
        kept
    } else {
        prims
    };
    let any_normals = kept.iter().any(|p| p.normals.is_some());
    let any_colors = kept.iter().any(|p| p.colors.is_some());
    let mut world = Vec::new();
    let mut normals = any_normals.then(Vec::new);
    let mut colors = any_colors.then(Vec::new);
    let mut triangles: Vec<[u64; 3]> = Vec::new();
    for p in kept {
        let base = world.len() as u64;
        let all: Vec<u32>;
        let order: &[u32] = match &p.drawn {
            Some(drawn) if !is_mesh => drawn,
            _ => {
                all = (0..p.world.len() as u32).collect();
                &all
            }
        };
        for &v in order {
            let i = v as usize;
            world.push(p.world[i]);
            if let Some(out) = &mut normals {
                out.push(p.normals.as_ref().map_or(Vec3::ZERO, |ns| ns[i]));
            }
            if let Some(out) = &mut colors {
                out.push(p.colors.as_ref().map_or(Vec4::ONE, |cs| cs[i]));
            }
        }
        if is_mesh {
            if let Some(tris) = &p.triangles {
                triangles.extend(
                    tris.iter()
                        .map(|t| [base + t[0] as u64, base + t[1] as u64, base + t[2] as u64]),
                );
            }
        }
    }
    Ok(Scene::from_world(world, normals, colors, triangles)?)
}
