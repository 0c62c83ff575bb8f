//! Preconditioned conjugate gradients (PCG) on the Schur complement of the LQ KKT system
//! in the dual variables (the GPU-MPC approach of Bu & Plancher); an iterative
//! alternative to the Riccati solve of [`super::lq`], with the same problem and sign
//! conventions, so that with enough iterations it returns the same x, u and λ.
//!
//! Stack z = (z_0, …, z_T), z_i = [x_i; u_i] ∈ R¹⁶, and the stage Hessians
//! H_i = [[H_xx, H_uxᵀ],[H_ux, H_uu]] (16×16, assumed symmetric positive definite; the
//! symmetric part is used). The constraints G z = b have T + 1 row blocks of 12 rows:
//! ```text
//! block 0:    −x_0                   = −x_init
//! block i+1:  A_i x_i + B_i u_i − x_{i+1} = −c_i        (i = 0..T−1)
//! ```
//! The KKT system of [`super::lq::dense_kkt_solve`] is H z + Gᵀλ = −g, G z = b, with the
//! multipliers λ equal to the Riccati costates λ_i = V_i x_i + v_i. Eliminating z,
//! ```text
//! z = −H⁻¹(g + Gᵀλ),     S λ = γ,     S = G H⁻¹ Gᵀ,     γ = −b − G H⁻¹ g.
//! ```
//! With P_i = H_i⁻¹, D_i = [A_i B_i] (12×16) and E = [I 0] (12×16, picks x out of z),
//! S is block tridiagonal with (T+1)×(T+1) blocks of 12×12:
//! ```text
//! S_00 = E P_0 Eᵀ,     S_kk = D_{k−1} P_{k−1} D_{k−1}ᵀ + E P_k Eᵀ   (k ≥ 1),
//! S_{k,k+1} = −E P_k D_kᵀ = S_{k+1,k}ᵀ                          (k = 0..T−1),
//! γ_0 = x_init + E w_0,   γ_{k+1} = c_k − D_k w_k + E w_{k+1},   w_i = P_i g_i,
//! (Gᵀλ)_i = −Eᵀλ_i + D_iᵀλ_{i+1}   (the second term only for i < T).
//! ```
//! G has full row rank (each block row has a −I on its own x), so S is SPD when every H_i
//! is. The blocks are assembled once from one 16×16 Cholesky factorisation per stage
//! (P_i is never formed: E P_i Eᵀ and P_i D_iᵀ come from Cholesky solves); applying S is
//! then a block-tridiagonal product (O(T·12²) per iteration).
//!
//! Preconditioner: block Jacobi, M = blockdiag(S_00, …, S_TT); M⁻¹r is applied by one
//! 12×12 Cholesky solve per block (each S_kk ⪰ E P_k Eᵀ ≻ 0).
//!
//! PCG starts from λ = 0 and stops when the relative residual ‖γ − Sλ‖₂/‖γ‖₂ ≤ `tol` or
//! after `max_iters` iterations (one S-product each). The CG recursion's residual drifts
//! from the true one in floating point, so when the recursive residual reaches `tol` the
//! true residual is recomputed; if it is still above `tol` CG restarts from it (residual
//! replacement). The reported residual is always the true one of the returned λ.
//! The loop allocates nothing: its five vectors (λ, r, M⁻¹r, p, Sp) are allocated before it.

use nalgebra::{Cholesky, Const, DMatrix, DVector, Dyn, SMatrix, SVector};

use super::lq::{LqProblem, LqSolution};

// The stacked z = [x; u] has NX + NU rows, a length stable Rust cannot name from NX and NU:
// the 16×16-sized parts are dynamic matrices.
type MatZZ = DMatrix<f64>;
type VecZ = DVector<f64>;

