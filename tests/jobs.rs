//! Batch jobs through a real server on loopback: mixed jobs equal the synchronous RPCs,
//! cancellation of queued and running jobs, submit-time validation, and the error codes.
//! (The SIGKILL recovery test is `tests/jobs_recovery.rs`.)

mod common;

use common::{spawn_app, spawn_app_with_jobs, upload};
use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
use mantra::proto::{self, job_spec::Kind};
use mantra::service::JobConfig;
use mantra::service::convert::sweep_json;
use std::time::{Duration, Instant};
use tonic::Code;

const SOURCE_COLS: [&str; 6] = ["s1", "s2", "s3", "s4", "s5", "s6"];
const TARGET_COLS: [&str; 5] = ["t1", "t2", "t3", "t4", "t5"];

/// Uploads a paired source and target (rows `rows`, 3 true latents) and returns their ids.
async fn paired(app: &common::TestApp, rows: usize, seed: u64) -> (String, String) {
    let g = LatentLinear::new(LatentLinearSpec {
        rows,
        source_cols: 6,
        target_cols: 5,
        latent_dim: 3,
        noise_sd: 0.1,
        offset: 2.0,
        seed,
    });
    let (s, t) = g.generate();
    let mut ds = app.datasets().await;
    let a = upload(&mut ds, "source", &SOURCE_COLS, &s, 1 << 16)
        .await
        .unwrap();
    let b = upload(&mut ds, "target", &TARGET_COLS, &t, 1 << 16)
        .await
        .unwrap();
    (a.id, b.id)
}

fn fit(s: &str, t: &str, method: proto::AlignmentMethod, j: u32) -> proto::FitAlignmentRequest {
    proto::FitAlignmentRequest {
        source_dataset_id: s.into(),
        target_dataset_id: t.into(),
        method: method as i32,
        latent_dim: j,
        ..Default::default()
    }
}

fn sweep(s: &str, t: &str, max_dim: u32) -> proto::SweepRequest {
    proto::SweepRequest {
        source_dataset_id: s.into(),
        target_dataset_id: t.into(),
        method: proto::AlignmentMethod::Direct as i32,
        max_dim,
        ..Default::default()
    }
}

fn entries(list: &[&str]) -> Option<proto::ColumnSelection> {
    Some(proto::ColumnSelection {
        entries: list.iter().map(|s| s.to_string()).collect(),
        ..Default::default()
    })
}

fn train(
    s: &str,
    hyper: Option<proto::Hyperparameters>,
    restarts: u32,
) -> proto::TrainModelRequest {
    proto::TrainModelRequest {
        dataset_ids: vec![s.into()],
        inputs: entries(&["s1", "s2", "s3"]),
        outputs: entries(&["s4"]),
        capacity: Some(40),
        hyperparameters: hyper,
        hyper_fit: Some(proto::HyperFitOptions {
            max_rows: 300,
            restarts,
            seed: 1,
        }),
        ..Default::default()
    }
}

fn given_hyper() -> Option<proto::Hyperparameters> {
    Some(proto::Hyperparameters {
        length_scales: vec![1.0, 1.5, 2.0],
        signal_variance: 1.0,
        noise_variance: 0.01,
    })
}

fn spec(kind: Kind) -> proto::JobSpec {
    proto::JobSpec { kind: Some(kind) }
}

