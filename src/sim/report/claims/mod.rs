//! The paper's claims against our numbers: one rule per claim, each with the threshold its
//! verdict follows ([`thresholds`]), written beside the verdict in the report. The claims of
//! III-A live in [`inverse_dynamics`], those of III-C in [`tracking`], III-B's in [`figure`].

mod figure;
mod inverse_dynamics;
mod tracking;

pub use inverse_dynamics::{SweepShape, sweep_shape};
pub use tracking::guard_bound;

use super::super::summary::Summary;
use std::fmt;

/// The paper's numbers (Bócsi, Csató, Peters 2013, Section III).
pub mod paper {
    /// III-A: the latent dimension the paper uses for inverse dynamics.
    pub const ID_LATENT_DIM: usize = 18;
    /// III-A, Fig. 5: above this J "the accuracy does not change".
    pub const FLAT_ABOVE_J: usize = 21;
    /// III-A, footnote 2: the MSE of direct transfer is "relatively small (10⁻³)" (raw units,
    /// pulled down by joints that barely move).
    pub const DIRECT_MSE: f64 = 1e-3;
    /// III-C: seconds of quasi-random burn-in before transfer.
    pub const BURN_IN_S: f64 = 3.0;
    /// III-C: without transfer, learning the model online takes 20 s to four minutes.
    pub const NO_TRANSFER_LEARN_S: (f64, f64) = (20.0, 240.0);
}

/// The documented thresholds behind every verdict.
pub mod thresholds {
    /// Claim 1, in the paper's own measure: direct transfer is accurate if its MSE in raw
    /// units (rad², (rad/s)², …, N²m², averaged over rows and columns) is at most the paper's
    /// footnote value, [`super::paper::DIRECT_MSE`].
    pub const DIRECT_ACCURATE_RAW_MSE: f64 = super::paper::DIRECT_MSE;
    /// Claim 1: "partly" within an order of magnitude of it.
    pub const DIRECT_PARTLY_RAW_MSE: f64 = 10.0 * super::paper::DIRECT_MSE;
    /// Claim 1's second measure, reported beside the verdict and explained when it is high:
    /// the standardized MSE (the fraction of target variance left unexplained) at which 99%
    /// is explained.
    pub const DIRECT_ACCURATE_MSE: f64 = 0.01;
    /// Claim 2: the curve is flat above a J if going further improves the held-out MSE by
    /// at most this fraction of the whole J = 0 → best improvement …
    pub const FLAT_GAIN: f64 = 0.05;
    /// Claim 2: … and by at most this factor (a log-scale criterion: a curve that still
    /// halves is not flat, however small it already is).
    pub const FLAT_RATIO: f64 = 2.0;
    /// Claim 2: a plateau needs at least this many sweep points above its start.
    pub const FLAT_MIN_POINTS: usize = 2;
    /// Claim 2: the start of the plateau "matches" the paper's 21 within this many
    /// dimensions.
    pub const FLAT_J_TOLERANCE: usize = 3;
    /// Claim 3: a transfer is "not accurate" if its MSE (standardized) is at least this.
    pub const ROUGH_POOR_MSE: f64 = 0.1;
    /// Claim 3: the means are recovered if the mean absolute error of the column means is at
    /// most this many target standard deviations.
    pub const MEAN_RECOVERED: f64 = 0.1;
    /// Claim 3: the variances are recovered if every column's std ratio lies in this band.
    pub const STD_RATIO_BAND: (f64, f64) = (0.8, 1.25);
    /// Claims 4 and 5: a controller "tracks" the eight if its RMSE is at most
    /// `max(TRACK_FACTOR × analytic RMSE, TRACK_FLOOR_M)`.
    pub const TRACK_FACTOR: f64 = 3.0;
    /// Claims 4, 5 and 8: the floor of the tracking criterion, m (1 cm, fixed before the
    /// eight's size was chosen from the paper's words: 1/12 of its 12 cm amplitude).
    pub const TRACK_FLOOR_M: f64 = 0.01;
    /// Claims 4, 7 and 8: transfer "helps" if the RMSE (or the learning time) without it is at
    /// least this factor larger.
    pub const HELP_FACTOR: f64 = 2.0;
    /// Claim 7: guarded transfer is "not materially worse" than no transfer in a cell if its
    /// RMSE is at most `max(GUARD_FACTOR × none, none + GUARD_SLACK_M)` (the bound).
    pub const GUARD_FACTOR: f64 = 1.25;
    pub const GUARD_SLACK_M: f64 = 0.001;
    /// Claim 6: the transferred eight agrees with a desired eight within this RMSE, m.
    pub const FIGURE_AGREES_M: f64 = 0.01;
    /// Claim 6: "partly" within this RMSE, m.
    pub const FIGURE_PARTLY_M: f64 = 0.03;
}

