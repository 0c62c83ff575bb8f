//! Batched host solves and their IFT backward, in flat arrays (the layout of the Burn op).
//!
//! Layout, for an [`MpcProblem`] of chart dimension NX and NU inputs: `q`, `p`:
//! `[B, T+1, NX+NU]` row-major; `x0`: `[B, STATE_LEN]` ([`super::Plant::STATE_LEN`]; the
//! quadrotor's 13 as [p, v, q_w, q_x, q_y, q_z, ω]); output u*_0: `[B, NU]`.
//!
//! Backward for a loss ℓ(u*_0) with incoming gradient ḡ = ∂ℓ/∂u*_0 (see [`super::lq`]):
//! the adjoint η̂ = (x̂, û, λ̂) is one more pass of the forward factorisation with
//! ∂ℓ/∂u_0 = ḡ as the only right-hand side; with W = blockdiag(E, I₄) (E the error-chart
//! Jacobian), ω̄ the nominal decision and z* = (δx*, δu*) the LQ solution (paper eq. 9,
//! ∂η*/∂Y = −K⁻¹[2 diag(ω*) I; 0 0]):
//! ```text
//! ∂ℓ/∂Q_i,k = −2 (W ẑ_i)_k (ω̄_i + W z*_i)_k        ∂ℓ/∂P_i,k = −(W ẑ_i)_k
//! ∂ℓ/∂x̃ = μ_0       (chart; see [`super::tangent`]: the linearisation moves with x̃)
//! ```
//! mapped to the flat coordinates of x̃ by [`super::Plant::gradient_to_flat`] (the
//! quadrotor's: ∂ℓ/∂q = 2 q ⊗ [0, ∂ℓ/∂δθ], tangent to |q| = 1).
//!
//! Which derivative each problem gets is the forward's decision
//! ([`super::solver::GradientPath`], from the solve's relative KKT residual):
//! - one SQP iteration: the VJP above through the LQ subproblem at the initial guess, the
//!   exact derivative of the forward;
//! - K ≥ 2 iterations that did not converge: the same VJP for the last iteration, with the
//!   cotangent of its nominal inputs chained back through the K − 1 earlier iterations
//!   ([`super::unroll`]): the exact derivative of the K iterations that ran, line-search
//!   step sizes held fixed;
//! - a converged solve: the fixed-point IFT of the SQP map (see [`backward_batch`]);
//! - a fallback: zero gradients.
//!
//! The x̃ gradient of one iteration pulls every stage's data cotangent back to its
//! linearisation point (`pullback`) and is computed only when asked for; with more
//! iterations the chain needs those pullbacks anyway.
//!
//! For the op under autodiff, [`solve_batch_for_gradients`] moves the one-iteration VJP of
//! ∂/∂Q, ∂/∂P into the forward: the adjoint is linear in ḡ, so its response to the four
//! directions of ∂ℓ/∂u_0 is formed while the factorisation is in cache
//! ([`FirstInputSensitivity`]), and the solution keeps that instead of its linearisation
//! (a lean solution; [`with_linearisation`] rebuilds the rest, bit for bit).

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::lq::{
    LANES, LaneSolveBuffers, LqError, LqProblem, LqSolution, RiccatiFactor, RiccatiStage, StageResponse, adjoint_problem, costates, factorize, factorize_lanes_reusing,
    factorize_solve_lanes, first_input_response_into, solve_adjoint_inputs, solve_states,
};
use super::pcg::solve_pcg;
use super::plant::{Cotangent, MpcProblem, Plant, ReferenceOf, StateOf, Vector};
use super::solver::{GradientPath, Instance, LqBuffers, LqSolver, Solution, SqpOptions, Started, build_costs, build_lq, finish, start};
use super::unroll::step_vjp;

/// Host data of one batch that is not a tensor.
pub struct Batch<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize> {
    /// The prediction model: the plant and the stage problem on it.
    pub model: M,
    /// Solver options.
    pub opts: SqpOptions,
    /// Horizon T.
    pub horizon: usize,
    /// Per environment: the reference.
    pub references: Vec<ReferenceOf<M, NX, NU>>,
    /// Per environment: the problem's constants (soft constraints, terminal metric).
    pub soft: Vec<M::Constraints>,
    /// Optional per environment: a previous input sequence u_0..u_T, shifted by one step
    /// as the initial guess (SPEC §5's warm start). Absent: the hover rollout from x̃,
    /// which PPO needs so that the update recomputes the rollout's action exactly. The
    /// gradients hold the supplied sequence fixed (it does not depend on Q, P or x̃).
    pub warm_starts: Option<Vec<Vec<Vector<NU>>>>,
}

impl<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize> Clone for Batch<M, NX, NU> {
    fn clone(&self) -> Self {
        Self {
            model: self.model.clone(),
            opts: self.opts.clone(),
            horizon: self.horizon,
            references: self.references.clone(),
            soft: self.soft.clone(),
            warm_starts: self.warm_starts.clone(),
        }
    }
}

