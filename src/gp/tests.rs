//! Seeded tests of the GP core; every tolerance is stated at its assertion.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::gp::exact::log_marginal_likelihood;
use crate::gp::*;

pub(super) fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// A smooth 3-output test function of `d` inputs.
pub(super) fn smooth(x: &[f64]) -> [f64; 3] {
    let s: f64 = x
        .iter()
        .enumerate()
        .map(|(i, v)| v * (0.3 + 0.1 * i as f64))
        .sum();
    [
        s.sin() + 0.3 * x[0] * x[0],
        (0.7 * x[1]).cos() * 5.0 + x[0],
        0.1 * s * s - 2.0,
    ]
}

fn synthetic(seed: u64, rows: usize, d: usize, noise: f64) -> (Vec<f64>, Vec<f64>) {
    let mut r = rng(seed);
    let mut x = Vec::with_capacity(rows * d);
    let mut y = Vec::with_capacity(rows * 3);
    for _ in 0..rows {
        let row: Vec<f64> = (0..d).map(|_| r.random_range(-2.0..2.0)).collect();
        let f = smooth(&row);
        for v in f {
            let e: f64 = r.sample(StandardNormal);
            y.push(v + noise * e);
        }
        x.extend(row);
    }
    (x, y)
}

fn kernel(d: usize) -> SeArdParams {
    SeArdParams {
        signal_var: 1.1,
        length_scales: (0..d).map(|i| 0.8 + 0.3 * i as f64).collect(),
        noise_var: 0.01,
    }
}

/// |a − b| ≤ rtol · max(|b|, floor) elementwise.
pub(super) fn assert_close(a: &[f64], b: &[f64], rtol: f64, floor: f64, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let tol = rtol * y.abs().max(floor);
        assert!(
            (x - y).abs() <= tol,
            "{what}[{i}]: {x} vs {y} (tol {tol:e})"
        );
    }
}

/// Mean (floor 1e-3), variance (floor `var_floor`) and Jacobian (floor 1e-3) of `a` within
/// `rtol` of `b`.
pub(super) fn assert_predictions_close(a: &Prediction, b: &Prediction, rtol: f64, var_floor: f64) {
    assert_close(&a.mean, &b.mean, rtol, 1e-3, "mean");
    assert_close(&a.variance, &b.variance, rtol, var_floor, "variance");
    assert_close(
        a.jacobian.as_ref().unwrap(),
        b.jacobian.as_ref().unwrap(),
        rtol,
        1e-3,
        "jacobian",
    );
}

pub(super) const LATENT: PredictOptions = PredictOptions {
    jacobian: false,
    include_noise: false,
};
pub(super) const NOISY: PredictOptions = PredictOptions {
    jacobian: false,
    include_noise: true,
};
pub(super) const WITH_JAC: PredictOptions = PredictOptions {
    jacobian: true,
    include_noise: false,
};

#[derive(serde::Deserialize)]
struct Fixture {
    n_in: usize,
    n_out: usize,
    signal_var: f64,
    length_scales: Vec<f64>,
    noise_var: f64,
    x_train: Vec<f64>,
    y_train: Vec<f64>,
    x_test: Vec<f64>,
    mean: Vec<f64>,
    var_with_noise: Vec<f64>,
    var_latent: Vec<f64>,
    log_marginal_likelihood_std: f64,
}

fn fixture() -> Fixture {
    serde_json::from_str(include_str!("fixtures/sklearn_gpr.json")).expect("fixture parses")
}

fn fixture_kernel(f: &Fixture) -> SeArdParams {
    SeArdParams {
        signal_var: f.signal_var,
        length_scales: f.length_scales.clone(),
        noise_var: f.noise_var,
    }
}

#[test]
fn exact_gp_matches_scikit_learn_with_a_fixed_kernel() {
    let f = fixture();
    let data = Dataset::new(&f.x_train, f.n_in, &f.y_train, f.n_out).unwrap();
    let gp = ExactGpParams::new(fixture_kernel(&f)).fit(&data).unwrap();
    assert_eq!(gp.jitter(), 0.0);
    let p = gp.predict(&f.x_test, LATENT).unwrap();
    // Relative 1e-8 (mean: relative to max(|mean|, 1e-3)).
    assert_close(&p.mean, &f.mean, 1e-8, 1e-3, "mean");
    assert_close(&p.variance, &f.var_latent, 1e-8, 0.0, "latent variance");
    let p = gp.predict(&f.x_test, NOISY).unwrap();
    assert_close(&p.variance, &f.var_with_noise, 1e-8, 0.0, "noisy variance");
    assert_close(
        &[gp.log_marginal_likelihood()],
        &[f.log_marginal_likelihood_std],
        1e-8,
        0.0,
        "lml",
    );
}

#[test]
fn sparse_gp_matches_scikit_learn_with_unlimited_capacity() {
    let f = fixture();
    let data = Dataset::new(&f.x_train, f.n_in, &f.y_train, f.n_out).unwrap();
    let params = SogpParams {
        kernel: fixture_kernel(&f),
        settings: SogpSettings::unlimited(),
    };
    let gp = params.fit(&data).unwrap();
    assert_eq!(gp.len(), 60);
    let p = gp.predict(&f.x_test, LATENT).unwrap();
    assert_close(&p.mean, &f.mean, 1e-8, 1e-3, "mean");
    assert_close(&p.variance, &f.var_latent, 1e-8, 0.0, "latent variance");
    let p = gp.predict(&f.x_test, NOISY).unwrap();
    assert_close(&p.variance, &f.var_with_noise, 1e-8, 0.0, "noisy variance");
}

/// The mean-only prediction (the sign search's) is the full prediction's mean, bit for bit,
/// and refuses bad queries the same way.
#[test]
fn the_exact_gps_mean_only_prediction_equals_the_full_predictions_mean() {
    let d = 4;
    let (x, y) = synthetic(3, 120, d, 0.05);
    let (xt, _) = synthetic(4, 37, d, 0.0);
    let gp = ExactGpParams::new(kernel(d))
        .fit(&Dataset::new(&x, d, &y, 3).unwrap())
        .unwrap();
    let full = gp.predict(&xt, PredictOptions::default()).unwrap();
    assert_eq!(gp.predict_mean(&xt).unwrap(), full.mean);
    assert!(gp.predict_mean(&xt[..5]).is_err(), "a ragged query");
    let mut nan = xt.clone();
    nan[3] = f64::NAN;
    assert!(gp.predict_mean(&nan).is_err(), "a NaN query");
}

#[test]
fn sparse_gp_with_unlimited_capacity_and_zero_tolerance_equals_the_exact_gp() {
    let d = 5;
    let (x, y) = synthetic(1, 150, d, 0.05);
    let (xt, _) = synthetic(2, 40, d, 0.0);
    let data = Dataset::new(&x, d, &y, 3).unwrap();
    let exact = ExactGpParams::new(kernel(d)).fit(&data).unwrap();
    for tol in [1e-12, 0.0] {
        let sparse = SogpParams {
            kernel: kernel(d),
            settings: SogpSettings {
                novelty_tol: tol,
                ..SogpSettings::unlimited()
            },
        }
        .fit(&data)
        .unwrap();
        assert_eq!(sparse.len(), 150);
        let a = exact.predict(&xt, WITH_JAC).unwrap();
        let b = sparse.predict(&xt, WITH_JAC).unwrap();
        // Relative 1e-8 on mean, variance and Jacobian.
        assert_predictions_close(&b, &a, 1e-8, 0.0);
    }
}

#[test]
fn exact_gp_does_not_depend_on_sample_order() {
    let d = 4;
    let (x, y) = synthetic(3, 80, d, 0.05);
    let (xt, _) = synthetic(4, 30, d, 0.0);
    let mut order: Vec<usize> = (0..80).collect();
    let mut r = rng(5);
    for i in (1..order.len()).rev() {
        order.swap(i, r.random_range(0..=i));
    }
    let xp: Vec<f64> = order
        .iter()
        .flat_map(|&i| x[i * d..(i + 1) * d].to_vec())
        .collect();
    let yp: Vec<f64> = order
        .iter()
        .flat_map(|&i| y[i * 3..(i + 1) * 3].to_vec())
        .collect();
    let params = ExactGpParams::new(kernel(d));
    let a = params.fit(&Dataset::new(&x, d, &y, 3).unwrap()).unwrap();
    let b = params.fit(&Dataset::new(&xp, d, &yp, 3).unwrap()).unwrap();
    let pa = a.predict(&xt, LATENT).unwrap();
    let pb = b.predict(&xt, LATENT).unwrap();
    // Relative 1e-10: only summation order differs.
    assert_close(&pb.mean, &pa.mean, 1e-10, 1e-3, "mean");
    assert_close(&pb.variance, &pa.variance, 1e-10, 0.0, "variance");
    assert_close(
        &[b.log_marginal_likelihood()],
        &[a.log_marginal_likelihood()],
        1e-10,
        0.0,
        "lml",
    );
}

