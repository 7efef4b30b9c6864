//! USD output (`.usda`, `.usdc`, `.usdz`) through the pure-Rust `openusd` crate.
//!
//! One layer with one `def Points "aobake"` prim, the layer's `defaultPrim`:
//! - `double3 xformOp:translate` = the asset's origin (in f64, so a georeferenced cloud keeps
//!   its precision: world = translate + points), `uniform token[] xformOpOrder`;
//! - `point3f[] points` (relative to the origin), `normal3f[] normals` (unit);
//! - `float[] widths` (vertex): each point's nearest-neighbour distance, capped at 4 times
//!   the median spacing (an isolated point does not become a huge disk), the median where a
//!   point has no neighbour at a positive distance;
//! - `color3f[] primvars:displayColor` (vertex): the baked linear colour (input colour times
//!   the brightness), as glTF's `COLOR_0`;
//! - `float[] primvars:ao` (vertex): the AO before `value`, as glTF's `_AO`; and
//!   `normal3f[] primvars:aobake:bentNormal` (vertex) with the `bent_normals` effect;
//! - `customData = { string aobake = "<report JSON>" }` on the prim: method, parameters and
//!   the stage report, as glTF's `extras.aobake`.
//!
//! - `float3[] extent`: the bounds of `points` each grown by half its width, as usd-core's
//!   `UsdGeom.Points.ComputeExtent` gives them. An extent lives in the prim's own space, before
//!   its `xformOp`s: the bounds of the points as written, the translate then carries it (and
//!   them) to the world.
//!
//! The layer declares `upAxis` ([`PointAsset::up`]: the bake's `--up`, else the input's, else Y)
//! and `metersPerUnit`: positions keep the input's units, so the input's own (a USD input's
//! `metersPerUnit`, [`crate::scene::Scene::meters_per_unit`]), else glTF's metre
//! ([`METERS_PER_UNIT`]).
//! Without it usd-core's `usdGeomValidators:StageMetadataChecker` reports an error and tools
//! fall back to USD's centimetre (Blender imports the points at 1/100 scale). `.usdz` packages the
//! text layer as `aobake.usda`, stored (uncompressed) and 64-byte aligned as the USDZ spec
//! asks.
//!
//! No `.usdc` output: the crate files openusd 0.6 writes lose their prim and property
//! children when Pixar's USD (usd-core 26.11) reads them (the prim is there, but no stage
//! lists it), so we would hand users a file their tools show as empty. `.usda` and `.usdz`
//! are checked value by value against usd-core in tests/formats.rs.

use std::collections::HashMap;
use std::io::Cursor;

use glam::Vec3;
use openusd::gf;
use openusd::sdf::{self, ChildrenKey, FieldKey, SpecType, Specifier, Value, Variability};

use crate::index::spacing;
use crate::io::{InputData, PointAsset};
use crate::scene::UpAxis;

/// The prim's name.
pub const PRIM: &str = "aobake";

/// The layer's `metersPerUnit` when the input declares none: glTF's metre.
pub const METERS_PER_UNIT: f64 = 1.0;

#[derive(Debug, thiserror::Error)]
pub enum UsdWriteError {
    #[error("USD output: {0}")]
    Invalid(String),
    #[error("USD output: {0}")]
    Write(String),
}

/// The encoding to produce.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Text,
    Package,
}

fn write_err(e: impl std::fmt::Display) -> UsdWriteError {
    UsdWriteError::Write(e.to_string())
}

/// Encodes a baked point set as a USD layer or package, in the input's unit when it declared
/// one.
pub fn write(
    asset: &PointAsset<'_>,
    kind: Kind,
    input: &InputData<'_>,
) -> Result<Vec<u8>, UsdWriteError> {
    let data = layer(asset, input.meters_per_unit.unwrap_or(METERS_PER_UNIT))?;
    let mut text = Vec::new();
    openusd::usda::TextWriter::write(&data, &mut text).map_err(write_err)?;
    match kind {
        Kind::Text => Ok(text),
        Kind::Package => {
            let mut archive = openusd::usdz::ArchiveWriter::new(Cursor::new(Vec::new()));
            archive.add_layer("aobake.usda", &text).map_err(write_err)?;
            Ok(archive.finish().map_err(write_err)?.into_inner())
        }
    }
}

