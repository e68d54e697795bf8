//! Serial revolute chains described by a standard (Spong) Denavit–Hartenberg table.
//!
//! Link `i` (1-based) carries DH frame `i`; joint `i` rotates about the z axis of frame `i−1`:
//!
//! ```text
//! A_i(q_i) = Rz(q_i) · Tz(d_i) · Tx(a_i) · Rx(α_i)
//!
//!            ⎡ cq  −sq·cα   sq·sα   a·cq ⎤
//!          = ⎢ sq   cq·cα  −cq·sα   a·sq ⎥ ,   T_0^i = A_1 ⋯ A_i
//!            ⎢ 0     sα      cα      d   ⎥
//!            ⎣ 0     0       0       1   ⎦
//! ```
//!
//! The end-effector point is the origin of `T_0^n · tool`; `tool` is the identity for a full
//! arm and the folded transform of the locked distal joints for a [`Chain::subset`].

use crate::robot::math::{
    self, Iso, Mat3, Vec3, add, cross, mat_vec, rotate_inertia, scale, steiner, sub,
};
use crate::robot::{Result, RobotError, check_len};

/// One row of a standard DH table.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Dh {
    /// Link length a_i (m), along x_i.
    pub a: f64,
    /// Link twist α_i (rad), about x_i.
    pub alpha: f64,
    /// Link offset d_i (m), along z_{i−1}.
    pub d: f64,
}

impl Dh {
    /// `A_i(q) = Rz(q)·Tz(d)·Tx(a)·Rx(α)`.
    pub fn transform(&self, q: f64) -> Iso {
        let (sq, cq) = q.sin_cos();
        let (sa, ca) = self.alpha.sin_cos();
        Iso {
            r: [
                [cq, -sq * ca, sq * sa],
                [sq, cq * ca, -cq * sa],
                [0.0, sa, ca],
            ],
            p: [self.a * cq, self.a * sq, self.d],
        }
    }

    /// Origin of frame i relative to frame i−1, expressed in frame i: `(a, d·sα, d·cα)`.
    pub fn offset_in_child(&self) -> Vec3 {
        let (sa, ca) = self.alpha.sin_cos();
        [self.a, self.d * sa, self.d * ca]
    }
}

/// Rigid-body inertial parameters of a link, in its own DH frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Inertial {
    /// Mass (kg).
    pub mass: f64,
    /// Centre of mass in frame i (m).
    pub com: Vec3,
    /// Inertia tensor about the COM, axes of frame i (kg·m²), symmetric.
    pub inertia: Mat3,
}

impl Inertial {
    /// From the six independent inertia entries `(Ixx, Ixy, Ixz, Iyy, Iyz, Izz)`.
    pub fn new(mass: f64, com: Vec3, i: [f64; 6]) -> Inertial {
        Inertial {
            mass,
            com,
            inertia: [[i[0], i[1], i[2]], [i[1], i[3], i[4]], [i[2], i[4], i[5]]],
        }
    }

    /// Merge a body given in another frame `x` (child→this) into this one: total mass,
    /// combined COM, and inertia about the combined COM by the parallel-axis theorem.
    pub fn merged(&self, other: &Inertial, x: &Iso) -> Inertial {
        let c2 = x.apply(other.com);
        let i2 = rotate_inertia(&x.r, &other.inertia);
        let m = self.mass + other.mass;
        if m <= 0.0 {
            return Inertial {
                mass: 0.0,
                com: [0.0; 3],
                inertia: [[0.0; 3]; 3],
            };
        }
        let c = scale(
            1.0 / m,
            add(scale(self.mass, self.com), scale(other.mass, c2)),
        );
        let a = math::mat_add(&self.inertia, &steiner(self.mass, sub(self.com, c)));
        let b = math::mat_add(&i2, &steiner(other.mass, sub(c2, c)));
        Inertial {
            mass: m,
            com: c,
            inertia: math::mat_add(&a, &b),
        }
    }
}

/// A revolute link: DH row, limits and inertial parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Link {
    /// DH parameters.
    pub dh: Dh,
    /// Lower joint limit (rad).
    pub lower: f64,
    /// Upper joint limit (rad).
    pub upper: f64,
    /// Symmetric torque limit |τ_i| ≤ torque_limit (N·m).
    pub torque_limit: f64,
    /// Inertial parameters of the link (in frame i).
    pub inertial: Inertial,
    /// Viscous joint friction coefficient b_i (N·m·s/rad); the joint needs τ_f = b_i q̇_i.
    /// Zero (off) for both stock arms.
    pub viscous_friction: f64,
}

/// A serial chain of revolute joints with a fixed base at the world origin.
#[derive(Clone, Debug, PartialEq)]
pub struct Chain {
    /// Human-readable name, e.g. `"wam"`.
    pub name: String,
    /// Links 1..n.
    pub links: Vec<Link>,
    /// Fixed transform from the last DH frame to the end-effector frame.
    pub tool: Iso,
    /// Gravity in the base frame (m/s²).
    pub gravity: Vec3,
}

