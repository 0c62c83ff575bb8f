//! The LQ subproblem of one SQP iteration and its exact solve by a Riccati recursion,
//! plus the adjoint (IFT) solve that reuses the factorisation.
//!
//! Problem, stages i = 0..T with z_i = [x_i; u_i] (x ∈ R¹², u ∈ R⁴; here x and u are the
//! tangent-chart perturbations of the SQP iterate):
//! ```text
//! min  Σ_{i=0}^{T} ½ z_iᵀ H_i z_i + g_iᵀ z_i
//! s.t. x_{i+1} = A_i x_i + B_i u_i + c_i   (i = 0..T−1),   x_0 = x_init
//! ```
//! The last stage keeps its input u_T (it only meets its own cost), as in SPEC §5.
//!
//! Riccati recursion (backward, V_T from stage T alone; for i < T with the value
//! function ½ xᵀV_{i+1}x + v_{i+1}ᵀx of the next stage):
//! ```text
//! Q_xx = H_xx + AᵀVA   Q_ux = H_ux + BᵀVA   Q_uu = H_uu + BᵀVB
//! q_x  = g_x + Aᵀ(Vc + v)                   q_u  = g_u + Bᵀ(Vc + v)
//! K = −Q_uu⁻¹Q_ux   k = −Q_uu⁻¹q_u   V_i = Q_xx + Q_uxᵀK   v_i = q_x + Q_uxᵀk
//! ```
//! and forward u_i = K_i x_i + k_i, x_{i+1} = A x + B u + c. The costate of the dynamics
//! constraint into stage i is λ_i = V_i x_i + v_i (λ_0: the multiplier of x_0 = x_init).
//!
//! KKT and IFT: with η = (z, λ) the solution satisfies the linear KKT system K η = r(θ),
//! K symmetric (H blocks and the constraint Jacobian), r = (−g, −c, x_init) in the
//! constraint sign convention of [`dense_kkt_solve`]. For a loss ℓ(z*), the IFT gives
//! dℓ = η̂ᵀ(dr − dK η*) with η̂ = K⁻¹ ∂ℓ/∂η. η̂ is the solution of the same LQ with
//! g := −∂ℓ/∂z, c := 0, x_init := 0, i.e. one more pass of the *same* factorisation
//! (K_i, V_i, the Cholesky factors of Q_uu are reused; only k, v change). Hence
//! ```text
//! ∂ℓ/∂g_i = −ẑ_i,   ∂ℓ/∂H_i = −ẑ_i z_iᵀ (use its symmetric part),
//! ∂ℓ/∂x_init = −λ̂_0,   ∂ℓ/∂c_i = −λ̂_{i+1},
//! ∂ℓ/∂A_i = −(λ̂_{i+1} x_iᵀ + λ_{i+1} x̂_iᵀ),   ∂ℓ/∂B_i = −(λ̂_{i+1} u_iᵀ + λ_{i+1} ûᵢᵀ)
//! ```
//! (signs fixed by the test against finite differences).

use nalgebra::{Cholesky, SMatrix, SVector};

/// State (tangent) dimension.
pub const NX: usize = 12;
/// Input dimension.
pub const NU: usize = 4;

pub type VecX = SVector<f64, NX>;
pub type VecU = SVector<f64, NU>;
pub type MatXX = SMatrix<f64, NX, NX>;
pub type MatXU = SMatrix<f64, NX, NU>;
pub type MatUX = SMatrix<f64, NU, NX>;
pub type MatUU = SMatrix<f64, NU, NU>;

/// Cost of one stage: ½ [x;u]ᵀ [[H_xx, H_uxᵀ],[H_ux, H_uu]] [x;u] + g_xᵀx + g_uᵀu.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StageCost {
    pub h_xx: MatXX,
    pub h_ux: MatUX,
    pub h_uu: MatUU,
    pub g_x: VecX,
    pub g_u: VecU,
}

impl StageCost {
    /// All zeros.
    pub fn zeros() -> Self {
        Self { h_xx: MatXX::zeros(), h_ux: MatUX::zeros(), h_uu: MatUU::zeros(), g_x: VecX::zeros(), g_u: VecU::zeros() }
    }
}

