//! Controllers after SL's analytical controllers.
//!
//! **Task space** ([`TaskSpaceController`]). Resolved-rate inverse kinematics integrates a
//! desired posture q_d from the Cartesian reference `(x_r, ẋ_r)`:
//!
//! ```text
//! q̇_d = J⁺ (ẋ_r + sat(K_x (x_r − f(q_d)))) + (I − J⁺J) K_n (q_rest − q_d)
//! J⁺  = Jᵀ (J Jᵀ + λ² I)⁻¹,  λ² = λ_max² (1 − (σ_min/ε)²) if σ_min < ε else 0
//! q_d(k+1) = clamp(q_d(k) + Δt q̇_d(k)),   q̈_d(k) = (q̇_d(k+1) − q̇_d(k)) / Δt
//! ```
//!
//! with `f`, `J` the position and 3×n position Jacobian of a [`ForwardModel`] (the analytic
//! chain, or a learned model) and σ_min the smallest singular value of J (damping only near
//! singularities); `clamp` keeps q_d inside the joint limits; `sat` caps the correction speed at `max_correction_speed`. q̈_d is the
//! forward difference, i.e. the acceleration that takes q̇_d(k) to q̇_d(k+1) over the coming
//! control period. The joint torque is inverse dynamics plus PD,
//! saturated:
//!
//! ```text
//! τ = clamp(RNEA(q_d, q̇_d, q̈_d) + K_p (q_d − q) + K_d (q̇_d − q̇), −τ_max, τ_max)
//! ```
//!
//! **Joint space** ([`JointSpaceController`]): the same torque law with `(q_d, q̇_d, q̈_d)` taken
//! from a joint trajectory.
//!
//! The controllers see the true plant state; measurement noise is added only when recording.

use crate::robot::chain::Chain;
use crate::robot::math::{self, Vec3};
use crate::robot::tasks::{CartesianPath, JointPath};
use crate::robot::{Result, RobotError, check_len};

/// A forward-kinematics model of the end-effector position: the analytic chain or a learned
/// regressor (e.g. a GP's mean and its closed-form input Jacobian).
pub trait ForwardModel {
    /// Number of joint inputs.
    fn dof(&self) -> usize;
    /// End-effector position (m) at `q` (length [`ForwardModel::dof`]).
    fn position(&self, q: &[f64]) -> [f64; 3];
    /// Position Jacobian ∂x/∂q, 3 rows of length n.
    fn jacobian(&self, q: &[f64]) -> [Vec<f64>; 3];
    /// The plant's measured sample `(q, x)` of the current control tick, shown once per tick
    /// by [`crate::robot::record_with_model`] before the controller asks about the tick. A
    /// model that learns online (a served GP) may learn from it; the default ignores it, as
    /// the analytic chain does. It takes `&self` like the queries: a learning model keeps
    /// its state behind interior mutability.
    fn observe(&self, _q: &[f64], _x: [f64; 3]) {}
}

impl ForwardModel for Chain {
    fn dof(&self) -> usize {
        Chain::dof(self)
    }

    fn position(&self, q: &[f64]) -> [f64; 3] {
        self.ee_position(q).unwrap_or([f64::NAN; 3])
    }

    fn jacobian(&self, q: &[f64]) -> [Vec<f64>; 3] {
        let n = Chain::dof(self);
        self.position_jacobian(q)
            .unwrap_or_else(|_| std::array::from_fn(|_| vec![f64::NAN; n]))
    }
}

/// Joint PD gains.
#[derive(Clone, Debug, PartialEq)]
pub struct Gains {
    /// Proportional gains (N·m/rad).
    pub kp: Vec<f64>,
    /// Derivative gains (N·m·s/rad).
    pub kd: Vec<f64>,
}

