//! The verdicts of `stac certify`: what each says, of what kind (a bound over the domain or a
//! sampled check, of the paper's model of the MPC or of the flown loop), on how many states,
//! and at the level of its independent runs (the Clopper–Pearson bound ε on a fresh run).

use serde::Serialize;

use super::report::{BlockReport, MarginReport};
use super::tight_report::{LocalReport, TightReport};

/// What kind of statement a verdict is (none may claim more than it proved).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum VerdictKind {
    /// A bound over every input of X̃ (the network's constants).
    DomainBound,
    /// The paper's model of the MPC (Lemma 3: the DRE gain's closed loop) evaluated at
    /// sampled states of the flown loop.
    SampledModel,
    /// The flown controller's own linearisation evaluated at sampled states.
    SampledFlown,
}

impl VerdictKind {
    /// The words every verdict line carries.
    pub fn describe(self) -> &'static str {
        match self {
            VerdictKind::DomainBound => "bound over the domain",
            VerdictKind::SampledModel => "sampled check of a model of the MPC",
            VerdictKind::SampledFlown => "sampled check of the flown loop's linearisation",
        }
    }

    /// The one word of the summary table's kind column.
    pub fn word(self) -> &'static str {
        match self {
            VerdictKind::DomainBound => "domain",
            VerdictKind::SampledModel => "model",
            VerdictKind::SampledFlown => "flown",
        }
    }

    /// The kind as the summary's verdict line says it.
    pub fn phrase(self) -> &'static str {
        match self {
            VerdictKind::DomainBound => "over X̃",
            VerdictKind::SampledModel => "sampled, MPC model",
            VerdictKind::SampledFlown => "sampled, flown loop",
        }
    }
}

/// The sampled states behind the verdicts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Coverage {
    /// Sampled states in X̃ that were evaluated.
    pub evaluated: usize,
    /// Sampled states in X̃ that could not be (a hover fallback, a failed DARE): they count
    /// against every sampled verdict.
    pub skipped: usize,
    /// Sampled states whose history leaves X̃ by tilt ...
    pub outside_tilt: usize,
    /// ... or by yaw error; not covered.
    pub outside_yaw: usize,
}

/// One verdict: what it says, of what kind, on how many states.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Verdict {
    /// What is checked ("Theorem 2, sound block constants: s > 0").
    pub name: String,
    /// Its kind.
    pub kind: VerdictKind,
    /// Whether it holds (a sampled verdict: on every evaluated state, none skipped).
    pub holds: bool,
    /// States that pass (sampled kinds; 0 for a domain bound).
    pub passed: usize,
    /// The sentence printed after the name.
    pub statement: String,
    /// What blocks it, when it fails and the report knows.
    pub blocked_by: Option<String>,
    /// A sampled verdict at the level of its independent runs (None for a domain bound).
    pub runs: Option<RunCheck>,
    /// A short name for the summary's table (at most 38 characters).
    #[serde(skip)]
    pub label: String,
    /// The states a sampled verdict checks (0 for a domain bound).
    #[serde(skip)]
    pub checked: usize,
    /// The value a domain bound rests on ("A_δ = 7.475e-1").
    #[serde(skip)]
    pub value: Option<String>,
}

/// The confidence of the run-level bound every sampled verdict carries.
pub const RUN_CONFIDENCE: f64 = 0.95;

/// A sampled verdict at the level of its independent draws. The sampled states
/// come from `--samples` environments that fly independently (each its own reset and noise
/// streams), `--snapshots` states each, so the environments, not the states, are the
/// independent trials. A run *fails* a check when one of its sampled states in X̃ fails it
/// or cannot be evaluated. From F failing runs of R, the one-sided Clopper–Pearson bound
/// ε says: with confidence [`RUN_CONFIDENCE`] over the sampling, a fresh run of the same
/// protocol (preset, resets, steps, snapshots) fails with probability ≤ ε. That is what a
/// sampled HOLDS proves beyond its own states, and what a larger fresh sample can test: it
/// contradicts the bound only if its failing fraction lies clearly above ε.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct RunCheck {
    /// Independent runs with at least one sampled state in X̃.
    pub runs: usize,
    /// Runs with a failing (or unevaluated) sampled state in X̃.
    pub failing: usize,
    /// The bound ε on a fresh run's failure probability, at [`RUN_CONFIDENCE`].
    pub rate_upper: f64,
}

