//! Evaluation episodes (docs/evaluation.md, "The metrics"): run a controller on the
//! evaluation reset distribution, record the trajectories, reduce them to metrics, and
//! write CSV, JSON and PNG.

pub mod plot;
pub mod stats;

use std::io::Write;
use std::path::Path;

use nalgebra::Vector3;
use serde::Serialize;

use crate::control::Controller;
use crate::env::{BatchEnv, ResetMode, ScenarioConfig, Sphere, StepOutcome, Target, Termination};
use crate::io::write_atomic;
use crate::quadrotor::{Input, Quadrotor, State, wrap_angle, yaw_of};
use crate::rng::EnvRng;

/// One recorded episode. Index k = 0 is the reset state; index k ≥ 1 is the state after
/// step k, with the input applied and the reward earned on that step.
#[derive(Clone, Debug)]
pub struct EpisodeTrace {
    /// True states x_k.
    pub states: Vec<State>,
    /// Applied (saturated) inputs; `inputs[k − 1]` produced `states[k]`.
    pub inputs: Vec<Input>,
    /// Rewards; `rewards[k − 1]` was earned on step k.
    pub rewards: Vec<f64>,
    /// The goal.
    pub target: Target,
    /// The obstacle, if any.
    pub obstacle: Option<Sphere>,
    /// How the episode ended early, if it did.
    pub termination: Option<Termination>,
    /// The simulation step \[s\].
    pub dt_s: f64,
}

/// The window at the end of an episode over which settling is measured \[s\].
pub const SETTLE_WINDOW_S: f64 = 1.0;

/// How well one episode settled over its last [`SETTLE_WINDOW_S`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Settling {
    /// max − min of the tilt (the angle between body z and world z) \[rad\].
    pub tilt_swing_rad: f64,
    /// Largest tilt \[rad\].
    pub tilt_peak_rad: f64,
    /// Largest ‖p − p_d‖ \[m\].
    pub pos_err_peak_m: f64,
}

impl EpisodeTrace {
    /// ‖p_k − p_d‖ for every recorded state \[m\].
    pub fn position_errors(&self) -> Vec<f64> {
        self.states.iter().map(|x| (x.p - self.target.p).norm()).collect()
    }

    /// |θ(q_k; q_d)|, the attitude error's angle, for every recorded state \[rad\].
    pub fn attitude_errors(&self) -> Vec<f64> {
        self.states.iter().map(|x| crate::quadrotor::attitude_error(&x.q, &self.target.q_d).norm()).collect()
    }

    /// The tilt, the angle between body z and world z, for every recorded state \[rad\].
    pub fn tilts(&self) -> Vec<f64> {
        self.states.iter().map(|x| (x.q * nalgebra::Vector3::z()).z.clamp(-1.0, 1.0).acos()).collect()
    }

    /// Settling over the last [`SETTLE_WINDOW_S`]; None for an episode that ended early or
    /// is shorter than the window.
    pub fn settling(&self) -> Option<Settling> {
        let n = (SETTLE_WINDOW_S / self.dt_s).round() as usize + 1;
        if self.termination.is_some() || self.states.len() < n {
            return None;
        }
        let tilts = self.tilts();
        let tail = &tilts[tilts.len() - n..];
        let (lo, hi) = tail.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| (lo.min(*t), hi.max(*t)));
        let errs = self.position_errors();
        let pos_err_peak_m = errs[errs.len() - n..].iter().cloned().fold(0.0, f64::max);
        Some(Settling { tilt_swing_rad: hi - lo, tilt_peak_rad: hi, pos_err_peak_m })
    }

    /// |wrap(ψ_k − ψ_d)| for every recorded state \[rad\].
    pub fn yaw_errors(&self) -> Vec<f64> {
        self.states.iter().map(|x| wrap_angle(yaw_of(&x.q) - self.target.yaw_rad).abs()).collect()
    }
}