#[test]
fn predictive_variance_never_increases_while_no_basis_vector_is_deleted() {
    let d = 3;
    let (x, y) = synthetic(6, 300, d, 0.05);
    let (xt, _) = synthetic(7, 25, d, 0.0);
    // Tolerance 1e-3 so that both full and projection updates happen; no deletion.
    let params = SogpParams {
        kernel: kernel(d),
        settings: SogpSettings {
            capacity: usize::MAX,
            novelty_tol: 1e-3,
            refresh_every: 50,
            min_noise_var: 1e-6,
        },
    };
    let mut gp = params
        .empty(
            Standardizer::fit(&x, d).unwrap(),
            Standardizer::fit(&y, 3).unwrap(),
        )
        .unwrap();
    let mut prev = gp.predict(&xt, LATENT).unwrap().variance;
    let prior = prev.clone();
    let mut projected = 0;
    for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact(3)) {
        if gp.update(xr, yr).unwrap() == UpdateKind::Projected {
            projected += 1;
        }
        let var = gp.predict(&xt, LATENT).unwrap().variance;
        for ((v, p), p0) in var.iter().zip(&prev).zip(&prior) {
            // Slack for rounding: 1e-12 of the prior variance σ_f²σ_y² (σ² = σ_f² + kᵀCk is
            // computed by cancellation at that scale).
            assert!(*v <= p + 1e-12 * p0, "variance rose: {p} -> {v}");
        }
        prev = var;
    }
    assert!(projected > 0, "no projection update was exercised");
    assert!(gp.len() < 300);
}

#[test]
fn inserting_and_deleting_an_information_free_basis_vector_restores_the_state() {
    let d = 4;
    let (x, y) = synthetic(8, 60, d, 0.05);
    let params = SogpParams {
        kernel: kernel(d),
        settings: SogpSettings::with_capacity(100),
    };
    let mut gp = params.fit(&Dataset::new(&x, d, &y, 3).unwrap()).unwrap();
    let before = gp.to_state();
    let (xt, _) = synthetic(9, 10, d, 0.0);
    let pred_before = gp.predict(&xt, LATENT).unwrap();
    gp.insert_basis_vector(&[0.5, -0.3, 1.7, 0.2]).unwrap();
    assert_eq!(gp.len(), before.basis.len() / d + 1);
    // Adding it does not change the posterior (relative 1e-10).
    let pred_mid = gp.predict(&xt, LATENT).unwrap();
    assert_close(&pred_mid.mean, &pred_before.mean, 1e-10, 1e-3, "mean");
    assert_close(
        &pred_mid.variance,
        &pred_before.variance,
        1e-10,
        0.0,
        "variance",
    );
    gp.delete_basis_vector(gp.len() - 1).unwrap();
    let after = gp.to_state();
    assert_eq!(after.basis, before.basis);
    // α and C restored to 1e-12 absolute, Q to 1e-8 relative of its largest entry.
    assert_close(&after.alpha, &before.alpha, 1e-12, 1.0, "alpha");
    assert_close(&after.c, &before.c, 1e-12, 1.0, "C");
    let qmax = before.q.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
    assert_close(&after.q, &before.q, 1e-8, qmax, "Q");
    // The whitened representation comes back bit for bit (the appended coordinate is the last
    // one, so the deletion drops it without rotations); diag(Q + C) to 1e-9 relative.
    assert_eq!(after.chol, before.chol);
    assert_eq!(after.beta, before.beta);
    assert_eq!(after.sigma, before.sigma);
    assert_close(&after.p_diag, &before.p_diag, 1e-9, 0.0, "diag(Q + C)");
}

/// A sparse GP (3 inputs, `kernel(3)`) fitted on `n` synthetic rows, and 15 test inputs.
fn fitted_sparse_3d(seed: u64, n: usize, capacity: usize) -> (Sogp, Vec<f64>) {
    let (x, y) = synthetic(seed, n, 3, 0.05);
    let gp = SogpParams {
        kernel: kernel(3),
        settings: SogpSettings::with_capacity(capacity),
    }
    .fit(&Dataset::new(&x, 3, &y, 3).unwrap())
    .unwrap();
    (gp, synthetic(seed + 1, 15, 3, 0.0).0)
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0_f64, |a, x| a.max(x.abs()))
}

#[test]
fn deleting_any_basis_vector_follows_the_csato_opper_equations() {
    let d = 3;
    let (gp, xt) = fitted_sparse_3d(30, 80, 200);
    let s0 = gp.to_state();
    let (b, m) = (gp.len(), 3);
    assert!(b > 20, "{b} BVs");
    let (q, c, a) = (&s0.q, &s0.c, &s0.alpha);
    // Interior indices exercise the Givens re-triangularization, b − 1 the plain drop.
    for i in [0, 3, b / 2, b - 1] {
        let mut del = gp.clone();
        del.delete_basis_vector(i).unwrap();
        let s1 = del.to_state();
        let keep: Vec<usize> = (0..b).filter(|&j| j != i).collect();
        let (qs, cs) = (q[i * b + i], c[i * b + i]);
        // α̂ = α − Q* α*/q*, Ĉ = C + c* Q*Q*ᵀ/q*² − (Q*C*ᵀ + C*Q*ᵀ)/q*, Q̂ = Q − Q*Q*ᵀ/q*.
        let mut alpha = Vec::new();
        let (mut cc, mut qq) = (Vec::new(), Vec::new());
        for &j in &keep {
            for t in 0..m {
                alpha.push(a[j * m + t] - q[j * b + i] * a[i * m + t] / qs);
            }
            for &l in &keep {
                let (qj, ql, cj, cl) = (q[j * b + i], q[l * b + i], c[j * b + i], c[l * b + i]);
                cc.push(c[j * b + l] + cs * qj * ql / (qs * qs) - (qj * cl + cj * ql) / qs);
                qq.push(q[j * b + l] - qj * ql / qs);
            }
        }
        // Relative to the largest entry: 1e-7 (Q has entries ~1e4 here; the two sides round
        // differently).
        assert_close(&s1.alpha, &alpha, 1e-7, max_abs(&alpha), "alpha");
        assert_close(&s1.c, &cc, 1e-7, max_abs(&cc), "C");
        assert_close(&s1.q, &qq, 1e-7, max_abs(&qq), "Q");
        // The maintained scores follow: ε_j = ‖α̂_j‖² / (Q̂_jj + Ĉ_jj).
        let want: Vec<f64> = (0..b - 1)
            .map(|j| {
                let a2: f64 = (0..m).map(|t| alpha[j * m + t].powi(2)).sum();
                a2 / (qq[j * (b - 1) + j] + cc[j * (b - 1) + j])
            })
            .collect();
        assert_close(&del.scores(), &want, 1e-6, max_abs(&want), "scores");
        // And the model predicts with the deleted expansion: mean kᵀα̂ (relative 1e-8).
        let p = del.predict(&xt, LATENT).unwrap();
        let (xs, ys) = del.scalers();
        let mut mean = Vec::new();
        for r in 0..xt.len() / d {
            let z = xs.apply(&xt[r * d..(r + 1) * d]);
            for t in 0..m {
                let f: f64 = (0..b - 1)
                    .map(|j| {
                        crate::gp::kernel::se(
                            kernel(d).signal_var,
                            &kernel(d).inv_sq_lengths(),
                            &z,
                            &s1.basis[j * d..(j + 1) * d],
                        ) * alpha[j * m + t]
                    })
                    .sum();
                mean.push(ys.mean[t] + ys.scale[t] * f);
            }
        }
        assert_close(&p.mean, &mean, 1e-8, 1e-3, "mean");
    }
}

#[test]
fn a_snapshot_without_the_whitened_fields_is_rebuilt_from_alpha_and_c() {
    let (gp, xt) = fitted_sparse_3d(32, 120, 40);
    let mut legacy = gp.to_state();
    for v in [
        &mut legacy.chol,
        &mut legacy.beta,
        &mut legacy.sigma,
        &mut legacy.p_diag,
    ] {
        v.clear();
    }
    let back = Sogp::from_state(legacy).unwrap();
    let (a, b) = (
        gp.predict(&xt, WITH_JAC).unwrap(),
        back.predict(&xt, WITH_JAC).unwrap(),
    );
    // Relative 1e-8 (C and α pass through K_BB's factor once more).
    assert_predictions_close(&b, &a, 1e-8, 1e-6);
    assert_close(&back.scores(), &gp.scores(), 1e-6, 0.0, "scores");
}

#[test]
fn invariants_hold_after_every_update_with_deletions() {
    let d = 4;
    let (x, y) = synthetic(10, 600, d, 0.05);
    let (xt, _) = synthetic(11, 20, d, 0.0);
    for capacity in [1, 5, 25] {
        let params = SogpParams {
            kernel: kernel(d),
            settings: SogpSettings {
                capacity,
                novelty_tol: 1e-6,
                refresh_every: 97,
                min_noise_var: 1e-6,
            },
        };
        let mut gp = params
            .empty(
                Standardizer::fit(&x, d).unwrap(),
                Standardizer::fit(&y, 3).unwrap(),
            )
            .unwrap();
        let mut deleted = 0;
        for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact(3)) {
            if gp.update(xr, yr).unwrap() == UpdateKind::AddedAndDeleted {
                deleted += 1;
            }
            let inv = gp.invariants();
            assert!(inv.size <= capacity);
            // Symmetric to 1e-12 absolute (C, Q are O(1)–O(1e3) here), Q_ii + C_ii > 0.
            let qscale = gp.to_state().q.iter().fold(1.0_f64, |a, v| a.max(v.abs()));
            assert!(inv.asymmetry_c <= 1e-12, "C asymmetry {}", inv.asymmetry_c);
            assert!(
                inv.asymmetry_q <= 1e-12 * qscale,
                "Q asymmetry {}",
                inv.asymmetry_q
            );
            assert!(inv.min_q_plus_c > 0.0, "Q_ii + C_ii = {}", inv.min_q_plus_c);
            let p = gp.predict(&xt, LATENT).unwrap();
            assert!(p.variance.iter().all(|v| *v >= 0.0 && v.is_finite()));
            assert!(p.mean.iter().all(|v| v.is_finite()));
        }
        assert!(deleted > 0);
    }
}

