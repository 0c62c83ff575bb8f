//! Confidence intervals for evaluation results: a rate (collisions, successes) gets a
//! Wilson score interval, a mean (final error) a Student-t interval. Both are 95 % by
//! default; a comparison is decided when the intervals do not overlap.

/// The standard normal quantile Φ⁻¹(0.975).
pub const Z_975: f64 = 1.959_963_984_540_054;

/// A two-sided interval.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Interval {
    /// The point estimate.
    pub estimate: f64,
    /// Lower end.
    pub lo: f64,
    /// Upper end.
    pub hi: f64,
}

impl Interval {
    /// True when the two intervals share no point.
    pub fn disjoint(&self, other: &Interval) -> bool {
        self.hi < other.lo || other.hi < self.lo
    }
}

/// The 95 % Wilson score interval of `k` successes in `n` trials (Wilson 1927); for
/// n = 0 the whole of [0, 1].
pub fn wilson(k: usize, n: usize) -> Interval {
    if n == 0 {
        return Interval { estimate: f64::NAN, lo: 0.0, hi: 1.0 };
    }
    let (k, n) = (k as f64, n as f64);
    let z = Z_975;
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    // At k = 0 (k = n) the lower (upper) end is 0 (1) exactly; rounding would leave 1e-18.
    let lo = if k == 0.0 { 0.0 } else { (centre - half).max(0.0) };
    let hi = if k == n { 1.0 } else { (centre + half).min(1.0) };
    Interval { estimate: p, lo, hi }
}

/// P(X ≤ k) for X ~ Binomial(n, p), summed in log space (no underflow at large n).
pub fn binomial_cdf(k: usize, n: usize, p: f64) -> f64 {
    if k >= n || p <= 0.0 {
        return 1.0;
    }
    if p >= 1.0 {
        return 0.0;
    }
    // ln pmf(i) from ln pmf(0) = n ln(1 − p) by the ratio (n − i)/(i + 1) · p/(1 − p).
    // A running log-sum-exp: `top` the largest term so far, `sum` the terms scaled by it.
    let (lq, lr) = ((1.0 - p).ln(), (p / (1.0 - p)).ln());
    let (mut l, mut top, mut sum) = (n as f64 * lq, f64::NEG_INFINITY, 0.0);
    for i in 0..=k {
        if l > top {
            sum = sum * (top - l).exp() + 1.0;
            top = l;
        } else {
            sum += (l - top).exp();
        }
        l += ((n - i) as f64 / (i + 1) as f64).ln() + lr;
    }
    (top + sum.ln()).exp().min(1.0)
}

