//! `DatasetService.ResampleCommon` against a real server: two recordings at 480 and 500 Hz over
//! different time ranges land on one grid over their overlap (equal times, equal row counts,
//! cubics reproduced, losses counted), ready for a direct fit; bad requests are refused with
//! nothing stored; and Transform carries a stored input's time column through.

mod common;

use common::{data, download, spawn_app, upload};
use mantra::codec::{decode_f64s, encode_f64s};
use mantra::proto::{self, dataset_service_client::DatasetServiceClient};
use tonic::Code;
use tonic::transport::Channel;

/// Uploads `values` with a declared sample rate (0 = unknown); roles inferred from the names.
async fn upload_rated(
    client: &mut DatasetServiceClient<Channel>,
    name: &str,
    columns: &[&str],
    values: &[f64],
    sample_rate_hz: f64,
) -> proto::DatasetInfo {
    let header = proto::UploadRequest {
        kind: Some(proto::upload_request::Kind::Header(proto::UploadHeader {
            name: name.into(),
            robot: name.into(),
            sample_rate_hz,
            columns: columns
                .iter()
                .map(|c| proto::Column {
                    name: (*c).into(),
                    role: 0,
                    joint_index: None,
                })
                .collect(),
        })),
    };
    let mut messages = vec![header];
    messages.extend(encode_f64s(values).chunks(8192).map(|c| data(c.to_vec())));
    client
        .upload(tokio_stream::iter(messages))
        .await
        .unwrap()
        .into_inner()
}

fn f1(t: f64) -> f64 {
    1.0 + 2.0 * t - 3.0 * t * t + t * t * t
}
fn f2(t: f64) -> f64 {
    0.5 * t * t * t - t + 0.25
}
fn f3(t: f64) -> f64 {
    -0.2 * t * t * t + t * t
}

/// The master: t = 0.1003 + i / 480, columns t, q1 = f1, q2 = f2.
const MASTER_T0: f64 = 0.1003;
const MASTER_N: usize = 1000;
/// The WAM: t = j / 500, columns t, q1 = f2, q2 = f3, x = f1.
const WAM_N: usize = 1000;

fn master_times() -> Vec<f64> {
    (0..MASTER_N)
        .map(|i| MASTER_T0 + i as f64 / 480.0)
        .collect()
}
fn wam_times() -> Vec<f64> {
    (0..WAM_N).map(|j| j as f64 / 500.0).collect()
}

struct Pair {
    master: proto::DatasetInfo,
    wam: proto::DatasetInfo,
}

async fn upload_pair(client: &mut DatasetServiceClient<Channel>, master_rate: f64) -> Pair {
    let m: Vec<f64> = master_times()
        .into_iter()
        .flat_map(|t| [t, f1(t), f2(t)])
        .collect();
    let w: Vec<f64> = wam_times()
        .into_iter()
        .flat_map(|t| [t, f2(t), f3(t), f1(t)])
        .collect();
    Pair {
        master: upload_rated(client, "master", &["t", "q1", "q2"], &m, master_rate).await,
        wam: upload_rated(client, "wam", &["t", "q1", "q2", "x"], &w, 500.0).await,
    }
}

fn request(p: &Pair, rate_hz: f64, rate_of: &str) -> proto::ResampleCommonRequest {
    proto::ResampleCommonRequest {
        first_dataset_id: p.master.id.clone(),
        second_dataset_id: p.wam.id.clone(),
        rate_hz,
        rate_of: rate_of.into(),
        ..Default::default()
    }
}

async fn values(client: &mut DatasetServiceClient<Channel>, id: &str) -> Vec<f64> {
    decode_f64s(&download(client, id).await.unwrap().1).unwrap()
}

