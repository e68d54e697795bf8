//! Tests of the alignment core. Tolerances are stated per test; data are seeded.

use std::cell::Cell;

use serde_json::Value;

use super::synthetic::{LatentLinear, LatentLinearSpec};
use super::*;
use crate::linalg::Moments;

pub(super) fn spec(
    rows: usize,
    ds: usize,
    dt: usize,
    r: usize,
    noise: f64,
    seed: u64,
) -> LatentLinearSpec {
    LatentLinearSpec {
        rows,
        source_cols: ds,
        target_cols: dt,
        latent_dim: r,
        noise_sd: noise,
        offset: 5.0,
        seed,
    }
}

pub(super) fn transfer_all(model: &AlignmentModel, source: &[f64]) -> Vec<f64> {
    let tr = model.transformer();
    let mut out = Vec::new();
    tr.transfer_source(&SliceSource::new(source, model.source.dim()), &mut |c| {
        out.extend_from_slice(c);
        Ok(())
    })
    .unwrap();
    out
}

pub(super) fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn moments(data: &[f64], d: usize) -> Moments {
    let mut m = Moments::new(d);
    m.push_chunk(data).unwrap();
    m
}

#[test]
fn a_noise_free_linear_relation_of_rank_j_is_recovered_exactly() {
    let g = LatentLinear::new(spec(500, 6, 5, 3, 0.0, 11));
    let (s, t) = g.generate();
    let model = fit_direct(&PairedSlices::new(&s, 6, &t, 5), &DirectParams::new(3)).unwrap();
    assert_eq!((model.source.rank, model.target.rank), (3, 3));
    // Tolerance 1e-9 absolute on data of magnitude ~10.
    let back_t = transfer_all(&model, &s);
    assert!(
        max_abs_diff(&back_t, &t) < 1e-9,
        "{}",
        max_abs_diff(&back_t, &t)
    );
    let tr = model.transformer();
    let back_s = tr.inverse_chunk(&t).unwrap();
    assert!(max_abs_diff(&back_s, &s) < 1e-9);
    assert!(model.train_mse.unwrap() < 1e-12);
    assert_eq!(model.inverse_kind, InverseKind::ReverseRegression);
}

#[test]
fn asking_for_j_above_the_rank_says_what_the_rank_is() {
    let g = LatentLinear::new(spec(300, 6, 5, 3, 0.0, 12));
    let (s, t) = g.generate();
    let err = fit_direct(&PairedSlices::new(&s, 6, &t, 5), &DirectParams::new(4)).unwrap_err();
    assert_eq!(
        err,
        AlignError::LatentDimAboveRank {
            field: "latent_dim",
            side: Side::Source,
            j: 4,
            rank: 3
        }
    );
    assert!(
        err.to_string()
            .contains("numerical rank of the source data (3)")
    );
}

#[test]
fn unequal_row_counts_for_direct_tell_the_user_to_resample() {
    let g = LatentLinear::new(spec(300, 4, 3, 2, 0.1, 13));
    let (s, t) = g.generate();
    let err = fit_direct(
        &PairedSlices::new(&s, 4, &t[..299 * 3], 3),
        &DirectParams::new(2),
    )
    .unwrap_err();
    assert!(matches!(
        err,
        AlignError::UnequalRowCounts {
            source: 300,
            target: 299
        }
    ));
    assert!(err.to_string().contains("resample"));
}

#[test]
fn too_few_rows_and_zero_j_are_rejected() {
    let s = [1.0, 2.0];
    let err = fit_direct(&PairedSlices::new(&s, 2, &s, 2), &DirectParams::new(1)).unwrap_err();
    assert!(matches!(err, AlignError::TooFewRows { .. }));
    let g = LatentLinear::new(spec(50, 3, 3, 2, 0.1, 14));
    let (s, t) = g.generate();
    let err = fit_direct(&PairedSlices::new(&s, 3, &t, 3), &DirectParams::new(0)).unwrap_err();
    assert_eq!(
        err,
        AlignError::LatentDimZero {
            field: "latent_dim"
        }
    );
}

