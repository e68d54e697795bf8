//! Tokens and tenants through a real server on loopback: two tenants cannot see each other's
//! data through any ID-taking RPC or any list; a missing or bad token is UNAUTHENTICATED; a
//! read-only token that writes is PERMISSION_DENIED; health and reflection stay open; an
//! experiment job runs as its tenant.

mod common;

use common::spawn_app_with_config;
use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
use mantra::auth::{new_token, token_file_entry};
use mantra::proto::alignment_service_client::AlignmentServiceClient;
use mantra::proto::dataset_service_client::DatasetServiceClient;
use mantra::proto::job_service_client::JobServiceClient;
use mantra::proto::model_service_client::ModelServiceClient;
use mantra::proto::{self, job_spec::Kind};
use mantra::tenant::Tenant;
use mantra::transport::{ClientChannel, Credentials, with_credentials};
use std::time::{Duration, Instant};
use tonic::{Code, Status};

const SOURCE_COLS: [&str; 6] = ["s1", "s2", "s3", "s4", "s5", "s6"];
const TARGET_COLS: [&str; 5] = ["t1", "t2", "t3", "t4", "t5"];

struct Tokens {
    a: String,
    a_read_only: String,
    b: String,
}

/// A server with a token file of team-a (writer and read-only) and team-b.
async fn tenant_server() -> (common::TestApp, Tokens) {
    let tokens = Tokens {
        a: new_token(),
        a_read_only: new_token(),
        b: new_token(),
    };
    let file = tempfile::NamedTempFile::new().unwrap();
    let team = |t: &str| Tenant::parse(t, "t").unwrap();
    std::fs::write(
        file.path(),
        format!(
            "{}{}{}",
            token_file_entry(&tokens.a, &team("team-a"), false),
            token_file_entry(&tokens.a_read_only, &team("team-a"), true),
            token_file_entry(&tokens.b, &team("team-b"), false),
        ),
    )
    .unwrap();
    let path = file.into_temp_path().keep().unwrap();
    let app = spawn_app_with_config(|c| c.auth_tokens = Some(path)).await;
    (app, tokens)
}

/// The four clients of one caller.
struct As {
    datasets: DatasetServiceClient<ClientChannel>,
    alignments: AlignmentServiceClient<ClientChannel>,
    models: ModelServiceClient<ClientChannel>,
    jobs: JobServiceClient<ClientChannel>,
}

async fn client(app: &common::TestApp, token: Option<&str>) -> As {
    let credentials = match token {
        Some(t) => Credentials::bearer(t).unwrap(),
        None => Credentials::none(),
    };
    let channel = with_credentials(app.channel().await, credentials);
    As {
        datasets: DatasetServiceClient::new(channel.clone()),
        alignments: AlignmentServiceClient::new(channel.clone()),
        models: ModelServiceClient::new(channel.clone()),
        jobs: JobServiceClient::new(channel),
    }
}

fn pair(seed: u64) -> (Vec<f64>, Vec<f64>) {
    LatentLinear::new(LatentLinearSpec {
        rows: 300,
        source_cols: 6,
        target_cols: 5,
        latent_dim: 3,
        noise_sd: 0.1,
        offset: 2.0,
        seed,
    })
    .generate()
}

/// `t, q1` at 100 Hz: something to resample.
fn timed(rows: usize) -> Vec<f64> {
    (0..rows)
        .flat_map(|i| {
            let t = i as f64 / 100.0;
            [t, t.sin()]
        })
        .collect()
}

fn fit_req(s: &str, t: &str) -> proto::FitAlignmentRequest {
    proto::FitAlignmentRequest {
        source_dataset_id: s.into(),
        target_dataset_id: t.into(),
        method: proto::AlignmentMethod::Direct as i32,
        latent_dim: 3,
        ..Default::default()
    }
}

