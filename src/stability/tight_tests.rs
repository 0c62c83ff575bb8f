//! Tests of the tight column ([`super::tight`]) and the flown loop ([`super::local`]):
//! soundness on random and adversarial pairs, non-vacuity, and the exact derivatives
//! against finite differences.

use burn::tensor::{Device, Distribution, Tensor, TensorData};
use nalgebra::{Cholesky, DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The raw observation's state gain the network constants are taken with (any positive value
/// does for these tests; √2 is the zero-tilt one).
const GAIN: f64 = std::f64::consts::SQRT_2;

use super::local::{SampleStep, history_jacobians, local_sample, observation_jacobian, step_blocks};
use super::metric::{DareOptions, mpc_bounds};
use super::tests::{pairs, rand_block};
use super::tight::*;
use crate::device::{DeviceChoice, init_device};
use crate::env::{OBS_DIM, Target, observe};
use crate::mpc::{solve_batch, test_batch, test_inputs};
use crate::mpc::{MpcConfig, PForm};
use crate::mpc::VecW;
use crate::nets::{ActorCriticConfig, CostParameterisation, MlpConfig, NetConfig};
use crate::quadrotor::{State, Tangent, boxminus, boxplus};

fn device() -> Device {
    init_device(DeviceChoice::Ndarray).unwrap()
}

fn random_matrix(r: usize, c: usize, seed: u64) -> DMatrix<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    DMatrix::from_fn(r, c, |_, _| rng.random_range(-1.0..1.0))
}

#[test]
fn spectral_bracket_contains_the_svd_norm_and_its_upper_end_is_within_one_percent() {
    let low_rank = &random_matrix(128, 32, 3) * random_matrix(128, 32, 4).transpose(); // M_h = W_Q W_Kᵀ
    let mut spiky = random_matrix(40, 30, 5) * 0.01;
    spiky[(3, 7)] = 5.0; // one dominant entry
    for (k, w) in [random_matrix(17, 128, 1), random_matrix(256, 352, 2), low_rank, spiky, DMatrix::identity(8, 8) * 3.0].iter().enumerate() {
        let s = spectral_norm(w);
        let exact = w.singular_values().max();
        assert!(s.lower <= exact * (1.0 + 1e-12), "case {k}: lower {} > σ {exact}", s.lower);
        assert!(s.upper >= exact, "case {k}: upper {} < σ {exact}", s.upper);
        assert!(s.upper <= exact * 1.012, "case {k}: upper {} vs σ {exact}", s.upper);
        assert!(s.lower >= exact * 0.9, "case {k}: lower {} vs σ {exact}", s.lower);
    }
    assert_eq!(spectral_norm(&DMatrix::zeros(3, 4)), Spectral { lower: 0.0, upper: 0.0 });
}

/// max_i ‖x_i‖₂ over the rows of each sample of `[n, l, w]`.
fn row_norm_max(t: Tensor<3>) -> Vec<f64> {
    let [n, l, w] = t.dims();
    let v: Vec<f64> = t.into_data().iter::<f64>().collect();
    (0..n).map(|k| (0..l).map(|r| (0..w).map(|j| v[(k * l + r) * w + j].powi(2)).sum::<f64>().sqrt()).fold(0.0, f64::max)).collect()
}

#[test]
fn sampled_pairs_never_exceed_the_tight_block_bound_and_the_layer_norm_bound_is_reached() {
    let d = device();
    let (n, l, dm) = (1200, 3, 4);
    let mut worst = [0f64; 3];
    for (seed, gain) in [(1u64, 0.3f32), (2, 1.0), (3, 3.0)] {
        let block = rand_block(&d, dm, 2, gain, seed);
        let radius = (dm as f64).sqrt();
        let bt = block_tight(&block, radius, radius);
        let [z1, p1, z2, p2] = pairs(n, l, dm, seed + 10, &d);
        let dz = row_norm_max(z1.clone() - z2.clone());
        let dp = row_norm_max(p1.clone() - p2.clone());
        let df = row_norm_max(block.forward(z1.clone(), p1.clone()) - block.forward(z2.clone(), p2.clone()));
        let da = row_norm_max(block.attention(z1.clone(), p1.clone()) - block.attention(z2.clone(), p2.clone()));
        let dn = row_norm_max(block.norm.forward(z1) - block.norm.forward(z2));
        for k in 0..n {
            if dz[k] + dp[k] == 0.0 {
                continue;
            }
            let slack = 1e-5; // f32 rounding of the forward
            let (fb, ab) = (bt.a_delta * dz[k] + bt.b_delta * dp[k], bt.mha_z * dz[k] + bt.mha_p * dp[k]);
            assert!(df[k] <= fb + slack, "block: pair {k}: {} > {fb}", df[k]);
            assert!(da[k] <= ab + slack, "attention: pair {k}: {} > {ab}", da[k]);
            worst[0] = worst[0].max(df[k] / fb);
            worst[1] = worst[1].max(da[k] / ab);
            if dz[k] > 0.0 {
                assert!(dn[k] <= bt.ln * dz[k] + slack, "LayerNorm: pair {k}: {} > {}", dn[k], bt.ln * dz[k]);
                worst[2] = worst[2].max(dn[k] / (bt.ln * dz[k]));
            }
        }
    }
    // The pairs come within reach of the bounds (they could catch a wrong constant): on
    // this D = 4 block they reach about 0.4 of the block bound, 0.3 of the attention bound
    // and 0.99 of the LayerNorm bound.
    assert!(worst[0] > 0.1 && worst[1] > 0.1 && worst[2] > 0.5, "pairs too weak to test the bounds: {worst:?}");
    // Adversarial LayerNorm pair: a constant row (t = 0) moved along e_0 − e_1 with
    // c = (3, 0.1, 0.1, 0.1): gain √(9 + 0.01)/√2/√ε against the bound 3/√ε (ratio 0.707).
    let mut block = rand_block(&d, dm, 2, 1.0, 7);
    block.norm.gamma = burn::module::Param::from_tensor(Tensor::from_data(TensorData::new(vec![3.0f32, 0.1, 0.1, 0.1], [dm]), &d));
    let bt = block_tight(&block, 2.0, 2.0);
    let h = 1e-3f32;
    let x1 = Tensor::<3>::full([1, 1, dm], 0.3, &d);
    let x2 = Tensor::<3>::from_data(TensorData::new(vec![0.3 + h, 0.3 - h, 0.3, 0.3], [1, 1, dm]), &d);
    let gain = row_norm_max(block.norm.forward(x2.clone()) - block.norm.forward(x1.clone()))[0] / row_norm_max(x2 - x1)[0];
    assert!(gain <= bt.ln * (1.0 + 1e-3) && gain >= 0.7 * bt.ln, "LayerNorm gain {gain} vs bound {}", bt.ln);
}

