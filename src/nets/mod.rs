//! The policy networks (docs/design.md, "The networks"; paper §III and the supplementary
//! table), as Burn modules built from `#[derive(Config)]` structs that the `[net]` section
//! of a model preset fills ([`NetConfig`]).
//!
//! `stac` / `vanilla` (the same network; only the regulariser differs):
//! ```text
//! history o_{k-L+1..k} [B, L, 17] ─Γ→ p = tanh(Γ_pre(o) + e_pos) ∈ [-1, 1]^{L×D}   (Assumption 1)
//!   z = f(p, p):  y = LN_ε(α₁ z + MHA(z, p)),  out = α₂ y + FFN(y)                  (eq. 12)
//!   last token out_L ─Ψ→ raw [B, T+1, 32] ─param→ (Q, P) ─MPC op→ u*_0 ─scale→ mean ∈ [-1, 1]^4
//!   out_L ─critic MLP→ V
//! ```
//! `acmpc` (Romero et al. 2024): the same heads on Γ of the current observation alone,
//! no attention. `fixed-mpc` has no network ([`crate::control::FixedMpcController`]).
//!
//! Choices where the paper is silent (all config fields):
//! - the attention takes queries from z and keys and values from p (the paper's A(z, p));
//!   with one layer z = p. The query, key and value projections have no bias: a key bias
//!   adds the same logit to a whole softmax row and cancels, a value bias adds a constant
//!   row, and leaving them out keeps the δISS bounds of [`crate::stability`] exact in
//!   form; the output projection has a bias;
//! - a learned positional embedding e_pos is added before Γ's final tanh (attention alone
//!   is blind to the order of the history; adding it inside the tanh keeps p ∈ [-1, 1]);
//! - both heads read the last token (the newest observation);
//! - initialisation as in PPO practice: orthogonal weights, gain √2 on hidden layers,
//!   1 on the attention and FFN maps, `actor_out_gain` (0.01) on the actor output and 1
//!   on the value output, zero biases; so the initial raw outputs are ≈ 0 and the
//!   initial policy is (to about 1 %) the fixed-weight MPC.

// MlpConfig's √2 default is a literal (see there).
#![allow(clippy::approx_constant)]

use std::sync::Arc;

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{relu, softmax};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::env::OBS_DIM;
use crate::error::{ConfigError, field_check};
use crate::mpc::MpcBatch;
use crate::mpc::{ShapeError, mpc_first_input};
use crate::mpc::MpcSolution;

/// Which network.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// Γ → δISS Transformer block → heads (`stac` and `vanilla` presets).
    Transformer,
    /// Γ on the current observation → heads, no attention (`acmpc`).
    Memoryless,
}

/// The FFN's activation (1-Lipschitz, as Theorem 1 needs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Activation {
    /// tanh.
    Tanh,
    /// ReLU.
    Relu,
}

/// `[net]` of a model preset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetConfig {
    /// `transformer` (stac, vanilla) or `memoryless` (acmpc).
    pub variant: Variant,
    /// D, the token width (paper: 128).
    pub d_model: usize,
    /// H, attention heads (paper: 2); D must be divisible by H.
    pub heads: usize,
    /// FFN hidden width (paper: 128).
    pub ffn_dim: usize,
    /// FFN activation.
    pub ffn_activation: Activation,
    /// LayerNorm ε, added to the variance (paper's advice: 0.1).
    pub ln_epsilon: f64,
    /// α₁ (< 1), the residual weight inside the LayerNorm.
    pub alpha1: f64,
    /// α₂ (< 1), the residual weight around the FFN.
    pub alpha2: f64,
    /// Hidden widths of Γ before its final D-wide tanh layer (empty: one layer).
    pub feature_hidden: Vec<usize>,
    /// Learned positional embedding (transformer only).
    pub positional: bool,
    /// Scale s of the tokens: p = s · tanh(Γ(o) + e_pos), rows of norm ≤ s√D. 1 is the
    /// paper's network; s = 1/√D bounds the attention's sensitivity (its certified gain
    /// grows with the squared row norm: `src/stability/tight.rs`, item 3) at the price of
    /// flatter attention scores unless W_Q, W_K grow.
    pub token_scale: f64,
    /// Actor hidden widths (paper: [256, 256], tanh).
    pub actor_hidden: Vec<usize>,
    /// Critic hidden widths (paper: [256, 256], tanh).
    pub critic_hidden: Vec<usize>,
    /// Orthogonal gain of the actor's output layer.
    pub actor_out_gain: f64,
    /// Initial log standard deviation of the Gaussian policy on the normalised input.
    pub log_std_init: f64,
}

