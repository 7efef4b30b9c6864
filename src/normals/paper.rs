//! The source paper's normal estimate: a weighted sum of the offsets from the neighbours in the
//! 3x3x3 cells to the point, `n = normalize(sum_j w_j (P - q_j))`, with `w = 1 - |P - q| / r`
//! (our reading: nearer neighbours weigh more, and the weight vanishes at the sphere's edge).
//!
//! On a curved surface the neighbours lie on the concave side, so the sum points outward. It
//! degenerates on flat regions: inside them the sum vanishes, at their borders it lies in the
//! plane. Both cases are detected (the sum is short, or it is mostly in the plane of the
//! neighbourhood's PCA fit) and fall back to the PCA normal, signed by the sum where it has a
//! component along that normal and by a fixed sign rule otherwise. No case gives a NaN.

use glam::{DVec3, Vec3};
use rayon::prelude::*;

use crate::geometry::eigen::{smallest_eigenvector, Sym3};
use crate::index::Grid;
use crate::normals::orient::canonical;

/// Below this fraction of the summed weight times r, the sum is taken as vanished.
const SHORT_SUM: f64 = 1e-3;
/// The sum must be within 60 degrees of the neighbourhood's PCA normal to be used.
const MIN_ALIGNMENT: f64 = 0.5;

/// Paper normals of every point of `grid` (cell order), neighbours within `radius` (at most the
/// grid's cell size). Also returns how many points fell back to PCA.
pub fn paper_normals(grid: &Grid, radius: f32) -> (Vec<Vec3>, usize) {
    let pts = grid.sorted_positions();
    let results: Vec<(Vec3, bool)> = (0..pts.len())
        .into_par_iter()
        .map(|j| {
            let p = pts[j];
            let mut sum = DVec3::ZERO;
            let mut weight = 0.0f64;
            let mut mean = DVec3::ZERO;
            let mut count = 0usize;
            grid.for_each_within(p, radius, |q, d2| {
                let d = (p - pts[q]).as_dvec3();
                let w = 1.0 - (d2 as f64).sqrt() / radius as f64;
                sum += d * w;
                weight += w;
                mean -= d;
                count += 1;
            });
            mean /= count.max(1) as f64;
            let mut cov = Sym3::default();
            grid.for_each_within(p, radius, |q, _| {
                cov.add_outer((pts[q] - p).as_dvec3() - mean);
            });
            let (fit, _) = smallest_eigenvector(&cov);
            let len = sum.length();
            if len > SHORT_SUM * weight * radius as f64 {
                let dir = sum / len;
                if dir.dot(fit).abs() >= MIN_ALIGNMENT {
                    return (dir.as_vec3(), false);
                }
            }
            let along = sum.dot(fit);
            let mut n = fit.as_vec3();
            if along.abs() > SHORT_SUM * weight * radius as f64 {
                if along < 0.0 {
                    n = -n;
                }
            } else if !canonical(n) {
                n = -n;
            }
            (n.normalize_or(Vec3::Z), true)
        })
        .collect();
    let fallbacks = results.iter().filter(|r| r.1).count();
    (results.into_iter().map(|r| r.0).collect(), fallbacks)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_outward_and_flat_grid_falls_back_cleanly() {
        let n = 3000;
        let sphere: Vec<Vec3> = (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
                let s = (1.0 - z * z).sqrt();
                let phi = i as f32 * 2.399_963;
                Vec3::new(s * phi.cos(), s * phi.sin(), z) * 2.0
            })
            .collect();
        let grid = Grid::build(&sphere, 0.3).unwrap();
        let (normals, _) = paper_normals(&grid, 0.3);
        // The offset sum is biased where the sampling is irregular (the spiral's poles), so
        // every normal must be outward and the mean close to radial.
        let mut mean = 0.0;
        for (p, nrm) in grid.sorted_positions().iter().zip(&normals) {
            assert!(nrm.dot(p.normalize()) > 0.5, "{p} {nrm}");
            mean += nrm.dot(p.normalize()) / n as f32;
        }
        assert!(mean > 0.97, "{mean}");
        let flat: Vec<Vec3> = (0..900)
            .map(|i| Vec3::new((i % 30) as f32, 4.0, (i / 30) as f32))
            .collect();
        let grid = Grid::build(&flat, 1.5).unwrap();
        let (normals, fallbacks) = paper_normals(&grid, 1.5);
        assert_eq!(fallbacks, 900);
        assert!(
            normals.iter().all(|n| (n.y - 1.0).abs() < 1e-5),
            "{:?}",
            &normals[..4]
        );
    }
}
