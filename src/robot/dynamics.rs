//! Rigid-body dynamics of a [`Chain`]: recursive Newton–Euler (RNEA), mass matrix, gravity
//! torques, forward dynamics and a fixed-step plant integrator.
//!
//! Equation of motion: `M(q) q̈ + C(q, q̇) q̇ + g(q) + B q̇ = τ`, with `B = diag(b_i)` the optional
//! viscous friction (zero for the stock arms). [`Chain::rnea`] returns the right-hand side τ for
//! given `(q, q̇, q̈)`, friction included.
//!
//! # RNEA (Spong/Craig form in link frames)
//! With `R_i` the rotation of `A_i(q_i)`, `z = (0,0,1)`, `r_i = (a_i, d_i sα_i, d_i cα_i)` the
//! origin of frame i seen from frame i−1 (in frame i), `c_i` the COM and `I_i` the inertia about
//! the COM (frame i), and the base "accelerating upwards" `a_0 = −g`, `ω_0 = ω̇_0 = 0`:
//!
//! ```text
//! forward  ω_i  = R_iᵀ (ω_{i−1} + z q̇_i)
//!          ω̇_i  = R_iᵀ (ω̇_{i−1} + z q̈_i + ω_{i−1} × z q̇_i)
//!          a_i  = R_iᵀ a_{i−1} + ω̇_i × r_i + ω_i × (ω_i × r_i)
//!          a_ci = a_i + ω̇_i × c_i + ω_i × (ω_i × c_i)
//!          F_i  = m_i a_ci,   N_i = I_i ω̇_i + ω_i × I_i ω_i
//! backward f_i  = R_{i+1} f_{i+1} + F_i
//!          n_i  = R_{i+1} n_{i+1} + r_i × (R_{i+1} f_{i+1}) + (r_i + c_i) × F_i + N_i
//!          τ_i  = n_i · (R_iᵀ z) + b_i q̇_i
//! ```
//!
//! `n_i` is the moment about the origin of frame i−1 (on joint axis i); the `r_i × f` term is
//! what carries the WAM's a ≠ 0 offsets of joints 3–4 and must not be dropped.

use crate::robot::chain::Chain;
use crate::robot::math::{self, Mat3, Vec3, add, cross, dot, mat_t_vec, mat_vec, scale};
use crate::robot::{Result, RobotError};

impl Chain {
    /// Inverse dynamics τ = M(q) q̈ + C(q, q̇) q̇ + g(q) + B q̇ by recursive Newton–Euler.
    pub fn rnea(&self, q: &[f64], qd: &[f64], qdd: &[f64]) -> Result<Vec<f64>> {
        self.check_q("q", q)?;
        self.check_q("qd", qd)?;
        self.check_q("qdd", qdd)?;
        let mut tau = vec![0.0; self.dof()];
        self.rnea_into(q, Some(qd), qdd, true, &mut tau);
        Ok(tau)
    }

    /// RNEA core without length checks. `qd = None` means q̇ = 0; `gravity = false` drops g.
    pub(crate) fn rnea_into(
        &self,
        q: &[f64],
        qd: Option<&[f64]>,
        qdd: &[f64],
        gravity: bool,
        tau: &mut [f64],
    ) {
        let n = self.dof();
        // per link: rotation R_i, offset r_i, and (F_i, N_i + (r_i + c_i) × F_i)
        let mut fwd: Vec<(Mat3, Vec3, Vec3, Vec3)> = Vec::with_capacity(n);
        let mut w: Vec3 = [0.0; 3];
        let mut dw: Vec3 = [0.0; 3];
        let mut acc: Vec3 = if gravity {
            scale(-1.0, self.gravity)
        } else {
            [0.0; 3]
        };
        for (i, link) in self.links.iter().enumerate() {
            let (sq, cq) = q[i].sin_cos();
            let (sa, ca) = link.dh.alpha.sin_cos();
            let rot = [
                [cq, -sq * ca, sq * sa],
                [sq, cq * ca, -cq * sa],
                [0.0, sa, ca],
            ];
            let r = [link.dh.a, link.dh.d * sa, link.dh.d * ca];
            let qdi = qd.map_or(0.0, |v| v[i]);
            let zq = [0.0, 0.0, qdi];
            let w_prev = w;
            w = mat_t_vec(&rot, add(w_prev, zq));
            dw = mat_t_vec(&rot, add(add(dw, [0.0, 0.0, qdd[i]]), cross(w_prev, zq)));
            acc = add(
                add(mat_t_vec(&rot, acc), cross(dw, r)),
                cross(w, cross(w, r)),
            );
            let c = link.inertial.com;
            let ac = add(add(acc, cross(dw, c)), cross(w, cross(w, c)));
            let f = scale(link.inertial.mass, ac);
            let iw = mat_vec(&link.inertial.inertia, w);
            let nn = add(mat_vec(&link.inertial.inertia, dw), cross(w, iw));
            fwd.push((rot, r, f, add(nn, cross(add(r, c), f))));
        }
        let mut f_next: Vec3 = [0.0; 3];
        let mut n_next: Vec3 = [0.0; 3];
        for i in (0..n).rev() {
            let (rot, r, force, moment) = &fwd[i];
            let (fc, nc) = if i + 1 < n {
                let rn = &fwd[i + 1].0;
                (mat_vec(rn, f_next), mat_vec(rn, n_next))
            } else {
                ([0.0; 3], [0.0; 3])
            };
            let f = add(fc, *force);
            let m = add(add(nc, cross(*r, fc)), *moment);
            // joint axis z_{i-1} in frame i = R_iᵀ z = third row of R_i
            tau[i] = dot(m, rot[2]) + qd.map_or(0.0, |v| self.links[i].viscous_friction * v[i]);
            f_next = f;
            n_next = m;
        }
    }

