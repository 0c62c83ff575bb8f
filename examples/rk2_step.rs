//! How much the MPC's first input u0 and its Jacobian ∂u0/∂x0 change when the quadrotor
//! is predicted with the authors' RK2 midpoint rule instead of the paper's Φ we ship
//! (`Quadrotor::step`, src/quadrotor.rs).
//!
//! ```text
//! cargo run --release --example rk2_step
//! ```
//!
//! The authors' rule (SeaingAnt/stac-mpc at 1ae96b8, `dynamics` of `make_mpx_solve_fn` in
//! transformer_mpc/algorithms/diffmpc_transformer_stab.py, lines 36–50, and the same in
//! `rollout_step`, lines 153–164; the derivative is `mpc_dynamics.state_dot` of
//! transformer_mpc/env/drone_v1.py, lines 125–165, with the centre of mass at the origin):
//! an explicit midpoint step on the 13-vector x = [p, q, v, ω] whose quaternion is
//! renormalised after the half step and after the full step,
//! ```text
//! k(x, u) = [v,  ½ q̂ ⊗ (0, ω),  R(q̂)(f/m e3 − g R(q̂)ᵀ e3),  J⁻¹(τ − ω × Jω)],  q̂ = q/√(|q|² + ε)
//! x_mid = x + (Δt/2) k(x, u),  q_mid ← q_mid/|q_mid|
//! x⁺ = x + Δt k(x_mid, u),     q⁺ ← q⁺/|q⁺|
//! ```
//! with ε = 1e-6 and R(·) their `quat2rotm` (the unit-quaternion formula applied to q̂,
//! not quite orthogonal at |q̂| < 1). So p⁺ = p + Δt v + Δt² a(q)/2 is Φ's; v⁺ uses the
//! acceleration at the half-step attitude; q⁺ = q + (Δt/2) q_mid ⊗ (0, ω_mid) with
//! ω_mid = ω + (Δt/2) ω̇ (the torque turns the vehicle within the step, which Φ's
//! q ⊗ Exp(Δt ω) does not); ω⁺ = ω + Δt ω̇(ω_mid). ε = 0 gives the plain midpoint rule
//! (ε makes hover a non-equilibrium by about 2e-5 m/s²), measured as well.
//!
//! Each plant is the shipped quadrotor (chart, error, box, nominal input) with one step: Φ
//! with analytic Jacobians, Φ with central-difference chart Jacobians (the control), RK2
//! (ε = 1e-6 and 0) with central-difference ones. The MPC is `Tracking` of each: T = 10,
//! the fixed-weight MPC's Q (`q_stage`, `q_terminal` at T), P = 0, no DARE terminal metric,
//! K = 1 and 3 SQP iterations, input box off or the shipped soft box (γ = 1000, β = 1). On 80
//! seeded problems it prints the median / worst of max_k |Δu0_k| [N, N m], ‖Δu0‖/‖u0_Φ‖,
//! max |ΔJ| and ‖ΔJ‖_F/‖J_Φ‖_F for J = ∂u0/∂δx0 (4 × 12, central differences of u0 over
//! x0 ⊞ ±h e_j), and Φ's FD J against its IFT J (the op's backward); first the one-step
//! difference at hover thrust and the two Jacobian blocks Φ lacks. About 10 s on 2 cores.

use std::time::Instant;

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use stac_mpc::mpc::{Batch, InputBox, Instance, Matrix, MpcConfig, Plant, Reference, SqpOptions, Tracking, Vector, backward_batch, solve, solve_batch};
use stac_mpc::quadrotor::{Input, Quadrotor, QuadrotorParams, State, boxminus, boxplus, quat_exp, yaw_quat};

/// How a plant steps.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Rule {
    /// The shipped Φ.
    Phi,
    /// The authors' midpoint rule with their ε in `state_dot`'s normalisation.
    Rk2 { eps: f64 },
}

