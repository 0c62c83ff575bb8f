//! Cotangents ∂ℓ/∂D_i of one stage's LQ data and their pullback to the linearisation point
//! (x̄_i, ū_i) and to the weights Q_i, P_i: the transpose of the directional derivatives of
//! [`super::tangent`], contracted analytically block by block.
//!
//! The data depend on the point and the weights only through a few blocks ([`super::problem`],
//! [`crate::quadrotor::Quadrotor::jacobians`]): H_xx through its diagonal (Q), its position
//! block (the spheres) and its attitude block (Θ); H_uu through its diagonal; g everywhere;
//! A through its (p, θ), (v, θ), (θ, θ), (θ, ω) and (ω, ω) blocks; B through the p and v
//! rows of its thrust column. A [`StageCotangent`] keeps only these blocks: every other
//! entry of ∂ℓ/∂D_i meets a derivative that is identically zero. The contractions, with
//! e_j the j-th unit vector of each 3-D block and M̄ = ½Δt² Ā_pθ + Δt Ā_vθ,
//! b̄ = ½Δt² B̄_pf + Δt B̄_vf:
//! ```text
//! p, v, ω directions of g_x:   2 q_k ḡ_k
//! θ_j:  ḡ_θ·(dΘ_jᵀ(2q_θ⊙θ + P_θ) + Θᵀ(2q_θ⊙Θe_j)) + ⟨H̄_θθ + H̄_θθᵀ, dΘ_jᵀ 2diag(q_θ) Θ⟩
//!       + ⟨M̄, −(f/m) R[e_j]×[e3]×⟩ + b̄·R[e_j]× e3/m
//! ω_j:  ⟨Ā_θθ, −[J_r(φ) e_j Δt]× R_ωᵀ⟩ + ⟨Ā_θω, dJ_r(φ)[e_j Δt] Δt⟩ + ⟨Ā_ωω, J⁻¹([J e_j]× − [e_j]× J) Δt⟩
//! p_k (per sphere, n = −(p − c)/‖p − c‖, s = σ(βh), P⊥ = I − nnᵀ, dn = −P⊥e_k/‖p − c‖):
//!       ḡ_p·γ(n βs(1−s) n_k + s dn) + γβ(1−2s)βs(1−s) n_k nᵀH̄_pp n + γβs(1−s) nᵀ(H̄_pp + H̄_ppᵀ) dn
//! ```
//! At the terminal stage the DARE term e_Tᵀ M e_T ([`super::problem::add_terminal`]) adds,
//! with E = blockdiag(I, I, Θ, I), Y = 2 M E and H_M = Eᵀ Y,
//! ```text
//! every direction:   H_M ḡ
//! θ_j:               ḡ_θ·dΘ_jᵀ(2 M e)_θ + ⟨dΘ_j, Y_θ,: (H̄ + H̄ᵀ)_:,θ⟩
//! ```
//! which needs the θ columns of H̄ + H̄ᵀ whole (`h_sym_t`), not only its attitude block.
//!
//! tested against the generic contraction of the directional derivatives.

use nalgebra::{Matrix3, SMatrix, Vector3};

use super::dims::{MatUU, VecU, VecX};
#[cfg(test)]
use super::dims::{MatXU, MatXX};
use super::problem::{Reference, SoftConstraints, VecW, attitude_error_jacobian, decision, softplus};
use super::tangent::d_right_jacobian;
use crate::quadrotor::{Input, Quadrotor, QuadrotorParams, State, quat_exp, right_jacobian, skew};

/// ∂ℓ/∂D_i restricted to the blocks the data depend on (module doc).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageCotangent {
    /// Diagonal of ∂ℓ/∂H_xx.
    pub h_diag: VecX,
    /// ∂ℓ/∂H_xx, position block (rows, columns 0..3).
    pub h_pp: Matrix3<f64>,
    /// ∂ℓ/∂H_xx, attitude block (6..9).
    pub h_tt: Matrix3<f64>,
    /// (∂ℓ/∂H_xx + its transpose), the attitude columns 6..9 whole: what the DARE terminal
    /// term's pullback reads (module doc).
    pub h_sym_t: SMatrix<f64, 12, 3>,
    /// Diagonal of ∂ℓ/∂H_uu.
    pub h_uu: VecU,
    /// ∂ℓ/∂g_x.
    pub g_x: VecX,
    /// ∂ℓ/∂g_u.
    pub g_u: VecU,
    /// ∂ℓ/∂A blocks (rows, columns): (p, θ), (v, θ), (θ, θ), (θ, ω), (ω, ω).
    pub a_pt: Matrix3<f64>,
    pub a_vt: Matrix3<f64>,
    pub a_tt: Matrix3<f64>,
    pub a_tw: Matrix3<f64>,
    pub a_ww: Matrix3<f64>,
    /// ∂ℓ/∂B, thrust column, p and v rows.
    pub b_pf: Vector3<f64>,
    pub b_vf: Vector3<f64>,
}

