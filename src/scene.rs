//! The in-memory scene every reader produces and every stage consumes.
//!
//! Positions arrive in f64 world coordinates and are recentred on the bounding-box centre before
//! they become f32: a scan at 1e6 m keeps millimetres, and the offset travels to the output (the
//! glTF node translation) so nothing is moved in world space.

use glam::{DVec3, Vec3, Vec4};
use serde::{Deserialize, Serialize};

/// Errors found while assembling a scene from decoded data.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SceneError {
    #[error("the model has no points")]
    Empty,
    #[error("point {index} has a non-finite coordinate ({value})")]
    NonFinitePosition { index: usize, value: String },
    #[error(
        "the model spans {extent:e} units, more than the {MAX_EXTENT:e} whose squared distances \
         f32 can hold"
    )]
    TooLarge { extent: f64 },
    #[error("triangle {triangle} refers to vertex {vertex}, but the model has {count} vertices")]
    IndexOutOfRange {
        triangle: usize,
        vertex: u64,
        count: usize,
    },
    #[error("{attribute} has {got} entries for {expected} points")]
    AttributeLength {
        attribute: &'static str,
        got: usize,
        expected: usize,
    },
}

/// The largest extent of a model along an axis. Every stage measures in f32 relative to the
/// model's centre, with squared distances: past about 1.8e19 those overflow (found with a
/// cloud spanning 6e38: the grid's cell count overflowed and the bake panicked). 1e18 leaves
/// room for sums of squares; a scan in metres of the solar system's size is still 1e13.
pub const MAX_EXTENT: f64 = 1e18;

/// An up axis: where the `ground` effect puts its floor. glTF's convention is +Y; USD declares
/// one (`upAxis`), and the geospatial formats are Z up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum UpAxis {
    #[default]
    Y,
    Z,
}

impl UpAxis {
    /// The axis as a unit vector.
    pub fn vector(self) -> Vec3 {
        match self {
            UpAxis::Y => Vec3::Y,
            UpAxis::Z => Vec3::Z,
        }
    }
}

/// Points (and, for a mesh, the triangles over them) with optional per-vertex attributes.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// World position of local (0, 0, 0): add it to `positions` to get input coordinates.
    pub origin: DVec3,
    /// Vertex (or point) positions relative to `origin`.
    pub positions: Vec<Vec3>,
    /// Per-vertex normals as given by the input (not necessarily unit length; may contain zeros).
    pub normals: Option<Vec<Vec3>>,
    /// Per-vertex linear RGBA colours.
    pub colors: Option<Vec<Vec4>>,
    /// Triangles as vertex indices; empty for a point cloud.
    pub triangles: Vec<[u32; 3]>,
    /// The up axis the input declares (USD's `upAxis`), when it declares one: the ground
    /// effect follows it unless the bake's options name one.
    pub up: Option<UpAxis>,
    /// Per point, the position (relative to `origin`) of the scanner that saw it, when the
    /// input knows it (E57 poses): estimated normals are turned toward it.
    pub viewpoints: Option<Vec<Vec3>>,
    /// Metres per unit of the input's coordinates, when it declares them (USD's
    /// `metersPerUnit`): a USD output declares the same, since positions keep their units.
    pub meters_per_unit: Option<f64>,
    /// A LAS/LAZ input's own point records, one per point in order, so that a LAS/LAZ output
    /// writes every dimension back as it was; `None` for every other input.
    pub las: Option<Box<LasSource>>,
}

