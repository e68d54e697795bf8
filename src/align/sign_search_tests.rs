//! Tests of the `search` sign policy ([`super::sign_search`]). Data are seeded; tolerances and
//! thresholds are stated per test.

use super::sign_search::{energy_distance, mean_distance};
use super::synthetic::{
    PeriodicCurve, PeriodicCurveSpec, planar_arm_kinematics, planar_arm_rows,
    signed_permutation_of_four,
};
use super::tests::{flipped_pcas, max_abs_diff, transfer_all};
use super::*;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Distance from each row of `a` to its nearest row of `b` (`skip_self`: `a` is `b`, and a
/// row's own zero distance does not count), brute force.
fn nearest_distances(a: &[f64], b: &[f64], d: usize, skip_self: bool) -> Vec<f64> {
    a.chunks_exact(d)
        .enumerate()
        .map(|(i, ra)| {
            b.chunks_exact(d)
                .enumerate()
                .filter(|(k, _)| !(skip_self && *k == i))
                .map(|(_, rb)| {
                    ra.iter()
                        .zip(rb)
                        .map(|(x, y)| (x - y) * (x - y))
                        .sum::<f64>()
                })
                .fold(f64::INFINITY, f64::min)
                .sqrt()
        })
        .collect()
}

/// How far the transferred rows lie from the target's data: the median over transferred rows
/// of the distance to the nearest target row, divided by the target's own median
/// nearest-neighbour spacing (both in the target's data units). Independent of any sign
/// criterion.
fn manifold_ratio(transferred: &[f64], target: &[f64], d: usize) -> f64 {
    let to_target = median(nearest_distances(transferred, target, d, false));
    let spacing = median(nearest_distances(target, target, d, true));
    to_target / spacing
}

/// "On the target's manifold": the ratio above is below this. On the periodic curve below the
/// two right patterns (the half-period symmetry) give 0.8–2.7 and every other pattern of J = 7
/// gives more than 5 (measured with numpy on eight seeds before this test was written).
const ON_MANIFOLD: f64 = 3.0;

fn curve(j: usize, seed: u64) -> PeriodicCurve {
    PeriodicCurve::new(PeriodicCurveSpec {
        latent_dim: j,
        cols: 8,
        source_rows: 1000,
        target_rows: 1000,
        noise_sd: 0.03,
        seed,
    })
}

/// The acceptance test of the issue: one periodic latent curve, embedded by different random
/// orthogonal maps, unpaired samples; J = 3, 5, 7 with 20 seeds each. `search` must put the
/// transferred rows on the target's manifold in at least 90 % of the seeds for every J, and
/// `skewness` must not (it is at chance: 2 right patterns out of 2^J).
#[test]
fn search_puts_transferred_periodic_rows_on_the_target_manifold_where_skewness_does_not() {
    for j in [3, 5, 7] {
        let (mut search_ok, mut skew_ok) = (0, 0);
        let mut ratios = Vec::new();
        for seed in 0..20 {
            let g = curve(j, 1000 * j as u64 + seed);
            let (s, t) = g.generate();
            let (src, tgt) = (SliceSource::new(&s, 8), SliceSource::new(&t, 8));
            let searched = fit_rough(&src, &tgt, &RoughParams::new(j, SignPolicy::Search)).unwrap();
            let skewed = fit_rough(&src, &tgt, &RoughParams::new(j, SignPolicy::Skewness)).unwrap();
            let r_search = manifold_ratio(&transfer_all(&searched, &s), &t, 8);
            let r_skew = manifold_ratio(&transfer_all(&skewed, &s), &t, 8);
            search_ok += usize::from(r_search < ON_MANIFOLD);
            skew_ok += usize::from(r_skew < ON_MANIFOLD);
            ratios.push((r_search, r_skew));
        }
        eprintln!("J = {j}: search {search_ok}/20, skewness {skew_ok}/20; ratios {ratios:.2?}");
        assert!(
            search_ok >= 18,
            "J = {j}: search on the manifold in {search_ok}/20 seeds"
        );
        assert!(
            skew_ok < 18,
            "J = {j}: skewness on the manifold in {skew_ok}/20 seeds"
        );
    }
}

/// `|a_ii|`, the magnitudes of a rough map.
fn magnitudes(model: &AlignmentModel) -> Vec<f64> {
    (0..model.j).map(|i| model.a.get(i, i).abs()).collect()
}

/// The energy distance of two row sets by its definition, written out with three loops
/// each (V-statistics: means over all pairs, the zero self-pairs included).
fn brute_energy(x: &[f64], y: &[f64], j: usize) -> f64 {
    let mean = |a: &[f64], b: &[f64]| {
        let mut total = 0.0;
        for ra in a.chunks_exact(j) {
            for rb in b.chunks_exact(j) {
                let mut d2 = 0.0;
                for k in 0..j {
                    d2 += (ra[k] - rb[k]).powi(2);
                }
                total += d2.sqrt();
            }
        }
        total / ((a.len() / j) * (b.len() / j)) as f64
    };
    2.0 * mean(x, y) - mean(x, x) - mean(y, y)
}

/// Source latents `s` scaled by `signs ∘ |a|`: the transferred latents `A s` of a pattern.
fn transferred_latents(s: &[f64], signs: &[f64], mags: &[f64]) -> Vec<f64> {
    let j = signs.len();
    s.chunks_exact(j)
        .flat_map(|r| (0..j).map(move |i| signs[i] * mags[i] * r[i]))
        .collect()
}

/// Every sign pattern of length `j` (bit `i` set: sign `i` is −1).
fn all_patterns(j: usize) -> Vec<Vec<f64>> {
    (0..1u32 << j)
        .map(|k| {
            (0..j)
                .map(|i| if k >> i & 1 == 1 { -1.0 } else { 1.0 })
                .collect()
        })
        .collect()
}

/// On data smaller than the subsample (every row used), the reported energy distances of the
/// chosen pattern and of the runner-up equal the definition computed by brute force, and the
/// two are the best and the second best of all 2^J patterns by brute force (which checks the
/// Gray-code updates of the search). Tolerance 1e-10 relative.
#[test]
fn the_searched_energy_distance_equals_a_brute_force_computation() {
    let g = PeriodicCurve::new(PeriodicCurveSpec {
        latent_dim: 3,
        cols: 4,
        source_rows: 70,
        target_rows: 55,
        noise_sd: 0.05,
        seed: 4,
    });
    let (s, t) = g.generate();
    let model = fit_rough(
        &SliceSource::new(&s, 4),
        &SliceSource::new(&t, 4),
        &RoughParams::new(3, SignPolicy::Search),
    )
    .unwrap();
    let report = model.sign_search.clone().expect("a search report");
    assert_eq!(report.criterion, SignCriterion::EnergyDistance);
    assert_eq!(report.kind, SearchKind::Exhaustive);
    assert_eq!((report.source_rows, report.target_rows), (70, 55));
    assert_eq!(report.patterns_evaluated, 8);
    let ls = model.source.latent_chunk(&s, 3).unwrap();
    let lt = model.target.latent_chunk(&t, 3).unwrap();
    let mags = magnitudes(&model);
    let mut scored: Vec<(f64, Vec<f64>)> = all_patterns(3)
        .into_iter()
        .map(|p| {
            (
                brute_energy(&transferred_latents(&ls, &p, &mags), &lt, 3),
                p,
            )
        })
        .collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0));
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-10 * b.abs().max(1e-300);
    assert_eq!(model.signs, scored[0].1);
    assert_eq!(report.runner_up_signs, scored[1].1);
    assert!(
        close(report.score, scored[0].0),
        "{} vs {}",
        report.score,
        scored[0].0
    );
    assert!(close(report.runner_up_score, scored[1].0));
    assert!(close(report.margin, scored[1].0 - scored[0].0));
    assert!(close(
        report.relative_margin,
        (scored[1].0 - scored[0].0) / scored[1].0
    ));
    // The module's direct helpers agree with the loops too.
    let x = transferred_latents(&ls, &model.signs, &mags);
    assert!(close(energy_distance(&x, &lt, 3), scored[0].0));
    assert!(close(
        2.0 * mean_distance(&x, &lt, 3) - mean_distance(&x, &x, 3) - mean_distance(&lt, &lt, 3),
        scored[0].0
    ));
}