fn v3(v: &VecX, at: usize) -> Vector3<f64> {
    Vector3::new(v[at], v[at + 1], v[at + 2])
}

#[cfg(test)]
fn block(m: &MatXX, r: usize, c: usize) -> Matrix3<f64> {
    m.fixed_view::<3, 3>(r, c).into_owned()
}

fn inner(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    a.component_mul(b).sum()
}

impl StageCotangent {
    /// The restriction of a full cotangent (A and B absent at the last stage).
    #[cfg(test)]
    pub fn from_full(h_xx: &MatXX, h_uu: &MatUU, g_x: &VecX, g_u: &VecU, ab: Option<(&MatXX, &MatXU)>) -> Self {
        let mut c = Self {
            h_diag: h_xx.diagonal(),
            h_pp: block(h_xx, 0, 0),
            h_tt: block(h_xx, 6, 6),
            h_sym_t: (h_xx + h_xx.transpose()).fixed_columns::<3>(6).into_owned(),
            h_uu: h_uu.diagonal(),
            g_x: *g_x,
            g_u: *g_u,
            ..Self::default()
        };
        if let Some((a, b)) = ab {
            (c.a_pt, c.a_vt, c.a_tt, c.a_tw, c.a_ww) = (block(a, 0, 6), block(a, 3, 6), block(a, 6, 6), block(a, 6, 9), block(a, 9, 9));
            c.b_pf = Vector3::new(b[(0, 0)], b[(1, 0)], b[(2, 0)]);
            c.b_vf = Vector3::new(b[(3, 0)], b[(4, 0)], b[(5, 0)]);
        }
        c
    }

    /// H̄_xx −= sym(a bᵀ) (on the kept entries).
    pub fn sub_sym_outer_x(&mut self, a: &VecX, b: &VecX) {
        self.h_diag -= a.component_mul(b);
        for (blk, at) in [(&mut self.h_pp, 0), (&mut self.h_tt, 6)] {
            let o = v3(a, at) * v3(b, at).transpose();
            *blk -= (o + o.transpose()) * 0.5;
        }
        // (H̄ + H̄ᵀ) −= a bᵀ + b aᵀ on the attitude columns.
        self.h_sym_t -= a * v3(b, 6).transpose() + b * v3(a, 6).transpose();
    }

    /// H̄_uu −= sym(a bᵀ) (diagonal).
    pub fn sub_sym_outer_u(&mut self, a: &VecU, b: &VecU) {
        self.h_uu -= a.component_mul(b);
    }

    /// Ā −= c dᵀ (on the kept blocks).
    pub fn sub_outer_a(&mut self, c: &VecX, d: &VecX) {
        let (dt, dw) = (v3(d, 6).transpose(), v3(d, 9).transpose());
        self.a_pt -= v3(c, 0) * dt;
        self.a_vt -= v3(c, 3) * dt;
        self.a_tt -= v3(c, 6) * dt;
        self.a_tw -= v3(c, 6) * dw;
        self.a_ww -= v3(c, 9) * dw;
    }

    /// B̄ −= c eᵀ (on the kept entries).
    pub fn sub_outer_b(&mut self, c: &VecX, e: &VecU) {
        self.b_pf -= v3(c, 0) * e[0];
        self.b_vf -= v3(c, 3) * e[0];
    }
}

/// What a stage's data depend on besides the nominal: the problem's constants.
#[derive(Clone, Copy, Debug)]
pub(crate) struct StageContext<'a> {
    pub model: &'a Quadrotor,
    pub reference: &'a Reference,
    pub soft: &'a SoftConstraints,
}

