//! Tests of the smoothing spline against SciPy (`scripts/smoothing_fixture.py`), brute-force
//! hat matrices, closed forms (the least-squares line) and a recovery experiment.

use super::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde_json::Value;

fn fixture() -> Value {
    serde_json::from_str(include_str!("fixtures/smoothing_fixture.json")).unwrap()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0f64, |m, x| m.max(x.abs()))
}

/// Largest |a − b| relative to the largest |b|.
fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let e = a
        .iter()
        .zip(b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
    e / max_abs(b)
}

/// Relative tolerances against SciPy at a given λ: both solve the same banded problem in
/// f64, scipy in a B-spline basis, so values agree to ~1e-12 and the derivatives (which
/// amplify the rounding of the coefficients by 1/h and 1/h²) to ~1e-9 of their range.
const VALUE_TOL: f64 = 1e-10;
const SLOPE_TOL: f64 = 1e-8;
const CURVATURE_TOL: f64 = 1e-7;

#[test]
fn values_and_derivatives_match_scipy_at_a_given_lambda() {
    let fx = fixture();
    for case in fx["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let (x, y) = (floats(&case["x"]), floats(&case["y"]));
        let w = (!case["w"].is_null()).then(|| floats(&case["w"]));
        let lam = case["lam"].as_f64().unwrap();
        let s = SmoothingSpline::fit(&x, &y, w.as_deref(), Smoothing::Lambda(lam)).unwrap();
        assert!((s.fit_info().lambda / lam - 1.0).abs() < 1e-12, "{name}");
        let k = s.at_knots();
        let (f, df, ddf) = (
            floats(&case["f"]),
            floats(&case["df"]),
            floats(&case["ddf"]),
        );
        assert!(rel_err(&k.value, &f) < VALUE_TOL, "{name} f");
        assert!(rel_err(s.fitted(), &f) < VALUE_TOL, "{name} fitted");
        assert!(rel_err(&k.first, &df) < SLOPE_TOL, "{name} f'");
        assert!(rel_err(&k.second, &ddf) < CURVATURE_TOL, "{name} f''");
        let xe = floats(&case["x_eval"]);
        let got: Vec<(f64, f64, f64)> = xe.iter().map(|&t| s.derivatives(t)).collect();
        let col = |i: usize| got.iter().map(|g| [g.0, g.1, g.2][i]).collect::<Vec<_>>();
        assert!(
            rel_err(&col(0), &floats(&case["f_eval"])) < VALUE_TOL,
            "{name}"
        );
        assert!(
            rel_err(&col(1), &floats(&case["df_eval"])) < SLOPE_TOL,
            "{name}"
        );
        // f'' is compared on its own range (the two outside points have f'' = 0 exactly)
        let ddf_eval = floats(&case["ddf_eval"]);
        assert!(rel_err(&col(2), &ddf_eval) < CURVATURE_TOL, "{name}");
        assert_eq!((col(2)[0], col(2)[xe.len() - 1]), (0.0, 0.0));
    }
}

#[test]
fn degrees_of_freedom_and_gcv_match_brute_force_hat_matrices() {
    let fx = fixture();
    for case in fx["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let (x, y) = (floats(&case["x"]), floats(&case["y"]));
        let w = (!case["w"].is_null()).then(|| floats(&case["w"]));
        let lam = case["lam"].as_f64().unwrap();
        let fit = SmoothingSpline::fit(&x, &y, w.as_deref(), Smoothing::Lambda(lam))
            .unwrap()
            .fit_info()
            .clone();
        let (dof, gcv) = (case["dof"].as_f64().unwrap(), case["gcv"].as_f64().unwrap());
        assert!(
            (fit.dof - dof).abs() < 1e-8 * dof,
            "{name}: {} vs {dof}",
            fit.dof
        );
        assert!(
            (fit.gcv / gcv - 1.0).abs() < 1e-8,
            "{name}: {} vs {gcv}",
            fit.gcv
        );
        // residual std from the same sums: n·RSS/(n−df)² = gcv, RSS/(n−df) = std²
        let n = x.len() as f64;
        let std2 = gcv * (n - dof) / n;
        assert!(
            (fit.residual_std.powi(2) / std2 - 1.0).abs() < 1e-8,
            "{name}"
        );
    }
}

