//! A SARCOS-shaped inverse-dynamics benchmark of the GP models (not a test):
//! `cargo run --release --example sarcos_bench`.
//!
//! **Data** (generated here, seeded; nothing is committed but this generator): the simulated
//! 7-DoF Barrett WAM (`robot::wam()`) driven through its whole joint range by sums of sines.
//! Joint j follows q_j(t) = c_j + Σ_k a_jk sin(ω_jk t + φ_jk), five terms with periods of
//! 3 to 30 s, c_j the middle of the joint's range and Σ_k |a_jk| = 0.9 of its half range, so
//! every joint sweeps 90 % of its range. q̇ and q̈ are the exact derivatives, τ = RNEA(q, q̇, q̈)
//! (rigid body, gravity and viscous friction). Rows are drawn at uniform random times of one
//! 20-minute run (as SARCOS's test rows come from the same run as its training rows), 44 484
//! for training and 4 449 for testing, inputs (q, q̇, q̈) (21 columns), outputs τ (7 columns).
//! Measurement noise: Gaussian, 5 % of each torque's standard deviation on the training rows'
//! targets (so an SMSE floor of 0.0025), and 1 % of each input's standard deviation on the
//! inputs of both sets.
//!
//! **Models**, side by side in one run (one-row predict p99 with variance over 2 000 test
//! rows, each timed alone):
//! * `sgpr` at M = 250, 500, 750, 1000 on all 44 484 rows, 7 torques with shared
//!   hyperparameters;
//! * the exact GP on 5 000 rows (hyperparameters by the service's default fit: 3 restarts on
//!   2 000 rows);
//! * `sogp` (capacity 1 000, the exact GP's hyperparameters);
//! * the peer, `benches/sgpr_peer.py` (GPyTorch's SGPR), on the same rows written to
//!   `target/sarcos/`, run with `$SARCOS_PEER_PYTHON` when it is set.
//!
//! `SARCOS_MODELS` (comma-separated among sgpr250, sgpr500, sgpr750, sgpr1000, exact, sogp) picks
//! models; `SARCOS_MAX_ITER` sets the sgpr fits' L-BFGS iterations on every row (default the
//! service's, 40, after up to 200 on a 10 000-row sample).
//! `SARCOS_STREAM_1M=1` instead fits sgpr (M = 250, 20 iterations) on one million generated
//! rows read chunk by chunk and never held in memory, and prints the process's peak resident
//! memory (VmHWM); `SARCOS_STREAM_ROWS` sets another number of rows.

use std::time::Instant;

use mantra::gp::*;
use mantra::robot::{Chain, wam};
use mantra::work::Work;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

const TRAIN: usize = 44_484;
const TEST: usize = 4_449;
const DURATION_S: f64 = 1200.0;

/// One sine term: (amplitude, ω, φ).
type Sine = (f64, f64, f64);

/// The sums of sines of every joint: (centre, its terms).
struct Excitation {
    joints: Vec<(f64, Vec<Sine>)>,
}

impl Excitation {
    fn new(chain: &Chain, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (lo, hi) = (chain.lower_limits(), chain.upper_limits());
        let joints = lo
            .iter()
            .zip(&hi)
            .map(|(l, h)| {
                let (c, half) = (0.5 * (l + h), 0.5 * (h - l));
                let raw: Vec<f64> = (0..5).map(|_| rng.random_range(0.2..1.0)).collect();
                let total: f64 = raw.iter().sum();
                let terms = raw
                    .iter()
                    .map(|w| {
                        let period = rng.random_range(3.0..30.0);
                        (
                            0.9 * half * w / total,
                            2.0 * std::f64::consts::PI / period,
                            rng.random_range(0.0..2.0 * std::f64::consts::PI),
                        )
                    })
                    .collect();
                (c, terms)
            })
            .collect();
        Self { joints }
    }

