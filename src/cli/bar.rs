//! Progress on stderr, only when stderr is a terminal: one bar over a bake's stages (elapsed
//! time and an estimate), or one over the models of a batch.

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressStyle};

use aobake::plan::StageName;
use aobake::progress::{Observer, Overall};

/// Thousandths of the whole bake.
const STEPS: u64 = 1000;

fn styled(template: &str, len: u64) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// One bake's progress across all its stages, decode to encode.
pub struct StageBar {
    bar: ProgressBar,
    overall: Overall,
}

impl StageBar {
    /// A bar when stderr is a terminal and `quiet` is off.
    pub fn on_terminal(quiet: bool) -> Option<StageBar> {
        (!quiet && std::io::stderr().is_terminal()).then(|| StageBar {
            bar: styled(
                "{msg:>12} [{bar:40}] {percent:>3}% {elapsed_precise} (eta {eta})",
                STEPS,
            ),
            overall: Overall::default(),
        })
    }

    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

impl Observer for StageBar {
    fn stage(&self, name: StageName) {
        self.bar.set_message(name.as_str());
        self.bar.set_position(position(self.overall.stage(name)));
    }

    fn progress(&self, fraction: f32) {
        self.bar.set_position(position(self.overall.at(fraction)));
    }
}

fn position(fraction: f32) -> u64 {
    (fraction.clamp(0.0, 1.0) * STEPS as f32) as u64
}

/// A batch's progress: models done of all.
pub fn files_bar(quiet: bool, files: usize) -> Option<ProgressBar> {
    (!quiet && std::io::stderr().is_terminal()).then(|| {
        styled(
            "{pos:>5}/{len} models [{bar:40}] {elapsed_precise} (eta {eta})",
            files as u64,
        )
    })
}
