//! Recording: simulate an arm doing a task and return its data set (pure, no I/O).
//!
//! Each control tick k at `t_k = k / f_c`: the controller reads the true state `(q, q̇)` and
//! outputs τ_k (saturated); the recorded acceleration is the plant's own
//! `q̈_k = FD(q, q̇, τ_k)` at that instant, so with noise off `τ_k = RNEA(q_k, q̇_k, q̈_k)` holds to
//! rounding. The plant then advances with τ_k held (zero-order hold) for one control period by
//! `substeps` RK4 steps.
//!
//! Columns: `t, q1..qn, dq1..dqn, ddq1..ddqn, tau1..taun, x, y, z` (x, y, z = end effector).
//!
//! Measurement noise (on by default, [`NoiseLevels::default`]) is zero-mean Gaussian, i.i.d. per
//! sample and column, drawn from a ChaCha8 generator seeded with [`RecordConfig::seed`]:
//! σ_q = 1e-4 rad, σ_dq = 1e-3 rad/s, σ_ddq = 1e-2 rad/s², σ_τ = 1e-2 N·m, σ_x = 1e-4 m. Time is
//! not perturbed. The controller always sees the true state.
//!
//! **Learning models.** At the start of every tick, before the controller asks its
//! [`ForwardModel`] about that tick, the model is shown the tick's *measured* sample
//! `(q_k, x_k)` (the recorded, noisy values) through [`ForwardModel::observe`], so a model
//! that learns online sees exactly what the data set records. The noise of a row is drawn
//! before the controller runs, in the same order as the columns, so recordings are unchanged
//! by the hook.

use crate::robot::chain::Chain;
use crate::robot::control::{
    ForwardModel, Gains, IkParams, JointSpaceController, TaskSpaceController,
};
use crate::robot::math::{norm, sub};
use crate::robot::tasks::Task;
use crate::robot::{Result, RobotError, check_len};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Standard deviations of the measurement noise.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NoiseLevels {
    /// Joint positions (rad).
    pub q: f64,
    /// Joint velocities (rad/s).
    pub dq: f64,
    /// Joint accelerations (rad/s²).
    pub ddq: f64,
    /// Torques (N·m).
    pub tau: f64,
    /// End-effector position (m).
    pub x: f64,
}

impl Default for NoiseLevels {
    /// q 1e-4 rad, dq 1e-3 rad/s, ddq 1e-2 rad/s², τ 1e-2 N·m, x 1e-4 m.
    fn default() -> Self {
        NoiseLevels {
            q: 1e-4,
            dq: 1e-3,
            ddq: 1e-2,
            tau: 1e-2,
            x: 1e-4,
        }
    }
}

/// What and how to record.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordConfig {
    /// Duration (s); rows at `t = k / control_hz` for `t < duration`.
    pub duration: f64,
    /// Control and recording rate (Hz): WAM 500, Master 480.
    pub control_hz: f64,
    /// RK4 plant substeps per control period (default 4).
    pub substeps: usize,
    /// Start posture; the plant starts at rest there. Joint tasks start at their own posture
    /// instead ([`Task::joint_start`]: the sines' `q0`, a trajectory's first row).
    pub q_start: Vec<f64>,
    /// Measurement noise, `None` = off. Default on with [`NoiseLevels::default`].
    pub noise: Option<NoiseLevels>,
    /// Noise seed.
    pub seed: u64,
    /// PD gains; default [`Gains::from_inertia`] at the start posture with ω = 40 rad/s.
    pub gains: Option<Gains>,
    /// IK parameters; default [`IkParams::new`] with rest = start posture.
    pub ik: Option<IkParams>,
}

impl RecordConfig {
    /// Defaults: 4 substeps, default noise on, seed 0, default gains and IK.
    pub fn new(duration: f64, control_hz: f64, q_start: Vec<f64>) -> RecordConfig {
        RecordConfig {
            duration,
            control_hz,
            substeps: 4,
            q_start,
            noise: Some(NoiseLevels::default()),
            seed: 0,
            gains: None,
            ik: None,
        }
    }

