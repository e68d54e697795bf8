//! Tests of the constrained alignments. Data are seeded; tolerances are stated per test.

use super::constrained::solve_rows_for_test;
use super::synthetic::{LatentLinear, LatentLinearSpec};
use super::*;
use crate::linalg::Matrix;
use faer::Mat;

const DS: usize = 6;
const DT: usize = 5;
const J: usize = 3;

fn data(rows: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    LatentLinear::new(LatentLinearSpec {
        rows,
        source_cols: DS,
        target_cols: DT,
        latent_dim: 3,
        noise_sd: 0.3,
        offset: 5.0,
        seed,
    })
    .generate()
}

fn transfer(model: &AlignmentModel, source: &[f64]) -> Vec<f64> {
    let mut out = Vec::new();
    model
        .transformer()
        .transfer_source(&SliceSource::new(source, DS), &mut |c| {
            out.extend_from_slice(c);
            Ok(())
        })
        .unwrap();
    out
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn names() -> Vec<String> {
    (0..DT).map(|c| format!("t{c}")).collect()
}

/// Per column: `(min, max)` of the given row-major values.
fn ranges(values: &[f64], d: usize) -> Vec<(f64, f64)> {
    (0..d)
        .map(|c| {
            values
                .chunks_exact(d)
                .fold((f64::MAX, f64::MIN), |(lo, hi), r| {
                    (lo.min(r[c]), hi.max(r[c]))
                })
        })
        .collect()
}

/// Bounds that cut `shrink` of each side of the unconstrained transferred range.
fn shrunk_bounds(unconstrained: &[f64], cols: &[usize], shrink: f64) -> Vec<ColumnBound> {
    let r = ranges(unconstrained, DT);
    cols.iter()
        .map(|&c| {
            let (lo, hi) = r[c];
            let w = hi - lo;
            ColumnBound {
                column: c,
                name: format!("t{c}"),
                lo: lo + shrink * w,
                hi: hi - shrink * w,
            }
        })
        .collect()
}

fn max_relative_violation(transferred: &[f64], bounds: &[ColumnBound]) -> f64 {
    let mut worst = 0.0f64;
    for row in transferred.chunks_exact(DT) {
        for b in bounds {
            let v = row[b.column];
            worst = worst.max((b.lo - v).max(v - b.hi).max(0.0) / (b.hi - b.lo));
        }
    }
    worst
}

#[test]
fn bounded_with_inactive_bounds_equals_the_closed_form_direct_fit() {
    let (s, t) = data(2000, 1);
    let pair = PairedSlices::new(&s, DS, &t, DT);
    let params = DirectParams::new(J);
    let direct = fit_direct(&pair, &params).unwrap();
    let bounds = target_range_bounds(&SliceSource::new(&t, DT), &names(), 1.0).unwrap();
    let fit = fit_direct_constrained(
        &pair,
        &params,
        Method::Bounded,
        &ConstraintParams::bounds(bounds),
    )
    .unwrap();
    assert_eq!(fit.report.status, SolveStatus::Solved);
    assert_eq!(fit.report.max_violation, 0.0);
    // 1e-6 absolute on A (entries of order 1) and on transferred rows (values of order 10).
    let da = max_abs_diff(&fit.model.a.data, &direct.a.data);
    assert!(da < 1e-6, "A differs by {da}");
    let dx = max_abs_diff(&transfer(&fit.model, &s), &transfer(&direct, &s));
    assert!(dx < 1e-6, "transferred rows differ by {dx}");
    println!("inactive bounds: max |ΔA| {da:.1e}, max |Δ transferred| {dx:.1e}");
    assert!((fit.report.objective - fit.report.unconstrained_objective).abs() < 1e-9);
    assert_eq!(fit.model.method, Method::Bounded);
}

#[test]
fn bounded_with_active_bounds_keeps_every_training_row_within_them() {
    let (s, t) = data(3000, 2);
    let pair = PairedSlices::new(&s, DS, &t, DT);
    let params = DirectParams::new(J);
    let direct = fit_direct(&pair, &params).unwrap();
    let free = transfer(&direct, &s);
    let bounds = shrunk_bounds(&free, &[0, 2, 4], 0.15);
    assert!(
        max_relative_violation(&free, &bounds) > 0.05,
        "bounds must be active"
    );
    let fit = fit_direct_constrained(
        &pair,
        &params,
        Method::Bounded,
        &ConstraintParams::bounds(bounds.clone()),
    )
    .unwrap();
    let out = transfer(&fit.model, &s);
    let worst = max_relative_violation(&out, &bounds);
    // The tolerance: 1e-7 relative to the range, on every training row.
    assert!(worst <= 1e-7, "violation {worst}");
    assert!(fit.report.max_violation <= 1e-7);
    println!(
        "active bounds: worst violation {worst:.1e}, train mse {:.6} vs {:.6} unconstrained, {} \
         bound rows, {} rounds, {} iterations",
        fit.model.train_mse.unwrap(),
        direct.train_mse.unwrap(),
        fit.report.constraints,
        fit.report.rounds,
        fit.report.iterations
    );
    assert!((fit.report.max_violation - worst).abs() < 1e-12);
    // A constrained optimum cannot beat the unconstrained one.
    let (mse, mse0) = (fit.model.train_mse.unwrap(), direct.train_mse.unwrap());
    assert!(
        mse >= mse0 - 1e-12,
        "constrained {mse} < unconstrained {mse0}"
    );
    assert!(fit.report.objective >= fit.report.unconstrained_objective - 1e-12);
    // The generated set is far smaller than 2 rows per sample and bounded column.
    assert!(fit.report.constraints < 2 * 3000 * 3 / 10);
    assert!(fit.report.rounds >= 2);
    assert_eq!(fit.report.rows_checked, 3000);
}

#[test]
fn the_objective_and_train_mse_agree_up_to_the_constant_of_the_discarded_components() {
    // E‖z_t − V_t A s‖² = E‖t − A s‖² + (variance outside the J target components), so the
    // objective difference between two maps equals D_t × the train_mse difference.
    let (s, t) = data(1500, 3);
    let pair = PairedSlices::new(&s, DS, &t, DT);
    let params = DirectParams::new(J);
    let direct = fit_direct(&pair, &params).unwrap();
    let bounds = shrunk_bounds(&transfer(&direct, &s), &[1, 3], 0.2);
    let fit = fit_direct_constrained(
        &pair,
        &params,
        Method::Bounded,
        &ConstraintParams::bounds(bounds),
    )
    .unwrap();
    let d_obj = fit.report.objective - fit.report.unconstrained_objective;
    let d_mse = DT as f64 * (fit.model.train_mse.unwrap() - direct.train_mse.unwrap());
    assert!((d_obj - d_mse).abs() < 1e-9, "{d_obj} vs {d_mse}");
}

#[test]
fn sparse_with_zero_weight_equals_the_direct_fit_and_zeros_grow_with_the_weight() {
    let (s, t) = data(2000, 4);
    let pair = PairedSlices::new(&s, DS, &t, DT);
    let params = DirectParams::new(J);
    let direct = fit_direct(&pair, &params).unwrap();
    let zero =
        fit_direct_constrained(&pair, &params, Method::Sparse, &ConstraintParams::l1(0.0)).unwrap();
    let da = max_abs_diff(&zero.model.a.data, &direct.a.data);
    assert!(da < 1e-6, "l1 = 0 differs from direct by {da}");
    let mut last = 0;
    let mut counts = Vec::new();
    for l1 in [0.0, 0.05, 0.5, 2.0, 50.0] {
        let fit = fit_direct_constrained(&pair, &params, Method::Sparse, &ConstraintParams::l1(l1))
            .unwrap();
        let zeros = fit.model.a.data.iter().filter(|v| **v == 0.0).count();
        assert_eq!(zeros, fit.report.zeros);
        assert!(
            zeros >= last,
            "zeros fell from {last} to {zeros} at l1 = {l1}"
        );
        last = zeros;
        counts.push(zeros);
    }
    println!("sparse zeros for l1 in [0, 0.05, 0.5, 2, 50]: {counts:?}; l1 = 0 vs direct {da:.1e}");
    assert_eq!(counts[0], 0);
    assert!(counts[2] > counts[0], "{counts:?}");
    // A weight far above every |∂f/∂A_ik| at 0 zeroes A entirely.
    assert_eq!(*counts.last().unwrap(), J * J, "{counts:?}");
}

#[test]
fn rough_bounded_with_inactive_bounds_equals_rough() {
    let (s, t) = data(2000, 5);
    let (src, tgt) = (SliceSource::new(&s, DS), SliceSource::new(&t, DT));
    let rough = RoughParams::new(J, SignPolicy::Skewness);
    let base = fit_rough(&src, &tgt, &rough).unwrap();
    let free = transfer(&base, &s);
    let bounds = shrunk_bounds(&free, &[0, 1, 2, 3, 4], -0.5);
    let fit = fit_rough_bounded(&src, &tgt, &rough, &ConstraintParams::bounds(bounds)).unwrap();
    let da = max_abs_diff(&fit.model.a.data, &base.a.data);
    assert!(da < 1e-6, "A differs from rough by {da}");
    assert_eq!(fit.model.signs, base.signs);
    assert_eq!(fit.model.method, Method::RoughBounded);
    assert!(fit.report.objective.abs() < 1e-9);
}

#[test]
fn rough_bounded_with_active_bounds_keeps_every_source_row_within_them() {
    let (s, t) = data(2000, 6);
    let (src, tgt) = (SliceSource::new(&s, DS), SliceSource::new(&t, DT));
    let rough = RoughParams::new(J, SignPolicy::Skewness);
    let base = fit_rough(&src, &tgt, &rough).unwrap();
    let bounds = shrunk_bounds(&transfer(&base, &s), &[0, 4], 0.2);
    let fit = fit_rough_bounded(
        &src,
        &tgt,
        &rough,
        &ConstraintParams::bounds(bounds.clone()),
    )
    .unwrap();
    let worst = max_relative_violation(&transfer(&fit.model, &s), &bounds);
    assert!(worst <= 1e-7, "violation {worst}");
    assert!(fit.report.objective > 0.0);
}

#[test]
fn bounds_with_lo_above_hi_are_invalid_parameters() {
    let (s, t) = data(500, 7);
    let pair = PairedSlices::new(&s, DS, &t, DT);
    let bad = vec![ColumnBound {
        column: 1,
        name: "t1".into(),
        lo: 3.0,
        hi: 2.0,
    }];
    let err = fit_direct_constrained(
        &pair,
        &DirectParams::new(J),
        Method::Bounded,
        &ConstraintParams::bounds(bad),
    )
    .unwrap_err();
    match err {
        AlignError::InvalidParameter { name, reason } => {
            assert_eq!(name, "bounds");
            assert!(reason.contains("'t1'") && reason.contains("lo must be less than hi"));
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn bounds_no_linear_map_can_meet_are_infeasible_and_name_the_column() {
    let (s, t) = data(500, 8);
    let pair = PairedSlices::new(&s, DS, &t, DT);
    let r = ranges(&t, DT);
    // Column 2's bounds lie above its mean: the mean of the transferred rows is the target
    // mean for every linear map, so no map meets them.
    let bounds = vec![
        ColumnBound {
            column: 0,
            name: "t0".into(),
            lo: r[0].0 - 1.0,
            hi: r[0].1 + 1.0,
        },
        ColumnBound {
            column: 2,
            name: "t2".into(),
            lo: r[2].1,
            hi: r[2].1 + 1.0,
        },
    ];
    let err = fit_direct_constrained(
        &pair,
        &DirectParams::new(J),
        Method::Bounded,
        &ConstraintParams::bounds(bounds),
    )
    .unwrap_err();
    let AlignError::Infeasible { reason } = &err else {
        panic!("{err:?}")
    };
    assert!(
        reason.contains("'t2'") && !reason.contains("'t0'"),
        "{reason}"
    );
    assert!(err.to_string().starts_with("infeasible constraints"));
}

#[test]
fn a_primal_infeasible_solve_is_reported_as_infeasible_never_as_a_value() {
    // x_0 ≤ -1 and -x_0 ≤ -1 (x_0 ≥ 1).
    let rows = vec![(vec![(0, 1.0)], -1.0), (vec![(0, -1.0)], -1.0)];
    let err = solve_rows_for_test(
        Mat::identity(1, 1),
        vec![0.0],
        rows,
        &SolverSettings::default(),
    )
    .unwrap_err();
    assert!(matches!(err, AlignError::Infeasible { .. }), "{err:?}");
}

#[test]
fn a_solver_at_its_iteration_limit_is_an_error_saying_so() {
    let (s, t) = data(1000, 9);
    let pair = PairedSlices::new(&s, DS, &t, DT);
    let direct = fit_direct(&pair, &DirectParams::new(J)).unwrap();
    let mut params = ConstraintParams::bounds(shrunk_bounds(&transfer(&direct, &s), &[0], 0.2));
    params.solver.max_iter = 1;
    let err =
        fit_direct_constrained(&pair, &DirectParams::new(J), Method::Bounded, &params).unwrap_err();
    let AlignError::SolverLimit { what, .. } = &err else {
        panic!("{err:?}")
    };
    assert!(what.contains("iteration limit"), "{what}");
}

#[test]
fn target_range_bounds_widen_each_columns_range_by_the_margin_and_skip_constants() {
    let t = [0.0, 5.0, 1.0, 10.0, 6.0, 1.0];
    let b = target_range_bounds(
        &SliceSource::new(&t, 3),
        &["a".into(), "b".into(), "c".into()],
        0.1,
    )
    .unwrap();
    assert_eq!(b.len(), 2);
    assert_eq!((b[0].column, b[0].lo, b[0].hi), (0, -1.0, 11.0));
    assert_eq!(b[1].name, "b");
    assert!(target_range_bounds(&SliceSource::new(&t, 3), &[], -0.1).is_err());
}

/// `V_t A V_sᵀ` (`D_t × D_s`, row-major): invariant to eigenvector signs.
fn data_space_map(model: &AlignmentModel) -> Vec<f64> {
    Matrix::from_faer(model.forward_matrix().as_ref()).data
}

fn fixture_bounds(v: &serde_json::Value) -> Vec<ColumnBound> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|b| {
            let c = b["column"].as_u64().unwrap() as usize;
            ColumnBound {
                column: c,
                name: format!("t{c}"),
                lo: b["lo"].as_f64().unwrap(),
                hi: b["hi"].as_f64().unwrap(),
            }
        })
        .collect()
}

fn floats(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

#[test]
fn constrained_fits_match_cvxpy_with_every_training_row_constrained() {
    // scripts/constrained_fixture.py: the full problems (all 2·N·|bounded| rows) in cvxpy,
    // solved with HiGHS. Tolerances: objective 1e-7 relative, the sign-invariant map
    // M = V_t A V_sᵀ 1e-5 absolute (entries of order 1; HiGHS and clarabel-through-cvxpy
    // agree to 2e-7 on the sparse M).
    let f: serde_json::Value =
        serde_json::from_str(include_str!("fixtures/constrained_fixture.json")).unwrap();
    let (ds, dt) = (
        f["source_cols"].as_u64().unwrap() as usize,
        f["target_cols"].as_u64().unwrap() as usize,
    );
    let j = f["latent_dim"].as_u64().unwrap() as usize;
    let (s, t) = (floats(&f["source"]), floats(&f["target"]));
    let pair = PairedSlices::new(&s, ds, &t, dt);
    let direct = DirectParams {
        ridge: f["ridge"].as_f64().unwrap(),
        ..DirectParams::new(j)
    };
    let check = |name: &str, fit: &ConstrainedFit| {
        let want = &f["highs"][name];
        let obj = want["objective"].as_f64().unwrap();
        let rel = (fit.report.objective - obj).abs() / obj.abs();
        assert!(
            rel < 1e-7,
            "{name}: objective {} vs cvxpy {obj}",
            fit.report.objective
        );
        let dm = max_abs_diff(&data_space_map(&fit.model), &floats(&want["m"]));
        assert!(dm < 1e-5, "{name}: M differs from cvxpy's by {dm}");
        println!("{name}: objective rel diff {rel:.2e}, max |ΔM| {dm:.2e}");
    };

    let bounds = fixture_bounds(&f["bounds"]);
    let fit = fit_direct_constrained(
        &pair,
        &direct,
        Method::Bounded,
        &ConstraintParams::bounds(bounds),
    )
    .unwrap();
    check("bounded", &fit);

    let sparse = ConstraintParams::l1(f["l1"].as_f64().unwrap());
    let fit = fit_direct_constrained(&pair, &direct, Method::Sparse, &sparse).unwrap();
    check("sparse", &fit);

    let (src, tgt) = (SliceSource::new(&s, ds), SliceSource::new(&t, dt));
    let rough = RoughParams::new(j, SignPolicy::Skewness);
    let params = ConstraintParams::bounds(fixture_bounds(&f["rough_bounds"]));
    let fit = fit_rough_bounded(&src, &tgt, &rough, &params).unwrap();
    check("rough_bounded", &fit);
}
