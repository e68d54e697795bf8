//! Sweep of the latent dimension `J` with held-out contiguous blocks.
//!
//! # Method
//!
//! Rows are split into contiguous blocks by row index (time order is kept, so neighbouring,
//! strongly correlated samples do not straddle train and test). One streaming pass accumulates
//! [`Moments`] per block; training moments of an evaluation are the Chan merge of its training
//! blocks, so k folds cost one pass. For each `J = 1..=J_max` a direct fit on the training
//! moments is scored on the held-out moments with [`residual_mse_from_moments`]: the MSE of
//! the transferred held-out rows in the *training* target's standardized units (mean over rows
//! and target columns), averaged over evaluations weighted by held-out rows. No rows are
//! stored.
//!
//! # The `auto` rule
//!
//! `auto_j` is the **smallest `J` that achieves all but `auto_rel_tol` (default 1%) of the
//! possible improvement** over the baseline `mse_0` (the held-out MSE of predicting the target
//! mean, `J = 0`, ≈ 1 in standardized units):
//! `mse(J) − min ≤ auto_rel_tol · (mse_0 − min)`, `min = min_J' mse(J')`.
//! Above the true latent dimension extra components mostly model noise; the curve flattens
//! and this picks the knee, as the paper's "largest J before the error stops falling". (A rule
//! relative to the minimum alone, `mse ≤ 1.01 · min`, fails on low-noise data: there the tiny
//! residual keeps shrinking by several percent per extra component.)

use super::data::PairedSource;
use super::direct::{DirectParams, fit_direct_from_moments};
use super::error::{AlignError, Result, Side};
use super::model::residual_mse_from_moments;
use super::pca::PcaParams;
use crate::linalg::Moments;

/// Which rows are held out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Holdout {
    /// The last fraction `p ∈ (0, 1)` of the rows (one evaluation).
    LastFraction(f64),
    /// `k ≥ 2` contiguous folds of (nearly) equal size (k evaluations).
    KFold(usize),
}

/// Hyperparameters of the sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepParams {
    /// Largest `J`; `None` = the smallest training rank over both sides and all evaluations.
    pub j_max: Option<usize>,
    pub holdout: Holdout,
    pub ridge: f64,
    /// Tolerance of the `auto` rule (module docs).
    pub auto_rel_tol: f64,
    pub pca: PcaParams,
}

impl Default for SweepParams {
    fn default() -> Self {
        Self {
            j_max: None,
            holdout: Holdout::LastFraction(0.2),
            ridge: 0.0,
            auto_rel_tol: 0.01,
            pca: PcaParams::default(),
        }
    }
}

/// One point of the sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepPoint {
    pub j: usize,
    /// Held-out MSE in target standardized units.
    pub mse: f64,
}

/// Result of a sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepResult {
    pub points: Vec<SweepPoint>,
    /// `J` chosen by the `auto` rule.
    pub auto_j: usize,
    /// Held-out MSE of `J = 0` (predicting the training target mean).
    pub baseline_mse: f64,
    pub n_rows: u64,
}

/// Smallest `J` with `mse − min ≤ rel_tol · (baseline − min)` (module docs). `None` if empty.
pub fn auto_j(points: &[SweepPoint], baseline: f64, rel_tol: f64) -> Option<usize> {
    let min = points.iter().map(|p| p.mse).fold(f64::INFINITY, f64::min);
    let span = (baseline - min).max(0.0);
    points
        .iter()
        .find(|p| p.mse - min <= rel_tol * span)
        .map(|p| p.j)
}

