//! The lanes' kernels: one value per lane ([`V`]), the multiply-add, the gathers and
//! scatters between the problems' matrices and the lane layout (AVX 4×4 transposes where
//! the rows allow), and the Cholesky factor of Q_uu per lane.

use super::super::Chol;
use super::LANES;

/// One value per lane.
pub(super) type V = [f64; LANES];

pub(super) const ZERO: V = [0.0; LANES];

/// acc += a ⊙ b, lane by lane (a multiply and an add, not fused).
#[inline(always)]
pub(super) fn mul_add(acc: &mut V, a: &V, b: &V) {
    for l in 0..LANES {
        acc[l] += a[l] * b[l];
    }
}

/// An NX×N matrix of the problems, column by column (`cols[c][r]` = entry (r, c)), with the
/// rows of column c that are nonzero in at least one lane.
#[derive(Clone, Copy)]
pub(super) struct LaneCols<const NX: usize, const N: usize> {
    cols: [[V; NX]; N],
    len: [u8; N],
    rows: [[u8; NX]; N],
}

// The column and row loops read clearest with explicit indices.
#[allow(clippy::needless_range_loop)]
impl<const NX: usize, const N: usize> LaneCols<NX, N> {
    /// Gathers the lanes' column-major NX×N matrices and finds the rows of each column
    /// that some lane has nonzero (NaN counts as nonzero, as in the scalar code).
    #[inline(always)]
    pub(super) fn gather<const AVX: bool>(&mut self, m: [&[[f64; NX]; N]; LANES]) {
        const { assert!(NX <= 64, "the lanes' row masks hold at most 64 rows (NX ≤ 64)") };
        let mut masks = [0u64; N];
        gather::<AVX, NX, N>(m, &mut self.cols, Some(&mut masks));
        for c in 0..N {
            let mut n = 0;
            for r in 0..NX {
                self.rows[c][n] = r as u8;
                n += ((masks[c] >> r) & 1) as usize;
            }
            self.len[c] = n as u8;
        }
    }

    pub(super) fn zeros() -> Self {
        Self { cols: [[ZERO; NX]; N], len: [0; N], rows: [[0; NX]; N] }
    }

    /// The rows (and values) of column c that some lane has nonzero.
    #[inline(always)]
    pub(super) fn col(&self, c: usize) -> impl Iterator<Item = (usize, &V)> + '_ {
        self.rows[c][..self.len[c] as usize].iter().map(move |&k| (k as usize, &self.cols[c][k as usize]))
    }

    /// `out` = M S for a 12×12 M (`m[k][r]` = entry (r, k)): column c is Σ_k S[k, c] M[:, k].
    #[inline(always)]
    pub(super) fn right_mul(&self, m: &[[V; NX]; NX], out: &mut [[V; NX]; N]) {
        for (c, oc) in out.iter_mut().enumerate() {
            let mut acc = [ZERO; NX];
            for (k, s) in self.col(c) {
                for (o, v) in acc.iter_mut().zip(&m[k]) {
                    mul_add(o, s, v);
                }
            }
            *oc = acc;
        }
    }

    /// `out` += Mᵀ S for a 12×12 M (`m[k][r]` = entry (r, k)): column c of the product is
    /// Σ_k S[k, c] M[k, :], summed in full before it is added.
    #[inline(always)]
    pub(super) fn add_right_mul_tr(&self, m: &[[V; NX]; NX], out: &mut [[V; NX]; N]) {
        for (c, oc) in out.iter_mut().enumerate() {
            let mut acc = [ZERO; NX];
            for (k, s) in self.col(c) {
                for (r, o) in acc.iter_mut().enumerate() {
                    mul_add(o, s, &m[r][k]);
                }
            }
            for (o, a) in oc.iter_mut().zip(&acc) {
                for l in 0..LANES {
                    o[l] += a[l];
                }
            }
        }
    }

    /// `out` += Sᵀ v: entry c of the product is Σ_k S[k, c] v_k, a sum from −0 added in
    /// full (the scalar `tr_mul_nonzeros`).
    #[inline(always)]
    pub(super) fn add_tr_mul_vec(&self, v: &[V; NX], out: &mut [V; N]) {
        self.add_tr_mul::<1>(std::array::from_ref(v), std::array::from_mut(out));
    }

    /// `out` += S x = Σ_c x_c S[:, c], column by column (the scalar `mul_nonzeros`
    /// with `out` at +0).
    #[inline(always)]
    pub(super) fn add_mul_vec(&self, x: &[V; N], out: &mut [V; NX]) {
        for (c, xc) in x.iter().enumerate() {
            for (k, s) in self.col(c) {
                mul_add(&mut out[k], s, xc);
            }
        }
    }

    /// `out` += Sᵀ M for a 12×K M (`m[c][k]` = entry (k, c)): entry (r, c) of the product
    /// is Σ_k S[k, r] M[k, c], added to `out[c][r]`. The sums start at −0, as
    /// `Iterator::sum` does.
    #[inline(always)]
    pub(super) fn add_tr_mul<const K: usize>(&self, m: &[[V; NX]; K], out: &mut [[V; N]; K]) {
        for (oc, mc) in out.iter_mut().zip(m) {
            for (r, o) in oc.iter_mut().enumerate() {
                let mut acc = [-0.0; LANES];
                for (k, s) in self.col(r) {
                    mul_add(&mut acc, s, &mc[k]);
                }
                for l in 0..LANES {
                    o[l] += acc[l];
                }
            }
        }
    }
}

