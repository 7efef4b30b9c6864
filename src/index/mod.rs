//! Spatial index: a sparse uniform grid for radius and k-nearest queries (and the median
//! spacing measured with it), a level-of-detail pyramid of it for scene-scale radii, and a BVH
//! over triangles and splats for rays.

pub mod bvh;
pub mod bvh4;
pub mod grid;
pub mod pyramid;
pub mod spacing;

pub use bvh::Bvh;
pub use bvh4::Bvh4;
pub use grid::{CellOrder, Grid, GridError, GridFrame};
pub use pyramid::Pyramid;
