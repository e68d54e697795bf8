//! The portable form of an alignment (`mantra.v1.FittedAlignment`): what Fit stores, Get
//! decodes and Export returns, so there is one serialized form. A stored alignment that does
//! not decode is a server bug, so decoding failures here are INTERNAL.

use super::constraints::{BoundPlan, Origin, bound_to_proto, report_to_proto};
use super::convert::{
    column_to_proto, matrix_from_proto, matrix_ref_to_proto, method_from_proto, role_from_proto,
    sign_policy_from_proto,
};
use crate::align::{
    AlignmentModel, ColumnBound, InverseKind, LocalMaps, LpaReport, Method, Mixture, PcaModel,
    SearchKind, SignCriterion, SignSearch, SolverReport, lpa,
};
use crate::dataset::{ColumnSpec, infer_role};
use crate::error::Error;
use crate::ids::AlignmentId;
use crate::names::Named;
use crate::proto;
use crate::store::{AlignmentRecord, DatasetRecord};

/// Layout version of `FittedAlignment` written by this server.
pub const FORMAT_VERSION: u32 = 1;

pub(super) fn spec_from_proto(c: &proto::Column) -> ColumnSpec {
    let role = role_from_proto(c.role, "role")
        .ok()
        .flatten()
        .unwrap_or_else(|| infer_role(&c.name).0);
    ColumnSpec {
        name: c.name.clone(),
        role,
        joint_index: c.joint_index,
    }
}

/// Where one side of a fit came from.
pub(super) struct SideMeta {
    pub(super) record: DatasetRecord,
    pub(super) select: Vec<usize>,
}

impl SideMeta {
    pub(super) fn columns(&self) -> Vec<ColumnSpec> {
        self.select
            .iter()
            .map(|&i| self.record.columns[i].clone())
            .collect()
    }
    pub(super) fn names(&self) -> Vec<String> {
        self.columns().into_iter().map(|c| c.name).collect()
    }
}

pub(super) fn side_to_proto(
    p: &PcaModel,
    meta: &SideMeta,
    explained_variance: f64,
    condition: f64,
) -> proto::AlignmentSide {
    proto::AlignmentSide {
        dataset_id: meta.record.id.to_string(),
        dataset_sha256: meta.record.sha256.clone(),
        robot: meta.record.robot.clone(),
        columns: meta.columns().iter().map(column_to_proto).collect(),
        ..pca_side_to_proto(p, explained_variance, condition)
    }
}

/// A side's PCA alone (an LPA local fit's sides: the global side carries the data set and
/// the columns).
fn pca_side_to_proto(
    p: &PcaModel,
    explained_variance: f64,
    condition: f64,
) -> proto::AlignmentSide {
    proto::AlignmentSide {
        mean: p.mean.clone(),
        scale: p.scale.clone(),
        constant: p.constant.clone(),
        eigenvalues: p.eigenvalues.clone(),
        components: Some(matrix_ref_to_proto(&p.components)),
        rank: p.rank as u32,
        rows: p.n_rows,
        explained_variance,
        condition_number: condition,
        ..Default::default()
    }
}

/// The constraints and solver report of a constrained fit, for the stored model.
pub(super) struct Constrained {
    pub(super) bounds: Vec<(ColumnBound, Origin)>,
    pub(super) plan: BoundPlan,
    pub(super) l1: f64,
    pub(super) tolerance: f64,
    pub(super) report: SolverReport,
}

pub(super) fn constraints_to_proto(c: &Constrained) -> proto::AlignmentConstraints {
    proto::AlignmentConstraints {
        bounds: c.bounds.iter().map(bound_to_proto).collect(),
        l1: c.l1,
        bounds_from_target_margin: c.plan.margin,
        bounds_from_robot: c.plan.robot.clone(),
        guarantee: "training_rows".into(),
        tolerance: c.tolerance,
    }
}

