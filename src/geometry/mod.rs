//! Geometry helpers: mesh sampling, bounds, a tangent frame, small linear algebra.

pub mod closed_form;
pub mod eigen;
pub mod frame;
pub mod sampling;

use glam::Vec3;

pub use frame::tangent_basis;

/// The most points of one bake: point indices are u32 throughout (with u32::MAX for "no
/// point"), and the orientation's queue keeps a flag in the top bit of each.
pub const MAX_POINTS: usize = (1 << 31) - 1;

/// Axis-aligned bounds of a point set (`None` when it is empty).
pub fn bounds(points: &[Vec3]) -> Option<(Vec3, Vec3)> {
    points.iter().fold(None, |acc, p| match acc {
        None => Some((*p, *p)),
        Some((lo, hi)) => Some((lo.min(*p), hi.max(*p))),
    })
}

/// Length of the bounding-box diagonal (0 for an empty or single-point set).
pub fn diagonal(points: &[Vec3]) -> f32 {
    bounds(points).map_or(0.0, |(lo, hi)| (hi - lo).length())
}