impl<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize> std::fmt::Debug for Batch<M, NX, NU> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Batch").field("model", &self.model).field("opts", &self.opts).field("horizon", &self.horizon).field("references", &self.references).field("soft", &self.soft).finish_non_exhaustive()
    }
}

/// The quadrotor's batch.
pub type MpcBatch = Batch<crate::quadrotor::Quadrotor, 12, 4>;

impl<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize> Batch<M, NX, NU> {
    /// Number of problems.
    pub fn len(&self) -> usize {
        self.references.len()
    }

    /// True when the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.references.is_empty()
    }
}

/// Problem `b`'s rows of a flat `[B, T+1, NX+NU]` weight array.
fn rows<const NX: usize, const NU: usize>(flat: &[f64], b: usize, t: usize) -> &[f64] {
    let per = (t + 1) * (NX + NU);
    &flat[b * per..(b + 1) * per]
}

/// Solves every problem of the batch (in parallel): `q`, `p` `[B, T+1, NX+NU]`, `x0`
/// `[B, STATE_LEN]`. A row of `x0` that is not a state (the quadrotor's: non-finite, zero
/// quaternion) is passed on as non-finite so that the solver's fallback policy handles and
/// counts it.
pub fn solve_batch<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(batch: &Batch<M, NX, NU>, q: &[f64], p: &[f64], x0: &[f64]) -> Vec<Solution<M, NX, NU>> {
    solve_batch_with(batch, q, p, x0, false)
}

/// [`solve_batch`] for a backward to follow (what the op does under autodiff): each
/// one-iteration Riccati solve also forms its [`FirstInputSensitivity`], which
/// [`backward_batch`] reads instead of the factorisation and the dynamics, and keeps only
/// its trajectories, statistics and sensitivity: a *lean* solution, without `lq.dynamics`,
/// `factor` and `lq_solution`. [`with_linearisation`] rebuilds those, bit for bit, for
/// the callers that read them (the x̃ backward, the stability bounds). Every other solve
/// (fallbacks, more iterations, PCG) is kept whole.
///
/// The reason is memory traffic: a batch of 2048 whole solutions is 55 MB, more than the
/// last-level cache, and reading it back was most of the backward's time.
pub fn solve_batch_for_gradients<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(batch: &Batch<M, NX, NU>, q: &[f64], p: &[f64], x0: &[f64]) -> Vec<Solution<M, NX, NU>> {
    solve_batch_with(batch, q, p, x0, true)
}

/// True for a lean solution of [`solve_batch_for_gradients`] (no linearisation kept).
pub fn is_lean<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(s: &Solution<M, NX, NU>) -> bool {
    s.sensitivity.is_some() && s.factor.is_none()
}

/// Problem `b`'s solution with its last LQ subproblem (stage costs included), its
/// factorisation and its LQ solution: `s` itself unless it is lean ([`is_lean`]), then
/// rebuilt from its nominal trajectory with `q`, `p` `[B, T+1, NX+NU]` the forward's. The
/// rebuild repeats the forward's operations (the linearisation at the same nominal, the
/// scalar factorisation, which equals the lane one bit for bit, and the state solve), so
/// the numbers are the forward's.
pub fn with_linearisation<'a, M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    batch: &Batch<M, NX, NU>,
    b: usize,
    s: &'a Solution<M, NX, NU>,
    q: &[f64],
    p: &[f64],
) -> std::borrow::Cow<'a, Solution<M, NX, NU>> {
    if !is_lean(s) {
        return std::borrow::Cow::Borrowed(s);
    }
    let t = batch.horizon;
    let inst = Instance::<M, NX, NU> { x0: s.nominal_states[0], reference: batch.references[b], q: rows::<NX, NU>(q, b, t), p: rows::<NX, NU>(p, b, t), soft: &batch.soft[b], warm_start: None };
    let lq = build_lq(&batch.model, &inst, &s.nominal_states, &s.nominal_inputs);
    let factor = factorize(&lq, batch.opts.regularisation).expect("the forward factorised this LQ subproblem");
    let lq_solution = solve_states(&factor, &lq);
    let mut whole = s.clone();
    (whole.lq, whole.factor, whole.lq_solution) = (lq, Some(factor), Some(lq_solution));
    std::borrow::Cow::Owned(whole)
}

