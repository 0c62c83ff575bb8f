//! The default report of `stac certify`: one screen built from the [`CertifyReport`] (no
//! text is re-parsed). A header, the domain and the states it covers, what each kind of
//! verdict means, a table of the verdicts (kind, result, the states that pass, the runs that
//! fail and the bound ε on a fresh run failing, a footnote on what blocks it), the orders
//! remaining, the measured spread, and last one line saying what holds and of what kind.

use std::fmt::Write;

use super::certify::{CertifyReport, RUN_CONFIDENCE, Verdict, VerdictKind};

/// The widest line the summary prints (characters).
pub const WIDTH: usize = 120;

/// `text` broken at spaces into lines of at most [`WIDTH`] characters, the first prefixed
/// by `first`, the others by `rest`; each line ends in a newline.
fn wrap(text: &str, first: &str, rest: &str) -> String {
    let mut out = String::new();
    let mut line = first.to_string();
    let mut words = 0;
    for word in text.split_whitespace() {
        if words > 0 && line.chars().count() + 1 + word.chars().count() > WIDTH {
            out += &line;
            out.push('\n');
            line = rest.to_string();
            words = 0;
        }
        if words > 0 {
            line.push(' ');
        }
        line += word;
        words += 1;
    }
    out += &line;
    out.push('\n');
    out
}

/// "HOLDS" / "FAILS" as the table prints them.
fn result_word(v: &Verdict) -> &'static str {
    if v.holds { "HOLDS" } else { "FAILS" }
}

/// The states column: the value a domain bound rests on, or passing / checked states.
fn states_cell(v: &Verdict) -> String {
    match v.kind {
        VerdictKind::DomainBound => v.value.clone().unwrap_or_default(),
        _ => format!("{} / {}", v.passed, v.checked),
    }
}

/// The runs and ε columns of a sampled verdict.
fn runs_cells(v: &Verdict) -> (String, String) {
    match &v.runs {
        Some(r) if r.runs > 0 => (format!("{} / {}", r.failing, r.runs), format!("{:.1} %", 100.0 * r.rate_upper)),
        Some(_) => ("no run".into(), "—".into()),
        None => ("—".into(), "—".into()),
    }
}

/// The short report (at most 30 lines of at most [`WIDTH`] characters, the last the verdict).
pub fn summary(r: &CertifyReport) -> String {
    let mut s = String::new();
    let head = format!("stability certificate of {} ({})", r.model, if r.memoryless { "memoryless network" } else { "δISS Transformer" });
    s += &wrap(&head, "", "  ");
    let _ = writeln!(s, "domain {}", r.domain.describe());
    let c = &r.coverage;
    let _ = writeln!(
        s,
        "  {} sampled states in X̃ ({} not evaluable: they fail every sampled verdict); {} outside X̃ (not covered)",
        c.evaluated + c.skipped,
        c.skipped,
        c.outside_tilt + c.outside_yaw
    );
    let _ = writeln!(s, "kind: domain = a bound over every input of X̃; model = the paper's model of the MPC (the DRE gain's loop) and");
    let _ = writeln!(s, "      flown = the flown loop's linearisation, both at the sampled states: a sampled HOLDS holds there, not over X̃");
    if !r.memoryless {
        let _ = writeln!(s, "norms: sound and paper block constants in |·|_max (entrywise), tight ones in |·|₂,∞ (largest row ℓ2 norm)");
    }
    let _ = writeln!(s, "runs: independent runs (one per sampled environment) failing it; ε: {:.0} % bound on a fresh run failing it", 100.0 * RUN_CONFIDENCE);
    let _ = writeln!(s, "  {:<38} {:<6} {:<6} {:<14} {:<10} {}", "verdict", "kind", "result", "states pass", "runs fail", "ε");
    let mut notes: Vec<String> = Vec::new();
    for v in &r.verdicts {
        let (runs, eps) = runs_cells(v);
        let note = v.blocked_by.as_ref().map(|why| {
            let k = notes.iter().position(|n| n == why).unwrap_or_else(|| {
                notes.push(why.clone());
                notes.len() - 1
            });
            format!("[{}]", k + 1)
        });
        let row = format!("  {:<38} {:<6} {:<6} {:<14} {:<10} {:<8} {}", v.label, v.kind.word(), result_word(v), states_cell(v), runs, eps, note.unwrap_or_default());
        let _ = writeln!(s, "{}", row.trim_end());
    }
    for (k, n) in notes.iter().enumerate() {
        s += &wrap(&format!("[{}] blocked by: {n}", k + 1), "  ", "      ");
    }
    let t = &r.tight;
    let _ = writeln!(
        s,
        "orders remaining log₁₀(γ/(1 − ρ)), worst sample: {:.1} sound, {:.1} tight (static form), {:.1} flown (local)",
        t.sound_static_orders_remaining, t.static_orders_remaining, r.local.orders_remaining
    );
    let sp = &r.loop_spread;
    let _ = writeln!(
        s,
        "observed (measured): {} episode pairs, one start, different noise: max_t |p¹ − p²|∞ mean {:.4} m, max {:.4} m",
        sp.episodes, sp.max_spread_m.mean, sp.max_spread_m.max
    );
    let _ = writeln!(s, "(every constant: --full; every verdict in full sentences: --json)");
    s += &verdict_line(&r.verdicts);
    s.push('\n');
    s
}

