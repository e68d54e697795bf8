//! Seeded tests of per-data-set noise (row groups): the grouped marginal likelihood, the
//! stratified fit, the weighting of wrong and right transferred rows in both models, the
//! per-sample noise of the sparse GP and the residual filter. Tolerances are stated at each
//! assertion.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::tests::{LATENT, WITH_JAC, assert_close, assert_predictions_close, rng};
use crate::gp::exact::log_marginal_likelihood_grouped;
use crate::gp::hyper::subsample_rows;
use crate::gp::*;
use crate::work::Work;

/// `rows` inputs uniform in [lo0, hi0] × [-2, 2] with outputs `f(x)` plus N(0, noise²).
fn rows_of(
    seed: u64,
    rows: usize,
    (lo0, hi0): (f64, f64),
    noise: f64,
    f: impl Fn(&[f64]) -> [f64; 3],
) -> (Vec<f64>, Vec<f64>) {
    let mut r = rng(seed);
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for _ in 0..rows {
        let row = [r.random_range(lo0..hi0), r.random_range(-2.0..2.0)];
        for v in f(&row) {
            let e: f64 = r.sample(StandardNormal);
            y.push(v + noise * e);
        }
        x.extend(row);
    }
    (x, y)
}

/// The arm's function: three smooth outputs of comparable variance (0.1 to 0.6 on
/// [-2, 2]²), so one noise variance in standardized units means about the same in each.
fn truth(x: &[f64]) -> [f64; 3] {
    [
        (1.3 * x[0]).sin() + 0.4 * x[1],
        (0.9 * x[1]).cos() + 0.3 * x[0] * x[1],
        0.5 * (x[0] + x[1]).sin(),
    ]
}

/// A wrong transfer: the arm's function seen through a 90° rotation of the inputs.
fn rotated(x: &[f64]) -> [f64; 3] {
    truth(&[-x[1], x[0]])
}

/// Concatenates two data sets.
fn concat(a: &(Vec<f64>, Vec<f64>), b: &(Vec<f64>, Vec<f64>)) -> (Vec<f64>, Vec<f64>) {
    (
        [a.0.clone(), b.0.clone()].concat(),
        [a.1.clone(), b.1.clone()].concat(),
    )
}

/// nMSE of a model's mean against `truth` on `x`.
fn held_out_nmse(model: &dyn Regressor, x: &[f64]) -> f64 {
    let p = model.predict(x, LATENT).unwrap();
    let t: Vec<f64> = x.chunks_exact(2).flat_map(truth).collect();
    nmse(&p.mean, &t, 3)
}

/// Lower Cholesky factor of a dense SPD matrix (textbook loop, independent of faer).
fn naive_cholesky(a: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let n = a.len();
    let mut l = vec![vec![0.0; n]; n];
    for i in 0..n {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i][k] * l[j][k]).sum();
            if i == j {
                l[i][i] = (a[i][i] - s).sqrt();
            } else {
                l[i][j] = (a[i][j] - s) / l[j][j];
            }
        }
    }
    l
}

/// A⁻¹ b by two triangular solves with the naive factor.
fn naive_solve(l: &[Vec<f64>], b: &[f64]) -> Vec<f64> {
    let n = l.len();
    let mut u = b.to_vec();
    for i in 0..n {
        let s: f64 = (0..i).map(|k| l[i][k] * u[k]).sum();
        u[i] = (u[i] - s) / l[i][i];
    }
    for i in (0..n).rev() {
        let s: f64 = (i + 1..n).map(|k| l[k][i] * u[k]).sum();
        u[i] = (u[i] - s) / l[i][i];
    }
    u
}

