//! The quadrotor MPC's dimensions (a 12-dimensional tangent chart of the 13-vector state
//! and 4 inputs) and the generic LQ core's types at them, for the files that build and
//! differentiate the quadrotor's problem (and their tests).

use nalgebra::{SMatrix, SVector};

/// State (tangent) dimension.
pub const NX: usize = 12;
/// Input dimension.
pub const NU: usize = 4;

pub type VecX = SVector<f64, NX>;
pub type VecU = SVector<f64, NU>;
pub type MatXX = SMatrix<f64, NX, NX>;
pub type MatXU = SMatrix<f64, NX, NU>;
pub type MatUX = SMatrix<f64, NU, NX>;
pub type MatUU = SMatrix<f64, NU, NU>;

pub type StageCost = crate::mpc::lq::StageCost<NX, NU>;
#[cfg(test)]
pub type LqProblem = crate::mpc::lq::LqProblem<NX, NU>;
#[cfg(test)]
pub type LqSolution = crate::mpc::lq::LqSolution<NX, NU>;
pub type StageResponse = crate::mpc::lq::StageResponse<NX, NU>;
