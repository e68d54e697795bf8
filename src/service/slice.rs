//! `DatasetService.Slice`: a subset of a stored data set's rows as a new data set (and, for a
//! random split, its complement as a second one). What is selected is [`crate::slice`]; this
//! streams it.
//!
//! Everything checkable is checked before anything is written: the parameters, the id and the
//! tenant, the ranges against the row count, the time column, both names, the size limit and
//! (with a time range, by a first pass over the chunks) that no stage leaves zero rows. Then
//! the chunks are read once more, one at a time, and the chosen rows' bytes are copied
//! unchanged (bit-exact) into one [`UploadWriter`] per output. Memory is a chunk in and what it
//! yields out, whatever the data set's size.
//!
//! Both outputs or neither: each writer publishes only a complete data set and removes its
//! pending rows when dropped unfinished (any error before the end). The two publish one after
//! the other; if the second fails, the first is deleted again before the error is returned.

use super::compute;
use super::convert::dataset_info;
use super::dataset::time_column;
use crate::dataset::{DatasetHeader, RawColumn};
use crate::error::Error;
use crate::ids::DatasetId;
use crate::ingest::UploadWriter;
use crate::proto;
use crate::slice::{Params, RowRange, Selector, Spec, TimeCounter, TimeRange};
use crate::store::{DatasetRecord, Store};
use crate::tenant::Tenant;

/// The request's parameters as a validated [`Spec`].
fn spec_of(request: &proto::SliceRequest) -> Result<Spec, Error> {
    if !request.complement && !request.complement_name.is_empty() {
        return Err(Error::invalid(
            "complement_name",
            "is set but complement is not; set complement to store the complement",
        ));
    }
    Spec::new(Params {
        row_ranges: request
            .row_ranges
            .iter()
            .map(|r| RowRange {
                start: r.start,
                end: r.end,
            })
            .collect(),
        time_range: request.time_range.as_ref().map(|t| TimeRange {
            start: t.start_s,
            end: t.end_s,
        }),
        every: request.every,
        every_offset: request.every_offset,
        fraction: request.fraction,
        seed: request.seed,
        complement: request.complement,
    })
}

/// The header of an output: the source's columns, roles, joint indices and robot under
/// `name` (default `<source name><suffix>`), with `rate`. A bad name is refused under `field`.
/// Every derived data set (slice, resample, resample-common) is headed so.
pub(super) fn header_of(
    record: &DatasetRecord,
    name: &str,
    suffix: &str,
    field: &str,
    rate: f64,
) -> Result<DatasetHeader, Error> {
    let name = if name.is_empty() {
        format!("{}{suffix}", record.name)
    } else {
        name.to_owned()
    };
    let columns = record
        .columns
        .iter()
        .map(|c| RawColumn {
            name: c.name.clone(),
            role: Some(c.role),
            joint_index: c.joint_index,
        })
        .collect();
    DatasetHeader::validate(&name, &record.robot, rate, columns).map_err(|e| match e {
        Error::InvalidArgument { reason, .. } => Error::invalid(field, reason),
        other => other,
    })
}

/// The whole request: validate, count, stream, store both or neither.
pub(super) async fn slice(
    store: &Store,
    tenant: &Tenant,
    max_dataset_bytes: u64,
    request: proto::SliceRequest,
) -> Result<proto::SliceResponse, Error> {
    let spec = spec_of(&request)?;
    let id = DatasetId::parse(&request.id, "id")?;
    let record = store.dataset(tenant, &id).await?;
    let cols = record.cols();
    let time_col = match spec.time_range() {
        Some(_) => Some(time_column(&record, "time_range", "select a time range")?),
        None => None,
    };
    let after_row_ranges = spec.rows_in_ranges(record.rows)?;
    let rate = spec.sample_rate_hz(record.sample_rate_hz);
    let header = header_of(&record, &request.name, "-slice", "name", rate)?;
    let rest_header = spec
        .complement()
        .then(|| {
            header_of(
                &record,
                &request.complement_name,
                "-rest",
                "complement_name",
                rate,
            )
        })
        .transpose()?;
    let chunks = store.dataset_chunks(&id).await?;
    if chunks.iter().map(|c| c.rows).sum::<u64>() != record.rows {
        // Chunks are immutable once published: only a delete since `dataset` changes them.
        return Err(Error::Aborted(format!(
            "data set {id} was deleted during the read"
        )));
    }

    let mut counter = TimeCounter::new(&spec);
    if let Some(time_col) = time_col {
        for chunk in &chunks {
            let (bytes, row_start) = (store.chunk_bytes(&id, chunk.chunk).await?, chunk.row_start);
            counter = compute::try_run("slice", move || {
                counter.count(&bytes, cols, row_start, time_col)?;
                Ok(counter)
            })
            .await?;
        }
    }
    let plan = spec.plan(record.rows, after_row_ranges, &counter)?;
    for (rows, field) in [(plan.keep, "name"), (plan.rest, "complement_name")] {
        let bytes = rows.saturating_mul(cols as u64 * 8);
        if bytes > max_dataset_bytes {
            return Err(Error::ResourceExhausted(format!(
                "{field}: the new data set would hold {bytes} bytes ({rows} rows); the server's \
                 limit is {max_dataset_bytes}"
            )));
        }
    }

    let mut writer = UploadWriter::begin(store.clone(), tenant, header, max_dataset_bytes).await?;
    let mut rest_writer = match rest_header {
        Some(h) => Some(UploadWriter::begin(store.clone(), tenant, h, max_dataset_bytes).await?),
        None => None,
    };
    let mut selector = Selector::new(&spec, &plan);
    for chunk in &chunks {
        let (bytes, row_start) = (store.chunk_bytes(&id, chunk.chunk).await?, chunk.row_start);
        let (s, keep, rest) = compute::try_run("slice", move || {
            let (mut keep, mut rest) = (Vec::new(), Vec::new());
            selector.take(&bytes, cols, row_start, time_col, &mut keep, &mut rest)?;
            Ok((selector, keep, rest))
        })
        .await?;
        selector = s;
        if !keep.is_empty() {
            writer.write(keep.into()).await?;
        }
        if let Some(w) = rest_writer.as_mut()
            && !rest.is_empty()
        {
            w.write(rest.into()).await?;
        }
    }
    if (selector.kept, selector.rested) != (plan.keep, plan.rest) {
        return Err(Error::Internal(format!(
            "data set {id} gave {} and {} rows on the second read where the first counted {} and \
             {}; nothing was stored",
            selector.kept, selector.rested, plan.keep, plan.rest
        )));
    }
    let stored = writer.finish().await?;
    let complement = match rest_writer {
        Some(w) => match w.finish().await {
            Ok(r) => Some(r),
            Err(e) => {
                if let Err(undo) = store.delete_dataset(tenant, &stored.id).await {
                    tracing::error!(id = %stored.id, error = %undo, "could not remove the first half of a failed slice");
                }
                return Err(e);
            }
        },
        None => None,
    };
    tracing::info!(
        %id, new = %stored.id, rows = stored.rows,
        complement = complement.as_ref().map(|c| c.id.to_string()),
        "data set sliced"
    );
    Ok(proto::SliceResponse {
        dataset: Some(dataset_info(&stored)),
        complement: complement.as_ref().map(dataset_info),
        counts: Some(proto::SliceCounts {
            source_rows: plan.source_rows,
            after_row_ranges: plan.after_row_ranges,
            after_time_range: plan.after_time_range,
            after_every: plan.after_every,
        }),
    })
}
