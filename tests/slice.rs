//! `DatasetService.Slice` against a real server (SQLite, or PostgreSQL with
//! `MANTRA_TEST_BACKEND=postgres`): every selection compared bit for bit with a local
//! computation on a data set of several store chunks; the seeded split disjoint, covering and
//! reproducible; every refusal's code and field with nothing stored; tenants kept apart; a
//! slice whose source vanishes midway stores nothing; the result trains like any data set;
//! and the CLI, human and `--json`.

mod common;

use common::{SplitMix, TestApp, download, spawn_app, spawn_app_with_config, upload};
use mantra::auth::{new_token, token_file_entry};
use mantra::codec::decode_f64s;
use mantra::ingest::STORE_CHUNK_BYTES;
use mantra::proto::{self, dataset_service_client::DatasetServiceClient};
use mantra::tenant::Tenant;
use mantra::transport::{Credentials, with_credentials};
use tonic::Code;
use tonic::transport::Channel;

const COLS: [&str; 3] = ["t", "q1", "x"];

/// `rows` rows of `t = i / 1000` and two columns of random finite bit patterns (subnormals,
/// signed zeros and extreme exponents included), so a copy that is not bit-exact shows.
fn recording(rows: usize, seed: u64) -> Vec<f64> {
    let mut g = SplitMix(seed);
    (0..rows)
        .flat_map(|i| [i as f64 / 1000.0, g.finite_bits(), g.finite_bits()])
        .collect()
}

/// Enough rows for three store chunks.
fn big_rows() -> usize {
    let rows_per_chunk = STORE_CHUNK_BYTES / (8 * COLS.len());
    2 * rows_per_chunk + rows_per_chunk / 2
}

fn request(id: &str) -> proto::SliceRequest {
    proto::SliceRequest {
        id: id.into(),
        ..Default::default()
    }
}

fn range(start: u64, end: u64) -> proto::RowRange {
    proto::RowRange { start, end }
}

fn time(start_s: Option<f64>, end_s: Option<f64>) -> Option<proto::TimeRange> {
    Some(proto::TimeRange { start_s, end_s })
}

/// The reference: the row numbers the documented pipeline keeps, and the complement's,
/// computed directly from the request over the whole matrix.
fn reference(r: &proto::SliceRequest, values: &[f64]) -> (Vec<usize>, Vec<usize>) {
    let cols = COLS.len();
    let rows = values.len() / cols;
    let mut kept: Vec<usize> = (0..rows)
        .filter(|&i| {
            r.row_ranges.is_empty()
                || r.row_ranges
                    .iter()
                    .any(|g| g.start as usize <= i && i < g.end as usize)
        })
        .filter(|&i| {
            let t = values[i * cols];
            r.time_range
                .as_ref()
                .is_none_or(|g| g.start_s.is_none_or(|s| t >= s) && g.end_s.is_none_or(|e| t < e))
        })
        .collect();
    if let Some(k) = r.every {
        let offset = r.every_offset as usize;
        kept = kept
            .into_iter()
            .enumerate()
            .filter(|(j, _)| *j >= offset && (j - offset).is_multiple_of(k as usize))
            .map(|(_, i)| i)
            .collect();
    }
    let Some(f) = r.fraction else {
        return (kept, Vec::new());
    };
    // Algorithm S on SplitMix64, as documented in the proto.
    let n = kept.len() as u64;
    let mut to_keep = (f * n as f64).round() as u64;
    let mut g = SplitMix(r.seed);
    let (mut chosen, mut rest) = (Vec::new(), Vec::new());
    for (i, row) in kept.into_iter().enumerate() {
        let m = n - i as u64;
        let threshold = m.wrapping_neg() % m;
        let x = loop {
            let x = g.next_u64();
            if x >= threshold {
                break x % m;
            }
        };
        if x < to_keep {
            to_keep -= 1;
            chosen.push(row);
        } else {
            rest.push(row);
        }
    }
    (chosen, rest)
}

/// The bytes of `rows` of `values`, in that order.
fn bytes_of(rows: &[usize], values: &[f64]) -> Vec<u8> {
    let cols = COLS.len();
    rows.iter()
        .flat_map(|&i| values[i * cols..(i + 1) * cols].iter())
        .flat_map(|v| v.to_le_bytes())
        .collect()
}

