//! How a running bake reports progress and learns that it should stop.
//!
//! The CLI shows a bar; the service (later) fills a job's `progress` and sets a cancel flag.
//! Estimators call [`Observer::progress`] between chunks of work and stop with
//! `Cancelled` when [`Observer::cancelled`] turns true.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

use crate::stage::StageName;

/// Receives stage starts and progress; may ask the bake to stop.
pub trait Observer: Sync {
    /// A stage of the plan starts.
    fn stage(&self, _name: StageName) {}
    /// Fraction (0..=1) of the current stage done.
    fn progress(&self, _fraction: f32) {}
    /// True when the bake should stop as soon as possible.
    fn cancelled(&self) -> bool {
        false
    }
}

/// Observes nothing and never cancels.
#[derive(Debug, Default, Clone, Copy)]
pub struct Silent;

impl Observer for Silent {}

/// An observer that only carries a cancel flag.
#[derive(Debug, Default)]
pub struct CancelFlag(pub AtomicBool);

impl Observer for CancelFlag {
    fn cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// Rough share of a bake's time per stage, so overall progress moves steadily; the plan skips
/// stages it does not need, which only makes progress jump, never go back.
pub fn stage_share(name: StageName) -> f32 {
    match name {
        StageName::Decode | StageName::Sample | StageName::Encode => 0.05,
        StageName::Index => 0.1,
        StageName::Normals => 0.3,
        StageName::Ao => 0.45,
        StageName::Effect(_) => 0.05,
    }
}

/// A whole bake's progress in [0, 0.99] from its stages' starts and their own fractions (the
/// last hundredth is the caller's, once the result is there).
#[derive(Debug, Default)]
pub struct Overall {
    /// (progress at the start of the current stage, share of the current stage).
    stage: Mutex<(f32, f32)>,
}

impl Overall {
    /// A stage starts: the progress so far.
    pub fn stage(&self, name: StageName) -> f32 {
        let mut st = self.stage.lock().unwrap_or_else(|e| e.into_inner());
        let start = (st.0 + st.1).min(0.99);
        *st = (start, stage_share(name));
        start
    }

    /// The current stage is `fraction` done: the progress of the whole bake.
    pub fn at(&self, fraction: f32) -> f32 {
        let (start, share) = *self.stage.lock().unwrap_or_else(|e| e.into_inner());
        (start + share * fraction.clamp(0.0, 1.0)).min(0.99)
    }
}
