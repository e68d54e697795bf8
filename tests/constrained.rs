//! Constrained alignments through a real server: a bounded fit keeps the transferred
//! training rows within their bounds, the stored model records the constraints and the
//! solver's report, and bad or infeasible bounds get clear statuses.

mod common;

use common::{spawn_app, upload};
use mantra::align::synthetic::{LatentLinear, LatentLinearSpec};
use mantra::codec::decode_f64s;
use mantra::proto::{self, alignment_service_client::AlignmentServiceClient};
use tonic::Code;
use tonic::transport::Channel;

const DS: usize = 5;
const DT: usize = 4;

struct Pair {
    source_id: String,
    target_id: String,
    t: Vec<f64>,
}

/// Seeded paired data; source columns q1..q5, target columns q1..q4 (joint positions),
/// the target scaled by `scale` (0.1 keeps it well inside the WAM's joint limits).
async fn upload_pair(app: &common::TestApp, seed: u64, scale: f64) -> Pair {
    let (s, mut t) = LatentLinear::new(LatentLinearSpec {
        rows: 3000,
        source_cols: DS,
        target_cols: DT,
        latent_dim: 3,
        noise_sd: 0.2,
        offset: 1.0,
        seed,
    })
    .generate();
    t.iter_mut().for_each(|v| *v *= scale);
    let mut client = app.datasets().await;
    let si = upload(
        &mut client,
        "master",
        &["q1", "q2", "q3", "q4", "q5"],
        &s,
        50_000,
    )
    .await
    .unwrap();
    let ti = upload(&mut client, "wam", &["q1", "q2", "q3", "q4"], &t, 50_000)
        .await
        .unwrap();
    Pair {
        source_id: si.id,
        target_id: ti.id,
        t,
    }
}

fn request(p: &Pair, method: proto::AlignmentMethod) -> proto::FitAlignmentRequest {
    proto::FitAlignmentRequest {
        source_dataset_id: p.source_id.clone(),
        target_dataset_id: p.target_id.clone(),
        method: method as i32,
        latent_dim: 3,
        ..Default::default()
    }
}

fn bound(column: &str, lo: f64, hi: f64) -> proto::ColumnBound {
    proto::ColumnBound {
        column: column.into(),
        lo,
        hi,
        origin: String::new(),
    }
}

/// `(min, max)` of target column `c`.
fn range(t: &[f64], c: usize) -> (f64, f64) {
    t.chunks_exact(DT)
        .fold((f64::MAX, f64::MIN), |(lo, hi), r| {
            (lo.min(r[c]), hi.max(r[c]))
        })
}

