//! Alignment with direct correspondence (paired rows).
//!
//! # Math
//!
//! One streaming pass accumulates the joint moments of `x = (d_s, d_t)` (the single
//! [`Moments`] routine over the conceptual column concatenation). Both PCAs come from the
//! diagonal blocks. The latent covariances follow from the standardized joint covariance:
//!
//! ```text
//! Σ_ss = V_sᵀ C_{zs,zs} V_s (= Λ_s,J),   Σ_tt = V_tᵀ C_{zt,zt} V_t,   Σ_ts = V_tᵀ C_{zt,zs} V_s.
//! ```
//!
//! `A = argmin E‖t − A s‖² + λ‖A‖²_F = Σ_ts (Σ_ss + λI)⁻¹`, computed by solving
//! `(Σ_ss + λI) Aᵀ = Σ_st` with Cholesky (LU fallback): never an explicit inverse. The inverse
//! map is the reverse regression `B = Σ_st (Σ_tt + λI)⁻¹` (see
//! [`InverseKind::ReverseRegression`]). `train_mse` is exact from the same moments
//! ([`residual_mse_from_moments`]). The latent means are 0 by construction, so no intercept.

use faer::Mat;

use super::data::PairedSource;
use super::error::{AlignError, Result, Side};
use super::model::{AlignmentModel, InverseKind, Method, residual_mse_from_moments};
use super::pca::{PcaModel, PcaParams, standardization, standardized_block};
use crate::linalg::{Matrix, Moments, SolveError, condition_number, spd_solve};

/// Hyperparameters of the direct fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DirectParams {
    /// Latent dimension `J` (`1 ≤ J ≤ min(rank_s, rank_t)`).
    pub j: usize,
    /// Ridge `λ ≥ 0` in latent (standardized-variance) units.
    pub ridge: f64,
    pub pca: PcaParams,
}

impl DirectParams {
    pub fn new(j: usize) -> Self {
        Self {
            j,
            ridge: 0.0,
            pca: PcaParams::default(),
        }
    }
}

/// One streaming pass of joint moments over paired chunks.
pub fn joint_moments(data: &dyn PairedSource) -> Result<Moments> {
    let (ds, dt) = data.cols();
    let mut m = Moments::new(ds + dt);
    data.for_each_pair_chunk(&mut |a, b| {
        m.push_pair_chunk(a, ds, b)
            .map_err(|e| AlignError::from_chunk(Side::Source, e))
    })?;
    Ok(m)
}

/// Fits a direct-correspondence alignment with one pass over the pairs.
pub fn fit_direct(data: &dyn PairedSource, params: &DirectParams) -> Result<AlignmentModel> {
    let (ds, dt) = data.cols();
    check_j_against_columns(params.j, ds, dt, "latent_dim")?;
    if let Some(n) = data.rows_hint() {
        check_rows(n, params.j)?;
    }
    let joint = joint_moments(data)?;
    fit_direct_from_moments(&joint, data.cols().0, params)
}

/// `1 ≤ j ≤ min(ds, dt)`, checked before `j` sizes anything (rows needed, bases): the rank
/// is at most the column count, so a larger `j` can never be met, and the message must be about
/// `j`, not about the rows a huge `j` would need. `field` names the caller's parameter.
pub(crate) fn check_j_against_columns(
    j: usize,
    ds: usize,
    dt: usize,
    field: &'static str,
) -> Result<()> {
    if j == 0 {
        return Err(AlignError::LatentDimZero { field });
    }
    for (side, cols) in [(Side::Source, ds), (Side::Target, dt)] {
        if j > cols {
            return Err(AlignError::LatentDimAboveColumns {
                field,
                side,
                j,
                cols,
            });
        }
    }
    Ok(())
}

fn check_rows(n: u64, j: usize) -> Result<()> {
    let needed = (j as u64 + 1).max(2);
    if n < needed {
        return Err(AlignError::TooFewRows {
            side: Side::Source,
            needed,
            got: n,
        });
    }
    Ok(())
}

