//! The workers and the lease reaper.
//!
//! A worker claims the oldest queued job (one `UPDATE … RETURNING`), runs it with a tracked
//! [`Work`] handle, and while it runs renews its lease every heartbeat, storing the latest
//! progress and reading back the cancel flag (so a Cancel made on any server reaches it). A
//! Cancel made on this server reaches the handle at once. The result is written with the
//! final state in one statement guarded by the lease; a worker that lost its lease (it
//! stalled past the lease and the reaper gave the job to someone else) writes nothing.
//!
//! Cancellation is cooperative: the core loops check the handle. A job whose code has not
//! stopped [`CANCEL_GRACE`] after the cancel is abandoned (its future is dropped; a compute
//! step already under way finishes on its thread and is discarded) and stored as cancelled,
//! so a cancelled job always ends within about a second.
//!
//! A worker that cannot renew its lease (the database is unreachable) stops the job two
//! heartbeats before the lease could expire, so the job never runs on two workers at once.
//!
//! On shutdown a worker drops its job and puts it back on the queue without counting the
//! attempt. A worker that dies with its process leaves its lease to expire: the next server to
//! start on the database (or the reaper of another one) requeues the job with the attempt
//! counted, or fails it past its attempt limit.

use super::spec;
use super::{JobHub, failure_of};
use crate::error::Error;
use crate::proto;
use crate::store::{ClaimedJob, Heartbeat, JobOutcome, Lease, now_rfc3339};
use crate::tenant::Caller;
use crate::work::Work;
use prost::Message;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tonic::{Code, Status};

/// How long an idle worker sleeps before looking at the queue again without being woken
/// (jobs queued by another server on the same database, or requeued by the reaper).
const IDLE_POLL: Duration = Duration::from_millis(500);
/// How often a running job's progress is looked at (and, when it changed, stored at most
/// every [`PROGRESS_WRITE`]).
const PROGRESS_TICK: Duration = Duration::from_millis(100);
const PROGRESS_WRITE: Duration = Duration::from_millis(400);
/// How long a cancelled job's code may take to stop by itself before it is abandoned.
pub const CANCEL_GRACE: Duration = Duration::from_millis(600);

/// Starts `config.workers` workers and the reaper; they stop when `shutdown` turns true.
pub fn spawn(hub: Arc<JobHub>, shutdown: watch::Receiver<bool>) -> Vec<JoinHandle<()>> {
    let mut tasks: Vec<JoinHandle<()>> = (0..hub.config.workers.max(1))
        .map(|n| tokio::spawn(worker(hub.clone(), n, shutdown.clone())))
        .collect();
    tasks.push(tokio::spawn(reaper(hub, shutdown)));
    tasks
}

async fn worker(hub: Arc<JobHub>, n: usize, mut shutdown: watch::Receiver<bool>) {
    let owner = format!("{}/{n}", hub.owner_prefix);
    loop {
        if *shutdown.borrow() {
            return;
        }
        // Listen before looking, so a job queued between the two is not missed.
        let woken = hub.wake.notified();
        tokio::pin!(woken);
        woken.as_mut().enable();
        let lease_ms = hub.config.lease.as_millis() as i64;
        match hub
            .store
            .claim_job(&owner, hub.store.now_ms(), lease_ms, &now_rfc3339())
            .await
        {
            Ok(Some(job)) => run_claimed(&hub, &owner, job, &mut shutdown).await,
            Ok(None) => {
                tokio::select! {
                    () = &mut woken => {}
                    () = tokio::time::sleep(IDLE_POLL) => {}
                    _ = shutdown.changed() => {}
                }
            }
            Err(e) => {
                tracing::warn!(error = %e, "could not claim a job; retrying");
                tokio::time::sleep(IDLE_POLL).await;
            }
        }
    }
}

/// How the loop around a running job ended.
enum Ending {
    Done(Result<spec::JobOutput, Status>),
    /// The lease moved on: write nothing.
    LeaseLost,
    /// The server is stopping: back to the queue.
    Interrupted,
}