/// The point records of a LAS or LAZ input as the file held them (decompressed), and what of
/// its header a LAS/LAZ output needs to write them back unchanged: the records keep every
/// dimension (intensity, returns, classification, GPS time, RGB, NIR, waveform, extra bytes)
/// bit for bit, and the scale and offset keep the integer coordinates exact.
///
/// Memory: the records are a second copy of the scan beside the decoded positions and colours,
/// `record_len` bytes per point (20 to 67 for the standard formats, plus the extra bytes),
/// about doubling what a big scan takes. They are kept in the file's own packed layout, the
/// most compact form the `las` crate reads and writes (a `las::Point` per point would take
/// over 100 bytes and a heap allocation for its extra bytes).
#[derive(Clone, PartialEq)]
pub struct LasSource {
    /// The point data record format, 0 to 10 (uncompressed numbering).
    pub format: u8,
    /// Bytes per record: the format's own ([`las_record_len`]) plus the extra bytes.
    pub record_len: u16,
    /// The header's scale per axis (x, y, z).
    pub scale: [f64; 3],
    /// The header's offset per axis.
    pub offset: [f64; 3],
    /// The header's global encoding bits (bit 0: GPS time is standard, not week time; bit 4:
    /// the CRS is WKT).
    pub global_encoding: u16,
    pub file_source_id: u16,
    /// The data of the EXTRA_BYTES VLR (LASF_Spec, record 4): 192 bytes per described extra
    /// dimension; empty when the input has none.
    pub extra_bytes_vlr: Vec<u8>,
    /// Every other VLR and EVLR (the CRS, ...), except laszip's and COPC's, which describe a
    /// compressed layout the output does not keep.
    pub vlrs: Vec<LasVlr>,
    /// The records, `record_len` bytes each, in file order.
    pub records: Vec<u8>,
}

/// A variable length record of a LAS header, kept as the input had it.
#[derive(Debug, Clone, PartialEq)]
pub struct LasVlr {
    /// At most 16 bytes.
    pub user_id: String,
    pub record_id: u16,
    /// At most 32 bytes.
    pub description: String,
    /// An EVLR (after the points) rather than a VLR (before them).
    pub extended: bool,
    pub data: Vec<u8>,
}

impl LasSource {
    /// The number of records held (0 when `record_len` is 0).
    pub fn len(&self) -> usize {
        self.records
            .len()
            .checked_div(usize::from(self.record_len))
            .unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// The extra bytes at the end of each record.
    pub fn extra_bytes(&self) -> u16 {
        las_record_len(self.format).map_or(0, |base| self.record_len.saturating_sub(base))
    }
}

impl std::fmt::Debug for LasSource {
    /// The records are the whole scan: only their count is printed.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LasSource")
            .field("format", &self.format)
            .field("record_len", &self.record_len)
            .field("scale", &self.scale)
            .field("offset", &self.offset)
            .field("global_encoding", &self.global_encoding)
            .field("extra_bytes_vlr", &self.extra_bytes_vlr.len())
            .field("vlrs", &self.vlrs.len())
            .field("records", &self.len())
            .finish()
    }
}

/// The record length of LAS point data format `format` without extra bytes (LAS 1.4 R15,
/// the point format tables), or `None` for a format number past 10.
pub fn las_record_len(format: u8) -> Option<u16> {
    [20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67]
        .get(usize::from(format))
        .copied()
}

impl Scene {
    /// Validates decoded data and recentres it.
    ///
    /// Rejects non-finite coordinates, out-of-range indices and attributes of the wrong length,
    /// so that no later stage ever sees a NaN or indexes out of bounds.
    pub fn from_world(
        world: Vec<DVec3>,
        normals: Option<Vec<Vec3>>,
        colors: Option<Vec<Vec4>>,
        triangles: Vec<[u64; 3]>,
    ) -> Result<Scene, SceneError> {
        if world.is_empty() {
            return Err(SceneError::Empty);
        }
        if let Some((index, p)) = world.iter().enumerate().find(|(_, p)| !p.is_finite()) {
            return Err(SceneError::NonFinitePosition {
                index,
                value: format!("{} {} {}", p.x, p.y, p.z),
            });
        }
        let count = world.len();
        for (attribute, len) in [
            ("normals", normals.as_ref().map(Vec::len)),
            ("colors", colors.as_ref().map(Vec::len)),
        ] {
            if let Some(got) = len {
                if got != count {
                    return Err(SceneError::AttributeLength {
                        attribute,
                        got,
                        expected: count,
                    });
                }
            }
        }
        let mut tris = Vec::with_capacity(triangles.len());
        for (t, tri) in triangles.iter().enumerate() {
            for &v in tri {
                if v >= count as u64 {
                    return Err(SceneError::IndexOutOfRange {
                        triangle: t,
                        vertex: v,
                        count,
                    });
                }
            }
            tris.push([tri[0] as u32, tri[1] as u32, tri[2] as u32]);
        }
        let (lo, hi) = world.iter().fold(
            (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)),
            |(lo, hi), p| (lo.min(*p), hi.max(*p)),
        );
        let origin = Scene::origin_of(lo, hi)?;
        let positions = world.iter().map(|p| (*p - origin).as_vec3()).collect();
        // Normals and colours from files may hold NaN; a NaN normal is as good as none (it is
        // re-estimated), a NaN colour becomes white, so neither can reach the output.
        let normals = normals.map(|ns| ns.into_iter().map(clean_normal).collect());
        let colors = colors.map(|cs| cs.into_iter().map(clean_color).collect());
        Ok(Scene {
            origin,
            positions,
            normals,
            colors,
            triangles: tris,
            up: None,
            viewpoints: None,
            meters_per_unit: None,
            las: None,
        })
    }

    /// The origin [`Scene::from_world`] recentres points of bounds `[lo, hi]` about (the box's
    /// centre), or why it refuses them.
    pub fn origin_of(lo: DVec3, hi: DVec3) -> Result<DVec3, SceneError> {
        let extent = (hi - lo).max_element();
        if extent > MAX_EXTENT {
            return Err(SceneError::TooLarge { extent });
        }
        Ok((lo + hi) * 0.5)
    }

    /// True when the scene is a triangle mesh (it will be sampled into points).
    pub fn is_mesh(&self) -> bool {
        !self.triangles.is_empty()
    }

    /// Number of vertices (points for a point cloud).
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// Never true for a scene built by [`Scene::from_world`].
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }
}

