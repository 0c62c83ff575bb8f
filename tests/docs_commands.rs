//! Every `stac …` command the documentation shows must work as written: it parses with the
//! CLI, every preset and `--set` it names resolves, and every file of the repository it
//! names exists. A renamed flag, preset, preset field or file then fails here instead of
//! failing a user.
//!
//! Commands are read from README.md, docs/*.md and checkpoints/README.md:
//! - in fenced code blocks, every line (after `$ ` prompts, `VAR=value` prefixes and
//!   `mpirun -n N` are stripped, `\` continuations joined and a trailing `# comment`
//!   dropped) that runs `stac`, `target/release/stac` or `cargo run --release [--features
//!   F] --`; shell variables are expanded when an earlier line of the same block sets them
//!   (`S="…"`); `cargo run --release --example NAME` must name a file in examples/;
//! - in inline code spans, every span that starts with `stac ` and holds no placeholder
//!   (`…`, `...`, `<`).
//!
//! Paths under model/, checkpoints/, results/, scripts/, examples/ and docs/ must exist
//! (outputs under runs/ need not).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use clap::Parser;
use stac_mpc::cli::{BenchCommand, Cli, Command};
use stac_mpc::preset::Preset;

/// A command found in a document.
#[derive(Debug)]
struct Found {
    file: String,
    line: usize,
    text: String,
    /// The arguments after the program name.
    args: Vec<String>,
}

/// Splits a shell line into words (single and double quotes, backslash escapes), expanding
/// `$NAME` / `${NAME}` from `vars` outside single quotes; an unknown variable is an error.
fn shell_words(line: &str, vars: &HashMap<String, String>) -> Result<Vec<String>, String> {
    let mut words = Vec::new();
    let mut word = String::new();
    let mut in_word = false;
    let mut chars = line.chars().peekable();
    let (mut single, mut double) = (false, false);
    while let Some(c) = chars.next() {
        match c {
            '\'' if !double => {
                single = !single;
                in_word = true;
            }
            '"' if !single => {
                double = !double;
                in_word = true;
            }
            '\\' if !single => {
                if let Some(n) = chars.next() {
                    word.push(n);
                    in_word = true;
                }
            }
            '$' if !single => {
                let braced = chars.peek() == Some(&'{');
                if braced {
                    chars.next();
                }
                let mut name = String::new();
                while let Some(&n) = chars.peek() {
                    if n.is_ascii_alphanumeric() || n == '_' {
                        name.push(n);
                        chars.next();
                    } else {
                        break;
                    }
                }
                if braced {
                    chars.next();
                }
                let value = vars.get(&name).ok_or_else(|| format!("shell variable ${name} is not set in the same code block"))?;
                if double {
                    word.push_str(value);
                } else {
                    // Unquoted: the value splits into words.
                    for (k, part) in value.split_whitespace().enumerate() {
                        if k > 0 {
                            words.push(std::mem::take(&mut word));
                        }
                        word.push_str(part);
                    }
                }
                in_word = true;
            }
            c if c.is_whitespace() && !single && !double => {
                if in_word {
                    words.push(std::mem::take(&mut word));
                    in_word = false;
                }
            }
            c => {
                word.push(c);
                in_word = true;
            }
        }
    }
    if single || double {
        return Err("unbalanced quote".to_string());
    }
    if in_word {
        words.push(word);
    }
    Ok(words)
}

/// The line without a trailing `# comment` (a `#` after whitespace, outside quotes).
fn strip_comment(line: &str) -> &str {
    let (mut single, mut double) = (false, false);
    let mut prev_space = true;
    for (i, c) in line.char_indices() {
        match c {
            '\'' if !double => single = !single,
            '"' if !single => double = !double,
            '#' if !single && !double && prev_space => return line[..i].trim_end(),
            _ => {}
        }
        prev_space = c.is_whitespace();
    }
    line
}