    /// Gravity torques g(q) = RNEA(q, 0, 0).
    pub fn gravity_torques(&self, q: &[f64]) -> Result<Vec<f64>> {
        self.check_q("q", q)?;
        let n = self.dof();
        let mut tau = vec![0.0; n];
        self.rnea_into(q, None, &vec![0.0; n], true, &mut tau);
        Ok(tau)
    }

    /// Joint-space mass matrix M(q), n×n row-major, by the composite-rigid-body method.
    ///
    /// With everything in the base frame: the composite body `C_j` (links j..n) has mass `m_j`,
    /// COM `c_j` and inertia `I_j` about it. A unit acceleration of joint j (zero velocity, no
    /// gravity) spins `C_j` about axis `z_{j−1}` through `o_{j−1}`, needing
    /// `F_j = m_j z_{j−1} × (c_j − o_{j−1})` and `N_j = I_j z_{j−1}`, so for i ≤ j
    /// `M_ij = M_ji = z_{i−1} · (N_j + (c_j − o_{i−1}) × F_j)`.
    pub fn mass_matrix(&self, q: &[f64]) -> Result<Vec<f64>> {
        self.check_q("q", q)?;
        Ok(self.mass_matrix_unchecked(q))
    }

    pub(crate) fn mass_matrix_unchecked(&self, q: &[f64]) -> Vec<f64> {
        let n = self.dof();
        let frames = self.frames_unchecked(q);
        // joint axes z_{i-1} and points o_{i-1}
        let axis = |i: usize| -> (Vec3, Vec3) {
            if i == 0 {
                ([0.0, 0.0, 1.0], [0.0; 3])
            } else {
                let f = &frames[i - 1];
                ([f.r[0][2], f.r[1][2], f.r[2][2]], f.p)
            }
        };
        let mut m = vec![0.0; n * n];
        let mut mass = 0.0;
        let mut com: Vec3 = [0.0; 3];
        let mut inertia: Mat3 = [[0.0; 3]; 3];
        for j in (0..n).rev() {
            let link = &self.links[j];
            let f = &frames[j];
            let mj = link.inertial.mass;
            let cj = f.apply(link.inertial.com);
            let ij = math::rotate_inertia(&f.r, &link.inertial.inertia);
            let total = mass + mj;
            let c = if total > 0.0 {
                scale(1.0 / total, add(scale(mass, com), scale(mj, cj)))
            } else {
                [0.0; 3]
            };
            inertia = math::mat_add(
                &math::mat_add(&inertia, &math::steiner(mass, math::sub(com, c))),
                &math::mat_add(&ij, &math::steiner(mj, math::sub(cj, c))),
            );
            mass = total;
            com = c;
            let (z, o) = axis(j);
            let force = scale(mass, cross(z, math::sub(com, o)));
            let torque = mat_vec(&inertia, z);
            for i in 0..=j {
                let (zi, oi) = axis(i);
                let v = dot(zi, add(torque, cross(math::sub(com, oi), force)));
                m[i * n + j] = v;
                m[j * n + i] = v;
            }
        }
        m
    }

