//! Is the room on `obstacle`'s final error inside what the certificate allows?
//! `examples/gain_schedule.rs` shows that fixed-mpc with its position weights ×k within r of
//! the mean of the network's own noisy window beats fixed-mpc's final error. This example
//! fits a network of a checkpoint's own architecture to that schedule (smoothed: the raw
//! position weight R σ((r − d̄)/w), every other raw output 0, so that far from the target it
//! is fixed-mpc), by least squares on windows flown by fixed-mpc (the critic held to the
//! checkpoint's values), and writes it as a
//! run directory at iteration 0, so that `stac eval` flies it, `stac certify` computes its
//! certificate like any trained policy's, and `stac train --resume` continues it with PPO.
//!
//! ```text
//! cargo run --release --example clone_schedule [checkpoint = checkpoints/stac-obstacle-cpu] [out = runs/clone-schedule] [k = 10] [radius_m = 0.2] [width_m = 0.03] [adam_steps = 3000] [seed = 5] [gain_weight = 0] [gain_decades = 0] [KEY=VALUE ...]
//! ```
//!
//! `gain_weight` β > 0 adds β max(0, log G − log G₀ − D ln 10) to the loss, with G the
//! network's gain bound of the tight certificate (`log_network_gain`, the regulariser's
//! network side), G₀ the checkpoint's and D = `gain_decades`: a fit that looks for a network
//! flying the schedule at no more than 10^D times the checkpoint's gain. D < 0 with a clone
//! as the checkpoint shrinks the clone's gain while it keeps flying the schedule.
//!
//! `adam_steps = 0` fits nothing and only re-wraps the checkpoint as a fresh run (another
//! seed, other overrides).
//!
//! Trailing `KEY=VALUE` arguments override the run's preset as `stac train --set` does
//! (e.g. `stability.ratio_target=1e6`): they shape what PPO does when the run is continued,
//! not the fit.
//!
//! The architecture, the observation normaliser and the preset are the checkpoint's; its
//! weights are only the starting point of the fit. The run starts afresh (fresh Adam
//! states, fresh environments of `seed`). It prints the fit's error on held-out windows.

use std::path::PathBuf;

use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Tensor, TensorData};
use rand::{Rng, SeedableRng};
use stac_mpc::control::Controller;
use stac_mpc::control::mpc::FixedMpcController;
use stac_mpc::device::{DeviceChoice, init_device};
use stac_mpc::env::{BatchEnv, OBS_DIM, ResetMode, StepOutcome};
use stac_mpc::ppo::checkpoint::save;
use stac_mpc::ppo::run::{RunDir, RunInfo};
use stac_mpc::quadrotor::Input;
use stac_mpc::rng::EnvRng;
use stac_mpc::stability::tight_reg::{PairCache, log_network_gain};