/// Runs `episodes` evaluation episodes of `cfg` in one batch with `controller`; the
/// noise and starts come from `seed`. Episodes run until they terminate or time out.
pub fn run_episodes(
    model: &Quadrotor,
    cfg: &ScenarioConfig,
    controller: &mut dyn Controller,
    episodes: usize,
    seed: u64,
) -> anyhow::Result<Vec<EpisodeTrace>> {
    run_episodes_with(model, cfg, controller, episodes, seed, ResetMode::Eval, &mut || {})
}

/// [`run_episodes`] from the reset distribution `starts` (`Train`: the starts, targets
/// and obstacles that training flies), calling `first_step` once the first step of every
/// episode is done (the CLI prints the time to first action from it).
#[allow(clippy::too_many_arguments)]
pub fn run_episodes_with(
    model: &Quadrotor,
    cfg: &ScenarioConfig,
    controller: &mut dyn Controller,
    episodes: usize,
    seed: u64,
    starts: ResetMode,
    first_step: &mut dyn FnMut(),
) -> anyhow::Result<Vec<EpisodeTrace>> {
    let mut rng = EnvRng::new(seed, episodes);
    let mut env = BatchEnv::new(model.clone(), cfg.clone(), starts, episodes, false, &mut rng)?;
    let mut traces: Vec<EpisodeTrace> = (0..episodes)
        .map(|i| EpisodeTrace {
            states: vec![*env.state(i)],
            inputs: Vec::new(),
            rewards: Vec::new(),
            target: *env.target(i),
            obstacle: env.obstacle(i).copied(),
            termination: None,
            dt_s: model.params.dt_s,
        })
        .collect();
    let mut u = vec![Input::zeros(); episodes];
    let mut out = vec![StepOutcome::default(); episodes];
    for k in 0..cfg.episode_steps {
        controller.act(&env, &mut u);
        let active: Vec<bool> = (0..episodes).map(|i| !env.is_done(i)).collect();
        env.step(&u, &mut rng, &mut out)?;
        for i in (0..episodes).filter(|i| active[*i]) {
            let t = &mut traces[i];
            t.states.push(*env.state(i));
            t.inputs.push(*env.last_input(i));
            t.rewards.push(out[i].reward);
            t.termination = out[i].terminated;
        }
        if k == 0 {
            first_step();
        }
        if (0..episodes).all(|i| env.is_done(i)) {
            break;
        }
    }
    Ok(traces)
}

/// The spread of a bundle of rollouts at each step: the RMS distance of the positions
/// from their mean, over the rollouts still flying at that step (the empirical
/// counterpart of a δISS gain: with one start, the spread is the noise's doing). NaN at
/// the steps where fewer than two rollouts are still flying.
pub fn bundle_spread(traces: &[EpisodeTrace]) -> Vec<f64> {
    let steps = traces.iter().map(|t| t.states.len()).max().unwrap_or(0);
    (0..steps)
        .map(|k| {
            let at: Vec<Vector3<f64>> = traces.iter().filter_map(|t| t.states.get(k).map(|x| x.p)).collect();
            if at.len() < 2 {
                return f64::NAN;
            }
            let mean = at.iter().sum::<Vector3<f64>>() / at.len() as f64;
            (at.iter().map(|p| (p - mean).norm_squared()).sum::<f64>() / at.len() as f64).sqrt()
        })
        .collect()
}

/// Mean and (population) standard deviation.
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n;
    (m, v.sqrt())
}

