//! tanh as one Burn operation that keeps its output for the backward.
//!
//! Burn 0.22's tanh evaluates f32 inputs in f64 on the NdArray backend (`(x as f64).tanh()`,
//! glibc's scalar `tanh` through `expm1`), and its autodiff recomputes tanh of the input in
//! the backward. Measured with `perf` on `stac bench train` (CPU preset, 800-sample
//! minibatches), `__tanh` and `__expm1_fma` took 18 % of the update. This op evaluates f32
//! tanh in f32 on NdArray (one vectorisable pass) and stores y = tanh(x) for the
//! backward, whose gradient is g ⊙ (1 − y²) in one pass: no tanh is evaluated twice. On the
//! other backends and dtypes it is Burn's own tanh, with the same stored-output backward.
//! The results differ from Burn's by f32 rounding (tested).

// NdArray is deprecated upstream in Burn 0.22; it stays one of our supported backends.
#![allow(deprecated)]

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::ndarray::NdArrayTensor;
use burn::backend::ops::FloatTensorOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Autodiff, Backend, Cube, Dispatch, Flex, NdArray, backend_extension};
use burn::tensor::Tensor;

/// Backends with the stored-output tanh.
#[backend_extension(NdArray, Flex, Cube, Autodiff)]
pub trait TanhBackend: Backend {
    /// tanh(x), elementwise.
    fn tanh_forward(x: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::float_tanh(x)
    }

    /// g ⊙ (1 − y²): the gradient of tanh at the point where it returned `y`.
    fn tanh_backward(grad: FloatTensor<Self>, y: FloatTensor<Self>) -> FloatTensor<Self> {
        let slope = Self::float_add_scalar(Self::float_neg(Self::float_mul(y.clone(), y)), 1f32.into());
        Self::float_mul(grad, slope)
    }
}

impl TanhBackend for NdArray {
    fn tanh_forward(x: FloatTensor<Self>) -> FloatTensor<Self> {
        match x {
            NdArrayTensor::F32(s) => NdArrayTensor::from(s.view().mapv(f32::tanh).into_shared()),
            other => NdArray::float_tanh(other),
        }
    }

    fn tanh_backward(grad: FloatTensor<Self>, y: FloatTensor<Self>) -> FloatTensor<Self> {
        match (grad, y) {
            (NdArrayTensor::F32(g), NdArrayTensor::F32(y)) if g.shape() == y.shape() => {
                let mut out = g.into_owned();
                out.zip_mut_with(&y.view(), |g, y| *g *= 1.0 - y * y);
                NdArrayTensor::from(out)
            }
            (g, y) => {
                let slope = NdArray::float_add_scalar(NdArray::float_neg(NdArray::float_mul(y.clone(), y)), 1f32.into());
                NdArray::float_mul(g, slope)
            }
        }
    }
}
impl TanhBackend for Flex {}
impl TanhBackend for Cube {}

#[derive(Debug)]
struct TanhBackward;

impl<B: Backend + TanhBackend> Backward<B, 1> for TanhBackward {
    type State = FloatTensor<B>;

    fn backward(self, ops: Ops<Self::State, 1>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [parent] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        if let Some(node) = parent {
            grads.register::<B>(node.id, B::tanh_backward(grad, ops.state));
        }
    }
}

impl<B: Backend + TanhBackend, C: CheckpointStrategy> TanhBackend for Autodiff<B, C> {
    fn tanh_forward(x: FloatTensor<Self>) -> FloatTensor<Self> {
        let guards = [x.node()];
        let y = B::tanh_forward(x.into_primitive());
        match TanhBackward.prepare::<C>(guards).compute_bound().stateful() {
            OpsKind::Tracked(prep) => prep.finish(y.clone(), y),
            OpsKind::UnTracked(prep) => prep.finish(y),
        }
    }
}

/// tanh(x) elementwise, with the stored-output backward (module doc).
pub fn tanh<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as TanhBackend>::tanh_forward(x.into_dispatch()))
}

#[cfg(test)]
mod tests {
    use burn::tensor::{Device, Distribution, Tensor};

    fn check(device: Device) {
        let x = Tensor::<2>::random([64, 37], Distribution::Uniform(-6.0, 6.0), &device).require_grad();
        let w = Tensor::<2>::random([64, 37], Distribution::Uniform(-1.0, 1.0), &device);
        // Ours against Burn's tanh: values and gradients of Σ w ⊙ tanh(x).
        let ours = super::tanh(x.clone());
        let grads = (ours.clone() * w.clone()).sum().backward();
        let g_ours = x.grad(&grads).unwrap().into_data().to_vec::<f32>().unwrap();
        let theirs = x.clone().tanh();
        let grads = (theirs.clone() * w).sum().backward();
        let g_theirs = x.grad(&grads).unwrap().into_data().to_vec::<f32>().unwrap();
        let (a, b) = (ours.into_data().to_vec::<f32>().unwrap(), theirs.into_data().to_vec::<f32>().unwrap());
        // Values within 2 ulp; gradients w (1 − y²) within the rounding of y carried
        // through 1 − y² (2 |y| ulp(y) ≤ 2 ε absolute, |w| ≤ 1) plus the products'.
        for (u, v) in a.iter().zip(&b) {
            assert!((u - v).abs() <= 2.0 * f32::EPSILON * v.abs(), "value {u} vs {v} on {device:?}");
        }
        for (u, v) in g_ours.iter().zip(&g_theirs) {
            assert!((u - v).abs() <= 4.0 * f32::EPSILON, "gradient {u} vs {v} on {device:?}");
        }
        // And a gradient against central differences in f64 of the definition.
        let xs = x.clone().into_data().to_vec::<f32>().unwrap();
        let ws = Tensor::<2>::ones([64, 37], &device);
        let grads = (super::tanh(x.clone()) * ws).sum().backward();
        let g = x.grad(&grads).unwrap().into_data().to_vec::<f32>().unwrap();
        for (xi, gi) in xs.iter().zip(&g).take(200) {
            let h = 1e-5;
            let fd = (((*xi as f64) + h).tanh() - ((*xi as f64) - h).tanh()) / (2.0 * h);
            assert!((*gi as f64 - fd).abs() < 1e-6, "x {xi}: {gi} vs {fd}");
        }
    }

    #[test]
    fn tanh_matches_burns_tanh_and_finite_differences_on_ndarray_and_flex() {
        check(Device::ndarray().autodiff());
        check(Device::flex().autodiff());
    }

    #[test]
    fn tanh_runs_without_autodiff() {
        let x = Tensor::<1>::from_floats([-30.0, -1.0, 0.0, 0.5, 30.0], &Device::ndarray());
        let y = super::tanh(x).into_data().to_vec::<f32>().unwrap();
        let want = [-1.0f32, (-1.0f32).tanh(), 0.0, 0.5f32.tanh(), 1.0];
        assert_eq!(y, want);
    }
}