/// RMS of `x̂ − f(q̂)` over transferred rows, relative to the target outputs' RMS spread.
fn kinematic_residual(transferred: &[f64], target: &[f64]) -> f64 {
    let spread = {
        let n = (target.len() / 4) as f64;
        let mut v = 0.0;
        for c in [2, 3] {
            let m: f64 = target.chunks_exact(4).map(|r| r[c]).sum::<f64>() / n;
            v += target
                .chunks_exact(4)
                .map(|r| (r[c] - m).powi(2))
                .sum::<f64>()
                / n;
        }
        (v / 2.0).sqrt()
    };
    let n = (transferred.len() / 4) as f64;
    let sse: f64 = transferred
        .chunks_exact(4)
        .map(|r| {
            let (x1, x2) = planar_arm_kinematics(r[0], r[1]);
            (r[2] - x1).powi(2) + (r[3] - x2).powi(2)
        })
        .sum();
    (sse / (2.0 * n)).sqrt() / spread
}

/// Model consistency: target rows `(q, f(q))` of a two-link planar arm (`f` its forward
/// kinematics), source rows a linear image of other, unpaired draws. With the outputs `x, y`
/// named, the search fits a GP `q ↦ (x, y)` on the target's rows and keeps the pattern whose
/// transferred rows satisfy `f` (RMS of `x̂ − f(q̂)` below 5 % of the outputs' spread; measured
/// 0.8 %), which is the true orientation; the runner-up scores at least 5 times worse and its
/// rows violate `f` (above 10 %; measured 19 %).
#[test]
fn model_consistency_recovers_the_orientation_whose_transferred_rows_satisfy_the_target_model() {
    let t = planar_arm_rows(5000, 1);
    let s = signed_permutation_of_four(&planar_arm_rows(5000, 2));
    let (src, tgt) = (SliceSource::new(&s, 4), SliceSource::new(&t, 4));
    let mut params = RoughParams::new(4, SignPolicy::Search);
    params.search.target_outputs = vec![2, 3];
    let model = fit_rough(&src, &tgt, &params).unwrap();
    let report = model.sign_search.clone().unwrap();
    assert_eq!(report.criterion, SignCriterion::ModelConsistency);
    assert_eq!(report.model_rows, 400);
    assert_eq!(report.target_outputs, vec![2, 3]);

    // The true orientation, from a paired draw pushed through the same linear image.
    let paired_t = planar_arm_rows(2000, 3);
    let paired_s = signed_permutation_of_four(&paired_t);
    let ls = model.source.latent_chunk(&paired_s, 4).unwrap();
    let lt = model.target.latent_chunk(&paired_t, 4).unwrap();
    let truth: Vec<f64> = (0..4)
        .map(|i| {
            let dot: f64 = (0..2000).map(|k| ls[k * 4 + i] * lt[k * 4 + i]).sum();
            dot.signum()
        })
        .collect();
    assert_eq!(model.signs, truth);

    let chosen = kinematic_residual(&transfer_all(&model, &s), &t);
    let mut wrong = model.clone();
    for i in 0..4 {
        let a = wrong.a.get(i, i).abs() * report.runner_up_signs[i];
        wrong.a.data[i * 4 + i] = a;
    }
    let runner_up = kinematic_residual(&transfer_all(&wrong, &s), &t);
    eprintln!(
        "model consistency: score {:.3e}, runner-up {:.3e}; residual of f: chosen {chosen:.3}, \
         runner-up {runner_up:.3}",
        report.score, report.runner_up_score
    );
    assert!(chosen < 0.05, "chosen pattern's residual {chosen}");
    assert!(runner_up > 0.1, "runner-up's residual {runner_up}");
    assert!(report.runner_up_score > 5.0 * report.score, "{report:?}");
}

