//! The fitted alignment model (plain data) and the streaming transfer.
//!
//! # Math
//!
//! With `M = V_{t,J} A V_{s,J}ᵀ` (`D_t × D_s`), a source row is transferred as
//! `d̂_t = μ_t + σ_t ∘ (M z_s)`, `z_s = (d_s − μ_s) / σ_s`. The inverse map uses
//! `M⁻ = V_{s,J} A⁻ V_{t,J}ᵀ` with the model's `a_inverse` (see [`InverseKind`]).
//! [`Transformer`] precomputes `M` and `M⁻` with the standardizations folded in, and works chunk
//! by chunk in one pass ([`crate::linalg::CentredMap`]: one GEMM per cache-sized block, both
//! cores): an input chunk of `m` rows gives an output chunk of `m` rows; nothing of size `N × J`
//! is ever held.

use faer::Mat;

use super::data::RowSource;
use super::error::{AlignError, Result, Side};
use super::lpa::{Blend, LocalMaps};
use super::pca::{PcaModel, check_chunk_shape};
use super::sign_search::SignSearch;
use crate::linalg::{CentredMap, Matrix, Moments};

/// How `A` was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// Paired rows: `A = Σ_ts (Σ_ss + λI)⁻¹` (least squares in latent space).
    Direct,
    /// Unpaired: `A = diag(sign_i sqrt(λ_t,i / λ_s,i))` (minimum-KL Gaussian match).
    Rough,
    /// Paired rows: the direct least squares subject to bounds on the transferred training
    /// rows (see [`super::constrained`]).
    Bounded,
    /// Paired rows: the direct least squares with an L1 penalty on `A`.
    Sparse,
    /// Unpaired: the `A` closest to the rough solution whose transferred source rows respect
    /// the bounds.
    RoughBounded,
    /// Paired rows: local direct fits blended by a Gaussian mixture (Local Procrustes
    /// Analysis, see [`super::lpa`]); the model's own `A` is the global direct fit's.
    Lpa,
}

impl Method {
    /// The lower-case name used in the API, the CLI and stored parameters.
    pub fn name(self) -> &'static str {
        match self {
            Method::Direct => "direct",
            Method::Rough => "rough",
            Method::Bounded => "bounded",
            Method::Sparse => "sparse",
            Method::RoughBounded => "rough-bounded",
            Method::Lpa => "lpa",
        }
    }

    /// Whether the method solves a constrained program (bounded, sparse, rough-bounded).
    pub fn is_constrained(self) -> bool {
        matches!(
            self,
            Method::Bounded | Method::Sparse | Method::RoughBounded
        )
    }

    /// Whether the method fits unpaired data with a sign policy (rough and rough-bounded).
    pub fn is_rough(self) -> bool {
        matches!(self, Method::Rough | Method::RoughBounded)
    }
}

/// How rough alignment chooses the free sign of each latent dimension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SignPolicy {
    /// `sign_i = sign(skew_s,i · skew_t,i)`; invariant to eigenvector sign flips.
    Skewness,
    /// `sign_i = sign(Σ_k s_ki t_ki)` over a few known pairs.
    Pairs,
    /// All `+1` after the deterministic eigenvector sign convention.
    Positive,
    /// The best of the `2^J` patterns by a criterion on the data (energy distance, or
    /// consistency with a model of the target's rows), see [`super::sign_search`].
    Search,
}

impl SignPolicy {
    /// The lower-case name used in the API, the CLI and stored parameters.
    pub fn name(self) -> &'static str {
        match self {
            SignPolicy::Skewness => "skewness",
            SignPolicy::Pairs => "pairs",
            SignPolicy::Positive => "positive",
            SignPolicy::Search => "search",
        }
    }

    /// The policy of an unpaired fit that names none: `pairs` when pairs are given (they
    /// decide the signs directly), else `search`.
    pub fn default_for(has_pairs: bool) -> Self {
        if has_pairs {
            SignPolicy::Pairs
        } else {
            SignPolicy::Search
        }
    }
}

/// How the target → source map `a_inverse` was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InverseKind {
    /// Direct: the reverse regression `B = Σ_st (Σ_tt + λI)⁻¹`, fitted from the same moments.
    /// It is the least-squares map target → source, *not* `A⁻¹` (the two differ when the
    /// relation is noisy).
    ReverseRegression,
    /// Rough: `A⁻¹ = diag(sign_i sqrt(λ_s,i / λ_t,i))`, the exact inverse of the diagonal map.
    DiagonalInverse,
}