/// Fits from joint moments of `(source ++ target)` rows, `ds` source columns.
pub fn fit_direct_from_moments(
    joint: &Moments,
    ds: usize,
    params: &DirectParams,
) -> Result<AlignmentModel> {
    let j = params.j;
    let d = joint.dim();
    if ds == 0 || ds >= d {
        return Err(AlignError::BadChunk {
            side: Side::Source,
            reason: format!("{ds} source columns out of {d} joint columns"),
        });
    }
    check_j_against_columns(j, ds, d - ds, "latent_dim")?;
    if !(params.ridge.is_finite() && params.ridge >= 0.0) {
        return Err(AlignError::InvalidParameter {
            name: "ridge",
            reason: format!("must be finite and >= 0, got {}", params.ridge),
        });
    }
    check_rows(joint.count(), j)?;
    let source = PcaModel::from_moments(&joint.sub(0..ds), &params.pca, Side::Source)?;
    let target = PcaModel::from_moments(&joint.sub(ds..d), &params.pca, Side::Target)?;
    for (side, p) in [(Side::Source, &source), (Side::Target, &target)] {
        if j > p.rank {
            return Err(AlignError::LatentDimAboveRank {
                field: "latent_dim",
                side,
                j,
                rank: p.rank,
            });
        }
    }
    let LatentCovariances {
        ss: sig_ss,
        tt: sig_tt,
        ts: sig_ts,
    } = latent_covariances(joint, ds, &source, &target, j, &params.pca);
    let sig_st = sig_ts.transpose().to_owned();

    let (a_t, extra_s) = solve_regularized(&sig_ss, &sig_st, params.ridge)?;
    let (b_t, extra_t) = solve_regularized(&sig_tt, &sig_ts, params.ridge)?;
    let eigen_floor = extra_s.max(extra_t);
    let reg = params.ridge + eigen_floor;
    let lam_s: Vec<f64> = source.eigenvalues[..j].iter().map(|l| l + reg).collect();
    let lam_t: Vec<f64> = target.eigenvalues[..j].iter().map(|l| l + reg).collect();

    let mut model = AlignmentModel {
        method: Method::Direct,
        j,
        explained_variance_source: source.explained_variance(j),
        explained_variance_target: target.explained_variance(j),
        source,
        target,
        a: Matrix::from_faer(a_t.transpose()),
        a_inverse: Matrix::from_faer(b_t.transpose()),
        inverse_kind: InverseKind::ReverseRegression,
        ridge: params.ridge,
        eigen_floor,
        floored: 0,
        sign_policy: None,
        signs: Vec::new(),
        source_skewness: Vec::new(),
        target_skewness: Vec::new(),
        pairs: Vec::new(),
        sign_search: None,
        condition_source: condition_number(&lam_s),
        condition_target: condition_number(&lam_t),
        train_mse: None,
        local: None,
    };
    let m = model.forward_matrix();
    model.train_mse = Some(residual_mse_from_moments(joint, &model, &m));
    Ok(model)
}

/// The `J × J` latent covariances of paired rows (population, ddof = 0).
pub(crate) struct LatentCovariances {
    /// `Σ_ss = V_sᵀ C_{zs,zs} V_s`.
    pub ss: Mat<f64>,
    /// `Σ_tt = V_tᵀ C_{zt,zt} V_t`.
    pub tt: Mat<f64>,
    /// `Σ_ts = V_tᵀ C_{zt,zs} V_s`.
    pub ts: Mat<f64>,
}

/// Latent covariances of the first `j` components from joint moments (`ds` source columns).
pub(crate) fn latent_covariances(
    joint: &Moments,
    ds: usize,
    source: &PcaModel,
    target: &PcaModel,
    j: usize,
    pca: &PcaParams,
) -> LatentCovariances {
    let d = joint.dim();
    let (_, scale, constant) = standardization(joint, pca);
    let c_ss = standardized_block(joint, 0..ds, 0..ds, &scale, &constant);
    let c_tt = standardized_block(joint, ds..d, ds..d, &scale, &constant);
    let c_ts = standardized_block(joint, ds..d, 0..ds, &scale, &constant);
    let (vs, vt) = (source.basis(j), target.basis(j));
    LatentCovariances {
        ss: vs.transpose() * &c_ss * &vs,
        tt: vt.transpose() * &c_tt * &vt,
        ts: vt.transpose() * &c_ts * &vs,
    }
}

/// Solves `(S + λI) X = B`; if that is numerically singular, retries with an extra ridge of
/// `1e-12 · tr(S)/J` growing tenfold, and returns the extra amount used (reported as the floor).
fn solve_regularized(s: &Mat<f64>, b: &Mat<f64>, ridge: f64) -> Result<(Mat<f64>, f64)> {
    let n = s.nrows();
    let trace: f64 = (0..n)
        .map(|i| s[(i, i)])
        .sum::<f64>()
        .max(f64::MIN_POSITIVE);
    let mut extra = 0.0;
    for _ in 0..12 {
        match spd_solve(s, b, ridge + extra) {
            Ok(x) => return Ok((x, extra)),
            Err(SolveError::Shape) => {
                return Err(AlignError::Numerical {
                    reason: "shape mismatch in latent solve".into(),
                });
            }
            Err(SolveError::Singular) => {
                extra = if extra == 0.0 {
                    1e-12 * trace / n as f64
                } else {
                    extra * 10.0
                };
            }
        }
    }
    Err(AlignError::Numerical {
        reason: "latent covariance singular even after regularization".into(),
    })
}
