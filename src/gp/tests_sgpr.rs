//! Tests of the variational sparse GP against independent references: the exact GP (the bound
//! with Z = X is the exact log marginal likelihood), central finite differences, and a numpy
//! fixture (`fixtures/sgpr_reference.json`, made by `fixtures/sgpr_reference.py`). Every
//! tolerance is stated at its assertion.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::gp::exact::log_marginal_likelihood;
use crate::gp::sgpr::testing::{bound_and_gradient, posterior_at};
use crate::gp::*;
use crate::work::Work;

fn data(seed: u64, rows: usize, d: usize, p: usize, noise: f64) -> (Vec<f64>, Vec<f64>) {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let mut x = Vec::with_capacity(rows * d);
    let mut y = Vec::with_capacity(rows * p);
    for _ in 0..rows {
        let row: Vec<f64> = (0..d).map(|_| r.random_range(-2.0..2.0)).collect();
        let s: f64 = row
            .iter()
            .enumerate()
            .map(|(i, v)| v * (0.5 + 0.2 * i as f64))
            .sum();
        for j in 0..p {
            let e: f64 = r.sample(StandardNormal);
            y.push((s + j as f64).sin() * (1.0 + j as f64) + 0.3 * row[0] + noise * e);
        }
        x.extend(row);
    }
    (x, y)
}

fn kernel(d: usize) -> SeArdParams {
    SeArdParams {
        signal_var: 1.3,
        length_scales: (0..d).map(|i| 0.8 + 0.3 * i as f64).collect(),
        noise_var: 0.05,
    }
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1e-300)
}

#[test]
fn with_the_inducing_inputs_at_the_rows_the_bound_is_the_exact_log_marginal_likelihood() {
    let (d, p) = (2, 2);
    let (x, y) = data(1, 40, d, p, 0.1);
    let ds = Dataset::new(&x, d, &y, p).unwrap();
    let k = kernel(d);
    let xs = Standardizer::fit(&x, d).unwrap();
    let ys = Standardizer::fit(&y, p).unwrap();
    let (z, yz) = (xs.apply(&x), ys.apply(&y));
    let (exact, exact_grad, jitter) =
        log_marginal_likelihood(&k, &z, &yz, d, p, &JitterPolicy::default(), true).unwrap();
    assert_eq!(jitter, 0.0);
    let (bound, grad) = bound_and_gradient(&ds, &k, &z, 0.0, 7, 2);
    // The two differ only by rounding in an O(n³) factorization: 1e-9 relative.
    assert!(rel(bound, exact) < 1e-9, "bound {bound} vs exact {exact}");
    // The hyperparameter gradients agree too (the Z part has no exact counterpart).
    for i in 0..d + 2 {
        assert!(
            (grad[i] - exact_grad[i]).abs() < 1e-6 * exact_grad[i].abs().max(1.0),
            "θ_{i}: {} vs {}",
            grad[i],
            exact_grad[i]
        );
    }
}

#[test]
fn with_the_inducing_inputs_at_the_rows_predictions_are_the_exact_gps() {
    let (d, p) = (3, 2);
    let (x, y) = data(2, 60, d, p, 0.1);
    let ds = Dataset::new(&x, d, &y, p).unwrap();
    let k = kernel(d);
    let z = Standardizer::fit(&x, d).unwrap().apply(&x);
    let sparse = posterior_at(&ds, &k, &z, 0.0);
    let exact = ExactGpParams::new(k).fit(&ds).unwrap();
    let (q, _) = data(3, 25, d, p, 0.0);
    for include_noise in [false, true] {
        let opts = PredictOptions {
            jacobian: true,
            include_noise,
        };
        let a = sparse.predict(&q, opts).unwrap();
        let b = exact.predict(&q, opts).unwrap();
        // Different algebra for one posterior (B = I + Φ/s against K + sI): 1e-7 of the
        // output scale.
        for (u, v) in a.mean.iter().zip(&b.mean) {
            assert!((u - v).abs() < 1e-7 * v.abs().max(1.0), "mean {u} vs {v}");
        }
        for (u, v) in a.variance.iter().zip(&b.variance) {
            assert!(
                (u - v).abs() < 1e-7 * v.abs().max(1e-3),
                "variance {u} vs {v}"
            );
        }
        let (ja, jb) = (a.jacobian.unwrap(), b.jacobian.unwrap());
        for (u, v) in ja.iter().zip(&jb) {
            assert!(
                (u - v).abs() < 1e-7 * v.abs().max(1.0),
                "jacobian {u} vs {v}"
            );
        }
    }
}