fn solve_batch_with<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(batch: &Batch<M, NX, NU>, q: &[f64], p: &[f64], x0: &[f64], sensitivities: bool) -> Vec<Solution<M, NX, NU>> {
    let n = batch.len();
    let t = batch.horizon;
    let nw = NX + NU;
    let ns = <M::Plant as Plant<NX, NU>>::STATE_LEN;
    assert_eq!(q.len(), n * (t + 1) * nw, "q: expected [{n}, {}, {nw}]", t + 1);
    assert_eq!(p.len(), n * (t + 1) * nw, "p: expected [{n}, {}, {nw}]", t + 1);
    assert_eq!(x0.len(), n * ns, "x0: expected [{n}, {ns}]");
    let plant = batch.model.plant();
    // Groups of LANES problems: each problem starts on its own, the group's first LQ
    // subproblems are factorised together in vector lanes (bit for bit the scalar
    // factorisation), and each problem finishes on its own.
    let needs_factor = Started::<M, NX, NU>::needs_factor(&batch.opts);
    let groups: Vec<Vec<Solution<M, NX, NU>>> = (0..n.div_ceil(LANES))
        .into_par_iter()
        .with_min_len(2)
        // The buffers of the group's first LQ subproblems (and of a lean solve's
        // factorisations and response), reused across the groups of a rayon job
        // (`GroupBuffers`).
        .map_init(
            || GroupBuffers::<NX, NU> {
                lq: Default::default(),
                factors: Default::default(),
                responses: Default::default(),
                lanes: Default::default(),
                decision: vec![[0.0; NU]; nw],
            },
            |GroupBuffers { lq: spare_lq, factors: spare_factors, responses, lanes, decision }, g| {
                let members = g * LANES..((g + 1) * LANES).min(n);
                let mut insts = Vec::with_capacity(LANES);
                for b in members {
                    let state = plant.state_from_flat(&x0[b * ns..(b + 1) * ns]).unwrap_or_else(|| plant.non_finite_state());
                    insts.push(Instance::<M, NX, NU> {
                        x0: state,
                        reference: batch.references[b],
                        q: rows::<NX, NU>(q, b, t),
                        p: rows::<NX, NU>(p, b, t),
                        soft: &batch.soft[b],
                        warm_start: batch.warm_starts.as_ref().map(|w| w[b].as_slice()),
                    });
                }
                // With Riccati the lanes solve the first LQ subproblems and form their KKT
                // residuals beside the factorisation, and with one iteration the adjoint's
                // responses of the sensitivities.
                let in_lanes = batch.opts.solver == LqSolver::Riccati;
                let lane_responses = in_lanes && sensitivities && batch.opts.iterations == 1;
                let starts: Vec<Result<Started<M, NX, NU>, Box<Solution<M, NX, NU>>>> =
                    insts.iter().zip(spare_lq.iter_mut()).map(|(inst, spare)| start(&batch.model, &batch.opts, inst, std::mem::take(spare), !in_lanes)).collect();
                let ready: Vec<&LqProblem<NX, NU>> = starts.iter().filter_map(|s| s.as_ref().ok().map(|s| &s.lq)).collect();
                let mut firsts: std::vec::IntoIter<First<NX, NU>> = if !needs_factor || ready.is_empty() {
                    Vec::new()
                } else if in_lanes {
                    factorize_solve_lanes(&ready, batch.opts.regularisation, spare_factors, lanes, lane_responses.then_some(&mut responses[..]))
                        .into_iter()
                        .map(|r| (r.first.map(|(f, s)| (f, Some(s))), Some(r.kkt_residual)))
                        .collect()
                } else {
                    factorize_lanes_reusing(&ready, batch.opts.regularisation, spare_factors).into_iter().map(|r| (r.map(|f| (f, None)), None)).collect()
                }
                .into_iter();
                let mut next_factor = 0;
                // A started problem's place among `ready` (its lane).
                let mut ready_index = 0;
                starts
                    .into_iter()
                    .zip(&insts)
                    .zip(spare_lq.iter_mut())
                    .map(|((s, inst), spare)| match s {
                        Ok(mut started) => {
                            let lane = ready_index;
                            ready_index += 1;
                            let (factor, solution) = match firsts.next() {
                                Some((first, residual)) => {
                                    if let Some(r) = residual {
                                        started.set_kkt_residual(r);
                                    }
                                    match first {
                                        Ok((f, s)) => (Some(Ok(f)), s),
                                        Err(e) => (Some(Err(e)), None),
                                    }
                                }
                                None => (None, None),
                            };
                            let mut sol = finish(&batch.model, &batch.opts, inst, started, factor, solution);
                            if sensitivities {
                                sol.sensitivity = if lane_responses {
                                    FirstInputSensitivity::from_response(batch, &inst.reference, &sol, &responses[lane], decision)
                                } else {
                                    FirstInputSensitivity::of(batch, &inst.reference, &sol, &mut responses[0], decision)
                                };
                                // A lean solution: what the backward of a loss on u*_0 reads
                                // is in the sensitivity; the rest is rebuilt on demand
                                // (`with_linearisation`), so that the batch keeps 10 kB per
                                // problem instead of 27 kB. The buffers of the dynamics and
                                // the factorisation serve the job's next group.
                                if sol.sensitivity.is_some() {
                                    spare.1 = std::mem::take(&mut sol.lq.dynamics);
                                    if let Some(f) = sol.factor.take() {
                                        spare_factors[next_factor] = f.stages;
                                        next_factor += 1;
                                    }
                                    sol.lq_solution = None;
                                }
                            }
                            // The backward rebuilds the stage costs where it needs them
                            // (`MpcSolution::lq`); PCG's adjoint solve needs them always.
                            // Their buffer serves the job's next group.
                            if batch.opts.solver == LqSolver::Riccati {
                                spare.0 = std::mem::take(&mut sol.lq.costs);
                            }
                            sol
                        }
                        Err(fallback) => *fallback,
                    })
                    .collect()
            },
        )
        .collect();
    groups.into_iter().flatten().collect()
}

