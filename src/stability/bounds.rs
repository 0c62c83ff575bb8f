//! Lipschitz bounds of the networks (paper Theorem 1 and §IV), written once as Burn tensor
//! code: the same functions give the certificate's numbers and, on an autodiff device,
//! the regulariser's gradients.
//!
//! Norms. Signals (sequences z, p ∈ ℝ^{L×D}) are measured by the largest absolute entry,
//! |z|_max, which is what Assumption 1 (p ∈ [-1, 1]^{L×D} ⇒ ‖p‖∞ ≤ 1) needs. Weights by
//! the induced ∞-norm of the map **as applied**: Burn's Linear computes y = x W with W
//! stored [d_in, d_out], so ‖W‖∞ = max_j Σ_i |W_ij| (the largest absolute *column* sum)
//! and |x W|_max ≤ |x|_max ‖W‖∞ row by row. [`linf`] is that norm.
//!
//! ## The paper's constants (Theorem 1, reported as written)
//! ```text
//! L_g      = ‖c‖∞ / (σ_min + ε)
//! L_MHA,z  = ‖W_O‖∞ Σ_h L/(2√D_h) ‖W_V^h‖∞ ‖W_Q^h‖∞ ‖W_K^h‖∞
//! L_MHA,p  = ‖W_O‖∞ Σ_h (‖W_V^h‖∞ + L/(2√D_h) ‖W_V^h‖∞ ‖W_Q^h‖∞ ‖W_K^h‖∞ |z|_max)
//! A_δ = (α₂ + Π‖W_FFN‖∞) L_g (α₁ + L_MHA,z)       B_δ = (α₂ + Π‖W_FFN‖∞) L_g L_MHA,p
//! ```
//! ## Sound replacements (derived here; the soundness tests check them)
//! The paper's attention and LayerNorm terms mix the entrywise and the induced matrix
//! norms (the bound ‖(pW_K)ᵀ‖∞ ≤ L‖p‖∞‖W_K‖∞ uses the induced norm of p, which is up to
//! D, not 1, for p ∈ [-1, 1]^{L×D}), use the ½ Lipschitz constant of softmax in ∞→∞
//! where the product δP·V needs ∞→1, and take LayerNorm's 2-norm constant for the
//! ∞-norm. Sound versions, for the block as built ([`crate::nets::DissBlock`]: no bias
//! on Q, K, V; LayerNorm n(x) = (x − x̄)/√(σ²(x) + ε)):
//!
//! *Attention.* With M_h = W_Q^h (W_K^h)ᵀ (D×D) and ‖M‖₁ = Σ_ab |M_ab|, a logit is
//! S_ij = z_i M_h p_jᵀ/√D_h, so |δS_ij| ≤ (|δz| |p| + |z| |δp|) ‖M_h‖₁/√D_h. Along the
//! segment between the two logit rows, δP_i = ∫J dτ δS_i with J = diag(s) − s sᵀ, and
//! vᵀ J δS_i = Cov_s(v, δS_i) ≤ ½range(v) · ½range(δS_i) (Popoviciu), with
//! ½range(v) ≤ |p| ‖W_V^h‖∞. Adding the P δV term (rows of P sum to 1):
//! ```text
//! |δH_h|_max ≤ ‖W_V^h‖∞ ‖M_h‖₁/√D_h (|δz| |p| + |z| |δp|) |p| + ‖W_V^h‖∞ |δp|
//! |δA|_max   ≤ max_c Σ_h |δH_h|_max Σ_{m ∈ head h} |W_O[m, c]|
//! L_z,sound = max_c Σ_h a_h ‖W_O^h[:, c]‖₁,   a_h = ‖W_V^h‖∞ ‖M_h‖₁ r²/√D_h
//! L_p,sound = max_c Σ_h b_h ‖W_O^h[:, c]‖₁,   b_h = ‖W_V^h‖∞ (1 + ‖M_h‖₁ r²/√D_h)
//! ```
//! for |z|, |p| ≤ r (r = 1 for Γ's tanh output; r = s with the token scale s).
//! *LayerNorm.* Its Jacobian is J = (1/s)(C − u uᵀ/D) with C = I − 11ᵀ/D, s = √(σ² + ε),
//! u = (x − x̄)/s, |u|₂² = D t, t = σ²/(σ² + ε) ∈ [0, 1). A row's absolute sum is at most
//! (1/s)(2(1 − 1/D) + |u_i| |u|₁/D), and |u_i||u|₁ ≤ t D (1 + √D)/2 (Cauchy–Schwarz on the
//! other D − 1 entries, maximised over u_i). With 1/s = √((1 − t)/ε):
//! ```text
//! L_g,sound = ‖c‖∞ max_{t ∈ [0,1)} √(1 − t) (2(1 − 1/D) + t (1 + √D)/2) / √ε
//! ```
//! (the maximiser is t* = (2b − a)/(3b), a = 2(1 − 1/D), b = (1 + √D)/2, clipped to [0, 1)).
//! It is data-independent, so σ_min plays no part in it; the paper's form keeps σ_min
//! (default 0, sound only for its own LayerNorm convention).
//!
//! The FFN bound α₂ + ‖W₁‖∞‖W₂‖∞ (1-Lipschitz activation) and the feature and head bounds
//! L_Γ = ‖diag(g) W_1‖∞ Π_{i>1}‖W_i‖∞ (g: per observation component, its sensitivity to
//! the state times the normaliser's 1/σ) and L_Ψ = Π_hidden ‖W‖∞ · ‖W_out diag(c)‖∞ (c: the Lipschitz constants of
//! the parameterisation, [`crate::nets::CostParameterisation::output_lipschitz`]) are
//! products of the same norm and need no correction.

