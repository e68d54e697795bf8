//! Benchmark of the GP core (not a test): `cargo run --release --example gp_bench`.
//!
//! Data: the simulated 4-joint WAM (`robot::wam().subset(4, start)`) doing seeded quasi-random
//! joint sines (excursions up to `GP_BENCH_EXCURSION` rad, default 1.5), recorded at 500 Hz
//! with the default measurement noise and kept at 50 Hz: 8 recordings of 12 s for training
//! (4800 rows), 2 other seeds held out (1200 rows); inputs q1..q4, outputs x, y, z.
//!
//! Reports, in one run (with a fixed piece of work, a 200 × 200 mat-vec, timed at the start
//! and after each control-loop pass: its p50 says how fast the shared machine runs, its
//! p99 / p50 how much of a latency tail the machine makes on its own):
//! * hyperparameter fit time (L-BFGS, 2 starts, 600 rows), then the service's default fit (3
//!   restarts, 2000 rows) timed, with the held-out nMSE of models frozen with its result
//!   (`GP_BENCH_SKIP_HYPER` skips it);
//! * SOGP at capacities 100/200/400: update latency p50/p99/max over the training stream
//!   (all updates, and the mix of update kinds), then a control-loop pass over the held-out
//!   stream: update + predict(1 row, mean + variance) of the next input, p50/p99/max, and
//!   update + predict with the Jacobian; batch predict throughput (1200 rows, with and without
//!   the Jacobian);
//! * training time and held-out nMSE: mantra exact GP (2000 rows) and SOGP at capacities
//!   50/100/200, then `scripts/gp_bench_peers.py` (scikit-learn GaussianProcessRegressor, GPy
//!   SparseGPRegression with 50/100/200 inducing points) on the same rows, run with
//!   `$GP_BENCH_PYTHON` (default `.venv/bin/python`); `GP_BENCH_SKIP_PEERS` (or the older
//!   `GP_BENCH_SKIP_SKLEARN`) skips that part.
//!
//! With the default novelty tolerance (1e-6) about 200 BVs span this data, so a budget of 400
//! is never reached and its latencies are those of ~200 BVs (the report prints the BV count).
//! `GP_BENCH_NOVELTY_TOL` changes the tolerance of the latency runs (1e-9 ends at ~115 BVs:
//! at pivots that small γ is near working precision, so that is no way to fill the budget).
//! Latencies are wall-clock `Instant` deltas on a shared machine: quote several runs.

use std::time::Instant;

use mantra::gp::*;
#[path = "common/wam4.rs"]
mod wam4;
use wam4::wam4;

/// Involuntary context switches of this thread so far (0 if /proc is unavailable).
fn preemptions() -> u64 {
    std::fs::read_to_string("/proc/thread-self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("nonvoluntary_ctxt_switches:"))
                .and_then(|v| v.trim().parse().ok())
        })
        .unwrap_or(0)
}

/// Latency samples (µs) with a flag for the ones during which the thread was preempted.
#[derive(Default)]
struct Lat {
    all: Vec<f64>,
    clean: Vec<f64>,
}

impl Lat {
    fn push(&mut self, us: f64, preempted: bool) {
        self.all.push(us);
        if !preempted {
            self.clean.push(us);
        }
    }
    fn report(self) -> String {
        let n = self.all.len() - self.clean.len();
        format!(
            "{} | not preempted ({} of {}): {}",
            summary(self.all),
            self.clean.len(),
            self.clean.len() + n,
            summary(self.clean)
        )
    }
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn summary(mut v: Vec<f64>) -> String {
    if v.is_empty() {
        return "none".into();
    }
    v.sort_by(f64::total_cmp);
    format!(
        "p50 {:>6.1} µs  p99 {:>6.1} µs  p99.9 {:>6.1} µs  max {:>7.1} µs",
        pct(&v, 0.5),
        pct(&v, 0.99),
        pct(&v, 0.999),
        v.last().copied().unwrap_or(0.0)
    )
}

/// An empty SOGP; `GP_BENCH_NOVELTY_TOL` overrides the default novelty tolerance (1e-6) of the
/// latency runs.
fn sogp(kernel: &SeArdParams, capacity: usize, x: &[f64], y: &[f64]) -> Result<Sogp, GpError> {
    let mut settings = SogpSettings::with_capacity(capacity);
    if let Some(tol) = std::env::var("GP_BENCH_NOVELTY_TOL")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        settings.novelty_tol = tol;
    }
    SogpParams {
        kernel: kernel.clone(),
        settings,
    }
    .empty(Standardizer::fit(x, 4)?, Standardizer::fit(y, 3)?)
}