/// Per-point widths: the nearest-neighbour distance, capped at 4 median spacings.
pub fn widths(positions: &[Vec3]) -> Vec<f32> {
    let fallback = || {
        let d = crate::geometry::diagonal(positions);
        if d > 0.0 && d.is_finite() {
            d * 1e-3
        } else {
            1.0
        }
    };
    let Ok(grid) = spacing::knn_grid(positions, 4) else {
        return vec![fallback(); positions.len()];
    };
    let median = spacing::median_spacing(positions, &grid).unwrap_or_else(fallback);
    use rayon::prelude::*;
    positions
        .par_iter()
        .map(|p| {
            let mut out = Vec::with_capacity(1);
            grid.knn(*p, 1, 0.0, &mut out);
            match out.first() {
                Some((d2, _)) if *d2 > 0.0 && d2.is_finite() => d2.sqrt().min(4.0 * median),
                _ => median,
            }
        })
        .collect()
}

fn up_axis(asset: &PointAsset<'_>) -> &'static str {
    match asset.up {
        UpAxis::Z => "Z",
        UpAxis::Y => "Y",
    }
}

/// The extent of points drawn as disks of `widths`: each point's bounds grown by half its
/// width, the way `UsdGeomPoints::ComputeExtent` computes it (in f32).
pub fn extent(positions: &[Vec3], widths: &[f32]) -> [Vec3; 2] {
    positions.iter().zip(widths).fold(
        [Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)],
        |[lo, hi], (p, w)| {
            let r = Vec3::splat(w * 0.5);
            [lo.min(*p - r), hi.max(*p + r)]
        },
    )
}

