//! Tests of Local Procrustes Analysis against independent references: the direct fit (K = 1),
//! a known piecewise-linear map, linear data (no over-fitting), two planar arms, and a
//! scikit-learn re-implementation (`scripts/lpa_fixture.py`, fixture `lpa_fixture.json`).

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde_json::Value;

use super::data::{PairedSlices, SliceSource};
use super::direct::{DirectParams, fit_direct};
use super::lpa::{Clusters, LpaParams, fit_lpa};
use super::model::{AlignmentModel, Method};
use super::synthetic::{LatentLinear, LatentLinearSpec, planar_arm_pair};
use crate::work::Work;

fn params(clusters: Clusters, j: usize) -> LpaParams {
    LpaParams::new(clusters, j)
}

fn transfer(model: &AlignmentModel, rows: &[f64]) -> Vec<f64> {
    model.transformer().transfer_chunk(rows).unwrap()
}

fn inverse(model: &AlignmentModel, rows: &[f64]) -> Vec<f64> {
    model.transformer().inverse_chunk(rows).unwrap()
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn latent_linear(n: usize, noise: f64, seed: u64) -> (Vec<f64>, Vec<f64>, usize, usize) {
    let spec = LatentLinearSpec {
        rows: n,
        source_cols: 5,
        target_cols: 4,
        latent_dim: 3,
        noise_sd: noise,
        offset: 2.0,
        seed,
    };
    let (s, t) = LatentLinear::new(spec).generate();
    (s, t, 5, 4)
}

#[test]
fn one_cluster_is_the_direct_fit() {
    for (j, ridge) in [(3, 0.0), (2, 0.1), (4, 0.0)] {
        let (s, t, ds, dt) = latent_linear(700, 0.05, 11 + j as u64);
        let data = PairedSlices::new(&s, ds, &t, dt);
        let mut p = params(Clusters::Fixed(1), j);
        p.ridge = ridge;
        let lpa = fit_lpa(&data, &p, &Work::none()).unwrap();
        let direct = fit_direct(
            &data,
            &DirectParams {
                j,
                ridge,
                ..DirectParams::new(j)
            },
        )
        .unwrap();
        assert_eq!(lpa.method, Method::Lpa);
        let local = lpa.local.as_ref().unwrap();
        assert_eq!(local.report.cluster_rows, vec![700]);
        let scale = s.iter().chain(&t).map(|v| v.abs()).fold(0.0, f64::max);
        let (fl, fd) = (transfer(&lpa, &s), transfer(&direct, &s));
        assert!(max_abs_diff(&fl, &fd) <= 1e-12 * scale, "forward, J = {j}");
        let (il, id) = (inverse(&lpa, &t), inverse(&direct, &t));
        assert!(max_abs_diff(&il, &id) <= 1e-12 * scale, "inverse, J = {j}");
        let (ml, md) = (lpa.train_mse.unwrap(), direct.train_mse.unwrap());
        assert!((ml - md).abs() <= 1e-12 * md.max(1e-300), "{ml} vs {md}");
    }
}

/// Three pieces, each its own affine map, source blobs far apart.
type Pieces = (Vec<f64>, Vec<f64>, Vec<[[f64; 3]; 3]>, Vec<[f64; 3]>);

fn piecewise(n_per: usize, seed: u64) -> Pieces {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let centres = [[0.0, 0.0, 0.0], [12.0, 0.0, 3.0], [0.0, 12.0, -3.0]];
    let mut maps = Vec::new();
    let mut offsets = Vec::new();
    for _ in 0..3 {
        let mut a = [[0.0; 3]; 3];
        for row in a.iter_mut() {
            for v in row.iter_mut() {
                *v = rng.sample::<f64, _>(StandardNormal);
            }
        }
        maps.push(a);
        offsets.push([0.0; 3].map(|_: f64| 5.0 * rng.sample::<f64, _>(StandardNormal)));
    }
    let (mut s, mut t) = (Vec::new(), Vec::new());
    for _ in 0..n_per {
        for (k, c) in centres.iter().enumerate() {
            let x: Vec<f64> = c
                .iter()
                .map(|m| m + rng.sample::<f64, _>(StandardNormal))
                .collect();
            for i in 0..3 {
                let y: f64 = (0..3).map(|j| maps[k][i][j] * x[j]).sum::<f64>() + offsets[k][i];
                t.push(y + 1e-3 * rng.sample::<f64, _>(StandardNormal));
            }
            s.extend_from_slice(&x);
        }
    }
    (s, t, maps, offsets)
}

#[test]
fn recovers_each_piece_of_a_piecewise_linear_map() {
    let (s, t, maps, offsets) = piecewise(400, 5);
    let data = PairedSlices::new(&s, 3, &t, 3);
    let model = fit_lpa(&data, &params(Clusters::Fixed(3), 3), &Work::none()).unwrap();
    let local = model.local.as_ref().unwrap();
    assert_eq!(local.report.cluster_rows, vec![400, 400, 400]);
    // Each local map, evaluated at its piece's centre and along the unit directions, is the
    // piece's affine map (the local fits see only their own piece).
    let centres = [[0.0, 0.0, 0.0], [12.0, 0.0, 3.0], [0.0, 12.0, -3.0]];
    for (k, c) in centres.iter().enumerate() {
        let mut probe = c.to_vec();
        for e in 0..3 {
            let mut p = c.to_vec();
            p[e] += 0.5;
            probe.extend(p);
        }
        let (a, b) = (maps[k], offsets[k]);
        let truth: Vec<f64> = probe
            .chunks_exact(3)
            .flat_map(|x| (0..3).map(move |i| (0..3).map(|j| a[i][j] * x[j]).sum::<f64>() + b[i]))
            .collect();
        let got = transfer(&model, &probe);
        let err = max_abs_diff(&got, &truth);
        assert!(err < 1e-3, "piece {k}: max error {err}");
    }
    // The direct fit cannot: its held-out error is orders of magnitude above LPA's.
    let r = &local.report;
    let (h, hd) = (r.holdout_mse.unwrap(), r.holdout_direct_mse.unwrap());
    assert!(h < 1e-3 * hd, "held-out lpa {h} vs direct {hd}");
    let train = model.train_mse.unwrap();
    assert!(train < 1e-6, "train {train}");
}

#[test]
fn auto_chooses_three_pieces_and_linear_data_do_not_overfit() {
    let (s, t, _, _) = piecewise(300, 9);
    let data = PairedSlices::new(&s, 3, &t, 3);
    let model = fit_lpa(&data, &params(Clusters::Auto { max: 6 }, 3), &Work::none()).unwrap();
    let local = model.local.as_ref().unwrap();
    let r = &local.report;
    assert!(r.clusters_auto);
    assert_eq!(local.locals.len(), 3, "candidates {:?}", r.candidates);
    assert_eq!(r.candidates.len(), 6);

    // Linear data with noise: with K = auto the held-out error stays within 5 % of direct's.
    // A forced K > 1 may cost more (each local PCA sees a slice of the data): printed, the
    // closing note quotes it.
    for seed in [1u64, 2, 3] {
        let (s, t, ds, dt) = latent_linear(6000, 0.1, seed);
        let data = PairedSlices::new(&s, ds, &t, dt);
        for clusters in [
            Clusters::Auto { max: 8 },
            Clusters::Fixed(2),
            Clusters::Fixed(4),
        ] {
            let model = fit_lpa(&data, &params(clusters, 3), &Work::none()).unwrap();
            let local = model.local.as_ref().unwrap();
            let (r, k) = (&local.report, local.locals.len());
            let (h, hd) = (r.holdout_mse.unwrap(), r.holdout_direct_mse.unwrap());
            eprintln!(
                "linear seed {seed} {clusters:?}: K = {k}, held-out lpa/direct = {:.3}",
                h / hd
            );
            if let Clusters::Auto { .. } = clusters {
                assert!(
                    h <= 1.05 * hd,
                    "seed {seed}: held-out lpa {h} vs direct {hd} (K = {k})"
                );
            }
        }
    }
}

#[test]
fn planar_arms_with_different_links_beat_the_linear_map() {
    // Same joint angles, other links.
    let (source, target) = planar_arm_pair(3000, (0.6, 0.4), (0.35, 0.9), 21);
    let data = PairedSlices::new(&source, 4, &target, 4);
    let model = fit_lpa(&data, &params(Clusters::Auto { max: 8 }, 4), &Work::none()).unwrap();
    let local = model.local.as_ref().unwrap();
    let (r, k) = (&local.report, local.locals.len());
    let (h, hd) = (r.holdout_mse.unwrap(), r.holdout_direct_mse.unwrap());
    assert!(k > 1, "auto kept the linear map: {:?}", r.candidates);
    assert!(h < 0.5 * hd, "held-out lpa {h} vs direct {hd} (K = {k})");
}

#[test]
fn too_small_clusters_are_a_clear_error() {
    let (s, t, _, _) = piecewise(30, 3);
    let data = PairedSlices::new(&s, 3, &t, 3);
    let mut p = params(Clusters::Fixed(3), 3);
    p.min_cluster_rows = 31;
    let e = fit_lpa(&data, &p, &Work::none()).unwrap_err().to_string();
    assert!(
        e.contains("lpa.min_cluster_rows") && e.contains("90 rows"),
        "{e}"
    );
    // Two pieces of 100 and 25 rows: enough rows in all, but the partition has a cluster of 25.
    let (s, t, _, _) = piecewise(100, 3);
    let keep: Vec<usize> = (0..300)
        .filter(|i| i % 3 == 0 || (i % 3 == 1 && *i < 75))
        .collect();
    let pick = |v: &[f64]| -> Vec<f64> {
        keep.iter()
            .flat_map(|&i| v[i * 3..i * 3 + 3].to_vec())
            .collect()
    };
    let (s2, t2) = (pick(&s), pick(&t));
    let data = PairedSlices::new(&s2, 3, &t2, 3);
    let mut p = params(Clusters::Fixed(2), 3);
    p.min_cluster_rows = 30;
    p.holdout = None;
    let e = fit_lpa(&data, &p, &Work::none()).unwrap_err().to_string();
    assert!(
        e.contains("has 25 rows") && e.contains("[100, 25]") || e.contains("[25, 100]"),
        "{e}"
    );
    let mut p = params(Clusters::Fixed(3), 3);
    p.min_cluster_rows = 3;
    let e = fit_lpa(&data, &p, &Work::none()).unwrap_err().to_string();
    assert!(e.contains("J + 1"), "{e}");
    let e = fit_lpa(&data, &params(Clusters::Fixed(0), 3), &Work::none())
        .unwrap_err()
        .to_string();
    assert!(e.contains("lpa.clusters"), "{e}");
}

#[test]
fn a_stored_model_round_trips_and_validates() {
    let (s, t, _, _) = piecewise(100, 4);
    let data = PairedSlices::new(&s, 3, &t, 3);
    let model = fit_lpa(&data, &params(Clusters::Fixed(3), 3), &Work::none()).unwrap();
    model.validate().unwrap();
    let mut broken = model.clone();
    broken.local = None;
    assert!(broken.validate().is_err());
    let mut broken = model.clone();
    broken.local.as_mut().unwrap().locals.pop();
    assert!(broken.validate().is_err());
    // Streaming in small chunks gives the same rows as one chunk.
    let src = SliceSource {
        data: &s,
        cols: 3,
        chunk_rows: 7,
    };
    let mut streamed = Vec::new();
    model
        .transformer()
        .transfer_source(&src, &mut |c| {
            streamed.extend_from_slice(c);
            Ok(())
        })
        .unwrap();
    assert_eq!(streamed, transfer(&model, &s));
    // Rows far outside the data (all mixture distances overflow) get finite or infinite
    // values, never NaN.
    let far = [1e200, -3e199, 5e199, 1.0, 2.0, 3.0];
    let out = transfer(&model, &far);
    assert!(out.iter().all(|v| !v.is_nan()), "{out:?}");
}

fn matrix(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
        .collect()
}

/// The scikit-learn reference (GaussianMixture + per-cluster least squares, blended by the
/// mixture's responsibilities; inverse by the partition's Gaussians in the target latents).
#[test]
fn matches_the_scikit_learn_reference() {
    let fixture: Value = serde_json::from_str(include_str!("fixtures/lpa_fixture.json")).unwrap();
    for case in fixture["cases"].as_array().unwrap() {
        let name = case["name"].as_str().unwrap();
        let (ds, dt) = (
            case["ds"].as_u64().unwrap() as usize,
            case["dt"].as_u64().unwrap() as usize,
        );
        let (k, j) = (
            case["k"].as_u64().unwrap() as usize,
            case["j"].as_u64().unwrap() as usize,
        );
        let (s, t) = (matrix(&case["source"]), matrix(&case["target"]));
        let data = PairedSlices::new(&s, ds, &t, dt);
        let model = fit_lpa(&data, &params(Clusters::Fixed(k), j), &Work::none()).unwrap();
        let local = model.local.as_ref().unwrap();
        let want_rows: Vec<u64> = case["cluster_rows"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        let mut got_rows = local.report.cluster_rows.clone();
        let mut want_sorted = want_rows.clone();
        got_rows.sort();
        want_sorted.sort();
        assert_eq!(got_rows, want_sorted, "{name}: cluster sizes");
        assert!(local.report.em_converged, "{name}");
        let ll = case["mean_log_likelihood"].as_f64().unwrap();
        assert!(
            (local.report.mean_log_likelihood - ll).abs() < 1e-6 * ll.abs().max(1.0),
            "{name}: mean log-likelihood {} vs {ll}",
            local.report.mean_log_likelihood
        );
        let tol = 1e-7;
        let got = transfer(&model, &s);
        let want = matrix(&case["train_predictions"]);
        assert!(max_abs_diff(&got, &want) < tol, "{name}: train predictions");
        let test_s = matrix(&case["test_source"]);
        let got = transfer(&model, &test_s);
        let want = matrix(&case["test_predictions"]);
        let err = max_abs_diff(&got, &want);
        assert!(err < tol, "{name}: test predictions, max error {err}");
        let test_t = matrix(&case["test_target"]);
        let got = inverse(&model, &test_t);
        let want = matrix(&case["test_inverse_predictions"]);
        let err = max_abs_diff(&got, &want);
        assert!(err < tol, "{name}: inverse predictions, max error {err}");
    }
}
