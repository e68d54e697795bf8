//! `DatasetService.ResampleCommon`: two data sets onto one time grid over the overlap of their
//! time ranges (DESIGN §2, "Direct correspondence from two sample rates").
//!
//! The handler reads both data sets (a spline is a global fit, so each is held whole, bounded by
//! the server's data-set limit), builds the grid and resamples both on the compute pool, then
//! stores both results. Storing is all or nothing: each store is atomic on its own (the
//! [`UploadWriter`] publishes only a complete data set), and if the second fails the first is
//! deleted again.

use super::convert::dataset_info;
use super::dataset::{read_all, time_column};
use crate::align::{self, AlignError, Grid, Resampled};
use crate::codec::encode_f64s;
use crate::dataset::DatasetHeader;
use crate::error::Error;
use crate::ids::DatasetId;
use crate::ingest::{STORE_CHUNK_BYTES, UploadWriter};
use crate::proto;
use crate::store::{DatasetRecord, Store};
use crate::tenant::Tenant;

/// Fewest grid points accepted: the not-a-knot spline's own minimum, so that the outputs can be
/// resampled again.
const MIN_GRID_POINTS: usize = 4;

/// Which side's rate the grid takes.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Rate {
    Hz(f64),
    First,
    Second,
}

fn rate_from_request(rate_hz: f64, rate_of: &str) -> Result<Rate, Error> {
    let of = match rate_of {
        "" => None,
        "first" => Some(Rate::First),
        "second" => Some(Rate::Second),
        other => {
            return Err(Error::invalid(
                "rate_of",
                format!("must be \"first\" or \"second\", got {other:?}"),
            ));
        }
    };
    match (rate_hz, of) {
        (0.0, None) => Err(Error::invalid(
            "rate_hz",
            "missing: give rate_hz > 0, or rate_of = \"first\" | \"second\"",
        )),
        (r, Some(_)) if r != 0.0 => Err(Error::invalid(
            "rate_hz",
            format!("give rate_hz or rate_of, not both (got rate_hz {r} and rate_of {rate_of:?})"),
        )),
        (_, Some(side)) => Ok(side),
        (r, None) if r.is_finite() && r > 0.0 => Ok(Rate::Hz(r)),
        (r, None) => Err(Error::invalid(
            "rate_hz",
            format!("must be finite and > 0, got {r}"),
        )),
    }
}

/// One side: its record, all its values, where its time is, and the field that names it.
struct Side {
    record: DatasetRecord,
    values: Vec<f64>,
    time_col: usize,
    field: &'static str,
}

impl Side {
    async fn load(
        store: &Store,
        tenant: &Tenant,
        raw_id: &str,
        field: &'static str,
    ) -> Result<Self, Error> {
        let record = store
            .dataset(tenant, &DatasetId::parse(raw_id, field)?)
            .await?;
        let time_col = time_column(&record, field, "resample")?;
        let values = read_all(store, &record).await?;
        Ok(Side {
            record,
            values,
            time_col,
            field,
        })
    }

    fn times(&self) -> Vec<f64> {
        self.values
            .chunks_exact(self.record.cols())
            .map(|r| r[self.time_col])
            .collect()
    }

    /// A core error about this side's data, naming the data set.
    fn error(&self, e: AlignError) -> Error {
        match Error::from(e) {
            Error::InvalidArgument { field, reason } => Error::invalid(
                self.field,
                format!("data set {}: {field}: {reason}", self.record.id),
            ),
            other => other,
        }
    }

    /// The header of this side's resampled copy (same columns and robot, the grid's rate).
    fn header(&self, name: &str, name_field: &str, rate: f64) -> Result<DatasetHeader, Error> {
        super::slice::header_of(&self.record, name, "-common", name_field, rate)
    }
}

/// What the compute job returns.
struct Common {
    start: f64,
    end: f64,
    rate: f64,
    first: Resampled,
    second: Resampled,
}

/// Grid and resampling of both sides; pure computation, run on the compute pool.
fn compute(a: &Side, b: &Side, rate: Rate, max_values: u64) -> Result<Common, Error> {
    let (ta, tb) = (a.times(), b.times());
    let (a0, a1) = align::time_span(&ta).map_err(|e| a.error(e))?;
    let (b0, b1) = align::time_span(&tb).map_err(|e| b.error(e))?;
    let of_side = |s: &Side, t: &[f64]| -> Result<f64, Error> {
        if s.record.sample_rate_hz > 0.0 {
            return Ok(s.record.sample_rate_hz);
        }
        // time_span guarantees at least 4 strictly increasing times.
        let step = align::median_step(t).unwrap_or(f64::NAN);
        let r = 1.0 / step;
        if r.is_finite() && r > 0.0 {
            Ok(r)
        } else {
            Err(Error::invalid(
                "rate_of",
                format!(
                    "data set {} has no sample rate and its median time step {step} gives none",
                    s.record.id
                ),
            ))
        }
    };
    let rate = match rate {
        Rate::Hz(r) => r,
        Rate::First => of_side(a, &ta)?,
        Rate::Second => of_side(b, &tb)?,
    };
    let (start, end) = (a0.max(b0), a1.min(b1));
    let cols = a.record.cols().max(b.record.cols());
    let grid = align::rate_grid(start, end, rate, cols, max_values).map_err(Error::from)?;
    if grid.len() < MIN_GRID_POINTS {
        let why = if start > end {
            "do not overlap".to_string()
        } else {
            format!(
                "overlap on [{start}, {end}] s, which holds {} grid point(s) at {rate} Hz, fewer \
                 than the {MIN_GRID_POINTS} a spline needs",
                grid.len()
            )
        };
        return Err(Error::invalid(
            "second_dataset_id",
            format!(
                "the time ranges of {} [{a0}, {a1}] s and {} [{b0}, {b1}] s {why}; nothing was stored",
                a.record.id, b.record.id
            ),
        ));
    }
    let run = |s: &Side, grid: Vec<f64>| {
        align::resample_limited(
            &s.values,
            s.record.cols(),
            s.time_col,
            &Grid::Times(grid),
            max_values,
        )
        .map_err(|e| s.error(e))
    };
    let first = run(a, grid.clone())?;
    let second = run(b, grid)?;
    Ok(Common {
        start,
        end,
        rate,
        first,
        second,
    })
}

