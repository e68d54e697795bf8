//! The experiments' gRPC client: thin calls over one channel, with matrices moved as
//! little-endian f64 bytes exactly as any remote client (a notebook, a control PC) moves them.

use crate::codec::{decode_f64s, encode_f64s};
use crate::dataset::ColumnSpec;
use crate::ingest::STORE_CHUNK_BYTES;
use crate::proto::{
    self, alignment_service_client::AlignmentServiceClient,
    dataset_service_client::DatasetServiceClient, model_service_client::ModelServiceClient,
    upload_request::Kind,
};
use crate::robot::Recording;
use crate::transport::ClientChannel;
use crate::transport::MAX_MESSAGE_BYTES;
use crate::wire::column_to_proto;
use std::fmt;
use tonic::Status;

/// Why an experiment step failed: the server refused a call, or its answer was unusable.
#[derive(Debug)]
pub enum ExperimentError {
    Status(Status),
    Invalid(String),
    /// The run's [`crate::work::Work`] was cancelled (a cancelled job).
    Cancelled,
}

impl fmt::Display for ExperimentError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ExperimentError::Status(s) => write!(f, "{:?}: {}", s.code(), s.message()),
            ExperimentError::Invalid(m) => f.write_str(m),
            ExperimentError::Cancelled => f.write_str("cancelled"),
        }
    }
}

impl std::error::Error for ExperimentError {}

impl From<Status> for ExperimentError {
    fn from(s: Status) -> Self {
        ExperimentError::Status(s)
    }
}

impl From<crate::error::Error> for ExperimentError {
    fn from(e: crate::error::Error) -> Self {
        ExperimentError::Invalid(format!("the server sent bad matrix bytes: {e}"))
    }
}

pub type Result<T, E = ExperimentError> = std::result::Result<T, E>;

/// Row-major rows with their column names.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    pub columns: Vec<String>,
    pub data: Vec<f64>,
}

impl Table {
    pub fn cols(&self) -> usize {
        self.columns.len()
    }

    pub fn rows(&self) -> usize {
        self.data.len() / self.cols().max(1)
    }

    /// The index of column `name`.
    pub fn index(&self, name: &str) -> Result<usize> {
        self.columns.iter().position(|c| c == name).ok_or_else(|| {
            ExperimentError::Invalid(format!(
                "no column '{name}' among {}",
                self.columns.join(", ")
            ))
        })
    }

    /// Column `name` as a vector.
    pub fn column(&self, name: &str) -> Result<Vec<f64>> {
        let c = self.index(name)?;
        Ok(self.data.chunks_exact(self.cols()).map(|r| r[c]).collect())
    }

    /// The rows restricted to `names`, in that order.
    pub fn select(&self, names: &[String]) -> Result<Table> {
        let idx: Vec<usize> = names.iter().map(|n| self.index(n)).collect::<Result<_>>()?;
        let data = self
            .data
            .chunks_exact(self.cols())
            .flat_map(|r| idx.iter().map(move |&i| r[i]))
            .collect();
        Ok(Table {
            columns: names.to_vec(),
            data,
        })
    }
}

impl From<&Recording> for Table {
    fn from(r: &Recording) -> Self {
        Table {
            columns: r.columns.clone(),
            data: r.data.clone(),
        }
    }
}

/// One channel to the server, with a client per service.
#[derive(Clone)]
pub struct Client {
    channel: ClientChannel,
}

impl Client {
    pub fn new(channel: ClientChannel) -> Self {
        Client { channel }
    }

    pub fn channel(&self) -> ClientChannel {
        self.channel.clone()
    }