    /// (q, q̇, q̈) at time t.
    fn at(&self, t: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut q = Vec::with_capacity(self.joints.len());
        let mut qd = Vec::with_capacity(self.joints.len());
        let mut qdd = Vec::with_capacity(self.joints.len());
        for (c, terms) in &self.joints {
            let (mut a, mut b, mut cc) = (*c, 0.0, 0.0);
            for (amp, w, phi) in terms {
                let arg = w * t + phi;
                a += amp * arg.sin();
                b += amp * w * arg.cos();
                cc -= amp * w * w * arg.sin();
            }
            q.push(a);
            qd.push(b);
            qdd.push(cc);
        }
        (q, qd, qdd)
    }
}

/// `rows` noise-free rows (21 inputs, 7 torques) at seeded uniform random times.
fn rows(chain: &Chain, ex: &Excitation, rows: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut x, mut y) = (Vec::with_capacity(rows * 21), Vec::with_capacity(rows * 7));
    for _ in 0..rows {
        let t = rng.random_range(0.0..DURATION_S);
        let (q, qd, qdd) = ex.at(t);
        let tau = chain.rnea(&q, &qd, &qdd).expect("7 joints");
        x.extend(q.iter().chain(&qd).chain(&qdd));
        y.extend(tau);
    }
    (x, y)
}

fn column_sd(data: &[f64], w: usize) -> Vec<f64> {
    let n = (data.len() / w) as f64;
    (0..w)
        .map(|j| {
            let col = data.iter().skip(j).step_by(w);
            let mean = col.clone().sum::<f64>() / n;
            (col.map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt()
        })
        .collect()
}

fn add_noise(data: &mut [f64], w: usize, sd: &[f64], frac: f64, rng: &mut ChaCha8Rng) {
    for row in data.chunks_exact_mut(w) {
        for (v, s) in row.iter_mut().zip(sd) {
            let e: f64 = rng.sample(StandardNormal);
            *v += frac * s * e;
        }
    }
}

struct Sets {
    x: Vec<f64>,
    y: Vec<f64>,
    tx: Vec<f64>,
    ty: Vec<f64>,
}

fn generate() -> Sets {
    let chain = wam();
    let ex = Excitation::new(&chain, 44_484);
    let (mut x, mut y) = rows(&chain, &ex, TRAIN, 1);
    let (mut tx, ty) = rows(&chain, &ex, TEST, 2);
    let (sx, sy) = (column_sd(&x, 21), column_sd(&y, 7));
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    add_noise(&mut y, 7, &sy, 0.05, &mut rng);
    add_noise(&mut x, 21, &sx, 0.01, &mut rng);
    add_noise(&mut tx, 21, &sx, 0.01, &mut rng);
    Sets { x, y, tx, ty }
}

/// Per-joint SMSE: test MSE over the test targets' variance.
fn smse(pred: &[f64], truth: &[f64]) -> Vec<f64> {
    let var = column_sd(truth, 7);
    (0..7)
        .map(|j| {
            let n = truth.len() / 7;
            let mse = (0..n)
                .map(|i| (pred[i * 7 + j] - truth[i * 7 + j]).powi(2))
                .sum::<f64>()
                / n as f64;
            mse / (var[j] * var[j])
        })
        .collect()
}

/// p99 (µs) of one-row predict with variance over the first 2 000 test rows.
fn predict_p99(model: &dyn Regressor, tx: &[f64]) -> f64 {
    let mut lat: Vec<f64> = tx
        .chunks_exact(21)
        .take(2000)
        .map(|row| {
            let t = Instant::now();
            let p = model.predict(row, PredictOptions::default()).unwrap();
            std::hint::black_box(p);
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    lat.sort_by(f64::total_cmp);
    lat[(lat.len() * 99) / 100]
}

fn report(name: &str, seconds: f64, model: &dyn Regressor, sets: &Sets, extra: &str) {
    let pred = model.predict(&sets.tx, PredictOptions::default()).unwrap();
    let s = smse(&pred.mean, &sets.ty);
    let mean = s.iter().sum::<f64>() / 7.0;
    let p99 = predict_p99(model, &sets.tx);
    let joints: Vec<String> = s.iter().map(|v| format!("{v:.4}")).collect();
    println!(
        "| {name:<16} | {seconds:>8.1} | {mean:.4} | {} | {p99:>7.1} | {extra} |",
        joints.join(" ")
    );
}

fn write_csv(path: &std::path::Path, x: &[f64], y: &[f64]) {
    use std::io::Write;
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    for (a, b) in x.chunks_exact(21).zip(y.chunks_exact(7)) {
        let cells: Vec<String> = a.iter().chain(b).map(|v| format!("{v:e}")).collect();
        writeln!(f, "{}", cells.join(",")).unwrap();
    }
}

fn vm_hwm_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        })
        .unwrap_or(0)
}

