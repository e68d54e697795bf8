//! Task references with analytic velocities and accelerations (joint trajectories through
//! given rows are in [`crate::robot::trajectory`]).
//!
//! Every path starts at rest: time is warped by a smooth ramp-in `σ(t)` whose rate
//! `σ'(t) = h(t/T_r)`, `h(x) = 10x³ − 15x⁴ + 6x⁵`, rises from 0 to 1 over `T_r` seconds
//! (`σ(t) = T_r (2.5x⁴ − 3x⁵ + x⁶)` for `t < T_r`, `σ(t) = t − T_r/2` after). Velocity and
//! acceleration of the reference are zero at t = 0, so a plant at rest at the start posture is
//! consistent with the reference. `ramp = 0` disables the warp.

use crate::robot::chain::Chain;
use crate::robot::math::{Vec3, add, cross, dot, norm, scale, sub};
use crate::robot::trajectory::JointTrajectory;
use crate::robot::{Result, RobotError, check_len};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// A Cartesian reference sample: position, velocity, acceleration (base frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CartesianRef {
    /// Position (m).
    pub p: Vec3,
    /// Velocity (m/s).
    pub v: Vec3,
    /// Acceleration (m/s²).
    pub a: Vec3,
}

/// A joint-space reference sample.
#[derive(Clone, Debug, PartialEq)]
pub struct JointRef {
    /// Positions (rad).
    pub q: Vec<f64>,
    /// Velocities (rad/s).
    pub qd: Vec<f64>,
    /// Accelerations (rad/s²).
    pub qdd: Vec<f64>,
}

/// A Cartesian end-effector path.
pub trait CartesianPath {
    /// Reference at time `t` (s).
    fn sample(&self, t: f64) -> CartesianRef;
}

/// A joint-space trajectory.
pub trait JointPath {
    /// Number of joints.
    fn dof(&self) -> usize;
    /// Reference at time `t` (s).
    fn sample(&self, t: f64) -> JointRef;
}

/// Quintic smoothstep and its first two derivatives, x clamped to [0, 1].
fn smoothstep(x: f64) -> (f64, f64, f64) {
    if x <= 0.0 {
        (0.0, 0.0, 0.0)
    } else if x >= 1.0 {
        (1.0, 0.0, 0.0)
    } else {
        let x2 = x * x;
        let x3 = x2 * x;
        (
            x3 * (10.0 - 15.0 * x + 6.0 * x2),
            30.0 * x2 * (1.0 - 2.0 * x + x2),
            60.0 * x * (1.0 - 3.0 * x + 2.0 * x2),
        )
    }
}

/// Ramp-in time warp: (σ, σ', σ'') at `t`.
fn warp(t: f64, ramp: f64) -> (f64, f64, f64) {
    if t <= 0.0 {
        return (0.0, if ramp > 0.0 { 0.0 } else { 1.0 }, 0.0);
    }
    if ramp <= 0.0 {
        return (t, 1.0, 0.0);
    }
    if t >= ramp {
        return (t - 0.5 * ramp, 1.0, 0.0);
    }
    let x = t / ramp;
    let (h, dh, _) = smoothstep(x);
    let x4 = x * x * x * x;
    (ramp * x4 * (2.5 - 3.0 * x + x * x), h, dh / ramp)
}

fn check_positive(what: &'static str, v: f64) -> Result<()> {
    if !(v > 0.0 && v.is_finite()) {
        return Err(RobotError::InvalidParameter {
            what,
            reason: format!("must be positive and finite, got {v}"),
        });
    }
    Ok(())
}

/// Trefoil knot `p(u) = c + s·(sin u + 2 sin 2u, cos u − 2 cos 2u, −sin 3u)`, `u = 2π σ(t)/T`.
///
/// The knot spans ±3s in x, [−3s, 1.125s] in y about c, and ±s in z; it starts (u = 0) at
/// `c + s·(0, −1, 0)`.
#[derive(Clone, Debug, PartialEq)]
pub struct Trefoil {
    /// Centre c (m).
    pub centre: Vec3,
    /// Scale s (m).
    pub scale: f64,
    /// Period T (s) of one loop.
    pub period: f64,
    /// Ramp-in duration T_r (s).
    pub ramp: f64,
}

