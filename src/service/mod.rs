//! gRPC handlers. Each handler converts the request, calls the domain (store, ingest, and
//! later the numeric core on a blocking pool), and converts back; errors become statuses
//! in one place, [`status`].

mod alignment;
mod alignment_codec;
mod compute;
mod constraints;
pub mod convert;
mod dataset;
mod derive;
pub(crate) mod inference;
pub mod jobs;
mod model;
mod model_codec;
mod resample_common;
mod slice;
mod sources;
pub mod status;

pub use alignment::AlignmentService;
pub use alignment_codec::model_from_proto;
pub use convert::select_columns;
pub use dataset::DatasetService;
pub use inference::InferenceService;
pub use jobs::{DEFAULT_MAX_QUEUED_JOBS, JobConfig, JobHub, JobService};
pub use model::ModelService;
pub use model_codec::{fitted_to_proto as model_to_proto, model_from_proto as gp_model_from_proto};

/// Bytes per message of a stream of matrix rows (Download, Transform): whole rows of about
/// [`STREAM_MESSAGE_BYTES`]. A stored chunk (4 MiB) goes out as several messages, slices of
/// one buffer.
pub(crate) fn stream_piece_bytes(cols: usize) -> usize {
    let row = (cols * 8).max(8);
    (STREAM_MESSAGE_BYTES / row).max(1) * row
}

/// The target size of one streamed message. Measured on 2026-12-24 with the dataset bench
/// (downloads of 256 MB): 1 MiB and 512 KiB alike, 256 KiB and 3 MiB slower from Rust and
/// Python; and under the 4 MiB a gRPC client accepts by default.
const STREAM_MESSAGE_BYTES: usize = 1 << 20;
