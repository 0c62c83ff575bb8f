//! Running normalisation of observations and rewards, as Stable-Baselines3's
//! `RunningMeanStd` and `VecNormalize`.
//!
//! [`RunningMeanStd`] keeps per-feature mean μ, population variance σ² and a count c,
//! starting from μ = 0, σ² = 1, c = 1e-4 (a weak prior that avoids a division by zero).
//! A batch of b rows with mean μ_B and population variance σ²_B is merged by the parallel
//! form of Welford's algorithm (Chan, Golub and LeVeque 1979):
//! ```text
//! δ = μ_B − μ    c' = c + b    μ' = μ + δ b / c'
//! σ'² = (σ² c + σ²_B b + δ² c b / c') / c'
//! ```
//! so after any sequence of batches, (μ, σ²) are the mean and population variance of all
//! rows seen plus the prior (weight 1e-4, mean 0, variance 1). Accumulators are f64.
//!
//! [`ObsNormalizer`] maps x ↦ clip((x − μ)/√(σ² + ε), ±clip), with ε = 1e-8, clip = 10.
//!
//! [`ReturnNormalizer`] scales rewards as `VecNormalize(norm_reward=True)`: each
//! environment keeps a discounted return G ← γG + r, the running variance σ²_G of all G
//! seen is updated with it, and rewards are divided by √(σ²_G + ε) (no centring), clipped
//! to ±clip; G is reset to 0 where an episode ended (after the update, as SB3 does).

use serde::{Deserialize, Serialize};

use crate::error::{ShapeError, check_len, rows};

/// The count a [`RunningMeanStd`] starts with (SB3's `epsilon=1e-4`).
pub const INITIAL_COUNT: f64 = 1e-4;

/// A batch value that would poison the running statistics.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum NormalizeError {
    /// The batch does not have the normaliser's shape.
    #[error(transparent)]
    Shape(#[from] ShapeError),
    /// A value is NaN or infinite (the statistics are left unchanged).
    #[error("{what}: entry {index} is {value}, not finite; the running statistics were not updated")]
    NonFinite { what: &'static str, index: usize, value: f32 },
}

fn check_finite(what: &'static str, batch: &[f32]) -> Result<(), NormalizeError> {
    match batch.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(NormalizeError::NonFinite { what, index, value: batch[index] }),
        None => Ok(()),
    }
}

/// Running per-feature mean and population variance of a stream of `[n, width]` batches.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunningMeanStd {
    /// μ per feature `[width]`.
    #[serde(with = "crate::io::exact::vec")]
    pub mean: Vec<f64>,
    /// σ² per feature (population variance) `[width]`.
    #[serde(with = "crate::io::exact::vec")]
    pub var: Vec<f64>,
    /// Rows seen plus [`INITIAL_COUNT`].
    #[serde(with = "crate::io::exact::f64")]
    pub count: f64,
}

impl RunningMeanStd {
    /// Statistics of `width` features: μ = 0, σ² = 1, count [`INITIAL_COUNT`].
    pub fn new(width: usize) -> Self {
        Self { mean: vec![0.0; width], var: vec![1.0; width], count: INITIAL_COUNT }
    }

    /// Features per row.
    pub fn width(&self) -> usize {
        self.mean.len()
    }

    /// Merges a flat batch `[n, width]` (n = 0 is a no-op). Batch moments are two-pass
    /// in f64.
    pub fn update(&mut self, batch: &[f32]) -> Result<(), NormalizeError> {
        let width = self.width();
        let n = rows("batch", batch.len(), width)?;
        check_finite("batch", batch)?;
        if n == 0 {
            return Ok(());
        }
        let mut mean = vec![0.0; width];
        for row in batch.chunks_exact(width) {
            for (m, x) in mean.iter_mut().zip(row) {
                *m += *x as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let mut var = vec![0.0; width];
        for row in batch.chunks_exact(width) {
            for ((v, m), x) in var.iter_mut().zip(&mean).zip(row) {
                *v += (*x as f64 - m).powi(2);
            }
        }
        var.iter_mut().for_each(|v| *v /= n as f64);
        self.update_from_moments(&mean, &var, n as f64);
        Ok(())
    }

    /// Merges a batch given by its per-feature mean, population variance and row count
    /// (the parallel Welford step of the module doc).
    ///
    /// # Panics
    /// If `mean` or `var` is not `[width]` (a programmer error).
    pub fn update_from_moments(&mut self, mean: &[f64], var: &[f64], count: f64) {
        assert!(mean.len() == self.width() && var.len() == self.width(), "batch moments have the wrong width");
        let total = self.count + count;
        for i in 0..self.width() {
            let delta = mean[i] - self.mean[i];
            let m2 = self.var[i] * self.count + var[i] * count + delta * delta * self.count * count / total;
            self.mean[i] += delta * count / total;
            self.var[i] = m2 / total;
        }
        self.count = total;
    }
}

/// Settings of the observation normaliser.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObsNormConfig {
    /// Normalised values are clipped to ±clip (SB3 `clip_obs`).
    pub clip: f64,
    /// ε in √(σ² + ε).
    pub epsilon: f64,
}

impl Default for ObsNormConfig {
    /// clip 10, ε 1e-8 (SB3 defaults).
    fn default() -> Self {
        Self { clip: 10.0, epsilon: 1e-8 }
    }
}

/// Observation normaliser: running statistics plus the clipped standardisation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObsNormalizer {
    /// Running statistics of the raw observations.
    pub stats: RunningMeanStd,
    /// Clip and ε.
    pub config: ObsNormConfig,
}

