//! Batched quadrotor scenarios (docs/design.md, "Scenarios, noise, reward, observation"):
//! `reach` and `obstacle`, with training and evaluation resets, the paper's reward,
//! observation noise and process disturbance in the tangent chart, collisions, termination
//! vs truncation, the fixed-width per-step observation and an L-step history.
//!
//! One [`BatchEnv::step`] advances every environment:
//! ```text
//! u      = sat(u_cmd)                          (actuator box)
//! x⁺     = Φ(x, u) ⊞ (Δt d),  d ~ U(−d̄, d̄)¹²   (process disturbance as a rate)
//! r      = R(x⁺, u, u_last)                    (true state, paper's table)
//! x̃⁺     = x⁺ ⊞ n,            n ~ U(−n̄, n̄)¹²   (what controllers and networks see)
//! ```
//! Termination (no bootstrap): a non-finite state, a collision ‖p − c‖ ≤ r, leaving the
//! safety box, or a tilt beyond `max_tilt_rad`. Truncation (bootstrap the value): the
//! step count reaches `episode_steps`. The reward of a terminating step is computed as
//! usual (0 for a non-finite state); there is no extra crash penalty (the paper has none).
//!
//! Per-step observation (17 numbers, all from x̃):
//! `[p̃ − p_d (3), ṽ (3), θ(q̃; q_d) (3), ω̃ (3), yaw error (1), c − p̃ (3), r (1)]`,
//! with zeros for the obstacle part when there is none. The history holds the last L
//! observations, oldest first, filled with the first one at reset.
//!
//! Randomness: each environment draws from its own stream of the caller's [`EnvRng`],
//! in a fixed order (reset: start, target, yaw, first noise; step: disturbance, noise),
//! so results do not depend on the thread count.

pub mod config;
pub mod reward;

use nalgebra::{UnitQuaternion, Vector3};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

pub use config::{MpcState, ObstacleConfig, ResetMode, RewardConfig, ScenarioConfig, ScenarioKind};
pub use reward::{RewardTerms, reward};

use crate::error::{ConfigError, InputError};
use crate::quadrotor::{
    Input, Quadrotor, State, Tangent, attitude_error, boxplus, wrap_angle, yaw_of, yaw_quat,
};
use crate::rng::{EnvRng, symmetric, uniform};

/// Width of one per-step observation.
pub const OBS_DIM: usize = 17;

/// Batches below this size are stepped on the calling thread.
const PAR_MIN_BATCH: usize = 128;

/// Goal of one environment: position, yaw and the yaw-only reference attitude q_d.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Target {
    /// Target position p_d \[m\].
    pub p: Vector3<f64>,
    /// Target yaw ψ_d \[rad\].
    pub yaw_rad: f64,
    /// Reference attitude q_d = Exp(ψ_d e3).
    pub q_d: UnitQuaternion<f64>,
}

impl Target {
    /// Target at `p` with yaw `yaw_rad`.
    pub fn new(p: Vector3<f64>, yaw_rad: f64) -> Self {
        Self { p, yaw_rad, q_d: yaw_quat(yaw_rad) }
    }
}

/// A spherical obstacle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sphere {
    /// Centre c \[m\].
    pub centre: Vector3<f64>,
    /// Radius r \[m\].
    pub radius_m: f64,
}

/// Why an episode terminated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Termination {
    /// The state became non-finite.
    NonFinite,
    /// ‖p − c‖ ≤ r for the obstacle.
    Collision,
    /// The vehicle left the safety box.
    LeftSafetyBox,
    /// The tilt exceeded the limit.
    Tilt,
}

/// What one step did to one environment.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepOutcome {
    /// Reward of the transition (0 for an environment that was already done).
    pub reward: f64,
    /// The episode ended by termination (do not bootstrap).
    pub terminated: Option<Termination>,
    /// The episode ended by time-out (bootstrap from the final history).
    pub truncated: bool,
    /// ‖p − p_d‖ after the step \[m\] (before any automatic reset; 0 for a frozen env).
    pub position_error_m: f64,
}

