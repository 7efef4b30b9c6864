//! The bake options, defined once.
//!
//! [`BakeParams`] is what a user writes: the CLI parses it with clap (`aobake bake --help`),
//! the HTTP API with axum's `Query` (the same names as query parameters, `radius_scale`
//! accepted for `radius-scale`), and utoipa documents it in the OpenAPI document, choices as
//! enums; the doc comments are the help text of all three. [`BakeParams::resolve`] checks it
//! and gives the [`BakeOptions`] a bake runs with: typed, complete, validated.

use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::ao::paper::{AngleMax, PaperParams, PlaneBand, MAX_K_SMALLEST};
use crate::ao::Method;
use crate::gpu::GpuAccess;
use crate::io::{ColorDepth, WriteOptions};
use crate::normals::{NormalsMode, DEFAULT_PCA_K};
use crate::scene::UpAxis;
pub use crate::stage::Effect;

/// Default multiple of the median spacing for the paper's neighbourhood radius.
pub const DEFAULT_PAPER_RADIUS_SCALE: f32 = 3.0;
/// Points sampled from a mesh when `--points` is not given.
pub const DEFAULT_MESH_POINTS: usize = 100_000;
/// Rays per point for `raycast` when `--rays` is not given.
pub const DEFAULT_RAYS: usize = 64;
/// Azimuth sectors for `horizon` when `--sectors` is not given.
pub const DEFAULT_SECTORS: usize = 8;
/// Default radius of horizon and raycast, as a fraction of the bounding-box diagonal.
pub const DEFAULT_SCENE_RADIUS: f32 = 0.25;
/// The most the default radius of horizon and raycast reaches on an input that declares its
/// unit (scans: LAS, LAZ, E57 in metres; USD's metersPerUnit), in metres.
pub const DEFAULT_SCAN_RADIUS_METRES: f32 = 10.0;

/// Options no bake can run with (CLI error, HTTP 400).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OptionError {
    #[error("{option} must be {expected}, got {got}")]
    OutOfRange {
        option: &'static str,
        expected: String,
        got: String,
    },
    #[error("radius and radius-scale cannot be given together")]
    BothRadii,
    #[error("{option}: {reason}")]
    Malformed {
        option: &'static str,
        reason: String,
    },
}

/// Where a bake runs (`--device`).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    Serialize,
    Deserialize,
    clap::ValueEnum,
    utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// The GPU when one exists and the job is large enough to win, else the CPU.
    #[default]
    Auto,
    Cpu,
    Gpu,
}

impl DeviceChoice {
    pub fn name(self) -> &'static str {
        match self {
            DeviceChoice::Auto => "auto",
            DeviceChoice::Cpu => "cpu",
            DeviceChoice::Gpu => "gpu",
        }
    }
}

/// The up axis as asked for (`--up`): one of the axes, or the input's.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    Serialize,
    Deserialize,
    clap::ValueEnum,
    utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum UpChoice {
    /// The input's (USD's `upAxis`; Z for LAS, LAZ and E57), else y.
    #[default]
    #[value(alias = "input")]
    #[serde(alias = "input")]
    Auto,
    #[value(alias = "+y")]
    #[serde(alias = "+y")]
    Y,
    #[value(alias = "+z")]
    #[serde(alias = "+z")]
    Z,
}

impl UpChoice {
    /// The axis, `None` for the input's.
    pub fn axis(self) -> Option<UpAxis> {
        match self {
            UpChoice::Auto => None,
            UpChoice::Y => Some(UpAxis::Y),
            UpChoice::Z => Some(UpAxis::Z),
        }
    }
}

/// An effect's name in `--effects` (SPEC section 8); `ao` is always on and may be named.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum, utoipa::ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum EffectName {
    Ao,
    /// The mean unoccluded direction, written as `_BENT_NORMAL`.
    #[value(name = "bent_normals")]
    BentNormals,
    /// A virtual infinite floor at the model's lowest point along the up axis.
    Ground,
    /// Brightening by the albedo from the input colours (Jimenez et al. 2016).
    Multibounce,
}