/// The grouped marginal likelihood and its gradient by brute force: K_y = K_f + diag(σ²_g(i))
/// formed densely, log p = Σ_j −½ y_jᵀK_y⁻¹y_j − (m/2) log|K_y| − (nm/2) log 2π, and
/// ∂/∂θ_p = ½ tr((AAᵀ − m K_y⁻¹) ∂K_y/∂θ_p) with K_y⁻¹ column by column.
fn brute_lml(
    k: &SeArdParams,
    noise: &NoiseGroups,
    z: &[f64],
    ys: &[f64],
    d: usize,
    m: usize,
) -> (f64, Vec<f64>) {
    let n = z.len() / d;
    let kf = |i: usize, j: usize| -> f64 {
        let s: f64 = (0..d)
            .map(|c| (z[i * d + c] - z[j * d + c]).powi(2) / k.length_scales[c].powi(2))
            .sum();
        k.signal_var * (-0.5 * s).exp()
    };
    let ky: Vec<Vec<f64>> = (0..n)
        .map(|i| {
            (0..n)
                .map(|j| kf(i, j) + if i == j { noise.row_noise(i) } else { 0.0 })
                .collect()
        })
        .collect();
    let l = naive_cholesky(&ky);
    let logdet: f64 = (0..n).map(|i| 2.0 * l[i][i].ln()).sum();
    let mut a = vec![vec![0.0; m]; n];
    let mut lml =
        -0.5 * (n * m) as f64 * (2.0 * std::f64::consts::PI).ln() - 0.5 * m as f64 * logdet;
    for j in 0..m {
        let yj: Vec<f64> = (0..n).map(|i| ys[i * m + j]).collect();
        let aj = naive_solve(&l, &yj);
        lml -= 0.5 * yj.iter().zip(&aj).map(|(p, q)| p * q).sum::<f64>();
        for i in 0..n {
            a[i][j] = aj[i];
        }
    }
    let kinv: Vec<Vec<f64>> = (0..n)
        .map(|c| {
            let e: Vec<f64> = (0..n).map(|i| f64::from(u8::from(i == c))).collect();
            naive_solve(&l, &e)
        })
        .collect();
    let w = |i: usize, j: usize| -> f64 {
        (0..m).map(|t| a[i][t] * a[j][t]).sum::<f64>() - m as f64 * kinv[i][j]
    };
    let g_count = noise.groups();
    let mut grad = vec![0.0; d + 1 + g_count];
    for i in 0..n {
        for j in 0..n {
            let (wij, kij) = (w(i, j), kf(i, j));
            for c in 0..d {
                let diff = z[i * d + c] - z[j * d + c];
                grad[c] += 0.5 * wij * kij * diff * diff / k.length_scales[c].powi(2);
            }
            grad[d] += 0.5 * wij * kij;
        }
        let g = noise.row_groups[i] as usize;
        grad[d + 1 + g] += 0.5 * noise.noise_vars[g] * w(i, i);
    }
    (lml, grad)
}

#[test]
fn the_grouped_marginal_likelihood_and_its_gradient_match_a_dense_brute_force_and_finite_differences()
 {
    let d = 3;
    let (n, m) = (45, 2);
    let mut r = rng(31);
    let z: Vec<f64> = (0..n * d).map(|_| r.random_range(-1.5..1.5)).collect();
    let ys: Vec<f64> = (0..n * m).map(|_| r.sample(StandardNormal)).collect();
    let k = SeArdParams {
        signal_var: 0.8,
        length_scales: vec![0.7, 1.2, 1.9],
        noise_var: 0.02,
    };
    // Three groups of 15, 20 and 10 rows, interleaved rather than in blocks.
    let row_groups: Vec<u32> = (0..n).map(|i| [0, 1, 1, 2, 0, 1][i % 6] as u32).collect();
    let noise = NoiseGroups {
        row_groups,
        noise_vars: vec![0.02, 0.4, 0.005],
    };
    let policy = JitterPolicy::default();
    let (lml, grad, jitter) =
        log_marginal_likelihood_grouped(&k, &noise, &z, &ys, d, m, &policy, true).unwrap();
    assert_eq!(jitter, 0.0, "well conditioned: no jitter");
    let (want_lml, want_grad) = brute_lml(&k, &noise, &z, &ys, d, m);
    // Relative 1e-10 against the dense computation; the gradient has D + 1 + G entries.
    assert_close(&[lml], &[want_lml], 1e-10, 1.0, "lml");
    assert_eq!(grad.len(), d + 1 + 3);
    assert_close(&grad, &want_grad, 1e-8, 1.0, "gradient vs brute force");
    // Central differences in θ = (ln ℓ, ln σ_f², ln σ²_0, ln σ²_1, ln σ²_2), h = 1e-5:
    // relative 1e-6 (truncation O(h²) ≈ 1e-10, rounding ≈ 1e-16/h ≈ 1e-11 of |log p|).
    let theta: Vec<f64> = k
        .to_log()
        .into_iter()
        .chain(noise.noise_vars[1..].iter().map(|v| v.ln()))
        .collect();
    let eval = |t: &[f64]| -> f64 {
        let kk = SeArdParams::from_log(&t[..d + 2]);
        let mut vars = vec![kk.noise_var];
        vars.extend(t[d + 2..].iter().map(|v| v.exp()));
        let nz = NoiseGroups {
            row_groups: noise.row_groups.clone(),
            noise_vars: vars,
        };
        log_marginal_likelihood_grouped(&kk, &nz, &z, &ys, d, m, &policy, false)
            .unwrap()
            .0
    };
    let h = 1e-5;
    for p in 0..theta.len() {
        let (mut tp, mut tm) = (theta.clone(), theta.clone());
        tp[p] += h;
        tm[p] -= h;
        let fd = (eval(&tp) - eval(&tm)) / (2.0 * h);
        assert!(
            (fd - grad[p]).abs() <= 1e-6 * grad[p].abs().max(1.0),
            "θ{p}: fd {fd} vs {}",
            grad[p]
        );
    }
    // One group is the ungrouped likelihood bit for bit.
    let one = NoiseGroups::single(n, k.noise_var);
    assert_eq!(
        log_marginal_likelihood_grouped(&k, &one, &z, &ys, d, m, &policy, true).unwrap(),
        crate::gp::exact::log_marginal_likelihood(&k, &z, &ys, d, m, &policy, true).unwrap()
    );
    // An exact GP with these groups reports the brute-force likelihood of the rows it
    // holds (standardized again by the model).
    let data = Dataset::new(&z, d, &ys, m).unwrap();
    let gp = ExactGpParams::new(k.clone())
        .fit_grouped(&data, &noise)
        .unwrap();
    let st = gp.to_state();
    let (want, _) = brute_lml(&k, &noise, &st.inputs_std, &st.outputs_std, d, m);
    assert_close(
        &[gp.log_marginal_likelihood()],
        &[want],
        1e-10,
        1.0,
        "exact GP lml",
    );
}

