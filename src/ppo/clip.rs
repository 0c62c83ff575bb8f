//! Global gradient-norm clipping, as PyTorch's `torch.nn.utils.clip_grad_norm_` (used by
//! CleanRL and SB3 with `max_grad_norm = 0.5`).
//!
//! For the gradients g_p of all parameters p of a module,
//! ```text
//! ‖g‖ = √(Σ_p Σ_i g_{p,i}²)        if ‖g‖ > max_norm:  g_p ← g_p · max_norm / (‖g‖ + 1e-6)
//! ```
//! with one factor for every tensor, so the update keeps its direction. Burn 0.22's own
//! `GradientClipping::Norm` (and `AdamConfig::with_grad_clipping`) scales each parameter
//! tensor by its *own* norm instead, which changes the direction; do not combine the two.
//!
//! Burn 0.22 gives no iterator over a [`GradientsParams`]: its entries are keyed by
//! [`ParamId`] and typed by rank, so the module is walked with a [`ModuleVisitor`], whose
//! `visit_float::<D>` sees each parameter with its rank; the gradient is read with
//! `grads.get::<D>(param.id)` and replaced with `grads.remove` + `grads.register`.
//! Parameters shared between submodules (one [`ParamId`], one gradient entry) count once.
//! The norm is summed on the device; reading it back is the one host synchronisation.

use std::collections::HashSet;

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::{DType, FloatDType, Tensor};

/// CleanRL's and SB3's default `max_grad_norm`.
pub const DEFAULT_MAX_GRAD_NORM: f32 = 0.5;

/// Added to the norm in the scale factor, as PyTorch does.
pub const NORM_EPSILON: f32 = 1e-6;

/// Sums Σ g² over the module's parameters that have a gradient.
struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    seen: HashSet<ParamId>,
    sum: Option<Tensor<1>>,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if !self.seen.insert(param.id) {
            return;
        }
        let Some(grad) = self.grads.get::<D>(param.id) else { return };
        // Half precision would overflow the sum of squares: accumulate in f32.
        let grad = match grad.dtype() {
            DType::F16 | DType::BF16 => grad.cast(FloatDType::F32),
            _ => grad,
        };
        let squares = grad.square().sum();
        self.sum = Some(match self.sum.take() {
            Some(acc) => acc + squares,
            None => squares,
        });
    }
}

/// Multiplies every gradient of the module's parameters by `factor`.
struct Scale<'a> {
    grads: &'a mut GradientsParams,
    seen: HashSet<ParamId>,
    factor: f32,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if !self.seen.insert(param.id) {
            return;
        }
        if let Some(grad) = self.grads.remove::<D>(param.id) {
            self.grads.register::<D>(param.id, grad.mul_scalar(self.factor));
        }
    }
}

/// The global L2 norm ‖g‖ of the gradients in `grads` of `module`'s parameters
/// (parameters without a gradient contribute 0). One device-to-host read.
pub fn global_grad_norm<M: Module>(module: &M, grads: &GradientsParams) -> f32 {
    let mut visitor = SquaredNorm { grads, seen: HashSet::new(), sum: None };
    module.visit(&mut visitor);
    match visitor.sum {
        Some(sum) => sum.sqrt().into_scalar::<f32>(),
        None => 0.0,
    }
}

/// Multiplies every gradient of `module`'s parameters in `grads` by `factor`.
pub fn scale_grads<M: Module>(module: &M, grads: &mut GradientsParams, factor: f32) {
    let mut visitor = Scale { grads, seen: HashSet::new(), factor };
    module.visit(&mut visitor);
}

/// Σ_p ⟨a_p, b_p⟩ over `module`'s parameters that have a gradient in both (tied
/// parameters once). One device-to-host read.
pub fn grad_dot<M: Module>(module: &M, a: &GradientsParams, b: &GradientsParams) -> f32 {
    struct Dot<'a> {
        a: &'a GradientsParams,
        b: &'a GradientsParams,
        seen: HashSet<ParamId>,
        sum: Option<Tensor<1>>,
    }
    impl ModuleVisitor for Dot<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if !self.seen.insert(param.id) {
                return;
            }
            let (Some(x), Some(y)) = (self.a.get::<D>(param.id), self.b.get::<D>(param.id)) else { return };
            let term = (x.cast(FloatDType::F32) * y.cast(FloatDType::F32)).sum();
            self.sum = Some(match self.sum.take() {
                Some(acc) => acc + term,
                None => term,
            });
        }
    }
    let mut visitor = Dot { a, b, seen: HashSet::new(), sum: None };
    module.visit(&mut visitor);
    visitor.sum.map_or(0.0, |s| s.into_scalar::<f32>())
}

/// a ← a + factor · b over `module`'s parameters (a parameter with a gradient only in `b`
/// gets factor · b).
pub fn add_scaled<M: Module>(module: &M, a: &mut GradientsParams, b: &GradientsParams, factor: f32) {
    struct Axpy<'a> {
        a: &'a mut GradientsParams,
        b: &'a GradientsParams,
        seen: HashSet<ParamId>,
        factor: f32,
    }
    impl ModuleVisitor for Axpy<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if !self.seen.insert(param.id) {
                return;
            }
            let Some(y) = self.b.get::<D>(param.id) else { return };
            let sum = match self.a.remove::<D>(param.id) {
                Some(x) => x + y.mul_scalar(self.factor),
                None => y.mul_scalar(self.factor),
            };
            self.a.register::<D>(param.id, sum);
        }
    }
    let mut visitor = Axpy { a, b, seen: HashSet::new(), factor };
    module.visit(&mut visitor);
}

