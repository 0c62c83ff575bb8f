//! Benchmarks behind `stac bench`: they print figures and never assert times.

use std::time::Instant;

use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Distribution, Tensor};

use crate::device::{DeviceChoice, init_device};
use crate::env::{BatchEnv, OBS_DIM, ResetMode, ScenarioConfig, StepOutcome};
use crate::quadrotor::{Input, Quadrotor};
use crate::rng::EnvRng;

/// Throughput of the batched environment.
#[derive(Clone, Debug)]
pub struct EnvBench {
    /// Environments in the batch.
    pub envs: usize,
    /// Batch steps timed.
    pub steps: usize,
    /// Environment steps per second of `BatchEnv::step` alone.
    pub step_only_per_s: f64,
    /// Environment steps per second of `step` plus writing the `[N, L, 17]` history
    /// (what a policy rollout needs each step).
    pub step_and_history_per_s: f64,
}

/// Times `steps` batch steps of `envs` training environments at the hover input with
/// automatic resets (noise and disturbance as in `cfg`).
pub fn bench_env(model: &Quadrotor, cfg: &ScenarioConfig, envs: usize, steps: usize, seed: u64) -> anyhow::Result<EnvBench> {
    let mut rng = EnvRng::new(seed, envs);
    let mut env = BatchEnv::new(model.clone(), cfg.clone(), ResetMode::Train, envs, true, &mut rng)?;
    // Slight thrust variation so the vehicles move and episodes end in different ways.
    let u: Vec<Input> = (0..envs)
        .map(|i| model.params.hover_input() + Input::new(0.5 * ((i % 7) as f64 - 3.0), 0.0, 0.0, 0.0))
        .collect();
    let mut out = vec![StepOutcome::default(); envs];
    let mut hist = vec![0f32; envs * cfg.history_len * OBS_DIM];
    for _ in 0..10 {
        env.step(&u, &mut rng, &mut out)?;
    }
    let t0 = Instant::now();
    for _ in 0..steps {
        env.step(&u, &mut rng, &mut out)?;
    }
    let step_only = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    for _ in 0..steps {
        env.step(&u, &mut rng, &mut out)?;
        env.write_history(&mut hist)?;
    }
    let with_hist = t0.elapsed().as_secs_f64();
    let total = (envs * steps) as f64;
    Ok(EnvBench { envs, steps, step_only_per_s: total / step_only, step_and_history_per_s: total / with_hist })
}

/// Result of timing one backend.
#[derive(Clone, Debug)]
pub struct BackendBench {
    /// The backend.
    pub device: DeviceChoice,
    /// Forward + backward passes per second, or why it could not run.
    pub passes_per_s: Result<f64, String>,
}

fn mlp(device: &Device) -> [Linear; 3] {
    [
        LinearConfig::new(187, 256).init(device),
        LinearConfig::new(256, 256).init(device),
        LinearConfig::new(256, 64).init(device),
    ]
}

fn forward_backward(layers: &[Linear; 3], x: &Tensor<2>) -> f32 {
    let h = layers[0].forward(x.clone()).tanh();
    let h = layers[1].forward(h).tanh();
    let loss = layers[2].forward(h).powi_scalar(2).mean();
    let grads = loss.backward();
    let g = layers[0].weight.grad(&grads).expect("weight has a gradient");
    g.sum().into_scalar::<f32>()
}

/// Times an MLP 187→256→256→64 (tanh) forward + backward at each batch size on each
/// backend: the shape of the actor/critic heads and of the feature MLP over an 11 × 17
/// history. Each (batch, backend) is timed `reps` times, interleaved across backends so
/// that warm-up and machine noise do not favour one; the best rate is kept.
pub fn bench_backends(choices: &[DeviceChoice], batches: &[usize], iters: usize, reps: usize) -> Vec<(usize, Vec<BackendBench>)> {
    let devices: Vec<Result<Device, String>> = choices
        .iter()
        .map(|&c| {
            init_device(c).map(|d| d.autodiff()).map_err(|e| e.to_string())
        })
        .collect();
    batches
        .iter()
        .map(|&batch| {
            let mut best = vec![0.0f64; choices.len()];
            for _ in 0..reps.max(1) {
                for (k, device) in devices.iter().enumerate() {
                    let Ok(device) = device else { continue };
                    device.seed(0);
                    let layers = mlp(device);
                    let x = Tensor::<2>::random([batch, 187], Distribution::Uniform(-1.0, 1.0), device);
                    for _ in 0..2 {
                        forward_backward(&layers, &x);
                    }
                    let t0 = Instant::now();
                    for _ in 0..iters {
                        forward_backward(&layers, &x);
                    }
                    best[k] = best[k].max(iters as f64 / t0.elapsed().as_secs_f64());
                }
            }
            let rows = choices
                .iter()
                .zip(&devices)
                .zip(&best)
                .map(|((&device, d), &b)| BackendBench { device, passes_per_s: d.as_ref().map(|_| b).map_err(|e| e.clone()) })
                .collect();
            (batch, rows)
        })
        .collect()
}
