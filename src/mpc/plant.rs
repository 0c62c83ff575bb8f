//! What the differentiable MPC needs from a plant, and from the cost built on it.
//!
//! Two traits, both generic in the chart dimension NX and the input dimension NU (const
//! generics, so that the Riccati lanes of [`super::lq`] stay specialised to them):
//!
//! - [`Plant`]: the discrete dynamics x⁺ = Φ(x, u) on a state space with a chart
//!   (x ⊞ δx, y ⊟ x; for a vector space, + and −), its chart Jacobians A, B, the input
//!   box, and the error e(x, r) ∈ R^NX of a state to a reference. The second-order terms
//!   the exact x̃ gradient and the chain between SQP iterations need (the derivatives of
//!   A, B and of the error's Jacobian E in the linearisation point) have defaults by
//!   central differences of the first-order ones; a plant may override them analytically.
//! - [`MpcProblem`]: one stage of the MPC of a plant, in the decision coordinates
//!   ω = [e(x, r); u − u_nom] ∈ R^(NX+NU): its cost, its Gauss-Newton quadratisation and
//!   the pullback of a cotangent of that quadratisation to the linearisation point and to
//!   the weights (Q, P). [`Tracking`] is the MPC of any [`Plant`] (the paper's cost with a
//!   soft input box and an optional terminal metric), built from the plant's methods
//!   alone; [`crate::quadrotor::Quadrotor`] implements [`MpcProblem`] itself, with its
//!   obstacle spheres, the DARE terminal cost in the reference's yaw frame and analytic
//!   second-order terms.
//!
//! The SQP ([`super::solve`]), the batched solve and its IFT backward
//! ([`super::solve_batch`], [`super::backward_batch`]) and the Burn op
//! ([`super::mpc_first_input`]) are generic in the [`MpcProblem`]. Weights are flat: a
//! stage's Q diagonal and P are slices of NX + NU values (stable Rust has no `NX + NU`
//! array length).
//!
//! [`super::check_plant`] tests a plant's Jacobians and second-order terms against central
//! differences and names the one that is wrong.

use std::fmt::Debug;
use std::sync::Arc;

use nalgebra::{SMatrix, SVector};

use super::lq::{StageCost, StageResponse};

/// Chart vector of a plant with NX chart dimensions.
pub type Vector<const N: usize> = SVector<f64, N>;
/// Matrix of a plant's dimensions.
pub type Matrix<const R: usize, const C: usize> = SMatrix<f64, R, C>;

/// Step of the central differences of the provided second-order terms (in chart units,
/// scaled by max(1, |x|) where a value's size is known).
pub const FD_STEP: f64 = 1e-5;

