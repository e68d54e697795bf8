//! Data-set metadata: column roles, the naming convention that implies them, and the
//! validation of an upload header. Pure: no I/O, no gRPC types.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;

/// Longest column name, in bytes.
pub const MAX_COLUMN_NAME_BYTES: usize = 128;
/// Longest data-set or robot name, in bytes.
pub const MAX_NAME_BYTES: usize = 256;
/// Most columns in one data set (a row must fit comfortably in one message).
pub const MAX_COLUMNS: usize = 10_000;

/// What a column means.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Time,
    JointPosition,
    JointVelocity,
    JointAcceleration,
    JointTorque,
    EndEffectorPosition,
    Other,
}

impl Role {
    pub const ALL: [Role; 7] = [
        Role::Time,
        Role::JointPosition,
        Role::JointVelocity,
        Role::JointAcceleration,
        Role::JointTorque,
        Role::EndEffectorPosition,
        Role::Other,
    ];

    /// The snake-case name used in JSON and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Time => "time",
            Role::JointPosition => "joint_position",
            Role::JointVelocity => "joint_velocity",
            Role::JointAcceleration => "joint_acceleration",
            Role::JointTorque => "joint_torque",
            Role::EndEffectorPosition => "end_effector_position",
            Role::Other => "other",
        }
    }

    pub fn parse(s: &str) -> Option<Role> {
        Role::ALL.into_iter().find(|r| r.as_str() == s)
    }

    /// A role's full name or its short alias: `q`, `dq`, `ddq`, `tau`, and `ee` for the
    /// end-effector position.
    pub fn parse_alias(s: &str) -> Option<Role> {
        match s {
            "q" => Some(Role::JointPosition),
            "dq" => Some(Role::JointVelocity),
            "ddq" => Some(Role::JointAcceleration),
            "tau" => Some(Role::JointTorque),
            "ee" => Some(Role::EndEffectorPosition),
            _ => Role::parse(s),
        }
    }

    /// Whether columns of this role belong to a joint and carry a joint index.
    pub fn is_joint(self) -> bool {
        matches!(
            self,
            Role::JointPosition | Role::JointVelocity | Role::JointAcceleration | Role::JointTorque
        )
    }
}

/// One column of a data set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ColumnSpec {
    pub name: String,
    pub role: Role,
    /// 1-based joint number, for the joint roles.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joint_index: Option<u32>,
}

impl ColumnSpec {
    /// A column whose role and joint index follow from its name (see [`infer_role`]).
    pub fn from_name(name: &str) -> Self {
        let (role, joint_index) = infer_role(name);
        ColumnSpec {
            name: name.to_owned(),
            role,
            joint_index,
        }
    }
}

/// The naming rule that gives a column without an explicit role its role, stated once for
/// the README, `--help` and the proto. Kept in step with [`infer_roles`] by a test.
pub const NAMING_RULE: &str = "\
Column roles follow from the names, case-insensitively:
  time                   t, time, timestamp, stamp (one column: the first of these names
                         present; another is other, with a warning)
  joint_position         q<i>, joint_position<i>, position<i>
  joint_velocity         dq<i>, qd<i>, joint_velocity<i>, velocity<i>
  joint_acceleration     ddq<i>, qdd<i>, joint_acceleration<i>, acceleration<i>
  joint_torque           tau<i>, effort<i>, torque<i>, joint_torque<i>, joint_effort<i>
  end_effector_position  x, y, z, ee_x, ee_y, ee_z
  other                  anything else
<i> is the joint number, optionally after an underscore (q1, q_1). A group whose numbers
include 0 (q0..q6) is read as 0-based and numbered from 1. A group that misses numbers
(q1..q7 without q4), a name that repeats a joint, or a file with no joint column gets a
warning, never a silent guess.";

/// Joint-role prefixes, longest first within a role so that `ddq` is not read as `dq`.
const JOINT_PREFIXES: &[(&str, Role)] = &[
    ("joint_acceleration", Role::JointAcceleration),
    ("joint_velocity", Role::JointVelocity),
    ("joint_position", Role::JointPosition),
    ("joint_torque", Role::JointTorque),
    ("joint_effort", Role::JointTorque),
    ("acceleration", Role::JointAcceleration),
    ("velocity", Role::JointVelocity),
    ("position", Role::JointPosition),
    ("torque", Role::JointTorque),
    ("effort", Role::JointTorque),
    ("ddq", Role::JointAcceleration),
    ("qdd", Role::JointAcceleration),
    ("tau", Role::JointTorque),
    ("dq", Role::JointVelocity),
    ("qd", Role::JointVelocity),
    ("q", Role::JointPosition),
];