/// Runs the sweep (one counting pass if the source gives no row hint, plus one data pass).
pub fn sweep_direct(data: &dyn PairedSource, params: &SweepParams) -> Result<SweepResult> {
    let (ds, dt) = data.cols();
    let n = match data.rows_hint() {
        Some(n) => n,
        None => {
            let mut n = 0u64;
            data.for_each_pair_chunk(&mut |a, _| {
                n += (a.len() / ds.max(1)) as u64;
                Ok(())
            })?;
            n
        }
    };
    if n < 8 {
        return Err(AlignError::TooFewRows {
            side: Side::Source,
            needed: 8,
            got: n,
        });
    }
    // Block boundaries and evaluations (train blocks, test block).
    let (bounds, evals): (Vec<u64>, Vec<(Vec<usize>, usize)>) = match params.holdout {
        Holdout::LastFraction(p) => {
            if !(p > 0.0 && p < 1.0) {
                return Err(AlignError::InvalidParameter {
                    name: "holdout",
                    reason: format!("fraction must be in (0, 1), got {p}"),
                });
            }
            let h = ((p * n as f64).ceil() as u64).clamp(1, n - 2);
            (vec![0, n - h, n], vec![(vec![0], 1)])
        }
        Holdout::KFold(k) => {
            if k < 2 || k as u64 > n / 4 {
                return Err(AlignError::InvalidParameter {
                    name: "holdout",
                    reason: format!("k must be in 2..={}, got {k}", n / 4),
                });
            }
            let b = (0..=k as u64).map(|f| f * n / k as u64).collect();
            let e = (0..k)
                .map(|f| ((0..k).filter(|g| *g != f).collect(), f))
                .collect();
            (b, e)
        }
    };
    let nblocks = bounds.len() - 1;
    let mut blocks: Vec<Moments> = (0..nblocks).map(|_| Moments::new(ds + dt)).collect();
    let mut row0 = 0u64;
    data.for_each_pair_chunk(&mut |a, b| {
        let m = (a.len() / ds.max(1)) as u64;
        let mut r = 0u64;
        while r < m {
            let g = row0 + r;
            let blk = bounds
                .partition_point(|x| *x <= g)
                .saturating_sub(1)
                .min(nblocks - 1);
            let end = (bounds[blk + 1] - row0).min(m).max(r + 1);
            let (ra, rb) = (r as usize, end as usize);
            blocks[blk]
                .push_pair_chunk(&a[ra * ds..rb * ds], ds, &b[ra * dt..rb * dt])
                .map_err(|e| AlignError::from_chunk(Side::Source, e))?;
            r = end;
        }
        row0 += m;
        Ok(())
    })?;
    let trains: Vec<Moments> = evals
        .iter()
        .map(|(tr, _)| {
            let mut acc = Moments::new(ds + dt);
            for &i in tr {
                acc.merge(&blocks[i]);
            }
            acc
        })
        .collect();
    let mut rank_cap = usize::MAX;
    for t in &trains {
        let m = fit_direct_from_moments(
            t,
            ds,
            &DirectParams {
                j: 1,
                ridge: params.ridge,
                pca: params.pca,
            },
        )?;
        rank_cap = rank_cap.min(m.source.rank).min(m.target.rank);
    }
    let j_max = match params.j_max {
        None => rank_cap,
        Some(jm) if jm > rank_cap => {
            return Err(AlignError::LatentDimAboveRank {
                side: Side::Source,
                j: jm,
                rank: rank_cap,
            });
        }
        Some(jm) => jm,
    };
    let mut points = Vec::with_capacity(j_max);
    let (mut num0, mut den0) = (0.0, 0.0);
    for j in 1..=j_max {
        let (mut num, mut den) = (0.0, 0.0);
        for ((_, test), train) in evals.iter().zip(&trains) {
            let p = DirectParams {
                j,
                ridge: params.ridge,
                pca: params.pca,
            };
            let model = fit_direct_from_moments(train, ds, &p)?;
            let m = model.forward_matrix();
            let w = blocks[*test].count() as f64;
            num += w * residual_mse_from_moments(&blocks[*test], &model, &m);
            den += w;
            if j == 1 {
                let zero = faer::Mat::<f64>::zeros(m.nrows(), m.ncols());
                num0 += w * residual_mse_from_moments(&blocks[*test], &model, &zero);
                den0 += w;
            }
        }
        points.push(SweepPoint { j, mse: num / den });
    }
    let baseline_mse = num0 / den0;
    let auto_j =
        auto_j(&points, baseline_mse, params.auto_rel_tol).ok_or(AlignError::LatentDimZero)?;
    Ok(SweepResult {
        points,
        auto_j,
        baseline_mse,
        n_rows: n,
    })
}
