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
//! reusing the step's stored factorisation (K_i and the Cholesky factor of Q_uu). The
//! T + 1 tails cost O(T²) small products per step. The closed loop is reversed stage by
//! stage (ζ_i = ζ̄_i + B⁺_iᵀ ξ_{i+1}, ξ_i = A⁺_iᵀ ξ_{i+1} + (∂w_i/∂x_i)ᵀ K_iᵀ ζ_i with A⁺, B⁺
//! the Jacobians at the new iterate, which are the next iteration's), the data cotangents
//! are pulled back to (Q, P) directly and to the nominal (x̄_i, ū_i) through the analytic
//! second-order terms of [`super::tangent`] (the derivatives of A, B and of the
//! Gauss-Newton H, g, softplus terms included, in the linearisation point), and the
//! nominal's cotangent runs back along its rollout (μ_i = c_i + A_iᵀ μ_{i+1},
//! ū_i: + B_iᵀ μ_{i+1}, x̃: + μ_0).
//!
//! **The chain.** The last iteration's VJP ([`super::batch`]) gives the cotangent of its
//! nominal inputs ū^{K−1} (plus ḡ on ū_0, since u*_0 = ū_0 + δu*_0); each earlier step maps
//! the cotangent of ū^{j+1} to that of ūʲ, adding its ∂/∂Q, ∂/∂P and ∂/∂x̃. The initial
//! guess (hover, or a supplied warm start) is a constant.

use nalgebra::Matrix3;

use super::lq::{LqProblem, MatUU, MatXU, MatXX, RiccatiFactor, StageDynamics, VecU, VecX};
use super::problem::{NW, Reference, SoftConstraints, VecW, attitude_error_jacobian, decision};
use super::solver::SqpStep;
use super::tangent::{d_data_du, d_jacobians, d_quadratise};
use crate::quadrotor::{Quadrotor, State, Tangent, boxminus, quat_log, right_jacobian};

/// Cotangent ∂ℓ/∂D_i of one stage's LQ data (H_ux is identically zero in this problem and
/// not tracked).
#[derive(Clone, Copy, Debug)]
pub(crate) struct StageCotangent {
    pub h_xx: MatXX,
    pub h_uu: MatUU,
    pub g_x: VecX,
    pub g_u: VecU,
    /// ∂ℓ/∂A_i (zero at the last stage, which has no dynamics).
    pub a: MatXX,
    /// ∂ℓ/∂B_i.
    pub b: MatXU,
}

impl StageCotangent {
    fn zeros() -> Self {
        Self { h_xx: MatXX::zeros(), h_uu: MatUU::zeros(), g_x: VecX::zeros(), g_u: VecU::zeros(), a: MatXX::zeros(), b: MatXU::zeros() }
    }
}

/// What a stage's data depend on besides the nominal: the problem's constants.
#[derive(Clone, Copy, Debug)]
pub(crate) struct StageContext<'a> {
    pub model: &'a Quadrotor,
    pub reference: &'a Reference,
    pub soft: &'a SoftConstraints,
}

/// Pulls a data cotangent back to the nominal point (x̄_i, ū_i) of stage i: (∂ℓ/∂δx̄_i in the
/// chart, ∂ℓ/∂ū_i; the latter zero unless `want_u`). `h_uu` is the stage's H_uu, `last` says
/// that the stage has no dynamics.
///
/// Directions whose derivative is known to vanish are skipped: A and B do not depend on p
/// and v; H_xx depends on θ (Θ) and, with spheres, on p; g_x moves as 2 q_k along every
/// non-attitude direction (plus the sphere terms along p).
#[allow(clippy::too_many_arguments)]
pub(crate) fn point_vjp(
    ctx: &StageContext,
    x: &State,
    u: &crate::quadrotor::Input,
    q: &VecW,
    p: &VecW,
    h_uu: &MatUU,
    cot: &StageCotangent,
    last: bool,
    want_u: bool,
) -> (VecX, VecU) {
    let params = &ctx.model.params;
    let inner = |a: &MatXX, b: &MatXX| a.component_mul(b).sum();
    let spheres = !ctx.soft.spheres.is_empty();
    let mut c = VecX::zeros();
    for k in 0..12 {
        let attitude = (6..9).contains(&k);
        let mut v = if attitude || (k < 3 && spheres) {
            let mut e = Tangent::zeros();
            e[k] = 1.0;
            let (dh, dg) = d_quadratise(x, u, q, p, ctx.reference, ctx.soft, params, &e);
            inner(&cot.h_xx, &dh) + cot.g_x.dot(&dg)
        } else {
            2.0 * q[k] * cot.g_x[k]
        };
        if !last && k >= 6 {
            let mut e = Tangent::zeros();
            e[k] = 1.0;
            let (da, db) = d_jacobians(ctx.model, x, u, &e);
            v += inner(&cot.a, &da) + cot.b.component_mul(&db).sum();
        }
        c[k] = v;
    }
    let mut cu = VecU::zeros();
    if want_u {
        for k in 0..4 {
            let (da, dhkk) = d_data_du(ctx.model, x, u, ctx.soft, k);
            let mut v = cot.h_uu[(k, k)] * dhkk + cot.g_u[k] * h_uu[(k, k)];
            if !last {
                v += inner(&cot.a, &da);
            }
            cu[k] = v;
        }
    }
    (c, cu)
}

