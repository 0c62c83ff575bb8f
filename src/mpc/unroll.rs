//! The exact derivative of SQP iterations that did not converge: each iteration's LQ step
//! differentiated by its own IFT adjoint, chained backward through the iterates.
//!
//! Iteration j linearises at the nominal (x̄ʲ, ūʲ) = (rollout of ūʲ from x̃, ūʲ), solves
//! its LQ subproblem with data Dʲ_i = (A_i, B_i, H_i, g_i) (Riccati gains K_i, feedforward
//! k_i = δu*_i − K_i δx*_i) and, when another iteration follows, moves to the rollout from
//! x̃ of the closed-loop update ([`super::solver`])
//! ```text
//! u_i = ū_i + α k_i + K_i w_i,   w_i = x_i ⊟ x̄_i,   x_{i+1} = Φ(x_i, u_i),   x_0 = x̃.
//! ```
//! The step size α is the line search's accepted one, held fixed: the derivative is that
//! of the step that was taken (the accept/reject decision is piecewise constant in the
//! inputs). A stalled line search keeps the iterate, and its step is the identity.
//!
//! **One step's VJP.** α k_i + K_i w_i is the first input of the LQ tail problem from
//! stage i with initial state w_i and linear terms α g (stages i..T, same H, A, B), so for
//! a cotangent ζ_i on u_i its derivative in the data is the IFT of that tail problem
//! ([`super::lq`], same signs): the adjoint η̂ is the same tail with g := −ζ_i at u_i alone,
//! i.e. û_i = Q_uu,i⁻¹ ζ_i, x̂_i = 0, then the closed loop û = K x̂, and
//! ```text
//! ∂/∂H_m = −sym(ẑ_m z_mᵀ)   ∂/∂g_m = −α ẑ_m   ∂/∂A_m = −(λ̂_{m+1} x_mᵀ + λ_{m+1} x̂_mᵀ)
//! ∂/∂B_m = −(λ̂_{m+1} u_mᵀ + λ_{m+1} û_mᵀ)   ∂/∂w_i = −λ̂_i = K_iᵀ ζ_i          (m ≥ i)
//! ```
//! reusing the step's stored factorisation (K_i and the Cholesky factor of Q_uu; the LQ
//! data are rebuilt from the stored nominal). The T + 1 tails cost O(T²) small products
//! per step, most of a step's backward. The closed loop is reversed stage by
//! stage (ζ_i = ζ̄_i + B⁺_iᵀ ξ_{i+1}, ξ_i = A⁺_iᵀ ξ_{i+1} + (∂w_i/∂x_i)ᵀ K_iᵀ ζ_i with A⁺, B⁺
//! the Jacobians at the new iterate, which are the next iteration's), the data cotangents
//! are pulled back to (Q, P) directly and to the nominal (x̄_i, ū_i) through the analytic
//! second-order terms (`pullback`, the transpose of [`super::tangent`]: the
//! derivatives of A, B and of the Gauss-Newton H, g and softplus terms in the
//! linearisation point), and the nominal's cotangent runs back along its rollout
//! (μ_i = c_i + A_iᵀ μ_{i+1}, ū_i: + B_iᵀ μ_{i+1}, x̃: + μ_0).
//!
//! **The chain.** The last iteration's VJP ([`super::batch`]) gives the cotangent of its
//! nominal inputs ū^{K−1} (plus ḡ on ū_0, since u*_0 = ū_0 + δu*_0); each earlier step maps
//! the cotangent of ū^{j+1} to that of ūʲ, adding its ∂/∂Q, ∂/∂P and ∂/∂x̃. The initial
//! guess (hover, or a supplied warm start) is a constant.

use super::lq::{LqProblem, RiccatiFactor, StageDynamics};
use super::plant::{Cotangent, MpcProblem, Plant, StateOf, Vector};
use super::solver::{Instance, Step};

