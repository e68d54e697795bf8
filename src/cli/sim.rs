//! `mantra sim record`: simulate an arm doing a task at its own rate, with the analytic
//! controller or with a served GP as its kinematic model, and write the recording to CSV or
//! upload it as a data set. `mantra sim track`: follow a joint trajectory (a CSV file or a
//! stored data set) with the joint-space controller and record it the same way.

use super::ClientOpts;
use super::client::{CliError, connect};
use super::datasets::upload_source;
use super::files::{CsvWriter, MemorySource, ReadOptions, open_matrix};
use super::progress::Progress;
use super::values::SmoothingArg;
use crate::robot::{
    self, Chain, FigureEight, JointSines, JointSinesParams, JointTrajectory, RecordConfig,
    Recording, Task,
};
use crate::sim::served::{self, LearnStats, ServedError, record_with_served_model};
use clap::{Args, ValueEnum};
use serde_json::{Value, json};
use std::path::PathBuf;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Arm {
    /// Barrett WAM, 7 DoF, recorded at 500 Hz.
    Wam,
    /// The Master-arm stand-in (see docs/user-guide.md), 8 DoF, recorded at 480 Hz.
    Master,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SimTask {
    /// The arm's trefoil knot (8 s period, 1 s ramp-in), starting at its start posture.
    Trefoil,
    /// A vertical Gerono figure eight, 8 cm amplitude, 6 s period.
    Figure8,
    /// Quasi-random joint motion: seeded sums of sines within the joint limits.
    Random,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Switch {
    On,
    Off,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Controller {
    /// The arm's own (analytic) kinematics.
    Analytic,
    /// A served GP's mean and Jacobian (--model), over one Learn stream.
    Model,
}

/// Record a simulated arm performing a task.
#[derive(Debug, Args)]
pub struct RecordArgs {
    #[arg(long, value_enum)]
    pub arm: Arm,
    #[arg(long, value_enum)]
    pub task: SimTask,
    /// Seconds to record.
    #[arg(long)]
    pub duration: f64,
    /// Enable only the first K joints; the rest are locked at the start posture.
    #[arg(long)]
    pub joints: Option<usize>,
    /// Seed of the measurement noise and of the random task.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Measurement noise (q 1e-4 rad, dq 1e-3 rad/s, ddq 1e-2 rad/s², tau 1e-2 N·m,
    /// x/y/z 1e-4 m, Gaussian).
    #[arg(long, value_enum, default_value = "on")]
    pub noise: Switch,
    /// Write the recording to this CSV file.
    #[arg(
        short = 'o',
        long = "output",
        required_unless_present = "upload",
        conflicts_with = "upload"
    )]
    pub output: Option<PathBuf>,
    /// Upload the recording as a data set instead.
    #[arg(long, requires = "name")]
    pub upload: bool,
    /// Name of the uploaded data set.
    #[arg(long)]
    pub name: Option<String>,
    /// Kinematics of the task-space controller. Joint tasks (random) ignore it, except that
    /// --learn on still teaches the model every sample.
    #[arg(long, value_enum, default_value = "analytic")]
    pub controller: Controller,
    /// The GP (gp_…) for --controller model; it must map q1..qK to x,y,z.
    #[arg(long, required_if_eq("controller", "model"))]
    pub model: Option<String>,
    /// With --controller model: learn every tick's measured sample online (the model's
    /// version grows by one per row).
    #[arg(long, value_enum, default_value = "off")]
    pub learn: Switch,
}

/// Follow a joint trajectory with the joint-space controller and record it.
#[derive(Debug, Args)]
pub struct TrackArgs {
    #[arg(long, value_enum)]
    pub arm: Arm,
    /// Enable only the first K joints; the rest are locked at the start posture.
    #[arg(long)]
    pub joints: Option<usize>,
    /// A CSV file with a time column t and joint columns q1..qK (other columns are ignored).
    #[arg(long, required_unless_present = "dataset", conflicts_with = "dataset")]
    pub trajectory: Option<PathBuf>,
    /// A stored data set (ds_…) with columns t and q1..qK, downloaded from --server.
    #[arg(long)]
    pub dataset: Option<String>,
    /// How q̇ and q̈ follow from the rows' q: gcv (a cubic smoothing spline per joint, λ by
    /// generalized cross-validation), noise=SIGMA (λ at which the RMS residual is SIGMA rad),
    /// lambda=L (L in rad²·s³), or none (the interpolating spline through every row: exact
    /// for noise-free rows, but measurement noise becomes huge accelerations).
    #[arg(long, default_value = "gcv", value_parser = SmoothingArg::parse)]
    pub smoothing: SmoothingArg,
    /// Seconds to record (default: the trajectory's time span plus half a control period, so
    /// the rows of a trajectory recorded at the arm's rate are recorded again one for one).
    /// Time is shifted: the recording's t = 0 is the trajectory's first row.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Seed of the measurement noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Measurement noise, as for `sim record`.
    #[arg(long, value_enum, default_value = "on")]
    pub noise: Switch,
    /// Write the recording to this CSV file.
    #[arg(
        short = 'o',
        long = "output",
        required_unless_present = "upload",
        conflicts_with = "upload"
    )]
    pub output: Option<PathBuf>,
    /// Upload the recording as a data set instead.
    #[arg(long, requires = "name")]
    pub upload: bool,
    /// Name of the uploaded data set.
    #[arg(long)]
    pub name: Option<String>,
}

