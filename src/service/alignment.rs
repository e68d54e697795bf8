//! `mantra.v1.AlignmentService`: fit, sweep, transfer and manage alignments.
//!
//! Handlers resolve ids and column selections, then run the core on the blocking pool over
//! store-backed sources (fits are CPU-bound; the runtime and the health check must not
//! starve). A fitted model is stored as its portable encoding, `FittedAlignment`, which is
//! also what `Get` decodes and `Export` returns, so there is one serialized form.

use super::alignment_codec::{
    Constrained, SideMeta, corrupt, fitted_to_proto, model_from_proto, spec_from_proto, summary,
};
use super::compute;
use super::constraints;
use super::convert::{
    column_to_proto, dataset_info, matrix_from_proto, method_from_proto, page_size, select_columns,
    sign_policy_from_proto, sign_search_json,
};
use super::sources::{StoredPair, StoredRows};
use crate::align::{
    self, AlignError, ConstraintParams, FitData, FitSpec, LatentDim, Method, RowSource, Side,
    SliceSource, SolverSettings, SweepParams,
};
use crate::auth::caller_of;
use crate::codec::{F64_BYTES, F64Buffers};
use crate::dataset::{ColumnSpec, DatasetHeader, RawColumn, Role};
use crate::error::Error;
use crate::ids::{AlignmentId, DatasetId};
use crate::ingest::UploadWriter;
use crate::proto;
use crate::store::{AlignmentRecord, Store, now_rfc3339};
use crate::tenant::{Caller, Tenant};
use crate::work::Work;
use prost::Message;
use std::pin::Pin;
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status};

/// The alignment service.
#[derive(Clone)]
pub struct AlignmentService {
    store: Store,
    max_dataset_bytes: u64,
}

impl AlignmentService {
    pub fn new(store: Store, max_dataset_bytes: u64) -> Self {
        AlignmentService {
            store,
            max_dataset_bytes,
        }
    }

    /// Validates a Sweep request and resolves its data sets and columns.
    pub(crate) async fn prepare_sweep(
        &self,
        caller: &Caller,
        req: proto::SweepRequest,
    ) -> Result<PreparedSweep, Error> {
        let lpa = match proto::AlignmentMethod::try_from(req.method) {
            Ok(proto::AlignmentMethod::Unspecified | proto::AlignmentMethod::Direct) => {
                if req.lpa.is_some() {
                    return Err(Error::invalid("lpa", "only an lpa sweep takes lpa options"));
                }
                if req.latent_dim != 0 {
                    return Err(Error::invalid(
                        "latent_dim",
                        "only an lpa sweep over clusters takes a latent dimension; a direct \
                         sweep runs over J = 1..=max_dim",
                    ));
                }
                None
            }
            Ok(proto::AlignmentMethod::Lpa) => {
                let options = check_lpa_fields(Some(&req.lpa.unwrap_or_default()), Method::Lpa)?;
                if options.holdout.is_none() {
                    return Err(Error::invalid(
                        "lpa.skip_holdout",
                        "a sweep is a held-out error",
                    ));
                }
                if req.holdout_fraction != 0.0 {
                    return Err(Error::invalid(
                        "holdout_fraction",
                        "an lpa sweep takes its held-out share from lpa.holdout_fraction",
                    ));
                }
                match options.clusters {
                    align::Clusters::Fixed(_) if req.latent_dim != 0 => {
                        return Err(Error::invalid(
                            "latent_dim",
                            "a sweep at fixed lpa.clusters runs over J = 1..=max_dim; give \
                             max_dim, or lpa.clusters 0 to sweep over K at this J",
                        ));
                    }
                    align::Clusters::Auto { .. } if req.max_dim != 0 => {
                        return Err(Error::invalid(
                            "max_dim",
                            "a sweep over K (lpa.clusters 0) runs at latent_dim; the largest K \
                             is lpa.auto_max_clusters",
                        ));
                    }
                    _ => {}
                }
                Some((options, req.latent_dim))
            }
            _ => {
                return Err(Error::invalid(
                    "method",
                    "a sweep needs a held-out error, which needs paired rows: use direct or lpa",
                ));
            }
        };
        check_ridge(req.ridge)?;
        let fraction = if req.holdout_fraction == 0.0 {
            0.2
        } else {
            req.holdout_fraction
        };
        if !(fraction > 0.0 && fraction < 1.0) {
            return Err(Error::invalid(
                "holdout_fraction",
                format!("must be in (0, 1), got {fraction}"),
            ));
        }
        let (s, t) = resolve_pair(
            &self.store,
            &caller.tenant,
            &req.source_dataset_id,
            &req.target_dataset_id,
            req.source_columns.as_ref(),
            req.target_columns.as_ref(),
        )
        .await?;
        unequal_rows(&s, &t)?;
        Ok(PreparedSweep {
            s,
            t,
            ridge: req.ridge,
            max_dim: req.max_dim,
            fraction,
            lpa,
        })
    }

