//! End-to-end checks of the `stac` binary as a user runs it.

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
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let o = stac(&[
        "fly", "--controller", "pd", "--scenario", "reach", "--episodes", "3", "--noise", "0", "--disturbance", "0",
        "--out", out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "stderr: {}", text(&o.stderr));
    let stdout = text(&o.stdout);
    assert!(stdout.contains("final pos err") && stdout.contains("collisions"), "{stdout}");
    for f in ["trajectories.csv", "metrics.json", "fly.png"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(m["metrics"]["successes"], 3, "{m}");
    assert!(m["metrics"]["final_pos_err_max_m"].as_f64().unwrap() < 0.05);
}

#[test]
fn fly_is_deterministic_in_the_seed() {
    let dir = tempfile::tempdir().unwrap();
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
    let dir = tempfile::tempdir().unwrap();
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
    for opt in ["--controller", "--scenario", "--preset", "--episodes", "--noise", "--disturbance", "--seed", "--out", "--device"] {
        assert!(help.contains(opt), "fly --help lacks {opt}");
    }
    let help = text(&stac(&["bench", "env", "--help"]).stdout);
    for opt in ["--envs", "--steps", "--device"] {
        assert!(help.contains(opt), "bench env --help lacks {opt}");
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
fn wgpu_without_an_adapter_is_a_clear_error() {
    // Hide every Vulkan and EGL driver from the loader: wgpu then finds no adapter.
    let dir = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_stac"))
        .args(["fly", "--device", "wgpu", "--episodes", "1", "--out", dir.path().to_str().unwrap()])
        .env("VK_ICD_FILENAMES", "/nonexistent/icd.json")
        .env("VK_DRIVER_FILES", "/nonexistent/icd.json")
        .env("__EGL_VENDOR_LIBRARY_FILENAMES", "/nonexistent/egl.json")
        .output()
        .expect("stac runs");
    assert!(!o.status.success(), "wgpu without drivers should fail");
    let err = text(&o.stderr);
    assert!(err.contains("no usable adapter") && err.contains("--device flex"), "{err}");
    assert!(!dir.path().join("metrics.json").exists());
}
