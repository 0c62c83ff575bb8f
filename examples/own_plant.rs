//! Your own plant, outside the crate: a kinematic car (4 states, 2 inputs) defined here,
//! its MPC's cost weights learned by gradient descent through the differentiable MPC op.
//!
//! ```text
//! cargo run --release --example own_plant [adam-steps = 300] [sqp-iterations = 1]
//! ```
//!
//! The car: state [x, y, ψ, v] (position [m], heading [rad], speed [m/s]), input
//! [a, δ] (acceleration [m/s²], steering angle [rad]), wheelbase L, explicit Euler:
//! ```text
//! x⁺ = x + Δt v cos ψ    y⁺ = y + Δt v sin ψ    ψ⁺ = ψ + Δt v tan δ / L    v⁺ = v + Δt a
//! ```
//! The plant provides the step, its chart Jacobians (analytic), the chart (a vector space)
//! and the error to a target state; the second-order terms the gradients need come from
//! the `Plant` trait's central-difference defaults. `check_plant` tests it first.
//!
//! Imitation, as mpc.pytorch's examples do: an expert MPC with hidden weights Q* gives the
//! first input u*_0 at 64 random states; a learner with the same problem and weights
//! Q = exp(θ) (one per decision coordinate, shared over stages) starts from θ = 0 and
//! descends the mean squared difference of its own u*_0 by Adam, the gradient coming
//! through the op's IFT backward. It prints the loss and the weights as it goes, the
//! learned weights over the expert's, and the factor by which the loss fell.
//!
//! What it identifies, measured on this machine (2 cores):
//! - **One SQP iteration (the default, the paper's):** the weights only up to a common
//!   factor. Where the soft box does not bind, one LQ step's u*_0 is unchanged when Q (with
//!   P = 0) is scaled, so the loss has a flat valley: 300 Adam steps take it from 1.4 to
//!   4e-14 (the f32 round-off) in 0.2 s, with learned / expert = 1.152 for five weights
//!   and 1.170 for the sixth (the box's softplus, which does not scale, breaks the tie
//!   only slightly).
//! - **Three SQP iterations (`-- 3000 3`):** the expert's weights themselves. The iterated
//!   solve's nominal moves toward the box, where the softplus (whose γ does not scale with
//!   Q) weighs in, so the valley has a bottom: 3000 Adam steps take the loss from 1.0 to 1.1e-14
//!   in 10 s, with learned / expert = 1.000 for all six (300 steps: 3.6e-5, ratios
//!   1.055–1.069).

use std::sync::Arc;
use std::time::Instant;

use burn::tensor::{Tensor, TensorData};
use nalgebra::{Matrix2x4, Matrix4, Vector2, Vector4};
use rand::{Rng, SeedableRng};
use stac_mpc::device::{DeviceChoice, init_device};
use stac_mpc::mpc::{Batch, InputBox, Matrix, Plant, SqpOptions, Tracking, Vector, check_plant, first_inputs, mpc_first_input, solve_batch};

/// A kinematic car (module doc).
#[derive(Clone, Debug)]
struct Car {
    wheelbase_m: f64,
    dt_s: f64,
}

impl Plant<4, 2> for Car {
    type State = Vector4<f64>;
    /// The target state.
    type Reference = Vector4<f64>;
    const STATE_LEN: usize = 4;

    fn state_from_flat(&self, flat: &[f64]) -> Option<Vector4<f64>> {
        (flat.len() == 4).then(|| Vector4::from_column_slice(flat))
    }

    fn is_finite(&self, x: &Vector4<f64>) -> bool {
        x.iter().all(|v| v.is_finite())
    }

    fn step(&self, x: &Vector4<f64>, u: &Vector<2>) -> Vector4<f64> {
        let (psi, v) = (x[2], x[3]);
        x + Vector4::new(v * psi.cos(), v * psi.sin(), v * u[1].tan() / self.wheelbase_m, u[0]) * self.dt_s
    }

    fn jacobians(&self, x: &Vector4<f64>, u: &Vector<2>) -> (Matrix<4, 4>, Matrix<4, 2>) {
        let (psi, v, dt, l) = (x[2], x[3], self.dt_s, self.wheelbase_m);
        let (s, c) = psi.sin_cos();
        #[rustfmt::skip]
        let a = Matrix4::new(
            1.0, 0.0, -dt * v * s, dt * c,
            0.0, 1.0, dt * v * c, dt * s,
            0.0, 0.0, 1.0, dt * u[1].tan() / l,
            0.0, 0.0, 0.0, 1.0,
        );
        let sec2 = 1.0 / u[1].cos().powi(2);
        #[rustfmt::skip]
        let b = Matrix2x4::new(
            0.0, 0.0, 0.0, dt,
            0.0, 0.0, dt * v * sec2 / l, 0.0,
        ).transpose();
        (a, b)
    }

    fn boxplus(&self, x: &Vector4<f64>, d: &Vector<4>) -> Vector4<f64> {
        x + d
    }

    fn boxminus(&self, y: &Vector4<f64>, x: &Vector4<f64>) -> Vector<4> {
        y - x
    }

    fn nominal_input(&self) -> Vector<2> {
        Vector2::zeros()
    }

