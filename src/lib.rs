//! stac-mpc: Stable Transformer-Actor-Critic Model Predictive Control for a 3D
//! quadrotor (Marino, Modugno, Cognetti), on Burn 0.22.
//!
//! Modules, one concern each:
//! - [`quadrotor`]: the vehicle model Φ, the tangent chart and its Jacobians (SPEC §3);
//! - [`env`]: batched `reach` / `obstacle` scenarios with the paper's reward (SPEC §4);
//! - [`control`]: classical controllers (cascaded PD, hover);
//! - [`mpc`]: the differentiable MPC (problem, batched solver, Burn op with IFT backward; SPEC §5);
//! - [`nets`]: the δISS Transformer actor-critic and the memoryless variant (SPEC §6);
//! - [`stability`]: network bounds, contraction metric, small-gain margin, regulariser (SPEC §7);
//! - [`ppo`]: PPO building blocks: GAE, running normalisers, global gradient clipping, losses;
//! - [`eval`]: evaluation episodes, metrics, CSV and PNG output (SPEC §9);
//! - [`preset`]: the TOML presets under `model/`;
//! - [`device`]: backend selection (`--device`);
//! - [`bench`]: throughput measurements behind `stac bench`;
//! - [`tblog`]: TensorBoard event files of a training run's scalars;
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
pub mod ppo;
pub mod preset;
pub mod quadrotor;
pub mod reproduce;
pub mod rng;
pub mod stability;
pub mod tblog;