async fn transferred(client: &mut AlignmentServiceClient<Channel>, id: &str, ds: &str) -> Vec<f64> {
    let mut stream = client
        .transform(proto::TransformRequest {
            alignment_id: id.into(),
            input: Some(proto::transform_request::Input::DatasetId(ds.into())),
            inverse: false,
            store_as: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    let mut out = Vec::new();
    while let Some(m) = stream.message().await.unwrap() {
        out.extend(decode_f64s(&m.data).unwrap());
    }
    out
}

#[tokio::test]
async fn a_bounded_fit_keeps_every_transferred_training_row_within_its_bounds_and_records_them() {
    let app = spawn_app().await;
    let p = upload_pair(&app, 31, 1.0).await;
    let mut client = app.alignments().await;
    let direct = client
        .fit(request(&p, proto::AlignmentMethod::Direct))
        .await
        .unwrap()
        .into_inner();
    // q1 and q3 bounded to the middle 70% of the target's range; the rest by the range
    // widened by 5% (inactive).
    let (lo1, hi1) = range(&p.t, 0);
    let (lo3, hi3) = range(&p.t, 2);
    let user = [
        bound("q1", lo1 + 0.15 * (hi1 - lo1), hi1 - 0.15 * (hi1 - lo1)),
        bound("q3", lo3 + 0.15 * (hi3 - lo3), hi3 - 0.15 * (hi3 - lo3)),
    ];
    let mut req = request(&p, proto::AlignmentMethod::Bounded);
    req.bounds = user.to_vec();
    req.bounds_from_target_margin = Some(0.05);
    let fitted = client.fit(req).await.unwrap().into_inner();
    assert_eq!(fitted.method, proto::AlignmentMethod::Bounded as i32);

    let solver = fitted.solver.clone().expect("a solver report");
    assert_eq!(solver.status, "solved");
    assert!(solver.iterations > 0 && solver.constraints > 0 && solver.solve_ms > 0.0);
    assert!(solver.max_violation <= 1e-7, "{}", solver.max_violation);
    assert!(solver.objective >= solver.unconstrained_objective);
    assert!(fitted.train_mse.unwrap() >= direct.train_mse.unwrap());

    let c = fitted.constraints.clone().expect("constraints recorded");
    assert_eq!(c.guarantee, "training_rows");
    assert_eq!(c.bounds_from_target_margin, Some(0.05));
    assert_eq!(c.bounds.len(), DT);
    let origins: Vec<(&str, &str)> = c
        .bounds
        .iter()
        .map(|b| (b.column.as_str(), b.origin.as_str()))
        .collect();
    assert_eq!(
        origins,
        [
            ("q1", "user"),
            ("q2", "target_range"),
            ("q3", "user"),
            ("q4", "target_range")
        ]
    );

    // Every transferred training row lies within every bound (1e-7 of the range).
    let out = transferred(&mut client, &fitted.id, &p.source_id).await;
    for row in out.chunks_exact(DT) {
        for (k, b) in c.bounds.iter().enumerate() {
            let tol = 1e-7 * (b.hi - b.lo);
            assert!(
                row[k] >= b.lo - tol && row[k] <= b.hi + tol,
                "{} = {}",
                b.column,
                row[k]
            );
        }
    }
    // Get and Export return the same record.
    let (got, exported) = common::get_and_export(&mut client, &fitted.id).await;
    assert_eq!(got, fitted);
    assert_eq!(exported, fitted);
    let listed = client
        .list(proto::ListAlignmentsRequest::default())
        .await
        .unwrap()
        .into_inner()
        .alignments;
    let methods: Vec<i32> = listed.iter().map(|a| a.method).collect();
    assert_eq!(
        methods,
        [
            proto::AlignmentMethod::Direct as i32,
            proto::AlignmentMethod::Bounded as i32
        ]
    );
}

#[tokio::test]
async fn bounds_from_the_wam_bound_the_targets_joint_positions_to_its_limits() {
    let app = spawn_app().await;
    let p = upload_pair(&app, 32, 0.1).await;
    let mut client = app.alignments().await;
    let mut req = request(&p, proto::AlignmentMethod::RoughBounded);
    req.bounds_from_robot = "wam".into();
    let fitted = client.fit(req).await.unwrap().into_inner();
    let c = fitted.constraints.unwrap();
    let wam = mantra::robot::wam();
    let (lo, hi) = (wam.lower_limits(), wam.upper_limits());
    assert_eq!(c.bounds.len(), DT);
    for (k, b) in c.bounds.iter().enumerate() {
        assert_eq!((b.lo, b.hi, b.origin.as_str()), (lo[k], hi[k], "robot:wam"));
    }
    assert_eq!(c.bounds_from_robot, "wam");
    assert!(fitted.solver.unwrap().max_violation <= 1e-7);
}

#[tokio::test]
async fn a_sparse_fit_reports_its_zeros_and_an_l1_elsewhere_is_refused() {
    let app = spawn_app().await;
    let p = upload_pair(&app, 33, 1.0).await;
    let mut client = app.alignments().await;
    let mut req = request(&p, proto::AlignmentMethod::Sparse);
    req.l1 = 1.0;
    let fitted = client.fit(req).await.unwrap().into_inner();
    let a = decode_f64s(&fitted.a.unwrap().data).unwrap();
    let zeros = a.iter().filter(|v| **v == 0.0).count();
    assert!(zeros > 0);
    assert_eq!(fitted.solver.unwrap().zeros as usize, zeros);
    assert_eq!(fitted.constraints.unwrap().l1, 1.0);

    let mut req = request(&p, proto::AlignmentMethod::Direct);
    req.l1 = 1.0;
    let err = client.fit(req).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().starts_with("l1:"), "{}", err.message());
}

/// A change to a valid bounded request.
type Edit = Box<dyn Fn(&mut proto::FitAlignmentRequest)>;

#[tokio::test]
async fn bad_bounds_are_invalid_arguments_naming_the_field_and_infeasible_ones_name_the_column() {
    let app = spawn_app().await;
    let p = upload_pair(&app, 34, 1.0).await;
    let mut client = app.alignments().await;
    let (lo2, hi2) = range(&p.t, 1);
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "unknown column",
            Box::new(|r| r.bounds = vec![bound("q9", 0.0, 1.0)]),
            "bounds: unknown column 'q9'",
        ),
        (
            "lo > hi",
            Box::new(|r| r.bounds = vec![bound("q2", 1.0, 0.0)]),
            "bounds: 'q2': lo must be less than hi",
        ),
        (
            "non-finite",
            Box::new(|r| r.bounds = vec![bound("q2", f64::NEG_INFINITY, 0.0)]),
            "bounds: 'q2': bounds must be finite",
        ),
        (
            "negative margin",
            Box::new(|r| r.bounds_from_target_margin = Some(-0.1)),
            "bounds_from_target_margin: must be in [0, 1e6]",
        ),
        // Extreme but finite: once the range hi − lo overflowed to ∞ and the fit answered
        // "no linear map can meet the bounds" for bounds that exclude nothing.
        (
            "a range wider than a float",
            Box::new(|r| r.bounds = vec![bound("q2", -1e308, 1e308)]),
            "bounds: 'q2': the range -1e308:1e308 is wider than a float holds",
        ),
        (
            "a huge margin",
            Box::new(|r| r.bounds_from_target_margin = Some(1e307)),
            "bounds_from_target_margin: must be in [0, 1e6]",
        ),
        (
            "a huge ridge",
            Box::new(|r| r.ridge = 1e300),
            "ridge: must be in [0, 1e100]",
        ),
        (
            "negative l1",
            Box::new(|r| {
                r.method = proto::AlignmentMethod::Sparse as i32;
                r.l1 = -1.0
            }),
            "l1: must be finite and >= 0",
        ),
        (
            "no bounds",
            Box::new(|_| {}),
            "bounds: bounded needs bounds",
        ),
        (
            "unknown robot",
            Box::new(|r| r.bounds_from_robot = "puma".into()),
            "bounds_from_robot: unknown robot 'puma'",
        ),
        (
            "bounds on direct",
            Box::new(|r| {
                r.method = proto::AlignmentMethod::Direct as i32;
                r.bounds = vec![bound("q2", 0.0, 1.0)]
            }),
            "bounds: direct takes no bounds",
        ),
    ];
    for (what, edit, prefix) in cases {
        let mut req = request(&p, proto::AlignmentMethod::Bounded);
        edit(&mut req);
        let err = client.fit(req).await.unwrap_err();
        assert_eq!(
            err.code(),
            Code::InvalidArgument,
            "{what}: {}",
            err.message()
        );
        assert!(
            err.message().starts_with(prefix),
            "{what}: {}",
            err.message()
        );
    }

    // Bounds above q2's mean: no linear map meets them (the transferred mean is the target's).
    let mut req = request(&p, proto::AlignmentMethod::Bounded);
    req.bounds = vec![bound("q1", -1e3, 1e3), bound("q2", hi2, hi2 + (hi2 - lo2))];
    let err = client.fit(req).await.unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{}", err.message());
    assert!(
        err.message().contains("infeasible") && err.message().contains("'q2'"),
        "{}",
        err.message()
    );
    assert!(!err.message().contains("'q1'"), "{}", err.message());
}
