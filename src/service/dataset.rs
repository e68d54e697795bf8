//! `mantra.v1.DatasetService`: thin handlers over the store and the upload writer.

use super::compute;
use super::convert::{columns_from_proto, dataset_info, page_size};
use crate::align::{Grid, resample_limited};
use crate::auth::caller_of;
use crate::codec::{decode_f64s, encode_f64s};
use crate::dataset::{DatasetHeader, Role};
use crate::error::Error;
use crate::ids::DatasetId;
use crate::ingest::STORE_CHUNK_BYTES;
use crate::ingest::UploadWriter;
use crate::proto::{self, upload_request::Kind};
use crate::store::DatasetRecord;
use crate::store::Store;
use std::pin::Pin;
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

/// The data-set service.
#[derive(Clone)]
pub struct DatasetService {
    store: Store,
    max_dataset_bytes: u64,
}

impl DatasetService {
    pub fn new(store: Store, max_dataset_bytes: u64) -> Self {
        DatasetService {
            store,
            max_dataset_bytes,
        }
    }
}

/// Every value of a data set, row-major. Resampling needs them all (a spline is a global
/// fit), so this is bounded by the server's data-set size limit.
pub(super) async fn read_all(store: &Store, record: &DatasetRecord) -> Result<Vec<f64>, Error> {
    let mut values = Vec::with_capacity((record.rows as usize).saturating_mul(record.cols()));
    for chunk in store.dataset_chunks(&record.id).await? {
        values.extend(decode_f64s(
            &store.chunk_bytes(&record.id, chunk.chunk).await?,
        )?);
    }
    Ok(values)
}

/// The index of `record`'s time column; without one, INVALID_ARGUMENT on `field` saying that
/// the operation `purpose` (e.g. "resample") needs it.
pub(super) fn time_column(
    record: &DatasetRecord,
    field: &str,
    purpose: &str,
) -> Result<usize, Error> {
    record
        .columns
        .iter()
        .position(|c| c.role == Role::Time)
        .ok_or_else(|| {
            Error::invalid(
                field,
                format!(
                    "data set {} has no time column (role time, e.g. named 't'); cannot {purpose}",
                    record.id
                ),
            )
        })
}

type DownloadStream =
    Pin<Box<dyn Stream<Item = Result<proto::DownloadDatasetResponse, Status>> + Send>>;

#[tonic::async_trait]
impl proto::dataset_service_server::DatasetService for DatasetService {
    async fn upload(
        &self,
        request: Request<Streaming<proto::UploadRequest>>,
    ) -> Result<Response<proto::DatasetInfo>, Status> {
        let caller = caller_of(&request)?;
        let mut stream = request.into_inner();
        let header = match stream.message().await?.and_then(|m| m.kind) {
            Some(Kind::Header(h)) => h,
            Some(Kind::Data(_)) => {
                return Err(Error::invalid(
                    "data",
                    "a data chunk arrived before the header; send the header first",
                )
                .into());
            }
            None => {
                return Err(Error::invalid(
                    "header",
                    "missing; the first message of an upload must be a header",
                )
                .into());
            }
        };
        let (header, warnings) = DatasetHeader::validate_with_warnings(
            &header.name,
            &header.robot,
            header.sample_rate_hz,
            columns_from_proto(header.columns)?,
        )?;
        let mut writer = UploadWriter::begin(
            self.store.clone(),
            &caller.tenant,
            header,
            self.max_dataset_bytes,
        )
        .await?;
        while let Some(message) = stream.message().await? {
            match message.kind {
                Some(Kind::Data(bytes)) => writer.write(bytes).await?,
                Some(Kind::Header(_)) => {
                    return Err(
                        Error::invalid("header", "repeated; send exactly one header").into(),
                    );
                }
                None => {
                    return Err(Error::invalid(
                        "kind",
                        "empty message: the client abandoned the upload; nothing was stored",
                    )
                    .into());
                }
            }
        }
        let record = writer.finish().await?;
        tracing::info!(id = %record.id, rows = record.rows, cols = record.cols(), warnings = warnings.len(), "data set uploaded");
        Ok(Response::new(proto::DatasetInfo {
            warnings,
            ..dataset_info(&record)
        }))
    }

