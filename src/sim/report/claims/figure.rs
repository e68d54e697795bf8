//! Claim 6 (III-B): a figure eight transfers directly.

use super::super::format::num;
use super::{Claim, Diagnostic, Verdict, thresholds as th};
use crate::sim::summary::{FigureTransfer, Summary};

pub(super) fn claim_figure_transfer(ft: &FigureTransfer) -> Claim {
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

/// Claim 6's diagnostic: the same transfer of a noise-free eight.
pub(super) fn diagnostic_noise_free(summary: &Summary) -> Option<Diagnostic> {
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
