//! MPC configuration (`[mpc]` in a preset) and the parameterisation of network outputs
//! into cost weights (docs/design.md, "Cost parameterisation"):
//! ```text
//! Q_i = diag(q_floor + q_scale ⊙ softplus(raw_Q,i))
//! P_i = p_scale ⊙ tanh(raw_P,i)                    (p_form = "scaled")
//! P_i = −2 Q_i ⊙ δ_i,  δ_i = δ_max ⊙ tanh(raw_P,i)   (p_form = "target-offset")
//! ```
//! The stage cost ωᵀ diag(Q) ω + Pᵀω is smallest at ω* = −½ Q⁻¹ P: with the target-offset
//! form exactly ω* = δ, so the network moves each stage's target (position, velocity,
//! attitude, rates, and the input reference) by at most δ_max, in physical units, whatever
//! Q it chooses; with the scaled form the shift is p_scale/(2Q), a few millimetres at the
//! default weights.
//! A preset gives the weights at raw = 0 (`q_stage` for i < T, `q_terminal` for i = T)
//! and the floor as a fraction φ of them: q_floor = φ q₀, q_scale = (1 − φ) q₀ / ln 2, so
//! `fixed-mpc` (raw = 0) runs with exactly Q = q₀, P = 0. The floor gives the strong
//! convexity μ₂ of the paper's Assumption 3.

use serde::{Deserialize, Serialize};

use super::quadrotor::problem::{SoftConstraints, SphereConstraint, VecW};
use crate::quadrotor::QuadrotorParams;
use super::solver::{LqSolver, SqpOptions};
use crate::error::{ConfigError, field_check};

/// Weights of one stage kind as [p(3), v(3), θ(3), ω(3), f, τx, τy, τz].
pub type Weights = [f64; 16];

/// Default weights at raw = 0 for the running stages (and [`TERMINAL_Q`] for the last).
///
/// Chosen with the DARE terminal cost ([`TerminalCost::Dare`]) for noise-free settling on
/// `reach` and no collision on `obstacle` under the paper's noise; the sweeps and their
/// criteria are in docs/design.md ("Default weights").
///
/// With one Gauss-Newton iteration linearised at the hover input, the softplus input box
/// acts mostly through its curvature there: γβσ(1 − σ) ≈ 45 per N m² per torque bound,
/// 90 for both. With a weak box (γ = 20) stiffer weights ask for torques far beyond
/// ±3 N m and flip the vehicle from the 2 m start of the obstacle evaluation.
const STAGE_Q: Weights = [300.0, 300.0, 180.0, 32.0, 32.0, 6.0, 4.0, 4.0, 1.0, 0.1, 0.1, 0.1, 0.01, 0.5, 0.5, 0.3];
/// ... and for the terminal stage.
const TERMINAL_Q: Weights =
    [2600.0, 2600.0, 2600.0, 150.0, 150.0, 150.0, 80.0, 80.0, 10.0, 2.0, 2.0, 2.0, 0.01, 0.5, 0.5, 0.3];
/// Floor as a fraction of the default weight.
const FLOOR_FRACTION: f64 = 0.1;

/// How the network's P outputs enter the cost (see the module doc).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PForm {
    /// P = p_scale ⊙ tanh(raw_P).
    #[default]
    Scaled,
    /// P = −2 Q ⊙ δ, δ = target_offset_max ⊙ tanh(raw_P): bounded target offsets.
    TargetOffset,
}

/// `[mpc] cost_map`: how the network's raw outputs become the stage weights.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CostMap {
    /// Q = q_floor + q_scale ⊙ softplus(raw_Q) around the preset's weights, P as `p_form`.
    #[default]
    Ours,
    /// The authors' maps (SeaingAnt/stac-mpc at 1ae96b8,
    /// `transformer_mpc/algorithms/diffmpc_transformer_stab.py` lines 72–81, the cost of
    /// lines 103–107): Q_a = 100 σ(raw) + 0.25 on the 12 state entries, R_a = 100 σ(raw) +
    /// 0.01 on the 4 inputs, P_a = 50 tanh(raw), in the stage cost
    /// ½ (Q_a e² + R_a u²) + P_aᵀ [e; u] with u the *absolute* input. In this MPC's
    /// decision ω = [e; u − u_h] and cost ωᵀ diag(Q) ω + Pᵀω that is exactly
    /// Q = ½ [Q_a; R_a], P = P_a + [0; R_a u_h] (up to a constant): the hover input u_h
    /// enters P. `q_stage`, `q_terminal`, `q_floor_fraction`, `p_form`, `p_scale` and
    /// `target_offset_max` are not used.
    Authors,
}

