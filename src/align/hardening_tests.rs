//! Tests of the hardening of the alignment core (issue 11): the `auto` rule on `log mse`, the
//! sweep's cap at the ranks, messages that name the right field and cause, and sizes that are
//! checked before anything is allocated. Data are seeded; tolerances are stated per test.

use super::synthetic::LatentLinear;
use super::tests::spec;
use super::*;
use crate::error::Error;

fn points(mse: &[f64]) -> Vec<SweepPoint> {
    mse.iter()
        .enumerate()
        .map(|(i, m)| SweepPoint { j: i + 1, mse: *m })
        .collect()
}

/// The former rule, kept here only as the reference the defect was found with.
fn former_rule(points: &[SweepPoint], baseline: f64) -> usize {
    let min = points.iter().map(|p| p.mse).fold(f64::INFINITY, f64::min);
    let span = (baseline - min).max(0.0);
    points
        .iter()
        .find(|p| p.mse - min <= 0.01 * span)
        .unwrap()
        .j
}

// ----- the auto rule -----

#[test]
fn the_auto_rule_suggests_the_rank_at_every_noise_level_from_1e_minus_4_to_1e_minus_2() {
    for r in [3usize, 6, 12] {
        for (k, noise) in [1e-4, 1e-3, 1e-2].into_iter().enumerate() {
            let g = LatentLinear::new(spec(
                4_000,
                r + 6,
                r + 4,
                r,
                noise,
                100 + 10 * r as u64 + k as u64,
            ));
            let (s, t) = g.generate();
            let res = sweep_direct(
                &PairedSlices::new(&s, r + 6, &t, r + 4),
                &SweepParams::default(),
            )
            .unwrap();
            // At noise 1e-4 the noise eigenvalues may fall under the rank tolerance (1e-10 of
            // λ_1), then the sweep ends at r; above that it must go past the knee.
            assert!(
                res.j_max > r || (noise == 1e-4 && res.j_max == r),
                "r = {r}, noise {noise}: the sweep must reach above the rank ({})",
                res.j_max
            );
            assert_eq!(res.auto_j, r, "r = {r}, noise {noise}: {:?}", res.points);
        }
    }
}

#[test]
fn the_rank_six_example_is_decided_at_the_drop_by_decades_not_before_it() {
    // Rank 6, noise 1e-3, 12 → 10 columns, 4000 rows, a weak sixth latent (scale 0.4 against
    // 6..2): the held-out MSE drops by orders of magnitude from J = 5 to J = 6, and J = 5 is
    // within 1 % of the baseline's span, so the former rule said 5.
    let g = LatentLinear::with_latent_scales(
        spec(4_000, 12, 10, 6, 1e-3, 66),
        &[6.0, 5.0, 4.0, 3.0, 2.0, 0.4],
    );
    let (s, t) = g.generate();
    let res = sweep_direct(&PairedSlices::new(&s, 12, &t, 10), &SweepParams::default()).unwrap();
    let mse = |j: usize| res.points[j - 1].mse;
    assert!(mse(5) > 1e3 * mse(6), "{:?}", res.points);
    // Above the knee the floor falls by a few percent per component, not by decades.
    for j in 7..=res.j_max {
        assert!(
            mse(j) > mse(6) / 1.5,
            "a floor above the knee: {:?}",
            res.points
        );
    }
    assert_eq!(
        former_rule(&res.points, res.baseline_mse),
        5,
        "{:?}",
        res.points
    );
    assert_eq!(res.auto_j, 6);
}

#[test]
fn a_gradually_flattening_curve_is_followed_until_five_percent_of_its_log_fall_is_left() {
    // mse(J) = 0.01 (1 + u_J), u_J = 10 · 0.7^J, J = 1..30, baseline 1. By hand: the whole fall
    // is L = ln(1 / (0.01 · 1.000225)) = 4.60495; τ L = 0.230248 = ln 1.25890, so the rule needs
    // 1 + u_J ≤ 1.25890 · 1.000225, u_J ≤ 0.259183, J ≥ 10.24 → 11 (J = 10 leaves 1.2822).
    let mse: Vec<f64> = (1..=30)
        .map(|j| 0.01 * (1.0 + 10.0 * 0.7f64.powi(j)))
        .collect();
    let pts = points(&mse);
    assert_eq!(AutoRule::default().pick(&pts, 1.0), Some(11));
    // τ = 0.1: 1 + u_J ≤ e^0.460495 · 1.000225 = 1.585090, u_J ≤ 0.585090, J ≥ 7.96 → 8.
    let coarse = AutoRule {
        rel_log_gain: 0.1,
        ..AutoRule::default()
    };
    assert_eq!(coarse.pick(&pts, 1.0), Some(8));
    // The former absolute rule stopped at 0.1 · 0.7^J ≤ 0.0099 → J = 7, with a factor 1.82 of
    // gain still to come.
    assert_eq!(former_rule(&pts, 1.0), 7);
}