/// A fitted alignment (plain data; every field is meant to be stored and served).
#[derive(Debug, Clone, PartialEq)]
pub struct AlignmentModel {
    pub method: Method,
    /// Latent dimension `J`.
    pub j: usize,
    /// Source PCA (μ, σ, V, eigenvalues, explained variance, rank, row count).
    pub source: PcaModel,
    /// Target PCA.
    pub target: PcaModel,
    /// `J × J` map source latent → target latent.
    pub a: Matrix,
    /// `J × J` map target latent → source latent.
    pub a_inverse: Matrix,
    pub inverse_kind: InverseKind,
    /// Ridge `λ` added to the latent covariance before solving (direct; 0 for rough).
    pub ridge: f64,
    /// Absolute floor applied to latent variances (rough: `eigen_floor_rel · λ_1` of the
    /// source; direct: extra regularization added only if the solve failed, else 0).
    pub eigen_floor: f64,
    /// Number of latent variances that were raised to the floor (rough).
    pub floored: usize,
    /// Rough only.
    pub sign_policy: Option<SignPolicy>,
    /// Chosen signs (rough; empty for direct).
    pub signs: Vec<f64>,
    /// Latent skewness of the source and target (rough with `Skewness`; else empty).
    pub source_skewness: Vec<f64>,
    pub target_skewness: Vec<f64>,
    /// Pairs `(source row, target row)` used by `SignPolicy::Pairs` (else empty).
    pub pairs: Vec<(u64, u64)>,
    /// The report of the sign search (rough with `SignPolicy::Search`; else `None`).
    pub sign_search: Option<SignSearch>,
    /// Condition number of the (regularized) source / target latent covariance, `λ_1/λ_J`.
    pub condition_source: f64,
    pub condition_target: f64,
    /// Fraction of standardized variance kept by `J` latents, per side.
    pub explained_variance_source: f64,
    pub explained_variance_target: f64,
    /// MSE of the transferred training rows in target standardized units (mean over rows and
    /// target columns of `(z_t − M z_s)²`). Direct: over all training pairs, exact from the
    /// moments. Rough with `Pairs`: over the given pairs only. Otherwise `None` (no pairing).
    pub train_mse: Option<f64>,
    /// LPA only: the mixtures and local fits that replace the global map in transfer.
    pub local: Option<Box<LocalMaps>>,
}

impl AlignmentModel {
    /// Rebuilds a model from stored parts, checking consistency.
    pub fn from_parts(parts: AlignmentModel) -> Result<Self> {
        parts.validate()?;
        Ok(parts)
    }

    /// Checks shapes, finiteness and `J ≤ rank` on both sides.
    pub fn validate(&self) -> Result<()> {
        self.source.validate(Side::Source)?;
        self.target.validate(Side::Target)?;
        let j = self.j;
        if j == 0 {
            return Err(AlignError::LatentDimZero {
                field: "latent_dim",
            });
        }
        for (side, p) in [(Side::Source, &self.source), (Side::Target, &self.target)] {
            if j > p.rank {
                return Err(AlignError::LatentDimAboveRank {
                    field: "latent_dim",
                    side,
                    j,
                    rank: p.rank,
                });
            }
        }
        for (name, m) in [("a", &self.a), ("a_inverse", &self.a_inverse)] {
            if m.rows != j || m.cols != j || m.data.len() != j * j || !m.is_finite() {
                return Err(AlignError::InvalidModel {
                    reason: format!("{name} must be a finite {j}×{j} matrix"),
                });
            }
        }
        if self.method.is_rough() && self.signs.len() != j {
            return Err(AlignError::InvalidModel {
                reason: format!("rough alignment needs {j} signs, got {}", self.signs.len()),
            });
        }
        if !(self.ridge.is_finite() && self.ridge >= 0.0) {
            return Err(AlignError::InvalidModel {
                reason: "ridge must be finite and non-negative".into(),
            });
        }
        match (&self.local, self.method) {
            (Some(local), Method::Lpa) => local.validate(self)?,
            (None, Method::Lpa) => {
                return Err(AlignError::InvalidModel {
                    reason: "an lpa alignment needs its local maps".into(),
                });
            }
            (Some(_), _) => {
                return Err(AlignError::InvalidModel {
                    reason: "only an lpa alignment has local maps".into(),
                });
            }
            (None, _) => {}
        }
        Ok(())
    }

    /// `M = V_t A V_sᵀ` (`D_t × D_s`).
    pub fn forward_matrix(&self) -> Mat<f64> {
        self.target.basis(self.j) * self.a.to_faer() * self.source.basis(self.j).transpose()
    }

