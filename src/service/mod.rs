//! gRPC handlers. Each handler converts the request, calls the domain (store, ingest, and
//! later the numeric core on a blocking pool), and converts back; errors become statuses
//! in one place, [`status`].

pub mod convert;
mod dataset;
pub mod status;

pub use dataset::DatasetService;
