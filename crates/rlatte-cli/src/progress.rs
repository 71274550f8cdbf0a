//! The training progress bar (env steps, last episode return, updates/s, ETA)
//! and log routing: `tracing` lines go to stderr above the bar, never through it.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::Write;
use std::sync::Mutex;
use std::time::Instant;
use tracing_subscriber::EnvFilter;

static BAR: Mutex<Option<ProgressBar>> = Mutex::new(None);

/// Writes one log line, suspending the progress bar while it does.
pub struct LogWriter {
    buf: Vec<u8>,
}

impl Write for LogWriter {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.buf.extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for LogWriter {
    fn drop(&mut self) {
        let buf = std::mem::take(&mut self.buf);
        let write = || {
            let _ = std::io::stderr().write_all(&buf);
        };
        match BAR.lock().ok().and_then(|b| b.clone()) {
            Some(bar) => bar.suspend(write),
            None => write(),
        }
    }
}

/// Install the tracing subscriber: stderr, `RUST_LOG` respected, default `info`.
pub fn init_logging() {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_target(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_writer(|| LogWriter { buf: Vec::new() })
        .try_init();
}

/// Remove the bar (before printing an error).
pub fn clear() {
    if let Some(bar) = BAR.lock().ok().and_then(|mut b| b.take()) {
        bar.finish_and_clear();
    }
}

/// The training progress bar.
pub struct TrainProgress {
    bar: ProgressBar,
    started: Instant,
    start_updates: u64,
    updates: u64,
    last_return: Option<f64>,
}

impl TrainProgress {
    /// A bar from `start` to `total` env steps (hidden when stderr is not a terminal).
    pub fn new(start: u64, total: u64, start_updates: u64) -> Self {
        let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
        bar.set_style(
            ProgressStyle::with_template(
                "{bar:30.cyan/blue} {pos}/{len} env steps  {msg}  ETA {eta}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_position(start);
        bar.reset_eta();
        if let Ok(mut b) = BAR.lock() {
            *b = Some(bar.clone());
        }
        Self {
            bar,
            started: Instant::now(),
            start_updates,
            updates: start_updates,
            last_return: None,
        }
    }

    /// A finished episode's return.
    pub fn episode(&mut self, ret: f64) {
        self.last_return = Some(ret);
    }

    /// Move to `env_step`, with `updates` gradient updates done in total when known.
    pub fn update(&mut self, env_step: u64, updates: Option<u64>) {
        if let Some(u) = updates {
            self.updates = u;
        }
        let secs = self.started.elapsed().as_secs_f64().max(1e-9);
        let ups = self.updates.saturating_sub(self.start_updates) as f64 / secs;
        let ret = self
            .last_return
            .map(|r| format!("{r:.1}"))
            .unwrap_or_else(|| "-".into());
        self.bar.set_position(env_step);
        self.bar
            .set_message(format!("last return {ret}  {ups:.2} updates/s"));
    }

    /// Remove the bar.
    pub fn finish(self) {
        self.bar.finish_and_clear();
        if let Ok(mut b) = BAR.lock() {
            *b = None;
        }
    }
}
