//! Rough alignment (no pairs): match the two latent Gaussians.
//!
//! # Math
//!
//! Minimizing `KL(N(0, A Λ_s Aᵀ) ‖ N(0, Λ_t))` over `A` gives `Λ_t = A Λ_s Aᵀ`; with PCA
//! latents (the `U`s of the paper are identities) and dimensions matched in order of variance,
//! `A = diag(a_i)`, `a_i = sign_i · sqrt(λ_t,i / λ_s,i)`. The inverse is
//! `A⁻¹ = diag(sign_i · sqrt(λ_s,i / λ_t,i))`.
//!
//! Latent variances are floored at `eigen_floor_rel · λ_1` of their own side before use
//! (`floored` counts raised values), so nothing is divided by 0; the condition numbers
//! `λ_1/λ_J` of both sides are reported.
//!
//! The sign of each `a_i` is invisible to the KL objective. Policies:
//! * `Skewness`: `sign_i = sign(skew_s,i · skew_t,i)` (+1 if the product is 0), skewness of the
//!   latent coordinates from one more streaming pass per side. Flipping eigenvector `v_s,i`
//!   flips `s_i`, hence `skew_s,i`, `sign_i` and `a_i`, so `V_t A V_sᵀ` and the transferred data
//!   are unchanged: the result does not depend on the eigensolver's sign conventions.
//! * `Pairs`: `sign_i = sign(Σ_k s_ki t_ki)` over given `(source row, target row)` pairs (+1 if
//!   0), rows picked in one more streaming pass per side.
//! * `Positive`: all +1 after the largest-|loading|-positive eigenvector convention.
//! * `Search` (the default without pairs): the best of the `2^J` patterns by energy distance
//!   between the transferred and the target latents, or by consistency with a GP of the
//!   target's own rows when target outputs are named; one more streaming pass per side for
//!   the subsamples (two for a greedy search, which also starts from the skewness pattern).
//!   See [`super::sign_search`], whose report is stored as `AlignmentModel::sign_search`.

use std::collections::HashMap;

use faer::Mat;

use super::data::RowSource;
use super::error::{AlignError, Result, Side};
use super::model::{AlignmentModel, InverseKind, Method, SignPolicy};
use super::pca::{PcaModel, PcaParams};
use super::sign_search::{SignSearchParams, search_signs};
use crate::linalg::{Matrix, ProjectedSkewness, condition_number};

/// Hyperparameters of rough alignment.
#[derive(Debug, Clone, PartialEq)]
pub struct RoughParams {
    /// Latent dimension `J`.
    pub j: usize,
    pub sign_policy: SignPolicy,
    /// `(source row, target row)` pairs for [`SignPolicy::Pairs`].
    pub pairs: Vec<(u64, u64)>,
    /// Relative floor on latent variances (default `1e-12`).
    pub eigen_floor_rel: f64,
    pub pca: PcaParams,
    /// Settings of [`SignPolicy::Search`].
    pub search: SignSearchParams,
}

impl RoughParams {
    pub fn new(j: usize, sign_policy: SignPolicy) -> Self {
        Self {
            j,
            sign_policy,
            pairs: Vec::new(),
            eigen_floor_rel: 1e-12,
            pca: PcaParams::default(),
            search: SignSearchParams::default(),
        }
    }
}

/// Share of the standardized variance the rough `auto` rule keeps on both sides.
pub const ROUGH_AUTO_VARIANCE: f64 = 0.99;

/// The `auto` latent dimension of a rough alignment. Without pairs there is no held-out
/// transfer error to sweep, so the rule works on what both PCAs know: the **smallest
/// `J ≤ min(rank_s, rank_t)` whose first `J` components explain at least `share` of the
/// standardized variance on both sides** (`share` = [`ROUGH_AUTO_VARIANCE`] = 99 % by default);
/// `min(rank_s, rank_t)` (at least 1) if no smaller `J` does. Components beyond it carry under
/// 1 % of either data set's variance, mostly noise, whose variances rough alignment would
/// otherwise match dimension by dimension.
pub fn rough_auto_j(ps: &PcaModel, pt: &PcaModel, share: f64) -> usize {
    let max = ps.rank.min(pt.rank).max(1);
    (1..=max)
        .find(|&j| ps.explained_variance(j) >= share && pt.explained_variance(j) >= share)
        .unwrap_or(max)
}

