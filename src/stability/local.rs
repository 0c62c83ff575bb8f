//! The flown loop: a local certificate along sampled trajectories, through the controller
//! that actually flies (the network, the cost parameterisation, the SQP solve).
//!
//! One closed-loop step from the plant state x_k and the normalised observation history
//! h_k = (o_{k−L+1}, …, o_k) (o_j = N(observe(x̃_j)), N the normaliser):
//! ```text
//! u_k = u*₀(x̂_k, Y(h_k)),   x_{k+1} = Φ(x_k, u_k) ⊞ w_k,   x̂_k = x_k (mpc_state = true) or x̃_k
//! ```
//! Its Jacobian at a sample:
//! - ∂u/∂x̂ = J_x, exactly, from the op's IFT path ([`super::tight::mpc_jacobians`]);
//! - ∂u/∂h = J_h = J_QP ∂(Q, P)/∂h, the network's and the parameterisation's Jacobian by
//!   autodiff with the rows of J_QP as cotangents (four VJPs);
//! - ∂x⁺/∂x = A, ∂x⁺/∂u = B: the plant's chart Jacobians at (x_k, u_k)
//!   ([`crate::quadrotor::Quadrotor::jacobians`]);
//! - ∂o_j/∂x̃_j = N S(x̃_j), S the observation's chart Jacobian ([`observation_jacobian`]:
//!   identity blocks for p, v, ω, the obstacle offset; central differences in f64 of the
//!   attitude and yaw errors), taken at the current x̃ for every row of the window (exact for
//!   the translational rows, first order for the attitude rows of older observations).
//!
//! From it, in the sample's DRE metric (M_0 now, M_1 next, as the tight column):
//! ```text
//! ρ_loc = σ_max(L_1ᵀ (A + B J_x) L_0⁻ᵀ)                       local contraction of the state path
//! γ_loc = Σ_j σ_max(L_1ᵀ B J_h,j N S) / √λ_min(M_0)           the window's rows → d_{M_1}(x⁺)
//! s_loc = 1 − ρ_loc − γ_loc                                     the static small gain, locally
//! g_noise = σ_max(L_1ᵀ B (J_h,L N S + [x̂ = x̃] J_x))             one step, noise on x̃ (ℓ2) → d_{M_1}(x⁺)
//! ```
//! (mpc_state = true: the state path sees the true x, so the window's newest row carries
//! the state's own feedback through the network; γ_loc counts it.) These are the
//! linearisation's numbers at the samples, not bounds over a region: they say how far the
//! global constants are from what the trained controller does where it flies.
//!
//! ## Many steps: the variational equation ([`Variational`])
//! One step need not contract for the loop to converge. Along a flown trajectory (its noise
//! realisation held fixed) the sensitivity of ξ_N = (x_N, h_N) to the start is the product
//! of the whole-step Jacobians, Φ_N = F_{N−1} ⋯ F_0 [I_12; 0] (a perturbation of the plant
//! state at k = 0, the history unperturbed), and
//! ```text
//! g_N = σ_max(Φ_N[state rows]) = ‖∂x_N/∂x_0‖₂ (chart, ℓ2)
//! ```
//! is the gain from an infinitesimal difference of two starts to their difference after N
//! steps under the same noise: g_N < 1 says the linearised flown loop contracts over N
//! steps along that trajectory, and g_N^{1/N} is its mean rate per step. A trajectory that
//! terminates (crash, collision) or times out stops contributing at that step.

use nalgebra::{Cholesky, DMatrix, SMatrix, UnitQuaternion, Vector3};
use serde::Serialize;

use super::metric::{Mat12, MpcBounds};
use super::tight::{MpcJacobian, chain_jacobians, spectral_radius, top_singular_value};
use crate::env::{OBS_DIM, Sphere, Target};
use crate::nets::{ActorCritic, CostParameterisation};
use crate::quadrotor::{Input, MatA, MatB, Quadrotor, State, attitude_error, quat_exp, wrap_angle, yaw_of};

/// Central-difference step of the attitude rows of [`observation_jacobian`] (rad).
const ATTITUDE_FD_STEP: f64 = 1e-6;

