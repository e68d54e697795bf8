//! Tests of the `search` sign policy ([`super::sign_search`]). Data are seeded; tolerances and
//! thresholds are stated per test.

use super::sign_search::{energy_distance, mean_distance};
use super::synthetic::{PeriodicCurve, PeriodicCurveSpec};
use super::*;

fn transfer_all(model: &AlignmentModel, source: &[f64]) -> Vec<f64> {
    model.transformer().transfer_chunk(source).unwrap()
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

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
