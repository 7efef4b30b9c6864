//! AO estimators, one file each. All of them produce, per input point, a value in [0, 1]
//! (1 = open) that the plan turns into a brightness with the intensity `value`.

pub mod horizon;
pub mod paper;
pub mod raycast;

use serde::{Deserialize, Serialize};

/// The estimator of a bake (`--method`).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Serialize,
    Deserialize,
    Default,
    clap::ValueEnum,
    utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// The source paper's method: the smallest angle to a neighbour above the tangent plane,
    /// min-max normalised over the cloud. Fastest; relative shading, not AO in the strict sense.
    Paper,
    /// The highest neighbour in each of S tangent-plane sectors: AO that means something, at a
    /// few seconds per million points (the default: on the accuracy bench's Pareto front).
    #[default]
    Horizon,
    /// Cosine-weighted rays against the triangles (mesh input) or splats: the reference,
    /// slowest.
    Raycast,
}

impl Method {
    /// Every method, in the order the docs list them.
    pub const ALL: [Method; 3] = [Method::Paper, Method::Horizon, Method::Raycast];

    /// Whether `--radius inf` means something for this method (it does for ray-like ones).
    pub fn allows_infinite_radius(self) -> bool {
        matches!(self, Method::Horizon | Method::Raycast)
    }

    /// The name the CLI, the HTTP API and the report use (clap's and serde's, which a test
    /// holds equal to this).
    pub fn name(self) -> &'static str {
        match self {
            Method::Paper => "paper",
            Method::Horizon => "horizon",
            Method::Raycast => "raycast",
        }
    }
}

#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum AoError {
    #[error("cancelled")]
    Cancelled,
    #[error("{0}")]
    BadParameter(String),
}

/// Brightness from AO and intensity: `b = 1 - value * (1 - ao)` (SPEC section 2).
pub fn brightness(ao: f32, value: f32) -> f32 {
    1.0 - value * (1.0 - ao)
}
