//! The building blocks of PPO (Schulman et al. 2017) that do not depend on the networks:
//! advantage estimation, observation and reward normalisation, global gradient-norm
//! clipping and the loss terms. The training loop composes them; each piece is generic and
//! tested on its own.
//!
//! - [`gae`]: Generalised Advantage Estimation (Schulman et al. 2016) over a time-major
//!   `[T, N]` rollout, with true terminations (no bootstrap) and truncations (bootstrap
//!   from V(s_final) of the episode that ended), as Gymnasium's terminated/truncated split
//!   asks for; returns = advantages + values, as in CleanRL's `ppo_continuous_action.py`.
//! - [`normalize`]: running mean/variance of observations and the reward scaling by the
//!   standard deviation of the discounted return, following Stable-Baselines3's
//!   `RunningMeanStd` and `VecNormalize` (f64 accumulators, initial count 1e-4,
//!   `(x − μ)/√(σ² + 1e-8)` clipped to ±10); both serialise into checkpoints.
//! - [`clip`]: PyTorch's `clip_grad_norm_` for a Burn module: one L2 norm over *all*
//!   parameter gradients and one common scale factor (Burn's own `GradientClipping::Norm`
//!   clips each tensor separately).
//! - [`combine`]: how the PPO gradient and the stability regulariser's make one step
//!   (one shared clip, separate clips, or the PPO step projected off the regulariser's).
//! - [`loss`]: diagonal-Gaussian log-probability and entropy with a state-independent
//!   log σ, the clipped surrogate, the clipped value loss, approx-KL and clip fraction as
//!   CleanRL computes them, advantage normalisation, and explained variance (SB3).
//!
//! - [`config`]: `[ppo]` of a preset; [`train`]: the training loop through the MPC;
//!   [`checkpoint`]: atomic checkpoints, resume and loading for evaluation; [`run`]: the
//!   run directory (log, checkpoint, run.json) and the rule that keeps them consistent.
//!
//! Shapes and lengths a caller gets wrong are reported as [`ShapeError`]s.

pub mod checkpoint;
pub mod clip;
pub mod combine;
pub mod gae;
pub mod loss;
pub mod run;
pub mod train;

pub use crate::error::ShapeError;
pub(crate) use crate::error::check_len;
/// The normalisers, kept under `ppo::` too.
pub use crate::normalize;
/// The `[ppo]` configuration, kept under `ppo::` too.
pub use crate::preset::ppo as config;

#[cfg(test)]
mod tests;
