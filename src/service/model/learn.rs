//! The Learn stream: one session owns its model, learns and predicts in memory, and writes
//! it back every `persist_every` samples and when the stream ends. One stream per model.

use super::predict::{
    check_answer_size, predict_blocks, predict_options, prediction_to_proto, rows_of,
};
use super::train::basis_vectors;
use super::{INLINE_WORK, LEARN_IDLE_TIMEOUT, LEARN_SEND_TIMEOUT, encode};
use crate::error::Error;
use crate::gp::{self, ExactGp, GpModel, Prediction, Regressor};
use crate::ids::ModelId;
use crate::proto;
use crate::service::compute;
use crate::store::{Store, now_rfc3339};
use std::pin::Pin;
use std::time::Duration;
use tokio::sync::{mpsc, watch};
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Status, Streaming};

pub type LearnStream = Pin<Box<dyn Stream<Item = Result<proto::LearnResponse, Status>> + Send>>;

/// How long a Learn lease holds without a renewal: how long a model stays locked after the
/// server holding its stream dies.
pub(super) const LEARN_LEASE_TTL: Duration = Duration::from_secs(10);
/// How often an open stream renews its lease.
const LEARN_LEASE_RENEW: Duration = Duration::from_secs(2);

/// A stream's hold on its model, kept in the database so it holds across every server on
/// it. A task renews it while the stream is open; [`LearnLease::lost`] fires if a renewal
/// finds it gone (the renewals stalled past the TTL and another stream took the model).
pub(super) struct LearnLease {
    store: Store,
    model_id: String,
    owner: String,
    renewer: tokio::task::JoinHandle<()>,
    lost: watch::Receiver<bool>,
    released: bool,
}

impl LearnLease {
    /// Takes the lease of `id`; ABORTED if another stream, on any server, holds it.
    pub(super) async fn acquire(store: &Store, id: &ModelId) -> Result<LearnLease, Error> {
        let owner = format!(
            "{}/learn/{:016x}",
            store.replica_id(),
            rand::random::<u64>()
        );
        let ttl = LEARN_LEASE_TTL.as_millis() as i64;
        if !store
            .acquire_learn_lease(id.as_str(), &owner, store.now_ms(), ttl)
            .await?
        {
            return Err(Error::Aborted(format!(
                "model {id} is being learned by another stream, on this server or another one; \
                 one Learn stream per model (a lease left by a server that stopped frees itself \
                 within {} s)",
                LEARN_LEASE_TTL.as_secs()
            )));
        }
        let (lost_tx, lost) = watch::channel(false);
        let renewer = tokio::spawn({
            let (store, model_id, owner) = (store.clone(), id.to_string(), owner.clone());
            async move {
                let mut tick = tokio::time::interval(LEARN_LEASE_RENEW);
                tick.tick().await;
                let mut renewed_at = std::time::Instant::now();
                loop {
                    tick.tick().await;
                    // Bounded, as a job's heartbeat is: a database cut off by the network
                    // would otherwise keep the call waiting past the lease.
                    let renew = store.renew_learn_lease(&model_id, &owner, store.now_ms(), ttl);
                    let renewed = tokio::time::timeout(LEARN_LEASE_RENEW, renew)
                        .await
                        .unwrap_or_else(|_| {
                            Err(Error::Internal(
                                "no answer from the database in time".into(),
                            ))
                        });
                    match renewed {
                        Ok(true) => renewed_at = std::time::Instant::now(),
                        Ok(false) => {
                            let _ = lost_tx.send(true);
                            return;
                        }
                        Err(e) => {
                            tracing::warn!(%model_id, error = %e, "Learn lease renewal failed");
                            // Give the model up before the lease can expire under us.
                            if renewed_at.elapsed() + 2 * LEARN_LEASE_RENEW >= LEARN_LEASE_TTL {
                                tracing::warn!(
                                    %model_id,
                                    "the Learn lease could not be renewed; giving the model up \
                                     before the lease can expire"
                                );
                                let _ = lost_tx.send(true);
                                return;
                            }
                        }
                    }
                }
            }
        });
        Ok(LearnLease {
            store: store.clone(),
            model_id: id.to_string(),
            owner,
            renewer,
            lost,
            released: false,
        })
    }

    /// The lease holder's name (what the store's guarded writes check).
    pub(super) fn owner(&self) -> &str {
        &self.owner
    }

    /// Resolves once the lease is known to be lost.
    async fn lost(&mut self) {
        if self.lost.wait_for(|lost| *lost).await.is_err() {
            // The renewer ended without losing it (aborted): never fires.
            std::future::pending::<()>().await;
        }
    }