impl Gains {
    /// Critically damped per-joint gains from the effective joint inertias at `q`:
    /// `m_i = 1 / (M⁻¹)_ii` (the inertia joint i feels with the other joints free),
    /// `K_p,i = ω² m_i`, `K_d,i = 2 ω m_i` (ω in rad/s, e.g. 40).
    ///
    /// Scaling by `1/(M⁻¹)_ii` rather than `M_ii` keeps the coupled closed loop's fastest mode
    /// below `ω √n` (the eigenvalues of `M⁻¹ diag(1/(M⁻¹)_ii)` sum to n), so the discrete PD
    /// stays stable at the control rate even for the WAM's very light wrist.
    pub fn from_inertia(chain: &Chain, q: &[f64], omega: f64) -> Result<Gains> {
        let m = chain.mass_matrix(q)?;
        let n = chain.dof();
        let mut eff = Vec::with_capacity(n);
        for i in 0..n {
            let mut a = m.clone();
            let mut e = vec![0.0; n];
            e[i] = 1.0;
            if !math::cholesky_solve_in_place(&mut a, n, &mut e) {
                return Err(RobotError::NotPositiveDefinite);
            }
            eff.push(1.0 / e[i]);
        }
        Ok(Gains {
            kp: eff.iter().map(|d| omega * omega * d).collect(),
            kd: eff.iter().map(|d| 2.0 * omega * d).collect(),
        })
    }

    fn check(&self, n: usize) -> Result<()> {
        check_len("kp", &self.kp, n)?;
        check_len("kd", &self.kd, n)
    }
}

/// Parameters of resolved-rate IK.
#[derive(Clone, Debug, PartialEq)]
pub struct IkParams {
    /// Rest posture for the null-space pull (rad).
    pub rest: Vec<f64>,
    /// Task-space error gain K_x (1/s). Default 50.
    pub k_task: f64,
    /// Null-space gain K_n (1/s). Default 1.
    pub k_null: f64,
    /// Maximum damping λ_max (m). Default 0.04.
    pub lambda_max: f64,
    /// Singular-value threshold ε (m/rad) below which damping starts. Default 0.05.
    pub sigma_threshold: f64,
    /// Cap (m/s) on the norm of the error-feedback velocity `K_x (x_r − f(q_d))`, so a large
    /// task error (an unreachable or jumping target) cannot demand huge joint rates. Default 0.5.
    pub max_correction_speed: f64,
}

impl IkParams {
    /// Defaults with the given rest posture.
    pub fn new(rest: Vec<f64>) -> IkParams {
        IkParams {
            rest,
            k_task: 50.0,
            k_null: 1.0,
            lambda_max: 0.04,
            sigma_threshold: 0.05,
            max_correction_speed: 0.5,
        }
    }
}

/// One control tick's output.
#[derive(Clone, Debug, PartialEq)]
pub struct Command {
    /// Desired positions.
    pub q_d: Vec<f64>,
    /// Desired velocities.
    pub qd_d: Vec<f64>,
    /// Desired accelerations.
    pub qdd_d: Vec<f64>,
    /// Applied (saturated) torque.
    pub tau: Vec<f64>,
    /// Whether any joint torque was clipped at its limit.
    pub saturated: bool,
}

/// Smallest eigenvalue of a symmetric 3×3 matrix (trigonometric closed form).
fn sym3_min_eig(a: &math::Mat3) -> f64 {
    let p1 = a[0][1].powi(2) + a[0][2].powi(2) + a[1][2].powi(2);
    let q = (a[0][0] + a[1][1] + a[2][2]) / 3.0;
    if p1 <= 1e-300 {
        return a[0][0].min(a[1][1]).min(a[2][2]);
    }
    let p2 = (a[0][0] - q).powi(2) + (a[1][1] - q).powi(2) + (a[2][2] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    let mut b = *a;
    for (i, row) in b.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (*v - if i == j { q } else { 0.0 }) / p;
        }
    }
    let det_b = b[0][0] * (b[1][1] * b[2][2] - b[1][2] * b[2][1])
        - b[0][1] * (b[1][0] * b[2][2] - b[1][2] * b[2][0])
        + b[0][2] * (b[1][0] * b[2][1] - b[1][1] * b[2][0]);
    let r = (det_b / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos()
}

