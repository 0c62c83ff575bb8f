//! The adjoint's response to a cotangent on the first input alone, for all four input
//! directions at once: the forward-mode form of [`solve_adjoint_inputs`](super::solve_adjoint_inputs)
//! for ∂ℓ/∂u_0 = e_j, j = 0..3.
//!
//! The adjoint solve of a loss on u_0 only is linear in ḡ = ∂ℓ/∂u_0: its solution is
//! (x̂_i, û_i) = (X_i ḡ, U_i ḡ) with 12×4 and 4×4 response matrices. With the only right-hand
//! side on u_0 the backward pass stops at stage 0 (k_i = 0 and v_i = 0 for i ≥ 1), so
//!
//! ```text
//! U_0 = Q_uu,0⁻¹        X_1 = B_0 U_0        U_i = K_i X_i        X_{i+1} = A_i X_i + B_i U_i
//! ```
//!
//! (X_0 = 0). The four columns run in the vector lanes, one direction per lane, while the
//! factorisation and the dynamics are still in cache from the forward solve. The backward
//! of a batch then needs only these responses, not the factorisation and the dynamics
//! (a fifth of the bytes to read back; see [`crate::mpc::batch`]).
//!
//! The responses contracted with ḡ equal the adjoint of [`solve_adjoint_inputs`](super::solve_adjoint_inputs)
//! up to the rounding of a different summation order (tested to 1e-12).

use nalgebra::SVector;

use super::{LqProblem, RiccatiFactor};

/// Per stage i = 0..=T, the adjoint's response to a unit cotangent on each input at
/// stage 0: X_i (x̂_i per direction, NX rows) and U_i (û_i, NU rows); a row holds its entry
/// for each input direction j.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StageResponse<const NX: usize, const NU: usize> {
    /// X_i, row by row.
    pub x: [[f64; NU]; NX],
    /// U_i, row by row.
    pub u: [[f64; NU]; NU],
}

impl<const NX: usize, const NU: usize> StageResponse<NX, NU> {
    /// All zeros.
    pub const ZERO: Self = Self { x: [[0.0; NU]; NX], u: [[0.0; NU]; NU] };

    /// Row k of (X_i; U_i): k < NX a row of X_i, else row k − NX of U_i.
    pub fn row(&self, k: usize) -> &[f64; NU] {
        if k < NX { &self.x[k] } else { &self.u[k - NX] }
    }
}

/// The responses (X_i; U_i) of every stage of `p` with its factorisation `f` (see the
/// module text), written into `out` (its values replaced, its allocation reused: the
/// batch forms one problem's response after another in one buffer).
pub fn first_input_response_into<const NX: usize, const NU: usize>(f: &RiccatiFactor<NX, NU>, p: &LqProblem<NX, NU>, out: &mut Vec<StageResponse<NX, NU>>) {
    let t = p.dynamics.len();
    assert_eq!(f.stages.len(), t + 1, "first_input_response_into: the factorisation has {} stages, the problem {}", f.stages.len(), t + 1);
    out.clear();
    out.resize(t + 1, StageResponse::ZERO);
    // U_0 = Q_uu,0⁻¹, column by column, with the adjoint solve's own operations
    // (û_0 = −Q_uu⁻¹ q_u with q_u = −e_j).
    for j in 0..NU {
        let col = -f.solve_uu(0, &-SVector::<f64, NU>::from_fn(|r, _| if r == j { 1.0 } else { 0.0 }));
        for (row, v) in out[0].u.iter_mut().zip(col.iter()) {
            row[j] = *v;
        }
    }
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked above); the function only needs that feature.
        unsafe { propagate_avx2(f, p, out) };
        return;
    }
    propagate(f, p, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn propagate_avx2<const NX: usize, const NU: usize>(f: &RiccatiFactor<NX, NU>, p: &LqProblem<NX, NU>, out: &mut [StageResponse<NX, NU>]) {
    propagate(f, p, out);
}

/// X_{i+1} = A_i X_i + B_i U_i and U_{i+1} = K_{i+1} X_{i+1} from stage 0's U_0 (inlined into
/// each instruction-set variant). Dense products: the chart Jacobians are sparse, but a
/// test per entry costs more than the multiply it would skip. Multiplies and adds are
/// not fused, so every instruction set gives the same numbers.
#[inline(always)]
fn propagate<const NX: usize, const NU: usize>(f: &RiccatiFactor<NX, NU>, p: &LqProblem<NX, NU>, out: &mut [StageResponse<NX, NU>]) {
    let t = p.dynamics.len();
    for i in 0..t {
        let d = &p.dynamics[i];
        let cur = &out[i];
        let mut x = [[0.0; NU]; NX];
        // Column c of A_i (column-major storage) times row c of X_i, then of B_i and U_i.
        for (col, row) in d.a.as_slice().chunks_exact(NX).zip(&cur.x).chain(d.b.as_slice().chunks_exact(NX).zip(&cur.u)) {
            for (xr, &a) in x.iter_mut().zip(col) {
                for j in 0..NU {
                    xr[j] += a * row[j];
                }
            }
        }
        let gain = f.gain(i + 1);
        let next = &mut out[i + 1];
        for r in 0..NU {
            let mut acc = [0.0; NU];
            for (c, xc) in x.iter().enumerate() {
                let g = gain[(r, c)];
                for j in 0..NU {
                    acc[j] += g * xc[j];
                }
            }
            next.u[r] = acc;
        }
        next.x = x;
    }
}