    fn is_lost(&self) -> bool {
        *self.lost.borrow()
    }

    /// Ends the lease, so the next stream can take the model at once.
    async fn release(mut self) {
        self.renewer.abort();
        self.released = true;
        if let Err(e) = self
            .store
            .release_learn_lease(&self.model_id, &self.owner)
            .await
        {
            tracing::warn!(model_id = %self.model_id, error = %e, "could not release the Learn lease; it expires by itself");
        }
    }
}

impl Drop for LearnLease {
    fn drop(&mut self) {
        self.renewer.abort();
        if self.released {
            return;
        }
        // Dropped without a release (the stream's task was torn down): release in the
        // background, or let the lease expire.
        if let Ok(runtime) = tokio::runtime::Handle::try_current() {
            let (store, model_id, owner) = (
                self.store.clone(),
                self.model_id.clone(),
                self.owner.clone(),
            );
            runtime.spawn(async move {
                let _ = store.release_learn_lease(&model_id, &owner).await;
            });
        }
    }
}

/// Learns `rows` samples and returns how many were applied, with the failure if one stopped
/// it: sparse updates one by one (a failure leaves the earlier ones applied); an exact GP
/// appends them all and refactors, or applies none (FAILED_PRECONDITION past its row limit,
/// which it keeps in `info.max_rows`).
pub(super) fn learn_rows(
    model: &mut GpModel,
    info: &proto::ModelInfo,
    x: &[f64],
    y: &[f64],
) -> (usize, Result<(), Error>) {
    let (n_in, n_out) = (model.input_dim(), model.output_dim());
    match model {
        GpModel::Sparse(m) => {
            for (i, (xr, yr)) in x.chunks_exact(n_in).zip(y.chunks_exact(n_out)).enumerate() {
                if let Err(e) = m.update(xr, yr) {
                    return (i, Err(e.into()));
                }
            }
            (x.len() / n_in, Ok(()))
        }
        GpModel::Exact(m) => match learn_exact(m, info, x, y) {
            Ok(()) => (x.len() / n_in, Ok(())),
            Err(e) => (0, Err(e)),
        },
    }
}

/// Appends rows to an exact GP (standardized with its own statistics, in group 0: the arm's
/// own noise, whatever the training data sets' groups) and refactors; the
/// jitter grows tenfold up to five times if the extended kernel matrix is not positive
/// definite with the trained one (near-duplicate samples).
pub(super) fn learn_exact(
    m: &mut ExactGp,
    info: &proto::ModelInfo,
    x: &[f64],
    y: &[f64],
) -> Result<(), Error> {
    let rows = x.len() / m.input_dim();
    let limit = info.max_rows as usize;
    if m.rows() + rows > limit {
        return Err(Error::FailedPrecondition(format!(
            "exact model {} holds {} rows and its limit is {limit}; {rows} more would exceed it \
             (train a sogp model to learn without bound)",
            info.id,
            m.rows()
        )));
    }
    let mut state = m.to_state();
    let (xs, ys) = m.scalers();
    state.inputs_std.extend(xs.apply(x));
    state.outputs_std.extend(ys.apply(y));
    // Samples learned online are the arm's own: group 0, the kernel's noise.
    if !state.row_groups.is_empty() {
        state.row_groups.extend(std::iter::repeat_n(0, rows));
    }
    let floor = 1e-10 * state.kernel.signal_var;
    let mut last = None;
    for _ in 0..6 {
        match ExactGp::from_state(state.clone()) {
            Ok(rebuilt) => {
                *m = rebuilt;
                return Ok(());
            }
            Err(e @ gp::GpError::NotPositiveDefinite { .. }) => {
                last = Some(e);
                state.jitter = (state.jitter * 10.0).max(floor);
            }
            Err(e) => return Err(e.into()),
        }
    }
    Err(last
        .map(Error::from)
        .unwrap_or_else(|| Error::Internal("the exact refit neither succeeded nor failed".into())))
}

/// One Learn stream's model and bookkeeping.
pub(super) struct LearnSession {
    pub(super) store: Store,
    /// The model's tenant.
    pub(super) tenant: crate::tenant::Tenant,
    pub(super) id: ModelId,
    pub(super) info: proto::ModelInfo,
    /// `None` only while a blocking step holds it.
    pub(super) model: Option<GpModel>,
    pub(super) persist_every: u64,
    pub(super) since_persist: u64,
    pub(super) persisted_version: u64,
    /// The stream's Learn lease holder name: a persist writes only while it holds.
    pub(super) lease_owner: String,
}

