//! `mantra sim record`: simulate an arm doing a task at its own rate and write the
//! recording to CSV or upload it as a data set.

use super::ClientOpts;
use super::client::CliError;
use super::datasets::upload_source;
use super::files::{CsvWriter, MemorySource};
use super::progress::Progress;
use crate::robot::{
    self, Chain, FigureEight, JointSines, JointSinesParams, RecordConfig, Recording, Task,
};
use clap::{Args, ValueEnum};
use serde_json::json;
use std::path::PathBuf;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Arm {
    /// Barrett WAM, 7 DoF, recorded at 500 Hz.
    Wam,
    /// The Master-arm stand-in (see README), 8 DoF, recorded at 480 Hz.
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

/// Simulates the recording (on a blocking thread, with progress on stderr).
pub async fn simulate(args: &RecordArgs) -> Result<(Recording, f64), CliError> {
    if !(args.duration > 0.0 && args.duration.is_finite()) {
        return Err(CliError::local(
            "--duration must be a positive number of seconds",
        ));
    }
    let (chain, q0, hz) = arm_setup(args.arm, args.joints)?;
    let task = build_task(args.task, args.arm, &chain, &q0, args.seed)
        .map_err(|e| CliError::local(format!("cannot set up the task: {e}")))?;
    let mut config = RecordConfig::new(args.duration, hz, q0);
    config.seed = args.seed;
    if args.noise == Switch::Off {
        config = config.without_noise();
    }
    // About 20 simulated seconds per wall-clock second: show progress past a few seconds.
    let long = args.duration >= 60.0;
    let recording = tokio::task::spawn_blocking(move || {
        let mut progress = Progress::steps("simulate", 1000, long);
        let result = robot::record(&chain, &task, &config, |f| {
            progress.update((f * 1000.0) as u64)
        });
        progress.finish(1000);
        result
    })
    .await
    .map_err(|e| CliError::local(format!("simulation thread failed: {e}")))?
    .map_err(|e| CliError::local(format!("simulation failed: {e}")))?;
    Ok((recording, hz))
}

pub async fn record(opts: &ClientOpts, args: RecordArgs) -> Result<(), CliError> {
    let (recording, hz) = simulate(&args).await?;
    let arm = match args.arm {
        Arm::Wam => "wam",
        Arm::Master => "master",
    };
    let task = match args.task {
        SimTask::Trefoil => "trefoil",
        SimTask::Figure8 => "figure8",
        SimTask::Random => "random",
    };
    let (rows, cols, rmse) = (recording.rows, recording.cols(), recording.rmse);
    let (limit_violation, saturated) = (recording.max_limit_violation, recording.saturated_steps);
    if limit_violation > 0.0 || saturated > 0 {
        eprintln!(
            "warning: the arm left its joint limits by up to {limit_violation:.3e} rad and hit a torque limit in {saturated} control steps"
        );
    }
    let mut dataset_id = None;
    if let Some(path) = &args.output {
        let mut writer = CsvWriter::create(path, &recording.columns)?;
        writer.write_values(&recording.data)?;
        writer.finish()?;
    } else {
        let name = args.name.clone().unwrap_or_default();
        let bytes = (recording.data.len() * 8) as u64;
        let source = MemorySource::new(recording.columns, recording.data);
        let info = upload_source(opts, Box::new(source), name, arm.to_owned(), hz, bytes).await?;
        dataset_id = Some(info.id);
    }
    if opts.json {
        println!(
            "{}",
            json!({
                "arm": arm,
                "task": task,
                "rows": rows,
                "cols": cols,
                "rate_hz": hz,
                "tracking_rmse_m": rmse,
                "max_limit_violation_rad": limit_violation,
                "saturated_steps": saturated,
                "dataset_id": dataset_id,
            })
        );
    } else {
        println!(
            "{arm} {task}: {rows} rows × {cols} columns at {hz} Hz, tracking RMSE {:.3} mm",
            rmse * 1e3
        );
        match (&dataset_id, &args.output) {
            (Some(id), _) => println!("uploaded as {id}"),
            (None, Some(path)) => println!("wrote {}", path.display()),
            (None, None) => {}
        }
    }
    Ok(())
}
