//! Conversions between protobuf messages and domain types that both sides of the wire use:
//! the service, and the clients in `cli` and `sim` (which must not depend on the service).

use crate::align::{Method, SignPolicy};
use crate::codec::{decode_f64s, encode_f64s};
use crate::dataset::{ColumnSpec, RawColumn, Role};
use crate::error::Error;
use crate::gp::ModelKind;
use crate::linalg::Matrix;
use crate::proto;

pub fn role_to_proto(role: Role) -> proto::ColumnRole {
    use proto::ColumnRole as P;
    match role {
        Role::Time => P::Time,
        Role::JointPosition => P::JointPosition,
        Role::JointVelocity => P::JointVelocity,
        Role::JointAcceleration => P::JointAcceleration,
        Role::JointTorque => P::JointTorque,
        Role::EndEffectorPosition => P::EndEffectorPosition,
        Role::Other => P::Other,
    }
}

/// `None` for `UNSPECIFIED` (the role is then inferred from the name); an error for a
/// number outside the enum.
pub fn role_from_proto(raw: i32, field: &str) -> Result<Option<Role>, Error> {
    use proto::ColumnRole as P;
    let role = P::try_from(raw).map_err(|_| {
        Error::invalid(
            field,
            format!("unknown role {raw}; expected one of 0..=7 (ColumnRole)"),
        )
    })?;
    Ok(match role {
        P::Unspecified => None,
        P::Time => Some(Role::Time),
        P::JointPosition => Some(Role::JointPosition),
        P::JointVelocity => Some(Role::JointVelocity),
        P::JointAcceleration => Some(Role::JointAcceleration),
        P::JointTorque => Some(Role::JointTorque),
        P::EndEffectorPosition => Some(Role::EndEffectorPosition),
        P::Other => Some(Role::Other),
    })
}

pub fn column_to_proto(column: &ColumnSpec) -> proto::Column {
    proto::Column {
        name: column.name.clone(),
        role: role_to_proto(column.role) as i32,
        joint_index: column.joint_index,
    }
}

pub fn columns_from_proto(columns: Vec<proto::Column>) -> Result<Vec<RawColumn>, Error> {
    columns
        .into_iter()
        .enumerate()
        .map(|(i, c)| {
            Ok(RawColumn {
                role: role_from_proto(c.role, &format!("header.columns[{i}].role"))?,
                name: c.name,
                joint_index: c.joint_index,
            })
        })
        .collect()
}

/// A row-major `rows × cols` matrix for the wire, encoded straight from the borrowed values
/// (no intermediate [`Matrix`]).
pub fn matrix_to_proto(rows: usize, cols: usize, data: &[f64]) -> proto::Matrix {
    debug_assert_eq!(rows * cols, data.len());
    proto::Matrix {
        rows: rows as u32,
        cols: cols as u32,
        data: encode_f64s(data),
    }
}

/// [`matrix_to_proto`] of a core [`Matrix`].
pub fn matrix_ref_to_proto(m: &Matrix) -> proto::Matrix {
    matrix_to_proto(m.rows, m.cols, &m.data)
}

/// Decodes a matrix; errors name `field` (client input) and are INVALID_ARGUMENT.
pub fn matrix_from_proto(m: &proto::Matrix, field: &str) -> Result<Matrix, Error> {
    let (rows, cols) = (m.rows as usize, m.cols as usize);
    let expected = rows.checked_mul(cols).and_then(|n| n.checked_mul(8));
    if expected != Some(m.data.len()) {
        return Err(Error::invalid(
            field,
            format!(
                "{} bytes do not hold {rows} × {cols} f64 values ({} bytes)",
                m.data.len(),
                rows as u128 * cols as u128 * 8
            ),
        ));
    }
    if let Some((row, col, value)) = crate::codec::first_non_finite(&m.data, cols.max(1), 0) {
        return Err(Error::invalid(
            field,
            format!("row {row}, column {col} is {value}; only finite values are allowed"),
        ));
    }
    let data = decode_f64s(&m.data).map_err(|e| Error::invalid(field, e.to_string()))?;
    Ok(Matrix { rows, cols, data })
}

// The wire enums: one conversion each way. `UNSPECIFIED` and unknown numbers are `None`; the
// caller decides whether that means a default or an error naming its field.

impl From<Method> for proto::AlignmentMethod {
    fn from(m: Method) -> Self {
        match m {
            Method::Direct => proto::AlignmentMethod::Direct,
            Method::Rough => proto::AlignmentMethod::Rough,
            Method::Bounded => proto::AlignmentMethod::Bounded,
            Method::Sparse => proto::AlignmentMethod::Sparse,
            Method::RoughBounded => proto::AlignmentMethod::RoughBounded,
            Method::Lpa => proto::AlignmentMethod::Lpa,
        }
    }
}

