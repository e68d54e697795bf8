//! `DatasetService.Derive`: velocities and accelerations of position columns by a cubic
//! smoothing spline ([`crate::linalg::smoothing`]), stored as a new data set.
//!
//! The handler validates the request and plans the output columns before reading any data,
//! checks the output against the data-set size limit, reads the data set whole (a spline is a
//! global fit), smooths every selected column on the compute pool, and stores the result
//! through the upload writer, which publishes only a complete data set: on any error nothing
//! is stored.
//!
//! Column rules (also in `dataset.proto`): each selected column y is replaced by its smooth
//! f (unless `keep_recorded_positions`); a joint-position column with joint index i gets
//! `dq<i>` (joint velocity) and `ddq<i>` (joint acceleration), any other column c gets `d<c>`
//! and `dd<c>` (role other); a derived column whose name already exists replaces that column
//! in place, the others are appended (velocities, then accelerations).

use super::convert::dataset_info;
use super::dataset::{read_all, time_column};
use super::resample_common::store_values;
use crate::dataset::{ColumnSpec, DatasetHeader, RawColumn, Role};
use crate::error::Error;
use crate::ids::DatasetId;
use crate::linalg::spline::{CubicSpline, NotAKnot};
use crate::linalg::{Smoother, Smoothing, SmoothingFit};
use crate::proto;
use crate::store::{DatasetRecord, Store};
use crate::tenant::Tenant;
use std::collections::HashMap;

/// Where an output column's values come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Source {
    /// An input column as stored.
    Input(usize),
    /// The smooth f of selected column k (index into the selection).
    Smoothed(usize),
    /// f' of selected column k.
    Velocity(usize),
    /// f'' of selected column k.
    Acceleration(usize),
}

/// One selected column and the names of its derivatives.
#[derive(Debug, Clone, PartialEq)]
struct Selected {
    input: usize,
    velocity: ColumnSpec,
    acceleration: ColumnSpec,
}

/// The output's columns and where each comes from.
#[derive(Debug, Clone, PartialEq)]
struct Plan {
    time_col: usize,
    selected: Vec<Selected>,
    columns: Vec<(ColumnSpec, Source)>,
}

/// The derivative columns of `c`: `dq<i>`/`ddq<i>` for joint positions, `d<c>`/`dd<c>` else.
fn derived_specs(c: &ColumnSpec) -> (ColumnSpec, ColumnSpec) {
    match (c.role, c.joint_index) {
        (Role::JointPosition, Some(i)) => (
            ColumnSpec {
                name: format!("dq{i}"),
                role: Role::JointVelocity,
                joint_index: Some(i),
            },
            ColumnSpec {
                name: format!("ddq{i}"),
                role: Role::JointAcceleration,
                joint_index: Some(i),
            },
        ),
        _ => {
            let other = |name: String| ColumnSpec {
                name,
                role: Role::Other,
                joint_index: None,
            };
            (
                other(format!("d{}", c.name)),
                other(format!("dd{}", c.name)),
            )
        }
    }
}

