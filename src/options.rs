//! Bake options by name: the CLI's flags and the HTTP API's query parameters are the same
//! names with the same meaning (SPEC sections 6 and 7), so both go through
//! [`BakeOptions::set`]. A bad name or value is a [`BakeError::BadOption`] (CLI error, HTTP 400).

use serde::{Deserialize, Serialize};

use crate::ao::paper::{AngleMax, PlaneBand};
use crate::ao::Method;
use crate::normals::NormalsMode;
use crate::plan::{BakeError, BakeOptions, RadiusSpec};

/// Extra effects beyond `ao` (SPEC section 8); each runs only when asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Effects {
    /// The mean unoccluded direction, written as `_BENT_NORMAL`.
    pub bent_normals: bool,
    /// A virtual infinite floor at the model's lowest point along the up axis.
    pub ground: bool,
    /// Brightening by the albedo from the input colours (Jimenez et al. 2016).
    pub multibounce: bool,
}

impl Effects {
    pub const NAMES: &'static str = "ao, bent_normals, ground, multibounce";

    /// Parses a comma-separated list; `ao` is always on and may be named.
    pub fn parse(list: &str) -> Result<Effects, BakeError> {
        let mut e = Effects::default();
        for name in list.split(',').map(str::trim) {
            match name {
                "" | "ao" => {}
                "bent_normals" => e.bent_normals = true,
                "ground" => e.ground = true,
                "multibounce" => e.multibounce = true,
                other => {
                    return Err(BakeError::BadOption(format!(
                        "unknown effect {other:?} (known: {})",
                        Effects::NAMES
                    )))
                }
            }
        }
        Ok(e)
    }

    /// The effects asked for, in the order their stages run.
    pub fn names(&self) -> Vec<&'static str> {
        let mut v = Vec::new();
        if self.bent_normals {
            v.push("bent_normals");
        }
        if self.ground {
            v.push("ground");
        }
        if self.multibounce {
            v.push("multibounce");
        }
        v
    }
}

/// The up axis (`--up`): where `ground` puts its floor. glTF's convention is +Y.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum UpAxis {
    #[default]
    Y,
    Z,
}

/// Where a bake runs (`--device`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// The GPU when one exists and the job is large enough to win, else the CPU.
    #[default]
    Auto,
    Cpu,
    Gpu,
}

/// `radius` and `radius-scale` both given (the CLI refuses the pair too).
fn both_radii() -> BakeError {
    BakeError::BadOption("radius and radius-scale cannot be given together".into())
}

fn bad(name: &str, value: &str, expected: &str) -> BakeError {
    BakeError::BadOption(format!("{name}: {value:?} is not {expected}"))
}

fn number<T: std::str::FromStr>(name: &str, value: &str, expected: &str) -> Result<T, BakeError> {
    value.trim().parse().map_err(|_| bad(name, value, expected))
}