#[test]
fn spectral_mlp_bounds_hold_on_random_pairs_and_a_linear_layer_reaches_its_bound() {
    let d = device();
    d.seed(3);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mlp = MlpConfig::new(vec![6, 16, 16, 5]).init(&d);
    let gain: Vec<f32> = (0..6).map(|_| rng.random_range(0.1f32..3.0)).collect();
    let bound = mlp_spectral(&mlp, Some(&gain));
    let n = 500;
    let x1: Vec<f32> = (0..n * 6).map(|_| rng.random_range(-2f32..2.0)).collect();
    let x2: Vec<f32> = x1.iter().enumerate().map(|(i, v)| v + [1e-3f32, 0.1, 1.0][i / 6 % 3] * rng.random_range(-1f32..1.0)).collect();
    let scaled = |x: &[f32]| Tensor::<2>::from_data(TensorData::new(x.iter().enumerate().map(|(i, v)| v * gain[i % 6]).collect::<Vec<_>>(), [n, 6]), &d);
    let y1: Vec<f64> = mlp.forward(scaled(&x1)).into_data().iter::<f64>().collect();
    let y2: Vec<f64> = mlp.forward(scaled(&x2)).into_data().iter::<f64>().collect();
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    for k in 0..n {
        let dx: Vec<f64> = (0..6).map(|j| (x1[k * 6 + j] - x2[k * 6 + j]) as f64).collect();
        let dy: Vec<f64> = (0..5).map(|j| y1[k * 5 + j] - y2[k * 5 + j]).collect();
        assert!(norm(&dy) <= bound * norm(&dx) + 1e-5, "pair {k}: {} > {}", norm(&dy), bound * norm(&dx));
    }
    // One linear layer: the top right singular vector attains σ.
    let lin = MlpConfig::new(vec![6, 5]).init(&d);
    let w = host_matrix(lin.layers[0].weight.val());
    let svd = w.transpose().svd(false, true); // y = x W: the map is Wᵀ on column vectors
    let v = svd.v_t.unwrap().row(0).transpose();
    let dx = Tensor::<2>::from_data(TensorData::new(v.iter().map(|x| *x as f32).collect::<Vec<_>>(), [1, 6]), &d);
    let dy: Vec<f64> = (lin.forward(dx) - lin.forward(Tensor::zeros([1, 6], &d))).into_data().iter::<f64>().collect();
    let (exact, bound) = (w.singular_values().max(), mlp_spectral(&lin, None));
    assert!(norm(&dy) >= 0.999 * exact && norm(&dy) <= bound * (1.0 + 1e-6), "linear layer: gain {} vs σ {exact}, bound {bound}", norm(&dy));
}

/// A test batch with network-shaped raw outputs: (batch, parameterisation, raw [B, T+1, 32], Q, P, x0).
fn solved(n: usize, iterations: usize, form: PForm, seed: u64) -> (crate::mpc::MpcBatch, CostParameterisation, Vec<f32>, Vec<f64>, Vec<f64>, Vec<f64>) {
    let batch = test_batch(n, iterations, false);
    let cfg = MpcConfig { p_form: form, ..MpcConfig::default() };
    let cost = CostParameterisation::new(&cfg, &crate::quadrotor::QuadrotorParams::default());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = batch.horizon + 1;
    let raw: Vec<f32> = (0..n * s * 32).map(|_| rng.random_range(-0.8f32..0.8)).collect();
    let (q, p) = host_qp(&cost, &raw, n);
    let (_, _, x0) = test_inputs(&batch, seed);
    (batch, cost, raw, q, p, x0)
}

