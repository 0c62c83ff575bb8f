//! Directional derivatives of the SQP linearisation with respect to the linearisation
//! point: the second-order terms of the exact ∂u*₀/∂x̃ of a one-iteration solve and of the
//! chain between iterates of an unrolled solve ([`crate::mpc`]). The backward uses their
//! transpose, contracted block by block (`pullback`, tested against these).
//!
//! With one SQP iteration from the hover rollout, x̄_0 = x̃ and x̄_{i+1} = Φ(x̄_i, u_h), so
//! the LQ data D_i = (A_i, B_i, H_i, g_i) are functions of x̃ through x̄_i, while
//! x_init = x̃ ⊟ x̄_0 ≡ 0. A chart perturbation δ of x̃ moves x̄_i by δx̄_i = A_{i−1}⋯A_0 δ, so
//! ```text
//! dℓ/dx̃ = μ_0,   μ_T = c_T,   μ_i = c_i + A_iᵀ μ_{i+1},   c_i[k] = ⟨∂ℓ/∂D_i, ∂D_i[e_k]⟩
//! ```
//! with ∂ℓ/∂D_i from the IFT ([`crate::mpc::lq::gradients_from_adjoint`]) and ∂D_i[δ] the
//! directional derivative of the data at x̄_i ⊞ εδ computed here, analytically:
//! ```text
//! dR = R[δθ]×        d(R_ω) = R_ω[J_r(φ) dφ]×  (φ = ωΔt, dφ = δω Δt)
//! dq_e = q_e ⊗ [0, δθ/2]  ⇒  dΘ = sgn(w_e)(dw_e I + [dv_e]×)
//! sphere: h = r + m − ‖p − c‖, n_h = ∇_p h, dσ = βσ(1 − σ)(n_h·δp), dn_h = −(I − ûûᵀ)δp/‖p − c‖
//! ```
//! Every formula is tested against central differences of the functions it differentiates.

use nalgebra::{Matrix3, Vector3};

use crate::quadrotor::{Input, MatA, MatB, Quadrotor, State, Tangent, quat_exp, right_jacobian, skew};
// The directional derivatives below are the forward-mode references the pullback is tested
// against; the backward itself uses d J_r, and `d_jacobians` is the quadrotor's
// `Plant::d_jacobians`.
#[cfg(test)]
use super::dims::{MatXX, VecX};
#[cfg(test)]
use super::problem::{Reference, SoftConstraints, VecW, attitude_error_jacobian, decision, softplus};

/// d J_r(φ)[dφ].
pub(crate) fn d_right_jacobian(phi: &Vector3<f64>, dphi: &Vector3<f64>) -> Matrix3<f64> {
    let a = phi.norm();
    // c1 = (1 − cos a)/a², c2 = (a − sin a)/a³ and c'(a)/a (series near 0).
    let (c1, c2, dc1_over_a, dc2_over_a) = if a > 1e-2 {
        let (s, c) = a.sin_cos();
        let c1 = (1.0 - c) / (a * a);
        let c2 = (a - s) / (a * a * a);
        let dc1 = (a * s - 2.0 * (1.0 - c)) / (a * a * a);
        let dc2 = (a * (1.0 - c) - 3.0 * (a - s)) / (a * a * a * a);
        (c1, c2, dc1 / a, dc2 / a)
    } else {
        let a2 = a * a;
        (
            0.5 - a2 / 24.0 + a2 * a2 / 720.0,
            1.0 / 6.0 - a2 / 120.0 + a2 * a2 / 5040.0,
            -1.0 / 12.0 + a2 / 180.0 - a2 * a2 / 6720.0,
            -1.0 / 60.0 + a2 / 1260.0 - a2 * a2 / 60480.0,
        )
    };
    let k = skew(phi);
    let dk = skew(dphi);
    let s = phi.dot(dphi);
    -k * (dc1_over_a * s) - dk * c1 + k * k * (dc2_over_a * s) + (dk * k + k * dk) * c2
}