fn saturate(chain: &Chain, tau: &mut [f64]) -> bool {
    let mut sat = false;
    for (t, l) in tau.iter_mut().zip(&chain.links) {
        if t.abs() > l.torque_limit {
            *t = t.clamp(-l.torque_limit, l.torque_limit);
            sat = true;
        }
    }
    sat
}

/// `RNEA(q_d, q̇_d, q̈_d) + K_p (q_d − q) + K_d (q̇_d − q̇)`, saturated.
fn torque_law(
    chain: &Chain,
    gains: &Gains,
    q_d: &[f64],
    qd_d: &[f64],
    qdd_d: &[f64],
    q: &[f64],
    qd: &[f64],
) -> (Vec<f64>, bool) {
    let n = chain.dof();
    let mut tau = vec![0.0; n];
    chain.rnea_into(q_d, Some(qd_d), qdd_d, true, &mut tau);
    for i in 0..n {
        tau[i] += gains.kp[i] * (q_d[i] - q[i]) + gains.kd[i] * (qd_d[i] - qd[i]);
    }
    let sat = saturate(chain, &mut tau);
    (tau, sat)
}

/// Resolved-rate IK + inverse-dynamics PD controller driven by a [`ForwardModel`].
pub struct TaskSpaceController<'a> {
    chain: &'a Chain,
    model: &'a dyn ForwardModel,
    ik: IkParams,
    gains: Gains,
    dt: f64,
    q_d: Vec<f64>,
    qd_d: Option<Vec<f64>>,
}

