//! Gauss-Newton SQP for the MPC problem of [`super::problem`], on the host in f64.
//!
//! Iterate: nominal (x̄_i, ū_i) from a rollout of x̃ (initial guess: the hover input, or a
//! caller's input sequence shifted by one step). Each iteration linearises Φ (A_i, B_i in
//! the tangent chart, defects c_i = 0 because the nominal is a rollout), quadratises the
//! cost (Gauss-Newton) and solves the LQ subproblem exactly ([`super::lq`]). Between
//! iterations the new nominal is the rollout of u_i = ū_i + α k'_i + K_i (x_i ⊟ x̄_i)
//! (k'_i = δu*_i − K_i δx*_i), with α halved until the cost decreases. The output is the
//! last LQ solution: u*_0 = ū_0 + δu*_0 and the trajectory x̄ ⊞ δx*, ū + δu*.
//!
//! KKT residual: ‖∇_u J‖∞ of the reduced (rollout) problem at the last nominal, by the
//! adjoint λ_T = g_x,T, λ_i = g_x,i + A_iᵀλ_{i+1}, ∇_{u_i}J = g_u,i + B_iᵀλ_{i+1}.
//!
//! Gradient path (recorded per problem in [`SolveStats::gradient_path`], read by the
//! backward of [`super::batch`]): a solve whose KKT residual at the last nominal is at most
//! `fixed_point_tol` times the residual at the initial guess is treated as converged and
//! gets the fixed-point IFT ([`GradientPath::FixedPoint`]); any other solve keeps every
//! iteration it ran ([`MpcSolution::steps`]) and gets the derivative of those iterations
//! themselves ([`GradientPath::Unrolled`], [`super::unroll`]). One iteration is always
//! unrolled (a single LQ step, differentiated exactly by its IFT).
//!
//! Failure policy (counted in [`SolveStats`], never silent, never a panic): non-finite
//! x̃, Q or P, an LQ factorisation that stays indefinite after regularisation, or a
//! non-finite result → the output is the hover input and `fallback` says why.
//! Q_uu made positive definite by μI is counted in `regularised_stages`.

use super::lq::{LqError, Regularisation, factorize, reduced_gradient_norm, solve_states};
use super::dims::{LqProblem, LqSolution, RiccatiFactor, StageCost, StageDynamics, VecX};
use super::pcg::{PcgOptions, solve_pcg};
use super::problem::{Reference, SoftConstraints, VecW, add_terminal, quadratise, stage_cost, terminal_value};
use crate::quadrotor::{Input, MatA, MatB, Quadrotor, State, boxminus, boxplus};

/// How each LQ subproblem is solved.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LqSolver {
    /// Exact Riccati recursion (default); the backward reuses its factorisation.
    Riccati,
    /// Block-Jacobi PCG on the dual Schur complement (src/mpc/pcg.rs), `pcg_max_iters`
    /// iterations (paper: 20); the backward runs PCG on the adjoint problem. The final
    /// relative residuals are reported with the solver statistics.
    Pcg,
}

/// Options of the SQP solve.
#[derive(Clone, Debug, PartialEq)]
pub struct SqpOptions {
    /// SQP iterations K (paper: 1).
    pub iterations: usize,
    /// LQ solver.
    pub solver: LqSolver,
    /// PCG options (used with [`LqSolver::Pcg`]).
    pub pcg: PcgOptions,
    /// Line-search halvings tried before an iteration is declared stalled.
    pub line_search_steps: usize,
    /// Regularisation of indefinite Q_uu.
    pub regularisation: Regularisation,
    /// A solve of two or more iterations counts as converged, and gets the fixed-point IFT
    /// instead of the unrolled derivative, when its KKT residual at the last nominal is at
    /// most this fraction of the residual at the initial guess (see [`GradientPath`]).
    pub fixed_point_tol: f64,
}

