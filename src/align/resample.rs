//! Cubic-spline resampling onto a rate or onto another time grid.
//!
//! # Math
//!
//! Every column except the time column is interpolated by a cubic spline with **not-a-knot**
//! end conditions (the third derivative is continuous at the second and the second-to-last
//! knots). A not-a-knot spline through samples of a cubic polynomial is that polynomial, so
//! cubics are reproduced exactly (to rounding). With second derivatives `M_i` and
//! `h_i = x_{i+1} − x_i`, the interior equations
//! `h_{i−1} M_{i−1} + 2(h_{i−1} + h_i) M_i + h_i M_{i+1} = 6(Δ_i − Δ_{i−1})` plus the two
//! not-a-knot equations are reduced to a diagonally dominant tridiagonal system in
//! `M_1 … M_{n−2}` (eliminating `M_0` and `M_{n−1}`), solved once for all columns (Thomas);
//! the spline is the crate's one, [`crate::linalg::spline`].
//!
//! # Rules
//!
//! * Time must be strictly increasing; at least 4 samples are needed.
//! * `Grid::Rate(r)`: times `t_0 + k / r` for `k = 0, 1, …` while `≤ t_end`.
//! * Two data sets go onto one grid with [`rate_grid`] over the overlap of their time ranges
//!   (then `Grid::Times`): equal times, equal row counts.
//! * Input rows outside the output's span are counted at each end (`rows_before`,
//!   `rows_after`): a grid that stops short of the last sample says so.
//! * `Grid::Times(g)`: `g` must be non-decreasing; times outside `[t_0, t_end]` are dropped
//!   (the grid is **clipped to the overlap**, never extrapolated); the number dropped is
//!   reported. An empty overlap is an error.
//! * The output has the same columns; its time column holds the grid times.
//! * The input is held in memory (a spline is a global fit), `O(N·D)`.
//! * The output size is computed **before** anything is allocated, in `f64` (so a rate of
//!   1e12 Hz or times of 1e300 cannot overflow an integer), and checked against the caller's
//!   `max_values` ([`resample_limited`]; [`resample`] uses [`DEFAULT_MAX_VALUES`]).
//! * Time steps so small that the spline's second derivatives (`~ |y| / h²`) would overflow are
//!   refused up front ([`AlignError::TimeStepTooSmall`]); any other non-finite spline value from
//!   finite data is reported as [`AlignError::SplineNonFinite`], never as bad data.

use super::error::{AlignError, Result, Side};
use super::pca::check_chunk;
use crate::linalg::spline::NotAKnot;

/// The grid to resample onto.
#[derive(Debug, Clone, PartialEq)]
pub enum Grid {
    /// A sample rate in Hz (per time unit), starting at the first sample time.
    Rate(f64),
    /// Explicit times (non-decreasing).
    Times(Vec<f64>),
}

/// Resampled rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Resampled {
    /// Row-major `rows × cols`.
    pub data: Vec<f64>,
    pub rows: usize,
    pub cols: usize,
    /// Requested grid times dropped because they lay outside the data's time range.
    pub clipped: usize,
    /// Input rows before the output's first time (not covered by the output grid).
    pub rows_before: usize,
    /// Input rows after the output's last time.
    pub rows_after: usize,
}

/// Output limit of [`resample`]: 2²⁷ values (1 GiB of `f64`).
pub const DEFAULT_MAX_VALUES: u64 = 1 << 27;

/// Largest `24 · max|y| / h_min²` accepted (a margin below `f64::MAX` for the spline's sums).
const SPLINE_MAGNITUDE_LIMIT: f64 = 1e300;

/// [`resample_limited`] with the limit [`DEFAULT_MAX_VALUES`].
pub fn resample(data: &[f64], cols: usize, time_col: usize, grid: &Grid) -> Result<Resampled> {
    resample_limited(data, cols, time_col, grid, DEFAULT_MAX_VALUES)
}