/// One million rows generated chunk by chunk from the same excitation, never stored.
struct Generated {
    chain: Chain,
    ex: Excitation,
    chunk: usize,
    chunks: usize,
}

impl RowChunks for Generated {
    fn n_in(&self) -> usize {
        21
    }
    fn n_out(&self) -> usize {
        7
    }
    fn chunks(&self) -> usize {
        self.chunks
    }
    fn read(&self, i: usize, x: &mut Vec<f64>, y: &mut Vec<f64>) -> Result<(), GpError> {
        let (a, b) = rows(&self.chain, &self.ex, self.chunk, 1000 + i as u64);
        *x = a;
        *y = b;
        Ok(())
    }
}

fn stream_1m() {
    // `SARCOS_STREAM_ROWS` changes the million, to see whether the peak grows with the rows.
    let rows: usize = std::env::var("SARCOS_STREAM_ROWS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1_000_000);
    let source = Generated {
        chain: wam(),
        ex: Excitation::new(&wam(), 44_484),
        chunk: 4096,
        chunks: rows.div_ceil(4096).max(1),
    };
    let before = vm_hwm_kib();
    let t = Instant::now();
    let fit = fit_sgpr(
        &SgprSettings {
            inducing: 250,
            max_iter: 20,
            chunk_rows: 4096,
            ..SgprSettings::default()
        },
        &source,
        &Work::none(),
    )
    .unwrap();
    println!(
        "sgpr M=250 on {} streamed rows: {:.1} s, {} iterations ({}), bound {:.6e}; VmHWM {} MiB \
         before the fit, {} MiB after (the rows alone would take {} MiB)",
        fit.rows,
        t.elapsed().as_secs_f64(),
        fit.iterations,
        fit.stop.name(),
        fit.bound,
        before / 1024,
        vm_hwm_kib() / 1024,
        fit.rows * 28 * 8 / (1 << 20)
    );
}

/// [`fit_hyperparameters_with`] that prints, on stderr, when each stage of the fit began
/// (from its progress messages) and how each restart and refinement stage ended.
fn traced_fit(settings: &HyperFitSettings, data: &Dataset<'_>) -> mantra::gp::HyperFit {
    let work = Work::tracked();
    let t = Instant::now();
    let done = std::sync::atomic::AtomicBool::new(false);
    let fit = std::thread::scope(|s| {
        s.spawn(|| {
            let mut stage = String::new();
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                if let Some(r) = work.latest() {
                    let head = r
                        .message
                        .split(", evaluation")
                        .next()
                        .unwrap_or("")
                        .to_string();
                    if head != stage {
                        eprintln!("  {:7.2} s  {head}", t.elapsed().as_secs_f64());
                        stage = head;
                    }
                }
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
        });
        let fit = fit_hyperparameters_with(settings, data, &work).unwrap();
        done.store(true, std::sync::atomic::Ordering::Relaxed);
        fit
    });
    eprintln!("  {:7.2} s  done", t.elapsed().as_secs_f64());
    eprintln!(
        "    ell {:?} sf2 {:.3e} sn2 {:.3e}",
        fit.params
            .length_scales
            .iter()
            .map(|l| format!("{l:.3}"))
            .collect::<Vec<_>>(),
        fit.params.signal_var,
        fit.params.noise_var
    );
    for o in fit.restarts.iter().chain(&fit.refinement) {
        eprintln!(
            "    {} rows: {} it, {}, LML {:.1}",
            o.rows,
            o.iterations,
            o.stop.name(),
            o.log_marginal_likelihood
        );
    }
    fit
}

/// The exact GP's hyperparameters on 3 000 training rows and one torque (`SARCOS_HYPER=J`,
/// the torque's index 0..=6), held out on the 4 449 test rows: the default fit (3 restarts on
/// 2 000 rows), the fit on all 3 000 rows, and the kernel of an sgpr fit on all 3 000 rows
/// (M = `SARCOS_HYPER_M`, default 300), each frozen into the exact GP on all 3 000 rows.
/// `SARCOS_HYPER_GRID=rows:iterations[:restarts[:screen_rows]],...` instead scores one exact
/// fit per entry (e.g. `1000:300,2000:50`). Every fit prints on stderr when each of its
/// stages began and how each restart and refinement stage ended (iterations, stop reason).
fn hyper_comparison(sets: &Sets, joint: usize) {
    let n = 3000;
    let x = &sets.x[..n * 21];
    let y: Vec<f64> = sets.y[..n * 7]
        .iter()
        .skip(joint)
        .step_by(7)
        .copied()
        .collect();
    let ty: Vec<f64> = sets.ty.iter().skip(joint).step_by(7).copied().collect();
    let data = Dataset::new(x, 21, &y, 1).unwrap();
    let score = |name: &str, kernel: SeArdParams, secs: f64, extra: String| {
        let exact = ExactGpParams::new(kernel).fit(&data).unwrap();
        let pred = exact.predict(&sets.tx, PredictOptions::default()).unwrap();
        let var = column_sd(&ty, 1)[0].powi(2);
        let mse = pred
            .mean
            .iter()
            .zip(&ty)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            / ty.len() as f64;
        println!("| {name:<28} | {secs:>7.1} | {:.6} | {extra} |", mse / var);
    };
    println!("torque {} on {n} rows, 21 inputs:", joint + 1);
    println!("| hyperparameters              | fit s   | SMSE   | fit |");
    println!("|------------------------------|--------:|-------:|-----|");
    if let Ok(grid) = std::env::var("SARCOS_HYPER_GRID") {
        for cell in grid.split(',') {
            let v: Vec<usize> = cell.split(':').map(|x| x.parse().unwrap()).collect();
            let settings = HyperFitSettings {
                max_rows: v[0],
                max_iter: v[1],
                restarts: v.get(2).copied().unwrap_or(3),
                screen_rows: v.get(3).copied().unwrap_or(500),
                ..HyperFitSettings::default()
            };
            let t = Instant::now();
            let fit = traced_fit(&settings, &data);
            score(
                &format!("grid {cell}"),
                fit.params.clone(),
                t.elapsed().as_secs_f64(),
                format!("LML {:.1}", fit.log_marginal_likelihood),
            );
        }
        return;
    }
    let t = Instant::now();
    let fit = traced_fit(&HyperFitSettings::default(), &data);
    score(
        "exact fit, 2000 rows (default)",
        fit.params.clone(),
        t.elapsed().as_secs_f64(),
        format!("LML {:.1}", fit.log_marginal_likelihood),
    );
    let t = Instant::now();
    let all = HyperFitSettings {
        max_rows: n,
        ..HyperFitSettings::default()
    };
    let fit = traced_fit(&all, &data);
    score(
        "exact fit, all 3000 rows",
        fit.params.clone(),
        t.elapsed().as_secs_f64(),
        format!("LML {:.1}", fit.log_marginal_likelihood),
    );
    let m: usize = std::env::var("SARCOS_HYPER_M")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300);
    for optimize_inducing in [false, true] {
        let t = Instant::now();
        let fit = fit_sgpr(
            &SgprSettings {
                inducing: m,
                optimize_inducing,
                max_iter: 200,
                ..SgprSettings::default()
            },
            &DatasetChunks::new(&data, 1024),
            &Work::none(),
        )
        .unwrap();
        score(
            &format!(
                "sgpr bound, M={m}, Z {}",
                if optimize_inducing {
                    "fitted"
                } else {
                    "k-means"
                }
            ),
            fit.model.kernel().clone(),
            t.elapsed().as_secs_f64(),
            format!("{} it, {}", fit.iterations, fit.stop.name()),
        );
    }
}