#[test]
fn with_unlimited_capacity_the_sparse_gp_with_per_row_noise_equals_the_exact_gp() {
    let own = rows_of(40, 60, (-2.0, 2.0), 0.02, truth);
    let other = rows_of(41, 90, (-2.0, 2.0), 0.3, rotated);
    let (x, y) = concat(&own, &other);
    let (xt, _) = rows_of(42, 30, (-2.0, 2.0), 0.0, truth);
    let data = Dataset::new(&x, 2, &y, 3).unwrap();
    // Length scales short enough that every one of the 150 rows is novel (γ > 1e-12 σ_f²),
    // so the sparse GP keeps them all.
    let kernel = SeArdParams {
        signal_var: 1.1,
        length_scales: vec![0.4, 0.5],
        noise_var: 0.001,
    };
    let noise = NoiseGroups::from_counts(&[60, 90], vec![0.001, 0.7]);
    let exact = ExactGpParams::new(kernel.clone())
        .fit_grouped(&data, &noise)
        .unwrap();
    let params = SogpParams {
        kernel: kernel.clone(),
        settings: SogpSettings::unlimited(),
    };
    let sparse = params
        .fit_grouped_with(&data, &noise, &Work::none())
        .unwrap();
    assert_eq!(sparse.len(), 150);
    let (a, b) = (
        exact.predict(&xt, WITH_JAC).unwrap(),
        sparse.predict(&xt, WITH_JAC).unwrap(),
    );
    // Relative 1e-8 on mean, latent variance and Jacobian.
    assert_predictions_close(&b, &a, 1e-8, 0.0);
    // The noise made a difference: with the own noise on every row the answer is another.
    let uniform = ExactGpParams::new(kernel).fit(&data).unwrap();
    let c = uniform.predict(&xt, WITH_JAC).unwrap();
    let gap = a
        .mean
        .iter()
        .zip(&c.mean)
        .fold(0.0_f64, |g, (p, q)| g.max((p - q).abs()));
    assert!(gap > 0.1, "per-row noise changes the mean by {gap}");
    // Both models keep the own noise as theirs.
    assert_eq!(exact.noise_var(), 0.001);
    assert_eq!(sparse.noise_var(), 0.001);
}

