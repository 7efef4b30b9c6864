//! Uniform sampling of a triangle mesh by area.
//!
//! Samples are drawn in fixed chunks, each from its own ChaCha stream keyed by (seed, chunk),
//! so the result depends only on the seed and the mesh, never on the number of threads.

use glam::{DVec3, Vec3, Vec4};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::scene::Scene;

/// Samples per RNG stream.
const CHUNK: usize = 4096;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SamplingError {
    #[error("the mesh has no triangles to sample")]
    NoTriangles,
    #[error("every triangle of the mesh has zero area")]
    ZeroArea,
    #[error("--points must be at least 1")]
    NoPoints,
    #[error("--points {0} is more than the {MAX_SAMPLES} points a bake can index")]
    TooManyPoints(usize),
}

/// Most points a mesh is sampled to, [`super::MAX_POINTS`] (a CLI request for 10^12 points ran
/// out of memory before this bound).
pub const MAX_SAMPLES: usize = super::MAX_POINTS;

/// Points sampled from a mesh, with interpolated attributes.
#[derive(Debug, Clone, PartialEq)]
pub struct Samples {
    pub positions: Vec<Vec3>,
    /// Interpolated vertex normals when the mesh has them (non-zero), else face normals;
    /// oriented by the triangle winding.
    pub normals: Vec<Vec3>,
    pub colors: Option<Vec<Vec4>>,
    /// Triangle each sample lies on.
    pub triangle: Vec<u32>,
}

/// Draws `count` points uniformly by area over the mesh's triangles.
pub fn sample_mesh(scene: &Scene, count: usize, seed: u64) -> Result<Samples, SamplingError> {
    if scene.triangles.is_empty() {
        return Err(SamplingError::NoTriangles);
    }
    if count == 0 {
        return Err(SamplingError::NoPoints);
    }
    if count > MAX_SAMPLES {
        return Err(SamplingError::TooManyPoints(count));
    }
    let p = &scene.positions;
    // Cumulative areas in f64: a mesh of millions of small triangles would lose the tail of
    // its distribution in f32.
    let mut cdf = Vec::with_capacity(scene.triangles.len());
    let mut total = 0.0f64;
    for t in &scene.triangles {
        let [a, b, c] = t.map(|i| p[i as usize].as_dvec3());
        total += 0.5 * (b - a).cross(c - a).length();
        cdf.push(total);
    }
    if !(total > 0.0 && total.is_finite()) {
        return Err(SamplingError::ZeroArea);
    }
    // Each chunk of CHUNK samples (its own random stream, so the result does not depend on
    // the threads) is written straight into its place in the output: no per-chunk lists of
    // 44 bytes a sample beside it.
    let mut out = Samples {
        positions: vec![Vec3::ZERO; count],
        normals: vec![Vec3::ZERO; count],
        colors: scene.colors.as_ref().map(|_| vec![Vec4::ZERO; count]),
        triangle: vec![0; count],
    };
    let mut colors = out.colors.as_mut().map(|c| c.chunks_mut(CHUNK));
    let chunks: Vec<_> = out
        .positions
        .chunks_mut(CHUNK)
        .zip(out.normals.chunks_mut(CHUNK))
        .zip(out.triangle.chunks_mut(CHUNK))
        .map(|((pos, nrm), tri)| (pos, nrm, colors.as_mut().and_then(Iterator::next), tri))
        .collect();
    chunks
        .into_par_iter()
        .enumerate()
        .for_each(|(chunk, (pos, nrm, mut col, tri))| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(chunk as u64);
            for i in 0..pos.len() {
                let target = rng.random::<f64>() * total;
                // First triangle whose cumulative area exceeds the target: zero-area
                // triangles are never chosen.
                let t = cdf.partition_point(|&c| c <= target).min(cdf.len() - 1);
                let (u, v): (f64, f64) = (rng.random(), rng.random());
                let (p, n, c, t) = sample_triangle(scene, t, u, v);
                (pos[i], nrm[i], tri[i]) = (p, n, t);
                if let Some(col) = col.as_deref_mut() {
                    col[i] = c;
                }
            }
        });
    Ok(out)
}

