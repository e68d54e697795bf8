//! The two arms of the paper: the Barrett WAM (7 DoF) and the Master stand-in (8 DoF), their
//! control rates, start postures and reachable trefoils.

use crate::robot::chain::{Chain, Dh, Inertial, Link};
use crate::robot::math::{Iso, norm, scale};
use crate::robot::tasks::Trefoil;
use std::f64::consts::FRAC_PI_2;

/// WAM control (and recording) rate, Hz.
pub const WAM_CONTROL_HZ: f64 = 500.0;
/// Master control (and recording) rate, Hz.
pub const MASTER_CONTROL_HZ: f64 = 480.0;

/// Gravity in the base frame (m/s²).
pub const GRAVITY: [f64; 3] = [0.0, 0.0, -9.81];

/// a, α, d, lower, upper, torque limit, mass, COM, (Ixx, Ixy, Ixz, Iyy, Iyz, Izz).
type WamRow = (f64, f64, f64, f64, f64, f64, f64, [f64; 3], [f64; 6]);

/// Barrett WAM, 7 DoF: standard DH from the WAM Arm User's Manual (Table 5) and libbarrett
/// `wam7w.conf`; inertials from libbarrett's "inertial specifications Sept 2008" (COM and
/// inertia about the COM in DH frame i); torque limits (25, 20, 15, 15, 5, 5, 5) N·m.
/// Base frame at the J1/J2 intersection; at q = 0 the arm points up, flange at z = 0.91 m.
pub fn wam() -> Chain {
    #[rustfmt::skip]
    let table: [WamRow; 7] = [
        (0.0, -FRAC_PI_2, 0.0, -2.6, 2.6, 25.0, 10.7677, [-0.00443, 0.12189, -0.00066],
         [0.13488033, -0.00213041, -0.00012485, 0.11328369, 0.00068555, 0.09046330]),
        (0.0, FRAC_PI_2, 0.0, -2.0, 2.0, 20.0, 3.8749, [-0.00237, 0.03106, 0.01542],
         [0.02140958, 0.00027172, 0.00002461, 0.01377875, -0.00181920, 0.01558906]),
        (0.045, -FRAC_PI_2, 0.55, -2.8, 2.8, 15.0, 1.8023, [-0.03826, 0.20751, 0.00003],
         [0.05911077, -0.00249612, 0.00000738, 0.00324550, -0.00001767, 0.05927043]),
        (-0.045, FRAC_PI_2, 0.0, -0.9, 3.1, 15.0, 2.17266212, [0.00553408, 0.00006822, 0.11927695],
         [0.01067491, 0.00004503, -0.00135557, 0.01058659, -0.00011002, 0.00282036]),
        (0.0, -FRAC_PI_2, 0.30, -4.76, 1.24, 5.0, 0.35655692, [0.00005483, 0.02886286, 0.00148493],
         [0.00037112, -8e-8, -3e-8, 0.00019434, -0.00001613, 0.00038209]),
        (0.0, FRAC_PI_2, 0.0, -1.6, 1.6, 5.0, 0.40915886, [-0.00005923, -0.01686123, 0.02419052],
         [0.00054889, 1.9e-7, -1e-7, 0.00023846, -0.00004430, 0.00045133]),
        (0.0, 0.0, 0.06, -3.0, 3.0, 5.0, 0.07548270, [0.00014836, 0.00007252, -0.00335185],
         [0.00003911, 1.9e-7, 0.0, 0.00003877, 0.0, 0.00007614]),
    ];
    Chain {
        name: "wam".into(),
        links: table
            .iter()
            .map(|&(a, alpha, d, lower, upper, tl, m, c, i)| Link {
                dh: Dh { a, alpha, d },
                lower,
                upper,
                torque_limit: tl,
                inertial: Inertial::new(m, c, i),
                viscous_friction: 0.0,
            })
            .collect(),
        tool: Iso::IDENTITY,
        gravity: GRAVITY,
    }
}

/// Radius (m) of the cylinders and spheres that stand in for the Master's link inertias.
pub const MASTER_LINK_RADIUS: f64 = 0.05;

/// **Stand-in** for the Sarcos Master arm, 8 DoF.
///
/// No kinematic or inertial data of the Sarcos Master arm is public, so this is not that arm: it
/// is an anthropomorphic 7-DoF chain with KUKA-iiwa-like geometry plus a short distal "finger"
/// joint (a = 0.08 m), so that its geometry and dimension differ from the WAM's, as in the paper.
///
/// Inertias are synthetic: each link is a uniform solid cylinder of radius 0.05 m along the
/// segment from the previous frame's origin to its own (COM at the midpoint); a link of zero
/// length is a solid sphere of radius 0.05 m at its frame's origin.
///
/// Torque limits are not part of any source; they are iiwa-7-like
/// (176, 176, 110, 110, 110, 40, 40) N·m for joints 1–7 and 5 N·m for the light finger, at least
/// twice the largest static gravity torque each joint sees anywhere in its limits.
pub fn master() -> Chain {
    #[rustfmt::skip]
    let table: [(f64, f64, f64, f64, f64, f64); 8] = [
        // a, alpha, d, limit, mass, torque limit
        (0.0, -FRAC_PI_2, 0.36, 2.967, 5.76, 176.0),
        (0.0, FRAC_PI_2, 0.0, 2.094, 6.35, 176.0),
        (0.0, FRAC_PI_2, 0.42, 2.967, 3.5, 110.0),
        (0.0, -FRAC_PI_2, 0.0, 2.094, 3.5, 110.0),
        (0.0, -FRAC_PI_2, 0.40, 2.967, 3.5, 110.0),
        (0.0, FRAC_PI_2, 0.0, 2.094, 1.8, 40.0),
        (0.0, -FRAC_PI_2, 0.126, 3.054, 1.2, 40.0),
        (0.08, 0.0, 0.0, 1.5, 0.3, 5.0),
    ];
    Chain {
        name: "master".into(),
        links: table
            .iter()
            .map(|&(a, alpha, d, lim, m, tl)| {
                let dh = Dh { a, alpha, d };
                Link {
                    dh,
                    lower: -lim,
                    upper: lim,
                    torque_limit: tl,
                    inertial: segment_inertial(m, &dh, MASTER_LINK_RADIUS),
                    viscous_friction: 0.0,
                }
            })
            .collect(),
        tool: Iso::IDENTITY,
        gravity: GRAVITY,
    }
}

