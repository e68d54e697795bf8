//! The numbers of `mantra demo`: the serde types of `DIR/summary.json`, and the plot data
//! (traces) that the experiments hand to [`super::report::write_outputs`] beside them.
//!
//! `summary.json` has one key per experiment (`inverse_dynamics`, `figure_transfer`,
//! `tracking_speedup`), each omitted when that experiment did not run (`mantra sim
//! experiment NAME` writes only its own), and `timings_s`, the wall-clock seconds of each
//! stage. Units are in the field names (`_rad`, `_nm`, `_m`, `_s`, `_us`); `standardized`
//! means "in the target training data's standardized units" (each column centred and divided
//! by its standard deviation), so an MSE of 1 is as bad as predicting the mean.
//!
//! The traces are plot data only: they are never serialized, and a missing trace only means
//! that its plot is not drawn.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Everything `summary.json` holds.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Summary {
    /// III-A: inverse dynamics with direct correspondence (and rough alignment for contrast).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inverse_dynamics: Option<InverseDynamics>,
    /// III-B: a figure eight transferred directly from the Master to the WAM.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub figure_transfer: Option<FigureTransfer>,
    /// III-C: speeding up the learning of a tracking controller with transferred samples.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracking_speedup: Option<TrackingSpeedup>,
    /// Where the linear transformation breaks down: direct and LPA on arm pairs of growing
    /// difference from the WAM-4 (not in the paper; its open question).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub breakdown: Option<Breakdown>,
    /// Wall-clock seconds per stage (`"record_master"`, `"fit_direct"`, …), sorted by name.
    #[serde(default)]
    pub timings_s: BTreeMap<String, f64>,
}

/// The breakdown study (`crate::sim::experiments::breakdown`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Breakdown {
    /// Latent dimension of both maps.
    pub latent_dim: usize,
    /// Rows of the training motion and of the held-out motion.
    pub motion_rows: usize,
    pub test_rows: usize,
    /// Target rows of the small and large own-data models, and transferred rows added.
    pub few_rows: usize,
    pub many_rows: usize,
    pub transferred_rows: usize,
    /// One entry per pair, in order of growing difference.
    pub pairs: Vec<BreakdownPair>,
}

/// One arm pair of the breakdown study.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BreakdownPair {
    /// `identical`, `links x2`, `offset 0.6`, `master-5`, `permuted`, …
    pub name: String,
    /// `identical`, `links`, `offset`, `master` or `permuted`.
    pub family: String,
    /// The family's parameter: the length ratio, the offset (rad), 1 for master and permuted.
    pub difference: f64,
    pub target_joints: usize,
    /// The K the LPA fit chose (`auto`).
    pub lpa_clusters: u32,
    /// Held-out transfer MSE (last 20 % of the rows, target standardized units) of the direct
    /// map and of LPA, both fitted on the first 80 %.
    pub holdout_direct_standardized: f64,
    pub holdout_lpa_standardized: f64,
    /// RMSE (m) of the target's end effector at the transferred joints of the held-out
    /// motion against its true path.
    pub figure_direct_m: f64,
    pub figure_lpa_m: f64,
    /// Forward-kinematics GP RMSE (m) on the held-out motion: own few rows, own many rows,
    /// few plus transferred by direct, few plus transferred by LPA.
    pub fk_own_few_m: f64,
    pub fk_own_many_m: f64,
    pub fk_few_plus_direct_m: f64,
    pub fk_few_plus_lpa_m: f64,
}

/// The alignment method of one III-A fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FitMethod {
    /// Direct correspondence (paired rows), the paper's Eq. (3).
    Direct,
    /// Rough alignment: matching the latent Gaussians, no pairs.
    Rough,
}

impl FitMethod {
    /// The name used in `summary.json` and in the report.
    pub fn as_str(self) -> &'static str {
        match self {
            FitMethod::Direct => "direct",
            FitMethod::Rough => "rough",
        }
    }
}

/// III-A: the Master's inverse-dynamics data (q, q̇, q̈, τ of 8 joints) transferred into the
/// WAM's (7 joints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InverseDynamics {
    /// Columns of the source data set (32 = 4 × 8 joints).
    pub source_dims: usize,
    /// Columns of the target data set (28 = 4 × 7 joints).
    pub target_dims: usize,
    /// Paired rows after resampling to common times.
    pub rows: u64,
    /// One entry per fitted alignment (e.g. direct at the paper's J = 18, direct at the
    /// `auto` J, rough at J = 18).
    pub fits: Vec<IdFit>,
    /// The held-out sweep over `J` (the paper's Fig. 5).
    pub sweep: Sweep,
}