/// The authors' map's constants (see [`CostMap::Authors`]).
pub mod authors {
    /// Q_a = Q_SCALE σ(raw) + floor.
    pub const Q_SCALE: f64 = 100.0;
    /// The floor of the 12 state entries.
    pub const STATE_FLOOR: f64 = 0.25;
    /// The floor of the 4 input entries.
    pub const INPUT_FLOOR: f64 = 0.01;
    /// P_a = P_SCALE tanh(raw).
    pub const P_SCALE: f64 = 50.0;

    /// (Q, P) of one entry k of the 16 from its two raw outputs and the hover input's
    /// entry `u_h` (0 for the state entries).
    pub fn entry(k: usize, raw_q: f64, raw_p: f64, u_h: f64) -> (f64, f64) {
        let floor = if k < 12 { STATE_FLOOR } else { INPUT_FLOOR };
        let qa = Q_SCALE / (1.0 + (-raw_q).exp()) + floor;
        (0.5 * qa, P_SCALE * raw_p.tanh() + qa * u_h)
    }
}

/// Default δ_max of the target-offset form: 1 m of position (the scale of the arena),
/// 0.5 m/s, 0.3 rad, 1 rad/s, 2 N of thrust and 0.3 / 0.3 / 0.1 N m of torque.
const TARGET_OFFSET_MAX: Weights = [1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.3, 0.3, 0.3, 1.0, 1.0, 1.0, 2.0, 0.3, 0.3, 0.1];

/// The terminal stage's cost.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TerminalCost {
    /// ω_Tᵀ diag(Q_T) ω_T + P_Tᵀ ω_T + e_Tᵀ M e_T, with M the DARE solution at hover for
    /// the running weights `q_stage` (src/mpc/quadrotor/problem.rs, `terminal_metric`): the
    /// cost-to-go of the infinite-horizon LQR, so the horizon's end stands in for the rest
    /// of the flight. M is a constant; the network's Q_T and P_T act on top of it.
    #[default]
    Dare,
    /// ω_Tᵀ diag(Q_T) ω_T + P_Tᵀ ω_T alone, the paper's form (and that of the checkpoints
    /// trained before `dare` became the default).
    Diagonal,
}

/// Initial guess of the SQP iterate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InitialGuess {
    /// Rollout of the hover input from x̃.
    Hover,
    /// Rollout of the previous solution's inputs shifted by one step.
    Shifted,
}