/// What one name says on its own: its role, and for a joint role the number it carries
/// (possibly 0, which only the whole group can interpret).
fn name_role(name: &str) -> (Role, Option<u32>) {
    let lower = name.trim().to_ascii_lowercase();
    match lower.as_str() {
        "t" | "time" | "timestamp" | "stamp" => return (Role::Time, None),
        "x" | "y" | "z" | "ee_x" | "ee_y" | "ee_z" => return (Role::EndEffectorPosition, None),
        _ => {}
    }
    for &(prefix, role) in JOINT_PREFIXES {
        if let Some(rest) = lower.strip_prefix(prefix) {
            let digits = rest.strip_prefix('_').unwrap_or(rest);
            if let Some(number) = joint_number(digits) {
                return (role, Some(number));
            }
        }
    }
    (Role::Other, None)
}

/// The digits of a joint number: ASCII digits only, at most 9 of them.
fn joint_number(digits: &str) -> Option<u32> {
    if digits.is_empty() || digits.len() > 9 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// The role and 1-based joint index of one name taken alone (see [`NAMING_RULE`]; a lone
/// `q0` is a 0-based group of one, joint 1). Prefer [`infer_roles`] for a whole header.
pub fn infer_role(name: &str) -> (Role, Option<u32>) {
    let (role, number) = name_role(name);
    (role, number.map(|n| n.max(1)))
}

/// The roles of a header's columns, from [`NAMING_RULE`], and what a user should hear about
/// them. `given[i]` is a role set explicitly for column `i` (with its joint index, if given),
/// which inference leaves alone; only columns with `None` are inferred.
#[derive(Debug, Clone, PartialEq)]
pub struct InferredRoles {
    /// Role and 1-based joint index (joint roles only) of every column.
    pub columns: Vec<(Role, Option<u32>)>,
    /// Every guess a user should know about, and every gap: one sentence each.
    pub warnings: Vec<String>,
}

/// Infers the roles of the columns `names` whose role `given` leaves unset, as a group: a
/// joint role's numbers are 0-based when they include 0; a second time column, or a second
/// column for the same joint and role, is `other`. See [`NAMING_RULE`].
pub fn infer_roles(names: &[&str], given: &[Option<(Role, Option<u32>)>]) -> InferredRoles {
    use std::collections::BTreeMap;
    let mut warnings = Vec::new();
    let explicit = |i: usize| given.get(i).copied().flatten();
    let mut columns: Vec<(Role, Option<u32>)> = names
        .iter()
        .enumerate()
        .map(|(i, name)| explicit(i).unwrap_or_else(|| name_role(name)))
        .collect();
    let inferred: Vec<usize> = (0..names.len())
        .filter(|&i| explicit(i).is_none())
        .collect();
    // 0-based groups: a joint role whose inferred numbers include 0 is numbered from 1.
    for role in Role::ALL.into_iter().filter(|r| r.is_joint()) {
        let group: Vec<usize> = inferred
            .iter()
            .copied()
            .filter(|&i| columns[i].0 == role)
            .collect();
        if group.iter().any(|&i| columns[i].1 == Some(0)) {
            let (mut low, mut high) = (group[0], group[0]);
            for &i in &group {
                columns[i].1 = columns[i].1.map(|n| n.saturating_add(1));
            }
            // The names at both ends, ties broken by name so that the order does not matter.
            for &i in &group {
                if (columns[i].1, names[i]) < (columns[low].1, names[low]) {
                    low = i;
                }
                if (columns[i].1, names[i]) > (columns[high].1, names[high]) {
                    high = i;
                }
            }
            warnings.push(format!(
                "{} columns {}..{} are numbered from 0; read as joints {}..{}",
                role.as_str(),
                names[low],
                names[high],
                columns[low].1.unwrap_or(1),
                columns[high].1.unwrap_or(1),
            ));
        }
    }
    // Conflicts (two time columns, two columns for one joint and role) are settled by the
    // names, not by the column order, so that any permutation of a header gives the same
    // roles: an explicit role wins, then the rule's order of aliases, then the smaller name.
    let mut claims: BTreeMap<(Role, Option<u32>), Vec<usize>> = BTreeMap::new();
    for (i, &(role, index)) in columns.iter().enumerate() {
        if role == Role::Time || (role.is_joint() && index.is_some()) {
            claims.entry((role, index)).or_default().push(i);
        }
    }
    let rank = |i: usize| {
        let alias = ["t", "time", "timestamp", "stamp"]
            .iter()
            .position(|a| names[i].trim().eq_ignore_ascii_case(a))
            .unwrap_or(0);
        (explicit(i).is_none(), alias, names[i])
    };
    for ((role, index), mut holders) in claims {
        if holders.len() < 2 {
            continue;
        }
        holders.sort_by_key(|&i| rank(i));
        let winner = holders[0];
        for &i in &holders[1..] {
            if explicit(i).is_some() {
                continue; // an explicit role is the caller's word
            }
            let what = match index {
                Some(j) => format!("joint {j}'s {}", role.as_str()),
                None => "the time column".to_owned(),
            };
            warnings.push(format!(
                "column '{}' would be {what}, which '{}' already is; '{}' is other",
                names[i], names[winner], names[i]
            ));
            columns[i] = (Role::Other, None);
        }
    }
    group_warnings(names, &columns, &mut warnings);
    InferredRoles { columns, warnings }
}

/// Gaps within a joint role, groups of different sizes, and a header with no joint at all.
fn group_warnings(names: &[&str], columns: &[(Role, Option<u32>)], warnings: &mut Vec<String>) {
    let mut sizes = Vec::new();
    for role in Role::ALL.into_iter().filter(|r| r.is_joint()) {
        let mut indices: Vec<u32> = columns
            .iter()
            .filter(|c| c.0 == role)
            .filter_map(|c| c.1)
            .collect();
        if indices.is_empty() {
            continue;
        }
        indices.sort_unstable();
        indices.dedup();
        let max = *indices.last().unwrap_or(&0);
        if (max as usize) != indices.len() {
            let missing: Vec<String> = (1..=max)
                .filter(|j| indices.binary_search(j).is_err())
                .take(10)
                .map(|j| j.to_string())
                .collect();
            warnings.push(format!(
                "{} columns cover joints up to {max} but miss joint(s) {}",
                role.as_str(),
                missing.join(", ")
            ));
        }
        sizes.push((role, indices.len()));
    }
    if sizes.windows(2).any(|w| w[0].1 != w[1].1) {
        let listed: Vec<String> = sizes
            .iter()
            .map(|(r, n)| format!("{n} {}", r.as_str()))
            .collect();
        warnings.push(format!(
            "the joint groups differ in size: {}",
            listed.join(", ")
        ));
    }
    if sizes.is_empty() && !names.is_empty() {
        warnings.push(
            "no column is a joint position, velocity, acceleration or torque by its name \
             (q1, dq1, ddq1, tau1, …); name them so, or set the roles explicitly"
                .to_owned(),
        );
    }
}

/// A validated upload header.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetHeader {
    pub name: String,
    pub robot: String,
    pub sample_rate_hz: f64,
    pub columns: Vec<ColumnSpec>,
}

