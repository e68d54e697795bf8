//! A joint trajectory through given rows `(t, q_1..q_n)`: a cubic spline per joint, giving q,
//! q̇ and q̈ at any time, so the joint-space controller can follow recorded or transferred joint
//! motion.
//!
//! # Interpolating or smoothing
//!
//! [`JointTrajectory::from_rows`] passes the crate's not-a-knot spline
//! ([`crate::linalg::spline`]) through every row: exact for clean rows, but measurement noise
//! of σ in q at row spacing h becomes accelerations of order σ/h² (1e-4 rad at 500 Hz:
//! ~25 rad/s², against the ~1 rad/s² of the motion), which the inverse-dynamics feed-forward
//! turns into torques beyond the limits. [`JointTrajectory::smoothed`] fits a cubic
//! smoothing spline ([`crate::linalg::smoothing`]) per joint instead, its λ chosen per joint
//! by GCV, by a stated noise level, or given; [`JointTrajectory::smoothing`] reports what each
//! joint got. q̇ and q̈ are then the smooth curve's own derivatives.
//!
//! # Rules
//!
//! * At least 4 rows; time strictly increasing and finite; every target finite.
//! * **Time is shifted** so the first row is at t = 0 (a recording that follows the trajectory
//!   starts at 0); [`JointTrajectory::time_offset`] is the first row's original time.
//! * **Limits.** A target outside its joint's limits is clamped to the limit before the spline
//!   (interpolating or smoothing) is fitted; [`JointTrajectory::clamped`] counts the clamped rows and samples (row, joint)
//!   and per joint. On a segment whose two rows were both clamped to the same limit the joint
//!   rests at that limit (q̇ = q̈ = 0) instead of following the spline, which rings there.
//!   Elsewhere a spline through clamped rows can still overshoot a limit between rows, so
//!   sampling clamps again, and wherever a joint's value is clamped its velocity and
//!   acceleration are zero: the motion of a joint resting at its limit. The reference therefore
//!   never leaves the limits and is consistent wherever it is clamped (its velocity jumps where
//!   the clamp starts or ends, which a PD controller absorbs).
//! * **Ends.** Before the first row and after the last the trajectory holds the end posture at
//!   rest (q̇ = q̈ = 0). Inside it the spline's own derivatives apply, so a trajectory that
//!   starts moving starts with a velocity step; recorded motion that starts at rest (every
//!   task here ramps in) does not.

use crate::linalg::smoothing::{Smoother, Smoothing, SmoothingFit, SmoothingSpline};
use crate::linalg::spline::{CubicSpline, NotAKnot, SplineError};
use crate::robot::chain::Chain;
use crate::robot::tasks::{JointPath, JointRef};
use crate::robot::{Result, RobotError};

/// How many targets were clamped to the joint limits.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ClampCount {
    /// Rows with at least one clamped joint.
    pub rows: usize,
    /// Clamped (row, joint) samples.
    pub samples: usize,
    /// Clamped samples per joint.
    pub per_joint: Vec<usize>,
}

/// One joint's curve: through the rows, or smoothing them.
#[derive(Clone, Debug, PartialEq)]
enum Curve {
    Interpolating(CubicSpline),
    Smoothing(SmoothingSpline),
}

impl Curve {
    fn segment(&self, t: f64) -> usize {
        match self {
            Curve::Interpolating(s) => s.segment(t),
            Curve::Smoothing(s) => s.segment(t),
        }
    }

    fn derivatives(&self, t: f64) -> (f64, f64, f64) {
        match self {
            Curve::Interpolating(s) => s.derivatives(t),
            Curve::Smoothing(s) => s.derivatives(t),
        }
    }
}

/// A cubic-spline joint trajectory (see the module docs for the rules).
#[derive(Clone, Debug, PartialEq)]
pub struct JointTrajectory {
    splines: Vec<Curve>,
    /// Per joint and row: −1 clamped to the lower limit, +1 to the upper, 0 not clamped.
    side: Vec<Vec<i8>>,
    lower: Vec<f64>,
    upper: Vec<f64>,
    start: Vec<f64>,
    end: Vec<f64>,
    duration: f64,
    time_offset: f64,
    clamped: ClampCount,
}