#[test]
fn the_gcv_choice_matches_a_dense_minimization_and_scipys_choice() {
    let fx = fixture();
    let mut checked = 0;
    for case in fx["cases"].as_array().unwrap() {
        let Some(choice) = case.get("gcv_choice") else {
            continue;
        };
        let name = case["name"].as_str().unwrap();
        let (x, y) = (floats(&case["x"]), floats(&case["y"]));
        let s = SmoothingSpline::fit(&x, &y, None, Smoothing::Gcv).unwrap();
        let fit = s.fit_info();
        let dense = choice["dense_lam"].as_f64().unwrap();
        let scipy = choice["scipy_lam"].as_f64().unwrap();
        println!(
            "{name}: λ {:.6e} (dense {dense:.6e}, scipy {scipy:.6e}), dof {:.3}, {} evaluations",
            fit.lambda, fit.dof, fit.evaluations
        );
        // the golden-section tolerance is 1e-4 decade (2.3e-4 relative); the dense reference
        // stops at 1e-7 decade; GCV is flat at its minimum, so λ agrees to a few 1e-4
        assert!((fit.lambda / dense - 1.0).abs() < 1e-3, "{name}");
        assert!(!fit.at_search_bound, "{name}");
        let best = choice["dense_gcv"].as_f64().unwrap();
        assert!(
            fit.gcv <= best * (1.0 + 1e-7),
            "{name}: {} vs {best}",
            fit.gcv
        );
        assert!(
            (fit.dof - choice["dense_dof"].as_f64().unwrap()).abs() < 1e-2,
            "{name}"
        );
        // scipy's bounded Brent on λ ∈ (0, n) stops at an absolute 1e-5 in λ
        assert!((fit.lambda - scipy).abs() < 2e-5 + 1e-2 * scipy, "{name}");
        let scipy_f = floats(&choice["scipy_f"]);
        assert!(rel_err(s.fitted(), &scipy_f) < 1e-3, "{name}");
        checked += 1;
    }
    assert_eq!(checked, 3);
}

/// Weighted least-squares line through (t, y) with weights w.
fn wls_line(t: &[f64], y: &[f64], w: &[f64]) -> (f64, f64) {
    let sw: f64 = w.iter().sum();
    let mt = t.iter().zip(w).map(|(a, b)| a * b).sum::<f64>() / sw;
    let my = y.iter().zip(w).map(|(a, b)| a * b).sum::<f64>() / sw;
    let (mut stt, mut sty) = (0.0, 0.0);
    for i in 0..t.len() {
        stt += w[i] * (t[i] - mt) * (t[i] - mt);
        sty += w[i] * (t[i] - mt) * (y[i] - my);
    }
    let slope = sty / stt;
    (my - slope * mt, slope)
}

#[test]
fn a_huge_lambda_gives_the_weighted_least_squares_line_with_two_degrees_of_freedom() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let noise = Normal::new(0.0, 0.2).unwrap();
    let t: Vec<f64> = (0..50)
        .map(|i| 1.0 + 0.1 * i as f64 + 0.03 * ((i * 13) % 7) as f64)
        .collect();
    let y: Vec<f64> = t
        .iter()
        .map(|v| 2.0 - 0.5 * v + (3.0 * v).sin() + noise.sample(&mut rng))
        .collect();
    let w: Vec<f64> = (0..50).map(|i| 0.5 + (i % 5) as f64 * 0.4).collect();
    let (b0, b1) = wls_line(&t, &y, &w);
    let s = SmoothingSpline::fit(&t, &y, Some(&w), Smoothing::Lambda(1e12)).unwrap();
    for (i, &ti) in t.iter().enumerate() {
        let (v, d, dd) = s.derivatives(ti);
        assert!((v - (b0 + b1 * ti)).abs() < 1e-6, "row {i}");
        assert!((d - b1).abs() < 1e-6 && dd.abs() < 1e-6, "row {i}");
    }
    assert!((s.fit_info().dof - 2.0).abs() < 1e-6, "{:?}", s.fit_info());
}

