//! A per-phase profile: one chunk of a PPO minibatch update of `model/stac.toml`'s
//! network, timed phase by phase on one core (a one-thread rayon pool, single-threaded
//! matmul), so that the phases add up to the chunk's time. Inputs are random normalised
//! histories and training-reset MPC problems; the phases are those of the trainer's chunk
//! (`src/ppo/train.rs`): Γ, the δISS block's last token, the actor and critic heads, the
//! cost parameterisation, the MPC op forward, the PPO losses, the backward of everything
//! (the MPC op's IFT backward inside it is also timed alone), and Adam. The tight
//! regulariser (chunk 0 only) and the host gathers are not in it.
//!
//! ```text
//! cargo run --release --example update_phases [rows per chunk = 400] [repetitions = 20]
//! ```

use std::sync::Arc;
use std::time::Instant;

use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Distribution, Tensor, TensorData};
use stac_mpc::bench::mpc_training_problems;
use stac_mpc::device::{DeviceChoice, init_device};
use stac_mpc::env::{OBS_DIM, ScenarioKind};
use stac_mpc::mpc::backward_batch;
use stac_mpc::mpc::mpc_first_input;
use stac_mpc::nets::{ActionScaling, ActorCriticConfig, CostParameterisation};
use stac_mpc::ppo::loss::{PpoLossConfig, gaussian_log_prob, policy_loss, value_loss};
use stac_mpc::preset::Preset;
use stac_mpc::quadrotor::Quadrotor;

fn arg(i: usize, default: usize) -> usize {
    std::env::args().nth(i).map(|s| s.parse().expect("a positive integer")).unwrap_or(default)
}

fn main() -> anyhow::Result<()> {
    // SAFETY: first thing in main, before any other thread exists.
    unsafe { std::env::set_var("MATMUL_NUM_THREADS", "1") };
    let (rows, reps) = (arg(1, 400), arg(2, 20));
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    pool.install(|| run(rows, reps))
}

fn run(rows: usize, reps: usize) -> anyhow::Result<()> {
    let preset = Preset::load(std::path::Path::new("model/stac.toml"))?;
    let (l, t) = (preset.scenario.history_len, preset.mpc.horizon);
    let device = init_device(DeviceChoice::Ndarray)?.autodiff();
    let mut net = ActorCriticConfig::from_net(preset.net.as_ref().expect("stac has a network"), l, t).init_seeded(&device, 0);
    let cost = CostParameterisation::new(&preset.mpc, &preset.quadrotor);
    let scaling = ActionScaling::new(&Quadrotor::new(preset.quadrotor.clone())?.params);
    let (batch, _, _, x0) = mpc_training_problems(ScenarioKind::Reach, rows, preset.mpc.iterations, 7, 2.0, None);
    let batch = Arc::new(batch);
    let x0: Vec<f32> = x0.iter().map(|v| *v as f32).collect();
    let mut optim = AdamConfig::new().init();
    let loss_cfg = PpoLossConfig::default();
    const PHASES: [&str; 10] = ["Γ (features)", "δISS block, last token", "actor head", "critic head", "cost parameterisation", "MPC op forward", "PPO losses", "backward (all)", "  of which the MPC op's IFT backward", "Adam"];
    let mut ms = [0.0f64; 10];
    for rep in 0..=reps {
        let obs = Tensor::<3>::random([rows, l, OBS_DIM], Distribution::Normal(0.0, 1.0), &device);
        let actions = Tensor::<2>::random([rows, 4], Distribution::Uniform(-0.1, 0.1), &device);
        let old_logp = Tensor::<1>::random([rows], Distribution::Normal(2.0, 0.1), &device);
        let adv = Tensor::<1>::random([rows], Distribution::Normal(0.0, 1.0), &device);
        let (old_v, ret) = (Tensor::<1>::random([rows], Distribution::Normal(0.0, 1.0), &device), Tensor::<1>::random([rows], Distribution::Normal(0.0, 1.0), &device));
        let x0_t = Tensor::<2>::from_data(TensorData::new(x0.clone(), [rows, 13]), &device);
        let mut times = [0.0f64; 10];
        let mut clock = Instant::now();
        let mut lap = |k: usize, clock: &mut Instant| {
            times[k] += clock.elapsed().as_secs_f64() * 1e3;
            *clock = Instant::now();
        };
        let p = net.features(obs);
        lap(0, &mut clock);
        let token = net.block.as_ref().expect("transformer").forward_last(p.clone(), p);
        lap(1, &mut clock);
        let raw = net.actor.forward(token.clone()).reshape([rows, t + 1, 32]);
        lap(2, &mut clock);
        let value = net.critic.forward(token).reshape([rows]);
        lap(3, &mut clock);
        let (q, pp) = cost.apply(raw);
        lap(4, &mut clock);
        let (u0, solutions) = mpc_first_input(q.clone(), pp.clone(), x0_t, batch.clone())?;
        lap(5, &mut clock);
        let mean = scaling.normalise(u0);
        let pl = policy_loss(gaussian_log_prob(actions, mean, net.log_std.val()), old_logp, adv, &loss_cfg);
        let loss = pl.loss + value_loss(value, old_v, ret, &loss_cfg) * 0.5;
        lap(6, &mut clock);
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        lap(7, &mut clock);
        // The op's backward alone, on the same solutions, with a unit cotangent.
        let wide = |x: Tensor<3>| x.detach().into_data().iter::<f32>().map(|v| v as f64).collect::<Vec<f64>>();
        let (qh, ph) = (wide(q), wide(pp));
        clock = Instant::now();
        std::hint::black_box(backward_batch(&batch, &solutions, &qh, &ph, &vec![1.0; rows * 4], false));
        lap(8, &mut clock);
        net = optim.step(1e-4, net, grads);
        lap(9, &mut clock);
        if rep > 0 {
            // The first repetition warms the allocator and the caches.
            for (m, t) in ms.iter_mut().zip(times) {
                *m += t / reps as f64;
            }
        }
    }
    let chunk: f64 = ms.iter().enumerate().filter(|(k, _)| *k != 8).map(|(_, v)| v).sum();
    println!("one update chunk of {rows} samples on one core, mean of {reps} repetitions (model/stac.toml's network, T = {t}, L = {l}):");
    println!("  {:<38} {:>9} {:>7}", "phase", "ms", "share");
    for (name, v) in PHASES.iter().zip(ms) {
        println!("  {name:<38} {v:>9.2} {:>6.1} %", 100.0 * v / chunk);
    }
    println!("  {:<38} {chunk:>9.2}   ({:.0} samples/s on one core)", "total", rows as f64 / chunk * 1e3);
    Ok(())
}
