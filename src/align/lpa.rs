//! Local Procrustes Analysis (Makondo et al., Humanoids 2015): local linear alignments blended
//! by a Gaussian mixture, for paired rows whose relation is not one linear map.
//!
//! # Fit
//!
//! 1. **The global direct fit** with the requested `J` (one pass of joint moments,
//!    [`super::direct`]). Its source PCA defines the *clustering space*: the global source
//!    latents `c = V_{s,J}ᵀ (d_s − μ_s) / σ_s`. Its target PCA defines the inverse's clustering
//!    space the same way. The same pass keeps a seeded uniform subsample of at most
//!    [`MAX_MIXTURE_ROWS`] source rows (Algorithm R, ChaCha8 stream 3).
//! 2. **A Gaussian mixture** of `K` full-covariance components on the subsample's latents, by
//!    EM. Initialisation: seeded k-means++ and Lloyd iterations until no row changes cluster
//!    (at most 100), then the partition's weights, means and covariances. EM runs until the
//!    mean log-likelihood per row gains less than [`EM_TOLERANCE`] (at most [`EM_MAX_ITER`]
//!    iterations). Every covariance gets [`REG_COVAR`]` · I` (scikit-learn's `reg_covar`).
//! 3. **The partition.** One more pass gives every row to its most responsible component and
//!    accumulates each cluster's joint moments (and its rows' target latents). A cluster with
//!    fewer than `min_cluster_rows` rows is an error naming the sizes.
//! 4. **Local maps.** Each cluster gets a direct fit from its own moments: its own PCA per
//!    side with `J_k = min(J, rank_s,k, rank_t,k)`, and least squares between the latent spaces.
//!    A cluster smaller than [`SMALL_CLUSTER_ROWS_PER_DIM`]` · J_k` rows (and not holding every
//!    row) is fitted with ridge `max(λ, `[`SMALL_CLUSTER_RIDGE`]`)`.
//! 5. **Transfer** of a source row `x`: `d̂_t = Σ_k r_k(x) f_k(x)` with `r_k` the mixture's
//!    responsibilities at `c(x)` and `f_k` the cluster's affine map. Responsibilities below
//!    [`RESPONSIBILITY_CUTOFF`] are dropped (the change is below that share of the output).
//!    Each `f_k` is low rank (`J_k`: the local source latents, then the local regression and
//!    target PCA), so a block of rows takes three fused row maps (one GEMM each, in
//!    `Blend`): `x` to the global latents and all `K` local source latents; the global
//!    latents to all `K` components' whitened coordinates; the responsibility-weighted local
//!    latents to the blended output.
//!
//! **The inverse** (target → source) is *not* the inverse of the forward map: it is the local
//! maps fitted the other way, each cluster's reverse regression `B_k = Σ_st (Σ_tt + λI)⁻¹`,
//! blended by a second mixture made from the same partition in the target's global latent
//! space (weight `n_k / N`, the cluster's latent mean and covariance plus [`REG_COVAR`]` · I`;
//! no EM). With `K = 1` both directions are exactly the direct fit's.
//!
//! # Errors reported
//!
//! * `train_mse`: mean over rows and target columns of the squared transfer error in the global
//!   target's standardized units, over every training row (one more pass).
//! * held-out: the same fit on the first `1 − p` of the rows (contiguous, time order kept)
//!   scored on the last `p`, in that fit's global target units; with it, the held-out error of
//!   that fit's global direct map on the same rows, so the two can be compared.
//!
//! # `K = auto`
//!
//! Every `K` in `1..=K_max` is fitted on the training block and scored on the held-out block;
//! the choice is the **smallest `K` whose held-out MSE is within [`AUTO_K_TOLERANCE`] (5 %) of
//! the lowest**. `K = 1` is the direct fit, so LPA is only chosen where it beats the linear map
//! on rows it did not see. `K` whose clusters cannot meet `min_cluster_rows` on the training
//! block are skipped and listed.

use faer::Mat;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::data::{PairChunkFn, PairedSource, Reservoir, count_pairs};
use super::direct::{DirectParams, fit_direct_from_moments};
use super::error::{AlignError, Result, Side};
use super::model::{AlignmentModel, Method};
use super::pca::{PcaModel, PcaParams, check_chunk};
use crate::linalg::kernels::{gram_lower_add, gram_stride};
use crate::linalg::{CentredMap, Matrix, Moments};
use crate::work::Work;

/// Most rows the mixture is fitted on (a seeded uniform subsample of the source rows).
pub const MAX_MIXTURE_ROWS: usize = 5_000;
/// Added to the diagonal of every mixture covariance (latent units; as scikit-learn).
pub const REG_COVAR: f64 = 1e-6;
/// EM stops when the mean log-likelihood per row changes by less than this (scikit-learn's
/// default `tol`).
pub const EM_TOLERANCE: f64 = 1e-3;
/// Most EM iterations (scikit-learn's default `max_iter`).
pub const EM_MAX_ITER: usize = 100;
/// Most Lloyd iterations of the k-means initialisation.
pub const KMEANS_MAX_ITER: usize = 100;
/// A cluster with fewer than this many rows per latent dimension is "small" (step 4).
pub const SMALL_CLUSTER_ROWS_PER_DIM: usize = 20;
/// The least ridge of a small cluster's local fit.
pub const SMALL_CLUSTER_RIDGE: f64 = 1e-2;
/// Responsibilities below this are dropped in the blend.
pub const RESPONSIBILITY_CUTOFF: f64 = 1e-12;
/// The `auto` rule's tolerance: the smallest `K` within this share of the best held-out MSE.
pub const AUTO_K_TOLERANCE: f64 = 0.05;
/// The largest `K` tried by `auto`.
pub const AUTO_MAX_CLUSTERS: usize = 8;
/// The largest `K` accepted.
pub const MAX_CLUSTERS: usize = 64;
/// Default held-out share of the rows.
pub const DEFAULT_HOLDOUT: f64 = 0.2;

/// How many clusters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clusters {
    Fixed(usize),
    /// The held-out choice over `1..=max` (module docs).
    Auto {
        max: usize,
    },
}

/// Settings of an LPA fit.
#[derive(Debug, Clone, PartialEq)]
pub struct LpaParams {
    pub clusters: Clusters,
    /// Latent dimension `J` of the global fit, of the clustering space and (at most) of each
    /// local fit.
    pub j: usize,
    /// Ridge `λ ≥ 0` of every local fit (and of the global one).
    pub ridge: f64,
    /// The fewest rows a cluster may have (≥ `J + 1`, the least a local fit needs).
    pub min_cluster_rows: usize,
    /// Seed of the subsample and of k-means++.
    pub seed: u64,
    /// Held-out share `p ∈ (0, 0.5]` of the rows (the last ones); `None`: no held-out error
    /// (only allowed with a fixed `K`).
    pub holdout: Option<f64>,
    pub pca: PcaParams,
}