/// (dA, dB): the directional derivative of [`Quadrotor::jacobians`] at x ⊞ εδ (u fixed).
pub fn d_jacobians(model: &Quadrotor, x: &State, u: &Input, delta: &Tangent) -> (MatA, MatB) {
    let p = &model.params;
    let dt = p.dt_s;
    let dth = Vector3::new(delta[6], delta[7], delta[8]);
    let dw = Vector3::new(delta[9], delta[10], delta[11]);
    let r = x.q.to_rotation_matrix().into_inner();
    let e3 = Vector3::z();
    let dr = r * skew(&dth);
    let d_da_dtheta = -(dr * skew(&e3)) * (u[0] / p.mass_kg);
    let d_da_df = dr * e3 / p.mass_kg;
    let phi = x.w * dt;
    let dphi = dw * dt;
    let r_w = quat_exp(&phi).to_rotation_matrix().into_inner();
    let d_rwt = -skew(&(right_jacobian(&phi) * dphi)) * r_w.transpose();
    let j = Matrix3::from_diagonal(&Vector3::from(p.inertia_kg_m2));
    let j_inv = Matrix3::from_diagonal(&Vector3::from(p.inertia_kg_m2).map(|v| 1.0 / v));
    let d_dwdw = j_inv * (skew(&(j * dw)) - skew(&dw) * j) * dt;
    let mut a = MatA::zeros();
    a.fixed_view_mut::<3, 3>(0, 6).copy_from(&(d_da_dtheta * (0.5 * dt * dt)));
    a.fixed_view_mut::<3, 3>(3, 6).copy_from(&(d_da_dtheta * dt));
    a.fixed_view_mut::<3, 3>(6, 6).copy_from(&d_rwt);
    a.fixed_view_mut::<3, 3>(6, 9).copy_from(&(d_right_jacobian(&phi, &dphi) * dt));
    a.fixed_view_mut::<3, 3>(9, 9).copy_from(&d_dwdw);
    let mut b = MatB::zeros();
    b.fixed_view_mut::<3, 1>(0, 0).copy_from(&(d_da_df * (0.5 * dt * dt)));
    b.fixed_view_mut::<3, 1>(3, 0).copy_from(&(d_da_df * dt));
    (a, b)
}

/// (dH_xx, dg_x): the directional derivative of [`super::problem::quadratise`] at x ⊞ εδ
/// (u fixed; H_ux, H_uu and g_u do not depend on x).
#[cfg(test)]
#[allow(clippy::too_many_arguments)]
pub fn d_quadratise(
    x: &State,
    u: &Input,
    q: &VecW,
    p: &VecW,
    r: &Reference,
    soft: &SoftConstraints,
    params: &crate::quadrotor::QuadrotorParams,
    delta: &Tangent,
) -> (MatXX, VecX) {
    let w = decision(x, u, r, params);
    let theta = attitude_error_jacobian(x, r);
    let dth = Vector3::new(delta[6], delta[7], delta[8]);
    let qe = (r.q_d.inverse() * x.q).into_inner();
    let sgn = if qe.w >= 0.0 { 1.0 } else { -1.0 };
    let ve = qe.vector().into_owned();
    let dwe = -ve.dot(&dth) * 0.5;
    let dve = (dth * qe.w + ve.cross(&dth)) * 0.5;
    let dtheta = (Matrix3::identity() * dwe + skew(&dve)) * sgn;
    // dω = W δ (x part), d(2 q ⊙ ω + P) = 2 q ⊙ dω.
    let mut dwv = VecX::from_iterator(delta.iter().cloned());
    let th_part = theta * dth;
    dwv.fixed_rows_mut::<3>(6).copy_from(&th_part);
    let dvec = VecX::from_fn(|k, _| 2.0 * q[k] * dwv[k]);
    let vec = VecX::from_fn(|k, _| 2.0 * q[k] * w[k] + p[k]);
    let mut dg = dvec;
    let gth = dtheta.transpose() * vec.fixed_rows::<3>(6) + theta.transpose() * dvec.fixed_rows::<3>(6);
    dg.fixed_rows_mut::<3>(6).copy_from(&gth);
    let mut dh = MatXX::zeros();
    let q_th = Matrix3::from_diagonal(&(q.fixed_rows::<3>(6) * 2.0));
    let dhth = dtheta.transpose() * q_th * theta + theta.transpose() * q_th * dtheta;
    dh.fixed_view_mut::<3, 3>(6, 6).copy_from(&dhth);
    let dp = Vector3::new(delta[0], delta[1], delta[2]);
    for s in &soft.spheres {
        let d = x.p - s.centre;
        let dist = d.norm().max(1e-9);
        let uhat = d / dist;
        let nh = -uhat;
        let h = s.radius_m + soft.margin_m - dist;
        let beta = soft.obstacle_sharpness;
        let (_, sig) = softplus(h, beta);
        let dhh = nh.dot(&dp);
        let dsig = beta * sig * (1.0 - sig) * dhh;
        let dnh = -(Matrix3::identity() - uhat * uhat.transpose()) * dp / dist;
        let gp = (nh * dsig + dnh * sig) * soft.obstacle_weight;
        for k in 0..3 {
            dg[k] += gp[k];
        }
        let curv = soft.obstacle_weight * beta * sig * (1.0 - sig);
        let dcurv = soft.obstacle_weight * beta * (1.0 - 2.0 * sig) * dsig;
        let dnn = nh * nh.transpose() * dcurv + (dnh * nh.transpose() + nh * dnh.transpose()) * curv;
        let block = dh.fixed_view::<3, 3>(0, 0) + dnn;
        dh.fixed_view_mut::<3, 3>(0, 0).copy_from(&block);
    }
    (dh, dg)
}

