//! stac-mpc: a differentiable MPC of any plant with exact gradients, and Stable
//! Transformer-Actor-Critic Model Predictive Control for a 3D quadrotor (Marino, Modugno,
//! Cognetti), on Burn 0.22.
//!
//! # Where to start
//! - **The MPC as a layer, for a plant of your own:** implement [`mpc::Plant`] (the step,
//!   its chart Jacobians, ⊞/⊟, the input box, the error to a reference), check it with
//!   [`mpc::check_plant`], and solve batches on the host with [`mpc::solve_batch`] and
//!   [`mpc::backward_batch`], or on Burn tensors under autodiff with
//!   [`mpc::mpc_first_input`]; [`mpc::Tracking`] is the MPC of any plant. The walk-through,
//!   with a `Cargo.toml` to copy: `docs/your-own-plant.md`; a complete plant outside the
//!   crate: `examples/own_plant.rs`.
//! - **Training, evaluating and certifying STAC-MPC on the quadrotor:** the `stac` binary
//!   (`stac train --model model/stac.toml`, `stac eval`, `stac certify`; README.md), or
//!   from code [`ppo::train::Trainer`], [`eval`] and [`stability::certify`].
//! - **The math of each part:** `docs/design.md`; what the certificate says:
//!   `docs/certificate.md`.
//!
//! Modules, one concern each (a quoted heading names the section of docs/design.md with
//! the module's math):
//! - [`quadrotor`]: the vehicle model Φ, the tangent chart and its Jacobians ("Vehicle and
//!   tangent chart");
//! - [`env`](mod@env): batched `reach` / `obstacle` scenarios with the paper's reward ("Scenarios,
//!   noise, reward, observation");
//! - [`control`]: the `Controller` trait and the baselines (cascaded PD, the fixed-weight
//!   MPC, hover);
//! - [`mpc`]: the differentiable MPC of any plant (the `Plant` trait, batched SQP, Burn op
//!   with IFT backward; the quadrotor's problem and the cart-pole; "The differentiable MPC",
//!   docs/your-own-plant.md);
//! - [`nets`]: the δISS Transformer actor-critic and the memoryless variant ("The networks");
//! - [`stability`]: network bounds, contraction metric, small-gain margin, regulariser and
//!   `stac certify` ("The certificate");
//! - [`ppo`]: PPO: GAE, running normalisers, global gradient clipping, losses, the
//!   gradient combination, the training loop, run directories and checkpoints ("PPO");
//! - [`eval`]: evaluation episodes, metrics, confidence intervals, CSV, JSON and PNG output
//!   (docs/evaluation.md);
//! - [`reproduce`]: `stac reproduce`, the paper's validation (train every policy and seed,
//!   evaluate them on shared episodes, pool the results) as one resumable job;
//! - [`preset`]: the TOML presets under `model/`;
//! - [`device`]: backend selection (`--device`);
//! - [`dist`]: data-parallel training across MPI processes (Cargo feature `mpi`): the
//!   process's rank, its shares of the environments and rows, the collectives;
//! - [`budget`]: memory estimates of a request, checked against the available memory before
//!   anything large is allocated;
//! - [`bench`](mod@bench): throughput measurements behind `stac bench`;
//! - [`tblog`]: TensorBoard event files of a training run's scalars;
//! - [`normalize`]: the running observation and return normalisers;
//! - [`rng`]: the seeded random streams; [`io`]: atomic file output; [`error`]: typed errors;
//! - [`cli`]: the `stac` command line.

pub mod bench;
pub mod budget;
pub mod cli;
pub mod control;
pub mod device;
pub mod dist;
pub mod env;
pub mod error;
pub mod eval;
pub mod io;
pub mod mpc;
pub mod nets;
pub mod normalize;
pub mod ppo;
pub mod preset;
pub mod quadrotor;
pub mod reproduce;
pub mod rng;
pub mod stability;
pub mod tblog;

/// Scratch directories for the crate's tests (shared with `tests/` through `tests/common`).
#[cfg(test)]
#[path = "../tests/common/tempdir.rs"]
pub(crate) mod tempfile;
