//! The quadrotor as a [`Plant`] and its MPC as an [`MpcProblem`]: the 13-vector state with
//! the quaternion chart of [`crate::quadrotor`], the decision ω = [e(x, r); u − u_h] with
//! the attitude error θ(q; q_d), the soft input box and obstacle spheres, the DARE
//! terminal cost in the reference's yaw frame (`problem`), and analytic second-order terms
//! (`tangent`, contracted block by block in `pullback`).
//!
//! Every method delegates to those files' functions, operation for operation: the generic
//! solver computes the quadrotor's numbers with the quadrotor's own arithmetic (the block
//! structure of its cost and Jacobians is what makes its pullback cheap).

pub(crate) mod dims;
pub(crate) mod problem;
pub(crate) mod pullback;
pub(crate) mod tangent;

use nalgebra::{Quaternion, Vector3};

use self::dims::{MatUU, MatXU, MatXX, StageCost, StageResponse, VecU, VecX};
use self::problem::{NW, Reference, SoftConstraints, VecW, attitude_error_jacobian, decision, error};
use self::pullback::{StageContext, StageCotangent};
use super::plant::{Cotangent, MpcProblem, Plant};
use crate::quadrotor::{Input, Quadrotor, State, boxminus, boxplus, quat_log, right_jacobian};

impl Plant<12, 4> for Quadrotor {
    type State = State;
    type Reference = Reference;

    /// [p, v, q_w, q_x, q_y, q_z, ω].
    const STATE_LEN: usize = 13;

    #[inline]
    fn state_from_flat(&self, flat: &[f64]) -> Option<State> {
        State::from_array(flat.try_into().ok()?)
    }

    #[inline]
    fn non_finite_state(&self) -> State {
        let mut s = State::at_rest(Vector3::zeros(), 0.0);
        s.p.x = f64::NAN;
        s
    }

    #[inline]
    fn is_finite(&self, x: &State) -> bool {
        x.is_finite()
    }

    #[inline]
    fn step(&self, x: &State, u: &Input) -> State {
        Quadrotor::step(self, x, u)
    }

    #[inline]
    fn jacobians(&self, x: &State, u: &Input) -> (MatXX, MatXU) {
        Quadrotor::jacobians(self, x, u)
    }

    #[inline]
    fn boxplus(&self, x: &State, d: &VecX) -> State {
        boxplus(x, d)
    }

    #[inline]
    fn boxminus(&self, y: &State, x: &State) -> VecX {
        boxminus(y, x)
    }

    #[inline]
    fn nominal_input(&self) -> Input {
        self.params.hover_input()
    }

    #[inline]
    fn input_bounds(&self) -> (Input, Input) {
        (self.params.input_min(), self.params.input_max())
    }

    #[inline]
    fn clamp_input(&self, u: &Input) -> Input {
        self.params.clamp_input(u)
    }

    #[inline]
    fn error(&self, x: &State, r: &Reference) -> VecX {
        error(x, r)
    }

    #[inline]
    fn error_jacobian(&self, x: &State, r: &Reference) -> MatXX {
        let mut e = MatXX::identity();
        e.fixed_view_mut::<3, 3>(6, 6).copy_from(&attitude_error_jacobian(x, r));
        e
    }

    /// ∂ℓ/∂q = 2 q ⊗ [0, ∂ℓ/∂δθ] (tangent to |q| = 1); p, v and ω as they are.
    #[inline]
    fn gradient_to_flat(&self, x: &State, gc: &VecX, out: &mut [f64]) {
        out[..6].copy_from_slice(&gc.as_slice()[..6]);
        let q0 = x.q.into_inner();
        let gq4 = q0 * Quaternion::from_parts(0.0, Vector3::new(gc[6], gc[7], gc[8])) * 2.0;
        out[6..10].copy_from_slice(&[gq4.w, gq4.i, gq4.j, gq4.k]);
        out[10..13].copy_from_slice(&gc.as_slice()[9..12]);
    }

    #[inline]
    fn d_jacobians(&self, x: &State, u: &Input, d: &VecX) -> (MatXX, MatXU) {
        tangent::d_jacobians(self, x, u, d)
    }

    /// The attitude blocks at φ = Log(q_x⁻¹ q_y): ∂w_θ/∂δy_θ = J_r(φ)⁻¹ and
    /// ∂w_θ/∂δx_θ = −J_l(φ)⁻¹ = −J_r(φ)⁻ᵀ; the position, velocity and rate blocks are I
    /// and −I.
    #[inline]
    fn boxminus_jacobians(&self, y: &State, x: &State) -> (MatXX, MatXX) {
        let (jy_t, jx_t) = boxminus_attitude_jacobians(y, x);
        let (mut jy, mut jx) = (MatXX::identity(), -MatXX::identity());
        jy.fixed_view_mut::<3, 3>(6, 6).copy_from(&jy_t);
        jx.fixed_view_mut::<3, 3>(6, 6).copy_from(&jx_t);
        (jy, jx)
    }

    #[inline]
    fn boxminus_vjp(&self, y: &State, x: &State, w_bar: &VecX) -> (VecX, VecX) {
        let (jy, jx) = boxminus_attitude_jacobians(y, x);
        let wth = w_bar.fixed_rows::<3>(6).into_owned();
        let mut gy = *w_bar;
        gy.fixed_rows_mut::<3>(6).copy_from(&(jy.transpose() * wth));
        let mut gx = -w_bar;
        gx.fixed_rows_mut::<3>(6).copy_from(&(jx.transpose() * wth));
        (gy, gx)
    }
}