/// Linear dynamics of one transition: x⁺ = A x + B u + c.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StageDynamics {
    pub a: MatXX,
    pub b: MatXU,
    pub c: VecX,
}

/// An LQ problem over stages 0..=T (`costs.len() == T + 1`, `dynamics.len() == T`).
#[derive(Clone, Debug, PartialEq)]
pub struct LqProblem {
    pub costs: Vec<StageCost>,
    pub dynamics: Vec<StageDynamics>,
    pub x_init: VecX,
}

/// Solution of an LQ problem: trajectory and costates.
#[derive(Clone, Debug, PartialEq)]
pub struct LqSolution {
    /// x_0..x_T.
    pub x: Vec<VecX>,
    /// u_0..u_T.
    pub u: Vec<VecU>,
    /// λ_0..λ_T, λ_i = V_i x_i + v_i.
    pub lambda: Vec<VecX>,
}

/// The Riccati factorisation of an LQ problem's KKT matrix: everything that does not
/// depend on g, c or x_init.
#[derive(Clone, Debug)]
pub struct RiccatiFactor {
    /// Feedback gains K_0..K_T.
    pub gain: Vec<MatUX>,
    /// Value Hessians V_0..V_T.
    pub value: Vec<MatXX>,
    /// Cholesky factors of Q_uu per stage.
    chol: Vec<Cholesky<f64, nalgebra::Const<NU>>>,
    /// Q_ux per stage (needed to propagate v in a re-solve).
    q_ux: Vec<MatUX>,
    /// Stages whose Q_uu needed the regularisation μI to be positive definite.
    pub regularised_stages: usize,
}

/// Failure of the factorisation.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum LqError {
    /// Q_uu stayed indefinite even after regularisation, or the data are not finite.
    #[error("Riccati step {stage}: Q_uu is not positive definite even with μ = {mu:e}")]
    NotPositiveDefinite { stage: usize, mu: f64 },
}

/// Regularisation policy: when Q_uu is not positive definite, add μI with μ growing
/// from `mu0` by ×10 up to `mu_max`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Regularisation {
    pub mu0: f64,
    pub mu_max: f64,
}

impl Default for Regularisation {
    fn default() -> Self {
        Self { mu0: 1e-8, mu_max: 1e4 }
    }
}

/// True when A has the block pattern of the plant's chart Jacobian (3×3 blocks over
/// [p, v, θ, ω]): [[I, sI, X₁, 0], [0, I, X₂, 0], [0, 0, R, Y], [0, 0, 0, W]]. The Riccati
/// products then skip the zero blocks (about a third of the dense work); any other A takes
/// the dense path.
fn has_plant_structure(a: &MatXX) -> bool {
    let zero = |r: usize, c: usize| a.fixed_view::<3, 3>(3 * r, 3 * c).iter().all(|x| *x == 0.0);
    let eye = |r: usize, c: usize| a.fixed_view::<3, 3>(3 * r, 3 * c) == nalgebra::Matrix3::identity();
    let s = a[(0, 3)];
    let scaled_eye = a.fixed_view::<3, 3>(0, 3) == nalgebra::Matrix3::identity() * s;
    eye(0, 0)
        && eye(1, 1)
        && scaled_eye
        && [(1, 0), (2, 0), (2, 1), (3, 0), (3, 1), (3, 2), (0, 3), (1, 3)].iter().all(|&(r, c)| zero(r, c))
}