/// Summary of a set of evaluation episodes.
#[derive(Clone, Debug, Serialize)]
pub struct Metrics {
    /// Controller name.
    pub controller: String,
    /// Number of episodes.
    pub episodes: usize,
    /// Final ‖p − p_d‖ (at time-out or termination), mean over episodes \[m\].
    pub final_pos_err_mean_m: f64,
    /// ... and its standard deviation \[m\].
    pub final_pos_err_std_m: f64,
    /// Largest final position error \[m\].
    pub final_pos_err_max_m: f64,
    /// ‖p − p_d‖ averaged over all recorded steps and episodes \[m\].
    pub mean_tracking_err_m: f64,
    /// Final |yaw error|, mean over episodes \[rad\].
    pub final_yaw_err_mean_rad: f64,
    /// Episodes that timed out with a final error under the success radius.
    pub successes: usize,
    /// Episodes terminated by leaving the safety box, tilting over or a non-finite state.
    pub crashes: usize,
    /// Episodes terminated by hitting the obstacle.
    pub collisions: usize,
    /// Undiscounted return, mean over episodes.
    pub return_mean: f64,
    /// Standard deviation of the attitude error |θ(q; q_d)| over all recorded steps \[rad\].
    pub attitude_err_std_rad: f64,
    /// 95 % Student-t interval of the mean final position error \[m\].
    pub final_pos_err_ci_m: stats::Interval,
    /// 95 % Wilson interval of the success rate.
    pub success_rate_ci: stats::Interval,
    /// 95 % Wilson interval of the crash rate.
    pub crash_rate_ci: stats::Interval,
    /// 95 % Wilson interval of the collision rate.
    pub collision_rate_ci: stats::Interval,
    /// Tilt swing (max − min) over the last second, mean over the episodes that ran to the
    /// end \[rad\] (NaN when none did).
    pub settle_tilt_swing_rad: f64,
    /// ... and its largest value over those episodes \[rad\].
    pub settle_tilt_swing_max_rad: f64,
    /// Peak position error over the last second, mean over those episodes \[m\].
    pub settle_pos_err_peak_m: f64,
    /// ... and its largest value \[m\].
    pub settle_pos_err_peak_max_m: f64,
}

/// Reduces traces to [`Metrics`].
pub fn metrics(controller: &str, traces: &[EpisodeTrace], success_radius_m: f64) -> Metrics {
    let finals: Vec<f64> = traces.iter().map(|t| *t.position_errors().last().unwrap()).collect();
    let all: Vec<f64> = traces.iter().flat_map(|t| t.position_errors()).collect();
    let yaw: Vec<f64> = traces.iter().map(|t| *t.yaw_errors().last().unwrap()).collect();
    let returns: Vec<f64> = traces.iter().map(|t| t.rewards.iter().sum()).collect();
    let (fm, fs) = mean_std(&finals);
    let count = |f: &dyn Fn(&EpisodeTrace) -> bool| traces.iter().filter(|t| f(t)).count();
    let successes = traces.iter().zip(&finals).filter(|(t, e)| t.termination.is_none() && **e < success_radius_m).count();
    let crashes = count(&|t| matches!(t.termination, Some(Termination::LeftSafetyBox | Termination::Tilt | Termination::NonFinite)));
    let collisions = count(&|t| t.termination == Some(Termination::Collision));
    let n = traces.len();
    let settled: Vec<Settling> = traces.iter().filter_map(EpisodeTrace::settling).collect();
    let swings: Vec<f64> = settled.iter().map(|s| s.tilt_swing_rad).collect();
    let peaks: Vec<f64> = settled.iter().map(|s| s.pos_err_peak_m).collect();
    let max = |xs: &[f64]| xs.iter().cloned().fold(f64::NAN, f64::max);
    Metrics {
        settle_tilt_swing_rad: mean_std(&swings).0,
        settle_tilt_swing_max_rad: max(&swings),
        settle_pos_err_peak_m: mean_std(&peaks).0,
        settle_pos_err_peak_max_m: max(&peaks),
        controller: controller.to_string(),
        episodes: traces.len(),
        final_pos_err_mean_m: fm,
        final_pos_err_std_m: fs,
        final_pos_err_max_m: finals.iter().cloned().fold(f64::NAN, f64::max),
        mean_tracking_err_m: mean_std(&all).0,
        final_yaw_err_mean_rad: mean_std(&yaw).0,
        successes,
        crashes,
        collisions,
        final_pos_err_ci_m: stats::mean_interval(&finals),
        success_rate_ci: stats::wilson(successes, n),
        crash_rate_ci: stats::wilson(crashes, n),
        collision_rate_ci: stats::wilson(collisions, n),
        return_mean: mean_std(&returns).0,
        attitude_err_std_rad: attitude_err_std(traces),
    }
}

