//! Progress reporting: an indicatif bar on a terminal; on a log file (a `nohup` run)
//! a plain line every few seconds instead, since indicatif draws nothing there.

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

pub struct Progress {
    bar: ProgressBar,
    plain: Option<Mutex<Plain>>,
    unit: &'static str,
}

struct Plain {
    started: Instant,
    last: Instant,
    /// Position when the clock started (a resumed run's rate counts only new items).
    first: u64,
}

const PLAIN_EVERY: Duration = Duration::from_secs(15);

impl Progress {
    /// A progress display for `len` items called `unit`.
    pub fn new(len: u64, unit: &'static str) -> Progress {
        // One MultiProgress for the process: a bar opened while another is live (FID under
        // an evaluation's clip bar) draws on its own line instead of over it.
        static BARS: OnceLock<MultiProgress> = OnceLock::new();
        let bar = BARS.get_or_init(MultiProgress::new).add(ProgressBar::new(len));
        let style = format!("{{elapsed_precise}} [{{bar:40}}] {{pos}}/{{len}} {unit} {{per_sec}} eta {{eta}} {{msg}}");
        if let Ok(s) = ProgressStyle::with_template(&style) {
            bar.set_style(s.progress_chars("=> "));
        }
        let plain = (!std::io::stderr().is_terminal()).then(|| Mutex::new(Plain { started: Instant::now(), last: Instant::now(), first: 0 }));
        Progress { bar, plain, unit }
    }

    /// Move on by `n` items.
    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
        self.maybe_log();
    }

    /// Set the position (e.g. on resume).
    pub fn set_position(&self, pos: u64) {
        self.bar.set_position(pos);
        if let Some(Ok(mut p)) = self.plain.as_ref().map(|m| m.lock()) {
            p.first = pos;
            p.started = Instant::now();
        }
        self.bar.reset_eta();
    }

    /// Extra text after the bar (losses, rates).
    pub fn set_message(&self, msg: String) {
        self.bar.set_message(msg);
    }

    fn maybe_log(&self) {
        let Some(plain) = &self.plain else { return };
        let Ok(mut p) = plain.lock() else { return };
        let pos = self.bar.position();
        let len = self.bar.length().unwrap_or(0);
        if p.last.elapsed() >= PLAIN_EVERY || pos == len {
            p.last = Instant::now();
            let secs = p.started.elapsed().as_secs_f64();
            let rate = pos.saturating_sub(p.first) as f64 / secs.max(1e-9);
            let eta = if rate > 0.0 { (len.saturating_sub(pos)) as f64 / rate } else { 0.0 };
            eprintln!("[{secs:>7.0}s] {pos}/{len} {} ({rate:.2}/s, eta {eta:.0}s) {}", self.unit, self.bar.message());
        }
    }

    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
