//! Progress on stderr for work that takes longer than a few seconds: the bar stays hidden for
//! its first [`REVEAL_AFTER`], so a short command prints nothing, and indicatif hides it
//! anyway when stderr is not a terminal (logs and CI stay clean).

use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Work shorter than this shows no bar.
pub const REVEAL_AFTER: Duration = Duration::from_secs(2);

/// A bar that appears once the work has run for [`REVEAL_AFTER`].
pub struct Progress {
    bar: ProgressBar,
    start: Instant,
    shown: bool,
    enabled: bool,
}

impl Progress {
    /// A bar of `len` units (`None`: a spinner), drawn with the indicatif `template`
    /// (`{bar}`, `{pos}`, `{len}`, `{bytes}`, `{eta}`, `{msg}`...); `enabled = false`: never
    /// shown (library callers that print their own).
    pub fn new(len: Option<u64>, template: &str, msg: impl Into<String>, enabled: bool) -> Self {
        let bar = ProgressBar::with_draw_target(len, ProgressDrawTarget::hidden());
        bar.set_style(
            ProgressStyle::with_template(template)
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.set_message(msg.into());
        Progress {
            bar,
            start: Instant::now(),
            shown: false,
            enabled,
        }
    }

    /// A bar over a file of `bytes` bytes read in order.
    pub fn bytes(bytes: u64, what: impl Into<String>, enabled: bool) -> Self {
        Progress::new(
            Some(bytes),
            "{spinner} {msg} [{bar:40}] {bytes}/{total_bytes} ({eta})",
            what,
            enabled,
        )
    }

    /// Move to `pos`; reveals the bar once the work has run long enough.
    pub fn set_position(&mut self, pos: u64) {
        if self.enabled && !self.shown && self.start.elapsed() >= REVEAL_AFTER {
            self.shown = true;
            self.bar.set_draw_target(ProgressDrawTarget::stderr());
        }
        self.bar.set_position(pos);
    }

    /// Add `n` to the position.
    pub fn inc(&mut self, n: u64) {
        let pos = self.bar.position().saturating_add(n);
        self.set_position(pos);
    }

    /// Remove the bar from the terminal.
    pub fn finish(self) {
        self.bar.finish_and_clear();
    }
}