impl Trefoil {
    /// A trefoil with explicit centre.
    pub fn new(centre: Vec3, scale: f64, period: f64, ramp: f64) -> Result<Trefoil> {
        check_positive("scale", scale)?;
        check_positive("period", period)?;
        if !(ramp >= 0.0 && ramp.is_finite()) {
            return Err(RobotError::InvalidParameter {
                what: "ramp",
                reason: format!("must be ≥ 0, got {ramp}"),
            });
        }
        Ok(Trefoil {
            centre,
            scale,
            period,
            ramp,
        })
    }

    /// A trefoil whose start point `p(0)` is the given position (e.g. the end effector at the
    /// start posture), so the arm begins on the path at rest.
    pub fn starting_at(start: Vec3, scale: f64, period: f64, ramp: f64) -> Result<Trefoil> {
        Trefoil::new(add(start, [0.0, scale, 0.0]), scale, period, ramp)
    }
}

impl CartesianPath for Trefoil {
    fn sample(&self, t: f64) -> CartesianRef {
        let (sig, dsig, ddsig) = warp(t, self.ramp);
        let w = 2.0 * PI / self.period;
        let (u, du, ddu) = (w * sig, w * dsig, w * ddsig);
        let (s1, c1) = u.sin_cos();
        let (s2, c2) = (2.0 * u).sin_cos();
        let (s3, c3) = (3.0 * u).sin_cos();
        let f = [s1 + 2.0 * s2, c1 - 2.0 * c2, -s3];
        let f1 = [c1 + 4.0 * c2, -s1 + 4.0 * s2, -3.0 * c3];
        let f2 = [-s1 - 8.0 * s2, -c1 + 8.0 * c2, 9.0 * s3];
        let s = self.scale;
        CartesianRef {
            p: add(self.centre, scale(s, f)),
            v: scale(s * du, f1),
            a: add(scale(s * du * du, f2), scale(s * ddu, f1)),
        }
    }
}

/// Gerono figure eight `p(u) = c + A sin u · e1 + (A/2) sin 2u · e2`, `u = 2π σ(t)/T`, in the
/// plane spanned by the orthonormal axes e1, e2. It starts (u = 0) at the centre.
#[derive(Clone, Debug, PartialEq)]
pub struct FigureEight {
    /// Centre c (m).
    pub centre: Vec3,
    /// Amplitude A (m): half-width along e1.
    pub amplitude: f64,
    /// Period T (s).
    pub period: f64,
    /// First in-plane axis (unit).
    pub e1: Vec3,
    /// Second in-plane axis (unit, ⟂ e1).
    pub e2: Vec3,
    /// Ramp-in duration T_r (s).
    pub ramp: f64,
}

impl FigureEight {
    /// A figure eight in the plane spanned by `e1`, `e2` (orthonormalised; `e2` is made
    /// perpendicular to `e1`). Errors if the axes are (nearly) parallel or zero.
    pub fn new(
        centre: Vec3,
        amplitude: f64,
        period: f64,
        e1: Vec3,
        e2: Vec3,
        ramp: f64,
    ) -> Result<FigureEight> {
        check_positive("amplitude", amplitude)?;
        check_positive("period", period)?;
        let n1 = norm(e1);
        if n1.is_nan() || n1 <= 1e-9 {
            return Err(RobotError::InvalidParameter {
                what: "e1",
                reason: "zero axis".into(),
            });
        }
        let e1 = scale(1.0 / n1, e1);
        let e2p = sub(e2, scale(dot(e2, e1), e1));
        let n2 = norm(e2p);
        if n2.is_nan() || n2 <= 1e-9 || norm(cross(e1, e2)) < 1e-9 {
            return Err(RobotError::InvalidParameter {
                what: "e2",
                reason: "axes are parallel".into(),
            });
        }
        Ok(FigureEight {
            centre,
            amplitude,
            period,
            e1,
            e2: scale(1.0 / n2, e2p),
            ramp: ramp.max(0.0),
        })
    }

