//! Progress and cooperative cancellation for long work in the core.
//!
//! A [`Work`] is handed to the loops that can run for seconds (a sweep over J, the
//! hyperparameter fit, constraint-generation rounds, sparse-GP training, the experiments).
//! They call [`Work::report`] with the fraction done and a short message, and stop with their
//! crate's `Cancelled` error as soon as [`Work::is_cancelled`] turns true. Whoever started the
//! work (a job worker) reads [`Work::latest`] and calls [`Work::cancel`]; nothing here blocks
//! or allocates on the hot path except the message string, so loops may report freely.
//!
//! [`Work::none`] is the handle of a synchronous RPC: its reports go nowhere and it is never
//! cancelled. [`Work::part`] hands a sub-range of the fraction to a step, so a step that
//! reports 0‥1 moves its caller from `from` to `to`.
//!
//! Pure: no tokio, so `align` and `gp` may use it.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// The shared state of one piece of work.
#[derive(Debug, Default)]
struct Shared {
    cancelled: AtomicBool,
    /// Bumped by every report, so a reader can tell a new report from an old one.
    version: AtomicU64,
    latest: Mutex<(f64, String)>,
}

/// A progress-and-cancellation handle; cheap to clone (clones share the same state).
#[derive(Clone, Debug)]
pub struct Work {
    shared: Option<Arc<Shared>>,
    /// This handle's reports map 0‥1 onto `from..from + span` of the shared fraction.
    from: f64,
    span: f64,
}

impl Default for Work {
    fn default() -> Self {
        Work::none()
    }
}

/// One progress report: a counter that grows with every report, the fraction done in
/// `0..=1`, and the message.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub version: u64,
    pub fraction: f64,
    pub message: String,
}

impl Work {
    /// Work nobody watches: reports are dropped and it is never cancelled.
    pub fn none() -> Work {
        Work {
            shared: None,
            from: 0.0,
            span: 1.0,
        }
    }

    /// Work that is watched: reports are kept and [`Work::cancel`] reaches every clone.
    pub fn tracked() -> Work {
        Work {
            shared: Some(Arc::default()),
            from: 0.0,
            span: 1.0,
        }
    }

    /// Asks the work to stop; the loops notice at their next check.
    pub fn cancel(&self) {
        if let Some(s) = &self.shared {
            s.cancelled.store(true, Ordering::Relaxed);
        }
    }

    pub fn is_cancelled(&self) -> bool {
        self.shared
            .as_ref()
            .is_some_and(|s| s.cancelled.load(Ordering::Relaxed))
    }

    /// Reports that `fraction` (clamped to 0‥1) of this handle's range is done.
    pub fn report(&self, fraction: f64, message: impl Into<String>) {
        let Some(s) = &self.shared else { return };
        let f = if fraction.is_finite() {
            fraction.clamp(0.0, 1.0)
        } else {
            0.0
        };
        let mut latest = s.latest.lock().unwrap_or_else(|p| p.into_inner());
        *latest = (self.from + self.span * f, message.into());
        s.version.fetch_add(1, Ordering::Relaxed);
    }

    /// The handle for a step that covers `from..to` (fractions of this handle's range).
    pub fn part(&self, from: f64, to: f64) -> Work {
        let (from, to) = (from.clamp(0.0, 1.0), to.clamp(0.0, 1.0));
        Work {
            shared: self.shared.clone(),
            from: self.from + self.span * from,
            span: self.span * (to - from).max(0.0),
        }
    }

    /// The latest report (`None` for [`Work::none`] or before the first report).
    pub fn latest(&self) -> Option<Report> {
        let s = self.shared.as_ref()?;
        let latest = s.latest.lock().unwrap_or_else(|p| p.into_inner());
        let version = s.version.load(Ordering::Relaxed);
        (version > 0).then(|| Report {
            version,
            fraction: latest.0,
            message: latest.1.clone(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn none_drops_reports_and_is_never_cancelled() {
        let w = Work::none();
        w.report(0.5, "half");
        w.cancel();
        assert!(!w.is_cancelled());
        assert_eq!(w.latest(), None);
    }

    #[test]
    fn parts_map_onto_their_range_and_share_cancellation() {
        let w = Work::tracked();
        let second_half = w.part(0.5, 1.0);
        let quarter = second_half.part(0.0, 0.5);
        quarter.report(0.5, "step");
        let r = w.latest().unwrap();
        assert!((r.fraction - 0.625).abs() < 1e-12, "{r:?}");
        assert_eq!(r.message, "step");
        assert_eq!(r.version, 1);
        second_half.report(2.0, "clamped");
        assert_eq!(w.latest().unwrap().fraction, 1.0);
        assert!(!quarter.is_cancelled());
        w.cancel();
        assert!(quarter.is_cancelled() && second_half.is_cancelled());
    }

    #[test]
    fn a_non_finite_fraction_reports_zero_of_the_range() {
        let w = Work::tracked();
        w.part(0.2, 0.4).report(f64::NAN, "nan");
        assert!((w.latest().unwrap().fraction - 0.2).abs() < 1e-12);
    }
}