/// The stac arguments of a shell command's words, if it runs stac.
fn stac_args(words: &[String]) -> Option<Vec<String>> {
    let mut w: &[String] = words;
    // Environment assignments before the command.
    while let Some(first) = w.first() {
        if first.contains('=') && first.split('=').next().is_some_and(|n| !n.is_empty() && n.chars().all(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_')) {
            w = &w[1..];
        } else {
            break;
        }
    }
    if w.first().is_some_and(|c| c == "mpirun" || c == "mpiexec") {
        let at = w.iter().position(|x| x == "stac" || x.ends_with("/stac"))?;
        w = &w[at..];
    }
    match w.first().map(String::as_str) {
        Some("stac") | Some("target/release/stac") | Some("./target/release/stac") => Some(w[1..].to_vec()),
        Some("cargo") if w.get(1).is_some_and(|x| x == "run") => {
            let sep = w.iter().position(|x| x == "--")?;
            Some(w[sep + 1..].to_vec())
        }
        _ => None,
    }
}

/// `cargo run … --example NAME` in a line's words.
fn example_of(words: &[String]) -> Option<String> {
    if words.first().is_some_and(|c| c == "cargo") && words.get(1).is_some_and(|x| x == "run") {
        let at = words.iter().position(|x| x == "--example")?;
        return words.get(at + 1).cloned();
    }
    None
}

/// The repository's root.
fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The documents whose commands are checked.
fn documents() -> Vec<PathBuf> {
    let r = root();
    let mut docs = vec![r.join("README.md"), r.join("checkpoints/README.md")];
    let mut pages: Vec<PathBuf> = std::fs::read_dir(r.join("docs"))
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "md"))
        .collect();
    pages.sort();
    docs.extend(pages);
    docs
}

/// Every command of one document, and the problems met while reading it.
fn commands_of(file: &str, text: &str) -> (Vec<Found>, Vec<String>) {
    let mut found = Vec::new();
    let mut problems = Vec::new();
    let mut in_block = false;
    let mut vars: HashMap<String, String> = HashMap::new();
    let mut pending: Option<(usize, String)> = None;
    for (k, raw) in text.lines().enumerate() {
        let number = k + 1;
        let trimmed = raw.trim_start();
        if trimmed.starts_with("```") {
            in_block = !in_block;
            vars.clear();
            pending = None;
            continue;
        }
        if !in_block {
            // Inline code spans.
            let mut rest = raw;
            while let Some(start) = rest.find('`') {
                let after = &rest[start + 1..];
                let Some(end) = after.find('`') else { break };
                let span = &after[..end];
                rest = &after[end + 1..];
                if span.starts_with("stac ") && !span.contains('…') && !span.contains("...") && !span.contains('<') {
                    match shell_words(span, &vars) {
                        Ok(words) => found.push(Found { file: file.to_string(), line: number, text: span.to_string(), args: words[1..].to_vec() }),
                        Err(e) => problems.push(format!("{file}:{number}: `{span}`: {e}")),
                    }
                }
            }
            continue;
        }
        let line = trimmed.strip_prefix("$ ").unwrap_or(trimmed);
        let (start, mut joined) = match pending.take() {
            Some((s, j)) => (s, j + " " + line),
            None => (number, line.to_string()),
        };
        if joined.ends_with('\\') {
            joined.pop();
            pending = Some((start, joined));
            continue;
        }
        let command = strip_comment(&joined).trim().to_string();
        if command.is_empty() {
            continue;
        }
        let words = match shell_words(&command, &vars) {
            Ok(w) => w,
            Err(e) => {
                if command.contains("stac") {
                    problems.push(format!("{file}:{start}: `{command}`: {e}"));
                }
                continue;
            }
        };
        // NAME="value" alone on its line defines a variable for the rest of the block.
        if let [only] = words.as_slice()
            && let Some((name, value)) = only.split_once('=')
            && !name.is_empty()
            && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        {
            vars.insert(name.to_string(), value.to_string());
            continue;
        }
        if let Some(example) = example_of(&words)
            && !root().join("examples").join(format!("{example}.rs")).is_file()
        {
            problems.push(format!("{file}:{start}: `{command}`: no examples/{example}.rs"));
        }
        if let Some(args) = stac_args(&words)
            && example_of(&words).is_none()
        {
            found.push(Found { file: file.to_string(), line: start, text: command.clone(), args });
        }
    }
    (found, problems)
}

