//! End-to-end checks of the `stac` binary as a user runs it.

mod common;

use std::path::Path;
use std::process::{Command, Output};

fn stac(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_stac")).args(args).output().expect("stac runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

#[test]
fn fly_pd_reach_writes_outputs_and_reaches_the_target() {
    let dir = common::tempdir::tempdir().unwrap();
    let out = dir.path().join("run");
    let o = stac(&[
        "fly", "--controller", "pd", "--scenario", "reach", "--episodes", "3", "--noise", "0", "--disturbance", "0",
        "--out", out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "stderr: {}", text(&o.stderr));
    let stdout = text(&o.stdout);
    assert!(stdout.contains("final pos err") && stdout.contains("collisions"), "{stdout}");
    assert!(stdout.contains("stac fly: first step done") && stdout.contains("ms after start"), "{stdout}");
    for f in ["trajectories.csv", "metrics.json", "fly.png"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["metrics"]["successes"], 3, "{m}");
    assert!(m["metrics"]["final_pos_err_max_m"].as_f64().unwrap() < 0.05);
}

#[test]
fn fly_is_deterministic_in_the_seed() {
    let dir = common::tempdir::tempdir().unwrap();
    let run = |name: &str, seed: &str| {
        let out = dir.path().join(name);
        let o = stac(&["fly", "--episodes", "2", "--seed", seed, "--out", out.to_str().unwrap()]);
        assert!(o.status.success(), "{}", text(&o.stderr));
        std::fs::read(out.join("trajectories.csv")).unwrap()
    };
    let a = run("a", "5");
    assert_eq!(a, run("b", "5"), "same seed, different trajectories");
    assert_ne!(a, run("c", "6"), "different seeds, same trajectories");
}

#[test]
fn malformed_preset_is_a_clear_error() {
    let dir = common::tempdir::tempdir().unwrap();
    let path = dir.path().join("broken.toml");
    let shipped = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("model/reach.toml")).unwrap();
    std::fs::write(&path, shipped.replace("dt_s = 0.02", "dt_s = 0.02\nwind_m_s = 3.0")).unwrap();
    let o = stac(&["fly", "--preset", path.to_str().unwrap(), "--out", dir.path().join("o").to_str().unwrap()]);
    assert!(!o.status.success());
    let err = text(&o.stderr);
    assert!(err.contains("broken.toml") && err.contains("wind_m_s"), "{err}");
    assert!(!dir.path().join("o").join("metrics.json").exists());
}

#[test]
fn help_documents_every_option() {
    let o = stac(&["fly", "--help"]);
    let help = text(&o.stdout);
    for opt in ["--controller", "--scenario", "--model", "--episodes", "--noise", "--disturbance", "--seed", "--out", "--device"] {
        assert!(help.contains(opt), "fly --help lacks {opt}");
    }
    let help = text(&stac(&["bench", "env", "--help"]).stdout);
    for opt in ["--envs", "--steps", "--device"] {
        assert!(help.contains(opt), "bench env --help lacks {opt}");
    }
    // Every subcommand's help: no rustdoc link syntax, the devices explained once (at the
    // end of `stac --help`), and one name for a preset file (`--model`).
    let top = text(&stac(&["--help"]).stdout);
    assert!(top.contains("Devices (--device, every subcommand)"), "{top}");
    for cmd in [&["fly"][..], &["train"], &["eval"], &["certify"], &["reproduce"], &["bench", "mpc"], &["bench", "train"], &["bench", "backends"]] {
        let mut args = cmd.to_vec();
        args.push("--help");
        let help = text(&stac(&args).stdout);
        assert!(!help.contains("[`"), "{cmd:?} --help has rustdoc link syntax");
        assert!(!help.contains("Devices (--device"), "{cmd:?} --help repeats the devices paragraph");
        assert!(!help.contains("--preset <"), "{cmd:?} --help names a preset file --preset");
    }
}

#[test]
fn bench_env_prints_figures() {
    let o = stac(&["bench", "env", "--envs", "300", "--steps", "5"]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let s = text(&o.stdout);
    let rate: f64 = s
        .lines()
        .find(|l| l.contains("step only"))
        .and_then(|l| l.split_whitespace().rev().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no figure in: {s}"));
    assert!(rate > 0.0);
}

#[test]
fn wgpu_without_an_adapter_or_its_feature_is_a_clear_error() {
    // Hide every Vulkan and EGL driver from the loader: wgpu then finds no adapter (and a
    // build without the `wgpu` feature has none to look for).
    let dir = common::tempdir::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_stac"))
        .args(["fly", "--device", "wgpu", "--episodes", "1", "--out", dir.path().to_str().unwrap()])
        .env("VK_ICD_FILENAMES", "/nonexistent/icd.json")
        .env("VK_DRIVER_FILES", "/nonexistent/icd.json")
        .env("__EGL_VENDOR_LIBRARY_FILENAMES", "/nonexistent/egl.json")
        .output()
        .expect("stac runs");
    assert!(!o.status.success(), "wgpu without drivers should fail");
    let err = text(&o.stderr);
    if cfg!(feature = "wgpu") {
        assert!(err.contains("no usable adapter") && err.contains("--device ndarray"), "{err}");
    } else {
        assert!(err.contains("no wgpu backend") && err.contains("--features wgpu"), "{err}");
    }
    assert!(!dir.path().join("metrics.json").exists());
}

/// A tiny model preset (a user's own file extending a shipped one) for end-to-end runs.
fn tiny_model(dir: &Path) -> std::path::PathBuf {
    let path = dir.join("tiny.toml");
    std::fs::write(
        &path,
        "extends = \"stac.toml\"\n[scenario]\nepisode_steps = 20\n[net]\nd_model = 16\nffn_dim = 16\nactor_hidden = [32]\ncritic_hidden = [32]\n\
         [ppo]\nn_envs = 4\nrollout_steps = 20\nepochs = 1\nminibatches = 2\niterations = 2\ncheckpoint_every = 1\nreg_samples = 2\n",
    )
    .unwrap();
    path
}

#[test]
fn train_then_resume_then_eval_and_certify_the_checkpoint() {
    let dir = common::tempdir::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let run = dir.path().join("run");
    let (m, r) = (model.to_str().unwrap(), run.to_str().unwrap());
    let o = stac(&["train", "--model", m, "--out", r, "--iterations", "1"]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(text(&o.stdout).contains("iter    1/1"), "{}", text(&o.stdout));
    for f in ["config.toml", "run.json", "metrics.jsonl", "learning.png", "checkpoint/model.bpk", "checkpoint/meta.json"] {
        assert!(run.join(f).is_file(), "{f} missing");
    }
    // A second fresh run into the same directory is refused: nothing saved is lost.
    let again = stac(&["train", "--model", m, "--out", r]);
    assert!(!again.status.success() && text(&again.stderr).contains("--resume"), "{}", text(&again.stderr));
    // An override with --resume is refused (the run continues with its saved preset), and the run is untouched.
    let o = stac(&["train", "--resume", r, "--iterations", "2", "--set", "ppo.target_kl=0.02"]);
    assert!(!o.status.success() && text(&o.stderr).contains("cannot be used with"), "{}", text(&o.stderr));
    assert_eq!(std::fs::read_to_string(run.join("metrics.jsonl")).unwrap().lines().count(), 1);
    // Resume to two iterations.
    let o = stac(&["train", "--resume", r, "--iterations", "2"]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let lines = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 2, "{lines}");
    // The TensorBoard event file holds the same two iterations, once each, with the log's figures.
    let (events, torn) = stac_mpc::tblog::read_events(&run.join(stac_mpc::tblog::EVENT_FILE)).unwrap();
    assert!(!torn);
    let steps: Vec<_> = events.iter().filter(|e| e.summary.is_some()).collect();
    assert_eq!(steps.iter().map(|e| e.step).collect::<Vec<_>>(), vec![1, 2]);
    for (e, line) in steps.iter().zip(lines.lines()) {
        let m: serde_json::Value = serde_json::from_str(line).unwrap();
        let values = &e.summary.as_ref().unwrap().value;
        for key in ["episode_return", "reward_per_step", "approx_kl", "clip_fraction", "regulariser", "termination_rate", "collision_rate"] {
            let want = m[key].as_f64().map(|x| x as f32);
            let got = values.iter().find(|v| v.tag.ends_with(&format!("/{key}"))).and_then(|v| v.simple_value);
            assert_eq!(got, want, "step {} {key}", e.step);
        }
    }
    // Evaluate against the baselines.
    let ev = dir.path().join("eval");
    let o = stac(&[
        "eval", "--checkpoint", r, "--controller", "fixed-mpc", "pd", "--episodes", "2", "--out", ev.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let table = text(&o.stdout);
    assert!(table.contains("run") && table.contains("fixed-mpc") && table.contains("pd") && table.contains("attitude err std"), "{table}");
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(ev.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["metrics"].as_array().unwrap().len(), 3);
    assert!(ev.join("eval.png").is_file());
    // Certify the trained weights.
    // The run's resolved preset (config.toml) is a complete preset of its own.
    let config = run.join("config.toml");
    let o = stac(&["certify", "--model", config.to_str().unwrap(), "--checkpoint", r, "--samples", "2", "--steps", "4", "--pairs", "64", "--full"]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let cert = text(&o.stdout);
    assert!(cert.contains("A_δ") && cert.contains("ρ_mpc") && cert.contains("condition s > 0"), "{cert}");
}

/// `stac certify --model X --checkpoint C` where X's `[mpc]` differs from C's certifies one
/// consistent policy: its report equals that of C with X's `[mpc]` written into C's own
/// preset (so that the MPC and the map from the network's outputs to Q, P come from one
/// preset). A different horizon, which the network's output shape cannot serve, is refused.
#[test]
fn certify_with_another_mpc_certifies_one_consistent_policy_or_refuses() {
    use stac_mpc::preset::Preset;
    let dir = common::tempdir::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let run = dir.path().join("run");
    let o = stac(&["train", "--model", model.to_str().unwrap(), "--out", run.to_str().unwrap(), "--iterations", "1"]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let config = run.join("config.toml");
    let certify = |model: &Path, ck: &Path, set: Option<&str>, json: &Path| {
        let mut args = vec!["certify", "--model", model.to_str().unwrap(), "--checkpoint", ck.to_str().unwrap()];
        args.extend(["--samples", "2", "--steps", "4", "--pairs", "64", "--multistep", "0", "--json", json.to_str().unwrap()]);
        if let Some(s) = set {
            args.extend(["--set", s]);
        }
        let o = stac(&args);
        assert!(o.status.success(), "{args:?}: {}", text(&o.stderr));
        let mut r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
        r.as_object_mut().unwrap().remove("model");
        (r, text(&o.stdout))
    };
    for set in ["mpc.q_stage=[30.0, 30.0, 18.0, 3.2, 3.2, 0.6, 0.4, 0.4, 0.1, 0.01, 0.01, 0.01, 0.001, 0.05, 0.05, 0.03]", "mpc.p_form=\"scaled\""] {
        let (mixed, said) = certify(&config, &run, Some(set), &dir.path().join("mixed.json"));
        assert!(said.contains("note: certifying the network of"), "{said}");
        // The same network with the override in its own preset: one policy by construction.
        let edited = dir.path().join(format!("edited-{}", set.len()));
        std::fs::create_dir_all(edited.join("checkpoint")).unwrap();
        for f in std::fs::read_dir(run.join("checkpoint")).unwrap() {
            let f = f.unwrap();
            std::fs::copy(f.path(), edited.join("checkpoint").join(f.file_name())).unwrap();
        }
        let preset = Preset::load(&config).unwrap().with_overrides(&[set.to_string()]).unwrap();
        let text_of = toml::to_string(&preset).unwrap();
        std::fs::write(edited.join("checkpoint/preset.toml"), &text_of).unwrap();
        std::fs::write(edited.join("config.toml"), &text_of).unwrap();
        let (whole, said) = certify(&edited.join("config.toml"), &edited, None, &dir.path().join("whole.json"));
        assert!(!said.contains("note: certifying the network of"), "{said}");
        assert_eq!(mixed, whole, "--set {set}: the certified policy is not the one its preset describes");
        // And the override matters: without it the report differs.
        let (plain, _) = certify(&config, &run, None, &dir.path().join("plain.json"));
        assert_ne!(plain, mixed, "--set {set} did not reach the certificate");
    }
    // Without --model, the checkpoint's own preset (not model/stac.toml, whose [net] this
    // tiny network does not have): the report of --model with its config.toml.
    let (plain, _) = certify(&config, &run, None, &dir.path().join("plain.json"));
    let own = dir.path().join("own.json");
    let o = stac(&["certify", "--checkpoint", run.to_str().unwrap(), "--samples", "2", "--steps", "4", "--pairs", "64", "--multistep", "0", "--json", own.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let mut r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&own).unwrap()).unwrap();
    r.as_object_mut().unwrap().remove("model");
    assert_eq!(r, plain, "certify --checkpoint alone does not certify with the checkpoint's preset");
    let o = stac(&["certify", "--model", config.to_str().unwrap(), "--checkpoint", run.to_str().unwrap(), "--set", "mpc.horizon=12", "--samples", "2", "--steps", "4"]);
    assert!(!o.status.success(), "a horizon the network cannot serve was certified");
    let err = text(&o.stderr);
    assert!(err.contains("horizon of 10") && err.contains("asks for 12") && err.contains("config.toml") && !err.contains("panicked"), "{err}");
}

#[test]
fn eval_of_a_missing_or_corrupt_checkpoint_is_a_clear_error() {
    let dir = common::tempdir::tempdir().unwrap();
    let o = stac(&["eval", "--checkpoint", dir.path().join("nothing").to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(text(&o.stderr).contains("is not a stac checkpoint"), "{}", text(&o.stderr));
}

#[test]
fn certify_prints_the_table_on_initial_weights() {
    let dir = common::tempdir::tempdir().unwrap();
    let json = dir.path().join("certify.json");
    // The default report is short and ends on the verdict; --full has every constant.
    let o = stac(&["certify", "--model", "model/stac.toml", "--samples", "2", "--steps", "4", "--pairs", "64"]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let short = text(&o.stdout);
    let lines: Vec<&str> = short.lines().collect();
    assert!(lines.len() <= 30 && lines.iter().all(|l| l.chars().count() <= 120), "the short report must fit one screen:\n{short}");
    assert!(short.contains("domain X̃ = ") && short.contains("sampled states in X̃") && short.contains("kind: domain = ") && !short.contains("κ(M_0)"), "{short}");
    // One table row per verdict, each naming its kind and result; sampled rows carry their
    // runs (2 environments: at most 2) and ε; what blocks a failure is a footnote.
    let header = lines.iter().position(|l| l.starts_with("  verdict ") && l.contains(" kind ")).expect("the verdict table's header");
    let table: Vec<&str> = lines[header + 1..].iter().copied().take_while(|l| l.starts_with("  ") && !l.starts_with("  [")).collect();
    assert!(table.iter().all(|r| [" domain ", " model ", " flown "].iter().any(|k| r.contains(k)) && (r.contains(" HOLDS ") || r.contains(" FAILS "))), "{short}");
    for row in table.iter().filter(|r| !r.contains(" domain ")) {
        // The runs column (after the 38-character verdict, kind, result and states columns).
        let runs: String = row.chars().skip(70).take(10).collect();
        if runs.trim() == "no run" {
            continue;
        }
        let (failing, of) = runs.trim().split_once(" / ").unwrap_or_else(|| panic!("a sampled row without its runs: {row}"));
        assert!(failing.parse::<usize>().unwrap() <= of.parse::<usize>().unwrap() && of.parse::<usize>().unwrap() <= 2, "{row}");
    }
    assert!(short.contains("[1] blocked by: "), "{short}");
    let last = lines.last().copied().unwrap_or("");
    assert!(last.starts_with("verdict: "), "the last line is the verdict: {short}");
    let o = stac(&["certify", "--model", "model/stac.toml", "--samples", "2", "--steps", "4", "--pairs", "64", "--full", "--json", json.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let s = text(&o.stdout);
    for key in ["L_MHA,z", "A_δ", "B_δ", "L_Γ", "L_Ψ", "m̄ = λ_max(M_0)", "κ(M_0)", "S_Y", "γ_z", "γ_x", "λ(M_sg)", "empirical δISS", "closed loop", "tight column", "static-map small gain", "bound, local and observed"] {
        assert!(s.contains(key), "{key} missing:\n{s}");
    }
    // The JSON has the tight column row by row and the local certificate.
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = r["tight"]["rows"].as_array().unwrap();
    for name in ["1 − ρ_mpc (worst sample)", "S_Y, Y = (Q, P) in ℓ∞ → d_M", "A_δ", "B_δ", "L_Γ features", "L_Ψ actor head", "γ, static-map small gain (worst)"] {
        let row = rows.iter().find(|x| x["name"] == name).unwrap_or_else(|| panic!("no tight row {name}"));
        assert!(row["tight"].as_f64().unwrap().is_finite() && row["sound"].as_f64().is_some(), "{row}");
    }
    assert!(r["local"]["samples"].as_u64().unwrap() > 0 && r["local"]["gamma"]["max"].as_f64().unwrap() > 0.0, "{}", r["local"]);
    // The JSON's verdicts carry their kind; the domain and the coverage are there.
    let verdicts = r["verdicts"].as_array().unwrap();
    assert!(!verdicts.is_empty() && verdicts.iter().all(|v| ["domain-bound", "sampled-model", "sampled-flown"].contains(&v["kind"].as_str().unwrap_or(""))), "{verdicts:?}");
    assert!(r["domain"]["tilt_max_rad"].as_f64().unwrap() < std::f64::consts::FRAC_PI_2 && r["coverage"]["evaluated"].as_u64().is_some(), "{}", r["domain"]);
    // The short report's table has a row for each, and its last line counts what holds.
    assert_eq!(table.len(), verdicts.len(), "{short}");
    let holding = verdicts.iter().filter(|v| v["holds"] == true).count();
    assert!(holding > 0 || last.contains("nothing holds"), "{last}");
    assert!(holding == 0 || last.starts_with("verdict: HOLDS") || last.contains(&format!("{holding} of {}", verdicts.len())), "{last}");
    // Sampled verdicts carry their run-level bound (2 environments: at most 2 runs), domain bounds none.
    for v in verdicts {
        let runs = &v["runs"];
        if v["kind"] == "domain-bound" {
            assert!(runs.is_null(), "{v}");
        } else {
            let (n, f, u) = (runs["runs"].as_u64().unwrap(), runs["failing"].as_u64().unwrap(), runs["rate_upper"].as_f64().unwrap());
            assert!(n <= 2 && f <= n && u > 0.0 && u <= 1.0, "{v}");
        }
    }
    // The metric shift is measured at the next flown step of every sample that has one.
    let t = &r["tight"];
    assert_eq!(t["shift_measured"].as_u64().unwrap() + t["shift_ended"].as_u64().unwrap() + t["shift_unevaluated"].as_u64().unwrap(), r["coverage"]["evaluated"].as_u64().unwrap(), "{t}");
    assert!(t["shift_measured"].as_u64().unwrap() == 0 || t["shift"]["min"].as_f64().unwrap() > 0.0, "{t}");
    // The multi-step gains: one per horizon up to the flown steps (10 > 4: only the last).
    let m = &r["multistep"];
    assert_eq!((m["trajectories"].as_u64(), m["horizons"].as_array().map(|h| h.len())), (Some(2), Some(1)), "{m}");
    assert!(m["gain_max"][0].as_f64().unwrap() > 0.0, "{m}");
    // Where the flown step is, sample by sample, and the near-target check's set.
    assert_eq!(r["local"]["per_sample"].as_array().map(|a| a.len() as u64), r["local"]["samples"].as_u64(), "{}", r["local"]);
    assert!(r["near"]["radius_m"].as_f64() == Some(0.15) && r["near"]["samples"].as_u64().is_some(), "{}", r["near"]);
    // --multistep-from starts the variational equation later (and must start before the end).
    let json_from = dir.path().join("certify-from.json");
    let o = stac(&["certify", "--model", "model/stac.toml", "--samples", "2", "--steps", "6", "--pairs", "64", "--multistep-from", "3", "--json", json_from.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let rf: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json_from).unwrap()).unwrap();
    assert_eq!((rf["multistep"]["from_step"].as_u64(), rf["multistep"]["horizons"].as_array().cloned()), (Some(3), Some(vec![serde_json::json!(3)])), "{}", rf["multistep"]);
    let o = stac(&["certify", "--model", "model/stac.toml", "--samples", "2", "--steps", "4", "--multistep-from", "4"]);
    assert!(!o.status.success() && text(&o.stderr).contains("--multistep-from"), "{}", text(&o.stderr));
    // --set reaches the certificate: a 100× larger LayerNorm ε divides its gain by 10.
    let ln = |r: &serde_json::Value| r["tight"]["rows"].as_array().unwrap().iter().find(|x| x["name"] == "L_g LayerNorm").unwrap()["tight"].as_f64().unwrap();
    let json10 = dir.path().join("certify-eps.json");
    let o = stac(&["certify", "--model", "model/stac.toml", "--samples", "2", "--steps", "4", "--pairs", "64", "--set", "net.ln_epsilon=10", "--json", json10.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let r10: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json10).unwrap()).unwrap();
    assert!((ln(&r) / ln(&r10) - 10.0).abs() < 1e-6, "L_g {} vs {}", ln(&r), ln(&r10));
    let o = stac(&["certify", "--model", "model/stac.toml", "--set", "net.no_such_field=1"]);
    assert!(!o.status.success() && text(&o.stderr).contains("no_such_field"), "{}", text(&o.stderr));
    let o = stac(&["certify", "--model", "model/fixed-mpc.toml"]);
    assert!(!o.status.success() && text(&o.stderr).contains("no [net] section"), "{}", text(&o.stderr));
}

#[test]
fn the_shipped_checkpoints_load_and_fly() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    for scenario in ["reach", "obstacle"] {
        let dir = common::tempdir::tempdir().unwrap();
        let policies: &[&str] = if scenario == "obstacle" { &["stac", "vanilla", "acmpc", "stac-certified"] } else { &["stac", "vanilla", "acmpc"] };
        let ck: Vec<String> = policies
            .iter()
            .map(|p| root.join("checkpoints").join(format!("{p}-{scenario}-cpu")).to_string_lossy().into_owned())
            .collect();
        let mut args = vec!["eval", "--episodes", "2", "--noise", "0", "--disturbance", "0", "--out", dir.path().to_str().unwrap(), "--checkpoint"];
        args.extend(ck.iter().map(String::as_str));
        let o = stac(&args);
        assert!(o.status.success(), "{}", text(&o.stderr));
        // They were trained in Fig. 1's loop, and eval flies them there.
        assert!(text(&o.stdout).contains("MPC on the plant state"), "{}", text(&o.stdout));
        let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("metrics.json")).unwrap()).unwrap();
        for row in m["metrics"].as_array().unwrap() {
            // Without noise every trained policy ends near the target and never crashes
            // or collides.
            assert_eq!((row["crashes"].as_u64(), row["collisions"].as_u64()), (Some(0), Some(0)), "{scenario}: {row}");
            assert!(row["final_pos_err_max_m"].as_f64().unwrap() < 0.1, "{scenario}: {row}");
        }
    }
}

/// metrics.jsonl without the wall-clock fields.
fn metrics_without_timings(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().retain(|k, _| k != "rollout_s" && k != "update_s");
            v
        })
        .collect()
}

#[test]
fn training_is_determined_by_the_seed_and_resume_continues_it_exactly() {
    let dir = common::tempdir::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let m = model.to_str().unwrap();
    let train = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut args = vec!["train", "--model", m, "--out", out.to_str().unwrap()];
        args.extend_from_slice(extra);
        let o = stac(&args);
        assert!(o.status.success(), "{}", text(&o.stderr));
        out
    };
    let a = metrics_without_timings(&train("a", &["--iterations", "3", "--seed", "4"]));
    let b = metrics_without_timings(&train("b", &["--iterations", "3", "--seed", "4"]));
    assert_eq!(a.len(), 3);
    assert_eq!(a, b, "same seed, different metrics");
    let c = metrics_without_timings(&train("c", &["--iterations", "1", "--seed", "5"]));
    assert_ne!(a[..1], c[..], "another seed gave the same run");
    // Interrupted after 2 iterations, then resumed to 3: the same lines as the straight run.
    let d = train("d", &["--iterations", "2", "--seed", "4"]);
    let o = stac(&["train", "--resume", d.to_str().unwrap(), "--iterations", "3"]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert_eq!(metrics_without_timings(&d), a);
}

#[test]
fn sizes_beyond_the_machine_and_non_finite_values_are_clear_errors_before_anything_is_written() {
    let dir = common::tempdir::tempdir().unwrap();
    let cases = [
        ("huge.toml", "extends = \"stac.toml\"\n[ppo]\nn_envs = 3000000000\n", "would need about"),
        ("wide.toml", "extends = \"stac.toml\"\n[net]\nd_model = 100000000\nheads = 1\n", "would need about"),
        ("nan.toml", "extends = \"stac.toml\"\n[quadrotor]\nthrust_max_n = nan\n", "quadrotor.thrust_max_n`: must be a finite number"),
        ("inf.toml", "extends = \"stac.toml\"\n[mpc]\nsoft_weight = inf\n", "mpc.soft_weight`: must be a finite number"),
    ];
    for (name, body, want) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, body).unwrap();
        let out = dir.path().join(format!("run-{name}"));
        let o = stac(&["train", "--model", path.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        let err = text(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "{name}: {err}");
        assert_eq!(err.lines().count(), 1, "{name}: not one line: {err}");
        assert!(!out.exists(), "{name}: a run directory was created");
    }
    let o = stac(&["fly", "--episodes", "3000000000", "--out", dir.path().join("f").to_str().unwrap()]);
    let err = text(&o.stderr);
    assert!(!o.status.success() && err.contains("3000000000 episodes") && err.contains("--episodes"), "{err}");
    let o = stac(&["fly", "--noise", "1e308", "--out", dir.path().join("g").to_str().unwrap()]);
    assert!(!o.status.success() && text(&o.stderr).contains("--noise must be a number in [0, 1e6]"), "{}", text(&o.stderr));
}

#[test]
fn resume_of_a_directory_without_a_run_says_which_command_starts_one() {
    let dir = common::tempdir::tempdir().unwrap();
    let o = stac(&["train", "--resume", dir.path().to_str().unwrap()]);
    let err = text(&o.stderr);
    assert!(!o.status.success() && err.contains("holds no stac run") && err.contains("stac train --model"), "{err}");
}

#[test]
fn reproduce_resumes_a_half_finished_directory_without_redoing_finished_work() {
    let dir = common::tempdir::tempdir().unwrap();
    let out = dir.path().join("rep");
    let o = out.to_str().unwrap();
    let base = ["reproduce", "--out", o, "--size", "tiny", "--seeds", "1", "--episodes", "3", "--policies", "stac", "--scenarios", "reach"];
    let run = |extra: &[&str]| {
        let mut args = base.to_vec();
        args.extend_from_slice(extra);
        let r = stac(&args);
        assert!(r.status.success(), "{}", text(&r.stderr));
        text(&r.stdout)
    };
    // Half-finished: one iteration trained, everything evaluated.
    let first = run(&["--iterations", "1"]);
    assert!(first.contains("training from iteration 0 to 1") && first.contains("evaluating stac seed 0"), "{first}");
    let train = out.join("train/stac-reach-seed0");
    assert_eq!(std::fs::read_to_string(train.join("metrics.jsonl")).unwrap().lines().count(), 1);
    // The same job again: nothing is trained or evaluated anew.
    let metrics = std::fs::read(train.join("metrics.jsonl")).unwrap();
    let again = run(&["--iterations", "1"]);
    assert!(again.contains("trained (1 iterations), skipped") && !again.contains("evaluating"), "{again}");
    assert_eq!(std::fs::read(train.join("metrics.jsonl")).unwrap(), metrics, "a finished run was retrained");
    // A lost evaluation is redone alone.
    std::fs::remove_file(out.join("eval/true/reach/pd.json")).unwrap();
    let redo = run(&["--iterations", "1"]);
    assert!(redo.contains("evaluating pd") && !redo.contains("evaluating stac") && !redo.contains("evaluating fixed-mpc"), "{redo}");
    // Longer training continues the run from its checkpoint, and the new checkpoint is
    // evaluated again (the baselines are not).
    let longer = run(&["--iterations", "2"]);
    assert!(longer.contains("training from iteration 1 to 2") && longer.contains("evaluating stac seed 0"), "{longer}");
    assert!(!longer.contains("evaluating pd"), "{longer}");
    assert_eq!(std::fs::read_to_string(train.join("metrics.jsonl")).unwrap().lines().count(), 2);
    let results: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let rows = results["results"].as_array().unwrap();
    assert_eq!(rows.len(), 2 * 3, "2 loops × (stac, fixed-mpc, pd)");
    let bundles = results["bundles"].as_array().unwrap();
    assert_eq!(bundles.len(), 2 * 3, "a bundle per loop and policy");
    assert!(bundles.iter().all(|b| b["rollouts"] == 20 && b["peak_spread_m"].as_f64().unwrap() > 0.0), "{bundles:?}");
    for f in results["figures"].as_array().unwrap() {
        let png = std::fs::read(out.join(f.as_str().unwrap())).unwrap();
        assert_eq!(&png[1..4], b"PNG", "{f}");
    }
    for r in rows {
        assert_eq!(r["episodes"], 3, "{r}");
        let (lo, hi) = (r["collision_rate"]["lo"].as_f64().unwrap(), r["collision_rate"]["hi"].as_f64().unwrap());
        assert!(lo >= 0.0 && hi <= 1.0 && lo <= hi, "{r}");
    }
    assert!(std::fs::read_to_string(out.join("results.md")).unwrap().contains("| reach | observed | stac |"));
    // The same directory with other preset overrides is refused before anything runs.
    let mut args = base.to_vec();
    args.extend_from_slice(&["--iterations", "2", "--set", "ppo.epochs=2"]);
    let r = stac(&args);
    assert!(!r.status.success() && text(&r.stderr).contains("was started with"), "{}", text(&r.stderr));
    assert_eq!(std::fs::read_to_string(train.join("metrics.jsonl")).unwrap().lines().count(), 2);
    // A bad override is one clear line naming it.
    let r = stac(&["train", "--model", "model/stac.toml", "--set", "mpc.nope=1", "--out", out.join("t").to_str().unwrap()]);
    assert!(!r.status.success() && text(&r.stderr).contains("--set mpc.nope=1") && !out.join("t").exists(), "{}", text(&r.stderr));
}

/// A checkpoint shipped for evaluation only keeps, of its state.json, the observation
/// normaliser: `stac eval` flies it exactly as the whole checkpoint, and `stac train
/// --resume` refuses it with what to do instead.
#[test]
fn an_evaluation_only_checkpoint_evaluates_as_the_whole_one_and_refuses_to_resume() {
    let dir = common::tempdir::tempdir().unwrap();
    let copy = |name: &str| {
        let to = dir.path().join(name);
        std::fs::create_dir_all(to.join("checkpoint")).unwrap();
        for f in ["config.toml", "run.json", "metrics.jsonl"] {
            std::fs::copy(format!("checkpoints/stac-reach-cpu/{f}"), to.join(f)).unwrap();
        }
        for e in std::fs::read_dir("checkpoints/stac-reach-cpu/checkpoint").unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), to.join("checkpoint").join(e.file_name())).unwrap();
        }
        to
    };
    let (whole, lean) = (copy("whole"), copy("lean"));
    let state: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(lean.join("checkpoint/state.json")).unwrap()).unwrap();
    let kept = serde_json::json!({ "iteration": state["iteration"], "obs_norm": state["obs_norm"] });
    std::fs::write(lean.join("checkpoint/state.json"), kept.to_string()).unwrap();
    let metrics = |ck: &std::path::Path, out: &str| {
        let out = dir.path().join(out);
        let o = stac(&["eval", "--checkpoint", ck.to_str().unwrap(), "--episodes", "2", "--out", out.to_str().unwrap()]);
        assert!(o.status.success(), "{}", text(&o.stderr));
        let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
        m["metrics"].clone()
    };
    let (a, b) = (metrics(&whole, "eval-whole"), metrics(&lean, "eval-lean"));
    assert!(a.is_array() && !a.as_array().unwrap().is_empty(), "{a}");
    assert_eq!(a.to_string().replace("whole", "X"), b.to_string().replace("lean", "X"));
    let o = stac(&["train", "--resume", lean.to_str().unwrap(), "--iterations", "91"]);
    assert!(!o.status.success() && text(&o.stderr).contains("evaluation only") && !text(&o.stderr).contains("panicked"), "{}", text(&o.stderr));
}
