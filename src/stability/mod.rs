//! The stability certificate and its regulariser (docs/design.md, "The certificate"; paper
//! Theorems 1–2, Lemmas 2–3).
//!
//! - [`bounds`]: the networks' Lipschitz constants (A_δ, B_δ, L_Γ, L_Ψ) as tensor code, in
//!   the paper's form and in sound replacements derived there;
//! - [`metric`]: the MPC side (terminal target, DARE, DRE, μ₂, m̄, ρ_mpc, κ, S_Y) on the host;
//! - this module: the margin of Theorem 2 and the regulariser;
//! - [`certify`]: `stac certify` (sampling, the table, the empirical δISS check).
//!
//! Theorem 2 (interconnected contraction): with γ_z = S_Y L_Ψ A_δ and
//! γ_x = B_δ L_Γ / √λ_min(M_0), the loop contracts if
//! ```text
//! s = (1 − ρ_mpc)(1 − A_δ) − γ_z γ_x > 0
//! ```
//! for every state of the evaluated set. For the memoryless network (`acmpc`) there is no
//! block state and the network gain feeds straight back, d_M⁺ ≤ (ρ + S_Y L_Ψ L_Γ/√λ_min(M)) d_M,
//! so its margin is s = 1 − ρ − S_Y L_Ψ L_Γ/√λ_min(M) (the paper's formula with A_δ = 0
//! would drop the network altogether).
//!
//! Equivalently (Perron–Frobenius), s > 0 ⟺ the spectral radius of the non-negative gain
//! matrix M_sg = [ρ γ_z; γ_x A_δ] is below 1:
//! λ(M_sg) = (ρ + A_δ)/2 + √(((ρ − A_δ)/2)² + γ_z γ_x) (memoryless: λ = ρ + γ_z γ_x).
//!
//! Regulariser (`form = "margin"`, the paper's): coef · mean_b max(0, s_target − s_b) over a batch, with gradients through
//! the network norms and through Q (μ₂ and μ_H are minima of Q's entries); the metric
//! M_0 (m̄, λ_min), ‖B_0‖₂ and ‖J‖_{∞→2} are held constant. With the
//! honest constants s is of order −10²⁵ at initialisation, so the paper's form gives
//! gradients beyond f32 (the authors' code folds unexplained scale factors into it).
//! `form = "log-spectral"` penalises the same condition scale-free:
//! coef · mean_b max(0, log λ_b(M_sg)) — zero exactly where the certificate holds.
//! `form = "tight"` ([`tight_reg`]) is the log-barrier on the tight static-map ratio
//! γ/(1 − ρ) of the theorem below, with the exact MPC constants held per sample and the
//! network's ℓ2 gain as tensor code. No other
//! constant enters: the coefficient, the target, σ_min and the bound form are config
//! fields of `[stability]` and every one is printed by `stac certify`.
//!
//! The tight column ([`tight`], reported by [`tight_report`]) recomputes every constant
//! soundly and as tight as the argument allows (the exact MPC rate and derivative, ℓ2 norms
//! inside the network); [`local`] linearises the flown loop along the samples.
//!
//! ## The network as what it is: a static map of the delayed, noisy history
//! The paper's block is a layer recursion z⁺ = f(z, p) and Theorem 2 treats it as a
//! dynamical system (γ_z = S_Y L_Ψ A_δ, A_δ < 1 required). The network that flies is one
//! layer with z = p: a *static* map of the last L observations,
//! Y_k = N(o_{k−L+1}, …, o_k), o_j = observe(x_j ⊞ n_j). [`tight::static_margin`] computes the
//! small-gain condition of that loop:
//!
//! **Theorem (static map of a delayed history).** Let d_k = d_{M_k}(x¹_k, x²_k) for two
//! trajectories of the plant with the MPC, and suppose that for every k
//! (i) d_{k+1} ≤ ρ d_k + S_Y |ΔY_k| + w_k (Lemma 3 with the metric shift and the process
//! disturbance in w_k, |w_k| ≤ w̄), (ii) |ΔY_k| ≤ L_N max_{k−L<j≤k} |Δo_j| + ν_k (the network is
//! L_N-Lipschitz in its window; ν_k ≤ ν̄ collects the observation noise), and
//! (iii) |Δo_j| ≤ c d_j (c = c_o/√λ_min(M), the observation's Lipschitz constant from the
//! metric). With γ = S_Y L_N c and θ = ρ + γ: if θ < 1, then
//! V_k = max_{k−L<j≤k} d_j obeys V_{k+L} ≤ θ V_k + L e with e = w̄ + S_Y ν̄, so the loop
//! is incrementally exponentially stable with rate θ^{1/L} per step and
//! limsup_k V_k ≤ L e/(1 − θ) (incremental ISS from noise and disturbance).
//!
//! *Proof.* By (i)–(iii), d_{k+1} ≤ ρ d_k + γ V_k + e ≤ θ V_k + e, since d_k ≤ V_k. Hence
//! V_{k+1} ≤ max(V_k, θ V_k + e) ≤ V_k + e, and by induction V_{k+i} ≤ V_k + i e. Then
//! d_{k+i} ≤ θ V_{k+i−1} + e ≤ θ V_k + i e for i = 1..L, and V_{k+L} = max_{i ≤ L} d_{k+i}
//! ≤ θ V_k + L e. Iterating, V_{k+jL} ≤ θ^j V_k + L e/(1 − θ): the rate and the limit. ∎
//!
//! The condition is s_static = 1 − ρ − γ > 0: A_δ < 1 is not needed (the layer recursion
//! is not iterated), the block enters through its total gain A_δ + B_δ in p (z = p), and
//! for the memoryless network (L = 1) it is the memoryless margin above. Theorem 2's form
//! is kept (paper and sound columns, and with the tight constants) for fidelity; the
//! certificate reports both.