pub(super) fn fitted_to_proto(
    model: &AlignmentModel,
    id: &AlignmentId,
    source: &SideMeta,
    target: &SideMeta,
    created_at: String,
    latent_dim_auto: bool,
    constrained: Option<&Constrained>,
) -> proto::FittedAlignment {
    proto::FittedAlignment {
        format_version: FORMAT_VERSION,
        id: id.to_string(),
        method: proto::AlignmentMethod::from(model.method) as i32,
        latent_dim: model.j as u32,
        source: Some(side_to_proto(
            &model.source,
            source,
            model.explained_variance_source,
            model.condition_source,
        )),
        target: Some(side_to_proto(
            &model.target,
            target,
            model.explained_variance_target,
            model.condition_target,
        )),
        a: Some(matrix_ref_to_proto(&model.a)),
        a_inverse: Some(matrix_ref_to_proto(&model.a_inverse)),
        ridge: model.ridge,
        eigen_floor: model.eigen_floor,
        floored: model.floored as u32,
        sign_policy: model
            .sign_policy
            .map_or(proto::SignPolicy::Unspecified, proto::SignPolicy::from)
            as i32,
        signs: model.signs.clone(),
        source_skewness: model.source_skewness.clone(),
        target_skewness: model.target_skewness.clone(),
        pairs: model
            .pairs
            .iter()
            .map(|&(s, t)| proto::RowPair {
                source_row: s,
                target_row: t,
            })
            .collect(),
        train_mse: model.train_mse,
        created_at,
        latent_dim_auto,
        constraints: constrained.map(constraints_to_proto),
        solver: constrained.map(|c| report_to_proto(&c.report)),
        sign_search: model
            .sign_search
            .as_ref()
            .map(|r| sign_search_to_proto(r, &target.names())),
        lpa: model
            .local
            .as_deref()
            .map(|l| local_maps_to_proto(l, model.train_mse.unwrap_or_default())),
    }
}

fn mixture_to_proto(m: &Mixture) -> proto::GaussianMixture {
    proto::GaussianMixture {
        weights: m.weights.clone(),
        means: Some(matrix_ref_to_proto(&m.means)),
        covariances: m.covariances.iter().map(matrix_ref_to_proto).collect(),
    }
}

fn mixture_from_proto(m: Option<&proto::GaussianMixture>, name: &str) -> Result<Mixture, Error> {
    let m = m.ok_or_else(|| corrupt(format!("{name} missing")))?;
    let means = m
        .means
        .as_ref()
        .ok_or_else(|| corrupt(format!("{name}.means missing")))?;
    Ok(Mixture {
        weights: m.weights.clone(),
        means: matrix_from_proto(means, "means").map_err(corrupt)?,
        covariances: m
            .covariances
            .iter()
            .map(|c| matrix_from_proto(c, "covariances").map_err(corrupt))
            .collect::<Result<_, _>>()?,
    })
}

/// `train_mse`: the blend's (the model's).
fn local_maps_to_proto(l: &LocalMaps, train_mse: f64) -> proto::LocalMaps {
    let r = &l.report;
    proto::LocalMaps {
        clusters: l.locals.len() as u32,
        clusters_auto: r.clusters_auto,
        mixture: Some(mixture_to_proto(&l.mixture)),
        inverse_mixture: Some(mixture_to_proto(&l.inverse_mixture)),
        locals: l
            .locals
            .iter()
            .map(|m| proto::LocalAlignment {
                latent_dim: m.j as u32,
                source: Some(pca_side_to_proto(
                    &m.source,
                    m.explained_variance_source,
                    m.condition_source,
                )),
                target: Some(pca_side_to_proto(
                    &m.target,
                    m.explained_variance_target,
                    m.condition_target,
                )),
                a: Some(matrix_ref_to_proto(&m.a)),
                a_inverse: Some(matrix_ref_to_proto(&m.a_inverse)),
                ridge: m.ridge,
                eigen_floor: m.eigen_floor,
                train_mse: m.train_mse,
            })
            .collect(),
        cluster_rows: r.cluster_rows.clone(),
        min_cluster_rows: r.min_cluster_rows as u32,
        seed: r.seed,
        mixture_rows: r.mixture_rows as u32,
        em_iterations: r.em_iterations as u32,
        em_converged: r.em_converged,
        mean_log_likelihood: r.mean_log_likelihood,
        train_mse,
        holdout_fraction: r.holdout_fraction,
        holdout_rows: r.holdout_rows,
        holdout_mse: r.holdout_mse,
        holdout_direct_mse: r.holdout_direct_mse,
        holdout_note: r.holdout_note.clone(),
        candidates: r
            .candidates
            .iter()
            .map(|c| proto::LpaCandidate {
                clusters: c.clusters as u32,
                holdout_mse: c.holdout_mse,
                reason: c.reason.clone(),
            })
            .collect(),
        rule: if r.clusters_auto {
            lpa::AUTO_RULE_NAME.into()
        } else {
            String::new()
        },
        rule_description: if r.clusters_auto {
            lpa::auto_rule_description()
        } else {
            String::new()
        },
    }
}

