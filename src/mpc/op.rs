//! The differentiable MPC as a Burn operation: `u*_0 = mpc(Q diag, P, x̃)` with its IFT
//! backward ([`super::batch`]), on every backend (NdArray, Flex, Cube/wgpu) and under
//! Autodiff, for a [`Batch`] of any [`MpcProblem`] (the backend extension sees it through
//! the object-safe [`HostBatch`], its shapes known at run time).
//!
//! Forward and backward run on the host in f64, in parallel over the batch: the op reads
//! its inputs from the device, solves, and writes u*_0 back in the input's dtype. The
//! solutions (predicted trajectory, linearisation A_i, B_i, solver statistics) are left in
//! a [`SolutionSlot`] for the caller, without gradient; the backward reuses them (the
//! forward factorisation), so nothing is solved twice. Under autodiff, unless x̃ is a leaf
//! that requires its gradient, they are the lean solutions of
//! [`super::batch::solve_batch_for_gradients`]: no linearisation kept, the backward read
//! from each solve's first-input sensitivity ([`super::batch::with_linearisation`]
//! rebuilds the rest for a caller that needs it).

// NdArray is deprecated upstream in Burn 0.22; it stays one of our supported backends.
#![allow(deprecated)]

use std::sync::{Arc, Mutex};

use rayon::prelude::*;

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
#[cfg(feature = "wgpu")]
use burn::backend::Cube;
#[cfg(feature = "flex")]
use burn::backend::Flex;
use burn::backend::{Autodiff, Backend, Dispatch, NdArray, TensorMetadata, backend_extension};
use burn::tensor::{DType, Tensor, TensorData, try_read_sync};

use std::any::Any;

use super::backward::{BatchGradients, backward_batch};
use super::batch::{Batch, first_inputs, solve_batch, solve_batch_for_gradients};
use super::plant::{MpcProblem, Plant};
use super::solver::Solution;

/// A batch's solutions behind the op: a `Vec<Solution<M, NX, NU>>` of the batch's problem.
pub type Solutions = Arc<dyn Any + Send + Sync>;

/// Where the op leaves its solutions for the caller.
pub type SolutionSlot = Arc<Mutex<Solutions>>;

/// What the op needs of a batch, without its types: [`Batch`] of any problem implements it.
pub trait HostBatch: Send + Sync + std::fmt::Debug + 'static {
    /// Problems B.
    fn len(&self) -> usize;
    /// True for a batch of no problems.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Stages T + 1.
    fn stages(&self) -> usize;
    /// (weights per stage NX + NU, flat state length, inputs NU).
    fn dims(&self) -> (usize, usize, usize);
    /// Solves on the host: u*_0 `[B, NU]` and the solutions (lean ones when a backward
    /// follows and x̃ needs no gradient: `for_gradients`).
    fn solve(&self, q: &[f64], p: &[f64], x0: &[f64], for_gradients: bool) -> (Vec<f64>, Solutions);
    /// The IFT backward of [`HostBatch::solve`]'s solutions.
    fn backward(&self, solutions: &Solutions, q: &[f64], p: &[f64], grad_u0: &[f64], want_x0: bool) -> BatchGradients;
    /// Frees the solutions in parallel when `solutions` holds the last reference.
    fn release(&self, solutions: &mut Solutions);
}

fn typed<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(solutions: &Solutions) -> &Vec<Solution<M, NX, NU>> {
    solutions.downcast_ref::<Vec<Solution<M, NX, NU>>>().expect("the MPC op's solutions are its batch's")
}

impl<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize> HostBatch for Batch<M, NX, NU> {
    fn len(&self) -> usize {
        Batch::len(self)
    }
    fn stages(&self) -> usize {
        self.horizon + 1
    }
    fn dims(&self) -> (usize, usize, usize) {
        (NX + NU, <M::Plant as Plant<NX, NU>>::STATE_LEN, NU)
    }
    fn solve(&self, q: &[f64], p: &[f64], x0: &[f64], for_gradients: bool) -> (Vec<f64>, Solutions) {
        let solve = if for_gradients { solve_batch_for_gradients } else { solve_batch };
        let solutions = solve(self, q, p, x0);
        (first_inputs(&solutions), Arc::new(solutions))
    }
    fn backward(&self, solutions: &Solutions, q: &[f64], p: &[f64], grad_u0: &[f64], want_x0: bool) -> BatchGradients {
        backward_batch(self, typed::<M, NX, NU>(solutions), q, p, grad_u0, want_x0)
    }
    /// A batch of 2048 is ten thousand allocations, which freed one by one on the thread
    /// that ran the backward left the other core idle.
    fn release(&self, solutions: &mut Solutions) {
        if let Some(v) = Arc::get_mut(solutions).and_then(|a| a.downcast_mut::<Vec<Solution<M, NX, NU>>>()) {
            std::mem::take(v).into_par_iter().with_min_len(64).for_each(drop);
        }
    }
}