impl StepOutcome {
    /// The episode ended on this step.
    pub fn done(&self) -> bool {
        self.terminated.is_some() || self.truncated
    }
}

/// One environment's mutable state.
#[derive(Clone, Debug)]
struct Slot {
    x: State,
    observed: State,
    target: Target,
    obstacle: Option<Sphere>,
    u_last: Input,
    steps: usize,
    done: bool,
    /// Ring buffer of the last L observations; `head` is the oldest.
    history: Vec<[f32; OBS_DIM]>,
    head: usize,
    /// The history at the end of the last finished episode (for bootstrapping after an
    /// automatic reset).
    final_history: Vec<[f32; OBS_DIM]>,
}

impl Slot {
    fn push_obs(&mut self, o: [f32; OBS_DIM]) {
        self.history[self.head] = o;
        self.head = (self.head + 1) % self.history.len();
    }

    fn write_history(&self, hist: &[[f32; OBS_DIM]], out: &mut [f32]) {
        let l = hist.len();
        for k in 0..l {
            let src = &hist[(self.head + k) % l];
            out[k * OBS_DIM..(k + 1) * OBS_DIM].copy_from_slice(src);
        }
    }
}

/// Shared read-only context of a step.
struct Ctx<'a> {
    model: &'a Quadrotor,
    cfg: &'a ScenarioConfig,
    mode: ResetMode,
    auto_reset: bool,
}

/// A batch of environments of one scenario, advanced together.
#[derive(Clone, Debug)]
pub struct BatchEnv {
    model: Quadrotor,
    cfg: ScenarioConfig,
    mode: ResetMode,
    auto_reset: bool,
    slots: Vec<Slot>,
}

/// Observation of `x̃` for `target` and `obstacle` (layout in the module doc).
pub fn observe(observed: &State, target: &Target, obstacle: Option<&Sphere>) -> [f32; OBS_DIM] {
    let mut o = [0f32; OBS_DIM];
    let dp = observed.p - target.p;
    let th = attitude_error(&observed.q, &target.q_d);
    let vals = [dp, observed.v, th, observed.w];
    for (k, v) in vals.iter().enumerate() {
        for j in 0..3 {
            o[3 * k + j] = v[j] as f32;
        }
    }
    o[12] = wrap_angle(yaw_of(&observed.q) - target.yaw_rad) as f32;
    if let Some(s) = obstacle {
        let rel = s.centre - observed.p;
        o[13] = rel.x as f32;
        o[14] = rel.y as f32;
        o[15] = rel.z as f32;
        o[16] = s.radius_m as f32;
    }
    o
}

fn draw_tangent(rng: &mut ChaCha8Rng, bounds: &[f64; 12]) -> Tangent {
    Tangent::from_fn(|i, _| symmetric(rng, bounds[i]))
}

fn draw_in_arena(rng: &mut ChaCha8Rng, cfg: &ScenarioConfig) -> Vector3<f64> {
    Vector3::from_fn(|i, _| uniform(rng, cfg.arena_min_m[i], cfg.arena_max_m[i]))
}

