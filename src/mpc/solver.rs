//! Gauss-Newton SQP for the MPC of any [`MpcProblem`] (the quadrotor's, [`super::Tracking`]
//! of a [`super::Plant`]), on the host in f64.
//!
//! Iterate: nominal (x̄_i, ū_i) from a rollout of x̃ (initial guess: the plant's nominal input, or a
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
//! non-finite result → the output is the plant's nominal input and `fallback` says why.
//! Q_uu made positive definite by μI is counted in `regularised_stages`.

use super::lq::{LqError, LqProblem, LqSolution, Regularisation, RiccatiFactor, StageCost, StageDynamics, factorize, reduced_gradient_norm, solve_states};
use super::pcg::{PcgOptions, solve_pcg};
use super::plant::{MpcProblem, Plant, ReferenceOf, StateOf, Vector};

mod stats;
pub use stats::{Fallback, GradientPath, GradientPathCounts, SolveStats, gradient_path_counts};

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

/// One MPC problem instance.
#[derive(Clone, Debug)]
pub struct Instance<'a, M: MpcProblem<NX, NU>, const NX: usize, const NU: usize> {
    /// Observed state x̃ (= x_0).
    pub x0: StateOf<M, NX, NU>,
    /// Reference.
    pub reference: ReferenceOf<M, NX, NU>,
    /// diag(Q_i), i = 0..T (already ≥ its floor), flat: stage i's NX + NU values at
    /// i (NX + NU).
    pub q: &'a [f64],
    /// P_i, i = 0..T, flat like `q`.
    pub p: &'a [f64],
    /// The problem's constants (soft constraints, terminal metric).
    pub soft: &'a M::Constraints,
    /// Optional previous input sequence u_0..u_T to shift as the initial guess.
    pub warm_start: Option<&'a [Vector<NU>]>,
}

impl<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize> Instance<'_, M, NX, NU> {
    /// The horizon T (stages 0..=T).
    pub fn horizon(&self) -> usize {
        self.q.len() / (NX + NU) - 1
    }

    /// Stage i's Q diagonal and P.
    pub fn weights(&self, i: usize) -> (&[f64], &[f64]) {
        let nw = NX + NU;
        (&self.q[i * nw..(i + 1) * nw], &self.p[i * nw..(i + 1) * nw])
    }
}

/// The quadrotor's MPC instance.
pub type MpcInstance<'a> = Instance<'a, crate::quadrotor::Quadrotor, 12, 4>;

/// The solution with everything the IFT backward and the certificate need.
#[derive(Clone, Debug)]
pub struct Solution<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize> {
    /// u*_0, the input to apply.
    pub u0: Vector<NU>,
    /// Predicted states x̄_i ⊞ δx*_i, i = 0..T.
    pub states: Vec<StateOf<M, NX, NU>>,
    /// Predicted inputs ū_i + δu*_i, i = 0..T.
    pub inputs: Vec<Vector<NU>>,
    /// The nominal (linearisation) trajectory of the last iteration.
    pub nominal_states: Vec<StateOf<M, NX, NU>>,
    /// Its inputs.
    pub nominal_inputs: Vec<Vector<NU>>,
    /// The last LQ subproblem (A_i, B_i, H_i, g_i). [`super::batch::solve_batch`] with the
    /// Riccati solver leaves `lq.costs` empty: they are a large part of a solution's memory and
    /// only the x̃ and multi-iteration gradients read them, which rebuild them from the
    /// nominal (the same numbers).
    pub lq: LqProblem<NX, NU>,
    /// Its Riccati factorisation, reused by the backward (None with the PCG solver, whose
    /// backward runs PCG on the adjoint problem, and after a fallback).
    pub factor: Option<RiccatiFactor<NX, NU>>,
    /// Its solution (δx*, δu*, λ). With the Riccati solver `lambda` is left empty (only the
    /// x̃ and multi-iteration gradients read it; [`super::lq::costates`] forms it).
    pub lq_solution: Option<LqSolution<NX, NU>>,
    /// Solver statistics.
    pub stats: SolveStats,
    /// The iterations before the last, in order, for the unrolled backward (empty with one
    /// iteration, for a converged solve and after a fallback).
    pub steps: Vec<Step<M, NX, NU>>,
    /// The backward's data for a loss on u*_0, formed in the forward when asked for
    /// ([`super::batch::solve_batch_for_gradients`]; None otherwise).
    pub sensitivity: Option<FirstInputSensitivity<NU>>,
    /// The step size α of the last iteration's update: u*_0 = ū_0 + α δu*_0. With one
    /// iteration it is 1 (the LQ step as it is, the paper's). With two or more the last
    /// step is line-searched like the others (the full Gauss-Newton step of a soft box far
    /// outside its corner, or of any cost the model underestimates, can land far from the
    /// iterate); 0 when no step size decreased the cost and the iterate was kept.
    pub last_alpha: f64,
}