/// The chain, start posture and rate of an arm, reduced to `joints` if asked.
fn arm_setup(arm: Arm, joints: Option<usize>) -> Result<(Chain, Vec<f64>, f64), CliError> {
    let (chain, q_full, hz) = match arm {
        Arm::Wam => (
            robot::wam(),
            robot::wam_start_posture(),
            robot::WAM_CONTROL_HZ,
        ),
        Arm::Master => (
            robot::master(),
            robot::master_start_posture(),
            robot::MASTER_CONTROL_HZ,
        ),
    };
    match joints {
        None => Ok((chain, q_full, hz)),
        Some(k) => {
            let sub = chain
                .subset(k, &q_full)
                .map_err(|e| CliError::local(format!("--joints: {e}")))?;
            Ok((sub, q_full[..k].to_vec(), hz))
        }
    }
}

fn build_task(
    task: SimTask,
    arm: Arm,
    chain: &Chain,
    q0: &[f64],
    seed: u64,
) -> robot::Result<Task> {
    Ok(match task {
        SimTask::Trefoil => Task::Trefoil(match arm {
            Arm::Wam => robot::wam_trefoil(chain, q0)?,
            Arm::Master => robot::master_trefoil(chain, q0)?,
        }),
        SimTask::Figure8 => Task::FigureEight(FigureEight::vertical(
            chain.ee_position(q0)?,
            0.08,
            6.0,
            1.0,
        )?),
        SimTask::Random => Task::JointSines(JointSines::seeded(
            chain,
            q0,
            &JointSinesParams {
                seed,
                ..JointSinesParams::default()
            },
        )?),
    })
}

fn arm_name(arm: Arm) -> &'static str {
    match arm {
        Arm::Wam => "wam",
        Arm::Master => "master",
    }
}

/// Progress on stderr for long simulations (about 20 simulated seconds per wall-clock
/// second: shown from 60 s on), callable from the simulation thread.
fn progress_bar(duration: f64) -> impl FnMut(f64) + Send + 'static {
    let mut progress = Progress::steps("simulate", 1000, duration >= 60.0);
    move |f| {
        progress.update((f * 1000.0) as u64);
        if f >= 1.0 {
            progress.finish(1000);
        }
    }
}

fn record_config(duration: f64, hz: f64, q0: Vec<f64>, seed: u64, noise: Switch) -> RecordConfig {
    let mut config = RecordConfig::new(duration, hz, q0);
    config.seed = seed;
    if noise == Switch::Off {
        config = config.without_noise();
    }
    config
}

/// Records with the analytic controller on a blocking thread.
async fn simulate_analytic(
    chain: Chain,
    task: Task,
    config: RecordConfig,
) -> Result<Recording, CliError> {
    let progress = progress_bar(config.duration);
    tokio::task::spawn_blocking(move || robot::record(&chain, &task, &config, progress))
        .await
        .map_err(|e| CliError::local(format!("simulation thread failed: {e}")))?
        .map_err(|e| CliError::local(format!("simulation failed: {e}")))
}