/// The effects asked for (`--effects ao,ground`: a comma-separated list of [`EffectName`]s).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(try_from = "String")]
pub struct Effects {
    pub bent_normals: bool,
    pub ground: bool,
    pub multibounce: bool,
}

impl Effects {
    pub fn has(&self, effect: Effect) -> bool {
        match effect {
            Effect::BentNormals => self.bent_normals,
            Effect::Ground => self.ground,
            Effect::Multibounce => self.multibounce,
        }
    }

    /// The effects asked for, in the order their stages run.
    pub fn list(&self) -> impl Iterator<Item = Effect> + '_ {
        Effect::ALL.into_iter().filter(|e| self.has(*e))
    }

    pub fn names(&self) -> Vec<&'static str> {
        self.list().map(Effect::name).collect()
    }
}

impl FromStr for Effects {
    type Err = String;

    fn from_str(list: &str) -> Result<Effects, String> {
        use clap::ValueEnum;
        let mut e = Effects::default();
        for name in list.split(',').map(str::trim).filter(|n| !n.is_empty()) {
            let known = "ao, bent_normals, ground, multibounce";
            let effect = EffectName::from_str(name, false)
                .map_err(|_| format!("unknown effect {name:?} (known: {known})"))?;
            match effect {
                EffectName::Ao => {}
                EffectName::BentNormals => e.bent_normals = true,
                EffectName::Ground => e.ground = true,
                EffectName::Multibounce => e.multibounce = true,
            }
        }
        Ok(e)
    }
}

impl TryFrom<String> for Effects {
    type Error = String;
    fn try_from(s: String) -> Result<Effects, String> {
        s.parse()
    }
}

impl std::fmt::Display for Effects {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut names = vec!["ao"];
        names.extend(self.names());
        f.write_str(&names.join(","))
    }
}

/// A radius in world units as written (`--radius 0.5`, `inf`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(try_from = "String")]
pub struct Radius(pub f32);

impl FromStr for Radius {
    type Err = String;

    fn from_str(s: &str) -> Result<Radius, String> {
        let v = s.trim();
        if v.eq_ignore_ascii_case("inf") || v.eq_ignore_ascii_case("infinity") {
            return Ok(Radius(f32::INFINITY));
        }
        v.parse()
            .map(Radius)
            .map_err(|_| format!("{s:?} is not a number or inf"))
    }
}

impl TryFrom<String> for Radius {
    type Error = String;
    fn try_from(s: String) -> Result<Radius, String> {
        s.parse()
    }
}