impl Plan {
    /// Selects `names` (empty: every joint-position column) of `record` and lays out the
    /// output columns (see the module docs).
    fn new(
        record: &DatasetRecord,
        time_col: usize,
        names: &[String],
        keep_recorded: bool,
        drop_others: bool,
    ) -> Result<Plan, Error> {
        let cols = &record.columns;
        let mut inputs: Vec<usize> = if names.is_empty() {
            let all: Vec<usize> = (0..cols.len())
                .filter(|&c| cols[c].role == Role::JointPosition)
                .collect();
            if all.is_empty() {
                return Err(Error::invalid(
                    "columns",
                    format!(
                        "data set {} has no joint-position column; name the columns to derive",
                        record.id
                    ),
                ));
            }
            all
        } else {
            let mut picked = Vec::with_capacity(names.len());
            for (k, name) in names.iter().enumerate() {
                let field = format!("columns[{k}]");
                let c = cols.iter().position(|c| &c.name == name).ok_or_else(|| {
                    let have: Vec<&str> = cols.iter().map(|c| c.name.as_str()).collect();
                    Error::invalid(
                        &field,
                        format!(
                            "data set {} has no column '{name}' (it has {})",
                            record.id,
                            have.join(", ")
                        ),
                    )
                })?;
                if c == time_col {
                    return Err(Error::invalid(
                        field,
                        format!("'{name}' is the time column; it cannot be differentiated"),
                    ));
                }
                if picked.contains(&c) {
                    return Err(Error::invalid(field, format!("'{name}' is listed twice")));
                }
                picked.push(c);
            }
            picked
        };
        inputs.sort_unstable();
        let selected: Vec<Selected> = inputs
            .iter()
            .map(|&input| {
                let (velocity, acceleration) = derived_specs(&cols[input]);
                Selected {
                    input,
                    velocity,
                    acceleration,
                }
            })
            .collect();
        // Every derived name once, and never the name of the time or a selected column.
        let mut seen: HashMap<&str, &str> = HashMap::new();
        for s in &selected {
            for d in [&s.velocity, &s.acceleration] {
                let clash = if d.name == cols[time_col].name {
                    Some("the time column".to_string())
                } else if let Some(o) = selected.iter().find(|o| cols[o.input].name == d.name) {
                    Some(format!("the selected column '{}'", cols[o.input].name))
                } else {
                    seen.insert(&d.name, &cols[s.input].name)
                        .map(|first| format!("the derivative of '{first}'"))
                };
                if let Some(what) = clash {
                    return Err(Error::invalid(
                        "columns",
                        format!(
                            "the derivative '{}' of '{}' would replace {what}",
                            d.name, cols[s.input].name
                        ),
                    ));
                }
            }
        }
        let is_selected = |c: usize| selected.iter().position(|s| s.input == c);
        let mut columns: Vec<(ColumnSpec, Source)> = cols
            .iter()
            .enumerate()
            .filter(|(c, _)| !drop_others || *c == time_col || is_selected(*c).is_some())
            .map(|(c, spec)| {
                let source = match is_selected(c) {
                    Some(k) if !keep_recorded => Source::Smoothed(k),
                    _ => Source::Input(c),
                };
                (spec.clone(), source)
            })
            .collect();
        let mut place = |spec: &ColumnSpec, source: Source| match columns
            .iter_mut()
            .find(|(c, _)| c.name == spec.name)
        {
            Some(slot) => *slot = (spec.clone(), source),
            None => columns.push((spec.clone(), source)),
        };
        for (k, s) in selected.iter().enumerate() {
            place(&s.velocity, Source::Velocity(k));
        }
        for (k, s) in selected.iter().enumerate() {
            place(&s.acceleration, Source::Acceleration(k));
        }
        Ok(Plan {
            time_col,
            selected,
            columns,
        })
    }

    fn raw_columns(&self) -> Vec<RawColumn> {
        self.columns
            .iter()
            .map(|(c, _)| RawColumn {
                name: c.name.clone(),
                role: Some(c.role),
                joint_index: c.joint_index,
            })
            .collect()
    }
}

/// The smoothing rule of a request; `None` is SMOOTHING_METHOD_NONE (interpolation).
fn method_from_request(request: &proto::DeriveRequest) -> Result<Option<Smoothing>, Error> {
    use proto::SmoothingMethod as M;
    let positive = |field: &str, v: f64| {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(Error::invalid(
                field,
                format!("must be finite and > 0, got {v}"),
            ))
        }
    };
    let method = M::try_from(request.method).map_err(|_| {
        Error::invalid(
            "method",
            format!("unknown smoothing method {}", request.method),
        )
    })?;
    let unused = |field: &str, v: f64| {
        if v == 0.0 {
            Ok(())
        } else {
            Err(Error::invalid(
                field,
                format!("is only used with its own method, got {v} with {method:?}"),
            ))
        }
    };
    match method {
        M::Unspecified | M::Gcv | M::None => {
            unused("noise_std", request.noise_std)?;
            unused("smoothing_lambda", request.smoothing_lambda)?;
            Ok((method != M::None).then_some(Smoothing::Gcv))
        }
        M::Noise => {
            unused("smoothing_lambda", request.smoothing_lambda)?;
            Ok(Some(Smoothing::NoiseStd(positive(
                "noise_std",
                request.noise_std,
            )?)))
        }
        M::Lambda => {
            unused("noise_std", request.noise_std)?;
            Ok(Some(Smoothing::Lambda(positive(
                "smoothing_lambda",
                request.smoothing_lambda,
            )?)))
        }
    }
}