#[test]
fn every_gradient_of_the_bound_matches_central_differences() {
    let (d, p, m) = (3, 2, 7);
    let (x, y) = data(4, 80, d, p, 0.2);
    let ds = Dataset::new(&x, d, &y, p).unwrap();
    let k = kernel(d);
    let mut r = ChaCha8Rng::seed_from_u64(5);
    let z: Vec<f64> = (0..m * d).map(|_| r.random_range(-1.5..1.5)).collect();
    let (f0, grad) = bound_and_gradient(&ds, &k, &z, 1e-6, 13, 2);
    let mut theta = k.to_log();
    theta.extend_from_slice(&z);
    let h = 1e-5;
    let at = |t: &[f64]| {
        let kk = SeArdParams::from_log(&t[..d + 2]);
        bound_and_gradient(&ds, &kk, &t[d + 2..], 1e-6, 13, 2).0
    };
    for i in 0..theta.len() {
        let (mut up, mut down) = (theta.clone(), theta.clone());
        up[i] += h;
        down[i] -= h;
        let fd = (at(&up) - at(&down)) / (2.0 * h);
        // Central differences are O(h²) = 1e-10 accurate, rounding adds |F|·ε/h ≈ 1e-9:
        // 1e-6 absolute, or 1e-6 relative for large entries.
        assert!(
            (fd - grad[i]).abs() < 1e-6 * fd.abs().max(1.0),
            "θ_{i} (F = {f0}): analytic {} vs central difference {fd}",
            grad[i]
        );
    }
}

#[test]
fn the_bound_does_not_depend_on_the_number_of_threads_and_little_on_the_chunking() {
    let (d, p, m) = (2, 3, 9);
    let (x, y) = data(6, 301, d, p, 0.1);
    let ds = Dataset::new(&x, d, &y, p).unwrap();
    let k = kernel(d);
    let mut r = ChaCha8Rng::seed_from_u64(7);
    let z: Vec<f64> = (0..m * d).map(|_| r.random_range(-1.5..1.5)).collect();
    let one = bound_and_gradient(&ds, &k, &z, 1e-6, 17, 1);
    let four = bound_and_gradient(&ds, &k, &z, 1e-6, 17, 4);
    // Lanes are summed in a fixed order: bit for bit.
    assert_eq!(one, four);
    // Another chunking sums in another order: within rounding (1e-10 relative).
    let whole = bound_and_gradient(&ds, &k, &z, 1e-6, 1000, 2);
    assert!(rel(one.0, whole.0) < 1e-10);
    for (a, b) in one.1.iter().zip(&whole.1) {
        assert!((a - b).abs() < 1e-8 * a.abs().max(1.0));
    }
}

#[test]
fn a_fit_raises_the_bound_and_predicts_held_out_rows() {
    let (d, p) = (2, 2);
    let (x, y) = data(8, 3000, d, p, 0.05);
    let ds = Dataset::new(&x, d, &y, p).unwrap();
    let settings = SgprSettings {
        inducing: 40,
        max_iter: 60,
        seed: 3,
        ..SgprSettings::default()
    };
    let fit = fit_sgpr(&settings, &DatasetChunks::new(&ds, 512), &Work::none()).unwrap();
    assert!(
        fit.bound > fit.start_bound,
        "{} ≤ {}",
        fit.bound,
        fit.start_bound
    );
    assert_eq!(fit.inducing, 40);
    assert_eq!(fit.rows, 3000);
    assert!(fit.at_bounds.is_empty(), "{:?}", fit.at_bounds);
    let (q, t) = data(9, 500, d, p, 0.0);
    let pred = fit.model.predict(&q, PredictOptions::default()).unwrap();
    let plain_nmse = nmse(&pred.mean, &t, p);
    // Noise 0.05 on outputs of variance ≈ 1–4: a good model is far below 1e-2.
    assert!(plain_nmse < 1e-2, "held-out nMSE {plain_nmse}");
    // The same seed gives the same model, bit for bit.
    let again = fit_sgpr(&settings, &DatasetChunks::new(&ds, 512), &Work::none()).unwrap();
    assert_eq!(again.model.to_state(), fit.model.to_state());
    assert_eq!(
        fit.sample_rows, 0,
        "3000 rows are not more than twice the 10 000 sample"
    );
    // With a sample of 600 rows, most iterations run on it first, then on every row.
    let staged = SgprSettings {
        sample_rows: 600,
        sample_iter: 60,
        max_iter: 10,
        ..settings
    };
    let fit = fit_sgpr(&staged, &DatasetChunks::new(&ds, 512), &Work::none()).unwrap();
    assert_eq!(fit.sample_rows, 600);
    assert!(fit.sample_iterations > 10 && fit.iterations <= 10);
    assert!(
        fit.bound > fit.start_bound,
        "{} ≤ {}",
        fit.bound,
        fit.start_bound
    );
    let pred = fit.model.predict(&q, PredictOptions::default()).unwrap();
    let staged_nmse = crate::gp::nmse(&pred.mean, &t, p);
    assert!(
        staged_nmse < 1e-2,
        "held-out nMSE {staged_nmse} after the staged fit"
    );
}