    fn datasets(&self) -> DatasetServiceClient<ClientChannel> {
        DatasetServiceClient::new(self.channel.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }

    pub fn alignments(&self) -> AlignmentServiceClient<ClientChannel> {
        AlignmentServiceClient::new(self.channel.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }

    pub fn models(&self) -> ModelServiceClient<ClientChannel> {
        ModelServiceClient::new(self.channel.clone())
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }

    /// Uploads `table` as a data set (roles inferred from the column names).
    pub async fn upload(
        &self,
        name: &str,
        robot: &str,
        sample_rate_hz: f64,
        table: &Table,
    ) -> Result<proto::DatasetInfo> {
        let header = proto::UploadHeader {
            name: name.into(),
            robot: robot.into(),
            sample_rate_hz,
            columns: table
                .columns
                .iter()
                .map(|n| column_to_proto(&ColumnSpec::from_name(n)))
                .collect(),
        };
        let rows_per_chunk = (STORE_CHUNK_BYTES / (8 * table.cols().max(1))).max(1);
        let mut messages = vec![proto::UploadRequest {
            kind: Some(Kind::Header(header)),
        }];
        for chunk in table.data.chunks(rows_per_chunk * table.cols().max(1)) {
            messages.push(proto::UploadRequest {
                kind: Some(Kind::Data(encode_f64s(chunk).into())),
            });
        }
        let info = self
            .datasets()
            .upload(tokio_stream::iter(messages))
            .await?
            .into_inner();
        Ok(info)
    }

    /// Every row of a stored data set.
    pub async fn download(&self, id: &str) -> Result<Table> {
        let mut stream = self
            .datasets()
            .download(proto::DownloadDatasetRequest { id: id.into() })
            .await?
            .into_inner();
        let mut info = None;
        let mut data = Vec::new();
        while let Some(m) = stream.message().await? {
            if info.is_none() {
                info = m.info;
            }
            data.extend(decode_f64s(&m.data)?);
        }
        let info = info.ok_or_else(|| {
            ExperimentError::Invalid(format!("the download of {id} carried no metadata"))
        })?;
        if data.len() as u64 * 8 != info.byte_size {
            return Err(ExperimentError::Invalid(format!(
                "the download of {id} ended after {} of {} bytes",
                data.len() * 8,
                info.byte_size
            )));
        }
        Ok(Table {
            columns: info.columns.into_iter().map(|c| c.name).collect(),
            data,
        })
    }

    /// Both data sets resampled onto one grid on the overlap of their time ranges, at the
    /// second one's rate.
    pub async fn resample_common(
        &self,
        first: &str,
        second: &str,
        names: (&str, &str),
    ) -> Result<proto::ResampleCommonResponse> {
        Ok(self
            .datasets()
            .resample_common(proto::ResampleCommonRequest {
                first_dataset_id: first.into(),
                second_dataset_id: second.into(),
                rate_hz: 0.0,
                rate_of: "second".into(),
                first_name: names.0.into(),
                second_name: names.1.into(),
            })
            .await?
            .into_inner())
    }

    pub async fn fit(&self, request: proto::FitAlignmentRequest) -> Result<proto::FittedAlignment> {
        Ok(self.alignments().fit(request).await?.into_inner())
    }

    pub async fn sweep(&self, request: proto::SweepRequest) -> Result<proto::SweepResponse> {
        Ok(self.alignments().sweep(request).await?.into_inner())
    }

    /// Transfers stored data set `dataset_id` through alignment `alignment_id`; with
    /// `store_as`, the server also stores the result, whose id is returned.
    pub async fn transform(
        &self,
        alignment_id: &str,
        dataset_id: &str,
        store_as: &str,
    ) -> Result<(Table, Option<String>)> {
        let mut stream = self
            .alignments()
            .transform(proto::TransformRequest {
                alignment_id: alignment_id.into(),
                input: Some(proto::transform_request::Input::DatasetId(
                    dataset_id.into(),
                )),
                inverse: false,
                store_as: store_as.into(),
            })
            .await?
            .into_inner();
        let mut columns = Vec::new();
        let mut data = Vec::new();
        let mut stored = None;
        while let Some(m) = stream.message().await? {
            if columns.is_empty() {
                columns = m.columns.into_iter().map(|c| c.name).collect();
            }
            data.extend(decode_f64s(&m.data)?);
            if let Some(info) = m.stored {
                stored = Some(info.id);
            }
        }
        Ok((Table { columns, data }, stored))
    }

    pub async fn train(&self, request: proto::TrainModelRequest) -> Result<proto::ModelInfo> {
        Ok(self.models().train(request).await?.into_inner())
    }
}

/// A column selection by names and roles, in order (`q`, `dq`, `ddq`, `tau`, `ee`, or names).
pub fn entries(list: &[&str]) -> Option<proto::ColumnSelection> {
    Some(proto::ColumnSelection {
        entries: list.iter().map(|s| s.to_string()).collect(),
        ..Default::default()
    })
}