    /// Runs a prepared sweep on the compute pool, reporting to `work`.
    pub(crate) async fn run_sweep(
        &self,
        prepared: PreparedSweep,
        work: Work,
    ) -> Result<proto::SweepResponse, Error> {
        let PreparedSweep {
            s,
            t,
            ridge,
            max_dim,
            fraction,
            lpa,
        } = prepared;
        let pair = open_sides(&self.store, &s, &t).await?;
        let fraction = lpa
            .as_ref()
            .and_then(|(o, _)| o.holdout)
            .unwrap_or(fraction);
        let params = SweepParams {
            j_max: (max_dim > 0).then_some(max_dim as usize),
            holdout: align::Holdout::LastFraction(fraction),
            ridge,
            ..SweepParams::default()
        };
        let (s_names, t_names) = (s.names(), t.names());
        let (result, lpa_points) = compute::try_run("sweep", move || {
            let direct_work = if lpa.is_some() {
                work.part(0.0, 0.1)
            } else {
                work.clone()
            };
            let r = align::sweep_direct_with(&pair, &params, &direct_work)
                .map_err(|e| named_columns(e, &s_names, &t_names));
            let r = StoredRows::core_result(r, &[&pair.source, &pair.target])?;
            let Some((options, latent_dim)) = lpa else {
                return Ok::<_, Error>((r, None));
            };
            let rank = r.source_rank.min(r.target_rank);
            if latent_dim as usize > rank {
                return Err(Error::invalid(
                    "latent_dim",
                    format!(
                        "{latent_dim} is above the ranks of the data (source {}, target {}); \
                         every local fit would fail",
                        r.source_rank, r.target_rank
                    ),
                ));
            }
            let (over, j) = match options.clusters {
                align::Clusters::Auto { max } => (
                    align::lpa::SweepOver::Clusters { max },
                    match latent_dim {
                        0 => r.auto_j,
                        j => j as usize,
                    },
                ),
                align::Clusters::Fixed(k) => (
                    align::lpa::SweepOver::LatentDim {
                        clusters: k,
                        max: r.j_max,
                    },
                    1,
                ),
            };
            let base = options.params(j, ridge, align::PcaParams::default());
            let points = align::lpa::sweep_lpa(
                &pair,
                &base,
                over,
                fraction,
                options.min_cluster_rows.is_some(),
                &work.part(0.1, 1.0),
            )
            .map_err(|e| named_columns(e, &s_names, &t_names));
            let points = StoredRows::core_result(points, &[&pair.source, &pair.target])?;
            Ok((r, Some((over, points))))
        })
        .await?;
        if let Some((over, points)) = lpa_points {
            return Ok(lpa_sweep_response(&result, over, &points));
        }
        Ok(proto::SweepResponse {
            points: result
                .points
                .iter()
                .map(|p| proto::SweepPoint {
                    latent_dim: p.j as u32,
                    mse: p.mse,
                    ..Default::default()
                })
                .collect(),
            suggested_latent_dim: result.auto_j as u32,
            baseline_mse: result.baseline_mse,
            rule: align::AutoRule::NAME.into(),
            rule_threshold: result.rule.threshold(),
            rule_description: result.rule.description(),
            max_dim_used: result.j_max as u32,
            capped_by: result
                .capped_by
                .map(|side| side.to_string())
                .unwrap_or_default(),
            source_rank: result.source_rank as u32,
            target_rank: result.target_rank as u32,
            ..Default::default()
        })
    }