/// Central differences of the mean with step h, compared to the closed-form Jacobian.
fn check_jacobian(model: &dyn Regressor, x: &[f64]) {
    let (d, m) = (model.input_dim(), model.output_dim());
    let p = model.predict(x, WITH_JAC).unwrap();
    let jac = p.jacobian.unwrap();
    let rows = x.len() / d;
    let h = 1e-5;
    for r in 0..rows {
        for dd in 0..d {
            let mut xp = x[r * d..(r + 1) * d].to_vec();
            let mut xm = xp.clone();
            xp[dd] += h;
            xm[dd] -= h;
            let fp = model.predict(&xp, LATENT).unwrap().mean;
            let fm = model.predict(&xm, LATENT).unwrap().mean;
            for j in 0..m {
                let fd = (fp[j] - fm[j]) / (2.0 * h);
                let an = jac[(r * m + j) * d + dd];
                // Absolute 1e-6 + relative 1e-6 (central differences are O(h²) ≈ 1e-10).
                assert!(
                    (fd - an).abs() <= 1e-6 + 1e-6 * an.abs(),
                    "row {r} out {j} in {dd}: fd {fd} vs analytic {an}"
                );
            }
        }
    }
}

#[test]
fn jacobian_of_the_mean_matches_central_finite_differences() {
    let d = 4;
    // Inputs on different scales so that the un-standardization is exercised.
    let (mut x, y) = synthetic(12, 120, d, 0.05);
    for row in x.chunks_exact_mut(d) {
        row[1] *= 10.0;
        row[3] = 0.1 * row[3] + 5.0;
    }
    let (mut xt, _) = synthetic(13, 8, d, 0.0);
    for row in xt.chunks_exact_mut(d) {
        row[1] *= 10.0;
        row[3] = 0.1 * row[3] + 5.0;
    }
    let data = Dataset::new(&x, d, &y, 3).unwrap();
    let exact = ExactGpParams::new(kernel(d)).fit(&data).unwrap();
    check_jacobian(&exact, &xt);
    let sparse = SogpParams {
        kernel: kernel(d),
        settings: SogpSettings::with_capacity(30),
    }
    .fit(&data)
    .unwrap();
    check_jacobian(&sparse, &xt);
}

/// ∂ log p/∂θ against central differences of log p on `n` synthetic rows (relative 1e-6).
fn check_lml_gradient(n: usize) {
    let d = 3;
    let (x, y) = synthetic(14, n, d, 0.1);
    let z = Standardizer::fit(&x, d).unwrap().apply(&x);
    let ys = Standardizer::fit(&y, 3).unwrap().apply(&y);
    let k = SeArdParams {
        signal_var: 0.7,
        length_scales: vec![0.6, 1.3, 2.0],
        noise_var: 0.05,
    };
    let policy = JitterPolicy::default();
    let (_, g, _) = log_marginal_likelihood(&k, &z, &ys, d, 3, &policy, true).unwrap();
    let theta = k.to_log();
    let h = 1e-5;
    for p in 0..theta.len() {
        let mut tp = theta.clone();
        let mut tm = theta.clone();
        tp[p] += h;
        tm[p] -= h;
        let lp =
            log_marginal_likelihood(&SeArdParams::from_log(&tp), &z, &ys, d, 3, &policy, false)
                .unwrap()
                .0;
        let lm =
            log_marginal_likelihood(&SeArdParams::from_log(&tm), &z, &ys, d, 3, &policy, false)
                .unwrap()
                .0;
        let fd = (lp - lm) / (2.0 * h);
        assert!(
            (fd - g[p]).abs() <= 1e-6 * g[p].abs().max(1.0),
            "n = {n}, θ{p}: fd {fd} vs {}",
            g[p]
        );
    }
}

#[test]
fn log_marginal_likelihood_gradient_matches_finite_differences() {
    check_lml_gradient(50);
}

/// From `spd::PARALLEL_MIN` rows the factorization, the inverse and the gradient's sum run in
/// two halves (`gp::spd`): the same check there, with an odd n so that no split is even.
#[test]
fn log_marginal_likelihood_gradient_matches_finite_differences_on_the_two_core_path() {
    let n = crate::gp::spd::PARALLEL_MIN + 189;
    assert!(n % 2 == 1);
    check_lml_gradient(n);
}

/// A seeded SPD matrix B Bᵀ/n + I/10 of order n.
fn spd_matrix(seed: u64, n: usize) -> faer::Mat<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let b = faer::Mat::<f64>::from_fn(n, n, |_, _| rng.sample(StandardNormal));
    let mut a = &b * b.transpose() / (n as f64);
    for i in 0..n {
        a[(i, i)] += 0.1;
    }
    a
}

fn max_abs_diff(a: faer::MatRef<'_, f64>, b: faer::MatRef<'_, f64>, lower_only: bool) -> f64 {
    let mut m = 0.0_f64;
    for j in 0..a.ncols() {
        for i in (if lower_only { j } else { 0 })..a.nrows() {
            m = m.max((a[(i, j)] - b[(i, j)]).abs());
        }
    }
    m
}

/// The two-core Cholesky factor and inverse (`gp::spd`) against faer's sequential `Llt`, and
/// against their definitions L Lᵀ = A and A·A⁻¹ = I, at orders on both sides of
/// `PARALLEL_MIN` (odd and even, so that every block split is exercised).
#[test]
fn the_two_core_cholesky_and_inverse_equal_faers_sequential_ones() {
    use crate::gp::spd::{PARALLEL_MIN, cholesky_lower, cholesky_solve, spd_inverse_lower};
    for n in [7, PARALLEL_MIN - 1, PARALLEL_MIN, 2 * PARALLEL_MIN + 3] {
        let a = spd_matrix(n as u64, n);
        let llt = a.llt(faer::Side::Lower).unwrap();
        let l = cholesky_lower(a.as_ref()).expect("positive definite");
        assert!(
            max_abs_diff(l.as_ref(), llt.L(), false) < 1e-10,
            "n = {n}: L differs from faer's"
        );
        let llt_t = &l * l.transpose();
        assert!(
            max_abs_diff(llt_t.as_ref(), a.as_ref(), false) < 1e-11,
            "n = {n}: L Lᵀ ≠ A"
        );
        let inv = spd_inverse_lower(l.as_ref());
        let reference = faer::linalg::solvers::DenseSolveCore::inverse(&llt);
        let scale = (0..n).map(|i| reference[(i, i)].abs()).fold(0.0, f64::max);
        assert!(
            max_abs_diff(inv.as_ref(), reference.as_ref(), true) < 1e-10 * scale,
            "n = {n}: inverse differs from faer's"
        );
        for j in 0..n {
            for i in 0..j {
                assert_eq!(
                    inv[(i, j)],
                    0.0,
                    "n = {n}: upper triangle ({i}, {j}) written"
                );
            }
        }
        let b = faer::Mat::<f64>::from_fn(n, 2, |i, j| (i as f64 * 0.37 + j as f64).sin());
        let x = cholesky_solve(l.as_ref(), b.as_ref());
        let ax = &a * &x;
        assert!(
            max_abs_diff(ax.as_ref(), b.as_ref(), false) < 1e-9,
            "n = {n}: A x ≠ b"
        );
    }
}

/// The exact GP's Gram matrix (accumulated down its columns, in two halves from
/// `PARALLEL_MIN` rows) holds `se` of every pair bit for bit in its lower triangle, and zeros
/// above it.
#[test]
fn the_gram_matrix_equals_the_pairwise_kernel_bit_for_bit() {
    let d = 5;
    let k = SeArdParams {
        signal_var: 1.7,
        length_scales: vec![0.3, 1.0, 2.5, 0.8, 40.0],
        noise_var: 0.01,
    };
    let inv_l2 = k.inv_sq_lengths();
    for n in [1, 9, crate::gp::spd::PARALLEL_MIN + 3] {
        let (x, _) = synthetic(n as u64, n, d, 0.1);
        let g = crate::gp::exact::gram(&k, &inv_l2, &x, n, d);
        for j in 0..n {
            for i in 0..n {
                let want = if i >= j {
                    crate::gp::kernel::se(
                        k.signal_var,
                        &inv_l2,
                        &x[i * d..(i + 1) * d],
                        &x[j * d..(j + 1) * d],
                    )
                } else {
                    0.0
                };
                assert_eq!(g[(i, j)].to_bits(), want.to_bits(), "n = {n}, ({i}, {j})");
            }
        }
    }
}

