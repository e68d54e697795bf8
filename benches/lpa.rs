//! LPA against the direct fit on the same data, side by side in one run (issue 27's
//! performance targets): fit time on 200 000 paired rows, 32 source → 28 target columns, at
//! K = 8 (J = 12), and transfer throughput of the fitted maps.
//!
//! `cargo bench --bench lpa`. Rounds alternate direct and LPA so both see the same machine
//! load; the medians' ratio is the figure. The LPA fit is timed without and with its held-out
//! fit (the default `holdout_fraction` 0.2 refits on the first 80 % of the rows).

use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
use mantra::align::{Clusters, DirectParams, LpaParams, PairedSlices, fit_direct, fit_lpa};
use mantra::work::Work;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let (n, ds, dt, j, k) = (200_000, 32, 28, 12, 8);
    let spec = LatentLinearSpec {
        rows: n,
        source_cols: ds,
        target_cols: dt,
        latent_dim: 16,
        noise_sd: 0.05,
        offset: 1.0,
        seed: 3,
    };
    let (s, t) = LatentLinear::new(spec).generate();
    let data = PairedSlices::new(&s, ds, &t, dt);
    let rounds = 5;
    let (mut direct_s, mut lpa_s, mut lpa_held_s) = (Vec::new(), Vec::new(), Vec::new());
    let (mut direct_model, mut lpa_model) = (None, None);
    for _ in 0..rounds {
        let t0 = Instant::now();
        direct_model = Some(fit_direct(&data, &DirectParams::new(j)).unwrap());
        direct_s.push(t0.elapsed().as_secs_f64());
        let mut p = LpaParams::new(Clusters::Fixed(k), j);
        p.holdout = None;
        let t0 = Instant::now();
        lpa_model = Some(fit_lpa(&data, &p, &Work::none()).unwrap());
        lpa_s.push(t0.elapsed().as_secs_f64());
        p.holdout = Some(0.2);
        let t0 = Instant::now();
        fit_lpa(&data, &p, &Work::none()).unwrap();
        lpa_held_s.push(t0.elapsed().as_secs_f64());
    }
    let (d, l, lh) = (median(direct_s), median(lpa_s), median(lpa_held_s));
    println!("fit {n} x {ds} -> {dt}, J = {j}, K = {k} (median of {rounds} rounds)");
    println!("  direct                 {:8.3} s", d);
    println!("  lpa, no held-out       {:8.3} s   ratio {:.2}", l, l / d);
    println!(
        "  lpa, held-out 0.2      {:8.3} s   ratio {:.2}",
        lh,
        lh / d
    );

    let (direct_model, lpa_model) = (direct_model.unwrap(), lpa_model.unwrap());
    let (td, tl) = (direct_model.transformer(), lpa_model.transformer());
    let chunk = 16_384 * ds;
    let (mut lin, mut loc) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        let t0 = Instant::now();
        for c in s.chunks(chunk) {
            std::hint::black_box(td.transfer_chunk(c).unwrap());
        }
        lin.push(t0.elapsed().as_secs_f64());
        let t0 = Instant::now();
        for c in s.chunks(chunk) {
            std::hint::black_box(tl.transfer_chunk(c).unwrap());
        }
        loc.push(t0.elapsed().as_secs_f64());
    }
    let (a, b) = (median(lin), median(loc));
    println!("transfer {n} rows (chunks of 16 384)");
    println!("  linear   {:8.1} Mrows/s", n as f64 / a / 1e6);
    println!(
        "  lpa      {:8.1} Mrows/s   time ratio {:.2}",
        n as f64 / b / 1e6,
        b / a
    );
    let r = &lpa_model.local.as_ref().unwrap().report;
    println!(
        "  (lpa clusters {:?}, EM {} iterations on {} rows)",
        r.cluster_rows, r.em_iterations, r.mixture_rows
    );
}