/// What the compute job returns: the output rows and each selected column's fit (`None`
/// without smoothing).
struct Derived {
    values: Vec<f64>,
    fits: Vec<Option<SmoothingFit>>,
}

/// f, f', f'' at the knots of one column.
type Curves = (Vec<f64>, Vec<f64>, Vec<f64>);

/// Smooths and differentiates every selected column; pure computation for the compute pool.
fn compute(
    record: &DatasetRecord,
    values: &[f64],
    plan: &Plan,
    smoothing: Option<Smoothing>,
) -> Result<Derived, Error> {
    let cols = record.cols();
    let rows = values.len() / cols.max(1);
    let column = |c: usize| -> Vec<f64> { values.chunks_exact(cols).map(|r| r[c]).collect() };
    let t = column(plan.time_col);
    let id = &record.id;
    let about = |name: &str, e: Error| match e {
        Error::InvalidArgument { field, reason } => {
            Error::invalid(field, format!("data set {id}: {name}{reason}"))
        }
        other => other,
    };
    let time_name = format!("time column '{}': ", record.columns[plan.time_col].name);
    let mut curves: Vec<Curves> = Vec::with_capacity(plan.selected.len());
    let mut fits = Vec::with_capacity(plan.selected.len());
    match smoothing {
        None => {
            let system = NotAKnot::new(&t).map_err(|e| about(&time_name, e.into()))?;
            for s in &plan.selected {
                let y = column(s.input);
                let name = format!("column '{}': ", record.columns[s.input].name);
                if let Some((i, v)) = y.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                    return Err(about(
                        &name,
                        Error::invalid("data", format!("row {i} is {v}, not finite")),
                    ));
                }
                let spline = CubicSpline::on(system.clone(), &y)
                    .map_err(|e| Error::Internal(e.to_string()))?;
                let mut c: Curves = (Vec::new(), Vec::new(), Vec::new());
                for &ti in &t {
                    let (v, d, dd) = spline.derivatives(ti);
                    c.0.push(v);
                    c.1.push(d);
                    c.2.push(dd);
                }
                if c.0.iter().chain(&c.1).chain(&c.2).any(|v| !v.is_finite()) {
                    return Err(about(
                        &name,
                        Error::invalid(
                            "data",
                            "the interpolating spline is not finite (values too large for \
                             their time steps)",
                        ),
                    ));
                }
                curves.push(c);
                fits.push(None);
            }
        }
        Some(smoothing) => {
            let smoother = Smoother::new(&t, None).map_err(|e| about(&time_name, e.into()))?;
            for s in &plan.selected {
                let name = format!("column '{}': ", record.columns[s.input].name);
                let spline = smoother
                    .fit(&column(s.input), smoothing)
                    .map_err(|e| about(&name, e.into()))?;
                let k = spline.at_knots();
                curves.push((k.value, k.first, k.second));
                fits.push(Some(spline.fit_info().clone()));
            }
        }
    }
    let width = plan.columns.len();
    let mut out = Vec::with_capacity(rows * width);
    for r in 0..rows {
        for (_, source) in &plan.columns {
            out.push(match *source {
                Source::Input(c) => values[r * cols + c],
                Source::Smoothed(k) => curves[k].0[r],
                Source::Velocity(k) => curves[k].1[r],
                Source::Acceleration(k) => curves[k].2[r],
            });
        }
    }
    Ok(Derived { values: out, fits })
}

