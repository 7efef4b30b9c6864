//! How a running bake reports progress and learns that it should stop.
//!
//! The CLI shows a bar; the service (later) fills a job's `progress` and sets a cancel flag.
//! Estimators call [`Observer::progress`] between chunks of work and stop with
//! `Cancelled` when [`Observer::cancelled`] turns true.

use std::sync::atomic::{AtomicBool, Ordering};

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
