//! The report's building blocks that the certificate's sections share: the spread of a
//! constant over the samples, the block's constants, the empirical block check, the loop
//! spread and a margin form's summary (with what blocks it).

use serde::Serialize;

use super::bounds::{BlockBounds, scalar};
use super::{Margin, NetScalars};

/// mean and worst case of one constant over the samples.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Spread {
    /// Mean.
    pub mean: f64,
    /// Smallest.
    pub min: f64,
    /// Largest.
    pub max: f64,
}

impl Spread {
    /// Mean, min and max of `xs` (NaN-free input expected).
    pub fn of(xs: impl Iterator<Item = f64>) -> Self {
        let v: Vec<f64> = xs.collect();
        let n = v.len().max(1) as f64;
        Spread {
            mean: v.iter().sum::<f64>() / n,
            min: v.iter().copied().fold(f64::INFINITY, f64::min),
            max: v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        }
    }
}

/// The block's constants as numbers (paper and sound).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BlockReport {
    /// ‖c‖∞.
    pub ln_scale: f64,
    /// L_g (paper, sound).
    pub ln: [f64; 2],
    /// α₂ + Π‖W_FFN‖∞.
    pub ffn: f64,
    /// L_MHA,z (paper, sound).
    pub mha_z: [f64; 2],
    /// L_MHA,p (paper, sound).
    pub mha_p: [f64; 2],
    /// A_δ (paper, sound).
    pub a_delta: [f64; 2],
    /// B_δ (paper, sound).
    pub b_delta: [f64; 2],
}

impl BlockReport {
    pub(super) fn new(b: &BlockBounds) -> Self {
        Self {
            ln_scale: scalar(&b.ln_scale),
            ln: [scalar(&b.ln_paper), scalar(&b.ln_sound)],
            ffn: scalar(&b.ffn),
            mha_z: [scalar(&b.mha_z_paper), scalar(&b.mha_z_sound)],
            mha_p: [scalar(&b.mha_p_paper), scalar(&b.mha_p_sound)],
            a_delta: [scalar(&b.a_paper), scalar(&b.a_sound)],
            b_delta: [scalar(&b.b_paper), scalar(&b.b_sound)],
        }
    }
}

/// The empirical block check.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct BlockCheck {
    /// Pairs evaluated.
    pub pairs: usize,
    /// Largest |δf|_max / (A|δz|_max + B|δp|_max), sound constants (|·|_max).
    pub max_ratio_sound: f64,
    /// ... paper's constants (|·|_max).
    pub max_ratio_paper: f64,
    /// Largest observed |δf|_max / |δz|_max with p fixed (an empirical A_δ in |·|_max).
    pub empirical_a: f64,
    /// Largest observed |δf|_max / |δp|_max with z fixed (an empirical B_δ in |·|_max).
    pub empirical_b: f64,
    /// The same pairs against the tight constants in their own norm, |·|_{2,∞}.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tight: Option<TightBlockCheck>,
}

/// The empirical block check in |·|_{2,∞} (the largest row ℓ2 norm), the tight
/// constants' norm.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct TightBlockCheck {
    /// Largest |δf|_{2,∞} / (A_δ|δz|_{2,∞} + B_δ|δp|_{2,∞}), tight constants (≤ 1: the
    /// bound holds on these pairs).
    pub max_ratio: f64,
    /// Largest observed |δf|_{2,∞} / |δz|_{2,∞} with p fixed (an empirical tight A_δ).
    pub empirical_a: f64,
    /// Largest observed |δf|_{2,∞} / |δp|_{2,∞} with z fixed (an empirical tight B_δ).
    pub empirical_b: f64,
}

/// The closed-loop spread of two noise draws from the same starts.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LoopSpread {
    /// Pairs of episodes.
    pub episodes: usize,
    /// max_t |p¹ − p²|∞ over time, over episodes \[m\].
    pub max_spread_m: Spread,
    /// |p¹ − p²|∞ at the last common step \[m\].
    pub final_spread_m: Spread,
}

/// One margin form over the samples.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MarginReport {
    /// A_δ.
    pub a_delta: f64,
    /// B_δ.
    pub b_delta: f64,
    /// γ_z.
    pub gamma_z: Spread,
    /// γ_x.
    pub gamma_x: Spread,
    /// s.
    pub s: Spread,
    /// λ(M_sg).
    pub spectral: Spread,
    /// Samples with s > 0.
    pub certified_samples: usize,
    /// s > 0 on every sample.
    pub holds: bool,
    /// The term that blocks the condition, when it fails.
    pub blocking: Option<String>,
    /// s > 0 at each evaluated sample, in sampling order (the run-level bound's input).
    #[serde(skip)]
    pub passes: Vec<bool>,
}

/// The summary of per-sample margins `ms` with the network constants `net` and the worst
/// MPC rate `rho`; `skipped` sampled states could not be evaluated and count against it.
pub(super) fn margin_summary(net: &NetScalars, ms: &[Margin], rho: f64, skipped: usize) -> MarginReport {
    let s = Spread::of(ms.iter().map(|m| m.s));
    let certified = ms.iter().filter(|m| m.s > 0.0).count();
    let holds = !ms.is_empty() && certified == ms.len() && skipped == 0;
    let blocking = (!holds).then(|| {
        let worst = ms.iter().min_by(|a, b| a.s.total_cmp(&b.s)).copied();
        match worst {
            None => "no sample could be evaluated".to_string(),
            Some(m) if m.s > 0.0 && certified == ms.len() => {
                format!("{skipped} sampled states could not be evaluated (fallback or DARE failure)")
            }
            Some(m) if !net.memoryless && m.a_delta >= 1.0 => {
                format!("A_δ = {:.3e} ≥ 1: the block itself is not certified δISS (Theorem 1)", m.a_delta)
            }
            Some(m) => {
                format!(
                    "the cross gain γ_z γ_x = {:.3e} exceeds the slack (1 − ρ)(1 − A_δ) ≤ {:.3e} (1 − ρ_mpc = {:.3e} at worst)",
                    m.gamma_z * m.gamma_x,
                    (1.0 - rho) * (1.0 - m.a_delta),
                    1.0 - rho
                )
            }
        }
    });
    MarginReport {
        a_delta: net.a_delta,
        b_delta: net.b_delta,
        gamma_z: Spread::of(ms.iter().map(|m| m.gamma_z)),
        gamma_x: Spread::of(ms.iter().map(|m| m.gamma_x)),
        s,
        spectral: Spread::of(ms.iter().map(|m| m.spectral)),
        certified_samples: certified,
        holds,
        blocking,
        passes: ms.iter().map(|m| m.s > 0.0).collect(),
    }
}

