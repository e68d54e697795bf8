//! Robot simulation numeric core: serial chains from standard DH tables, kinematics,
//! rigid-body dynamics, task-space controllers, tasks and recording.
//!
//! # Map
//! - [`chain`]: the DH chain ([`Chain`], [`Link`], [`Dh`], [`Inertial`]), forward kinematics,
//!   geometric Jacobians and joint subsets ([`Chain::subset`]).
//! - [`dynamics`]: recursive Newton–Euler ([`Chain::rnea`]), mass matrix, gravity,
//!   forward dynamics and the plant integrator.
//! - [`arms`]: the Barrett WAM ([`wam`]) and the Master stand-in ([`master`]), start postures and
//!   control rates.
//! - [`control`]: resolved-rate IK + inverse-dynamics PD controllers, generic over a
//!   [`ForwardModel`] so a learned model can replace the analytic kinematics.
//! - [`tasks`]: trefoil knot, Gerono figure eight, quasi-random joint motion.
//! - [`trajectory`]: a cubic-spline joint trajectory through given rows ([`JointTrajectory`]),
//!   clamped to the joint limits.
//! - [`record`](mod@record): simulate an arm doing a task and return the data set rows (pure, no I/O).
//!
//! Units are SI throughout (m, rad, s, kg, N·m). Gravity is (0, 0, −9.81) m/s² in the base frame.
//! This module knows nothing of I/O, async runtimes or storage.

pub mod arms;
pub mod chain;
pub mod control;
pub mod dynamics;
pub mod math;
pub mod record;
pub mod tasks;
pub mod trajectory;

pub use arms::{
    MASTER_CONTROL_HZ, WAM_CONTROL_HZ, master, master_start_posture, master_trefoil, wam,
    wam_start_posture, wam_trefoil,
};
pub use chain::{Chain, Dh, Inertial, Link};
pub use control::{
    Command, ForwardModel, Gains, IkParams, JointSpaceController, TaskSpaceController,
};
pub use record::{NoiseLevels, RecordConfig, Recording, column_names, record, record_with_model};
pub use tasks::{
    CartesianPath, CartesianRef, FigureEight, JointPath, JointRef, JointSines, JointSinesParams,
    Task, Trefoil,
};
pub use trajectory::{ClampCount, JointTrajectory};

use std::fmt;

/// Errors for bad inputs to the robot core. Reasonable inputs never panic.
#[derive(Clone, Debug, PartialEq)]
pub enum RobotError {
    /// A vector has the wrong length.
    Dimension {
        /// Which argument.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// A joint-subset size is not in `1..=n`.
    SubsetOutOfRange {
        /// Requested number of enabled joints.
        k: usize,
        /// Joints available.
        n: usize,
    },
    /// A parameter is out of its valid range or not finite.
    InvalidParameter {
        /// Which parameter.
        what: &'static str,
        /// Why it was rejected.
        reason: String,
    },
    /// The mass matrix was not numerically positive definite (bad inertias or NaN state).
    NotPositiveDefinite,
    /// The simulation produced a non-finite state (diverged).
    Diverged {
        /// Simulation time at which the state became non-finite.
        t: f64,
    },
}

impl fmt::Display for RobotError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RobotError::Dimension {
                what,
                expected,
                got,
            } => write!(f, "{what}: expected length {expected}, got {got}"),
            RobotError::SubsetOutOfRange { k, n } => {
                write!(f, "joint subset k = {k} out of range 1..={n}")
            }
            RobotError::InvalidParameter { what, reason } => write!(f, "{what}: {reason}"),
            RobotError::NotPositiveDefinite => write!(f, "mass matrix is not positive definite"),
            RobotError::Diverged { t } => write!(f, "simulation diverged at t = {t} s"),
        }
    }
}

impl std::error::Error for RobotError {}

/// Result alias for the robot core.
pub type Result<T> = std::result::Result<T, RobotError>;

/// Check a slice length.
pub(crate) fn check_len(what: &'static str, v: &[f64], expected: usize) -> Result<()> {
    if v.len() != expected {
        return Err(RobotError::Dimension {
            what,
            expected,
            got: v.len(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod fixture_tests;
