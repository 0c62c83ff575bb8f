//! The **tight** column of the certificate: every constant of Theorem 2 sound and as tight
//! as the argument allows, on the host in f64 (the paper's and the sound columns are in
//! [`super::bounds`] and [`super::metric`] and stay as they are).
//!
//! ## 1. MPC rate: the exact generalised eigenvalue
//! Lemma 3's proof needs one inequality, A_clᵀ M_1 A_cl ⪯ ρ² M_0 (then
//! d_{M_1}(A_cl δx) ≤ ρ d_{M_0}(δx) and the metric shift of Lemma 2 is added on top). The
//! paper bounds ρ² by the Rayleigh quotient 1 − μ₂/m̄, which drops K_0ᵀQ_u,0K_0 and uses the
//! extreme eigenvalues of Q_x,0 and M_0 separately. The smallest ρ² for which the
//! inequality holds is exactly
//! ```text
//! ρ²_tight = λ_max(A_clᵀ M_1 A_cl, M_0) = λ_max(L_0⁻¹ A_clᵀ M_1 A_cl L_0⁻ᵀ),   M_0 = L_0 L_0ᵀ
//! ```
//! ([`super::metric::MpcBounds::lemma3`]), and Lemma 3 holds with it verbatim: it is the
//! same inequality with the best constant. Where the theorem does *not* allow it: A_cl is the
//! closed loop of the DRE's gain K_0 (diagonal weights, the solver's linearisation), not the
//! actual controller's ∂u*₀/∂x̃ (soft-constraint curvature, the attitude chart, the SQP
//! iterations). The rate of the controller that flies is the *local* rate of
//! [`super::local`]. Like the paper's, the tight rate is per sample; the worst over the
//! samples is reported, and the metric shift (Lemma 2) is not part of either.
//!
//! ## 2. MPC sensitivity: the exact derivative, slopes counted once
//! The theorem needs d_{M_1}(B_0 du*₀) ≤ S_Y |dY| for the network's output Y. The sound
//! column bounds ‖B_0 ∇_Y u*₀‖_{∞→M} by √m̄ ‖B_0‖₂ ‖J‖_{∞→2}/(2μ_H) with Y = (Q, P) and
//! puts the parameterisation's slopes (q_scale, p_scale, 2δ_max Q_max) into L_Ψ. Here the
//! derivative is the exact one of the op: four IFT backward passes ([`mpc_jacobians`], one
//! per component of u*₀, through [`crate::mpc::backward_batch`]: the adjoint of the
//! forward's factorisation, whichever gradient path the solve recorded) give
//! J_QP = ∂u*₀/∂(Q, P) (4 × 32(T+1)), and the parameterisation's Jacobian at the sample is
//! applied once by autodiff (`D = ∂(Q, P)/∂raw`, exact for either `p_form`), so that
//! J_raw = J_QP D = ∂u*₀/∂raw. With C = B_0ᵀ M_1 B_0 = R Rᵀ (4 × 4):
//! ```text
//! S_Y,tight = ‖M_1^½ B_0 J_raw‖_{2→2} = σ_max(Rᵀ J_raw)           (raw outputs, ℓ2)
//! ```
//! an exact number (the top singular value of a 4-row matrix). For the row-by-row
//! comparison with the sound column the same derivative is also bracketed in the paper's own
//! norm, Y = (Q, P) in ℓ∞: with G = Rᵀ J_QP = U Σ Vᵀ,
//! ```text
//! max_{y ∈ candidates} ‖G y‖₂ ≤ ‖G‖_{∞→2} ≤ √(Σ_i σ_i² ‖v_i‖₁²)
//! ```
//! (|v_iᵀy| ≤ ‖v_i‖₁ for |y|∞ ≤ 1; the candidates are sign vectors of the v_i refined by
//! y ← sign(GᵀG y)). Like the paper's S_Y, all of these are evaluated at the sampled
//! solutions, not over the segment between two trajectories.
//!
//! ## 3. Consistent norms: ℓ2 inside the network, converted once
//! Signals: a state difference in ℓ2 of the chart (converted from and to d_M once, by
//! √λ_min(M_0)); an observation row in ℓ2; a token sequence z, p ∈ ℝ^{L×D} by its largest
//! row norm |z|_{2,∞} = max_i ‖z_i‖₂; the network's raw output in ℓ2. Every linear layer
//! then costs its spectral norm σ(W) instead of ‖W‖∞ (≈ √D times less for a dense D-wide
//! layer). σ(W) is bracketed ([`spectral_norm`]): power iteration on the Gram matrix gives a
//! lower bound (a Rayleigh quotient never exceeds λ_max), and
//! ```text
//! λ_max(G) ≤ tr(G^m)^{1/m},   m = 2^s (s squarings of G/tr G, log-scaled)
//! ```
//! an upper bound for every m that overestimates by at most rank^{1/m} (≤ 1.2 % on σ for
//! s = 8 and rank ≤ 352). The certificate uses the upper bound.
//!
//! *Observations.* The observation depends on the chart state through four groups
//! (p − p_d and, with obstacles, c − p on δp; v; the attitude error and the yaw error on
//! δθ; ω), each 1-Lipschitz in its block (the sound column's convention:
//! [`crate::nets::policy::observation_gains`]). Then ‖δo‖₂² ≤ Σ_b n_b ‖δx_b‖₂² with at most
//! n_b = 2 groups per block and the yaw error's tilt factor: ‖δo‖₂ ≤ √(1 + sec²θ̄) ‖δx‖₂ over the certificate's domain
//! ([`super::domain`]; √2 at zero tilt). The normaliser's
//! 1/σ_j is folded into Γ's first layer: L_Γ,2 = g_o σ(diag(g) W_1) Π_{i>1} σ(W_i) (tanh and
//! the positional embedding are 1-Lipschitz and constant).
//!
//! *Actor.* L_Ψ,2 = Π σ(W_i), token → raw outputs (the slopes are in S_Y, item 2).
//!
//! *LayerNorm.* J = diag(c)(1/s)(C − uuᵀ/D) with C = I − 11ᵀ/D, u = (x − x̄)/s ⊥ 1,
//! |u|² = D t: C − uuᵀ/D has eigenvalues 0 (on 1), 1 − t (on u) and 1; 1/s = √((1 − t)/ε), so
//! L_g,2 = ‖c‖∞/√ε, attained at a constant row (t = 0).
//!
//! *FFN.* α₂ + σ(W₁)σ(W₂) (1-Lipschitz activation, entrywise).
//!
//! *Attention (one head).* With M_h = W_Q^h W_K^hᵀ, S_ij = z_i M_h p_jᵀ/√D_h, v_j = p_j W_V^h and
//! R_z, R_p the largest row norms of z and p (√D for rows in [−1, 1]^D), along the segment
//! between the two inputs dH_i = Σ_j P_ij dv_j + Σ_j dP_ij v_j with dP_i = (diag s − s sᵀ) dS_i,
//! so the second term is the covariance Cov_s(dS_i, v) and
//! ‖Cov_s(dS_i, v)‖₂ ≤ √Var_s(dS_i) · √(E_s‖v − E_s v‖²) ≤ ½range_j(dS_ij) · max_j ‖v_j‖₂
//! (Popoviciu, Cauchy–Schwarz). With |dS_ij| ≤ σ(M_h)(R_p|dz_i| + R_z|dp_j|)/√D_h:
//! ```text
//! |dH_h|_{2,∞} ≤ a_h |dz|_{2,∞} + b_h |dp|_{2,∞}
//! a_h = σ(W_V^h) σ(M_h) R_p²/√D_h,   b_h = σ(W_V^h)(1 + σ(M_h) R_p R_z/√D_h)
//! L_z,2 = σ(W_O) √(Σ_h a_h²),        L_p,2 = σ(W_O) √(Σ_h b_h²)    (Minkowski over heads)
//! A_δ,2 = (α₂ + σ₁σ₂) L_g,2 (α₁ + L_z,2),   B_δ,2 = (α₂ + σ₁σ₂) L_g,2 L_p,2
//! ```
//!
//! ## 4. The margins
//! *Paper form, tight constants*: s = (1 − ρ)(1 − A_δ) − γ_z γ_x with γ_z = S_Y L_Ψ A_δ,
//! γ_x = B_δ L_Γ/√λ_min(M_0), every constant from items 1–3.
//!
//! *Static form* ([`static_margin`], the theorem of [`super`]'s module doc): the network is
//! a static map of the last L observations (one layer, z = p), so it is L_N-Lipschitz with
//! L_N = L_Ψ (A_δ + B_δ) L_Γ from the window's largest state difference to the raw output,
//! and the loop contracts if s_static = 1 − ρ − γ > 0, γ = S_Y L_N /√λ_min(M_0).
//! Memoryless: A_δ = 0, B_δ = 1, the same formula.