/// The quadrotor stepped by `rule`; chart Jacobians analytic (Φ only) or by central differences.
#[derive(Clone, Debug)]
struct Quad {
    model: Quadrotor,
    rule: Rule,
    fd: bool,
}

/// The authors' 13-vector as parts: (p, q unnormalised, v, ω).
type Raw = (Vector3<f64>, Quaternion<f64>, Vector3<f64>, Vector3<f64>);

/// The authors' `quat2rotm`, for any quaternion [η, x, y, z].
#[rustfmt::skip]
fn rotm(q: &Quaternion<f64>) -> Matrix3<f64> {
    let (e, x, y, z) = (q.w, q.i, q.j, q.k);
    Matrix3::new(
        2.0 * (e * e + x * x) - 1.0, 2.0 * (x * y - e * z), 2.0 * (x * z + e * y),
        2.0 * (x * y + e * z), 2.0 * (e * e + y * y) - 1.0, 2.0 * (y * z - e * x),
        2.0 * (x * z - e * y), 2.0 * (y * z + e * x), 2.0 * (e * e + z * z) - 1.0,
    )
}

fn v3(v: &Vector3<f64>) -> String {
    format!("[{:.2e}, {:.2e}, {:.2e}]", v.x, v.y, v.z)
}

impl Quad {
    /// k(x, u) of the module doc.
    fn state_dot(&self, x: &Raw, u: &Input, eps: f64) -> Raw {
        let par = &self.model.params;
        let (_, q, v, w) = x;
        let qh = *q * (1.0 / (q.norm_squared() + eps).sqrt());
        let r = rotm(&qh);
        let j = Vector3::from(par.inertia_kg_m2);
        let force = Vector3::new(0.0, 0.0, u[0]) - r.row(2).transpose() * (par.mass_kg * par.gravity_m_s2);
        let w_dot = (Vector3::new(u[1], u[2], u[3]) - w.cross(&j.component_mul(w))).component_div(&j);
        (*v, qh * Quaternion::from_parts(0.0, *w) * 0.5, r * force / par.mass_kg, w_dot)
    }

    fn rk2(&self, x: &State, u: &Input, eps: f64) -> State {
        let dt = self.model.params.dt_s;
        let x0: Raw = (x.p, x.q.into_inner(), x.v, x.w);
        let axpy = |k: &Raw, h: f64| -> Raw { (x0.0 + k.0 * h, x0.1 + k.1 * h, x0.2 + k.2 * h, x0.3 + k.3 * h) };
        let unit = |(p, q, v, w): Raw| -> Raw { (p, q * (1.0 / q.norm().max(1e-6)), v, w) };
        let mid = unit(axpy(&self.state_dot(&x0, u, eps), 0.5 * dt));
        let (p, q, v, w) = unit(axpy(&self.state_dot(&mid, u, eps), dt));
        State { p, v, q: UnitQuaternion::new_unchecked(q), w }
    }

    fn advance(&self, x: &State, u: &Input) -> State {
        match self.rule {
            Rule::Phi => self.model.step(x, u),
            Rule::Rk2 { eps } => self.rk2(x, u, eps),
        }
    }
}