/// A matrix that is not positive definite only in its last rows (what the second block's
/// factorization meets) or that holds a NaN fails the two-core Cholesky as it fails faer's.
#[test]
fn the_two_core_cholesky_rejects_an_indefinite_or_nan_matrix() {
    use crate::gp::spd::{PARALLEL_MIN, cholesky_lower};
    let n = PARALLEL_MIN + 40;
    let mut a = spd_matrix(3, n);
    a[(n - 2, n - 2)] = -1.0;
    assert!(a.llt(faer::Side::Lower).is_err());
    assert!(cholesky_lower(a.as_ref()).is_none());
    // A NaN in the second block's rows, which only the block products carry there.
    let mut a = spd_matrix(4, n);
    a[(n - 5, 3)] = f64::NAN;
    assert_eq!(
        cholesky_lower(a.as_ref()).is_none(),
        a.llt(faer::Side::Lower).is_err()
    );
    if let Some(l) = cholesky_lower(a.as_ref()) {
        assert!(l[(n - 1, n - 1)].is_nan(), "a NaN in A must reach L");
    }
}

/// Draws `n` rows from a GP prior with known raw-unit length scales (σ_f² = 1, σ_n² = 1e-3).
fn gp_prior_sample(seed: u64, n: usize, ls: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let d = ls.len();
    let mut r = rng(seed);
    let x: Vec<f64> = (0..n * d).map(|_| r.random_range(-2.0..2.0)).collect();
    let k = SeArdParams {
        signal_var: 1.0,
        length_scales: ls.to_vec(),
        noise_var: 1e-3,
    };
    let kf = faer::Mat::<f64>::from_fn(n, n, |i, j| {
        let v = crate::gp::kernel::se(
            1.0,
            &k.inv_sq_lengths(),
            &x[i * d..(i + 1) * d],
            &x[j * d..(j + 1) * d],
        );
        if i == j { v + 1e-3 } else { v }
    });
    let llt = kf.llt(faer::Side::Lower).unwrap();
    let l = llt.L();
    let eps: Vec<f64> = (0..n).map(|_| r.sample(StandardNormal)).collect();
    let y: Vec<f64> = (0..n)
        .map(|i| (0..=i).map(|j| l[(i, j)] * eps[j]).sum())
        .collect();
    (x, y)
}

/// `fit`'s length scales are within 30% of `truth` (in input units), and its reported log
/// marginal likelihood is that of an exact GP frozen with its hyperparameters on all of
/// `data` (relative 1e-9).
fn assert_recovers(fit: &HyperFit, truth: &[f64], data: &Dataset<'_>) {
    let raw = fit.params.length_scales_in_input_units(&fit.x_scaler.scale);
    for (got, want) in raw.iter().zip(truth) {
        assert!(
            (got / want - 1.0).abs() < 0.3,
            "length scales {raw:?} vs {truth:?}"
        );
    }
    let gp = ExactGpParams::new(fit.params.clone()).fit(data).unwrap();
    assert_close(
        &[gp.log_marginal_likelihood()],
        &[fit.log_marginal_likelihood],
        1e-9,
        0.0,
        "lml",
    );
}

#[test]
fn hyperparameter_fit_recovers_the_generating_length_scales() {
    let truth = [0.5, 1.0, 1.6];
    let (x, y) = gp_prior_sample(15, 400, &truth);
    let data = Dataset::new(&x, 3, &y, 1).unwrap();
    let settings = HyperFitSettings {
        restarts: 3,
        seed: 7,
        ..HyperFitSettings::default()
    };
    let fit = fit_hyperparameters(&settings, &data).unwrap();
    // The best restart is at least as good as the default start's optimum, and the fitted
    // LML is reproduced by an exact GP frozen with these hyperparameters.
    assert_recovers(&fit, &truth, &data);
    // Same seed, same answer.
    let again = fit_hyperparameters(&settings, &data).unwrap();
    assert_eq!(again.params, fit.params);
}

#[test]
fn hyperparameter_fit_subsamples_large_data_deterministically() {
    let (x, y) = synthetic(16, 300, 2, 0.05);
    let data = Dataset::new(&x, 2, &y, 3).unwrap();
    let settings = HyperFitSettings {
        restarts: 1,
        max_rows: 120,
        max_iter: 30,
        seed: 3,
        ..HyperFitSettings::default()
    };
    let a = fit_hyperparameters(&settings, &data).unwrap();
    let b = fit_hyperparameters(&settings, &data).unwrap();
    assert_eq!(a.rows_used, 120);
    assert_eq!(a, b);
}

/// Closed-form FK of a 4-DoF arm: base yaw q1, then three pitch joints with links
/// 0.4, 0.3, 0.2 m on a 0.3 m column. Returns (x, y, z). (The budgeted-accuracy test uses the
/// simulated 4-joint WAM instead, see [`wam4_recorded`].)
fn arm_fk(q: &[f64]) -> [f64; 3] {
    let (l1, l2, l3, h) = (0.4, 0.3, 0.2, 0.3);
    let a2 = q[1];
    let a3 = a2 + q[2];
    let a4 = a3 + q[3];
    let radial = l1 * a2.cos() + l2 * a3.cos() + l3 * a4.cos();
    let height = h + l1 * a2.sin() + l2 * a3.sin() + l3 * a4.sin();
    [radial * q[0].cos(), radial * q[0].sin(), height]
}

fn arm_data(seed: u64, n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut r = rng(seed);
    let mut x = Vec::with_capacity(n * 4);
    let mut y = Vec::with_capacity(n * 3);
    for _ in 0..n {
        let q = [
            r.random_range(-1.5..1.5),
            r.random_range(-0.5..1.5),
            r.random_range(-1.5..1.5),
            r.random_range(-1.5..1.5),
        ];
        y.extend(arm_fk(&q));
        x.extend(q);
    }
    (x, y)
}

#[test]
fn bad_input_is_rejected_with_a_distinct_error_and_no_panic() {
    let d = 2;
    let (x, y) = synthetic(19, 20, d, 0.05);
    let k = kernel(d);
    assert!(matches!(
        Dataset::new(&x[..5], d, &y, 3),
        Err(GpError::DimensionMismatch { .. })
    ));
    let mut xn = x.clone();
    xn[3] = f64::NAN;
    assert_eq!(
        Dataset::new(&xn, d, &y, 3).unwrap_err(),
        GpError::NonFinite {
            what: "inputs",
            index: 3
        }
    );
    let data = Dataset::new(&x, d, &y, 3).unwrap();
    let small = ExactGpParams {
        max_rows: 10,
        ..ExactGpParams::new(k.clone())
    };
    assert_eq!(
        small.fit(&data).unwrap_err(),
        GpError::TooManyRows {
            rows: 20,
            limit: 10
        }
    );
    let zero = SogpParams {
        kernel: k.clone(),
        settings: SogpSettings::with_capacity(0),
    };
    assert_eq!(zero.fit(&data).unwrap_err(), GpError::ZeroCapacity);
    // Novelty γ/σ_f² never exceeds 1: a tolerance of 1 or more (1e308 reached a zero-size
    // chunk once) is refused, and one just under 1 still takes the first sample.
    for tol in [1.0, 1e308, f64::MAX] {
        let never = SogpParams {
            kernel: k.clone(),
            settings: SogpSettings {
                novelty_tol: tol,
                ..SogpSettings::with_capacity(10)
            },
        };
        assert!(
            matches!(
                never.fit(&data),
                Err(GpError::InvalidParameter {
                    name: "novelty_tol",
                    ..
                })
            ),
            "{tol}"
        );
    }
    let nearly = SogpParams {
        kernel: k.clone(),
        settings: SogpSettings {
            novelty_tol: 1.0 - 1e-9,
            ..SogpSettings::with_capacity(10)
        },
    }
    .fit(&data)
    .unwrap();
    assert!(!nearly.is_empty());
    let bad_kernel = SeArdParams {
        length_scales: vec![1.0, -1.0],
        ..k.clone()
    };
    assert!(matches!(
        ExactGpParams::new(bad_kernel).fit(&data),
        Err(GpError::InvalidParameter { .. })
    ));
    let wrong_width = SeArdParams::default_for(3);
    assert!(matches!(
        ExactGpParams::new(wrong_width).fit(&data),
        Err(GpError::DimensionMismatch { .. })
    ));
    let exact = ExactGpParams::new(k.clone()).fit(&data).unwrap();
    assert!(matches!(
        exact.predict(&[1.0, 2.0, 3.0], LATENT),
        Err(GpError::DimensionMismatch { .. })
    ));
    assert!(matches!(
        exact.predict(&[1.0, f64::INFINITY], LATENT),
        Err(GpError::NonFinite { .. })
    ));
    let mut sparse = SogpParams {
        kernel: k,
        settings: SogpSettings::with_capacity(5),
    }
    .fit(&data)
    .unwrap();
    assert!(sparse.update(&[1.0], &[1.0, 2.0, 3.0]).is_err());
    assert!(sparse.update(&[1.0, 2.0], &[1.0, f64::NAN, 3.0]).is_err());
    assert!(sparse.delete_basis_vector(99).is_err());
    let inverted = HyperFitSettings {
        bounds: HyperBounds {
            noise_var: (1.0, 1e-3),
            ..HyperBounds::default()
        },
        ..HyperFitSettings::default()
    };
    assert!(matches!(
        fit_hyperparameters(&inverted, &data),
        Err(GpError::InvalidParameter { .. })
    ));
    let zero_jitter = ExactGpParams {
        jitter: JitterPolicy {
            initial: 0.0,
            factor: 1.0,
            max: 1e-8,
        },
        ..ExactGpParams::new(SeArdParams {
            noise_var: 1e-300,
            ..kernel(d)
        })
    };
    let dup = vec![0.25; 40];
    let dup_y = vec![1.0; 20];
    let dup_data = Dataset::new(&dup, d, &dup_y, 1).unwrap();
    // A degenerate jitter schedule must terminate (Ok or Err), never loop or panic.
    let _ = zero_jitter.fit(&dup_data);
    assert_eq!(
        Dataset::new(&[], d, &[], 3)
            .and_then(|e| ExactGpParams::new(kernel(d)).fit(&e))
            .unwrap_err(),
        GpError::EmptyData
    );
}

