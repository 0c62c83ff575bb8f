//! One iteration's figures, the line `stac train` writes to `metrics.jsonl`.

use super::*;

/// One iteration's figures (a line of `metrics.jsonl`). A figure that is undefined in
/// an iteration (no episode ended: `episode_return`, the rates; no regularised sample:
/// `margin_min`) is NaN, written as `null` and read back as NaN.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IterationMetrics {
    /// 1-based iteration.
    pub iteration: usize,
    /// Environment steps so far.
    pub env_steps: usize,
    /// Episodes that ended in this iteration's rollout.
    pub episodes: usize,
    /// Their mean undiscounted (raw) return (NaN if none ended).
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub episode_return: f64,
    /// Mean undiscounted reward per environment step of the rollout (always defined).
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub reward_per_step: f64,
    /// Their mean length \[steps\].
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub episode_length: f64,
    /// Fraction that timed out within the success radius.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub success_rate: f64,
    /// Fraction that ended early: a crash (left the safety box, tilted past the limit, a
    /// non-finite state) or a collision with the obstacle. Metrics files written before the
    /// field had this name call it `crash_rate`; they are read under this name.
    /// [`Self::crash_rate`] is the crashes alone, as `stac eval` counts them.
    #[serde(alias = "crash_rate", deserialize_with = "crate::io::nan_if_null")]
    pub termination_rate: f64,
    /// Fraction that collided with the obstacle.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub collision_rate: f64,
    /// Mean clipped-surrogate loss.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub policy_loss: f64,
    /// Mean value loss.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub value_loss: f64,
    /// Entropy of the policy.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub entropy: f64,
    /// Mean approx-KL.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub approx_kl: f64,
    /// Mean clip fraction.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub clip_fraction: f64,
    /// Explained variance of the values on the rollout.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub explained_variance: f64,
    /// Mean regulariser value (0 with coef 0).
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub regulariser: f64,
    /// Smallest margin s seen in the regularised samples (NaN with coef 0).
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub margin_min: f64,
    /// Mean global norm of the whole gradient (PPO + regulariser) before clipping.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub grad_norm: f64,
    /// Mean norm of the PPO loss's gradient alone, before clipping (NaN from a log line
    /// without it).
    #[serde(default = "nan", deserialize_with = "crate::io::nan_if_null")]
    pub ppo_grad_norm: f64,
    /// Mean norm of the regulariser's gradient alone, before clipping (0 without one).
    #[serde(default = "nan", deserialize_with = "crate::io::nan_if_null")]
    pub reg_grad_norm: f64,
    /// Mean cosine between the two gradients (negative: the reward asks for what the
    /// regulariser forbids).
    #[serde(default = "nan", deserialize_with = "crate::io::nan_if_null")]
    pub grad_cosine: f64,
    /// Mean share of the PPO gradient in the step, ‖Δ_π‖/(‖Δ_π‖ + ‖Δ_r‖) after clipping
    /// ([`crate::ppo::combine`]): 1 without a regulariser.
    #[serde(default = "nan", deserialize_with = "crate::io::nan_if_null")]
    pub ppo_share: f64,
    /// Fraction of the minibatches whose PPO gradient was projected (`projected` only).
    #[serde(default = "nan", deserialize_with = "crate::io::nan_if_null")]
    pub projected_fraction: f64,
    /// max |ratio − 1| on the first minibatch before any step (should be ≈ 0).
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub ratio_dev: f64,
    /// MPC solves that fell back to hover in the rollout.
    pub mpc_fallbacks: usize,
    /// Update solves whose gradient went through their unrolled SQP steps (not converged;
    /// every solve at one SQP iteration); 0 from a log line without it.
    #[serde(default)]
    pub mpc_grad_unrolled: usize,
    /// Update solves whose gradient is the fixed-point IFT (converged, see
    /// `mpc.fixed_point_tol`).
    #[serde(default)]
    pub mpc_grad_fixed_point: usize,
    /// Update solves with a zero gradient (fallbacks).
    #[serde(default)]
    pub mpc_grad_zero: usize,
    /// Policy σ (mean over the 4 inputs).
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub action_std: f64,
    /// The learning rate this iteration's Adam steps took (NaN from a log line without it).
    #[serde(default = "nan", deserialize_with = "crate::io::nan_if_null")]
    pub learning_rate: f64,
    /// Adam steps this iteration took (epochs × minibatches unless `ppo.kl_early_stop` cut
    /// it short; 0 from a log line without it).
    #[serde(default)]
    pub adam_steps: usize,
    /// Rollout wall time \[s\].
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub rollout_s: f64,
    /// Update wall time \[s\].
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub update_s: f64,
}

impl IterationMetrics {
    /// The line without the wall-clock fields (what a resumed run must reproduce).
    pub fn without_timings(&self) -> Self {
        Self { rollout_s: 0.0, update_s: 0.0, ..self.clone() }
    }

    /// Fraction of the episodes that crashed (left the safety box, tilted past the limit,
    /// or reached a non-finite state), collisions not counted: `stac eval`'s crashes.
    pub fn crash_rate(&self) -> f64 {
        (self.termination_rate - self.collision_rate).max(0.0)
    }
}

fn nan() -> f64 {
    f64::NAN
}