/// Fits PCA on both sides (one pass each), then the signs (one more pass each for `Skewness`,
/// `Pairs` and `Search`; two for a greedy `Search`).
pub fn fit_rough(
    source: &dyn RowSource,
    target: &dyn RowSource,
    params: &RoughParams,
) -> Result<AlignmentModel> {
    let ps = PcaModel::fit(source, &params.pca, Side::Source)?;
    let pt = PcaModel::fit(target, &params.pca, Side::Target)?;
    fit_rough_with_pcas(ps, pt, source, target, params)
}

/// Rough alignment from already fitted PCAs (the data are read again only for the signs).
pub fn fit_rough_with_pcas(
    ps: PcaModel,
    pt: PcaModel,
    source: &dyn RowSource,
    target: &dyn RowSource,
    params: &RoughParams,
) -> Result<AlignmentModel> {
    let j = params.j;
    if j == 0 {
        return Err(AlignError::LatentDimZero {
            field: "latent_dim",
        });
    }
    if !(params.eigen_floor_rel.is_finite() && params.eigen_floor_rel >= 0.0) {
        return Err(AlignError::InvalidParameter {
            name: "eigen_floor_rel",
            reason: "must be finite and >= 0".into(),
        });
    }
    for (side, p, src) in [(Side::Source, &ps, source), (Side::Target, &pt, target)] {
        if src.cols() != p.dim() {
            return Err(AlignError::ColumnMismatch {
                side,
                expected: p.dim(),
                got: src.cols(),
            });
        }
        if j > p.rank {
            return Err(AlignError::LatentDimAboveRank {
                field: "latent_dim",
                side,
                j,
                rank: p.rank,
            });
        }
    }
    let floor_s = params.eigen_floor_rel * ps.eigenvalues[0];
    let floor_t = params.eigen_floor_rel * pt.eigenvalues[0];
    let mut floored = 0;
    let mut lam = |v: f64, f: f64| {
        if v < f {
            floored += 1;
            f
        } else {
            v
        }
    };
    let lam_s: Vec<f64> = ps.eigenvalues[..j]
        .iter()
        .map(|v| lam(*v, floor_s))
        .collect();
    let lam_t: Vec<f64> = pt.eigenvalues[..j]
        .iter()
        .map(|v| lam(*v, floor_t))
        .collect();

    let (mut source_skewness, mut target_skewness, mut pairs) =
        (Vec::new(), Vec::new(), Vec::new());
    let mut pair_latents = None;
    let mut sign_search = None;
    if params.sign_policy != SignPolicy::Search && !params.search.target_outputs.is_empty() {
        return Err(AlignError::InvalidParameter {
            name: "target_outputs",
            reason: format!(
                "target outputs choose the signs of the search sign policy, not of {}",
                params.sign_policy.name()
            ),
        });
    }
    let signs: Vec<f64> = match params.sign_policy {
        SignPolicy::Positive => vec![1.0; j],
        SignPolicy::Search => {
            let magnitudes: Vec<f64> = (0..j).map(|i| (lam_t[i] / lam_s[i]).sqrt()).collect();
            let (signs, report) =
                search_signs(&ps, &pt, source, target, &magnitudes, &params.search)?;
            sign_search = Some(report);
            signs
        }
        SignPolicy::Skewness => {
            source_skewness = latent_skewness(&ps, source, j, Side::Source)?;
            target_skewness = latent_skewness(&pt, target, j, Side::Target)?;
            (0..j)
                .map(|i| sign_of(source_skewness[i] * target_skewness[i]))
                .collect()
        }
        SignPolicy::Pairs => {
            if params.pairs.is_empty() {
                return Err(AlignError::InvalidParameter {
                    name: "pairs",
                    reason: "the pairs sign policy needs at least one pair".into(),
                });
            }
            pairs = params.pairs.clone();
            let src_idx: Vec<u64> = pairs.iter().map(|p| p.0).collect();
            let tgt_idx: Vec<u64> = pairs.iter().map(|p| p.1).collect();
            let zs = pick_standardized(&ps, source, &src_idx, Side::Source)?;
            let zt = pick_standardized(&pt, target, &tgt_idx, Side::Target)?;
            let s = &zs * ps.basis(j);
            let t = &zt * pt.basis(j);
            let signs = (0..j)
                .map(|i| sign_of((0..s.nrows()).map(|k| s[(k, i)] * t[(k, i)]).sum()))
                .collect();
            pair_latents = Some((zs, zt));
            signs
        }
    };
    let a = Mat::from_fn(j, j, |r, c| {
        if r == c {
            signs[r] * (lam_t[r] / lam_s[r]).sqrt()
        } else {
            0.0
        }
    });
    let a_inv = Mat::from_fn(j, j, |r, c| {
        if r == c {
            signs[r] * (lam_s[r] / lam_t[r]).sqrt()
        } else {
            0.0
        }
    });
    let mut model = AlignmentModel {
        method: Method::Rough,
        j,
        explained_variance_source: ps.explained_variance(j),
        explained_variance_target: pt.explained_variance(j),
        source: ps,
        target: pt,
        a: Matrix::from_faer(a.as_ref()),
        a_inverse: Matrix::from_faer(a_inv.as_ref()),
        inverse_kind: InverseKind::DiagonalInverse,
        ridge: 0.0,
        eigen_floor: floor_s,
        floored,
        sign_policy: Some(params.sign_policy),
        signs,
        source_skewness,
        target_skewness,
        pairs,
        sign_search,
        condition_source: condition_number(&lam_s),
        condition_target: condition_number(&lam_t),
        train_mse: None,
        local: None,
    };
    if let Some((zs, zt)) = pair_latents {
        let m = model.forward_matrix();
        let pred = zs * m.transpose();
        let (k, dt) = (zt.nrows(), zt.ncols());
        let mut sse = 0.0;
        for r in 0..k {
            for c in 0..dt {
                let e = zt[(r, c)] - pred[(r, c)];
                sse += e * e;
            }
        }
        model.train_mse = Some(sse / (k * dt) as f64);
    }
    Ok(model)
}

