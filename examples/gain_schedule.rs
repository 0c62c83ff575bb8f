//! How far the cost weights alone can take the final error: the fixed MPC with
//! its position weights scaled by `k` wherever the plant is within `radius` of the target,
//! and the preset's weights elsewhere. The scaling goes through the network's own
//! parameterisation (raw outputs, Q = q_floor + q_scale softplus(raw); the DARE terminal
//! term stays the preset's), so it is a schedule a policy could output; it reads the
//! plant state's distance (`source = plant`), which a policy only sees through the noisy
//! history, so it is an upper bound on what such a schedule buys; `source = window` reads
//! instead the distance of the mean observed position over the network's window (the last
//! `history_len` noisy observations), information a policy has.
//!
//! ```text
//! cargo run --release --example gain_schedule [preset = model/obstacle.toml] [k = 10] [radius_m = 0.3] [episodes = 300] [seed = 2029] [source = plant|window]
//! ```
//!
//! Prints the final position error and the return (mean, 95 % interval), crashes and collisions, with the
//! schedule and without it (k = 1), on the same episodes.

use std::path::Path;

use rayon::prelude::*;
use stac_mpc::control::Controller;
use stac_mpc::env::{BatchEnv, Termination};
use stac_mpc::eval::stats::mean_interval;
use stac_mpc::eval::{metrics, run_episodes};
use stac_mpc::mpc::MpcConfig;
use stac_mpc::mpc::{Reference, VecW, flat_weights};

/// The per-stage weights flat, as an MPC instance takes them.
fn flat((q, p): (Vec<VecW>, Vec<VecW>)) -> (Vec<f64>, Vec<f64>) {
    (flat_weights(&q), flat_weights(&p))
}
use stac_mpc::mpc::{MpcInstance, SqpOptions, solve};
use stac_mpc::preset::Preset;
use stac_mpc::quadrotor::{Input, Quadrotor};

/// The fixed MPC with the position weights scaled near the target.
struct Scheduled {
    cfg: MpcConfig,
    opts: SqpOptions,
    base: (Vec<f64>, Vec<f64>),
    stiff: (Vec<f64>, Vec<f64>),
    radius_m: f64,
    /// `Some(L)`: schedule on the mean of the last L observed positions, else on the plant's.
    window: Option<usize>,
    /// Each environment's last observed positions (`window` only).
    seen: Vec<std::collections::VecDeque<nalgebra::Vector3<f64>>>,
}

impl Scheduled {
    fn new(cfg: MpcConfig, u_h: &Input, k: f64, radius_m: f64, window: Option<usize>) -> Self {
        let t = cfg.horizon;
        let zeros = vec![VecW::zeros(); t + 1];
        // raw with q_floor + q_scale softplus(raw) = k q0 (k ≥ 1 is checked in main).
        let raw_pos = cfg.raw_for_q_multiple(k).expect("k ≥ 1 lies above the floor");
        let raw: Vec<VecW> = (0..=t).map(|_| VecW::from_fn(|j, _| if j < 3 { raw_pos } else { 0.0 })).collect();
        Self { opts: cfg.sqp_options(), base: flat(cfg.parameterise(&zeros, &zeros, u_h)), stiff: flat(cfg.parameterise(&raw, &zeros, u_h)), cfg, radius_m, window, seen: Vec::new() }
    }
}

impl Controller for Scheduled {
    fn name(&self) -> &str {
        "scheduled-mpc"
    }

    fn act(&mut self, env: &BatchEnv, out: &mut [Input]) {
        let params = &env.model().params;
        let n = out.len();
        let near: Vec<bool> = match self.window {
            None => (0..n).map(|i| (env.controller_state(i).p - env.target(i).p).norm() <= self.radius_m).collect(),
            Some(len) => {
                self.seen.resize_with(n, Default::default);
                (0..n)
                    .map(|i| {
                        let w = &mut self.seen[i];
                        if env.episode_step(i) == 0 {
                            w.clear();
                        }
                        w.push_back(env.observed(i).p);
                        if w.len() > len {
                            w.pop_front();
                        }
                        let mean = w.iter().sum::<nalgebra::Vector3<f64>>() / w.len() as f64;
                        (mean - env.target(i).p).norm() <= self.radius_m
                    })
                    .collect()
            }
        };
        let solved: Vec<Input> = (0..out.len())
            .into_par_iter()
            .map(|i| {
                let x0 = *env.controller_state(i);
                let target = env.target(i);
                let (q, p) = if near[i] { &self.stiff } else { &self.base };
                let soft = self.cfg.soft_constraints(params, env.obstacle(i).into_iter().map(stac_mpc::mpc::SphereConstraint::from).collect());
                let inst = MpcInstance { x0, reference: Reference { p: target.p, q_d: target.q_d }, q, p, soft: &soft, warm_start: None };
                solve(env.model(), &self.opts, &inst).u0
            })
            .collect();
        out.copy_from_slice(&solved);
    }
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let preset_path = args.next().unwrap_or_else(|| "model/obstacle.toml".into());
    let k: f64 = args.next().map_or(Ok(10.0), |s| s.parse())?;
    let radius_m: f64 = args.next().map_or(Ok(0.3), |s| s.parse())?;
    let episodes: usize = args.next().map_or(Ok(300), |s| s.parse())?;
    let seed: u64 = args.next().map_or(Ok(2029), |s| s.parse())?;
    let window = match args.next().as_deref() {
        None | Some("plant") => false,
        Some("window") => true,
        Some(other) => anyhow::bail!("source must be `plant` or `window`, not `{other}`"),
    };
    anyhow::ensure!(k >= 1.0 && radius_m >= 0.0, "k must be at least 1 and the radius non-negative");
    let preset = Preset::load(Path::new(&preset_path))?;
    let model = Quadrotor::new(preset.quadrotor.clone())?;
    let u_h = model.params.hover_input();
    for (label, kk) in [("fixed-mpc (k = 1)", 1.0), ("scheduled", k)] {
        let mut c = Scheduled::new(preset.mpc.clone(), &u_h, kk, radius_m, window.then_some(preset.scenario.history_len));
        let traces = run_episodes(&model, &preset.scenario, &mut c, episodes, seed)?;
        let m = metrics(label, &traces, preset.scenario.success_radius_m);
        let collisions = traces.iter().filter(|t| t.termination == Some(Termination::Collision)).count();
        let crashes = traces.iter().filter(|t| t.termination.is_some()).count();
        let returns: Vec<f64> = traces.iter().map(|t| t.rewards.iter().sum()).collect();
        let ret = mean_interval(&returns);
        println!(
            "{label:<20} k = {kk:<5} radius {radius_m} m ({}): final error {:.4} m [{:.4}, {:.4}], return {:.1} [{:.1}, {:.1}], terminated {crashes}/{episodes} (collisions {collisions})",
            if window { "window" } else { "plant" },
            m.final_pos_err_mean_m, m.final_pos_err_ci_m.lo, m.final_pos_err_ci_m.hi, m.return_mean, ret.lo, ret.hi
        );
    }
    Ok(())
}