fn host_qp(cost: &CostParameterisation, raw: &[f32], n: usize) -> (Vec<f64>, Vec<f64>) {
    let d = device();
    let s = cost.horizon + 1;
    let (q, p) = cost.apply(Tensor::<3>::from_data(TensorData::new(raw.to_vec(), [n, s, 32]), &d));
    (q.into_data().iter::<f64>().collect(), p.into_data().iter::<f64>().collect())
}

fn stage_vecs(v: &[f64], b: usize, s: usize) -> Vec<VecW> {
    (0..s).map(|i| VecW::from_fn(|k, _| v[(b * s + i) * 16 + k])).collect()
}

#[test]
fn mpc_jacobian_matches_finite_differences_of_the_solve() {
    for iterations in [1, 3] {
        let (batch, _, _, q, p, x0) = solved(2, iterations, PForm::Scaled, 11);
        let sols = solve_batch(&batch, &q, &p, &x0);
        let jac = mpc_jacobians(&batch, &sols, &q, &p);
        let s = batch.horizon + 1;
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for b in 0..2 {
            let scale = jac[b].du_dqp.amax();
            assert!(scale > 0.0);
            for _ in 0..24 {
                let col = rng.random_range(0..s * 32);
                let (stage, k) = (col / 32, col % 32);
                let idx = (b * s + stage) * 16 + k % 16;
                let h = 1e-6 * if k < 16 { q[idx] } else { 1.0 };
                let fd = |sign: f64| {
                    let (mut q2, mut p2) = (q.clone(), p.clone());
                    if k < 16 { q2[idx] += sign * h } else { p2[idx] += sign * h }
                    solve_batch(&batch, &q2, &p2, &x0)[b].u0
                };
                let d = (fd(1.0) - fd(-1.0)) / (2.0 * h);
                for r in 0..4 {
                    let err = (d[r] - jac[b].du_dqp[(r, col)]).abs();
                    assert!(err <= 1e-5 * scale, "K = {iterations}, sample {b}, column {col}, row {r}: FD {} vs IFT {}", d[r], jac[b].du_dqp[(r, col)]);
                }
            }
            // ∂u/∂x̃ in the chart against x̃ ⊞ hδ.
            let x: [f64; 13] = x0[b * 13..(b + 1) * 13].try_into().unwrap();
            let x = State::from_array(&x).unwrap();
            let sx = jac[b].du_dx.amax();
            for c in 0..12 {
                let h = 1e-6;
                let at = |sign: f64| {
                    let mut x2 = x0.clone();
                    x2[b * 13..(b + 1) * 13].copy_from_slice(&boxplus(&x, &Tangent::ith(c, sign * h)).to_array());
                    solve_batch(&batch, &q, &p, &x2)[b].u0
                };
                let d = (at(1.0) - at(-1.0)) / (2.0 * h);
                for r in 0..4 {
                    let err = (d[r] - jac[b].du_dx[(r, c)]).abs();
                    assert!(err <= 1e-5 * sx, "K = {iterations}, sample {b}, chart {c}, row {r}: FD {} vs IFT {}", d[r], jac[b].du_dx[(r, c)]);
                }
            }
        }
    }
}

#[test]
fn exact_rate_is_the_smallest_rho_of_lemma3_and_never_above_the_rayleigh_bound() {
    let (batch, _, _, q, p, x0) = solved(4, 1, PForm::Scaled, 5);
    let sols = solve_batch(&batch, &q, &p, &x0);
    let s = batch.horizon + 1;
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    for b in 0..4 {
        let m = mpc_bounds(&batch.model, &sols[b], &stage_vecs(&q, b, s), &stage_vecs(&p, b, s), &batch.references[b], &DareOptions::default()).unwrap();
        let jac = &mpc_jacobians(&batch, &sols, &q, &p)[b];
        let t = mpc_tight(&m, jac, &jac.du_dqp);
        assert!(t.rho <= m.rho * (1.0 + 1e-12) && t.rho > 0.0, "tight {} vs Rayleigh {}", t.rho, m.rho);
        let ratio = |v: &DVector<f64>| (v.transpose() * m.a_cl.transpose() * m.m1 * m.a_cl * v)[0] / (v.transpose() * m.m0 * v)[0];
        let mut seen = 0f64;
        for k in 0..2000 {
            // Random directions, half of them in the metric's stiffest and softest corners.
            let v = DVector::from_fn(12, |i, _| if k % 2 == 0 { rng.random_range(-1.0..1.0) } else { 10f64.powi(rng.random_range(-3..3)) * if i % 2 == 0 { 1.0 } else { -1.0 } });
            let r = ratio(&v);
            assert!(r <= t.rho * t.rho * (1.0 + 1e-9), "sample {b}: ratio {r} > ρ² {}", t.rho * t.rho);
            seen = seen.max(r);
        }
        // The generalised eigenvector attains it.
        let l0 = Cholesky::new(m.m0).unwrap().l();
        let l0_inv = l0.try_inverse().unwrap();
        let g = l0_inv * m.a_cl.transpose() * m.m1 * m.a_cl * l0_inv.transpose();
        let eig = nalgebra::SymmetricEigen::new(0.5 * (g + g.transpose()));
        let top = eig.eigenvalues.imax();
        let v = l0_inv.transpose() * eig.eigenvectors.column(top);
        let attained = ratio(&DVector::from_column_slice(v.as_slice()));
        assert!(attained >= t.rho * t.rho * (1.0 - 1e-9), "sample {b}: eigenvector ratio {attained} vs ρ² {}", t.rho * t.rho);
        assert!(seen < attained, "random directions cannot beat the eigenvector");
        // The local machinery with the DRE's own closed loop reproduces the tight rate.
        let g = super::local::metric_gain(&m, &m.a_cl).unwrap();
        assert!((g - t.rho).abs() <= 1e-9 * t.rho, "metric gain of A_cl {g} vs ρ_tight {}", t.rho);
    }
}