/// Stores row-major `values` under `header`, atomically (published only when complete).
pub(super) async fn store_values(
    store: &Store,
    tenant: &Tenant,
    header: DatasetHeader,
    values: &[f64],
    cols: usize,
    max_dataset_bytes: u64,
) -> Result<DatasetRecord, Error> {
    let mut writer = UploadWriter::begin(store.clone(), tenant, header, max_dataset_bytes).await?;
    let rows_per_block = (STORE_CHUNK_BYTES / (8 * cols.max(1))).max(1);
    for block in values.chunks(rows_per_block * cols.max(1)) {
        writer.write(encode_f64s(block).into()).await?;
    }
    writer.finish().await
}

fn loss(r: &Resampled) -> proto::ResampleLoss {
    proto::ResampleLoss {
        rows_before: r.rows_before as u64,
        rows_after: r.rows_after as u64,
    }
}

/// The whole request: validate, load, compute on the pool, store both or neither.
pub(super) async fn resample_common(
    store: &Store,
    tenant: &Tenant,
    max_dataset_bytes: u64,
    request: proto::ResampleCommonRequest,
) -> Result<proto::ResampleCommonResponse, Error> {
    let rate = rate_from_request(request.rate_hz, &request.rate_of)?;
    // Ids and names are checked before any data is read.
    DatasetId::parse(&request.first_dataset_id, "first_dataset_id")?;
    DatasetId::parse(&request.second_dataset_id, "second_dataset_id")?;
    let a = Side::load(store, tenant, &request.first_dataset_id, "first_dataset_id").await?;
    let b = Side::load(
        store,
        tenant,
        &request.second_dataset_id,
        "second_dataset_id",
    )
    .await?;
    // Validated with a placeholder rate (the real one may come from the data).
    a.header(&request.first_name, "first_name", 0.0)?;
    b.header(&request.second_name, "second_name", 0.0)?;
    let max_values = max_dataset_bytes / 8;
    let (a, b, common) = super::compute::run("resample", move || {
        let (mut a, mut b) = (a, b);
        let common = compute(&a, &b, rate, max_values);
        // The inputs are no longer needed while the outputs are stored.
        (a.values, b.values) = (Vec::new(), Vec::new());
        (a, b, common)
    })
    .await?;
    let common = common?;
    let first = store_values(
        store,
        tenant,
        a.header(&request.first_name, "first_name", common.rate)?,
        &common.first.data,
        common.first.cols,
        max_dataset_bytes,
    )
    .await?;
    let second = match b.header(&request.second_name, "second_name", common.rate) {
        Ok(header) => {
            store_values(
                store,
                tenant,
                header,
                &common.second.data,
                common.second.cols,
                max_dataset_bytes,
            )
            .await
        }
        Err(e) => Err(e),
    };
    let second = match second {
        Ok(s) => s,
        Err(e) => {
            if let Err(undo) = store.delete_dataset(tenant, &first.id).await {
                tracing::error!(id = %first.id, error = %undo, "could not remove the first half of a failed common resample");
            }
            return Err(e);
        }
    };
    tracing::info!(
        first = %a.record.id, second = %b.record.id, rows = first.rows, rate = common.rate,
        "data sets resampled onto a common grid"
    );
    Ok(proto::ResampleCommonResponse {
        first: Some(dataset_info(&first)),
        second: Some(dataset_info(&second)),
        start_s: common.start,
        end_s: common.end,
        rate_hz: common.rate,
        first_loss: Some(loss(&common.first)),
        second_loss: Some(loss(&common.second)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rate_is_rate_hz_or_rate_of_but_never_both_or_neither() {
        assert_eq!(rate_from_request(480.0, "").unwrap(), Rate::Hz(480.0));
        assert_eq!(rate_from_request(0.0, "first").unwrap(), Rate::First);
        assert_eq!(rate_from_request(0.0, "second").unwrap(), Rate::Second);
        for (r, of) in [(0.0, ""), (500.0, "first"), (-1.0, ""), (f64::NAN, "")] {
            match rate_from_request(r, of) {
                Err(Error::InvalidArgument { field, .. }) => assert_eq!(field, "rate_hz"),
                other => panic!("{r} {of}: {other:?}"),
            }
        }
        match rate_from_request(0.0, "third") {
            Err(Error::InvalidArgument { field, .. }) => assert_eq!(field, "rate_of"),
            other => panic!("{other:?}"),
        }
    }
}