impl JointTrajectory {
    /// A trajectory for `chain` through row-major `rows` of `width` columns: time in column 0
    /// and `q_1..q_n` (n = `chain.dof()`) in columns `1..=n`; further columns are ignored, so
    /// a [`crate::robot::Recording`]'s data can be passed as is with `width = rec.cols()`.
    /// The not-a-knot spline passes through every (clamped) row.
    pub fn from_rows(chain: &Chain, rows: &[f64], width: usize) -> Result<JointTrajectory> {
        Self::build(chain, rows, width, None)
    }

    /// [`Self::from_rows`] with a cubic smoothing spline per joint instead of the
    /// interpolating one, λ chosen per joint by `smoothing` (for noisy rows: see the module
    /// docs).
    pub fn smoothed(
        chain: &Chain,
        rows: &[f64],
        width: usize,
        smoothing: Smoothing,
    ) -> Result<JointTrajectory> {
        Self::build(chain, rows, width, Some(smoothing))
    }

    fn build(
        chain: &Chain,
        rows: &[f64],
        width: usize,
        smoothing: Option<Smoothing>,
    ) -> Result<JointTrajectory> {
        let n = chain.dof();
        if width < 1 + n {
            return Err(RobotError::InvalidParameter {
                what: "trajectory width",
                reason: format!(
                    "rows need a time column and {n} joint columns, got {width} columns"
                ),
            });
        }
        if !rows.len().is_multiple_of(width) {
            return Err(RobotError::InvalidParameter {
                what: "trajectory rows",
                reason: format!(
                    "{} values are not whole rows of {width} columns",
                    rows.len()
                ),
            });
        }
        let count = rows.len() / width;
        let t: Vec<f64> = rows.chunks_exact(width).map(|r| r[0]).collect();
        let system = NotAKnot::new(&t).map_err(|e| match e {
            SplineError::TooFewKnots { got } => RobotError::InvalidParameter {
                what: "trajectory rows",
                reason: format!("need at least 4 rows, got {got}"),
            },
            SplineError::NotIncreasing { index } => RobotError::InvalidParameter {
                what: "trajectory t",
                reason: format!(
                    "time must be finite and strictly increasing; row {index} has t = {} after {}",
                    t[index],
                    if index > 0 { t[index - 1] } else { f64::NAN }
                ),
            },
        })?;
        let t0 = t[0];
        let shifted: Vec<f64> = t.iter().map(|v| v - t0).collect();
        // Shifting can merge knots that differ by less than an ulp of t0; check again.
        let system = if t0 == 0.0 {
            system
        } else {
            NotAKnot::new(&shifted).map_err(|e| RobotError::InvalidParameter {
                what: "trajectory t",
                reason: format!("times too close together after shifting to 0: {e}"),
            })?
        };
        let lower: Vec<f64> = chain.links.iter().map(|l| l.lower).collect();
        let upper: Vec<f64> = chain.links.iter().map(|l| l.upper).collect();
        let mut clamped = ClampCount {
            per_joint: vec![0; n],
            ..ClampCount::default()
        };
        let mut columns = vec![Vec::with_capacity(count); n];
        let mut side = vec![Vec::with_capacity(count); n];
        for (r, row) in rows.chunks_exact(width).enumerate() {
            let mut any = false;
            for j in 0..n {
                let v = row[1 + j];
                if !v.is_finite() {
                    return Err(RobotError::InvalidParameter {
                        what: "trajectory q",
                        reason: format!("row {r}: q{} = {v} is not finite", j + 1),
                    });
                }
                let c = v.clamp(lower[j], upper[j]);
                side[j].push(if v < c { -1 } else { i8::from(v > c) });
                if c != v {
                    any = true;
                    clamped.samples += 1;
                    clamped.per_joint[j] += 1;
                }
                columns[j].push(c);
            }
            clamped.rows += usize::from(any);
        }
        let splines = match smoothing {
            None => columns
                .iter()
                .map(|y| CubicSpline::on(system.clone(), y).map(Curve::Interpolating))
                .collect::<std::result::Result<Vec<_>, _>>()
                .map_err(|e| RobotError::InvalidParameter {
                    what: "trajectory",
                    reason: e.to_string(),
                })?,
            Some(smoothing) => {
                let smoother =
                    Smoother::new(&shifted, None).map_err(|e| RobotError::InvalidParameter {
                        what: "trajectory t",
                        reason: e.to_string(),
                    })?;
                columns
                    .iter()
                    .enumerate()
                    .map(|(j, y)| {
                        smoother
                            .fit(y, smoothing)
                            .map(Curve::Smoothing)
                            .map_err(|e| RobotError::InvalidParameter {
                                what: "trajectory smoothing",
                                reason: format!("q{}: {e}", j + 1),
                            })
                    })
                    .collect::<Result<Vec<_>>>()?
            }
        };
        Ok(JointTrajectory {
            start: columns.iter().map(|c| c[0]).collect(),
            end: columns.iter().map(|c| c[count - 1]).collect(),
            splines,
            side,
            lower,
            upper,
            duration: shifted[count - 1],
            time_offset: t0,
            clamped,
        })
    }

