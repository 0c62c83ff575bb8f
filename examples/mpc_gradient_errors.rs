//! The MPC backward's error table: central finite differences of the whole forward
//! (`solve_batch` → u*₀ · g for a random g) against `backward_batch`, on training-reset
//! problems with random raw Q and P (soft box and sphere active), as the largest error
//! relative to the largest gradient entry, per iteration count.
//!
//! "before" is the backward that applies the fixed-point IFT to every solve of two or more
//! iterations, obtained by marking each solution's gradient path as
//! [`GradientPath::FixedPoint`]. "after" is the path the solver chose.
//!
//! A second table calibrates `mpc.fixed_point_tol`: on many problems, the fixed-point IFT's
//! deviation from the exact (unrolled) gradient against the solve's relative KKT residual.
//!
//! ```text
//! cargo run --release --example mpc_gradient_errors [n_problems] [seed] [n_calibration]
//! ```

use rayon::prelude::*;
use stac_mpc::bench::mpc_training_problems;
use stac_mpc::env::ScenarioKind;
use stac_mpc::mpc::{MpcBatch, backward_batch, first_inputs, solve_batch};
use stac_mpc::mpc::{GradientPath, gradient_path_counts};

/// The sphere 0.35 m ahead of x̃ (radius + margin 0.3 m), so that it is active.
fn sphere_ahead(kind: ScenarioKind) -> Option<f64> {
    (kind == ScenarioKind::Obstacle).then_some(0.35)
}

fn one(batch: &MpcBatch, b: usize) -> MpcBatch {
    MpcBatch { references: vec![batch.references[b]], soft: vec![batch.soft[b].clone()], ..batch.clone() }
}

/// (before, after) relative errors [Q, P, x̃] and the relative KKT residuals.
fn errors(kind: ScenarioKind, n: usize, k: usize, seed: u64) -> ([f64; 3], [f64; 3], Vec<f64>, String) {
    let (batch, q, p, x0) = mpc_training_problems(kind, n, k, seed, 2.0, sphere_ahead(kind));
    let per = (batch.horizon + 1) * 16;
    let mut fd_all: [Vec<f64>; 3] = Default::default();
    let mut before: [Vec<f64>; 3] = Default::default();
    let mut after: [Vec<f64>; 3] = Default::default();
    let mut residuals = Vec::new();
    let all = solve_batch(&batch, &q, &p, &x0);
    let c = gradient_path_counts(&all);
    let paths = format!("{}/{}/{}", c.unrolled, c.fixed_point, c.zero);
    for b in 0..n {
        let sub = one(&batch, b);
        let (qb, pb, xb) = (q[b * per..(b + 1) * per].to_vec(), p[b * per..(b + 1) * per].to_vec(), x0[b * 13..(b + 1) * 13].to_vec());
        let w = [0.7 - 0.1 * b as f64, -1.1, 0.4 + 0.05 * b as f64, 2.3];
        let mut sols = solve_batch(&sub, &qb, &pb, &xb);
        residuals.push(sols[0].stats.kkt_residual / sols[0].stats.initial_kkt_residual);
        let g_after = backward_batch(&sub, &sols, &qb, &pb, &w, true);
        if k > 1 && sols[0].stats.fallback.is_none() {
            sols[0].stats.gradient_path = GradientPath::FixedPoint;
        }
        let g_before = backward_batch(&sub, &sols, &qb, &pb, &w, true);
        let loss = |q: &[f64], p: &[f64], x: &[f64]| first_inputs(&solve_batch(&sub, q, p, x)).iter().zip(&w).map(|(a, b)| a * b).sum::<f64>();
        let h = 1e-6;
        for (which, base) in [&qb, &pb, &xb].into_iter().enumerate() {
            let fd: Vec<f64> = (0..base.len())
                .into_par_iter()
                .map(|j| {
                    let (mut plus, mut minus) = (base.clone(), base.clone());
                    plus[j] += h;
                    minus[j] -= h;
                    let f = |v: &[f64]| match which {
                        0 => loss(v, &pb, &xb),
                        1 => loss(&qb, v, &xb),
                        _ => loss(&qb, &pb, v),
                    };
                    (f(&plus) - f(&minus)) / (2.0 * h)
                })
                .collect();
            fd_all[which].extend(fd);
        }
        for (k, (a, bf)) in [(&g_after.q, &g_before.q), (&g_after.p, &g_before.p), (&g_after.x0, &g_before.x0)].into_iter().enumerate() {
            after[k].extend(a.iter().copied());
            before[k].extend(bf.iter().copied());
        }
    }
    let rel = |an: &[f64], fd: &[f64]| {
        let scale = fd.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        an.iter().zip(fd).fold(0.0f64, |m, (a, b)| m.max((a - b).abs())) / scale
    };
    let b = std::array::from_fn(|k| rel(&before[k], &fd_all[k]));
    let a = std::array::from_fn(|k| rel(&after[k], &fd_all[k]));
    (b, a, residuals, paths)
}

