//! The names of a bake's stages (SPEC section 8), shared by the plan that runs them, the
//! observers that watch them and the reports that list them.

use serde::{Deserialize, Serialize};

/// A stage of the plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageName {
    Decode,
    Sample,
    Normals,
    Index,
    Ao,
    Effect(Effect),
    Encode,
}

impl StageName {
    pub fn as_str(self) -> &'static str {
        match self {
            StageName::Decode => "decode",
            StageName::Sample => "sample",
            StageName::Normals => "normals",
            StageName::Index => "index",
            StageName::Ao => "ao",
            StageName::Effect(e) => e.name(),
            StageName::Encode => "encode",
        }
    }
}

impl StageName {
    /// The stage of [`StageName::as_str`]'s name.
    pub fn from_name(name: &str) -> Option<StageName> {
        let fixed = [
            StageName::Decode,
            StageName::Sample,
            StageName::Normals,
            StageName::Index,
            StageName::Ao,
            StageName::Encode,
        ];
        let effects = Effect::ALL.map(StageName::Effect);
        fixed
            .into_iter()
            .chain(effects)
            .find(|s| s.as_str() == name)
    }
}

impl std::fmt::Display for StageName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// An extra effect: a stage of its own, run only when asked for, in this order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Effect {
    BentNormals,
    Ground,
    Multibounce,
}

impl Effect {
    /// Every effect, in the order their stages run.
    pub const ALL: [Effect; 3] = [Effect::BentNormals, Effect::Ground, Effect::Multibounce];

    pub fn name(self) -> &'static str {
        match self {
            Effect::BentNormals => "bent_normals",
            Effect::Ground => "ground",
            Effect::Multibounce => "multibounce",
        }
    }
}
