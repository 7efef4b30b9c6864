//! aobake: bake ambient occlusion into point sets.
//!
//! A bake takes a decoded [`scene::Scene`] (or a file, or bytes) and [`options::BakeOptions`],
//! runs the stages its [`plan::Plan`] lists (sample, normals, index, ao, effects) and gives
//! [`plan::Baked`]: per point the AO, unit normals, baked colours and a [`plan::Report`].
//!
//! ```no_run
//! use aobake::{bake_file, BakeParams, Decoding, Silent};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let opts = BakeParams::default().resolve()?;
//! let report = bake_file("in.ply".as_ref(), "out.glb".as_ref(), &opts, &Decoding::in_process(), &Silent)?;
//! println!("{} points on {}", report.points, report.device);
//! # Ok(()) }
//! ```
//!
//! The modules are layers, each naming only those below it (docs/architecture.md has the
//! diagram, the path of one bake, and how to add an estimator, a format or a backend):
//! `scene`, `stage` -> `geometry` -> `index` -> `io`, `normals` -> `ao`, `sandbox` ->
//! `effects`, `gpu` -> `options` -> `backend` -> `plan` -> `batch`, `render`, `service` ->
//! `bench`.

pub mod ao;
pub mod backend;
pub mod batch;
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
pub mod render;
pub mod sandbox;
pub mod scene;
pub mod service;
pub mod stage;
pub mod store;

pub use options::{BakeOptions, BakeParams};
pub use plan::{bake, bake_bytes, bake_file, bake_with, BakeError, Baked, Decoding, Report};
pub use progress::{Observer, Silent};
pub use scene::Scene;
