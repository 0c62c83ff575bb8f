//! PPO loss terms on Burn tensors (Schulman et al. 2017), written as CleanRL's
//! `ppo_continuous_action.py` computes them, plus explained variance on the host.
//!
//! Policy: a diagonal Gaussian π(a|s) = N(μ(s), diag σ²) with a state-independent log σ
//! `[A]`, so
//! ```text
//! log π(a|s) = Σ_j [ −½ ((a_j − μ_j)/σ_j)² − log σ_j − ½ log 2π ]
//! H[π]       = Σ_j [ ½ + ½ log 2π + log σ_j ]          (the same for every state)
//! ```
//! Clipped surrogate, with ρ = exp(clamp(log π_new − log π_old, ±log_ratio_clamp)), the
//! clamp keeping exp finite for far-off-policy samples, ε the clip range and Â the
//! advantages:
//! ```text
//! L_π = mean( max(−Â ρ, −Â clamp(ρ, 1 − ε, 1 + ε)) )
//! ```
//! Value loss with CleanRL's clipping (`clip_vloss`, the same ε), targets R, rollout
//! values V_old:
//! ```text
//! V_clip = V_old + clamp(V − V_old, ±ε)     L_V = ½ mean( max((V − R)², (V_clip − R)²) )
//! ```
//! (SB3 instead uses the clipped prediction alone and no ½; without clipping,
//! L_V = ½ mean((V − R)²)). Diagnostics, without gradient: approx-KL
//! mean((ρ − 1) − log ρ) (Schulman's k3 estimator, CleanRL's `approx_kl`) and the clip
//! fraction mean(|ρ − 1| > ε). The surrogate and value terms take tensors of any rank D
//! (`[B]` per sample, or `[B, A]` per action dimension); all arguments of one call have
//! the same shape.

use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

/// ½ log 2π.
const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_7;

/// Clip parameters of the PPO losses.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoLossConfig {
    /// Clip range ε of the probability ratio (and of the value change when
    /// `clip_value_loss`).
    pub clip_range: f64,
    /// The log-ratio is clamped to ±this before exp (keeps ρ finite).
    pub log_ratio_clamp: f64,
    /// Clip the value loss as CleanRL's `clip_vloss`.
    pub clip_value_loss: bool,
}

impl Default for PpoLossConfig {
    /// ε = 0.2 (CleanRL, SB3), log-ratio clamp ±20, value clipping on.
    fn default() -> Self {
        Self { clip_range: 0.2, log_ratio_clamp: 20.0, clip_value_loss: true }
    }
}

fn assert_same_shape<const D: usize>(what: &str, a: &Tensor<D>, b: &Tensor<D>) {
    assert_eq!(a.dims(), b.dims(), "{what}: arguments of different shapes");
}

/// log π(a|s) `[B]` of `actions` `[B, A]` under N(`mean` `[B, A]`, diag exp(`log_std`
/// `[A]`)²).
pub fn gaussian_log_prob(actions: Tensor<2>, mean: Tensor<2>, log_std: Tensor<1>) -> Tensor<1> {
    assert_same_shape("gaussian_log_prob", &actions, &mean);
    let log_std: Tensor<2> = log_std.unsqueeze();
    let z = (actions - mean) * log_std.clone().neg().exp();
    let per_dim = z.square().mul_scalar(-0.5) - log_std;
    let per_dim = per_dim.sub_scalar(HALF_LOG_2PI);
    per_dim.sum_dim(1).squeeze_dim::<1>(1)
}

/// Entropy H\[π\] `[1]` of the diagonal Gaussian with log σ = `log_std` `[A]`; it does not
/// depend on the state, so it is also the batch mean.
pub fn gaussian_entropy(log_std: Tensor<1>) -> Tensor<1> {
    log_std.add_scalar(0.5 + HALF_LOG_2PI).sum()
}

/// The clamped log-ratio log π_new − log π_old and the ratio ρ = exp of it.
pub fn log_ratio_and_ratio<const D: usize>(
    new_log_prob: Tensor<D>,
    old_log_prob: Tensor<D>,
    cfg: &PpoLossConfig,
) -> (Tensor<D>, Tensor<D>) {
    assert_same_shape("log_ratio", &new_log_prob, &old_log_prob);
    let log_ratio = (new_log_prob - old_log_prob).clamp(-cfg.log_ratio_clamp, cfg.log_ratio_clamp);
    let ratio = log_ratio.clone().exp();
    (log_ratio, ratio)
}

