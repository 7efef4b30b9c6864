//! The closed-form scenes of SPEC section 2, generated as meshes with sampled points, for tests
//! and for `aobake bench accuracy`.

use glam::{DVec3, Vec3};

use crate::geometry::sampling::{sample_mesh, SamplingError};
use crate::scene::Scene;

/// AO on an infinite floor at distance `d` from an infinite wall, cut-off `r` (may be inf).
pub fn floor_wall_ao(d: f64, r: f64) -> f64 {
    let a = (d / r).clamp(0.0, 1.0);
    1.0 - (a.acos() - a * (1.0 - a * a).sqrt()) / std::f64::consts::PI
}

/// AO on the inside of a sphere of radius `big_r`, cut-off `r`.
pub fn sphere_inside_ao(r: f64, big_r: f64) -> f64 {
    let c = (r / (2.0 * big_r)).min(1.0);
    1.0 - c * c
}

/// A scene with its exact AO: triangles, points sampled on them (with face normals), and the
/// truth for the points where the closed form holds (None near the finite mesh's borders).
#[derive(Debug, Clone)]
pub struct ClosedFormScene {
    pub name: String,
    pub radius: f32,
    pub vertices: Vec<Vec3>,
    pub triangles: Vec<[u32; 3]>,
    pub points: Vec<Vec3>,
    pub normals: Vec<Vec3>,
    pub truth: Vec<Option<f32>>,
}

impl ClosedFormScene {
    fn new(name: String, radius: f32, sampled: Sampled, truth: Vec<Option<f32>>) -> Self {
        let (vertices, triangles, points, normals) = sampled;
        ClosedFormScene {
            name,
            radius,
            vertices,
            triangles,
            points,
            normals,
            truth,
        }
    }

    /// Indices of the points with a known truth.
    pub fn evaluated(&self) -> Vec<usize> {
        (0..self.points.len())
            .filter(|&i| self.truth[i].is_some())
            .collect()
    }
}

/// Vertices, triangles, sampled points and their normals.
type Sampled = (Vec<Vec3>, Vec<[u32; 3]>, Vec<Vec3>, Vec<Vec3>);

fn sampled(
    vertices: Vec<DVec3>,
    triangles: Vec<[u32; 3]>,
    points: usize,
    seed: u64,
) -> Result<Sampled, SamplingError> {
    let scene = Scene::from_world(
        vertices,
        None,
        None,
        triangles.iter().map(|t| t.map(u64::from)).collect(),
    )
    .map_err(|_| SamplingError::NoTriangles)?;
    let s = sample_mesh(&scene, points, seed)?;
    // Back to world coordinates (the scenes are built around the origin, so f32 is exact
    // enough): the closed forms are written in them.
    let o = scene.origin.as_vec3();
    let verts = scene.positions.iter().map(|p| *p + o).collect();
    let pts = s.positions.iter().map(|p| *p + o).collect();
    Ok((verts, triangles, pts, s.normals))
}

/// A floor (y = 0, x < 0) meeting a wall (x = 0, y > 0), each `3 r` deep and `6 r` wide, both
/// facing into the corner. Every point at distance d from the other plane has the floor-wall
/// closed form; points within r of the finite borders have no truth.
pub fn floor_and_wall(r: f32, points: usize, seed: u64) -> Result<ClosedFormScene, SamplingError> {
    let l = 3.0 * r as f64;
    let v = vec![
        // floor, normal +Y
        DVec3::new(-l, 0.0, -l),
        DVec3::new(-l, 0.0, l),
        DVec3::new(0.0, 0.0, l),
        DVec3::new(0.0, 0.0, -l),
        // wall, normal -X
        DVec3::new(0.0, 0.0, -l),
        DVec3::new(0.0, 0.0, l),
        DVec3::new(0.0, l, l),
        DVec3::new(0.0, l, -l),
    ];
    let t = vec![[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]];
    let (vertices, triangles, pts, normals) = sampled(v, t, points, seed)?;
    let limit = (l - r as f64) as f32;
    let truth = pts
        .iter()
        .map(|p: &Vec3| {
            let d = if p.y.abs() < 1e-6 { -p.x } else { p.y };
            let inside = p.z.abs() < limit && d < limit;
            inside.then(|| floor_wall_ao(d.max(0.0) as f64, r as f64) as f32)
        })
        .collect();
    Ok(ClosedFormScene::new(
        format!("floor and wall, r = {r}"),
        r,
        (vertices, triangles, pts, normals),
        truth,
    ))
}