/// Own rows then transferred rows as one training set, in groups 0 and 1.
fn two_sets(
    own: &(Vec<f64>, Vec<f64>),
    other: &(Vec<f64>, Vec<f64>),
) -> (Vec<f64>, Vec<f64>, Vec<u32>) {
    let (x, y) = concat(own, other);
    let n_own = own.0.len() / 2;
    let groups = (0..x.len() / 2).map(|i| u32::from(i >= n_own)).collect();
    (x, y, groups)
}

fn fit_settings() -> HyperFitSettings {
    HyperFitSettings {
        restarts: 2,
        seed: 5,
        ..HyperFitSettings::default()
    }
}

#[test]
fn a_wrong_transfer_gets_a_large_fitted_noise_and_does_not_swamp_the_own_rows() {
    // As in the service: the transfer outnumbers the own rows (800 to 100) and the fit's
    // stratified subsample of 200 rows takes 100 of each; the models train on all 900.
    let own = rows_of(50, 100, (-2.0, 2.0), 0.01, truth);
    let wrong = rows_of(51, 800, (-2.0, 2.0), 0.01, rotated);
    let (x, y, groups) = two_sets(&own, &wrong);
    let data = Dataset::new(&x, 2, &y, 3).unwrap();
    let (xt, _) = rows_of(52, 200, (-1.8, 1.8), 0.0, truth);
    let settings = HyperFitSettings {
        max_rows: 200,
        ..fit_settings()
    };
    let grouped = fit_hyperparameters_grouped(
        &settings,
        &data,
        &groups,
        &[NoiseMode::Fitted, NoiseMode::Fitted],
        &Work::none(),
    )
    .unwrap();
    assert_eq!(grouped.rows_per_group, vec![100, 100]);
    let shared = fit_hyperparameters(&settings, &data).unwrap();
    let v = &grouped.group_noise_vars;
    assert_eq!(v[0], grouped.params.noise_var);
    // The wrong rows' noise is at least 100 times the own rows'.
    assert!(v[1] > 100.0 * v[0], "noise {v:?}");
    let noise = NoiseGroups {
        row_groups: groups.clone(),
        noise_vars: v.clone(),
    };
    // Exact GP: the held-out nMSE against the arm's function.
    let weighted = ExactGpParams::new(grouped.params.clone())
        .fit_grouped(&data, &noise)
        .unwrap();
    let one_noise = ExactGpParams::new(shared.params.clone())
        .fit(&data)
        .unwrap();
    let (e_w, e_s) = (
        held_out_nmse(&weighted, &xt),
        held_out_nmse(&one_noise, &xt),
    );
    // Weighted: accurate (nMSE < 0.01) and at least 20 times better than one shared noise.
    assert!(
        e_w < 0.01 && e_w * 20.0 < e_s,
        "exact: weighted {e_w:e}, shared {e_s:e}"
    );
    // The same fitted kernel with the wrong rows' noise forced to the own rows' is as bad.
    let forced = ExactGpParams::new(grouped.params.clone())
        .fit(&data)
        .unwrap();
    let e_f = held_out_nmse(&forced, &xt);
    assert!(
        e_w * 20.0 < e_f,
        "exact: weighted {e_w:e}, forced equal {e_f:e}"
    );
    // Sparse GP (100 basis vectors), rows streamed with their group's noise.
    let sogp = |kernel: &SeArdParams, noise: Option<&NoiseGroups>| {
        let params = SogpParams {
            kernel: kernel.clone(),
            settings: SogpSettings::with_capacity(100),
        };
        match noise {
            Some(n) => params.fit_grouped_with(&data, n, &Work::none()).unwrap(),
            None => params.fit(&data).unwrap(),
        }
    };
    let s_w = held_out_nmse(&sogp(&grouped.params, Some(&noise)), &xt);
    let s_s = held_out_nmse(&sogp(&shared.params, None), &xt);
    let s_f = held_out_nmse(&sogp(&grouped.params, None), &xt);
    eprintln!(
        "noise {v:?}; held-out nMSE exact: weighted {e_w:.2e}, shared fit {e_s:.2e}, forced \
         equal {e_f:.2e}; sparse: weighted {s_w:.2e}, shared fit {s_s:.2e}, forced equal \
         {s_f:.2e}"
    );
    assert!(
        s_w < 0.01 && s_w * 20.0 < s_s && s_w * 20.0 < s_f,
        "sparse: weighted {s_w:e}, shared {s_s:e}, forced equal {s_f:e}"
    );
}

