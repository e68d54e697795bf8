//! Benchmark (not a test): direct fit, rough fit and transfer on 200k × 32 → 200k × 28 paired
//! synthetic data with a true 20-dimensional latent linear relation plus noise, J = 18.
//!
//! `cargo run --release --example align_bench` writes the data to
//! `/tmp/align_bench_{source,target}.f64` (little-endian f64, row-major) for
//! `scripts/align_bench.py`, then prints timings (best of 3) as one JSON object, also written to
//! `/tmp/align_bench_rust.json` so the Python peers can print the ratios of the same run.
//!
//! Floors measured in the same run: a memory copy of the paired data, and one covariance pass
//! `XᵀX` done by faer's matmul on both cores (one half of the rows each) over the same rows (no
//! centring, no shift: the "BLAS pass"). Rates: GB/s counts the bytes of input read (transfer: read and written);
//! GFLOP/s counts the flops of the moments (`N·D(D+1)` for a lower triangle) and of the products
//! (`2·N·D_in·D_out`).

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
    // Floors: a memory copy of the paired data, and one XᵀX pass by faer's matmul (both cores).
    let bytes_joint = ((s.len() + t.len()) * 8) as f64;
    let (mut cs, mut ct) = (vec![0.0; s.len()], vec![0.0; t.len()]);
    let (t_copy, _) = best_of(3, || {
        cs.copy_from_slice(&s);
        ct.copy_from_slice(&t);
    });
    // faer's own rayon split of a tall XᵀX spends its time in barriers on this machine, so the
    // rows are split in halves, one sequential faer matmul per core, and the two sums added.
    let xtx_rows = |data: &[f64], d: usize| {
        let x = faer::MatRef::from_row_major_slice(data, data.len() / d, d);
        let mut c = faer::Mat::<f64>::zeros(d, d);
        faer::linalg::matmul::matmul(
            c.as_mut(),
            faer::Accum::Replace,
            x.transpose(),
            x,
            1.0,
            faer::Par::Seq,
        );
        c
    };
    let xtx = |data: &[f64], d: usize| {
        let (a, b) = data.split_at(data.len() / d / 2 * d);
        let (ca, cb) = mantra::linalg::pool::join(|| xtx_rows(a, d), || xtx_rows(b, d));
        ca[(0, 0)] + cb[(0, 0)]
    };
    // The read floor: one pass that only sums both data sets, half of the rows on each core.
    let sum_halves = |data: &[f64]| {
        let (a, b) = data.split_at(data.len() / 2);
        let (x, y) = mantra::linalg::pool::join(
            || {
                a.chunks_exact(8).fold([0.0; 8], |mut acc, c| {
                    for (s, v) in acc.iter_mut().zip(c) {
                        *s += v;
                    }
                    acc
                })
            },
            || {
                b.chunks_exact(8).fold([0.0; 8], |mut acc, c| {
                    for (s, v) in acc.iter_mut().zip(c) {
                        *s += v;
                    }
                    acc
                })
            },
        );
        x.iter().chain(&y).sum::<f64>()
    };
    let (t_read, _) = best_of(3, || sum_halves(&s) + sum_halves(&t));
    let (t_blas_source, _) = best_of(3, || xtx(&s, ds));
    let joint: Vec<f64> = s
        .chunks_exact(ds)
        .zip(t.chunks_exact(dt))
        .flat_map(|(a, b)| a.iter().chain(b).copied())
        .collect();
    let (t_blas_joint, _) = best_of(3, || xtx(&joint, ds + dt));
    drop(joint);

    let tr = model.transformer();
    // Timed with a sink that only counts rows; the checksum (compared with numpy's) is taken
    // in one more, untimed, run.
    let (t_transfer, rows_out) = best_of(3, || {
        let mut rows = 0usize;
        tr.transfer_source(&src, &mut |c| {
            rows += c.len() / dt;
            Ok(())
        })
        .unwrap();
        rows
    });
    assert_eq!(rows_out, n);
    let mut checksum = 0.0;
    tr.transfer_source(&src, &mut |c| {
        checksum += c.iter().sum::<f64>();
        Ok(())
    })
    .unwrap();
    let nf = n as f64;
    let (dsf, dtf, jf, dj) = (ds as f64, dt as f64, j as f64, (ds + dt) as f64);
    let gb = |bytes: f64, secs: f64| bytes / secs / 1e9;
    let gflops = |flops: f64, secs: f64| flops / secs / 1e9;
    let flops_direct = nf * dj * (dj + 1.0);
    let flops_transfer = 2.0 * nf * dsf * dtf;
    let flops_rough = nf * (dsf * (dsf + 1.0) + dtf * (dtf + 1.0)) + 2.0 * nf * (dsf + dtf) * jf;
    let flops_blas_source = 2.0 * nf * dsf * dsf;
    let flops_blas_joint = 2.0 * nf * dj * dj;
    let bytes_source = nf * dsf * 8.0;
    let out = format!(
        "{{\"rows\": {n}, \"ds\": {ds}, \"dt\": {dt}, \"j\": {j}, \"pool_threads\": {}, \
         \"direct_fit_s\": {t_direct:.4}, \"rough_fit_skewness_s\": {t_rough:.4}, \
         \"rough_fit_positive_s\": {t_rough_pos:.4}, \"transfer_s\": {t_transfer:.4}, \
         \"direct_fit_gflops\": {:.2}, \"direct_fit_gbs\": {:.2}, \
         \"rough_fit_skewness_gflops\": {:.2}, \"rough_fit_skewness_gbs\": {:.2}, \
         \"transfer_gflops\": {:.2}, \"transfer_gbs\": {:.2}, \
         \"memcpy_s\": {t_copy:.4}, \"memcpy_gbs\": {:.2}, \
         \"read_pass_s\": {t_read:.4}, \"read_pass_gbs\": {:.2}, \
         \"blas_pass_source_s\": {t_blas_source:.4}, \"blas_pass_source_gflops\": {:.2}, \
         \"blas_pass_source_gbs\": {:.2}, \
         \"blas_pass_joint_s\": {t_blas_joint:.4}, \"blas_pass_joint_gflops\": {:.2}, \
         \"blas_pass_joint_gbs\": {:.2}, \
         \"direct_train_mse\": {:.6e}, \"rough_condition_source\": {:.3}, \"checksum\": {checksum:.6e}}}",
        mantra::linalg::pool::global().threads(),
        gflops(flops_direct, t_direct),
        gb(bytes_joint, t_direct),
        gflops(flops_rough, t_rough),
        gb(2.0 * bytes_joint, t_rough),
        gflops(flops_transfer, t_transfer),
        gb(bytes_source + nf * dtf * 8.0, t_transfer),
        gb(bytes_joint, t_copy),
        gb(bytes_joint, t_read),
        gflops(flops_blas_source, t_blas_source),
        gb(bytes_source, t_blas_source),
        gflops(flops_blas_joint, t_blas_joint),
        gb(bytes_joint, t_blas_joint),
        model.train_mse.unwrap_or(f64::NAN),
        rough.condition_source,
    );
    println!("{out}");
    std::fs::write("/tmp/align_bench_rust.json", &out)?;
    Ok(())
}