/// Clips the gradients of `module` in `grads` to the global norm `max_norm` (see the
/// module doc) and returns the norm *before* clipping, for logging.
///
/// A NaN or infinite norm is returned as is and leaves the gradients unchanged: the
/// caller should skip the optimiser step (PyTorch would write NaNs into every gradient).
pub fn clip_grad_norm<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f32) -> f32 {
    let norm = global_grad_norm(module, grads);
    clip_known_norm(module, grads, norm, max_norm);
    norm
}

/// The clip of [`clip_grad_norm`] for gradients whose global norm `norm` is already known
/// (no device read); a non-finite norm leaves them unchanged.
pub fn clip_known_norm<M: Module>(module: &M, grads: &mut GradientsParams, norm: f32, max_norm: f32) {
    if norm.is_finite() && norm > max_norm {
        scale_grads(module, grads, max_norm / (norm + NORM_EPSILON));
    }
}

#[cfg(test)]
mod tests {
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::{Device, Distribution};

    use super::*;
    use crate::device::{DEFAULT_DEVICE, init_device};

    /// Three Linear layers, a rank-1 parameter, and the first layer used twice (tied).
    #[derive(Module, Debug)]
    struct Net {
        a: Linear,
        b: Linear,
        c: Linear,
        a_again: Linear,
        log_std: Param<Tensor<1>>,
    }

    impl Net {
        fn new(device: &Device) -> Self {
            let a = LinearConfig::new(5, 8).init(device);
            Self {
                a_again: a.clone(),
                a,
                b: LinearConfig::new(8, 6).init(device),
                c: LinearConfig::new(6, 3).init(device),
                log_std: Param::from_tensor(Tensor::zeros([3], device)),
            }
        }

        fn forward(&self, x: Tensor<2>) -> Tensor<2> {
            let h = self.a.forward(x.clone()).tanh() + self.a_again.forward(x).sin();
            let h = self.b.forward(h).tanh();
            self.c.forward(h) * self.log_std.val().exp().unsqueeze()
        }
    }

    /// Host copies of every gradient, each parameter once.
    fn host_grads(net: &Net, grads: &GradientsParams) -> Vec<Vec<f32>> {
        fn host<const D: usize>(g: Option<Tensor<D>>) -> Vec<f32> {
            g.expect("every parameter has a gradient").into_data().iter::<f32>().collect()
        }
        let bias = |l: &Linear| l.bias.as_ref().expect("Linear has a bias").id;
        vec![
            host(grads.get::<2>(net.a.weight.id)),
            host(grads.get::<1>(bias(&net.a))),
            host(grads.get::<2>(net.b.weight.id)),
            host(grads.get::<1>(bias(&net.b))),
            host(grads.get::<2>(net.c.weight.id)),
            host(grads.get::<1>(bias(&net.c))),
            host(grads.get::<1>(net.log_std.id)),
        ]
    }

    fn norm_of(g: &[Vec<f32>]) -> f64 {
        g.iter().flatten().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt()
    }

    /// A network and the gradients of a loss scaled by `loss_scale` (to move the norm).
    fn net_and_grads(loss_scale: f32) -> (Net, GradientsParams) {
        let device = init_device(DEFAULT_DEVICE).unwrap().autodiff();
        let net = Net::new(&device);
        let x = Tensor::<2>::random([4, 5], Distribution::Normal(0.0, 1.0), &device);
        let loss = net.forward(x).powi_scalar(2).sum().mul_scalar(loss_scale);
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        (net, grads)
    }

    #[test]
    fn global_norm_is_over_all_gradients_with_tied_weights_once() {
        let (net, grads) = net_and_grads(1.0);
        // a and a_again share their parameters: 7 entries, not 9.
        assert_eq!(grads.len(), 7);
        let host = host_grads(&net, &grads);
        let norm = global_grad_norm(&net, &grads) as f64;
        assert!(norm > 0.0 && ((norm - norm_of(&host)) / norm).abs() < 1e-5, "{norm} vs {}", norm_of(&host));
    }

    #[test]
    fn clipping_scales_every_gradient_by_one_factor_to_max_norm() {
        let (net, mut grads) = net_and_grads(50.0);
        let before = host_grads(&net, &grads);
        let norm0 = norm_of(&before);
        let max_norm = 0.5;
        assert!(norm0 > 10.0 * max_norm as f64, "the test needs a large norm, got {norm0}");
        let returned = clip_grad_norm(&net, &mut grads, max_norm);
        assert!(((returned as f64 - norm0) / norm0).abs() < 1e-5, "returns the norm before clipping");
        let after = host_grads(&net, &grads);
        let factor = max_norm as f64 / (returned as f64 + NORM_EPSILON as f64);
        for (b, a) in before.iter().zip(&after) {
            for (x, y) in b.iter().zip(a) {
                assert!((*y as f64 - factor * *x as f64).abs() <= 1e-6 * (x.abs() as f64 * factor + 1e-9));
            }
        }
        assert!((norm_of(&after) - max_norm as f64).abs() < 1e-5, "{}", norm_of(&after));
        assert!((global_grad_norm(&net, &grads) - max_norm).abs() < 1e-5);
    }

    #[test]
    fn clipping_below_max_norm_changes_nothing() {
        let (net, mut grads) = net_and_grads(1.0);
        let before = host_grads(&net, &grads);
        let max_norm = 2.0 * norm_of(&before) as f32 + 1.0;
        let returned = clip_grad_norm(&net, &mut grads, max_norm);
        assert!(returned < max_norm);
        assert_eq!(host_grads(&net, &grads), before);
    }
}
