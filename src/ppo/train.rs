//! The PPO training loop through the differentiable MPC (docs/design.md, "PPO"; the
//! paper's supplementary table): rollouts of N environments for `rollout_steps` steps with
//! the non-autodiff network, GAE, then `epochs` × `minibatches` Adam steps on
//! ```text
//! L = L_clip + c_v L_V − c_e H + coef · mean max(0, s_target − s)
//! ```
//! where the action mean is recomputed through the MPC op exactly as in the rollout (the
//! same normalised histories, the same x̃, the hover initial guess), so the probability
//! ratio starts at 1 (reported as `ratio_dev` in the metrics and tested).
//!
//! - Actions: a = μ + σ ε in the normalised input space [-1, 1]^4 (ε ~ N(0, I) from the
//!   run's seeded stream, Box–Muller), applied as u = mid + half · a (the simulator
//!   saturates to the input box); the log-probability is of the unclipped a.
//! - Observations are normalised by running statistics updated with every observation
//!   when it is produced (SB3's `VecNormalize`); the stored histories are the normalised
//!   ones, so rollout and update see the same inputs. Rewards are scaled by the running
//!   std of the discounted return. Truncated episodes bootstrap from V(final history).
//! - Gradients: one global L2 norm over all parameters, clipped to `max_grad_norm`.
//! - The regulariser's MPC constants (DARE, DRE: [`crate::stability::metric`]) are
//!   computed for the first `reg_samples` samples of each (shuffled) minibatch.
//! - A non-finite loss or gradient stops the run with [`TrainError::NonFinite`]; the last
//!   checkpoint on disk is untouched.

use std::sync::Arc;
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::combine::combine;
use super::config::PpoConfig;
use super::gae::{GaeConfig, Rollout, gae};
use super::loss::{PpoLossConfig, explained_variance, gaussian_entropy, gaussian_log_prob, normalize_advantages, policy_loss, value_loss};
use super::normalize::{ObsNormConfig, ObsNormalizer, ReturnNormConfig, ReturnNormalizer};
use crate::env::{BatchEnv, OBS_DIM, ResetMode, StepOutcome, Termination};
use crate::mpc::{MpcBatch, with_linearisation};
use crate::mpc::MpcSolution;
use crate::mpc::VecW;
use crate::nets::policy::{Goal, goals, mpc_batch, mpc_start_rows};
use crate::nets::{ActionScaling, ActorCritic, ActorCriticConfig, CostParameterisation};
use crate::preset::Preset;
use crate::quadrotor::{Input, Quadrotor};
use crate::rng::EnvRng;
use crate::stability::bounds::network_bounds;
use crate::stability::metric::{DareOptions, mpc_bounds};
use crate::stability::tight::{mpc_jacobians, mpc_tight, raw_jacobians};
use crate::stability::tight_reg::{PairCache, log_network_gain, tight_regulariser};
use crate::stability::{RegulariserForm, regulariser};

/// Why training stopped early.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A loss or gradient norm was not finite.
    #[error(
        "iteration {iteration}: the {what} is not finite ({value}); stopping. Checkpoints already on disk are kept: \
         resume from one with a smaller learning rate or regulariser coefficient, or use [stability] form = \"log-spectral\""
    )]
    NonFinite { iteration: usize, what: &'static str, value: f64 },
}

/// One iteration's figures (a line of `metrics.jsonl`). A figure that is undefined in
/// an iteration (no episode ended: `episode_return`, the rates; no regularised sample:
/// `margin_min`) is NaN, written as `null` and read back as NaN.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IterationMetrics {
    /// 1-based iteration.
    pub iteration: usize,
    /// Environment steps so far.
    pub env_steps: usize,
    /// Episodes that ended in this iteration's rollout.
    pub episodes: usize,
    /// Their mean undiscounted (raw) return (NaN if none ended).
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub episode_return: f64,
    /// Mean undiscounted reward per environment step of the rollout (always defined).
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub reward_per_step: f64,
    /// Their mean length [steps].
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub episode_length: f64,
    /// Fraction that timed out within the success radius.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub success_rate: f64,
    /// Fraction that terminated (crash, collision, safety box, tilt).
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub crash_rate: f64,
    /// Fraction that collided with the obstacle.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub collision_rate: f64,
    /// Mean clipped-surrogate loss.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub policy_loss: f64,
    /// Mean value loss.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub value_loss: f64,
    /// Entropy of the policy.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub entropy: f64,
    /// Mean approx-KL.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub approx_kl: f64,
    /// Mean clip fraction.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub clip_fraction: f64,
    /// Explained variance of the values on the rollout.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub explained_variance: f64,
    /// Mean regulariser value (0 with coef 0).
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub regulariser: f64,
    /// Smallest margin s seen in the regularised samples (NaN with coef 0).
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub margin_min: f64,
    /// Mean global norm of the whole gradient (PPO + regulariser) before clipping.
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub grad_norm: f64,
    /// Mean norm of the PPO loss's gradient alone, before clipping (NaN from a log line
    /// without it).
    #[serde(default = "nan", deserialize_with = "crate::io::nan_if_null")]
    pub ppo_grad_norm: f64,
    /// Mean norm of the regulariser's gradient alone, before clipping (0 without one).
    #[serde(default = "nan", deserialize_with = "crate::io::nan_if_null")]
    pub reg_grad_norm: f64,
    /// Mean cosine between the two gradients (negative: the reward asks for what the
    /// regulariser forbids).
    #[serde(default = "nan", deserialize_with = "crate::io::nan_if_null")]
    pub grad_cosine: f64,
    /// Mean share of the PPO gradient in the step, ‖Δ_π‖/(‖Δ_π‖ + ‖Δ_r‖) after clipping
    /// ([`crate::ppo::combine`]): 1 without a regulariser.
    #[serde(default = "nan", deserialize_with = "crate::io::nan_if_null")]
    pub ppo_share: f64,
    /// Fraction of the minibatches whose PPO gradient was projected (`projected` only).
    #[serde(default = "nan", deserialize_with = "crate::io::nan_if_null")]
    pub projected_fraction: f64,
    /// max |ratio − 1| on the first minibatch before any step (should be ≈ 0).
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub ratio_dev: f64,
    /// MPC solves that fell back to hover in the rollout.
    pub mpc_fallbacks: usize,
    /// Update solves whose gradient went through their unrolled SQP steps (not converged;
    /// every solve at one SQP iteration); 0 from a log line without it.
    #[serde(default)]
    pub mpc_grad_unrolled: usize,
    /// Update solves whose gradient is the fixed-point IFT (converged, see
    /// `mpc.fixed_point_tol`).
    #[serde(default)]
    pub mpc_grad_fixed_point: usize,
    /// Update solves with a zero gradient (fallbacks).
    #[serde(default)]
    pub mpc_grad_zero: usize,
    /// Policy σ (mean over the 4 inputs).
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub action_std: f64,
    /// The learning rate this iteration's Adam steps took (NaN from a log line without it).
    #[serde(default = "nan", deserialize_with = "crate::io::nan_if_null")]
    pub learning_rate: f64,
    /// Adam steps this iteration took (epochs × minibatches unless `ppo.kl_early_stop` cut
    /// it short; 0 from a log line without it).
    #[serde(default)]
    pub adam_steps: usize,
    /// Rollout wall time [s].
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub rollout_s: f64,
    /// Update wall time [s].
    #[serde(deserialize_with = "crate::io::nan_if_null")]
    pub update_s: f64,
}

