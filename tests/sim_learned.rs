//! `mantra sim record --controller model`: task-space control with a served GP over one Learn
//! stream, against a real server, with and without online learning.

mod common;

use common::{cli_args, json_of, mantra, spawn_app};
use serde_json::Value;

/// Tracking bound (m) for the figure eight with a GP trained on 20 s of noise-free random
/// motion. Measured: 0.57 mm with learning off, 0.22 mm with learning on (analytic 0.004 mm);
/// the test prints them.
const LEARNED_TRACKING_BOUND: f64 = 2e-3;

fn figure8_with_model(url: &str, model: &str, learn: &str, out: &str) -> Vec<String> {
    cli_args(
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
            "off",
            "--controller",
            "model",
            "--model",
            model,
            "--learn",
            learn,
            "-o",
            out,
            "--json",
        ],
    )
}

fn check_stats(v: &Value) -> (u64, u64) {
    let learn = &v["learn"];
    for key in ["p50_us", "p99_us", "max_us"] {
        let x = learn[key].as_f64().unwrap_or(f64::NAN);
        assert!(x.is_finite() && x > 0.0, "{key}: {v}");
    }
    assert!(learn["p50_us"].as_f64() <= learn["p99_us"].as_f64());
    assert_eq!(learn["ticks"], v["rows"], "one round trip per tick: {v}");
    (
        learn["initial_version"].as_u64().unwrap(),
        learn["final_version"].as_u64().unwrap(),
    )
}