/// Resamples row-major `data` (`cols` columns, time in column `time_col`) onto `grid`, refusing
/// (before allocating it) an output of more than `max_values` values
/// ([`AlignError::GridTooLarge`], naming `rate_hz` or `grid`).
pub fn resample_limited(
    data: &[f64],
    cols: usize,
    time_col: usize,
    grid: &Grid,
    max_values: u64,
) -> Result<Resampled> {
    if time_col >= cols {
        return Err(AlignError::BadTimeColumn {
            index: time_col,
            cols,
        });
    }
    let n = check_chunk(data, cols, Side::Source)?;
    let t: Vec<f64> = (0..n).map(|i| data[i * cols + time_col]).collect();
    let (t0, t1) = time_span(&t)?;
    check_time_steps(data, cols, time_col, &t)?;
    let too_large = |field: &'static str, rows: f64| AlignError::GridTooLarge {
        field,
        // `as` saturates: ∞ and anything above u64::MAX become u64::MAX.
        rows: rows as u64,
        cols,
        max_values,
    };
    let (times, clipped) = match grid {
        Grid::Rate(r) => {
            if !(r.is_finite() && *r > 0.0) {
                return Err(AlignError::InvalidParameter {
                    name: "rate_hz",
                    reason: format!("must be finite and > 0, got {r}"),
                });
            }
            let kmax = last_period(t0, t1, *r);
            let rows = kmax + 1.0;
            if !(rows.is_finite() && rows * cols as f64 <= max_values as f64) {
                return Err(too_large("rate_hz", rows));
            }
            check_step_resolution(t0, t1, *r)?;
            let kmax = kmax as usize;
            let times: Vec<f64> = (0..=kmax).map(|k| (t0 + k as f64 / r).min(t1)).collect();
            check_increasing_grid(&times, *r)?;
            (times, 0)
        }
        Grid::Times(g) => {
            if g.iter().any(|x| !x.is_finite()) || g.windows(2).any(|w| w[1] < w[0]) {
                return Err(AlignError::InvalidParameter {
                    name: "grid",
                    reason: "times must be finite and non-decreasing".into(),
                });
            }
            let kept = g.iter().filter(|x| **x >= t0 && **x <= t1).count();
            if (kept as f64) * cols as f64 > max_values as f64 {
                return Err(too_large("grid", kept as f64));
            }
            let kept: Vec<f64> = g.iter().copied().filter(|x| *x >= t0 && *x <= t1).collect();
            let clipped = g.len() - kept.len();
            (kept, clipped)
        }
    };
    if times.is_empty() {
        return Err(AlignError::EmptyGrid {
            data_start: t0,
            data_end: t1,
        });
    }
    // The checks above are the spline's own preconditions, so this cannot fail.
    let spline = NotAKnot::new(&t).map_err(|e| AlignError::InvalidParameter {
        name: "time",
        reason: e.to_string(),
    })?;
    let mut out = vec![0.0; times.len() * cols];
    let mut second = vec![0.0; n];
    let mut y = vec![0.0; n];
    for c in 0..cols {
        if c == time_col {
            for (k, tk) in times.iter().enumerate() {
                out[k * cols + c] = *tk;
            }
            continue;
        }
        for i in 0..n {
            y[i] = data[i * cols + c];
        }
        spline.second_derivatives(&y, &mut second);
        let mut seg = 0usize;
        for (k, &x) in times.iter().enumerate() {
            while seg + 2 < n && x > t[seg + 1] {
                seg += 1;
            }
            out[k * cols + c] = spline.eval(&y, &second, seg, x);
        }
    }
    if let Some(i) = out.iter().position(|v| !v.is_finite()) {
        let (min_step, max_step) = step_range(&t);
        return Err(AlignError::SplineNonFinite {
            column: i % cols,
            time_col,
            min_step,
            max_step,
        });
    }
    let (rows_before, rows_after) = rows_outside(&t, times[0], times[times.len() - 1]);
    Ok(Resampled {
        rows: times.len(),
        data: out,
        cols,
        clipped,
        rows_before,
        rows_after,
    })
}

/// First and last time of a time column a spline can be fitted to: at least 4 samples,
/// strictly increasing (the row of the first violation is reported).
pub fn time_span(t: &[f64]) -> Result<(f64, f64)> {
    let n = t.len();
    if n < 4 {
        return Err(AlignError::TooFewPoints { needed: 4, got: n });
    }
    if let Some(row) = (1..n).find(|&i| t[i] <= t[i - 1] || !t[i].is_finite()) {
        return Err(AlignError::NonIncreasingTime { row });
    }
    Ok((t[0], t[n - 1]))
}

/// The largest `k` with `t0 + k / r ≤ t1`, as `f64`: a whole number of periods up to a relative
/// 1e-12 of rounding (so `t1` itself is on the grid when the span is a multiple of `1 / r`).
/// Computed in `f64` so that no rate or span can overflow an integer.
fn last_period(t0: f64, t1: f64, r: f64) -> f64 {
    let periods = (t1 - t0) * r;
    if periods.ceil() - periods <= 1e-12 * periods {
        periods.ceil()
    } else {
        periods.floor()
    }
}

/// Number of `t` (sorted) strictly before `start` and strictly after `end`.
pub fn rows_outside(t: &[f64], start: f64, end: f64) -> (usize, usize) {
    let before = t.partition_point(|x| *x < start);
    let after = t.len() - t.partition_point(|x| *x <= end);
    (before, after)
}

