//! `stac reproduce`: the paper's validation as one resumable job.
//!
//! For each scenario, each policy (`stac`, `vanilla`, `acmpc`) and each seed it trains a
//! run (`<out>/train/<policy>-<scenario>-seed<k>`, an ordinary run directory: resumed if
//! it is there, skipped if finished), then evaluates every run of the scenario together
//! with `fixed-mpc` and PD on the same episodes (the same starts and noise draws: the
//! evaluation seed is shared) at the paper's noise, in both loops (`mpc_state` `true` and
//! `observed`). Each evaluation is cached as `<out>/eval/<loop>/<scenario>/<label>.json`,
//! so a re-run continues where the last one stopped. The results table pools a policy's
//! seeds × episodes and gives 95 % intervals: Wilson for the collision, crash and success
//! rates, Student t for the mean final error (`results.md`, `results.json`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::control::{Controller, FixedMpcController, PdController};
use crate::env::{MpcState, ScenarioKind};
use crate::eval::stats::{Interval, mean_interval, wilson};
use crate::eval::plot::PolicyTraces;
use crate::eval::{EpisodeTrace, run_episodes};
use crate::io::write_atomic;
use crate::ppo::run::{RunDir, RunInfo};
use crate::ppo::train::Trainer;
use crate::preset::Preset;
use crate::quadrotor::Quadrotor;

/// How large the job is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Size {
    /// The CPU presets as shipped (32 environments; `--iterations` runs each).
    Full,
    /// A few seconds per run: 4 environments, 20-step rollouts and episodes, a 16-wide
    /// network (for tests and for trying the pipeline).
    Tiny,
}

/// Options of one job.
#[derive(Clone, Debug)]
pub struct Options {
    /// Output directory.
    pub out: PathBuf,
    /// Seeds 0..seeds.
    pub seeds: u64,
    /// Training iterations per run.
    pub iterations: usize,
    /// Evaluation episodes per policy, seed and loop.
    pub episodes: usize,
    /// Seed of the evaluation starts and noise.
    pub eval_seed: u64,
    /// Scenarios.
    pub scenarios: Vec<ScenarioKind>,
    /// Policies (preset stems: `stac`, `vanilla`, `acmpc`).
    pub policies: Vec<String>,
    /// Loops to evaluate in.
    pub loops: Vec<MpcState>,
    /// Size.
    pub size: Size,
    /// `KEY=VALUE` preset overrides applied to every run's preset (`--set`), e.g.
    /// `scenario.noise=0` (train noise-free) or `mpc.p_form=target-offset`. The
    /// evaluation's noise, disturbance and loop are set by the job itself.
    pub overrides: Vec<String>,
}

/// What a job directory was started with (`<out>/reproduce.json`): re-running it with
/// other overrides or another size would mix runs of different settings in one table.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct JobKey {
    size: Size,
    overrides: Vec<String>,
}

/// One evaluation's per-episode outcomes (cached on disk).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalRecord {
    /// Policy label (`stac`, …, `fixed-mpc`, `pd`).
    pub policy: String,
    /// Training seed (none for the baselines).
    pub seed: Option<u64>,
    /// The checkpoint's iteration it evaluated (none for the baselines): a cached record
    /// of an older checkpoint is evaluated again.
    #[serde(default)]
    pub iteration: Option<usize>,
    /// Final position error of each episode \[m\].
    pub final_err_m: Vec<f64>,
    /// Episodes that collided with the obstacle.
    pub collisions: usize,
    /// Episodes that crashed otherwise.
    pub crashes: usize,
    /// Episodes that ended within the success radius.
    pub successes: usize,
    /// Standard deviation of the attitude error over every step \[rad\] (a cached record
    /// without it is evaluated again).
    #[serde(default)]
    pub attitude_err_std_rad: Option<f64>,
}