/// A problem's first factorisation (and state solve, from the lanes) and its KKT residual.
type First<const NX: usize, const NU: usize> = (Result<(RiccatiFactor<NX, NU>, Option<LqSolution<NX, NU>>), LqError>, Option<f64>);

/// One rayon job's buffers in `solve_batch`, reused by its groups.
struct GroupBuffers<const NX: usize, const NU: usize> {
    /// Per lane, the spare buffers of the first LQ subproblem (its stage costs; its
    /// dynamics too where the solution is lean).
    lq: [LqBuffers<NX, NU>; LANES],
    /// The stages of the lean solutions' factorisations, for the next group's.
    factors: [Vec<RiccatiStage<NX, NU>>; LANES],
    /// Per lane, the adjoint's response of the lean solution being formed.
    responses: [Vec<StageResponse<NX, NU>>; LANES],
    /// The lanes' per-stage data of their solves.
    lanes: LaneSolveBuffers<NX, NU>,
    /// One stage's rows of W Ẑ (NX + NU).
    decision: Vec<[f64; NU]>,
}

/// The backward of a one-iteration Riccati solve for a loss on u*_0 alone, formed by the
/// forward while its factorisation and dynamics are in cache. With Ẑ_i = (X_i; U_i) the
/// adjoint's response to ḡ = ∂ℓ/∂u*_0 ([`first_input_response_into`]) and W_i the chart-to-
/// decision map, entry i·(NX + NU) + k holds the row ∂(∂ℓ/∂P_i,k)/∂ḡ = −(W_i Ẑ_i)_k and the
/// decision w*_i,k = (ω̄_i + W_i z*_i)_k, so that (module doc)
/// ```text
/// ∂ℓ/∂P_i,k = −(W_i Ẑ_i ḡ)_k        ∂ℓ/∂Q_i,k = 2 (∂ℓ/∂P_i,k) w*_i,k
/// ```
/// The backward then reads 7 kB per problem (T = 10) instead of the 25 kB of the
/// factorisation, the dynamics and the trajectories.
#[derive(Clone, Debug, PartialEq)]
pub struct FirstInputSensitivity<const NU: usize> {
    /// Per (stage, coordinate): the row of ∂(∂ℓ/∂P)/∂ḡ and w*.
    pub entries: Vec<([f64; NU], f64)>,
}

impl<const NU: usize> FirstInputSensitivity<NU> {
    /// The sensitivity of a solve whose backward is the one-iteration VJP (one SQP
    /// iteration, Riccati, no fallback); None for any other solve.
    /// `response` is a buffer for the adjoint's response (its values are replaced).
    fn of<M: MpcProblem<NX, NU>, const NX: usize>(
        batch: &Batch<M, NX, NU>,
        reference: &ReferenceOf<M, NX, NU>,
        s: &Solution<M, NX, NU>,
        response: &mut Vec<StageResponse<NX, NU>>,
        rows: &mut [[f64; NU]],
    ) -> Option<Self> {
        first_input_response_into(Self::one_iteration(s)?, &s.lq, response);
        Self::from_response(batch, reference, s, response, rows)
    }

    /// The factorisation of a solve whose backward is the one-iteration VJP.
    fn one_iteration<M: MpcProblem<NX, NU>, const NX: usize>(s: &Solution<M, NX, NU>) -> Option<&RiccatiFactor<NX, NU>> {
        // A factorisation at the end means Riccati without a fallback (PCG's last solve and
        // the fallbacks keep none); no earlier steps and the unrolled path mean one iteration.
        let (Some(factor), Some(_)) = (&s.factor, &s.lq_solution) else { return None };
        (s.stats.gradient_path == GradientPath::Unrolled && s.steps.is_empty()).then_some(factor)
    }

    /// [`Self::of`] with `response`, the [`first_input_response_into`] of `s`'s
    /// factorisation (formed by the caller: the batch's lanes).
    fn from_response<M: MpcProblem<NX, NU>, const NX: usize>(
        batch: &Batch<M, NX, NU>,
        reference: &ReferenceOf<M, NX, NU>,
        s: &Solution<M, NX, NU>,
        response: &[StageResponse<NX, NU>],
        rows: &mut [[f64; NU]],
    ) -> Option<Self> {
        Self::one_iteration(s)?;
        let sol = s.lq_solution.as_ref()?;
        let nw = NX + NU;
        let mut entries = Vec::with_capacity(response.len() * nw);
        let (mut w_star, mut w_step) = (vec![0.0; nw], vec![0.0; nw]);
        for (i, z) in response.iter().enumerate() {
            let (xn, un) = (&s.nominal_states[i], &s.nominal_inputs[i]);
            decision_at(&batch.model, xn, un, reference, &sol.x[i], &sol.u[i], &mut w_star, &mut w_step);
            batch.model.response_to_decision(xn, reference, z, rows);
            for k in 0..nw {
                entries.push((rows[k].map(|v| -v), w_star[k]));
            }
        }
        Some(Self { entries })
    }
}