impl Default for SqpOptions {
    fn default() -> Self {
        Self {
            iterations: 1,
            solver: LqSolver::Riccati,
            pcg: PcgOptions::default(),
            line_search_steps: 10,
            regularisation: Regularisation::default(),
            fixed_point_tol: DEFAULT_FIXED_POINT_TOL,
        }
    }
}

/// Default of [`SqpOptions::fixed_point_tol`]: the relative KKT residual below which the
/// fixed-point IFT is used. The fixed-point IFT applied to an iterate that is not a fixed
/// point deviates from the exact derivative of the iterations that ran by about 10⁴–10⁵
/// times the relative residual (relative to the largest gradient entry). Measured on 128
/// training-reset problems of each scenario with random raw Q and P (obstacle: the sphere
/// moved ahead of x̃ so that it is active) at 4–30 iterations (`cargo run --release
/// --example mpc_gradient_errors`), the worst deviation was 1.1e-5 for residuals in
/// [1e-10, 1e-9), 8.8e-8 in [1e-11, 1e-10) and 2.9e-9 (reach) / 1.7e-8 (obstacle) in
/// [1e-12, 1e-11): at 1e-11 the fixed-point path stays more than an order of magnitude
/// inside the 1e-6 the tests ask of the op.
pub const DEFAULT_FIXED_POINT_TOL: f64 = 1e-11;

/// Which derivative the backward computes for a problem (decided by the forward, from the
/// solve's own convergence measure; see the module doc).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum GradientPath {
    /// The iterations that ran, differentiated one by one: each LQ step by its IFT, chained
    /// backward through the iterates (exact for the computation that ran; with one
    /// iteration, the IFT of the single LQ step).
    Unrolled,
    /// The IFT of the converged fixed point of the SQP map (the solve met
    /// [`SqpOptions::fixed_point_tol`]).
    FixedPoint,
    /// The solve fell back to hover: the output does not depend on Q, P or x̃ and the
    /// gradient is zero.
    Zero,
}

/// How many problems of a batch took each gradient path.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct GradientPathCounts {
    /// Problems differentiated through their iterations ([`GradientPath::Unrolled`]).
    pub unrolled: usize,
    /// Converged problems differentiated by the fixed-point IFT.
    pub fixed_point: usize,
    /// Fallbacks (zero gradient).
    pub zero: usize,
}

impl GradientPathCounts {
    /// Adds another batch's counts.
    pub fn add(&mut self, other: &Self) {
        self.unrolled += other.unrolled;
        self.fixed_point += other.fixed_point;
        self.zero += other.zero;
    }
}

/// Counts the gradient path of every solution.
pub fn gradient_path_counts(solutions: &[MpcSolution]) -> GradientPathCounts {
    let mut c = GradientPathCounts::default();
    for s in solutions {
        match s.stats.gradient_path {
            GradientPath::Unrolled => c.unrolled += 1,
            GradientPath::FixedPoint => c.fixed_point += 1,
            GradientPath::Zero => c.zero += 1,
        }
    }
    c
}

/// Why a solve fell back to the hover input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fallback {
    /// x̃, Q or P held a non-finite number.
    NonFiniteInput,
    /// Q_uu stayed indefinite after regularisation.
    Indefinite,
    /// The solution was not finite.
    NonFiniteOutput,
}

/// What the solver did.
#[derive(Clone, Debug, PartialEq)]
pub struct SolveStats {
    /// SQP iterations run (LQ solves).
    pub iterations: usize,
    /// ‖∇_u J‖∞ at the last nominal trajectory.
    pub kkt_residual: f64,
    /// ‖∇_u J‖∞ at the initial guess (the reference of [`SqpOptions::fixed_point_tol`]).
    pub initial_kkt_residual: f64,
    /// Stages whose Q_uu needed regularisation (summed over iterations).
    pub regularised_stages: usize,
    /// Line searches that found no decrease.
    pub stalled: usize,
    /// Set when the output is the hover fallback.
    pub fallback: Option<Fallback>,
    /// With PCG: the last forward solve's relative residual ‖γ − Sλ‖/‖γ‖ (NaN with Riccati).
    pub pcg_residual: f64,
    /// The derivative the backward takes for this problem.
    pub gradient_path: GradientPath,
}