/// Paths of the repository a command names that do not exist.
fn missing_paths(args: &[String]) -> Vec<String> {
    const TRACKED: [&str; 6] = ["model/", "checkpoints/", "results/", "scripts/", "examples/", "docs/"];
    let mut missing = Vec::new();
    for a in args {
        let value = a.split_once('=').map_or(a.as_str(), |(k, v)| if k.starts_with("--") { v } else { a.as_str() });
        if TRACKED.iter().any(|t| value.starts_with(t)) && !root().join(value).exists() {
            missing.push(value.to_string());
        }
    }
    missing
}

/// The checks beyond parsing: every preset and override the command names resolves.
fn semantic_problems(cli: &Cli) -> Vec<String> {
    let r = root();
    let preset = |model: &Path, sets: &[String]| -> Result<(), String> {
        let path = if model.is_relative() { r.join(model) } else { model.to_path_buf() };
        let p = Preset::load(&path).map_err(|e| format!("preset {}: {e}", model.display()))?;
        p.with_overrides(sets).map(|_| ()).map_err(|e| format!("--set on {}: {e}", model.display()))
    };
    let mut problems = Vec::new();
    let mut check = |res: Result<(), String>| {
        if let Err(e) = res {
            problems.push(e);
        }
    };
    match &cli.command {
        Command::Train(a) => {
            if a.resume.is_none() {
                check(preset(&a.model, &a.overrides));
            }
        }
        // Without --model, certify uses the checkpoint's own preset (its run directory's
        // config.toml), or model/stac.toml without a checkpoint.
        Command::Certify(a) => match (&a.model, &a.checkpoint) {
            (Some(m), _) => check(preset(m, &a.overrides)),
            // A checkpoint the docs' own commands produce (under runs/) does not exist yet.
            (None, Some(c)) if !r.join(c).exists() => {}
            (None, Some(c)) => match stac_mpc::ppo::checkpoint::resolve(&r.join(c)) {
                Ok(dir) => check(preset(&dir.join("preset.toml"), &a.overrides)),
                Err(e) => check(Err(e.to_string())),
            },
            (None, None) => check(preset(Path::new("model/stac.toml"), &a.overrides)),
        },
        Command::Fly(a) => {
            if let Some(m) = &a.preset {
                check(preset(m, &[]));
            }
        }
        Command::Reproduce(a) => {
            for s in &a.scenarios {
                for p in &a.policies {
                    // `stac reproduce` reads model/ from the working directory, which cargo
                    // sets to the repository's root for tests.
                    check(stac_mpc::reproduce::preset_of(p, *s, a.size, &a.overrides).map(|_| ()).map_err(|e| format!("--policies {p} on {s:?}: {e:#}")));
                }
            }
        }
        Command::Bench(BenchCommand::Train(a)) => check(preset(&a.model, &[])),
        _ => {}
    }
    problems
}

#[test]
fn every_documented_stac_command_parses_and_names_what_exists() {
    let mut problems = Vec::new();
    let mut checked = 0;
    for doc in documents() {
        let name = doc.strip_prefix(root()).unwrap().display().to_string();
        let text = std::fs::read_to_string(&doc).unwrap();
        let (found, read_problems) = commands_of(&name, &text);
        problems.extend(read_problems);
        for f in found {
            checked += 1;
            let argv = std::iter::once("stac".to_string()).chain(f.args.iter().cloned());
            match Cli::try_parse_from(argv) {
                Ok(cli) => {
                    for p in semantic_problems(&cli) {
                        problems.push(format!("{}:{}: `{}`: {p}", f.file, f.line, f.text));
                    }
                }
                // `stac bench` alone names a family of subcommands and prints their help.
                Err(e)
                    if matches!(
                        e.kind(),
                        clap::error::ErrorKind::DisplayHelp | clap::error::ErrorKind::DisplayVersion | clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
                    ) => {}
                Err(e) => problems.push(format!("{}:{}: `{}`: {}", f.file, f.line, f.text, e.to_string().lines().next().unwrap_or(""))),
            }
            for m in missing_paths(&f.args) {
                problems.push(format!("{}:{}: `{}`: {m} does not exist", f.file, f.line, f.text));
            }
        }
    }
    assert!(checked >= 20, "only {checked} commands found: the extraction is broken");
    eprintln!("{checked} documented commands checked");
    assert!(problems.is_empty(), "{} documented command(s) do not work as written:\n{}", problems.len(), problems.join("\n"));
}

