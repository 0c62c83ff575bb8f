//! The cart-pole as a first-class plant: its terms against central differences, the whole
//! forward's finite differences against the IFT backward at 1, 2, 3, 5 and 30 SQP
//! iterations, the op under autodiff on NdArray and wgpu; and the generic [`Tracking`]
//! problem with every second-order default against the quadrotor's analytic one.

use std::sync::Arc;

use burn::tensor::{Device, Tensor, TensorData};
use nalgebra::{Matrix4, Vector1, Vector4};
use rand::{Rng, SeedableRng};

use super::*;
use crate::device::{DeviceChoice, init_device};
use crate::mpc::{
    Batch, GradientPath, InputBox, MpcProblem, Solution, SqpOptions, Tracking, backward_batch, check_plant, first_inputs, gradient_path_counts, mpc_first_input, solve_batch,
    test_batch, test_inputs,
};
use crate::quadrotor::{Quadrotor, QuadrotorParams};

type CartPoleMpc = Tracking<CartPole>;

/// `n` cart-pole problems (horizon 10) towards upright at cart positions 0, 0.2, …, with
/// a terminal metric 5 I and the force box at γ = 5, β = 2.
fn batch(n: usize, iterations: usize) -> Batch<CartPoleMpc, 4, 1> {
    let plant = CartPole::default();
    let soft = InputBox { terminal: Some(Arc::new(Matrix4::identity() * 5.0)), ..InputBox::of(&plant, 5.0, 2.0) };
    Batch {
        model: Tracking(plant),
        opts: SqpOptions { iterations, ..SqpOptions::default() },
        horizon: 10,
        references: (0..n).map(|b| Vector4::new(0.2 * b as f64, 0.0, 0.0, 0.0)).collect(),
        soft: vec![soft; n],
        warm_starts: None,
    }
}

/// Random Q around [1, 0.1, 10, 0.1 | 0.01], small P, starts off the target and tilted.
fn inputs(n: usize, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let base = [1.0, 0.1, 10.0, 0.1, 0.01];
    let (mut q, mut p) = (Vec::new(), Vec::new());
    for _ in 0..n * 11 {
        for b in base {
            q.push(b * (0.5 + rng.random::<f64>()));
            p.push(0.2 * (2.0 * rng.random::<f64>() - 1.0));
        }
    }
    let x0 = (0..n).flat_map(|b| [0.5 + 0.1 * b as f64, -0.2, 0.3, 0.5]).collect();
    (q, p, x0)
}

fn loss<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(batch: &Batch<M, NX, NU>, w: &[f64], q: &[f64], p: &[f64], x0: &[f64]) -> f64 {
    first_inputs(&solve_batch(batch, q, p, x0)).iter().zip(w).map(|(a, b)| a * b).sum()
}

/// The IFT gradient of every entry of Q, P and x̃ against central differences of the
/// whole forward: norm-wise and entry-wise relative to the largest, ≤ `tol`.
fn assert_gradients_match_fd<M: MpcProblem<NX, NU>, const NX: usize, const NU: usize>(batch: &Batch<M, NX, NU>, q: &[f64], p: &[f64], x0: &[f64], tol: f64, what: &str) {
    let w: Vec<f64> = (0..batch.len() * NU).map(|i| ((i as f64) * 0.7 + 0.3).sin()).collect();
    let sols = solve_batch(batch, q, p, x0);
    assert!(sols.iter().all(|s| s.stats.fallback.is_none()), "{what}: a solve fell back");
    let g = backward_batch(batch, &sols, q, p, &w, true);
    let h = 1e-6;
    for (name, grad, which) in [("Q", &g.q, 0), ("P", &g.p, 1), ("x̃", &g.x0, 2)] {
        let base = [q, p, x0][which];
        let fd: Vec<f64> = (0..base.len())
            .map(|k| {
                let at = |s: f64| {
                    let mut v = base.to_vec();
                    v[k] += s * h;
                    let (qq, pp, xx) = match which {
                        0 => (&v[..], p, x0),
                        1 => (q, &v[..], x0),
                        _ => (q, p, &v[..]),
                    };
                    loss(batch, &w, qq, pp, xx)
                };
                (at(1.0) - at(-1.0)) / (2.0 * h)
            })
            .collect();
        let scale = fd.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(scale > 1e-3, "{what} {name}: the gradient vanishes");
        let norm = |v: &mut dyn Iterator<Item = f64>| v.map(|x| x * x).sum::<f64>().sqrt();
        let err = norm(&mut grad.iter().zip(&fd).map(|(a, b)| a - b)) / norm(&mut fd.iter().copied());
        assert!(err <= tol, "{what} {name}: relative error {err:e}");
        for (k, (a, b)) in grad.iter().zip(&fd).enumerate() {
            assert!((a - b).abs() <= tol * scale, "{what} {name} entry {k}: IFT {a} vs FD {b}");
        }
    }
}

