//! Where the linear transformation breaks down (the paper's open question, Section IV): arm
//! pairs of growing difference from the WAM-4, each aligned by the direct linear map and by
//! LPA (local linear maps blended by a Gaussian mixture), through the service.
//!
//! # The pairs
//!
//! The source is always the WAM-4 (the first four WAM joints, the rest locked at the start
//! posture, as in III-B). Each target arm moves *the same joint motion* (row `i` of both data
//! sets is the same instant), so the pairs are exact and the only difference is the arm:
//! * `identical`: the WAM-4 itself (difference 0);
//! * `links ×r`, r ∈ {1.25, 1.5, 2}: the WAM-4 whose forearm (the tool offset of the locked
//!   joints, from joint 4 to the end effector) is `r` times as long; the upper arm is kept.
//!   (Scaling *every* length by `r` would scale the end effector about the base, a linear
//!   image the direct map reproduces exactly.)
//! * `offset δ`, δ ∈ {0.3, 0.6, 1.2} rad: the WAM-4 whose joints 2 and 4 read `δ` and `−δ`
//!   less than their true angle (a calibration offset: the recorded `q` is the source's, the
//!   end effector is at `FK(q + (0, δ, 0, −δ))`);
//! * `master-5`: the Master's first five joints from its own start posture; joint `k ≤ 4`
//!   moves the WAM's joint `k`'s deviation from its start posture, joint 5 half of joint 1's;
//! * `permuted`: the WAM-4 whose joints take the source's deviations in the order
//!   (2, 1, 4, 3) (one arm's joint axes permuted).
//!
//! # The motion and what is measured
//!
//! The training motion is a seeded sum of three sines per joint (amplitudes summing to
//! [`MOTION_AMPLITUDE`] rad, frequencies in 0.05–0.4 Hz) around each arm's start posture,
//! sampled at [`RATE_HZ`]; every recorded value gets seeded Gaussian noise (1 mrad, 1 mm). The
//! held-out motion is a joint-space Lissajous figure (joints 1, 3 at ω, joints 2, 4 at 2ω,
//! amplitude 0.6 rad, period 10 s), noise-free, which neither fit sees. For each pair and
//! columns `q + x, y, z` at latent dimension [`LATENT_DIM`] (the paper's 7 for III-B; the
//! Master-5 has 8 columns):
//! * **held-out transfer error**: an LPA fit with `K = auto` reports the held-out MSE (last
//!   20 % of the training rows, target standardized units) of the blend and of the direct map
//!   fitted on the same first rows;
//! * **figure error**: the held-out motion of the source is transferred by each map; the
//!   target's end effector at the transferred joints (clamped to its limits) is compared with
//!   the target's true path for that motion (RMSE, m), the III-B measure without the tracking
//!   controller;
//! * **the forward-kinematics model**: exact GPs `q → x, y, z` (hyperparameters fitted by the
//!   service) trained on 200 evenly spaced target rows alone, on 1 000 alone, and on the 200
//!   plus 800 transferred source rows (direct or LPA), scored on the target's held-out motion
//!   (RMSE, m).

use super::{
    Arm, KIN_LATENT_DIM, joint_names, path_error, path_of, robot_error, tracking::model_rmse,
};
use crate::proto;
use crate::robot::Chain;
use crate::sim::client::{Client, ExperimentError, Result, Table, entries};
use crate::sim::summary::{Breakdown, BreakdownPair};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Sampling rate of the kinematic motions (Hz).
pub const RATE_HZ: f64 = 50.0;
/// The largest joint deviation of the training motion (rad).
pub const MOTION_AMPLITUDE: f64 = 1.0;
/// Latent dimension of both maps (III-B's).
pub const LATENT_DIM: u32 = KIN_LATENT_DIM;
/// Target rows of the small and the large own-data models, and transferred rows added.
pub const FEW_ROWS: usize = 200;
pub const MANY_ROWS: usize = 1000;
pub const TRANSFERRED_ROWS: usize = 800;

/// Sizes of the study.
#[derive(Debug, Clone, PartialEq)]
pub struct BreakdownConfig {
    /// Seconds of training motion (rows = seconds × [`RATE_HZ`]).
    pub motion_s: f64,
    /// Seconds of the held-out motion.
    pub test_s: f64,
    /// Pair names to run (all of [`PAIR_NAMES`] for the full study).
    pub pairs: Vec<String>,
    pub seed: u64,
}