/// Options of [`solve_pcg`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PcgOptions {
    /// Maximum number of PCG iterations (S-products). Default 20, as in the paper.
    pub max_iters: usize,
    /// Target relative residual ‖γ − Sλ‖₂/‖γ‖₂ of the Schur system (dimensionless,
    /// ≥ 0; NaN is rejected). Default 1e-10.
    pub tol: f64,
}

impl Default for PcgOptions {
    fn default() -> Self {
        Self { max_iters: 20, tol: 1e-10 }
    }
}

/// What the PCG run did.
#[derive(Clone, Debug, PartialEq)]
pub struct PcgStats {
    /// PCG iterations performed (S-products in the CG recursion).
    pub iterations: usize,
    /// True final relative residual ‖γ − Sλ‖₂/‖γ‖₂ of the returned duals (0 when γ = 0).
    pub relative_residual: f64,
    /// Whether `relative_residual ≤ tol`.
    pub converged: bool,
}

/// Failure of [`solve_pcg`] (bad input; never a panic).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PcgError {
    /// `costs.len()` must equal `dynamics.len() + 1`.
    #[error("LqProblem has {costs} cost stages and {dynamics} transitions (need costs = transitions + 1)")]
    ShapeMismatch { costs: usize, dynamics: usize },
    /// A NaN or infinity in the problem data (`stage` indexes costs/dynamics; x_init: 0).
    #[error("non-finite value in {what} (stage {stage})")]
    NonFinite { stage: usize, what: &'static str },
    /// The stage Hessian H_i is not (numerically) positive definite.
    #[error("stage {stage}: Hessian [[H_xx, H_uxᵀ],[H_ux, H_uu]] is not positive definite")]
    HessianNotPositiveDefinite { stage: usize },
    /// A diagonal block of S failed its Cholesky factorisation (ill-conditioned data).
    #[error("Schur diagonal block {block} is not numerically positive definite")]
    SchurBlockNotPositiveDefinite { block: usize },
    /// `tol` is NaN or negative.
    #[error("invalid PCG tolerance {tol}")]
    InvalidTolerance { tol: f64 },
}

fn finite<const R: usize, const C: usize>(m: &SMatrix<f64, R, C>) -> bool {
    m.iter().all(|v| v.is_finite())
}

fn check_finite<const NX: usize, const NU: usize>(p: &LqProblem<NX, NU>) -> Result<(), PcgError> {
    let bad = |stage, what| Err(PcgError::NonFinite { stage, what });
    for (i, c) in p.costs.iter().enumerate() {
        if !(finite(&c.h_xx) && finite(&c.h_ux) && finite(&c.h_uu) && finite(&c.g_x) && finite(&c.g_u)) {
            return bad(i, "stage cost");
        }
    }
    if let Some(i) = p.dynamics.iter().position(|d| !(finite(&d.a) && finite(&d.b) && finite(&d.c))) {
        return bad(i, "dynamics");
    }
    if finite(&p.x_init) { Ok(()) } else { bad(0, "x_init") }
}

/// D_i = [A_i B_i] (NX × (NX + NU)).
fn d_mat<const NX: usize, const NU: usize>(p: &LqProblem<NX, NU>, i: usize) -> DMatrix<f64> {
    let d = &p.dynamics[i];
    DMatrix::from_fn(NX, NX + NU, |r, k| if k < NX { d.a[(r, k)] } else { d.b[(r, k - NX)] })
}

/// [x; u] ∈ R^(NX+NU).
fn stack<const NX: usize, const NU: usize>(x: &SVector<f64, NX>, u: &SVector<f64, NU>) -> VecZ {
    VecZ::from_iterator(NX + NU, x.iter().chain(u.iter()).cloned())
}

fn top<const NX: usize>(v: &VecZ) -> SVector<f64, NX> {
    SVector::<f64, NX>::from_fn(|r, _| v[r])
}

/// The top NX × NX block of a dynamic matrix.
fn top_block<const NX: usize>(m: &DMatrix<f64>) -> SMatrix<f64, NX, NX> {
    SMatrix::<f64, NX, NX>::from_fn(|r, c| m[(r, c)])
}