/// V A for A with the plant's block pattern (see [`has_plant_structure`]).
fn plant_mul_right(v: &MatXX, a: &MatXX) -> MatXX {
    let vs = v.as_slice(); // column-major: V[r, c] = vs[12 c + r]
    let col = |c: usize| &vs[NX * c..NX * (c + 1)];
    let mut out = MatXX::zeros();
    let os = out.as_mut_slice();
    let s = a[(0, 3)];
    for j in 0..3 {
        // p and v columns.
        os[NX * j..NX * (j + 1)].copy_from_slice(col(j));
        let (pj, vj) = (col(j), col(3 + j));
        for r in 0..NX {
            os[NX * (3 + j) + r] = s * pj[r] + vj[r];
        }
        // θ columns: Σ_k V[:, k] A[k, 6+j] over k in p, v, θ; ω columns over k in θ, ω.
        for (out_col, rows) in [(6 + j, 0..9), (9 + j, 6..12)] {
            for k in rows {
                let w = a[(k, out_col)];
                if w != 0.0 {
                    let ck = col(k);
                    for r in 0..NX {
                        os[NX * out_col + r] += w * ck[r];
                    }
                }
            }
        }
    }
    out
}

/// Aᵀ M for A with the plant's block pattern: each column of M through the structured Aᵀ.
fn plant_mul_left_t(a: &MatXX, m: &MatXX) -> MatXX {
    let s = a[(0, 3)];
    let mut out = MatXX::zeros();
    for j in 0..NX {
        let mc = m.column(j);
        let mut oc = VecX::zeros();
        for i in 0..3 {
            oc[i] = mc[i];
            oc[3 + i] = s * mc[i] + mc[3 + i];
            oc[6 + i] = (0..9).map(|k| a[(k, 6 + i)] * mc[k]).sum();
            oc[9 + i] = (6..12).map(|k| a[(k, 9 + i)] * mc[k]).sum();
        }
        out.set_column(j, &oc);
    }
    out
}

fn sym(m: &MatXX) -> MatXX {
    (m + m.transpose()) * 0.5
}

/// Backward Riccati pass: the factorisation of the KKT matrix.
pub fn factorize(p: &LqProblem, reg: Regularisation) -> Result<RiccatiFactor, LqError> {
    let t = p.dynamics.len();
    assert_eq!(p.costs.len(), t + 1, "LqProblem: costs must have one more stage than dynamics");
    let mut gain = vec![MatUX::zeros(); t + 1];
    let mut value = vec![MatXX::zeros(); t + 1];
    let mut q_ux_all = vec![MatUX::zeros(); t + 1];
    let mut chol = Vec::with_capacity(t + 1);
    let mut regularised = 0;
    for i in (0..=t).rev() {
        let c = &p.costs[i];
        let (q_xx, q_ux, q_uu) = if i == t {
            (c.h_xx, c.h_ux, c.h_uu)
        } else {
            let d = &p.dynamics[i];
            let v = &value[i + 1];
            let (va, atva) = if has_plant_structure(&d.a) {
                let va = plant_mul_right(v, &d.a);
                let atva = plant_mul_left_t(&d.a, &va);
                (va, atva)
            } else {
                let va = v * d.a;
                (va, d.a.transpose() * va)
            };
            (c.h_xx + atva, c.h_ux + d.b.transpose() * va, c.h_uu + d.b.transpose() * v * d.b)
        };
        let q_uu = (q_uu + q_uu.transpose()) * 0.5;
        let (f, was_reg) = cholesky_regularised(&q_uu, reg).ok_or(LqError::NotPositiveDefinite { stage: i, mu: reg.mu_max })?;
        regularised += was_reg as usize;
        let k = -f.solve(&q_ux);
        value[i] = sym(&(q_xx + q_ux.transpose() * k));
        gain[i] = k;
        q_ux_all[i] = q_ux;
        chol.push(f);
    }
    chol.reverse();
    Ok(RiccatiFactor { gain, value, chol, q_ux: q_ux_all, regularised_stages: regularised })
}

fn cholesky_regularised(m: &MatUU, reg: Regularisation) -> Option<(Cholesky<f64, nalgebra::Const<NU>>, bool)> {
    if m.iter().any(|v| !v.is_finite()) {
        return None;
    }
    if let Some(c) = Cholesky::new(*m) {
        return Some((c, false));
    }
    let mut mu = reg.mu0;
    while mu <= reg.mu_max {
        if let Some(c) = Cholesky::new(m + MatUU::identity() * mu) {
            return Some((c, true));
        }
        mu *= 10.0;
    }
    None
}