impl LpaParams {
    /// `K` clusters at latent dimension `j`, defaults elsewhere.
    pub fn new(clusters: Clusters, j: usize) -> Self {
        LpaParams {
            clusters,
            j,
            ridge: 0.0,
            min_cluster_rows: default_min_cluster_rows(j),
            seed: 0,
            holdout: Some(DEFAULT_HOLDOUT),
            pca: PcaParams::default(),
        }
    }
}

/// The LPA settings of a request, before `J` is known.
#[derive(Debug, Clone, PartialEq)]
pub struct LpaOptions {
    pub clusters: Clusters,
    /// `None`: [`default_min_cluster_rows`] of the resolved `J`.
    pub min_cluster_rows: Option<usize>,
    pub seed: u64,
    pub holdout: Option<f64>,
}

impl Default for LpaOptions {
    fn default() -> Self {
        LpaOptions {
            clusters: Clusters::Auto {
                max: AUTO_MAX_CLUSTERS,
            },
            min_cluster_rows: None,
            seed: 0,
            holdout: Some(DEFAULT_HOLDOUT),
        }
    }
}

impl LpaOptions {
    /// The parameters at latent dimension `j`.
    pub fn params(&self, j: usize, ridge: f64, pca: PcaParams) -> LpaParams {
        LpaParams {
            clusters: self.clusters,
            j,
            ridge,
            min_cluster_rows: self
                .min_cluster_rows
                .unwrap_or_else(|| default_min_cluster_rows(j)),
            seed: self.seed,
            holdout: self.holdout,
            pca,
        }
    }
}

/// The default fewest rows per cluster: `max(20, 5 (J + 1))`.
pub fn default_min_cluster_rows(j: usize) -> usize {
    (5 * (j + 1)).max(20)
}

/// A Gaussian mixture in a latent space of `C` dimensions.
#[derive(Debug, Clone, PartialEq)]
pub struct Mixture {
    /// `K` weights summing to 1.
    pub weights: Vec<f64>,
    /// `K × C`, row `k` is component `k`'s mean.
    pub means: Matrix,
    /// `K` matrices `C × C` (regularization included).
    pub covariances: Vec<Matrix>,
}

impl Mixture {
    pub fn components(&self) -> usize {
        self.weights.len()
    }

    pub fn dim(&self) -> usize {
        self.means.cols
    }

    fn validate(&self, what: &str) -> Result<()> {
        let (k, c) = (self.components(), self.dim());
        let bad = |reason: String| AlignError::InvalidModel {
            reason: format!("{what}: {reason}"),
        };
        if k == 0 || self.means.rows != k || self.means.data.len() != k * c {
            return Err(bad(format!("means must be {k}×{c}")));
        }
        if self.covariances.len() != k
            || self
                .covariances
                .iter()
                .any(|m| m.rows != c || m.cols != c || m.data.len() != c * c || !m.is_finite())
        {
            return Err(bad(format!("needs {k} finite {c}×{c} covariances")));
        }
        if self.weights.iter().any(|w| !(w.is_finite() && *w > 0.0)) || !self.means.is_finite() {
            return Err(bad("weights must be positive and means finite".into()));
        }
        PreparedMixture::new(self)
            .map(|_| ())
            .map_err(|_| bad("a covariance is not positive definite".into()))
    }
}

/// A mixture with each covariance's Cholesky factor inverted, ready to score rows.
#[derive(Debug, Clone)]
struct PreparedMixture {
    /// All components side by side: `y_k = c U_k − μ_k U_k` with `U_k = L_k⁻ᵀ`
    /// (`Σ_k = L_k L_kᵀ`), columns `k C..(k + 1) C`; `|y_k|²` is the Mahalanobis distance.
    whiten: CentredMap,
    /// `ln w_k − ½ ln det Σ_k` (the `2π` term is common and dropped).
    log_norm: Vec<f64>,
}

impl PreparedMixture {
    fn new(m: &Mixture) -> Result<Self> {
        let (c, k) = (m.dim(), m.components());
        let mut w = Mat::<f64>::zeros(c, k * c);
        let mut bias = vec![0.0; k * c];
        let mut log_norm = Vec::with_capacity(k);
        for (kk, cov) in m.covariances.iter().enumerate() {
            let (l_inv, log_det) =
                inverse_cholesky(&cov.to_faer()).ok_or_else(|| AlignError::Numerical {
                    reason: format!("mixture covariance {kk} is not positive definite"),
                })?;
            for col in 0..c {
                // U_k[i, col] = L_k⁻¹[col, i].
                let mut b = 0.0;
                for i in 0..c {
                    let u = l_inv[(col, i)];
                    w[(i, kk * c + col)] = u;
                    b -= m.means.get(kk, i) * u;
                }
                bias[kk * c + col] = b;
            }
            log_norm.push(m.weights[kk].ln() - 0.5 * log_det);
        }
        Ok(PreparedMixture {
            whiten: CentredMap::new(vec![0.0; c], w, bias),
            log_norm,
        })
    }

    fn components(&self) -> usize {
        self.log_norm.len()
    }

    /// `ln(w_k N(c; μ_k, Σ_k)) + (C/2) ln 2π` for each row of `latent` (`m × C`), into `out`
    /// (`m × K`); `y` is scratch.
    fn log_weighted_into(&self, latent: &[f64], m: usize, y: &mut Vec<f64>, out: &mut Vec<f64>) {
        let k = self.components();
        let c = self.whiten.cols_in();
        // Inputs were checked finite by the caller's projection.
        self.whiten.apply_to(latent, y).expect("finite latents");
        out.clear();
        out.reserve(m * k);
        for row in y.chunks_exact(k * c) {
            for (yk, ln) in row.chunks_exact(c).zip(&self.log_norm) {
                let d2: f64 = yk.iter().map(|v| v * v).sum();
                out.push(ln - 0.5 * d2);
            }
        }
    }

    /// Normalized responsibilities (`m × K`) and the sum of the rows' log-likelihoods (up to
    /// the common constant).
    fn responsibilities(&self, latent: &[f64], m: usize) -> (Vec<f64>, f64) {
        let k = self.components();
        let mut r = Vec::new();
        self.log_weighted_into(latent, m, &mut Vec::new(), &mut r);
        let mut total = 0.0;
        for row in r.chunks_exact_mut(k) {
            let max = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let mut s = 0.0;
            for v in row.iter_mut() {
                *v = (*v - max).exp();
                s += *v;
            }
            for v in row.iter_mut() {
                *v /= s;
            }
            total += max + s.ln();
        }
        (r, total)
    }
}

/// `L⁻¹` and `ln det Σ` of a symmetric positive-definite `Σ = L Lᵀ` (faer's Cholesky and a
/// triangular solve against `I`); `None` unless positive definite.
fn inverse_cholesky(sigma: &Mat<f64>) -> Option<(Mat<f64>, f64)> {
    let llt = sigma.llt(faer::Side::Lower).ok()?;
    let l = llt.L();
    let n = l.nrows();
    let log_det = (0..n).map(|i| 2.0 * l[(i, i)].ln()).sum::<f64>();
    if !log_det.is_finite() {
        return None;
    }
    let mut inv = Mat::<f64>::identity(n, n);
    faer::linalg::triangular_solve::solve_lower_triangular_in_place(
        l,
        inv.as_mut(),
        faer::Par::Seq,
    );
    Some((inv, log_det))
}