    /// A figure eight in the vertical y–z plane (e1 = y, e2 = z).
    pub fn vertical(centre: Vec3, amplitude: f64, period: f64, ramp: f64) -> Result<FigureEight> {
        FigureEight::new(
            centre,
            amplitude,
            period,
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            ramp,
        )
    }
}

impl CartesianPath for FigureEight {
    fn sample(&self, t: f64) -> CartesianRef {
        let (sig, dsig, ddsig) = warp(t, self.ramp);
        let w = 2.0 * PI / self.period;
        let (u, du, ddu) = (w * sig, w * dsig, w * ddsig);
        let a = self.amplitude;
        let (s1, c1) = u.sin_cos();
        let (s2, c2) = (2.0 * u).sin_cos();
        // coefficients along e1 and e2 of g, g', g''
        let g = [a * s1, 0.5 * a * s2];
        let g1 = [a * c1, a * c2];
        let g2 = [-a * s1, -2.0 * a * s2];
        let comb = |x: [f64; 2]| add(scale(x[0], self.e1), scale(x[1], self.e2));
        CartesianRef {
            p: add(self.centre, comb(g)),
            v: scale(du, comb(g1)),
            a: add(scale(du * du, comb(g2)), scale(ddu, comb(g1))),
        }
    }
}

/// Quasi-random joint motion for burn-in:
/// `q_j(t) = q0_j + w(t) Σ_k a_jk (sin(ω_jk t + φ_jk) − sin φ_jk)`, with `w` the quintic
/// smoothstep over `ramp` seconds. Since `|q_j − q0_j| ≤ 2 Σ_k a_jk`, drawing amplitudes with
/// `2 Σ_k a_jk ≤ budget_j` keeps every joint within its limits.
#[derive(Clone, Debug, PartialEq)]
pub struct JointSines {
    /// Centre posture q0 (also the start posture).
    pub q0: Vec<f64>,
    /// Amplitudes a_jk (rad), `[joint][term]`.
    pub amplitudes: Vec<Vec<f64>>,
    /// Angular frequencies ω_jk (rad/s).
    pub omegas: Vec<Vec<f64>>,
    /// Phases φ_jk (rad).
    pub phases: Vec<Vec<f64>>,
    /// Ramp-in duration (s).
    pub ramp: f64,
}

/// Parameters of [`JointSines::seeded`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointSinesParams {
    /// Sines per joint (≥ 1). Default 3.
    pub terms: usize,
    /// Highest frequency (Hz); frequencies are uniform in [0.05, max]. Default 0.4.
    pub max_freq_hz: f64,
    /// Fraction (0, 1] of the distance from q0 to the nearest limit that the motion may use.
    /// Default 0.8.
    pub fraction: f64,
    /// Cap on the total excursion per joint (rad). Default 0.5.
    pub max_excursion: f64,
    /// Ramp-in duration (s). Default 0.5.
    pub ramp: f64,
    /// Seed. Default 0.
    pub seed: u64,
}

impl Default for JointSinesParams {
    fn default() -> Self {
        JointSinesParams {
            terms: 3,
            max_freq_hz: 0.4,
            fraction: 0.8,
            max_excursion: 0.5,
            ramp: 0.5,
            seed: 0,
        }
    }
}