    /// Validates a Transform request: the alignment, the input and the name to store as (no
    /// upload is begun yet).
    pub(crate) async fn prepare_transform(
        &self,
        caller: &Caller,
        req: proto::TransformRequest,
    ) -> Result<PreparedTransform, Error> {
        if !req.store_as.is_empty() {
            caller.require_write("Transform with store_as")?;
        }
        let id = AlignmentId::parse(&req.alignment_id, "alignment_id")?;
        let record = self.store.alignment(&caller.tenant, &id).await?;
        let fitted = proto::FittedAlignment::decode(&record.model[..]).map_err(corrupt)?;
        let model = model_from_proto(&fitted)?;
        let (in_side, out_side) = if req.inverse {
            (fitted.target.as_ref(), fitted.source.as_ref())
        } else {
            (fitted.source.as_ref(), fitted.target.as_ref())
        };
        let (in_side, out_side) = (
            in_side.ok_or_else(|| corrupt("a side is missing"))?,
            out_side.ok_or_else(|| corrupt("a side is missing"))?,
        );
        let out_columns: Vec<ColumnSpec> = out_side.columns.iter().map(spec_from_proto).collect();

        // The time column of a stored input, carried through to the output (proto).
        let mut carried_time: Option<ColumnSpec> = None;
        let (input, sample_rate) = match req.input {
            Some(proto::transform_request::Input::DatasetId(raw)) => {
                let did = DatasetId::parse(&raw, "dataset_id")?;
                let rec = self.store.dataset(&caller.tenant, &did).await?;
                let select = in_side
                    .columns
                    .iter()
                    .map(|c| {
                        rec.columns.iter().position(|d| d.name == c.name).ok_or_else(|| {
                            Error::invalid(
                                "dataset_id",
                                format!(
                                    "unknown column '{}': data set {did} lacks this column of the alignment's input",
                                    c.name
                                ),
                            )
                        })
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                let mut select = select;
                // Carried unless an output column already has its name (or is a time column).
                if let Some(tc) = rec.columns.iter().position(|c| c.role == Role::Time) {
                    let time = &rec.columns[tc];
                    if !out_columns
                        .iter()
                        .any(|c| c.name == time.name || c.role == Role::Time)
                    {
                        select.push(tc);
                        carried_time = Some(time.clone());
                    }
                }
                let side = if req.inverse {
                    Side::Target
                } else {
                    Side::Source
                };
                let rate = rec.sample_rate_hz;
                (
                    Input::Stored(Box::new(
                        StoredRows::open(&self.store, &rec, select, side).await?,
                    )),
                    rate,
                )
            }
            Some(proto::transform_request::Input::Rows(m)) => {
                let m = matrix_from_proto(&m, "rows")?;
                if m.cols != in_side.columns.len() {
                    return Err(Error::invalid(
                        "rows",
                        format!(
                            "{} columns, but the alignment's input has {}",
                            m.cols,
                            in_side.columns.len()
                        ),
                    ));
                }
                (Input::Inline(m.data), 0.0)
            }
            None => {
                return Err(Error::invalid("input", "give dataset_id or rows"));
            }
        };

        let out_columns: Vec<ColumnSpec> =
            carried_time.iter().cloned().chain(out_columns).collect();
        let carry_time = carried_time.is_some();
        let header = if req.store_as.is_empty() {
            None
        } else {
            let header = DatasetHeader::validate(
                &req.store_as,
                &out_side.robot,
                sample_rate,
                out_columns
                    .iter()
                    .map(|c| RawColumn {
                        name: c.name.clone(),
                        role: Some(c.role),
                        joint_index: c.joint_index,
                    })
                    .collect(),
            )
            .map_err(|e| match e {
                Error::InvalidArgument { reason, .. } => Error::invalid("store_as", reason),
                other => other,
            })?;
            Some(header)
        };
        Ok(PreparedTransform {
            tenant: caller.tenant.clone(),
            model,
            input,
            out_columns,
            carry_time,
            inverse: req.inverse,
            header,
        })
    }

    /// Starts a prepared transform on the compute pool: the stream of its output messages
    /// (the last one holds the stored data set, with `store_as`).
    pub(crate) async fn start_transform(
        &self,
        prepared: PreparedTransform,
    ) -> Result<mpsc::Receiver<Result<proto::TransformResponse, Status>>, Error> {
        let PreparedTransform {
            tenant,
            model,
            input,
            out_columns,
            carry_time,
            inverse,
            header,
        } = prepared;
        let mut writer = match header {
            Some(header) => Some(
                UploadWriter::begin(self.store.clone(), &tenant, header, self.max_dataset_bytes)
                    .await?,
            ),
            None => None,
        };

        let (tx, rx) = mpsc::channel(2);
        let handle = tokio::runtime::Handle::current();
        let columns_proto: Vec<proto::Column> = out_columns.iter().map(column_to_proto).collect();
        let out_cols = out_columns.len();
        // Messages of about 1 MiB, slices of each chunk's one encoding.
        let piece = super::stream_piece_bytes(out_cols);
        let on_panic = tx.clone();
        // The transfer multiplies matrices: on the compute pool (`service::compute`).
        let job = move || {
            let transformer = model.transformer();
            let mut first = Some(columns_proto);
            let mut gone = false;
            // The output vectors become the messages' bytes without a copy and come back
            // to be written into again once sent (and stored).
            let buffers = F64Buffers::default();
            let mut sink = |out: Vec<f64>| -> Result<Vec<f64>, AlignError> {
                // One encoding for both the reply and the stored copy (`Bytes` clones share it).
                let data = buffers.bytes(out);
                if let Some(w) = writer.as_mut()
                    && let Err(e) = handle.block_on(w.write(data.clone()))
                {
                    let _ = tx.blocking_send(Err(Status::from(e)));
                    gone = true;
                }
                for start in (0..data.len()).step_by(piece) {
                    let part = data.slice(start..(start + piece).min(data.len()));
                    let message = proto::TransformResponse {
                        columns: first.take().unwrap_or_default(),
                        rows: (part.len() / (F64_BYTES * out_cols.max(1))) as u64,
                        data: part,
                        stored: None,
                    };
                    if gone || tx.blocking_send(Ok(message)).is_err() {
                        gone = true;
                        return Err(AlignError::InvalidParameter {
                            name: "stream",
                            reason: "ended".into(),
                        });
                    }
                }
                Ok(buffers.take())
            };
            let result = match &input {
                Input::Stored(rows) if carry_time => {
                    // One output chunk per input chunk: the time column (last of the input)
                    // first, untouched, then the mapped columns.
                    let in_cols = rows.cols();
                    let mut mapped_in = Vec::new();
                    let mut joined = buffers.take();
                    let r = rows.for_each_chunk(&mut |chunk| {
                        mapped_in.clear();
                        for row in chunk.chunks_exact(in_cols) {
                            mapped_in.extend_from_slice(&row[..in_cols - 1]);
                        }
                        let mapped = if inverse {
                            transformer.inverse_chunk(&mapped_in)?
                        } else {
                            transformer.transfer_chunk(&mapped_in)?
                        };
                        joined.clear();
                        for (row, out) in chunk
                            .chunks_exact(in_cols)
                            .zip(mapped.chunks_exact(out_cols - 1))
                        {
                            joined.push(row[in_cols - 1]);
                            joined.extend_from_slice(out);
                        }
                        joined = sink(std::mem::take(&mut joined))?;
                        Ok(())
                    });
                    StoredRows::core_result(r, &[rows])
                }
                Input::Stored(rows) => {
                    let rows: &StoredRows = rows;
                    let r = if inverse {
                        transformer.inverse_target_owned(rows, &mut sink)
                    } else {
                        transformer.transfer_source_owned(rows, &mut sink)
                    };
                    StoredRows::core_result(r, &[rows])
                }
                Input::Inline(data) => {
                    let src = SliceSource {
                        data,
                        cols: if inverse {
                            model.target.dim()
                        } else {
                            model.source.dim()
                        },
                        chunk_rows: INLINE_CHUNK_ROWS,
                    };
                    let r = if inverse {
                        transformer.inverse_target_owned(&src, &mut sink)
                    } else {
                        transformer.transfer_source_owned(&src, &mut sink)
                    };
                    r.map_err(Error::from)
                }
            };
            if gone {
                return; // the client went away, or storing failed and was reported
            }
            if let Err(e) = result {
                let _ = tx.blocking_send(Err(Status::from(e)));
                return;
            }
            let stored = match writer {
                Some(w) => match handle.block_on(w.finish()) {
                    Ok(record) => Some(dataset_info(&record)),
                    Err(e) => {
                        let _ = tx.blocking_send(Err(Status::from(e)));
                        return;
                    }
                },
                None => None,
            };
            if first.is_some() || stored.is_some() {
                let _ = tx.blocking_send(Ok(proto::TransformResponse {
                    columns: first.take().unwrap_or_default(),
                    rows: 0,
                    data: bytes::Bytes::new(),
                    stored,
                }));
            }
        };
        tokio::task::spawn_blocking(move || {
            if let Err(panic) = crate::linalg::pool::global().run(job) {
                let e = Error::Internal(format!("the transform task panicked: {panic}"));
                let _ = on_panic.blocking_send(Err(Status::from(e)));
            }
        });
        Ok(rx)
    }

    /// Validates a Fit request and resolves its data sets and columns (no fitting yet).
    pub(crate) async fn prepare_fit(
        &self,
        caller: &Caller,
        req: proto::FitAlignmentRequest,
    ) -> Result<PreparedFit, Error> {
        let Some(method) = method_from_proto(req.method) else {
            return Err(Error::invalid(
                "method",
                "choose direct, rough, bounded, sparse, rough-bounded or lpa",
            ));
        };
        check_ridge(req.ridge)?;
        check_pairs(&req.pairs)?;
        check_constraint_fields(&req, method)?;
        let lpa = check_lpa_fields(req.lpa.as_ref(), method)?;
        let named_policy = sign_policy_from_proto(req.sign_policy)
            .map_err(|raw| Error::invalid("sign_policy", format!("unknown sign policy {raw}")))?;
        let sign_policy =
            named_policy.unwrap_or_else(|| align::SignPolicy::default_for(!req.pairs.is_empty()));
        let mut search = check_search_fields(&req, method, sign_policy, named_policy.is_some())?;
        let (s, t) = resolve_pair(
            &self.store,
            &caller.tenant,
            &req.source_dataset_id,
            &req.target_dataset_id,
            req.source_columns.as_ref(),
            req.target_columns.as_ref(),
        )
        .await?;
        search.target_outputs = target_outputs(&t, req.target_outputs.as_ref())?;
        let bound_plan = constraints::plan(&req, &t.columns())?;
        if matches!(method, Method::Bounded | Method::RoughBounded) && bound_plan.is_empty() {
            return Err(Error::invalid(
                "bounds",
                format!(
                    "{} needs bounds: give bounds, bounds_from_target_margin or \
                     bounds_from_robot",
                    method.name()
                ),
            ));
        }
        if !method.is_rough() {
            unequal_rows(&s, &t)?;
        }
        Ok(PreparedFit {
            tenant: caller.tenant.clone(),
            req,
            method,
            sign_policy,
            search,
            s,
            t,
            bound_plan,
            lpa,
        })
    }

    /// Fits a prepared request on the compute pool, reporting to `work`, and stores the
    /// alignment.
    pub(crate) async fn run_fit(
        &self,
        prepared: PreparedFit,
        work: Work,
    ) -> Result<proto::FittedAlignment, Error> {
        let PreparedFit {
            tenant,
            req,
            method,
            sign_policy,
            search,
            s,
            t,
            bound_plan,
            lpa,
        } = prepared;
        let target_names = t.names();
        let (s_names, t_names) = (s.names(), target_names.clone());
        let t_names_json = target_names.clone();
        let l1 = req.l1;
        let pair = open_sides(&self.store, &s, &t).await?;
        let requested = req.latent_dim as usize;
        let ridge = req.ridge;
        let pairs: Vec<(u64, u64)> = req
            .pairs
            .iter()
            .map(|p| (p.source_row, p.target_row))
            .collect();
        let latent_dim = match requested {
            0 => LatentDim::Auto,
            j => LatentDim::Fixed(j),
        };
        let mut spec = FitSpec::new(method, latent_dim);
        spec.ridge = ridge;
        spec.sign_policy = sign_policy;
        spec.sign_search = search.clone();
        spec.pairs = pairs.clone();
        spec.lpa = lpa.clone();
        spec.work = work;
        let plan_for_fit = bound_plan.clone();
        let (fitted, bounds, tolerance) = compute::try_run("fit", move || {
            let sources = [&pair.source, &pair.target];
            let bounds = if method.is_constrained() {
                let b = plan_for_fit.resolve(&pair.target, &target_names);
                StoredRows::core_result(b, &sources)?
            } else {
                Vec::new()
            };
            spec.constraints = ConstraintParams {
                bounds: bounds.iter().map(|(b, _)| b.clone()).collect(),
                l1,
                solver: SolverSettings::default(),
                work: Work::none(),
            };
            let data = FitData {
                source: &pair.source,
                target: &pair.target,
                paired: &pair,
            };
            let fitted = align::fit(data, &spec).map_err(|e| named_columns(e, &s_names, &t_names));
            let fitted = StoredRows::core_result(fitted, &sources)?;
            Ok::<_, Error>((fitted, bounds, spec.constraints.solver.tolerance))
        })
        .await?;
        let (model, auto) = (fitted.model, fitted.auto);
        let constrained = fitted.report.map(|report| Constrained {
            bounds,
            plan: bound_plan.clone(),
            l1,
            tolerance,
            report,
        });

        let id = AlignmentId::generate();
        let created_at = now_rfc3339();
        let fitted = fitted_to_proto(
            &model,
            &id,
            &s,
            &t,
            created_at.clone(),
            auto,
            constrained.as_ref(),
        );
        let params_json = serde_json::json!({
            "method": method.name(),
            "latent_dim": if auto { serde_json::json!("auto") } else { serde_json::json!(requested) },
            "ridge": ridge,
            "sign_policy": if method.is_rough() {
                serde_json::json!(sign_policy.name())
            } else {
                serde_json::Value::Null
            },
            "sign_search": if method.is_rough() && sign_policy == align::SignPolicy::Search {
                serde_json::json!({
                    "max_rows": search.max_rows,
                    "seed": search.seed,
                    "target_outputs": search
                        .target_outputs
                        .iter()
                        .map(|&c| t_names_json[c].clone())
                        .collect::<Vec<_>>(),
                    "report": fitted.sign_search.as_ref().map(sign_search_json),
                })
            } else {
                serde_json::Value::Null
            },
            "bounds": req.bounds.iter().map(|b| serde_json::json!({
                "column": b.column, "lo": b.lo, "hi": b.hi,
            })).collect::<Vec<_>>(),
            "bounds_from_target_margin": req.bounds_from_target_margin,
            "bounds_from_robot": bound_plan.robot,
            "l1": req.l1,
            "lpa": if method == Method::Lpa {
                serde_json::json!({
                    "clusters": match lpa.clusters {
                        align::Clusters::Fixed(k) => serde_json::json!(k),
                        align::Clusters::Auto { .. } => serde_json::json!("auto"),
                    },
                    "auto_max_clusters": match lpa.clusters {
                        align::Clusters::Auto { max } => Some(max),
                        align::Clusters::Fixed(_) => None,
                    },
                    "min_cluster_rows": lpa.min_cluster_rows,
                    "seed": lpa.seed,
                    "holdout_fraction": lpa.holdout,
                })
            } else {
                serde_json::Value::Null
            },
            "pairs": pairs,
            "source_columns": s.names(),
            "target_columns": t.names(),
        })
        .to_string();
        self.store
            .insert_alignment(
                &tenant,
                &AlignmentRecord {
                    id: id.clone(),
                    source_id: s.record.id.to_string(),
                    source_sha256: s.record.sha256.clone(),
                    target_id: t.record.id.to_string(),
                    target_sha256: t.record.sha256.clone(),
                    method: method.name().into(),
                    latent_dim: model.j as u32,
                    train_mse: model.train_mse,
                    params_json,
                    model: fitted.encode_to_vec(),
                    created_at,
                },
            )
            .await?;
        tracing::info!(%id, j = model.j, "alignment fitted");
        Ok(fitted)
    }
}

/// A validated Fit request with its resolved sides ([`AlignmentService::prepare_fit`]).
pub(crate) struct PreparedFit {
    tenant: Tenant,
    req: proto::FitAlignmentRequest,
    method: Method,
    sign_policy: align::SignPolicy,
    /// Settings of the search sign policy, target outputs resolved to target column indices.
    search: align::SignSearchParams,
    s: SideMeta,
    t: SideMeta,
    bound_plan: constraints::BoundPlan,
    lpa: align::LpaOptions,
}

/// A validated Sweep request ([`AlignmentService::prepare_sweep`]).
pub(crate) struct PreparedSweep {
    s: SideMeta,
    t: SideMeta,
    ridge: f64,
    max_dim: u32,
    fraction: f64,
    /// lpa: its options (validated) and the latent dimension of a sweep over K.
    lpa: Option<(align::LpaOptions, u32)>,
}

/// The input of a transform.
enum Input {
    /// The selected input columns, then (if `carry_time`) the data set's time column.
    Stored(Box<StoredRows>),
    Inline(Vec<f64>),
}

/// A validated Transform request ([`AlignmentService::prepare_transform`]).
pub(crate) struct PreparedTransform {
    /// Whose data set the output is stored as.
    tenant: Tenant,
    model: align::AlignmentModel,
    input: Input,
    /// The output columns: the carried time column first, if any.
    out_columns: Vec<ColumnSpec>,
    carry_time: bool,
    inverse: bool,
    /// The validated header of the data set to store the output as (`store_as`).
    header: Option<DatasetHeader>,
}

impl PreparedTransform {
    /// Input rows, when known (a stored input).
    pub(crate) fn input_rows(&self) -> Option<u64> {
        match &self.input {
            Input::Stored(rows) => rows.rows_hint(),
            Input::Inline(_) => None,
        }
    }
}

/// A column overflow named by the data set's column name (the core knows only its index
/// within the selection) under the side's column field; every other core error unchanged.
fn named_columns(e: AlignError, source: &[String], target: &[String]) -> AlignError {
    match e {
        AlignError::ColumnOverflow { side, column } => {
            let (name, names) = match side {
                Side::Source => ("source_columns", source),
                Side::Target => ("target_columns", target),
            };
            let column_name = names.get(column).map_or("?", String::as_str);
            AlignError::InvalidParameter {
                name,
                reason: format!("column '{column_name}': {e}"),
            }
        }
        other => other,
    }
}

/// Resolves both data sets and their column selections.
async fn resolve_pair(
    store: &Store,
    tenant: &Tenant,
    source_id: &str,
    target_id: &str,
    source_sel: Option<&proto::ColumnSelection>,
    target_sel: Option<&proto::ColumnSelection>,
) -> Result<(SideMeta, SideMeta), Error> {
    let sid = DatasetId::parse(source_id, "source_dataset_id")?;
    let tid = DatasetId::parse(target_id, "target_dataset_id")?;
    let srec = store.dataset(tenant, &sid).await?;
    let trec = store.dataset(tenant, &tid).await?;
    let ssel = select_columns(&srec, source_sel, "source_columns")?;
    let tsel = select_columns(&trec, target_sel, "target_columns")?;
    Ok((
        SideMeta {
            record: srec,
            select: ssel,
        },
        SideMeta {
            record: trec,
            select: tsel,
        },
    ))
}

async fn open_sides(store: &Store, s: &SideMeta, t: &SideMeta) -> Result<StoredPair, Error> {
    Ok(StoredPair {
        source: StoredRows::open(store, &s.record, s.select.clone(), Side::Source).await?,
        target: StoredRows::open(store, &t.record, t.select.clone(), Side::Target).await?,
    })
}

/// The largest ridge λ accepted. λ acts on standardized latents (variances about 1): far
/// below this every row already maps to the mean, and near f64's range the solvers' matrices
/// (2λ on a diagonal) overflow to infinity.
const MAX_RIDGE: f64 = 1e100;

/// The most row pairs a Fit takes (`pairs`): they choose a rough alignment's signs and score
/// it, which a few thousand do well; each costs memory in the fit, the stored model and the
/// reply, and 64 MiB of pairs would have needed gigabytes.
const MAX_PAIRS: usize = 100_000;

fn check_ridge(ridge: f64) -> Result<(), Error> {
    if ridge.is_finite() && (0.0..=MAX_RIDGE).contains(&ridge) {
        Ok(())
    } else {
        Err(Error::invalid(
            "ridge",
            format!("must be in [0, {MAX_RIDGE:e}], got {ridge}"),
        ))
    }
}

fn check_pairs(pairs: &[proto::RowPair]) -> Result<(), Error> {
    if pairs.len() > MAX_PAIRS {
        return Err(Error::invalid(
            "pairs",
            format!(
                "{} row pairs, above the limit of {MAX_PAIRS}; a sample of them chooses the \
                 signs as well",
                pairs.len()
            ),
        ));
    }
    Ok(())
}

/// Bounds and L1 only where the method uses them; L1 finite and non-negative.
fn check_constraint_fields(req: &proto::FitAlignmentRequest, method: Method) -> Result<(), Error> {
    if !(req.l1.is_finite() && req.l1 >= 0.0) {
        return Err(Error::invalid(
            "l1",
            format!("must be finite and >= 0, got {}", req.l1),
        ));
    }
    if req.l1 != 0.0 && method != Method::Sparse {
        return Err(Error::invalid(
            "l1",
            format!("only sparse has an L1 term, not {}", method.name()),
        ));
    }
    let has_bounds = !req.bounds.is_empty()
        || req.bounds_from_target_margin.is_some()
        || !req.bounds_from_robot.is_empty();
    if has_bounds && matches!(method, Method::Direct | Method::Rough | Method::Lpa) {
        return Err(Error::invalid(
            "bounds",
            format!(
                "{} takes no bounds: use bounded, sparse or rough-bounded",
                method.name()
            ),
        ));
    }
    Ok(())
}

/// The reply of an LPA sweep: scored points, the skipped ones, and the suggestion (K by the
/// LPA rule, or J by the direct sweep's rule applied to the LPA curve).
fn lpa_sweep_response(
    direct: &align::SweepResult,
    over: align::lpa::SweepOver,
    points: &[align::lpa::LpaSweepPoint],
) -> proto::SweepResponse {
    let scored: Vec<proto::SweepPoint> = points
        .iter()
        .filter_map(|p| {
            p.mse.map(|mse| proto::SweepPoint {
                latent_dim: p.j as u32,
                mse,
                clusters: p.clusters as u32,
                direct_mse: p.direct_mse,
            })
        })
        .collect();
    let skipped = points
        .iter()
        .filter(|p| p.mse.is_none())
        .map(|p| proto::LpaCandidate {
            clusters: p.clusters as u32,
            holdout_mse: None,
            reason: format!("J = {}: {}", p.j, p.reason),
        })
        .collect();
    let (sweep_over, suggested_clusters, suggested_j, rule, threshold, description) = match over {
        align::lpa::SweepOver::Clusters { .. } => (
            "clusters",
            align::lpa::auto_clusters(points).unwrap_or(0),
            points.first().map_or(0, |p| p.j),
            align::lpa::AUTO_RULE_NAME.to_string(),
            align::lpa::AUTO_K_TOLERANCE,
            align::lpa::auto_rule_description(),
        ),
        align::lpa::SweepOver::LatentDim { clusters, .. } => {
            let curve: Vec<align::SweepPoint> = points
                .iter()
                .filter_map(|p| p.mse.map(|mse| align::SweepPoint { j: p.j, mse }))
                .collect();
            (
                "latent_dim",
                clusters,
                align::auto_j(&curve, direct.baseline_mse, &direct.rule).unwrap_or(0),
                align::AutoRule::NAME.to_string(),
                direct.rule.threshold(),
                direct.rule.description(),
            )
        }
    };
    proto::SweepResponse {
        points: scored,
        suggested_latent_dim: suggested_j as u32,
        baseline_mse: direct.baseline_mse,
        rule,
        rule_threshold: threshold,
        rule_description: description,
        max_dim_used: direct.j_max as u32,
        capped_by: direct
            .capped_by
            .map(|side| side.to_string())
            .unwrap_or_default(),
        source_rank: direct.source_rank as u32,
        target_rank: direct.target_rank as u32,
        sweep_over: sweep_over.into(),
        suggested_clusters: suggested_clusters as u32,
        skipped,
    }
}

/// The LPA options of a request (`lpa` is refused for other methods).
pub(crate) fn check_lpa_fields(
    options: Option<&proto::LpaOptions>,
    method: Method,
) -> Result<align::LpaOptions, Error> {
    let mut out = align::LpaOptions::default();
    let Some(o) = options else {
        return Ok(out);
    };
    if method != Method::Lpa {
        return Err(Error::invalid(
            "lpa",
            format!(
                "only the lpa method takes lpa options, not {}",
                method.name()
            ),
        ));
    }
    let max = align::lpa::MAX_CLUSTERS as u32;
    if o.clusters > max {
        return Err(Error::invalid(
            "lpa.clusters",
            format!("must be in 1..={max}, or 0 for auto; got {}", o.clusters),
        ));
    }
    if o.auto_max_clusters > max {
        return Err(Error::invalid(
            "lpa.auto_max_clusters",
            format!(
                "must be in 1..={max}, or 0 for 8; got {}",
                o.auto_max_clusters
            ),
        ));
    }
    if o.auto_max_clusters != 0 && o.clusters != 0 {
        return Err(Error::invalid(
            "lpa.auto_max_clusters",
            "only K = auto (clusters 0) uses it",
        ));
    }
    out.clusters = match o.clusters {
        0 => align::Clusters::Auto {
            max: match o.auto_max_clusters {
                0 => align::lpa::AUTO_MAX_CLUSTERS,
                m => m as usize,
            },
        },
        k => align::Clusters::Fixed(k as usize),
    };
    if !(o.holdout_fraction.is_finite() && (0.0..=0.5).contains(&o.holdout_fraction)) {
        return Err(Error::invalid(
            "lpa.holdout_fraction",
            format!(
                "must be in (0, 0.5], or 0 for 0.2; got {}",
                o.holdout_fraction
            ),
        ));
    }
    let fraction = if o.holdout_fraction == 0.0 {
        align::lpa::DEFAULT_HOLDOUT
    } else {
        o.holdout_fraction
    };
    if o.skip_holdout && o.clusters == 0 {
        return Err(Error::invalid(
            "lpa.skip_holdout",
            "K = auto chooses by the held-out error: give clusters to skip it",
        ));
    }
    out.holdout = (!o.skip_holdout).then_some(fraction);
    out.min_cluster_rows = (o.min_cluster_rows != 0).then_some(o.min_cluster_rows as usize);
    out.seed = o.seed;
    Ok(out)
}

/// Whether a column selection names anything.
fn selects_any(sel: Option<&proto::ColumnSelection>) -> bool {
    sel.is_some_and(|s| !(s.roles.is_empty() && s.names.is_empty() && s.entries.is_empty()))
}

/// `target_outputs` and `sign_search` only with the search sign policy of an unpaired
/// method; the options' ranges. Returns the settings (target outputs resolved later).
fn check_search_fields(
    req: &proto::FitAlignmentRequest,
    method: Method,
    policy: align::SignPolicy,
    named: bool,
) -> Result<align::SignSearchParams, Error> {
    let searched = method.is_rough() && policy == align::SignPolicy::Search;
    let why_not = || {
        if !method.is_rough() {
            format!(
                "only the search sign policy of rough and rough-bounded fits uses it, and {} \
                 fits paired rows",
                method.name()
            )
        } else if named {
            format!("only the search sign policy uses it, not {}", policy.name())
        } else {
            "only the search sign policy uses it, and with pairs given the default sign policy is pairs: name sign_policy search"
                .into()
        }
    };
    if selects_any(req.target_outputs.as_ref()) && !searched {
        return Err(Error::invalid("target_outputs", why_not()));
    }
    let mut params = align::SignSearchParams::default();
    if let Some(options) = &req.sign_search {
        if !searched {
            return Err(Error::invalid("sign_search", why_not()));
        }
        if options.max_rows != 0 {
            let rows = options.max_rows as usize;
            if !(2..=align::MAX_SEARCH_ROWS).contains(&rows) {
                return Err(Error::invalid(
                    "sign_search.max_rows",
                    format!(
                        "must be in 2..={} (0 means {}), got {rows}",
                        align::MAX_SEARCH_ROWS,
                        align::DEFAULT_SEARCH_ROWS
                    ),
                ));
            }
            params.max_rows = rows;
        }
        params.seed = options.seed;
    }
    Ok(params)
}

/// `target_outputs` as indices into the selected target columns: each must be one of them,
/// and at least one selected column must stay an input of the target model.
fn target_outputs(t: &SideMeta, sel: Option<&proto::ColumnSelection>) -> Result<Vec<usize>, Error> {
    if !selects_any(sel) {
        return Ok(Vec::new());
    }
    let picked = select_columns(&t.record, sel, "target_outputs")?;
    let outputs = picked
        .iter()
        .map(|&i| {
            t.select.iter().position(|&k| k == i).ok_or_else(|| {
                Error::invalid(
                    "target_outputs",
                    format!(
                        "'{}' is not among the selected target columns ({})",
                        t.record.columns[i].name,
                        t.names().join(", ")
                    ),
                )
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    if outputs.len() >= t.select.len() {
        return Err(Error::invalid(
            "target_outputs",
            "every selected target column is named as an output: leave at least one as the input of the target model",
        ));
    }
    Ok(outputs)
}

fn unequal_rows(s: &SideMeta, t: &SideMeta) -> Result<(), Error> {
    if s.record.rows != t.record.rows {
        return Err(AlignError::UnequalRowCounts {
            source: s.record.rows,
            target: t.record.rows,
        }
        .into());
    }
    Ok(())
}

type TransformStream = Pin<Box<dyn Stream<Item = Result<proto::TransformResponse, Status>> + Send>>;

/// Rows per inline-input chunk of a transform.
const INLINE_CHUNK_ROWS: usize = 4096;

#[tonic::async_trait]
impl proto::alignment_service_server::AlignmentService for AlignmentService {
    async fn fit(
        &self,
        request: Request<proto::FitAlignmentRequest>,
    ) -> Result<Response<proto::FittedAlignment>, Status> {
        let caller = caller_of(&request)?;
        let prepared = self.prepare_fit(&caller, request.into_inner()).await?;
        Ok(Response::new(self.run_fit(prepared, Work::none()).await?))
    }

    async fn get(
        &self,
        request: Request<proto::GetAlignmentRequest>,
    ) -> Result<Response<proto::FittedAlignment>, Status> {
        let caller = caller_of(&request)?;
        let id = AlignmentId::parse(&request.get_ref().id, "id")?;
        let record = self.store.alignment(&caller.tenant, &id).await?;
        let fitted = proto::FittedAlignment::decode(&record.model[..]).map_err(corrupt)?;
        Ok(Response::new(fitted))
    }

    async fn list(
        &self,
        request: Request<proto::ListAlignmentsRequest>,
    ) -> Result<Response<proto::ListAlignmentsResponse>, Status> {
        let caller = caller_of(&request)?;
        let req = request.into_inner();
        let size = page_size(req.page_size)?;
        let after = self
            .store
            .parse_page_token(&caller.tenant, "alignments", &req.page_token)?;
        let (records, last) = self
            .store
            .list_alignments(&caller.tenant, after, size)
            .await?;
        Ok(Response::new(proto::ListAlignmentsResponse {
            alignments: records.iter().map(summary).collect(),
            next_page_token: last
                .map(|seq| self.store.page_token(&caller.tenant, "alignments", seq))
                .unwrap_or_default(),
        }))
    }

    async fn delete(
        &self,
        request: Request<proto::DeleteAlignmentRequest>,
    ) -> Result<Response<proto::DeleteAlignmentResponse>, Status> {
        let caller = caller_of(&request)?;
        let id = AlignmentId::parse(&request.get_ref().id, "id")?;
        self.store.delete_alignment(&caller.tenant, &id).await?;
        Ok(Response::new(proto::DeleteAlignmentResponse {}))
    }

    async fn export(
        &self,
        request: Request<proto::ExportAlignmentRequest>,
    ) -> Result<Response<proto::ExportAlignmentResponse>, Status> {
        let caller = caller_of(&request)?;
        let id = AlignmentId::parse(&request.get_ref().id, "id")?;
        let record = self.store.alignment(&caller.tenant, &id).await?;
        Ok(Response::new(proto::ExportAlignmentResponse {
            data: record.model,
        }))
    }

    type TransformStream = TransformStream;

    async fn transform(
        &self,
        request: Request<proto::TransformRequest>,
    ) -> Result<Response<Self::TransformStream>, Status> {
        let caller = caller_of(&request)?;
        let prepared = self
            .prepare_transform(&caller, request.into_inner())
            .await?;
        let rx = self.start_transform(prepared).await?;
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn sweep(
        &self,
        request: Request<proto::SweepRequest>,
    ) -> Result<Response<proto::SweepResponse>, Status> {
        let caller = caller_of(&request)?;
        let prepared = self.prepare_sweep(&caller, request.into_inner()).await?;
        Ok(Response::new(self.run_sweep(prepared, Work::none()).await?))
    }
}
