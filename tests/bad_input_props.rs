//! Random finite extremes (±1e300, 1e-300, 0, f64::MAX, subnormals, huge and tiny rates and
//! sizes) for Upload, Resample, Fit and Train against one real server. Whatever the input, the
//! server answers (health afterwards), never with INTERNAL, and a refused request stores
//! nothing. Few seeded cases per property, so the file runs in seconds.

mod common;

use common::{TestApp, spawn_app, upload};
use mantra::proto;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use std::sync::OnceLock;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

/// One server for every property, on a runtime that outlives each case.
fn app() -> &'static (tokio::runtime::Runtime, TestApp) {
    static APP: OnceLock<(tokio::runtime::Runtime, TestApp)> = OnceLock::new();
    APP.get_or_init(|| {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let app = rt.block_on(spawn_app());
        (rt, app)
    })
}

/// Cases of different properties must not interleave: each compares stored counts before and
/// after its request on the one shared server.
fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

/// 24 cases, seeded per property, no shrinking past a few steps (each case is a few RPCs).
fn runner(seed: u8) -> TestRunner {
    let config = Config {
        cases: 24,
        max_shrink_iters: 16,
        failure_persistence: None,
        ..Config::default()
    };
    TestRunner::new_with_rng(
        config,
        TestRng::from_seed(RngAlgorithm::ChaCha, &[seed; 32]),
    )
}

/// A finite value from the extremes, or an ordinary one.
fn extreme() -> impl Strategy<Value = f64> {
    prop_oneof![
        Just(0.0),
        Just(-0.0),
        Just(1e300),
        Just(-1e300),
        Just(1e-300),
        Just(-1e-300),
        Just(f64::MAX),
        Just(f64::MIN),
        Just(f64::MIN_POSITIVE),
        Just(5e-324),
        -10.0..10.0f64,
        -10.0..10.0f64,
    ]
}

/// Stored data sets, alignments and models.
async fn counts(app: &TestApp) -> (usize, usize, usize) {
    let req = || (1000, String::new());
    let (page_size, page_token) = req();
    let d = app
        .datasets()
        .await
        .list(proto::ListDatasetsRequest {
            page_size,
            page_token,
        })
        .await
        .unwrap()
        .into_inner()
        .datasets
        .len();
    let (page_size, page_token) = req();
    let a = app
        .alignments()
        .await
        .list(proto::ListAlignmentsRequest {
            page_size,
            page_token,
        })
        .await
        .unwrap()
        .into_inner()
        .alignments
        .len();
    let (page_size, page_token) = req();
    let m = app
        .models()
        .await
        .list(proto::ListModelsRequest {
            page_size,
            page_token,
        })
        .await
        .unwrap()
        .into_inner()
        .models
        .len();
    (d, a, m)
}

async fn serving(app: &TestApp) -> bool {
    let mut health = HealthClient::new(app.channel().await);
    let r = health
        .check(HealthCheckRequest {
            service: String::new(),
        })
        .await;
    matches!(r, Ok(r) if r.get_ref().status == ServingStatus::Serving as i32)
}

/// The outcome of one request: on success `stored` more of the counted kind, on failure none
/// and never INTERNAL; the server still serves.
async fn check<T>(
    app: &TestApp,
    before: (usize, usize, usize),
    result: Result<T, tonic::Status>,
    stored: (usize, usize, usize),
) -> Result<(), TestCaseError> {
    let after = counts(app).await;
    match result {
        Ok(_) => prop_assert_eq!(
            after,
            (
                before.0 + stored.0,
                before.1 + stored.1,
                before.2 + stored.2
            )
        ),
        Err(status) => {
            prop_assert_ne!(status.code(), Code::Internal, "{}", status.message());
            prop_assert_ne!(status.code(), Code::Unknown, "{}", status.message());
            prop_assert_eq!(after, before, "a refused request stored something");
        }
    }
    prop_assert!(serving(app).await, "the server stopped serving");
    Ok(())
}

/// Rows × columns of extremes.
fn table(max_rows: usize, cols: usize) -> impl Strategy<Value = Vec<f64>> {
    (0..=max_rows).prop_flat_map(move |rows| prop::collection::vec(extreme(), rows * cols))
}

#[test]
fn uploads_of_extreme_values_never_fail_inside_the_server() {
    let (rt, app) = app();
    runner(1)
        .run(&(1..4usize, table(12, 3)), |(cols, values)| {
            let _serial = one_at_a_time();
            rt.block_on(async {
                let values = &values[..values.len() / 3 * cols];
                let names: Vec<String> = (1..=cols).map(|i| format!("q{i}")).collect();
                let names: Vec<&str> = names.iter().map(String::as_str).collect();
                let before = counts(app).await;
                let mut client = app.datasets().await;
                let r = upload(&mut client, "extreme", &names, values, 40).await;
                check(app, before, r, (1, 0, 0)).await
            })
        })
        .unwrap();
}

fn rate() -> impl Strategy<Value = f64> {
    prop_oneof![
        Just(1e-300),
        Just(1e-12),
        Just(1.0),
        Just(500.0),
        Just(1e12),
        Just(1e300),
        Just(f64::MAX),
        Just(f64::MIN_POSITIVE),
        Just(5e-324),
        Just(0.0),
        Just(-1.0),
    ]
}