#[test]
fn direct_train_mse_equals_the_mse_of_the_transferred_training_rows() {
    let g = LatentLinear::new(spec(2_000, 7, 5, 3, 0.3, 15));
    let (s, t) = g.generate();
    let model = fit_direct(&PairedSlices::new(&s, 7, &t, 5), &DirectParams::new(3)).unwrap();
    let pred = transfer_all(&model, &s);
    let p = &model.target;
    let mut sse = 0.0;
    for (a, b) in pred.chunks_exact(5).zip(t.chunks_exact(5)) {
        for c in 0..5 {
            sse += ((a[c] - b[c]) / p.scale[c]).powi(2);
        }
    }
    let direct = sse / (2_000.0 * 5.0);
    // Relative tolerance 1e-9 between the moment formula and the explicit pass.
    assert!((model.train_mse.unwrap() - direct).abs() < 1e-9 * direct);
}

#[test]
fn ridge_shrinks_the_map_and_keeps_everything_finite() {
    let g = LatentLinear::new(spec(400, 5, 4, 3, 0.2, 16));
    let (s, t) = g.generate();
    let data = PairedSlices::new(&s, 5, &t, 4);
    let plain = fit_direct(&data, &DirectParams::new(3)).unwrap();
    let ridged = fit_direct(
        &data,
        &DirectParams {
            ridge: 10.0,
            ..DirectParams::new(3)
        },
    )
    .unwrap();
    let norm = |m: &AlignmentModel| m.a.data.iter().map(|x| x * x).sum::<f64>();
    assert!(norm(&ridged) < norm(&plain));
    assert!(ridged.condition_source < plain.condition_source);
    assert!(ridged.a.is_finite() && ridged.train_mse.unwrap().is_finite());
}

/// Unpaired source and target with different row counts.
fn unpaired(seed: u64) -> (Vec<f64>, Vec<f64>) {
    let (s, _) = LatentLinear::new(spec(3_000, 6, 5, 4, 0.2, seed)).generate();
    let (_, t) = LatentLinear::new(spec(2_000, 6, 5, 4, 0.2, seed + 100)).generate();
    (s, t)
}

#[test]
fn rough_alignment_matches_the_target_mean_and_rank_j_covariance() {
    let (s, t) = unpaired(21);
    for policy in [SignPolicy::Skewness, SignPolicy::Positive] {
        let j = 3;
        let model = fit_rough(
            &SliceSource::new(&s, 6),
            &SliceSource::new(&t, 5),
            &RoughParams::new(j, policy),
        )
        .unwrap();
        let moved = moments(&transfer_all(&model, &s), 5);
        let latent = model.target.latent_chunk(&t, j).unwrap();
        let recon = moments(&model.target.reconstruct_chunk(&latent, j).unwrap(), 5);
        // Tolerance 1e-9 absolute (entries are O(1..100)).
        assert!(max_abs_diff(&moved.mean(), &model.target.mean) < 1e-9);
        let (a, b) = (moved.covariance(), recon.covariance());
        for i in 0..5 {
            for k in 0..5 {
                assert!((a[(i, k)] - b[(i, k)]).abs() < 1e-9, "{policy:?} ({i},{k})");
            }
        }
        assert_eq!(model.train_mse, None);
        assert_eq!(model.signs.len(), j);
        assert!(model.condition_source.is_finite() && model.condition_source >= 1.0);
    }
}

/// The PCAs of `model` with eigenvector `i` of `side` negated (another eigensolver's sign
/// convention).
pub(super) fn flipped_pcas(model: &AlignmentModel, side: Side, i: usize) -> (PcaModel, PcaModel) {
    let (mut ps, mut pt) = (model.source.clone(), model.target.clone());
    let p = if side == Side::Source {
        &mut ps
    } else {
        &mut pt
    };
    let d = p.dim();
    for r in 0..d {
        p.components.data[r * d + i] *= -1.0;
    }
    (ps, pt)
}

#[test]
fn flipping_the_sign_of_any_eigenvector_leaves_skewness_results_unchanged() {
    let (s, t) = unpaired(22);
    let (src, tgt) = (SliceSource::new(&s, 6), SliceSource::new(&t, 5));
    let params = RoughParams::new(4, SignPolicy::Skewness);
    let base = fit_rough(&src, &tgt, &params).unwrap();
    let reference = transfer_all(&base, &s);
    for side in [Side::Source, Side::Target] {
        for i in 0..4 {
            let (ps, pt) = flipped_pcas(&base, side, i);
            let flipped = fit_rough_with_pcas(ps, pt, &src, &tgt, &params).unwrap();
            assert_eq!(flipped.signs[i], -base.signs[i]);
            // Tolerance 1e-12 absolute.
            assert!(max_abs_diff(&transfer_all(&flipped, &s), &reference) < 1e-12);
        }
    }
}