/// The error of one III-A alignment, measured on the transferred source rows against the
/// target's own rows at the same times.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IdFit {
    pub method: FitMethod,
    /// Latent dimension `J`.
    pub latent_dim: usize,
    /// Whether `J` was chosen by the service's `auto` rule.
    pub auto: bool,
    /// The fitted alignment's id (`al_…`).
    pub alignment_id: String,
    /// Mean over rows and target columns of the squared error, in standardized units.
    pub mse_standardized: f64,
    /// Root-mean-square error of each target joint position, rad (7 values for the WAM).
    pub rmse_q_rad: Vec<f64>,
    /// Root-mean-square error of each target joint torque, N·m.
    pub rmse_tau_nm: Vec<f64>,
    /// Mean over target columns of |mean of the transferred column − mean of the target
    /// column| / the target column's standard deviation: 0 = every mean recovered.
    pub mean_abs_error_standardized: f64,
    /// Smallest, over target columns, of std(transferred) / std(target): 1 = variance
    /// recovered.
    pub std_ratio_min: f64,
    /// Largest, over target columns, of std(transferred) / std(target).
    pub std_ratio_max: f64,
    /// Mean over rows and target columns of the raw squared error (rad², (rad/s)², …, N²m²),
    /// the paper's footnote measure, which small-motion joints pull towards zero.
    #[serde(default)]
    pub mse_raw: f64,
    /// The three target columns with the largest standardized MSE, with that MSE.
    #[serde(default)]
    pub worst_columns: Vec<(String, f64)>,
}

/// The held-out sweep over the latent dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sweep {
    /// `J = 0..=J_max`; `J = 0` is the baseline of predicting the target mean (≈ 1).
    pub points: Vec<SweepPoint>,
    /// The `J` the rule picks.
    pub suggested_latent_dim: usize,
    /// The rule, in words (e.g. "smallest J within 1% of the possible improvement").
    pub rule: String,
}

/// One point of the sweep.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SweepPoint {
    pub latent_dim: usize,
    /// Held-out MSE, standardized units.
    pub mse_standardized: f64,
}

/// A path error: the distance between an achieved and a desired end-effector path, sample by
/// sample at equal times.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PathError {
    /// Root-mean-square distance, m.
    pub rmse_m: f64,
    /// Largest distance, m.
    pub max_error_m: f64,
}

/// III-B: the Master's figure eight, transferred joint by joint and played on the WAM.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FigureTransfer {
    /// Joints enabled on the Master (5).
    pub source_joints: usize,
    /// Joints enabled on the WAM (4).
    pub target_joints: usize,
    /// Latent dimension (7).
    pub latent_dim: usize,
    /// Transferred samples that had to be clamped to the WAM's joint limits.
    pub clamped: u64,
    /// Against the Master's eight mapped by the similarity (scale and offset) between the
    /// two arms' trefoils.
    pub desired_similarity: PathError,
    /// Against the paper's definition: the eight the WAM's analytic controller draws from
    /// its trefoil's start posture.
    pub desired_literal: PathError,
    /// The same transfer of the Master's eight recorded without measurement noise, against the
    /// similarity eight: how much of the error is noise carried through the map.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_free_similarity: Option<PathError>,
    /// Control ticks in which the WAM following the (noisy) transferred trajectory hit a
    /// torque limit, out of `followed_steps`.
    #[serde(default)]
    pub saturated_steps: u64,
    #[serde(default)]
    pub followed_steps: u64,
}

/// The condition names of III-C, in the order the report lists them: the paper's four, the
/// two of guarded transfer, and the analytic controller.
pub const CONDITION_NAMES: [&str; 7] = [
    "no_transfer_stopped",
    "no_transfer_continued",
    "transfer_stopped",
    "transfer_continued",
    "guarded_transfer_stopped",
    "guarded_transfer_continued",
    "analytic",
];