impl BakeOptions {
    /// Every option name [`BakeOptions::set`] accepts (the CLI's long flags without `--`).
    pub const NAMES: &'static [&'static str] = &[
        "method",
        "radius",
        "radius-scale",
        "value",
        "points",
        "seed",
        "rays",
        "sectors",
        "normals",
        "normals-k",
        "effects",
        "up",
        "device",
        "plane-band",
        "angle-max",
        "k-smallest",
    ];

    /// Sets one option from its CLI name (`radius-scale` or `radius_scale`) and text value.
    /// Values are checked for form here and for range by [`BakeOptions::validate`].
    pub fn set(&mut self, name: &str, value: &str) -> Result<(), BakeError> {
        let key = name.replace('_', "-");
        let v = value.trim();
        match key.as_str() {
            "method" => {
                self.method = Method::parse(v)
                    .ok_or_else(|| bad(name, value, &format!("a method ({})", Method::NAMES)))?
            }
            "radius" => {
                let r = if v.eq_ignore_ascii_case("inf") || v.eq_ignore_ascii_case("infinity") {
                    f32::INFINITY
                } else {
                    number(name, value, "a number or inf")?
                };
                if matches!(self.radius, Some(RadiusSpec::Scale(_))) {
                    return Err(both_radii());
                }
                self.radius = Some(RadiusSpec::Absolute(r));
            }
            "radius-scale" => {
                if matches!(self.radius, Some(RadiusSpec::Absolute(_))) {
                    return Err(both_radii());
                }
                self.radius = Some(RadiusSpec::Scale(number(name, value, "a number")?))
            }
            "value" => self.value = number(name, value, "a number in [0, 1]")?,
            "points" => self.points = Some(number(name, value, "a point count")?),
            "seed" => self.seed = number(name, value, "an unsigned 64-bit integer")?,
            "rays" => self.rays = number(name, value, "a ray count")?,
            "sectors" => self.sectors = number(name, value, "a sector count")?,
            "normals" => {
                self.normals = NormalsMode::parse(v)
                    .ok_or_else(|| bad(name, value, "auto, keep, pca or paper"))?
            }
            "normals-k" => self.normals_k = number(name, value, "a neighbour count")?,
            "effects" => self.effects = Effects::parse(v)?,
            "up" => {
                self.up = match v.to_ascii_lowercase().as_str() {
                    "y" | "+y" => Some(UpAxis::Y),
                    "z" | "+z" => Some(UpAxis::Z),
                    // The input's axis (USD's upAxis), else Y: the default.
                    "auto" | "input" => None,
                    _ => return Err(bad(name, value, "y, z or auto")),
                }
            }
            "device" => {
                self.device = match v {
                    "auto" => DeviceChoice::Auto,
                    "cpu" => DeviceChoice::Cpu,
                    "gpu" => DeviceChoice::Gpu,
                    _ => return Err(bad(name, value, "auto, cpu or gpu")),
                }
            }
            "plane-band" => {
                self.paper.band = match v {
                    "radius" => PlaneBand::Radius,
                    "literal" => PlaneBand::Literal,
                    _ => return Err(bad(name, value, "radius or literal")),
                }
            }
            "angle-max" => {
                self.paper.angle_max = match v {
                    "data" => AngleMax::Data,
                    deg => AngleMax::Fixed(number(name, deg, "`data` or an angle in degrees")?),
                }
            }
            "k-smallest" => self.paper.k_smallest = number(name, value, "a count")?,
            _ => {
                return Err(BakeError::BadOption(format!(
                    "unknown option {name:?} (known: {})",
                    BakeOptions::NAMES.join(", ")
                )))
            }
        }
        Ok(())
    }

    /// Options from name/value pairs over the defaults, validated.
    pub fn from_pairs<'a>(
        pairs: impl IntoIterator<Item = (&'a str, &'a str)>,
    ) -> Result<BakeOptions, BakeError> {
        let mut opts = BakeOptions::default();
        for (k, v) in pairs {
            opts.set(k, v)?;
        }
        opts.validate()?;
        Ok(opts)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_bad_values_are_errors() {
        let o = BakeOptions::from_pairs([
            ("radius_scale", "2.5"),
            ("value", "0.5"),
            ("effects", "ao,ground"),
            ("up", "z"),
            ("angle-max", "30"),
        ])
        .unwrap();
        assert_eq!(o.radius, Some(RadiusSpec::Scale(2.5)));
        assert!(o.effects.ground && !o.effects.bent_normals);
        assert_eq!(o.up, Some(UpAxis::Z));
        assert_eq!(o.paper.angle_max, AngleMax::Fixed(30.0));
        for (k, v) in [
            ("method", "magic"),
            ("effects", "ao,sparkles"),
            ("radius", "-1"),
            ("value", "1.5"),
            ("value", "x"),
            ("colour", "red"),
            ("points", "-3"),
        ] {
            let e = BakeOptions::from_pairs([(k, v)]).unwrap_err();
            assert!(matches!(e, BakeError::BadOption(_)), "{k}={v}: {e}");
        }
    }

    /// Regression: the HTTP API took `radius` and `radius-scale` together (the last one
    /// won) where the CLI refuses the pair.
    #[test]
    fn radius_and_radius_scale_together_are_refused() {
        for pairs in [
            [("radius", "1"), ("radius-scale", "2")],
            [("radius_scale", "2"), ("radius", "inf")],
        ] {
            let e = BakeOptions::from_pairs(pairs).unwrap_err();
            assert!(matches!(e, BakeError::BadOption(_)), "{pairs:?}: {e}");
        }
        // Either alone, or the same one twice, is fine.
        assert!(BakeOptions::from_pairs([("radius", "1"), ("radius", "2")]).is_ok());
    }
}
