//! III-C, speeding up tracking-control learning with another robot's data, under the paper's
//! stated conditions, and the transfer map beyond it.
//!
//! # The paper's setup, and every choice made where it is silent
//!
//! The paper (Section III-C, with III-B's "figure-eight test trajectory … placed inside the
//! space defined by the trefoil knot" and its desired eight drawn "with the same initial posture
//! as the trefoil knot") fixes: the WAM with 4 joints, the Master's trefoil data as the source,
//! J = 7, 3 s of quasi-random burn-in, rough alignment between the Master data and those 3 s,
//! the transferred rows training the sparse GP, and a GP-based task-space controller tracking a
//! figure eight with learning stopped or continued. It reports that the burn-in alone fails.
//! What it leaves open is chosen here from its words, before any condition was run, and never
//! changed to make one succeed:
//!
//! * **The start posture** is the posture the WAM's trefoil starts from
//!   ([`robot::wam_start_posture`], first 4 joints). The burn-in and every tracking run start
//!   there, at rest.
//! * **The eight** ([`paper_eight`]) is a Gerono eight centred at the trefoil's start point
//!   (a Gerono eight starts at its centre, so the arm starts on it, at the trefoil's initial
//!   posture), in the plane of the trefoil's two largest extents (x–y: the knot
//!   `c + s·(sin u + 2 sin 2u, cos u − 2 cos 2u, −sin 3u)` spans ±3s in x, [−3s, 1.125s] in y and
//!   only ±s in z), with the largest amplitude for which it stays inside the knot's bounding box:
//!   along x the start is at the box's centre, so A ≤ 3s; along y the start lies s below the
//!   centre, 2s above the box's lower edge, so A/2 ≤ 2s. Hence **A = 3s** (12 cm for the WAM's
//!   s = 4 cm). Its period is the trefoil's (8 s, the same speed of traversal per loop) with the
//!   trefoil's 1 s ramp-in; a run tracks `ExperimentConfig::eight_s` (two loops in the full
//!   configuration).
//! * **The burn-in** is quasi-random joint motion from the start posture: sums of three sines
//!   per joint up to 1 Hz within the excursion limits of [`robot::JointSinesParams`], seeded,
//!   recorded at 500 Hz with measurement noise. Every burn-in length uses the same motion, so
//!   a shorter burn-in is the beginning of a longer one.
//! * **The models**: sparse online GPs q → x, y, z with the experiment's capacity,
//!   hyperparameters fitted on a seeded subsample.
//!
//! # Conditions
//!
//! The paper's four, as before: `no_transfer_{stopped,continued}` train on the burn-in alone;
//! `transfer_{stopped,continued}` ("plain" transfer) add the Master's rows transferred by rough
//! alignment with the skewness sign policy, trained with one noise variance for all rows. The
//! two guarded conditions `guarded_transfer_{stopped,continued}` use the same rough alignment
//! with its signs chosen from the data (the `search` policy with the target's end-effector
//! columns named as outputs: the pattern whose transferred rows agree best with a model of the
//! burn-in's own rows) and train with a noise variance of their own for the transferred rows,
//! fitted by the marginal likelihood with the other hyperparameters on a subsample stratified
//! by data set. They use no residual filter: a filter against a model of the burn-in drops
//! exactly the transferred rows that overlap the burn-in, which are the rows the marginal
//! likelihood needs to see how far the transfer is off (decided before any guarded run; the
//! filter stays a training option). "Stopped" freezes the model after training; "continued"
//! keeps learning online from every tick's measured sample over the `Learn` stream, the arm's
//! own samples with the arm's own noise.
//!
//! # The transfer map
//!
//! Every burn-in length of `ExperimentConfig::grid_burn_ins_s` × every placement of
//! `ExperimentConfig::placements` (the paper's eight scaled: a small one inside the burn-in's
//! reach up to one twice the paper's, well outside it) × {none, plain, guarded} × {stopped,
//! continued}. The conditions above are its cells at the paper's burn-in and eight. A
//! continued run changes its model, so each continued run learns on a fresh copy: the same
//! training request again with the fitted hyperparameters given (training is deterministic, so
//! the copy is the model).
//!
//! # The online curve
//!
//! The paper's learning time, measured as it means it: after the paper's burn-in, each model
//! (fresh copies) tracks the paper's eight for `ExperimentConfig::online_s` seconds while
//! learning online; the tracking error over a sliding window of one loop, every second, against
//! the seconds of online learning so far, counting the burn-in. A curve has *settled* at the
//! first time from which every later window is within the tracking limit.