/// The work vectors of [`tail_vjp`], stages 0..=T.
struct TailData<const NX: usize, const NU: usize> {
    /// Whether H_ux is nonzero (it is zero in these problems; kept for a general LQ).
    h_ux: Vec<bool>,
    x: Vec<Vector<NX>>,
    u: Vec<Vector<NU>>,
    xh: Vec<Vector<NX>>,
    uh: Vec<Vector<NU>>,
    lam: Vec<Vector<NX>>,
    lamh: Vec<Vector<NX>>,
}

impl<const NX: usize, const NU: usize> TailData<NX, NU> {
    fn new(lq: &LqProblem<NX, NU>) -> Self {
        let t = lq.dynamics.len();
        Self {
            h_ux: lq.costs.iter().map(|c| c.h_ux.iter().any(|v| *v != 0.0)).collect(),
            x: vec![Vector::<NX>::zeros(); t + 1],
            u: vec![Vector::<NU>::zeros(); t + 1],
            xh: vec![Vector::<NX>::zeros(); t + 1],
            uh: vec![Vector::<NU>::zeros(); t + 1],
            lam: vec![Vector::<NX>::zeros(); t + 2],
            lamh: vec![Vector::<NX>::zeros(); t + 2],
        }
    }
}

/// Adds to `cot` the data cotangent of ζᵀ(α k_i + K_i w) (w held fixed): the IFT of the LQ
/// tail problem from stage i with initial state w and linear terms α g (module doc).
#[allow(clippy::too_many_arguments)]
fn tail_vjp<C: Cotangent<NX, NU>, const NX: usize, const NU: usize>(
    lq: &LqProblem<NX, NU>,
    f: &RiccatiFactor<NX, NU>,
    kff: &[Vector<NU>],
    alpha: f64,
    i: usize,
    w: &Vector<NX>,
    zeta: &Vector<NU>,
    cot: &mut [C],
    d: &mut TailData<NX, NU>,
) {
    let t = lq.dynamics.len();
    let TailData { h_ux, x, u, xh, uh, lam, lamh } = d;
    x[i] = *w;
    xh[i] = Vector::<NX>::zeros();
    for m in i..=t {
        let k = f.gain(m);
        u[m] = k * x[m] + kff[m] * alpha;
        uh[m] = if m == i { f.solve_uu(i, zeta) } else { k * xh[m] };
        if m < t {
            let d = &lq.dynamics[m];
            x[m + 1] = d.a * x[m] + d.b * u[m];
            xh[m + 1] = d.a * xh[m] + d.b * uh[m];
        }
    }
    // Costates λ_m, λ̂_m for m = i+1..T (stationarity in x_m, as in `lq::costates`).
    lam[t + 1] = Vector::<NX>::zeros();
    lamh[t + 1] = Vector::<NX>::zeros();
    for m in (i + 1..=t).rev() {
        let h_xx = &lq.costs[m].h_xx;
        let mut l = h_xx * x[m] + lq.costs[m].g_x * alpha;
        let mut lh = h_xx * xh[m];
        if h_ux[m] {
            l += lq.costs[m].h_ux.tr_mul(&u[m]);
            lh += lq.costs[m].h_ux.tr_mul(&uh[m]);
        }
        if m < t {
            let a = &lq.dynamics[m].a;
            l += a.tr_mul(&lam[m + 1]);
            lh += a.tr_mul(&lamh[m + 1]);
        }
        lam[m] = l;
        lamh[m] = lh;
    }
    for m in i..=t {
        let cm = &mut cot[m];
        if m > i {
            cm.sub_sym_outer_x(&xh[m], &x[m]);
            cm.sub_g_x(&(xh[m] * alpha));
        }
        cm.sub_sym_outer_u(&uh[m], &u[m]);
        cm.sub_g_u(&(uh[m] * alpha));
        if m < t {
            cm.sub_outer_a(&lamh[m + 1], &x[m]);
            cm.sub_outer_a(&lam[m + 1], &xh[m]);
            cm.sub_outer_b(&lamh[m + 1], &u[m]);
            cm.sub_outer_b(&lam[m + 1], &uh[m]);
        }
    }
}

