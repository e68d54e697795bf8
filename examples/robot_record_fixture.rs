//! Writes `src/robot/fixtures/wam_record.json`: a noise-free 2 s WAM trefoil recording,
//! every 50th row (20 rows). `scripts/robot_fixtures.py` then adds Pinocchio's RNEA of each
//! row in `wam_record_pinocchio.json`; the test `recorded_wam_torques_agree_with_pinocchio_rnea`
//! compares them.
use mantra::robot::{
    RecordConfig, Task, WAM_CONTROL_HZ, record, wam, wam_start_posture, wam_trefoil,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let chain = wam();
    let q0 = wam_start_posture();
    let task = Task::Trefoil(wam_trefoil(&chain, &q0)?);
    let cfg = RecordConfig::new(2.0, WAM_CONTROL_HZ, q0).without_noise();
    let rec = record(&chain, &task, &cfg, |_| {})?;
    let rows: Vec<Vec<f64>> = (0..rec.rows)
        .step_by(50)
        .filter_map(|i| rec.row(i).map(<[f64]>::to_vec))
        .collect();
    let out = serde_json::json!({
        "arm": "wam", "task": "wam_trefoil from wam_start_posture", "duration": 2.0,
        "control_hz": WAM_CONTROL_HZ, "every": 50, "columns": rec.columns, "rows": rows,
    });
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/src/robot/fixtures/wam_record.json"
    );
    std::fs::write(path, serde_json::to_string(&out)?)?;
    println!("wrote {path} ({} rows)", rows.len());
    Ok(())
}