#[test]
fn exact_sensitivity_bounds_finite_differences_of_the_solve_and_is_attained() {
    for form in [PForm::Scaled, PForm::TargetOffset] {
        let n = 2;
        let (batch, cost, raw, q, p, x0) = solved(n, 1, form, 21);
        let sols = solve_batch(&batch, &q, &p, &x0);
        let jac = mpc_jacobians(&batch, &sols, &q, &p);
        let raw_jac = raw_jacobians(&cost, &raw, &jac, &device());
        let s = batch.horizon + 1;
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for b in 0..n {
            let m = mpc_bounds(&batch.model, &sols[b], &stage_vecs(&q, b, s), &stage_vecs(&p, b, s), &batch.references[b], &DareOptions::default()).unwrap();
            let t = mpc_tight(&m, &jac[b], &raw_jac[b]);
            let r = input_metric_factor(&m.m1, &m.b0).unwrap();
            // u*₀ through the parameterisation (f32 tensor code, f64 solve) at raw + h d.
            let u_at = |dir: &[f64], h: f64| {
                let moved: Vec<f32> = raw.iter().enumerate().map(|(i, v)| if i / (s * 32) == b { v + (h * dir[i % (s * 32)]) as f32 } else { *v }).collect();
                let (q2, p2) = host_qp(&cost, &moved, n);
                solve_batch(&batch, &q2, &p2, &x0)[b].u0
            };
            let gain = |dir: &[f64]| {
                let h = 1e-2 / dir.iter().map(|x| x * x).sum::<f64>().sqrt();
                let du = (u_at(dir, h) - u_at(dir, -h)) / (2.0 * h);
                (r.transpose() * du).norm() / dir.iter().map(|x| x * x).sum::<f64>().sqrt()
            };
            for _ in 0..6 {
                let dir: Vec<f64> = (0..s * 32).map(|_| rng.random_range(-1.0..1.0)).collect();
                let g = gain(&dir);
                assert!(g <= t.s_y * 1.02, "{form:?} sample {b}: FD gain {g} > S_Y {}", t.s_y);
            }
            // The top right singular vector of Rᵀ J_raw attains it (to FD accuracy).
            let rt = DMatrix::from_column_slice(4, 4, r.transpose().as_slice());
            let g = &rt * &raw_jac[b];
            let svd = g.clone().svd(false, true);
            let top = svd.singular_values.imax();
            let v: Vec<f64> = svd.v_t.unwrap().row(top).iter().copied().collect();
            let attained = gain(&v);
            assert!(attained >= 0.97 * t.s_y && attained <= 1.02 * t.s_y, "{form:?} sample {b}: attained {attained} of S_Y {}", t.s_y);
            // The ℓ∞ bracket: random sign vectors stay below its upper end; the ends are
            // within a factor √rank = 2 of each other.
            let gq = &rt * &jac[b].du_dqp;
            for _ in 0..200 {
                let y = DVector::from_fn(s * 32, |_, _| if rng.random_bool(0.5) { 1.0 } else { -1.0 });
                assert!((&gq * y).norm() <= t.s_y_inf_upper * (1.0 + 1e-12));
            }
            assert!(t.s_y_inf_lower <= t.s_y_inf_upper && t.s_y_inf_upper <= 2.0 * t.s_y_inf_lower * (1.0 + 1e-12), "bracket [{}, {}]", t.s_y_inf_lower, t.s_y_inf_upper);
        }
    }
}