impl<'a> TaskSpaceController<'a> {
    /// A controller for `chain` (dynamics, limits) using `model` for kinematics, with control
    /// period `dt` and initial desired posture `q_start`.
    pub fn new(
        chain: &'a Chain,
        model: &'a dyn ForwardModel,
        ik: IkParams,
        gains: Gains,
        dt: f64,
        q_start: &[f64],
    ) -> Result<TaskSpaceController<'a>> {
        let n = chain.dof();
        if model.dof() != n {
            return Err(RobotError::Dimension {
                what: "model dof",
                expected: n,
                got: model.dof(),
            });
        }
        check_len("rest", &ik.rest, n)?;
        check_len("q_start", q_start, n)?;
        gains.check(n)?;
        if !(dt > 0.0 && dt.is_finite()) {
            return Err(RobotError::InvalidParameter {
                what: "dt",
                reason: format!("must be positive, got {dt}"),
            });
        }
        Ok(TaskSpaceController {
            chain,
            model,
            ik,
            gains,
            dt,
            q_d: q_start.to_vec(),
            qd_d: None,
        })
    }

    /// Desired posture the IK integrator is at.
    pub fn desired_posture(&self) -> &[f64] {
        &self.q_d
    }

    /// Resolved-rate IK velocity at posture `q_d` for reference `(x_r, ẋ_r)`.
    fn ik_rate(&self, q_d: &[f64], x_r: Vec3, v_r: Vec3) -> Result<Vec<f64>> {
        let n = q_d.len();
        let x = self.model.position(q_d);
        let j = self.model.jacobian(q_d);
        for row in &j {
            check_len("model jacobian row", row, n)?;
        }
        let mut corr: Vec3 = std::array::from_fn(|r| self.ik.k_task * (x_r[r] - x[r]));
        let c = math::norm(corr);
        if c > self.ik.max_correction_speed {
            corr = math::scale(self.ik.max_correction_speed / c, corr);
        }
        let v = math::add(v_r, corr);
        // A = J Jᵀ
        let mut a = [[0.0; 3]; 3];
        for r in 0..3 {
            for c in 0..3 {
                a[r][c] = (0..n).map(|i| j[r][i] * j[c][i]).sum();
            }
        }
        let s2 = sym3_min_eig(&a).max(0.0);
        let eps2 = self.ik.sigma_threshold * self.ik.sigma_threshold;
        let lambda2 = if s2 < eps2 {
            self.ik.lambda_max.powi(2) * (1.0 - s2 / eps2)
        } else {
            0.0
        };
        for (r, row) in a.iter_mut().enumerate() {
            row[r] += lambda2.max(1e-12);
        }
        let Some((ainv, _)) = math::inv3_spd(&a) else {
            // only reachable with a non-finite Jacobian
            return Err(RobotError::InvalidParameter {
                what: "model jacobian",
                reason: "not finite".into(),
            });
        };
        // J⁺ y = Jᵀ A⁻¹ y
        let pinv = |y: Vec3| -> Vec<f64> {
            let w = math::mat_vec(&ainv, y);
            (0..n)
                .map(|i| j[0][i] * w[0] + j[1][i] * w[1] + j[2][i] * w[2])
                .collect()
        };
        let mut qd = pinv(v);
        let null: Vec<f64> = (0..n)
            .map(|i| self.ik.k_null * (self.ik.rest[i] - q_d[i]))
            .collect();
        let jn: Vec3 = std::array::from_fn(|r| (0..n).map(|i| j[r][i] * null[i]).sum());
        let back = pinv(jn);
        for i in 0..n {
            qd[i] += null[i] - back[i];
        }
        Ok(qd)
    }

    /// One control tick at time `t` with measured state `(q, q̇)`: returns the desired state and
    /// the saturated torque, and advances the IK integrator by one period.
    pub fn step(
        &mut self,
        path: &dyn CartesianPath,
        t: f64,
        q: &[f64],
        qd: &[f64],
    ) -> Result<Command> {
        let n = self.chain.dof();
        check_len("q", q, n)?;
        check_len("qd", qd, n)?;
        let qd_d = match self.qd_d.take() {
            Some(v) => v,
            None => {
                let r = path.sample(t);
                self.ik_rate(&self.q_d, r.p, r.v)?
            }
        };
        let mut q_next: Vec<f64> = (0..n).map(|i| self.q_d[i] + self.dt * qd_d[i]).collect();
        // never command a posture outside the joint limits
        self.chain.clamp_to_limits(&mut q_next);
        let r_next = path.sample(t + self.dt);
        let qd_next = self.ik_rate(&q_next, r_next.p, r_next.v)?;
        let qdd_d: Vec<f64> = (0..n).map(|i| (qd_next[i] - qd_d[i]) / self.dt).collect();
        if qd_next.iter().chain(&q_next).any(|v| !v.is_finite()) {
            return Err(RobotError::Diverged { t });
        }
        let (tau, saturated) = torque_law(self.chain, &self.gains, &self.q_d, &qd_d, &qdd_d, q, qd);
        let cmd = Command {
            q_d: std::mem::replace(&mut self.q_d, q_next),
            qd_d,
            qdd_d,
            tau,
            saturated,
        };
        self.qd_d = Some(qd_next);
        Ok(cmd)
    }
}

/// Inverse-dynamics PD controller following a joint trajectory.
pub struct JointSpaceController<'a> {
    chain: &'a Chain,
    gains: Gains,
}

