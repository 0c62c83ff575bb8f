//! The `stac` command line. Every option is documented here; these doc comments are
//! the `--help` text.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;

use crate::bench::{bench_backends, bench_env, bench_mpc};
use crate::control::{Controller, FixedMpcController, HoverController, PdController};
use crate::device::{DeviceChoice, init_device};
use crate::env::{MpcState, ResetMode, ScenarioKind};
use crate::eval::plot::{PolicyTraces, plot_episodes};
use crate::eval::{metrics, metrics_table, run_episodes_with, write_trajectories_csv};
use crate::io::write_atomic;
use crate::preset::Preset;
use crate::quadrotor::Quadrotor;

mod args;
mod train;
pub use args::*;
use train::train;

static STARTED: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();

/// Prints how long after the start of the process the first step of `what` finished.
fn first_step_line(what: &str) -> impl FnMut() + '_ {
    move || {
        if let Some(t0) = STARTED.get() {
            println!("{what}: first step done {:.0} ms after start", t0.elapsed().as_secs_f64() * 1e3);
        }
    }
}

/// Parses the command line and runs it.
pub fn run() -> anyhow::Result<()> {
    STARTED.get_or_init(std::time::Instant::now);
    let cli = Cli::parse();
    let dist = crate::dist::Dist::current();
    if dist.is_parallel() && !matches!(cli.command, Command::Train(_)) {
        anyhow::bail!("only `stac train` runs as several MPI processes ({} were started): run this command as one process", dist.size);
    }
    match &cli.command {
        Command::Fly(args) => fly(cli.device, args),
        Command::Certify(args) => certify(cli.device, args),
        Command::Train(args) => train(cli.device, args),
        Command::Eval(args) => eval(cli.device, args),
        Command::Reproduce(args) => {
            let opts = crate::reproduce::Options {
                out: args.out.clone(),
                seeds: args.seeds,
                iterations: args.iterations,
                episodes: args.episodes,
                eval_seed: args.eval_seed,
                scenarios: args.scenarios.clone(),
                policies: args.policies.clone(),
                loops: args.loops.clone(),
                size: args.size,
                overrides: args.overrides.clone(),
            };
            let device = init_device(cli.device)?;
            let started = std::time::Instant::now();
            let report = crate::reproduce::reproduce(&opts, &device, &mut |line| println!("stac reproduce: {line}"))?;
            print!("{}", crate::reproduce::results_markdown(&report, &opts));
            println!(
                "stac reproduce: done in {:.1} min; wrote {}, {}",
                started.elapsed().as_secs_f64() / 60.0,
                args.out.join("results.md").display(),
                args.out.join("results.json").display()
            );
            Ok(())
        }
        Command::Bench(BenchCommand::Env(args)) => {
            let preset = Preset::builtin(args.scenario);
            let model = Quadrotor::new(preset.quadrotor)?;
            anyhow::ensure!(args.envs > 0 && args.steps > 0, "--envs and --steps must be at least 1");
            crate::budget::environments(args.envs, preset.scenario.history_len).check()?;
            let b = bench_env(&model, &preset.scenario, args.envs, args.steps, args.seed)?;
            println!(
                "bench env: scenario {}, {} envs × {} steps, {} rayon threads",
                args.scenario.name(),
                b.envs,
                b.steps,
                rayon::current_num_threads()
            );
            println!("  step only            {:>12.0} env-steps/s", b.step_only_per_s);
            println!("  step + [N,L,17] hist {:>12.0} env-steps/s", b.step_and_history_per_s);
            Ok(())
        }
        Command::Bench(BenchCommand::Mpc(args)) => {
            anyhow::ensure!(
                args.batch > 0 && !args.iterations.is_empty() && args.iterations.iter().all(|k| *k > 0),
                "--batch and every --iterations count must be at least 1"
            );
            let preset = Preset::builtin(ScenarioKind::Reach);
            crate::budget::mpc_batch(args.batch, preset.mpc.horizon + 1).check()?;
            let model = Quadrotor::new(preset.quadrotor)?;
            let mut cfg = preset.mpc.clone();
            cfg.solver = args.solver.into();
            cfg.pcg_max_iters = args.pcg_iters;
            cfg.terminal_cost = args.terminal_cost.map_or(cfg.terminal_cost, Into::into);
            let device = init_device(cli.device)?;
            println!(
                "bench mpc: batch {}, T = {}, {:?} LQ solver, {:?} terminal cost, device {}, {} rayon threads, mean of {} batches",
                args.batch,
                cfg.horizon,
                cfg.solver,
                cfg.terminal_cost,
                cli.device.name(),
                rayon::current_num_threads(),
                args.reps
            );
            println!(
                "  {:>3}  {:>9} {:>9} {:>9}  {:>9} {:>9}  {:>9} {:>9} {:>9}  {:>17}",
                "K", "host fwd", "fwd+bwd", "+∂/∂x̃", "bwd only", "+∂/∂x̃", "op fwd", "op f+b", "op +∂/∂x̃", "paths unr/fp/zero"
            );
            for &k in &args.iterations {
                cfg.iterations = k;
                let b = bench_mpc(&model, &cfg, &device, args.batch, args.reps)?;
                println!(
                    "  {:>3}  {:>9.0} {:>9.0} {:>9.0}  {:>9.0} {:>9.0}  {:>9.0} {:>9.0} {:>9.0}  {:>17}",
                    k,
                    b.host_forward_per_s,
                    b.host_forward_backward_per_s,
                    b.host_forward_backward_x0_per_s,
                    b.host_backward_per_s,
                    b.host_backward_x0_per_s,
                    b.op_forward_per_s,
                    b.op_forward_backward_per_s,
                    b.op_forward_backward_x0_per_s,
                    format!("{}/{}/{}", b.paths.unrolled, b.paths.fixed_point, b.paths.zero)
                );
                if b.mean_pcg_residual.is_finite() {
                    println!("       mean PCG relative residual {:.2e}", b.mean_pcg_residual);
                }
            }
            println!("  (solves/s; fwd+bwd and bwd only: the lean solutions of a Q, P backward (the op's under autodiff), +∂/∂x̃: whole ones; op: the Burn op on --device; paths: gradient path per problem)");
            Ok(())
        }
        Command::Bench(BenchCommand::Train(args)) => {
            anyhow::ensure!(args.steps > 0 && args.minibatches > 0, "--steps and --minibatches must be at least 1");
            let preset = Preset::load(&args.model)?;
            // The timed rollout holds --steps steps of every environment.
            let mut timed = preset.clone();
            timed.ppo.rollout_steps = timed.ppo.rollout_steps.max(args.steps);
            crate::budget::training(&timed).check()?;
            let device = init_device(cli.device)?;
            let mut trainer = crate::ppo::train::Trainer::new(preset, device, args.seed)?;
            // One untimed step warms the allocator and the backend.
            trainer.bench(1, 1)?;
            let b = trainer.bench(args.steps, args.minibatches)?;
            println!(
                "bench train: {} on {:?}, {} envs, {} rayon threads",
                args.model.display(),
                cli.device,
                trainer.cfg.n_envs,
                rayon::current_num_threads()
            );
            println!(
                "  rollout  {:>10.0} env-steps/s  ({} steps of {} envs, {} parallel chunks)",
                b.rollout_steps_per_s,
                b.steps,
                trainer.cfg.n_envs,
                trainer.cfg.rollout_chunks.min(trainer.cfg.n_envs)
            );
            println!(
                "  update   {:>10.0} samples/s    ({} minibatches of {} samples in {} parallel chunks: forward, MPC, IFT backward, Adam)",
                b.update_samples_per_s,
                b.minibatches,
                b.minibatch,
                trainer.cfg.minibatch_chunks(b.minibatch)
            );
            let c = &trainer.cfg;
            let samples = (c.n_envs * c.rollout_steps) as f64;
            println!(
                "  ⇒ one iteration ≈ {:.1} s rollout + {:.1} s update ({} epochs × {} samples)",
                samples / b.rollout_steps_per_s,
                samples * c.epochs as f64 / b.update_samples_per_s,
                c.epochs,
                samples
            );
            if let Some(peak) = crate::budget::peak_resident() {
                println!("  peak resident memory {} (the whole process: trainer, rollout buffers, this minibatch's tape)", crate::budget::human(peak));
            }
            Ok(())
        }
        Command::Bench(BenchCommand::Backends(args)) => {
            // The CPU backends this binary was built with (Flex is the `flex` feature).
            let mut choices: Vec<DeviceChoice> = DeviceChoice::built().into_iter().filter(|c| *c != DeviceChoice::Wgpu).collect();
            if args.wgpu {
                choices.push(DeviceChoice::Wgpu);
            }
            anyhow::ensure!(args.batch.iter().all(|b| *b > 0) && args.iters > 0, "--batch and --iters must be at least 1");
            for b in &args.batch {
                let mut e = crate::budget::Estimate::new(format!("an MLP batch of {b}"), "lower --batch");
                e.add("activations and gradients", *b as f64, (187.0 + 256.0 + 256.0 + 64.0) * 4.0 * 16.0).check()?;
            }
            println!("bench backends: MLP 187→256→256→64 tanh, forward + backward, best of {} × {} passes", args.reps, args.iters);
            for (batch, rows) in bench_backends(&choices, &args.batch, args.iters, args.reps) {
                println!("  batch {batch}");
                for r in rows {
                    match r.passes_per_s {
                        Ok(p) => println!("    {:<8} {:>10.1} passes/s", r.device.name(), p),
                        Err(e) => println!("    {:<8} unavailable: {}", r.device.name(), e.lines().next().unwrap_or("")),
                    }
                }
            }
            Ok(())
        }
    }
}