impl Default for NetConfig {
    fn default() -> Self {
        Self {
            variant: Variant::Transformer,
            d_model: 128,
            heads: 2,
            ffn_dim: 128,
            ffn_activation: Activation::Tanh,
            ln_epsilon: 0.1,
            alpha1: 0.5,
            alpha2: 0.5,
            feature_hidden: Vec::new(),
            positional: true,
            token_scale: 1.0,
            actor_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            actor_out_gain: 0.01,
            log_std_init: -1.0,
        }
    }
}

impl NetConfig {
    /// Checks ranges; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        field_check("net.d_model", self.d_model >= 1, "must be at least 1")?;
        field_check("net.heads", self.heads >= 1 && self.d_model.is_multiple_of(self.heads), "must be ≥ 1 and divide net.d_model")?;
        field_check("net.ffn_dim", self.ffn_dim >= 1, "must be at least 1")?;
        field_check("net.ln_epsilon", self.ln_epsilon > 0.0, "must be > 0")?;
        field_check("net.token_scale", self.token_scale > 0.0 && self.token_scale <= 1.0, "must lie in (0, 1]")?;
        field_check("net.alpha1", (0.0..1.0).contains(&self.alpha1), "must lie in [0, 1)")?;
        field_check("net.alpha2", (0.0..1.0).contains(&self.alpha2), "must lie in [0, 1)")?;
        let widths = |w: &[usize]| w.iter().all(|v| *v >= 1);
        field_check("net.feature_hidden", widths(&self.feature_hidden), "widths must be ≥ 1")?;
        field_check("net.actor_hidden", widths(&self.actor_hidden), "widths must be ≥ 1")?;
        field_check("net.critic_hidden", widths(&self.critic_hidden), "widths must be ≥ 1")?;
        field_check("net.actor_out_gain", self.actor_out_gain >= 0.0, "must be ≥ 0")?;
        field_check("net.log_std_init", self.log_std_init.is_finite(), "must be finite")
    }
}

/// A tanh MLP: `widths[0] → … → widths[n]`, tanh after every hidden layer and, when
/// `out_tanh`, after the last.
// The derive's default attribute takes a literal: √2 cannot be written as SQRT_2 there, and
// the allow has to sit on the module (the module's first lines), where the derive expands.
#[derive(Config, Debug)]
pub struct MlpConfig {
    /// Input, hidden and output widths.
    pub widths: Vec<usize>,
    /// tanh after the output layer too.
    #[config(default = false)]
    pub out_tanh: bool,
    /// Orthogonal gain of the hidden layers (√2, tanh's usual gain).
    #[config(default = 1.4142135623730951)]
    pub hidden_gain: f64,
    /// Orthogonal gain of the output layer.
    #[config(default = 1.0)]
    pub out_gain: f64,
}

/// See [`MlpConfig`].
#[derive(Module, Debug)]
pub struct Mlp {
    /// The affine maps, y = x W + b with W stored [d_in, d_out].
    pub layers: Vec<Linear>,
    out_tanh: bool,
}

/// An orthogonally initialised Linear (W [d_in, d_out]) with an optional zero bias.
fn orthogonal_linear(d_in: usize, d_out: usize, gain: f64, bias: bool, device: &Device) -> Linear {
    let mut l = LinearConfig::new(d_in, d_out)
        .with_bias(false)
        .with_initializer(Initializer::Orthogonal { gain })
        .init(device);
    if bias {
        l.bias = Some(Param::from_tensor(Tensor::zeros([d_out], device)));
    }
    l
}

