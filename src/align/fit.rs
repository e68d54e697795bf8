//! One entry point for every alignment method: [`fit`] takes a [`FitSpec`] (method, latent
//! dimension, ridge, sign policy, constraints) and dispatches to the direct, rough or
//! constrained fit, resolving `J = auto` by the method's rule first.
//!
//! The `auto` rules (the policy lives here, not in the service):
//! * paired methods (`direct`, `bounded`, `sparse`, `lpa`): the held-out sweep's suggestion
//!   of the direct fit
//!   ([`super::sweep`], whose module docs state the rule);
//! * unpaired methods (`rough`, `rough-bounded`): there is no held-out error without pairs, so
//!   [`rough_auto_j`] with [`ROUGH_AUTO_VARIANCE`]: the smallest `J ≤ min(rank_s, rank_t)`
//!   keeping that share of the standardized variance on both sides.

use super::constrained::{
    ConstraintParams, SolverReport, fit_direct_constrained, fit_rough_bounded_with_pcas,
};
use super::data::{PairedSource, RowSource};
use super::direct::{DirectParams, fit_direct};
use super::error::{AlignError, Result, Side};
use super::lpa::{LpaOptions, fit_lpa};
use super::model::{AlignmentModel, Method, SignPolicy};
use super::pca::{PcaModel, PcaParams};
use super::rough::{ROUGH_AUTO_VARIANCE, RoughParams, fit_rough_with_pcas, rough_auto_j};
use super::sign_search::SignSearchParams;
use super::sweep::{SweepParams, sweep_direct_with};
use crate::work::Work;

/// The latent dimension of a fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LatentDim {
    /// Chosen by the method's `auto` rule (module docs).
    Auto,
    /// Exactly this `J ≥ 1`.
    Fixed(usize),
}

/// Everything a fit needs besides the data.
#[derive(Debug, Clone)]
pub struct FitSpec {
    pub method: Method,
    pub latent_dim: LatentDim,
    /// Ridge `λ ≥ 0` of the paired methods.
    pub ridge: f64,
    /// Sign policy of the unpaired methods.
    pub sign_policy: SignPolicy,
    /// Settings of [`SignPolicy::Search`] (subsample, seed, target outputs).
    pub sign_search: SignSearchParams,
    /// Known `(source row, target row)` pairs for [`SignPolicy::Pairs`] (and rough `train_mse`).
    pub pairs: Vec<(u64, u64)>,
    /// Bounds and L1 weight of the constrained methods (empty for direct and rough).
    pub constraints: ConstraintParams,
    pub pca: PcaParams,
    /// Settings of [`Method::Lpa`].
    pub lpa: LpaOptions,
    /// Progress and cancellation of the long parts: the sweep of `J = auto` (direct) and the
    /// constrained solve, which gets this handle in place of `constraints.work`.
    pub work: Work,
}

impl FitSpec {
    /// A spec with the defaults: no ridge, `search` signs with default settings (the default of
    /// a fit without pairs, [`SignPolicy::default_for`]), no pairs, no constraints.
    pub fn new(method: Method, latent_dim: LatentDim) -> Self {
        FitSpec {
            method,
            latent_dim,
            ridge: 0.0,
            sign_policy: SignPolicy::default_for(false),
            sign_search: SignSearchParams::default(),
            pairs: Vec::new(),
            constraints: ConstraintParams::bounds(Vec::new()),
            pca: PcaParams::default(),
            lpa: LpaOptions::default(),
            work: Work::none(),
        }
    }
}

/// The data of a fit: both sides as row sources and, for the paired methods, their pairing
/// (row `i` of the source with row `i` of the target).
#[derive(Clone, Copy)]
pub struct FitData<'a> {
    pub source: &'a dyn RowSource,
    pub target: &'a dyn RowSource,
    pub paired: &'a dyn PairedSource,
}

/// A fitted alignment, whether `J` came from the `auto` rule, and the solver's report of a
/// constrained fit.
#[derive(Debug, Clone)]
pub struct Fitted {
    pub model: AlignmentModel,
    pub auto: bool,
    pub report: Option<SolverReport>,
}

/// Fits `spec.method` on `data` (see the module docs for `auto`).
pub fn fit(data: FitData<'_>, spec: &FitSpec) -> Result<Fitted> {
    if let LatentDim::Fixed(0) = spec.latent_dim {
        return Err(AlignError::LatentDimZero {
            field: "latent_dim",
        });
    }
    if spec.method.is_rough() {
        let ps = PcaModel::fit(data.source, &spec.pca, Side::Source)?;
        let pt = PcaModel::fit(data.target, &spec.pca, Side::Target)?;
        let (j, auto) = match spec.latent_dim {
            LatentDim::Auto => (rough_auto_j(&ps, &pt, ROUGH_AUTO_VARIANCE), true),
            LatentDim::Fixed(j) => (j, false),
        };
        let mut params = RoughParams::new(j, spec.sign_policy);
        params.pairs = spec.pairs.clone();
        params.pca = spec.pca;
        params.search = spec.sign_search.clone();
        if spec.method == Method::Rough {
            let model = fit_rough_with_pcas(ps, pt, data.source, data.target, &params)?;
            return Ok(Fitted {
                model,
                auto,
                report: None,
            });
        }
        let mut constraints = spec.constraints.clone();
        constraints.work = spec.work.clone();
        let fit =
            fit_rough_bounded_with_pcas(ps, pt, data.source, data.target, &params, &constraints)?;
        return Ok(Fitted {
            model: fit.model,
            auto,
            report: Some(fit.report),
        });
    }
    let (j, auto) = match spec.latent_dim {
        LatentDim::Auto => {
            let params = SweepParams {
                ridge: spec.ridge,
                pca: spec.pca,
                ..SweepParams::default()
            };
            let sweep_work = if spec.method.is_constrained() || spec.method == Method::Lpa {
                spec.work.part(0.0, 0.3)
            } else {
                spec.work.clone()
            };
            (
                sweep_direct_with(data.paired, &params, &sweep_work)?.auto_j,
                true,
            )
        }
        LatentDim::Fixed(j) => (j, false),
    };
    let params = DirectParams {
        j,
        ridge: spec.ridge,
        pca: spec.pca,
    };
    if spec.method == Method::Lpa {
        let params = spec.lpa.params(j, spec.ridge, spec.pca);
        let work = spec.work.part(if auto { 0.3 } else { 0.0 }, 1.0);
        return Ok(Fitted {
            model: fit_lpa(data.paired, &params, &work)?,
            auto,
            report: None,
        });
    }
    if spec.method == Method::Direct {
        return Ok(Fitted {
            model: fit_direct(data.paired, &params)?,
            auto,
            report: None,
        });
    }
    let mut constraints = spec.constraints.clone();
    constraints.work = spec.work.part(if auto { 0.3 } else { 0.0 }, 1.0);
    let fit = fit_direct_constrained(data.paired, &params, spec.method, &constraints)?;
    Ok(Fitted {
        model: fit.model,
        auto,
        report: Some(fit.report),
    })
}