#[test]
fn pairs_recover_the_correct_signs_from_five_pairs() {
    // Target = source with permuted, rescaled (some negated) columns plus an offset, so the
    // true correspondence is known: target latent i = ± source latent i.
    let (s, _) = LatentLinear::new(spec(1_000, 4, 1, 4, 0.0, 23)).generate();
    let (perm, scale) = ([2usize, 0, 3, 1], [2.0, -1.0, 0.5, -3.0]);
    let t: Vec<f64> = s
        .chunks_exact(4)
        .flat_map(|r| (0..4).map(move |c| scale[c] * r[perm[c]] + 10.0 * c as f64))
        .collect();
    let (src, tgt) = (SliceSource::new(&s, 4), SliceSource::new(&t, 4));
    let mut params = RoughParams::new(4, SignPolicy::Pairs);
    params.pairs = vec![(3, 3), (100, 100), (250, 250), (611, 611), (999, 999)];
    let model = fit_rough(&src, &tgt, &params).unwrap();
    // Ground truth: signs from all 1000 pairs.
    let ls = model.source.latent_chunk(&s, 4).unwrap();
    let lt = model.target.latent_chunk(&t, 4).unwrap();
    let truth: Vec<f64> = (0..4)
        .map(|i| {
            let dot: f64 = (0..1_000).map(|k| ls[k * 4 + i] * lt[k * 4 + i]).sum();
            dot.signum()
        })
        .collect();
    assert!(
        truth.contains(&-1.0),
        "the test needs a negative sign to mean anything"
    );
    assert_eq!(model.signs, truth);
    // With J = D and the right signs the transfer is exact (1e-9 absolute).
    assert!(max_abs_diff(&transfer_all(&model, &s), &t) < 1e-9);
    assert!(model.train_mse.unwrap() < 1e-18);
    let positive = fit_rough(&src, &tgt, &RoughParams::new(4, SignPolicy::Positive)).unwrap();
    assert!(max_abs_diff(&transfer_all(&positive, &s), &t) > 0.1);
}

#[test]
fn rough_inverse_transfer_maps_back_to_the_source_rank_j_reconstruction() {
    let (s, t) = unpaired(24);
    let model = fit_rough(
        &SliceSource::new(&s, 6),
        &SliceSource::new(&t, 5),
        &RoughParams::new(3, SignPolicy::Skewness),
    )
    .unwrap();
    let tr = model.transformer();
    let round = tr
        .inverse_chunk(&tr.transfer_chunk(&s[..600]).unwrap())
        .unwrap();
    let recon = model
        .source
        .reconstruct_chunk(&model.source.latent_chunk(&s[..600], 3).unwrap(), 3)
        .unwrap();
    assert!(max_abs_diff(&round, &recon) < 1e-9);
    assert_eq!(model.inverse_kind, InverseKind::DiagonalInverse);
}

#[test]
fn pairs_out_of_range_are_reported() {
    let (s, t) = unpaired(25);
    let mut params = RoughParams::new(2, SignPolicy::Pairs);
    params.pairs = vec![(0, 0), (5, 2_000)];
    let err = fit_rough(&SliceSource::new(&s, 6), &SliceSource::new(&t, 5), &params).unwrap_err();
    assert_eq!(
        err,
        AlignError::PairIndexOutOfRange {
            side: Side::Target,
            index: 2_000,
            rows: 2_000
        }
    );
}

#[test]
fn constant_columns_are_flagged_and_never_divided_by_zero() {
    let (mut s, t) = LatentLinear::new(spec(400, 5, 4, 3, 0.1, 26)).generate();
    for r in s.chunks_exact_mut(5) {
        r[2] = 1e8 + 0.1; // constant with a large value
    }
    let model = fit_direct(&PairedSlices::new(&s, 5, &t, 4), &DirectParams::new(3)).unwrap();
    assert_eq!(
        model.source.constant,
        vec![false, false, true, false, false]
    );
    assert_eq!(model.source.scale[2], 1.0);
    assert_eq!(model.source.rank, 4);
    let out = transfer_all(&model, &s);
    assert!(out.iter().all(|x| x.is_finite()));
    // An all-constant data set has rank 0 and asking for J = 1 says so.
    let flat = vec![3.0; 40];
    let err = fit_rough(
        &SliceSource::new(&flat, 4),
        &SliceSource::new(&t, 4),
        &RoughParams::new(1, SignPolicy::Positive),
    )
    .unwrap_err();
    assert!(err.to_string().contains("(0)"), "{err}");
}

