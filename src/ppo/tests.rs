//! Tests of the training loop and the checkpoints (the building blocks are tested in
//! their own modules).

use std::path::Path;

use super::checkpoint::{load_policy, load_trainer, save};
use super::train::{IterationMetrics, Trainer};
use crate::control::Controller;
use crate::device::{DeviceChoice, init_device};
use crate::env::{BatchEnv, ResetMode};
use crate::nets::{NetConfig, Variant};
use crate::preset::Preset;
use crate::quadrotor::{Input, Quadrotor};
use crate::rng::EnvRng;

/// A small, fast configuration: D = 16, 8 environments, 40-step episodes.
fn tiny(variant: Variant, coef: f64) -> Preset {
    let mut p = Preset::load(Path::new("model/stac.toml")).unwrap();
    p.net = Some(NetConfig { variant, d_model: 16, ffn_dim: 16, actor_hidden: vec![32], critic_hidden: vec![32], ..p.net.unwrap() });
    p.scenario.episode_steps = 40;
    p.stability.coef = coef;
    p.ppo.n_envs = 8;
    p.ppo.rollout_steps = 40;
    p.ppo.minibatches = 4;
    p.ppo.epochs = 2;
    p.ppo.reg_samples = 4;
    p
}

fn run(trainer: &mut Trainer, iterations: usize) -> Vec<IterationMetrics> {
    (0..iterations).map(|_| trainer.iterate(&mut |_, _, _| {}).unwrap()).collect()
}

fn cpu() -> burn::tensor::Device {
    init_device(DeviceChoice::Ndarray).unwrap()
}

/// The ratio before the first step is 1 for every sample. (Same seed → same metrics is
/// tested across processes in tests/cli.rs: Burn's CPU RNG is process-global and draws
/// lazily, so two networks initialised in parallel test threads can interleave.)
#[test]
fn ratio_starts_at_one_and_the_regulariser_runs() {
    let a = run(&mut Trainer::new(tiny(Variant::Transformer, 1e-3), cpu(), 7).unwrap(), 2);
    for m in &a {
        assert!(m.ratio_dev <= 1e-5, "iteration {}: max |ratio − 1| = {}", m.iteration, m.ratio_dev);
        assert!(m.regulariser > 0.0 && m.margin_min.is_finite(), "the regulariser ran: {m:?}");
    }
}

/// The regulariser's gradient is taken on its own graph and joins the step as
/// `[stability] gradient` says: with the tight barrier far from holding, one shared clip
/// leaves PPO a small share of the step, separate budgets a larger one; the log-spectral
/// form (which re-runs the forward for its samples) has a gradient too.
#[test]
fn the_regulariser_gradient_is_separate_and_its_combination_is_selectable() {
    use crate::ppo::combine::RegGradient;
    use crate::stability::RegulariserForm;
    let one = |gradient: RegGradient, form: RegulariserForm| {
        let mut p = tiny(Variant::Transformer, 1.0);
        p.stability.gradient = gradient;
        p.stability.form = form;
        run(&mut Trainer::new(p, cpu(), 7).unwrap(), 1).remove(0)
    };
    let shared = one(RegGradient::Shared, RegulariserForm::Tight);
    let projected = one(RegGradient::Projected, RegulariserForm::Tight);
    for m in [&shared, &projected] {
        assert!(m.reg_grad_norm > 0.0 && m.ppo_grad_norm > 0.0, "{m:?}");
        assert!((0.0..=1.0).contains(&m.ppo_share) && m.grad_cosine.abs() <= 1.0 + 1e-6, "{m:?}");
    }
    assert!(shared.reg_grad_norm > shared.ppo_grad_norm, "the barrier's gradient dominates: {shared:?}");
    assert!(projected.ppo_share > shared.ppo_share, "separate budgets give PPO more of the step: {} vs {}", projected.ppo_share, shared.ppo_share);
    let spectral = one(RegGradient::Separate, RegulariserForm::LogSpectral);
    assert!(spectral.reg_grad_norm > 0.0 && spectral.regulariser > 0.0, "{spectral:?}");
}