/// A plant the MPC can predict and differentiate: dynamics on a state space with a chart
/// ⊞ / ⊟ (for a vector space, + and −), its chart Jacobians, an input box and the error to
/// a reference (docs/your-own-plant.md walks through one). Every method is deterministic
/// and pure.
///
/// What each method must satisfy (and [`super::check_plant`] tests):
/// - `boxplus(x, 0) = x` and `boxminus(boxplus(x, d), x) = d` for small d;
/// - `jacobians(x, u)` = (∂(Φ(x ⊞ δx, u) ⊟ Φ(x, u))/∂δx, ∂(Φ(x, u + δu) ⊟ Φ(x, u))/∂δu) at 0;
/// - `error_jacobian(x, r)` = ∂e(x ⊞ δx, r)/∂δx at 0;
/// - `d_jacobians(x, u, d)` = d/dε jacobians(x ⊞ εd, u) at ε = 0 (likewise in u, and
///   `d_error_jacobian` for the error's Jacobian).
pub trait Plant<const NX: usize, const NU: usize>: Clone + Debug + Send + Sync + 'static {
    /// A state (a vector, or a point of a manifold such as the quadrotor's quaternion).
    type State: Copy + Debug + PartialEq + Send + Sync + 'static;
    /// What the MPC tracks (a target state, a position and heading, …).
    type Reference: Copy + Debug + PartialEq + Send + Sync + 'static;

    /// Length of a state in the op's flat `x0` tensor, `[B, STATE_LEN]`.
    const STATE_LEN: usize;

    /// The state of a flat `x0` row; None if the values are not a state (the solve then
    /// falls back as for a non-finite state).
    fn state_from_flat(&self, flat: &[f64]) -> Option<Self::State>;

    /// A state that is not finite, standing in for a row that is not a state.
    fn non_finite_state(&self) -> Self::State {
        self.state_from_flat(&vec![f64::NAN; Self::STATE_LEN])
            .expect("Plant::non_finite_state: state_from_flat refused NaNs; implement non_finite_state")
    }

    /// Whether every component of the state is finite.
    fn is_finite(&self, x: &Self::State) -> bool;

    /// One step x⁺ = Φ(x, u).
    fn step(&self, x: &Self::State, u: &Vector<NU>) -> Self::State;

    /// The chart Jacobians (A, B) of [`Plant::step`] at (x, u) (trait doc).
    fn jacobians(&self, x: &Self::State, u: &Vector<NU>) -> (Matrix<NX, NX>, Matrix<NX, NU>);

    /// x ⊞ δx.
    fn boxplus(&self, x: &Self::State, d: &Vector<NX>) -> Self::State;

    /// y ⊟ x, the δx with x ⊞ δx = y.
    fn boxminus(&self, y: &Self::State, x: &Self::State) -> Vector<NX>;

    /// The input the decision coordinates are centred on (u − u_nom; the quadrotor's hover
    /// thrust), and the SQP's initial guess.
    fn nominal_input(&self) -> Vector<NU>;

    /// The input box (u_min, u_max), the bounds of the soft input constraint and of the
    /// warm start's clamp.
    fn input_bounds(&self) -> (Vector<NU>, Vector<NU>);

    /// The error e(x, r) ∈ R^NX of a state to the reference (zero on it).
    fn error(&self, x: &Self::State, r: &Self::Reference) -> Vector<NX>;

    /// An input clamped to [`Plant::input_bounds`].
    fn clamp_input(&self, u: &Vector<NU>) -> Vector<NU> {
        let (lo, hi) = self.input_bounds();
        Vector::<NU>::from_fn(|k, _| u[k].clamp(lo[k], hi[k]))
    }

    /// ∂ℓ/∂x in the flat coordinates of [`Plant::state_from_flat`] for a chart gradient
    /// ∂ℓ/∂δx at x, written to `out` (`STATE_LEN` values). The default is a vector space
    /// whose flat coordinates are the chart's (STATE_LEN = NX, ⊞ = +).
    fn gradient_to_flat(&self, _x: &Self::State, g: &Vector<NX>, out: &mut [f64]) {
        assert_eq!(Self::STATE_LEN, NX, "Plant::gradient_to_flat: a state of {} flat values in a chart of {NX} needs its own gradient_to_flat", Self::STATE_LEN);
        out.copy_from_slice(g.as_slice());
    }

    /// E = ∂e(x ⊞ δx, r)/∂δx at 0. Default: central differences of [`Plant::error`].
    fn error_jacobian(&self, x: &Self::State, r: &Self::Reference) -> Matrix<NX, NX> {
        let mut e = Matrix::<NX, NX>::zeros();
        for j in 0..NX {
            let d = unit::<NX>(j) * FD_STEP;
            let col = (self.error(&self.boxplus(x, &d), r) - self.error(&self.boxplus(x, &-d), r)) / (2.0 * FD_STEP);
            e.set_column(j, &col);
        }
        e
    }

    /// d/dε E(x ⊞ εd, r) at 0. Default: second central differences of [`Plant::error`], the
    /// least accurate default (docs/your-own-plant.md); override it with zeros when e is
    /// affine in the chart, as for a vector-space plant with e = x − x_ref.
    fn d_error_jacobian(&self, x: &Self::State, r: &Self::Reference, d: &Vector<NX>) -> Matrix<NX, NX> {
        let h = 1e-4;
        let mut out = Matrix::<NX, NX>::zeros();
        let (xp, xm) = (self.boxplus(x, &(d * h)), self.boxplus(x, &(d * -h)));
        for j in 0..NX {
            let ej = unit::<NX>(j) * h;
            let at = |y: &Self::State, s: f64| self.error(&self.boxplus(y, &(ej * s)), r);
            let col = (at(&xp, 1.0) - at(&xp, -1.0) - at(&xm, 1.0) + at(&xm, -1.0)) / (4.0 * h * h);
            out.set_column(j, &col);
        }
        out
    }

    /// (dA, dB) = d/dε jacobians(x ⊞ εd, u) at 0. Default: central differences of
    /// [`Plant::jacobians`].
    fn d_jacobians(&self, x: &Self::State, u: &Vector<NU>, d: &Vector<NX>) -> (Matrix<NX, NX>, Matrix<NX, NU>) {
        let (ap, bp) = self.jacobians(&self.boxplus(x, &(d * FD_STEP)), u);
        let (am, bm) = self.jacobians(&self.boxplus(x, &(d * -FD_STEP)), u);
        ((ap - am) / (2.0 * FD_STEP), (bp - bm) / (2.0 * FD_STEP))
    }

    /// (dA, dB) = d/dε jacobians(x, u + εd) at 0. Default: central differences.
    fn d_jacobians_du(&self, x: &Self::State, u: &Vector<NU>, d: &Vector<NU>) -> (Matrix<NX, NX>, Matrix<NX, NU>) {
        let h = FD_STEP * u.amax().max(1.0);
        let (ap, bp) = self.jacobians(x, &(u + d * h));
        let (am, bm) = self.jacobians(x, &(u - d * h));
        ((ap - am) / (2.0 * h), (bp - bm) / (2.0 * h))
    }

    /// The Jacobians of w = y ⊟ x: (∂w/∂δy, ∂w/∂δx), each at δ = 0 in the chart of its
    /// own point. Default: central differences of [`Plant::boxminus`].
    fn boxminus_jacobians(&self, y: &Self::State, x: &Self::State) -> (Matrix<NX, NX>, Matrix<NX, NX>) {
        let mut jy = Matrix::<NX, NX>::zeros();
        let mut jx = Matrix::<NX, NX>::zeros();
        for j in 0..NX {
            let d = unit::<NX>(j) * FD_STEP;
            let cy = (self.boxminus(&self.boxplus(y, &d), x) - self.boxminus(&self.boxplus(y, &-d), x)) / (2.0 * FD_STEP);
            let cx = (self.boxminus(y, &self.boxplus(x, &d)) - self.boxminus(y, &self.boxplus(x, &-d))) / (2.0 * FD_STEP);
            jy.set_column(j, &cy);
            jx.set_column(j, &cx);
        }
        (jy, jx)
    }

    /// The pullback of a cotangent w̄ on w = y ⊟ x: (∂ℓ/∂δy, ∂ℓ/∂δx). Default: the
    /// transposes of [`Plant::boxminus_jacobians`].
    fn boxminus_vjp(&self, y: &Self::State, x: &Self::State, w_bar: &Vector<NX>) -> (Vector<NX>, Vector<NX>) {
        let (jy, jx) = self.boxminus_jacobians(y, x);
        (jy.tr_mul(w_bar), jx.tr_mul(w_bar))
    }
}