impl RunCheck {
    /// From each evaluated state's run and whether it passed, and the runs of states that
    /// could not be evaluated (each fails its run).
    pub fn of(runs_of: &[usize], passes: &[bool], unevaluated: &[usize]) -> Self {
        use std::collections::BTreeSet;
        assert_eq!(runs_of.len(), passes.len(), "one run index per sampled state");
        let all: BTreeSet<usize> = runs_of.iter().chain(unevaluated).copied().collect();
        let bad: BTreeSet<usize> = runs_of.iter().zip(passes).filter(|(_, p)| !**p).map(|(r, _)| *r).chain(unevaluated.iter().copied()).collect();
        Self { runs: all.len(), failing: bad.len(), rate_upper: crate::eval::stats::binomial_upper(bad.len(), all.len(), RUN_CONFIDENCE) }
    }

    /// The sentence a verdict line carries; `protocol` says what a run is.
    pub fn sentence(&self, protocol: &str) -> String {
        let pct = 100.0 * self.rate_upper;
        let conf = 100.0 * RUN_CONFIDENCE;
        if self.runs == 0 {
            return "no independent run reached X̃: nothing is bounded".to_string();
        }
        if self.failing == self.runs {
            return format!("all {} independent runs ({protocol}) fail it", self.runs);
        }
        let head = if self.failing == 0 { format!("none of the {} independent runs ({protocol}) fails it", self.runs) } else { format!("{} of the {} independent runs ({protocol}) fail it", self.failing, self.runs) };
        format!("{head}: at {conf:.0} % confidence a fresh run fails it with probability ≤ {pct:.1} %")
    }
}

impl Verdict {
    /// A bound over the domain; `value` is what it rests on ("A_δ = 7.475e-1").
    pub(crate) fn domain_bound(name: &str, holds: bool, value: Option<String>) -> Self {
        let detail = value.as_ref().map_or(String::new(), |v| format!(", {v}"));
        let statement = format!("{} ({}{})", if holds { "HOLDS" } else { "FAILS" }, VerdictKind::DomainBound.describe(), detail);
        Self { name: name.to_string(), kind: VerdictKind::DomainBound, holds, passed: 0, statement, blocked_by: None, runs: None, label: name.to_string(), checked: 0, value }
    }

    pub(crate) fn sampled(name: &str, kind: VerdictKind, passed: usize, c: &Coverage, runs: RunCheck, protocol: &str) -> Self {
        let total = c.evaluated + c.skipped;
        let holds = c.evaluated > 0 && c.skipped == 0 && passed == c.evaluated;
        let mut statement = if holds {
            format!("HOLDS on the {total} sampled states in X̃ of the flown loop, not over X̃ ({})", kind.describe())
        } else {
            format!("FAILS: {passed} of {total} sampled states in X̃ pass ({})", kind.describe())
        };
        if c.skipped > 0 {
            statement += &format!("; {} could not be evaluated and count against it", c.skipped);
        }
        let out = c.outside_tilt + c.outside_yaw;
        if out > 0 {
            statement += &format!("; {out} more lie outside X̃, not covered");
        }
        statement += &format!("; {}", runs.sentence(protocol));
        Self { name: name.to_string(), kind, holds, passed, statement, blocked_by: None, runs: Some(runs), label: name.to_string(), checked: total, value: None }
    }

    /// With the summary table's short name.
    pub(crate) fn labelled(mut self, label: &str) -> Self {
        self.label = label.to_string();
        self
    }

    fn blocked(mut self, why: Option<String>) -> Self {
        if !self.holds {
            self.blocked_by = why;
        }
        self
    }

    /// `name: statement`.
    pub fn line(&self) -> String {
        format!("{}: {}", self.name, self.statement)
    }
}

/// The common-metric check within `[stability.domain] near_radius_m` of the target.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct NearTarget {
    /// r \[m\].
    pub radius_m: f64,
    /// v̄ [m/s].
    pub speed_max_m_s: f64,
    /// Sampled states in X̃ within r of the target (the check's samples).
    pub samples: usize,
    /// Sampled states in X̃ farther away (not covered by it).
    pub farther: usize,
    /// Of `samples`, those of the held-out runs (odd environment index) the metric is
    /// checked on; the others (even) are the ones it is fitted to.
    pub held_out: usize,
    /// The check (None without samples on both sides, or when the fitted samples' mean
    /// Jacobian is not Schur stable).
    pub metric: Option<super::common_metric::CommonMetric>,
}

