//! The discrete algebraic and difference Riccati equations of an LQ regulator, for any
//! state dimension NX and input dimension NU: the DARE gives the MPC's terminal metric
//! (`terminal_cost = "dare"`) and the certificate's M_T; one step of the Riccati map is the
//! DRE's backward step M_i = Ric(M_{i+1}).
//!
//! The DARE is solved by the structure-preserving doubling algorithm (SDA; quadratic
//! convergence; it stops when ‖H_{k+1} − H_k‖_F ≤ `tol` ‖H_{k+1}‖_F, at most
//! `max_doublings` doublings, and returns its relative residual).

use nalgebra::{Cholesky, Const, DimMin, SMatrix};

/// DARE solver settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DareOptions {
    /// Relative change of the iterate at which SDA stops.
    pub tol: f64,
    /// Largest number of doublings.
    pub max_doublings: usize,
}

impl Default for DareOptions {
    fn default() -> Self {
        Self { tol: 1e-13, max_doublings: 60 }
    }
}

/// A DARE solution X = AᵀXA − AᵀXB(R + BᵀXB)⁻¹BᵀXA + Q.
#[derive(Clone, Debug, PartialEq)]
pub struct Dare<const NX: usize> {
    /// X.
    pub x: SMatrix<f64, NX, NX>,
    /// Doublings run.
    pub doublings: usize,
    /// ‖X − Ric(X)‖_F / ‖X‖_F.
    pub residual: f64,
}

/// One step of the Riccati map: (Ric(X), K) with K = (R + BᵀXB)⁻¹BᵀXA; None when
/// R + BᵀXB is not positive definite.
pub fn riccati_step<const NX: usize, const NU: usize>(
    x: &SMatrix<f64, NX, NX>,
    a: &SMatrix<f64, NX, NX>,
    b: &SMatrix<f64, NX, NU>,
    q: &SMatrix<f64, NX, NX>,
    r: &SMatrix<f64, NU, NU>,
) -> Option<(SMatrix<f64, NX, NX>, SMatrix<f64, NU, NX>)> {
    let bx = b.transpose() * x;
    let s = r + bx * b;
    let k = Cholesky::new(s)?.solve(&(bx * a));
    let xa = x * a;
    let next = a.transpose() * xa - (a.transpose() * x * b) * k + q;
    Some((0.5 * (next + next.transpose()), k))
}

/// Solves the DARE by SDA:
/// A₀ = A, G₀ = B R⁻¹ Bᵀ, H₀ = Q; W = I + G_k H_k;
/// A_{k+1} = A_k W⁻¹ A_k, G_{k+1} = G_k + A_k W⁻¹ G_k A_kᵀ, H_{k+1} = H_k + A_kᵀ H_k W⁻¹ A_k;
/// H_k → X. None if a step fails (singular W, non-positive-definite R).
pub fn solve_dare<const NX: usize, const NU: usize>(
    a: &SMatrix<f64, NX, NX>,
    b: &SMatrix<f64, NX, NU>,
    q: &SMatrix<f64, NX, NX>,
    r: &SMatrix<f64, NU, NU>,
    opts: &DareOptions,
) -> Option<Dare<NX>>
where
    Const<NX>: DimMin<Const<NX>, Output = Const<NX>>,
{
    let r_inv = Cholesky::new(*r)?.inverse();
    let (mut ak, mut g, mut h) = (*a, b * r_inv * b.transpose(), *q);
    let mut doublings = 0;
    for _ in 0..opts.max_doublings {
        doublings += 1;
        let w = (SMatrix::<f64, NX, NX>::identity() + g * h).lu();
        let w_a = w.solve(&ak)?;
        let w_g = w.solve(&g)?;
        let h_next = h + ak.transpose() * h * w_a;
        let g_next = g + ak * w_g * ak.transpose();
        ak *= w_a;
        let h_next = 0.5 * (h_next + h_next.transpose());
        let change = (h_next - h).norm() / h_next.norm();
        h = h_next;
        g = 0.5 * (g_next + g_next.transpose());
        if !change.is_finite() {
            return None;
        }
        if change <= opts.tol {
            break;
        }
    }
    let (ric, _) = riccati_step(&h, a, b, q, r)?;
    let residual = (h - ric).norm() / h.norm();
    Some(Dare { x: h, doublings, residual })
}

/// The backward DRE M_i = Ric(M_{i+1}) with weights (Q_x,i, Q_u,i) along the dynamics
/// (A_i, B_i), i = T−1 … 0, from M_T = `terminal`. Returns (M_0, M_1, K_0); on a stage whose
/// R + BᵀMB is not positive definite, that stage's index.
#[allow(clippy::type_complexity)]
pub fn solve_dre<const NX: usize, const NU: usize>(
    terminal: &SMatrix<f64, NX, NX>,
    stages: impl DoubleEndedIterator<Item = (SMatrix<f64, NX, NX>, SMatrix<f64, NX, NU>, SMatrix<f64, NX, NX>, SMatrix<f64, NU, NU>)> + ExactSizeIterator,
) -> Result<(SMatrix<f64, NX, NX>, SMatrix<f64, NX, NX>, SMatrix<f64, NU, NX>), usize> {
    let mut m = *terminal;
    let mut m1 = m;
    let mut k0 = SMatrix::<f64, NU, NX>::zeros();
    let t = stages.len();
    for (i, (a, b, qx, qu)) in (0..t).rev().zip(stages.rev()) {
        let (next, k) = riccati_step(&m, &a, &b, &qx, &qu).ok_or(i)?;
        if i == 0 {
            m1 = m;
            k0 = k;
        }
        m = next;
    }
    Ok((m, m1, k0))
}
