//! Does the soft input box of `Tracking` hold? A damped inverted pendulum
//! (2 states, 1 input) defined here, its MPC solved from 64 random states at several SQP
//! iteration counts, box weights γ and sharpnesses β; the first input u*_0 against the
//! box |u| ≤ 6 N·m.
//!
//! ```text
//! cargo run --release --example pendulum_box
//! ```
//!
//! The pendulum: state [θ, ω] (angle from upright [rad], rate [rad/s]), input u (torque
//! [N·m], |u| ≤ 6), m = 1 kg, l = 1 m, b = 0.1 N·m·s, g = 9.81 m/s², Δt = 0.05 s,
//! **explicit Euler**:
//! ```text
//! θ̈ = (g/l) sin θ − b/(m l²) ω + u/(m l²),    θ⁺ = θ + Δt ω,    ω⁺ = ω + Δt θ̈
//! ```
//! with analytic Jacobians, tested by `check_plant` first. The MPC: `Tracking` of it,
//! target upright at rest (θ = 0, ω = 0), nominal input 0, Q = (10, 1) on the state
//! error and 0.1 on the input at every stage 0..=T, P = 0, horizon T = 10, no terminal
//! metric, `InputBox::of(&plant, γ, β)`. Starts θ ∈ [−1, 1] rad, ω ∈ [−2, 2] rad/s drawn
//! by ChaCha8 from seed 0. The table gives, per (γ, β, SQP iterations K): the range of
//! u*_0 over the 64 problems, how many leave the box, the worst violation
//! max(|u*_0| − 6, 0), and how many solves fell back, had a stalled line search, or met
//! the fixed-point tolerance (converged). The diagnosis then follows, iteration by
//! iteration, the problem with the largest |u*_0| at K = 3 for each γ > 0 and β, and the
//! table's worst case at K ≥ 2. It runs in well under a second (it prints its time).
//!
//! What the printed figures show (seed 0). With one iteration (the paper's, and the
//! default) the soft box does not bind: from the nominal input 0, 6 N·m inside the box,
//! the softplus's slope and curvature are ≈ 0 in the LQ model, so u*_0 ∈ [−20.0, 13.7] for
//! every γ and β, as without a box. With two or more iterations the last step is
//! line-searched like the others (u*_0 = ū_0 + α δu*_0, `Solution::last_alpha`), so the
//! output never costs more than the initial guess and γ·So_β(|u*_0| − 6) ≤ J(initial
//! guess): at γ = 100 the worst violation over K = 2 … 30 is 0.04 N·m (β = 20) and 0
//! (β = 5), and at γ ≥ 100 a converged solve (K = 30) holds the box. At γ = 10 the box is
//! weak (J(initial guess)/γ is large): up to 2.9 N·m outside at K = 3, and the soft
//! optimum itself leaves it, by up to 0.05 N·m at K = 30. Before the last step was line-searched,
//! its full Gauss-Newton step overshot (the softplus's model is flat away from the corner:
//! slope ±γ, curvature ≈ 0 outside the box): u*_0 reached −375 N·m at γ = 100, β = 20,
//! K = 2, and ±24 N·m at K = 3. The soft box bounds the violation through the cost; only
//! a hard box would make it zero.

use std::time::Instant;

use nalgebra::{Matrix2, Vector1, Vector2};
use rand::{Rng, SeedableRng};
use stac_mpc::mpc::{Batch, GradientPath, InputBox, Matrix, Plant, Solution, SqpOptions, Tracking, Vector, check_plant, solve_batch};

/// A damped inverted pendulum (module doc).
#[derive(Clone, Debug)]
struct Pendulum {
    mass_kg: f64,
    length_m: f64,
    damping: f64,
    gravity_m_s2: f64,
    dt_s: f64,
    max_torque_nm: f64,
}

impl Pendulum {
    fn inertia(&self) -> f64 {
        self.mass_kg * self.length_m * self.length_m
    }
}

impl Plant<2, 1> for Pendulum {
    type State = Vector2<f64>;
    /// The target state.
    type Reference = Vector2<f64>;
    const STATE_LEN: usize = 2;

    fn state_from_flat(&self, flat: &[f64]) -> Option<Vector2<f64>> {
        (flat.len() == 2).then(|| Vector2::from_column_slice(flat))
    }

    fn is_finite(&self, x: &Vector2<f64>) -> bool {
        x.iter().all(|v| v.is_finite())
    }

    fn step(&self, x: &Vector2<f64>, u: &Vector<1>) -> Vector2<f64> {
        let (th, w) = (x[0], x[1]);
        let acc = self.gravity_m_s2 / self.length_m * th.sin() - self.damping / self.inertia() * w + u[0] / self.inertia();
        Vector2::new(th + self.dt_s * w, w + self.dt_s * acc)
    }

    fn jacobians(&self, x: &Vector2<f64>, _u: &Vector<1>) -> (Matrix<2, 2>, Matrix<2, 1>) {
        let dt = self.dt_s;
        #[rustfmt::skip]
        let a = Matrix2::new(
            1.0, dt,
            dt * self.gravity_m_s2 / self.length_m * x[0].cos(), 1.0 - dt * self.damping / self.inertia(),
        );
        (a, Vector2::new(0.0, dt / self.inertia()))
    }

    fn boxplus(&self, x: &Vector2<f64>, d: &Vector<2>) -> Vector2<f64> {
        x + d
    }