impl JointSines {
    /// Seeded random sums of `terms` sines per joint about `q0`, frequencies uniform in
    /// [0.05, `max_freq_hz`] Hz, total excursion per joint at most
    /// `min(fraction · distance of q0 to its nearest limit, max_excursion)`.
    pub fn seeded(chain: &Chain, q0: &[f64], params: &JointSinesParams) -> Result<JointSines> {
        let JointSinesParams {
            terms,
            max_freq_hz,
            fraction,
            max_excursion,
            ramp,
            seed,
        } = *params;
        chain.check_q("q0", q0)?;
        if terms == 0 {
            return Err(RobotError::InvalidParameter {
                what: "terms",
                reason: "need at least one term".into(),
            });
        }
        check_positive("max_freq_hz", max_freq_hz)?;
        if !(fraction > 0.0 && fraction <= 1.0) {
            return Err(RobotError::InvalidParameter {
                what: "fraction",
                reason: format!("must be in (0, 1], got {fraction}"),
            });
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut amplitudes = Vec::new();
        let mut omegas = Vec::new();
        let mut phases = Vec::new();
        let f_hi = max_freq_hz.max(0.050001);
        for (l, &q) in chain.links.iter().zip(q0) {
            let room = (q - l.lower).min(l.upper - q).max(0.0);
            let budget = (fraction * room).min(max_excursion.max(0.0));
            let weights: Vec<f64> = (0..terms).map(|_| rng.random_range(0.2..1.0)).collect();
            let total: f64 = weights.iter().sum();
            amplitudes.push(weights.iter().map(|w| 0.5 * budget * w / total).collect());
            omegas.push(
                (0..terms)
                    .map(|_| 2.0 * PI * rng.random_range(0.05..f_hi))
                    .collect(),
            );
            phases.push(
                (0..terms)
                    .map(|_| rng.random_range(0.0..2.0 * PI))
                    .collect(),
            );
        }
        Ok(JointSines {
            q0: q0.to_vec(),
            amplitudes,
            omegas,
            phases,
            ramp: ramp.max(0.0),
        })
    }
}

impl JointPath for JointSines {
    fn dof(&self) -> usize {
        self.q0.len()
    }

    fn sample(&self, t: f64) -> JointRef {
        let (w, dw, ddw) = if self.ramp > 0.0 {
            let (h, dh, ddh) = smoothstep(t / self.ramp);
            (h, dh / self.ramp, ddh / (self.ramp * self.ramp))
        } else {
            (1.0, 0.0, 0.0)
        };
        let n = self.q0.len();
        let mut r = JointRef {
            q: self.q0.clone(),
            qd: vec![0.0; n],
            qdd: vec![0.0; n],
        };
        let terms = self
            .amplitudes
            .iter()
            .zip(&self.omegas)
            .zip(&self.phases)
            .take(n);
        for (j, ((amps, oms), phs)) in terms.enumerate() {
            let (mut s, mut ds, mut dds) = (0.0, 0.0, 0.0);
            for ((a, om), ph) in amps.iter().zip(oms).zip(phs) {
                let (sn, cs) = (om * t + ph).sin_cos();
                s += a * (sn - ph.sin());
                ds += a * om * cs;
                dds -= a * om * om * sn;
            }
            r.q[j] += w * s;
            r.qd[j] = dw * s + w * ds;
            r.qdd[j] = ddw * s + 2.0 * dw * ds + w * dds;
        }
        r
    }
}

/// A task an arm can be asked to do.
#[derive(Clone, Debug, PartialEq)]
pub enum Task {
    /// Track a trefoil knot with the end effector.
    Trefoil(Trefoil),
    /// Track a figure eight with the end effector.
    FigureEight(FigureEight),
    /// Follow quasi-random joint motion.
    JointSines(JointSines),
    /// Follow a cubic-spline joint trajectory through given rows; it starts at its first
    /// row's (clamped) posture.
    JointTrajectory(JointTrajectory),
}

impl Task {
    /// The Cartesian path, if the task is Cartesian.
    pub fn cartesian(&self) -> Option<&dyn CartesianPath> {
        match self {
            Task::Trefoil(p) => Some(p),
            Task::FigureEight(p) => Some(p),
            Task::JointSines(_) | Task::JointTrajectory(_) => None,
        }
    }

    /// The joint path, if the task is in joint space (followed by the joint-space controller).
    pub fn joint(&self) -> Option<&dyn JointPath> {
        match self {
            Task::JointSines(p) => Some(p),
            Task::JointTrajectory(p) => Some(p),
            Task::Trefoil(_) | Task::FigureEight(_) => None,
        }
    }

    /// The posture a joint task starts at (`None` for Cartesian tasks, which start at
    /// [`crate::robot::RecordConfig::q_start`]).
    pub fn joint_start(&self) -> Option<&[f64]> {
        match self {
            Task::JointSines(j) => Some(&j.q0),
            Task::JointTrajectory(j) => Some(j.start_posture()),
            Task::Trefoil(_) | Task::FigureEight(_) => None,
        }
    }