/// Pulls a data cotangent back to the nominal point of the stage: (∂ℓ/∂δx̄ in the chart,
/// ∂ℓ/∂ū; the latter zero unless `want_u`). `h_uu` is the stage's H_uu; `last`: the stage
/// has no dynamics.
#[allow(clippy::too_many_arguments)]
pub(crate) fn pullback(
    ctx: &StageContext,
    x: &State,
    u: &Input,
    q: &VecW,
    p: &VecW,
    h_uu: &MatUU,
    cot: &StageCotangent,
    last: bool,
    want_u: bool,
) -> (VecX, VecU) {
    let params = &ctx.model.params;
    let soft = ctx.soft;
    let mut c = VecX::from_fn(|k, _| 2.0 * q[k] * cot.g_x[k]);
    // Attitude directions of the cost: Θ and θ move with δθ.
    let w = decision(x, u, ctx.reference, params);
    let qe = (ctx.reference.q_d.inverse() * x.q).into_inner();
    let sgn = if qe.w >= 0.0 { 1.0 } else { -1.0 };
    let ve = qe.vector().into_owned();
    let theta = attitude_error_jacobian(x, ctx.reference);
    let q_th = Vector3::new(q[6], q[7], q[8]) * 2.0;
    let vec_th = q_th.component_mul(&Vector3::new(w[6], w[7], w[8])) + Vector3::new(p[6], p[7], p[8]);
    let g_th = v3(&cot.g_x, 6);
    // ⟨H̄ + H̄ᵀ, dΘᵀ Y⟩ = ⟨dΘ, Y (H̄ + H̄ᵀ)⟩ with Y = 2diag(q_θ) Θ, formed once.
    let y_hs = Matrix3::from_diagonal(&q_th) * theta * (cot.h_tt + cot.h_tt.transpose());
    for j in 0..3 {
        let e = Vector3::ith(j, 1.0);
        let dve = (e * qe.w + ve.cross(&e)) * 0.5;
        let dtheta = (Matrix3::identity() * (-0.5 * ve[j]) + skew(&dve)) * sgn;
        let dg = dtheta.transpose() * vec_th + theta.transpose() * q_th.component_mul(&theta.column(j));
        c[6 + j] = g_th.dot(&dg) + inner(&dtheta, &y_hs);
    }
    // Sphere terms move with δp.
    let g_p = v3(&cot.g_x, 0);
    let hp_sym = cot.h_pp + cot.h_pp.transpose();
    for s in &soft.spheres {
        let d = x.p - s.centre;
        let dist = d.norm().max(1e-9);
        let n = -d / dist;
        let beta = soft.obstacle_sharpness;
        let (_, sig) = softplus(s.radius_m + soft.margin_m - dist, beta);
        let dsig_dn = beta * sig * (1.0 - sig);
        let curv = soft.obstacle_weight * dsig_dn;
        let n_h_n = n.dot(&(cot.h_pp * n));
        let perp = Matrix3::identity() - n * n.transpose();
        for k in 0..3 {
            let dsig = dsig_dn * n[k];
            let dn = -perp.column(k) / dist;
            let gp = (n * dsig + dn * sig) * soft.obstacle_weight;
            let dcurv = soft.obstacle_weight * beta * (1.0 - 2.0 * sig) * dsig;
            c[k] += g_p.dot(&gp) + dcurv * n_h_n + curv * n.dot(&(hp_sym * dn));
        }
    }
    if last && let Some(m0) = &soft.terminal {
        terminal_pullback(&mut c, m0, x, ctx.reference, theta, qe.w, ve, sgn, cot);
    }
    let dt = params.dt_s;
    let m_bar = cot.a_pt * (0.5 * dt * dt) + cot.a_vt * dt;
    let r = if last { Matrix3::identity() } else { x.q.to_rotation_matrix().into_inner() };
    let s3 = skew(&Vector3::z());
    if !last {
        let b_bar = cot.b_pf * (0.5 * dt * dt) + cot.b_vf * dt;
        let f_over_m = u[0] / params.mass_kg;
        for j in 0..3 {
            let dr = r * skew(&Vector3::ith(j, 1.0));
            c[6 + j] += inner(&m_bar, &(-(dr * s3) * f_over_m)) + b_bar.dot(&(dr.column(2) / params.mass_kg));
        }
        let phi = x.w * dt;
        let r_wt = quat_exp(&phi).to_rotation_matrix().into_inner().transpose();
        let jr = right_jacobian(&phi);
        let inertia = Vector3::from(params.inertia_kg_m2);
        let j_mat = Matrix3::from_diagonal(&inertia);
        let j_inv = Matrix3::from_diagonal(&inertia.map(|v| 1.0 / v));
        for j in 0..3 {
            let e = Vector3::ith(j, 1.0);
            let d_rwt = -skew(&(jr.column(j) * dt)) * r_wt;
            let d_jr = d_right_jacobian(&phi, &(e * dt)) * dt;
            let d_dwdw = j_inv * (skew(&(j_mat * e)) - skew(&e) * j_mat) * dt;
            c[9 + j] += inner(&cot.a_tt, &d_rwt) + inner(&cot.a_tw, &d_jr) + inner(&cot.a_ww, &d_dwdw);
        }
    }
    let mut cu = VecU::zeros();
    if want_u {
        let beta = soft.sharpness;
        for k in 0..4 {
            // d/du_k of the box curvature γβσ(1 − σ) of both bounds; ∂g_u/∂u_k = H_uu[:, k].
            let mut dh = 0.0;
            for (h, sign) in [(u[k] - soft.u_max[k], 1.0), (soft.u_min[k] - u[k], -1.0)] {
                let (_, s) = softplus(h, beta);
                dh += soft.weight * beta * beta * s * (1.0 - s) * (1.0 - 2.0 * s) * sign;
            }
            cu[k] = cot.h_uu[k] * dh + cot.g_u[k] * h_uu[(k, k)];
        }
        if !last {
            // Only the thrust enters A: ∂A/∂f = −R[e3]×/m in the (p, θ) and (v, θ) blocks.
            cu[0] += inner(&m_bar, &(-(r * s3) / params.mass_kg));
        }
    }
    (c, cu)
}

