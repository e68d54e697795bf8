//! The recorded 4-joint WAM data of the GP examples (`gp_bench`, `sogp_step_spans`).

use mantra::robot::{
    JointSines, JointSinesParams, RecordConfig, Task, WAM_CONTROL_HZ, record, wam,
    wam_start_posture,
};

/// (q1..q4, x y z) rows of the 4-joint WAM for each seed, every 10th row (50 Hz).
pub fn wam4(seeds: &[u64], duration: f64, excursion: f64) -> (Vec<f64>, Vec<f64>) {
    let q_full = wam_start_posture();
    let chain = wam().subset(4, &q_full).expect("4-joint subset");
    let q0 = q_full[..4].to_vec();
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for &seed in seeds {
        let params = JointSinesParams {
            seed,
            fraction: 0.9,
            max_excursion: excursion,
            ..JointSinesParams::default()
        };
        let js = JointSines::seeded(&chain, &q0, &params).expect("joint sines");
        let cfg = RecordConfig {
            seed,
            ..RecordConfig::new(duration, WAM_CONTROL_HZ, q0.clone())
        };
        let rec = record(&chain, &Task::JointSines(js), &cfg, |_| {}).expect("recording");
        let iq = rec.column_index("q1").expect("q1");
        let ix = rec.column_index("x").expect("x");
        for r in (0..rec.rows).step_by(10) {
            let row = rec.row(r).expect("row");
            x.extend_from_slice(&row[iq..iq + 4]);
            y.extend_from_slice(&row[ix..ix + 3]);
        }
    }
    (x, y)
}