/// III-C: tracking a figure eight with the learned forward-kinematics model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackingSpeedup {
    /// Seconds of quasi-random motion before the model is used (3 in the paper).
    pub burn_in_s: f64,
    /// Where the eight is and what the burn-in alone knows of it.
    pub setup: TrackingSetup,
    /// The tracking limit the verdicts use, m: `max(TRACK_FACTOR × analytic RMSE,
    /// TRACK_FLOOR_M)` on the paper's eight.
    pub tracking_limit_m: f64,
    /// One entry per condition ([`CONDITION_NAMES`]), on the paper's eight after the paper's
    /// burn-in: the grid's cells at that burn-in and placement, plus the analytic controller.
    pub conditions: Vec<Condition>,
    /// The transfer map: every burn-in × placement × transfer × learning cell.
    pub grid: Vec<GridCell>,
    /// The analytic controller on each placement's eight (the reference of its cells).
    #[serde(default)]
    pub analytic: Vec<PlacementAnalytic>,
    /// Each transfer that was made: its alignment, its sign choice and the training's
    /// weighting of the transferred rows.
    #[serde(default)]
    pub transfers: Vec<TransferReport>,
    /// Online learning while tracking the paper's eight after the paper's burn-in: the
    /// tracking error over a sliding window against seconds of online learning.
    pub online_curve: Vec<OnlinePoint>,
    /// Per transfer kind: when its online curve first stays under the tracking limit.
    #[serde(default)]
    pub online_settle: Vec<OnlineSettle>,
}

impl TrackingSpeedup {
    /// The condition of that name, if it ran.
    pub fn condition(&self, name: &str) -> Option<&Condition> {
        self.conditions.iter().find(|c| c.name == name)
    }
}

/// III-C's setup as run: the eight the paper describes and the burn-in before it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackingSetup {
    /// Centre of the paper's eight, m (base frame): the trefoil's start point.
    pub eight_center_m: [f64; 3],
    /// Amplitude A of the paper's eight (half its width along its first axis), m.
    pub eight_size_m: f64,
    /// The eight's plane, by its two axes (e.g. "x-y").
    pub eight_plane: String,
    /// Period of one loop, s, and the seconds tracked per run (ramp-in plus loops).
    pub eight_period_s: f64,
    pub eight_tracked_s: f64,
    /// Where the burn-in starts, in words, and that posture (rad).
    pub burn_in_start: String,
    pub burn_in_start_posture_rad: Vec<f64>,
    /// The burn-in-only model's own end-effector error on the paper eight's postures, m:
    /// how much the burn-in alone knows about the eight.
    pub burn_in_model_rmse_on_eight_m: f64,
    /// Per burn-in length: how far the end effector went from the start point, m.
    #[serde(default)]
    pub burn_in_reach_m: Vec<(f64, f64)>,
    /// The eights of the transfer map, by name.
    #[serde(default)]
    pub placements: Vec<PlacementInfo>,
}

/// One eight of the transfer map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlacementInfo {
    pub name: String,
    /// Amplitude A, m, and as a multiple of the paper's eight.
    pub amplitude_m: f64,
    pub of_paper: f64,
    pub centre_m: [f64; 3],
}

/// The analytic controller on one placement's eight.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlacementAnalytic {
    pub placement: String,
    pub rmse_m: f64,
    pub max_error_m: f64,
}

/// One cell of the transfer map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GridCell {
    pub burn_in_s: f64,
    pub placement: String,
    /// "none", "plain" or "guarded".
    pub transfer: String,
    /// "stopped" or "continued".
    pub learning: String,
    pub rmse_m: f64,
    pub max_error_m: f64,
    /// With learning stopped: the served model's own end-effector error on this eight's
    /// postures (the analytic run's), m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_rmse_m: Option<f64>,
}

/// One transfer of III-C: the rough alignment that made it and how training weighed it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransferReport {
    pub burn_in_s: f64,
    /// "plain" or "guarded".
    pub transfer: String,
    pub alignment_id: String,
    /// The sign policy of the rough alignment and the signs it chose.
    pub sign_policy: String,
    pub signs: Vec<f64>,
    /// Sign search only: its criterion, the chosen pattern's score, the runner-up's score and
    /// the relative margin between them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sign_search: Option<SignSearchReport>,
    /// The transferred rows' end-effector error against the WAM's true kinematics at their
    /// joint positions, m (RMS): a diagnostic only the simulator can compute.
    pub rows_fk_rmse_m: f64,
    pub rows: u64,
    /// The trained model's noise variance for the arm's own rows and for the transferred
    /// rows (standardized units; none when no transferred row was kept), and how many
    /// transferred rows training kept.
    pub own_noise_variance: f64,
    pub transferred_noise_variance: Option<f64>,
    pub transferred_rows_kept: u64,
    pub transferred_rows_filtered: u64,
    /// Guarded transfer: what the transfer guard measured on the burn-in's held-out rows.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub guard: Option<GuardReport>,
}

