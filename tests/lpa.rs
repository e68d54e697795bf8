//! LPA (local Procrustes analysis) through a real server: fit, get, export, transform both
//! ways, sweeps over K and over J, a batch job, and the errors of its options.

mod common;

use common::{get_and_export, spawn_app, upload};
use mantra::align::{Clusters, LpaParams, PairedSlices, fit_lpa};
use mantra::codec::decode_f64s;
use mantra::proto::job_spec::Kind;
use mantra::proto::{self, alignment_service_client::AlignmentServiceClient};
use mantra::work::Work;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tonic::Code;
use tonic::transport::Channel;

/// `(q1, q2, x, y)` of two planar arms at the same joint angles: links (0.6, 0.4) and
/// (0.35, 0.9).
fn planar_pair(n: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut s, mut t) = (Vec::new(), Vec::new());
    for _ in 0..n {
        let q1: f64 = rng.random_range(-1.2..1.2);
        let q2: f64 = rng.random_range(0.2..2.4);
        for (v, (l1, l2)) in [(&mut s, (0.6, 0.4)), (&mut t, (0.35, 0.9))] {
            v.extend([
                q1,
                q2,
                l1 * q1.cos() + l2 * (q1 + q2).cos(),
                l1 * q1.sin() + l2 * (q1 + q2).sin(),
            ]);
        }
    }
    (s, t)
}

async fn transform(
    client: &mut AlignmentServiceClient<Channel>,
    request: proto::TransformRequest,
) -> Result<(Vec<proto::Column>, Vec<f64>), tonic::Status> {
    let mut stream = client.transform(request).await?.into_inner();
    let (mut columns, mut values) = (None, Vec::new());
    while let Some(m) = stream.message().await? {
        if columns.is_none() {
            columns = Some(m.columns);
        }
        values.extend(decode_f64s(&m.data).unwrap());
    }
    Ok((columns.unwrap_or_default(), values))
}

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

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[tokio::test]
async fn lpa_fits_transfers_sweeps_and_refuses_bad_options() {
    let app = spawn_app().await;
    let (s, t) = planar_pair(2500, 7);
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
    let (columns, got) = transform(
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
    let (columns, back) = transform(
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
    let mut jobs = app.jobs().await;
    let options = proto::LpaOptions {
        clusters: 3,
        skip_holdout: true,
        ..Default::default()
    };
    let job = jobs
        .submit(proto::SubmitJobsRequest {
            jobs: vec![proto::JobSpec {
                kind: Some(Kind::FitAlignment(lpa_request(&si.id, &ti.id, 4, options))),
            }],
        })
        .await
        .unwrap()
        .into_inner()
        .jobs
        .remove(0);
    let mut stream = jobs
        .watch(proto::WatchJobsRequest {
            ids: vec![job.id.clone()],
        })
        .await
        .unwrap()
        .into_inner();
    while stream.message().await.unwrap().is_some() {}
    let done = jobs
        .get(proto::GetJobRequest { id: job.id })
        .await
        .unwrap()
        .into_inner();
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
    let mut jobs = app.jobs().await;
    let job = jobs
        .submit(proto::SubmitJobsRequest {
            jobs: vec![proto::JobSpec {
                kind: Some(Kind::Experiment(proto::ExperimentJob {
                    experiment: "breakdown".into(),
                    quick: true,
                })),
            }],
        })
        .await
        .unwrap()
        .into_inner()
        .jobs
        .remove(0);
    let mut stream = jobs
        .watch(proto::WatchJobsRequest {
            ids: vec![job.id.clone()],
        })
        .await
        .unwrap()
        .into_inner();
    while stream.message().await.unwrap().is_some() {}
    let done = jobs
        .get(proto::GetJobRequest { id: job.id })
        .await
        .unwrap()
        .into_inner();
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