/// What an LPA fit did (stored with the model and served).
#[derive(Debug, Clone, PartialEq)]
pub struct LpaReport {
    /// Whether `K` came from the `auto` rule (`K` is the number of local fits, each with its
    /// own `j` and `ridge`; the blend's training MSE is the model's `train_mse`).
    pub clusters_auto: bool,
    pub min_cluster_rows: usize,
    pub seed: u64,
    /// Rows per cluster (the partition of step 3).
    pub cluster_rows: Vec<u64>,
    /// Rows the mixture was fitted on, EM iterations, whether EM met its tolerance, and the
    /// final mean log-likelihood per row (latent units, `2π` term included).
    pub mixture_rows: usize,
    pub em_iterations: usize,
    pub em_converged: bool,
    pub mean_log_likelihood: f64,
    /// Held-out share, rows, the LPA's held-out MSE and the global direct map's on the same
    /// rows; `None` when not evaluated (see `holdout_note`).
    pub holdout_fraction: Option<f64>,
    pub holdout_rows: u64,
    pub holdout_mse: Option<f64>,
    pub holdout_direct_mse: Option<f64>,
    /// Why there is no held-out error, when there is none.
    pub holdout_note: String,
    /// `auto` only: every `K` tried with its held-out MSE (`None`: skipped, see `reason`).
    pub candidates: Vec<ClusterCandidate>,
}

/// One `K` of the `auto` choice.
#[derive(Debug, Clone, PartialEq)]
pub struct ClusterCandidate {
    pub clusters: usize,
    pub holdout_mse: Option<f64>,
    /// Why the candidate was skipped (empty when scored).
    pub reason: String,
}

/// The name and sentence of the `auto` rule, for replies.
pub const AUTO_RULE_NAME: &str = "smallest-k-within-5pct";

/// One sentence stating the `auto` rule with its numbers.
pub fn auto_rule_description() -> String {
    format!(
        "smallest K in 1..=K_max whose held-out MSE (last contiguous rows) is within {} % of \
         the lowest; K = 1 is the direct fit",
        AUTO_K_TOLERANCE * 100.0
    )
}

/// The local part of an LPA alignment: mixtures, local fits and the report.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalMaps {
    /// Forward mixture in the global source latent space (EM).
    pub mixture: Mixture,
    /// Inverse mixture in the global target latent space (the partition's Gaussians).
    pub inverse_mixture: Mixture,
    /// One direct fit per cluster.
    pub locals: Vec<AlignmentModel>,
    pub report: LpaReport,
}

impl LocalMaps {
    /// Consistency with the global model `global` (shapes, finiteness, positive definiteness).
    pub fn validate(&self, global: &AlignmentModel) -> Result<()> {
        let k = self.locals.len();
        let j = global.j;
        self.mixture.validate("lpa mixture")?;
        self.inverse_mixture.validate("lpa inverse mixture")?;
        if self.mixture.components() != k || self.inverse_mixture.components() != k {
            return Err(AlignError::InvalidModel {
                reason: format!("lpa needs {k} mixture components per side"),
            });
        }
        if self.mixture.dim() != j || self.inverse_mixture.dim() != j {
            return Err(AlignError::InvalidModel {
                reason: format!("lpa mixtures must live in the {j}-dimensional latent spaces"),
            });
        }
        for l in &self.locals {
            l.validate()?;
            if l.local.is_some()
                || l.source.dim() != global.source.dim()
                || l.target.dim() != global.target.dim()
            {
                return Err(AlignError::InvalidModel {
                    reason: "lpa local fits must be linear with the global columns".into(),
                });
            }
        }
        Ok(())
    }
}

/// Fits an LPA alignment (module docs). The returned model has `method = Lpa`, the global
/// direct fit's PCAs and maps, `train_mse` of the blend, and `local` set.
pub fn fit_lpa(data: &dyn PairedSource, params: &LpaParams, work: &Work) -> Result<AlignmentModel> {
    validate_params(params)?;
    let n = count_pairs(data)?;
    let (k, auto, candidates, holdout) = match params.clusters {
        Clusters::Fixed(k) => {
            let holdout = match params.holdout {
                Some(p) => held_out(data, n, p, k, params, &work.part(0.0, 0.4)),
                None => Ok(HeldOut::none("not requested")),
            }?;
            (k, false, Vec::new(), holdout)
        }
        Clusters::Auto { max } => {
            let p = params.holdout.ok_or_else(|| AlignError::InvalidParameter {
                name: "lpa.holdout_fraction",
                reason: "K = auto needs a held-out share".into(),
            })?;
            let (k, candidates, holdout) = choose_k(data, n, p, max, params, &work.part(0.0, 0.7))?;
            (k, true, candidates, holdout)
        }
    };
    if work.is_cancelled() {
        return Err(AlignError::Cancelled);
    }
    let from = if auto {
        0.7
    } else if params.holdout.is_some() {
        0.4
    } else {
        0.0
    };
    let mut model = fit_once(data, k, params, &work.part(from, 1.0))?;
    let local = model.local.as_mut().expect("fit_once sets the local maps");
    let r = &mut local.report;
    r.clusters_auto = auto;
    r.candidates = candidates;
    r.holdout_fraction = holdout.fraction;
    r.holdout_rows = holdout.rows;
    r.holdout_mse = holdout.lpa;
    r.holdout_direct_mse = holdout.direct;
    r.holdout_note = holdout.note;
    Ok(model)
}

fn validate_params(p: &LpaParams) -> Result<()> {
    let k_ok = match p.clusters {
        Clusters::Fixed(k) => (1..=MAX_CLUSTERS).contains(&k),
        Clusters::Auto { max } => (1..=MAX_CLUSTERS).contains(&max),
    };
    if !k_ok {
        return Err(AlignError::InvalidParameter {
            name: "lpa.clusters",
            reason: format!("must be in 1..={MAX_CLUSTERS} (or auto)"),
        });
    }
    if p.j == 0 {
        return Err(AlignError::LatentDimZero {
            field: "latent_dim",
        });
    }
    if p.min_cluster_rows < p.j + 1 {
        return Err(AlignError::InvalidParameter {
            name: "lpa.min_cluster_rows",
            reason: format!(
                "must be at least J + 1 = {} (a local fit needs that many rows), got {}",
                p.j + 1,
                p.min_cluster_rows
            ),
        });
    }
    if !(p.ridge.is_finite() && p.ridge >= 0.0) {
        return Err(AlignError::InvalidParameter {
            name: "ridge",
            reason: format!("must be finite and >= 0, got {}", p.ridge),
        });
    }
    if let Some(h) = p.holdout
        && !(h > 0.0 && h <= 0.5)
    {
        return Err(AlignError::InvalidParameter {
            name: "lpa.holdout_fraction",
            reason: format!("must be in (0, 0.5], got {h}"),
        });
    }
    Ok(())
}