/// w* = ω̄ + W (δx, δu), written to `w_star` (`step` is a buffer).
#[allow(clippy::too_many_arguments)]
fn decision_at<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    model: &M,
    x: &StateOf<M, NX, NU>,
    u: &Vector<NU>,
    r: &ReferenceOf<M, NX, NU>,
    dx: &Vector<NX>,
    du: &Vector<NU>,
    w_star: &mut [f64],
    step: &mut [f64],
) {
    model.decision(x, u, r, w_star);
    model.chart_to_decision(x, r, dx, du, step);
    for (w, d) in w_star.iter_mut().zip(step.iter()) {
        *w += d;
    }
}

/// The first inputs u*_0 of solved problems, `[B, NU]`.
pub fn first_inputs<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(solutions: &[Solution<M, NX, NU>]) -> Vec<f64> {
    solutions.iter().flat_map(|s| s.u0.iter().copied()).collect()
}

/// Gradients of ℓ with respect to the op's inputs.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchGradients {
    /// ∂ℓ/∂Q diag, `[B, T+1, NX+NU]`.
    pub q: Vec<f64>,
    /// ∂ℓ/∂P, `[B, T+1, NX+NU]`.
    pub p: Vec<f64>,
    /// ∂ℓ/∂x̃, `[B, STATE_LEN]`.
    pub x0: Vec<f64>,
}

/// One problem's vector-Jacobian product through the final LQ subproblem, for a cotangent
/// `dl_du[i]` on every predicted input: ∂/∂Q, ∂/∂P are written to the flat `[T+1, NX+NU]`
/// slices `gq`, `gp`; when asked, ∂/∂x̃ in the chart (`want_x`) and the cotangent of the
/// nominal inputs ū (`want_u`, otherwise empty) are returned.
struct Vjp<const NX: usize, const NU: usize> {
    x0: Vector<NX>,
    u_nominal: Vec<Vector<NU>>,
}

#[allow(clippy::too_many_arguments)]
fn problem_vjp<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    batch: &Batch<M, NX, NU>,
    b: usize,
    s: &Solution<M, NX, NU>,
    qb: &[f64],
    pb: &[f64],
    dl_du: &[Vector<NU>],
    want_x: bool,
    want_u: bool,
    gq: &mut [f64],
    gp: &mut [f64],
) -> Option<Vjp<NX, NU>> {
    let t = batch.horizon;
    let nw = NX + NU;
    let model = &batch.model;
    let sol = s.lq_solution.as_ref()?;
    let reference = &batch.references[b];
    // The x̃ and ū paths read the stage costs, which `solve_batch` does not keep with the
    // Riccati solver: rebuilt from the nominal, the same numbers.
    let rebuilt;
    let lq = if (want_x || want_u) && s.lq.costs.is_empty() {
        let inst = Instance::<M, NX, NU> { x0: s.nominal_states[0], reference: *reference, q: qb, p: pb, soft: &batch.soft[b], warm_start: None };
        let costs = build_costs(model, &inst, &s.nominal_states, &s.nominal_inputs);
        rebuilt = LqProblem { costs, dynamics: s.lq.dynamics.clone(), x_init: s.lq.x_init };
        &rebuilt
    } else {
        &s.lq
    };
    // The adjoint solve uses the forward's solver: the Riccati factorisation again, or PCG
    // on the adjoint system. Its costates λ̂ are only read by the x̃ and ū paths.
    let adj = match (batch.opts.solver, &s.factor) {
        (LqSolver::Riccati, Some(f)) => solve_adjoint_inputs(f, lq, dl_du, want_x || want_u),
        (LqSolver::Riccati, None) => return None,
        (LqSolver::Pcg, _) => {
            let dl_dx = vec![Vector::<NX>::zeros(); t + 1];
            solve_pcg(&adjoint_problem(lq, &dl_dx, dl_du), &batch.opts.pcg).ok()?.0
        }
    };
    let (mut w_hat, mut w_star, mut w_step) = (vec![0.0; nw], vec![0.0; nw], vec![0.0; nw]);
    for i in 0..=t {
        let (xn, un) = (&s.nominal_states[i], &s.nominal_inputs[i]);
        model.chart_to_decision(xn, reference, &adj.x[i], &adj.u[i], &mut w_hat);
        decision_at(model, xn, un, reference, &sol.x[i], &sol.u[i], &mut w_star, &mut w_step);
        for k in 0..nw {
            gq[i * nw + k] = -2.0 * w_hat[k] * w_star[k];
            gp[i * nw + k] = -w_hat[k];
        }
    }
    let mut out = Vjp { x0: Vector::<NX>::zeros(), u_nominal: if want_u { vec![Vector::<NU>::zeros(); t + 1] } else { Vec::new() } };
    if !(want_x || want_u) {
        return Some(out);
    }
    // The data D_i move with the nominal x̄_i (and ū_i): pull ∂ℓ/∂D_i back to the nominal
    // point (`pullback`, the transpose of `tangent`) and run the recursion back along the rollout,
    // μ_i = c_i + A_iᵀ μ_{i+1}; the ū_i cotangent is c^u_i + B_iᵀ μ_{i+1}.
    let with_costates;
    let sol = if sol.lambda.is_empty() {
        let lambda = costates(lq, &sol.x, &sol.u, |i| lq.costs[i].g_x);
        with_costates = LqSolution { x: sol.x.clone(), u: sol.u.clone(), lambda };
        &with_costates
    } else {
        sol
    };
    let soft = &batch.soft[b];
    let mut mu = Vector::<NX>::zeros();
    for i in (0..=t).rev() {
        let (xn, un) = (&s.nominal_states[i], &s.nominal_inputs[i]);
        let last = i == t;
        // ∂ℓ/∂D_i of the IFT (`lq::gradients_from_adjoint`), on the entries the data depend on.
        let mut cot = M::Cotangent::from_gradient(-adj.x[i], -adj.u[i]);
        cot.sub_sym_outer_x(&adj.x[i], &sol.x[i]);
        cot.sub_sym_outer_u(&adj.u[i], &sol.u[i]);
        if !last {
            cot.sub_outer_a(&adj.lambda[i + 1], &sol.x[i]);
            cot.sub_outer_a(&sol.lambda[i + 1], &adj.x[i]);
            cot.sub_outer_b(&adj.lambda[i + 1], &sol.u[i]);
            cot.sub_outer_b(&sol.lambda[i + 1], &adj.u[i]);
        }
        let (q_i, p_i) = (&qb[i * nw..(i + 1) * nw], &pb[i * nw..(i + 1) * nw]);
        let (c, cu) = model.pullback(xn, un, q_i, p_i, reference, soft, &lq.costs[i].h_uu, &cot, last, want_u);
        if want_u {
            let bt_mu = if last { Vector::<NU>::zeros() } else { lq.dynamics[i].b.tr_mul(&mu) };
            out.u_nominal[i] = cu + bt_mu;
        }
        mu = if last { c } else { c + lq.dynamics[i].a.tr_mul(&mu) };
    }
    out.x0 = mu;
    Some(out)
}