impl MlpConfig {
    /// Builds the MLP on `device`.
    pub fn init(&self, device: &Device) -> Mlp {
        assert!(self.widths.len() >= 2, "an MLP needs input and output widths");
        let n = self.widths.len() - 1;
        let layers = (0..n)
            .map(|i| {
                let gain = if i + 1 == n { self.out_gain } else { self.hidden_gain };
                orthogonal_linear(self.widths[i], self.widths[i + 1], gain, true, device)
            })
            .collect();
        Mlp { layers, out_tanh: self.out_tanh }
    }
}

impl Mlp {
    /// Applies the MLP on the last dimension.
    pub fn forward<const D: usize>(&self, mut x: Tensor<D>) -> Tensor<D> {
        let n = self.layers.len();
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(x);
            if i + 1 < n || self.out_tanh {
                x = tanh::tanh(x);
            }
        }
        x
    }

    /// The output width.
    pub fn d_out(&self) -> usize {
        self.layers.last().map(|l| l.weight.dims()[1]).unwrap_or(0)
    }
}

/// The δISS Transformer block of paper eq. (12).
#[derive(Config, Debug)]
pub struct DissBlockConfig {
    /// D.
    pub d_model: usize,
    /// H.
    pub heads: usize,
    /// FFN hidden width.
    pub ffn_dim: usize,
    /// LayerNorm ε (added to the variance).
    pub ln_epsilon: f64,
    /// α₁.
    pub alpha1: f64,
    /// α₂.
    pub alpha2: f64,
    /// ReLU (true) or tanh (false) in the FFN.
    #[config(default = false)]
    pub relu: bool,
}

/// y = LN_ε(α₁ z + A(z, p)), out = α₂ y + W₂ σ(W₁ y + b₁) + b₂, with
/// A(z, p) = Concat_h(softmax((z W_Q^h)(p W_K^h)ᵀ/√D_h)(p W_V^h)) W_O + b_O, where W_Q^h
/// is the h-th block of D_h columns of `query.weight` (likewise K, V) and W_O^h the h-th
/// block of D_h rows of `output.weight`.
#[derive(Module, Debug)]
pub struct DissBlock {
    /// W_Q [D, D], no bias.
    pub query: Linear,
    /// W_K [D, D], no bias.
    pub key: Linear,
    /// W_V [D, D], no bias.
    pub value: Linear,
    /// W_O [D, D] and b_O.
    pub output: Linear,
    /// LN_ε with scale c and shift β.
    pub norm: LayerNorm,
    /// W₁ [D, F], b₁.
    pub ffn_in: Linear,
    /// W₂ [F, D], b₂.
    pub ffn_out: Linear,
    /// H.
    pub heads: usize,
    /// α₁.
    pub alpha1: f64,
    /// α₂.
    pub alpha2: f64,
    /// LayerNorm ε.
    pub ln_epsilon: f64,
    /// ReLU (true) or tanh in the FFN.
    pub relu: bool,
}

impl DissBlockConfig {
    /// Builds the block on `device`.
    pub fn init(&self, device: &Device) -> DissBlock {
        let d = self.d_model;
        assert!(self.heads >= 1 && d.is_multiple_of(self.heads), "d_model must be divisible by heads");
        DissBlock {
            query: orthogonal_linear(d, d, 1.0, false, device),
            key: orthogonal_linear(d, d, 1.0, false, device),
            value: orthogonal_linear(d, d, 1.0, false, device),
            output: orthogonal_linear(d, d, 1.0, true, device),
            norm: LayerNormConfig::new(d).with_epsilon(self.ln_epsilon).init(device),
            ffn_in: orthogonal_linear(d, self.ffn_dim, 1.0, true, device),
            ffn_out: orthogonal_linear(self.ffn_dim, d, 1.0, true, device),
            heads: self.heads,
            alpha1: self.alpha1,
            alpha2: self.alpha2,
            ln_epsilon: self.ln_epsilon,
            relu: self.relu,
        }
    }
}

impl DissBlock {
    /// D.
    pub fn d_model(&self) -> usize {
        self.query.weight.dims()[0]
    }

