//! Claims 4 and 5 (III-C): transfer lets the learned-model controller track, and how long
//! learning takes without transfer.

use super::super::format::num;
use super::track_limit;
use super::{Claim, Diagnostic, Verdict, paper, thresholds as th};
use crate::sim::summary::{CONDITION_NAMES, Summary, TrackingSpeedup};

pub(super) fn claim_transfer_tracks(ts: &TrackingSpeedup) -> Claim {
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

pub(super) fn claim_learning_time(ts: &TrackingSpeedup) -> Claim {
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

/// Claim 4's diagnostic: the models' own end-effector error on the eight's postures.
pub(super) fn diagnostic_model_error(summary: &Summary) -> Option<Diagnostic> {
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
