//! The tight column and the flown loop in `stac certify`'s report: aggregation over the
//! samples, the row-by-row comparison with the sound column (orders of magnitude gained)
//! and the side-by-side table bound / local / observed. The constants are derived in
//! [`super::tight`] and [`super::local`].

use std::fmt::Write;

use serde::Serialize;

use super::NetScalars;
use super::report::{BlockReport, LoopSpread, MarginReport, Spread, margin_summary};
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
    /// |p − p_d| [m].
    pub distance_m: Spread,
    /// Tilt [rad].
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

fn e(x: f64) -> String {
    format!("{x:.4e}")
}

fn o(x: Option<f64>) -> String {
    x.map_or_else(|| "—".to_string(), |v| format!("{v:+.1}"))
}

/// The tight column as text (appended to the certificate's report).
pub fn format_tight(t: &TightReport, l: &LocalReport, spread: &LoopSpread, verdicts: &[super::certify::Verdict]) -> String {
    let said = |prefix: &str| verdicts.iter().find(|v| v.name.starts_with(prefix)).map_or_else(|| "—".to_string(), |v| v.statement.clone());
    let mut s = String::new();
    let _ = writeln!(s, "\ntight column (src/stability/tight.rs; ℓ2 inside the network, exact MPC derivative)");
    let _ = writeln!(s, "  {:<36} {:>11}  {:>11}  {:>11}  {:>7}  norm of the tight value", "constant (worst case)", "paper", "sound", "tight", "orders");
    for r in &t.rows {
        let opt = |v: Option<f64>| v.map_or_else(|| "—".to_string(), e);
        let _ = writeln!(s, "  {:<36} {:>11}  {:>11}  {:>11}  {:>7}  {}", r.name, opt(r.paper), opt(r.sound), e(r.tight), o(r.orders_gained), r.note);
    }
    let _ = writeln!(
        s,
        "  S_Y in ℓ∞ → d_M, bracket of the exact derivative: [{}, {}] (worst); S_Y,2 (raw ℓ2 → d_M): {}",
        e(t.s_y_inf_lower.max),
        e(t.s_y_inf_upper.max),
        e(t.s_y.max)
    );
    if t.network.block.is_some() {
        let _ = writeln!(s, "  Theorem 2's form, tight constants: {}", said("Theorem 2's form, tight"));
    }
    if let Some(b) = &t.margin.blocking {
        let _ = writeln!(s, "    blocked by: {b}");
    }
    let _ = writeln!(
        s,
        "  static-map small gain 1 − ρ − γ > 0 (no A_δ < 1 needed): {}; {}",
        said("static-map small gain"),
        if t.static_orders_remaining > 0.0 {
            format!("γ must shrink by 10^{:.1}", t.static_orders_remaining)
        } else {
            format!("γ could grow by 10^{:.1} (worst sample)", -t.static_orders_remaining)
        }
    );
    let f = t.static_factors;
    let _ = writeln!(
        s,
        "    γ = S_Y {} × L_Ψ {} × (A_δ + B_δ) {} × L_Γ {} × 1/√λ_min(M_0) {} against 1 − ρ = {} (worst sample)",
        e(f[0]),
        e(f[1]),
        e(f[2]),
        e(f[3]),
        e(f[4]),
        e(f[5])
    );
    if t.static_certified > 0 {
        let _ = writeln!(
            s,
            "    (on the sampled states, for Lemma 3's model of the MPC: the DRE gain's closed loop; the flown controller's own linearisation is below)"
        );
    }
    if t.shift_measured > 0 {
        let _ = writeln!(
            s,
            "  metric shift c = √λ_max(M_1,k⁻¹ M_0,k+1) (Lemma 2 as a factor, the next step flown): worst {}, mean {}, min {} over {} samples ({} ended their episode)",
            e(t.shift.max),
            e(t.shift.mean),
            e(t.shift.min),
            t.shift_measured,
            t.shift_ended
        );
        let _ = writeln!(s, "    of which the DRE's horizon alone (√λ_max(M_1,k⁻¹ M_0,k), the same state): worst {}, mean {}, min {}", e(t.shift_horizon.max), e(t.shift_horizon.mean), e(t.shift_horizon.min));
        let _ = writeln!(s, "    1 − c (ρ + γ): worst {}, best {}", e(t.shift_s.min), e(t.shift_s.max));
    }
    let _ = writeln!(s, "  static-map small gain with the metric shift: {}", said("static-map small gain with the metric shift"));
    let (sound_rem, rho_sound) = (t.sound_static_orders_remaining, t.sound_rho_max);
    let _ = writeln!(s, "\nbound, local and observed (the flown loop, src/stability/local.rs; {} samples)", l.samples);
    let row = |s: &mut String, label: &str, cells: [String; 4]| {
        let _ = writeln!(s, "  {label:<40} {:>11}  {:>11}  {:>11}  {:>11}", cells[0], cells[1], cells[2], cells[3]);
    };
    let dash = || "—".to_string();
    row(&mut s, "quantity (worst sample)", ["sound", "tight", "local", "local mean"].map(String::from));
    row(&mut s, "1 − ρ (contraction slack)", [e(1.0 - rho_sound), e(1.0 - t.rho.max), e(1.0 - l.rho.max), e(1.0 - l.rho.mean)]);
    row(&mut s, "γ (network → next state, static form)", [e(t.sound_static_gamma.max), e(t.static_gamma.max), e(l.gamma.max), e(l.gamma.mean)]);
    row(&mut s, "s = 1 − ρ − γ", [e(t.sound_static_s.min), e(t.static_s.min), e(l.s.min), e(l.s.mean)]);
    row(
        &mut s,
        "orders remaining log₁₀(γ/(1 − ρ))",
        [format!("{sound_rem:.1}"), format!("{:.1}", t.static_orders_remaining), format!("{:.1}", l.orders_remaining), String::new()],
    );
    row(&mut s, "noise on x̃ → d_M(x⁺), one step", [dash(), e(t.noise_bound.max), e(l.noise_gain.max), e(l.noise_gain.mean)]);
    row(&mut s, "ρ(A + B J_x), best metric per sample", [dash(), dash(), e(l.spectral_radius.max), e(l.spectral_radius.mean)]);
    row(&mut s, "ρ(whole step: state and history)", [dash(), dash(), e(l.loop_spectral_radius.max), e(l.loop_spectral_radius.mean)]);
    let _ = writeln!(s, "  whole step stable (ρ < 1): {}", said("flown whole step"));
    let m = l.unstable_modes;
    let _ = writeln!(s, "  dominant mode of A + B J_x where ρ ≥ 1, by chart block: p {}, v {}, θ {}, ω {}", m[0], m[1], m[2], m[3]);
    for (label, r) in [("stable", &l.stable_at), ("not stable", &l.unstable_at)] {
        if r.count > 0 {
            let _ = writeln!(
                s,
                "  where the whole step is {label} ({} samples), min–max: distance {:.3}–{:.3} m, tilt {:.1}–{:.1}°, speed {:.2}–{:.2} m/s, rate {:.2}–{:.2} rad/s",
                r.count, r.distance_m.min, r.distance_m.max, r.tilt_rad.min.to_degrees(), r.tilt_rad.max.to_degrees(), r.speed_m_s.min, r.speed_m_s.max, r.rate_rad_s.min, r.rate_rad_s.max
            );
        }
    }
    let _ = writeln!(s, "  local certificate s_loc > 0: {}", said("local certificate"));
    let _ = writeln!(
        s,
        "  observed (measured): {} episode pairs from one start, different noise: max_t |p¹ − p²|∞ mean {:.4} m, max {:.4} m; final mean {:.4} m",
        spread.episodes, spread.max_spread_m.mean, spread.max_spread_m.max, spread.final_spread_m.mean
    );
    s
}