impl IterationMetrics {
    /// The line without the wall-clock fields (what a resumed run must reproduce).
    pub fn without_timings(&self) -> Self {
        Self { rollout_s: 0.0, update_s: 0.0, ..self.clone() }
    }
}

fn nan() -> f64 {
    f64::NAN
}

/// Per-environment episode accumulators (raw reward).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeAccumulators {
    /// Running return per environment (stored bit for bit).
    #[serde(with = "crate::io::exact::vec")]
    pub ret: Vec<f64>,
    /// Running length per environment.
    pub len: Vec<usize>,
}

/// The training state.
pub struct Trainer {
    /// The resolved preset.
    pub preset: Preset,
    /// `preset.ppo`.
    pub cfg: PpoConfig,
    /// The plain device (rollouts).
    pub device: Device,
    /// Its autodiff twin (updates).
    pub ad_device: Device,
    /// The network (on `ad_device`).
    pub net: ActorCritic,
    /// Adam.
    pub optim: burn::optim::ModuleOptimizer,
    /// The regulariser's own Adam (`[stability] gradient = "two-adam"`; created at its
    /// first step).
    pub optim_reg: Option<burn::optim::ModuleOptimizer>,
    /// Observation statistics.
    pub obs_norm: ObsNormalizer,
    /// Return statistics.
    pub ret_norm: ReturnNormalizer,
    /// The environments.
    pub env: BatchEnv,
    /// Their random streams.
    pub env_rng: EnvRng,
    /// Action noise and minibatch shuffling.
    pub rng: ChaCha8Rng,
    /// Completed iterations.
    pub iteration: usize,
    /// The learning rate of the next iteration (`ppo.learning_rate` unless
    /// `ppo.lr_schedule = "kl-adaptive"` moved it).
    pub lr: f64,
    /// Episode accumulators.
    pub episodes: EpisodeAccumulators,
    model: Quadrotor,
    cost: CostParameterisation,
    scaling: ActionScaling,
}

/// Standard normal draws by Box–Muller.
fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn host(t: Tensor<1>) -> Vec<f32> {
    t.into_data().iter::<f32>().collect()
}

fn host2(t: Tensor<2>) -> Vec<f32> {
    t.into_data().iter::<f32>().collect()
}

/// One rollout's buffers, time-major `[T, N, ...]`.
struct Buffers {
    hist: Vec<f32>,
    x0: Vec<f32>,
    goals: Vec<Goal>,
    actions: Vec<f32>,
    logp: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    final_values: Vec<f32>,
}

/// What the rollout measured.
struct RolloutStats {
    returns: Vec<f64>,
    lengths: Vec<usize>,
    successes: usize,
    crashes: usize,
    collisions: usize,
    reward_sum: f64,
    fallbacks: usize,
}

