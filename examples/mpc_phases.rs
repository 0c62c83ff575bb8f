//! An MPC profile: one SQP iteration of `stac bench mpc`'s reach problems, timed
//! phase by phase on one core, so that the phases add up to a solve: the rollout of the
//! initial guess, the quadratisation of the cost, the chart Jacobians, the Riccati
//! factorisation (four problems at a time in vector lanes, as `solve_batch` runs it; the
//! scalar one-at-a-time factorisation is timed too), the state solve, the whole `solve` (the phases plus what they leave out:
//! the KKT residual, the solution's assembly and its allocations) and the IFT backward of
//! the first input; then the lean forward of a backward (with the first-input response)
//! and its backward.
//!
//! ```text
//! cargo run --release --example mpc_phases [problems = 2048] [repetitions = 20]
//! ```
//!
//! With `ONLY_LANES=1` it runs the lane factorisation alone (for `perf record`).

use std::hint::black_box;
use std::time::Instant;

use stac_mpc::bench::mpc_bench_problem;
use stac_mpc::mpc::{backward_batch, solve_batch, solve_batch_for_gradients};
use stac_mpc::mpc::MpcConfig;
use stac_mpc::mpc::lq::{LANES, LqProblem, StageDynamics, factorize, factorize_lanes, first_input_response_into, solve_states};
use stac_mpc::quadrotor::Tangent;
use stac_mpc::mpc::{VecW, quadratise};
use stac_mpc::quadrotor::{Quadrotor, QuadrotorParams, State, boxminus};

fn arg(i: usize, default: usize) -> usize {
    std::env::args().nth(i).map(|s| s.parse().expect("a positive integer")).unwrap_or(default)
}

fn main() -> anyhow::Result<()> {
    let (n, reps) = (arg(1, 2048), arg(2, 20));
    // The binary's allocator settings (src/main.rs), so that "rest" is what `stac` sees.
    // SAFETY: mallopt only changes allocator parameters; no other thread exists yet.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    unsafe {
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_MMAP_THRESHOLD, 64 << 20);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    pool.install(|| run(n, reps))
}