#[test]
fn resampling_extreme_times_and_rates_never_fails_inside_the_server() {
    let (rt, app) = app();
    let times = prop::collection::vec(extreme(), 4..10).prop_map(|mut t| {
        t.sort_by(f64::total_cmp);
        t.dedup();
        t
    });
    runner(2)
        .run(
            &(times, prop::collection::vec(extreme(), 10), rate()),
            |(t, q, rate_hz)| {
                let _serial = one_at_a_time();
                rt.block_on(async {
                    let values: Vec<f64> = t.iter().zip(&q).flat_map(|(t, q)| [*t, *q]).collect();
                    let mut client = app.datasets().await;
                    let Ok(info) = upload(&mut client, "timed", &["t", "q1"], &values, 64).await
                    else {
                        return Ok(());
                    };
                    let before = counts(app).await;
                    let r = client
                        .resample(proto::ResampleDatasetRequest {
                            id: info.id,
                            grid: Some(proto::resample_dataset_request::Grid::RateHz(rate_hz)),
                            ..Default::default()
                        })
                        .await;
                    check(app, before, r, (1, 0, 0)).await
                })
            },
        )
        .unwrap();
}

fn latent_dim() -> impl Strategy<Value = u32> {
    prop_oneof![
        Just(0),
        Just(1),
        Just(2),
        Just(3),
        Just(1_000_000_001),
        Just(u32::MAX)
    ]
}

fn method() -> impl Strategy<Value = proto::AlignmentMethod> {
    prop_oneof![
        Just(proto::AlignmentMethod::Direct),
        Just(proto::AlignmentMethod::Rough),
    ]
}

#[test]
fn fits_and_sweeps_of_extreme_data_never_fail_inside_the_server() {
    let (rt, app) = app();
    runner(3)
        .run(
            &(table(16, 3), table(16, 2), latent_dim(), method()),
            |(s, t, latent_dim, method)| {
                let _serial = one_at_a_time();
                rt.block_on(async {
                    let mut client = app.datasets().await;
                    let Ok(si) = upload(&mut client, "s", &["q1", "q2", "q3"], &s, 64).await else {
                        return Ok(());
                    };
                    let Ok(ti) = upload(&mut client, "t", &["q1", "q2"], &t, 64).await else {
                        return Ok(());
                    };
                    let before = counts(app).await;
                    let mut alignments = app.alignments().await;
                    let r = alignments
                        .fit(proto::FitAlignmentRequest {
                            source_dataset_id: si.id.clone(),
                            target_dataset_id: ti.id.clone(),
                            method: method as i32,
                            latent_dim,
                            ..Default::default()
                        })
                        .await;
                    check(app, before, r, (0, 1, 0)).await?;
                    let before = counts(app).await;
                    let r = alignments
                        .sweep(proto::SweepRequest {
                            source_dataset_id: si.id,
                            target_dataset_id: ti.id,
                            max_dim: latent_dim,
                            ..Default::default()
                        })
                        .await;
                    check(app, before, r, (0, 0, 0)).await
                })
            },
        )
        .unwrap();
}

fn hyper() -> impl Strategy<Value = Option<proto::Hyperparameters>> {
    let positive = prop_oneof![
        Just(1e-300),
        Just(1e300),
        Just(f64::MAX),
        Just(5e-324),
        Just(1e-4),
        Just(1.0),
        Just(1e4),
    ];
    prop_oneof![
        Just(None),
        (
            prop::collection::vec(positive.clone(), 2),
            positive.clone(),
            positive
        )
            .prop_map(|(length_scales, signal_variance, noise_variance)| {
                Some(proto::Hyperparameters {
                    length_scales,
                    signal_variance,
                    noise_variance,
                })
            }),
    ]
}

#[test]
fn trains_on_extreme_data_never_fail_inside_the_server() {
    let (rt, app) = app();
    let kind = prop_oneof![Just(proto::ModelKind::Exact), Just(proto::ModelKind::Sogp)];
    let capacity = prop_oneof![
        Just(None),
        Just(Some(1)),
        Just(Some(1200)),
        Just(Some(1201))
    ];
    runner(4)
        .run(
            &(table(14, 3), kind, hyper(), capacity),
            |(values, kind, hyperparameters, capacity)| {
                let _serial = one_at_a_time();
                rt.block_on(async {
                    let mut client = app.datasets().await;
                    let Ok(info) = upload(&mut client, "fk", &["q1", "q2", "x"], &values, 64).await
                    else {
                        return Ok(());
                    };
                    let before = counts(app).await;
                    let r = app
                        .models()
                        .await
                        .train(proto::TrainModelRequest {
                            dataset_ids: vec![info.id],
                            kind: kind as i32,
                            hyperparameters,
                            capacity: capacity.filter(|_| kind == proto::ModelKind::Sogp),
                            hyper_fit: Some(proto::HyperFitOptions {
                                restarts: 1,
                                ..Default::default()
                            }),
                            ..Default::default()
                        })
                        .await;
                    check(app, before, r, (0, 0, 1)).await
                })
            },
        )
        .unwrap();
}