/// Held-out errors of one split.
struct HeldOut {
    fraction: Option<f64>,
    rows: u64,
    lpa: Option<f64>,
    direct: Option<f64>,
    note: String,
}

impl HeldOut {
    fn none(note: &str) -> Self {
        HeldOut {
            fraction: None,
            rows: 0,
            lpa: None,
            direct: None,
            note: note.into(),
        }
    }
}

/// The training rows `0..split` and held-out rows `split..n` of a share `p`.
fn split_point(n: u64, p: f64) -> u64 {
    let held = ((n as f64) * p).round().max(1.0) as u64;
    n.saturating_sub(held)
}

/// Fits `K` on the training block and scores the held-out block; a fit that cannot be made
/// on the training block (too few rows for `K` clusters) gives a note, not an error.
fn held_out(
    data: &dyn PairedSource,
    n: u64,
    p: f64,
    k: usize,
    params: &LpaParams,
    work: &Work,
) -> Result<HeldOut> {
    let split = split_point(n, p);
    let train = RowRange::new(data, 0, split);
    let test = RowRange::new(data, split, n);
    Ok(match score_split(&train, &test, k, params, work)? {
        Ok((lpa, direct)) => HeldOut {
            fraction: Some(p),
            rows: n - split,
            lpa: Some(lpa),
            direct: Some(direct),
            note: String::new(),
        },
        Err(reason) => HeldOut::none(&format!("no held-out error: {reason}")),
    })
}

/// The held-out MSE of LPA with `K` clusters and of its global direct map, both fitted on
/// `train` and scored on `test`; `Err(reason)` when `train` cannot give `K` clusters of
/// `params.min_cluster_rows` (or another bad-input failure of that fit). Cancellation and
/// numerical failures are errors.
fn score_split(
    train: &RowRange<'_>,
    test: &RowRange<'_>,
    k: usize,
    params: &LpaParams,
    work: &Work,
) -> Result<std::result::Result<(f64, f64), String>> {
    let rows = train.hi - train.lo;
    if rows < (k * params.min_cluster_rows) as u64 {
        return Ok(Err(format!(
            "{rows} training rows cannot give {k} clusters of {} rows",
            params.min_cluster_rows
        )));
    }
    match fit_once(train, k, params, work) {
        Ok(model) => Ok(Ok((blended_mse(&model, test)?, linear_mse(&model, test)?))),
        Err(e @ (AlignError::Cancelled | AlignError::Numerical { .. })) => Err(e),
        Err(e) => Ok(Err(format!("the fit on the first {rows} rows failed: {e}"))),
    }
}

/// The `auto` choice of `K` (module docs): [`sweep_lpa`] over `1..=max` and
/// [`auto_clusters`].
fn choose_k(
    data: &dyn PairedSource,
    n: u64,
    p: f64,
    max: usize,
    params: &LpaParams,
    work: &Work,
) -> Result<(usize, Vec<ClusterCandidate>, HeldOut)> {
    let points = sweep_lpa(data, params, SweepOver::Clusters { max }, p, true, work)?;
    let candidates = points
        .iter()
        .map(|q| ClusterCandidate {
            clusters: q.clusters,
            holdout_mse: q.mse,
            reason: q.reason.clone(),
        })
        .collect::<Vec<_>>();
    let Some(chosen) = auto_clusters(&points).and_then(|k| points.iter().find(|q| q.clusters == k))
    else {
        return Err(AlignError::InvalidParameter {
            name: "lpa.clusters",
            reason: format!(
                "auto: no K in 1..={max} could be fitted on the first {} rows: {}",
                split_point(n, p),
                candidates
                    .first()
                    .map(|c| c.reason.clone())
                    .unwrap_or_default()
            ),
        });
    };
    Ok((
        chosen.clusters,
        candidates,
        HeldOut {
            fraction: Some(p),
            rows: n - split_point(n, p),
            lpa: chosen.mse,
            direct: chosen.direct_mse,
            note: String::new(),
        },
    ))
}

/// What an LPA sweep varies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SweepOver {
    /// `K = 1..=max` at the latent dimension of the parameters.
    Clusters { max: usize },
    /// `J = 1..=max` at `K` clusters (each `J` with its own default `min_cluster_rows` unless
    /// the parameters' was given explicitly, see `fixed_min_rows`).
    LatentDim { clusters: usize, max: usize },
}

/// One point of an LPA sweep: held-out MSE of the blend and of the global direct map, both
/// fitted on the first rows, or why the point was skipped.
#[derive(Debug, Clone, PartialEq)]
pub struct LpaSweepPoint {
    pub clusters: usize,
    pub j: usize,
    pub mse: Option<f64>,
    pub direct_mse: Option<f64>,
    pub reason: String,
}

/// Held-out sweep of LPA over `K` or over `J` (the same split as the fit's held-out error:
/// the last share `holdout` of the rows). `base` gives ridge, seed and PCA settings;
/// `fixed_min_rows` keeps `base.min_cluster_rows` at every `J` (else each `J` takes
/// [`default_min_cluster_rows`]).
pub fn sweep_lpa(
    data: &dyn PairedSource,
    base: &LpaParams,
    over: SweepOver,
    holdout: f64,
    fixed_min_rows: bool,
    work: &Work,
) -> Result<Vec<LpaSweepPoint>> {
    let mut check = base.clone();
    check.clusters = Clusters::Fixed(1);
    check.holdout = Some(holdout);
    validate_params(&check)?;
    let n = count_pairs(data)?;
    let split = split_point(n, holdout);
    let (train, test) = (RowRange::new(data, 0, split), RowRange::new(data, split, n));
    let grid: Vec<(usize, usize)> = match over {
        SweepOver::Clusters { max } => (1..=max.min(MAX_CLUSTERS)).map(|k| (k, base.j)).collect(),
        SweepOver::LatentDim { clusters, max } => (1..=max).map(|j| (clusters, j)).collect(),
    };
    let mut points = Vec::with_capacity(grid.len());
    for (i, &(k, j)) in grid.iter().enumerate() {
        if work.is_cancelled() {
            return Err(AlignError::Cancelled);
        }
        work.report(
            i as f64 / grid.len() as f64,
            format!("LPA sweep: K = {k}, J = {j}"),
        );
        let mut p = base.clone();
        p.j = j;
        if !fixed_min_rows {
            p.min_cluster_rows = default_min_cluster_rows(j);
        }
        let (mse, direct_mse, reason) = match score_split(&train, &test, k, &p, &Work::none())? {
            Ok((mse, direct)) => (Some(mse), Some(direct), String::new()),
            Err(reason) => (None, None, reason),
        };
        points.push(LpaSweepPoint {
            clusters: k,
            j,
            mse,
            direct_mse,
            reason,
        });
    }
    Ok(points)
}