/// `--noise X` / `--disturbance X`: every component's bound set to X (in [0, 1e6]).
fn override_noise(cfg: &mut crate::env::ScenarioConfig, noise: Option<f64>, disturbance: Option<f64>) -> anyhow::Result<()> {
    for (name, v) in [("--noise", noise), ("--disturbance", disturbance)] {
        if let Some(x) = v {
            let max = crate::env::ScenarioConfig::MAX_BOUND;
            anyhow::ensure!((0.0..=max).contains(&x), "{name} must be a number in [0, {max:e}], got {x:e}");
        }
    }
    if let Some(x) = noise {
        cfg.set_noise(x);
    }
    if let Some(x) = disturbance {
        cfg.set_disturbance(x);
    }
    Ok(())
}

/// The preset's scenario, or the default one of `kind` with the preset's history length
/// (the network's input length) when `--scenario` asks for another kind.
fn scenario_of_kind(preset: &Preset, kind: ScenarioKind) -> crate::env::ScenarioConfig {
    if preset.scenario.kind == kind {
        return preset.scenario.clone();
    }
    let mut c = crate::env::ScenarioConfig::for_kind(kind);
    c.history_len = preset.scenario.history_len;
    c.mpc_state = preset.scenario.mpc_state;
    c
}

/// The top-level fields in which two serialisable sections named `section` differ
/// (`mpc.obstacle_weight`).
fn differing_fields<T: serde::Serialize>(section: &str, a: &T, b: &T) -> Vec<String> {
    match (toml::Value::try_from(a), toml::Value::try_from(b)) {
        (Ok(toml::Value::Table(x)), Ok(toml::Value::Table(y))) => {
            x.keys().chain(y.keys().filter(|k| !x.contains_key(*k))).filter(|k| x.get(*k) != y.get(*k)).map(|k| format!("{section}.{k}")).collect()
        }
        _ => vec!["(unreadable)".to_string()],
    }
}