    /// A(z, p) for queries z `[B, L_q, D]` and keys/values p `[B, L, D]`.
    pub fn attention(&self, z: Tensor<3>, p: Tensor<3>) -> Tensor<3> {
        let [b, lq, d] = z.dims();
        let lk = p.dims()[1];
        let h = self.heads;
        let dh = d / h;
        let split = |x: Tensor<3>, l: usize| x.reshape([b, l, h, dh]).swap_dims(1, 2); // [B, H, L, Dh]
        let q = split(self.query.forward(z), lq);
        let k = split(self.key.forward(p.clone()), lk);
        let v = split(self.value.forward(p), lk);
        let scores = q.matmul(k.swap_dims(2, 3)) / (dh as f64).sqrt();
        let heads = softmax(scores, 3).matmul(v); // [B, H, L_q, Dh]
        self.output.forward(heads.swap_dims(1, 2).reshape([b, lq, d]))
    }

    /// The last token of f(z, p), `[B, D]`, computing only what it depends on (the last row
    /// of [`DissBlock::forward`], equal to f32 rounding), with the attention reassociated so
    /// that no key or value of the L tokens is formed: per head h, with q_h = z_L W_Q^h,
    /// ```text
    /// scores_hj = q_h (p_j W_K^h)ᵀ = (q_h W_K^hᵀ) · p_j,   Σ_j a_hj (p_j W_V^h) = (Σ_j a_hj p_j) W_V^h
    /// ```
    /// which costs about 3 D² + 4 H L D multiply-adds per sample instead of 2 L D² + D²
    /// (D = 128, L = 11: 55 k instead of 377 k).
    pub fn forward_last(&self, z: Tensor<3>, p: Tensor<3>) -> Tensor<2> {
        let [b, l, d] = z.dims();
        let z_last = z.slice([0..b, l - 1..l, 0..d]).reshape([b, d]);
        let a = self.attention_last(z_last.clone(), p);
        self.ffn_residual(self.norm.forward(z_last * self.alpha1 + a))
    }

    /// A(z, p) for one query row per sample, z `[B, D]`, p `[B, L, D]` (see
    /// [`DissBlock::forward_last`]).
    fn attention_last(&self, z: Tensor<2>, p: Tensor<3>) -> Tensor<2> {
        let [b, d] = z.dims();
        let h = self.heads;
        let dh = d / h;
        // Weights [D_in, D_out] with each head's D_h output columns together → [H, D_in, D_h].
        let per_head = |w: Tensor<2>| w.reshape([d, h, dh]).swap_dims(0, 1);
        let q = self.query.forward(z).reshape([b, h, dh]).swap_dims(0, 1); // [H, B, D_h]
        let q_keys = q.matmul(per_head(self.key.weight.val()).swap_dims(1, 2)).swap_dims(0, 1); // [B, H, D]
        let scores = q_keys.matmul(p.clone().swap_dims(1, 2)) / (dh as f64).sqrt(); // [B, H, L]
        let mixed = softmax(scores, 2).matmul(p).swap_dims(0, 1); // [H, B, D]
        let heads = mixed.matmul(per_head(self.value.weight.val())).swap_dims(0, 1); // [B, H, D_h]
        self.output.forward(heads.reshape([b, d]))
    }

    /// out = α₂ y + FFN(y).
    fn ffn_residual<const R: usize>(&self, y: Tensor<R>) -> Tensor<R> {
        let hidden = self.ffn_in.forward(y.clone());
        let hidden = if self.relu { relu(hidden) } else { tanh::tanh(hidden) };
        y * self.alpha2 + self.ffn_out.forward(hidden)
    }

    /// f(z, p), the block as a map of the layer state z and the input p.
    pub fn forward(&self, z: Tensor<3>, p: Tensor<3>) -> Tensor<3> {
        let a = self.attention(z.clone(), p);
        self.ffn_residual(self.norm.forward(z * self.alpha1 + a))
    }
}

/// Everything a model preset's `[net]` and `[mpc]` fix about the network's shapes.
#[derive(Config, Debug)]
pub struct ActorCriticConfig {
    /// Γ: obs → … → D, tanh at the end.
    pub features: MlpConfig,
    /// The block (None for the memoryless variant).
    pub block: Option<DissBlockConfig>,
    /// Positional embedding over this many tokens (None: none).
    pub positional: Option<usize>,
    /// Token scale s ([`NetConfig::token_scale`]).
    pub token_scale: f64,
    /// Ψ: D → … → (T+1)·32.
    pub actor: MlpConfig,
    /// D → … → 1.
    pub critic: MlpConfig,
    /// Initial log-std.
    pub log_std_init: f64,
}