impl NearTarget {
    /// The verdict: the metric is fitted to the even runs' samples and checked on the odd
    /// runs' (`runs` is over the odd runs), so its bound is not one the fit chose.
    pub(super) fn verdict(&self, skipped: usize, runs: RunCheck, protocol: &str) -> Verdict {
        let kind = VerdictKind::SampledFlown;
        let name = format!("flown loop's small gain in one metric within {} m of the target at ≤ {} m/s (1 − ρ − γ > 0)", self.radius_m, self.speed_max_m_s);
        let passed = self.metric.as_ref().map_or(0, |m| m.passing);
        let holds = self.held_out > 0 && skipped == 0 && passed == self.held_out && self.metric.is_some();
        let fitted = self.samples - self.held_out;
        let mut statement = match (&self.metric, holds) {
            (Some(m), true) => format!(
                "HOLDS on the {} held-out sampled states in X̃_near (metric fitted to {fitted} others), s = {:.2e} (worst ρ = {:.5}, γ = {:.2e}, κ(M) = {:.1e}); not over X̃_near ({})",
                self.held_out, m.margin, m.worst_rate, m.worst_gamma, m.condition, kind.describe()
            ),
            (Some(m), false) => format!(
                "FAILS: {passed} of {} held-out sampled states in X̃_near pass (metric fitted to {fitted} others, {} of which pass), worst ρ = {:.5} (spectral radius ≤ {:.5}, joint spectral radius ≥ {:.5} over all {}), γ = {:.2e} ({})",
                self.held_out, m.fit_passing, m.worst_rate, m.max_spectral_radius, m.jsr_lower, self.samples, m.worst_gamma, kind.describe()
            ),
            (None, _) if self.samples == 0 => format!("FAILS: no sampled state lies in X̃_near, nothing was checked ({})", kind.describe()),
            (None, _) if self.held_out == 0 || fitted == 0 => format!("FAILS: the {} samples in X̃_near are all from {} runs, none left to {} ({})", self.samples, if fitted == 0 { "held-out" } else { "fitted" }, if fitted == 0 { "fit a metric to" } else { "check it on" }, kind.describe()),
            (None, _) => format!("FAILS: the mean flown Jacobian of the {fitted} fitted samples in X̃_near is not Schur stable, no metric of the family exists ({})", kind.describe()),
        };
        if skipped > 0 {
            statement += &format!("; {skipped} sampled states could not be evaluated and count against it");
        }
        if self.farther > 0 {
            statement += &format!("; {} more sampled states in X̃ lie outside X̃_near, not covered", self.farther);
        }
        statement += &format!("; {}", runs.sentence(&format!("{protocol}, held out")));
        let label = "one metric near target: 1 − ρ − γ > 0".to_string();
        Verdict { name, kind, holds, passed, statement, blocked_by: None, runs: Some(runs), label, checked: self.held_out, value: None }
    }
}

/// Which independent run each sampled state came from, per group of verdicts, and the
/// flown loop's per-sample results (the run-level bounds' inputs).
#[derive(Default)]
pub(super) struct SampleRuns {
    /// What a run is ("training resets, 100 steps, 5 snapshots").
    pub(super) protocol: String,
    /// The run of each evaluated state in X̃ (aligned with the MPC-side constants).
    pub(super) evaluated: Vec<usize>,
    /// The runs of states in X̃ that could not be evaluated.
    pub(super) unevaluated: Vec<usize>,
    /// The run of each state with a flown-loop sample, and its s_loc > 0, ρ(whole step) < 1.
    pub(super) flown: Vec<usize>,
    pub(super) flown_certified: Vec<bool>,
    pub(super) flown_stable: Vec<bool>,
    /// Runs of evaluated states without a flown-loop sample (they fail the flown verdicts).
    pub(super) flown_missing: Vec<usize>,
    /// The run of each held-out state in X̃_near.
    pub(super) near_held_out: Vec<usize>,
    /// The run of each sample with a measured metric shift, and of those whose next
    /// state could not be evaluated.
    pub(super) shift_measured: Vec<usize>,
    pub(super) shift_unevaluated: Vec<usize>,
}

