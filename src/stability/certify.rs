//! `stac certify`: every constant of the certificate over a sampled set of states, the
//! small-gain verdict and an empirical δISS check.
//!
//! Sampling: `samples` environments of the preset's scenario with training resets
//! (seeded) fly the policy's deterministic mean under the scenario's noise and
//! disturbance, with automatic resets, for `steps` steps; at `snapshots` evenly spaced
//! steps (the first is the reset) every environment contributes its observation history,
//! x̃, the network's Q and P and the MPC solve. The worst case of each constant is taken
//! over these samples. Solves that fell back to hover carry no linearisation and are
//! counted and left out.
//!
//! Empirical check: (1) the block f(z, p) on `pairs` random input pairs in [-1, 1]^{L×D}
//! (z perturbed, p perturbed, both; perturbation sizes 10⁻³ to 1; half of them with
//! nearly constant rows, where the LayerNorm is steepest) — the largest observed
//! |δf|_max / (A_δ |δz|_max + B_δ |δp|_max), for the sound and the paper's constants;
//! above 1 means the bound is violated. (2) the closed loop: two copies of `samples`
//! evaluation-free training episodes with the same start and target and different noise
//! and disturbance draws; the spread max_t |p¹_t − p²_t|∞ of the positions.
//!
//! At every sample the exact Jacobians of the solve (four IFT backward passes) and their
//! chains through the parameterisation and the network (autodiff) also give the tight
//! column ([`super::tight`]) and the local certificate of the flown loop ([`super::local`]),
//! reported by [`super::tight_report`].

use serde::Serialize;

use burn::tensor::{Tensor, TensorData};

use super::bounds::{BoundForm, network_bounds, scalar};
use super::local::{MultiStep, SampleStep, Variational, local_sample, step_blocks};
use super::metric::{DareOptions, Mat12, MpcBounds, mpc_bounds};
use super::tight::{mpc_tight, network_tight, raw_jacobians};
use super::tight_report::{LocalReport, SoundInputs, TightReport, local_report, tight_report};
use super::tight_text::{format_multistep, format_tight};
use super::domain::CertDomain;
use super::regulariser::{MpcSamples, regulariser_term};
pub use super::block_check::{check_block, check_block_scaled};
pub use super::flown::{FlownJacobians, flown_jacobians, loop_spread, variational_step};
use super::flown::inputs_of;
use super::{Margin, NetScalars, StabilityConfig, margin};
use crate::env::{BatchEnv, ResetMode, ScenarioConfig, StepOutcome};
use crate::mpc::VecW;
use crate::nets::policy::NetPolicy;
use crate::quadrotor::Quadrotor;
use crate::rng::EnvRng;

/// What `stac certify` samples.
#[derive(Clone, Debug, PartialEq)]
pub struct CertifyOptions {
    /// Environments flown.
    pub samples: usize,
    /// Steps each flies.
    pub steps: usize,
    /// Evenly spaced sampling times (≥ 1; the first is the reset).
    pub snapshots: usize,
    /// Random input pairs of the block check.
    pub pairs: usize,
    /// Seed of starts, noise and pairs.
    pub seed: u64,
    /// Trajectories (the first of the sampled environments) followed by the variational
    /// equation ([`super::local::Variational`]); 0: none.
    pub multistep: usize,
    /// The step at which the variational equation starts (0: the reset; later: where the
    /// trajectories have reached the target, to measure the loop near it).
    pub multistep_from: usize,
}

impl Default for CertifyOptions {
    fn default() -> Self {
        Self { samples: 32, steps: 100, snapshots: 5, pairs: 2048, seed: 0, multistep: 8, multistep_from: 0 }
    }
}

/// Horizons of the multi-step gain (those up to the flown steps, and the last step).
fn multistep_horizons(steps: usize) -> Vec<usize> {
    let mut h: Vec<usize> = [10, 25, 50, 100, 200].into_iter().filter(|v| *v <= steps).collect();
    if steps > 0 && h.last() != Some(&steps) {
        h.push(steps);
    }
    h
}

