//! A tangent basis around a normal, shared by the estimators, the ground effect and the GPU
//! drivers.

use glam::Vec3;
/// An orthonormal tangent basis of unit `n` (Duff et al. 2017, branch-free).
#[inline]
pub fn tangent_basis(n: Vec3) -> (Vec3, Vec3) {
    let sign = 1.0f32.copysign(n.z);
    let a = -1.0 / (sign + n.z);
    let b = n.x * n.y * a;
    (
        Vec3::new(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x),
        Vec3::new(b, sign + n.y * n.y * a, -n.y),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tangent_basis_is_orthonormal() {
        for n in [
            Vec3::Z,
            -Vec3::Z,
            Vec3::X,
            Vec3::new(0.3, -0.5, 0.8).normalize(),
        ] {
            let (a, b) = tangent_basis(n);
            for (u, v) in [(a, b), (a, n), (b, n)] {
                assert!(u.dot(v).abs() < 1e-5);
            }
            assert!((a.length() - 1.0).abs() < 1e-5 && (b.length() - 1.0).abs() < 1e-5);
        }
    }
}