use nalgebra::{Cholesky, DMatrix, DVector, SMatrix, SymmetricEigen, UnitQuaternion};
use serde::Serialize;

use burn::tensor::{Tensor, TensorData};

use super::metric::{Mat4, Mat12, MpcBounds};
use crate::mpc::{MpcBatch, backward_batch};
use crate::mpc::MpcSolution;
use crate::nets::{ActorCritic, CostParameterisation, DissBlock, Mlp};
use crate::quadrotor::MatB;

/// Squarings of the Gram matrix in the upper bound of σ_max (m = 2^8).
pub const SPECTRAL_SQUARINGS: usize = 8;
/// Power iterations of the lower bound of σ_max.
pub const POWER_ITERATIONS: usize = 200;
/// Sign refinements of the lower bound of ‖G‖_{∞→2}.
const SIGN_ITERATIONS: usize = 20;

/// A bracket lower ≤ σ_max(W) ≤ upper.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Spectral {
    /// Power iteration (a Rayleigh quotient of the Gram matrix).
    pub lower: f64,
    /// tr(G^m)^{1/2m}.
    pub upper: f64,
}

/// σ_max(W) bracketed (module doc, item 3).
pub fn spectral_norm(w: &DMatrix<f64>) -> Spectral {
    let g = if w.nrows() <= w.ncols() { w * w.transpose() } else { w.transpose() * w };
    let n = g.nrows();
    let tr = g.trace();
    if n == 0 || tr <= 0.0 || !tr.is_finite() {
        return Spectral { lower: 0.0, upper: if tr.is_finite() { 0.0 } else { f64::INFINITY } };
    }
    // Lower: the best Rayleigh quotient of a power iteration from a fixed start.
    let mut v = DVector::from_fn(n, |i, _| 1.0 + ((i * 7919) % 13) as f64 / 13.0);
    let mut best = 0.0f64;
    for _ in 0..POWER_ITERATIONS {
        let gv = &g * &v;
        best = best.max(v.dot(&gv) / v.dot(&v));
        let norm = gv.norm();
        if norm == 0.0 {
            break;
        }
        v = gv / norm;
    }
    // Upper: G^{2^k} = e^{L_k} A_k with tr A_k = 1.
    let mut a = &g / tr;
    let mut log_scale = tr.ln();
    for _ in 0..SPECTRAL_SQUARINGS {
        let sq = &a * &a;
        let sq = (&sq + sq.transpose()) * 0.5;
        let c = sq.trace();
        log_scale = 2.0 * log_scale + c.ln();
        a = sq / c;
    }
    let m = (1u64 << SPECTRAL_SQUARINGS) as f64;
    // A relative 1e-9 covers the rounding of the products (≈ n·2⁻⁵³ each, divided by m).
    let upper_sq = (log_scale / m).exp() * (1.0 + 1e-9);
    Spectral { lower: best.sqrt(), upper: upper_sq.max(best).sqrt() }
}