mod block_check;
pub mod bounds;
pub mod certify;
pub mod common_metric;
pub mod domain;
mod flown;
pub mod local;
pub mod metric;
pub mod regulariser;
pub mod report;
pub mod summary;
pub mod tight;
pub mod tight_reg;
pub mod tight_report;
pub mod tight_text;
pub mod verdict;

use burn::tensor::activation::relu;
use burn::tensor::{Tensor, TensorData};
use serde::{Deserialize, Serialize};

use bounds::{BoundForm, NetworkBounds, scalar};
use metric::MpcBounds;

use crate::error::{ConfigError, field_check};

/// The regulariser's form.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RegulariserForm {
    /// coef · mean max(0, s_target − s) (paper).
    Margin,
    /// coef · mean max(0, log λ(M_sg)) (scale-free, same zero set for s_target = 0).
    LogSpectral,
    /// coef · mean max(0, log(γ/(1 − ρ))) on the tight static-map margin ([`tight_reg`]).
    Tight,
}

/// `[stability] gradient`: how the two gradients are combined.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RegGradient {
    /// One global clip of the sum (the default, and what a preset without the key gets).
    #[default]
    Shared,
    /// Each gradient clipped to its own norm, then summed.
    Separate,
    /// The PPO gradient's conflicting component along the regulariser's removed, then as
    /// `separate`.
    Projected,
    /// Each gradient (clipped to its own norm) steps its own Adam state.
    TwoAdam,
}

/// `[stability]` of a model preset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StabilityConfig {
    /// Regulariser coefficient (paper: 1e-3 for `stac`; 0 for `vanilla`).
    pub coef: f64,
    /// Regulariser form: `margin` (paper), `log-spectral` or `tight`.
    pub form: RegulariserForm,
    /// Margin the `margin` form asks for.
    pub s_target: f64,
    /// The `tight` form's aim: γ ≤ ratio_target · (1 − ρ). In (0, 1] it aims at the
    /// certificate (below 1 leaves room for states the training samples missed). Above 1
    /// (at most 1e12) it no longer aims at a certificate: it caps how far from one the
    /// policy may go, at log₁₀ ratio_target orders short (a budget; results/regime §12).
    pub ratio_target: f64,
    /// Block constants in the regulariser and the headline margin: `sound` or `paper`.
    pub bounds: BoundForm,
    /// σ_min of the paper's LayerNorm term (0 is the sound default).
    pub sigma_min: f64,
    /// How the regulariser's gradient joins the PPO gradient in a step
    /// ([`crate::ppo::combine`]): `shared` (one global clip; the default),
    /// `separate` or `projected`.
    pub gradient: RegGradient,
    /// The regulariser gradient's own norm bound under `separate` and `projected`.
    pub max_grad_norm: f64,
    /// `[stability.domain]`: the observed states the certificate covers and the
    /// observation gain over them ([`domain`]); the `tight` regulariser uses the same gain.
    pub domain: domain::CertDomain,
}

impl Default for StabilityConfig {
    fn default() -> Self {
        Self {
            coef: 1e-3,
            form: RegulariserForm::LogSpectral,
            s_target: 0.0,
            ratio_target: 0.5,
            bounds: BoundForm::Sound,
            sigma_min: 0.0,
            gradient: RegGradient::Shared,
            max_grad_norm: 0.5,
            domain: domain::CertDomain::default(),
        }
    }
}

impl StabilityConfig {
    /// Checks ranges; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        field_check("stability.coef", self.coef >= 0.0 && self.coef.is_finite(), "must be ≥ 0")?;
        field_check("stability.s_target", self.s_target.is_finite(), "must be finite")?;
        field_check(
            "stability.ratio_target",
            self.ratio_target > 0.0 && self.ratio_target <= 1e12,
            "must lie in (0, 1e12] (≤ 1 aims at the certificate, above 1 caps the orders short at log10 of it)",
        )?;
        field_check("stability.sigma_min", self.sigma_min >= 0.0, "must be ≥ 0")?;
        field_check("stability.max_grad_norm", self.max_grad_norm > 0.0 && self.max_grad_norm.is_finite(), "must be > 0")?;
        self.domain.validate()
    }
}