use super::{Arm, KIN_LATENT_DIM, KinematicPair, Timings, joint_names, path_of, path_samples};
use super::{ExperimentConfig, record, robot_error};
use crate::proto;
use crate::robot::{FigureEight, JointSines, JointSinesParams, Recording, Task};
use crate::sim::client::{Client, ExperimentError, Result, Table, entries};
use crate::sim::report::track_limit;
use crate::sim::served::record_with_served_model;
use crate::sim::summary::{
    Condition, GridCell, GuardReport, OnlinePoint, OnlineSettle, PlacementAnalytic, PlacementInfo,
    SignSearchReport, TrackingSetup, TrackingSpeedup, TrackingTraces, TransferReport,
};

/// The paper's eight's amplitude in units of the trefoil's scale s (module docs).
pub const EIGHT_AMPLITUDE_PER_SCALE: f64 = 3.0;
/// Loops of the eight tracked per run in the full configuration (after the ramp-in).
pub const EIGHT_LOOPS: f64 = 2.0;
/// The online curve's step between windows (each window is one loop of the eight), s.
const ONLINE_STEP_S: f64 = 1.0;

/// An eight of the transfer map: the paper's eight scaled by `of_paper` about its centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    pub name: &'static str,
    pub of_paper: f64,
}

/// The placements of the transfer map, smallest first: a quarter of the paper's eight (inside
/// the burn-in's reach), half of it, the paper's, and twice it (well outside the reach).
pub const PLACEMENTS: [Placement; 4] = [
    Placement {
        name: "small",
        of_paper: 0.25,
    },
    Placement {
        name: "half",
        of_paper: 0.5,
    },
    Placement {
        name: "paper",
        of_paper: 1.0,
    },
    Placement {
        name: "large",
        of_paper: 2.0,
    },
];

/// The placement named `name` ([`PLACEMENTS`]).
pub fn placement(name: &str) -> Option<Placement> {
    PLACEMENTS.iter().copied().find(|p| p.name == name)
}

/// How the Master's data take part.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Transfer {
    None,
    Plain,
    Guarded,
}

impl Transfer {
    const ALL: [Transfer; 3] = [Transfer::None, Transfer::Plain, Transfer::Guarded];

    fn name(self) -> &'static str {
        match self {
            Transfer::None => "none",
            Transfer::Plain => "plain",
            Transfer::Guarded => "guarded",
        }
    }

    /// The III-C condition name of this transfer with learning stopped or continued.
    fn condition(self, learn: bool) -> &'static str {
        match (self, learn) {
            (Transfer::None, false) => "no_transfer_stopped",
            (Transfer::None, true) => "no_transfer_continued",
            (Transfer::Plain, false) => "transfer_stopped",
            (Transfer::Plain, true) => "transfer_continued",
            (Transfer::Guarded, false) => "guarded_transfer_stopped",
            (Transfer::Guarded, true) => "guarded_transfer_continued",
        }
    }
}

/// The eight of `arm` scaled by `of_paper` (module docs: centred at the trefoil's start point,
/// in the trefoil's x–y plane, amplitude `of_paper × 3s`, the trefoil's period and ramp).
pub(super) fn paper_eight(arm: &Arm, of_paper: f64) -> Result<FigureEight> {
    let trefoil = arm.trefoil()?;
    let centre = arm.chain.ee_position(&arm.q0).map_err(robot_error)?;
    FigureEight::new(
        centre,
        of_paper * EIGHT_AMPLITUDE_PER_SCALE * trefoil.scale,
        trefoil.period,
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        trefoil.ramp,
    )
    .map_err(robot_error)
}

/// What III-C produced.
pub struct TrackingRun {
    pub summary: TrackingSpeedup,
    pub traces: TrackingTraces,
}

