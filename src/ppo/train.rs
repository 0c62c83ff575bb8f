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
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::combine::combine;
use super::config::PpoConfig;
use super::gae::{GaeConfig, Rollout, gae};
use super::loss::{PpoLossConfig, explained_variance, gaussian_entropy, gaussian_log_prob, normalize_advantages, policy_loss, value_loss};
use super::normalize::{ObsNormConfig, ObsNormalizer, ReturnNormConfig, ReturnNormalizer};
use crate::device::to_host as host;
use crate::env::{BatchEnv, OBS_DIM, ResetMode, StepOutcome, Termination};
use crate::mpc::MpcBatch;
use crate::nets::policy::{Goal, goals, mpc_batch, mpc_start_rows};
use crate::nets::{ActionScaling, ActorCritic, ActorCriticConfig, CostParameterisation};
use crate::preset::Preset;
use crate::quadrotor::{Input, Quadrotor};
use crate::rng::EnvRng;
use crate::stability::regulariser::{MpcSamples, regulariser_term};
use crate::stability::tight_reg::PairCache;
use crate::stability::RegulariserForm;

mod chunk;
mod metrics;

use chunk::{ChunkCtx, ChunkMetrics, ChunkOut, FreshLeaves, PolicyRows, UpdateAcc};
pub use metrics::IterationMetrics;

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
    /// Episodes that ended early (a crash or a collision).
    terminations: usize,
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
        let mut stats = RolloutStats { returns: vec![], lengths: vec![], successes: 0, terminations: 0, collisions: 0, reward_sum: 0.0, fallbacks: 0 };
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
                    stats.terminations += o.terminated.is_some() as usize;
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
            termination_rate: frac(stats.terminations),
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
