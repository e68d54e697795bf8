//! gRPC handlers. Each handler converts the request, calls the domain (store, ingest, and
//! later the numeric core on a blocking pool), and converts back; errors become statuses
//! in one place, [`status`].

mod alignment;
mod alignment_codec;
mod compute;
mod constraints;
pub mod convert;
mod dataset;
pub mod jobs;
mod model;
mod model_codec;
mod resample_common;
mod sources;
pub mod status;

pub use alignment::AlignmentService;
pub use alignment_codec::model_from_proto;
pub use convert::select_columns;
pub use dataset::DatasetService;
pub use jobs::{DEFAULT_MAX_QUEUED_JOBS, JobConfig, JobHub, JobService};
pub use model::ModelService;
pub use model_codec::{fitted_to_proto as model_to_proto, model_from_proto as gp_model_from_proto};
