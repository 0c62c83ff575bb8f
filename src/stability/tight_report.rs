//! The tight column and the flown loop in `stac certify`'s report: aggregation over the
//! samples, the row-by-row comparison with the sound column (orders of magnitude gained)
//! and the side-by-side table bound / local / observed. The constants are derived in
//! [`super::tight`] and [`super::local`].

use serde::Serialize;

use super::NetScalars;
use super::report::{BlockReport, MarginReport, Spread, margin_summary};
use super::local::LocalSample;
use super::metric::MpcBounds;
use super::tight::{MpcTight, NetworkTight, paper_form_margin, static_margin};

/// One constant in the three forms, worst case over the samples where it is per sample.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TightRow {
    /// What the row is.
    pub name: String,
    /// The paper's form (None where it has none or it equals the sound form's input).
    pub paper: Option<f64>,
    /// The sound form.
    pub sound: Option<f64>,
    /// The tight form.
    pub tight: f64,
    /// log₁₀(sound / tight) for a constant that should be small, log₁₀(tight / sound) for a
    /// slack that should be large; None without a sound value or for a signed margin.
    pub orders_gained: Option<f64>,
    /// The norm the tight value is in, where it differs from the sound one's.
    pub note: String,
}

/// The tight column of the certificate.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TightReport {
    /// The network's ℓ2 constants.
    pub network: NetworkTight,
    /// ρ_tight = √λ_max(A_clᵀM_1A_cl, M_0).
    pub rho: Spread,
    /// S_Y,tight (raw outputs ℓ2 → d_{M_1}).
    pub s_y: Spread,
    /// ‖M_1^½ B_0 ∂u*₀/∂(Q, P)‖_{∞→2}, lower bound.
    pub s_y_inf_lower: Spread,
    /// ... upper bound.
    pub s_y_inf_upper: Spread,
    /// Theorem 2's form with the tight constants.
    pub margin: MarginReport,
    /// The static-map small gain: γ = S_Y L_Ψ (A_δ + B_δ) L_Γ / √λ_min(M_0).
    pub static_gamma: Spread,
    /// s_static = 1 − ρ − γ.
    pub static_s: Spread,
    /// Samples with s_static > 0.
    pub static_certified: usize,
    /// s_static > 0 at each sample, in sampling order (the run-level bound's input).
    #[serde(skip)]
    pub static_passes: Vec<bool>,
    /// log₁₀ of the factor by which γ must shrink for s_static > 0 (worst sample).
    pub static_orders_remaining: f64,
    /// The metric shift c = √λ_max(M_1,k⁻¹ M_0,k+1) over the samples whose next step was
    /// flown ([`super::tight::metric_shift`]).
    pub shift: Spread,
    /// Its part from the DRE's horizon alone: √λ_max(M_1,k⁻¹ M_0,k) at the same sample
    /// (M_0 has one more step to go than M_1; c would be this if the state did not move).
    pub shift_horizon: Spread,
    /// Samples with a measured shift.
    pub shift_measured: usize,
    /// Samples whose episode ended at them (no next step of the loop: left out).
    pub shift_ended: usize,
    /// Samples whose next state could not be evaluated (they count against).
    pub shift_unevaluated: usize,
    /// 1 − c (ρ + γ) over the measured samples.
    pub shift_s: Spread,
    /// Measured samples with 1 − c (ρ + γ) > 0.
    pub shift_certified: usize,
    /// 1 − c (ρ + γ) > 0 at each measured sample, in sampling order.
    #[serde(skip)]
    pub shift_passes: Vec<bool>,
    /// The factors of γ at the sample with the largest γ/(1 − ρ): S_Y, L_Ψ, A_δ + B_δ,
    /// L_Γ, 1/√λ_min(M_0), and 1 − ρ.
    pub static_factors: [f64; 6],
    /// S_Y L_Ψ (A_δ + B_δ) L_Γ: the tight bound of the one-step gain from a state-form
    /// noise on the newest observation (ℓ2) to d_{M_1}(x⁺) (the network path).
    pub noise_bound: Spread,
    /// The static-map γ with the sound column's constants (∞-norm chain).
    pub sound_static_gamma: Spread,
    /// 1 − ρ − γ with the sound constants.
    pub sound_static_s: Spread,
    /// log₁₀(γ/(1 − ρ)) with the sound constants, worst sample.
    pub sound_static_orders_remaining: f64,
    /// The sound column's worst ρ.
    pub sound_rho_max: f64,
    /// Row by row against the sound column.
    pub rows: Vec<TightRow>,
}

