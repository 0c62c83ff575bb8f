//! Differentiable MPC (SPEC §5): the problem and its Gauss-Newton quadratisation
//! ([`problem`]), the LQ subproblem's Riccati solve, IFT adjoint and a dense KKT oracle
//! ([`lq`], PCG in [`pcg`]), the SQP solver ([`solver`]), batched solves and their
//! backward ([`batch`]: one iteration, unrolled iterations in [`unroll`], or the
//! fixed-point IFT of a converged solve), the second-order terms of the linearisation
//! ([`tangent`], pulled back in `pullback`) and the Burn op ([`op`]).

pub mod batch;
pub mod config;
pub mod lq;
pub mod op;
pub mod pcg;
pub mod problem;
pub(crate) mod pullback;
pub mod solver;
pub mod tangent;
pub mod unroll;
