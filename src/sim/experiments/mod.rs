//! The paper's three experiments (Section III), run through a mantra server exactly as a
//! remote client would: every data set is uploaded, every alignment, transfer and model is
//! made by an RPC, and the learned-model controller talks to its GP over a `Learn` stream.
//! Only the simulated arms run here, on the client side.
//!
//! * **III-A, inverse dynamics** ([`inverse_dynamics`]): the Master (8 DoF, 480 Hz) and the
//!   WAM (7 DoF, 500 Hz) each track their trefoil (different scale and place, the same speed);
//!   both recordings go onto one common time grid (`ResampleCommon`); direct and rough
//!   alignments of q, q̇, q̈, τ (32 → 28) at J = 18 and at `auto`; a sweep over J; the
//!   transferred rows are compared with the WAM's own rows at the same times.
//! * **III-B, direct figure transfer** ([`figure_transfer`]): Master with 5 joints, WAM with 4;
//!   a direct alignment of q + x, y, z (8 → 7, J = 7) on their trefoils; a Master figure eight
//!   is transferred and followed by the WAM as a joint trajectory (`sim track`); the achieved
//!   path is compared with two desired eights (the similarity-mapped one and the paper's literal
//!   one).
//! * **III-C, tracking-control speed-up** ([`tracking::tracking_speedup`]): 3 s of
//!   quasi-random WAM-4 motion from the trefoil's initial posture; a rough alignment from the
//!   Master-5 trefoil data to it transfers the Master data; sparse GPs trained on the burn-in
//!   alone, with the transferred rows ("plain", as the paper), or with guarded transfer (signs
//!   chosen from the data, the transferred rows weighed by a noise of their own) drive the
//!   task-space controller along the paper's figure eight, with online learning stopped or
//!   continued; the transfer map over burn-in lengths and eights, and the online learning
//!   curve. Every choice the paper leaves open is stated in [`tracking`]'s docs.
//!
//! **The figure eights of III-B and III-C** follow one rule from the paper's words ("placed
//! inside the space defined by the trefoil knot", drawn from "the same initial posture as the
//! trefoil knot"): a Gerono eight centred at the arm's trefoil's start point, in the trefoil's
//! x–y plane, of amplitude 3s (the largest that stays inside the knot's bounding box; s is the
//! trefoil's scale), with the trefoil's period and ramp-in ([`tracking::paper_eight`]). The
//! Master's eight mapped by the similarity between the two trefoils is then exactly the WAM's
//! eight, so III-B's two desired eights coincide.
//!
//! Every number written comes from these runs; none is fixed in code.

pub mod breakdown;
pub mod tracking;

use super::client::{Client, ExperimentError, Result, Table, entries};
use super::summary::{
    FigureTraces, FigureTransfer, FitMethod, IdFit, IdTraces, InverseDynamics, PathError,
    ReportInput, Sweep, SweepPoint, Traces,
};
use crate::linalg::Smoothing;
use crate::proto;
use crate::robot::{
    self, CartesianPath, Chain, FigureEight, JointTrajectory, RecordConfig, Recording, Task,
    Trefoil,
};
use crate::work::Work;
use std::time::Instant;

/// Sizes of the experiments: the paper's (`full`) or a few seconds for the tests (`quick`).
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentConfig {
    /// Seconds of trefoil tracking recorded per arm (the paper: one minute).
    pub trefoil_s: f64,
    /// Seconds of figure-eight tracking (ramp-in plus loops).
    pub eight_s: f64,
    /// Burn-in of III-C (the paper: 3 s).
    pub burn_in_s: f64,
    /// Burn-in lengths of III-C's transfer map (the paper's burn-in is always among them).
    pub grid_burn_ins_s: Vec<f64>,
    /// Eights of the transfer map, by name ([`tracking::PLACEMENTS`]; the paper's is always
    /// among them).
    pub placements: Vec<String>,
    /// Seconds of tracking with online learning for III-C's online curve.
    pub online_s: f64,
    /// Rows for each hyperparameter fit (the fit is O(n³)).
    pub hyper_rows: u32,
    /// Sparse-GP budget.
    pub capacity: u32,
    /// Seed of the measurement noise and the random motion.
    pub seed: u64,
    /// The breakdown study's sizes ([`breakdown`]).
    pub breakdown: breakdown::BreakdownConfig,
}