/// A `[r, c]` tensor as a host matrix (row-major).
pub fn host_matrix(t: Tensor<2>) -> DMatrix<f64> {
    let [r, c] = t.dims();
    // A parameter's buffer is shared, and NdArray copies a shared buffer out element by
    // element through a boxed iterator (slow for a layer of many entries);
    // t·1 (exact) is one vectorised pass that leaves an owned buffer, read as a typed slice.
    let data = (t * 1.0).into_data();
    let v: Vec<f64> = match data.as_slice::<f32>() {
        Ok(s) => s.iter().map(|x| *x as f64).collect(),
        Err(_) => data.iter::<f64>().collect(),
    };
    DMatrix::from_row_slice(r, c, &v)
}

fn sigma(w: &DMatrix<f64>) -> f64 {
    spectral_norm(w).upper
}

/// The block's ℓ2 constants (module doc, item 3).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BlockTight {
    /// L_g,2 = ‖c‖∞/√ε.
    pub ln: f64,
    /// α₂ + σ(W₁)σ(W₂).
    pub ffn: f64,
    /// L_MHA,z in |·|_{2,∞}.
    pub mha_z: f64,
    /// L_MHA,p in |·|_{2,∞}.
    pub mha_p: f64,
    /// A_δ in |·|_{2,∞}.
    pub a_delta: f64,
    /// B_δ in |·|_{2,∞}.
    pub b_delta: f64,
}