#[test]
fn duplicate_rows_without_noise_are_factored_with_reported_jitter() {
    let x = vec![0.5; 30 * 2];
    let mut x = x;
    x.extend([1.0, 2.0, -1.0, 0.0]);
    let y: Vec<f64> = (0..32).map(|i| i as f64 * 0.01).collect();
    let data = Dataset::new(&x, 2, &y, 1).unwrap();
    let k = SeArdParams {
        signal_var: 1.0,
        length_scales: vec![1.0, 1.0],
        noise_var: 1e-300,
    };
    let gp = ExactGpParams::new(k).fit(&data).unwrap();
    assert!(gp.jitter() > 0.0, "expected jitter, got {}", gp.jitter());
    let p = gp.predict(&[0.5, 0.5, 0.0, 0.0], NOISY).unwrap();
    assert!(p.mean.iter().chain(&p.variance).all(|v| v.is_finite()));
    // The snapshot keeps the jitter and rebuilds the same model.
    let again = ExactGp::from_state(gp.to_state()).unwrap();
    assert_eq!(
        again.predict(&[0.5, 0.5], LATENT),
        gp.predict(&[0.5, 0.5], LATENT)
    );
}

#[test]
fn snapshots_rebuild_identical_models_and_bad_snapshots_are_rejected() {
    let d = 3;
    let (x, y) = synthetic(20, 100, d, 0.05);
    let (xt, _) = synthetic(21, 10, d, 0.0);
    let data = Dataset::new(&x, d, &y, 3).unwrap();
    let exact = GpModel::Exact(ExactGpParams::new(kernel(d)).fit(&data).unwrap());
    let sparse = GpModel::Sparse(
        SogpParams {
            kernel: kernel(d),
            settings: SogpSettings::with_capacity(40),
        }
        .fit(&data)
        .unwrap(),
    );
    for model in [exact, sparse] {
        let back = GpModel::from_state(model.to_state()).unwrap();
        // Bit-for-bit identical predictions.
        assert_eq!(back.predict(&xt, WITH_JAC), model.predict(&xt, WITH_JAC));
    }
    let GpModel::Sparse(mut s) = GpModel::from_state(
        GpModel::Sparse(
            SogpParams {
                kernel: kernel(d),
                settings: SogpSettings::with_capacity(40),
            }
            .fit(&data)
            .unwrap(),
        )
        .to_state(),
    )
    .unwrap() else {
        unreachable!()
    };
    // A rebuilt sparse model keeps learning exactly like the original.
    let mut orig = SogpParams {
        kernel: kernel(d),
        settings: SogpSettings::with_capacity(40),
    }
    .fit(&data)
    .unwrap();
    s.update(&xt[..d], &[1.0, 2.0, 3.0]).unwrap();
    orig.update(&xt[..d], &[1.0, 2.0, 3.0]).unwrap();
    assert_eq!(s.to_state(), orig.to_state());

    let mut bad = s.to_state();
    bad.c[1] += 1.0;
    assert!(matches!(
        Sogp::from_state(bad),
        Err(GpError::InvalidState { .. })
    ));
    let mut bad = s.to_state();
    bad.settings.capacity = 3;
    assert!(matches!(
        Sogp::from_state(bad),
        Err(GpError::InvalidState { .. })
    ));
    let mut bad = s.to_state();
    bad.alpha.pop();
    assert!(matches!(
        Sogp::from_state(bad),
        Err(GpError::InvalidState { .. })
    ));
    let mut bad = ExactGpParams::new(kernel(d)).fit(&data).unwrap().to_state();
    bad.outputs_std.truncate(6);
    assert!(ExactGp::from_state(bad).is_err());
}

#[test]
fn a_constant_input_column_is_centred_but_not_divided() {
    let (mut x, y) = synthetic(22, 50, 3, 0.05);
    for row in x.chunks_exact_mut(3) {
        row[2] = 4.2;
    }
    let s = Standardizer::fit(&x, 3).unwrap();
    assert_eq!(s.scale[2], 1.0);
    let data = Dataset::new(&x, 3, &y, 3).unwrap();
    let gp = ExactGpParams::new(kernel(3)).fit(&data).unwrap();
    let p = gp.predict(&x[..3], WITH_JAC).unwrap();
    assert!(
        p.mean
            .iter()
            .chain(p.jacobian.as_ref().unwrap())
            .all(|v| v.is_finite())
    );
    check_jacobian(&gp, &x[..6]);
}

#[test]
fn sparse_gp_stays_stable_when_the_kernel_noise_is_below_the_floor() {
    let (x, y) = arm_data(23, 1500);
    let (xt, yt) = arm_data(24, 300);
    let kernel = SeArdParams {
        signal_var: 2.4,
        length_scales: vec![2.3, 3.0, 2.2, 2.5],
        noise_var: 1e-10,
    };
    let mut gp = SogpParams {
        kernel,
        settings: SogpSettings::with_capacity(150),
    }
    .empty(
        Standardizer::fit(&x, 4).unwrap(),
        Standardizer::fit(&y, 3).unwrap(),
    )
    .unwrap();
    assert_eq!(gp.noise_var(), 1e-6);
    for (xr, yr) in x.chunks_exact(4).zip(y.chunks_exact(3)) {
        gp.update(xr, yr).unwrap();
        assert!(gp.invariants().min_q_plus_c > 0.0);
    }
    let p = gp.predict(&xt, LATENT).unwrap();
    // Coarse: nMSE < 0.01.
    assert!(nmse(&p.mean, &yt, 3) < 0.01);
}

#[test]
fn the_fused_replacement_update_equals_a_full_update_followed_by_deletion() {
    let d = 4;
    let (x, y) = synthetic(25, 400, d, 0.05);
    let (xt, _) = synthetic(26, 20, d, 0.0);
    let cap = 15;
    let mut a = SogpParams {
        kernel: kernel(d),
        settings: SogpSettings {
            refresh_every: 0,
            ..SogpSettings::with_capacity(cap)
        },
    }
    .empty(
        Standardizer::fit(&x, d).unwrap(),
        Standardizer::fit(&y, 3).unwrap(),
    )
    .unwrap();
    let (mut replaced, mut projected) = (0, 0);
    for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact(3)) {
        let mut state = a.to_state();
        state.settings.capacity = cap + 1;
        let mut b = Sogp::from_state(state).unwrap();
        let full_budget = a.len() == cap;
        let kind_a = a.update(xr, yr).unwrap();
        let kind_b = b.update(xr, yr).unwrap();
        if !full_budget || kind_b != UpdateKind::Added {
            continue;
        }
        let scores = b.scores();
        let worst = (0..scores.len())
            .min_by(|i, j| scores[*i].total_cmp(&scores[*j]))
            .unwrap();
        b.delete_basis_vector(worst).unwrap();
        match kind_a {
            UpdateKind::AddedAndDeleted => replaced += 1,
            UpdateKind::Projected => {
                assert_eq!(
                    worst, cap,
                    "projection chosen but the new BV was not the worst"
                );
                projected += 1
            }
            UpdateKind::Added => unreachable!(),
        }
        let pa = a.predict(&xt, LATENT).unwrap();
        let pb = b.predict(&xt, LATENT).unwrap();
        // Relative 1e-9.
        assert_close(&pa.mean, &pb.mean, 1e-9, 1e-2, "mean");
        assert_close(&pa.variance, &pb.variance, 1e-9, 1e-6, "variance");
    }
    assert!(
        replaced > 10 && projected > 0,
        "replaced {replaced}, projected {projected}"
    );
}

