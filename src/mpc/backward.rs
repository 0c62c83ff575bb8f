//! The IFT backward of a batch of solves (the math is in [`super::batch`]'s module doc):
//! the VJP through the last LQ subproblem, the unrolled chain of earlier iterations
//! ([`super::unroll`]) and the fixed-point IFT of a converged solve, per problem in
//! parallel.

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::batch::{Batch, DecisionScratch, decision_at, rows, with_linearisation};
use super::lq::{LqProblem, LqSolution, adjoint_problem, costates, solve_adjoint_inputs};
use super::pcg::solve_pcg;
use super::plant::{Cotangent, MpcProblem, Plant, Vector};
use super::solver::{GradientPath, Instance, LqSolver, Solution, build_costs, build_lq};
use super::unroll::step_vjp;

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
    let (mut w_hat, mut scratch) = (vec![0.0; nw], DecisionScratch::<NU>::new(nw));
    for i in 0..=t {
        let (xn, un) = (&s.nominal_states[i], &s.nominal_inputs[i]);
        let chart = model.decision_chart(xn, reference);
        model.chart_to_decision(&chart, &adj.x[i], &adj.u[i], &mut w_hat);
        decision_at(model, &chart, xn, un, reference, &sol.x[i], &sol.u[i], &mut scratch);
        let w_star = &scratch.w_star;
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
/// drops the chain between iterates (the last LQ step with its nominal held fixed), for
/// the tests' mutation check only.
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
    // u*_0 = ū_0 + α δu*_0: the last LQ step enters scaled by its line search's α.
    dl_du[0] = *g0 * s.last_alpha;
    let v = problem_vjp(batch, b, s, qb, pb, &dl_du, true, chain, gq, gp)?;
    let mut x0 = v.x0;
    if !chain {
        return Some(x0);
    }
    // u*_0 = ū_0 + α δu*_0: the identity part of the last iteration's output.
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

/// IFT backward of [`super::solve_batch`] for the incoming gradient `grad_u0` `[B, NU]`, given the
/// forward's `q`, `p` `[B, T+1, NX+NU]`. `want_x0` adds ∂ℓ/∂x̃ (otherwise zeros; with two or
/// more unrolled iterations it comes at no extra cost and is always filled). Each problem
/// takes the path its solve recorded ([`GradientPath`]):
///
/// - [`super::GradientPath::Unrolled`]: one iteration, the VJP through the LQ subproblem at the
///   initial guess; K ≥ 2 iterations, the derivative of the K iterations themselves
///   (the `unroll` module, line-search step sizes held fixed).
/// - [`super::GradientPath::FixedPoint`] (converged): the IFT of the fixed point u* = G(u*; θ) of
///   the SQP map G(ū) = ū + δu*(ū): the cotangent w solves (I − ∂G/∂ū)ᵀ w = ḡ (a dense
///   (T+1)·NU system built from (T+1)·NU VJPs), then ∂ℓ/∂θ = (∂G/∂θ)ᵀ w. This treats the last
///   nominal as the fixed point; the solver only records this path when the relative KKT
///   residual is below [`super::SqpOptions::fixed_point_tol`].
/// - [`super::GradientPath::Zero`] (fallback to hover): zero gradients (the output does not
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
