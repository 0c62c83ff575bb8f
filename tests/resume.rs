//! The kill/resume torture test: `stac train` as a child process, killed with SIGKILL at
//! seeded random moments and at the named points of the write sequence (the metrics line
//! written but not its checkpoint; half a checkpoint in its temporary directory; the old
//! checkpoint moved aside and the new one not yet in place), then continued the way a
//! user would (`--resume` once the directory holds a run, the same command otherwise)
//! until it finishes. The finished run must equal an uninterrupted one with the same
//! seed: `metrics.jsonl` (timings aside), the weights, Adam's state and the training
//! state, for `stac` (regularised) and `vanilla` (every `margin_min` is null), and the
//! TensorBoard event file (every step once, in order, with the same values).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const ITERATIONS: usize = 4;

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// A tiny preset extending a shipped model preset; a checkpoint every 2 iterations, so
/// kills also land between checkpoints.
fn tiny(dir: &Path, base: &str) -> PathBuf {
    let path = dir.join(format!("tiny-{base}"));
    std::fs::write(
        &path,
        format!(
            "extends = \"{base}\"\n[scenario]\nepisode_steps = 12\n[net]\nd_model = 8\nffn_dim = 8\nactor_hidden = [16]\ncritic_hidden = [16]\n\
             [ppo]\nn_envs = 3\nrollout_steps = 12\nepochs = 1\nminibatches = 2\niterations = {ITERATIONS}\ncheckpoint_every = 2\nreg_samples = 2\n"
        ),
    )
    .unwrap();
    path
}

/// The command that continues (or starts) the run in `run`.
fn command(model: &Path, run: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_stac"));
    if run.join("run.json").exists() {
        c.args(["train", "--resume", run.to_str().unwrap(), "--iterations", &ITERATIONS.to_string()]);
    } else {
        c.args(["train", "--model", model.to_str().unwrap(), "--out", run.to_str().unwrap(), "--seed", "11"]);
    }
    c.stdout(Stdio::null()).stderr(Stdio::piped());
    c
}

/// What must come out the same.
#[derive(Debug, PartialEq)]
struct Outcome {
    metrics: Vec<serde_json::Value>,
    model: Vec<(String, String)>,
    optim: Vec<(String, String)>,
    state: Vec<u8>,
    /// The event file's (step, [(tag, value bits)]) without the wall-clock scalars.
    events: Vec<(i64, Vec<(String, u32)>)>,
}

fn outcome(run: &Path) -> Outcome {
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().retain(|k, _| k != "rollout_s" && k != "update_s");
            v
        })
        .collect();
    let ck = run.join("checkpoint");
    let read = |f: &str| std::fs::read(ck.join(f)).unwrap_or_else(|e| panic!("{}: {e}", ck.join(f).display()));
    let model = read("model.bpk");
    let ids = param_ids(&model);
    let (events, torn) = stac_mpc::tblog::read_events(&run.join(stac_mpc::tblog::EVENT_FILE)).unwrap();
    assert!(!torn, "a finished run's event file ends inside a record");
    assert_eq!(events.first().and_then(|e| e.file_version.as_deref()), Some(stac_mpc::tblog::FILE_VERSION));
    let events = events
        .into_iter()
        .filter_map(|e| {
            let values = e.summary?.value.into_iter().filter(|v| !v.tag.starts_with("time/")).map(|v| (v.tag, v.simple_value.unwrap().to_bits())).collect();
            Some((e.step, values))
        })
        .collect();
    Outcome { metrics, model: canonical(&model, &ids), optim: canonical(&read("optim.bpk"), &ids), state: read("state.json"), events }
}

