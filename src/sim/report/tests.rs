//! Tests of the report: verdicts flip when the numbers change, files and plots are written.

use super::format::num;
use super::*;
use crate::sim::plots;
use crate::sim::summary::{
    CONDITION_NAMES, Condition, FigureTraces, FigureTransfer, FitMethod, GridCell, IdFit, IdTraces,
    InverseDynamics, OnlinePoint, OnlineSettle, PathError, Summary, Sweep, SweepPoint, Traces,
    TrackingSetup, TrackingSpeedup, TrackingTraces,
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
    let pair = |name: &str, family: &str, d: f64, scale: f64| crate::sim::summary::BreakdownPair {
        name: name.into(),
        family: family.into(),
        difference: d,
        target_joints: 4,
        lpa_clusters: if scale > 1.0 { 4 } else { 1 },
        holdout_direct_standardized: 1e-4 * scale * scale,
        holdout_lpa_standardized: 1e-4 * scale,
        figure_direct_m: 1e-4,
        figure_lpa_m: 2e-4 * scale,
        fk_own_few_m: 1.5e-3,
        fk_own_many_m: 1e-3,
        fk_few_plus_direct_m: 1.6e-3,
        fk_few_plus_lpa_m: 1.55e-3,
    };
    Summary {
        breakdown: Some(crate::sim::summary::Breakdown {
            latent_dim: 7,
            motion_rows: 2000,
            test_rows: 1000,
            few_rows: 200,
            many_rows: 1000,
            transferred_rows: 800,
            pairs: vec![
                pair("identical", "identical", 0.0, 1.0),
                pair("links x2", "links", 2.0, 10.0),
            ],
        }),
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
        tracking_speedup: Some(tracking()),
        timings_s,
    }
}