impl ExperimentConfig {
    /// The paper's setup, with the transfer map `mantra demo` runs: burn-ins of 1, 3 and 10 s
    /// on the small, the paper's and the large eight.
    pub fn full() -> Self {
        ExperimentConfig {
            trefoil_s: 60.0,
            eight_s: 1.0 + tracking::EIGHT_LOOPS * 8.0,
            burn_in_s: 3.0,
            grid_burn_ins_s: vec![1.0, 3.0, 10.0],
            placements: ["small", "paper", "large"].map(String::from).to_vec(),
            online_s: 120.0,
            hyper_rows: 400,
            capacity: 200,
            seed: 1,
            breakdown: breakdown::BreakdownConfig::demo(),
        }
    }

    /// The full transfer map of `mantra sim experiment transfer-map`: [`ExperimentConfig::full`]
    /// with burn-ins of 1, 3, 10 and 30 s, every eight of [`tracking::PLACEMENTS`], and four
    /// minutes of online learning (the paper's upper bound of the learning time).
    pub fn transfer_map() -> Self {
        ExperimentConfig {
            grid_burn_ins_s: vec![1.0, 3.0, 10.0, 30.0],
            placements: tracking::PLACEMENTS
                .iter()
                .map(|p| p.name.to_string())
                .collect(),
            online_s: 240.0,
            ..Self::full()
        }
    }

    /// A few seconds of each, for tests.
    pub fn quick() -> Self {
        ExperimentConfig {
            trefoil_s: 9.0,
            eight_s: 3.0,
            burn_in_s: 1.0,
            grid_burn_ins_s: vec![1.0],
            placements: vec!["paper".into()],
            online_s: 10.0,
            hyper_rows: 150,
            capacity: 60,
            seed: 1,
            breakdown: breakdown::BreakdownConfig::quick(),
        }
    }
}

/// Stage timings, in the order the stages ran, and the run's progress handle.
#[derive(Debug, Default)]
pub struct Timings {
    pub stages: Vec<(String, f64)>,
    /// Reported to before each stage (stages done / [`Timings::planned`]); a cancelled handle
    /// stops the run at the next stage.
    pub work: Work,
    /// How many stages the run has ([`planned_stages`]).
    pub planned: usize,
}

impl Timings {
    /// Runs `f` as stage `name`, printing its time on stderr.
    pub async fn stage<T>(
        &mut self,
        name: &str,
        f: impl std::future::Future<Output = Result<T>>,
    ) -> Result<T> {
        if self.work.is_cancelled() {
            return Err(ExperimentError::Cancelled);
        }
        self.work.report(
            self.stages.len() as f64 / self.planned.max(1) as f64,
            format!(
                "stage {} of {}: {name}",
                self.stages.len() + 1,
                self.planned
            ),
        );
        eprintln!("[{name}] …");
        let started = Instant::now();
        let out = f.await;
        let s = started.elapsed().as_secs_f64();
        eprintln!("[{name}] {s:.1} s");
        self.stages.push((name.to_string(), s));
        out
    }
}

/// The arms as the experiments use them.
struct Arm {
    name: &'static str,
    chain: Chain,
    q0: Vec<f64>,
    hz: f64,
}

impl Arm {
    fn wam(joints: Option<usize>) -> Result<Arm> {
        Arm::new(
            "wam",
            robot::wam(),
            robot::wam_start_posture(),
            robot::WAM_CONTROL_HZ,
            joints,
        )
    }

    fn master(joints: Option<usize>) -> Result<Arm> {
        Arm::new(
            "master",
            robot::master(),
            robot::master_start_posture(),
            robot::MASTER_CONTROL_HZ,
            joints,
        )
    }

    fn new(
        name: &'static str,
        chain: Chain,
        q0: Vec<f64>,
        hz: f64,
        joints: Option<usize>,
    ) -> Result<Arm> {
        Ok(match joints {
            None => Arm {
                name,
                chain,
                q0,
                hz,
            },
            Some(k) => Arm {
                name,
                chain: chain.subset(k, &q0).map_err(robot_error)?,
                q0: q0[..k].to_vec(),
                hz,
            },
        })
    }