pub use super::report::{BlockCheck, BlockReport, LoopSpread, MarginReport, Spread, TightBlockCheck};
use super::report::margin_summary;

/// Everything `stac certify` prints.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CertifyReport {
    /// The model preset's name or path.
    pub model: String,
    /// Network variant.
    pub memoryless: bool,
    /// The `[stability]` section used.
    pub sigma_min: f64,
    /// Regulariser coefficient and target.
    pub coef: f64,
    /// s_target.
    pub s_target: f64,
    /// ratio_target (the tight form's aim).
    pub ratio_target: f64,
    /// The form the headline margin uses.
    pub headline: BoundForm,
    /// The regulariser's form.
    pub form: super::RegulariserForm,
    /// Block constants (None: memoryless).
    pub block: Option<BlockReport>,
    /// L_Γ.
    pub l_gamma: f64,
    /// L_Ψ.
    pub l_psi: f64,
    /// Samples evaluated / left out (fallbacks, DARE failures).
    pub samples: usize,
    /// Left out.
    pub skipped: usize,
    /// μ₂.
    pub mu2: Spread,
    /// μ_H.
    pub mu_h: Spread,
    /// λ_max(M_0).
    pub m_max: Spread,
    /// λ_min(M_0).
    pub m_min: Spread,
    /// κ(M_0).
    pub kappa: Spread,
    /// ρ_mpc.
    pub rho: Spread,
    /// λ_max(M_0^{-½} A_clᵀ M_1 A_cl M_0^{-½}) / ρ² (Lemma 3 needs ≤ 1).
    pub lemma3_ratio: Spread,
    /// ‖B_0‖₂.
    pub b_norm: Spread,
    /// ‖J‖_{∞→2}.
    pub j_norm: Spread,
    /// S_Y.
    pub s_y: Spread,
    /// DARE relative residual.
    pub dare_residual: Spread,
    /// The margin with the sound and the paper's block constants.
    pub sound: MarginReport,
    /// ...
    pub paper: MarginReport,
    /// The regulariser's value on the samples.
    pub regulariser: f64,
    /// Empirical block check (None: memoryless).
    pub block_check: Option<BlockCheck>,
    /// Closed-loop spread.
    pub loop_spread: LoopSpread,
    /// The tight column ([`super::tight`]).
    pub tight: TightReport,
    /// The local certificate of the flown loop ([`super::local`]).
    pub local: LocalReport,
    /// The variational equation along flown trajectories (multi-step gains).
    pub multistep: MultiStep,
    /// The flown loop in one metric near the target ([`super::common_metric`]).
    pub near: NearTarget,
    /// The domain X̃ the constants and verdicts cover.
    pub domain: CertDomain,
    /// How many sampled states the verdicts cover.
    pub coverage: Coverage,
    /// Every verdict with its kind, in the order printed.
    pub verdicts: Vec<Verdict>,
}

pub use super::verdict::{Coverage, NearTarget, RUN_CONFIDENCE, RunCheck, Verdict, VerdictKind};
use super::verdict::{SampleRuns, verdicts};

/// The metric shift of one sample ([`super::tight::metric_shift`]).
#[derive(Clone, Copy, Debug)]
enum Shift {
    /// c at the next step of the loop.
    Measured(f64),
    /// The episode ended at the sample: there is no next step (left out).
    Ended,
    /// The next state's metric could not be formed (counts against).
    Unevaluated,
}

