//! Load a shipped checkpoint and fly it: the policy (network + MPC) as a controller on the
//! batched simulator, evaluation metrics with 95 % intervals.
//!
//! ```text
//! cargo run --release --example load_checkpoint [checkpoint = checkpoints/stac-reach-cpu] [episodes = 20]
//! ```

use std::path::PathBuf;

use stac_mpc::device::{DeviceChoice, init_device};
use stac_mpc::eval::{metrics, metrics_table, run_episodes};
use stac_mpc::ppo::checkpoint::load_policy;
use stac_mpc::quadrotor::Quadrotor;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let path = PathBuf::from(args.next().unwrap_or_else(|| "checkpoints/stac-reach-cpu".into()));
    let episodes: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(20);
    // Any device works; a checkpoint written on one loads on the others.
    let device = init_device(DeviceChoice::Ndarray)?;
    let (mut policy, preset, meta) = load_policy(&path, &device, "policy")?;
    println!("{}: {} after {} iterations ({} parameters)", path.display(), meta.variant, meta.iteration, meta.parameters);
    let model = Quadrotor::new(preset.quadrotor.clone())?;
    // The scenario it was trained for, at its noise, in its loop; seed 7 for the starts.
    let traces = run_episodes(&model, &preset.scenario, &mut policy, episodes, 7)?;
    print!("{}", metrics_table(&[metrics("policy", &traces, preset.scenario.success_radius_m)]));
    Ok(())
}
