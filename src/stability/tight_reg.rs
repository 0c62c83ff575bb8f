//! The regulariser on the tight static-map margin (`[stability] form = "tight"`).
//!
//! The tight column ([`super::tight`]) certifies the loop when
//! ```text
//! r = γ / (1 − ρ) < 1,   γ = S_Y,2 · L_N / √λ_min(M_0),   L_N = L_Ψ,2 (A_δ,2 + B_δ,2) L_Γ,2
//! ```
//! (the static-map theorem of [`super`]'s module doc). The MPC side (ρ, S_Y,2, λ_min(M_0))
//! is evaluated exactly per sample on the host ([`super::tight::mpc_tight`]) and held
//! constant (docs/design.md, "The certificate"); the network side L_N is rebuilt here as
//! tensor code, so that every network weight it depends on receives a gradient:
//! ```text
//! loss = coef · mean_b max(0, log r_b − log r*),   log r_b = c_b + log L_N,
//! c_b = log S_Y,2,b − ½ log λ_min(M_0,b) − log(1 − ρ_b)
//! ```
//! zero exactly where the tight static-map certificate holds with the factor r* ≤ 1 to
//! spare (`ratio_target`, default ½: the network gain is one global number but the MPC
//! side varies with the state, so a policy trained to r = 1 on its rollout samples
//! violates it on a few unseen states), scale-free (a log-barrier
//! on the ratio: its gradient is coef · ∇ log L_N on the samples that still fail), and in
//! f32 without overflow (log L_N is a sum of logarithms of single norms).
//!
//! *Spectral norms with gradients.* σ(W) = max_{|u|=|v|=1} uᵀWv, and where the top
//! singular value is simple its gradient is u vᵀ (Danskin). The pair (u, v) is found on
//! the host by [`top_pair`] (Lanczos, then within one PPO update a few power steps from
//! the last pair: [`PairCache`]) and σ is formed as the tensor sum(W ⊙ u vᵀ). Its value is
//! σ (a Rayleigh-type lower estimate after the power steps); the certificate itself always uses the certified
//! upper end of [`super::tight::spectral_norm`], so the regulariser steers, the
//! certificate judges. The attention products M_h = W_Q^h W_K^hᵀ are formed as tensors,
//! so the gradient reaches both factors; ‖c‖∞ of the LayerNorm is a max of |c_i| (its
//! subgradient). Everything else matches [`super::tight::network_tight`] term by term
//! (the tests compare the two and check the gradient against finite differences).
//!
//! If ρ_b ≥ 1 (no contraction slack at that sample) the ratio is infinite; 1 − ρ is then
//! floored at [`RHO_SLACK_FLOOR`], which keeps the hinge active with a finite constant.

use burn::tensor::{Tensor, TensorData};
use nalgebra::{DMatrix, DVector};

use super::tight::{MpcTight, host_matrix};
use crate::nets::{ActorCritic, DissBlock, Mlp};

/// Power iterations from a cached pair ([`PairCache`]).
pub const WARM_ITERATIONS: usize = 4;
/// Krylov dimension of a cold start ([`top_pair`]).
pub const LANCZOS_STEPS: usize = 64;
/// Floor of 1 − ρ in c_b (module doc).
pub const RHO_SLACK_FLOOR: f64 = 1e-12;

/// The top singular pair (u, v) of W, W v = σ u: `iterations` steps of the power iteration
/// x ← WᵀW x (matrix–vector products) from `start`, or without one a cold start: Lanczos
/// on WᵀW with full reorthogonalisation, [`LANCZOS_STEPS`] steps (exact when W has no
/// more columns) from W's longest row (whose product with the top right singular vector
/// is σ u_i: not orthogonal to it unless u_i = 0), then one power step. It agrees with an
/// SVD to 1e-12 relative on the tests' matrices, at a fraction of a full SVD's cost in the
/// update. Zero vectors for W = 0.
pub fn top_pair(w: &DMatrix<f64>, start: Option<&DVector<f64>>, iterations: usize) -> (DVector<f64>, DVector<f64>) {
    let (r, c) = w.shape();
    let zeros = || (DVector::zeros(r), DVector::zeros(c));
    let (mut v, steps) = match start {
        Some(v) if v.len() == c => (v.clone(), iterations.max(1)),
        _ => match lanczos_top_right(w) {
            Some(v) => (v, 1),
            None => return zeros(),
        },
    };
    let mut u = DVector::zeros(r);
    for _ in 0..steps {
        u = w * &v;
        let nu = u.norm();
        if nu == 0.0 || !nu.is_finite() {
            return zeros();
        }
        u /= nu;
        v = w.tr_mul(&u);
        let nv = v.norm();
        if nv == 0.0 {
            return zeros();
        }
        v /= nv;
    }
    (u, v)
}

