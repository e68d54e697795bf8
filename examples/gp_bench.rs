//! Benchmark of the GP core (not a test): `cargo run --release --example gp_bench`.
//!
//! Data: forward kinematics of a 7-DoF Barrett-WAM-like chain (standard DH, DESIGN §4), joint
//! angles uniform within limits, 3 outputs (x, y, z). Measures hyperparameter fit time, SOGP
//! update latency (p50/p99/max) at capacities 100/200/400, update+predict(+Jacobian) p99 at
//! capacity 200, batch predict throughput, held-out nMSE, and the exact GP on 2000 rows. Then it
//! writes the data to `target/gp_bench_data.json` and runs `scripts/gp_bench_sklearn.py` with
//! `.venv/bin/python` (if present) for scikit-learn figures on the same data.

use std::time::Instant;

use mantra::gp::*;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn data(seed: u64, n: usize, dof: usize) -> (Vec<f64>, Vec<f64>) {
    let wam = mantra::robot::wam();
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let mut x = Vec::new();
    let mut y = Vec::new();
    for _ in 0..n {
        let mut q = [0.0; 7];
        for (i, qi) in q.iter_mut().enumerate().take(dof) {
            // Half of each joint range, centred, to keep the map learnable with a few hundred BVs.
            let (lo, hi) = (wam.links[i].lower, wam.links[i].upper);
            let (c, h) = (0.5 * (lo + hi), 0.25 * (hi - lo));
            *qi = r.random_range(c - h..c + h);
        }
        y.extend(wam.ee_position(&q).expect("7 joint angles"));
        x.extend_from_slice(&q[..dof]);
    }
    (x, y)
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn main() -> Result<(), GpError> {
    let dof = 7;
    let (n_train, n_test) = (5000, 1000);
    let (x, y) = data(1, n_train, dof);
    let (xt, yt) = data(2, n_test, dof);
    let train = Dataset::new(&x, dof, &y, 3)?;
    // Calibration: the machine is shared, so print its load and the time of a plain
    // 200 × 200 matrix-vector product (the unit of work of one update).
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let a: Vec<f64> = (0..40_000).map(|i| (i as f64).sin()).collect();
    let v: Vec<f64> = (0..200).map(|i| (i as f64).cos()).collect();
    let mut mv = Vec::new();
    for _ in 0..2000 {
        let t = Instant::now();
        let s: f64 = a
            .chunks_exact(200)
            .map(|row| row.iter().zip(&v).map(|(x, y)| x * y).sum::<f64>())
            .sum();
        std::hint::black_box(s);
        mv.push(t.elapsed().as_secs_f64() * 1e6);
    }
    mv.sort_by(f64::total_cmp);
    println!(
        "machine: loadavg {} | 200x200 mat-vec p50 {:.1} µs",
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" "),
        pct(&mv, 0.5)
    );
    println!("data: WAM-like FK, {dof} inputs, 3 outputs, {n_train} train / {n_test} test rows");

    let t0 = Instant::now();
    let hyper = fit_hyperparameters(
        &HyperFitSettings {
            restarts: 2,
            max_rows: 1000,
            max_iter: 60,
            seed: 1,
            ..HyperFitSettings::default()
        },
        &train,
    )?;
    let hyper_s = t0.elapsed().as_secs_f64();
    println!(
        "hyperparameter fit (L-BFGS, 2 starts, 1000 rows): {hyper_s:.2} s, lml {:.1}, {:?}",
        hyper.log_marginal_likelihood, hyper.params
    );

    for capacity in [100, 200, 400] {
        let params = SogpParams {
            kernel: hyper.params.clone(),
            settings: SogpSettings::with_capacity(capacity),
        };
        let mut gp = params.empty(Standardizer::fit(&x, dof)?, Standardizer::fit(&y, 3)?)?;
        let mut lat = Vec::with_capacity(n_train);
        let t_all = Instant::now();
        for (xr, yr) in x.chunks_exact(dof).zip(y.chunks_exact(3)) {
            let t = Instant::now();
            gp.update(xr, yr)?;
            lat.push(t.elapsed().as_secs_f64() * 1e6);
        }
        let total = t_all.elapsed().as_secs_f64();
        // Latency once the budget is full (the steady state).
        let mut steady: Vec<f64> = lat[capacity.min(n_train - 1)..].to_vec();
        steady.sort_by(f64::total_cmp);
        let p = gp.predict(&xt, PredictOptions::default())?;
        let t = Instant::now();
        let reps = 3;
        for _ in 0..reps {
            std::hint::black_box(gp.predict(&xt, PredictOptions::default())?);
        }
        let thr = (reps * n_test) as f64 / t.elapsed().as_secs_f64();
        let t = Instant::now();
        for _ in 0..reps {
            std::hint::black_box(gp.predict(
                &xt,
                PredictOptions {
                    jacobian: true,
                    include_noise: false,
                },
            )?);
        }
        let thr_j = (reps * n_test) as f64 / t.elapsed().as_secs_f64();
        println!(
            "SOGP cap {capacity:>3}: update p50 {:>6.1} µs p99 {:>6.1} µs max {:>7.1} µs | \
             train {:.2} s | predict {:>8.0} rows/s ({:>8.0} with Jacobian) | nMSE {:.2e}",
            pct(&steady, 0.5),
            pct(&steady, 0.99),
            steady.last().copied().unwrap_or(0.0),
            total,
            thr,
            thr_j,
            nmse(&p.mean, &yt, 3)
        );
    }

    // Control-loop step at capacity 200: learn one sample, then predict mean+variance+Jacobian.
    let params = SogpParams {
        kernel: hyper.params.clone(),
        settings: SogpSettings::with_capacity(200),
    };
    let mut gp = params.fit(&Dataset::new(&x[..2000 * dof], dof, &y[..6000], 3)?)?;
    let opts = PredictOptions {
        jacobian: true,
        include_noise: false,
    };
    let mut lat = Vec::new();
    let mut lat_p = Vec::new();
    for r in 2000..n_train {
        let xr = &x[r * dof..(r + 1) * dof];
        let yr = &y[r * 3..(r + 1) * 3];
        let xn = &x[((r + 1) % n_train) * dof..((r + 1) % n_train + 1) * dof];
        let t = Instant::now();
        gp.update(xr, yr)?;
        let t1 = Instant::now();
        std::hint::black_box(gp.predict(xn, opts)?);
        lat_p.push(t1.elapsed().as_secs_f64() * 1e6);
        lat.push(t.elapsed().as_secs_f64() * 1e6);
    }
    lat.sort_by(f64::total_cmp);
    lat_p.sort_by(f64::total_cmp);
    println!(
        "SOGP cap 200 update+predict(+Jacobian) of the next input: p50 {:.1} µs p99 {:.1} µs \
         max {:.1} µs (predict alone p50 {:.1} µs p99 {:.1} µs)",
        pct(&lat, 0.5),
        pct(&lat, 0.99),
        lat.last().unwrap(),
        pct(&lat_p, 0.5),
        pct(&lat_p, 0.99)
    );

    // Exact GP with the same hyperparameters on the first 2000 rows.
    let t = Instant::now();
    let exact = ExactGpParams::new(hyper.params.clone()).fit(&Dataset::new(
        &x[..2000 * dof],
        dof,
        &y[..6000],
        3,
    )?)?;
    let fit_s = t.elapsed().as_secs_f64();
    let p = exact.predict(&xt, PredictOptions::default())?;
    println!(
        "exact GP 2000 rows (fixed hyperparameters): fit {fit_s:.2} s, jitter {:e}, nMSE {:.2e}",
        exact.jitter(),
        nmse(&p.mean, &yt, 3)
    );

    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/gp_bench_data.json");
    let json = serde_json::json!({
        "n_in": dof, "n_out": 3,
        "x_train": x, "y_train": y, "x_test": xt, "y_test": yt,
        "length_scales": hyper.params.length_scales,
        "signal_var": hyper.params.signal_var,
        "noise_var": hyper.params.noise_var,
    });
    std::fs::write(&path, json.to_string()).map_err(|e| GpError::InvalidState {
        reason: e.to_string(),
    })?;
    let py = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/gp_bench_sklearn.py");
    if std::env::var_os("GP_BENCH_SKIP_SKLEARN").is_some() {
        println!("(scikit-learn part skipped)");
    } else if py.exists() {
        println!("--- scikit-learn on the same data ---");
        match std::process::Command::new(py)
            .arg(script)
            .arg(&path)
            .status()
        {
            Ok(s) if s.success() => {}
            other => println!("sklearn script failed: {other:?}"),
        }
    } else {
        println!(
            "(no .venv: run scripts/gp_bench_sklearn.py {} yourself)",
            path.display()
        );
    }
    Ok(())
}