fn dot<const NX: usize>(a: &[SVector<f64, NX>], b: &[SVector<f64, NX>]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x.dot(y)).sum()
}

fn norm<const NX: usize>(a: &[SVector<f64, NX>]) -> f64 {
    dot(a, a).sqrt()
}

/// out = S v for the block tridiagonal S (`diag[k]` = S_kk, `off[k]` = S_{k,k+1}).
fn apply_s<const NX: usize>(diag: &[SMatrix<f64, NX, NX>], off: &[SMatrix<f64, NX, NX>], v: &[SVector<f64, NX>], out: &mut [SVector<f64, NX>]) {
    for k in 0..diag.len() {
        let mut o = diag[k] * v[k];
        if k > 0 {
            o += off[k - 1].tr_mul(&v[k - 1]);
        }
        if k < off.len() {
            o += off[k] * v[k + 1];
        }
        out[k] = o;
    }
}

fn precondition<const NX: usize>(m: &[Cholesky<f64, Const<NX>>], r: &[SVector<f64, NX>], z: &mut [SVector<f64, NX>]) {
    for ((f, ri), zi) in m.iter().zip(r).zip(z.iter_mut()) {
        *zi = f.solve(ri);
    }
}

/// Solves the LQ problem `p` (conventions of [`super::lq`]) by block-Jacobi PCG on the
/// Schur complement S λ = γ (see the module docs), starting from λ = 0, then recovers
/// z = −H⁻¹(g + Gᵀλ). Returns x_0..x_T, u_0..u_T, the costates λ_0..λ_T (same sign as
/// [`super::lq::solve_with`]; vectors of R¹², R⁴, R¹² in the units of the LQ data,
/// T + 1 each) and the run's [`PcgStats`]. A truncated run (not
/// `converged`) still returns its iterate; its x need not satisfy the dynamics exactly.
pub fn solve_pcg<const NX: usize, const NU: usize>(p: &LqProblem<NX, NU>, opts: &PcgOptions) -> Result<(LqSolution<NX, NU>, PcgStats), PcgError> {
    let t = p.dynamics.len();
    if p.costs.len() != t + 1 {
        return Err(PcgError::ShapeMismatch { costs: p.costs.len(), dynamics: t });
    }
    if !(opts.tol >= 0.0) {
        return Err(PcgError::InvalidTolerance { tol: opts.tol });
    }
    check_finite(p)?;
    let n = t + 1;
    let nz = NX + NU;
    let e_t = DMatrix::<f64>::from_fn(nz, NX, |r, k| if r == k { 1.0 } else { 0.0 }); // Eᵀ

    // Factor the stage Hessians; assemble the blocks of S and γ.
    let mut chol_h = Vec::with_capacity(n);
    for (i, c) in p.costs.iter().enumerate() {
        let h = MatZZ::from_fn(nz, nz, |r, k| match (r < NX, k < NX) {
            (true, true) => c.h_xx[(r, k)],
            (false, true) => c.h_ux[(r - NX, k)],
            (true, false) => c.h_ux[(k - NX, r)],
            (false, false) => c.h_uu[(r - NX, k - NX)],
        });
        let h = (&h + h.transpose()) * 0.5;
        chol_h.push(Cholesky::<f64, Dyn>::new(h).ok_or(PcgError::HessianNotPositiveDefinite { stage: i })?);
    }
    let mut diag = vec![SMatrix::<f64, NX, NX>::zeros(); n];
    let mut off = vec![SMatrix::<f64, NX, NX>::zeros(); t];
    let mut gamma = vec![SVector::<f64, NX>::zeros(); n];
    gamma[0] = p.x_init;
    for i in 0..n {
        let f = &chol_h[i];
        let c = &p.costs[i];
        let w = f.solve(&stack(&c.g_x, &c.g_u));
        diag[i] += top_block::<NX>(&f.solve(&e_t));
        gamma[i] += top::<NX>(&w);
        if i < t {
            let d = d_mat(p, i);
            let pdt = f.solve(&d.transpose()); // P_i D_iᵀ ((NX + NU) × NX)
            diag[i + 1] += top_block::<NX>(&(&d * &pdt));
            off[i] = -top_block::<NX>(&pdt);
            gamma[i + 1] += p.dynamics[i].c - top::<NX>(&(&d * &w));
        }
    }
    let mut precond = Vec::with_capacity(n);
    for (k, s) in diag.iter_mut().enumerate() {
        *s = (*s + s.transpose()) * 0.5;
        precond.push(Cholesky::new(*s).ok_or(PcgError::SchurBlockNotPositiveDefinite { block: k })?);
    }

    // PCG on S λ = γ from λ = 0. All loop vectors are allocated here.
    let mut lambda = vec![SVector::<f64, NX>::zeros(); n];
    let gnorm = norm(&gamma);
    let (iterations, relative_residual) = if gnorm == 0.0 {
        (0, 0.0)
    } else {
        let mut r = gamma.clone();
        let mut z = vec![SVector::<f64, NX>::zeros(); n];
        let mut q = vec![SVector::<f64, NX>::zeros(); n];
        precondition(&precond, &r, &mut z);
        let mut dir = z.clone();
        let mut rz = dot(&r, &z);
        let mut iters = 0;
        loop {
            let mut breakdown = false;
            while iters < opts.max_iters && norm(&r) > opts.tol * gnorm {
                apply_s(&diag, &off, &dir, &mut q);
                let pq = dot(&dir, &q);
                if !(pq > 0.0 && pq.is_finite() && rz.is_finite()) {
                    breakdown = true; // p = 0 or loss of positivity in floating point
                    break;
                }
                let alpha = rz / pq;
                for k in 0..n {
                    lambda[k] += dir[k] * alpha;
                    r[k] -= q[k] * alpha;
                }
                precondition(&precond, &r, &mut z);
                let beta = dot(&r, &z) / rz;
                rz *= beta;
                for k in 0..n {
                    dir[k] = z[k] + dir[k] * beta;
                }
                iters += 1;
            }
            // True residual of the current λ (replaces the recursive one).
            apply_s(&diag, &off, &lambda, &mut q);
            for k in 0..n {
                r[k] = gamma[k] - q[k];
            }
            let rel = norm(&r) / gnorm;
            if rel <= opts.tol || iters >= opts.max_iters || breakdown {
                break (iters, rel);
            }
            // Recursive residual reached tol but the true one did not: restart from it.
            precondition(&precond, &r, &mut z);
            dir.copy_from_slice(&z);
            rz = dot(&r, &z);
        }
    };

    // Primal recovery z_i = −P_i (g_i + (Gᵀλ)_i).
    let mut x = Vec::with_capacity(n);
    let mut u = Vec::with_capacity(n);
    for i in 0..n {
        let c = &p.costs[i];
        let mut rhs = stack(&(c.g_x - lambda[i]), &c.g_u);
        if i < t {
            rhs += d_mat(p, i).tr_mul(&lambda[i + 1]);
        }
        let zi = -chol_h[i].solve(&rhs);
        x.push(top::<NX>(&zi));
        u.push(SVector::<f64, NU>::from_fn(|r, _| zi[NX + r]));
    }
    let converged = relative_residual <= opts.tol;
    Ok((LqSolution { x, u, lambda }, PcgStats { iterations, relative_residual, converged }))
}

