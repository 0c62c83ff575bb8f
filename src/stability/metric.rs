//! The MPC side of the certificate (paper §IV), on the host in f64 with nalgebra.
//!
//! For one solved problem with weights Q_i = diag(Q_x,i, Q_u,i) and P_i:
//! 1. terminal target (eq. 11): ω*_T = −½ Q_T⁻¹ P_Tᵀ = (e*_T, δu*_T); the state
//!    x*_T = reference ⊞ e*_T (position and velocity added, attitude q_d ⊗ q_e with
//!    vec(q_e) = θ/2, rate ω) and the input u_h + δu*_T;
//! 2. M_T from the DARE at (A_T, B_T) = the plant's chart Jacobians at that point with
//!    (Q_x,T, Q_u,T), by the structure-preserving doubling algorithm (SDA; quadratic
//!    convergence; stops when ‖H_{k+1} − H_k‖_F ≤ `tol` ‖H_{k+1}‖_F, default 1e-13, at
//!    most 60 doublings; the relative residual is returned);
//! 3. M_i from the DRE (eq. 13–14) backward along the solver's linearisation (A_i, B_i),
//!    the Jacobians the Riccati step used (for one SQP iteration: the hover rollout);
//!    the metric uses the diagonal weights only (not the soft-constraint curvature nor
//!    the attitude-chart Jacobian, as in the paper);
//! 4. μ₂ = λ_min(Q_x,0), m̄ = λ_max(M_0), ρ_mpc = √(1 − μ₂/m̄), κ(M_0);
//! 5. S_Y ≤ √λ_max(M_0)/(2 μ_H) ‖B_0‖₂ ‖J‖_{∞→2}. μ_H = min_i λ_min(Q_i) over *all*
//!    stages and both blocks, the strong-convexity constant that gives
//!    ‖K₁₁⁻¹‖₂ ≤ (2 μ_H)⁻¹ (the paper writes μ₂; λ_min(Q_x,0) alone does not bound the
//!    KKT inverse); J = [2 diag(ω*) I] maps dY = (dQ, dP) to the KKT right-hand side, and
//!    its ∞→2 norm is computed exactly: sup_{|dY|∞ ≤ 1} ‖2 ω* ⊙ dq + dp‖₂ =
//!    ‖2|ω*| + 1‖₂ (signs aligned), with ω* the solved decision at every stage.
//!
//! Lemma 3 holds by construction: the DRE is M_0 = Q_x,0 + A_clᵀ M_1 A_cl + K_0ᵀ Q_u,0 K_0
//! with A_cl = A_0 − B_0 K_0, so A_clᵀ M_1 A_cl ⪯ M_0 − μ₂ I ⪯ ρ² M_0. [`MpcBounds::lemma3`]
//! reports the numerical λ_max(M_0^{-½} A_clᵀ M_1 A_cl M_0^{-½}), which must not exceed ρ².

use nalgebra::{Cholesky, SMatrix, SymmetricEigen, UnitQuaternion, Quaternion};

pub use crate::mpc::DareOptions;
use crate::mpc::{MpcSolution, Reference, VecW, decision, is_lean, solve_dare, solve_dre, split_weights};
use crate::quadrotor::{Input, MatB, Quadrotor, State};

/// 12×12.
pub type Mat12 = SMatrix<f64, 12, 12>;
/// 4×4.
pub type Mat4 = SMatrix<f64, 4, 4>;

/// The terminal target of eq. (11) as a state and an input.
pub fn terminal_target(q_t: &VecW, p_t: &VecW, reference: &Reference, hover: &Input) -> (State, Input) {
    let w = VecW::from_fn(|k, _| -0.5 * p_t[k] / q_t[k]);
    let half = nalgebra::Vector3::new(w[6], w[7], w[8]) * 0.5;
    let s = half.norm_squared().min(1.0);
    let q_e = UnitQuaternion::from_quaternion(Quaternion::new((1.0 - s).sqrt(), half.x, half.y, half.z));
    let x = State {
        p: reference.p + nalgebra::Vector3::new(w[0], w[1], w[2]),
        v: nalgebra::Vector3::new(w[3], w[4], w[5]),
        q: reference.q_d * q_e,
        w: nalgebra::Vector3::new(w[9], w[10], w[11]),
    };
    (x, hover + Input::new(w[12], w[13], w[14], w[15]))
}

