//! The rules that turn a topic's `JointState` messages (and optionally a `PoseStamped`
//! topic) into the rows of one data set. Pure: the caller reads the messages (see
//! [`super::reader`]) and streams the rows.
//!
//! * Columns: `t`, then `q<i>` (position), `dq<i>` (velocity), `tau<i>` (effort) for
//!   i = 1..n in the order of the joints (message 0's names, or `--joints`), each group only
//!   if message 0 has that field; then `x`, `y`, `z` with a pose topic.
//! * Message 0 decides: its names (distinct, at least one), and which of position, velocity
//!   and effort are present (a field is present when its array is non-empty; a non-empty
//!   array must have one value per name). Every later message must have the same set of
//!   names — in any order: values are taken by name — and the same fields present.
//! * Time: `t` is in seconds since the stamp of the data set's first row, computed from
//!   integer nanoseconds (`(ns − ns0) as f64 / 1e9`, one correctly rounded division), so it
//!   is exact to the rounding of one division and does not lose digits to a large epoch.

use super::cdr::{JointState, Stamp};
use std::collections::HashMap;

/// The schema name the joint topic must have.
pub const JOINT_STATE: &str = "sensor_msgs/msg/JointState";
/// The schema name the end-effector topic must have.
pub const POSE_STAMPED: &str = "geometry_msgs/msg/PoseStamped";

/// Which columns the data set has, fixed by message 0 (and `--joints`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    /// The joints in column order.
    pub joints: Vec<String>,
    pub position: bool,
    pub velocity: bool,
    pub effort: bool,
    /// `x`, `y`, `z` from a pose topic.
    pub end_effector: bool,
}

impl Layout {
    /// `t`, `q1..qn`, `dq1..dqn`, `tau1..taun` (the present ones), then `x, y, z`.
    pub fn column_names(&self) -> Vec<String> {
        let n = self.joints.len();
        let mut names = vec!["t".to_owned()];
        for (present, prefix) in [
            (self.position, "q"),
            (self.velocity, "dq"),
            (self.effort, "tau"),
        ] {
            if present {
                names.extend((1..=n).map(|i| format!("{prefix}{i}")));
            }
        }
        if self.end_effector {
            names.extend(["x", "y", "z"].map(str::to_owned));
        }
        names
    }

    /// Joint values per row (everything but `t` and the pose).
    pub fn joint_values(&self) -> usize {
        self.joints.len()
            * [self.position, self.velocity, self.effort]
                .iter()
                .filter(|&&p| p)
                .count()
    }
}

/// Checks each message against message 0 and gives its values in column order.
#[derive(Debug)]
pub struct JointRows {
    layout: Layout,
    /// Message 0's names, in its order.
    first_names: Vec<String>,
    /// For each column joint, its index among message 0's names.
    pick: Vec<usize>,
    /// For each column joint, its index in the current message (reused across messages).
    current: Vec<usize>,
}