/// One MPC problem instance.
#[derive(Clone, Debug)]
pub struct MpcInstance<'a> {
    /// Observed state x̃ (= x_0).
    pub x0: State,
    /// Reference.
    pub reference: Reference,
    /// diag(Q_i), i = 0..T (already ≥ its floor).
    pub q: &'a [VecW],
    /// P_i, i = 0..T.
    pub p: &'a [VecW],
    /// Soft constraints.
    pub soft: &'a SoftConstraints,
    /// Optional previous input sequence u_0..u_T to shift as the initial guess.
    pub warm_start: Option<&'a [Input]>,
}

/// The solution with everything the IFT backward and the certificate need.
#[derive(Clone, Debug)]
pub struct MpcSolution {
    /// u*_0, the input to apply.
    pub u0: Input,
    /// Predicted states x̄_i ⊞ δx*_i, i = 0..T.
    pub states: Vec<State>,
    /// Predicted inputs ū_i + δu*_i, i = 0..T.
    pub inputs: Vec<Input>,
    /// The nominal (linearisation) trajectory of the last iteration.
    pub nominal_states: Vec<State>,
    /// Its inputs.
    pub nominal_inputs: Vec<Input>,
    /// The last LQ subproblem (A_i, B_i, H_i, g_i). [`super::batch::solve_batch`] with the
    /// Riccati solver leaves `lq.costs` empty: they are 40 % of a solution's memory and
    /// only the x̃ and multi-iteration gradients read them, which rebuild them from the
    /// nominal ([`build_costs`], the same numbers).
    pub lq: LqProblem,
    /// Its Riccati factorisation, reused by the backward (None with the PCG solver, whose
    /// backward runs PCG on the adjoint problem, and after a fallback).
    pub factor: Option<RiccatiFactor>,
    /// Its solution (δx*, δu*, λ). With the Riccati solver `lambda` is left empty (only the
    /// x̃ and multi-iteration gradients read it; [`super::lq::costates`] forms it).
    pub lq_solution: Option<LqSolution>,
    /// Solver statistics.
    pub stats: SolveStats,
    /// The iterations before the last, in order, for the unrolled backward (empty with one
    /// iteration, for a converged solve and after a fallback).
    pub steps: Vec<SqpStep>,
    /// The backward's data for a loss on u*_0, formed in the forward when asked for
    /// ([`super::batch::solve_batch_for_gradients`]; None otherwise).
    pub sensitivity: Option<super::batch::FirstInputSensitivity>,
}

/// One SQP iteration that another followed: what its derivative needs.
///
/// The next iterate is the rollout from x̃ of u_i = ū_i + α k_i + K_i (x_i ⊟ x̄_i), with
/// k_i = δu*_i − K_i δx*_i; its nominal is the next step's (or the solution's) nominal.
/// The LQ data are not kept: the backward rebuilds them from the nominal (about 12 % of the
/// step's backward), so that a step holds about 9 kB at T = 10 instead of 45 kB.
#[derive(Clone, Debug)]
pub struct SqpStep {
    /// Nominal states x̄_i of this iteration, i = 0..T.
    pub states: Vec<State>,
    /// Nominal inputs ū_i.
    pub inputs: Vec<Input>,
    /// The Riccati factorisation of the LQ subproblem at the nominal (the gains K_i of the
    /// update).
    pub factor: RiccatiFactor,
    /// Its solution (δx*, δu*; λ empty).
    pub solution: LqSolution,
    /// The accepted step size α; None when the line search found no decrease and the
    /// iterate was kept.
    pub alpha: Option<f64>,
}

