//! Gaussian-process regression for forward-kinematics models (DESIGN §3).
//!
//! * [`kernel`]: the squared-exponential ARD kernel ([`SeArdParams`]), the [`Dataset`] view and
//!   the prediction types.
//! * [`exact`]: the exact GP ([`ExactGpParams`] → [`ExactGp`]), Cholesky with adaptive jitter,
//!   log marginal likelihood with gradient.
//! * [`hyper`]: hyperparameter fitting by L-BFGS with seeded restarts on ≤ 2000 rows (a
//!   subsample stratified by row group), each group's noise fitted, given or shared.
//! * [`noise`]: per-row noise by group ([`NoiseGroups`], [`NoiseMode`]): each training data set
//!   may carry its own noise variance, so a wrong transfer weighs little.
//! * [`filter`]: the residual filter of transferred rows against a model of the own rows.
//! * [`sgpr`]: the variational sparse GP of Titsias (2009) (SGPR/VFE), its inducing inputs
//!   and hyperparameters fitted to every row by the evidence lower bound, served as a
//!   [`Sogp`] with the inducing inputs as basis vectors.
//! * [`sogp`]: the sparse online GP of Csató & Opper (2002) ([`SogpParams`] → [`Sogp`]).
//! * [`scale`]: the per-column [`Standardizer`] both models use.
//!
//! Conventions shared by both models:
//! * matrices are row-major `f64` slices, one sample per row;
//! * inputs and outputs are standardized inside the model (μ, σ from the training data); the
//!   kernel hyperparameters live in that standardized space and are shared by all outputs;
//! * [`Regressor::predict`] returns, per row and output, the mean, the variance (latent f by
//!   default, y = f + ε with [`PredictOptions::include_noise`]) and optionally the Jacobian of
//!   the mean w.r.t. the raw inputs, ∂ȳ_j/∂x_d = (σ_y,j / σ_x,d) ∂m_j/∂z_d;
//! * models serialize to plain data ([`GpState`]) and come back with validation (`from_state`).

// Index loops below mirror the subscripts of the equations in the docs.
#![allow(clippy::needless_range_loop)]

mod dense;
pub mod error;
pub mod exact;
pub mod filter;
pub mod hyper;
pub mod kernel;
mod lanes;
pub mod metrics;
pub mod noise;
pub mod scale;
pub mod sgpr;
pub mod sogp;
mod spd;

#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_noise;
#[cfg(test)]
mod tests_sgpr;

pub use error::GpError;
pub use exact::{ExactGp, ExactGpParams, ExactState, JitterPolicy, MAX_EXACT_ROWS};
pub use filter::{ResidualFilter, residual_filter};
pub use hyper::{
    HyperBounds, HyperFit, HyperFitSettings, MAX_RESTARTS, RestartOutcome, Stop, at_bounds,
    fit_hyperparameters, fit_hyperparameters_grouped, fit_hyperparameters_with,
};
pub use kernel::{
    Dataset, LENGTH_SCALE_RANGE, NOISE_VAR_MAX, PredictOptions, Prediction, SIGNAL_VAR_RANGE,
    SeArdParams,
};
pub use metrics::nmse;
pub use noise::{NoiseGroups, NoiseMode, stratified_shares};
pub use scale::{MAX_SCALE, Standardizer};
pub use sgpr::{DatasetChunks, RowChunks, SgprFit, SgprSettings, fit_sgpr};
pub use sogp::{Invariants, Sogp, SogpParams, SogpSettings, SogpState, UpdateKind};

/// What every GP model of this module offers: batch prediction in raw units.
pub trait Regressor {
    /// Number of inputs per row.
    fn input_dim(&self) -> usize;
    /// Number of outputs per row.
    fn output_dim(&self) -> usize;
    /// Observation noise variance σ_n² in standardized units.
    fn noise_var(&self) -> f64;
    /// Predicts for the row-major `x` (rows × input_dim).
    fn predict(&self, x: &[f64], opts: PredictOptions) -> Result<Prediction, GpError>;
}