impl JointRows {
    /// Takes the layout from message 0; `joints` (from `--joints`) picks and orders joints by
    /// name. The error is the reason: about `--joints` (it says so), else about message 0,
    /// for the caller to prefix with the message.
    pub fn new(first: &JointState, joints: Option<&[String]>) -> Result<Self, String> {
        if first.name.is_empty() {
            return Err("no joint names".into());
        }
        let mut index_of = HashMap::with_capacity(first.name.len());
        for (i, name) in first.name.iter().enumerate() {
            if index_of.insert(name.as_str(), i).is_some() {
                return Err(format!("joint '{name}' is named twice"));
            }
        }
        let n = first.name.len();
        let mut present = [false; 3];
        for (k, (field, values)) in fields(first).into_iter().enumerate() {
            match values.len() {
                0 => {}
                len if len == n => present[k] = true,
                len => {
                    return Err(format!(
                        "{field} has {len} values for {n} joint names (it must have 0 or {n})"
                    ));
                }
            }
        }
        if present == [false; 3] {
            return Err(
                "no position, velocity or effort values (all three arrays are empty)".into(),
            );
        }
        let (joints, pick) = match joints {
            None => (first.name.clone(), (0..n).collect()),
            Some(wanted) => {
                if wanted.is_empty() {
                    return Err("--joints names no joint".into());
                }
                let mut pick = Vec::with_capacity(wanted.len());
                for (k, w) in wanted.iter().enumerate() {
                    if wanted[..k].contains(w) {
                        return Err(format!("--joints names '{w}' twice"));
                    }
                    match index_of.get(w.as_str()) {
                        Some(&i) => pick.push(i),
                        None => {
                            return Err(format!(
                                "--joints: the bag has no joint '{w}'; message 0 names {}",
                                quoted(&first.name)
                            ));
                        }
                    }
                }
                (wanted.to_vec(), pick)
            }
        };
        Ok(JointRows {
            current: pick.clone(),
            layout: Layout {
                joints,
                position: present[0],
                velocity: present[1],
                effort: present[2],
                end_effector: false,
            },
            first_names: first.name.clone(),
            pick,
        })
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// Marks the layout as having `x`, `y`, `z` columns.
    pub fn with_end_effector(mut self) -> Self {
        self.layout.end_effector = true;
        self
    }

    /// Checks one message (message 0 too) and appends its joint values to `out` in column
    /// order. On an error nothing is appended; the error is the reason.
    pub fn push_values(&mut self, m: &JointState, out: &mut Vec<f64>) -> Result<(), String> {
        let n = self.first_names.len();
        if m.name != self.first_names {
            self.map_by_name(m)?;
        } else {
            self.current.copy_from_slice(&self.pick);
        }
        let present = [
            self.layout.position,
            self.layout.velocity,
            self.layout.effort,
        ];
        for (k, (field, values)) in fields(m).into_iter().enumerate() {
            match (values.len(), present[k]) {
                (len, true) if len == n => {}
                (0, false) => {}
                (0, true) => {
                    return Err(format!(
                        "{field} is empty, but message 0 has {field} values"
                    ));
                }
                (len, false) if len == n => {
                    return Err(format!(
                        "{field} has values, but message 0 has none (its {field} array is empty)"
                    ));
                }
                (len, _) => {
                    return Err(format!(
                        "{field} has {len} values for {n} joint names (it must have 0 or {n})"
                    ));
                }
            }
        }
        let start = out.len();
        for (k, (field, values)) in fields(m).into_iter().enumerate() {
            if !present[k] {
                continue;
            }
            for (j, &i) in self.current.iter().enumerate() {
                let v = values[i];
                if !v.is_finite() {
                    out.truncate(start);
                    return Err(format!(
                        "{field} of joint '{}' is {v}; a data set holds finite numbers only",
                        self.layout.joints[j]
                    ));
                }
                out.push(v);
            }
        }
        Ok(())
    }

    /// A message whose names differ from message 0's: the same set in another order is
    /// mapped by name; anything else is refused.
    fn map_by_name(&mut self, m: &JointState) -> Result<(), String> {
        let n = self.first_names.len();
        let changed = || {
            format!(
                "the joint names changed: message 0 names {}, this one {}",
                quoted(&self.first_names),
                quoted(&m.name)
            )
        };
        if m.name.len() != n {
            return Err(changed());
        }
        let mut index_of = HashMap::with_capacity(n);
        for (i, name) in m.name.iter().enumerate() {
            if index_of.insert(name.as_str(), i).is_some() {
                return Err(format!("joint '{name}' is named twice"));
            }
        }
        for (slot, &first_index) in self.current.iter_mut().zip(&self.pick) {
            *slot = *index_of
                .get(self.first_names[first_index].as_str())
                .ok_or_else(changed)?;
        }
        // Every name of message 0 (not only the picked ones) must be there.
        if self
            .first_names
            .iter()
            .any(|name| !index_of.contains_key(name.as_str()))
        {
            return Err(changed());
        }
        Ok(())
    }
}

fn fields(m: &JointState) -> [(&'static str, &[f64]); 3] {
    [
        ("position", &m.position),
        ("velocity", &m.velocity),
        ("effort", &m.effort),
    ]
}

fn quoted(names: &[String]) -> String {
    let list: Vec<String> = names.iter().map(|n| format!("'{n}'")).collect();
    format!("[{}]", list.join(", "))
}

/// Seconds since `origin`, from integer nanoseconds (see the module documentation).
pub fn seconds_since(origin: Stamp, stamp: Stamp) -> f64 {
    (stamp.nanos() - origin.nanos()) as f64 / 1e9
}

/// Where a joint time falls relative to the pose topic's times.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PoseAt {
    /// Before the first pose: the row is dropped.
    Before,
    /// Within the poses' time range: the interpolated position.
    Inside([f64; 3]),
    /// After the last pose: the row is dropped.
    After,
}

/// Linear interpolation of the pose topic's positions at the joint times, walking both in
/// time order: it keeps two poses, so memory does not grow with the file. Joint times must
/// not decrease and pose times must increase strictly (the caller checks both).
///
/// Between poses at times a < b (ns), the value at t is `p_a + w (p_b − p_a)` with
/// `w = (t − a) as f64 / (b − a) as f64`, and exactly `p_a` at t = a and `p_b` at t = b.
#[derive(Debug, Default)]
pub struct PoseTrack {
    prev: Option<(i64, [f64; 3])>,
    next: Option<(i64, [f64; 3])>,
    ended: bool,
}

impl PoseTrack {
    pub fn new() -> Self {
        Self::default()
    }

