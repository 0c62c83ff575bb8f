//! The LQ subproblem of one SQP iteration and its exact solve by a Riccati recursion,
//! plus the adjoint (IFT) solve that reuses the factorisation.
//!
//! Problem, stages i = 0..T with z_i = [x_i; u_i] (x ∈ R^NX, u ∈ R^NU, any dimensions; here x and u
//! are the tangent-chart perturbations of the SQP iterate):
//! ```text
//! min  Σ_{i=0}^{T} ½ z_iᵀ H_i z_i + g_iᵀ z_i
//! s.t. x_{i+1} = A_i x_i + B_i u_i + c_i   (i = 0..T−1),   x_0 = x_init
//! ```
//! The last stage keeps its input u_T (it only meets its own cost), as in the MPC of docs/design.md.
//!
//! Riccati recursion (backward, V_T from stage T alone; for i < T with the value
//! function ½ xᵀV_{i+1}x + v_{i+1}ᵀx of the next stage):
//! ```text
//! Q_xx = H_xx + AᵀVA   Q_ux = H_ux + BᵀVA   Q_uu = H_uu + BᵀVB
//! q_x  = g_x + Aᵀ(Vc + v)                   q_u  = g_u + Bᵀ(Vc + v)
//! K = −Q_uu⁻¹Q_ux   k = −Q_uu⁻¹q_u   V_i = Q_xx + Q_uxᵀK   v_i = q_x + Q_uxᵀk = q_x + Kᵀq_u
//! ```
//! (computed with Q_uu = LLᵀ, Y = L⁻¹Q_ux: K = −L⁻ᵀY, Q_uxᵀK = −YᵀY; the factorisation
//! keeps K_i and L_i per stage).
//! and forward u_i = K_i x_i + k_i, x_{i+1} = A x + B u + c. The costate of the dynamics
//! constraint into stage i is λ_i = V_i x_i + v_i (λ_0: the multiplier of x_0 = x_init).
//!
//! KKT and IFT: with η = (z, λ) the solution satisfies the linear KKT system K η = r(θ),
//! K symmetric (H blocks and the constraint Jacobian), r = (−g, −c, x_init) in the
//! constraint sign convention of [`dense_kkt_solve`]. For a loss ℓ(z*), the IFT gives
//! dℓ = η̂ᵀ(dr − dK η*) with η̂ = K⁻¹ ∂ℓ/∂η. η̂ is the solution of the same LQ with
//! g := −∂ℓ/∂z, c := 0, x_init := 0, i.e. one more pass of the *same* factorisation
//! (K_i and the Cholesky factors of Q_uu are reused; only k, v change). Hence
//! ```text
//! ∂ℓ/∂g_i = −ẑ_i,   ∂ℓ/∂H_i = −ẑ_i z_iᵀ (use its symmetric part),
//! ∂ℓ/∂x_init = −λ̂_0,   ∂ℓ/∂c_i = −λ̂_{i+1},
//! ∂ℓ/∂A_i = −(λ̂_{i+1} x_iᵀ + λ_{i+1} x̂_iᵀ),   ∂ℓ/∂B_i = −(λ̂_{i+1} u_iᵀ + λ_{i+1} ûᵢᵀ)
//! ```
//! (signs fixed by the test against finite differences).

use nalgebra::{SMatrix, SVector};

mod lanes;
pub use lanes::{LANES, LaneSolve, LaneSolveBuffers, factorize_lanes, factorize_lanes_reusing, factorize_solve_lanes};
mod response;
pub use response::{StageResponse, first_input_response_into};
mod dense;
pub use dense::dense_kkt_solve;

/// Cost of one stage: ½ \[x;u\]ᵀ [[H_xx, H_uxᵀ],[H_ux, H_uu]] \[x;u\] + g_xᵀx + g_uᵀu.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StageCost<const NX: usize, const NU: usize> {
    pub h_xx: SMatrix<f64, NX, NX>,
    pub h_ux: SMatrix<f64, NU, NX>,
    pub h_uu: SMatrix<f64, NU, NU>,
    pub g_x: SVector<f64, NX>,
    pub g_u: SVector<f64, NU>,
}