#[test]
fn check_plant_passes_on_both_plants_and_names_a_wrong_term() {
    let cp = CartPole::default();
    let (x, u, r) = (Vector4::new(0.3, -0.4, 0.7, 1.1), Vector1::new(3.0), Vector4::new(0.2, 0.0, 0.0, 0.0));
    let report = check_plant(&cp, &x, &u, &r, Some(x.as_slice()), 1e-6).unwrap_or_else(|e| panic!("cart-pole: {e}"));
    assert!(report.terms.iter().any(|t| t.term.starts_with("d_jacobians (δx_2)")), "every direction is checked");
    let quad = Quadrotor::new(QuadrotorParams::default()).unwrap();
    let xq = crate::quadrotor::State { v: nalgebra::Vector3::new(0.3, -0.2, 0.1), w: nalgebra::Vector3::new(0.4, -0.3, 0.2), ..crate::quadrotor::State::at_rest(nalgebra::Vector3::new(0.1, 0.2, 0.4), 0.7) };
    let xq = crate::quadrotor::boxplus(&xq, &crate::quadrotor::Tangent::from_fn(|k, _| 0.05 * (k as f64 + 1.0).sin()));
    let rq = crate::mpc::Reference { p: nalgebra::Vector3::new(0.0, 0.0, 0.5), q_d: crate::quadrotor::yaw_quat(0.3) };
    let uq = nalgebra::Vector4::new(9.0, 0.01, -0.02, 0.005);
    check_plant(&quad, &xq, &uq, &rq, Some(&xq.to_array()), 1e-6).unwrap_or_else(|e| panic!("quadrotor: {e}"));

    /// The cart-pole with the sign of B's pole row flipped.
    #[derive(Clone, Debug)]
    struct WrongB(CartPole);
    impl Plant<4, 1> for WrongB {
        type State = Vector4<f64>;
        type Reference = Vector4<f64>;
        const STATE_LEN: usize = 4;
        fn state_from_flat(&self, f: &[f64]) -> Option<Vector4<f64>> {
            self.0.state_from_flat(f)
        }
        fn is_finite(&self, x: &Vector4<f64>) -> bool {
            self.0.is_finite(x)
        }
        fn step(&self, x: &Vector4<f64>, u: &Vector1<f64>) -> Vector4<f64> {
            self.0.step(x, u)
        }
        fn jacobians(&self, x: &Vector4<f64>, u: &Vector1<f64>) -> (Matrix<4, 4>, Matrix<4, 1>) {
            let (a, mut b) = self.0.jacobians(x, u);
            b[3] = -b[3];
            (a, b)
        }
        fn boxplus(&self, x: &Vector4<f64>, d: &Vector<4>) -> Vector4<f64> {
            x + d
        }
        fn boxminus(&self, y: &Vector4<f64>, x: &Vector4<f64>) -> Vector<4> {
            y - x
        }
        fn nominal_input(&self) -> Vector<1> {
            Vector1::zeros()
        }
        fn input_bounds(&self) -> (Vector<1>, Vector<1>) {
            self.0.input_bounds()
        }
        fn error(&self, x: &Vector4<f64>, r: &Vector4<f64>) -> Vector<4> {
            x - r
        }
    }
    let err = check_plant(&WrongB(cp), &x, &u, &r, None, 1e-6).unwrap_err();
    assert_eq!(err.0.iter().map(|t| t.term.as_str()).collect::<Vec<_>>(), ["jacobians: B"], "{err}");
    assert!(err.to_string().contains("entry (3, 0)"), "{err}");
}

