//! How the PPO gradient and the stability regulariser's gradient make one Adam step
//! (`[stability] gradient`).
//!
//! With g_π the gradient of the PPO loss (clipped surrogate, value, entropy) and g_r that
//! of the regulariser, c_π = `ppo.max_grad_norm` and c_r = `stability.max_grad_norm`:
//! ```text
//! shared:     g = clip(g_π + g_r, c_π)                      (one global clip; the default)
//! separate:   g = clip(g_π, c_π) + clip(g_r, c_r)           (each its own budget)
//! projected:  g_π' = g_π − min(0, ⟨g_π, g_r⟩)/‖g_r‖² g_r,   g = clip(g_π', c_π) + clip(g_r, c_r)
//! two-adam:   θ ← Adam_π(θ, clip(g_π, c_π)), then θ ← Adam_r(θ, clip(g_r, c_r))
//! ```
//! Adam divides each coordinate by the running RMS of *its own input*, so its step does not
//! scale with the gradient: clipping the sum to a smaller norm barely shrinks the step
//! (the approx-KL stays of the same order), and under `separate` and `projected` the
//! regulariser's half of the sum still takes about half of every Adam step. `two-adam`
//! gives each gradient an optimiser state of its own: PPO's step is the one vanilla would
//! take, and the regulariser's step is added to it (both at `ppo.learning_rate`).
//! `shared` lets a barrier gradient much larger than the PPO gradient take nearly all of
//! every clipped step, so the policy cannot learn from the reward. `separate` gives the
//! reward its full step whatever the regulariser asks. `projected` (PCGrad, Yu et al. 2020)
//! also removes from the PPO step the component that would raise the regulariser to first
//! order: the descent direction −g then satisfies ⟨−g, g_r⟩ ≤ 0, so the step never raises
//! the barrier to first order, and where the certificate holds (g_r = 0) PPO is untouched.
//!
//! [`Combined`] reports the two norms before clipping, their cosine, and the PPO share of
//! the step ‖Δ_π‖/(‖Δ_π‖ + ‖Δ_r‖) of the two clipped contributions.

use burn::module::Module;
use burn::optim::GradientsParams;

use super::clip::{add_scaled, clip_known_norm, global_grad_norm, grad_dot};

pub use crate::stability::RegGradient;

/// What the combination did (per minibatch).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Combined {
    /// ‖g_π‖ before clipping.
    pub ppo_norm: f64,
    /// ‖g_r‖ before clipping (0 without a regulariser gradient).
    pub reg_norm: f64,
    /// ‖g_π + g_r‖ before clipping (the `grad_norm` every run has logged).
    pub sum_norm: f64,
    /// cos ∠(g_π, g_r) (0 without a regulariser gradient).
    pub cosine: f64,
    /// ‖Δ_π‖/(‖Δ_π‖ + ‖Δ_r‖) of the two contributions to the step (1 without a regulariser).
    pub ppo_share: f64,
    /// True if the projection removed a component (only `projected`).
    pub projected: bool,
}

/// The norm after clipping a gradient of norm `n` to `c` (as [`super::clip::clip_grad_norm`]).
fn clipped(n: f64, c: f64) -> f64 {
    if n > c { n * c / (n + super::clip::NORM_EPSILON as f64) } else { n }
}

/// Scales `g` (norm `n`) to at most `c`.
fn clip_to<M: Module>(module: &M, g: &mut GradientsParams, n: f64, c: f64) {
    clip_known_norm(module, g, n as f32, c as f32);
}