/// Fills the tight report's metric-shift rows: 1 − c (ρ + γ) at each measured sample, and
/// the runs of the measured and unevaluated ones.
fn with_shift(report: &mut TightReport, net: &super::tight::NetworkTight, mpc: &[super::tight::MpcTight], bounds: &[MpcBounds], shifts: &[Shift], runs: &mut SampleRuns) {
    let mut cs = Vec::new();
    let mut ss = Vec::new();
    for ((m, shift), run) in mpc.iter().zip(shifts).zip(&runs.evaluated) {
        match shift {
            Shift::Measured(c) => {
                cs.push(*c);
                ss.push(super::tight::shifted_static_margin(net, m, *c));
                runs.shift_measured.push(*run);
            }
            Shift::Ended => report.shift_ended += 1,
            Shift::Unevaluated => {
                report.shift_unevaluated += 1;
                runs.shift_unevaluated.push(*run);
            }
        }
    }
    report.shift = Spread::of(cs.iter().copied());
    report.shift_horizon = Spread::of(bounds.iter().filter_map(|m| super::tight::metric_shift(&m.m1, &m.m0)));
    report.shift_measured = cs.len();
    report.shift_s = Spread::of(ss.iter().copied());
    report.shift_certified = ss.iter().filter(|s| **s > 0.0).count();
    report.shift_passes = ss.iter().map(|s| *s > 0.0).collect();
}

fn margin_report(net: &NetScalars, mpc: &[MpcBounds], skipped: usize) -> MarginReport {
    let ms: Vec<Margin> = mpc.iter().map(|m| margin(net, m)).collect();
    let rho = mpc.iter().map(|x| x.rho).fold(0.0, f64::max);
    margin_summary(net, &ms, rho, skipped)
}