/// Elements per rayon task in the host↔device conversions (smaller ones stay serial: the
/// rollout's 32-env batches).
const CONVERT_CHUNK: usize = 1 << 14;

fn read_host<B: Backend>(t: FloatTensor<B>) -> Vec<f64> {
    // A tensor whose buffer is shared (a leaf the caller keeps to read its gradient) is
    // copied out by NdArray element by element through a dynamic-rank iterator, many times
    // slower than one vectorised pass; x·1 (exact) is such a pass and leaves a tensor the
    // read can take without copying.
    let t = B::float_mul_scalar(t, 1.0f64.into());
    let data = try_read_sync(B::float_into_data(t))
        .expect("the MPC op needs synchronous reads from the device")
        .expect("reading an MPC op input from the device failed");
    // A typed slice converts in one tight loop; `iter` goes through a boxed iterator per
    // element (several times slower on a batch of 2048 × 11 × 16 weights).
    // In parallel, as the conversions back (`to_device`): the op's serial part is what the
    // second core waits on.
    if let Ok(v) = data.as_slice::<f32>() {
        if v.len() < CONVERT_CHUNK {
            return v.iter().map(|x| *x as f64).collect();
        }
        return v.par_iter().with_min_len(CONVERT_CHUNK).map(|x| *x as f64).collect();
    }
    if let Ok(v) = data.as_slice::<f64>() {
        return v.to_vec();
    }
    data.iter::<f64>().collect()
}

fn to_device<B: Backend>(values: Vec<f64>, shape: Vec<usize>, dtype: DType, device: &B::Device) -> FloatTensor<B> {
    let data = match dtype {
        DType::F32 if values.len() < CONVERT_CHUNK => TensorData::new(values.iter().map(|x| *x as f32).collect::<Vec<f32>>(), shape),
        DType::F32 => TensorData::new(values.par_iter().with_min_len(CONVERT_CHUNK).map(|x| *x as f32).collect::<Vec<f32>>(), shape),
        _ => TensorData::new(values, shape).convert_dtype(dtype),
    };
    B::float_from_data(data, device)
}

/// The host solve shared by every backend: reads the inputs, solves, leaves the solutions
/// in `slot` and returns u*_0 on the inputs' device, with the host copies of Q and P.
/// `for_gradients`: a backward follows, so the solutions are the lean ones of
/// [`solve_batch_for_gradients`].
fn host_forward<B: Backend>(
    q_diag: FloatTensor<B>,
    p: FloatTensor<B>,
    x0: FloatTensor<B>,
    batch: &dyn HostBatch,
    slot: &SolutionSlot,
    for_gradients: bool,
) -> (FloatTensor<B>, Solutions, Vec<f64>, Vec<f64>) {
    let dtype = q_diag.dtype();
    let device = q_diag.device();
    let q_host = read_host::<B>(q_diag);
    let p_host = read_host::<B>(p);
    let x0_host = read_host::<B>(x0);
    let (u0, solutions) = batch.solve(&q_host, &p_host, &x0_host, for_gradients);
    *slot.lock().expect("MPC solution slot poisoned") = solutions.clone();
    let out = to_device::<B>(u0, vec![batch.len(), batch.dims().2], dtype, &device);
    (out, solutions, q_host, p_host)
}

/// Backends that can run the MPC op.
#[backend_extension(NdArray, Flex: cfg(feature = "flex"), Cube: cfg(feature = "wgpu"), Autodiff)]
pub trait MpcBackend: Backend {
    /// u*_0 `[B, NU]` of the batch for `q_diag`, `p` `[B, T+1, NX+NU]` and `x0`
    /// `[B, STATE_LEN]`.
    fn mpc_first_input(
        q_diag: FloatTensor<Self>,
        p: FloatTensor<Self>,
        x0: FloatTensor<Self>,
        batch: Arc<dyn HostBatch>,
        slot: SolutionSlot,
    ) -> FloatTensor<Self> {
        host_forward::<Self>(q_diag, p, x0, &*batch, &slot, false).0
    }
}

