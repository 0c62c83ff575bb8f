//! The options of every `stac` subcommand: their doc comments are the `--help` text.
//! That text is written for a terminal (units in brackets, `<placeholders>`), so rustdoc's
//! link and HTML checks, which would have it escaped, are off in this module.
#![allow(rustdoc::broken_intra_doc_links, rustdoc::invalid_html_tags)]

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

use crate::device::{DEFAULT_DEVICE, DeviceChoice};
use crate::env::{MpcState, ResetMode, ScenarioKind};
use crate::mpc::LqSolver;

/// Stable Transformer-Actor-Critic MPC for a 3D quadrotor.
#[derive(Debug, Parser)]
#[command(name = "stac", version, about, long_about = None, after_long_help = DEVICE_HELP)]
pub struct Cli {
    /// Backend for tensor work: ndarray (default), flex or wgpu; flex and wgpu need a binary
    /// built with that Cargo feature (`stac --help` says more)
    #[arg(long, global = true, value_enum, default_value_t = DEFAULT_DEVICE, hide_possible_values = true)]
    pub device: DeviceChoice,
    #[command(subcommand)]
    pub command: Command,
}

/// `--device`, once, at the end of `stac --help`.
const DEVICE_HELP: &str = "Devices (--device, every subcommand):
  ndarray  Burn's NdArray CPU backend, the default: faster than Flex on this workload
           (`stac bench backends`).
  flex     Burn's Flex CPU backend (a binary built with `--features flex`).
  wgpu     Burn's wgpu backend: a GPU through Vulkan/Metal/DX12, or Mesa's lavapipe on a CPU
           (a binary built with `--features wgpu`; without a usable adapter it fails with a
           message that says what to install).
Simulation, controllers and the MPC solves run on the host in f64; the device carries the
tensor work (the networks and the MPC op's tensors).";

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Fly evaluation episodes with a baseline controller (pd, hover, fixed-mpc); print
    /// metrics, write the trajectories (CSV), the metrics (JSON) and a plot (PNG).
    Fly(FlyArgs),
    /// Print throughput figures.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Train a model preset with PPO through the differentiable MPC: a progress line per
    /// iteration, metrics.jsonl, learning.png, the resolved preset and atomic checkpoints
    /// in the output directory. Built with `--features mpi`, `mpirun -n K stac train …`
    /// trains one run as K data-parallel processes (docs/training.md).
    Train(TrainArgs),
    /// Evaluate trained checkpoints and baselines side by side (deterministic mean
    /// actions): metrics table, metrics.json and plots.
    Eval(EvalArgs),
    /// Evaluate the stability certificate (paper Theorems 1–2) of a model's network over
    /// sampled states: every constant, its worst case, the small-gain verdict (with the
    /// paper's and the sound block constants) and an empirical δISS check.
    Certify(CertifyArgs),
    /// The paper's validation as one resumable job: train stac, vanilla and acmpc for
    /// several seeds on both scenarios, evaluate every run with fixed-mpc and PD on the
    /// same episodes at the paper's noise in both loops, and write a results table with
    /// 95 % intervals (results.md, results.json). Re-running continues what it finds.
    Reproduce(ReproduceArgs),
}

/// When [`run`] started: the origin of the "first step" time that `fly` and `eval` print.
/// Options of `stac reproduce`.
#[derive(Debug, Args)]
pub struct ReproduceArgs {
    /// Output directory (train/, eval/, results.md, results.json).
    #[arg(long, default_value = "runs/reproduce")]
    pub out: PathBuf,
    /// Training seeds per policy and scenario (0, 1, …).
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Training iterations per run.
    #[arg(long, default_value_t = 40)]
    pub iterations: usize,
    /// Evaluation episodes per run and loop (the same starts and noise for every policy).
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// Seed of the evaluation starts and noise (kept apart from the training seeds).
    #[arg(long, default_value_t = 1000)]
    pub eval_seed: u64,
    /// Scenarios.
    #[arg(long, value_enum, num_args = 1.., default_values_t = [ScenarioKind::Reach, ScenarioKind::Obstacle])]
    pub scenarios: Vec<ScenarioKind>,
    /// Policies (shipped preset stems).
    #[arg(long, num_args = 1.., default_values_t = ["stac".to_string(), "vanilla".to_string(), "acmpc".to_string()])]
    pub policies: Vec<String>,
    /// Loops to evaluate in: true (the MPC on the plant state, Fig. 1) and observed.
    #[arg(long, value_enum, num_args = 1.., default_values_t = [MpcState::True, MpcState::Observed])]
    pub loops: Vec<MpcState>,
    /// Size of each run: full (the shipped CPU presets) or tiny (seconds, for trying it).
    #[arg(long, value_enum, default_value_t = crate::reproduce::Size::Full)]
    pub size: crate::reproduce::Size,
    /// Preset override applied to every trained run (repeatable), KEY=VALUE with KEY a
    /// dotted field: `--set scenario.noise=0` trains noise-free, `--set
    /// mpc.p_form=target-offset` the other P form. Evaluation noise and loops are fixed.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
}