#[test]
fn the_fitted_model_learns_online_and_round_trips_through_its_state() {
    let (d, p) = (2, 1);
    let (x, y) = data(10, 500, d, p, 0.05);
    let ds = Dataset::new(&x, d, &y, p).unwrap();
    let settings = SgprSettings {
        inducing: 15,
        max_iter: 20,
        ..SgprSettings::default()
    };
    let fit = fit_sgpr(&settings, &DatasetChunks::new(&ds, 100), &Work::none()).unwrap();
    let mut model = Sogp::from_state(fit.model.to_state()).unwrap();
    let (q, _) = data(11, 10, d, p, 0.0);
    let a = fit.model.predict(&q, PredictOptions::default()).unwrap();
    let b = model.predict(&q, PredictOptions::default()).unwrap();
    assert_eq!(a, b);
    let (nx, ny) = data(12, 30, d, p, 0.05);
    for (xr, yr) in nx.chunks_exact(d).zip(ny.chunks_exact(p)) {
        model.update(xr, yr).unwrap();
    }
    let c = model.predict(&q, PredictOptions::default()).unwrap();
    assert!(c.mean.iter().all(|v| v.is_finite()));
    assert!(model.len() <= 15);
}

#[test]
fn bad_settings_and_data_are_refused_with_the_field_named() {
    let (x, y) = data(13, 50, 2, 1, 0.1);
    let ds = Dataset::new(&x, 2, &y, 1).unwrap();
    let src = DatasetChunks::new(&ds, 10);
    let refuse = |s: SgprSettings, name: &str| match fit_sgpr(&s, &src, &Work::none()) {
        Err(GpError::InvalidParameter { name: got, .. }) => assert_eq!(got, name),
        other => panic!("{name}: {other:?}"),
    };
    refuse(
        SgprSettings {
            inducing: 0,
            ..SgprSettings::default()
        },
        "inducing",
    );
    refuse(
        SgprSettings {
            jitter: f64::NAN,
            ..SgprSettings::default()
        },
        "jitter",
    );
    refuse(
        SgprSettings {
            chunk_rows: 0,
            ..SgprSettings::default()
        },
        "chunk_rows",
    );
    let mut bad = x.clone();
    bad[17] = f64::INFINITY;
    let bd = Dataset::new(&bad, 2, &y, 1);
    // Dataset::new may refuse it first; if not, the fit does.
    if let Ok(bd) = bd {
        let r = fit_sgpr(
            &SgprSettings::default(),
            &DatasetChunks::new(&bd, 10),
            &Work::none(),
        );
        assert!(matches!(r, Err(GpError::NonFinite { .. })), "{r:?}");
    }
    // More inducing inputs than distinct rows: as many as there are rows.
    let fit = fit_sgpr(
        &SgprSettings {
            inducing: 500,
            max_iter: 5,
            ..SgprSettings::default()
        },
        &src,
        &Work::none(),
    )
    .unwrap();
    assert_eq!(fit.inducing, 50);
}

#[test]
fn a_cancelled_fit_stops_with_cancelled() {
    let (x, y) = data(14, 400, 2, 1, 0.1);
    let ds = Dataset::new(&x, 2, &y, 1).unwrap();
    let work = Work::tracked();
    work.cancel();
    let r = fit_sgpr(
        &SgprSettings::default(),
        &DatasetChunks::new(&ds, 50),
        &work,
    );
    assert!(matches!(r, Err(GpError::Cancelled)), "{r:?}");
}

/// The numpy fixture: the bound and the predictions of the collapsed SGPR on 200 rows, at
/// given hyperparameters and inducing inputs (`fixtures/sgpr_reference.py`).
#[test]
fn the_bound_and_predictions_match_the_numpy_fixture() {
    let text = include_str!("fixtures/sgpr_reference.json");
    let v: serde_json::Value = serde_json::from_str(text).unwrap();
    let vec = |k: &str| -> Vec<f64> {
        v[k].as_array()
            .unwrap()
            .iter()
            .map(|e| e.as_f64().unwrap())
            .collect()
    };
    let (d, p) = (
        v["d"].as_u64().unwrap() as usize,
        v["p"].as_u64().unwrap() as usize,
    );
    let (x, y, z) = (vec("x"), vec("y"), vec("z_standardized"));
    let k = SeArdParams {
        signal_var: v["signal_variance"].as_f64().unwrap(),
        length_scales: vec("length_scales"),
        noise_var: v["noise_variance"].as_f64().unwrap(),
    };
    let jitter = v["jitter"].as_f64().unwrap();
    let ds = Dataset::new(&x, d, &y, p).unwrap();
    let (bound, _) = bound_and_gradient(&ds, &k, &z, jitter, 37, 2);
    let want = v["bound"].as_f64().unwrap();
    // Two implementations of one formula in f64: 1e-9 relative.
    assert!(rel(bound, want) < 1e-9, "bound {bound} vs numpy {want}");
    let model = posterior_at(&ds, &k, &z, jitter);
    let q = vec("query");
    let pred = model.predict(&q, PredictOptions::default()).unwrap();
    for (a, b) in pred.mean.iter().zip(&vec("mean")) {
        assert!((a - b).abs() < 1e-8 * b.abs().max(1.0), "mean {a} vs {b}");
    }
    for (a, b) in pred.variance.iter().zip(&vec("variance")) {
        assert!(
            (a - b).abs() < 1e-8 * b.abs().max(1e-3),
            "variance {a} vs {b}"
        );
    }
}
