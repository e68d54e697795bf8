//! Conversions between protobuf messages and the service's own types (stored records,
//! column selection, paging). The conversions the clients share live in [`crate::wire`] and
//! are re-exported here.

pub use crate::wire::*;

use crate::dataset::Role;
use crate::error::Error;
use crate::proto;
use crate::store::DatasetRecord;

const DEFAULT_PAGE_SIZE: u32 = 100;
const MAX_PAGE_SIZE: u32 = 1000;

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
        warnings: Vec::new(),
    }
}

/// Resolves a column selection to indices into `record`'s columns (rules in the proto's
/// `ColumnSelection`).
///
/// Empty selection: every column except time. Unknown names, roles that match no column and
/// (for `entries`) a column selected twice are INVALID_ARGUMENT naming them.
pub fn select_columns(
    record: &DatasetRecord,
    selection: Option<&proto::ColumnSelection>,
    field: &str,
) -> Result<Vec<usize>, Error> {
    let empty = proto::ColumnSelection::default();
    let sel = selection.unwrap_or(&empty);
    let ways = [
        !sel.roles.is_empty(),
        !sel.names.is_empty(),
        !sel.entries.is_empty(),
    ];
    if ways.iter().filter(|&&w| w).count() > 1 {
        return Err(Error::invalid(
            field,
            "give entries, roles or names, only one of them",
        ));
    }
    let by_role = |role: Role, what: &str| -> Result<Vec<usize>, Error> {
        let picked: Vec<usize> = (0..record.cols())
            .filter(|&i| record.columns[i].role == role)
            .collect();
        if picked.is_empty() {
            return Err(Error::invalid(
                what,
                format!(
                    "unknown role '{}' for data set {}: it has no column of that role",
                    role.as_str(),
                    record.id
                ),
            ));
        }
        Ok(picked)
    };
    let by_name = |name: &str, what: &str| -> Result<usize, Error> {
        record
            .columns
            .iter()
            .position(|c| c.name == name)
            .ok_or_else(|| {
                Error::invalid(
                    what,
                    format!(
                        "unknown column '{name}': data set {} has no such column",
                        record.id
                    ),
                )
            })
    };
    let picked: Vec<usize> = if !sel.entries.is_empty() {
        let what = format!("{field}.entries");
        let mut picked: Vec<usize> = Vec::new();
        for entry in &sel.entries {
            let entry = entry.trim();
            let more = if record.columns.iter().any(|c| c.name == entry) {
                vec![by_name(entry, &what)?]
            } else if let Some(role) = Role::parse_alias(entry) {
                by_role(role, &what)?
            } else {
                return Err(Error::invalid(
                    what,
                    format!(
                        "'{entry}' is neither a column of data set {} nor a role (q, dq, ddq, \
                         tau, ee or a full role name)",
                        record.id
                    ),
                ));
            };
            for i in more {
                if picked.contains(&i) {
                    return Err(Error::invalid(
                        what,
                        format!(
                            "column '{}' is selected twice (by '{entry}' and an earlier entry)",
                            record.columns[i].name
                        ),
                    ));
                }
                picked.push(i);
            }
        }
        picked
    } else if !sel.names.is_empty() {
        let what = format!("{field}.names");
        sel.names
            .iter()
            .map(|name| by_name(name, &what))
            .collect::<Result<_, _>>()?
    } else if !sel.roles.is_empty() {
        let what = format!("{field}.roles");
        let mut roles = Vec::new();
        for &raw in &sel.roles {
            let role = role_from_proto(raw, &what)?
                .ok_or_else(|| Error::invalid(&what, "COLUMN_ROLE_UNSPECIFIED is not a role"))?;
            by_role(role, &what)?;
            roles.push(role);
        }
        (0..record.cols())
            .filter(|&i| roles.contains(&record.columns[i].role))
            .collect()
    } else {
        (0..record.cols())
            .filter(|&i| record.columns[i].role != Role::Time)
            .collect()
    };
    if picked.is_empty() {
        return Err(Error::invalid(
            field,
            format!("selects no column of data set {}", record.id),
        ));
    }
    Ok(picked)
}

// Paging, shared by every `List`.

/// Checks a requested page size (0 means the default). Shared by every `List`.
pub fn page_size(requested: u32) -> Result<u32, Error> {
    match requested {
        0 => Ok(DEFAULT_PAGE_SIZE),
        n if n <= MAX_PAGE_SIZE => Ok(n),
        n => Err(Error::invalid(
            "page_size",
            format!("{n} is above the maximum of {MAX_PAGE_SIZE}"),
        )),
    }
}
