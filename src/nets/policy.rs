//! The network policy on a batch of environments: histories → network → MPC → input.
//! Used by `stac certify` (and evaluation): it only reads what a controller may see
//! (the observation history, x̃, the target and the obstacle).

use std::sync::Arc;

use burn::tensor::{Device, Tensor, TensorData};

use super::{ActionScaling, ActorCritic, CostParameterisation};
use crate::control::Controller;
use crate::env::{BatchEnv, OBS_DIM, Sphere, Target};
use crate::mpc::MpcBatch;
use crate::mpc::MpcConfig;
use crate::mpc::Reference;
use crate::mpc::MpcSolution;
use crate::normalize::ObsNormalizer;
use crate::quadrotor::{Input, Quadrotor};

/// One evaluation of the policy on every environment.
#[derive(Clone, Debug)]
pub struct PolicyStep {
    /// Mean action in [-1, 1]^4 per environment.
    pub mean: Vec<[f32; 4]>,
    /// diag Q `[B, T+1, 16]` (f32, as the op saw it).
    pub q: Vec<f32>,
    /// P `[B, T+1, 16]`.
    pub p: Vec<f32>,
    /// The MPC solutions.
    pub solutions: Arc<Vec<MpcSolution>>,
    /// The batch data (references, constraints).
    pub batch: Arc<MpcBatch>,
}

/// The network as a controller (deterministic mean action).
#[derive(Debug)]
pub struct NetPolicy {
    /// The network (on a non-autodiff device for rollouts).
    pub net: ActorCritic,
    /// Its device.
    pub device: Device,
    /// The MPC configuration.
    pub mpc: MpcConfig,
    /// Q, P from raw outputs.
    pub cost: CostParameterisation,
    /// u*_0 ↔ [-1, 1]^4.
    pub scaling: ActionScaling,
    /// Observation normalisation (the training run's statistics); None: raw observations.
    pub obs: Option<ObsNormalizer>,
    name: String,
    /// MPC solves that fell back to hover so far.
    pub fallbacks: usize,
    /// MPC solves so far.
    pub solves: usize,
}

/// The goal of one environment: its target and obstacle (what the MPC batch needs).
pub type Goal = (Target, Option<Sphere>);

/// The goals of every environment of `env`.
pub fn goals(env: &BatchEnv) -> Vec<Goal> {
    (0..env.n_envs()).map(|i| (*env.target(i), env.obstacle(i).copied())).collect()
}

/// The host data of an MPC batch for `goals` (one problem each).
pub fn mpc_batch(model: &Quadrotor, mpc: &MpcConfig, goals: &[Goal]) -> MpcBatch {
    MpcBatch {
        model: model.clone(),
        opts: mpc.sqp_options(),
        horizon: mpc.horizon,
        references: goals.iter().map(|(t, _)| Reference { p: t.p, q_d: t.q_d }).collect(),
        soft: goals.iter().map(|(_, o)| mpc.soft_constraints(&model.params, o.iter().map(crate::mpc::SphereConstraint::from).collect())).collect(),
        warm_starts: None,
    }
}

/// The MPC's start state of every environment (the plant state or x̃, as the scenario's
/// `mpc_state` says), `[B, 13]` row-major in f32 (the op's input layout).
pub fn mpc_start_rows(env: &BatchEnv) -> Vec<f32> {
    (0..env.n_envs()).flat_map(|i| env.controller_state(i).to_array().map(|v| v as f32)).collect()
}

/// Per observation component j, the mask s_j ∈ {0, 1} of the components that depend on the
/// state times the normaliser's 1/√(σ_j² + ε) (the input gains of L_Γ). s_j = 1 for the
/// 13 state-error components and for the obstacle offset c − p when the scenario has
/// obstacles; s_j = 0 for the obstacle radius and, without obstacles, for the (constant
/// zero) obstacle fields — which a normaliser would otherwise blow up by 1/√ε. The
/// components' own slopes over the certificate's domain (the attitude error's and the
/// yaw error's, which grows as sec(tilt)) are [`crate::stability::domain::CertDomain`]'s:
/// `obs_state_gain_l2` for the ℓ2 column, `sound_entry_gains` for the ∞-norm one.
pub fn observation_gains(norm: Option<&ObsNormalizer>, has_obstacle: bool) -> Vec<f32> {
    (0..OBS_DIM)
        .map(|j| {
            let s = match j {
                0..=12 => 1.0,
                13..=15 if has_obstacle => 1.0,
                _ => 0.0,
            };
            let g = norm.map_or(1.0, |n| 1.0 / (n.stats.var[j] + n.config.epsilon).sqrt());
            (s * g) as f32
        })
        .collect()
}

impl NetPolicy {
    /// A policy named `name` for the vehicle `params`.
    pub fn new(net: ActorCritic, device: Device, mpc: MpcConfig, params: &crate::quadrotor::QuadrotorParams, name: &str) -> Self {
        let cost = CostParameterisation::new(&mpc, params);
        let scaling = ActionScaling::new(params);
        Self { net, device, mpc, cost, scaling, obs: None, name: name.to_string(), fallbacks: 0, solves: 0 }
    }

    /// The normalised observation histories `[B, L, 17]` of `env`.
    pub fn histories(&self, env: &BatchEnv) -> Tensor<3> {
        let (n, l) = (env.n_envs(), env.history_len());
        let mut buf = vec![0f32; n * l * OBS_DIM];
        env.write_history(&mut buf).expect("buffer sized for the history");
        if let Some(norm) = &self.obs {
            norm.normalize_in_place(&mut buf).expect("rows of OBS_DIM");
        }
        Tensor::from_data(TensorData::new(buf, [n, l, OBS_DIM]), &self.device)
    }

    /// Evaluates the network and the MPC on every environment.
    pub fn evaluate(&mut self, env: &BatchEnv) -> PolicyStep {
        let heads = self.net.heads(self.histories(env));
        let batch = Arc::new(mpc_batch(env.model(), &self.mpc, &goals(env)));
        let x0 = Tensor::<2>::from_data(TensorData::new(mpc_start_rows(env), [env.n_envs(), 13]), &self.device);
        let out = self
            .net
            .action_mean(&heads, &self.cost, &self.scaling, x0, batch.clone())
            .expect("shapes follow from the environment and the preset");
        let (mean, q, p, solutions) = (out.mean, out.q, out.p, out.solutions);
        let to_vec = |t: Tensor<3>| t.into_data().iter::<f32>().collect::<Vec<f32>>();
        let m: Vec<f32> = mean.into_data().iter::<f32>().collect();
        self.solves += solutions.len();
        self.fallbacks += solutions.iter().filter(|s| s.stats.fallback.is_some()).count();
        PolicyStep {
            mean: m.chunks(4).map(|c| [c[0], c[1], c[2], c[3]]).collect(),
            q: to_vec(q),
            p: to_vec(p),
            solutions,
            batch,
        }
    }
}

impl Controller for NetPolicy {
    fn name(&self) -> &str {
        &self.name
    }

    fn act(&mut self, env: &BatchEnv, out: &mut [Input]) {
        let step = self.evaluate(env);
        for (o, a) in out.iter_mut().zip(&step.mean) {
            *o = self.scaling.denormalise(a);
        }
    }

    fn summary(&self) -> Option<String> {
        Some(format!("MPC: {} solves, {} hover fallbacks", self.solves, self.fallbacks))
    }
}