/// (dH_xx, dg_x): the directional derivative at x ⊞ εδ of the DARE terminal term that
/// [`super::problem::add_terminal`] adds (zero without a terminal metric). With
/// E = blockdiag(I, I, Θ, I): dg = dEᵀ 2Me + Eᵀ 2M E δ, dH = dEᵀ 2M E + Eᵀ 2M dE.
#[cfg(test)]
pub fn d_terminal(x: &State, r: &Reference, soft: &SoftConstraints, delta: &Tangent) -> (MatXX, VecX) {
    let Some(m0) = &soft.terminal else { return (MatXX::zeros(), VecX::zeros()) };
    let m2 = super::problem::rotated_terminal(m0, r) * 2.0;
    let e = super::problem::error(x, r);
    let theta = attitude_error_jacobian(x, r);
    let qe = (r.q_d.inverse() * x.q).into_inner();
    let sgn = if qe.w >= 0.0 { 1.0 } else { -1.0 };
    let ve = qe.vector().into_owned();
    let dth = Vector3::new(delta[6], delta[7], delta[8]);
    let dtheta = (Matrix3::identity() * (-ve.dot(&dth) * 0.5) + skew(&((dth * qe.w + ve.cross(&dth)) * 0.5))) * sgn;
    let mut big_e = MatXX::identity();
    big_e.fixed_view_mut::<3, 3>(6, 6).copy_from(&theta);
    let mut d_e = MatXX::zeros();
    d_e.fixed_view_mut::<3, 3>(6, 6).copy_from(&dtheta);
    let dv = VecX::from_iterator(delta.iter().cloned());
    let dg = d_e.transpose() * m2 * e + big_e.transpose() * m2 * big_e * dv;
    let dh = d_e.transpose() * m2 * big_e + big_e.transpose() * m2 * d_e;
    (dh, dg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpc::quadrotor::problem::SphereConstraint as Sphere;
    use crate::mpc::quadrotor::problem::quadratise;
    use crate::quadrotor::{QuadrotorParams, boxplus, yaw_quat};

    fn state() -> State {
        State {
            p: Vector3::new(0.1, -0.12, 0.42),
            v: Vector3::new(0.3, -0.2, 0.1),
            q: quat_exp(&Vector3::new(0.3, -0.4, 1.2)),
            w: Vector3::new(1.1, -0.6, 0.8),
        }
    }

    fn delta() -> Tangent {
        Tangent::from_fn(|i, _| 0.3 * ((i as f64) * 1.7 + 0.4).sin())
    }

    #[test]
    fn d_data_du_matches_central_differences() {
        let model = Quadrotor::new(QuadrotorParams::default()).unwrap();
        let params = &model.params;
        let x = state();
        let soft = SoftConstraints {
            weight: 30.0,
            obstacle_weight: 75.0,
            sharpness: 1.5,
            obstacle_sharpness: 10.0,
            u_min: params.input_min(),
            u_max: params.input_max(),
            spheres: Vec::new(),
            margin_m: 0.05,
            terminal: None,
        };
        let u = Input::new(23.5, 2.4, -2.7, 0.3);
        let q = VecW::from_fn(|i, _| 0.5 + 0.1 * i as f64);
        let p = VecW::zeros();
        let r = Reference { p: Vector3::new(0.0, 0.0, 0.5), q_d: yaw_quat(0.0) };
        let h = 1e-6;
        for k in 0..4 {
            let (da, dhkk) = d_data_du(&model, &x, &u, &soft, k);
            let mut e = Input::zeros();
            e[k] = h;
            let (ap, _) = model.jacobians(&x, &(u + e));
            let (am, _) = model.jacobians(&x, &(u - e));
            let fa = (ap - am) / (2.0 * h);
            assert!((da - fa).norm() <= 1e-6 * (1.0 + fa.norm()), "dA/du{k}");
            let cp = quadratise(&x, &(u + e), &q, &p, &r, &soft, params);
            let cm = quadratise(&x, &(u - e), &q, &p, &r, &soft, params);
            let fh = (cp.h_uu[(k, k)] - cm.h_uu[(k, k)]) / (2.0 * h);
            assert!((dhkk - fh).abs() <= 1e-6 * (1.0 + fh.abs()), "dH_uu/du{k}: {dhkk} vs {fh}");
            let c0 = quadratise(&x, &u, &q, &p, &r, &soft, params);
            let fg = (cp.g_u - cm.g_u) / (2.0 * h);
            assert!((fg - c0.h_uu.column(k)).norm() <= 1e-6 * (1.0 + fg.norm()), "dg_u/du{k} ≠ H_uu[:, k]");
        }
    }

    #[test]
    fn d_jacobians_match_central_differences() {
        let model = Quadrotor::new(QuadrotorParams::default()).unwrap();
        let u = Input::new(16.0, 0.3, -0.2, 0.1);
        for x in [state(), State { w: Vector3::new(1e-5, 0.0, -2e-5), ..state() }] {
            let d = delta();
            let (da, db) = d_jacobians(&model, &x, &u, &d);
            let h = 1e-6;
            let (ap, bp) = model.jacobians(&boxplus(&x, &(d * h)), &u);
            let (am, bm) = model.jacobians(&boxplus(&x, &(d * -h)), &u);
            let (fa, fb) = ((ap - am) / (2.0 * h), (bp - bm) / (2.0 * h));
            assert!((da - fa).norm() <= 1e-6 * fa.norm().max(1e-3), "dA: {:e}", (da - fa).norm());
            assert!((db - fb).norm() <= 1e-6 * fb.norm().max(1e-3), "dB: {:e}", (db - fb).norm());
        }
    }

    #[test]
    fn d_right_jacobian_matches_central_differences_near_and_away_from_zero() {
        for phi in [Vector3::new(0.3, -0.2, 0.5), Vector3::new(6e-3, 4e-3, -5e-3), Vector3::new(2e-4, 1e-4, -3e-4), Vector3::zeros()] {
            let dphi = Vector3::new(0.7, 0.2, -0.4);
            let h = 1e-6;
            let fd = (right_jacobian(&(phi + dphi * h)) - right_jacobian(&(phi - dphi * h))) / (2.0 * h);
            let an = d_right_jacobian(&phi, &dphi);
            assert!((an - fd).norm() < 1e-7, "phi {phi:?}: {:e}", (an - fd).norm());
        }
    }

    #[test]
    fn d_quadratise_matches_central_differences_with_an_active_sphere() {
        let params = QuadrotorParams::default();
        let x = state();
        let u = Input::new(14.0, 0.1, -0.1, 0.0);
        let q = VecW::from_fn(|i, _| 0.5 + 0.3 * i as f64);
        let p = VecW::from_fn(|i, _| 0.1 * (i as f64 - 6.0));
        let r = Reference { p: Vector3::new(0.0, 0.0, 0.5), q_d: yaw_quat(0.4) };
        let soft = SoftConstraints {
            weight: 50.0,
            obstacle_weight: 125.0,
            sharpness: 1.0,
            obstacle_sharpness: 10.0,
            u_min: params.input_min(),
            u_max: params.input_max(),
            spheres: vec![Sphere { centre: Vector3::new(0.0, 0.0, 0.5), radius_m: 0.15 }],
            margin_m: 0.05,
            terminal: None,
        };
        let d = delta();
        let (dh, dg) = d_quadratise(&x, &u, &q, &p, &r, &soft, &params, &d);
        let h = 1e-6;
        let cp = quadratise(&boxplus(&x, &(d * h)), &u, &q, &p, &r, &soft, &params);
        let cm = quadratise(&boxplus(&x, &(d * -h)), &u, &q, &p, &r, &soft, &params);
        let fh = (cp.h_xx - cm.h_xx) / (2.0 * h);
        let fg = (cp.g_x - cm.g_x) / (2.0 * h);
        assert!((dh - fh).norm() <= 1e-6 * fh.norm(), "dH: {:e} of {:e}", (dh - fh).norm(), fh.norm());
        assert!((dg - fg).norm() <= 1e-6 * fg.norm(), "dg: {:e} of {:e}", (dg - fg).norm(), fg.norm());
    }

    /// The DARE terminal term: its gradient is the FD of its value, and its directional
    /// derivative the FD of its quadratisation (in a tilted, off-target state with a yawed
    /// reference, so every block of the rotation and of Θ is exercised).
    #[test]
    fn the_terminal_term_and_its_derivative_match_central_differences() {
        use crate::mpc::quadrotor::dims::StageCost;
        use crate::mpc::quadrotor::problem::{add_terminal, terminal_metric, terminal_value};
        let params = QuadrotorParams::default();
        let mut w = [1.0; 16];
        w[0] = 30.0;
        w[4] = 3.0;
        w[7] = 5.0;
        let soft = SoftConstraints {
            weight: 0.0,
            obstacle_weight: 0.0,
            sharpness: 1.0,
            obstacle_sharpness: 1.0,
            u_min: params.input_min(),
            u_max: params.input_max(),
            spheres: Vec::new(),
            margin_m: 0.0,
            terminal: Some(terminal_metric(&params, &w, 1.0).unwrap()),
        };
        let x = state();
        let r = Reference { p: Vector3::new(0.2, 0.1, 0.5), q_d: yaw_quat(0.9) };
        let quad = |x: &State| {
            let mut sc = StageCost::zeros();
            add_terminal(&mut sc, x, &r, &soft);
            sc
        };
        let c0 = quad(&x);
        let h = 1e-6;
        for j in 0..12 {
            let mut d = Tangent::zeros();
            d[j] = h;
            let fd = (terminal_value(&boxplus(&x, &d), &r, &soft) - terminal_value(&boxplus(&x, &(-d)), &r, &soft)) / (2.0 * h);
            assert!((fd - c0.g_x[j]).abs() <= 1e-6 * (1.0 + fd.abs()), "g_x[{j}]: {} vs FD {fd}", c0.g_x[j]);
        }
        let d = delta();
        let (dh, dg) = d_terminal(&x, &r, &soft, &d);
        let (cp, cm) = (quad(&boxplus(&x, &(d * h))), quad(&boxplus(&x, &(d * -h))));
        let fh = (cp.h_xx - cm.h_xx) / (2.0 * h);
        let fg = (cp.g_x - cm.g_x) / (2.0 * h);
        assert!(fh.norm() > 1e-3 && fg.norm() > 1e-3, "the direction moves the term");
        assert!((dh - fh).norm() <= 1e-6 * fh.norm(), "dH: {:e} of {:e}", (dh - fh).norm(), fh.norm());
        assert!((dg - fg).norm() <= 1e-6 * fg.norm(), "dg: {:e} of {:e}", (dg - fg).norm(), fg.norm());
    }
}

/// Derivatives of the stage data with respect to the nominal input component u_k (x
/// fixed): dA (only the thrust enters A, through a = (f/m) R e3) and the change of the
/// diagonal input Hessian entry H_uu[k, k] (the softplus box curvature
/// γβσ(1 − σ) for h = ±(u_k − bound)). B and the x-blocks do not depend on u, and
/// ∂g_u/∂u_k = H_uu[:, k] (the box constraints are linear in u).
#[cfg(test)]
pub fn d_data_du(model: &Quadrotor, x: &State, u: &Input, soft: &SoftConstraints, k: usize) -> (MatA, f64) {
    let mut da = MatA::zeros();
    if k == 0 {
        let dt = model.params.dt_s;
        let r = x.q.to_rotation_matrix().into_inner();
        let d = -(r * skew(&Vector3::z())) / model.params.mass_kg;
        da.fixed_view_mut::<3, 3>(0, 6).copy_from(&(d * (0.5 * dt * dt)));
        da.fixed_view_mut::<3, 3>(3, 6).copy_from(&(d * dt));
    }
    let beta = soft.sharpness;
    let mut dh = 0.0;
    for (h, sign) in [(u[k] - soft.u_max[k], 1.0), (soft.u_min[k] - u[k], -1.0)] {
        let (_, s) = softplus(h, beta);
        dh += soft.weight * beta * beta * s * (1.0 - s) * (1.0 - 2.0 * s) * sign;
    }
    (da, dh)
}