/// A column as a client sent it: the role may be missing (then it is inferred from the
/// name) and the joint index may be missing (then it is taken from the name's digits).
#[derive(Debug, Clone, PartialEq)]
pub struct RawColumn {
    pub name: String,
    pub role: Option<Role>,
    pub joint_index: Option<u32>,
}

impl DatasetHeader {
    /// Validates a header and infers the roles left unset (see [`infer_roles`]); also
    /// returns the inference's warnings, for the upload's reply.
    pub fn validate_with_warnings(
        name: &str,
        robot: &str,
        sample_rate_hz: f64,
        columns: Vec<RawColumn>,
    ) -> Result<(Self, Vec<String>)> {
        check_name("header.name", name, MAX_NAME_BYTES, true)?;
        check_name("header.robot", robot, MAX_NAME_BYTES, false)?;
        if !sample_rate_hz.is_finite() || sample_rate_hz < 0.0 {
            return Err(Error::invalid(
                "header.sample_rate_hz",
                format!("must be a finite number ≥ 0 (0 = unknown), got {sample_rate_hz}"),
            ));
        }
        if columns.is_empty() {
            return Err(Error::invalid(
                "header.columns",
                "zero columns; give at least one",
            ));
        }
        if columns.len() > MAX_COLUMNS {
            return Err(Error::invalid(
                "header.columns",
                format!(
                    "{} columns; at most {MAX_COLUMNS} are allowed",
                    columns.len()
                ),
            ));
        }
        let mut seen = HashSet::new();
        for (i, col) in columns.iter().enumerate() {
            let field = format!("header.columns[{i}].name");
            check_name(&field, &col.name, MAX_COLUMN_NAME_BYTES, true)?;
            if !seen.insert(col.name.as_str()) {
                return Err(Error::invalid(
                    field,
                    format!("duplicate column name '{}'", col.name),
                ));
            }
        }
        let names: Vec<&str> = columns.iter().map(|c| c.name.as_str()).collect();
        // An explicit role with its index, or with the index its name carries.
        let given: Vec<Option<(Role, Option<u32>)>> = columns
            .iter()
            .map(|c| {
                c.role.map(|role| {
                    let index = c
                        .joint_index
                        .or_else(|| trailing_number(&c.name))
                        .filter(|_| role.is_joint());
                    (role, index)
                })
            })
            .collect();
        let inferred = infer_roles(&names, &given);
        let mut specs = Vec::with_capacity(columns.len());
        for (i, (col, (role, index))) in columns.into_iter().zip(inferred.columns).enumerate() {
            let joint_index = if role.is_joint() {
                let index = index.ok_or_else(|| {
                    Error::invalid(
                        format!("header.columns[{i}].joint_index"),
                        format!(
                            "column '{}' has role {} but no joint index, and its name does not end in one",
                            col.name,
                            role.as_str()
                        ),
                    )
                })?;
                if index == 0 {
                    return Err(Error::invalid(
                        format!("header.columns[{i}].joint_index"),
                        "joint indices are 1-based; 0 is not allowed",
                    ));
                }
                Some(index)
            } else {
                None
            };
            specs.push(ColumnSpec {
                name: col.name,
                role,
                joint_index,
            });
        }
        let header = DatasetHeader {
            name: name.to_owned(),
            robot: robot.to_owned(),
            sample_rate_hz,
            columns: specs,
        };
        Ok((header, inferred.warnings))
    }
}

