//! Effects beyond AO (SPEC section 8), each run as its own stage only when asked for:
//! `ground` (a virtual infinite floor) and `multibounce` (Jimenez et al. 2016) live here;
//! `bent_normals` comes from the estimators themselves (the plan asks the CPU for them).

use glam::{Vec3, Vec4};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::ao::raycast::{self, Ground, RayJob, RayScene};
use crate::ao::AoError;
use crate::geometry::tangent_basis;
use crate::progress::Observer;
use crate::scene::UpAxis;

/// Rays per point for the floor's visibility under the non-ray estimators.
const GROUND_RAYS: usize = 128;

/// The floor: the plane through the lowest point along the up axis.
pub fn floor(points: &[Vec3], up: UpAxis) -> Ground {
    let up = up.vector();
    let height = points
        .iter()
        .map(|p| p.dot(up))
        .fold(f32::INFINITY, f32::min);
    Ground {
        up,
        height: if height.is_finite() { height } else { 0.0 },
    }
}

/// The `ground` effect's job: the points it shades and how far it looks.
#[derive(Debug, Clone, Copy)]
pub struct GroundJob<'a> {
    pub positions: &'a [Vec3],
    pub normals: &'a [Vec3],
    /// The points whose lowest one sets the floor (the mesh's vertices for a mesh input).
    pub floor_points: &'a [Vec3],
    pub up: UpAxis,
    pub radius: f32,
    /// The estimator's rays when it traced some (`raycast`): the floor joins them exactly.
    pub rays: Option<&'a RayScene>,
    pub rays_per_point: usize,
    pub seed: u64,
}

/// How the floor's occlusion joined the estimator's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Combination {
    /// The estimator's own rays traced against the floor too.
    Exact,
    /// The AO times the floor's visibility.
    Product,
}

/// The `ground` stage's report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundReport {
    pub floor_height: f32,
    pub combination: Combination,
}

/// The `ground` effect. For `raycast` it is exact: the same rays as the AO pass are traced
/// again where the floor is within reach, and a ray the geometry let through but the floor
/// stops is lost. The other estimators have no rays to share, so their AO is multiplied by the
/// floor's own visibility (independence of the two occluders: right for a prop above a floor,
/// slightly too dark where the model already hides the floor).
pub fn ground(
    job: &GroundJob<'_>,
    ao: &mut [f32],
    observer: &dyn Observer,
) -> Result<GroundReport, AoError> {
    let g = floor(job.floor_points, job.up);
    let (positions, normals, radius) = (job.positions, job.normals, job.radius);
    let combination = if let Some(scene) = job.rays {
        let lost = raycast::floor_losses(
            scene,
            &RayJob {
                points: positions,
                normals,
                radius,
                rays: job.rays_per_point,
                seed: job.seed,
            },
            g,
            observer,
        )?;
        for (a, l) in ao.iter_mut().zip(lost) {
            *a = (*a - l).clamp(0.0, 1.0);
        }
        Combination::Exact
    } else {
        let visible: Vec<f32> = positions
            .par_iter()
            .zip(normals)
            .map(|(&p, &n)| floor_visibility(p, n, g, radius, job.seed))
            .collect();
        if observer.cancelled() {
            return Err(AoError::Cancelled);
        }
        for (a, v) in ao.iter_mut().zip(visible) {
            *a = (*a * v).clamp(0.0, 1.0);
        }
        Combination::Product
    };
    Ok(GroundReport {
        floor_height: g.height,
        combination,
    })
}

/// The cosine-weighted fraction of the hemisphere at `p` that the floor leaves open within r.
fn floor_visibility(p: Vec3, n: Vec3, g: Ground, radius: f32, seed: u64) -> f32 {
    let h = p.dot(g.up) - g.height;
    let (t1, t2) = tangent_basis(n);
    let rot = raycast::rotation(seed ^ 0x6772_6f75_6e64, 0);
    let mut open = 0;
    for j in 0..GROUND_RAYS {
        let w = raycast::ray_direction(n, t1, t2, j, GROUND_RAYS, rot);
        let down = -w.dot(g.up);
        // Blocked when the ray goes down and meets the plane before r (h >= 0 by definition).
        if !(down > 0.0 && h.max(0.0) < radius * down) {
            open += 1;
        }
    }
    open as f32 / GROUND_RAYS as f32
}

/// The `multibounce` effect over a cloud: per point and channel, the AO brightened by the
/// albedo of its input colour (white where the input has none).
pub fn multibounce_all(ao: &[f32], albedo: Option<&[Vec4]>) -> Vec<Vec3> {
    ao.iter()
        .enumerate()
        .map(|(i, &a)| {
            let base = albedo.map_or(Vec4::ONE, |c| c[i]);
            multibounce(a, base.truncate())
        })
        .collect()
}

/// Multi-bounce AO of Jimenez et al. 2016 ("Practical Real-Time Strategies for Accurate
/// Indirect Occlusion"), per colour channel: light bounced by surfaces of albedo `rho`
/// brightens the occluded regions, more for bright albedos. Never darker than `ao`.
pub fn multibounce(ao: f32, albedo: Vec3) -> Vec3 {
    let rho = albedo.clamp(Vec3::ZERO, Vec3::ONE);
    let a = 2.0404 * rho - Vec3::splat(0.3324);
    let b = -4.7951 * rho + Vec3::splat(0.6417);
    let c = 2.7552 * rho + Vec3::splat(0.6903);
    let x = Vec3::splat(ao);
    (((x * a + b) * x + c) * x).max(x).min(Vec3::ONE)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multibounce_brightens_in_order_of_albedo() {
        for ao in [0.0f32, 0.2, 0.5, 0.9, 1.0] {
            let dark = multibounce(ao, Vec3::splat(0.05));
            let bright = multibounce(ao, Vec3::splat(0.9));
            assert!(dark.x >= ao - 1e-6 && bright.x >= dark.x - 1e-6, "{ao}");
        }
        assert!((multibounce(1.0, Vec3::splat(0.5)).x - 1.0).abs() < 1e-3);
    }

    #[test]
    fn an_infinite_floor_hides_half_a_vertical_wall_point() {
        // A point on a vertical wall at the floor: cosine-weighted, the floor takes half.
        let g = Ground {
            up: Vec3::Y,
            height: 0.0,
        };
        let v = floor_visibility(Vec3::ZERO, Vec3::X, g, f32::INFINITY, 1);
        assert!((v - 0.5).abs() < 0.02, "{v}");
        // Facing up, the floor hides nothing; high above a floor with a short reach, nothing.
        assert_eq!(
            floor_visibility(Vec3::ZERO, Vec3::Y, g, f32::INFINITY, 1),
            1.0
        );
        assert_eq!(floor_visibility(Vec3::Y * 10.0, Vec3::X, g, 1.0, 1), 1.0);
    }
}