/// III-C in the paper's picture (made up): the burn-in alone fails, plain and guarded
/// transfer track, guarded is never materially worse, and transfer speeds learning up.
fn tracking() -> TrackingSpeedup {
    let mut grid = Vec::new();
    for b in [1.0, 3.0, 10.0] {
        for place in ["small", "paper", "large"] {
            for (learning, scale) in [("stopped", 1.0), ("continued", 0.1)] {
                for (transfer, rmse) in [("none", 0.2), ("plain", 0.03), ("guarded", 0.02)] {
                    grid.push(GridCell {
                        burn_in_s: b,
                        placement: place.into(),
                        transfer: transfer.into(),
                        learning: learning.into(),
                        rmse_m: rmse * scale,
                        max_error_m: 2.0 * rmse * scale,
                        model_rmse_m: None,
                    });
                }
            }
        }
    }
    let cell = |t: &str, l: &str| {
        grid.iter()
            .find(|c| {
                c.burn_in_s == 3.0 && c.placement == "paper" && c.transfer == t && c.learning == l
            })
            .unwrap()
            .rmse_m
    };
    let conditions = vec![
        condition("no_transfer_stopped", cell("none", "stopped")),
        condition("no_transfer_continued", cell("none", "continued")),
        condition("transfer_stopped", cell("plain", "stopped")),
        condition("transfer_continued", 0.006),
        condition("guarded_transfer_stopped", cell("guarded", "stopped")),
        condition("guarded_transfer_continued", cell("guarded", "continued")),
        condition("analytic", 0.002),
    ];
    let settle = |transfer: &str, at: Option<f64>| OnlineSettle {
        transfer: transfer.into(),
        settled_s: at,
        final_rmse_m: 0.003,
        ends_s: 243.0,
    };
    TrackingSpeedup {
        burn_in_s: 3.0,
        setup: TrackingSetup {
            eight_center_m: [0.39, 0.0, 0.4],
            eight_size_m: 0.12,
            eight_plane: "x-y".into(),
            eight_period_s: 8.0,
            eight_tracked_s: 17.0,
            burn_in_start: "the trefoil's initial posture".into(),
            burn_in_start_posture_rad: vec![0.0, 0.1, 0.0, 1.9],
            burn_in_model_rmse_on_eight_m: 0.05,
            burn_in_reach_m: vec![(3.0, 0.19)],
            placements: Vec::new(),
        },
        tracking_limit_m: 0.01,
        conditions,
        grid,
        analytic: Vec::new(),
        transfers: Vec::new(),
        online_curve: (0..120)
            .flat_map(|k| {
                let t = 11.0 + k as f64;
                [
                    ("none", 0.25 / (t / 30.0)),
                    ("plain", 0.02 / (t / 5.0)),
                    ("guarded", 0.01 / (t / 5.0)),
                ]
                .map(|(n, r)| OnlinePoint {
                    t_s: t,
                    transfer: n.into(),
                    rmse_m: r,
                })
            })
            .collect(),
        online_settle: vec![
            settle("none", Some(60.0)),
            settle("plain", Some(11.0)),
            settle("guarded", Some(11.0)),
        ],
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
            .map(|&s| amp * (std::f64::consts::TAU * s / 8.0 * (1 + j % 3) as f64 + phase).sin())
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
                let spread = [0.5, 0.2, 0.03, 0.005, 0.02, 0.002, 0.002][i];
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
        plots::TRANSFER_MAP,
        plots::ONLINE_CURVE,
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
    let analytic = v["tracking_speedup"]["conditions"][6].as_object().unwrap();
    assert_eq!(analytic["name"], "analytic");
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
    // Figs. 3 (2), 4 (2), 5, 6, the transfer map, the online curve and the breakdown.
    assert_eq!(pngs.len(), 9);
    assert!(md.contains("## Where the linear map breaks down"));
    assert!(md.contains("| links x2 | 4 |"), "{md}");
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
    // Claim 5: without transfer the synthetic curve settles at 60 s.
    assert_eq!(
        verdicts,
        [1, 2, 3, 4, 5, 6, 7, 8]
            .map(|n| (n, Verdict::Agrees))
            .to_vec(),
        "{:#?}",
        discussion(&s)
    );
    assert!(discussion(&s).iter().all(|c| c.reason.is_none()));
}

#[test]
fn claim_one_is_judged_in_the_papers_raw_measure_and_the_sweep_says_why_it_fails() {
    let mut s = summary();
    // A standardized MSE far above 1 % does not decide: the paper's measure is raw.
    id(&mut s).fits[0].mse_standardized = 0.4;
    assert_eq!(verdict(&s, 1), Verdict::Agrees);
    let c = claim(&s, 1);
    assert!(
        c.ours.contains("raw MSE 1e-3") && c.ours.contains("standardized MSE 0.4"),
        "{}",
        c.ours
    );
    id(&mut s).fits[0].mse_raw = 5e-3;
    assert_eq!(verdict(&s, 1), Verdict::Partly);
    id(&mut s).fits[0].mse_raw = 0.05;
    let c = claim(&s, 1);
    assert_eq!(c.verdict, Verdict::DoesNotAgree);
    // The held-out sweep is fine at this J: the reason does not blame J.
    assert!(c.reason.unwrap().contains("not determined"));
    // At J = 5 the sweep is still at 0.11 and reaches 1e-4 at J = 21: J is too small.
    id(&mut s).fits[0].latent_dim = 5;
    let c = claim(&s, 1);
    assert_eq!(c.verdict, Verdict::DoesNotAgree);
    assert!(c.reason.unwrap().contains("J = 5 is too small"));
    // If no J explains 99 %, the reason says so.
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
    // The tracking limit the experiment stored is the one the verdict uses.
    let mut s = summary();
    ts(&mut s).tracking_limit_m = 0.06;
    set(&mut s, "transfer_continued", 0.05);
    set(&mut s, "no_transfer_continued", 0.07);
    assert_eq!(verdict(&s, 4), Verdict::Agrees);
    // A missing condition cannot be judged.
    ts(&mut s)
        .conditions
        .retain(|c| c.name != "transfer_stopped");
    assert_eq!(verdict(&s, 4), Verdict::NotDetermined);
}

#[test]
fn learning_time_verdict_reads_when_the_online_curve_without_transfer_settles() {
    let mut s = summary();
    let none = |s: &mut Summary, settled: Option<f64>, ends: f64| {
        let n = ts(s)
            .online_settle
            .iter_mut()
            .find(|x| x.transfer == "none")
            .unwrap();
        n.settled_s = settled;
        n.ends_s = ends;
    };
    none(&mut s, Some(11.0), 123.0);
    let c = claim(&s, 5);
    assert_eq!(c.verdict, Verdict::DoesNotAgree);
    assert!(c.reason.unwrap().contains("faster than the paper's 20 s"));
    none(&mut s, None, 123.0);
    assert_eq!(verdict(&s, 5), Verdict::NotDetermined);
    none(&mut s, None, 243.0);
    assert_eq!(verdict(&s, 5), Verdict::DoesNotAgree);
    none(&mut s, Some(300.0), 400.0);
    assert_eq!(verdict(&s, 5), Verdict::DoesNotAgree);
    none(&mut s, Some(120.0), 243.0);
    assert_eq!(verdict(&s, 5), Verdict::Agrees);
    ts(&mut s).online_settle.clear();
    assert_eq!(verdict(&s, 5), Verdict::NotDetermined);
}

#[test]
fn guarded_verdict_holds_only_if_every_cell_is_within_the_bound() {
    let mut s = summary();
    assert_eq!(verdict(&s, 7), Verdict::Agrees);
    // max(1.25 × none, none + 1 mm): with none at 2 mm the bound is 3 mm.
    fn cell<'a>(s: &'a mut Summary, t: &str) -> &'a mut GridCell {
        ts(s)
            .grid
            .iter_mut()
            .find(|c| {
                c.burn_in_s == 10.0
                    && c.placement == "large"
                    && c.learning == "continued"
                    && c.transfer == t
            })
            .unwrap()
    }
    cell(&mut s, "none").rmse_m = 0.002;
    cell(&mut s, "guarded").rmse_m = 0.0029;
    assert_eq!(verdict(&s, 7), Verdict::Agrees);
    cell(&mut s, "guarded").rmse_m = 0.0031;
    let c = claim(&s, 7);
    assert_eq!(c.verdict, Verdict::DoesNotAgree);
    assert!(
        c.reason
            .unwrap()
            .contains("burn-in 10 s, large eight, learning continued")
    );
    // Far above a millimetre the factor decides: 1.25 × 0.2 m.
    let mut s = summary();
    cell(&mut s, "none").rmse_m = 0.2;
    cell(&mut s, "guarded").rmse_m = 0.249;
    assert_eq!(verdict(&s, 7), Verdict::Agrees);
    cell(&mut s, "guarded").rmse_m = 0.251;
    assert_eq!(verdict(&s, 7), Verdict::DoesNotAgree);
    // The III-C conditions count too.
    let mut s = summary();
    ts(&mut s)
        .conditions
        .iter_mut()
        .find(|c| c.name == "guarded_transfer_stopped")
        .unwrap()
        .rmse_m = 0.9;
    assert_eq!(verdict(&s, 7), Verdict::DoesNotAgree);
    assert_eq!(guard_bound(0.002), 0.003);
    assert_eq!(guard_bound(0.2), 0.25);
}