    /// The first row's posture (clamped): where a recording starts, at rest.
    pub fn start_posture(&self) -> &[f64] {
        &self.start
    }

    /// Time from the first row to the last (s).
    pub fn duration(&self) -> f64 {
        self.duration
    }

    /// The first row's original time (s); trajectory time t is original time `t + offset`.
    pub fn time_offset(&self) -> f64 {
        self.time_offset
    }

    /// Targets clamped to the joint limits.
    pub fn clamped(&self) -> &ClampCount {
        &self.clamped
    }

    /// Per joint, the smoothing spline's λ and fit statistics ([`Self::smoothed`]); `None`
    /// for an interpolating trajectory ([`Self::from_rows`]).
    pub fn smoothing(&self) -> Option<Vec<&SmoothingFit>> {
        self.splines
            .iter()
            .map(|c| match c {
                Curve::Smoothing(s) => Some(s.fit_info()),
                Curve::Interpolating(_) => None,
            })
            .collect()
    }
}

impl JointPath for JointTrajectory {
    fn dof(&self) -> usize {
        self.splines.len()
    }

    fn sample(&self, t: f64) -> JointRef {
        let n = self.splines.len();
        let hold = |q: &[f64]| JointRef {
            q: q.to_vec(),
            qd: vec![0.0; n],
            qdd: vec![0.0; n],
        };
        if t <= 0.0 || t.is_nan() {
            return hold(&self.start);
        }
        if t >= self.duration {
            return hold(&self.end);
        }
        let mut r = hold(&self.start);
        for (j, s) in self.splines.iter().enumerate() {
            let i = s.segment(t);
            let (a, b) = (self.side[j][i], self.side[j][i + 1]);
            if a != 0 && a == b {
                // both rows at the same limit: rest there
                r.q[j] = if a < 0 { self.lower[j] } else { self.upper[j] };
                continue;
            }
            let (q, qd, qdd) = s.derivatives(t);
            let c = q.clamp(self.lower[j], self.upper[j]);
            r.q[j] = c;
            // a joint held at its limit rests there
            if c == q {
                r.qd[j] = qd;
                r.qdd[j] = qdd;
            }
        }
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::{wam, wam_start_posture};

    fn rows_of(t: &[f64], q: impl Fn(f64) -> Vec<f64>) -> Vec<f64> {
        t.iter()
            .flat_map(|&tk| std::iter::once(tk).chain(q(tk)))
            .collect()
    }

    #[test]
    fn a_cubic_joint_motion_is_reproduced_with_its_velocity_and_acceleration() {
        let chain = wam().subset(2, &wam_start_posture()).unwrap();
        let t: Vec<f64> = (0..30).map(|k| 2.0 + 0.05 * k as f64).collect();
        // in original time; the trajectory's own time starts at 0 (τ = t − 2)
        let q = |t: f64| vec![0.1 + 0.2 * t - 0.05 * t * t, -0.3 + 0.01 * t * t * t];
        let traj = JointTrajectory::from_rows(&chain, &rows_of(&t, q), 3).unwrap();
        assert_eq!(traj.time_offset(), 2.0);
        assert!((traj.duration() - 1.45).abs() < 1e-12);
        assert_eq!(
            traj.clamped(),
            &ClampCount {
                rows: 0,
                samples: 0,
                per_joint: vec![0, 0]
            }
        );
        for k in 1..100 {
            let tau = 1.45 * k as f64 / 100.0;
            let t = tau + 2.0;
            let r = traj.sample(tau);
            let want = q(t);
            let (dq, ddq) = ([0.2 - 0.1 * t, 0.03 * t * t], [-0.1, 0.06 * t]);
            for j in 0..2 {
                assert!((r.q[j] - want[j]).abs() < 1e-12, "q{j} at {tau}");
                assert!((r.qd[j] - dq[j]).abs() < 1e-10, "dq{j} at {tau}");
                assert!((r.qdd[j] - ddq[j]).abs() < 1e-8, "ddq{j} at {tau}");
            }
        }
    }

    #[test]
    fn before_the_first_and_after_the_last_row_the_end_postures_are_held_at_rest() {
        let chain = wam().subset(2, &wam_start_posture()).unwrap();
        let t: Vec<f64> = (0..8).map(|k| 0.1 * k as f64).collect();
        let traj = JointTrajectory::from_rows(&chain, &rows_of(&t, |t| vec![t, -t]), 3).unwrap();
        for tau in [-1.0, 0.0] {
            let r = traj.sample(tau);
            assert_eq!(
                (r.q, r.qd, r.qdd),
                (vec![0.0, 0.0], vec![0.0; 2], vec![0.0; 2])
            );
        }
        let r = traj.sample(5.0);
        assert!((r.q[0] - 0.7).abs() < 1e-15 && (r.q[1] + 0.7).abs() < 1e-15);
        assert_eq!((r.qd, r.qdd), (vec![0.0; 2], vec![0.0; 2]));
        assert_eq!(traj.start_posture(), &[0.0, 0.0]);
    }

    #[test]
    fn targets_beyond_the_limits_are_clamped_counted_and_rest_at_the_limit() {
        // WAM joint 1 limits ±2.6, joint 2 ±2.0
        let chain = wam().subset(2, &wam_start_posture()).unwrap();
        let t: Vec<f64> = (0..40).map(|k| 0.05 * k as f64).collect();
        // joint 1 sweeps 0 → 3.0 (the last rows beyond 2.6); joint 2 stays inside
        let rows = rows_of(&t, |t| vec![1.5 * t, 0.5 * (3.0 * t).sin()]);
        let traj = JointTrajectory::from_rows(&chain, &rows, 3).unwrap();
        let beyond = t.iter().filter(|&&tk| 1.5 * tk > 2.6).count();
        assert!(beyond > 0);
        assert_eq!(traj.clamped().rows, beyond);
        assert_eq!(traj.clamped().samples, beyond);
        assert_eq!(traj.clamped().per_joint, vec![beyond, 0]);
        let first_clamped = t[t.len() - beyond];
        for k in 0..=400 {
            let tau = 2.0 * k as f64 / 400.0;
            let r = traj.sample(tau);
            assert!(r.q[0] <= 2.6 && r.q[0] >= -2.6);
            if tau > first_clamped {
                assert_eq!((r.q[0], r.qd[0], r.qdd[0]), (2.6, 0.0, 0.0), "at {tau}");
            } else if r.q[0] == 2.6 && tau < first_clamped {
                // an overshoot between rows, clamped: resting too
                assert_eq!((r.qd[0], r.qdd[0]), (0.0, 0.0), "at {tau}");
            }
        }
        // the last rows rest at the limit
        let r = traj.sample(1.9);
        assert_eq!((r.q[0], r.qd[0], r.qdd[0]), (2.6, 0.0, 0.0));
        assert!(r.qd[1] != 0.0);
    }

    /// Rows `(t, q1, q2)` at 500 Hz of a smooth two-joint motion with Gaussian noise σ on q,
    /// and the exact (q, q̇, q̈) of joint 1 at trajectory time τ.
    fn noisy_rows(sigma: f64, seed: u64) -> (Vec<f64>, impl Fn(f64) -> (f64, f64, f64)) {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, sigma).unwrap();
        let q1 = |t: f64| {
            let (s, c) = (2.1 * t).sin_cos();
            (0.3 + 0.4 * s, 0.84 * c, -1.764 * s)
        };
        let rows = (0..2000)
            .flat_map(|k| {
                let t = 1.0 + k as f64 / 500.0;
                [
                    t,
                    q1(t).0 + noise.sample(&mut rng),
                    -0.2 + 0.1 * (3.3 * t).cos(),
                ]
            })
            .collect();
        (rows, move |tau: f64| q1(tau + 1.0))
    }