/// The unit vector e_j.
pub fn unit<const N: usize>(j: usize) -> Vector<N> {
    Vector::<N>::from_fn(|r, _| if r == j { 1.0 } else { 0.0 })
}

/// A cotangent ∂ℓ/∂D of one stage's LQ data D = (H_xx, H_uu, g_x, g_u, A, B), accumulated by
/// the backward. An [`MpcProblem`] may keep only the entries its data depend on (the
/// quadrotor keeps a few 3×3 blocks); [`DenseCotangent`] keeps them all.
pub trait Cotangent<const NX: usize, const NU: usize>: Clone + Debug + Default + Send + Sync {
    /// The cotangent with ∂ℓ/∂g = (g_x, g_u) and zeros elsewhere.
    fn from_gradient(g_x: Vector<NX>, g_u: Vector<NU>) -> Self;
    /// ∂ℓ/∂g_x −= v.
    fn sub_g_x(&mut self, v: &Vector<NX>);
    /// ∂ℓ/∂g_u −= v.
    fn sub_g_u(&mut self, v: &Vector<NU>);
    /// ∂ℓ/∂H_xx −= sym(a bᵀ).
    fn sub_sym_outer_x(&mut self, a: &Vector<NX>, b: &Vector<NX>);
    /// ∂ℓ/∂H_uu −= sym(a bᵀ).
    fn sub_sym_outer_u(&mut self, a: &Vector<NU>, b: &Vector<NU>);
    /// ∂ℓ/∂A −= c dᵀ.
    fn sub_outer_a(&mut self, c: &Vector<NX>, d: &Vector<NX>);
    /// ∂ℓ/∂B −= c eᵀ.
    fn sub_outer_b(&mut self, c: &Vector<NX>, e: &Vector<NU>);
}