impl MpcBackend for NdArray {}
#[cfg(feature = "flex")]
impl MpcBackend for Flex {}
#[cfg(feature = "wgpu")]
impl MpcBackend for Cube {}

/// State kept for the backward: the batch, its solutions and the host copies of Q, P.
#[derive(Clone, Debug)]
struct MpcState {
    batch: Arc<dyn HostBatch>,
    solutions: Solutions,
    q: Arc<Vec<f64>>,
    p: Arc<Vec<f64>>,
    dtype: DType,
}

impl Drop for MpcState {
    /// The last holder of the solutions frees them in parallel ([`HostBatch::release`]).
    fn drop(&mut self) {
        self.batch.release(&mut self.solutions);
    }
}

#[derive(Debug)]
struct MpcBackward;

impl<B: Backend> Backward<B, 3> for MpcBackward {
    type State = MpcState;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
        let [node_q, node_p, node_x] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let device = grad.device();
        let state = ops.state;
        let g = state.batch.backward(&state.solutions, &state.q, &state.p, &read_host::<B>(grad), node_x.is_some());
        let (n, stages, (nw, ns, _)) = (state.batch.len(), state.batch.stages(), state.batch.dims());
        if let Some(node) = node_q {
            grads.register::<B>(node.id, to_device::<B>(g.q, vec![n, stages, nw], state.dtype, &device));
        }
        if let Some(node) = node_p {
            grads.register::<B>(node.id, to_device::<B>(g.p, vec![n, stages, nw], state.dtype, &device));
        }
        if let Some(node) = node_x {
            grads.register::<B>(node.id, to_device::<B>(g.x0, vec![n, ns], state.dtype, &device));
        }
    }
}

impl<B: Backend + MpcBackend, C: CheckpointStrategy> MpcBackend for Autodiff<B, C> {
    fn mpc_first_input(
        q_diag: FloatTensor<Self>,
        p: FloatTensor<Self>,
        x0: FloatTensor<Self>,
        batch: Arc<dyn HostBatch>,
        slot: SolutionSlot,
    ) -> FloatTensor<Self> {
        let dtype = q_diag.dtype();
        let guards = [q_diag.node(), p.node(), x0.node()];
        // A leaf x̃ that requires its gradient needs the whole solutions (the x̃ backward
        // reads their linearisation); otherwise a tracked solve keeps the lean ones, which
        // the backward reads fastest. (An x̃ computed from tracked tensors is not seen here:
        // its backward rebuilds the linearisation, the same numbers, more slowly.)
        let lean = !<Self as burn::backend::ops::FloatTensorOps<Self>>::float_is_require_grad(&x0);
        let (q_diag, p, x0) = (q_diag.into_primitive(), p.into_primitive(), x0.into_primitive());
        // The same host solve as the inner backend's, keeping Q and P for the backward.
        match MpcBackward.prepare::<C>(guards).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (out, solutions, q_host, p_host) = host_forward::<B>(q_diag, p, x0, &*batch, &slot, lean);
                prep.finish(MpcState { batch, solutions, q: Arc::new(q_host), p: Arc::new(p_host), dtype }, out)
            }
            OpsKind::UnTracked(prep) => prep.finish(host_forward::<B>(q_diag, p, x0, &*batch, &slot, false).0),
        }
    }
}

/// Shape errors of the op's tensor arguments.
#[derive(Debug, thiserror::Error)]
#[error("MPC op: {what} has shape {got:?}, expected {expected:?}")]
pub struct ShapeError {
    what: &'static str,
    got: Vec<usize>,
    expected: Vec<usize>,
}