/// Clipped surrogate L_π `[1]` from the ratio ρ and the advantages Â (same shape).
pub fn clipped_surrogate<const D: usize>(ratio: Tensor<D>, advantages: Tensor<D>, cfg: &PpoLossConfig) -> Tensor<1> {
    assert_same_shape("clipped_surrogate", &ratio, &advantages);
    let eps = cfg.clip_range;
    let unclipped = -advantages.clone() * ratio.clone();
    let clipped = -advantages * ratio.clamp(1.0 - eps, 1.0 + eps);
    unclipped.max_pair(clipped).mean()
}

/// Approx-KL mean((ρ − 1) − log ρ) `[1]`, detached.
pub fn approx_kl<const D: usize>(log_ratio: Tensor<D>) -> Tensor<1> {
    let log_ratio = log_ratio.detach();
    (log_ratio.clone().exp().sub_scalar(1.0) - log_ratio).mean()
}

/// Fraction of entries with |ρ − 1| > ε `[1]`, detached.
pub fn clip_fraction<const D: usize>(ratio: Tensor<D>, cfg: &PpoLossConfig) -> Tensor<1> {
    ratio.detach().sub_scalar(1.0).abs().greater_scalar(cfg.clip_range).float().mean()
}

/// The policy terms of one minibatch.
#[derive(Clone, Debug)]
pub struct PolicyLoss {
    /// L_π `[1]`, with gradient.
    pub loss: Tensor<1>,
    /// Approx-KL `[1]`, detached.
    pub approx_kl: Tensor<1>,
    /// Clip fraction `[1]`, detached.
    pub clip_fraction: Tensor<1>,
}

/// L_π, approx-KL and clip fraction from the new and rollout log-probabilities and the
/// advantages (all of one shape, `[B]` or `[B, A]`).
pub fn policy_loss<const D: usize>(
    new_log_prob: Tensor<D>,
    old_log_prob: Tensor<D>,
    advantages: Tensor<D>,
    cfg: &PpoLossConfig,
) -> PolicyLoss {
    let (log_ratio, ratio) = log_ratio_and_ratio(new_log_prob, old_log_prob, cfg);
    PolicyLoss {
        approx_kl: approx_kl(log_ratio),
        clip_fraction: clip_fraction(ratio.clone(), cfg),
        loss: clipped_surrogate(ratio, advantages, cfg),
    }
}

/// Value loss L_V `[1]` of the predictions `new_values` against `returns`, clipped around
/// the rollout's `old_values` when `cfg.clip_value_loss` (all of one shape).
pub fn value_loss<const D: usize>(
    new_values: Tensor<D>,
    old_values: Tensor<D>,
    returns: Tensor<D>,
    cfg: &PpoLossConfig,
) -> Tensor<1> {
    assert_same_shape("value_loss", &new_values, &returns);
    assert_same_shape("value_loss", &old_values, &returns);
    let unclipped = (new_values.clone() - returns.clone()).square();
    if !cfg.clip_value_loss {
        return unclipped.mean().mul_scalar(0.5);
    }
    let eps = cfg.clip_range;
    let v_clipped = old_values.clone() + (new_values - old_values).clamp(-eps, eps);
    let clipped = (v_clipped - returns).square();
    unclipped.max_pair(clipped).mean().mul_scalar(0.5)
}

/// Per-minibatch advantage normalisation (Â − mean Â)/(std Â + `epsilon`), std with
/// Bessel's correction as `torch.std` (CleanRL's `norm_adv`, ε = 1e-8). `[B]`.
pub fn normalize_advantages(advantages: Tensor<1>, epsilon: f64) -> Tensor<1> {
    let (var, mean) = advantages.clone().var_mean(0);
    (advantages - mean) / var.sqrt().add_scalar(epsilon)
}