    fn trefoil(&self) -> Result<Trefoil> {
        match self.name {
            "wam" => robot::wam_trefoil(&self.chain, &self.q0),
            _ => robot::master_trefoil(&self.chain, &self.q0),
        }
        .map_err(robot_error)
    }

    /// The paper's figure eight of this arm (module docs, [`tracking::paper_eight`]).
    fn eight(&self) -> Result<FigureEight> {
        tracking::paper_eight(self, 1.0)
    }

    fn config(&self, duration: f64, seed: u64) -> RecordConfig {
        let mut c = RecordConfig::new(duration, self.hz, self.q0.clone());
        c.seed = seed;
        c
    }
}

/// III-A's latent dimension (the paper's 18).
const ID_LATENT_DIM: u32 = 18;
/// III-B and III-C's latent dimension (the paper's 7).
const KIN_LATENT_DIM: u32 = 7;

fn robot_error(e: robot::RobotError) -> ExperimentError {
    ExperimentError::Invalid(format!("simulation failed: {e}"))
}

/// Records on a blocking thread (the simulation is CPU-bound).
async fn record(arm: &Arm, task: Task, config: RecordConfig) -> Result<Recording> {
    let chain = arm.chain.clone();
    tokio::task::spawn_blocking(move || robot::record(&chain, &task, &config, |_| {}))
        .await
        .map_err(|e| ExperimentError::Invalid(format!("simulation thread failed: {e}")))?
        .map_err(robot_error)
}

/// The end-effector path of a recording.
fn path_of(table: &Table) -> Result<Vec<[f64; 3]>> {
    let (x, y, z) = (table.column("x")?, table.column("y")?, table.column("z")?);
    Ok((0..x.len()).map(|i| [x[i], y[i], z[i]]).collect())
}

/// Samples of a Cartesian path at the times of `rows` rows at `hz`.
fn path_samples(path: &dyn CartesianPath, rows: usize, hz: f64) -> Vec<[f64; 3]> {
    (0..rows).map(|k| path.sample(k as f64 / hz).p).collect()
}

/// Time-aligned distance between two paths over their common length.
fn path_error(achieved: &[[f64; 3]], desired: &[[f64; 3]]) -> PathError {
    let n = achieved.len().min(desired.len());
    let mut sq = 0.0;
    let mut max: f64 = 0.0;
    for (a, d) in achieved[..n].iter().zip(&desired[..n]) {
        let e = ((a[0] - d[0]).powi(2) + (a[1] - d[1]).powi(2) + (a[2] - d[2]).powi(2)).sqrt();
        sq += e * e;
        max = max.max(e);
    }
    PathError {
        rmse_m: if n > 0 { (sq / n as f64).sqrt() } else { 0.0 },
        max_error_m: max,
    }
}

fn joint_names(prefix: &str, n: usize) -> Vec<String> {
    (1..=n).map(|i| format!("{prefix}{i}")).collect()
}

/// Column statistics of transferred rows against the target's own rows.
struct Comparison {
    /// Per column: RMSE, mean error over std, std ratio, MSE over variance.
    rmse: Vec<f64>,
    mse_raw: Vec<f64>,
    mean_abs_std: Vec<f64>,
    std_ratio: Vec<f64>,
    mse_std: Vec<f64>,
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n;
    (m, var.sqrt())
}