fn column_report(
    plan: &Plan,
    record: &DatasetRecord,
    derived: &Derived,
) -> Vec<proto::ColumnSmoothing> {
    let rows = record.rows as f64;
    plan.selected
        .iter()
        .zip(&derived.fits)
        .map(|(s, fit)| proto::ColumnSmoothing {
            column: record.columns[s.input].name.clone(),
            velocity_column: s.velocity.name.clone(),
            acceleration_column: s.acceleration.name.clone(),
            smoothing_lambda: fit.as_ref().map_or(0.0, |f| f.lambda),
            gcv_score: fit.as_ref().map(|f| f.gcv),
            degrees_of_freedom: fit.as_ref().map_or(rows, |f| f.dof),
            residual_std: fit.as_ref().map(|f| f.residual_std),
            rms_residual: fit.as_ref().map_or(0.0, |f| f.rms_residual),
            at_search_bound: fit.as_ref().is_some_and(|f| f.at_search_bound),
        })
        .collect()
}

/// The whole request: validate and plan, check the limit, load, compute on the pool, store.
pub(super) async fn derive(
    store: &Store,
    tenant: &Tenant,
    max_dataset_bytes: u64,
    request: proto::DeriveRequest,
) -> Result<proto::DeriveResponse, Error> {
    let id = DatasetId::parse(&request.id, "id")?;
    let smoothing = method_from_request(&request)?;
    let record = store.dataset(tenant, &id).await?;
    let time_col = time_column(&record, "id", "derive")?;
    let plan = Plan::new(
        &record,
        time_col,
        &request.columns,
        // the interpolant passes through the rows: keep them bit for bit
        request.keep_recorded_positions || smoothing.is_none(),
        request.drop_other_columns,
    )?;
    let name = if request.name.is_empty() {
        format!("{}-derived", record.name)
    } else {
        request.name
    };
    let header = DatasetHeader::validate(
        &name,
        &record.robot,
        record.sample_rate_hz,
        plan.raw_columns(),
    )
    .map_err(|e| match e {
        Error::InvalidArgument { field, reason } if field == "header.name" => {
            Error::invalid("name", reason)
        }
        Error::InvalidArgument { reason, .. } => Error::invalid("columns", reason),
        other => other,
    })?;
    let width = plan.columns.len();
    let bytes = record.rows.saturating_mul(width as u64).saturating_mul(8);
    if bytes > max_dataset_bytes {
        return Err(Error::ResourceExhausted(format!(
            "the derived data set would hold {} rows × {width} columns ({bytes} bytes), above \
             the server's limit of {max_dataset_bytes} bytes; select fewer columns or use \
             drop_other_columns",
            record.rows
        )));
    }
    let values = read_all(store, &record).await?;
    let (record, plan, derived) = super::compute::run("derive", move || {
        let derived = compute(&record, &values, &plan, smoothing);
        (record, plan, derived)
    })
    .await?;
    let derived = derived?;
    let stored = store_values(
        store,
        tenant,
        header,
        &derived.values,
        width,
        max_dataset_bytes,
    )
    .await?;
    tracing::info!(%id, new = %stored.id, columns = plan.selected.len(), "data set derived");
    Ok(proto::DeriveResponse {
        dataset: Some(dataset_info(&stored)),
        columns: column_report(&plan, &record, &derived),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(names: &[&str]) -> DatasetRecord {
        DatasetRecord {
            id: DatasetId::parse("ds_0123456789abcdef0123456789", "id").unwrap(),
            name: "rec".into(),
            robot: "wam".into(),
            sample_rate_hz: 500.0,
            rows: 10,
            columns: names.iter().map(|n| ColumnSpec::from_name(n)).collect(),
            sha256: String::new(),
            created_at: String::new(),
        }
    }

    fn names(plan: &Plan) -> Vec<&str> {
        plan.columns.iter().map(|(c, _)| c.name.as_str()).collect()
    }

    fn field_of(e: Error) -> String {
        match e {
            Error::InvalidArgument { field, .. } => field,
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn derived_columns_replace_same_named_ones_in_place_and_the_rest_are_appended() {
        let r = record(&["t", "q1", "q2", "dq1", "ddq1", "tau1", "x"]);
        let plan = Plan::new(&r, 0, &[], false, false).unwrap();
        assert_eq!(
            names(&plan),
            ["t", "q1", "q2", "dq1", "ddq1", "tau1", "x", "dq2", "ddq2"]
        );
        let sources: Vec<Source> = plan.columns.iter().map(|(_, s)| *s).collect();
        use Source::*;
        assert_eq!(
            sources,
            [
                Input(0),
                Smoothed(0),
                Smoothed(1),
                Velocity(0),
                Acceleration(0),
                Input(5),
                Input(6),
                Velocity(1),
                Acceleration(1)
            ]
        );
        assert_eq!(plan.columns[7].0.role, Role::JointVelocity);
        assert_eq!(plan.columns[8].0.joint_index, Some(2));
        // kept as recorded, only the derived ones, and a non-joint column
        let plan = Plan::new(&r, 0, &["x".into(), "q2".into()], true, true).unwrap();
        assert_eq!(names(&plan), ["t", "q2", "x", "dq2", "dx", "ddq2", "ddx"]);
        assert_eq!(plan.columns[1].1, Source::Input(2));
        assert_eq!(plan.columns[4].0.role, Role::Other);
    }

    #[test]
    fn bad_selections_name_the_field() {
        let r = record(&["t", "q1", "dq1", "tau1"]);
        let err = |cols: &[&str]| {
            let cols: Vec<String> = cols.iter().map(|s| s.to_string()).collect();
            Plan::new(&r, 0, &cols, false, false).unwrap_err()
        };
        assert_eq!(field_of(err(&["q1", "q7"])), "columns[1]");
        assert_eq!(field_of(err(&["t"])), "columns[0]");
        assert_eq!(field_of(err(&["q1", "q1"])), "columns[1]");
        // the derivative of dq1 (named d-dq1 = "ddq1") is fine, but q1's own "dq1" would
        // replace the selected dq1
        let e = err(&["q1", "dq1"]);
        assert!(
            e.to_string()
                .contains("would replace the selected column 'dq1'"),
            "{e}"
        );
        let none = record(&["t", "tau1"]);
        assert_eq!(
            field_of(Plan::new(&none, 0, &[], false, false).unwrap_err()),
            "columns"
        );
    }

    #[test]
    fn the_smoothing_fields_must_fit_the_method() {
        use proto::SmoothingMethod as M;
        let req = |method: M, noise_std: f64, smoothing_lambda: f64| proto::DeriveRequest {
            method: method as i32,
            noise_std,
            smoothing_lambda,
            ..Default::default()
        };
        assert_eq!(
            method_from_request(&req(M::Unspecified, 0.0, 0.0)).unwrap(),
            Some(Smoothing::Gcv)
        );
        assert_eq!(method_from_request(&req(M::None, 0.0, 0.0)).unwrap(), None);
        assert_eq!(
            method_from_request(&req(M::Noise, 1e-4, 0.0)).unwrap(),
            Some(Smoothing::NoiseStd(1e-4))
        );
        assert_eq!(
            method_from_request(&req(M::Lambda, 0.0, 2.0)).unwrap(),
            Some(Smoothing::Lambda(2.0))
        );
        for (r, field) in [
            (req(M::Noise, 0.0, 0.0), "noise_std"),
            (req(M::Lambda, 0.0, f64::NAN), "smoothing_lambda"),
            (req(M::Gcv, 1e-3, 0.0), "noise_std"),
            (req(M::Noise, 1e-3, 1.0), "smoothing_lambda"),
        ] {
            assert_eq!(field_of(method_from_request(&r).unwrap_err()), field);
        }
        let mut unknown = req(M::Gcv, 0.0, 0.0);
        unknown.method = 99;
        assert_eq!(
            field_of(method_from_request(&unknown).unwrap_err()),
            "method"
        );
    }
}
