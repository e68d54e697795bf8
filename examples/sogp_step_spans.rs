//! The sparse GP's control-loop steps with their start and end on the system's monotonic
//! clock (not a test; Linux): `cargo run --release --example sogp_step_spans > spans.txt`.
//!
//! The model and data are those of `gp_bench` (capacity 200, trained on the 4-joint WAM
//! recordings with the hyperparameters of its screened fit); each of 40 passes over the
//! held-out stream starts from the trained model and runs update + predict with the
//! Jacobian, as the control loop of `gp_bench` does. One line per step: `start_ns end_ns`
//! (CLOCK_MONOTONIC), so the steps can be matched with `perf record -k CLOCK_MONOTONIC`
//! events: `scripts/sogp_step_interrupts.sh` does that for the interrupts the guest kernel
//! took on the CPU the steps ran on.

use mantra::gp::*;
#[path = "common/wam4.rs"]
mod wam4;
use wam4::wam4;

#[cfg(target_os = "linux")]
fn monotonic_ns() -> i64 {
    #[repr(C)]
    struct Timespec {
        sec: i64,
        nsec: i64,
    }
    unsafe extern "C" {
        fn clock_gettime(clock: i32, ts: *mut Timespec) -> i32;
    }
    const CLOCK_MONOTONIC: i32 = 1;
    let mut ts = Timespec { sec: 0, nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec (two 64-bit fields on 64-bit Linux).
    let rc = unsafe { clock_gettime(CLOCK_MONOTONIC, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_MONOTONIC)");
    ts.sec * 1_000_000_000 + ts.nsec
}

#[cfg(all(target_os = "linux", target_pointer_width = "64"))]
fn main() -> Result<(), GpError> {
    let (x, y) = wam4(&[1, 2, 3, 4, 5, 6, 7, 8], 12.0, 1.5);
    let (xt, yt) = wam4(&[9, 10], 12.0, 1.5);
    // The screened hyperparameter fit of `gp_bench` on these rows (LML 32898.0).
    let kernel = SeArdParams {
        signal_var: 8.026516741225832,
        length_scales: vec![
            3.7116535641122934,
            2.516008977635135,
            4.900484210079256,
            5.670099103124518,
        ],
        noise_var: 1e-6,
    };
    let train = Dataset::new(&x, 4, &y, 3)?;
    let trained = SogpParams {
        kernel,
        settings: SogpSettings::with_capacity(200),
    }
    .fit(&train)?;
    let with_jac = PredictOptions {
        jacobian: true,
        include_noise: false,
    };
    let n_test = xt.len() / 4;
    let mut spans = Vec::with_capacity(40 * n_test);
    for _ in 0..40 {
        let mut gp = trained.clone();
        for r in 0..n_test - 1 {
            let (xr, yr) = (&xt[r * 4..(r + 1) * 4], &yt[r * 3..(r + 1) * 3]);
            let xn = &xt[(r + 1) * 4..(r + 2) * 4];
            let t0 = monotonic_ns();
            gp.update(xr, yr)?;
            std::hint::black_box(gp.predict(xn, with_jac)?);
            spans.push((t0, monotonic_ns()));
        }
    }
    let mut out = String::with_capacity(spans.len() * 40);
    for (a, b) in spans {
        out.push_str(&format!("{a} {b}\n"));
    }
    print!("{out}");
    Ok(())
}

#[cfg(not(all(target_os = "linux", target_pointer_width = "64")))]
fn main() {
    eprintln!("sogp_step_spans reads CLOCK_MONOTONIC through 64-bit Linux's clock_gettime");
}
