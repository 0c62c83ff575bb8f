//! One metric for the flown loop near the target: a single constant quadratic
//! metric in which the flown closed loop satisfies the static small-gain condition at every
//! sampled state within `[stability.domain] near_radius_m` of the target.
//!
//! At a sample the flown step's linearisation ([`super::local`]) is
//! ```text
//! δx⁺ = F δx_k + Σ_j R_j δx_{k−L+1+j},   F = A + B J_x,   R_j = B J_h,j N S
//! ```
//! (the network's feedback through its window of past observations, each the state it was
//! made from). In one metric ‖·‖_M (M = L Lᵀ) with ρ_i = ‖F_i‖_M and
//! γ_i = Σ_j ‖R_j,i‖_M (induced), `d⁺ ≤ ρ d_k + γ max_j d_{k−j}`, so where
//! s = 1 − max_i (ρ_i + γ_i) > 0 two flown trajectories under the same noise approach each
//! other geometrically in ‖·‖_M while they stay in the set (the small-gain argument of the
//! paper's Theorem 2 for a delay system, with the flown Jacobians in place of the model's and
//! one metric for every state instead of the DRE's per-state one). The metric is found by
//! minimising max_i ‖F_i‖_M over L: started from the best of the mean Jacobian's Lyapunov
//! series M(θ₀) = Σ θ₀^{−2k} (F̄ᵀ)ᵏ F̄ᵏ and the mean of the samples' own series, then a
//! smoothed-max descent (Adam on L, log-sum-exp of the gains, deterministic).
//!
//! *In the target's frame.* The vehicle, the MPC's cost (equal x and y weights) and the
//! observation's attitude, yaw-error and rate rows are invariant under a rotation of the
//! world about z; δp and δv rotate. Training draws the target yaw from U(−π, π), so
//! Jacobians at different targets are rotations of each other. Each F and R_j is taken into
//! its target's frame, T F T⁻¹ with T the rotation by −ψ_d of δp and δv, before the metric
//! is sought; a trajectory's metric is then Tᵀ M T, constant along it (its target is fixed).
//! (The network sees world-frame p − p_d and v, so its part still differs between targets.)
//!
//! What this checks is the linearisation at the sampled states, not a bound over the set
//! (the Jacobian between samples is not bounded here), so its verdict is a *sampled check
//! of the flown loop's linearisation*, said so wherever it is printed. The joint spectral
//! radius of the samples' F_i (lower estimate from products, [`jsr_lower`]) says whether
//! any norm at all could contract them in one step.

use nalgebra::{Cholesky, DMatrix};
use serde::Serialize;

use super::metric::Mat12;
use super::tight::{spectral_radius, top_singular_value};

/// Doublings of the Lyapunov series (2^60 terms: far past convergence for ρ/θ₀ ≤ 1 − 1e-6).
const MAX_DOUBLINGS: usize = 60;

/// θ₀ candidates of the initial metrics, as fractions of the way from ρ(F̄) to 1.
const THETA_FRACTIONS: [f64; 4] = [0.2, 0.4, 0.6, 0.8];

/// Samples (those of largest spectral radius) whose products with every other sample
/// enter [`jsr_lower`] (all pairs would be quadratic in the sample count).
const JSR_PAIR_LEADERS: usize = 16;

/// Descent steps of the minimax metric search.
const DESCENT_STEPS: usize = 1500;
/// Its Adam step on L (L normalised to unit determinant).
const DESCENT_LR: f64 = 3e-3;
/// Sharpness of its smoothed maximum (log-sum-exp with β).
const DESCENT_BETA: f64 = 500.0;

/// One sample near the target: the state path's F and the window's R_j, in the target frame.
#[derive(Clone, Debug)]
pub struct NearSample {
    /// F = A + B J_x.
    pub f: Mat12,
    /// R_j = B J_h,j N S, one per window row.
    pub rows: Vec<Mat12>,
}

