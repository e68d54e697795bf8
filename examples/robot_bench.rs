//! Benchmark (not a test): ns per RNEA / forward-dynamics call for both arms, and wall time to
//! simulate and record 60 s at 500 Hz. Run with `cargo run --release --example robot_bench`;
//! compare with `scripts/robot_bench_pinocchio.py` on the same URDFs.
use mantra::robot::{
    Chain, RecordConfig, Task, master, master_start_posture, master_trefoil, record, wam,
    wam_start_posture, wam_trefoil,
};
use std::hint::black_box;
use std::time::Instant;

fn states(n: usize, count: usize) -> Vec<(Vec<f64>, Vec<f64>, Vec<f64>)> {
    (0..count)
        .map(|k| {
            let f = |s: f64| -> Vec<f64> {
                (0..n)
                    .map(|i| (s * (k as f64 + 1.0) + 1.3 * i as f64).sin())
                    .collect()
            };
            (f(0.7), f(1.1), f(1.9))
        })
        .collect()
}

fn per_call_ns(calls: usize, mut f: impl FnMut(usize)) -> f64 {
    for i in 0..calls / 10 {
        f(i);
    }
    let t0 = Instant::now();
    for i in 0..calls {
        f(i);
    }
    t0.elapsed().as_nanos() as f64 / calls as f64
}

fn bench_arm(chain: &Chain) -> Result<(), Box<dyn std::error::Error>> {
    let xs = states(chain.dof(), 64);
    let calls = 200_000;
    let rnea = per_call_ns(calls, |i| {
        let (q, v, a) = &xs[i % xs.len()];
        black_box(chain.rnea(q, v, a).ok());
    });
    let taus: Vec<Vec<f64>> = xs
        .iter()
        .map(|(q, v, a)| chain.rnea(q, v, a))
        .collect::<Result<_, _>>()?;
    let fd = per_call_ns(calls / 4, |i| {
        let (q, v, _) = &xs[i % xs.len()];
        black_box(chain.forward_dynamics(q, v, &taus[i % xs.len()]).ok());
    });
    let mm = per_call_ns(calls / 4, |i| {
        black_box(chain.mass_matrix(&xs[i % xs.len()].0).ok());
    });
    println!(
        "{:>7} (n={}): rnea {:7.0} ns   mass_matrix {:7.0} ns   forward_dynamics {:7.0} ns",
        chain.name,
        chain.dof(),
        rnea,
        mm,
        fd
    );
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let (w, m) = (wam(), master());
    bench_arm(&w)?;
    bench_arm(&m)?;
    for (chain, q0, is_wam) in [
        (&w, wam_start_posture(), true),
        (&m, master_start_posture(), false),
    ] {
        let tr = if is_wam {
            wam_trefoil(chain, &q0)?
        } else {
            master_trefoil(chain, &q0)?
        };
        let mut cfg = RecordConfig::new(60.0, 500.0, q0);
        for substeps in [4, 10] {
            cfg.substeps = substeps;
            let t0 = Instant::now();
            let rec = record(chain, &Task::Trefoil(tr.clone()), &cfg, |_| {})?;
            println!(
                "{:>7}: record 60 s at 500 Hz, {substeps:>2} RK4 substeps: {:6.3} s wall ({} rows, rmse {:.2e} m)",
                chain.name,
                t0.elapsed().as_secs_f64(),
                rec.rows,
                rec.rmse
            );
        }
    }
    Ok(())
}