impl Trainer {
    /// A fresh run of `preset` on `device` (a plain device; updates use its autodiff twin).
    pub fn new(preset: Preset, device: Device, seed: u64) -> anyhow::Result<Self> {
        preset.validate()?;
        crate::budget::training(&preset).check()?;
        let net_cfg = preset.net.clone().ok_or_else(|| {
            anyhow::anyhow!("the preset has no [net] section: there is no network to train (fixed-mpc has none; evaluate it with `stac eval --controller fixed-mpc`)")
        })?;
        let cfg = preset.ppo.clone();
        let model = Quadrotor::new(preset.quadrotor.clone())?;
        let ad_device = device.clone().autodiff();
        let net = ActorCriticConfig::from_net(&net_cfg, preset.scenario.history_len, preset.mpc.horizon).init_seeded(&ad_device, seed);
        let mut env_rng = EnvRng::new(seed, cfg.n_envs);
        let env = BatchEnv::new(model.clone(), preset.scenario.clone(), ResetMode::Train, cfg.n_envs, true, &mut env_rng)?;
        let mut obs_norm = ObsNormalizer::new(OBS_DIM, ObsNormConfig { clip: cfg.clip_obs, ..ObsNormConfig::default() });
        let ret_norm = ReturnNormalizer::new(cfg.n_envs, ReturnNormConfig { gamma: cfg.gamma, clip: cfg.clip_reward, ..ReturnNormConfig::default() });
        if cfg.normalize_obs {
            obs_norm.update(&Self::newest_obs(&env))?;
        }
        let cost = CostParameterisation::new(&preset.mpc, &preset.quadrotor);
        let scaling = ActionScaling::new(&model.params);
        Ok(Self {
            optim: AdamConfig::new().init(),
            optim_reg: None,
            obs_norm,
            ret_norm,
            env,
            env_rng,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_0F_AC71_0E5),
            iteration: 0,
            lr: cfg.learning_rate,
            episodes: EpisodeAccumulators { ret: vec![0.0; cfg.n_envs], len: vec![0; cfg.n_envs] },
            cfg,
            preset,
            device,
            ad_device,
            net,
            model,
            cost,
            scaling,
        })
    }

    /// The newest observation of every environment `[N, 17]`.
    fn newest_obs(env: &BatchEnv) -> Vec<f32> {
        let (n, l) = (env.n_envs(), env.history_len());
        let mut buf = vec![0f32; n * l * OBS_DIM];
        env.write_history(&mut buf).expect("buffer sized for the history");
        (0..n).flat_map(|i| buf[(i * l + l - 1) * OBS_DIM..(i * l + l) * OBS_DIM].to_vec()).collect()
    }

    fn normalise(&self, hist: &mut [f32]) {
        if self.cfg.normalize_obs {
            self.obs_norm.normalize_in_place(hist).expect("rows of OBS_DIM");
        }
    }

    /// The input gains of L_Γ ([`crate::nets::policy::observation_gains`]).
    pub fn observation_gains(&self) -> Vec<f32> {
        let norm = self.cfg.normalize_obs.then_some(&self.obs_norm);
        crate::nets::policy::observation_gains(norm, self.preset.scenario.kind == crate::env::ScenarioKind::Obstacle)
    }

    fn values_of(&self, net: &ActorCritic, hist: Vec<f32>, rows: usize) -> Vec<f32> {
        let l = self.env.history_len();
        let t = Tensor::<3>::from_data(TensorData::new(hist, [rows, l, OBS_DIM]), &self.device);
        host(net.heads(t).value)
    }

    fn rollout(&mut self, t_max: usize, progress: &mut dyn FnMut(usize)) -> anyhow::Result<(Buffers, Vec<f32>, RolloutStats)> {
        let (n, l) = (self.cfg.n_envs, self.env.history_len());
        let per = l * OBS_DIM;
        let net = self.net.valid();
        let log_std = host(net.log_std.val());
        let std: Vec<f64> = log_std.iter().map(|v| (*v as f64).exp()).collect();
        let mut b = Buffers {
            hist: Vec::with_capacity(t_max * n * per),
            x0: Vec::with_capacity(t_max * n * 13),
            goals: Vec::with_capacity(t_max * n),
            actions: Vec::with_capacity(t_max * n * 4),
            logp: Vec::with_capacity(t_max * n),
            values: Vec::with_capacity(t_max * n),
            rewards: Vec::with_capacity(t_max * n),
            terminated: Vec::with_capacity(t_max * n),
            truncated: Vec::with_capacity(t_max * n),
            final_values: vec![0.0; t_max * n],
        };
        let mut stats = RolloutStats { returns: vec![], lengths: vec![], successes: 0, crashes: 0, collisions: 0, reward_sum: 0.0, fallbacks: 0 };
        let mut out = vec![StepOutcome::default(); n];
        for step in 0..t_max {
            let mut hist = vec![0f32; n * per];
            self.env.write_history(&mut hist)?;
            self.normalise(&mut hist);
            let x0 = mpc_start_rows(&self.env);
            let goals = goals(&self.env);
            let rows = PolicyRows { cost: &self.cost, scaling: &self.scaling, model: &self.model, mpc: &self.preset.mpc, device: &self.device, history_len: l };
            let (mean, values, fallbacks) = rows.eval_shared(&net, &hist, &x0, &goals, self.cfg.rollout_chunks)?;
            stats.fallbacks += fallbacks;
            let actions: Vec<f32> = mean.iter().enumerate().map(|(k, m)| (*m as f64 + std[k % 4] * normal(&mut self.rng)) as f32).collect();
            let a_t = Tensor::<2>::from_data(TensorData::new(actions.clone(), [n, 4]), &self.device);
            let mean_t = Tensor::<2>::from_data(TensorData::new(mean, [n, 4]), &self.device);
            let logp = host(gaussian_log_prob(a_t, mean_t, net.log_std.val()));
            let inputs: Vec<Input> = actions.chunks(4).map(|a| self.scaling.denormalise(&[a[0], a[1], a[2], a[3]])).collect();
            b.values.extend(values);
            self.env.step(&inputs, &mut self.env_rng, &mut out)?;
            let raw: Vec<f32> = out.iter().map(|o| o.reward as f32).collect();
            let dones: Vec<bool> = out.iter().map(|o| o.done()).collect();
            let mut trunc_rows = Vec::new();
            for (i, o) in out.iter().enumerate() {
                self.episodes.ret[i] += o.reward;
                self.episodes.len[i] += 1;
                stats.reward_sum += o.reward;
                if o.done() {
                    stats.returns.push(self.episodes.ret[i]);
                    stats.lengths.push(self.episodes.len[i]);
                    stats.successes += (o.truncated && o.position_error_m < self.preset.scenario.success_radius_m) as usize;
                    stats.crashes += o.terminated.is_some() as usize;
                    stats.collisions += (o.terminated == Some(Termination::Collision)) as usize;
                    self.episodes.ret[i] = 0.0;
                    self.episodes.len[i] = 0;
                }
                if o.truncated && o.terminated.is_none() {
                    trunc_rows.push(i);
                }
            }
            if !trunc_rows.is_empty() {
                let mut fin = vec![0f32; trunc_rows.len() * per];
                for (k, i) in trunc_rows.iter().enumerate() {
                    self.env.write_final_history(*i, &mut fin[k * per..(k + 1) * per]);
                }
                self.normalise(&mut fin);
                for (k, v) in self.values_of(&net, fin, trunc_rows.len()).into_iter().enumerate() {
                    b.final_values[step * n + trunc_rows[k]] = v;
                }
            }
            let rewards = if self.cfg.normalize_reward {
                self.ret_norm.update(&raw, &dones)?;
                self.ret_norm.normalize(&raw)
            } else {
                raw
            };
            if self.cfg.normalize_obs {
                self.obs_norm.update(&Self::newest_obs(&self.env))?;
            }
            b.hist.extend(hist);
            b.x0.extend(x0);
            b.goals.extend(goals);
            b.actions.extend(actions);
            b.logp.extend(logp);
            b.rewards.extend(rewards);
            b.terminated.extend(out.iter().map(|o| o.terminated.is_some()));
            b.truncated.extend(out.iter().map(|o| o.truncated));
            progress(step + 1);
        }
        let mut hist = vec![0f32; n * per];
        self.env.write_history(&mut hist)?;
        self.normalise(&mut hist);
        let last = self.values_of(&net, hist, n);
        let mut fallbacks = [stats.fallbacks as f64];
        crate::dist::Dist::current().all_reduce_sum(&mut fallbacks);
        stats.fallbacks = fallbacks[0] as usize;
        Ok((b, last, stats))
    }

    /// Runs one iteration (rollout + update); `progress(phase, done, total)` is called as
    /// the work advances (phase 0: rollout steps, 1: minibatches).
    pub fn iterate(&mut self, progress: &mut dyn FnMut(usize, usize, usize)) -> anyhow::Result<IterationMetrics> {
        let (n, t_max) = (self.cfg.n_envs, self.cfg.rollout_steps);
        let t0 = Instant::now();
        let (b, last, stats) = self.rollout(t_max, &mut |s| progress(0, s, t_max))?;
        let rollout_s = t0.elapsed().as_secs_f64();
        let adv = gae(
            &GaeConfig { gamma: self.cfg.gamma, lambda: self.cfg.gae_lambda },
            &Rollout {
                steps: t_max,
                envs: n,
                rewards: &b.rewards,
                values: &b.values,
                terminated: &b.terminated,
                truncated: &b.truncated,
                final_values: &b.final_values,
                last_values: &last,
            },
        )?;
        let ev = explained_variance(&b.values, &adv.returns);
        // Update.
        let t1 = Instant::now();
        let total = n * t_max;
        let mut acc = UpdateAcc::default();
        let steps_total = self.cfg.epochs * self.cfg.minibatches;
        let mut done_steps = 0;
        'epochs: for epoch in 0..self.cfg.epochs {
            let perm = self.permutation(total);
            for mb in 0..self.cfg.minibatches {
                let idx = &perm[mb * total / self.cfg.minibatches..(mb + 1) * total / self.cfg.minibatches];
                let kl_before = acc.approx_kl;
                self.update_minibatch(&b, &adv, idx, epoch == 0 && mb == 0, &mut acc)?;
                done_steps += 1;
                progress(1, done_steps, steps_total);
                if self.cfg.stops_early(acc.approx_kl - kl_before) {
                    break 'epochs;
                }
            }
        }
        self.iteration += 1;
        let update_s = t1.elapsed().as_secs_f64();
        let c = acc.count.max(1) as f64;
        let learning_rate = self.lr;
        self.lr = self.cfg.next_learning_rate(self.lr, acc.approx_kl / c);
        let ne = stats.returns.len();
        let frac = |k: usize| if ne == 0 { f64::NAN } else { k as f64 / ne as f64 };
        Ok(IterationMetrics {
            iteration: self.iteration,
            env_steps: self.iteration * total,
            episodes: ne,
            episode_return: if ne == 0 { f64::NAN } else { stats.returns.iter().sum::<f64>() / ne as f64 },
            reward_per_step: stats.reward_sum / total as f64,
            episode_length: if ne == 0 { f64::NAN } else { stats.lengths.iter().sum::<usize>() as f64 / ne as f64 },
            success_rate: frac(stats.successes),
            crash_rate: frac(stats.crashes),
            collision_rate: frac(stats.collisions),
            policy_loss: acc.policy_loss / c,
            value_loss: acc.value_loss / c,
            entropy: acc.entropy / c,
            approx_kl: acc.approx_kl / c,
            clip_fraction: acc.clip_fraction / c,
            explained_variance: ev,
            regulariser: if acc.reg_count == 0 { 0.0 } else { acc.regulariser / acc.reg_count as f64 },
            margin_min: if acc.reg_count == 0 { f64::NAN } else { acc.margin_min },
            grad_norm: acc.grad_norm / c,
            ppo_grad_norm: acc.ppo_grad_norm / c,
            reg_grad_norm: acc.reg_grad_norm / c,
            grad_cosine: acc.grad_cosine / c,
            ppo_share: acc.ppo_share / c,
            projected_fraction: acc.projected as f64 / c,
            ratio_dev: acc.ratio_dev,
            mpc_fallbacks: stats.fallbacks,
            mpc_grad_unrolled: acc.paths.unrolled,
            mpc_grad_fixed_point: acc.paths.fixed_point,
            mpc_grad_zero: acc.paths.zero,
            action_std: host(self.net.log_std.val().exp().mean())[0] as f64,
            learning_rate,
            adam_steps: done_steps,
            rollout_s,
            update_s,
        })
    }
}