async fn dataset_count(client: &mut DatasetServiceClient<Channel>) -> usize {
    client
        .list(proto::ListDatasetsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .datasets
        .len()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_480_and_a_500_hz_recording_land_on_one_grid_over_their_overlap_with_exact_cubics_and_counted_losses()
 {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let p = upload_pair(&mut client, 480.0).await;
    let rate = 400.0;
    let reply = client
        .resample_common(request(&p, rate, ""))
        .await
        .unwrap()
        .into_inner();

    // The expected grid, built independently: the overlap of both ranges, start + k / rate.
    let (mt, wt) = (master_times(), wam_times());
    let start = mt[0].max(wt[0]);
    let end = mt[MASTER_N - 1].min(wt[WAM_N - 1]);
    let grid: Vec<f64> = (0..)
        .map(|k| start + k as f64 / rate)
        .take_while(|t| *t <= end)
        .collect();
    assert_eq!(
        (reply.start_s, reply.end_s, reply.rate_hz),
        (start, end, rate)
    );
    let (first, second) = (reply.first.unwrap(), reply.second.unwrap());
    assert_eq!(first.rows, grid.len() as u64);
    assert_eq!(second.rows, grid.len() as u64, "equal row counts");
    assert_eq!((first.cols, second.cols), (3, 4));
    assert_eq!(
        (first.name.as_str(), second.name.as_str()),
        ("master-common", "wam-common")
    );
    assert_eq!((first.sample_rate_hz, second.sample_rate_hz), (rate, rate));

    let a = values(&mut client, &first.id).await;
    let b = values(&mut client, &second.id).await;
    for (k, (ra, rb)) in a.chunks(3).zip(b.chunks(4)).enumerate() {
        assert_eq!(
            ra[0].to_bits(),
            rb[0].to_bits(),
            "row {k}: the same time on both sides"
        );
        assert!(
            (ra[0] - grid[k]).abs() < 1e-12,
            "row {k}: {} vs {}",
            ra[0],
            grid[k]
        );
        let t = ra[0];
        for (got, want) in [
            (ra[1], f1(t)),
            (ra[2], f2(t)),
            (rb[1], f2(t)),
            (rb[2], f3(t)),
            (rb[3], f1(t)),
        ] {
            assert!(
                (got - want).abs() < 1e-9,
                "row {k}, t = {t}: {got} vs {want}"
            );
        }
    }

    // Losses: input rows strictly outside [first grid time, last grid time].
    let (g0, g1) = (grid[0], grid[grid.len() - 1]);
    let lost = |t: &[f64]| proto::ResampleLoss {
        rows_before: t.iter().filter(|x| **x < g0).count() as u64,
        rows_after: t.iter().filter(|x| **x > g1).count() as u64,
    };
    assert_eq!(reply.first_loss, Some(lost(&mt)));
    assert_eq!(reply.second_loss, Some(lost(&wt)));
    // The WAM starts earlier (0 s vs 0.1003 s), the master ends later: both sides lose rows.
    let (fl, sl) = (reply.first_loss.unwrap(), reply.second_loss.unwrap());
    assert_eq!(fl.rows_before, 0);
    assert!(
        fl.rows_after > 0 && sl.rows_before == 51 && sl.rows_after > 0,
        "{fl:?} {sl:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rate_of_picks_that_sides_sample_rate_or_else_its_median_time_step() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let p = upload_pair(&mut client, 480.0).await;
    for (of, want) in [("second", 500.0), ("first", 480.0)] {
        let reply = client
            .resample_common(request(&p, 0.0, of))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(reply.rate_hz, want, "{of}");
        let first = reply.first.unwrap();
        assert_eq!(first.sample_rate_hz, want);
        let t = values(&mut client, &first.id).await;
        assert!(
            (t[3] - t[0] - 1.0 / want).abs() < 1e-12,
            "{of}: step {}",
            t[3] - t[0]
        );
        assert_eq!(first.rows, reply.second.unwrap().rows);
    }
    // A master whose rate was not declared: its median time step, 1/480 s.
    let unknown = upload_pair(&mut client, 0.0).await;
    let reply = client
        .resample_common(request(&unknown, 0.0, "first"))
        .await
        .unwrap()
        .into_inner();
    assert!((reply.rate_hz - 480.0).abs() < 1e-6, "{}", reply.rate_hz);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn time_ranges_without_overlap_or_with_too_short_an_overlap_are_invalid_argument_and_nothing_is_stored()
 {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let early: Vec<f64> = (0..100)
        .flat_map(|i| [i as f64 / 100.0, f1(i as f64)])
        .collect();
    let late: Vec<f64> = (0..100)
        .flat_map(|i| [2.0 + i as f64 / 100.0, f2(i as f64)])
        .collect();
    // Overlaps the early one on [0.97, 0.99] only: 3 grid points at 100 Hz.
    let touching: Vec<f64> = (0..100)
        .flat_map(|i| [0.97 + i as f64 / 100.0, f3(i as f64)])
        .collect();
    let a = upload(&mut client, "early", &["t", "q1"], &early, 4096)
        .await
        .unwrap();
    let b = upload(&mut client, "late", &["t", "q1"], &late, 4096)
        .await
        .unwrap();
    let c = upload(&mut client, "touching", &["t", "q1"], &touching, 4096)
        .await
        .unwrap();
    let store = app.store().await;
    let (datasets, chunks) = (
        dataset_count(&mut client).await,
        store.count_all_chunks().await.unwrap(),
    );
    for (other, needle) in [(&b, "do not overlap"), (&c, "fewer than the 4")] {
        let status = client
            .resample_common(proto::ResampleCommonRequest {
                first_dataset_id: a.id.clone(),
                second_dataset_id: other.id.clone(),
                rate_hz: 100.0,
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        let m = status.message();
        assert!(m.contains(needle), "{m}");
        assert!(
            m.contains(&a.id) && m.contains(&other.id),
            "names both ids: {m}"
        );
        assert!(m.contains("[0, 0.99]"), "states the time ranges: {m}");
    }
    assert_eq!(dataset_count(&mut client).await, datasets);
    assert_eq!(store.count_all_chunks().await.unwrap(), chunks);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_rate_must_be_given_once_the_ids_must_have_time_columns_and_the_grid_must_fit() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let p = upload_pair(&mut client, 480.0).await;
    for (rate, of) in [(0.0, ""), (500.0, "second"), (-3.0, "")] {
        let status = client
            .resample_common(request(&p, rate, of))
            .await
            .unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        assert!(
            status.message().starts_with("rate_hz: "),
            "{}",
            status.message()
        );
    }
    let status = client
        .resample_common(request(&p, 0.0, "third"))
        .await
        .unwrap_err();
    assert!(
        status.message().starts_with("rate_of: "),
        "{}",
        status.message()
    );

    let no_time = upload(&mut client, "no-time", &["q1", "q2"], &[1.0; 20], 4096)
        .await
        .unwrap();
    let status = client
        .resample_common(proto::ResampleCommonRequest {
            first_dataset_id: p.master.id.clone(),
            second_dataset_id: no_time.id.clone(),
            rate_hz: 100.0,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    let m = status.message();
    assert!(
        m.starts_with("second_dataset_id: ") && m.contains(&no_time.id),
        "{m}"
    );
    assert!(m.contains("no time column"), "{m}");

    let status = client
        .resample_common(request(&p, 1e12, ""))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.message().contains("rate_hz"), "{}", status.message());
}

/// Fits a direct alignment of `source` → `target` (every column but time).
async fn fit_direct(app: &common::TestApp, source: &str, target: &str) -> proto::FittedAlignment {
    app.alignments()
        .await
        .fit(proto::FitAlignmentRequest {
            source_dataset_id: source.into(),
            target_dataset_id: target.into(),
            method: proto::AlignmentMethod::Direct as i32,
            latent_dim: 1,
            ..Default::default()
        })
        .await
        .unwrap_or_else(|s| panic!("{:?}: {}", s.code(), s.message()))
        .into_inner()
}

/// Runs a transform and gathers `(columns, row-major values, stored data set)`.
async fn transform(
    app: &common::TestApp,
    request: proto::TransformRequest,
) -> (Vec<proto::Column>, Vec<f64>, Option<proto::DatasetInfo>) {
    let mut stream = app
        .alignments()
        .await
        .transform(request)
        .await
        .unwrap()
        .into_inner();
    let (mut columns, mut values, mut stored) = (None, Vec::new(), None);
    while let Some(m) = stream.message().await.unwrap() {
        if columns.is_none() {
            columns = Some(m.columns);
        }
        values.extend(decode_f64s(&m.data).unwrap());
        if m.stored.is_some() {
            stored = m.stored;
        }
    }
    (columns.unwrap(), values, stored)
}

fn names(columns: &[proto::Column]) -> Vec<&str> {
    columns.iter().map(|c| c.name.as_str()).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_direct_fit_on_the_two_outputs_succeeds_and_its_transform_carries_the_time_column_through()
 {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let p = upload_pair(&mut client, 480.0).await;
    let reply = client
        .resample_common(request(&p, 0.0, "second"))
        .await
        .unwrap()
        .into_inner();
    let (first, second) = (reply.first.unwrap(), reply.second.unwrap());
    let fitted = fit_direct(&app, &first.id, &second.id).await;
    assert!(fitted.train_mse.is_some());

    let input = values(&mut client, &first.id).await;
    let (columns, out, stored) = transform(
        &app,
        proto::TransformRequest {
            alignment_id: fitted.id.clone(),
            input: Some(proto::transform_request::Input::DatasetId(first.id.clone())),
            store_as: "master-as-wam".into(),
            ..Default::default()
        },
    )
    .await;
    assert_eq!(names(&columns), ["t", "q1", "q2", "x"]);
    assert_eq!(columns[0].role, proto::ColumnRole::Time as i32);
    assert_eq!(out.len() as u64, first.rows * 4);
    for (row_in, row_out) in input.chunks(3).zip(out.chunks(4)) {
        assert_eq!(
            row_in[0].to_bits(),
            row_out[0].to_bits(),
            "times bit for bit"
        );
    }
    let stored = stored.expect("store_as returns the new data set");
    assert_eq!((stored.rows, stored.cols), (first.rows, 4));
    assert_eq!(stored.columns[0].name, "t");
    assert_eq!(stored.columns[0].role, proto::ColumnRole::Time as i32);
    assert_eq!(stored.sample_rate_hz, 500.0);
    assert_eq!(
        values(&mut client, &stored.id).await,
        out,
        "stored = streamed"
    );

    // The inverse map carries the target data set's times.
    let wam_rows = values(&mut client, &second.id).await;
    let (columns, back, _) = transform(
        &app,
        proto::TransformRequest {
            alignment_id: fitted.id.clone(),
            input: Some(proto::transform_request::Input::DatasetId(
                second.id.clone(),
            )),
            inverse: true,
            ..Default::default()
        },
    )
    .await;
    assert_eq!(names(&columns), ["t", "q1", "q2"]);
    for (row_in, row_out) in wam_rows.chunks(4).zip(back.chunks(3)) {
        assert_eq!(row_in[0].to_bits(), row_out[0].to_bits());
    }

    // Inline rows have no time column: the mapped columns only, equal to the stored path's.
    let inline: Vec<f64> = input.chunks(3).take(5).flat_map(|r| [r[1], r[2]]).collect();
    let (columns, rows, _) = transform(
        &app,
        proto::TransformRequest {
            alignment_id: fitted.id,
            input: Some(proto::transform_request::Input::Rows(proto::Matrix {
                rows: 5,
                cols: 2,
                data: encode_f64s(&inline),
            })),
            ..Default::default()
        },
    )
    .await;
    assert_eq!(names(&columns), ["q1", "q2", "x"]);
    let expected: Vec<f64> = out
        .chunks(4)
        .take(5)
        .flat_map(|r| r[1..].to_vec())
        .collect();
    assert_eq!(rows, expected);
}