fn rollout(model: &Quadrotor, x0: &State, inputs: &[Input]) -> Vec<State> {
    let mut xs = Vec::with_capacity(inputs.len());
    xs.push(*x0);
    for u in &inputs[..inputs.len() - 1] {
        let next = model.step(xs.last().unwrap(), u);
        xs.push(next);
    }
    xs
}

fn total_cost(model: &Quadrotor, inst: &MpcInstance, xs: &[State], us: &[Input]) -> f64 {
    let t = xs.len() - 1;
    (0..xs.len()).map(|i| stage_cost(&xs[i], &us[i], &inst.q[i], &inst.p[i], &inst.reference, inst.soft, &model.params)).sum::<f64>()
        + terminal_value(&xs[t], &inst.reference, inst.soft)
}

/// The LQ subproblem of the iteration at the nominal (xs, us) (deterministic: the backward
/// rebuilds the one of an [`SqpStep`] from its nominal).
pub(crate) fn build_lq(model: &Quadrotor, inst: &MpcInstance, xs: &[State], us: &[Input]) -> LqProblem {
    build_lq_reusing(model, inst, xs, us, (Vec::new(), Vec::new()))
}

/// [`build_lq`] written into the buffers of `spare` (cleared first; their capacity is
/// reused, so a caller that recycles them allocates nothing for the LQ data).
fn build_lq_reusing(model: &Quadrotor, inst: &MpcInstance, xs: &[State], us: &[Input], spare: LqBuffers) -> LqProblem {
    let t = xs.len() - 1;
    let (mut costs, mut dynamics) = spare;
    fill_costs(model, inst, xs, us, &mut costs);
    dynamics.clear();
    dynamics.extend((0..t).map(|i| {
        let (a, b): (MatA, MatB) = model.jacobians(&xs[i], &us[i]);
        StageDynamics { a, b, c: VecX::zeros() }
    }));
    LqProblem { costs, dynamics, x_init: boxminus(&inst.x0, &xs[0]) }
}

/// Buffers for an LQ subproblem's stage costs and dynamics, recycled by
/// [`super::batch::solve_batch`] (empty ones allocate as needed).
pub(crate) type LqBuffers = (Vec<StageCost>, Vec<StageDynamics>);

/// The stage costs of [`build_lq`] alone (only `inst`'s Q, P, reference and soft
/// constraints are read).
pub(crate) fn build_costs(model: &Quadrotor, inst: &MpcInstance, xs: &[State], us: &[Input]) -> Vec<StageCost> {
    let mut costs = Vec::new();
    fill_costs(model, inst, xs, us, &mut costs);
    costs
}

/// Replaces `costs` by the stage costs at the nominal (xs, us).
fn fill_costs(model: &Quadrotor, inst: &MpcInstance, xs: &[State], us: &[Input], costs: &mut Vec<StageCost>) {
    costs.clear();
    costs.extend((0..xs.len()).map(|i| quadratise(&xs[i], &us[i], &inst.q[i], &inst.p[i], &inst.reference, inst.soft, &model.params)));
    let t = xs.len() - 1;
    add_terminal(&mut costs[t], &xs[t], &inst.reference, inst.soft);
}

fn finite_instance(inst: &MpcInstance) -> bool {
    inst.x0.is_finite() && inst.q.iter().chain(inst.p).all(|v| v.iter().all(|x| x.is_finite()))
}

/// Solves one MPC problem (horizon T = `inst.q.len() − 1`).
pub fn solve(model: &Quadrotor, opts: &SqpOptions, inst: &MpcInstance) -> MpcSolution {
    match start(model, opts, inst, Default::default(), true) {
        Ok(started) => finish(model, opts, inst, started, None, None),
        Err(fallback) => *fallback,
    }
}