#[test]
fn cartpole_gradients_match_finite_differences_of_the_whole_forward_at_every_iteration_count() {
    for iterations in [1, 2, 3, 5, 30] {
        let b = batch(2, iterations);
        let (q, p, x0) = inputs(2, 40 + iterations as u64);
        let counts = gradient_path_counts(&solve_batch(&b, &q, &p, &x0));
        match iterations {
            1 | 2 => assert_eq!(counts.unrolled, 2, "K = {iterations}: {counts:?}"),
            30 => assert_eq!(counts.fixed_point, 2, "K = 30 converges: {counts:?}"),
            _ => {}
        }
        assert_gradients_match_fd(&b, &q, &p, &x0, 1e-6, &format!("K = {iterations}"));
    }
}

/// A strong soft box (γ = 100, β = 20 on |f| ≤ 20 N) and starts far from upright: the full
/// Gauss-Newton step of the last iteration overshoots (the softplus's model is flat away
/// from the corner), so with two or more iterations it is line-searched like the others.
/// Then the output never costs more than the initial guess, so the box's violation is at
/// most J(initial guess)/γ at every iteration count, and the gradients of solves whose last
/// step was shortened (α < 1) match finite differences of the whole forward.
#[test]
fn a_bounded_problem_from_far_away_keeps_its_first_input_near_the_box_at_every_iteration_count() {
    let plant = CartPole::default();
    let (gamma, f_max) = (100.0, plant.max_force_n);
    let n = 24;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(48);
    let x0: Vec<f64> = (0..n).flat_map(|_| [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0), rng.random_range(-1.0..1.0), rng.random_range(-3.0..3.0)]).collect();
    let q: Vec<f64> = (0..n * 11).flat_map(|_| [5.0, 0.5, 20.0, 0.5, 0.02]).collect();
    let p = vec![0.0; q.len()];
    let make = |iterations: usize| Batch {
        model: Tracking(plant.clone()),
        opts: SqpOptions { iterations, ..SqpOptions::default() },
        horizon: 10,
        references: vec![Vector4::zeros(); n],
        soft: vec![InputBox::of(&plant, gamma, 20.0); n],
        warm_starts: None,
    };
    // J of the initial guess (the nominal input's rollout), per problem.
    let model = Tracking(plant.clone());
    let soft = InputBox::of(&plant, gamma, 20.0);
    let initial_cost = |b: usize| {
        let mut x = Vector4::from_column_slice(&x0[4 * b..4 * b + 4]);
        let w = 5;
        let mut j = 0.0;
        for i in 0..=10 {
            let u = plant.nominal_input();
            j += model.stage_cost(&x, &u, &q[(b * 11 + i) * w..(b * 11 + i + 1) * w], &p[..w], &Vector4::zeros(), &soft);
            x = plant.step(&x, &u);
        }
        j
    };
    let mut shortened = Vec::new();
    for iterations in [2, 3, 5, 10, 30] {
        let batch = make(iterations);
        let sols = solve_batch(&batch, &q, &p, &x0);
        for (b, s) in sols.iter().enumerate() {
            assert!(s.stats.fallback.is_none(), "K = {iterations}, problem {b}: fell back");
            let violation = (s.u0[0].abs() - f_max).max(0.0);
            let bound = initial_cost(b) / gamma;
            assert!(violation <= bound + 1e-9, "K = {iterations}, problem {b}: u0 = {} leaves the ±{f_max} box by {violation}, beyond J0/γ = {bound}", s.u0[0]);
            if s.last_alpha < 1.0 && s.last_alpha > 0.0 && iterations <= 3 {
                shortened.push((iterations, b));
            }
        }
    }
    assert!(!shortened.is_empty(), "no last step was shortened: the test no longer exercises the line search of the last step");
    // The gradients where the last step was shortened (two problems of each such K).
    for iterations in [2, 3] {
        let picked: Vec<usize> = shortened.iter().filter(|(k, _)| *k == iterations).map(|(_, b)| *b).take(2).collect();
        if picked.is_empty() {
            continue;
        }
        let sub = |v: &[f64], w: usize| picked.iter().flat_map(|b| v[b * w..(b + 1) * w].to_vec()).collect::<Vec<f64>>();
        let mut batch = make(iterations);
        batch.references.truncate(picked.len());
        batch.soft.truncate(picked.len());
        assert_gradients_match_fd(&batch, &sub(&q, 55), &sub(&p, 55), &sub(&x0, 4), 1e-6, &format!("K = {iterations}, last step shortened"));
    }
}

