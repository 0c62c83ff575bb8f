//! The quadrotor's MPC problem (docs/design.md, "The differentiable MPC") and its
//! Gauss-Newton quadratisation.
//!
//! Stages i = 0..T, decision ω_i = [e_i; u_i − u_h] ∈ R¹⁶ with the error of x_i to the
//! reference x^d = (p_d, 0, q_d, 0)
//! ```text
//! e(x) = [p − p_d, v, θ(q; q_d), ω],   θ(q; q_d) = 2 sgn(w_e) v_e,  q_e = q_d⁻¹ ⊗ q
//! ```
//! and the cost
//! ```text
//! J = Σ_i ω_iᵀ diag(Q_i) ω_i + P_iᵀ ω_i + γ Σ_c So_β(h_c(ω_i)),   So_β(h) = log(1 + e^{βh})/β
//! ```
//! subject to x_{i+1} = Φ(x_i, u_i), x_0 = x̃. Soft constraints h ≤ 0: the input box
//! (u − u_max ≤ 0, u_min − u ≤ 0) and, per obstacle sphere (c, r), r + margin − ‖p − c‖ ≤ 0.
//!
//! Quadratisation at an iterate (x̄_i, ū_i), in the tangent chart x = x̄ ⊞ δx, u = ū + δu,
//! with W = blockdiag(E, I₄) the Jacobian of ω in (δx, δu) and
//! E = blockdiag(I, I, Θ, I), Θ = ∂θ(q̄ ⊗ Exp(δθ); q_d)/∂δθ = sgn(w_e)(w_e I + [v_e]×):
//! ```text
//! g = Wᵀ(2 Q ω̄ + P) + γ Σ_c σ(βh_c) ∇h_c                       (exact gradient)
//! H = Wᵀ 2Q W + γ Σ_c β σ(βh_c)(1 − σ(βh_c)) ∇h_c ∇h_cᵀ        (Gauss-Newton)
//! ```
//! Gauss-Newton keeps the PSD part of the curvature: the second derivative of θ and the
//! (negative semidefinite) curvature of −‖p − c‖ are dropped.
//!
//! The terminal stage may add the cost-to-go of the infinite-horizon LQR at hover
//! (`[mpc] terminal_cost = "dare"`, the default): e_Tᵀ M e_T with M the DARE
//! solution of the hover linearisation (A_h, B_h) and the running weights at raw = 0
//! ([`terminal_metric`]), so that the horizon's end stands in for the rest of the flight.
//! M is computed once in the yaw-0 frame; for a reference of yaw ψ the term is
//! (T e)ᵀ M (T e) with T = blockdiag(R_ψᵀ, R_ψᵀ, I, I), the error in the reference's own
//! frame (the dynamics are equivariant under yaw, so this is the DARE at yaw ψ whenever the
//! x and y weights are equal, as in every shipped preset). Its quadratisation, in the same
//! Gauss-Newton form as the rest:
//! ```text
//! g_x += Eᵀ 2 M e,   H_xx += Eᵀ 2 M E
//! ```
//! M is a constant of the problem: it adds no gradient with respect to Q or P, and moves the
//! x̃ gradient only through e and Θ ([`super::pullback`]).

use std::sync::{Arc, Mutex};

use nalgebra::{Matrix3, SVector, Vector3};

use super::dims::{MatUU, MatUX, MatXX, NU, NX, StageCost, VecU, VecX};
use crate::quadrotor::{Input, QuadrotorParams, State, attitude_error, skew};

/// Decision dimension per stage: 12 error + 4 input components.
pub const NW: usize = 16;
/// Per-stage vector of the decision space.
pub type VecW = SVector<f64, NW>;

/// A sphere the MPC keeps out of: a soft stage constraint ‖p − c‖ ≥ r + margin on the
/// position, penalised by So_β like the input box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SphereConstraint {
    /// Centre c \[m\].
    pub centre: Vector3<f64>,
    /// Radius r \[m\].
    pub radius_m: f64,
}

/// Reference of one MPC problem.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reference {
    /// Target position p_d \[m\].
    pub p: Vector3<f64>,
    /// Reference attitude q_d (yaw-only).
    pub q_d: nalgebra::UnitQuaternion<f64>,
}

