//! `[ppo]` of a model preset: the paper's supplementary table (docs/design.md, "PPO") plus
//! what the table leaves open.

use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, field_check};

/// The factor of one `kl-adaptive` learning-rate move.
pub const KL_ADAPT_FACTOR: f64 = 1.5;

/// How the learning rate moves between iterations ([`PpoConfig::lr_schedule`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LrSchedule {
    /// `learning_rate` throughout (the paper).
    #[default]
    Constant,
    /// Steered by the iteration's approx-KL towards `target_kl`.
    KlAdaptive,
}

/// PPO settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Parallel environments N (paper: 2048).
    pub n_envs: usize,
    /// Rollout length per iteration (paper: 200).
    pub rollout_steps: usize,
    /// Update epochs per iteration (paper: 4).
    pub epochs: usize,
    /// Minibatches per epoch (paper: 25).
    pub minibatches: usize,
    /// Iterations of a run unless `--iterations` says otherwise.
    pub iterations: usize,
    /// Discount γ (paper: 0.99).
    pub gamma: f64,
    /// GAE λ (paper: 0.95).
    pub gae_lambda: f64,
    /// Ratio clip ε, also the value clip range (paper: 0.1).
    pub clip_range: f64,
    /// Entropy coefficient (paper: 1e-3).
    pub ent_coef: f64,
    /// Value-loss coefficient (paper: 0.5).
    pub vf_coef: f64,
    /// Adam learning rate (paper: 1e-3, constant): the whole run's with `lr_schedule =
    /// "constant"`, the first iteration's with `"kl-adaptive"`.
    pub learning_rate: f64,
    /// How the learning rate moves between iterations: `"constant"` (the paper) or
    /// `"kl-adaptive"`: after each iteration, divided by 1.5 when its mean approx-KL exceeded
    /// 2 `target_kl`, multiplied by 1.5 when it stayed under `target_kl` / 2, kept in
    /// [`lr_min`, `lr_max`] (the adaptive schedule of rsl_rl's PPO, per iteration instead of
    /// per minibatch). The paper is silent on it; it keeps every policy's PPO step in a
    /// sane KL band over long runs. The regulariser's own Adam
    /// (`[stability] gradient = "two-adam"`) keeps `learning_rate`.
    pub lr_schedule: LrSchedule,
    /// The approx-KL per iteration that `"kl-adaptive"` steers to.
    pub target_kl: f64,
    /// Early stop of an iteration's update (either schedule; 0: off): once a minibatch's
    /// approx-KL exceeds `kl_early_stop` × `target_kl`, the iteration's remaining minibatches
    /// and epochs are skipped (SB3's target_kl, after the step instead of before it). What a
    /// per-iteration schedule cannot do: catch a step that leaves the trust region within one
    /// iteration (results/regime §8).
    pub kl_early_stop: f64,
    /// Smallest learning rate of `"kl-adaptive"`.
    pub lr_min: f64,
    /// Largest learning rate of `"kl-adaptive"`.
    pub lr_max: f64,
    /// Global gradient-norm bound (paper: 0.5).
    pub max_grad_norm: f64,
    /// Normalise observations by running mean/std (paper: yes).
    pub normalize_obs: bool,
    /// Normalise rewards by the running std of the discounted return (paper: yes).
    pub normalize_reward: bool,
    /// Clip of normalised observations.
    pub clip_obs: f64,
    /// Clip of normalised rewards.
    pub clip_reward: f64,
    /// Clamp of the log-ratio before exp.
    pub log_ratio_clamp: f64,
    /// Clip the value loss (CleanRL style).
    pub clip_value_loss: bool,
    /// Samples per minibatch whose MPC constants (DARE, DRE) enter the regulariser; the
    /// metric costs a DARE per sample, so the regulariser is estimated on this many.
    pub reg_samples: usize,
    /// Write a checkpoint every this many iterations (and at the end).
    pub checkpoint_every: usize,
    /// The rollout's policy evaluation runs as this many chunks of environments in
    /// parallel on the CPU's cores; every number is the same for any value. 1: one pass,
    /// as on a GPU.
    pub rollout_chunks: usize,
    /// Each minibatch's forward and backward run as at least this many chunks in parallel
    /// on the CPU's cores; the chunk gradients are summed in a fixed order, so any value
    /// gives the same update up to f32 rounding and one seed still fixes the run. 1: one
    /// pass.
    pub update_chunks: usize,
    /// At most this many samples per minibatch chunk (more chunks when the minibatch is
    /// larger): bounds the memory of the autodiff graph (paper size: 16 384-sample
    /// minibatches in 4 chunks).
    pub max_chunk_samples: usize,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            n_envs: 16,
            rollout_steps: 200,
            epochs: 4,
            minibatches: 25,
            iterations: 20,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_range: 0.1,
            ent_coef: 1e-3,
            vf_coef: 0.5,
            learning_rate: 1e-3,
            lr_schedule: LrSchedule::Constant,
            target_kl: 0.01,
            kl_early_stop: 0.0,
            lr_min: 1e-5,
            lr_max: 1e-3,
            max_grad_norm: 0.5,
            normalize_obs: true,
            normalize_reward: true,
            clip_obs: 10.0,
            clip_reward: 10.0,
            log_ratio_clamp: 20.0,
            clip_value_loss: true,
            reg_samples: 32,
            checkpoint_every: 5,
            rollout_chunks: 2,
            update_chunks: 2,
            max_chunk_samples: 4096,
        }
    }
}

