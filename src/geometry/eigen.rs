//! Eigenvectors of symmetric 3x3 matrices (covariances), in f64.
//!
//! Closed-form eigenvalues (trigonometric solution of the characteristic cubic) and
//! eigenvectors from cross products of the rows of `A - lambda I`, after D. Eberly, "A Robust
//! Eigensolver for 3x3 Symmetric Matrices". Repeated eigenvalues (collinear or isotropic
//! neighbourhoods) have a defined answer instead of a NaN.

use glam::DVec3;

/// A symmetric 3x3 matrix by its upper triangle.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Sym3 {
    pub xx: f64,
    pub xy: f64,
    pub xz: f64,
    pub yy: f64,
    pub yz: f64,
    pub zz: f64,
}

impl Sym3 {
    /// Accumulates the outer product `d d^T`.
    pub fn add_outer(&mut self, d: DVec3) {
        self.xx += d.x * d.x;
        self.xy += d.x * d.y;
        self.xz += d.x * d.z;
        self.yy += d.y * d.y;
        self.yz += d.y * d.z;
        self.zz += d.z * d.z;
    }

    fn rows(&self, shift: f64) -> [DVec3; 3] {
        [
            DVec3::new(self.xx - shift, self.xy, self.xz),
            DVec3::new(self.xy, self.yy - shift, self.yz),
            DVec3::new(self.xz, self.yz, self.zz - shift),
        ]
    }

    fn max_abs(&self) -> f64 {
        [self.xx, self.xy, self.xz, self.yy, self.yz, self.zz]
            .iter()
            .fold(0.0f64, |m, v| m.max(v.abs()))
    }

    fn scaled(&self, s: f64) -> Sym3 {
        Sym3 {
            xx: self.xx * s,
            xy: self.xy * s,
            xz: self.xz * s,
            yy: self.yy * s,
            yz: self.yz * s,
            zz: self.zz * s,
        }
    }
}

/// Eigenvalues in ascending order.
pub fn eigenvalues(a: &Sym3) -> [f64; 3] {
    let scale = a.max_abs();
    if scale <= 0.0 || !scale.is_finite() {
        return [0.0; 3];
    }
    let m = a.scaled(1.0 / scale);
    let q = (m.xx + m.yy + m.zz) / 3.0;
    let off = m.xy * m.xy + m.xz * m.xz + m.yz * m.yz;
    let p2 = (m.xx - q).powi(2) + (m.yy - q).powi(2) + (m.zz - q).powi(2) + 2.0 * off;
    let p = (p2 / 6.0).sqrt();
    if p < 1e-15 {
        return [q * scale; 3];
    }
    let b = m.rows(q).map(|r| r / p);
    let det = b[0].dot(b[1].cross(b[2]));
    let phi = (det / 2.0).clamp(-1.0, 1.0).acos() / 3.0;
    let largest = q + 2.0 * p * phi.cos();
    let smallest = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    let middle = 3.0 * q - largest - smallest;
    [smallest * scale, middle * scale, largest * scale]
}

/// The unit eigenvector of the smallest eigenvalue, and the eigenvalues (ascending).
///
/// When the smallest eigenvalue is repeated (a collinear neighbourhood), any unit vector
/// orthogonal to the dominant direction is an eigenvector: the one glam's
/// `any_orthonormal_vector` picks is returned, so the answer is deterministic. When all three
/// are equal (isotropic or empty), +Z is returned.
pub fn smallest_eigenvector(a: &Sym3) -> (DVec3, [f64; 3]) {
    let ev = eigenvalues(a);
    let spread = ev[2] - ev[0];
    if spread.is_nan() || spread <= 1e-12 * ev[2].abs().max(f64::MIN_POSITIVE) {
        return (DVec3::Z, ev);
    }
    if let Some(v) = null_vector(a, ev[0], spread) {
        return (v, ev);
    }
    // Smallest eigenvalue repeated: take the complement of the dominant eigenvector.
    let dominant = null_vector(a, ev[2], spread).unwrap_or(DVec3::X);
    (dominant.any_orthonormal_vector(), ev)
}

/// A unit vector in the null space of `A - lambda I` when that space is one-dimensional.
fn null_vector(a: &Sym3, lambda: f64, spread: f64) -> Option<DVec3> {
    let [r0, r1, r2] = a.rows(lambda);
    let candidates = [r0.cross(r1), r0.cross(r2), r1.cross(r2)];
    let best = candidates
        .into_iter()
        .max_by(|x, y| x.length_squared().total_cmp(&y.length_squared()))?;
    // The cross product of two rows scales with the product of the two other eigen-gaps; below
    // a small fraction of spread^2 the null space is (numerically) two-dimensional.
    if best.length_squared() > (1e-9 * spread * spread).powi(2) {
        Some(best.normalize())
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cov(points: &[DVec3]) -> Sym3 {
        let mean = points.iter().copied().sum::<DVec3>() / points.len() as f64;
        let mut s = Sym3::default();
        for p in points {
            s.add_outer(*p - mean);
        }
        s
    }

    #[test]
    fn plane_normal_is_found_in_any_orientation() {
        for axis in [
            DVec3::X,
            DVec3::Y,
            DVec3::Z,
            DVec3::new(1.0, 2.0, -3.0).normalize(),
        ] {
            let u = axis.any_orthonormal_vector();
            let v = axis.cross(u);
            let pts: Vec<DVec3> = (0..50)
                .map(|i| {
                    u * ((i * 7 % 11) as f64)
                        + v * ((i * 5 % 13) as f64)
                        + axis * 1e-9 * (i % 2) as f64
                })
                .collect();
            let (n, ev) = smallest_eigenvector(&cov(&pts));
            assert!(n.dot(axis).abs() > 1.0 - 1e-9, "{n} vs {axis}");
            assert!(ev[0] <= ev[1] && ev[1] <= ev[2]);
        }
    }

    #[test]
    fn eigenvalues_of_a_diagonal_matrix() {
        let a = Sym3 {
            xx: 3.0,
            yy: 1.0,
            zz: 2.0,
            ..Default::default()
        };
        let ev = eigenvalues(&a);
        for (got, want) in ev.iter().zip([1.0, 2.0, 3.0]) {
            assert!((got - want).abs() < 1e-12, "{ev:?}");
        }
        assert!(smallest_eigenvector(&a).0.dot(DVec3::Y).abs() > 1.0 - 1e-12);
    }

    #[test]
    fn collinear_and_isotropic_give_unit_vectors() {
        let line: Vec<DVec3> = (0..10)
            .map(|i| DVec3::new(1.0, 2.0, 3.0) * i as f64)
            .collect();
        let (n, _) = smallest_eigenvector(&cov(&line));
        assert!((n.length() - 1.0).abs() < 1e-12);
        assert!(n.dot(DVec3::new(1.0, 2.0, 3.0).normalize()).abs() < 1e-6);
        let (z, _) = smallest_eigenvector(&Sym3::default());
        assert_eq!(z, DVec3::Z);
        let iso = Sym3 {
            xx: 1.0,
            yy: 1.0,
            zz: 1.0,
            ..Default::default()
        };
        assert_eq!(smallest_eigenvector(&iso).0, DVec3::Z);
    }
}