impl Ctx<'_> {
    /// Draws a fresh episode into `slot` (start, target, obstacle, first observation).
    fn reset(&self, slot: &mut Slot, rng: &mut ChaCha8Rng) {
        let cfg = self.cfg;
        let obstacle_cfg = &cfg.obstacle;
        // A fraction of training resets may pose the evaluation geometry instead; at 0 no
        // number is drawn, so the stream is that of a run without this option.
        let mode = match self.mode {
            ResetMode::Train if cfg.train_eval_fraction > 0.0 && uniform(rng, 0.0, 1.0) < cfg.train_eval_fraction => ResetMode::Eval,
            mode => mode,
        };
        let (start, target, obstacle) = match (cfg.kind, mode) {
            (ScenarioKind::Reach, ResetMode::Train) => {
                let start = draw_in_arena(rng, cfg);
                let goal = draw_in_arena(rng, cfg);
                let yaw = symmetric(rng, cfg.train_yaw_range_rad);
                (start, Target::new(goal, yaw), None)
            }
            (ScenarioKind::Obstacle, ResetMode::Train) => {
                let (start, goal) = loop {
                    let s = draw_in_arena(rng, cfg);
                    let g = draw_in_arena(rng, cfg);
                    if (s - g).norm() >= obstacle_cfg.train_min_separation_m {
                        break (s, g);
                    }
                };
                let yaw = symmetric(rng, cfg.train_yaw_range_rad);
                let centre = (start + goal) * 0.5 + Vector3::from(obstacle_cfg.train_offset_m);
                (start, Target::new(goal, yaw), Some(Sphere { centre, radius_m: obstacle_cfg.radius_m }))
            }
            (kind, ResetMode::Eval) => {
                let start = match cfg.eval_start_m {
                    Some(s) => Vector3::from(s),
                    None => draw_in_arena(rng, cfg),
                };
                let obstacle = (kind == ScenarioKind::Obstacle).then(|| Sphere {
                    centre: Vector3::from(obstacle_cfg.eval_centre_m),
                    radius_m: obstacle_cfg.radius_m,
                });
                (start, Target::new(Vector3::from(cfg.eval_target_m), cfg.eval_yaw_rad), obstacle)
            }
        };
        slot.x = State::at_rest(start, 0.0);
        slot.target = target;
        slot.obstacle = obstacle;
        slot.u_last = self.model.params.hover_input();
        slot.steps = 0;
        slot.done = false;
        slot.observed = boxplus(&slot.x, &draw_tangent(rng, &cfg.noise));
        let o = observe(&slot.observed, &slot.target, slot.obstacle.as_ref());
        slot.history.iter_mut().for_each(|h| *h = o);
        slot.head = 0;
    }

    fn termination(&self, slot: &Slot) -> Option<Termination> {
        let cfg = self.cfg;
        let x = &slot.x;
        if !x.is_finite() {
            return Some(Termination::NonFinite);
        }
        if let Some(s) = &slot.obstacle
            && (x.p - s.centre).norm() <= s.radius_m
        {
            return Some(Termination::Collision);
        }
        if x.p.x.abs() > cfg.safety_xy_m
            || x.p.y.abs() > cfg.safety_xy_m
            || x.p.z < cfg.safety_z_min_m
            || x.p.z > cfg.safety_z_max_m
        {
            return Some(Termination::LeftSafetyBox);
        }
        let cos_tilt = (x.q * Vector3::z()).z;
        if cos_tilt < self.cfg.max_tilt_rad.cos() {
            return Some(Termination::Tilt);
        }
        None
    }

    fn step(&self, slot: &mut Slot, rng: &mut ChaCha8Rng, u_cmd: &Input) -> StepOutcome {
        if slot.done {
            return StepOutcome::default();
        }
        let params = &self.model.params;
        let u = params.clamp_input(u_cmd);
        let dist = draw_tangent(rng, &self.cfg.disturbance) * params.dt_s;
        slot.x = boxplus(&self.model.step(&slot.x, &u), &dist);
        slot.steps += 1;
        let terminated = self.termination(slot);
        let reward = if terminated == Some(Termination::NonFinite) {
            0.0
        } else {
            reward(&self.cfg.reward, params, &slot.x, &u, &slot.u_last, &slot.target.p, slot.target.yaw_rad).total
        };
        slot.u_last = u;
        let noise = draw_tangent(rng, &self.cfg.noise);
        if terminated != Some(Termination::NonFinite) {
            slot.observed = boxplus(&slot.x, &noise);
            let o = observe(&slot.observed, &slot.target, slot.obstacle.as_ref());
            slot.push_obs(o);
        }
        let truncated = terminated.is_none() && slot.steps >= self.cfg.episode_steps;
        let position_error_m = (slot.x.p - slot.target.p).norm();
        let outcome = StepOutcome { reward, terminated, truncated, position_error_m };
        if outcome.done() {
            slot.done = true;
            if self.auto_reset {
                let (hist, fin) = (&slot.history, &mut slot.final_history);
                let l = hist.len();
                for k in 0..l {
                    fin[k] = hist[(slot.head + k) % l];
                }
                self.reset(slot, rng);
            }
        }
        outcome
    }
}