async fn slice(
    client: &mut DatasetServiceClient<Channel>,
    r: proto::SliceRequest,
) -> Result<proto::SliceResponse, tonic::Status> {
    client.slice(r).await.map(|r| r.into_inner())
}

/// Checks that `info` keeps `source`'s columns (names, roles, joint indices) and robot.
fn same_columns(info: &proto::DatasetInfo, source: &proto::DatasetInfo) {
    assert_eq!(info.columns, source.columns);
    assert_eq!(info.robot, source.robot);
    assert_eq!(info.cols, source.cols);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ranges_time_and_every_keep_exactly_the_rows_computed_locally_across_chunks() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let values = recording(big_rows(), 1);
    let source = upload(&mut client, "walk", &COLS, &values, 1 << 20)
        .await
        .unwrap();
    let store = app.store().await;
    let id = mantra::ids::DatasetId::parse(&source.id, "id").unwrap();
    let source_chunks = store.dataset_chunks(&id).await.unwrap();
    assert_eq!(source_chunks.len(), 3, "the data set spans several chunks");
    let boundary = source_chunks[1].row_start;
    let n = source.rows;

    let cases: Vec<(&str, proto::SliceRequest, f64)> = vec![
        (
            "overlapping ranges, one across a chunk boundary, one at the end",
            proto::SliceRequest {
                row_ranges: vec![
                    range(boundary - 100, boundary + 50),
                    range(3, 10),
                    range(0, 5),
                    range(n - 7, n),
                ],
                ..request(&source.id)
            },
            500.0,
        ),
        (
            "every 7th from position 3",
            proto::SliceRequest {
                every: Some(7),
                every_offset: 3,
                ..request(&source.id)
            },
            500.0 / 7.0,
        ),
        (
            "a time range",
            proto::SliceRequest {
                time_range: time(Some(100.0), Some(250.5)),
                ..request(&source.id)
            },
            500.0,
        ),
        (
            "all three: ranges, an open-ended time range, then every 3rd from 1",
            proto::SliceRequest {
                row_ranges: vec![range(1000, 300_000), range(350_000, 360_001)],
                time_range: time(Some(50.0), None),
                every: Some(3),
                every_offset: 1,
                ..request(&source.id)
            },
            500.0 / 3.0,
        ),
        (
            "every row: a multi-chunk copy",
            proto::SliceRequest {
                every: Some(1),
                name: "copy".into(),
                ..request(&source.id)
            },
            500.0,
        ),
    ];
    for (what, r, rate) in cases {
        let (rows, rest) = reference(&r, &values);
        assert!(rest.is_empty());
        let reply = slice(&mut client, r.clone()).await.expect(what);
        let info = reply.dataset.unwrap();
        assert_eq!(info.rows, rows.len() as u64, "{what}");
        assert!(reply.complement.is_none(), "{what}");
        same_columns(&info, &source);
        assert!(
            (info.sample_rate_hz - rate).abs() < 1e-12,
            "{what}: {info:?}"
        );
        let counts = reply.counts.unwrap();
        assert_eq!(counts.source_rows, n, "{what}");
        assert_eq!(counts.after_every, rows.len() as u64, "{what}");
        let (_, bytes) = download(&mut client, &info.id).await.unwrap();
        assert!(
            bytes == bytes_of(&rows, &values),
            "{what}: the bytes differ"
        );
        if r.name == "copy" {
            assert_eq!(info.sha256, source.sha256);
            let out_id = mantra::ids::DatasetId::parse(&info.id, "id").unwrap();
            assert_eq!(store.dataset_chunks(&out_id).await.unwrap().len(), 3);
        } else {
            assert_eq!(info.name, "walk-slice");
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_seeded_fraction_and_its_complement_are_disjoint_cover_and_reproduce() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let values = recording(big_rows(), 2);
    let source = upload(&mut client, "walk", &COLS, &values, 1 << 20)
        .await
        .unwrap();
    let split = proto::SliceRequest {
        time_range: time(None, Some(300.0)),
        every: Some(2),
        fraction: Some(0.8),
        seed: 7,
        complement: true,
        ..request(&source.id)
    };
    let named = proto::SliceRequest {
        name: "train".into(),
        complement_name: "test".into(),
        ..split.clone()
    };
    let first = slice(&mut client, named).await.unwrap();
    let (train, test) = (first.dataset.unwrap(), first.complement.unwrap());
    assert_eq!((train.name.as_str(), test.name.as_str()), ("train", "test"));
    let counts = first.counts.unwrap();
    assert_eq!(counts.after_time_range, 300_000);
    assert_eq!(counts.after_every, 150_000);
    assert_eq!(train.rows, 120_000, "exactly round(0.8 · 150 000)");
    assert_eq!(test.rows, 30_000);
    for info in [&train, &test] {
        same_columns(info, &source);
        assert_eq!(
            info.sample_rate_hz, 0.0,
            "a random fraction's spacing is irregular"
        );
    }

    let (want_train, want_test) = reference(&split, &values);
    let (_, train_bytes) = download(&mut client, &train.id).await.unwrap();
    let (_, test_bytes) = download(&mut client, &test.id).await.unwrap();
    assert!(train_bytes == bytes_of(&want_train, &values), "train bytes");
    assert!(test_bytes == bytes_of(&want_test, &values), "test bytes");
    // Disjoint, covering stage 3's rows, each in row order (times are unique and increasing).
    let times =
        |b: &[u8]| -> Vec<f64> { decode_f64s(b).unwrap().chunks(3).map(|r| r[0]).collect() };
    let (a, b) = (times(&train_bytes), times(&test_bytes));
    assert!(a.windows(2).all(|w| w[0] < w[1]) && b.windows(2).all(|w| w[0] < w[1]));
    let mut all: Vec<f64> = a.iter().chain(&b).copied().collect();
    all.sort_by(f64::total_cmp);
    let stage3: Vec<f64> = (0..300_000).step_by(2).map(|i| i as f64 / 1000.0).collect();
    assert_eq!(
        all, stage3,
        "together exactly the rows chosen from, none twice"
    );

    // The same seed again (default names): the same rows; another seed: other rows.
    let again = slice(&mut client, split.clone()).await.unwrap();
    let (train2, test2) = (again.dataset.unwrap(), again.complement.unwrap());
    assert_eq!(
        (train2.name.as_str(), test2.name.as_str()),
        ("walk-slice", "walk-rest")
    );
    assert_ne!(train2.id, train.id);
    assert_eq!(
        (train2.sha256, test2.sha256),
        (train.sha256.clone(), test.sha256.clone())
    );
    let other = slice(
        &mut client,
        proto::SliceRequest {
            seed: 8,
            ..split.clone()
        },
    )
    .await
    .unwrap();
    let other = other.dataset.unwrap();
    assert_eq!(other.rows, 120_000);
    assert_ne!(other.sha256, train.sha256);

    // Without the complement only the chosen rows are stored.
    let alone = slice(
        &mut client,
        proto::SliceRequest {
            complement: false,
            ..split
        },
    )
    .await
    .unwrap();
    assert!(alone.complement.is_none());
    assert_eq!(alone.dataset.unwrap().sha256, train.sha256);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_request_is_refused_naming_the_field_and_stores_nothing() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let small = upload(&mut client, "small", &COLS, &recording(100, 3), 1 << 16)
        .await
        .unwrap()
        .id;
    let untimed = upload(&mut client, "untimed", &["a", "b"], &[1.0; 20], 1 << 16)
        .await
        .unwrap()
        .id;
    let chunks_before = app.store().await.count_all_chunks().await.unwrap();
    let r = || request(&small);
    let cases: Vec<(&str, proto::SliceRequest, Code, &str)> = vec![
        ("no id", request(""), Code::InvalidArgument, "id:"),
        (
            "malformed id",
            request("nope"),
            Code::InvalidArgument,
            "id:",
        ),
        (
            "unknown id",
            request("ds_00000000000000000000000000"),
            Code::NotFound,
            "data set ds_00000000000000000000000000 not found",
        ),
        (
            "an empty range",
            proto::SliceRequest {
                row_ranges: vec![range(0, 5), range(5, 5)],
                ..r()
            },
            Code::InvalidArgument,
            "row_ranges[1]: 5..5 is empty",
        ),
        (
            "a reversed range",
            proto::SliceRequest {
                row_ranges: vec![range(6, 5)],
                ..r()
            },
            Code::InvalidArgument,
            "row_ranges[0]: 6..5 is reversed",
        ),
        (
            "a range past the end",
            proto::SliceRequest {
                row_ranges: vec![range(0, 10), range(50, 101)],
                ..r()
            },
            Code::InvalidArgument,
            "row_ranges[1]: 50..101 ends past the data set's 100 rows",
        ),
        (
            "a range to u64::MAX",
            proto::SliceRequest {
                row_ranges: vec![range(0, u64::MAX)],
                ..r()
            },
            Code::InvalidArgument,
            "row_ranges[0]:",
        ),
        (
            "too many ranges",
            proto::SliceRequest {
                row_ranges: vec![range(0, 1); 10_001],
                ..r()
            },
            Code::InvalidArgument,
            "row_ranges: 10001 ranges",
        ),
        (
            "a time range without a time column",
            proto::SliceRequest {
                time_range: time(Some(0.0), Some(1.0)),
                ..request(&untimed)
            },
            Code::InvalidArgument,
            "time_range: data set",
        ),
        (
            "a NaN start",
            proto::SliceRequest {
                time_range: time(Some(f64::NAN), Some(1.0)),
                ..r()
            },
            Code::InvalidArgument,
            "time_range.start_s: must be finite",
        ),
        (
            "an infinite end",
            proto::SliceRequest {
                time_range: time(None, Some(f64::INFINITY)),
                ..r()
            },
            Code::InvalidArgument,
            "time_range.end_s: must be finite",
        ),
        (
            "a reversed time range",
            proto::SliceRequest {
                time_range: time(Some(2.0), Some(1.0)),
                ..r()
            },
            Code::InvalidArgument,
            "time_range: start_s 2 is not below end_s 1",
        ),
        (
            "a time range with no bound",
            proto::SliceRequest {
                time_range: time(None, None),
                ..r()
            },
            Code::InvalidArgument,
            "time_range: neither",
        ),
        (
            "a time range past the data",
            proto::SliceRequest {
                time_range: time(Some(5.0), None),
                ..r()
            },
            Code::InvalidArgument,
            "time_range: no row has a time in [5, +inf); their times span [0, 0.099]",
        ),
        (
            "a time range outside the row ranges' times",
            proto::SliceRequest {
                row_ranges: vec![range(0, 10)],
                time_range: time(Some(0.05), None),
                ..r()
            },
            Code::InvalidArgument,
            "time_range: none of the 10 rows in row_ranges",
        ),
        (
            "every 0",
            proto::SliceRequest {
                every: Some(0),
                ..r()
            },
            Code::InvalidArgument,
            "every: must be ≥ 1",
        ),
        (
            "an offset without every",
            proto::SliceRequest {
                every_offset: 2,
                ..r()
            },
            Code::InvalidArgument,
            "every_offset: is 2 but every is not set",
        ),
        (
            "an offset past the rows",
            proto::SliceRequest {
                row_ranges: vec![range(0, 10)],
                every: Some(2),
                every_offset: 10,
                ..r()
            },
            Code::InvalidArgument,
            "every_offset: 10 is not below the 10 rows",
        ),
        (
            "fraction 0",
            proto::SliceRequest {
                fraction: Some(0.0),
                ..r()
            },
            Code::InvalidArgument,
            "fraction: must be strictly between 0 and 1, got 0",
        ),
        (
            "fraction 1",
            proto::SliceRequest {
                fraction: Some(1.0),
                ..r()
            },
            Code::InvalidArgument,
            "fraction: must be strictly between 0 and 1, got 1",
        ),
        (
            "fraction NaN",
            proto::SliceRequest {
                fraction: Some(f64::NAN),
                ..r()
            },
            Code::InvalidArgument,
            "fraction: must be strictly between 0 and 1, got NaN",
        ),
        (
            "a fraction that rounds to no row",
            proto::SliceRequest {
                fraction: Some(0.004),
                ..r()
            },
            Code::InvalidArgument,
            "fraction: 0.004 of 100 rows rounds to 0 rows",
        ),
        (
            "a fraction that leaves the complement empty",
            proto::SliceRequest {
                fraction: Some(0.996),
                complement: true,
                ..r()
            },
            Code::InvalidArgument,
            "fraction: 0.996 of 100 rows rounds to all 100; the complement would be empty",
        ),
        (
            "a seed without a fraction",
            proto::SliceRequest { seed: 7, ..r() },
            Code::InvalidArgument,
            "seed: is 7 but fraction is not set",
        ),
        (
            "a complement without a fraction",
            proto::SliceRequest {
                complement: true,
                ..r()
            },
            Code::InvalidArgument,
            "complement: needs fraction",
        ),
        (
            "a complement name without a complement",
            proto::SliceRequest {
                fraction: Some(0.5),
                complement_name: "test".into(),
                ..r()
            },
            Code::InvalidArgument,
            "complement_name: is set but complement is not",
        ),
        (
            "a name too long",
            proto::SliceRequest {
                name: "n".repeat(300),
                ..r()
            },
            Code::InvalidArgument,
            "name: is 300 bytes long",
        ),
        (
            "a bad complement name",
            proto::SliceRequest {
                fraction: Some(0.5),
                complement: true,
                complement_name: "a\nb".into(),
                ..r()
            },
            Code::InvalidArgument,
            "complement_name: must not contain control characters",
        ),
    ];
    for (what, req, code, message) in cases {
        let e = slice(&mut client, req).await.expect_err(what);
        assert_eq!(e.code(), code, "{what}: {}", e.message());
        assert!(
            e.message().starts_with(message),
            "{what}: '{}' does not start with '{message}'",
            e.message()
        );
    }
    let listed = client
        .list(proto::ListDatasetsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.datasets.len(), 2, "{:?}", listed.datasets);
    assert_eq!(
        app.store().await.count_all_chunks().await.unwrap(),
        chunks_before
    );

    // The server is fine, and a slice is an ordinary data set: a model trains on it.
    let train = slice(
        &mut client,
        proto::SliceRequest {
            fraction: Some(0.5),
            seed: 1,
            ..r()
        },
    )
    .await
    .unwrap()
    .dataset
    .unwrap();
    assert_eq!(train.rows, 50);
    let uniform: Vec<f64> = (0..60)
        .flat_map(|i| {
            let t = i as f64 / 100.0;
            [t, t.sin(), t.cos()]
        })
        .collect();
    let smooth = upload(&mut client, "smooth", &COLS, &uniform, 1 << 16)
        .await
        .unwrap()
        .id;
    let smooth_half = slice(
        &mut client,
        proto::SliceRequest {
            every: Some(2),
            ..request(&smooth)
        },
    )
    .await
    .unwrap()
    .dataset
    .unwrap();
    let model = app
        .models()
        .await
        .train(proto::TrainModelRequest {
            dataset_ids: vec![smooth_half.id.clone()],
            inputs: Some(proto::ColumnSelection {
                entries: vec!["q1".into()],
                ..Default::default()
            }),
            outputs: Some(proto::ColumnSelection {
                entries: vec!["x".into()],
                ..Default::default()
            }),
            capacity: Some(20),
            hyperparameters: Some(proto::Hyperparameters {
                length_scales: vec![1.0],
                signal_variance: 1.0,
                noise_variance: 0.01,
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert!(!model.id.is_empty());
}

/// A server with a token file: team-a (writer and read-only) and team-b.
async fn tenant_server() -> (TestApp, [String; 3]) {
    let tokens = [new_token(), new_token(), new_token()];
    let file = tempfile::NamedTempFile::new().unwrap();
    let team = |t: &str| Tenant::parse(t, "t").unwrap();
    std::fs::write(
        file.path(),
        format!(
            "{}{}{}",
            token_file_entry(&tokens[0], &team("team-a"), false),
            token_file_entry(&tokens[1], &team("team-a"), true),
            token_file_entry(&tokens[2], &team("team-b"), false),
        ),
    )
    .unwrap();
    let path = file.into_temp_path().keep().unwrap();
    let app = spawn_app_with_config(|c| c.auth_tokens = Some(path)).await;
    (app, tokens)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn another_tenants_data_set_is_not_found_and_a_read_only_token_cannot_slice() {
    let (app, [a, a_read_only, b]) = tenant_server().await;
    let as_ = |token: String| {
        let channel = app.channel();
        async move {
            DatasetServiceClient::new(with_credentials(
                channel.await,
                Credentials::bearer(&token).unwrap(),
            ))
        }
    };
    let (mut a, mut ro, mut b) = (as_(a).await, as_(a_read_only).await, as_(b).await);
    let a_id = upload(&mut a, "a-walk", &COLS, &recording(100, 4), 1 << 16)
        .await
        .unwrap()
        .id;
    let split = proto::SliceRequest {
        fraction: Some(0.5),
        complement: true,
        ..request(&a_id)
    };
    let e = b.slice(split.clone()).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e:?}");
    assert_eq!(e.message(), format!("data set {a_id} not found"));
    let e = ro.slice(split.clone()).await.unwrap_err();
    assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
    let listed = |c: &mut DatasetServiceClient<mantra::transport::ClientChannel>| {
        let mut c = c.clone();
        async move {
            c.list(proto::ListDatasetsRequest::default())
                .await
                .unwrap()
                .into_inner()
                .datasets
                .len()
        }
    };
    assert_eq!(listed(&mut b).await, 0);
    assert_eq!(listed(&mut a).await, 1);
    // The owner may, and the new data sets are the owner's alone.
    let reply = a.slice(split).await.unwrap().into_inner();
    assert_eq!(listed(&mut a).await, 3);
    assert_eq!(listed(&mut b).await, 0);
    let e = b
        .get(proto::GetDatasetRequest {
            id: reply.complement.unwrap().id,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slice_whose_source_is_deleted_midway_stores_nothing() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    // 24 store chunks: the slice is far from done when its first output chunk lands.
    let rows = 24 * (STORE_CHUNK_BYTES / 24);
    let values: Vec<f64> = (0..rows).flat_map(|i| [i as f64, 1.0, 2.0]).collect();
    let source = upload(&mut client, "big", &COLS, &values, 4 << 20)
        .await
        .unwrap();
    let store = app.store().await;
    let source_chunks = store.count_all_chunks().await.unwrap();
    assert_eq!(source_chunks, 24);
    let mut slicing = client.clone();
    let id = source.id.clone();
    let task = tokio::spawn(async move {
        slicing
            .slice(proto::SliceRequest {
                fraction: Some(0.5),
                complement: true,
                ..request(&id)
            })
            .await
    });
    // Once an output chunk is stored, the source goes.
    let started = std::time::Instant::now();
    while store.count_all_chunks().await.unwrap() <= source_chunks {
        assert!(started.elapsed().as_secs() < 60, "the slice never wrote");
        tokio::time::sleep(std::time::Duration::from_millis(2)).await;
    }
    client
        .delete(proto::DeleteDatasetRequest {
            id: source.id.clone(),
        })
        .await
        .unwrap();
    let e = task.await.unwrap().unwrap_err();
    assert_eq!(e.code(), Code::Aborted, "{e:?}");
    assert!(e.message().contains("deleted during the read"), "{e:?}");
    let listed = client
        .list(proto::ListDatasetsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(listed.datasets.is_empty(), "{:?}", listed.datasets);
    app.assert_no_chunks_remain().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_cli_slices_with_human_and_json_output() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let values = recording(200, 5);
    let source = upload(&mut client, "walk", &COLS, &values, 1 << 16)
        .await
        .unwrap();
    let run = |rest: Vec<&str>| common::mantra(common::cli_args(&app.url, &rest));

    let json = common::json_of(
        &run(vec![
            "dataset", "slice", &source.id, "--rows", "10..=109", "--time", "0.02..", "--every",
            "3", "--offset", "1", "--json",
        ])
        .await,
    );
    let r = proto::SliceRequest {
        row_ranges: vec![range(10, 110)],
        time_range: time(Some(0.02), None),
        every: Some(3),
        every_offset: 1,
        ..request(&source.id)
    };
    let (want, _) = reference(&r, &values);
    assert_eq!(json["rows"], want.len() as u64);
    assert_eq!(json["name"], "walk-slice");
    assert!(json["complement"].is_null());
    assert_eq!(json["counts"]["after_rows"], 100);
    assert_eq!(json["counts"]["after_time"], 90);
    assert_eq!(json["counts"]["after_every"], 30);
    let (_, bytes) = download(&mut client, json["id"].as_str().unwrap())
        .await
        .unwrap();
    assert!(bytes == bytes_of(&want, &values));

    let out = run(vec![
        "dataset",
        "slice",
        &source.id,
        "--fraction",
        "0.75",
        "--seed",
        "7",
        "--name",
        "train",
        "--complement-name",
        "test",
    ])
    .await;
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("name:        train\n"), "{stdout}");
    assert!(stdout.contains("shape:       150 × 3\n"), "{stdout}");
    assert!(stdout.contains("(test), 50 rows"), "{stdout}");
    assert!(
        stdout.contains("150 chosen by --fraction 0.75 --seed 7"),
        "{stdout}"
    );

    let out = run(vec!["dataset", "slice", &source.id, "--every", "0"]).await;
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("every: must be ≥ 1"), "{stderr}");
    let out = run(vec!["dataset", "slice", &source.id, "--rows", "1-5"]).await;
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("is not START..END"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