    /// The same config with noise switched off.
    pub fn without_noise(mut self) -> RecordConfig {
        self.noise = None;
        self
    }
}

/// A recorded data set with tracking statistics.
#[derive(Clone, Debug, PartialEq)]
pub struct Recording {
    /// Column names.
    pub columns: Vec<String>,
    /// Row-major samples, `rows × columns.len()`.
    pub data: Vec<f64>,
    /// Number of rows.
    pub rows: usize,
    /// RMS of the true end-effector distance to the reference (m) over all samples.
    pub rmse: f64,
    /// Largest end-effector distance to the reference (m).
    pub max_error: f64,
    /// The true end-effector distance to the reference (m) at each row, in row order: what
    /// `rmse` and `max_error` summarize, for errors over a window of the run.
    pub tracking_errors: Vec<f64>,
    /// Largest joint-limit excursion (rad) of the true state (0 = always within limits).
    pub max_limit_violation: f64,
    /// Control ticks at which a torque was clipped at its limit.
    pub saturated_steps: usize,
    /// RMS over all samples and joints of the true joint position minus the controller's
    /// desired position q_d (rad): how well the plant followed its joint reference.
    pub joint_rmse: f64,
}

impl Recording {
    /// Number of columns.
    pub fn cols(&self) -> usize {
        self.columns.len()
    }

    /// Row `i` as a slice.
    pub fn row(&self, i: usize) -> Option<&[f64]> {
        let c = self.cols();
        self.data.get(i * c..(i + 1) * c)
    }

    /// Index of a named column.
    pub fn column_index(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }
}

/// Column names for an n-joint arm.
pub fn column_names(n: usize) -> Vec<String> {
    let mut c = vec!["t".to_string()];
    for p in ["q", "dq", "ddq", "tau"] {
        c.extend((1..=n).map(|i| format!("{p}{i}")));
    }
    c.extend(["x", "y", "z"].map(String::from));
    c
}

/// The most rows one recording holds: 11 hours at 500 Hz, about 6 GB at the WAM's 32
/// columns. A longer duration would once overflow the size of its buffer.
pub const MAX_RECORD_ROWS: usize = 20_000_000;

/// Record `chain` doing `task` under the analytic task-space controller (the chain is its own
/// [`ForwardModel`]). `progress` receives the completed fraction in [0, 1].
pub fn record(
    chain: &Chain,
    task: &Task,
    cfg: &RecordConfig,
    progress: impl FnMut(f64),
) -> Result<Recording> {
    record_with_model(chain, chain, task, cfg, progress)
}