/// A burnpack record as (name, content) pairs, sorted, with Burn's parameter ids replaced
/// by the names of the parameters they belong to. Burn draws a fresh random id for every
/// parameter a process creates, keeps it through save and load, and keys Adam's state by
/// it, so two runs of one seed in different processes differ in their ids only. Layout:
/// `NRUB`, u16 version, u32 header length, a CBOR header (`tensors`: name → dtype, shape,
/// data offsets, param_id; `metadata`), then the tensor bytes at the end of the file.
fn canonical(bytes: &[u8], ids: &[(String, String)]) -> Vec<(String, String)> {
    use ciborium::Value;
    assert_eq!(&bytes[..4], b"NRUB", "not a burnpack record");
    let len = u32::from_le_bytes(bytes[6..10].try_into().unwrap()) as usize;
    let header: Value = ciborium::from_reader(&bytes[10..10 + len]).expect("burnpack header");
    let rename = |k: &str| ids.iter().fold(k.to_string(), |k, (id, name)| k.replace(id.as_str(), name));
    let text = |v: &Value| v.as_text().unwrap().to_string();
    let map = |v: &Value| v.as_map().unwrap().clone();
    let mut out = Vec::new();
    let mut tensors = Vec::new();
    for (k, v) in map(&header) {
        if text(&k) == "tensors" {
            tensors = map(&v);
        } else {
            for (mk, mv) in v.as_map().cloned().unwrap_or_default() {
                out.push((rename(&text(&mk)), format!("{mv:?}")));
            }
        }
    }
    let end = tensors
        .iter()
        .map(|(_, t)| map(t).into_iter().find(|(f, _)| text(f) == "data_offsets").map(|(_, o)| u64::try_from(o.as_array().unwrap()[1].as_integer().unwrap()).unwrap()).unwrap())
        .max()
        .unwrap_or(0) as usize;
    let base = bytes.len() - end;
    for (name, t) in tensors {
        let fields = map(&t);
        let field = |f: &str| fields.iter().find(|(k, _)| text(k) == f).map(|(_, v)| v.clone()).unwrap();
        let off = field("data_offsets");
        let off: Vec<usize> = off.as_array().unwrap().iter().map(|o| u64::try_from(o.as_integer().unwrap()).unwrap() as usize).collect();
        let data = &bytes[base + off[0]..base + off[1]];
        out.push((rename(&text(&name)), format!("{:?} {:?} {data:?}", field("dtype"), field("shape"))));
    }
    out.sort();
    out
}

/// (decimal param id, parameter name) of a model record.
fn param_ids(bytes: &[u8]) -> Vec<(String, String)> {
    use ciborium::Value;
    let len = u32::from_le_bytes(bytes[6..10].try_into().unwrap()) as usize;
    let header: Value = ciborium::from_reader(&bytes[10..10 + len]).expect("burnpack header");
    let tensors = header.as_map().unwrap().iter().find(|(k, _)| k.as_text() == Some("tensors")).unwrap().1.as_map().unwrap().clone();
    tensors
        .iter()
        .map(|(name, t)| {
            let id = t.as_map().unwrap().iter().find(|(k, _)| k.as_text() == Some("param_id")).unwrap().1.as_integer().unwrap();
            (u64::try_from(id).unwrap().to_string(), format!("<{}>", name.as_text().unwrap()))
        })
        .collect()
}

/// Asserts `got == want`, saying where they differ (not dumping megabytes).
fn assert_same(got: &Outcome, want: &Outcome, run: &Path) {
    assert_eq!(got.metrics.len(), want.metrics.len(), "{}: metrics lines", run.display());
    for (k, (g, w)) in got.metrics.iter().zip(&want.metrics).enumerate() {
        for (key, wv) in w.as_object().unwrap() {
            assert_eq!(g.get(key), Some(wv), "{}: metrics line {} field {key}", run.display(), k + 1);
        }
        assert_eq!(g, w, "{}: metrics line {}", run.display(), k + 1);
    }
    for (what, g, w) in [("model.bpk", &got.model, &want.model), ("optim.bpk", &got.optim, &want.optim)] {
        assert_eq!(g.len(), w.len(), "{}: checkpoint/{what} entries", run.display());
        assert!(!g.is_empty() && g.iter().all(|(k, _)| !k.chars().next().unwrap().is_ascii_digit()), "{what}: ids left in {:?}", g.iter().map(|e| &e.0).collect::<Vec<_>>());
        for (a, b) in g.iter().zip(w) {
            assert!(a == b, "{}: checkpoint/{what} differs in {}", run.display(), a.0);
        }
    }
    let first = got.state.iter().zip(&want.state).position(|(a, b)| a != b);
    assert!(got.state == want.state, "{}: checkpoint/state.json differs (first difference at byte {first:?})", run.display());
    let steps: Vec<i64> = got.events.iter().map(|e| e.0).collect();
    assert_eq!(steps, (1..=want.metrics.len() as i64).collect::<Vec<_>>(), "{}: TensorBoard steps", run.display());
    assert!(got.events == want.events, "{}: TensorBoard values differ from the uninterrupted run's", run.display());
}

