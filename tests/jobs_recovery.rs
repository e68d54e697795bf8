//! A server killed with SIGKILL while jobs run loses none of them: the real binary is started
//! on a temporary SQLite file, killed mid-run, and started again on the same file. Every job
//! ends finished; the ones that were running were requeued with their attempt counted; no two
//! attempts of a job overlapped; Watch on the new server replays the current state. A job
//! past its attempt limit fails with the reason.

mod common;

use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
use mantra::proto::job_service_client::JobServiceClient;
use mantra::proto::{self, job_spec::Kind};
use mantra::store::{ATTEMPTS_EXHAUSTED, Store};
use std::collections::HashMap;
use std::time::{Duration, Instant};
use tonic::transport::Channel;

use common::{connect_url as connect, serve_binary as serve};

async fn get(jobs: &mut JobServiceClient<Channel>, id: &str) -> proto::Job {
    jobs.get(proto::GetJobRequest { id: id.into() })
        .await
        .unwrap()
        .into_inner()
}

/// Waits until some job of `ids` runs and has reported progress from its work.
async fn until_one_runs(jobs: &mut JobServiceClient<Channel>, ids: &[String]) -> Vec<String> {
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let mut running = Vec::new();
        for id in ids {
            let j = get(jobs, id).await;
            if j.state == proto::JobState::Running as i32 && j.progress > 0.0 {
                running.push(id.clone());
            }
        }
        if !running.is_empty() {
            return running;
        }
        assert!(Instant::now() < deadline, "no job started");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn long_train(dataset: &str) -> proto::JobSpec {
    common::train_job(
        dataset,
        proto::HyperFitOptions {
            max_rows: 800,
            restarts: 4,
            seed: 3,
        },
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sigkilled_server_loses_no_job_and_runs_none_twice_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("mantra.db");
    let (mut first, url) = serve(&db, &dir.path().join("serve1.log"), &["--job-workers", "2"]);
    let channel = connect(&url).await;

    let g = LatentLinear::new(LatentLinearSpec {
        rows: 3000,
        source_cols: 6,
        target_cols: 5,
        latent_dim: 3,
        noise_sd: 0.1,
        offset: 1.0,
        seed: 9,
    });
    let (s, t) = g.generate();
    let mut datasets = proto::dataset_service_client::DatasetServiceClient::new(channel.clone());
    let cols_s = ["s1", "s2", "s3", "s4", "s5", "s6"];
    let cols_t = ["t1", "t2", "t3", "t4", "t5"];
    let sid = common::upload(&mut datasets, "s", &cols_s, &s, 1 << 16)
        .await
        .unwrap()
        .id;
    let tid = common::upload(&mut datasets, "t", &cols_t, &t, 1 << 16)
        .await
        .unwrap()
        .id;

    let mut specs = Vec::new();
    for i in 0..20 {
        specs.push(if i % 4 == 0 {
            long_train(&sid)
        } else {
            proto::JobSpec {
                kind: Some(Kind::Sweep(proto::SweepRequest {
                    source_dataset_id: sid.clone(),
                    target_dataset_id: tid.clone(),
                    method: proto::AlignmentMethod::Direct as i32,
                    max_dim: 5,
                    ..Default::default()
                })),
            }
        });
    }
    let mut jobs = JobServiceClient::new(channel);
    let ids: Vec<String> = jobs
        .submit(proto::SubmitJobsRequest { jobs: specs })
        .await
        .unwrap()
        .into_inner()
        .jobs
        .into_iter()
        .map(|j| j.id)
        .collect();
    let running_at_kill = until_one_runs(&mut jobs, &ids).await;
    first.kill().unwrap(); // SIGKILL
    first.wait().unwrap();

    // The same database, a new process.
    let (mut second, url) = serve(&db, &dir.path().join("serve2.log"), &["--job-workers", "2"]);
    let mut jobs = JobServiceClient::new(connect(&url).await);
    let mut stream = jobs
        .watch(proto::WatchJobsRequest { ids: ids.clone() })
        .await
        .unwrap()
        .into_inner();
    let mut first_event: HashMap<String, proto::JobEvent> = HashMap::new();
    let mut last_state: HashMap<String, i32> = HashMap::new();
    let deadline = Instant::now() + Duration::from_secs(600);
    while let Some(e) = tokio::time::timeout_at(deadline.into(), stream.message())
        .await
        .expect("the jobs end")
        .unwrap()
    {
        let job = e.job.clone().unwrap();
        last_state.insert(job.id.clone(), job.state);
        first_event.entry(job.id.clone()).or_insert(e);
    }
    // The replay: one event per job first, of the type of the state it was in.
    assert_eq!(first_event.len(), 20);
    for e in first_event.values() {
        let state = e.job.as_ref().unwrap().state;
        let expected = match proto::JobState::try_from(state).unwrap() {
            proto::JobState::Queued => proto::JobEventType::Queued,
            proto::JobState::Running => proto::JobEventType::Started,
            proto::JobState::Finished => proto::JobEventType::Finished,
            other => panic!("unexpected state {other:?}"),
        };
        assert_eq!(e.r#type, expected as i32);
    }
    for id in &ids {
        let j = get(&mut jobs, id).await;
        assert_eq!(
            j.state,
            proto::JobState::Finished as i32,
            "{id}: {} {}",
            j.error_code,
            j.error
        );
        assert_eq!(last_state[id], proto::JobState::Finished as i32);
        if running_at_kill.contains(id) {
            assert_eq!(j.attempts, 2, "{id} was running at the kill");
        }
    }
    // None lost, none added.
    let listed = jobs
        .list(proto::ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.jobs.len(), 20);

    // The audit: per job, attempts in order, each ending before the next starts, and exactly
    // one that finished.
    let store = Store::open(&format!("sqlite://{}", db.display()))
        .await
        .unwrap();
    let attempts = store.job_attempts().await.unwrap();
    let mut by_job: HashMap<String, Vec<_>> = HashMap::new();
    for a in attempts {
        by_job.entry(a.0.clone()).or_default().push(a);
    }
    assert_eq!(by_job.len(), 20);
    for (id, list) in &by_job {
        for pair in list.windows(2) {
            let ended = pair[0].4.expect("an earlier attempt has ended");
            assert!(ended <= pair[1].3, "{id}: attempts overlap: {list:?}");
        }
        let finished = list
            .iter()
            .filter(|a| a.5.as_deref() == Some("finished"))
            .count();
        assert_eq!(finished, 1, "{id}: {list:?}");
        if running_at_kill.contains(id) {
            assert_eq!(list[0].5.as_deref(), Some("lease expired"), "{list:?}");
            assert_ne!(list[0].2, list[1].2, "another worker took it over");
        }
    }
    store.close().await;

    // Past the attempt limit: a server that gives jobs one attempt, killed under its job.
    second.kill().unwrap();
    second.wait().unwrap();
    let (mut third, url) = serve(
        &db,
        &dir.path().join("serve3.log"),
        &["--job-attempts", "1"],
    );
    let mut jobs = JobServiceClient::new(connect(&url).await);
    let doomed = jobs
        .submit(proto::SubmitJobsRequest {
            jobs: vec![long_train(&sid)],
        })
        .await
        .unwrap()
        .into_inner()
        .jobs[0]
        .id
        .clone();
    until_one_runs(&mut jobs, std::slice::from_ref(&doomed)).await;
    third.kill().unwrap();
    third.wait().unwrap();
    let (mut fourth, url) = serve(&db, &dir.path().join("serve4.log"), &[]);
    let mut jobs = JobServiceClient::new(connect(&url).await);
    let j = get(&mut jobs, &doomed).await;
    assert_eq!(j.state, proto::JobState::Failed as i32);
    assert_eq!((j.attempts, j.max_attempts), (1, 1));
    assert_eq!(j.error, ATTEMPTS_EXHAUSTED);
    assert_eq!(j.error_code, "ABORTED");
    fourth.kill().unwrap();
    fourth.wait().unwrap();
}