impl BatchEnv {
    /// `n_envs` environments of `cfg`, reset from `rng` (which must hold `n_envs` streams).
    /// With `auto_reset`, an environment whose episode ends starts a new one within the
    /// same step (its final history stays readable through [`BatchEnv::write_final_history`]);
    /// without, it stays frozen until [`BatchEnv::reset_all`].
    pub fn new(
        model: Quadrotor,
        cfg: ScenarioConfig,
        mode: ResetMode,
        n_envs: usize,
        auto_reset: bool,
        rng: &mut EnvRng,
    ) -> Result<Self, ConfigError> {
        cfg.validate()?;
        if rng.len() != n_envs {
            return Err(ConfigError::InvalidField {
                field: "n_envs".into(),
                reason: format!("{n_envs} environments need as many RNG streams, got {}", rng.len()),
            });
        }
        let empty = Slot {
            x: State::at_rest(Vector3::zeros(), 0.0),
            observed: State::at_rest(Vector3::zeros(), 0.0),
            target: Target::new(Vector3::zeros(), 0.0),
            obstacle: None,
            u_last: model.params.hover_input(),
            steps: 0,
            done: false,
            history: vec![[0.0; OBS_DIM]; cfg.history_len],
            head: 0,
            final_history: vec![[0.0; OBS_DIM]; cfg.history_len],
        };
        let mut env = Self { slots: vec![empty; n_envs], model, cfg, mode, auto_reset };
        env.reset_all(rng);
        Ok(env)
    }

    /// Starts a new episode in every environment.
    pub fn reset_all(&mut self, rng: &mut EnvRng) {
        let ctx = Ctx { model: &self.model, cfg: &self.cfg, mode: self.mode, auto_reset: self.auto_reset };
        for (slot, r) in self.slots.iter_mut().zip(rng.streams_mut()) {
            ctx.reset(slot, r);
        }
    }

    /// Advances every environment by one step with commanded inputs `inputs[i]`
    /// (saturated to the input box), writing each outcome to `out[i]`.
    pub fn step(&mut self, inputs: &[Input], rng: &mut EnvRng, out: &mut [StepOutcome]) -> Result<(), InputError> {
        let n = self.slots.len();
        for (what, got) in [("inputs", inputs.len()), ("outcomes", out.len()), ("rng streams", rng.len())] {
            if got != n {
                return Err(InputError::Shape { what, expected: n, got });
            }
        }
        let ctx = Ctx { model: &self.model, cfg: &self.cfg, mode: self.mode, auto_reset: self.auto_reset };
        let streams = rng.streams_mut();
        if n < PAR_MIN_BATCH {
            for (((slot, r), u), o) in self.slots.iter_mut().zip(streams.iter_mut()).zip(inputs).zip(out.iter_mut()) {
                *o = ctx.step(slot, r, u);
            }
        } else {
            self.slots
                .par_iter_mut()
                .zip(streams.par_iter_mut())
                .zip(inputs.par_iter())
                .zip(out.par_iter_mut())
                .with_min_len(32)
                .for_each(|(((slot, r), u), o)| *o = ctx.step(slot, r, u));
        }
        Ok(())
    }

    /// Number of environments.
    pub fn n_envs(&self) -> usize {
        self.slots.len()
    }