impl Chain {
    /// Number of joints.
    pub fn dof(&self) -> usize {
        self.links.len()
    }

    /// Lower joint limits.
    pub fn lower_limits(&self) -> Vec<f64> {
        self.links.iter().map(|l| l.lower).collect()
    }

    /// Upper joint limits.
    pub fn upper_limits(&self) -> Vec<f64> {
        self.links.iter().map(|l| l.upper).collect()
    }

    /// Torque limits.
    pub fn torque_limits(&self) -> Vec<f64> {
        self.links.iter().map(|l| l.torque_limit).collect()
    }

    /// Set the same viscous friction coefficient on every joint (0 switches friction off).
    pub fn with_viscous_friction(mut self, b: f64) -> Chain {
        for l in &mut self.links {
            l.viscous_friction = b;
        }
        self
    }

    /// Validate a joint vector's length.
    pub fn check_q(&self, what: &'static str, q: &[f64]) -> Result<()> {
        check_len(what, q, self.dof())
    }

    /// Transforms of every DH frame in the base: `[T_0^1, …, T_0^n]`.
    pub fn frames(&self, q: &[f64]) -> Result<Vec<Iso>> {
        self.check_q("q", q)?;
        Ok(self.frames_unchecked(q))
    }

    pub(crate) fn frames_unchecked(&self, q: &[f64]) -> Vec<Iso> {
        let mut t = Iso::IDENTITY;
        self.links
            .iter()
            .zip(q)
            .map(|(l, &qi)| {
                t = t.compose(&l.dh.transform(qi));
                t
            })
            .collect()
    }

    /// End-effector transform `T_0^n · tool`.
    pub fn ee_transform(&self, q: &[f64]) -> Result<Iso> {
        self.check_q("q", q)?;
        Ok(self.ee_unchecked(q))
    }

    pub(crate) fn ee_unchecked(&self, q: &[f64]) -> Iso {
        let mut t = Iso::IDENTITY;
        for (l, &qi) in self.links.iter().zip(q) {
            t = t.compose(&l.dh.transform(qi));
        }
        t.compose(&self.tool)
    }

    /// End-effector position (m) in the base frame.
    pub fn ee_position(&self, q: &[f64]) -> Result<Vec3> {
        Ok(self.ee_transform(q)?.p)
    }

    /// Geometric Jacobian of the end-effector point, 6×n, rows `(v; ω)` in the base frame
    /// (Pinocchio's `LOCAL_WORLD_ALIGNED`): column i is `(z_{i−1} × (p − o_{i−1}); z_{i−1})`.
    /// Returned row-major as six rows of length n.
    pub fn jacobian(&self, q: &[f64]) -> Result<[Vec<f64>; 6]> {
        self.check_q("q", q)?;
        let n = self.dof();
        let frames = self.frames_unchecked(q);
        let p = self.ee_unchecked(q).p;
        let mut j: [Vec<f64>; 6] = std::array::from_fn(|_| vec![0.0; n]);
        for i in 0..n {
            let (z, o) = if i == 0 {
                ([0.0, 0.0, 1.0], [0.0; 3])
            } else {
                let f = &frames[i - 1];
                ([f.r[0][2], f.r[1][2], f.r[2][2]], f.p)
            };
            let v = cross(z, sub(p, o));
            for r in 0..3 {
                j[r][i] = v[r];
                j[r + 3][i] = z[r];
            }
        }
        Ok(j)
    }

    /// Position rows (3×n) of [`Chain::jacobian`].
    pub fn position_jacobian(&self, q: &[f64]) -> Result<[Vec<f64>; 3]> {
        let [a, b, c, _, _, _] = self.jacobian(q)?;
        Ok([a, b, c])
    }

    /// The reduced chain with the first `k` joints enabled and joints `k+1..n` locked at
    /// `q_lock[k..n]` (`q_lock` is a full-length posture; its first k entries are ignored).
    ///
    /// Locked joints are folded away exactly: the bodies of links k+1..n are merged into link k
    /// (mass, COM and parallel-axis inertia in frame k at the locked posture) and the
    /// end-effector offset becomes the constant `tool = A_{k+1}(q_{k+1}) ⋯ A_n(q_n) · tool`.
    /// Dynamics and kinematics of the reduced chain equal those of the full chain with the
    /// locked joints held fixed.
    pub fn subset(&self, k: usize, q_lock: &[f64]) -> Result<Chain> {
        let n = self.dof();
        if k == 0 || k > n {
            return Err(RobotError::SubsetOutOfRange { k, n });
        }
        self.check_q("q_lock", q_lock)?;
        let mut links: Vec<Link> = self.links[..k].to_vec();
        let mut x = Iso::IDENTITY; // frame j in frame k
        let mut inertial = links[k - 1].inertial;
        for (link, &qj) in self.links[k..].iter().zip(&q_lock[k..]) {
            x = x.compose(&link.dh.transform(qj));
            inertial = inertial.merged(&link.inertial, &x);
        }
        links[k - 1].inertial = inertial;
        Ok(Chain {
            name: format!("{}[1..{k}]", self.name),
            links,
            tool: x.compose(&self.tool),
            gravity: self.gravity,
        })
    }