/// The `auto` rule over scored points: the smallest `K` within [`AUTO_K_TOLERANCE`] of the
/// lowest held-out MSE.
pub fn auto_clusters(points: &[LpaSweepPoint]) -> Option<usize> {
    let best = points
        .iter()
        .filter_map(|p| p.mse)
        .fold(f64::INFINITY, f64::min);
    points
        .iter()
        .find(|p| p.mse.is_some_and(|m| m <= best * (1.0 + AUTO_K_TOLERANCE)))
        .map(|p| p.clusters)
}

/// Steps 1–4 of the module docs with a fixed `K`, plus the training MSE.
fn fit_once(
    data: &dyn PairedSource,
    k: usize,
    params: &LpaParams,
    work: &Work,
) -> Result<AlignmentModel> {
    let (ds, dt) = data.cols();
    let j = params.j;
    // Pass 1: joint moments and the mixture's subsample.
    let mut joint = Moments::new(ds + dt);
    let mut sample = Reservoir::new(MAX_MIXTURE_ROWS, ds, params.seed, 3);
    data.for_each_pair_chunk(&mut |a, b| {
        joint
            .push_pair_chunk(a, ds, b)
            .map_err(|e| AlignError::from_chunk(Side::Source, e))?;
        sample.push(a);
        Ok(())
    })?;
    if work.is_cancelled() {
        return Err(AlignError::Cancelled);
    }
    let direct = DirectParams {
        j,
        ridge: params.ridge,
        pca: params.pca,
    };
    let global = fit_direct_from_moments(&joint, ds, &direct)?;
    let n = joint.count();
    if n < (k * params.min_cluster_rows) as u64 {
        return Err(AlignError::InvalidParameter {
            name: "lpa.min_cluster_rows",
            reason: format!(
                "{n} rows cannot give {k} clusters of at least {} rows",
                params.min_cluster_rows
            ),
        });
    }
    let to_latent_s = latent_map(&global.source, j);
    let to_latent_t = latent_map(&global.target, j);
    work.report(
        0.2,
        format!("LPA: mixture of {k} on {} rows", sample.rows()),
    );
    let latent_sample = to_latent_s
        .apply(&sample.data)
        .map_err(|e| AlignError::from_chunk(Side::Source, e))?;
    let em = fit_mixture(&latent_sample, j, k, params.seed, work)?;
    let prepared = PreparedMixture::new(&em.mixture)?;

    // Pass 2: the partition, per-cluster joint moments and target latents.
    work.report(0.6, "LPA: partition");
    let mut cluster_joint: Vec<Moments> = (0..k).map(|_| Moments::new(ds + dt)).collect();
    let mut cluster_latent_t: Vec<Moments> = (0..k).map(|_| Moments::new(j)).collect();
    // Per cluster: its rows of the chunk (source, target, target latents), in row order.
    let mut gs: Vec<Vec<f64>> = vec![Vec::new(); k];
    let mut gt: Vec<Vec<f64>> = vec![Vec::new(); k];
    let mut gl: Vec<Vec<f64>> = vec![Vec::new(); k];
    let (mut ls, mut lt, mut y, mut logw) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    data.for_each_pair_chunk(&mut |a, b| {
        let m = check_chunk(a, ds, Side::Source)?;
        check_chunk(b, dt, Side::Target)?;
        to_latent_s
            .apply_to(a, &mut ls)
            .map_err(|e| AlignError::from_chunk(Side::Source, e))?;
        to_latent_t
            .apply_to(b, &mut lt)
            .map_err(|e| AlignError::from_chunk(Side::Target, e))?;
        prepared.log_weighted_into(&ls, m, &mut y, &mut logw);
        gs.iter_mut()
            .chain(gt.iter_mut())
            .chain(gl.iter_mut())
            .for_each(Vec::clear);
        for (i, row) in logw.chunks_exact(k).enumerate() {
            let c = argmax(row);
            gs[c].extend_from_slice(&a[i * ds..(i + 1) * ds]);
            gt[c].extend_from_slice(&b[i * dt..(i + 1) * dt]);
            gl[c].extend_from_slice(&lt[i * j..(i + 1) * j]);
        }
        for c in 0..k {
            if gs[c].is_empty() {
                continue;
            }
            cluster_joint[c]
                .push_pair_chunk(&gs[c], ds, &gt[c])
                .map_err(|e| AlignError::from_chunk(Side::Source, e))?;
            cluster_latent_t[c]
                .push_chunk(&gl[c])
                .map_err(|e| AlignError::from_chunk(Side::Target, e))?;
        }
        Ok(())
    })?;
    let cluster_rows: Vec<u64> = cluster_joint.iter().map(|m| m.count()).collect();
    if let Some(small) = cluster_rows
        .iter()
        .position(|&r| r < params.min_cluster_rows as u64)
    {
        return Err(AlignError::InvalidParameter {
            name: "lpa.min_cluster_rows",
            reason: format!(
                "cluster {small} of K = {k} has {} rows, fewer than the minimum {} (cluster \
                 sizes {cluster_rows:?}); use fewer clusters or a lower minimum",
                cluster_rows[small], params.min_cluster_rows
            ),
        });
    }

    // Step 4: local fits.
    let mut locals = Vec::with_capacity(k);
    for (c, cj) in cluster_joint.iter().enumerate() {
        let rank_s = PcaModel::from_moments(&cj.sub(0..ds), &params.pca, Side::Source)?.rank;
        let rank_t = PcaModel::from_moments(&cj.sub(ds..ds + dt), &params.pca, Side::Target)?.rank;
        let jk = j.min(rank_s).min(rank_t).max(1);
        let small = k > 1 && cluster_rows[c] < (SMALL_CLUSTER_ROWS_PER_DIM * jk) as u64;
        let ridge = if small {
            params.ridge.max(SMALL_CLUSTER_RIDGE)
        } else {
            params.ridge
        };
        let local = if k == 1 {
            global.clone()
        } else {
            fit_direct_from_moments(
                cj,
                ds,
                &DirectParams {
                    j: jk,
                    ridge,
                    pca: params.pca,
                },
            )?
        };
        locals.push(local);
    }
    let inverse_mixture = partition_mixture(&cluster_latent_t, n)?;
    let report = LpaReport {
        clusters_auto: false,
        min_cluster_rows: params.min_cluster_rows,
        seed: params.seed,
        cluster_rows,
        mixture_rows: sample.rows(),
        em_iterations: em.iterations,
        em_converged: em.converged,
        mean_log_likelihood: em.mean_log_likelihood,
        holdout_fraction: None,
        holdout_rows: 0,
        holdout_mse: None,
        holdout_direct_mse: None,
        holdout_note: String::new(),
        candidates: Vec::new(),
    };
    let mut model = global;
    model.method = Method::Lpa;
    model.local = Some(Box::new(LocalMaps {
        mixture: em.mixture,
        inverse_mixture,
        locals,
        report,
    }));
    work.report(0.8, "LPA: training error");
    let train = if k == 1 {
        model.train_mse.unwrap_or(0.0)
    } else {
        blended_mse(&model, data)?
    };
    model.train_mse = Some(train);
    Ok(model)
}