/// ∂observe(x)/∂δx in the chart `[17, 12]` (raw units; see the module doc).
pub fn observation_jacobian(x: &State, target: &Target, obstacle: Option<&Sphere>) -> SMatrix<f64, OBS_DIM, 12> {
    let mut s = SMatrix::<f64, OBS_DIM, 12>::zeros();
    for k in 0..3 {
        s[(k, k)] = 1.0; // p − p_d
        s[(3 + k, 3 + k)] = 1.0; // v
        s[(9 + k, 9 + k)] = 1.0; // ω
        if obstacle.is_some() {
            s[(13 + k, k)] = -1.0; // c − p
        }
    }
    let att = |q: &UnitQuaternion<f64>| {
        let th = attitude_error(q, &target.q_d);
        [th.x, th.y, th.z, wrap_angle(yaw_of(q) - target.yaw_rad)]
    };
    for j in 0..3 {
        let e = Vector3::ith(j, ATTITUDE_FD_STEP);
        let (up, dn) = (att(&(x.q * quat_exp(&e))), att(&(x.q * quat_exp(&-e))));
        for r in 0..3 {
            s[(6 + r, 6 + j)] = (up[r] - dn[r]) / (2.0 * ATTITUDE_FD_STEP); // attitude error
        }
        s[(12, 6 + j)] = wrap_angle(up[3] - dn[3]) / (2.0 * ATTITUDE_FD_STEP); // yaw error
    }
    s
}

/// ∂u*₀/∂h for every sample `[4, L·17]`: the network's (and the parameterisation's)
/// Jacobian of the normalised histories `hist` `[B, L, 17]` contracted with J_QP by autodiff.
pub fn history_jacobians(net: &ActorCritic, cost: &CostParameterisation, hist: &[f32], l: usize, jac: &[MpcJacobian], device: &burn::tensor::Device) -> Vec<DMatrix<f64>> {
    // The weights stay constants (no autodiff); the history is the only leaf.
    chain_jacobians(hist, [jac.len(), l, OBS_DIM], jac, |h| cost.apply(net.heads(h).raw), device)
}

/// What a sample contributes to the local certificate.
#[derive(Clone, Debug, PartialEq)]
pub struct SampleStep<'a> {
    /// The plant state x_k.
    pub state: &'a State,
    /// The observed x̃_k (the newest observation is computed from it; the MPC's start
    /// when `observed`).
    pub noisy: &'a State,
    /// The applied input u_k.
    pub input: &'a Input,
    /// The target and obstacle of the episode.
    pub target: &'a Target,
    /// Obstacle.
    pub obstacle: Option<&'a Sphere>,
    /// True when the MPC sees x̃ (noise reaches it).
    pub observed: bool,
}

/// The local constants of one sample (module doc).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct LocalSample {
    /// ρ_loc.
    pub rho: f64,
    /// γ_loc.
    pub gamma: f64,
    /// s_loc = 1 − ρ_loc − γ_loc.
    pub s: f64,
    /// g_noise: one step, noise on x̃ (ℓ2 chart) → d_{M_1}(x⁺).
    pub noise_gain: f64,
    /// ‖M_1^½ B ∂u/∂h‖₂: the whole normalised history (ℓ2) → d_{M_1}(x⁺).
    pub history_gain: f64,
    /// The spectral radius of A + B J_x: the one-step gain in the best constant metric for
    /// this sample alone (the infimum over metrics of ‖·‖_M-induced norms).
    pub spectral_radius: f64,
    /// The spectral radius of the whole step ξ = (x, h) ↦ ξ⁺ (the state and the history,
    /// the network's feedback included): below 1, the frozen linearisation at the sample
    /// is stable.
    pub loop_spectral_radius: f64,
    /// The chart block (0 p, 1 v, 2 θ, 3 ω) that carries most of A + B J_x's dominant mode
    /// (power iteration).
    pub dominant_block: usize,
    /// Where the sample lies: the plant state's distance to the target \[m\], tilt \[rad\],
    /// speed [m/s] and body rate [rad/s] (the report locates the unstable samples by them).
    pub at: SampleAt,
}