/// A pooled row of the results table.
#[derive(Clone, Debug, Serialize)]
pub struct ResultRow {
    /// Scenario.
    pub scenario: String,
    /// Loop (`true`, `observed`).
    pub mpc_state: String,
    /// Policy.
    pub policy: String,
    /// Seeds pooled.
    pub seeds: usize,
    /// Episodes pooled.
    pub episodes: usize,
    /// Mean final error \[m\] with its 95 % t interval.
    pub final_err_m: Interval,
    /// Collision rate, 95 % Wilson.
    pub collision_rate: Interval,
    /// Crash rate, 95 % Wilson.
    pub crash_rate: Interval,
    /// Success rate, 95 % Wilson.
    pub success_rate: Interval,
    /// Attitude-error std \[rad\], the mean over the seeds of each run's std over all steps.
    pub attitude_err_std_rad: f64,
}

/// The bundling test of one policy: rollouts from one start under different noise draws.
#[derive(Clone, Debug, Serialize)]
pub struct BundleRow {
    /// Scenario.
    pub scenario: String,
    /// Loop.
    pub mpc_state: String,
    /// Policy.
    pub policy: String,
    /// The run's seed (the best by evaluation; none for the baselines).
    pub seed: Option<u64>,
    /// Rollouts in the bundle.
    pub rollouts: usize,
    /// Largest spread over time (RMS distance from the bundle's mean position) \[m\].
    pub peak_spread_m: f64,
    /// Mean spread over the last second \[m\]; NaN (null) if fewer than two rollouts flew
    /// to the end.
    pub final_spread_m: f64,
    /// Rollouts that collided or crashed.
    pub terminated: usize,
}

/// Everything a job produced (`results.json`).
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// The pooled table.
    pub results: Vec<ResultRow>,
    /// The bundling test.
    pub bundles: Vec<BundleRow>,
    /// (scenario, policy, seed): the run of each policy that the figures and the bundling
    /// test show, the best by the evaluation in the first loop (fewest collisions and
    /// crashes, then the smallest mean final error).
    pub best_seeds: Vec<(String, String, u64)>,
    /// The figures written, relative to the output directory.
    pub figures: Vec<String>,
}

/// Rollouts of the bundling test.
pub const BUNDLE_ROLLOUTS: usize = 20;
/// Paths per policy drawn in the validation figure.
const FIGURE_PATHS: usize = 25;

fn record(policy: &str, seed: Option<u64>, iteration: Option<usize>, traces: &[EpisodeTrace], success_radius_m: f64) -> EvalRecord {
    let m = crate::eval::metrics(policy, traces, success_radius_m);
    EvalRecord {
        policy: policy.to_string(),
        seed,
        iteration,
        final_err_m: traces.iter().map(|t| *t.position_errors().last().unwrap_or(&f64::NAN)).collect(),
        collisions: m.collisions,
        crashes: m.crashes,
        successes: m.successes,
        attitude_err_std_rad: Some(m.attitude_err_std_rad),
    }
}

/// The controller of `policy` (a trained run, or the `fixed-mpc` and PD baselines of `base`).
fn controller(run: Option<&Path>, policy: &str, base: &Preset, device: &Device) -> anyhow::Result<Box<dyn Controller>> {
    Ok(match (run, policy) {
        (Some(r), _) => Box::new(crate::ppo::checkpoint::load_policy(r, device, policy)?.0),
        (None, "fixed-mpc") => Box::new(FixedMpcController::new(base.mpc.clone(), &base.quadrotor)),
        (None, _) => Box::new(PdController { gains: base.pd.clone() }),
    })
}

/// The evaluation scenario of `base` in loop `mode`: the paper's noise and disturbance.
fn eval_config(base: &Preset, mode: MpcState) -> crate::env::ScenarioConfig {
    let mut cfg = base.scenario.clone();
    cfg.set_noise(0.4);
    cfg.set_disturbance(0.5);
    cfg.mpc_state = mode;
    cfg
}