#[test]
fn a_tiny_lambda_interpolates_with_all_degrees_of_freedom() {
    let t: Vec<f64> = (0..30).map(|i| (i as f64).powf(1.3) * 0.01).collect();
    let y: Vec<f64> = t.iter().map(|v| (7.0 * v).cos() + v * v).collect();
    let s = SmoothingSpline::fit(&t, &y, None, Smoothing::Lambda(1e-16)).unwrap();
    assert!(rel_err(s.fitted(), &y) < 1e-9);
    assert!((s.fit_info().dof - 30.0).abs() < 1e-6);
}

/// Column i of the hat matrix: the fit to the unit vector e_i.
fn brute_force_dof(t: &[f64], w: Option<&[f64]>, lam: f64) -> f64 {
    let n = t.len();
    (0..n)
        .map(|i| {
            let mut e = vec![0.0; n];
            e[i] = 1.0;
            SmoothingSpline::fit(t, &e, w, Smoothing::Lambda(lam))
                .unwrap()
                .fitted()[i]
        })
        .sum()
}

#[test]
fn the_banded_trace_equals_the_trace_of_the_hat_matrix_built_column_by_column() {
    let t: Vec<f64> = (0..45)
        .map(|i| 0.2 * i as f64 + 0.04 * ((i * 31) % 5) as f64)
        .collect();
    let w: Vec<f64> = (0..45).map(|i| 1.0 + ((i * 17) % 9) as f64 / 3.0).collect();
    let y: Vec<f64> = t.iter().map(|v| v.sin()).collect();
    for lam in [1e-4, 1e-2, 1.0, 1e2] {
        for weights in [None, Some(w.as_slice())] {
            let dof = SmoothingSpline::fit(&t, &y, weights, Smoothing::Lambda(lam))
                .unwrap()
                .fit_info()
                .dof;
            let want = brute_force_dof(&t, weights, lam);
            assert!((dof - want).abs() < 1e-9 * want, "λ {lam}: {dof} vs {want}");
        }
    }
}

#[test]
fn a_stated_noise_level_is_the_root_mean_square_residual_of_the_fit() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let noise = Normal::new(0.0, 0.05).unwrap();
    let t: Vec<f64> = (0..400).map(|i| i as f64 / 100.0).collect();
    let y: Vec<f64> = t
        .iter()
        .map(|v| (2.0 * v).sin() + noise.sample(&mut rng))
        .collect();
    for sigma in [0.02, 0.05, 0.1] {
        let fit = SmoothingSpline::fit(&t, &y, None, Smoothing::NoiseStd(sigma))
            .unwrap()
            .fit_info()
            .clone();
        assert!((fit.rms_residual / sigma - 1.0).abs() < 1e-8, "{fit:?}");
        // the unbiased estimate divides by n − df < n
        assert!(fit.residual_std > fit.rms_residual);
        assert!(!fit.at_search_bound);
    }
    // more smoothing for a larger stated noise
    let l = |s| {
        SmoothingSpline::fit(&t, &y, None, Smoothing::NoiseStd(s))
            .unwrap()
            .fit_info()
            .lambda
    };
    assert!(l(0.02) < l(0.05) && l(0.05) < l(0.1));
    // GCV's own noise estimate as σ smooths more than GCV (at GCV's λ the residual mean
    // square is below it: RSS/n < RSS/(n − df)), by less than a decade here
    let gcv = SmoothingSpline::fit(&t, &y, None, Smoothing::Gcv).unwrap();
    let ratio = l(gcv.fit_info().residual_std) / gcv.fit_info().lambda;
    println!("σ = GCV's residual std: λ / λ_gcv = {ratio:.3}");
    assert!((1.0..10.0).contains(&ratio), "{ratio}");
    // a σ above the straight line's residual takes the smoothest fit, and says so
    let far = SmoothingSpline::fit(&t, &y, None, Smoothing::NoiseStd(10.0)).unwrap();
    assert!(far.fit_info().at_search_bound);
    assert!(far.fit_info().dof < 2.5, "{:?}", far.fit_info());
}