#[test]
fn a_tiny_run_improves_its_return() {
    // Easy configuration: hover at the target (a 1 cm arena), no noise, 20-step episodes,
    // 64 environments, and exploration noise σ = 0.37 on the normalised inputs, which
    // shakes the vehicle: PPO learns to fly steadier (and shrinks σ) within a few
    // iterations, so the reward per step rises.
    let mut p = tiny(Variant::Memoryless, 0.0);
    // The scaled P this configuration was made easy with (the shipped presets' target
    // offsets of metres let the initial policy wander across the 1 cm arena).
    p.mpc.p_form = crate::mpc::PForm::Scaled;
    p.ppo.n_envs = 64;
    p.ppo.rollout_steps = 20;
    p.scenario.episode_steps = 20;
    p.ppo.learning_rate = 1e-2;
    p.net.as_mut().unwrap().log_std_init = -1.0;
    p.scenario.set_noise(0.0);
    p.scenario.set_disturbance(0.0);
    p.scenario.arena_min_m = [0.0, 0.0, 0.5];
    p.scenario.arena_max_m = [0.01, 0.01, 0.51];
    p.scenario.train_yaw_range_rad = 0.0;
    p.scenario.obstacle.train_min_separation_m = 0.0;
    let m = run(&mut Trainer::new(p, cpu(), 1).unwrap(), 12);
    let r: Vec<f64> = m.iter().map(|x| x.reward_per_step).collect();
    let first = (r[0] + r[1] + r[2]) / 3.0;
    let last = (r[9] + r[10] + r[11]) / 3.0;
    assert!(last > first * 1.05, "reward per step {first:.3} -> {last:.3}: {r:?}");
    assert!(m[11].action_std < m[0].action_std, "σ {} -> {}", m[0].action_std, m[11].action_std);
}

#[test]
fn resume_after_an_interruption_matches_the_uninterrupted_run() {
    // One initialisation only (saved at iteration 0), so the runs share their start. Also
    // with the regulariser on its own Adam (two states in the checkpoint) and the
    // KL-adaptive learning rate, steered to a KL it never reaches so that it moves every
    // iteration (the checkpoint must carry it).
    for two_adam in [false, true] {
        let dir = crate::tempfile::tempdir().unwrap();
        let (ck0, ck2) = (dir.path().join("start"), dir.path().join("checkpoint"));
        let mut preset = tiny(Variant::Transformer, if two_adam { 1.0 } else { 1e-3 });
        preset.stability.gradient = if two_adam { crate::ppo::combine::RegGradient::TwoAdam } else { crate::ppo::combine::RegGradient::Shared };
        if two_adam {
            preset.ppo.lr_schedule = crate::ppo::config::LrSchedule::KlAdaptive;
            (preset.ppo.learning_rate, preset.ppo.target_kl, preset.ppo.lr_min, preset.ppo.lr_max) = (1e-3, 1e-9, 1e-5, 1e-3);
        }
        let mut fresh = Trainer::new(preset, cpu(), 3).unwrap();
        save(&fresh, &ck0, "test").unwrap();
        let straight = run(&mut fresh, 3);
        let mut first = load_trainer(&ck0, cpu()).unwrap();
        let mut resumed = run(&mut first, 2);
        save(&first, &ck2, "test").unwrap();
        assert_eq!(ck2.join(crate::ppo::checkpoint::OPTIM_REG).exists(), two_adam);
        drop(first);
        let mut second = load_trainer(&ck2, cpu()).unwrap();
        assert_eq!(second.iteration, 2);
        resumed.extend(run(&mut second, 1));
        let strip = |v: &[IterationMetrics]| v.iter().map(IterationMetrics::without_timings).collect::<Vec<_>>();
        assert_eq!(strip(&straight), strip(&resumed), "two-adam: {two_adam}");
        let lrs: Vec<f64> = straight.iter().map(|m| m.learning_rate).collect();
        if two_adam {
            assert_eq!(lrs, [1e-3, 1e-3 / 1.5, 1e-3 / 1.5 / 1.5], "every iteration's KL is above 2 × 1e-9");
        } else {
            assert_eq!(lrs, [1e-4; 3], "constant (model/stac.toml's rate)");
        }
        if two_adam {
            // Without the regulariser's Adam state the checkpoint is refused, not resumed
            // with a fresh one (which would silently diverge).
            std::fs::remove_file(ck2.join(crate::ppo::checkpoint::OPTIM_REG)).unwrap();
            let err = load_trainer(&ck2, cpu()).err().expect("an incomplete two-adam checkpoint is refused").to_string();
            assert!(err.contains("optim-reg.bpk"), "{err}");
        }
    }
}