/// xorshift64*: the test's own seeded stream of kill moments.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
}

/// How a schedule kills.
enum Kill {
    /// At these named points (`point:n`), one per invocation, then none.
    Points(&'static [&'static str]),
    /// At seeded random moments in [0, the reference's wall time), in the first three
    /// invocations of a run; the run is started over (after the comparison) until this
    /// many kills have landed.
    Random(usize, u64),
}

/// Runs `model` to the end under the kill schedule; asserts that the result equals
/// `want` (after every finished run) and returns the kills that landed.
fn torture(model: &Path, run: &Path, kill: &Kill, want: &Outcome, wall: Duration) -> usize {
    let mut kills = 0;
    let mut rng = Rng(match kill {
        Kill::Random(_, seed) => *seed | 1,
        Kill::Points(_) => 1,
    });
    for trial in 0.. {
        assert!(trial < 20, "only {kills} random kills landed in {trial} runs");
        let _ = std::fs::remove_dir_all(run);
        for attempt in 0.. {
            assert!(attempt < 40, "the run did not finish after {attempt} invocations");
            let mut c = command(model, run);
            let mut delay = None;
            match kill {
                Kill::Points(points) => {
                    if let Some(p) = points.get(attempt) {
                        c.env("STAC_CRASH_AT", p);
                    }
                }
                // At most three kills per run, then it may finish.
                Kill::Random(..) if attempt < 3 => delay = Some(Duration::from_micros(rng.next() % (wall.as_micros() as u64).max(1))),
                Kill::Random(..) => {}
            }
            let mut child = c.spawn().unwrap();
            if let Some(d) = delay {
                std::thread::sleep(d);
                let _ = child.kill();
            }
            let o = child.wait_with_output().unwrap();
            if o.status.success() {
                break;
            }
            use std::os::unix::process::ExitStatusExt;
            assert_eq!(o.status.signal(), Some(9), "stac failed instead of being killed: {}", text(&o.stderr));
            kills += 1;
        }
        assert_same(&outcome(run), want, run);
        // Nothing is left beside the checkpoint.
        let leftovers: Vec<String> = std::fs::read_dir(run)
            .unwrap()
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains(".tmp-") || n.contains(".old-"))
            .collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
        match kill {
            Kill::Random(n, _) if kills < *n => continue,
            _ => break,
        }
    }
    kills
}

/// Every point of the write sequence, in an order each invocation reaches (traced in the
/// comments: the state the kill leaves).
const POINTS: &[&str] = &[
    "metrics-written:1",  // line 1, no checkpoint: resumes afresh
    "checkpoint-files:1", // lines 1–2, half a checkpoint in its temporary directory
    "checkpoint-swap:1",  // lines 1–2, no checkpoint/, the complete new one beside it
    "metrics-written:2",  // checkpoint 2, lines 1–4
    "checkpoint-swap:1",  // checkpoint 2 moved aside, the complete checkpoint 4 beside it
];

#[test]
fn killed_and_resumed_stac_and_vanilla_runs_equal_uninterrupted_ones() {
    let dir = common::tempdir::tempdir().unwrap();
    let mut total = 0;
    for (k, base) in ["stac.toml", "vanilla.toml"].iter().enumerate() {
        let sub = dir.path().join(base);
        std::fs::create_dir_all(&sub).unwrap();
        let model = tiny(dir.path(), base);
        let reference = sub.join("reference");
        let started = Instant::now();
        let o = command(&model, &reference).output().unwrap();
        assert!(o.status.success(), "{}", text(&o.stderr));
        let wall = started.elapsed();
        let want = outcome(&reference);
        assert_eq!(want.metrics.len(), ITERATIONS);
        if *base == "vanilla.toml" {
            assert!(want.metrics.iter().all(|m| m["margin_min"].is_null()), "vanilla lines carry a margin");
        }
        let at_points = torture(&model, &sub.join("points"), &Kill::Points(POINTS), &want, wall);
        assert_eq!(at_points, POINTS.len(), "{base}: a named point was not reached");
        let at_random = torture(&model, &sub.join("random"), &Kill::Random(8, 0x5EED + k as u64), &want, wall);
        assert!(at_random >= 8);
        total += at_points + at_random;
        eprintln!("{base}: {at_points} kills at named points, {at_random} at random moments; reference run {wall:?}");
    }
    eprintln!("survived {total} kills");
}