#[cfg(test)]
mod tests {
    use nalgebra::{DMatrix, DVector};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::super::lq::{dense_kkt_solve, factorize, solve_with, Regularisation};
    use super::*;

    use super::super::lq::tests::{random_problem, rel};
    use crate::mpc::quadrotor::dims::{LqProblem, MatXX, NU, NX, VecU, VecX};

    const NZ: usize = NX + NU;

    fn flat<const D: usize>(v: &[SVector<f64, D>]) -> Vec<f64> {
        v.iter().flat_map(|x| x.iter().cloned()).collect()
    }


    #[test]
    fn pcg_with_enough_iterations_equals_riccati() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for t in [1, 3, 10] {
            let mut needed = Vec::new();
            for _ in 0..5 {
                let p: LqProblem = random_problem(&mut rng, t);
                let reference = solve_with(&factorize(&p, Regularisation::default()).unwrap(), &p);
                let (s, st) = solve_pcg(&p, &PcgOptions { max_iters: 200, tol: 1e-14 }).unwrap();
                assert!(st.relative_residual <= 1e-10, "T={t}: residual {:e}", st.relative_residual);
                let r = &reference;
                for (name, a, b) in [("x", flat(&s.x), flat(&r.x)), ("u", flat(&s.u), flat(&r.u)), ("λ", flat(&s.lambda), flat(&r.lambda))] {
                    assert!(rel(&a, &b) <= 1e-8, "T={t}: {name} rel err {:e} ({st:?})", rel(&a, &b));
                }
                // Iterations to the default tolerance 1e-10 (measured, printed with --nocapture).
                let (_, st10) = solve_pcg(&p, &PcgOptions { max_iters: 1000, tol: 1e-10 }).unwrap();
                assert!(st10.converged);
                needed.push(st10.iterations);
            }
            eprintln!("T={t}: PCG iterations to reach 1e-10: {needed:?} (Schur dimension {})", (t + 1) * NX);
        }
    }

    /// γ and S from their definitions, densely: S = G H⁻¹ Gᵀ, γ = −b − G H⁻¹ g.
    fn dense_schur(p: &LqProblem) -> (DMatrix<f64>, DVector<f64>) {
        let t = p.dynamics.len();
        let (nz, nc) = ((t + 1) * NZ, (t + 1) * NX);
        let mut h = DMatrix::<f64>::zeros(nz, nz);
        let mut g = DVector::<f64>::zeros(nz);
        for (i, c) in p.costs.iter().enumerate() {
            let o = i * NZ;
            h.view_mut((o, o), (NX, NX)).copy_from(&c.h_xx);
            h.view_mut((o + NX, o), (NU, NX)).copy_from(&c.h_ux);
            h.view_mut((o, o + NX), (NX, NU)).copy_from(&c.h_ux.transpose());
            h.view_mut((o + NX, o + NX), (NU, NU)).copy_from(&c.h_uu);
            g.rows_mut(o, NZ).copy_from(&stack(&c.g_x, &c.g_u));
        }
        let mut gm = DMatrix::<f64>::zeros(nc, nz);
        let mut b = DVector::<f64>::zeros(nc);
        gm.view_mut((0, 0), (NX, NX)).copy_from(&(-MatXX::identity()));
        b.rows_mut(0, NX).copy_from(&(-p.x_init));
        for (i, d) in p.dynamics.iter().enumerate() {
            let r = (i + 1) * NX;
            gm.view_mut((r, i * NZ), (NX, NX)).copy_from(&d.a);
            gm.view_mut((r, i * NZ + NX), (NX, NU)).copy_from(&d.b);
            gm.view_mut((r, (i + 1) * NZ), (NX, NX)).copy_from(&(-MatXX::identity()));
            b.rows_mut(r, NX).copy_from(&(-d.c));
        }
        let hinv = h.lu().try_inverse().unwrap();
        let s = &gm * &hinv * gm.transpose();
        let gamma = -b - &gm * &hinv * g;
        (s, gamma)
    }

    #[test]
    fn pcg_reports_its_residual_when_truncated() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let p: LqProblem = random_problem(&mut rng, 10);
        let (s_dense, gamma) = dense_schur(&p);
        // The dense definitions are consistent with the KKT oracle's costates.
        let lam_kkt = DVector::from_vec(flat(&dense_kkt_solve(&p).lambda));
        assert!((&gamma - &s_dense * &lam_kkt).norm() <= 1e-9 * gamma.norm());
        let residual = |l: &[VecX]| (&gamma - &s_dense * DVector::from_vec(flat(l))).norm() / gamma.norm();

        let (s2, st2) = solve_pcg(&p, &PcgOptions { max_iters: 2, tol: 1e-10 }).unwrap();
        assert!(!st2.converged);
        assert_eq!(st2.iterations, 2);
        let indep = residual(&s2.lambda);
        assert!((st2.relative_residual - indep).abs() <= 1e-9 * indep, "reported {:e} vs dense {indep:e}", st2.relative_residual);

        let (s200, st200) = solve_pcg(&p, &PcgOptions { max_iters: 200, tol: 1e-10 }).unwrap();
        assert!(st200.converged);
        let indep200 = residual(&s200.lambda);
        assert!((st200.relative_residual - indep200).abs() <= 1e-12, "{:e} vs {indep200:e}", st200.relative_residual);
        assert!(st2.relative_residual > st200.relative_residual * 1e3, "{st2:?} vs {st200:?}");

        let (s20, st20) = solve_pcg(&p, &PcgOptions::default()).unwrap(); // the paper's budget
        assert!((st20.relative_residual - residual(&s20.lambda)).abs() <= 1e-9 * st20.relative_residual);
        eprintln!("T=10, 20 iterations: {st20:?}; 2 iterations: {st2:?}");
    }

    #[test]
    fn pcg_rejects_indefinite_or_nan_stage_hessians() {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let p: LqProblem = random_problem(&mut rng, 3);
        let o = PcgOptions::default();
        assert!(solve_pcg(&p, &o).is_ok());
        let err = |edit: &dyn Fn(&mut LqProblem)| {
            let mut q = p.clone();
            edit(&mut q);
            solve_pcg(&q, &o).unwrap_err()
        };
        let (nan, inf) = (f64::NAN, f64::INFINITY);
        assert_eq!(err(&|q| q.costs[1].h_xx[(5, 5)] = -1e3), PcgError::HessianNotPositiveDefinite { stage: 1 });
        assert_eq!(err(&|q| q.costs[3].h_uu[(2, 2)] = -1e3), PcgError::HessianNotPositiveDefinite { stage: 3 });
        assert!(matches!(err(&|q| q.costs[2].h_ux[(0, 4)] = nan), PcgError::NonFinite { stage: 2, .. }));
        assert!(matches!(err(&|q| q.costs[0].g_u[1] = inf), PcgError::NonFinite { stage: 0, .. }));
        assert!(matches!(err(&|q| q.dynamics[1].a[(3, 3)] = nan), PcgError::NonFinite { stage: 1, .. }));
        assert!(matches!(err(&|q| { q.costs.pop(); }), PcgError::ShapeMismatch { .. }));
        assert!(matches!(solve_pcg(&p, &PcgOptions { tol: nan, ..o }), Err(PcgError::InvalidTolerance { .. })));
    }

    #[test]
    fn zero_right_hand_side_gives_zero_duals() {
        let mut rng = ChaCha8Rng::seed_from_u64(14);
        let mut p: LqProblem = random_problem(&mut rng, 4);
        p.x_init = VecX::zeros();
        p.costs.iter_mut().for_each(|c| (c.g_x, c.g_u) = (VecX::zeros(), VecU::zeros()));
        p.dynamics.iter_mut().for_each(|d| d.c = VecX::zeros());
        let (s, st) = solve_pcg(&p, &PcgOptions::default()).unwrap();
        assert_eq!(st, PcgStats { iterations: 0, relative_residual: 0.0, converged: true });
        assert!(s.lambda.iter().chain(&s.x).all(|v| v.norm() == 0.0) && s.u.iter().all(|v| v.norm() == 0.0));
    }
}