/// Where a sample lies in the state space (see [`LocalSample::at`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct SampleAt {
    /// |p − p_d| \[m\].
    pub distance_m: f64,
    /// Tilt of the body z axis \[rad\].
    pub tilt_rad: f64,
    /// |v| [m/s].
    pub speed_m_s: f64,
    /// |ω| [rad/s].
    pub rate_rad_s: f64,
}

impl SampleAt {
    /// Where `x` lies relative to `target`.
    pub fn of(x: &State, target: &Target) -> Self {
        SampleAt { distance_m: (x.p - target.p).norm(), tilt_rad: super::domain::tilt(x), speed_m_s: x.v.norm(), rate_rad_s: x.w.norm() }
    }
}

/// Power iterations of [`dominant_block`].
const MODE_ITERATIONS: usize = 400;

/// The chart block (p, v, θ, ω) holding most of the dominant mode of `f` (power iteration
/// from a fixed start; for a complex pair, the plane it spans).
pub fn dominant_block(f: &MatA) -> usize {
    let mut v = crate::quadrotor::Tangent::from_fn(|i, _| 1.0 + 0.1 * i as f64);
    for _ in 0..MODE_ITERATIONS {
        let next = f * v;
        let norm = next.norm();
        if norm == 0.0 || !norm.is_finite() {
            break;
        }
        v = next / norm;
    }
    (0..4).max_by(|a, b| v.fixed_rows::<3>(3 * a).norm().total_cmp(&v.fixed_rows::<3>(3 * b).norm())).unwrap_or(0)
}

/// The Jacobian of the whole closed-loop step ξ = (δx, h) ↦ ξ⁺ `[12 + 17L]²`: x⁺ = F_x δx +
/// B J_h h, the history shifts by one row and its new row is N S δx⁺ (S at x̃, see the
/// module doc).
pub fn loop_jacobian(f_x: &MatA, b: &MatB, du_dh: &DMatrix<f64>, ns: &SMatrix<f64, OBS_DIM, 12>) -> DMatrix<f64> {
    let l = du_dh.ncols() / OBS_DIM;
    let n = 12 + l * OBS_DIM;
    let mut f = DMatrix::zeros(n, n);
    let bd = DMatrix::from_column_slice(12, 4, b.as_slice());
    let top_right = &bd * du_dh;
    f.view_mut((0, 0), (12, 12)).copy_from(f_x);
    f.view_mut((0, 12), (12, l * OBS_DIM)).copy_from(&top_right);
    for j in 0..l.saturating_sub(1) {
        f.view_mut((12 + j * OBS_DIM, 12 + (j + 1) * OBS_DIM), (OBS_DIM, OBS_DIM)).fill_with_identity();
    }
    let nsd = DMatrix::from_column_slice(OBS_DIM, 12, ns.as_slice());
    let top = f.rows(0, 12).into_owned();
    f.view_mut((12 + (l - 1) * OBS_DIM, 0), (OBS_DIM, n)).copy_from(&(nsd * top));
    f
}

/// The smallest g with fᵀ M_1 f ⪯ g² M_0: σ_max(L_1ᵀ f L_0⁻ᵀ) (None if a metric is not
/// positive definite). With f = A_cl it is the tight rate of [`super::tight`].
pub fn metric_gain(m: &MpcBounds, f: &Mat12) -> Option<f64> {
    let l0 = Cholesky::new(m.m0)?.l();
    let l1 = Cholesky::new(m.m1)?.l();
    let g = l1.transpose() * f * l0.try_inverse()?.transpose();
    Some(top_singular_value(&DMatrix::from_column_slice(12, 12, g.as_slice())))
}

/// The closed-loop step's Jacobian blocks at a sample: (A + B J_x, B J_h N S per row).
pub fn step_blocks(model: &Quadrotor, step: &SampleStep, du_dx: &SMatrix<f64, 4, 12>, du_dh: &DMatrix<f64>, obs_gain: &[f32]) -> (MatA, MatB, Vec<SMatrix<f64, 12, 12>>) {
    let (f_x, b, rows, _) = step_parts(model, step, du_dx, du_dh, obs_gain);
    (f_x, b, rows)
}

