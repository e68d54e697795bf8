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

/// Client-supplied hyperparameters for `inputs` inputs, within the kernel's ranges
/// ([`SeArdParams::validate`]: a length scale of 1e-300 or a signal variance of 1e308 is no
/// model of standardized data); errors name `field` and the member (`{field}.length_scales`,
/// `{field}.signal_variance`, `{field}.noise_variance`).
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
    let params = kernel_of(h);
    params.validate(inputs).map_err(|e| {
        let member = match e.field() {
            Some("signal_var") => "signal_variance",
            Some("noise_var") => "noise_variance",
            _ => "length_scales",
        };
        Error::invalid(format!("{field}.{member}"), e.reason())
    })?;
    Ok(params)
}

fn kernel_of(h: &proto::Hyperparameters) -> SeArdParams {
    SeArdParams {
        signal_var: h.signal_variance,
        length_scales: h.length_scales.clone(),
        noise_var: h.noise_variance,
    }
}

/// An upper bound of the encoded size of a sparse model's matrices and standardizers with
/// `b` basis vectors: four `b × b` matrices (C, Q, the Cholesky factor, Σ̃), the `b × n_in`
/// basis, two `b × n_out` (α, β), the `b` diagonal and four standardizer vectors, 8 bytes a
/// value plus 32 bytes of tags, lengths and shape per field.
pub const fn sparse_encoded_bytes(b: usize, n_in: usize, n_out: usize) -> usize {
    8 * (4 * b * b + b * n_in + 2 * b * n_out + b + 2 * (n_in + n_out)) + 32 * 12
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
    (!data.is_empty()).then(|| matrix_to_proto(rows, cols, data))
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
                inputs: Some(matrix_to_proto(rows, n_in, &s.inputs_std)),
                outputs: Some(matrix_to_proto(rows, n_out, &s.outputs_std)),
                jitter: s.jitter,
                row_groups: s.row_groups,
                group_noise_variances: s.group_noise_vars,
            });
            (s.x_scaler, s.y_scaler, state)
        }
        GpState::Sparse(s) => {
            let b = s.basis.len() / n_in;
            let state = proto::fitted_model::State::Sparse(proto::SparseGpState {
                basis: Some(matrix_to_proto(b, n_in, &s.basis)),
                alpha: Some(matrix_to_proto(b, n_out, &s.alpha)),
                c: Some(matrix_to_proto(b, b, &s.c)),
                q: Some(matrix_to_proto(b, b, &s.q)),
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
    // The core checks a stored kernel when it rebuilds the model.
    let kernel = kernel_of(h);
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
            row_groups: s.row_groups.clone(),
            group_noise_vars: s.group_noise_variances.clone(),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::model::MAX_CAPACITY;
    use prost::Message;

    fn column(name: &str) -> proto::Column {
        proto::Column {
            name: name.into(),
            role: 0,
            joint_index: None,
        }
    }

    /// A sparse model at [`MAX_CAPACITY`] with the WAM's 7 joint inputs and 3 end-effector
    /// outputs, every matrix present, encoded as `Export` sends it.
    fn sparse_at_capacity(n_in: usize, n_out: usize) -> proto::FittedModel {
        let b = MAX_CAPACITY as usize;
        let m =
            |rows: usize, cols: usize| Some(matrix_to_proto(rows, cols, &vec![0.5; rows * cols]));
        let info = proto::ModelInfo {
            inputs: (0..n_in).map(|i| column(&format!("q{}", i + 1))).collect(),
            outputs: (0..n_out)
                .map(|i| column(&format!("ee{}", i + 1)))
                .collect(),
            capacity: MAX_CAPACITY,
            basis_vectors: MAX_CAPACITY,
            ..Default::default()
        };
        proto::FittedModel {
            format_version: FORMAT_VERSION,
            info: Some(info),
            input_standardization: Some(proto::Standardization {
                mean: vec![0.5; n_in],
                scale: vec![0.5; n_in],
            }),
            output_standardization: Some(proto::Standardization {
                mean: vec![0.5; n_out],
                scale: vec![0.5; n_out],
            }),
            state: Some(proto::fitted_model::State::Sparse(proto::SparseGpState {
                basis: m(b, n_in),
                alpha: m(b, n_out),
                c: m(b, b),
                q: m(b, b),
                chol: m(b, b),
                beta: m(b, n_out),
                sigma: m(b, b),
                p_diag: vec![0.5; b],
                refresh_every: 100,
                min_noise_variance: 1e-6,
                updates_since_refresh: 7,
            })),
        }
    }

    #[test]
    fn a_sparse_model_at_the_capacity_limit_fits_in_one_export_message() {
        let encoded = sparse_at_capacity(7, 3).encoded_len();
        assert!(
            encoded < crate::transport::MAX_MESSAGE_BYTES - (16 << 20),
            "{encoded} bytes"
        );
    }

    #[test]
    fn the_encoded_size_bound_is_never_below_the_encoded_size() {
        for (n_in, n_out) in [(1, 1), (7, 3), (64, 32)] {
            let encoded = sparse_at_capacity(n_in, n_out).encoded_len();
            let bound = sparse_encoded_bytes(MAX_CAPACITY as usize, n_in, n_out);
            let info = 1024 + 16 * (n_in + n_out);
            assert!(encoded <= bound + info, "{encoded} > {bound} + {info}");
        }
    }
}