impl PpoConfig {
    /// Checks ranges; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        field_check("ppo.n_envs", self.n_envs >= 1, "must be at least 1")?;
        field_check("ppo.rollout_steps", self.rollout_steps >= 1, "must be at least 1")?;
        field_check("ppo.epochs", self.epochs >= 1, "must be at least 1")?;
        field_check(
            "ppo.minibatches",
            self.minibatches >= 1 && self.minibatches <= self.n_envs.saturating_mul(self.rollout_steps),
            "must be at least 1 and at most n_envs × rollout_steps",
        )?;
        field_check("ppo.gamma", (0.0..=1.0).contains(&self.gamma), "must lie in [0, 1]")?;
        field_check("ppo.gae_lambda", (0.0..=1.0).contains(&self.gae_lambda), "must lie in [0, 1]")?;
        field_check("ppo.clip_range", self.clip_range > 0.0, "must be > 0")?;
        field_check("ppo.learning_rate", self.learning_rate > 0.0 && self.learning_rate.is_finite(), "must be > 0")?;
        field_check("ppo.target_kl", self.target_kl > 0.0 && self.target_kl.is_finite(), "must be > 0")?;
        field_check("ppo.kl_early_stop", self.kl_early_stop >= 0.0 && self.kl_early_stop.is_finite(), "must be ≥ 0 (0: off)")?;
        field_check("ppo.lr_min", self.lr_min > 0.0 && self.lr_min <= self.lr_max, "must be > 0 and at most ppo.lr_max")?;
        field_check("ppo.lr_max", self.lr_max.is_finite(), "must be finite")?;
        field_check(
            "ppo.learning_rate",
            self.lr_schedule == LrSchedule::Constant || (self.lr_min..=self.lr_max).contains(&self.learning_rate),
            "must lie in [ppo.lr_min, ppo.lr_max] with lr_schedule = \"kl-adaptive\"",
        )?;
        field_check("ppo.max_grad_norm", self.max_grad_norm > 0.0, "must be > 0")?;
        field_check("ppo.clip_obs", self.clip_obs > 0.0, "must be > 0")?;
        field_check("ppo.clip_reward", self.clip_reward > 0.0, "must be > 0")?;
        field_check("ppo.log_ratio_clamp", self.log_ratio_clamp > 0.0, "must be > 0")?;
        field_check("ppo.rollout_chunks", self.rollout_chunks >= 1, "must be at least 1")?;
        field_check("ppo.update_chunks", self.update_chunks >= 1, "must be at least 1")?;
        field_check("ppo.max_chunk_samples", self.max_chunk_samples >= 1, "must be at least 1")?;
        field_check("ppo.checkpoint_every", self.checkpoint_every >= 1, "must be at least 1")
    }

    /// The learning rate after an iteration that ran at `lr` with mean approx-KL `kl`
    /// (see [`PpoConfig::lr_schedule`]; a non-finite KL leaves it).
    pub fn next_learning_rate(&self, lr: f64, kl: f64) -> f64 {
        match self.lr_schedule {
            LrSchedule::Constant => self.learning_rate,
            LrSchedule::KlAdaptive if kl > 2.0 * self.target_kl => (lr / KL_ADAPT_FACTOR).max(self.lr_min),
            LrSchedule::KlAdaptive if kl < 0.5 * self.target_kl => (lr * KL_ADAPT_FACTOR).min(self.lr_max),
            LrSchedule::KlAdaptive => lr,
        }
    }

    /// Whether a minibatch with approx-KL `kl` ends the iteration's update
    /// ([`PpoConfig::kl_early_stop`]).
    pub fn stops_early(&self, kl: f64) -> bool {
        self.kl_early_stop > 0.0 && kl > self.kl_early_stop * self.target_kl
    }

    /// The chunks a minibatch of `m` samples is split into: at least `update_chunks`, at
    /// most `max_chunk_samples` each, never more than `m`.
    pub fn minibatch_chunks(&self, m: usize) -> usize {
        self.update_chunks.max(m.div_ceil(self.max_chunk_samples)).min(m).max(1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_kl_adaptive_rate_moves_only_outside_its_band_and_stays_in_its_bounds() {
        let cfg = PpoConfig { lr_schedule: LrSchedule::KlAdaptive, target_kl: 0.01, lr_min: 1e-5, lr_max: 1e-3, learning_rate: 1e-4, ..PpoConfig::default() };
        assert_eq!(cfg.next_learning_rate(1e-4, 0.03), 1e-4 / 1.5, "KL above 2 target: down");
        assert_eq!(cfg.next_learning_rate(1e-4, 0.004), 1e-4 * 1.5, "KL under target / 2: up");
        assert_eq!(cfg.next_learning_rate(1e-4, 0.01), 1e-4, "in the band: kept");
        assert_eq!(cfg.next_learning_rate(1e-4, f64::NAN), 1e-4, "no KL: kept");
        assert_eq!(cfg.next_learning_rate(9e-4, 0.0), 1e-3, "capped at lr_max");
        assert_eq!(cfg.next_learning_rate(1.2e-5, 1.0), 1e-5, "floored at lr_min");
        assert!(!cfg.stops_early(1.0), "early stop off by default");
        let stop = PpoConfig { kl_early_stop: 1.5, ..cfg.clone() };
        assert!(stop.stops_early(0.016) && !stop.stops_early(0.014), "at 1.5 × 0.01");
        let constant = PpoConfig { learning_rate: 3e-4, ..PpoConfig::default() };
        assert_eq!(constant.next_learning_rate(3e-4, 1.0), 3e-4);
        assert!(PpoConfig { learning_rate: 2e-3, ..cfg.clone() }.validate().is_err(), "the first rate must lie in the bounds");
        assert!(PpoConfig { lr_min: 2e-3, ..cfg }.validate().is_err(), "lr_min above lr_max");
    }
}