/// Compares `transferred` with `target` column by column (`names` in both).
fn compare(transferred: &Table, target: &Table, names: &[String]) -> Result<Comparison> {
    let mut c = Comparison {
        rmse: Vec::new(),
        mse_raw: Vec::new(),
        mean_abs_std: Vec::new(),
        std_ratio: Vec::new(),
        mse_std: Vec::new(),
    };
    if transferred.rows() != target.rows() {
        return Err(ExperimentError::Invalid(format!(
            "{} transferred rows against {} target rows",
            transferred.rows(),
            target.rows()
        )));
    }
    for name in names {
        let (a, b) = (transferred.column(name)?, target.column(name)?);
        let mse = a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64;
        let (ma, sa) = mean_std(&a);
        let (mb, sb) = mean_std(&b);
        // A target column without spread has no standardized error; treat it as exact.
        let sb_safe = if sb > 0.0 { sb } else { f64::INFINITY };
        c.rmse.push(mse.sqrt());
        c.mse_raw.push(mse);
        c.mse_std.push(mse / (sb_safe * sb_safe));
        c.mean_abs_std.push((ma - mb).abs() / sb_safe);
        c.std_ratio.push(if sb > 0.0 { sa / sb } else { 1.0 });
    }
    Ok(c)
}

/// The `k` names with the largest values.
fn worst_columns(names: &[String], values: &[f64], k: usize) -> Vec<(String, f64)> {
    let mut pairs: Vec<(String, f64)> = names.iter().cloned().zip(values.iter().copied()).collect();
    pairs.sort_by(|a, b| b.1.total_cmp(&a.1));
    pairs.truncate(k);
    pairs
}