#[test]
fn observation_jacobian_matches_finite_differences_of_observe() {
    let x = State {
        p: nalgebra::Vector3::new(0.3, -0.2, 1.1),
        v: nalgebra::Vector3::new(0.5, 0.1, -0.3),
        q: crate::quadrotor::quat_exp(&nalgebra::Vector3::new(0.2, -0.3, 0.9)),
        w: nalgebra::Vector3::new(0.4, -0.6, 0.2),
    };
    let target = Target::new(nalgebra::Vector3::new(0.0, 0.5, 1.0), 0.4);
    let sphere = crate::env::Sphere { centre: nalgebra::Vector3::new(0.5, 0.5, 0.5), radius_m: 0.2 };
    for obstacle in [None, Some(&sphere)] {
        let s = observation_jacobian(&x, &target, obstacle);
        for c in 0..12 {
            let h = 1e-3;
            let up = observe(&boxplus(&x, &Tangent::ith(c, h)), &target, obstacle);
            let dn = observe(&boxplus(&x, &Tangent::ith(c, -h)), &target, obstacle);
            for r in 0..OBS_DIM {
                let fd = (up[r] as f64 - dn[r] as f64) / (2.0 * h);
                assert!((fd - s[(r, c)]).abs() <= 2e-3, "∂o_{r}/∂x_{c}: FD {fd} vs {}", s[(r, c)]);
            }
        }
    }
}

#[test]
fn local_step_jacobian_matches_finite_differences_of_the_closed_loop_step() {
    let d = device();
    d.seed(13);
    let (n, l) = (2, 11);
    let net_cfg = NetConfig { d_model: 8, ffn_dim: 8, actor_hidden: vec![16], critic_hidden: vec![16], actor_out_gain: 1.0, ..NetConfig::default() };
    let mpc_cfg = MpcConfig::default();
    let net = ActorCriticConfig::from_net(&net_cfg, l, mpc_cfg.horizon).init(&d);
    let cost = CostParameterisation::new(&mpc_cfg, &crate::quadrotor::QuadrotorParams::default());
    let batch = test_batch(n, mpc_cfg.iterations, false);
    let hist_t = Tensor::<3>::random([n, l, OBS_DIM], Distribution::Uniform(-1.0, 1.0), &d);
    let hist: Vec<f32> = hist_t.into_data().iter::<f32>().collect();
    let (_, _, x0) = test_inputs(&batch, 3);
    let solve = |h: &[f32], x0: &[f64]| {
        let raw: Vec<f32> = net.heads(Tensor::from_data(TensorData::new(h.to_vec(), [n, l, OBS_DIM]), &d)).raw.into_data().iter::<f32>().collect();
        let (q, p) = host_qp(&cost, &raw, n);
        let sols = solve_batch(&batch, &q, &p, x0);
        (q, p, sols)
    };
    let (q, p, sols) = solve(&hist, &x0);
    let jac = mpc_jacobians(&batch, &sols, &q, &p);
    let hj = history_jacobians(&net, &cost, &hist, l, &jac, &d);
    let s = batch.horizon + 1;
    let gains = vec![1.0f32; OBS_DIM];
    for b in 0..n {
        let x = State::from_array(&x0[b * 13..(b + 1) * 13].try_into().unwrap()).unwrap();
        let u = sols[b].u0;
        let target = Target::new(batch.references[b].p, crate::quadrotor::yaw_of(&batch.references[b].q_d));
        let step = SampleStep { state: &x, noisy: &x, input: &u, target: &target, obstacle: None, observed: false };
        let (f_x, b_sat, _) = step_blocks(&batch.model, &step, &jac[b].du_dx, &hj[b], &gains);
        // x ↦ Φ(x, sat(u*(x, h))) ⊟ Φ(x, sat(u*(x, h))) in the chart, h fixed, with the
        // plant's input saturation (`BatchEnv::step`).
        let sat = |u: &crate::quadrotor::Input| batch.model.params.clamp_input(u);
        let x_next = batch.model.step(&x, &sat(&u));
        let fx_scale = f_x.amax();
        for c in 0..12 {
            let e = 1e-6;
            let at = |sign: f64| {
                let xs = boxplus(&x, &Tangent::ith(c, sign * e));
                let mut x2 = x0.clone();
                x2[b * 13..(b + 1) * 13].copy_from_slice(&xs.to_array());
                let u2 = solve_batch(&batch, &q, &p, &x2)[b].u0;
                boxminus(&batch.model.step(&xs, &sat(&u2)), &x_next)
            };
            let fd = (at(1.0) - at(-1.0)) / (2.0 * e);
            let err = (fd - f_x.column(c)).amax();
            assert!(err <= 1e-5 * fx_scale, "sample {b}, chart {c}: FD {fd} vs {}", f_x.column(c));
        }
        // h ↦ Φ(x, u*(x, h)): B ∂u/∂h against f32 central differences of the network.
        let jh_scale = hj[b].amax();
        assert!(jh_scale > 0.0, "the network must reach the input");
        for col in [0, 5, 16, (l - 1) * OBS_DIM, (l - 1) * OBS_DIM + 3, (l - 1) * OBS_DIM + 11, l * OBS_DIM - 1] {
            let h = 2e-2f32;
            let at = |sign: f32| {
                let mut h2 = hist.clone();
                h2[b * l * OBS_DIM + col] += sign * h;
                solve(&h2, &x0).2[b].u0
            };
            let fd = (at(1.0) - at(-1.0)) / (2.0 * h as f64);
            for r in 0..4 {
                let err = (fd[r] - hj[b][(r, col)]).abs();
                assert!(err <= 2e-2 * jh_scale, "sample {b}, history column {col}, row {r}: FD {} vs autodiff {}", fd[r], hj[b][(r, col)]);
            }
        }
        // The local constants are finite and consistent with their definitions.
        let m = mpc_bounds(&batch.model, &sols[b], &stage_vecs(&q, b, s), &stage_vecs(&p, b, s), &batch.references[b], &DareOptions::default()).unwrap();
        let ls = local_sample(&batch.model, &step, &m, &jac[b].du_dx, &hj[b], &gains).unwrap();
        assert!(ls.rho.is_finite() && ls.rho > 0.0 && ls.gamma > 0.0 && (ls.s - (1.0 - ls.rho - ls.gamma)).abs() < 1e-12);
        // The whole step ξ = (x, h) ↦ (Φ(x, u*(x, h)), shift(h) + new row observe(x⁺)) against
        // central differences (N = 1, S at x: the target observation of the next state).
        let ns = observation_jacobian(&x, &target, None);
        // B of the saturated plant: a clamped input's column is zero.
        let (_, b_pl) = batch.model.jacobians(&x, &sat(&u));
        assert!((0..4).all(|c| b_sat.column(c).into_owned() == if sat(&u)[c] == u[c] { b_pl.column(c).into_owned() } else { b_pl.column(c) * 0.0 }));
        let big = super::local::loop_jacobian(&f_x, &b_sat, &hj[b], &ns);
        let xi_next = |xs: &State, h: &[f32]| {
            let mut x2 = x0.clone();
            x2[b * 13..(b + 1) * 13].copy_from_slice(&xs.to_array());
            let u2 = solve(h, &x2).2[b].u0;
            let xn = batch.model.step(xs, &sat(&u2));
            let mut out: Vec<f64> = boxminus(&xn, &x_next).iter().copied().collect();
            out.extend(hist[b * l * OBS_DIM + OBS_DIM..(b + 1) * l * OBS_DIM].iter().zip(&h[b * l * OBS_DIM + OBS_DIM..(b + 1) * l * OBS_DIM]).map(|(a0, a1)| (a1 - a0) as f64));
            let (o1, o0) = (observe(&xn, &target, None), observe(&x_next, &target, None));
            out.extend(o1.iter().zip(&o0).map(|(a1, a0)| (a1 - a0) as f64));
            DVector::from_vec(out)
        };
        let scale = big.amax();
        for col in [3usize, 7, 12 + 2 * OBS_DIM + 1, 12 + (l - 1) * OBS_DIM + 4] {
            let fd = if col < 12 {
                let e = 1e-4;
                (xi_next(&boxplus(&x, &Tangent::ith(col, e)), &hist) - xi_next(&boxplus(&x, &Tangent::ith(col, -e)), &hist)) / (2.0 * e)
            } else {
                let e = 2e-2f32;
                let shifted = |sign: f32| {
                    let mut h2 = hist.clone();
                    h2[b * l * OBS_DIM + col - 12] += sign * e;
                    xi_next(&x, &h2)
                };
                (shifted(1.0) - shifted(-1.0)) / (2.0 * e as f64)
            };
            let err = (&fd - big.column(col)).amax();
            assert!(err <= 2e-2 * scale, "sample {b}, whole-step column {col}: error {err} (scale {scale})");
        }
        // No metric beats the spectral radius.
        assert!(ls.spectral_radius <= ls.rho * (1.0 + 1e-9), "ρ(F) {} > metric gain {}", ls.spectral_radius, ls.rho);
    }
}