/// The block's ℓ2 constants for rows of z, p of norm at most `z_radius`, `p_radius`.
pub fn block_tight(block: &DissBlock, z_radius: f64, p_radius: f64) -> BlockTight {
    let d = block.d_model();
    let h = block.heads;
    let dh = d / h;
    let (wq, wk, wv, wo) = (
        host_matrix(block.query.weight.val()),
        host_matrix(block.key.weight.val()),
        host_matrix(block.value.weight.val()),
        host_matrix(block.output.weight.val()),
    );
    let sq = (dh as f64).sqrt();
    let (mut a2, mut b2) = (0.0, 0.0);
    for head in 0..h {
        let cols = head * dh;
        let q_h = wq.columns(cols, dh).into_owned();
        let k_h = wk.columns(cols, dh).into_owned();
        let v_h = wv.columns(cols, dh).into_owned();
        let m_h = &q_h * k_h.transpose();
        let (sv, sm) = (sigma(&v_h), sigma(&m_h));
        let a_h = sv * sm * p_radius * p_radius / sq;
        let b_h = sv * (1.0 + sm * p_radius * z_radius / sq);
        a2 += a_h * a_h;
        b2 += b_h * b_h;
    }
    let so = sigma(&wo);
    let (mha_z, mha_p) = (so * a2.sqrt(), so * b2.sqrt());
    let c: Vec<f64> = block.norm.gamma.val().into_data().iter::<f64>().collect();
    let ln = c.iter().fold(0.0f64, |m, v| m.max(v.abs())) / block.ln_epsilon.sqrt();
    let ffn = block.alpha2 + sigma(&host_matrix(block.ffn_in.weight.val())) * sigma(&host_matrix(block.ffn_out.weight.val()));
    BlockTight { ln, ffn, mha_z, mha_p, a_delta: ffn * ln * (block.alpha1 + mha_z), b_delta: ffn * ln * mha_p }
}

/// Π σ(W_i) over an MLP's layers, the first scaled row-wise by `input_gain` (None: 1).
pub fn mlp_spectral(mlp: &Mlp, input_gain: Option<&[f32]>) -> f64 {
    mlp.layers
        .iter()
        .enumerate()
        .map(|(i, l)| {
            let mut w = host_matrix(l.weight.val());
            if let (0, Some(g)) = (i, input_gain) {
                assert_eq!(g.len(), w.nrows(), "one gain per input");
                for (r, gr) in g.iter().enumerate() {
                    w.row_mut(r).scale_mut(*gr as f64);
                }
            }
            sigma(&w)
        })
        .product()
}

/// The network side in ℓ2 (module doc, item 3).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct NetworkTight {
    /// The block's constants (None: memoryless).
    pub block: Option<BlockTight>,
    /// L_Γ,2 from the chart state (ℓ2) to a token (ℓ2), observation gain included.
    pub l_gamma: f64,
    /// L_Ψ,2 from the token to the raw outputs.
    pub l_psi: f64,
}

