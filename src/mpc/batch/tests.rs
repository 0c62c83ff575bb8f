//! Finite-difference and oracle tests of the batched solve and its backward.

use nalgebra::Vector3;

use super::*;
use crate::mpc::backward::backward_batch;
use crate::mpc::quadrotor::problem::NW;
use crate::mpc::solver::{MpcInstance, MpcSolution};
use crate::quadrotor::State;

fn loss(batch: &MpcBatch, w: &[f64], q: &[f64], p: &[f64], x0: &[f64]) -> f64 {
    first_inputs(&solve_batch(batch, q, p, x0)).iter().zip(w).map(|(a, b)| a * b).sum()
}

fn check_qp_gradients(with_obstacle: bool) {
    check_qp_gradients_of(test_batch(2, 1, with_obstacle), with_obstacle);
}

#[test]
fn ift_gradients_match_finite_differences_with_a_shifted_warm_start() {
    // Warm start from a previous plan (the predicted inputs of a solve, laid out so that
    // its shift by one step is that solve's plan from this state: cheaper than the hover
    // rollout, so the solver takes it): a different linearisation, the same exactness.
    let mut batch = test_batch(2, 1, false);
    let (q, p, x0) = test_inputs(&batch, 8);
    let plans: Vec<Vec<crate::quadrotor::Input>> = solve_batch(&batch, &q, &p, &x0)
        .iter()
        .map(|s| std::iter::once(s.inputs[0]).chain(s.inputs[..s.inputs.len() - 1].iter().copied()).collect())
        .collect();
    let cold = first_inputs(&solve_batch(&batch, &q, &p, &x0));
    batch.warm_starts = Some(plans);
    let warm = first_inputs(&solve_batch(&batch, &q, &p, &x0));
    assert!(cold.iter().zip(&warm).any(|(a, b)| (a - b).abs() > 1e-6), "the warm start changed nothing");
    check_qp_gradients_of(batch, false);
}

fn check_qp_gradients_of(batch: MpcBatch, with_obstacle: bool) {
    let (q, p, x0) = test_inputs(&batch, 7);
    let w = [0.3, -1.2, 0.7, 2.0, -0.4, 0.9, 1.5, -0.8];
    let sols = solve_batch(&batch, &q, &p, &x0);
    assert!(sols.iter().all(|s| s.stats.fallback.is_none()));
    if with_obstacle {
        // The sphere constraint is active on the predicted trajectory.
        let s = &sols[0];
        let sphere = &batch.soft[0].spheres[0];
        let active = s.nominal_states.iter().any(|x| (x.p - sphere.centre).norm() < sphere.radius_m + 0.1 + 0.1);
        assert!(active, "obstacle constraint not active");
    }
    let g = backward_batch(&batch, &sols, &q, &p, &w, false);
    // The op's path under autodiff: lean solutions, the backward from their sensitivities.
    let lean = solve_batch_for_gradients(&batch, &q, &p, &x0);
    assert!(lean.iter().all(is_lean), "one-iteration Riccati solves are lean");
    let g_lean = backward_batch(&batch, &lean, &q, &p, &w, false);
    let h = 1e-6;
    let stride = 7; // a spread of entries over stages and components
    for (which, base, grad) in [("Q", &q, &g.q), ("P", &p, &g.p), ("Q (lean)", &q, &g_lean.q), ("P (lean)", &p, &g_lean.p)] {
        let which = if which.starts_with('Q') { "Q" } else { "P" };
        let mut ift = Vec::new();
        let mut fds = Vec::new();
        for idx in (0..q.len()).step_by(stride) {
            let mut plus = base.clone();
            let mut minus = base.clone();
            plus[idx] += h;
            minus[idx] -= h;
            let (lp, lm) = if which == "Q" {
                (loss(&batch, &w, &plus, &p, &x0), loss(&batch, &w, &minus, &p, &x0))
            } else {
                (loss(&batch, &w, &q, &plus, &x0), loss(&batch, &w, &q, &minus, &x0))
            };
            ift.push(grad[idx]);
            fds.push((lp - lm) / (2.0 * h));
        }
        assert_matches_fd(which, &ift, &fds, 1e-6);
    }
    // The gradients are not trivially zero.
    assert!(g.q.iter().any(|v| v.abs() > 1e-6) && g.p.iter().any(|v| v.abs() > 1e-6));
}

/// Relative error (norm-wise) and the per-entry check against FD of the whole forward.
fn assert_matches_fd(which: &str, ift: &[f64], fds: &[f64], tol: f64) {
    let scale = fds.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let err = ift.iter().zip(fds).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt()
        / fds.iter().map(|b| b * b).sum::<f64>().sqrt();
    assert!(err <= tol, "{which}: relative error {err:e}");
    for (k, (a, b)) in ift.iter().zip(fds).enumerate() {
        assert!((a - b).abs() <= tol * scale, "{which} entry {k}: IFT {a} vs FD {b}");
    }
}