impl ActorCriticConfig {
    /// The shapes for a history of `history_len` observations and horizon T.
    pub fn from_net(net: &NetConfig, history_len: usize, horizon: usize) -> Self {
        let d = net.d_model;
        let chain = |first: usize, hidden: &[usize], last: usize| {
            let mut w = vec![first];
            w.extend_from_slice(hidden);
            w.push(last);
            w
        };
        let transformer = net.variant == Variant::Transformer;
        Self {
            features: MlpConfig::new(chain(OBS_DIM, &net.feature_hidden, d)).with_out_tanh(true),
            block: transformer.then(|| {
                DissBlockConfig::new(d, net.heads, net.ffn_dim, net.ln_epsilon, net.alpha1, net.alpha2)
                    .with_relu(net.ffn_activation == Activation::Relu)
            }),
            positional: (transformer && net.positional).then_some(history_len),
            token_scale: net.token_scale,
            actor: MlpConfig::new(chain(d, &net.actor_hidden, (horizon + 1) * 32)).with_out_gain(net.actor_out_gain),
            critic: MlpConfig::new(chain(d, &net.critic_hidden, 1)),
            log_std_init: net.log_std_init,
        }
    }

    /// Builds the network with weights drawn from `seed`: Burn's CPU backends keep one
    /// process-global RNG and draw parameters lazily, so the seeding and every draw happen
    /// here, under a lock shared by every call, before the module is returned. One seed
    /// fixes a run's weights; draws by other code running in parallel threads of the same
    /// process (lazily initialised modules elsewhere, as in the test harness) can still
    /// interleave, which is why cross-run identity is tested across processes.
    pub fn init_seeded(&self, device: &Device, seed: u64) -> ActorCritic {
        static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
        device.seed(seed);
        let net = self.init(device);
        struct Materialise;
        impl burn::module::ModuleVisitor for Materialise {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                let _ = param.val();
            }
        }
        net.visit(&mut Materialise);
        net
    }

    /// Builds the network on `device` (parameters are drawn lazily from the device's
    /// RNG; use [`ActorCriticConfig::init_seeded`] for a reproducible draw).
    pub fn init(&self, device: &Device) -> ActorCritic {
        let d = *self.features.widths.last().expect("feature widths");
        let mut features = self.features.init(device);
        // Γ ends in tanh; its pre-activation gets the positional embedding.
        features.out_tanh = false;
        ActorCritic {
            features,
            positional: self.positional.map(|l| Param::from_tensor(Tensor::zeros([l, d], device))),
            block: self.block.as_ref().map(|b| b.init(device)),
            token_scale: self.token_scale,
            actor: self.actor.init(device),
            critic: self.critic.init(device),
            log_std: Param::from_tensor(Tensor::full([4], self.log_std_init, device)),
        }
    }
}

/// The actor-critic (see the module doc).
#[derive(Module, Debug)]
pub struct ActorCritic {
    /// Γ without its final tanh (applied in [`ActorCritic::features`]).
    pub features: Mlp,
    /// e_pos `[L, D]`.
    pub positional: Option<Param<Tensor<2>>>,
    /// The δISS block (None: memoryless).
    pub block: Option<DissBlock>,
    /// Token scale s: p = s · tanh(·).
    pub token_scale: f64,
    /// Ψ.
    pub actor: Mlp,
    /// The value head.
    pub critic: Mlp,
    /// log σ of the Gaussian on the normalised input `[4]`.
    pub log_std: Param<Tensor<1>>,
}

/// The actor's outputs before the MPC.
#[derive(Clone, Debug)]
pub struct Heads {
    /// The token both heads read `[B, D]`.
    pub token: Tensor<2>,
    /// Raw actor outputs `[B, T+1, 32]`.
    pub raw: Tensor<3>,
    /// V(history) `[B]`.
    pub value: Tensor<1>,
}