/// The method of a request or stored field.
pub fn method_from_proto(raw: i32) -> Option<Method> {
    match proto::AlignmentMethod::try_from(raw).ok()? {
        proto::AlignmentMethod::Unspecified => None,
        proto::AlignmentMethod::Direct => Some(Method::Direct),
        proto::AlignmentMethod::Rough => Some(Method::Rough),
        proto::AlignmentMethod::Bounded => Some(Method::Bounded),
        proto::AlignmentMethod::Sparse => Some(Method::Sparse),
        proto::AlignmentMethod::RoughBounded => Some(Method::RoughBounded),
        proto::AlignmentMethod::Lpa => Some(Method::Lpa),
    }
}

impl From<SignPolicy> for proto::SignPolicy {
    fn from(p: SignPolicy) -> Self {
        match p {
            SignPolicy::Skewness => proto::SignPolicy::Skewness,
            SignPolicy::Pairs => proto::SignPolicy::Pairs,
            SignPolicy::Positive => proto::SignPolicy::Positive,
            SignPolicy::Search => proto::SignPolicy::Search,
        }
    }
}

/// The sign policy of a request or stored field; `Err` for a number outside the enum.
pub fn sign_policy_from_proto(raw: i32) -> Result<Option<SignPolicy>, i32> {
    match proto::SignPolicy::try_from(raw).map_err(|_| raw)? {
        proto::SignPolicy::Unspecified => Ok(None),
        proto::SignPolicy::Skewness => Ok(Some(SignPolicy::Skewness)),
        proto::SignPolicy::Pairs => Ok(Some(SignPolicy::Pairs)),
        proto::SignPolicy::Positive => Ok(Some(SignPolicy::Positive)),
        proto::SignPolicy::Search => Ok(Some(SignPolicy::Search)),
    }
}

impl From<ModelKind> for proto::ModelKind {
    fn from(k: ModelKind) -> Self {
        match k {
            ModelKind::Exact => proto::ModelKind::Exact,
            ModelKind::Sogp => proto::ModelKind::Sogp,
            ModelKind::Sgpr => proto::ModelKind::Sgpr,
        }
    }
}

/// The model kind of a request or stored field; `Err` for a number outside the enum.
pub fn model_kind_from_proto(raw: i32) -> Result<Option<ModelKind>, i32> {
    match proto::ModelKind::try_from(raw).map_err(|_| raw)? {
        proto::ModelKind::Unspecified => Ok(None),
        proto::ModelKind::Exact => Ok(Some(ModelKind::Exact)),
        proto::ModelKind::Sogp => Ok(Some(ModelKind::Sogp)),
        proto::ModelKind::Sgpr => Ok(Some(ModelKind::Sgpr)),
    }
}

/// The JSON of a sign search's report, as `mantra align fit --json` and `align show --json`
/// print it and the fit's stored parameters keep it.
pub fn sign_search_json(r: &proto::SignSearchReport) -> serde_json::Value {
    serde_json::json!({
        "criterion": r.criterion,
        "search": r.search,
        "score": r.score,
        "runner_up_signs": r.runner_up_signs,
        "runner_up_score": r.runner_up_score,
        "margin": r.margin,
        "relative_margin": r.relative_margin,
        "start_score": r.start_score,
        "patterns_evaluated": r.patterns_evaluated,
        "source_rows": r.source_rows,
        "target_rows": r.target_rows,
        "seed": r.seed,
        "max_rows": r.max_rows,
        "target_outputs": r.target_outputs,
        "model_rows": r.model_rows,
    })
}

/// The JSON of a sweep, as `mantra align sweep --json` prints it and a finished sweep job
/// stores it (`Job.result_json`).
pub fn sweep_json(r: &proto::SweepResponse) -> serde_json::Value {
    let points: Vec<serde_json::Value> = r
        .points
        .iter()
        .map(|p| {
            if r.sweep_over.is_empty() {
                serde_json::json!({ "latent_dim": p.latent_dim, "mse": p.mse })
            } else {
                serde_json::json!({
                    "clusters": p.clusters,
                    "latent_dim": p.latent_dim,
                    "mse": p.mse,
                    "direct_mse": p.direct_mse,
                })
            }
        })
        .collect();
    let mut out = serde_json::json!({
        "points": points,
        "suggested_latent_dim": r.suggested_latent_dim,
        "baseline_mse": r.baseline_mse,
        "rule": r.rule,
        "threshold": r.rule_threshold,
        "rule_description": r.rule_description,
        "max_dim": r.max_dim_used,
        "capped_by": r.capped_by,
        "source_rank": r.source_rank,
        "target_rank": r.target_rank,
        "note": sweep_note(r),
    });
    if !r.sweep_over.is_empty() {
        out["method"] = "lpa".into();
        out["sweep_over"] = r.sweep_over.clone().into();
        out["suggested_clusters"] = r.suggested_clusters.into();
        out["skipped"] = r
            .skipped
            .iter()
            .map(|s| serde_json::json!({ "clusters": s.clusters, "reason": s.reason }))
            .collect::<Vec<_>>()
            .into();
    }
    out
}

/// Why a sweep stopped below the requested `max_dim`, if it did.
pub fn sweep_note(r: &proto::SweepResponse) -> Option<String> {
    (!r.capped_by.is_empty())
        .then(|| format!("capped at {} by the {}'s rank", r.max_dim_used, r.capped_by))
}