/// `ppo.kl_early_stop` ends an iteration's update at the first minibatch whose approx-KL
/// passes the threshold: the first minibatch runs at the rollout's own policy (approx-KL 0),
/// the second after one step, so a threshold no step stays under stops at 2 of 8.
#[test]
fn the_kl_early_stop_cuts_the_update_at_the_first_minibatch_over_the_threshold() {
    let mut p = tiny(Variant::Transformer, 0.0);
    let full = run(&mut Trainer::new(p.clone(), cpu(), 5).unwrap(), 1).remove(0);
    assert_eq!(full.adam_steps, p.ppo.epochs * p.ppo.minibatches, "off by default");
    (p.ppo.kl_early_stop, p.ppo.target_kl) = (1.0, 1e-12);
    let cut = run(&mut Trainer::new(p, cpu(), 5).unwrap(), 2);
    assert!(cut.iter().all(|m| m.adam_steps == 2), "{:?}", cut.iter().map(|m| m.adam_steps).collect::<Vec<_>>());
    assert!(cut[0].approx_kl < full.approx_kl, "fewer steps, a smaller mean KL: {} vs {}", cut[0].approx_kl, full.approx_kl);
}

/// A minibatch's gradient does not depend on how many parallel chunks compute it, up to
/// f32 rounding, parameter by parameter (a chunk weighting, or an entropy or regulariser
/// counted in more than one chunk, would move some tensors by far more). 40 samples: 3
/// chunks are uneven.
#[test]
fn chunked_gradients_equal_the_one_pass_gradient() {
    for coef in [0.0, 1.0] {
        let mut t = Trainer::new(tiny(Variant::Transformer, coef), cpu(), 5).unwrap();
        t.cfg.minibatches = 8;
        let g = t.gradients_by_chunks(&[1, 2, 3]);
        let (loss1, g1) = &g[0];
        assert!(g1.iter().all(|p| !p.is_empty()), "every parameter has a gradient");
        for (loss, gc) in &g[1..] {
            assert!((loss - loss1).abs() <= 1e-5 * loss1.abs().max(1e-3), "coef {coef}: loss {loss} vs {loss1}");
            for (k, (a, b)) in gc.iter().zip(g1).enumerate() {
                let norm = b.iter().map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt();
                let diff = a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum::<f64>().sqrt();
                assert!(diff <= 1e-4 * norm + 1e-9, "coef {coef}, parameter {k}: |Δg| = {diff:e}, |g| = {norm:e}");
            }
        }
    }
}

/// The rollout evaluates the policy in chunks without changing a single number: one
/// iteration from the same checkpoint gives identical rollout metrics with 1 and 3 chunks.
#[test]
fn chunked_rollouts_are_bit_identical() {
    let dir = crate::tempfile::tempdir().unwrap();
    let ck = dir.path().join("start");
    save(&Trainer::new(tiny(Variant::Transformer, 1e-3), cpu(), 4).unwrap(), &ck, "test").unwrap();
    let metrics = |chunks: usize| {
        let mut t = load_trainer(&ck, cpu()).unwrap();
        t.cfg.rollout_chunks = chunks;
        run(&mut t, 1).remove(0)
    };
    let (one, three) = (metrics(1), metrics(3));
    assert_eq!((one.episode_return.to_bits(), one.reward_per_step.to_bits(), one.explained_variance.to_bits()), (three.episode_return.to_bits(), three.reward_per_step.to_bits(), three.explained_variance.to_bits()));
}