/// The bake options as the CLI's flags and the HTTP API's query parameters.
#[derive(Debug, Clone, PartialEq, clap::Args, Deserialize, utoipa::IntoParams)]
#[serde(rename_all = "kebab-case", default)]
#[into_params(parameter_in = Query)]
pub struct BakeParams {
    /// AO estimator (docs/estimators.md compares their error and time).
    #[arg(long, value_enum, default_value_t = Method::Horizon)]
    pub method: Method,
    /// Neighbourhood radius in world units (`inf` where the method allows it).
    #[arg(long, conflicts_with = "radius_scale")]
    #[param(value_type = Option<String>, example = "0.05")]
    pub radius: Option<Radius>,
    /// Radius as a multiple of the median nearest-neighbour spacing [default: 3 for paper].
    #[arg(long)]
    #[serde(alias = "radius_scale")]
    pub radius_scale: Option<f32>,
    /// AO intensity in [0, 1]: brightness = 1 - value * (1 - AO).
    #[arg(long, default_value_t = 1.0)]
    #[param(default = 1.0, minimum = 0.0, maximum = 1.0)]
    pub value: f32,
    /// Points to sample from a mesh [default: 100000].
    #[arg(long)]
    #[param(default = 100_000, minimum = 1)]
    pub points: Option<usize>,
    /// Seed of the mesh sampling and of the rays.
    #[arg(long, default_value_t = 0)]
    #[param(default = 0)]
    pub seed: u64,
    /// Rays per point for raycast [default: 64].
    #[arg(long)]
    #[param(default = 64, minimum = 1, maximum = 65_536)]
    pub rays: Option<usize>,
    /// Azimuth sectors for horizon [default: 8].
    #[arg(long)]
    #[param(default = 8, minimum = 1, maximum = 256)]
    pub sectors: Option<usize>,
    /// Normals: keep the input's when it has them (auto), keep and fill missing ones (keep),
    /// or estimate (pca, paper).
    #[arg(long, value_enum, default_value_t = NormalsMode::Auto)]
    pub normals: NormalsMode,
    /// Neighbours per point for PCA normals.
    #[arg(long, default_value_t = DEFAULT_PCA_K)]
    #[serde(alias = "normals_k")]
    #[param(default = 12, minimum = 3, maximum = 64)]
    pub normals_k: usize,
    /// Effects, comma separated: ao (always on), bent_normals, ground, multibounce.
    #[arg(long, default_value = "ao")]
    #[param(value_type = Option<Vec<EffectName>>, style = Form, explode = false)]
    pub effects: Effects,
    /// Up axis for the ground effect: y (glTF's), z, or auto (the input's, e.g. USD's
    /// upAxis, else y).
    #[arg(long, value_enum, default_value_t = UpChoice::Auto)]
    pub up: UpChoice,
    /// Where the bake runs; in the service, the kind of worker that may run the job.
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    pub device: DeviceChoice,
    /// paper: upper bound of the plane test, e <= r (radius) or e <= 1 world unit (literal).
    #[arg(long, value_enum, default_value_t = PlaneBand::Radius)]
    #[serde(alias = "plane_band")]
    pub plane_band: PlaneBand,
    /// paper: the angle that maps to fully open: `data` (the cloud's largest) or degrees.
    #[arg(long, default_value = "data")]
    #[serde(alias = "angle_max", deserialize_with = "from_text")]
    #[param(value_type = Option<String>, example = "data")]
    pub angle_max: AngleMax,
    /// paper: average the k smallest angles.
    #[arg(long, default_value_t = 1)]
    #[serde(alias = "k_smallest")]
    #[param(default = 1, minimum = 1, maximum = 16)]
    pub k_smallest: usize,
    /// PLY output: bits per colour channel (8 reads everywhere; 16 bands less in dark tones).
    #[arg(long, value_enum, default_value_t = ColorDepth::Eight)]
    #[serde(alias = "color_depth")]
    pub color_depth: ColorDepth,
    /// LAS/LAZ output: also write the baked shade into RGB (the AO is its own `ao` dimension).
    #[arg(long)]
    #[serde(alias = "rgb_shade")]
    #[param(default = false)]
    pub rgb_shade: bool,
}

/// A value read through its `FromStr`, as clap reads it.
fn from_text<'de, D, T>(d: D) -> Result<T, D::Error>
where
    D: serde::Deserializer<'de>,
    T: FromStr<Err = String>,
{
    let s = String::deserialize(d)?;
    s.parse().map_err(serde::de::Error::custom)
}

impl Default for BakeParams {
    /// The same defaults as the clap attributes above (a test holds them equal).
    fn default() -> Self {
        BakeParams {
            method: Method::Horizon,
            radius: None,
            radius_scale: None,
            value: 1.0,
            points: None,
            seed: 0,
            rays: None,
            sectors: None,
            normals: NormalsMode::Auto,
            normals_k: DEFAULT_PCA_K,
            effects: Effects::default(),
            up: UpChoice::Auto,
            device: DeviceChoice::Auto,
            plane_band: PlaneBand::Radius,
            angle_max: AngleMax::Data,
            k_smallest: 1,
            color_depth: ColorDepth::Eight,
            rgb_shade: false,
        }
    }
}