/// The rollout's policy evaluation on the plain device.
struct PolicyRows<'a> {
    cost: &'a CostParameterisation,
    scaling: &'a ActionScaling,
    model: &'a Quadrotor,
    mpc: &'a crate::mpc::MpcConfig,
    device: &'a Device,
    history_len: usize,
}

impl PolicyRows<'_> {
    /// [`PolicyRows::eval`] of this rank's share of the rows, all-gathered (one process:
    /// every row), and this rank's count of fallbacks. Each row's numbers are those of one
    /// pass, so every rank gets the same values as one process ([`crate::dist`]).
    fn eval_shared(&self, net: &ActorCritic, hist: &[f32], x0: &[f32], goals: &[Goal], chunks: usize) -> anyhow::Result<(Vec<f32>, Vec<f32>, usize)> {
        let dist = crate::dist::Dist::current();
        if !dist.is_parallel() {
            return self.eval(net, hist, x0, goals, chunks);
        }
        let (n, per) = (goals.len(), self.history_len * OBS_DIM);
        let r = dist.share(n);
        let (mean, values, fallbacks) = if r.is_empty() {
            (Vec::new(), Vec::new(), 0)
        } else {
            self.eval(net, &hist[r.start * per..r.end * per], &x0[r.start * 13..r.end * 13], &goals[r.clone()], chunks)?
        };
        // One gather of [mean(4), value] rows; the fallbacks are this rank's (the rollout
        // sums them over the ranks once, at its end).
        let rows: Vec<f32> = mean.chunks(4).zip(&values).flat_map(|(m, v)| m.iter().copied().chain(std::iter::once(*v))).collect();
        let all = dist.all_gather(&rows, n, 5);
        let mean = all.chunks(5).flat_map(|r| r[..4].to_vec()).collect();
        let values = all.chunks(5).map(|r| r[4]).collect();
        Ok((mean, values, fallbacks))
    }

    /// The policy mean `[n, 4]`, the value `[n]` and the count of MPC fallbacks for n
    /// normalised histories, start rows x̃ `[n, 13]` and goals, evaluated as `chunks`
    /// chunks of rows in parallel. Every row's numbers are those of one pass: each op of
    /// the network and the MPC works row by row.
    fn eval(&self, net: &ActorCritic, hist: &[f32], x0: &[f32], goals: &[Goal], chunks: usize) -> anyhow::Result<(Vec<f32>, Vec<f32>, usize)> {
        let n = goals.len();
        let chunks = chunks.clamp(1, n.max(1));
        let (l, per) = (self.history_len, self.history_len * OBS_DIM);
        let outs: Vec<(Vec<f32>, Vec<f32>, usize)> = (0..chunks)
            .into_par_iter()
            .map(|c| {
                let r = c * n / chunks..(c + 1) * n / chunks;
                let k = r.len();
                let obs = Tensor::<3>::from_data(TensorData::new(hist[r.start * per..r.end * per].to_vec(), [k, l, OBS_DIM]), self.device);
                let heads = net.heads(obs);
                let batch = Arc::new(mpc_batch(self.model, self.mpc, &goals[r.clone()]));
                let x0_t = Tensor::<2>::from_data(TensorData::new(x0[r.start * 13..r.end * 13].to_vec(), [k, 13]), self.device);
                let pm = net.action_mean(&heads, self.cost, self.scaling, x0_t, batch)?;
                let fallbacks = pm.solutions.iter().filter(|s| s.stats.fallback.is_some()).count();
                Ok((host2(pm.mean), host(heads.value), fallbacks))
            })
            .collect::<anyhow::Result<_>>()?;
        let mut all = (Vec::with_capacity(n * 4), Vec::with_capacity(n), 0);
        for (mean, value, fallbacks) in outs {
            all.0.extend(mean);
            all.1.extend(value);
            all.2 += fallbacks;
        }
        Ok(all)
    }
}