/// `out[c][r][l] = m[l][c][r]`: the lanes' column-major R×N matrices in the lane layout; with `masks`, bit r of `masks[c]` says whether some lane's entry
/// (r, c) is nonzero. With `AVX` and R a multiple of 4 by 4×4 register transposes (the
/// caller must have checked the CPU), otherwise one scalar at a time.
#[inline(always)]
pub(super) fn gather<const AVX: bool, const R: usize, const N: usize>(m: [&[[f64; R]; N]; LANES], out: &mut [[V; R]; N], masks: Option<&mut [u64; N]>) {
    #[cfg(target_arch = "x86_64")]
    if AVX && R.is_multiple_of(4) {
        // SAFETY: AVX is only requested by `factorize_avx2`, after the CPU check.
        return unsafe { gather_avx(m, out, masks) };
    }
    for c in 0..N {
        for r in 0..R {
            for l in 0..LANES {
                out[c][r][l] = m[l][c][r];
            }
        }
    }
    if let Some(masks) = masks {
        for c in 0..N {
            masks[c] = (0..R).map(|r| (out[c][r].iter().any(|v| *v != 0.0) as u64) << r).sum();
        }
    }
}

/// [`gather`] with AVX: each 4×4 block (4 rows of one column, 4 lanes) is loaded as four
/// registers, transposed in registers ([`transpose4`]) and stored as four lane vectors.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(super) fn gather_avx<const R: usize, const N: usize>(m: [&[[f64; R]; N]; LANES], out: &mut [[V; R]; N], masks: Option<&mut [u64; N]>) {
    use std::arch::x86_64::*;
    assert!(R.is_multiple_of(4) && LANES == 4, "4×4 register transposes need R a multiple of 4");
    let mut bits = [0u64; N];
    for c in 0..N {
        for r in (0..R).step_by(4) {
            // SAFETY: every pointer addresses 4 in-bounds f64 (r + 4 ≤ R); unaligned
            // loads and stores.
            unsafe {
                let rows = transpose4(std::array::from_fn(|l| _mm256_loadu_pd(m[l][c][r..].as_ptr())));
                for (k, v) in rows.into_iter().enumerate() {
                    _mm256_storeu_pd(out[c][r + k].as_mut_ptr(), v);
                    let nonzero = _mm256_movemask_pd(_mm256_cmp_pd(v, _mm256_setzero_pd(), _CMP_NEQ_UQ)) != 0;
                    bits[c] |= (nonzero as u64) << (r + k);
                }
            }
        }
    }
    if let Some(masks) = masks {
        *masks = bits;
    }
}

/// The 4×4 transpose of four registers (rows in, columns out).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(super) fn transpose4(r: [std::arch::x86_64::__m256d; 4]) -> [std::arch::x86_64::__m256d; 4] {
    use std::arch::x86_64::*;
    let t0 = _mm256_unpacklo_pd(r[0], r[1]);
    let t1 = _mm256_unpackhi_pd(r[0], r[1]);
    let t2 = _mm256_unpacklo_pd(r[2], r[3]);
    let t3 = _mm256_unpackhi_pd(r[2], r[3]);
    [
        _mm256_permute2f128_pd(t0, t2, 0x20),
        _mm256_permute2f128_pd(t1, t3, 0x20),
        _mm256_permute2f128_pd(t0, t2, 0x31),
        _mm256_permute2f128_pd(t1, t3, 0x31),
    ]
}

/// The inverse of [`gather`]: `m[l][c][r] = src[c][r][l]`.
#[inline(always)]
pub(super) fn scatter<const AVX: bool, const R: usize, const N: usize>(src: &[[V; R]; N], m: [&mut [[f64; R]; N]; LANES]) {
    #[cfg(target_arch = "x86_64")]
    if AVX && R.is_multiple_of(4) {
        // SAFETY: AVX is only requested by `factorize_avx2`, after the CPU check.
        return unsafe { scatter_avx(src, m) };
    }
    let mut m = m;
    for c in 0..N {
        for r in 0..R {
            for (l, ml) in m.iter_mut().enumerate() {
                ml[c][r] = src[c][r][l];
            }
        }
    }
}