use thresholds as th;

/// The RMSE at or below which a controller "tracks" the eight, given the analytic
/// controller's RMSE (claims 4 and 5): `max(TRACK_FACTOR × analytic, TRACK_FLOOR_M)`.
pub fn track_limit(analytic: Option<f64>) -> f64 {
    analytic
        .map(|a| (th::TRACK_FACTOR * a).max(th::TRACK_FLOOR_M))
        .unwrap_or(th::TRACK_FLOOR_M)
}

/// How our number compares with a claim of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Agrees,
    Partly,
    DoesNotAgree,
    /// The numbers needed are missing or cannot decide.
    NotDetermined,
}

impl fmt::Display for Verdict {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Verdict::Agrees => "agrees",
            Verdict::Partly => "partly agrees",
            Verdict::DoesNotAgree => "does not agree",
            Verdict::NotDetermined => "not determined",
        })
    }
}

/// One claim of the paper against our numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct Claim {
    /// 1–8, as in the report.
    pub number: u8,
    pub title: &'static str,
    /// A few words for the summary table.
    pub short: &'static str,
    /// What the paper claims.
    pub paper: String,
    /// Our numbers.
    pub ours: String,
    /// The threshold the verdict follows, in words.
    pub rule: String,
    pub verdict: Verdict,
    /// Where we do not (fully) agree: what the numbers suggest, or that the cause is not
    /// determined.
    pub reason: Option<String>,
}

/// Claims 1–8 for the experiments the summary holds, in the order of the experiments.
pub fn discussion(summary: &Summary) -> Vec<Claim> {
    let mut claims = Vec::new();
    if let Some(id) = &summary.inverse_dynamics {
        claims.push(inverse_dynamics::claim_direct_accurate(id));
        claims.push(inverse_dynamics::claim_sweep_flattens(&id.sweep));
        claims.push(inverse_dynamics::claim_rough_mean_variance(id));
    }
    if let Some(ts) = &summary.tracking_speedup {
        claims.push(tracking::claim_transfer_tracks(ts));
        claims.push(tracking::claim_learning_time(ts));
    }
    if let Some(ft) = &summary.figure_transfer {
        claims.push(figure::claim_figure_transfer(ft));
    }
    if let Some(ts) = &summary.tracking_speedup {
        claims.push(tracking::claim_guarded_never_worse(ts));
        claims.push(tracking::claim_transfer_speeds_learning(ts));
    }
    for claim in &mut claims {
        if let Some(note) = diagnostic(summary, claim.number) {
            claim.ours.push_str(&format!("; {}", note.measured));
            if claim.verdict != Verdict::Agrees
                && let Some(why) = note.explains
            {
                add_explanation(claim.reason.get_or_insert_with(String::new), &why);
            }
        }
    }
    claims
}

/// Appends a measured explanation to a claim's reason; it replaces a "not determined".
fn add_explanation(reason: &mut String, why: &str) {
    const UNDETERMINED: &str = "the cause is not determined by these numbers";
    if let Some(at) = reason.find(UNDETERMINED) {
        let end = reason[at..].find('.').map_or(reason.len(), |e| at + e);
        reason.replace_range(at..end, "");
    }
    let kept = reason.trim_end_matches([' ', ';', ',', '.']).len();
    reason.truncate(kept);
    if !reason.is_empty() {
        reason.push_str(". ");
    }
    let mut chars = why.chars();
    if let Some(first) = chars.next() {
        reason.extend(first.to_uppercase());
        reason.push_str(chars.as_str());
    }
}

/// A diagnostic number beside a claim, and what it explains when it points one way.
struct Diagnostic {
    measured: String,
    explains: Option<String>,
}

/// Diagnostics the experiments measure beyond the paper's numbers: the raw MSE and the
/// columns that dominate the standardized one (claim 1), the models' own kinematic error
/// (claim 4), and the same figure transfer without measurement noise (claim 6). Each
/// explanation is given only when the numbers support it (thresholds in the text).
fn diagnostic(summary: &Summary, claim: u8) -> Option<Diagnostic> {
    match claim {
        1 => inverse_dynamics::diagnostic_direct(summary),
        4 => tracking::diagnostic_model_error(summary),
        6 => figure::diagnostic_noise_free(summary),
        _ => None,
    }
}