/// The service's hyperparameter fit (`HyperFitSettings::default()`: 3 restarts, 2000 rows,
/// seed 0) on the training stream, timed, and the held-out nMSE of an exact GP on the first
/// 2000 training rows and of a capacity-200 SOGP on all of them with the fitted
/// hyperparameters.
fn hyper_bench(
    train: &Dataset<'_>,
    x: &[f64],
    y: &[f64],
    xt: &[f64],
    yt: &[f64],
) -> Result<(), GpError> {
    // Before: every restart on all 2000 rows (`screen_rows: 0`, the algorithm before issue
    // 12; `GP_BENCH_SKIP_OLD_HYPER` skips it). After: the default, screened fit.
    let mut variants = vec![("screened (default)", HyperFitSettings::default())];
    if std::env::var_os("GP_BENCH_SKIP_OLD_HYPER").is_none() {
        variants.insert(
            0,
            (
                "all restarts on all rows (screen_rows 0)",
                HyperFitSettings {
                    screen_rows: 0,
                    ..HyperFitSettings::default()
                },
            ),
        );
    }
    for (name, settings) in variants {
        hyper_fit_line(name, &settings, train, x, y, xt, yt)?;
    }
    Ok(())
}

fn hyper_fit_line(
    name: &str,
    settings: &HyperFitSettings,
    train: &Dataset<'_>,
    x: &[f64],
    y: &[f64],
    xt: &[f64],
    yt: &[f64],
) -> Result<(), GpError> {
    let t = Instant::now();
    let fit = fit_hyperparameters(settings, train)?;
    let secs = t.elapsed().as_secs_f64();
    let iters: Vec<String> = fit
        .restarts
        .iter()
        .chain(&fit.refinement)
        .map(|r| format!("{}@{}", r.iterations, r.rows))
        .collect();
    let n_exact = 2000.min(x.len() / 4);
    let exact = ExactGpParams::new(fit.params.clone()).fit(&Dataset::new(
        &x[..n_exact * 4],
        4,
        &y[..n_exact * 3],
        3,
    )?)?;
    let e_nmse = nmse(&exact.predict(xt, PredictOptions::default())?.mean, yt, 3);
    let sparse = SogpParams {
        kernel: fit.params.clone(),
        settings: SogpSettings::with_capacity(200),
    }
    .fit(train)?;
    let s_nmse = nmse(&sparse.predict(xt, PredictOptions::default())?.mean, yt, 3);
    println!(
        "hyperparameter fit, {name}, {} restarts, {} rows: {secs:.2} s, LML {:.1}, \
         iterations@rows {}; held-out nMSE exact GP {e_nmse:.3e}, SOGP cap 200 \
         {s_nmse:.3e}; {:?}",
        settings.restarts,
        fit.rows_used,
        fit.log_marginal_likelihood,
        iters.join(" "),
        fit.params
    );
    Ok(())
}

/// Sorted times (µs) of 1200 runs of a fixed piece of work, a plain 200 × 200 matrix-vector
/// product (about a fifth of the work of one update at 200 BVs): its p50 says how fast this
/// shared machine runs now, and its p99 / p50 how much of a latency tail the machine alone makes.
fn matvec_calibration() -> Vec<f64> {
    let a: Vec<f64> = (0..40_000).map(|i| (i as f64).sin()).collect();
    let v: Vec<f64> = (0..200).map(|i| (i as f64).cos()).collect();
    let mut mv = Vec::new();
    for _ in 0..1200 {
        let t = Instant::now();
        let s: f64 = a
            .chunks_exact(200)
            .map(|row| row.iter().zip(&v).map(|(x, y)| x * y).sum::<f64>())
            .sum();
        std::hint::black_box(s);
        mv.push(t.elapsed().as_secs_f64() * 1e6);
    }
    mv.sort_by(f64::total_cmp);
    mv
}