/// The backward of a one-iteration Riccati solve for a loss on u*_0 alone, formed by the
/// forward while its factorisation and dynamics are in cache. With Ẑ_i = (X_i; U_i) the
/// adjoint's response to ḡ = ∂ℓ/∂u*_0 (`batch::first_input_response_into`) and W_i the chart-to-
/// decision map, entry i·(NX + NU) + k holds the row ∂(∂ℓ/∂P_i,k)/∂ḡ = −(W_i Ẑ_i)_k and the
/// decision w*_i,k = (ω̄_i + W_i z*_i)_k, so that (the `batch` module's doc)
/// ```text
/// ∂ℓ/∂P_i,k = −(W_i Ẑ_i ḡ)_k        ∂ℓ/∂Q_i,k = 2 (∂ℓ/∂P_i,k) w*_i,k
/// ```
/// The backward then reads these entries instead of the factorisation, the dynamics and
/// the trajectories.
#[derive(Clone, Debug, PartialEq)]
pub struct FirstInputSensitivity<const NU: usize> {
    /// Per (stage, coordinate): the row of ∂(∂ℓ/∂P)/∂ḡ and w*.
    pub entries: Vec<([f64; NU], f64)>,
}

/// The quadrotor's MPC solution.
pub type MpcSolution = Solution<crate::quadrotor::Quadrotor, 12, 4>;

/// One SQP iteration that another followed: what its derivative needs.
///
/// The next iterate is the rollout from x̃ of u_i = ū_i + α k_i + K_i (x_i ⊟ x̄_i), with
/// k_i = δu*_i − K_i δx*_i; its nominal is the next step's (or the solution's) nominal.
/// The LQ data are not kept: the backward rebuilds them from the nominal (a small part of
/// the step's backward), so that a step holds its nominal, its factorisation and its
/// solution alone.
#[derive(Clone, Debug)]
pub struct Step<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize> {
    /// Nominal states x̄_i of this iteration, i = 0..T.
    pub states: Vec<StateOf<M, NX, NU>>,
    /// Nominal inputs ū_i.
    pub inputs: Vec<Vector<NU>>,
    /// The Riccati factorisation of the LQ subproblem at the nominal (the gains K_i of the
    /// update).
    pub factor: RiccatiFactor<NX, NU>,
    /// Its solution (δx*, δu*; λ empty).
    pub solution: LqSolution<NX, NU>,
    /// The accepted step size α; None when the line search found no decrease and the
    /// iterate was kept.
    pub alpha: Option<f64>,
}

/// The quadrotor's SQP step.
pub type SqpStep = Step<crate::quadrotor::Quadrotor, 12, 4>;

fn rollout<P: Plant<NX, NU>, const NX: usize, const NU: usize>(plant: &P, x0: &P::State, inputs: &[Vector<NU>]) -> Vec<P::State> {
    let mut xs = Vec::with_capacity(inputs.len());
    xs.push(*x0);
    for u in &inputs[..inputs.len() - 1] {
        let next = plant.step(xs.last().unwrap(), u);
        xs.push(next);
    }
    xs
}

