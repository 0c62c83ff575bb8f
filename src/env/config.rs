//! Scenario configuration (docs/design.md, "Scenarios, noise, reward, observation"):
//! arena, episode limits, reset distributions, noise, disturbance, obstacle and the
//! reward's gains. Every field is read from the `[scenario]` table of a preset
//! (`model/*.toml`); missing fields take the defaults documented here.

use std::f64::consts::PI;

use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, field_check};

/// Which task the environments pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ScenarioKind {
    /// Fly to a target position and yaw in free space.
    Reach,
    /// Fly to a target with a spherical obstacle on the way.
    Obstacle,
}

impl ScenarioKind {
    /// Lower-case name as used on the command line and in presets.
    pub fn name(self) -> &'static str {
        match self {
            ScenarioKind::Reach => "reach",
            ScenarioKind::Obstacle => "obstacle",
        }
    }
}

/// Which reset distribution the environments draw from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ResetMode {
    /// Training distribution (random starts and targets; `obstacle`: the sphere at their
    /// midpoint).
    Train,
    /// Evaluation distribution (the paper's fixed starts and targets; docs/design.md,
    /// "Scenarios, noise, reward, observation").
    Eval,
}

/// The spherical obstacle of the `obstacle` scenario.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ObstacleConfig {
    /// Sphere radius r \[m\]; a collision is ‖p − c‖ ≤ r.
    pub radius_m: f64,
    /// Training: the centre is the start–target midpoint plus this offset \[m\] (the
    /// authors' code uses the midpoint).
    pub train_offset_m: [f64; 3],
    /// Training: starts and targets are redrawn until they are at least this far apart
    /// \[m\], so the obstacle never swallows the start or the target.
    pub train_min_separation_m: f64,
    /// Evaluation: obstacle centre \[m\].
    pub eval_centre_m: [f64; 3],
}

impl Default for ObstacleConfig {
    fn default() -> Self {
        Self {
            radius_m: 0.2,
            train_offset_m: [0.0; 3],
            train_min_separation_m: 0.8,
            eval_centre_m: [0.0, 0.0, 0.5],
        }
    }
}

/// Gains of the paper's reward (supplementary Table "Reward Function Components and
/// Gains"):
/// R = w1 S_pos + w2 S_pos R_yaw + w3 R_yaw S_pos S_ω + w4 S_pos S_hover + w5 S_pos S_smooth
///   + w6 G_near S_vel S_ω + w7 G_near S_smooth + B_close.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RewardConfig {
    /// w1..w7 in the order of the formula above.
    pub weights: [f64; 7],
    /// k in S_pos = exp(−k ‖p − p_target‖) [1/m].
    pub pos_gain: f64,
    /// R_yaw = 1 when e_yaw < this \[rad\] ...
    pub yaw_threshold_rad: f64,
    /// ... else exp(−k e_yaw), this k [1/rad].
    pub yaw_gain: f64,
    /// k in S_ω = exp(−k ‖ω‖) [s/rad].
    pub omega_gain: f64,
    /// k in S_hover = exp(−k ‖u_norm − u_hover,norm‖), u_norm = u / u_max component-wise.
    pub hover_gain: f64,
    /// k in S_smooth = exp(−k ‖u_norm − u_last,norm‖).
    pub smooth_gain: f64,
    /// k in G_near = exp(−k ‖p − p_target‖) [1/m].
    pub near_gain: f64,
    /// k in S_vel = exp(−k ‖W_v v‖) [s/m].
    pub vel_gain: f64,
    /// diag(W_v).
    pub vel_weights: [f64; 3],
    /// B_close is paid when ‖p − p_target‖ < this \[m\].
    pub close_radius_m: f64,
    /// Value of B_close.
    pub close_bonus: f64,
}

impl Default for RewardConfig {
    fn default() -> Self {
        Self {
            weights: [3.0, 1.0, 0.6, 0.4, 0.2, 1.2, 0.8],
            pos_gain: 2.0,
            yaw_threshold_rad: 0.05,
            yaw_gain: 2.0,
            omega_gain: 1.0,
            hover_gain: 1.5,
            smooth_gain: 1.5,
            near_gain: 8.0,
            vel_gain: 2.5,
            vel_weights: [1.0, 1.0, 1.8],
            close_radius_m: 0.02,
            close_bonus: 4.0,
        }
    }
}