/// [`step_blocks`] and N S.
fn step_parts(model: &Quadrotor, step: &SampleStep, du_dx: &SMatrix<f64, 4, 12>, du_dh: &DMatrix<f64>, obs_gain: &[f32]) -> (MatA, MatB, Vec<SMatrix<f64, 12, 12>>, SMatrix<f64, OBS_DIM, 12>) {
    // The plant applies the input clamped to its box (`BatchEnv::step`): a saturated
    // component does not move with x, so its column of B is zero for the loop (the MPC
    // with the DARE terminal cost can saturate the thrust on its way to the target).
    let applied = model.params.clamp_input(step.input);
    let (a, b) = model.jacobians(step.state, &applied);
    let b = MatB::from_fn(|r, c| if applied[c] == step.input[c] { b[(r, c)] } else { 0.0 });
    // The newest observation is computed from x̃ (the noisy state).
    let s = observation_jacobian(step.noisy, step.target, step.obstacle);
    let l = du_dh.ncols() / OBS_DIM;
    let ns = SMatrix::<f64, OBS_DIM, 12>::from_fn(|r, c| obs_gain[r] as f64 * s[(r, c)]);
    let rows = (0..l)
        .map(|j| {
            let jh = SMatrix::<f64, 4, OBS_DIM>::from_fn(|r, c| du_dh[(r, j * OBS_DIM + c)]);
            b * (jh * ns)
        })
        .collect();
    (a + b * du_dx, b, rows, ns)
}

/// The local constants of a sample with its metric `m` (M_0, M_1 of the DRE).
/// `obs_gain[j]` is the normaliser's 1/σ_j (1 without a normaliser).
pub fn local_sample(model: &Quadrotor, step: &SampleStep, m: &MpcBounds, du_dx: &SMatrix<f64, 4, 12>, du_dh: &DMatrix<f64>, obs_gain: &[f32]) -> Option<LocalSample> {
    let (f_x, b, rows, ns) = step_parts(model, step, du_dx, du_dh, obs_gain);
    let loop_spectral_radius = spectral_radius(&loop_jacobian(&f_x, &b, du_dh, &ns));
    let l1 = Cholesky::new(m.m1)?.l();
    let to_d = |x: &Mat12| DMatrix::from_column_slice(12, 12, x.as_slice());
    let rho = metric_gain(m, &f_x)?;
    let spectral_radius = spectral_radius(&DMatrix::from_column_slice(12, 12, f_x.as_slice()));
    let gamma = rows.iter().map(|r| top_singular_value(&to_d(&(l1.transpose() * r)))).sum::<f64>() / m.m_min.sqrt();
    let newest = rows.last().copied().unwrap_or_else(SMatrix::zeros);
    let noise = if step.observed { newest + b * du_dx } else { newest };
    let noise_gain = top_singular_value(&to_d(&(l1.transpose() * noise)));
    let lb = l1.transpose() * b;
    let history_gain = top_singular_value(&(DMatrix::from_column_slice(12, 4, lb.as_slice()) * du_dh));
    Some(LocalSample { rho, gamma, s: 1.0 - rho - gamma, noise_gain, history_gain, spectral_radius, loop_spectral_radius, dominant_block: dominant_block(&f_x), at: SampleAt::of(step.state, step.target) })
}

/// The whole closed-loop step's Jacobian at a sample, `[12 + 17L]²` ([`loop_jacobian`]).
pub fn whole_step_jacobian(model: &Quadrotor, step: &SampleStep, du_dx: &SMatrix<f64, 4, 12>, du_dh: &DMatrix<f64>, obs_gain: &[f32]) -> DMatrix<f64> {
    let (f_x, b, _, ns) = step_parts(model, step, du_dx, du_dh, obs_gain);
    loop_jacobian(&f_x, &b, du_dh, &ns)
}

/// The variational equation along several flown trajectories (module doc).
#[derive(Clone, Debug)]
pub struct Variational {
    /// Φ_k per trajectory `[12 + 17L, 12]`; None once the trajectory ended.
    phi: Vec<Option<DMatrix<f64>>>,
    /// g_k per trajectory, k = 1, 2, … (as long as it flew).
    gains: Vec<Vec<f64>>,
}