    /// History length L.
    pub fn history_len(&self) -> usize {
        self.cfg.history_len
    }

    /// The scenario.
    pub fn config(&self) -> &ScenarioConfig {
        &self.cfg
    }

    /// The vehicle model.
    pub fn model(&self) -> &Quadrotor {
        &self.model
    }

    /// True state of environment `i`.
    pub fn state(&self, i: usize) -> &State {
        &self.slots[i].x
    }

    /// Observed (noisy) state x̃ of environment `i`: what the network's history is made of.
    pub fn observed(&self, i: usize) -> &State {
        &self.slots[i].observed
    }

    /// The state the controllers start from: the plant state or x̃, as the scenario's
    /// `mpc_state` says ([`MpcState`]).
    pub fn controller_state(&self, i: usize) -> &State {
        match self.cfg.mpc_state {
            MpcState::True => &self.slots[i].x,
            MpcState::Observed => &self.slots[i].observed,
        }
    }

    /// Target of environment `i`.
    pub fn target(&self, i: usize) -> &Target {
        &self.slots[i].target
    }

    /// Obstacle of environment `i`, if any.
    pub fn obstacle(&self, i: usize) -> Option<&Sphere> {
        self.slots[i].obstacle.as_ref()
    }

    /// Whether environment `i` has finished its episode (only without auto-reset).
    pub fn is_done(&self, i: usize) -> bool {
        self.slots[i].done
    }

    /// Steps taken in the current episode of environment `i`.
    pub fn episode_step(&self, i: usize) -> usize {
        self.slots[i].steps
    }

    /// Input applied on the last step of environment `i` (hover at reset).
    pub fn last_input(&self, i: usize) -> &Input {
        &self.slots[i].u_last
    }

    /// Writes the histories of all environments, `[n_envs, L, OBS_DIM]` row-major, oldest
    /// observation first.
    pub fn write_history(&self, out: &mut [f32]) -> Result<(), InputError> {
        let per = self.cfg.history_len * OBS_DIM;
        if out.len() != self.slots.len() * per {
            return Err(InputError::Shape { what: "history buffer", expected: self.slots.len() * per, got: out.len() });
        }
        for (slot, chunk) in self.slots.iter().zip(out.chunks_mut(per)) {
            slot.write_history(&slot.history, chunk);
        }
        Ok(())
    }

    /// Writes the history of environment `i` at the end of its last finished episode
    /// (`[L, OBS_DIM]`), for bootstrapping a truncated episode after an automatic reset.
    pub fn write_final_history(&self, i: usize, out: &mut [f32]) {
        let slot = &self.slots[i];
        for (k, o) in slot.final_history.iter().enumerate() {
            out[k * OBS_DIM..(k + 1) * OBS_DIM].copy_from_slice(o);
        }
    }

    /// Overwrites the true state of environment `i` (tests, scripted starts); the
    /// observation is not redrawn.
    pub fn set_state(&mut self, i: usize, x: State) {
        self.slots[i].x = x;
    }

    /// Every environment's mutable state, bit for bit (for checkpoints).
    pub fn snapshot(&self) -> EnvSnapshot {
        let state = |x: &State| [x.p.x, x.p.y, x.p.z, x.v.x, x.v.y, x.v.z, x.q.w, x.q.i, x.q.j, x.q.k, x.w.x, x.w.y, x.w.z];
        EnvSnapshot {
            slots: self
                .slots
                .iter()
                .map(|s| SlotSnapshot {
                    x: state(&s.x).to_vec(),
                    observed: state(&s.observed).to_vec(),
                    target: [s.target.p.x, s.target.p.y, s.target.p.z, s.target.yaw_rad],
                    obstacle: s.obstacle.map(|o| [o.centre.x, o.centre.y, o.centre.z, o.radius_m]),
                    u_last: [s.u_last[0], s.u_last[1], s.u_last[2], s.u_last[3]],
                    steps: s.steps,
                    done: s.done,
                    history: s.history.iter().map(|o| o.to_vec()).collect(),
                    head: s.head,
                    final_history: s.final_history.iter().map(|o| o.to_vec()).collect(),
                })
                .collect(),
        }
    }