async fn run_claimed(
    hub: &Arc<JobHub>,
    owner: &str,
    job: ClaimedJob,
    shutdown: &mut watch::Receiver<bool>,
) {
    let id = job.id.clone();
    tracing::info!(%id, kind = %job.kind, attempt = job.attempt, "job started");
    let started = Instant::now();
    let work = Work::tracked();
    hub.running().insert(id.clone(), work.clone());
    hub.changed(&id);
    let lease = Lease {
        job_id: &id,
        owner,
        attempt: job.attempt,
    };
    let lease_ms = hub.config.lease.as_millis() as i64;

    let exec = {
        let hub = hub.clone();
        let work = work.clone();
        let spec = job.spec.clone();
        // A job runs with its tenant's data; its submitter could write (Submit writes).
        let caller = Caller {
            tenant: job.tenant.clone(),
            read_only: false,
        };
        async move {
            let spec = proto::JobSpec::decode(&spec[..]).map_err(|e| {
                Status::internal(format!("the stored job spec does not decode: {e}"))
            })?;
            spec::execute(&hub, &caller, spec, work).await
        }
    };
    tokio::pin!(exec);
    let mut tick = tokio::time::interval(PROGRESS_TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last_write = Instant::now();
    let mut written_version = 0u64;
    let mut cancelled_at: Option<Instant> = None;
    // When the lease was last known to hold (the claim, then each renewal that succeeded).
    let mut renewed_at = Instant::now();
    let ending = loop {
        tokio::select! {
            r = &mut exec => break Ending::Done(r),
            _ = tick.tick() => {
                let latest = work.latest();
                let version = latest.as_ref().map_or(0, |r| r.version);
                let due = last_write.elapsed() >= hub.config.heartbeat
                    || (version != written_version && last_write.elapsed() >= PROGRESS_WRITE);
                if due {
                    let (fraction, message) = latest
                        .map(|r| (r.fraction, r.message))
                        .unwrap_or((0.0, "started".into()));
                    // A database cut off by the network (no reset, only silence) leaves the
                    // call waiting on TCP retransmits for minutes: bound it by the heartbeat
                    // interval, so that the lease check below still runs in time.
                    let beat = hub.store.heartbeat_job(lease, hub.store.now_ms(), lease_ms, fraction, &message);
                    let beat = tokio::time::timeout(hub.config.heartbeat, beat).await.unwrap_or_else(|_| {
                        Err(Error::Internal("no answer from the database in time".into()))
                    });
                    match beat {
                        Ok(Heartbeat::Held { cancel_requested }) => {
                            renewed_at = Instant::now();
                            if cancel_requested {
                                work.cancel();
                            }
                        }
                        Ok(Heartbeat::Lost) => {
                            work.cancel();
                            break Ending::LeaseLost;
                        }
                        Err(e) => {
                            tracing::warn!(%id, error = %e, "job heartbeat failed");
                            // Unrenewed, the lease may expire and the job go to another worker:
                            // stop two heartbeats before that can happen, so it never runs
                            // twice at once.
                            if renewed_at.elapsed() + 2 * hub.config.heartbeat >= hub.config.lease {
                                tracing::warn!(%id, "the job's lease could not be renewed; stopping the job before the lease can expire");
                                work.cancel();
                                break Ending::LeaseLost;
                            }
                        }
                    }
                    last_write = Instant::now();
                    written_version = version;
                    hub.changed(&id);
                }
                if work.is_cancelled() {
                    let at = *cancelled_at.get_or_insert_with(Instant::now);
                    if at.elapsed() >= CANCEL_GRACE {
                        tracing::warn!(%id, "a cancelled job did not stop by itself; abandoning it");
                        break Ending::Done(Err(Error::Cancelled.into()));
                    }
                }
            }
            _ = shutdown.changed() => {
                work.cancel();
                break Ending::Interrupted;
            }
        }
    };
    hub.running().remove(&id);
    match ending {
        Ending::LeaseLost => {
            tracing::warn!(%id, "job lease lost (the job was given to another worker); its result is dropped");
        }
        Ending::Interrupted => match hub.store.release_job(lease, hub.store.now_ms()).await {
            Ok(true) => tracing::info!(%id, "job returned to the queue at shutdown"),
            Ok(false) => tracing::warn!(%id, "job lease lost before it could be returned"),
            Err(e) => {
                tracing::warn!(%id, error = %e, "could not return the job; its lease will expire")
            }
        },
        Ending::Done(result) => {
            let outcome = match result {
                Ok(out) => JobOutcome::Finished {
                    result_id: out.result_id,
                    result_json: out.result_json,
                },
                Err(s) if s.code() == Code::Cancelled && work.is_cancelled() => {
                    JobOutcome::Cancelled
                }
                Err(s) => {
                    let (error, code) = failure_of(&s);
                    JobOutcome::Failed { error, code }
                }
            };
            let state = match &outcome {
                JobOutcome::Finished { .. } => "finished",
                JobOutcome::Failed { .. } => "failed",
                JobOutcome::Cancelled => "cancelled",
            };
            let stored = hub
                .store
                .finish_job(lease, &outcome, hub.store.now_ms(), &now_rfc3339())
                .await;
            if let (Ok(true), Some(metrics)) = (&stored, hub.metrics.get()) {
                metrics.record_job(&job.kind, state, started.elapsed());
            }
            match stored {
                Ok(true) => tracing::info!(
                    %id,
                    state,
                    seconds = started.elapsed().as_secs_f64(),
                    "job ended"
                ),
                Ok(false) => tracing::warn!(%id, "job lease lost; its result is dropped"),
                Err(e) => {
                    tracing::error!(%id, error = %e, "could not store the job's result; its lease will expire and it runs again")
                }
            }
        }
    }
    hub.changed(&id);
}

/// Requeues jobs whose lease expired (their worker stalled or its server died), every half
/// lease.
async fn reaper(hub: Arc<JobHub>, mut shutdown: watch::Receiver<bool>) {
    let period = (hub.config.lease / 2).max(Duration::from_millis(100));
    loop {
        tokio::select! {
            () = tokio::time::sleep(period) => {}
            _ = shutdown.changed() => return,
        }
        match hub
            .store
            .requeue_expired_jobs(hub.store.now_ms(), &now_rfc3339())
            .await
        {
            Ok(moved) if !moved.is_empty() => {
                moved.log("jobs whose lease expired were moved");
                for id in moved.ids() {
                    hub.changed(id);
                }
                hub.wake.notify_waiters();
            }
            Ok(_) => {}
            Err(e) => tracing::warn!(error = %e, "lease sweep failed"),
        }
    }
}
