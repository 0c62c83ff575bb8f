//! The MPC loop for profilers (`perf record`, `RAYON_NUM_THREADS=1` for a steadier
//! figure): one part of `stac bench mpc`'s batch, repeated, with its rate.
//!
//! ```text
//! cargo run --release --example mpc_loop [mode = fb] [repetitions = 30] [batch = 2048]
//! ```
//!
//! Modes: `f` the forward of the rollout (`solve_batch`, whole solutions); `fl` the lean
//! forward of a Q, P backward (`solve_batch_for_gradients`); `b` the backward alone on
//! lean solutions; `fb` lean forward + backward; `op` the Burn op under autodiff on
//! ndarray (forward + backward, input tensors made once); `pattern` the nonzero pattern of
//! the batch's chart Jacobians A, B.

use std::sync::Arc;
use std::time::Instant;

use burn::tensor::{Tensor, TensorData};
use stac_mpc::bench::mpc_bench_problem;
use stac_mpc::device::{DeviceChoice, init_device};
use stac_mpc::mpc::{backward_batch, solve_batch, solve_batch_for_gradients};
use stac_mpc::mpc::MpcConfig;
use stac_mpc::mpc::mpc_first_input;
use stac_mpc::mpc::MpcSolution;
use stac_mpc::quadrotor::{Quadrotor, QuadrotorParams};

fn main() -> anyhow::Result<()> {
    // The binary's allocator settings (src/main.rs).
    // SAFETY: mallopt only changes allocator parameters; no other thread exists yet.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    unsafe {
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_MMAP_THRESHOLD, 64 << 20);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
    let mut args = std::env::args().skip(1);
    let mode = args.next().unwrap_or_else(|| "fb".into());
    let reps: usize = args.next().map_or(Ok(30), |s| s.parse())?;
    let n: usize = args.next().map_or(Ok(2048), |s| s.parse())?;
    let model = Quadrotor::new(QuadrotorParams::default())?;
    let cfg = MpcConfig { iterations: 1, ..MpcConfig::default() };
    let (batch, q, p, x0) = mpc_bench_problem(&model, &cfg, n, 0);
    let grad: Vec<f64> = (0..n * 4).map(|i| ((i % 5) as f64 - 2.0) * 0.1).collect();
    let lean = solve_batch_for_gradients(&batch, &q, &p, &x0);
    let to32 = |v: &[f64]| v.iter().map(|x| *x as f32).collect::<Vec<f32>>();
    let device = init_device(DeviceChoice::Ndarray)?.autodiff();
    let stages = batch.horizon + 1;
    let (tq, tp, tx) = (
        Tensor::<3>::from_data(TensorData::new(to32(&q), [n, stages, 16]), &device),
        Tensor::<3>::from_data(TensorData::new(to32(&p), [n, stages, 16]), &device),
        Tensor::<2>::from_data(TensorData::new(to32(&x0), [n, 13]), &device),
    );
    let shared = Arc::new(batch.clone());
    let t0 = Instant::now();
    for _ in 0..reps {
        match mode.as_str() {
            "f" => drop(solve_batch(&batch, &q, &p, &x0)),
            "fl" => drop(solve_batch_for_gradients(&batch, &q, &p, &x0)),
            "b" => drop(backward_batch(&batch, &lean, &q, &p, &grad, false)),
            "fb" => drop(backward_batch(&batch, &solve_batch_for_gradients(&batch, &q, &p, &x0), &q, &p, &grad, false)),
            "op" => {
                let tq = tq.clone().require_grad();
                let (u, _) = mpc_first_input(tq.clone(), tp.clone().require_grad(), tx.clone(), shared.clone())?;
                let grads = u.powi_scalar(2).sum().backward();
                let _ = tq.grad(&grads).map(|g| g.sum().into_scalar::<f32>());
            }
            "pattern" => {
                pattern(&solve_batch(&batch, &q, &p, &x0));
                return Ok(());
            }
            other => anyhow::bail!("unknown mode {other}: f, fl, b, fb, op or pattern"),
        }
    }
    println!("{mode}: {:.0} solves/s (batch {n}, {reps} repetitions)", (n * reps) as f64 / t0.elapsed().as_secs_f64());
    Ok(())
}

/// Prints which entries of A_i (12×12) and B_i (12×4) are nonzero in every stage (#), in
/// some (+) or in none (.).
fn pattern(solutions: &[MpcSolution]) {
    let (mut a, mut b, mut stages) = ([[0usize; 12]; 12], [[0usize; 4]; 12], 0);
    for d in solutions.iter().flat_map(|s| &s.lq.dynamics) {
        stages += 1;
        for r in 0..12 {
            (0..12).for_each(|c| a[r][c] += (d.a[(r, c)] != 0.0) as usize);
            (0..4).for_each(|c| b[r][c] += (d.b[(r, c)] != 0.0) as usize);
        }
    }
    let mark = |v: usize| if v == stages { '#' } else if v > 0 { '+' } else { '.' };
    let nnz = |m: &[usize]| m.iter().filter(|v| **v > 0).count();
    println!("over {stages} stages: A {} of 144 entries nonzero somewhere, B {} of 48", a.iter().map(|r| nnz(r)).sum::<usize>(), b.iter().map(|r| nnz(r)).sum::<usize>());
    for r in 0..12 {
        println!("{}  {}", a[r].iter().map(|v| mark(*v)).collect::<String>(), b[r].iter().map(|v| mark(*v)).collect::<String>());
    }
}