#[test]
fn a_right_transfer_gets_a_small_noise_and_fills_in_where_the_own_rows_are_missing() {
    // Own rows cover x0 ∈ [-2, 0] only; the transfer (from the arm's function itself) all of
    // [-2, 2]; held out: x0 ∈ [0.5, 2], where only the transfer has rows.
    let own = rows_of(60, 80, (-2.0, 0.0), 0.01, truth);
    let right = rows_of(61, 320, (-2.0, 2.0), 0.01, truth);
    let (x, y, groups) = two_sets(&own, &right);
    let data = Dataset::new(&x, 2, &y, 3).unwrap();
    let (xt, _) = rows_of(62, 200, (0.5, 2.0), 0.0, truth);
    let fit = fit_hyperparameters_grouped(
        &fit_settings(),
        &data,
        &groups,
        &[NoiseMode::Fitted, NoiseMode::Fitted],
        &Work::none(),
    )
    .unwrap();
    let v = &fit.group_noise_vars;
    // Both data sets have the same noise (0.01 in raw units, about 1e-3 of the outputs'
    // variance once standardized): the fitted variances agree within a factor of 3 (the
    // transfer's is never below the own rows', see `hyper`), both below 0.01.
    assert!(
        v[0] <= v[1] && v[1] < 3.0 * v[0] && v[1] < 0.01,
        "noise {v:?}"
    );
    let noise = NoiseGroups {
        row_groups: groups,
        noise_vars: v.clone(),
    };
    let with_transfer = ExactGpParams::new(fit.params.clone())
        .fit_grouped(&data, &noise)
        .unwrap();
    let own_data = Dataset::new(&own.0, 2, &own.1, 3).unwrap();
    let own_fit = fit_hyperparameters(&fit_settings(), &own_data).unwrap();
    let own_only = ExactGpParams::new(own_fit.params).fit(&own_data).unwrap();
    let (e_t, e_o) = (
        held_out_nmse(&with_transfer, &xt),
        held_out_nmse(&own_only, &xt),
    );
    // The transfer makes the uncovered region accurate (nMSE < 0.01, 20 times better).
    assert!(
        e_t < 0.01 && e_t * 20.0 < e_o,
        "exact: {e_t:e} vs own only {e_o:e}"
    );
    let sparse = SogpParams {
        kernel: fit.params.clone(),
        settings: SogpSettings::with_capacity(100),
    }
    .fit_grouped_with(&data, &noise, &Work::none())
    .unwrap();
    let e_s = held_out_nmse(&sparse, &xt);
    eprintln!(
        "noise {v:?}; held-out nMSE where only the transfer has rows: exact {e_t:.2e}, \
         sparse {e_s:.2e}, own rows only {e_o:.2e}"
    );
    assert!(
        e_s < 0.01 && e_s * 20.0 < e_o,
        "sparse: {e_s:e} vs own only {e_o:e}"
    );
}

#[test]
fn the_fit_subsample_is_stratified_by_group_and_screening_refines_on_nested_stratified_rows() {
    // 100 own rows, 2 000 transferred, at most 500 rows: 100 + 400 (not 24 + 476).
    let own = rows_of(70, 100, (-2.0, 2.0), 0.01, truth);
    let other = rows_of(71, 2000, (-2.0, 2.0), 0.05, truth);
    let (x, y, groups) = two_sets(&own, &other);
    let data = Dataset::new(&x, 2, &y, 3).unwrap();
    let settings = HyperFitSettings {
        restarts: 2,
        max_iter: 20,
        max_rows: 500,
        screen_rows: 100,
        seed: 9,
        ..HyperFitSettings::default()
    };
    let modes = [NoiseMode::Fitted, NoiseMode::Fitted];
    let fit =
        fit_hyperparameters_grouped(&settings, &data, &groups, &modes, &Work::none()).unwrap();
    assert_eq!(fit.rows_per_group, vec![100, 400]);
    assert_eq!(fit.rows_per_group, stratified_shares(&[100, 2000], 500));
    assert_eq!(fit.rows_used, 500);
    // Screening on 100 rows (50 + 50), refinement on 200, 400 and 500.
    assert!(fit.restarts.iter().all(|r| r.rows == 100));
    let stages: Vec<usize> = fit.refinement.iter().map(|r| r.rows).collect();
    assert_eq!(stages, vec![200, 400, 500]);
    // The subsample: within each group a uniform sample drawn in group order, sorted.
    let idx = subsample_rows(&groups, 2, 500, &mut ChaCha8Rng::seed_from_u64(9));
    assert_eq!(idx.len(), 500);
    assert_eq!(idx.iter().filter(|&&i| i < 100).count(), 100);
    assert!(idx.windows(2).all(|w| w[0] < w[1]));
    // Same seed, same fit; one group is the plain uniform subsample of the plain fit.
    let again =
        fit_hyperparameters_grouped(&settings, &data, &groups, &modes, &Work::none()).unwrap();
    assert_eq!(again, fit);
    let one = subsample_rows(&vec![0; 2100], 1, 500, &mut ChaCha8Rng::seed_from_u64(9));
    let mut uniform =
        rand::seq::index::sample(&mut ChaCha8Rng::seed_from_u64(9), 2100, 500).into_vec();
    uniform.sort_unstable();
    assert_eq!(one, uniform);
}