/// The attitude blocks of [`Plant::boxminus_jacobians`] (its doc).
fn boxminus_attitude_jacobians(y: &State, x: &State) -> (nalgebra::Matrix3<f64>, nalgebra::Matrix3<f64>) {
    let phi = quat_log(&(x.q.inverse() * y.q));
    let inv = right_jacobian(&phi).try_inverse().expect("J_r(φ) is invertible for |φ| ≤ π");
    (inv, -inv.transpose())
}

impl Cotangent<12, 4> for StageCotangent {
    #[inline]
    fn from_gradient(g_x: VecX, g_u: VecU) -> Self {
        Self { g_x, g_u, ..Self::default() }
    }
    #[inline]
    fn sub_g_x(&mut self, v: &VecX) {
        self.g_x -= v;
    }
    #[inline]
    fn sub_g_u(&mut self, v: &VecU) {
        self.g_u -= v;
    }
    #[inline]
    fn sub_sym_outer_x(&mut self, a: &VecX, b: &VecX) {
        StageCotangent::sub_sym_outer_x(self, a, b);
    }
    #[inline]
    fn sub_sym_outer_u(&mut self, a: &VecU, b: &VecU) {
        StageCotangent::sub_sym_outer_u(self, a, b);
    }
    #[inline]
    fn sub_outer_a(&mut self, c: &VecX, d: &VecX) {
        StageCotangent::sub_outer_a(self, c, d);
    }
    #[inline]
    fn sub_outer_b(&mut self, c: &VecX, e: &VecU) {
        StageCotangent::sub_outer_b(self, c, e);
    }
}

#[inline]
fn w(v: &[f64]) -> VecW {
    VecW::from_column_slice(v)
}

impl MpcProblem<12, 4> for Quadrotor {
    type Plant = Quadrotor;
    type Constraints = SoftConstraints;
    type Cotangent = StageCotangent;
    /// Θ, the attitude error's Jacobian (W is the identity elsewhere).
    type Chart = nalgebra::Matrix3<f64>;

    #[inline]
    fn plant(&self) -> &Quadrotor {
        self
    }

    #[inline]
    fn stage_cost(&self, x: &State, u: &Input, q: &[f64], p: &[f64], r: &Reference, c: &SoftConstraints) -> f64 {
        problem::stage_cost(x, u, &w(q), &w(p), r, c, &self.params)
    }

    #[inline]
    fn terminal_value(&self, x: &State, r: &Reference, c: &SoftConstraints) -> f64 {
        problem::terminal_value(x, r, c)
    }

    #[inline]
    fn quadratise(&self, x: &State, u: &Input, q: &[f64], p: &[f64], r: &Reference, c: &SoftConstraints) -> StageCost {
        problem::quadratise(x, u, &w(q), &w(p), r, c, &self.params)
    }

    #[inline]
    fn add_terminal(&self, sc: &mut StageCost, x: &State, r: &Reference, c: &SoftConstraints) {
        problem::add_terminal(sc, x, r, c);
    }

    #[inline]
    fn decision(&self, x: &State, u: &Input, r: &Reference, out: &mut [f64]) {
        out.copy_from_slice(decision(x, u, r, &self.params).as_slice());
    }

    /// Θ at the nominal.
    #[inline]
    fn decision_chart(&self, x: &State, r: &Reference) -> nalgebra::Matrix3<f64> {
        attitude_error_jacobian(x, r)
    }

    /// W (δx, δu) with W = blockdiag(I, I, Θ, I, I₄).
    #[inline]
    fn chart_to_decision(&self, theta: &nalgebra::Matrix3<f64>, dx: &VecX, du: &VecU, out: &mut [f64]) {
        out[..12].copy_from_slice(dx.as_slice());
        let th = theta * dx.fixed_rows::<3>(6);
        out[6..9].copy_from_slice(th.as_slice());
        out[12..16].copy_from_slice(du.as_slice());
    }

    /// The identity rows except the attitude rows 6..9, Θ times Ẑ's.
    #[inline]
    fn response_to_decision(&self, theta: &nalgebra::Matrix3<f64>, z: &StageResponse, out: &mut [[f64; 4]]) {
        for (k, row) in out.iter_mut().enumerate().take(NW) {
            *row = if (6..9).contains(&k) { std::array::from_fn(|j| (0..3).fold(0.0, |acc, c| acc + theta[(k - 6, c)] * z.x[6 + c][j])) } else { *z.row(k) };
        }
    }

    #[inline]
    fn pullback(
        &self,
        x: &State,
        u: &Input,
        q: &[f64],
        p: &[f64],
        r: &Reference,
        c: &SoftConstraints,
        h_uu: &MatUU,
        cot: &StageCotangent,
        last: bool,
        want_u: bool,
    ) -> (VecX, VecU) {
        let ctx = StageContext { model: self, reference: r, soft: c };
        pullback::pullback(&ctx, x, u, &w(q), &w(p), h_uu, cot, last, want_u)
    }

    #[inline]
    fn pullback_weights(&self, x: &State, u: &Input, r: &Reference, cot: &StageCotangent, gq: &mut [f64], gp: &mut [f64]) {
        let (qb, pb) = pullback::pullback_weights(x, u, r, &self.params, cot);
        for k in 0..NW {
            gq[k] += qb[k];
            gp[k] += pb[k];
        }
    }
}