/// Pulls a data cotangent back to Q_i and P_i (stage i's weights): with W = blockdiag(E, I₄)
/// and ω̄ the nominal decision, H = Wᵀ 2 diag(Q) W + (soft terms) and g = Wᵀ(2 Q ω̄ + P) +
/// (soft terms), so ∂ℓ/∂Q_k = 2 (W H̄ Wᵀ)_kk + 2 ω̄_k (W ḡ)_k and ∂ℓ/∂P_k = (W ḡ)_k.
fn qp_vjp(ctx: &StageContext, x: &State, u: &crate::quadrotor::Input, cot: &StageCotangent) -> (VecW, VecW) {
    let w = decision(x, u, ctx.reference, &ctx.model.params);
    let theta = attitude_error_jacobian(x, ctx.reference);
    let mut wg = VecW::zeros();
    let mut diag = VecW::zeros();
    for k in 0..12 {
        wg[k] = cot.g_x[k];
        diag[k] = cot.h_xx[(k, k)];
    }
    let gth = theta * cot.g_x.fixed_rows::<3>(6);
    let hth = theta * cot.h_xx.fixed_view::<3, 3>(6, 6) * theta.transpose();
    for k in 0..3 {
        wg[6 + k] = gth[k];
        diag[6 + k] = hth[(k, k)];
    }
    for k in 0..4 {
        wg[12 + k] = cot.g_u[k];
        diag[12 + k] = cot.h_uu[(k, k)];
    }
    (VecW::from_fn(|k, _| 2.0 * diag[k] + 2.0 * w[k] * wg[k]), wg)
}

/// The attitude blocks of the chart Jacobians of w = y ⊟ x at φ = Log(q_x⁻¹ q_y):
/// ∂w_θ/∂δy_θ = J_r(φ)⁻¹ and ∂w_θ/∂δx_θ = −J_l(φ)⁻¹ = −J_r(φ)⁻ᵀ (the position, velocity and
/// rate blocks are I and −I).
pub(crate) fn boxminus_attitude_jacobians(y: &State, x: &State) -> (Matrix3<f64>, Matrix3<f64>) {
    let phi = quat_log(&(x.q.inverse() * y.q));
    let inv = right_jacobian(&phi).try_inverse().expect("J_r(φ) is invertible for |φ| ≤ π");
    (inv, -inv.transpose())
}

/// Work vectors of [`tail_vjp`], stages 0..=T.
struct TailBuffers {
    x: Vec<VecX>,
    u: Vec<VecU>,
    xh: Vec<VecX>,
    uh: Vec<VecU>,
    lam: Vec<VecX>,
    lamh: Vec<VecX>,
}

impl TailBuffers {
    fn new(t: usize) -> Self {
        Self {
            x: vec![VecX::zeros(); t + 1],
            u: vec![VecU::zeros(); t + 1],
            xh: vec![VecX::zeros(); t + 1],
            uh: vec![VecU::zeros(); t + 1],
            lam: vec![VecX::zeros(); t + 2],
            lamh: vec![VecX::zeros(); t + 2],
        }
    }
}

