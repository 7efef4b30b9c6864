//! The report of a bake (SPEC section 8): what ran, in order, how long each stage took, and a
//! typed record of what each stage did. The JSON is `{"method", "device", "points", "params",
//! "stages": [{"name", ...details, "seconds"}]}`.

use serde::{Deserialize, Serialize};

use crate::ao::Method;
use crate::backend::Placement;
use crate::effects::GroundReport;
use crate::options::BakeOptions;
pub use crate::stage::{Effect, StageName};

/// The `decode` stage: what the input held.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecodeReport {
    /// Whether an isolated child decoded it.
    pub isolated: bool,
    pub vertices: usize,
    pub triangles: usize,
}

/// The `sample` stage (mesh input).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleReport {
    pub triangles: usize,
    pub points: usize,
}

/// Which normal estimator ran.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NormalEstimator {
    Pca,
    Paper,
}

/// The `normals` stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NormalsReport {
    pub estimator: NormalEstimator,
    /// paper: points whose offset sum vanished and took the fallback normal.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fallbacks: Option<usize>,
    /// PCA: neighbours per point.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub k: Option<usize>,
    /// PCA: where it ran.
    #[serde(flatten, default, skip_serializing_if = "Option::is_none")]
    pub placement: Option<Placement>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pca_seconds: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub orient_seconds: Option<f64>,
    /// With given normals: how many were missing and estimated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimated: Option<usize>,
    /// PCA on a GPU: occupied cells of its grid.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cells: Option<usize>,
    /// Set when the input knew its scanners' positions (E57) and normals were turned to them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub oriented: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flipped_toward_scanner: Option<usize>,
    /// With a known up axis (a scan, `--up`): points of components turned to face up.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub turned_up: Option<usize>,
}

impl NormalsReport {
    pub(super) fn new(estimator: NormalEstimator) -> NormalsReport {
        NormalsReport {
            estimator,
            fallbacks: None,
            k: None,
            placement: None,
            pca_seconds: None,
            orient_seconds: None,
            estimated: None,
            cells: None,
            oriented: None,
            flipped_toward_scanner: None,
            turned_up: None,
        }
    }
}

/// What the `index` stage built.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum IndexKind {
    /// paper: a grid of cell r.
    Grid { cells: usize },
    /// horizon: the level-of-detail pyramid.
    Pyramid { levels: usize },
    /// raycast: a BVH over the triangles (mesh input) or the splats.
    Bvh {
        occluders: Occluders,
        primitives: usize,
        bvh_nodes: usize,
    },
}

/// What the rays hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Occluders {
    Triangles,
    Splats,
}

/// The `index` stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IndexReport {
    /// World units; `null` for an infinite radius.
    #[serde(with = "inf_as_null")]
    pub radius: f32,
    /// The median nearest-neighbour spacing, when it was measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spacing: Option<f32>,
    pub spacing_seconds: f64,
    #[serde(flatten)]
    pub kind: IndexKind,
}

/// The `ao` stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AoReport {
    #[serde(flatten)]
    pub placement: Placement,
    /// paper: points with no valid neighbour (t = 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub open_points: Option<usize>,
    /// paper: the cloud's smallest and largest angle (degrees).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angle_min: Option<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angle_max: Option<f32>,
    /// raycast: rays traced.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rays_total: Option<usize>,
}

/// The `bent_normals` stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BentNormalsReport {
    /// The estimator that traced the directions, when not the bake's own (the paper's method
    /// has none: a horizon pass over the same radius).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from: Option<Method>,
    /// raycast: rays traced.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rays_total: Option<usize>,
}

/// The `multibounce` stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MultibounceReport {
    /// Whether the input had colours (without, the albedo is white).
    pub has_colours: bool,
}

/// The `encode` stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EncodeReport {
    /// Bytes written (JSON and buffer together for a `.gltf`).
    pub bytes: usize,
}

/// What one stage did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "name", rename_all = "snake_case")]
pub enum Stage {
    Decode(DecodeReport),
    Sample(SampleReport),
    Normals(NormalsReport),
    Index(IndexReport),
    Ao(AoReport),
    BentNormals(BentNormalsReport),
    Ground(GroundReport),
    Multibounce(MultibounceReport),
    Encode(EncodeReport),
}