fn average(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Per-joint traces `[joint][sample]` of the columns `prefix1..prefixn` over the first
/// `rows` rows.
fn traces_of(table: &Table, prefix: &str, n: usize, rows: usize) -> Result<Vec<Vec<f64>>> {
    joint_names(prefix, n)
        .iter()
        .map(|name| Ok(table.column(name)?.into_iter().take(rows).collect()))
        .collect()
}

/// What III-A produced: the summary block and the plot traces.
pub struct InverseDynamicsRun {
    pub summary: InverseDynamics,
    pub traces: IdTraces,
}

/// III-A. See the module docs.
pub async fn inverse_dynamics(
    client: &Client,
    cfg: &ExperimentConfig,
    timings: &mut Timings,
) -> Result<InverseDynamicsRun> {
    let master = Arm::master(None)?;
    let wam = Arm::wam(None)?;
    let (m_rec, w_rec) = timings
        .stage("III-A record trefoils", async {
            let m = record(
                &master,
                Task::Trefoil(master.trefoil()?),
                master.config(cfg.trefoil_s, cfg.seed),
            );
            let w = record(
                &wam,
                Task::Trefoil(wam.trefoil()?),
                wam.config(cfg.trefoil_s, cfg.seed + 1),
            );
            let (m, w) = tokio::join!(m, w);
            Ok((m?, w?))
        })
        .await?;
    let (m_id, w_id) = timings
        .stage("III-A upload and common grid", async {
            let m = client
                .upload("master-trefoil", "master", master.hz, &Table::from(&m_rec))
                .await?;
            let w = client
                .upload("wam-trefoil", "wam", wam.hz, &Table::from(&w_rec))
                .await?;
            let grid = client
                .resample_common(
                    &m.id,
                    &w.id,
                    ("master-trefoil-common", "wam-trefoil-common"),
                )
                .await?;
            Ok((
                grid.first.unwrap_or_default().id,
                grid.second.unwrap_or_default().id,
            ))
        })
        .await?;
    let id_columns = ["q", "dq", "ddq", "tau"];
    let fit_request = |method: proto::AlignmentMethod, j: u32| proto::FitAlignmentRequest {
        source_dataset_id: m_id.clone(),
        target_dataset_id: w_id.clone(),
        source_columns: entries(&id_columns),
        target_columns: entries(&id_columns),
        method: method as i32,
        latent_dim: j,
        ..Default::default()
    };
    let target = timings
        .stage("III-A download target", client.download(&w_id))
        .await?;
    let source = client.download(&m_id).await?;
    let n_t = robot::wam().dof();
    let n_s = robot::master().dof();
    let target_names: Vec<String> = ["q", "dq", "ddq", "tau"]
        .iter()
        .flat_map(|p| joint_names(p, n_t))
        .collect();
    let mut fits = Vec::new();
    let mut transferred_at_18 = Vec::new();
    for (method, fm) in [
        (proto::AlignmentMethod::Direct, FitMethod::Direct),
        (proto::AlignmentMethod::Rough, FitMethod::Rough),
    ] {
        for j in [ID_LATENT_DIM, 0] {
            let stage = format!(
                "III-A fit and transfer {} J={}",
                fm.as_str(),
                if j == 0 { "auto".into() } else { j.to_string() }
            );
            let (fitted, transferred) = timings
                .stage(&stage, async {
                    let fitted = client.fit(fit_request(method, j)).await?;
                    let (transferred, _) = client.transform(&fitted.id, &m_id, "").await?;
                    Ok((fitted, transferred))
                })
                .await?;
            let c = compare(&transferred, &target, &target_names)?;
            fits.push(IdFit {
                method: fm,
                latent_dim: fitted.latent_dim as usize,
                auto: fitted.latent_dim_auto,
                alignment_id: fitted.id.clone(),
                mse_standardized: average(&c.mse_std),
                rmse_q_rad: c.rmse[..n_t].to_vec(),
                rmse_tau_nm: c.rmse[3 * n_t..].to_vec(),
                mean_abs_error_standardized: average(&c.mean_abs_std),
                std_ratio_min: c.std_ratio.iter().copied().fold(f64::INFINITY, f64::min),
                std_ratio_max: c
                    .std_ratio
                    .iter()
                    .copied()
                    .fold(f64::NEG_INFINITY, f64::max),
                mse_raw: average(&c.mse_raw),
                worst_columns: worst_columns(&target_names, &c.mse_std, 3),
            });
            if j == ID_LATENT_DIM {
                transferred_at_18.push(transferred);
            }
        }
    }
    let sweep = timings
        .stage(
            "III-A sweep",
            client.sweep(proto::SweepRequest {
                source_dataset_id: m_id.clone(),
                target_dataset_id: w_id.clone(),
                source_columns: entries(&id_columns),
                target_columns: entries(&id_columns),
                method: proto::AlignmentMethod::Direct as i32,
                max_dim: (4 * n_t) as u32,
                ..Default::default()
            }),
        )
        .await?;
    let mut points = vec![SweepPoint {
        latent_dim: 0,
        mse_standardized: sweep.baseline_mse,
    }];
    points.extend(sweep.points.iter().map(|p| SweepPoint {
        latent_dim: p.latent_dim as usize,
        mse_standardized: p.mse,
    }));
    // Plot two trefoil loops after the ramp-in (or what there is).
    let plot_rows = target.rows().min((17.0 * wam.hz) as usize);
    let t = target.column("t")?.into_iter().take(plot_rows).collect();
    let (direct, rough) = (&transferred_at_18[0], &transferred_at_18[1]);
    let traces = IdTraces {
        t,
        target_joints: n_t,
        q: Traces {
            source: traces_of(&source, "q", n_s, plot_rows)?,
            target: traces_of(&target, "q", n_t, plot_rows)?,
            direct: traces_of(direct, "q", n_t, plot_rows)?,
            rough: traces_of(rough, "q", n_t, plot_rows)?,
        },
        tau: Traces {
            source: traces_of(&source, "tau", n_s, plot_rows)?,
            target: traces_of(&target, "tau", n_t, plot_rows)?,
            direct: traces_of(direct, "tau", n_t, plot_rows)?,
            rough: traces_of(rough, "tau", n_t, plot_rows)?,
        },
    };
    Ok(InverseDynamicsRun {
        summary: InverseDynamics {
            source_dims: 4 * n_s,
            target_dims: 4 * n_t,
            rows: target.rows() as u64,
            fits,
            sweep: Sweep {
                points,
                suggested_latent_dim: sweep.suggested_latent_dim as usize,
                rule: sweep_rule(&sweep),
            },
        },
        traces,
    })
}

/// The sweep's stated rule.
fn sweep_rule(sweep: &proto::SweepResponse) -> String {
    if sweep.rule_description.is_empty() {
        sweep.rule.clone()
    } else {
        format!("{}: {}", sweep.rule, sweep.rule_description)
    }
}

/// The kinematic data of III-B and III-C: Master-5 and WAM-4 trefoils on one grid, with
/// the columns q + x, y, z.
pub struct KinematicPair {
    master: Arm,
    wam: Arm,
    /// The Master's trefoil recording, uploaded as it was recorded (480 Hz).
    master_raw_id: String,
    /// Both on the common grid.
    master_id: String,
    wam_id: String,
}

/// Records and uploads the kinematic trefoils of III-B and III-C and puts them on one grid.
pub async fn kinematic_pair(
    client: &Client,
    cfg: &ExperimentConfig,
    timings: &mut Timings,
) -> Result<KinematicPair> {
    let master = Arm::master(Some(5))?;
    let wam = Arm::wam(Some(4))?;
    timings
        .stage(
            "III-B record and upload trefoils (Master-5, WAM-4)",
            async {
                let m = record(
                    &master,
                    Task::Trefoil(master.trefoil()?),
                    master.config(cfg.trefoil_s, cfg.seed + 2),
                );
                let w = record(
                    &wam,
                    Task::Trefoil(wam.trefoil()?),
                    wam.config(cfg.trefoil_s, cfg.seed + 3),
                );
                let (m, w) = tokio::join!(m, w);
                let (m, w) = (m?, w?);
                let mi = client
                    .upload("master5-trefoil", "master", master.hz, &Table::from(&m))
                    .await?;
                let wi = client
                    .upload("wam4-trefoil", "wam", wam.hz, &Table::from(&w))
                    .await?;
                let grid = client
                    .resample_common(
                        &mi.id,
                        &wi.id,
                        ("master5-trefoil-common", "wam4-trefoil-common"),
                    )
                    .await?;
                Ok(KinematicPair {
                    master_raw_id: mi.id,
                    master_id: grid.first.unwrap_or_default().id,
                    wam_id: grid.second.unwrap_or_default().id,
                    master,
                    wam,
                })
            },
        )
        .await
}

/// The WAM following the transferred joint trajectory `(t, q1..qn)` of `moved` (`sim
/// track`): the recording, the clamped samples and the trajectory's duration.
async fn follow(wam: &Arm, moved: &Table, seed: u64) -> Result<(Recording, u64, f64)> {
    let mut names = vec!["t".to_string()];
    names.extend(joint_names("q", wam.chain.dof()));
    let rows = moved.select(&names)?;
    // A smoothing spline per joint, λ by generalized cross-validation (as `sim track` does by
    // default): an interpolating spline through noisy rows has accelerations the WAM's
    // torques cannot follow.
    let trajectory = JointTrajectory::smoothed(&wam.chain, &rows.data, rows.cols(), Smoothing::Gcv)
        .map_err(robot_error)?;
    let clamped = trajectory.clamped().samples as u64;
    let duration = trajectory.duration();
    let mut config = wam.config(duration, seed);
    config.q_start = trajectory.start_posture().to_vec();
    let rec = record(wam, Task::JointTrajectory(trajectory), config).await?;
    Ok((rec, clamped, duration))
}

/// What III-B produced.
pub struct FigureTransferRun {
    pub summary: FigureTransfer,
    pub traces: FigureTraces,
}

/// III-B. See the module docs.
pub async fn figure_transfer(
    client: &Client,
    cfg: &ExperimentConfig,
    pair: &KinematicPair,
    timings: &mut Timings,
) -> Result<FigureTransferRun> {
    let (master, wam) = (&pair.master, &pair.wam);
    let kin = ["q", "ee"];
    let fitted = timings
        .stage(
            "III-B direct fit J=7",
            client.fit(proto::FitAlignmentRequest {
                source_dataset_id: pair.master_id.clone(),
                target_dataset_id: pair.wam_id.clone(),
                source_columns: entries(&kin),
                target_columns: entries(&kin),
                method: proto::AlignmentMethod::Direct as i32,
                latent_dim: KIN_LATENT_DIM,
                ..Default::default()
            }),
        )
        .await?;
    let m_eight = master.eight()?;
    let transferred = timings
        .stage("III-B Master figure eight, transferred", async {
            let rec = record(
                master,
                Task::FigureEight(m_eight.clone()),
                master.config(cfg.eight_s, cfg.seed + 4),
            )
            .await?;
            let info = client
                .upload("master5-eight", "master", master.hz, &Table::from(&rec))
                .await?;
            let (transferred, _) = client
                .transform(&fitted.id, &info.id, "master5-eight-as-wam4")
                .await?;
            Ok(transferred)
        })
        .await?;
    // The same eight without measurement noise, transferred and followed the same way.
    let noise_free = timings
        .stage("III-B noise-free eight, transferred and followed", async {
            let rec = record(
                master,
                Task::FigureEight(m_eight.clone()),
                master.config(cfg.eight_s, cfg.seed + 4).without_noise(),
            )
            .await?;
            let info = client
                .upload(
                    "master5-eight-noise-free",
                    "master",
                    master.hz,
                    &Table::from(&rec),
                )
                .await?;
            let (moved, _) = client.transform(&fitted.id, &info.id, "").await?;
            follow(wam, &moved, cfg.seed + 5).await
        })
        .await?;
    // The transferred joint trajectory (t, q1..q4) played on the WAM-4 (`sim track`).
    let n = wam.chain.dof();
    let (achieved, clamped, duration) = timings
        .stage(
            "III-B WAM follows the transferred eight",
            follow(wam, &transferred, cfg.seed + 5),
        )
        .await?;
    let achieved_path = path_of(&Table::from(&achieved))?;
    let noise_free_path = path_of(&Table::from(&noise_free.0))?;
    // The desired eights, each tracked by the WAM's analytic controller.
    let (m_tref, w_tref) = (master.trefoil()?, wam.trefoil()?);
    let k = w_tref.scale / m_tref.scale;
    let centre: [f64; 3] =
        std::array::from_fn(|i| w_tref.centre[i] + k * (m_eight.centre[i] - m_tref.centre[i]));
    let similar = FigureEight::new(
        centre,
        k * m_eight.amplitude,
        m_eight.period,
        m_eight.e1,
        m_eight.e2,
        m_eight.ramp,
    )
    .map_err(robot_error)?;
    let literal = wam.eight()?;
    let (sim_rec, lit_rec) = timings
        .stage("III-B desired eights (WAM analytic)", async {
            let a = record(
                wam,
                Task::FigureEight(similar),
                wam.config(duration, cfg.seed + 6),
            );
            let b = record(
                wam,
                Task::FigureEight(literal),
                wam.config(duration, cfg.seed + 7),
            );
            let (a, b) = tokio::join!(a, b);
            Ok((a?, b?))
        })
        .await?;
    let sim_path = path_of(&Table::from(&sim_rec))?;
    let lit_path = path_of(&Table::from(&lit_rec))?;
    Ok(FigureTransferRun {
        summary: FigureTransfer {
            source_joints: master.chain.dof(),
            target_joints: n,
            latent_dim: fitted.latent_dim as usize,
            clamped,
            desired_similarity: path_error(&achieved_path, &sim_path),
            desired_literal: path_error(&achieved_path, &lit_path),
            noise_free_similarity: Some(path_error(&noise_free_path, &sim_path)),
            saturated_steps: achieved.saturated_steps as u64,
            followed_steps: achieved.rows as u64,
        },
        traces: FigureTraces {
            desired_similarity: sim_path,
            desired_literal: lit_path,
            achieved: achieved_path,
        },
    })
}

/// The experiments by name, as `mantra sim experiment NAME` takes them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Experiment {
    InverseDynamics,
    FigureTransfer,
    TrackingSpeedup,
    /// Where the linear map breaks down ([`breakdown`]).
    Breakdown,
}