    /// `M⁻ = V_s A⁻ V_tᵀ` (`D_s × D_t`).
    pub fn inverse_matrix(&self) -> Mat<f64> {
        self.source.basis(self.j) * self.a_inverse.to_faer() * self.target.basis(self.j).transpose()
    }

    /// A chunk transformer with the data-space maps precomputed. For LPA the maps are the
    /// blends of the local fits (forward: the mixture in the source latents; inverse: the local
    /// reverse regressions blended in the target latents). A model [`Self::validate`] accepts
    /// always has blends; one whose mixtures cannot be prepared transfers nothing and every
    /// call returns the reason.
    pub fn transformer(&self) -> Transformer<'_> {
        if self.local.is_none() {
            return self.linear_transformer();
        }
        let blend = |inverse: bool| match Blend::new(self, inverse) {
            Ok(b) => RowMap::Blend(Box::new(b)),
            Err(error) => RowMap::Unusable {
                cols_in: if inverse {
                    self.target.dim()
                } else {
                    self.source.dim()
                },
                error,
            },
        };
        Transformer {
            model: self,
            forward: blend(false),
            inverse: blend(true),
        }
    }

    /// The transformer of the global linear map `M = V_t A V_sᵀ` alone (for LPA: the global
    /// direct fit, without the local maps).
    pub fn linear_transformer(&self) -> Transformer<'_> {
        Transformer {
            model: self,
            forward: RowMap::Linear(data_space_map(
                &self.source,
                &self.forward_matrix(),
                &self.target,
            )),
            inverse: RowMap::Linear(data_space_map(
                &self.target,
                &self.inverse_matrix(),
                &self.source,
            )),
        }
    }
}

/// `d_out = μ_out + σ_out ∘ (M (d_in − μ_in) / σ_in)` as the row map `(x − μ_in) W + μ_out`,
/// `W = diag(1/σ_in) Mᵀ diag(σ_out)`.
fn data_space_map(from: &PcaModel, m: &Mat<f64>, to: &PcaModel) -> CentredMap {
    let w = Mat::from_fn(from.dim(), to.dim(), |i, k| {
        m[(k, i)] / from.scale[i] * to.scale[k]
    });
    CentredMap::new(from.mean.clone(), w, to.mean.clone())
}

/// A row map: one affine map, the blend of an LPA's local maps, or why there is none.
#[derive(Debug)]
enum RowMap {
    Linear(CentredMap),
    Blend(Box<Blend>),
    Unusable { cols_in: usize, error: AlignError },
}

impl RowMap {
    fn cols_in(&self) -> usize {
        match self {
            RowMap::Linear(m) => m.cols_in(),
            RowMap::Blend(b) => b.cols_in(),
            RowMap::Unusable { cols_in, .. } => *cols_in,
        }
    }

    /// Maps the rows of `x` (of `side`) into `out`.
    fn apply_to(&self, x: &[f64], out: &mut Vec<f64>, side: Side) -> Result<()> {
        match self {
            RowMap::Linear(m) => m.apply_to(x, out),
            RowMap::Blend(b) => b.apply_to(x, out),
            RowMap::Unusable { error, .. } => return Err(error.clone()),
        }
        .map_err(|e| AlignError::from_chunk(side, e))
    }

    fn apply(&self, x: &[f64], side: Side) -> Result<Vec<f64>> {
        let mut out = Vec::new();
        self.apply_to(x, &mut out, side)?;
        Ok(out)
    }
}

/// Chunk-by-chunk transfer with a fitted model.
#[derive(Debug)]
pub struct Transformer<'a> {
    model: &'a AlignmentModel,
    /// Source rows → target rows, standardization folded in (`linalg::rowmap`).
    forward: RowMap,
    /// Target rows → source rows.
    inverse: RowMap,
}