use burn::tensor::{Tensor, TensorData};

use crate::nets::{ActorCritic, DissBlock, Mlp};

/// ‖W‖∞ of y = x W (W `[d_in, d_out]`): the largest absolute column sum, shape `[1]`.
pub fn linf(w: Tensor<2>) -> Tensor<1> {
    w.abs().sum_dim(0).max()
}

/// Π ‖W_i‖∞ over an MLP's layers, `[1]`.
pub fn mlp_lipschitz(mlp: &Mlp) -> Tensor<1> {
    let mut it = mlp.layers.iter().map(|l| linf(l.weight.val()));
    let first = it.next().expect("an MLP has a layer");
    it.fold(first, |acc, n| acc * n)
}

/// Π_hidden ‖W‖∞ · ‖W_out diag(c)‖∞: an MLP followed by an entrywise map whose j-th output
/// is c_j-Lipschitz.
pub fn mlp_lipschitz_scaled(mlp: &Mlp, c: &[f32]) -> Tensor<1> {
    let n = mlp.layers.len();
    let last = mlp.layers[n - 1].weight.val();
    let [_, d_out] = last.dims();
    assert_eq!(c.len(), d_out, "one Lipschitz constant per output");
    let cw = Tensor::<2>::from_data(TensorData::new(c.to_vec(), [1, d_out]), &last.device());
    let out = linf(last * cw);
    mlp.layers[..n - 1].iter().fold(out, |acc, l| acc * linf(l.weight.val()))
}