/// The transfer guard's held-out comparison (`TrainModelRequest.transfer_guard`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GuardReport {
    pub folds: u32,
    /// Held-out nMSE of the burn-in's rows without and with the transferred rows.
    pub own_only_nmse: f64,
    pub with_transfer_nmse: f64,
    pub transfer_kept: bool,
}

/// What the sign search of a rough alignment reported.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SignSearchReport {
    pub criterion: String,
    pub score: f64,
    pub runner_up_score: f64,
    pub margin_relative: f64,
}

/// One condition of III-C (on the paper's eight, after the paper's burn-in).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Condition {
    /// One of [`CONDITION_NAMES`].
    pub name: String,
    /// Root-mean-square tracking error, m.
    pub rmse_m: f64,
    /// Largest tracking error, m.
    pub max_error_m: f64,
    /// 99th percentile of the Learn stream's round trip, µs; `None` for `analytic`, which
    /// has no Learn stream.
    pub learn_p99_us: Option<f64>,
    /// The served model's RMSE (m, over x, y, z) predicting the end effector from the joint
    /// positions of the analytic controller's eight, before tracking: how well it knows the
    /// kinematics it is asked about.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_rmse_m: Option<f64>,
}

/// One point of the online curve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OnlinePoint {
    /// Seconds of online learning at the end of the window, counting the burn-in.
    pub t_s: f64,
    /// "none", "plain" or "guarded".
    pub transfer: String,
    /// RMS tracking error over the window that ends at `t_s`, m.
    pub rmse_m: f64,
}

/// When an online curve first stays under the tracking limit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OnlineSettle {
    pub transfer: String,
    /// The first `t_s` from which every later window is at or under the limit; `None` if the
    /// last window is above it.
    pub settled_s: Option<f64>,
    /// The last window's RMSE, m, and where the curve ends, s.
    pub final_rmse_m: f64,
    pub ends_s: f64,
}

impl Summary {
    /// `Ok` if every number is finite; otherwise the path of the first non-finite one, e.g.
    /// `inverse_dynamics.fits[2].rmse_q_rad[3] is NaN`.
    pub fn check_finite(&self) -> Result<(), String> {
        fn num(path: &dyn Fn() -> String, v: f64) -> Result<(), String> {
            if v.is_finite() {
                Ok(())
            } else {
                Err(format!("{} is {v}", path()))
            }
        }
        fn nums(path: &dyn Fn() -> String, vs: &[f64]) -> Result<(), String> {
            for (i, &v) in vs.iter().enumerate() {
                num(&|| format!("{}[{i}]", path()), v)?;
            }
            Ok(())
        }
        fn path_error(path: &dyn Fn() -> String, e: &PathError) -> Result<(), String> {
            num(&|| format!("{}.rmse_m", path()), e.rmse_m)?;
            num(&|| format!("{}.max_error_m", path()), e.max_error_m)
        }

        if let Some(id) = &self.inverse_dynamics {
            for (i, f) in id.fits.iter().enumerate() {
                let p = |field: &str| format!("inverse_dynamics.fits[{i}].{field}");
                num(&|| p("mse_standardized"), f.mse_standardized)?;
                nums(&|| p("rmse_q_rad"), &f.rmse_q_rad)?;
                nums(&|| p("rmse_tau_nm"), &f.rmse_tau_nm)?;
                num(
                    &|| p("mean_abs_error_standardized"),
                    f.mean_abs_error_standardized,
                )?;
                num(&|| p("std_ratio_min"), f.std_ratio_min)?;
                num(&|| p("std_ratio_max"), f.std_ratio_max)?;
            }
            for (i, pt) in id.sweep.points.iter().enumerate() {
                num(
                    &|| format!("inverse_dynamics.sweep.points[{i}].mse_standardized"),
                    pt.mse_standardized,
                )?;
            }
        }
        if let Some(ft) = &self.figure_transfer {
            path_error(
                &|| "figure_transfer.desired_similarity".into(),
                &ft.desired_similarity,
            )?;
            path_error(
                &|| "figure_transfer.desired_literal".into(),
                &ft.desired_literal,
            )?;
        }
        if let Some(ts) = &self.tracking_speedup {
            num(&|| "tracking_speedup.burn_in_s".into(), ts.burn_in_s)?;
            for (i, c) in ts.conditions.iter().enumerate() {
                let p = |field: &str| format!("tracking_speedup.conditions[{i}].{field}");
                num(&|| p("rmse_m"), c.rmse_m)?;
                num(&|| p("max_error_m"), c.max_error_m)?;
                if let Some(v) = c.learn_p99_us {
                    num(&|| p("learn_p99_us"), v)?;
                }
            }
            num(
                &|| "tracking_speedup.tracking_limit_m".into(),
                ts.tracking_limit_m,
            )?;
            num(
                &|| "tracking_speedup.setup.burn_in_model_rmse_on_eight_m".into(),
                ts.setup.burn_in_model_rmse_on_eight_m,
            )?;
            for (i, c) in ts.grid.iter().enumerate() {
                let p = |field: &str| format!("tracking_speedup.grid[{i}].{field}");
                num(&|| p("rmse_m"), c.rmse_m)?;
                num(&|| p("max_error_m"), c.max_error_m)?;
            }
            for (i, c) in ts.transfers.iter().enumerate() {
                let p = |field: &str| format!("tracking_speedup.transfers[{i}].{field}");
                num(&|| p("rows_fk_rmse_m"), c.rows_fk_rmse_m)?;
                if let Some(v) = c.transferred_noise_variance {
                    num(&|| p("transferred_noise_variance"), v)?;
                }
                if let Some(g) = &c.guard {
                    num(&|| p("guard.own_only_nmse"), g.own_only_nmse)?;
                    num(&|| p("guard.with_transfer_nmse"), g.with_transfer_nmse)?;
                }
            }
            for (i, c) in ts.online_curve.iter().enumerate() {
                let p = |field: &str| format!("tracking_speedup.online_curve[{i}].{field}");
                num(&|| p("t_s"), c.t_s)?;
                num(&|| p("rmse_m"), c.rmse_m)?;
            }
        }
        if let Some(b) = &self.breakdown {
            for (i, q) in b.pairs.iter().enumerate() {
                let p = |field: &str| format!("breakdown.pairs[{i}].{field}");
                nums(
                    &|| p("errors"),
                    &[
                        q.difference,
                        q.holdout_direct_standardized,
                        q.holdout_lpa_standardized,
                        q.figure_direct_m,
                        q.figure_lpa_m,
                        q.fk_own_few_m,
                        q.fk_own_many_m,
                        q.fk_few_plus_direct_m,
                        q.fk_few_plus_lpa_m,
                    ],
                )?;
            }
        }
        for (stage, &v) in &self.timings_s {
            num(&|| format!("timings_s.{stage}"), v)?;
        }
        Ok(())
    }
}