fn search_params(j: usize, exhaustive_max_j: usize) -> RoughParams {
    let mut p = RoughParams::new(j, SignPolicy::Search);
    p.search.exhaustive_max_j = exhaustive_max_j;
    p
}

/// The greedy search forced on J = 7 (where exhaustive is the reference), 20 seeds of the
/// periodic curve: it ends at the exhaustive optimum in at least 90 % of the seeds (measured:
/// 20 of 20; 8 of 20 when descending from the best start only), never below it, and on the
/// target's manifold in at least 90 %.
#[test]
fn greedy_search_finds_the_exhaustive_optimum_or_an_equally_right_pattern() {
    let j = 7;
    let (mut same, mut on_manifold) = (0, 0);
    let mut gaps = Vec::new();
    for seed in 0..20 {
        let (s, t) = curve(j, 7000 + seed).generate();
        let (src, tgt) = (SliceSource::new(&s, 8), SliceSource::new(&t, 8));
        let exhaustive = fit_rough(&src, &tgt, &search_params(j, 10)).unwrap();
        let greedy = fit_rough(&src, &tgt, &search_params(j, 0)).unwrap();
        let (re, rg) = (
            exhaustive.sign_search.as_ref().unwrap(),
            greedy.sign_search.as_ref().unwrap(),
        );
        assert_eq!(
            (re.kind, rg.kind),
            (SearchKind::Exhaustive, SearchKind::Greedy)
        );
        assert!(rg.patterns_evaluated <= 128, "{}", rg.patterns_evaluated);
        assert!(
            rg.score >= re.score - 1e-12 * re.score,
            "greedy below the optimum"
        );
        same += usize::from(greedy.signs == exhaustive.signs);
        on_manifold += usize::from(manifold_ratio(&transfer_all(&greedy, &s), &t, 8) < ON_MANIFOLD);
        gaps.push((rg.score - re.score) / re.score);
    }
    eprintln!(
        "greedy at J = 7: the exhaustive optimum in {same}/20 seeds, on the manifold in {on_manifold}/20; relative gaps {gaps:.2?}"
    );
    assert!(same >= 18, "greedy found the optimum in {same}/20 seeds");
    assert!(
        on_manifold >= 18,
        "greedy on the manifold in {on_manifold}/20 seeds"
    );
}

