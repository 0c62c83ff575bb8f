//! The stability certificate and its regulariser (SPEC §7, paper Theorems 1–2, Lemmas 2–3).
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
//! M_0 (m̄, λ_min), ‖B_0‖₂ and ‖J‖_{∞→2} are held constant (SPEC §7 allows it). With the
//! honest constants s is of order −10²⁵ at initialisation, so the paper's form gives
//! gradients beyond f32 (the authors' code folds unexplained scale factors into it).
//! `form = "log-spectral"` penalises the same condition scale-free:
//! coef · mean_b max(0, log λ_b(M_sg)) — zero exactly where the certificate holds.
//! No other
//! constant enters: the coefficient, the target, σ_min and the bound form are config
//! fields of `[stability]` and every one is printed by `stac certify`.

pub mod bounds;
pub mod certify;
pub mod metric;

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
}

/// `[stability]` of a model preset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StabilityConfig {
    /// Regulariser coefficient (paper: 1e-3 for `stac`; 0 for `vanilla`).
    pub coef: f64,
    /// Regulariser form: `margin` (paper) or `log-spectral`.
    pub form: RegulariserForm,
    /// Margin the `margin` form asks for.
    pub s_target: f64,
    /// Block constants in the regulariser and the headline margin: `sound` or `paper`.
    pub bounds: BoundForm,
    /// σ_min of the paper's LayerNorm term (0 is the sound default).
    pub sigma_min: f64,
}

impl Default for StabilityConfig {
    fn default() -> Self {
        Self { coef: 1e-3, form: RegulariserForm::LogSpectral, s_target: 0.0, bounds: BoundForm::Sound, sigma_min: 0.0 }
    }
}

impl StabilityConfig {
    /// Checks ranges; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        field_check("stability.coef", self.coef >= 0.0 && self.coef.is_finite(), "must be ≥ 0")?;
        field_check("stability.s_target", self.s_target.is_finite(), "must be finite")?;
        field_check("stability.sigma_min", self.sigma_min >= 0.0, "must be ≥ 0")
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
    let gamma_x = net.b_delta * net.l_gamma / mpc.m_min.sqrt();
    if net.memoryless {
        let gamma_z = mpc.s_y * net.l_psi;
        let s = 1.0 - mpc.rho - gamma_z * gamma_x;
        return Margin { a_delta: 0.0, b_delta: 1.0, gamma_z, gamma_x, s, spectral: 1.0 - s };
    }
    let gamma_z = mpc.s_y * net.l_psi * net.a_delta;
    Margin {
        a_delta: net.a_delta,
        b_delta: net.b_delta,
        gamma_z,
        gamma_x,
        s: (1.0 - mpc.rho) * (1.0 - net.a_delta) - gamma_z * gamma_x,
        spectral: 0.5 * (mpc.rho + net.a_delta) + (0.25 * (mpc.rho - net.a_delta).powi(2) + gamma_z * gamma_x).sqrt(),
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
    };
    (loss, margin)
}

#[cfg(test)]
mod tests;