#[test]
fn shared_and_given_group_noises_enter_the_fit_as_stated() {
    let own = rows_of(80, 60, (-2.0, 2.0), 0.02, truth);
    let other = rows_of(81, 60, (-2.0, 2.0), 0.02, truth);
    let (x, y, groups) = two_sets(&own, &other);
    let data = Dataset::new(&x, 2, &y, 3).unwrap();
    let settings = HyperFitSettings {
        restarts: 1,
        ..HyperFitSettings::default()
    };
    // Shared: the same optimum as one group (the rounding of the gradient's sums differs).
    let shared = fit_hyperparameters_grouped(
        &settings,
        &data,
        &groups,
        &[NoiseMode::Fitted, NoiseMode::Shared],
        &Work::none(),
    )
    .unwrap();
    let plain = fit_hyperparameters(&settings, &data).unwrap();
    let (a, b) = (shared.params.to_log(), plain.params.to_log());
    // θ within 1e-4 (absolute, in log units) and the likelihood within 1e-8 relative.
    assert_close(&a, &b, 1e-4, 1.0, "shared vs one group");
    assert_close(
        &[shared.log_marginal_likelihood],
        &[plain.log_marginal_likelihood],
        1e-8,
        1.0,
        "lml",
    );
    assert_eq!(shared.group_noise_vars, vec![shared.params.noise_var; 2]);
    // Given: the value is kept exactly, and the result is the grouped likelihood's optimum
    // (an exact GP frozen with it reports the fit's likelihood, relative 1e-9).
    let given = fit_hyperparameters_grouped(
        &settings,
        &data,
        &groups,
        &[NoiseMode::Fitted, NoiseMode::Given(0.25)],
        &Work::none(),
    )
    .unwrap();
    assert_eq!(given.group_noise_vars[1], 0.25);
    let noise = NoiseGroups {
        row_groups: groups.clone(),
        noise_vars: given.group_noise_vars.clone(),
    };
    let gp = ExactGpParams::new(given.params.clone())
        .fit_grouped(&data, &noise)
        .unwrap();
    assert_close(
        &[gp.log_marginal_likelihood()],
        &[given.log_marginal_likelihood],
        1e-9,
        0.0,
        "given lml",
    );
    // Bad modes and labels are refused by name.
    let field = |modes: &[NoiseMode], groups: &[u32]| {
        fit_hyperparameters_grouped(&settings, &data, groups, modes, &Work::none())
            .unwrap_err()
            .field()
    };
    let g = &groups[..];
    assert_eq!(
        field(&[NoiseMode::Shared, NoiseMode::Fitted], g),
        Some("noise_modes")
    );
    assert_eq!(
        field(&[NoiseMode::Given(0.1)], &[0; 120]),
        Some("noise_modes")
    );
    assert_eq!(
        field(&[NoiseMode::Fitted, NoiseMode::Given(-1.0)], g),
        Some("noise_modes")
    );
    assert_eq!(field(&[NoiseMode::Fitted], g), Some("row_groups"));
    assert_eq!(
        field(&[NoiseMode::Fitted, NoiseMode::Fitted], &g[1..]),
        Some("row_groups")
    );
    // A fitted group without rows, and group 0 without rows and no group sharing its noise.
    let three = [NoiseMode::Fitted, NoiseMode::Fitted, NoiseMode::Fitted];
    assert_eq!(field(&three, g), Some("noise_modes"));
    let all_one = vec![1u32; 120];
    assert_eq!(
        field(&[NoiseMode::Fitted, NoiseMode::Fitted], &all_one),
        Some("noise_modes")
    );
    // … but with group 1 sharing group 0's noise, the rows carry it.
    assert!(
        fit_hyperparameters_grouped(
            &settings,
            &data,
            &all_one,
            &[NoiseMode::Fitted, NoiseMode::Shared],
            &Work::none()
        )
        .is_ok()
    );
}