/// Gives every tracked parameter a fresh autodiff leaf (same [`burn::module::ParamId`],
/// same values), so that each chunk of a minibatch builds a graph of its own.
struct FreshLeaves;

impl burn::module::ModuleMapper for FreshLeaves {
    fn map_float<const D: usize>(&mut self, param: burn::module::Param<Tensor<D>>) -> burn::module::Param<Tensor<D>> {
        param.map(|t| if t.is_require_grad() { t.detach().require_grad() } else { t })
    }
}

/// What every chunk of a minibatch reads (all shared, read-only).
struct ChunkCtx<'a> {
    cfg: &'a PpoConfig,
    cost: &'a CostParameterisation,
    scaling: &'a ActionScaling,
    model: &'a Quadrotor,
    preset: &'a Preset,
    device: &'a Device,
    ad_device: &'a Device,
    obs_gains: Vec<f32>,
    history_len: usize,
    /// The rollout's returns R_t `[T, N]`.
    returns: &'a [f32],
    /// Samples in the whole minibatch.
    m: usize,
    /// The iteration's first minibatch (the ratio check).
    first: bool,
}

/// A chunk's share of the minibatch metrics (means weighted by m_c/m).
#[derive(Default)]
struct ChunkMetrics {
    policy_loss: f64,
    value_loss: f64,
    entropy: f64,
    approx_kl: f64,
    clip_fraction: f64,
    /// max |ρ − 1| (first minibatch only).
    ratio_dev: f64,
}

impl ChunkMetrics {
    fn add(&mut self, o: &ChunkMetrics) {
        self.policy_loss += o.policy_loss;
        self.value_loss += o.value_loss;
        self.entropy += o.entropy;
        self.approx_kl += o.approx_kl;
        self.clip_fraction += o.clip_fraction;
        self.ratio_dev = self.ratio_dev.max(o.ratio_dev);
    }
}

/// One chunk's gradients and contributions (also their sum over a minibatch's chunks).
struct ChunkOut {
    /// The gradient of the PPO loss (surrogate, value, entropy).
    grads: GradientsParams,
    /// The regulariser's gradient (the chunk that carries it), combined with `grads` by
    /// [`combine`].
    reg_grads: Option<GradientsParams>,
    /// Its share of the loss (the regulariser's value included).
    loss: f64,
    metrics: ChunkMetrics,
    paths: crate::mpc::GradientPathCounts,
    /// The regulariser's value and margin (the chunk that carries it).
    reg: Option<(f64, f64)>,
}