/// The policy mean and what produced it.
#[derive(Clone, Debug)]
pub struct PolicyMean {
    /// Mean action in [-1, 1]^4, `[B, 4]`.
    pub mean: Tensor<2>,
    /// diag Q `[B, T+1, 16]` (tracked: the regulariser differentiates through it).
    pub q: Tensor<3>,
    /// P `[B, T+1, 16]`.
    pub p: Tensor<3>,
    /// The MPC solutions (trajectory, linearisation, statistics).
    pub solutions: Arc<Vec<MpcSolution>>,
}

impl ActorCritic {
    /// History length the positional embedding expects (None: any).
    pub fn history_len(&self) -> Option<usize> {
        self.positional.as_ref().map(|p| p.dims()[0])
    }

    /// Γ: p = s · tanh(Γ_pre(o) + e_pos) for o `[B, L, 17]` (already normalised).
    pub fn features(&self, obs: Tensor<3>) -> Tensor<3> {
        let pre = self.features.forward(obs);
        let p = match &self.positional {
            Some(e) => {
                let [l, d] = e.dims();
                tanh::tanh(pre + e.val().reshape([1, l, d]))
            }
            None => tanh::tanh(pre),
        };
        if self.token_scale == 1.0 { p } else { p * self.token_scale }
    }

    /// Token, raw actor outputs and value for normalised observation histories
    /// `[B, L, 17]` (the memoryless variant reads the last observation only).
    pub fn heads(&self, obs: Tensor<3>) -> Heads {
        let [b, l, w] = obs.dims();
        assert_eq!(w, OBS_DIM, "observations must be {OBS_DIM} wide");
        let token = match &self.block {
            Some(block) => {
                if let Some(expected) = self.history_len() {
                    assert_eq!(l, expected, "the network was built for a history of {expected}");
                }
                let p = self.features(obs);
                block.forward_last(p.clone(), p)
            }
            None => {
                let last = obs.slice([0..b, l - 1..l, 0..w]);
                let p = self.features(last);
                let d = p.dims()[2];
                p.reshape([b, d])
            }
        };
        let stages = self.actor.d_out() / 32;
        let raw = self.actor.forward(token.clone()).reshape([b, stages, 32]);
        let value = self.critic.forward(token.clone()).reshape([b]);
        Heads { token, raw, value }
    }

    /// The policy's mean action in [-1, 1]^4 through the MPC (gradients flow through the
    /// op into the network), with the MPC solutions.
    pub fn action_mean(
        &self,
        heads: &Heads,
        cost: &CostParameterisation,
        scaling: &ActionScaling,
        x0: Tensor<2>,
        batch: Arc<MpcBatch>,
    ) -> Result<PolicyMean, ShapeError> {
        let (q, p) = cost.apply(heads.raw.clone());
        let (u0, solutions) = mpc_first_input(q.clone(), p.clone(), x0, batch)?;
        Ok(PolicyMean { mean: scaling.normalise(u0), q, p, solutions })
    }
}

/// Loads network weights (a burnpack file written by `save_file`) into `net`, whose
/// architecture must match; a missing, truncated or foreign file is an error that says so.
///
/// The weights are copied into memory right away: Burn's file records read tensor data
/// lazily from the path, so a checkpoint replaced or deleted later (the next atomic save,
/// a removed temporary directory) would otherwise fail at the first use of the weights.
pub fn load_weights(net: ActorCritic, path: &std::path::Path) -> anyhow::Result<ActorCritic> {
    anyhow::ensure!(path.exists(), "no weights file {}: pass a checkpoint's model file", path.display());
    let net = net.try_load_file(path).map_err(|e| {
        anyhow::anyhow!("cannot load network weights from {}: {e} (is it a checkpoint of this preset's architecture?)", path.display())
    })?;
    struct InMemory;
    impl burn::module::ModuleMapper for InMemory {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            param.map(|t| {
                let device = t.device();
                let tracked = t.is_require_grad();
                let fresh = Tensor::from_data(t.into_data(), &device);
                if tracked { fresh.require_grad() } else { fresh }
            })
        }
    }
    Ok(net.map(&mut InMemory))
}

mod cost;
pub mod policy;
pub mod tanh;

pub use cost::{ActionScaling, CostParameterisation};

#[cfg(test)]
mod tests;