/// Standard deviation of the attitude error's angle over every recorded step of `traces`
/// \[rad\] (the paper's "attitude-error std").
pub fn attitude_err_std(traces: &[EpisodeTrace]) -> f64 {
    mean_std(&traces.iter().flat_map(|t| t.attitude_errors()).collect::<Vec<f64>>()).1
}

/// The metrics as an aligned text table (one row per metric, one column per controller).
pub fn metrics_table(rows: &[Metrics]) -> String {
    // Columns as wide as the longest label (at least 16), with two spaces between.
    let w = rows.iter().map(|m| m.controller.chars().count() + 2).max().unwrap_or(0).max(16);
    let mut s = format!("{:<28}", "metric");
    for m in rows {
        s += &format!("{:>w$}", m.controller);
    }
    s.push('\n');
    let line = |name: &str, f: &dyn Fn(&Metrics) -> String| {
        let mut l = format!("{name:<28}");
        for m in rows {
            l += &format!("{:>w$}", f(m));
        }
        l + "\n"
    };
    s += &line("episodes", &|m| m.episodes.to_string());
    s += &line("final pos err [m] mean±std", &|m| format!("{:.3}±{:.3}", m.final_pos_err_mean_m, m.final_pos_err_std_m));
    s += &line("  95% CI of the mean [m]", &|m| format!("[{:.3}, {:.3}]", m.final_pos_err_ci_m.lo, m.final_pos_err_ci_m.hi));
    s += &line("final pos err max [m]", &|m| format!("{:.3}", m.final_pos_err_max_m));
    s += &line("mean tracking err [m]", &|m| format!("{:.3}", m.mean_tracking_err_m));
    s += &line("final yaw err [rad]", &|m| format!("{:.3}", m.final_yaw_err_mean_rad));
    s += &line("attitude err std [rad]", &|m| format!("{:.3}", m.attitude_err_std_rad));
    s += &line("last 1 s tilt swing mean/max", &|m| format!("{:.4}/{:.4}", m.settle_tilt_swing_rad, m.settle_tilt_swing_max_rad));
    s += &line("last 1 s peak err mean/max", &|m| format!("{:.4}/{:.4}", m.settle_pos_err_peak_m, m.settle_pos_err_peak_max_m));
    s += &line("successes", &|m| format!("{}/{}", m.successes, m.episodes));
    s += &line("  95% CI (Wilson)", &|m| format!("[{:.1}, {:.1}] %", 100.0 * m.success_rate_ci.lo, 100.0 * m.success_rate_ci.hi));
    s += &line("crashes", &|m| format!("{}/{}", m.crashes, m.episodes));
    s += &line("  95% CI (Wilson)", &|m| format!("[{:.1}, {:.1}] %", 100.0 * m.crash_rate_ci.lo, 100.0 * m.crash_rate_ci.hi));
    s += &line("collisions", &|m| format!("{}/{}", m.collisions, m.episodes));
    s += &line("  95% CI (Wilson)", &|m| format!("[{:.1}, {:.1}] %", 100.0 * m.collision_rate_ci.lo, 100.0 * m.collision_rate_ci.hi));
    s += &line("return (mean)", &|m| format!("{:.1}", m.return_mean));
    s
}

