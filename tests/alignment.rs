//! `AlignmentService` against a real server: fits on uploaded data agree with the in-process
//! core, transfers recover noise-free truth, exports decode, sweeps pick the true rank, and
//! every error of the table has its status.

mod common;

use common::{download, max_abs_diff, run_job, spawn_app, transform_rows as transform, upload};
use mantra::align::synthetic::{
    LatentLinear, LatentLinearSpec, PeriodicCurve, PeriodicCurveSpec, planar_arm_rows,
    signed_permutation_of_four,
};
use mantra::align::{
    DirectParams, PairedSlices, RoughParams, SignPolicy, SliceSource, fit_direct, fit_rough,
};
use mantra::codec::{decode_f64s, encode_f64s};
use mantra::proto;
use mantra::proto::job_spec::Kind;
use prost::Message;
use tonic::Code;

fn names(prefix: &str, n: usize) -> Vec<String> {
    (1..=n).map(|i| format!("{prefix}{i}")).collect()
}

fn spec(rows: usize, ds: usize, dt: usize, r: usize, noise: f64, seed: u64) -> LatentLinearSpec {
    LatentLinearSpec {
        rows,
        source_cols: ds,
        target_cols: dt,
        latent_dim: r,
        noise_sd: noise,
        offset: 1.0,
        seed,
    }
}

struct Pair {
    source_id: String,
    target_id: String,
    source_sha: String,
    s: Vec<f64>,
    t: Vec<f64>,
}

/// Uploads seeded paired data: source columns q1..q{ds}, target columns q1..q{dt}, in
/// messages of 10 000 bytes so stored chunks do not line up across the two sides.
async fn upload_pair(app: &common::TestApp, spec: LatentLinearSpec) -> Pair {
    let (s, t) = LatentLinear::new(spec).generate();
    let mut client = app.datasets().await;
    let sn = names("q", spec.source_cols);
    let tn = names("q", spec.target_cols);
    let sn: Vec<&str> = sn.iter().map(String::as_str).collect();
    let tn: Vec<&str> = tn.iter().map(String::as_str).collect();
    let si = upload(&mut client, "master", &sn, &s, 10_000)
        .await
        .unwrap();
    let ti = upload(&mut client, "wam", &tn, &t, 10_000).await.unwrap();
    Pair {
        source_id: si.id,
        target_id: ti.id,
        source_sha: si.sha256,
        s,
        t,
    }
}

fn fit_request(p: &Pair, method: proto::AlignmentMethod, j: u32) -> proto::FitAlignmentRequest {
    proto::FitAlignmentRequest {
        source_dataset_id: p.source_id.clone(),
        target_dataset_id: p.target_id.clone(),
        method: method as i32,
        latent_dim: j,
        ..Default::default()
    }
}

/// A transform of the stored data set `dataset_id` with alignment `alignment_id`.
fn transform_request(alignment_id: &str, dataset_id: &str) -> proto::TransformRequest {
    proto::TransformRequest {
        alignment_id: alignment_id.into(),
        input: Some(proto::transform_request::Input::DatasetId(
            dataset_id.into(),
        )),
        ..Default::default()
    }
}

fn mean_cov(data: &[f64], cols: usize) -> (Vec<f64>, Vec<f64>) {
    let n = (data.len() / cols) as f64;
    let mut mean = vec![0.0; cols];
    for row in data.chunks(cols) {
        for (m, v) in mean.iter_mut().zip(row) {
            *m += v / n;
        }
    }
    let mut cov = vec![0.0; cols * cols];
    for row in data.chunks(cols) {
        for i in 0..cols {
            for j in 0..cols {
                cov[i * cols + j] += (row[i] - mean[i]) * (row[j] - mean[j]) / n;
            }
        }
    }
    (mean, cov)
}

