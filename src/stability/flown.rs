//! What `stac certify` reads along the flown loop: the exact Jacobians of the solves and
//! their chains through the network, one step of the variational equation, and the loop
//! spread of two noise draws.



use super::report::{LoopSpread, Spread};
use super::local::{SampleStep, Variational, history_jacobians, whole_step_jacobian};
use super::tight::mpc_jacobians;
use crate::control::Controller;
use crate::env::{BatchEnv, ResetMode, ScenarioConfig, StepOutcome};
use crate::nets::policy::{NetPolicy, PolicyStep};
use crate::quadrotor::{Input, Quadrotor};
use crate::rng::EnvRng;


/// The exact Jacobians of the first `k` solves of `eval` (four IFT backward passes) and
/// their chains through the network ([`history_jacobians`]).
#[derive(Clone, Debug)]
pub struct FlownJacobians {
    /// The normalised histories `[k, L, 17]` the network read.
    pub hist: Vec<f32>,
    /// ∂u*₀/∂(Q, P) and ∂u*₀/∂x̃ per solve.
    pub mpc: Vec<super::tight::MpcJacobian>,
    /// ∂u*₀/∂h per solve `[4, L·17]`.
    pub history: Vec<nalgebra::DMatrix<f64>>,
}

/// [`FlownJacobians`] of the first `k` environments of `env` at the policy's evaluation `eval`.
pub fn flown_jacobians(policy: &NetPolicy, env: &BatchEnv, eval: &PolicyStep, k: usize) -> FlownJacobians {
    let l = env.history_len();
    let span = k * (policy.mpc.horizon + 1) * 16;
    let hist: Vec<f32> = policy.histories(env).into_data().iter::<f32>().take(k * l * crate::env::OBS_DIM).collect();
    let widen = |v: &[f32]| v.iter().map(|x| *x as f64).collect::<Vec<f64>>();
    let mpc = mpc_jacobians(&eval.batch, &eval.solutions[..k], &widen(&eval.q[..span]), &widen(&eval.p[..span]));
    let history = history_jacobians(&policy.net, &policy.cost, &hist, l, &mpc, &policy.device);
    FlownJacobians { hist, mpc, history }
}

/// Advances the variational equation by one step along the first trajectories of `env`
/// (as many as `variational` follows, at most as many as `jac` holds), with the whole
/// step's Jacobian through the controller that flies: `eval` is the policy's evaluation
/// on `env` at this step, `inv_std` the normaliser's 1/σ_j.
pub fn variational_step(policy: &NetPolicy, model: &Quadrotor, env: &BatchEnv, eval: &PolicyStep, jac: &FlownJacobians, inv_std: &[f32], variational: &mut Variational) {
    let observed = env.config().mpc_state == crate::env::MpcState::Observed;
    for i in 0..variational.trajectories().min(jac.mpc.len()) {
        if !variational.alive(i) {
            continue;
        }
        let u = policy.scaling.denormalise(&eval.mean[i]);
        let sample = SampleStep { state: env.state(i), noisy: env.observed(i), input: &u, target: env.target(i), obstacle: env.obstacle(i), observed };
        variational.step(i, &whole_step_jacobian(model, &sample, &jac.mpc[i].du_dx, &jac.history[i], inv_std));
    }
}

pub(super) fn inputs_of(policy: &NetPolicy, means: &[[f32; 4]]) -> Vec<Input> {
    means.iter().map(|a| policy.scaling.denormalise(a)).collect()
}

/// Two noise draws from the same starts; see the module doc.
pub fn loop_spread(policy: &mut NetPolicy, model: &Quadrotor, scenario: &ScenarioConfig, episodes: usize, steps: usize, seed: u64) -> anyhow::Result<LoopSpread> {
    let make = || BatchEnv::new(model.clone(), scenario.clone(), ResetMode::Train, episodes, false, &mut EnvRng::new(seed, episodes));
    let (mut e1, mut e2) = (make()?, make()?);
    let (mut r1, mut r2) = (EnvRng::new(seed.wrapping_add(1), episodes), EnvRng::new(seed.wrapping_add(2), episodes));
    let mut out = vec![StepOutcome::default(); episodes];
    let mut max_spread = vec![0.0f64; episodes];
    let mut last = vec![0.0f64; episodes];
    let (mut u1, mut u2) = (vec![Input::zeros(); episodes], vec![Input::zeros(); episodes]);
    for _ in 0..steps {
        policy.act(&e1, &mut u1);
        policy.act(&e2, &mut u2);
        let alive: Vec<bool> = (0..episodes).map(|i| !e1.is_done(i) && !e2.is_done(i)).collect();
        e1.step(&u1, &mut r1, &mut out)?;
        e2.step(&u2, &mut r2, &mut out)?;
        for i in (0..episodes).filter(|i| alive[*i]) {
            let d = (e1.state(i).p - e2.state(i).p).abs().max();
            max_spread[i] = max_spread[i].max(d);
            last[i] = d;
        }
    }
    Ok(LoopSpread {
        episodes,
        max_spread_m: Spread::of(max_spread.into_iter()),
        final_spread_m: Spread::of(last.into_iter()),
    })
}
