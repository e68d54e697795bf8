//! `ModelService` against a real server: models trained through the service predict exactly
//! what the in-process core predicts, a Learn stream teaches a model online and persists it,
//! exports decode, and bad requests get their statuses.

mod common;

use common::{TestApp, spawn_app, upload};
use mantra::codec::{decode_f64s, encode_f64s};
use mantra::gp::{
    Dataset, ExactGpParams, NoiseGroups, NoiseMode, PredictOptions, Prediction, Regressor,
    SeArdParams, SogpParams, SogpSettings,
};
use mantra::proto::{self, model_service_client::ModelServiceClient};
use prost::Message;
use tonic::Code;
use tonic::transport::Channel;

const INPUTS: [&str; 3] = ["q1", "q2", "q3"];
const OUTPUTS: [&str; 3] = ["x", "y", "z"];

/// Forward kinematics of a small 3-joint arm (base yaw, two pitch links), closed form.
fn fk(q: &[f64]) -> [f64; 3] {
    let reach = 0.5 + 0.4 * q[1].cos() + 0.3 * (q[1] + q[2]).cos();
    [
        q[0].cos() * reach,
        q[0].sin() * reach,
        0.4 * q[1].sin() + 0.3 * (q[1] + q[2]).sin(),
    ]
}

/// `rows` seeded joint samples in [-1.5, 1.5]³ and their end-effector positions.
fn samples(rows: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = common::SplitMix(seed);
    let mut x = Vec::new();
    let mut y = Vec::new();
    for _ in 0..rows {
        let q: Vec<f64> = (0..3)
            .map(|_| (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * 3.0 - 1.5)
            .collect();
        y.extend(fk(&q));
        x.extend(q);
    }
    (x, y)
}

fn kernel() -> SeArdParams {
    SeArdParams {
        signal_var: 1.0,
        length_scales: vec![1.0, 1.2, 1.5],
        noise_var: 1e-4,
    }
}

fn hyper() -> proto::Hyperparameters {
    let k = kernel();
    proto::Hyperparameters {
        length_scales: k.length_scales,
        signal_variance: k.signal_var,
        noise_variance: k.noise_var,
    }
}

fn matrix(rows: usize, cols: usize, data: &[f64]) -> proto::Matrix {
    proto::Matrix {
        rows: rows as u32,
        cols: cols as u32,
        data: encode_f64s(data),
    }
}

fn values(m: &Option<proto::Matrix>) -> Vec<f64> {
    decode_f64s(&m.as_ref().expect("matrix present").data).unwrap()
}

/// Uploads rows with columns `names` (x and y interleaved per row as q1 q2 q3 x y z).
async fn upload_fk(app: &TestApp, x: &[f64], y: &[f64]) -> String {
    let mut values = Vec::new();
    for (q, p) in x.chunks_exact(3).zip(y.chunks_exact(3)) {
        values.extend_from_slice(q);
        values.extend_from_slice(p);
    }
    let names: Vec<&str> = INPUTS.iter().chain(&OUTPUTS).copied().collect();
    let mut client = app.datasets().await;
    upload(&mut client, "fk", &names, &values, 64 << 10)
        .await
        .unwrap()
        .id
}

fn train_request(datasets: Vec<String>, kind: proto::ModelKind) -> proto::TrainModelRequest {
    proto::TrainModelRequest {
        dataset_ids: datasets,
        kind: kind as i32,
        hyperparameters: Some(hyper()),
        ..Default::default()
    }
}

async fn predict(
    client: &mut ModelServiceClient<Channel>,
    id: &str,
    x: &[f64],
    jacobian: bool,
) -> proto::PredictResponse {
    client
        .predict(proto::PredictRequest {
            model_id: id.into(),
            inputs: Some(matrix(x.len() / 3, 3, x)),
            jacobian,
            include_noise: false,
        })
        .await
        .unwrap()
        .into_inner()
}

/// Largest |a − b| / max(1, |b|).
/// The portable encoded model, decoded.
async fn export(models: &mut ModelServiceClient<Channel>, id: &str) -> proto::FittedModel {
    let bytes = models
        .export(proto::ExportModelRequest { id: id.into() })
        .await
        .unwrap()
        .into_inner()
        .data;
    proto::FittedModel::decode(&bytes[..]).unwrap()
}

/// The models the server lists (the first page, which holds every model of these tests).
async fn stored_models(models: &mut ModelServiceClient<Channel>) -> proto::ListModelsResponse {
    models
        .list(proto::ListModelsRequest::default())
        .await
        .unwrap()
        .into_inner()
}

fn max_rel(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
        .fold(0.0, f64::max)
}

fn assert_same(resp: &proto::PredictResponse, reference: &Prediction, tol: f64) {
    assert!(max_rel(&values(&resp.mean), &reference.mean) <= tol);
    assert!(max_rel(&values(&resp.variance), &reference.variance) <= tol);
    match &reference.jacobian {
        Some(j) => assert!(max_rel(&values(&resp.jacobian), j) <= tol),
        None => assert!(resp.jacobian.is_none(), "no Jacobian unless asked for"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_exact_model_trained_through_the_service_predicts_what_the_core_predicts() {
    let app = spawn_app().await;
    let (x, y) = samples(300, 1);
    let id = upload_fk(&app, &x, &y).await;
    let mut models = app.models().await;
    let info = models
        .train(train_request(vec![id.clone()], proto::ModelKind::Exact))
        .await
        .unwrap()
        .into_inner();
    assert!(info.id.starts_with("gp_"));
    assert_eq!(info.kind, proto::ModelKind::Exact as i32);
    assert_eq!(info.basis_vectors, 300);
    assert_eq!(info.samples_seen, 300);
    assert_eq!(info.version, 0);
    assert!(
        info.hyper_fit.is_none(),
        "given hyperparameters are not fitted"
    );
    let names: Vec<&str> = info.inputs.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, INPUTS, "inputs default to the joint positions");
    let names: Vec<&str> = info.outputs.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(
        names, OUTPUTS,
        "outputs default to the end-effector position"
    );
    assert_eq!(info.training[0].dataset_id, id);

    let data = Dataset::new(&x, 3, &y, 3).unwrap();
    let core = ExactGpParams::new(kernel()).fit(&data).unwrap();
    let core_train = core.predict(&x, PredictOptions::default()).unwrap();
    let nmse = mantra::gp::nmse(&core_train.mean, &y, 3);
    assert!((info.train_nmse.unwrap() - nmse).abs() <= 1e-12 * nmse.max(1e-300));

    let (xq, _) = samples(50, 2);
    let opts = PredictOptions {
        jacobian: true,
        include_noise: false,
    };
    let reference = core.predict(&xq, opts).unwrap();
    let resp = predict(&mut models, &info.id, &xq, true).await;
    assert_eq!(resp.version, 0);
    let jac = resp.jacobian.as_ref().unwrap();
    assert_eq!((jac.rows, jac.cols), (50, 9));
    assert_same(&resp, &reference, 1e-12);
    // Asking again (the server may answer from its cache) gives the same numbers.
    assert_same(
        &predict(&mut models, &info.id, &xq, true).await,
        &reference,
        1e-12,
    );

    // The export is the portable model; it rebuilds to the same predictions.
    let fitted = export(&mut models, &info.id).await;
    assert_eq!(fitted.format_version, 1);
    assert_eq!(fitted.info.as_ref(), Some(&info));
    let (_, rebuilt) = mantra::service::gp_model_from_proto(&fitted).unwrap();
    assert_eq!(rebuilt.predict(&xq, opts).unwrap(), reference);

    // Models survive a restart.
    let app = app.restart().await;
    let mut models = app.models().await;
    assert_same(
        &predict(&mut models, &info.id, &xq, true).await,
        &reference,
        1e-12,
    );
    let got = models
        .get(proto::GetModelRequest {
            id: info.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got, info);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sparse_model_with_room_for_every_row_equals_the_exact_model() {
    let app = spawn_app().await;
    let (x, y) = samples(200, 3);
    let id = upload_fk(&app, &x, &y).await;
    let mut models = app.models().await;
    let exact = models
        .train(train_request(vec![id.clone()], proto::ModelKind::Exact))
        .await
        .unwrap()
        .into_inner();
    let mut req = train_request(vec![id], proto::ModelKind::Sogp);
    req.capacity = Some(1000);
    req.tolerance = Some(0.0);
    let sparse = models.train(req).await.unwrap().into_inner();
    assert_eq!(sparse.basis_vectors, 200);
    assert_eq!(sparse.capacity, 1000);
    let (xq, _) = samples(40, 4);
    let a = predict(&mut models, &exact.id, &xq, false).await;
    let b = predict(&mut models, &sparse.id, &xq, false).await;
    assert!(max_rel(&values(&b.mean), &values(&a.mean)) < 1e-8);
    assert!(max_rel(&values(&b.variance), &values(&a.variance)) < 1e-8);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn training_on_several_data_sets_maps_columns_by_name() {
    let app = spawn_app().await;
    let (x1, y1) = samples(120, 5);
    let (x2, y2) = samples(80, 6);
    let first = upload_fk(&app, &x1, &y1).await;
    // The second data set has its columns in another order, plus one the model ignores.
    let mut shuffled = Vec::new();
    for (q, p) in x2.chunks_exact(3).zip(y2.chunks_exact(3)) {
        shuffled.extend_from_slice(&[p[2], 7.0, q[1], p[0], q[0], q[2], p[1]]);
    }
    let mut client = app.datasets().await;
    let second = upload(
        &mut client,
        "transferred",
        &["z", "mass", "q2", "x", "q1", "q3", "y"],
        &shuffled,
        4096,
    )
    .await
    .unwrap()
    .id;
    let mut models = app.models().await;
    let info = models
        .train(train_request(
            vec![first.clone(), second.clone()],
            proto::ModelKind::Exact,
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.samples_seen, 200);
    assert_eq!(info.training.len(), 2);

    let x: Vec<f64> = x1.iter().chain(&x2).copied().collect();
    let y: Vec<f64> = y1.iter().chain(&y2).copied().collect();
    let core = ExactGpParams::new(kernel())
        .fit(&Dataset::new(&x, 3, &y, 3).unwrap())
        .unwrap();
    let (xq, _) = samples(30, 7);
    let reference = core.predict(&xq, PredictOptions::default()).unwrap();
    assert_same(
        &predict(&mut models, &info.id, &xq, false).await,
        &reference,
        1e-12,
    );

    // A data set without one of the model's columns is named in the error.
    let mut client = app.datasets().await;
    let partial = upload(&mut client, "partial", &["q1", "q2", "x"], &[0.0; 9], 4096)
        .await
        .unwrap()
        .id;
    let err = models
        .train(train_request(
            vec![first, partial.clone()],
            proto::ModelKind::Exact,
        ))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().starts_with("inputs: "), "{}", err.message());
    assert!(
        err.message().contains(&partial) && err.message().contains("'q3'"),
        "{}",
        err.message()
    );
}

/// Sends one Learn message per sample (with a query), like a control loop, and returns the
/// responses.
async fn learn_loop(
    models: &mut ModelServiceClient<Channel>,
    id: &str,
    x: &[f64],
    y: &[f64],
    query: &[f64],
    persist_every: u32,
) -> Result<Vec<proto::LearnResponse>, tonic::Status> {
    let mut pending = x
        .chunks_exact(3)
        .zip(y.chunks_exact(3))
        .enumerate()
        .map(|(i, (q, p))| proto::LearnRequest {
            model_id: if i == 0 { id.into() } else { String::new() },
            inputs: Some(matrix(1, 3, q)),
            outputs: Some(matrix(1, 3, p)),
            query: Some(matrix(1, 3, query)),
            persist_every,
            ..Default::default()
        });
    // The server reads the first message before it answers the call, so send it first.
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(pending.next().expect("at least one sample"))
        .await
        .unwrap();
    let mut tx = Some(tx);
    let mut stream = models
        .learn(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?
        .into_inner();
    let mut out = Vec::new();
    while let Some(r) = stream.message().await? {
        out.push(r);
        match pending.next() {
            // A send fails only when the server has ended the stream; its status follows.
            Some(m) => {
                if let Some(tx) = &tx {
                    let _ = tx.send(m).await;
                }
            }
            None => tx = None,
        }
    }
    Ok(out)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learn_stream_teaches_a_sparse_model_online_and_persists_it() {
    let app = spawn_app().await;
    let (x, y) = samples(260, 8);
    let (x0, y0) = (&x[..100 * 3], &y[..100 * 3]);
    let (x1, y1) = (&x[100 * 3..], &y[100 * 3..]);
    let id = upload_fk(&app, x0, y0).await;
    let mut models = app.models().await;
    let mut req = train_request(vec![id], proto::ModelKind::Sogp);
    req.capacity = Some(60);
    let info = models.train(req).await.unwrap().into_inner();
    assert_eq!(info.basis_vectors, 60);

    // The in-process twin: the same training, then the same online samples in order.
    let params = SogpParams {
        kernel: kernel(),
        settings: SogpSettings {
            novelty_tol: 1e-6,
            ..SogpSettings::with_capacity(60)
        },
    };
    let mut twin = params.fit(&Dataset::new(x0, 3, y0, 3).unwrap()).unwrap();
    // Predict once first, so the decoded version 0 sits in the server's cache.
    let (xq, _) = samples(20, 9);
    let before = predict(&mut models, &info.id, &xq, false).await;
    assert_eq!(before.version, 0);
    assert_same(
        &before,
        &twin.predict(&xq, PredictOptions::default()).unwrap(),
        1e-12,
    );
    let query = [0.3, -0.2, 0.5];
    let responses = learn_loop(&mut models, &info.id, x1, y1, &query, 50)
        .await
        .unwrap();
    assert_eq!(responses.len(), 160);
    for (i, (r, (q, p))) in responses
        .iter()
        .zip(x1.chunks_exact(3).zip(y1.chunks_exact(3)))
        .enumerate()
    {
        twin.update(q, p).unwrap();
        assert_eq!(r.version, i as u64 + 1, "one version per sample");
        assert_eq!(r.learned, 1);
        assert_eq!(r.persisted_version, (i as u64 + 1) / 50 * 50);
        let reference = twin.predict(&query, PredictOptions::default()).unwrap();
        assert!(max_rel(&values(&r.mean), &reference.mean) <= 1e-12);
        assert!(max_rel(&values(&r.variance), &reference.variance) <= 1e-12);
        assert!(r.basis_vectors <= 60);
    }

    // The stream's end persisted the last version; Predict now answers from it.
    let got = models
        .get(proto::GetModelRequest {
            id: info.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got.version, 160);
    assert_eq!(got.samples_seen, 260);
    let reference = twin.predict(&xq, PredictOptions::default()).unwrap();
    let resp = predict(&mut models, &info.id, &xq, false).await;
    assert_eq!(resp.version, 160);
    assert_same(&resp, &reference, 1e-12);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learn_stream_runs_the_sparse_refresh_after_its_answer_and_stays_the_twin() {
    let app = spawn_app().await;
    // Outputs with no structure (another draw of joint values): every sample surprises the
    // model, so it keeps replacing basis vectors, and each such deletion rotates the factor.
    let (x, _) = samples(1200, 21);
    let (y, _) = samples(1200, 22);
    let (x0, y0) = (&x[..100 * 3], &y[..100 * 3]);
    let (x1, y1) = (&x[100 * 3..], &y[100 * 3..]);
    let id = upload_fk(&app, x0, y0).await;
    let mut models = app.models().await;
    let mut req = train_request(vec![id], proto::ModelKind::Sogp);
    req.capacity = Some(12);
    req.tolerance = Some(1e-12);
    let info = models.train(req).await.unwrap().into_inner();

    // The twin does what the stream does: learn, answer the query, then the due refresh.
    let params = SogpParams {
        kernel: kernel(),
        settings: SogpSettings {
            novelty_tol: 1e-12,
            ..SogpSettings::with_capacity(12)
        },
    };
    let mut twin = params.fit(&Dataset::new(x0, 3, y0, 3).unwrap()).unwrap();
    twin.set_refresh_deferred(true);
    let query = [0.1, 0.4, -0.3];
    let responses = learn_loop(&mut models, &info.id, x1, y1, &query, 100_000)
        .await
        .unwrap();
    assert_eq!(responses.len(), 1100);
    let mut refreshes = 0;
    for (r, (q, p)) in responses
        .iter()
        .zip(x1.chunks_exact(3).zip(y1.chunks_exact(3)))
    {
        twin.update(q, p).unwrap();
        let reference = twin.predict(&query, PredictOptions::default()).unwrap();
        assert!(max_rel(&values(&r.mean), &reference.mean) <= 1e-12);
        assert!(max_rel(&values(&r.variance), &reference.variance) <= 1e-12);
        if twin.refresh_if_due().unwrap() {
            refreshes += 1;
        }
    }
    assert!(refreshes >= 1, "the stream exercised {refreshes} refreshes");

    // The model the stream persisted counts its deletions since the last refresh as the
    // twin does: the stream refreshed on time (an untended one waits twice as long).
    let fitted = export(&mut models, &info.id).await;
    let (_, rebuilt) = mantra::service::gp_model_from_proto(&fitted).unwrap();
    let mantra::gp::GpModel::Sparse(persisted) = rebuilt else {
        panic!("a sogp model exported as exact");
    };
    assert_eq!(
        persisted.deletions_since_refresh(),
        twin.deletions_since_refresh()
    );
    assert!(persisted.deletions_since_refresh() < 256);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_exact_model_learns_up_to_its_row_limit_and_then_fails_precondition() {
    let app = spawn_app().await;
    let (x, y) = samples(60, 10);
    let id = upload_fk(&app, &x[..50 * 3], &y[..50 * 3]).await;
    let mut models = app.models().await;
    let mut req = train_request(vec![id], proto::ModelKind::Exact);
    req.max_rows = Some(55);
    let info = models.train(req).await.unwrap().into_inner();
    // Learn rows 50..55, always asking for row 54.
    let query = x[162..165].to_vec();
    let ok = learn_loop(&mut models, &info.id, &x[150..165], &y[150..165], &query, 0)
        .await
        .unwrap();
    let last = ok.last().unwrap();
    assert_eq!(last.basis_vectors, 55);
    assert_eq!(last.version, 5);
    // With σ_n² = 1e-4 (standardized) the GP nearly interpolates a row it has learned.
    let miss = values(&last.mean)
        .iter()
        .zip(&y[162..165])
        .map(|(m, t)| (m - t).abs())
        .fold(0.0, f64::max);
    assert!(miss < 1e-2, "{miss}");

    let err = learn_loop(&mut models, &info.id, &x[165..], &y[165..], &query, 0)
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{}", err.message());
    assert!(err.message().contains("limit is 55"), "{}", err.message());
    let after = models
        .get(proto::GetModelRequest { id: info.id })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(after.version, 5, "the refused sample is not counted");
    assert_eq!(after.basis_vectors, 55);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learn_stream_open_at_shutdown_persists_its_model_and_blocks_delete_until_then() {
    let app = spawn_app().await;
    let (x, y) = samples(60, 13);
    let id = upload_fk(&app, &x[..120], &y[..120]).await;
    let mut models = app.models().await;
    let info = models
        .train(train_request(vec![id], proto::ModelKind::Sogp))
        .await
        .unwrap()
        .into_inner();
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let sample = |i: usize| proto::LearnRequest {
        model_id: if i == 40 {
            info.id.clone()
        } else {
            String::new()
        },
        inputs: Some(matrix(1, 3, &x[i * 3..i * 3 + 3])),
        outputs: Some(matrix(1, 3, &y[i * 3..i * 3 + 3])),
        ..Default::default()
    };
    tx.send(sample(40)).await.unwrap();
    let mut stream = models
        .learn(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(stream.message().await.unwrap().unwrap().version, 1);
    for i in 41..43 {
        tx.send(sample(i)).await.unwrap();
        assert_eq!(
            stream.message().await.unwrap().unwrap().version,
            (i - 39) as u64
        );
    }
    let err = models
        .delete(proto::DeleteModelRequest {
            id: info.id.clone(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{}", err.message());
    assert_eq!(
        models
            .get(proto::GetModelRequest {
                id: info.id.clone()
            })
            .await
            .unwrap()
            .into_inner()
            .version,
        0,
        "not persisted yet (persist_every defaults to 1000)"
    );

    // Shutting down ends the stream with ABORTED after persisting the three samples.
    let ended = tokio::spawn(async move {
        let last = stream.message().await;
        drop(tx);
        last
    });
    let app = app.restart().await;
    let status = ended.await.unwrap().unwrap_err();
    assert_eq!(status.code(), Code::Aborted, "{}", status.message());
    assert!(
        status.message().contains("shutting down"),
        "{}",
        status.message()
    );
    let mut models = app.models().await;
    let got = models
        .get(proto::GetModelRequest {
            id: info.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got.version, 3);
    assert_eq!(got.samples_seen, 43);
    models
        .delete(proto::DeleteModelRequest { id: info.id })
        .await
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_learn_stream_on_the_same_model_is_aborted() {
    let app = spawn_app().await;
    let (x, y) = samples(40, 11);
    let id = upload_fk(&app, &x, &y).await;
    let mut models = app.models().await;
    let info = models
        .train(train_request(vec![id], proto::ModelKind::Sogp))
        .await
        .unwrap()
        .into_inner();
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(proto::LearnRequest {
        model_id: info.id.clone(),
        query: Some(matrix(1, 3, &[0.0, 0.0, 0.0])),
        ..Default::default()
    })
    .await
    .unwrap();
    let mut first = models
        .learn(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let r = first.message().await.unwrap().unwrap();
    assert_eq!(r.learned, 0);
    assert_eq!(values(&r.mean).len(), 3);

    let mut other = app.models().await;
    let err = learn_loop(&mut other, &info.id, &x[..3], &y[..3], &[0.0; 3], 0)
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Aborted, "{}", err.message());
    drop(tx);
    assert!(first.message().await.unwrap().is_none());
    // Once the first stream has ended, the model can be learned again.
    let mut again = app.models().await;
    let mut tries = 0;
    loop {
        match learn_loop(&mut again, &info.id, &x[..3], &y[..3], &[0.0; 3], 0).await {
            Ok(r) => {
                assert_eq!(r[0].version, 1);
                break;
            }
            Err(e) if e.code() == Code::Aborted && tries < 100 => {
                tries += 1;
                tokio::time::sleep(std::time::Duration::from_millis(20)).await;
            }
            Err(e) => panic!("{e}"),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_requests_get_statuses_that_name_the_field_and_store_nothing() {
    let app = spawn_app().await;
    let (x, y) = samples(30, 12);
    let id = upload_fk(&app, &x, &y).await;
    let mut models = app.models().await;
    let info = models
        .train(train_request(vec![id.clone()], proto::ModelKind::Sogp))
        .await
        .unwrap()
        .into_inner();

    let train_cases: Vec<(proto::TrainModelRequest, &str)> = vec![
        (
            proto::TrainModelRequest {
                capacity: Some(0),
                ..train_request(vec![id.clone()], proto::ModelKind::Sogp)
            },
            "capacity: ",
        ),
        (
            proto::TrainModelRequest {
                inputs: Some(proto::ColumnSelection {
                    names: vec!["q1".into(), "q7".into()],
                    roles: vec![],
                    ..Default::default()
                }),
                ..train_request(vec![id.clone()], proto::ModelKind::Sogp)
            },
            "inputs.names: unknown column 'q7'",
        ),
        (
            train_request(vec![], proto::ModelKind::Sogp),
            "dataset_ids: ",
        ),
        (
            proto::TrainModelRequest {
                capacity: Some(20_000),
                ..train_request(vec![id.clone()], proto::ModelKind::Sogp)
            },
            "capacity: 20000 is above the maximum of 1200",
        ),
        (
            proto::TrainModelRequest {
                inputs: Some(proto::ColumnSelection {
                    names: vec!["q1".into(), "q2".into(), "q1".into()],
                    roles: vec![],
                    ..Default::default()
                }),
                ..train_request(vec![id.clone()], proto::ModelKind::Sogp)
            },
            "inputs: column 'q1' is listed twice",
        ),
        (
            proto::TrainModelRequest {
                hyperparameters: Some(proto::Hyperparameters {
                    length_scales: vec![1.0, 1.0],
                    ..hyper()
                }),
                ..train_request(vec![id.clone()], proto::ModelKind::Sogp)
            },
            "hyperparameters.length_scales: 2 length scales for 3 inputs",
        ),
        (
            proto::TrainModelRequest {
                hyperparameters: Some(proto::Hyperparameters {
                    noise_variance: -1.0,
                    ..hyper()
                }),
                ..train_request(vec![id.clone()], proto::ModelKind::Sogp)
            },
            "hyperparameters.noise_variance: ",
        ),
        (
            proto::TrainModelRequest {
                tolerance: Some(f64::NAN),
                ..train_request(vec![id.clone()], proto::ModelKind::Sogp)
            },
            "tolerance: ",
        ),
        // Found by an independent check: this panicked in the sparse update ("chunk size must
        // be non-zero") with no basis vector ever taken, and answered INTERNAL.
        (
            proto::TrainModelRequest {
                tolerance: Some(1e308),
                ..train_request(vec![id.clone()], proto::ModelKind::Sogp)
            },
            "tolerance: must be in [0, 1)",
        ),
        (
            proto::TrainModelRequest {
                tolerance: Some(1.0),
                ..train_request(vec![id.clone()], proto::ModelKind::Sogp)
            },
            "tolerance: must be in [0, 1)",
        ),
        (
            proto::TrainModelRequest {
                max_rows: Some(10),
                ..train_request(vec![id.clone()], proto::ModelKind::Exact)
            },
            "max_rows: the exact GP takes at most 10 rows",
        ),
        (
            proto::TrainModelRequest {
                outputs: Some(proto::ColumnSelection {
                    names: vec!["q1".into()],
                    roles: vec![],
                    ..Default::default()
                }),
                ..train_request(vec![id.clone()], proto::ModelKind::Sogp)
            },
            "outputs: column 'q1' is selected as an input and as an output",
        ),
        (
            proto::TrainModelRequest {
                kind: 9,
                ..train_request(vec![id.clone()], proto::ModelKind::Sogp)
            },
            "kind: ",
        ),
    ];
    for (req, expected) in train_cases {
        let err = models.train(req).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{}", err.message());
        assert!(
            err.message().starts_with(expected),
            "{} should start with {expected}",
            err.message()
        );
    }
    let err = models
        .train(train_request(
            vec!["ds_0123456789abcdef0123456789".into()],
            proto::ModelKind::Sogp,
        ))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);

    let bad_predicts: Vec<(proto::Matrix, &str)> = vec![
        (
            matrix(1, 3, &[0.0, f64::NAN, 0.0]),
            "inputs: row 0, column 1 is NaN",
        ),
        (
            matrix(1, 2, &[0.0, 0.0]),
            "inputs: 2 columns, but the model has 3",
        ),
        (
            proto::Matrix {
                rows: 2,
                cols: 3,
                data: vec![0; 8],
            },
            "inputs: 8 bytes do not hold 2 × 3",
        ),
        (matrix(0, 3, &[]), "inputs: give at least one row"),
    ];
    for (inputs, expected) in bad_predicts {
        let err = models
            .predict(proto::PredictRequest {
                model_id: info.id.clone(),
                inputs: Some(inputs),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{}", err.message());
        assert!(
            err.message().starts_with(expected),
            "{} should start with {expected}",
            err.message()
        );
    }
    // 600 000 rows fit in a request (14 MB) but their Jacobians do not fit in an answer.
    let err = models
        .predict(proto::PredictRequest {
            model_id: info.id.clone(),
            inputs: Some(matrix(600_000, 3, &vec![0.1; 1_800_000])),
            jacobian: true,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{}", err.message());
    assert!(
        err.message()
            .starts_with("inputs: 600000 rows would need a 72 MB answer"),
        "{}",
        err.message()
    );
    let err = models
        .predict(proto::PredictRequest {
            model_id: "gp_0123456789abcdef0123456789".into(),
            inputs: Some(matrix(1, 3, &[0.0; 3])),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    let err = models
        .get(proto::GetModelRequest { id: id.clone() })
        .await
        .unwrap_err();
    assert_eq!(
        err.code(),
        Code::InvalidArgument,
        "a data set id is not a model id"
    );

    // A Learn message whose inputs and outputs disagree on the row count.
    let (tx, rx) = tokio::sync::mpsc::channel(2);
    tx.send(proto::LearnRequest {
        model_id: info.id.clone(),
        inputs: Some(matrix(2, 3, &x[..6])),
        outputs: Some(matrix(1, 3, &y[..3])),
        ..Default::default()
    })
    .await
    .unwrap();
    drop(tx);
    let mut stream = models
        .learn(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let err = stream.message().await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message()
            .starts_with("outputs: 1 rows of outputs for 2 rows"),
        "{}",
        err.message()
    );

    // Only the first, good model was stored.
    let list = stored_models(&mut models).await;
    assert_eq!(list.models.len(), 1);
    assert_eq!(list.models[0].id, info.id);

    models
        .delete(proto::DeleteModelRequest {
            id: info.id.clone(),
        })
        .await
        .unwrap();
    let err = models
        .get(proto::GetModelRequest { id: info.id })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
}

/// Adds N(0, sd²) noise (seeded Box–Muller) to every value.
fn noisy(mut v: Vec<f64>, seed: u64, sd: f64) -> Vec<f64> {
    let mut rng = common::SplitMix(seed);
    let mut uniform = || ((rng.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
    for x in &mut v {
        let (a, b) = (uniform(), uniform());
        *x += sd * (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos();
    }
    v
}

/// A wrong transfer: the arm's kinematics with its first two joints swapped.
fn swapped_fk(x: &[f64]) -> Vec<f64> {
    x.chunks_exact(3)
        .flat_map(|q| fk(&[q[1], q[0], q[2]]))
        .collect()
}

fn fitted_request(datasets: Vec<String>, kind: proto::ModelKind) -> proto::TrainModelRequest {
    proto::TrainModelRequest {
        dataset_ids: datasets,
        kind: kind as i32,
        hyper_fit: Some(proto::HyperFitOptions {
            max_rows: 200,
            restarts: 2,
            seed: 3,
        }),
        ..Default::default()
    }
}

fn fit_settings() -> mantra::gp::HyperFitSettings {
    mantra::gp::HyperFitSettings {
        restarts: 2,
        max_rows: 200,
        seed: 3,
        ..Default::default()
    }
}

fn kernel_of(h: &proto::Hyperparameters) -> SeArdParams {
    SeArdParams {
        signal_var: h.signal_variance,
        length_scales: h.length_scales.clone(),
        noise_var: h.noise_variance,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_data_sets_with_defaults_get_a_fitted_noise_each_and_the_wrong_one_weighs_little() {
    let app = spawn_app().await;
    let (x0, y0) = samples(150, 31);
    let y0 = noisy(y0, 32, 0.002);
    let (x1, _) = samples(600, 33);
    let y1 = noisy(swapped_fk(&x1), 34, 0.002);
    let own = upload_fk(&app, &x0, &y0).await;
    let other = upload_fk(&app, &x1, &y1).await;
    let mut models = app.models().await;
    let info = models
        .train(fitted_request(
            vec![own.clone(), other.clone()],
            proto::ModelKind::Exact,
        ))
        .await
        .unwrap()
        .into_inner();
    let t = &info.training;
    assert_eq!(t.len(), 2);
    let h = info.hyperparameters.as_ref().unwrap();
    for (s, rows) in t.iter().zip([150, 600]) {
        assert_eq!(s.noise_mode, proto::NoiseMode::Fitted as i32);
        assert_eq!((s.rows, s.rows_kept, s.rows_filtered), (rows, rows, 0));
        // The fit's stratified subsample: 100 rows of each.
        assert_eq!(s.hyper_fit_rows, 100);
    }
    let (v0, v1) = (t[0].noise_variance.unwrap(), t[1].noise_variance.unwrap());
    assert_eq!(v0, h.noise_variance, "the own noise is the kernel's");
    assert!(v1 > 100.0 * v0, "noise {v0:e} vs {v1:e}");
    // The model fits its own rows and not the wrong ones.
    let (n0, n1) = (t[0].train_nmse.unwrap(), t[1].train_nmse.unwrap());
    assert!(
        n0 < 1e-3 && n1 > 0.1,
        "train nMSE own {n0:e}, transferred {n1:e}"
    );
    assert_eq!(info.samples_seen, 750);
    assert!(info.hyper_fit.is_some() && info.filter_sigma.is_none());

    // The in-process core, called as documented, gives the same model.
    let x: Vec<f64> = x0.iter().chain(&x1).copied().collect();
    let y: Vec<f64> = y0.iter().chain(&y1).copied().collect();
    let data = Dataset::new(&x, 3, &y, 3).unwrap();
    let groups = NoiseGroups::from_counts(&[150, 600], Vec::new()).row_groups;
    let fit = mantra::gp::fit_hyperparameters_grouped(
        &fit_settings(),
        &data,
        &groups,
        &[NoiseMode::Fitted, NoiseMode::Fitted],
        &mantra::work::Work::none(),
    )
    .unwrap();
    assert_eq!(fit.params, kernel_of(h));
    assert_eq!(fit.group_noise_vars, vec![v0, v1]);
    let core = ExactGpParams::new(fit.params.clone())
        .fit_grouped(
            &data,
            &NoiseGroups {
                row_groups: groups,
                noise_vars: fit.group_noise_vars.clone(),
            },
        )
        .unwrap();
    let (xq, _) = samples(40, 35);
    let reference = core.predict(&xq, PredictOptions::default()).unwrap();
    assert_same(
        &predict(&mut models, &info.id, &xq, false).await,
        &reference,
        1e-12,
    );
    // Against the arm's kinematics: the weighted model is accurate; one shared noise is not.
    let truth: Vec<f64> = xq.chunks_exact(3).flat_map(fk).collect();
    let weighted = mantra::gp::nmse(&reference.mean, &truth, 3);
    let mut shared_req = fitted_request(vec![own.clone(), other.clone()], proto::ModelKind::Exact);
    shared_req.dataset_noise = vec![
        proto::DatasetNoise::default(),
        proto::DatasetNoise {
            mode: proto::NoiseMode::Shared as i32,
            value: None,
        },
    ];
    let shared = models.train(shared_req).await.unwrap().into_inner();
    assert_eq!(
        shared.training[1].noise_mode,
        proto::NoiseMode::Shared as i32
    );
    assert_eq!(
        shared.training[1].noise_variance,
        shared.training[0].noise_variance
    );
    let p = predict(&mut models, &shared.id, &xq, false).await;
    let one_noise = mantra::gp::nmse(&values(&p.mean), &truth, 3);
    assert!(
        weighted < 1e-3 && weighted * 20.0 < one_noise,
        "held-out nMSE: per-data-set noise {weighted:e}, one shared noise {one_noise:e}"
    );

    // Get and Export round-trip: the exported exact state holds the rows' groups and the
    // groups' noises, and rebuilds the model bit for bit.
    let got = models
        .get(proto::GetModelRequest {
            id: info.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got, info);
    let fitted = export(&mut models, &info.id).await;
    assert_eq!(fitted.info.as_ref(), Some(&info));
    let Some(proto::fitted_model::State::Exact(state)) = &fitted.state else {
        panic!("an exact model exported as sparse");
    };
    assert_eq!(state.row_groups.len(), 750);
    assert_eq!(state.row_groups.iter().filter(|g| **g == 1).count(), 600);
    assert_eq!(state.group_noise_variances, vec![v0, v1]);
    let (_, rebuilt) = mantra::service::gp_model_from_proto(&fitted).unwrap();
    assert_eq!(
        rebuilt.predict(&xq, PredictOptions::default()).unwrap(),
        reference
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn learn_after_training_on_two_data_sets_uses_the_own_noise() {
    let app = spawn_app().await;
    let (x0, y0) = samples(120, 41);
    let y0 = noisy(y0, 42, 0.002);
    let (x1, _) = samples(300, 43);
    let y1 = noisy(swapped_fk(&x1), 44, 0.002);
    let own = upload_fk(&app, &x0, &y0).await;
    let other = upload_fk(&app, &x1, &y1).await;
    let mut models = app.models().await;
    let mut req = fitted_request(vec![own, other], proto::ModelKind::Sogp);
    req.capacity = Some(80);
    let info = models.train(req).await.unwrap().into_inner();
    let (v0, v1) = (
        info.training[0].noise_variance.unwrap(),
        info.training[1].noise_variance.unwrap(),
    );
    assert!(v1 > 100.0 * v0, "noise {v0:e} vs {v1:e}");

    // The in-process twin: the same kernel, the rows streamed with their data set's noise.
    let kernel = kernel_of(info.hyperparameters.as_ref().unwrap());
    assert_eq!(kernel.noise_var, v0);
    let x: Vec<f64> = x0.iter().chain(&x1).copied().collect();
    let y: Vec<f64> = y0.iter().chain(&y1).copied().collect();
    let params = SogpParams {
        kernel,
        settings: SogpSettings::with_capacity(80),
    };
    let mut twin = params
        .fit_grouped_with(
            &Dataset::new(&x, 3, &y, 3).unwrap(),
            &NoiseGroups::from_counts(&[120, 300], vec![v0, v1]),
            &mantra::work::Work::none(),
        )
        .unwrap();
    let (xq, _) = samples(20, 45);
    assert_same(
        &predict(&mut models, &info.id, &xq, false).await,
        &twin.predict(&xq, PredictOptions::default()).unwrap(),
        1e-12,
    );
    // One sample learned online changes the model exactly as an update with the own noise.
    let (q, p) = ([0.2, -0.4, 0.9], [0.31, 0.12, 0.45]);
    learn_loop(&mut models, &info.id, &q, &p, &q, 1)
        .await
        .unwrap();
    let mut with_other = twin.clone();
    twin.update_with_noise(&q, &p, v0).unwrap();
    with_other.update_with_noise(&q, &p, v1).unwrap();
    let (_, learned) =
        mantra::service::gp_model_from_proto(&export(&mut models, &info.id).await).unwrap();
    let mantra::gp::GpModel::Sparse(learned) = learned else {
        panic!("a sogp model exported as exact");
    };
    assert_eq!(learned.to_state(), twin.to_state());
    assert_ne!(learned.to_state(), with_other.to_state());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_residual_filter_drops_wrong_rows_keeps_right_ones_and_reports_per_data_set() {
    let app = spawn_app().await;
    let (x0, y0) = samples(150, 51);
    let (x1, y1) = samples(200, 52);
    let (x2, y2) = samples(100, 53);
    // The third data set is the arm's kinematics moved by 0.5 m: every row is wrong.
    let far: Vec<f64> = y2.iter().map(|v| v + 0.5).collect();
    let own = upload_fk(&app, &x0, &noisy(y0, 54, 0.002)).await;
    let right = upload_fk(&app, &x1, &noisy(y1, 55, 0.002)).await;
    let wrong = upload_fk(&app, &x2, &noisy(far, 56, 0.002)).await;
    let mut models = app.models().await;
    let mut req = fitted_request(vec![own, right, wrong], proto::ModelKind::Exact);
    req.filter_sigma = Some(4.0);
    let info = models.train(req).await.unwrap().into_inner();
    assert_eq!(info.filter_sigma, Some(4.0));
    let t = &info.training;
    assert_eq!((t[0].rows_kept, t[0].rows_filtered), (150, 0));
    // At 4 predictive standard deviations at least 98 % of the right rows stay.
    assert!(t[1].rows_kept >= 196, "right rows kept: {}", t[1].rows_kept);
    assert_eq!(t[1].rows_kept + t[1].rows_filtered, 200);
    // Every wrong row is dropped: the data set keeps none and has no noise to report.
    assert_eq!(
        (t[2].rows, t[2].rows_kept, t[2].rows_filtered),
        (100, 0, 100)
    );
    assert_eq!(t[2].noise_variance, None);
    assert_eq!(t[2].train_nmse, None);
    assert_eq!(t[2].hyper_fit_rows, 0);
    assert_eq!(info.samples_seen, 150 + t[1].rows_kept);
    assert_eq!(info.basis_vectors as u64, info.samples_seen);
    // The model is the one trained on the kept rows only.
    let (xq, _) = samples(30, 57);
    let truth: Vec<f64> = xq.chunks_exact(3).flat_map(fk).collect();
    let p = predict(&mut models, &info.id, &xq, false).await;
    let e = mantra::gp::nmse(&values(&p.mean), &truth, 3);
    assert!(e < 1e-3, "held-out nMSE {e:e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn given_and_shared_noises_with_given_hyperparameters_train_what_the_core_trains() {
    let app = spawn_app().await;
    let (x0, y0) = samples(80, 61);
    let (x1, _) = samples(120, 62);
    let y1 = swapped_fk(&x1);
    let own = upload_fk(&app, &x0, &y0).await;
    let other = upload_fk(&app, &x1, &y1).await;
    let mut models = app.models().await;
    // Given hyperparameters: the default for the other data set is shared.
    let shared = models
        .train(train_request(
            vec![own.clone(), other.clone()],
            proto::ModelKind::Exact,
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        shared.training[0].noise_mode,
        proto::NoiseMode::Given as i32
    );
    assert_eq!(
        shared.training[1].noise_mode,
        proto::NoiseMode::Shared as i32
    );
    assert_eq!(shared.training[1].noise_variance, Some(kernel().noise_var));
    let fitted = export(&mut models, &shared.id).await;
    let Some(proto::fitted_model::State::Exact(state)) = &fitted.state else {
        panic!("exact expected");
    };
    assert!(
        state.row_groups.is_empty() && state.group_noise_variances.is_empty(),
        "one noise for every row is stored as before per-data-set noise"
    );
    // A given noise for the second data set.
    let mut req = train_request(vec![own, other], proto::ModelKind::Exact);
    req.dataset_noise = vec![
        proto::DatasetNoise::default(),
        proto::DatasetNoise {
            mode: proto::NoiseMode::Given as i32,
            value: Some(0.5),
        },
    ];
    let given = models.train(req).await.unwrap().into_inner();
    assert_eq!(given.training[1].noise_mode, proto::NoiseMode::Given as i32);
    assert_eq!(given.training[1].noise_variance, Some(0.5));
    assert!(given.hyper_fit.is_none());
    let x: Vec<f64> = x0.iter().chain(&x1).copied().collect();
    let y: Vec<f64> = y0.iter().chain(&y1).copied().collect();
    let core = ExactGpParams::new(kernel())
        .fit_grouped(
            &Dataset::new(&x, 3, &y, 3).unwrap(),
            &NoiseGroups::from_counts(&[80, 120], vec![kernel().noise_var, 0.5]),
        )
        .unwrap();
    let (xq, _) = samples(25, 63);
    assert_same(
        &predict(&mut models, &given.id, &xq, false).await,
        &core.predict(&xq, PredictOptions::default()).unwrap(),
        1e-12,
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_noise_settings_and_filters_are_invalid_argument_naming_the_field() {
    let app = spawn_app().await;
    let (x, y) = samples(40, 71);
    let a = upload_fk(&app, &x, &y).await;
    let b = upload_fk(&app, &x, &y).await;
    let small = upload_fk(&app, &x[..24], &y[..24]).await;
    let mut models = app.models().await;
    let noise = |mode: proto::NoiseMode, value: Option<f64>| proto::DatasetNoise {
        mode: mode as i32,
        value,
    };
    let unspecified = proto::DatasetNoise::default();
    let fitted = |noise: Vec<proto::DatasetNoise>| proto::TrainModelRequest {
        dataset_noise: noise,
        ..fitted_request(vec![a.clone(), b.clone()], proto::ModelKind::Sogp)
    };
    let given = |noise: Vec<proto::DatasetNoise>| proto::TrainModelRequest {
        dataset_noise: noise,
        ..train_request(vec![a.clone(), b.clone()], proto::ModelKind::Sogp)
    };
    use proto::NoiseMode::{Fitted, Given};
    let cases: Vec<(proto::TrainModelRequest, &str)> = vec![
        (
            fitted(vec![unspecified, unspecified, unspecified]),
            "dataset_noise[2]: no data set at index 2",
        ),
        (
            fitted(vec![unspecified, noise(Given, Some(-1.0))]),
            "dataset_noise[1].value: must be in (0, 1e4]",
        ),
        (
            fitted(vec![unspecified, noise(Given, Some(2e4))]),
            "dataset_noise[1].value: must be in (0, 1e4]",
        ),
        (
            fitted(vec![unspecified, noise(Given, Some(f64::NAN))]),
            "dataset_noise[1].value: ",
        ),
        (
            fitted(vec![unspecified, noise(Given, None)]),
            "dataset_noise[1].value: mode given needs a value",
        ),
        (
            fitted(vec![unspecified, noise(Fitted, Some(0.1))]),
            "dataset_noise[1].value: applies to mode given only",
        ),
        (
            fitted(vec![noise(Given, Some(0.1))]),
            "dataset_noise[0].mode: the first data set's noise is the kernel's",
        ),
        (given(vec![noise(Fitted, None)]), "dataset_noise[0].mode: "),
        (
            given(vec![unspecified, noise(Fitted, None)]),
            "dataset_noise[1].mode: fitted needs a hyperparameter fit",
        ),
        (
            fitted(vec![
                unspecified,
                proto::DatasetNoise {
                    mode: 9,
                    value: None,
                },
            ]),
            "dataset_noise[1].mode: unknown noise mode 9",
        ),
        (
            proto::TrainModelRequest {
                filter_sigma: Some(0.0),
                ..fitted(vec![])
            },
            "filter_sigma: must be finite and > 0",
        ),
        (
            proto::TrainModelRequest {
                filter_sigma: Some(f64::INFINITY),
                ..fitted(vec![])
            },
            "filter_sigma: must be finite and > 0",
        ),
        (
            proto::TrainModelRequest {
                filter_sigma: Some(3.0),
                ..fitted_request(vec![a.clone()], proto::ModelKind::Sogp)
            },
            "filter_sigma: needs two or more data sets",
        ),
        (
            proto::TrainModelRequest {
                transfer_guard: Some(proto::TransferGuard::default()),
                ..fitted_request(vec![a.clone()], proto::ModelKind::Sogp)
            },
            "transfer_guard: needs two or more data sets",
        ),
        (
            proto::TrainModelRequest {
                transfer_guard: Some(proto::TransferGuard { folds: 1 }),
                ..fitted(vec![])
            },
            "transfer_guard.folds: must be 2..=20 (0 means 5), got 1",
        ),
        (
            proto::TrainModelRequest {
                transfer_guard: Some(proto::TransferGuard { folds: 21 }),
                ..fitted(vec![])
            },
            "transfer_guard.folds: must be 2..=20",
        ),
        (
            proto::TrainModelRequest {
                transfer_guard: Some(proto::TransferGuard { folds: 0 }),
                ..fitted_request(vec![small.clone(), b.clone()], proto::ModelKind::Sogp)
            },
            "transfer_guard.folds: the first data set has 8 rows; 5 held-out blocks need at least 10",
        ),
    ];
    for (req, expected) in cases {
        let err = models.train(req).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{}", err.message());
        assert!(
            err.message().starts_with(expected),
            "{} should start with {expected}",
            err.message()
        );
    }
    // The defaults train.
    models.train(fitted(vec![])).await.unwrap();
    // Only the good model was stored.
    let list = stored_models(&mut models).await;
    assert_eq!(list.models.len(), 1);
}

/// Held-out nMSE of `folds` contiguous blocks of (x, y), each predicted by an exact GP with
/// `kernel` trained on the other rows: the transfer guard's measure of the model without the
/// other data sets, computed here with the core alone.
fn blocked_cv_nmse(x: &[f64], y: &[f64], kernel: &SeArdParams, folds: usize) -> f64 {
    let n = y.len() / 3;
    let var: Vec<f64> = (0..3)
        .map(|j| {
            let col: Vec<f64> = y.iter().skip(j).step_by(3).copied().collect();
            let mean = col.iter().sum::<f64>() / n as f64;
            col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64
        })
        .collect();
    let mut sse = [0.0; 3];
    for b in 0..folds {
        let (lo, hi) = (b * n / folds, (b + 1) * n / folds);
        let keep = |v: &[f64]| -> Vec<f64> { [&v[..lo * 3], &v[hi * 3..]].concat() };
        let (tx, ty) = (keep(x), keep(y));
        let model = ExactGpParams::new(kernel.clone())
            .fit(&Dataset::new(&tx, 3, &ty, 3).unwrap())
            .unwrap();
        let p = model
            .predict(&x[lo * 3..hi * 3], PredictOptions::default())
            .unwrap();
        for (m, t) in p
            .mean
            .chunks_exact(3)
            .zip(y[lo * 3..hi * 3].chunks_exact(3))
        {
            for j in 0..3 {
                sse[j] += (m[j] - t[j]).powi(2);
            }
        }
    }
    (0..3).map(|j| sse[j] / n as f64 / var[j]).sum::<f64>() / 3.0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_transfer_guard_keeps_a_right_transfer_and_drops_a_wrong_one_for_the_own_model() {
    let app = spawn_app().await;
    // Few own rows; a right transfer (the arm's kinematics, more rows) and a wrong one (its
    // first two joints swapped).
    let (x0, y0) = samples(60, 81);
    let y0 = noisy(y0, 82, 0.002);
    let (x1, y1) = samples(400, 83);
    let right_y = noisy(y1, 84, 0.002);
    let wrong_y = noisy(swapped_fk(&x1), 85, 0.002);
    let own = upload_fk(&app, &x0, &y0).await;
    let right = upload_fk(&app, &x1, &right_y).await;
    let wrong = upload_fk(&app, &x1, &wrong_y).await;
    let mut models = app.models().await;
    let guarded = |other: &str| proto::TrainModelRequest {
        transfer_guard: Some(proto::TransferGuard { folds: 4 }),
        ..fitted_request(vec![own.clone(), other.into()], proto::ModelKind::Exact)
    };

    let kept = models.train(guarded(&right)).await.unwrap().into_inner();
    let g = kept.transfer_guard.unwrap();
    assert_eq!(g.folds, 4);
    assert!(g.transfer_kept, "{g:?}");
    assert!(g.with_transfer_nmse < 0.5 * g.own_only_nmse, "{g:?}");
    let t = &kept.training;
    assert_eq!((t[1].rows_kept, t[1].rows_guarded), (400, 0));
    assert_eq!(kept.samples_seen, 460);

    let dropped = models.train(guarded(&wrong)).await.unwrap().into_inner();
    let g = dropped.transfer_guard.unwrap();
    assert!(!g.transfer_kept, "{g:?}");
    assert!(g.with_transfer_nmse > g.own_only_nmse, "{g:?}");
    let t = &dropped.training;
    assert_eq!(
        (
            t[1].rows,
            t[1].rows_kept,
            t[1].rows_filtered,
            t[1].rows_guarded
        ),
        (400, 0, 0, 400)
    );
    assert_eq!((t[1].noise_variance, t[1].train_nmse), (None, None));
    assert_eq!(dropped.samples_seen, 60);

    // The own-only measure is the core's blocked cross-validation with the own rows' kernel,
    // and the dropped model is the model of the own rows alone, bit for bit.
    let alone = models
        .train(fitted_request(vec![own.clone()], proto::ModelKind::Exact))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(alone.hyperparameters, dropped.hyperparameters);
    let kernel = kernel_of(alone.hyperparameters.as_ref().unwrap());
    let reference = blocked_cv_nmse(&x0, &y0, &kernel, 4);
    let rel = (g.own_only_nmse - reference).abs() / reference;
    assert!(rel < 1e-9, "{} vs {reference}", g.own_only_nmse);
    let (xq, _) = samples(25, 86);
    let a = predict(&mut models, &dropped.id, &xq, false).await;
    let b = predict(&mut models, &alone.id, &xq, false).await;
    assert_eq!(values(&a.mean), values(&b.mean));

    // The sparse GP, with fitted and with given hyperparameters (the others then share the
    // kernel's noise): the same decisions.
    for given in [false, true] {
        let sparse = |other: &str| {
            let mut req = guarded(other);
            req.kind = proto::ModelKind::Sogp as i32;
            if given {
                req.hyperparameters = Some(hyper());
                req.hyper_fit = None;
            }
            req
        };
        let kept = models.train(sparse(&right)).await.unwrap().into_inner();
        let dropped = models.train(sparse(&wrong)).await.unwrap().into_inner();
        let (k, d) = (
            kept.transfer_guard.unwrap(),
            dropped.transfer_guard.unwrap(),
        );
        assert!(
            k.transfer_kept && !d.transfer_kept,
            "given {given}: {k:?} {d:?}"
        );
        assert_eq!(dropped.training[1].rows_guarded, 400);
        assert_eq!(dropped.hyper_fit.is_some(), !given);
    }
}

/// The core's sgpr fit with the settings a Train request with `capacity` and
/// `max_iterations` (and the default seed and box) makes.
fn core_sgpr(x: &[f64], y: &[f64], inducing: usize, max_iter: usize) -> mantra::gp::SgprFit {
    let data = Dataset::new(x, 3, y, 3).unwrap();
    let settings = mantra::gp::SgprSettings {
        inducing,
        max_iter,
        ..Default::default()
    };
    mantra::gp::fit_sgpr(
        &settings,
        &mantra::gp::DatasetChunks::new(&data, settings.chunk_rows),
        &mantra::work::Work::none(),
    )
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_sgpr_model_is_the_cores_fit_reports_its_bound_and_learns_online() {
    let app = spawn_app().await;
    let (x, y) = samples(1200, 21);
    let y = noisy(y, 22, 0.01);
    let id = upload_fk(&app, &x, &y).await;
    let mut models = app.models().await;
    let req = proto::TrainModelRequest {
        dataset_ids: vec![id.clone()],
        kind: proto::ModelKind::Sgpr as i32,
        capacity: Some(40),
        max_iterations: Some(25),
        ..Default::default()
    };
    let info = models.train(req).await.unwrap().into_inner();
    assert_eq!(info.kind, proto::ModelKind::Sgpr as i32);
    assert_eq!((info.basis_vectors, info.capacity), (40, 40));
    let core = core_sgpr(&x, &y, 40, 25);
    let fit = info.hyper_fit.clone().expect("fitted");
    assert_eq!(fit.objective, "sgpr_evidence_lower_bound");
    assert_eq!(fit.rows_used, 1200);
    assert_eq!(fit.iterations as usize, core.iterations);
    assert_eq!(fit.stop_reason, core.stop.name());
    assert_eq!(fit.log_marginal_likelihood, core.bound);
    assert_eq!(fit.warnings, core.at_bounds);
    // The bound is reported with the model, and stored with it.
    let got = models
        .get(proto::GetModelRequest {
            id: info.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got.hyper_fit, info.hyper_fit);
    // Predictions are the core model's, bit for bit (the same deterministic fit).
    let (xq, yq) = samples(50, 23);
    let resp = predict(&mut models, &info.id, &xq, true).await;
    let reference = core
        .model
        .predict(
            &xq,
            PredictOptions {
                jacobian: true,
                include_noise: false,
            },
        )
        .unwrap();
    assert_same(&resp, &reference, 0.0);
    // And they are good: 1200 noisy rows of a smooth map, 40 inducing inputs.
    let nmse = mantra::gp::nmse(&values(&resp.mean), &yq, 3);
    assert!(nmse < 1e-3, "held-out nMSE {nmse}");
    // Exported as a sparse GP state with the inducing inputs as basis vectors.
    let exported = export(&mut models, &info.id).await;
    match exported.state {
        Some(proto::fitted_model::State::Sparse(s)) => {
            assert_eq!(s.basis.as_ref().unwrap().rows, 40);
        }
        other => panic!("expected a sparse state, got {other:?}"),
    }
    // It learns online like a sogp model, and stays the core's twin.
    let mut twin = mantra::gp::Sogp::from_state(core.model.to_state()).unwrap();
    let (x1, y1) = samples(30, 24);
    let query = [0.1, 0.4, -0.3];
    let responses = learn_loop(&mut models, &info.id, &x1, &y1, &query, 0)
        .await
        .unwrap();
    assert_eq!(responses.len(), 30);
    for (r, (q, p)) in responses
        .iter()
        .zip(x1.chunks_exact(3).zip(y1.chunks_exact(3)))
    {
        mantra::gp::OnlineRegressor::update(&mut twin, q, p).unwrap();
        let reference = twin.predict(&query, PredictOptions::default()).unwrap();
        assert!(max_rel(&values(&r.mean), &reference.mean) <= 1e-12);
        assert!(r.basis_vectors <= 40);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sgpr_settings_out_of_range_are_invalid_argument_naming_the_field() {
    let app = spawn_app().await;
    let (x, y) = samples(100, 25);
    let id = upload_fk(&app, &x, &y).await;
    let other = upload_fk(&app, &x, &y).await;
    let mut models = app.models().await;
    let base = proto::TrainModelRequest {
        dataset_ids: vec![id.clone()],
        kind: proto::ModelKind::Sgpr as i32,
        ..Default::default()
    };
    let cases: Vec<(&str, proto::TrainModelRequest)> = vec![
        (
            "capacity",
            proto::TrainModelRequest {
                capacity: Some(0),
                ..base.clone()
            },
        ),
        (
            "capacity",
            proto::TrainModelRequest {
                capacity: Some(1201),
                ..base.clone()
            },
        ),
        (
            "tolerance",
            proto::TrainModelRequest {
                tolerance: Some(0.1),
                ..base.clone()
            },
        ),
        (
            "max_rows",
            proto::TrainModelRequest {
                max_rows: Some(10),
                ..base.clone()
            },
        ),
        (
            "max_iterations",
            proto::TrainModelRequest {
                max_iterations: Some(1001),
                ..base.clone()
            },
        ),
        (
            "max_iterations",
            proto::TrainModelRequest {
                kind: proto::ModelKind::Exact as i32,
                max_iterations: Some(5),
                ..base.clone()
            },
        ),
        (
            "dataset_noise[1].mode",
            proto::TrainModelRequest {
                dataset_ids: vec![id.clone(), other.clone()],
                dataset_noise: vec![
                    proto::DatasetNoise::default(),
                    proto::DatasetNoise {
                        mode: proto::NoiseMode::Fitted as i32,
                        value: None,
                    },
                ],
                ..base.clone()
            },
        ),
    ];
    for (field, req) in cases {
        let err = models.train(req).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{field}: {err:?}");
        assert!(
            err.message().starts_with(field),
            "{field}: {}",
            err.message()
        );
    }
    let list = stored_models(&mut models).await;
    assert!(list.models.is_empty(), "nothing stored");
    // Two data sets share one noise with sgpr, and train.
    let info = models
        .train(proto::TrainModelRequest {
            dataset_ids: vec![id, other],
            capacity: Some(20),
            max_iterations: Some(5),
            ..base
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.training.len(), 2);
    assert_eq!(info.training[1].noise_mode, proto::NoiseMode::Shared as i32);
}