/// Largest deviation of the fixed-point IFT from the unrolled gradient (relative to the
/// largest unrolled entry, worst of Q, P, x̃) per decade of the relative KKT residual.
fn calibrate(kind: ScenarioKind, n: usize, seed: u64) {
    let mut worst: std::collections::BTreeMap<i32, (f64, usize)> = Default::default();
    for k in [4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 25, 30] {
        let (mut batch, q, p, x0) = mpc_training_problems(kind, n, k, seed, 2.0, sphere_ahead(kind));
        batch.opts.fixed_point_tol = 0.0; // keep every solve's iterations
        let mut sols = solve_batch(&batch, &q, &p, &x0);
        let w: Vec<f64> = (0..n * 4).map(|i| ((i as f64) * 0.37).sin()).collect();
        let un = backward_batch(&batch, &sols, &q, &p, &w, true);
        for s in sols.iter_mut() {
            s.stats.gradient_path = GradientPath::FixedPoint;
        }
        let fp = backward_batch(&batch, &sols, &q, &p, &w, true);
        let per = (batch.horizon + 1) * 16;
        for (b, s) in sols.iter().enumerate() {
            let r = s.stats.kkt_residual / s.stats.initial_kkt_residual;
            if s.stats.fallback.is_some() || r == 0.0 {
                continue;
            }
            let rel = |a: &[f64], f: &[f64]| {
                let scale = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                a.iter().zip(f).fold(0.0f64, |m, (x, y)| m.max((x - y).abs())) / scale
            };
            let e = rel(&un.q[b * per..(b + 1) * per], &fp.q[b * per..(b + 1) * per])
                .max(rel(&un.p[b * per..(b + 1) * per], &fp.p[b * per..(b + 1) * per]))
                .max(rel(&un.x0[b * 13..(b + 1) * 13], &fp.x0[b * 13..(b + 1) * 13]));
            let entry = worst.entry(r.log10().floor() as i32).or_insert((0.0, 0));
            entry.0 = entry.0.max(e);
            entry.1 += 1;
        }
    }
    println!("{} preset, {n} training-reset problems (seed {seed}) at 4..30 iterations:", kind.name());
    println!("| relative KKT residual | solves | worst fixed-point deviation from the unrolled gradient |");
    println!("| --- | --- | --- |");
    for (d, (e, c)) in worst.iter().rev() {
        println!("| [1e{d}, 1e{}) | {c} | {e:.1e} |", d + 1);
    }
    println!();
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(6);
    let seed: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(1);
    let n_cal: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(64);
    for kind in [ScenarioKind::Obstacle, ScenarioKind::Reach] {
        calibrate(kind, n_cal, seed + 100 + kind as u64);
    }
    for (kind, seed, ks) in [(ScenarioKind::Obstacle, seed, vec![1, 2, 3, 5, 10, 30, 80]), (ScenarioKind::Reach, seed + 1, vec![1, 2, 3, 5, 10, 30, 80])] {
        println!("{} preset, {n} training-reset problems (seed {seed}), random raw Q and P in ±2{}", kind.name(), if sphere_ahead(kind).is_some() { ", sphere 0.35 m ahead of x̃" } else { "" });
        println!("| `mpc.iterations` | before ∂/∂Q | ∂/∂P | ∂/∂x̃ | after ∂/∂Q | ∂/∂P | ∂/∂x̃ | paths unr/fp/zero | max rel. KKT residual |");
        println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
        for k in ks {
            let (b, a, r, paths) = errors(kind, n, k, seed);
            let worst = r.iter().fold(0.0f64, |m, v| m.max(*v));
            println!(
                "| {k} | {:.1e} | {:.1e} | {:.1e} | {:.1e} | {:.1e} | {:.1e} | {paths} | {worst:.1e} |",
                b[0], b[1], b[2], a[0], a[1], a[2]
            );
        }
        println!();
    }
}