#[test]
fn a_uniform_slow_decay_without_a_knee_is_followed_almost_to_its_end() {
    // mse(J) = 1.05^−J, J = 1..20, baseline 2: L = ln 2 + 20 ln 1.05 = 1.66894, τ L = 0.083447;
    // (20 − J) ln 1.05 ≤ 0.083447 ⇔ J ≥ 18.29 → 19.
    let mse: Vec<f64> = (1..=20).map(|j| 1.05f64.powi(-j)).collect();
    assert_eq!(AutoRule::default().pick(&points(&mse), 2.0), Some(19));
}

#[test]
fn noise_floor_wiggles_and_a_rising_floor_above_the_knee_do_not_move_the_choice() {
    // A drop by decades at J = 4, then ±2 % wiggles and a 24 % step on the floor.
    let wiggly = [
        0.6, 0.2, 3e-2, 1e-6, 1.02e-6, 0.78e-6, 0.8e-6, 0.79e-6, 0.8e-6,
    ];
    assert_eq!(AutoRule::default().pick(&points(&wiggly), 1.0), Some(4));
    let rising = [0.5, 1e-2, 1e-5, 1.1e-5, 1.3e-5, 1.6e-5, 2e-5];
    assert_eq!(AutoRule::default().pick(&points(&rising), 1.0), Some(3));
    // A second drop by a factor 100 after a plateau of three components is a real gain
    // (ln 100 = 4.6 of a fall of ln 1e7 = 16.1).
    let second = [0.5, 1e-2, 1e-5, 1e-5, 1e-5, 1e-7, 1e-7];
    assert_eq!(AutoRule::default().pick(&points(&second), 1.0), Some(6));
    // Data with no relation: the MSE never falls below the baseline; J = 1.
    let none = [1.01, 1.02, 1.02, 1.03];
    assert_eq!(AutoRule::default().pick(&points(&none), 1.0), Some(1));
}

#[test]
fn values_below_the_rounding_floor_count_as_equal() {
    // Noise-free data: after J = 2 only rounding error is left; its ratios mean nothing.
    let pts = points(&[0.1, 1e-20, 1e-31, 3e-32, 1e-33]);
    assert_eq!(AutoRule::default().pick(&pts, 1.0), Some(2));
    // Without the floor the rule chases them: L = ln 1e33 = 76.0, τ L = 3.80; J = 3 still has
    // ln 100 = 4.6 to come, J = 4 ln 30 = 3.4.
    let no_floor = AutoRule {
        floor_rel: 0.0,
        ..AutoRule::default()
    };
    assert_eq!(no_floor.pick(&pts, 1.0), Some(4));
    assert_eq!(AutoRule::default().pick(&[], 1.0), None);
}

#[test]
fn the_rule_states_its_name_and_threshold_and_the_sweep_reports_them() {
    let rule = AutoRule::default();
    assert_eq!(AutoRule::NAME, "log-mse-knee");
    assert_eq!(rule.threshold(), 0.05);
    let text = rule.description();
    assert!(
        text.contains("by more than 0.05 of its whole fall"),
        "{text}"
    );
    let g = LatentLinear::new(spec(1_000, 6, 5, 3, 1e-2, 7));
    let (s, t) = g.generate();
    let res = sweep_direct(&PairedSlices::new(&s, 6, &t, 5), &SweepParams::default()).unwrap();
    assert_eq!(res.rule, rule);
    let bad = SweepParams {
        auto: AutoRule {
            rel_log_gain: 1.0,
            ..rule
        },
        ..SweepParams::default()
    };
    let err = sweep_direct(&PairedSlices::new(&s, 6, &t, 5), &bad).unwrap_err();
    assert!(err.to_string().contains("auto.rel_log_gain"), "{err}");
}

#[test]
fn the_rough_auto_rule_keeps_99_percent_of_the_variance_on_both_sides() {
    // Rank 3 with noise 1e-2 of unit-scale columns: three components carry all but ~1e-5 of
    // the standardized variance, two do not carry 99 % (the third latent has scale 1 of 3).
    let g = LatentLinear::new(spec(2_000, 8, 6, 3, 1e-2, 8));
    let (s, t) = g.generate();
    let ps = PcaModel::fit(
        &SliceSource::new(&s, 8),
        &PcaParams::default(),
        Side::Source,
    )
    .unwrap();
    let pt = PcaModel::fit(
        &SliceSource::new(&t, 6),
        &PcaParams::default(),
        Side::Target,
    )
    .unwrap();
    assert!(ps.explained_variance(2) < 0.99 || pt.explained_variance(2) < 0.99);
    assert_eq!(rough_auto_j(&ps, &pt, ROUGH_AUTO_VARIANCE), 3);
}