impl Stage {
    pub fn name(&self) -> StageName {
        match self {
            Stage::Decode(_) => StageName::Decode,
            Stage::Sample(_) => StageName::Sample,
            Stage::Normals(_) => StageName::Normals,
            Stage::Index(_) => StageName::Index,
            Stage::Ao(_) => StageName::Ao,
            Stage::BentNormals(_) => StageName::Effect(Effect::BentNormals),
            Stage::Ground(_) => StageName::Effect(Effect::Ground),
            Stage::Multibounce(_) => StageName::Effect(Effect::Multibounce),
            Stage::Encode(_) => StageName::Encode,
        }
    }

    /// Where the stage's device work ran, for the stages that have some.
    pub fn placement(&self) -> Option<&Placement> {
        match self {
            Stage::Normals(n) => n.placement.as_ref(),
            Stage::Ao(a) => Some(&a.placement),
            _ => None,
        }
    }
}

/// One timed stage of the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageReport {
    #[serde(flatten)]
    pub stage: Stage,
    pub seconds: f64,
}

/// The report of SPEC section 8.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub method: Method,
    /// Where the estimator ran: `cpu`, or the GPU as `gpu (<adapter>, <api>)`.
    pub device: String,
    pub points: usize,
    pub params: serde_json::Value,
    pub stages: Vec<StageReport>,
}

impl Report {
    pub(super) fn new(opts: &BakeOptions) -> Report {
        Report {
            method: opts.method,
            device: "cpu".to_string(),
            points: 0,
            params: serde_json::json!({}),
            stages: Vec::new(),
        }
    }

    /// The named stage, if it ran.
    pub fn stage(&self, name: StageName) -> Option<&StageReport> {
        self.stages.iter().find(|s| s.stage.name() == name)
    }

    /// Seconds of the named stage, if it ran.
    pub fn seconds(&self, name: StageName) -> Option<f64> {
        self.stage(name).map(|s| s.seconds)
    }

    /// Sets every measured time to zero, for comparing the reports of two runs.
    pub fn zero_timings(&mut self) {
        fn zero_gpu(p: &mut Option<Placement>) {
            if let Some(g) = p.as_mut().and_then(|p| p.gpu.as_mut()) {
                g.upload_seconds = 0.0;
                g.kernel_seconds = 0.0;
                g.readback_seconds = 0.0;
            }
        }
        for s in &mut self.stages {
            s.seconds = 0.0;
            match &mut s.stage {
                Stage::Normals(n) => {
                    n.pca_seconds = n.pca_seconds.map(|_| 0.0);
                    n.orient_seconds = n.orient_seconds.map(|_| 0.0);
                    zero_gpu(&mut n.placement);
                }
                Stage::Index(i) => i.spacing_seconds = 0.0,
                Stage::Ao(a) => {
                    let mut p = Some(a.placement.clone());
                    zero_gpu(&mut p);
                    if let Some(p) = p {
                        a.placement = p;
                    }
                }
                _ => {}
            }
        }
    }

    /// The names of the stages that ran, in order.
    pub fn stage_names(&self) -> Vec<StageName> {
        self.stages.iter().map(|s| s.stage.name()).collect()
    }

    /// Why device work of this bake ran on the CPU although a GPU was asked for or failed:
    /// the first stage's note.
    pub fn gpu_fallback(&self) -> Option<&str> {
        self.stages
            .iter()
            .filter_map(|s| s.stage.placement())
            .find_map(|p| p.fallback.as_deref())
    }
}

/// The report's `params`: what the bake ran with, the radius resolved.
pub(super) fn params(opts: &BakeOptions, radius: f32, spacing: Option<f32>) -> serde_json::Value {
    let mut params = serde_json::json!({
        "radius": if radius.is_finite() { serde_json::json!(radius) } else { serde_json::json!("inf") },
        "spacing": spacing,
        "radius_spec": opts.radius,
        "value": opts.value,
        "normals": opts.normals.name(),
        "seed": opts.seed,
        "points": opts.points,
        "effects": opts.effects.names(),
        "up": opts.up,
    });
    if let Some(p) = params.as_object_mut() {
        match opts.method {
            Method::Paper => {
                p.insert("plane_band".into(), serde_json::json!(opts.paper.band));
                p.insert("angle_max".into(), serde_json::json!(opts.paper.angle_max));
                p.insert("k_smallest".into(), opts.paper.k_smallest.into());
            }
            Method::Horizon => {
                p.insert("sectors".into(), opts.sectors.into());
            }
            Method::Raycast => {
                p.insert("rays".into(), opts.rays.into());
            }
        }
    }
    params
}

/// An f32 that JSON writes as `null` when infinite (JSON has no infinity).
mod inf_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f32, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f32(*v)
        } else {
            s.serialize_none()
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
        Ok(Option::<f32>::deserialize(d)?.unwrap_or(f32::INFINITY))
    }
}