impl ChunkCtx<'_> {
    /// Forward and backward of the samples `idx` (normalised advantages `adv`) on `net`, a
    /// copy with fresh leaves; `pairs` is given to the chunk that carries the entropy and
    /// the regulariser.
    fn run(&self, net: ActorCritic, b: &Buffers, idx: &[usize], adv: &[f32], pairs: Option<&mut PairCache>) -> anyhow::Result<ChunkOut> {
        let cfg = self.cfg;
        let mc = idx.len();
        let w = mc as f64 / self.m as f64;
        let loss_cfg = PpoLossConfig { clip_range: cfg.clip_range, log_ratio_clamp: cfg.log_ratio_clamp, clip_value_loss: cfg.clip_value_loss };
        let gather = |src: &[f32], w: usize| idx.iter().flat_map(|&i| src[i * w..(i + 1) * w].iter().copied()).collect::<Vec<f32>>();
        let dev = self.ad_device;
        let t1d = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [mc]), dev);
        let actions = Tensor::<2>::from_data(TensorData::new(gather(&b.actions, 4), [mc, 4]), dev);
        let (heads, pm, batch) = self.forward(&net, b, idx)?;
        let paths = crate::mpc::gradient_path_counts(&pm.solutions);
        let new_logp = gaussian_log_prob(actions, pm.mean.clone(), net.log_std.val());
        let old_logp = t1d(gather(&b.logp, 1));
        let ratio_dev = if self.first { host((new_logp.clone().detach() - old_logp.clone()).exp().sub_scalar(1.0).abs().max())[0] as f64 } else { 0.0 };
        let pl = policy_loss(new_logp, old_logp, t1d(adv.to_vec()), &loss_cfg);
        let vl = value_loss(heads.value.clone(), t1d(gather(&b.values, 1)), t1d(gather(self.returns, 1)), &loss_cfg);
        let mut loss = (pl.loss.clone() + vl.clone() * cfg.vf_coef) * w;
        let mut entropy = 0.0;
        let (mut reg, mut reg_grads) = (None, None);
        if let Some(pairs) = pairs {
            let ent = gaussian_entropy(net.log_std.val());
            entropy = host(ent.clone().detach())[0] as f64;
            loss = loss - ent * cfg.ent_coef;
            // The regulariser on a graph of its own (fresh leaves of the same parameters),
            // so that its gradient reaches the step as `[stability] gradient` says.
            if self.preset.stability.coef > 0.0 {
                let reg_net = net.clone().map(&mut FreshLeaves);
                let out = if self.preset.stability.form == RegulariserForm::Tight {
                    // The tight form reads the forward's numbers only (its graph is the
                    // network's weights): no second forward.
                    self.regulariser(&reg_net, &heads, &pm, &batch, pairs)
                } else {
                    let k = self.cfg.reg_samples.min(mc);
                    let (heads_k, pm_k, batch_k) = self.forward(&reg_net, b, &idx[..k])?;
                    self.regulariser(&reg_net, &heads_k, &pm_k, &batch_k, pairs)
                };
                if let Some((term, s_min)) = out {
                    reg = Some((host(term.clone().detach())[0] as f64, s_min));
                    reg_grads = Some(GradientsParams::from_grads(term.backward(), &reg_net));
                }
            }
        }
        let loss_value = host(loss.clone().detach())[0] as f64 + reg.map_or(0.0, |r| r.0);
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        let metrics = ChunkMetrics {
            policy_loss: host(pl.loss.detach())[0] as f64 * w,
            value_loss: host(vl.detach())[0] as f64 * w,
            entropy,
            approx_kl: host(pl.approx_kl)[0] as f64 * w,
            clip_fraction: host(pl.clip_fraction)[0] as f64 * w,
            ratio_dev,
        };
        Ok(ChunkOut { grads, reg_grads, loss: loss_value, metrics, paths, reg })
    }

    /// The network's heads and the MPC's action mean for the samples `idx` on `net`.
    fn forward(&self, net: &ActorCritic, b: &Buffers, idx: &[usize]) -> anyhow::Result<(crate::nets::Heads, crate::nets::PolicyMean, Arc<MpcBatch>)> {
        let (l, mc) = (self.history_len, idx.len());
        let gather = |src: &[f32], w: usize| idx.iter().flat_map(|&i| src[i * w..(i + 1) * w].iter().copied()).collect::<Vec<f32>>();
        let dev = self.ad_device;
        let hist = Tensor::<3>::from_data(TensorData::new(gather(&b.hist, l * OBS_DIM), [mc, l, OBS_DIM]), dev);
        let x0 = Tensor::<2>::from_data(TensorData::new(gather(&b.x0, 13), [mc, 13]), dev);
        let goals: Vec<Goal> = idx.iter().map(|&i| b.goals[i]).collect();
        let batch = Arc::new(mpc_batch(self.model, &self.preset.mpc, &goals));
        let heads = net.heads(hist);
        let pm = net.action_mean(&heads, self.cost, self.scaling, x0, batch.clone())?;
        Ok((heads, pm, batch))
    }

    /// The stability regulariser on the chunk's first `reg_samples` samples and the
    /// margin its form targets (static-map for `tight`, Theorem 2's otherwise); None when
    /// it is off or no sample has finite MPC constants.
    fn regulariser(&self, net: &ActorCritic, heads: &crate::nets::Heads, pm: &crate::nets::PolicyMean, batch: &MpcBatch, pairs: &mut PairCache) -> Option<(Tensor<1>, f64)> {
        let stab = &self.preset.stability;
        if stab.coef <= 0.0 {
            return None;
        }
        let m = heads.value.dims()[0];
        let k = self.cfg.reg_samples.min(m);
        let stages = self.preset.mpc.horizon + 1;
        let q_host = host(pm.q.clone().detach().slice([0..k, 0..stages, 0..16]).reshape([k * stages * 16]));
        let p_host = host(pm.p.clone().detach().slice([0..k, 0..stages, 0..16]).reshape([k * stages * 16]));
        let stage = |v: &[f32], r: usize| (0..stages).map(|s| VecW::from_fn(|c, _| v[(r * stages + s) * 16 + c] as f64)).collect::<Vec<_>>();
        let dare = DareOptions::default();
        let widen = |v: &[f32]| v.iter().map(|x| *x as f64).collect::<Vec<f64>>();
        let (q_wide, p_wide) = (widen(&q_host), widen(&p_host));
        // The op's solutions under autodiff are lean: their linearisation, rebuilt (the
        // forward's numbers), for the k samples.
        let solutions: Vec<MpcSolution> =
            (0..k).into_par_iter().map(|r| with_linearisation(batch, r, &pm.solutions[r], &q_wide, &p_wide).into_owned()).collect();
        let consts: Vec<(usize, _)> = (0..k)
            .into_par_iter()
            .filter_map(|r| mpc_bounds(self.model, &solutions[r], &stage(&q_host, r), &stage(&p_host, r), &batch.references[r], &dare).ok().map(|c| (r, c)))
            .collect();
        if consts.is_empty() {
            return None;
        }
        if stab.form == RegulariserForm::Tight {
            // The exact MPC side of the tight column on the same samples (four IFT
            // backward passes and four VJPs through the parameterisation), held constant.
            // The backward reads problem b of the batch for solution b: the first k.
            let jacs = mpc_jacobians(batch, &solutions, &q_wide, &p_wide);
            let raw = host(heads.raw.clone().detach().slice([0..k, 0..stages, 0..32]).reshape([k * stages * 32]));
            let raw_jacs = raw_jacobians(self.cost, &raw, &jacs, self.device);
            let tight: Vec<_> = consts.iter().map(|(r, c)| mpc_tight(c, &jacs[*r], &raw_jacs[*r])).collect();
            let log_gain = log_network_gain(net, &self.obs_gains, stab.domain.obs_state_gain_l2(), pairs);
            tight_regulariser(log_gain, &tight, stab.coef, stab.ratio_target).map(|(reg, s)| (reg, s.iter().copied().fold(f64::INFINITY, f64::min)))
        } else {
            let rows: Vec<i64> = consts.iter().map(|(r, _)| *r as i64).collect();
            let rows = Tensor::<1, Int>::from_data(TensorData::new(rows, [consts.len()]), self.ad_device);
            let q_sel = pm.q.clone().select(0, rows);
            let mpc: Vec<_> = consts.into_iter().map(|(_, c)| c).collect();
            let bounds = network_bounds(net, &stab.domain.sound_entry_gains(&self.obs_gains), self.cost, self.history_len, stab.sigma_min);
            let (reg, s) = regulariser(&bounds, q_sel, &mpc, stab);
            Some((reg, host(s.detach().min())[0] as f64))
        }
    }
}

/// Sums over the minibatches of one update.
#[derive(Default)]
struct UpdateAcc {
    policy_loss: f64,
    value_loss: f64,
    entropy: f64,
    approx_kl: f64,
    clip_fraction: f64,
    regulariser: f64,
    grad_norm: f64,
    ppo_grad_norm: f64,
    reg_grad_norm: f64,
    grad_cosine: f64,
    ppo_share: f64,
    projected: usize,
    count: usize,
    reg_count: usize,
    margin_min: f64,
    ratio_dev: f64,
    paths: crate::mpc::GradientPathCounts,
    /// Warm starts of the tight regulariser's spectral norms (one iteration's update).
    pairs: PairCache,
}

/// Throughput of the two phases (`stac bench train`).
#[derive(Clone, Debug, PartialEq)]
pub struct TrainBench {
    /// Environment steps per second in the rollout (network + MPC + simulator).
    pub rollout_steps_per_s: f64,
    /// Samples per second through one minibatch update (forward, MPC, backward, Adam).
    pub update_samples_per_s: f64,
    /// Samples per minibatch (the preset's n_envs · rollout_steps / minibatches).
    pub minibatch: usize,
    /// Minibatches timed.
    pub minibatches: usize,
    /// Rollout steps timed.
    pub steps: usize,
}