/// The stages a run of III-C has (for [`super::planned_stages`]).
pub(super) fn planned_stages(cfg: &ExperimentConfig) -> usize {
    // The analytic eights, then per burn-in: burn-in and transfers, training, each
    // placement's runs; then the online curve.
    1 + burn_ins(cfg).len() * (2 + placements(cfg).len()) + 1
}

/// The grid's burn-in lengths, with the paper's burn-in among them.
fn burn_ins(cfg: &ExperimentConfig) -> Vec<f64> {
    let mut b = cfg.grid_burn_ins_s.clone();
    if !b.contains(&cfg.burn_in_s) {
        b.push(cfg.burn_in_s);
    }
    b.sort_by(f64::total_cmp);
    b
}

/// The grid's placements, with the paper's eight among them.
fn placements(cfg: &ExperimentConfig) -> Vec<Placement> {
    let mut p: Vec<Placement> = cfg
        .placements
        .iter()
        .filter_map(|name| placement(name))
        .collect();
    if !p.iter().any(|p| p.name == "paper") {
        p.push(PLACEMENTS[2]);
    }
    p.sort_by(|a, b| a.of_paper.total_cmp(&b.of_paper));
    p
}

/// The burn-in of `seconds`, recorded and uploaded: its id and its recording.
async fn burn_in(
    client: &Client,
    wam: &Arm,
    seconds: f64,
    seed: u64,
) -> Result<(String, Recording)> {
    let sines = JointSines::seeded(
        &wam.chain,
        &wam.q0,
        &JointSinesParams {
            max_freq_hz: 1.0,
            seed,
            ..JointSinesParams::default()
        },
    )
    .map_err(robot_error)?;
    let rec = record(wam, Task::JointSines(sines), wam.config(seconds, seed)).await?;
    let name = format!("wam4-burn-in-{seconds}s");
    let id = client
        .upload(&name, "wam", wam.hz, &Table::from(&rec))
        .await?
        .id;
    Ok((id, rec))
}

/// The largest end-effector distance of a recording from `start`, m.
fn reach(rec: &Recording, start: [f64; 3]) -> Result<f64> {
    let table = Table::from(rec);
    Ok(path_of(&table)?
        .iter()
        .map(|p| {
            ((p[0] - start[0]).powi(2) + (p[1] - start[1]).powi(2) + (p[2] - start[2]).powi(2))
                .sqrt()
        })
        .fold(0.0, f64::max))
}

/// A trained model and the request that made it, to train fresh copies of it.
#[derive(Clone)]
struct Trained {
    info: proto::ModelInfo,
    request: proto::TrainModelRequest,
}

impl Trained {
    /// A fresh copy: the same request with the fitted hyperparameters and data-set noises
    /// given, which trains the same model again (the sparse GP's training is deterministic).
    async fn copy(&self, client: &Client) -> Result<String> {
        let mut request = self.request.clone();
        request.hyperparameters = self.info.hyperparameters.clone();
        request.hyper_fit = None;
        request.dataset_noise = self
            .info
            .training
            .iter()
            .enumerate()
            .map(|(i, t)| match (i, t.noise_variance) {
                (0, _) => proto::DatasetNoise::default(),
                (_, Some(v)) if t.noise_mode != proto::NoiseMode::Shared as i32 => {
                    proto::DatasetNoise {
                        mode: proto::NoiseMode::Given as i32,
                        value: Some(v),
                    }
                }
                _ => proto::DatasetNoise {
                    mode: proto::NoiseMode::Shared as i32,
                    value: None,
                },
            })
            .collect();
        // The transfer guard's decision is made: a copy keeps what the model kept.
        request.transfer_guard = None;
        if self.info.training.iter().any(|t| t.rows_guarded > 0) {
            request.dataset_ids.truncate(1);
            request.dataset_noise.clear();
        }
        request.name = format!("{} (copy)", self.info.name);
        Ok(client.train(request).await?.id)
    }
}

