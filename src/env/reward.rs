//! The paper's reward (supplementary Table "Reward Function Components and Gains"),
//! evaluated on the true (noise-free) state after the step and the applied input.

use nalgebra::Vector3;

use super::config::RewardConfig;
use crate::quadrotor::{Input, QuadrotorParams, State, wrap_angle, yaw_of};

/// Every score term of one reward evaluation (each in [0, 1], the bonus in {0, B}).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RewardTerms {
    /// S_pos = exp(−2 d), d = ‖p − p_target‖.
    pub s_pos: f64,
    /// R_yaw = 1 if e_yaw < 0.05 else exp(−2 e_yaw).
    pub r_yaw: f64,
    /// S_ω = exp(−‖ω‖).
    pub s_omega: f64,
    /// S_hover = exp(−1.5 ‖u_norm − u_hover,norm‖).
    pub s_hover: f64,
    /// S_smooth = exp(−1.5 ‖u_norm − u_last,norm‖).
    pub s_smooth: f64,
    /// G_near = exp(−8 d).
    pub g_near: f64,
    /// S_vel = exp(−2.5 ‖W_v v‖).
    pub s_vel: f64,
    /// B_close = 4 if d < 0.02 else 0.
    pub bonus: f64,
    /// The weighted total R_t.
    pub total: f64,
}

/// Reward of reaching `x` with applied input `u` after `u_last`, for a target at
/// `target_p` with yaw `target_yaw_rad`. u_norm = u / u_max component-wise, where u_max
/// is the upper corner of the input box.
pub fn reward(
    cfg: &RewardConfig,
    params: &QuadrotorParams,
    x: &State,
    u: &Input,
    u_last: &Input,
    target_p: &Vector3<f64>,
    target_yaw_rad: f64,
) -> RewardTerms {
    let d = (x.p - target_p).norm();
    let e_yaw = wrap_angle(yaw_of(&x.q) - target_yaw_rad).abs();
    let u_max = params.input_max();
    let norm = |a: &Input| a.component_div(&u_max);
    let s_pos = (-cfg.pos_gain * d).exp();
    let r_yaw = if e_yaw < cfg.yaw_threshold_rad { 1.0 } else { (-cfg.yaw_gain * e_yaw).exp() };
    let s_omega = (-cfg.omega_gain * x.w.norm()).exp();
    let s_hover = (-cfg.hover_gain * (norm(u) - norm(&params.hover_input())).norm()).exp();
    let s_smooth = (-cfg.smooth_gain * (norm(u) - norm(u_last)).norm()).exp();
    let g_near = (-cfg.near_gain * d).exp();
    let s_vel = (-cfg.vel_gain * x.v.component_mul(&Vector3::from(cfg.vel_weights)).norm()).exp();
    let bonus = if d < cfg.close_radius_m { cfg.close_bonus } else { 0.0 };
    let w = &cfg.weights;
    let total = w[0] * s_pos
        + w[1] * s_pos * r_yaw
        + w[2] * r_yaw * s_pos * s_omega
        + w[3] * s_pos * s_hover
        + w[4] * s_pos * s_smooth
        + w[5] * g_near * s_vel * s_omega
        + w[6] * g_near * s_smooth
        + bonus;
    RewardTerms { s_pos, r_yaw, s_omega, s_hover, s_smooth, g_near, s_vel, bonus, total }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quadrotor::yaw_quat;

    #[test]
    fn reward_at_target_at_rest_equals_table_sum() {
        let cfg = RewardConfig::default();
        let params = QuadrotorParams::default();
        let target = Vector3::new(0.0, 0.0, 0.5);
        let x = State::at_rest(target, 0.5);
        let u = params.hover_input();
        let r = reward(&cfg, &params, &x, &u, &u, &target, 0.5);
        let expected = 3.0 + 1.0 + 0.6 + 0.4 + 0.2 + 1.2 + 0.8 + 4.0;
        assert!((r.total - expected).abs() < 1e-12, "{} vs {expected}", r.total);
        assert!((r.total - 11.2).abs() < 1e-12);
    }

    #[test]
    fn each_term_matches_hand_computation_off_target() {
        let cfg = RewardConfig::default();
        let params = QuadrotorParams::default();
        let target = Vector3::new(0.0, 0.0, 0.5);
        // Off by (0.3, 0.4, 0) → d = 0.5 m; yaw 0.3 rad off; ω = (0, 0, 2) → |ω| = 2;
        // v = (0, 0, 1) → ‖W_v v‖ = 1.8.
        let x = State {
            p: Vector3::new(0.3, 0.4, 0.5),
            v: Vector3::new(0.0, 0.0, 1.0),
            q: yaw_quat(0.8),
            w: Vector3::new(0.0, 0.0, 2.0),
        };
        // u_norm − u_hover,norm = (2.5/25, 0, 0, 0) = (0.1, 0, 0, 0);
        // u_norm − u_last,norm = (0, 0.6/3, 0, 0) − ... : u = hover + (2.5, 0, 0, 0), u_last = u − (0, 0.6, 0, 0)
        let u = params.hover_input() + Input::new(2.5, 0.0, 0.0, 0.0);
        let u_last = u - Input::new(0.0, 0.6, 0.0, 0.0);
        let r = reward(&cfg, &params, &x, &u, &u_last, &target, 0.5);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(r.s_pos, (-1.0f64).exp()), "s_pos {}", r.s_pos);
        assert!(close(r.r_yaw, (-0.6f64).exp()), "r_yaw {}", r.r_yaw);
        assert!(close(r.s_omega, (-2.0f64).exp()));
        assert!(close(r.s_hover, (-0.15f64).exp()), "s_hover {}", r.s_hover);
        assert!(close(r.s_smooth, (-0.3f64).exp()), "s_smooth {}", r.s_smooth);
        assert!(close(r.g_near, (-4.0f64).exp()));
        assert!(close(r.s_vel, (-4.5f64).exp()));
        assert_eq!(r.bonus, 0.0);
        let e = f64::exp;
        let total = 3.0 * e(-1.0)
            + 1.0 * e(-1.0) * e(-0.6)
            + 0.6 * e(-0.6) * e(-1.0) * e(-2.0)
            + 0.4 * e(-1.0) * e(-0.15)
            + 0.2 * e(-1.0) * e(-0.3)
            + 1.2 * e(-4.0) * e(-4.5) * e(-2.0)
            + 0.8 * e(-4.0) * e(-0.3);
        assert!(close(r.total, total), "{} vs {total}", r.total);
    }

    #[test]
    fn yaw_score_saturates_inside_threshold_and_bonus_switches_at_2cm() {
        let cfg = RewardConfig::default();
        let params = QuadrotorParams::default();
        let target = Vector3::new(0.0, 0.0, 0.5);
        let u = params.hover_input();
        let x = State::at_rest(target + Vector3::new(0.019, 0.0, 0.0), 0.04);
        let r = reward(&cfg, &params, &x, &u, &u, &target, 0.0);
        assert_eq!(r.r_yaw, 1.0);
        assert_eq!(r.bonus, 4.0);
        let x = State::at_rest(target + Vector3::new(0.021, 0.0, 0.0), 0.06);
        let r = reward(&cfg, &params, &x, &u, &u, &target, 0.0);
        assert!(r.r_yaw < 1.0);
        assert_eq!(r.bonus, 0.0);
    }
}