impl NetworkTight {
    /// (A_δ, B_δ); the memoryless network passes its features straight on (0, 1).
    pub fn a_b(&self) -> (f64, f64) {
        self.block.as_ref().map_or((0.0, 1.0), |b| (b.a_delta, b.b_delta))
    }
}

/// The ℓ2 network constants of `net` with the normalised observation gains `input_gain` and
/// the raw observation's state gain `obs_state_gain` over the certificate's domain
/// ([`super::domain::CertDomain::obs_state_gain_l2`]).
pub fn network_tight(net: &ActorCritic, input_gain: &[f32], obs_state_gain: f64) -> NetworkTight {
    let d = net.actor.layers[0].weight.dims()[0];
    let radius = net.token_scale * (d as f64).sqrt(); // rows of s · tanh in [−s, s]^D
    NetworkTight {
        block: net.block.as_ref().map(|b| block_tight(b, radius, radius)),
        l_gamma: obs_state_gain * net.token_scale * mlp_spectral(&net.features, Some(input_gain)),
        l_psi: mlp_spectral(&net.actor, None),
    }
}

/// ∂u*₀/∂(Q, P) and ∂u*₀/∂x̃ of one solved problem.
#[derive(Clone, Debug, PartialEq)]
pub struct MpcJacobian {
    /// `[4, (T+1)·32]`, columns in the actor's raw order ([stage][Q(16), P(16)]).
    pub du_dqp: DMatrix<f64>,
    /// ∂u*₀/∂x̃ in the chart (p, v, δθ, ω).
    pub du_dx: SMatrix<f64, 4, 12>,
}

/// The exact Jacobians of every problem of a solved batch by four IFT backward passes
/// (`q`, `p` `[B, T+1, 16]` as the forward saw them). A problem that fell back has zero
/// Jacobians (its output does not depend on the inputs). `solutions` may be the first few
/// problems of `batch` (problem b of the batch is read for solution b).
pub fn mpc_jacobians(batch: &MpcBatch, solutions: &[MpcSolution], q: &[f64], p: &[f64]) -> Vec<MpcJacobian> {
    let n = solutions.len();
    let s = batch.horizon + 1;
    let mut out = vec![MpcJacobian { du_dqp: DMatrix::zeros(4, s * 32), du_dx: SMatrix::zeros() }; n];
    for k in 0..4 {
        let mut grad = vec![0.0; n * 4];
        for b in 0..n {
            grad[b * 4 + k] = 1.0;
        }
        let g = backward_batch(batch, solutions, q, p, &grad, true);
        for (b, jac) in out.iter_mut().enumerate() {
            for i in 0..s {
                for j in 0..16 {
                    jac.du_dqp[(k, i * 32 + j)] = g.q[(b * s + i) * 16 + j];
                    jac.du_dqp[(k, i * 32 + 16 + j)] = g.p[(b * s + i) * 16 + j];
                }
            }
            let gx = &g.x0[b * 13..(b + 1) * 13];
            // The backward maps the chart gradient gc to q-coordinates by 2 q ⊗ (0, gc_θ).
            let q0 = solutions[b].nominal_states.first().map_or(UnitQuaternion::identity(), |x| x.q);
            let gq = nalgebra::Quaternion::new(gx[6], gx[7], gx[8], gx[9]);
            let th = (q0.into_inner().conjugate() * gq).vector() * 0.5;
            let chart = [gx[0], gx[1], gx[2], gx[3], gx[4], gx[5], th[0], th[1], th[2], gx[10], gx[11], gx[12]];
            for (c, v) in chart.iter().enumerate() {
                jac.du_dx[(k, c)] = *v;
            }
        }
    }
    out
}

