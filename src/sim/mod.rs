//! The simulator client: it drives the simulated arms through a running mantra server, exactly
//! as a remote user would, and reproduces the paper's experiments (Section III) with a report
//! and plots. Unlike the numeric core, this module is a gRPC client and may use tonic and tokio.
//!
//! - [`served`]: task-space control with a served GP as the kinematic model, over one
//!   `ModelService.Learn` stream (one message per control tick, optional online learning).
//! - [`client`]: thin calls over one channel, matrices as f64 bytes.
//! - [`experiments`]: the paper's three experiments through the service.
//! - [`summary`]: the types of `summary.json` and of the traces the plots draw.
//! - [`plots`]: the PNG figures (plotters, text rendered with an embedded DejaVu font).
//! - [`report`]: `summary.json`, `report.md` with a discussion generated from the numbers, and
//!   the summary table.

pub mod client;
pub mod experiments;
pub mod plots;
pub mod report;
pub mod served;
pub mod summary;