impl LearnSession {
    pub(super) async fn step(
        &mut self,
        msg: proto::LearnRequest,
    ) -> Result<proto::LearnResponse, Error> {
        if !msg.model_id.is_empty() && msg.model_id != self.id.as_str() {
            return Err(Error::invalid(
                "model_id",
                format!(
                    "a Learn stream serves one model: {} after {}",
                    msg.model_id, self.id
                ),
            ));
        }
        let (n_in, n_out) = (self.info.inputs.len(), self.info.outputs.len());
        let x = rows_of(msg.inputs.as_ref(), "inputs", n_in, &self.info.inputs)?;
        let y = rows_of(msg.outputs.as_ref(), "outputs", n_out, &self.info.outputs)?;
        let query = rows_of(msg.query.as_ref(), "query", n_in, &self.info.inputs)?;
        let rows = x.len() / n_in;
        if y.len() / n_out != rows {
            return Err(Error::invalid(
                "outputs",
                format!(
                    "{} rows of outputs for {rows} rows of inputs",
                    y.len() / n_out
                ),
            ));
        }
        let q_rows = query.len() / n_in;
        check_answer_size(q_rows, n_in, n_out, msg.jacobian, "query")?;
        let opts = predict_options(msg.jacobian, msg.include_noise);
        let mut model = self
            .model
            .take()
            .ok_or_else(|| Error::Internal("the Learn stream lost its model".into()))?;
        let info = self.info.clone();
        // An exact refit is O(n³); otherwise each row costs about B² (sparse update or
        // variance) or n² (exact variance).
        let b = basis_vectors(&model) as usize;
        let heavy = matches!(model, GpModel::Exact(_) if rows > 0)
            || (rows + q_rows).saturating_mul(b * b) > INLINE_WORK;
        let work = move |model: &mut GpModel| -> (usize, Result<Option<Prediction>, Error>) {
            let (applied, learned) = learn_rows(model, &info, &x, &y);
            if let Err(e) = learned {
                return (applied, Err(e));
            }
            if query.is_empty() {
                return (applied, Ok(None));
            }
            (applied, predict_blocks(model, &query, opts).map(Some))
        };
        let (model, (applied, result)) = if heavy {
            compute::run("learn", move || {
                let r = work(&mut model);
                (model, r)
            })
            .await?
        } else {
            let r = work(&mut model);
            (model, r)
        };
        let bvs = basis_vectors(&model);
        self.model = Some(model);
        // Count what was applied even when a failure ends the stream, so the persisted
        // version always matches the persisted state.
        self.info.version += applied as u64;
        self.info.samples_seen += applied as u64;
        self.info.basis_vectors = bvs;
        self.since_persist += applied as u64;
        let prediction = result?;
        if self.since_persist >= self.persist_every {
            // A refresh due now runs before the write-back (which is O(B³) itself), so the
            // stored version is the model this stream goes on with.
            self.refresh_if_due().await?;
            self.persist().await?;
        }
        let (mean, variance, jacobian) = match &prediction {
            Some(p) => {
                let (m, v, j) = prediction_to_proto(p);
                (Some(m), Some(v), j)
            }
            None => (None, None, None),
        };
        Ok(proto::LearnResponse {
            mean,
            variance,
            jacobian,
            version: self.info.version,
            learned: rows as u32,
            basis_vectors: bvs,
            persisted_version: self.persisted_version,
        })
    }

    /// Runs a sparse model's due O(B³) refresh (after every 256 deletions by default, a few
    /// ms at 200 basis vectors) on the compute pool. The stream calls it after the answer
    /// to a step has gone out, so the refresh does not delay the step that made it due; a
    /// control loop's next message waits at most for the part of it that outlasts the gap
    /// between ticks. A step that writes the model back calls it first, so the stored
    /// version is the model the stream goes on with. The model defers its refreshes to here
    /// ([`Sogp::set_refresh_deferred`]).
    ///
    /// [`Sogp::set_refresh_deferred`]: crate::gp::Sogp::set_refresh_deferred
    pub(super) async fn refresh_if_due(&mut self) -> Result<(), Error> {
        match self.model.take() {
            Some(GpModel::Sparse(mut sparse)) if sparse.refresh_due() => {
                let (sparse, refreshed) = compute::run("learn refresh", move || {
                    let refreshed = sparse.refresh();
                    (sparse, refreshed)
                })
                .await?;
                self.model = Some(GpModel::Sparse(sparse));
                refreshed.map_err(Error::from)
            }
            other => {
                self.model = other;
                Ok(())
            }
        }
    }