/// Adds to `cot` the data cotangent of ζᵀ(α k_i + K_i w) (w held fixed): the IFT of the LQ
/// tail problem from stage i with initial state w and linear terms α g (module doc).
#[allow(clippy::too_many_arguments)]
fn tail_vjp(
    lq: &LqProblem,
    f: &RiccatiFactor,
    kff: &[VecU],
    alpha: f64,
    i: usize,
    w: &VecX,
    zeta: &VecU,
    cot: &mut [StageCotangent],
    buf: &mut TailBuffers,
) {
    let t = lq.dynamics.len();
    let TailBuffers { x, u, xh, uh, lam, lamh } = buf;
    x[i] = *w;
    xh[i] = VecX::zeros();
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
    lam[t + 1] = VecX::zeros();
    lamh[t + 1] = VecX::zeros();
    for m in (i + 1..=t).rev() {
        let c = &lq.costs[m];
        let mut l = c.h_xx * x[m] + c.h_ux.tr_mul(&u[m]) + c.g_x * alpha;
        let mut lh = c.h_xx * xh[m] + c.h_ux.tr_mul(&uh[m]);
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
            let xx = xh[m] * x[m].transpose();
            cm.h_xx -= (xx + xx.transpose()) * 0.5;
            cm.g_x -= xh[m] * alpha;
        }
        let uu = uh[m] * u[m].transpose();
        cm.h_uu -= (uu + uu.transpose()) * 0.5;
        cm.g_u -= uh[m] * alpha;
        if m < t {
            cm.a -= lamh[m + 1] * x[m].transpose() + lam[m + 1] * xh[m].transpose();
            cm.b -= lamh[m + 1] * u[m].transpose() + lam[m + 1] * uh[m].transpose();
        }
    }
}

/// One step's VJP: for the cotangent `zeta_in` of the next iterate's inputs ū^{j+1}
/// (`next_states`, `next_dynamics`: its nominal and Jacobians), returns the cotangent of
/// this step's nominal inputs ūʲ and adds ∂ℓ/∂Q, ∂ℓ/∂P (flat `[T+1, 16]`) to `gq`, `gp`
/// and the chart ∂ℓ/∂x̃ to `x0`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn step_vjp(
    ctx: &StageContext,
    q: &[VecW],
    p: &[VecW],
    step: &SqpStep,
    next_states: &[State],
    next_dynamics: &[StageDynamics],
    zeta_in: &[VecU],
    gq: &mut [f64],
    gp: &mut [f64],
    x0: &mut VecX,
) -> Vec<VecU> {
    let Some(alpha) = step.alpha else { return zeta_in.to_vec() };
    let lq = &step.lq;
    let t = lq.dynamics.len();
    let f = &step.factor;
    let sol = &step.solution;
    let kff: Vec<VecU> = (0..=t).map(|m| sol.u[m] - f.gain(m) * sol.x[m]).collect();
    let mut cot = vec![StageCotangent::zeros(); t + 1];
    let mut u_cot = vec![VecU::zeros(); t + 1];
    let mut xbar_cot = vec![VecX::zeros(); t + 1];
    let mut buf = TailBuffers::new(t);
    // Reverse of the closed-loop rollout; ξ is the cotangent of its state x_{i+1}.
    let mut xi = VecX::zeros();
    for i in (0..=t).rev() {
        let mut zeta = zeta_in[i];
        let mut xi_prev = VecX::zeros();
        if i < t {
            zeta += next_dynamics[i].b.tr_mul(&xi);
            xi_prev = next_dynamics[i].a.tr_mul(&xi);
        }
        u_cot[i] += zeta;
        if zeta.iter().any(|v| *v != 0.0) {
            let w = boxminus(&next_states[i], &step.states[i]);
            tail_vjp(lq, f, &kff, alpha, i, &w, &zeta, &mut cot, &mut buf);
            let wbar = f.gain(i).tr_mul(&zeta);
            let (jy, jx) = boxminus_attitude_jacobians(&next_states[i], &step.states[i]);
            let wth = wbar.fixed_rows::<3>(6).into_owned();
            let mut gy = wbar;
            gy.fixed_rows_mut::<3>(6).copy_from(&(jy.transpose() * wth));
            let mut gx = -wbar;
            gx.fixed_rows_mut::<3>(6).copy_from(&(jx.transpose() * wth));
            xi_prev += gy;
            xbar_cot[i] += gx;
        }
        xi = xi_prev;
    }
    // x_0 of the closed loop is x̃.
    *x0 += xi;
    for m in 0..=t {
        let (x, u) = (&step.states[m], &step.inputs[m]);
        let (qb, pb) = qp_vjp(ctx, x, u, &cot[m]);
        for k in 0..NW {
            gq[m * NW + k] += qb[k];
            gp[m * NW + k] += pb[k];
        }
        let (cx, cu) = point_vjp(ctx, x, u, &q[m], &p[m], &lq.costs[m].h_uu, &cot[m], m == t, true);
        xbar_cot[m] += cx;
        u_cot[m] += cu;
    }
    // The nominal is the rollout of ūʲ from x̃.
    let mut mu = VecX::zeros();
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