/// Converts an sRGB-encoded channel in [0, 1] to linear light (PLY and OBJ colours are sRGB;
/// glTF's COLOR_0 is linear).
pub fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// A normal from a file as a scene keeps it: a NaN or infinite one is as good as none (zero,
/// re-estimated), so it cannot reach the output.
pub fn clean_normal(n: Vec3) -> Vec3 {
    if n.is_finite() {
        n
    } else {
        Vec3::ZERO
    }
}

/// A colour from a file as a scene keeps it: clamped to [0, 1], white where not finite.
pub fn clean_color(c: Vec4) -> Vec4 {
    if c.is_finite() {
        c.clamp(Vec4::ZERO, Vec4::ONE)
    } else {
        Vec4::ONE
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recentres_far_coordinates_without_losing_millimetres() {
        let world = vec![
            DVec3::new(1.0e6, 2.0e6, 10.0),
            DVec3::new(1.0e6 + 0.001, 2.0e6, 10.0),
        ];
        let scene = Scene::from_world(world, None, None, vec![]).unwrap();
        let d = scene.positions[1] - scene.positions[0];
        assert!((d.x - 0.001).abs() < 1e-7, "{d}");
        assert!((scene.origin - DVec3::new(1.0e6 + 0.0005, 2.0e6, 10.0)).length() < 1e-9);
    }

    /// Regression: a cloud spanning 6e38 is finite in f64 and f32, but its squared distances
    /// are not: the grid's cell count overflowed and the bake panicked.
    #[test]
    fn a_model_wider_than_f32_squares_is_refused() {
        let wide = vec![DVec3::new(-3e38, 0.0, 0.0), DVec3::new(3e38, 0.0, 0.0)];
        assert!(matches!(
            Scene::from_world(wide, None, None, vec![]),
            Err(SceneError::TooLarge { .. })
        ));
        let far_but_small = vec![DVec3::new(1e30, 0.0, 0.0), DVec3::new(1e30, 1.0, 0.0)];
        let big_but_fine = vec![DVec3::ZERO, DVec3::splat(MAX_EXTENT)];
        for ok in [far_but_small, big_but_fine] {
            assert!(Scene::from_world(ok, None, None, vec![]).is_ok());
        }
    }

    #[test]
    fn rejects_nan_and_bad_indices() {
        let nan = vec![DVec3::new(0.0, f64::NAN, 0.0)];
        assert!(matches!(
            Scene::from_world(nan, None, None, vec![]),
            Err(SceneError::NonFinitePosition { index: 0, .. })
        ));
        let pts = vec![DVec3::ZERO; 3];
        assert!(matches!(
            Scene::from_world(pts, None, None, vec![[0, 1, 3]]),
            Err(SceneError::IndexOutOfRange { vertex: 3, .. })
        ));
        assert_eq!(
            Scene::from_world(vec![], None, None, vec![]),
            Err(SceneError::Empty)
        );
    }
}
