//! [`factorize`](super::factorize) of [`LANES`] LQ problems at once, structure of arrays:
//! every scalar of the recursion becomes a vector of one value per problem, so the
//! products run in the CPU's vector lanes (four f64 with AVX2, selected at run time; two
//! with the baseline SSE2) instead of one problem at a time.
//!
//! Each lane performs the scalar code's operations in the scalar code's order (the sparse
//! products over the union of the lanes' nonzero patterns: an added term 0·v is ±0 and
//! leaves every sum unchanged), no multiply-add is fused, and the Cholesky factor of
//! Q_uu with its regularisation is the scalar one per lane. The factor of each lane is
//! therefore bit for bit the one [`factorize`](super::factorize) returns for that problem
//! (tested), whichever instruction set ran.

use super::response::{StageResponse, first_input_response_into};
use nalgebra::{SMatrix, SVector};

mod kernel;
use kernel::{LaneChol, LaneCols, V, ZERO, gather, mul_add, scatter};

use super::{Chol, LqError, LqProblem, LqSolution, Regularisation, RiccatiFactor, RiccatiStage, cholesky_regularised, reduced_gradient_norm, solve_states};

/// Problems per call of [`factorize_lanes`].
pub const LANES: usize = 4;

/// [`factorize`](super::factorize) of up to [`LANES`] problems of one horizon, each
/// result bit for bit the scalar one. A problem whose Q_uu stays indefinite gets its
/// error without disturbing the other lanes.
pub fn factorize_lanes<const NX: usize, const NU: usize>(problems: &[&LqProblem<NX, NU>], reg: Regularisation) -> Vec<Result<RiccatiFactor<NX, NU>, LqError>> {
    factorize_lanes_reusing(problems, reg, &mut [])
}

/// [`factorize_lanes`] that builds problem l's stages in `spare[l]`'s allocation where
/// there is one (taken; the values do not matter): a batch recycles the stages of the
/// factorisations it has done with (the batched solve's lean solutions, [`crate::mpc::solve_batch`]).
pub fn factorize_lanes_reusing<const NX: usize, const NU: usize>(problems: &[&LqProblem<NX, NU>], reg: Regularisation, spare: &mut [Vec<RiccatiStage<NX, NU>>]) -> Vec<Result<RiccatiFactor<NX, NU>, LqError>> {
    factorize_lanes_with(problems, reg, spare, &mut LaneSolveBuffers::default(), false).0
}

/// The lanes' stage data that the forward pass of [`factorize_solve_lanes`] reads again.
#[derive(Clone, Copy)]
struct LaneStage<const NX: usize, const NU: usize> {
    a: LaneCols<NX, NX>,
    b: LaneCols<NX, NU>,
    /// K_i, `gain[c][r]` = entry (r, c).
    gain: [[V; NU]; NX],
    /// k_i = −Q_uu⁻¹ q_u.
    k: [V; NU],
}

/// The per-stage buffers of [`factorize_solve_lanes`] reused from
/// one call to the next.
#[derive(Default)]
pub struct LaneSolveBuffers<const NX: usize, const NU: usize> {
    stages: Vec<LaneStage<NX, NU>>,
    /// Stage 0's Cholesky factors (the response's U_0).
    chol0: Option<LaneChol<NU>>,
}

