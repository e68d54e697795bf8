//! # mantra
//!
//! A gRPC model-learning service for robots. It makes data recorded on one robot useful
//! for learning a model of another, after *Alignment-based Transfer Learning for Robot
//! Models* (Bócsi, Csató, Peters, 2013): both data sets are reduced with PCA to latent
//! spaces of one dimension, a linear map between the latent spaces is fitted, and source
//! samples travel through it into the target robot's space.
//!
//! ## Module map
//!
//! | module | what it holds |
//! |---|---|
//! | [`proto`] | the generated `mantra.v1` messages, clients and servers |
//! | [`error`] | the domain error type; mapped to gRPC codes once, in [`service::status`] |
//! | [`ids`] | typed, self-describing ids (`ds_…`, `al_…`) |
//! | [`names`] | the one lower-case name of each wire enum (method, sign policy, model kind) |
//! | [`codec`] | the one matrix codec: row-major little-endian f64 bytes, re-cut into whole rows |
//! | [`dataset`] | column roles, the naming convention, header validation |
//! | [`store`] | sqlx on SQLite: chunked data sets, atomic uploads, fitted alignments, models, the job queue with leases |
//! | [`ingest`] | validating, hashing and storing an upload stream |
//! | [`service`] | thin tonic handlers; store-backed chunk sources for the core; the job workers (`service::jobs`); the Open Inference Protocol, gRPC and REST (`service::inference`) |
//! | [`transport`] | message limits and HTTP/2 windows shared by server and clients |
//! | [`observe`] | logging (text or JSON), one log line and metric sample per request, Prometheus metrics on `/metrics` |
//! | [`server`] | start-up: bind, assemble services (health, reflection), graceful shutdown |
//! | [`sim`] | the simulator client: the paper's experiments through a server, the report and plots, GP-driven control over `Learn` |
//! | [`tenant`] | tenants and callers: whose data a request may see, and whether it may write |
//! | [`auth`] | the token file (SHA-256 digests), the bearer-token layer that names each request's caller |
//! | [`limits`] | the server-wide limit on RPCs in flight (refused, never queued, past it) |
//! | [`work`] | progress and cooperative cancellation handed to long core loops (jobs) |
//! | [`cli`] | the `mantra` command line: `serve`, `health`, `dataset`, `align`, `model`, `job`, `sim`, `demo` |
//!
//! The numeric core never depends on tonic, sqlx or tokio (`tests/core_is_pure.rs` keeps it
//! so):
//!
//! | module | what it holds |
//! |---|---|
//! | [`linalg`] | streaming moments (Chan et al. merge), sorted symmetric eigen, SPD solves, the one spline, the bounded compute pool |
//! | [`align`] | PCA, direct, rough and constrained alignment behind one `fit`, sign policies, sweeps over J, resampling |
//! | [`gp`] | SE-ARD kernel, exact GP with LML gradient and hyperparameter fit, sparse online GP |
//! | [`robot`] | DH chains, the WAM and the Master stand-in, RNEA, controllers, tasks, joint trajectories, recording |

pub mod align;
pub mod auth;
pub mod cli;
pub mod codec;
pub mod dataset;
pub mod error;
pub mod gp;
pub mod ids;
pub mod ingest;
pub mod limits;
pub mod linalg;
pub mod names;
pub mod observe;
pub mod replica;
pub mod robot;
pub mod rosbag;
pub mod server;
pub mod service;
pub mod sim;
pub mod slice;
pub mod store;
pub mod tenant;
pub mod transport;
pub mod wire;
pub mod work;

/// Generated protobuf types and gRPC stubs for `mantra.v1` and, in [`proto::inference`], the
/// Open Inference Protocol.
#[allow(clippy::all, missing_docs)]
pub mod proto {
    tonic::include_proto!("mantra.v1");

    /// The Open Inference Protocol (KServe v2) messages and service, `proto/inference/`.
    pub mod inference {
        tonic::include_proto!("inference");
    }

    /// The encoded file-descriptor set of `proto/`, served by reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/mantra_descriptor.bin"));
}

/// The process's allocator, for every binary that links mantra (the server, its tests and
/// benchmarks). Data sets move through the server in 4 MiB buffers (a stored chunk, a gRPC
/// message); glibc's malloc hands each one out as a fresh `mmap`, so every message paid
/// 1024 page faults, the kernel zeroing those pages, and an `munmap`. mimalloc keeps and
/// reuses such blocks: downloads ran about 15 % faster with it in `benches/dataset_throughput`.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;