#[test]
fn a_sample_with_its_own_noise_moves_the_sparse_gp_as_the_csato_opper_update_says() {
    let own = rows_of(90, 40, (-2.0, 2.0), 0.02, truth);
    let data = Dataset::new(&own.0, 2, &own.1, 3).unwrap();
    let params = SogpParams {
        kernel: SeArdParams {
            signal_var: 1.0,
            length_scales: vec![1.0, 1.0],
            noise_var: 0.01,
        },
        settings: SogpSettings::with_capacity(100),
    };
    let base = params.fit(&data).unwrap();
    let (x, yv) = ([0.3, -0.7], [5.0, -3.0, 2.0]);
    // The kernel's noise: the plain update, bit for bit.
    let (mut a, mut b) = (base.clone(), base.clone());
    assert_eq!(a.update(&x, &yv).unwrap(), UpdateKind::Added);
    b.update_with_noise(&x, &yv, 0.01).unwrap();
    assert_eq!(a.to_state(), b.to_state());
    // A noisier sample moves the mean at x less, by the ratio the update states:
    // m' − m = σ_z² (y − m)/(σ² + σ_z²) at the sample's own input (a full update: with the
    // new BV, wᵀΣ̃w = σ_z²).
    let before = base.predict(&x, LATENT).unwrap();
    let var_z = before.variance[0] / base.scalers().1.scale[0].powi(2);
    for noise in [0.01, 1.0, 100.0] {
        let mut c = base.clone();
        c.update_with_noise(&x, &yv, noise).unwrap();
        let after = c.predict(&x, LATENT).unwrap();
        for j in 0..3 {
            let want = var_z / (noise + var_z) * (yv[j] - before.mean[j]);
            let got = after.mean[j] - before.mean[j];
            // Relative 1e-9 (the update is exact for the sample's own input).
            assert!(
                (got - want).abs() <= 1e-9 * want.abs().max(1e-6),
                "noise {noise}, output {j}: {got} vs {want}"
            );
        }
        // The model's own noise is untouched.
        assert_eq!(c.noise_var(), 0.01);
    }
    for bad in [0.0, -1.0, f64::NAN, f64::INFINITY, 1e5] {
        let mut c = base.clone();
        assert_eq!(
            c.update_with_noise(&x, &yv, bad).unwrap_err().field(),
            Some("noise_var")
        );
        assert_eq!(
            c.to_state(),
            base.to_state(),
            "a refused update changes nothing"
        );
    }
}

#[test]
fn an_exact_state_with_row_groups_rebuilds_bit_for_bit_and_bad_groups_are_refused() {
    let own = rows_of(100, 30, (-2.0, 2.0), 0.02, truth);
    let other = rows_of(101, 40, (-2.0, 2.0), 0.3, rotated);
    let (x, y, groups) = two_sets(&own, &other);
    let data = Dataset::new(&x, 2, &y, 3).unwrap();
    let kernel = SeArdParams {
        signal_var: 1.0,
        length_scales: vec![1.0, 1.2],
        noise_var: 0.004,
    };
    let noise = NoiseGroups {
        row_groups: groups.clone(),
        noise_vars: vec![0.004, 0.9],
    };
    let gp = ExactGpParams::new(kernel.clone())
        .fit_grouped(&data, &noise)
        .unwrap();
    let state = gp.to_state();
    assert_eq!(state.row_groups, groups);
    assert_eq!(state.group_noise_vars, vec![0.004, 0.9]);
    let (xt, _) = rows_of(102, 10, (-2.0, 2.0), 0.0, truth);
    let back = ExactGp::from_state(state.clone()).unwrap();
    assert_eq!(back.predict(&xt, WITH_JAC), gp.predict(&xt, WITH_JAC));
    assert_eq!(back.log_marginal_likelihood(), gp.log_marginal_likelihood());
    // One group writes no groups (the layout before them), and such a state rebuilds.
    let plain = ExactGpParams::new(kernel).fit(&data).unwrap();
    let st = plain.to_state();
    assert!(st.row_groups.is_empty() && st.group_noise_vars.is_empty());
    let again = ExactGp::from_state(st).unwrap();
    assert_eq!(again.predict(&xt, WITH_JAC), plain.predict(&xt, WITH_JAC));
    // Refused: labels for the wrong number of rows, one field without the other, a label
    // past the groups, group 0 not the kernel's noise, a non-positive noise.
    let broken = |f: &dyn Fn(&mut ExactState)| {
        let mut s = state.clone();
        f(&mut s);
        matches!(ExactGp::from_state(s), Err(GpError::InvalidState { .. }))
    };
    assert!(broken(&|s| {
        s.row_groups.pop();
    }));
    assert!(broken(&|s| s.group_noise_vars.clear()));
    assert!(broken(&|s| s.row_groups.clear()));
    assert!(broken(&|s| s.row_groups[3] = 2));
    assert!(broken(&|s| s.group_noise_vars[0] = 0.005));
    assert!(broken(&|s| s.group_noise_vars[1] = 0.0));
}