// The response's recursions read clearest with explicit indices, as the scalar code's.
#[allow(clippy::needless_range_loop)]
impl<const NX: usize, const NU: usize> LaneSolveBuffers<NX, NU> {
    /// [`first_input_response_into`] of every lane from the last call's stages (horizon
    /// `t`), written into `out[l]` for the live lanes: the same operations in the same
    /// order per lane, the products with A and B over the lanes' union pattern (an added
    /// 0·v is ±0 and leaves these sums from +0 unchanged). Rows are (X_i; U_i), one entry
    /// per direction j. Returns per lane whether every entry is finite (where one is not,
    /// a product the scalar code forms and the lanes skip could differ: 0·∞).
    fn responses(&self, t: usize, out: &mut [Vec<StageResponse<NX, NU>>]) -> [bool; LANES] {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked above); the function only needs that feature.
            return unsafe { self.responses_avx2(t, out) };
        }
        self.responses_generic::<false>(t, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn responses_avx2(&self, t: usize, out: &mut [Vec<StageResponse<NX, NU>>]) -> [bool; LANES] {
        self.responses_generic::<true>(t, out)
    }

    /// The body of [`Self::responses`] (inlined into each instruction-set variant).
    #[inline(always)]
    fn responses_generic<const AVX: bool>(&self, t: usize, out: &mut [Vec<StageResponse<NX, NU>>]) -> [bool; LANES] {
        let lc = self.chol0.as_ref().expect("responses follow a solve");
        // U_0 = Q_uu,0⁻¹ column by column, as the scalar −Q_uu⁻¹(−e_j) (−e_j's zeros are −0).
        // (X_i; U_i) in the lanes, X and U apart.
        let mut cur_x = [[ZERO; NU]; NX];
        let mut cur_u = [[ZERO; NU]; NU];
        for j in 0..NU {
            let mut e = [[-0.0; LANES]; NU];
            e[j] = [-1.0; LANES];
            let col = lc.solve_upper(&lc.solve_lower(&e));
            for r in 0..NU {
                cur_u[r][j] = col[r].map(|v| -v);
            }
        }
        for o in out.iter_mut() {
            o.clear();
            o.resize(t + 1, StageResponse::ZERO);
        }
        let n = out.len().min(LANES);
        // The sum of every entry: finite where they all are (short of an overflow, which
        // only sends the lane to the scalar code).
        let mut sum = ZERO;
        // Where the short group's spare lanes go.
        let mut spare = [StageResponse::<NX, NU>::ZERO; LANES];
        for i in 0..=t {
            for row in cur_x.iter().chain(&cur_u) {
                for v in row {
                    for l in 0..LANES {
                        sum[l] += v[l];
                    }
                }
            }
            {
                let mut dst = spare.iter_mut();
                let mut live = out[..n].iter_mut().map(|o| &mut o[i]);
                let mut targets: [&mut StageResponse<NX, NU>; LANES] = std::array::from_fn(|_| live.next().unwrap_or_else(|| dst.next().expect("LANES spare rows")));
                scatter::<AVX, NU, NX>(&cur_x, targets.each_mut().map(|t| &mut t.x));
                scatter::<AVX, NU, NU>(&cur_u, targets.each_mut().map(|t| &mut t.u));
            }
            if i == t {
                break;
            }
            // X_{i+1} = A_i X_i + B_i U_i (A's columns, then B's), U_{i+1} = K_{i+1} X_{i+1}.
            let (st, next) = (&self.stages[i], &self.stages[i + 1]);
            let mut x = [[ZERO; NU]; NX];
            for c in 0..NX {
                for (k, s) in st.a.col(c) {
                    for j in 0..NU {
                        mul_add(&mut x[k][j], s, &cur_x[c][j]);
                    }
                }
            }
            for c in 0..NU {
                for (k, s) in st.b.col(c) {
                    for j in 0..NU {
                        mul_add(&mut x[k][j], s, &cur_u[c][j]);
                    }
                }
            }
            for r in 0..NU {
                for j in 0..NU {
                    let mut acc = ZERO;
                    for c in 0..NX {
                        mul_add(&mut acc, &next.gain[c][r], &x[c][j]);
                    }
                    cur_u[r][j] = acc;
                }
            }
            cur_x = x;
        }
        sum.map(f64::is_finite)
    }
}

/// One problem's result of [`factorize_solve_lanes`].
#[derive(Debug)]
pub struct LaneSolve<const NX: usize, const NU: usize> {
    /// Its factorisation and [`solve_states`](super::solve_states) with it.
    pub first: Result<(RiccatiFactor<NX, NU>, LqSolution<NX, NU>), LqError>,
    /// Its [`reduced_gradient_norm`](super::reduced_gradient_norm) (also when the
    /// factorisation failed).
    pub kkt_residual: f64,
}