fn sign_of(x: f64) -> f64 {
    if x < 0.0 { -1.0 } else { 1.0 }
}

/// Skewness of the first `j` latent coordinates, one streaming pass.
pub fn latent_skewness(
    p: &PcaModel,
    data: &dyn RowSource,
    j: usize,
    side: Side,
) -> Result<Vec<f64>> {
    let mut acc = ProjectedSkewness::new(&p.mean, &p.scale, p.basis(j));
    data.for_each_chunk(&mut |c| {
        acc.push_chunk(c)
            .map_err(|e| AlignError::from_chunk(side, e))
    })?;
    Ok(acc.skewness())
}

/// Standardized rows at the given global indices (in the order given), one streaming pass.
fn pick_standardized(
    p: &PcaModel,
    data: &dyn RowSource,
    idx: &[u64],
    side: Side,
) -> Result<Mat<f64>> {
    let d = p.dim();
    let mut want: HashMap<u64, Vec<usize>> = HashMap::new();
    for (k, i) in idx.iter().enumerate() {
        want.entry(*i).or_default().push(k);
    }
    let mut out = Mat::<f64>::zeros(idx.len(), d);
    let mut found = vec![false; idx.len()];
    let mut row0 = 0u64;
    data.for_each_chunk(&mut |c| {
        let m = c.len() / d;
        for r in 0..m {
            if let Some(ks) = want.get(&(row0 + r as u64)) {
                for &k in ks {
                    for col in 0..d {
                        out[(k, col)] = (c[r * d + col] - p.mean[col]) / p.scale[col];
                    }
                    found[k] = true;
                }
            }
        }
        row0 += m as u64;
        Ok(())
    })?;
    if let Some(k) = found.iter().position(|f| !f) {
        return Err(AlignError::PairIndexOutOfRange {
            side,
            index: idx[k],
            rows: row0,
        });
    }
    Ok(out)
}