/// Solves the LQ problem with a factorisation of its KKT matrix (from [`factorize`] on
/// the same H, A, B; g, c and x_init may differ from the factorised problem's).
pub fn solve_with(f: &RiccatiFactor, p: &LqProblem) -> LqSolution {
    solve_rhs(f, &p.dynamics, |i| (p.costs[i].g_x, p.costs[i].g_u), true, &p.x_init)
}

/// The adjoint solution η̂ = K⁻¹ ∂ℓ/∂η of `p` (the solution of [`adjoint_problem`]) from
/// the factorisation `f`, without building the adjoint problem.
pub fn solve_adjoint(f: &RiccatiFactor, p: &LqProblem, dl_dx: &[VecX], dl_du: &[VecU]) -> LqSolution {
    solve_rhs(f, &p.dynamics, |i| (-dl_dx[i], -dl_du[i]), false, &VecX::zeros())
}

/// Backward affine pass and forward rollout for linear terms `g(i)`, the defects c_i of
/// `dynamics` (or zero when `with_defects` is false) and the initial state `x_init`.
fn solve_rhs(
    f: &RiccatiFactor,
    dynamics: &[StageDynamics],
    g: impl Fn(usize) -> (VecX, VecU),
    with_defects: bool,
    x_init: &VecX,
) -> LqSolution {
    let t = dynamics.len();
    let defect = |i: usize| if with_defects { dynamics[i].c } else { VecX::zeros() };
    // Backward: affine terms k_i, v_i.
    let mut k_ff = vec![VecU::zeros(); t + 1];
    let mut v = vec![VecX::zeros(); t + 1];
    for i in (0..=t).rev() {
        let (g_x, g_u) = g(i);
        let (q_x, q_u) = if i == t {
            (g_x, g_u)
        } else {
            let d = &dynamics[i];
            let w = f.value[i + 1] * defect(i) + v[i + 1];
            (g_x + d.a.transpose() * w, g_u + d.b.transpose() * w)
        };
        let k = -f.chol[i].solve(&q_u);
        v[i] = q_x + f.q_ux[i].transpose() * k;
        k_ff[i] = k;
    }
    // Forward.
    let mut x = vec![VecX::zeros(); t + 1];
    let mut u = vec![VecU::zeros(); t + 1];
    let mut lambda = vec![VecX::zeros(); t + 1];
    x[0] = *x_init;
    for i in 0..=t {
        u[i] = f.gain[i] * x[i] + k_ff[i];
        lambda[i] = f.value[i] * x[i] + v[i];
        if i < t {
            let d = &dynamics[i];
            x[i + 1] = d.a * x[i] + d.b * u[i] + defect(i);
        }
    }
    LqSolution { x, u, lambda }
}

/// Gradients of a loss ℓ(z*) with respect to the LQ data, from the IFT.
#[derive(Clone, Debug)]
pub struct LqGradients {
    /// ∂ℓ/∂H_i as the pair (∂ℓ/∂H_xx, ∂ℓ/∂H_ux, ∂ℓ/∂H_uu) of a *symmetric* parameterisation
    /// (the full 16×16 gradient −ẑ zᵀ symmetrised).
    pub h_xx: Vec<MatXX>,
    pub h_ux: Vec<MatUX>,
    pub h_uu: Vec<MatUU>,
    /// ∂ℓ/∂g_x,i and ∂ℓ/∂g_u,i.
    pub g_x: Vec<VecX>,
    pub g_u: Vec<VecU>,
    /// ∂ℓ/∂A_i, ∂ℓ/∂B_i, ∂ℓ/∂c_i.
    pub a: Vec<MatXX>,
    pub b: Vec<MatXU>,
    pub c: Vec<VecX>,
    /// ∂ℓ/∂x_init.
    pub x_init: VecX,
    /// The adjoint solution η̂ (for callers that chain further).
    pub adjoint: LqSolution,
}