/// The quadrotor with only the methods a plant must provide: every second-order term,
/// the error's Jacobian and the chart Jacobians come from the trait's central differences.
#[derive(Clone, Debug)]
struct FdQuadrotor(Quadrotor);

impl Plant<12, 4> for FdQuadrotor {
    type State = crate::quadrotor::State;
    type Reference = crate::mpc::Reference;
    const STATE_LEN: usize = 13;
    fn state_from_flat(&self, f: &[f64]) -> Option<Self::State> {
        self.0.state_from_flat(f)
    }
    fn non_finite_state(&self) -> Self::State {
        self.0.non_finite_state()
    }
    fn is_finite(&self, x: &Self::State) -> bool {
        x.is_finite()
    }
    fn step(&self, x: &Self::State, u: &Vector<4>) -> Self::State {
        self.0.step(x, u)
    }
    fn jacobians(&self, x: &Self::State, u: &Vector<4>) -> (Matrix<12, 12>, Matrix<12, 4>) {
        self.0.jacobians(x, u)
    }
    fn boxplus(&self, x: &Self::State, d: &Vector<12>) -> Self::State {
        crate::quadrotor::boxplus(x, d)
    }
    fn boxminus(&self, y: &Self::State, x: &Self::State) -> Vector<12> {
        crate::quadrotor::boxminus(y, x)
    }
    fn nominal_input(&self) -> Vector<4> {
        self.0.params.hover_input()
    }
    fn input_bounds(&self) -> (Vector<4>, Vector<4>) {
        (self.0.params.input_min(), self.0.params.input_max())
    }
    fn clamp_input(&self, u: &Vector<4>) -> Vector<4> {
        self.0.params.clamp_input(u)
    }
    fn error(&self, x: &Self::State, r: &Self::Reference) -> Vector<12> {
        Plant::error(&self.0, x, r)
    }
    fn gradient_to_flat(&self, x: &Self::State, g: &Vector<12>, out: &mut [f64]) {
        self.0.gradient_to_flat(x, g, out)
    }
}

#[test]
fn the_generic_problem_with_central_difference_defaults_equals_the_analytic_quadrotor() {
    // Same problems (no sphere, no terminal metric), one solved by the quadrotor's own
    // analytic problem, one by Tracking of a plant that provides only first-order terms.
    for iterations in [1, 3] {
        let mut quad = test_batch(3, iterations, false);
        for s in &mut quad.soft {
            s.terminal = None;
        }
        let (q, p, x0) = test_inputs(&quad, 5);
        let s0 = &quad.soft[0];
        let generic = Batch {
            model: Tracking(FdQuadrotor(quad.model.clone())),
            opts: quad.opts.clone(),
            horizon: quad.horizon,
            references: quad.references.clone(),
            soft: vec![InputBox { weight: s0.weight, sharpness: s0.sharpness, u_min: s0.u_min, u_max: s0.u_max, terminal: None }; quad.len()],
            warm_starts: None,
        };
        let (sa, sg) = (solve_batch(&quad, &q, &p, &x0), solve_batch(&generic, &q, &p, &x0));
        for (a, b) in first_inputs(&sa).iter().zip(&first_inputs(&sg)) {
            assert!((a - b).abs() <= 1e-10 * (1.0 + a.abs()), "K = {iterations}: u0 {a} vs {b}");
        }
        let w: Vec<f64> = (0..quad.len() * 4).map(|i| ((i as f64) * 0.9).cos()).collect();
        let (ga, gg) = (backward_batch(&quad, &sa, &q, &p, &w, true), backward_batch(&generic, &sg, &q, &p, &w, true));
        for (name, a, b) in [("Q", &ga.q, &gg.q), ("P", &ga.p, &gg.p), ("x̃", &ga.x0, &gg.x0)] {
            let scale = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(scale > 1e-3, "{name}: gradients vanish");
            let worst = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f64, f64::max) / scale;
            assert!(worst <= 1e-7, "K = {iterations}, {name}: analytic vs generic differ by {worst:e} of the largest entry");
        }
    }
}