/// [`factorize_lanes_reusing`] and, per problem, its KKT residual and its
/// [`solve_states`](super::solve_states) with its factor: the residual's pass and the
/// affine backward pass run in the lanes beside the factorisation, and the forward rollout
/// after it, all with the scalar code's operations in its order (the sparse products over
/// the lanes' union pattern, as the factorisation's). Each result is therefore bit for
/// bit the scalar one (tested). A lane with defects (c_i ≠ 0), or whose lane results are
/// not finite, gets the scalar code's instead (the union pattern could carry a NaN into a
/// product the scalar code skips).
///
/// With `responses` (one buffer per problem), the lanes also form each problem's
/// [`first_input_response_into`] in its buffer after the rollout, bit for bit the scalar
/// one too (a lane whose response is not finite gets the scalar one; a failed lane's
/// buffer holds no meaning).
pub fn factorize_solve_lanes<const NX: usize, const NU: usize>(
    problems: &[&LqProblem<NX, NU>],
    reg: Regularisation,
    spare: &mut [Vec<RiccatiStage<NX, NU>>],
    buffers: &mut LaneSolveBuffers<NX, NU>,
    mut responses: Option<&mut [Vec<StageResponse<NX, NU>>]>,
) -> Vec<LaneSolve<NX, NU>> {
    if let Some(r) = &responses {
        assert!(r.len() >= problems.len(), "factorize_solve_lanes: one response buffer per problem");
    }
    let (factors, solutions, residuals) = factorize_lanes_with(problems, reg, spare, buffers, true);
    let responses_finite = match responses.as_deref_mut() {
        Some(r) => buffers.responses(problems[0].dynamics.len(), &mut r[..problems.len()]),
        None => [true; LANES],
    };
    factors
        .into_iter()
        .zip(solutions)
        .zip(residuals)
        .zip(problems)
        .enumerate()
        .map(|(l, (((f, sol), r), p))| {
            let first = f.map(|f| {
                let finite = sol.x.iter().all(|x| x.iter().all(|v| v.is_finite())) && sol.u.iter().all(|u| u.iter().all(|v| v.is_finite()));
                let defect_free = p.dynamics.iter().all(|d| d.c.iter().all(|v| *v == 0.0));
                let sol = if finite && defect_free { sol } else { solve_states(&f, p) };
                if let Some(out) = responses.as_deref_mut().map(|r| &mut r[l])
                    && !responses_finite[l]
                {
                    first_input_response_into(&f, p, out);
                }
                (f, sol)
            });
            LaneSolve { first, kkt_residual: if r.is_finite() { r } else { reduced_gradient_norm(p) } }
        })
        .collect()
}

/// The factorisations of [`factorize_lanes_reusing`] and, with `solve`, the lanes'
/// defect-free solutions and KKT residuals (empty otherwise).
fn factorize_lanes_with<const NX: usize, const NU: usize>(
    problems: &[&LqProblem<NX, NU>],
    reg: Regularisation,
    spare: &mut [Vec<RiccatiStage<NX, NU>>],
    buffers: &mut LaneSolveBuffers<NX, NU>,
    solve: bool,
) -> LaneResults<NX, NU> {
    assert!(!problems.is_empty() && problems.len() <= LANES, "factorize_lanes: 1 to {LANES} problems");
    let t = problems[0].dynamics.len();
    for p in problems {
        assert_eq!(p.dynamics.len(), t, "factorize_lanes: every problem needs the same horizon");
        assert_eq!(p.costs.len(), t + 1, "LqProblem: costs must have one more stage than dynamics");
    }
    // Short groups repeat their last problem in the spare lanes (results dropped).
    let lanes: [&LqProblem<NX, NU>; LANES] = std::array::from_fn(|l| problems[l.min(problems.len() - 1)]);
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked above); the function only needs that feature.
        return unsafe { factorize_avx2(&lanes, problems.len(), t, reg, spare, buffers, solve) };
    }
    factorize_generic::<NX, NU, false>(&lanes, problems.len(), t, reg, spare, buffers, solve)
}