/// A regressor that learns one sample at a time.
pub trait OnlineRegressor: Regressor {
    /// Learns one sample (`x`: input_dim values, `y`: output_dim values).
    fn update(&mut self, x: &[f64], y: &[f64]) -> Result<UpdateKind, GpError>;
}

/// Plain-data snapshot of any GP model, for the service layer to serialize.
#[derive(Debug, Clone, PartialEq)]
pub enum GpState {
    Exact(ExactState),
    Sparse(SogpState),
}

/// The two kinds of model: the exact GP and the sparse online GP.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelKind {
    /// [`ExactGp`]: every training row kept, O(n³) to fit.
    Exact,
    /// [`Sogp`]: a budget of basis vectors, O(B²) per sample.
    Sogp,
    /// [`sgpr`]: M inducing inputs fitted to every row by the evidence lower bound, served as
    /// a [`Sogp`].
    Sgpr,
}

/// A model rebuilt from a [`GpState`].
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // one model per id; a box would buy nothing
pub enum GpModel {
    Exact(ExactGp),
    Sparse(Sogp),
}

impl GpModel {
    /// Which kind of model this is.
    pub fn kind(&self) -> ModelKind {
        match self {
            GpModel::Exact(_) => ModelKind::Exact,
            GpModel::Sparse(_) => ModelKind::Sogp,
        }
    }

    /// Validates and rebuilds.
    pub fn from_state(state: GpState) -> Result<Self, GpError> {
        Ok(match state {
            GpState::Exact(s) => GpModel::Exact(ExactGp::from_state(s)?),
            GpState::Sparse(s) => GpModel::Sparse(Sogp::from_state(s)?),
        })
    }

    /// Snapshot.
    pub fn to_state(&self) -> GpState {
        match self {
            GpModel::Exact(m) => GpState::Exact(m.to_state()),
            GpModel::Sparse(m) => GpState::Sparse(m.to_state()),
        }
    }
}

impl Regressor for GpModel {
    fn input_dim(&self) -> usize {
        match self {
            GpModel::Exact(m) => m.input_dim(),
            GpModel::Sparse(m) => m.input_dim(),
        }
    }
    fn output_dim(&self) -> usize {
        match self {
            GpModel::Exact(m) => m.output_dim(),
            GpModel::Sparse(m) => m.output_dim(),
        }
    }
    fn noise_var(&self) -> f64 {
        match self {
            GpModel::Exact(m) => m.noise_var(),
            GpModel::Sparse(m) => m.noise_var(),
        }
    }
    fn predict(&self, x: &[f64], opts: PredictOptions) -> Result<Prediction, GpError> {
        match self {
            GpModel::Exact(m) => m.predict(x, opts),
            GpModel::Sparse(m) => m.predict(x, opts),
        }
    }
}

/// Writes row `r` of a prediction in raw units from standardized mean, variance and Jacobian.
pub(crate) fn emit_raw(
    out: &mut Prediction,
    r: usize,
    mean_std: &[f64],
    var_std: f64,
    jac_std: Option<&[f64]>,
    x_scaler: &Standardizer,
    y_scaler: &Standardizer,
) {
    let (m, d) = (out.n_out, out.n_in);
    for j in 0..m {
        let s = y_scaler.scale[j];
        out.mean[r * m + j] = y_scaler.mean[j] + s * mean_std[j];
        out.variance[r * m + j] = var_std * s * s;
    }
    if let (Some(jac), Some(src)) = (out.jacobian.as_mut(), jac_std) {
        for j in 0..m {
            let s = y_scaler.scale[j];
            for dd in 0..d {
                jac[(r * m + j) * d + dd] = s * src[j * d + dd] / x_scaler.scale[dd];
            }
        }
    }
}
