//! Differentiable MPC of any plant: a batched SQP solve of a T-step MPC whose cost weights
//! (Q, P) come from the caller, its exact gradients by the implicit function theorem on the
//! KKT system, and a Burn op ([`mpc_first_input`]) that puts both on any backend.
//!
//! This module's items are its public API; the files behind it are private:
//! - what the MPC needs from a plant and from its cost (`plant`: [`Plant`], [`MpcProblem`],
//!   [`Tracking`], the MPC of any plant; `check`: [`check_plant`], a plant's terms against
//!   central differences); docs/your-own-plant.md says how to write one;
//! - the quadrotor as a plant and its MPC problem (`quadrotor`: [`Reference`],
//!   [`SoftConstraints`], [`SphereConstraint`], the decision vector ω = [e(x, r); u − u_h],
//!   the analytic second-order terms); the cart-pole ([`CartPole`]);
//! - the configuration of a preset's `[mpc]` table (`config`: [`MpcConfig`]);
//! - the LQ subproblem's Riccati solve, its IFT adjoint and a dense KKT oracle for any
//!   dimensions ([`lq`], a public layer of its own), PCG as the alternative LQ solver
//!   ([`PcgOptions`]);
//! - the DARE and the DRE of an LQ regulator (`dare`: [`solve_dare`], [`solve_dre`]);
//! - the SQP solver of one problem (`solver`: [`solve`], [`Solution`]);
//! - batched solves (`batch`: [`solve_batch`], [`Batch`]) and their backward (`backward`:
//!   [`backward_batch`]: one iteration, unrolled iterations in `unroll`, or the fixed-point
//!   IFT of a converged solve);
//! - the Burn op (`op`: [`mpc_first_input`], [`MpcBackend`], [`HostBatch`]).
//!
//! The quadrotor's types keep their names: [`MpcBatch`], [`MpcSolution`], [`MpcInstance`]
//! are [`Batch`], [`Solution`], [`Instance`] of the quadrotor (12 × 4).

mod backward;
mod batch;
mod cartpole;
mod check;
mod config;
mod dare;
pub mod lq;
mod op;
mod pcg;
mod plant;
mod quadrotor;
mod solver;
mod unroll;

pub use backward::{BatchGradients, backward_batch};
pub use batch::{Batch, MpcBatch, first_inputs, is_lean, solve_batch, solve_batch_for_gradients, with_linearisation};
#[cfg(test)]
pub(crate) use batch::{test_batch, test_inputs};
pub use cartpole::CartPole;
pub use check::{PlantCheck, PlantCheckError, TermCheck, check_plant};
pub use config::{CostMap, InitialGuess, MpcConfig, PForm, TerminalCost, Weights, authors};
pub use dare::{Dare, DareOptions, riccati_step, solve_dare, solve_dre};
pub use op::{HostBatch, MpcBackend, ShapeError, SolutionSlot, Solutions, mpc_first_input};
pub use pcg::{PcgError, PcgOptions, PcgStats, solve_pcg};
pub use plant::{Cotangent, DenseCotangent, FD_STEP, InputBox, Matrix, MpcProblem, Plant, ReferenceOf, StateOf, Tracking, Vector, unit};
pub use quadrotor::pullback::StageCotangent as QuadrotorCotangent;
pub use quadrotor::problem::{NW, Reference, SoftConstraints, SphereConstraint, VecW, add_terminal, decision, flat_weights, quadratise, split_weights, stage_cost, terminal_metric, terminal_value};
pub use solver::{DEFAULT_FIXED_POINT_TOL, Fallback, FirstInputSensitivity, GradientPath, GradientPathCounts, Instance, LqSolver, MpcInstance, MpcSolution, Solution, SolveStats, SqpOptions, SqpStep, Step, gradient_path_counts, solve};