    /// Check the task against a chain's dimension.
    pub fn check(&self, chain: &Chain) -> Result<()> {
        match self {
            Task::JointSines(j) => check_len("task q0", &j.q0, chain.dof()),
            Task::JointTrajectory(j) => {
                check_len("task trajectory", j.start_posture(), chain.dof())
            }
            Task::Trefoil(_) | Task::FigureEight(_) => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::wam;

    fn check_derivatives(sample: impl Fn(f64) -> (Vec<f64>, Vec<f64>, Vec<f64>)) {
        let h = 1e-5;
        for &t in &[0.0005, 0.3, 0.77, 1.7, 4.2] {
            let (p, v, a) = sample(t);
            let (pp, vp, _) = sample(t + h);
            let (pm, vm, _) = sample(t - h);
            for i in 0..p.len() {
                assert!(
                    ((pp[i] - pm[i]) / (2.0 * h) - v[i]).abs() < 1e-6,
                    "v at {t}"
                );
                assert!(
                    ((vp[i] - vm[i]) / (2.0 * h) - a[i]).abs() < 1e-5,
                    "a at {t}: {} vs {}",
                    (vp[i] - vm[i]) / (2.0 * h),
                    a[i]
                );
            }
        }
    }

    fn cart(r: CartesianRef) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        (r.p.to_vec(), r.v.to_vec(), r.a.to_vec())
    }

    #[test]
    fn trefoil_velocity_and_acceleration_are_the_derivatives_of_its_position() {
        let tr = Trefoil::new([0.4, 0.1, 0.5], 0.05, 3.0, 1.0).unwrap();
        check_derivatives(|t| cart(tr.sample(t)));
        let tr0 = Trefoil::new([0.4, 0.1, 0.5], 0.05, 3.0, 0.0).unwrap();
        check_derivatives(|t| cart(tr0.sample(t)));
    }

    #[test]
    fn trefoil_starting_at_a_point_begins_there_at_rest() {
        let tr = Trefoil::starting_at([0.5, 0.2, 0.3], 0.04, 8.0, 1.0).unwrap();
        let r = tr.sample(0.0);
        assert_eq!(r.v, [0.0; 3]);
        for (a, b) in r.p.iter().zip([0.5, 0.2, 0.3]) {
            assert!((a - b).abs() < 1e-15);
        }
    }

    #[test]
    fn figure_eight_velocity_and_acceleration_are_the_derivatives_of_its_position() {
        let f = FigureEight::new(
            [0.4, 0.0, 0.6],
            0.1,
            4.0,
            [0.0, 1.0, 0.0],
            [0.3, 0.0, 1.0],
            1.0,
        )
        .unwrap();
        check_derivatives(|t| cart(f.sample(t)));
        assert!(dot(f.e1, f.e2).abs() < 1e-15);
        assert!(FigureEight::vertical([0.0; 3], 0.1, 4.0, 0.0).is_ok());
        assert!(
            FigureEight::new([0.0; 3], 0.1, 4.0, [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], 0.0).is_err()
        );
    }

    #[test]
    fn joint_sines_stay_within_limits_and_have_consistent_derivatives() {
        let chain = wam();
        let q0 = crate::robot::wam_start_posture();
        let p = JointSinesParams {
            max_freq_hz: 0.5,
            max_excursion: 0.6,
            ramp: 1.0,
            seed: 7,
            ..JointSinesParams::default()
        };
        let js = JointSines::seeded(&chain, &q0, &p).unwrap();
        check_derivatives(|t| {
            let r = js.sample(t);
            (r.q, r.qd, r.qdd)
        });
        for k in 0..2000 {
            let r = js.sample(k as f64 * 0.05);
            assert_eq!(chain.limit_violation(&r.q), 0.0);
        }
        let again = JointSines::seeded(&chain, &q0, &p).unwrap();
        assert_eq!(js, again);
    }
}