/// The differentiable MPC on tensors: u*_0 `[B, NU]` for `q_diag` `[B, T+1, NX+NU]`
/// (positive; the networks' cost map adds its floor before the op, and the op itself
/// applies none: a `Tracking` takes these weights as they are), `p` `[B, T+1, NX+NU]` and `x0` `[B, STATE_LEN]` (the quadrotor's
/// `[B, 4]`, `[B, T+1, 16]`, `[B, 13]`). Gradients flow to every input that requires them.
/// The solutions (trajectory, linearisation, statistics) are returned too; under autodiff
/// they may be lean ([`super::batch::is_lean`]).
pub fn mpc_first_input<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    q_diag: Tensor<3>,
    p: Tensor<3>,
    x0: Tensor<2>,
    batch: Arc<Batch<M, NX, NU>>,
) -> Result<(Tensor<2>, Arc<Vec<Solution<M, NX, NU>>>), ShapeError> {
    let n = batch.len();
    let stages = batch.horizon + 1;
    let (nw, ns, _) = HostBatch::dims(&*batch);
    for (what, got, expected) in [
        ("q_diag", q_diag.dims().to_vec(), vec![n, stages, nw]),
        ("p", p.dims().to_vec(), vec![n, stages, nw]),
        ("x0", x0.dims().to_vec(), vec![n, ns]),
    ] {
        if got != expected {
            return Err(ShapeError { what, got, expected });
        }
    }
    let empty: Solutions = Arc::new(Vec::<Solution<M, NX, NU>>::new());
    let slot: SolutionSlot = Arc::new(Mutex::new(empty));
    let out = <Dispatch as MpcBackend>::mpc_first_input(q_diag.into_dispatch(), p.into_dispatch(), x0.into_dispatch(), batch, slot.clone());
    let solutions = slot.lock().expect("MPC solution slot poisoned").clone();
    let solutions = solutions.downcast::<Vec<Solution<M, NX, NU>>>().unwrap_or_else(|_| unreachable!("the op leaves its batch's solutions"));
    Ok((Tensor::from_dispatch(out), solutions))
}

#[cfg(test)]
mod tests {

    use burn::nn::LinearConfig;
    use burn::tensor::Device;

    use super::*;
    use crate::device::{DeviceChoice, init_device};
    use crate::mpc::batch::{test_batch, test_inputs};

    fn tensor3(v: &[f64], shape: [usize; 3], device: &Device) -> Tensor<3> {
        Tensor::<3>::from_data(TensorData::new(v.iter().map(|x| *x as f32).collect::<Vec<_>>(), shape), device)
    }

    fn rounded(v: &[f64]) -> Vec<f64> {
        v.iter().map(|x| *x as f32 as f64).collect()
    }

    /// Gradients through the op on `device` equal the host IFT gradients (on the same
    /// f32-rounded inputs), with and without ∂/∂x̃ (whole and lean solutions).
    fn check_backend(device: Device) {
        check_backend_with(device.clone(), true);
        check_backend_with(device, false);
    }