async fn version_of(url: &str, id: &str) -> u64 {
    json_of(&mantra(cli_args(url, &["model", "show", id, "--json"])).await)["version"]
        .as_u64()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_served_gp_drives_the_figure_eight_learning_every_tick_or_not() {
    let app = spawn_app().await;
    let dir = app.dir();
    let burn_in = json_of(
        &mantra(cli_args(
            &app.url,
            &[
                "sim",
                "record",
                "--arm",
                "wam",
                "--joints",
                "4",
                "--task",
                "random",
                "--duration",
                "20",
                "--noise",
                "off",
                "--upload",
                "--name",
                "burn-in",
                "--json",
            ],
        ))
        .await,
    );
    let dataset = burn_in["dataset_id"].as_str().unwrap().to_string();
    let trained = json_of(
        &mantra(cli_args(
            &app.url,
            &[
                "model",
                "train",
                "--dataset",
                &dataset,
                "--hyper-rows",
                "300",
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(
        trained["inputs"],
        serde_json::json!(["q1", "q2", "q3", "q4"])
    );
    let model = trained["id"].as_str().unwrap().to_string();
    println!(
        "GP trained on 20 s of random motion: {} basis vectors, train nMSE {:.3e}",
        trained["basis_vectors"],
        trained["train_nmse"].as_f64().unwrap()
    );

    // learning off: the model is only asked, never taught
    let off_csv = dir.join("off.csv");
    let off = json_of(
        &mantra(figure8_with_model(
            &app.url,
            &model,
            "off",
            off_csv.to_str().unwrap(),
        ))
        .await,
    );
    assert_eq!(off["controller"], "model");
    assert_eq!(off["rows"], 3500);
    let (v0, v1) = check_stats(&off);
    assert_eq!((v0, v1), (0, 0));
    assert_eq!(version_of(&app.url, &model).await, 0);
    let rmse_off = off["tracking_rmse_m"].as_f64().unwrap();

    // learning on: every tick's sample is learned, the version grows by the rows
    let on_csv = dir.join("on.csv");
    let on = json_of(
        &mantra(figure8_with_model(
            &app.url,
            &model,
            "on",
            on_csv.to_str().unwrap(),
        ))
        .await,
    );
    let (v0, v1) = check_stats(&on);
    assert_eq!(v0, 0);
    assert_eq!(v1 - v0, 3500, "{on}");
    assert_eq!(on["learn"]["learned"], 3500);
    assert_eq!(version_of(&app.url, &model).await, 3500);
    let rmse_on = on["tracking_rmse_m"].as_f64().unwrap();

    // a joint task does not ask the model, but learning on still teaches it every sample,
    // one message per tick
    let random = json_of(
        &mantra(cli_args(
            &app.url,
            &[
                "sim",
                "record",
                "--arm",
                "wam",
                "--joints",
                "4",
                "--task",
                "random",
                "--duration",
                "1",
                "--seed",
                "5",
                "--controller",
                "model",
                "--model",
                &model,
                "--learn",
                "on",
                "-o",
                dir.join("random.csv").to_str().unwrap(),
                "--json",
            ],
        ))
        .await,
    );
    assert_eq!(check_stats(&random), (3500, 4000));
    assert_eq!(version_of(&app.url, &model).await, 4000);

    // the analytic controller, for scale
    let analytic = json_of(
        &mantra(cli_args(
            &app.url,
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
                "off",
                "-o",
                dir.join("analytic.csv").to_str().unwrap(),
                "--json",
            ],
        ))
        .await,
    );
    println!(
        "figure eight tracking RMSE: analytic {:.4} mm, GP {:.4} mm (learning off), {:.4} mm \
         (learning on); round trips p50 {:.0} µs, p99 {:.0} µs (on)",
        analytic["tracking_rmse_m"].as_f64().unwrap() * 1e3,
        rmse_off * 1e3,
        rmse_on * 1e3,
        on["learn"]["p50_us"].as_f64().unwrap(),
        on["learn"]["p99_us"].as_f64().unwrap(),
    );
    assert!(rmse_off < LEARNED_TRACKING_BOUND, "{off}");
    assert!(rmse_on < LEARNED_TRACKING_BOUND, "{on}");
    // everything here is seeded and noise-free: learning the path's own samples helps
    assert!(
        rmse_on < rmse_off,
        "learning on {rmse_on} vs off {rmse_off}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_with_the_wrong_inputs_is_refused_naming_the_columns() {
    let app = spawn_app().await;
    let dir = app.dir();
    let burn_in = json_of(
        &mantra(cli_args(
            &app.url,
            &[
                "sim",
                "record",
                "--arm",
                "wam",
                "--joints",
                "4",
                "--task",
                "random",
                "--duration",
                "1",
                "--noise",
                "off",
                "--upload",
                "--name",
                "short",
                "--json",
            ],
        ))
        .await,
    );
    let hyper = dir.join("hyper.json");
    std::fs::write(
        &hyper,
        r#"{"length_scales": [2.0, 2.0, 2.0], "signal_variance": 1.0, "noise_variance": 1e-4}"#,
    )
    .unwrap();
    let trained = json_of(
        &mantra(cli_args(
            &app.url,
            &[
                "model",
                "train",
                "--dataset",
                burn_in["dataset_id"].as_str().unwrap(),
                "--inputs",
                "q1,q2,q3",
                "--hyper",
                hyper.to_str().unwrap(),
                "--json",
            ],
        ))
        .await,
    );
    let model = trained["id"].as_str().unwrap();
    let out = mantra(figure8_with_model(
        &app.url,
        model,
        "on",
        dir.join("x.csv").to_str().unwrap(),
    ))
    .await;
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("q1,q2,q3 -> x,y,z") && stderr.contains("q1,q2,q3,q4"),
        "{stderr}"
    );
    assert!(!dir.join("x.csv").exists());
    // nothing was learned
    assert_eq!(version_of(&app.url, model).await, 0);

    // and --controller model without --model is a usage error
    let usage = mantra(cli_args(
        &app.url,
        &[
            "sim",
            "record",
            "--arm",
            "wam",
            "--task",
            "figure8",
            "--duration",
            "1",
            "--controller",
            "model",
            "-o",
            "y.csv",
        ],
    ))
    .await;
    assert!(!usage.status.success());
    assert!(String::from_utf8_lossy(&usage.stderr).contains("--model"));
}