fn check_op(device: Device) {
    let device = device.autodiff();
    let b = Arc::new(batch(3, 2));
    let (q, p, x0) = inputs(3, 9);
    let rounded = |v: &[f64]| v.iter().map(|x| *x as f32 as f64).collect::<Vec<_>>();
    let t3 = |v: &[f64]| Tensor::<3>::from_data(TensorData::new(v.iter().map(|x| *x as f32).collect::<Vec<_>>(), [3, 11, 5]), &device).require_grad();
    let (tq, tp) = (t3(&q), t3(&p));
    let tx = Tensor::<2>::from_data(TensorData::new(x0.iter().map(|x| *x as f32).collect::<Vec<_>>(), [3, 4]), &device).require_grad();
    let w = [0.5f32, -1.0, 2.0];
    let (u0, sols): (_, Arc<Vec<Solution<CartPoleMpc, 4, 1>>>) = mpc_first_input(tq.clone(), tp.clone(), tx.clone(), b.clone()).unwrap();
    assert_eq!(u0.dims(), [3, 1]);
    assert!(sols.iter().all(|s| s.stats.gradient_path == GradientPath::Unrolled && s.steps.len() == 1));
    let grads = (u0 * Tensor::<2>::from_data(TensorData::new(w.to_vec(), [3, 1]), &device)).sum().backward();
    let (qr, pr, xr) = (rounded(&q), rounded(&p), rounded(&x0));
    let host_sols = solve_batch(&b, &qr, &pr, &xr);
    let host = backward_batch(&b, &host_sols, &qr, &pr, &w.map(f64::from), true);
    let data = |t: Option<TensorData>| -> Vec<f64> { t.expect("gradient").iter::<f64>().collect() };
    let gx = data(tx.grad(&grads).map(|t| t.into_data()));
    for (name, got, want) in [("q", data(tq.grad(&grads).map(|t| t.into_data())), &host.q), ("p", data(tp.grad(&grads).map(|t| t.into_data())), &host.p), ("x0", gx, &host.x0)] {
        let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(scale > 1e-3, "{name}: gradients vanish");
        for (a, b) in got.iter().zip(want.iter()) {
            assert!((a - b).abs() <= 1e-4 * scale, "{name}: {a} vs host {b}");
        }
    }
}

#[test]
fn the_cartpole_op_gradient_equals_the_host_gradient_on_ndarray() {
    check_op(init_device(DeviceChoice::Ndarray).unwrap());
}

#[test]
fn the_cartpole_op_gradient_equals_the_host_gradient_on_wgpu_when_an_adapter_exists() {
    if let Some(d) = crate::device::wgpu_for_test("cart-pole MPC op test") {
        check_op(d);
    }
}

#[test]
fn a_non_finite_cartpole_start_falls_back_to_the_nominal_input_with_zero_gradients() {
    let b = batch(2, 3);
    let (q, p, mut x0) = inputs(2, 12);
    x0[4 + 2] = f64::NAN;
    let sols = solve_batch(&b, &q, &p, &x0);
    assert!(sols[0].stats.fallback.is_none());
    assert_eq!(sols[1].stats.fallback, Some(crate::mpc::Fallback::NonFiniteInput));
    assert_eq!(sols[1].u0, b.model.0.nominal_input());
    let g = backward_batch(&b, &sols, &q, &p, &[1.0, 1.0], true);
    let per = 11 * 5;
    assert!(g.q[per..].iter().chain(&g.p[per..]).chain(&g.x0[4..]).all(|v| *v == 0.0), "the fallback's gradient is zero");
    assert!(g.q[..per].iter().any(|v| *v != 0.0) && g.x0[..4].iter().any(|v| *v != 0.0), "the other problem keeps its gradient");
}

#[test]
fn the_op_checks_the_plants_own_shapes() {
    let device = init_device(DeviceChoice::Ndarray).unwrap();
    let b = Arc::new(batch(2, 1));
    let w = Tensor::<3>::zeros([2, 11, 5], &device);
    // A quadrotor-sized state is refused with the cart-pole's shape in the message.
    let err = mpc_first_input(w.clone(), w.clone(), Tensor::<2>::zeros([2, 13], &device), b.clone()).unwrap_err().to_string();
    assert!(err.contains("x0") && err.contains("[2, 4]"), "{err}");
    let err = mpc_first_input(Tensor::<3>::zeros([2, 11, 16], &device), w.clone(), Tensor::<2>::zeros([2, 4], &device), b.clone()).unwrap_err().to_string();
    assert!(err.contains("q_diag") && err.contains("[2, 11, 5]"), "{err}");
    let (u0, _) = mpc_first_input(w.clone() + 1.0, w, Tensor::<2>::zeros([2, 4], &device), b).unwrap();
    assert_eq!(u0.dims(), [2, 1]);
}

