//! PCA normals: the smallest eigenvector of the covariance of each point's k nearest
//! neighbours, accumulated in f64 about the neighbourhood mean.

use glam::{DVec3, Vec3};
use rayon::prelude::*;

use crate::geometry::eigen::{smallest_eigenvector, Sym3};
use crate::index::Grid;

/// Unoriented normals and the k-nearest lists they came from, both in the grid's cell order.
#[derive(Debug, Clone)]
pub struct PcaNormals {
    /// Unit normals, cell order.
    pub normals: Vec<Vec3>,
    /// `k` neighbour slots per point (cell-order indices, nearest first, the point itself
    /// excluded); unused slots hold `u32::MAX`.
    pub neighbours: Vec<u32>,
    pub k: usize,
}

/// PCA normal of every point of `grid`, from its `k` nearest neighbours (itself included).
///
/// Fallbacks, so no neighbourhood gives a NaN: fewer than three distinct points or a collinear
/// set give a unit vector orthogonal to the line; coincident points give +Z (see
/// [`smallest_eigenvector`]).
pub fn pca_normals(grid: &Grid, k: usize) -> PcaNormals {
    let pts = grid.sorted_positions();
    let k = k.max(2);
    let slots = k - 1;
    let mut neighbours = vec![u32::MAX; pts.len() * slots];
    let mut normals = vec![Vec3::Z; pts.len()];
    neighbours
        .par_chunks_mut(slots)
        .zip(normals.par_iter_mut())
        .enumerate()
        .for_each_init(Vec::new, |knn, (j, (slot, normal))| {
            let p = pts[j];
            grid.knn(p, k, -1.0, knn);
            let mut mean = DVec3::ZERO;
            for &(_, q) in knn.iter() {
                mean += (pts[q as usize] - p).as_dvec3();
            }
            mean /= knn.len().max(1) as f64;
            let mut cov = Sym3::default();
            for &(_, q) in knn.iter() {
                cov.add_outer((pts[q as usize] - p).as_dvec3() - mean);
            }
            *normal = smallest_eigenvector(&cov).0.as_vec3().normalize_or(Vec3::Z);
            let mut s = 0;
            for &(_, q) in knn.iter() {
                if q as usize != j && s < slots {
                    slot[s] = q;
                    s += 1;
                }
            }
        });
    PcaNormals {
        normals,
        neighbours,
        k: slots,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_normals_are_radial() {
        // Fibonacci sphere.
        let n = 2000;
        let pts: Vec<Vec3> = (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
                let r = (1.0 - z * z).sqrt();
                let phi = i as f32 * 2.399_963;
                Vec3::new(r * phi.cos(), r * phi.sin(), z) * 5.0
            })
            .collect();
        let grid = Grid::build(&pts, 0.5).unwrap();
        let pca = pca_normals(&grid, 12);
        for (j, nrm) in pca.normals.iter().enumerate() {
            let radial = grid.sorted_positions()[j].normalize();
            assert!(nrm.dot(radial).abs() > 0.99, "{j}: {nrm} vs {radial}");
        }
    }

    #[test]
    fn degenerate_neighbourhoods_are_finite() {
        for pts in [
            vec![Vec3::ONE],
            vec![Vec3::ZERO, Vec3::X],
            (0..50).map(|i| Vec3::new(i as f32, 2.0 * i as f32, 0.0)).collect(),
            vec![Vec3::splat(7.0); 300],
        ] {
            let grid = Grid::build(&pts, 1.0).unwrap();
            let pca = pca_normals(&grid, 12);
            assert!(pca.normals.iter().all(|n| (n.length() - 1.0).abs() < 1e-5), "{pts:?}");
        }
    }
}