impl<const NX: usize, const NU: usize> StageCost<NX, NU> {
    /// All zeros.
    pub fn zeros() -> Self {
        Self { h_xx: SMatrix::<f64, NX, NX>::zeros(), h_ux: SMatrix::<f64, NU, NX>::zeros(), h_uu: SMatrix::<f64, NU, NU>::zeros(), g_x: SVector::<f64, NX>::zeros(), g_u: SVector::<f64, NU>::zeros() }
    }
}

/// Linear dynamics of one transition: x⁺ = A x + B u + c.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StageDynamics<const NX: usize, const NU: usize> {
    pub a: SMatrix<f64, NX, NX>,
    pub b: SMatrix<f64, NX, NU>,
    pub c: SVector<f64, NX>,
}

/// An LQ problem over stages 0..=T (`costs.len() == T + 1`, `dynamics.len() == T`).
#[derive(Clone, Debug, PartialEq)]
pub struct LqProblem<const NX: usize, const NU: usize> {
    pub costs: Vec<StageCost<NX, NU>>,
    pub dynamics: Vec<StageDynamics<NX, NU>>,
    pub x_init: SVector<f64, NX>,
}

/// Solution of an LQ problem: trajectory and costates.
#[derive(Clone, Debug, PartialEq)]
pub struct LqSolution<const NX: usize, const NU: usize> {
    /// x_0..x_T.
    pub x: Vec<SVector<f64, NX>>,
    /// u_0..u_T.
    pub u: Vec<SVector<f64, NU>>,
    /// λ_0..λ_T, λ_i = V_i x_i + v_i.
    pub lambda: Vec<SVector<f64, NX>>,
}

/// One stage of a [`RiccatiFactor`].
#[derive(Clone, Copy, Debug)]
pub struct RiccatiStage<const NX: usize, const NU: usize> {
    /// Feedback gain K_i.
    pub gain: SMatrix<f64, NU, NX>,
    /// Cholesky factor of Q_uu.
    chol: Chol<NU>,
}

/// The Riccati factorisation of an LQ problem's KKT matrix: everything that does not
/// depend on g, c or x_init. The value Hessians V_i are not kept (they are a third of the
/// memory of a batch of solutions): a re-solve needs only K_i and Q_uu per stage, its
/// costates come from the stationarity in x and its defects from a shift of the state
/// (see [`solve_with`]).
#[derive(Clone, Debug)]
pub struct RiccatiFactor<const NX: usize, const NU: usize> {
    /// Stages 0..=T (one allocation for the whole factorisation).
    pub stages: Vec<RiccatiStage<NX, NU>>,
    /// Stages whose Q_uu needed the regularisation μI to be positive definite.
    pub regularised_stages: usize,
}

impl<const NX: usize, const NU: usize> RiccatiFactor<NX, NU> {
    /// The feedback gain K_i.
    pub fn gain(&self, i: usize) -> &SMatrix<f64, NU, NX> {
        &self.stages[i].gain
    }

    /// Q_uu,i⁻¹ b with stage i's (regularised) Q_uu, from its Cholesky factor.
    pub fn solve_uu(&self, i: usize, b: &SVector<f64, NU>) -> SVector<f64, NU> {
        self.stages[i].chol.solve(b)
    }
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

/// The Cholesky factor L (lower triangular, Q_uu = L Lᵀ) of a 4×4 Q_uu, with the
/// reciprocals of its diagonal so that the triangular solves multiply instead of divide.
#[derive(Clone, Copy, Debug)]
struct Chol<const NU: usize> {
    l: [[f64; NU]; NU], // l[r][c], r ≥ c
    inv_diag: [f64; NU],
}

// The triangular recursions read clearest with explicit indices.
#[allow(clippy::needless_range_loop)]
impl<const NU: usize> Chol<NU> {
    /// The factor of `m` (its lower triangle is read), or None if a pivot is not positive
    /// (or not a number).
    fn new(m: &SMatrix<f64, NU, NU>) -> Option<Self> {
        let mut l = [[0.0; NU]; NU];
        let mut inv_diag = [0.0; NU];
        for j in 0..NU {
            let mut d = m[(j, j)];
            for k in 0..j {
                d -= l[j][k] * l[j][k];
            }
            if d.is_nan() || d <= 0.0 {
                return None;
            }
            let d = d.sqrt();
            l[j][j] = d;
            inv_diag[j] = 1.0 / d;
            for i in j + 1..NU {
                let mut s = m[(i, j)];
                for k in 0..j {
                    s -= l[i][k] * l[j][k];
                }
                l[i][j] = s * inv_diag[j];
            }
        }
        Some(Self { l, inv_diag })
    }

