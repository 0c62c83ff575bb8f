//! Data-parallel training under `mpirun` (feature `mpi`): two ranks on this
//! machine train what one process trains (bit for bit when the minibatch chunks fall on
//! the ranks' shares, to f32 rounding otherwise), and a job whose worker is killed resumes
//! to exactly the run that was not interrupted.
#![cfg(feature = "mpi")]

mod common;

use std::path::Path;
use std::process::{Command, Output, Stdio};

/// A run small enough for seconds: 6 environments (3 per rank), 20-step rollouts, the
/// `stac` preset's tight regulariser on its own Adam (rank 0's rows).
fn tiny(dir: &Path, iterations: usize) -> std::path::PathBuf {
    let path = dir.join(format!("tiny{iterations}.toml"));
    std::fs::write(
        &path,
        format!(
            "extends = \"stac.toml\"\n[scenario]\nepisode_steps = 20\n[net]\nd_model = 16\nffn_dim = 16\nactor_hidden = [32]\ncritic_hidden = [32]\n\
             [ppo]\nn_envs = 6\nrollout_steps = 20\nepochs = 1\nminibatches = 2\niterations = {iterations}\ncheckpoint_every = 1\nreg_samples = 2\n"
        ),
    )
    .unwrap();
    path
}

fn mpirun(ranks: usize) -> Command {
    let mut c = Command::new("mpirun");
    // Root in CI containers; two ranks may share one core; shared memory between them.
    c.args(["--allow-run-as-root", "--oversubscribe", "--mca", "btl", "self,vader", "-n", &ranks.to_string(), env!("CARGO_BIN_EXE_stac")]);
    c.env("RAYON_NUM_THREADS", "1");
    c
}

fn ok(o: Output) -> Output {
    assert!(o.status.success(), "{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    o
}

fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

/// Every figure of two logs, timings aside: equal to `rel` (relative) or 1e-6 (absolute,
/// for figures that are differences of nearly equal sums).
fn assert_same(a: &[serde_json::Value], b: &[serde_json::Value], rel: f64) {
    assert_eq!(a.len(), b.len(), "iterations");
    for (x, y) in a.iter().zip(b) {
        for (k, u) in x.as_object().unwrap() {
            if k.ends_with("_s") {
                continue;
            }
            let v = &y[k];
            match (u.as_f64(), v.as_f64()) {
                (Some(u), Some(v)) => {
                    let tol = if rel == 0.0 { 0.0 } else { rel * u.abs().max(v.abs()) + 1e-6 };
                    assert!((u - v).abs() <= tol, "iteration {}: {k} = {u} against {v}", x["iteration"]);
                }
                _ => assert_eq!(u, v, "iteration {}: {k}", x["iteration"]),
            }
        }
    }
}

#[test]
fn two_ranks_train_what_one_process_trains_and_a_killed_job_resumes_exactly() {
    let dir = common::tempdir::tempdir().unwrap();
    let d = dir.path();
    let model = tiny(d, 5);
    let (one, two) = (d.join("one"), d.join("two"));
    ok(Command::new(env!("CARGO_BIN_EXE_stac")).env("RAYON_NUM_THREADS", "1").args(["train", "--model", model.to_str().unwrap(), "--out", one.to_str().unwrap()]).output().unwrap());
    let o = ok(mpirun(2).args(["train", "--model", model.to_str().unwrap(), "--out", two.to_str().unwrap()]).output().unwrap());
    // Rank 0 alone prints and writes.
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(out.matches("iter    5/5").count(), 1, "{out}");
    let (m1, m2) = (metrics(&one), metrics(&two));
    assert_eq!(m2.len(), 5);
    // Two chunks per minibatch (the preset's `update_chunks`), one per rank: each rank's
    // chunk is one process's, and the all-reduce adds the same two gradients: bit-exact.
    assert_same(&m1, &m2, 0.0);
    // With chunks that do not fall on the ranks' shares (3 per minibatch), equal to f32
    // rounding.
    let three = d.join("three");
    ok(mpirun(2).args(["train", "--model", model.to_str().unwrap(), "--out", three.to_str().unwrap(), "--set", "ppo.update_chunks=3"]).output().unwrap());
    let one3 = d.join("one3");
    ok(Command::new(env!("CARGO_BIN_EXE_stac")).env("RAYON_NUM_THREADS", "1").args(["train", "--model", model.to_str().unwrap(), "--out", one3.to_str().unwrap(), "--set", "ppo.update_chunks=3"]).output().unwrap());
    assert_same(&metrics(&one3), &metrics(&three), 1e-3);
    // Learning happened on both and the same way: the update moved the policy.
    assert!(m2.iter().all(|m| m["approx_kl"].as_f64().unwrap() > 0.0 && m["regulariser"].as_f64().unwrap() > 0.0));

    // Kill one worker of a longer job after its second checkpoint; resume with two ranks.
    let long = tiny(d, 12);
    let (killed, whole) = (d.join("killed"), d.join("whole"));
    let mut job = mpirun(2).args(["train", "--model", long.to_str().unwrap(), "--out", killed.to_str().unwrap()]).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let lines = |p: &Path| std::fs::read_to_string(p.join("metrics.jsonl")).map(|t| t.lines().count()).unwrap_or(0);
    let t0 = std::time::Instant::now();
    while lines(&killed) < 2 {
        assert!(t0.elapsed().as_secs() < 120, "the job wrote no second iteration");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    // Rank 1: the child of mpirun whose environment names it.
    let children = String::from_utf8(Command::new("pgrep").args(["-P", &job.id().to_string()]).output().unwrap().stdout).unwrap();
    let rank1 = children
        .split_whitespace()
        .find(|pid| std::fs::read(format!("/proc/{pid}/environ")).is_ok_and(|e| e.split(|b| *b == 0).any(|v| v == b"OMPI_COMM_WORLD_RANK=1")))
        .expect("rank 1 among mpirun's children");
    assert!(Command::new("kill").args(["-9", rank1]).status().unwrap().success());
    let status = job.wait().unwrap();
    assert!(!status.success(), "the job must stop when a worker dies");
    let at = lines(&killed);
    assert!(at < 12, "the job finished before the kill ({at} iterations)");
    ok(mpirun(2).args(["train", "--resume", killed.to_str().unwrap()]).output().unwrap());
    ok(mpirun(2).args(["train", "--model", long.to_str().unwrap(), "--out", whole.to_str().unwrap()]).output().unwrap());
    let (mk, mw) = (metrics(&killed), metrics(&whole));
    assert_eq!(mk.len(), 12);
    // The same job size sums in the same order: the resumed run is the uninterrupted one.
    assert_same(&mw, &mk, 0.0);
}