/// The digits that end a name (`angle3` → 3), for an explicit joint role without an index.
fn trailing_number(name: &str) -> Option<u32> {
    let digits = name.len() - name.trim_end_matches(|c: char| c.is_ascii_digit()).len();
    joint_number(&name[name.len() - digits..])
}

impl DatasetHeader {
    /// Validates a header; `field` prefixes are those of the `UploadHeader` message. Drops the
    /// warnings of [`DatasetHeader::validate_with_warnings`].
    pub fn validate(
        name: &str,
        robot: &str,
        sample_rate_hz: f64,
        columns: Vec<RawColumn>,
    ) -> Result<Self> {
        Self::validate_with_warnings(name, robot, sample_rate_hz, columns).map(|(h, _)| h)
    }
}

fn check_name(field: &str, value: &str, max: usize, required: bool) -> Result<()> {
    if required && value.trim().is_empty() {
        return Err(Error::invalid(field, "must not be empty"));
    }
    if value.len() > max {
        return Err(Error::invalid(
            field,
            format!("is {} bytes long; at most {max} are allowed", value.len()),
        ));
    }
    if value.chars().any(char::is_control) {
        return Err(Error::invalid(field, "must not contain control characters"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(name: &str) -> RawColumn {
        RawColumn {
            name: name.into(),
            role: None,
            joint_index: None,
        }
    }

    #[test]
    fn roles_follow_the_naming_convention() {
        use Role::*;
        for (name, role, index) in [
            ("t", Time, None),
            ("T", Time, None),
            ("time", Time, None),
            ("Timestamp", Time, None),
            ("stamp", Time, None),
            ("q3", JointPosition, Some(3)),
            ("Q3", JointPosition, Some(3)),
            ("q_3", JointPosition, Some(3)),
            ("joint_position_3", JointPosition, Some(3)),
            ("position3", JointPosition, Some(3)),
            ("dq12", JointVelocity, Some(12)),
            ("qd_12", JointVelocity, Some(12)),
            ("Joint_Velocity12", JointVelocity, Some(12)),
            ("ddq1", JointAcceleration, Some(1)),
            ("qdd1", JointAcceleration, Some(1)),
            ("acceleration_1", JointAcceleration, Some(1)),
            ("tau7", JointTorque, Some(7)),
            ("TAU7", JointTorque, Some(7)),
            ("effort_7", JointTorque, Some(7)),
            ("torque7", JointTorque, Some(7)),
            ("joint_effort7", JointTorque, Some(7)),
            ("z", EndEffectorPosition, None),
            ("X", EndEffectorPosition, None),
            ("ee_y", EndEffectorPosition, None),
            ("q01", JointPosition, Some(1)),
        ] {
            assert_eq!(infer_role(name), (role, index), "{name}");
        }
        for other in [
            "q",
            "qx",
            "tau",
            "dq-1",
            "q__1",
            "q_",
            "# q1",
            "ee",
            "xyz",
            "q1a",
            "q1234567890",
        ] {
            assert_eq!(infer_role(other), (Other, None), "{other}");
        }
    }

    fn roles_of(names: &[&str]) -> InferredRoles {
        infer_roles(names, &vec![None; names.len()])
    }

    #[test]
    fn a_group_numbered_from_zero_is_read_as_joints_from_one_and_says_so() {
        let r = roles_of(&["t", "q0", "q1", "q2", "tau1", "tau2", "tau3"]);
        let q: Vec<_> = r.columns[1..4].iter().map(|c| c.1).collect();
        assert_eq!(q, vec![Some(1), Some(2), Some(3)]);
        // The torque group starts at 1: it is left alone.
        let tau: Vec<_> = r.columns[4..].iter().map(|c| c.1).collect();
        assert_eq!(tau, vec![Some(1), Some(2), Some(3)]);
        assert_eq!(r.warnings.len(), 1, "{:?}", r.warnings);
        assert!(
            r.warnings[0].contains("q0..q2 are numbered from 0; read as joints 1..3"),
            "{:?}",
            r.warnings
        );
    }

    #[test]
    fn gaps_uneven_groups_repeats_and_no_joints_are_warned_about() {
        let gap = roles_of(&["q1", "q2", "q3", "q5"]);
        assert_eq!(gap.warnings.len(), 1);
        assert!(
            gap.warnings[0]
                .contains("joint_position columns cover joints up to 5 but miss joint(s) 4"),
            "{:?}",
            gap.warnings
        );
        let uneven = roles_of(&["q1", "q2", "tau1"]);
        assert!(
            uneven
                .warnings
                .iter()
                .any(|w| w.contains("2 joint_position, 1 joint_torque")),
            "{:?}",
            uneven.warnings
        );
        let repeat = roles_of(&["q_1", "Q1", "q2"]);
        assert_eq!(repeat.columns[0], (Role::Other, None));
        assert_eq!(repeat.columns[1], (Role::JointPosition, Some(1)));
        assert!(
            repeat.warnings[0]
                .contains("'q_1' would be joint 1's joint_position, which 'Q1' already is"),
            "{:?}",
            repeat.warnings
        );
        let times = roles_of(&["stamp", "time"]);
        assert_eq!(times.columns, vec![(Role::Other, None), (Role::Time, None)]);
        let none = roles_of(&["a", "b", "t"]);
        assert!(
            none.warnings[0].contains("no column is a joint"),
            "{:?}",
            none.warnings
        );
        assert!(
            roles_of(&["t", "q1", "q2", "dq1", "dq2", "x"])
                .warnings
                .is_empty()
        );
    }

    #[test]
    fn an_explicit_role_is_kept_and_wins_a_conflict() {
        let given = [Some((Role::Time, None)), None, Some((Role::Other, None))];
        let r = infer_roles(&["clock", "t", "q1"], &given);
        assert_eq!(
            r.columns,
            vec![(Role::Time, None), (Role::Other, None), (Role::Other, None)]
        );
        // q1 was set to other explicitly, so no joint is left: that is said.
        assert!(
            r.warnings
                .iter()
                .any(|w| w.contains("'t' would be the time column"))
        );
        assert!(
            r.warnings
                .iter()
                .any(|w| w.contains("no column is a joint"))
        );
        let (header, warnings) = DatasetHeader::validate_with_warnings(
            "d",
            "",
            0.0,
            vec![
                RawColumn {
                    name: "angle3".into(),
                    role: Some(Role::JointPosition),
                    joint_index: None,
                },
                raw("q0"),
            ],
        )
        .unwrap();
        assert_eq!(header.columns[0].joint_index, Some(3));
        assert_eq!(header.columns[1].joint_index, Some(1));
        assert_eq!(warnings.len(), 2, "{warnings:?}");
    }

    #[test]
    fn the_stated_rule_names_every_alias_the_code_knows() {
        for (prefix, role) in JOINT_PREFIXES {
            assert!(NAMING_RULE.contains(&format!("{prefix}<i>")), "{prefix}");
            assert!(NAMING_RULE.contains(role.as_str()));
        }
        for alias in ["t, time, timestamp, stamp", "x, y, z, ee_x, ee_y, ee_z"] {
            assert!(NAMING_RULE.contains(alias), "{alias}");
        }
    }

    proptest::proptest! {
        /// The roles of a header do not depend on the order of its columns.
        #[test]
        fn any_permutation_of_the_columns_gives_the_same_roles(
            picks in proptest::collection::vec(0usize..POOL.len(), 1..14),
            seed in 0u64..1_000_000,
        ) {
            let mut names: Vec<&str> = picks.iter().map(|&i| POOL[i]).collect();
            names.sort_unstable();
            names.dedup();
            let before = roles_of(&names);
            let mut order: Vec<usize> = (0..names.len()).collect();
            // A seeded Fisher–Yates shuffle.
            let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            for k in (1..order.len()).rev() {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                order.swap(k, (state >> 33) as usize % (k + 1));
            }
            let permuted: Vec<&str> = order.iter().map(|&i| names[i]).collect();
            let after = roles_of(&permuted);
            for (k, &i) in order.iter().enumerate() {
                proptest::prop_assert_eq!(after.columns[k], before.columns[i], "{}", names[i]);
            }
            let mut w1 = before.warnings.clone();
            let mut w2 = after.warnings.clone();
            w1.sort();
            w2.sort();
            proptest::prop_assert_eq!(w1, w2);
        }
    }

    const POOL: &[&str] = &[
        "t", "time", "Time", "stamp", "q0", "q1", "Q1", "q_1", "q2", "q3", "q5", "dq1", "qd1",
        "dq2", "ddq0", "ddq1", "tau1", "effort_1", "torque2", "x", "y", "ee_z", "other", "a",
    ];

    #[test]
    fn duplicate_empty_and_overlong_column_names_are_rejected() {
        let dup = DatasetHeader::validate("d", "", 0.0, vec![raw("a"), raw("a")]).unwrap_err();
        assert!(
            dup.to_string()
                .contains("header.columns[1].name: duplicate"),
            "{dup}"
        );
        let empty = DatasetHeader::validate("d", "", 0.0, vec![raw("")]).unwrap_err();
        assert!(
            empty.to_string().contains("header.columns[0].name"),
            "{empty}"
        );
        let long = DatasetHeader::validate("d", "", 0.0, vec![raw(&"a".repeat(129))]).unwrap_err();
        assert!(long.to_string().contains("at most 128"), "{long}");
        let none = DatasetHeader::validate("d", "", 0.0, vec![]).unwrap_err();
        assert!(none.to_string().contains("zero columns"), "{none}");
    }

    #[test]
    fn a_joint_role_without_an_index_is_rejected() {
        let col = RawColumn {
            name: "angle".into(),
            role: Some(Role::JointPosition),
            joint_index: None,
        };
        let err = DatasetHeader::validate("d", "", 0.0, vec![col]).unwrap_err();
        assert!(err.to_string().contains("joint_index"), "{err}");
    }

    #[test]
    fn sample_rate_must_be_finite_and_not_negative() {
        for bad in [f64::NAN, -1.0, f64::INFINITY] {
            assert!(DatasetHeader::validate("d", "", bad, vec![raw("a")]).is_err());
        }
    }
}