/// The local certificate of the flown loop.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LocalReport {
    /// Samples evaluated.
    pub samples: usize,
    /// ρ_loc.
    pub rho: Spread,
    /// γ_loc.
    pub gamma: Spread,
    /// s_loc = 1 − ρ_loc − γ_loc.
    pub s: Spread,
    /// Samples with s_loc > 0.
    pub certified: usize,
    /// log₁₀(γ_loc / (1 − ρ_loc)) at the worst sample (≤ 0: certified there; +∞, written
    /// as `null` in JSON, where ρ_loc ≥ 1).
    pub orders_remaining: f64,
    /// g_noise (noise on x̃, ℓ2 → d_{M_1}(x⁺), one step).
    pub noise_gain: Spread,
    /// ‖M_1^½ B ∂u/∂h‖₂.
    pub history_gain: Spread,
    /// Spectral radius of A + B J_x (each sample's best constant metric).
    pub spectral_radius: Spread,
    /// Spectral radius of the whole step (state and history).
    pub loop_spectral_radius: Spread,
    /// Samples whose whole-step spectral radius is below 1.
    pub loop_stable: usize,
    /// Among the samples with ρ(A + B J_x) ≥ 1: how many have their dominant mode in the
    /// p, v, θ, ω block.
    pub unstable_modes: [usize; 4],
    /// Where the samples lie, whole step stable and not (distance, tilt, speed, rate).
    pub stable_at: AtRange,
    /// The same for the samples whose whole step is not Schur stable.
    pub unstable_at: AtRange,
    /// Every sample's (where, whole-step spectral radius), for plots and scripts.
    pub per_sample: Vec<(super::local::SampleAt, f64)>,
}

/// The ranges of [`super::local::SampleAt`] over a set of samples (empty: NaN-free
/// infinities, with `count` 0).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AtRange {
    /// Samples in the set.
    pub count: usize,
    /// |p − p_d| \[m\].
    pub distance_m: Spread,
    /// Tilt \[rad\].
    pub tilt_rad: Spread,
    /// |v| [m/s].
    pub speed_m_s: Spread,
    /// |ω| [rad/s].
    pub rate_rad_s: Spread,
}

impl AtRange {
    fn of<'a>(at: impl Iterator<Item = &'a super::local::SampleAt> + Clone) -> Self {
        AtRange {
            count: at.clone().count(),
            distance_m: Spread::of(at.clone().map(|a| a.distance_m)),
            tilt_rad: Spread::of(at.clone().map(|a| a.tilt_rad)),
            speed_m_s: Spread::of(at.clone().map(|a| a.speed_m_s)),
            rate_rad_s: Spread::of(at.map(|a| a.rate_rad_s)),
        }
    }
}

fn worst(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NEG_INFINITY, f64::max)
}

fn orders(sound: f64, tight: f64) -> Option<f64> {
    (sound > 0.0 && tight > 0.0 && sound.is_finite() && tight.is_finite()).then(|| (sound / tight).log10())
}

/// log₁₀(γ / (1 − ρ)) (+∞ when ρ ≥ 1).
fn remaining(gamma: f64, rho: f64) -> f64 {
    if rho >= 1.0 { f64::INFINITY } else { (gamma / (1.0 - rho)).log10() }
}

/// The sound constants as the static form needs them.
pub struct SoundInputs<'a> {
    /// The block's constants (paper, sound).
    pub block: Option<&'a BlockReport>,
    /// The sound network scalars.
    pub net: &'a NetScalars,
    /// The sound margin report.
    pub margin: &'a MarginReport,
    /// The sound MPC constants per sample.
    pub mpc: &'a [MpcBounds],
    /// Sampled states that could not be evaluated (they count against the margin).
    pub skipped: usize,
}

/// The static-map γ with the sound constants for one sample (∞-norm chain; the sound
/// column's own conversion).
pub fn sound_static_gamma(net: &NetScalars, m: &MpcBounds) -> f64 {
    let (a, b) = if net.memoryless { (0.0, 1.0) } else { (net.a_delta, net.b_delta) };
    m.s_y * net.l_psi * (a + b) * net.l_gamma / m.m_min.sqrt()
}