/// Writes every trace as CSV rows (see [`EpisodeTrace`] for the indexing; row k = 0 has
/// empty input and reward fields).
pub fn write_trajectories_csv(path: &Path, traces: &[EpisodeTrace], dt_s: f64) -> anyhow::Result<()> {
    let mut buf = Vec::new();
    writeln!(
        buf,
        "episode,step,t_s,px,py,pz,vx,vy,vz,qw,qx,qy,qz,wx,wy,wz,f_n,tau_x_nm,tau_y_nm,tau_z_nm,reward,pos_err_m,yaw_err_rad,target_x,target_y,target_z,target_yaw_rad"
    )?;
    for (e, t) in traces.iter().enumerate() {
        let pe = t.position_errors();
        let ye = t.yaw_errors();
        for (k, x) in t.states.iter().enumerate() {
            let a = x.to_array();
            write!(buf, "{e},{k},{:.4}", k as f64 * dt_s)?;
            for v in a {
                write!(buf, ",{v:.6}")?;
            }
            if k == 0 {
                write!(buf, ",,,,,")?;
            } else {
                let u = &t.inputs[k - 1];
                write!(buf, ",{:.6},{:.6},{:.6},{:.6},{:.6}", u[0], u[1], u[2], u[3], t.rewards[k - 1])?;
            }
            let tp: Vector3<f64> = t.target.p;
            writeln!(buf, ",{:.6},{:.6},{:.4},{:.4},{:.4},{:.4}", pe[k], ye[k], tp.x, tp.y, tp.z, t.target.yaw_rad)?;
        }
    }
    write_atomic(path, &buf)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{HoverController, PdController};
    use crate::env::ScenarioKind;
    use crate::preset::Preset;

    fn quiet(kind: ScenarioKind) -> (Quadrotor, ScenarioConfig, PdController) {
        let preset = Preset::builtin(kind);
        let mut cfg = preset.scenario.clone();
        cfg.set_noise(0.0);
        cfg.set_disturbance(0.0);
        (Quadrotor::new(preset.quadrotor).unwrap(), cfg, PdController { gains: preset.pd })
    }

    #[test]
    fn pd_reaches_every_reach_eval_target_within_5cm_without_noise() {
        let (model, cfg, mut pd) = quiet(ScenarioKind::Reach);
        let traces = run_episodes(&model, &cfg, &mut pd, 20, 1).unwrap();
        for (i, t) in traces.iter().enumerate() {
            assert_eq!(t.termination, None, "episode {i} terminated");
            assert_eq!(t.states.len(), cfg.episode_steps + 1);
            let e = *t.position_errors().last().unwrap();
            assert!(e < 0.05, "episode {i}: final error {e:.4} m");
        }
        let m = metrics("pd", &traces, cfg.success_radius_m);
        assert_eq!(m.successes, 20);
        assert!(m.final_yaw_err_mean_rad < 0.05, "yaw {}", m.final_yaw_err_mean_rad);
    }

    #[test]
    fn pd_collides_with_the_unknown_obstacle_on_its_straight_path() {
        // Documented failure: the PD law does not know the obstacle, which sits on the
        // straight line from start to target, so every noise-free episode collides.
        let (model, cfg, mut pd) = quiet(ScenarioKind::Obstacle);
        let traces = run_episodes(&model, &cfg, &mut pd, 3, 1).unwrap();
        let m = metrics("pd", &traces, cfg.success_radius_m);
        assert_eq!(m.collisions, 3, "{m:?}");
        // It is the obstacle, not the controller, that stops it: without the sphere it
        // reaches the target.
        let mut free = cfg.clone();
        free.kind = ScenarioKind::Reach;
        let traces = run_episodes(&model, &free, &mut pd, 3, 1).unwrap();
        assert!(traces.iter().all(|t| t.termination.is_none() && *t.position_errors().last().unwrap() < 0.05));
    }

    #[test]
    fn fixed_mpc_without_noise_reaches_and_avoids() {
        // Without noise, the shipped fixed-mpc weights end every `reach` evaluation
        // episode within 5 cm of the target and fly the `obstacle` evaluation past the
        // sphere without collision.
        use crate::control::FixedMpcController;
        let (model, cfg, _) = quiet(ScenarioKind::Reach);
        let preset = Preset::builtin(ScenarioKind::Reach);
        let traces = run_episodes(&model, &cfg, &mut FixedMpcController::new(preset.mpc.clone(), &preset.quadrotor), 20, 0).unwrap();
        let m = metrics("fixed-mpc", &traces, cfg.success_radius_m);
        assert_eq!(m.crashes, 0, "{m:?}");
        assert!(m.final_pos_err_max_m < 0.05, "worst final error {:.4} m", m.final_pos_err_max_m);
        let (model, cfg, _) = quiet(ScenarioKind::Obstacle);
        let preset = Preset::builtin(ScenarioKind::Obstacle);
        let traces = run_episodes(&model, &cfg, &mut FixedMpcController::new(preset.mpc.clone(), &preset.quadrotor), 1, 0).unwrap();
        let m = metrics("fixed-mpc", &traces, cfg.success_radius_m);
        assert_eq!((m.crashes, m.collisions), (0, 0), "{m:?}");
        assert!(m.final_pos_err_max_m < 0.1, "obstacle final error {:.4} m", m.final_pos_err_max_m);
    }

    /// At the *training* starts of `obstacle` (starts and targets ≥ 0.8 m apart,
    /// the sphere at their midpoint, so a start can be 0.2 m from its surface) and the
    /// paper's noise, the shipped fixed MPC flies around the sphere: its obstacle weight
    /// (10 000) keeps the DARE cost-to-go from buying its way through. With the input box's
    /// weight (1000) it collides in many of them.
    #[test]
    fn the_fixed_mpc_flies_around_the_sphere_at_the_training_starts() {
        use crate::control::FixedMpcController;
        let preset = Preset::builtin(ScenarioKind::Obstacle);
        let model = Quadrotor::new(preset.quadrotor.clone()).unwrap();
        let collisions = |mpc: crate::mpc::MpcConfig| {
            let mut ctrl = FixedMpcController::new(mpc, &preset.quadrotor);
            let traces = run_episodes_with(&model, &preset.scenario, &mut ctrl, 60, 1, ResetMode::Train, &mut || {}).unwrap();
            metrics("fixed-mpc", &traces, preset.scenario.success_radius_m).collisions
        };
        let shipped = collisions(preset.mpc.clone());
        assert!(shipped <= 4, "shipped weights: {shipped}/60 training episodes collide");
        let shared = collisions(crate::mpc::MpcConfig { obstacle_weight: preset.mpc.soft_weight, ..preset.mpc.clone() });
        assert!(shared >= 20, "with the input box's weight only {shared}/60 collide: the test no longer tells the weights apart");
    }

    /// Noise-free, the default fixed MPC (T = 10, one SQP iteration, the DARE
    /// terminal cost) settles at every evaluation start of both scenarios: over the last
    /// second the tilt swings by at most 5 mrad and the position error stays under 2 mm. The
    /// paper's diagonal terminal cost alone, same weights otherwise, limit-cycles.
    #[test]
    fn the_default_fixed_mpc_settles_without_noise_and_the_diagonal_terminal_does_not() {
        use crate::control::FixedMpcController;
        use crate::mpc::TerminalCost;
        for (kind, episodes) in [(ScenarioKind::Reach, 12), (ScenarioKind::Obstacle, 1)] {
            let (model, cfg, _) = quiet(kind);
            let mpc = Preset::builtin(kind).mpc;
            assert_eq!(mpc.terminal_cost, TerminalCost::Dare, "the shipped preset's default");
            let traces = run_episodes(&model, &cfg, &mut FixedMpcController::new(mpc.clone(), &model.params), episodes, 0).unwrap();
            let m = metrics("fixed-mpc", &traces, cfg.success_radius_m);
            assert_eq!((m.crashes, m.collisions), (0, 0), "{kind:?}: {m:?}");
            assert!(m.settle_tilt_swing_max_rad <= 5e-3, "{kind:?}: last-second tilt swing {:.4} rad", m.settle_tilt_swing_max_rad);
            assert!(m.settle_pos_err_peak_max_m <= 2e-3, "{kind:?}: last-second position error {:.4} m", m.settle_pos_err_peak_max_m);
            let diagonal = crate::mpc::MpcConfig { terminal_cost: TerminalCost::Diagonal, ..mpc };
            let traces = run_episodes(&model, &cfg, &mut FixedMpcController::new(diagonal, &model.params), episodes, 0).unwrap();
            let swing = traces.iter().filter_map(EpisodeTrace::settling).map(|s| s.tilt_swing_rad).fold(0.0, f64::max);
            assert!(!(swing <= 0.02), "{kind:?}: the diagonal terminal cost settled too (swing {swing:.4} rad)");
        }
    }

    #[test]
    fn settling_measures_the_last_second_and_skips_early_ends() {
        let (model, cfg, _) = quiet(ScenarioKind::Reach);
        let mut t = run_episodes(&model, &cfg, &mut HoverController, 1, 2).unwrap().remove(0);
        // Tilt the last state only: the swing is that tilt, the peak error the last one.
        let n = t.states.len();
        t.states[n - 1].q = crate::quadrotor::quat_exp(&Vector3::new(0.1, 0.0, 0.0)) * t.states[n - 1].q;
        t.states[n - 1].p += Vector3::new(0.0, 0.0, 0.3);
        let s = t.settling().unwrap();
        assert!((s.tilt_swing_rad - 0.1).abs() < 1e-9 && (s.tilt_peak_rad - 0.1).abs() < 1e-9, "{s:?}");
        let errs = t.position_errors();
        assert!((s.pos_err_peak_m - errs[n - 1].max(errs[n - 2])).abs() < 1e-12, "{s:?}");
        // A state just outside the window does not count.
        t.states[n - 1] = t.states[n - 2];
        let before = n - 1 - (SETTLE_WINDOW_S / t.dt_s).round() as usize - 1;
        t.states[before].q = crate::quadrotor::quat_exp(&Vector3::new(0.5, 0.0, 0.0)) * t.states[before].q;
        assert!(t.settling().unwrap().tilt_swing_rad < 1e-9);
        t.termination = Some(Termination::Tilt);
        assert_eq!(t.settling(), None);
    }

    #[test]
    fn hover_does_not_move_without_noise_and_metrics_count_it() {
        let (model, cfg, _) = quiet(ScenarioKind::Reach);
        let traces = run_episodes(&model, &cfg, &mut HoverController, 4, 2).unwrap();
        for t in &traces {
            let d = (t.states.last().unwrap().p - t.states[0].p).norm();
            assert!(d < 1e-9, "hover moved {d}");
        }
        let m = metrics("hover", &traces, cfg.success_radius_m);
        assert_eq!(m.crashes + m.collisions, 0);
        let (mean, _) = mean_std(&traces.iter().map(|t| t.position_errors()[0]).collect::<Vec<_>>());
        assert!((m.final_pos_err_mean_m - mean).abs() < 1e-9);
    }

    #[test]
    fn bundle_spread_is_zero_for_copies_and_half_the_offset_for_two() {
        let (model, cfg, mut pd) = quiet(ScenarioKind::Reach);
        let t = run_episodes(&model, &cfg, &mut pd, 1, 0).unwrap().remove(0);
        assert!(bundle_spread(&[t.clone(), t.clone(), t.clone()]).iter().all(|s| s.abs() < 1e-12), "copies spread (beyond the rounding of their mean)");
        let mut moved = t.clone();
        let d = Vector3::new(0.3, -0.4, 0.0);
        moved.states.iter_mut().for_each(|x| x.p += d);
        moved.states.truncate(5);
        let s = bundle_spread(&[t.clone(), moved]);
        assert_eq!(s.len(), t.states.len());
        assert!(s[..5].iter().all(|v| (v - 0.25).abs() < 1e-12), "{:?}", &s[..5]);
        assert!(s[5..].iter().all(|v| v.is_nan()), "after the short rollout ends only one is left");
    }

    #[test]
    fn trajectories_csv_has_one_row_per_state() {
        let (model, cfg, mut pd) = quiet(ScenarioKind::Reach);
        let traces = run_episodes(&model, &cfg, &mut pd, 2, 0).unwrap();
        let dir = crate::tempfile::tempdir().unwrap();
        let path = dir.path().join("t.csv");
        write_trajectories_csv(&path, &traces, 0.02).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let rows: Vec<&str> = text.lines().collect();
        assert_eq!(rows.len(), 1 + traces.iter().map(|t| t.states.len()).sum::<usize>());
        let ncol = rows[0].split(',').count();
        assert!(rows.iter().all(|r| r.split(',').count() == ncol));
    }
}