/// The common-metric small-gain check of the samples near the target.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CommonMetric {
    /// Samples checked.
    pub samples: usize,
    /// ρ(F̄), the mean state-path Jacobian's spectral radius.
    pub mean_spectral_radius: f64,
    /// The largest ρ(F_i): a one-step contraction in any metric needs it below 1.
    pub max_spectral_radius: f64,
    /// A lower estimate of the F_i's joint spectral radius (products of up to 32 samples):
    /// above 1, no norm of any kind contracts every sample in one step.
    pub jsr_lower: f64,
    /// The initial metric's worst ‖F_i‖_M (before the descent).
    pub initial_worst_rate: f64,
    /// max_i ‖F_i‖_M in the metric found.
    pub worst_rate: f64,
    /// Mean of ‖F_i‖_M.
    pub mean_rate: f64,
    /// max_i γ_i: the window's gain into δx⁺ in that metric.
    pub worst_gamma: f64,
    /// s = 1 − max_i (ρ_i + γ_i) (> 0: the small-gain condition holds at every sample).
    pub margin: f64,
    /// Samples with ρ_i + γ_i < 1.
    pub passing: usize,
    /// λ_max(M) / λ_min(M) (the transient factor √κ of a contraction in it).
    pub condition: f64,
    /// Samples the metric was fitted to (equal to `samples` when it is checked on them).
    pub fitted_on: usize,
    /// Of those, the ones with ρ_i + γ_i < 1 in it.
    pub fit_passing: usize,
    /// ρ_i + γ_i < 1 at each checked sample, in order.
    #[serde(skip)]
    pub passes: Vec<bool>,
}

/// M(θ₀) = Σ θ₀^{−2k} (Fᵀ)ᵏ Fᵏ by doubling (None if it does not converge: ρ(F) ≥ θ₀ or a
/// non-finite entry).
pub fn lyapunov_series(f: &DMatrix<f64>, theta0: f64) -> Option<DMatrix<f64>> {
    let n = f.nrows();
    let mut a = f / theta0;
    let mut m = DMatrix::<f64>::identity(n, n);
    for _ in 0..MAX_DOUBLINGS {
        // Σ_{k<2^{j+1}} = Σ_{k<2^j} + (A^{2^j})ᵀ (Σ_{k<2^j}) A^{2^j}.
        let add = a.transpose() * &m * &a;
        let done = add.norm() <= 1e-14 * m.norm();
        m += add;
        if !m.iter().all(|v| v.is_finite()) {
            return None;
        }
        if done {
            return Some(0.5 * (&m + m.transpose()));
        }
        a = &a * &a;
    }
    None
}

/// ‖F‖_M = σ_max(Lᵀ F L⁻ᵀ) for M = L Lᵀ (`l_inv` = L⁻¹).
pub fn metric_norm(l: &DMatrix<f64>, l_inv: &DMatrix<f64>, f: &DMatrix<f64>) -> f64 {
    top_singular_value(&(l.transpose() * f * l_inv.transpose()))
}

/// T X T⁻¹ for a state-chart matrix X at a target of yaw `yaw_rad`: δp and δv rotated by
/// −ψ_d into the target's frame (module doc).
pub fn target_frame(x: &Mat12, yaw_rad: f64) -> Mat12 {
    let (c, s) = (yaw_rad.cos(), yaw_rad.sin());
    let mut t = Mat12::identity();
    for o in [0, 3] {
        t[(o, o)] = c;
        t[(o, o + 1)] = s;
        t[(o + 1, o)] = -s;
        t[(o + 1, o + 1)] = c;
    }
    t * x * t.transpose()
}

