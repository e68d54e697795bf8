//! Timing (not a test): one rough fit per case with the `search` sign policy on unpaired
//! synthetic data of the paper's sizes, beside the same fit with `skewness` signs.
//!
//! `cargo run --release --example sign_search_time` prints one JSON object. Cases:
//! * 30 000 × 32 → 30 000 × 28 at J = 18 (greedy, energy distance);
//! * 30 000 × 8 → 30 000 × 7 at J = 7 (exhaustive, energy distance; and model consistency
//!   with the last three target columns as outputs);
//! * 30 000 × 12 → 30 000 × 12 at J = 10, the largest exhaustive J (1024 patterns), both
//!   criteria.
//!
//! Each case runs once (wall clock, both cores available to the process), PCA passes
//! included.

use std::time::Instant;

use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
use mantra::align::{AlignmentModel, RoughParams, SignPolicy, SliceSource, fit_rough};

fn unpaired(rows: usize, ds: usize, dt: usize, r: usize) -> (Vec<f64>, Vec<f64>) {
    let spec = |seed| LatentLinearSpec {
        rows,
        source_cols: ds,
        target_cols: dt,
        latent_dim: r,
        noise_sd: 0.1,
        offset: 5.0,
        seed,
    };
    // The same mixing matrices, other latent draws for the target (unpaired rows).
    let mut g = LatentLinear::new(spec(1));
    let (s, _) = g.generate();
    g.spec.seed = 8;
    let (_, t) = g.generate();
    (s, t)
}

fn timed(s: &[f64], ds: usize, t: &[f64], dt: usize, p: &RoughParams) -> (f64, AlignmentModel) {
    let start = Instant::now();
    let m = fit_rough(&SliceSource::new(s, ds), &SliceSource::new(t, dt), p).unwrap();
    (start.elapsed().as_secs_f64(), m)
}

fn main() {
    let mut out = serde_json::Map::new();
    for (name, ds, dt, r, j, outputs) in [
        ("30000x32->28_J18_energy", 32, 28, 20, 18, vec![]),
        ("30000x8->7_J7_energy", 8, 7, 7, 7, vec![]),
        ("30000x8->7_J7_model_consistency", 8, 7, 7, 7, vec![4, 5, 6]),
        ("30000x12->12_J10_energy", 12, 12, 10, 10, vec![]),
        (
            "30000x12->12_J10_model_consistency",
            12,
            12,
            10,
            10,
            vec![9, 10, 11],
        ),
    ] {
        let (s, t) = unpaired(30_000, ds, dt, r);
        let mut search = RoughParams::new(j, SignPolicy::Search);
        search.search.target_outputs = outputs;
        let (t_search, m) = timed(&s, ds, &t, dt, &search);
        let (t_skew, _) = timed(&s, ds, &t, dt, &RoughParams::new(j, SignPolicy::Skewness));
        let r = m.sign_search.unwrap();
        out.insert(
            name.into(),
            serde_json::json!({
                "search_s": t_search,
                "skewness_s": t_skew,
                "kind": format!("{:?}", r.kind),
                "criterion": format!("{:?}", r.criterion),
                "patterns_evaluated": r.patterns_evaluated,
                "relative_margin": r.relative_margin,
            }),
        );
    }
    println!("{}", serde_json::Value::Object(out));
}