/// J_QP · ∂(Q, P)/∂x for every sample by autodiff: four VJPs of `qp(x)` at `x` `[n, a, b]`,
/// with the rows of J_QP as cotangents (one row of each result per component of u*₀).
/// The result's columns follow `x`'s per-sample layout.
pub fn chain_jacobians(x: &[f32], dims: [usize; 3], jac: &[MpcJacobian], qp: impl Fn(Tensor<3>) -> (Tensor<3>, Tensor<3>), device: &burn::tensor::Device) -> Vec<DMatrix<f64>> {
    let [n, a, b] = dims;
    let per = a * b;
    assert_eq!((x.len(), jac.len()), (n * per, n), "inputs: expected [{n}, {a}, {b}] and {n} Jacobians");
    let ad = device.clone().autodiff();
    let mut out = vec![DMatrix::zeros(4, per); n];
    for k in 0..4 {
        let leaf = Tensor::<3>::from_data(TensorData::new(x.to_vec(), dims), &ad).require_grad();
        let (q, p) = qp(leaf.clone());
        let s = q.dims()[1];
        let cot = |off: usize| {
            let v: Vec<f32> = jac.iter().flat_map(|j| (0..s).flat_map(move |i| (0..16).map(move |c| j.du_dqp[(k, i * 32 + off + c)] as f32))).collect();
            Tensor::<3>::from_data(TensorData::new(v, [n, s, 16]), &ad)
        };
        let grads = ((q * cot(0)).sum() + (p * cot(16)).sum()).backward();
        let g: Vec<f64> = leaf.grad(&grads).expect("the input is a leaf").into_data().iter::<f64>().collect();
        for (r, o) in out.iter_mut().enumerate() {
            for c in 0..per {
                o[(k, c)] = g[r * per + c];
            }
        }
    }
    out
}

/// ∂u*₀/∂raw = J_QP · ∂(Q, P)/∂raw for every sample: the parameterisation's Jacobian at
/// `raw` `[B, T+1, 32]` ([`chain_jacobians`]).
pub fn raw_jacobians(cost: &CostParameterisation, raw: &[f32], jac: &[MpcJacobian], device: &burn::tensor::Device) -> Vec<DMatrix<f64>> {
    chain_jacobians(raw, [jac.len(), cost.horizon + 1, 32], jac, |x| cost.apply(x), device)
}

/// R with Rᵀ such that ‖M^½ B w‖₂ = ‖Rᵀ w‖₂ (C = BᵀMB = R Rᵀ); None when C is singular.
pub fn input_metric_factor(m: &Mat12, b: &MatB) -> Option<Mat4> {
    let c = b.transpose() * m * b;
    Cholesky::new(0.5 * (c + c.transpose())).map(|ch| ch.l())
}

/// The spectral radius max |λ(m)| of a square matrix.
pub fn spectral_radius(m: &DMatrix<f64>) -> f64 {
    m.complex_eigenvalues().iter().map(|c| c.norm()).fold(0.0, f64::max)
}

/// σ_max of a 4-row matrix G (exact, from its 4 × 4 Gram).
pub fn top_singular_value(g: &DMatrix<f64>) -> f64 {
    let gram = g * g.transpose();
    SymmetricEigen::new(0.5 * (&gram + gram.transpose())).eigenvalues.max().max(0.0).sqrt()
}

/// ‖G‖_{∞→2} bracketed (module doc, item 2): (lower, upper).
pub fn inf_to_two(g: &DMatrix<f64>) -> (f64, f64) {
    let gram = g * g.transpose();
    let eig = SymmetricEigen::new(0.5 * (&gram + gram.transpose()));
    let rotated = eig.eigenvectors.transpose() * g; // rows σ_i v_iᵀ
    let upper = rotated.row_iter().map(|r| r.iter().map(|v| v.abs()).sum::<f64>().powi(2)).sum::<f64>().sqrt();
    let sign = |v: &DVector<f64>| v.map(|x| if x >= 0.0 { 1.0 } else { -1.0 });
    let mut lower = 0.0f64;
    for r in rotated.row_iter() {
        let mut y = sign(&r.transpose());
        for _ in 0..SIGN_ITERATIONS {
            let gy = g * &y;
            lower = lower.max(gy.norm());
            let next = sign(&(g.transpose() * gy));
            if next == y {
                break;
            }
            y = next;
        }
    }
    (lower, upper.max(lower))
}