#[test]
fn near_singular_latent_variances_are_floored_and_reported_never_nan() {
    // Column 1 equals column 0 up to 1e-3: a tiny (~1e-8 relative) eigenvalue that is above
    // the rank tolerance (1e-10) but below the floor (1e-6).
    let (mut s, t) = LatentLinear::new(spec(500, 4, 4, 3, 0.1, 27)).generate();
    let mut k = 0.0f64;
    for r in s.chunks_exact_mut(4) {
        k += 1.0;
        r[1] = r[0] + 1e-3 * (k * 0.37).sin();
    }
    let mut params = RoughParams::new(4, SignPolicy::Skewness);
    params.eigen_floor_rel = 1e-6;
    let model = fit_rough(&SliceSource::new(&s, 4), &SliceSource::new(&t, 4), &params).unwrap();
    assert_eq!(model.source.rank, 4);
    assert!(model.floored >= 1);
    assert!(model.condition_source.is_finite() && model.condition_source <= 1.0 / 1e-6 + 1.0);
    assert!(model.a.is_finite());
    assert!(transfer_all(&model, &s).iter().all(|x| x.is_finite()));
}

#[test]
fn model_from_parts_round_trips_and_rejects_inconsistent_parts() {
    let g = LatentLinear::new(spec(300, 5, 4, 3, 0.1, 28));
    let (s, t) = g.generate();
    let model = fit_direct(&PairedSlices::new(&s, 5, &t, 4), &DirectParams::new(3)).unwrap();
    assert_eq!(AlignmentModel::from_parts(model.clone()).unwrap(), model);
    let mut bad = model.clone();
    bad.a.data.pop();
    assert!(matches!(
        AlignmentModel::from_parts(bad),
        Err(AlignError::InvalidModel { .. })
    ));
    let mut bad = model.clone();
    bad.source.scale[0] = 0.0;
    assert!(matches!(
        AlignmentModel::from_parts(bad),
        Err(AlignError::InvalidModel { .. })
    ));
    let mut bad = model;
    bad.j = 5;
    assert!(AlignmentModel::from_parts(bad).is_err());
}

// ----- scikit-learn fixture -----

fn fixture() -> Value {
    serde_json::from_str(include_str!("fixtures/align_fixture.json")).unwrap()
}