    /// Clamp a posture into the joint limits.
    pub fn clamp_to_limits(&self, q: &mut [f64]) {
        for (qi, l) in q.iter_mut().zip(&self.links) {
            *qi = qi.clamp(l.lower, l.upper);
        }
    }

    /// Largest amount (rad) by which `q` exceeds a joint limit (0 when within limits).
    pub fn limit_violation(&self, q: &[f64]) -> f64 {
        q.iter()
            .zip(&self.links)
            .map(|(&qi, l)| (l.lower - qi).max(qi - l.upper).max(0.0))
            .fold(0.0, f64::max)
    }

    /// Centre of mass of each link in the base frame.
    pub fn com_positions(&self, q: &[f64]) -> Result<Vec<Vec3>> {
        let frames = self.frames(q)?;
        Ok(frames
            .iter()
            .zip(&self.links)
            .map(|(f, l)| add(mat_vec(&f.r, l.inertial.com), f.p))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::{master, wam};

    #[test]
    fn wam_flange_is_at_0_91_m_straight_up_at_zero_posture() {
        let p = wam().ee_position(&[0.0; 7]).unwrap();
        assert!(p[0].abs() < 1e-12 && p[1].abs() < 1e-12);
        assert!((p[2] - 0.91).abs() < 1e-12);
    }

    #[test]
    fn jacobian_matches_central_finite_differences_of_forward_kinematics() {
        for chain in [wam(), master()] {
            let n = chain.dof();
            let q: Vec<f64> = (0..n).map(|i| 0.3 * (i as f64 + 1.0).sin()).collect();
            let j = chain.jacobian(&q).unwrap();
            let h = 1e-6;
            for c in 0..n {
                let mut qp = q.clone();
                let mut qm = q.clone();
                qp[c] += h;
                qm[c] -= h;
                let pp = chain.ee_position(&qp).unwrap();
                let pm = chain.ee_position(&qm).unwrap();
                for r in 0..3 {
                    let fd = (pp[r] - pm[r]) / (2.0 * h);
                    assert!((fd - j[r][c]).abs() < 1e-8, "{} J[{r}][{c}]", chain.name);
                }
                // angular rows: z axis of frame c-1 equals the rotation axis of joint c
                let ta = chain.ee_transform(&qp).unwrap().r;
                let tb = chain.ee_transform(&qm).unwrap().r;
                // ω̂ ≈ (Ṙ Rᵀ) skew part
                let rt = math::transpose(&chain.ee_transform(&q).unwrap().r);
                let mut d = [[0.0; 3]; 3];
                for a in 0..3 {
                    for b in 0..3 {
                        d[a][b] = (ta[a][b] - tb[a][b]) / (2.0 * h);
                    }
                }
                let w = math::mat_mul(&d, &rt);
                let omega = [w[2][1], w[0][2], w[1][0]];
                for r in 0..3 {
                    assert!((omega[r] - j[r + 3][c]).abs() < 1e-8);
                }
            }
        }
    }

    #[test]
    fn a_subset_has_the_same_end_effector_as_the_full_chain_with_locked_joints() {
        let chain = wam();
        let q = [0.1, 0.5, -0.2, 1.4, 0.3, -0.4, 0.7];
        let sub = chain.subset(4, &q).unwrap();
        let p_full = chain.ee_position(&q).unwrap();
        let p_sub = sub.ee_position(&q[..4]).unwrap();
        for r in 0..3 {
            assert!((p_full[r] - p_sub[r]).abs() < 1e-12);
        }
    }

    #[test]
    fn subset_sizes_outside_one_to_n_are_rejected() {
        let chain = wam();
        assert_eq!(
            chain.subset(0, &[0.0; 7]),
            Err(RobotError::SubsetOutOfRange { k: 0, n: 7 })
        );
        assert!(chain.subset(8, &[0.0; 7]).is_err());
        assert!(chain.subset(3, &[0.0; 6]).is_err());
    }

    #[test]
    fn wrong_length_joint_vectors_are_rejected_not_panicked_on() {
        assert!(matches!(
            wam().ee_position(&[0.0; 3]),
            Err(RobotError::Dimension {
                expected: 7,
                got: 3,
                ..
            })
        ));
    }
}