/// What the controllers (the MPC of every policy, fixed-mpc, PD) start from. The
/// network's history is the noisy one x̃ in both loops.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum MpcState {
    /// The plant state x: Fig. 1's wiring (the MPC's tap is before the noise junction);
    /// the network alone sees the noise.
    #[default]
    True,
    /// The observed state x̃ = x ⊞ n (a stress test: the noise reaches the MPC too).
    Observed,
}

impl MpcState {
    /// The name used on the command line and in presets.
    pub fn name(self) -> &'static str {
        match self {
            MpcState::True => "true",
            MpcState::Observed => "observed",
        }
    }

    /// A short description for table headers and plot titles.
    pub fn describe(self) -> &'static str {
        match self {
            MpcState::True => "MPC on the plant state",
            MpcState::Observed => "MPC on the noisy state",
        }
    }
}

/// A scenario: everything about the batched environments except the vehicle.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScenarioConfig {
    /// `reach` or `obstacle`.
    pub kind: ScenarioKind,
    /// Steps per episode before a time-out (a truncation, not a termination); 200 × 0.02 s = 4 s.
    pub episode_steps: usize,
    /// The controllers' state: `true` (the plant state, Fig. 1) or `observed` (x̃).
    pub mpc_state: MpcState,
    /// Observation history length L fed to the network (default T + 1 = 11).
    pub history_len: usize,
    /// Lower corner of the arena box \[m\] that starts and targets are drawn from.
    pub arena_min_m: [f64; 3],
    /// Upper corner of the arena box \[m\].
    pub arena_max_m: [f64; 3],
    /// Termination when |p_x| or |p_y| exceeds this \[m\].
    pub safety_xy_m: f64,
    /// Termination when p_z is below this \[m\].
    pub safety_z_min_m: f64,
    /// Termination when p_z is above this \[m\].
    pub safety_z_max_m: f64,
    /// Termination when the tilt (angle between body z and world z) exceeds this \[rad\].
    pub max_tilt_rad: f64,
    /// Observation noise bounds per tangent component [δp (m), δv (m/s), δθ (rad),
    /// δω (rad/s)]: n ~ U(−b, b), x̃ = x ⊞ n. Paper: 0.4 everywhere.
    pub noise: [f64; 12],
    /// Process disturbance bounds per tangent component, applied as a rate:
    /// x⁺ = Φ(x, u) ⊞ (Δt d), d ~ U(−b, b). Paper: 0.5 everywhere.
    pub disturbance: [f64; 12],
    /// Training: the target yaw is drawn from U(−this, this) \[rad\].
    pub train_yaw_range_rad: f64,
    /// Training: the fraction of resets drawn from the evaluation geometry (the
    /// evaluation start, target, yaw and obstacle; fresh noise) instead of the training
    /// distribution. 0 (default, the paper's and the authors' training) draws none, and
    /// then draws no random number for it either, so runs at 0 repeat bit for bit.
    /// An option for policies that, trained on random starts alone, fly the 2 m evaluation
    /// crossing worse the longer they train; not in the paper.
    pub train_eval_fraction: f64,
    /// Evaluation: target position \[m\].
    pub eval_target_m: [f64; 3],
    /// Evaluation: target yaw \[rad\].
    pub eval_yaw_rad: f64,
    /// Evaluation: fixed start position \[m\]; absent → uniform in the arena.
    pub eval_start_m: Option<[f64; 3]>,
    /// A final position error below this counts as a success \[m\] (eval metric only).
    pub success_radius_m: f64,
    /// The obstacle (required by `kind = "obstacle"`, ignored by `reach`).
    pub obstacle: ObstacleConfig,
    /// Reward gains.
    pub reward: RewardConfig,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        Self {
            kind: ScenarioKind::Reach,
            episode_steps: 200,
            mpc_state: MpcState::True,
            history_len: 11,
            arena_min_m: [-1.0, -1.0, 0.0],
            arena_max_m: [1.0, 1.0, 1.0],
            safety_xy_m: 3.0,
            safety_z_min_m: -1.0,
            safety_z_max_m: 4.0,
            max_tilt_rad: PI / 2.0,
            noise: [0.4; 12],
            disturbance: [0.5; 12],
            train_yaw_range_rad: PI,
            train_eval_fraction: 0.0,
            eval_target_m: [0.0, 0.0, 0.5],
            eval_yaw_rad: 0.5,
            eval_start_m: None,
            success_radius_m: 0.1,
            obstacle: ObstacleConfig::default(),
            reward: RewardConfig::default(),
        }
    }
}