/// The top eigenvector of WᵀW by Lanczos with full reorthogonalisation (None for W = 0 or
/// non-finite W).
fn lanczos_top_right(w: &DMatrix<f64>) -> Option<DVector<f64>> {
    let (r, c) = w.shape();
    let longest = (0..r).max_by(|&a, &b| w.row(a).norm_squared().total_cmp(&w.row(b).norm_squared()))?;
    let start = w.row(longest).transpose();
    let n = start.norm();
    if n == 0.0 || !n.is_finite() {
        return None;
    }
    let mut basis = vec![start / n];
    let (mut alpha, mut beta) = (Vec::new(), Vec::new());
    for j in 0..LANCZOS_STEPS.min(c) {
        let mut z = w.tr_mul(&(w * &basis[j]));
        alpha.push(basis[j].dot(&z));
        // Twice against the whole basis: the three-term recurrence alone loses orthogonality.
        for _ in 0..2 {
            for q in &basis {
                let h = q.dot(&z);
                z.axpy(-h, q, 1.0);
            }
        }
        let b = z.norm();
        if !b.is_finite() {
            return None;
        }
        if j + 1 == LANCZOS_STEPS.min(c) || b <= 1e-14 * alpha[0].abs() {
            break;
        }
        beta.push(b);
        basis.push(z / b);
    }
    let k = alpha.len();
    let t = DMatrix::from_fn(k, k, |i, j| if i == j { alpha[i] } else if i + 1 == j || j + 1 == i { beta[i.min(j)] } else { 0.0 });
    let eig = nalgebra::SymmetricEigen::new(t);
    let top = eig.eigenvalues.imax();
    let y = eig.eigenvectors.column(top);
    let mut v = DVector::zeros(c);
    for (q, yj) in basis.iter().zip(y.iter()) {
        v.axpy(*yj, q, 1.0);
    }
    let nv = v.norm();
    (nv > 0.0 && nv.is_finite()).then(|| v / nv)
}

/// The right singular vectors of the last evaluation, per matrix, to warm-start the next
/// one: within one PPO update the weights move by one Adam step per minibatch, so
/// [`WARM_ITERATIONS`] power steps from the last pair replace a cold start. The trainer makes a fresh cache per iteration, so a resumed run (which restarts
/// at an iteration boundary) computes exactly what the uninterrupted one did.
#[derive(Debug, Default)]
pub struct PairCache {
    right: Vec<Option<DVector<f64>>>,
    next: usize,
}

impl PairCache {
    /// σ(W) as a tensor with gradient u vᵀ: sum(W ⊙ u vᵀ), the pair from W's current value.
    pub fn spectral(&mut self, w: Tensor<2>) -> Tensor<1> {
        let [r, c] = w.dims();
        let slot = self.next;
        self.next += 1;
        if self.right.len() <= slot {
            self.right.resize(slot + 1, None);
        }
        let start = self.right[slot].as_ref();
        let (u, v) = top_pair(&host_matrix(w.clone().detach()), start, WARM_ITERATIONS);
        let outer: Vec<f32> = (0..r).flat_map(|i| (0..c).map(|j| (u[i] * v[j]) as f32).collect::<Vec<_>>()).collect();
        self.right[slot] = Some(v);
        let outer = Tensor::<2>::from_data(TensorData::new(outer, [r, c]), &w.device());
        (w * outer).sum()
    }

    /// Starts a new evaluation of the same network (the matrices come in the same order).
    fn rewind(&mut self) {
        self.next = 0;
    }
}

/// log Π σ(W_i) over an MLP's layers, the first scaled row-wise by `input_gain`.
fn log_mlp_spectral(mlp: &Mlp, input_gain: Option<&[f32]>, cache: &mut PairCache) -> Tensor<1> {
    mlp.layers
        .iter()
        .enumerate()
        .map(|(i, l)| {
            let mut w = l.weight.val();
            if let (0, Some(g)) = (i, input_gain) {
                let [r, _] = w.dims();
                assert_eq!(g.len(), r, "one gain per input");
                let gain = Tensor::<2>::from_data(TensorData::new(g.to_vec(), [r, 1]), &w.device());
                w = w * gain;
            }
            cache.spectral(w).log()
        })
        .reduce(|a, b| a + b)
        .expect("an MLP has at least one layer")
}