    fn input_bounds(&self) -> (Vector<2>, Vector<2>) {
        (Vector2::new(-3.0, -0.5), Vector2::new(3.0, 0.5))
    }

    fn error(&self, x: &Vector4<f64>, r: &Vector4<f64>) -> Vector<4> {
        x - r
    }
}

const BATCH: usize = 64;
const HORIZON: usize = 10;
const NW: usize = 6;

fn main() -> anyhow::Result<()> {
    let iterations: usize = std::env::args().nth(1).map(|a| a.parse()).transpose()?.unwrap_or(300);
    let sqp_iterations: usize = std::env::args().nth(2).map(|a| a.parse()).transpose()?.unwrap_or(1);
    let car = Car { wheelbase_m: 2.5, dt_s: 0.1 };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);

    // The plant's terms against central differences, at a generic point.
    let report = check_plant(&car, &Vector4::new(1.0, -0.5, 0.4, 3.0), &Vector2::new(0.5, 0.1), &Vector4::zeros(), Some(&[1.0, -0.5, 0.4, 3.0]), 1e-6)?;
    let worst = report.terms.iter().map(|t| t.error).fold(0.0, f64::max);
    println!("check_plant: {} terms, worst relative error {worst:.1e}", report.terms.len());
    println!("imitation: {iterations} Adam steps through the op, {sqp_iterations} SQP iteration(s) per solve");

    // The problems: drive to the origin at rest, heading 0, from random states.
    let starts: Vec<f64> = (0..BATCH).flat_map(|_| [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-0.5..0.5), rng.random_range(0.0..1.0)]).collect();
    let batch = Arc::new(Batch {
        model: Tracking(car.clone()),
        opts: SqpOptions { iterations: sqp_iterations, ..SqpOptions::default() },
        horizon: HORIZON,
        references: vec![Vector4::zeros(); BATCH],
        soft: vec![InputBox::of(&car, 1.0, 5.0); BATCH],
        warm_starts: None,
    });
    let stages = HORIZON + 1;
    let per_stage = |w: [f64; NW]| -> Vec<f64> { (0..BATCH * stages).flat_map(|_| w).collect() };
    let zeros = vec![0.0; BATCH * stages * NW];

    // The expert's hidden weights and its first inputs.
    let expert_q = [4.0, 4.0, 2.0, 0.5, 0.3, 3.0];
    let expert = first_inputs(&solve_batch(&batch, &per_stage(expert_q), &zeros, &starts));

    let device = init_device(DeviceChoice::Ndarray)?.autodiff();
    let x0 = Tensor::<2>::from_data(TensorData::new(starts.iter().map(|v| *v as f32).collect::<Vec<_>>(), [BATCH, 4]), &device);
    let target = Tensor::<2>::from_data(TensorData::new(expert.iter().map(|v| *v as f32).collect::<Vec<_>>(), [BATCH, 2]), &device);
    let p = Tensor::<3>::zeros([BATCH, stages, NW], &device);

    // Adam on θ (Q = exp θ), by hand: six numbers.
    let (lr, b1, b2) = (0.05, 0.9, 0.999);
    let (mut theta, mut m, mut v) = ([0.0f64; NW], [0.0f64; NW], [0.0f64; NW]);
    let started = Instant::now();
    let mut first_loss = None;
    let mut loss_now = f64::NAN;
    for it in 1..=iterations {
        let raw = Tensor::<3>::from_data(TensorData::new(theta.map(|t| t as f32).to_vec(), [1, 1, NW]), &device).require_grad();
        let q = raw.clone().exp().expand([BATCH, stages, NW]);
        let (u0, _) = mpc_first_input(q, p.clone(), x0.clone(), batch.clone())?;
        let loss = (u0 - target.clone()).powi_scalar(2).mean();
        loss_now = loss.clone().into_scalar::<f32>() as f64;
        first_loss.get_or_insert(loss_now);
        let grads = loss.backward();
        let g: Vec<f64> = raw.grad(&grads).expect("θ's gradient").into_data().iter::<f64>().collect();
        for k in 0..NW {
            m[k] = b1 * m[k] + (1.0 - b1) * g[k];
            v[k] = b2 * v[k] + (1.0 - b2) * g[k] * g[k];
            let (mh, vh) = (m[k] / (1.0 - b1.powi(it as i32)), v[k] / (1.0 - b2.powi(it as i32)));
            theta[k] -= lr * mh / (vh.sqrt() + 1e-8);
        }
        if it == 1 || it % 100 == 0 || it == iterations {
            let q: Vec<String> = theta.iter().map(|t| format!("{:.2}", t.exp())).collect();
            println!("iteration {it:4}  loss {loss_now:.3e}  Q = [{}]", q.join(", "));
        }
    }
    let first = first_loss.unwrap_or(f64::NAN);
    // Where the box is inactive, u*_0 is unchanged when Q (and P = 0) scale together: the
    // weights are identified up to one common factor, which the ratios show.
    let ratios: Vec<String> = theta.iter().zip(expert_q).map(|(t, e)| format!("{:.3}", t.exp() / e)).collect();
    println!("expert Q = {expert_q:?}; learned / expert = [{}]", ratios.join(", "));
    println!(
        "loss {first:.3e} -> {loss_now:.3e}: fell by a factor of {:.1e} in {iterations} iterations, {:.1} s",
        first / loss_now,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