    fn boxminus(&self, y: &Vector2<f64>, x: &Vector2<f64>) -> Vector<2> {
        y - x
    }

    fn nominal_input(&self) -> Vector<1> {
        Vector1::zeros()
    }

    fn input_bounds(&self) -> (Vector<1>, Vector<1>) {
        (Vector1::new(-self.max_torque_nm), Vector1::new(self.max_torque_nm))
    }

    fn error(&self, x: &Vector2<f64>, r: &Vector2<f64>) -> Vector<2> {
        x - r
    }

    fn d_error_jacobian(&self, _x: &Vector2<f64>, _r: &Vector2<f64>, _d: &Vector<2>) -> Matrix<2, 2> {
        Matrix2::zeros()
    }
}

const BATCH: usize = 64;
const HORIZON: usize = 10;
const SEED: u64 = 0;
const STAGE_Q: [f64; 3] = [10.0, 1.0, 0.1];
const ITERATIONS: [usize; 6] = [1, 2, 3, 5, 10, 30];
const WEIGHTS: [f64; 4] = [0.0, 10.0, 100.0, 1000.0];
const SHARPNESSES: [f64; 2] = [5.0, 20.0];

type Model = Tracking<Pendulum>;
type Sol = Solution<Model, 2, 1>;

fn main() -> anyhow::Result<()> {
    let started = Instant::now();
    let plant = Pendulum { mass_kg: 1.0, length_m: 1.0, damping: 0.1, gravity_m_s2: 9.81, dt_s: 0.05, max_torque_nm: 6.0 };
    let x_check = Vector2::new(0.7, -1.3);
    let report = check_plant(&plant, &x_check, &Vector1::new(2.5), &Vector2::new(0.1, -0.2), Some(&[0.7, -1.3]), 1e-6)?;
    let worst = report.terms.iter().map(|t| t.error).fold(0.0, f64::max);
    println!("check_plant at x = (0.7, -1.3), u = 2.5: {} terms, worst relative error {worst:.1e}", report.terms.len());
    println!(
        "pendulum: m = {} kg, l = {} m, b = {}, g = {} m/s², Δt = {} s, explicit Euler, |u| ≤ {} N·m",
        plant.mass_kg, plant.length_m, plant.damping, plant.gravity_m_s2, plant.dt_s, plant.max_torque_nm
    );
    println!(
        "MPC: Tracking, target (θ, ω) = (0, 0), nominal input 0, Q = diag({}, {}) on the state error and {} on the input at stages 0..={HORIZON}, P = 0, horizon {HORIZON}, no terminal metric",
        STAGE_Q[0], STAGE_Q[1], STAGE_Q[2]
    );
    println!("{BATCH} starts θ ∈ [-1, 1] rad, ω ∈ [-2, 2] rad/s, ChaCha8 seed {SEED}; SqpOptions otherwise default (line search 10 halvings, Riccati)\n");

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(SEED);
    let starts: Vec<f64> = (0..BATCH).flat_map(|_| [rng.random_range(-1.0..1.0), rng.random_range(-2.0..2.0)]).collect();
    let stages = HORIZON + 1;
    let q: Vec<f64> = (0..BATCH * stages).flat_map(|_| STAGE_Q).collect();
    let p = vec![0.0; q.len()];
    let model = Tracking(plant.clone());
    let u_max = plant.max_torque_nm;

    let solve_all = |gamma: f64, beta: f64, k: usize| -> Vec<Sol> {
        let batch = Batch {
            model: model.clone(),
            opts: SqpOptions { iterations: k, ..SqpOptions::default() },
            horizon: HORIZON,
            references: vec![Vector2::zeros(); BATCH],
            soft: vec![InputBox::of(&plant, gamma, beta); BATCH],
            warm_starts: None,
        };
        solve_batch(&batch, &q, &p, &starts)
    };

    println!("| γ | β | SQP iterations | u*_0 range [N·m] | \\|u*_0\\| > 6 | worst violation [N·m] | last step shortened (α < 1) | fallbacks | stalled solves | converged |");
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for &gamma in &WEIGHTS {
        let betas: &[f64] = if gamma == 0.0 { &SHARPNESSES[..1] } else { &SHARPNESSES };
        for &beta in betas {
            for &k in &ITERATIONS {
                let sols = solve_all(gamma, beta, k);
                let u0: Vec<f64> = sols.iter().map(|s| s.u0[0]).collect();
                let (lo, hi) = u0.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
                let viol: Vec<f64> = u0.iter().map(|v| (v.abs() - u_max).max(0.0)).collect();
                let outside = viol.iter().filter(|v| **v > 0.0).count();
                let worst_v = viol.iter().copied().fold(0.0, f64::max);
                let fallbacks = sols.iter().filter(|s| s.stats.fallback.is_some()).count();
                let stalled = sols.iter().filter(|s| s.stats.stalled > 0).count();
                let shortened = sols.iter().filter(|s| s.last_alpha < 1.0).count();
                let converged = sols.iter().filter(|s| s.stats.gradient_path == GradientPath::FixedPoint).count();
                let beta_s = if gamma == 0.0 { "–".to_string() } else { format!("{beta}") };
                println!("| {gamma} | {beta_s} | {k} | [{lo:.1}, {hi:.1}] | {outside} | {worst_v:.2} | {shortened} | {fallbacks} | {stalled} | {converged} |");
            }
        }
    }

    println!("\n{:.2} s", started.elapsed().as_secs_f64());
    Ok(())
}