/// A lower estimate of the joint spectral radius of `fs`: max of ρ(F_i), of ρ(F_i F_j)^{1/2}
/// for the `JSR_PAIR_LEADERS` samples of largest ρ paired with every sample, and of
/// ρ(Π)^{1/k} over a fixed pseudo-random family of products of length 4–32.
pub fn jsr_lower(fs: &[DMatrix<f64>]) -> f64 {
    let radii: Vec<f64> = fs.iter().map(spectral_radius).collect();
    let mut best = radii.iter().copied().fold(0.0, f64::max);
    let n = fs.len();
    if n < 2 {
        return best;
    }
    let mut leaders: Vec<usize> = (0..n).collect();
    leaders.sort_by(|a, b| radii[*b].total_cmp(&radii[*a]));
    for &a in leaders.iter().take(JSR_PAIR_LEADERS) {
        for fb in fs.iter().enumerate().filter(|(b, _)| *b != a).map(|(_, f)| f) {
            best = best.max(spectral_radius(&(&fs[a] * fb)).sqrt());
        }
    }
    // A fixed linear congruential walk through the samples (deterministic).
    let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
    for k in [4usize, 8, 16, 32] {
        for _ in 0..64 {
            let mut p = DMatrix::<f64>::identity(fs[0].nrows(), fs[0].ncols());
            for _ in 0..k {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                p = &fs[(state >> 33) as usize % n] * p;
            }
            best = best.max(spectral_radius(&p).powf(1.0 / k as f64));
        }
    }
    best
}

/// The worst ‖F_i‖_M of `fs` for M = L Lᵀ (None if L is singular).
fn worst_rate(l: &DMatrix<f64>, fs: &[DMatrix<f64>]) -> Option<f64> {
    let l_inv = l.clone().try_inverse()?;
    Some(fs.iter().map(|f| metric_norm(l, &l_inv, f)).fold(0.0, f64::max))
}

/// L with max_i ‖F_i‖_{LLᵀ} small: the best initial metric, then [`DESCENT_STEPS`] of Adam on
/// the log-sum-exp of the gains (L rescaled to unit |det| after each step). Returns (L, the
/// initial metric's worst rate).
fn minimax_metric(fs: &[DMatrix<f64>], mean: &DMatrix<f64>, rho: f64) -> Option<(DMatrix<f64>, f64)> {
    let n = mean.nrows();
    let mut starts = Vec::new();
    for frac in THETA_FRACTIONS {
        let theta0 = rho + frac * (1.0 - rho);
        starts.extend(lyapunov_series(mean, theta0));
        let own: Option<Vec<DMatrix<f64>>> = fs.iter().map(|f| lyapunov_series(f, theta0).map(|m| &m / m.trace())).collect();
        if let Some(own) = own {
            let k = own.len() as f64;
            starts.push(own.into_iter().fold(DMatrix::zeros(n, n), |a, m| a + m) / k);
        }
    }
    let mut best: Option<(DMatrix<f64>, f64)> = None;
    for m in starts {
        let Some(c) = Cholesky::new(m) else { continue };
        let l = c.l();
        if let Some(w) = worst_rate(&l, fs)
            && best.as_ref().is_none_or(|(_, b)| w < *b)
        {
            best = Some((l, w));
        }
    }
    let (mut l, initial) = best?;
    let normalise = |l: &mut DMatrix<f64>| {
        let d = l.determinant().abs();
        if d > 0.0 && d.is_finite() {
            *l /= d.powf(1.0 / n as f64);
        }
    };
    normalise(&mut l);
    let (mut m1, mut m2) = (DMatrix::<f64>::zeros(n, n), DMatrix::<f64>::zeros(n, n));
    let (mut best_l, mut best_w) = (l.clone(), initial);
    for step in 1..=DESCENT_STEPS {
        let Some(l_inv) = l.clone().try_inverse() else { break };
        let parts: Vec<(f64, DMatrix<f64>)> = fs
            .iter()
            .map(|f| {
                let g = l.transpose() * f * l_inv.transpose();
                let svd = g.clone().svd(true, true);
                let k = svd.singular_values.imax();
                let (u, vt) = (svd.u.as_ref().map(|u| u.column(k).into_owned()), svd.v_t.as_ref().map(|v| v.row(k).transpose()));
                let (Some(u), Some(v)) = (u, vt) else { return (svd.singular_values[k], DMatrix::zeros(n, n)) };
                // ∂σ_max/∂L for G = Lᵀ F L⁻ᵀ: F L⁻ᵀ v uᵀ − L⁻ᵀ v uᵀ G.
                let vu = &v * u.transpose();
                (svd.singular_values[k], f * l_inv.transpose() * &vu - l_inv.transpose() * &vu * &g)
            })
            .collect();
        let top = parts.iter().map(|p| p.0).fold(0.0, f64::max);
        if top < best_w {
            (best_l, best_w) = (l.clone(), top);
        }
        let weights: Vec<f64> = parts.iter().map(|p| (DESCENT_BETA * (p.0 - top)).exp()).collect();
        let total: f64 = weights.iter().sum();
        let mut grad = DMatrix::<f64>::zeros(n, n);
        for (w, (_, g)) in weights.iter().zip(&parts) {
            grad += g * (*w / total);
        }
        m1 = 0.9 * &m1 + 0.1 * &grad;
        m2 = 0.999 * &m2 + 0.001 * grad.component_mul(&grad);
        let (c1, c2) = (1.0 - 0.9f64.powi(step as i32), 1.0 - 0.999f64.powi(step as i32));
        l -= DMatrix::from_fn(n, n, |r, c| DESCENT_LR * (m1[(r, c)] / c1) / ((m2[(r, c)] / c2).sqrt() + 1e-12));
        normalise(&mut l);
    }
    Some((best_l, initial))
}