#[test]
fn outside_the_data_the_spline_continues_as_a_straight_line() {
    let t: Vec<f64> = (0..20).map(|i| i as f64 * 0.1).collect();
    let y: Vec<f64> = t.iter().map(|v| v * v * v).collect();
    let s = SmoothingSpline::fit(&t, &y, None, Smoothing::Lambda(1e-3)).unwrap();
    let (v0, d0, dd0) = s.derivatives(0.0);
    assert_eq!(dd0, 0.0);
    let (v, d, dd) = s.derivatives(-0.5);
    assert!((v - (v0 - 0.5 * d0)).abs() < 1e-12 && d == d0 && dd == 0.0);
    let (v1, d1, _) = s.derivatives(1.9);
    let (v, d, dd) = s.derivatives(2.9);
    assert!((v - (v1 + d1)).abs() < 1e-12 && d == d1 && dd == 0.0);
    assert_eq!(s.value(2.9), v);
}

#[test]
fn bad_input_is_refused_with_the_reason() {
    let t = [0.0, 1.0, 2.0, 3.0, 4.0];
    let y = [0.0, 1.0, 0.0, 1.0, 0.0];
    let fit = |t: &[f64], y: &[f64], w: Option<&[f64]>, s| SmoothingSpline::fit(t, y, w, s);
    assert_eq!(
        fit(&t[..3], &y[..3], None, Smoothing::Gcv),
        Err(SmoothingError::TooFewPoints { got: 3 })
    );
    assert_eq!(
        fit(&[0.0, 1.0, 1.0, 2.0], &y[..4], None, Smoothing::Gcv),
        Err(SmoothingError::NotIncreasing { index: 2 })
    );
    assert_eq!(
        fit(&[0.0, 1.0, f64::NAN, 2.0], &y[..4], None, Smoothing::Gcv),
        Err(SmoothingError::NotIncreasing { index: 2 })
    );
    assert!(matches!(
        fit(&[0.0, 1.0, 1.0 + 1e-13, 2.0], &y[..4], None, Smoothing::Gcv),
        Err(SmoothingError::StepTooSmall { index: 2, .. })
    ));
    assert_eq!(
        fit(
            &t,
            &[0.0, 1.0, f64::INFINITY, 1.0, 0.0],
            None,
            Smoothing::Gcv
        ),
        Err(SmoothingError::NonFiniteValue {
            index: 2,
            value: f64::INFINITY
        })
    );
    assert!(matches!(
        fit(&t, &y[..4], None, Smoothing::Gcv),
        Err(SmoothingError::Length { what: "values", .. })
    ));
    assert_eq!(
        fit(&t, &y, Some(&[1.0, 1.0, 0.0, 1.0, 1.0]), Smoothing::Gcv),
        Err(SmoothingError::BadWeight {
            index: 2,
            value: 0.0
        })
    );
    for (s, name) in [
        (Smoothing::Lambda(0.0), "lambda"),
        (Smoothing::Lambda(f64::NAN), "lambda"),
        (Smoothing::NoiseStd(-1.0), "noise"),
    ] {
        match fit(&t, &y, None, s) {
            Err(SmoothingError::BadParameter { name: got, .. }) => assert_eq!(got, name),
            other => panic!("{s}: {other:?}"),
        }
    }
    // the reasons read as sentences
    let e = fit(&t[..3], &y[..3], None, Smoothing::Gcv).unwrap_err();
    assert_eq!(
        e.to_string(),
        "a smoothing spline needs at least 4 samples, got 3"
    );
}