/// Explained variance 1 − Var[y − ŷ]/Var\[y\] of predictions ŷ = `predicted` for targets
/// y = `target` (SB3's `explained_variance`; population variances in f64). NaN when
/// Var\[y\] = 0 or the slices are empty; 1 is a perfect fit, ≤ 0 no better than the mean.
///
/// # Panics
/// If the slices have different lengths (a programmer error).
pub fn explained_variance(predicted: &[f32], target: &[f32]) -> f64 {
    assert_eq!(predicted.len(), target.len(), "explained_variance: slices of different lengths");
    let var = |x: &mut dyn Iterator<Item = f64>| {
        let v: Vec<f64> = x.collect();
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n
    };
    let var_y = var(&mut target.iter().map(|y| *y as f64));
    if var_y == 0.0 || var_y.is_nan() {
        return f64::NAN;
    }
    let var_res = var(&mut predicted.iter().zip(target).map(|(p, y)| *y as f64 - *p as f64));
    1.0 - var_res / var_y
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, TensorData};

    use super::*;
    use crate::device::{DEFAULT_DEVICE, init_device};

    fn device() -> Device {
        init_device(DEFAULT_DEVICE).unwrap()
    }

    fn t1(v: &[f32], device: &Device) -> Tensor<1> {
        Tensor::from_data(TensorData::new(v.to_vec(), [v.len()]), device)
    }

    fn t2(v: &[f32], shape: [usize; 2], device: &Device) -> Tensor<2> {
        Tensor::from_data(TensorData::new(v.to_vec(), shape), device)
    }

    fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().iter::<f32>().collect()
    }

    fn scalar(t: Tensor<1>) -> f64 {
        t.into_scalar::<f32>() as f64
    }

    #[test]
    fn gaussian_log_prob_matches_host_formula() {
        let d = device();
        let (b, a) = (3, 4);
        let actions = [0.3f32, -1.2, 2.0, 0.0, 1.5, 0.5, -0.7, 0.1, -2.5, 3.0, 0.2, -0.4];
        let mean = [0.1f32, -1.0, 1.0, 0.5, -0.5, 0.5, 0.0, 0.0, 0.0, 1.0, 0.3, -0.2];
        let log_std = [-0.5f32, 0.0, 0.7, -1.6];
        let got = host(gaussian_log_prob(t2(&actions, [b, a], &d), t2(&mean, [b, a], &d), t1(&log_std, &d)));
        for i in 0..b {
            // ln N(x; μ, σ) = ln(exp(−(x−μ)²/(2σ²)) / (σ √(2π))), per dimension.
            let want: f64 = (0..a)
                .map(|j| {
                    let (x, m, s) = (actions[i * a + j] as f64, mean[i * a + j] as f64, (log_std[j] as f64).exp());
                    ((-(x - m).powi(2) / (2.0 * s * s)).exp() / (s * (2.0 * std::f64::consts::PI).sqrt())).ln()
                })
                .sum();
            assert!((got[i] as f64 - want).abs() < 1e-4, "row {i}: {} vs {want}", got[i]);
        }
    }

    #[test]
    fn gaussian_entropy_matches_hand_value() {
        // H = Σ_j ½ ln(2πe σ_j²): log σ = (0, ln 2) gives ln(2πe) + ln 2.
        let d = device();
        let got = scalar(gaussian_entropy(t1(&[0.0, 2f32.ln()], &d)));
        let want = (2.0 * std::f64::consts::PI * std::f64::consts::E).ln() + 2f64.ln();
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }

    /// Four samples: ratio inside the clip range, above it with Â > 0 (clipped), above it
    /// with Â < 0 (unclipped, pessimistic), below it with Â < 0 (clipped).
    #[test]
    fn policy_loss_matches_hand_values() {
        let d = device();
        let cfg = PpoLossConfig::default();
        let ratios = [1.1f64, 1.5, 1.5, 0.5];
        let adv = [2.0f32, 1.0, -1.0, -2.0];
        let old = [-1.0f32, 0.5, -3.0, 2.0];
        let new: Vec<f32> = ratios.iter().zip(&old).map(|(r, o)| (*o as f64 + r.ln()) as f32).collect();
        let out = policy_loss(t1(&new, &d), t1(&old, &d), t1(&adv, &d), &cfg);
        // Terms max(−Âρ, −Â clip(ρ, 0.8, 1.2)): max(−2.2, −2.2) = −2.2,
        // max(−1.5, −1.2) = −1.2, max(1.5, 1.2) = 1.5, max(1.0, 1.6) = 1.6.
        let want_loss = (-2.2 - 1.2 + 1.5 + 1.6) / 4.0;
        assert!((scalar(out.loss) - want_loss).abs() < 1e-5);
        let want_kl = ratios.iter().map(|r| (r - 1.0) - r.ln()).sum::<f64>() / 4.0;
        assert!((scalar(out.approx_kl) - want_kl).abs() < 1e-5);
        assert!((scalar(out.clip_fraction) - 0.75).abs() < 1e-7);
    }

    /// The surrogate works on `[B, A]` too, and the clamp keeps ρ finite for a huge
    /// log-ratio (e^100 would overflow f32).
    #[test]
    fn policy_loss_clamps_the_log_ratio() {
        let d = device();
        let cfg = PpoLossConfig::default();
        let new = t2(&[100.0, 0.0, 0.0, -100.0], [2, 2], &d);
        let old = t2(&[0.0, 0.0, 0.0, 0.0], [2, 2], &d);
        let (log_ratio, ratio) = log_ratio_and_ratio(new.clone(), old.clone(), &cfg);
        assert_eq!(host(log_ratio), vec![20.0, 0.0, 0.0, -20.0]);
        let ratio = host(ratio);
        assert!(ratio.iter().all(|r| r.is_finite()) && (ratio[0] as f64 - 20f64.exp()).abs() < 1e-6 * 20f64.exp());
        let adv = t2(&[-1.0, 1.0, 1.0, 1.0], [2, 2], &d);
        let out = policy_loss(new, old, adv, &cfg);
        // Terms: max(e^20, 1.2) = e^20, −1, −1, max(−e^−20, −0.8) = −e^−20.
        let want = (20f64.exp() - 2.0 - (-20f64).exp()) / 4.0;
        let got = scalar(out.loss);
        assert!(((got - want) / want).abs() < 1e-6, "{got} vs {want}");
        assert!((scalar(out.clip_fraction) - 0.5).abs() < 1e-7);
    }

    /// Samples whose ratio is clipped get no policy gradient; the others get −Â ρ / B.
    #[test]
    fn clipped_samples_have_no_policy_gradient() {
        let d = device().autodiff();
        let cfg = PpoLossConfig::default();
        let old = [0.0f32, 0.0, 0.0];
        let new_host = [0.1f32.ln_1p(), 0.5f32.ln_1p(), 0.5f32.ln_1p()]; // ρ = 1.1, 1.5, 1.5
        let new = t1(&new_host, &d).require_grad();
        let adv = t1(&[1.0, 1.0, -1.0], &d);
        let loss = policy_loss(new.clone(), t1(&old, &d), adv, &cfg).loss;
        let grads = loss.backward();
        let g = host(new.grad(&grads).expect("gradient of the new log-probabilities"));
        // d(−Â ρ)/d log π = −Â ρ; mean over 3.
        assert!((g[0] as f64 + 1.1 / 3.0).abs() < 1e-6, "{g:?}");
        assert_eq!(g[1], 0.0, "ρ = 1.5 > 1 + ε with Â > 0 is clipped");
        assert!((g[2] as f64 - 1.5 / 3.0).abs() < 1e-6, "Â < 0 keeps the unclipped term: {g:?}");
    }

    #[test]
    fn value_loss_matches_hand_values() {
        let d = device();
        let new = [1.0f32, 2.0, 0.0];
        let old = [0.5f32, 1.0, 0.0];
        let ret = [0.0f32, 3.0, 1.0];
        // Clipped predictions old + clamp(new − old, ±0.2): 0.7, 1.2, 0.0.
        // max((new − R)², (clip − R)²): max(1, 0.49) = 1, max(1, 3.24) = 3.24, max(1, 1) = 1.
        let cfg = PpoLossConfig::default();
        let got = scalar(value_loss(t1(&new, &d), t1(&old, &d), t1(&ret, &d), &cfg));
        assert!((got - 0.5 * (1.0 + 3.24 + 1.0) / 3.0).abs() < 1e-6, "{got}");
        let cfg = PpoLossConfig { clip_value_loss: false, ..cfg };
        let got = scalar(value_loss(t1(&new, &d), t1(&old, &d), t1(&ret, &d), &cfg));
        assert!((got - 0.5).abs() < 1e-6, "unclipped: ½ mean(1, 1, 1), got {got}");
    }

    #[test]
    fn advantage_normalisation_uses_the_sample_std() {
        let d = device();
        // Mean 2.5, sample variance 5/3.
        let got = host(normalize_advantages(t1(&[1.0, 2.0, 3.0, 4.0], &d), 1e-8));
        let s = (5.0f64 / 3.0).sqrt();
        for (g, x) in got.iter().zip([1.0, 2.0, 3.0, 4.0]) {
            assert!((*g as f64 - (x - 2.5) / s).abs() < 1e-6, "{got:?}");
        }
    }

    #[test]
    fn explained_variance_matches_hand_values() {
        let y = [1.0f32, 2.0, 3.0, 4.0];
        assert_eq!(explained_variance(&y, &y), 1.0);
        // Residuals (0.5, −0.5, 0.5, −0.5): Var 0.25 against Var[y] = 1.25 → 0.8.
        let p = [0.5f32, 2.5, 2.5, 4.5];
        assert!((explained_variance(&p, &y) - 0.8).abs() < 1e-12);
        // Predicting the mean explains nothing; a constant offset costs nothing.
        assert!(explained_variance(&[2.5; 4], &y).abs() < 1e-12);
        assert!((explained_variance(&[11.0, 12.0, 13.0, 14.0], &y) - 1.0).abs() < 1e-12);
        assert!(explained_variance(&y, &[3.0; 4]).is_nan());
    }
}