/// J = 18 (beyond exhaustive: 262 144 patterns) runs greedily and improves on its start.
#[test]
fn greedy_search_at_j_18_improves_on_its_best_start() {
    let g = PeriodicCurve::new(PeriodicCurveSpec {
        latent_dim: 18,
        cols: 32,
        source_rows: 3000,
        target_rows: 3000,
        noise_sd: 0.005,
        seed: 18,
    });
    let (s, t) = g.generate();
    let model = fit_rough(
        &SliceSource::new(&s, 32),
        &SliceSource::new(&t, 32),
        &RoughParams::new(18, SignPolicy::Search),
    )
    .unwrap();
    let r = model.sign_search.unwrap();
    assert_eq!(r.kind, SearchKind::Greedy);
    let start = r.start_score.expect("greedy reports its start");
    eprintln!(
        "greedy J = 18: start {start:.4e} -> {:.4e} (runner-up {:.4e}) in {} patterns",
        r.score, r.runner_up_score, r.patterns_evaluated
    );
    assert!(
        r.score < start,
        "no improvement on the start {start}: {}",
        r.score
    );
    // At least one full round of 18 flips after the (at most 6) starts.
    assert!(r.patterns_evaluated > 18, "{}", r.patterns_evaluated);
    assert!(r.runner_up_score >= r.score);
}

/// Flipping any source or target eigenvector flips that latent's sign and nothing else: the
/// transferred rows, the scores and the search are the same (tolerance 1e-12 absolute on the
/// rows; the report is compared exactly), exhaustive and greedy alike.
#[test]
fn eigenvector_sign_flips_do_not_change_the_searched_transfer() {
    let (s, t) = curve(4, 40).generate();
    let (src, tgt) = (SliceSource::new(&s, 8), SliceSource::new(&t, 8));
    for exhaustive_max_j in [10, 2] {
        let params = search_params(4, exhaustive_max_j);
        let base = fit_rough(&src, &tgt, &params).unwrap();
        let reference = transfer_all(&base, &s);
        let base_report = base.sign_search.clone().unwrap();
        for side in [Side::Source, Side::Target] {
            for i in 0..4 {
                let (ps, pt) = flipped_pcas(&base, side, i);
                let flipped = fit_rough_with_pcas(ps, pt, &src, &tgt, &params).unwrap();
                let mut expected = base.signs.clone();
                expected[i] = -expected[i];
                assert_eq!(flipped.signs, expected, "{side} {i}");
                assert!(max_abs_diff(&transfer_all(&flipped, &s), &reference) < 1e-12);
                let mut report = base_report.clone();
                report.runner_up_signs[i] = -report.runner_up_signs[i];
                assert_eq!(flipped.sign_search.unwrap(), report, "{side} {i}");
            }
        }
    }
}

