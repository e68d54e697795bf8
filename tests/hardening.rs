//! Extreme but finite input against a real server: each case is a request, the code it must get,
//! the field or phrase its message must carry, and a check that nothing was stored.

mod common;

use common::{TestApp, cli_args, json_of, mantra, spawn_app, upload};
use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
use mantra::proto;
use tonic::Code;

/// Stored data sets, alignments and models.
async fn counts(app: &TestApp) -> (usize, usize, usize) {
    let datasets = app
        .datasets()
        .await
        .list(proto::ListDatasetsRequest {
            page_size: 1000,
            page_token: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .datasets
        .len();
    let alignments = app
        .alignments()
        .await
        .list(proto::ListAlignmentsRequest {
            page_size: 1000,
            page_token: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .alignments
        .len();
    let models = app
        .models()
        .await
        .list(proto::ListModelsRequest {
            page_size: 1000,
            page_token: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .models
        .len();
    (datasets, alignments, models)
}

/// Asserts the code and every phrase of the message.
fn assert_refused<T: std::fmt::Debug>(
    result: Result<tonic::Response<T>, tonic::Status>,
    code: Code,
    phrases: &[&str],
) -> String {
    let status = result.expect_err("the request must be refused");
    let message = status.message().to_string();
    assert_eq!(status.code(), code, "{message}");
    for phrase in phrases {
        assert!(message.contains(phrase), "'{message}' lacks '{phrase}'");
    }
    message
}

/// A data set `t, q1, q2` whose times are `time(k)` and whose values are smooth.
async fn upload_timed(app: &TestApp, rows: usize, time: impl Fn(usize) -> f64) -> String {
    let mut values = Vec::new();
    for k in 0..rows {
        let x = k as f64 / rows as f64;
        values.extend([time(k), x.sin(), x.cos()]);
    }
    let mut client = app.datasets().await;
    upload(&mut client, "timed", &["t", "q1", "q2"], &values, 64 << 10)
        .await
        .unwrap()
        .id
}

fn resample_at(id: &str, rate_hz: f64) -> proto::ResampleDatasetRequest {
    proto::ResampleDatasetRequest {
        id: id.into(),
        grid: Some(proto::resample_dataset_request::Grid::RateHz(rate_hz)),
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resample_at_1e12_hz_of_three_seconds_is_resource_exhausted_naming_rate_hz() {
    let app = spawn_app().await;
    let id = upload_timed(&app, 31, |k| k as f64 * 0.1).await;
    let before = counts(&app).await;
    let result = app.datasets().await.resample(resample_at(&id, 1e12)).await;
    assert_refused(result, Code::ResourceExhausted, &["rate_hz", "output rows"]);
    assert_eq!(counts(&app).await, before, "nothing stored");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resample_of_times_reaching_1e300_is_resource_exhausted_not_a_panic() {
    let app = spawn_app().await;
    let id = upload_timed(&app, 11, |k| k as f64 * 1e299).await;
    let before = counts(&app).await;
    let result = app.datasets().await.resample(resample_at(&id, 1.0)).await;
    assert_refused(
        result,
        Code::ResourceExhausted,
        &["rate_hz", "more than 1.8446744073709552e19 output rows"],
    );
    assert_eq!(counts(&app).await, before, "nothing stored");
    assert!(
        app.datasets()
            .await
            .get(proto::GetDatasetRequest { id })
            .await
            .is_ok()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resample_of_times_1e_300_apart_names_the_time_step_not_a_nan_value() {
    let app = spawn_app().await;
    let id = upload_timed(&app, 20, |k| k as f64 * 1e-300).await;
    let before = counts(&app).await;
    let result = app.datasets().await.resample(resample_at(&id, 1e300)).await;
    let message = assert_refused(
        result,
        Code::InvalidArgument,
        &["time", "time column 0", "step of 1.000e-300", "too small"],
    );
    assert!(
        !message.contains("NaN") && !message.contains("q1"),
        "{message}"
    );
    assert_eq!(counts(&app).await, before, "nothing stored");
}

const INPUTS: [&str; 3] = ["q1", "q2", "q3"];
const OUTPUTS: [&str; 3] = ["x", "y", "z"];

/// 40 rows of a smooth map q → (x, y, z), with input column `scaled` multiplied by `factor`.
async fn upload_fk(app: &TestApp, scaled: usize, factor: f64) -> String {
    let mut values = Vec::new();
    for k in 0..40 {
        let q = [
            (k as f64 * 0.37).sin(),
            (k as f64 * 0.21).cos(),
            (k as f64 * 0.13).sin(),
        ];
        let mut row = vec![
            q[0],
            q[1],
            q[2],
            q[0].cos() + q[1],
            q[1].sin() * q[2],
            q[0] + q[2],
        ];
        row[scaled] *= factor;
        values.extend(row);
    }
    let names: Vec<&str> = INPUTS.iter().chain(&OUTPUTS).copied().collect();
    let mut client = app.datasets().await;
    upload(&mut client, "fk", &names, &values, 64 << 10)
        .await
        .unwrap()
        .id
}

fn hyper() -> proto::Hyperparameters {
    proto::Hyperparameters {
        length_scales: vec![1.0; 3],
        signal_variance: 1.0,
        noise_variance: 1e-4,
    }
}

fn train(id: &str, kind: proto::ModelKind, h: proto::Hyperparameters) -> proto::TrainModelRequest {
    proto::TrainModelRequest {
        dataset_ids: vec![id.into()],
        kind: kind as i32,
        hyperparameters: Some(h),
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_exact_gp_on_a_column_scaled_by_1e300_is_invalid_argument_naming_the_column() {
    let app = spawn_app().await;
    let id = upload_fk(&app, 1, 1e300).await;
    let before = counts(&app).await;
    let result = app
        .models()
        .await
        .train(train(&id, proto::ModelKind::Exact, hyper()))
        .await;
    let message = assert_refused(result, Code::InvalidArgument, &["inputs: ", "'q2'"]);
    assert!(message.contains("rescale"), "{message}");
    assert_eq!(counts(&app).await, before, "nothing stored");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_output_column_scaled_by_1e300_is_named_under_outputs() {
    let app = spawn_app().await;
    let id = upload_fk(&app, 4, 1e300).await;
    let before = counts(&app).await;
    let result = app
        .models()
        .await
        .train(train(&id, proto::ModelKind::Exact, hyper()))
        .await;
    assert_refused(result, Code::InvalidArgument, &["outputs: ", "'y'"]);
    assert_eq!(counts(&app).await, before, "nothing stored");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_sparse_gps_standardizer_message_names_the_field_once() {
    let app = spawn_app().await;
    let id = upload_fk(&app, 0, 1e300).await;
    let before = counts(&app).await;
    let result = app
        .models()
        .await
        .train(train(&id, proto::ModelKind::Sogp, hyper()))
        .await;
    let message = assert_refused(result, Code::InvalidArgument, &["inputs: ", "'q1'"]);
    assert_eq!(message.matches("inputs").count(), 1, "{message}");
    assert_eq!(message.matches("too spread out").count(), 1, "{message}");
    assert_eq!(counts(&app).await, before, "nothing stored");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hyperparameters_outside_the_kernels_ranges_are_invalid_argument_naming_the_member() {
    let app = spawn_app().await;
    let id = upload_fk(&app, 0, 1.0).await;
    let before = counts(&app).await;
    let cases = [
        (
            proto::Hyperparameters {
                length_scales: vec![1.0, 1e-300, 1.0],
                ..hyper()
            },
            "hyperparameters.length_scales: must be in [1e-4, 1e4]",
        ),
        (
            proto::Hyperparameters {
                signal_variance: 1e308,
                ..hyper()
            },
            "hyperparameters.signal_variance: must be in [1e-6, 1e6]",
        ),
        (
            proto::Hyperparameters {
                noise_variance: 1e300,
                ..hyper()
            },
            "hyperparameters.noise_variance: ",
        ),
    ];
    let mut models = app.models().await;
    for kind in [proto::ModelKind::Exact, proto::ModelKind::Sogp] {
        for (h, expected) in &cases {
            let result = models.train(train(&id, kind, h.clone())).await;
            assert_refused(result, Code::InvalidArgument, &[expected]);
        }
    }
    assert_eq!(counts(&app).await, before, "nothing stored");
}

/// Uploads paired synthetic data; source column `scaled` (if any) is multiplied by 1e300.
async fn upload_pair(
    app: &TestApp,
    spec: LatentLinearSpec,
    scaled: Option<usize>,
) -> (String, String) {
    let (mut s, t) = LatentLinear::new(spec).generate();
    if let Some(c) = scaled {
        for row in s.chunks_exact_mut(spec.source_cols) {
            row[c] *= 1e300;
        }
    }
    let names = |n: usize| (1..=n).map(|i| format!("q{i}")).collect::<Vec<_>>();
    let (sn, tn) = (names(spec.source_cols), names(spec.target_cols));
    let sn: Vec<&str> = sn.iter().map(String::as_str).collect();
    let tn: Vec<&str> = tn.iter().map(String::as_str).collect();
    let mut client = app.datasets().await;
    let si = upload(&mut client, "master", &sn, &s, 1 << 20)
        .await
        .unwrap();
    let ti = upload(&mut client, "wam", &tn, &t, 1 << 20).await.unwrap();
    (si.id, ti.id)
}

fn spec(rows: usize, ds: usize, dt: usize, r: usize, noise: f64) -> LatentLinearSpec {
    LatentLinearSpec {
        rows,
        source_cols: ds,
        target_cols: dt,
        latent_dim: r,
        noise_sd: noise,
        offset: 1.0,
        seed: 11,
    }
}

fn fit(pair: &(String, String), latent_dim: u32) -> proto::FitAlignmentRequest {
    proto::FitAlignmentRequest {
        source_dataset_id: pair.0.clone(),
        target_dataset_id: pair.1.clone(),
        method: proto::AlignmentMethod::Direct as i32,
        latent_dim,
        ..Default::default()
    }
}

fn sweep(pair: &(String, String), max_dim: u32) -> proto::SweepRequest {
    proto::SweepRequest {
        source_dataset_id: pair.0.clone(),
        target_dataset_id: pair.1.clone(),
        method: proto::AlignmentMethod::Direct as i32,
        max_dim,
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fit_with_a_column_scaled_by_1e300_names_that_column() {
    let app = spawn_app().await;
    let pair = upload_pair(&app, spec(200, 4, 3, 2, 0.01), Some(2)).await;
    let before = counts(&app).await;
    for method in [
        proto::AlignmentMethod::Direct,
        proto::AlignmentMethod::Rough,
    ] {
        let request = proto::FitAlignmentRequest {
            method: method as i32,
            ..fit(&pair, 1)
        };
        let result = app.alignments().await.fit(request).await;
        assert_refused(
            result,
            Code::InvalidArgument,
            &["source_columns: ", "column 'q3'", "rescale"],
        );
    }
    let result = app.alignments().await.sweep(sweep(&pair, 2)).await;
    assert_refused(result, Code::InvalidArgument, &["source_columns: ", "'q3'"]);
    assert_eq!(counts(&app).await, before, "nothing stored");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_latent_dim_of_a_billion_is_invalid_argument_naming_latent_dim() {
    let app = spawn_app().await;
    let pair = upload_pair(&app, spec(100, 4, 3, 2, 0.01), None).await;
    let before = counts(&app).await;
    let result = app.alignments().await.fit(fit(&pair, 1_000_000_001)).await;
    assert_refused(
        result,
        Code::InvalidArgument,
        &["latent_dim: ", "latent_dim = 1000000001"],
    );
    assert_eq!(counts(&app).await, before, "nothing stored");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sweep_on_data_without_rank_is_invalid_argument_naming_max_dim() {
    let app = spawn_app().await;
    // Constant columns: rank 0 on both sides.
    let values: Vec<f64> = (0..40).flat_map(|_| [1.0, 2.0]).collect();
    let mut client = app.datasets().await;
    let a = upload(&mut client, "a", &["q1", "q2"], &values, 1 << 20)
        .await
        .unwrap();
    let b = upload(&mut client, "b", &["q1", "q2"], &values, 1 << 20)
        .await
        .unwrap();
    let before = counts(&app).await;
    let pair = (a.id, b.id);
    for max_dim in [0, 3] {
        let result = app.alignments().await.sweep(sweep(&pair, max_dim)).await;
        assert_refused(
            result,
            Code::InvalidArgument,
            &["max_dim: ", "rank of the source data (0)"],
        );
    }
    assert_eq!(counts(&app).await, before, "nothing stored");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sweep_above_the_rank_stops_at_the_target_rank_and_says_so() {
    let app = spawn_app().await;
    let pair = upload_pair(&app, spec(600, 32, 28, 30, 0.05), None).await;
    let before = counts(&app).await;
    let response = app
        .alignments()
        .await
        .sweep(sweep(&pair, 32))
        .await
        .unwrap()
        .into_inner();
    let js: Vec<u32> = response.points.iter().map(|p| p.latent_dim).collect();
    assert_eq!(js, (1..=28).collect::<Vec<_>>());
    assert_eq!(response.max_dim_used, 28);
    assert_eq!(response.capped_by, "target");
    assert_eq!((response.source_rank, response.target_rank), (32, 28));
    assert_eq!(response.rule, "log-mse-knee");
    assert_eq!(response.rule_threshold, 0.05);
    assert!(response.rule_description.contains("0.05"));

    let out = mantra(cli_args(
        &app.url,
        &[
            "align",
            "sweep",
            "--source",
            &pair.0,
            "--target",
            &pair.1,
            "--max-dim",
            "32",
            "--json",
        ],
    ))
    .await;
    let json = json_of(&out);
    assert_eq!(json["max_dim"], 28);
    assert_eq!(json["capped_by"], "target");
    assert_eq!(json["note"], "capped at 28 by the target's rank");
    assert_eq!(json["rule"], "log-mse-knee");
    assert_eq!(json["threshold"], 0.05);
    assert_eq!(json["points"].as_array().unwrap().len(), 28);
    assert_eq!(counts(&app).await, before, "a sweep stores nothing");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sweep_within_the_ranks_is_not_capped_and_has_no_note() {
    let app = spawn_app().await;
    let pair = upload_pair(&app, spec(300, 5, 4, 3, 0.01), None).await;
    let response = app
        .alignments()
        .await
        .sweep(sweep(&pair, 3))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        (response.max_dim_used, response.capped_by.as_str()),
        (3, "")
    );
    let out = mantra(cli_args(
        &app.url,
        &[
            "align",
            "sweep",
            "--source",
            &pair.0,
            "--target",
            &pair.1,
            "--max-dim",
            "3",
            "--json",
        ],
    ))
    .await;
    let json = json_of(&out);
    assert!(json["note"].is_null(), "{json}");
    assert_eq!(json["capped_by"], "");
}
