//! The `mantra` binary as a user runs it, against a real server.

mod common;

use common::spawn_app;
use serde_json::Value;
use std::path::Path;
use std::process::Output;

async fn mantra(args: Vec<String>) -> Output {
    tokio::task::spawn_blocking(move || {
        std::process::Command::new(env!("CARGO_BIN_EXE_mantra"))
            .args(&args)
            .env_remove("MANTRA_SERVER")
            .output()
            .expect("runs mantra")
    })
    .await
    .unwrap()
}

fn args(server: &str, rest: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = rest.iter().map(|s| s.to_string()).collect();
    v.extend(["--server".to_string(), server.to_string()]);
    v
}

/// Parses stdout, which `--json` makes exactly one JSON object.
fn json_of(out: &Output) -> Value {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout.clone()).unwrap();
    assert_eq!(text.trim().lines().count(), 1, "one line of JSON: {text}");
    serde_json::from_str(text.trim()).expect("valid JSON")
}

/// Writes source and target rows as CSV, uploads both with the CLI, returns their ids.
async fn upload_pair_csv(
    app: &common::TestApp,
    s: &[f64],
    s_names: &[&str],
    t: &[f64],
    t_names: &[&str],
) -> Vec<String> {
    let mut ids = Vec::new();
    for (file, name, data, names) in [
        ("s.csv", "master", s, s_names),
        ("t.csv", "wam", t, t_names),
    ] {
        let path = app.dir().join(file);
        let rows: Vec<Vec<f64>> = data.chunks(names.len()).map(<[f64]>::to_vec).collect();
        write_csv(&path, names, &rows);
        let up = json_of(
            &mantra(args(
                &app.url,
                &[
                    "dataset",
                    "upload",
                    path.to_str().unwrap(),
                    "--name",
                    name,
                    "--json",
                ],
            ))
            .await,
        );
        ids.push(up["id"].as_str().unwrap().to_string());
    }
    ids
}

