//! Normal estimation: PCA over k nearest neighbours (the default), the source paper's weighted
//! offset sum, and given normals kept; with consistent orientation.

pub mod orient;
pub mod paper;
pub mod pca;

use serde::{Deserialize, Serialize};

/// Which normals a bake uses (`--normals`).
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
pub enum NormalsMode {
    /// Keep the input's normals when it has them, else estimate with PCA.
    #[default]
    Auto,
    /// The input's normals, renormalised; zero (or missing) ones are estimated with PCA and
    /// oriented to agree with their given neighbours.
    Keep,
    /// Estimate with PCA, ignoring any given normals.
    Pca,
    /// Estimate with the paper's weighted offset sum over the 3x3x3 cells.
    Paper,
}

impl NormalsMode {
    /// The name the CLI, the HTTP API and the report use.
    pub fn name(self) -> &'static str {
        match self {
            NormalsMode::Auto => "auto",
            NormalsMode::Keep => "keep",
            NormalsMode::Pca => "pca",
            NormalsMode::Paper => "paper",
        }
    }
}

/// Neighbours per point for PCA normals (the point itself included).
pub const DEFAULT_PCA_K: usize = 12;
