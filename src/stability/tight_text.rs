//! The tight column and the local and multi-step sections of `stac certify`'s text report,
//! from the reports ([`super::tight_report`], [`super::local`]) and the verdicts that state
//! their conclusions ([`super::verdict`]).

use std::fmt::Write;

use super::report::LoopSpread;
use super::tight_report::{LocalReport, TightReport};
use super::verdict::Verdict;

fn e(x: f64) -> String {
    format!("{x:.4e}")
}

fn o(x: Option<f64>) -> String {
    x.map_or_else(|| "—".to_string(), |v| format!("{v:+.1}"))
}

/// The tight column as text (appended to the certificate's report).
pub fn format_tight(t: &TightReport, l: &LocalReport, spread: &LoopSpread, verdicts: &[Verdict]) -> String {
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
