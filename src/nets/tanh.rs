//! tanh as one Burn operation that keeps its output for the backward.
//!
//! Burn 0.22's tanh evaluates f32 inputs in f64 on the NdArray backend (`(x as f64).tanh()`,
//! glibc's scalar `tanh` through `expm1`), and its autodiff recomputes tanh of the input in
//! the backward; with it, glibc's `__tanh` and `__expm1_fma` are a large share of the update
//! in a profile of `stac bench train` (and glibc's `tanhf` would still be a sizeable one).
//! This op evaluates f32 tanh on NdArray as a rational function in one
//! vectorised pass ([`tanh_f32`], within a few ulp) and stores y = tanh(x) for the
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
#[cfg(feature = "wgpu")]
use burn::backend::Cube;
#[cfg(feature = "flex")]
use burn::backend::Flex;
use burn::backend::{Autodiff, Backend, Dispatch, NdArray, backend_extension};
use burn::tensor::Tensor;

/// Backends with the stored-output tanh.
#[backend_extension(NdArray, Flex: cfg(feature = "flex"), Cube: cfg(feature = "wgpu"), Autodiff)]
pub trait TanhBackend: Backend {
    /// tanh(x), elementwise.
    fn tanh_forward(x: FloatTensor<Self>) -> FloatTensor<Self> {
        Self::float_tanh(x)
    }

    /// g ⊙ (1 − y²): the gradient of tanh at the point where it returned `y`.
    fn tanh_backward(grad: FloatTensor<Self>, y: FloatTensor<Self>) -> FloatTensor<Self> {
        backward_by_ops::<Self>(grad, y)
    }
}

/// g ⊙ (1 − y²) by the backend's own ops (four passes).
fn backward_by_ops<B: Backend>(grad: FloatTensor<B>, y: FloatTensor<B>) -> FloatTensor<B> {
    let slope = B::float_add_scalar(B::float_neg(B::float_mul(y.clone(), y)), 1f32.into());
    B::float_mul(grad, slope)
}

/// tanh in f32 as a branch-free odd rational function (Eigen's minimax 13/6 form on
/// [−7.9053, 7.9053], where f32 tanh is within rounding of ±1 outside): it vectorises, and
/// it is within 4 f32 ulp of tanh.
#[inline(always)]
pub fn tanh_f32(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let mut p = x2 * -2.760_768_5e-16 + 2.000_188e-13;
    p = x2 * p + -8.604_672e-11;
    p = x2 * p + 5.122_297e-8;
    p = x2 * p + 1.485_722_4e-5;
    p = x2 * p + 6.372_619e-4;
    p = x2 * p + 4.893_524_6e-3;
    p *= x;
    let mut q = x2 * 1.198_258_4e-6 + 1.185_347e-4;
    q = x2 * q + 2.268_434_6e-3;
    q = x2 * q + 4.893_525e-3;
    p / q
}

impl TanhBackend for NdArray {
    fn tanh_forward(x: FloatTensor<Self>) -> FloatTensor<Self> {
        match x {
            NdArrayTensor::F32(s) => {
                // In place when the input is not shared (it is consumed), else on a copy.
                let mut a = s.into_owned();
                a.mapv_inplace(tanh_f32);
                NdArrayTensor::from(a)
            }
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
            (g, y) => backward_by_ops::<NdArray>(g, y),
        }
    }
}
#[cfg(feature = "flex")]
impl TanhBackend for Flex {}
#[cfg(feature = "wgpu")]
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
        // Values within the rational form's few ulp; gradients w (1 − y²) within the rounding of y carried
        // through 1 − y² (2 |y| ulp(y) ≤ 2 ε absolute, |w| ≤ 1) plus the products'.
        for (u, v) in a.iter().zip(&b) {
            assert!((u - v).abs() <= 8.0 * f32::EPSILON * v.abs().max(f32::MIN_POSITIVE), "value {u} vs {v} on {device:?}");
        }
        for (u, v) in g_ours.iter().zip(&g_theirs) {
            assert!((u - v).abs() <= 6.0 * f32::EPSILON, "gradient {u} vs {v} on {device:?}");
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
    fn tanh_matches_burns_tanh_and_finite_differences_on_the_cpu_backends() {
        check(Device::ndarray().autodiff());
        #[cfg(feature = "flex")]
        check(Device::flex().autodiff());
    }

    #[test]
    fn tanh_matches_burns_tanh_on_wgpu_when_an_adapter_exists() {
        if let Some(d) = crate::device::wgpu_for_test("tanh op test") {
            check(d.autodiff());
        }
    }

    #[test]
    fn tanh_f32_is_within_a_few_ulp_of_tanh_on_a_dense_grid() {
        let mut worst_ulp = 0.0f64;
        let mut worst_abs = 0.0f64;
        for i in -2_000_000..=2_000_000 {
            let x = i as f32 * 1e-5 * 6.0; // [-12, 12]
            let want = (x as f64).tanh();
            let got = super::tanh_f32(x) as f64;
            let ulp = (want.abs() as f32).max(f32::MIN_POSITIVE) as f64 * f32::EPSILON as f64;
            worst_ulp = worst_ulp.max((got - want).abs() / ulp);
            worst_abs = worst_abs.max((got - want).abs());
        }
        assert!(worst_ulp <= 4.0 && worst_abs <= 4.0 * f32::EPSILON as f64, "worst {worst_ulp:.2} ulp, {worst_abs:.2e} absolute");
        assert!(super::tanh_f32(0.0) == 0.0 && super::tanh_f32(1e-30) > 0.0 && super::tanh_f32(-50.0) >= -1.0 && super::tanh_f32(50.0) <= 1.0);
    }

    #[test]
    fn tanh_runs_without_autodiff() {
        let x = Tensor::<1>::from_floats([-30.0, -1.0, 0.0, 0.5, 30.0], &Device::ndarray());
        let y = super::tanh(x).into_data().to_vec::<f32>().unwrap();
        let want = [-1.0f32, (-1.0f32).tanh(), 0.0, 0.5f32.tanh(), 1.0];
        for (u, v) in y.iter().zip(&want) {
            assert!((u - v).abs() <= 2.0 * f32::EPSILON, "{u} vs {v}");
        }
    }
}
