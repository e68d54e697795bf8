//! Alignment-based transfer (Bócsi, Csató, Peters 2013): standardized PCA on both data sets,
//! a linear map `A` between the `J`-dimensional latent spaces, and transfer
//! `d̂_t = μ_t + σ_t ∘ (V_t A V_sᵀ z_s)`.
//!
//! * [`pca`]: standardization (constant columns flagged), sorted eigendecomposition, rank.
//! * [`direct`]: paired rows, `A = Σ_ts (Σ_ss + λI)⁻¹` from one pass of joint moments.
//! * [`rough`]: unpaired, `A = diag(sign_i sqrt(λ_t,i/λ_s,i))` with an explicit sign policy.
//! * [`sign_search`]: the `search` sign policy, the best of the `2^J` sign patterns by energy
//!   distance or by consistency with a GP of the target's rows.
//! * [`model`]: the plain-data [`AlignmentModel`] and the chunked [`Transformer`].
//! * [`lpa`]: Local Procrustes Analysis, local direct fits blended by a Gaussian mixture.
//! * [`mod@fit`]: the one entry point over every method, with `J = auto` resolved by its rule.
//! * [`constrained`]: bounded, sparse and rough-bounded alignments as QPs solved with clarabel.
//! * [`sweep`]: held-out MSE over `J` with contiguous blocks, and the `auto` rule.
//! * [`mod@resample`]: not-a-knot cubic-spline resampling onto a rate or a time grid.
//! * [`data`]: chunked sources; the core holds one chunk plus `O(D²)` state.
//! * [`synthetic`]: seeded paired data with a latent linear relation, and one periodic latent
//!   curve seen by two robots (unpaired).

pub mod constrained;
pub mod data;
pub mod direct;
pub mod error;
pub mod fit;
pub mod lpa;
pub mod model;
pub mod pca;
pub mod resample;
pub mod rough;
pub mod sign_search;
pub mod sweep;
pub mod synthetic;

#[cfg(test)]
mod constrained_tests;
#[cfg(test)]
mod hardening_tests;
#[cfg(test)]
mod lpa_tests;
#[cfg(test)]
mod sign_search_tests;
#[cfg(test)]
mod tests;

pub use constrained::{
    ColumnBound, ConstrainedFit, ConstraintParams, SolveStatus, SolverReport, SolverSettings,
    fit_direct_constrained, fit_rough_bounded, fit_rough_bounded_with_pcas, target_range_bounds,
};
pub use data::{FnPairedSource, FnSource, PairedSlices, PairedSource, RowSource, SliceSource};
pub use direct::{DirectParams, fit_direct, fit_direct_from_moments, joint_moments};
pub use error::{AlignError, Result, Side};
pub use fit::{FitData, FitSpec, Fitted, LatentDim, fit};
pub use lpa::{Clusters, LocalMaps, LpaOptions, LpaParams, LpaReport, Mixture, fit_lpa};
pub use model::{AlignmentModel, InverseKind, Method, SignPolicy, Transformer};
pub use pca::{PcaModel, PcaParams};
pub use resample::{
    DEFAULT_MAX_VALUES, Grid, Resampled, median_step, rate_grid, resample, resample_limited,
    rows_outside, time_span,
};
pub use rough::{ROUGH_AUTO_VARIANCE, RoughParams, fit_rough, fit_rough_with_pcas, rough_auto_j};
pub use sign_search::{
    DEFAULT_SEARCH_ROWS, EXHAUSTIVE_MAX_J, MAX_SEARCH_ROWS, SearchKind, SignCriterion, SignSearch,
    SignSearchParams,
};
pub use sweep::{
    AutoRule, Holdout, MAX_FOLDS, SweepParams, SweepPoint, SweepResult, auto_j, sweep_direct,
    sweep_direct_with,
};