/// A point on triangle `t` from two uniform numbers (the square-root warp keeps it uniform).
fn sample_triangle(scene: &Scene, t: usize, u: f64, v: f64) -> (Vec3, Vec3, Vec4, u32) {
    let [ia, ib, ic] = scene.triangles[t].map(|i| i as usize);
    let su = u.sqrt();
    let (wa, wb, wc) = (1.0 - su, su * (1.0 - v), su * v);
    let p = &scene.positions;
    let [a, b, c]: [DVec3; 3] = [ia, ib, ic].map(|i| p[i].as_dvec3());
    let pos = (a * wa + b * wb + c * wc).as_vec3();
    let face = (b - a).cross(c - a).normalize_or_zero().as_vec3();
    let normal = scene
        .normals
        .as_ref()
        .map(|ns| {
            (ns[ia] * wa as f32 + ns[ib] * wb as f32 + ns[ic] * wc as f32).normalize_or_zero()
        })
        .filter(|n| *n != Vec3::ZERO)
        .unwrap_or(face);
    let color = scene.colors.as_ref().map_or(Vec4::ONE, |cs| {
        cs[ia] * wa as f32 + cs[ib] * wb as f32 + cs[ic] * wc as f32
    });
    (pos, normal, color, t as u32)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_triangles(big: f64) -> Scene {
        // A unit square (two triangles of area 1/2) and a triangle of area big/2 far away.
        let world = vec![
            DVec3::new(0.0, 0.0, 0.0),
            DVec3::new(1.0, 0.0, 0.0),
            DVec3::new(1.0, 1.0, 0.0),
            DVec3::new(0.0, 1.0, 0.0),
            DVec3::new(10.0, 0.0, 0.0),
            DVec3::new(10.0 + big, 0.0, 0.0),
            DVec3::new(10.0, big, 0.0),
        ];
        Scene::from_world(world, None, None, vec![[0, 1, 2], [0, 2, 3], [4, 5, 6]]).unwrap()
    }

    #[test]
    fn samples_land_on_triangles_in_proportion_to_area() {
        let scene = two_triangles(2.0f64.sqrt()); // areas 0.5, 0.5, 1.0
        let s = sample_mesh(&scene, 40_000, 1).unwrap();
        let mut counts = [0usize; 3];
        for t in &s.triangle {
            counts[*t as usize] += 1;
        }
        let frac = counts.map(|c| c as f64 / 40_000.0);
        for (f, want) in frac.iter().zip([0.25, 0.25, 0.5]) {
            // Binomial sd at n = 40k is about 0.0025: 4 sd.
            assert!((f - want).abs() < 0.01, "{frac:?}");
        }
        // Uniform within a triangle: the mean of samples on triangle 2 is its centroid.
        let on2: Vec<Vec3> = s
            .positions
            .iter()
            .zip(&s.triangle)
            .filter(|(_, t)| **t == 2)
            .map(|(p, _)| *p)
            .collect();
        let mean = on2.iter().copied().sum::<Vec3>() / on2.len() as f32;
        let [a, b, c] = scene.triangles[2].map(|i| scene.positions[i as usize]);
        assert!((mean - (a + b + c) / 3.0).length() < 0.01, "{mean}");
        assert!(s.normals.iter().all(|n| (n.z - 1.0).abs() < 1e-6));
    }

    #[test]
    fn same_seed_same_points_whatever_the_thread_count() {
        let scene = two_triangles(1.0);
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let two = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let a = one.install(|| sample_mesh(&scene, 10_000, 42).unwrap());
        let b = two.install(|| sample_mesh(&scene, 10_000, 42).unwrap());
        assert_eq!(a, b);
        assert_ne!(a, sample_mesh(&scene, 10_000, 43).unwrap());
    }

    #[test]
    fn degenerate_meshes_are_errors() {
        let flat = Scene::from_world(vec![DVec3::ZERO; 3], None, None, vec![[0, 1, 2]]).unwrap();
        assert_eq!(sample_mesh(&flat, 10, 0), Err(SamplingError::ZeroArea));
        let pts = Scene::from_world(vec![DVec3::ZERO], None, None, vec![]).unwrap();
        assert_eq!(sample_mesh(&pts, 10, 0), Err(SamplingError::NoTriangles));
    }
}