/// The multi-step gains of [`Variational`] at a few horizons.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct MultiStep {
    /// Trajectories followed.
    pub trajectories: usize,
    /// The episode step at which the variational equation starts (`--multistep-from`).
    pub from_step: usize,
    /// Horizons N (steps).
    pub horizons: Vec<usize>,
    /// Trajectories that flew N steps.
    pub reached: Vec<usize>,
    /// Largest g_N over them.
    pub gain_max: Vec<f64>,
    /// Mean g_N over them.
    pub gain_mean: Vec<f64>,
    /// Trajectories with g_N < 1.
    pub contracting: Vec<usize>,
    /// For the trajectory with the largest gain at the last step it flew to the end: the
    /// shares (p, v, θ, ω) of the top right singular vector of ∂x_N/∂x_0 (the start
    /// difference that grows most) …
    pub worst_from: [f64; 4],
    /// … and of the top left one (what it grows into).
    pub worst_into: [f64; 4],
}

/// The squared shares of the chart blocks (p, v, θ, ω) in a unit 12-vector.
fn block_shares(v: &[f64]) -> [f64; 4] {
    std::array::from_fn(|b| v[3 * b..3 * b + 3].iter().map(|x| x * x).sum())
}

impl Variational {
    /// Φ_0 = [I_12; 0] for `trajectories` trajectories with a history of `l` rows.
    pub fn new(trajectories: usize, l: usize) -> Self {
        let n = 12 + l * OBS_DIM;
        let phi0 = DMatrix::from_fn(n, 12, |r, c| if r == c { 1.0 } else { 0.0 });
        Self { phi: vec![Some(phi0); trajectories], gains: vec![Vec::new(); trajectories] }
    }

    /// Trajectories followed.
    pub fn trajectories(&self) -> usize {
        self.phi.len()
    }

    /// Φ_k of trajectory `i` (None once it ended).
    pub fn phi(&self, i: usize) -> Option<&DMatrix<f64>> {
        self.phi[i].as_ref()
    }

    /// Whether trajectory `i` is still followed.
    pub fn alive(&self, i: usize) -> bool {
        self.phi[i].is_some()
    }

    /// Φ ← F Φ for trajectory `i`, and its gain g.
    pub fn step(&mut self, i: usize, f: &DMatrix<f64>) {
        if let Some(phi) = self.phi[i].take() {
            let next = f * phi;
            let state = next.rows(0, 12).into_owned();
            let g = state.singular_values().max();
            if g.is_finite() {
                self.gains[i].push(g);
                self.phi[i] = Some(next);
            }
        }
    }

    /// Trajectory `i` ended.
    pub fn stop(&mut self, i: usize) {
        self.phi[i] = None;
    }

    /// g_N at each horizon over the trajectories that flew N steps.
    pub fn report(&self, horizons: &[usize]) -> MultiStep {
        let mut r = MultiStep { trajectories: self.gains.len(), horizons: horizons.to_vec(), ..MultiStep::default() };
        for &h in horizons {
            let g: Vec<f64> = self.gains.iter().filter_map(|g| h.checked_sub(1).and_then(|k| g.get(k)).copied()).collect();
            r.reached.push(g.len());
            r.gain_max.push(g.iter().copied().fold(f64::NAN, f64::max));
            r.gain_mean.push(if g.is_empty() { f64::NAN } else { g.iter().sum::<f64>() / g.len() as f64 });
            r.contracting.push(g.iter().filter(|v| **v < 1.0).count());
        }
        let worst = self.phi.iter().flatten().map(|phi| phi.rows(0, 12).into_owned()).max_by(|a, b| a.norm().total_cmp(&b.norm()));
        if let Some(m) = worst {
            let svd = m.svd(true, true);
            if let (Some(u), Some(vt)) = (svd.u, svd.v_t) {
                let k = svd.singular_values.imax();
                r.worst_from = block_shares(vt.row(k).transpose().as_slice());
                r.worst_into = block_shares(u.column(k).as_slice());
            }
        }
        r
    }
}
