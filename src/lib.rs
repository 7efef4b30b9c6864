//! aobake: bake ambient occlusion into point sets.
//!
//! See README.md for use and SPEC (shared/SPEC.md in the project) for the contract.

pub mod ao;
pub mod backend;
pub mod bench;
pub mod effects;
pub mod geometry;
pub mod gpu;
pub mod index;
pub mod io;
pub mod normals;
pub mod options;
pub mod plan;
pub mod progress;
pub mod sandbox;
pub mod scene;
pub mod service;
pub mod stage;