/// One step's VJP: for the cotangent `zeta_in` of the next iterate's inputs ū^{j+1}
/// (`next_states`, `next_dynamics`: its nominal and Jacobians), returns the cotangent of
/// this step's nominal inputs ūʲ and adds ∂ℓ/∂Q, ∂ℓ/∂P (flat `[T+1, NX+NU]`) to `gq`,
/// `gp` and the chart ∂ℓ/∂x̃ to `x0`. `lq` is the step's LQ subproblem (rebuilt from its
/// nominal); `inst` gives the weights, the reference and the constants.
#[allow(clippy::too_many_arguments)]
pub(crate) fn step_vjp<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(
    model: &M,
    inst: &Instance<M, NX, NU>,
    step: &Step<M, NX, NU>,
    lq: &LqProblem<NX, NU>,
    next_states: &[StateOf<M, NX, NU>],
    next_dynamics: &[StageDynamics<NX, NU>],
    zeta_in: &[Vector<NU>],
    gq: &mut [f64],
    gp: &mut [f64],
    x0: &mut Vector<NX>,
) -> Vec<Vector<NU>> {
    let Some(alpha) = step.alpha else { return zeta_in.to_vec() };
    let t = lq.dynamics.len();
    let nw = NX + NU;
    let plant = model.plant();
    let f = &step.factor;
    let sol = &step.solution;
    let kff: Vec<Vector<NU>> = (0..=t).map(|m| sol.u[m] - f.gain(m) * sol.x[m]).collect();
    let mut cot = vec![M::Cotangent::default(); t + 1];
    let mut u_cot = vec![Vector::<NU>::zeros(); t + 1];
    let mut xbar_cot = vec![Vector::<NX>::zeros(); t + 1];
    let mut tails = TailData::new(lq);
    // Reverse of the closed-loop rollout; ξ is the cotangent of its state x_{i+1}.
    let mut xi = Vector::<NX>::zeros();
    for i in (0..=t).rev() {
        let mut zeta = zeta_in[i];
        let mut xi_prev = Vector::<NX>::zeros();
        if i < t {
            zeta += next_dynamics[i].b.tr_mul(&xi);
            xi_prev = next_dynamics[i].a.tr_mul(&xi);
        }
        u_cot[i] += zeta;
        if zeta.iter().any(|v| *v != 0.0) {
            let w = plant.boxminus(&next_states[i], &step.states[i]);
            tail_vjp(lq, f, &kff, alpha, i, &w, &zeta, &mut cot, &mut tails);
            let wbar = f.gain(i).tr_mul(&zeta);
            let (gy, gx) = plant.boxminus_vjp(&next_states[i], &step.states[i], &wbar);
            xi_prev += gy;
            xbar_cot[i] += gx;
        }
        xi = xi_prev;
    }
    // x_0 of the closed loop is x̃.
    *x0 += xi;
    for m in 0..=t {
        let (x, u) = (&step.states[m], &step.inputs[m]);
        model.pullback_weights(x, u, &inst.reference, &cot[m], &mut gq[m * nw..(m + 1) * nw], &mut gp[m * nw..(m + 1) * nw]);
        let (q, p) = inst.weights(m);
        let (cx, cu) = model.pullback(x, u, q, p, &inst.reference, inst.soft, &lq.costs[m].h_uu, &cot[m], m == t, true);
        xbar_cot[m] += cx;
        u_cot[m] += cu;
    }
    // The nominal is the rollout of ūʲ from x̃.
    let mut mu = Vector::<NX>::zeros();
    for m in (0..=t).rev() {
        if m < t {
            let d = &lq.dynamics[m];
            u_cot[m] += d.b.tr_mul(&mu);
            mu = xbar_cot[m] + d.a.tr_mul(&mu);
        } else {
            mu = xbar_cot[m];
        }
    }
    *x0 += mu;
    u_cot
}

#[cfg(test)]
mod tests;