/// How a progress line names a reset distribution.
fn starts_name(starts: ResetMode) -> &'static str {
    match starts {
        ResetMode::Train => "training",
        ResetMode::Eval => "evaluation",
    }
}

fn fly(device: DeviceChoice, args: &FlyArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.episodes > 0, "--episodes must be at least 1");
    // Validate the device choice even though the classical controllers do not use it,
    // so a bad --device fails the same way in every subcommand.
    init_device(device)?;
    let (preset, origin) = match &args.preset {
        Some(path) => (Preset::load(path)?, path.display().to_string()),
        None => (Preset::builtin(args.scenario), format!("model/{}.toml (built in)", args.scenario.name())),
    };
    let mut cfg = preset.scenario.clone();
    override_noise(&mut cfg, args.flight.noise, args.flight.disturbance)?;
    args.flight.starts.apply(&mut cfg);
    if let Some(m) = args.flight.mpc_state {
        cfg.mpc_state = m;
    }
    let stages = if args.controller == FlyController::FixedMpc { preset.mpc.horizon + 1 } else { 0 };
    crate::budget::episodes(args.episodes, cfg.episode_steps, cfg.history_len, stages).check()?;
    let model = Quadrotor::new(preset.quadrotor.clone())?;
    let mut controller: Box<dyn Controller> = match args.controller {
        FlyController::Pd => Box::new(PdController { gains: preset.pd.clone() }),
        FlyController::Hover => Box::new(HoverController),
        FlyController::FixedMpc => Box::new(FixedMpcController::new(preset.mpc.clone(), &preset.quadrotor)),
    };
    let name = controller.name().to_string();
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from(format!("runs/fly-{}-{}", cfg.kind.name(), name)));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create output directory {}", out.display()))?;

    let noise_max = cfg.noise.iter().cloned().fold(0.0, f64::max);
    let dist_max = cfg.disturbance.iter().cloned().fold(0.0, f64::max);
    println!(
        "stac fly: scenario {}, controller {}, {} episodes, seed {}, noise ≤ {}, disturbance ≤ {}, {} (preset {})",
        cfg.kind.name(),
        name,
        args.episodes,
        args.flight.seed,
        noise_max,
        dist_max,
        cfg.mpc_state.describe(),
        origin
    );
    let traces = run_episodes_with(&model, &cfg, controller.as_mut(), args.episodes, args.flight.seed, args.flight.starts.mode, &mut first_step_line("stac fly"))?;
    let m = metrics(&name, &traces, cfg.success_radius_m);
    print!("{}", metrics_table(std::slice::from_ref(&m)));
    if let Some(line) = controller.summary() {
        println!("{line}");
    }

    let csv = out.join("trajectories.csv");
    write_trajectories_csv(&csv, &traces, model.params.dt_s)?;
    let json = out.join("metrics.json");
    let record = serde_json::json!({
        "scenario": cfg.kind.name(),
        "seed": args.flight.seed,
        "mpc_state": cfg.mpc_state.name(),
        "starts": args.flight.starts.mode,
        "noise": cfg.noise,
        "disturbance": cfg.disturbance,
        "preset": origin,
        "metrics": m,
    });
    write_atomic(&json, serde_json::to_string_pretty(&record)?.as_bytes())?;
    let png = out.join("fly.png");
    let title = format!(
        "{} — {} — noise {noise_max}, disturbance {dist_max}, {}, {} episodes",
        cfg.kind.name(),
        name,
        cfg.mpc_state.describe(),
        args.episodes
    );
    plot_episodes(&png, &title, &[PolicyTraces { label: &name, traces: &traces }], model.params.dt_s)?;
    for p in [&csv, &json, &png] {
        println!("wrote {}", p.display());
    }
    Ok(())
}

