//! The owned attributes of a baked point set, for the writers' tests: each test fills them
//! and borrows a [`PointAsset`] of them.

use glam::{DVec3, Vec3, Vec4};
use serde_json::Value;

use crate::io::{PointAsset, WriteOptions};
use crate::scene::UpAxis;

pub(crate) struct Data {
    pub(crate) positions: Vec<Vec3>,
    pub(crate) normals: Vec<Vec3>,
    pub(crate) colors: Vec<Vec4>,
    pub(crate) ao: Vec<f32>,
    pub(crate) extras: Value,
}

impl Data {
    /// The asset of these attributes, without bent normals, with the default write options.
    pub(crate) fn asset(&self, origin: DVec3, up: UpAxis) -> PointAsset<'_> {
        PointAsset {
            origin,
            positions: &self.positions,
            normals: &self.normals,
            colors: &self.colors,
            ao: &self.ao,
            bent_normals: None,
            up,
            extras: &self.extras,
            write: WriteOptions::default(),
        }
    }
}