impl Transformer<'_> {
    /// Source rows → transferred target rows (`m × D_s` in, `m × D_t` out, row-major).
    pub fn transfer_chunk(&self, source_chunk: &[f64]) -> Result<Vec<f64>> {
        check_chunk_shape(source_chunk, self.forward.cols_in(), Side::Source)?;
        self.forward.apply(source_chunk, Side::Source)
    }

    /// Target rows → source rows (`m × D_t` in, `m × D_s` out).
    pub fn inverse_chunk(&self, target_chunk: &[f64]) -> Result<Vec<f64>> {
        check_chunk_shape(target_chunk, self.inverse.cols_in(), Side::Target)?;
        self.inverse.apply(target_chunk, Side::Target)
    }

    /// Streams a whole source through [`Self::transfer_chunk`], one output chunk per input chunk.
    pub fn transfer_source(
        &self,
        source: &dyn RowSource,
        sink: &mut dyn FnMut(&[f64]) -> Result<()>,
    ) -> Result<()> {
        self.transfer_source_owned(source, &mut |out| {
            sink(&out)?;
            Ok(out)
        })
    }

    /// Streams a whole target through [`Self::inverse_chunk`].
    pub fn inverse_target(
        &self,
        target: &dyn RowSource,
        sink: &mut dyn FnMut(&[f64]) -> Result<()>,
    ) -> Result<()> {
        self.inverse_target_owned(target, &mut |out| {
            sink(&out)?;
            Ok(out)
        })
    }

    /// [`Self::transfer_source`] handing each output chunk to `sink` by value, so that a
    /// caller can keep it without a copy (the service sends it as the message bytes). `sink`
    /// returns the vector the next chunk is written into; one of the same length is reused
    /// as it is (no zeroing, no fresh pages), so callers recycle the vectors they are done with.
    pub fn transfer_source_owned(
        &self,
        source: &dyn RowSource,
        sink: &mut dyn FnMut(Vec<f64>) -> Result<Vec<f64>>,
    ) -> Result<()> {
        stream_map(
            &self.forward,
            Side::Source,
            self.model.source.dim(),
            source,
            sink,
        )
    }

    /// [`Self::inverse_target`] handing each output chunk to `sink` by value, as
    /// [`Self::transfer_source_owned`].
    pub fn inverse_target_owned(
        &self,
        target: &dyn RowSource,
        sink: &mut dyn FnMut(Vec<f64>) -> Result<Vec<f64>>,
    ) -> Result<()> {
        stream_map(
            &self.inverse,
            Side::Target,
            self.model.target.dim(),
            target,
            sink,
        )
    }
}

/// Maps every chunk of `input` (whose side is `side`, `dim` columns) with `map` into a vector
/// handed to `sink`, which gives back the vector for the next chunk.
fn stream_map(
    map: &RowMap,
    side: Side,
    dim: usize,
    input: &dyn RowSource,
    sink: &mut dyn FnMut(Vec<f64>) -> Result<Vec<f64>>,
) -> Result<()> {
    if input.cols() != dim {
        return Err(AlignError::ColumnMismatch {
            side,
            expected: dim,
            got: input.cols(),
        });
    }
    let mut out = Vec::new();
    input.for_each_chunk(&mut |c| {
        check_chunk_shape(c, map.cols_in(), side)?;
        map.apply_to(c, &mut out, side)?;
        out = sink(std::mem::take(&mut out))?;
        Ok(())
    })
}

/// Mean squared residual in target standardized units, from joint moments of paired rows.
///
/// With `x = (d_s, d_t)` of mean `m` and population covariance `C`, standardized with the
/// model's `μ, σ` (which need not be those of these rows: held-out evaluation), the residual is
/// `e = W D⁻¹ (x − μ)`, `W = [−M | I]`, and
/// `E‖e‖² = ‖W D⁻¹ (m − μ)‖² + tr(W D⁻¹ C D⁻¹ Wᵀ)`; returned divided by `D_t`, clamped at 0.
pub fn residual_mse_from_moments(joint: &Moments, model: &AlignmentModel, m: &Mat<f64>) -> f64 {
    let (ds, dt) = (model.source.dim(), model.target.dim());
    let dim = ds + dt;
    let mu: Vec<f64> = model
        .source
        .mean
        .iter()
        .chain(&model.target.mean)
        .copied()
        .collect();
    let sg: Vec<f64> = model
        .source
        .scale
        .iter()
        .chain(&model.target.scale)
        .copied()
        .collect();
    let w = Mat::from_fn(dt, dim, |i, j| {
        if j < ds {
            -m[(i, j)]
        } else if j - ds == i {
            1.0
        } else {
            0.0
        }
    });
    let jm = joint.mean();
    let shift = Mat::from_fn(dim, 1, |i, _| (jm[i] - mu[i]) / sg[i]);
    let c = joint.covariance();
    let cz = Mat::from_fn(dim, dim, |i, j| c[(i, j)] / (sg[i] * sg[j]));
    let ws = &w * &shift;
    let wc = &w * &cz;
    let mut total = 0.0;
    for i in 0..dt {
        total += ws[(i, 0)] * ws[(i, 0)];
        for j in 0..dim {
            total += wc[(i, j)] * w[(i, j)];
        }
    }
    (total / dt as f64).max(0.0)
}