/// The training request of a model q → x, y, z on `datasets`, each with the service's default
/// noise (one fitted per data set).
fn train_request(
    cfg: &ExperimentConfig,
    datasets: Vec<String>,
    name: &str,
) -> proto::TrainModelRequest {
    proto::TrainModelRequest {
        dataset_ids: datasets,
        inputs: entries(&["q"]),
        outputs: entries(&["ee"]),
        kind: proto::ModelKind::Sogp as i32,
        capacity: Some(cfg.capacity),
        hyper_fit: Some(proto::HyperFitOptions {
            max_rows: cfg.hyper_rows,
            restarts: 2,
            seed: cfg.seed,
        }),
        name: name.into(),
        ..Default::default()
    }
}

async fn train(client: &Client, request: proto::TrainModelRequest) -> Result<Trained> {
    let info = client.train(request.clone()).await?;
    Ok(Trained { info, request })
}

/// The Master data transferred into the burn-in's space by a rough alignment (J = 7), stored:
/// the fitted alignment and the stored data set's id.
async fn transfer(
    client: &Client,
    pair: &KinematicPair,
    burn_in: &str,
    kind: Transfer,
    tag: &str,
) -> Result<(proto::FittedAlignment, String)> {
    let kin = ["q", "ee"];
    let mut request = proto::FitAlignmentRequest {
        source_dataset_id: pair.master_raw_id.clone(),
        target_dataset_id: burn_in.into(),
        source_columns: entries(&kin),
        target_columns: entries(&kin),
        method: proto::AlignmentMethod::Rough as i32,
        latent_dim: KIN_LATENT_DIM,
        ..Default::default()
    };
    match kind {
        // Signs from the data: the pattern whose transferred rows agree best with a model of
        // the burn-in's own end-effector positions (model consistency).
        Transfer::Guarded => {
            request.sign_policy = proto::SignPolicy::Search as i32;
            request.target_outputs = entries(&["ee"]);
        }
        _ => request.sign_policy = proto::SignPolicy::Skewness as i32,
    }
    let fitted = client.fit(request).await?;
    let (_, stored) = client
        .transform(
            &fitted.id,
            &pair.master_raw_id,
            &format!("master5-as-wam4-{}-{tag}", kind.name()),
        )
        .await?;
    let stored = stored
        .ok_or_else(|| ExperimentError::Invalid("the transform stored no data set".into()))?;
    Ok((fitted, stored))
}

/// The RMS distance between the transferred rows' end effector and the WAM's true kinematics
/// at their joint positions, m (the simulator's ground truth).
async fn rows_fk_rmse(client: &Client, wam: &Arm, dataset: &str) -> Result<(f64, u64)> {
    let table = client.download(dataset).await?;
    let n = wam.chain.dof();
    let q = table.select(&joint_names("q", n))?;
    let x = path_of(&table)?;
    let mut sq = 0.0;
    for (r, xr) in x.iter().enumerate() {
        let mut qr = q.data[r * n..(r + 1) * n].to_vec();
        wam.chain.clamp_to_limits(&mut qr);
        let p = wam.chain.ee_position(&qr).map_err(robot_error)?;
        sq += (0..3).map(|k| (p[k] - xr[k]).powi(2)).sum::<f64>();
    }
    let rows = x.len().max(1);
    Ok(((sq / rows as f64).sqrt(), x.len() as u64))
}

/// Tracks `eight` for `seconds` with the served `model`, learning online or not.
async fn track(
    client: &Client,
    wam: &Arm,
    model: &str,
    learn: bool,
    eight: &FigureEight,
    seconds: f64,
    seed: u64,
) -> Result<(Recording, f64)> {
    let task = Task::FigureEight(eight.clone());
    let config = wam.config(seconds, seed);
    let (rec, stats) = record_with_served_model(
        client.channel(),
        model,
        &wam.chain,
        &task,
        &config,
        learn,
        |_| {},
    )
    .await
    .map_err(|e| ExperimentError::Invalid(format!("learned-model control failed: {e}")))?;
    Ok((rec, stats.p99_us))
}

