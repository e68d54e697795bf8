//! Claims 1–3 (III-A): direct transfer is accurate, the error flattens above some J, rough
//! alignment recovers only the mean and the variance.

use super::super::format::{max_of, num, pct};
use super::{Claim, Diagnostic, Verdict, paper, thresholds as th};
use crate::sim::summary::{FitMethod, IdFit, InverseDynamics, Summary, Sweep};
use std::fmt::Write as _;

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

pub(super) fn claim_direct_accurate(id: &InverseDynamics) -> Claim {
    let paper = format!(
        "direct correspondence transfers joint positions and torques accurately for every \
         joint (Fig. 3a/b, 4a/b, J = {}); footnote 2 puts the MSE at about {:.0e} (raw \
         units, pulled down by joints that barely move)",
        paper::ID_LATENT_DIM,
        paper::DIRECT_MSE
    );
    let rule = format!(
        "in the paper's own measure: agrees if the MSE in raw units (averaged over rows and \
         target columns) is ≤ {:.0e} (the paper's footnote value), partly if ≤ {:.0e}, otherwise \
         does not agree; the standardized MSE (the share of target variance left unexplained) \
         is reported beside it",
        th::DIRECT_ACCURATE_RAW_MSE,
        th::DIRECT_PARTLY_RAW_MSE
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
    let raw = fit.mse_raw;
    let mut ours = format!(
        "direct at J = {}{}: raw MSE {} (the paper's measure), standardized MSE {}",
        fit.latent_dim,
        if fit.auto { " (auto)" } else { "" },
        num(raw),
        num(fit.mse_standardized)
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
    let verdict = if raw <= th::DIRECT_ACCURATE_RAW_MSE {
        Verdict::Agrees
    } else if raw <= th::DIRECT_PARTLY_RAW_MSE {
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
            "even the best held-out MSE of the sweep is {} standardized (at J = {}), so no \
             choice of J explains more than {} of the target variance: on these data a linear \
             map between the latent spaces leaves that much unexplained",
            num(s.best),
            s.best_j,
            pct(1.0 - s.best)
        ),
        (Some(s), Some(m)) if m > th::DIRECT_ACCURATE_MSE && s.best_j > fit.latent_dim => format!(
            "the sweep's held-out MSE is {} at J = {} but {} at J = {}: J = {} is too small for \
             these data",
            num(m),
            fit.latent_dim,
            num(s.best),
            s.best_j,
            fit.latent_dim
        ),
        _ => "the cause is not determined by these numbers".into(),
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

pub(super) fn claim_sweep_flattens(sweep: &Sweep) -> Claim {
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

pub(super) fn claim_rough_mean_variance(id: &InverseDynamics) -> Claim {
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

/// Claim 1's diagnostic: the columns that dominate the standardized MSE, and why when they
/// are columns that barely move (their spread is measurement noise no map can predict).
pub(super) fn diagnostic_direct(summary: &Summary) -> Option<Diagnostic> {
    let fit = claim1_fit(summary.inverse_dynamics.as_ref()?)?;
    let (worst, worst_mse) = fit.worst_columns.first()?;
    let names: Vec<&str> = fit
        .worst_columns
        .iter()
        .filter(|(_, m)| *m >= 0.5)
        .map(|(n, _)| n.as_str())
        .collect();
    let mut measured = format!(
        "largest standardized column errors {}",
        fit.worst_columns
            .iter()
            .map(|(n, m)| format!("{n} {}", num(*m)))
            .collect::<Vec<_>>()
            .join(", ")
    );
    if fit.mse_standardized > th::DIRECT_ACCURATE_MSE && *worst_mse >= 0.5 {
        let _ = write!(
            measured,
            ": the standardized MSE ({}) is dominated by columns such as {} (worst: {worst}, \
             {}) whose error is at least half their whole spread; those joints barely move in \
             this task, so their spread is measurement noise that no map can predict (the \
             paper's footnote 2 notes such joints from the other side)",
            num(fit.mse_standardized),
            names.join(", "),
            num(*worst_mse)
        );
    }
    Some(Diagnostic {
        measured,
        explains: None,
    })
}