fn train_req(s: &str) -> proto::TrainModelRequest {
    proto::TrainModelRequest {
        dataset_ids: vec![s.into()],
        inputs: Some(proto::ColumnSelection {
            entries: vec!["s1".into(), "s2".into()],
            ..Default::default()
        }),
        outputs: Some(proto::ColumnSelection {
            entries: vec!["s3".into()],
            ..Default::default()
        }),
        capacity: Some(30),
        hyperparameters: Some(proto::Hyperparameters {
            length_scales: vec![1.0, 1.0],
            signal_variance: 1.0,
            noise_variance: 0.01,
        }),
        ..Default::default()
    }
}

fn matrix(rows: u32, cols: u32, values: &[f64]) -> proto::Matrix {
    proto::Matrix {
        rows,
        cols,
        data: mantra::codec::encode_f64s(values),
    }
}

fn sweep_spec(s: &str, t: &str) -> proto::JobSpec {
    proto::JobSpec {
        kind: Some(Kind::Sweep(proto::SweepRequest {
            source_dataset_id: s.into(),
            target_dataset_id: t.into(),
            method: proto::AlignmentMethod::Direct as i32,
            max_dim: 3,
            ..Default::default()
        })),
    }
}

async fn wait_ended(jobs: &mut JobServiceClient<ClientChannel>, id: &str) -> proto::Job {
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let job = jobs
            .get(proto::GetJobRequest { id: id.into() })
            .await
            .unwrap()
            .into_inner();
        if matches!(
            proto::JobState::try_from(job.state),
            Ok(proto::JobState::Finished | proto::JobState::Failed | proto::JobState::Cancelled)
        ) {
            return job;
        }
        assert!(Instant::now() < deadline, "job {id} did not end");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// A refusal for another tenant's `id` must read exactly as for an id that never existed.
#[track_caller]
fn hidden(result: Result<impl std::fmt::Debug, Status>, id: &str, what: &str) {
    let status = match result {
        Ok(v) => panic!("{what}: another tenant's {id} was reachable: {v:?}"),
        Err(s) => s,
    };
    assert!(
        matches!(status.code(), Code::NotFound | Code::InvalidArgument),
        "{what}: {status:?}"
    );
    assert!(
        status.message().contains(id) && status.message().contains("not found"),
        "{what}: {status:?}"
    );
}

/// The same refusal with the id replaced by a never-used one of the same kind.
fn same_as_unknown(a: &Status, a_id: &str, b: &Status, unknown_id: &str) -> bool {
    a.code() == b.code() && a.message().replace(a_id, "ID") == b.message().replace(unknown_id, "ID")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_tenants_cannot_see_each_others_data_through_any_rpc() {
    let (app, tokens) = tenant_server().await;
    let mut a = client(&app, Some(&tokens.a)).await;
    let mut b = client(&app, Some(&tokens.b)).await;

    // Team A: two data sets, an alignment, a model, a finished job, a data set with time.
    let (s, t) = pair(1);
    let a_src = common::upload(&mut a.datasets, "source", &SOURCE_COLS, &s, 1 << 16)
        .await
        .unwrap()
        .id;
    let a_tgt = common::upload(&mut a.datasets, "target", &TARGET_COLS, &t, 1 << 16)
        .await
        .unwrap()
        .id;
    let a_timed = common::upload(&mut a.datasets, "timed", &["t", "q1"], &timed(200), 1 << 16)
        .await
        .unwrap()
        .id;
    let a_align = a
        .alignments
        .fit(fit_req(&a_src, &a_tgt))
        .await
        .unwrap()
        .into_inner()
        .id;
    let a_model = a
        .models
        .train(train_req(&a_src))
        .await
        .unwrap()
        .into_inner()
        .id;
    let a_job = a
        .jobs
        .submit(proto::SubmitJobsRequest {
            jobs: vec![sweep_spec(&a_src, &a_tgt)],
        })
        .await
        .unwrap()
        .into_inner()
        .jobs[0]
        .id
        .clone();
    assert_eq!(
        wait_ended(&mut a.jobs, &a_job).await.state,
        proto::JobState::Finished as i32
    );
    // Team B has data of its own, so cross references have a valid side.
    let (s2, t2) = pair(2);
    let b_src = common::upload(&mut b.datasets, "b-source", &SOURCE_COLS, &s2, 1 << 16)
        .await
        .unwrap()
        .id;
    let b_tgt = common::upload(&mut b.datasets, "b-target", &TARGET_COLS, &t2, 1 << 16)
        .await
        .unwrap()
        .id;
    let b_timed = common::upload(
        &mut b.datasets,
        "b-timed",
        &["t", "q1"],
        &timed(200),
        1 << 16,
    )
    .await
    .unwrap()
    .id;
    let b_align = b
        .alignments
        .fit(fit_req(&b_src, &b_tgt))
        .await
        .unwrap()
        .into_inner()
        .id;

    // Datasets.
    let d = &mut b.datasets;
    hidden(
        d.get(proto::GetDatasetRequest { id: a_src.clone() }).await,
        &a_src,
        "Dataset.Get",
    );
    hidden(
        common::download(d, &a_src).await,
        &a_src,
        "Dataset.Download",
    );
    hidden(
        d.delete(proto::DeleteDatasetRequest { id: a_src.clone() })
            .await,
        &a_src,
        "Dataset.Delete",
    );
    hidden(
        d.resample(proto::ResampleDatasetRequest {
            id: a_timed.clone(),
            grid: Some(proto::resample_dataset_request::Grid::RateHz(50.0)),
            name: String::new(),
        })
        .await,
        &a_timed,
        "Dataset.Resample id",
    );
    hidden(
        d.resample(proto::ResampleDatasetRequest {
            id: b_timed.clone(),
            grid: Some(proto::resample_dataset_request::Grid::LikeDatasetId(
                a_timed.clone(),
            )),
            name: String::new(),
        })
        .await,
        &a_timed,
        "Dataset.Resample like_dataset_id",
    );
    for (first, second) in [(&a_timed, &b_timed), (&b_timed, &a_timed)] {
        hidden(
            d.resample_common(proto::ResampleCommonRequest {
                first_dataset_id: first.clone(),
                second_dataset_id: second.clone(),
                rate_hz: 50.0,
                ..Default::default()
            })
            .await,
            &a_timed,
            "Dataset.ResampleCommon",
        );
    }

    // Alignments.
    let al = &mut b.alignments;
    hidden(al.fit(fit_req(&a_src, &b_tgt)).await, &a_src, "Fit source");
    hidden(al.fit(fit_req(&b_src, &a_tgt)).await, &a_tgt, "Fit target");
    hidden(
        al.get(proto::GetAlignmentRequest {
            id: a_align.clone(),
        })
        .await,
        &a_align,
        "Alignment.Get",
    );
    hidden(
        al.export(proto::ExportAlignmentRequest {
            id: a_align.clone(),
        })
        .await,
        &a_align,
        "Alignment.Export",
    );
    hidden(
        al.delete(proto::DeleteAlignmentRequest {
            id: a_align.clone(),
        })
        .await,
        &a_align,
        "Alignment.Delete",
    );
    hidden(
        al.transform(proto::TransformRequest {
            alignment_id: a_align.clone(),
            input: Some(proto::transform_request::Input::DatasetId(b_src.clone())),
            ..Default::default()
        })
        .await
        .map(|_| ()),
        &a_align,
        "Transform alignment_id",
    );
    hidden(
        al.transform(proto::TransformRequest {
            alignment_id: b_align.clone(),
            input: Some(proto::transform_request::Input::DatasetId(a_src.clone())),
            ..Default::default()
        })
        .await
        .map(|_| ()),
        &a_src,
        "Transform dataset_id",
    );
    hidden(
        al.sweep(proto::SweepRequest {
            source_dataset_id: a_src.clone(),
            target_dataset_id: b_tgt.clone(),
            method: proto::AlignmentMethod::Direct as i32,
            ..Default::default()
        })
        .await,
        &a_src,
        "Sweep",
    );

    // Models.
    let m = &mut b.models;
    hidden(m.train(train_req(&a_src)).await, &a_src, "Train");
    hidden(
        m.predict(proto::PredictRequest {
            model_id: a_model.clone(),
            inputs: Some(matrix(1, 2, &[0.1, 0.2])),
            ..Default::default()
        })
        .await,
        &a_model,
        "Predict",
    );
    hidden(
        m.get(proto::GetModelRequest {
            id: a_model.clone(),
        })
        .await,
        &a_model,
        "Model.Get",
    );
    hidden(
        m.export(proto::ExportModelRequest {
            id: a_model.clone(),
        })
        .await,
        &a_model,
        "Model.Export",
    );
    hidden(
        m.delete(proto::DeleteModelRequest {
            id: a_model.clone(),
        })
        .await,
        &a_model,
        "Model.Delete",
    );
    let learn = m
        .learn(tokio_stream::iter(vec![proto::LearnRequest {
            model_id: a_model.clone(),
            inputs: Some(matrix(1, 2, &[0.1, 0.2])),
            outputs: Some(matrix(1, 1, &[0.3])),
            ..Default::default()
        }]))
        .await;
    let learned = match learn {
        Ok(r) => r.into_inner().message().await.map(|_| ()),
        Err(s) => Err(s),
    };
    hidden(learned, &a_model, "Learn");

    // Jobs.
    let j = &mut b.jobs;
    hidden(
        j.get(proto::GetJobRequest { id: a_job.clone() }).await,
        &a_job,
        "Job.Get",
    );
    hidden(
        j.cancel(proto::CancelJobRequest { id: a_job.clone() })
            .await,
        &a_job,
        "Job.Cancel",
    );
    let watched = match j
        .watch(proto::WatchJobsRequest {
            ids: vec![a_job.clone()],
        })
        .await
    {
        Ok(r) => r.into_inner().message().await.map(|_| ()),
        Err(s) => Err(s),
    };
    hidden(watched, &a_job, "Job.Watch");
    let submitted = j
        .submit(proto::SubmitJobsRequest {
            jobs: vec![sweep_spec(&b_src, &b_tgt), sweep_spec(&a_src, &b_tgt)],
        })
        .await;
    let status = submitted.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().contains("jobs[1].source_dataset_id") && status.message().contains(&a_src),
        "{status:?}"
    );

    // The refusals read exactly as for ids that never existed.
    let unknown_ds = "ds_00000000000000000000000000";
    let mine = b
        .datasets
        .get(proto::GetDatasetRequest { id: a_src.clone() })
        .await
        .unwrap_err();
    let never = b
        .datasets
        .get(proto::GetDatasetRequest {
            id: unknown_ds.into(),
        })
        .await
        .unwrap_err();
    assert!(
        same_as_unknown(&mine, &a_src, &never, unknown_ds),
        "{mine:?} vs {never:?}"
    );

    // Lists show each tenant only its own.
    let listed = b
        .datasets
        .list(proto::ListDatasetsRequest::default())
        .await
        .unwrap()
        .into_inner();
    let mut names: Vec<String> = listed.datasets.iter().map(|d| d.name.clone()).collect();
    names.sort();
    assert_eq!(names, ["b-source", "b-target", "b-timed"]);
    let b_alignments = b
        .alignments
        .list(proto::ListAlignmentsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .alignments;
    assert_eq!(b_alignments.len(), 1);
    assert_eq!(b_alignments[0].id, b_align);
    assert!(
        b.models
            .list(proto::ListModelsRequest::default())
            .await
            .unwrap()
            .into_inner()
            .models
            .is_empty()
    );
    assert!(
        b.jobs
            .list(proto::ListJobsRequest::default())
            .await
            .unwrap()
            .into_inner()
            .jobs
            .is_empty()
    );

    // Page tokens are sealed: one of team A's works for A and for nobody else.
    let page = a
        .datasets
        .list(proto::ListDatasetsRequest {
            page_size: 1,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let token = page.next_page_token.clone();
    assert!(!token.is_empty() && !token.contains("after"), "{token}");
    let next = a
        .datasets
        .list(proto::ListDatasetsRequest {
            page_size: 1,
            page_token: token.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_ne!(next.datasets[0].id, page.datasets[0].id);
    let e = b
        .datasets
        .list(proto::ListDatasetsRequest {
            page_size: 1,
            page_token: token.clone(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(e.message().starts_with("page_token"), "{e:?}");
    let e = a
        .models
        .list(proto::ListModelsRequest {
            page_size: 1,
            page_token: token,
        })
        .await
        .unwrap_err();
    assert_eq!(
        e.code(),
        Code::InvalidArgument,
        "a data-set token is no model token"
    );

    // Team A still has everything B tried to delete, and sees only its own.
    a.datasets
        .get(proto::GetDatasetRequest { id: a_src.clone() })
        .await
        .unwrap();
    a.alignments
        .get(proto::GetAlignmentRequest {
            id: a_align.clone(),
        })
        .await
        .unwrap();
    a.models
        .get(proto::GetModelRequest {
            id: a_model.clone(),
        })
        .await
        .unwrap();
    assert_eq!(
        a.jobs
            .get(proto::GetJobRequest { id: a_job.clone() })
            .await
            .unwrap()
            .into_inner()
            .state,
        proto::JobState::Finished as i32
    );
    assert_eq!(
        a.datasets
            .list(proto::ListDatasetsRequest::default())
            .await
            .unwrap()
            .into_inner()
            .datasets
            .len(),
        3
    );
    app.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn missing_and_bad_tokens_are_unauthenticated_and_read_only_tokens_cannot_write() {
    let (app, tokens) = tenant_server().await;
    let mut a = client(&app, Some(&tokens.a)).await;
    let (s, t) = pair(3);
    let a_src = common::upload(&mut a.datasets, "source", &SOURCE_COLS, &s, 1 << 16)
        .await
        .unwrap()
        .id;
    let a_tgt = common::upload(&mut a.datasets, "target", &TARGET_COLS, &t, 1 << 16)
        .await
        .unwrap()
        .id;
    let a_align = a
        .alignments
        .fit(fit_req(&a_src, &a_tgt))
        .await
        .unwrap()
        .into_inner()
        .id;
    let a_model = a
        .models
        .train(train_req(&a_src))
        .await
        .unwrap()
        .into_inner()
        .id;

    // No token, a wrong token, a digest instead of the token, a bad scheme.
    for (label, credentials) in [
        ("none", Credentials::none()),
        ("wrong", Credentials::bearer(&new_token()).unwrap()),
        (
            "digest",
            Credentials::bearer(&mantra::auth::token_digest_hex(&tokens.a)).unwrap(),
        ),
        // The in-process listener's tenant header means nothing on the public one.
        (
            "tenant header",
            Credentials::in_process(&Tenant::parse("team-a", "t").unwrap()),
        ),
    ] {
        let channel = with_credentials(app.channel().await, credentials);
        let mut d = DatasetServiceClient::new(channel.clone());
        let e = d
            .list(proto::ListDatasetsRequest::default())
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{label}: {e:?}");
        let mut j = JobServiceClient::new(channel);
        let e = j
            .get(proto::GetJobRequest {
                id: "job_00000000000000000000000000".into(),
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{label}: {e:?}");
    }
    let mut basic =
        DatasetServiceClient::with_interceptor(app.channel().await, |mut r: tonic::Request<()>| {
            r.metadata_mut()
                .insert("authorization", "Basic dXNlcjpwYXNz".parse().unwrap());
            Ok(r)
        });
    let e = basic
        .list(proto::ListDatasetsRequest::default())
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    assert!(e.message().contains("Bearer"), "{e:?}");

    // Health and reflection need no token.
    let mut health = tonic_health::pb::health_client::HealthClient::new(app.channel().await);
    health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap();
    {
        use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
        let mut reflection = ServerReflectionClient::new(app.channel().await);
        let request = tonic_reflection::pb::v1::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut answers = reflection
            .server_reflection_info(tokio_stream::iter(vec![request]))
            .await
            .unwrap()
            .into_inner();
        let answer = answers.message().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(list)) = answer.message_response else {
            panic!("no service list: {answer:?}");
        };
        assert!(
            list.service
                .iter()
                .any(|s| s.name == "mantra.v1.JobService")
        );
    }

    // The read-only token of team A reads team A's data...
    let mut ro = client(&app, Some(&tokens.a_read_only)).await;
    ro.datasets
        .get(proto::GetDatasetRequest { id: a_src.clone() })
        .await
        .unwrap();
    common::download(&mut ro.datasets, &a_src).await.unwrap();
    ro.alignments
        .export(proto::ExportAlignmentRequest {
            id: a_align.clone(),
        })
        .await
        .unwrap();
    ro.models
        .predict(proto::PredictRequest {
            model_id: a_model.clone(),
            inputs: Some(matrix(1, 2, &[0.1, 0.2])),
            ..Default::default()
        })
        .await
        .unwrap();
    let mut transferred = ro
        .alignments
        .transform(proto::TransformRequest {
            alignment_id: a_align.clone(),
            input: Some(proto::transform_request::Input::DatasetId(a_src.clone())),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    while transferred.message().await.unwrap().is_some() {}

    // ...and every write is PERMISSION_DENIED, with nothing changed.
    let denied = |r: Result<(), Status>, what: &str| {
        let e = r.expect_err(what);
        assert_eq!(e.code(), Code::PermissionDenied, "{what}: {e:?}");
        assert!(e.message().contains("read-only"), "{what}: {e:?}");
    };
    let bytes = mantra::codec::encode_f64s(&s);
    denied(
        ro.datasets
            .upload(tokio_stream::iter(vec![
                common::header("x", &SOURCE_COLS),
                common::data(bytes),
            ]))
            .await
            .map(|_| ()),
        "Upload",
    );
    denied(
        ro.datasets
            .delete(proto::DeleteDatasetRequest { id: a_src.clone() })
            .await
            .map(|_| ()),
        "Dataset.Delete",
    );
    denied(
        ro.alignments.fit(fit_req(&a_src, &a_tgt)).await.map(|_| ()),
        "Fit",
    );
    denied(
        ro.alignments
            .delete(proto::DeleteAlignmentRequest {
                id: a_align.clone(),
            })
            .await
            .map(|_| ()),
        "Alignment.Delete",
    );
    denied(
        ro.alignments
            .transform(proto::TransformRequest {
                alignment_id: a_align.clone(),
                input: Some(proto::transform_request::Input::DatasetId(a_src.clone())),
                store_as: "stored".into(),
                ..Default::default()
            })
            .await
            .map(|_| ()),
        "Transform store_as",
    );
    denied(
        ro.models.train(train_req(&a_src)).await.map(|_| ()),
        "Train",
    );
    denied(
        ro.models
            .delete(proto::DeleteModelRequest {
                id: a_model.clone(),
            })
            .await
            .map(|_| ()),
        "Model.Delete",
    );
    let learn = ro
        .models
        .learn(tokio_stream::iter(vec![proto::LearnRequest {
            model_id: a_model.clone(),
            ..Default::default()
        }]))
        .await;
    denied(
        match learn {
            Ok(r) => r.into_inner().message().await.map(|_| ()),
            Err(e) => Err(e),
        },
        "Learn",
    );
    denied(
        ro.jobs
            .submit(proto::SubmitJobsRequest {
                jobs: vec![sweep_spec(&a_src, &a_tgt)],
            })
            .await
            .map(|_| ()),
        "Submit",
    );
    denied(
        ro.jobs
            .cancel(proto::CancelJobRequest {
                id: "job_00000000000000000000000000".into(),
            })
            .await
            .map(|_| ()),
        "Cancel",
    );
    assert_eq!(
        a.datasets
            .list(proto::ListDatasetsRequest::default())
            .await
            .unwrap()
            .into_inner()
            .datasets
            .len(),
        2,
        "nothing was stored or deleted by the read-only token"
    );
    app.stop().await;
}

/// An experiment job runs as a client of its own server (through the in-process listener):
/// under tokens, what it stores belongs to the job's tenant.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_experiment_job_stores_its_data_as_its_tenant() {
    let (app, tokens) = tenant_server().await;
    let mut a = client(&app, Some(&tokens.a)).await;
    let mut b = client(&app, Some(&tokens.b)).await;
    let id = a
        .jobs
        .submit(proto::SubmitJobsRequest {
            jobs: vec![proto::JobSpec {
                kind: Some(Kind::Experiment(proto::ExperimentJob {
                    experiment: "figure-transfer".into(),
                    quick: true,
                })),
            }],
        })
        .await
        .unwrap()
        .into_inner()
        .jobs[0]
        .id
        .clone();
    let job = wait_ended(&mut a.jobs, &id).await;
    assert_eq!(job.state, proto::JobState::Finished as i32, "{job:?}");
    let a_sets = a
        .datasets
        .list(proto::ListDatasetsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .datasets;
    assert!(!a_sets.is_empty(), "the experiment stored its recordings");
    let b_sets = b
        .datasets
        .list(proto::ListDatasetsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .datasets;
    assert!(b_sets.is_empty(), "{b_sets:?}");
    app.stop().await;
}

/// Past the in-flight limit a call is refused at once (health never is); past the queue
/// limit a Submit is refused; neither queues without bound.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_is_refused_with_resource_exhausted_not_queued() {
    let app = spawn_app_with_config(|c| {
        c.max_concurrent_requests = 1;
        c.jobs.workers = 1;
        c.jobs.max_queued = 2;
    })
    .await;
    // An upload that holds its handler (the only place in flight).
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(common::header("held", &["a"])).await.unwrap();
    let mut holder = DatasetServiceClient::new(app.channel().await);
    let held = tokio::spawn(async move {
        holder
            .upload(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .map(|r| r.into_inner())
    });
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut other = app.datasets().await;
    let e = other
        .list(proto::ListDatasetsRequest::default())
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("--max-concurrent-requests"), "{e:?}");
    let mut health = tonic_health::pb::health_client::HealthClient::new(app.channel().await);
    health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .expect("health answers under overload");
    tx.send(common::data(mantra::codec::encode_f64s(&[1.0, 2.0])))
        .await
        .unwrap();
    drop(tx);
    let stored = held.await.unwrap().unwrap();
    assert_eq!(stored.rows, 2);
    other
        .list(proto::ListDatasetsRequest::default())
        .await
        .expect("a free place again");

    // The queue limit: three jobs do not fit under two.
    let (s, t) = pair(5);
    let mut ds = app.datasets().await;
    let s_id = common::upload(&mut ds, "s", &SOURCE_COLS, &s, 1 << 16)
        .await
        .unwrap()
        .id;
    let t_id = common::upload(&mut ds, "t", &TARGET_COLS, &t, 1 << 16)
        .await
        .unwrap()
        .id;
    let mut jobs = app.jobs().await;
    let e = jobs
        .submit(proto::SubmitJobsRequest {
            jobs: vec![sweep_spec(&s_id, &t_id); 3],
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("--max-queued-jobs"), "{e:?}");
    jobs.submit(proto::SubmitJobsRequest {
        jobs: vec![sweep_spec(&s_id, &t_id); 2],
    })
    .await
    .expect("two fit");
    app.stop().await;
}