/// The experiments `mantra sim experiment NAME` and experiment jobs run, by name: the paper's
/// three, and `transfer-map`, III-C with the full transfer map
/// ([`ExperimentConfig::transfer_map`]).
pub const EXPERIMENT_NAMES: [&str; 5] = [
    "inverse-dynamics",
    "figure-transfer",
    "tracking-speedup",
    "transfer-map",
    "breakdown",
];

/// The experiment named `name` ([`EXPERIMENT_NAMES`]) and its configuration, full or quick.
pub fn by_name(name: &str, quick: bool) -> Option<(Experiment, ExperimentConfig)> {
    let base = if quick {
        ExperimentConfig::quick()
    } else {
        ExperimentConfig::full()
    };
    Some(match name {
        "inverse-dynamics" => (Experiment::InverseDynamics, base),
        "figure-transfer" => (Experiment::FigureTransfer, base),
        "tracking-speedup" => (Experiment::TrackingSpeedup, base),
        "transfer-map" if quick => (
            Experiment::TrackingSpeedup,
            ExperimentConfig {
                grid_burn_ins_s: vec![0.5, 1.0],
                placements: ["small", "paper"].map(String::from).to_vec(),
                ..base
            },
        ),
        "transfer-map" => (
            Experiment::TrackingSpeedup,
            ExperimentConfig::transfer_map(),
        ),
        "breakdown" if quick => (Experiment::Breakdown, base),
        "breakdown" => (
            Experiment::Breakdown,
            ExperimentConfig {
                breakdown: breakdown::BreakdownConfig::full(),
                ..base
            },
        ),
        _ => return None,
    })
}