    /// L⁻¹ b (forward substitution).
    fn solve_lower(&self, b: &[f64; NU]) -> [f64; NU] {
        let mut y = [0.0; NU];
        for i in 0..NU {
            let mut s = b[i];
            for k in 0..i {
                s -= self.l[i][k] * y[k];
            }
            y[i] = s * self.inv_diag[i];
        }
        y
    }

    /// L⁻ᵀ y (back substitution).
    fn solve_upper(&self, y: &[f64; NU]) -> [f64; NU] {
        let mut x = [0.0; NU];
        for i in (0..NU).rev() {
            let mut s = y[i];
            for k in i + 1..NU {
                s -= self.l[k][i] * x[k];
            }
            x[i] = s * self.inv_diag[i];
        }
        x
    }

    /// Q_uu⁻¹ b.
    fn solve(&self, b: &SVector<f64, NU>) -> SVector<f64, NU> {
        SVector::<f64, NU>::from(self.solve_upper(&self.solve_lower(&b.data.0[0])))
    }
}

/// The exact nonzeros of a 12×N matrix S, column by column. The plant's chart Jacobians
/// are block-sparse (A: 54 of 144 entries nonzero, B: 9 of 48, see [`crate::quadrotor`]),
/// so the Riccati products that skip the zeros save most of the dense work; any other
/// matrix goes through the same code (a dense one keeps all its entries).
struct SparseCols<const NX: usize, const N: usize> {
    len: [u8; N],
    rows: [[u8; NX]; N],
    vals: [[f64; NX]; N],
}

impl<const NX: usize, const N: usize> SparseCols<NX, N> {
    fn new(m: &SMatrix<f64, NX, N>) -> Self {
        let mut out = Self { len: [0; N], rows: [[0; NX]; N], vals: [[0.0; NX]; N] };
        for (c, col) in m.data.0.iter().enumerate() {
            // Branch-free compaction: every entry is written at the next free slot, which
            // only advances past a nonzero.
            let mut n = 0;
            for (r, &v) in col.iter().enumerate() {
                out.rows[c][n] = r as u8;
                out.vals[c][n] = v;
                n += (v != 0.0) as usize;
            }
            out.len[c] = n as u8;
        }
        out
    }

    /// The nonzeros (row, value) of column c.
    fn col(&self, c: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let n = self.len[c] as usize;
        self.rows[c][..n].iter().zip(&self.vals[c][..n]).map(|(&r, &v)| (r as usize, v))
    }

    /// M S for a 12×12 M: column c is Σ_k S[k, c] M[:, k].
    fn right_mul(&self, m: &SMatrix<f64, NX, NX>) -> SMatrix<f64, NX, N> {
        let mc = &m.data.0;
        let mut out = SMatrix::<f64, NX, N>::zeros();
        for (c, oc) in out.data.0.iter_mut().enumerate() {
            for (k, s) in self.col(c) {
                for (o, v) in oc.iter_mut().zip(&mc[k]) {
                    *o += s * v;
                }
            }
        }
        out
    }