    /// The position at `t` (ns); `pull` gives the next pose (time in ns, position), `None`
    /// at the end of the topic.
    pub fn at<E>(
        &mut self,
        t: i64,
        mut pull: impl FnMut() -> Result<Option<(i64, [f64; 3])>, E>,
    ) -> Result<PoseAt, E> {
        while !self.ended && self.next.is_none_or(|(tn, _)| tn < t) {
            match pull()? {
                Some(pose) => {
                    self.prev = self.next.take();
                    self.next = Some(pose);
                }
                None => {
                    self.ended = true;
                    if self.next.is_some_and(|(tn, _)| tn < t) {
                        self.prev = self.next.take();
                    }
                }
            }
        }
        Ok(match (self.prev, self.next) {
            (_, Some((b, pb))) if b == t => PoseAt::Inside(pb),
            (Some((a, pa)), Some((b, pb))) if a < t && t < b => {
                let w = (t - a) as f64 / (b - a) as f64;
                PoseAt::Inside([0, 1, 2].map(|k| pa[k] + w * (pb[k] - pa[k])))
            }
            (_, Some(_)) => PoseAt::Before,
            _ => PoseAt::After,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn js(names: &[&str], p: &[f64], v: &[f64], e: &[f64]) -> JointState {
        JointState {
            stamp: Stamp { sec: 0, nanosec: 0 },
            frame_id: String::new(),
            name: names.iter().map(|s| s.to_string()).collect(),
            position: p.to_vec(),
            velocity: v.to_vec(),
            effort: e.to_vec(),
        }
    }

    #[test]
    fn columns_follow_the_present_fields_and_the_joint_order() {
        let first = js(&["a", "b"], &[1.0, 2.0], &[], &[5.0, 6.0]);
        let mut rows = JointRows::new(&first, None).unwrap();
        assert_eq!(
            rows.layout().column_names(),
            ["t", "q1", "q2", "tau1", "tau2"]
        );
        let mut out = Vec::new();
        rows.push_values(&first, &mut out).unwrap();
        assert_eq!(out, [1.0, 2.0, 5.0, 6.0]);
        // The same names reordered: mapped by name.
        out.clear();
        rows.push_values(
            &js(&["b", "a"], &[20.0, 10.0], &[], &[60.0, 50.0]),
            &mut out,
        )
        .unwrap();
        assert_eq!(out, [10.0, 20.0, 50.0, 60.0]);
        let ee = JointRows::new(&first, None).unwrap().with_end_effector();
        assert_eq!(
            ee.layout().column_names(),
            ["t", "q1", "q2", "tau1", "tau2", "x", "y", "z"]
        );
        assert_eq!(ee.layout().joint_values(), 4);
    }

    #[test]
    fn joints_pick_and_order_by_name() {
        let first = js(&["a", "b", "c"], &[1.0, 2.0, 3.0], &[4.0, 5.0, 6.0], &[]);
        let pick = ["c".to_string(), "a".to_string()];
        let mut rows = JointRows::new(&first, Some(&pick)).unwrap();
        assert_eq!(rows.layout().joints, ["c", "a"]);
        assert_eq!(
            rows.layout().column_names(),
            ["t", "q1", "q2", "dq1", "dq2"]
        );
        let mut out = Vec::new();
        rows.push_values(&first, &mut out).unwrap();
        assert_eq!(out, [3.0, 1.0, 6.0, 4.0]);
        out.clear();
        let later = js(
            &["b", "c", "a"],
            &[20.0, 30.0, 10.0],
            &[50.0, 60.0, 40.0],
            &[],
        );
        rows.push_values(&later, &mut out).unwrap();
        assert_eq!(out, [30.0, 10.0, 60.0, 40.0]);

        let e = JointRows::new(&first, Some(&["a".into(), "zz".into()])).unwrap_err();
        assert_eq!(
            e,
            "--joints: the bag has no joint 'zz'; message 0 names ['a', 'b', 'c']"
        );
        let e = JointRows::new(&first, Some(&["a".into(), "a".into()])).unwrap_err();
        assert!(e.contains("twice"), "{e}");
    }

    #[test]
    fn inconsistent_messages_are_refused_with_the_reason() {
        let first = js(&["a", "b"], &[1.0, 2.0], &[3.0, 4.0], &[]);
        let mut rows = JointRows::new(&first, None).unwrap();
        let mut out = vec![99.0];
        let cases = [
            (
                js(&["a", "b"], &[1.0], &[3.0, 4.0], &[]),
                "position has 1 values for 2 joint names (it must have 0 or 2)",
            ),
            (
                js(&["a", "b"], &[1.0, 2.0], &[], &[]),
                "velocity is empty, but message 0 has velocity values",
            ),
            (
                js(&["a", "b"], &[1.0, 2.0], &[3.0, 4.0], &[0.0, 0.0]),
                "effort has values, but message 0 has none (its effort array is empty)",
            ),
            (
                js(&["a", "c"], &[1.0, 2.0], &[3.0, 4.0], &[]),
                "the joint names changed: message 0 names ['a', 'b'], this one ['a', 'c']",
            ),
            (
                js(&["a"], &[1.0], &[3.0], &[]),
                "the joint names changed: message 0 names ['a', 'b'], this one ['a']",
            ),
            (
                js(&["b", "b"], &[1.0, 2.0], &[3.0, 4.0], &[]),
                "joint 'b' is named twice",
            ),
            (
                js(&["a", "b"], &[1.0, 2.0], &[3.0, f64::NAN], &[]),
                "velocity of joint 'b' is NaN; a data set holds finite numbers only",
            ),
        ];
        for (m, reason) in cases {
            assert_eq!(rows.push_values(&m, &mut out).unwrap_err(), reason);
            assert_eq!(out, [99.0], "nothing appended on an error");
        }
        assert!(JointRows::new(&js(&[], &[], &[], &[]), None).is_err());
        assert!(
            JointRows::new(&js(&["a"], &[], &[], &[]), None)
                .unwrap_err()
                .contains("no position, velocity or effort")
        );
        assert!(
            JointRows::new(&js(&["a", "a"], &[1.0, 1.0], &[], &[]), None)
                .unwrap_err()
                .contains("twice")
        );
        assert_eq!(
            JointRows::new(&js(&["a", "b"], &[1.0, 2.0, 3.0], &[], &[]), None).unwrap_err(),
            "position has 3 values for 2 joint names (it must have 0 or 2)"
        );
    }

    #[test]
    fn time_is_exact_from_integer_nanoseconds() {
        let origin = Stamp {
            sec: 1_700_000_000,
            nanosec: 999_999_999,
        };
        let later = Stamp {
            sec: 1_700_000_001,
            nanosec: 1,
        };
        // 2 ns: a float of the absolute seconds could not even tell these apart.
        assert_eq!(seconds_since(origin, later), 2e-9);
        assert_eq!(seconds_since(origin, origin), 0.0);
        let back = Stamp {
            sec: 1_699_999_999,
            nanosec: 999_999_999,
        };
        assert_eq!(seconds_since(origin, back), -1.0);
        assert_eq!(
            seconds_since(
                origin,
                Stamp {
                    sec: 1_700_000_100,
                    nanosec: 999_999_999 - 100_000_000
                }
            ),
            99.9
        );
    }

    fn track(poses: &[(i64, [f64; 3])], times: &[i64]) -> Vec<PoseAt> {
        let mut it = poses.iter().copied();
        let mut track = PoseTrack::new();
        times
            .iter()
            .map(|&t| track.at(t, || Ok::<_, ()>(it.next())).unwrap())
            .collect()
    }

    #[test]
    fn poses_are_interpolated_linearly_and_rows_outside_are_flagged() {
        let poses = [
            (10, [0.0, 10.0, -1.0]),
            (20, [1.0, 30.0, -1.0]),
            (40, [3.0, 30.0, 1.0]),
        ];
        let got = track(&poses, &[5, 10, 10, 15, 20, 25, 40, 41, 50]);
        use PoseAt::*;
        assert_eq!(
            got,
            [
                Before,
                Inside([0.0, 10.0, -1.0]),
                Inside([0.0, 10.0, -1.0]),
                Inside([0.5, 20.0, -1.0]),
                Inside([1.0, 30.0, -1.0]),
                Inside([1.5, 30.0, -0.5]),
                Inside([3.0, 30.0, 1.0]),
                After,
                After,
            ]
        );
        // One pose: only its own time is inside.
        assert_eq!(
            track(&[(7, [1.0, 2.0, 3.0])], &[6, 7, 8]),
            [Before, Inside([1.0, 2.0, 3.0]), After]
        );
        assert_eq!(track(&[], &[1]), [After]);
        // A first joint time that skips two poses.
        assert_eq!(track(&poses, &[30]), [Inside([2.0, 30.0, 0.0])]);
    }

    #[test]
    fn interpolation_weights_come_from_integer_nanoseconds() {
        // Poses 1.7e18 ns apart from the epoch, 3 ns apart from each other: w is 1/3 exactly
        // as the division of the two small differences rounds it.
        let a = 1_700_000_000_000_000_000i64;
        let got = track(&[(a, [0.0; 3]), (a + 3, [3.0, 6.0, -3.0])], &[a + 1]);
        let w = 1.0 / 3.0;
        assert_eq!(got, [PoseAt::Inside([w * 3.0, w * 6.0, w * -3.0])]);
    }
}