/// Every entry of a stage's data cotangent.
#[derive(Clone, Debug, PartialEq)]
pub struct DenseCotangent<const NX: usize, const NU: usize> {
    pub h_xx: Matrix<NX, NX>,
    pub h_uu: Matrix<NU, NU>,
    pub g_x: Vector<NX>,
    pub g_u: Vector<NU>,
    pub a: Matrix<NX, NX>,
    pub b: Matrix<NX, NU>,
}

impl<const NX: usize, const NU: usize> Default for DenseCotangent<NX, NU> {
    fn default() -> Self {
        Self { h_xx: Matrix::zeros(), h_uu: Matrix::zeros(), g_x: Vector::zeros(), g_u: Vector::zeros(), a: Matrix::zeros(), b: Matrix::zeros() }
    }
}

impl<const NX: usize, const NU: usize> Cotangent<NX, NU> for DenseCotangent<NX, NU> {
    fn from_gradient(g_x: Vector<NX>, g_u: Vector<NU>) -> Self {
        Self { g_x, g_u, ..Self::default() }
    }
    fn sub_g_x(&mut self, v: &Vector<NX>) {
        self.g_x -= v;
    }
    fn sub_g_u(&mut self, v: &Vector<NU>) {
        self.g_u -= v;
    }
    fn sub_sym_outer_x(&mut self, a: &Vector<NX>, b: &Vector<NX>) {
        let o = a * b.transpose();
        self.h_xx -= (o + o.transpose()) * 0.5;
    }
    fn sub_sym_outer_u(&mut self, a: &Vector<NU>, b: &Vector<NU>) {
        let o = a * b.transpose();
        self.h_uu -= (o + o.transpose()) * 0.5;
    }
    fn sub_outer_a(&mut self, c: &Vector<NX>, d: &Vector<NX>) {
        self.a -= c * d.transpose();
    }
    fn sub_outer_b(&mut self, c: &Vector<NX>, e: &Vector<NU>) {
        self.b -= c * e.transpose();
    }
}

/// Shorthands for the types of an [`MpcProblem`]'s plant.
pub type StateOf<M, const NX: usize, const NU: usize> = <<M as MpcProblem<NX, NU>>::Plant as Plant<NX, NU>>::State;
pub type ReferenceOf<M, const NX: usize, const NU: usize> = <<M as MpcProblem<NX, NU>>::Plant as Plant<NX, NU>>::Reference;