    /// Forward dynamics: solve `M(q) q̈ = τ − RNEA(q, q̇, 0)` by Cholesky.
    pub fn forward_dynamics(&self, q: &[f64], qd: &[f64], tau: &[f64]) -> Result<Vec<f64>> {
        self.check_q("q", q)?;
        self.check_q("qd", qd)?;
        self.check_q("tau", tau)?;
        self.forward_dynamics_unchecked(q, qd, tau)
    }

    pub(crate) fn forward_dynamics_unchecked(
        &self,
        q: &[f64],
        qd: &[f64],
        tau: &[f64],
    ) -> Result<Vec<f64>> {
        let n = self.dof();
        let mut bias = vec![0.0; n];
        self.rnea_into(q, Some(qd), &vec![0.0; n], true, &mut bias);
        let mut rhs: Vec<f64> = tau.iter().zip(&bias).map(|(t, b)| t - b).collect();
        let mut m = self.mass_matrix_unchecked(q);
        if !math::cholesky_solve_in_place(&mut m, n, &mut rhs) {
            return Err(RobotError::NotPositiveDefinite);
        }
        Ok(rhs)
    }

    /// Total mechanical energy `½ q̇ᵀ M q̇ − Σ m_i gᵀ p_ci` (J).
    pub fn energy(&self, q: &[f64], qd: &[f64]) -> Result<f64> {
        self.check_q("qd", qd)?;
        let m = self.mass_matrix(q)?;
        let n = self.dof();
        let mut kin = 0.0;
        for i in 0..n {
            for j in 0..n {
                kin += 0.5 * qd[i] * m[i * n + j] * qd[j];
            }
        }
        let pot: f64 = self
            .com_positions(q)?
            .iter()
            .zip(&self.links)
            .map(|(p, l)| -l.inertial.mass * dot(self.gravity, *p))
            .sum();
        Ok(kin + pot)
    }