    async fn get(
        &self,
        request: Request<proto::GetDatasetRequest>,
    ) -> Result<Response<proto::DatasetInfo>, Status> {
        let caller = caller_of(&request)?;
        let id = DatasetId::parse(&request.get_ref().id, "id")?;
        let record = self.store.dataset(&caller.tenant, &id).await?;
        Ok(Response::new(dataset_info(&record)))
    }

    async fn list(
        &self,
        request: Request<proto::ListDatasetsRequest>,
    ) -> Result<Response<proto::ListDatasetsResponse>, Status> {
        let caller = caller_of(&request)?;
        let request = request.into_inner();
        let page_size = page_size(request.page_size)?;
        let after = self
            .store
            .parse_page_token(&caller.tenant, "datasets", &request.page_token)?;
        let (records, last) = self
            .store
            .list_datasets(&caller.tenant, after, page_size)
            .await?;
        Ok(Response::new(proto::ListDatasetsResponse {
            datasets: records.iter().map(dataset_info).collect(),
            next_page_token: last
                .map(|seq| self.store.page_token(&caller.tenant, "datasets", seq))
                .unwrap_or_default(),
        }))
    }

    /// Every value of a data set, row-major. Resampling needs them all (a spline is a global
    /// fit), so this is bounded by the server's data-set size limit.
    type DownloadStream = DownloadStream;

