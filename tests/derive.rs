//! `DatasetService.Derive` against a real server: velocities and accelerations smoothed from a
//! noisy recording match the plant's own (noise-free) ones; derived columns replace their
//! namesakes in place; bad requests are INVALID_ARGUMENT naming the field, with nothing stored;
//! and `mantra dataset derive` prints the result as one JSON object.

mod common;

use common::{cli_args, download, json_of, mantra, spawn_app, upload};
use mantra::codec::decode_f64s;
use mantra::proto::{self, SmoothingMethod};
use mantra::robot::{self, RecordConfig, Recording, Task};
use tonic::Code;

/// A WAM trefoil, 4 s at 500 Hz, with or without the default measurement noise (σ_q 1e-4 rad).
/// The controller sees the true state either way, so both recordings have the same motion.
fn trefoil(noise: bool) -> Recording {
    let chain = robot::wam();
    let q0 = robot::wam_start_posture();
    let task = Task::Trefoil(robot::wam_trefoil(&chain, &q0).unwrap());
    let mut config = RecordConfig::new(4.0, robot::WAM_CONTROL_HZ, q0);
    if !noise {
        config = config.without_noise();
    }
    robot::record(&chain, &task, &config, |_| {}).unwrap()
}

fn column(names: &[String], values: &[f64], name: &str) -> Vec<f64> {
    let c = names.iter().position(|n| n == name).unwrap();
    values.chunks_exact(names.len()).map(|r| r[c]).collect()
}

/// RMS of a − b over the rows from 0.5 s to 3.5 s, relative to the RMS of b there.
fn inner_rel_rms(a: &[f64], b: &[f64]) -> f64 {
    let range = 250..1750;
    let e: f64 = range.clone().map(|i| (a[i] - b[i]).powi(2)).sum();
    let s: f64 = range.map(|i| b[i] * b[i]).sum();
    (e / s).sqrt()
}

fn derive_request(id: &str) -> proto::DeriveRequest {
    proto::DeriveRequest {
        id: id.into(),
        ..Default::default()
    }
}