#[test]
fn the_central_difference_defaults_match_the_quadrotors_analytic_terms_term_by_term() {
    // The accuracy docs/your-own-plant.md states for each default, measured on the
    // quadrotor at a generic point: FdQuadrotor's defaults against the analytic terms.
    use crate::mpc::quadrotor::tangent::d_data_du;
    use crate::quadrotor::{Tangent, boxplus, quat_exp, skew};
    use nalgebra::{Matrix3, Vector3};
    let quad = Quadrotor::new(QuadrotorParams::default()).unwrap();
    let fd = FdQuadrotor(quad.clone());
    let x = crate::quadrotor::State { p: Vector3::new(0.2, -0.1, 0.6), v: Vector3::new(0.4, 0.3, -0.2), q: quat_exp(&Vector3::new(0.3, -0.4, 0.9)), w: Vector3::new(0.5, -0.7, 0.3) };
    let y = boxplus(&x, &Tangent::from_fn(|k, _| 0.03 * (k as f64 + 0.5).cos()));
    let u = nalgebra::Vector4::new(11.0, 0.05, -0.03, 0.02);
    let r = crate::mpc::Reference { p: Vector3::new(0.0, 0.0, 0.5), q_d: crate::quadrotor::yaw_quat(0.4) };
    let rel = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max) / b.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    let e_err = rel(fd.error_jacobian(&x, &r).as_slice(), Plant::error_jacobian(&quad, &x, &r).as_slice());
    let (fy, fx) = fd.boxminus_jacobians(&y, &x);
    let (ay, ax) = Plant::boxminus_jacobians(&quad, &y, &x);
    let bm_err = rel(fy.as_slice(), ay.as_slice()).max(rel(fx.as_slice(), ax.as_slice()));
    let (mut dj_err, mut de_err, mut du_err) = (0.0f64, 0.0f64, 0.0f64);
    // dΘ along δθ_j (the error's Jacobian moves only in its attitude block).
    let qe = (r.q_d.inverse() * x.q).into_inner();
    let (sgn, ve) = (if qe.w >= 0.0 { 1.0 } else { -1.0 }, qe.vector().into_owned());
    for j in 0..12 {
        let d = crate::mpc::unit::<12>(j);
        let ((da, db), (aa, ab)) = (fd.d_jacobians(&x, &u, &d), Plant::d_jacobians(&quad, &x, &u, &d));
        dj_err = dj_err.max(rel(da.as_slice(), aa.as_slice())).max(rel(db.as_slice(), ab.as_slice()));
        let mut de = Matrix::<12, 12>::zeros();
        if (6..9).contains(&j) {
            let e = Vector3::ith(j - 6, 1.0);
            let dve = (e * qe.w + ve.cross(&e)) * 0.5;
            de.fixed_view_mut::<3, 3>(6, 6).copy_from(&((Matrix3::identity() * (-0.5 * ve[j - 6]) + skew(&dve)) * sgn));
        }
        de_err = de_err.max(rel(fd.d_error_jacobian(&x, &r, &d).as_slice(), de.as_slice()));
    }
    let soft = &test_batch(1, 1, false).soft[0];
    for k in 0..4 {
        let (da, db) = fd.d_jacobians_du(&x, &u, &crate::mpc::unit::<4>(k));
        du_err = du_err.max(rel(da.as_slice(), d_data_du(&quad, &x, &u, soft, k).0.as_slice())).max(db.amax());
    }
    // Measured: 6.7e-12, 1.5e-11, 8.6e-12, 4.6e-14 and 5.0e-9.
    for (name, err, bound) in [("error_jacobian", e_err, 1e-9), ("boxminus_jacobians", bm_err, 1e-9), ("d_jacobians", dj_err, 1e-9), ("d_jacobians_du", du_err, 1e-9), ("d_error_jacobian", de_err, 1e-7)] {
        assert!(err <= bound, "{name}: the default is {err:.1e} off the analytic term (bound {bound:.0e})");
    }
}

