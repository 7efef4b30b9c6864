//! PCA normals: the smallest eigenvector of the covariance of each point's k nearest
//! neighbours, accumulated in f64 about the neighbourhood mean.

use glam::{DVec3, Vec3};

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
    pca_normals_keeping(grid, k, usize::MAX)
}

/// [`pca_normals`] keeping only the first `keep` slots of each list (all of them when `keep`
/// is larger): each normal is made as the search finds its neighbours, so the `k` slots per
/// point are never all held (the orientation reads 6 of the 11 the default takes).
pub fn pca_normals_keeping(grid: &Grid, k: usize, keep: usize) -> PcaNormals {
    let pts = grid.sorted_positions();
    let slots = k.max(2) - 1;
    let (neighbours, normals) = grid.knn_each(slots, keep, |j, list| {
        let p = pts[j];
        let others = list.iter().map(|&(_, q)| pts[q as usize] - p);
        // Offsets from p (exact in f32 for near points), accumulated in f64 about their
        // mean; p itself contributes the zero offset.
        let count = 1 + list.len();
        let mean = others.clone().map(|d| d.as_dvec3()).sum::<DVec3>() / count as f64;
        let mut cov = Sym3::default();
        cov.add_outer(-mean);
        for d in others {
            cov.add_outer(d.as_dvec3() - mean);
        }
        smallest_eigenvector(&cov).0.as_vec3().normalize_or(Vec3::Z)
    });
    PcaNormals {
        normals,
        neighbours,
        k: keep.min(slots),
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
            (0..50)
                .map(|i| Vec3::new(i as f32, 2.0 * i as f32, 0.0))
                .collect(),
            vec![Vec3::splat(7.0); 300],
        ] {
            let grid = Grid::build(&pts, 1.0).unwrap();
            let pca = pca_normals(&grid, 12);
            assert!(
                pca.normals.iter().all(|n| (n.length() - 1.0).abs() < 1e-5),
                "{pts:?}"
            );
        }
    }
}