/// A UV sphere of radius `big_r` (`rings` x 2 `rings` quads), facing in or out.
fn uv_sphere(big_r: f64, rings: u32, inward: bool) -> (Vec<DVec3>, Vec<[u32; 3]>) {
    let seg = 2 * rings;
    let mut v = Vec::new();
    for i in 0..=rings {
        let th = std::f64::consts::PI * i as f64 / rings as f64;
        for j in 0..seg {
            let ph = std::f64::consts::TAU * j as f64 / seg as f64;
            v.push(DVec3::new(th.sin() * ph.cos(), th.cos(), th.sin() * ph.sin()) * big_r);
        }
    }
    let mut t = Vec::new();
    for i in 0..rings {
        for j in 0..seg {
            let a = i * seg + j;
            let b = i * seg + (j + 1) % seg;
            let c = a + seg;
            let d = b + seg;
            // Outward winding is (a, b, d), (a, d, c) for this parametrisation.
            let (t1, t2) = ([a, b, d], [a, d, c]);
            for tri in [t1, t2] {
                let tri = if inward {
                    [tri[0], tri[2], tri[1]]
                } else {
                    tri
                };
                t.push(tri);
            }
        }
    }
    (v, t)
}

/// Points on the inside of a sphere of radius 1, normals toward the centre, cut-off `r`.
pub fn sphere_inside(r: f32, points: usize, seed: u64) -> Result<ClosedFormScene, SamplingError> {
    let (v, t) = uv_sphere(1.0, 64, true);
    let (vertices, triangles, pts, normals) = sampled(v, t, points, seed)?;
    let truth = vec![Some(sphere_inside_ao(r as f64, 1.0) as f32); pts.len()];
    Ok(ClosedFormScene::new(
        format!("inside a sphere, r/2R = {}", r / 2.0),
        r,
        (vertices, triangles, pts, normals),
        truth,
    ))
}

/// Points on the outside of a sphere (AO = 1 for any r).
pub fn sphere_outside(r: f32, points: usize, seed: u64) -> Result<ClosedFormScene, SamplingError> {
    let (v, t) = uv_sphere(1.0, 64, false);
    let (vertices, triangles, pts, normals) = sampled(v, t, points, seed)?;
    let truth = vec![Some(1.0); pts.len()];
    Ok(ClosedFormScene::new(
        format!("outside a sphere, r = {r}"),
        r,
        (vertices, triangles, pts, normals),
        truth,
    ))
}

/// Points on the outside of a unit cube (AO = 1 for any r): a convex body with sharp edges,
/// where an estimator must not let one face shade the next.
pub fn cube_outside(r: f32, points: usize, seed: u64) -> Result<ClosedFormScene, SamplingError> {
    let corner = |i: u32| DVec3::new((i & 1) as f64, ((i >> 1) & 1) as f64, (i >> 2) as f64);
    // Each face's corners counter-clockwise seen from outside.
    let quads: [[u32; 4]; 6] = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ];
    let t = quads
        .iter()
        .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
        .collect();
    let (vertices, triangles, pts, normals) =
        sampled((0..8).map(corner).collect(), t, points, seed)?;
    let truth = vec![Some(1.0); pts.len()];
    Ok(ClosedFormScene::new(
        format!("outside a cube, r = {r}"),
        r,
        (vertices, triangles, pts, normals),
        truth,
    ))
}

/// A square plane (AO = 1 everywhere).
pub fn plane(r: f32, points: usize, seed: u64) -> Result<ClosedFormScene, SamplingError> {
    let l = 3.0 * r as f64;
    let v = vec![
        DVec3::new(-l, 0.0, -l),
        DVec3::new(-l, 0.0, l),
        DVec3::new(l, 0.0, l),
        DVec3::new(l, 0.0, -l),
    ];
    let (vertices, triangles, pts, normals) = sampled(v, vec![[0, 1, 2], [0, 2, 3]], points, seed)?;
    let truth = vec![Some(1.0); pts.len()];
    Ok(ClosedFormScene::new(
        format!("plane, r = {r}"),
        r,
        (vertices, triangles, pts, normals),
        truth,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closed_forms_at_their_limits() {
        assert!((floor_wall_ao(0.0, 1.0) - 0.5).abs() < 1e-12);
        assert!((floor_wall_ao(3.0, f64::INFINITY) - 0.5).abs() < 1e-12);
        assert!((floor_wall_ao(2.0, 1.0) - 1.0).abs() < 1e-12);
        assert!((sphere_inside_ao(2.0, 1.0)).abs() < 1e-12);
    }

    #[test]
    fn normals_face_the_way_the_closed_forms_assume() {
        let s = floor_and_wall(1.0, 2000, 1).unwrap();
        for (p, n) in s.points.iter().zip(&s.normals) {
            if p.y.abs() < 1e-6 {
                assert!(n.y > 0.99, "{p} {n}");
            } else {
                assert!(n.x < -0.99, "{p} {n}");
            }
        }
        let s = sphere_inside(1.0, 500, 1).unwrap();
        assert!(s
            .points
            .iter()
            .zip(&s.normals)
            .all(|(p, n)| p.dot(*n) < 0.0));
        let s = sphere_outside(1.0, 500, 1).unwrap();
        assert!(s
            .points
            .iter()
            .zip(&s.normals)
            .all(|(p, n)| p.dot(*n) > 0.0));
    }
}
