//! The SQP of one problem: convergence, fallbacks, the predicted trajectory, the warm start.

use nalgebra::Vector3;

use super::*;
use crate::mpc::config::MpcConfig;
use crate::mpc::quadrotor::problem::{NW, Reference, SoftConstraints, flat_weights};
use crate::quadrotor::{Input, Quadrotor, QuadrotorParams, State, boxminus, boxplus, yaw_quat};

fn problem() -> (Quadrotor, Vec<f64>, Vec<f64>, SoftConstraints) {
    let model = Quadrotor::new(QuadrotorParams::default()).unwrap();
    let (q, p) = MpcConfig::default().fixed_weights(&crate::quadrotor::QuadrotorParams::default().hover_input());
    let (q, p) = (flat_weights(&q), flat_weights(&p));
    let soft = SoftConstraints {
        weight: 20.0,
        obstacle_weight: 50.0,
        sharpness: 1.0,
        obstacle_sharpness: 30.0,
        u_min: model.params.input_min(),
        u_max: model.params.input_max(),
        spheres: Vec::new(),
        margin_m: 0.1,
        terminal: None,
    };
    (model, q, p, soft)
}

fn instance<'a>(q: &'a [f64], p: &'a [f64], soft: &'a SoftConstraints) -> MpcInstance<'a> {
    MpcInstance {
        x0: State::at_rest(Vector3::new(0.15, -0.1, 0.45), 0.1),
        reference: Reference { p: Vector3::new(0.0, 0.0, 0.5), q_d: yaw_quat(0.2) },
        q,
        p,
        soft,
        warm_start: None,
    }
}

#[test]
fn more_sqp_iterations_converge_on_a_nominal_problem() {
    let (model, q, p, soft) = problem();
    let inst = instance(&q, &p, &soft);
    let residual = |k: usize| {
        let s = solve(&model, &SqpOptions { iterations: k, ..SqpOptions::default() }, &inst);
        assert_eq!(s.stats.fallback, None);
        s.stats.kkt_residual
    };
    let r: Vec<f64> = [1, 2, 4, 8, 30].iter().map(|&k| residual(k)).collect();
    for w in r.windows(2) {
        assert!(w[1] < w[0], "KKT residual did not decrease: {r:?}");
    }
    assert!(r[4] < 1e-6 * r[0], "not converged after 30 iterations: {r:?}");
}

#[test]
fn non_finite_input_falls_back_to_hover() {
    let (model, q, p, soft) = problem();
    let mut inst = instance(&q, &p, &soft);
    inst.x0.v.x = f64::NAN;
    let s = solve(&model, &SqpOptions::default(), &inst);
    assert_eq!(s.stats.fallback, Some(Fallback::NonFiniteInput));
    assert_eq!(s.u0, model.params.hover_input());
    let mut bad_q = q.clone();
    bad_q[3 * NW + 2] = f64::INFINITY;
    let inst = MpcInstance { q: &bad_q, ..instance(&q, &p, &soft) };
    assert_eq!(solve(&model, &SqpOptions::default(), &inst).stats.fallback, Some(Fallback::NonFiniteInput));
}

#[test]
fn predicted_trajectory_starts_at_the_observed_state_and_follows_the_lq_model() {
    let (model, q, p, soft) = problem();
    let inst = instance(&q, &p, &soft);
    let s = solve(&model, &SqpOptions::default(), &inst);
    assert!(boxminus(&s.states[0], &inst.x0).amax() < 1e-12);
    // The first step of the prediction moves toward the target (dx < 0 from x = 0.15).
    let sol = s.lq_solution.as_ref().unwrap();
    assert_eq!(s.u0, s.nominal_inputs[0] + sol.u[0]);
    assert!(s.states[s.states.len() - 1].p.x < inst.x0.p.x);
}

/// Issue 29: the shifted warm start, flown in closed loop for 400 steps from a 1.5 m
/// offset with a seeded disturbance on every step, stays finite, never falls back, and
/// its solution costs (the MPC's own objective at the solved plan) no more than the
/// solution from the hover guess at the same state, within 10 % at any step and on
/// average below it. Before the fix the same loop diverged (KKT residual 1e307).
#[test]
fn the_shifted_warm_start_stays_finite_and_within_the_hover_solutions_cost() {
    use rand::{Rng, SeedableRng};
    let model = Quadrotor::new(QuadrotorParams::default()).unwrap();
    let cfg = MpcConfig::default();
    let (q, p) = cfg.fixed_weights(&crate::quadrotor::QuadrotorParams::default().hover_input());
    let (q, p) = (flat_weights(&q), flat_weights(&p));
    let soft = cfg.soft_constraints(&model.params, Vec::new());
    let opts = cfg.sqp_options();
    let reference = Reference { p: Vector3::new(1.0, -0.8, 1.2), q_d: yaw_quat(2.5) };
    let mut x = State::at_rest(Vector3::new(0.0, 0.0, 0.5), -0.4);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(29);
    let mut plan: Option<Vec<Input>> = None;
    let (mut worst, mut ratios) = (0.0f64, Vec::new());
    for k in 0..400 {
        let inst = MpcInstance { x0: x, reference, q: &q, p: &p, soft: &soft, warm_start: plan.as_deref() };
        let warm = solve(&model, &opts, &inst);
        let hover = solve(&model, &opts, &MpcInstance { warm_start: None, ..inst.clone() });
        for s in [&warm, &hover] {
            assert_eq!(s.stats.fallback, None, "step {k}");
            assert!(s.stats.kkt_residual.is_finite() && s.u0.iter().all(|v| v.is_finite()), "step {k}");
        }
        let (cw, ch) = (total_cost(&model, &inst, &warm.states, &warm.inputs), total_cost(&model, &inst, &hover.states, &hover.inputs));
        worst = worst.max(cw / ch);
        ratios.push(cw / ch);
        plan = Some(warm.inputs.clone());
        let d = crate::quadrotor::Tangent::from_fn(|_, _| rng.random_range(-0.5..0.5) * model.params.dt_s);
        x = boxplus(&model.step(&x, &model.params.clamp_input(&warm.u0)), &d);
    }
    let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
    assert!(worst <= 1.1 && mean <= 1.0, "warm/hover solution cost: worst {worst:.4}, mean {mean:.4}");
    assert!((x.p - reference.p).norm() < 0.1, "the warm-started loop reached the target: {:.3} m off", (x.p - reference.p).norm());
}