/// The model preset of `policy` on `scenario`, resized for `size`.
pub fn preset_of(policy: &str, scenario: ScenarioKind, size: Size, overrides: &[String]) -> anyhow::Result<Preset> {
    let name = match scenario {
        ScenarioKind::Reach => format!("{policy}.toml"),
        ScenarioKind::Obstacle => format!("{policy}-obstacle.toml"),
    };
    let mut p = Preset::load(Path::new("model").join(&name).as_path()).with_context(|| format!("policy `{policy}`: no shipped preset {name}"))?;
    if size == Size::Tiny {
        p.scenario.episode_steps = 20;
        p.ppo.n_envs = 4;
        p.ppo.rollout_steps = 20;
        p.ppo.epochs = 1;
        p.ppo.minibatches = 2;
        p.ppo.reg_samples = 2;
        if let Some(n) = p.net.as_mut() {
            n.d_model = 16;
            n.ffn_dim = 16;
            n.actor_hidden = vec![32];
            n.critic_hidden = vec![32];
        }
        p.validate()?;
    }
    Ok(p.with_overrides(overrides)?)
}

/// Runs the job; `say` gets the progress lines.
pub fn reproduce(opts: &Options, device: &Device, say: &mut dyn FnMut(&str)) -> anyhow::Result<Report> {
    anyhow::ensure!(opts.seeds >= 1 && opts.iterations >= 1 && opts.episodes >= 1, "--seeds, --iterations and --episodes must be at least 1");
    std::fs::create_dir_all(&opts.out).with_context(|| format!("cannot create {}", opts.out.display()))?;
    let key = JobKey { size: opts.size, overrides: opts.overrides.clone() };
    let key_file = opts.out.join("reproduce.json");
    match std::fs::read_to_string(&key_file) {
        Ok(text) => {
            let old: JobKey = serde_json::from_str(&text).with_context(|| format!("{} is not a stac reproduce job file", key_file.display()))?;
            anyhow::ensure!(
                old == key,
                "{} was started with --size {:?} and --set {:?}, not --size {:?} and --set {:?}: re-run with those, or use another --out",
                opts.out.display(),
                old.size,
                old.overrides,
                key.size,
                key.overrides
            );
        }
        Err(_) => write_atomic(&key_file, serde_json::to_string_pretty(&key)?.as_bytes())?,
    }
    // Every preset must resolve before anything is trained.
    for s in &opts.scenarios {
        for p in &opts.policies {
            preset_of(p, *s, opts.size, &opts.overrides)?;
        }
    }
    // Training.
    let jobs: Vec<(ScenarioKind, String, u64)> = opts
        .scenarios
        .iter()
        .flat_map(|s| opts.policies.iter().flat_map(move |p| (0..opts.seeds).map(move |k| (*s, p.clone(), k))))
        .collect();
    let started = Instant::now();
    let mut trained_iterations = 0usize;
    let mut remaining_iterations: usize = jobs.len() * opts.iterations;
    for (j, (scenario, policy, seed)) in jobs.iter().enumerate() {
        let dir = run_dir(&opts.out, policy, *scenario, *seed);
        let label = format!("[{}/{}] {policy} {} seed {seed}", j + 1, jobs.len(), scenario.name());
        let (mut run, mut trainer) = if dir.join(RunDir::RUN).is_file() {
            let (run, t, _) = RunDir::resume(&dir, device.clone())?;
            (run, t)
        } else {
            let preset = preset_of(policy, *scenario, opts.size, &opts.overrides)?;
            let t = Trainer::new(preset, device.clone(), *seed)?;
            let info = RunInfo::now(format!("{policy} ({})", scenario.name()), *seed, &t.preset, &format!("{device:?}"));
            // The origin names the preset with its overrides: plot titles and checkpoints say
            // which settings trained it.
            let sets: String = opts.overrides.iter().map(|s| format!(" --set {s}")).collect();
            (RunDir::create(&dir, &t, &info, &format!("model/{policy} ({}){sets}", scenario.name()))?, t)
        };
        let done = trainer.iteration.min(opts.iterations);
        remaining_iterations -= done;
        if trainer.iteration >= opts.iterations {
            say(&format!("{label}: trained ({} iterations), skipped", trainer.iteration));
            continue;
        }
        say(&format!("{label}: training from iteration {} to {}", trainer.iteration, opts.iterations));
        let total = opts.iterations;
        run.train_to(&mut trainer, total, &mut |_, _, _, _, _| {}, &mut |m| {
            trained_iterations += 1;
            remaining_iterations -= 1;
            let per = started.elapsed().as_secs_f64() / trained_iterations as f64;
            say(&format!(
                "{label}: iteration {}/{total}, return {:.1}, reward/step {:.3} — about {:.0} min of training left",
                m.iteration,
                m.episode_return,
                m.reward_per_step,
                per * remaining_iterations as f64 / 60.0
            ));
        })?;
    }
    // Evaluation.
    let mut rows = Vec::new();
    let mut evaluated: Vec<(ScenarioKind, MpcState, Vec<EvalRecord>)> = Vec::new();
    for scenario in &opts.scenarios {
        for mode in &opts.loops {
            let dir = opts.out.join("eval").join(mode.name()).join(scenario.name());
            std::fs::create_dir_all(&dir)?;
            let mut records: Vec<EvalRecord> = Vec::new();
            let base = preset_of("stac", *scenario, opts.size, &opts.overrides)?;
            let cfg = eval_config(&base, *mode);
            crate::budget::episodes(opts.episodes, cfg.episode_steps, cfg.history_len, base.mpc.horizon + 1).check()?;
            let model = Quadrotor::new(base.quadrotor.clone())?;
            let mut entries: Vec<(String, Option<u64>, Option<PathBuf>)> = Vec::new();
            for p in &opts.policies {
                for k in 0..opts.seeds {
                    entries.push((p.clone(), Some(k), Some(run_dir(&opts.out, p, *scenario, k))));
                }
            }
            entries.push(("fixed-mpc".into(), None, None));
            entries.push(("pd".into(), None, None));
            for (policy, seed, run) in entries {
                let iteration = match &run {
                    Some(r) => Some(crate::ppo::checkpoint::read_meta(&crate::ppo::checkpoint::resolve(r)?)?.0.iteration),
                    None => None,
                };
                let file = dir.join(format!("{policy}{}.json", seed.map(|k| format!("-seed{k}")).unwrap_or_default()));
                if let Ok(text) = std::fs::read_to_string(&file)
                    && let Ok(r) = serde_json::from_str::<EvalRecord>(&text)
                    && r.final_err_m.len() == opts.episodes
                    && r.iteration == iteration
                    && r.attitude_err_std_rad.is_some()
                {
                    records.push(r);
                    continue;
                }
                say(&format!("evaluating {policy}{} on {} ({}), {} episodes", seed.map(|k| format!(" seed {k}")).unwrap_or_default(), scenario.name(), mode.describe(), opts.episodes));
                let mut ctrl = controller(run.as_deref(), &policy, &base, device)?;
                let traces = run_episodes(&model, &cfg, ctrl.as_mut(), opts.episodes, opts.eval_seed)?;
                let r = record(&policy, seed, iteration, &traces, cfg.success_radius_m);
                write_atomic(&file, serde_json::to_string(&r)?.as_bytes())?;
                records.push(r);
            }
            let mut names: Vec<String> = opts.policies.clone();
            names.extend(["fixed-mpc".to_string(), "pd".to_string()]);
            for name in names {
                let rs: Vec<&EvalRecord> = records.iter().filter(|r| r.policy == name).collect();
                let errs: Vec<f64> = rs.iter().flat_map(|r| r.final_err_m.iter().copied()).collect();
                let n = errs.len();
                let sum = |f: &dyn Fn(&EvalRecord) -> usize| rs.iter().map(|r| f(r)).sum::<usize>();
                rows.push(ResultRow {
                    scenario: scenario.name().into(),
                    mpc_state: mode.name().into(),
                    policy: name.clone(),
                    seeds: rs.len(),
                    episodes: n,
                    final_err_m: mean_interval(&errs),
                    collision_rate: wilson(sum(&|r| r.collisions), n),
                    crash_rate: wilson(sum(&|r| r.crashes), n),
                    success_rate: wilson(sum(&|r| r.successes), n),
                    attitude_err_std_rad: rs.iter().filter_map(|r| r.attitude_err_std_rad).sum::<f64>() / rs.len().max(1) as f64,
                });
            }
            evaluated.push((*scenario, *mode, records));
        }
    }
    // The best run of each policy, by the first loop's evaluation.
    let mut best_seeds = Vec::new();
    for scenario in &opts.scenarios {
        let Some((_, _, records)) = evaluated.iter().find(|(s, _, _)| s == scenario) else { continue };
        for p in &opts.policies {
            let score = |r: &EvalRecord| (r.collisions + r.crashes, r.final_err_m.iter().sum::<f64>() / r.final_err_m.len().max(1) as f64);
            let best = records
                .iter()
                .filter(|r| &r.policy == p)
                .min_by(|a, b| score(a).partial_cmp(&score(b)).unwrap_or(std::cmp::Ordering::Equal))
                .and_then(|r| r.seed);
            if let Some(k) = best {
                best_seeds.push((scenario.name().to_string(), p.clone(), k));
            }
        }
    }
    // Figures and the bundling test, for the best run of each policy and the baselines.
    let fig_dir = opts.out.join("figures");
    std::fs::create_dir_all(&fig_dir)?;
    let mut figures = Vec::new();
    let mut bundles = Vec::new();
    for scenario in &opts.scenarios {
        let base = preset_of("stac", *scenario, opts.size, &opts.overrides)?;
        let model = Quadrotor::new(base.quadrotor.clone())?;
        let dt = base.quadrotor.dt_s;
        let mut entries: Vec<(String, Option<u64>)> = best_seeds.iter().filter(|(s, _, _)| s == scenario.name()).map(|(_, p, k)| (p.clone(), Some(*k))).collect();
        entries.push(("fixed-mpc".into(), None));
        entries.push(("pd".into(), None));
        for mode in &opts.loops {
            say(&format!("figures of {} ({})", scenario.name(), mode.describe()));
            let cfg = eval_config(&base, *mode);
            let mut episodes = Vec::new();
            let mut bundle = Vec::new();
            let mut bundle_cfg = cfg.clone();
            for (policy, seed) in &entries {
                let run = seed.map(|k| run_dir(&opts.out, policy, *scenario, k));
                let mut ctrl = controller(run.as_deref(), policy, &base, device)?;
                let traces = run_episodes(&model, &cfg, ctrl.as_mut(), opts.episodes, opts.eval_seed)?;
                // One start for every bundle: the first evaluation episode's (the same for
                // every policy: the starts come from the evaluation seed).
                bundle_cfg.eval_start_m.get_or_insert(traces[0].states[0].p.into());
                // A fresh controller: nothing carried over from the 100-episode batch.
                let mut ctrl = controller(run.as_deref(), policy, &base, device)?;
                let b = run_episodes(&model, &bundle_cfg, ctrl.as_mut(), BUNDLE_ROLLOUTS, opts.eval_seed + 1)?;
                let spread = crate::eval::bundle_spread(&b);
                let last = spread.len().saturating_sub((1.0 / dt).round() as usize);
                bundles.push(BundleRow {
                    scenario: scenario.name().into(),
                    mpc_state: mode.name().into(),
                    policy: policy.clone(),
                    seed: *seed,
                    rollouts: b.len(),
                    peak_spread_m: spread.iter().copied().filter(|v| v.is_finite()).fold(0.0, f64::max),
                    final_spread_m: spread[last..].iter().sum::<f64>() / (spread.len() - last).max(1) as f64,
                    terminated: b.iter().filter(|t| t.termination.is_some()).count(),
                });
                let label = match seed {
                    Some(k) => format!("{policy} (seed {k})"),
                    None => policy.clone(),
                };
                episodes.push((label.clone(), traces));
                bundle.push((label, b));
            }
            let name = format!("validation-{}-{}.png", scenario.name(), mode.name());
            let title = format!("{}: {}, noise 0.4, disturbance 0.5, evaluation seed {}", scenario.name(), mode.describe(), opts.eval_seed);
            crate::eval::plot::plot_validation(&fig_dir.join(&name), &title, &view(&episodes), dt, FIGURE_PATHS)?;
            figures.push(format!("figures/{name}"));
            let name = format!("bundle-{}-{}.png", scenario.name(), mode.name());
            let title = format!("bundling test, {}: {} rollouts from one start, {}", scenario.name(), BUNDLE_ROLLOUTS, mode.describe());
            crate::eval::plot::plot_bundles(&fig_dir.join(&name), &title, &view(&bundle), dt)?;
            figures.push(format!("figures/{name}"));
        }
    }
    let report = Report { results: rows, bundles, best_seeds, figures };
    write_atomic(&opts.out.join("results.json"), serde_json::to_string_pretty(&report)?.as_bytes())?;
    write_atomic(&opts.out.join("results.md"), results_markdown(&report, opts).as_bytes())?;
    Ok(report)
}

