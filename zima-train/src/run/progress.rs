//! Training progress on stderr: an `indicatif` bar, or plain lines where a bar makes no sense.
//!
//! The bar shows `stage [████░░░░] step/total loss <EMA> · <it/s> it/s · ETA <time>`. The loss
//! is an exponential moving average (`ema = α·loss + (1−α)·ema`, seeded with the first value;
//! α = [`ProgressOptions::ema_alpha`], default 0.05). Rate and ETA count only steps done by this
//! process, so a resumed run (`start > 0`) does not report a bogus burst.
//!
//! [`ProgressMode::Auto`] (the default) draws the bar when stderr is a terminal and the
//! environment variable `ZIMA_NO_PROGRESS` is unset; otherwise (logs, CI, `nohup`) the bar is
//! hidden and a plain line is printed to stderr every [`ProgressOptions::plain_every_percent`]
//! percent, and on [`Progress::finish`]:
//!
//! ```text
//! [slow] 300/1000 (30%) loss 0.1234 · 12.3 it/s · ETA 57s
//! ```

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Environment variable that turns the bar into plain lines.
pub const NO_PROGRESS_ENV: &str = "ZIMA_NO_PROGRESS";

/// How progress is shown.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ProgressMode {
    /// [`ProgressMode::Bar`] when stderr is a terminal and `ZIMA_NO_PROGRESS` is unset, else
    /// [`ProgressMode::Plain`].
    #[default]
    Auto,
    /// Always the bar (indicatif still hides it when stderr is not a terminal).
    Bar,
    /// Plain lines every N %.
    Plain,
    /// Nothing at all.
    Silent,
}

impl ProgressMode {
    /// What [`ProgressMode::Auto`] becomes here and now (other modes are returned as they are):
    /// [`ProgressMode::Plain`] when `ZIMA_NO_PROGRESS` is set or stderr is not a terminal,
    /// else [`ProgressMode::Bar`].
    pub fn resolve(self) -> ProgressMode {
        self.resolve_with(std::env::var_os(NO_PROGRESS_ENV).is_some(), std::io::stderr().is_terminal())
    }

    fn resolve_with(self, no_progress_set: bool, stderr_is_terminal: bool) -> ProgressMode {
        match self {
            ProgressMode::Auto if no_progress_set || !stderr_is_terminal => ProgressMode::Plain,
            ProgressMode::Auto => ProgressMode::Bar,
            m => m,
        }
    }
}

/// Options of [`Progress::with_options`].
#[derive(Clone, Debug)]
pub struct ProgressOptions {
    /// How to show progress.
    pub mode: ProgressMode,
    /// In plain mode, print a line each time this many percent more are done (1..=100).
    pub plain_every_percent: u32,
    /// Weight of the newest loss in the moving average (0 < α ≤ 1).
    pub ema_alpha: f64,
    /// Steps already done (a resumed run).
    pub start: u64,
}

impl Default for ProgressOptions {
    fn default() -> Self {
        Self { mode: ProgressMode::Auto, plain_every_percent: 10, ema_alpha: 0.05, start: 0 }
    }
}

enum Sink {
    Bar(ProgressBar),
    Plain(Box<dyn Write + Send>),
    Silent,
}

/// Progress of one training stage (see the [module docs](self)).
pub struct Progress {
    stage: String,
    total: u64,
    pos: u64,
    start: u64,
    started: Instant,
    ema: Option<f64>,
    alpha: f64,
    every_pct: u32,
    next_pct: u32,
    last_msg: Option<Instant>,
    finished: bool,
    sink: Sink,
}

impl std::fmt::Debug for Progress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Progress")
            .field("stage", &self.stage)
            .field("pos", &self.pos)
            .field("total", &self.total)
            .field("loss_ema", &self.ema)
            .finish_non_exhaustive()
    }
}

/// `1h02m`, `3m05s`, `12s`.
fn fmt_duration(d: Duration) -> String {
    let s = d.as_secs();
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, (s % 3600) / 60)
    } else if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}

