//! Differentiable MPC (SPEC §5). Built so far: the LQ subproblem's Riccati solve, its
//! IFT adjoint, and a dense KKT oracle ([`lq`]). The SQP loop, soft constraints and the
//! Burn op follow (issue 3).

pub mod batch;
pub mod config;
pub mod lq;
pub mod op;
pub mod pcg;
pub mod problem;
pub mod solver;
pub mod tangent;