/// Every pair, in order of growing difference (module docs).
pub const PAIR_NAMES: [&str; 9] = [
    "identical",
    "links x1.25",
    "links x1.5",
    "links x2",
    "offset 0.3",
    "offset 0.6",
    "offset 1.2",
    "master-5",
    "permuted",
];

impl BreakdownConfig {
    /// The whole family, 60 s of training motion.
    pub fn full() -> Self {
        BreakdownConfig {
            motion_s: 60.0,
            test_s: 20.0,
            pairs: PAIR_NAMES.map(String::from).to_vec(),
            seed: 1,
        }
    }

    /// The demo's small version: four pairs spanning the family, 40 s of motion.
    pub fn demo() -> Self {
        BreakdownConfig {
            motion_s: 40.0,
            test_s: 20.0,
            pairs: ["identical", "links x2", "master-5", "permuted"]
                .map(String::from)
                .to_vec(),
            seed: 1,
        }
    }

    /// Tests: two pairs, 30 s.
    pub fn quick() -> Self {
        BreakdownConfig {
            motion_s: 30.0,
            test_s: 10.0,
            pairs: ["identical", "links x2"].map(String::from).to_vec(),
            seed: 1,
        }
    }
}

/// A target arm: its chain, start posture, how its joints follow the source's deviations,
/// and the calibration offset of its readings.
struct Target {
    name: String,
    family: &'static str,
    difference: f64,
    chain: Chain,
    q0: Vec<f64>,
    /// Target joint `k` takes `gain_k ×` source deviation `from_k`.
    follow: Vec<(usize, f64)>,
    /// Added to the recorded joints before the forward kinematics.
    offset: Vec<f64>,
}

/// `chain` with its forearm (the tool offset) `r` times as long.
fn longer_forearm(chain: &Chain, r: f64) -> Chain {
    let mut c = chain.clone();
    for p in &mut c.tool.p {
        *p *= r;
    }
    c
}

fn target(name: &str, wam: &Arm) -> Result<Target> {
    let same = |family, difference, chain: Chain, follow, offset| Target {
        name: name.to_string(),
        family,
        difference,
        chain,
        q0: wam.q0.clone(),
        follow,
        offset,
    };
    let identity: Vec<(usize, f64)> = (0..4).map(|k| (k, 1.0)).collect();
    Ok(match name {
        "identical" => same("identical", 0.0, wam.chain.clone(), identity, vec![0.0; 4]),
        "links x1.25" | "links x1.5" | "links x2" => {
            let r: f64 = name[7..].parse().expect("a ratio");
            same(
                "links",
                r,
                longer_forearm(&wam.chain, r),
                identity,
                vec![0.0; 4],
            )
        }
        "offset 0.3" | "offset 0.6" | "offset 1.2" => {
            let d: f64 = name[7..].parse().expect("an offset");
            same(
                "offset",
                d,
                wam.chain.clone(),
                identity,
                vec![0.0, d, 0.0, -d],
            )
        }
        "master-5" => {
            let master = Arm::master(Some(5))?;
            let mut follow = identity;
            follow.push((0, 0.5));
            Target {
                name: name.into(),
                family: "master",
                difference: 1.0,
                chain: master.chain,
                q0: master.q0,
                follow,
                offset: vec![0.0; 5],
            }
        }
        "permuted" => same(
            "permuted",
            1.0,
            wam.chain.clone(),
            vec![(1, 1.0), (0, 1.0), (3, 1.0), (2, 1.0)],
            vec![0.0; 4],
        ),
        other => {
            return Err(ExperimentError::Invalid(format!(
                "unknown breakdown pair '{other}'; choose {}",
                PAIR_NAMES.join(", ")
            )));
        }
    })
}

/// Seeded joint deviations of the training motion: `rows × 4`.
fn training_deviations(rows: usize, seed: u64) -> Vec<[f64; 4]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let terms: Vec<[(f64, f64, f64); 3]> = (0..4)
        .map(|_| {
            let w: [f64; 3] = [0.5, 0.3, 0.2];
            w.map(|share| {
                (
                    share * MOTION_AMPLITUDE,
                    rng.random_range(0.05..0.4),
                    rng.random_range(0.0..std::f64::consts::TAU),
                )
            })
        })
        .collect();
    (0..rows)
        .map(|i| {
            let t = i as f64 / RATE_HZ;
            std::array::from_fn(|j| {
                terms[j]
                    .iter()
                    .map(|(a, f, p)| a * (std::f64::consts::TAU * f * t + p).sin())
                    .sum()
            })
        })
        .collect()
}