/// Builds the tight column from the per-sample constants.
pub fn tight_report(net: &NetworkTight, mpc: &[MpcTight], sound: &SoundInputs) -> TightReport {
    let (a, b) = net.a_b();
    let scalars = NetScalars { a_delta: a, b_delta: b, l_gamma: net.l_gamma, l_psi: net.l_psi, memoryless: net.block.is_none() };
    let margins: Vec<_> = mpc.iter().map(|m| paper_form_margin(net, m)).collect();
    let rho_worst = worst(&mpc.iter().map(|m| m.rho).collect::<Vec<_>>());
    let margin = margin_summary(&scalars, &margins, rho_worst, sound.skipped);
    let statics: Vec<(f64, f64)> = mpc.iter().map(|m| static_margin(net, m)).collect();
    let static_orders_remaining = mpc.iter().zip(&statics).map(|(m, (g, _))| remaining(*g, m.rho)).fold(f64::NEG_INFINITY, f64::max);
    let sp = |f: &dyn Fn(&MpcTight) -> f64| Spread::of(mpc.iter().map(f));
    let rows = rows(net, mpc, &margin, &statics, sound);
    let sg: Vec<f64> = sound.mpc.iter().map(|m| sound_static_gamma(sound.net, m)).collect();
    TightReport {
        network: net.clone(),
        rho: sp(&|m| m.rho),
        s_y: sp(&|m| m.s_y),
        s_y_inf_lower: sp(&|m| m.s_y_inf_lower),
        s_y_inf_upper: sp(&|m| m.s_y_inf_upper),
        margin,
        static_gamma: Spread::of(statics.iter().map(|s| s.0)),
        static_s: Spread::of(statics.iter().map(|s| s.1)),
        static_certified: statics.iter().filter(|s| s.1 > 0.0).count(),
        static_passes: statics.iter().map(|s| s.1 > 0.0).collect(),
        static_orders_remaining,
        shift: Spread::of(std::iter::empty()),
        shift_horizon: Spread::of(std::iter::empty()),
        shift_measured: 0,
        shift_ended: 0,
        shift_unevaluated: 0,
        shift_s: Spread::of(std::iter::empty()),
        shift_certified: 0,
        shift_passes: Vec::new(),
        static_factors: {
            let (a, b) = net.a_b();
            let worst = mpc.iter().zip(&statics).max_by(|x, y| remaining(x.1.0, x.0.rho).total_cmp(&remaining(y.1.0, y.0.rho))).map(|(m, _)| *m);
            worst.map_or([f64::NAN; 6], |m| [m.s_y, net.l_psi, a + b, net.l_gamma, 1.0 / m.m_min.sqrt(), 1.0 - m.rho])
        },
        noise_bound: Spread::of(mpc.iter().zip(&statics).map(|(m, s)| s.0 * m.m_min.sqrt())),
        sound_static_gamma: Spread::of(sg.iter().copied()),
        sound_static_s: Spread::of(sound.mpc.iter().zip(&sg).map(|(m, g)| 1.0 - m.rho - g)),
        sound_static_orders_remaining: sound.mpc.iter().zip(&sg).map(|(m, g)| remaining(*g, m.rho)).fold(f64::NEG_INFINITY, f64::max),
        sound_rho_max: worst(&sound.mpc.iter().map(|m| m.rho).collect::<Vec<_>>()),
        rows,
    }
}