/// The number of [`Timings::stage`]s a run of `which` has (the progress a job reports is
/// stages done over this; `tests/experiments.rs` checks it against the stages a run times).
pub fn planned_stages(cfg: &ExperimentConfig, which: &[Experiment]) -> usize {
    let mut n = 0;
    if which.contains(&Experiment::InverseDynamics) {
        // Record, upload and grid, download, four fits, the sweep.
        n += 8;
    }
    let b = which.contains(&Experiment::FigureTransfer);
    let c = which.contains(&Experiment::TrackingSpeedup);
    if b || c {
        // The kinematic pair of trefoils.
        n += 1;
    }
    if b {
        n += 5;
    }
    if c {
        n += tracking::planned_stages(cfg);
    }
    if which.contains(&Experiment::Breakdown) {
        n += 1;
    }
    n
}

/// Runs `which` in order through `client` and gathers the summary, the traces and the stage
/// timings (the kinematic trefoils are recorded once when both III-B and III-C run).
pub async fn run(
    client: &Client,
    cfg: &ExperimentConfig,
    which: &[Experiment],
) -> Result<ReportInput> {
    run_with(client, cfg, which, Work::none()).await
}

/// [`run`] that reports each stage to `work` and stops before the next stage once `work` is
/// cancelled ([`ExperimentError::Cancelled`]).
pub async fn run_with(
    client: &Client,
    cfg: &ExperimentConfig,
    which: &[Experiment],
    work: Work,
) -> Result<ReportInput> {
    let started = Instant::now();
    let mut timings = Timings {
        work,
        planned: planned_stages(cfg, which),
        ..Timings::default()
    };
    let mut input = ReportInput::default();
    if which.contains(&Experiment::InverseDynamics) {
        let r = inverse_dynamics(client, cfg, &mut timings).await?;
        input.summary.inverse_dynamics = Some(r.summary);
        input.inverse_dynamics = Some(r.traces);
    }
    let kinematic =
        which.contains(&Experiment::FigureTransfer) || which.contains(&Experiment::TrackingSpeedup);
    if kinematic {
        let pair = kinematic_pair(client, cfg, &mut timings).await?;
        if which.contains(&Experiment::FigureTransfer) {
            let r = figure_transfer(client, cfg, &pair, &mut timings).await?;
            input.summary.figure_transfer = Some(r.summary);
            input.figure_transfer = Some(r.traces);
        }
        if which.contains(&Experiment::TrackingSpeedup) {
            let r = tracking::tracking_speedup(client, cfg, &pair, &mut timings).await?;
            input.summary.tracking_speedup = Some(r.summary);
            input.tracking = Some(r.traces);
        }
    }
    if which.contains(&Experiment::Breakdown) {
        let b = timings
            .stage(
                "Breakdown: direct and LPA on arm pairs",
                breakdown::breakdown(client, &cfg.breakdown),
            )
            .await?;
        input.summary.breakdown = Some(b);
    }
    for (name, s) in timings.stages {
        input.summary.timings_s.insert(name, s);
    }
    input
        .summary
        .timings_s
        .insert("total".into(), started.elapsed().as_secs_f64());
    input
        .summary
        .check_finite()
        .map_err(|e| ExperimentError::Invalid(format!("a measured number is not finite: {e}")))?;
    Ok(input)
}