/// L_Ψ of the actor followed by the cost parameterisation, in the ∞-norm from the token
/// to (Q, P). Scaled form: [`mlp_lipschitz_scaled`] with the per-output constants.
/// Target-offset form, where P_j = −2 Q_j δ_max,j tanh(r_p,j) depends on two raw outputs:
/// |δP_j| ≤ 2 δ_max,j (q_scale,j |δr_q,j| + Q_max,j |δr_p,j|), with Q_max,j the largest Q_j
/// the actor can output: its last layer reads tanh features in [−1, 1], so
/// |r_q,j| ≤ Σ_i |W_ij| + |b_j| and Q_max,j = q_floor,j + q_scale,j softplus(that). An
/// actor without hidden layers reads unbounded features: then the bound is +∞.
pub fn actor_lipschitz(mlp: &Mlp, cost: &crate::nets::CostParameterisation) -> Tensor<1> {
    use crate::mpc::{CostMap, PForm, authors};
    if cost.map == CostMap::Authors {
        // Q_j = ½(100 σ(r_q,j) + c_j): slope ≤ 12.5; P_j = 50 tanh(r_p,j) + 2 Q_j u_h,j:
        // |δP_j| ≤ 50 |δr_p,j| + 25 u_h,j |δr_q,j|.
        let n = mlp.layers.len();
        let w = mlp.layers[n - 1].weight.val();
        let device = w.device();
        let [_, d_out] = w.dims();
        let s = d_out / 32;
        let col = w.abs().sum_dim(0).reshape([s, 32]);
        let (cq, cp) = (col.clone().slice([0..s, 0..16]), col.slice([0..s, 16..32]));
        let q_slope = 0.25 * authors::Q_SCALE;
        let anchor = Tensor::<2>::from_data(TensorData::new(cost.anchor().iter().map(|u| u.abs()).collect::<Vec<f32>>(), [s, 16]), &device);
        let rows_q = cq.clone().mul_scalar(q_slope);
        let rows_p = cp.mul_scalar(authors::P_SCALE) + cq * anchor.mul_scalar(2.0 * q_slope);
        let out = rows_q.max().reshape([1]).max_pair(rows_p.max().reshape([1]));
        return mlp.layers[..n - 1].iter().fold(out, |acc, l| acc * linf(l.weight.val()));
    }
    if cost.form == PForm::Scaled {
        return mlp_lipschitz_scaled(mlp, &cost.output_lipschitz());
    }
    let n = mlp.layers.len();
    let last = &mlp.layers[n - 1];
    let w = last.weight.val();
    let device = w.device();
    let [_, d_out] = w.dims();
    let s = d_out / 32;
    let col = w.abs().sum_dim(0).reshape([s, 32]);
    let (cq, cp) = (col.clone().slice([0..s, 0..16]), col.slice([0..s, 16..32]));
    let (floor, scale, dmax) = cost.tables();
    let table = |v: &[f32]| Tensor::<2>::from_data(TensorData::new(v.to_vec(), [s, 16]), &device);
    let (floor, scale, dmax) = (table(floor), table(scale), table(dmax));
    let rows_q = scale.clone() * cq.clone();
    let out = if n == 1 {
        Tensor::<1>::from_data(TensorData::new(vec![f32::INFINITY], [1]), &device)
    } else {
        let b = match &last.bias {
            Some(b) => b.val().abs().reshape([s, 32]).slice([0..s, 0..16]),
            None => Tensor::<2>::zeros([s, 16], &device),
        };
        let q_max = floor + scale.clone() * softplus_t(cq.clone() + b);
        let rows_p = (dmax * (scale * cq + q_max * cp)).mul_scalar(2.0);
        rows_q.max().reshape([1]).max_pair(rows_p.max().reshape([1]))
    };
    mlp.layers[..n - 1].iter().fold(out, |acc, l| acc * linf(l.weight.val()))
}

/// softplus(x) = ln(1 + eˣ), stable for large x.
fn softplus_t(x: Tensor<2>) -> Tensor<2> {
    x.clone().clamp_min(0.0) + x.abs().neg().exp().log1p()
}

/// The sound LayerNorm normalisation gain in the ∞-norm, without ‖c‖∞ (see the module doc).
pub fn layer_norm_gain_sound(d: usize, epsilon: f64) -> f64 {
    let d_f = d as f64;
    let a = 2.0 * (1.0 - 1.0 / d_f);
    let b = 0.5 * (1.0 + d_f.sqrt());
    let h = |t: f64| (1.0 - t).sqrt() * (a + b * t);
    let t_star = ((2.0 * b - a) / (3.0 * b)).clamp(0.0, 1.0);
    h(t_star).max(h(0.0)) / epsilon.sqrt()
}