fn main() -> Result<(), GpError> {
    let excursion: f64 = std::env::var("GP_BENCH_EXCURSION")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1.5);
    let t = Instant::now();
    let (x, y) = wam4(&[1, 2, 3, 4, 5, 6, 7, 8], 12.0, excursion);
    let (xt, yt) = wam4(&[9, 10], 12.0, excursion);
    let (n_train, n_test) = (x.len() / 4, xt.len() / 4);
    // Calibration: the machine is shared, so print its load and the time of a fixed piece of
    // work (again after each control-loop pass).
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let mv = matvec_calibration();
    println!(
        "machine: loadavg {} | 200x200 mat-vec p50 {:.1} µs, p99 {:.1} µs",
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" "),
        pct(&mv, 0.5),
        pct(&mv, 0.99)
    );
    println!(
        "data: 4-joint WAM joint sines (excursion ≤ {excursion} rad), 4 inputs, 3 outputs, \
         {n_train} train / {n_test} held-out rows, recorded in {:.1} s",
        t.elapsed().as_secs_f64()
    );
    let train = Dataset::new(&x, 4, &y, 3)?;

    let t0 = Instant::now();
    let hyper = fit_hyperparameters(
        &HyperFitSettings {
            restarts: 2,
            max_rows: 600,
            max_iter: 80,
            seed: 1,
            ..HyperFitSettings::default()
        },
        &train,
    )?;
    let hyper_s = t0.elapsed().as_secs_f64();
    println!(
        "hyperparameter fit (L-BFGS, 2 starts, 600 rows): {hyper_s:.2} s, {:?}",
        hyper.params
    );
    let k = &hyper.params;
    if std::env::var_os("GP_BENCH_SKIP_HYPER").is_none() {
        hyper_bench(&train, &x, &y, &xt, &yt)?;
    }

    println!("--- SOGP latency (one sample at a time, in-process) ---");
    let mean_var = PredictOptions::default();
    let with_jac = PredictOptions {
        jacobian: true,
        include_noise: false,
    };
    for capacity in [100, 200, 400] {
        let mut gp = sogp(k, capacity, &x, &y)?;
        let mut lat = Vec::with_capacity(n_train);
        let mut kinds = [0usize; 3];
        for (xr, yr) in x.chunks_exact(4).zip(y.chunks_exact(3)) {
            let t = Instant::now();
            let kind = gp.update(xr, yr)?;
            lat.push(t.elapsed().as_secs_f64() * 1e6);
            kinds[kind as usize] += 1;
        }
        println!(
            "cap {capacity:>3}: {} BVs after training; train-stream update {} \
             [added {}, added+deleted {}, projected {}]",
            gp.len(),
            summary(lat),
            kinds[0],
            kinds[1],
            kinds[2]
        );
        // Control loop over the held-out stream: learn a sample, predict the next input. Each
        // sample is flagged if the thread was preempted meanwhile (this machine is shared).
        let (mut ups, mut up, mut upj) = (Lat::default(), Lat::default(), Lat::default());
        let mut by_kind: [Lat; 3] = Default::default();
        // The Jacobian pass runs afterwards on a copy, so that one model's matrices at a time
        // compete for the cache.
        let mut gj = gp.clone();
        for r in 0..n_test - 1 {
            let (xr, yr) = (&xt[r * 4..(r + 1) * 4], &yt[r * 3..(r + 1) * 3]);
            let xn = &xt[(r + 1) * 4..(r + 2) * 4];
            let c0 = preemptions();
            let t = Instant::now();
            let kind = gp.update(xr, yr)?;
            let t1 = Instant::now();
            std::hint::black_box(gp.predict(xn, mean_var)?);
            let t2 = Instant::now();
            let pre = preemptions() != c0;
            let u = (t1 - t).as_secs_f64() * 1e6;
            ups.push(u, pre);
            by_kind[kind as usize].push(u, pre);
            up.push((t2 - t).as_secs_f64() * 1e6, pre);
        }
        // Steps whose update ran the O(B³) refresh (after every `refresh_every` deletions)
        // are kept apart.
        let mut refreshed = Vec::new();
        // The same steps by the deletion-score re-anchoring their update ran (every second
        // update, one index i in turn, O((B − i)²)): none, i < B/4 (the dearest), i ≥ B/4.
        let mut by_anchor: [Vec<f64>; 3] = Default::default();
        for r in 0..n_test - 1 {
            let (xr, yr) = (&xt[r * 4..(r + 1) * 4], &yt[r * 3..(r + 1) * 3]);
            let xn = &xt[(r + 1) * 4..(r + 2) * 4];
            let before = gj.deletions_since_refresh();
            let c0 = preemptions();
            let t = Instant::now();
            gj.update(xr, yr)?;
            std::hint::black_box(gj.predict(xn, with_jac)?);
            let us = t.elapsed().as_secs_f64() * 1e6;
            if gj.deletions_since_refresh() < before {
                refreshed.push(us);
            } else {
                upj.push(us, preemptions() != c0);
                let class = match gj.last_reanchored() {
                    None => 0,
                    Some(i) if i < gj.len() / 4 => 1,
                    Some(_) => 2,
                };
                by_anchor[class].push(us);
            }
        }
        println!(
            "         held-out stream at {} BVs; update: {}",
            gp.len(),
            ups.report()
        );
        for (name, v) in ["added", "added+deleted", "projected"].iter().zip(by_kind) {
            if !v.all.is_empty() {
                println!("           {name:<14} {}", v.report());
            }
        }
        println!("         update + predict(mean,var)  {}", up.report());
        let step_ratio = {
            let mut v = upj.all.clone();
            v.sort_by(f64::total_cmp);
            pct(&v, 0.99) / pct(&v, 0.5)
        };
        println!("         update + predict(+Jacobian) {}", upj.report());
        for (name, v) in ["no re-anchoring", "re-anchor i < B/4", "re-anchor i >= B/4"]
            .iter()
            .zip(by_anchor)
        {
            println!(
                "           {name:<19} ({:>4} steps) {}",
                v.len(),
                summary(v)
            );
        }
        let mv = matvec_calibration();
        println!(
            "         fixed work right after this pass: 200x200 mat-vec p50 {:.1} µs, p99 {:.1} µs \
             (p99/p50 {:.2}; the step's p99/p50 {:.2})",
            pct(&mv, 0.5),
            pct(&mv, 0.99),
            pct(&mv, 0.99) / pct(&mv, 0.5),
            step_ratio
        );
        let mut g = gj.clone();
        let t = Instant::now();
        g.refresh()?;
        println!(
            "         refresh steps in this pass: {} ({}); one refresh at {} BVs takes {:.0} µs \
             (runs after every {} deletions; {} deletions since the last)",
            refreshed.len(),
            summary(refreshed),
            g.len(),
            t.elapsed().as_secs_f64() * 1e6,
            gj.settings().refresh_every,
            gj.deletions_since_refresh()
        );
        let reps = 5;
        let t = Instant::now();
        for _ in 0..reps {
            std::hint::black_box(gp.predict(&xt, mean_var)?);
        }
        let thr = (reps * n_test) as f64 / t.elapsed().as_secs_f64();
        let t = Instant::now();
        for _ in 0..reps {
            std::hint::black_box(gp.predict(&xt, with_jac)?);
        }
        let thr_j = (reps * n_test) as f64 / t.elapsed().as_secs_f64();
        println!(
            "         batch predict {thr:>8.0} rows/s (mean+var), {thr_j:>8.0} rows/s (+Jacobian)"
        );
    }

    println!("--- training time and held-out nMSE (same rows for every model) ---");
    let n_exact = 2000.min(n_train);
    let t = Instant::now();
    let exact = ExactGpParams::new(k.clone()).fit(&Dataset::new(
        &x[..n_exact * 4],
        4,
        &y[..n_exact * 3],
        3,
    )?)?;
    let fit_s = t.elapsed().as_secs_f64();
    let p = exact.predict(&xt, PredictOptions::default())?;
    println!(
        "mantra exact GP, first {n_exact} rows (fixed hyperparameters): fit {fit_s:.3} s, \
         nMSE {:.2e}",
        nmse(&p.mean, &yt, 3)
    );
    for capacity in [50, 100, 200] {
        let t = Instant::now();
        let gp = SogpParams {
            kernel: k.clone(),
            settings: SogpSettings::with_capacity(capacity),
        }
        .fit(&train)?;
        let fit_s = t.elapsed().as_secs_f64();
        let p = gp.predict(&xt, PredictOptions::default())?;
        println!(
            "mantra SOGP cap {capacity:>3}, all {n_train} rows streamed: train {fit_s:.3} s, \
             {} BVs, nMSE {:.2e}",
            gp.len(),
            nmse(&p.mean, &yt, 3)
        );
    }

    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let path = root.join("target/gp_bench_data.json");
    let json = serde_json::json!({
        "n_in": 4, "n_out": 3, "n_exact": n_exact,
        "x_train": x, "y_train": y, "x_test": xt, "y_test": yt,
        "length_scales": k.length_scales,
        "signal_var": k.signal_var,
        "noise_var": k.noise_var,
    });
    std::fs::write(&path, json.to_string()).map_err(|e| GpError::InvalidState {
        reason: e.to_string(),
    })?;
    let py = std::env::var_os("GP_BENCH_PYTHON")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| root.join(".venv/bin/python"));
    let script = root.join("scripts/gp_bench_peers.py");
    if std::env::var_os("GP_BENCH_SKIP_PEERS").is_some()
        || std::env::var_os("GP_BENCH_SKIP_SKLEARN").is_some()
    {
        println!("(peers skipped)");
    } else if py.exists() {
        println!("--- peers on the same rows ({}) ---", py.display());
        match std::process::Command::new(&py)
            .arg(script)
            .arg(&path)
            .status()
        {
            Ok(s) if s.success() => {}
            other => println!("peer script failed: {other:?}"),
        }
    } else {
        println!(
            "(no {}: set GP_BENCH_PYTHON or run scripts/gp_bench_peers.py {} yourself)",
            py.display(),
            path.display()
        );
    }
    Ok(())
}
