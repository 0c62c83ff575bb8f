//! Finite differences of the whole forward (`solve_batch` → u*₀ · g) against
//! `backward_batch` at every iteration count, on training-reset problems of both
//! scenarios with random raw Q and P.

use nalgebra::Vector3;
use rayon::prelude::*;

use crate::env::ScenarioKind;
use crate::mpc::backward::{backward_batch, backward_batch_with};
use crate::mpc::batch::{MpcBatch, first_inputs, solve_batch};
use crate::mpc::quadrotor::problem::softplus;
use crate::mpc::solver::{GradientPath, MpcSolution, gradient_path_counts};
use crate::mpc::plant::Plant;
use crate::mpc::quadrotor::problem::NW;
use crate::quadrotor::{Quadrotor, QuadrotorParams, State, boxminus, boxplus};

/// Training resets of `kind` with random raw Q, P in ±`raw`; in `obstacle` the sphere is
/// moved to 0.35 m ahead of x̃ on the way to the target, so that it is active.
fn training_problems(kind: ScenarioKind, n: usize, iterations: usize, seed: u64, raw: f64) -> (MpcBatch, Vec<f64>, Vec<f64>, Vec<f64>) {
    crate::bench::mpc_training_problems(kind, n, iterations, seed, raw, Some(SPHERE_AHEAD_M))
}

/// Distance of the sphere's centre from x̃ (radius + margin: 0.3 m).
const SPHERE_AHEAD_M: f64 = 0.35;

/// Problem `b` of a batch as a batch of one.
fn one(batch: &MpcBatch, b: usize) -> MpcBatch {
    MpcBatch {
        references: vec![batch.references[b]],
        soft: vec![batch.soft[b].clone()],
        warm_starts: batch.warm_starts.as_ref().map(|w| vec![w[b].clone()]),
        ..batch.clone()
    }
}

fn rows(v: &[f64], b: usize, width: usize) -> Vec<f64> {
    v[b * width..(b + 1) * width].to_vec()
}

/// Central differences of u*₀ · w of one problem in every entry of Q, P and x̃.
fn finite_differences(batch: &MpcBatch, q: &[f64], p: &[f64], x0: &[f64], w: &[f64]) -> [Vec<f64>; 3] {
    let loss = |q: &[f64], p: &[f64], x0: &[f64]| first_inputs(&solve_batch(batch, q, p, x0)).iter().zip(w).map(|(a, b)| a * b).sum::<f64>();
    let h = 1e-6;
    let column = |which: usize, base: &[f64]| -> Vec<f64> {
        (0..base.len())
            .into_par_iter()
            .map(|k| {
                let (mut plus, mut minus) = (base.to_vec(), base.to_vec());
                plus[k] += h;
                minus[k] -= h;
                let (lp, lm) = match which {
                    0 => (loss(&plus, p, x0), loss(&minus, p, x0)),
                    1 => (loss(q, &plus, x0), loss(q, &minus, x0)),
                    _ => (loss(q, p, &plus), loss(q, p, &minus)),
                };
                (lp - lm) / (2.0 * h)
            })
            .collect()
    };
    [column(0, q), column(1, p), column(2, x0)]
}

/// Largest |backward − FD| relative to the largest |FD| entry, for Q, P and x̃, over the
/// problems of the batch (each differenced on its own), with the chain between iterates
/// kept or dropped.
fn gradient_errors(batch: &MpcBatch, q: &[f64], p: &[f64], x0: &[f64], chain: bool) -> [f64; 3] {
    let per = (batch.horizon + 1) * NW;
    let mut fd_all: [Vec<f64>; 3] = Default::default();
    let mut an_all: [Vec<f64>; 3] = Default::default();
    for b in 0..batch.len() {
        let sub = one(batch, b);
        let (qb, pb, xb) = (rows(q, b, per), rows(p, b, per), rows(x0, b, 13));
        let w = [0.7 - 0.3 * b as f64, -1.1, 0.4 + 0.2 * b as f64, 2.3];
        let sols = solve_batch(&sub, &qb, &pb, &xb);
        assert!(sols[0].stats.fallback.is_none(), "problem {b} fell back");
        let g = backward_batch_with(&sub, &sols, &qb, &pb, &w, true, chain);
        let fd = finite_differences(&sub, &qb, &pb, &xb, &w);
        for (k, an) in [g.q, g.p, g.x0].into_iter().enumerate() {
            an_all[k].extend(an);
            fd_all[k].extend(fd[k].iter().copied());
        }
    }
    std::array::from_fn(|k| {
        let scale = fd_all[k].iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(scale > 1e-8, "gradient {k} vanishes");
        an_all[k].iter().zip(&fd_all[k]).fold(0.0f64, |m, (a, b)| m.max((a - b).abs())) / scale
    })
}