fn vec_of(v: &Value, key: &str) -> Vec<f64> {
    v[key]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// Rank-J projector `V_J V_Jᵀ z` of standardized rows (sign-invariant).
fn project(p: &PcaModel, z: &[f64], j: usize) -> Vec<f64> {
    let d = p.dim();
    let mut out = Vec::new();
    for row in z.chunks_exact(d) {
        for r in 0..d {
            let mut acc = 0.0;
            for k in 0..j {
                let s: f64 = (0..d).map(|c| p.components.get(c, k) * row[c]).sum();
                acc += p.components.get(r, k) * s;
            }
            out.push(acc);
        }
    }
    out
}

#[test]
fn pca_matches_the_scikit_learn_fixture() {
    let fx = fixture();
    let (n, ds, dt, j) = (
        fx["n"].as_u64().unwrap() as usize,
        fx["ds"].as_u64().unwrap() as usize,
        fx["dt"].as_u64().unwrap() as usize,
        fx["j"].as_u64().unwrap() as usize,
    );
    let (src, tgt) = (vec_of(&fx, "source"), vec_of(&fx, "target"));
    for (side, data, d, key) in [(Side::Source, &src, ds, "s"), (Side::Target, &tgt, dt, "t")] {
        let p = PcaModel::fit(&SliceSource::new(data, d), &PcaParams::default(), side).unwrap();
        // Tolerance 1e-9 (absolute, all quantities O(1)).
        assert!(max_abs_diff(&p.mean, &vec_of(&fx, &format!("mean_{key}"))) < 1e-9);
        assert!(max_abs_diff(&p.scale, &vec_of(&fx, &format!("scale_{key}"))) < 1e-9);
        assert!(
            max_abs_diff(
                &p.eigenvalues,
                &vec_of(&fx, &format!("eigenvalues_{key}_all"))
            ) < 1e-9
        );
        let sk_ev: Vec<f64> = vec_of(&fx, &format!("explained_variance_{key}_ddof1"))
            .iter()
            .map(|v| v * (n as f64 - 1.0) / n as f64)
            .collect();
        assert!(max_abs_diff(&p.eigenvalues[..j], &sk_ev) < 1e-9);
        let ratio = vec_of(&fx, &format!("explained_variance_ratio_{key}"));
        assert!(max_abs_diff(&p.explained_variance_ratio[..j], &ratio) < 1e-9);
        let z: Vec<f64> = data
            .chunks_exact(d)
            .flat_map(|r| {
                (0..d)
                    .map(|c| (r[c] - p.mean[c]) / p.scale[c])
                    .collect::<Vec<_>>()
            })
            .collect();
        let recon = vec_of(&fx, &format!("reconstruction_{key}"));
        assert!(max_abs_diff(&project(&p, &z, j), &recon) < 1e-9);
    }
    let ps = PcaModel::fit(
        &SliceSource::new(&src, ds),
        &PcaParams::default(),
        Side::Source,
    )
    .unwrap();
    assert!(
        ps.constant[4],
        "StandardScaler's zero-variance column is flagged here too"
    );
}

#[test]
fn direct_fit_matches_scikit_learn_linear_regression_on_latents() {
    let fx = fixture();
    let (ds, dt, j) = (
        fx["ds"].as_u64().unwrap() as usize,
        fx["dt"].as_u64().unwrap() as usize,
        fx["j"].as_u64().unwrap() as usize,
    );
    let (src, tgt) = (vec_of(&fx, "source"), vec_of(&fx, "target"));
    let model = fit_direct(
        &PairedSlices::new(&src, ds, &tgt, dt),
        &DirectParams::new(j),
    )
    .unwrap();
    // Transferred rows are sign-invariant: tolerance 1e-9 absolute (data O(10)).
    let e = max_abs_diff(&transfer_all(&model, &src), &vec_of(&fx, "transferred"));
    assert!(e < 1e-9, "{e}");
    // A after aligning eigenvector signs with sklearn's components: S_t A_sk S_s.
    let sign = |p: &PcaModel, comps: &[f64], d: usize, k: usize| {
        let dot: f64 = (0..d)
            .map(|r| p.components.get(r, k) * comps[k * d + r])
            .sum();
        dot.signum()
    };
    let (cs, ct) = (vec_of(&fx, "components_s"), vec_of(&fx, "components_t"));
    let a_sk = vec_of(&fx, "a");
    for r in 0..j {
        for c in 0..j {
            let expect =
                sign(&model.target, &ct, dt, r) * a_sk[r * j + c] * sign(&model.source, &cs, ds, c);
            assert!((model.a.get(r, c) - expect).abs() < 1e-9, "A[{r},{c}]");
        }
    }
}

// ----- sweep -----

#[test]
fn a_sweep_on_rank_r_data_plus_noise_suggests_r() {
    for (noise, holdout) in [
        (0.05, Holdout::LastFraction(0.2)),
        (0.05, Holdout::KFold(4)),
        (0.5, Holdout::LastFraction(0.2)),
    ] {
        let g = LatentLinear::new(spec(4_000, 10, 8, 4, noise, 31));
        let (s, t) = g.generate();
        let data = PairedSlices::new(&s, 10, &t, 8);
        let params = SweepParams {
            holdout,
            j_max: Some(8),
            ..SweepParams::default()
        };
        let res = sweep_direct(&data, &params).unwrap();
        assert_eq!(res.points.len(), 8);
        assert_eq!(res.auto_j, 4, "{holdout:?}: {:?}", res.points);
        assert!(res.points[2].mse > 2.0 * res.points[3].mse);
        assert!(res.baseline_mse > 0.9);
    }
}

// ----- streaming -----

#[test]
fn the_fit_consumes_an_iterator_of_chunks_and_never_holds_all_rows() {
    // Memory is flat in N by construction: the sources below regenerate 1000-row chunks on
    // every pass and nothing keeps them; the core holds one chunk plus O(D²) moments, and the
    // transfer maps each input chunk to one output chunk (never N × J). The test counts rows
    // per chunk to show the API is chunk-driven, and streams the output into a running MSE.
    let n = 100_000;
    let g = LatentLinear::new(spec(n, 8, 6, 3, 0.05, 41));
    let largest = Cell::new(0usize);
    let passes = Cell::new(0usize);
    let paired = FnPairedSource {
        cols: (8, 6),
        make: || {
            passes.set(passes.get() + 1);
            g.chunks(1_000)
                .inspect(|(a, _)| largest.set(largest.get().max(a.len() / 8)))
        },
    };
    let model = fit_direct(&paired, &DirectParams::new(3)).unwrap();
    assert_eq!(model.source.n_rows, n as u64);
    assert_eq!(passes.get(), 1, "direct fit is a single pass");
    assert_eq!(largest.get(), 1_000);

    let src = FnSource {
        cols: 8,
        make: || g.chunks(1_000).map(|(a, _)| a),
    };
    let tgt = FnSource {
        cols: 6,
        make: || g.chunks(1_000).map(|(_, b)| b),
    };
    let rough = fit_rough(&src, &tgt, &RoughParams::new(3, SignPolicy::Skewness)).unwrap();
    assert_eq!(rough.target.n_rows, n as u64);

    let tr = model.transformer();
    let (mut sse, mut rows) = (0.0, 0usize);
    let mut targets = g.chunks(1_000).map(|(_, b)| b);
    tr.transfer_source(&src, &mut |out| {
        let truth = targets.next().unwrap();
        for (k, (a, b)) in out.iter().zip(&truth).enumerate() {
            sse += ((a - b) / model.target.scale[k % 6]).powi(2);
        }
        rows += out.len() / 6;
        Ok(())
    })
    .unwrap();
    assert_eq!(rows, n);
    let mse = sse / (n * 6) as f64;
    assert!((mse - model.train_mse.unwrap()).abs() < 1e-9);
}

// ----- resampling -----

fn cubic(t: f64, c: usize) -> f64 {
    match c {
        0 => 1.0 - 2.0 * t + 0.5 * t * t - 0.25 * t * t * t,
        _ => 3.0 + t * t * t,
    }
}

#[test]
fn resampling_reproduces_cubic_polynomials_exactly() {
    // Non-uniform times; columns: value, time, value.
    let times: Vec<f64> = (0..40)
        .map(|i| i as f64 * 0.1 + 0.03 * ((i * 7 % 5) as f64))
        .collect();
    let data: Vec<f64> = times
        .iter()
        .flat_map(|&t| [cubic(t, 0), t, cubic(t, 1)])
        .collect();
    let grid: Vec<f64> = (0..97).map(|k| 0.02 + k as f64 * 0.04).collect();
    let out = resample(&data, 3, 1, &Grid::Times(grid.clone())).unwrap();
    assert_eq!(out.clipped, 0);
    for (k, row) in out.data.chunks_exact(3).enumerate() {
        assert_eq!(row[1], grid[k]);
        // Tolerance 1e-9 absolute (values up to ~70).
        assert!((row[0] - cubic(grid[k], 0)).abs() < 1e-9);
        assert!((row[2] - cubic(grid[k], 1)).abs() < 1e-9);
    }
    // Four points are enough for a cubic.
    let four: Vec<f64> = [0.0, 0.3, 1.1, 2.0]
        .iter()
        .flat_map(|&t| [t, cubic(t, 0)])
        .collect();
    let out = resample(&four, 2, 0, &Grid::Rate(10.0)).unwrap();
    assert_eq!(out.rows, 21);
    for row in out.data.chunks_exact(2) {
        assert!((row[1] - cubic(row[0], 0)).abs() < 1e-9);
    }
}

#[test]
fn a_smooth_signal_resampled_from_480_hz_to_500_hz_is_off_by_less_than_1e_minus_6() {
    let f = |t: f64| (2.0 * std::f64::consts::PI * 1.3 * t).sin() + 0.5 * (5.1 * t).cos();
    let data: Vec<f64> = (0..=960)
        .flat_map(|i| {
            let t = i as f64 / 480.0;
            [t, f(t)]
        })
        .collect();
    let out = resample(&data, 2, 0, &Grid::Rate(500.0)).unwrap();
    assert_eq!(out.rows, 1001);
    let err = out
        .data
        .chunks_exact(2)
        .map(|r| (r[1] - f(r[0])).abs())
        .fold(0.0, f64::max);
    assert!(err < 1e-6, "{err}");
}

#[test]
fn resampling_rejects_bad_time_columns_non_increasing_time_and_too_few_points() {
    let ok: Vec<f64> = (0..10).flat_map(|i| [i as f64, 1.0]).collect();
    assert_eq!(
        resample(&ok, 2, 2, &Grid::Rate(1.0)).unwrap_err(),
        AlignError::BadTimeColumn { index: 2, cols: 2 }
    );
    let mut bad = ok.clone();
    bad[6] = bad[4];
    assert_eq!(
        resample(&bad, 2, 0, &Grid::Rate(1.0)).unwrap_err(),
        AlignError::NonIncreasingTime { row: 3 }
    );
    assert_eq!(
        resample(&ok[..6], 2, 0, &Grid::Rate(1.0)).unwrap_err(),
        AlignError::TooFewPoints { needed: 4, got: 3 }
    );
    assert!(matches!(
        resample(&ok, 2, 0, &Grid::Times(vec![20.0, 30.0])).unwrap_err(),
        AlignError::EmptyGrid { .. }
    ));
}

/// Found by an audit: at t = 1e9 s floats are about 1.2e-7 s apart, so a 1e8 Hz grid
/// (steps of 1e-8 s) rounded to repeated times and stored a time column that did not increase.
#[test]
fn a_rate_finer_than_the_times_resolution_is_refused_naming_rate_hz() {
    let late: Vec<f64> = (0..30)
        .flat_map(|i| [1e9 + i as f64 * 0.01, (i as f64).sin()])
        .collect();
    for r in [1e8, 1e7] {
        match resample(&late, 2, 0, &Grid::Rate(r)).unwrap_err() {
            AlignError::InvalidParameter { name, reason } => {
                assert_eq!(name, "rate_hz");
                assert!(reason.contains("below the resolution"), "{reason}");
            }
            other => panic!("{r}: {other:?}"),
        }
        match rate_grid(1e9, 1e9 + 0.29, r, 2, 1 << 30).unwrap_err() {
            AlignError::InvalidParameter { name, .. } => assert_eq!(name, "rate_hz"),
            other => panic!("{r}: {other:?}"),
        }
    }
    // A rate the times can hold still resamples, to a strictly increasing grid.
    let out = resample(&late, 2, 0, &Grid::Rate(1000.0)).unwrap();
    let t: Vec<f64> = out.data.chunks_exact(2).map(|row| row[0]).collect();
    assert!(t.len() > 200 && t.windows(2).all(|w| w[1] > w[0]));
}

#[test]
fn resampling_clips_the_grid_to_the_data_range() {
    let data: Vec<f64> = (0..10).flat_map(|i| [i as f64, 2.0 * i as f64]).collect();
    let out = resample(&data, 2, 0, &Grid::Times(vec![-1.0, 0.0, 4.5, 9.0, 9.5])).unwrap();
    assert_eq!(out.clipped, 2);
    assert_eq!(out.rows, 3);
    assert!((out.data[3] - 9.0).abs() < 1e-12);
    // The kept grid spans [0, 9]: no input row lies outside it.
    assert_eq!((out.rows_before, out.rows_after), (0, 0));
}

#[test]
fn resampling_counts_the_input_rows_outside_the_output_span_at_each_end() {
    let data: Vec<f64> = (0..10).flat_map(|i| [i as f64, 2.0 * i as f64]).collect();
    let inner = resample(&data, 2, 0, &Grid::Times(vec![2.5, 3.0, 6.0])).unwrap();
    // Rows at t = 0, 1, 2 precede 2.5; rows at t = 7, 8, 9 follow 6.
    assert_eq!((inner.rows_before, inner.rows_after), (3, 3));
    // 3 Hz from t = 0 ends at 9 exactly (27 periods): nothing lost. At 0.4 Hz the last grid
    // time is 7.5, so the rows at t = 8 and 9 are lost.
    let exact = resample(&data, 2, 0, &Grid::Rate(3.0)).unwrap();
    assert_eq!(
        (exact.rows, exact.rows_before, exact.rows_after),
        (28, 0, 0)
    );
    let short = resample(&data, 2, 0, &Grid::Rate(0.4)).unwrap();
    assert_eq!((short.rows, short.rows_before, short.rows_after), (4, 0, 2));
}

#[test]
fn a_rate_grid_lies_on_start_plus_k_over_rate_up_to_the_end_and_refuses_oversized_grids() {
    let g = rate_grid(0.25, 1.0, 4.0, 3, 1000).unwrap();
    assert_eq!(g, [0.25, 0.5, 0.75, 1.0]);
    let g = rate_grid(0.1, 0.35, 10.0, 3, 1000).unwrap();
    assert_eq!(g.len(), 3);
    assert!(
        rate_grid(2.0, 1.0, 10.0, 3, 1000).unwrap().is_empty(),
        "no overlap"
    );
    assert!(matches!(
        rate_grid(0.0, 1.0, 1e12, 3, 1000).unwrap_err(),
        AlignError::GridTooLarge {
            field: "rate_hz",
            ..
        }
    ));
    assert!(matches!(
        rate_grid(0.0, 1.0, 0.0, 3, 1000).unwrap_err(),
        AlignError::InvalidParameter {
            name: "rate_hz",
            ..
        }
    ));
    assert_eq!(rows_outside(&[0.0, 1.0, 2.0, 3.0], 1.0, 2.0), (1, 1));
}

#[test]
fn the_median_time_step_ignores_a_single_dropout() {
    let mut t: Vec<f64> = (0..9).map(|i| i as f64 / 480.0).collect();
    t.push(1.0); // one long gap
    assert!((median_step(&t).unwrap() - 1.0 / 480.0).abs() < 1e-15);
    assert_eq!(median_step(&[1.0]), None);
    assert!(matches!(
        time_span(&[0.0, 1.0, 1.0, 2.0]).unwrap_err(),
        AlignError::NonIncreasingTime { row: 2 }
    ));
}

#[test]
fn a_sweep_over_a_streamed_source_counts_rows_itself_and_matches_the_in_memory_sweep() {
    let g = LatentLinear::new(spec(2_000, 6, 5, 3, 0.2, 51));
    let (s, t) = g.generate();
    let params = SweepParams {
        j_max: Some(5),
        ..SweepParams::default()
    };
    let in_memory = sweep_direct(&PairedSlices::new(&s, 6, &t, 5), &params).unwrap();
    let streamed = FnPairedSource {
        cols: (6, 5),
        make: || g.chunks(333),
    };
    let res = sweep_direct(&streamed, &params).unwrap();
    assert_eq!(res.n_rows, 2_000);
    assert_eq!(res.auto_j, in_memory.auto_j);
    for (a, b) in res.points.iter().zip(&in_memory.points) {
        assert!((a.mse - b.mse).abs() < 1e-12 * b.mse.max(1e-3));
    }
}

#[test]
fn streamed_pairs_with_mismatched_chunks_are_rejected() {
    let src = FnPairedSource {
        cols: (2, 2),
        make: || std::iter::once((vec![1.0, 2.0, 3.0, 4.0], vec![1.0, 2.0])),
    };
    let err = fit_direct(&src, &DirectParams::new(1)).unwrap_err();
    assert!(
        err.to_string().contains("2 source rows but 1 target rows"),
        "{err}"
    );
}

#[test]
fn a_sweep_reports_its_progress_and_stops_when_cancelled() {
    let g = LatentLinear::new(spec(2_000, 6, 5, 3, 0.2, 52));
    let (s, t) = g.generate();
    let data = PairedSlices::new(&s, 6, &t, 5);
    let params = SweepParams {
        j_max: Some(5),
        ..SweepParams::default()
    };
    let work = crate::work::Work::tracked();
    let watched = sweep_direct_with(&data, &params, &work).unwrap();
    let last = work.latest().expect("the sweep reports");
    assert!(last.fraction > 0.6 && last.fraction <= 1.0, "{last:?}");
    assert!(last.message.contains("J = 5 of 5"), "{last:?}");
    // Reporting changes nothing.
    assert_eq!(watched.points, sweep_direct(&data, &params).unwrap().points);

    // Cancelled while its data pass reads the second chunk.
    let work = crate::work::Work::tracked();
    let chunks = Cell::new(0);
    let streamed = FnPairedSource {
        cols: (6, 5),
        make: || {
            chunks.set(chunks.get() + 1);
            if chunks.get() == 2 {
                work.cancel();
            }
            g.chunks(500)
        },
    };
    let cancelled = crate::work::Work::tracked();
    cancelled.cancel();
    assert_eq!(
        sweep_direct_with(&data, &params, &cancelled).unwrap_err(),
        AlignError::Cancelled
    );
    // The streamed source is opened once to count rows, then once for the data pass.
    assert_eq!(
        sweep_direct_with(&streamed, &params, &work).unwrap_err(),
        AlignError::Cancelled
    );
}