// ----- the sweep's cap -----

#[test]
fn a_sweep_above_the_ranks_is_capped_at_the_smaller_rank_and_names_that_side() {
    // Noise-free rank 5: 8 source columns (rank 5), 4 target columns (rank 4).
    let g = LatentLinear::new(spec(2_000, 8, 4, 5, 0.0, 21));
    let (s, t) = g.generate();
    let params = SweepParams {
        j_max: Some(32),
        ..SweepParams::default()
    };
    let res = sweep_direct(&PairedSlices::new(&s, 8, &t, 4), &params).unwrap();
    assert_eq!((res.source_rank, res.target_rank), (5, 4));
    assert_eq!(res.j_max, 4);
    assert_eq!(res.points.len(), 4);
    assert_eq!(res.capped_by, Some(Side::Target));
    assert_eq!(res.requested_j_max, Some(32));
    // The mirror image: the source is the narrow side.
    let res = sweep_direct(&PairedSlices::new(&t, 4, &s, 8), &params).unwrap();
    assert_eq!((res.source_rank, res.target_rank, res.j_max), (4, 5, 4));
    assert_eq!(res.capped_by, Some(Side::Source));
    // Within the ranks nothing is capped.
    let within = SweepParams {
        j_max: Some(3),
        ..SweepParams::default()
    };
    let res = sweep_direct(&PairedSlices::new(&s, 8, &t, 4), &within).unwrap();
    assert_eq!((res.j_max, res.capped_by), (3, None));
}

#[test]
fn a_sweep_with_max_dim_zero_or_too_many_folds_names_the_parameter() {
    let g = LatentLinear::new(spec(2_000, 6, 5, 3, 1e-2, 22));
    let (s, t) = g.generate();
    let data = PairedSlices::new(&s, 6, &t, 5);
    let err = sweep_direct(
        &data,
        &SweepParams {
            j_max: Some(0),
            ..SweepParams::default()
        },
    )
    .unwrap_err();
    assert_eq!(err, AlignError::LatentDimZero { field: "max_dim" });
    match Error::from(err) {
        Error::InvalidArgument { field, .. } => assert_eq!(field, "max_dim"),
        other => panic!("{other:?}"),
    }
    let err = sweep_direct(
        &data,
        &SweepParams {
            holdout: Holdout::KFold(MAX_FOLDS + 1),
            ..SweepParams::default()
        },
    )
    .unwrap_err();
    assert!(err.to_string().contains("at most 100"), "{err}");
}

// ----- messages that name the cause -----

#[test]
fn a_column_of_magnitude_1e300_is_reported_as_overflowing_data_naming_side_and_column() {
    let g = LatentLinear::new(spec(1_500, 6, 5, 3, 1e-2, 23));
    let (mut s, mut t) = g.generate();
    for row in s.chunks_exact_mut(6) {
        row[2] *= 1e300;
    }
    let err = fit_direct(&PairedSlices::new(&s, 6, &t, 5), &DirectParams::new(1)).unwrap_err();
    assert_eq!(
        err,
        AlignError::ColumnOverflow {
            side: Side::Source,
            column: 2
        }
    );
    assert!(
        err.to_string().contains("column 2 of the source data"),
        "{err}"
    );
    match Error::from(err) {
        Error::InvalidArgument { field, .. } => assert_eq!(field, "data"),
        other => panic!("{other:?}"),
    }
    let (s, _) = g.generate();
    for row in t.chunks_exact_mut(5) {
        row[4] *= 1e300;
    }
    let err = fit_rough(
        &SliceSource::new(&s, 6),
        &SliceSource::new(&t, 5),
        &RoughParams::new(1, SignPolicy::Positive),
    )
    .unwrap_err();
    assert_eq!(
        err,
        AlignError::ColumnOverflow {
            side: Side::Target,
            column: 4
        }
    );
}