/// The last line: what holds, of what kind, and how many checks fail.
pub fn verdict_line(verdicts: &[Verdict]) -> String {
    let holds: Vec<&Verdict> = verdicts.iter().filter(|v| v.holds).collect();
    let fails = verdicts.len() - holds.len();
    if holds.is_empty() {
        return format!("verdict: nothing holds: all {fails} checks fail (what blocks each: the footnotes above)");
    }
    // The label's name part (before its condition) and the kind.
    let name = |v: &Verdict| v.label.split(':').next().unwrap_or(&v.label).trim().to_string();
    let listed = holds.iter().map(|v| format!("{} ({})", name(v), v.kind.phrase())).collect::<Vec<_>>().join("; ");
    let tail = if fails == 0 { "; every check holds".to_string() } else { format!("; {fails} of {} checks fail", verdicts.len()) };
    let line = format!("verdict: HOLDS: {listed}{tail}");
    if line.chars().count() <= WIDTH {
        return line;
    }
    let mut kinds: Vec<&str> = holds.iter().map(|v| v.kind.phrase()).collect();
    kinds.dedup();
    format!("verdict: {} of {} checks hold ({}){tail}", holds.len(), verdicts.len(), kinds.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stability::certify::{Coverage, RunCheck};

    fn sampled(label: &str, passed: usize) -> Verdict {
        let c = Coverage { evaluated: 4, ..Coverage::default() };
        let runs = RunCheck::of(&[0, 0, 1, 1], &[true, passed > 1, passed > 2, passed > 3], &[]);
        Verdict::sampled(label, VerdictKind::SampledModel, passed, &c, runs, "p").labelled(label)
    }

    #[test]
    fn the_verdict_line_names_what_holds_and_its_kind() {
        let bound = Verdict::domain_bound("A", true, Some("A_δ = 0.5".into())).labelled("Theorem 1: A_δ < 1");
        let failing = sampled("Theorem 2: s > 0", 1);
        assert!(!failing.holds && bound.holds && sampled("x", 4).holds);
        assert_eq!(verdict_line(&[failing.clone()]), "verdict: nothing holds: all 1 checks fail (what blocks each: the footnotes above)");
        assert_eq!(verdict_line(&[bound.clone(), failing.clone()]), "verdict: HOLDS: Theorem 1 (over X̃); 1 of 2 checks fail");
        assert_eq!(verdict_line(&[bound.clone(), sampled("local: s > 0", 4)]), "verdict: HOLDS: Theorem 1 (over X̃); local (sampled, MPC model); every check holds");
        // Too many to name on one line: counted, with their kinds.
        let many: Vec<Verdict> = (0..8).map(|k| sampled(&format!("a long name of check number {k}: s > 0"), 4)).chain([failing]).collect();
        let line = verdict_line(&many);
        assert_eq!(line, "verdict: 8 of 9 checks hold (sampled, MPC model); 1 of 9 checks fail");
        assert!(line.chars().count() <= WIDTH);
    }

    #[test]
    fn wrap_keeps_every_word_within_the_width() {
        let text = (0..60).map(|k| format!("word{k}")).collect::<Vec<_>>().join(" ");
        let out = wrap(&text, "  ", "      ");
        let lines: Vec<&str> = out.lines().collect();
        assert!(lines.len() > 1 && lines.iter().all(|l| l.chars().count() <= WIDTH), "{out}");
        assert!(lines[0].starts_with("  word0") && lines[1].starts_with("      word"), "{out}");
        let words: Vec<&str> = out.split_whitespace().collect();
        assert_eq!(words.join(" "), text, "no word lost or split");
    }
}