impl Plant<12, 4> for Quad {
    type State = State;
    type Reference = Reference;
    const STATE_LEN: usize = 13;
    fn state_from_flat(&self, f: &[f64]) -> Option<State> {
        self.model.state_from_flat(f)
    }
    fn non_finite_state(&self) -> State {
        self.model.non_finite_state()
    }
    fn is_finite(&self, x: &State) -> bool {
        x.is_finite()
    }
    fn step(&self, x: &State, u: &Input) -> State {
        self.advance(x, u)
    }
    fn jacobians(&self, x: &State, u: &Input) -> (Matrix<12, 12>, Matrix<12, 4>) {
        if !self.fd {
            return self.model.jacobians(x, u);
        }
        let (base, h) = (self.advance(x, u), JAC_H);
        let diff = |plus: State, minus: State| (boxminus(&plus, &base) - boxminus(&minus, &base)) / (2.0 * h);
        let (mut a, mut b) = (Matrix::<12, 12>::zeros(), Matrix::<12, 4>::zeros());
        for j in 0..12 {
            let d = Vector::<12>::from_fn(|r, _| if r == j { h } else { 0.0 });
            a.set_column(j, &diff(self.advance(&boxplus(x, &d), u), self.advance(&boxplus(x, &-d), u)));
        }
        for j in 0..4 {
            let d = Input::from_fn(|r, _| if r == j { h } else { 0.0 });
            b.set_column(j, &diff(self.advance(x, &(u + d)), self.advance(x, &(u - d))));
        }
        (a, b)
    }
    fn boxplus(&self, x: &State, d: &Vector<12>) -> State {
        boxplus(x, d)
    }
    fn boxminus(&self, y: &State, x: &State) -> Vector<12> {
        boxminus(y, x)
    }
    fn nominal_input(&self) -> Input {
        self.model.params.hover_input()
    }
    fn input_bounds(&self) -> (Input, Input) {
        (self.model.params.input_min(), self.model.params.input_max())
    }
    fn error(&self, x: &State, r: &Reference) -> Vector<12> {
        Plant::error(&self.model, x, r)
    }
    fn error_jacobian(&self, x: &State, r: &Reference) -> Matrix<12, 12> {
        Plant::error_jacobian(&self.model, x, r)
    }
    fn gradient_to_flat(&self, x: &State, g: &Vector<12>, out: &mut [f64]) {
        self.model.gradient_to_flat(x, g, out)
    }
}

const PROBLEMS: usize = 80;
const HORIZON: usize = 10;
/// Step of the plant's central-difference Jacobians (near the optimal ε^(1/3); 1e-6 gives
/// the same RK2 figures to two digits and a 5 times larger control).
const JAC_H: f64 = 5e-6;
/// Step of the central differences of u0 over x0 ⊞ δ.
const FD_X0: f64 = 1e-4;

/// One setup's solver options, flat weights and soft box.
struct Setup {
    opts: SqpOptions,
    q: Vec<f64>,
    p: Vec<f64>,
    soft: InputBox<12, 4>,
}

/// u0 and ∂u0/∂δx0 (central differences) of one problem.
fn u0_and_jacobian(m: &Tracking<Quad>, s: &Setup, x0: &State, r: &Reference) -> (Input, Matrix<4, 12>) {
    let u0 = |x: State| solve(m, &s.opts, &Instance { x0: x, reference: *r, q: &s.q, p: &s.p, soft: &s.soft, warm_start: None }).u0;
    let mut jac = Matrix::<4, 12>::zeros();
    for j in 0..12 {
        let d = Vector::<12>::from_fn(|k, _| if k == j { FD_X0 } else { 0.0 });
        jac.set_column(j, &((u0(boxplus(x0, &d)) - u0(boxplus(x0, &-d))) / (2.0 * FD_X0)));
    }
    (u0(*x0), jac)
}

/// "median / worst" of per-problem values.
fn stat(mut v: Vec<f64>) -> String {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    format!("{:.2e} / {:.2e}", 0.5 * (v[(n - 1) / 2] + v[n / 2]), v[n - 1])
}

type Results = Vec<(Input, Matrix<4, 12>)>;

/// max |ΔJ| and ‖ΔJ‖_F/‖J_b‖_F over problems.
fn jacobian_stats(a: &[Matrix<4, 12>], b: &[Matrix<4, 12>]) -> String {
    let dj = a.iter().zip(b).map(|(x, y)| (x - y).amax()).collect();
    format!("max|ΔJ| {}  relF {}", stat(dj), stat(a.iter().zip(b).map(|(x, y)| (x - y).norm() / y.norm()).collect()))
}

