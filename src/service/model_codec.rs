//! The portable form of a GP model (`mantra.v1.FittedModel`) and its conversion to and from
//! the core's plain-data snapshots ([`GpState`]).
//!
//! The kernel hyperparameters, the budget and the sample count live in `ModelInfo` (they are
//! what users read); the standardizers and the matrices live beside it. A stored model that
//! does not rebuild is a server bug, so every decoding failure here is INTERNAL.

use super::convert::{matrix_from_proto, matrix_to_proto};
use crate::error::Error;
use crate::gp::{
    ExactState, GpModel, GpState, Regressor, SeArdParams, SogpSettings, SogpState, Standardizer,
};
use crate::linalg::Matrix;
use crate::proto;

/// Layout version of `FittedModel` written by this server.
pub const FORMAT_VERSION: u32 = 1;

fn corrupt(reason: impl std::fmt::Display) -> Error {
    Error::Internal(format!("stored model does not decode: {reason}"))
}

pub fn hyper_to_proto(k: &SeArdParams) -> proto::Hyperparameters {
    proto::Hyperparameters {
        length_scales: k.length_scales.clone(),
        signal_variance: k.signal_var,
        noise_variance: k.noise_var,
    }
}

/// Client-supplied hyperparameters for `inputs` inputs; errors name `field`.
pub fn hyper_from_proto(
    h: &proto::Hyperparameters,
    inputs: usize,
    field: &str,
) -> Result<SeArdParams, Error> {
    if h.length_scales.len() != inputs {
        return Err(Error::invalid(
            format!("{field}.length_scales"),
            format!(
                "{} length scales for {inputs} inputs; give one per input",
                h.length_scales.len()
            ),
        ));
    }
    let positive = |name: &str, v: f64| {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(Error::invalid(
                format!("{field}.{name}"),
                format!("must be finite and > 0, got {v}"),
            ))
        }
    };
    for &l in &h.length_scales {
        positive("length_scales", l)?;
    }
    positive("signal_variance", h.signal_variance)?;
    positive("noise_variance", h.noise_variance)?;
    Ok(SeArdParams {
        signal_var: h.signal_variance,
        length_scales: h.length_scales.clone(),
        noise_var: h.noise_variance,
    })
}

fn scaler_to_proto(s: &Standardizer) -> proto::Standardization {
    proto::Standardization {
        mean: s.mean.clone(),
        scale: s.scale.clone(),
    }
}

fn scaler_from_proto(s: Option<&proto::Standardization>) -> Result<Standardizer, Error> {
    let s = s.ok_or_else(|| corrupt("a standardization is missing"))?;
    Ok(Standardizer {
        mean: s.mean.clone(),
        scale: s.scale.clone(),
    })
}

fn flat(rows: usize, cols: usize, data: &[f64]) -> proto::Matrix {
    matrix_to_proto(&Matrix {
        rows,
        cols,
        data: data.to_vec(),
    })
}

fn unflat(m: Option<&proto::Matrix>, name: &str, cols: usize) -> Result<Vec<f64>, Error> {
    let m = m.ok_or_else(|| corrupt(format!("{name} missing")))?;
    let m = matrix_from_proto(m, name).map_err(corrupt)?;
    if m.cols != cols && m.rows > 0 {
        return Err(corrupt(format!(
            "{name} has {} columns, not {cols}",
            m.cols
        )));
    }
    Ok(m.data)
}

/// A whitened matrix, absent when the core left it empty (it then rebuilds it).
fn whitened(rows: usize, cols: usize, data: &[f64]) -> Option<proto::Matrix> {
    (!data.is_empty()).then(|| flat(rows, cols, data))
}

/// An optional matrix: absent means empty (the core rebuilds it).
fn optional(m: Option<&proto::Matrix>, name: &str, cols: usize) -> Result<Vec<f64>, Error> {
    match m {
        None => Ok(Vec::new()),
        Some(_) => unflat(m, name, cols),
    }
}