#[test]
fn a_huge_latent_dim_is_reported_against_the_columns_not_the_rows() {
    let g = LatentLinear::new(spec(1_500, 6, 5, 3, 1e-2, 24));
    let (s, t) = g.generate();
    let err = fit_direct(
        &PairedSlices::new(&s, 6, &t, 5),
        &DirectParams::new(1_000_000_001),
    )
    .unwrap_err();
    assert_eq!(
        err,
        AlignError::LatentDimAboveColumns {
            field: "latent_dim",
            side: Side::Source,
            j: 1_000_000_001,
            cols: 6
        }
    );
    let msg = err.to_string();
    assert!(
        msg.contains("latent_dim = 1000000001 exceeds the 6 columns of the source data"),
        "{msg}"
    );
    assert!(!msg.contains("rows"), "{msg}");
    // The same from the moments entry point the sweep and the constrained fits use.
    let joint = joint_moments(&PairedSlices::new(&s, 6, &t, 5)).unwrap();
    let err = fit_direct_from_moments(&joint, 6, &DirectParams::new(6)).unwrap_err();
    assert!(
        matches!(
            err,
            AlignError::LatentDimAboveColumns {
                side: Side::Target,
                cols: 5,
                ..
            }
        ),
        "{err:?}"
    );
}

// ----- resampling -----

fn uniform(rows: usize, step: f64) -> Vec<f64> {
    (0..rows)
        .flat_map(|k| {
            [
                k as f64 * step,
                (0.01 * k as f64).sin(),
                (0.02 * k as f64).cos(),
            ]
        })
        .collect()
}

#[test]
fn time_steps_of_1e_minus_300_are_refused_naming_the_time_column_and_step() {
    let data = uniform(100, 1e-300);
    let err = resample(&data, 3, 0, &Grid::Times(vec![5e-299, 6e-299])).unwrap_err();
    assert!(
        matches!(err, AlignError::TimeStepTooSmall { time_col: 0, step, .. } if step > 0.0 && step < 2e-300),
        "{err:?}"
    );
    let msg = err.to_string();
    assert!(
        msg.contains("time column 0") && msg.contains("e-300"),
        "{msg}"
    );
    assert!(!msg.contains("NaN"), "{msg}");
    match Error::from(err) {
        Error::InvalidArgument { field, .. } => assert_eq!(field, "time"),
        other => panic!("{other:?}"),
    }
    // Milliseconds-scale steps of ordinary data are fine.
    assert!(resample(&uniform(100, 1e-3), 3, 0, &Grid::Rate(2000.0)).is_ok());
}

#[test]
fn a_rate_of_1e12_hz_on_3_s_is_refused_with_the_row_count_before_allocating() {
    let data = uniform(301, 0.01); // 3 s at 100 Hz
    let err = resample(&data, 3, 0, &Grid::Rate(1e12)).unwrap_err();
    assert_eq!(
        err,
        AlignError::GridTooLarge {
            field: "rate_hz",
            rows: 3_000_000_000_001,
            cols: 3,
            max_values: DEFAULT_MAX_VALUES
        }
    );
    let msg = err.to_string();
    assert!(
        msg.contains("rate_hz") && msg.contains("3000000000001"),
        "{msg}"
    );
    assert!(matches!(Error::from(err), Error::ResourceExhausted(_)));
    // The caller's limit is the one applied: 301 rows × 3 fit in 903 values, not in 902.
    assert!(resample_limited(&data, 3, 0, &Grid::Rate(100.0), 903).is_ok());
    assert!(matches!(
        resample_limited(&data, 3, 0, &Grid::Rate(100.0), 902).unwrap_err(),
        AlignError::GridTooLarge { rows: 301, .. }
    ));
    let grid: Vec<f64> = (0..100).map(|k| k as f64 * 0.01).collect();
    assert!(matches!(
        resample_limited(&data, 3, 0, &Grid::Times(grid), 299).unwrap_err(),
        AlignError::GridTooLarge {
            field: "grid",
            rows: 100,
            ..
        }
    ));
}

#[test]
fn times_reaching_1e300_are_refused_instead_of_overflowing_a_capacity() {
    let data = uniform(10, 1e300);
    let err = resample(&data, 3, 0, &Grid::Rate(1.0)).unwrap_err();
    assert!(
        matches!(err, AlignError::GridTooLarge { rows: u64::MAX, .. }),
        "{err:?}"
    );
    assert!(
        err.to_string()
            .contains("asks for more than 1.8446744073709552e19 output rows"),
        "{err}"
    );
    // On the data's own times the steps of 1e300 square past f64::MAX inside the spline: that
    // is named as the time column's fault, never as NaN in the data.
    let times: Vec<f64> = (0..10).map(|k| k as f64 * 1e300).collect();
    let err = resample(&data, 3, 0, &Grid::Times(times)).unwrap_err();
    assert!(
        matches!(err, AlignError::SplineNonFinite { time_col: 0, .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("time column 0"), "{err}");
}