/// The RMSE (m, over x, y, z) of `model`'s mean on the joint positions and end-effector
/// positions of `truth`.
pub(super) async fn model_rmse(client: &Client, model: &str, truth: &Table) -> Result<f64> {
    let n = truth.columns.iter().filter(|c| c.starts_with('q')).count();
    let q = truth.select(&joint_names("q", n))?;
    let xyz = ["x", "y", "z"].map(String::from);
    let x = truth.select(&xyz)?;
    let response = client
        .models()
        .predict(proto::PredictRequest {
            model_id: model.into(),
            inputs: Some(proto::Matrix {
                rows: q.rows() as u32,
                cols: q.cols() as u32,
                data: crate::codec::encode_f64s(&q.data),
            }),
            ..Default::default()
        })
        .await?
        .into_inner();
    let mean = crate::codec::decode_f64s(&response.mean.unwrap_or_default().data)?;
    if mean.len() != x.data.len() {
        return Err(ExperimentError::Invalid(format!(
            "{} predicted values for {} rows of x, y, z",
            mean.len(),
            x.rows()
        )));
    }
    let sq: f64 = mean.iter().zip(&x.data).map(|(a, b)| (a - b).powi(2)).sum();
    Ok((sq / mean.len().max(1) as f64).sqrt())
}

/// The RMS of `errors` over windows of `window` rows ending every `step` rows (the first
/// window ends at row `window`): `(rows at the window's end, RMSE)`.
pub fn windowed_rmse(errors: &[f64], window: usize, step: usize) -> Vec<(usize, f64)> {
    let (window, step) = (window.max(1), step.max(1));
    let mut sq = Vec::with_capacity(errors.len() + 1);
    sq.push(0.0);
    for e in errors {
        sq.push(sq.last().copied().unwrap_or(0.0) + e * e);
    }
    (window..=errors.len())
        .step_by(step)
        .map(|end| {
            (
                end,
                ((sq[end] - sq[end - window]) / window as f64)
                    .max(0.0)
                    .sqrt(),
            )
        })
        .collect()
}

/// The first `t` from which every later point of `curve` (sorted by `t`) is at or under
/// `limit`; `None` if the last point is above it.
pub fn settled_at(curve: &[(f64, f64)], limit: f64) -> Option<f64> {
    let mut settled = None;
    for &(t, rmse) in curve {
        if rmse <= limit {
            settled.get_or_insert(t);
        } else {
            settled = None;
        }
    }
    settled
}

/// One transfer's report (alignment, signs, weighting).
fn transfer_report(
    burn_in_s: f64,
    kind: Transfer,
    fitted: &proto::FittedAlignment,
    model: &proto::ModelInfo,
    (fk_rmse, rows): (f64, u64),
) -> TransferReport {
    let policy = proto::SignPolicy::try_from(fitted.sign_policy)
        .map(|p| {
            p.as_str_name()
                .trim_start_matches("SIGN_POLICY_")
                .to_lowercase()
        })
        .unwrap_or_default();
    let own = model
        .hyperparameters
        .as_ref()
        .map_or(f64::NAN, |h| h.noise_variance);
    let moved = model.training.get(1);
    let sign_search = fitted.sign_search.as_ref().map(|r| SignSearchReport {
        criterion: r.criterion.clone(),
        score: r.score,
        runner_up_score: r.runner_up_score,
        margin_relative: r.relative_margin,
    });
    TransferReport {
        burn_in_s,
        transfer: kind.name().into(),
        alignment_id: fitted.id.clone(),
        sign_policy: policy,
        signs: fitted.signs.clone(),
        sign_search,
        rows_fk_rmse_m: fk_rmse,
        rows,
        own_noise_variance: own,
        transferred_noise_variance: moved.and_then(|m| m.noise_variance),
        transferred_rows_kept: moved.map_or(0, |m| m.rows_kept),
        transferred_rows_filtered: moved.map_or(0, |m| m.rows_filtered),
        guard: model.transfer_guard.as_ref().map(|g| GuardReport {
            folds: g.folds,
            own_only_nmse: g.own_only_nmse,
            with_transfer_nmse: g.with_transfer_nmse,
            transfer_kept: g.transfer_kept,
        }),
    }
}