fn actions_on(policy: &mut crate::nets::policy::NetPolicy, preset: &Preset) -> Vec<Input> {
    let model = Quadrotor::new(preset.quadrotor.clone()).unwrap();
    let env = BatchEnv::new(model, preset.scenario.clone(), ResetMode::Eval, 4, false, &mut EnvRng::new(11, 4)).unwrap();
    let mut u = vec![Input::zeros(); 4];
    policy.act(&env, &mut u);
    u
}

#[test]
fn save_then_load_gives_the_same_actions_on_every_backend() {
    let dir = crate::tempfile::tempdir().unwrap();
    let ck = dir.path().join("checkpoint");
    let mut t = Trainer::new(tiny(Variant::Transformer, 1e-3), cpu(), 5).unwrap();
    run(&mut t, 1);
    save(&t, &ck, "test").unwrap();
    // The trained network itself, as a policy on the CPU device.
    let preset = t.preset.clone();
    let model = Quadrotor::new(preset.quadrotor.clone()).unwrap();
    let mut original = crate::nets::policy::NetPolicy::new(
        burn::module::Module::valid(&t.net),
        cpu(),
        preset.mpc.clone(),
        &model.params,
        "original",
    );
    original.obs = Some(t.obs_norm.clone());
    let reference = actions_on(&mut original, &preset);
    let (mut same, _, meta) = load_policy(&ck, &cpu(), "loaded").unwrap();
    assert_eq!(meta.iteration, 1);
    assert_eq!(actions_on(&mut same, &preset), reference, "ndarray save → load must be bit-identical");
    let mut devices = Vec::new();
    if cfg!(feature = "flex") {
        devices.push(("flex", init_device(DeviceChoice::Flex).unwrap()));
    }
    if let Some(d) = crate::device::wgpu_for_test("checkpoint test") {
        devices.push(("wgpu", d));
    }
    for (name, device) in devices {
        let (mut p, _, _) = load_policy(&ck, &device, name).unwrap();
        let u = actions_on(&mut p, &preset);
        // Other backends round differently (f32 matmul order): equal to 1e-3 of the box.
        for (a, b) in u.iter().zip(&reference) {
            assert!((a - b).abs().max() < 1e-3 * 25.0, "{name}: {a:?} vs {b:?}");
        }
    }
}

#[test]
fn bad_checkpoints_are_clear_errors() {
    let dir = crate::tempfile::tempdir().unwrap();
    let missing = load_policy(&dir.path().join("nope"), &cpu(), "x").unwrap_err().to_string();
    assert!(missing.contains("is not a stac checkpoint"), "{missing}");
    let ck = dir.path().join("checkpoint");
    let t = Trainer::new(tiny(Variant::Memoryless, 0.0), cpu(), 1).unwrap();
    save(&t, &ck, "test").unwrap();
    // Another architecture: the memoryless weights under a transformer preset.
    let stac_preset = toml::to_string(&tiny(Variant::Transformer, 0.0)).unwrap();
    std::fs::write(ck.join("preset.toml"), &stac_preset).unwrap();
    let other = load_policy(&ck, &cpu(), "x").unwrap_err().to_string();
    assert!(other.contains("cannot load network weights"), "{other}");
    // A truncated record.
    save(&t, &ck, "test").unwrap();
    let bytes = std::fs::read(ck.join("model.bpk")).unwrap();
    std::fs::write(ck.join("model.bpk"), &bytes[..bytes.len() / 2]).unwrap();
    let truncated = load_policy(&ck, &cpu(), "x").unwrap_err().to_string();
    assert!(truncated.contains("cannot load network weights"), "{truncated}");
    // A corrupt state file.
    save(&t, &ck, "test").unwrap();
    std::fs::write(ck.join("state.json"), "{").unwrap();
    let corrupt = load_trainer(&ck, cpu()).err().unwrap().to_string();
    assert!(corrupt.contains("state.json is corrupt"), "{corrupt}");
}