/// Median of the steps of a strictly increasing time column (at least 2 entries), the sample
/// period of a recording whose rate was not declared.
pub fn median_step(t: &[f64]) -> Option<f64> {
    let mut steps: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    if steps.is_empty() {
        return None;
    }
    steps.sort_by(f64::total_cmp);
    let m = steps.len() / 2;
    Some(if steps.len() % 2 == 1 {
        steps[m]
    } else {
        0.5 * (steps[m - 1] + steps[m])
    })
}

/// The grid `start + k / rate` for `k = 0, 1, …` while `≤ end` (the rounding rule of
/// [`Grid::Rate`]; every time is clamped to `end`), refused before it is allocated when
/// `rows × cols` would exceed `max_values` ([`AlignError::GridTooLarge`] naming `rate_hz`).
/// `start > end` gives an empty grid.
///
/// Two data sets resampled onto this grid over the overlap of their time ranges get exactly
/// the same times, hence equal row counts: the pairing a direct fit needs.
pub fn rate_grid(
    start: f64,
    end: f64,
    rate: f64,
    cols: usize,
    max_values: u64,
) -> Result<Vec<f64>> {
    if !(rate.is_finite() && rate > 0.0) {
        return Err(AlignError::InvalidParameter {
            name: "rate_hz",
            reason: format!("must be finite and > 0, got {rate}"),
        });
    }
    if !(start.is_finite() && end.is_finite()) || start > end {
        return Ok(Vec::new());
    }
    let rows = last_period(start, end, rate) + 1.0;
    if !(rows.is_finite() && rows * cols as f64 <= max_values as f64) {
        return Err(AlignError::GridTooLarge {
            field: "rate_hz",
            rows: rows as u64,
            cols,
            max_values,
        });
    }
    check_step_resolution(start, end, rate)?;
    let times: Vec<f64> = (0..rows as usize)
        .map(|k| (start + k as f64 / rate).min(end))
        .collect();
    check_increasing_grid(&times, rate)?;
    Ok(times)
}

/// Refuses a rate whose step `1/rate` is below twice the spacing of floats at the grid's
/// times: `t0 + k/rate` would then round to repeated times (at t = 1e9 s the spacing is
/// about 1.2e-7 s), and a stored time column must increase strictly. Checked after the size
/// limit (a grid too large to hold says so first) and before the grid is allocated.
fn check_step_resolution(start: f64, end: f64, rate: f64) -> Result<()> {
    let resolution = start.abs().max(end.abs()) * f64::EPSILON;
    if 1.0 / rate < 2.0 * resolution {
        return Err(AlignError::InvalidParameter {
            name: "rate_hz",
            reason: format!(
                "{rate} Hz steps by {:e} s, below the resolution of the times (about {:e} s at \
                 t = {:e}); lower the rate, or shift the times to start near 0",
                1.0 / rate,
                resolution,
                start.abs().max(end.abs())
            ),
        });
    }
    Ok(())
}

/// The grid increases strictly (what [`check_step_resolution`] promises; kept as a check, as
/// rounding near the limit is subtle).
fn check_increasing_grid(times: &[f64], rate: f64) -> Result<()> {
    match times.windows(2).position(|w| w[1] <= w[0]) {
        None => Ok(()),
        Some(i) => Err(AlignError::InvalidParameter {
            name: "rate_hz",
            reason: format!(
                "at {rate} Hz the grid repeats the time {} (rows {i} and {}); lower the rate",
                times[i],
                i + 1
            ),
        }),
    }
}

/// Smallest and largest time step (`t` strictly increasing, at least 2 entries).
fn step_range(t: &[f64]) -> (f64, f64) {
    t.windows(2)
        .map(|w| w[1] - w[0])
        .fold((f64::INFINITY, 0.0), |(lo, hi), h| (lo.min(h), hi.max(h)))
}

/// Refuses time steps `h` for which the spline's second derivatives `M ~ 6·Δ(Δy/h)/h`, bounded
/// by `24 · max|y| / h_min²`, would overflow: e.g. `t = k · 1e-300` with values of order 1.
fn check_time_steps(data: &[f64], cols: usize, time_col: usize, t: &[f64]) -> Result<()> {
    let (row, step) = t
        .windows(2)
        .enumerate()
        .map(|(i, w)| (i + 1, w[1] - w[0]))
        .fold(
            (1, f64::INFINITY),
            |best, cur| if cur.1 < best.1 { cur } else { best },
        );
    let ymax = data
        .chunks_exact(cols)
        .flat_map(|r| r.iter().enumerate().filter(|(c, _)| *c != time_col))
        .fold(0.0f64, |m, (_, v)| m.max(v.abs()));
    let magnitude = 24.0 * (ymax / step) / step;
    if magnitude > SPLINE_MAGNITUDE_LIMIT {
        return Err(AlignError::TimeStepTooSmall {
            time_col,
            row,
            step,
        });
    }
    Ok(())
}