fn rows(net: &NetworkTight, mpc: &[MpcTight], margin: &MarginReport, statics: &[(f64, f64)], sound: &SoundInputs) -> Vec<TightRow> {
    let mut rows = Vec::new();
    let mut push = |name: &str, paper: Option<f64>, sound: Option<f64>, tight: f64, small_is_good: bool, note: &str| {
        let gained = sound.and_then(|s| if small_is_good { orders(s, tight) } else { orders(tight, s) });
        rows.push(TightRow { name: name.to_string(), paper, sound, tight, orders_gained: gained, note: note.to_string() });
    };
    let w = |f: &dyn Fn(&MpcTight) -> f64| worst(&mpc.iter().map(f).collect::<Vec<_>>());
    let ws = |f: &dyn Fn(&MpcBounds) -> f64| worst(&sound.mpc.iter().map(f).collect::<Vec<_>>());
    let slack_sound = 1.0 - ws(&|m| m.rho);
    push("1 − ρ_mpc (worst sample)", Some(slack_sound), Some(slack_sound), 1.0 - w(&|m| m.rho), false, "exact generalised eigenvalue");
    push("S_Y, Y = (Q, P) in ℓ∞ → d_M", Some(ws(&|m| m.s_y)), Some(ws(&|m| m.s_y)), w(&|m| m.s_y_inf_upper), true, "exact derivative, upper bracket, M_1");
    push(
        "S_Y L_Ψ (token → d_M)",
        None,
        Some(ws(&|m| m.s_y) * sound.net.l_psi),
        w(&|m| m.s_y) * net.l_psi,
        true,
        "ℓ2 token, slopes counted once",
    );
    if let (Some(b), Some(t)) = (sound.block, &net.block) {
        push("L_g LayerNorm", Some(b.ln[0]), Some(b.ln[1]), t.ln, true, "ℓ2 row");
        push("α₂ + FFN", Some(b.ffn), Some(b.ffn), t.ffn, true, "spectral");
        push("L_MHA,z", Some(b.mha_z[0]), Some(b.mha_z[1]), t.mha_z, true, "|·|_{2,∞}, token radius R = s√D");
        push("L_MHA,p", Some(b.mha_p[0]), Some(b.mha_p[1]), t.mha_p, true, "|·|_{2,∞}, token radius R = s√D");
        push("A_δ", Some(b.a_delta[0]), Some(b.a_delta[1]), t.a_delta, true, "|·|_{2,∞}");
        push("B_δ", Some(b.b_delta[0]), Some(b.b_delta[1]), t.b_delta, true, "|·|_{2,∞}");
    }
    push("L_Γ features", Some(sound.net.l_gamma), Some(sound.net.l_gamma), net.l_gamma, true, "ℓ2 state → ℓ2 token, × observation gain √(1 + sec² θ̄) over X̃");
    push("L_Ψ actor head", Some(sound.net.l_psi), Some(sound.net.l_psi), net.l_psi, true, "to raw outputs (slopes in S_Y)");
    push("γ_z (worst)", None, Some(sound.margin.gamma_z.max), margin.gamma_z.max, true, "");
    push("γ_x (worst)", None, Some(sound.margin.gamma_x.max), margin.gamma_x.max, true, "");
    push("s, Theorem 2's form (worst)", None, Some(sound.margin.s.min), margin.s.min, true, "signed");
    push("λ(M_sg) (worst)", None, Some(sound.margin.spectral.max), margin.spectral.max, true, "");
    let sg: Vec<f64> = sound.mpc.iter().map(|m| sound_static_gamma(sound.net, m)).collect();
    push("γ, static-map small gain (worst)", None, Some(worst(&sg)), worst(&statics.iter().map(|s| s.0).collect::<Vec<_>>()), true, "");
    let s_sound = sound.mpc.iter().zip(&sg).map(|(m, g)| 1.0 - m.rho - g).fold(f64::INFINITY, f64::min);
    push("s_static = 1 − ρ − γ (worst)", None, Some(s_sound), statics.iter().map(|s| s.1).fold(f64::INFINITY, f64::min), true, "signed");
    for r in rows.iter_mut().filter(|r| r.note == "signed") {
        r.orders_gained = None;
    }
    rows
}

/// The local certificate from its samples.
pub fn local_report(samples: &[LocalSample]) -> LocalReport {
    let sp = |f: &dyn Fn(&LocalSample) -> f64| Spread::of(samples.iter().map(f));
    LocalReport {
        samples: samples.len(),
        rho: sp(&|s| s.rho),
        gamma: sp(&|s| s.gamma),
        s: sp(&|s| s.s),
        certified: samples.iter().filter(|s| s.s > 0.0).count(),
        orders_remaining: samples.iter().map(|s| remaining(s.gamma, s.rho)).fold(f64::NEG_INFINITY, f64::max),
        noise_gain: sp(&|s| s.noise_gain),
        history_gain: sp(&|s| s.history_gain),
        spectral_radius: sp(&|s| s.spectral_radius),
        loop_spectral_radius: sp(&|s| s.loop_spectral_radius),
        loop_stable: samples.iter().filter(|s| s.loop_spectral_radius < 1.0).count(),
        unstable_modes: std::array::from_fn(|k| samples.iter().filter(|s| s.spectral_radius >= 1.0 && s.dominant_block == k).count()),
        stable_at: AtRange::of(samples.iter().filter(|s| s.loop_spectral_radius < 1.0).map(|s| &s.at)),
        unstable_at: AtRange::of(samples.iter().filter(|s| s.loop_spectral_radius >= 1.0).map(|s| &s.at)),
        per_sample: samples.iter().map(|s| (s.at, s.loop_spectral_radius)).collect(),
    }
}
