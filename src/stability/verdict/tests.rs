//! The verdicts' statements and kinds.

use super::*;
use crate::stability::report::margin_summary;
use crate::stability::{Margin, NetScalars};

#[test]
fn a_skipped_sample_fails_a_sampled_verdict_and_every_line_names_its_kind() {
    let all = Coverage { evaluated: 40, skipped: 0, outside_tilt: 0, outside_yaw: 0 };
    let runs: Vec<usize> = (0..40).map(|i| i / 5).collect();
    let pass = RunCheck::of(&runs, &[true; 40], &[]);
    let v = Verdict::sampled("x > 0", VerdictKind::SampledModel, 40, &all, pass, "p");
    assert!(v.holds);
    assert!(v.statement.starts_with("HOLDS on the 40 sampled states in X̃"), "{}", v.statement);
    assert!(v.statement.contains("not over X̃") && v.statement.contains("sampled check of a model of the MPC"), "{}", v.statement);
    // One state that could not be evaluated: the verdict fails, whatever the others say.
    let one_skipped = Coverage { skipped: 1, ..all };
    let v = Verdict::sampled("x > 0", VerdictKind::SampledModel, 40, &one_skipped, RunCheck::of(&runs, &[true; 40], &[8]), "p");
    assert!(!v.holds);
    assert!(v.statement.starts_with("FAILS: 40 of 41") && v.statement.contains("1 could not be evaluated and count against it"), "{}", v.statement);
    // Nothing evaluated never holds.
    let none = Verdict::sampled("x > 0", VerdictKind::SampledFlown, 0, &Coverage::default(), RunCheck::of(&[], &[], &[]), "p");
    assert!(!none.holds && none.statement.contains("nothing is bounded"), "{}", none.statement);
    // States outside X̃ are said, not counted as passing.
    let outside = Coverage { outside_yaw: 7, ..all };
    let v = Verdict::sampled("x > 0", VerdictKind::SampledFlown, 40, &outside, pass, "p");
    assert!(v.holds && v.statement.contains("7 more lie outside X̃"), "{}", v.statement);
    assert!(v.line().contains("sampled check of the flown loop's linearisation"));
    let d = Verdict::domain_bound("A_δ < 1", false, None);
    assert!(!d.holds && d.statement.contains("bound over the domain"));
}

#[test]
fn the_near_target_verdict_holds_only_when_every_sample_passes_and_says_its_set() {
    use super::super::common_metric::CommonMetric;
    let metric = |passing: usize, margin: f64| CommonMetric {
        samples: 10,
        mean_spectral_radius: 0.95,
        max_spectral_radius: 0.97,
        jsr_lower: 0.97,
        initial_worst_rate: 1.1,
        worst_rate: 1.0 - margin,
        mean_rate: 0.96,
        worst_gamma: 1e-4,
        margin,
        passing,
        condition: 10.0,
        fitted_on: 12,
        fit_passing: 12,
        passes: (0..10).map(|i| i < passing).collect(),
    };
    // 22 samples near the target: 12 fitted (even runs), 10 held out (odd runs 1, 3, …, 19).
    let near = |m: Option<CommonMetric>, samples: usize, held_out: usize| NearTarget { radius_m: 0.15, speed_max_m_s: 0.5, samples, farther: 5, held_out, metric: m };
    let held_runs: Vec<usize> = (0..10).map(|i| 2 * i + 1).collect();
    let runs = |m: &CommonMetric| RunCheck::of(&held_runs, &m.passes, &[]);
    let good = metric(10, 0.01);
    let v = near(Some(good.clone()), 22, 10).verdict(0, runs(&good), "p");
    assert!(v.holds && v.kind == VerdictKind::SampledFlown, "{v:?}");
    assert!(v.statement.starts_with("HOLDS on the 10 held-out sampled states in X̃_near (metric fitted to 12 others)") && v.statement.contains("not over X̃_near") && v.statement.contains("5 more"), "{}", v.statement);
    assert!(v.statement.contains("none of the 10 independent runs (p, held out) fails it") && v.statement.contains("≤ 25.9 %"), "{}", v.statement);
    assert!(v.name.contains("0.15 m") && v.name.contains("0.5 m/s"), "{}", v.name);
    // One failing sample, a skipped one, no sample, no metric, nothing held out: never HOLDS.
    let bad = metric(9, -0.01);
    let f = near(Some(bad.clone()), 22, 10).verdict(0, runs(&bad), "p");
    assert!(!f.holds && f.runs.is_some_and(|r| r.failing == 1 && r.runs == 10), "{f:?}");
    let skipped = near(Some(good.clone()), 22, 10).verdict(1, RunCheck::of(&held_runs, &good.passes, &[4]), "p");
    assert!(!skipped.holds && skipped.statement.contains("count against it") && skipped.runs.is_some_and(|r| r.failing == 1 && r.runs == 11), "{}", skipped.statement);
    let none = RunCheck::of(&[], &[], &[]);
    assert!(!near(None, 0, 0).verdict(0, none, "p").holds);
    assert!(near(None, 3, 1).verdict(0, none, "p").statement.contains("not Schur stable"));
    let unheld = near(None, 3, 0).verdict(0, none, "p");
    assert!(!unheld.holds && unheld.statement.contains("none left to check it on"), "{}", unheld.statement);
}

#[test]
fn the_run_level_bound_counts_runs_not_states() {
    // Five states from runs 0, 0, 1, 2, 2; one fails in run 2; run 3 could not be evaluated.
    let r = RunCheck::of(&[0, 0, 1, 2, 2], &[true, true, true, false, true], &[3]);
    assert_eq!((r.runs, r.failing), (4, 2));
    assert!((r.rate_upper - crate::eval::stats::binomial_upper(2, 4, RUN_CONFIDENCE)).abs() < 1e-15);
    // Every state of 32 runs passing: 1 − 0.05^{1/32}, whatever the states per run.
    let ok = RunCheck::of(&(0..160).map(|i| i / 5).collect::<Vec<_>>(), &[true; 160], &[]);
    assert_eq!((ok.runs, ok.failing), (32, 0));
    assert!((ok.rate_upper - (1.0 - 0.05f64.powf(1.0 / 32.0))).abs() < 1e-12, "{ok:?}");
    assert!(ok.sentence("q").contains("none of the 32 independent runs (q) fails it: at 95 % confidence a fresh run fails it with probability ≤ 8.9 %"), "{}", ok.sentence("q"));
    assert_eq!(RunCheck::of(&[0, 1], &[false, false], &[]).sentence("q"), "all 2 independent runs (q) fail it");
}

#[test]
fn a_skipped_sample_fails_the_margin_report_itself() {
    // The JSON's `holds` of each margin form, not only the printed verdict.
    let net = NetScalars { a_delta: 0.1, b_delta: 1.0, l_gamma: 1.0, l_psi: 1.0, memoryless: false };
    let good = Margin { a_delta: 0.1, b_delta: 1.0, gamma_z: 0.01, gamma_x: 0.01, s: 0.5, spectral: 0.5 };
    assert!(margin_summary(&net, &[good, good], 0.3, 0).holds);
    let m = margin_summary(&net, &[good, good], 0.3, 1);
    assert!(!m.holds);
    assert!(m.blocking.as_deref().is_some_and(|b| b.contains("1 sampled states could not be evaluated")), "{:?}", m.blocking);
}