/// A solve up to its first factorisation: the initial guess, its rollout, its cost (for
/// the line search) and the first LQ subproblem.
pub(crate) struct Started {
    xs: Vec<State>,
    us: Vec<Input>,
    cost: f64,
    stats: SolveStats,
    /// The first iteration's LQ subproblem.
    pub lq: LqProblem,
}

impl Started {
    /// The residual of the first LQ subproblem, [`reduced_gradient_norm`] of `lq` (the
    /// statistics' kkt_residual and initial_kkt_residual).
    pub fn set_kkt_residual(&mut self, r: f64) {
        self.stats.kkt_residual = r;
        self.stats.initial_kkt_residual = r;
    }

    /// Whether the first iteration factorises its LQ subproblem (Riccati, or a line search
    /// that needs the gains).
    pub fn needs_factor(opts: &SqpOptions) -> bool {
        opts.solver == LqSolver::Riccati || opts.iterations > 1
    }
}

/// The first part of [`solve`]: everything before the first factorisation, or the
/// fallback solution of a non-finite instance. The first LQ subproblem goes into the
/// buffers `spare` (their capacity reused: [`super::batch::solve_batch`] recycles them).
/// Without `kkt_residual` its residual is left to the caller ([`Started::set_kkt_residual`]:
/// the batch's lanes form it beside the factorisation).
pub(crate) fn start(model: &Quadrotor, opts: &SqpOptions, inst: &MpcInstance, spare: LqBuffers, kkt_residual: bool) -> Result<Started, Box<MpcSolution>> {
    let t = inst.q.len() - 1;
    assert!(t >= 1 && inst.p.len() == t + 1, "MPC instance: q and p need T + 1 ≥ 2 stages");
    let hover = model.params.hover_input();
    let hover_guess = || vec![hover; t + 1];
    // A warm start is the previous plan shifted by one step, its inputs clamped to the
    // vehicle's box (the soft box lets a plan leave it, and an open-loop rollout of such
    // inputs from a new state can tumble). It is used only where its rollout costs no more
    // than the hover rollout's: a one-iteration Gauss-Newton step from a tumbling nominal
    // is what made the shifted guess diverge (issue 29), and the hover guess bounds it.
    let us: Vec<Input> = match inst.warm_start {
        Some(w) if w.len() == t + 1 && finite_instance(inst) => {
            let warm: Vec<Input> = (0..=t).map(|i| model.params.clamp_input(&w[(i + 1).min(t)])).collect();
            let hover_us = hover_guess();
            let cost_of = |us: &[Input]| total_cost(model, inst, &rollout(model, &inst.x0, us), us);
            let warm_cost = cost_of(&warm);
            if warm_cost.is_finite() && warm_cost <= cost_of(&hover_us) { warm } else { hover_us }
        }
        _ => hover_guess(),
    };
    let stats = SolveStats {
        iterations: 0,
        kkt_residual: f64::NAN,
        initial_kkt_residual: f64::NAN,
        regularised_stages: 0,
        stalled: 0,
        fallback: None,
        pcg_residual: f64::NAN,
        gradient_path: GradientPath::Unrolled,
    };
    if !finite_instance(inst) {
        let empty_lq = LqProblem { costs: Vec::new(), dynamics: Vec::new(), x_init: VecX::zeros() };
        return Err(Box::new(fallback(model, vec![inst.x0; t + 1], us, empty_lq, stats, Fallback::NonFiniteInput)));
    }
    let xs = rollout(model, &inst.x0, &us);
    // The cost is only needed by the line search between iterations.
    let cost = if opts.iterations > 1 { total_cost(model, inst, &xs, &us) } else { f64::NAN };
    let lq = build_lq_reusing(model, inst, &xs, &us, spare);
    let mut started = Started { xs, us, cost, stats, lq };
    if kkt_residual {
        started.set_kkt_residual(reduced_gradient_norm(&started.lq));
    }
    Ok(started)
}