/// Every verdict of a report, in the order printed.
#[allow(clippy::too_many_arguments)]
pub(super) fn verdicts(
    runs: &SampleRuns,
    c: &Coverage,
    block: Option<&BlockReport>,
    net_tight: &super::tight::NetworkTight,
    sound: &MarginReport,
    paper: &MarginReport,
    tight: &TightReport,
    local: &LocalReport,
    near: &NearTarget,
    memoryless: bool,
) -> Vec<Verdict> {
    let mut v = Vec::new();
    if let Some(b) = block {
        let a = b.a_delta[1];
        v.push(Verdict::domain_bound("Theorem 1, sound block constants: A_δ < 1", a < 1.0, Some(format!("A_δ = {a:.3e}"))).labelled("Theorem 1, sound, |·|_max: A_δ < 1"));
    }
    if let Some(t) = &net_tight.block {
        let a = t.a_delta;
        v.push(Verdict::domain_bound("Theorem 1, tight block constants: A_δ < 1", a < 1.0, Some(format!("A_δ = {a:.3e}"))).labelled("Theorem 1, tight, |·|₂,∞: A_δ < 1"));
    }
    let protocol = runs.protocol.as_str();
    let model_runs = |passes: &[bool]| RunCheck::of(&runs.evaluated, passes, &runs.unevaluated);
    let forms: &[(&str, &str, &MarginReport)] = if memoryless { &[("memoryless", "memoryless", sound)] } else { &[("sound block constants", "sound", sound), ("paper block constants", "paper", paper)] };
    for (name, short, m) in forms {
        let verdict = Verdict::sampled(&format!("Theorem 2, {name}: s > 0 (metric shift left out)"), VerdictKind::SampledModel, m.certified_samples, c, model_runs(&m.passes), protocol);
        v.push(verdict.labelled(&format!("Theorem 2, {short} constants: s > 0")).blocked(m.blocking.clone()));
    }
    if !memoryless {
        let r = model_runs(&tight.margin.passes);
        v.push(Verdict::sampled("Theorem 2's form, tight constants: s > 0 (metric shift left out)", VerdictKind::SampledModel, tight.margin.certified_samples, c, r, protocol).labelled("Theorem 2's form, tight: s > 0").blocked(tight.margin.blocking.clone()));
    }
    let orders = tight.static_orders_remaining;
    let static_why = (orders > 0.0).then(|| format!("γ must shrink by 10^{orders:.3} at the worst sampled state"));
    let r = model_runs(&tight.static_passes);
    v.push(Verdict::sampled("static-map small gain 1 − ρ − γ > 0 (tight constants, metric shift left out)", VerdictKind::SampledModel, tight.static_certified, c, r, protocol).labelled("static small gain: 1 − ρ − γ > 0").blocked(static_why));
    let shifted = Coverage { evaluated: tight.shift_measured, skipped: c.skipped + tight.shift_unevaluated, ..*c };
    let unevaluated: Vec<usize> = runs.unevaluated.iter().chain(&runs.shift_unevaluated).copied().collect();
    let r = RunCheck::of(&runs.shift_measured, &tight.shift_passes, &unevaluated);
    let shift_why = (tight.shift_measured > 0).then(|| {
        format!(
            "the metric shift c is {:.5}–{:.5} against a contraction slack 1 − ρ ≤ {:.2e}; 1 − c (ρ + γ) is {:.3e} at the best sample",
            tight.shift.min,
            tight.shift.max,
            1.0 - tight.rho.min,
            tight.shift_s.max
        )
    });
    let mut sv = Verdict::sampled("static-map small gain with the metric shift 1 − c (ρ + γ) > 0 (tight constants)", VerdictKind::SampledModel, tight.shift_certified, &shifted, r, protocol).labelled("static, metric shift: 1 − c(ρ + γ) > 0").blocked(shift_why);
    if tight.shift_ended > 0 {
        sv.statement += &format!("; {} sampled states ended their episode and have no next step, left out", tight.shift_ended);
    }
    v.push(sv);
    let flown = Coverage { evaluated: local.samples, skipped: c.skipped + c.evaluated.saturating_sub(local.samples), ..*c };
    let unevaluated: Vec<usize> = runs.unevaluated.iter().chain(&runs.flown_missing).copied().collect();
    let flown_runs = |passes: &[bool]| RunCheck::of(&runs.flown, passes, &unevaluated);
    v.push(Verdict::sampled("local certificate of the flown loop s_loc > 0", VerdictKind::SampledFlown, local.certified, &flown, flown_runs(&runs.flown_certified), protocol).labelled("local certificate: s_loc > 0"));
    v.push(Verdict::sampled("flown whole step's linearisation Schur stable (ρ < 1)", VerdictKind::SampledFlown, local.loop_stable, &flown, flown_runs(&runs.flown_stable), protocol).labelled("whole step Schur stable: ρ < 1"));
    let near_passes: Vec<bool> = near.metric.as_ref().map_or_else(|| vec![false; runs.near_held_out.len()], |m| m.passes.clone());
    // Only the held-out (odd) runs are the check's trials; an unevaluated state of a fitted
    // run still fails the verdict (through `flown.skipped`), not a trial.
    let held_out_unevaluated: Vec<usize> = unevaluated.iter().copied().filter(|r| r % 2 == 1).collect();
    let near_runs = RunCheck::of(&runs.near_held_out, &near_passes, &held_out_unevaluated);
    v.push(near.verdict(flown.skipped, near_runs, protocol));
    v
}

#[cfg(test)]
mod tests;
