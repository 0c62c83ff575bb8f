//! The quadrotor MPC's dimensions (a 12-dimensional tangent chart of the 13-vector state
//! and 4 inputs) and the generic LQ core's types at them, for the files that build and
//! differentiate the quadrotor's problem.

use nalgebra::{SMatrix, SVector};

/// State (tangent) dimension.
pub const NX: usize = 12;
/// Input dimension.
pub const NU: usize = 4;

pub type VecX = SVector<f64, NX>;
pub type VecU = SVector<f64, NU>;
pub type MatXX = SMatrix<f64, NX, NX>;
#[cfg(test)]
pub type MatXU = SMatrix<f64, NX, NU>;
pub type MatUX = SMatrix<f64, NU, NX>;
pub type MatUU = SMatrix<f64, NU, NU>;

pub type StageCost = super::lq::StageCost<NX, NU>;
pub type StageDynamics = super::lq::StageDynamics<NX, NU>;
pub type LqProblem = super::lq::LqProblem<NX, NU>;
pub type LqSolution = super::lq::LqSolution<NX, NU>;
pub type RiccatiFactor = super::lq::RiccatiFactor<NX, NU>;
pub type RiccatiStage = super::lq::RiccatiStage<NX, NU>;
pub type StageResponse = super::lq::StageResponse<NX, NU>;
pub type LaneSolveBuffers = super::lq::LaneSolveBuffers<NX, NU>;