#[test]
fn scaled_tokens_never_exceed_the_bounds_at_their_radius_and_the_bounds_shrink() {
    let d = device();
    let (n, l, dm) = (1200, 3, 4);
    let s = 0.25f32;
    for seed in [21u64, 22] {
        let block = rand_block(&d, dm, 2, 1.0, seed);
        let radius = s as f64 * (dm as f64).sqrt();
        let bt = block_tight(&block, radius, radius);
        let full = block_tight(&block, (dm as f64).sqrt(), (dm as f64).sqrt());
        assert!(bt.mha_z < full.mha_z * 0.1 && bt.mha_p < full.mha_p, "the attention bound falls with the radius: {bt:?} vs {full:?}");
        let sound = super::bounds::block_bounds(&block, l, 0.0, s as f64);
        let (a_s, b_s) = (super::bounds::scalar(&sound.a_sound), super::bounds::scalar(&sound.b_sound));
        let [z1, p1, z2, p2] = pairs(n, l, dm, seed + 10, &d).map(|t| t * s);
        let max_abs = |t: Tensor<3>| t.abs().max().into_data().iter::<f64>().next().unwrap();
        assert!(max_abs(z1.clone()) <= s as f64 + 1e-6, "inputs lie in [−s, s]");
        let (f1, f2) = (block.forward(z1.clone(), p1.clone()), block.forward(z2.clone(), p2.clone()));
        let (dz, dp, df) = (row_norm_max(z1.clone() - z2.clone()), row_norm_max(p1.clone() - p2.clone()), row_norm_max(f1.clone() - f2.clone()));
        // The sound column's entrywise norms.
        let ent = |t: Tensor<3>| -> Vec<f64> {
            let [n, l, w] = t.dims();
            let v: Vec<f64> = t.into_data().iter::<f64>().collect();
            (0..n).map(|k| v[k * l * w..(k + 1) * l * w].iter().fold(0.0f64, |m, x| m.max(x.abs()))).collect()
        };
        let (ez, ep, ef) = (ent(z1 - z2), ent(p1 - p2), ent(f1 - f2));
        for k in 0..n {
            if dz[k] + dp[k] == 0.0 {
                continue;
            }
            let fb = bt.a_delta * dz[k] + bt.b_delta * dp[k];
            assert!(df[k] <= fb + 1e-5, "tight: pair {k}: {} > {fb}", df[k]);
            let sb = a_s * ez[k] + b_s * ep[k];
            assert!(ef[k] <= sb + 1e-5, "sound: pair {k}: {} > {sb}", ef[k]);
        }
    }
    // The features are scaled exactly: p = s · tanh(·).
    let cfg = NetConfig { d_model: 8, ffn_dim: 8, actor_hidden: vec![16], critic_hidden: vec![16], ..NetConfig::default() };
    let net1 = ActorCriticConfig::from_net(&cfg, 3, 2).init_seeded(&d, 4);
    let net_s = ActorCriticConfig::from_net(&NetConfig { token_scale: s as f64, ..cfg }, 3, 2).init_seeded(&d, 4);
    let obs = Tensor::<3>::from_data(TensorData::new((0..3 * OBS_DIM).map(|i| (i as f32 * 0.37).sin()).collect::<Vec<_>>(), [1, 3, OBS_DIM]), &d);
    let (a, b): (Vec<f32>, Vec<f32>) = (net1.features(obs.clone()).into_data().iter::<f32>().collect(), net_s.features(obs).into_data().iter::<f32>().collect());
    assert!(a.iter().zip(&b).all(|(x, y)| (x * s - y).abs() <= 1e-6), "p = s · tanh(·)");
    let g = [1.0f32; OBS_DIM];
    assert!(network_tight(&net_s, &g, GAIN).l_gamma <= network_tight(&net1, &g, GAIN).l_gamma * s as f64 * (1.0 + 1e-9), "L_Γ scales with s");
}