type LaneResults<const NX: usize, const NU: usize> = (Vec<Result<RiccatiFactor<NX, NU>, LqError>>, Vec<LqSolution<NX, NU>>, Vec<f64>);

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn factorize_avx2<const NX: usize, const NU: usize>(
    lanes: &[&LqProblem<NX, NU>; LANES],
    n: usize,
    t: usize,
    reg: Regularisation,
    spare: &mut [Vec<RiccatiStage<NX, NU>>],
    buffers: &mut LaneSolveBuffers<NX, NU>,
    solve: bool,
) -> LaneResults<NX, NU> {
    factorize_generic::<NX, NU, true>(lanes, n, t, reg, spare, buffers, solve)
}

/// The body of [`factorize_lanes`] for `n` ≤ [`LANES`] live lanes (inlined into each
/// instruction-set variant).
// The recursion reads clearest with explicit indices, as the scalar code's.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn factorize_generic<const NX: usize, const NU: usize, const AVX: bool>(
    lanes: &[&LqProblem<NX, NU>; LANES],
    n: usize,
    t: usize,
    reg: Regularisation,
    spare: &mut [Vec<RiccatiStage<NX, NU>>],
    buffers: &mut LaneSolveBuffers<NX, NU>,
    solve: bool,
) -> LaneResults<NX, NU> {
    let lane = |l: usize| lanes[l];
    let zero_stage = RiccatiStage { gain: SMatrix::<f64, NU, NX>::zeros(), chol: Chol { l: [[0.0; NU]; NU], inv_diag: [0.0; NU] } };
    let mut stages: Vec<Vec<RiccatiStage<NX, NU>>> = (0..n)
        .map(|l| {
            let mut st = spare.get_mut(l).map(std::mem::take).unwrap_or_default();
            st.clear();
            st.resize(t + 1, zero_stage);
            st
        })
        .collect();
    let mut regularised = [0usize; LANES];
    let mut failed: [Option<LqError>; LANES] = Default::default();
    // V_{i+1} while stage i is factorised, `value[col][row]`; the stage's Q blocks
    // (`q_ux[c][r]` = entry (r, c)); A, B; VA, VB. Every stage overwrites them.
    let mut value = [[ZERO; NX]; NX];
    let mut q_xx = [[ZERO; NX]; NX];
    let mut q_ux = [[ZERO; NU]; NX];
    let mut q_uu = [[ZERO; NU]; NU];
    let (mut va, mut vb) = ([[ZERO; NX]; NX], [[ZERO; NX]; NU]);
    let mut y = [[ZERO; NU]; NX];
    // Q_uu symmetrised, its factors (and somewhere to put the spare lanes' gains).
    let mut sym = [[ZERO; NU]; NU];
    let mut chols = [Chol { l: [[0.0; NU]; NU], inv_diag: [0.0; NU] }; LANES];
    let mut spare = [SMatrix::<f64, NU, NX>::zeros(); LANES];
    // A, B and K of stage i, in `buffers.stages[i]` when the forward pass reads them again
    // (`solve`), otherwise in one slot. Every stage writes its slot before anything reads
    // it, so the slots keep the last call's values until then.
    let slots = if solve { t + 1 } else { 1 };
    if buffers.stages.len() < slots {
        buffers.stages.resize(slots, LaneStage { a: LaneCols::zeros(), b: LaneCols::zeros(), gain: [[ZERO; NU]; NX], k: [ZERO; NU] });
    }
    // The affine pass (`solve`): v_{i+1}, and per lane whether every stage from i on has
    // zero g (k_i = 0 and v_i = 0 there, as the scalar code skips such a tail).
    let mut v_next = [ZERO; NX];
    let mut zero_tail = [true; LANES];
    let (mut g_x, mut g_u) = ([[ZERO; NX]; 1], [[ZERO; NU]; 1]);
    // The KKT residual's pass (`solve`): λ_{i+1} and the largest |g_u + Bᵀλ| so far.
    // `finite` stays ±0 in a lane while every λ and g_u + Bᵀλ there is finite (the max
    // would hide a NaN that the scalar code's skipped products might not have).
    let mut lambda = [ZERO; NX];
    let (mut worst, mut finite) = ([0.0f64; LANES], ZERO);
    for i in (0..=t).rev() {
        let LaneStage { a, b, gain, k: k_aff } = &mut buffers.stages[if solve { i } else { 0 }];
        gather::<AVX, NX, NX>(std::array::from_fn(|l| &lane(l).costs[i].h_xx.data.0), &mut q_xx, None);
        gather::<AVX, NU, NX>(std::array::from_fn(|l| &lane(l).costs[i].h_ux.data.0), &mut q_ux, None);
        gather::<AVX, NU, NU>(std::array::from_fn(|l| &lane(l).costs[i].h_uu.data.0), &mut q_uu, None);
        if i < t {
            a.gather::<AVX>(std::array::from_fn(|l| &lane(l).dynamics[i].a.data.0));
            b.gather::<AVX>(std::array::from_fn(|l| &lane(l).dynamics[i].b.data.0));
            a.right_mul(&value, &mut va);
            b.right_mul(&value, &mut vb);
            // Q = H + (AᵀVA = (VA)ᵀA, BᵀVA, BᵀVB), as the scalar code forms them.
            a.add_right_mul_tr(&va, &mut q_xx);
            b.add_tr_mul(&va, &mut q_ux);
            b.add_tr_mul(&vb, &mut q_uu);
        }
        // Symmetrise Q_uu and factorise it: in lanes when every lane's Q_uu is finite and
        // positive definite as it is, otherwise lane by lane with the scalar
        // regularisation.
        for c in 0..NU {
            for r in 0..NU {
                for l in 0..LANES {
                    sym[c][r][l] = (q_uu[c][r][l] + q_uu[r][c][l]) * 0.5;
                }
            }
        }
        let lc = match LaneChol::new(&sym) {
            Some(lc) => {
                lc.unpack(&mut chols);
                lc
            }
            None => {
                for (l, chol) in chols.iter_mut().enumerate() {
                    let m = SMatrix::<f64, NU, NU>::from_fn(|r, c| sym[c][r][l]);
                    match cholesky_regularised(&m, reg) {
                        Some((ch, was_reg)) => {
                            *chol = ch;
                            regularised[l] += was_reg as usize;
                        }
                        None => {
                            if failed[l].is_none() {
                                failed[l] = Some(LqError::NotPositiveDefinite { stage: i, mu: reg.mu_max });
                            }
                            // A failed lane goes on with the identity (its result is the error).
                            *chol = Chol::new(&SMatrix::<f64, NU, NU>::identity()).expect("the identity is positive definite");
                        }
                    }
                }
                LaneChol::pack(&chols)
            }
        };
        if solve && i == 0 {
            buffers.chol0 = Some(lc);
        }
        // Y = L⁻¹ Q_ux and K = −L⁻ᵀ Y, column by column.
        for c in 0..NX {
            y[c] = lc.solve_lower(&q_ux[c]);
            let k = lc.solve_upper(&y[c]);
            for r in 0..NU {
                for l in 0..LANES {
                    gain[c][r][l] = -k[r][l];
                }
            }
        }
        let mut dst = spare.iter_mut().map(|m| &mut m.data.0);
        let targets: [&mut [[f64; NU]; NX]; LANES] = {
            let mut it = stages.iter_mut().map(|st| &mut st[i].gain.data.0);
            std::array::from_fn(|_| it.next().unwrap_or_else(|| dst.next().expect("LANES spare gains")))
        };
        scatter::<AVX, NU, NX>(gain, targets);
        if solve {
            // q = g + (Aᵀ v, Bᵀ v) (sums from −0), v_i = q_x + Kᵀ q_u, k_i = −Q_uu⁻¹ q_u.
            gather::<AVX, NX, 1>(std::array::from_fn(|l| &lane(l).costs[i].g_x.data.0), &mut g_x, None);
            gather::<AVX, NU, 1>(std::array::from_fn(|l| &lane(l).costs[i].g_u.data.0), &mut g_u, None);
            let (mut q_x, mut q_u) = (g_x[0], g_u[0]);
            if i < t {
                a.add_tr_mul_vec(&v_next, &mut q_x);
                b.add_tr_mul_vec(&v_next, &mut q_u);
                let (mut gu, mut next) = (g_u[0], g_x[0]);
                b.add_tr_mul_vec(&lambda, &mut gu);
                for (l, w) in worst.iter_mut().enumerate() {
                    *w = w.max(SVector::<f64, NU>::from_fn(|r, _| gu[r][l]).amax());
                }
                a.add_tr_mul_vec(&lambda, &mut next);
                lambda = next;
                for v in gu.iter().chain(&lambda) {
                    mul_add(&mut finite, v, &ZERO);
                }
            } else {
                lambda = g_x[0];
                for (l, w) in worst.iter_mut().enumerate() {
                    *w = SVector::<f64, NU>::from_fn(|r, _| g_u[0][r][l]).amax();
                }
            }
            for (c, v) in v_next.iter_mut().enumerate() {
                let mut acc = [-0.0; LANES];
                for r in 0..NU {
                    mul_add(&mut acc, &gain[c][r], &q_u[r]);
                }
                for l in 0..LANES {
                    v[l] = q_x[c][l] + acc[l];
                }
            }
            *k_aff = lc.solve_upper(&lc.solve_lower(&q_u)).map(|k| k.map(|v| -v));
            for l in 0..LANES {
                zero_tail[l] = zero_tail[l] && g_x[0].iter().chain(&g_u[0]).all(|v| v[l] == 0.0);
                if zero_tail[l] {
                    for v in v_next.iter_mut().chain(k_aff.iter_mut()) {
                        v[l] = 0.0;
                    }
                }
            }
        }
        for (l, st) in stages.iter_mut().enumerate() {
            st[i].chol = chols[l];
        }
        // V_i = sym(Q_xx) − YᵀY (upper triangle, mirrored).
        for col in 0..NX {
            for row in 0..=col {
                let mut yty = [-0.0; LANES];
                for k in 0..NU {
                    for l in 0..LANES {
                        yty[l] += y[row][k][l] * y[col][k][l];
                    }
                }
                let mut v = ZERO;
                for l in 0..LANES {
                    v[l] = 0.5 * (q_xx[col][row][l] + q_xx[row][col][l]) - yty[l];
                }
                value[col][row] = v;
                value[row][col] = v;
            }
        }
    }
    // The forward rollout (`solve`): u_i = k_i + K_i x_i, x_{i+1} = A_i x_i + B_i u_i.
    let mut solutions: Vec<LqSolution<NX, NU>> = Vec::new();
    if solve {
        solutions = (0..n).map(|_| LqSolution { x: Vec::with_capacity(t + 1), u: Vec::with_capacity(t + 1), lambda: Vec::new() }).collect();
        let mut x = [[ZERO; NX]; 1];
        gather::<AVX, NX, 1>(std::array::from_fn(|l| &lane(l).x_init.data.0), &mut x, None);
        let [mut x] = x;
        for (i, st) in buffers.stages[..=t].iter().enumerate() {
            let mut kx = [ZERO; NU];
            for c in 0..NX {
                for r in 0..NU {
                    mul_add(&mut kx[r], &st.gain[c][r], &x[c]);
                }
            }
            let u: [V; NU] = std::array::from_fn(|r| std::array::from_fn(|l| st.k[r][l] + kx[r][l]));
            for (l, sol) in solutions.iter_mut().enumerate() {
                sol.x.push(SVector::<f64, NX>::from_fn(|r, _| x[r][l]));
                sol.u.push(SVector::<f64, NU>::from_fn(|r, _| u[r][l]));
            }
            if i < t {
                let (mut ax, mut bu) = ([ZERO; NX], [ZERO; NX]);
                st.a.add_mul_vec(&x, &mut ax);
                st.b.add_mul_vec(&u, &mut bu);
                x = std::array::from_fn(|r| std::array::from_fn(|l| ax[r][l] + bu[r][l]));
            }
        }
    }
    let factors = stages
        .into_iter()
        .enumerate()
        .map(|(l, stages)| match failed[l].take() {
            Some(e) => Err(e),
            None => Ok(RiccatiFactor { stages, regularised_stages: regularised[l] }),
        })
        .collect();
    let residuals = if solve { (0..n).map(|l| if finite[l] == 0.0 { worst[l] } else { f64::NAN }).collect() } else { Vec::new() };
    (factors, solutions, residuals)
}