fn total_cost<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(model: &M, inst: &Instance<M, NX, NU>, xs: &[StateOf<M, NX, NU>], us: &[Vector<NU>]) -> f64 {
    let t = xs.len() - 1;
    (0..xs.len())
        .map(|i| {
            let (q, p) = inst.weights(i);
            model.stage_cost(&xs[i], &us[i], q, p, &inst.reference, inst.soft)
        })
        .sum::<f64>()
        + model.terminal_value(&xs[t], &inst.reference, inst.soft)
}

/// The LQ subproblem of the iteration at the nominal (xs, us) (deterministic: the backward
/// rebuilds the one of an [`SqpStep`] from its nominal).
pub(crate) fn build_lq<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(model: &M, inst: &Instance<M, NX, NU>, xs: &[StateOf<M, NX, NU>], us: &[Vector<NU>]) -> LqProblem<NX, NU> {
    build_lq_reusing(model, inst, xs, us, (Vec::new(), Vec::new()))
}

/// [`build_lq`] written into the buffers of `spare` (cleared first; their capacity is
/// reused, so a caller that recycles them allocates nothing for the LQ data).
fn build_lq_reusing<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    model: &M,
    inst: &Instance<M, NX, NU>,
    xs: &[StateOf<M, NX, NU>],
    us: &[Vector<NU>],
    spare: LqBuffers<NX, NU>,
) -> LqProblem<NX, NU> {
    let t = xs.len() - 1;
    let (mut costs, mut dynamics) = spare;
    fill_costs(model, inst, xs, us, &mut costs);
    dynamics.clear();
    dynamics.extend((0..t).map(|i| {
        let (a, b) = model.plant().jacobians(&xs[i], &us[i]);
        StageDynamics { a, b, c: Vector::<NX>::zeros() }
    }));
    LqProblem { costs, dynamics, x_init: model.plant().boxminus(&inst.x0, &xs[0]) }
}

/// Buffers for an LQ subproblem's stage costs and dynamics, recycled by
/// [`super::batch::solve_batch`] (empty ones allocate as needed).
pub(crate) type LqBuffers<const NX: usize, const NU: usize> = (Vec<StageCost<NX, NU>>, Vec<StageDynamics<NX, NU>>);

/// The stage costs of [`build_lq`] alone (only `inst`'s Q, P, reference and soft
/// constraints are read).
pub(crate) fn build_costs<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    model: &M,
    inst: &Instance<M, NX, NU>,
    xs: &[StateOf<M, NX, NU>],
    us: &[Vector<NU>],
) -> Vec<StageCost<NX, NU>> {
    let mut costs = Vec::new();
    fill_costs(model, inst, xs, us, &mut costs);
    costs
}

/// Replaces `costs` by the stage costs at the nominal (xs, us).
fn fill_costs<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    model: &M,
    inst: &Instance<M, NX, NU>,
    xs: &[StateOf<M, NX, NU>],
    us: &[Vector<NU>],
    costs: &mut Vec<StageCost<NX, NU>>,
) {
    costs.clear();
    costs.extend((0..xs.len()).map(|i| {
        let (q, p) = inst.weights(i);
        model.quadratise(&xs[i], &us[i], q, p, &inst.reference, inst.soft)
    }));
    let t = xs.len() - 1;
    model.add_terminal(&mut costs[t], &xs[t], &inst.reference, inst.soft);
}

fn finite_instance<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(model: &M, inst: &Instance<M, NX, NU>) -> bool {
    model.plant().is_finite(&inst.x0) && inst.q.iter().chain(inst.p).all(|x| x.is_finite())
}

/// Solves one MPC problem (horizon T = `inst.q.len() − 1`).
pub fn solve<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(model: &M, opts: &SqpOptions, inst: &Instance<M, NX, NU>) -> Solution<M, NX, NU> {
    match start(model, opts, inst, Default::default(), true) {
        Ok(started) => finish(model, opts, inst, started, None, None),
        Err(fallback) => *fallback,
    }
}

/// A solve up to its first factorisation: the initial guess, its rollout, its cost (for
/// the line search) and the first LQ subproblem.
pub(crate) struct Started<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize> {
    xs: Vec<StateOf<M, NX, NU>>,
    us: Vec<Vector<NU>>,
    cost: f64,
    stats: SolveStats,
    /// The first iteration's LQ subproblem.
    pub lq: LqProblem<NX, NU>,
}

