//! One minibatch's gradient in chunks (the samples split across the threads, each chunk's
//! tape and MPC solves its own), the regulariser's part of it, and the sum over the MPI
//! ranks.

use super::*;

/// The rollout's policy evaluation on the plain device.
pub(super) struct PolicyRows<'a> {
    pub(super) cost: &'a CostParameterisation,
    pub(super) scaling: &'a ActionScaling,
    pub(super) model: &'a Quadrotor,
    pub(super) mpc: &'a crate::mpc::MpcConfig,
    pub(super) device: &'a Device,
    pub(super) history_len: usize,
}

impl PolicyRows<'_> {
    /// [`PolicyRows::eval`] of this rank's share of the rows, all-gathered (one process:
    /// every row), and this rank's count of fallbacks. Each row's numbers are those of one
    /// pass, so every rank gets the same values as one process ([`crate::dist`]).
    pub(super) fn eval_shared(&self, net: &ActorCritic, hist: &[f32], x0: &[f32], goals: &[Goal], chunks: usize) -> anyhow::Result<(Vec<f32>, Vec<f32>, usize)> {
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
    pub(super) fn eval(&self, net: &ActorCritic, hist: &[f32], x0: &[f32], goals: &[Goal], chunks: usize) -> anyhow::Result<(Vec<f32>, Vec<f32>, usize)> {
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
                Ok((host(pm.mean), host(heads.value), fallbacks))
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
pub(super) struct FreshLeaves;

impl burn::module::ModuleMapper for FreshLeaves {
    fn map_float<const D: usize>(&mut self, param: burn::module::Param<Tensor<D>>) -> burn::module::Param<Tensor<D>> {
        param.map(|t| if t.is_require_grad() { t.detach().require_grad() } else { t })
    }
}

/// What every chunk of a minibatch reads (all shared, read-only).
pub(super) struct ChunkCtx<'a> {
    pub(super) cfg: &'a PpoConfig,
    pub(super) cost: &'a CostParameterisation,
    pub(super) scaling: &'a ActionScaling,
    pub(super) model: &'a Quadrotor,
    pub(super) preset: &'a Preset,
    pub(super) device: &'a Device,
    pub(super) ad_device: &'a Device,
    pub(super) obs_gains: Vec<f32>,
    pub(super) history_len: usize,
    /// The rollout's returns R_t `[T, N]`.
    pub(super) returns: &'a [f32],
    /// Samples in the whole minibatch.
    pub(super) m: usize,
    /// The iteration's first minibatch (the ratio check).
    pub(super) first: bool,
}

/// A chunk's share of the minibatch metrics (means weighted by m_c/m).
#[derive(Default)]
pub(super) struct ChunkMetrics {
    pub(super) policy_loss: f64,
    pub(super) value_loss: f64,
    pub(super) entropy: f64,
    pub(super) approx_kl: f64,
    pub(super) clip_fraction: f64,
    /// max |ρ − 1| (first minibatch only).
    pub(super) ratio_dev: f64,
}

impl ChunkMetrics {
    pub(super) fn add(&mut self, o: &ChunkMetrics) {
        self.policy_loss += o.policy_loss;
        self.value_loss += o.value_loss;
        self.entropy += o.entropy;
        self.approx_kl += o.approx_kl;
        self.clip_fraction += o.clip_fraction;
        self.ratio_dev = self.ratio_dev.max(o.ratio_dev);
    }
}

/// One chunk's gradients and contributions (also their sum over a minibatch's chunks).
pub(super) struct ChunkOut {
    /// The gradient of the PPO loss (surrogate, value, entropy).
    pub(super) grads: GradientsParams,
    /// The regulariser's gradient (the chunk that carries it), combined with `grads` by
    /// [`combine`].
    pub(super) reg_grads: Option<GradientsParams>,
    /// Its share of the loss (the regulariser's value included).
    pub(super) loss: f64,
    pub(super) metrics: ChunkMetrics,
    pub(super) paths: crate::mpc::GradientPathCounts,
    /// The regulariser's value and margin (the chunk that carries it).
    pub(super) reg: Option<(f64, f64)>,
}

impl ChunkCtx<'_> {
    /// Forward and backward of the samples `idx` (normalised advantages `adv`) on `net`, a
    /// copy with fresh leaves; `pairs` is given to the chunk that carries the entropy and
    /// the regulariser.
    pub(super) fn run(&self, net: ActorCritic, b: &Buffers, idx: &[usize], adv: &[f32], pairs: Option<&mut PairCache>) -> anyhow::Result<ChunkOut> {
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
    pub(super) fn forward(&self, net: &ActorCritic, b: &Buffers, idx: &[usize]) -> anyhow::Result<(crate::nets::Heads, crate::nets::PolicyMean, Arc<MpcBatch>)> {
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
    pub(super) fn regulariser(&self, net: &ActorCritic, heads: &crate::nets::Heads, pm: &crate::nets::PolicyMean, batch: &MpcBatch, pairs: &mut PairCache) -> Option<(Tensor<1>, f64)> {
        let stab = &self.preset.stability;
        if stab.coef <= 0.0 {
            return None;
        }
        let k = self.cfg.reg_samples.min(heads.value.dims()[0]);
        let samples = MpcSamples::from_op(self.model, batch, &pm.solutions, &pm.q, &pm.p, &heads.raw, self.cost, stab.form, k, self.device);
        regulariser_term(net, stab, &self.obs_gains, self.cost, self.history_len, &samples, pm.q.clone(), pairs)
    }
}

/// Sums over the minibatches of one update.
#[derive(Default)]
pub(super) struct UpdateAcc {
    pub(super) policy_loss: f64,
    pub(super) value_loss: f64,
    pub(super) entropy: f64,
    pub(super) approx_kl: f64,
    pub(super) clip_fraction: f64,
    pub(super) regulariser: f64,
    pub(super) grad_norm: f64,
    pub(super) ppo_grad_norm: f64,
    pub(super) reg_grad_norm: f64,
    pub(super) grad_cosine: f64,
    pub(super) ppo_share: f64,
    pub(super) projected: usize,
    pub(super) count: usize,
    pub(super) reg_count: usize,
    pub(super) margin_min: f64,
    pub(super) ratio_dev: f64,
    pub(super) paths: crate::mpc::GradientPathCounts,
    /// Warm starts of the tight regulariser's spectral norms (one iteration's update).
    pub(super) pairs: PairCache,
}

/// The scalars every rank adds up after a minibatch (one all-reduce of one array), by name.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(super) struct Reduced {
    pub(super) loss: f64,
    pub(super) policy_loss: f64,
    pub(super) value_loss: f64,
    pub(super) entropy: f64,
    pub(super) approx_kl: f64,
    pub(super) clip_fraction: f64,
    pub(super) unrolled: f64,
    pub(super) fixed_point: f64,
    pub(super) zero: f64,
    /// Ranks that computed the regulariser (rank 0 only, so 0 or 1).
    pub(super) with_reg: f64,
    pub(super) reg_value: f64,
    pub(super) reg_margin: f64,
}

impl Reduced {
    const LEN: usize = 12;

    pub(super) fn of(out: &ChunkOut) -> Self {
        let (reg_value, reg_margin) = out.reg.unwrap_or((0.0, 0.0));
        let (mt, p) = (&out.metrics, &out.paths);
        Self {
            loss: out.loss,
            policy_loss: mt.policy_loss,
            value_loss: mt.value_loss,
            entropy: mt.entropy,
            approx_kl: mt.approx_kl,
            clip_fraction: mt.clip_fraction,
            unrolled: p.unrolled as f64,
            fixed_point: p.fixed_point as f64,
            zero: p.zero as f64,
            with_reg: out.reg.is_some() as u8 as f64,
            reg_value,
            reg_margin,
        }
    }

    pub(super) fn to_array(self) -> [f64; Self::LEN] {
        [self.loss, self.policy_loss, self.value_loss, self.entropy, self.approx_kl, self.clip_fraction, self.unrolled, self.fixed_point, self.zero, self.with_reg, self.reg_value, self.reg_margin]
    }

    pub(super) fn from_array(a: [f64; Self::LEN]) -> Self {
        let [loss, policy_loss, value_loss, entropy, approx_kl, clip_fraction, unrolled, fixed_point, zero, with_reg, reg_value, reg_margin] = a;
        Self { loss, policy_loss, value_loss, entropy, approx_kl, clip_fraction, unrolled, fixed_point, zero, with_reg, reg_value, reg_margin }
    }
}

impl Trainer {
    /// The sum over the ranks of every rank's [`ChunkOut`]: the gradients (a parameter a
    /// rank has no gradient for counts as zero), the regulariser's gradient and figures
    /// (rank 0's), the loss, the metrics and the gradient-path counts; on the iteration's
    /// `first` minibatch the largest ratio deviation.
    pub(super) fn all_reduce(&self, out: ChunkOut, first: bool, dist: &crate::dist::Dist) -> ChunkOut {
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
        let mut scalars = Reduced::of(&out).to_array();
        dist.all_reduce_sum(&mut scalars);
        let r = Reduced::from_array(scalars);
        let grads = unflatten_grads(&self.net, &flat[..len], &self.device);
        let reg_grads = (with_reg && r.with_reg > 0.0).then(|| unflatten_grads(&self.net, &flat[len..], &self.device));
        ChunkOut {
            grads,
            reg_grads,
            loss: r.loss,
            metrics: ChunkMetrics {
                policy_loss: r.policy_loss,
                value_loss: r.value_loss,
                entropy: r.entropy,
                approx_kl: r.approx_kl,
                clip_fraction: r.clip_fraction,
                // Measured on the iteration's first minibatch only (every rank knows which).
                ratio_dev: if first { dist.all_reduce_max(out.metrics.ratio_dev) } else { 0.0 },
            },
            paths: crate::mpc::GradientPathCounts { unrolled: r.unrolled as usize, fixed_point: r.fixed_point as usize, zero: r.zero as usize },
            reg: (r.with_reg > 0.0).then_some((r.reg_value, r.reg_margin)),
        }
    }
}

/// Every parameter's gradient in `grads`, flattened in `module`'s visiting order (zeros for
/// a parameter without one): the buffer the ranks all-reduce.
pub(super) fn flatten_grads(module: &ActorCritic, grads: &GradientsParams, device: &Device) -> Vec<f32> {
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
pub(super) fn unflatten_grads(module: &ActorCritic, flat: &[f32], device: &Device) -> GradientsParams {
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
