//! Progress on stderr for long transfers: a self-updating line on a terminal, a line every
//! 10 % otherwise, nothing for small jobs.

use std::io::{IsTerminal, Write};
use std::time::Instant;

/// Below this many bytes no progress is shown.
const MIN_BYTES: u64 = 8 << 20;

pub struct Progress {
    label: &'static str,
    /// Whether `done` counts bytes (shown as MB) or is a plain count.
    bytes: bool,
    total: u64,
    shown_tenths: u64,
    enabled: bool,
    tty: bool,
    started: Instant,
}

impl Progress {
    pub fn new(label: &'static str, total: u64) -> Self {
        let tty = std::io::stderr().is_terminal();
        Progress {
            label,
            bytes: true,
            total,
            shown_tenths: 0,
            enabled: total >= MIN_BYTES,
            tty,
            started: Instant::now(),
        }
    }

    /// Progress over `total` steps of work (not bytes), shown when `long` says the work
    /// takes long enough to be worth it.
    pub fn steps(label: &'static str, total: u64, long: bool) -> Self {
        Progress {
            bytes: false,
            enabled: long && total > 0,
            ..Progress::new(label, total)
        }
    }

    pub fn update(&mut self, done: u64) {
        if !self.enabled || self.total == 0 {
            return;
        }
        let permille = (done.min(self.total) * 1000 / self.total).min(1000);
        let amount = if self.bytes {
            format!(" ({:.1} MB)", done as f64 / 1e6)
        } else {
            String::new()
        };
        if self.tty {
            eprint!("\r{}: {:5.1}%{amount}", self.label, permille as f64 / 10.0);
            let _ = std::io::stderr().flush();
        } else if permille / 100 > self.shown_tenths {
            self.shown_tenths = permille / 100;
            eprintln!("{}: {}%{amount}", self.label, self.shown_tenths * 10);
        }
    }

    pub fn finish(&mut self, done: u64) {
        if !self.enabled {
            return;
        }
        let secs = self.started.elapsed().as_secs_f64().max(1e-9);
        if self.tty {
            eprintln!();
        }
        if self.bytes {
            eprintln!(
                "{}: done, {:.1} MB in {secs:.2} s ({:.1} MB/s)",
                self.label,
                done as f64 / 1e6,
                done as f64 / 1e6 / secs
            );
        } else {
            eprintln!("{}: done in {secs:.2} s", self.label);
        }
        self.enabled = false;
    }
}
