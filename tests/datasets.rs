//! DatasetService against a real server on loopback with a temporary SQLite file.

mod common;

use common::{SplitMix, data, download, header, spawn_app, spawn_app_with_limit, upload};
use mantra::codec::encode_f64s;
use mantra::proto::{self, upload_request::Kind};
use sha2::{Digest, Sha256};
use tonic::Code;

fn sha256_hex(bytes: &[u8]) -> String {
    mantra::ingest::hex(&Sha256::digest(bytes))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn uploaded_values_download_bit_exactly_including_subnormals_and_signed_zeros() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let mut rng = SplitMix(7);
    let cols = ["t", "q1", "q2", "dq1", "tau1", "x", "extra"];
    let mut values: Vec<f64> = (0..cols.len() * 3001).map(|_| rng.finite_bits()).collect();
    let specials = [
        0.0,
        -0.0,
        5e-324,
        -5e-324,
        f64::MIN_POSITIVE,
        f64::MAX,
        f64::MIN,
        1e-310,
    ];
    values[..specials.len()].copy_from_slice(&specials);
    // Odd-sized messages split rows and even values across message boundaries.
    let info = upload(&mut client, "bits", &cols, &values, 1003)
        .await
        .unwrap();
    assert!(info.id.starts_with("ds_"), "{}", info.id);
    assert_eq!((info.rows, info.cols), (3001, 7));

    let (meta, bytes) = download(&mut client, &info.id).await.unwrap();
    // The upload's reply alone carries the role warnings (these columns are no joints).
    assert_eq!(info.warnings.len(), 1, "{:?}", info.warnings);
    assert_eq!(
        meta,
        proto::DatasetInfo {
            warnings: Vec::new(),
            ..info.clone()
        }
    );
    assert_eq!(bytes, encode_f64s(&values), "bytes differ");
    assert_eq!(info.sha256, sha256_hex(&bytes));
    assert_eq!(info.byte_size, bytes.len() as u64);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn get_returns_metadata_with_roles_inferred_from_names() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let info = upload(
        &mut client,
        "roles",
        &["t", "q3", "ddq3", "z", "load"],
        &[0.5; 10],
        4096,
    )
    .await
    .unwrap();
    let got = client
        .get(proto::GetDatasetRequest {
            id: info.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    // q3 and ddq3 without joints 1 and 2: said in the upload's reply, not stored.
    assert_eq!(
        info.warnings,
        [
            "joint_position columns cover joints up to 3 but miss joint(s) 1, 2",
            "joint_acceleration columns cover joints up to 3 but miss joint(s) 1, 2"
        ]
    );
    assert_eq!(
        got,
        proto::DatasetInfo {
            warnings: Vec::new(),
            ..info.clone()
        }
    );
    use proto::ColumnRole as R;
    let roles: Vec<i32> = got.columns.iter().map(|c| c.role).collect();
    assert_eq!(
        roles,
        [
            R::Time,
            R::JointPosition,
            R::JointAcceleration,
            R::EndEffectorPosition,
            R::Other
        ]
        .map(|r| r as i32)
    );
    assert_eq!(got.columns[1].joint_index, Some(3));
    assert_eq!(
        (got.robot.as_str(), got.sample_rate_hz, got.rows),
        ("wam", 500.0, 2)
    );
    assert!(got.created_at.ends_with('Z'), "{}", got.created_at);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn list_pages_through_every_data_set_once_and_delete_removes_one() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let mut ids = Vec::new();
    for i in 0..7 {
        let info = upload(&mut client, &format!("set{i}"), &["a"], &[i as f64], 8)
            .await
            .unwrap();
        ids.push(info.id);
    }
    let mut seen = Vec::new();
    let mut token = String::new();
    let mut pages = 0;
    loop {
        let page = client
            .list(proto::ListDatasetsRequest {
                page_size: 3,
                page_token: token,
            })
            .await
            .unwrap()
            .into_inner();
        pages += 1;
        assert!(page.datasets.len() <= 3);
        seen.extend(page.datasets.into_iter().map(|d| d.id));
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
    }
    assert_eq!(pages, 3);
    assert_eq!(seen, ids, "oldest first, each once");

    client
        .delete(proto::DeleteDatasetRequest { id: ids[2].clone() })
        .await
        .unwrap();
    let err = client
        .get(proto::GetDatasetRequest { id: ids[2].clone() })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    let again = client
        .delete(proto::DeleteDatasetRequest { id: ids[2].clone() })
        .await
        .unwrap_err();
    assert_eq!(again.code(), Code::NotFound);
    let all = client
        .list(proto::ListDatasetsRequest {
            page_size: 0,
            page_token: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(all.datasets.len(), 6);
    assert!(all.next_page_token.is_empty());

    let bad = client
        .list(proto::ListDatasetsRequest {
            page_size: 0,
            page_token: "bogus".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(bad.code(), Code::InvalidArgument);
    assert!(bad.message().contains("page_token"), "{}", bad.message());
    let too_big = client
        .list(proto::ListDatasetsRequest {
            page_size: 5000,
            page_token: String::new(),
        })
        .await
        .unwrap_err();
    assert!(
        too_big.message().contains("page_size"),
        "{}",
        too_big.message()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_ids_are_invalid_and_unknown_ids_are_not_found() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let err = client
        .get(proto::GetDatasetRequest {
            id: "al_123".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().starts_with("id: "), "{}", err.message());
    let missing = format!("ds_{}", "0".repeat(26));
    let err = client
        .download(proto::DownloadDatasetRequest { id: missing })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
}

/// One bad upload: the messages, and a fragment the error message must contain.
struct BadUpload {
    what: &'static str,
    messages: Vec<proto::UploadRequest>,
    expect: &'static str,
}

fn column(name: &str, role: i32) -> proto::Column {
    proto::Column {
        name: name.into(),
        role,
        joint_index: None,
    }
}

fn header_with(columns: Vec<proto::Column>) -> proto::UploadRequest {
    proto::UploadRequest {
        kind: Some(Kind::Header(proto::UploadHeader {
            name: "bad".into(),
            robot: String::new(),
            sample_rate_hz: 0.0,
            columns,
        })),
    }
}

fn bad_uploads() -> Vec<BadUpload> {
    let two = || header("bad", &["a", "b"]);
    vec![
        BadUpload {
            what: "NaN",
            messages: vec![
                two(),
                data(encode_f64s(&[1.0, 2.0, 3.0, 4.0, 5.0, f64::NAN])),
            ],
            expect: "data: row 2, column 1 ('b') is NaN",
        },
        BadUpload {
            what: "+Inf",
            messages: vec![two(), data(encode_f64s(&[f64::INFINITY, 0.0]))],
            expect: "row 0, column 0 ('a') is inf",
        },
        BadUpload {
            what: "-Inf",
            messages: vec![
                two(),
                data(encode_f64s(&[0.0, 0.0, 0.0, f64::NEG_INFINITY])),
            ],
            expect: "row 1, column 1 ('b') is -inf",
        },
        BadUpload {
            what: "partial row",
            messages: vec![two(), data(vec![0u8; 24])],
            expect: "not a multiple of 8·cols = 16",
        },
        BadUpload {
            what: "zero columns",
            messages: vec![header_with(vec![]), data(vec![0u8; 8])],
            expect: "header.columns: zero columns",
        },
        BadUpload {
            what: "zero rows",
            messages: vec![two()],
            expect: "data: zero rows",
        },
        BadUpload {
            what: "duplicate names",
            messages: vec![header("bad", &["a", "a"]), data(vec![0u8; 16])],
            expect: "header.columns[1].name: duplicate column name 'a'",
        },
        BadUpload {
            what: "empty name",
            messages: vec![header("bad", &["a", ""]), data(vec![0u8; 16])],
            expect: "header.columns[1].name: must not be empty",
        },
        BadUpload {
            what: "over-long name",
            messages: vec![
                header_with(vec![column(&"n".repeat(200), 7)]),
                data(vec![0u8; 8]),
            ],
            expect: "header.columns[0].name: is 200 bytes long; at most 128",
        },
        BadUpload {
            what: "unknown role",
            messages: vec![header_with(vec![column("a", 99)]), data(vec![0u8; 8])],
            expect: "header.columns[0].role: unknown role 99",
        },
        BadUpload {
            what: "missing header",
            messages: vec![],
            expect: "header: missing",
        },
        BadUpload {
            what: "repeated header",
            messages: vec![two(), data(vec![0u8; 16]), two()],
            expect: "header: repeated",
        },
        BadUpload {
            what: "data before header",
            messages: vec![data(vec![0u8; 16]), two()],
            expect: "data: a data chunk arrived before the header",
        },
        BadUpload {
            what: "abandoned by the client",
            messages: vec![
                two(),
                data(vec![0u8; 16]),
                proto::UploadRequest { kind: None },
            ],
            expect: "abandoned the upload",
        },
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_upload_is_invalid_argument_naming_the_field_and_stores_nothing() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    for bad in bad_uploads() {
        let err = client
            .upload(tokio_stream::iter(bad.messages))
            .await
            .expect_err(bad.what);
        assert_eq!(
            err.code(),
            Code::InvalidArgument,
            "{}: {}",
            bad.what,
            err.message()
        );
        assert!(
            err.message().contains(bad.expect),
            "{}: '{}' does not contain '{}'",
            bad.what,
            err.message(),
            bad.expect
        );
    }
    let listed = client
        .list(proto::ListDatasetsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(listed.datasets.is_empty(), "{:?}", listed.datasets);
    app.assert_no_chunks_remain().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_data_set_over_the_size_limit_is_resource_exhausted_and_not_stored() {
    let app = spawn_app_with_limit(1 << 20).await;
    let mut client = app.datasets().await;
    let values = vec![1.0; (1 << 20) / 8 + 4];
    let err = upload(&mut client, "big", &["a", "b"], &values, 256 << 10)
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{}", err.message());
    assert!(err.message().contains("1048576"), "{}", err.message());
    app.assert_no_chunks_remain().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_cancelled_midway_leaves_nothing_even_after_a_restart() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let upload = tokio::spawn(async move {
        client
            .upload(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
    });
    tx.send(header("cancelled", &["a", "b", "c", "d"]))
        .await
        .unwrap();
    // 12 MiB: enough for several stored chunks.
    for _ in 0..12 {
        tx.send(data(encode_f64s(&vec![0.25; (1 << 20) / 8])))
            .await
            .unwrap();
    }
    let store = app.store().await;
    for _ in 0..200 {
        if store.count_all_chunks().await.unwrap() >= 2 {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    assert!(
        store.count_all_chunks().await.unwrap() >= 2,
        "the upload was under way"
    );
    upload.abort(); // drops the call: the client resets the stream
    let _ = upload.await;
    drop(tx);
    app.assert_no_chunks_remain().await;

    let app = app.restart().await;
    let mut client = app.datasets().await;
    let listed = client
        .list(proto::ListDatasetsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(listed.datasets.is_empty());
    app.assert_no_chunks_remain().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pending_upload_left_by_a_crash_is_removed_at_the_next_start() {
    let dir = tempfile::tempdir().unwrap();
    let url = format!("sqlite://{}", dir.path().join("crash.db").display());
    let store = mantra::store::Store::open(&url).await.unwrap();
    let header = mantra::dataset::DatasetHeader::validate(
        "crashed",
        "",
        0.0,
        vec![mantra::dataset::RawColumn {
            name: "a".into(),
            role: None,
            joint_index: None,
        }],
    )
    .unwrap();
    let pending = store
        .begin_upload(&mantra::tenant::Tenant::open(), header)
        .await
        .unwrap();
    store
        .append_chunk(&pending.id, 0, 0, 1, &[0u8; 8])
        .await
        .unwrap();
    store.close().await; // as if the process died here
    let reopened = mantra::store::Store::open(&url).await.unwrap();
    assert_eq!(
        reopened.count_all_chunks().await.unwrap(),
        1,
        "opening alone keeps it"
    );
    let (listed, _) = reopened
        .list_datasets(&mantra::tenant::Tenant::open(), 0, 10)
        .await
        .unwrap();
    assert!(listed.is_empty(), "a pending upload is never listed");
    reopened.close().await;
    // The server's start-up removes it.
    let app = mantra::server::Application::build(mantra::server::ServerConfig {
        addr: "127.0.0.1:0".into(),
        db_url: url.clone(),
        max_dataset_bytes: 1 << 20,
        ..Default::default()
    })
    .await
    .unwrap();
    drop(app);
    let reopened = mantra::store::Store::open(&url).await.unwrap();
    assert_eq!(reopened.count_all_chunks().await.unwrap(), 0);
    let (listed, _) = reopened
        .list_datasets(&mantra::tenant::Tenant::open(), 0, 10)
        .await
        .unwrap();
    assert!(listed.is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_100_mb_data_set_streams_in_and_out_intact() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let cols: Vec<String> = (1..=32).map(|i| format!("c{i}")).collect();
    let col_refs: Vec<&str> = cols.iter().map(String::as_str).collect();
    let rows = 100_000_000 / (8 * 32) + 1;
    let values: Vec<f64> = (0..rows * 32).map(|i| i as f64 * 0.5 - 1e6).collect();
    let info = upload(&mut client, "big", &col_refs, &values, 4 << 20)
        .await
        .unwrap();
    assert_eq!(info.rows, rows as u64);
    assert!(info.byte_size >= 100_000_000);
    let (_, bytes) = download(&mut client, &info.id).await.unwrap();
    assert!(bytes == encode_f64s(&values), "100 MB round trip differs");
    assert_eq!(sha256_hex(&bytes), info.sha256);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sixteen_concurrent_uploads_all_succeed() {
    let app = spawn_app().await;
    let mut tasks = Vec::new();
    for i in 0..16 {
        let mut client = app.datasets().await;
        tasks.push(tokio::spawn(async move {
            let values: Vec<f64> = (0..8 * 40_000).map(|k| (k + i) as f64).collect();
            upload(
                &mut client,
                &format!("concurrent{i}"),
                &["a", "b", "c", "d", "e", "f", "g", "h"],
                &values,
                300_000,
            )
            .await
        }));
    }
    for task in tasks {
        let result = task.await.unwrap();
        let info = result.unwrap_or_else(|s| panic!("{:?}: {}", s.code(), s.message()));
        assert_eq!(info.rows, 40_000);
    }
    let mut client = app.datasets().await;
    let listed = client
        .list(proto::ListDatasetsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.datasets.len(), 16);
}

fn cubic_rows(rate: f64, n: usize) -> Vec<f64> {
    (0..n)
        .flat_map(|i| {
            let t = i as f64 / rate;
            [t, 1.0 + 2.0 * t - 3.0 * t * t + t * t * t, t * t * t]
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn resampling_a_cubic_from_480_to_500_hz_is_exact_and_stored_as_a_new_data_set() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let master = upload(
        &mut client,
        "master",
        &["t", "q1", "x"],
        &cubic_rows(480.0, 481),
        4096,
    )
    .await
    .unwrap();
    let by_rate = client
        .resample(proto::ResampleDatasetRequest {
            id: master.id.clone(),
            grid: Some(proto::resample_dataset_request::Grid::RateHz(500.0)),
            name: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    // 481 samples at 480 Hz span exactly 1 s: 501 grid times at 500 Hz, the last one on the
    // last sample, so nothing is lost.
    assert_eq!(by_rate.loss, Some(proto::ResampleLoss::default()));
    assert_eq!(by_rate.clipped_grid_points, 0);
    let by_rate = by_rate.dataset.unwrap();
    assert_eq!(by_rate.name, "master-resampled");
    assert_eq!(by_rate.sample_rate_hz, 500.0);
    assert!((500..=501).contains(&by_rate.rows), "{}", by_rate.rows);
    let (_, bytes) = download(&mut client, &by_rate.id).await.unwrap();
    for row in mantra::codec::decode_f64s(&bytes).unwrap().chunks(3) {
        let t = row[0];
        assert!((row[1] - (1.0 + 2.0 * t - 3.0 * t * t + t * t * t)).abs() < 1e-9);
        assert!((row[2] - t * t * t).abs() < 1e-9);
    }

    let wam = upload(
        &mut client,
        "wam",
        &["t", "q1", "x"],
        &cubic_rows(500.0, 400),
        4096,
    )
    .await
    .unwrap();
    let like = client
        .resample(proto::ResampleDatasetRequest {
            id: master.id,
            grid: Some(proto::resample_dataset_request::Grid::LikeDatasetId(wam.id)),
            name: "master@wam".into(),
        })
        .await
        .unwrap()
        .into_inner();
    // The WAM's times end at 399/500 s; the master's samples after that are lost, counted
    // here independently: i/480 > 399/500.
    let after = (0..481)
        .filter(|i| *i as f64 / 480.0 > 399.0 / 500.0)
        .count() as u64;
    assert_eq!(
        like.loss,
        Some(proto::ResampleLoss {
            rows_before: 0,
            rows_after: after
        })
    );
    assert_eq!(like.clipped_grid_points, 0);
    let like = like.dataset.unwrap();
    assert_eq!((like.name.as_str(), like.rows), ("master@wam", 400));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn resampling_without_a_time_column_or_with_non_increasing_time_is_invalid() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let rows: Vec<f64> = (0..10).map(f64::from).collect();
    let no_time = upload(&mut client, "a", &["q1", "q2"], &rows, 4096)
        .await
        .unwrap();
    let stuck = upload(
        &mut client,
        "b",
        &["t", "q1"],
        &[0.0, 1.0, 0.1, 2.0, 0.1, 3.0, 0.2, 4.0, 0.3, 5.0],
        4096,
    )
    .await
    .unwrap();
    for (id, needle) in [(no_time.id, "time column"), (stuck.id, "increasing")] {
        let status = client
            .resample(proto::ResampleDatasetRequest {
                id,
                grid: Some(proto::resample_dataset_request::Grid::RateHz(100.0)),
                name: String::new(),
            })
            .await
            .unwrap_err();
        assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
        assert!(status.message().contains(needle), "{}", status.message());
    }
}