/// The held-out Lissajous motion: `rows × 4`.
fn test_deviations(rows: usize) -> Vec<[f64; 4]> {
    let w = std::f64::consts::TAU / 10.0;
    (0..rows)
        .map(|i| {
            let t = i as f64 / RATE_HZ;
            [
                0.6 * (w * t).sin(),
                0.6 * (2.0 * w * t).sin(),
                0.6 * (w * t + 0.7).sin(),
                0.6 * (2.0 * w * t + 1.3).sin(),
            ]
        })
        .collect()
}

/// The rows `(t, q1..qn, x, y, z)` of `chain` moving the deviations `dev` (mapped by
/// `follow`) around `q0`, with seeded noise when `noise`.
fn rows_of(
    chain: &Chain,
    q0: &[f64],
    follow: &[(usize, f64)],
    offset: &[f64],
    dev: &[[f64; 4]],
    noise: Option<u64>,
) -> Result<Table> {
    let n = chain.dof();
    let mut rng = ChaCha8Rng::seed_from_u64(noise.unwrap_or(0));
    let mut data = Vec::with_capacity(dev.len() * (n + 4));
    let (lo, hi) = (chain.lower_limits(), chain.upper_limits());
    for (i, d) in dev.iter().enumerate() {
        let q: Vec<f64> = (0..n)
            .map(|k| {
                let (from, gain) = follow[k];
                (q0[k] + gain * d[from]).clamp(lo[k], hi[k])
            })
            .collect();
        let true_q: Vec<f64> = q.iter().zip(offset).map(|(a, b)| a + b).collect();
        let x = chain.ee_position(&true_q).map_err(robot_error)?;
        data.push(i as f64 / RATE_HZ);
        let mut noisy = |v: f64, sd: f64| {
            if noise.is_some() {
                v + sd * rng.sample::<f64, _>(StandardNormal)
            } else {
                v
            }
        };
        for v in q {
            data.push(noisy(v, 1e-3));
        }
        for v in x {
            data.push(noisy(v, 1e-3));
        }
    }
    let mut columns = vec!["t".to_string()];
    columns.extend(joint_names("q", n));
    columns.extend(["x", "y", "z"].map(String::from));
    Ok(Table { columns, data })
}

/// `count` rows of `table` evenly spaced over it.
fn evenly(table: &Table, count: usize) -> Table {
    let rows = table.rows();
    let cols = table.cols();
    let idx = crate::sim::plots::downsample_indices(rows, count);
    Table {
        columns: table.columns.clone(),
        data: idx
            .iter()
            .flat_map(|&i| table.data[i * cols..(i + 1) * cols].to_vec())
            .collect(),
    }
}