/// Soft-constraint data shared by every stage.
#[derive(Clone, Debug, PartialEq)]
pub struct SoftConstraints {
    /// Weight γ of the input box's softplus penalties.
    pub weight: f64,
    /// Weight γ_o of the obstacle spheres' softplus penalties.
    pub obstacle_weight: f64,
    /// Sharpness β of So_β for the input box.
    pub sharpness: f64,
    /// Sharpness β of So_β for the obstacle spheres.
    pub obstacle_sharpness: f64,
    /// Input box lower corner.
    pub u_min: Input,
    /// Input box upper corner.
    pub u_max: Input,
    /// Spheres to keep out of; each uses radius + margin.
    pub spheres: Vec<SphereConstraint>,
    /// Safety margin added to every sphere radius \[m\].
    pub margin_m: f64,
    /// Not a constraint: the DARE terminal cost's M in the yaw-0 frame (module doc), carried
    /// with the problem's other constants; None for the diagonal terminal cost alone.
    pub terminal: Option<Arc<MatXX>>,
}

/// The terminal metric of a reference: Tᵀ M₀ T with T = blockdiag(R_ψᵀ, R_ψᵀ, I, I)
/// (module doc), as blocks: the p and v rows and columns rotate.
pub fn rotated_terminal(m0: &MatXX, r: &Reference) -> MatXX {
    let rz = r.q_d.to_rotation_matrix().into_inner();
    let mut m = *m0;
    for a in 0..4 {
        for b in 0..4 {
            let mut blk = m0.fixed_view::<3, 3>(3 * a, 3 * b).into_owned();
            if a < 2 {
                blk = rz * blk;
            }
            if b < 2 {
                blk *= rz.transpose();
            }
            m.fixed_view_mut::<3, 3>(3 * a, 3 * b).copy_from(&blk);
        }
    }
    m
}

/// The terminal term's value e_Tᵀ M e_T (zero without a metric).
pub fn terminal_value(x: &State, r: &Reference, soft: &SoftConstraints) -> f64 {
    match &soft.terminal {
        Some(m0) => {
            let e = error(x, r);
            e.dot(&(rotated_terminal(m0, r) * e))
        }
        None => 0.0,
    }
}

/// The terminal term's pieces at x̄ with E = blockdiag(I, I, Θ, I): 2 M e, Y = 2 M E and
/// H = Eᵀ Y (its Gauss-Newton Hessian), shared by [`add_terminal`] and the x̃ pullback.
pub(crate) struct TerminalTerms {
    pub m2e: VecX,
    pub y: MatXX,
    pub h: MatXX,
}

/// [`TerminalTerms`] of the metric `m0` at x̄ for reference `r`, Θ its attitude Jacobian.
pub(crate) fn terminal_terms(m0: &MatXX, x: &State, r: &Reference, theta: &Matrix3<f64>) -> TerminalTerms {
    let m2 = rotated_terminal(m0, r) * 2.0;
    let m2e = m2 * error(x, r);
    // Y: the θ columns times Θ; H: then the θ rows times Θᵀ.
    let mut y = m2;
    let cols = y.fixed_columns::<3>(6) * theta;
    y.fixed_columns_mut::<3>(6).copy_from(&cols);
    let mut h = y;
    let rows = theta.transpose() * h.fixed_rows::<3>(6);
    h.fixed_rows_mut::<3>(6).copy_from(&rows);
    TerminalTerms { m2e, y, h }
}

/// Adds the terminal term's Gauss-Newton quadratisation at x̄ to `sc` (module doc).
pub fn add_terminal(sc: &mut StageCost, x: &State, r: &Reference, soft: &SoftConstraints) {
    let Some(m0) = &soft.terminal else { return };
    let theta = attitude_error_jacobian(x, r);
    let t = terminal_terms(m0, x, r, &theta);
    let mut g = t.m2e;
    g.fixed_rows_mut::<3>(6).copy_from(&(theta.transpose() * t.m2e.fixed_rows::<3>(6)));
    sc.g_x += g;
    sc.h_xx += t.h;
}