#[test]
fn speed_up_verdict_compares_when_the_online_curves_settle() {
    let mut s = summary();
    assert_eq!(verdict(&s, 8), Verdict::Agrees);
    let set = |s: &mut Summary, t: &str, at: Option<f64>| {
        ts(s)
            .online_settle
            .iter_mut()
            .find(|x| x.transfer == t)
            .unwrap()
            .settled_s = at;
    };
    // Plain settles at 40 s against none's 60 s: not twice as fast.
    set(&mut s, "plain", Some(40.0));
    assert_eq!(verdict(&s, 8), Verdict::Partly);
    set(&mut s, "guarded", None);
    assert_eq!(verdict(&s, 8), Verdict::DoesNotAgree);
    // Without transfer the curve settles within the first loop: nothing to speed up.
    set(&mut s, "none", Some(11.0));
    let c = claim(&s, 8);
    assert_eq!(c.verdict, Verdict::DoesNotAgree);
    assert!(c.reason.unwrap().contains("first loop"));
    // Transfer settles where none never does.
    set(&mut s, "none", None);
    set(&mut s, "plain", Some(100.0));
    assert_eq!(verdict(&s, 8), Verdict::Agrees);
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
            plots::ONLINE_CURVE,
            REPORT_MD,
            SUMMARY_JSON,
            plots::TRANSFER_MAP,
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
