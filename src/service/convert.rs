//! Conversions between protobuf messages and domain types.

use crate::dataset::{ColumnSpec, RawColumn, Role};
use crate::error::{Error, Result};
use crate::proto;
use crate::store::DatasetRecord;

pub fn role_to_proto(role: Role) -> proto::ColumnRole {
    use proto::ColumnRole as P;
    match role {
        Role::Time => P::Time,
        Role::JointPosition => P::JointPosition,
        Role::JointVelocity => P::JointVelocity,
        Role::JointAcceleration => P::JointAcceleration,
        Role::JointTorque => P::JointTorque,
        Role::EndEffectorPosition => P::EndEffectorPosition,
        Role::Other => P::Other,
    }
}

/// `None` for `UNSPECIFIED` (the role is then inferred from the name); an error for a
/// number outside the enum.
pub fn role_from_proto(raw: i32, field: &str) -> Result<Option<Role>> {
    use proto::ColumnRole as P;
    let role = P::try_from(raw).map_err(|_| {
        Error::invalid(
            field,
            format!("unknown role {raw}; expected one of 0..=7 (ColumnRole)"),
        )
    })?;
    Ok(match role {
        P::Unspecified => None,
        P::Time => Some(Role::Time),
        P::JointPosition => Some(Role::JointPosition),
        P::JointVelocity => Some(Role::JointVelocity),
        P::JointAcceleration => Some(Role::JointAcceleration),
        P::JointTorque => Some(Role::JointTorque),
        P::EndEffectorPosition => Some(Role::EndEffectorPosition),
        P::Other => Some(Role::Other),
    })
}

pub fn column_to_proto(column: &ColumnSpec) -> proto::Column {
    proto::Column {
        name: column.name.clone(),
        role: role_to_proto(column.role) as i32,
        joint_index: column.joint_index,
    }
}

pub fn columns_from_proto(columns: Vec<proto::Column>) -> Result<Vec<RawColumn>> {
    columns
        .into_iter()
        .enumerate()
        .map(|(i, c)| {
            Ok(RawColumn {
                role: role_from_proto(c.role, &format!("header.columns[{i}].role"))?,
                name: c.name,
                joint_index: c.joint_index,
            })
        })
        .collect()
}

pub fn dataset_info(record: &DatasetRecord) -> proto::DatasetInfo {
    proto::DatasetInfo {
        id: record.id.to_string(),
        name: record.name.clone(),
        robot: record.robot.clone(),
        sample_rate_hz: record.sample_rate_hz,
        rows: record.rows,
        cols: record.cols() as u32,
        columns: record.columns.iter().map(column_to_proto).collect(),
        byte_size: record.byte_size(),
        sha256: record.sha256.clone(),
        created_at: record.created_at.clone(),
    }
}