impl Trainer {
    /// A random permutation of 0..n from the run's stream (Fisher–Yates).
    fn permutation(&mut self, n: usize) -> Vec<usize> {
        let mut perm: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            let j = self.rng.random_range(0..=i);
            perm.swap(i, j);
        }
        perm
    }

    /// One Adam step on the samples `idx` of a rollout: the gradient of
    /// [`Trainer::minibatch_gradients`] in [`PpoConfig::minibatch_chunks`] chunks, clipped.
    fn update_minibatch(&mut self, b: &Buffers, adv: &super::gae::Advantages, idx: &[usize], first: bool, acc: &mut UpdateAcc) -> anyhow::Result<()> {
        let mut pairs = std::mem::take(&mut acc.pairs);
        let mg = self.minibatch_gradients(b, adv, idx, first, &mut pairs, self.cfg.minibatch_chunks(idx.len()));
        acc.pairs = pairs;
        let ChunkOut { grads, reg_grads, loss, metrics, paths, reg } = mg?;
        if !loss.is_finite() {
            return Err(TrainError::NonFinite { iteration: self.iteration + 1, what: "loss", value: loss }.into());
        }
        let stab = &self.preset.stability;
        let (grads, reg_step, comb) = combine(&self.net, stab.gradient, grads, reg_grads, self.cfg.max_grad_norm, stab.max_grad_norm);
        let gnorm = comb.sum_norm;
        if !gnorm.is_finite() {
            return Err(TrainError::NonFinite { iteration: self.iteration + 1, what: "gradient norm", value: gnorm }.into());
        }
        self.net = self.optim.step(self.lr, self.net.clone(), grads);
        if let Some(reg_step) = reg_step {
            let optim = self.optim_reg.get_or_insert_with(|| AdamConfig::new().init());
            self.net = optim.step(self.cfg.learning_rate, self.net.clone(), reg_step);
        }
        acc.paths.add(&paths);
        if let Some((reg, s_min)) = reg {
            acc.margin_min = if acc.reg_count == 0 { s_min } else { acc.margin_min.min(s_min) };
            acc.regulariser += reg;
            acc.reg_count += 1;
        }
        if first {
            acc.ratio_dev = metrics.ratio_dev;
        }
        acc.policy_loss += metrics.policy_loss;
        acc.value_loss += metrics.value_loss;
        acc.entropy += metrics.entropy;
        acc.approx_kl += metrics.approx_kl;
        acc.clip_fraction += metrics.clip_fraction;
        acc.grad_norm += gnorm;
        acc.ppo_grad_norm += comb.ppo_norm;
        acc.reg_grad_norm += comb.reg_norm;
        acc.grad_cosine += comb.cosine;
        acc.ppo_share += comb.ppo_share;
        acc.projected += comb.projected as usize;
        acc.count += 1;
        Ok(())
    }

    /// The loss gradient of the minibatch `idx`, computed as `chunks` chunks in parallel,
    /// each a forward and backward pass on its own copy of the parameters' autodiff leaves
    /// (Burn merges graphs that share a leaf under one lock, which would serialise their
    /// backward passes). A chunk's loss is its share m_c/m of the minibatch means; the
    /// entropy and the regulariser enter once (chunk 0, whose first `reg_samples` samples
    /// are the minibatch's first); advantages are normalised over the whole minibatch; the
    /// chunk gradients are summed in chunk order.
    ///
    /// In a job of several processes ([`crate::dist`]) this rank takes its contiguous share
    /// of the rows in `chunks` chunks (rank 0's first chunk carries the entropy and the
    /// regulariser), and the sums are all-reduced.
    fn minibatch_gradients(&self, b: &Buffers, adv: &super::gae::Advantages, idx: &[usize], first: bool, pairs: &mut PairCache, chunks: usize) -> anyhow::Result<ChunkOut> {
        let m = idx.len();
        let dist = crate::dist::Dist::current();
        let mine = dist.share(m);
        // The chunks are shared among the ranks: with `chunks` a multiple of the job's size
        // and the rows divisible, rank r's chunks are one process's chunks r·J…(r+1)·J − 1
        // (the same rows, the same numbers; with J = 1 their sum is the same sum).
        let chunks = chunks.div_ceil(dist.size).clamp(1, mine.len().max(1)).min(mine.len());
        // The same op as the one-pass update, on the plain device (the same values).
        let adv_mb: Vec<f32> = idx.iter().map(|&i| adv.advantages[i]).collect();
        let adv_norm = host(normalize_advantages(Tensor::<1>::from_data(TensorData::new(adv_mb, [m]), &self.device), 1e-8));
        let ctx = ChunkCtx {
            cfg: &self.cfg,
            cost: &self.cost,
            scaling: &self.scaling,
            model: &self.model,
            preset: &self.preset,
            device: &self.device,
            ad_device: &self.ad_device,
            obs_gains: self.observation_gains(),
            history_len: self.env.history_len(),
            returns: &adv.returns,
            m,
            first,
        };
        let mut cache = if dist.is_root() { Some(pairs) } else { None };
        let (start, len) = (mine.start, mine.len());
        let jobs: Vec<(ActorCritic, std::ops::Range<usize>, Option<&mut PairCache>)> = (0..chunks)
            .map(|c| (self.net.clone().map(&mut FreshLeaves), start + c * len / chunks..start + (c + 1) * len / chunks, cache.take()))
            .collect();
        let outs: Vec<ChunkOut> = jobs
            .into_par_iter()
            .map(|(net, rows, pairs)| ctx.run(net, b, &idx[rows.clone()], &adv_norm[rows], pairs))
            .collect::<anyhow::Result<_>>()?;
        let mut sum = burn::optim::GradientsAccumulator::<ActorCritic>::new();
        let mut total =
            ChunkOut { grads: GradientsParams::new(), reg_grads: None, loss: 0.0, metrics: ChunkMetrics::default(), paths: Default::default(), reg: None };
        for out in outs {
            sum.accumulate(&self.net, out.grads);
            total.reg_grads = total.reg_grads.or(out.reg_grads);
            total.loss += out.loss;
            total.metrics.add(&out.metrics);
            total.paths.add(&out.paths);
            total.reg = total.reg.or(out.reg);
        }
        total.grads = sum.grads();
        if dist.is_parallel() {
            total = self.all_reduce(total, first, &dist);
        }
        Ok(total)
    }

    /// The sum over the ranks of every rank's [`ChunkOut`]: the gradients (a parameter a
    /// rank has no gradient for counts as zero), the regulariser's gradient and figures
    /// (rank 0's), the loss, the metrics and the gradient-path counts; on the iteration's
    /// `first` minibatch the largest ratio deviation.
    fn all_reduce(&self, out: ChunkOut, first: bool, dist: &crate::dist::Dist) -> ChunkOut {
        let mut flat = flatten_grads(&self.net, &out.grads, &self.device);
        // The regulariser's gradient (rank 0's) travels only when the preset has one; it
        // and the regulariser's figures exist together (`ChunkCtx::run`).
        let with_reg = self.preset.stability.coef > 0.0;
        let len = flat.len();
        if with_reg {
            flat.extend(match &out.reg_grads {
                Some(g) => flatten_grads(&self.net, g, &self.device),
                None => vec![0.0; len],
            });
        }
        dist.all_reduce_sum(&mut flat);
        let (reg_value, reg_margin) = out.reg.unwrap_or((0.0, 0.0));
        let mt = &out.metrics;
        let p = &out.paths;
        let mut scalars = [
            out.loss,
            mt.policy_loss,
            mt.value_loss,
            mt.entropy,
            mt.approx_kl,
            mt.clip_fraction,
            p.unrolled as f64,
            p.fixed_point as f64,
            p.zero as f64,
            out.reg.is_some() as u8 as f64,
            reg_value,
            reg_margin,
        ];
        dist.all_reduce_sum(&mut scalars);
        let grads = unflatten_grads(&self.net, &flat[..len], &self.device);
        let reg_grads = (with_reg && scalars[9] > 0.0).then(|| unflatten_grads(&self.net, &flat[len..], &self.device));
        ChunkOut {
            grads,
            reg_grads,
            loss: scalars[0],
            metrics: ChunkMetrics {
                policy_loss: scalars[1],
                value_loss: scalars[2],
                entropy: scalars[3],
                approx_kl: scalars[4],
                clip_fraction: scalars[5],
                // Measured on the iteration's first minibatch only (every rank knows which).
                ratio_dev: if first { dist.all_reduce_max(mt.ratio_dev) } else { 0.0 },
            },
            paths: crate::mpc::GradientPathCounts { unrolled: scalars[6] as usize, fixed_point: scalars[7] as usize, zero: scalars[8] as usize },
            reg: (scalars[9] > 0.0).then_some((scalars[10], scalars[11])),
        }
    }

    /// For the tests: one rollout of the preset's length, then the gradient of its first
    /// minibatch computed with each chunk count of `chunks`, as (loss, each parameter's
    /// gradient flattened, in the module's order).
    #[cfg(test)]
    pub(super) fn gradients_by_chunks(&mut self, chunks: &[usize]) -> Vec<(f64, Vec<Vec<f32>>)> {
        let (n, t) = (self.cfg.n_envs, self.cfg.rollout_steps);
        let (b, last, _) = self.rollout(t, &mut |_| {}).unwrap();
        let adv = gae(
            &GaeConfig { gamma: self.cfg.gamma, lambda: self.cfg.gae_lambda },
            &Rollout { steps: t, envs: n, rewards: &b.rewards, values: &b.values, terminated: &b.terminated, truncated: &b.truncated, final_values: &b.final_values, last_values: &last },
        )
        .unwrap();
        let perm = self.permutation(n * t);
        let idx = &perm[..n * t / self.cfg.minibatches];
        struct Flatten<'a>(&'a GradientsParams, Vec<Vec<f32>>);
        impl burn::module::ModuleVisitor for Flatten<'_> {
            fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
                self.1.push(self.0.get::<D>(param.id).map(|g| g.into_data().iter::<f32>().collect()).unwrap_or_default());
            }
        }
        chunks
            .iter()
            .map(|&c| {
                let g = self.minibatch_gradients(&b, &adv, idx, true, &mut PairCache::default(), c).unwrap();
                let mut flat = Flatten(&g.grads, Vec::new());
                self.net.visit(&mut flat);
                (g.loss, flat.1)
            })
            .collect()
    }

    /// Times `steps` rollout steps and `minibatches` minibatch updates of the preset's
    /// minibatch size (for `stac bench train`; the run's state advances as in training).
    pub fn bench(&mut self, steps: usize, minibatches: usize) -> anyhow::Result<TrainBench> {
        let full = self.cfg.n_envs * self.cfg.rollout_steps / self.cfg.minibatches;
        let t0 = Instant::now();
        let (b, last, _) = self.rollout(steps.max(1), &mut |_| {})?;
        let rollout_s = t0.elapsed().as_secs_f64();
        let (n, t) = (self.cfg.n_envs, steps.max(1));
        let adv = gae(
            &GaeConfig { gamma: self.cfg.gamma, lambda: self.cfg.gae_lambda },
            &Rollout { steps: t, envs: n, rewards: &b.rewards, values: &b.values, terminated: &b.terminated, truncated: &b.truncated, final_values: &b.final_values, last_values: &last },
        )?;
        let size = full.min(n * t);
        let perm = self.permutation(n * t);
        let mut acc = UpdateAcc::default();
        let t1 = Instant::now();
        for k in 0..minibatches {
            let start = (k * size) % (n * t - size + 1);
            self.update_minibatch(&b, &adv, &perm[start..start + size], k == 0, &mut acc)?;
        }
        let update_s = t1.elapsed().as_secs_f64();
        Ok(TrainBench {
            rollout_steps_per_s: (n * t) as f64 / rollout_s,
            update_samples_per_s: (size * minibatches) as f64 / update_s,
            minibatch: size,
            minibatches,
            steps: t,
        })
    }
}