/// The unrolled VJP of a solve of K ≥ 2 iterations ([`super::unroll`]): the last
/// iteration's VJP with the cotangent of its nominal inputs, then every earlier step in
/// reverse. Writes ∂/∂Q, ∂/∂P to `gq`, `gp`; returns the chart ∂ℓ/∂x̃. `chain = false`
/// drops the chain between iterates (the last LQ step with its nominal held fixed; what
/// the backward computed before issue 11), for the tests' mutation check only.
#[allow(clippy::too_many_arguments)]
fn unrolled_vjp<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    batch: &Batch<M, NX, NU>,
    b: usize,
    s: &Solution<M, NX, NU>,
    qb: &[f64],
    pb: &[f64],
    g0: &Vector<NU>,
    chain: bool,
    gq: &mut [f64],
    gp: &mut [f64],
) -> Option<Vector<NX>> {
    let t = batch.horizon;
    let mut dl_du = vec![Vector::<NU>::zeros(); t + 1];
    dl_du[0] = *g0;
    let v = problem_vjp(batch, b, s, qb, pb, &dl_du, true, chain, gq, gp)?;
    let mut x0 = v.x0;
    if !chain {
        return Some(x0);
    }
    // u*_0 = ū_0 + δu*_0: the identity part of the last iteration's output.
    let mut zeta = v.u_nominal;
    zeta[0] += g0;
    let inst = Instance::<M, NX, NU> {
        x0: s.nominal_states[0],
        reference: batch.references[b],
        q: qb,
        p: pb,
        soft: &batch.soft[b],
        warm_start: None,
    };
    // Each step's LQ data, rebuilt from its nominal once: for its own VJP, then as the
    // "next" Jacobians of the step before.
    let mut next_lq: Option<LqProblem<NX, NU>> = None;
    for j in (0..s.steps.len()).rev() {
        let step = &s.steps[j];
        let lq = build_lq(&batch.model, &inst, &step.states, &step.inputs);
        let (next_states, next_dynamics) = match (&next_lq, s.steps.get(j + 1)) {
            (Some(next), Some(n)) => (&n.states, &next.dynamics),
            _ => (&s.nominal_states, &s.lq.dynamics),
        };
        zeta = step_vjp(&batch.model, &inst, step, &lq, next_states, next_dynamics, &zeta, gq, gp, &mut x0);
        next_lq = Some(lq);
    }
    Some(x0)
}

