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

/// Throughput of the MPC (host solves and the Burn op on a device) at one SQP iteration
/// count.
#[derive(Clone, Debug)]
pub struct MpcBench {
    /// Problems per batch.
    pub batch: usize,
    /// SQP iterations per solve.
    pub iterations: usize,
    /// Host forward solves per second.
    pub host_forward_per_s: f64,
    /// Host forward + backward (∂/∂Q, ∂/∂P) per second.
    pub host_forward_backward_per_s: f64,
    /// Host forward + backward with ∂/∂x̃ as well, per second.
    pub host_forward_backward_x0_per_s: f64,
    /// Host backward alone (∂/∂Q, ∂/∂P) on stored solutions, per second.
    pub host_backward_per_s: f64,
    /// Host backward alone with ∂/∂x̃ as well, per second.
    pub host_backward_x0_per_s: f64,
    /// The op on the device: forward (untracked) per second.
    pub op_forward_per_s: f64,
    /// The op on the device under autodiff: forward + backward (∂/∂Q, ∂/∂P) per second.
    pub op_forward_backward_per_s: f64,
    /// The same with ∂/∂x̃ as well.
    pub op_forward_backward_x0_per_s: f64,
    /// Mean PCG relative residual of the forward solves (NaN with Riccati).
    pub mean_pcg_residual: f64,
    /// How many problems of the batch took each gradient path.
    pub paths: crate::mpc::GradientPathCounts,
}

/// A batch of `n` reach problems with the fixed-mpc weights from pseudo-random starts.
pub fn mpc_bench_problem(
    model: &Quadrotor,
    cfg: &crate::mpc::MpcConfig,
    n: usize,
    seed: u64,
) -> (crate::mpc::MpcBatch, Vec<f64>, Vec<f64>, Vec<f64>) {
    use crate::mpc::Reference;
    use crate::quadrotor::{State, yaw_quat};
    use nalgebra::Vector3;
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (q, p) = cfg.fixed_weights(&model.params.hover_input());
    let soft = cfg.soft_constraints(&model.params, Vec::new());
    let batch = crate::mpc::MpcBatch {
        model: model.clone(),
        opts: cfg.sqp_options(),
        horizon: cfg.horizon,
        references: vec![Reference { p: Vector3::new(0.0, 0.0, 0.5), q_d: yaw_quat(0.5) }; n],
        soft: vec![soft; n],
        warm_starts: None,
    };
    let flat = |v: &[crate::mpc::VecW]| v.iter().flat_map(|w| w.iter().cloned().collect::<Vec<_>>()).collect::<Vec<f64>>();
    let (qf, pf) = (flat(&q), flat(&p));
    let qs: Vec<f64> = (0..n).flat_map(|_| qf.iter().cloned()).collect();
    let ps: Vec<f64> = (0..n).flat_map(|_| pf.iter().cloned()).collect();
    let x0: Vec<f64> = (0..n)
        .flat_map(|_| {
            let p = Vector3::from_fn(|_, _| 2.0 * rng.random::<f64>() - 1.0);
            State::at_rest(p + Vector3::new(0.0, 0.0, 0.5), 0.0).to_array()
        })
        .collect();
    (batch, qs, ps, x0)
}