fn check_converged(with_obstacle: bool) {
    let batch = test_batch(1, 60, with_obstacle);
    let (q, p, x0) = test_inputs(&batch, 21);
    let w = [0.7, -0.4, 1.1, 0.3];
    let sols = solve_batch(&batch, &q, &p, &x0);
    let first = solve_batch(&MpcBatch { opts: SqpOptions { iterations: 1, ..batch.opts.clone() }, ..batch.clone() }, &q, &p, &x0);
    assert!(
        sols[0].stats.kkt_residual < 1e-11 * first[0].stats.kkt_residual,
        "not converged: residual {:e} (first {:e})",
        sols[0].stats.kkt_residual,
        first[0].stats.kkt_residual
    );
    let g = backward_batch(&batch, &sols, &q, &p, &w, true);
    let h = 1e-6;
    let fd = |base: &[f64], k: usize, f: &dyn Fn(&[f64]) -> f64| {
        let mut a = base.to_vec();
        let mut b = base.to_vec();
        a[k] += h;
        b[k] -= h;
        (f(&a) - f(&b)) / (2.0 * h)
    };
    let idx: Vec<usize> = (0..q.len()).step_by(5).collect();
    let fq: Vec<f64> = idx.iter().map(|&k| fd(&q, k, &|v| loss(&batch, &w, v, &p, &x0))).collect();
    let fp: Vec<f64> = idx.iter().map(|&k| fd(&p, k, &|v| loss(&batch, &w, &q, v, &x0))).collect();
    let fx: Vec<f64> = (0..13).map(|k| fd(&x0, k, &|v| loss(&batch, &w, &q, &p, v))).collect();
    assert_matches_fd("Q", &idx.iter().map(|&k| g.q[k]).collect::<Vec<_>>(), &fq, 1e-6);
    assert_matches_fd("P", &idx.iter().map(|&k| g.p[k]).collect::<Vec<_>>(), &fp, 1e-6);
    assert_matches_fd("x0", &g.x0, &fx, 1e-6);
}

#[test]
fn converged_solve_gradients_match_finite_differences_of_the_whole_forward() {
    check_converged(false);
}

#[test]
fn converged_solve_gradients_match_finite_differences_with_active_soft_constraints() {
    check_converged(true);
}

#[test]
fn ift_gradients_wrt_q_and_p_match_finite_differences_of_the_forward() {
    check_qp_gradients(false);
}

#[test]
fn ift_gradients_wrt_q_and_p_match_finite_differences_with_active_soft_constraints() {
    check_qp_gradients(true);
}

fn check_x0_gradient(with_obstacle: bool) {
    let batch = test_batch(2, 1, with_obstacle);
    let (q, p, x0) = test_inputs(&batch, 3);
    let w = [0.5, -1.0, 2.0, 0.25, -0.3, 0.8, 0.1, 1.2];
    let sols = solve_batch(&batch, &q, &p, &x0);
    let g = backward_batch(&batch, &sols, &q, &p, &w, true);
    let h = 1e-6;
    let mut ift = Vec::new();
    let mut fds = Vec::new();
    for k in 0..x0.len() {
        let mut plus = x0.clone();
        let mut minus = x0.clone();
        plus[k] += h;
        minus[k] -= h;
        ift.push(g.x0[k]);
        fds.push((loss(&batch, &w, &q, &p, &plus) - loss(&batch, &w, &q, &p, &minus)) / (2.0 * h));
    }
    assert_matches_fd("x0", &ift, &fds, 1e-6);
}

#[test]
fn x0_gradient_matches_finite_differences_of_the_whole_forward() {
    check_x0_gradient(false);
}

#[test]
fn x0_gradient_matches_finite_differences_with_active_soft_constraints() {
    check_x0_gradient(true);
}

