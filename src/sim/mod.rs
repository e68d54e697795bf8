//! The simulator client: it drives the simulated arms through a running mantra server, exactly
//! as a remote user would, and reproduces the paper's experiments (Section III) with a report
//! and plots. Unlike the numeric core, this module is a gRPC client and may use tonic and tokio.

//!
//!   `ModelService.Learn` stream (one message per control tick, optional online learning).
//! - [`served`]: task-space control with a served GP as the kinematic model, over one
pub mod plots;
pub mod report;
pub mod served;
pub mod summary;