/// One stage of the MPC of a plant: the cost in the decision coordinates
/// ω = [e(x, r); u − u_nom], its quadratisation in the chart at a nominal (x̄, ū), and
/// the transposes of their derivatives. `q` and `p` are one stage's Q diagonal and P,
/// NX + NU values each; `c` the problem's constants (constraints, terminal metric).
pub trait MpcProblem<const NX: usize, const NU: usize>: Clone + Debug + Send + Sync + 'static {
    /// The plant whose dynamics the MPC predicts.
    type Plant: Plant<NX, NU>;
    /// The problem's constants besides the weights, one per environment of a batch.
    type Constraints: Clone + Debug + Send + Sync + 'static;
    /// The cotangent of a stage's LQ data that the backward accumulates.
    type Cotangent: Cotangent<NX, NU>;
    /// What the chart-to-decision map W = blockdiag(E, I) needs at a nominal state
    /// ([`MpcProblem::decision_chart`]), formed once per stage and read by the two maps.
    type Chart;

    /// The plant.
    fn plant(&self) -> &Self::Plant;

    /// One stage's cost at (x, u).
    #[allow(clippy::too_many_arguments)]
    fn stage_cost(&self, x: &StateOf<Self, NX, NU>, u: &Vector<NU>, q: &[f64], p: &[f64], r: &ReferenceOf<Self, NX, NU>, c: &Self::Constraints) -> f64;

    /// The terminal term's value at x_T (added to the last stage's cost).
    fn terminal_value(&self, x: &StateOf<Self, NX, NU>, r: &ReferenceOf<Self, NX, NU>, c: &Self::Constraints) -> f64;

    /// The Gauss-Newton quadratisation of a stage's cost at (x̄, ū), in (δx, δu).
    #[allow(clippy::too_many_arguments)]
    fn quadratise(&self, x: &StateOf<Self, NX, NU>, u: &Vector<NU>, q: &[f64], p: &[f64], r: &ReferenceOf<Self, NX, NU>, c: &Self::Constraints) -> StageCost<NX, NU>;

    /// Adds the terminal term's quadratisation at x̄_T to the last stage's.
    fn add_terminal(&self, sc: &mut StageCost<NX, NU>, x: &StateOf<Self, NX, NU>, r: &ReferenceOf<Self, NX, NU>, c: &Self::Constraints);

    /// ω(x, u) = [e(x, r); u − u_nom], written to `out` (NX + NU values).
    fn decision(&self, x: &StateOf<Self, NX, NU>, u: &Vector<NU>, r: &ReferenceOf<Self, NX, NU>, out: &mut [f64]);

    /// W's data at the nominal x for reference r.
    fn decision_chart(&self, x: &StateOf<Self, NX, NU>, r: &ReferenceOf<Self, NX, NU>) -> Self::Chart;

    /// W (δx, δu) = [E δx; δu] with W's data `w`, written to `out` (NX + NU values).
    fn chart_to_decision(&self, w: &Self::Chart, dx: &Vector<NX>, du: &Vector<NU>, out: &mut [f64]);

    /// The rows of W Ẑ for a first-input response Ẑ = (X; U), with W's data `w`, written to
    /// `out` (NX + NU rows).
    fn response_to_decision(&self, w: &Self::Chart, z: &StageResponse<NX, NU>, out: &mut [[f64; NU]]);

    /// Pulls a stage's data cotangent back to its nominal point: (∂ℓ/∂δx̄ in the chart,
    /// ∂ℓ/∂ū; the latter zero unless `want_u`). `h_uu` is the stage's H_uu; `last`: the
    /// terminal stage (no dynamics, the terminal term).
    #[allow(clippy::too_many_arguments)]
    fn pullback(
        &self,
        x: &StateOf<Self, NX, NU>,
        u: &Vector<NU>,
        q: &[f64],
        p: &[f64],
        r: &ReferenceOf<Self, NX, NU>,
        c: &Self::Constraints,
        h_uu: &Matrix<NU, NU>,
        cot: &Self::Cotangent,
        last: bool,
        want_u: bool,
    ) -> (Vector<NX>, Vector<NU>);

    /// Adds the pullback of a stage's data cotangent to its weights, ∂ℓ/∂Q and ∂ℓ/∂P, to
    /// `gq` and `gp` (NX + NU values each).
    #[allow(clippy::too_many_arguments)]
    fn pullback_weights(&self, x: &StateOf<Self, NX, NU>, u: &Vector<NU>, r: &ReferenceOf<Self, NX, NU>, cot: &Self::Cotangent, gq: &mut [f64], gp: &mut [f64]);
}