/// Options of `stac train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Model preset: model/stac.toml (default), model/vanilla.toml, model/acmpc.toml,
    /// their `paper-` variants, the `-obstacle` variants, or a file of your own.
    #[arg(long, default_value = "model/stac.toml")]
    pub model: PathBuf,
    /// Output directory; default runs/train-<preset>-seed<S>. An existing run there is
    /// never overwritten: continue it with --resume.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Total iterations of the run (rollout + update each); default: the preset's
    /// `ppo.iterations`. With --resume, the run continues up to this many.
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Seed of the initial weights, the environments, the action noise and the shuffling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue the run in this directory from its last checkpoint (its preset and seed
    /// streams are restored; on a CPU device the metrics continue exactly as an
    /// uninterrupted run would have printed them). A run stopped before its first
    /// checkpoint starts afresh from its config.toml and seed; metrics lines of
    /// iterations after the checkpoint are recomputed.
    #[arg(long, conflicts_with_all = ["model", "out", "seed", "overrides"])]
    pub resume: Option<PathBuf>,
    /// Preset override (repeatable), KEY=VALUE with KEY a dotted field and VALUE a TOML
    /// value: `--set mpc.p_form=target-offset`, `--set scenario.noise=0` (a number sets
    /// every entry of an array). Saved with the run in config.toml.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
}

/// Options of `stac eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Checkpoints to evaluate (a run directory, its checkpoint/ directory or model.bpk);
    /// give several to compare them.
    #[arg(long, num_args = 1..)]
    pub checkpoint: Vec<PathBuf>,
    /// Baselines to fly alongside: fixed-mpc, pd, hover (repeatable).
    #[arg(long, value_enum, num_args = 1..)]
    pub controller: Vec<FlyController>,
    /// Scenario; default: the first checkpoint's (reach without checkpoints).
    #[arg(long, value_enum)]
    pub scenario: Option<ScenarioKind>,
    /// Evaluation episodes per policy (the same starts and noise for every policy).
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    #[command(flatten)]
    pub flight: FlightArgs,
    /// Output directory for metrics.json, eval.png and trajectories; default runs/eval-<scenario>.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Options of `stac certify`.
#[derive(Debug, Args)]
pub struct CertifyArgs {
    /// Model preset (`model/stac.toml`, `model/vanilla.toml`, `model/acmpc.toml`, or a
    /// file of your own); a shipped preset's name works from any directory. Default: the
    /// preset the --checkpoint was trained with, or `model/stac.toml` without one.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Network weights to certify: a checkpoint (a run directory such as
    /// checkpoints/stac-reach-cpu, its checkpoint/ directory, or its model.bpk); default:
    /// the preset's initial weights drawn from --seed. The MPC is --model's (the
    /// checkpoint's own without --model).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Scenario to sample states from; default: the preset's.
    #[arg(long, value_enum)]
    pub scenario: Option<ScenarioKind>,
    /// The controllers' state: `true` (the plant state: Fig. 1's loop, the noise only on
    /// the network's input) or `observed` (x̃: the noise reaches the MPC too); default: the
    /// preset's (a checkpoint's: the loop it was trained for).
    #[arg(long, value_enum)]
    pub mpc_state: Option<MpcState>,
    /// Environments flown to sample states (training resets, the scenario's noise).
    #[arg(long, default_value_t = 32)]
    pub samples: usize,
    /// Steps each environment flies; states are taken at --snapshots evenly spaced steps.
    #[arg(long, default_value_t = 100)]
    pub steps: usize,
    /// Sampling times per environment (the first is the reset).
    #[arg(long, default_value_t = 5)]
    pub snapshots: usize,
    /// Random input pairs of the empirical block check.
    #[arg(long, default_value_t = 2048)]
    pub pairs: usize,
    /// Seed of the initial weights, the starts, the noise and the pairs.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Trajectories (the first sampled environments) along which the variational equation
    /// gives the multi-step gain ‖∂x_N/∂x_0‖ of the flown loop; 0 skips it.
    #[arg(long, default_value_t = 8)]
    pub multistep: usize,
    /// The episode step at which the variational equation starts (default 0, the reset):
    /// e.g. `--steps 200 --multistep-from 100` measures the flown loop over 100 steps once
    /// the trajectories have reached the target.
    #[arg(long, default_value_t = 0)]
    pub multistep_from: usize,
    /// Also write the report as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Print the full table (every constant of every column); by default one screen: the
    /// domain, a table of the verdicts (kind, result, states, runs, ε, what blocks each),
    /// ending on one line saying what holds and of what kind.
    #[arg(long)]
    pub full: bool,
    /// Preset override (repeatable), KEY=VALUE with KEY a dotted field: what a preset
    /// change would do to the certificate, e.g. `--set net.ln_epsilon=1` (initial weights;
    /// a checkpoint must match the overridden [net]) or `--set mpc.q_floor_fraction=0.9`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
}