fn certify(device: DeviceChoice, args: &CertifyArgs) -> anyhow::Result<()> {
    use crate::nets::policy::NetPolicy;
    use crate::nets::ActorCriticConfig;
    use crate::stability::certify::{CertifyOptions, certify, format_report};
    let device = init_device(device)?;
    // The checkpoint first: without --model its own preset is the one to certify with.
    let loaded = args.checkpoint.as_ref().map(|path| crate::ppo::checkpoint::load_policy(path, &device, "net").map(|l| (path, l))).transpose()?;
    let (base, model_name) = match (&args.model, &loaded) {
        (Some(m), _) => (Preset::load(m)?, m.display().to_string()),
        (None, Some((path, (_, ck_preset, _)))) => (ck_preset.clone(), format!("{}'s preset", path.display())),
        (None, None) => (Preset::load(std::path::Path::new("model/stac.toml"))?, "model/stac.toml".to_string()),
    };
    let mut preset = base.with_overrides(&args.overrides)?;
    let net_cfg = preset.net.clone().with_context(|| format!("{model_name} has no [net] section: there is no network to certify (fixed-mpc has none)"))?;
    if let Some(kind) = args.scenario {
        preset.scenario = scenario_of_kind(&preset, kind);
    }
    if let Some(m) = args.mpc_state {
        preset.scenario.mpc_state = m;
    }
    crate::budget::network(&net_cfg, preset.scenario.history_len, preset.mpc.horizon).check()?;
    crate::budget::certify(args.samples, args.snapshots, args.pairs, preset.scenario.history_len, net_cfg.d_model, preset.mpc.horizon + 1).check()?;
    let model = Quadrotor::new(preset.quadrotor.clone())?;
    let shapes = ActorCriticConfig::from_net(&net_cfg, preset.scenario.history_len, preset.mpc.horizon);
    let (mut policy, weights) = match loaded {
        Some((path, (mut policy, ck_preset, _))) => {
            anyhow::ensure!(
                ck_preset.net == preset.net,
                "{} was trained with another [net] than {}: certify it with --model set to the checkpoint's preset.toml",
                path.display(),
                model_name
            );
            if ck_preset.mpc != preset.mpc {
                // The network's raw outputs are one [32] row per stage of its training horizon:
                // another horizon is another network.
                anyhow::ensure!(
                    ck_preset.mpc.horizon == preset.mpc.horizon,
                    "{} was trained for an MPC horizon of {} (its network outputs cost weights for {} stages); {} asks for {}: \
                     certify it with the [mpc] it was trained with (--model set to its run's config.toml, without --set mpc.horizon)",
                    path.display(),
                    ck_preset.mpc.horizon,
                    ck_preset.mpc.horizon + 1,
                    model_name,
                    preset.mpc.horizon
                );
                println!(
                    "note: certifying the network of {} with the [mpc] of {} (it differs from the one it was trained with in {}): \
                     the MPC and the map from the network's outputs to Q, P are both {}'s; for the trained policy pass --model with the checkpoint's config.toml",
                    path.display(),
                    model_name,
                    differing_fields("mpc", &preset.mpc, &ck_preset.mpc).join(", "),
                    model_name
                );
            }
            // One consistent policy: the MPC it flies with and the cost map that feeds it.
            policy.cost = crate::nets::CostParameterisation::new(&preset.mpc, &model.params);
            policy.mpc = preset.mpc.clone();
            (policy, path.display().to_string())
        }
        None => {
            let net = shapes.init_seeded(&device, args.seed);
            (NetPolicy::new(net, device, preset.mpc.clone(), &model.params, "net"), format!("initial weights, seed {}", args.seed))
        }
    };
    let opts = CertifyOptions { samples: args.samples, steps: args.steps, snapshots: args.snapshots, pairs: args.pairs, seed: args.seed, multistep: args.multistep, multistep_from: args.multistep_from };
    let name = format!("{} ({weights}; scenario {}, mpc_state = {})", model_name, preset.scenario.kind.name(), preset.scenario.mpc_state.name());
    eprintln!("stac certify: sampling {} states along {} steps of the flown loop and checking the network…", opts.samples * opts.snapshots, opts.steps);
    let started = std::time::Instant::now();
    let report = certify(&name, &mut policy, &model, &preset.scenario, &preset.stability, &opts)?;
    eprintln!("stac certify: done in {:.1} s", started.elapsed().as_secs_f64());
    let full = format_report(&report);
    print!("{}", if args.full { full } else { crate::stability::summary::summary(&report) });
    if let Some(path) = &args.json {
        write_atomic(path, serde_json::to_string_pretty(&report)?.as_bytes())?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

fn eval(device: DeviceChoice, args: &EvalArgs) -> anyhow::Result<()> {
    use crate::ppo::checkpoint::load_policy;
    anyhow::ensure!(args.episodes > 0, "--episodes must be at least 1");
    anyhow::ensure!(!args.checkpoint.is_empty() || !args.controller.is_empty(), "nothing to evaluate: give --checkpoint and/or --controller");
    let device = init_device(device)?;
    let mut policies: Vec<(String, Box<dyn Controller>)> = Vec::new();
    let mut base: Option<Preset> = None;
    let mut loops: Vec<(PathBuf, MpcState)> = Vec::new();
    for (k, path) in args.checkpoint.iter().enumerate() {
        let dir = crate::ppo::checkpoint::resolve(path)?;
        let run = if dir.file_name().is_some_and(|n| n == "checkpoint") { dir.parent().unwrap_or(&dir) } else { dir.as_path() };
        let mut label = run.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| format!("ckpt{k}"));
        if policies.iter().any(|(l, _)| *l == label) {
            label = format!("{label}#{k}");
        }
        let (policy, preset, meta) = load_policy(path, &device, &label)?;
        println!("checkpoint {}: {} network, iteration {}, {} parameters", dir.display(), meta.variant, meta.iteration, meta.parameters);
        if let Some(b) = &base {
            anyhow::ensure!(
                b.scenario.history_len == preset.scenario.history_len,
                "{} reads histories of {} observations, the first checkpoint {}: evaluate them separately",
                path.display(),
                preset.scenario.history_len,
                b.scenario.history_len
            );
        }
        loops.push((path.clone(), preset.scenario.mpc_state));
        base.get_or_insert(preset);
        policies.push((label, Box::new(policy)));
    }
    let kind = args.scenario.or(base.as_ref().map(|p| p.scenario.kind)).unwrap_or(ScenarioKind::Reach);
    let base = base.unwrap_or_else(|| Preset::builtin(kind));
    let mut cfg = scenario_of_kind(&base, kind);
    override_noise(&mut cfg, args.flight.noise, args.flight.disturbance)?;
    args.flight.starts.apply(&mut cfg);
    if let Some(m) = args.flight.mpc_state {
        cfg.mpc_state = m;
    } else if let Some((path, m)) = loops.iter().find(|(_, m)| *m != cfg.mpc_state) {
        println!(
            "note: {} was trained with `mpc_state = \"{}\"`; every policy is evaluated with `{}` (the first checkpoint's); choose with --mpc-state",
            path.display(),
            m.name(),
            cfg.mpc_state.name()
        );
    }
    for c in &args.controller {
        let ctrl: Box<dyn Controller> = match c {
            FlyController::Pd => Box::new(PdController { gains: base.pd.clone() }),
            FlyController::Hover => Box::new(HoverController),
            FlyController::FixedMpc => Box::new(FixedMpcController::new(base.mpc.clone(), &base.quadrotor)),
        };
        policies.push((ctrl.name().to_string(), ctrl));
    }
    // Every policy's traces are kept for the plots; one policy flies at a time.
    let mut need = crate::budget::episodes(args.episodes.saturating_mul(policies.len()), cfg.episode_steps, cfg.history_len, 0);
    need.add("MPC solutions of one step", args.episodes as f64 * (base.mpc.horizon + 1) as f64, crate::budget::MPC_BYTES_PER_STAGE);
    need.check()?;
    let model = Quadrotor::new(base.quadrotor.clone())?;
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from(format!("runs/eval-{}", kind.name())));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create output directory {}", out.display()))?;
    let noise_max = cfg.noise.iter().cloned().fold(0.0, f64::max);
    let dist_max = cfg.disturbance.iter().cloned().fold(0.0, f64::max);
    println!(
        "stac eval: scenario {} ({} starts), {} episodes per policy, seed {}, noise ≤ {noise_max}, disturbance ≤ {dist_max}, {} (mpc_state = {})",
        kind.name(),
        starts_name(args.flight.starts.mode),
        args.episodes,
        args.flight.seed,
        cfg.mpc_state.describe(),
        cfg.mpc_state.name()
    );
    let mut rows = Vec::new();
    let mut all_traces = Vec::new();
    for (k, (label, ctrl)) in policies.iter_mut().enumerate() {
        let traces = if k == 0 {
            run_episodes_with(&model, &cfg, ctrl.as_mut(), args.episodes, args.flight.seed, args.flight.starts.mode, &mut first_step_line("stac eval"))?
        } else {
            run_episodes_with(&model, &cfg, ctrl.as_mut(), args.episodes, args.flight.seed, args.flight.starts.mode, &mut || {})?
        };
        rows.push(metrics(label, &traces, cfg.success_radius_m));
        if let Some(line) = ctrl.summary() {
            println!("{label}: {line}");
        }
        let csv = out.join(format!("trajectories-{label}.csv"));
        write_trajectories_csv(&csv, &traces, model.params.dt_s)?;
        all_traces.push((label.clone(), traces));
    }
    print!("{}", metrics_table(&rows));
    let json = out.join("metrics.json");
    let record = serde_json::json!({
        "scenario": kind.name(),
        "episodes": args.episodes,
        "seed": args.flight.seed,
        "mpc_state": cfg.mpc_state.name(),
        "starts": args.flight.starts.mode,
        "noise": cfg.noise,
        "disturbance": cfg.disturbance,
        "checkpoints": args.checkpoint.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "metrics": rows,
    });
    write_atomic(&json, serde_json::to_string_pretty(&record)?.as_bytes())?;
    let png = out.join("eval.png");
    let title = format!("{} — noise {noise_max}, disturbance {dist_max}, {}, {} episodes per policy", kind.name(), cfg.mpc_state.describe(), args.episodes);
    let panels: Vec<PolicyTraces> = all_traces.iter().map(|(l, t)| PolicyTraces { label: l, traces: t }).collect();
    plot_episodes(&png, &title, &panels, model.params.dt_s)?;
    println!("wrote {}, {}", json.display(), png.display());
    Ok(())
}