#[test]
fn a_constant_column_is_its_own_fit_and_huge_values_do_not_overflow() {
    let t: Vec<f64> = (0..10).map(f64::from).collect();
    let s = SmoothingSpline::fit(&t, &[2.5; 10], None, Smoothing::Gcv).unwrap();
    assert!(s.fitted().iter().all(|&v| v == 2.5));
    assert!(s.at_knots().first.iter().all(|&v| v.abs() < 1e-12));
    let big: Vec<f64> = t.iter().map(|v| 1e300 * (v * 0.7).sin()).collect();
    let s = SmoothingSpline::fit(&t, &big, None, Smoothing::Gcv).unwrap();
    assert!(s.fitted().iter().all(|v| v.is_finite()));
    // far-apart times: λ scales with T³, the fit does not change
    let wide: Vec<f64> = t.iter().map(|v| v * 1e100).collect();
    let y: Vec<f64> = t
        .iter()
        .map(|v| (v * 0.7).sin() + 0.1 * (v * 5.0).cos())
        .collect();
    let (a, b) = (
        SmoothingSpline::fit(&t, &y, None, Smoothing::Gcv).unwrap(),
        SmoothingSpline::fit(&wide, &y, None, Smoothing::Gcv).unwrap(),
    );
    assert!(rel_err(a.fitted(), b.fitted()) < 1e-9);
    assert!((b.fit_info().lambda / (a.fit_info().lambda * 1e300) - 1.0).abs() < 1e-6);
}

/// A smooth joint-like motion: a sum of sines with exact derivatives.
struct Sines {
    terms: Vec<(f64, f64, f64)>, // amplitude, angular frequency, phase
}

impl Sines {
    fn joint() -> Sines {
        Sines {
            terms: vec![(0.4, 1.3, 0.2), (0.15, 3.1, 1.0), (0.05, 7.7, -0.4)],
        }
    }
    fn eval(&self, t: f64) -> (f64, f64, f64) {
        self.terms
            .iter()
            .fold((0.3, 0.0, 0.0), |(q, d, dd), &(a, w, p)| {
                let (s, c) = (w * t + p).sin_cos();
                (q + a * s, d + a * w * c, dd - a * w * w * s)
            })
    }
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    (s / n as f64).sqrt()
}

/// (RMS error / RMS signal) of f' and f'' over rows `range`.
fn recovery(sines: &Sines, t: &[f64], k: &AtKnots, range: std::ops::Range<usize>) -> (f64, f64) {
    let exact: Vec<(f64, f64, f64)> = t.iter().map(|&v| sines.eval(v)).collect();
    let r = |sel: &dyn Fn(usize) -> (f64, f64)| {
        rms(range.clone().map(|i| sel(i).0 - sel(i).1)) / rms(range.clone().map(|i| sel(i).1))
    };
    (
        r(&|i| (k.first[i], exact[i].1)),
        r(&|i| (k.second[i], exact[i].2)),
    )
}