/// The MPC-side constants of the tight column for one sample.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct MpcTight {
    /// ρ_tight = √λ_max(A_clᵀM_1A_cl, M_0).
    pub rho: f64,
    /// S_Y,tight = σ_max(Rᵀ J_raw): raw outputs (ℓ2) to d_{M_1}.
    pub s_y: f64,
    /// ‖M_1^½ B_0 ∂u*₀/∂(Q, P)‖_{∞→2}, lower bound (sign search).
    pub s_y_inf_lower: f64,
    /// ... upper bound (the paper's norm; compare with the sound column's S_Y).
    pub s_y_inf_upper: f64,
    /// λ_min(M_0).
    pub m_min: f64,
}

/// The tight MPC constants of a sample from its metric and its exact Jacobians.
pub fn mpc_tight(m: &MpcBounds, jac: &MpcJacobian, raw_jac: &DMatrix<f64>) -> MpcTight {
    let rho = m.lemma3.max(0.0).sqrt();
    let (s_y, lo, hi) = match input_metric_factor(&m.m1, &m.b0) {
        Some(r) => {
            let rt = DMatrix::from_column_slice(4, 4, r.transpose().as_slice());
            let (lo, hi) = inf_to_two(&(&rt * &jac.du_dqp));
            (top_singular_value(&(&rt * raw_jac)), lo, hi)
        }
        None => (f64::NAN, f64::NAN, f64::NAN),
    };
    MpcTight { rho, s_y, s_y_inf_lower: lo, s_y_inf_upper: hi, m_min: m.m_min }
}

/// (s, λ(M_sg)) of Theorem 2's form with the tight constants; memoryless: 1 − ρ − γ_zγ_x.
pub fn paper_form_margin(net: &NetworkTight, m: &MpcTight) -> super::Margin {
    let (a, b) = net.a_b();
    let scalars = super::NetScalars { a_delta: a, b_delta: b, l_gamma: net.l_gamma, l_psi: net.l_psi, memoryless: net.block.is_none() };
    super::margin_from(&scalars, m.rho, m.s_y, m.m_min)
}

/// The metric shift between consecutive steps, carried as a factor: Lemma 3
/// contracts into d_{M_1,k}, the next distance is measured in d_{M_0,k+1} (the DRE at the
/// next state, with the network's next Q, P), and for every δ
/// ```text
/// d_{M_0,k+1}(δ) ≤ c d_{M_1,k}(δ),   c = √λ_max(L⁻¹ M_0,k+1 L⁻ᵀ),   M_1,k = L Lᵀ
/// ```
/// (the smallest such c), so a step contracts by c ρ, not ρ, and the static-map condition
/// becomes 1 − c (ρ + γ) > 0. None if M_1,k is not positive definite.
pub fn metric_shift(m1: &Mat12, m0_next: &Mat12) -> Option<f64> {
    let l = nalgebra::Cholesky::new(*m1)?.l();
    let l_inv = l.try_inverse()?;
    let x = l_inv * m0_next * l_inv.transpose();
    let x = 0.5 * (x + x.transpose());
    let top = x.symmetric_eigenvalues().max();
    (top.is_finite() && top >= 0.0).then(|| top.sqrt())
}

/// The static-map margin with the metric shift `c` carried as a factor: 1 − c (ρ + γ)
/// ([`metric_shift`]; c = 1 gives [`static_margin`]'s).
pub fn shifted_static_margin(net: &NetworkTight, m: &MpcTight, c: f64) -> f64 {
    let (gamma, _) = static_margin(net, m);
    1.0 - c * (m.rho + gamma)
}

/// The static-map small gain (module doc, item 4): (γ, s_static = 1 − ρ − γ).
pub fn static_margin(net: &NetworkTight, m: &MpcTight) -> (f64, f64) {
    let (a, b) = net.a_b();
    let gamma = m.s_y * net.l_psi * (a + b) * net.l_gamma / m.m_min.sqrt();
    (gamma, 1.0 - m.rho - gamma)
}