/// The MPC and its cost parameterisation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MpcConfig {
    /// Horizon T (stages 0..=T).
    pub horizon: usize,
    /// SQP iterations per solve (paper: 1).
    pub iterations: usize,
    /// Line-search halvings per SQP iteration.
    pub line_search_steps: usize,
    /// LQ solver: `riccati` (exact) or `pcg` (paper: 20 iterations).
    pub solver: LqSolver,
    /// PCG iterations per LQ solve.
    pub pcg_max_iters: usize,
    /// PCG relative-residual tolerance.
    pub pcg_tol: f64,
    /// Initial guess: `hover` (hover-input rollout from x̃, deterministic; the default so
    /// that PPO recomputes the rollout's action exactly) or `shifted` (the previous
    /// solve's inputs shifted by one step, per environment).
    pub initial_guess: InitialGuess,
    /// Softplus weight γ of the input box.
    pub soft_weight: f64,
    /// Softplus weight γ_o of the obstacle spheres. Left out of a preset it is 1000, the
    /// weight every preset and checkpoint before it had (then shared with the input box).
    pub obstacle_weight: f64,
    /// Softplus sharpness β for the input box [1/N, 1/(N m)].
    pub input_sharpness: f64,
    /// Softplus sharpness β for the obstacle constraint [1/m].
    pub obstacle_sharpness: f64,
    /// Safety margin added to obstacle radii \[m\].
    pub safety_margin_m: f64,
    /// diag(Q_i) at raw = 0 for the stages i < T, as [p(3), v(3), θ(3), ω(3), f, τ(3)].
    pub q_stage: Weights,
    /// diag(Q_T) at raw = 0 for the terminal stage.
    pub q_terminal: Weights,
    /// Terminal cost: `dare` (the diagonal terms plus the LQR cost-to-go at hover) or
    /// `diagonal` (the diagonal terms alone).
    pub terminal_cost: TerminalCost,
    /// s > 0: the DARE terminal term is s·e_Tᵀ M e_T (`terminal_cost = "dare"` only).
    pub terminal_scale: f64,
    /// φ: q_floor = φ q₀ (0 < φ < 1).
    pub q_floor_fraction: f64,
    /// How Q and P are formed: `ours` (around `q_stage`/`q_terminal`, P as `p_form`) or
    /// `authors` (their sigmoid/tanh maps, [`CostMap::Authors`]).
    pub cost_map: CostMap,
    /// How P is formed: `scaled` (p_scale ⊙ tanh) or `target-offset` (−2 Q ⊙ δ).
    pub p_form: PForm,
    /// p_scale (all stages; `scaled` form).
    pub p_scale: Weights,
    /// δ_max, the largest target offset per component (all stages; `target-offset`
    /// form): [p m(3), v m/s(3), θ rad(3), ω rad/s(3), f N, τ N m(3)].
    pub target_offset_max: Weights,
    /// Initial μ of the Q_uu regularisation.
    pub reg_mu0: f64,
    /// Largest μ tried before the solve falls back to hover.
    pub reg_mu_max: f64,
    /// Convergence tolerance of the gradient path: a solve of two or more iterations whose
    /// KKT residual ‖∇_u J‖∞ at the last nominal is at most this fraction of the residual at
    /// the initial guess gets the fixed-point IFT; any other is differentiated through its
    /// iterations (exact for the iterations that ran). Dimensionless, ≥ 0 (0: the fixed-point
    /// IFT only for an exactly stationary iterate).
    pub fixed_point_tol: f64,
}

impl Default for MpcConfig {
    fn default() -> Self {
        Self {
            horizon: 10,
            iterations: 1,
            line_search_steps: 10,
            solver: LqSolver::Riccati,
            pcg_max_iters: 20,
            pcg_tol: 1e-10,
            initial_guess: InitialGuess::Hover,
            soft_weight: 1000.0,
            obstacle_weight: 1000.0,
            input_sharpness: 1.0,
            obstacle_sharpness: 30.0,
            safety_margin_m: 0.1,
            q_stage: STAGE_Q,
            q_terminal: TERMINAL_Q,
            terminal_cost: TerminalCost::Dare,
            terminal_scale: 1.0,
            q_floor_fraction: FLOOR_FRACTION,
            cost_map: CostMap::Ours,
            p_form: PForm::Scaled,
            p_scale: [1.0; 16],
            target_offset_max: TARGET_OFFSET_MAX,
            reg_mu0: 1e-8,
            reg_mu_max: 1e4,
            fixed_point_tol: super::solver::DEFAULT_FIXED_POINT_TOL,
        }
    }
}

fn softplus(x: f64) -> f64 {
    if x > 30.0 { x } else { x.exp().ln_1p() }
}