    #[test]
    fn a_smoothed_trajectory_recovers_velocity_and_acceleration_from_noisy_rows() {
        let chain = wam().subset(2, &wam_start_posture()).unwrap();
        let (rows, exact) = noisy_rows(1e-4, 1);
        let raw = JointTrajectory::from_rows(&chain, &rows, 3).unwrap();
        let smooth = JointTrajectory::smoothed(&chain, &rows, 3, Smoothing::Gcv).unwrap();
        assert!(raw.smoothing().is_none());
        let fits = smooth.smoothing().unwrap();
        assert_eq!(fits.len(), 2);
        assert!(
            (fits[0].residual_std / 1e-4 - 1.0).abs() < 0.15,
            "{:?}",
            fits[0]
        );
        assert_eq!(smooth.time_offset(), 1.0);
        // RMS errors of q̇1 and q̈1 over the inner 3 s, relative to the signal's RMS
        let rel = |traj: &JointTrajectory, which: usize| {
            let (mut e, mut s) = (0.0, 0.0);
            for k in 0..1500 {
                let tau = 0.5 + k as f64 / 500.0 + 0.0007;
                let r = traj.sample(tau);
                let (_, dq, ddq) = exact(tau);
                let (got, want) = if which == 1 {
                    (r.qd[0], dq)
                } else {
                    (r.qdd[0], ddq)
                };
                e += (got - want).powi(2);
                s += want * want;
            }
            (e / s).sqrt()
        };
        let (dq, ddq, raw_ddq) = (rel(&smooth, 1), rel(&smooth, 2), rel(&raw, 2));
        println!("smoothed: dq {dq:.4}, ddq {ddq:.4}; interpolated ddq {raw_ddq:.2}");
        // measured (seed 1): dq 0.0021, ddq 0.089; interpolated ddq 51
        assert!(dq < 0.005 && ddq < 0.15, "dq {dq} ddq {ddq}");
        assert!(raw_ddq > 1.0, "{raw_ddq}");
        // a given λ is used as is; a bad one names the joint
        let fixed = JointTrajectory::smoothed(&chain, &rows, 3, Smoothing::Lambda(1e-5)).unwrap();
        assert_eq!(fixed.smoothing().unwrap()[1].lambda, 1e-5);
        let err = JointTrajectory::smoothed(&chain, &rows, 3, Smoothing::NoiseStd(-1.0))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("trajectory smoothing") && err.contains("q1"),
            "{err}"
        );
    }

    #[test]
    fn a_noisy_wam_4_figure_eight_is_followed_without_saturating_once_smoothed() {
        use crate::robot::record::record;
        use crate::robot::tasks::{FigureEight, Task};
        use crate::robot::{RecordConfig, WAM_CONTROL_HZ};
        let q_full = wam_start_posture();
        let chain = wam().subset(4, &q_full).unwrap();
        let q0 = q_full[..4].to_vec();
        let eight = FigureEight::vertical(chain.ee_position(&q0).unwrap(), 0.08, 6.0, 1.0).unwrap();
        let task = Task::FigureEight(eight);
        let config = RecordConfig::new(7.0, WAM_CONTROL_HZ, q0.clone());
        let clean = record(&chain, &task, &config.clone().without_noise(), |_| {}).unwrap();
        // default measurement noise: σ_q = 1e-4 rad
        let noisy = record(&chain, &task, &config, |_| {}).unwrap();
        let follow = |traj: JointTrajectory| {
            let cfg = RecordConfig::new(
                traj.duration() + 0.5 / WAM_CONTROL_HZ,
                WAM_CONTROL_HZ,
                vec![],
            )
            .without_noise();
            record(&chain, &Task::JointTrajectory(traj), &cfg, |_| {}).unwrap()
        };
        let cols = clean.cols();
        let reference = follow(JointTrajectory::from_rows(&chain, &clean.data, cols).unwrap());
        let raw = follow(JointTrajectory::from_rows(&chain, &noisy.data, cols).unwrap());
        let smooth =
            follow(JointTrajectory::smoothed(&chain, &noisy.data, cols, Smoothing::Gcv).unwrap());
        assert_eq!((raw.rows, smooth.rows), (reference.rows, reference.rows));
        let x = reference.column_index("x").unwrap();
        let hand = |a: &crate::robot::Recording| {
            let (mut sum, mut worst) = (0.0f64, 0.0f64);
            for r in 0..a.rows {
                let (p, q) = (a.row(r).unwrap(), reference.row(r).unwrap());
                let d2: f64 = (0..3).map(|i| (p[x + i] - q[x + i]).powi(2)).sum();
                sum += d2;
                worst = worst.max(d2.sqrt());
            }
            ((sum / a.rows as f64).sqrt(), worst)
        };
        let share = |a: &crate::robot::Recording| a.saturated_steps as f64 / a.rows as f64;
        let ((raw_rms, raw_max), (rms, max)) = (hand(&raw), hand(&smooth));
        println!(
            "noisy WAM-4 eight: interpolated {:.1} % saturated, hand RMS {:.2} mm (max {:.2}); \
             smoothed {:.2} % saturated, hand RMS {:.3} mm (max {:.3}); noise-free reference {:.2} %",
            100.0 * share(&raw),
            raw_rms * 1e3,
            raw_max * 1e3,
            100.0 * share(&smooth),
            rms * 1e3,
            max * 1e3,
            100.0 * share(&reference),
        );
        assert!(share(&smooth) < 0.01, "{}", share(&smooth));
        assert!(max < 0.01, "max hand deviation {max} m");
        // without smoothing the noise saturates the torques most of the time
        assert!(share(&raw) > 0.5, "{}", share(&raw));
    }

    #[test]
    fn bad_rows_are_errors_naming_the_field() {
        let chain = wam().subset(2, &wam_start_posture()).unwrap();
        let err = |rows: &[f64], width| {
            JointTrajectory::from_rows(&chain, rows, width)
                .unwrap_err()
                .to_string()
        };
        let good: Vec<f64> = rows_of(&[0.0, 0.1, 0.2, 0.3], |_| vec![0.0, 0.0]);
        assert!(err(&good, 2).contains("trajectory width"));
        assert!(err(&good[..11], 3).contains("whole rows"));
        assert!(err(&good[..9], 3).contains("at least 4 rows"));
        let mut back = good.clone();
        back[6] = 0.05;
        assert!(err(&back, 3).contains("trajectory t"), "{}", err(&back, 3));
        let mut nan = good.clone();
        nan[4] = f64::NAN;
        assert!(err(&nan, 3).contains("q1"));
    }
}