fn main() {
    if std::env::var_os("SARCOS_STREAM_1M").is_some() {
        stream_1m();
        return;
    }
    if let Some(j) = std::env::var("SARCOS_HYPER")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        hyper_comparison(&generate(), j);
        return;
    }
    let models: Vec<String> = std::env::var("SARCOS_MODELS")
        .unwrap_or_else(|_| "sgpr250,sgpr500,sgpr750,sgpr1000,exact,sogp".into())
        .split(',')
        .map(|s| s.trim().to_string())
        .collect();
    let max_iter: usize = std::env::var("SARCOS_MAX_ITER")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(SgprSettings::default().max_iter);
    let t = Instant::now();
    let sets = generate();
    println!(
        "generated {TRAIN} training and {TEST} test rows (21 inputs, 7 torques) in {:.1} s; {} cores",
        t.elapsed().as_secs_f64(),
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    let dir = std::path::Path::new("target/sarcos");
    std::fs::create_dir_all(dir).unwrap();
    write_csv(&dir.join("train.csv"), &sets.x, &sets.y);
    write_csv(&dir.join("test.csv"), &sets.tx, &sets.ty);
    println!();
    println!(
        "| model            | train s  | SMSE   | per-joint SMSE (τ1 … τ7)                         | p99 µs  | fit |"
    );
    println!(
        "|------------------|---------:|-------:|--------------------------------------------------|--------:|-----|"
    );
    let data = Dataset::new(&sets.x, 21, &sets.y, 7).unwrap();
    for m in [250usize, 500, 750, 1000] {
        if !models.iter().any(|s| *s == format!("sgpr{m}")) {
            continue;
        }
        let t = Instant::now();
        let fit = fit_sgpr(
            &SgprSettings {
                inducing: m,
                max_iter,
                ..SgprSettings::default()
            },
            &DatasetChunks::new(&data, 2048),
            &Work::none(),
        )
        .unwrap();
        let secs = t.elapsed().as_secs_f64();
        let extra = format!(
            "{} it on {} sample rows, then {} it on all, {}, {} evals, bound/(nP) {:.4}{}",
            fit.sample_iterations,
            fit.sample_rows,
            fit.iterations,
            fit.stop.name(),
            fit.evaluations,
            fit.bound / (fit.rows * 7) as f64,
            if fit.at_bounds.is_empty() {
                String::new()
            } else {
                format!(", at bounds: {}", fit.at_bounds.join("; "))
            }
        );
        report(&format!("sgpr M={m}"), secs, &fit.model, &sets, &extra);
    }
    let need_exact = models.iter().any(|s| s == "exact" || s == "sogp");
    if need_exact {
        let t = Instant::now();
        let hyper = fit_hyperparameters(&HyperFitSettings::default(), &data).unwrap();
        let hyper_s = t.elapsed().as_secs_f64();
        if models.iter().any(|s| s == "exact") {
            let t = Instant::now();
            let sub = Dataset::new(&sets.x[..5000 * 21], 21, &sets.y[..5000 * 7], 7).unwrap();
            let exact = ExactGpParams::new(hyper.params.clone()).fit(&sub).unwrap();
            let secs = hyper_s + t.elapsed().as_secs_f64();
            report(
                "exact 5000 rows",
                secs,
                &exact,
                &sets,
                &format!("hyper fit {hyper_s:.1} s on 2000 rows"),
            );
        }
        if models.iter().any(|s| s == "sogp") {
            let t = Instant::now();
            let sogp = SogpParams {
                kernel: hyper.params.clone(),
                settings: SogpSettings::with_capacity(1000),
            }
            .fit(&data)
            .unwrap();
            let secs = hyper_s + t.elapsed().as_secs_f64();
            report(
                "sogp cap 1000",
                secs,
                &sogp,
                &sets,
                &format!("{} BVs, hyper fit {hyper_s:.1} s", sogp.len()),
            );
        }
    }
    if let Some(py) = std::env::var_os("SARCOS_PEER_PYTHON") {
        let status = std::process::Command::new(py)
            .arg("benches/sgpr_peer.py")
            .arg(dir)
            .status();
        if !matches!(status, Ok(s) if s.success()) {
            println!("the peer did not run: {status:?}");
        }
    }
}
