//! Benchmark of `bounded` alignment (clarabel, constraint generation) at J = 7 and J = 18 on
//! 30 000 training rows, against cvxpy on the same problems in the same run.
//!
//! ```sh
//! cargo run --release --example constrained_bench
//! MANTRA_BENCH_PYTHON=/path/to/venv/bin/python cargo run --release --example constrained_bench
//! ```
//!
//! Problems: seeded synthetic paired data shaped like the paper's experiments (III-B:
//! D_s = 8, D_t = 7, J = 7; III-A: D_s = 32, D_t = 28, J = 18), every target column bounded to
//! the middle 80% of its unconstrained transferred range (so bounds are active on every
//! column). The data and bounds are written to `target/constrained_bench/`; then
//! `scripts/constrained_bench_cvxpy.py` is run on them with `MANTRA_BENCH_PYTHON` (default
//! `.venv/bin/python`), if it has cvxpy. Not a test.

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
use mantra::align::{
    ColumnBound, ConstraintParams, DirectParams, Method, PairedSlices, SliceSource, fit_direct,
    fit_direct_constrained,
};
use serde_json::json;

const ROWS: usize = 30_000;

fn write_f64(path: &Path, v: &[f64]) -> std::io::Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    for x in v {
        f.write_all(&x.to_le_bytes())?;
    }
    f.flush()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/constrained_bench");
    std::fs::create_dir_all(&dir)?;
    let mut problems = Vec::new();
    println!(
        "bounded alignment, {ROWS} training rows, every target column bounded to the middle 80% \
         of its unconstrained range"
    );
    println!(
        "{:>3} {:>4} {:>4} {:>8} {:>7} {:>6} {:>6} {:>9} {:>9} {:>10} {:>14}",
        "J",
        "Ds",
        "Dt",
        "rows*Dt",
        "bound",
        "rounds",
        "iters",
        "solve_ms",
        "total_ms",
        "max_viol",
        "objective"
    );
    for (j, ds, dt, seed) in [(7usize, 8usize, 7usize, 7u64), (18, 32, 28, 18)] {
        let (s, t) = LatentLinear::new(LatentLinearSpec {
            rows: ROWS,
            source_cols: ds,
            target_cols: dt,
            latent_dim: j + 2,
            noise_sd: 0.1,
            offset: 5.0,
            seed,
        })
        .generate();
        let pair = PairedSlices::new(&s, ds, &t, dt);
        let params = DirectParams::new(j);
        let free = fit_direct(&pair, &params)?;
        let mut out = Vec::new();
        free.transformer()
            .transfer_source(&SliceSource::new(&s, ds), &mut |c| {
                out.extend_from_slice(c);
                Ok(())
            })?;
        let bounds: Vec<ColumnBound> = (0..dt)
            .map(|c| {
                let (lo, hi) = out
                    .chunks_exact(dt)
                    .fold((f64::MAX, f64::MIN), |(a, b), r| (a.min(r[c]), b.max(r[c])));
                ColumnBound {
                    column: c,
                    name: format!("t{c}"),
                    lo: lo + 0.1 * (hi - lo),
                    hi: hi - 0.1 * (hi - lo),
                }
            })
            .collect();
        let cparams = ConstraintParams::bounds(bounds.clone());
        let start = Instant::now();
        let fit = fit_direct_constrained(&pair, &params, Method::Bounded, &cparams)?;
        let total_ms = start.elapsed().as_secs_f64() * 1e3;
        let r = &fit.report;
        println!(
            "{j:>3} {ds:>4} {dt:>4} {:>8} {:>7} {:>6} {:>6} {:>9.1} {:>9.1} {:>10.1e} {:>14.10}",
            ROWS * dt,
            r.constraints,
            r.rounds,
            r.iterations,
            r.solve_ms,
            total_ms,
            r.max_violation,
            r.objective
        );
        let name = format!("j{j}");
        write_f64(&dir.join(format!("{name}_source.f64")), &s)?;
        write_f64(&dir.join(format!("{name}_target.f64")), &t)?;
        problems.push(json!({
            "name": name, "rows": ROWS, "source_cols": ds, "target_cols": dt, "latent_dim": j,
            "bounds": bounds.iter().map(|b| json!({"column": b.column, "lo": b.lo, "hi": b.hi}))
                .collect::<Vec<_>>(),
            "tolerance": cparams.solver.tolerance,
            "add_per_round": cparams.solver.add_per_round,
            "mantra": {
                "objective": r.objective, "unconstrained_objective": r.unconstrained_objective,
                "constraints": r.constraints, "rounds": r.rounds, "iterations": r.iterations,
                "solve_ms": r.solve_ms, "total_ms": total_ms, "max_violation": r.max_violation,
            },
        }));
    }
    let spec = dir.join("problems.json");
    std::fs::write(&spec, serde_json::to_string_pretty(&problems)?)?;

    let py = std::env::var("MANTRA_BENCH_PYTHON").unwrap_or_else(|_| {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join(".venv/bin/python")
            .display()
            .to_string()
    });
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/constrained_bench_cvxpy.py");
    println!("\ncvxpy on the same problems ({py}):");
    match std::process::Command::new(&py)
        .arg(&script)
        .arg(&spec)
        .status()
    {
        Ok(status) if status.success() => {}
        Ok(status) => println!("(the cvxpy script failed: {status})"),
        Err(e) => println!(
            "(no cvxpy figures: cannot run {py}: {e}; set MANTRA_BENCH_PYTHON to a python with \
             cvxpy)"
        ),
    }
    Ok(())
}