#[test]
fn a_non_finite_loss_stops_the_run_and_keeps_the_checkpoint() {
    let dir = crate::tempfile::tempdir().unwrap();
    let ck = dir.path().join("checkpoint");
    let mut t = Trainer::new(tiny(Variant::Transformer, 0.0), cpu(), 2).unwrap();
    run(&mut t, 1);
    save(&t, &ck, "test").unwrap();
    let before = std::fs::read(ck.join("model.bpk")).unwrap();
    // The paper's margin form with honest constants (s ≈ −1e21 here) overflows f32.
    t.preset.stability.coef = 1.0;
    t.preset.stability.form = crate::stability::RegulariserForm::Margin;
    let err = t.iterate(&mut |_, _, _| {}).err().expect("the step must fail").to_string();
    assert!(err.contains("not finite") && err.contains("Checkpoints already on disk are kept"), "{err}");
    assert_eq!(std::fs::read(ck.join("model.bpk")).unwrap(), before);
    assert_eq!(load_trainer(&ck, cpu()).unwrap().iteration, 1);
}

mod run_dir {
    use super::*;
    use crate::ppo::run::{Resumed, RunDir, RunInfo};

    fn info(seed: u64) -> RunInfo {
        RunInfo { command: vec!["test".into()], model: "tiny".into(), seed, mpc_state: "true".into(), device: "Ndarray".into(), stac_version: "test".into() }
    }

    /// A vanilla run (coef 0: `margin_min` is NaN in every line) of `n` iterations,
    /// checkpointed after each one or only when `every` divides the iteration.
    fn vanilla_run(root: &Path, n: usize, every: usize) -> (Vec<String>, Vec<IterationMetrics>) {
        let mut t = Trainer::new(tiny(Variant::Transformer, 0.0), cpu(), 3).unwrap();
        let mut run = RunDir::create(root, &t, &info(3), "tiny").unwrap();
        let mut all = Vec::new();
        for _ in 0..n {
            let m = t.iterate(&mut |_, _, _| {}).unwrap();
            assert!(m.margin_min.is_nan());
            let save = t.iteration.is_multiple_of(every);
            all.push(m.clone());
            run.record(&t, m, save).unwrap();
        }
        (std::fs::read_to_string(root.join("metrics.jsonl")).unwrap().lines().map(str::to_string).collect(), all)
    }

    #[test]
    fn nan_figures_survive_resume_and_lines_past_the_checkpoint_are_cut() {
        let dir = crate::tempfile::tempdir().unwrap();
        let root = dir.path().join("run");
        // Checkpoint at iteration 2, a third line after it (as a kill before the next
        // checkpoint leaves).
        let (lines, metrics) = vanilla_run(&root, 3, 2);
        assert_eq!(lines.len(), 3);
        assert!(lines.iter().all(|l| l.contains("\"margin_min\":null")), "{lines:?}");
        let (mut run, t, how) = RunDir::resume(&root, cpu()).unwrap();
        assert_eq!(how, Resumed::Checkpoint { iteration: 2 });
        assert_eq!(t.iteration, 2);
        assert_eq!(run.origin(), "tiny", "a resumed run keeps naming the preset it started from");
        assert_eq!(run.history().len(), 2, "the NaN lines were dropped");
        assert!(run.history()[0].margin_min.is_nan());
        let notes = run.take_notes().join("\n");
        assert!(notes.contains("1 line(s) of iterations that come after the checkpoint are recomputed"), "{notes}");
        let now: Vec<String> = std::fs::read_to_string(root.join("metrics.jsonl")).unwrap().lines().map(str::to_string).collect();
        assert_eq!(now, lines[..2], "the checkpoint's lines are kept verbatim");
        // Continuing gives the cut line again.
        let mut t = t;
        let m = t.iterate(&mut |_, _, _| {}).unwrap();
        // (Compared as written: serde_json's float parser may miss the last bit.)
        let text = |m: &IterationMetrics| serde_json::to_string(&m.without_timings()).unwrap();
        assert_eq!(text(&m), text(&metrics[2]));
        run.record(&t, m, true).unwrap();
    }