/// The one-sided Clopper–Pearson upper confidence bound on a failure probability from
/// `failures` in `n` independent trials: the p at which P(X ≤ failures) = 1 − `confidence`
/// (at 0 failures 1 − (1 − confidence)^{1/n}); the whole of 1 for n = 0 or all failing.
/// With probability at least `confidence` over the trials, the true probability is below it.
pub fn binomial_upper(failures: usize, n: usize, confidence: f64) -> f64 {
    if n == 0 || failures >= n {
        return 1.0;
    }
    let beta = 1.0 - confidence;
    if failures == 0 {
        return 1.0 - beta.powf(1.0 / n as f64);
    }
    // The CDF falls in p: bisect to double precision.
    let (mut lo, mut hi) = (failures as f64 / n as f64, 1.0);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if binomial_cdf(failures, n, mid) > beta {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    hi
}

/// t₀.₉₇₅ for 1..=30 degrees of freedom (standard tables).
const T_975: [f64; 30] = [
    12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281, 2.2010, 2.1788, 2.1604, 2.1448, 2.1314,
    2.1199, 2.1098, 2.1009, 2.0930, 2.0860, 2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423,
];

/// The Cornish–Fisher expansion of t₀.₉₇₅ in 1/dof (Abramowitz & Stegun 26.7.5).
fn t_975_expansion(dof: usize) -> f64 {
    let (z, v) = (Z_975, dof as f64);
    let (z3, z5, z7, z9) = (z.powi(3), z.powi(5), z.powi(7), z.powi(9));
    z + (z3 + z) / (4.0 * v)
        + (5.0 * z5 + 16.0 * z3 + 3.0 * z) / (96.0 * v * v)
        + (3.0 * z7 + 19.0 * z5 + 17.0 * z3 - 15.0 * z) / (384.0 * v.powi(3))
        + (79.0 * z9 + 776.0 * z7 + 1482.0 * z5 - 1920.0 * z3 - 945.0 * z) / (92160.0 * v.powi(4))
}

/// Student's t quantile t₀.₉₇₅ with `dof` degrees of freedom: the table up to 30, the
/// expansion above (its error there is below 1e-5).
pub fn t_975(dof: usize) -> f64 {
    match dof {
        0 => f64::INFINITY,
        1..=30 => T_975[dof - 1],
        _ => t_975_expansion(dof),
    }
}

/// The 95 % Student-t interval of the mean of `xs` (sample standard deviation, n − 1
/// degrees of freedom); a single value gives an unbounded interval.
pub fn mean_interval(xs: &[f64]) -> Interval {
    let n = xs.len();
    if n == 0 {
        return Interval { estimate: f64::NAN, lo: f64::NAN, hi: f64::NAN };
    }
    let mean = xs.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return Interval { estimate: mean, lo: f64::NEG_INFINITY, hi: f64::INFINITY };
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    let half = t_975(n - 1) * (var / n as f64).sqrt();
    Interval { estimate: mean, lo: mean - half, hi: mean + half }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t_quantiles_match_the_tables() {
        // Exact closed forms at 1 and 2 degrees of freedom.
        assert!((t_975(1) - (std::f64::consts::PI * 0.475).tan()).abs() < 1e-4);
        assert!((t_975(2) - 0.95 * (2.0f64 / (4.0 * 0.975 * 0.025)).sqrt()).abs() < 1e-4);
        // The expansion agrees with the table where they meet and with further table
        // values (NIST/SEMATECH e-Handbook 1.3.6.7.2): 40 → 2.0211, 60 → 2.0003, 100 → 1.9840.
        assert!((t_975_expansion(30) - t_975(30)).abs() < 1e-4, "{}", t_975_expansion(30));
        for (dof, want) in [(40, 2.0211), (60, 2.0003), (100, 1.9840)] {
            assert!((t_975(dof) - want).abs() < 1e-4, "dof {dof}: {}", t_975(dof));
        }
        assert!((t_975(1_000_000) - Z_975).abs() < 1e-5);
        assert!((1..200).all(|d| t_975(d + 1) < t_975(d)), "not decreasing");
    }

    #[test]
    fn wilson_intervals_match_hand_values() {
        // 0 of 100: [0, z²/(n + z²)] = [0, 0.0370].
        let w = wilson(0, 100);
        assert_eq!(w.lo, 0.0);
        assert!((w.hi - 0.036_994).abs() < 1e-5, "{w:?}");
        // 46 of 100: [0.3656, 0.5573].
        let w = wilson(46, 100);
        assert!((w.lo - 0.365_6).abs() < 1e-4 && (w.hi - 0.557_3).abs() < 1e-4, "{w:?}");
        // 3 of 300: [0.0034, 0.0290] (≤ 1 % is not decided by 300 episodes at 3 hits).
        let w = wilson(3, 300);
        assert!((w.lo - 0.003_4).abs() < 1e-4 && (w.hi - 0.029_0).abs() < 1e-4, "{w:?}");
        assert_eq!(wilson(0, 0).hi, 1.0);
    }

    #[test]
    fn clopper_pearson_bounds_match_tables_and_cover() {
        // 0 of n: 1 − 0.05^{1/n} (the "rule of three": ≈ 3/n); 0 of 32 → 8.94 %.
        assert!((binomial_upper(0, 32, 0.95) - 0.089_37).abs() < 1e-4, "{}", binomial_upper(0, 32, 0.95));
        assert!((binomial_upper(0, 1000, 0.95) * 1000.0 - 2.9912).abs() < 1e-3);
        // Tabulated one-sided 95 % upper limits (e.g. the 0.95 quantile of Beta(k + 1, n − k)):
        // 1 of 10 → 0.3942, 2 of 32 → 0.1839, 5 of 100 → 0.1023.
        for (k, n, want) in [(1, 10, 0.394_2), (2, 32, 0.183_9), (5, 100, 0.102_3)] {
            let u = binomial_upper(k, n, 0.95);
            assert!((u - want).abs() < 2e-4, "{k} of {n}: {u}");
            // At the bound the observed count is exactly the 5 % tail.
            assert!((binomial_cdf(k, n, u) - 0.05).abs() < 1e-9);
        }
        assert_eq!(binomial_upper(3, 3, 0.95), 1.0);
        assert_eq!(binomial_upper(0, 0, 0.95), 1.0);
        // Coverage: with a true rate of 4 % and 40 trials, the bound lies below the truth in at
        // most 5 % of repetitions (a seeded generator, 4000 repetitions; exact coverage of a
        // Clopper–Pearson bound is at least 95 %).
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12345);
        let misses = (0..4000)
            .filter(|_| {
                let k = (0..40).filter(|_| rng.random::<f64>() < 0.04).count();
                binomial_upper(k, 40, 0.95) < 0.04
            })
            .count();
        assert!(misses <= 4000 / 20, "{misses} of 4000 bounds below the true rate");
        // And it is not vacuous: most bounds are well below 1.
        assert!(binomial_upper(1, 40, 0.95) < 0.12);
    }

    #[test]
    fn mean_interval_matches_a_hand_computation() {
        // xs = 1..=5: mean 3, s = √2.5, half = t(4) · s/√5 = 2.7764 · 0.7071 = 1.9632.
        let i = mean_interval(&[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(i.estimate, 3.0);
        assert!((i.hi - i.estimate - 1.963_2).abs() < 2e-3, "{i:?}");
        assert!((i.estimate - i.lo - 1.963_2).abs() < 2e-3, "{i:?}");
        assert!(mean_interval(&[2.0]).hi.is_infinite());
        let (a, b) = (mean_interval(&[0.0, 0.1, 0.2]), mean_interval(&[5.0, 5.1, 5.2]));
        assert!(a.disjoint(&b) && !a.disjoint(&a));
    }
}