/// log(A_δ,2 + B_δ,2) of the block as a tensor (rows of z, p of norm ≤ `radius`).
fn log_block_gain(block: &DissBlock, radius: f64, cache: &mut PairCache) -> Tensor<1> {
    let d = block.d_model();
    let dh = d / block.heads;
    let (wq, wk, wv) = (block.query.weight.val(), block.key.weight.val(), block.value.weight.val());
    let r2 = radius * radius / (dh as f64).sqrt(); // R_z R_p / √D_h
    let (mut a_heads, mut b_heads) = (Vec::new(), Vec::new());
    for head in 0..block.heads {
        let cols = head * dh..(head + 1) * dh;
        let sv = cache.spectral(wv.clone().slice([0..d, cols.clone()]));
        let sm = cache.spectral(wq.clone().slice([0..d, cols.clone()]).matmul(wk.clone().slice([0..d, cols]).transpose()));
        a_heads.push(sv.clone() * sm.clone() * r2); // a_h
        b_heads.push(sv * (sm * r2).add_scalar(1.0)); // b_h
    }
    let root_sum_sq = |x: Vec<Tensor<1>>| x.into_iter().map(|t| t.clone() * t).reduce(|a, b| a + b).expect("H ≥ 1").sqrt();
    let mha = (root_sum_sq(a_heads) + root_sum_sq(b_heads)) * cache.spectral(block.output.weight.val());
    let ln = block.norm.gamma.val().abs().max() / block.ln_epsilon.sqrt();
    let ffn = (cache.spectral(block.ffn_in.weight.val()) * cache.spectral(block.ffn_out.weight.val())).add_scalar(block.alpha2);
    // A_δ + B_δ = ffn · ln · (α₁ + L_z + L_p).
    ffn.log() + ln.log() + mha.add_scalar(block.alpha1).log()
}

/// log L_N = log(L_Ψ,2 (A_δ,2 + B_δ,2) L_Γ,2) of `net` as a tensor on the weights' device
/// (term by term [`super::tight::network_tight`], with estimated spectral norms).
/// `obs_state_gain` is the raw observation's state gain over the certificate's domain.
pub fn log_network_gain(net: &ActorCritic, input_gain: &[f32], obs_state_gain: f64, cache: &mut PairCache) -> Tensor<1> {
    cache.rewind();
    let d = net.actor.layers[0].weight.dims()[0];
    let radius = net.token_scale * (d as f64).sqrt();
    let l_gamma = log_mlp_spectral(&net.features, Some(input_gain), cache).add_scalar((obs_state_gain * net.token_scale).ln());
    let l_psi = log_mlp_spectral(&net.actor, None, cache);
    match &net.block {
        Some(b) => l_gamma + l_psi + log_block_gain(b, radius, cache),
        None => l_gamma + l_psi,
    }
}

/// c_b = log S_Y,2 − ½ log λ_min(M_0) − log(1 − ρ) of one sample (module doc).
pub fn mpc_log_factor(m: &MpcTight) -> f64 {
    m.s_y.ln() - 0.5 * m.m_min.ln() - (1.0 - m.rho).max(RHO_SLACK_FLOOR).ln()
}

/// The tight regulariser and the per-sample static margins s_b = 1 − ρ_b − γ_b:
/// (coef · mean_b max(0, c_b + log L_N − log r*), s) with r* = `ratio_target`. Samples
/// with a non-finite c_b are skipped; None if none is left.
pub fn tight_regulariser(log_gain: Tensor<1>, mpc: &[MpcTight], coef: f64, ratio_target: f64) -> Option<(Tensor<1>, Vec<f64>)> {
    let rows: Vec<&MpcTight> = mpc.iter().filter(|m| mpc_log_factor(m).is_finite()).collect();
    if rows.is_empty() {
        return None;
    }
    let c: Vec<f32> = rows.iter().map(|m| (mpc_log_factor(m) - ratio_target.ln()) as f32).collect();
    let n = c.len();
    let c = Tensor::<1>::from_data(TensorData::new(c, [n]), &log_gain.device());
    let log_ratio = c + log_gain.clone().expand([n]);
    let loss = burn::tensor::activation::relu(log_ratio).mean() * coef;
    let l_n = super::bounds::scalar(&log_gain.detach()).exp();
    let s = rows.iter().map(|m| 1.0 - m.rho - m.s_y * l_n / m.m_min.sqrt()).collect();
    Some((loss, s))
}