#[test]
fn pcg_with_enough_iterations_equals_riccati_in_forward_and_backward() {
    let riccati = test_batch(2, 1, true);
    let mut pcg = riccati.clone();
    pcg.opts.solver = LqSolver::Pcg;
    pcg.opts.pcg = crate::mpc::pcg::PcgOptions { max_iters: 400, tol: 1e-14 };
    let (q, p, x0) = test_inputs(&riccati, 9);
    let (sr, sp) = (solve_batch(&riccati, &q, &p, &x0), solve_batch(&pcg, &q, &p, &x0));
    let (ur, up) = (first_inputs(&sr), first_inputs(&sp));
    for (a, b) in ur.iter().zip(&up) {
        assert!((a - b).abs() <= 1e-8 * (1.0 + a.abs()), "u0: riccati {a} vs pcg {b}");
    }
    assert!(sp.iter().all(|s| s.stats.pcg_residual <= 1e-10), "PCG residual not reported or too large");
    assert!(sr.iter().all(|s| s.stats.pcg_residual.is_nan()));
    let w = [1.0, -0.5, 0.25, 2.0, 0.3, 0.1, -1.0, 0.7];
    let (gr, gp) = (backward_batch(&riccati, &sr, &q, &p, &w, false), backward_batch(&pcg, &sp, &q, &p, &w, false));
    let scale = gr.q.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    for (a, b) in gr.q.iter().zip(&gp.q) {
        assert!((a - b).abs() <= 1e-7 * scale, "dQ: {a} vs {b}");
    }
    // The paper's 20 iterations are an approximate solve: its residual is reported.
    let mut paper = pcg.clone();
    paper.opts.pcg.max_iters = 20;
    let s20 = solve_batch(&paper, &q, &p, &x0);
    assert!(s20.iter().all(|s| s.stats.pcg_residual.is_finite() && s.stats.pcg_residual > 1e-10));
}

#[test]
fn fallback_problems_get_zero_gradients() {
    let batch = test_batch(2, 1, false);
    let (q, p, mut x0) = test_inputs(&batch, 1);
    x0[13 + 3] = f64::NAN;
    let sols = solve_batch(&batch, &q, &p, &x0);
    assert!(sols[0].stats.fallback.is_none());
    assert!(sols[1].stats.fallback.is_some());
    assert_eq!(&first_inputs(&sols)[4..], batch.model.params.hover_input().as_slice());
    let g = backward_batch(&batch, &sols, &q, &p, &[1.0; 8], true);
    let per = (batch.horizon + 1) * NW;
    assert!(g.q[per..].iter().all(|v| *v == 0.0));
    assert!(g.q[..per].iter().any(|v| *v != 0.0));
}