impl From<ServedError> for CliError {
    fn from(e: ServedError) -> Self {
        match e {
            ServedError::Status(status) => CliError::from(status),
            other => CliError::local(other.to_string()),
        }
    }
}

/// Simulates `sim record`: the recording, the rate, and the Learn stream's statistics with
/// `--controller model`.
pub async fn simulate(
    opts: &ClientOpts,
    args: &RecordArgs,
) -> Result<(Recording, f64, Option<LearnStats>), CliError> {
    if !(args.duration > 0.0 && args.duration.is_finite()) {
        return Err(CliError::local(
            "--duration must be a positive number of seconds",
        ));
    }
    if args.controller == Controller::Analytic && (args.model.is_some() || args.learn == Switch::On)
    {
        return Err(CliError::local(
            "--model and --learn on need --controller model",
        ));
    }
    let (chain, q0, hz) = arm_setup(args.arm, args.joints)?;
    let task = build_task(args.task, args.arm, &chain, &q0, args.seed)
        .map_err(|e| CliError::local(format!("cannot set up the task: {e}")))?;
    let config = record_config(args.duration, hz, q0, args.seed, args.noise);
    match (&args.controller, &args.model) {
        (Controller::Model, Some(id)) => {
            let channel = connect(opts).await?;
            let progress = progress_bar(config.duration);
            let learn = args.learn == Switch::On;
            let (recording, stats) =
                record_with_served_model(channel, id, &chain, &task, &config, learn, progress)
                    .await
                    .map_err(|e| match e {
                        ServedError::Model(m) => CliError::local(format!("--model: {m}")),
                        other => CliError::from(other),
                    })?;
            Ok((recording, hz, Some(stats)))
        }
        (Controller::Model, None) => Err(CliError::local("--controller model needs --model gp_…")),
        (Controller::Analytic, _) => Ok((simulate_analytic(chain, task, config).await?, hz, None)),
    }
}

/// Where a recording goes: a CSV file, or a data set of this name.
enum Sink {
    Csv(PathBuf),
    Upload(String),
}

impl Sink {
    fn of(output: &Option<PathBuf>, name: &Option<String>) -> Sink {
        match output {
            Some(path) => Sink::Csv(path.clone()),
            None => Sink::Upload(name.clone().unwrap_or_default()),
        }
    }
}

/// Writes or uploads `recording`, then prints `summary` (with `rows`, `cols`, `rate_hz`,
/// `tracking_rmse_m`, `joint_rmse_rad`, `max_limit_violation_rad`, `saturated_steps`,
/// `followed_steps` (control ticks, one per row), `saturated_share` (their ratio) and
/// `dataset_id` added) as JSON, or `line` and where the rows went.
async fn emit(
    opts: &ClientOpts,
    recording: Recording,
    arm: Arm,
    hz: f64,
    sink: Sink,
    mut summary: Value,
    line: String,
) -> Result<(), CliError> {
    let (rows, cols) = (recording.rows, recording.cols());
    let (limit_violation, saturated) = (recording.max_limit_violation, recording.saturated_steps);
    if limit_violation > 0.0 || saturated > 0 {
        eprintln!(
            "warning: the arm left its joint limits by up to {limit_violation:.3e} rad and hit a torque limit in {saturated} control steps"
        );
    }
    summary["rows"] = json!(rows);
    summary["cols"] = json!(cols);
    summary["rate_hz"] = json!(hz);
    summary["tracking_rmse_m"] = json!(recording.rmse);
    summary["joint_rmse_rad"] = json!(recording.joint_rmse);
    summary["max_limit_violation_rad"] = json!(limit_violation);
    summary["saturated_steps"] = json!(saturated);
    summary["followed_steps"] = json!(rows);
    summary["saturated_share"] = json!(saturated as f64 / rows.max(1) as f64);
    let dataset_id = match &sink {
        Sink::Csv(path) => {
            let mut writer = CsvWriter::create(path, &recording.columns)?;
            writer.write_values(&recording.data)?;
            writer.finish()?;
            None
        }
        Sink::Upload(name) => {
            let bytes = (recording.data.len() * 8) as u64;
            let source = MemorySource::new(recording.columns, recording.data);
            let info = upload_source(
                opts,
                Box::new(source),
                name.clone(),
                arm_name(arm).to_owned(),
                hz,
                bytes,
            )
            .await?;
            Some(info.id)
        }
    };
    summary["dataset_id"] = json!(dataset_id);
    if opts.json {
        println!("{summary}");
    } else {
        println!("{line}: {rows} rows × {cols} columns at {hz} Hz");
        match (&dataset_id, &sink) {
            (Some(id), _) => println!("uploaded as {id}"),
            (None, Sink::Csv(path)) => println!("wrote {}", path.display()),
            (None, Sink::Upload(_)) => {}
        }
    }
    Ok(())
}