/// The constants of a [`Tracking`] problem: the soft input box and an optional terminal
/// metric.
///
/// What the soft box guarantees: nothing at one SQP iteration from a nominal input inside
/// the box (the softplus's slope and curvature there are ≈ 0, so the LQ step does not see
/// the box: it binds only where the nominal is within a few 1/β of a corner). With two or
/// more iterations every step, the last included, is line-searched on the cost, so the
/// output never costs more than the initial guess and the first input's violation obeys
/// γ·So_β(u_k − u_max,k) ≤ J(initial guess); a converged solve holds the box to the soft
/// optimum's own tolerance. Measured on a pendulum (|u| ≤ 6 N·m, `examples/pendulum_box.rs`):
/// at γ = 100 the worst violation is 14 N·m at one iteration and at most 0.04 N·m at 2 to
/// 30.
#[derive(Clone, Debug, PartialEq)]
pub struct InputBox<const NX: usize, const NU: usize> {
    /// Weight γ of the box's softplus penalties (0 switches them off).
    pub weight: f64,
    /// Sharpness β of So_β(h) = log(1 + e^{βh})/β.
    pub sharpness: f64,
    /// Lower corner.
    pub u_min: Vector<NU>,
    /// Upper corner.
    pub u_max: Vector<NU>,
    /// The terminal cost e_Tᵀ M e_T's M (None: no terminal term).
    pub terminal: Option<Arc<Matrix<NX, NX>>>,
}

impl<const NX: usize, const NU: usize> InputBox<NX, NU> {
    /// The plant's input box with weight γ and sharpness β, no terminal metric.
    pub fn of<P: Plant<NX, NU>>(plant: &P, weight: f64, sharpness: f64) -> Self {
        let (u_min, u_max) = plant.input_bounds();
        Self { weight, sharpness, u_min, u_max, terminal: None }
    }
}

/// The MPC of any [`Plant`]: the paper's cost in the decision coordinates
/// ω = [e(x, r); u − u_nom],
/// ```text
/// J = Σ_i ω_iᵀ diag(Q_i) ω_i + P_iᵀ ω_i + γ Σ_k So_β(u_k − u_max,k) + So_β(u_min,k − u_k)  (+ e_Tᵀ M e_T)
/// ```
/// quadratised by Gauss-Newton in the chart (W = blockdiag(E, I), E the error's Jacobian):
/// g = Wᵀ(2Qω + P) + box terms, H = Wᵀ 2Q W + box curvature (+ Eᵀ 2M e, Eᵀ 2M E at T).
/// Its pullback contracts the cotangent with the plant's second-order terms (dA, dB, dE
/// in each chart direction), so it needs nothing but the [`Plant`].
#[derive(Clone, Debug)]
pub struct Tracking<P>(pub P);

/// The box's softplus terms at u: per input, the gradient γ Σ σ(βh)·(±1), the curvature
/// γβ Σ σ(1 − σ) and its derivative in u_k, γβ² Σ σ(1 − σ)(1 − 2σ)·(±1).
fn box_terms<const NX: usize, const NU: usize>(u: &Vector<NU>, c: &InputBox<NX, NU>) -> (Vector<NU>, Vector<NU>, Vector<NU>) {
    let (mut g, mut h, mut dh) = (Vector::<NU>::zeros(), Vector::<NU>::zeros(), Vector::<NU>::zeros());
    for k in 0..NU {
        for (hk, sign) in [(u[k] - c.u_max[k], 1.0), (c.u_min[k] - u[k], -1.0)] {
            // σ(βh) alone (the hot path needs no So_β itself).
            let s = 1.0 / (1.0 + (-(c.sharpness * hk)).exp());
            g[k] += c.weight * s * sign;
            h[k] += c.weight * c.sharpness * s * (1.0 - s);
            dh[k] += c.weight * c.sharpness * c.sharpness * s * (1.0 - s) * (1.0 - 2.0 * s) * sign;
        }
    }
    (g, h, dh)
}

/// So_β(h) = log(1 + e^{βh})/β and its derivative σ(βh), overflow-safe.
pub fn softplus(h: f64, beta: f64) -> (f64, f64) {
    let z = beta * h;
    let value = if z > 30.0 { h } else if z < -30.0 { z.exp() / beta } else { z.exp().ln_1p() / beta };
    let sigma = 1.0 / (1.0 + (-z).exp());
    (value, sigma)
}