    #[test]
    fn an_unreadable_or_edited_log_is_an_error_that_names_the_line() {
        let dir = crate::tempfile::tempdir().unwrap();
        let root = dir.path().join("run");
        let (lines, _) = vanilla_run(&root, 2, 1);
        let log = root.join("metrics.jsonl");
        // An unreadable line after the checkpoint's lines.
        std::fs::write(&log, format!("{}\n{}\n{{\"iteration\": 3, \"garbage\n", lines[0], lines[1])).unwrap();
        let err = RunDir::resume(&root, cpu()).err().unwrap().to_string();
        assert!(err.contains("metrics.jsonl:3") && err.contains("not a metrics line"), "{err}");
        // An edited line of the checkpoint's.
        std::fs::write(&log, format!("{}\n{}\n", lines[0], lines[1].replace("\"iteration\":2", "\"iteration\":2 "))).unwrap();
        let err = RunDir::resume(&root, cpu()).err().unwrap().to_string();
        assert!(err.contains("metrics.jsonl:2") && err.contains("differs from the checkpoint"), "{err}");
        assert!(std::fs::read_to_string(&log).unwrap().contains("\"iteration\":2 "), "the refused log was touched");
        // A missing log is restored from the checkpoint.
        std::fs::remove_file(&log).unwrap();
        let (mut run, _, _) = RunDir::resume(&root, cpu()).unwrap();
        assert!(run.take_notes().join(" ").contains("restored its 2 lines"));
        assert_eq!(std::fs::read_to_string(&log).unwrap(), format!("{}\n{}\n", lines[0], lines[1]));
    }

    #[test]
    fn an_interrupted_checkpoint_swap_is_recovered_and_a_run_without_checkpoint_starts_afresh() {
        let dir = crate::tempfile::tempdir().unwrap();
        let root = dir.path().join("run");
        vanilla_run(&root, 1, 1);
        // What a kill between "old aside" and "new in place" leaves: no checkpoint/, the
        // complete new one under its temporary name.
        std::fs::rename(root.join("checkpoint"), root.join(".checkpoint.tmp-999")).unwrap();
        std::fs::create_dir(root.join(".checkpoint.tmp-1000")).unwrap(); // incomplete
        std::fs::write(root.join(".metrics.tmp-1001.jsonl"), "half a li").unwrap(); // a killed atomic write
        let (mut run, t, how) = RunDir::resume(&root, cpu()).unwrap();
        assert_eq!((how, t.iteration), (Resumed::Checkpoint { iteration: 1 }, 1));
        assert!(run.take_notes().join(" ").contains("recovered the checkpoint of iteration 1"));
        assert!(!root.join(".checkpoint.tmp-999").exists() && !root.join(".checkpoint.tmp-1000").exists());
        assert!(!root.join(".metrics.tmp-1001.jsonl").exists(), "a killed write's temporary file was left");
        drop(run);
        // Killed before the first checkpoint: resume starts it afresh, with its seed.
        let fresh = dir.path().join("fresh");
        let t0 = Trainer::new(tiny(Variant::Transformer, 0.0), cpu(), 3).unwrap();
        drop(RunDir::create(&fresh, &t0, &info(3), "tiny").unwrap());
        let (mut run, t, how) = RunDir::resume(&fresh, cpu()).unwrap();
        assert_eq!((how, t.iteration), (Resumed::Afresh, 0));
        assert!(run.take_notes().join(" ").contains("starting it afresh"));
        // A directory that holds no run says which command starts one.
        let err = RunDir::resume(&dir.path().join("empty"), cpu()).err().unwrap().to_string();
        assert!(err.contains("holds no stac run") && err.contains("stac train --model"), "{err}");
    }