/// IFT backward of [`solve_batch`] for the incoming gradient `grad_u0` `[B, NU]`, given the
/// forward's `q`, `p` `[B, T+1, NX+NU]`. `want_x0` adds ∂ℓ/∂x̃ (otherwise zeros; with two or
/// more unrolled iterations it comes at no extra cost and is always filled). Each problem
/// takes the path its solve recorded ([`GradientPath`]):
///
/// - [`GradientPath::Unrolled`]: one iteration, the VJP through the LQ subproblem at the
///   initial guess; K ≥ 2 iterations, the derivative of the K iterations themselves
///   ([`super::unroll`], line-search step sizes held fixed).
/// - [`GradientPath::FixedPoint`] (converged): the IFT of the fixed point u* = G(u*; θ) of
///   the SQP map G(ū) = ū + δu*(ū): the cotangent w solves (I − ∂G/∂ū)ᵀ w = ḡ (a dense
///   (T+1)·NU system built from (T+1)·NU VJPs), then ∂ℓ/∂θ = (∂G/∂θ)ᵀ w. This treats the last
///   nominal as the fixed point; the solver only records this path when the relative KKT
///   residual is below [`SqpOptions::fixed_point_tol`].
/// - [`GradientPath::Zero`] (fallback to hover): zero gradients (the output does not
///   depend on the inputs).
pub fn backward_batch<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    batch: &Batch<M, NX, NU>,
    solutions: &[Solution<M, NX, NU>],
    q: &[f64],
    p: &[f64],
    grad_u0: &[f64],
    want_x0: bool,
) -> BatchGradients {
    backward_batch_with(batch, solutions, q, p, grad_u0, want_x0, true)
}

/// [`backward_batch`] with the chain between iterates optionally dropped (`chain = false`,
/// the tests' mutation check).
pub(crate) fn backward_batch_with<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    batch: &Batch<M, NX, NU>,
    solutions: &[Solution<M, NX, NU>],
    q: &[f64],
    p: &[f64],
    grad_u0: &[f64],
    want_x0: bool,
    chain: bool,
) -> BatchGradients {
    let n = solutions.len();
    let t = batch.horizon;
    assert_eq!(grad_u0.len(), n * NU, "grad_u0: expected [{n}, {NU}]");
    let nu = (t + 1) * NU;
    let per = (t + 1) * (NX + NU);
    let ns = <M::Plant as Plant<NX, NU>>::STATE_LEN;
    // Each problem writes its rows of the outputs in place (zeros where it fell back). The
    // rows start zeroed, in parallel.
    let zeros = |len: usize| {
        let mut v = Vec::with_capacity(len);
        v.par_extend(rayon::iter::repeat_n(0.0, len));
        v
    };
    let mut out = BatchGradients { q: zeros(n * per), p: zeros(n * per), x0: vec![0.0; n * ns] };
    out.q
        .par_chunks_mut(per)
        .zip(out.p.par_chunks_mut(per))
        .zip(out.x0.par_chunks_mut(ns))
        .zip(solutions.par_iter())
        .enumerate()
        .with_min_len(8)
        .for_each(|(b, (((gq, gp), gx), s))| {
            let g0 = Vector::<NU>::from_column_slice(&grad_u0[b * NU..(b + 1) * NU]);
            let path = s.stats.gradient_path;
            if path == GradientPath::Zero || s.stats.fallback.is_some() {
                return zero(gq, gp);
            }
            if let (Some(sens), false) = (&s.sensitivity, want_x0) {
                // ∂ℓ/∂P = −Ŵ ḡ and ∂ℓ/∂Q = 2 (∂ℓ/∂P) ⊙ w* ([`FirstInputSensitivity`]).
                for ((a, b), (row, w_star)) in gq.iter_mut().zip(gp.iter_mut()).zip(&sens.entries) {
                    *b = dot_row(row, &g0);
                    *a = 2.0 * *b * w_star;
                }
                return;
            }
            // The x̃ gradient needs the linearisation that a lean solution does not keep.
            let full = with_linearisation(batch, b, s, q, p);
            let s = &*full;
            let unrolled = path == GradientPath::Unrolled && !s.steps.is_empty();
            // Q and P per stage are only read by the directional derivatives (x̃, ū paths).
            let needs_stages = want_x0 || unrolled || path == GradientPath::FixedPoint;
            let (qb, pb): (&[f64], &[f64]) = if needs_stages { (rows::<NX, NU>(q, b, t), rows::<NX, NU>(p, b, t)) } else { (&[], &[]) };
            let x0_chart = if unrolled {
                let Some(x) = unrolled_vjp(batch, b, s, qb, pb, &g0, chain, gq, gp) else { return zero(gq, gp) };
                x
            } else {
                let mut dl_du = vec![Vector::<NU>::zeros(); t + 1];
                dl_du[0] = g0;
                if path == GradientPath::FixedPoint {
                    // (I − ∂G/∂ū)ᵀ = −(∂δu/∂ū)ᵀ, column j = −(VJP of δu in ū for e_j).
                    let mut m = DMatrix::<f64>::zeros(nu, nu);
                    for j in 0..nu {
                        let mut e = vec![Vector::<NU>::zeros(); t + 1];
                        e[j / NU][j % NU] = 1.0;
                        let Some(v) = problem_vjp(batch, b, s, qb, pb, &e, false, true, gq, gp) else { return zero(gq, gp) };
                        for (i, r) in v.u_nominal.iter().enumerate() {
                            for k in 0..NU {
                                m[(i * NU + k, j)] = -r[k];
                            }
                        }
                    }
                    let gbar = DVector::from_iterator(nu, dl_du.iter().flat_map(|v| v.iter().cloned().collect::<Vec<_>>()));
                    // m = −(∂δu/∂ū)ᵀ = (I − ∂G/∂ū)ᵀ, so m w = ḡ.
                    let Some(w) = m.lu().solve(&gbar) else { return zero(gq, gp) };
                    for i in 0..=t {
                        dl_du[i] = Vector::<NU>::from_fn(|k, _| w[i * NU + k]);
                    }
                }
                let Some(v) = problem_vjp(batch, b, s, qb, pb, &dl_du, want_x0, false, gq, gp) else { return zero(gq, gp) };
                v.x0
            };
            if want_x0 || unrolled {
                batch.model.plant().gradient_to_flat(&s.nominal_states[0], &x0_chart, gx);
            }
        });
    out
}

