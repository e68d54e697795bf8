//! `mantra sim track`: the binary follows joint trajectories from a CSV file or a stored data
//! set, against a real server.

mod common;

use common::{cli_args, json_of, mantra, read_csv, spawn_app, write_csv};

/// The bound on replaying a recorded trefoil (m).
const REPLAY_BOUND: f64 = 1e-3;

/// Largest distance between the x, y, z of two recordings, row by row.
fn max_hand_deviation(a: &std::path::Path, b: &std::path::Path) -> f64 {
    let ((ha, ra), (hb, rb)) = (read_csv(a), read_csv(b));
    assert_eq!(ra.len(), rb.len(), "same rows");
    let (xa, xb) = (
        ha.iter().position(|c| c == "x").unwrap(),
        hb.iter().position(|c| c == "x").unwrap(),
    );
    ra.iter()
        .zip(&rb)
        .map(|(p, q)| {
            assert_eq!(p[0], q[0], "same times");
            (0..3)
                .map(|i| (p[xa + i] - q[xb + i]).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .fold(0.0, f64::max)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recorded_trefoil_tracked_from_a_file_or_a_data_set_reproduces_the_hand_path_within_1_mm()
{
    let app = spawn_app().await;
    let dir = app.dir();
    let recorded = dir.join("trefoil.csv");
    let rec = json_of(
        &mantra(cli_args(
            &app.url,
            &[
                "sim",
                "record",
                "--arm",
                "wam",
                "--task",
                "trefoil",
                "--duration",
                "9",
                "--noise",
                "off",
                "-o",
                recorded.to_str().unwrap(),
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(rec["controller"], "analytic");

    let tracked = dir.join("tracked.csv");
    let out = json_of(
        &mantra(cli_args(
            &app.url,
            &[
                "sim",
                "track",
                "--arm",
                "wam",
                "--trajectory",
                recorded.to_str().unwrap(),
                "--noise",
                "off",
                "-o",
                tracked.to_str().unwrap(),
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(out["rows"], rec["rows"]);
    assert_eq!(out["cols"], 32);
    assert_eq!(out["clamped"], 0);
    assert_eq!(out["trajectory_rows"], 4500);
    let joint_rmse = out["joint_rmse_rad"].as_f64().unwrap();
    assert!(joint_rmse.is_finite() && joint_rmse < 1e-3, "{out}");
    let worst = max_hand_deviation(&recorded, &tracked);
    println!(
        "sim track replayed the trefoil: max hand deviation {:.4} mm, joint RMSE {joint_rmse:.3e} rad",
        worst * 1e3
    );
    assert!(worst < REPLAY_BOUND, "max deviation {worst} m");

    // the same rows from a stored data set give the same recording, uploaded this time
    let up = json_of(
        &mantra(cli_args(
            &app.url,
            &[
                "dataset",
                "upload",
                recorded.to_str().unwrap(),
                "--name",
                "trefoil",
                "--json",
            ],
        ))
        .await,
    );
    let id = up["id"].as_str().unwrap();
    let again = dir.join("again.csv");
    let from_set = json_of(
        &mantra(cli_args(
            &app.url,
            &[
                "sim",
                "track",
                "--arm",
                "wam",
                "--dataset",
                id,
                "--noise",
                "off",
                "-o",
                again.to_str().unwrap(),
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(from_set["rows"], out["rows"]);
    assert_eq!(
        std::fs::read_to_string(&again).unwrap(),
        std::fs::read_to_string(&tracked).unwrap()
    );
    let uploaded = json_of(
        &mantra(cli_args(
            &app.url,
            &[
                "sim",
                "track",
                "--arm",
                "wam",
                "--dataset",
                id,
                "--duration",
                "2",
                "--upload",
                "--name",
                "replayed",
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(uploaded["rows"], 1000);
    assert!(uploaded["dataset_id"].as_str().unwrap().starts_with("ds_"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_trajectory_beyond_the_joint_limits_is_clamped_counted_and_warned_about() {
    let app = spawn_app().await;
    let path = app.dir().join("far.csv");
    // WAM joint 1 is limited to ±2.6 rad: q1 = 2 + 0.5 s passes it at s = 1.2 s. The file's
    // times start at 10 s; the recording starts at 0 at the first row.
    let rows: Vec<Vec<f64>> = (0..200)
        .map(|i| {
            let t = 10.0 + 0.01 * i as f64;
            let s = 0.01 * i as f64;
            vec![t, 2.0 + 0.5 * s, 0.2 + 0.1 * s, 7.0]
        })
        .collect();
    write_csv(&path, &["t", "q1", "q2", "other"], &rows);
    let beyond = rows.iter().filter(|r| r[1] > 2.6).count();
    assert!(beyond > 0);
    let out = mantra(cli_args(
        &app.url,
        &[
            "sim",
            "track",
            "--arm",
            "wam",
            "--joints",
            "2",
            "--trajectory",
            path.to_str().unwrap(),
            "-o",
            app.dir().join("o.csv").to_str().unwrap(),
            "--json",
        ],
    ))
    .await;
    let v = json_of(&out);
    assert_eq!(v["clamped"].as_u64(), Some(beyond as u64));
    assert_eq!(v["clamped_per_joint"], serde_json::json!([beyond, 0]));
    assert_eq!(v["time_offset_s"], 10.0);
    // a 1.99 s span at 500 Hz: t = 0, 0.002, …, 1.99
    assert_eq!(v["rows"], 996, "{v}");
    // the reference stops dead at the limit (0.5 rad/s to rest), so the plant overshoots it a
    // little before the PD brings it back (measured 4.8 mrad)
    let overshoot = v["max_limit_violation_rad"].as_f64().unwrap();
    assert!(overshoot < 0.01, "{v}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("warning") && stderr.contains("clamped"),
        "{stderr}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_trajectory_without_a_joint_column_is_refused_naming_it() {
    let app = spawn_app().await;
    let path = app.dir().join("no_q3.csv");
    let rows: Vec<Vec<f64>> = (0..10)
        .map(|i| vec![0.01 * i as f64, 0.0, 0.1, 0.2])
        .collect();
    write_csv(&path, &["t", "q1", "q2", "q4"], &rows);
    let out = mantra(cli_args(
        &app.url,
        &[
            "sim",
            "track",
            "--arm",
            "wam",
            "--joints",
            "4",
            "--trajectory",
            path.to_str().unwrap(),
            "-o",
            app.dir().join("o.csv").to_str().unwrap(),
        ],
    ))
    .await;
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("no column 'q3'"), "{stderr}");

    // and too few rows, or time going backwards, name the problem too
    let short = app.dir().join("short.csv");
    write_csv(&short, &["t", "q1"], &[vec![0.0, 0.1], vec![0.1, 0.2]]);
    let out = mantra(cli_args(
        &app.url,
        &[
            "sim",
            "track",
            "--arm",
            "wam",
            "--joints",
            "1",
            "--trajectory",
            short.to_str().unwrap(),
            "-o",
            "x.csv",
        ],
    ))
    .await;
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("at least 4 rows"), "{stderr}");
}

/// Records a WAM-4 figure eight (7 s) to `path` with measurement noise on or off.
async fn record_eight(url: &str, path: &std::path::Path, noise: &str) {
    let out = mantra(cli_args(
        url,
        &[
            "sim",
            "record",
            "--arm",
            "wam",
            "--joints",
            "4",
            "--task",
            "figure8",
            "--duration",
            "7",
            "--noise",
            noise,
            "-o",
            path.to_str().unwrap(),
            "--json",
        ],
    ))
    .await;
    json_of(&out);
}

/// Follows `trajectory` with `--smoothing smoothing`, noise off, into `out`.
async fn track_eight(
    url: &str,
    trajectory: &std::path::Path,
    smoothing: &str,
    out: &std::path::Path,
) -> serde_json::Value {
    json_of(
        &mantra(cli_args(
            url,
            &[
                "sim",
                "track",
                "--arm",
                "wam",
                "--joints",
                "4",
                "--trajectory",
                trajectory.to_str().unwrap(),
                "--smoothing",
                smoothing,
                "--noise",
                "off",
                "-o",
                out.to_str().unwrap(),
                "--json",
            ],
        ))
        .await,
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_noisy_recording_is_smoothed_by_default_and_followed_without_saturating() {
    let app = spawn_app().await;
    let dir = app.dir();
    let (noisy, clean) = (dir.join("noisy.csv"), dir.join("clean.csv"));
    record_eight(&app.url, &noisy, "on").await;
    record_eight(&app.url, &clean, "off").await;
    // the reference: the noise-free recording through the interpolating spline
    let reference = dir.join("reference.csv");
    let r = track_eight(&app.url, &clean, "none", &reference).await;
    assert_eq!(r["smoothing"]["method"], "none");
    assert_eq!(r["smoothing"]["joints"], serde_json::Value::Null);

    let smoothed = dir.join("smoothed.csv");
    let s = track_eight(&app.url, &noisy, "gcv", &smoothed).await;
    let joints = s["smoothing"]["joints"].as_array().unwrap();
    assert_eq!(joints.len(), 4);
    for j in joints {
        let std = j["residual_std"].as_f64().unwrap();
        assert!((std / 1e-4 - 1.0).abs() < 0.2, "{j}");
        assert!(j["lambda"].as_f64().unwrap() > 0.0 && j["dof"].as_f64().unwrap() > 2.0);
    }
    let share = s["saturated_share"].as_f64().unwrap();
    assert_eq!(s["followed_steps"], s["rows"]);
    let deviation = max_hand_deviation(&reference, &smoothed);

    let raw = track_eight(&app.url, &noisy, "none", &dir.join("raw.csv")).await;
    let raw_share = raw["saturated_share"].as_f64().unwrap();
    println!(
        "noisy WAM-4 eight: smoothed {:.2} % of ticks saturated, max hand deviation from the \
         noise-free following {:.3} mm; interpolated {:.1} % saturated",
        100.0 * share,
        deviation * 1e3,
        100.0 * raw_share
    );
    assert!(share < 0.01, "{s}");
    assert!(deviation < 0.01, "{deviation} m");
    assert!(raw_share > 0.5, "{raw}");

    // the default is gcv
    let default = json_of(
        &mantra(cli_args(
            &app.url,
            &[
                "sim",
                "track",
                "--arm",
                "wam",
                "--joints",
                "4",
                "--trajectory",
                noisy.to_str().unwrap(),
                "--noise",
                "off",
                "--duration",
                "0.5",
                "-o",
                dir.join("short.csv").to_str().unwrap(),
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(default["smoothing"]["method"], "gcv");
    assert_eq!(default["smoothing"]["joints"], s["smoothing"]["joints"]);
}