#[test]
fn the_variational_equation_matches_two_flown_trajectories_from_nearby_starts() {
    use super::certify::{flown_jacobians, variational_step};
    use super::local::Variational;
    use crate::env::{BatchEnv, ResetMode, ScenarioKind};
    use crate::nets::policy::NetPolicy;
    use crate::quadrotor::Quadrotor;
    use crate::rng::EnvRng;
    let d = device();
    let preset = crate::preset::Preset::builtin(ScenarioKind::Reach);
    let model = Quadrotor::new(preset.quadrotor.clone()).unwrap();
    let l = preset.scenario.history_len;
    let cfg = NetConfig { d_model: 8, ffn_dim: 8, actor_hidden: vec![16], critic_hidden: vec![16], actor_out_gain: 1.0, ..NetConfig::default() };
    let net = ActorCriticConfig::from_net(&cfg, l, preset.mpc.horizon).init_seeded(&d, 3);
    let mut policy = NetPolicy::new(net, d.clone(), preset.mpc.clone(), &model.params, "net");
    let make = || BatchEnv::new(model.clone(), preset.scenario.clone(), ResetMode::Train, 1, false, &mut EnvRng::new(5, 1)).unwrap();
    let (mut a, mut b) = (make(), make());
    let (mut ra, mut rb) = (EnvRng::new(6, 1), EnvRng::new(6, 1)); // the same noise for both
    let dir = Tangent::from_fn(|i, _| [0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.2, -0.1, 0.15, 0.6, -0.4, 0.3][i]);
    let eps = 1e-4;
    b.set_state(0, boxplus(a.state(0), &(dir * eps)));
    let mut var = Variational::new(1, l);
    let mut out = vec![crate::env::StepOutcome::default(); 1];
    let steps = 12;
    for _ in 0..steps {
        let ea = policy.evaluate(&a);
        let jac = flown_jacobians(&policy, &a, &ea, 1);
        variational_step(&policy, &model, &a, &ea, &jac, &[1.0; OBS_DIM], &mut var);
        let ua = vec![policy.scaling.denormalise(&ea.mean[0])];
        let eb = policy.evaluate(&b);
        let ub = vec![policy.scaling.denormalise(&eb.mean[0])];
        a.step(&ua, &mut ra, &mut out).unwrap();
        assert!(!out[0].done(), "the test trajectory must fly {steps} steps");
        b.step(&ub, &mut rb, &mut out).unwrap();
    }
    let fd = boxminus(b.state(0), a.state(0)) / eps;
    let predicted = var.phi(0).unwrap().rows(0, 12) * DVector::from_column_slice(dir.as_slice());
    let err = (DVector::from_column_slice(fd.as_slice()) - &predicted).norm();
    assert!(predicted.norm() > 0.1 * dir.norm(), "the perturbation must survive: {predicted}");
    assert!(err <= 0.02 * predicted.norm(), "after {steps} steps: finite differences {fd} vs the variational equation {predicted} (error {err})");
}