/// The in-process core's direct fit of `p` at latent dimension `j`, and its transfer of the
/// whole source: what the service's transform must return.
fn core_direct_transfer(p: &Pair, ds: usize, dt: usize, j: usize) -> Vec<f64> {
    let core = fit_direct(
        &PairedSlices::new(&p.s, ds, &p.t, dt),
        &DirectParams::new(j),
    )
    .unwrap();
    core.transformer().transfer_chunk(&p.s).unwrap()
}

/// A transform whose output is larger than one stream message (60 000 rows × 5 columns, 2.4
/// MB) arrives as messages of whole rows of at most about 1 MiB, each `rows` matching its
/// bytes, the columns on the first only, and together the core's transfer in order.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_large_transform_streams_whole_rows_in_messages_of_about_a_mebibyte() {
    let app = spawn_app().await;
    let p = upload_pair(&app, spec(60_000, 6, 5, 3, 0.0, 11)).await;
    let mut client = app.alignments().await;
    let fitted = client
        .fit(fit_request(&p, proto::AlignmentMethod::Direct, 3))
        .await
        .unwrap()
        .into_inner();
    let expected = core_direct_transfer(&p, 6, 5, 3);
    let mut stream = client
        .transform(transform_request(&fitted.id, &p.source_id))
        .await
        .unwrap()
        .into_inner();
    let (mut values, mut messages) = (Vec::new(), 0);
    while let Some(m) = stream.message().await.unwrap() {
        assert_eq!(m.data.len() as u64, m.rows * 5 * 8, "message {messages}");
        assert!(m.data.len() <= (1 << 20), "{} bytes", m.data.len());
        assert_eq!(m.columns.is_empty(), messages > 0, "message {messages}");
        values.extend(decode_f64s(&m.data).unwrap());
        messages += 1;
    }
    assert!(messages >= 3, "{messages} messages");
    assert!(max_abs_diff(&values, &expected) < 1e-9);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_direct_fit_transfers_noise_free_data_to_the_truth_and_matches_the_core() {
    let app = spawn_app().await;
    let p = upload_pair(&app, spec(3000, 6, 5, 3, 0.0, 7)).await;
    let mut client = app.alignments().await;
    let fitted = client
        .fit(fit_request(&p, proto::AlignmentMethod::Direct, 3))
        .await
        .unwrap()
        .into_inner();
    assert!(fitted.id.starts_with("al_"));
    assert_eq!(fitted.latent_dim, 3);
    assert!(fitted.train_mse.unwrap() < 1e-12, "{:?}", fitted.train_mse);

    let expected = core_direct_transfer(&p, 6, 5, 3);

    let (columns, rows, stored) = transform(
        &mut client,
        proto::TransformRequest {
            store_as: "master-as-wam".into(),
            ..transform_request(&fitted.id, &p.source_id)
        },
    )
    .await
    .unwrap();
    let column_names: Vec<&str> = columns.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(column_names, ["q1", "q2", "q3", "q4", "q5"]);
    assert!(max_abs_diff(&rows, &expected) < 1e-9, "service vs core");
    assert!(max_abs_diff(&rows, &p.t) < 1e-9, "service vs truth");

    let stored = stored.expect("store_as returns the new data set");
    assert_eq!((stored.rows, stored.cols), (3000, 5));
    let (_, bytes) = download(&mut app.datasets().await, &stored.id)
        .await
        .unwrap();
    assert_eq!(
        decode_f64s(&bytes).unwrap(),
        rows,
        "stored rows are the streamed rows"
    );

    let inline = proto::Matrix {
        rows: 10,
        cols: 6,
        data: encode_f64s(&p.s[..60]),
    };
    let (_, inline_rows, none) = transform(
        &mut client,
        proto::TransformRequest {
            alignment_id: fitted.id.clone(),
            input: Some(proto::transform_request::Input::Rows(inline)),
            ..Default::default()
        },
    )
    .await
    .unwrap();
    assert!(none.is_none());
    assert_eq!(
        inline_rows,
        rows[..50],
        "inline rows transfer like stored ones"
    );

    let mut with_nan = p.s[..12].to_vec();
    with_nan[7] = f64::NAN;
    let err = transform(
        &mut client,
        proto::TransformRequest {
            alignment_id: fitted.id.clone(),
            input: Some(proto::transform_request::Input::Rows(proto::Matrix {
                rows: 2,
                cols: 6,
                data: encode_f64s(&with_nan),
            })),
            ..Default::default()
        },
    )
    .await
    .unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert!(
        err.message().contains("rows: row 1, column 1 is NaN"),
        "{}",
        err.message()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rough_fit_matches_the_target_mean_and_covariance() {
    let app = spawn_app().await;
    let p = upload_pair(&app, spec(4000, 6, 5, 3, 0.0, 11)).await;
    let mut client = app.alignments().await;
    let fitted = client
        .fit(fit_request(&p, proto::AlignmentMethod::Rough, 3))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(fitted.signs.len(), 3);
    assert_eq!(fitted.sign_policy, proto::SignPolicy::Search as i32);
    let (_, rows, _) = transform(&mut client, transform_request(&fitted.id, &p.source_id))
        .await
        .unwrap();
    // Noise-free rank-3 data: the target's rank-3 covariance is its covariance.
    let (m_hat, c_hat) = mean_cov(&rows, 5);
    let (m_t, c_t) = mean_cov(&p.t, 5);
    let scale = c_t.iter().fold(1.0_f64, |a, v| a.max(v.abs()));
    assert!(max_abs_diff(&m_hat, &m_t) < 1e-9, "means");
    assert!(max_abs_diff(&c_hat, &c_t) < 1e-9 * scale, "covariances");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn exported_bytes_decode_to_the_full_fitted_alignment() {
    let app = spawn_app().await;
    let p = upload_pair(&app, spec(500, 6, 5, 3, 0.01, 3)).await;
    let mut client = app.alignments().await;
    let mut request = fit_request(&p, proto::AlignmentMethod::Direct, 2);
    request.ridge = 0.5;
    let fitted = client.fit(request).await.unwrap().into_inner();
    let bytes = client
        .export(proto::ExportAlignmentRequest {
            id: fitted.id.clone(),
        })
        .await
        .unwrap()
        .into_inner()
        .data;
    let decoded = proto::FittedAlignment::decode(&bytes[..]).unwrap();
    assert_eq!(decoded, fitted);
    assert_eq!(decoded.format_version, 1);
    assert_eq!(decoded.method, proto::AlignmentMethod::Direct as i32);
    assert_eq!(decoded.ridge, 0.5);
    let a = decoded.a.as_ref().unwrap();
    assert_eq!((a.rows, a.cols, a.data.len()), (2, 2, 32));
    let source = decoded.source.as_ref().unwrap();
    assert_eq!(source.dataset_id, p.source_id);
    assert_eq!(source.dataset_sha256, p.source_sha);
    assert_eq!((source.mean.len(), source.scale.len()), (6, 6));
    assert_eq!(source.columns.len(), 6);
    let components = source.components.as_ref().unwrap();
    assert_eq!((components.rows, components.cols), (6, 6));
    assert!(source.explained_variance > 0.0 && source.condition_number >= 1.0);
    let target = decoded.target.as_ref().unwrap();
    assert_eq!(target.dataset_id, p.target_id);
    assert_eq!(target.columns.len(), 5);
    assert!(mantra::service::model_from_proto(&decoded).is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_sweep_on_rank_three_data_with_noise_suggests_three() {
    let app = spawn_app().await;
    let p = upload_pair(&app, spec(4000, 8, 6, 3, 0.01, 5)).await;
    let mut client = app.alignments().await;
    let sweep = client
        .sweep(proto::SweepRequest {
            source_dataset_id: p.source_id.clone(),
            target_dataset_id: p.target_id.clone(),
            max_dim: 6,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let js: Vec<u32> = sweep.points.iter().map(|p| p.latent_dim).collect();
    assert_eq!(js, [1, 2, 3, 4, 5, 6]);
    assert_eq!(sweep.suggested_latent_dim, 3);

    let auto = client
        .fit(fit_request(&p, proto::AlignmentMethod::Direct, 0))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(auto.latent_dim, 3, "auto uses the sweep's rule");
    assert!(auto.latent_dim_auto);
}

fn assert_status(result: Result<impl std::fmt::Debug, tonic::Status>, code: Code, needle: &str) {
    let status = result.expect_err("must fail");
    assert_eq!(status.code(), code, "{status:?}");
    assert!(
        status.message().contains(needle),
        "{:?} should mention {needle:?}",
        status.message()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_direct_fit_on_unequal_row_counts_is_failed_precondition_asking_to_resample() {
    let app = spawn_app().await;
    let mut datasets = app.datasets().await;
    let a = upload(
        &mut datasets,
        "a",
        &["q1", "q2"],
        &[1.0, 2.0, 3.0, 5.0, 4.0, 1.0],
        64,
    )
    .await
    .unwrap();
    let b = upload(&mut datasets, "b", &["q1", "q2"], &[1.0, 2.0, 3.0, 5.0], 64)
        .await
        .unwrap();
    let mut client = app.alignments().await;
    let request = proto::FitAlignmentRequest {
        source_dataset_id: a.id.clone(),
        target_dataset_id: b.id.clone(),
        method: proto::AlignmentMethod::Direct as i32,
        latent_dim: 1,
        ..Default::default()
    };
    assert_status(
        client.fit(request).await,
        Code::FailedPrecondition,
        "resample",
    );
    let sweep = proto::SweepRequest {
        source_dataset_id: a.id,
        target_dataset_id: b.id,
        ..Default::default()
    };
    assert_status(
        client.sweep(sweep).await,
        Code::FailedPrecondition,
        "resample",
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_latent_dimension_above_the_rank_is_invalid_argument_stating_the_rank() {
    let app = spawn_app().await;
    let p = upload_pair(&app, spec(500, 6, 5, 3, 0.0, 9)).await;
    let mut client = app.alignments().await;
    for method in [
        proto::AlignmentMethod::Direct,
        proto::AlignmentMethod::Rough,
    ] {
        let result = client.fit(fit_request(&p, method, 5)).await;
        assert_status(result, Code::InvalidArgument, "rank of the source data (3)");
    }
    // Too many row pairs are refused before anything is read (64 MiB of them once needed
    // gigabytes, and a stored rough fit holding them could not be read back).
    let mut req = fit_request(&p, proto::AlignmentMethod::Rough, 3);
    req.pairs = (0..100_001)
        .map(|i| proto::RowPair {
            source_row: i % 500,
            target_row: i % 500,
        })
        .collect();
    assert_status(
        client.fit(req).await,
        Code::InvalidArgument,
        "pairs: 100001 row pairs, above the limit of 100000",
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unknown_column_or_role_is_invalid_argument_naming_it() {
    let app = spawn_app().await;
    let p = upload_pair(&app, spec(100, 3, 3, 2, 0.01, 1)).await;
    let mut client = app.alignments().await;
    let mut request = fit_request(&p, proto::AlignmentMethod::Direct, 1);
    request.source_columns = Some(proto::ColumnSelection {
        names: vec!["q1".into(), "elbow".into()],
        roles: vec![],
        ..Default::default()
    });
    assert_status(client.fit(request).await, Code::InvalidArgument, "'elbow'");

    let mut request = fit_request(&p, proto::AlignmentMethod::Rough, 1);
    request.target_columns = Some(proto::ColumnSelection {
        names: vec![],
        roles: vec![proto::ColumnRole::JointTorque as i32],
        ..Default::default()
    });
    assert_status(
        client.fit(request).await,
        Code::InvalidArgument,
        "joint_torque",
    );

    let mut request = fit_request(&p, proto::AlignmentMethod::Direct, 1);
    request.source_columns = Some(proto::ColumnSelection {
        names: vec![],
        roles: vec![proto::ColumnRole::JointPosition as i32],
        ..Default::default()
    });
    assert!(
        client.fit(request).await.is_ok(),
        "a present role selects its columns"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_column_list_may_mix_roles_and_names_and_keeps_its_order() {
    let app = spawn_app().await;
    let p = upload_pair(&app, spec(100, 3, 3, 2, 0.01, 1)).await;
    let mut client = app.alignments().await;
    let entries = |e: &[&str]| {
        Some(proto::ColumnSelection {
            entries: e.iter().map(|s| s.to_string()).collect(),
            ..Default::default()
        })
    };
    // The synthetic source has columns q1, q2, q3: a name, then the rest by role, is the
    // role's columns after the named one, each once.
    let mut request = fit_request(&p, proto::AlignmentMethod::Direct, 1);
    request.source_columns = entries(&["q3", "q1", "q2"]);
    let fitted = client.fit(request).await.unwrap().into_inner();
    let names: Vec<String> = fitted
        .source
        .unwrap()
        .columns
        .into_iter()
        .map(|c| c.name)
        .collect();
    assert_eq!(names, ["q3", "q1", "q2"]);

    let mut request = fit_request(&p, proto::AlignmentMethod::Direct, 1);
    request.source_columns = entries(&["q"]);
    let fitted = client.fit(request).await.unwrap().into_inner();
    assert_eq!(fitted.source.unwrap().columns.len(), 3);

    let mut request = fit_request(&p, proto::AlignmentMethod::Direct, 1);
    request.source_columns = entries(&["q2", "q"]);
    assert_status(
        client.fit(request).await,
        Code::InvalidArgument,
        "'q2' is selected twice",
    );

    let mut request = fit_request(&p, proto::AlignmentMethod::Direct, 1);
    request.source_columns = entries(&["q1", "elbow"]);
    assert_status(
        client.fit(request).await,
        Code::InvalidArgument,
        "source_columns.entries: 'elbow' is neither a column",
    );

    let mut request = fit_request(&p, proto::AlignmentMethod::Direct, 1);
    request.source_columns = entries(&["ee"]);
    assert_status(
        client.fit(request).await,
        Code::InvalidArgument,
        "end_effector_position",
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn too_few_rows_are_invalid_argument() {
    let app = spawn_app().await;
    let mut datasets = app.datasets().await;
    let a = upload(&mut datasets, "a", &["q1", "q2"], &[1.0, 2.0], 64)
        .await
        .unwrap();
    let b = upload(&mut datasets, "b", &["q1", "q2"], &[3.0, 1.0], 64)
        .await
        .unwrap();
    let mut client = app.alignments().await;
    for method in [
        proto::AlignmentMethod::Direct,
        proto::AlignmentMethod::Rough,
    ] {
        let request = proto::FitAlignmentRequest {
            source_dataset_id: a.id.clone(),
            target_dataset_id: b.id.clone(),
            method: method as i32,
            latent_dim: 1,
            ..Default::default()
        };
        assert_status(client.fit(request).await, Code::InvalidArgument, "rows");
    }
    let sweep = proto::SweepRequest {
        source_dataset_id: a.id,
        target_dataset_id: b.id,
        ..Default::default()
    };
    assert_status(client.sweep(sweep).await, Code::InvalidArgument, "rows");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn alignments_can_be_got_listed_in_pages_and_deleted() {
    let app = spawn_app().await;
    let p = upload_pair(&app, spec(300, 4, 4, 2, 0.01, 2)).await;
    let mut client = app.alignments().await;
    let mut ids = Vec::new();
    for j in [1, 2, 2] {
        let fitted = client
            .fit(fit_request(&p, proto::AlignmentMethod::Direct, j))
            .await
            .unwrap()
            .into_inner();
        ids.push(fitted.id);
    }
    let got = client
        .get(proto::GetAlignmentRequest { id: ids[1].clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got.latent_dim, 2);

    let mut listed = Vec::new();
    let mut token = String::new();
    loop {
        let page = client
            .list(proto::ListAlignmentsRequest {
                page_size: 2,
                page_token: token,
            })
            .await
            .unwrap()
            .into_inner();
        listed.extend(page.alignments.into_iter().map(|a| a.id));
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
    }
    assert_eq!(listed, ids);

    client
        .delete(proto::DeleteAlignmentRequest { id: ids[0].clone() })
        .await
        .unwrap();
    let gone = client
        .get(proto::GetAlignmentRequest { id: ids[0].clone() })
        .await;
    assert_status(gone, Code::NotFound, &ids[0]);
    let again = client
        .delete(proto::DeleteAlignmentRequest { id: ids[0].clone() })
        .await;
    assert_status(again, Code::NotFound, &ids[0]);
    let bad = client
        .get(proto::GetAlignmentRequest {
            id: p.source_id.clone(),
        })
        .await;
    assert_status(bad, Code::InvalidArgument, "alignment id");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_transform_of_a_data_set_lacking_the_source_columns_is_invalid_argument() {
    let app = spawn_app().await;
    let p = upload_pair(&app, spec(300, 4, 3, 2, 0.01, 4)).await;
    let mut client = app.alignments().await;
    let fitted = client
        .fit(fit_request(&p, proto::AlignmentMethod::Direct, 2))
        .await
        .unwrap()
        .into_inner();
    // The target data set has q1..q3 only; the alignment's source needs q4.
    let result = transform(&mut client, transform_request(&fitted.id, &p.target_id)).await;
    assert_status(result, Code::InvalidArgument, "'q4'");
}

/// Uploads the periodic curve of the sign-search tests (1000 unpaired rows per side, 8
/// columns `q1..q8` each): `(source id, target id, source rows, target rows)`.
async fn upload_curve(app: &common::TestApp, j: usize, seed: u64) -> (Pair, Vec<f64>) {
    let (s, t) = PeriodicCurve::new(PeriodicCurveSpec {
        latent_dim: j,
        cols: 8,
        source_rows: 1000,
        target_rows: 1000,
        noise_sd: 0.03,
        seed,
    })
    .generate();
    let mut client = app.datasets().await;
    let cols = names("q", 8);
    let cols: Vec<&str> = cols.iter().map(String::as_str).collect();
    let si = upload(&mut client, "master", &cols, &s, 10_000)
        .await
        .unwrap();
    let ti = upload(&mut client, "wam", &cols, &t, 10_000).await.unwrap();
    let pair = Pair {
        source_id: si.id,
        target_id: ti.id,
        source_sha: si.sha256,
        s,
        t: t.clone(),
    };
    (pair, t)
}

/// A rough fit that names no sign policy searches the patterns (energy distance, exhaustive
/// at J = 5): the same signs and scores as the in-process core (scores to 1e-9 relative: the
/// stored chunks sum the moments in another order), the runner-up and the margin reported,
/// Get and Export returning the same report, which decodes back into the model. With pairs
/// and no policy the default is pairs; rough-bounded searches too.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rough_fit_without_a_sign_policy_searches_and_reports_the_runner_up_and_margin() {
    let app = spawn_app().await;
    let (p, t) = upload_curve(&app, 5, 5).await;
    let mut client = app.alignments().await;
    let fitted = client
        .fit(fit_request(&p, proto::AlignmentMethod::Rough, 5))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(fitted.sign_policy, proto::SignPolicy::Search as i32);
    let r = fitted.sign_search.clone().expect("a search report");
    assert_eq!(
        (r.criterion.as_str(), r.search.as_str()),
        ("energy-distance", "exhaustive")
    );
    assert_eq!(r.patterns_evaluated, 32);
    assert_eq!(
        (r.source_rows, r.target_rows, r.max_rows, r.seed),
        (512, 512, 512, 0)
    );
    assert!(r.score <= r.runner_up_score);
    assert!((r.margin - (r.runner_up_score - r.score)).abs() < 1e-15);
    assert!((r.relative_margin - r.margin / r.runner_up_score).abs() < 1e-15);
    assert_eq!(r.runner_up_signs.len(), 5);
    assert_ne!(r.runner_up_signs, fitted.signs);
    assert!(r.start_score.is_none() && r.target_outputs.is_empty());

    let core = fit_rough(
        &SliceSource::new(&p.s, 8),
        &SliceSource::new(&t, 8),
        &RoughParams::new(5, SignPolicy::Search),
    )
    .unwrap();
    let cr = core.sign_search.clone().unwrap();
    assert_eq!(fitted.signs, core.signs);
    assert_eq!(r.runner_up_signs, cr.runner_up_signs);
    assert!((r.score - cr.score).abs() < 1e-9 * cr.score);
    assert!((r.runner_up_score - cr.runner_up_score).abs() < 1e-9 * cr.score);

    let (got, decoded) = common::get_and_export(&mut client, &fitted.id).await;
    assert_eq!(got, fitted);
    assert_eq!(decoded, fitted);
    let model = mantra::service::model_from_proto(&decoded).unwrap();
    let back = model
        .sign_search
        .expect("the report decodes into the model");
    assert_eq!((back.score, back.margin), (r.score, r.margin));
    assert_eq!(back.runner_up_signs, r.runner_up_signs);
    assert_eq!(back.patterns_evaluated, 32);

    let mut with_pairs = fit_request(&p, proto::AlignmentMethod::Rough, 5);
    with_pairs.pairs = vec![proto::RowPair {
        source_row: 0,
        target_row: 3,
    }];
    let paired = client.fit(with_pairs).await.unwrap().into_inner();
    assert_eq!(paired.sign_policy, proto::SignPolicy::Pairs as i32);
    assert!(paired.sign_search.is_none());

    let mut bounded = fit_request(&p, proto::AlignmentMethod::RoughBounded, 5);
    bounded.bounds_from_target_margin = Some(0.05);
    let bounded = client.fit(bounded).await.unwrap().into_inner();
    assert_eq!(bounded.sign_policy, proto::SignPolicy::Search as i32);
    assert_eq!(bounded.signs, fitted.signs);
    assert_eq!(bounded.sign_search, fitted.sign_search);
}

/// Uploads a planar arm's rows as the target (`q1, q2, x, y`) and a linear image of other
/// rows as the source (`s1..s4`).
async fn upload_arm(app: &common::TestApp) -> Pair {
    let t = planar_arm_rows(3000, 11);
    let s = signed_permutation_of_four(&planar_arm_rows(3000, 12));
    let mut client = app.datasets().await;
    let si = upload(
        &mut client,
        "master",
        &["s1", "s2", "s3", "s4"],
        &s,
        1 << 16,
    )
    .await
    .unwrap();
    let ti = upload(&mut client, "wam", &["q1", "q2", "x", "y"], &t, 1 << 16)
        .await
        .unwrap();
    Pair {
        source_id: si.id,
        target_id: ti.id,
        source_sha: si.sha256,
        s,
        t,
    }
}

fn entries(list: &[&str]) -> Option<proto::ColumnSelection> {
    Some(proto::ColumnSelection {
        entries: list.iter().map(|s| s.to_string()).collect(),
        ..Default::default()
    })
}

/// A change to a valid request.
type Edit = Box<dyn Fn(&mut proto::FitAlignmentRequest)>;

/// Named target outputs switch the search to model consistency (reported with the outputs by
/// name and the model's rows); every misuse of `target_outputs` or `sign_search` is
/// INVALID_ARGUMENT naming the field.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn target_outputs_choose_model_consistency_and_bad_ones_name_the_field() {
    let app = spawn_app().await;
    let p = upload_arm(&app).await;
    let mut client = app.alignments().await;
    let mut request = fit_request(&p, proto::AlignmentMethod::Rough, 4);
    request.target_outputs = entries(&["x", "y"]);
    request.sign_search = Some(proto::SignSearchOptions {
        max_rows: 300,
        seed: 7,
    });
    let fitted = client.fit(request.clone()).await.unwrap().into_inner();
    let r = fitted.sign_search.unwrap();
    assert_eq!(r.criterion, "model-consistency");
    assert_eq!(r.target_outputs, ["x", "y"]);
    assert_eq!(
        (r.source_rows, r.target_rows, r.model_rows),
        (300, 300, 300)
    );
    assert_eq!((r.seed, r.max_rows), (7, 300));
    assert!(r.runner_up_score > 5.0 * r.score, "{r:?}");

    let cases: Vec<(Edit, &str, &str)> = vec![
        (
            Box::new(|r| r.target_outputs = entries(&["z"])),
            "target_outputs.entries",
            "'z'",
        ),
        (
            Box::new(|r| r.target_outputs = entries(&["q1", "q2", "x", "y"])),
            "target_outputs",
            "every selected target column",
        ),
        (
            Box::new(|r| {
                r.target_columns = entries(&["q1", "q2", "x"]);
                r.target_outputs = entries(&["y"]);
            }),
            "target_outputs",
            "'y' is not among the selected target columns (q1, q2, x)",
        ),
        (
            Box::new(|r| r.sign_policy = proto::SignPolicy::Skewness as i32),
            "target_outputs",
            "not skewness",
        ),
        (
            Box::new(|r| r.method = proto::AlignmentMethod::Direct as i32),
            "target_outputs",
            "direct fits paired rows",
        ),
        (
            Box::new(|r| {
                r.pairs = vec![proto::RowPair {
                    source_row: 1,
                    target_row: 1,
                }]
            }),
            "target_outputs",
            "name sign_policy search",
        ),
        (
            Box::new(|r| {
                r.target_outputs = None;
                r.sign_search = Some(proto::SignSearchOptions {
                    max_rows: 5000,
                    seed: 0,
                });
            }),
            "sign_search.max_rows",
            "2..=4096",
        ),
        (
            Box::new(|r| {
                r.target_outputs = None;
                r.sign_policy = proto::SignPolicy::Positive as i32;
            }),
            "sign_search",
            "not positive",
        ),
    ];
    for (edit, field, needle) in cases {
        let mut bad = request.clone();
        edit(&mut bad);
        let status = client.fit(bad).await.expect_err("must fail");
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        assert!(
            status.message().starts_with(&format!("{field}: "))
                && status.message().contains(needle),
            "{:?} should name {field} and say {needle:?}",
            status.message()
        );
    }
}

/// A `fit_alignment` job with the default sign policy stores the same alignment as the RPC:
/// the same signs, map and search report.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fit_alignment_job_searches_the_signs_like_the_rpc() {
    let app = spawn_app().await;
    let (p, _) = upload_curve(&app, 4, 9).await;
    let request = fit_request(&p, proto::AlignmentMethod::Rough, 4);
    let mut alignments = app.alignments().await;
    let sync = alignments.fit(request.clone()).await.unwrap().into_inner();
    let done = run_job(&app, Kind::FitAlignment(request)).await;
    assert_eq!(
        done.state,
        proto::JobState::Finished as i32,
        "{}",
        done.error
    );
    let by_job = alignments
        .get(proto::GetAlignmentRequest { id: done.result_id })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(by_job.signs, sync.signs);
    assert_eq!(by_job.a, sync.a);
    assert_eq!(by_job.sign_search, sync.sign_search);
    assert!(by_job.sign_search.is_some());
}