impl BakeParams {
    /// The checked options a bake runs with.
    pub fn resolve(&self) -> Result<BakeOptions, OptionError> {
        let radius = match (self.radius, self.radius_scale) {
            (Some(_), Some(_)) => return Err(OptionError::BothRadii),
            (Some(Radius(r)), None) => Some(RadiusSpec::Absolute(r)),
            (None, Some(s)) => Some(RadiusSpec::Scale(s)),
            (None, None) => None,
        };
        let opts = BakeOptions {
            method: self.method,
            radius,
            value: self.value,
            points: self.points,
            seed: self.seed,
            normals: self.normals,
            normals_k: self.normals_k,
            paper: PaperParams {
                band: self.plane_band,
                angle_max: self.angle_max,
                k_smallest: self.k_smallest,
            },
            rays: self.rays.unwrap_or(DEFAULT_RAYS),
            sectors: self.sectors.unwrap_or(DEFAULT_SECTORS),
            effects: self.effects,
            up: self.up.axis(),
            device: self.device,
            gpu: GpuAccess::Preferred,
            write: WriteOptions {
                color_depth: self.color_depth,
                rgb_shade: self.rgb_shade,
            },
        };
        opts.validate()?;
        Ok(opts)
    }

    /// Every option's name, as a flag (without `--`) and as a query parameter; read from clap
    /// once (the service checks every request's names against it).
    pub fn names() -> &'static [String] {
        static NAMES: std::sync::OnceLock<Vec<String>> = std::sync::OnceLock::new();
        NAMES.get_or_init(|| {
            use clap::Args;
            BakeParams::augment_args(clap::Command::new("aobake"))
                .get_arguments()
                .filter_map(|a| a.get_long().map(str::to_string))
                .collect()
        })
    }

    /// Options from name/value pairs, read as the HTTP API reads its query (the same
    /// deserializer), and resolved.
    pub fn from_pairs<'a>(
        pairs: impl IntoIterator<Item = (&'a str, &'a str)>,
    ) -> Result<BakeOptions, OptionError> {
        let query =
            serde_urlencoded::to_string(pairs.into_iter().collect::<Vec<_>>()).map_err(|e| {
                OptionError::Malformed {
                    option: "query",
                    reason: e.to_string(),
                }
            })?;
        let params: BakeParams =
            serde_urlencoded::from_str(&query).map_err(|e| OptionError::Malformed {
                option: "query",
                reason: e.to_string(),
            })?;
        params.resolve()
    }
}

/// How the neighbourhood radius is given.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RadiusSpec {
    /// World units.
    Absolute(f32),
    /// A multiple of the median nearest-neighbour spacing.
    Scale(f32),
}

/// Everything a bake needs to know besides the input: typed, complete and checked.
#[derive(Debug, Clone, PartialEq)]
pub struct BakeOptions {
    pub method: Method,
    /// `None` takes the method's default.
    pub radius: Option<RadiusSpec>,
    /// AO intensity in [0, 1].
    pub value: f32,
    /// Points to sample from a mesh.
    pub points: Option<usize>,
    pub seed: u64,
    pub normals: NormalsMode,
    /// Neighbours per point for PCA normals.
    pub normals_k: usize,
    pub paper: PaperParams,
    /// Rays per point for `raycast`.
    pub rays: usize,
    /// Azimuth sectors for `horizon`.
    pub sectors: usize,
    pub effects: Effects,
    /// The ground effect's up axis; `None` follows the input (USD's `upAxis`), else +Y.
    pub up: Option<UpAxis>,
    pub device: DeviceChoice,
    /// Which GPU the bake may use: set by the caller (the service pins each worker's adapter),
    /// never by a request.
    pub gpu: GpuAccess,
    /// How the result is written (PLY colour depth, LAS shade).
    pub write: WriteOptions,
}

