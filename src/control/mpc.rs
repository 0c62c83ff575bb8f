//! The fixed-weight MPC controller (`fixed-mpc`): the differentiable MPC of
//! [`crate::mpc`] with the parameterisation at raw outputs 0, no network. It sees the
//! observed state x̃, the target and the obstacle, like every controller.

use rayon::prelude::*;

use super::Controller;
use crate::env::BatchEnv;
use crate::env::Sphere;
use crate::mpc::{InitialGuess, MpcConfig, MpcInstance, Reference, SolveStats, SphereConstraint, SqpOptions, flat_weights, solve};
use crate::quadrotor::Input;

/// A scenario's obstacle as the MPC's keep-out constraint (the same centre and radius; the
/// MPC adds its margin).
impl From<&Sphere> for SphereConstraint {
    fn from(s: &Sphere) -> Self {
        Self { centre: s.centre, radius_m: s.radius_m }
    }
}

/// Batches below this size are solved on the calling thread.
const PAR_MIN_BATCH: usize = 16;

/// Running totals of the solver statistics.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MpcTotals {
    /// Solves run.
    pub solves: usize,
    /// Solves that fell back to the hover input.
    pub fallbacks: usize,
    /// Regularised Riccati stages.
    pub regularised_stages: usize,
    /// Largest KKT residual seen.
    pub max_kkt_residual: f64,
}

impl MpcTotals {
    fn add(&mut self, s: &SolveStats) {
        self.solves += 1;
        self.fallbacks += s.fallback.is_some() as usize;
        self.regularised_stages += s.regularised_stages;
        if s.kkt_residual.is_finite() {
            self.max_kkt_residual = self.max_kkt_residual.max(s.kkt_residual);
        }
    }
}

/// MPC with fixed weights.
#[derive(Clone, Debug)]
pub struct FixedMpcController {
    cfg: MpcConfig,
    opts: SqpOptions,
    /// diag(Q_i) and P_i, flat (16 per stage).
    q: Vec<f64>,
    p: Vec<f64>,
    /// Solver statistics so far.
    pub totals: MpcTotals,
    /// Previous predicted inputs per environment (for the shifted initial guess).
    previous: Vec<Option<Vec<Input>>>,
}

impl FixedMpcController {
    /// The controller of `cfg` (raw network outputs = 0) for the vehicle `params`.
    pub fn new(cfg: MpcConfig, params: &crate::quadrotor::QuadrotorParams) -> Self {
        let (q, p) = cfg.fixed_weights(&params.hover_input());
        let (q, p) = (flat_weights(&q), flat_weights(&p));
        Self { opts: cfg.sqp_options(), cfg, q, p, totals: MpcTotals::default(), previous: Vec::new() }
    }
}

impl Controller for FixedMpcController {
    fn name(&self) -> &str {
        "fixed-mpc"
    }

    fn act(&mut self, env: &BatchEnv, out: &mut [Input]) {
        let params = &env.model().params;
        let model = env.model();
        let shifted = self.cfg.initial_guess == InitialGuess::Shifted;
        if self.previous.len() != out.len() {
            self.previous = vec![None; out.len()];
        }
        // A new episode (step 0) starts from the hover guess.
        for i in 0..out.len() {
            if env.episode_step(i) == 0 {
                self.previous[i] = None;
            }
        }
        let previous = &self.previous;
        let solve_one = |i: usize| {
            let target = env.target(i);
            let soft = self.cfg.soft_constraints(params, env.obstacle(i).into_iter().map(SphereConstraint::from).collect());
            let inst = MpcInstance {
                x0: *env.controller_state(i),
                reference: Reference { p: target.p, q_d: target.q_d },
                q: &self.q,
                p: &self.p,
                soft: &soft,
                warm_start: if shifted { previous[i].as_deref() } else { None },
            };
            let s = solve(model, &self.opts, &inst);
            (s.u0, s.stats, s.inputs)
        };
        let results: Vec<(Input, SolveStats, Vec<Input>)> = if out.len() < PAR_MIN_BATCH {
            (0..out.len()).map(solve_one).collect()
        } else {
            (0..out.len()).into_par_iter().map(solve_one).collect()
        };
        for (i, (o, (u, s, plan))) in out.iter_mut().zip(results).enumerate() {
            *o = u;
            self.totals.add(&s);
            self.previous[i] = shifted.then_some(plan);
        }
    }

    fn summary(&self) -> Option<String> {
        let t = &self.totals;
        // The residual is ‖∂J/∂u‖∞ where the last SQP iteration linearised, before its step:
        // with one iteration, at the initial guess, so it measures how far the guess was
        // from optimal, not a failure; only a non-finite or astronomically large one is.
        Some(format!(
            "MPC: {} solves, {} fell back to hover, {} Riccati stages regularised; largest ‖∂J/∂u‖∞ at a linearisation point {:.1e} (before the step: large by design with one SQP iteration)",
            t.solves, t.fallbacks, t.regularised_stages, t.max_kkt_residual
        ))
    }
}
