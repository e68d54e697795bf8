//! `JobService.Watch`: the current state of each watched job, then every change, until all of
//! them have ended.
//!
//! Changes are read from the store, so the stream shows what any server did to the job (and a
//! restarted server replays the state the jobs are in). A change made on this server wakes the
//! stream at once; otherwise it looks every [`POLL`].

use super::{JobHub, MAX_JOBS_PER_REQUEST, job_to_proto};
use crate::error::Error;
use crate::ids::JobId;
use crate::proto::{self, JobEventType};
use crate::store::{JobRecord, JobState};
use crate::tenant::Tenant;
use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{broadcast, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tonic::Status;

/// How often a watch reads the store without being woken.
const POLL: Duration = Duration::from_millis(500);
/// Reads at most this often, however many changes wake it.
const MIN_GAP: Duration = Duration::from_millis(50);

/// The events that lead from `prev` (what the watcher last saw; `None` at the start) to
/// `cur`.
pub fn events_between(prev: Option<&JobRecord>, cur: &JobRecord) -> Vec<JobEventType> {
    let of_state = |s: JobState| match s {
        JobState::Queued => JobEventType::Queued,
        JobState::Running => JobEventType::Started,
        JobState::Finished => JobEventType::Finished,
        JobState::Failed => JobEventType::Failed,
        JobState::Cancelled => JobEventType::Cancelled,
    };
    let Some(prev) = prev else {
        return vec![of_state(cur.state)];
    };
    // An attempt began since the last look (it may also have ended since).
    let restarted = cur.attempts > prev.attempts;
    if prev.state == cur.state {
        return match cur.state {
            JobState::Running if restarted => vec![JobEventType::Started],
            JobState::Running if cur.progress != prev.progress || cur.message != prev.message => {
                vec![JobEventType::Progress]
            }
            JobState::Queued if restarted => vec![JobEventType::Started, JobEventType::Queued],
            _ => Vec::new(),
        };
    }
    let mut events = Vec::with_capacity(2);
    if restarted && cur.state != JobState::Running {
        events.push(JobEventType::Started);
    }
    events.push(of_state(cur.state));
    events
}

fn parse_ids(raw: Vec<String>) -> Result<Vec<String>, Error> {
    if raw.is_empty() || raw.len() > MAX_JOBS_PER_REQUEST {
        return Err(Error::invalid(
            "ids",
            format!(
                "give 1 to {MAX_JOBS_PER_REQUEST} job ids, got {}",
                raw.len()
            ),
        ));
    }
    let mut seen = HashSet::new();
    let mut ids = Vec::with_capacity(raw.len());
    for (i, id) in raw.into_iter().enumerate() {
        JobId::parse(&id, &format!("ids[{i}]"))?;
        if seen.insert(id.clone()) {
            ids.push(id);
        }
    }
    Ok(ids)
}

/// Validates the ids (every one must exist: NOT_FOUND otherwise) and starts the stream.
pub async fn watch(
    hub: Arc<JobHub>,
    tenant: Tenant,
    raw_ids: Vec<String>,
) -> Result<ReceiverStream<Result<proto::JobEvent, Status>>, Error> {
    let ids = parse_ids(raw_ids)?;
    // Subscribe before the first read, so no change falls between the two.
    let mut changes = hub.changes.subscribe();
    let first = hub.store.jobs_by_ids(&tenant, &ids).await?;
    if first.len() < ids.len() {
        let found: HashSet<&str> = first.iter().map(|r| r.id.as_str()).collect();
        let missing = ids.iter().find(|id| !found.contains(id.as_str()));
        return Err(Error::not_found(
            "job",
            missing.cloned().unwrap_or_default(),
        ));
    }
    let order: HashMap<String, usize> = ids
        .iter()
        .enumerate()
        .map(|(i, id)| (id.clone(), i))
        .collect();
    let (tx, rx) = mpsc::channel(256);
    tokio::spawn(async move {
        let mut seen: HashMap<String, JobRecord> = HashMap::new();
        let mut current = first;
        current.sort_by_key(|r| order[&r.id]);
        loop {
            for cur in &current {
                for kind in events_between(seen.get(&cur.id), cur) {
                    let event = proto::JobEvent {
                        r#type: kind as i32,
                        job: Some(job_to_proto(cur, false)),
                    };
                    if tx.send(Ok(event)).await.is_err() {
                        return; // the client went away
                    }
                }
                seen.insert(cur.id.clone(), cur.clone());
            }
            let open: Vec<String> = ids
                .iter()
                .filter(|id| seen.get(*id).is_none_or(|r| !r.state.is_terminal()))
                .cloned()
                .collect();
            if open.is_empty() {
                return;
            }
            let watched: HashSet<&str> = open.iter().map(String::as_str).collect();
            // Wait for a change to one of them (or the poll). What changed here is read again;
            // at the poll, or when changes were missed, all of them are (another server may
            // have moved them).
            let mut dirty: HashSet<String> = HashSet::new();
            let mut read_all = false;
            let woke = tokio::time::timeout(POLL, async {
                loop {
                    match changes.recv().await {
                        Ok(id) if watched.contains(id.as_str()) => return Some(id),
                        Ok(_) => {}
                        Err(broadcast::error::RecvError::Lagged(_)) => return None,
                        Err(broadcast::error::RecvError::Closed) => {
                            std::future::pending::<()>().await
                        }
                    }
                }
            });
            tokio::select! {
                woke = woke => match woke {
                    Ok(Some(id)) => { dirty.insert(id); }
                    Ok(None) | Err(_) => read_all = true,
                },
                () = tx.closed() => return,
            }
            tokio::time::sleep(MIN_GAP).await;
            loop {
                match changes.try_recv() {
                    Ok(id) => {
                        if watched.contains(id.as_str()) {
                            dirty.insert(id);
                        }
                    }
                    Err(broadcast::error::TryRecvError::Lagged(_)) => read_all = true,
                    Err(_) => break,
                }
            }
            let to_read: Vec<String> = if read_all {
                open
            } else {
                open.into_iter().filter(|id| dirty.contains(id)).collect()
            };
            current = match hub.store.jobs_by_ids(&tenant, &to_read).await {
                Ok(mut records) => {
                    records.sort_by_key(|r| order[&r.id]);
                    records
                }
                Err(e) => {
                    let _ = tx.send(Err(Status::from(e))).await;
                    return;
                }
            };
        }
    });
    Ok(ReceiverStream::new(rx))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(state: JobState, attempts: u32, progress: f64) -> JobRecord {
        JobRecord {
            seq: 1,
            id: "job_x".into(),
            kind: "sweep".into(),
            spec: Vec::new(),
            state,
            attempts,
            max_attempts: 3,
            progress,
            message: String::new(),
            cancel_requested: false,
            lease_owner: None,
            result_id: None,
            result_json: None,
            error: None,
            error_code: None,
            created_at: String::new(),
            started_at: None,
            finished_at: None,
            revision: 0,
        }
    }

    use JobEventType as E;
    use JobState as S;

    #[test]
    fn the_first_look_replays_the_state() {
        for (state, event) in [
            (S::Queued, E::Queued),
            (S::Running, E::Started),
            (S::Finished, E::Finished),
            (S::Failed, E::Failed),
            (S::Cancelled, E::Cancelled),
        ] {
            assert_eq!(events_between(None, &job(state, 1, 0.0)), vec![event]);
        }
    }

    #[test]
    fn changes_become_events_and_missed_starts_are_filled_in() {
        let queued = job(S::Queued, 0, 0.0);
        let running = job(S::Running, 1, 0.0);
        let halfway = job(S::Running, 1, 0.5);
        assert_eq!(events_between(Some(&queued), &running), vec![E::Started]);
        assert_eq!(events_between(Some(&running), &halfway), vec![E::Progress]);
        assert_eq!(events_between(Some(&halfway), &halfway), vec![]);
        assert_eq!(
            events_between(Some(&halfway), &job(S::Finished, 1, 1.0)),
            vec![E::Finished]
        );
        // Queued to finished between two looks: it started on the way.
        assert_eq!(
            events_between(Some(&queued), &job(S::Finished, 1, 1.0)),
            vec![E::Started, E::Finished]
        );
        assert_eq!(
            events_between(Some(&queued), &job(S::Failed, 1, 0.0)),
            vec![E::Started, E::Failed]
        );
        // A queued job cancelled before it started.
        assert_eq!(
            events_between(Some(&queued), &job(S::Cancelled, 0, 0.0)),
            vec![E::Cancelled]
        );
        // Its server died and it went back on the queue; then it started again elsewhere.
        assert_eq!(
            events_between(Some(&running), &job(S::Queued, 1, 0.0)),
            vec![E::Queued]
        );
        assert_eq!(
            events_between(Some(&running), &job(S::Running, 2, 0.0)),
            vec![E::Started]
        );
        // Queued, then (unseen) started and requeued: the start is filled in.
        assert_eq!(
            events_between(Some(&queued), &job(S::Queued, 1, 0.0)),
            vec![E::Started, E::Queued]
        );
    }
}