#[test]
fn velocity_and_acceleration_are_recovered_from_noisy_positions_at_500_hz() {
    // 10 s at 500 Hz. Bounds: measured relative RMS errors (seed 3) times ~1.5.
    let sines = Sines::joint();
    let t: Vec<f64> = (0..5000).map(|i| i as f64 / 500.0).collect();
    let smoother = Smoother::new(&t, None).unwrap();
    // (σ, bound on dq overall, ddq interior, ddq overall)
    for (sigma, dq_tol, ddq_inner_tol, ddq_tol) in
        [(1e-4, 0.01, 0.05, 0.08), (1e-3, 0.03, 0.15, 0.25)]
    {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let noise = Normal::new(0.0, sigma).unwrap();
        let y: Vec<f64> = t
            .iter()
            .map(|&v| sines.eval(v).0 + noise.sample(&mut rng))
            .collect();
        let s = smoother.fit(&y, Smoothing::Gcv).unwrap();
        let k = s.at_knots();
        let (dq, ddq) = recovery(&sines, &t, &k, 0..t.len());
        // interior: half a second in from each end
        let (dq_in, ddq_in) = recovery(&sines, &t, &k, 250..t.len() - 250);
        let fit = s.fit_info();
        println!(
            "σ {sigma:e}: λ {:.3e}, dof {:.1}, residual std {:.3e}; rel. RMS error dq {dq:.4} (interior {dq_in:.4}), ddq {ddq:.4} (interior {ddq_in:.4})",
            fit.lambda, fit.dof, fit.residual_std
        );
        assert!((fit.residual_std / sigma - 1.0).abs() < 0.1, "{fit:?}");
        assert!(dq < dq_tol && dq_in < dq_tol, "σ {sigma}: dq {dq} {dq_in}");
        assert!(ddq_in < ddq_inner_tol, "σ {sigma}: ddq interior {ddq_in}");
        assert!(ddq < ddq_tol, "σ {sigma}: ddq {ddq}");
        // the interpolating spline's acceleration is useless at this noise
        let raw = crate::linalg::spline::CubicSpline::new(&t, &y).unwrap();
        let raw_ddq = rms(t.iter().map(|&v| raw.derivatives(v).2 - sines.eval(v).2))
            / rms(t.iter().map(|&v| sines.eval(v).2));
        assert!(raw_ddq > 1.0, "interpolated ddq error {raw_ddq}");
    }
}

#[test]
fn a_long_series_of_30000_rows_is_smoothed_by_gcv_with_a_sensible_lambda() {
    // 60 s at 500 Hz; the checks are on the result, never on the time taken.
    let sines = Sines::joint();
    let t: Vec<f64> = (0..30_000).map(|i| i as f64 / 500.0).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let noise = Normal::new(0.0, 1e-4).unwrap();
    let y: Vec<f64> = t
        .iter()
        .map(|&v| sines.eval(v).0 + noise.sample(&mut rng))
        .collect();
    let start = std::time::Instant::now();
    let s = SmoothingSpline::fit(&t, &y, None, Smoothing::Gcv).unwrap();
    let took = start.elapsed();
    let fit = s.fit_info();
    let (dq, ddq) = recovery(&sines, &t, &s.at_knots(), 250..t.len() - 250);
    println!(
        "30000 rows: {took:?}, {} evaluations, λ {:.3e}, dof {:.1}, residual std {:.3e}, dq {dq:.4}, ddq {ddq:.4}",
        fit.evaluations, fit.lambda, fit.dof, fit.residual_std
    );
    assert!(!fit.at_search_bound);
    assert!((fit.residual_std / 1e-4 - 1.0).abs() < 0.05, "{fit:?}");
    assert!(dq < 0.01 && ddq < 0.05, "dq {dq} ddq {ddq}");
}

#[test]
fn a_noisy_constant_of_30000_rows_hits_the_search_bound_with_at_least_two_degrees_of_freedom() {
    // GCV wants λ → ∞ (a straight line); the search stops where B's conditioning would spoil
    // the trace, and says so.
    let t: Vec<f64> = (0..30_000).map(|i| i as f64 / 500.0).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let noise = Normal::new(0.0, 1e-4).unwrap();
    let y: Vec<f64> = t.iter().map(|_| 0.7 + noise.sample(&mut rng)).collect();
    let s = SmoothingSpline::fit(&t, &y, None, Smoothing::Gcv).unwrap();
    let fit = s.fit_info();
    println!("noisy constant: {fit:?}");
    assert!(fit.at_search_bound, "{fit:?}");
    // the bound is a bandwidth of 0.76 s in 60 s: about 29 degrees of freedom (measured 28.9);
    // without the bound the trace came out at 1.8, below the straight line's 2
    assert!(fit.dof > 2.0 && fit.dof < 60.0, "{fit:?}");
    assert!((fit.residual_std / 1e-4 - 1.0).abs() < 0.02, "{fit:?}");
    // the fit's own noise is σ·sqrt(df/n) ≈ 3e-6
    assert!(s.fitted().iter().all(|v| (v - 0.7).abs() < 3e-5));
}
