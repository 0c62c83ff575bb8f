//! The dense KKT oracle of an LQ problem, independent of the Riccati recursion.

use nalgebra::{SMatrix, SVector};

use super::{LqProblem, LqSolution};

/// Independent oracle: builds the full KKT matrix of `p` with nalgebra and solves it
/// densely (LU). Returns the same [`LqSolution`] layout (costates with the sign of
/// [`super::solve_with`]). Used by the tests only; O((T·16)³).
pub fn dense_kkt_solve<const NX: usize, const NU: usize>(p: &LqProblem<NX, NU>) -> LqSolution<NX, NU> {
    use nalgebra::{DMatrix, DVector};
    let t = p.dynamics.len();
    let nz = (t + 1) * (NX + NU);
    let nc = (t + 1) * NX; // x_0 = x_init, then T dynamics rows
    let n = nz + nc;
    let mut k = DMatrix::<f64>::zeros(n, n);
    let mut r = DVector::<f64>::zeros(n);
    let zx = |i: usize| i * (NX + NU);
    let zu = |i: usize| i * (NX + NU) + NX;
    for (i, c) in p.costs.iter().enumerate() {
        k.view_mut((zx(i), zx(i)), (NX, NX)).copy_from(&c.h_xx);
        k.view_mut((zu(i), zx(i)), (NU, NX)).copy_from(&c.h_ux);
        k.view_mut((zx(i), zu(i)), (NX, NU)).copy_from(&c.h_ux.transpose());
        k.view_mut((zu(i), zu(i)), (NU, NU)).copy_from(&c.h_uu);
        r.rows_mut(zx(i), NX).copy_from(&(-c.g_x));
        r.rows_mut(zu(i), NU).copy_from(&(-c.g_u));
    }
    // Constraint rows (multiplier ν_j): row block 0: −x_0 = −x_init; block i+1:
    // A_i x_i + B_i u_i − x_{i+1} = −c_i. With L = cost + Σ ν_jᵀ(G z − b) the costate
    // convention of the Riccati solve is λ_j = ν_j.
    let row = |j: usize| nz + j * NX;
    let eye = SMatrix::<f64, NX, NX>::identity();
    k.view_mut((row(0), zx(0)), (NX, NX)).copy_from(&(-eye));
    r.rows_mut(row(0), NX).copy_from(&(-p.x_init));
    for (i, d) in p.dynamics.iter().enumerate() {
        let rj = row(i + 1);
        k.view_mut((rj, zx(i)), (NX, NX)).copy_from(&d.a);
        k.view_mut((rj, zu(i)), (NX, NU)).copy_from(&d.b);
        k.view_mut((rj, zx(i + 1)), (NX, NX)).copy_from(&(-eye));
        r.rows_mut(rj, NX).copy_from(&(-d.c));
    }
    // Symmetric: constraint columns = transpose of the rows.
    let g = k.view((nz, 0), (nc, nz)).into_owned();
    k.view_mut((0, nz), (nz, nc)).copy_from(&g.transpose());
    let eta = k.lu().solve(&r).expect("dense KKT matrix is singular");
    let x = (0..=t).map(|i| SVector::<f64, NX>::from_iterator(eta.rows(zx(i), NX).iter().cloned())).collect();
    let u = (0..=t).map(|i| SVector::<f64, NU>::from_iterator(eta.rows(zu(i), NU).iter().cloned())).collect();
    // Stationarity in x_i: H z + g + A_iᵀν_{i+1} − ν_i = 0, so ν_i = ∂(cost-to-go)/∂x_i = λ_i.
    let lambda = (0..=t).map(|j| SVector::<f64, NX>::from_iterator(eta.rows(row(j), NX).iter().cloned())).collect();
    LqSolution { x, u, lambda }
}