/// The step's gradients from the PPO gradient `ppo` and the regulariser's `reg` (None: no
/// regulariser this minibatch, the PPO gradient clipped alone): the gradient of the one
/// Adam step, and under [`RegGradient::TwoAdam`] the regulariser's, for its own optimiser.
/// A non-finite norm is reported in [`Combined::sum_norm`] and leaves the gradients
/// unscaled: the caller stops.
pub fn combine<M: Module>(
    module: &M,
    mode: RegGradient,
    mut ppo: GradientsParams,
    reg: Option<GradientsParams>,
    max_ppo: f64,
    max_reg: f64,
) -> (GradientsParams, Option<GradientsParams>, Combined) {
    let ppo_norm = global_grad_norm(module, &ppo) as f64;
    let Some(reg) = reg else {
        clip_to(module, &mut ppo, ppo_norm, max_ppo);
        return (ppo, None, Combined { ppo_norm, sum_norm: ppo_norm, ppo_share: 1.0, ..Combined::default() });
    };
    let reg_norm = global_grad_norm(module, &reg) as f64;
    let dot = grad_dot(module, &ppo, &reg) as f64;
    let sum_norm = (ppo_norm * ppo_norm + 2.0 * dot + reg_norm * reg_norm).max(0.0).sqrt();
    let cosine = if ppo_norm > 0.0 && reg_norm > 0.0 { dot / (ppo_norm * reg_norm) } else { 0.0 };
    let share = |a: f64, b: f64| if a + b > 0.0 { a / (a + b) } else { 1.0 };
    let mut out = Combined { ppo_norm, reg_norm, sum_norm, cosine, ppo_share: share(ppo_norm, reg_norm), projected: false };
    if !(ppo_norm.is_finite() && reg_norm.is_finite() && dot.is_finite()) {
        out.sum_norm = f64::NAN;
        return (ppo, None, out);
    }
    match mode {
        RegGradient::Shared => {
            // ‖g_π + g_r‖ is `sum_norm` (from the two norms and their dot): no second read.
            add_scaled(module, &mut ppo, &reg, 1.0);
            clip_to(module, &mut ppo, sum_norm, max_ppo);
            (ppo, None, out)
        }
        RegGradient::TwoAdam => {
            clip_to(module, &mut ppo, ppo_norm, max_ppo);
            let mut reg = reg;
            clip_to(module, &mut reg, reg_norm, max_reg);
            out.ppo_share = share(clipped(ppo_norm, max_ppo), clipped(reg_norm, max_reg));
            (ppo, Some(reg), out)
        }
        RegGradient::Separate | RegGradient::Projected => {
            let mut ppo_norm_now = ppo_norm;
            if mode == RegGradient::Projected && dot < 0.0 && reg_norm > 0.0 {
                add_scaled(module, &mut ppo, &reg, (-dot / (reg_norm * reg_norm)) as f32);
                // ‖g_π'‖² = ‖g_π‖² − ⟨g_π, g_r⟩²/‖g_r‖².
                ppo_norm_now = (ppo_norm * ppo_norm - dot * dot / (reg_norm * reg_norm)).max(0.0).sqrt();
                out.projected = true;
            }
            clip_to(module, &mut ppo, ppo_norm_now, max_ppo);
            let mut reg = reg;
            clip_to(module, &mut reg, reg_norm, max_reg);
            out.ppo_share = share(clipped(ppo_norm_now, max_ppo), clipped(reg_norm, max_reg));
            add_scaled(module, &mut ppo, &reg, 1.0);
            (ppo, None, out)
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::module::Param;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::{Device, Distribution, Tensor};

    use super::*;
    use crate::device::{DEFAULT_DEVICE, init_device};

    #[derive(Module, Debug)]
    struct Net {
        a: Linear,
        b: Linear,
        s: Param<Tensor<1>>,
    }

    fn setup() -> (Net, Device) {
        let device = init_device(DEFAULT_DEVICE).unwrap().autodiff();
        let net = Net { a: LinearConfig::new(4, 6).init(&device), b: LinearConfig::new(6, 2).init(&device), s: Param::from_tensor(Tensor::ones([2], &device)) };
        (net, device)
    }

    /// The gradient of `scale · Σ (net(x) ⊙ s)²` for a fixed x drawn on `device`.
    fn grads(net: &Net, device: &Device, scale: f32, seed_shift: f32) -> GradientsParams {
        let x = Tensor::<2>::random([5, 4], Distribution::Normal(0.0, 1.0), device).add_scalar(seed_shift);
        let y = net.b.forward(net.a.forward(x).tanh()) * net.s.val().unsqueeze();
        GradientsParams::from_grads(y.powi_scalar(2).sum().mul_scalar(scale).backward(), net)
    }

    fn flat(net: &Net, g: &GradientsParams) -> Vec<f64> {
        let mut v = Vec::new();
        let mut push = |t: Option<Tensor<2>>| v.extend(t.unwrap().into_data().iter::<f32>().map(|x| x as f64));
        push(g.get::<2>(net.a.weight.id));
        push(g.get::<2>(net.b.weight.id));
        let mut rest = Vec::new();
        for id in [net.a.bias.as_ref().unwrap().id, net.b.bias.as_ref().unwrap().id, net.s.id] {
            rest.extend(g.get::<1>(id).unwrap().into_data().iter::<f32>().map(|x| x as f64));
        }
        v.extend(rest);
        v
    }

    fn norm(v: &[f64]) -> f64 {
        v.iter().map(|x| x * x).sum::<f64>().sqrt()
    }

    fn dot(a: &[f64], b: &[f64]) -> f64 {
        a.iter().zip(b).map(|(x, y)| x * y).sum()
    }

    /// Each mode against its formula, computed on host copies of the two gradients.
    #[test]
    fn every_mode_matches_its_formula_on_the_host() {
        let (net, device) = setup();
        let (c_p, c_r) = (0.5, 0.3);
        for (mode, reg_scale, reg_sign) in [
            (RegGradient::Shared, 20.0, 1.0),
            (RegGradient::Separate, 20.0, 1.0),
            (RegGradient::Projected, 20.0, -1.0),
            (RegGradient::Projected, 0.01, 1.0),
        ] {
            let gp = grads(&net, &device, 1.0, 0.0);
            // A regulariser gradient of another direction, large, of either sign.
            let gr = grads(&net, &device, reg_scale * reg_sign, 0.7);
            let (hp, hr) = (flat(&net, &gp), flat(&net, &gr));
            let (g, second, info) = combine(&net, mode, gp, Some(gr), c_p, c_r);
            assert!(second.is_none(), "{mode:?} makes one step");
            let got = flat(&net, &g);
            let clip = |v: &[f64], c: f64| {
                let n = norm(v);
                let f = if n > c { c / (n + 1e-6) } else { 1.0 };
                v.iter().map(|x| x * f).collect::<Vec<_>>()
            };
            let want: Vec<f64> = match mode {
                RegGradient::Shared => clip(&hp.iter().zip(&hr).map(|(a, b)| a + b).collect::<Vec<_>>(), c_p),
                _ => {
                    let d = dot(&hp, &hr);
                    let p: Vec<f64> =
                        if mode == RegGradient::Projected && d < 0.0 { hp.iter().zip(&hr).map(|(a, b)| a - d / dot(&hr, &hr) * b).collect() } else { hp.clone() };
                    clip(&p, c_p).iter().zip(clip(&hr, c_r)).map(|(a, b)| a + b).collect()
                }
            };
            let err = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            assert!(err <= 1e-5 * norm(&want).max(1e-3), "{mode:?}: max error {err}");
            assert!((info.ppo_norm - norm(&hp)).abs() <= 1e-4 * norm(&hp));
            assert!((info.reg_norm - norm(&hr)).abs() <= 1e-4 * norm(&hr));
            assert!((info.cosine - dot(&hp, &hr) / (norm(&hp) * norm(&hr))).abs() < 1e-4);
            if mode == RegGradient::Projected {
                // The step never raises the regulariser to first order: ⟨g, g_r⟩ ≥ 0.
                assert!(dot(&got, &hr) >= -1e-6 * norm(&got) * norm(&hr), "{mode:?} step conflicts with the regulariser");
                assert_eq!(info.projected, dot(&hp, &hr) < 0.0);
            }
            if mode == RegGradient::Shared {
                // The regulariser 20× larger takes most of the one clipped step.
                assert!(info.ppo_share < 0.2, "share {}", info.ppo_share);
            } else if reg_scale > 1.0 {
                // Separate budgets: the PPO part keeps its own full clipped norm.
                assert!(info.ppo_share > 0.5, "{mode:?} share {}", info.ppo_share);
            }
        }
    }

    /// `two-adam` hands each clipped gradient to its own optimiser, unmixed.
    #[test]
    fn two_adam_returns_each_gradient_clipped_to_its_own_norm() {
        let (net, device) = setup();
        let gp = grads(&net, &device, 30.0, 0.0);
        let gr = grads(&net, &device, 500.0, 0.7);
        let (hp, hr) = (flat(&net, &gp), flat(&net, &gr));
        let (a, b, info) = combine(&net, RegGradient::TwoAdam, gp, Some(gr), 0.5, 0.3);
        let (a, b) = (flat(&net, &a), flat(&net, &b.expect("the regulariser's own gradient")));
        assert!((norm(&a) - 0.5).abs() < 1e-4 && (norm(&b) - 0.3).abs() < 1e-4, "{} {}", norm(&a), norm(&b));
        assert!(dot(&a, &hp) / (norm(&a) * norm(&hp)) > 1.0 - 1e-6 && dot(&b, &hr) / (norm(&b) * norm(&hr)) > 1.0 - 1e-6);
        assert!((info.ppo_share - 0.5 / 0.8).abs() < 1e-4, "{}", info.ppo_share);
    }

    #[test]
    fn without_a_regulariser_every_mode_is_the_clipped_ppo_gradient() {
        let (net, device) = setup();
        for mode in [RegGradient::Shared, RegGradient::Separate, RegGradient::Projected, RegGradient::TwoAdam] {
            let gp = grads(&net, &device, 30.0, 0.0);
            let hp = flat(&net, &gp);
            let (g, second, info) = combine(&net, mode, gp, None, 0.5, 0.3);
            assert!(second.is_none());
            let got = flat(&net, &g);
            assert!((norm(&got) - 0.5).abs() < 1e-4, "{mode:?}: {}", norm(&got));
            assert!(dot(&got, &hp) / (norm(&got) * norm(&hp)) > 1.0 - 1e-6, "direction kept");
            assert_eq!(info.ppo_share, 1.0);
        }
    }
}