impl<'a> JointSpaceController<'a> {
    /// A controller for `chain` with the given gains.
    pub fn new(chain: &'a Chain, gains: Gains) -> Result<JointSpaceController<'a>> {
        gains.check(chain.dof())?;
        Ok(JointSpaceController { chain, gains })
    }

    /// One control tick.
    pub fn step(&self, path: &dyn JointPath, t: f64, q: &[f64], qd: &[f64]) -> Result<Command> {
        let n = self.chain.dof();
        check_len("q", q, n)?;
        check_len("qd", qd, n)?;
        if path.dof() != n {
            return Err(RobotError::Dimension {
                what: "joint path",
                expected: n,
                got: path.dof(),
            });
        }
        let r = path.sample(t);
        let (tau, saturated) = torque_law(self.chain, &self.gains, &r.q, &r.qd, &r.qdd, q, qd);
        Ok(Command {
            q_d: r.q,
            qd_d: r.qd,
            qdd_d: r.qdd,
            tau,
            saturated,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::tasks::CartesianRef;
    use crate::robot::{wam, wam_start_posture};

    /// A fixed Cartesian target.
    struct Hold(Vec3);

    impl CartesianPath for Hold {
        fn sample(&self, _t: f64) -> CartesianRef {
            CartesianRef {
                p: self.0,
                v: [0.0; 3],
                a: [0.0; 3],
            }
        }
    }

    #[test]
    fn the_null_space_pull_brings_a_redundant_arm_back_to_rest_without_moving_the_hand() {
        let chain = wam();
        let rest = wam_start_posture();
        let mut start = rest.clone();
        start[2] += 0.4; // upper-arm roll: redundant for the hand position
        start[4] -= 0.3;
        let target = chain.ee_position(&start).unwrap();
        let gains = Gains::from_inertia(&chain, &rest, 40.0).unwrap();
        let mut ctl = TaskSpaceController::new(
            &chain,
            &chain,
            IkParams::new(rest.clone()),
            gains,
            0.002,
            &start,
        )
        .unwrap();
        let dist = |q: &[f64]| -> f64 {
            q.iter()
                .zip(&rest)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        let d0 = dist(&start);
        for k in 0..2500 {
            ctl.step(&Hold(target), k as f64 * 0.002, &start, &[0.0; 7])
                .unwrap();
        }
        let q = ctl.desired_posture().to_vec();
        let p = chain.ee_position(&q).unwrap();
        assert!(math::norm(math::sub(p, target)) < 1e-4);
        assert!(dist(&q) < 0.5 * d0, "{} vs {d0}", dist(&q));
    }

    #[test]
    fn damped_ik_stays_finite_and_bounded_at_the_stretched_singularity() {
        let chain = wam();
        let q0 = [0.0; 7];
        // target above the fully stretched arm: unreachable, Jacobian singular
        let target = [0.0, 0.0, 1.2];
        let gains = Gains::from_inertia(&chain, &wam_start_posture(), 40.0).unwrap();
        let mut ctl = TaskSpaceController::new(
            &chain,
            &chain,
            IkParams::new(q0.to_vec()),
            gains,
            0.002,
            &q0,
        )
        .unwrap();
        for k in 0..500 {
            let cmd = ctl
                .step(&Hold(target), k as f64 * 0.002, &q0, &[0.0; 7])
                .unwrap();
            assert!(cmd.qd_d.iter().all(|v| v.is_finite() && v.abs() < 10.0));
            for (t, l) in cmd.tau.iter().zip(&chain.links) {
                assert!(t.abs() <= l.torque_limit);
            }
        }
    }

    #[test]
    fn a_model_with_the_wrong_dimension_is_rejected() {
        let chain = wam();
        let sub = chain.subset(4, &[0.0; 7]).unwrap();
        let gains = Gains::from_inertia(&chain, &[0.0; 7], 40.0).unwrap();
        let r = TaskSpaceController::new(
            &chain,
            &sub,
            IkParams::new(vec![0.0; 7]),
            gains,
            0.002,
            &[0.0; 7],
        );
        assert!(matches!(r, Err(RobotError::Dimension { .. })));
    }

    #[test]
    fn smallest_eigenvalue_of_a_symmetric_3x3_matrix_is_found() {
        let a = [[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 5.0]];
        assert!((sym3_min_eig(&a) - 1.0).abs() < 1e-12);
        let d = [[3.0, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 2.0]];
        assert_eq!(sym3_min_eig(&d), 0.5);
    }
}