/// III-C and the transfer map. See the module docs. The Master-5 trefoil is the one of III-B.
pub async fn tracking_speedup(
    client: &Client,
    cfg: &ExperimentConfig,
    pair: &KinematicPair,
    timings: &mut Timings,
) -> Result<TrackingRun> {
    let wam = &pair.wam;
    let start = wam.chain.ee_position(&wam.q0).map_err(robot_error)?;
    let places = placements(cfg);
    let paper = paper_eight(wam, 1.0)?;
    let burn_seed = cfg.seed + 10;

    // The analytic controller on every eight: the reference, the truth the models are
    // measured on, and the tracking limit.
    let analytic = timings
        .stage("III-C analytic eights", async {
            let mut out = Vec::new();
            for p in &places {
                let eight = paper_eight(wam, p.of_paper)?;
                let rec = record(
                    wam,
                    Task::FigureEight(eight.clone()),
                    wam.config(cfg.eight_s, cfg.seed + 8),
                )
                .await?;
                out.push((*p, eight, rec));
            }
            Ok(out)
        })
        .await?;
    let analytic_of = |name: &str| {
        analytic
            .iter()
            .find(|(p, _, _)| p.name == name)
            .ok_or_else(|| ExperimentError::Invalid(format!("no analytic run of '{name}'")))
    };
    let (_, _, paper_analytic) = analytic_of("paper")?;
    let limit = track_limit(Some(paper_analytic.rmse));

    let mut grid = Vec::new();
    let mut transfers = Vec::new();
    let mut conditions = Vec::new();
    let mut paths = Vec::new();
    let mut reaches = Vec::new();
    let mut paper_models: Option<[Trained; 3]> = None;
    let mut burn_in_model_rmse = f64::NAN;
    for &b in &burn_ins(cfg) {
        let tag = format!("{b}s");
        let (burn, moved) = timings
            .stage(&format!("III-C burn-in {b} s and transfers"), async {
                let (burn, rec) = burn_in(client, wam, b, burn_seed).await?;
                reaches.push((b, reach(&rec, start)?));
                let plain = transfer(client, pair, &burn, Transfer::Plain, &tag).await?;
                let guarded = transfer(client, pair, &burn, Transfer::Guarded, &tag).await?;
                Ok((burn, [plain, guarded]))
            })
            .await?;
        let models = timings
            .stage(&format!("III-C train GPs, burn-in {b} s"), async {
                let none = train(
                    client,
                    train_request(cfg, vec![burn.clone()], &format!("burn-in {b} s")),
                );
                let plain = train(client, {
                    let mut r = train_request(
                        cfg,
                        vec![burn.clone(), moved[0].1.clone()],
                        &format!("burn-in {b} s + plain transfer"),
                    );
                    // The paper's transfer: the transferred rows weigh like the arm's own.
                    r.dataset_noise = vec![
                        proto::DatasetNoise::default(),
                        proto::DatasetNoise {
                            mode: proto::NoiseMode::Shared as i32,
                            value: None,
                        },
                    ];
                    r
                });
                // Guarded: the transferred rows get a noise of their own, fitted (the default).
                let guarded = train(
                    client,
                    proto::TrainModelRequest {
                        transfer_guard: Some(proto::TransferGuard::default()),
                        ..train_request(
                            cfg,
                            vec![burn.clone(), moved[1].1.clone()],
                            &format!("burn-in {b} s + guarded transfer"),
                        )
                    },
                );
                let (none, plain, guarded) = tokio::join!(none, plain, guarded);
                Ok([none?, plain?, guarded?])
            })
            .await?;
        for (k, kind) in [Transfer::Plain, Transfer::Guarded].into_iter().enumerate() {
            let fk = rows_fk_rmse(client, wam, &moved[k].1).await?;
            transfers.push(transfer_report(
                b,
                kind,
                &moved[k].0,
                &models[k + 1].info,
                fk,
            ));
        }
        for (place, eight, truth_rec) in &analytic {
            let truth = Table::from(truth_rec);
            let stage = format!("III-C burn-in {b} s, {} eight", place.name);
            let cells = timings
                .stage(&stage, async {
                    let mut cells = Vec::new();
                    for learn in [false, true] {
                        let mut ids = Vec::new();
                        for m in &models {
                            ids.push(if learn {
                                m.copy(client).await?
                            } else {
                                m.info.id.clone()
                            });
                        }
                        let runs = futures_util::future::join_all(ids.iter().map(|id| {
                            track(client, wam, id, learn, eight, cfg.eight_s, cfg.seed + 8)
                        }))
                        .await;
                        for ((kind, run), id) in Transfer::ALL.into_iter().zip(runs).zip(&ids) {
                            let (rec, p99) = run?;
                            let fit = if learn {
                                None
                            } else {
                                Some(model_rmse(client, id, &truth).await?)
                            };
                            cells.push((kind, learn, rec, p99, fit));
                        }
                    }
                    Ok(cells)
                })
                .await?;
            for (kind, learn, rec, p99, fit) in cells {
                grid.push(GridCell {
                    burn_in_s: b,
                    placement: place.name.into(),
                    transfer: kind.name().into(),
                    learning: if learn { "continued" } else { "stopped" }.into(),
                    rmse_m: rec.rmse,
                    max_error_m: rec.max_error,
                    model_rmse_m: fit,
                });
                if b == cfg.burn_in_s && place.name == "paper" {
                    if kind == Transfer::None && !learn {
                        burn_in_model_rmse = fit.unwrap_or(f64::NAN);
                    }
                    let name = kind.condition(learn);
                    conditions.push(Condition {
                        name: name.into(),
                        rmse_m: rec.rmse,
                        max_error_m: rec.max_error,
                        learn_p99_us: Some(p99),
                        model_rmse_m: fit,
                    });
                    paths.push((name.to_string(), path_of(&Table::from(&rec))?));
                }
            }
        }
        if b == cfg.burn_in_s {
            paper_models = Some(models);
        }
    }
    conditions.push(Condition {
        name: "analytic".into(),
        rmse_m: paper_analytic.rmse,
        max_error_m: paper_analytic.max_error,
        learn_p99_us: None,
        model_rmse_m: None,
    });
    paths.push(("analytic".into(), path_of(&Table::from(paper_analytic))?));
    conditions.sort_by_key(|c| {
        crate::sim::summary::CONDITION_NAMES
            .iter()
            .position(|n| *n == c.name)
    });
    let order = |name: &str| {
        crate::sim::summary::CONDITION_NAMES
            .iter()
            .position(|n| *n == name)
    };
    paths.sort_by_key(|(n, _)| order(n));

    // The online curve on fresh copies of the paper burn-in's models.
    let models = paper_models
        .ok_or_else(|| ExperimentError::Invalid("the paper's burn-in did not run".into()))?;
    let (online_curve, online_settle) = timings
        .stage("III-C online curve", async {
            let mut ids = Vec::new();
            for m in &models {
                ids.push(m.copy(client).await?);
            }
            let runs = futures_util::future::join_all(
                ids.iter()
                    .map(|id| track(client, wam, id, true, &paper, cfg.online_s, cfg.seed + 9)),
            )
            .await;
            let window = (paper.period * wam.hz).round() as usize;
            let step = (ONLINE_STEP_S * wam.hz).round() as usize;
            let mut curve = Vec::new();
            let mut settle = Vec::new();
            for (kind, run) in Transfer::ALL.into_iter().zip(runs) {
                let (rec, _) = run?;
                let pts: Vec<(f64, f64)> = windowed_rmse(&rec.tracking_errors, window, step)
                    .into_iter()
                    .map(|(end, rmse)| (cfg.burn_in_s + end as f64 / wam.hz, rmse))
                    .collect();
                settle.push(OnlineSettle {
                    transfer: kind.name().into(),
                    settled_s: settled_at(&pts, limit),
                    final_rmse_m: pts.last().map_or(f64::NAN, |p| p.1),
                    ends_s: pts.last().map_or(cfg.burn_in_s, |p| p.0),
                });
                curve.extend(pts.into_iter().map(|(t_s, rmse_m)| OnlinePoint {
                    t_s,
                    transfer: kind.name().into(),
                    rmse_m,
                }));
            }
            Ok((curve, settle))
        })
        .await?;

    let desired = path_samples(&paper, paper_analytic.rows, wam.hz);
    Ok(TrackingRun {
        summary: TrackingSpeedup {
            burn_in_s: cfg.burn_in_s,
            setup: TrackingSetup {
                eight_center_m: paper.centre,
                eight_size_m: paper.amplitude,
                eight_plane: "x-y".into(),
                eight_period_s: paper.period,
                eight_tracked_s: cfg.eight_s,
                burn_in_start: "the WAM trefoil's initial posture (also where every eight starts)"
                    .into(),
                burn_in_start_posture_rad: wam.q0.clone(),
                burn_in_model_rmse_on_eight_m: burn_in_model_rmse,
                burn_in_reach_m: reaches,
                placements: analytic
                    .iter()
                    .map(|(p, e, _)| PlacementInfo {
                        name: p.name.into(),
                        amplitude_m: e.amplitude,
                        of_paper: p.of_paper,
                        centre_m: e.centre,
                    })
                    .collect(),
            },
            tracking_limit_m: limit,
            conditions,
            grid,
            analytic: analytic
                .iter()
                .map(|(p, _, rec)| PlacementAnalytic {
                    placement: p.name.into(),
                    rmse_m: rec.rmse,
                    max_error_m: rec.max_error,
                })
                .collect(),
            transfers,
            online_curve,
            online_settle,
        },
        traces: TrackingTraces {
            desired,
            conditions: paths,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot;

    #[test]
    fn windowed_rmse_is_the_rms_of_each_window() {
        let errors = [1.0, 2.0, 3.0, 4.0, 5.0];
        let w = windowed_rmse(&errors, 2, 1);
        assert_eq!(w.len(), 4);
        for (end, rmse) in w {
            let want = ((errors[end - 2].powi(2) + errors[end - 1].powi(2)) / 2.0).sqrt();
            assert!((rmse - want).abs() < 1e-12, "{end}: {rmse} vs {want}");
        }
        let w = windowed_rmse(&errors, 3, 2);
        assert_eq!(w.iter().map(|p| p.0).collect::<Vec<_>>(), vec![3, 5]);
        assert!(windowed_rmse(&errors, 6, 1).is_empty());
    }

    #[test]
    fn a_curve_settles_where_it_stays_under_the_limit() {
        let curve = [
            (1.0, 0.5),
            (2.0, 0.05),
            (3.0, 0.2),
            (4.0, 0.05),
            (5.0, 0.01),
        ];
        assert_eq!(settled_at(&curve, 0.1), Some(4.0));
        assert_eq!(settled_at(&curve, 1.0), Some(1.0));
        assert_eq!(settled_at(&curve, 0.001), None);
        let rising = [(1.0, 0.01), (2.0, 0.5)];
        assert_eq!(settled_at(&rising, 0.1), None);
    }

    #[test]
    fn the_papers_eight_fits_inside_the_trefoils_bounding_box_and_starts_at_its_start() {
        let wam = Arm::wam(Some(4)).unwrap();
        let trefoil = wam.trefoil().unwrap();
        let eight = paper_eight(&wam, 1.0).unwrap();
        let s = trefoil.scale;
        let c = trefoil.centre;
        let start = wam.chain.ee_position(&wam.q0).unwrap();
        // The eight starts where the trefoil does.
        let p0 = robot::CartesianPath::sample(&eight, 0.0).p;
        let t0 = robot::CartesianPath::sample(&trefoil, 0.0).p;
        for k in 0..3 {
            assert!((p0[k] - start[k]).abs() < 1e-12 && (t0[k] - start[k]).abs() < 1e-12);
        }
        // Every point of the eight lies inside the knot's bounding box.
        for i in 0..=1000 {
            let t = eight.ramp + eight.period * i as f64 / 1000.0;
            let p = robot::CartesianPath::sample(&eight, t).p;
            assert!(p[0] >= c[0] - 3.0 * s - 1e-12 && p[0] <= c[0] + 3.0 * s + 1e-12);
            assert!(p[1] >= c[1] - 3.0 * s - 1e-12 && p[1] <= c[1] + 1.125 * s + 1e-12);
            assert!((p[2] - start[2]).abs() < 1e-12);
        }
        // And it is the largest such eight: 3s along x touches the box's sides.
        assert!((eight.amplitude - 3.0 * s).abs() < 1e-15);
    }
}