/// The MPC-side constants of one solved problem.
#[derive(Clone, Debug, PartialEq)]
pub struct MpcBounds {
    /// μ₂ = λ_min(Q_x,0).
    pub mu2: f64,
    /// μ_H = min over stages of λ_min(Q_i).
    pub mu_h: f64,
    /// λ_max(M_0) (m̄ of this sample).
    pub m_max: f64,
    /// λ_min(M_0).
    pub m_min: f64,
    /// ρ_mpc = √(1 − μ₂/m̄).
    pub rho: f64,
    /// κ(M_0).
    pub kappa: f64,
    /// ‖B_0‖₂.
    pub b_norm: f64,
    /// ‖J‖_{∞→2} = ‖2|ω*| + 1‖₂.
    pub j_norm: f64,
    /// S_Y bound.
    pub s_y: f64,
    /// λ_max(M_0^{-½} A_clᵀ M_1 A_cl M_0^{-½}) (≤ ρ² by Lemma 3).
    pub lemma3: f64,
    /// The DARE's relative residual and doublings.
    pub dare_residual: f64,
    /// SDA doublings.
    pub dare_doublings: usize,
    /// The DRE's M_0 (the metric at the sample).
    pub m0: Mat12,
    /// The DRE's M_1 (the metric the next distance is measured in).
    pub m1: Mat12,
    /// A_cl = A_0 − B_0 K_0 of the DRE's gain.
    pub a_cl: Mat12,
    /// B_0 of the solver's linearisation.
    pub b0: MatB,
}

/// Why the MPC-side bounds could not be formed.
#[derive(Debug, thiserror::Error)]
pub enum MetricError {
    /// The DARE at the terminal target has no stabilising solution the solver found.
    #[error("the DARE at the terminal target did not converge (non-finite or singular)")]
    Dare,
    /// A Riccati step met a matrix that is not positive definite.
    #[error("the DRE met a non-positive-definite Q_u + BᵀMB at stage {0}")]
    Dre(usize),
    /// The solve fell back or has no linearisation.
    #[error("the MPC solve has no usable linearisation ({0})")]
    Solve(String),
}

/// The MPC-side constants of one solve with weights `q`, `p` (per stage) and its reference.
pub fn mpc_bounds(
    model: &Quadrotor,
    sol: &MpcSolution,
    q: &[VecW],
    p: &[VecW],
    reference: &Reference,
    opts: &DareOptions,
) -> Result<MpcBounds, MetricError> {
    let t = q.len() - 1;
    if let Some(f) = &sol.stats.fallback {
        return Err(MetricError::Solve(format!("{f:?}")));
    }
    if is_lean(sol) {
        return Err(MetricError::Solve("a lean solution of solve_batch_for_gradients keeps no dynamics: rebuild them with mpc::with_linearisation".into()));
    }
    let dynamics = &sol.lq.dynamics;
    if dynamics.len() != t {
        return Err(MetricError::Solve(format!("{} stages of dynamics for T = {t}", dynamics.len())));
    }
    let hover = model.params.hover_input();
    let (x_t, u_t) = terminal_target(&q[t], &p[t], reference, &hover);
    let (a_t, b_t) = model.jacobians(&x_t, &u_t);
    let (qx_t, qu_t) = split_weights(&q[t]);
    let dare = solve_dare(&a_t, &b_t, &qx_t, &qu_t, opts).ok_or(MetricError::Dare)?;
    let stages = (0..t).map(|i| {
        let (qx, qu) = split_weights(&q[i]);
        (dynamics[i].a, dynamics[i].b, qx, qu)
    });
    let (m0, m1, k0) = solve_dre(&dare.x, stages).map_err(MetricError::Dre)?;
    let eig = SymmetricEigen::new(m0).eigenvalues;
    let (m_min, m_max) = (eig.min(), eig.max());
    let mu2 = q[0].fixed_rows::<12>(0).min();
    let mu_h = q.iter().map(|v| v.min()).fold(f64::INFINITY, f64::min);
    let rho = (1.0 - mu2 / m_max).max(0.0).sqrt();
    let b0 = dynamics[0].b;
    let b_norm = b0.singular_values().max();
    let j_norm = sol
        .states
        .iter()
        .zip(&sol.inputs)
        .map(|(x, u)| decision(x, u, reference, &model.params).iter().map(|w| (2.0 * w.abs() + 1.0).powi(2)).sum::<f64>())
        .sum::<f64>()
        .sqrt();
    let s_y = m_max.sqrt() / (2.0 * mu_h) * b_norm * j_norm;
    let a_cl = dynamics[0].a - b0 * k0;
    // M_0 must be positive definite with an invertible factor; a sample where it is not
    // is an error (left out, and counted against the verdict), never a zero matrix.
    let l_inv = Cholesky::new(m0)
        .and_then(|ch| ch.l().try_inverse())
        .ok_or_else(|| MetricError::Solve(format!("M_0 is not positive definite (λ_min = {m_min:.3e})")))?;
    let g = l_inv * a_cl.transpose() * m1 * a_cl * l_inv.transpose();
    let lemma3 = SymmetricEigen::new(0.5 * (g + g.transpose())).eigenvalues.max();
    Ok(MpcBounds {
        mu2,
        mu_h,
        m_max,
        m_min,
        rho,
        kappa: m_max / m_min,
        b_norm,
        j_norm,
        s_y,
        lemma3,
        dare_residual: dare.residual,
        dare_doublings: dare.doublings,
        m0,
        m1,
        a_cl,
        b0,
    })
}