/// The subsamples depend on the rows and the seed, not on how the rows are chunked (scores
/// equal to 1e-10 relative); another seed draws other rows.
#[test]
fn the_search_is_seeded_and_independent_of_chunking() {
    let (s, t) = curve(5, 50).generate();
    let params = RoughParams::new(5, SignPolicy::Search);
    let whole = fit_rough(&SliceSource::new(&s, 8), &SliceSource::new(&t, 8), &params).unwrap();
    let chunked = fit_rough(
        &SliceSource {
            chunk_rows: 7,
            ..SliceSource::new(&s, 8)
        },
        &SliceSource {
            chunk_rows: 13,
            ..SliceSource::new(&t, 8)
        },
        &params,
    )
    .unwrap();
    // The PCAs' moments are summed in another order (rounding), the rows picked are the same.
    let (w, c) = (
        whole.sign_search.clone().unwrap(),
        chunked.sign_search.unwrap(),
    );
    assert_eq!(whole.signs, chunked.signs);
    assert_eq!(w.runner_up_signs, c.runner_up_signs);
    assert!(
        (w.score - c.score).abs() < 1e-10 * w.score,
        "{w:?} vs {c:?}"
    );
    assert!((w.runner_up_score - c.runner_up_score).abs() < 1e-10 * w.score);
    let mut reseeded = params.clone();
    reseeded.search.seed = 1;
    let other = fit_rough(
        &SliceSource::new(&s, 8),
        &SliceSource::new(&t, 8),
        &reseeded,
    )
    .unwrap();
    let (a, b) = (whole.sign_search.unwrap(), other.sign_search.unwrap());
    assert_eq!((a.seed, b.seed), (0, 1));
    assert_ne!(a.score, b.score, "another seed scores other rows");
}

/// Rough-bounded starts from the rough solution with the searched signs, and reports the
/// search.
#[test]
fn rough_bounded_uses_the_searched_signs() {
    let (s, t) = curve(5, 60).generate();
    let (src, tgt) = (SliceSource::new(&s, 8), SliceSource::new(&t, 8));
    let rough = RoughParams::new(5, SignPolicy::Search);
    let base = fit_rough(&src, &tgt, &rough).unwrap();
    let skew = fit_rough(&src, &tgt, &RoughParams::new(5, SignPolicy::Skewness)).unwrap();
    let names: Vec<String> = (0..8).map(|c| format!("t{c}")).collect();
    let bounds = target_range_bounds(&tgt, &names, 0.05).unwrap();
    let fit = fit_rough_bounded(&src, &tgt, &rough, &ConstraintParams::bounds(bounds)).unwrap();
    assert_eq!(fit.model.method, Method::RoughBounded);
    assert_eq!(fit.model.signs, base.signs);
    assert_eq!(fit.model.sign_search, base.sign_search);
    assert_ne!(
        base.signs, skew.signs,
        "the test needs the policies to disagree"
    );
}

/// Bad target outputs are invalid parameters naming `target_outputs`.
#[test]
fn bad_target_outputs_are_invalid_parameters_naming_the_field() {
    let t = planar_arm_rows(300, 5);
    let s = signed_permutation_of_four(&planar_arm_rows(300, 6));
    let (src, tgt) = (SliceSource::new(&s, 4), SliceSource::new(&t, 4));
    for (policy, outputs, needle) in [
        (
            SignPolicy::Search,
            vec![4],
            "not among the 4 target columns",
        ),
        (SignPolicy::Search, vec![2, 2], "named twice"),
        (
            SignPolicy::Search,
            vec![0, 1, 2, 3],
            "every target column is an output",
        ),
        (SignPolicy::Skewness, vec![2], "not of skewness"),
    ] {
        let mut params = RoughParams::new(2, policy);
        params.search.target_outputs = outputs;
        match fit_rough(&src, &tgt, &params) {
            Err(AlignError::InvalidParameter { name, reason }) => {
                assert_eq!(name, "target_outputs");
                assert!(reason.contains(needle), "{reason}");
            }
            other => panic!("{other:?}"),
        }
    }
    let mut params = RoughParams::new(2, SignPolicy::Search);
    params.search.max_rows = 1;
    assert!(matches!(
        fit_rough(&src, &tgt, &params),
        Err(AlignError::InvalidParameter {
            name: "sign_search.max_rows",
            ..
        })
    ));
}
