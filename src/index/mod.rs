//! Spatial index: a sparse uniform grid for radius and k-nearest queries.

pub mod grid;

pub use grid::{Grid, GridError};