async fn dataset_count(app: &common::TestApp) -> usize {
    app.datasets()
        .await
        .list(proto::ListDatasetsRequest {
            page_size: 1000,
            page_token: String::new(),
        })
        .await
        .unwrap()
        .into_inner()
        .datasets
        .len()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn smoothed_derivatives_of_a_noisy_recording_match_the_plants_own() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let (noisy, clean) = (trefoil(true), trefoil(false));
    let names: Vec<&str> = noisy.columns.iter().map(String::as_str).collect();
    let info = upload(&mut client, "trefoil", &names, &noisy.data, 1 << 20)
        .await
        .unwrap();

    let reply = client
        .derive(proto::DeriveRequest {
            name: "trefoil-smooth".into(),
            ..derive_request(&info.id)
        })
        .await
        .unwrap()
        .into_inner();
    let out = reply.dataset.unwrap();
    // dq1.., ddq1.. existed: replaced in place, so the columns are the same
    assert_eq!(out.name, "trefoil-smooth");
    assert_eq!((out.rows, out.cols), (info.rows, info.cols));
    let out_names: Vec<String> = out.columns.iter().map(|c| c.name.clone()).collect();
    assert_eq!(out_names, noisy.columns);
    assert_eq!(out.columns[8].role, proto::ColumnRole::JointVelocity as i32);
    assert_eq!(out.columns[8].joint_index, Some(1));
    assert_eq!(reply.columns.len(), 7);
    for (j, c) in reply.columns.iter().enumerate() {
        assert_eq!(c.column, format!("q{}", j + 1));
        assert_eq!(
            (c.velocity_column.as_str(), c.acceleration_column.as_str()),
            (
                format!("dq{}", j + 1).as_str(),
                format!("ddq{}", j + 1).as_str()
            )
        );
        let std = c.residual_std.unwrap();
        assert!((std / 1e-4 - 1.0).abs() < 0.15, "{c:?}");
        assert!(c.smoothing_lambda > 0.0 && c.gcv_score.unwrap() > 0.0);
        // the trefoil does not move joint 7: GCV wants a straight line, the search's end
        assert_eq!(c.at_search_bound, j == 6, "{c:?}");
        assert!(c.degrees_of_freedom > 2.0 && c.degrees_of_freedom < out.rows as f64);
    }

    let (_, bytes) = download(&mut client, &out.id).await.unwrap();
    let values = decode_f64s(&bytes).unwrap();
    let mut worst = (0.0f64, 0.0f64);
    for j in 1..=6 {
        let q = column(&out_names, &values, &format!("q{j}"));
        let (dq, ddq) = (
            column(&out_names, &values, &format!("dq{j}")),
            column(&out_names, &values, &format!("ddq{j}")),
        );
        let exact = |name: &str| column(&clean.columns, &clean.data, name);
        let (e_dq, e_ddq) = (
            inner_rel_rms(&dq, &exact(&format!("dq{j}"))),
            inner_rel_rms(&ddq, &exact(&format!("ddq{j}"))),
        );
        // the smoothed positions lie closer to the truth than the noisy ones
        let (truth, rec) = (
            exact(&format!("q{j}")),
            column(&noisy.columns, &noisy.data, &format!("q{j}")),
        );
        let err = |a: &[f64]| {
            (a.iter()
                .zip(&truth)
                .map(|(x, y)| (x - y).powi(2))
                .sum::<f64>()
                / a.len() as f64)
                .sqrt()
        };
        assert!(
            err(&q) < 0.7 * err(&rec),
            "q{j}: {} vs {}",
            err(&q),
            err(&rec)
        );
        println!("q{j}: relative RMS error dq {e_dq:.4}, ddq {e_ddq:.4}");
        // measured: dq ≤ 0.012, ddq 0.03–0.20 for joints 1–5, but 0.58 for the light wrist
        // joint 6, whose plant acceleration is small and carries the PD's tick-to-tick
        // content, which no smoother of q recovers
        let ddq_bound = if j == 6 { 1.0 } else { 0.3 };
        assert!(e_ddq < ddq_bound, "q{j}: ddq {e_ddq}");
        worst = (worst.0.max(e_dq), worst.1.max(e_ddq));
    }
    println!(
        "derived from σ_q = 1e-4: worst relative RMS error dq {:.4}, ddq {:.4} (0.5–3.5 s)",
        worst.0, worst.1
    );
    assert!(worst.0 < 0.02, "{worst:?}");

    // the interpolating spline differentiates the noise: accelerations far off
    let raw = client
        .derive(proto::DeriveRequest {
            method: SmoothingMethod::None as i32,
            columns: vec!["q1".into()],
            drop_other_columns: true,
            ..derive_request(&info.id)
        })
        .await
        .unwrap()
        .into_inner();
    let raw_info = raw.dataset.unwrap();
    let raw_names: Vec<String> = raw_info.columns.iter().map(|c| c.name.clone()).collect();
    assert_eq!(raw_names, ["t", "q1", "dq1", "ddq1"]);
    assert_eq!(raw.columns[0].gcv_score, None);
    assert_eq!(raw.columns[0].degrees_of_freedom, info.rows as f64);
    let (_, bytes) = download(&mut client, &raw_info.id).await.unwrap();
    let raw_values = decode_f64s(&bytes).unwrap();
    // interpolation keeps the positions as recorded
    assert_eq!(
        column(&raw_names, &raw_values, "q1"),
        column(&noisy.columns, &noisy.data, "q1")
    );
    let e = inner_rel_rms(
        &column(&raw_names, &raw_values, "ddq1"),
        &column(&clean.columns, &clean.data, "ddq1"),
    );
    println!("interpolated: relative RMS error ddq1 {e:.1}");
    assert!(e > 1.0, "{e}");

    // a stated noise level; positions kept as recorded
    let by_noise = client
        .derive(proto::DeriveRequest {
            method: SmoothingMethod::Noise as i32,
            noise_std: 1e-4,
            columns: vec!["q2".into()],
            keep_recorded_positions: true,
            ..derive_request(&info.id)
        })
        .await
        .unwrap()
        .into_inner();
    assert!((by_noise.columns[0].rms_residual / 1e-4 - 1.0).abs() < 1e-6);
    assert_eq!(by_noise.dataset.unwrap().name, "trefoil-derived");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_derive_requests_name_the_field_and_store_nothing() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let ramp: Vec<f64> = (0..20)
        .flat_map(|i| [i as f64 * 0.01, (i as f64).sin(), 0.5])
        .collect();
    let good = upload(&mut client, "good", &["t", "q1", "tau1"], &ramp, 1 << 20)
        .await
        .unwrap();
    let no_time = upload(&mut client, "no-time", &["s", "q1", "tau1"], &ramp, 1 << 20)
        .await
        .unwrap();
    let mut back = ramp.clone();
    back[3 * 7] = 0.0; // row 7 goes back in time
    let unsorted = upload(
        &mut client,
        "unsorted",
        &["t", "q1", "tau1"],
        &back,
        1 << 20,
    )
    .await
    .unwrap();
    let short = upload(
        &mut client,
        "short",
        &["t", "q1", "tau1"],
        &ramp[..9],
        1 << 20,
    )
    .await
    .unwrap();
    let before = dataset_count(&app).await;

    let cases: Vec<(proto::DeriveRequest, &str)> = vec![
        (derive_request(&no_time.id), "id: "),
        (
            proto::DeriveRequest {
                columns: vec!["q9".into()],
                ..derive_request(&good.id)
            },
            "columns[0]: ",
        ),
        (
            proto::DeriveRequest {
                columns: vec!["t".into()],
                ..derive_request(&good.id)
            },
            "columns[0]: ",
        ),
        (derive_request(&unsorted.id), "time: "),
        (derive_request(&short.id), "rows: "),
        (
            proto::DeriveRequest {
                method: SmoothingMethod::Lambda as i32,
                smoothing_lambda: -1.0,
                ..derive_request(&good.id)
            },
            "smoothing_lambda: ",
        ),
        (
            proto::DeriveRequest {
                method: SmoothingMethod::Noise as i32,
                ..derive_request(&good.id)
            },
            "noise_std: ",
        ),
        (
            proto::DeriveRequest {
                name: " ".repeat(300),
                ..derive_request(&good.id)
            },
            "name: ",
        ),
    ];
    for (request, field) in cases {
        let status = client.derive(request.clone()).await.unwrap_err();
        assert_eq!(
            status.code(),
            Code::InvalidArgument,
            "{request:?}: {status:?}"
        );
        assert!(
            status.message().starts_with(field),
            "{field}: {}",
            status.message()
        );
    }
    let unknown = client
        .derive(derive_request("ds_00000000000000000000000000"))
        .await
        .unwrap_err();
    assert_eq!(unknown.code(), Code::NotFound);
    assert_eq!(dataset_count(&app).await, before, "nothing stored");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_output_over_the_size_limit_is_refused_before_any_work() {
    // 2000 rows × 2 columns = 32 kB fit; with dq1 and ddq1 (4 columns, 64 kB) they do not
    let app = common::spawn_app_with_limit(40_000).await;
    let mut client = app.datasets().await;
    let rows: Vec<f64> = (0..2000)
        .flat_map(|i| [i as f64 * 0.002, (i as f64 * 0.01).sin()])
        .collect();
    let info = upload(&mut client, "big", &["t", "q1"], &rows, 1 << 20)
        .await
        .unwrap();
    let status = client.derive(derive_request(&info.id)).await.unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert_eq!(dataset_count(&app).await, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mantra_dataset_derive_prints_the_new_data_set_and_each_columns_smoothing() {
    let app = spawn_app().await;
    let mut client = app.datasets().await;
    let rec = trefoil(true);
    let names: Vec<&str> = rec.columns.iter().map(String::as_str).collect();
    let info = upload(&mut client, "trefoil", &names, &rec.data, 1 << 20)
        .await
        .unwrap();
    let out = mantra(cli_args(
        &app.url,
        &[
            "dataset",
            "derive",
            &info.id,
            "--store-as",
            "smooth",
            "--columns",
            "q",
            "--only-derived",
            "--json",
        ],
    ))
    .await;
    let v = json_of(&out);
    assert_eq!(v["name"], "smooth");
    assert_eq!(v["smoothing"], "gcv");
    assert_eq!(v["cols"], 22, "{v}");
    let derived = v["derived"].as_array().unwrap();
    assert_eq!(derived.len(), 7);
    assert_eq!(derived[6]["acceleration_column"], "ddq7");
    assert!(derived[0]["residual_std"].as_f64().unwrap() > 5e-5);
    // an unknown smoothing is refused before any request
    let bad = mantra(cli_args(
        &app.url,
        &["dataset", "derive", &info.id, "--smoothing", "noise=-1"],
    ))
    .await;
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("noise"));
}