impl MpcConfig {
    /// Checks ranges; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        field_check("mpc.horizon", self.horizon >= 1, "must be at least 1")?;
        field_check("mpc.iterations", self.iterations >= 1, "must be at least 1")?;
        field_check("mpc.pcg_max_iters", self.pcg_max_iters >= 1, "must be at least 1")?;
        field_check("mpc.pcg_tol", self.pcg_tol >= 0.0, "must be ≥ 0")?;
        let pos = |w: &Weights| w.iter().all(|v| *v > 0.0 && v.is_finite());
        let nonneg = |w: &Weights| w.iter().all(|v| *v >= 0.0 && v.is_finite());
        field_check("mpc.q_stage", pos(&self.q_stage), "every entry must be > 0 (strong convexity)")?;
        field_check("mpc.q_terminal", pos(&self.q_terminal), "every entry must be > 0 (strong convexity)")?;
        field_check(
            "mpc.q_floor_fraction",
            self.q_floor_fraction > 0.0 && self.q_floor_fraction < 1.0,
            "must lie in (0, 1)",
        )?;
        field_check("mpc.p_scale", nonneg(&self.p_scale), "entries must be ≥ 0")?;
        field_check("mpc.target_offset_max", nonneg(&self.target_offset_max), "entries must be finite and ≥ 0")?;
        field_check("mpc.terminal_scale", self.terminal_scale > 0.0 && self.terminal_scale.is_finite(), "must be finite and > 0")?;
        field_check("mpc.soft_weight", self.soft_weight >= 0.0, "must be ≥ 0")?;
        field_check("mpc.obstacle_weight", self.obstacle_weight >= 0.0, "must be ≥ 0")?;
        field_check("mpc.input_sharpness", self.input_sharpness > 0.0, "must be > 0")?;
        field_check("mpc.obstacle_sharpness", self.obstacle_sharpness > 0.0, "must be > 0")?;
        field_check("mpc.reg_mu_max", self.reg_mu_max >= self.reg_mu0 && self.reg_mu0 > 0.0, "need 0 < reg_mu0 ≤ reg_mu_max")?;
        field_check("mpc.fixed_point_tol", self.fixed_point_tol >= 0.0 && self.fixed_point_tol.is_finite(), "must be finite and ≥ 0")
    }

    /// The DARE terminal metric of this configuration (None for `terminal_cost =
    /// "diagonal"`); an error says why the DARE has no solution.
    pub fn terminal_metric(&self, params: &QuadrotorParams) -> Result<Option<std::sync::Arc<super::quadrotor::dims::MatXX>>, ConfigError> {
        match self.terminal_cost {
            TerminalCost::Diagonal => Ok(None),
            TerminalCost::Dare => super::quadrotor::problem::terminal_metric(params, &self.q_stage, self.terminal_scale)
                .map(Some)
                .map_err(|reason| ConfigError::InvalidField { field: "mpc.terminal_cost".into(), reason }),
        }
    }

    /// The soft constraints of one problem: this configuration's weights with the
    /// vehicle's input box and the given obstacle spheres (and the terminal metric, which
    /// travels with them). Panics if the DARE has no solution, which
    /// [`crate::preset::Preset::validate`] rules out first.
    pub fn soft_constraints(&self, params: &QuadrotorParams, spheres: Vec<SphereConstraint>) -> SoftConstraints {
        let terminal = self.terminal_metric(params).unwrap_or_else(|e| panic!("{e}"));
        SoftConstraints {
            terminal,
            weight: self.soft_weight,
            obstacle_weight: self.obstacle_weight,
            sharpness: self.input_sharpness,
            obstacle_sharpness: self.obstacle_sharpness,
            u_min: params.input_min(),
            u_max: params.input_max(),
            spheres,
            margin_m: self.safety_margin_m,
        }
    }

    /// SQP options from this configuration.
    pub fn sqp_options(&self) -> SqpOptions {
        SqpOptions {
            iterations: self.iterations,
            solver: self.solver,
            pcg: super::pcg::PcgOptions { max_iters: self.pcg_max_iters, tol: self.pcg_tol },
            line_search_steps: self.line_search_steps,
            regularisation: super::lq::Regularisation { mu0: self.reg_mu0, mu_max: self.reg_mu_max },
            fixed_point_tol: self.fixed_point_tol,
        }
    }

    /// (q_floor, q_scale) of stage i.
    pub fn floor_and_scale(&self, terminal: bool) -> (Weights, Weights) {
        let q0 = if terminal { &self.q_terminal } else { &self.q_stage };
        let phi = self.q_floor_fraction;
        (q0.map(|v| phi * v), q0.map(|v| (1.0 - phi) * v / std::f64::consts::LN_2))
    }

    /// The raw output that scales a Q entry to `k` times its fixed weight under the default
    /// cost map: q_floor + q_scale softplus(raw) = k q0, i.e. softplus(raw) = (k − φ) ln 2 /
    /// (1 − φ) with φ = `q_floor_fraction` (the same for every entry and stage). None for
    /// k ≤ φ, which the map cannot reach, and under the authors' cost map (not of this form).
    pub fn raw_for_q_multiple(&self, k: f64) -> Option<f64> {
        if self.cost_map == CostMap::Authors {
            return None;
        }
        let phi = self.q_floor_fraction;
        let sp = (k - phi) * std::f64::consts::LN_2 / (1.0 - phi);
        (sp > 0.0).then(|| sp.exp_m1().ln())
    }

    /// Q_i and P_i from raw network outputs (`raw_q[i]`, `raw_p[i]`, i = 0..=T) on the host,
    /// for the vehicle whose hover input is `u_h` (used by [`CostMap::Authors`] only).
    pub fn parameterise(&self, raw_q: &[VecW], raw_p: &[VecW], u_h: &crate::quadrotor::Input) -> (Vec<VecW>, Vec<VecW>) {
        let t = self.horizon;
        if self.cost_map == CostMap::Authors {
            let anchor = |k: usize| if k < 12 { 0.0 } else { u_h[k - 12] };
            let pairs: Vec<Vec<(f64, f64)>> = (0..=t).map(|i| (0..16).map(|k| authors::entry(k, raw_q[i][k], raw_p[i][k], anchor(k))).collect()).collect();
            let q = pairs.iter().map(|e| VecW::from_fn(|k, _| e[k].0)).collect();
            let p = pairs.iter().map(|e| VecW::from_fn(|k, _| e[k].1)).collect();
            return (q, p);
        }
        let q: Vec<VecW> = (0..=t)
            .map(|i| {
                let (fl, sc) = self.floor_and_scale(i == t);
                VecW::from_fn(|k, _| fl[k] + sc[k] * softplus(raw_q[i][k]))
            })
            .collect();
        let p = (0..=t)
            .map(|i| match self.p_form {
                PForm::Scaled => VecW::from_fn(|k, _| self.p_scale[k] * raw_p[i][k].tanh()),
                PForm::TargetOffset => {
                    let q_i: &VecW = &q[i];
                    VecW::from_fn(|k, _| -2.0 * q_i[k] * self.target_offset_max[k] * raw_p[i][k].tanh())
                }
            })
            .collect();
        (q, p)
    }

    /// The fixed-weight MPC's Q and P (raw outputs = 0) for the vehicle hovering at `u_h`.
    pub fn fixed_weights(&self, u_h: &crate::quadrotor::Input) -> (Vec<VecW>, Vec<VecW>) {
        let zeros = vec![VecW::zeros(); self.horizon + 1];
        self.parameterise(&zeros, &zeros, u_h)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_raw_for_a_q_multiple_scales_every_entry_and_stage_by_it() {
        let cfg = MpcConfig::default();
        let u_h = crate::quadrotor::QuadrotorParams::default().hover_input();
        let zeros = vec![VecW::zeros(); cfg.horizon + 1];
        let (q0, _) = cfg.parameterise(&zeros, &zeros, &u_h);
        for k in [0.5, 1.0, 4.0, 10.0] {
            let raw = cfg.raw_for_q_multiple(k).unwrap();
            let (q, _) = cfg.parameterise(&vec![VecW::from_element(raw); cfg.horizon + 1], &zeros, &u_h);
            for (qi, q0i) in q.iter().zip(&q0) {
                for j in 0..16 {
                    assert!((qi[j] - k * q0i[j]).abs() <= 1e-9 * k * q0i[j], "k = {k}, entry {j}: {} against {}", qi[j], k * q0i[j]);
                }
            }
        }
        assert_eq!(cfg.raw_for_q_multiple(1.0).map(|r| r.abs() < 1e-12), Some(true), "raw 0 is the fixed weight");
        assert_eq!(cfg.raw_for_q_multiple(cfg.q_floor_fraction), None, "the floor is not reachable");
    }

    #[test]
    fn raw_zero_gives_the_preset_weights_and_the_floor_bounds_q() {
        let cfg = MpcConfig::default();
        let (q, p) = cfg.fixed_weights(&crate::quadrotor::QuadrotorParams::default().hover_input());
        for k in 0..16 {
            assert!((q[0][k] - cfg.q_stage[k]).abs() <= 1e-12 * cfg.q_stage[k]);
            assert!((q[cfg.horizon][k] - cfg.q_terminal[k]).abs() <= 1e-12 * cfg.q_terminal[k]);
        }
        assert!(p.iter().all(|v| v.iter().all(|x| *x == 0.0)));
        let very_negative = vec![VecW::repeat(-50.0); cfg.horizon + 1];
        let (q, _) = cfg.parameterise(&very_negative, &very_negative, &crate::quadrotor::QuadrotorParams::default().hover_input());
        for k in 0..16 {
            let floor = cfg.q_floor_fraction * cfg.q_stage[k];
            assert!(q[0][k] >= floor && q[0][k] < floor * (1.0 + 1e-6));
        }
    }
}