/// [`scatter`] with AVX, by the 4×4 register transposes of [`gather_avx`] ([`transpose4`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(super) fn scatter_avx<const R: usize, const N: usize>(src: &[[V; R]; N], m: [&mut [[f64; R]; N]; LANES]) {
    use std::arch::x86_64::*;
    assert!(R.is_multiple_of(4) && LANES == 4, "4×4 register transposes need R a multiple of 4");
    let [m0, m1, m2, m3] = m;
    for c in 0..N {
        for r in (0..R).step_by(4) {
            // SAFETY: every pointer addresses 4 in-bounds f64 (r + 4 ≤ R); unaligned
            // loads and stores.
            unsafe {
                let [v0, v1, v2, v3] = transpose4(std::array::from_fn(|k| _mm256_loadu_pd(src[c][r + k].as_ptr())));
                _mm256_storeu_pd(m0[c][r..].as_mut_ptr(), v0);
                _mm256_storeu_pd(m1[c][r..].as_mut_ptr(), v1);
                _mm256_storeu_pd(m2[c][r..].as_mut_ptr(), v2);
                _mm256_storeu_pd(m3[c][r..].as_mut_ptr(), v3);
            }
        }
    }
}

/// The Cholesky factors of the lanes' Q_uu, lane by lane in the vector layout.
#[derive(Clone, Copy)]
pub(super) struct LaneChol<const NU: usize> {
    l: [[V; NU]; NU],
    inv_diag: [V; NU],
}

// The triangular recursions read clearest with explicit indices.
#[allow(clippy::needless_range_loop)]
impl<const NU: usize> LaneChol<NU> {
    pub(super) fn pack(chols: &[Chol<NU>; LANES]) -> Self {
        let mut out = Self { l: [[ZERO; NU]; NU], inv_diag: [ZERO; NU] };
        for (lane, ch) in chols.iter().enumerate() {
            for r in 0..NU {
                out.inv_diag[r][lane] = ch.inv_diag[r];
                for c in 0..NU {
                    out.l[r][c][lane] = ch.l[r][c];
                }
            }
        }
        out
    }

    /// [`Chol::new`] of every lane's symmetric `m` (`m[c][r]` = entry (r, c)) with the
    /// scalar code's operations, or None when some entry is not finite or some lane's
    /// pivot is not positive (that lane needs the regularisation: the caller goes lane by
    /// lane).
    #[inline(always)]
    pub(super) fn new(m: &[[V; NU]; NU]) -> Option<Self> {
        if m.iter().flatten().flatten().any(|v| !v.is_finite()) {
            return None;
        }
        let mut out = Self { l: [[ZERO; NU]; NU], inv_diag: [ZERO; NU] };
        for j in 0..NU {
            let mut d = m[j][j];
            for k in 0..j {
                for l in 0..LANES {
                    d[l] -= out.l[j][k][l] * out.l[j][k][l];
                }
            }
            if d.iter().any(|v| v.is_nan() || *v <= 0.0) {
                return None;
            }
            for l in 0..LANES {
                let dl = d[l].sqrt();
                out.l[j][j][l] = dl;
                out.inv_diag[j][l] = 1.0 / dl;
            }
            for i in j + 1..NU {
                let mut s = m[j][i];
                for k in 0..j {
                    for l in 0..LANES {
                        s[l] -= out.l[i][k][l] * out.l[j][k][l];
                    }
                }
                for l in 0..LANES {
                    out.l[i][j][l] = s[l] * out.inv_diag[j][l];
                }
            }
        }
        Some(out)
    }

    /// The lanes' factors as scalar [`Chol`]s.
    pub(super) fn unpack(&self, chols: &mut [Chol<NU>; LANES]) {
        for (lane, ch) in chols.iter_mut().enumerate() {
            for r in 0..NU {
                ch.inv_diag[r] = self.inv_diag[r][lane];
                for c in 0..NU {
                    ch.l[r][c] = self.l[r][c][lane];
                }
            }
        }
    }

    /// L⁻¹ b, as [`Chol::solve_lower`].
    #[inline(always)]
    pub(super) fn solve_lower(&self, b: &[V; NU]) -> [V; NU] {
        let mut y = [ZERO; NU];
        for i in 0..NU {
            let mut s = b[i];
            for k in 0..i {
                for l in 0..LANES {
                    s[l] -= self.l[i][k][l] * y[k][l];
                }
            }
            for l in 0..LANES {
                y[i][l] = s[l] * self.inv_diag[i][l];
            }
        }
        y
    }

    /// L⁻ᵀ y, as [`Chol::solve_upper`].
    #[inline(always)]
    pub(super) fn solve_upper(&self, y: &[V; NU]) -> [V; NU] {
        let mut x = [ZERO; NU];
        for i in (0..NU).rev() {
            let mut s = y[i];
            for k in i + 1..NU {
                for l in 0..LANES {
                    s[l] -= self.l[k][i][l] * x[k][l];
                }
            }
            for l in 0..LANES {
                x[i][l] = s[l] * self.inv_diag[i][l];
            }
        }
        x
    }
}