/// Borrowed views of labelled traces, for the plots.
fn view(set: &[(String, Vec<EpisodeTrace>)]) -> Vec<PolicyTraces<'_>> {
    set.iter().map(|(l, t)| PolicyTraces { label: l.as_str(), traces: t.as_slice() }).collect()
}

/// `<out>/train/<policy>-<scenario>-seed<k>`.
pub fn run_dir(out: &Path, policy: &str, scenario: ScenarioKind, seed: u64) -> PathBuf {
    out.join("train").join(format!("{policy}-{}-seed{seed}", scenario.name()))
}

/// The results table as Markdown.
pub fn results_markdown(report: &Report, opts: &Options) -> String {
    let rows = &report.results;
    let mut s = format!(
        "# stac reproduce\n\n{} seed(s) × {} episodes per policy and loop, {} training iterations, size {:?}, evaluation seed {}, \
         noise 0.4, disturbance 0.5{}. 95 % intervals: Student t for the mean final error, Wilson for the rates.\n\n",
        opts.seeds,
        opts.episodes,
        opts.iterations,
        opts.size,
        opts.eval_seed,
        if opts.overrides.is_empty() { String::new() } else { format!(", presets with --set {}", opts.overrides.join(" ")) }
    );
    s += "| scenario | loop | policy | seeds × episodes | final error [m] | collisions | crashes | successes | attitude-error std [rad] |\n";
    s += "| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n";
    let pct = |i: &Interval| format!("{:.1} % [{:.1}, {:.1}]", 100.0 * i.estimate, 100.0 * i.lo, 100.0 * i.hi);
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} × {} | {:.3} [{:.3}, {:.3}] | {} | {} | {} | {:.3} |\n",
            r.scenario,
            r.mpc_state,
            r.policy,
            r.seeds,
            r.episodes.checked_div(r.seeds).unwrap_or(0),
            r.final_err_m.estimate,
            r.final_err_m.lo,
            r.final_err_m.hi,
            pct(&r.collision_rate),
            pct(&r.crash_rate),
            pct(&r.success_rate),
            r.attitude_err_std_rad
        );
    }
    if !report.bundles.is_empty() {
        s += &format!(
            "\n## Bundling test\n\n{BUNDLE_ROLLOUTS} rollouts of each policy from one start (the first evaluation episode's) under different noise \
             draws (seed {}); spread = RMS distance of the positions from the bundle's mean. Trained policies: the best run by the evaluation \
             (seeds: {}).\n\n| scenario | loop | policy | peak spread [m] | spread over the last second [m] | collided or crashed |\n| --- | --- | --- | --- | --- | --- |\n",
            opts.eval_seed + 1,
            report.best_seeds.iter().map(|(sc, p, k)| format!("{p} {sc} {k}")).collect::<Vec<_>>().join(", ")
        );
        for b in &report.bundles {
            let who = match b.seed {
                Some(k) => format!("{} (seed {k})", b.policy),
                None => b.policy.clone(),
            };
            let fin = if b.final_spread_m.is_finite() { format!("{:.3}", b.final_spread_m) } else { "— (fewer than 2 flew)".into() };
            s += &format!("| {} | {} | {who} | {:.3} | {fin} | {}/{} |\n", b.scenario, b.mpc_state, b.peak_spread_m, b.terminated, b.rollouts);
        }
    }
    if !report.figures.is_empty() {
        s += "\n## Figures\n\n";
        for f in &report.figures {
            s += &format!("- [{f}]({f})\n");
        }
    }
    s
}