fn fmt_loss(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-3..1e4).contains(&a) {
        format!("{v:.3e}")
    } else {
        format!("{v:.4}")
    }
}

impl Progress {
    /// A progress display for `stage` with `total` steps, in [`ProgressMode::Auto`].
    pub fn new(stage: &str, total: u64) -> Self {
        Self::with_options(stage, total, ProgressOptions::default())
    }

    /// A progress display with explicit options.
    pub fn with_options(stage: &str, total: u64, opts: ProgressOptions) -> Self {
        let mode = opts.mode.resolve();
        let sink = match mode {
            ProgressMode::Bar => {
                let style = ProgressStyle::with_template("{prefix:.bold} [{bar:30.cyan/blue}] {pos}/{len} {msg}")
                    .unwrap_or_else(|_| ProgressStyle::default_bar())
                    .progress_chars("█▉▊▋▌▍▎▏ ");
                let pb = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr())
                    .with_style(style)
                    .with_prefix(stage.to_string())
                    .with_position(opts.start.min(total));
                pb.reset_eta();
                Sink::Bar(pb)
            }
            ProgressMode::Plain | ProgressMode::Auto => Sink::Plain(Box::new(std::io::stderr())),
            ProgressMode::Silent => Sink::Silent,
        };
        let every = opts.plain_every_percent.clamp(1, 100);
        let mut p = Self {
            stage: stage.to_string(),
            total,
            pos: opts.start,
            start: opts.start,
            started: Instant::now(),
            ema: None,
            alpha: if opts.ema_alpha > 0.0 && opts.ema_alpha <= 1.0 { opts.ema_alpha } else { 0.05 },
            every_pct: every,
            next_pct: 0,
            last_msg: None,
            finished: false,
            sink,
        };
        // A resumed run starts reporting at the next multiple of `every` above where it is.
        p.next_pct = (p.percent() / every + 1) * every;
        p
    }

    /// Send plain-mode lines to `w` instead of stderr (tests, log files). No effect on the bar.
    pub fn plain_to(mut self, w: impl Write + Send + 'static) -> Self {
        if let Sink::Plain(_) = self.sink {
            self.sink = Sink::Plain(Box::new(w));
        }
        self
    }

    /// True when no bar is drawn (plain lines or silent).
    pub fn is_hidden(&self) -> bool {
        match &self.sink {
            Sink::Bar(pb) => pb.is_hidden(),
            _ => true,
        }
    }

    fn percent(&self) -> u32 {
        if self.total == 0 {
            0
        } else {
            ((self.pos.min(self.total) as u128 * 100) / self.total as u128) as u32
        }
    }

    /// Steps per second done by this process so far.
    pub fn rate(&self) -> f64 {
        let dt = self.started.elapsed().as_secs_f64();
        let done = self.pos.saturating_sub(self.start) as f64;
        if dt > 0.0 {
            done / dt
        } else {
            0.0
        }
    }

    /// The loss moving average, once a loss was recorded.
    pub fn loss_ema(&self) -> Option<f64> {
        self.ema
    }

    /// The current step.
    pub fn position(&self) -> u64 {
        self.pos
    }

    /// Fold a loss into the moving average (non-finite values are ignored).
    pub fn record_loss(&mut self, loss: f64) {
        if loss.is_finite() {
            self.ema = Some(match self.ema {
                Some(e) => self.alpha * loss + (1.0 - self.alpha) * e,
                None => loss,
            });
        }
    }

    /// Advance by `n` steps.
    pub fn inc(&mut self, n: u64) {
        self.set_position(self.pos.saturating_add(n));
    }

    /// One finished step: set the position to `step` and record its loss, if any.
    pub fn step(&mut self, step: u64, loss: Option<f64>) {
        if let Some(l) = loss {
            self.record_loss(l);
        }
        self.set_position(step);
    }

    /// Set the position (steps done).
    pub fn set_position(&mut self, pos: u64) {
        self.pos = pos;
        match &mut self.sink {
            Sink::Bar(pb) => {
                pb.set_position(pos.min(self.total));
                // Re-format the message at most 10 times a second.
                let now = Instant::now();
                if self.last_msg.is_none_or(|t| now.duration_since(t) >= Duration::from_millis(100)) {
                    self.last_msg = Some(now);
                    let msg = self.status();
                    if let Sink::Bar(pb) = &self.sink {
                        pb.set_message(msg);
                    }
                }
            }
            Sink::Plain(_) => {
                if self.total > 0 && self.percent() >= self.next_pct && self.pos < self.total {
                    self.next_pct = (self.percent() / self.every_pct + 1) * self.every_pct;
                    self.plain_line();
                }
            }
            Sink::Silent => {}
        }
    }

    /// `loss … · … it/s · ETA …`
    fn status(&self) -> String {
        let mut parts = vec![];
        if let Some(e) = self.ema {
            parts.push(format!("loss {}", fmt_loss(e)));
        }
        let rate = self.rate();
        parts.push(format!("{rate:.1} it/s"));
        if rate > 0.0 && self.total > self.pos {
            let eta = (self.total - self.pos) as f64 / rate;
            if eta.is_finite() && eta < 1e9 {
                parts.push(format!("ETA {}", fmt_duration(Duration::from_secs_f64(eta))));
            }
        }
        parts.join(" · ")
    }

    fn plain_line(&mut self) {
        let line = if self.total > 0 {
            format!("[{}] {}/{} ({}%) {}\n", self.stage, self.pos, self.total, self.percent(), self.status())
        } else {
            format!("[{}] {} {}\n", self.stage, self.pos, self.status())
        };
        if let Sink::Plain(w) = &mut self.sink {
            // Progress output is best effort: a closed stderr must not stop training.
            let _ = w.write_all(line.as_bytes());
            let _ = w.flush();
        }
    }

    /// Print a message above the bar (or as a plain line).
    pub fn println(&mut self, msg: &str) {
        match &mut self.sink {
            Sink::Bar(pb) => pb.println(msg),
            Sink::Plain(w) => {
                let _ = writeln!(w, "{msg}");
                let _ = w.flush();
            }
            Sink::Silent => {}
        }
    }

    /// Finish the stage: leave the bar in its final state (or print a final plain line with
    /// the elapsed time). Idempotent.
    pub fn finish(&mut self) {
        if self.finished {
            return;
        }
        self.finished = true;
        let elapsed = fmt_duration(self.started.elapsed());
        let bar_msg = format!("{} · done in {elapsed}", self.status());
        let line = format!(
            "[{}] done {}/{} in {elapsed}{}\n",
            self.stage,
            self.pos,
            self.total,
            self.ema.map(|e| format!(" · loss {}", fmt_loss(e))).unwrap_or_default()
        );
        match &mut self.sink {
            Sink::Bar(pb) => pb.finish_with_message(bar_msg),
            Sink::Plain(w) => {
                let _ = w.write_all(line.as_bytes());
                let _ = w.flush();
            }
            Sink::Silent => {}
        }
    }
}

impl Drop for Progress {
    /// An unfinished bar (error, panic) is left where it stopped, without a "done" line.
    fn drop(&mut self) {
        if !self.finished {
            if let Sink::Bar(pb) = &self.sink {
                pb.abandon();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_mode_decision() {
        let auto = ProgressMode::Auto;
        assert_eq!(auto.resolve_with(false, true), ProgressMode::Bar);
        assert_eq!(auto.resolve_with(true, true), ProgressMode::Plain);
        assert_eq!(auto.resolve_with(false, false), ProgressMode::Plain);
        assert_eq!(ProgressMode::Silent.resolve_with(false, true), ProgressMode::Silent);
        assert_eq!(fmt_duration(Duration::from_secs(3725)), "1h02m");
        assert_eq!(fmt_duration(Duration::from_secs(185)), "3m05s");
    }
}