/// Evaluates the certificate of `policy`'s network (see the module doc).
pub fn certify(
    name: &str,
    policy: &mut NetPolicy,
    model: &Quadrotor,
    scenario: &ScenarioConfig,
    stability: &StabilityConfig,
    opts: &CertifyOptions,
) -> anyhow::Result<CertifyReport> {
    anyhow::ensure!(opts.samples >= 1 && opts.snapshots >= 1, "--samples and --snapshots must be at least 1");
    anyhow::ensure!(opts.multistep_from < opts.steps || opts.multistep == 0, "--multistep-from ({}) must be below --steps ({})", opts.multistep_from, opts.steps);
    let device = policy.device.clone();
    let gains = crate::nets::policy::observation_gains(policy.obs.as_ref(), scenario.kind == crate::env::ScenarioKind::Obstacle);
    let bounds = network_bounds(&policy.net, &stability.domain.sound_entry_gains(&gains), &policy.cost, scenario.history_len, stability.sigma_min);
    let block = bounds.block.as_ref().map(BlockReport::new);
    // Sampling.
    let n = opts.samples;
    let mut rng = EnvRng::new(opts.seed, n);
    let mut env = BatchEnv::new(model.clone(), scenario.clone(), ResetMode::Train, n, true, &mut rng)?;
    let every = if opts.snapshots > 1 { (opts.steps / (opts.snapshots - 1)).max(1) } else { usize::MAX };
    let mut mpc: Vec<MpcBounds> = Vec::new();
    let mut tight = Vec::new();
    let mut local = Vec::new();
    // The flown step's blocks at the samples near the target, and how many lie farther.
    let mut near = Vec::new();
    let mut farther = 0;
    // The run (environment) of every sampled state, for the run-level bounds.
    let mut runs = SampleRuns { protocol: format!("training resets, {} steps, {} snapshots", opts.steps, opts.snapshots), ..Default::default() };
    let mut near_run = Vec::new();
    // The metric shift: each sample's M_1 waits for the next step's M_0 of its environment.
    let mut shifts: Vec<Shift> = Vec::new();
    let mut pending: Vec<(usize, usize, Mat12)> = Vec::new();
    let mut q_rows: Vec<f32> = Vec::new();
    let mut skipped = 0;
    // Sampled states whose observation history leaves X̃ (by tilt, by yaw error): not
    // covered by the network's constants, so left out of every constant and verdict and
    // counted.
    let mut outside = [0usize; 2];
    let domain = stability.domain;
    let mut raw_hist = vec![0f32; n * scenario.history_len * crate::env::OBS_DIM];
    let stages = policy.mpc.horizon + 1;
    let mut out = vec![StepOutcome::default(); n];
    let k_var = opts.multistep.min(n);
    let mut variational = Variational::new(k_var, scenario.history_len);
    let dare = DareOptions::default();
    let l = scenario.history_len;
    let observed = scenario.mpc_state == crate::env::MpcState::Observed;
    // The normaliser's 1/σ_j of the raw observation (the local Jacobian's N).
    let inv_std: Vec<f32> = match &policy.obs {
        Some(norm) => norm.stats.var.iter().map(|v| (1.0 / (v + norm.config.epsilon).sqrt()) as f32).collect(),
        None => vec![1.0; crate::env::OBS_DIM],
    };
    // Progress on a terminal only (one line, rewritten): logs and tests see none of it.
    let tty = { use std::io::IsTerminal; std::io::stderr().is_terminal() };
    // One step past `steps` when the last snapshot's samples wait for their next M_0.
    for step in 0..=opts.steps + 1 {
        if step > opts.steps && pending.is_empty() {
            break;
        }
        if tty {
            eprint!("\r  step {step}/{} of the flown loop, {} of {} states sampled ", opts.steps, mpc.len() + skipped + outside[0] + outside[1], n * opts.snapshots);
        }
        let eval = policy.evaluate(&env);
        for (i, idx, m1) in pending.drain(..) {
            shifts[idx] = if out[i].done() {
                Shift::Ended
            } else {
                let stage = |v: &[f32], s: usize| VecW::from_fn(|k, _| v[(i * stages + s) * 16 + k] as f64);
                let q: Vec<VecW> = (0..stages).map(|s| stage(&eval.q, s)).collect();
                let p: Vec<VecW> = (0..stages).map(|s| stage(&eval.p, s)).collect();
                mpc_bounds(model, &eval.solutions[i], &q, &p, &eval.batch.references[i], &dare)
                    .ok()
                    .and_then(|next| super::tight::metric_shift(&m1, &next.m0))
                    .map_or(Shift::Unevaluated, Shift::Measured)
            };
        }
        if step > opts.steps {
            break;
        }
        let snapshot = step % every == 0 && mpc.len() + skipped + outside[0] + outside[1] < n * opts.snapshots;
        let following = step >= opts.multistep_from && step < opts.steps;
        let wanted = if snapshot { n } else if following { k_var } else { 0 };
        // One set of exact Jacobians per step serves the snapshot and the variational step.
        let jac = (wanted > 0).then(|| flown_jacobians(policy, &env, &eval, wanted));
        if let (true, Some(jac)) = (snapshot, &jac) {
            let hist_t = Tensor::<3>::from_data(TensorData::new(jac.hist.clone(), [n, l, crate::env::OBS_DIM]), &device);
            let raw: Vec<f32> = policy.net.heads(hist_t).raw.into_data().iter::<f32>().collect();
            let (jacs, hist_jacs) = (&jac.mpc, &jac.history);
            let raw_jacs = raw_jacobians(&policy.cost, &raw, jacs, &device);
            env.write_history(&mut raw_hist)?;
            let row_len = scenario.history_len * crate::env::OBS_DIM;
            for i in 0..n {
                if let Some(why) = domain.outside_history(&raw_hist[i * row_len..(i + 1) * row_len]) {
                    outside[why as usize] += 1;
                    continue;
                }
                let stage = |v: &[f32], s: usize| VecW::from_fn(|k, _| v[(i * stages + s) * 16 + k] as f64);
                let q: Vec<VecW> = (0..stages).map(|s| stage(&eval.q, s)).collect();
                let p: Vec<VecW> = (0..stages).map(|s| stage(&eval.p, s)).collect();
                match mpc_bounds(model, &eval.solutions[i], &q, &p, &eval.batch.references[i], &dare) {
                    Ok(m) => {
                        tight.push(mpc_tight(&m, &jacs[i], &raw_jacs[i]));
                        let u = policy.scaling.denormalise(&eval.mean[i]);
                        let sample = SampleStep { state: env.state(i), noisy: env.observed(i), input: &u, target: env.target(i), obstacle: env.obstacle(i), observed };
                        match local_sample(model, &sample, &m, &jacs[i].du_dx, &hist_jacs[i], &inv_std) {
                            Some(ls) => {
                                runs.flown.push(i);
                                runs.flown_certified.push(ls.s > 0.0);
                                runs.flown_stable.push(ls.loop_spectral_radius < 1.0);
                                local.push(ls);
                            }
                            None => runs.flown_missing.push(i),
                        }
                        if (env.state(i).p - env.target(i).p).norm() <= domain.near_radius_m && env.state(i).v.norm() <= domain.near_speed_max_m_s {
                            let (f, _, rows) = step_blocks(model, &sample, &jacs[i].du_dx, &hist_jacs[i], &inv_std);
                            let yaw = env.target(i).yaw_rad;
                            let to_target = |x: &Mat12| super::common_metric::target_frame(x, yaw);
                            near.push(super::common_metric::NearSample { f: to_target(&f), rows: rows.iter().map(to_target).collect() });
                            near_run.push(i);
                        } else {
                            farther += 1;
                        }
                        pending.push((i, mpc.len(), m.m1));
                        shifts.push(Shift::Unevaluated);
                        mpc.push(m);
                        runs.evaluated.push(i);
                        q_rows.extend_from_slice(&eval.q[i * stages * 16..(i + 1) * stages * 16]);
                    }
                    Err(_) => {
                        skipped += 1;
                        runs.unevaluated.push(i);
                    }
                }
            }
        }
        if let (true, Some(jac)) = (following, &jac) {
            variational_step(policy, model, &env, &eval, jac, &inv_std, &mut variational);
        }
        if step < opts.steps || !pending.is_empty() {
            let u = inputs_of(policy, &eval.mean);
            env.step(&u, &mut rng, &mut out)?;
            // The extra step for the metric shift is past the variational horizon: a
            // trajectory that ends there flew the whole of it.
            for (i, o) in out.iter().enumerate().take(k_var).filter(|_| step < opts.steps) {
                if o.done() {
                    variational.stop(i);
                }
            }
        }
    }
    if tty {
        eprintln!("\r  {} states sampled; the block check and the loop spread follow{:20}", mpc.len() + skipped + outside[0] + outside[1], "");
    }
    let sound_scalars = NetScalars::from_bounds(&bounds, BoundForm::Sound);
    let paper_scalars = NetScalars::from_bounds(&bounds, BoundForm::Paper);
    // The trainer's regulariser, on the certificate's samples.
    let samples = MpcSamples { rows: (0..mpc.len()).collect(), bounds: mpc, tight };
    let q = Tensor::<3>::from_data(TensorData::new(q_rows, [samples.rows.len(), stages, 16]), &device);
    let regulariser_value =
        regulariser_term(&policy.net, stability, &gains, &policy.cost, scenario.history_len, &samples, q, &mut Default::default()).map_or(f64::NAN, |(r, _)| scalar(&r));
    let MpcSamples { bounds: mpc, tight, .. } = samples;
    let spread = |f: &dyn Fn(&MpcBounds) -> f64| Spread::of(mpc.iter().map(f));
    let net_tight = network_tight(&policy.net, &gains, stability.domain.obs_state_gain_l2());
    let block_check = policy.net.block.as_ref().zip(block.as_ref()).map(|(b, r)| {
        let tight = net_tight.block.as_ref().map(|t| [t.a_delta, t.b_delta]);
        check_block_scaled(b, scenario.history_len, [r.a_delta, r.b_delta], tight, opts.pairs, opts.seed, policy.net.token_scale as f32, &device)
    });
    let loop_spread = loop_spread(policy, model, scenario, n, opts.steps, opts.seed)?;
    let sound = margin_report(&sound_scalars, &mpc, skipped);
    let paper = margin_report(&paper_scalars, &mpc, skipped);
    let tight = {
        let mut report = tight_report(&net_tight, &tight, &SoundInputs { block: block.as_ref(), net: &sound_scalars, margin: &sound, mpc: &mpc, skipped });
        with_shift(&mut report, &net_tight, &tight, &mpc, &shifts, &mut runs);
        report
    };
    let local = local_report(&local);
    let coverage = Coverage { evaluated: mpc.len(), skipped, outside_tilt: outside[0], outside_yaw: outside[1] };
    // The metric is fitted to the even runs' samples near the target and checked on the odd
    // runs' (a check on the samples it was fitted to bounds nothing beyond them).
    let samples = near.len();
    let (fit, check): (Vec<_>, Vec<_>) = near.into_iter().zip(near_run).partition(|(_, r)| r % 2 == 0);
    let (fit, _): (Vec<_>, Vec<_>) = fit.into_iter().unzip();
    let (check, held_out_runs): (Vec<_>, Vec<_>) = check.into_iter().unzip();
    runs.near_held_out = held_out_runs;
    let metric = super::common_metric::common_metric_held_out(&fit, &check);
    let near = NearTarget { radius_m: domain.near_radius_m, speed_max_m_s: domain.near_speed_max_m_s, samples, farther, held_out: check.len(), metric };
    let verdicts = verdicts(&runs, &coverage, block.as_ref(), &net_tight, &sound, &paper, &tight, &local, &near, bounds.block.is_none());
    Ok(CertifyReport {
        model: name.to_string(),
        memoryless: bounds.block.is_none(),
        sigma_min: stability.sigma_min,
        coef: stability.coef,
        s_target: stability.s_target,
        ratio_target: stability.ratio_target,
        headline: stability.bounds,
        form: stability.form,
        block,
        l_gamma: sound_scalars.l_gamma,
        l_psi: sound_scalars.l_psi,
        samples: mpc.len(),
        skipped,
        mu2: spread(&|m| m.mu2),
        mu_h: spread(&|m| m.mu_h),
        m_max: spread(&|m| m.m_max),
        m_min: spread(&|m| m.m_min),
        kappa: spread(&|m| m.kappa),
        rho: spread(&|m| m.rho),
        lemma3_ratio: spread(&|m| m.lemma3 / (m.rho * m.rho)),
        b_norm: spread(&|m| m.b_norm),
        j_norm: spread(&|m| m.j_norm),
        s_y: spread(&|m| m.s_y),
        dare_residual: spread(&|m| m.dare_residual),
        sound,
        paper,
        regulariser: regulariser_value,
        block_check,
        tight,
        local,
        near,
        domain,
        coverage,
        verdicts,
        multistep: MultiStep { from_step: opts.multistep_from, ..variational.report(&multistep_horizons(opts.steps - opts.multistep_from)) },
        loop_spread,
    })
}