/// The soft constraints are active on the solved trajectories: the largest σ(βh) of a box
/// bound and of the sphere (obstacle problems) over every stage and problem.
fn activity(batch: &MpcBatch, sols: &[MpcSolution]) -> (f64, f64) {
    let (mut boxes, mut sphere) = (0.0f64, 0.0f64);
    for (s, soft) in sols.iter().zip(&batch.soft) {
        for (x, u) in s.states.iter().zip(&s.inputs) {
            for k in 0..4 {
                for h in [u[k] - soft.u_max[k], soft.u_min[k] - u[k]] {
                    boxes = boxes.max(softplus(h, soft.sharpness).1);
                }
            }
            for c in &soft.spheres {
                let h = c.radius_m + soft.margin_m - (x.p - c.centre).norm();
                sphere = sphere.max(softplus(h, soft.obstacle_sharpness).1);
            }
        }
    }
    (boxes, sphere)
}

const TOL: f64 = 1e-6;
/// Iterations that bring these problems to the fixed-point tolerance.
const CONVERGED: usize = 80;

fn check_scenario(kind: ScenarioKind, seed: u64) {
    for k in [1, 2, 3, 5] {
        let (batch, q, p, x0) = training_problems(kind, 3, k, seed, 2.0);
        let sols = solve_batch(&batch, &q, &p, &x0);
        assert_eq!(gradient_path_counts(&sols).unrolled, 3, "k = {k}: every problem unrolled");
        assert!(sols.iter().all(|s| s.steps.len() == k - 1));
        let (boxes, sphere) = activity(&batch, &sols);
        assert!(boxes > 0.1, "{kind:?}, k = {k}: input box inactive (σ ≤ {boxes})");
        if kind == ScenarioKind::Obstacle {
            assert!(sphere > 0.1, "k = {k}: sphere inactive (σ ≤ {sphere})");
        }
        let err = gradient_errors(&batch, &q, &p, &x0, true);
        assert!(err.iter().all(|e| *e <= TOL), "{kind:?}, {k} iterations: relative errors (Q, P, x̃) = {err:?}");
    }
}

#[test]
fn unrolled_gradients_match_finite_differences_of_the_whole_forward_on_reach() {
    check_scenario(ScenarioKind::Reach, 11);
}

#[test]
fn unrolled_gradients_match_finite_differences_of_the_whole_forward_on_obstacle() {
    check_scenario(ScenarioKind::Obstacle, 12);
}

fn check_converged(kind: ScenarioKind, seed: u64) {
    let (batch, q, p, x0) = training_problems(kind, 2, CONVERGED, seed, 2.0);
    let sols = solve_batch(&batch, &q, &p, &x0);
    let residuals: Vec<f64> = sols.iter().map(|s| s.stats.kkt_residual / s.stats.initial_kkt_residual).collect();
    assert_eq!(gradient_path_counts(&sols).fixed_point, 2, "not converged: relative KKT residuals {residuals:?}");
    assert!(sols.iter().all(|s| s.steps.is_empty()), "a converged solve keeps no steps");
    let err = gradient_errors(&batch, &q, &p, &x0, true);
    assert!(err.iter().all(|e| *e <= TOL), "{kind:?} converged: relative errors (Q, P, x̃) = {err:?}");
}

#[test]
fn converged_solves_take_the_fixed_point_path_and_match_finite_differences_on_reach() {
    check_converged(ScenarioKind::Reach, 21);
}

#[test]
fn converged_solves_take_the_fixed_point_path_and_match_finite_differences_on_obstacle() {
    check_converged(ScenarioKind::Obstacle, 22);
}