/// Controllers `stac fly` can use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum FlyController {
    /// Cascaded position/attitude PD (src/control/pd.rs); it does not know the obstacle.
    Pd,
    /// Open loop at the hover input: what the plant does alone.
    Hover,
    /// The MPC with its default (raw = 0) weights and no network (preset `[mpc]`).
    FixedMpc,
}

/// Options of `stac fly`.
#[derive(Debug, Args)]
pub struct FlyArgs {
    /// Controller to fly.
    #[arg(long, value_enum, default_value_t = FlyController::Pd)]
    pub controller: FlyController,
    /// Scenario: selects the shipped preset model/<scenario>.toml unless --preset is given.
    #[arg(long, value_enum, default_value_t = ScenarioKind::Reach)]
    pub scenario: ScenarioKind,
    /// Model preset to read instead of the shipped model/<scenario>.toml (its `kind` wins
    /// over --scenario); `--preset` is the same option's older name.
    #[arg(long = "model", alias = "preset", value_name = "FILE")]
    pub preset: Option<PathBuf>,
    /// Number of evaluation episodes (run as one batch).
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    #[command(flatten)]
    pub flight: FlightArgs,

    /// Output directory (created); default runs/fly-<scenario>-<controller>.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

/// `stac bench` subcommands.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Environment steps per second of the batched simulator (training resets,
    /// noise and disturbance at the preset's levels, automatic resets).
    Env(BenchEnvArgs),
    /// Forward + backward passes per second of an MLP on each backend (the measurement
    /// behind the default --device).
    Backends(BenchBackendsArgs),
    /// MPC solves per second: host forward, host forward + IFT backward, and the Burn op
    /// on --device (forward untracked, forward + backward under autodiff). Fixed-mpc
    /// weights, reach problems from random starts.
    Mpc(BenchMpcArgs),
    /// Rollout and update throughput of a model preset at its own size (e.g. the paper
    /// size, model/paper-stac.toml) without running whole iterations.
    Train(BenchTrainArgs),
}

/// Options of `stac bench mpc`.

/// [`LqSolver`] as a command-line value (the library's enum does not depend on clap).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LqSolverArg {
    /// Exact Riccati recursion (default); the backward reuses its factorisation.
    Riccati,
    /// Block-Jacobi PCG on the dual Schur complement (src/mpc/pcg.rs), `pcg_max_iters`
    /// iterations (paper: 20); the backward runs PCG on the adjoint problem. The final
    /// relative residuals are reported with the solver statistics.
    Pcg,
}

/// [`TerminalCost`](crate::mpc::TerminalCost) as a command-line value.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum TerminalCostArg {
    /// ω_Tᵀ diag(Q_T) ω_T + P_Tᵀ ω_T + e_Tᵀ M e_T, with M the DARE solution at hover for
    /// the running weights `q_stage` (src/mpc/quadrotor/problem.rs, `terminal_metric`): the
    /// cost-to-go of the infinite-horizon LQR, so the horizon's end stands in for the rest
    /// of the flight. M is a constant; the network's Q_T and P_T act on top of it.
    Dare,
    /// ω_Tᵀ diag(Q_T) ω_T + P_Tᵀ ω_T alone, the paper's form (and that of the checkpoints
    /// trained before `dare` became the default).
    Diagonal,
}

impl From<TerminalCostArg> for crate::mpc::TerminalCost {
    fn from(a: TerminalCostArg) -> Self {
        match a {
            TerminalCostArg::Dare => Self::Dare,
            TerminalCostArg::Diagonal => Self::Diagonal,
        }
    }
}

