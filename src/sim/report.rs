//! The experiment report: `summary.json`, `report.md` and the plots of `mantra demo`.
//!
//! [`write_outputs`] writes all three kinds of file; [`summary_table`] is the compact
//! fixed-width table printed at the end of `mantra demo`; [`discussion`] compares our numbers
//! with each claim of the paper and gives a verdict by a threshold stated in [`thresholds`]
//! (and repeated in the report's text). Nothing here hard-codes a verdict: change a number
//! and the verdict follows.

use super::plots::{self, PlotError, Rendered};
use super::summary::{
    CONDITION_NAMES, FigureTransfer, FitMethod, IdFit, InverseDynamics, ReportInput, Summary,
    Sweep, TrackingSpeedup,
};
use std::fmt::{self, Write as _};
use std::io;
use std::path::{Path, PathBuf};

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
    /// Claim 1: direct transfer is accurate if its MSE (standardized units, i.e. the
    /// fraction of target variance left unexplained) is at most this: 99% explained.
    pub const DIRECT_ACCURATE_MSE: f64 = 0.01;
    /// Claim 1: "partly" up to this MSE (95% explained).
    pub const DIRECT_PARTLY_MSE: f64 = 0.05;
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
    /// Claims 4 and 5: the floor of the tracking criterion, m (1/8 of the 8 cm amplitude).
    pub const TRACK_FLOOR_M: f64 = 0.01;
    /// Claim 4: transfer "helps" if the RMSE without it is at least this factor larger.
    pub const HELP_FACTOR: f64 = 2.0;
    /// Claim 6: the transferred eight agrees with a desired eight within this RMSE, m.
    pub const FIGURE_AGREES_M: f64 = 0.01;
    /// Claim 6: "partly" within this RMSE, m.
    pub const FIGURE_PARTLY_M: f64 = 0.03;
}

use thresholds as th;

/// An error writing the report, naming the file concerned.
#[derive(Debug)]
pub enum ReportError {
    /// A file or the directory could not be created or written.
    Io { path: PathBuf, source: io::Error },
    /// The summary holds a non-finite number (it would not survive JSON).
    NonFinite { path: PathBuf, field: String },
    /// `summary.json` could not be serialized.
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    /// A plot could not be drawn.
    Plot(PlotError),
}

impl fmt::Display for ReportError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ReportError::Io { path, source } => write!(f, "writing {}: {source}", path.display()),
            ReportError::NonFinite { path, field } => write!(
                f,
                "writing {}: summary field {field}; every number must be finite",
                path.display()
            ),
            ReportError::Json { path, source } => {
                write!(f, "writing {}: {source}", path.display())
            }
            ReportError::Plot(e) => e.fmt(f),
        }
    }
}

impl std::error::Error for ReportError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ReportError::Io { source, .. } => Some(source),
            ReportError::Json { source, .. } => Some(source),
            ReportError::Plot(e) => Some(e),
            ReportError::NonFinite { .. } => None,
        }
    }
}

pub const SUMMARY_JSON: &str = "summary.json";
pub const REPORT_MD: &str = "report.md";

/// Writes `summary.json` (pretty), the plots the input has data for, and `report.md` into
/// `dir` (created if missing). Returns the paths written, `summary.json` first.
pub fn write_outputs(dir: &Path, input: &ReportInput) -> Result<Vec<PathBuf>, ReportError> {
    let json_path = dir.join(SUMMARY_JSON);
    input
        .summary
        .check_finite()
        .map_err(|field| ReportError::NonFinite {
            path: json_path.clone(),
            field,
        })?;
    std::fs::create_dir_all(dir).map_err(|source| ReportError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut json =
        serde_json::to_string_pretty(&input.summary).map_err(|source| ReportError::Json {
            path: json_path.clone(),
            source,
        })?;
    json.push('\n');
    write_file(&json_path, &json)?;

    let rendered = plots::render_all(dir, input).map_err(ReportError::Plot)?;
    let md_path = dir.join(REPORT_MD);
    write_file(&md_path, &report_markdown(&input.summary, &rendered))?;

    let mut paths = vec![json_path];
    paths.extend(rendered.into_iter().map(|r| r.path));
    paths.push(md_path);
    Ok(paths)
}

fn write_file(path: &Path, text: &str) -> Result<(), ReportError> {
    std::fs::write(path, text).map_err(|source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// A number for tables: 3 significant digits without trailing zeros, scientific outside
/// [0.01, 10⁴): `0.35`, `3`, `4e-3`, `1.55e-4`.
fn num(v: f64) -> String {
    fn trim(s: &str) -> &str {
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.')
        } else {
            s
        }
    }
    let a = v.abs();
    if v == 0.0 {
        "0".into()
    } else if (0.01..1e4).contains(&a) {
        let decimals = (2 - a.log10().floor() as i32).clamp(0, 4) as usize;
        trim(&format!("{v:.decimals$}")).to_string()
    } else {
        let s = format!("{v:.2e}");
        let (mantissa, exp) = s
            .split_once('e')
            .expect("scientific format has an exponent");
        format!("{}e{exp}", trim(mantissa))
    }
}

fn pct(v: f64) -> String {
    format!("{:.1}%", 100.0 * v)
}

fn max_of(v: &[f64]) -> Option<(usize, f64)> {
    v.iter()
        .copied()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(&b.1))
}

/// Pads each column to its widest cell (by characters), two spaces between columns.
fn fixed_width(rows: &[Vec<String>]) -> String {
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
    let widths: Vec<usize> = (0..cols)
        .map(|c| {
            rows.iter()
                .filter_map(|r| r.get(c))
                .map(|s| s.chars().count())
                .max()
                .unwrap_or(0)
        })
        .collect();
    let mut out = String::new();
    for row in rows {
        let mut line = String::new();
        for (c, cell) in row.iter().enumerate() {
            line.push_str(cell);
            if c + 1 < row.len() {
                let pad = widths[c] - cell.chars().count() + 2;
                line.extend(std::iter::repeat_n(' ', pad));
            }
        }
        out.push_str(line.trim_end());
        out.push('\n');
    }
    out
}

fn md_table(header: &[&str], rows: &[Vec<String>]) -> String {
    let mut out = format!("| {} |\n|", header.join(" | "));
    for _ in header {
        out.push_str("---|");
    }
    out.push('\n');
    for r in rows {
        let _ = writeln!(out, "| {} |", r.join(" | "));
    }
    out
}

/// The fit claim 1 is judged on: the direct fit at the paper's J if there is one, else the
/// first non-auto direct fit, else the first direct fit.
fn claim1_fit(id: &InverseDynamics) -> Option<&IdFit> {
    let direct = || id.fits.iter().filter(|f| f.method == FitMethod::Direct);
    direct()
        .find(|f| f.latent_dim == paper::ID_LATENT_DIM && !f.auto)
        .or_else(|| direct().find(|f| !f.auto))
        .or_else(|| direct().next())
}

/// The rough fit claim 3 is judged on (the one at the paper's J if there is one).
fn claim3_fit(id: &InverseDynamics) -> Option<&IdFit> {
    let rough = || id.fits.iter().filter(|f| f.method == FitMethod::Rough);
    rough()
        .find(|f| f.latent_dim == paper::ID_LATENT_DIM)
        .or_else(|| rough().next())
}

/// The RMSE at or below which a controller "tracks" the eight, given the analytic
/// controller's RMSE (claims 4 and 5): `max(TRACK_FACTOR × analytic, TRACK_FLOOR_M)`.
pub fn track_limit(analytic: Option<f64>) -> f64 {
    analytic
        .map(|a| (th::TRACK_FACTOR * a).max(th::TRACK_FLOOR_M))
        .unwrap_or(th::TRACK_FLOOR_M)
}

/// Shape numbers of the sweep that claim 2 uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepShape {
    /// Held-out MSE at J = 0 (or at the smallest J swept).
    pub baseline: f64,
    /// Smallest held-out MSE and its J.
    pub best: f64,
    pub best_j: usize,
    /// Held-out MSE at the suggested J (`None` if that J was not swept).
    pub at_suggested: Option<f64>,
    /// `(mse(J*) − min_{J > J*} mse) / (baseline − best)` at the suggested `J*`: the share
    /// of the whole improvement still to be had above it (0 if nothing is above it).
    pub gain_above: f64,
    /// `mse(J*) / min_{J > J*} mse`: by what factor the error still falls above `J*`.
    pub ratio_above: f64,
    /// Sweep points above the suggested J.
    pub points_above: usize,
    /// The smallest J above which the curve is flat by [`thresholds::FLAT_GAIN`] and
    /// [`thresholds::FLAT_RATIO`], with at least [`thresholds::FLAT_MIN_POINTS`] points
    /// above it; `None` if the error keeps falling.
    pub flat_from: Option<usize>,
    /// `(mse(J_max) − best) / (baseline − best)`: how far the last point rose again.
    pub rise_at_end: f64,
    pub j_max: usize,
}