/// Every parameter's gradient in `grads`, flattened in `module`'s visiting order (zeros for
/// a parameter without one): the buffer the ranks all-reduce.
fn flatten_grads(module: &ActorCritic, grads: &GradientsParams, device: &Device) -> Vec<f32> {
    // One tensor, one copy to the host: a copy per parameter costs more than the reduce.
    struct Flat<'a>(&'a GradientsParams, &'a Device, Vec<Tensor<1>>);
    impl burn::module::ModuleVisitor for Flat<'_> {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            let n = param.val().shape().num_elements();
            self.2.push(match self.0.get::<D>(param.id) {
                Some(g) => g.reshape([n]),
                None => Tensor::<1>::zeros([n], self.1),
            });
        }
    }
    let mut f = Flat(grads, device, Vec::new());
    module.visit(&mut f);
    if f.2.is_empty() {
        return Vec::new();
    }
    let data = Tensor::cat(f.2, 0).into_data();
    match data.as_slice::<f32>() {
        Ok(v) => v.to_vec(),
        Err(_) => data.iter::<f32>().collect(),
    }
}

/// The gradients of [`flatten_grads`]'s layout back as [`GradientsParams`] on `device`.
fn unflatten_grads(module: &ActorCritic, flat: &[f32], device: &Device) -> GradientsParams {
    struct Unflat<'a> {
        flat: &'a [f32],
        at: usize,
        device: &'a Device,
        out: GradientsParams,
    }
    impl burn::module::ModuleVisitor for Unflat<'_> {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            let shape = param.val().shape();
            let n = shape.num_elements();
            let data = TensorData::new(self.flat[self.at..self.at + n].to_vec(), shape);
            self.at += n;
            self.out.register::<D>(param.id, Tensor::<D>::from_data(data, self.device));
        }
    }
    let mut u = Unflat { flat, at: 0, device, out: GradientsParams::new() };
    module.visit(&mut u);
    assert_eq!(u.at, flat.len(), "gradient buffer of {} values for {} parameters", flat.len(), u.at);
    u.out
}
