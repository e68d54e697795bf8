//! LPA (local Procrustes analysis) through a real server: fit, get, export, transform both
//! ways, sweeps over K and over J, a batch job, and the errors of its options.

mod common;

use common::{get_and_export, max_abs_diff, run_job, spawn_app, transform_rows, upload};
use mantra::align::synthetic::planar_arm_pair;
use mantra::align::{Clusters, LpaParams, PairedSlices, fit_lpa};
use mantra::proto;
use mantra::proto::job_spec::Kind;
use mantra::work::Work;
use tonic::Code;

fn lpa_request(s: &str, t: &str, j: u32, options: proto::LpaOptions) -> proto::FitAlignmentRequest {
    proto::FitAlignmentRequest {
        source_dataset_id: s.into(),
        target_dataset_id: t.into(),
        method: proto::AlignmentMethod::Lpa as i32,
        latent_dim: j,
        lpa: Some(options),
        ..Default::default()
    }
}

#[tokio::test]
async fn lpa_fits_transfers_sweeps_and_refuses_bad_options() {
    let app = spawn_app().await;
    // Two planar arms at the same joint angles: links (0.6, 0.4) and (0.35, 0.9).
    let (s, t) = planar_arm_pair(2500, (0.6, 0.4), (0.35, 0.9), 7);
    let cols = ["q1", "q2", "x", "y"];
    let mut datasets = app.datasets().await;
    let si = upload(&mut datasets, "arm-a", &cols, &s, 7_000)
        .await
        .unwrap();
    let ti = upload(&mut datasets, "arm-b", &cols, &t, 9_000)
        .await
        .unwrap();
    let mut alignments = app.alignments().await;

    // Fit with K = auto: the reply states the choice, the sizes and both held-out errors.
    let fitted = alignments
        .fit(lpa_request(&si.id, &ti.id, 4, proto::LpaOptions::default()))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(fitted.method, proto::AlignmentMethod::Lpa as i32);
    let lpa = fitted.lpa.as_ref().expect("lpa report");
    assert!(lpa.clusters_auto && lpa.clusters > 1, "{lpa:?}");
    assert_eq!(lpa.cluster_rows.iter().sum::<u64>(), 2500);
    assert_eq!(lpa.locals.len(), lpa.clusters as usize);
    assert_eq!(lpa.rule, "smallest-k-within-5pct");
    assert!(!lpa.candidates.is_empty());
    let (h, hd) = (lpa.holdout_mse.unwrap(), lpa.holdout_direct_mse.unwrap());
    assert!(h < hd, "held-out lpa {h} vs direct {hd}");
    assert_eq!(fitted.train_mse, Some(lpa.train_mse));

    // The same fit in process gives the same transfer (the service reads the same rows).
    let mut params = LpaParams::new(Clusters::Fixed(lpa.clusters as usize), 4);
    params.holdout = None;
    let core = fit_lpa(&PairedSlices::new(&s, 4, &t, 4), &params, &Work::none()).unwrap();
    let want = core.transformer().transfer_chunk(&s).unwrap();
    let (columns, got, _) = transform_rows(
        &mut alignments,
        proto::TransformRequest {
            alignment_id: fitted.id.clone(),
            input: Some(proto::transform_request::Input::DatasetId(si.id.clone())),
            ..Default::default()
        },
    )
    .await
    .unwrap();
    assert_eq!(columns.len(), 4);
    assert!(
        max_abs_diff(&got, &want) < 1e-9,
        "{}",
        max_abs_diff(&got, &want)
    );

    // Get and Export carry the local maps; the export decodes into the same model.
    let (got_fit, exported) = get_and_export(&mut alignments, &fitted.id).await;
    assert_eq!(got_fit, fitted);
    assert_eq!(exported, fitted);
    let model = mantra::service::model_from_proto(&exported).unwrap();
    let again = model.transformer().transfer_chunk(&s).unwrap();
    assert_eq!(again, got);

    // The inverse: the local reverse regressions, back onto the source's columns.
    let (columns, back, _) = transform_rows(
        &mut alignments,
        proto::TransformRequest {
            alignment_id: fitted.id.clone(),
            input: Some(proto::transform_request::Input::DatasetId(ti.id.clone())),
            inverse: true,
            ..Default::default()
        },
    )
    .await
    .unwrap();
    assert_eq!(columns.len(), 4);
    assert_eq!(back, model.transformer().inverse_chunk(&t).unwrap());

    // A J above the data's ranks is refused, naming latent_dim (it once answered OK with
    // every K skipped).
    let e = alignments
        .sweep(proto::SweepRequest {
            source_dataset_id: si.id.clone(),
            target_dataset_id: ti.id.clone(),
            method: proto::AlignmentMethod::Lpa as i32,
            latent_dim: 1000,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    assert!(
        e.message()
            .starts_with("latent_dim: 1000 is above the ranks"),
        "{e:?}"
    );

    // Sweep over K at J = 4, and over J at K = 3.
    let over_k = alignments
        .sweep(proto::SweepRequest {
            source_dataset_id: si.id.clone(),
            target_dataset_id: ti.id.clone(),
            method: proto::AlignmentMethod::Lpa as i32,
            latent_dim: 4,
            lpa: Some(proto::LpaOptions {
                auto_max_clusters: 5,
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(over_k.sweep_over, "clusters");
    assert_eq!(over_k.points.len() + over_k.skipped.len(), 5);
    assert!(over_k.points.iter().all(|p| p.latent_dim == 4));
    let k1 = over_k.points.iter().find(|p| p.clusters == 1).unwrap();
    assert!((k1.mse - k1.direct_mse.unwrap()).abs() <= 1e-12 * k1.mse);
    assert!(over_k.suggested_clusters >= 1);
    let over_j = alignments
        .sweep(proto::SweepRequest {
            source_dataset_id: si.id.clone(),
            target_dataset_id: ti.id.clone(),
            method: proto::AlignmentMethod::Lpa as i32,
            lpa: Some(proto::LpaOptions {
                clusters: 3,
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(over_j.sweep_over, "latent_dim");
    let js: Vec<u32> = over_j.points.iter().map(|p| p.latent_dim).collect();
    assert_eq!(js, vec![1, 2, 3, 4]);
    assert!(over_j.points.iter().all(|p| p.clusters == 3));

    // A batch job fits the same alignment.
    let options = proto::LpaOptions {
        clusters: 3,
        skip_holdout: true,
        ..Default::default()
    };
    let done = run_job(
        &app,
        Kind::FitAlignment(lpa_request(&si.id, &ti.id, 4, options)),
    )
    .await;
    assert_eq!(
        done.state,
        proto::JobState::Finished as i32,
        "{}",
        done.error
    );

    // Bad options name their field.
    let bad = |options: proto::LpaOptions, method: proto::AlignmentMethod| {
        let mut r = lpa_request(&si.id, &ti.id, 4, options);
        r.method = method as i32;
        r
    };
    let cases = [
        (
            bad(proto::LpaOptions::default(), proto::AlignmentMethod::Direct),
            "lpa",
        ),
        (
            bad(
                proto::LpaOptions {
                    clusters: 65,
                    ..Default::default()
                },
                proto::AlignmentMethod::Lpa,
            ),
            "lpa.clusters",
        ),
        (
            bad(
                proto::LpaOptions {
                    clusters: 4,
                    min_cluster_rows: 1000,
                    ..Default::default()
                },
                proto::AlignmentMethod::Lpa,
            ),
            "lpa.min_cluster_rows",
        ),
        (
            bad(
                proto::LpaOptions {
                    skip_holdout: true,
                    ..Default::default()
                },
                proto::AlignmentMethod::Lpa,
            ),
            "lpa.skip_holdout",
        ),
        (
            bad(
                proto::LpaOptions {
                    holdout_fraction: 0.9,
                    ..Default::default()
                },
                proto::AlignmentMethod::Lpa,
            ),
            "lpa.holdout_fraction",
        ),
        (
            bad(
                proto::LpaOptions {
                    clusters: 2,
                    min_cluster_rows: 3,
                    ..Default::default()
                },
                proto::AlignmentMethod::Lpa,
            ),
            "lpa.min_cluster_rows",
        ),
    ];
    for (request, field) in cases {
        let e = alignments.fit(request).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{field}: {e:?}");
        assert!(e.message().contains(field), "{field}: {}", e.message());
    }
    // Unequal row counts: lpa needs pairs.
    let short = upload(&mut datasets, "short", &cols, &t[..400], 9_000)
        .await
        .unwrap();
    let e = alignments
        .fit(lpa_request(
            &si.id,
            &short.id,
            4,
            proto::LpaOptions::default(),
        ))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e:?}");
    assert!(e.message().contains("paired rows"), "{}", e.message());
}

/// The breakdown study as an experiment job: it runs through the job's own client and its
/// result is the summary with the `breakdown` key.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_breakdown_study_runs_as_an_experiment_job() {
    let app = spawn_app().await;
    let done = run_job(
        &app,
        Kind::Experiment(proto::ExperimentJob {
            experiment: "breakdown".into(),
            quick: true,
        }),
    )
    .await;
    assert_eq!(
        done.state,
        proto::JobState::Finished as i32,
        "{}",
        done.error
    );
    let summary: serde_json::Value = serde_json::from_str(&done.result_json).unwrap();
    let pairs = summary["breakdown"]["pairs"].as_array().unwrap();
    let names: Vec<&str> = pairs.iter().map(|p| p["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["identical", "links x2"]);
    for p in pairs {
        let direct = p["holdout_direct_standardized"].as_f64().unwrap();
        let lpa = p["holdout_lpa_standardized"].as_f64().unwrap();
        assert!(lpa <= 1.05 * direct, "{p}");
    }
}