    /// Sᵀ M for a 12×K M: entry (r, c) is Σ_k S[k, r] M[k, c].
    fn tr_mul<const K: usize>(&self, m: &SMatrix<f64, NX, K>) -> SMatrix<f64, N, K> {
        let mut out = SMatrix::<f64, N, K>::zeros();
        for (oc, mc) in out.data.0.iter_mut().zip(&m.data.0) {
            for (r, o) in oc.iter_mut().enumerate() {
                *o = self.col(r).map(|(k, s)| s * mc[k]).sum();
            }
        }
        out
    }
}

/// The largest |entry| of the reduced gradient ∂J/∂u at the LQ subproblem's zero step (its
/// KKT residual there): with λ_T = g_x,T and λ_i = g_x,i + A_iᵀλ_{i+1}, the entries of
/// g_u,i + B_iᵀλ_{i+1} (and of g_u,T). The products skip the exact zeros, in the order the
/// lanes repeat ([`factorize_solve_lanes`]).
pub fn reduced_gradient_norm<const NX: usize, const NU: usize>(lq: &LqProblem<NX, NU>) -> f64 {
    let t = lq.dynamics.len();
    let mut lambda = lq.costs[t].g_x;
    let mut worst = lq.costs[t].g_u.amax();
    for i in (0..t).rev() {
        let d = &lq.dynamics[i];
        let gu = lq.costs[i].g_u + tr_mul_nonzeros(&d.b, &lambda);
        worst = worst.max(gu.amax());
        lambda = lq.costs[i].g_x + tr_mul_nonzeros(&d.a, &lambda);
    }
    worst
}

/// Sᵀ v for a 12×N S: entry c is Σ_k S[k, c] v_k over S's nonzeros in k order, a sum
/// from −0 as `Iterator::sum`'s ([`solve_states`]'s order, which the lanes repeat).
fn tr_mul_nonzeros<const NX: usize, const N: usize>(s: &SMatrix<f64, NX, N>, v: &SVector<f64, NX>) -> SVector<f64, N> {
    SVector::from(s.data.0.map(|col| col.iter().zip(v.iter()).map(|(a, x)| if *a != 0.0 { a * x } else { -0.0 }).sum()))
}

/// S x = Σ_c x_c S[:, c] over S's nonzeros, column by column from +0.
fn mul_nonzeros<const NX: usize, const N: usize>(s: &SMatrix<f64, NX, N>, x: &SVector<f64, N>) -> SVector<f64, NX> {
    let mut out = SVector::<f64, NX>::zeros();
    for (col, xc) in s.data.0.iter().zip(x.iter()) {
        for (o, a) in out.iter_mut().zip(col) {
            if *a != 0.0 {
                *o += a * xc;
            }
        }
    }
    out
}

/// Kᵀ q for a gain K: entry c is Σ_r K[r, c] q_r, a sum from −0.
fn gain_tr_mul<const NX: usize, const NU: usize>(k: &SMatrix<f64, NU, NX>, q: &SVector<f64, NU>) -> SVector<f64, NX> {
    SVector::<f64, NX>::from(k.data.0.map(|col| (0..NU).map(|r| col[r] * q[r]).sum()))
}

/// K x = Σ_c x_c K[:, c], column by column from +0.
fn gain_mul<const NX: usize, const NU: usize>(k: &SMatrix<f64, NU, NX>, x: &SVector<f64, NX>) -> SVector<f64, NU> {
    let mut out = SVector::<f64, NU>::zeros();
    for (col, xc) in k.data.0.iter().zip(x.iter()) {
        for r in 0..NU {
            out[r] += col[r] * xc;
        }
    }
    out
}

/// Backward Riccati pass: the factorisation of the KKT matrix.
///
/// Per stage, with Q_uu = L Lᵀ and Y = L⁻¹ Q_ux: K = −L⁻ᵀ Y and Q_uxᵀ K = −Yᵀ Y, so
/// V_i = Q_xx − YᵀY is symmetric by construction (only Q_xx is symmetrised).
pub fn factorize<const NX: usize, const NU: usize>(p: &LqProblem<NX, NU>, reg: Regularisation) -> Result<RiccatiFactor<NX, NU>, LqError> {
    let t = p.dynamics.len();
    assert_eq!(p.costs.len(), t + 1, "LqProblem: costs must have one more stage than dynamics");
    let zero_stage = RiccatiStage { gain: SMatrix::<f64, NU, NX>::zeros(), chol: Chol { l: [[0.0; NU]; NU], inv_diag: [0.0; NU] } };
    let mut stages = vec![zero_stage; t + 1];
    let mut regularised = 0;
    // V_{i+1} while stage i is factorised (V_T comes from stage T alone).
    let mut value = SMatrix::<f64, NX, NX>::zeros();
    for i in (0..=t).rev() {
        let c = &p.costs[i];
        let (q_xx, q_ux, q_uu) = if i == t {
            (c.h_xx, c.h_ux, c.h_uu)
        } else {
            let d = &p.dynamics[i];
            let (a, b) = (SparseCols::new(&d.a), SparseCols::new(&d.b));
            let va = a.right_mul(&value);
            let vb = b.right_mul(&value);
            // AᵀVA = (VA)ᵀA (V symmetric): a right product again, on contiguous columns.
            (c.h_xx + a.right_mul(&va.transpose()), c.h_ux + b.tr_mul(&va), c.h_uu + b.tr_mul(&vb))
        };
        let q_uu = (q_uu + q_uu.transpose()) * 0.5;
        let (chol, was_reg) = cholesky_regularised(&q_uu, reg).ok_or(LqError::NotPositiveDefinite { stage: i, mu: reg.mu_max })?;
        regularised += was_reg as usize;
        let stage = &mut stages[i];
        // Y = L⁻¹ Q_ux and K = −L⁻ᵀ Y, column by column.
        let mut y = SMatrix::<f64, NU, NX>::zeros();
        for ((yc, kc), qc) in y.data.0.iter_mut().zip(stage.gain.data.0.iter_mut()).zip(&q_ux.data.0) {
            *yc = chol.solve_lower(qc);
            *kc = chol.solve_upper(yc).map(|v| -v);
        }
        stage.chol = chol;
        // V_i = sym(Q_xx) − YᵀY (upper triangle, mirrored).
        let (qx, ys, vs) = (&q_xx.data.0, &y.data.0, &mut value.data.0);
        for col in 0..NX {
            for row in 0..=col {
                let yty: f64 = (0..NU).map(|k| ys[row][k] * ys[col][k]).sum();
                let v = 0.5 * (qx[col][row] + qx[row][col]) - yty;
                vs[col][row] = v;
                vs[row][col] = v;
            }
        }
    }
    Ok(RiccatiFactor { stages, regularised_stages: regularised })
}

fn cholesky_regularised<const NU: usize>(m: &SMatrix<f64, NU, NU>, reg: Regularisation) -> Option<(Chol<NU>, bool)> {
    if m.iter().any(|v| !v.is_finite()) {
        return None;
    }
    if let Some(c) = Chol::new(m) {
        return Some((c, false));
    }
    let mut mu = reg.mu0;
    while mu <= reg.mu_max {
        if let Some(c) = Chol::new(&(m + SMatrix::<f64, NU, NU>::identity() * mu)) {
            return Some((c, true));
        }
        mu *= 10.0;
    }
    None
}

/// Solves the LQ problem with a factorisation of its KKT matrix (from [`factorize`] on
/// the same H, A, B; g, c and x_init may differ from the factorised problem's).
pub fn solve_with<const NX: usize, const NU: usize>(f: &RiccatiFactor<NX, NU>, p: &LqProblem<NX, NU>) -> LqSolution<NX, NU> {
    let mut sol = solve_states(f, p);
    sol.lambda = costates(p, &sol.x, &sol.u, |i| p.costs[i].g_x);
    sol
}

/// [`solve_with`] without the costates: x and u only, `lambda` empty ([`costates`] forms
/// it later if needed).
///
/// Defects are removed by a shift of the state: with d_0 = 0, d_{i+1} = A_i d_i + c_i and
/// x = x̃ + d, x̃ follows x̃_{i+1} = A x̃ + B u (x̃_0 = x_init) and meets the gradients
/// g_x + H_xx d, g_u + H_ux d.
pub fn solve_states<const NX: usize, const NU: usize>(f: &RiccatiFactor<NX, NU>, p: &LqProblem<NX, NU>) -> LqSolution<NX, NU> {
    if p.dynamics.iter().all(|d| d.c.iter().all(|v| *v == 0.0)) {
        return solve_rhs::<NX, NU, true>(f, p, |i| (p.costs[i].g_x, p.costs[i].g_u), &p.x_init, false);
    }
    let t = p.dynamics.len();
    let mut shift = Vec::with_capacity(t + 1);
    shift.push(SVector::<f64, NX>::zeros());
    for (i, d) in p.dynamics.iter().enumerate() {
        shift.push(d.a * shift[i] + d.c);
    }
    let g_shifted = |i: usize| {
        let c = &p.costs[i];
        (c.g_x + c.h_xx * shift[i], c.g_u + c.h_ux * shift[i])
    };
    let mut sol = solve_rhs::<NX, NU, true>(f, p, g_shifted, &p.x_init, false);
    for (x, d) in sol.x.iter_mut().zip(&shift) {
        *x += d;
    }
    sol
}

/// The adjoint solution η̂ = K⁻¹ ∂ℓ/∂η of `p` (the solution of [`adjoint_problem`]) from
/// the factorisation `f`, without building the adjoint problem.
pub fn solve_adjoint<const NX: usize, const NU: usize>(f: &RiccatiFactor<NX, NU>, p: &LqProblem<NX, NU>, dl_dx: &[SVector<f64, NX>], dl_du: &[SVector<f64, NU>]) -> LqSolution<NX, NU> {
    solve_rhs::<NX, NU, false>(f, p, |i| (-dl_dx[i], -dl_du[i]), &SVector::<f64, NX>::zeros(), true)
}

/// [`solve_adjoint`] for a loss on the inputs only (∂ℓ/∂x = 0). Without `costates` the
/// returned `lambda` is empty (saves a pass when only x̂, û are needed).
pub fn solve_adjoint_inputs<const NX: usize, const NU: usize>(f: &RiccatiFactor<NX, NU>, p: &LqProblem<NX, NU>, dl_du: &[SVector<f64, NU>], costates: bool) -> LqSolution<NX, NU> {
    solve_rhs::<NX, NU, false>(f, p, |i| (SVector::<f64, NX>::zeros(), -dl_du[i]), &SVector::<f64, NX>::zeros(), costates)
}

/// The costates λ_0..λ_T of `p` at its solution (x, u) (with the linear terms `g_x(i)`),
/// from the stationarity in x: λ_T = H_xx x_T + H_uxᵀu_T + g_x,T and
/// λ_i = H_xx x_i + H_uxᵀu_i + g_x,i + A_iᵀλ_{i+1} (equal to V_i x_i + v_i).
pub fn costates<const NX: usize, const NU: usize>(p: &LqProblem<NX, NU>, x: &[SVector<f64, NX>], u: &[SVector<f64, NU>], g_x: impl Fn(usize) -> SVector<f64, NX>) -> Vec<SVector<f64, NX>> {
    let t = p.dynamics.len();
    let mut lambda = vec![SVector::<f64, NX>::zeros(); t + 1];
    for i in (0..=t).rev() {
        let c = &p.costs[i];
        let mut l = c.h_xx * x[i] + c.h_ux.tr_mul(&u[i]) + g_x(i);
        if i < t {
            l += p.dynamics[i].a.tr_mul(&lambda[i + 1]);
        }
        lambda[i] = l;
    }
    lambda
}

/// Backward affine pass and forward rollout of the defect-free LQ problem with the H, A, B
/// of `p`, linear terms `g(i)` and the initial state `x_init`; the costates only with
/// `costates` (otherwise `lambda` is empty). With `NONZEROS` (the state solve) the products
/// with A, B and K skip A's and B's exact zeros and every sum runs in a fixed order, which
/// the lanes' solve ([`factorize_solve_lanes`]) repeats bit for bit; without (the adjoint
/// solves, which no lane repeats) they are nalgebra's, whose vectorised sums are faster.
fn solve_rhs<const NX: usize, const NU: usize, const NONZEROS: bool>(f: &RiccatiFactor<NX, NU>, p: &LqProblem<NX, NU>, g: impl Fn(usize) -> (SVector<f64, NX>, SVector<f64, NU>), x_init: &SVector<f64, NX>, costates_too: bool) -> LqSolution<NX, NU> {
    let dynamics = &p.dynamics;
    let t = dynamics.len();
    let st = &f.stages;
    // Backward: the affine terms k_i (kept in `u` until the forward pass turns them into
    // u_i = K_i x_i + k_i) and v_i.
    let mut u = vec![SVector::<f64, NU>::zeros(); t + 1];
    let mut v_next = SVector::<f64, NX>::zeros();
    // While everything from stage i on has zero data, k_i = 0 and v_i = 0 (an adjoint for a
    // loss on u_0 only has a single nonzero right-hand side).
    let mut zero_tail = true;
    for i in (0..=t).rev() {
        let (g_x, g_u) = g(i);
        let zero = |v: &[f64]| v.iter().all(|x| *x == 0.0);
        zero_tail = zero_tail && zero(g_x.as_slice()) && zero(g_u.as_slice());
        if zero_tail {
            continue;
        }
        let (q_x, q_u) = if i == t {
            (g_x, g_u)
        } else {
            let d = &dynamics[i];
            if NONZEROS {
                (g_x + tr_mul_nonzeros(&d.a, &v_next), g_u + tr_mul_nonzeros(&d.b, &v_next))
            } else {
                (g_x + d.a.tr_mul(&v_next), g_u + d.b.tr_mul(&v_next))
            }
        };
        // v = q_x + Q_uxᵀ k = q_x + Kᵀ q_u (K = −Q_uu⁻¹Q_ux, k = −Q_uu⁻¹q_u).
        v_next = q_x + if NONZEROS { gain_tr_mul(&st[i].gain, &q_u) } else { st[i].gain.tr_mul(&q_u) };
        u[i] = -st[i].chol.solve(&q_u);
    }
    // Forward.
    let mut x = Vec::with_capacity(t + 1);
    x.push(*x_init);
    for i in 0..=t {
        let xi = x[i];
        u[i] += if NONZEROS { gain_mul(&st[i].gain, &xi) } else { st[i].gain * xi };
        if i < t {
            let d = &dynamics[i];
            x.push(if NONZEROS { mul_nonzeros(&d.a, &xi) + mul_nonzeros(&d.b, &u[i]) } else { d.a * xi + d.b * u[i] });
        }
    }
    let lambda = if costates_too { costates(p, &x, &u, |i| g(i).0) } else { Vec::new() };
    LqSolution { x, u, lambda }
}

/// Gradients of a loss ℓ(z*) with respect to the LQ data, from the IFT.
#[derive(Clone, Debug)]
pub struct LqGradients<const NX: usize, const NU: usize> {
    /// ∂ℓ/∂H_i as the pair (∂ℓ/∂H_xx, ∂ℓ/∂H_ux, ∂ℓ/∂H_uu) of a *symmetric* parameterisation
    /// (the full 16×16 gradient −ẑ zᵀ symmetrised).
    pub h_xx: Vec<SMatrix<f64, NX, NX>>,
    pub h_ux: Vec<SMatrix<f64, NU, NX>>,
    pub h_uu: Vec<SMatrix<f64, NU, NU>>,
    /// ∂ℓ/∂g_x,i and ∂ℓ/∂g_u,i.
    pub g_x: Vec<SVector<f64, NX>>,
    pub g_u: Vec<SVector<f64, NU>>,
    /// ∂ℓ/∂A_i, ∂ℓ/∂B_i, ∂ℓ/∂c_i.
    pub a: Vec<SMatrix<f64, NX, NX>>,
    pub b: Vec<SMatrix<f64, NX, NU>>,
    pub c: Vec<SVector<f64, NX>>,
    /// ∂ℓ/∂x_init.
    pub x_init: SVector<f64, NX>,
    /// The adjoint solution η̂ (for callers that chain further).
    pub adjoint: LqSolution<NX, NU>,
}

/// The adjoint LQ problem of `p` for a loss with `dl_dx[i] = ∂ℓ/∂x_i*`, `dl_du[i] = ∂ℓ/∂u_i*`:
/// same H, A, B; g := −∂ℓ/∂z; c := 0; x_init := 0. Its solution is η̂ = K⁻¹ ∂ℓ/∂η.
pub fn adjoint_problem<const NX: usize, const NU: usize>(p: &LqProblem<NX, NU>, dl_dx: &[SVector<f64, NX>], dl_du: &[SVector<f64, NU>]) -> LqProblem<NX, NU> {
    LqProblem {
        costs: p
            .costs
            .iter()
            .enumerate()
            .map(|(i, c)| StageCost { g_x: -dl_dx[i], g_u: -dl_du[i], ..*c })
            .collect(),
        dynamics: p.dynamics.iter().map(|d| StageDynamics { c: SVector::<f64, NX>::zeros(), ..*d }).collect(),
        x_init: SVector::<f64, NX>::zeros(),
    }
}

/// IFT backward of the LQ solve: `dl_dx[i] = ∂ℓ/∂x_i*`, `dl_du[i] = ∂ℓ/∂u_i*`; reuses
/// the factorisation `f` of `p` and its solution `sol`.
pub fn backward<const NX: usize, const NU: usize>(f: &RiccatiFactor<NX, NU>, p: &LqProblem<NX, NU>, sol: &LqSolution<NX, NU>, dl_dx: &[SVector<f64, NX>], dl_du: &[SVector<f64, NU>]) -> LqGradients<NX, NU> {
    gradients_from_adjoint(p, sol, solve_adjoint(f, p, dl_dx, dl_du))
}

/// The IFT gradients from the solution `sol` and the adjoint solution `adj` (however
/// the adjoint problem was solved: Riccati or PCG).
pub fn gradients_from_adjoint<const NX: usize, const NU: usize>(p: &LqProblem<NX, NU>, sol: &LqSolution<NX, NU>, adj: LqSolution<NX, NU>) -> LqGradients<NX, NU> {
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

#[cfg(test)]
pub(crate) mod tests;