/// The portable form of `model` with its metadata.
pub fn fitted_to_proto(info: &proto::ModelInfo, model: &GpModel) -> proto::FittedModel {
    let (n_in, n_out) = (model.input_dim(), model.output_dim());
    let (x_scaler, y_scaler, state) = match model.to_state() {
        GpState::Exact(s) => {
            let rows = s.inputs_std.len() / n_in;
            let state = proto::fitted_model::State::Exact(proto::ExactGpState {
                inputs: Some(flat(rows, n_in, &s.inputs_std)),
                outputs: Some(flat(rows, n_out, &s.outputs_std)),
                jitter: s.jitter,
            });
            (s.x_scaler, s.y_scaler, state)
        }
        GpState::Sparse(s) => {
            let b = s.basis.len() / n_in;
            let state = proto::fitted_model::State::Sparse(proto::SparseGpState {
                basis: Some(flat(b, n_in, &s.basis)),
                alpha: Some(flat(b, n_out, &s.alpha)),
                c: Some(flat(b, b, &s.c)),
                q: Some(flat(b, b, &s.q)),
                refresh_every: s.settings.refresh_every as u32,
                min_noise_variance: s.settings.min_noise_var,
                updates_since_refresh: s.updates_since_refresh as u64,
                chol: whitened(b, b, &s.chol),
                beta: whitened(b, n_out, &s.beta),
                sigma: whitened(b, b, &s.sigma),
                p_diag: s.p_diag.clone(),
            });
            (s.x_scaler, s.y_scaler, state)
        }
    };
    proto::FittedModel {
        format_version: FORMAT_VERSION,
        info: Some(info.clone()),
        input_standardization: Some(scaler_to_proto(&x_scaler)),
        output_standardization: Some(scaler_to_proto(&y_scaler)),
        state: Some(state),
    }
}

/// Rebuilds the core model (validated by the core: shapes, symmetry, positivity).
pub fn model_from_proto(f: &proto::FittedModel) -> Result<(proto::ModelInfo, GpModel), Error> {
    if f.format_version != FORMAT_VERSION {
        return Err(corrupt(format!(
            "unknown format_version {}",
            f.format_version
        )));
    }
    let info = f.info.clone().ok_or_else(|| corrupt("info missing"))?;
    let (n_in, n_out) = (info.inputs.len(), info.outputs.len());
    let h = info
        .hyperparameters
        .as_ref()
        .ok_or_else(|| corrupt("hyperparameters missing"))?;
    let kernel = hyper_from_proto(h, n_in, "hyperparameters").map_err(corrupt)?;
    let x_scaler = scaler_from_proto(f.input_standardization.as_ref())?;
    let y_scaler = scaler_from_proto(f.output_standardization.as_ref())?;
    let state = match f.state.as_ref().ok_or_else(|| corrupt("state missing"))? {
        proto::fitted_model::State::Exact(s) => GpState::Exact(ExactState {
            kernel,
            x_scaler,
            y_scaler,
            n_in,
            n_out,
            inputs_std: unflat(s.inputs.as_ref(), "inputs", n_in)?,
            outputs_std: unflat(s.outputs.as_ref(), "outputs", n_out)?,
            jitter: s.jitter,
        }),
        proto::fitted_model::State::Sparse(s) => {
            let b = s.basis.as_ref().map_or(0, |m| m.rows as usize);
            GpState::Sparse(SogpState {
                kernel,
                settings: SogpSettings {
                    capacity: info.capacity as usize,
                    novelty_tol: info.tolerance,
                    refresh_every: s.refresh_every as usize,
                    min_noise_var: s.min_noise_variance,
                },
                x_scaler,
                y_scaler,
                n_in,
                n_out,
                basis: unflat(s.basis.as_ref(), "basis", n_in)?,
                alpha: unflat(s.alpha.as_ref(), "alpha", n_out)?,
                c: unflat(s.c.as_ref(), "c", b)?,
                q: unflat(s.q.as_ref(), "q", b)?,
                updates_since_refresh: s.updates_since_refresh as usize,
                samples_seen: info.samples_seen,
                chol: optional(s.chol.as_ref(), "chol", b)?,
                beta: optional(s.beta.as_ref(), "beta", n_out)?,
                sigma: optional(s.sigma.as_ref(), "sigma", b)?,
                p_diag: s.p_diag.clone(),
            })
        }
    };
    let model = GpModel::from_state(state).map_err(corrupt)?;
    Ok((info, model))
}