/// Each local fit is decoded as the direct alignment it is ([`model_from_proto`]).
fn local_maps_from_proto(l: &proto::LocalMaps) -> Result<LocalMaps, Error> {
    let locals = l
        .locals
        .iter()
        .map(|m| {
            model_from_proto(&proto::FittedAlignment {
                format_version: FORMAT_VERSION,
                method: proto::AlignmentMethod::Direct as i32,
                latent_dim: m.latent_dim,
                source: m.source.clone(),
                target: m.target.clone(),
                a: m.a.clone(),
                a_inverse: m.a_inverse.clone(),
                ridge: m.ridge,
                eigen_floor: m.eigen_floor,
                train_mse: m.train_mse,
                ..Default::default()
            })
        })
        .collect::<Result<Vec<_>, Error>>()?;
    Ok(LocalMaps {
        mixture: mixture_from_proto(l.mixture.as_ref(), "lpa.mixture")?,
        inverse_mixture: mixture_from_proto(l.inverse_mixture.as_ref(), "lpa.inverse_mixture")?,
        locals,
        report: LpaReport {
            clusters_auto: l.clusters_auto,
            min_cluster_rows: l.min_cluster_rows as usize,
            seed: l.seed,
            cluster_rows: l.cluster_rows.clone(),
            mixture_rows: l.mixture_rows as usize,
            em_iterations: l.em_iterations as usize,
            em_converged: l.em_converged,
            mean_log_likelihood: l.mean_log_likelihood,
            holdout_fraction: l.holdout_fraction,
            holdout_rows: l.holdout_rows,
            holdout_mse: l.holdout_mse,
            holdout_direct_mse: l.holdout_direct_mse,
            holdout_note: l.holdout_note.clone(),
            candidates: l
                .candidates
                .iter()
                .map(|c| lpa::ClusterCandidate {
                    clusters: c.clusters as usize,
                    holdout_mse: c.holdout_mse,
                    reason: c.reason.clone(),
                })
                .collect(),
        },
    })
}

/// The search's report with the target outputs by name (`target_names`: the target's
/// selected columns, in the model's order).
pub(super) fn sign_search_to_proto(
    r: &SignSearch,
    target_names: &[String],
) -> proto::SignSearchReport {
    proto::SignSearchReport {
        criterion: r.criterion.name().into(),
        search: r.kind.name().into(),
        score: r.score,
        runner_up_signs: r.runner_up_signs.clone(),
        runner_up_score: r.runner_up_score,
        margin: r.margin,
        relative_margin: r.relative_margin,
        start_score: r.start_score,
        patterns_evaluated: r.patterns_evaluated,
        source_rows: r.source_rows as u64,
        target_rows: r.target_rows as u64,
        seed: r.seed,
        max_rows: r.max_rows as u32,
        target_outputs: r
            .target_outputs
            .iter()
            .map(|&c| target_names.get(c).cloned().unwrap_or_default())
            .collect(),
        model_rows: r.model_rows as u32,
    }
}