#[test]
fn the_metric_shift_is_the_smallest_factor_between_the_two_metrics() {
    {
        use super::metric::Mat12;
        let m = Mat12::from_fn(|i, j| if i == j { 2.0 + i as f64 } else { 0.1 / (1.0 + (i as f64 - j as f64).abs()) });
        assert!((metric_shift(&m, &m).unwrap() - 1.0).abs() < 1e-12, "the same metric: c = 1");
        assert!((metric_shift(&m, &(m * 4.0)).unwrap() - 2.0).abs() < 1e-12, "four times the metric: c = 2");
        // A next metric larger in one direction only: c is that direction's stretch, and
        // d_{M'}(δ) ≤ c d_M(δ) for every δ, with equality approached.
        let mut next = m;
        next[(3, 3)] += 5.0;
        let c = metric_shift(&m, &next).unwrap();
        assert!(c > 1.0, "{c}");
        let d = |x: &Mat12, v: &nalgebra::SVector<f64, 12>| (v.transpose() * x * v)[(0, 0)].sqrt();
        let mut best: f64 = 0.0;
        for k in 0..2000 {
            let v = nalgebra::SVector::<f64, 12>::from_fn(|i, _| (((k * 31 + i * 17) % 23) as f64 - 11.0) * if i == 3 { 5.0 } else { 1.0 });
            let ratio = d(&next, &v) / d(&m, &v);
            assert!(ratio <= c * (1.0 + 1e-12), "{ratio} > {c}");
            best = best.max(ratio);
        }
        assert!(best > 0.9 * c, "the bound is reached within 10 %: {best} vs {c}");
        assert!(metric_shift(&(-m), &m).is_none(), "a metric that is not positive definite");
    }
}

#[test]
fn the_metric_shift_multiplies_the_whole_step_of_the_static_condition() {
    let net = NetworkTight { block: None, l_gamma: 0.5, l_psi: 0.02 };
    let m = MpcTight { rho: 0.99, s_y: 0.1, s_y_inf_lower: 0.0, s_y_inf_upper: 0.0, m_min: 1.0 };
    let (gamma, s) = static_margin(&net, &m);
    assert!((gamma - 0.1 * 0.02 * 1.0 * 0.5).abs() < 1e-15 && s > 0.0, "{gamma} {s}");
    assert!((shifted_static_margin(&net, &m, 1.0) - s).abs() < 1e-15, "c = 1 is the unshifted margin");
    // The sign flips at c = 1/(ρ + γ) ≈ 1.009: the slack of 0.9 % per step is all a metric
    // change between steps may take.
    let c_edge = 1.0 / (m.rho + gamma);
    assert!(shifted_static_margin(&net, &m, c_edge * (1.0 - 1e-9)) > 0.0);
    assert!(shifted_static_margin(&net, &m, c_edge * (1.0 + 1e-9)) < 0.0);
    assert!(shifted_static_margin(&net, &m, 1.01) < 0.0, "a 1 % metric change undoes a 0.9 % contraction");
}

#[test]
fn the_certificates_block_check_tests_the_tight_constants_in_their_own_norm() {
    // `stac certify`'s empirical block check against block_tight in |·|₂,∞: the constants
    // hold on its pairs (entries in [−1, 1], rows of norm ≤ √D), the observed gains stay
    // below them, and constants a thousand times too small are caught.
    let d = device();
    for (seed, gain) in [(4u64, 0.5f32), (5, 2.0)] {
        let (l, dm) = (3, 4);
        let block = rand_block(&d, dm, 2, gain, seed);
        let radius = (dm as f64).sqrt();
        let bt = block_tight(&block, radius, radius);
        let r = crate::stability::report::BlockReport::new(&crate::stability::bounds::block_bounds(&block, l, 1e-3, 1.0));
        let bounds = [r.a_delta, r.b_delta];
        let c = crate::stability::certify::check_block(&block, l, bounds, Some([bt.a_delta, bt.b_delta]), 600, seed, &d);
        let t = c.tight.expect("the tight part of the check");
        assert!(t.max_ratio > 0.0 && t.max_ratio <= 1.0, "seed {seed}: tight ratio {}", t.max_ratio);
        assert!(t.empirical_a <= bt.a_delta && t.empirical_b <= bt.b_delta, "seed {seed}: {t:?} vs {bt:?}");
        let too_small = crate::stability::certify::check_block(&block, l, bounds, Some([bt.a_delta * 1e-3, bt.b_delta * 1e-3]), 600, seed, &d);
        assert!(too_small.tight.unwrap().max_ratio > 1.0, "seed {seed}: constants 1000× too small pass");
        // The entrywise part is unchanged by the tight one.
        let without = crate::stability::certify::check_block(&block, l, bounds, None, 600, seed, &d);
        assert!(without.tight.is_none() && without.max_ratio_sound == c.max_ratio_sound && without.empirical_a == c.empirical_a);
    }
}