fn run(n: usize, reps: usize) -> anyhow::Result<()> {
    let model = Quadrotor::new(QuadrotorParams::default())?;
    let cfg = MpcConfig { iterations: 1, ..MpcConfig::default() };
    let (batch, q, p, x0) = mpc_bench_problem(&model, &cfg, n, 0);
    let t = batch.horizon;
    let stages = |flat: &[f64], b: usize| -> Vec<VecW> { (0..=t).map(|i| VecW::from_column_slice(&flat[(b * (t + 1) + i) * 16..][..16])).collect() };
    let qs: Vec<Vec<VecW>> = (0..n).map(|b| stages(&q, b)).collect();
    let ps: Vec<Vec<VecW>> = (0..n).map(|b| stages(&p, b)).collect();
    let starts: Vec<State> = (0..n).map(|b| State::from_array(&x0[b * 13..][..13].try_into().unwrap()).unwrap()).collect();
    let hover = model.params.hover_input();
    let us = vec![hover; t + 1];
    let per_solve = |f: &mut dyn FnMut()| {
        f();
        let t0 = Instant::now();
        for _ in 0..reps {
            f();
        }
        t0.elapsed().as_secs_f64() * 1e6 / (reps * n) as f64
    };
    let rollout = |x: &State| {
        let mut xs = vec![*x];
        for u in &us[..t] {
            xs.push(model.step(xs.last().unwrap(), u));
        }
        xs
    };
    let xs: Vec<Vec<State>> = starts.iter().map(rollout).collect();
    let costs = |b: usize| -> Vec<_> {
        (0..=t).map(|i| quadratise(&xs[b][i], &us[i], &qs[b][i], &ps[b][i], &batch.references[b], &batch.soft[b], &model.params)).collect()
    };
    let dynamics = |b: usize| -> Vec<StageDynamics<12, 4>> {
        (0..t)
            .map(|i| {
                let (a, bm) = model.jacobians(&xs[b][i], &us[i]);
                StageDynamics { a, b: bm, c: Tangent::zeros() }
            })
            .collect()
    };
    let lqs: Vec<LqProblem<12, 4>> =
        (0..n).map(|b| LqProblem { costs: costs(b), dynamics: dynamics(b), x_init: boxminus(&starts[b], &xs[b][0]) }).collect();
    let factors: Vec<_> = lqs.iter().map(|lq| factorize(lq, batch.opts.regularisation).unwrap()).collect();

    if std::env::var_os("ONLY_LANES").is_some() {
        // For `perf record`: the lane factorisation alone.
        for _ in 0..reps {
            lqs.chunks(LANES).for_each(|g| drop(black_box(factorize_lanes(&g.iter().collect::<Vec<_>>(), batch.opts.regularisation))));
        }
        return Ok(());
    }
    let lanes = per_solve(&mut || {
        lqs.chunks(LANES).for_each(|g| drop(black_box(factorize_lanes(&g.iter().collect::<Vec<_>>(), batch.opts.regularisation))))
    });
    let rows = [
        ("rollout (T model steps)", per_solve(&mut || starts.iter().for_each(|x| drop(black_box(rollout(x)))))),
        ("quadratise (T+1 stages)", per_solve(&mut || (0..n).for_each(|b| drop(black_box(costs(b)))))),
        ("jacobians (T stages)", per_solve(&mut || (0..n).for_each(|b| drop(black_box(dynamics(b)))))),
        ("factorize_lanes", lanes),
        ("solve_states", per_solve(&mut || lqs.iter().zip(&factors).for_each(|(lq, f)| drop(black_box(solve_states(f, lq)))))),
    ];
    // Into one buffer, as the batch does.
    let mut buffer = Vec::new();
    let response = per_solve(&mut || lqs.iter().zip(&factors).for_each(|(lq, f)| {
        first_input_response_into(f, lq, &mut buffer);
        black_box(&buffer);
    }));
    let scalar = per_solve(&mut || lqs.iter().for_each(|lq| drop(black_box(factorize(lq, batch.opts.regularisation)))));
    let sum: f64 = rows.iter().map(|r| r.1).sum();
    let whole = per_solve(&mut || drop(black_box(solve_batch(&batch, &q, &p, &x0))));
    let solutions = solve_batch(&batch, &q, &p, &x0);
    let grad: Vec<f64> = (0..n * 4).map(|i| ((i % 5) as f64 - 2.0) * 0.1).collect();
    let bwd = per_solve(&mut || drop(black_box(backward_batch(&batch, &solutions, &q, &p, &grad, false))));
    let lean_whole = per_solve(&mut || drop(black_box(solve_batch_for_gradients(&batch, &q, &p, &x0))));
    let lean = solve_batch_for_gradients(&batch, &q, &p, &x0);
    let lean_bwd = per_solve(&mut || drop(black_box(backward_batch(&batch, &lean, &q, &p, &grad, false))));
    println!("MPC forward phases, one SQP iteration, {n} problems × {reps} reps, one core (µs per solve):");
    for (name, us) in &rows {
        println!("  {name:<28} {us:>7.2}  {:>5.1} %", 100.0 * us / whole);
    }
    if whole > sum {
        println!("  {:<28} {:>7.2}  {:>5.1} %", "rest of solve_batch", whole - sum, 100.0 * (whole - sum) / whole);
    } else {
        println!("  (the phases, timed alone on stored data, read it from memory: at this size they add up to more than solve_batch)");
    }
    println!("  {:<28} {whole:>7.2}  ({:.0} solves/s on one core)", "solve_batch", 1e6 / whole);
    println!("  {:<28} {bwd:>7.2}  ({:.0} solves/s fwd + bwd on one core)", "backward_batch (u₀ only)", 1e6 / (whole + bwd));
    println!("A backward to follow (the op under autodiff): lean solutions");
    println!("  {:<28} {response:>7.2}  (the adjoint's response to the four directions of ∂ℓ/∂u₀)", "first_input_response_into");
    println!("  {:<28} {lean_whole:>7.2}  ({:.0} solves/s on one core)", "solve_batch_for_gradients", 1e6 / lean_whole);
    println!("  {:<28} {lean_bwd:>7.2}  ({:.0} solves/s fwd + bwd on one core)", "backward_batch (lean)", 1e6 / (lean_whole + lean_bwd));
    println!("  {:<28} {scalar:>7.2}  (the scalar factorisation, {:.1}× the {LANES}-lane one)", "factorize (one at a time)", scalar / lanes);
    Ok(())
}
