//! The paper's estimator over the grid equals a brute-force O(n^2) reading of SPEC section 4,
//! on random points with duplicates, for every option.

use aobake::ao::paper::{paper_ao, AngleMax, PaperParams, PlaneBand, PLANE_EPS};
use aobake::index::Grid;
use aobake::progress::Silent;
use glam::Vec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Mean of the k smallest angles (degrees) to neighbours above the tangent plane, straight from
/// the definition: every pair, real angles, a full sort.
fn brute_theta(pts: &[Vec3], normals: &[Vec3], r: f32, band: f32, k: usize) -> Vec<Option<f32>> {
    (0..pts.len())
        .map(|i| {
            let mut angles: Vec<f32> = Vec::new();
            for j in 0..pts.len() {
                let d = pts[j] - pts[i];
                let d2 = d.length_squared();
                let e = normals[i].dot(d);
                if d2 < r * r && e > 0.0 && e <= band && e * e > PLANE_EPS * PLANE_EPS * d2 {
                    // Same expression as the estimator's: cos^2 first, so both round alike.
                    angles.push((e * e / d2).sqrt().min(1.0).acos().to_degrees());
                }
            }
            angles.sort_by(f32::total_cmp);
            angles.truncate(k);
            (!angles.is_empty()).then(|| angles.iter().sum::<f32>() / angles.len() as f32)
        })
        .collect()
}

fn cloud(n: usize, seed: u64) -> (Vec<Vec3>, Vec<Vec3>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pts: Vec<Vec3> = (0..n)
        .map(|_| Vec3::new(rng.random(), rng.random(), rng.random::<f32>() * 0.3))
        .collect();
    for i in (7..n).step_by(7) {
        pts[i] = pts[i / 2]; // duplicates
    }
    let normals = (0..n)
        .map(|_| {
            Vec3::new(
                rng.random::<f32>() - 0.5,
                rng.random::<f32>() - 0.5,
                rng.random::<f32>(),
            )
            .normalize()
        })
        .collect();
    (pts, normals)
}

#[test]
fn grid_estimator_equals_brute_force() {
    let (pts, normals) = cloud(2000, 11);
    for r in [0.03f32, 0.08, 0.2] {
        let grid = Grid::build(&pts, r).unwrap();
        for (band_mode, band) in [(PlaneBand::Radius, r), (PlaneBand::Literal, 1.0)] {
            for k in [1usize, 3] {
                for angle_max in [AngleMax::Data, AngleMax::Fixed(30.0)] {
                    let params = PaperParams {
                        band: band_mode,
                        angle_max,
                        k_smallest: k,
                    };
                    let got = paper_ao(&grid, &normals, r, &params, &Silent).unwrap();
                    let want = brute_theta(&pts, &normals, r, band, k);
                    for (i, (g, w)) in got.theta.iter().zip(&want).enumerate() {
                        match (g, w) {
                            (Some(g), Some(w)) => {
                                assert!((g - w).abs() <= 1e-4, "point {i}: {g} vs {w}")
                            }
                            (None, None) => {}
                            _ => panic!("point {i}: {g:?} vs {w:?} (r {r}, k {k})"),
                        }
                    }
                    // Normalisation from the definition.
                    let valid: Vec<f32> = want.iter().flatten().copied().collect();
                    let lo = valid.iter().copied().fold(f32::INFINITY, f32::min);
                    let hi = match angle_max {
                        AngleMax::Data => valid.iter().copied().fold(f32::NEG_INFINITY, f32::max),
                        AngleMax::Fixed(a) => a,
                    };
                    for (i, (t, w)) in got.t.iter().zip(&want).enumerate() {
                        let expect = w.map_or(1.0, |w| ((w - lo) / (hi - lo)).clamp(0.0, 1.0));
                        assert!((t - expect).abs() < 1e-4, "t of point {i}: {t} vs {expect}");
                    }
                }
            }
        }
    }
}

#[test]
fn coplanar_neighbours_do_not_count_as_above() {
    // A flat grid in f32 far from the origin, with normals a hair off: no neighbour is above the
    // plane, so no point is shaded (regression: rounding noise amplified by min-max).
    let pts: Vec<Vec3> = (0..900)
        .map(|i| {
            Vec3::new(
                (i % 30) as f32 * 0.01 + 1000.0,
                5.0,
                (i / 30) as f32 * 0.01 - 1000.0,
            )
        })
        .collect();
    let normals = vec![Vec3::new(1e-5, 1.0, -1e-5).normalize(); pts.len()];
    let grid = Grid::build(&pts, 0.03).unwrap();
    let got = paper_ao(&grid, &normals, 0.03, &PaperParams::default(), &Silent).unwrap();
    assert!(got.theta.iter().all(Option::is_none));
    assert!(got.t.iter().all(|t| *t == 1.0));
}

#[test]
fn bad_parameters_are_errors() {
    let (pts, normals) = cloud(10, 1);
    let grid = Grid::build(&pts, 0.1).unwrap();
    let p = PaperParams::default();
    assert!(paper_ao(&grid, &normals, f32::INFINITY, &p, &Silent).is_err());
    assert!(paper_ao(
        &grid,
        &normals,
        0.1,
        &PaperParams { k_smallest: 0, ..p },
        &Silent
    )
    .is_err());
    assert!(paper_ao(
        &grid,
        &normals,
        0.1,
        &PaperParams {
            angle_max: AngleMax::Fixed(-3.0),
            ..p
        },
        &Silent
    )
    .is_err());
}