/// The common-metric small-gain check of `samples`, in the metric fitted to them (None
/// without samples, or when the mean F is not Schur stable, so no initial metric exists).
/// It says nothing beyond these samples: the metric was chosen to pass them.
pub fn common_metric(samples: &[NearSample]) -> Option<CommonMetric> {
    common_metric_held_out(samples, samples)
}

/// The metric fitted to `fit`, checked on `check` (every figure but `fitted_on` and
/// `fit_passing` is of `check`; the spectral radius and the JSR estimate are of both
/// together, properties of the samples, not of the metric). With `check` drawn
/// independently of `fit`, each check sample's pass is a fair trial of the metric.
pub fn common_metric_held_out(fit: &[NearSample], check: &[NearSample]) -> Option<CommonMetric> {
    let to_d = |x: &Mat12| DMatrix::from_column_slice(12, 12, x.as_slice());
    let fs: Vec<DMatrix<f64>> = fit.iter().map(|s| to_d(&s.f)).collect();
    let first = fs.first()?;
    if check.is_empty() {
        return None;
    }
    let mean = fs.iter().fold(DMatrix::zeros(first.nrows(), first.ncols()), |a, f| a + f) / fs.len() as f64;
    let rho = spectral_radius(&mean);
    if !(rho < 1.0) {
        return None;
    }
    let (l, initial_worst_rate) = minimax_metric(&fs, &mean, rho)?;
    let l_inv = l.clone().try_inverse()?;
    let sums_of = |set: &[NearSample]| -> (Vec<f64>, Vec<f64>) {
        let rates: Vec<f64> = set.iter().map(|s| metric_norm(&l, &l_inv, &to_d(&s.f))).collect();
        let gammas: Vec<f64> = set.iter().map(|s| s.rows.iter().map(|r| metric_norm(&l, &l_inv, &to_d(r))).sum::<f64>()).collect();
        (rates, gammas)
    };
    let (rates, gammas) = sums_of(check);
    let sums: Vec<f64> = rates.iter().zip(&gammas).map(|(r, g)| r + g).collect();
    let (fit_rates, fit_gammas) = sums_of(fit);
    let fit_passing = fit_rates.iter().zip(&fit_gammas).filter(|(r, g)| *r + *g < 1.0).count();
    let same = std::ptr::eq(fit, check);
    let all: Vec<DMatrix<f64>> = if same { fs.clone() } else { fs.iter().cloned().chain(check.iter().map(|s| to_d(&s.f))).collect() };
    let eig = (&l * l.transpose()).symmetric_eigenvalues();
    Some(CommonMetric {
        samples: check.len(),
        mean_spectral_radius: rho,
        max_spectral_radius: all.iter().map(spectral_radius).fold(0.0, f64::max),
        jsr_lower: jsr_lower(&all),
        initial_worst_rate,
        worst_rate: rates.iter().copied().fold(0.0, f64::max),
        mean_rate: rates.iter().sum::<f64>() / rates.len() as f64,
        worst_gamma: gammas.iter().copied().fold(0.0, f64::max),
        margin: 1.0 - sums.iter().copied().fold(0.0, f64::max),
        passing: sums.iter().filter(|s| **s < 1.0).count(),
        condition: eig.max() / eig.min(),
        fitted_on: fit.len(),
        fit_passing,
        passes: sums.iter().map(|s| *s < 1.0).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A non-normal stable matrix: its 2-norm exceeds 1, its spectral radius does not.
    fn shear(a: f64, s: f64) -> DMatrix<f64> {
        DMatrix::from_row_slice(2, 2, &[a, s, 0.0, a])
    }

    /// 12 × 12 with `b` in the top-left 2 × 2 block and 0.5 on the rest of the diagonal.
    fn embed(b: &DMatrix<f64>) -> Mat12 {
        let mut m = Mat12::identity() * 0.5;
        for r in 0..2 {
            for c in 0..2 {
                m[(r, c)] = b[(r, c)];
            }
        }
        m
    }

    #[test]
    fn the_series_solves_the_lyapunov_equation_and_contracts_the_matrix_it_was_built_from() {
        let f = shear(0.9, 3.0);
        assert!(top_singular_value(&f) > 1.0, "not a contraction in the Euclidean norm");
        let m = lyapunov_series(&f, 0.95).unwrap();
        // Fᵀ M F = θ₀² (M − I).
        let lhs = f.transpose() * &m * &f;
        let rhs = 0.95f64.powi(2) * (&m - DMatrix::identity(2, 2));
        assert!((lhs - rhs).norm() <= 1e-9 * m.norm(), "Lyapunov equation");
        let l = Cholesky::new(m).unwrap().l();
        let g = metric_norm(&l, &l.clone().try_inverse().unwrap(), &f);
        assert!(g < 0.95, "‖F‖_M = {g} ≥ θ₀");
        assert!(lyapunov_series(&f, 0.89).is_none(), "ρ(F) = 0.9 > θ₀: no metric");
    }

    #[test]
    fn the_target_frame_is_a_similarity_that_undoes_a_yaw_rotation_of_the_world() {
        let x = Mat12::from_fn(|i, j| ((i * 7 + j * 3) % 11) as f64 / 11.0 - 0.4);
        let y = target_frame(&x, 0.7);
        let spec = |m: &Mat12| {
            let mut v: Vec<f64> = m.complex_eigenvalues().iter().map(|c| c.norm()).collect();
            v.sort_by(f64::total_cmp);
            v
        };
        for (a, b) in spec(&x).iter().zip(spec(&y)) {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
        assert!((target_frame(&y, -0.7) - x).norm() < 1e-12);
        assert!((target_frame(&x, 0.0) - x).norm() < 1e-15);
        // A world-frame velocity coupling at yaw ψ reads as the same coupling in the
        // target frame: δp⁺ = δp + dt δv is rotation-invariant.
        let mut step = Mat12::identity();
        for k in 0..3 {
            step[(k, 3 + k)] = 0.02;
        }
        assert!((target_frame(&step, 1.3) - step).norm() < 1e-15);
    }

    #[test]
    fn the_minimax_metric_descends_to_the_joint_spectral_radius() {
        // Shears of both signs on one diagonal 0.8: every metric has ‖F_i‖_M ≥ 0.8, and the
        // metrics diag(1, ε) approach it (the JSR is 0.8). The initial series metrics stay
        // above it (0.84); the descent gets within 1e-3.
        let samples: Vec<NearSample> = [2.0, -2.0, 1.5, -1.0].iter().map(|s| NearSample { f: embed(&shear(0.8, *s)), rows: vec![Mat12::zeros()] }).collect();
        let c = common_metric(&samples).unwrap();
        assert!(c.initial_worst_rate > 0.83, "the start: {c:?}");
        assert!(c.worst_rate < 0.801 && c.worst_rate >= 0.8 - 1e-9 && c.margin > 0.19 && c.passing == 4, "{c:?}");
        assert!(c.jsr_lower < 1.0, "{c:?}");
        // The window's gain counts against the margin, in the same metric.
        let coupled: Vec<NearSample> = samples.iter().map(|s| NearSample { f: s.f, rows: vec![Mat12::identity() * 0.5] }).collect();
        let d = common_metric(&coupled).unwrap();
        assert!((d.worst_gamma - 0.5).abs() < 1e-9 && d.margin < 0.0, "γ = ‖0.5 I‖_M = 0.5: {d:?}");
    }

    #[test]
    fn a_held_out_check_fails_where_the_fitted_metric_does_not_carry_over() {
        // Fitted to upper shears, the metric stretches the second axis; a held-out lower
        // shear is then far from contracting in it (every one of them is Schur stable,
        // ρ = 0.8, and the fitted ones pass in-sample).
        let fit: Vec<NearSample> = [2.0, 1.5, 1.0].iter().map(|s| NearSample { f: embed(&shear(0.8, *s)), rows: vec![] }).collect();
        let check: Vec<NearSample> = [-3.0].iter().map(|s| NearSample { f: embed(&DMatrix::from_row_slice(2, 2, &[0.8, 0.0, *s, 0.8])), rows: vec![] }).collect();
        let in_sample = common_metric(&fit).unwrap();
        assert!(in_sample.passing == 3 && in_sample.margin > 0.0 && in_sample.fitted_on == 3, "{in_sample:?}");
        let held = common_metric_held_out(&fit, &check).unwrap();
        assert_eq!((held.samples, held.fitted_on, held.fit_passing), (1, 3, 3));
        assert!(held.passing == 0 && held.margin < 0.0 && held.passes == vec![false], "{held:?}");
        // Checked on samples like the fitted ones, it passes them.
        let like: Vec<NearSample> = [1.8, 1.2].iter().map(|s| NearSample { f: embed(&shear(0.8, *s)), rows: vec![] }).collect();
        let ok = common_metric_held_out(&fit, &like).unwrap();
        assert!(ok.passing == 2 && ok.passes == vec![true, true], "{ok:?}");
        assert!(common_metric_held_out(&fit, &[]).is_none() && common_metric_held_out(&[], &fit).is_none());
    }

    #[test]
    fn an_unstable_sample_fails_and_the_jsr_estimate_sees_a_destabilising_pair() {
        let mut samples: Vec<NearSample> = [0.3, -0.3].iter().map(|s| NearSample { f: embed(&shear(0.8, *s)), rows: vec![] }).collect();
        samples.push(NearSample { f: embed(&shear(1.05, 0.0)), rows: vec![] });
        let c = common_metric(&samples).unwrap();
        assert!(c.worst_rate >= 1.05 - 1e-9 && c.passing == 2 && c.margin < 0.0, "‖F‖_M ≥ ρ(F) = 1.05: {c:?}");
        // Two stable matrices whose product is not: [[0, 2], [0, 0.5]]-like pairs.
        let a = DMatrix::from_row_slice(2, 2, &[0.5, 2.0, 0.0, 0.5]);
        let b = DMatrix::from_row_slice(2, 2, &[0.5, 0.0, 2.0, 0.5]);
        assert!(jsr_lower(&[a, b]) > 1.0, "ρ(AB)^½ > 1 although ρ(A) = ρ(B) = 0.5");
        // A mean that is not Schur stable: no initial metric.
        assert!(common_metric(&[NearSample { f: embed(&shear(1.1, 0.0)), rows: vec![] }]).is_none());
    }
}