/// The hover fallback of a solve that failed for `why`.
fn fallback(model: &Quadrotor, xs: Vec<State>, us: Vec<Input>, lq: LqProblem, mut stats: SolveStats, why: Fallback) -> MpcSolution {
    stats.fallback = Some(why);
    stats.gradient_path = GradientPath::Zero;
    MpcSolution {
        u0: model.params.hover_input(),
        states: xs.clone(),
        inputs: us.clone(),
        nominal_states: xs,
        nominal_inputs: us,
        lq,
        factor: None,
        lq_solution: None,
        stats,
        steps: Vec::new(),
        sensitivity: None,
    }
}

/// The rest of [`solve`] from a [`start`]: the SQP iterations. `first_factor`, when
/// given, is the factorisation of `started.lq` (by [`super::lq::factorize`] or its lane
/// form, bit for bit the same), computed by the caller; `first_solution`, when given, is
/// [`solve_states`] of `started.lq` with that factor (or its lane form, the same bits).
pub(crate) fn finish(
    model: &Quadrotor,
    opts: &SqpOptions,
    inst: &MpcInstance,
    started: Started,
    mut first_factor: Option<Result<RiccatiFactor, LqError>>,
    mut first_solution: Option<LqSolution>,
) -> MpcSolution {
    let t = inst.q.len() - 1;
    let Started { mut xs, mut us, mut cost, mut stats, lq } = started;
    let mut first_lq = Some(lq);
    let mut steps: Vec<SqpStep> = Vec::with_capacity(opts.iterations.saturating_sub(1));
    loop {
        let lq = match first_lq.take() {
            Some(lq) => lq,
            None => {
                let lq = build_lq(model, inst, &xs, &us);
                stats.kkt_residual = reduced_gradient_norm(&lq);
                lq
            }
        };
        let last = stats.iterations + 1 >= opts.iterations.max(1);
        // Riccati needs its factorisation; with PCG it is only needed for the feedback
        // gains of the line search between iterations, so the last PCG solve skips it.
        let factor = if opts.solver == LqSolver::Riccati || !last {
            match first_factor.take().unwrap_or_else(|| factorize(&lq, opts.regularisation)) {
                Ok(f) => {
                    stats.regularised_stages += f.regularised_stages;
                    Some(f)
                }
                Err(_) => return fallback(model, xs, us, lq, stats, Fallback::Indefinite),
            }
        } else {
            None
        };
        let sol = match (opts.solver, &factor) {
            (LqSolver::Riccati, Some(f)) => first_solution.take().unwrap_or_else(|| solve_states(f, &lq)),
            _ => match solve_pcg(&lq, &opts.pcg) {
                Ok((sol, pcg_stats)) => {
                    stats.pcg_residual = pcg_stats.relative_residual;
                    sol
                }
                Err(_) => return fallback(model, xs, us, lq, stats, Fallback::Indefinite),
            },
        };
        stats.iterations += 1;
        if last {
            let states: Vec<State> = (0..=t).map(|i| boxplus(&xs[i], &sol.x[i])).collect();
            let inputs: Vec<Input> = (0..=t).map(|i| us[i] + sol.u[i]).collect();
            let u0 = inputs[0];
            if !u0.iter().all(|v| v.is_finite()) {
                return fallback(model, xs, us, lq, stats, Fallback::NonFiniteOutput);
            }
            // A converged solve needs only its last LQ step (fixed-point IFT).
            if stats.iterations > 1 && stats.kkt_residual <= opts.fixed_point_tol * stats.initial_kkt_residual {
                stats.gradient_path = GradientPath::FixedPoint;
                steps = Vec::new();
            }
            return MpcSolution {
                u0,
                states,
                inputs,
                nominal_states: xs,
                nominal_inputs: us,
                lq,
                factor,
                lq_solution: Some(sol),
                stats,
                steps,
                sensitivity: None,
            };
        }
        // Line search on the rollout of the feedback update.
        let factor = factor.expect("factorised whenever another iteration follows");
        let mut alpha = 1.0;
        let mut accepted = None;
        for _ in 0..=opts.line_search_steps {
            let mut new_x = Vec::with_capacity(t + 1);
            let mut new_u = Vec::with_capacity(t + 1);
            new_x.push(inst.x0);
            for i in 0..=t {
                let dx = boxminus(&new_x[i], &xs[i]);
                let k_ff = sol.u[i] - factor.gain(i) * sol.x[i];
                let u = us[i] + k_ff * alpha + factor.gain(i) * dx;
                new_u.push(u);
                if i < t {
                    new_x.push(model.step(&new_x[i], &u));
                }
            }
            let c = total_cost(model, inst, &new_x, &new_u);
            // Accept a step that does not raise the cost beyond rounding, so that the
            // iteration keeps converging once the decrease is below the cost's precision.
            if c.is_finite() && c <= cost + 1e-12 * cost.abs().max(1.0) {
                accepted = Some((alpha, new_x, new_u, c));
                break;
            }
            alpha *= 0.5;
        }
        // The step is kept for the unrolled backward (moved, not copied; its LQ data are
        // dropped and rebuilt by the backward).
        let (states, inputs, alpha) = match accepted {
            Some((alpha, new_x, new_u, c)) => {
                cost = c;
                (std::mem::replace(&mut xs, new_x), std::mem::replace(&mut us, new_u), Some(alpha))
            }
            None => {
                stats.stalled += 1;
                (xs.clone(), us.clone(), None)
            }
        };
        steps.push(SqpStep { states, inputs, factor, solution: sol, alpha });
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use crate::mpc::config::MpcConfig;
    use crate::quadrotor::{QuadrotorParams, yaw_quat};

    fn problem() -> (Quadrotor, Vec<VecW>, Vec<VecW>, SoftConstraints) {
        let model = Quadrotor::new(QuadrotorParams::default()).unwrap();
        let (q, p) = MpcConfig::default().fixed_weights(&crate::quadrotor::QuadrotorParams::default().hover_input());
        let soft = SoftConstraints {
            weight: 20.0,
            obstacle_weight: 50.0,
            sharpness: 1.0,
            obstacle_sharpness: 30.0,
            u_min: model.params.input_min(),
            u_max: model.params.input_max(),
            spheres: Vec::new(),
            margin_m: 0.1,
            terminal: None,
        };
        (model, q, p, soft)
    }

    fn instance<'a>(q: &'a [VecW], p: &'a [VecW], soft: &'a SoftConstraints) -> MpcInstance<'a> {
        MpcInstance {
            x0: State::at_rest(Vector3::new(0.15, -0.1, 0.45), 0.1),
            reference: Reference { p: Vector3::new(0.0, 0.0, 0.5), q_d: yaw_quat(0.2) },
            q,
            p,
            soft,
            warm_start: None,
        }
    }

    #[test]
    fn more_sqp_iterations_converge_on_a_nominal_problem() {
        let (model, q, p, soft) = problem();
        let inst = instance(&q, &p, &soft);
        let residual = |k: usize| {
            let s = solve(&model, &SqpOptions { iterations: k, ..SqpOptions::default() }, &inst);
            assert_eq!(s.stats.fallback, None);
            s.stats.kkt_residual
        };
        let r: Vec<f64> = [1, 2, 4, 8, 30].iter().map(|&k| residual(k)).collect();
        for w in r.windows(2) {
            assert!(w[1] < w[0], "KKT residual did not decrease: {r:?}");
        }
        assert!(r[4] < 1e-6 * r[0], "not converged after 30 iterations: {r:?}");
    }

    #[test]
    fn non_finite_input_falls_back_to_hover() {
        let (model, q, p, soft) = problem();
        let mut inst = instance(&q, &p, &soft);
        inst.x0.v.x = f64::NAN;
        let s = solve(&model, &SqpOptions::default(), &inst);
        assert_eq!(s.stats.fallback, Some(Fallback::NonFiniteInput));
        assert_eq!(s.u0, model.params.hover_input());
        let mut bad_q = q.clone();
        bad_q[3][2] = f64::INFINITY;
        let inst = MpcInstance { q: &bad_q, ..instance(&q, &p, &soft) };
        assert_eq!(solve(&model, &SqpOptions::default(), &inst).stats.fallback, Some(Fallback::NonFiniteInput));
    }

    #[test]
    fn predicted_trajectory_starts_at_the_observed_state_and_follows_the_lq_model() {
        let (model, q, p, soft) = problem();
        let inst = instance(&q, &p, &soft);
        let s = solve(&model, &SqpOptions::default(), &inst);
        assert!(boxminus(&s.states[0], &inst.x0).amax() < 1e-12);
        // The first step of the prediction moves toward the target (dx < 0 from x = 0.15).
        let sol = s.lq_solution.as_ref().unwrap();
        assert_eq!(s.u0, s.nominal_inputs[0] + sol.u[0]);
        assert!(s.states[s.states.len() - 1].p.x < inst.x0.p.x);
    }

    /// Issue 29: the shifted warm start, flown in closed loop for 400 steps from a 1.5 m
    /// offset with a seeded disturbance on every step, stays finite, never falls back, and
    /// its solution costs (the MPC's own objective at the solved plan) no more than the
    /// solution from the hover guess at the same state, within 10 % at any step and on
    /// average below it. Before the fix the same loop diverged (KKT residual 1e307).
    #[test]
    fn the_shifted_warm_start_stays_finite_and_within_the_hover_solutions_cost() {
        use rand::{Rng, SeedableRng};
        let model = Quadrotor::new(QuadrotorParams::default()).unwrap();
        let cfg = MpcConfig::default();
        let (q, p) = cfg.fixed_weights(&crate::quadrotor::QuadrotorParams::default().hover_input());
        let soft = cfg.soft_constraints(&model.params, Vec::new());
        let opts = cfg.sqp_options();
        let reference = Reference { p: Vector3::new(1.0, -0.8, 1.2), q_d: yaw_quat(2.5) };
        let mut x = State::at_rest(Vector3::new(0.0, 0.0, 0.5), -0.4);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(29);
        let mut plan: Option<Vec<Input>> = None;
        let (mut worst, mut ratios) = (0.0f64, Vec::new());
        for k in 0..400 {
            let inst = MpcInstance { x0: x, reference, q: &q, p: &p, soft: &soft, warm_start: plan.as_deref() };
            let warm = solve(&model, &opts, &inst);
            let hover = solve(&model, &opts, &MpcInstance { warm_start: None, ..inst.clone() });
            for s in [&warm, &hover] {
                assert_eq!(s.stats.fallback, None, "step {k}");
                assert!(s.stats.kkt_residual.is_finite() && s.u0.iter().all(|v| v.is_finite()), "step {k}");
            }
            let (cw, ch) = (total_cost(&model, &inst, &warm.states, &warm.inputs), total_cost(&model, &inst, &hover.states, &hover.inputs));
            worst = worst.max(cw / ch);
            ratios.push(cw / ch);
            plan = Some(warm.inputs.clone());
            let d = crate::quadrotor::Tangent::from_fn(|_, _| rng.random_range(-0.5..0.5) * model.params.dt_s);
            x = boxplus(&model.step(&x, &model.params.clamp_input(&warm.u0)), &d);
        }
        let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
        assert!(worst <= 1.1 && mean <= 1.0, "warm/hover solution cost: worst {worst:.4}, mean {mean:.4}");
        assert!((x.p - reference.p).norm() < 0.1, "the warm-started loop reached the target: {:.3} m off", (x.p - reference.p).norm());
    }
}
