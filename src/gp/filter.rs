//! The residual filter of transferred rows (DESIGN §3; Makondo & Rosman 2019 found a tight
//! cut best): rows transferred from another robot that a model of the target's **own** rows
//! finds implausible are dropped before training.
//!
//! The reference model is an exact GP of the own rows alone, in their own standardization:
//! its hyperparameters are fitted by [`fit_hyperparameters_with`] with the given settings on
//! the own rows (a seeded subsample of at most `max_rows` of them), and it is conditioned on
//! that same subsample (all the own rows when there are at most `max_rows`). A candidate row
//! (x, y) is **dropped** when any output j has
//!
//! |y_j − m_j(x)| > k · sqrt(v(x) + σ_n²)   (standardized units of the reference model),
//!
//! with m, v the reference's predictive mean and latent variance and σ_n² its noise: a
//! residual beyond k predictive standard deviations of a new observation. The test is the same
//! in raw units (both sides scale by the output's σ_y), so it is made on the raw prediction.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::gp::error::GpError;
use crate::gp::exact::{ExactGpParams, MAX_EXACT_ROWS};
use crate::gp::hyper::{HyperFitSettings, fit_hyperparameters_with, subsample_rows};
use crate::gp::kernel::{Dataset, PredictOptions, SeArdParams};
use crate::gp::{ExactGp, Regressor};
use crate::work::Work;

/// Candidate rows predicted per block (bounds the cross-kernel matrix to block × own rows).
const BLOCK_ROWS: usize = 1024;

/// Settings of [`residual_filter`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResidualFilter {
    /// k > 0: the cut in predictive standard deviations.
    pub k: f64,
    /// The reference model's hyperparameter fit (its `max_rows` also bounds the rows the
    /// reference is conditioned on).
    pub fit: HyperFitSettings,
}

/// What [`residual_filter`] found.
#[derive(Debug, Clone)]
pub struct FilterOutcome {
    /// One flag per candidate row: kept (true) or dropped.
    pub keep: Vec<bool>,
    /// The reference model's hyperparameters (in the own rows' standardization).
    pub reference: SeArdParams,
    /// Own rows the reference is conditioned on.
    pub reference_rows: usize,
}

impl FilterOutcome {
    /// Candidate rows kept.
    pub fn kept(&self) -> usize {
        self.keep.iter().filter(|k| **k).count()
    }
}

/// Filters `candidates` by their residual against a GP of `own` (see the module docs).
/// `work` is told of the reference's fit and stops it when cancelled.
pub fn residual_filter(
    settings: &ResidualFilter,
    own: &Dataset<'_>,
    candidates: &Dataset<'_>,
    work: &Work,
) -> Result<FilterOutcome, GpError> {
    if !(settings.k.is_finite() && settings.k > 0.0) {
        return Err(GpError::InvalidParameter {
            name: "k",
            reason: format!("must be finite and > 0, got {}", settings.k),
        });
    }
    if candidates.n_in != own.n_in || candidates.n_out != own.n_out {
        return Err(GpError::DimensionMismatch {
            what: "candidate columns",
            expected: own.n_in + own.n_out,
            got: candidates.n_in + candidates.n_out,
        });
    }
    if own.rows == 0 {
        return Err(GpError::EmptyData);
    }
    let fit = fit_hyperparameters_with(&settings.fit, own, &work.part(0.0, 0.9))?;
    // The same seeded subsample as the fit's (its generator's first draws).
    let budget = settings.fit.max_rows.min(MAX_EXACT_ROWS);
    let mut rng = ChaCha8Rng::seed_from_u64(settings.fit.seed);
    let rows = subsample_rows(&vec![0; own.rows], 1, budget, &mut rng);
    let (d, m) = (own.n_in, own.n_out);
    let mut xs = Vec::with_capacity(rows.len() * d);
    let mut ys = Vec::with_capacity(rows.len() * m);
    for &r in &rows {
        xs.extend_from_slice(&own.x[r * d..(r + 1) * d]);
        ys.extend_from_slice(&own.y[r * m..(r + 1) * m]);
    }
    let reference = ExactGpParams {
        max_rows: rows.len(),
        ..ExactGpParams::new(fit.params.clone())
    }
    .fit(&Dataset::new(&xs, d, &ys, m)?)?;
    let keep = judge(&reference, settings.k, candidates, work)?;
    work.report(1.0, "residual filter done");
    Ok(FilterOutcome {
        keep,
        reference: fit.params,
        reference_rows: rows.len(),
    })
}

/// Whether each candidate row lies within k predictive standard deviations of `reference` in
/// every output.
fn judge(
    reference: &ExactGp,
    k: f64,
    candidates: &Dataset<'_>,
    work: &Work,
) -> Result<Vec<bool>, GpError> {
    let (d, m) = (candidates.n_in, candidates.n_out);
    let opts = PredictOptions {
        jacobian: false,
        include_noise: true,
    };
    let mut keep = Vec::with_capacity(candidates.rows);
    for (x, y) in candidates
        .x
        .chunks(BLOCK_ROWS * d)
        .zip(candidates.y.chunks(BLOCK_ROWS * m))
    {
        if work.is_cancelled() {
            return Err(GpError::Cancelled);
        }
        let p = reference.predict(x, opts)?;
        for ((yr, mr), vr) in y
            .chunks_exact(m)
            .zip(p.mean.chunks_exact(m))
            .zip(p.variance.chunks_exact(m))
        {
            let inside = yr
                .iter()
                .zip(mr)
                .zip(vr)
                .all(|((y, mu), v)| (y - mu).abs() <= k * v.sqrt());
            keep.push(inside);
        }
    }
    Ok(keep)
}