#[test]
fn the_extraction_finds_what_a_reader_would_run() {
    let doc = "\
Run `stac train --model model/stac.toml` first; `stac eval …` is a placeholder.
```sh
S=\"--set ppo.minibatches=25 --set mpc.horizon=10\"
stac reproduce --out runs/x --policies stac $S   # a comment
cargo run --release -- train \\
  --model model/vanilla.toml
RAYON_NUM_THREADS=1 target/release/stac fly --controller pd
mpirun -n 2 stac train --model model/stac.toml
cargo run --release --example no_such_example
echo not stac
```
";
    let (found, problems) = commands_of("doc.md", doc);
    let args: Vec<String> = found.iter().map(|f| f.args.join(" ")).collect();
    assert_eq!(
        args,
        vec![
            "train --model model/stac.toml",
            "reproduce --out runs/x --policies stac --set ppo.minibatches=25 --set mpc.horizon=10",
            "train --model model/vanilla.toml",
            "fly --controller pd",
            "train --model model/stac.toml",
        ]
    );
    assert_eq!(found[2].line, 5, "a continued command is reported at its first line");
    assert_eq!(problems.len(), 1, "{problems:?}");
    assert!(problems[0].contains("no examples/no_such_example.rs"));
}

#[test]
fn a_renamed_flag_preset_or_field_is_caught() {
    let bad = [
        "stac train --modle model/stac.toml",
        "stac train --model model/no-such-preset.toml",
        "stac train --model model/stac.toml --set ppo.no_such_field=1",
        "stac reproduce --policies stac-two-adam",
        "stac eval --checkpoint checkpoints/no-such-checkpoint",
    ];
    for cmd in bad {
        let words = shell_words(cmd, &HashMap::new()).unwrap();
        let args = stac_args(&words).unwrap();
        let parsed = Cli::try_parse_from(std::iter::once("stac".to_string()).chain(args.iter().cloned()));
        let caught = match parsed {
            Err(_) => true,
            Ok(cli) => !semantic_problems(&cli).is_empty() || !missing_paths(&args).is_empty(),
        };
        assert!(caught, "`{cmd}` was not caught");
    }
}

#[test]
fn every_relative_link_of_the_docs_points_to_a_file_that_exists() {
    let mut broken = Vec::new();
    let mut checked = 0;
    for doc in documents() {
        let text = std::fs::read_to_string(&doc).unwrap();
        let base = doc.parent().unwrap();
        for (k, line) in text.lines().enumerate() {
            let mut rest = line;
            while let Some(at) = rest.find("](") {
                let after = &rest[at + 2..];
                let Some(end) = after.find(')') else { break };
                let target = &after[..end];
                rest = &after[end..];
                if target.contains("://") || target.starts_with('#') || target.starts_with("mailto:") || target.contains(' ') {
                    continue;
                }
                let path = target.split('#').next().unwrap();
                checked += 1;
                if !base.join(path).exists() {
                    broken.push(format!("{}:{}: ({target})", doc.strip_prefix(root()).unwrap().display(), k + 1));
                }
            }
        }
    }
    assert!(checked >= 20, "only {checked} links found: the extraction is broken");
    assert!(broken.is_empty(), "links to files that do not exist:\n{}", broken.join("\n"));
}