pub async fn record(opts: &ClientOpts, args: RecordArgs) -> Result<(), CliError> {
    let (recording, hz, stats) = simulate(opts, &args).await?;
    let arm = arm_name(args.arm);
    let task = match args.task {
        SimTask::Trefoil => "trefoil",
        SimTask::Figure8 => "figure8",
        SimTask::Random => "random",
    };
    let controller = match args.controller {
        Controller::Analytic => "analytic",
        Controller::Model => "model",
    };
    let mut summary = json!({ "arm": arm, "task": task, "controller": controller });
    let mut line = format!(
        "{arm} {task} ({controller} controller), tracking RMSE {:.3} mm",
        recording.rmse * 1e3
    );
    if let Some(s) = &stats {
        summary["model_id"] = json!(args.model);
        summary["learn"] = json!({
            "ticks": s.ticks,
            "p50_us": s.p50_us,
            "p99_us": s.p99_us,
            "max_us": s.max_us,
            "learned": s.learned,
            "initial_version": s.initial_version,
            "final_version": s.final_version,
        });
        line += &format!(
            "; {} round trips, p50 {:.0} µs, p99 {:.0} µs; model version {} -> {}",
            s.ticks, s.p50_us, s.p99_us, s.initial_version, s.final_version
        );
    }
    let sink = Sink::of(&args.output, &args.name);
    emit(opts, recording, args.arm, hz, sink, summary, line).await
}

/// A stored data set's column names and row-major values.
async fn download_rows(opts: &ClientOpts, id: &str) -> Result<(Vec<String>, Vec<f64>), CliError> {
    let table = crate::sim::client::Client::new(connect(opts).await?)
        .download(id)
        .await
        .map_err(|e| match e {
            crate::sim::client::ExperimentError::Status(status) => CliError::from(status),
            other => CliError::local(other.to_string()),
        })?;
    Ok((table.columns, table.data))
}

/// Every row of a CSV (or .npy with no names: refused) file.
fn read_file_rows(path: &std::path::Path) -> Result<(Vec<String>, Vec<f64>), CliError> {
    let mut source = open_matrix(path, ReadOptions::default())?;
    let names = source.column_names().to_vec();
    let mut values = Vec::new();
    while source.read_rows(65_536, &mut values)? > 0 {}
    Ok((names, values))
}

/// The `t, q1..qk` columns of row-major `values` (column `names`), as rows of `1 + k`.
fn pick_trajectory(
    names: &[String],
    values: &[f64],
    k: usize,
    what: &str,
    arm: Arm,
) -> Result<Vec<f64>, CliError> {
    let wanted: Vec<String> = std::iter::once("t".to_string())
        .chain(served::joint_columns(k))
        .collect();
    let index: Vec<usize> = wanted
        .iter()
        .map(|w| {
            names.iter().position(|c| c == w).ok_or_else(|| {
                CliError::local(format!(
                    "{what}: no column '{w}'; sim track needs columns {} for the {} with {k}                      enabled joints (it has {})",
                    wanted.join(","),
                    arm_name(arm),
                    names.join(",")
                ))
            })
        })
        .collect::<Result<_, _>>()?;
    let width = names.len().max(1);
    Ok(values
        .chunks_exact(width)
        .flat_map(|row| index.iter().map(move |&i| row[i]))
        .collect())
}