/// rowᵀ g for a sensitivity row and an incoming gradient on u*_0 (left to right, as the
/// quadrotor's four products were summed).
fn dot_row<const NU: usize>(row: &[f64; NU], g: &Vector<NU>) -> f64 {
    let mut acc = row[0] * g[0];
    for k in 1..NU {
        acc += row[k] * g[k];
    }
    acc
}

/// Zeros the ∂/∂Q, ∂/∂P rows of a problem without a usable solution.
fn zero(gq: &mut [f64], gp: &mut [f64]) {
    gq.fill(0.0);
    gp.fill(0.0);
}

#[cfg(test)]
pub(crate) fn test_batch(n: usize, iterations: usize, with_obstacle: bool) -> MpcBatch {
    use crate::mpc::quadrotor::problem::{Reference, SoftConstraints, SphereConstraint as Sphere};
    use crate::quadrotor::{Quadrotor, QuadrotorParams, yaw_quat};
    use nalgebra::Vector3;
    let model = Quadrotor::new(QuadrotorParams::default()).unwrap();
    let soft = SoftConstraints {
        weight: 20.0,
        obstacle_weight: 50.0,
        sharpness: 1.0,
        obstacle_sharpness: 20.0,
        u_min: model.params.input_min(),
        u_max: model.params.input_max(),
        spheres: if with_obstacle {
            vec![Sphere { centre: Vector3::new(0.05, 0.1, 0.5), radius_m: 0.2 }]
        } else {
            Vec::new()
        },
        margin_m: 0.1,
        terminal: None,
    };
    // Even problems carry the default DARE terminal cost, odd ones the diagonal one alone.
    let dare = crate::mpc::config::MpcConfig::default().terminal_metric(&model.params).unwrap();
    MpcBatch {
        opts: SqpOptions { iterations, ..SqpOptions::default() },
        horizon: 10,
        references: (0..n).map(|b| Reference { p: Vector3::new(0.0, 0.0, 0.5), q_d: yaw_quat(0.1 * b as f64) }).collect(),
        soft: (0..n).map(|b| SoftConstraints { terminal: if b % 2 == 0 { dare.clone() } else { None }, ..soft.clone() }).collect(),
        warm_starts: None,
        model,
    }
}

/// Deterministic test inputs: Q `[n, T+1, 16]` around the default weights, P small, x0
/// near the targets (moving toward the obstacle when there is one).
#[cfg(test)]
pub(crate) fn test_inputs(batch: &MpcBatch, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    use crate::mpc::quadrotor::problem::NW;
    use crate::quadrotor::State;
    use nalgebra::Vector3;
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (q0, _) = crate::mpc::config::MpcConfig::default().fixed_weights(&crate::quadrotor::QuadrotorParams::default().hover_input());
    let n = batch.len();
    let t = batch.horizon;
    let mut q = Vec::new();
    let mut p = Vec::new();
    for _ in 0..n {
        for qi in q0.iter().take(t + 1) {
            for k in 0..NW {
                q.push(qi[k] * (0.5 + rng.random::<f64>()));
                p.push(0.5 * (2.0 * rng.random::<f64>() - 1.0));
            }
        }
    }
    let mut x0 = Vec::new();
    for b in 0..n {
        let s = State {
            p: Vector3::new(0.1 + 0.05 * b as f64, -0.25, 0.45),
            v: Vector3::new(-0.2, 1.2, 0.1),
            q: crate::quadrotor::quat_exp(&Vector3::new(0.1, -0.05, 0.2)),
            w: Vector3::new(0.3, -0.2, 0.1),
        };
        x0.extend(s.to_array());
    }
    (q, p, x0)
}

#[cfg(test)]
mod tests;