fn arg<T: std::str::FromStr>(args: &[String], i: usize, default: T) -> anyhow::Result<T>
where
    T::Err: std::fmt::Display,
{
    match args.get(i) {
        Some(s) => s.parse().map_err(|e| anyhow::anyhow!("argument {} ({s}): {e}", i + 1)),
        None => Ok(default),
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let ck = PathBuf::from(args.first().cloned().unwrap_or_else(|| "checkpoints/stac-obstacle-cpu".into()));
    let out = PathBuf::from(args.get(1).cloned().unwrap_or_else(|| "runs/clone-schedule".into()));
    let k: f64 = arg(&args, 2, 10.0)?;
    let radius: f64 = arg(&args, 3, 0.2)?;
    let width: f64 = arg(&args, 4, 0.03)?;
    let steps: usize = arg(&args, 5, 3000)?;
    let seed: u64 = arg(&args, 6, 5)?;
    let gain_weight: f64 = arg(&args, 7, 0.0)?;
    let gain_decades: f64 = arg(&args, 8, 0.0)?;
    let overrides: Vec<String> = args.iter().skip(9).cloned().collect();
    // adam_steps = 0 fits nothing: it re-wraps the checkpoint as a fresh run (another seed,
    // other overrides).
    anyhow::ensure!(k > 0.0 && radius > 0.0 && width > 0.0, "k, radius_m and width_m must be positive");

    // Refuse an occupied output directory before minutes of fitting.
    RunDir::ensure_free(&out)?;
    let device = init_device(DeviceChoice::Ndarray)?;
    let (mut trainer, ck_origin) = trainer_of(&ck, device.clone(), seed, &overrides)?;
    let preset = trainer.preset.clone();
    let l = preset.scenario.history_len;
    let per = l * OBS_DIM;
    let raw_top = preset.mpc.raw_for_q_multiple(k).ok_or_else(|| anyhow::anyhow!("k = {k} is not reachable by this preset's cost map (k must exceed q_floor_fraction)"))?;

    // Windows flown by fixed-mpc from the training starts, a quarter of them from the
    // evaluation crossing; every step's window of every environment.
    let mut scenario = preset.scenario.clone();
    scenario.train_eval_fraction = 0.25;
    let n = 64;
    let mut rng = EnvRng::new(seed, n);
    let model = stac_mpc::quadrotor::Quadrotor::new(preset.quadrotor.clone())?;
    let mut env = BatchEnv::new(model, scenario, ResetMode::Train, n, true, &mut rng)?;
    let mut ctrl = FixedMpcController::new(preset.mpc.clone(), &env.model().params);
    let mut windows: Vec<f32> = Vec::new();
    let mut u = vec![Input::zeros(); n];
    let mut outcome = vec![StepOutcome::default(); n];
    let mut h = vec![0f32; n * per];
    for _ in 0..3 * preset.scenario.episode_steps {
        env.write_history(&mut h)?;
        windows.extend_from_slice(&h);
        ctrl.act(&env, &mut u);
        env.step(&u, &mut rng, &mut outcome)?;
    }
    let count = windows.len() / per;
    // Targets from the raw (unnormalised) windows: the distance of the mean observed
    // position error over the window.
    let stages = preset.mpc.horizon + 1;
    let target_of = |w: &[f32]| -> (f64, f32) {
        let mut m = [0f64; 3];
        for t in 0..l {
            for (j, mj) in m.iter_mut().enumerate() {
                *mj += w[t * OBS_DIM + j] as f64 / l as f64;
            }
        }
        let d = (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]).sqrt();
        (d, (raw_top / (1.0 + ((d - radius) / width).exp())) as f32)
    };
    let targets: Vec<(f64, f32)> = windows.chunks(per).map(target_of).collect();
    let near = targets.iter().filter(|(d, _)| *d < radius).count();
    println!("{count} windows from fixed-mpc ({near} with the window mean within {radius} m); raw position weight up to {raw_top:.3} (k = {k})");
    let mut normalised = windows;
    if preset.ppo.normalize_obs {
        trainer.obs_norm.normalize_in_place(&mut normalised)?;
    }
    // Every 10th window is held out.
    let (train_idx, test_idx): (Vec<usize>, Vec<usize>) = (0..count).partition(|i| i % 10 != 0);
    let batch_of = |idx: &[usize]| {
        let mut obs = Vec::with_capacity(idx.len() * per);
        let mut tgt = vec![0f32; idx.len() * stages * 32];
        for (b, &i) in idx.iter().enumerate() {
            obs.extend_from_slice(&normalised[i * per..(i + 1) * per]);
            for s in 0..stages {
                for j in 0..3 {
                    tgt[(b * stages + s) * 32 + j] = targets[i].1;
                }
            }
        }
        (obs, tgt)
    };
    let ad = trainer.ad_device.clone();
    let mut net = trainer.net.clone();
    // The critic reads the same token: its values are held to the checkpoint's (relative
    // squared error), so that PPO continuing from the clone starts from a calibrated critic.
    let mut values = Vec::with_capacity(count);
    for chunk in (0..count).collect::<Vec<_>>().chunks(512) {
        let (obs, _) = batch_of(chunk);
        let obs = Tensor::<3>::from_data(TensorData::new(obs, [chunk.len(), l, OBS_DIM]), &ad);
        values.extend(net.heads(obs).value.into_data().iter::<f32>());
    }
    let v_mean = values.iter().map(|v| *v as f64).sum::<f64>() / count as f64;
    let v_var = (values.iter().map(|v| (*v as f64 - v_mean).powi(2)).sum::<f64>() / count as f64).max(1e-12);
    let obs_gains = trainer.observation_gains();
    let state_gain = preset.stability.domain.obs_state_gain_l2();
    let mut pairs = PairCache::default();
    let log_gain_of = |net: &stac_mpc::nets::ActorCritic, pairs: &mut PairCache| -> f64 {
        log_network_gain(net, &obs_gains, state_gain, pairs).into_data().iter::<f32>().next().unwrap_or(f32::NAN) as f64
    };
    let log_g0 = log_gain_of(&net, &mut pairs);
    println!("network gain bound of the checkpoint: log G0 = {log_g0:.3}");
    let log_cap = log_g0 + gain_decades * std::f64::consts::LN_10;
    let mut optim = AdamConfig::new().init();
    let mut draw = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let bsz = 256;
    let started = std::time::Instant::now();
    for step in 0..steps {
        let idx: Vec<usize> = (0..bsz).map(|_| train_idx[draw.random_range(0..train_idx.len())]).collect();
        let (obs, tgt) = batch_of(&idx);
        let obs = Tensor::<3>::from_data(TensorData::new(obs, [bsz, l, OBS_DIM]), &ad);
        let tgt = Tensor::<3>::from_data(TensorData::new(tgt, [bsz, stages, 32]), &ad);
        let v_tgt: Vec<f32> = idx.iter().map(|&i| values[i]).collect();
        let v_tgt = Tensor::<1>::from_data(TensorData::new(v_tgt, [bsz]), &ad);
        let heads = net.heads(obs);
        let mut loss = (heads.raw - tgt).square().mean() + (heads.value - v_tgt).square().mean().div_scalar(v_var as f32);
        if gain_weight > 0.0 {
            let excess = log_network_gain(&net, &obs_gains, state_gain, &mut pairs).sub_scalar(log_cap as f32).clamp_min(0.0);
            loss = loss + excess.mul_scalar(gain_weight as f32);
        }
        let lr = if step < steps * 2 / 3 { 1e-3 } else { 1e-4 };
        if step % 500 == 0 || step + 1 == steps {
            let v: f32 = loss.clone().into_data().iter::<f32>().next().unwrap_or(f32::NAN);
            println!("  Adam step {step}/{steps}: loss {v:.4e}, log G {:.3} ({:.0} s)", log_gain_of(&net, &mut pairs), started.elapsed().as_secs_f64());
        }
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(lr, net, grads);
    }
    // Held-out fit: error of the position weights' raw output, and the schedule's side.
    let mut worst = 0f64;
    let mut sum = 0f64;
    let mut wrong_side = 0usize;
    for chunk in test_idx.chunks(512) {
        let (obs, _) = batch_of(chunk);
        let obs = Tensor::<3>::from_data(TensorData::new(obs, [chunk.len(), l, OBS_DIM]), &ad);
        let raw: Vec<f32> = net.heads(obs).raw.into_data().iter::<f32>().collect();
        for (b, &i) in chunk.iter().enumerate() {
            let got = raw[b * stages * 32] as f64;
            let want = targets[i].1 as f64;
            worst = worst.max((got - want).abs());
            sum += (got - want).powi(2);
            if (got > raw_top / 2.0) != (want > raw_top / 2.0) {
                wrong_side += 1;
            }
        }
    }
    println!(
        "held out ({} windows): rms error of the first stage's x weight (raw) {:.3}, worst {:.3}; on the wrong side of half the schedule: {wrong_side}",
        test_idx.len(),
        (sum / test_idx.len() as f64).sqrt(),
        worst
    );
    let log_g = log_gain_of(&net, &mut pairs);
    println!("network gain bound of the fit: log G = {log_g:.3}, 10^{:.2} times the checkpoint's", (log_g - log_g0) / std::f64::consts::LN_10);
    trainer.net = net;
    let origin = format!("clone of the window schedule k = {k} within {radius} m (width {width} m, gain weight {gain_weight} above 10^{gain_decades} times its gain) on {} ({ck_origin}){}", ck.display(), overrides.iter().map(|o| format!(" --set {o}")).collect::<String>());
    // A run directory at iteration 0 whose checkpoint is the clone: `stac train --resume`
    // continues it with PPO (and the regulariser, if the preset has one).
    let info = RunInfo::now(origin.clone(), seed, &trainer.preset, &format!("{device:?}"));
    let run = RunDir::create(&out, &trainer, &info, &origin)?;
    save(&trainer, &run.root().join(RunDir::CHECKPOINT), &origin)?;
    let o = out.display();
    println!("wrote the run directory {o}: `stac eval --checkpoint {o}`, `stac certify --model {o}/config.toml --checkpoint {o}`, `stac train --resume {o} --iterations N`");
    Ok(())
}

/// A fresh trainer of the checkpoint's preset (seed `seed`, fresh Adam states, iteration
/// 0) with the checkpoint's network and normalisers: a new run that starts from the clone.
/// Also the checkpoint's preset origin.
fn trainer_of(ck: &std::path::Path, device: burn::tensor::Device, seed: u64, overrides: &[String]) -> anyhow::Result<(stac_mpc::ppo::train::Trainer, String)> {
    use stac_mpc::ppo::checkpoint::{TrainState, load_net, read_meta, resolve};
    let dir = resolve(ck)?;
    let (meta, preset) = read_meta(&dir)?;
    let preset = preset.with_overrides(overrides)?;
    let state: TrainState = serde_json::from_str(&std::fs::read_to_string(dir.join("state.json"))?)?;
    let mut trainer = stac_mpc::ppo::train::Trainer::new(preset, device, seed)?;
    trainer.net = load_net(&dir, &trainer.preset, &trainer.ad_device)?;
    trainer.obs_norm = state.obs_norm;
    trainer.ret_norm = state.ret_norm;
    Ok((trainer, meta.preset_origin))
}