impl ObsNormalizer {
    /// A normaliser for observations of `width` features.
    pub fn new(width: usize, config: ObsNormConfig) -> Self {
        Self { stats: RunningMeanStd::new(width), config }
    }

    /// Features per observation.
    pub fn width(&self) -> usize {
        self.stats.width()
    }

    /// Adds raw observations `[n, width]` to the statistics.
    pub fn update(&mut self, batch: &[f32]) -> Result<(), NormalizeError> {
        self.stats.update(batch)
    }

    /// Normalised copy of `batch` `[n, width]`: clip((x − μ)/√(σ² + ε), ±clip).
    pub fn normalize(&self, batch: &[f32]) -> Result<Vec<f32>, ShapeError> {
        let mut out = batch.to_vec();
        self.normalize_in_place(&mut out)?;
        Ok(out)
    }

    /// Normalises `batch` `[n, width]` in place.
    pub fn normalize_in_place(&self, batch: &mut [f32]) -> Result<(), ShapeError> {
        let width = self.width();
        rows("batch", batch.len(), width)?;
        let clip = self.config.clip;
        let inv_std: Vec<f64> = self.stats.var.iter().map(|v| 1.0 / (v + self.config.epsilon).sqrt()).collect();
        for row in batch.chunks_exact_mut(width) {
            for ((x, m), s) in row.iter_mut().zip(&self.stats.mean).zip(&inv_std) {
                *x = ((*x as f64 - m) * s).clamp(-clip, clip) as f32;
            }
        }
        Ok(())
    }
}

/// Settings of the reward (return) normaliser.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReturnNormConfig {
    /// Discount γ of the running return (use the PPO discount).
    pub gamma: f64,
    /// Scaled rewards are clipped to ±clip (SB3 `clip_reward`).
    pub clip: f64,
    /// ε in √(σ²_G + ε).
    pub epsilon: f64,
}

impl Default for ReturnNormConfig {
    /// γ 0.99, clip 10, ε 1e-8 (SB3 defaults).
    fn default() -> Self {
        Self { gamma: 0.99, clip: 10.0, epsilon: 1e-8 }
    }
}

/// Reward scaling by the standard deviation of the discounted return, one running return
/// per environment (SB3 `VecNormalize(norm_reward=True)`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReturnNormalizer {
    /// Running statistics of the discounted returns G (width 1).
    pub stats: RunningMeanStd,
    /// G per environment `[N]`.
    #[serde(with = "crate::io::exact::vec")]
    pub returns: Vec<f64>,
    /// γ, clip and ε.
    pub config: ReturnNormConfig,
}

impl ReturnNormalizer {
    /// A normaliser for `envs` environments, all returns at 0.
    pub fn new(envs: usize, config: ReturnNormConfig) -> Self {
        Self { stats: RunningMeanStd::new(1), returns: vec![0.0; envs], config }
    }

    /// Environments.
    pub fn envs(&self) -> usize {
        self.returns.len()
    }

    /// One environment step: G ← γG + r for every environment, adds the N new returns
    /// to the statistics, then resets G to 0 where `dones` (terminated or truncated).
    /// `rewards` and `dones` are `[N]` (the raw rewards of this step). As in SB3, call it
    /// before [`normalize`](Self::normalize) on the same step's rewards.
    pub fn update(&mut self, rewards: &[f32], dones: &[bool]) -> Result<(), NormalizeError> {
        let envs = self.envs();
        check_len("rewards", || format!("[N] = [{envs}]"), envs, rewards.len())?;
        check_len("dones", || format!("[N] = [{envs}]"), envs, dones.len())?;
        check_finite("rewards", rewards)?;
        let gamma = self.config.gamma;
        let new: Vec<f64> = self.returns.iter().zip(rewards).map(|(g, r)| gamma * g + *r as f64).collect();
        let (mean, var) = moments(&new);
        self.stats.update_from_moments(&[mean], &[var], envs as f64);
        self.returns = new;
        for (g, done) in self.returns.iter_mut().zip(dones) {
            if *done {
                *g = 0.0;
            }
        }
        Ok(())
    }