fn argmax(row: &[f64]) -> usize {
    let mut best = 0;
    for (i, v) in row.iter().enumerate() {
        if *v > row[best] {
            best = i;
        }
    }
    best
}

/// `c = V_Jᵀ (d − μ) / σ` as a row map.
fn latent_map(p: &PcaModel, j: usize) -> CentredMap {
    let v = p.basis(j);
    let w = Mat::from_fn(p.dim(), j, |i, c| v[(i, c)] / p.scale[i]);
    CentredMap::new(p.mean.clone(), w, vec![0.0; j])
}

/// The partition's Gaussians (weights `n_k / n`, latent mean and covariance + `REG_COVAR · I`).
fn partition_mixture(latent: &[Moments], n: u64) -> Result<Mixture> {
    let k = latent.len();
    let c = latent.first().map_or(0, |m| m.dim());
    let mut means = Matrix::zeros(k, c);
    let mut covariances = Vec::with_capacity(k);
    let mut weights = Vec::with_capacity(k);
    for (kk, m) in latent.iter().enumerate() {
        weights.push(m.count() as f64 / n.max(1) as f64);
        for (i, v) in m.mean().into_iter().enumerate() {
            means.data[kk * c + i] = v;
        }
        let mut cov = m.covariance();
        for i in 0..c {
            cov[(i, i)] += REG_COVAR;
        }
        covariances.push(Matrix::from_faer(cov.as_ref()));
    }
    let mixture = Mixture {
        weights,
        means,
        covariances,
    };
    PreparedMixture::new(&mixture)?;
    Ok(mixture)
}

/// The EM result.
struct EmFit {
    mixture: Mixture,
    iterations: usize,
    converged: bool,
    mean_log_likelihood: f64,
}

/// A `K`-component full-covariance mixture on `x` (`n × c`, row-major) by EM from seeded
/// k-means++ (module docs, step 2).
fn fit_mixture(x: &[f64], c: usize, k: usize, seed: u64, work: &Work) -> Result<EmFit> {
    let n = x.len() / c;
    if n < k.max(2) {
        return Err(AlignError::TooFewRows {
            side: Side::Source,
            needed: k.max(2) as u64,
            got: n as u64,
        });
    }
    let labels = kmeans(x, c, k, seed);
    let mut resp = vec![0.0; n * k];
    for (i, &l) in labels.iter().enumerate() {
        resp[i * k + l] = 1.0;
    }
    let mut mixture = m_step(x, c, k, &resp);
    let ln_2pi = (2.0 * std::f64::consts::PI).ln();
    let mut last = f64::NEG_INFINITY;
    let mut iterations = 0;
    let mut converged = false;
    let mut mean_ll = f64::NEG_INFINITY;
    for it in 0..EM_MAX_ITER {
        if work.is_cancelled() {
            return Err(AlignError::Cancelled);
        }
        let prepared = PreparedMixture::new(&mixture)?;
        let (r, total) = prepared.responsibilities(x, n);
        mean_ll = total / n as f64 - 0.5 * c as f64 * ln_2pi;
        iterations = it + 1;
        if (mean_ll - last).abs() < EM_TOLERANCE {
            converged = true;
            break;
        }
        last = mean_ll;
        mixture = m_step(x, c, k, &r);
    }
    Ok(EmFit {
        mixture,
        iterations,
        converged,
        mean_log_likelihood: mean_ll,
    })
}

/// Weights, means and covariances (+ `REG_COVAR · I`) from responsibilities `r` (`n × k`).
/// Every component's sums run over the rows in order; the covariance is the Gram matrix of
/// `√r_ik (x_i − μ_k)` (centred first, as scikit-learn).
fn m_step(x: &[f64], c: usize, k: usize, r: &[f64]) -> Mixture {
    let n = x.len() / c;
    let mut nk = vec![0.0; k];
    let mut sums = vec![0.0; k * c];
    for (ri, xi) in r.chunks_exact(k).zip(x.chunks_exact(c)) {
        for (kk, (w, acc)) in ri.iter().zip(&mut nk).enumerate() {
            *acc += w;
            for (m, v) in sums[kk * c..(kk + 1) * c].iter_mut().zip(xi) {
                *m += w * v;
            }
        }
    }
    let mut weights = Vec::with_capacity(k);
    let mut means = Matrix::zeros(k, c);
    let mut covariances = Vec::with_capacity(k);
    // `√r_ik (x_i − μ_k)`, row-major at the Gram kernel's padded stride (padding 0), for each
    // component in turn.
    let stride = gram_stride(c);
    let mut centred = vec![0.0; n * stride];
    let mut gram = vec![0.0; stride * stride];
    for kk in 0..k {
        let nk = nk[kk] + 10.0 * f64::EPSILON;
        let mu: Vec<f64> = sums[kk * c..(kk + 1) * c].iter().map(|m| m / nk).collect();
        for (i, (y, xr)) in centred
            .chunks_exact_mut(stride)
            .zip(x.chunks_exact(c))
            .enumerate()
        {
            let s = r[i * k + kk].sqrt();
            for ((yv, xv), m) in y.iter_mut().zip(xr).zip(&mu) {
                *yv = s * (xv - m);
            }
        }
        gram.fill(0.0);
        gram_lower_add(&centred, n, stride, c, &mut gram, &[]);
        let mut cov = Matrix::zeros(c, c);
        for i in 0..c {
            for j in 0..=i {
                let v = gram[i * stride + j] / nk;
                cov.data[i * c + j] = v;
                cov.data[j * c + i] = v;
            }
            cov.data[i * c + i] += REG_COVAR;
        }
        weights.push(nk / n as f64);
        means.data[kk * c..(kk + 1) * c].copy_from_slice(&mu);
        covariances.push(cov);
    }
    let total: f64 = weights.iter().sum();
    weights.iter_mut().for_each(|w| *w /= total);
    Mixture {
        weights,
        means,
        covariances,
    }
}