    /// Restores a [`BatchEnv::snapshot`] taken from an environment of the same
    /// configuration; a snapshot of another size or history length is an error.
    pub fn restore(&mut self, snap: &EnvSnapshot) -> Result<(), InputError> {
        let l = self.cfg.history_len;
        let bad = |what: &'static str, expected: usize, got: usize| Err(InputError::Shape { what, expected, got });
        if snap.slots.len() != self.slots.len() {
            return bad("snapshot environments", self.slots.len(), snap.slots.len());
        }
        let state = |a: &[f64]| State {
            p: Vector3::new(a[0], a[1], a[2]),
            v: Vector3::new(a[3], a[4], a[5]),
            q: UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(a[6], a[7], a[8], a[9])),
            w: Vector3::new(a[10], a[11], a[12]),
        };
        let obs = |v: &Vec<f32>| -> Option<[f32; OBS_DIM]> { v.as_slice().try_into().ok() };
        for (slot, s) in self.slots.iter_mut().zip(&snap.slots) {
            if s.x.len() != 13 || s.observed.len() != 13 {
                return bad("snapshot state", 13, s.x.len().min(s.observed.len()));
            }
            if s.history.len() != l || s.final_history.len() != l || s.head >= l {
                return bad("snapshot history", l, s.history.len());
            }
            let hist: Option<Vec<_>> = s.history.iter().map(obs).collect();
            let fin: Option<Vec<_>> = s.final_history.iter().map(obs).collect();
            let (Some(hist), Some(fin)) = (hist, fin) else { return bad("snapshot observation width", OBS_DIM, 0) };
            slot.x = state(&s.x);
            slot.observed = state(&s.observed);
            slot.target = Target::new(Vector3::new(s.target[0], s.target[1], s.target[2]), s.target[3]);
            slot.obstacle = s.obstacle.map(|o| Sphere { centre: Vector3::new(o[0], o[1], o[2]), radius_m: o[3] });
            slot.u_last = Input::new(s.u_last[0], s.u_last[1], s.u_last[2], s.u_last[3]);
            slot.steps = s.steps;
            slot.done = s.done;
            slot.history = hist;
            slot.head = s.head;
            slot.final_history = fin;
        }
        Ok(())
    }
}

/// A serialisable copy of a [`BatchEnv`]'s mutable state.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnvSnapshot {
    /// Per environment.
    pub slots: Vec<SlotSnapshot>,
}

/// One environment in an [`EnvSnapshot`].
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SlotSnapshot {
    /// x as [p, v, q_w, q_x, q_y, q_z, ω] (all floats stored bit for bit).
    #[serde(with = "crate::io::exact::vec")]
    pub x: Vec<f64>,
    /// x̃, same layout.
    #[serde(with = "crate::io::exact::vec")]
    pub observed: Vec<f64>,
    /// Target [p, ψ].
    #[serde(with = "crate::io::exact::arr4")]
    pub target: [f64; 4],
    /// Obstacle [c, r].
    #[serde(with = "crate::io::exact::opt_arr4")]
    pub obstacle: Option<[f64; 4]>,
    /// Last applied input.
    #[serde(with = "crate::io::exact::arr4")]
    pub u_last: [f64; 4],
    /// Steps into the episode.
    pub steps: usize,
    /// Finished and frozen.
    pub done: bool,
    /// Observation ring buffer.
    pub history: Vec<Vec<f32>>,
    /// Its oldest entry.
    pub head: usize,
    /// History at the end of the last episode.
    pub final_history: Vec<Vec<f32>>,
}

#[cfg(test)]
mod tests;