    /// √(σ²_G + ε), the divisor of the rewards.
    pub fn scale(&self) -> f64 {
        (self.stats.var[0] + self.config.epsilon).sqrt()
    }

    /// Scaled copy of `rewards` (any length): clip(r / √(σ²_G + ε), ±clip).
    pub fn normalize(&self, rewards: &[f32]) -> Vec<f32> {
        let (scale, clip) = (self.scale(), self.config.clip);
        rewards.iter().map(|r| (*r as f64 / scale).clamp(-clip, clip) as f32).collect()
    }
}

/// Mean and population variance (two-pass).
fn moments(x: &[f64]) -> (f64, f64) {
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    (mean, x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n)
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// Two-pass mean and population variance per feature of all `rows` together with the
    /// prior pseudo-row (weight [`INITIAL_COUNT`], mean 0, variance 1).
    fn two_pass_with_prior(rows: &[Vec<f32>], width: usize) -> (Vec<f64>, Vec<f64>) {
        let w0 = INITIAL_COUNT;
        let total = w0 + rows.len() as f64;
        let mut mean = vec![0.0; width];
        let mut var = vec![0.0; width];
        for j in 0..width {
            mean[j] = rows.iter().map(|r| r[j] as f64).sum::<f64>() / total;
            let spread: f64 = rows.iter().map(|r| (r[j] as f64 - mean[j]).powi(2)).sum();
            var[j] = (w0 * (1.0 + mean[j] * mean[j]) + spread) / total;
        }
        (mean, var)
    }

    fn rel_err(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs().max(1e-300)
    }

    #[test]
    fn running_moments_match_two_pass_over_all_batches() {
        let width = 7;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut stats = RunningMeanStd::new(width);
        let mut all: Vec<Vec<f32>> = Vec::new();
        // Batches of different sizes (one empty), features with offsets and scales far
        // from the prior's 0 and 1.
        for size in [1usize, 13, 0, 256, 2, 77, 1000] {
            let batch: Vec<Vec<f32>> = (0..size)
                .map(|_| (0..width).map(|j| (j as f32 - 3.0) * 40.0 + (j as f32 + 0.5) * rng.random_range(-1.0..1.0)).collect())
                .collect();
            stats.update(&batch.concat()).unwrap();
            all.extend(batch);
        }
        let (mean, var) = two_pass_with_prior(&all, width);
        assert_eq!(stats.count, INITIAL_COUNT + all.len() as f64);
        for j in 0..width {
            assert!(rel_err(stats.mean[j], mean[j]) <= 1e-9, "mean[{j}] {} vs {}", stats.mean[j], mean[j]);
            assert!(rel_err(stats.var[j], var[j]) <= 1e-9, "var[{j}] {} vs {}", stats.var[j], var[j]);
        }
        // The prior's pull is small (its weight 1e-4 at distance 120 moves σ² by ≈ 1e-4
        // relative): the statistics are those of the data.
        let data_var = (all.iter().map(|r| (r[6] as f64 - mean[6]).powi(2)).sum::<f64>()) / all.len() as f64;
        assert!(rel_err(stats.var[6], data_var) < 1e-3);
    }

    #[test]
    fn obs_normalizer_standardises_and_clips() {
        let mut norm = ObsNormalizer::new(2, ObsNormConfig { clip: 2.0, ..ObsNormConfig::default() });
        // Feature 0: mean 10, population variance 4; feature 1: mean −1, variance 1.
        norm.update(&[8.0, -2.0, 12.0, 0.0, 8.0, -2.0, 12.0, 0.0]).unwrap();
        let (m, v) = (&norm.stats.mean, &norm.stats.var);
        // (The prior, weight 1e-4 at mean 0, shifts σ² of feature 0 by about 0.0025.)
        assert!((m[0] - 10.0).abs() < 1e-3 && (v[0] - 4.0).abs() < 5e-3, "{m:?} {v:?}");
        let out = norm.normalize(&[12.0, -1.0, 30.0, -100.0]).unwrap();
        let want0 = ((12.0 - m[0]) / (v[0] + 1e-8).sqrt()) as f32;
        assert!((out[0] - want0).abs() < 1e-6 && (out[0] - 1.0).abs() < 1e-3, "{out:?}");
        assert!(out[1].abs() < 1e-3, "{out:?}");
        assert_eq!(&out[2..], &[2.0, -2.0], "clipped to ±clip");
        // In place agrees with the copy.
        let mut x = [12.0, -1.0, 30.0, -100.0];
        norm.normalize_in_place(&mut x).unwrap();
        assert_eq!(x.to_vec(), out);
    }

    #[test]
    fn normalizers_reject_bad_batches() {
        let mut norm = ObsNormalizer::new(3, ObsNormConfig::default());
        assert!(matches!(norm.update(&[1.0; 4]), Err(NormalizeError::Shape(ShapeError::Rows { width: 3, got: 4, .. }))));
        assert!(norm.normalize(&[1.0; 5]).is_err());
        let before = norm.clone();
        assert!(matches!(norm.update(&[1.0, f32::NAN, 0.0]), Err(NormalizeError::NonFinite { index: 1, .. })));
        assert_eq!(norm, before, "a rejected batch leaves the statistics unchanged");
        let mut ret = ReturnNormalizer::new(2, ReturnNormConfig::default());
        assert!(ret.update(&[1.0], &[false, false]).is_err());
        assert!(ret.update(&[1.0, 2.0], &[false]).is_err());
    }

    /// Two environments, γ = 0.5, three steps; env 0's episode ends at step 1.
    #[test]
    fn return_normalizer_std_matches_hand_example() {
        let cfg = ReturnNormConfig { gamma: 0.5, clip: 10.0, epsilon: 1e-8 };
        let mut norm = ReturnNormalizer::new(2, cfg);
        let steps: [([f32; 2], [bool; 2]); 3] =
            [([1.0, 2.0], [false, false]), ([2.0, 0.0], [true, false]), ([4.0, -4.0], [false, false])];
        for (r, d) in &steps {
            norm.update(r, d).unwrap();
        }
        // Discounted returns seen, by hand:
        //   step 0: G = (1, 2)
        //   step 1: G = (0.5·1 + 2, 0.5·2 + 0) = (2.5, 1); env 0 then resets to 0
        //   step 2: G = (0 + 4, 0.5·1 − 4) = (4, −3.5)
        let seen = [1.0, 2.0, 2.5, 1.0, 4.0, -3.5];
        assert_eq!(norm.returns, vec![4.0, -3.5]);
        let w0 = INITIAL_COUNT;
        let total = w0 + seen.len() as f64;
        let mean = seen.iter().sum::<f64>() / total;
        let var = (w0 * (1.0 + mean * mean) + seen.iter().map(|g| (g - mean).powi(2)).sum::<f64>()) / total;
        assert!(rel_err(norm.stats.var[0], var) < 1e-12, "{} vs {var}", norm.stats.var[0]);
        // Population variance of the six returns: 32⅓ / 6 ≈ 5.3889 (prior negligible).
        assert!((norm.stats.var[0] - 97.0 / 18.0).abs() < 1e-3);
        let scale = (var + 1e-8).sqrt();
        assert!((norm.scale() - scale).abs() < 1e-12);
        let out = norm.normalize(&[1.0, -2.0, 1000.0]);
        assert!((out[0] as f64 - 1.0 / scale).abs() < 1e-6 && (out[1] as f64 + 2.0 / scale).abs() < 1e-6);
        assert_eq!(out[2], 10.0, "clipped to ±clip");
    }

    #[test]
    fn normalizers_round_trip_through_serde() {
        let mut obs = ObsNormalizer::new(3, ObsNormConfig::default());
        obs.update(&[1.0, 2.0, 3.0, -1.5, 0.25, 7.0]).unwrap();
        let mut ret = ReturnNormalizer::new(2, ReturnNormConfig::default());
        ret.update(&[0.3, -0.7], &[false, true]).unwrap();
        let obs2: ObsNormalizer = serde_json::from_str(&serde_json::to_string(&obs).unwrap()).unwrap();
        let ret2: ReturnNormalizer = serde_json::from_str(&serde_json::to_string(&ret).unwrap()).unwrap();
        // serde_json's float parsing may miss the last bit: compare to 1e-15.
        let close = |a: &[f64], b: &[f64]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-15 * y.abs());
        assert!(close(&obs2.stats.mean, &obs.stats.mean) && close(&obs2.stats.var, &obs.stats.var));
        assert!(close(&[obs2.stats.count], &[obs.stats.count]) && obs2.config == obs.config);
        assert!(close(&ret2.stats.var, &ret.stats.var) && close(&ret2.returns, &ret.returns));
        assert_eq!(ret2.returns[1], 0.0, "the ended episode's return was reset");
    }
}