fn vec3f(v: Vec3) -> gf::Vec3f {
    gf::Vec3f {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

fn layer(asset: &PointAsset<'_>, meters_per_unit: f64) -> Result<sdf::Data, UsdWriteError> {
    if let Some(why) = asset.shape_error() {
        return Err(UsdWriteError::Invalid(why));
    }
    if !asset.origin.is_finite() || asset.positions.iter().any(|p| !p.is_finite()) {
        return Err(UsdWriteError::Invalid(
            "a position or the origin is not finite".into(),
        ));
    }
    let path = |s: &str| sdf::path(s).map_err(write_err);
    let mut data = sdf::Data::new();
    let root = data.create_spec(sdf::Path::abs_root(), SpecType::PseudoRoot);
    root.add(
        ChildrenKey::PrimChildren.as_str(),
        Value::TokenVec(vec![PRIM.into()]),
    );
    root.add(FieldKey::DefaultPrim.as_str(), Value::Token(PRIM.into()));
    root.add("upAxis", Value::Token(up_axis(asset).into()));
    root.add("metersPerUnit", Value::Double(meters_per_unit));
    root.add(
        FieldKey::Documentation.as_str(),
        Value::String(concat!("aobake ", env!("CARGO_PKG_VERSION")).into()),
    );

    let prim_path = path(&format!("/{PRIM}"))?;
    let widths = widths(asset.positions);
    let [lo, hi] = extent(asset.positions, &widths);
    let mut props: Vec<(&str, &str, Value, Option<&str>, bool)> = vec![
        (
            "xformOp:translate",
            "double3",
            Value::Vec3d(gf::Vec3d {
                x: asset.origin.x,
                y: asset.origin.y,
                z: asset.origin.z,
            }),
            None,
            false,
        ),
        (
            "xformOpOrder",
            "token[]",
            Value::TokenVec(vec!["xformOp:translate".into()]),
            None,
            true,
        ),
        (
            "points",
            "point3f[]",
            Value::Vec3fVec(asset.positions.iter().map(|p| vec3f(*p)).collect()),
            None,
            false,
        ),
        (
            "normals",
            "normal3f[]",
            Value::Vec3fVec(
                asset
                    .normals
                    .iter()
                    .map(|v| vec3f(super::unit_normal(*v)))
                    .collect(),
            ),
            Some("vertex"),
            false,
        ),
        (
            "extent",
            "float3[]",
            Value::Vec3fVec(vec![vec3f(lo), vec3f(hi)]),
            None,
            false,
        ),
        (
            "widths",
            "float[]",
            Value::FloatVec(widths),
            Some("vertex"),
            false,
        ),
        (
            "primvars:displayColor",
            "color3f[]",
            Value::Vec3fVec(
                asset
                    .colors
                    .iter()
                    .map(|c| {
                        let c = if c.is_finite() {
                            c.truncate().clamp(Vec3::ZERO, Vec3::ONE)
                        } else {
                            Vec3::ONE
                        };
                        vec3f(c)
                    })
                    .collect(),
            ),
            Some("vertex"),
            false,
        ),
        (
            "primvars:ao",
            "float[]",
            Value::FloatVec(
                asset
                    .ao
                    .iter()
                    .map(|a| {
                        if a.is_finite() {
                            a.clamp(0.0, 1.0)
                        } else {
                            1.0
                        }
                    })
                    .collect(),
            ),
            Some("vertex"),
            false,
        ),
    ];
    if let Some(bent) = asset.bent_normals {
        props.push((
            "primvars:aobake:bentNormal",
            "normal3f[]",
            Value::Vec3fVec(bent.iter().map(|v| vec3f(super::unit_normal(*v))).collect()),
            Some("vertex"),
            false,
        ));
    }
    let report = serde_json::to_string(asset.extras).map_err(write_err)?;
    let prim = data.create_spec(prim_path.clone(), SpecType::Prim);
    prim.add(
        FieldKey::Specifier.as_str(),
        Value::Specifier(Specifier::Def),
    );
    prim.add(FieldKey::TypeName.as_str(), Value::Token("Points".into()));
    prim.add(
        FieldKey::CustomData.as_str(),
        Value::Dictionary(HashMap::from([(
            "aobake".to_string(),
            Value::String(report),
        )])),
    );
    prim.add(
        ChildrenKey::PropertyChildren.as_str(),
        Value::TokenVec(props.iter().map(|p| p.0.into()).collect()),
    );
    for (name, ty, value, interpolation, uniform) in props {
        let attr_path = prim_path.append_property(name).map_err(write_err)?;
        let spec = data.create_spec(attr_path, SpecType::Attribute);
        spec.add(FieldKey::TypeName.as_str(), Value::Token(ty.into()));
        spec.add(FieldKey::Default.as_str(), value);
        if uniform {
            spec.add(
                FieldKey::Variability.as_str(),
                Value::Variability(Variability::Uniform),
            );
        }
        if let Some(i) = interpolation {
            spec.add("interpolation", Value::Token(i.into()));
        }
    }
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DVec3, Vec4};

    #[test]
    fn written_usd_reads_back_through_our_reader() {
        let positions = vec![
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(0.001, 0.0, 0.0),
            Vec3::new(0.0, 0.002, 0.0),
        ];
        let normals = vec![Vec3::Z; 3];
        let colors = vec![Vec4::new(0.5, 0.25, 1.0, 1.0); 3];
        let ao = vec![0.5, 0.25, 1.0];
        let extras = serde_json::json!({"method": "paper", "params": {"up": "z"}});
        let asset = PointAsset {
            origin: DVec3::new(1.0e6, 2.0e6, 3.0),
            positions: &positions,
            normals: &normals,
            colors: &colors,
            ao: &ao,
            bent_normals: None,
            extras: &extras,
            up: crate::scene::UpAxis::Z,
            write: crate::io::WriteOptions::default(),
        };
        for (kind, read_kind) in [
            (Kind::Text, crate::io::usd_in::Kind::Text),
            (Kind::Package, crate::io::usd_in::Kind::Package),
        ] {
            let bytes = write(&asset, kind, &InputData::default()).unwrap();
            if kind == Kind::Text {
                let text = String::from_utf8_lossy(&bytes);
                assert!(text.contains("metersPerUnit = 1"), "{text}");
                assert!(text.contains("float3[] extent = [("), "{text}");
            }
            let s = crate::io::usd_in::read(&bytes, read_kind).unwrap();
            assert_eq!(s.len(), 3);
            let w = s.origin + s.positions[1].as_dvec3();
            assert!(
                (w - DVec3::new(1.0e6 + 0.001, 2.0e6, 3.0)).length() < 1e-6,
                "{w}"
            );
            assert_eq!(
                s.colors.as_ref().unwrap()[0],
                Vec4::new(0.5, 0.25, 1.0, 1.0)
            );
            assert_eq!(s.up, Some(crate::scene::UpAxis::Z));
            assert_eq!(s.meters_per_unit, Some(1.0));
            // A unit the input declared is kept: positions keep the input's units.
            let in_cm = InputData {
                meters_per_unit: Some(0.01),
                ..InputData::default()
            };
            let bytes = write(&asset, kind, &in_cm).unwrap();
            let s = crate::io::usd_in::read(&bytes, read_kind).unwrap();
            assert_eq!(s.meters_per_unit, Some(0.01));
        }
        let w = widths(&positions);
        assert!(
            (w[0] - 0.001).abs() < 1e-6 && (w[2] - 0.002).abs() < 1e-6,
            "{w:?}"
        );
        let [lo, hi] = extent(&positions, &w);
        assert!(
            (lo - Vec3::new(-0.001, -0.0005, -0.001))
                .abs()
                .max_element()
                < 1e-6,
            "{lo}"
        );
        assert!(
            (hi - Vec3::new(0.0015, 0.003, 0.001)).abs().max_element() < 1e-6,
            "{hi}"
        );
    }
}