/// Seeded k-means++ then Lloyd iterations until no row moves (at most [`KMEANS_MAX_ITER`]).
/// An emptied cluster is re-seeded with the row farthest from its centre.
fn kmeans(x: &[f64], c: usize, k: usize, seed: u64) -> Vec<usize> {
    let n = x.len() / c;
    let row = |i: usize| &x[i * c..(i + 1) * c];
    let d2 = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(p, q)| (p - q) * (p - q)).sum::<f64>();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(4);
    let mut centres: Vec<Vec<f64>> = vec![row(rng.random_range(0..n)).to_vec()];
    let mut nearest: Vec<f64> = (0..n).map(|i| d2(row(i), &centres[0])).collect();
    while centres.len() < k {
        let total: f64 = nearest.iter().sum();
        let pick = if total > 0.0 {
            let mut u = rng.random_range(0.0..total);
            let mut pick = n - 1;
            for (i, d) in nearest.iter().enumerate() {
                if u < *d {
                    pick = i;
                    break;
                }
                u -= d;
            }
            pick
        } else {
            rng.random_range(0..n)
        };
        centres.push(row(pick).to_vec());
        let last = centres.last().expect("just pushed");
        for (i, d) in nearest.iter_mut().enumerate() {
            *d = d.min(d2(row(i), last));
        }
    }
    let mut labels = vec![usize::MAX; n];
    for _ in 0..KMEANS_MAX_ITER {
        let mut moved = false;
        for (i, l) in labels.iter_mut().enumerate() {
            let mut best = 0;
            let mut best_d = f64::INFINITY;
            for (kk, ctr) in centres.iter().enumerate() {
                let d = d2(row(i), ctr);
                if d < best_d {
                    best_d = d;
                    best = kk;
                }
            }
            if *l != best {
                *l = best;
                moved = true;
            }
        }
        if !moved {
            break;
        }
        let mut sums = vec![vec![0.0; c]; k];
        let mut counts = vec![0usize; k];
        for (i, &l) in labels.iter().enumerate() {
            counts[l] += 1;
            for (s, v) in sums[l].iter_mut().zip(row(i)) {
                *s += v;
            }
        }
        for kk in 0..k {
            if counts[kk] > 0 {
                centres[kk] = sums[kk].iter().map(|s| s / counts[kk] as f64).collect();
            } else {
                let far = (0..n)
                    .max_by(|&a, &b| {
                        d2(row(a), &centres[labels[a]]).total_cmp(&d2(row(b), &centres[labels[b]]))
                    })
                    .unwrap_or(0);
                centres[kk] = row(far).to_vec();
                labels[far] = kk;
            }
        }
    }
    labels
}

/// Rows per block of [`Blend::apply_to`]: its three intermediate blocks (about 100 values a
/// row each) stay in the L2 cache, and one block is one call of the row-product kernel.
const BLEND_BLOCK_ROWS: usize = 128;

/// The blend of the local maps over one direction, as three fused row maps per block of rows
/// (one GEMM each). Every local map is low rank: `f_k(x) = (x − c_k) P_k Q_k + t_k` with
/// `P_k = diag(1/σ_k) V_k` (`D_in × J_k`, the local source PCA), `Q_k = (V'_k A_k)ᵀ diag(σ'_k)`
/// (`J_k × D_out`, the local regression and the target PCA) and `t_k` the local target mean.
///
/// 1. `(x − μ) [W_lat | P_1 | … | P_K] + [0 | (μ − c_1) P_1 | … ]`: the global latents `c(x)`
///    and every local map's source latents `z_k`, re-centred on the global mean `μ` so that
///    large offsets cancel before the product, as in [`CentredMap`].
/// 2. `c [U_1 | … | U_K] − [m_1 U_1 | … ]` every component's whitened coordinates
///    (`U_k = L_k⁻ᵀ`, `Σ_k = L_k L_kᵀ`), hence the responsibilities `r_k(x)`.
/// 3. `[r_1 z_1 | … | r_K z_K | r_1 … r_K] [Q_1; …; Q_K; t_1; …; t_K] = Σ_k r_k f_k(x)`.
///
/// The same sums as the dense `Σ_k r_k ((x − c_k) W_k + t_k)` with `W_k = P_k Q_k`, in
/// another order (round-off apart), at `D_in (J + Σ J_k) + J · K J + (Σ J_k + K) D_out`
/// multiply-adds a row instead of `K D_in (J + D_out)`.
#[derive(Debug)]
pub(crate) struct Blend {
    project: CentredMap,
    whiten: CentredMap,
    log_norm: Vec<f64>,
    /// Latent dimension `J` of the mixture.
    c: usize,
    /// `J_k` of each local map (its columns of `z` follow the `J` global latents).
    dims: Vec<usize>,
    combine: CentredMap,
    cols_out: usize,
}

impl Blend {
    /// The forward blend of `model` (source → target) or its inverse.
    pub(crate) fn new(model: &AlignmentModel, inverse: bool) -> Result<Self> {
        let local = model
            .local
            .as_ref()
            .ok_or_else(|| AlignError::InvalidModel {
                reason: "not an LPA alignment".into(),
            })?;
        let (side, mixture, out_dim) = if inverse {
            (&model.target, &local.inverse_mixture, model.source.dim())
        } else {
            (&model.source, &local.mixture, model.target.dim())
        };
        let (d, j, k) = (side.dim(), model.j, local.locals.len());
        let prepared = PreparedMixture::new(mixture)?;
        let dims: Vec<usize> = local.locals.iter().map(|l| l.j).collect();
        let total: usize = dims.iter().sum();
        // Stage 1: the global latents, then each local map's source latents.
        let v = side.basis(j);
        let mut w_proj = Mat::<f64>::zeros(d, j + total);
        let mut b_proj = vec![0.0; j + total];
        for r in 0..d {
            for c in 0..j {
                w_proj[(r, c)] = v[(r, c)] / side.scale[r];
            }
        }
        // Stage 3: `[Q_1; …; Q_K; t_1; …; t_K]`.
        let mut w_comb = Mat::<f64>::zeros(total + k, out_dim);
        let mut at = j;
        for (kk, l) in local.locals.iter().enumerate() {
            let (from, to, a) = if inverse {
                (&l.target, &l.source, &l.a_inverse)
            } else {
                (&l.source, &l.target, &l.a)
            };
            let jk = l.j;
            let vf = from.basis(jk);
            for b in 0..jk {
                let mut off = 0.0;
                for r in 0..d {
                    let p = vf[(r, b)] / from.scale[r];
                    w_proj[(r, at + b)] = p;
                    off += (side.mean[r] - from.mean[r]) * p;
                }
                b_proj[at + b] = off;
            }
            // Q_k[b, o] = σ'_o (V'_k A_k)[o, b].
            let va = to.basis(jk) * a.to_faer();
            for b in 0..jk {
                for o in 0..out_dim {
                    w_comb[(at - j + b, o)] = va[(o, b)] * to.scale[o];
                }
            }
            for o in 0..out_dim {
                w_comb[(total + kk, o)] = to.mean[o];
            }
            at += jk;
        }
        Ok(Blend {
            project: CentredMap::new(side.mean.clone(), w_proj, b_proj),
            whiten: prepared.whiten,
            log_norm: prepared.log_norm,
            c: j,
            dims,
            combine: CentredMap::new(vec![0.0; total + k], w_comb, vec![0.0; out_dim]),
            cols_out: out_dim,
        })
    }

    pub(crate) fn cols_in(&self) -> usize {
        self.project.cols_in()
    }