/// Record with a given kinematic model driving the task-space controller (e.g. a learned GP);
/// dynamics, limits and the recorded end effector always come from `chain`.
pub fn record_with_model(
    chain: &Chain,
    model: &dyn ForwardModel,
    task: &Task,
    cfg: &RecordConfig,
    mut progress: impl FnMut(f64),
) -> Result<Recording> {
    let n = chain.dof();
    task.check(chain)?;
    if !(cfg.duration >= 0.0 && cfg.duration.is_finite()) {
        return Err(RobotError::InvalidParameter {
            what: "duration",
            reason: format!("must be ≥ 0, got {}", cfg.duration),
        });
    }
    if !(cfg.control_hz > 0.0 && cfg.control_hz.is_finite()) || cfg.substeps == 0 {
        return Err(RobotError::InvalidParameter {
            what: "control_hz/substeps",
            reason: "need control_hz > 0 and substeps ≥ 1".into(),
        });
    }
    let q_start = task
        .joint_start()
        .map_or_else(|| cfg.q_start.clone(), <[f64]>::to_vec);
    check_len("q_start", &q_start, n)?;
    let dt = 1.0 / cfg.control_hz;
    let gains = match &cfg.gains {
        Some(g) => g.clone(),
        None => Gains::from_inertia(chain, &q_start, 40.0)?,
    };
    let ik = cfg
        .ik
        .clone()
        .unwrap_or_else(|| IkParams::new(q_start.clone()));
    let normals = match cfg.noise {
        None => None,
        Some(nl) => {
            let mut out = Vec::with_capacity(5);
            for sd in [nl.q, nl.dq, nl.ddq, nl.tau, nl.x] {
                let d = Normal::new(0.0, sd)
                    .ok()
                    .filter(|_| sd >= 0.0 && sd.is_finite())
                    .ok_or_else(|| RobotError::InvalidParameter {
                        what: "noise",
                        reason: format!("standard deviation must be finite and ≥ 0, got {sd}"),
                    })?;
                out.push(d);
            }
            Some(out)
        }
    };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);

    let steps = ((cfg.duration * cfg.control_hz) - 1e-9).ceil().max(0.0);
    if steps.is_nan() || steps > MAX_RECORD_ROWS as f64 {
        return Err(RobotError::InvalidParameter {
            what: "duration",
            reason: format!(
                "{:?} s at {} Hz is {steps:e} rows, above the limit of {MAX_RECORD_ROWS} \
                 (about {} GB in memory); record less, or in pieces",
                cfg.duration,
                cfg.control_hz,
                MAX_RECORD_ROWS * 8 * 40 / 1_000_000_000
            ),
        });
    }
    let rows = steps as usize;
    let columns = column_names(n);
    let cols = columns.len();
    let mut data = Vec::with_capacity(rows * cols);
    let mut q = q_start.clone();
    let mut qd = vec![0.0; n];
    let mut sq_err = 0.0;
    let mut max_error: f64 = 0.0;
    let mut tracking_errors = Vec::with_capacity(rows);
    let mut max_limit_violation: f64 = 0.0;
    let mut saturated_steps = 0;
    let mut sq_joint_err = 0.0;
    let mut noise_row = vec![0.0; cols - 1];

    let mut task_ctl = match task.cartesian() {
        Some(_) => Some(TaskSpaceController::new(
            chain,
            model,
            ik,
            gains.clone(),
            dt,
            &q_start,
        )?),
        None => None,
    };
    let joint_ctl = JointSpaceController::new(chain, gains)?;
    let report_every = (rows / 100).max(1);
    for k in 0..rows {
        let t = k as f64 * dt;
        // the row's noise, blocks q, dq, ddq, tau (n each), then x (3)
        if let Some(nd) = &normals {
            for (j, v) in noise_row.iter_mut().enumerate() {
                *v = nd[(j / n).min(4)].sample(&mut rng);
            }
        }
        let x = chain.ee_unchecked(&q).p;
        {
            let q_meas: Vec<f64> = q.iter().zip(&noise_row).map(|(a, e)| a + e).collect();
            let x_meas: [f64; 3] = std::array::from_fn(|i| x[i] + noise_row[4 * n + i]);
            model.observe(&q_meas, x_meas);
        }
        let (cmd, x_ref) = match (task.joint(), task_ctl.as_mut()) {
            (Some(path), _) => {
                let cmd = joint_ctl.step(path, t, &q, &qd)?;
                let x_ref = chain.ee_position(&cmd.q_d)?;
                (cmd, x_ref)
            }
            (_, Some(ctl)) => {
                let path = task.cartesian().ok_or(RobotError::InvalidParameter {
                    what: "task",
                    reason: "not Cartesian".into(),
                })?;
                (ctl.step(path, t, &q, &qd)?, path.sample(t).p)
            }
            (_, None) => {
                return Err(RobotError::InvalidParameter {
                    what: "task",
                    reason: "no controller".into(),
                });
            }
        };
        if cmd.saturated {
            saturated_steps += 1;
        }
        let qdd = chain.forward_dynamics_unchecked(&q, &qd, &cmd.tau)?;
        let e = norm(sub(x, x_ref));
        sq_joint_err += q
            .iter()
            .zip(&cmd.q_d)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f64>();
        sq_err += e * e;
        max_error = max_error.max(e);
        tracking_errors.push(e);
        max_limit_violation = max_limit_violation.max(chain.limit_violation(&q));

        let start = data.len();
        data.push(t);
        data.extend_from_slice(&q);
        data.extend_from_slice(&qd);
        data.extend_from_slice(&qdd);
        data.extend_from_slice(&cmd.tau);
        data.extend_from_slice(&x);
        if normals.is_some() {
            for (v, e) in data[start + 1..].iter_mut().zip(&noise_row) {
                *v += e;
            }
        }

        chain.integrate_rk4(&mut q, &mut qd, &cmd.tau, dt, cfg.substeps)?;
        if q.iter().chain(&qd).any(|v| !v.is_finite()) {
            return Err(RobotError::Diverged { t });
        }
        if k % report_every == 0 {
            progress(k as f64 / rows as f64);
        }
    }
    progress(1.0);
    let rmse = if rows > 0 {
        (sq_err / rows as f64).sqrt()
    } else {
        0.0
    };
    let joint_rmse = if rows > 0 {
        (sq_joint_err / (rows * n) as f64).sqrt()
    } else {
        0.0
    };
    Ok(Recording {
        columns,
        data,
        rows,
        rmse,
        max_error,
        tracking_errors,
        max_limit_violation,
        saturated_steps,
        joint_rmse,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::{
        FigureEight, JointSines, JointSinesParams, JointTrajectory, MASTER_CONTROL_HZ,
        WAM_CONTROL_HZ, master, master_start_posture, master_trefoil, wam, wam_start_posture,
        wam_trefoil,
    };

    #[test]
    fn a_duration_past_the_row_limit_is_refused_instead_of_overflowing_the_buffer() {
        let chain = wam();
        let q0 = wam_start_posture();
        let tr = wam_trefoil(&chain, &q0).unwrap();
        for duration in [1e308, 1e7] {
            let cfg = RecordConfig::new(duration, WAM_CONTROL_HZ, q0.clone()).without_noise();
            match record(&chain, &Task::Trefoil(tr.clone()), &cfg, |_| {}) {
                Err(RobotError::InvalidParameter { what, reason }) => {
                    assert_eq!(what, "duration");
                    assert!(reason.contains("above the limit"), "{reason}");
                }
                other => panic!("{duration}: {:?}", other.map(|r| r.rows)),
            }
        }
    }

    /// Trefoil tracking bound (m): the target of the issue is 2 mm; measured ≈ 0.01 mm.
    const TRACKING_BOUND: f64 = 2e-3;

    fn trefoil_case(chain: &Chain, q0: &[f64], hz: f64, is_wam: bool) -> Recording {
        let tr = if is_wam {
            wam_trefoil(chain, q0)
        } else {
            master_trefoil(chain, q0)
        }
        .unwrap();
        // ramp (1 s) + one full loop (8 s)
        let cfg = RecordConfig::new(9.0, hz, q0.to_vec()).without_noise();
        record(chain, &Task::Trefoil(tr), &cfg, |_| {}).unwrap()
    }

    fn assert_tracks_within_limits(chain: &Chain, rec: &Recording) {
        let n = chain.dof();
        assert!(
            rec.rmse < TRACKING_BOUND,
            "{}: rmse {}",
            chain.name,
            rec.rmse
        );
        assert_eq!(rec.max_limit_violation, 0.0, "{}", chain.name);
        assert_eq!(rec.saturated_steps, 0, "{}", chain.name);
        for r in 0..rec.rows {
            let row = rec.row(r).unwrap();
            assert_eq!(chain.limit_violation(&row[1..1 + n]), 0.0);
            for (tau, l) in row[1 + 3 * n..1 + 4 * n].iter().zip(&chain.links) {
                assert!(tau.abs() <= l.torque_limit);
            }
        }
    }

    #[test]
    fn the_wam_tracks_its_trefoil_within_2_mm_inside_joint_and_torque_limits() {
        let chain = wam();
        let rec = trefoil_case(&chain, &wam_start_posture(), WAM_CONTROL_HZ, true);
        assert_tracks_within_limits(&chain, &rec);
        assert_eq!(rec.rows, 4500);
    }

    #[test]
    fn the_per_row_tracking_errors_are_what_rmse_and_max_error_summarize() {
        let chain = wam();
        let q0 = wam_start_posture();
        let tr = wam_trefoil(&chain, &q0).unwrap();
        let rec = record(
            &chain,
            &Task::Trefoil(tr),
            &RecordConfig::new(2.0, WAM_CONTROL_HZ, q0),
            |_| {},
        )
        .unwrap();
        assert_eq!(rec.tracking_errors.len(), rec.rows);
        let ms = rec.tracking_errors.iter().map(|e| e * e).sum::<f64>() / rec.rows as f64;
        assert!((ms.sqrt() - rec.rmse).abs() <= 1e-15 * rec.rmse.max(1e-300) * 10.0);
        let max = rec.tracking_errors.iter().copied().fold(0.0, f64::max);
        assert_eq!(max, rec.max_error);
    }

    #[test]
    fn the_master_tracks_its_trefoil_within_2_mm_inside_joint_and_torque_limits() {
        let chain = master();
        let rec = trefoil_case(&chain, &master_start_posture(), MASTER_CONTROL_HZ, false);
        assert_tracks_within_limits(&chain, &rec);
        assert_eq!(rec.rows, 4320);
    }

    #[test]
    fn the_wam_with_4_joints_tracks_its_trefoil_within_2_mm_inside_limits() {
        let q = wam_start_posture();
        let chain = wam().subset(4, &q).unwrap();
        let rec = trefoil_case(&chain, &q[..4], WAM_CONTROL_HZ, true);
        assert_tracks_within_limits(&chain, &rec);
        assert_eq!(rec.cols(), 1 + 4 * 4 + 3);
    }

    #[test]
    fn the_master_with_5_joints_tracks_its_trefoil_within_2_mm_inside_limits() {
        let q = master_start_posture();
        let chain = master().subset(5, &q).unwrap();
        let rec = trefoil_case(&chain, &q[..5], MASTER_CONTROL_HZ, false);
        assert_tracks_within_limits(&chain, &rec);
    }

    #[test]
    fn noise_free_recorded_torques_equal_rnea_of_recorded_state() {
        // RNEA itself is checked against Pinocchio to 1e-9 in fixture_tests.
        for (chain, q0, hz) in [
            (wam(), wam_start_posture(), WAM_CONTROL_HZ),
            (master(), master_start_posture(), MASTER_CONTROL_HZ),
        ] {
            let n = chain.dof();
            let task = Task::Trefoil(wam_trefoil(&chain, &q0).unwrap());
            let cfg = RecordConfig::new(1.5, hz, q0).without_noise();
            let rec = record(&chain, &task, &cfg, |_| {}).unwrap();
            for r in 0..rec.rows {
                let row = rec.row(r).unwrap();
                let tau = chain
                    .rnea(
                        &row[1..1 + n],
                        &row[1 + n..1 + 2 * n],
                        &row[1 + 2 * n..1 + 3 * n],
                    )
                    .unwrap();
                for (a, b) in tau.iter().zip(&row[1 + 3 * n..1 + 4 * n]) {
                    assert!((a - b).abs() < 1e-9, "row {r}: {a} vs {b}");
                }
                let x = chain.ee_position(&row[1..1 + n]).unwrap();
                assert_eq!(&x[..], &row[1 + 4 * n..]);
            }
        }
    }

    #[test]
    fn recorded_wam_torques_agree_with_pinocchio_rnea() {
        // fixtures: wam_record.json (examples/robot_record_fixture.rs) and
        // wam_record_pinocchio.json (scripts/robot_fixtures.py)
        let rec: serde_json::Value =
            serde_json::from_str(include_str!("fixtures/wam_record.json")).unwrap();
        let pin: serde_json::Value =
            serde_json::from_str(include_str!("fixtures/wam_record_pinocchio.json")).unwrap();
        let rows = rec["rows"].as_array().unwrap();
        let taus = pin["tau"].as_array().unwrap();
        assert_eq!(rows.len(), taus.len());
        let num = |v: &serde_json::Value| -> Vec<f64> {
            v.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect()
        };
        // the fixture is what the recorder produces today
        let chain = wam();
        let q0 = wam_start_posture();
        let task = Task::Trefoil(wam_trefoil(&chain, &q0).unwrap());
        let now = record(
            &chain,
            &task,
            &RecordConfig::new(2.0, WAM_CONTROL_HZ, q0).without_noise(),
            |_| {},
        )
        .unwrap();
        for (i, (row, tau)) in rows.iter().zip(taus).enumerate() {
            let row = num(row);
            for (a, b) in num(tau).iter().zip(&row[22..29]) {
                assert!(
                    (a - b).abs() < 1e-6,
                    "row {i}: pinocchio {a} vs recorded {b}"
                );
            }
            for (a, b) in row.iter().zip(now.row(50 * i).unwrap()) {
                assert!((a - b).abs() < 1e-9, "row {i} no longer reproduced");
            }
        }
    }

    #[test]
    fn noise_is_seeded_on_by_default_and_has_the_documented_levels() {
        let chain = wam();
        let q0 = wam_start_posture();
        let task = Task::Trefoil(wam_trefoil(&chain, &q0).unwrap());
        let cfg = RecordConfig::new(4.0, WAM_CONTROL_HZ, q0);
        assert!(cfg.noise.is_some());
        let noisy = record(&chain, &task, &cfg, |_| {}).unwrap();
        let again = record(&chain, &task, &cfg, |_| {}).unwrap();
        assert_eq!(noisy.data, again.data);
        let clean = record(&chain, &task, &cfg.clone().without_noise(), |_| {}).unwrap();
        let levels = NoiseLevels::default();
        let c = noisy.cols();
        let n = 7;
        for (col, sigma) in [
            (1, levels.q),
            (1 + n, levels.dq),
            (1 + 2 * n, levels.ddq),
            (1 + 3 * n, levels.tau),
            (1 + 4 * n, levels.x),
        ] {
            let d: Vec<f64> = (0..noisy.rows)
                .map(|r| noisy.data[r * c + col] - clean.data[r * c + col])
                .collect();
            let sd = (d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64).sqrt();
            assert!(
                (sd / sigma - 1.0).abs() < 0.1,
                "column {col}: sd {sd} vs {sigma}"
            );
        }
        assert_eq!(noisy.data[0], 0.0);
        assert_eq!(noisy.rmse, clean.rmse);
    }

    #[test]
    fn progress_is_reported_monotonically_up_to_one() {
        let chain = master();
        let q0 = master_start_posture();
        let task = Task::Trefoil(master_trefoil(&chain, &q0).unwrap());
        let mut seen = Vec::new();
        record(
            &chain,
            &task,
            &RecordConfig::new(0.5, MASTER_CONTROL_HZ, q0),
            |f| seen.push(f),
        )
        .unwrap();
        assert!(seen.windows(2).all(|w| w[0] <= w[1]));
        assert_eq!(seen.last(), Some(&1.0));
        assert!(seen.len() > 10);
    }

    #[test]
    fn quasi_random_joint_motion_stays_within_joint_and_torque_limits() {
        for (chain, q0, hz) in [
            (wam(), wam_start_posture(), WAM_CONTROL_HZ),
            (master(), master_start_posture(), MASTER_CONTROL_HZ),
        ] {
            let p = JointSinesParams {
                seed: 3,
                ..JointSinesParams::default()
            };
            let js = JointSines::seeded(&chain, &q0, &p).unwrap();
            let cfg = RecordConfig::new(3.0, hz, q0).without_noise();
            let rec = record(&chain, &Task::JointSines(js), &cfg, |_| {}).unwrap();
            assert_tracks_within_limits(&chain, &rec);
        }
    }

    #[test]
    fn the_wam_draws_a_vertical_figure_eight() {
        let chain = wam();
        let q0 = wam_start_posture();
        let start = chain.ee_position(&q0).unwrap();
        let f8 = FigureEight::vertical(start, 0.08, 6.0, 1.0).unwrap();
        let cfg = RecordConfig::new(7.0, WAM_CONTROL_HZ, q0).without_noise();
        let rec = record(&chain, &Task::FigureEight(f8), &cfg, |_| {}).unwrap();
        assert_tracks_within_limits(&chain, &rec);
    }

    /// A deliberately biased kinematic model: the analytic FK shifted by a constant offset.
    struct Shifted<'a>(&'a Chain, [f64; 3]);

    impl ForwardModel for Shifted<'_> {
        fn dof(&self) -> usize {
            self.0.dof()
        }
        fn position(&self, q: &[f64]) -> [f64; 3] {
            let p = ForwardModel::position(self.0, q);
            [p[0] + self.1[0], p[1] + self.1[1], p[2] + self.1[2]]
        }
        fn jacobian(&self, q: &[f64]) -> [Vec<f64>; 3] {
            ForwardModel::jacobian(self.0, q)
        }
    }

    #[test]
    fn the_model_based_controller_follows_its_model_including_its_errors() {
        let chain = master().subset(5, &master_start_posture()).unwrap();
        let q0 = master_start_posture()[..5].to_vec();
        let task = Task::Trefoil(master_trefoil(&chain, &q0).unwrap());
        let cfg = RecordConfig::new(3.0, MASTER_CONTROL_HZ, q0).without_noise();
        let analytic = record(&chain, &task, &cfg, |_| {}).unwrap();
        let same = record_with_model(&chain, &chain, &task, &cfg, |_| {}).unwrap();
        assert_eq!(analytic, same);
        // a model that believes the hand is 1 mm higher makes the arm track 1 mm low
        let biased = record_with_model(
            &chain,
            &Shifted(&chain, [0.0, 0.0, 1e-3]),
            &task,
            &cfg,
            |_| {},
        )
        .unwrap();
        assert!((biased.rmse - 1e-3).abs() < 1e-4, "rmse {}", biased.rmse);
    }

    /// 1 mm, the bound of the issue; measured ≈ see the test's output.
    const REPLAY_BOUND: f64 = 1e-3;

    #[test]
    fn a_recorded_trefoil_followed_as_a_joint_trajectory_reproduces_the_hand_motion_within_1_mm() {
        let chain = wam();
        let q0 = wam_start_posture();
        let tr = wam_trefoil(&chain, &q0).unwrap();
        let cfg = RecordConfig::new(9.0, WAM_CONTROL_HZ, q0.clone()).without_noise();
        let original = record(&chain, &Task::Trefoil(tr), &cfg, |_| {}).unwrap();
        // its (t, q) rows are the first 1 + n columns of every row
        let traj = JointTrajectory::from_rows(&chain, &original.data, original.cols()).unwrap();
        assert_eq!(traj.clamped().samples, 0);
        let replay_cfg = RecordConfig::new(9.0, WAM_CONTROL_HZ, vec![]).without_noise();
        let replay = record(&chain, &Task::JointTrajectory(traj), &replay_cfg, |_| {}).unwrap();
        assert_eq!(replay.rows, original.rows);
        let x = original.column_index("x").unwrap();
        let mut worst: f64 = 0.0;
        for r in 0..original.rows {
            let (a, b) = (original.row(r).unwrap(), replay.row(r).unwrap());
            assert_eq!(a[0], b[0]);
            let d = ((a[x] - b[x]).powi(2)
                + (a[x + 1] - b[x + 1]).powi(2)
                + (a[x + 2] - b[x + 2]).powi(2))
            .sqrt();
            worst = worst.max(d);
        }
        println!(
            "trefoil replayed as a joint trajectory: max hand deviation {:.4} mm, joint RMSE              {:.3e} rad",
            worst * 1e3,
            replay.joint_rmse
        );
        assert!(worst < REPLAY_BOUND, "max deviation {worst} m");
        assert_eq!(replay.max_limit_violation, 0.0);
    }

    /// Remembers what it was shown; otherwise the analytic chain.
    struct Watching<'a>(&'a Chain, std::cell::RefCell<Vec<(Vec<f64>, [f64; 3])>>);

    impl ForwardModel for Watching<'_> {
        fn dof(&self) -> usize {
            self.0.dof()
        }
        fn position(&self, q: &[f64]) -> [f64; 3] {
            ForwardModel::position(self.0, q)
        }
        fn jacobian(&self, q: &[f64]) -> [Vec<f64>; 3] {
            ForwardModel::jacobian(self.0, q)
        }
        fn observe(&self, q: &[f64], x: [f64; 3]) {
            self.1.borrow_mut().push((q.to_vec(), x));
        }
    }

    #[test]
    fn the_model_is_shown_each_ticks_measured_sample_and_the_recording_is_unchanged() {
        let chain = wam().subset(4, &wam_start_posture()).unwrap();
        let q0 = wam_start_posture()[..4].to_vec();
        let task = Task::Trefoil(wam_trefoil(&chain, &q0).unwrap());
        let cfg = RecordConfig::new(0.5, WAM_CONTROL_HZ, q0);
        let watching = Watching(&chain, Default::default());
        let rec = record_with_model(&chain, &watching, &task, &cfg, |_| {}).unwrap();
        assert_eq!(rec, record(&chain, &task, &cfg, |_| {}).unwrap());
        let seen = watching.1.into_inner();
        assert_eq!(seen.len(), rec.rows);
        let x = rec.column_index("x").unwrap();
        for (r, (q, p)) in seen.iter().enumerate() {
            let row = rec.row(r).unwrap();
            assert_eq!(&q[..], &row[1..5], "row {r}");
            assert_eq!(&p[..], &row[x..x + 3], "row {r}");
        }
    }

    #[test]
    fn bad_inputs_are_errors_not_panics() {
        let chain = wam();
        let task = Task::Trefoil(wam_trefoil(&chain, &wam_start_posture()).unwrap());
        let short = RecordConfig::new(1.0, 500.0, vec![0.0; 3]);
        assert!(matches!(
            record(&chain, &task, &short, |_| {}),
            Err(RobotError::Dimension { .. })
        ));
        let bad_rate = RecordConfig::new(1.0, 0.0, wam_start_posture());
        assert!(record(&chain, &task, &bad_rate, |_| {}).is_err());
        let sub = master().subset(5, &master_start_posture()).unwrap();
        assert!(
            record_with_model(
                &chain,
                &sub,
                &task,
                &RecordConfig::new(1.0, 500.0, wam_start_posture()),
                |_| {}
            )
            .is_err()
        );
        let mut bad_noise = RecordConfig::new(1.0, 500.0, wam_start_posture());
        bad_noise.noise = Some(NoiseLevels {
            q: -1.0,
            ..NoiseLevels::default()
        });
        assert!(record(&chain, &task, &bad_noise, |_| {}).is_err());
    }
}
