//! The differentiable MPC as a layer in your own Burn model: a linear layer maps the state
//! to the MPC's cost weights, the MPC's first input is the layer's output, and Adam fits
//! the layer so that the MPC flies a chosen input. Gradients reach the linear layer through
//! the MPC by the implicit function theorem (src/mpc/op.rs).
//!
//! ```text
//! cargo run --release --example mpc_layer
//! ```

use std::sync::Arc;

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::activation::softplus;
use burn::tensor::{Tensor, TensorData};
use nalgebra::Vector3;
use stac_mpc::device::{DeviceChoice, init_device};
use stac_mpc::mpc::MpcBatch;
use stac_mpc::mpc::MpcConfig;
use stac_mpc::mpc::mpc_first_input;
use stac_mpc::mpc::Reference;
use stac_mpc::quadrotor::{Quadrotor, QuadrotorParams, State, yaw_quat};

fn main() -> anyhow::Result<()> {
    // A batch of 4 problems: the default MPC (T = 10, one SQP iteration, DARE terminal
    // cost), each flying from its own start to the point (0, 0, 1).
    let cfg = MpcConfig::default();
    let model = Quadrotor::new(QuadrotorParams::default())?;
    let n = 4;
    let batch = Arc::new(MpcBatch {
        opts: cfg.sqp_options(),
        horizon: cfg.horizon,
        references: vec![Reference { p: Vector3::new(0.0, 0.0, 1.0), q_d: yaw_quat(0.0) }; n],
        soft: vec![cfg.soft_constraints(&model.params, Vec::new()); n],
        warm_starts: None,
        model: model.clone(),
    });
    let starts: Vec<f32> = (0..n)
        .flat_map(|i| State::at_rest(Vector3::new(0.3 * i as f64 - 0.5, 0.2, 0.8), 0.0).to_array())
        .map(|v| v as f32)
        .collect();

    let device = init_device(DeviceChoice::Ndarray)?.autodiff();
    device.seed(0);
    let stages = cfg.horizon + 1;
    let x0 = Tensor::<2>::from_data(TensorData::new(starts, [n, 13]), &device);
    // The layer: 13 state components → raw Q and P for every stage (2 × 16 per stage).
    let mut layer: Linear = LinearConfig::new(13, stages * 32).init(&device);
    // What the MPC should output: the hover thrust plus 1 N, no torque.
    let hover = model.params.hover_input();
    let want = Tensor::<2>::from_data(TensorData::new([hover[0] as f32 + 1.0, 0.0, 0.0, 0.0].repeat(n), [n, 4]), &device);

    let forward = |layer: &Linear| -> anyhow::Result<Tensor<1>> {
        let raw = layer.forward(x0.clone()).reshape([n, stages, 32]);
        // Q > 0 by a softplus, P bounded by a tanh: any map to positive weights will do.
        let q = softplus(raw.clone().slice([0..n, 0..stages, 0..16]), 1.0) * 10.0 + 0.5;
        let p = raw.slice([0..n, 0..stages, 16..32]).tanh();
        let (u0, _solutions) = mpc_first_input(q, p, x0.clone(), batch.clone())?;
        Ok((u0 - want.clone()).powi_scalar(2).mean())
    };
    let mut optim = AdamConfig::new().init();
    for step in 0..=30 {
        let loss = forward(&layer)?;
        if step % 10 == 0 {
            println!("step {step:>2}: mean squared input error {:.4}", loss.clone().into_scalar::<f32>());
        }
        let grads = GradientsParams::from_grads(loss.backward(), &layer);
        layer = optim.step(1e-2, layer, grads);
    }
    println!("the {} parameters of the layer were trained through the MPC", layer.num_params());
    Ok(())
}
