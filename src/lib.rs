//! aobake: bake ambient occlusion into point sets.
//!
//! See README.md for use and SPEC (shared/SPEC.md in the project) for the contract.

pub mod io;
pub mod scene;
pub mod index;
pub mod geometry;
pub mod normals;
pub mod ao;
pub mod progress;
pub mod plan;