/// The adjoint LQ problem of `p` for a loss with `dl_dx[i] = ∂ℓ/∂x_i*`, `dl_du[i] = ∂ℓ/∂u_i*`:
/// same H, A, B; g := −∂ℓ/∂z; c := 0; x_init := 0. Its solution is η̂ = K⁻¹ ∂ℓ/∂η.
pub fn adjoint_problem(p: &LqProblem, dl_dx: &[VecX], dl_du: &[VecU]) -> LqProblem {
    LqProblem {
        costs: p
            .costs
            .iter()
            .enumerate()
            .map(|(i, c)| StageCost { g_x: -dl_dx[i], g_u: -dl_du[i], ..*c })
            .collect(),
        dynamics: p.dynamics.iter().map(|d| StageDynamics { c: VecX::zeros(), ..*d }).collect(),
        x_init: VecX::zeros(),
    }
}

/// IFT backward of the LQ solve: `dl_dx[i] = ∂ℓ/∂x_i*`, `dl_du[i] = ∂ℓ/∂u_i*`; reuses
/// the factorisation `f` of `p` and its solution `sol`.
pub fn backward(f: &RiccatiFactor, p: &LqProblem, sol: &LqSolution, dl_dx: &[VecX], dl_du: &[VecU]) -> LqGradients {
    gradients_from_adjoint(p, sol, solve_adjoint(f, p, dl_dx, dl_du))
}

/// The IFT gradients from the solution `sol` and the adjoint solution `adj` (however
/// the adjoint problem was solved: Riccati or PCG).
pub fn gradients_from_adjoint(p: &LqProblem, sol: &LqSolution, adj: LqSolution) -> LqGradients {
    let t = p.dynamics.len();
    let mut h_xx = Vec::with_capacity(t + 1);
    let mut h_ux = Vec::with_capacity(t + 1);
    let mut h_uu = Vec::with_capacity(t + 1);
    for i in 0..=t {
        let (x, u, xh, uh) = (&sol.x[i], &sol.u[i], &adj.x[i], &adj.u[i]);
        // ∂ℓ/∂H = −½(ẑ zᵀ + z ẑᵀ) for a symmetric H; the ux block appears twice in H.
        h_xx.push(-(xh * x.transpose() + x * xh.transpose()) * 0.5);
        h_ux.push(-(uh * x.transpose() + u * xh.transpose()));
        h_uu.push(-(uh * u.transpose() + u * uh.transpose()) * 0.5);
    }
    let mut a = Vec::with_capacity(t);
    let mut b = Vec::with_capacity(t);
    let mut c = Vec::with_capacity(t);
    for i in 0..t {
        let (lh, l) = (&adj.lambda[i + 1], &sol.lambda[i + 1]);
        a.push(-(lh * sol.x[i].transpose() + l * adj.x[i].transpose()));
        b.push(-(lh * sol.u[i].transpose() + l * adj.u[i].transpose()));
        c.push(-lh);
    }
    LqGradients {
        h_xx,
        h_ux,
        h_uu,
        g_x: adj.x.iter().map(|v| -v).collect(),
        g_u: adj.u.iter().map(|v| -v).collect(),
        a,
        b,
        c,
        x_init: -adj.lambda[0],
        adjoint: adj,
    }
}

/// Independent oracle: builds the full KKT matrix of `p` with nalgebra and solves it
/// densely (LU). Returns the same [`LqSolution`] layout (costates with the sign of
/// [`solve_with`]). Used by the tests only; O((T·16)³).
pub fn dense_kkt_solve(p: &LqProblem) -> LqSolution {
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
    let eye = MatXX::identity();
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
    let x = (0..=t).map(|i| VecX::from_iterator(eta.rows(zx(i), NX).iter().cloned())).collect();
    let u = (0..=t).map(|i| VecU::from_iterator(eta.rows(zu(i), NU).iter().cloned())).collect();
    // Stationarity in x_i: H z + g + A_iᵀν_{i+1} − ν_i = 0, so ν_i = ∂(cost-to-go)/∂x_i = λ_i.
    let lambda = (0..=t).map(|j| VecX::from_iterator(eta.rows(row(j), NX).iter().cloned())).collect();
    LqSolution { x, u, lambda }
}

#[cfg(test)]
pub(crate) mod tests;
