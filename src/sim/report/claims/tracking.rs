//! The claims of III-C: transfer lets the learned-model controller track (4), how long
//! learning takes without transfer (5), guarded transfer is never materially worse (7), and
//! transfer speeds up online learning (8).

use super::super::format::num;
use super::{Claim, Diagnostic, Verdict, paper, thresholds as th};
use crate::sim::summary::{CONDITION_NAMES, OnlineSettle, Summary, TrackingSpeedup};

pub(super) fn claim_transfer_tracks(ts: &TrackingSpeedup) -> Claim {
    let title = "Transfer lets the learned-model controller track after the burn-in";
    let paper = format!(
        "after {} s of burn-in, transferred Master samples let the GP-based controller track \
         the figure eight, imperfectly if learning stops (Fig. 6b) and accurately if it \
         continues (Fig. 6c); from the burn-in data alone the arm fails to learn the model",
        paper::BURN_IN_S
    );
    let limit = ts.tracking_limit_m;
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

pub(super) fn claim_learning_time(ts: &TrackingSpeedup) -> Claim {
    let title = "Without transfer, learning takes 20 s to four minutes";
    let (lo, hi) = paper::NO_TRANSFER_LEARN_S;
    let paper = format!(
        "without transfer it takes from {lo} s to four minutes to learn the forward \
         kinematics online (citing [25]); this claim is beyond what the paper itself measures"
    );
    let limit = ts.tracking_limit_m;
    let rule = format!(
        "the learning time is when the online curve without transfer (tracking RMSE over the \
         last loop while learning, against seconds of learning counting the burn-in) first \
         stays at or under {} m (the tracking criterion of claim 4) to the end of the run; \
         agrees if it lies in [{lo}, {hi}] s, does not agree if it lies outside or if the curve \
         runs to {hi} s or more without settling; not determined if it ends earlier without \
         settling",
        num(limit)
    );
    let Some(none) = settle(ts, "none") else {
        return Claim {
            number: 5,
            short: "learning time w/o transfer",
            title,
            paper,
            ours: "no online curve without transfer".into(),
            rule,
            verdict: Verdict::NotDetermined,
            reason: None,
        };
    };
    let describe = |s: Option<&OnlineSettle>| match s {
        Some(OnlineSettle {
            settled_s: Some(t), ..
        }) => format!("from {} s", num(*t)),
        Some(s) => format!(
            "not by the end ({} s, last loop {} m)",
            num(s.ends_s),
            num(s.final_rmse_m)
        ),
        None => "not run".into(),
    };
    let ours = format!(
        "online curves within the limit: without transfer {}, plain transfer {}, guarded \
         transfer {}",
        describe(Some(none)),
        describe(settle(ts, "plain")),
        describe(settle(ts, "guarded"))
    );
    let (verdict, reason) = match none.settled_s {
        Some(t) if (lo..=hi).contains(&t) => (Verdict::Agrees, None),
        Some(t) if t < lo => (
            Verdict::DoesNotAgree,
            Some(format!(
                "learning without transfer tracks within {} s, faster than the paper's {lo} s; \
                 the setup of [25] (its trajectory, controller and learner) is not reproduced \
                 here, so the cause is not determined by these numbers",
                num(t)
            )),
        ),
        Some(t) => (
            Verdict::DoesNotAgree,
            Some(format!(
                "learning without transfer needs {} s, longer than four minutes; the cause is \
                 not determined by these numbers",
                num(t)
            )),
        ),
        None if none.ends_s >= hi => (
            Verdict::DoesNotAgree,
            Some(format!(
                "the curve without transfer is not within the limit after {} s of learning; \
                 the cause is not determined by these numbers",
                num(none.ends_s)
            )),
        ),
        None => (
            Verdict::NotDetermined,
            Some(format!(
                "the curve without transfer is not within the limit by its end at {} s, which \
                 is consistent with the paper's range but does not test it: the curve ends \
                 before {hi} s (`mantra sim experiment transfer-map` runs {hi} s)",
                num(none.ends_s)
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

fn settle<'a>(ts: &'a TrackingSpeedup, transfer: &str) -> Option<&'a OnlineSettle> {
    ts.online_settle.iter().find(|s| s.transfer == transfer)
}

/// The RMSE guarded transfer may reach in a cell whose no-transfer RMSE is `none` and still
/// count as "not materially worse": `max(GUARD_FACTOR × none, none + GUARD_SLACK_M)`.
pub fn guard_bound(none: f64) -> f64 {
    (th::GUARD_FACTOR * none).max(none + th::GUARD_SLACK_M)
}

/// Claim 7 (beyond the paper): guarded transfer is never materially worse than no transfer,
/// in any cell of the transfer map or any III-C condition.
pub(super) fn claim_guarded_never_worse(ts: &TrackingSpeedup) -> Claim {
    let title = "Guarded transfer is never materially worse than no transfer";
    let paper = "beyond the paper: mantra's promise that another robot's data never makes the \
                 model worse, once the transferred rows are oriented by the data and weighed \
                 by a noise of their own"
        .to_string();
    let rule = format!(
        "in every cell of the transfer map and every III-C condition, the guarded RMSE is at \
         most max({} × the no-transfer RMSE, the no-transfer RMSE + {} m); agrees if it holds \
         everywhere, does not agree otherwise",
        th::GUARD_FACTOR,
        th::GUARD_SLACK_M
    );
    let mut pairs: Vec<(String, f64, f64)> = Vec::new();
    for g in ts.grid.iter().filter(|c| c.transfer == "guarded") {
        if let Some(n) = ts.grid.iter().find(|c| {
            c.transfer == "none"
                && c.burn_in_s == g.burn_in_s
                && c.placement == g.placement
                && c.learning == g.learning
        }) {
            pairs.push((
                format!(
                    "burn-in {} s, {} eight, learning {}",
                    num(g.burn_in_s),
                    g.placement,
                    g.learning
                ),
                g.rmse_m,
                n.rmse_m,
            ));
        }
    }
    for (g, n) in [
        ("guarded_transfer_stopped", "no_transfer_stopped"),
        ("guarded_transfer_continued", "no_transfer_continued"),
    ] {
        if let (Some(g), Some(n)) = (ts.condition(g), ts.condition(n)) {
            pairs.push((g.name.clone(), g.rmse_m, n.rmse_m));
        }
    }
    if pairs.is_empty() {
        return Claim {
            number: 7,
            short: "guarded never worse",
            title,
            paper,
            ours: "no guarded cell ran".into(),
            rule,
            verdict: Verdict::NotDetermined,
            reason: None,
        };
    }
    let worse: Vec<&(String, f64, f64)> = pairs
        .iter()
        .filter(|(_, g, n)| *g > guard_bound(*n))
        .collect();
    let better = pairs
        .iter()
        .filter(|(_, g, n)| *n >= th::HELP_FACTOR * *g)
        .count();
    let worst = pairs
        .iter()
        .max_by(|a, b| (a.1 / a.2).total_cmp(&(b.1 / b.2)))
        .map(|(name, g, n)| format!("{name}: {} m against {} m", num(*g), num(*n)))
        .unwrap_or_default();
    let guards: Vec<bool> = ts
        .transfers
        .iter()
        .filter_map(|t| t.guard.as_ref().map(|g| g.transfer_kept))
        .collect();
    let ours = format!(
        "{} of {} comparisons within the bound; guarded at least {}× better than none in {}; \
         the largest ratio guarded / none: {worst}; the transfer guard kept the transferred \
         rows at {} of {} burn-in lengths",
        pairs.len() - worse.len(),
        pairs.len(),
        th::HELP_FACTOR,
        better,
        guards.iter().filter(|k| **k).count(),
        guards.len()
    );
    let verdict = if worse.is_empty() {
        Verdict::Agrees
    } else {
        Verdict::DoesNotAgree
    };
    let reason = (!worse.is_empty()).then(|| {
        format!(
            "guarded transfer is worse than the bound in {}: {}",
            worse.len(),
            worse
                .iter()
                .map(|(name, g, n)| format!(
                    "{name} ({} m, bound {} m)",
                    num(*g),
                    num(guard_bound(*n))
                ))
                .collect::<Vec<_>>()
                .join("; ")
        )
    });
    Claim {
        number: 7,
        short: "guarded never worse",
        title,
        paper,
        ours,
        rule,
        verdict,
        reason,
    }
}

/// Claim 8: transfer speeds up online learning (the paper's headline, read on the online
/// curve).
pub(super) fn claim_transfer_speeds_learning(ts: &TrackingSpeedup) -> Claim {
    let title = "Transfer speeds up learning the tracking controller";
    let paper = "the paper's headline: \"significant improvement on learning forward \
                 kinematics can be achieved when datasets from past experiments are also \
                 considered\"; with transfer, three seconds of learning suffice"
        .to_string();
    let rule = format!(
        "read on the online curves: a transfer speeds learning up if its curve settles within \
         the tracking limit ({} m) and the curve without transfer settles at least {}× later in \
         seconds of learning, or not at all; agrees if plain transfer (the paper's method) \
         does, partly if only guarded transfer does, does not agree otherwise",
        num(ts.tracking_limit_m),
        th::HELP_FACTOR
    );
    let (Some(none), Some(plain), Some(guarded)) = (
        settle(ts, "none"),
        settle(ts, "plain"),
        settle(ts, "guarded"),
    ) else {
        return Claim {
            number: 8,
            short: "transfer speeds learning",
            title,
            paper,
            ours: "the online curves did not all run".into(),
            rule,
            verdict: Verdict::NotDetermined,
            reason: None,
        };
    };
    let faster = |s: &OnlineSettle| match (s.settled_s, none.settled_s) {
        (Some(t), Some(n)) => n >= th::HELP_FACTOR * t,
        (Some(_), None) => true,
        (None, _) => false,
    };
    let at = |s: &OnlineSettle| {
        s.settled_s
            .map_or_else(|| "never".to_string(), |t| format!("{} s", num(t)))
    };
    let ours = format!(
        "settled within the limit: none {}, plain {}, guarded {}",
        at(none),
        at(plain),
        at(guarded)
    );
    let verdict = if faster(plain) {
        Verdict::Agrees
    } else if faster(guarded) {
        Verdict::Partly
    } else {
        Verdict::DoesNotAgree
    };
    let reason = (verdict != Verdict::Agrees).then(|| match none.settled_s {
        Some(t) if t <= ts.burn_in_s + ts.setup.eight_period_s + 1.0 => format!(
            "learning without transfer is within the limit from the first loop ({} s): there \
             is no learning time left for transfer to save",
            num(t)
        ),
        _ => "transfer does not settle sooner; the cause is not determined by these numbers"
            .to_string(),
    });
    Claim {
        number: 8,
        short: "transfer speeds learning",
        title,
        paper,
        ours,
        rule,
        verdict,
        reason,
    }
}

/// Claim 4's diagnostic: the models' own end-effector error on the eight's postures, and the
/// transferred rows' own kinematic error.
pub(super) fn diagnostic_model_error(summary: &Summary) -> Option<Diagnostic> {
    let ts = summary.tracking_speedup.as_ref()?;
    let none = ts.condition("no_transfer_stopped")?.model_rmse_m?;
    let plain = ts.condition("transfer_stopped")?.model_rmse_m?;
    let guarded = ts.condition("guarded_transfer_stopped")?.model_rmse_m;
    let rows = ts
        .transfers
        .iter()
        .find(|t| t.burn_in_s == ts.burn_in_s && t.transfer == "plain");
    let mut measured = format!(
        "the models' own end-effector error on the eight's postures: {} m from the burn-in \
         alone, {} m with the plain transfer",
        num(none),
        num(plain)
    );
    if let Some(g) = guarded {
        measured.push_str(&format!(", {} m with the guarded transfer", num(g)));
    }
    if let Some(r) = rows {
        measured.push_str(&format!(
            "; the {} transferred rows are {} m RMS from the WAM's true kinematics at their joint \
             positions",
            r.rows,
            num(r.rows_fk_rmse_m)
        ));
    }
    let limit = ts.tracking_limit_m;
    let mut why = Vec::new();
    if none <= limit {
        why.push(format!(
            "the burn-in alone already knows the eight's postures to {} m, within the tracking \
             limit ({} m)",
            num(none),
            num(limit)
        ));
    }
    if plain > 2.0 * none {
        why.push(format!(
            "the plain transfer makes the model's kinematics worse ({} m against {} m): rough \
             alignment matches only the mean and covariance of the two data sets (claim 3), so \
             the transferred (q, x) pairs follow the WAM's kinematics only {}, and weighted like \
             the arm's own rows they outnumber them",
            num(plain),
            num(none),
            rows.map_or_else(
                || "approximately".to_string(),
                |r| format!("to {} m", num(r.rows_fk_rmse_m))
            )
        ));
    }
    let explains = (!why.is_empty()).then(|| why.join("; "));
    Some(Diagnostic { measured, explains })
}