impl<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize> Started<M, NX, NU> {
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
pub(crate) fn start<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    model: &M,
    opts: &SqpOptions,
    inst: &Instance<M, NX, NU>,
    spare: LqBuffers<NX, NU>,
    kkt_residual: bool,
) -> Result<Started<M, NX, NU>, Box<Solution<M, NX, NU>>> {
    let nw = NX + NU;
    assert!(inst.q.len().is_multiple_of(nw) && inst.q.len() >= 2 * nw && inst.p.len() == inst.q.len(), "MPC instance: q and p need T + 1 ≥ 2 stages of {nw} weights");
    let t = inst.horizon();
    let plant = model.plant();
    let hover = plant.nominal_input();
    let hover_guess = || vec![hover; t + 1];
    // A warm start is the previous plan shifted by one step, its inputs clamped to the
    // vehicle's box (the soft box lets a plan leave it, and an open-loop rollout of such
    // inputs from a new state can tumble). It is used only where its rollout costs no more
    // than the hover rollout's: a one-iteration Gauss-Newton step from a tumbling nominal
    // is what made the shifted guess diverge, and the hover guess bounds it.
    let us: Vec<Vector<NU>> = match inst.warm_start {
        Some(w) if w.len() == t + 1 && finite_instance(model, inst) => {
            let warm: Vec<Vector<NU>> = (0..=t).map(|i| plant.clamp_input(&w[(i + 1).min(t)])).collect();
            let hover_us = hover_guess();
            let cost_of = |us: &[Vector<NU>]| total_cost(model, inst, &rollout(plant, &inst.x0, us), us);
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
    if !finite_instance(model, inst) {
        let empty_lq = LqProblem { costs: Vec::new(), dynamics: Vec::new(), x_init: Vector::<NX>::zeros() };
        return Err(Box::new(fallback(model, vec![inst.x0; t + 1], us, empty_lq, stats, Fallback::NonFiniteInput)));
    }
    let xs = rollout(plant, &inst.x0, &us);
    // The cost is only needed by the line search between iterations.
    let cost = if opts.iterations > 1 { total_cost(model, inst, &xs, &us) } else { f64::NAN };
    let lq = build_lq_reusing(model, inst, &xs, &us, spare);
    let mut started = Started { xs, us, cost, stats, lq };
    if kkt_residual {
        started.set_kkt_residual(reduced_gradient_norm(&started.lq));
    }
    Ok(started)
}

/// The nominal-input fallback of a solve that failed for `why`.
fn fallback<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    model: &M,
    xs: Vec<StateOf<M, NX, NU>>,
    us: Vec<Vector<NU>>,
    lq: LqProblem<NX, NU>,
    mut stats: SolveStats,
    why: Fallback,
) -> Solution<M, NX, NU> {
    stats.fallback = Some(why);
    stats.gradient_path = GradientPath::Zero;
    Solution {
        u0: model.plant().nominal_input(),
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
        last_alpha: 1.0,
    }
}

/// The rest of [`solve`] from a [`start`]: the SQP iterations. `first_factor`, when
/// given, is the factorisation of `started.lq` (by [`super::lq::factorize`] or its lane
/// form, bit for bit the same), computed by the caller; `first_solution`, when given, is
/// [`solve_states`] of `started.lq` with that factor (or its lane form, the same bits).
pub(crate) fn finish<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    model: &M,
    opts: &SqpOptions,
    inst: &Instance<M, NX, NU>,
    started: Started<M, NX, NU>,
    mut first_factor: Option<Result<RiccatiFactor<NX, NU>, LqError>>,
    mut first_solution: Option<LqSolution<NX, NU>>,
) -> Solution<M, NX, NU> {
    let t = inst.horizon();
    let plant = model.plant();
    let Started { mut xs, mut us, mut cost, mut stats, lq } = started;
    let mut first_lq = Some(lq);
    let mut steps: Vec<Step<M, NX, NU>> = Vec::with_capacity(opts.iterations.saturating_sub(1));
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
        // gains of the line search, which a one-iteration solve does not run.
        let factor = if opts.solver == LqSolver::Riccati || opts.iterations > 1 {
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
            let mut states: Vec<StateOf<M, NX, NU>> = (0..=t).map(|i| plant.boxplus(&xs[i], &sol.x[i])).collect();
            let mut inputs: Vec<Vector<NU>> = (0..=t).map(|i| us[i] + sol.u[i]).collect();
            let mut last_alpha = 1.0;
            if opts.iterations > 1 {
                // The last step is line-searched too; a full step that lowers the cost is
                // kept as it is (the LQ step and its prediction).
                let f = factor.as_ref().expect("factorised whenever the solve runs two or more iterations");
                match line_search(model, opts, inst, &xs, &us, f, &sol, cost) {
                    Some((1.0, ..)) => {}
                    Some((alpha, new_x, new_u, _)) => (last_alpha, states, inputs) = (alpha, new_x, new_u),
                    None => {
                        stats.stalled += 1;
                        (last_alpha, states, inputs) = (0.0, xs.clone(), us.clone());
                    }
                }
            }
            let u0 = inputs[0];
            if !u0.iter().all(|v| v.is_finite()) {
                return fallback(model, xs, us, lq, stats, Fallback::NonFiniteOutput);
            }
            // A converged solve needs only its last LQ step (fixed-point IFT).
            if stats.iterations > 1 && last_alpha == 1.0 && stats.kkt_residual <= opts.fixed_point_tol * stats.initial_kkt_residual {
                stats.gradient_path = GradientPath::FixedPoint;
                steps = Vec::new();
            }
            return Solution {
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
                last_alpha,
            };
        }
        // Line search on the rollout of the feedback update.
        let factor = factor.expect("factorised whenever another iteration follows");
        let accepted = line_search(model, opts, inst, &xs, &us, &factor, &sol, cost);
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
        // The step is kept for the unrolled backward (moved, not copied; its LQ data are
        // dropped and rebuilt by the backward).
        steps.push(Step { states, inputs, factor, solution: sol, alpha });
    }
}