impl From<LqSolverArg> for LqSolver {
    fn from(a: LqSolverArg) -> Self {
        match a {
            LqSolverArg::Riccati => LqSolver::Riccati,
            LqSolverArg::Pcg => LqSolver::Pcg,
        }
    }
}
#[derive(Debug, Args)]
pub struct BenchMpcArgs {
    /// Problems per batch.
    #[arg(long, default_value_t = 2048)]
    pub batch: usize,
    /// SQP iteration counts to time, comma-separated (one row each).
    #[arg(long, value_delimiter = ',', default_values_t = [1, 2, 3, 5])]
    pub iterations: Vec<usize>,
    /// LQ solver.
    #[arg(long, value_enum, default_value_t = LqSolverArg::Riccati)]
    pub solver: LqSolverArg,
    /// PCG iterations (with --solver pcg).
    #[arg(long, default_value_t = 20)]
    pub pcg_iters: usize,
    /// Timed batches per figure.
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// Terminal cost (default: the reach preset's, `dare`): `diagonal` times the paper's
    /// form alone, to measure what the DARE term costs.
    #[arg(long, value_enum)]
    pub terminal_cost: Option<TerminalCostArg>,
}

/// Options of `stac bench train`.
#[derive(Debug, Args)]
pub struct BenchTrainArgs {
    /// Model preset whose [ppo] size (n_envs, minibatch size) is measured.
    #[arg(long, default_value = "model/stac.toml")]
    pub model: PathBuf,
    /// Rollout steps timed (of every environment); the update draws its minibatches from them.
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
    /// Minibatch updates timed (each of the preset's minibatch size, capped by the samples).
    #[arg(long, default_value_t = 2)]
    pub minibatches: usize,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Options of `stac bench env`.
#[derive(Debug, Args)]
pub struct BenchEnvArgs {
    /// Environments in the batch.
    #[arg(long, default_value_t = 2048)]
    pub envs: usize,
    /// Batch steps to time (each pass).
    #[arg(long, default_value_t = 200)]
    pub steps: usize,
    /// Scenario whose shipped preset is used.
    #[arg(long, value_enum, default_value_t = ScenarioKind::Reach)]
    pub scenario: ScenarioKind,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Options of `stac bench backends`.
#[derive(Debug, Args)]
pub struct BenchBackendsArgs {
    /// Batch sizes of the MLP workload (comma-separated).
    #[arg(long, value_delimiter = ',', default_values_t = [256, 1024, 4096])]
    pub batch: Vec<usize>,
    /// Timed forward + backward passes per backend, batch and repetition.
    #[arg(long, default_value_t = 10)]
    pub iters: usize,
    /// Repetitions (interleaved across backends; the best rate is kept).
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Also time wgpu (skipped with its reason when no adapter is usable).
    #[arg(long)]
    pub wgpu: bool,
}

/// The flight conditions `stac fly` and `stac eval` share: noise, disturbance, seed, loop
/// and starts.
#[derive(Args, Clone, Copy, Debug)]
pub struct FlightArgs {
    /// Observation-noise bound for all 12 tangent components (x̃ = x ⊞ n, n ~ U(−X, X));
    /// default: the preset's (paper: 0.4).
    #[arg(long, value_name = "X")]
    pub noise: Option<f64>,
    /// Process-disturbance bound for all 12 tangent components (x⁺ = Φ(x, u) ⊞ Δt·d,
    /// d ~ U(−X, X)); default: the preset's (paper: 0.5).
    #[arg(long, value_name = "X")]
    pub disturbance: Option<f64>,
    /// Seed of every random draw (starts, noise, disturbance).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The controllers' state: `true` (the plant state: Fig. 1's loop, the noise only on
    /// the network's input) or `observed` (x̃: the noise reaches the MPC too); default: the
    /// preset's (a checkpoint's: the loop it was trained for).
    #[arg(long, value_enum)]
    pub mpc_state: Option<MpcState>,
    #[command(flatten)]
    pub starts: StartsArg,
}

/// `--starts` of `stac fly` and `stac eval`.
#[derive(Args, Clone, Copy, Debug)]
pub struct StartsArg {
    /// Where the episodes start: `eval` (the paper's fixed starts and targets) or `train`
    /// (the training reset distribution: random starts and targets, on `obstacle` the
    /// sphere at their midpoint, without the share of evaluation geometry that
    /// `scenario.train_eval_fraction` mixes into training), to see what the controller does
    /// where PPO collects its data.
    #[arg(long = "starts", value_name = "STARTS", value_enum, default_value_t = ResetMode::Eval)]
    pub mode: ResetMode,
}

impl StartsArg {
    /// The scenario the episodes are drawn from: `train` is the plain training
    /// distribution for every policy, whatever share of evaluation geometry the first
    /// checkpoint's training mixed in.
    pub(super) fn apply(&self, cfg: &mut crate::env::ScenarioConfig) {
        if self.mode == ResetMode::Train {
            cfg.train_eval_fraction = 0.0;
        }
    }
}

