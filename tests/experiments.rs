//! The paper's experiments in their shortened configuration, through a real server on
//! loopback: every experiment runs, every number is finite, the shapes are the issue's, and the
//! report files exist. (`mantra demo` runs the full configuration; it is not part of the tests.)

mod common;

use common::spawn_app;
use mantra::sim::client::Client;
use mantra::sim::experiments::{self, Experiment, ExperimentConfig};
use mantra::sim::report;
use mantra::sim::summary::CONDITION_NAMES;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_experiment_runs_through_the_service_and_writes_a_finite_summary_and_report() {
    let app = spawn_app().await;
    let client = Client::new(app.client_channel().await);
    let cfg = ExperimentConfig::quick();
    let all = [
        Experiment::InverseDynamics,
        Experiment::FigureTransfer,
        Experiment::TrackingSpeedup,
        Experiment::Breakdown,
    ];
    let work = mantra::work::Work::tracked();
    let input = experiments::run_with(&client, &cfg, &all, work.clone())
        .await
        .unwrap();
    let s = &input.summary;
    s.check_finite().unwrap();
    // The progress a job reports counts the stages the run really has.
    let planned = experiments::planned_stages(&cfg, &all);
    assert_eq!(s.timings_s.len(), planned + 1, "{:?}", s.timings_s.keys());
    let last = work.latest().unwrap();
    assert!(
        last.message
            .starts_with(&format!("stage {planned} of {planned}:")),
        "{last:?}"
    );

    let id = s.inverse_dynamics.as_ref().unwrap();
    assert_eq!((id.source_dims, id.target_dims), (32, 28));
    // direct and rough, each at J = 18 and at auto
    assert_eq!(id.fits.len(), 4);
    for fit in &id.fits {
        assert_eq!(fit.rmse_q_rad.len(), 7);
        assert_eq!(fit.rmse_tau_nm.len(), 7);
        assert!(fit.alignment_id.starts_with("al_"), "{}", fit.alignment_id);
        assert!(fit.auto || fit.latent_dim == 18);
    }
    // The common grid at the WAM's 500 Hz over the overlap of 9 s recordings.
    assert!(id.rows > 4000 && id.rows <= 4500, "{} rows", id.rows);
    // The sweep runs from J = 0 (the mean) up to the ranks' cap, consecutively.
    let js: Vec<usize> = id.sweep.points.iter().map(|p| p.latent_dim).collect();
    assert_eq!(js[0], 0);
    assert!(js.windows(2).all(|w| w[1] == w[0] + 1), "{js:?}");
    assert!(*js.last().unwrap() <= 28 && js.len() > 18, "{js:?}");
    assert!(!id.sweep.rule.is_empty());
    // Direct transfer of this noisy, one-loop data must still beat predicting the mean.
    let direct18 = id
        .fits
        .iter()
        .find(|f| !f.auto && f.method.as_str() == "direct");
    assert!(direct18.unwrap().mse_standardized < 0.5);

    // The breakdown study: its quick pairs, and LPA's held-out error within the auto rule's
    // 5 % of direct's (K = 1 is the direct map) and below it where the forearm differs.
    let b = s.breakdown.as_ref().unwrap();
    let names: Vec<&str> = b.pairs.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(names, ["identical", "links x2"]);
    for p in &b.pairs {
        assert!(
            p.holdout_lpa_standardized <= 1.05 * p.holdout_direct_standardized,
            "{p:?}"
        );
        assert!(p.fk_own_few_m > 0.0 && p.fk_own_few_m < 0.05, "{p:?}");
    }
    let links = &b.pairs[1];
    assert!(
        links.holdout_lpa_standardized < links.holdout_direct_standardized,
        "{links:?}"
    );

    let ft = s.figure_transfer.as_ref().unwrap();
    assert_eq!(
        (ft.source_joints, ft.target_joints, ft.latent_dim),
        (5, 4, 7)
    );

    let ts = s.tracking_speedup.as_ref().unwrap();
    let names: Vec<&str> = ts.conditions.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, CONDITION_NAMES);
    for c in &ts.conditions {
        assert_eq!(c.learn_p99_us.is_some(), c.name != "analytic", "{}", c.name);
    }
    // The analytic controller tracks its eight (it does to about 0.01 mm).
    assert!(ts.condition("analytic").unwrap().rmse_m < 1e-3);
    // The transfer map: every burn-in × eight × transfer × learning cell, and the conditions
    // are its cells at the paper's burn-in and eight (the same runs).
    assert_eq!(
        ts.grid.len(),
        cfg.grid_burn_ins_s.len() * cfg.placements.len() * 3 * 2
    );
    for c in &ts.conditions {
        if c.name == "analytic" {
            continue;
        }
        let (transfer, learning) = c.name.rsplit_once('_').unwrap();
        let transfer = match transfer {
            "no_transfer" => "none",
            "transfer" => "plain",
            "guarded_transfer" => "guarded",
            other => panic!("{other}"),
        };
        let cell = ts
            .grid
            .iter()
            .find(|g| {
                g.burn_in_s == cfg.burn_in_s
                    && g.placement == "paper"
                    && g.transfer == transfer
                    && g.learning == learning
            })
            .unwrap();
        assert_eq!(cell.rmse_m, c.rmse_m, "{}", c.name);
    }
    // Plain and guarded transfer per burn-in, each with the rows' kinematic error.
    assert_eq!(ts.transfers.len(), 2 * cfg.grid_burn_ins_s.len());
    assert!(
        ts.transfers
            .iter()
            .all(|t| t.rows > 0 && t.rows_fk_rmse_m > 0.0)
    );
    // The online curve: one point a second per transfer after the first loop's window.
    let kinds = ["none", "plain", "guarded"];
    assert_eq!(
        ts.online_settle
            .iter()
            .map(|s| s.transfer.as_str())
            .collect::<Vec<_>>(),
        kinds
    );
    for k in kinds {
        let n = ts.online_curve.iter().filter(|p| p.transfer == k).count();
        let window = ts.setup.eight_period_s;
        let expected = (cfg.online_s - window).floor() as usize + 1;
        assert!(
            n.abs_diff(expected) <= 1,
            "{k}: {n} points, about {expected} expected"
        );
    }

    let out = app.dir().join("report");
    let written = report::write_outputs(&out, &input).unwrap();
    for name in [
        "summary.json",
        "report.md",
        "fig5_sweep.png",
        "fig6_figure_eights.png",
        "transfer_map.png",
        "online_curve.png",
    ] {
        assert!(out.join(name).exists(), "{name} missing");
    }
    assert!(written.len() >= 9, "{written:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sim_experiment_writes_only_its_own_key_and_plots() {
    let app = spawn_app().await;
    let out = app.dir().join("iii-b");
    let out_s = out.display().to_string();
    let args = common::cli_args(
        &app.url,
        &[
            "sim",
            "experiment",
            "figure-transfer",
            "--quick",
            "--out",
            &out_s,
            "--json",
        ],
    );
    let summary = common::json_of(&common::mantra(args).await);
    assert!(summary.get("figure_transfer").is_some(), "{summary}");
    assert!(summary.get("inverse_dynamics").is_none(), "{summary}");
    assert!(summary.get("tracking_speedup").is_none(), "{summary}");
    let stored: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(stored["figure_transfer"], summary["figure_transfer"]);
    assert!(out.join("fig6_figure_eights.png").exists());
    assert!(!out.join("fig5_sweep.png").exists());
}
