//! `stac train`: the run directory, resume, the progress bar and the training loop's
//! report.


use super::*;

/// A one-line progress display on stderr when it is a terminal.
struct Progress {
    tty: bool,
}

impl Progress {
    fn new() -> Self {
        use std::io::IsTerminal;
        Self { tty: std::io::stderr().is_terminal() }
    }

    /// Ends a progress line left open (before an error message).
    fn end_line(&self) {
        if self.tty {
            eprintln!();
        }
    }

    fn show(&self, iter: usize, total_iters: usize, phase: usize, done: usize, total: usize, started: std::time::Instant) {
        if !self.tty {
            return;
        }
        let width = 24;
        let filled = done * width / total.max(1);
        let bar: String = "█".repeat(filled) + &"░".repeat(width - filled);
        let rate = done as f64 / started.elapsed().as_secs_f64().max(1e-9);
        let what = if phase == 0 { "rollout" } else { "update " };
        let unit = if phase == 0 { "steps/s" } else { "minibatches/s" };
        eprint!("\r  iter {iter}/{total_iters} {what} {bar} {done}/{total} ({rate:.1} {unit})   ");
        if done == total {
            eprint!("\r{:100}\r", "");
        }
    }
}

pub(super) fn train(device: DeviceChoice, args: &TrainArgs) -> anyhow::Result<()> {
    use crate::ppo::run::{RunDir, RunInfo};
    use crate::ppo::train::Trainer;
    let plain = init_device(device)?;
    let (mut run, mut trainer) = match &args.resume {
        Some(dir) => {
            let (run, t, how) = RunDir::resume(dir, plain)?;
            match how {
                crate::ppo::run::Resumed::Checkpoint { iteration } => println!("stac train: resuming {} at iteration {iteration}", dir.display()),
                crate::ppo::run::Resumed::Afresh => println!("stac train: resuming {} from the start", dir.display()),
            }
            (run, t)
        }
        None => {
            let preset = Preset::load(&args.model)?.with_overrides(&args.overrides)?;
            let stem = args.model.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "model".into());
            let out = args.out.clone().unwrap_or_else(|| PathBuf::from(format!("runs/train-{stem}-seed{}", args.seed)));
            // Refuse an occupied directory before the (possibly large) trainer is built.
            RunDir::ensure_free(&out)?;
            let t = Trainer::new(preset, plain, args.seed)?;
            let info = RunInfo::now(args.model.display().to_string(), args.seed, &t.preset, &format!("{device:?}"));
            (RunDir::create(&out, &t, &info, &args.model.display().to_string())?, t)
        }
    };
    for note in run.take_notes() {
        println!("stac train: {note}");
    }
    let total = args.iterations.unwrap_or(trainer.cfg.iterations);
    let out = run.root().to_path_buf();
    let origin = run.origin().to_string();
    let cfg = trainer.cfg.clone();
    println!(
        "stac train: {} ({} parameters), scenario {} ({}), {} envs × {} steps, {} epochs × {} minibatches, regulariser coef {}, device {device:?}, output {}",
        origin,
        burn::module::Module::num_params(&trainer.net),
        trainer.preset.scenario.kind.name(),
        trainer.preset.scenario.mpc_state.describe(),
        cfg.n_envs,
        cfg.rollout_steps,
        cfg.epochs,
        cfg.minibatches,
        trainer.preset.stability.coef,
        out.display()
    );
    let progress = Progress::new();
    let samples = (cfg.n_envs * cfg.rollout_steps) as f64;
    run.train_to(
        &mut trainer,
        total,
        &mut |it, phase, done, n, started| progress.show(it, total, phase, done, n, started),
        &mut |m| {
            println!(
                "iter {:>4}/{total}  return {:>8.2} ({} ep, success {:.2}, crash {:.2}, collision {:.2})  reward/step {:.3}  pl {:+.4} vl {:.4} kl {:.4} clip {:.3} lr {:.1e} ev {:+.2}  reg {:.3e} s_min {:.3e} ppo share {:.2}  σ {:.3}  rollout {:.1}s ({:.0} steps/s) update {:.1}s ({:.0} samples/s)",
                m.iteration,
                m.episode_return,
                m.episodes,
                m.success_rate,
                m.crash_rate(),
                m.collision_rate,
                m.reward_per_step,
                m.policy_loss,
                m.value_loss,
                m.approx_kl,
                m.clip_fraction,
                m.learning_rate,
                m.explained_variance,
                m.regulariser,
                m.margin_min,
                m.ppo_share,
                m.action_std,
                m.rollout_s,
                samples / m.rollout_s,
                m.update_s,
                samples * cfg.epochs as f64 / m.update_s,
            )
        },
    )
    .inspect_err(|_| progress.end_line())?;
    let metrics_path = run.metrics_path();
    let dist = crate::dist::Dist::current();
    if dist.is_parallel() {
        let (s, bytes) = crate::dist::collective_totals();
        let wall = STARTED.get().map_or(f64::NAN, |t| t.elapsed().as_secs_f64());
        println!(
            "stac train: {} MPI processes; rank 0 spent {s:.2} s of {wall:.1} s ({:.1} %) in collective calls (waits for the other ranks included), giving {:.1} MB",
            dist.size,
            100.0 * s / wall,
            bytes as f64 / 1e6
        );
    }
    println!("wrote {}, {}, {}", metrics_path.display(), out.join("learning.png").display(), out.join("checkpoint").display());
    Ok(())
}