/// The report as a table.
pub fn format_report(r: &CertifyReport) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let e = |x: f64| format!("{x:.4e}");
    let _ = writeln!(s, "stability certificate of {} ({})", r.model, if r.memoryless { "memoryless network" } else { "δISS Transformer" });
    let _ = writeln!(s, "norms: signals |·|_max, weights ‖W‖∞ = max column abs sum of W [d_in, d_out] (y = x W)");
    let _ = writeln!(s, "\nnetwork (weights only)                     paper          sound");
    if let Some(b) = &r.block {
        let _ = writeln!(s, "  ‖c‖∞  LayerNorm scale                    {:>12}", e(b.ln_scale));
        let _ = writeln!(s, "  L_g   LayerNorm (σ_min = {:<6})         {:>12}   {:>12}", r.sigma_min, e(b.ln[0]), e(b.ln[1]));
        let _ = writeln!(s, "  α₂ + Π‖W_FFN‖∞                           {:>12}   {:>12}", e(b.ffn), e(b.ffn));
        let _ = writeln!(s, "  L_MHA,z                                  {:>12}   {:>12}", e(b.mha_z[0]), e(b.mha_z[1]));
        let _ = writeln!(s, "  L_MHA,p                                  {:>12}   {:>12}", e(b.mha_p[0]), e(b.mha_p[1]));
        let _ = writeln!(s, "  A_δ   (Theorem 1 needs < 1)              {:>12}   {:>12}", e(b.a_delta[0]), e(b.a_delta[1]));
        let _ = writeln!(s, "  B_δ                                      {:>12}   {:>12}", e(b.b_delta[0]), e(b.b_delta[1]));
    }
    let _ = writeln!(s, "  L_Γ   features (× observation gain)      {:>12}", e(r.l_gamma));
    let _ = writeln!(s, "  L_Ψ   actor head and parameterisation    {:>12}", e(r.l_psi));
    let c = &r.coverage;
    let _ = writeln!(s, "\ndomain {}", r.domain.describe());
    let _ = writeln!(
        s,
        "  sampled states: {} in X̃ evaluated, {} in X̃ not evaluable (count against every sampled verdict), {} outside X̃ (tilt {}, yaw error {}; not covered)",
        c.evaluated,
        c.skipped,
        c.outside_tilt + c.outside_yaw,
        c.outside_tilt,
        c.outside_yaw
    );
    let _ = writeln!(s, "\nMPC side over {} samples in X̃ ({} left out)  mean           worst", r.samples, r.skipped);
    let row = |s: &mut String, name: &str, sp: &Spread, worst_is_max: bool| {
        let _ = writeln!(s, "  {name:<40} {:>12}   {:>12}", e(sp.mean), e(if worst_is_max { sp.max } else { sp.min }));
    };
    row(&mut s, "μ₂ = λ_min(Q_x,0)", &r.mu2, false);
    row(&mut s, "μ_H = min_i λ_min(Q_i)", &r.mu_h, false);
    row(&mut s, "m̄ = λ_max(M_0)", &r.m_max, true);
    row(&mut s, "λ_min(M_0)", &r.m_min, false);
    row(&mut s, "κ(M_0)", &r.kappa, true);
    row(&mut s, "ρ_mpc = √(1 − μ₂/m̄)", &r.rho, true);
    let slack = Spread { mean: 1.0 - r.rho.mean, min: 1.0 - r.rho.max, max: 1.0 - r.rho.min };
    row(&mut s, "1 − ρ_mpc", &slack, false);
    row(&mut s, "Lemma 3: λ_max(A_clᵀM_1A_cl, M_0)/ρ² ≤ 1", &r.lemma3_ratio, true);
    row(&mut s, "‖B_0‖₂", &r.b_norm, true);
    row(&mut s, "‖J‖_{∞→2} = ‖2|ω*| + 1‖₂", &r.j_norm, true);
    row(&mut s, "S_Y ≤ √m̄ ‖B_0‖₂ ‖J‖_{∞→2} / (2 μ_H)", &r.s_y, true);
    row(&mut s, "DARE relative residual (SDA)", &r.dare_residual, true);
    let forms: &[(&str, &MarginReport)] = if r.memoryless { &[("memoryless", &r.sound)] } else { &[("sound", &r.sound), ("paper", &r.paper)] };
    for (label, m) in forms {
        if r.memoryless {
            let _ = writeln!(s, "\nsmall gain, memoryless network (no block: d_M⁺ ≤ (ρ + γ_z γ_x) d_M)");
            row(&mut s, "γ_z = S_Y L_Ψ", &m.gamma_z, true);
            row(&mut s, "γ_x = L_Γ / √λ_min(M_0)", &m.gamma_x, true);
            row(&mut s, "s = 1 − ρ − γ_z γ_x", &m.s, false);
        } else {
            let _ = writeln!(s, "\nsmall gain, {label} block constants (A_δ = {}, B_δ = {})", e(m.a_delta), e(m.b_delta));
            row(&mut s, "γ_z = S_Y L_Ψ A_δ", &m.gamma_z, true);
            row(&mut s, "γ_x = B_δ L_Γ / √λ_min(M_0)", &m.gamma_x, true);
            row(&mut s, "s = (1 − ρ)(1 − A_δ) − γ_z γ_x", &m.s, false);
        }
        row(&mut s, "λ(M_sg) = spectral radius (< 1 ⟺ s > 0)", &m.spectral, true);
        let name = if r.memoryless { "Theorem 2, memoryless".to_string() } else { format!("Theorem 2, {label} block constants") };
        if let Some(v) = r.verdicts.iter().find(|v| v.name.starts_with(&name)) {
            let _ = writeln!(s, "  condition s > 0: {}", v.statement);
        }
        if let Some(b) = &m.blocking {
            let _ = writeln!(s, "  blocked by: {b}");
        }
        if !r.memoryless && !m.holds {
            // s > 0 needs A_δ < 1 and A_δ B_δ L_Ψ L_Γ < (1 − ρ)(1 − A_δ) √λ_min(M_0) / S_Y.
            let need = (1.0 - r.rho.max) * r.m_min.min.sqrt() / r.s_y.max;
            let _ = writeln!(
                s,
                "  needed (A_δ ≪ 1): A_δ B_δ L_Ψ L_Γ < (1 − ρ) √λ_min(M_0) / S_Y = {}; now {}",
                e(need),
                e(m.a_delta * m.b_delta * r.l_psi * r.l_gamma)
            );
        }
    }
    let headline = match r.headline {
        BoundForm::Sound => "sound",
        BoundForm::Paper => "paper",
    };
    let (label, formula) = match r.form {
        super::RegulariserForm::Margin => (format!("form margin, {headline} block constants"), format!("{} · mean max(0, {} − s)", r.coef, r.s_target)),
        super::RegulariserForm::LogSpectral => (format!("form log-spectral, {headline} block constants"), format!("{} · mean max(0, log λ(M_sg))", r.coef)),
        super::RegulariserForm::Tight => ("form tight, ℓ2 network gain, exact MPC constants".to_string(), format!("{} · mean max(0, log(γ/(1 − ρ)) − log {})", r.coef, r.ratio_target)),
    };
    let _ = writeln!(s, "\nregulariser ({label}): {formula} = {}", e(r.regulariser));
    if let Some(c) = &r.block_check {
        let _ = writeln!(s, "\nempirical δISS check of the block, {} random input pairs", c.pairs);
        let _ = writeln!(s, "  in |·|_max (entrywise), against the sound and paper constants:");
        let _ = writeln!(s, "  max |δf| / (A_δ|δz| + B_δ|δp|), sound     {:>12}   (≤ 1: bound holds)", e(c.max_ratio_sound));
        let _ = writeln!(s, "  max |δf| / (A_δ|δz| + B_δ|δp|), paper     {:>12}", e(c.max_ratio_paper));
        let _ = writeln!(s, "  largest observed |δf|/|δz| (p fixed)      {:>12}   vs sound / paper A_δ", e(c.empirical_a));
        let _ = writeln!(s, "  largest observed |δf|/|δp| (z fixed)      {:>12}   vs sound / paper B_δ", e(c.empirical_b));
        if let Some(t) = &c.tight {
            let _ = writeln!(s, "  in |·|₂,∞ (largest row ℓ2 norm), against the tight constants:");
            let _ = writeln!(s, "  max |δf| / (A_δ|δz| + B_δ|δp|), tight     {:>12}   (≤ 1: bound holds)", e(t.max_ratio));
            let _ = writeln!(s, "  largest observed |δf|/|δz| (p fixed)      {:>12}   vs tight A_δ", e(t.empirical_a));
            let _ = writeln!(s, "  largest observed |δf|/|δp| (z fixed)      {:>12}   vs tight B_δ", e(t.empirical_b));
        }
    }
    let l = &r.loop_spread;
    let _ = writeln!(s, "\nclosed loop: {} episode pairs, same start, different noise draws", l.episodes);
    let _ = writeln!(s, "  max_t |p¹ − p²|∞ [m]   mean {:.4}  max {:.4}", l.max_spread_m.mean, l.max_spread_m.max);
    let _ = writeln!(s, "  final |p¹ − p²|∞ [m]   mean {:.4}  max {:.4}", l.final_spread_m.mean, l.final_spread_m.max);
    s.push_str(&format_tight(&r.tight, &r.local, &r.loop_spread, &r.verdicts));
    s.push_str(&format_multistep(&r.multistep));
    s
}