/// Per-joint curves of one quantity (joint positions or torques), indexed `[joint][sample]`,
/// all at the times of [`IdTraces::t`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Traces {
    /// The Master's own rows (8 joints).
    pub source: Vec<Vec<f64>>,
    /// The WAM's own rows (7 joints).
    pub target: Vec<Vec<f64>>,
    /// The Master's rows transferred by direct correspondence (7 joints).
    pub direct: Vec<Vec<f64>>,
    /// The Master's rows transferred by rough alignment (7 joints).
    pub rough: Vec<Vec<f64>>,
}

/// III-A plot data (the paper's Figs. 3 and 4). The plots draw the whole span of `t`
/// (downsampled to at most [`super::plots::MAX_LINE_POINTS`] points per line); hand over a
/// window of a period or two for legible panels.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct IdTraces {
    /// Sample times, s.
    pub t: Vec<f64>,
    /// Joints of the target arm (one panel each).
    pub target_joints: usize,
    /// Joint positions, rad.
    pub q: Traces,
    /// Joint torques, N·m.
    pub tau: Traces,
}

/// III-B plot data: WAM end-effector paths (base frame, m).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FigureTraces {
    pub desired_similarity: Vec<[f64; 3]>,
    pub desired_literal: Vec<[f64; 3]>,
    pub achieved: Vec<[f64; 3]>,
}

/// III-C plot data: the desired eight and each condition's achieved path (base frame, m).
/// The transfer map and the online curve are drawn from the summary itself.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TrackingTraces {
    pub desired: Vec<[f64; 3]>,
    /// `(condition name, achieved path)`.
    pub conditions: Vec<(String, Vec<[f64; 3]>)>,
}

/// What [`super::report::write_outputs`] needs: the summary and whatever traces exist.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ReportInput {
    pub summary: Summary,
    pub inverse_dynamics: Option<IdTraces>,
    pub figure_transfer: Option<FigureTraces>,
    pub tracking: Option<TrackingTraces>,
}