/// `n` training resets of the shipped `kind` preset as MPC problems: the MPC starts from
/// the observed state x̃ (the reset state with the preset's observation noise, a generic
/// state: moving, tilted, rotating), with `iterations` SQP iterations and raw network
/// outputs for Q and P drawn uniformly in ±`raw` through the preset's parameterisation
/// (the soft input box is active). In training resets the sphere sits at the midpoint of
/// start and target, at least 0.4 m from the start, where its penalty is all but zero over
/// the 0.2 s horizon; `sphere_ahead_m` moves it onto the line from x̃ to the target with its
/// centre that far from x̃, so that the obstacle constraint is active too. Returns the batch
/// and its flat Q, P `[n, T+1, 16]` and x̃ `[n, 13]`. Used by the gradient tests and
/// `examples/mpc_gradient_errors.rs`.
pub fn mpc_training_problems(
    kind: crate::env::ScenarioKind,
    n: usize,
    iterations: usize,
    seed: u64,
    raw: f64,
    sphere_ahead_m: Option<f64>,
) -> (crate::mpc::MpcBatch, Vec<f64>, Vec<f64>, Vec<f64>) {
    use crate::mpc::{Reference, VecW};
    use rand::{Rng, SeedableRng};
    let preset = crate::preset::Preset::builtin(kind);
    let model = Quadrotor::new(preset.quadrotor.clone()).expect("shipped presets are valid");
    let u_h = model.params.hover_input();
    let mut mpc = preset.mpc.clone();
    mpc.iterations = iterations;
    let env = BatchEnv::new(model.clone(), preset.scenario.clone(), ResetMode::Train, n, false, &mut EnvRng::new(seed, n))
        .expect("shipped presets are valid");
    let batch = crate::mpc::MpcBatch {
        opts: mpc.sqp_options(),
        horizon: mpc.horizon,
        references: (0..n).map(|i| Reference { p: env.target(i).p, q_d: env.target(i).q_d }).collect(),
        soft: (0..n)
            .map(|i| {
                let mut spheres: Vec<crate::mpc::SphereConstraint> = env.obstacle(i).into_iter().map(crate::mpc::SphereConstraint::from).collect();
                if let Some(d) = sphere_ahead_m {
                    let from = env.observed(i).p;
                    let to_goal = env.target(i).p - from;
                    for s in &mut spheres {
                        s.centre = from + to_goal * (d / to_goal.norm().max(1e-9));
                    }
                }
                mpc.soft_constraints(&model.params, spheres)
            })
            .collect(),
        warm_starts: None,
        model,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let (mut q, mut p, mut x0) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..n {
        let mut draw = || (0..=mpc.horizon).map(|_| VecW::from_fn(|_, _| raw * (2.0 * rng.random::<f64>() - 1.0))).collect::<Vec<_>>();
        let (raw_q, raw_p) = (draw(), draw());
        let (qi, pi) = mpc.parameterise(&raw_q, &raw_p, &u_h);
        q.extend(qi.iter().flat_map(|v| v.iter().copied().collect::<Vec<_>>()));
        p.extend(pi.iter().flat_map(|v| v.iter().copied().collect::<Vec<_>>()));
        x0.extend(env.observed(i).to_array());
    }
    (batch, q, p, x0)
}

/// Times `reps` batches of `n` problems on the host and through the op on `device`, at
/// `cfg.iterations` SQP iterations (each figure: the mean rate over `reps` batches; the
/// host's after one untimed solve, each of the op's after one untimed batch of its own).
pub fn bench_mpc(
    model: &Quadrotor,
    cfg: &crate::mpc::MpcConfig,
    device: &Device,
    n: usize,
    reps: usize,
) -> anyhow::Result<MpcBench> {
    use crate::mpc::{backward_batch, solve_batch, solve_batch_for_gradients};
    use crate::mpc::mpc_first_input;
    use burn::tensor::TensorData;
    use std::sync::Arc;
    let (batch, q, p, x0) = mpc_bench_problem(model, cfg, n, 0);
    let grad: Vec<f64> = (0..n * 4).map(|i| ((i % 5) as f64 - 2.0) * 0.1).collect();
    let reps = reps.max(1);
    // As under the op's autodiff: the backward of Q and P reads the lean solutions of
    // `solve_batch_for_gradients`, the backward with x̃ the whole ones of `solve_batch`
    // (also the rollout's forward).
    let warm = solve_batch(&batch, &q, &p, &x0);
    let warm_lean = solve_batch_for_gradients(&batch, &q, &p, &x0);
    let paths = crate::mpc::gradient_path_counts(&warm);
    let rate = |f: &dyn Fn()| {
        let t0 = Instant::now();
        for _ in 0..reps {
            f();
        }
        (n * reps) as f64 / t0.elapsed().as_secs_f64()
    };
    let fwd = rate(&|| {
        let _ = solve_batch(&batch, &q, &p, &x0);
    });
    let residual = warm.iter().map(|s| s.stats.pcg_residual).sum::<f64>() / n as f64;
    let fwd_bwd = rate(&|| {
        let s = solve_batch_for_gradients(&batch, &q, &p, &x0);
        let _ = backward_batch(&batch, &s, &q, &p, &grad, false);
    });
    let fwd_bwd_x0 = rate(&|| {
        let s = solve_batch(&batch, &q, &p, &x0);
        let _ = backward_batch(&batch, &s, &q, &p, &grad, true);
    });
    let bwd = rate(&|| {
        let _ = backward_batch(&batch, &warm_lean, &q, &p, &grad, false);
    });
    let bwd_x0 = rate(&|| {
        let _ = backward_batch(&batch, &warm, &q, &p, &grad, true);
    });

    let stages = cfg.horizon + 1;
    let batch = Arc::new(batch);
    let to32 = |v: &[f64]| v.iter().map(|x| *x as f32).collect::<Vec<f32>>();
    let make = |device: &Device| {
        (
            Tensor::<3>::from_data(TensorData::new(to32(&q), [n, stages, 16]), device),
            Tensor::<3>::from_data(TensorData::new(to32(&p), [n, stages, 16]), device),
            Tensor::<2>::from_data(TensorData::new(to32(&x0), [n, 13]), device),
        )
    };
    // The op's figures, like the host's, follow one untimed batch of their own.
    let op_forward = || -> anyhow::Result<()> {
        let (tq, tp, tx) = make(device);
        let (u, _) = mpc_first_input(tq, tp, tx, batch.clone())?;
        let _ = u.sum().into_scalar::<f32>();
        Ok(())
    };
    op_forward()?;
    let t0 = Instant::now();
    for _ in 0..reps {
        op_forward()?;
    }
    let op_fwd = (n * reps) as f64 / t0.elapsed().as_secs_f64();
    let ad = device.clone().autodiff();
    let op_forward_backward = |with_x0: bool| -> anyhow::Result<()> {
        let (tq, tp, tx) = make(&ad);
        let tq = tq.require_grad();
        let tp = tp.require_grad();
        let tx = if with_x0 { tx.require_grad() } else { tx };
        let (u, _) = mpc_first_input(tq.clone(), tp, tx, batch.clone())?;
        let grads = u.powi_scalar(2).sum().backward();
        let _ = tq.grad(&grads).map(|g| g.sum().into_scalar::<f32>());
        Ok(())
    };
    let timed_backward = |with_x0: bool| -> anyhow::Result<f64> {
        op_forward_backward(with_x0)?;
        let t0 = Instant::now();
        for _ in 0..reps {
            op_forward_backward(with_x0)?;
        }
        Ok((n * reps) as f64 / t0.elapsed().as_secs_f64())
    };
    let op_fwd_bwd = timed_backward(false)?;
    let op_fwd_bwd_x0 = timed_backward(true)?;
    Ok(MpcBench {
        batch: n,
        iterations: cfg.iterations,
        host_forward_per_s: fwd,
        host_forward_backward_per_s: fwd_bwd,
        host_forward_backward_x0_per_s: fwd_bwd_x0,
        host_backward_per_s: bwd,
        host_backward_x0_per_s: bwd_x0,
        op_forward_per_s: op_fwd,
        op_forward_backward_per_s: op_fwd_bwd,
        op_forward_backward_x0_per_s: op_fwd_bwd_x0,
        mean_pcg_residual: residual,
        paths,
    })
}
