//! Bounds and solver reports of constrained alignments: request → core, core → proto.
//!
//! Bounds come from three places, merged per target column with a fixed precedence: the
//! target data's range with a margin (lowest), a robot's joint limits, then the user's
//! explicit bounds (highest). Everything a client can get wrong is INVALID_ARGUMENT naming
//! the field.

use crate::align::{ColumnBound, RowSource, SolverReport, target_range_bounds};
use crate::dataset::{ColumnSpec, Role};
use crate::error::Error;
use crate::proto;

/// Where a bound came from (stored with the model).
#[derive(Debug, Clone, PartialEq)]
pub struct Origin(pub String);

/// The bounds known before reading data, and whether to add the target's range.
#[derive(Debug, Clone, PartialEq)]
pub struct BoundPlan {
    /// Robot limits then user bounds, already merged (user wins).
    pub fixed: Vec<(ColumnBound, Origin)>,
    pub margin: Option<f64>,
    pub robot: String,
}

impl BoundPlan {
    pub fn is_empty(&self) -> bool {
        self.fixed.is_empty() && self.margin.is_none()
    }

    /// The effective bounds, reading `target` once if a margin was requested.
    pub fn resolve(
        &self,
        target: &dyn RowSource,
        names: &[String],
    ) -> crate::align::Result<Vec<(ColumnBound, Origin)>> {
        let mut out: Vec<(ColumnBound, Origin)> = match self.margin {
            Some(m) => target_range_bounds(target, names, m)?
                .into_iter()
                .map(|b| (b, Origin("target_range".into())))
                .collect(),
            None => Vec::new(),
        };
        for (b, o) in &self.fixed {
            merge(&mut out, b.clone(), o.clone());
        }
        out.sort_by_key(|(b, _)| b.column);
        Ok(out)
    }
}

fn merge(into: &mut Vec<(ColumnBound, Origin)>, b: ColumnBound, o: Origin) {
    match into.iter_mut().find(|(x, _)| x.column == b.column) {
        Some(slot) => *slot = (b, o),
        None => into.push((b, o)),
    }
}

/// The robot's joint limits `(lower, upper)`, by name.
fn robot_limits(name: &str) -> Option<(Vec<f64>, Vec<f64>)> {
    let chain = match name {
        "wam" => crate::robot::wam(),
        "master" => crate::robot::master(),
        _ => return None,
    };
    Some((chain.lower_limits(), chain.upper_limits()))
}

/// Validates the request's bound fields against the selected target columns.
pub fn plan(req: &proto::FitAlignmentRequest, target: &[ColumnSpec]) -> Result<BoundPlan, Error> {
    let names: Vec<&str> = target.iter().map(|c| c.name.as_str()).collect();
    let mut fixed: Vec<(ColumnBound, Origin)> = Vec::new();
    let robot = req.bounds_from_robot.trim().to_string();
    if !robot.is_empty() {
        let (lo, hi) = robot_limits(&robot).ok_or_else(|| {
            Error::invalid(
                "bounds_from_robot",
                format!("unknown robot '{robot}': choose wam or master"),
            )
        })?;
        for (k, c) in target.iter().enumerate() {
            if c.role != Role::JointPosition {
                continue;
            }
            let Some(i) = c.joint_index.map(|i| i as usize) else {
                continue;
            };
            if i == 0 || i > lo.len() {
                return Err(Error::invalid(
                    "bounds_from_robot",
                    format!(
                        "target column '{}' is joint {i}, but {robot} has {} joints",
                        c.name,
                        lo.len()
                    ),
                ));
            }
            fixed.push((
                ColumnBound {
                    column: k,
                    name: c.name.clone(),
                    lo: lo[i - 1],
                    hi: hi[i - 1],
                },
                Origin(format!("robot:{robot}")),
            ));
        }
        if fixed.is_empty() {
            return Err(Error::invalid(
                "bounds_from_robot",
                "the selected target columns include no joint position (q1, q2, …) to bound",
            ));
        }
    }
    let mut seen = std::collections::HashSet::new();
    for b in &req.bounds {
        let column = names.iter().position(|n| *n == b.column).ok_or_else(|| {
            Error::invalid(
                "bounds",
                format!(
                    "unknown column '{}': not among the selected target columns ({})",
                    b.column,
                    names.join(", ")
                ),
            )
        })?;
        if !seen.insert(column) {
            return Err(Error::invalid(
                "bounds",
                format!("column '{}' is bounded twice", b.column),
            ));
        }
        if !(b.lo.is_finite() && b.hi.is_finite()) {
            return Err(Error::invalid(
                "bounds",
                format!(
                    "'{}': bounds must be finite, got {}:{}",
                    b.column, b.lo, b.hi
                ),
            ));
        }
        if !(b.hi - b.lo).is_finite() {
            return Err(Error::invalid(
                "bounds",
                format!(
                    "'{}': the range {:?}:{:?} is wider than a float holds; give bounds that \
                     constrain something",
                    b.column, b.lo, b.hi
                ),
            ));
        }
        if b.lo >= b.hi {
            return Err(Error::invalid(
                "bounds",
                format!(
                    "'{}': lo must be less than hi, got {}:{}",
                    b.column, b.lo, b.hi
                ),
            ));
        }
        merge(
            &mut fixed,
            ColumnBound {
                column,
                name: b.column.clone(),
                lo: b.lo,
                hi: b.hi,
            },
            Origin("user".into()),
        );
    }
    // The margin widens each target column's range by that many ranges on each side; past a
    // million it constrains nothing, and near f64's range the bounds overflow.
    if let Some(m) = req.bounds_from_target_margin
        && !(m.is_finite() && (0.0..=1e6).contains(&m))
    {
        return Err(Error::invalid(
            "bounds_from_target_margin",
            format!("must be in [0, 1e6], got {m}"),
        ));
    }
    Ok(BoundPlan {
        fixed,
        margin: req.bounds_from_target_margin,
        robot,
    })
}

pub fn bound_to_proto((b, o): &(ColumnBound, Origin)) -> proto::ColumnBound {
    proto::ColumnBound {
        column: b.name.clone(),
        lo: b.lo,
        hi: b.hi,
        origin: o.0.clone(),
    }
}

pub fn report_to_proto(r: &SolverReport) -> proto::SolverReport {
    proto::SolverReport {
        status: r.status.name().into(),
        iterations: r.iterations,
        objective: r.objective,
        unconstrained_objective: r.unconstrained_objective,
        max_violation: r.max_violation,
        solve_ms: r.solve_ms,
        constraints: r.constraints as u32,
        rounds: r.rounds as u32,
        rows_checked: r.rows_checked,
        variables: r.variables as u32,
        zeros: r.zeros as u32,
    }
}
