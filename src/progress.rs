//! Progress of long work on a terminal: items done, rate and time left, on stderr.
//!
//! The library's long loops (bench groups, simulated trials, reconstructed scenes, generated
//! grasps, training steps) report through [`Progress`]; whether anything is drawn is the binary's
//! choice, made once with [`enable`]: `vm-engine` enables it when stderr is a terminal and
//! `--quiet` was not given. Off (the default, and always for library users and tests), a
//! [`Progress`] is a no-op, so a log or a CI console never holds progress lines or the cursor
//! movements that draw them.
//!
//! Lines a command prints while a bar is drawn go through [`Progress::println`], which puts them
//! above the bar instead of through it (and to stderr as usual when nothing is drawn).

use std::sync::atomic::{AtomicBool, Ordering};

static ENABLED: AtomicBool = AtomicBool::new(false);

/// Turns drawing on or off for every [`Progress`] made afterwards.
pub fn enable(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

/// Whether [`Progress`] bars are drawn.
pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// One bar: `total` items of `unit` (e.g. `trials`) under a short `label`. Cheap to share
/// between threads (`&Progress` is enough to advance it). Cleared when dropped.
#[derive(Debug)]
pub struct Progress {
    bar: Option<indicatif::ProgressBar>,
}

impl Progress {
    /// A bar of `total` items; hidden unless [`enable`]d.
    pub fn new(label: &str, total: u64, unit: &str) -> Progress {
        if !enabled() {
            return Progress { bar: None };
        }
        let bar = indicatif::ProgressBar::with_draw_target(Some(total), indicatif::ProgressDrawTarget::stderr());
        let template = format!("{{prefix}} {{msg}} [{{bar:24}}] {{pos}}/{{len}} {unit}, {{rate}}, {{eta}} left");
        if let Ok(style) = indicatif::ProgressStyle::with_template(&template) {
            let rate = |state: &indicatif::ProgressState, out: &mut dyn std::fmt::Write| {
                let _ = write!(out, "{:.1}/s", state.per_sec());
            };
            bar.set_style(style.with_key("rate", rate).progress_chars("=> "));
        }
        bar.set_prefix(label.to_string());
        Progress { bar: Some(bar) }
    }

    /// A bar that never draws, for callers that report elsewhere.
    pub fn hidden() -> Progress {
        Progress { bar: None }
    }

    /// `n` more items done.
    pub fn inc(&self, n: u64) {
        if let Some(bar) = &self.bar {
            bar.inc(n);
        }
    }

    /// `done` items done in all.
    pub fn set_position(&self, done: u64) {
        if let Some(bar) = &self.bar {
            bar.set_position(done);
        }
    }

    /// A short note after the counts (the item now running).
    pub fn set_message(&self, message: impl Into<String>) {
        if let Some(bar) = &self.bar {
            bar.set_message(message.into());
        }
    }

    /// `line` on stderr, above the bar while one is drawn.
    pub fn println(&self, line: impl AsRef<str>) {
        match &self.bar {
            Some(bar) => bar.println(line.as_ref()),
            None => {
                use std::io::Write;
                // A closed stderr has nowhere to say so.
                let _ = writeln!(std::io::stderr(), "{}", line.as_ref());
            }
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}