fn compare(name: &str, a: &Results, b: &Results) {
    let du: Vec<f64> = a.iter().zip(b).map(|(x, y)| (x.0 - y.0).amax()).collect();
    let du_rel: Vec<f64> = a.iter().zip(b).map(|(x, y)| (x.0 - y.0).norm() / y.0.norm()).collect();
    let per_input = Input::from_fn(|k, _| a.iter().zip(b).map(|(x, y)| (x.0[k] - y.0[k]).abs()).fold(0.0, f64::max));
    let jacs = |r: &Results| r.iter().map(|x| x.1).collect::<Vec<_>>();
    println!("  {name:<26} max|Δu0| {}  rel {}  {}", stat(du), stat(du_rel), jacobian_stats(&jacs(a), &jacs(b)));
    println!("  {:<26} worst |Δu0| per input: f {:.2e} N, τ {}", "", per_input[0], v3(&per_input.fixed_rows::<3>(1).into_owned()));
}

fn main() -> anyhow::Result<()> {
    let started = Instant::now();
    let model = Quadrotor::new(QuadrotorParams::default())?;
    let plant = |rule, fd| Tracking(Quad { model: model.clone(), rule, fd });
    let plants = [
        ("Φ, analytic Jacobians", plant(Rule::Phi, false)),
        ("Φ, FD Jacobians", plant(Rule::Phi, true)),
        ("RK2, ε = 1e-6 (authors')", plant(Rule::Rk2 { eps: 1e-6 }, true)),
        ("RK2, ε = 0", plant(Rule::Rk2 { eps: 0.0 }, true)),
    ];

    // Problems near hover around a target.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2027);
    let mut s = |a: f64| -> f64 { rng.random_range(-a..a) };
    let problems: Vec<(State, Reference)> = (0..PROBLEMS)
        .map(|_| {
            let (p_d, yaw_d) = (Vector3::new(s(1.0), s(1.0), 1.0 + s(0.5)), s(std::f64::consts::PI));
            let (tilt, azimuth) = (s(20f64.to_radians()).abs(), s(std::f64::consts::PI));
            let x0 = State {
                p: p_d + Vector3::new(s(0.6), s(0.6), s(0.6)),
                v: Vector3::new(s(0.6), s(0.6), s(0.6)),
                q: yaw_quat(yaw_d + s(0.5)) * quat_exp(&(Vector3::new(azimuth.cos(), azimuth.sin(), 0.0) * tilt)),
                w: Vector3::new(s(0.6), s(0.6), s(0.6)),
            };
            (x0, Reference { p: p_d, q_d: yaw_quat(yaw_d) })
        })
        .collect();
    println!("{PROBLEMS} problems: |Δp| ≤ 1.04 m, |v| ≤ 1.04 m/s, tilt ≤ 20°, yaw error ≤ 0.5 rad, |ω| ≤ 1.04 rad/s; T = {HORIZON}");

    // Sanity: one step at hover thrust.
    let u_h = model.params.hover_input();
    for (name, rk2) in &plants[2..] {
        let d: Vec<Vector<12>> = problems.iter().map(|(x, _)| boxminus(&rk2.0.step(x, &u_h), &model.step(x, &u_h))).collect();
        let b = [0, 3, 6, 9].map(|o| d.iter().map(|v| v.rows(o, 3).amax()).fold(0.0, f64::max));
        let all = stat(d.iter().map(|v| v.amax()).collect());
        println!("one step, u = u_h, ‖{name} ⊟ Φ‖∞ median / worst {all}  (worst per block p {:.1e} m, v {:.1e} m/s, θ {:.1e} rad, ω {:.1e} rad/s)", b[0], b[1], b[2], b[3]);
    }

    // The blocks that are zero in Φ: the torque turns the vehicle within the step, the
    // rate tilts the thrust within the step.
    let (x, _) = &problems[0];
    let ((a_rk2, b_rk2), (a_phi, b_phi)) = (plants[2].1.0.jacobians(x, &u_h), model.jacobians(x, &u_h));
    let (th_tau, half_dt2_j) = (b_rk2.fixed_view::<3, 3>(6, 1).diagonal(), Vector3::from(model.params.inertia_kg_m2).map(|j| 0.5 * model.params.dt_s.powi(2) / j));
    let (phi_th_tau, rk2_v_w, phi_v_w) = (b_phi.fixed_view::<3, 3>(6, 1).amax(), a_rk2.fixed_view::<3, 3>(3, 9).amax(), a_phi.fixed_view::<3, 3>(3, 9).amax());
    println!("RK2's ∂δθ⁺/∂τ diagonal {} (Δt²/2J = {}), Φ's max |entry| {phi_th_tau:.0e}; max |∂δv⁺/∂δω| RK2 {rk2_v_w:.2e}, Φ {phi_v_w:.0e}", v3(&th_tau), v3(&half_dt2_j));

    let cfg = MpcConfig::default();
    for (iterations, box_weight) in [(1, 0.0), (1, cfg.soft_weight), (3, 0.0), (3, cfg.soft_weight)] {
        let q: Vec<f64> = (0..=HORIZON).flat_map(|i| if i < HORIZON { cfg.q_stage } else { cfg.q_terminal }).collect();
        let setup = Setup {
            opts: SqpOptions { iterations, ..SqpOptions::default() },
            p: vec![0.0; q.len()],
            q,
            soft: InputBox::of(&plants[0].1.0, box_weight, cfg.input_sharpness),
        };
        println!("\nK = {iterations} SQP iteration(s), input box {}", if box_weight > 0.0 { "soft (γ = 1000, β = 1)" } else { "off" });
        let results: Vec<Results> = plants.iter().map(|(_, m)| problems.iter().map(|(x, r)| u0_and_jacobian(m, &setup, x, r)).collect()).collect();
        let torque = results[0].iter().map(|(u, _)| u.rows(1, 3).amax()).fold(0.0, f64::max);
        let thrust = results[0].iter().map(|(u, _)| (u[0] - u_h[0]).abs()).fold(0.0, f64::max);
        println!("  Φ's u0: worst |f − m g| {thrust:.2} N, worst |τ| {torque:.2} N m");
        compare("RK2 (ε = 1e-6) vs Φ", &results[2], &results[0]);
        compare("RK2 (ε = 0) vs Φ", &results[3], &results[0]);
        compare("control: Φ FD vs analytic", &results[1], &results[0]);

        // The FD J of Φ against the IFT J of the op's backward (flat gradient → chart).
        let references = problems.iter().map(|(_, r)| *r).collect();
        let batch = Batch { model: plants[0].1.clone(), opts: setup.opts.clone(), horizon: HORIZON, references, soft: vec![setup.soft.clone(); PROBLEMS], warm_starts: None };
        let (qb, pb) = (setup.q.repeat(PROBLEMS), setup.p.repeat(PROBLEMS));
        let x0: Vec<f64> = problems.iter().flat_map(|(x, _)| x.to_array()).collect();
        let sols = solve_batch(&batch, &qb, &pb, &x0);
        let mut ift = vec![Matrix::<4, 12>::zeros(); PROBLEMS];
        for k in 0..4 {
            let w: Vec<f64> = (0..PROBLEMS * 4).map(|i| if i % 4 == k { 1.0 } else { 0.0 }).collect();
            let g = backward_batch(&batch, &sols, &qb, &pb, &w, true).x0;
            for (b, (x, _)) in problems.iter().enumerate() {
                let f = &g[b * 13..(b + 1) * 13];
                let g_theta = (x.q.inverse().into_inner() * Quaternion::new(f[6], f[7], f[8], f[9])).vector() * 0.5;
                let row: Vec<f64> = f[..6].iter().chain(g_theta.iter()).chain(&f[10..]).copied().collect();
                ift[b].set_row(k, &Matrix::<1, 12>::from_row_slice(&row));
            }
        }
        let fd: Vec<Matrix<4, 12>> = results[0].iter().map(|x| x.1).collect();
        println!("  {:<26} {}", "check: Φ IFT vs FD J", jacobian_stats(&ift, &fd));
    }
    println!("\n{:.1} s", started.elapsed().as_secs_f64());
    Ok(())
}