    /// Advance the plant `(q, q̇)` by `dt` with the torque held constant (zero-order hold),
    /// using `substeps` classical RK4 steps.
    pub fn integrate_rk4(
        &self,
        q: &mut [f64],
        qd: &mut [f64],
        tau: &[f64],
        dt: f64,
        substeps: usize,
    ) -> Result<()> {
        self.check_q("q", q)?;
        self.check_q("qd", qd)?;
        self.check_q("tau", tau)?;
        if substeps == 0 || dt.is_nan() || dt <= 0.0 {
            return Err(RobotError::InvalidParameter {
                what: "dt/substeps",
                reason: "need dt > 0 and substeps ≥ 1".into(),
            });
        }
        let h = dt / substeps as f64;
        let n = self.dof();
        for _ in 0..substeps {
            let q0 = q.to_vec();
            let v0 = qd.to_vec();
            let a1 = self.forward_dynamics_unchecked(&q0, &v0, tau)?;
            let q2: Vec<f64> = (0..n).map(|i| q0[i] + 0.5 * h * v0[i]).collect();
            let v2: Vec<f64> = (0..n).map(|i| v0[i] + 0.5 * h * a1[i]).collect();
            let a2 = self.forward_dynamics_unchecked(&q2, &v2, tau)?;
            let q3: Vec<f64> = (0..n).map(|i| q0[i] + 0.5 * h * v2[i]).collect();
            let v3: Vec<f64> = (0..n).map(|i| v0[i] + 0.5 * h * a2[i]).collect();
            let a3 = self.forward_dynamics_unchecked(&q3, &v3, tau)?;
            let q4: Vec<f64> = (0..n).map(|i| q0[i] + h * v3[i]).collect();
            let v4: Vec<f64> = (0..n).map(|i| v0[i] + h * a3[i]).collect();
            let a4 = self.forward_dynamics_unchecked(&q4, &v4, tau)?;
            for i in 0..n {
                q[i] = q0[i] + h / 6.0 * (v0[i] + 2.0 * v2[i] + 2.0 * v3[i] + v4[i]);
                qd[i] = v0[i] + h / 6.0 * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i]);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use crate::robot::{master, wam};

    fn state(n: usize, seed: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let f =
            |k: f64| -> Vec<f64> { (0..n).map(|i| (seed * k + 1.7 * i as f64).sin()).collect() };
        (f(1.0), f(2.3), f(3.1))
    }

    #[test]
    fn wam_gravity_at_zero_posture_matches_the_published_values() {
        let g = wam().gravity_torques(&[0.0; 7]).unwrap();
        let expected = [0.0, -0.14709, 0.0, 1.21245, 0.0, 0.00013, 0.0];
        for (gi, ei) in g.iter().zip(expected) {
            assert!((gi - ei).abs() < 5e-6, "{g:?}");
        }
    }

    #[test]
    fn mass_matrix_is_symmetric_positive_definite() {
        for chain in [wam(), master(), wam().subset(4, &[0.3; 7]).unwrap()] {
            let n = chain.dof();
            for s in 0..5 {
                let (q, _, _) = state(n, s as f64);
                let m = chain.mass_matrix(&q).unwrap();
                for i in 0..n {
                    for j in 0..n {
                        assert!((m[i * n + j] - m[j * n + i]).abs() < 1e-14);
                    }
                }
                let mut l = m.clone();
                assert!(crate::robot::math::cholesky_in_place(&mut l, n));
            }
        }
    }

    #[test]
    fn mass_matrix_times_acceleration_equals_rnea_minus_bias() {
        for chain in [wam(), master().with_viscous_friction(0.3)] {
            let n = chain.dof();
            let (q, qd, qdd) = state(n, 0.7);
            let m = chain.mass_matrix(&q).unwrap();
            let full = chain.rnea(&q, &qd, &qdd).unwrap();
            let bias = chain.rnea(&q, &qd, &vec![0.0; n]).unwrap();
            for i in 0..n {
                let mq: f64 = (0..n).map(|j| m[i * n + j] * qdd[j]).sum();
                assert!((mq - (full[i] - bias[i])).abs() < 1e-10);
            }
        }
    }

    #[test]
    fn forward_dynamics_inverts_rnea() {
        for chain in [wam(), master()] {
            let n = chain.dof();
            let (q, qd, qdd) = state(n, 1.9);
            let tau = chain.rnea(&q, &qd, &qdd).unwrap();
            let back = chain.forward_dynamics(&q, &qd, &tau).unwrap();
            for i in 0..n {
                assert!((back[i] - qdd[i]).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn a_subset_has_the_dynamics_of_the_full_chain_with_locked_joints_held() {
        let full = master();
        let lock = [0.2, -0.4, 0.5, 1.1, -0.3, 0.8, 0.4, -0.6];
        let sub = full.subset(5, &lock).unwrap();
        let (q5, qd5, qdd5) = state(5, 0.4);
        let mut q = lock.to_vec();
        q[..5].copy_from_slice(&q5);
        let mut qd = vec![0.0; 8];
        qd[..5].copy_from_slice(&qd5);
        let mut qdd = vec![0.0; 8];
        qdd[..5].copy_from_slice(&qdd5);
        let tf = full.rnea(&q, &qd, &qdd).unwrap();
        let ts = sub.rnea(&q5, &qd5, &qdd5).unwrap();
        for i in 0..5 {
            assert!((tf[i] - ts[i]).abs() < 1e-10);
        }
    }

    #[test]
    fn the_unforced_frictionless_plant_conserves_energy_within_1e_5_joule_over_10_s() {
        // RK4 at h = 0.25 ms; the drift falls as ~h⁴ (1e-2 J at h = 1 ms for the Master),
        // so it measures the integrator, and a wrong Coriolis term would not converge.
        for chain in [wam(), master()] {
            let n = chain.dof();
            let (mut q, _, _) = state(n, 0.3);
            let mut qd: Vec<f64> = (0..n)
                .map(|i| 0.5 * (0.69 + 1.7 * i as f64).sin())
                .collect();
            let e0 = chain.energy(&q, &qd).unwrap();
            let zero = vec![0.0; n];
            for _ in 0..2000 {
                chain
                    .integrate_rk4(&mut q, &mut qd, &zero, 0.005, 20)
                    .unwrap();
            }
            let e1 = chain.energy(&q, &qd).unwrap();
            assert!((e1 - e0).abs() < 1e-5, "{}: drift {}", chain.name, e1 - e0);
        }
    }

    #[test]
    fn viscous_friction_dissipates_energy() {
        let chain = master().with_viscous_friction(0.05);
        let (mut q, mut qd, _) = state(8, 0.3);
        let e0 = chain.energy(&q, &qd).unwrap();
        for _ in 0..200 {
            chain
                .integrate_rk4(&mut q, &mut qd, &[0.0; 8], 0.005, 20)
                .unwrap();
        }
        assert!(chain.energy(&q, &qd).unwrap() < e0);
    }
}