/// The search's report from its portable form; output names are looked up among the
/// target side's columns.
fn sign_search_from_proto(
    r: &proto::SignSearchReport,
    target: Option<&proto::AlignmentSide>,
) -> Result<SignSearch, Error> {
    let columns = target.map(|t| &t.columns[..]).unwrap_or_default();
    let target_outputs =
        r.target_outputs
            .iter()
            .map(|name| {
                columns.iter().position(|c| &c.name == name).ok_or_else(|| {
                    corrupt(format!("sign_search output '{name}' is no target column"))
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
    Ok(SignSearch {
        criterion: r.criterion.parse::<SignCriterion>().map_err(corrupt)?,
        kind: r.search.parse::<SearchKind>().map_err(corrupt)?,
        score: r.score,
        runner_up_signs: r.runner_up_signs.clone(),
        runner_up_score: r.runner_up_score,
        margin: r.margin,
        relative_margin: r.relative_margin,
        start_score: r.start_score,
        patterns_evaluated: r.patterns_evaluated,
        source_rows: r.source_rows as usize,
        target_rows: r.target_rows as usize,
        seed: r.seed,
        max_rows: r.max_rows as usize,
        target_outputs,
        model_rows: r.model_rows as usize,
    })
}

pub(super) fn corrupt(reason: impl std::fmt::Display) -> Error {
    Error::Internal(format!("stored alignment does not decode: {reason}"))
}

pub(super) fn pca_from_proto(side: Option<&proto::AlignmentSide>) -> Result<PcaModel, Error> {
    let s = side.ok_or_else(|| corrupt("a side is missing"))?;
    let components = matrix_from_proto(
        s.components
            .as_ref()
            .ok_or_else(|| corrupt("components missing"))?,
        "components",
    )
    .map_err(corrupt)?;
    let total: f64 = s.eigenvalues.iter().sum();
    Ok(PcaModel {
        mean: s.mean.clone(),
        scale: s.scale.clone(),
        constant: s.constant.clone(),
        eigenvalues: s.eigenvalues.clone(),
        components,
        explained_variance_ratio: s
            .eigenvalues
            .iter()
            .map(|v| if total > 0.0 { v / total } else { 0.0 })
            .collect(),
        rank: s.rank as usize,
        n_rows: s.rows,
    })
}

/// Rebuilds the core model from its portable form (validated: shapes, finiteness, ranks).
pub fn model_from_proto(f: &proto::FittedAlignment) -> Result<AlignmentModel, Error> {
    if f.format_version != FORMAT_VERSION {
        return Err(corrupt(format!(
            "unknown format_version {}",
            f.format_version
        )));
    }
    let Some(method) = method_from_proto(f.method) else {
        return Err(corrupt(format!("method {}", f.method)));
    };
    let sign_policy = sign_policy_from_proto(f.sign_policy)
        .map_err(|raw| corrupt(format!("sign_policy {raw}")))?;
    let matrix = |m: Option<&proto::Matrix>, name: &str| {
        matrix_from_proto(m.ok_or_else(|| corrupt(format!("{name} missing")))?, name)
            .map_err(corrupt)
    };
    let side = |s: Option<&proto::AlignmentSide>| {
        s.map(|s| (s.explained_variance, s.condition_number))
            .unwrap_or_default()
    };
    let (ev_s, cond_s) = side(f.source.as_ref());
    let (ev_t, cond_t) = side(f.target.as_ref());
    let model = AlignmentModel {
        method,
        j: f.latent_dim as usize,
        source: pca_from_proto(f.source.as_ref())?,
        target: pca_from_proto(f.target.as_ref())?,
        a: matrix(f.a.as_ref(), "a")?,
        a_inverse: matrix(f.a_inverse.as_ref(), "a_inverse")?,
        inverse_kind: if method.is_rough() {
            InverseKind::DiagonalInverse
        } else {
            InverseKind::ReverseRegression
        },
        ridge: f.ridge,
        eigen_floor: f.eigen_floor,
        floored: f.floored as usize,
        sign_policy,
        signs: f.signs.clone(),
        source_skewness: f.source_skewness.clone(),
        target_skewness: f.target_skewness.clone(),
        pairs: f
            .pairs
            .iter()
            .map(|p| (p.source_row, p.target_row))
            .collect(),
        sign_search: f
            .sign_search
            .as_ref()
            .map(|r| sign_search_from_proto(r, f.target.as_ref()))
            .transpose()?,
        condition_source: cond_s,
        condition_target: cond_t,
        explained_variance_source: ev_s,
        explained_variance_target: ev_t,
        train_mse: f.train_mse,
        local: f
            .lpa
            .as_ref()
            .map(local_maps_from_proto)
            .transpose()?
            .map(Box::new),
    };
    model.validate().map_err(corrupt)?;
    Ok(model)
}

pub(super) fn summary(r: &AlignmentRecord) -> proto::AlignmentSummary {
    let method = r.method.parse::<Method>().map_or(
        proto::AlignmentMethod::Unspecified,
        proto::AlignmentMethod::from,
    );
    proto::AlignmentSummary {
        id: r.id.to_string(),
        method: method as i32,
        latent_dim: r.latent_dim,
        source_dataset_id: r.source_id.clone(),
        target_dataset_id: r.target_id.clone(),
        train_mse: r.train_mse,
        created_at: r.created_at.clone(),
    }
}