/// e(x, r), and 2Qω + P in the state's rows and in the input's.
fn weighted<P: Plant<NX, NU>, const NX: usize, const NU: usize>(plant: &P, x: &P::State, u: &Vector<NU>, q: &[f64], p: &[f64], r: &P::Reference) -> (Vector<NX>, Vector<NX>, Vector<NU>) {
    let e = plant.error(x, r);
    let du = u - plant.nominal_input();
    let dx = Vector::<NX>::from_fn(|k, _| 2.0 * q[k] * e[k] + p[k]);
    let dun = Vector::<NU>::from_fn(|k, _| 2.0 * q[NX + k] * du[k] + p[NX + k]);
    (e, dx, dun)
}

impl<P: Plant<NX, NU>, const NX: usize, const NU: usize> MpcProblem<NX, NU> for Tracking<P> {
    type Plant = P;
    type Constraints = InputBox<NX, NU>;
    type Cotangent = DenseCotangent<NX, NU>;
    /// E, the error's Jacobian.
    type Chart = Matrix<NX, NX>;

    fn plant(&self) -> &P {
        &self.0
    }

    fn stage_cost(&self, x: &P::State, u: &Vector<NU>, q: &[f64], p: &[f64], r: &P::Reference, c: &InputBox<NX, NU>) -> f64 {
        let e = self.0.error(x, r);
        let du = u - self.0.nominal_input();
        let w = |k: usize| if k < NX { e[k] } else { du[k - NX] };
        let mut cost: f64 = (0..NX + NU).map(|k| q[k] * w(k) * w(k) + p[k] * w(k)).sum();
        for k in 0..NU {
            cost += c.weight * (softplus(u[k] - c.u_max[k], c.sharpness).0 + softplus(c.u_min[k] - u[k], c.sharpness).0);
        }
        cost
    }

    fn terminal_value(&self, x: &P::State, r: &P::Reference, c: &InputBox<NX, NU>) -> f64 {
        c.terminal.as_ref().map_or(0.0, |m| {
            let e = self.0.error(x, r);
            e.dot(&(**m * e))
        })
    }

    fn quadratise(&self, x: &P::State, u: &Vector<NU>, q: &[f64], p: &[f64], r: &P::Reference, c: &InputBox<NX, NU>) -> StageCost<NX, NU> {
        let (_, dx, du) = weighted(&self.0, x, u, q, p, r);
        let e_jac = self.0.error_jacobian(x, r);
        let qx = Matrix::<NX, NX>::from_diagonal(&Vector::<NX>::from_fn(|k, _| 2.0 * q[k]));
        let (bg, bh, _) = box_terms(u, c);
        StageCost {
            h_xx: e_jac.transpose() * qx * e_jac,
            h_ux: Matrix::zeros(),
            h_uu: Matrix::<NU, NU>::from_diagonal(&Vector::<NU>::from_fn(|k, _| 2.0 * q[NX + k] + bh[k])),
            g_x: e_jac.tr_mul(&dx),
            g_u: du + bg,
        }
    }

    fn add_terminal(&self, sc: &mut StageCost<NX, NU>, x: &P::State, r: &P::Reference, c: &InputBox<NX, NU>) {
        if let Some(m) = &c.terminal {
            let e_jac = self.0.error_jacobian(x, r);
            let y = **m * e_jac * 2.0;
            sc.g_x += e_jac.tr_mul(&(**m * self.0.error(x, r) * 2.0));
            sc.h_xx += e_jac.transpose() * y;
        }
    }

    fn decision(&self, x: &P::State, u: &Vector<NU>, r: &P::Reference, out: &mut [f64]) {
        let e = self.0.error(x, r);
        let du = u - self.0.nominal_input();
        out[..NX].copy_from_slice(e.as_slice());
        out[NX..NX + NU].copy_from_slice(du.as_slice());
    }

    fn decision_chart(&self, x: &P::State, r: &P::Reference) -> Matrix<NX, NX> {
        self.0.error_jacobian(x, r)
    }

    fn chart_to_decision(&self, e_jac: &Matrix<NX, NX>, dx: &Vector<NX>, du: &Vector<NU>, out: &mut [f64]) {
        out[..NX].copy_from_slice((e_jac * dx).as_slice());
        out[NX..NX + NU].copy_from_slice(du.as_slice());
    }