/// The multi-step section of `stac certify`'s report.
pub fn format_multistep(m: &super::local::MultiStep) -> String {
    let mut s = String::new();
    if m.trajectories == 0 {
        return s;
    }
    let _ = writeln!(
        s,
        "\nmany steps: the variational equation along {} flown trajectories from step {} (src/stability/local.rs), g_N = ‖∂x_{{{}+N}}/∂x_{}‖₂ under the same noise",
        m.trajectories, m.from_step, m.from_step, m.from_step
    );
    let _ = writeln!(s, "  {:>6} {:>9} {:>12} {:>12} {:>14} {:>12}", "N", "flew N", "g_N worst", "g_N mean", "rate g^(1/N)", "g_N < 1");
    for (i, n) in m.horizons.iter().enumerate() {
        let rate = m.gain_max[i].powf(1.0 / *n as f64);
        let _ = writeln!(s, "  {:>6} {:>9} {:>12} {:>12} {:>14} {:>12}", n, m.reached[i], e(m.gain_max[i]), e(m.gain_mean[i]), format!("{rate:.5}"), format!("{} of {}", m.contracting[i], m.reached[i]));
    }
    let shares = |b: &[f64; 4]| format!("p {:.2}, v {:.2}, θ {:.2}, ω {:.2}", b[0], b[1], b[2], b[3]);
    if m.worst_from.iter().sum::<f64>() > 0.0 {
        let _ = writeln!(s, "  most amplified start difference (worst trajectory, last step): {} → grows into {}", shares(&m.worst_from), shares(&m.worst_into));
    }
    s
}
