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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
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

/// The naming convention: `t` time, `q<i>` joint position, `dq<i>` velocity, `ddq<i>`
/// acceleration, `tau<i>` torque (i ≥ 1), `x`, `y`, `z` end-effector position; anything
/// else is `other`.
pub fn infer_role(name: &str) -> (Role, Option<u32>) {
    match name {
        "t" => return (Role::Time, None),
        "x" | "y" | "z" => return (Role::EndEffectorPosition, None),
        _ => {}
    }
    for (prefix, role) in [
        ("ddq", Role::JointAcceleration),
        ("dq", Role::JointVelocity),
        ("tau", Role::JointTorque),
        ("q", Role::JointPosition),
    ] {
        if let Some(index) = name.strip_prefix(prefix).and_then(joint_number) {
            return (role, Some(index));
        }
    }
    (Role::Other, None)
}

fn joint_number(digits: &str) -> Option<u32> {
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) || digits.starts_with('0') {
        return None;
    }
    digits.parse().ok().filter(|&i| i >= 1)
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
    /// Validates a header; `field` prefixes are those of the `UploadHeader` message.
    pub fn validate(
        name: &str,
        robot: &str,
        sample_rate_hz: f64,
        columns: Vec<RawColumn>,
    ) -> Result<Self> {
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
        let mut specs = Vec::with_capacity(columns.len());
        for (i, col) in columns.into_iter().enumerate() {
            let field = format!("header.columns[{i}].name");
            check_name(&field, &col.name, MAX_COLUMN_NAME_BYTES, true)?;
            if !seen.insert(col.name.clone()) {
                return Err(Error::invalid(
                    field,
                    format!("duplicate column name '{}'", col.name),
                ));
            }
            let (inferred_role, inferred_index) = infer_role(&col.name);
            let role = col.role.unwrap_or(inferred_role);
            let joint_index = if role.is_joint() {
                let index = col.joint_index.or(inferred_index).ok_or_else(|| {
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
        Ok(DatasetHeader {
            name: name.to_owned(),
            robot: robot.to_owned(),
            sample_rate_hz,
            columns: specs,
        })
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
        assert_eq!(infer_role("t"), (Role::Time, None));
        assert_eq!(infer_role("q3"), (Role::JointPosition, Some(3)));
        assert_eq!(infer_role("dq12"), (Role::JointVelocity, Some(12)));
        assert_eq!(infer_role("ddq1"), (Role::JointAcceleration, Some(1)));
        assert_eq!(infer_role("tau7"), (Role::JointTorque, Some(7)));
        assert_eq!(infer_role("z"), (Role::EndEffectorPosition, None));
        for other in ["q", "q0", "q01", "qx", "time", "X", "tau", "dq-1"] {
            assert_eq!(infer_role(other), (Role::Other, None), "{other}");
        }
    }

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