    fn response_to_decision(&self, e_jac: &Matrix<NX, NX>, z: &StageResponse<NX, NU>, out: &mut [[f64; NU]]) {
        for k in 0..NX {
            out[k] = std::array::from_fn(|j| (0..NX).map(|c| e_jac[(k, c)] * z.x[c][j]).sum());
        }
        out[NX..NX + NU].copy_from_slice(&z.u);
    }

    fn pullback(
        &self,
        x: &P::State,
        u: &Vector<NU>,
        q: &[f64],
        p: &[f64],
        r: &P::Reference,
        c: &InputBox<NX, NU>,
        h_uu: &Matrix<NU, NU>,
        cot: &DenseCotangent<NX, NU>,
        last: bool,
        want_u: bool,
    ) -> (Vector<NX>, Vector<NU>) {
        let plant = &self.0;
        let (e, dx, _) = weighted(&self.0, x, u, q, p, r);
        let e_jac = plant.error_jacobian(x, r);
        let qx = Matrix::<NX, NX>::from_diagonal(&Vector::<NX>::from_fn(|k, _| 2.0 * q[k]));
        let terminal = if last { c.terminal.as_deref().map(|m| m * 2.0) } else { None };
        let h_sym = cot.h_xx + cot.h_xx.transpose();
        let mut cx = Vector::<NX>::zeros();
        for j in 0..NX {
            let ej = unit::<NX>(j);
            let de_jac = plant.d_error_jacobian(x, r, &ej);
            let de = e_jac * ej;
            // g_x = Eᵀ(2Qe + P) (+ Eᵀ 2M e); H_xx = Eᵀ 2Q E (+ Eᵀ 2M E).
            let mut dg = de_jac.tr_mul(&dx) + e_jac.tr_mul(&(qx * de));
            let mut y = qx * e_jac;
            if let Some(m2) = &terminal {
                dg += de_jac.tr_mul(&(m2 * e)) + e_jac.tr_mul(&(m2 * de));
                y += m2 * e_jac;
            }
            // ⟨H̄, dEᵀ Y + Yᵀ dE⟩ = ⟨H̄ + H̄ᵀ, dEᵀ Y⟩.
            cx[j] = cot.g_x.dot(&dg) + h_sym.component_mul(&(de_jac.transpose() * y)).sum();
            if !last {
                let (da, db) = plant.d_jacobians(x, u, &ej);
                cx[j] += cot.a.component_mul(&da).sum() + cot.b.component_mul(&db).sum();
            }
        }
        let mut cu = Vector::<NU>::zeros();
        if want_u {
            let (_, _, dh) = box_terms(u, c);
            for k in 0..NU {
                // ∂g_u/∂u_k = H_uu[:, k]; ∂H_uu/∂u_k is the box curvature's derivative at (k, k).
                cu[k] = cot.g_u.dot(&h_uu.column(k)) + cot.h_uu[(k, k)] * dh[k];
                if !last {
                    let (da, db) = plant.d_jacobians_du(x, u, &unit::<NU>(k));
                    cu[k] += cot.a.component_mul(&da).sum() + cot.b.component_mul(&db).sum();
                }
            }
        }
        (cx, cu)
    }

    fn pullback_weights(&self, x: &P::State, u: &Vector<NU>, r: &P::Reference, cot: &DenseCotangent<NX, NU>, gq: &mut [f64], gp: &mut [f64]) {
        // H = Wᵀ 2 diag(Q) W + …, g = Wᵀ(2Qω + P) + …: ∂ℓ/∂Q_k = 2 (W H̄ Wᵀ)_kk + 2 ω_k (W ḡ)_k,
        // ∂ℓ/∂P_k = (W ḡ)_k.
        let e_jac = self.0.error_jacobian(x, r);
        let e = self.0.error(x, r);
        let du = u - self.0.nominal_input();
        let wg = e_jac * cot.g_x;
        let wh = e_jac * cot.h_xx * e_jac.transpose();
        for k in 0..NX {
            gq[k] += 2.0 * wh[(k, k)] + 2.0 * e[k] * wg[k];
            gp[k] += wg[k];
        }
        for k in 0..NU {
            gq[NX + k] += 2.0 * cot.h_uu[(k, k)] + 2.0 * du[k] * cot.g_u[k];
            gp[NX + k] += cot.g_u[k];
        }
    }
}