/// An accepted step of the line search: (α, states, inputs, cost).
type Accepted<M, const NX: usize, const NU: usize> = (f64, Vec<StateOf<M, NX, NU>>, Vec<Vector<NU>>, f64);

/// The line search of an SQP iteration: the rollout from x̃ of the feedback update
/// u_i = ū_i + α k'_i + K_i (x_i ⊟ x̄_i), α = 1, ½, ¼, … (`opts.line_search_steps`
/// halvings), the first that does not raise the cost beyond rounding: (α, states, inputs,
/// cost), or None.
#[allow(clippy::too_many_arguments)]
fn line_search<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    model: &M,
    opts: &SqpOptions,
    inst: &Instance<M, NX, NU>,
    xs: &[StateOf<M, NX, NU>],
    us: &[Vector<NU>],
    factor: &RiccatiFactor<NX, NU>,
    sol: &LqSolution<NX, NU>,
    cost: f64,
) -> Option<Accepted<M, NX, NU>> {
    let t = inst.horizon();
    let plant = model.plant();
    let mut alpha = 1.0;
    for _ in 0..=opts.line_search_steps {
        let mut new_x = Vec::with_capacity(t + 1);
        let mut new_u = Vec::with_capacity(t + 1);
        new_x.push(inst.x0);
        for i in 0..=t {
            let dx = plant.boxminus(&new_x[i], &xs[i]);
            let k_ff = sol.u[i] - factor.gain(i) * sol.x[i];
            let u = us[i] + k_ff * alpha + factor.gain(i) * dx;
            new_u.push(u);
            if i < t {
                new_x.push(plant.step(&new_x[i], &u));
            }
        }
        let c = total_cost(model, inst, &new_x, &new_u);
        // Accept a step that does not raise the cost beyond rounding, so that the
        // iteration keeps converging once the decrease is below the cost's precision.
        if c.is_finite() && c <= cost + 1e-12 * cost.abs().max(1.0) {
            return Some((alpha, new_x, new_u, c));
        }
        alpha *= 0.5;
    }
    None
}

#[cfg(test)]
mod tests;