/// The smoothing used, per joint: `{"method", "joints": [{joint, lambda, gcv, dof,
/// residual_std, rms_residual, at_search_bound}] | null}`.
fn smoothing_json(arg: &SmoothingArg, trajectory: &JointTrajectory) -> Value {
    let method = match arg.0 {
        None => "none",
        Some(crate::linalg::Smoothing::Gcv) => "gcv",
        Some(crate::linalg::Smoothing::NoiseStd(_)) => "noise",
        Some(crate::linalg::Smoothing::Lambda(_)) => "lambda",
    };
    let joints = trajectory.smoothing().map(|fits| {
        fits.iter()
            .enumerate()
            .map(|(j, f)| {
                json!({
                    "joint": format!("q{}", j + 1),
                    "lambda": f.lambda,
                    "gcv": f.gcv,
                    "dof": f.dof,
                    "residual_std": f.residual_std,
                    "rms_residual": f.rms_residual,
                    "at_search_bound": f.at_search_bound,
                })
            })
            .collect::<Vec<_>>()
    });
    json!({ "method": method, "argument": arg.to_string(), "joints": joints })
}

/// `mantra sim track`.
pub async fn track(opts: &ClientOpts, args: TrackArgs) -> Result<(), CliError> {
    let (chain, _, hz) = arm_setup(args.arm, args.joints)?;
    let k = chain.dof();
    let (what, (names, values)) = match (&args.trajectory, &args.dataset) {
        (Some(path), _) => (path.display().to_string(), read_file_rows(path)?),
        (None, Some(id)) => (format!("data set {id}"), download_rows(opts, id).await?),
        (None, None) => return Err(CliError::local("give --trajectory FILE or --dataset ID")),
    };
    let rows = pick_trajectory(&names, &values, k, &what, args.arm)?;
    let trajectory = match args.smoothing.0 {
        None => JointTrajectory::from_rows(&chain, &rows, 1 + k),
        Some(smoothing) => JointTrajectory::smoothed(&chain, &rows, 1 + k, smoothing),
    }
    .map_err(|e| CliError::local(format!("{what}: {e}")))?;
    let smoothing = smoothing_json(&args.smoothing, &trajectory);
    let duration = args.duration.unwrap_or(trajectory.duration() + 0.5 / hz);
    if !(duration > 0.0 && duration.is_finite()) {
        return Err(CliError::local(
            "--duration must be a positive number of seconds",
        ));
    }
    let clamped = trajectory.clamped().clone();
    if clamped.samples > 0 {
        let joints: Vec<String> = clamped
            .per_joint
            .iter()
            .enumerate()
            .filter(|(_, c)| **c > 0)
            .map(|(j, c)| format!("q{} {c}", j + 1))
            .collect();
        eprintln!(
            "warning: {} targets in {} rows lay outside the joint limits and were clamped ({})",
            clamped.samples,
            clamped.rows,
            joints.join(", ")
        );
    }
    let offset = trajectory.time_offset();
    let span = trajectory.duration();
    let config = record_config(
        duration,
        hz,
        trajectory.start_posture().to_vec(),
        args.seed,
        args.noise,
    );
    let recording = simulate_analytic(chain, Task::JointTrajectory(trajectory), config).await?;
    let arm = arm_name(args.arm);
    let summary = json!({
        "arm": arm,
        "task": "trajectory",
        "source": what,
        "trajectory_rows": rows.len() / (1 + k),
        "trajectory_span_s": span,
        "time_offset_s": offset,
        "clamped": clamped.samples,
        "clamped_rows": clamped.rows,
        "clamped_per_joint": clamped.per_joint,
        "smoothing": smoothing,
    });
    let line = format!(
        "{arm} tracking {what} (smoothing {}, clamped {} targets), joint RMSE {:.3e} rad, \
         torque saturated in {} of {} ticks",
        args.smoothing,
        clamped.samples,
        recording.joint_rmse,
        recording.saturated_steps,
        recording.rows
    );
    let sink = Sink::of(&args.output, &args.name);
    emit(opts, recording, args.arm, hz, sink, summary, line).await
}