/// The RMSE (m) between the target's end effector at the transferred joints (clamped) and
/// the true path ([`path_error`] over their common rows).
fn figure_error(t: &Target, moved: &Table, truth: &Table) -> Result<f64> {
    let n = t.chain.dof();
    let q = moved.select(&joint_names("q", n))?;
    let achieved = q
        .data
        .chunks_exact(n)
        .map(|row| {
            let mut qr = row.to_vec();
            t.chain.clamp_to_limits(&mut qr);
            for (a, b) in qr.iter_mut().zip(&t.offset) {
                *a += b;
            }
            t.chain.ee_position(&qr).map_err(robot_error)
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(path_error(&achieved, &path_of(truth)?).rmse_m)
}

fn gp_request(datasets: Vec<String>, name: &str, seed: u64) -> proto::TrainModelRequest {
    proto::TrainModelRequest {
        dataset_ids: datasets,
        inputs: entries(&["q"]),
        outputs: entries(&["ee"]),
        kind: proto::ModelKind::Exact as i32,
        hyper_fit: Some(proto::HyperFitOptions {
            max_rows: 400,
            restarts: 2,
            seed,
        }),
        name: name.into(),
        ..Default::default()
    }
}

/// Runs the study (module docs) through `client`.
pub async fn breakdown(client: &Client, cfg: &BreakdownConfig) -> Result<Breakdown> {
    let wam = Arm::wam(Some(4))?;
    let rows = (cfg.motion_s * RATE_HZ).round() as usize;
    let test_rows = (cfg.test_s * RATE_HZ).round() as usize;
    let dev = training_deviations(rows, cfg.seed);
    let test = test_deviations(test_rows);
    let identity: Vec<(usize, f64)> = (0..4).map(|k| (k, 1.0)).collect();
    let zero = vec![0.0; 4];
    let source = rows_of(
        &wam.chain,
        &wam.q0,
        &identity,
        &zero,
        &dev,
        Some(cfg.seed + 10),
    )?;
    let source_test = rows_of(&wam.chain, &wam.q0, &identity, &zero, &test, None)?;
    let source_info = client
        .upload("breakdown-wam4", "wam", RATE_HZ, &source)
        .await?;
    let source_test_info = client
        .upload("breakdown-wam4-lissajous", "wam", RATE_HZ, &source_test)
        .await?;
    let source_some = client
        .upload(
            "breakdown-wam4-800",
            "wam",
            RATE_HZ,
            &evenly(&source, TRANSFERRED_ROWS),
        )
        .await?;
    let kin = ["q", "ee"];
    let mut pairs = Vec::new();
    for (p, name) in cfg.pairs.iter().enumerate() {
        let t = target(name, &wam)?;
        let seed = cfg.seed + 100 + p as u64;
        let table = rows_of(&t.chain, &t.q0, &t.follow, &t.offset, &dev, Some(seed))?;
        let truth = rows_of(&t.chain, &t.q0, &t.follow, &t.offset, &test, None)?;
        let robot = format!("target: {name}");
        let info = client.upload(&robot, &robot, RATE_HZ, &table).await?;
        let fit = |method: proto::AlignmentMethod, lpa: Option<proto::LpaOptions>| {
            client.fit(proto::FitAlignmentRequest {
                source_dataset_id: source_info.id.clone(),
                target_dataset_id: info.id.clone(),
                source_columns: entries(&kin),
                target_columns: entries(&kin),
                method: method as i32,
                latent_dim: LATENT_DIM,
                lpa,
                ..Default::default()
            })
        };
        let direct = fit(proto::AlignmentMethod::Direct, None).await?;
        let lpa = fit(
            proto::AlignmentMethod::Lpa,
            Some(proto::LpaOptions::default()),
        )
        .await?;
        let report = lpa
            .lpa
            .clone()
            .ok_or_else(|| ExperimentError::Invalid("an lpa fit without its report".into()))?;
        let (holdout_lpa, holdout_direct) = match (report.holdout_mse, report.holdout_direct_mse) {
            (Some(a), Some(b)) => (a, b),
            _ => {
                return Err(ExperimentError::Invalid(format!(
                    "pair {name}: no held-out error ({})",
                    report.holdout_note
                )));
            }
        };
        let mut figure = [0.0; 2];
        let mut transferred = Vec::new();
        for (k, al) in [&direct, &lpa].into_iter().enumerate() {
            let (moved, _) = client.transform(&al.id, &source_test_info.id, "").await?;
            figure[k] = figure_error(&t, &moved, &truth)?;
            let (_, stored) = client
                .transform(&al.id, &source_some.id, &format!("{name}: 800 transferred"))
                .await?;
            transferred.push(stored.ok_or_else(|| {
                ExperimentError::Invalid("a transform with store_as stored nothing".into())
            })?);
        }
        let few = client
            .upload(
                &format!("{name}: 200"),
                &robot,
                RATE_HZ,
                &evenly(&table, FEW_ROWS),
            )
            .await?;
        let many = client
            .upload(
                &format!("{name}: 1000"),
                &robot,
                RATE_HZ,
                &evenly(&table, MANY_ROWS),
            )
            .await?;
        let mut fk = [0.0; 4];
        let sets = [
            vec![few.id.clone()],
            vec![many.id.clone()],
            vec![few.id.clone(), transferred[0].clone()],
            vec![few.id.clone(), transferred[1].clone()],
        ];
        for (k, datasets) in sets.into_iter().enumerate() {
            let model = client
                .train(gp_request(datasets, &format!("{name}: fk {k}"), cfg.seed))
                .await?;
            fk[k] = model_rmse(client, &model.id, &truth).await?;
        }
        pairs.push(BreakdownPair {
            name: t.name,
            family: t.family.into(),
            difference: t.difference,
            target_joints: t.chain.dof(),
            lpa_clusters: report.clusters,
            holdout_direct_standardized: holdout_direct,
            holdout_lpa_standardized: holdout_lpa,
            figure_direct_m: figure[0],
            figure_lpa_m: figure[1],
            fk_own_few_m: fk[0],
            fk_own_many_m: fk[1],
            fk_few_plus_direct_m: fk[2],
            fk_few_plus_lpa_m: fk[3],
        });
    }
    Ok(Breakdown {
        latent_dim: LATENT_DIM as usize,
        motion_rows: rows,
        test_rows,
        few_rows: FEW_ROWS,
        many_rows: MANY_ROWS,
        transferred_rows: TRANSFERRED_ROWS,
        pairs,
    })
}