/// 7 obstacle training problems (a short group of lanes) at `iterations` SQP iterations,
/// problem 5 with a non-finite start (a fallback).
fn obstacle_problems_with_a_fallback(iterations: usize) -> (MpcBatch, Vec<f64>, Vec<f64>, Vec<f64>) {
    let (batch, q, p, mut x0) = crate::bench::mpc_training_problems(crate::env::ScenarioKind::Obstacle, 7, iterations, 5, 2.0, Some(0.3));
    x0[5 * 13 + 3] = f64::NAN;
    (batch, q, p, x0)
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Every stage's feedback gain of a solution's factorisation (empty without one).
fn gains(s: &MpcSolution) -> Vec<f64> {
    s.factor.iter().flat_map(|f| f.stages.iter().flat_map(|st| st.gain.iter().copied())).collect()
}

#[test]
fn the_batch_equals_one_solve_at_a_time_bit_for_bit() {
    // solve_batch factorises its problems' first LQ four at a time in vector lanes and
    // recycles their cost buffers: its solutions must be those of `solve`, one problem at a
    // time, bit for bit (7 problems: a short group; 1 and 3 SQP iterations; a sphere in
    // the way; one non-finite start that falls back).
    for iterations in [1, 3] {
        let (batch, q, p, x0) = obstacle_problems_with_a_fallback(iterations);
        let t = batch.horizon;
        let sols = solve_batch(&batch, &q, &p, &x0);
        for (b, s) in sols.iter().enumerate() {
            let (qb, pb) = (rows::<12, 4>(&q, b, t), rows::<12, 4>(&p, b, t));
            let a: [f64; 13] = x0[b * 13..(b + 1) * 13].try_into().unwrap();
            let state = State::from_array(&a).unwrap_or_else(|| {
                let mut s = State::at_rest(Vector3::zeros(), 0.0);
                s.p.x = f64::NAN;
                s
            });
            let inst = MpcInstance { x0: state, reference: batch.references[b], q: qb, p: pb, soft: &batch.soft[b], warm_start: None };
            let one = super::super::solver::solve(&batch.model, &batch.opts, &inst);
            let what = format!("K = {iterations}, problem {b}");
            assert_eq!(bits(s.u0.as_slice()), bits(one.u0.as_slice()), "{what}: u0");
            assert_eq!(format!("{:?}", s.stats), format!("{:?}", one.stats), "{what}: stats (NaN fields compared as text)");
            let traj = |x: &MpcSolution| x.states.iter().flat_map(|s| s.to_array()).chain(x.inputs.iter().flat_map(|u| u.iter().copied())).collect::<Vec<_>>();
            assert_eq!(bits(&traj(s)), bits(&traj(&one)), "{what}: predicted trajectory");
            assert_eq!(bits(&gains(s)), bits(&gains(&one)), "{what}: gains");
            assert_eq!(s.lq.dynamics, one.lq.dynamics, "{what}: dynamics");
            if s.stats.fallback.is_none() {
                assert!(s.lq.costs.is_empty() && one.lq.costs.len() == t + 1, "{what}: the batch keeps no stage costs (Riccati)");
            }
        }
        assert_eq!(sols[5].stats.fallback, Some(super::super::solver::Fallback::NonFiniteInput));
    }
}

#[test]
fn lean_solutions_give_the_full_solutions_gradients_and_linearisation() {
    // solve_batch_for_gradients keeps per problem only the trajectories and the first-input
    // sensitivity: the same forward bit for bit, the same Q/P gradients up to the rounding
    // of a different summation order, and a rebuilt linearisation (hence the x̃ gradient
    // and the stability bounds, tested in `stability`) bit for bit the full one. 7 obstacle problems with one
    // non-finite start; K = 3 solves are kept whole.
    for iterations in [1, 3] {
        let (batch, q, p, x0) = obstacle_problems_with_a_fallback(iterations);
        let t = batch.horizon;
        let full = solve_batch(&batch, &q, &p, &x0);
        let lean = solve_batch_for_gradients(&batch, &q, &p, &x0);
        assert_eq!(bits(&first_inputs(&lean)), bits(&first_inputs(&full)), "K = {iterations}: u0");
        for (b, (l, f)) in lean.iter().zip(&full).enumerate() {
            let expect_lean = iterations == 1 && b != 5;
            assert_eq!(is_lean(l), expect_lean, "K = {iterations}, problem {b}: lean");
            assert!(f.sensitivity.is_none() && !is_lean(f));
            if expect_lean {
                assert!(l.lq.dynamics.is_empty() && l.factor.is_none() && l.lq_solution.is_none());
                // Formed in the batch's recycled buffers (the second group's in the first's):
                // the sensitivity of the whole solution, formed afresh.
                let fresh = FirstInputSensitivity::of(&batch, &batch.references[b], f, &mut Vec::new(), &mut DecisionScratch::new(NW)).expect("a one-iteration Riccati solve");
                let entry_bits = |s: &FirstInputSensitivity<4>| bits(&s.entries.iter().flat_map(|(row, w)| row.iter().chain([w]).copied()).collect::<Vec<_>>());
                assert_eq!(entry_bits(l.sensitivity.as_ref().unwrap()), entry_bits(&fresh), "problem {b}: sensitivity");
                let r = with_linearisation(&batch, b, l, &q, &p);
                assert_eq!(r.lq.dynamics, f.lq.dynamics, "problem {b}: rebuilt dynamics");
                assert_eq!(bits(&gains(&r)), bits(&gains(f)), "problem {b}: rebuilt gains");
                let lq_sol = |x: &MpcSolution| x.lq_solution.iter().flat_map(|s| s.x.iter().flat_map(|v| v.iter().copied()).chain(s.u.iter().flat_map(|v| v.iter().copied()))).collect::<Vec<_>>();
                assert_eq!(bits(&lq_sol(&r)), bits(&lq_sol(f)), "problem {b}: rebuilt LQ solution");
            } else {
                assert!(matches!(with_linearisation(&batch, b, l, &q, &p), std::borrow::Cow::Borrowed(_)));
            }
        }
        let w: Vec<f64> = (0..7 * 4).map(|i| ((i as f64) * 0.7).sin()).collect();
        // ∂/∂Q, ∂/∂P from the sensitivities against the adjoint solve of the full solutions.
        let (gl, gf) = (backward_batch(&batch, &lean, &q, &p, &w, false), backward_batch(&batch, &full, &q, &p, &w, false));
        for (name, a, e) in [("Q", &gl.q, &gf.q), ("P", &gl.p, &gf.p)] {
            let scale = e.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(scale > 1e-3, "{name}: gradients vanish");
            for (k, (x, y)) in a.iter().zip(e.iter()).enumerate() {
                assert!((x - y).abs() <= 1e-12 * scale, "K = {iterations}, {name} entry {k}: lean {x} vs full {y}");
            }
        }
        // With ∂/∂x̃ the lean solutions are rebuilt: the full backward, bit for bit.
        let (gl, gf) = (backward_batch(&batch, &lean, &q, &p, &w, true), backward_batch(&batch, &full, &q, &p, &w, true));
        assert_eq!((bits(&gl.q), bits(&gl.p), bits(&gl.x0)), (bits(&gf.q), bits(&gf.p), bits(&gf.x0)), "K = {iterations}: backward with x̃");
        let per = (t + 1) * NW;
        assert!(gl.q[5 * per..6 * per].iter().all(|v| *v == 0.0), "the fallback's gradient is zero");
    }
}