#[test]
fn the_kernel_exponential_agrees_with_the_standard_library_to_a_few_ulp() {
    let mut worst: f64 = 0.0;
    let mut r = rng(27);
    for i in 0..200_000 {
        let x = if i < 1000 {
            -(i as f64) * 0.75
        } else {
            -r.random_range(0.0..60.0)
        };
        let (a, b) = (crate::gp::kernel::exp_kernel(x), x.exp());
        if b > 1e-300 {
            worst = worst.max(((a - b) / b).abs());
        } else {
            // Near and below the subnormal range: absolute agreement.
            assert!((a - b).abs() <= 1e-308, "x {x}: {a} vs {b}");
        }
    }
    // Relative 1e-15 (≈ 4.5 ulp).
    assert!(worst < 1e-15, "worst relative error {worst:e}");
    assert_eq!(crate::gp::kernel::exp_kernel(0.0), 1.0);
    assert_eq!(crate::gp::kernel::exp_kernel(-1e4), 0.0);
}

#[test]
fn the_vectorized_exponential_equals_the_scalar_one_bit_for_bit() {
    use crate::gp::kernel::{exp_kernel, exp_scaled_in_place};
    let mut r = rng(31);
    // Edges of the branch-free range, underflow, overflow, NaN and infinities among ordinary
    // kernel arguments, at every position of a block and across block boundaries.
    let mut x: Vec<f64> = vec![
        0.0,
        -0.0,
        -706.9,
        -707.0,
        -707.1,
        -708.5,
        -744.0,
        -745.1,
        -745.3,
        -1e4,
        708.9,
        709.0,
        709.5,
        710.0,
        f64::NAN,
        f64::NEG_INFINITY,
        f64::INFINITY,
        -0.5 * std::f64::consts::LN_2,
        0.5 * std::f64::consts::LN_2,
        -1020.5 * std::f64::consts::LN_2,
    ];
    for i in 0..5000 {
        x.push(match i % 3 {
            0 => -r.random_range(0.0..60.0),
            1 => -r.random_range(0.0..800.0),
            _ => r.random_range(-750.0..750.0),
        });
    }
    for scale in [1.0, 2.5, 1e-3] {
        for len in [0, 1, 3, 63, 64, 65, x.len()] {
            for offset in [0, 7] {
                let src = &x[offset.min(x.len())..][..len.min(x.len() - offset.min(x.len()))];
                let mut v = src.to_vec();
                exp_scaled_in_place(&mut v, scale);
                for (a, &xi) in v.iter().zip(src) {
                    let b = scale * exp_kernel(xi);
                    assert!(
                        a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()),
                        "x {xi:e}, scale {scale}: {a:e} vs {b:e}"
                    );
                }
            }
        }
    }
}

#[test]
fn batched_and_single_row_predictions_agree() {
    let d = 4;
    let (x, y) = synthetic(28, 300, d, 0.05);
    let (xt, _) = synthetic(29, 40, d, 0.0);
    let data = Dataset::new(&x, d, &y, 3).unwrap();
    let models: [Box<dyn Regressor>; 2] = [
        Box::new(ExactGpParams::new(kernel(d)).fit(&data).unwrap()),
        Box::new(
            SogpParams {
                kernel: kernel(d),
                settings: SogpSettings::with_capacity(60),
            }
            .fit(&data)
            .unwrap(),
        ),
    ];
    for model in &models {
        let batch = model.predict(&xt, NOISY).unwrap();
        for r in 0..40 {
            let one = model.predict(&xt[r * d..(r + 1) * d], NOISY).unwrap();
            // Relative 1e-12 (the batch path uses a matrix product for K* C).
            assert_close(
                &one.mean,
                &batch.mean[r * 3..(r + 1) * 3],
                1e-12,
                1e-3,
                "mean",
            );
            assert_close(
                &one.variance,
                &batch.variance[r * 3..(r + 1) * 3],
                1e-12,
                0.0,
                "var",
            );
        }
    }
}

/// Joint angles and end-effector positions of the 4-joint WAM (`wam().subset(4, start)`)
/// recorded by the simulator doing seeded quasi-random joint sines (default measurement noise,
/// 500 Hz), every `stride`-th row of a `duration`-second recording per seed.
fn wam4_recorded(
    seeds: &[u64],
    duration: f64,
    stride: usize,
    excursion: f64,
) -> (Vec<f64>, Vec<f64>) {
    use crate::robot::{
        JointSines, JointSinesParams, RecordConfig, Task, WAM_CONTROL_HZ, record, wam,
        wam_start_posture,
    };
    let q_full = wam_start_posture();
    let chain = wam().subset(4, &q_full).unwrap();
    let q0 = q_full[..4].to_vec();
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for &seed in seeds {
        let js = JointSines::seeded(
            &chain,
            &q0,
            &JointSinesParams {
                seed,
                fraction: 0.9,
                max_excursion: excursion,
                ..JointSinesParams::default()
            },
        )
        .unwrap();
        let cfg = RecordConfig {
            seed,
            ..RecordConfig::new(duration, WAM_CONTROL_HZ, q0.clone())
        };
        let rec = record(&chain, &Task::JointSines(js), &cfg, |_| {}).unwrap();
        let (iq, ix) = (
            rec.column_index("q1").unwrap(),
            rec.column_index("x").unwrap(),
        );
        for r in (0..rec.rows).step_by(stride) {
            let row = rec.row(r).unwrap();
            x.extend_from_slice(&row[iq..iq + 4]);
            y.extend_from_slice(&row[ix..ix + 3]);
        }
    }
    (x, y)
}

/// An empty 4-input, 3-output sparse GP with standardizers fitted on (x, y).
fn empty_sogp(kernel: &SeArdParams, capacity: usize, x: &[f64], y: &[f64]) -> Sogp {
    SogpParams {
        kernel: kernel.clone(),
        settings: SogpSettings::with_capacity(capacity),
    }
    .empty(
        Standardizer::fit(x, 4).unwrap(),
        Standardizer::fit(y, 3).unwrap(),
    )
    .unwrap()
}

/// Runs `gp` over the rows, checking the invariants after every update: size ≤ capacity,
/// Q_ii + C_ii > 0, and finite, non-negative predictions at `xt`'s first rows.
fn stream_checking_invariants(gp: &mut Sogp, x: &[f64], y: &[f64], xt: &[f64]) -> [usize; 3] {
    let (d, m) = (gp.input_dim(), gp.output_dim());
    let probe = &xt[..d * 5];
    let mut kinds = [0; 3];
    for (t, (xr, yr)) in x.chunks_exact(d).zip(y.chunks_exact(m)).enumerate() {
        let kind = gp.update(xr, yr).unwrap();
        kinds[kind as usize] += 1;
        let inv = gp.invariants();
        assert!(inv.size <= inv.capacity, "step {t}: {inv:?}");
        assert!(inv.min_q_plus_c > 0.0, "step {t}: {inv:?}");
        assert_eq!(inv.asymmetry_c, 0.0);
        let p = gp.predict(probe, LATENT).unwrap();
        assert!(
            p.mean.iter().all(|v| v.is_finite())
                && p.variance.iter().all(|v| v.is_finite() && *v >= 0.0),
            "step {t}: {p:?}"
        );
    }
    kinds
}

/// Regression: on the recorded 4-joint WAM with its fitted hyperparameters (long length
/// scales, σ_f² ≈ 46, σ_n² ≈ 3e-6 standardized), K_BB is singular to working precision after a
/// few basis vectors. The former recursively updated Q = K_BB⁻¹ and C lost positive
/// definiteness by step 19 (Q_ii + C_ii = −20) and every prediction turned NaN.
#[test]
fn sparse_gp_stays_finite_on_the_recorded_wam_with_a_near_singular_basis() {
    let (x, y) = wam4_recorded(&[1, 2, 3, 4], 20.0, 10, 0.5);
    let (xt, yt) = wam4_recorded(&[5], 20.0, 10, 0.5);
    // Rounded from fit_hyperparameters on these rows (2 starts, 800 rows).
    let kernel = SeArdParams {
        signal_var: 45.9,
        length_scales: vec![11.1, 12.3, 15.5, 11.1],
        noise_var: 2.76e-6,
    };
    for capacity in [30, 200] {
        let mut gp = empty_sogp(&kernel, capacity, &x, &y);
        let kinds = stream_checking_invariants(&mut gp, &x, &y, &xt);
        let p = gp.predict(&xt, NOISY).unwrap();
        let score = nmse(&p.mean, &yt, 3);
        eprintln!(
            "capacity {capacity}: {} BVs, kinds {kinds:?}, nMSE {score:e}",
            gp.len()
        );
        // Measured 5.4e-5 (30 BVs, with deletions) and 2.9e-5 (48 BVs); coarse bound 1e-3.
        assert!(score < 1e-3, "nMSE {score:e}");
        // The factor's pivots stay at the novelty threshold (1e-6 σ_f²) or above.
        assert!(
            gp.min_relative_pivot() >= 0.99e-6,
            "{}",
            gp.min_relative_pivot()
        );
    }
}