#[test]
fn a_line_search_step_below_one_is_differentiated_with_its_step_size_held_fixed() {
    // The first training problems (obstacle, 3 iterations) whose line search accepted α < 1.
    let found = (0..40).find_map(|seed| {
        let (batch, q, p, x0) = training_problems(ScenarioKind::Obstacle, 4, 3, 100 + seed, 3.0);
        let sols = solve_batch(&batch, &q, &p, &x0);
        let per = (batch.horizon + 1) * NW;
        sols.iter().position(|s| s.steps.iter().any(|st| st.alpha.is_some_and(|a| a < 1.0))).map(|b| {
            (one(&batch, b), rows(&q, b, per), rows(&p, b, per), rows(&x0, b, 13))
        })
    });
    let (batch, q, p, x0) = found.expect("no training problem with a line-search step below 1");
    let s = &solve_batch(&batch, &q, &p, &x0)[0];
    let alphas: Vec<Option<f64>> = s.steps.iter().map(|st| st.alpha).collect();
    assert_eq!(s.stats.gradient_path, GradientPath::Unrolled);
    let err = gradient_errors(&batch, &q, &p, &x0, true);
    assert!(err.iter().all(|e| *e <= TOL), "step sizes {alphas:?}: relative errors (Q, P, x̃) = {err:?}");
}

#[test]
fn dropping_the_chain_between_iterates_breaks_the_gradient() {
    // Mutation check: the same tests with the last LQ step's nominal held fixed fail.
    for (kind, k, seed) in [(ScenarioKind::Reach, 2, 31), (ScenarioKind::Obstacle, 2, 32), (ScenarioKind::Reach, 3, 33), (ScenarioKind::Obstacle, 3, 34)] {
        let (batch, q, p, x0) = training_problems(kind, 2, k, seed, 2.0);
        let chained = gradient_errors(&batch, &q, &p, &x0, true);
        let unchained = gradient_errors(&batch, &q, &p, &x0, false);
        assert!(chained.iter().all(|e| *e <= TOL), "{kind:?}, k = {k}: {chained:?}");
        assert!(unchained.iter().all(|e| *e > 1e3 * TOL), "{kind:?}, k = {k}: unchained errors only {unchained:?}");
    }
}

#[test]
fn fallbacks_take_the_zero_path_and_keep_zero_gradients_with_several_iterations() {
    let (batch, q, p, mut x0) = training_problems(ScenarioKind::Obstacle, 2, 3, 5, 2.0);
    x0[13 + 4] = f64::NAN;
    let sols = solve_batch(&batch, &q, &p, &x0);
    let counts = gradient_path_counts(&sols);
    assert_eq!((counts.unrolled, counts.fixed_point, counts.zero), (1, 0, 1));
    let g = backward_batch(&batch, &sols, &q, &p, &[1.0; 8], true);
    let per = (batch.horizon + 1) * NW;
    assert!(g.q[per..].iter().chain(&g.p[per..]).chain(&g.x0[13..]).all(|v| *v == 0.0));
    assert!(g.q[..per].iter().any(|v| *v != 0.0) && g.x0[..13].iter().any(|v| *v != 0.0));
}

#[test]
fn boxminus_attitude_jacobians_match_central_differences() {
    use crate::quadrotor::{Tangent, quat_exp};
    let x = State { p: Vector3::new(0.1, 0.2, 0.3), v: Vector3::zeros(), q: quat_exp(&Vector3::new(0.3, -0.2, 1.0)), w: Vector3::zeros() };
    let y = State { q: quat_exp(&Vector3::new(-0.4, 0.5, 0.2)), ..x };
    let model = Quadrotor::new(QuadrotorParams::default()).unwrap();
    let (jy, jx) = <Quadrotor as Plant<12, 4>>::boxminus_jacobians(&model, &y, &x);
    let h = 1e-6;
    for k in 0..3 {
        let mut d = Tangent::zeros();
        d[6 + k] = h;
        let fy = (boxminus(&boxplus(&y, &d), &x) - boxminus(&boxplus(&y, &-d), &x)) / (2.0 * h);
        let fx = (boxminus(&y, &boxplus(&x, &d)) - boxminus(&y, &boxplus(&x, &-d))) / (2.0 * h);
        for r in 0..3 {
            assert!((fy[6 + r] - jy[(6 + r, 6 + k)]).abs() < 1e-8, "∂/∂y ({r}, {k})");
            assert!((fx[6 + r] - jx[(6 + r, 6 + k)]).abs() < 1e-8, "∂/∂x ({r}, {k})");
        }
    }
}