impl Default for BakeOptions {
    fn default() -> Self {
        BakeOptions {
            method: Method::default(),
            radius: None,
            value: 1.0,
            points: None,
            seed: 0,
            normals: NormalsMode::Auto,
            normals_k: DEFAULT_PCA_K,
            paper: PaperParams::default(),
            rays: DEFAULT_RAYS,
            sectors: DEFAULT_SECTORS,
            effects: Effects::default(),
            up: None,
            device: DeviceChoice::Auto,
            gpu: GpuAccess::Preferred,
            write: WriteOptions::default(),
        }
    }
}

fn out_of_range(
    option: &'static str,
    expected: impl Into<String>,
    got: impl ToString,
) -> OptionError {
    OptionError::OutOfRange {
        option,
        expected: expected.into(),
        got: got.to_string(),
    }
}

impl BakeOptions {
    /// Rejects options no bake can run with, before any work is done.
    pub fn validate(&self) -> Result<(), OptionError> {
        if !(0.0..=1.0).contains(&self.value) {
            return Err(out_of_range("value", "in [0, 1]", self.value));
        }
        let method = self.method.name();
        match self.radius {
            Some(RadiusSpec::Absolute(r))
                if !(r > 0.0 && (r.is_finite() || self.method.allows_infinite_radius())) =>
            {
                let expected = if self.method.allows_infinite_radius() {
                    format!("positive for the {method} method")
                } else {
                    format!("positive and finite for the {method} method")
                };
                return Err(out_of_range("radius", expected, r));
            }
            Some(RadiusSpec::Scale(r)) if !(r > 0.0 && r.is_finite()) => {
                let expected = format!("positive and finite for the {method} method");
                return Err(out_of_range("radius", expected, r));
            }
            _ => {}
        }
        if !(1..=65_536).contains(&self.rays) {
            return Err(out_of_range("rays", "in 1..=65536", self.rays));
        }
        if !(1..=256).contains(&self.sectors) {
            return Err(out_of_range("sectors", "in 1..=256", self.sectors));
        }
        if !(1..=MAX_K_SMALLEST).contains(&self.paper.k_smallest) {
            let expected = format!("in 1..={MAX_K_SMALLEST}");
            return Err(out_of_range("k-smallest", expected, self.paper.k_smallest));
        }
        if self.points == Some(0) {
            return Err(out_of_range("points", "at least 1", 0));
        }
        if !(3..=64).contains(&self.normals_k) {
            return Err(out_of_range("normals-k", "in 3..=64", self.normals_k));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{Parser, ValueEnum};

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        params: BakeParams,
    }

    #[test]
    fn clap_and_the_query_have_the_same_defaults() {
        let cli = Cli::try_parse_from(["aobake"]).unwrap().params;
        let query: BakeParams = serde_urlencoded::from_str("").unwrap();
        assert_eq!(cli, BakeParams::default());
        assert_eq!(query, BakeParams::default());
        assert_eq!(
            BakeParams::default().resolve().unwrap(),
            BakeOptions::default()
        );
    }

    #[test]
    fn clap_and_the_query_read_the_same_values() {
        let args = [
            "aobake",
            "--method",
            "paper",
            "--radius-scale",
            "2.5",
            "--effects",
            "ao,ground,bent_normals",
            "--up",
            "z",
            "--angle-max",
            "30",
            "--plane-band",
            "literal",
            "--device",
            "cpu",
        ];
        let cli = Cli::try_parse_from(args).unwrap().params;
        let query: BakeParams = serde_urlencoded::from_str(
            "method=paper&radius_scale=2.5&effects=ao,ground,bent_normals&up=z&angle-max=30\
             &plane-band=literal&device=cpu",
        )
        .unwrap();
        assert_eq!(cli, query);
        let o = cli.resolve().unwrap();
        assert_eq!(o.radius, Some(RadiusSpec::Scale(2.5)));
        assert!(o.effects.ground && o.effects.bent_normals && !o.effects.multibounce);
        assert_eq!(o.up, Some(UpAxis::Z));
        assert_eq!(o.paper.angle_max, AngleMax::Fixed(30.0));
    }

    #[test]
    fn bad_names_and_values_are_errors() {
        for (k, v) in [
            ("method", "magic"),
            ("effects", "ao,sparkles"),
            ("radius", "-1"),
            ("radius", "wide"),
            ("value", "1.5"),
            ("value", "x"),
            ("points", "-3"),
            ("angle-max", "steep"),
        ] {
            assert!(BakeParams::from_pairs([(k, v)]).is_err(), "{k}={v}");
        }
        let q = "radius=1&radius-scale=2";
        let p: BakeParams = serde_urlencoded::from_str(q).unwrap();
        assert_eq!(p.resolve().unwrap_err(), OptionError::BothRadii);
    }

    /// The names written by hand for the report (`name()`) are clap's and serde's.
    #[test]
    fn every_choice_has_one_name() {
        fn check<T: ValueEnum + Serialize>(name: impl Fn(&T) -> &'static str) {
            for v in T::value_variants() {
                let clap_name = v.to_possible_value().unwrap().get_name().to_string();
                let serde_name = serde_json::to_value(v).unwrap();
                assert_eq!(clap_name, name(v));
                assert_eq!(serde_name, name(v));
            }
        }
        check::<Method>(|m| m.name());
        check::<NormalsMode>(|m| m.name());
        check::<DeviceChoice>(|d| d.name());
        for e in Effect::ALL {
            assert_eq!(serde_json::to_value(e).unwrap(), e.name());
            assert!(e.name().parse::<Effects>().unwrap().has(e));
        }
    }

    /// The defaults and ranges the OpenAPI document states are the ones the code applies.
    #[test]
    fn the_documented_defaults_and_ranges_are_the_codes() {
        use utoipa::IntoParams;
        let params = serde_json::to_value(BakeParams::into_params(|| None)).unwrap();
        let schema = |name: &str| {
            let p = params
                .as_array()
                .unwrap()
                .iter()
                .find(|p| p["name"] == name);
            p.unwrap_or_else(|| panic!("no {name}"))["schema"].clone()
        };
        let defaults = BakeOptions::default();
        assert_eq!(schema("rays")["default"], DEFAULT_RAYS);
        assert_eq!(schema("sectors")["default"], DEFAULT_SECTORS);
        assert_eq!(schema("points")["default"], DEFAULT_MESH_POINTS);
        assert_eq!(schema("normals-k")["default"], defaults.normals_k);
        assert_eq!(schema("k-smallest")["maximum"], MAX_K_SMALLEST);
        assert_eq!(schema("value")["default"], f64::from(defaults.value));
        for (name, good, bad) in [
            ("rays", "65536", "65537"),
            ("sectors", "256", "257"),
            ("normals-k", "3", "2"),
            ("k-smallest", "16", "17"),
            ("value", "0", "-0.1"),
        ] {
            assert!(
                BakeParams::from_pairs([(name, good)]).is_ok(),
                "{name}={good}"
            );
            assert!(
                BakeParams::from_pairs([(name, bad)]).is_err(),
                "{name}={bad}"
            );
            let s = schema(name);
            assert!(
                s.get("minimum").is_some() || s.get("maximum").is_some(),
                "{name}: {s}"
            );
        }
    }

    #[test]
    fn names_are_the_flags() {
        let names = BakeParams::names();
        for n in [
            "method",
            "radius",
            "radius-scale",
            "effects",
            "k-smallest",
            "angle-max",
        ] {
            assert!(names.iter().any(|x| x == n), "{n} in {names:?}");
        }
        assert_eq!(names.len(), 18, "{names:?}");
    }
}