    async fn download(
        &self,
        request: Request<proto::DownloadDatasetRequest>,
    ) -> Result<Response<Self::DownloadStream>, Status> {
        let caller = caller_of(&request)?;
        let id = DatasetId::parse(&request.get_ref().id, "id")?;
        let record = self.store.dataset(&caller.tenant, &id).await?;
        let chunks = self.store.dataset_chunks(&id).await?;
        let store = self.store.clone();
        let piece = super::stream_piece_bytes(record.cols());
        let (tx, rx) = mpsc::channel(8);
        tokio::spawn(async move {
            let mut info = Some(dataset_info(&record));
            for chunk in chunks {
                let data = match store.chunk_bytes(&id, chunk.chunk).await {
                    Ok(data) => bytes::Bytes::from(data),
                    Err(e) => {
                        let _ = tx.send(Err(Status::from(e))).await;
                        return; // the data set was deleted meanwhile
                    }
                };
                // Slices of the one buffer, no copies.
                for start in (0..data.len()).step_by(piece) {
                    let message = proto::DownloadDatasetResponse {
                        info: info.take(),
                        data: data.slice(start..(start + piece).min(data.len())),
                    };
                    if tx.send(Ok(message)).await.is_err() {
                        return; // the client went away
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn resample(
        &self,
        request: Request<proto::ResampleDatasetRequest>,
    ) -> Result<Response<proto::ResampleResponse>, Status> {
        use proto::resample_dataset_request::Grid as G;
        let caller = caller_of(&request)?;
        let request = request.into_inner();
        let id = DatasetId::parse(&request.id, "id")?;
        let record = self.store.dataset(&caller.tenant, &id).await?;
        let time_col = time_column(&record, "id", "resample")?;
        let (grid, rate) = match request.grid {
            Some(G::RateHz(r)) => {
                if !(r.is_finite() && r > 0.0) {
                    return Err(Error::invalid("rate_hz", format!("must be > 0, got {r}")).into());
                }
                (Grid::Rate(r), r)
            }
            Some(G::LikeDatasetId(raw)) => {
                let like = self
                    .store
                    .dataset(&caller.tenant, &DatasetId::parse(&raw, "like_dataset_id")?)
                    .await?;
                let col = time_column(&like, "like_dataset_id", "resample")?;
                let values = read_all(&self.store, &like).await?;
                let times = values.chunks_exact(like.cols()).map(|r| r[col]).collect();
                (Grid::Times(times), like.sample_rate_hz)
            }
            None => {
                return Err(Error::invalid("grid", "give rate_hz or like_dataset_id").into());
            }
        };
        let header = super::slice::header_of(&record, &request.name, "-resampled", "name", rate)?;
        let cols = record.cols();
        // The output may hold at most what a stored data set may (8 bytes a value).
        let max_values = self.max_dataset_bytes / 8;
        let (store, handle) = (self.store.clone(), tokio::runtime::Handle::current());
        // Reading, the spline and encoding are O(N·D) work: off the runtime, on the compute pool.
        let (blocks, out) = compute::try_run("resample", move || {
            let data = handle.block_on(read_all(&store, &record))?;
            let out = resample_limited(&data, cols, time_col, &grid, max_values)?;
            drop(data);
            let rows_per_block = (STORE_CHUNK_BYTES / (8 * cols)).max(1);
            let blocks: Vec<Vec<u8>> = out
                .data
                .chunks(rows_per_block * cols)
                .map(encode_f64s)
                .collect();
            // The counts travel back; the values are in the blocks.
            let counts = crate::align::Resampled {
                data: Vec::new(),
                ..out
            };
            Ok((blocks, counts))
        })
        .await?;
        let mut writer = UploadWriter::begin(
            self.store.clone(),
            &caller.tenant,
            header,
            self.max_dataset_bytes,
        )
        .await?;
        for block in blocks {
            writer.write(block.into()).await?;
        }
        let stored = writer.finish().await?;
        tracing::info!(%id, new = %stored.id, rows = stored.rows, clipped = out.clipped, "data set resampled");
        Ok(Response::new(proto::ResampleResponse {
            dataset: Some(dataset_info(&stored)),
            loss: Some(proto::ResampleLoss {
                rows_before: out.rows_before as u64,
                rows_after: out.rows_after as u64,
            }),
            clipped_grid_points: out.clipped as u64,
        }))
    }

    async fn resample_common(
        &self,
        request: Request<proto::ResampleCommonRequest>,
    ) -> Result<Response<proto::ResampleCommonResponse>, Status> {
        let caller = caller_of(&request)?;
        let reply = super::resample_common::resample_common(
            &self.store,
            &caller.tenant,
            self.max_dataset_bytes,
            request.into_inner(),
        )
        .await?;
        Ok(Response::new(reply))
    }

    async fn derive(
        &self,
        request: Request<proto::DeriveRequest>,
    ) -> Result<Response<proto::DeriveResponse>, Status> {
        let caller = caller_of(&request)?;
        let reply = super::derive::derive(
            &self.store,
            &caller.tenant,
            self.max_dataset_bytes,
            request.into_inner(),
        )
        .await?;
        Ok(Response::new(reply))
    }

    async fn slice(
        &self,
        request: Request<proto::SliceRequest>,
    ) -> Result<Response<proto::SliceResponse>, Status> {
        let caller = caller_of(&request)?;
        let reply = super::slice::slice(
            &self.store,
            &caller.tenant,
            self.max_dataset_bytes,
            request.into_inner(),
        )
        .await?;
        Ok(Response::new(reply))
    }

    async fn delete(
        &self,
        request: Request<proto::DeleteDatasetRequest>,
    ) -> Result<Response<proto::DeleteDatasetResponse>, Status> {
        let caller = caller_of(&request)?;
        let id = DatasetId::parse(&request.get_ref().id, "id")?;
        self.store.delete_dataset(&caller.tenant, &id).await?;
        tracing::info!(%id, "data set deleted");
        Ok(Response::new(proto::DeleteDatasetResponse {}))
    }
}