/// Computes [`SweepShape`]; `None` for an empty sweep.
pub fn sweep_shape(sweep: &Sweep) -> Option<SweepShape> {
    let mut pts: Vec<(usize, f64)> = sweep
        .points
        .iter()
        .map(|p| (p.latent_dim, p.mse_standardized))
        .collect();
    pts.sort_by_key(|p| p.0);
    let &(_, baseline) = pts.first()?;
    let &(j_max, last) = pts.last()?;
    let (best_j, best) = pts.iter().copied().min_by(|a, b| a.1.total_cmp(&b.1))?;
    let span = (baseline - best).max(f64::MIN_POSITIVE);
    // (gain share, fall factor, points) above the point at index i.
    let above = |i: usize| {
        let (_, m) = pts[i];
        let rest = &pts[i + 1..];
        let min = rest.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        if rest.is_empty() {
            (0.0, 1.0, 0)
        } else {
            (((m - min) / span).max(0.0), (m / min).max(1.0), rest.len())
        }
    };
    let flat_from = (0..pts.len())
        .find(|&i| {
            let (gain, ratio, n) = above(i);
            n >= th::FLAT_MIN_POINTS && gain <= th::FLAT_GAIN && ratio <= th::FLAT_RATIO
        })
        .map(|i| pts[i].0);
    let js = sweep.suggested_latent_dim;
    let suggested = pts.iter().position(|p| p.0 == js);
    let (gain_above, ratio_above, points_above) = match suggested {
        Some(i) => above(i),
        None => (0.0, 1.0, pts.iter().filter(|p| p.0 > js).count()),
    };
    Some(SweepShape {
        baseline,
        best,
        best_j,
        at_suggested: suggested.map(|i| pts[i].1),
        gain_above,
        ratio_above,
        points_above,
        flat_from,
        rise_at_end: ((last - best) / span).max(0.0),
        j_max,
    })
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
    /// 1–6, as in the report.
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

/// Claims 1–6 for the experiments the summary holds, in order.
pub fn discussion(summary: &Summary) -> Vec<Claim> {
    let mut claims = Vec::new();
    if let Some(id) = &summary.inverse_dynamics {
        claims.push(claim_direct_accurate(id));
        claims.push(claim_sweep_flattens(&id.sweep));
        claims.push(claim_rough_mean_variance(id));
    }
    if let Some(ts) = &summary.tracking_speedup {
        claims.push(claim_transfer_tracks(ts));
        claims.push(claim_learning_time(ts));
    }
    if let Some(ft) = &summary.figure_transfer {
        claims.push(claim_figure_transfer(ft));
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
        1 => {
            let fit = claim1_fit(summary.inverse_dynamics.as_ref()?)?;
            let (worst, worst_mse) = fit.worst_columns.first()?;
            let names: Vec<&str> = fit
                .worst_columns
                .iter()
                .filter(|(_, m)| *m >= 0.5)
                .map(|(n, _)| n.as_str())
                .collect();
            let measured = format!(
                "raw MSE {} (the paper's measure); largest standardized column errors {}",
                num(fit.mse_raw),
                fit.worst_columns
                    .iter()
                    .map(|(n, m)| format!("{n} {}", num(*m)))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            let explains =
                (*worst_mse >= 0.5 && fit.mse_raw <= 10.0 * paper::DIRECT_MSE).then(|| {
                    format!(
                        "in raw units the error ({}) is at the paper's level (about {:.0e}); the \
                     standardized MSE is dominated by columns such as {} (worst: {worst}, {}) \
                     whose error is at least half their whole spread: those joints barely \
                     move in this task, so their spread is measurement noise that no map can \
                     predict (the paper's footnote 2 notes such joints from the other side)",
                        num(fit.mse_raw),
                        paper::DIRECT_MSE,
                        names.join(", "),
                        num(*worst_mse)
                    )
                });
            Some(Diagnostic { measured, explains })
        }
        4 => {
            let ts = summary.tracking_speedup.as_ref()?;
            let plain = ts.condition("no_transfer_stopped")?.model_rmse_m?;
            let moved = ts.condition("transfer_stopped")?.model_rmse_m?;
            let measured = format!(
                "the models' own end-effector error on the eight's postures: {} m trained on \
                 the burn-in only, {} m with the transferred rows",
                num(plain),
                num(moved)
            );
            let explains = (moved > 2.0 * plain).then(|| {
                format!(
                    "the transferred rows make the model's kinematics worse ({} m against {} \
                     m without them): rough alignment matches only the mean and covariance of \
                     the two data sets (claim 3), so the transferred (q, x) pairs do not follow \
                     the WAM's kinematics, and they outnumber the burn-in's own rows; and the \
                     burn-in alone already covers the eight's postures here (both start at the \
                     same posture)",
                    num(moved),
                    num(plain)
                )
            });
            Some(Diagnostic { measured, explains })
        }
        6 => {
            let ft = summary.figure_transfer.as_ref()?;
            let clean = ft.noise_free_similarity?;
            let measured = format!(
                "the same transfer of a noise-free Master eight: RMSE {} m (max {} m); the WAM \
                 following the noisy one hit a torque limit in {} of {} control ticks",
                num(clean.rmse_m),
                num(clean.max_error_m),
                ft.saturated_steps,
                ft.followed_steps
            );
            let explains = (clean.rmse_m < 0.5 * ft.desired_similarity.rmse_m).then(|| {
                format!(
                    "without measurement noise the transferred eight is within {} m RMSE of \
                     the similarity eight: most of the error is the recording's noise (1e-4 \
                     per value), carried through the map A into the joint trajectory, whose \
                     interpolating spline turns it into large accelerations, so the \
                     feed-forward torques saturate ({} of {} ticks); the linear map itself \
                     transfers the eight",
                    num(clean.rmse_m),
                    ft.saturated_steps,
                    ft.followed_steps
                )
            });
            Some(Diagnostic { measured, explains })
        }
        _ => None,
    }
}

fn claim_direct_accurate(id: &InverseDynamics) -> Claim {
    let paper = format!(
        "direct correspondence transfers joint positions and torques accurately for every \
         joint (Fig. 3a/b, 4a/b, J = {}); footnote 2 puts the MSE at about {:.0e} (raw \
         units, pulled down by joints that barely move)",
        paper::ID_LATENT_DIM,
        paper::DIRECT_MSE
    );
    let rule = format!(
        "agrees if the MSE in standardized units (the share of target variance left \
         unexplained) is ≤ {}, partly if ≤ {}, otherwise does not agree",
        th::DIRECT_ACCURATE_MSE,
        th::DIRECT_PARTLY_MSE
    );
    let Some(fit) = claim1_fit(id) else {
        return Claim {
            number: 1,
            short: "direct transfer accurate",
            title: "Direct transfer is accurate",
            paper,
            ours: "no direct fit in the summary".into(),
            rule,
            verdict: Verdict::NotDetermined,
            reason: None,
        };
    };
    let mse = fit.mse_standardized;
    let mut ours = format!(
        "direct at J = {}{}: MSE {} (standardized)",
        fit.latent_dim,
        if fit.auto { " (auto)" } else { "" },
        num(mse)
    );
    if let Some((j, v)) = max_of(&fit.rmse_q_rad) {
        let _ = write!(
            ours,
            "; worst joint-position RMSE {} rad (joint {})",
            num(v),
            j + 1
        );
    }
    if let Some((j, v)) = max_of(&fit.rmse_tau_nm) {
        let _ = write!(ours, "; worst torque RMSE {} N·m (joint {})", num(v), j + 1);
    }
    let verdict = if mse <= th::DIRECT_ACCURATE_MSE {
        Verdict::Agrees
    } else if mse <= th::DIRECT_PARTLY_MSE {
        Verdict::Partly
    } else {
        Verdict::DoesNotAgree
    };
    let at_fit_j = id
        .sweep
        .points
        .iter()
        .find(|p| p.latent_dim == fit.latent_dim)
        .map(|p| p.mse_standardized);
    let reason = (verdict != Verdict::Agrees).then(|| match (sweep_shape(&id.sweep), at_fit_j) {
        (Some(s), _) if s.best > th::DIRECT_ACCURATE_MSE => format!(
            "even the best held-out MSE of the sweep is {} (at J = {}), so no choice of J \
             reaches the threshold: on these data a linear map between the latent spaces \
             leaves more than {} of the target variance unexplained",
            num(s.best),
            s.best_j,
            pct(th::DIRECT_ACCURATE_MSE)
        ),
        (Some(s), Some(m)) if m > th::DIRECT_ACCURATE_MSE && s.best_j > fit.latent_dim => {
            format!(
                "the sweep's held-out MSE is {} at J = {} but {} at J = {}, below the \
                 threshold: J = {} is too small for these data",
                num(m),
                fit.latent_dim,
                num(s.best),
                s.best_j,
                fit.latent_dim
            )
        }
        (Some(_), Some(m)) => format!(
            "the held-out sweep reaches {} at this same J = {}, so the fit's larger error is \
             not a matter of J; the cause is not determined by these numbers",
            num(m),
            fit.latent_dim
        ),
        _ => {
            "the cause is not determined by these numbers (the sweep does not cover this J)".into()
        }
    });
    Claim {
        number: 1,
        short: "direct transfer accurate",
        title: "Direct transfer is accurate",
        paper,
        ours,
        rule,
        verdict,
        reason,
    }
}

fn claim_sweep_flattens(sweep: &Sweep) -> Claim {
    let paper = format!(
        "the held-out error falls with J and stops changing above J = {} (Fig. 5); the \
         dimensions above model only noise",
        paper::FLAT_ABOVE_J
    );
    let rule = format!(
        "the curve is flat from the smallest J that has at least {} sweep points above it \
         which improve the MSE by at most {} of the whole J = 0 → best improvement and by at \
         most a factor {}; agrees if that J is within ±{} of {}, partly if the curve flattens \
         elsewhere, does not agree if it keeps falling",
        th::FLAT_MIN_POINTS,
        pct(th::FLAT_GAIN),
        th::FLAT_RATIO,
        th::FLAT_J_TOLERANCE,
        paper::FLAT_ABOVE_J
    );
    let title = "The error flattens above some J";
    let Some(s) = sweep_shape(sweep) else {
        return Claim {
            number: 2,
            short: "error flattens above J",
            title,
            paper,
            ours: "the sweep is empty".into(),
            rule,
            verdict: Verdict::NotDetermined,
            reason: None,
        };
    };
    let js = sweep.suggested_latent_dim;
    let ours = format!(
        "MSE {} at J = 0, best {} at J = {}; {}; the service suggests J = {js} ({}), where \
         the MSE is {} and the {} points above it improve it by a further {} of the whole \
         improvement (a factor {}); at J = {} the MSE lies {} of that improvement above the \
         best",
        num(s.baseline),
        num(s.best),
        s.best_j,
        match s.flat_from {
            Some(j) => format!("the curve is flat from J = {j}"),
            None => "the curve does not flatten".into(),
        },
        sweep.rule,
        s.at_suggested.map(num).unwrap_or_else(|| "—".into()),
        s.points_above,
        pct(s.gain_above),
        num(s.ratio_above),
        s.j_max,
        pct(s.rise_at_end)
    );
    let verdict = match s.flat_from {
        Some(j) if j.abs_diff(paper::FLAT_ABOVE_J) <= th::FLAT_J_TOLERANCE => Verdict::Agrees,
        Some(_) => Verdict::Partly,
        None => Verdict::DoesNotAgree,
    };
    let mut reasons = Vec::new();
    match s.flat_from {
        Some(j) if verdict == Verdict::Partly => reasons.push(format!(
            "the sweep flattens at J = {j}, {} the paper's {}: the dimensions above it improve \
             the held-out error by no more than the thresholds, so in these simulated data {} \
             latent directions carry the transferable signal",
            if j < paper::FLAT_ABOVE_J {
                "below"
            } else {
                "above"
            },
            paper::FLAT_ABOVE_J,
            if j < paper::FLAT_ABOVE_J {
                "fewer"
            } else {
                "more"
            },
        )),
        None => reasons.push(format!(
            "the held-out error keeps falling up to J = {} (J_max): no plateau is visible",
            s.j_max
        )),
        _ => {}
    }
    if let Some(j) = s.flat_from
        && j.abs_diff(js) > th::FLAT_J_TOLERANCE
    {
        reasons.push(format!(
            "the service's suggested J = {js} is {} the flat stretch that starts at J = {j}",
            if js < j { "before" } else { "well into" }
        ));
    }
    if s.rise_at_end > th::FLAT_GAIN {
        reasons.push(format!(
            "the error rises again by {} of the improvement towards J = {}, the fitting of \
             noise the paper describes",
            pct(s.rise_at_end),
            s.j_max
        ));
    }
    Claim {
        number: 2,
        short: "error flattens above J",
        title,
        paper,
        ours,
        rule,
        verdict,
        reason: (!reasons.is_empty()).then(|| reasons.join("; ")),
    }
}

fn claim_rough_mean_variance(id: &InverseDynamics) -> Claim {
    let title = "Rough alignment recovers only mean and variance";
    let paper = "without pairs, rough alignment does not map the joints accurately, but the \
                 mean and the variance of every target joint are well estimated (Fig. 3c/d)"
        .to_string();
    let (lo, hi) = th::STD_RATIO_BAND;
    let rule = format!(
        "inaccurate means MSE (standardized) ≥ {}; mean recovered means a mean absolute error \
         of the column means ≤ {} target standard deviations; variance recovered means every \
         column's std ratio in [{lo}, {hi}]. Agrees if all three hold; partly if the mean and \
         variance are recovered but the mapping is accurate too, or the mapping is inaccurate \
         and only one of mean and variance is recovered; otherwise does not agree",
        th::ROUGH_POOR_MSE,
        th::MEAN_RECOVERED
    );
    let Some(f) = claim3_fit(id) else {
        return Claim {
            number: 3,
            short: "rough: mean+variance only",
            title,
            paper,
            ours: "no rough fit in the summary".into(),
            rule,
            verdict: Verdict::NotDetermined,
            reason: None,
        };
    };
    let poor = f.mse_standardized >= th::ROUGH_POOR_MSE;
    let mean_ok = f.mean_abs_error_standardized <= th::MEAN_RECOVERED;
    let var_ok = f.std_ratio_min >= lo && f.std_ratio_max <= hi;
    let ours = format!(
        "rough at J = {}: MSE {} (standardized); mean error {} std; std ratio {}–{}",
        f.latent_dim,
        num(f.mse_standardized),
        num(f.mean_abs_error_standardized),
        num(f.std_ratio_min),
        num(f.std_ratio_max)
    );
    let verdict = match (poor, mean_ok, var_ok) {
        (true, true, true) => Verdict::Agrees,
        (false, true, true) | (true, true, false) | (true, false, true) => Verdict::Partly,
        _ => Verdict::DoesNotAgree,
    };
    let mut reasons = Vec::new();
    if !poor {
        reasons.push(format!(
            "the rough map is more accurate than the paper found (MSE {} < {})",
            num(f.mse_standardized),
            th::ROUGH_POOR_MSE
        ));
    }
    if !mean_ok {
        reasons.push(format!(
            "the column means are off by {} std on average; matching the latent Gaussians \
             maps the source mean onto the target mean exactly on the fitted rows, so the \
             cause is not determined by these numbers",
            num(f.mean_abs_error_standardized)
        ));
    }
    if !var_ok {
        if f.std_ratio_min < lo && f.latent_dim < id.target_dims {
            reasons.push(format!(
                "the smallest std ratio is {}: with J = {} < {} target columns the \
                 reconstruction keeps only the variance in the J retained components, so \
                 columns whose variance lies mostly outside them come out too narrow",
                num(f.std_ratio_min),
                f.latent_dim,
                id.target_dims
            ));
        } else {
            reasons.push(format!(
                "the std ratios span {}–{}, outside [{lo}, {hi}]; the cause is not determined \
                 by these numbers",
                num(f.std_ratio_min),
                num(f.std_ratio_max)
            ));
        }
    }
    Claim {
        number: 3,
        short: "rough: mean+variance only",
        title,
        paper,
        ours,
        rule,
        verdict,
        reason: (!reasons.is_empty()).then(|| reasons.join("; ")),
    }
}

fn claim_transfer_tracks(ts: &TrackingSpeedup) -> Claim {
    let title = "Transfer lets the learned-model controller track after the burn-in";
    let paper = format!(
        "after {} s of burn-in, transferred Master samples let the GP-based controller track \
         the figure eight, imperfectly if learning stops (Fig. 6b) and accurately if it \
         continues (Fig. 6c); from the burn-in data alone the arm fails to learn the model",
        paper::BURN_IN_S
    );
    let analytic = ts.condition("analytic").map(|c| c.rmse_m);
    let limit = track_limit(analytic);
    let rule = format!(
        "a condition tracks if its RMSE ≤ max({} × analytic RMSE, {} m) = {} m; agrees if \
         transfer_continued tracks and neither no-transfer condition does; partly if transfer \
         helps (no-transfer RMSE ≥ {} × transfer RMSE, stopped or continued) without that \
         full picture; otherwise does not agree",
        th::TRACK_FACTOR,
        th::TRACK_FLOOR_M,
        num(limit),
        th::HELP_FACTOR
    );
    let rmse = |name: &str| ts.condition(name).map(|c| c.rmse_m);
    let ours = CONDITION_NAMES
        .iter()
        .filter_map(|n| rmse(n).map(|v| format!("{n} {} m", num(v))))
        .collect::<Vec<_>>()
        .join(", ");
    let ours = format!("burn-in {} s; RMSE: {ours}", num(ts.burn_in_s));
    let (Some(ns), Some(nc), Some(tsr), Some(tc)) = (
        rmse("no_transfer_stopped"),
        rmse("no_transfer_continued"),
        rmse("transfer_stopped"),
        rmse("transfer_continued"),
    ) else {
        return Claim {
            number: 4,
            short: "transfer lets GP track",
            title,
            paper,
            ours,
            rule,
            verdict: Verdict::NotDetermined,
            reason: Some("not all four learned conditions ran".into()),
        };
    };
    let tracks = |v: f64| v <= limit;
    let helps = ns >= th::HELP_FACTOR * tsr || nc >= th::HELP_FACTOR * tc;
    let verdict = if tracks(tc) && !tracks(ns) && !tracks(nc) {
        Verdict::Agrees
    } else if helps {
        Verdict::Partly
    } else {
        Verdict::DoesNotAgree
    };
    let mut reasons = Vec::new();
    if verdict != Verdict::Agrees {
        let already: Vec<String> = [("no_transfer_stopped", ns), ("no_transfer_continued", nc)]
            .iter()
            .filter(|(_, v)| tracks(*v))
            .map(|(n, v)| format!("{n} {} m", num(*v)))
            .collect();
        if !already.is_empty() {
            reasons.push(format!(
                "learning without transfer already tracks after {} s here ({}; limit {} m): in \
                 this simulation the burn-in data suffice, so the Master data are not needed",
                num(ts.burn_in_s),
                already.join(", "),
                num(limit)
            ));
        }
        if !tracks(tc) {
            reasons.push(format!(
                "transfer_continued misses the limit ({} m > {} m); the RMSE without transfer \
                 is {}× the RMSE with it when learning stops and {}× when it continues; the \
                 cause is not determined by these numbers",
                num(tc),
                num(limit),
                num(ns / tsr),
                num(nc / tc)
            ));
        }
    }
    Claim {
        number: 4,
        short: "transfer lets GP track",
        title,
        paper,
        ours,
        rule,
        verdict,
        reason: (!reasons.is_empty()).then(|| reasons.join("; ")),
    }
}

fn claim_learning_time(ts: &TrackingSpeedup) -> Claim {
    let title = "Without transfer, learning takes 20 s to four minutes";
    let (lo, hi) = paper::NO_TRANSFER_LEARN_S;
    let paper = format!(
        "without transfer it takes from {lo} s to four minutes to learn the forward \
         kinematics online (citing [25]); this claim is beyond what the paper itself measures"
    );
    let analytic = ts.condition("analytic").map(|c| c.rmse_m);
    let limit = track_limit(analytic);
    let rule = format!(
        "the learning time is the shortest burn-in without transfer whose RMSE is ≤ {} m (the \
         tracking criterion of claim 4); agrees if it lies in [{lo}, {hi}] s, does not agree \
         if it lies outside or if no burn-in of {hi} s or more tracks; not determined if the \
         curve ends before {hi} s without tracking",
        num(limit)
    );
    let first_tracking = |transfer: bool| {
        let mut pts: Vec<(f64, f64)> = ts
            .learning_curve
            .iter()
            .filter(|p| p.transfer == transfer)
            .map(|p| (p.burn_in_s, p.rmse_m))
            .collect();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let longest = pts.last().map(|p| p.0);
        (pts.into_iter().find(|p| p.1 <= limit), longest)
    };
    let (without, longest) = first_tracking(false);
    let (with, _) = first_tracking(true);
    let Some(longest) = longest else {
        return Claim {
            number: 5,
            short: "learning time w/o transfer",
            title,
            paper,
            ours: "no learning curve without transfer".into(),
            rule,
            verdict: Verdict::NotDetermined,
            reason: None,
        };
    };
    let describe = |p: Option<(f64, f64)>| match p {
        Some((b, r)) => format!("{} s (RMSE {} m)", num(b), num(r)),
        None => "none".into(),
    };
    let ours = format!(
        "shortest burn-in that tracks: without transfer {}, with transfer {}; the curve runs to \
         {} s",
        describe(without),
        describe(with),
        num(longest)
    );
    let (verdict, reason) = match without {
        Some((b, _)) if (lo..=hi).contains(&b) => (Verdict::Agrees, None),
        Some((b, _)) if b < lo => (
            Verdict::DoesNotAgree,
            Some(format!(
                "learning without transfer tracks after {} s, faster than the paper's {lo} s; \
                 the cause is not determined by these numbers (the setup of [25] is not \
                 reproduced here)",
                num(b)
            )),
        ),
        Some((b, _)) => (
            Verdict::DoesNotAgree,
            Some(format!(
                "learning without transfer needs {} s, longer than four minutes; the cause is \
                 not determined by these numbers",
                num(b)
            )),
        ),
        None if longest >= hi => (
            Verdict::DoesNotAgree,
            Some(format!(
                "no burn-in up to {} s tracks without transfer; the cause is not determined by \
                 these numbers",
                num(longest)
            )),
        ),
        None => (
            Verdict::NotDetermined,
            Some(format!(
                "no burn-in up to {} s tracks without transfer, which is consistent with the \
                 paper's range but does not test it: the curve ends before {hi} s",
                num(longest)
            )),
        ),
    };
    Claim {
        number: 5,
        short: "learning time w/o transfer",
        title,
        paper,
        ours,
        rule,
        verdict,
        reason,
    }
}

fn claim_figure_transfer(ft: &FigureTransfer) -> Claim {
    let title = "III-B: a figure eight transfers directly";
    let paper = "the Master's figure eight, transferred joint by joint with direct \
                 correspondence and played on the WAM, gives a figure eight (Fig. 6a); the \
                 desired eight is the one the WAM's analytic controller draws from the \
                 trefoil's start posture"
        .to_string();
    let rule = format!(
        "agrees if the RMSE against either desired eight is ≤ {} m, partly if ≤ {} m, \
         otherwise does not agree",
        th::FIGURE_AGREES_M,
        th::FIGURE_PARTLY_M
    );
    let (sim, lit) = (ft.desired_similarity, ft.desired_literal);
    let ours = format!(
        "{} Master joints → {} WAM joints, J = {}; RMSE {} m (max {} m) against the \
         similarity-mapped eight, {} m (max {} m) against the paper's literal eight; {} \
         transferred samples clamped at joint limits",
        ft.source_joints,
        ft.target_joints,
        ft.latent_dim,
        num(sim.rmse_m),
        num(sim.max_error_m),
        num(lit.rmse_m),
        num(lit.max_error_m),
        ft.clamped
    );
    let best = sim.rmse_m.min(lit.rmse_m);
    let verdict = if best <= th::FIGURE_AGREES_M {
        Verdict::Agrees
    } else if best <= th::FIGURE_PARTLY_M {
        Verdict::Partly
    } else {
        Verdict::DoesNotAgree
    };
    let closer = if sim.rmse_m <= lit.rmse_m {
        format!(
            "the achieved eight is closer to the similarity-mapped eight ({} m) than to the \
             literal one ({} m)",
            num(sim.rmse_m),
            num(lit.rmse_m)
        )
    } else {
        format!(
            "the achieved eight is closer to the literal eight ({} m) than to the \
             similarity-mapped one ({} m)",
            num(lit.rmse_m),
            num(sim.rmse_m)
        )
    };
    let reason = (verdict != Verdict::Agrees).then(|| {
        if ft.clamped > 0 {
            format!(
                "{closer}; {} transferred samples had to be clamped at the WAM's joint \
                 limits, which distorts the played path; whether that explains the whole \
                 error is not determined by these numbers",
                ft.clamped
            )
        } else {
            format!("{closer}; the cause is not determined by these numbers")
        }
    });
    Claim {
        number: 6,
        short: "III-B eight transfers",
        title,
        paper,
        ours,
        rule,
        verdict,
        reason,
    }
}

/// The compact fixed-width table of the key numbers (printed by `mantra demo`).
pub fn summary_table(summary: &Summary) -> String {
    let mut rows: Vec<Vec<String>> = vec![vec![
        "experiment".into(),
        "quantity".into(),
        "ours".into(),
        "paper".into(),
    ]];
    let mut row = |e: &str, q: String, ours: String, paper: &str| {
        rows.push(vec![e.into(), q, ours, paper.into()]);
    };
    if let Some(id) = &summary.inverse_dynamics {
        for f in &id.fits {
            let label = format!(
                "{} J={}{}",
                f.method.as_str(),
                f.latent_dim,
                if f.auto { " auto" } else { "" }
            );
            let paper_mse = match f.method {
                FitMethod::Direct => "~1e-3 (raw)",
                FitMethod::Rough => "inaccurate",
            };
            row(
                "III-A",
                format!("{label}: MSE (std.)"),
                num(f.mse_standardized),
                paper_mse,
            );
            if let Some((_, v)) = max_of(&f.rmse_q_rad) {
                row("III-A", format!("{label}: worst RMSE q (rad)"), num(v), "");
            }
            if let Some((_, v)) = max_of(&f.rmse_tau_nm) {
                row(
                    "III-A",
                    format!("{label}: worst RMSE tau (N·m)"),
                    num(v),
                    "",
                );
            }
            if f.method == FitMethod::Rough {
                row(
                    "III-A",
                    format!("{label}: mean err (std) / std ratio"),
                    format!(
                        "{} / {}–{}",
                        num(f.mean_abs_error_standardized),
                        num(f.std_ratio_min),
                        num(f.std_ratio_max)
                    ),
                    "~0 / ~1",
                );
            }
        }
        if let Some(s) = sweep_shape(&id.sweep) {
            row(
                "III-A",
                "sweep: suggested J (best MSE)".into(),
                format!(
                    "{} ({} at J={})",
                    id.sweep.suggested_latent_dim,
                    num(s.best),
                    s.best_j
                ),
                "18 used",
            );
            row(
                "III-A",
                "sweep: curve flat from J".into(),
                s.flat_from
                    .map(|j| j.to_string())
                    .unwrap_or_else(|| "does not flatten".into()),
                "21",
            );
        }
    }
    if let Some(ft) = &summary.figure_transfer {
        row(
            "III-B",
            "RMSE vs similarity eight (m)".into(),
            num(ft.desired_similarity.rmse_m),
            "",
        );
        row(
            "III-B",
            "RMSE vs literal eight (m)".into(),
            num(ft.desired_literal.rmse_m),
            "Fig. 6a",
        );
    }
    if let Some(ts) = &summary.tracking_speedup {
        for c in &ts.conditions {
            row(
                "III-C",
                format!("{}: RMSE (m)", c.name),
                num(c.rmse_m),
                match c.name.as_str() {
                    "no_transfer_stopped" | "no_transfer_continued" => "fails",
                    "transfer_stopped" => "not perfect",
                    "transfer_continued" => "accurate",
                    _ => "",
                },
            );
        }
    }
    let claims = discussion(summary);
    for c in &claims {
        row(
            "claims",
            format!("{}. {}", c.number, c.short),
            c.verdict.to_string(),
            "",
        );
    }
    fixed_width(&rows)
}

fn embed(out: &mut String, rendered: &[Rendered], file: &str) {
    if let Some(r) = rendered.iter().find(|r| r.file_name == file) {
        let _ = writeln!(out, "![{}]({})\n", r.caption, r.file_name);
    }
}

/// The text of `report.md`.
fn report_markdown(summary: &Summary, rendered: &[Rendered]) -> String {
    let mut o = String::new();
    o.push_str(
        "# mantra: alignment-based transfer learning between robot models\n\n\
         A reproduction of the experiments of Bócsi, Csató and Peters, *Alignment-based \
         Transfer Learning for Robot Models* (2013), Section III, run by `mantra demo` \
         through the mantra service on simulated arms: a Barrett WAM (7 DoF, 500 Hz) and a \
         Master-arm stand-in (8 DoF, 480 Hz; its geometry is documented in the README because \
         the Sarcos Master's is not public). Every verdict below follows from the numbers by \
         the threshold written beside it.\n\n",
    );
    o.push_str("## Key numbers\n\n```text\n");
    o.push_str(&summary_table(summary));
    o.push_str("```\n\n## Setup\n\n");
    if let Some(id) = &summary.inverse_dynamics {
        let _ = writeln!(
            o,
            "- **III-A, inverse dynamics with direct correspondence.** Both arms track their \
             own trefoil knot at the same speed; the recordings are resampled with cubic \
             splines to common times, giving {} paired rows of q, q̇, q̈ and τ ({} Master \
             columns, {} WAM columns). Both are reduced by PCA to J dimensions, a linear map \
             between the latent spaces is fitted by direct correspondence (least squares on \
             the pairs) and, for contrast, by rough alignment (matching the latent Gaussians, \
             no pairs); the Master's rows are transferred into the WAM's space and compared \
             with the WAM's own rows. A held-out sweep over J shows where the error stops \
             falling.",
            id.rows, id.source_dims, id.target_dims
        );
    }
    if let Some(ft) = &summary.figure_transfer {
        let _ = writeln!(
            o,
            "- **III-B, direct figure transfer.** With {} Master joints and {} WAM joints \
             enabled, kinematic data (joints and end-effector position) of both arms' trefoils \
             are aligned by direct correspondence at J = {}. The Master draws a figure eight \
             with its analytic controller; its joint trajectory is transferred and played on \
             the WAM. The WAM's path is compared with two desired eights: the paper's (the \
             eight the WAM's analytic controller draws from its trefoil's start posture, \
             *literal*) and the Master's eight mapped by the scale and offset between the two \
             trefoils (*similarity*).",
            ft.source_joints, ft.target_joints, ft.latent_dim
        );
    }
    if let Some(ts) = &summary.tracking_speedup {
        let _ = writeln!(
            o,
            "- **III-C, speeding up tracking-control learning.** The WAM's forward kinematics \
             is learned online by a sparse GP during {} s of quasi-random motion. Rough \
             alignment between the Master's trefoil data and those {} s yields transferred \
             samples that train the GP further; the GP-based task-space controller then \
             tracks a figure eight, with learning stopped or continued, with and without \
             transfer, and beside the analytic controller. A learning curve repeats this for \
             several burn-in lengths.",
            num(ts.burn_in_s),
            num(ts.burn_in_s)
        );
    }
    o.push_str("\n## Results\n\n");

    if let Some(id) = &summary.inverse_dynamics {
        o.push_str("### III-A: inverse dynamics\n\n");
        let rows: Vec<Vec<String>> = id
            .fits
            .iter()
            .map(|f| {
                vec![
                    f.method.as_str().into(),
                    f.latent_dim.to_string(),
                    if f.auto { "yes" } else { "no" }.into(),
                    format!("`{}`", f.alignment_id),
                    num(f.mse_standardized),
                    num(f.mean_abs_error_standardized),
                    format!("{}–{}", num(f.std_ratio_min), num(f.std_ratio_max)),
                ]
            })
            .collect();
        o.push_str(&md_table(
            &[
                "method",
                "J",
                "auto",
                "alignment",
                "MSE (standardized)",
                "mean error (std)",
                "std ratio",
            ],
            &rows,
        ));
        o.push('\n');
        let joints = id
            .fits
            .iter()
            .map(|f| f.rmse_q_rad.len().max(f.rmse_tau_nm.len()))
            .max()
            .unwrap_or(0);
        if joints > 0 {
            let mut header = vec!["joint".to_string()];
            for f in &id.fits {
                let l = format!("{} J={}", f.method.as_str(), f.latent_dim);
                header.push(format!("{l} q (rad)"));
                header.push(format!("{l} τ (N·m)"));
            }
            let rows: Vec<Vec<String>> = (0..joints)
                .map(|j| {
                    let mut r = vec![(j + 1).to_string()];
                    for f in &id.fits {
                        let get = |v: &[f64]| v.get(j).map(|&x| num(x)).unwrap_or_default();
                        r.push(get(&f.rmse_q_rad));
                        r.push(get(&f.rmse_tau_nm));
                    }
                    r
                })
                .collect();
            o.push_str("RMSE per WAM joint of the transferred rows:\n\n");
            let header: Vec<&str> = header.iter().map(String::as_str).collect();
            o.push_str(&md_table(&header, &rows));
            o.push('\n');
        }
        for f in [
            plots::FIG3_DIRECT,
            plots::FIG3_ROUGH,
            plots::FIG4_DIRECT,
            plots::FIG4_ROUGH,
        ] {
            embed(&mut o, rendered, f);
        }
        let _ = writeln!(
            o,
            "Sweep over J (held-out MSE, standardized units); suggested J = {} by the rule: \
             {}.\n",
            id.sweep.suggested_latent_dim, id.sweep.rule
        );
        let rows: Vec<Vec<String>> = id
            .sweep
            .points
            .iter()
            .map(|p| vec![p.latent_dim.to_string(), num(p.mse_standardized)])
            .collect();
        o.push_str(&md_table(&["J", "held-out MSE"], &rows));
        o.push('\n');
        embed(&mut o, rendered, plots::FIG5_SWEEP);
    }
    if let Some(ft) = &summary.figure_transfer {
        o.push_str("### III-B: direct figure transfer\n\n");
        let rows = vec![
            vec![
                "similarity-mapped Master eight".into(),
                num(ft.desired_similarity.rmse_m),
                num(ft.desired_similarity.max_error_m),
            ],
            vec![
                "literal (paper's definition)".into(),
                num(ft.desired_literal.rmse_m),
                num(ft.desired_literal.max_error_m),
            ],
        ];
        o.push_str(&md_table(
            &["desired eight", "RMSE (m)", "max error (m)"],
            &rows,
        ));
        let _ = writeln!(
            o,
            "\n{} transferred samples were clamped at the WAM's joint limits.\n",
            ft.clamped
        );
    }
    if let Some(ts) = &summary.tracking_speedup {
        o.push_str("### III-C: speeding up tracking-control learning\n\n");
        let rows: Vec<Vec<String>> = ts
            .conditions
            .iter()
            .map(|c| {
                vec![
                    c.name.clone(),
                    num(c.rmse_m),
                    num(c.max_error_m),
                    c.learn_p99_us.map(num).unwrap_or_else(|| "—".into()),
                ]
            })
            .collect();
        o.push_str(&md_table(
            &["condition", "RMSE (m)", "max error (m)", "Learn p99 (µs)"],
            &rows,
        ));
        o.push('\n');
        if !ts.learning_curve.is_empty() {
            let mut pts = ts.learning_curve.clone();
            pts.sort_by(|a, b| {
                a.burn_in_s
                    .total_cmp(&b.burn_in_s)
                    .then(a.transfer.cmp(&b.transfer))
            });
            let rows: Vec<Vec<String>> = pts
                .iter()
                .map(|p| {
                    vec![
                        num(p.burn_in_s),
                        if p.transfer { "yes" } else { "no" }.into(),
                        num(p.rmse_m),
                    ]
                })
                .collect();
            o.push_str("Learning curve:\n\n");
            o.push_str(&md_table(&["burn-in (s)", "transfer", "RMSE (m)"], &rows));
            o.push('\n');
            embed(&mut o, rendered, plots::LEARNING_CURVE);
        }
    }
    if rendered.iter().any(|r| r.file_name == plots::FIG6_EIGHTS) {
        o.push_str("### Figure eights (III-B and III-C)\n\n");
        embed(&mut o, rendered, plots::FIG6_EIGHTS);
    }

    o.push_str("## Discussion\n\nEach claim of the paper, our numbers, and a verdict by the stated threshold.\n\n");
    for c in discussion(summary) {
        let _ = writeln!(o, "### {}. {}\n", c.number, c.title);
        let _ = writeln!(o, "- **Paper:** {}.", c.paper);
        let _ = writeln!(o, "- **Ours:** {}.", c.ours);
        let _ = writeln!(o, "- **Verdict: {}** ({}).", c.verdict, c.rule);
        if let Some(r) = &c.reason {
            let _ = writeln!(o, "- **Why:** {r}.");
        }
        o.push('\n');
    }

    if !summary.timings_s.is_empty() {
        o.push_str("## Stage timings\n\n");
        let rows: Vec<Vec<String>> = summary
            .timings_s
            .iter()
            .map(|(k, v)| vec![format!("`{k}`"), num(*v)])
            .collect();
        o.push_str(&md_table(&["stage", "seconds"], &rows));
        let total: f64 = summary.timings_s.values().sum();
        let _ = writeln!(o, "\nTotal: {} s.", num(total));
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::summary::{
        Condition, CurvePoint, FigureTraces, IdTraces, PathError, SweepPoint, Traces,
        TrackingTraces,
    };
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::collections::BTreeMap;

    const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n'];

    /// A sweep that falls geometrically from 1 at J = 0 to 1e-4 at `knee` and is flat
    /// from there on.
    fn sweep(knee: usize, j_max: usize) -> Sweep {
        let floor = 1e-4f64;
        let step = floor.powf(-1.0 / knee as f64);
        Sweep {
            points: (0..=j_max)
                .map(|j| SweepPoint {
                    latent_dim: j,
                    mse_standardized: floor * step.powi(knee.saturating_sub(j) as i32),
                })
                .collect(),
            suggested_latent_dim: knee,
            rule: "smallest J within 1% of the possible improvement".into(),
        }
    }

    fn fit(method: FitMethod, j: usize, mse: f64) -> IdFit {
        IdFit {
            method,
            latent_dim: j,
            auto: false,
            alignment_id: format!("al_{}{j}", method.as_str()),
            mse_standardized: mse,
            rmse_q_rad: (0..7).map(|k| 0.001 * (k + 1) as f64).collect(),
            rmse_tau_nm: (0..7).map(|k| 0.05 * (7 - k) as f64).collect(),
            mean_abs_error_standardized: if method == FitMethod::Rough {
                0.02
            } else {
                0.001
            },
            std_ratio_min: 0.93,
            std_ratio_max: 1.05,
            mse_raw: 1e-3,
            worst_columns: Vec::new(),
        }
    }

    fn condition(name: &str, rmse: f64) -> Condition {
        Condition {
            name: name.into(),
            rmse_m: rmse,
            max_error_m: 2.5 * rmse,
            learn_p99_us: (name != "analytic").then_some(850.0),
            model_rmse_m: None,
        }
    }

    /// The paper's picture in numbers (made up for the tests).
    fn summary() -> Summary {
        let mut timings_s = BTreeMap::new();
        timings_s.insert("record_master".into(), 4.2);
        timings_s.insert("fit_direct".into(), 0.31);
        Summary {
            inverse_dynamics: Some(InverseDynamics {
                source_dims: 32,
                target_dims: 28,
                rows: 30_000,
                fits: vec![
                    fit(FitMethod::Direct, 18, 0.004),
                    IdFit {
                        auto: true,
                        ..fit(FitMethod::Direct, 21, 0.002)
                    },
                    fit(FitMethod::Rough, 18, 1.7),
                ],
                sweep: sweep(21, 28),
            }),
            figure_transfer: Some(FigureTransfer {
                source_joints: 5,
                target_joints: 4,
                latent_dim: 7,
                clamped: 0,
                desired_similarity: PathError {
                    rmse_m: 0.006,
                    max_error_m: 0.014,
                },
                desired_literal: PathError {
                    rmse_m: 0.021,
                    max_error_m: 0.05,
                },
                noise_free_similarity: None,
                saturated_steps: 0,
                followed_steps: 0,
            }),
            tracking_speedup: Some(TrackingSpeedup {
                burn_in_s: 3.0,
                conditions: vec![
                    condition("no_transfer_stopped", 0.2),
                    condition("no_transfer_continued", 0.12),
                    condition("transfer_stopped", 0.03),
                    condition("transfer_continued", 0.006),
                    condition("analytic", 0.002),
                ],
                learning_curve: [1.0, 3.0, 10.0, 30.0, 60.0]
                    .iter()
                    .flat_map(|&b| {
                        [
                            CurvePoint {
                                burn_in_s: b,
                                transfer: false,
                                rmse_m: 0.25 / b,
                            },
                            CurvePoint {
                                burn_in_s: b,
                                transfer: true,
                                rmse_m: 0.02 / b,
                            },
                        ]
                    })
                    .collect(),
            }),
            timings_s,
        }
    }

    fn eight(
        n: usize,
        centre: [f64; 3],
        scale: f64,
        rng: &mut ChaCha8Rng,
        noise: f64,
    ) -> Vec<[f64; 3]> {
        (0..n)
            .map(|k| {
                let u = std::f64::consts::TAU * k as f64 / n as f64;
                let mut p = [
                    centre[0] + scale * 0.08 * u.sin(),
                    centre[1] + 0.01 * scale * u.cos(),
                    centre[2] + scale * 0.04 * (2.0 * u).sin(),
                ];
                for v in &mut p {
                    *v += noise * (rng.random::<f64>() - 0.5);
                }
                p
            })
            .collect()
    }

    /// Seeded synthetic traces for every plot.
    fn input() -> ReportInput {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = 5000;
        let t: Vec<f64> = (0..n).map(|i| i as f64 / 500.0).collect();
        let wave = |j: usize, amp: f64, phase: f64| -> Vec<f64> {
            t.iter()
                .map(|&s| {
                    amp * (std::f64::consts::TAU * s / 8.0 * (1 + j % 3) as f64 + phase).sin()
                })
                .collect()
        };
        let mut traces = |amp: f64| {
            let target: Vec<Vec<f64>> = (0..7).map(|j| wave(j, amp, j as f64)).collect();
            let direct = target
                .iter()
                .map(|c| {
                    c.iter()
                        .map(|v| v + 0.02 * amp * (rng.random::<f64>() - 0.5))
                        .collect()
                })
                .collect();
            Traces {
                source: (0..8).map(|j| wave(j, 1.3 * amp, j as f64 + 0.4)).collect(),
                target,
                direct,
                rough: (0..7).map(|j| wave(j, amp, -(j as f64))).collect(),
            }
        };
        let q = traces(0.5);
        let tau = traces(4.0);
        let desired = eight(1500, [0.5, 0.1, 0.9], 1.0, &mut rng, 0.0);
        let figure = FigureTraces {
            desired_literal: eight(1500, [0.52, 0.1, 0.88], 0.8, &mut rng, 0.0),
            achieved: eight(1500, [0.5, 0.1, 0.9], 1.05, &mut rng, 0.004),
            desired_similarity: desired.clone(),
        };
        let tracking = TrackingTraces {
            conditions: CONDITION_NAMES
                .iter()
                .enumerate()
                .map(|(i, name)| {
                    let spread = [0.5, 0.2, 0.03, 0.005, 0.002][i];
                    (
                        name.to_string(),
                        eight(1500, [0.5, 0.1, 0.9], 1.0, &mut rng, spread),
                    )
                })
                .collect(),
            desired,
        };
        ReportInput {
            summary: summary(),
            inverse_dynamics: Some(IdTraces {
                t,
                target_joints: 7,
                q,
                tau,
            }),
            figure_transfer: Some(figure),
            tracking: Some(tracking),
        }
    }

    fn verdict(summary: &Summary, number: u8) -> Verdict {
        discussion(summary)
            .into_iter()
            .find(|c| c.number == number)
            .unwrap_or_else(|| panic!("claim {number} missing"))
            .verdict
    }

    fn claim(summary: &Summary, number: u8) -> Claim {
        discussion(summary)
            .into_iter()
            .find(|c| c.number == number)
            .unwrap()
    }

    fn id(s: &mut Summary) -> &mut InverseDynamics {
        s.inverse_dynamics.as_mut().unwrap()
    }

    fn rough(s: &mut Summary) -> &mut IdFit {
        &mut id(s).fits[2]
    }

    fn ts(s: &mut Summary) -> &mut TrackingSpeedup {
        s.tracking_speedup.as_mut().unwrap()
    }

    #[test]
    fn a_full_report_writes_every_file_and_the_summary_parses_back_equal() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("nested/demo");
        let input = input();
        let paths = write_outputs(&out, &input).unwrap();
        let names: Vec<String> = paths
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        for expected in [
            SUMMARY_JSON,
            REPORT_MD,
            plots::FIG3_DIRECT,
            plots::FIG3_ROUGH,
            plots::FIG4_DIRECT,
            plots::FIG4_ROUGH,
            plots::FIG5_SWEEP,
            plots::FIG6_EIGHTS,
            plots::LEARNING_CURVE,
        ] {
            assert!(
                names.iter().any(|n| n == expected),
                "{expected} not written"
            );
        }
        for p in &paths {
            let bytes = std::fs::read(p).unwrap();
            if p.extension().is_some_and(|e| e == "png") {
                assert_eq!(bytes[..8], PNG_SIGNATURE, "{}", p.display());
                // A blank 1000×640 white PNG compresses to a few kB; drawn plots are larger,
                // and none should approach raw RGB size.
                assert!(
                    bytes.len() > 20_000,
                    "{} is only {} bytes",
                    p.display(),
                    bytes.len()
                );
                assert!(
                    bytes.len() < 8_000_000,
                    "{} is {} bytes",
                    p.display(),
                    bytes.len()
                );
            }
        }
        let json = std::fs::read_to_string(out.join(SUMMARY_JSON)).unwrap();
        let back: Summary = serde_json::from_str(&json).unwrap();
        assert_eq!(back, input.summary);
        // The keys the brief fixes, and null for the analytic condition's Learn latency.
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert_eq!(v["inverse_dynamics"]["fits"][0]["method"], "direct");
        assert_eq!(v["inverse_dynamics"]["sweep"]["points"][3]["latent_dim"], 3);
        let analytic = v["tracking_speedup"]["conditions"][4].as_object().unwrap();
        assert!(
            analytic["learn_p99_us"].is_null(),
            "explicit null, not omitted"
        );
        assert_eq!(v["figure_transfer"]["desired_literal"]["rmse_m"], 0.021);
        assert_eq!(v["timings_s"]["fit_direct"], 0.31);
    }

    #[test]
    fn the_report_embeds_every_plot_it_wrote_and_states_each_verdict() {
        let dir = tempfile::tempdir().unwrap();
        let paths = write_outputs(dir.path(), &input()).unwrap();
        let md = std::fs::read_to_string(dir.path().join(REPORT_MD)).unwrap();
        let pngs: Vec<_> = paths
            .iter()
            .filter(|p| p.extension().is_some_and(|e| e == "png"))
            .collect();
        assert_eq!(pngs.len(), 7);
        for p in pngs {
            let name = p.file_name().unwrap().to_string_lossy();
            assert!(md.contains(&format!("]({name})")), "{name} not embedded");
        }
        for c in discussion(&summary()) {
            assert!(md.contains(&format!("### {}. {}", c.number, c.title)));
            assert!(md.contains(&format!("**Verdict: {}**", c.verdict)));
        }
        assert!(md.contains("`record_master`"));
    }

    #[test]
    fn the_papers_picture_in_numbers_agrees_claim_by_claim() {
        let s = summary();
        let verdicts: Vec<(u8, Verdict)> = discussion(&s)
            .iter()
            .map(|c| (c.number, c.verdict))
            .collect();
        // Claim 5: without transfer the synthetic curve first tracks at 30 s (0.25/30 m).
        assert_eq!(
            verdicts,
            (1..=6).map(|n| (n, Verdict::Agrees)).collect::<Vec<_>>(),
            "{:#?}",
            discussion(&s)
        );
        assert!(discussion(&s).iter().all(|c| c.reason.is_none()));
    }

    #[test]
    fn a_poor_direct_mse_flips_claim_one_and_the_sweep_says_why() {
        let mut s = summary();
        id(&mut s).fits[0].mse_standardized = 0.03;
        assert_eq!(verdict(&s, 1), Verdict::Partly);
        id(&mut s).fits[0].mse_standardized = 0.4;
        let c = claim(&s, 1);
        assert_eq!(c.verdict, Verdict::DoesNotAgree);
        // The held-out sweep is fine at this J (3.7e-4): J is not the cause.
        assert!(c.reason.unwrap().contains("not a matter of J"));
        // At J = 5 the sweep is still at 0.11 and reaches 1e-4 at J = 21: J is too small.
        id(&mut s).fits[0].latent_dim = 5;
        let c = claim(&s, 1);
        assert_eq!(c.verdict, Verdict::DoesNotAgree);
        assert!(c.reason.unwrap().contains("J = 5 is too small"));
        // If no J reaches the threshold, the reason says so.
        for p in &mut id(&mut s).sweep.points {
            p.mse_standardized += 0.2;
        }
        assert!(claim(&s, 1).reason.unwrap().contains("no choice of J"));
    }

    #[test]
    fn the_sweep_verdict_follows_where_and_whether_the_curve_flattens() {
        let mut s = summary();
        id(&mut s).sweep = sweep(12, 28);
        let c = claim(&s, 2);
        assert_eq!(c.verdict, Verdict::Partly);
        assert!(
            c.reason
                .unwrap()
                .contains("flattens at J = 12, below the paper's 21")
        );

        // A curve that keeps halving to the end never flattens.
        let mut halving = sweep(28, 28);
        for p in &mut halving.points {
            p.mse_standardized = 0.5f64.powi(p.latent_dim as i32);
        }
        id(&mut s).sweep = halving;
        assert_eq!(verdict(&s, 2), Verdict::DoesNotAgree);

        // Suggesting J = 10 on a curve that flattens at 21: the verdict is about the curve,
        // the reason points out the early suggestion and its remaining fall.
        let mut sw = sweep(21, 28);
        sw.suggested_latent_dim = 10;
        id(&mut s).sweep = sw;
        let c = claim(&s, 2);
        assert_eq!(c.verdict, Verdict::Agrees);
        assert!(
            c.reason
                .unwrap()
                .contains("suggested J = 10 is before the flat stretch")
        );
        assert!(c.ours.contains("the service suggests J = 10"), "{}", c.ours);

        // A rise at the end is reported as noise fitting.
        let mut sw = sweep(12, 28);
        sw.points[28].mse_standardized = 0.2;
        id(&mut s).sweep = sw;
        assert!(claim(&s, 2).reason.unwrap().contains("rises again"));
    }

    #[test]
    fn sweep_shape_measures_the_gain_left_above_the_suggested_j() {
        // mse: 1, 0.5, 0.25, 0.2, 0.2 → span 0.8; at J* = 2 the rest gains 0.05 = 6.25%.
        let sw = Sweep {
            points: [1.0, 0.5, 0.25, 0.2, 0.2]
                .iter()
                .enumerate()
                .map(|(j, &m)| SweepPoint {
                    latent_dim: j,
                    mse_standardized: m,
                })
                .collect(),
            suggested_latent_dim: 2,
            rule: "test".into(),
        };
        let s = sweep_shape(&sw).unwrap();
        assert!((s.gain_above - 0.0625).abs() < 1e-12);
        assert!((s.ratio_above - 1.25).abs() < 1e-12);
        assert_eq!((s.points_above, s.best_j, s.j_max), (2, 3, 4));
        assert_eq!(s.rise_at_end, 0.0);
        // Flat from J = 2 needs gain ≤ 5%: 6.25% fails; J = 3 has only one point above.
        assert_eq!(s.flat_from, None);
    }

    #[test]
    fn rough_verdict_follows_the_mean_and_the_variance() {
        let mut s = summary();
        rough(&mut s).std_ratio_min = 0.4;
        let c = claim(&s, 3);
        assert_eq!(c.verdict, Verdict::Partly);
        // J = 18 < 28 target columns explains a too-narrow spread.
        assert!(c.reason.unwrap().contains("J = 18 < 28"));
        rough(&mut s).mean_abs_error_standardized = 0.5;
        assert_eq!(verdict(&s, 3), Verdict::DoesNotAgree);
        let mut s = summary();
        rough(&mut s).mse_standardized = 0.01;
        assert_eq!(verdict(&s, 3), Verdict::Partly);
    }

    #[test]
    fn tracking_verdict_follows_the_conditions() {
        let set = |s: &mut Summary, name: &str, v: f64| {
            ts(s)
                .conditions
                .iter_mut()
                .find(|c| c.name == name)
                .unwrap()
                .rmse_m = v;
        };
        // Learning without transfer tracks too: the Master data are not needed.
        let mut s = summary();
        set(&mut s, "no_transfer_continued", 0.005);
        let c = claim(&s, 4);
        assert_eq!(c.verdict, Verdict::Partly);
        assert!(c.reason.unwrap().contains("burn-in data suffice"));
        // Transfer does not track but helps.
        let mut s = summary();
        set(&mut s, "transfer_continued", 0.05);
        assert_eq!(verdict(&s, 4), Verdict::Partly);
        // Transfer makes nothing better.
        set(&mut s, "transfer_stopped", 0.2);
        set(&mut s, "transfer_continued", 0.12);
        assert_eq!(verdict(&s, 4), Verdict::DoesNotAgree);
        // The analytic RMSE raises the limit: max(3 × 0.02, 0.01) = 0.06 m.
        let mut s = summary();
        set(&mut s, "analytic", 0.02);
        set(&mut s, "transfer_continued", 0.05);
        assert_eq!(verdict(&s, 4), Verdict::Agrees);
        // A missing condition cannot be judged.
        ts(&mut s)
            .conditions
            .retain(|c| c.name != "transfer_stopped");
        assert_eq!(verdict(&s, 4), Verdict::NotDetermined);
    }

    #[test]
    fn learning_time_verdict_reads_the_curve_without_transfer() {
        let mut s = summary();
        let curve = |s: &mut Summary, pts: &[(f64, f64)]| {
            ts(s).learning_curve = pts
                .iter()
                .map(|&(b, r)| CurvePoint {
                    burn_in_s: b,
                    transfer: false,
                    rmse_m: r,
                })
                .collect();
        };
        curve(&mut s, &[(3.0, 0.1), (10.0, 0.008)]);
        let c = claim(&s, 5);
        assert_eq!(c.verdict, Verdict::DoesNotAgree);
        assert!(c.reason.unwrap().contains("faster than the paper's 20 s"));
        curve(&mut s, &[(3.0, 0.1), (10.0, 0.05)]);
        assert_eq!(verdict(&s, 5), Verdict::NotDetermined);
        curve(&mut s, &[(3.0, 0.1), (300.0, 0.05)]);
        assert_eq!(verdict(&s, 5), Verdict::DoesNotAgree);
        curve(&mut s, &[(3.0, 0.1), (120.0, 0.004)]);
        assert_eq!(verdict(&s, 5), Verdict::Agrees);
    }

    #[test]
    fn figure_verdict_takes_the_closer_desired_eight_and_mentions_clamping() {
        let mut s = summary();
        let ft = s.figure_transfer.as_mut().unwrap();
        ft.desired_similarity.rmse_m = 0.025;
        ft.clamped = 40;
        let c = claim(&s, 6);
        assert_eq!(c.verdict, Verdict::Partly);
        let r = c.reason.unwrap();
        assert!(r.contains("closer to the literal eight"), "{r}");
        assert!(r.contains("40 transferred samples"), "{r}");
        s.figure_transfer.as_mut().unwrap().desired_literal.rmse_m = 0.2;
        assert_eq!(verdict(&s, 6), Verdict::Partly);
        s.figure_transfer
            .as_mut()
            .unwrap()
            .desired_similarity
            .rmse_m = 0.08;
        assert_eq!(verdict(&s, 6), Verdict::DoesNotAgree);
    }

    #[test]
    fn check_finite_names_the_path_of_the_first_nan() {
        let mut s = summary();
        assert_eq!(s.check_finite(), Ok(()));
        id(&mut s).fits[2].rmse_q_rad[3] = f64::NAN;
        assert_eq!(
            s.check_finite(),
            Err("inverse_dynamics.fits[2].rmse_q_rad[3] is NaN".into())
        );
        let mut s = summary();
        ts(&mut s).conditions[1].learn_p99_us = Some(f64::INFINITY);
        assert_eq!(
            s.check_finite(),
            Err("tracking_speedup.conditions[1].learn_p99_us is inf".into())
        );
        let mut s = summary();
        s.timings_s.insert("fit_rough".into(), f64::NAN);
        assert_eq!(s.check_finite(), Err("timings_s.fit_rough is NaN".into()));
    }

    #[test]
    fn a_non_finite_summary_is_refused_before_anything_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let mut input = input();
        input
            .summary
            .figure_transfer
            .as_mut()
            .unwrap()
            .desired_literal
            .max_error_m = f64::NAN;
        let e = write_outputs(dir.path(), &input).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("summary.json"), "{msg}");
        assert!(
            msg.contains("figure_transfer.desired_literal.max_error_m"),
            "{msg}"
        );
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn an_io_error_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        // A directory where summary.json should go.
        std::fs::create_dir(dir.path().join(SUMMARY_JSON)).unwrap();
        let e = write_outputs(dir.path(), &ReportInput::default()).unwrap_err();
        assert!(matches!(e, ReportError::Io { .. }));
        assert!(e.to_string().contains("summary.json"), "{e}");
    }

    #[test]
    fn an_experiment_run_alone_writes_only_its_own_key_and_plots() {
        let dir = tempfile::tempdir().unwrap();
        let full = input();
        let input = ReportInput {
            summary: Summary {
                tracking_speedup: full.summary.tracking_speedup.clone(),
                ..Summary::default()
            },
            tracking: full.tracking.clone(),
            ..ReportInput::default()
        };
        let paths = write_outputs(dir.path(), &input).unwrap();
        let mut names: Vec<String> = paths
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(
            names,
            [
                plots::FIG6_EIGHTS,
                plots::LEARNING_CURVE,
                REPORT_MD,
                SUMMARY_JSON
            ]
        );
        let mut on_disk: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        on_disk.sort();
        assert_eq!(on_disk, names);
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join(SUMMARY_JSON)).unwrap())
                .unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(keys, ["timings_s", "tracking_speedup"]);
        let md = std::fs::read_to_string(dir.path().join(REPORT_MD)).unwrap();
        assert!(!md.contains("III-A"));
        assert!(md.contains("### 4. "));
        assert!(!md.contains("### 1. "));
    }

    #[test]
    fn the_summary_table_has_fixed_width_columns() {
        let table = summary_table(&summary());
        let lines: Vec<&str> = table.lines().collect();
        assert!(lines.len() > 10);
        // Every line that has a value in the "ours" column starts it at the same character.
        let header = lines[0];
        let col = header.find("ours").unwrap();
        let col = header[..col].chars().count();
        for l in &lines[1..] {
            let chars: Vec<char> = l.chars().collect();
            assert!(chars.len() > col, "{l}");
            assert_ne!(chars[col], ' ', "{l}");
            assert_eq!(chars[col - 1], ' ', "{l}");
        }
        assert!(table.contains("direct J=18: MSE (std.)"));
        assert!(table.contains("4e-3"));
        assert_eq!(
            [0.004, 0.35, 3.0, 1.5506e-4, 12345.0, -0.0123].map(num),
            ["4e-3", "0.35", "3", "1.55e-4", "1.23e4", "-0.0123"]
        );
    }
}
