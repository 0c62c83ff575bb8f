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
//! - a converged solve: the fixed-point IFT of the SQP map (see [`super::backward_batch`]);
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

use rayon::prelude::*;

use super::lq::{
    LANES, LaneSolveBuffers, LqError, LqProblem, LqSolution, RiccatiFactor, RiccatiStage, StageResponse, factorize, factorize_lanes_reusing,
    factorize_solve_lanes, first_input_response_into, solve_states,
};
use super::plant::{MpcProblem, Plant, ReferenceOf, StateOf, Vector};
use super::solver::{FirstInputSensitivity, GradientPath, Instance, LqBuffers, LqSolver, Solution, SqpOptions, Started, build_lq, finish, start};

/// Host data of one batch that is not a tensor.
#[derive(Clone, Debug)]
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
    /// as the initial guess (the warm start of docs/design.md, "SQP"). Absent: the rollout of the plant's nominal input from x̃,
    /// which PPO needs so that the update recomputes the rollout's action exactly. The
    /// gradients hold the supplied sequence fixed (it does not depend on Q, P or x̃).
    pub warm_starts: Option<Vec<Vec<Vector<NU>>>>,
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
pub(super) fn rows<const NX: usize, const NU: usize>(flat: &[f64], b: usize, t: usize) -> &[f64] {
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
/// [`super::backward_batch`] reads instead of the factorisation and the dynamics, and keeps only
/// its trajectories, statistics and sensitivity: a *lean* solution, without `lq.dynamics`,
/// `factor` and `lq_solution`. [`with_linearisation`] rebuilds those, bit for bit, for
/// the callers that read them (the x̃ backward, the stability bounds). Every other solve
/// (fallbacks, more iterations, PCG) is kept whole.
///
/// The reason is memory traffic: a training batch of whole solutions is larger than the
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
                decision: DecisionScratch::new(nw),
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
                                // (`with_linearisation`), so that the batch keeps per problem
                                // only what its backward reads. The buffers of the dynamics and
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
    /// One stage's decision-space buffers.
    decision: DecisionScratch<NU>,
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
        scratch: &mut DecisionScratch<NU>,
    ) -> Option<Self> {
        first_input_response_into(Self::one_iteration(s)?, &s.lq, response);
        Self::from_response(batch, reference, s, response, scratch)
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
        scratch: &mut DecisionScratch<NU>,
    ) -> Option<Self> {
        Self::one_iteration(s)?;
        let sol = s.lq_solution.as_ref()?;
        let nw = NX + NU;
        let mut entries = Vec::with_capacity(response.len() * nw);
        for (i, z) in response.iter().enumerate() {
            let (xn, un) = (&s.nominal_states[i], &s.nominal_inputs[i]);
            let chart = batch.model.decision_chart(xn, reference);
            decision_at(&batch.model, &chart, xn, un, reference, &sol.x[i], &sol.u[i], scratch);
            batch.model.response_to_decision(&chart, z, &mut scratch.rows);
            entries.extend(scratch.rows.iter().zip(&scratch.w_star).map(|(row, w)| (row.map(|v| -v), *w)));
        }
        Some(Self { entries })
    }
}

/// One stage's buffers in decision coordinates (NX + NU entries each), reused from problem
/// to problem.
pub(super) struct DecisionScratch<const NU: usize> {
    /// The rows of W Ẑ.
    pub rows: Vec<[f64; NU]>,
    /// w* = ω̄ + W z*.
    pub w_star: Vec<f64>,
    /// W z*.
    pub w_step: Vec<f64>,
}

impl<const NU: usize> DecisionScratch<NU> {
    pub fn new(nw: usize) -> Self {
        Self { rows: vec![[0.0; NU]; nw], w_star: vec![0.0; nw], w_step: vec![0.0; nw] }
    }
}

/// w* = ω̄ + W (δx, δu) into `scratch.w_star`, with W's data `chart` at x.
#[allow(clippy::too_many_arguments)]
pub(super) fn decision_at<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    model: &M,
    chart: &M::Chart,
    x: &StateOf<M, NX, NU>,
    u: &Vector<NU>,
    r: &ReferenceOf<M, NX, NU>,
    dx: &Vector<NX>,
    du: &Vector<NU>,
    scratch: &mut DecisionScratch<NU>,
) {
    model.decision(x, u, r, &mut scratch.w_star);
    model.chart_to_decision(chart, dx, du, &mut scratch.w_step);
    for (w, d) in scratch.w_star.iter_mut().zip(&scratch.w_step) {
        *w += d;
    }
}

/// The first inputs u*_0 of solved problems, `[B, NU]`.
pub fn first_inputs<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(solutions: &[Solution<M, NX, NU>]) -> Vec<f64> {
    solutions.iter().flat_map(|s| s.u0.iter().copied()).collect()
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