    /// Writes the current version back, if it is newer than the stored one: a
    /// compare-and-set against the version this stream last stored, so a stale write is
    /// refused (ABORTED), never silently dropped.
    pub(super) async fn persist(&mut self) -> Result<(), Error> {
        if self.info.version == self.persisted_version {
            return Ok(());
        }
        let Some(model) = self.model.take() else {
            return Err(Error::Internal(format!(
                "the Learn stream lost its model; samples after version {} were not stored",
                self.persisted_version
            )));
        };
        self.info.updated_at = now_rfc3339();
        // Forming C and Q for the portable form is O(B³): off the runtime.
        let info = self.info.clone();
        let (model, (info, bytes)) = compute::run("model encode", move || {
            let encoded = encode(&info, &model);
            (model, encoded)
        })
        .await?;
        self.model = Some(model);
        self.store
            .update_model(
                &self.tenant,
                &self.id,
                self.persisted_version,
                self.info.version,
                &info,
                &bytes,
                &self.info.updated_at,
                Some(&self.lease_owner),
            )
            .await?;
        self.persisted_version = self.info.version;
        self.since_persist = 0;
        Ok(())
    }
}

fn lease_lost(session: &LearnSession) -> Error {
    Error::Aborted(format!(
        "the Learn lease of model {} was lost (it was not renewed for {} s and another stream \
         took the model); samples after version {} were not stored; reconnect to continue",
        session.id,
        LEARN_LEASE_TTL.as_secs(),
        session.persisted_version
    ))
}

/// Runs the stream on its own task, starting with the already-read `first` message, and
/// returns the response stream. The lease is released before the last message goes out.
pub(super) fn serve(
    mut session: LearnSession,
    first: proto::LearnRequest,
    mut inbound: Streaming<proto::LearnRequest>,
    mut lease: LearnLease,
    mut shutdown: tokio::sync::watch::Receiver<bool>,
) -> LearnStream {
    let (tx, rx) = mpsc::channel(16);
    tokio::spawn(async move {
        let mut next = Some(first);
        let failure = loop {
            let msg = match next.take() {
                Some(m) => m,
                None => {
                    let received = tokio::select! {
                        r = tokio::time::timeout(LEARN_IDLE_TIMEOUT, inbound.message()) => r,
                        _ = shutdown.wait_for(|down| *down) => {
                            break Some(Error::Aborted(
                                "the server is shutting down; the model was persisted, \
                                 reconnect to continue".into(),
                            ));
                        }
                        () = lease.lost() => break Some(lease_lost(&session)),
                    };
                    match received {
                        Ok(Ok(Some(m))) => m,
                        Ok(Ok(None)) => break None,
                        // The client went away or broke the stream: keep what was learned.
                        Ok(Err(status)) => {
                            tracing::debug!(%status, "Learn stream ended by the client");
                            break None;
                        }
                        Err(_) => {
                            break Some(Error::Aborted(format!(
                                "no message for {} s; the Learn stream was closed and its \
                                 model persisted",
                                LEARN_IDLE_TIMEOUT.as_secs()
                            )));
                        }
                    }
                }
            };
            match session.step(msg).await {
                Ok(response) => {
                    // A client that stops reading must not hold the model forever.
                    if tx
                        .send_timeout(Ok(response), LEARN_SEND_TIMEOUT)
                        .await
                        .is_err()
                    {
                        break None;
                    }
                    if let Err(e) = session.refresh_if_due().await {
                        break Some(e);
                    }
                }
                Err(e) => break Some(e),
            }
        };
        // A stream that lost its lease writes nothing: the model may be another stream's now.
        let (failure, persisted) = if lease.is_lost() {
            (Some(lease_lost(&session)), Ok(()))
        } else {
            (failure, session.persist().await)
        };
        // Free the model before the last message, so a client that reconnects at once
        // is not refused.
        lease.release().await;
        let outcome = match (failure, persisted) {
            (Some(e), _) | (None, Err(e)) => Err(Status::from(e)),
            (None, Ok(())) => Ok(()),
        };
        if let Err(status) = outcome {
            let _ = tx.send_timeout(Err(status), LEARN_SEND_TIMEOUT).await;
        }
        tracing::info!(id = %session.id, version = session.info.version, "Learn stream ended");
    });
    Box::pin(ReceiverStream::new(rx))
}