/// The DARE terminal term's part of [`pullback`] (module doc), added to `c`.
#[allow(clippy::too_many_arguments)]
fn terminal_pullback(
    c: &mut VecX,
    m0: &super::dims::MatXX,
    x: &State,
    reference: &Reference,
    theta: Matrix3<f64>,
    we: f64,
    ve: Vector3<f64>,
    sgn: f64,
    cot: &StageCotangent,
) {
    let t = super::problem::terminal_terms(m0, x, reference, &theta);
    let me_th = v3(&t.m2e, 6);
    *c += t.h * cot.g_x;
    let g_th = v3(&cot.g_x, 6);
    let y_hs: Matrix3<f64> = t.y.fixed_rows::<3>(6) * cot.h_sym_t;
    for j in 0..3 {
        let ej = Vector3::ith(j, 1.0);
        let dve = (ej * we + ve.cross(&ej)) * 0.5;
        let dtheta = (Matrix3::identity() * (-0.5 * ve[j]) + skew(&dve)) * sgn;
        c[6 + j] += g_th.dot(&(dtheta.transpose() * me_th)) + inner(&dtheta, &y_hs);
    }
}

/// Pulls a data cotangent back to Q_i and P_i: with W = blockdiag(E, I₄) and ω̄ the nominal
/// decision, H = Wᵀ 2 diag(Q) W + (soft terms) and g = Wᵀ(2 Q ω̄ + P) + (soft terms), so
/// ∂ℓ/∂Q_k = 2 (W H̄ Wᵀ)_kk + 2 ω̄_k (W ḡ)_k and ∂ℓ/∂P_k = (W ḡ)_k.
pub(crate) fn pullback_weights(x: &State, u: &Input, reference: &Reference, params: &QuadrotorParams, cot: &StageCotangent) -> (VecW, VecW) {
    let w = decision(x, u, reference, params);
    let theta = attitude_error_jacobian(x, reference);
    let mut wg = VecW::zeros();
    let mut diag = VecW::zeros();
    for k in 0..12 {
        wg[k] = cot.g_x[k];
        diag[k] = cot.h_diag[k];
    }
    let gth = theta * v3(&cot.g_x, 6);
    let hth = theta * cot.h_tt * theta.transpose();
    for k in 0..3 {
        wg[6 + k] = gth[k];
        diag[6 + k] = hth[(k, k)];
    }
    for k in 0..4 {
        wg[12 + k] = cot.g_u[k];
        diag[12 + k] = cot.h_uu[k];
    }
    (VecW::from_fn(|k, _| 2.0 * diag[k] + 2.0 * w[k] * wg[k]), wg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mpc::quadrotor::problem::SphereConstraint as Sphere;
    use crate::mpc::quadrotor::tangent::{d_data_du, d_jacobians, d_quadratise, d_terminal};
    use crate::quadrotor::{QuadrotorParams, Tangent, yaw_quat};

    /// The generic contraction of the directional derivatives of `tangent` with a full
    /// cotangent (the oracle of [`pullback`]).
    #[allow(clippy::too_many_arguments)]
    fn reference_pullback(
        ctx: &StageContext,
        x: &State,
        u: &Input,
        q: &VecW,
        p: &VecW,
        h_uu: &MatUU,
        full: (&MatXX, &MatUU, &VecX, &VecU, &MatXX, &MatXU),
        last: bool,
    ) -> (VecX, VecU) {
        let (h_xx_bar, h_uu_bar, g_x_bar, g_u_bar, a_bar, b_bar) = full;
        let inner = |a: &MatXX, b: &MatXX| a.component_mul(b).sum();
        let mut c = VecX::zeros();
        for k in 0..12 {
            let mut e = Tangent::zeros();
            e[k] = 1.0;
            let (mut dh, mut dg) = d_quadratise(x, u, q, p, ctx.reference, ctx.soft, &ctx.model.params, &e);
            if last {
                let (th, tg) = d_terminal(x, ctx.reference, ctx.soft, &e);
                dh += th;
                dg += tg;
            }
            c[k] = inner(h_xx_bar, &dh) + g_x_bar.dot(&dg);
            if !last {
                let (da, db) = d_jacobians(ctx.model, x, u, &e);
                c[k] += inner(a_bar, &da) + b_bar.component_mul(&db).sum();
            }
        }
        let cu = VecU::from_fn(|k, _| {
            let (da, dhkk) = d_data_du(ctx.model, x, u, ctx.soft, k);
            h_uu_bar[(k, k)] * dhkk + g_u_bar[k] * h_uu[(k, k)] + if last { 0.0 } else { inner(a_bar, &da) }
        });
        (c, cu)
    }

    #[test]
    fn blockwise_pullback_equals_the_contraction_of_the_directional_derivatives() {
        let model = Quadrotor::new(QuadrotorParams::default()).unwrap();
        let x = State {
            p: Vector3::new(0.1, -0.12, 0.42),
            v: Vector3::new(0.3, -0.2, 0.1),
            q: quat_exp(&Vector3::new(0.3, -0.4, 1.2)),
            w: Vector3::new(1.1, -0.6, 0.8),
        };
        let u = Input::new(23.5, 2.4, -2.7, 0.3);
        let q = VecW::from_fn(|i, _| 0.5 + 0.3 * i as f64);
        let p = VecW::from_fn(|i, _| 0.1 * (i as f64 - 6.0));
        let reference = Reference { p: Vector3::new(0.0, 0.0, 0.5), q_d: yaw_quat(0.4) };
        let plain = SoftConstraints {
            weight: 50.0,
            obstacle_weight: 125.0,
            sharpness: 1.5,
            obstacle_sharpness: 10.0,
            u_min: model.params.input_min(),
            u_max: model.params.input_max(),
            spheres: vec![Sphere { centre: Vector3::new(0.0, 0.0, 0.5), radius_m: 0.15 }, Sphere { centre: Vector3::new(0.3, 0.1, 0.2), radius_m: 0.1 }],
            margin_m: 0.05,
            terminal: None,
        };
        // The same constants with the DARE terminal term (of the default running weights).
        let with_terminal = SoftConstraints {
            terminal: Some(crate::mpc::quadrotor::problem::terminal_metric(&model.params, &crate::mpc::config::MpcConfig::default().q_stage, 1.0).unwrap()),
            ..plain.clone()
        };
        for soft in [plain, with_terminal] {
        let ctx = StageContext { model: &model, reference: &reference, soft: &soft };
        let val = |i: usize, j: usize, s: f64| ((i * 7 + j * 13) as f64 * s).sin();
        let h_xx = MatXX::from_fn(|i, j| val(i, j, 0.31));
        let h_uu = MatUU::from_fn(|i, j| val(i, j, 0.47));
        let g_x = VecX::from_fn(|i, _| val(i, 1, 0.23));
        let g_u = VecU::from_fn(|i, _| val(i, 2, 0.19));
        let a = MatXX::from_fn(|i, j| val(i, j, 0.53));
        let b = MatXU::from_fn(|i, j| val(i, j, 0.61));
        let stage_h_uu = MatUU::from_diagonal(&VecU::new(3.0, 40.0, 41.0, 12.0));
        for last in [false, true] {
            let ab = (!last).then_some((&a, &b));
            let cot = StageCotangent::from_full(&h_xx, &h_uu, &g_x, &g_u, ab);
            let (c, cu) = pullback(&ctx, &x, &u, &q, &p, &stage_h_uu, &cot, last, true);
            let (rc, rcu) = reference_pullback(&ctx, &x, &u, &q, &p, &stage_h_uu, (&h_xx, &h_uu, &g_x, &g_u, &a, &b), last);
            assert!((c - rc).amax() <= 1e-12 * rc.amax(), "x̄ cotangent (last = {last}): {c} vs {rc}");
            assert!((cu - rcu).amax() <= 1e-12 * rcu.amax(), "ū cotangent (last = {last}): {cu} vs {rcu}");
        }
        }
    }
}