/// Issue 5's budgeted accuracy on the simulated 4-joint WAM (`wam().subset(4, start)`):
/// quasi-random joint sines with excursions up to 1.5 rad, 8 training recordings of 12 s and 2
/// held-out ones (other seeds), 50 Hz, default measurement noise; hyperparameters fitted
/// on 600 training rows.
#[test]
fn budgeted_sparse_gp_learns_the_four_joint_wam_and_improves_with_capacity() {
    let (x, y) = wam4_recorded(&[1, 2, 3, 4, 5, 6, 7, 8], 12.0, 10, 1.5);
    let (xt, yt) = wam4_recorded(&[9, 10], 12.0, 10, 1.5);
    let data = Dataset::new(&x, 4, &y, 3).unwrap();
    let hyper = fit_hyperparameters(
        &HyperFitSettings {
            restarts: 2,
            max_rows: 600,
            max_iter: 80,
            seed: 1,
            ..HyperFitSettings::default()
        },
        &data,
    )
    .unwrap();
    let mut scores = Vec::new();
    for capacity in [50, 100, 200] {
        let mut gp = empty_sogp(&hyper.params, capacity, &x, &y);
        let kinds = stream_checking_invariants(&mut gp, &x, &y, &xt);
        let p = gp.predict(&xt, LATENT).unwrap();
        scores.push(nmse(&p.mean, &yt, 3));
        eprintln!("capacity {capacity}: {} BVs, kinds {kinds:?}", gp.len());
    }
    eprintln!(
        "WAM-4 nMSE at capacities 50/100/200: {scores:?}; {:?}",
        hyper.params
    );
    // Coarse order only: nMSE < 1e-2, 1e-3, 1e-4 (measured about 1.4e-3, 1e-4, 1e-5), and
    // strictly better with each doubling of the budget.
    for (s, bound) in scores.iter().zip([1e-2, 1e-3, 1e-4]) {
        assert!(*s < bound, "nMSE at capacities 50/100/200: {scores:?}");
    }
    assert!(scores[1] < scores[0] && scores[2] < scores[1], "{scores:?}");
}

// ----- hardening (issue 11): bad input is named, never turned into INTERNAL -----

#[test]
fn a_column_spread_over_1e300_is_refused_by_name_by_the_exact_and_the_sparse_gp_alike() {
    let d = 3;
    let (x, y) = synthetic(90, 60, d, 0.05);
    let mut wide_x = x.clone();
    for row in wide_x.chunks_exact_mut(d) {
        row[1] *= 1e300;
    }
    let mut wide_y = y.clone();
    for row in wide_y.chunks_exact_mut(3) {
        row[0] *= 1e300;
    }
    for (xs, ys, what, column) in [(&wide_x, &y, "inputs", 1), (&x, &wide_y, "outputs", 0)] {
        let data = Dataset::new(xs, d, ys, 3).unwrap();
        let expected = GpError::ColumnOverflow { what, column };
        let exact = ExactGpParams::new(kernel(d)).fit(&data).unwrap_err();
        let sparse = SogpParams {
            kernel: kernel(d),
            settings: SogpSettings::with_capacity(20),
        }
        .fit(&data)
        .unwrap_err();
        let hyper = fit_hyperparameters(&HyperFitSettings::default(), &data).unwrap_err();
        assert_eq!(exact, expected);
        assert_eq!(sparse, expected);
        assert_eq!(hyper, expected);
        match crate::error::Error::from(exact) {
            crate::error::Error::InvalidArgument { field, reason } => {
                assert_eq!(field, what);
                assert!(reason.starts_with(&format!("column {column} ")), "{reason}");
            }
            other => panic!("{other:?}"),
        }
    }
}

#[test]
fn an_output_column_spread_over_1e100_still_gives_finite_predictions_in_raw_units() {
    // Below MAX_SCALE = 1e150 the standardization is exact and variance · σ_y² ≤ ~1e200.
    let d = 2;
    let (x, mut y) = synthetic(91, 80, d, 0.05);
    for row in y.chunks_exact_mut(3) {
        row[2] *= 1e100;
    }
    let data = Dataset::new(&x, d, &y, 3).unwrap();
    let gp = ExactGpParams::new(kernel(d)).fit(&data).unwrap();
    let p = gp.predict(&x[..4 * d], NOISY).unwrap();
    assert!(p.mean.iter().chain(&p.variance).all(|v| v.is_finite()));
    // Training rows are reproduced to the noise level: |error| < 1 output std (1e100 scale).
    let sd = gp.scalers().1.scale[2];
    for r in 0..4 {
        assert!((p.mean[r * 3 + 2] - y[r * 3 + 2]).abs() < sd, "row {r}");
    }
}

#[test]
fn hyperparameters_outside_their_ranges_are_refused_naming_the_field() {
    let d = 2;
    let (x, y) = synthetic(92, 40, d, 0.05);
    let data = Dataset::new(&x, d, &y, 3).unwrap();
    let cases = [
        (
            SeArdParams {
                length_scales: vec![1e-300, 1.0],
                ..kernel(d)
            },
            "length_scales",
        ),
        (
            SeArdParams {
                signal_var: 1e308,
                ..kernel(d)
            },
            "signal_var",
        ),
        (
            SeArdParams {
                noise_var: 1e5,
                ..kernel(d)
            },
            "noise_var",
        ),
        (
            SeArdParams {
                length_scales: vec![1.0, 1e5],
                ..kernel(d)
            },
            "length_scales",
        ),
    ];
    for (k, field) in cases {
        let exact = ExactGpParams::new(k.clone()).fit(&data).unwrap_err();
        let sparse = SogpParams {
            kernel: k,
            settings: SogpSettings::with_capacity(10),
        }
        .fit(&data)
        .unwrap_err();
        for e in [exact, sparse] {
            assert!(
                matches!(&e, GpError::InvalidParameter { name, .. } if *name == field),
                "{e:?}"
            );
            assert!(e.to_string().contains("standardized units"), "{e}");
        }
    }
    // The ends of the ranges are accepted and give finite predictions.
    for k in [
        SeArdParams {
            length_scales: vec![1e-4, 1e4],
            signal_var: 1e6,
            noise_var: 1e4,
        },
        SeArdParams {
            length_scales: vec![1e4, 1e-4],
            signal_var: 1e-6,
            noise_var: 1e-300,
        },
    ] {
        let gp = ExactGpParams::new(k).fit(&data).unwrap();
        let p = gp.predict(&x[..2 * d], NOISY).unwrap();
        assert!(p.mean.iter().chain(&p.variance).all(|v| v.is_finite()));
    }
}

#[test]
fn a_jitter_schedule_up_to_f64_max_stops_at_a_finite_jitter() {
    // Duplicated inputs without noise need jitter; a schedule whose maximum is f64::MAX must
    // still end with a finite δ (it succeeds long before), and a non-finite policy is refused.
    let x = vec![0.5; 20 * 2];
    let y: Vec<f64> = (0..20).map(|i| i as f64).collect();
    let data = Dataset::new(&x, 2, &y, 1).unwrap();
    let k = SeArdParams {
        signal_var: 1.0,
        length_scales: vec![1.0, 1.0],
        noise_var: 1e-300,
    };
    let wide = ExactGpParams {
        jitter: JitterPolicy {
            initial: 1e-10,
            factor: 10.0,
            max: f64::MAX,
        },
        ..ExactGpParams::new(k.clone())
    };
    let gp = wide.fit(&data).unwrap();
    assert!(
        gp.jitter() > 0.0 && gp.jitter().is_finite(),
        "{}",
        gp.jitter()
    );
    let nan = ExactGpParams {
        jitter: JitterPolicy {
            max: f64::NAN,
            ..JitterPolicy::default()
        },
        ..ExactGpParams::new(k)
    };
    assert!(matches!(
        nan.fit(&data).unwrap_err(),
        GpError::InvalidParameter {
            name: "jitter.max",
            ..
        }
    ));
}

#[test]
fn a_field_named_error_states_its_field_once_in_the_domain_error() {
    let d = 2;
    let bad = Standardizer {
        mean: vec![0.0; d],
        scale: vec![f64::NAN, 1.0],
    };
    let e = SogpParams {
        kernel: kernel(d),
        settings: SogpSettings::with_capacity(5),
    }
    .empty(bad, Standardizer::identity(3))
    .unwrap_err();
    let domain = crate::error::Error::from(e);
    assert_eq!(
        domain.to_string(),
        "standardizer scale: non-finite value at index 0"
    );
}

#[test]
fn caller_given_sizes_are_bounded_before_they_size_an_allocation() {
    let d = 2;
    let (x, y) = synthetic(93, 30, d, 0.05);
    let data = Dataset::new(&x, d, &y, 3).unwrap();
    for (settings, name) in [
        (
            HyperFitSettings {
                restarts: usize::MAX,
                ..HyperFitSettings::default()
            },
            "restarts",
        ),
        (
            HyperFitSettings {
                max_rows: usize::MAX,
                ..HyperFitSettings::default()
            },
            "max_rows",
        ),
    ] {
        let e = fit_hyperparameters(&settings, &data).unwrap_err();
        assert!(
            matches!(&e, GpError::InvalidParameter { name: n, .. } if *n == name),
            "{e:?}"
        );
    }
    // An exact GP's max_rows above the hard ceiling is capped at it, before any n² matrix.
    let n = MAX_EXACT_ROWS + 1;
    let big_x: Vec<f64> = (0..n).map(|i| i as f64).collect();
    let big_y = vec![0.0; n];
    let big = Dataset::new(&big_x, 1, &big_y, 1).unwrap();
    let params = ExactGpParams {
        max_rows: usize::MAX,
        ..ExactGpParams::new(kernel(1))
    };
    assert_eq!(
        params.fit(&big).unwrap_err(),
        GpError::TooManyRows {
            rows: n,
            limit: MAX_EXACT_ROWS
        }
    );
}