    #[test]
    fn one_process_owns_a_run() {
        let dir = crate::tempfile::tempdir().unwrap();
        let root = dir.path().join("run");
        let t = Trainer::new(tiny(Variant::Memoryless, 0.0), cpu(), 1).unwrap();
        let held = RunDir::create(&root, &t, &info(1), "tiny").unwrap();
        let err = RunDir::resume(&root, cpu()).err().unwrap().to_string();
        assert!(err.contains("being trained by another stac process"), "{err}");
        drop(held);
        assert!(RunDir::resume(&root, cpu()).is_ok());
        let err = RunDir::create(&root, &t, &info(1), "tiny").err().unwrap().to_string();
        assert!(err.contains("already holds a run") && err.contains("--resume"), "{err}");
    }
}

#[test]
fn presets_saved_before_mpc_state_existed_read_as_the_observed_loop() {
    use crate::env::MpcState;
    let p = tiny(Variant::Transformer, 0.0);
    assert_eq!(p.scenario.mpc_state, MpcState::True, "today's default");
    let text = toml::to_string(&p).unwrap();
    assert!(text.contains("mpc_state = \"true\""));
    let old = text.replace("mpc_state = \"true\"\n", "");
    let path = Path::new("old/preset.toml");
    assert_eq!(super::checkpoint::saved_preset(&old, path).unwrap().scenario.mpc_state, MpcState::Observed);
    assert_eq!(super::checkpoint::saved_preset(&text, path).unwrap().scenario.mpc_state, MpcState::True);
}

#[test]
fn presets_saved_before_terminal_cost_existed_read_as_the_diagonal_terminal_cost() {
    use crate::mpc::TerminalCost;
    let p = tiny(Variant::Transformer, 0.0);
    assert_eq!(p.mpc.terminal_cost, TerminalCost::Dare, "today's default");
    let text = toml::to_string(&p).unwrap();
    assert!(text.contains("terminal_cost = \"dare\"\n"));
    let old = text.replace("terminal_cost = \"dare\"\n", "");
    let path = Path::new("old/preset.toml");
    assert_eq!(super::checkpoint::saved_preset(&old, path).unwrap().mpc.terminal_cost, TerminalCost::Diagonal);
    assert_eq!(super::checkpoint::saved_preset(&text, path).unwrap().mpc.terminal_cost, TerminalCost::Dare);
}

/// `learning.png` from a fixed metrics file (the main job's 20 iterations, written before
/// the crash rate was split from the termination rate, so it also reads the old name):
/// every panel's ticks are distinct, each panel holds one quantity, and the crash curve is
/// the terminations less the collisions.
#[test]
fn learning_png_from_a_fixed_metrics_file_is_readable() {
    let text = include_str!("../../tests/data/metrics-stac-20.jsonl");
    let history: Vec<IterationMetrics> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(history.len(), 20);
    assert!(history.iter().all(|m| m.termination_rate.is_finite() && m.crash_rate() <= m.termination_rate));
    // The old files' `crash_rate` is the termination rate under its new name.
    let old: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    assert_eq!(history[0].termination_rate, old["crash_rate"].as_f64().unwrap());
    // The learning rate is constant in this run: the axis that once printed one label ten times.
    assert!(history.iter().all(|m| m.learning_rate == history[0].learning_rate));
    let panels = super::run::learning_panels(&history);
    let dir = crate::tempfile::tempdir().unwrap();
    let ticks = crate::eval::plot::plot_panels_ticks(&dir.path().join("learning.png"), "test", &panels, 4).unwrap();
    for (panel, t) in panels.iter().zip(&ticks) {
        crate::eval::plot::assert_readable(t, &panel.y_label);
    }
    // One quantity per axis: the share (0 to 1) has a panel of its own, apart from the norms.
    let share = panels.iter().find(|p| p.series.iter().any(|(l, _)| l.contains("share"))).unwrap();
    assert_eq!(share.series.len(), 1, "{:?}", share.series.iter().map(|s| &s.0).collect::<Vec<_>>());
    let fractions = panels.iter().find(|p| p.y_label == "fraction of episodes").unwrap();
    let crash = &fractions.series.iter().find(|(l, _)| l.starts_with("crash")).unwrap().1;
    for (m, (_, c)) in history.iter().zip(crash) {
        assert_eq!(*c, (m.termination_rate - m.collision_rate).max(0.0));
    }
}