    fn check_backend_with(device: Device, x0_grad: bool) {
        let device = device.autodiff();
        let batch = Arc::new(test_batch(3, 1, true));
        let (q, p, x0) = test_inputs(&batch, 11);
        let (n, s) = (batch.len(), batch.horizon + 1);
        let tq = tensor3(&q, [n, s, 16], &device).require_grad();
        let tp = tensor3(&p, [n, s, 16], &device).require_grad();
        let tx = Tensor::<2>::from_data(TensorData::new(x0.iter().map(|x| *x as f32).collect::<Vec<_>>(), [n, 13]), &device);
        let tx = if x0_grad { tx.require_grad() } else { tx };
        let w: Vec<f32> = (0..n * 4).map(|i| ((i as f32) * 0.7).sin()).collect();
        let tw = Tensor::<2>::from_data(TensorData::new(w.clone(), [n, 4]), &device);
        let (u0, sols) = mpc_first_input(tq.clone(), tp.clone(), tx.clone(), batch.clone()).unwrap();
        assert_eq!(sols.len(), n);
        assert!(sols.iter().all(|s| crate::mpc::batch::is_lean(s) != x0_grad), "lean exactly when x̃ needs no gradient");
        let grads = (u0.clone() * tw).sum().backward();
        let host_sols = solve_batch(&batch, &rounded(&q), &rounded(&p), &rounded(&x0));
        let host_u0 = first_inputs(&host_sols);
        let got_u0: Vec<f64> = u0.into_data().iter::<f64>().collect();
        for (a, b) in got_u0.iter().zip(&host_u0) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "u0 {a} vs host {b}");
        }
        let w64: Vec<f64> = w.iter().map(|x| *x as f64).collect();
        let host = backward_batch(&batch, &host_sols, &rounded(&q), &rounded(&p), &w64, true);
        for (name, t, want) in [("q", tq.grad(&grads), &host.q), ("p", tp.grad(&grads), &host.p)] {
            let got: Vec<f64> = t.expect("gradient").into_data().iter::<f64>().collect();
            let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(scale > 0.0);
            for (a, b) in got.iter().zip(want.iter()) {
                assert!((a - b).abs() <= 1e-4 * scale, "{name}: {a} vs host {b}");
            }
        }
        if !x0_grad {
            assert!(tx.grad(&grads).is_none());
            return;
        }
        let gx: Vec<f64> = tx.grad(&grads).expect("x0 gradient").into_data().iter::<f64>().collect();
        let scale = host.x0.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (a, b) in gx.iter().zip(&host.x0) {
            assert!((a - b).abs() <= 1e-4 * scale, "x0: {a} vs host {b}");
        }
    }

    #[test]
    fn op_gradient_equals_host_gradient_on_the_cpu_backends() {
        check_backend(init_device(DeviceChoice::Ndarray).unwrap());
        #[cfg(feature = "flex")]
        check_backend(init_device(DeviceChoice::Flex).unwrap());
    }

    #[test]
    fn op_gradient_equals_host_gradient_on_wgpu_when_an_adapter_exists() {
        if let Some(d) = crate::device::wgpu_for_test("MPC op test") {
            check_backend(d);
        }
    }

    #[test]
    fn op_runs_on_untracked_tensors_and_checks_shapes() {
        // Flex where it is built (a second backend beside the gradient tests' NdArray).
        let device = init_device(if cfg!(feature = "flex") { DeviceChoice::Flex } else { DeviceChoice::Ndarray }).unwrap();
        let batch = Arc::new(test_batch(2, 1, false));
        let (q, p, x0) = test_inputs(&batch, 2);
        let (n, s) = (batch.len(), batch.horizon + 1);
        let tx = Tensor::<2>::from_data(TensorData::new(x0.iter().map(|x| *x as f32).collect::<Vec<_>>(), [n, 13]), &device);
        let (u0, sols) = mpc_first_input(tensor3(&q, [n, s, 16], &device), tensor3(&p, [n, s, 16], &device), tx.clone(), batch.clone()).unwrap();
        assert_eq!(u0.dims(), [n, 4]);
        assert!(sols.iter().all(|s| s.lq.dynamics.len() == 10 && s.stats.iterations == 1));
        let err = mpc_first_input(tensor3(&q, [n, s, 16], &device), tensor3(&p[..n * 16 * 10], [n, 10, 16], &device), tx, batch)
            .unwrap_err()
            .to_string();
        assert!(err.contains("p has shape [2, 10, 16], expected [2, 11, 16]"), "{err}");
    }

    #[test]
    fn loss_on_the_op_backpropagates_into_an_upstream_linear_layer() {
        let device = init_device(DeviceChoice::Ndarray).unwrap().autodiff();
        device.seed(3);
        let batch = Arc::new(test_batch(2, 1, false));
        let (_, _, x0) = test_inputs(&batch, 5);
        let (n, s) = (batch.len(), batch.horizon + 1);
        let layer = LinearConfig::new(13, s * 32).init(&device);
        let tx = Tensor::<2>::from_data(TensorData::new(x0.iter().map(|x| *x as f32).collect::<Vec<_>>(), [n, 13]), &device);
        let loss_of = |layer: &burn::nn::Linear| {
            let raw = layer.forward(tx.clone()).reshape([n, s, 32]);
            let raw_q = raw.clone().slice([0..n, 0..s, 0..16]);
            let raw_p = raw.slice([0..n, 0..s, 16..32]);
            // Q = floor + scale · softplus(raw), P = tanh(raw): the parameterisation as tensor code.
            let q = burn::tensor::activation::softplus(raw_q, 1.0) * 10.0 + 0.5;
            let p = raw_p.tanh();
            let (u0, _) = mpc_first_input(q, p, tx.clone(), batch.clone()).unwrap();
            u0.powi_scalar(2).sum()
        };
        let loss = loss_of(&layer);
        let grads = loss.backward();
        let gw = layer.weight.grad(&grads).expect("weight gradient");
        let gw: Vec<f64> = gw.into_data().iter::<f64>().collect();
        assert!(gw.iter().all(|v| v.is_finite()));
        let norm = gw.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(norm > 1e-3, "no gradient reached the Linear layer (|g| = {norm})");
    }
}