impl ScenarioConfig {
    /// The defaults for `kind` (docs/design.md, "Scenarios, noise, reward, observation"):
    /// `reach` evaluates at target (0, 0, 0.5), yaw 0.5 rad from random starts; `obstacle`
    /// flies from (0, −1, 0.5) to (0, 1, 0.5), yaw 0, past an obstacle at (0, 0, 0.5).
    pub fn for_kind(kind: ScenarioKind) -> Self {
        match kind {
            ScenarioKind::Reach => Self::default(),
            ScenarioKind::Obstacle => Self {
                kind,
                eval_start_m: Some([0.0, -1.0, 0.5]),
                eval_target_m: [0.0, 1.0, 0.5],
                eval_yaw_rad: 0.0,
                ..Self::default()
            },
        }
    }

    /// Sets every noise bound to `bound` (the CLI's `--noise X`).
    pub fn set_noise(&mut self, bound: f64) {
        self.noise = [bound; 12];
    }

    /// Sets every disturbance bound to `bound` (the CLI's `--disturbance X`).
    pub fn set_disturbance(&mut self, bound: f64) {
        self.disturbance = [bound; 12];
    }

    /// The largest noise or disturbance bound accepted: beyond it the observations only
    /// say "anything" (and overflow the network's f32 inputs long before f64 does).
    pub const MAX_BOUND: f64 = 1e6;

    /// Checks ranges; the error names the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        field_check("scenario.episode_steps", self.episode_steps > 0, "must be at least 1")?;
        field_check("scenario.history_len", self.history_len > 0, "must be at least 1")?;
        field_check(
            "scenario.arena_max_m",
            (0..3).all(|i| self.arena_max_m[i] >= self.arena_min_m[i]),
            "each component must be ≥ arena_min_m",
        )?;
        field_check(
            "scenario.noise",
            self.noise.iter().all(|b| (0.0..=Self::MAX_BOUND).contains(b)),
            "bounds must lie in [0, 1e6]",
        )?;
        field_check(
            "scenario.disturbance",
            self.disturbance.iter().all(|b| (0.0..=Self::MAX_BOUND).contains(b)),
            "bounds must lie in [0, 1e6]",
        )?;
        field_check(
            "scenario.train_eval_fraction",
            (0.0..=1.0).contains(&self.train_eval_fraction),
            "must lie in [0, 1] (the fraction of training resets drawn from the evaluation geometry)",
        )?;
        field_check("scenario.max_tilt_rad", self.max_tilt_rad > 0.0, "must be positive")?;
        field_check("scenario.success_radius_m", self.success_radius_m > 0.0, "must be positive")?;
        field_check("scenario.obstacle.radius_m", self.obstacle.radius_m > 0.0, "must be positive")?;
        let arena_diag = (0..3).map(|i| (self.arena_max_m[i] - self.arena_min_m[i]).powi(2)).sum::<f64>().sqrt();
        field_check(
            "scenario.obstacle.train_min_separation_m",
            self.obstacle.train_min_separation_m >= 0.0 && self.obstacle.train_min_separation_m < 0.9 * arena_diag,
            "must be ≥ 0 and well below the arena diagonal (or resets cannot be drawn)",
        )?;
        field_check(
            "scenario.reward.weights",
            self.reward.weights.iter().all(|w| w.is_finite()),
            "weights must be finite",
        )?;
        Ok(())
    }
}