/// M₀ of the DARE terminal cost (module doc): `scale` times the stabilising solution of the
/// DARE at hover (yaw 0) with state weights diag(`q[..12]`) and input weights
/// diag(`q[12..]`). Computed once per (vehicle, weights, scale) in the process and shared.
pub fn terminal_metric(params: &QuadrotorParams, q: &[f64; NW], scale: f64) -> Result<Arc<MatXX>, String> {
    type Cached = (QuadrotorParams, [f64; NW], f64, Arc<MatXX>);
    static CACHE: Mutex<Vec<Cached>> = Mutex::new(Vec::new());
    let mut cache = CACHE.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, _, _, m)) = cache.iter().find(|(p, w, s, _)| p == params && w == q && *s == scale) {
        return Ok(m.clone());
    }
    let model = crate::quadrotor::Quadrotor::new(params.clone()).map_err(|e| e.to_string())?;
    let hover = State { p: Vector3::zeros(), v: Vector3::zeros(), q: nalgebra::UnitQuaternion::identity(), w: Vector3::zeros() };
    let (a, b) = model.jacobians(&hover, &params.hover_input());
    let w = VecW::from_column_slice(q);
    let (qx, qu) = split_weights(&w);
    let dare = crate::mpc::solve_dare(&a, &b, &qx, &qu, &Default::default())
        .filter(|d| d.residual.is_finite() && d.residual < 1e-8 && d.x.iter().all(|v| v.is_finite()))
        .ok_or_else(|| "the DARE of the hover linearisation with the running weights `mpc.q_stage` has no stabilising solution the solver found; use positive weights or `mpc.terminal_cost = \"diagonal\"`".to_string())?;
    let m = Arc::new((dare.x + dare.x.transpose()) * (0.5 * scale));
    if cache.len() >= 64 {
        cache.remove(0);
    }
    cache.push((params.clone(), *q, scale, m.clone()));
    Ok(m)
}

/// Q_x (the first NX weights) and Q_u (the last NU) of one stage as diagonal matrices.
pub fn split_weights(q: &VecW) -> (MatXX, MatUU) {
    (MatXX::from_diagonal(&q.fixed_rows::<NX>(0).into_owned()), MatUU::from_diagonal(&q.fixed_rows::<NU>(NX).into_owned()))
}

/// Per-stage weight vectors laid out flat, as [`crate::mpc::MpcInstance`] and the batch
/// take them (16 per stage).
pub fn flat_weights(w: &[VecW]) -> Vec<f64> {
    w.iter().flat_map(|v| v.iter().copied()).collect()
}

pub use crate::mpc::plant::softplus;

/// The error e(x) to the reference, 12 components.
pub fn error(x: &State, r: &Reference) -> VecX {
    let th = attitude_error(&x.q, &r.q_d);
    let mut e = VecX::zeros();
    e.fixed_rows_mut::<3>(0).copy_from(&(x.p - r.p));
    e.fixed_rows_mut::<3>(3).copy_from(&x.v);
    e.fixed_rows_mut::<3>(6).copy_from(&th);
    e.fixed_rows_mut::<3>(9).copy_from(&x.w);
    e
}

/// Θ = ∂θ(q ⊗ Exp(δθ); q_d)/∂δθ at δθ = 0.
pub fn attitude_error_jacobian(x: &State, r: &Reference) -> Matrix3<f64> {
    let qe = (r.q_d.inverse() * x.q).into_inner();
    let sgn = if qe.w >= 0.0 { 1.0 } else { -1.0 };
    (Matrix3::identity() * qe.w + skew(&qe.vector().into_owned())) * sgn
}

/// ω = [e(x); u − u_h].
pub fn decision(x: &State, u: &Input, r: &Reference, params: &QuadrotorParams) -> VecW {
    let mut w = VecW::zeros();
    w.fixed_rows_mut::<12>(0).copy_from(&error(x, r));
    w.fixed_rows_mut::<4>(12).copy_from(&(u - params.hover_input()));
    w
}

/// One stage's cost ωᵀ diag(q) ω + pᵀω + γ Σ So_β(h).
pub fn stage_cost(x: &State, u: &Input, q: &VecW, p: &VecW, r: &Reference, soft: &SoftConstraints, params: &QuadrotorParams) -> f64 {
    let w = decision(x, u, r, params);
    let mut c = w.dot(&q.component_mul(&w)) + p.dot(&w);
    for (h, beta, weight) in soft_terms(x, u, soft) {
        c += weight * softplus(h, beta).0;
    }
    c
}