/// The small-gain quantities of one sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Margin {
    /// A_δ used.
    pub a_delta: f64,
    /// B_δ used.
    pub b_delta: f64,
    /// γ_z = S_Y L_Ψ A_δ (memoryless: S_Y L_Ψ).
    pub gamma_z: f64,
    /// γ_x = B_δ L_Γ/√λ_min(M_0).
    pub gamma_x: f64,
    /// s of Theorem 2.
    pub s: f64,
    /// Spectral radius of M_sg (< 1 ⟺ s > 0).
    pub spectral: f64,
}

/// Network constants as host numbers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NetScalars {
    /// A_δ.
    pub a_delta: f64,
    /// B_δ.
    pub b_delta: f64,
    /// L_Γ.
    pub l_gamma: f64,
    /// L_Ψ.
    pub l_psi: f64,
    /// True for the memoryless network.
    pub memoryless: bool,
}

impl NetScalars {
    /// From the tensor bounds in the given form.
    pub fn from_bounds(b: &NetworkBounds, form: BoundForm) -> Self {
        let (a, bd) = b.a_b(form);
        Self { a_delta: scalar(&a), b_delta: scalar(&bd), l_gamma: scalar(&b.l_gamma), l_psi: scalar(&b.l_psi), memoryless: b.block.is_none() }
    }
}

/// Theorem 2's margin for one sample.
pub fn margin(net: &NetScalars, mpc: &MpcBounds) -> Margin {
    margin_from(net, mpc.rho, mpc.s_y, mpc.m_min)
}

/// Theorem 2's margin from the network constants and the MPC's ρ, S_Y and λ_min(M_0).
pub fn margin_from(net: &NetScalars, rho: f64, s_y: f64, m_min: f64) -> Margin {
    let gamma_x = net.b_delta * net.l_gamma / m_min.sqrt();
    if net.memoryless {
        let gamma_z = s_y * net.l_psi;
        let s = 1.0 - rho - gamma_z * gamma_x;
        return Margin { a_delta: 0.0, b_delta: 1.0, gamma_z, gamma_x, s, spectral: 1.0 - s };
    }
    let gamma_z = s_y * net.l_psi * net.a_delta;
    Margin {
        a_delta: net.a_delta,
        b_delta: net.b_delta,
        gamma_z,
        gamma_x,
        s: (1.0 - rho) * (1.0 - net.a_delta) - gamma_z * gamma_x,
        spectral: 0.5 * (rho + net.a_delta) + (0.25 * (rho - net.a_delta).powi(2) + gamma_z * gamma_x).sqrt(),
    }
}

/// The regulariser and the per-sample margins as tensors: `q` is the batch's diag Q
/// `[B, T+1, 16]` (tracked), `mpc` its host constants (one per row of `q`).
pub fn regulariser(bounds: &NetworkBounds, q: Tensor<3>, mpc: &[MpcBounds], cfg: &StabilityConfig) -> (Tensor<1>, Tensor<1>) {
    let [b, s, w] = q.dims();
    assert_eq!(b, mpc.len(), "one set of MPC constants per sample");
    let device = q.device();
    let col = |f: &dyn Fn(&MpcBounds) -> f64| Tensor::<1>::from_data(TensorData::new(mpc.iter().map(|m| f(m) as f32).collect::<Vec<_>>(), [b]), &device);
    let mu2 = q.clone().slice([0..b, 0..1, 0..12]).reshape([b, 12]).min_dim(1).reshape([b]);
    let mu_h = q.reshape([b, s * w]).min_dim(1).reshape([b]);
    let m_max = col(&|m| m.m_max);
    let rho = (mu2 / m_max.clone()).neg().add_scalar(1.0).clamp_min(1e-12).sqrt();
    let s_y = (m_max.sqrt() * col(&|m| m.b_norm * m.j_norm)) / (mu_h * 2.0);
    let (a, bd) = bounds.a_b(cfg.bounds);
    let gamma_x = (bd * bounds.l_gamma.clone()).reshape([1]) / col(&|m| m.m_min.sqrt());
    let (margin, spectral) = if bounds.block.is_none() {
        let cross = s_y * bounds.l_psi.clone() * gamma_x;
        (rho.clone().neg().add_scalar(1.0) - cross.clone(), rho + cross)
    } else {
        let cross = s_y * (bounds.l_psi.clone() * a.clone()) * gamma_x;
        let margin = rho.clone().neg().add_scalar(1.0) * a.clone().neg().add_scalar(1.0) - cross.clone();
        let half_diff = (rho.clone() - a.clone()) * 0.5;
        let spectral = (rho + a) * 0.5 + (half_diff.clone() * half_diff + cross).sqrt();
        (margin, spectral)
    };
    let loss = match cfg.form {
        RegulariserForm::Margin => relu(margin.clone().neg().add_scalar(cfg.s_target)).mean() * cfg.coef,
        RegulariserForm::LogSpectral => relu(spectral.log()).mean() * cfg.coef,
        // Needs the exact MPC derivatives; the trainer and `stac certify` call it directly.
        RegulariserForm::Tight => panic!("the tight form is tight_reg::tight_regulariser, not regulariser()"),
    };
    (loss, margin)
}

#[cfg(test)]
mod tests;
#[cfg(test)]
mod tight_reg_tests;
#[cfg(test)]
mod tight_tests;
