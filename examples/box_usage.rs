//! How often the quadrotor's MPC commands an input outside the vehicle's box, at the SQP
//! iteration count the presets use (one): the fixed-weight MPC and shipped checkpoints, on
//! `reach` and `obstacle`, from the training and the evaluation resets, under each preset's
//! noise and disturbance. The environment clamps what leaves the box (the flown input), so
//! where the MPC commanded beyond it, the gradient PPO follows is that of an input that was
//! not flown; this counts those steps.
//!
//! ```text
//! cargo run --release --example box_usage [episodes = 20]
//! ```
//!
//! Measured 2026-12-25 (20 episodes per row, seed 11): the share of commands outside the box
//! is 6–10 % on `reach` (fixed-mpc and `stac-reach-cpu`) and 22–31 % on `obstacle`
//! (fixed-mpc, `stac-obstacle-cpu`, `vanilla-obstacle-cpu`, `stac-obstacle-paper`), the
//! commanded thrust up to 288 N beyond its 25 N bound. Commands are counted for every
//! environment at every step of the batch, 20 × 200 per row.
//!
//! A command counts as outside when any of its four inputs is beyond its bound by more
//! than 1e-9 (thrust in [f_min, f_max], each torque in ±τ_max).

use std::path::Path;

use stac_mpc::control::{Controller, FixedMpcController};
use stac_mpc::device::{DeviceChoice, init_device};
use stac_mpc::env::{BatchEnv, ResetMode};
use stac_mpc::eval::run_episodes_with;
use stac_mpc::ppo::checkpoint::load_policy;
use stac_mpc::preset::Preset;
use stac_mpc::quadrotor::{Input, Quadrotor, QuadrotorParams};

/// A controller that counts its inner controller's commands outside the input box.
struct Counting<'a> {
    inner: &'a mut dyn Controller,
    params: QuadrotorParams,
    commands: usize,
    outside: usize,
    worst_thrust_n: f64,
}

impl Controller for Counting<'_> {
    fn name(&self) -> &str {
        self.inner.name()
    }

    fn act(&mut self, env: &BatchEnv, out: &mut [Input]) {
        self.inner.act(env, out);
        let (lo, hi) = (self.params.input_min(), self.params.input_max());
        for u in out.iter() {
            self.commands += 1;
            let beyond = (0..4).map(|k| (u[k] - hi[k]).max(lo[k] - u[k]).max(0.0)).fold(0.0, f64::max);
            if beyond > 1e-9 {
                self.outside += 1;
            }
            self.worst_thrust_n = self.worst_thrust_n.max((u[0] - hi[0]).max(lo[0] - u[0]));
        }
    }
}

fn main() -> anyhow::Result<()> {
    let episodes: usize = std::env::args().nth(1).map(|a| a.parse()).transpose()?.unwrap_or(20);
    let device = init_device(DeviceChoice::Ndarray)?;
    println!("{episodes} episodes per row, one SQP iteration (the presets'), each preset's noise and disturbance\n");
    println!("| controller | scenario | resets | commands | outside the box | share | worst thrust beyond its bound [N] |");
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    let rows: [(&str, Option<&str>, &str); 6] = [
        ("fixed-mpc", None, "model/reach.toml"),
        ("fixed-mpc", None, "model/obstacle.toml"),
        ("stac-reach-cpu", Some("checkpoints/stac-reach-cpu"), ""),
        ("stac-obstacle-cpu", Some("checkpoints/stac-obstacle-cpu"), ""),
        ("vanilla-obstacle-cpu", Some("checkpoints/vanilla-obstacle-cpu"), ""),
        ("stac-obstacle-paper", Some("checkpoints/stac-obstacle-paper"), ""),
    ];
    for (label, checkpoint, preset_path) in rows {
        for resets in [ResetMode::Train, ResetMode::Eval] {
            let (mut inner, preset): (Box<dyn Controller>, Preset) = match checkpoint {
                Some(c) => {
                    let (policy, preset, _) = load_policy(Path::new(c), &device, label)?;
                    (Box::new(policy), preset)
                }
                None => {
                    let preset = Preset::load(Path::new(preset_path))?;
                    (Box::new(FixedMpcController::new(preset.mpc.clone(), &preset.quadrotor)), preset)
                }
            };
            let model = Quadrotor::new(preset.quadrotor.clone())?;
            let mut counting = Counting { inner: inner.as_mut(), params: preset.quadrotor.clone(), commands: 0, outside: 0, worst_thrust_n: 0.0 };
            run_episodes_with(&model, &preset.scenario, &mut counting, episodes, 11, resets, &mut || {})?;
            println!(
                "| {label} | {:?} | {resets:?} | {} | {} | {:.1} % | {:.2} |",
                preset.scenario.kind,
                counting.commands,
                counting.outside,
                100.0 * counting.outside as f64 / counting.commands.max(1) as f64,
                counting.worst_thrust_n.max(0.0)
            );
        }
    }
    Ok(())
}