#[test]
fn a_watched_hyperparameter_fit_reports_progress_and_a_cancelled_one_stops() {
    let (x, y) = gp_prior_sample(16, 200, &[0.7, 1.2, 1.5]);
    let data = Dataset::new(&x, 3, &y, 1).unwrap();
    let settings = HyperFitSettings {
        restarts: 2,
        seed: 3,
        ..HyperFitSettings::default()
    };
    let work = crate::work::Work::tracked();
    let watched = crate::gp::fit_hyperparameters_with(&settings, &data, &work).unwrap();
    let last = work.latest().expect("the fit reports");
    assert!(last.fraction > 0.5 && last.fraction <= 1.0, "{last:?}");
    assert!(last.message.contains("restart 2 of 2"), "{last:?}");
    assert_eq!(
        watched.params,
        fit_hyperparameters(&settings, &data).unwrap().params
    );

    let cancelled = crate::work::Work::tracked();
    cancelled.cancel();
    assert_eq!(
        crate::gp::fit_hyperparameters_with(&settings, &data, &cancelled).unwrap_err(),
        GpError::Cancelled
    );
    // Cancelled from another thread once the first evaluation has reported.
    let work = crate::work::Work::tracked();
    let watcher = {
        let work = work.clone();
        std::thread::spawn(move || {
            while work.latest().is_none() {
                std::thread::yield_now();
            }
            work.cancel();
        })
    };
    let r = crate::gp::fit_hyperparameters_with(&settings, &data, &work);
    watcher.join().unwrap();
    assert_eq!(r.unwrap_err(), GpError::Cancelled);
}

#[test]
fn a_watched_sparse_fit_equals_the_plain_fit_and_a_cancelled_one_stops() {
    let (x, y) = synthetic(17, 5000, 3, 0.05);
    let data = Dataset::new(&x, 3, &y, 3).unwrap();
    let params = SogpParams {
        kernel: kernel(3),
        settings: SogpSettings::with_capacity(40),
    };
    let work = crate::work::Work::tracked();
    let watched = params.fit_with(&data, &work).unwrap();
    let last = work.latest().unwrap();
    assert_eq!(last.fraction, 1.0);
    assert!(last.message.contains("5000 of 5000"), "{last:?}");
    assert_eq!(watched.to_state(), params.fit(&data).unwrap().to_state());
    let cancelled = crate::work::Work::tracked();
    cancelled.cancel();
    assert_eq!(
        params.fit_with(&data, &cancelled).unwrap_err(),
        GpError::Cancelled
    );
}

#[test]
fn a_screened_hyperparameter_fit_refines_the_best_start_on_all_rows_and_reports_each_stage() {
    let truth = [0.5, 1.0, 1.6];
    let (x, y) = gp_prior_sample(15, 400, &truth);
    let data = Dataset::new(&x, 3, &y, 1).unwrap();
    // Starts on 100 rows, refined on 200, then on all 400.
    let settings = HyperFitSettings {
        restarts: 3,
        seed: 7,
        screen_rows: 100,
        ..HyperFitSettings::default()
    };
    let work = crate::work::Work::tracked();
    let fit = crate::gp::fit_hyperparameters_with(&settings, &data, &work).unwrap();
    assert_eq!(fit.restarts.len(), 3);
    assert!(
        fit.restarts.iter().all(|r| r.rows == 100),
        "{:?}",
        fit.restarts
    );
    let stages: Vec<usize> = fit.refinement.iter().map(|r| r.rows).collect();
    assert_eq!(stages, [200, 400]);
    assert_eq!(fit.rows_used, 400);
    let last = work.latest().expect("the fit reports");
    assert!(last.fraction > 0.5 && last.fraction <= 1.0, "{last:?}");
    assert!(
        last.message.contains("refining on 400 of 400 rows"),
        "{last:?}"
    );
    // The reported LML is that of all rows, and the screened fit ends where the unscreened
    // one does (to the optimizer's tolerance).
    assert_recovers(&fit, &truth, &data);
    let unscreened = fit_hyperparameters(
        &HyperFitSettings {
            screen_rows: 0,
            ..settings
        },
        &data,
    )
    .unwrap();
    assert!(
        (fit.log_marginal_likelihood - unscreened.log_marginal_likelihood).abs()
            < 1e-4 * unscreened.log_marginal_likelihood.abs(),
        "{} vs {}",
        fit.log_marginal_likelihood,
        unscreened.log_marginal_likelihood
    );
    assert_eq!(fit_hyperparameters(&settings, &data).unwrap(), fit);
    let cancelled = crate::work::Work::tracked();
    cancelled.cancel();
    assert_eq!(
        crate::gp::fit_hyperparameters_with(&settings, &data, &cancelled).unwrap_err(),
        GpError::Cancelled
    );
}

#[test]
fn an_update_after_a_prediction_at_the_same_input_equals_the_update_alone() {
    let d = 4;
    let (x, y) = synthetic(30, 300, d, 0.05);
    let params = SogpParams {
        kernel: kernel(d),
        settings: SogpSettings {
            refresh_every: 7,
            ..SogpSettings::with_capacity(20)
        },
    };
    let mut a = params
        .empty(
            Standardizer::fit(&x, d).unwrap(),
            Standardizer::fit(&y, 3).unwrap(),
        )
        .unwrap();
    let mut b = a.clone();
    let opts = PredictOptions {
        jacobian: true,
        include_noise: false,
    };
    for (r, (xr, yr)) in x.chunks_exact(d).zip(y.chunks_exact(3)).enumerate() {
        // b predicts at the input it learns next, so its update starts from the prediction's
        // projection; a fresh clone of a (empty cache) predicts the same.
        let pb = b.predict(xr, opts).unwrap();
        assert_eq!(pb, a.clone().predict(xr, opts).unwrap());
        if r % 3 == 1 {
            // A prediction elsewhere replaces the cached projection.
            b.predict(&x[..d], opts).unwrap();
        }
        if r % 5 == 2 {
            // A change of the model in between invalidates it.
            a.refresh().unwrap();
            b.refresh().unwrap();
        }
        assert_eq!(a.update(xr, yr).unwrap(), b.update(xr, yr).unwrap());
    }
    assert_eq!(a.to_state(), b.to_state());
    assert_eq!(a.len(), 20);
}

#[test]
fn a_deferred_refresh_run_after_each_update_gives_the_same_model_as_the_inline_one() {
    let d = 4;
    let (x, y) = synthetic(31, 400, d, 0.05);
    let params = SogpParams {
        kernel: kernel(d),
        settings: SogpSettings {
            refresh_every: 9,
            ..SogpSettings::with_capacity(25)
        },
    };
    let inline = params
        .empty(
            Standardizer::fit(&x, d).unwrap(),
            Standardizer::fit(&y, 3).unwrap(),
        )
        .unwrap();
    let mut inline_model = inline.clone();
    let mut deferred = inline.clone();
    deferred.set_refresh_deferred(true);
    let mut never_run = inline;
    never_run.set_refresh_deferred(true);
    let (mut ran, mut waited) = (0, 0);
    let mut most_pending = 0;
    for (xr, yr) in x.chunks_exact(d).zip(y.chunks_exact(3)) {
        inline_model.update(xr, yr).unwrap();
        deferred.update(xr, yr).unwrap();
        if deferred.refresh_due() {
            waited += 1;
        }
        if deferred.refresh_if_due().unwrap() {
            ran += 1;
        }
        assert!(!deferred.refresh_due());
        assert_eq!(deferred.to_state(), inline_model.to_state());
        // Left alone, a deferred refresh still runs by itself at twice the interval.
        never_run.update(xr, yr).unwrap();
        most_pending = most_pending.max(never_run.deletions_since_refresh());
    }
    assert!(ran > 3, "only {ran} deferred refreshes were exercised");
    assert_eq!(ran, waited);
    assert!(
        (9..18).contains(&most_pending),
        "an untended deferred refresh waited for {most_pending} deletions"
    );
}

/// Every second update re-anchors one deletion score, the indices in turn, and
/// `last_reanchored` reports which (or none).
#[test]
fn the_deletion_scores_are_re_anchored_every_second_update_in_turn() {
    let (mut gp, _) = fitted_sparse_3d(71, 120, 20);
    let (x, y) = synthetic(72, 40, 3, 0.05);
    let mut anchored = Vec::new();
    for (xr, yr) in x.chunks_exact(3).zip(y.chunks_exact(3)) {
        let seen = gp.samples_seen();
        gp.update(xr, yr).unwrap();
        match gp.last_reanchored() {
            None => assert_eq!(seen % 2, 1, "update {seen} re-anchored none"),
            Some(i) => {
                assert_eq!(seen % 2, 0, "update {seen} re-anchored {i}");
                assert!(i < gp.len());
                anchored.push(i);
            }
        }
    }
    assert_eq!(anchored.len(), 20);
    let n = gp.len();
    for w in anchored.windows(2) {
        assert_eq!(w[1], (w[0] + 1) % n, "indices in turn: {anchored:?}");
    }
}