/// Every constant of one δISS block, each a `[1]` tensor (differentiable in the weights).
#[derive(Clone, Debug)]
pub struct BlockBounds {
    /// ‖c‖∞ of the LayerNorm scale.
    pub ln_scale: Tensor<1>,
    /// L_g as in the paper, ‖c‖∞/(σ_min + ε).
    pub ln_paper: Tensor<1>,
    /// L_g, sound.
    pub ln_sound: Tensor<1>,
    /// α₂ + ‖W₁‖∞‖W₂‖∞.
    pub ffn: Tensor<1>,
    /// L_MHA,z as in the paper.
    pub mha_z_paper: Tensor<1>,
    /// L_MHA,p as in the paper (|z|_max ≤ 1).
    pub mha_p_paper: Tensor<1>,
    /// L_MHA,z, sound.
    pub mha_z_sound: Tensor<1>,
    /// L_MHA,p, sound.
    pub mha_p_sound: Tensor<1>,
    /// A_δ as in the paper.
    pub a_paper: Tensor<1>,
    /// B_δ as in the paper.
    pub b_paper: Tensor<1>,
    /// A_δ, sound.
    pub a_sound: Tensor<1>,
    /// B_δ, sound.
    pub b_sound: Tensor<1>,
}

/// The block's bounds for sequences of `seq_len` tokens, with σ_min for the paper's
/// LayerNorm term and |z|_max, |p|_max ≤ `z_max` (the token scale: 1 for one layer on
/// Γ's tanh output).
pub fn block_bounds(block: &DissBlock, seq_len: usize, sigma_min: f64, z_max: f64) -> BlockBounds {
    let d = block.d_model();
    let h = block.heads;
    let dh = d / h;
    let (wq, wk, wv, wo) = (block.query.weight.val(), block.key.weight.val(), block.value.weight.val(), block.output.weight.val());
    let device = wq.device();
    let zero = || Tensor::<1>::zeros([1], &device);
    let (mut z_paper, mut p_paper) = (zero(), zero());
    let (mut a_rows, mut b_rows) = (Vec::new(), Vec::new()); // per head: a_h · |W_O^h| column sums
    let sq = (dh as f64).sqrt();
    for head in 0..h {
        let cols = head * dh..(head + 1) * dh;
        let q_h = wq.clone().slice([0..d, cols.clone()]);
        let k_h = wk.clone().slice([0..d, cols.clone()]);
        let v_h = wv.clone().slice([0..d, cols.clone()]);
        let (nq, nk, nv) = (linf(q_h.clone()), linf(k_h.clone()), linf(v_h));
        let paper_zh = nv.clone() * nq * nk * (seq_len as f64 / (2.0 * sq));
        z_paper = z_paper + paper_zh.clone();
        p_paper = p_paper + nv.clone() + paper_zh * z_max;
        let m1 = q_h.matmul(k_h.transpose()).abs().sum() / sq; // ‖M_h‖₁/√D_h
        let a_h = nv.clone() * m1.clone() * (z_max * z_max);
        let b_h = nv * (m1 * (z_max * z_max) + 1.0);
        let o_cols = wo.clone().slice([cols.clone(), 0..d]).abs().sum_dim(0); // [1, D]
        a_rows.push(o_cols.clone() * a_h.reshape([1, 1]));
        b_rows.push(o_cols * b_h.reshape([1, 1]));
    }
    let wo_norm = linf(wo);
    let mha_z_paper = wo_norm.clone() * z_paper;
    let mha_p_paper = wo_norm * p_paper;
    let mha_z_sound = Tensor::cat(a_rows, 0).sum_dim(0).max();
    let mha_p_sound = Tensor::cat(b_rows, 0).sum_dim(0).max();
    let ln_scale = block.norm.gamma.val().abs().max();
    let ln_paper = ln_scale.clone() / (sigma_min + block.ln_epsilon);
    let ln_sound = ln_scale.clone() * layer_norm_gain_sound(d, block.ln_epsilon);
    let ffn = linf(block.ffn_in.weight.val()) * linf(block.ffn_out.weight.val()) + block.alpha2;
    BlockBounds {
        a_paper: ffn.clone() * ln_paper.clone() * (mha_z_paper.clone() + block.alpha1),
        b_paper: ffn.clone() * ln_paper.clone() * mha_p_paper.clone(),
        a_sound: ffn.clone() * ln_sound.clone() * (mha_z_sound.clone() + block.alpha1),
        b_sound: ffn.clone() * ln_sound.clone() * mha_p_sound.clone(),
        ln_scale,
        ln_paper,
        ln_sound,
        ffn,
        mha_z_paper,
        mha_p_paper,
        mha_z_sound,
        mha_p_sound,
    }
}

