//! Benchmark (not a test): direct fit, rough fit and transfer on 200k × 32 → 200k × 28 paired
//! synthetic data with a true 20-dimensional latent linear relation plus noise, J = 18.
//!
//! `cargo run --release --example align_bench` writes the data to
//! `/tmp/align_bench_{source,target}.f64` (little-endian f64, row-major) for
//! `scripts/align_bench.py`, then prints timings (best of 3) as one JSON object.

use std::io::Write;
use std::time::Instant;

use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
use mantra::align::{
    DirectParams, PairedSlices, RoughParams, SignPolicy, SliceSource, fit_direct, fit_rough,
};

fn best_of<T>(reps: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut best = f64::INFINITY;
    let mut out = None;
    for _ in 0..reps {
        let t = Instant::now();
        let r = f();
        best = best.min(t.elapsed().as_secs_f64());
        out = Some(r);
    }
    (best, out.expect("reps > 0"))
}

fn write_f64(path: &str, data: &[f64]) -> std::io::Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    for x in data {
        f.write_all(&x.to_le_bytes())?;
    }
    f.flush()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let (n, ds, dt, r, j) = (200_000usize, 32usize, 28usize, 20usize, 18usize);
    let generator = LatentLinear::new(LatentLinearSpec {
        rows: n,
        source_cols: ds,
        target_cols: dt,
        latent_dim: r,
        noise_sd: 0.1,
        offset: 5.0,
        seed: 2026,
    });
    let (s, t) = generator.generate();
    write_f64("/tmp/align_bench_source.f64", &s)?;
    write_f64("/tmp/align_bench_target.f64", &t)?;

    let paired = PairedSlices::new(&s, ds, &t, dt);
    let (t_direct, model) = best_of(3, || fit_direct(&paired, &DirectParams::new(j)).unwrap());
    let (src, tgt) = (SliceSource::new(&s, ds), SliceSource::new(&t, dt));
    let (t_rough, rough) = best_of(3, || {
        fit_rough(&src, &tgt, &RoughParams::new(j, SignPolicy::Skewness)).unwrap()
    });
    let (t_rough_pos, _) = best_of(3, || {
        fit_rough(&src, &tgt, &RoughParams::new(j, SignPolicy::Positive)).unwrap()
    });
    let tr = model.transformer();
    let (t_transfer, checksum) = best_of(3, || {
        let mut acc = 0.0;
        tr.transfer_source(&src, &mut |c| {
            acc += c.iter().sum::<f64>();
            Ok(())
        })
        .unwrap();
        acc
    });
    println!(
        "{{\"rows\": {n}, \"ds\": {ds}, \"dt\": {dt}, \"j\": {j}, \"threads\": {}, \
         \"direct_fit_s\": {t_direct:.4}, \"rough_fit_skewness_s\": {t_rough:.4}, \
         \"rough_fit_positive_s\": {t_rough_pos:.4}, \"transfer_s\": {t_transfer:.4}, \
         \"direct_train_mse\": {:.6e}, \"rough_condition_source\": {:.3}, \"checksum\": {checksum:.6e}}}",
        faer::get_global_parallelism().degree(),
        model.train_mse.unwrap_or(f64::NAN),
        rough.condition_source,
    );
    Ok(())
}