/// Uniform solid cylinder of radius `r` from the previous frame's origin to this frame's origin
/// (COM at the midpoint, in frame i), or a solid sphere at the origin if the segment has zero
/// length. Cylinder: axial `m r²/2`, transverse `m (3r² + L²)/12`; sphere `2 m r²/5`.
pub fn segment_inertial(mass: f64, dh: &Dh, r: f64) -> Inertial {
    // origin of frame i-1 seen from frame i is −(a, d sα, d cα)
    let seg = scale(-1.0, dh.offset_in_child());
    let len = norm(seg);
    if len < 1e-12 {
        let s = 0.4 * mass * r * r;
        return Inertial::new(mass, [0.0; 3], [s, 0.0, 0.0, s, 0.0, s]);
    }
    let u = scale(1.0 / len, seg);
    let axial = 0.5 * mass * r * r;
    let trans = mass * (3.0 * r * r + len * len) / 12.0;
    let mut inertia = [[0.0; 3]; 3];
    for (i, row) in inertia.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            let e = if i == j { trans } else { 0.0 };
            *v = e + (axial - trans) * u[i] * u[j];
        }
    }
    Inertial {
        mass,
        com: scale(0.5, seg),
        inertia,
    }
}

/// WAM start posture (rad): upper arm nearly upright (q2 = 0.1), elbow bent 1.9 rad, wrist
/// pitched 1.1 rad, hand ≈ 0.37 m in front of the base at z ≈ 0.42 m. The WAM's shoulder limit
/// of 20 N·m allows little forward lean (at q2 = 0.6, q4 = 1.6 gravity alone needs 18.8 N·m),
/// so the arm works close over its base; all joints are well inside their limits and away from
/// the stretched-elbow singularity. Also the null-space rest posture.
pub fn wam_start_posture() -> Vec<f64> {
    vec![0.0, 0.1, 0.0, 1.9, 0.0, 1.1, 0.0]
}

/// Master start posture (rad): the analogous bent-elbow pose in front of the robot, all
/// joints away from their limits and from the singular stretched pose.
pub fn master_start_posture() -> Vec<f64> {
    vec![0.0, 0.6, 0.0, -1.4, 0.0, 0.6, 0.0, 0.3]
}

/// The WAM's trefoil: scale 0.04 m (≈ 0.24 × 0.16 × 0.08 m), period 8 s, 1 s ramp-in, starting
/// at the end effector of `q_start` (a full or subset posture of `chain`).
pub fn wam_trefoil(chain: &Chain, q_start: &[f64]) -> crate::robot::Result<Trefoil> {
    Trefoil::starting_at(chain.ee_position(q_start)?, 0.04, 8.0, 1.0)
}

/// The Master's trefoil: scale 0.05 m, period 8 s (same speed of traversal per loop as the
/// WAM), 1 s ramp-in, starting at the end effector of `q_start`.
pub fn master_trefoil(chain: &Chain, q_start: &[f64]) -> crate::robot::Result<Trefoil> {
    Trefoil::starting_at(chain.ee_position(q_start)?, 0.05, 8.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn master_zero_length_links_are_spheres_and_others_cylinders_with_midpoint_com() {
        let m = master();
        let l2 = &m.links[1].inertial;
        assert_eq!(l2.com, [0.0; 3]);
        assert!((l2.inertia[0][0] - 0.4 * 6.35 * 0.0025).abs() < 1e-15);
        let l1 = &m.links[0].inertial;
        // d = 0.36 along z0, which is -y1 for alpha = -pi/2: COM at (0, 0.18, 0) in frame 1
        assert!((l1.com[1] - 0.18).abs() < 1e-12 && l1.com[2].abs() < 1e-12);
        assert!((l1.inertia[1][1] - 0.5 * 5.76 * 0.0025).abs() < 1e-12);
    }

    #[test]
    fn master_torque_limits_exceed_twice_the_static_gravity_load_on_a_grid() {
        let m = master();
        let mut worst = [0.0f64; 8];
        for k in 0..400 {
            let q: Vec<f64> = m
                .links
                .iter()
                .enumerate()
                .map(|(i, l)| {
                    l.lower + (l.upper - l.lower) * (((k * (i + 3) * 7919) % 101) as f64 / 100.0)
                })
                .collect();
            let g = m.gravity_torques(&q).unwrap();
            for i in 0..8 {
                worst[i] = worst[i].max(g[i].abs());
            }
        }
        for (w, l) in worst.iter().zip(&m.links) {
            assert!(2.0 * w <= l.torque_limit, "{worst:?}");
        }
    }
}