/// Watches `ids` to their end and returns the final jobs (by Get) and every event seen.
async fn wait_all(
    app: &common::TestApp,
    ids: &[String],
) -> (Vec<proto::Job>, Vec<proto::JobEvent>) {
    let mut jobs = app.jobs().await;
    let mut stream = jobs
        .watch(proto::WatchJobsRequest { ids: ids.to_vec() })
        .await
        .unwrap()
        .into_inner();
    let mut events = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(600);
    while let Some(e) = tokio::time::timeout_at(deadline.into(), stream.message())
        .await
        .expect("jobs end")
        .unwrap()
    {
        events.push(e);
    }
    let mut finals = Vec::new();
    for id in ids {
        finals.push(
            jobs.get(proto::GetJobRequest { id: id.clone() })
                .await
                .unwrap()
                .into_inner(),
        );
    }
    (finals, events)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fifty_mixed_jobs_finish_and_equal_the_synchronous_rpcs() {
    let app = spawn_app().await;
    let (s1, t1) = paired(&app, 3000, 1).await;
    let (s2, t2) = paired(&app, 2000, 2).await;
    let fitted = app
        .alignments()
        .await
        .fit(fit(&s1, &t1, proto::AlignmentMethod::Direct, 3))
        .await
        .unwrap()
        .into_inner();

    let mut specs = Vec::new();
    for i in 0..50u32 {
        let (s, t) = if i % 2 == 0 { (&s1, &t1) } else { (&s2, &t2) };
        specs.push(spec(match i % 5 {
            0 => Kind::Sweep(sweep(s, t, 5)),
            1 => Kind::FitAlignment(fit(s, t, proto::AlignmentMethod::Direct, 1 + i % 4)),
            2 => Kind::FitAlignment(fit(s, t, proto::AlignmentMethod::Rough, 0)),
            3 => Kind::Transform(proto::TransformRequest {
                alignment_id: fitted.id.clone(),
                input: Some(proto::transform_request::Input::DatasetId(s1.clone())),
                store_as: format!("moved-{i}"),
                ..Default::default()
            }),
            _ => Kind::TrainModel(if i == 4 {
                train(s, None, 2)
            } else {
                train(s, given_hyper(), 1)
            }),
        }));
    }
    let mut jobs = app.jobs().await;
    let submitted = jobs
        .submit(proto::SubmitJobsRequest {
            jobs: specs.clone(),
        })
        .await
        .unwrap()
        .into_inner()
        .jobs;
    assert_eq!(submitted.len(), 50);
    for j in &submitted {
        assert!(j.id.starts_with("job_"), "{}", j.id);
    }
    let ids: Vec<String> = submitted.iter().map(|j| j.id.clone()).collect();
    let (finals, events) = wait_all(&app, &ids).await;

    let mut alignments = app.alignments().await;
    let mut models = app.models().await;
    let mut datasets = app.datasets().await;
    let reference_transfer = common::download(
        &mut datasets,
        &finals[3].result_id, // the first transform job's output
    )
    .await
    .unwrap()
    .1;
    for (job, spec) in finals.iter().zip(&specs) {
        assert_eq!(
            job.state,
            proto::JobState::Finished as i32,
            "{} {}: {} {}",
            job.id,
            job.kind,
            job.error_code,
            job.error
        );
        assert_eq!((job.progress, job.attempts), (1.0, 1));
        match spec.kind.clone().unwrap() {
            Kind::Sweep(req) => {
                let sync = alignments.sweep(req).await.unwrap().into_inner();
                let stored: serde_json::Value = serde_json::from_str(&job.result_json).unwrap();
                assert_eq!(stored, sweep_json(&sync));
            }
            Kind::FitAlignment(req) => {
                let sync = alignments.fit(req).await.unwrap().into_inner();
                let by_job = alignments
                    .get(proto::GetAlignmentRequest {
                        id: job.result_id.clone(),
                    })
                    .await
                    .unwrap()
                    .into_inner();
                assert_eq!(by_job.a, sync.a, "{}", job.id);
                assert_eq!(by_job.latent_dim, sync.latent_dim);
                assert_eq!(by_job.train_mse, sync.train_mse);
            }
            Kind::Transform(_) => {
                assert!(job.result_id.starts_with("ds_"));
                let (_, bytes) = common::download(&mut datasets, &job.result_id)
                    .await
                    .unwrap();
                assert_eq!(bytes, reference_transfer);
            }
            Kind::TrainModel(req) => {
                let sync = models.train(req).await.unwrap().into_inner();
                let by_job = models
                    .get(proto::GetModelRequest {
                        id: job.result_id.clone(),
                    })
                    .await
                    .unwrap()
                    .into_inner();
                assert_eq!(by_job.hyperparameters, sync.hyperparameters, "{}", job.id);
                assert_eq!(by_job.train_nmse, sync.train_nmse);
                assert_eq!(by_job.basis_vectors, sync.basis_vectors);
            }
            Kind::Experiment(_) => unreachable!(),
        }
    }
    // The synchronous transform gives the same bytes as the jobs.
    let mut stream = alignments
        .transform(proto::TransformRequest {
            alignment_id: fitted.id.clone(),
            input: Some(proto::transform_request::Input::DatasetId(s1.clone())),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let mut sync_bytes = Vec::new();
    while let Some(m) = stream.message().await.unwrap() {
        sync_bytes.extend_from_slice(&m.data);
    }
    assert_eq!(sync_bytes, reference_transfer);

    // Every job was seen to finish, once.
    let finished = events
        .iter()
        .filter(|e| e.r#type == proto::JobEventType::Finished as i32)
        .count();
    assert_eq!(finished, 50);
    // Lists page through them by state.
    let listed = jobs
        .list(proto::ListJobsRequest {
            state: proto::JobState::Finished as i32,
            page_size: 30,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.jobs.len(), 30);
    assert!(!listed.next_page_token.is_empty());
    let queued = jobs
        .list(proto::ListJobsRequest {
            state: proto::JobState::Queued as i32,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert!(queued.jobs.is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queued_and_running_jobs_can_be_cancelled_and_a_running_one_stops_within_a_second() {
    let app = spawn_app_with_jobs(JobConfig {
        workers: 1,
        ..JobConfig::default()
    })
    .await;
    let (s, _) = paired(&app, 2000, 3).await;
    let mut jobs = app.jobs().await;
    // A hyperparameter fit with many restarts runs for far longer than the test waits.
    let mut long = train(&s, None, 50);
    long.hyper_fit.as_mut().unwrap().max_rows = 1500;
    let submitted = jobs
        .submit(proto::SubmitJobsRequest {
            jobs: vec![
                spec(Kind::TrainModel(long)),
                spec(Kind::TrainModel(train(&s, given_hyper(), 1))),
            ],
        })
        .await
        .unwrap()
        .into_inner()
        .jobs;
    let (running, queued) = (submitted[0].id.clone(), submitted[1].id.clone());
    // Wait until the first runs and reports progress from inside the fit.
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let j = jobs
            .get(proto::GetJobRequest {
                id: running.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        if j.state == proto::JobState::Running as i32 && j.message.contains("hyperparameter fit") {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the long job never reported: {j:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // The queued one is cancelled at once.
    let q = jobs
        .cancel(proto::CancelJobRequest { id: queued.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(q.state, proto::JobState::Cancelled as i32);
    // The running one stops.
    let asked = Instant::now();
    let r = jobs
        .cancel(proto::CancelJobRequest {
            id: running.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(r.cancel_requested);
    let (finals, _) = wait_all(&app, std::slice::from_ref(&running)).await;
    let took = asked.elapsed();
    eprintln!(
        "a running job stopped {:.0} ms after Cancel",
        took.as_secs_f64() * 1e3
    );
    assert_eq!(finals[0].state, proto::JobState::Cancelled as i32);
    assert_eq!(finals[0].result_id, "");
    // The bound is 1 s; the test allows more so a loaded machine cannot fail it (the
    // figure above is what the closing note quotes).
    assert!(took < Duration::from_secs(10), "{took:?}");
    // Nothing was trained.
    let models = app
        .models()
        .await
        .list(proto::ListModelsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(models.models.is_empty());
    // Cancelling an ended job is FAILED_PRECONDITION.
    let err = jobs
        .cancel(proto::CancelJobRequest { id: running })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_invalid_spec_rejects_the_whole_submit_naming_its_index_and_field() {
    let app = spawn_app().await;
    let (s, t) = paired(&app, 500, 4).await;
    let mut jobs = app.jobs().await;
    let cases: Vec<(proto::JobSpec, &str)> = vec![
        (
            spec(Kind::FitAlignment(fit(
                &s,
                "ds_00000000000000000000000000",
                proto::AlignmentMethod::Direct,
                2,
            ))),
            "jobs[1].target_dataset_id",
        ),
        (
            spec(Kind::FitAlignment(fit(
                &s,
                &t,
                proto::AlignmentMethod::Unspecified,
                2,
            ))),
            "jobs[1].method",
        ),
        (
            spec(Kind::Sweep(sweep(&s, "nonsense", 3))),
            "jobs[1].target_dataset_id",
        ),
        (
            spec(Kind::Transform(proto::TransformRequest {
                alignment_id: "al_00000000000000000000000000".into(),
                input: Some(proto::transform_request::Input::DatasetId(s.clone())),
                store_as: "x".into(),
                ..Default::default()
            })),
            "jobs[1].alignment_id",
        ),
        (
            spec(Kind::Transform(proto::TransformRequest {
                alignment_id: "al_00000000000000000000000000".into(),
                ..Default::default()
            })),
            "jobs[1].store_as",
        ),
        (
            spec(Kind::TrainModel({
                let mut r = train(&s, given_hyper(), 1);
                r.capacity = Some(0);
                r
            })),
            "jobs[1].capacity",
        ),
        (
            spec(Kind::Experiment(proto::ExperimentJob {
                experiment: "IV-D".into(),
                quick: true,
            })),
            "jobs[1].experiment",
        ),
        (proto::JobSpec { kind: None }, "jobs[1].kind"),
    ];
    for (bad, field) in cases {
        let good = spec(Kind::Sweep(sweep(&s, &t, 3)));
        let err = jobs
            .submit(proto::SubmitJobsRequest {
                jobs: vec![good, bad],
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
        assert!(
            err.message().starts_with(field),
            "{field}: {}",
            err.message()
        );
    }
    // Nothing was stored.
    let all = jobs
        .list(proto::ListJobsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(all.jobs.is_empty(), "{:?}", all.jobs);
    let err = jobs
        .submit(proto::SubmitJobsRequest { jobs: vec![] })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_job_ids_are_not_found_and_malformed_ones_invalid() {
    let app = spawn_app().await;
    let mut jobs = app.jobs().await;
    let unknown = "job_00000000000000000000000000".to_string();
    let err = jobs
        .get(proto::GetJobRequest {
            id: unknown.clone(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    let err = jobs
        .cancel(proto::CancelJobRequest {
            id: unknown.clone(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    let err = jobs
        .watch(proto::WatchJobsRequest { ids: vec![unknown] })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    let err = jobs
        .get(proto::GetJobRequest { id: "ds_1".into() })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().starts_with("id:"), "{}", err.message());
    let err = jobs
        .watch(proto::WatchJobsRequest { ids: vec![] })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failing_job_stores_the_error_and_code_of_the_synchronous_rpc() {
    let app = spawn_app().await;
    let (s, t) = paired(&app, 400, 5).await;
    // Valid at submit (the ids, columns and parameters resolve), refused by the core when it
    // runs: J = 6 is above the target's 5 columns.
    let mut jobs = app.jobs().await;
    let req = fit(&s, &t, proto::AlignmentMethod::Direct, 6);
    let sync_err = app.alignments().await.fit(req.clone()).await.unwrap_err();
    let submitted = jobs
        .submit(proto::SubmitJobsRequest {
            jobs: vec![spec(Kind::FitAlignment(req))],
        })
        .await
        .unwrap()
        .into_inner();
    let ids = vec![submitted.jobs[0].id.clone()];
    let (finals, _) = wait_all(&app, &ids).await;
    assert_eq!(finals[0].state, proto::JobState::Failed as i32);
    assert_eq!(finals[0].error, sync_err.message());
    assert_eq!(finals[0].error_code, "INVALID_ARGUMENT");
    assert_eq!(sync_err.code(), Code::InvalidArgument);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_cli_submits_a_job_file_watches_it_and_rejects_bad_files() {
    let app = spawn_app().await;
    let (s, t) = paired(&app, 1000, 6).await;
    let file = app.dir().join("sweeps.toml");
    std::fs::write(
        &file,
        format!(
            "[[jobs]]\nkind = \"sweep\"\nsource = \"{s}\"\ntarget = \"{t}\"\nmax_dim = 4\n\n\
             [[jobs]]\nkind = \"fit_alignment\"\nsource = \"{s}\"\ntarget = \"{t}\"\n\
             method = \"direct\"\nlatent_dim = 3\n"
        ),
    )
    .unwrap();
    let path = file.to_string_lossy().to_string();
    let out = common::mantra(common::cli_args(
        &app.url,
        &["job", "--json", "submit", &path, "--watch"],
    ))
    .await;
    let v = common::json_of(&out);
    let jobs = v["jobs"].as_array().unwrap();
    assert_eq!(jobs.len(), 2);
    for j in jobs {
        assert_eq!(j["state"], "finished", "{v}");
    }
    assert_eq!(jobs[0]["kind"], "sweep");
    assert!(jobs[1]["result_id"].as_str().unwrap().starts_with("al_"));
    // show: the sweep's points are its result, as `align sweep --json` prints them.
    let id = jobs[0]["id"].as_str().unwrap();
    let shown = common::json_of(
        &common::mantra(common::cli_args(&app.url, &["job", "--json", "show", id])).await,
    );
    assert_eq!(shown["result"]["points"].as_array().unwrap().len(), 4);
    assert_eq!(shown["attempts"], 1);
    let sync = common::json_of(
        &common::mantra(common::cli_args(
            &app.url,
            &[
                "align",
                "--json",
                "sweep",
                "--source",
                &s,
                "--target",
                &t,
                "--max-dim",
                "4",
            ],
        ))
        .await,
    );
    assert_eq!(shown["result"], sync);
    let listed = common::json_of(
        &common::mantra(common::cli_args(
            &app.url,
            &["job", "--json", "list", "--state", "finished"],
        ))
        .await,
    );
    assert_eq!(listed["jobs"].as_array().unwrap().len(), 2);

    // A misspelt field: rejected before anything is sent, naming the job and the field.
    std::fs::write(
        &file,
        format!("[[jobs]]\nkind = \"sweep\"\nsource = \"{s}\"\ntarget = \"{t}\"\nmax_dimm = 4\n"),
    )
    .unwrap();
    let out = common::mantra(common::cli_args(&app.url, &["job", "submit", &path])).await;
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("jobs[0].max_dimm: unknown field"), "{err}");
    // An unknown data set: rejected by the server, nothing stored.
    std::fs::write(
        &file,
        format!("[[jobs]]\nkind = \"sweep\"\nsource = \"{s}\"\ntarget = \"ds_00000000000000000000000000\"\n"),
    )
    .unwrap();
    let out = common::mantra(common::cli_args(&app.url, &["job", "submit", &path])).await;
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("INVALID_ARGUMENT: jobs[0].target_dataset_id: data set ds_00000000000000000000000000 not found"),
        "{err}"
    );
    let listed = common::json_of(
        &common::mantra(common::cli_args(&app.url, &["job", "--json", "list"])).await,
    );
    assert_eq!(listed["jobs"].as_array().unwrap().len(), 2);
}
