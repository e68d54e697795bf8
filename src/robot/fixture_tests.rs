//! Comparisons against Pinocchio fixtures written by `scripts/robot_fixtures.py`
//! (files in `src/robot/fixtures/`). Tolerance 1e-9 absolute on every entry.

use crate::robot::{Chain, master, master_start_posture, wam, wam_start_posture};
use serde_json::Value;

const TOL: f64 = 1e-9;

fn vec_of(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

fn close(what: &str, a: &[f64], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len(), "{what}: length");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() < tol, "{what}[{i}]: {x} vs {y}");
    }
}

fn check_case(chain: &Chain, c: &Value, frames_to_check: usize, label: &str) {
    let q = vec_of(&c["q"]);
    let v = vec_of(&c["v"]);
    let a = vec_of(&c["a"]);
    let n = chain.dof();
    close(
        &format!("{label} ee"),
        &chain.ee_position(&q).unwrap(),
        &vec_of(&c["ee"]),
        TOL,
    );
    let frames = chain.frames(&q).unwrap();
    for (i, f) in frames.iter().enumerate().take(frames_to_check) {
        let h = vec_of(&c["frames"][i]);
        for r in 0..3 {
            close(
                &format!("{label} frame {i} R row {r}"),
                &f.r[r],
                &h[4 * r..4 * r + 3],
                TOL,
            );
            assert!((f.p[r] - h[4 * r + 3]).abs() < TOL, "{label} frame {i} p");
        }
    }
    let j = chain.jacobian(&q).unwrap();
    for r in 0..6 {
        close(
            &format!("{label} J row {r}"),
            &j[r],
            &vec_of(&c["jacobian"][r]),
            TOL,
        );
    }
    close(
        &format!("{label} rnea"),
        &chain.rnea(&q, &v, &a).unwrap(),
        &vec_of(&c["tau"]),
        TOL,
    );
    close(
        &format!("{label} gravity"),
        &chain.gravity_torques(&q).unwrap(),
        &vec_of(&c["gravity"]),
        TOL,
    );
    let m = chain.mass_matrix(&q).unwrap();
    close(&format!("{label} M"), &m, &vec_of(&c["mass_matrix"]), TOL);
    assert_eq!(m.len(), n * n);
}

fn check_arm(chain: Chain, lock: Vec<f64>, json: &str) {
    let fx: Value = serde_json::from_str(json).expect("fixture parses");
    assert_eq!(fx["dof"].as_u64(), Some(chain.dof() as u64));
    let n = chain.dof();
    check_case(&chain, &fx["zero_posture"], n, "zero");
    let cases = fx["cases"].as_array().expect("cases");
    assert!(cases.len() >= 10);
    for (i, c) in cases.iter().enumerate() {
        check_case(&chain, c, n, &format!("{} case {i}", chain.name));
    }
    let k = fx["subset"]["k"].as_u64().expect("k") as usize;
    close("lock", &vec_of(&fx["subset"]["lock"]), &lock, 1e-15);
    let sub = chain.subset(k, &lock).unwrap();
    for (i, c) in fx["subset"]["cases"]
        .as_array()
        .expect("subset cases")
        .iter()
        .enumerate()
    {
        check_case(&sub, c, k, &format!("{} subset case {i}", sub.name));
    }
}

#[test]
fn wam_kinematics_jacobian_and_dynamics_match_pinocchio() {
    check_arm(
        wam(),
        wam_start_posture(),
        include_str!("fixtures/wam_pinocchio.json"),
    );
}

#[test]
fn master_kinematics_jacobian_and_dynamics_match_pinocchio() {
    check_arm(
        master(),
        master_start_posture(),
        include_str!("fixtures/master_pinocchio.json"),
    );
}