/// Which form of the block constants a margin uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BoundForm {
    /// The sound replacements (default).
    Sound,
    /// The paper's formulas as written.
    Paper,
}

/// The network side of the certificate.
#[derive(Clone, Debug)]
pub struct NetworkBounds {
    /// The block's constants (None for the memoryless network).
    pub block: Option<BlockBounds>,
    /// L_Γ: Π‖W‖∞ of Γ times the observation normaliser's gain.
    pub l_gamma: Tensor<1>,
    /// L_Ψ: the actor head and the parameterisation.
    pub l_psi: Tensor<1>,
}

impl NetworkBounds {
    /// (A_δ, B_δ) in the chosen form; the memoryless network passes its features straight
    /// to the heads (A_δ = 0, B_δ = 1).
    pub fn a_b(&self, form: BoundForm) -> (Tensor<1>, Tensor<1>) {
        match (&self.block, form) {
            (Some(b), BoundForm::Sound) => (b.a_sound.clone(), b.b_sound.clone()),
            (Some(b), BoundForm::Paper) => (b.a_paper.clone(), b.b_paper.clone()),
            (None, _) => {
                let device = self.l_gamma.device();
                (Tensor::zeros([1], &device), Tensor::ones([1], &device))
            }
        }
    }
}

/// ‖diag(g) W_1‖∞ · Π_{i>1} ‖W_i‖∞: an MLP whose j-th input is scaled by g_j first (the
/// observation normaliser and the sensitivity of each observation to the state).
pub fn mlp_lipschitz_input_scaled(mlp: &Mlp, g: &[f32]) -> Tensor<1> {
    let first = mlp.layers[0].weight.val();
    let [d_in, _] = first.dims();
    assert_eq!(g.len(), d_in, "one gain per input");
    let gw = Tensor::<2>::from_data(TensorData::new(g.to_vec(), [d_in, 1]), &first.device());
    mlp.layers[1..].iter().fold(linf(first * gw), |acc, l| acc * linf(l.weight.val()))
}

/// The network bounds of `net`; `input_gain[j]` bounds |δo_j| / |δx| for observation
/// component j after normalisation ([`crate::nets::policy::observation_gains`]),
/// `param_lipschitz` the parameterisation's per-output constants, `seq_len` the history
/// length L the block attends over, `sigma_min` the paper's LayerNorm σ_min.
pub fn network_bounds(net: &ActorCritic, input_gain: &[f32], cost: &crate::nets::CostParameterisation, seq_len: usize, sigma_min: f64) -> NetworkBounds {
    NetworkBounds {
        block: net.block.as_ref().map(|b| block_bounds(b, seq_len, sigma_min, net.token_scale)),
        l_gamma: mlp_lipschitz_input_scaled(&net.features, input_gain) * net.token_scale,
        l_psi: actor_lipschitz(&net.actor, cost),
    }
}

/// A `[1]` tensor's value.
pub fn scalar(t: &Tensor<1>) -> f64 {
    t.clone().into_data().iter::<f64>().next().unwrap_or(f64::NAN)
}