    /// Maps the rows of `x` into `out` (resized to `m × D_out`); a large chunk is split in two
    /// halves at a fixed row, mapped at the same time on the caller and a
    /// [`crate::linalg::pool`] thread (which thread maps a half does not change its result).
    pub(crate) fn apply_to(
        &self,
        x: &[f64],
        out: &mut Vec<f64>,
    ) -> std::result::Result<(), crate::linalg::ChunkError> {
        let din = self.cols_in();
        let dout = self.cols_out;
        let m = x.len() / din.max(1);
        out.resize(m * dout, 0.0);
        out.truncate(m * dout);
        if m >= 2 * BLEND_BLOCK_ROWS && self.project.worth_splitting(m) {
            let half = m / 2;
            let (xa, xb) = x.split_at(half * din);
            let (oa, ob) = out.split_at_mut(half * dout);
            let (ra, rb) =
                crate::linalg::pool::join(|| self.apply_into(xa, oa), || self.apply_into(xb, ob));
            ra.and(rb)
        } else {
            self.apply_into(x, out)
        }
    }

    /// [`Self::apply_to`] on the calling thread, into `out` (`m × D_out`).
    fn apply_into(
        &self,
        x: &[f64],
        out: &mut [f64],
    ) -> std::result::Result<(), crate::linalg::ChunkError> {
        let (din, dout) = (self.cols_in(), self.cols_out);
        let (k, c) = (self.log_norm.len(), self.c);
        let pw = self.project.cols_out();
        let zw = self.combine.cols_in();
        let b = BLEND_BLOCK_ROWS;
        let (mut proj, mut lat) = (vec![0.0; b * pw], vec![0.0; b * c]);
        let (mut white, mut z) = (vec![0.0; b * k * c], vec![0.0; b * zw]);
        let mut r = vec![0.0; k];
        let m = x.len() / din.max(1);
        for start in (0..m).step_by(b) {
            let nb = b.min(m - start);
            let (proj, lat) = (&mut proj[..nb * pw], &mut lat[..nb * c]);
            let (white, z) = (&mut white[..nb * k * c], &mut z[..nb * zw]);
            // Only a non-finite input is an error; it is caught here.
            self.project
                .apply_into(&x[start * din..(start + nb) * din], proj)?;
            for (l, p) in lat.chunks_exact_mut(c).zip(proj.chunks_exact(pw)) {
                l.copy_from_slice(&p[..c]);
            }
            // Finite inputs (an overflow to ±∞ is no error here, as in stage 1): one block
            // of at most BLOCK_ROWS rows is written whole before any check.
            let _ = self.whiten.apply_into(lat, white);
            for ((wrow, prow), zrow) in white
                .chunks_exact(k * c)
                .zip(proj.chunks_exact(pw))
                .zip(z.chunks_exact_mut(zw))
            {
                let mut max = f64::NEG_INFINITY;
                for (kk, rk) in r.iter_mut().enumerate() {
                    let d2: f64 = wrow[kk * c..(kk + 1) * c].iter().map(|v| v * v).sum();
                    *rk = self.log_norm[kk] - 0.5 * d2;
                    max = max.max(*rk);
                }
                let mut s = 0.0;
                if max.is_finite() {
                    for rk in r.iter_mut() {
                        *rk = (*rk - max).exp();
                        s += *rk;
                    }
                } else {
                    // So far from every component that all distances overflow (inputs
                    // ~1e150 standard deviations out): equal weights, never NaN from ∞ − ∞.
                    r.iter_mut().for_each(|rk| *rk = 1.0);
                    s = k as f64;
                }
                let mut at = 0;
                for (kk, (rk, &jk)) in r.iter().zip(&self.dims).enumerate() {
                    let w = rk / s;
                    // A dropped component adds exactly nothing.
                    let w = if w < RESPONSIBILITY_CUTOFF { 0.0 } else { w };
                    for (zv, pv) in zrow[at..at + jk].iter_mut().zip(&prow[c + at..c + at + jk]) {
                        *zv = w * pv;
                    }
                    zrow[zw - k + kk] = w;
                    at += jk;
                }
            }
            let _ = self
                .combine
                .apply_into(z, &mut out[start * dout..(start + nb) * dout]);
        }
        Ok(())
    }
}

/// Mean squared transfer error of the blend over `data`'s pairs, in `model`'s global target
/// standardized units.
fn blended_mse(model: &AlignmentModel, data: &dyn PairedSource) -> Result<f64> {
    let blend = Blend::new(model, false)?;
    squared_error(model, data, &mut |a, out| {
        blend
            .apply_to(a, out)
            .map_err(|e| AlignError::from_chunk(Side::Source, e))
    })
}

/// The same for the global linear map alone.
fn linear_mse(model: &AlignmentModel, data: &dyn PairedSource) -> Result<f64> {
    let t = model.linear_transformer();
    squared_error(model, data, &mut |a, out| {
        *out = t.transfer_chunk(a)?;
        Ok(())
    })
}

/// Writes a chunk's predictions into the vector it is given (the same one for every chunk of
/// [`squared_error`], so its memory is faulted in once).
type PredictFn<'a> = dyn FnMut(&[f64], &mut Vec<f64>) -> Result<()> + 'a;

fn squared_error(
    model: &AlignmentModel,
    data: &dyn PairedSource,
    predict: &mut PredictFn<'_>,
) -> Result<f64> {
    let dt = model.target.dim();
    let scale = &model.target.scale;
    let mut total = 0.0;
    let mut rows = 0u64;
    let mut pred = Vec::new();
    data.for_each_pair_chunk(&mut |a, b| {
        predict(a, &mut pred)?;
        for (row_p, row_t) in pred.chunks_exact(dt).zip(b.chunks_exact(dt)) {
            for ((p, t), s) in row_p.iter().zip(row_t).zip(scale) {
                let e = (p - t) / s;
                total += e * e;
            }
            rows += 1;
        }
        Ok(())
    })?;
    Ok(total / (rows.max(1) as f64 * dt as f64))
}

/// Rows `lo..hi` of a paired source.
pub struct RowRange<'a> {
    inner: &'a dyn PairedSource,
    lo: u64,
    hi: u64,
}

impl<'a> RowRange<'a> {
    pub fn new(inner: &'a dyn PairedSource, lo: u64, hi: u64) -> Self {
        RowRange { inner, lo, hi }
    }
}

impl PairedSource for RowRange<'_> {
    fn cols(&self) -> (usize, usize) {
        self.inner.cols()
    }
    fn rows_hint(&self) -> Option<u64> {
        Some(self.hi - self.lo)
    }
    fn for_each_pair_chunk(&self, f: &mut PairChunkFn<'_>) -> Result<()> {
        let (ds, dt) = self.inner.cols();
        let mut at = 0u64;
        self.inner.for_each_pair_chunk(&mut |a, b| {
            let m = (a.len() / ds.max(1)) as u64;
            let (start, end) = (at.max(self.lo), (at + m).min(self.hi));
            if start < end {
                let (s, e) = ((start - at) as usize, (end - at) as usize);
                f(&a[s * ds..e * ds], &b[s * dt..e * dt])?;
            }
            at += m;
            Ok(())
        })
    }
}