/// (h, β, γ) of every soft constraint at (x, u): the input box, then the spheres (the
/// same terms, in the same order, as the loops of [`quadratise`]).
fn soft_terms<'a>(x: &'a State, u: &'a Input, soft: &'a SoftConstraints) -> impl Iterator<Item = (f64, f64, f64)> + 'a {
    let box_terms = (0..4)
        .flat_map(move |k| [(u[k] - soft.u_max[k], soft.sharpness, soft.weight), (soft.u_min[k] - u[k], soft.sharpness, soft.weight)]);
    let sphere_terms = soft.spheres.iter().map(move |s| {
        let dist = (x.p - s.centre).norm().max(1e-9);
        (s.radius_m + soft.margin_m - dist, soft.obstacle_sharpness, soft.obstacle_weight)
    });
    box_terms.chain(sphere_terms)
}

/// Gauss-Newton quadratisation of stage i's cost at (x̄, ū) in (δx, δu).
#[inline]
pub fn quadratise(x: &State, u: &Input, q: &VecW, p: &VecW, r: &Reference, soft: &SoftConstraints, params: &QuadrotorParams) -> StageCost {
    let w = decision(x, u, r, params);
    let theta_jac = attitude_error_jacobian(x, r);
    // d = 2 Q ω + P in ω-space; then pull back through W.
    let d = q.component_mul(&w) * 2.0 + p;
    let mut g_x = d.fixed_rows::<12>(0).into_owned();
    let dth = theta_jac.transpose() * g_x.fixed_rows::<3>(6);
    g_x.fixed_rows_mut::<3>(6).copy_from(&dth);
    let mut g_u = d.fixed_rows::<4>(12).into_owned();
    // H_xx = Eᵀ 2 diag(q_x) E: identity blocks except the attitude block Θᵀ 2 diag(q_θ) Θ.
    let mut h_xx = MatXX::from_diagonal(&(q.fixed_rows::<12>(0) * 2.0));
    let q_th = Matrix3::from_diagonal(&(q.fixed_rows::<3>(6) * 2.0));
    h_xx.fixed_view_mut::<3, 3>(6, 6).copy_from(&(theta_jac.transpose() * q_th * theta_jac));
    let mut h_uu = MatUU::from_diagonal(&(q.fixed_rows::<4>(12) * 2.0));
    // The soft terms of `soft_terms`, as plain loops (this is the SQP's hot path). Only
    // the derivative σ(βh) is needed here, not So_β itself.
    let sigma = |h: f64, beta: f64| 1.0 / (1.0 + (-beta * h).exp());
    for k in 0..4 {
        for (h, sign) in [(u[k] - soft.u_max[k], 1.0), (soft.u_min[k] - u[k], -1.0)] {
            let s = sigma(h, soft.sharpness);
            g_u[k] += soft.weight * s * sign;
            h_uu[(k, k)] += soft.weight * soft.sharpness * s * (1.0 - s);
        }
    }
    for sphere in &soft.spheres {
        let dp = x.p - sphere.centre;
        let dist = dp.norm().max(1e-9);
        let (h, beta, n) = (sphere.radius_m + soft.margin_m - dist, soft.obstacle_sharpness, -dp / dist);
        let s = sigma(h, beta);
        let curv = soft.obstacle_weight * beta * s * (1.0 - s);
        let gp = n * (soft.obstacle_weight * s);
        for j in 0..3 {
            g_x[j] += gp[j];
        }
        let nn = n * n.transpose() * curv;
        let block = h_xx.fixed_view::<3, 3>(0, 0) + nn;
        h_xx.fixed_view_mut::<3, 3>(0, 0).copy_from(&block);
    }
    StageCost { h_xx, h_ux: MatUX::zeros(), h_uu, g_x, g_u: VecU::from(g_u) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quadrotor::{Tangent, boxplus, quat_exp, yaw_quat};

    fn setup() -> (State, Input, VecW, VecW, Reference, SoftConstraints, QuadrotorParams) {
        let params = QuadrotorParams::default();
        let x = State {
            p: Vector3::new(0.1, -0.15, 0.45),
            v: Vector3::new(0.3, -0.2, 0.1),
            q: quat_exp(&Vector3::new(0.2, -0.3, 0.9)),
            w: Vector3::new(0.4, 0.1, -0.3),
        };
        let u = Input::new(24.9, 0.3, -2.95, 0.2);
        let q = VecW::from_fn(|i, _| 0.5 + 0.1 * i as f64);
        let p = VecW::from_fn(|i, _| 0.05 * (i as f64 - 7.0));
        let r = Reference { p: Vector3::new(0.0, 0.0, 0.5), q_d: yaw_quat(0.5) };
        let soft = SoftConstraints {
            weight: 2.0,
            obstacle_weight: 5.0,
            sharpness: 10.0,
            obstacle_sharpness: 20.0,
            u_min: params.input_min(),
            u_max: params.input_max(),
            spheres: vec![SphereConstraint { centre: Vector3::new(0.0, 0.0, 0.5), radius_m: 0.2 }],
            margin_m: 0.05,
            terminal: None,
        };
        (x, u, q, p, r, soft, params)
    }

    #[test]
    fn quadratised_gradient_matches_finite_differences_of_the_cost() {
        let (x, u, q, p, r, soft, params) = setup();
        let sc = quadratise(&x, &u, &q, &p, &r, &soft, &params);
        let f = |dx: &Tangent, du: &Input| stage_cost(&boxplus(&x, dx), &(u + du), &q, &p, &r, &soft, &params);
        let h = 1e-6;
        for j in 0..12 {
            let mut d = Tangent::zeros();
            d[j] = h;
            let fd = (f(&d, &Input::zeros()) - f(&(-d), &Input::zeros())) / (2.0 * h);
            assert!((fd - sc.g_x[j]).abs() < 1e-6 * (1.0 + fd.abs()), "g_x[{j}]: {} vs FD {fd}", sc.g_x[j]);
        }
        for j in 0..4 {
            let mut d = Input::zeros();
            d[j] = h;
            let fd = (f(&Tangent::zeros(), &d) - f(&Tangent::zeros(), &(-d))) / (2.0 * h);
            assert!((fd - sc.g_u[j]).abs() < 1e-6 * (1.0 + fd.abs()), "g_u[{j}]: {} vs FD {fd}", sc.g_u[j]);
        }
    }

    #[test]
    fn gauss_newton_hessian_is_psd_and_exact_for_the_input_box() {
        let (x, u, q, p, r, soft, params) = setup();
        let sc = quadratise(&x, &u, &q, &p, &r, &soft, &params);
        let eig = sc.h_xx.symmetric_eigenvalues();
        assert!(eig.min() > 0.0, "H_xx not PD: {eig:?}");
        // The input part of the cost is exactly quadratic + softplus box terms: its true
        // Hessian (FD of the gradient) equals the Gauss-Newton one.
        let h = 1e-5;
        for j in 0..4 {
            let mut d = Input::zeros();
            d[j] = h;
            let gp = quadratise(&x, &(u + d), &q, &p, &r, &soft, &params).g_u;
            let gm = quadratise(&x, &(u - d), &q, &p, &r, &soft, &params).g_u;
            let col = (gp - gm) / (2.0 * h);
            for i in 0..4 {
                assert!((col[i] - sc.h_uu[(i, j)]).abs() < 1e-5 * (1.0 + col[i].abs()), "H_uu[{i},{j}]");
            }
        }
    }

    #[test]
    fn softplus_is_stable_and_matches_its_definition() {
        for &(h, b) in &[(0.3, 5.0), (-0.2, 10.0), (10.0, 50.0), (-10.0, 50.0)] {
            let (v, s) = softplus(h, b);
            let exact = ((b * h as f64).exp()).ln_1p() / b;
            assert!((v - exact).abs() < 1e-12 * (1.0 + exact), "So({h}, {b})");
            assert!((s - 1.0 / (1.0 + (-b * h).exp())).abs() < 1e-15);
        }
        assert!(softplus(1e6, 10.0).0.is_finite() && softplus(-1e6, 10.0).0 >= 0.0);
    }
}