#[test]
fn the_residual_filter_drops_wrong_rows_and_keeps_right_ones() {
    let own = rows_of(110, 150, (-2.0, 2.0), 0.01, truth);
    let right = rows_of(111, 200, (-2.0, 2.0), 0.01, truth);
    let wrong = rows_of(112, 200, (-2.0, 2.0), 0.01, rotated);
    let (cx, cy) = concat(&right, &wrong);
    let own_data = Dataset::new(&own.0, 2, &own.1, 3).unwrap();
    let candidates = Dataset::new(&cx, 2, &cy, 3).unwrap();
    let settings = ResidualFilter {
        k: 4.0,
        fit: fit_settings(),
    };
    let out = residual_filter(&settings, &own_data, &candidates, &Work::none()).unwrap();
    assert_eq!(out.keep.len(), 400);
    assert_eq!(out.reference_rows, 150);
    let right_kept = out.keep[..200].iter().filter(|k| **k).count();
    let wrong_kept = out.keep[200..].iter().filter(|k| **k).count();
    assert_eq!(out.kept(), right_kept + wrong_kept);
    // At 4 standard deviations at least 98 % of the right rows are kept. A wrong row is
    // really wrong where the rotated map differs from the arm's by more than 0.1 (ten times
    // the noise) in some output; near the origin the rotation changes little, and such rows
    // are right in effect. Every really wrong row but at most 2 is dropped.
    assert!(right_kept >= 196, "right rows kept: {right_kept} of 200");
    let really_wrong: Vec<bool> = wrong
        .0
        .chunks_exact(2)
        .map(|x| {
            let (a, b) = (rotated(x), truth(x));
            (0..3).any(|j| (a[j] - b[j]).abs() > 0.1)
        })
        .collect();
    let missed = out.keep[200..]
        .iter()
        .zip(&really_wrong)
        .filter(|(k, w)| **k && **w)
        .count();
    let n_wrong = really_wrong.iter().filter(|w| **w).count();
    assert!(
        n_wrong > 150,
        "{n_wrong} of the 200 rotated rows are really wrong"
    );
    assert!(
        missed <= 2,
        "{missed} of {n_wrong} really wrong rows kept ({wrong_kept} wrong kept)"
    );
    eprintln!(
        "k = 4: {right_kept} of 200 right rows kept, {wrong_kept} of 200 wrong kept \
         ({n_wrong} really wrong, {missed} of them kept)"
    );
    // The reference is the own rows' model: the same hyperparameters as a fit on them alone.
    assert_eq!(
        out.reference,
        fit_hyperparameters(&fit_settings(), &own_data)
            .unwrap()
            .params
    );
    // A tighter cut drops more; k must be positive and finite.
    let tight = residual_filter(
        &ResidualFilter { k: 0.5, ..settings },
        &own_data,
        &candidates,
        &Work::none(),
    )
    .unwrap();
    assert!(tight.kept() < out.kept());
    for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let e = residual_filter(
            &ResidualFilter { k: bad, ..settings },
            &own_data,
            &candidates,
            &Work::none(),
        )
        .unwrap_err();
        assert_eq!(e.field(), Some("k"));
    }
}