fn write_csv(path: &Path, names: &[&str], rows: &[Vec<f64>]) -> String {
    let mut buf = ryu::Buffer::new();
    let mut text = names.join(",") + "\n";
    for row in rows {
        let cells: Vec<String> = row.iter().map(|v| buf.format(*v).to_string()).collect();
        text += &(cells.join(",") + "\n");
    }
    std::fs::write(path, &text).unwrap();
    text
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn csv_upload_then_download_reproduces_the_file_exactly() {
    let app = spawn_app().await;
    let dir = app.dir();
    let input = dir.join("in.csv");
    let rows: Vec<Vec<f64>> = (0..50)
        .map(|i| {
            let t = i as f64 / 500.0;
            vec![
                t,
                (t * 3.0).sin(),
                -0.0,
                1e-310 * i as f64,
                0.1 + t,
                6.02e23,
            ]
        })
        .collect();
    let original = write_csv(&input, &["t", "q1", "dq1", "tau1", "x", "mass"], &rows);

    let up = json_of(
        &mantra(args(
            &app.url,
            &[
                "dataset",
                "upload",
                input.to_str().unwrap(),
                "--name",
                "trefoil",
                "--robot",
                "wam",
                "--sample-rate",
                "500",
                "--json",
            ],
        ))
        .await,
    );
    let id = up["id"].as_str().unwrap().to_string();
    assert!(id.starts_with("ds_"));
    assert_eq!(up["name"], "trefoil");
    assert_eq!(
        (up["rows"].as_u64(), up["cols"].as_u64()),
        (Some(50), Some(6))
    );
    let roles: Vec<&str> = up["columns"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["role"].as_str().unwrap())
        .collect();
    assert_eq!(
        roles,
        [
            "time",
            "joint_position",
            "joint_velocity",
            "joint_torque",
            "end_effector_position",
            "other"
        ]
    );

    let output = dir.join("out.csv");
    let down = mantra(args(
        &app.url,
        &[
            "dataset",
            "download",
            &id,
            "-o",
            output.to_str().unwrap(),
            "--json",
        ],
    ))
    .await;
    json_of(&down);
    assert_eq!(std::fs::read_to_string(&output).unwrap(), original);

    let listed = json_of(&mantra(args(&app.url, &["dataset", "list", "--json"])).await);
    assert_eq!(listed["datasets"].as_array().unwrap().len(), 1);
    assert_eq!(listed["datasets"][0]["id"], id.as_str());

    let shown = json_of(&mantra(args(&app.url, &["dataset", "show", &id, "--json"])).await);
    assert_eq!(shown["sha256"], up["sha256"]);

    json_of(&mantra(args(&app.url, &["dataset", "delete", &id, "--json"])).await);
    let gone = mantra(args(&app.url, &["dataset", "show", &id])).await;
    assert!(!gone.status.success());
    let stderr = String::from_utf8_lossy(&gone.stderr);
    assert!(stderr.contains("NOT_FOUND"), "{stderr}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn npy_upload_takes_column_names_from_the_command_line() {
    let app = spawn_app().await;
    let path = app.dir().join("a.npy");
    // A 3×2 float64 array in C order, written by hand in the .npy v1.0 format.
    let header = "{'descr': '<f8', 'fortran_order': False, 'shape': (3, 2), }";
    let mut padded = header.to_string();
    while !(10 + padded.len() + 1).is_multiple_of(64) {
        padded.push(' ');
    }
    padded.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(padded.len() as u16).to_le_bytes());
    bytes.extend_from_slice(padded.as_bytes());
    let values = [1.5, -2.0, 3.25, 4.0, 5e-324, 6.0];
    bytes.extend(mantra::codec::encode_f64s(&values));
    std::fs::write(&path, bytes).unwrap();

    let up = json_of(
        &mantra(args(
            &app.url,
            &[
                "dataset",
                "upload",
                path.to_str().unwrap(),
                "--name",
                "np",
                "--columns",
                "q1,q2",
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(
        (up["rows"].as_u64(), up["cols"].as_u64()),
        (Some(3), Some(2))
    );
    let mut client = app.datasets().await;
    let (_, data) = common::download(&mut client, up["id"].as_str().unwrap())
        .await
        .unwrap();
    assert_eq!(data, mantra::codec::encode_f64s(&values));

    let missing = mantra(args(
        &app.url,
        &["dataset", "upload", path.to_str().unwrap(), "--name", "np"],
    ))
    .await;
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("--columns"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bad_csv_value_fails_with_the_line_and_stores_nothing() {
    let app = spawn_app().await;
    let input = app.dir().join("bad.csv");
    let mut text = String::from("t,q1\n");
    for i in 0..100_000 {
        text += &format!("{i},0.5\n");
    }
    text += "oops,1\n";
    std::fs::write(&input, text).unwrap();
    let out = mantra(args(
        &app.url,
        &[
            "dataset",
            "upload",
            input.to_str().unwrap(),
            "--name",
            "bad",
        ],
    ))
    .await;
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("CSV line 100002, column 't': 'oops' is not a number"),
        "{stderr}"
    );
    app.assert_no_chunks_remain().await;
    let listed = json_of(&mantra(args(&app.url, &["dataset", "list", "--json"])).await);
    assert!(listed["datasets"].as_array().unwrap().is_empty());

    let nan = app.dir().join("nan.csv");
    std::fs::write(&nan, "a,b\n1,2\n3,NaN\n").unwrap();
    let out = mantra(args(
        &app.url,
        &["dataset", "upload", nan.to_str().unwrap(), "--name", "nan"],
    ))
    .await;
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("INVALID_ARGUMENT: data: row 1, column 1 ('b') is NaN"),
        "{stderr}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_exits_zero_against_a_serving_server_and_non_zero_without_one() {
    let app = spawn_app().await;
    let ok = json_of(&mantra(args(&app.url, &["health", "--json"])).await);
    assert_eq!(ok["status"], "SERVING");
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let dead = format!("http://{}", listener.local_addr().unwrap());
    drop(listener);
    let out = mantra(args(&dead, &["health"])).await;
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("UNAVAILABLE"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sim_record_uploads_a_wam_trefoil_at_500_hz_and_writes_a_master_subset_to_csv() {
    let app = spawn_app().await;
    let up = json_of(
        &mantra(args(
            &app.url,
            &[
                "sim",
                "record",
                "--arm",
                "wam",
                "--task",
                "trefoil",
                "--duration",
                "2",
                "--upload",
                "--name",
                "wam-trefoil",
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(
        (up["arm"].as_str(), up["task"].as_str()),
        (Some("wam"), Some("trefoil"))
    );
    assert_eq!(
        (up["rows"].as_u64(), up["cols"].as_u64()),
        (Some(1000), Some(32))
    );
    assert_eq!(up["rate_hz"].as_f64(), Some(500.0));
    assert!(up["tracking_rmse_m"].as_f64().unwrap() < 2e-3);
    let id = up["dataset_id"].as_str().unwrap();
    let shown = json_of(&mantra(args(&app.url, &["dataset", "show", id, "--json"])).await);
    assert_eq!(
        (shown["robot"].as_str(), shown["sample_rate_hz"].as_f64()),
        (Some("wam"), Some(500.0))
    );
    assert_eq!(shown["columns"][8]["name"], "dq1");
    assert_eq!(shown["columns"][8]["role"], "joint_velocity");

    let csv = app.dir().join("master.csv");
    let out = json_of(
        &mantra(args(
            &app.url,
            &[
                "sim",
                "record",
                "--arm",
                "master",
                "--task",
                "figure8",
                "--duration",
                "1",
                "--joints",
                "5",
                "--noise",
                "off",
                "-o",
                csv.to_str().unwrap(),
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(
        (out["rows"].as_u64(), out["cols"].as_u64()),
        (Some(480), Some(1 + 4 * 5 + 3))
    );
    assert!(out["dataset_id"].is_null());
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(text.starts_with("t,q1,q2,q3,q4,q5,dq1,"), "{}", &text[..40]);
    assert_eq!(text.lines().count(), 1 + 480);

    let bad = mantra(args(
        &app.url,
        &[
            "sim",
            "record",
            "--arm",
            "wam",
            "--task",
            "trefoil",
            "--duration",
            "1",
            "--joints",
            "9",
            "-o",
            "x.csv",
        ],
    ))
    .await;
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--joints"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn align_commands_fit_sweep_transform_show_list_export_and_delete() {
    use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
    let app = spawn_app().await;
    let dir = app.dir();
    let spec = LatentLinearSpec {
        rows: 400,
        source_cols: 5,
        target_cols: 4,
        latent_dim: 3,
        noise_sd: 0.001,
        offset: 1.0,
        seed: 21,
    };
    let (s, t) = LatentLinear::new(spec).generate();
    let ids = upload_pair_csv(
        &app,
        &s,
        &["q1", "q2", "q3", "q4", "q5"],
        &t,
        &["q1", "q2", "q3", "q4"],
    )
    .await;

    let fit = json_of(
        &mantra(args(
            &app.url,
            &[
                "align",
                "fit",
                "--source",
                &ids[0],
                "--target",
                &ids[1],
                "--method",
                "direct",
                "--latent-dim",
                "3",
                "--source-columns",
                "joint_position",
                "--json",
            ],
        ))
        .await,
    );
    let id = fit["id"].as_str().unwrap().to_string();
    assert!(id.starts_with("al_"));
    assert_eq!(fit["method"], "direct");
    assert_eq!(fit["latent_dim"], 3);
    assert!(fit["train_mse"].as_f64().unwrap() < 1e-4);
    assert!(fit["explained_variance"]["source"].as_f64().unwrap() > 0.999);
    assert!(fit["explained_variance"]["target"].as_f64().is_some());
    assert!(fit["signs"].as_array().unwrap().is_empty());

    let sweep = json_of(
        &mantra(args(
            &app.url,
            &[
                "align",
                "sweep",
                "--source",
                &ids[0],
                "--target",
                &ids[1],
                "--max-dim",
                "4",
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(sweep["suggested_latent_dim"], 3);
    assert_eq!(sweep["points"].as_array().unwrap().len(), 4);
    assert!(sweep["points"][0]["mse"].as_f64().is_some());

    let csv = dir.join("out.csv");
    let tr = json_of(
        &mantra(args(
            &app.url,
            &[
                "align",
                "transform",
                &id,
                "--dataset",
                &ids[0],
                "-o",
                csv.to_str().unwrap(),
                "--store-as",
                "master-as-wam",
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(
        (tr["rows"].as_u64(), tr["cols"].as_u64()),
        (Some(400), Some(4))
    );
    assert!(tr["dataset_id"].as_str().unwrap().starts_with("ds_"));
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().next(), Some("q1,q2,q3,q4"));
    assert_eq!(text.lines().count(), 401);

    let rough = json_of(
        &mantra(args(
            &app.url,
            &[
                "align",
                "fit",
                "--source",
                &ids[0],
                "--target",
                &ids[1],
                "--method",
                "rough",
                "--latent-dim",
                "2",
                "--sign-policy",
                "pairs",
                "--pairs",
                "0:0,1:1,2:2,3:3,4:4",
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(rough["signs"].as_array().unwrap().len(), 2);
    assert_eq!(rough["sign_policy"], "pairs");
    assert!(rough["sign_search"].is_null());

    // No policy and no pairs: the search, with its report in both outputs.
    let fit_args = |json: bool| {
        let mut a = vec![
            "align",
            "fit",
            "--source",
            &ids[0],
            "--target",
            &ids[1],
            "--method",
            "rough",
            "--latent-dim",
            "2",
            "--search-rows",
            "100",
            "--search-seed",
            "3",
        ];
        if json {
            a.push("--json");
        }
        args(&app.url, &a)
    };
    let searched = json_of(&mantra(fit_args(true)).await);
    assert_eq!(searched["sign_policy"], "search");
    let report = &searched["sign_search"];
    assert_eq!(report["criterion"], "energy-distance");
    assert_eq!(report["search"], "exhaustive");
    assert_eq!(report["patterns_evaluated"], 4);
    assert_eq!(
        (report["source_rows"].as_u64(), report["seed"].as_u64()),
        (Some(100), Some(3))
    );
    assert!(report["margin"].as_f64().unwrap() >= 0.0);
    let human = mantra(fit_args(false)).await;
    let text = String::from_utf8(human.stdout).unwrap();
    assert!(text.contains("(search)"), "{text}");
    assert!(text.contains("search:     exhaustive energy-distance, 4 patterns on 100 source and 100 target rows (seed 3)"), "{text}");
    assert!(text.contains("runner-up:  "), "{text}");

    let show = json_of(&mantra(args(&app.url, &["align", "show", &id, "--json"])).await);
    assert_eq!(show["id"], id.as_str());
    let list = json_of(&mantra(args(&app.url, &["align", "list", "--json"])).await);
    assert_eq!(list["alignments"].as_array().unwrap().len(), 4);
    let file = dir.join("model.pb");
    let export = json_of(
        &mantra(args(
            &app.url,
            &[
                "align",
                "export",
                &id,
                "-o",
                file.to_str().unwrap(),
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(
        export["bytes"].as_u64(),
        Some(std::fs::metadata(&file).unwrap().len())
    );
    let del = json_of(&mantra(args(&app.url, &["align", "delete", &id, "--json"])).await);
    assert_eq!(del["deleted"], true);
    let gone = mantra(args(&app.url, &["align", "show", &id, "--json"])).await;
    assert!(!gone.status.success());
    assert!(String::from_utf8_lossy(&gone.stderr).contains("NOT_FOUND"));

    let bad = mantra(args(
        &app.url,
        &[
            "align",
            "fit",
            "--source",
            &ids[0],
            "--target",
            &ids[1],
            "--method",
            "direct",
            "--latent-dim",
            "5",
            "--json",
        ],
    ))
    .await;
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("INVALID_ARGUMENT"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dataset_resample_by_rate_prints_the_new_data_set() {
    let app = spawn_app().await;
    let path = app.dir().join("m.csv");
    let rows: Vec<Vec<f64>> = (0..48)
        .map(|i| vec![i as f64 / 480.0, (i as f64).sin()])
        .collect();
    write_csv(&path, &["t", "q1"], &rows);
    let up = json_of(
        &mantra(args(
            &app.url,
            &[
                "dataset",
                "upload",
                path.to_str().unwrap(),
                "--name",
                "m",
                "--json",
            ],
        ))
        .await,
    );
    let id = up["id"].as_str().unwrap();
    let out = json_of(
        &mantra(args(
            &app.url,
            &[
                "dataset", "resample", id, "--rate", "500", "--name", "m500", "--json",
            ],
        ))
        .await,
    );
    assert_eq!(out["name"], "m500");
    assert_eq!(out["sample_rate_hz"], 500.0);
    assert!(out["id"].as_str().unwrap() != id);
    // 48 samples end at 47/480 s; the 500 Hz grid's last time is 48/500 s, so the last sample
    // (47/480 > 48/500) is lost, and the reply says so.
    assert_eq!(out["rows"], 49);
    assert_eq!(out["lost"], serde_json::json!({ "before": 0, "after": 1 }));
    assert_eq!(out["clipped"], 0);
    let text = mantra(args(
        &app.url,
        &["dataset", "resample", id, "--rate", "500"],
    ))
    .await;
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(
        text.contains("0 input row(s) before the grid's first time and 1 after"),
        "{text}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dataset_resample_common_prints_both_data_sets_the_grid_and_the_losses_and_transform_writes_t()
 {
    let app = spawn_app().await;
    let mut ids = Vec::new();
    // A 480 Hz master from 0.01 s and a 500 Hz WAM from 0 s, one second each.
    for (file, rate, t0, names) in [
        ("m.csv", 480.0, 0.01, vec!["t", "q1", "q2"]),
        ("w.csv", 500.0, 0.0, vec!["t", "q1", "q2", "q3"]),
    ] {
        let rows: Vec<Vec<f64>> = (0..480)
            .map(|i| {
                let t = t0 + i as f64 / rate;
                let mut row = vec![t];
                row.extend((1..names.len()).map(|c| (t * c as f64).powi(3) - t));
                row
            })
            .collect();
        let path = app.dir().join(file);
        write_csv(&path, &names, &rows);
        let up = json_of(
            &mantra(args(
                &app.url,
                &[
                    "dataset",
                    "upload",
                    path.to_str().unwrap(),
                    "--name",
                    file,
                    "--sample-rate",
                    &rate.to_string(),
                    "--json",
                ],
            ))
            .await,
        );
        ids.push(up["id"].as_str().unwrap().to_string());
    }
    let out = json_of(
        &mantra(args(
            &app.url,
            &[
                "dataset",
                "resample-common",
                &ids[0],
                &ids[1],
                "--rate-of",
                "second",
                "--names",
                "m-common,w-common",
                "--json",
            ],
        ))
        .await,
    );
    let keys: Vec<&str> = out
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    let mut want = [
        "end_s",
        "first",
        "first_lost",
        "rate_hz",
        "rows",
        "second",
        "second_lost",
        "start_s",
    ];
    want.sort();
    let mut keys = keys;
    keys.sort();
    assert_eq!(keys, want);
    assert_eq!(out["rate_hz"], 500.0);
    assert_eq!(out["start_s"], 0.01);
    assert_eq!(out["end_s"], 479.0 / 500.0);
    assert_eq!(out["first"]["name"], "m-common");
    assert_eq!(out["second"]["name"], "w-common");
    assert_eq!(out["first"]["rows"], out["rows"]);
    assert_eq!(out["second"]["rows"], out["rows"]);
    // The WAM's samples before 0.01 s: j / 500 < 0.01, j = 0..=4.
    assert_eq!(out["second_lost"]["before"], 5);
    assert_eq!(out["first_lost"]["before"], 0);
    assert!(out["first_lost"]["after"].as_u64().unwrap() > 0);

    let bad = mantra(args(
        &app.url,
        &["dataset", "resample-common", &ids[0], &ids[1]],
    ))
    .await;
    assert!(!bad.status.success(), "--rate or --rate-of is required");

    // A direct fit on the two outputs, and its transform writes the time column too.
    let (first, second) = (
        out["first"]["id"].as_str().unwrap(),
        out["second"]["id"].as_str().unwrap(),
    );
    let fit = json_of(
        &mantra(args(
            &app.url,
            &[
                "align",
                "fit",
                "--source",
                first,
                "--target",
                second,
                "--method",
                "direct",
                "--latent-dim",
                "1",
                "--json",
            ],
        ))
        .await,
    );
    let csv = app.dir().join("tr.csv");
    let tr = json_of(
        &mantra(args(
            &app.url,
            &[
                "align",
                "transform",
                fit["id"].as_str().unwrap(),
                "--dataset",
                first,
                "-o",
                csv.to_str().unwrap(),
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(tr["cols"], 4);
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("t,q1,q2,q3"));
    let first_t: f64 = lines
        .next()
        .unwrap()
        .split(',')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(first_t, 0.01);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn model_commands_train_predict_show_list_export_and_delete() {
    let app = spawn_app().await;
    let dir = app.dir();
    // A 2-joint planar arm: x = cos q1 + cos(q1 + q2), y = sin q1 + sin(q1 + q2), z = 0.1 q2.
    let rows: Vec<Vec<f64>> = (0..120)
        .map(|i| {
            let (q1, q2) = ((i as f64 * 0.37).sin(), (i as f64 * 0.23).cos());
            vec![
                q1,
                q2,
                q1.cos() + (q1 + q2).cos(),
                q1.sin() + (q1 + q2).sin(),
                0.1 * q2,
            ]
        })
        .collect();
    let train_csv = dir.join("fk.csv");
    write_csv(&train_csv, &["q1", "q2", "x", "y", "z"], &rows);
    let up = json_of(
        &mantra(args(
            &app.url,
            &[
                "dataset",
                "upload",
                train_csv.to_str().unwrap(),
                "--name",
                "fk",
                "--json",
            ],
        ))
        .await,
    );
    let dataset = up["id"].as_str().unwrap().to_string();
    let hyper = dir.join("hyper.json");
    std::fs::write(
        &hyper,
        r#"{"length_scales": [0.8, 0.9], "signal_variance": 1.5, "noise_variance": 1e-4}"#,
    )
    .unwrap();

    let exact = json_of(
        &mantra(args(
            &app.url,
            &[
                "model",
                "train",
                "--dataset",
                &dataset,
                "--inputs",
                "q",
                "--outputs",
                "x,y,z",
                "--kind",
                "exact",
                "--hyper",
                hyper.to_str().unwrap(),
                "--json",
            ],
        ))
        .await,
    );
    for key in [
        "id",
        "kind",
        "basis_vectors",
        "hyperparameters",
        "train_nmse",
    ] {
        assert!(exact.get(key).is_some(), "train prints {key}: {exact}");
    }
    assert_eq!(exact["kind"], "exact");
    assert_eq!(exact["basis_vectors"], 120);
    assert_eq!(exact["hyperparameters"]["length_scales"][1], 0.9);
    assert_eq!(exact["hyperparameters"]["signal_variance"], 1.5);
    assert!(exact["train_nmse"].as_f64().unwrap() < 1e-3, "{exact}");
    let id = exact["id"].as_str().unwrap().to_string();

    // Predict reads the model's input columns by name from any CSV (here the training file).
    let out = dir.join("pred.csv");
    let pred = json_of(
        &mantra(args(
            &app.url,
            &[
                "model",
                "predict",
                &id,
                "--input",
                train_csv.to_str().unwrap(),
                "--jacobian",
                "-o",
                out.to_str().unwrap(),
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(pred["rows"], 120);
    let text = std::fs::read_to_string(&out).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "mean_x,mean_y,mean_z,var_x,var_y,var_z,dx_dq1,dx_dq2,dy_dq1,dy_dq2,dz_dq1,dz_dq2"
    );
    let first: Vec<f64> = lines
        .next()
        .unwrap()
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    // Row 0 is q = (0, 1): the mean is close to the arm's position there, and so is the
    // Jacobian (dx/dq1 = −sin q1 − sin(q1 + q2), dz/dq2 = 0.1).
    let (q1, q2) = (0.0f64, 1.0f64);
    assert!(
        (first[0] - (q1.cos() + (q1 + q2).cos())).abs() < 1e-2,
        "{first:?}"
    );
    assert!(
        (first[6] - (-q1.sin() - (q1 + q2).sin())).abs() < 0.1,
        "{first:?}"
    );
    assert!((first[11] - 0.1).abs() < 0.05, "{first:?}");
    assert!(first[3..6].iter().all(|v| *v >= 0.0));

    let sparse = json_of(
        &mantra(args(
            &app.url,
            &[
                "model",
                "train",
                "--dataset",
                &dataset,
                "--kind",
                "sogp",
                "--capacity",
                "30",
                "--hyper",
                hyper.to_str().unwrap(),
                "--name",
                "budget",
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(sparse["basis_vectors"], 30);
    assert_eq!(sparse["capacity"], 30);

    let show = json_of(&mantra(args(&app.url, &["model", "show", &id, "--json"])).await);
    assert_eq!(show["id"], exact["id"]);
    assert_eq!(show["inputs"], serde_json::json!(["q1", "q2"]));
    let list = json_of(&mantra(args(&app.url, &["model", "list", "--json"])).await);
    assert_eq!(list["models"].as_array().unwrap().len(), 2);

    // Two data sets, the second with a given noise: printed per data set.
    let second = json_of(
        &mantra(args(
            &app.url,
            &[
                "dataset",
                "upload",
                train_csv.to_str().unwrap(),
                "--name",
                "fk-again",
                "--json",
            ],
        ))
        .await,
    )["id"]
        .as_str()
        .unwrap()
        .to_string();
    let two = |extra: &[&str]| {
        let mut a: Vec<String> = [
            "model",
            "train",
            "--dataset",
            &dataset,
            "--dataset",
            &second,
            "--kind",
            "exact",
            "--hyper",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        a.push(hyper.to_str().unwrap().to_string());
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let given = json_of(
        &mantra(args(
            &app.url,
            &two(&["--dataset-noise", "0.5", "--json"])
                .iter()
                .map(String::as_str)
                .collect::<Vec<_>>(),
        ))
        .await,
    );
    assert_eq!(given["training"][0]["noise_mode"], "given");
    assert_eq!(given["training"][0]["noise_variance"], 1e-4);
    assert_eq!(given["training"][1]["noise_mode"], "given");
    assert_eq!(given["training"][1]["noise_variance"], 0.5);
    assert_eq!(given["training"][1]["rows_kept"], 120);
    let human = mantra(args(
        &app.url,
        &two(&["--dataset-noise", "shared"])
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    ))
    .await;
    let text = String::from_utf8_lossy(&human.stdout);
    assert!(
        text.contains(&format!(
            "data set:      {second} (other) 120 rows kept, noise 1.0000e-4 (shared)"
        )),
        "{text}"
    );
    let bad = mantra(args(
        &app.url,
        &two(&["--dataset-noise", "banana"])
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    ))
    .await;
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("--dataset-noise: 'banana' is not fit"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );

    let exported = dir.join("model.pb");
    let export = json_of(
        &mantra(args(
            &app.url,
            &[
                "model",
                "export",
                &id,
                "-o",
                exported.to_str().unwrap(),
                "--json",
            ],
        ))
        .await,
    );
    let bytes = std::fs::read(&exported).unwrap();
    assert_eq!(export["bytes"], bytes.len());
    use prost::Message;
    let fitted = mantra::proto::FittedModel::decode(&bytes[..]).unwrap();
    assert_eq!(fitted.info.unwrap().id, id);

    // A capacity of 0 is refused with the field named, and the exit code says so.
    let bad = mantra(args(
        &app.url,
        &["model", "train", "--dataset", &dataset, "--capacity", "0"],
    ))
    .await;
    assert!(!bad.status.success());
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(stderr.contains("INVALID_ARGUMENT: capacity: "), "{stderr}");

    json_of(&mantra(args(&app.url, &["model", "delete", &id, "--json"])).await);
    let gone = mantra(args(&app.url, &["model", "show", &id])).await;
    assert!(!gone.status.success());
    assert!(String::from_utf8_lossy(&gone.stderr).contains("NOT_FOUND"));
}

#[tokio::test]
async fn align_fit_bounded_prints_the_solver_report_and_the_constraints_as_json() {
    use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
    let app = spawn_app().await;
    let spec = LatentLinearSpec {
        rows: 600,
        source_cols: 4,
        target_cols: 3,
        latent_dim: 3,
        noise_sd: 0.1,
        offset: 1.0,
        seed: 22,
    };
    let (s, t) = LatentLinear::new(spec).generate();
    let ids = upload_pair_csv(&app, &s, &["q1", "q2", "q3", "q4"], &t, &["q1", "q2", "q3"]).await;
    // The middle 60% of q2's range: active.
    let q2: Vec<f64> = t.chunks(3).map(|r| r[1]).collect();
    let (lo, hi) = q2
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
    let bound = format!("q2={}:{}", lo + 0.2 * (hi - lo), hi - 0.2 * (hi - lo));
    let fit = |extra: Vec<String>| {
        let mut a = vec![
            "align",
            "fit",
            "--source",
            &ids[0],
            "--target",
            &ids[1],
            "--latent-dim",
            "3",
            "--json",
        ]
        .into_iter()
        .map(String::from)
        .collect::<Vec<_>>();
        a.extend(extra);
        a.extend(["--server".to_string(), app.url.clone()]);
        mantra(a)
    };
    let out = json_of(
        &fit([
            "--method",
            "bounded",
            "--bound",
            &bound,
            "--bounds-from-target",
            "0.1",
        ]
        .map(String::from)
        .to_vec())
        .await,
    );
    assert_eq!(out["method"], "bounded");
    let solver = &out["solver"];
    assert_eq!(solver["status"], "solved");
    for key in ["iterations", "objective", "max_violation", "solve_ms"] {
        assert!(solver[key].is_number(), "solver.{key} in {solver}");
    }
    assert!(solver["max_violation"].as_f64().unwrap() <= 1e-7);
    let bounds = out["constraints"]["bounds"].as_array().unwrap();
    assert_eq!(bounds.len(), 3);
    assert_eq!(bounds[1]["origin"], "user");

    let sparse = json_of(
        &fit(["--method", "sparse", "--l1", "0.5"]
            .map(String::from)
            .to_vec())
        .await,
    );
    assert!(sparse["solver"]["zeros"].as_u64().is_some());

    let bad = fit(["--method", "bounded", "--bound", "q2=one:2"]
        .map(String::from)
        .to_vec())
    .await;
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--bound: expected NAME=LO:HI"));
    let infeasible = fit([
        "--method",
        "bounded",
        "--bound",
        &format!("q2={}:{}", hi + 1.0, hi + 2.0),
    ]
    .map(String::from)
    .to_vec())
    .await;
    assert!(!infeasible.status.success());
    let err = String::from_utf8_lossy(&infeasible.stderr);
    assert!(
        err.contains("FAILED_PRECONDITION") && err.contains("'q2'"),
        "{err}"
    );
}
