use burn::module::{Module, Param};
use burn::nn::LinearConfig;
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::bounds::{block_bounds, layer_norm_gain_sound, linf, network_bounds, scalar};
use super::metric::{DareOptions, Mat4, Mat12, mpc_bounds};
use crate::mpc::{riccati_step, solve_dare};
use super::*;
use crate::device::{DeviceChoice, init_device};
use crate::mpc::{solve_batch, test_batch};
use crate::mpc::MpcConfig;
use crate::mpc::VecW;
use crate::nets::{ActorCriticConfig, CostParameterisation, DissBlock, DissBlockConfig, NetConfig, Variant};
use crate::quadrotor::{MatA, MatB};

fn device() -> Device {
    init_device(DeviceChoice::Ndarray).unwrap()
}

fn mat(rows: usize, cols: usize, v: &[f32], d: &Device) -> Param<Tensor<2>> {
    Param::from_tensor(Tensor::from_data(TensorData::new(v.to_vec(), [rows, cols]), d))
}

#[test]
fn infinity_norm_is_the_largest_column_sum_of_the_stored_weight() {
    let d = device();
    // y = x W, W [2, 3]: column abs sums 5, 7, 9; row abs sums 6, 15.
    let mut layer = LinearConfig::new(2, 3).init(&d);
    layer.weight = mat(2, 3, &[1.0, -2.0, 3.0, 4.0, 5.0, -6.0], &d);
    assert_eq!(scalar(&linf(layer.weight.val())), 9.0);
    // And it bounds |x W|_max / |x|_max, attained at x = sign pattern of the worst column.
    let x = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, -1.0], [1, 2]), &d);
    let y: Vec<f32> = layer.forward(x).into_data().iter::<f32>().collect();
    let b: Vec<f32> = layer.bias.as_ref().unwrap().val().into_data().iter::<f32>().collect();
    assert!(((y[2] - b[2]).abs() - 9.0).abs() < 1e-6, "{y:?}");
}

/// The tiny block of the hand computation: D = 2, H = 2 (D_h = 1), F = 3, L = 2.
fn tiny_block(d: &Device) -> DissBlock {
    let mut b = DissBlockConfig::new(2, 2, 3, 0.1, 0.5, 0.5).init(d);
    b.query.weight = mat(2, 2, &[1.0, 0.0, 0.0, 2.0], d);
    b.key.weight = mat(2, 2, &[0.5, 0.0, 0.0, 1.0], d);
    b.value.weight = mat(2, 2, &[1.0, -1.0, 2.0, 0.5], d);
    b.output.weight = mat(2, 2, &[1.0, 2.0, -1.0, 0.5], d);
    b.norm.gamma = Param::from_tensor(Tensor::from_data(TensorData::new(vec![1.0f32, -3.0], [2]), d));
    b.ffn_in.weight = mat(2, 3, &[1.0, 2.0, 0.0, 0.0, -1.0, 1.0], d);
    b.ffn_out.weight = mat(3, 2, &[1.0, 0.0, 0.0, 1.0, 1.0, 1.0], d);
    b
}

#[test]
fn block_constants_equal_a_hand_computation() {
    let d = device();
    let bb = block_bounds(&tiny_block(&d), 2, 0.0, 1.0);
    // Heads: q⁰ = (1, 0), q¹ = (0, 2); k⁰ = (0.5, 0), k¹ = (0, 1); v⁰ = (1, 2), v¹ = (−1, 0.5).
    // ‖W_Q^h‖ = 1, 2; ‖W_K^h‖ = 0.5, 1; ‖W_V^h‖ = 3, 1.5; ‖W_O‖∞ = max(2, 2.5) = 2.5.
    // Paper, L/(2√D_h) = 1: L_z = 2.5 (3·1·0.5 + 1.5·2·1) = 11.25; L_p = 2.5 (3 + 1.5 + 1.5 + 3) = 22.5.
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-5 * b.abs().max(1.0);
    assert!(close(scalar(&bb.mha_z_paper), 11.25), "{}", scalar(&bb.mha_z_paper));
    assert!(close(scalar(&bb.mha_p_paper), 22.5), "{}", scalar(&bb.mha_p_paper));
    // Sound: ‖M⁰‖₁ = 0.5, ‖M¹‖₁ = 2; a = (1.5, 3), b = (4.5, 4.5); W_O rows (1, 2), (−1, 0.5):
    // L_z = max(1.5 + 3, 3 + 1.5) = 4.5; L_p = max(4.5 + 4.5, 9 + 2.25) = 11.25.
    assert!(close(scalar(&bb.mha_z_sound), 4.5), "{}", scalar(&bb.mha_z_sound));
    assert!(close(scalar(&bb.mha_p_sound), 11.25), "{}", scalar(&bb.mha_p_sound));
    // LayerNorm ‖c‖∞ = 3: paper 3/0.1 = 30; sound 3 h(t*)/√0.1 with a = 1, b = (1 + √2)/2.
    let (a, b) = (1.0f64, (1.0 + 2f64.sqrt()) / 2.0);
    let t = (2.0 * b - a) / (3.0 * b);
    let ln_sound = 3.0 * (1.0 - t).sqrt() * (a + b * t) / 0.1f64.sqrt();
    assert!(close(scalar(&bb.ln_paper), 30.0));
    assert!(close(scalar(&bb.ln_sound), ln_sound), "{} vs {ln_sound}", scalar(&bb.ln_sound));
    // FFN: ‖W₁‖∞ = 3, ‖W₂‖∞ = 2: α₂ + 6 = 6.5.
    assert!(close(scalar(&bb.ffn), 6.5));
    assert!(close(scalar(&bb.a_paper), 6.5 * 30.0 * 11.75));
    assert!(close(scalar(&bb.b_paper), 6.5 * 30.0 * 22.5));
    assert!(close(scalar(&bb.a_sound), 6.5 * ln_sound * 5.0));
    assert!(close(scalar(&bb.b_sound), 6.5 * ln_sound * 11.25));
}

pub(super) fn rand_block(d: &Device, dm: usize, heads: usize, gain: f32, seed: u64) -> DissBlock {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut m = |r: usize, c: usize| {
        let v: Vec<f32> = (0..r * c).map(|_| rng.random_range(-gain..gain)).collect();
        mat(r, c, &v, d)
    };
    let mut b = DissBlockConfig::new(dm, heads, 2 * dm, 0.1, 0.5, 0.5).init(d);
    b.query.weight = m(dm, dm);
    b.key.weight = m(dm, dm);
    b.value.weight = m(dm, dm);
    b.output.weight = m(dm, dm);
    b.ffn_in.weight = m(dm, 2 * dm);
    b.ffn_out.weight = m(2 * dm, dm);
    let g: Vec<f32> = (0..dm).map(|_| rng.random_range(-2.0f32..2.0)).collect();
    b.norm.gamma = Param::from_tensor(Tensor::from_data(TensorData::new(g, [dm]), d));
    b
}

fn max_abs_diff(a: Tensor<3>, b: Tensor<3>) -> Vec<f64> {
    let [n, l, w] = a.dims();
    let diff: Vec<f32> = (a - b).abs().reshape([n, l * w]).max_dim(1).into_data().iter::<f32>().collect();
    diff.into_iter().map(|v| v as f64).collect()
}

/// Random pairs (uniform, ±1 extremes, nearly constant rows), perturbing z, p or both.
pub(super) fn pairs(n: usize, l: usize, dm: usize, seed: u64, d: &Device) -> [Tensor<3>; 4] {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let per = l * dm;
    let mut v = [vec![0f32; n * per], vec![0f32; n * per], vec![0f32; n * per], vec![0f32; n * per]];
    for k in 0..n {
        let kind = k % 4;
        let which = (k / 4) % 3;
        let r = [1e-3f32, 1e-2, 0.1, 0.5, 2.0][(k / 12) % 5];
        for row in 0..l {
            let c = rng.random_range(-0.9f32..0.9);
            for j in 0..dm {
                let i = k * per + row * dm + j;
                let mut draw = || match kind {
                    0 => rng.random_range(-1f32..1.0),
                    1 => if rng.random_bool(0.5) { 1.0 } else { -1.0 },
                    _ => c + rng.random_range(-0.02f32..0.02),
                };
                let (z, p) = (draw(), draw());
                let dz = if which != 1 { rng.random_range(-r..r) } else { 0.0 };
                let dp = if which != 0 { rng.random_range(-r..r) } else { 0.0 };
                v[0][i] = z;
                v[1][i] = p;
                v[2][i] = (z + dz).clamp(-1.0, 1.0);
                v[3][i] = (p + dp).clamp(-1.0, 1.0);
            }
        }
    }
    v.map(|x| Tensor::from_data(TensorData::new(x, [n, l, dm]), d))
}

#[test]
fn sampled_pairs_never_exceed_the_sound_block_bound() {
    let d = device();
    let (n, l, dm) = (1200, 3, 4);
    let mut worst = [0f64; 3];
    for (seed, gain) in [(1u64, 0.3f32), (2, 1.0), (3, 3.0)] {
        let block = rand_block(&d, dm, 2, gain, seed);
        let bb = block_bounds(&block, l, 0.0, 1.0);
        let [z1, p1, z2, p2] = pairs(n, l, dm, seed + 10, &d);
        let dz = max_abs_diff(z1.clone(), z2.clone());
        let dp = max_abs_diff(p1.clone(), p2.clone());
        // The whole block against A_δ|δz| + B_δ|δp|.
        let df = max_abs_diff(block.forward(z1.clone(), p1.clone()), block.forward(z2.clone(), p2.clone()));
        // The attention alone against L_MHA,z |δz| + L_MHA,p |δp|.
        let da = max_abs_diff(block.attention(z1.clone(), p1.clone()), block.attention(z2.clone(), p2.clone()));
        // The LayerNorm alone against L_g |δx| (x = z, perturbed to z²).
        let dn = max_abs_diff(block.norm.forward(z1), block.norm.forward(z2));
        let (a, b) = (scalar(&bb.a_sound), scalar(&bb.b_sound));
        let (lz, lp, lg) = (scalar(&bb.mha_z_sound), scalar(&bb.mha_p_sound), scalar(&bb.ln_sound));
        for k in 0..n {
            if dz[k] + dp[k] == 0.0 {
                continue;
            }
            // f32 rounding of the forward: allow 1e-5 absolute.
            let slack = 1e-5;
            assert!(df[k] <= a * dz[k] + b * dp[k] + slack, "block: pair {k}: {} > {}", df[k], a * dz[k] + b * dp[k]);
            assert!(da[k] <= lz * dz[k] + lp * dp[k] + slack, "attention: pair {k}: {} > {}", da[k], lz * dz[k] + lp * dp[k]);
            if dz[k] > 0.0 {
                assert!(dn[k] <= lg * dz[k] + slack, "LayerNorm: pair {k}: {} > {}", dn[k], lg * dz[k]);
                worst[2] = worst[2].max(dn[k] / (lg * dz[k]));
            }
            worst[0] = worst[0].max(df[k] / (a * dz[k] + b * dp[k]));
            worst[1] = worst[1].max(da[k] / (lz * dz[k] + lp * dp[k]));
        }
    }
    // The test must be able to fail: the sampled ratios come within reach of the bounds.
    assert!(worst[1] > 0.05 && worst[2] > 0.1, "pairs too weak to test the bounds: {worst:?}");
}

#[test]
fn the_papers_attention_bound_is_exceeded_by_a_constructed_pair_and_the_sound_one_is_not() {
    // D = 4, one head (D_h = 4), L = 2, every Q, K, V entry w = 1/4, W_O = I: the logits
    // are S_ij = 2w² (Σz_i)(Σp_j) and the values v_j = w Σp_j. With tokens p = ±1 and
    // z = 0 → ε, δS = ±32 w² ε and δH = 128 w³ ε = 2 ε: a gain of 2, where the paper's
    // L_MHA,z = ‖W_O‖ L/(2√D_h) ‖W_V‖‖W_Q‖‖W_K‖ = 1 · 2/4 · 1 = 0.5 and the sound
    // ‖W_V‖ ‖M‖₁/√D_h = 1 · 4/2 = 2 (tight).
    let d = device();
    let w = 0.25f32;
    let mut b = DissBlockConfig::new(4, 1, 4, 0.1, 0.5, 0.5).init(&d);
    b.query.weight = mat(4, 4, &[w; 16], &d);
    b.key.weight = mat(4, 4, &[w; 16], &d);
    b.value.weight = mat(4, 4, &[w; 16], &d);
    let mut eye = [0f32; 16];
    for i in 0..4 {
        eye[i * 5] = 1.0;
    }
    b.output.weight = mat(4, 4, &eye, &d);
    let bb = block_bounds(&b, 2, 0.0, 1.0);
    // p: tokens +1 and −1; z = 0 ± ε (uniform softmax at z = 0).
    let eps = 1e-3f32;
    let p = Tensor::<3>::from_data(TensorData::new(vec![1f32, 1., 1., 1., -1., -1., -1., -1.], [1, 2, 4]), &d);
    let z1 = Tensor::<3>::zeros([1, 2, 4], &d);
    let z2 = Tensor::<3>::full([1, 2, 4], eps, &d);
    let da = max_abs_diff(b.attention(z1, p.clone()), b.attention(z2, p))[0];
    let gain = da / eps as f64;
    let (paper, sound) = (scalar(&bb.mha_z_paper), scalar(&bb.mha_z_sound));
    assert!(gain > 1.5 * paper, "observed {gain}, paper bound {paper}");
    assert!(gain <= sound * (1.0 + 1e-3), "observed {gain}, sound bound {sound}");
}

#[test]
fn layer_norm_gain_is_the_maximum_of_its_row_sum_bound() {
    // A brute-force maximisation of the same expression over t.
    for (dm, eps) in [(2usize, 0.1f64), (16, 0.1), (128, 0.1), (128, 1e-3)] {
        let (a, b) = (2.0 * (1.0 - 1.0 / dm as f64), 0.5 * (1.0 + (dm as f64).sqrt()));
        let brute = (0..100_000).map(|i| i as f64 / 100_000.0).map(|t| (1.0 - t).sqrt() * (a + b * t)).fold(0.0, f64::max);
        let got = layer_norm_gain_sound(dm, eps) * eps.sqrt();
        assert!(got >= brute - 1e-12 && got <= brute + 1e-4, "D = {dm}: {got} vs {brute}");
    }
}

fn random_stabilisable(seed: u64) -> (MatA, MatB, Mat12, Mat4) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let a = MatA::from_fn(|i, j| if i == j { 1.0 } else { 0.0 } + 0.05 * rng.random_range(-1.0..1.0));
    let b = MatB::from_fn(|_, _| rng.random_range(-1.0..1.0));
    let q = Mat12::from_diagonal(&nalgebra::SVector::<f64, 12>::from_fn(|_, _| rng.random_range(0.1..10.0)));
    let r = Mat4::from_diagonal(&nalgebra::Vector4::from_fn(|_, _| rng.random_range(0.1..2.0)));
    (a, b, q, r)
}

#[test]
fn dare_satisfies_its_equation_and_matches_the_converged_riccati_map() {
    for seed in 0..4 {
        let (a, b, q, r) = random_stabilisable(seed);
        let dare = solve_dare(&a, &b, &q, &r, &DareOptions::default()).expect("DARE");
        assert!(dare.residual <= 1e-9, "residual {}", dare.residual);
        // Reference: the Riccati map iterated from Q to convergence.
        let mut x = q;
        for _ in 0..20_000 {
            x = riccati_step(&x, &a, &b, &q, &r).unwrap().0;
        }
        let rel = (x - dare.x).norm() / x.norm();
        assert!(rel <= 1e-9, "seed {seed}: SDA vs iteration {rel}");
    }
}

#[test]
fn dre_step_reproduces_the_scalar_riccati_recursion() {
    // Decoupled: coordinates 0..4 actuated (B = [I; 0]), a = 1.2, m = 2, r = 0.5, q = 1:
    // actuated  m' = a² m r/(r + m) + q = 1.44 · 2 · 0.5/2.5 + 1 = 1.576;
    // the rest  m' = a² m + q = 3.88.
    let a = MatA::identity() * 1.2;
    let mut b = MatB::zeros();
    for i in 0..4 {
        b[(i, i)] = 1.0;
    }
    let (m, k) = riccati_step(&(Mat12::identity() * 2.0), &a, &b, &Mat12::identity(), &(Mat4::identity() * 0.5)).unwrap();
    for i in 0..12 {
        let expected = if i < 4 { 1.576 } else { 3.88 };
        assert!((m[(i, i)] - expected).abs() < 1e-12, "m[{i}] = {}", m[(i, i)]);
    }
    // K = (r + m)⁻¹ m a = 2 · 1.2/2.5 = 0.96 on the actuated coordinates.
    assert!((k[(0, 0)] - 0.96).abs() < 1e-12 && k[(0, 4)] == 0.0);
}

#[test]
fn lemma3_contraction_holds_along_sampled_trajectories() {
    let batch = test_batch(12, 1, false);
    let cfg = MpcConfig::default();
    let (q, p) = cfg.fixed_weights(&crate::quadrotor::QuadrotorParams::default().hover_input());
    let (_, _, x0) = crate::mpc::test_inputs(&batch, 4);
    let flat = |v: &[VecW]| v.iter().flat_map(|s| s.iter().copied()).collect::<Vec<f64>>();
    let (qf, pf) = (flat(&q).repeat(batch.len()), flat(&p).repeat(batch.len()));
    let sols = solve_batch(&batch, &qf, &pf, &x0);
    let mut checked = 0;
    for (sol, r) in sols.iter().zip(&batch.references) {
        let m = mpc_bounds(&batch.model, sol, &q, &p, r, &DareOptions::default()).expect("bounds");
        assert!(m.rho < 1.0 && m.rho > 0.0);
        assert!(m.lemma3 <= m.rho * m.rho * (1.0 + 1e-9), "λ = {} > ρ² = {}", m.lemma3, m.rho * m.rho);
        assert!(m.dare_residual <= 1e-9);
        checked += 1;
    }
    assert_eq!(checked, batch.len());
}

#[test]
fn adam_on_the_regulariser_alone_raises_the_margin() {
    for form in [RegulariserForm::Margin, RegulariserForm::LogSpectral] {
        adam_raises_the_margin(form);
    }
}

fn adam_raises_the_margin(form: RegulariserForm) {
    let d = device().autodiff();
    d.seed(5);
    let net_cfg = NetConfig { d_model: 8, ffn_dim: 8, actor_hidden: vec![16], critic_hidden: vec![16], ..NetConfig::default() };
    let mpc_cfg = MpcConfig::default();
    let mut net = ActorCriticConfig::from_net(&net_cfg, 11, mpc_cfg.horizon).init(&d);
    let cost = CostParameterisation::new(&mpc_cfg, &crate::quadrotor::QuadrotorParams::default());
    let batch = test_batch(6, 1, false);
    let obs = Tensor::<3>::random([6, 11, crate::env::OBS_DIM], burn::tensor::Distribution::Uniform(-1.0, 1.0), &d);
    // MPC constants from one solve at the initial weights (the metric is held constant).
    let (q0, p0) = cost.apply(net.heads(obs.clone()).raw);
    let host = |t: Tensor<3>| t.into_data().iter::<f64>().collect::<Vec<f64>>();
    let (qh, ph) = (host(q0), host(p0));
    let (_, _, x0) = crate::mpc::test_inputs(&batch, 2);
    let sols = solve_batch(&batch, &qh, &ph, &x0);
    let stage = |v: &[f64], b: usize| (0..11).map(|s| VecW::from_fn(|k, _| v[(b * 11 + s) * 16 + k])).collect::<Vec<_>>();
    let mpc: Vec<_> = (0..6)
        .map(|b| mpc_bounds(&batch.model, &sols[b], &stage(&qh, b), &stage(&ph, b), &batch.references[b], &DareOptions::default()).unwrap())
        .collect();
    let cfg = StabilityConfig { coef: 1.0, form, ..StabilityConfig::default() };
    let margin_of = |net: &crate::nets::ActorCritic| {
        let bounds = network_bounds(net, &[1.0; crate::env::OBS_DIM], &cost, 11, 0.0);
        let (q, _) = cost.apply(net.heads(obs.clone()).raw);
        regulariser(&bounds, q, &mpc, &cfg)
    };
    let s_before: f64 = margin_of(&net).1.into_data().iter::<f64>().fold(f64::INFINITY, f64::min);
    assert!(s_before < 0.0, "the initial network must violate the condition (s = {s_before})");
    let mut optim = burn::optim::AdamConfig::new().init();
    for _ in 0..20 {
        let (loss, _) = margin_of(&net);
        let grads = burn::optim::GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(1e-2, net, grads);
    }
    let s_after: f64 = margin_of(&net).1.into_data().iter::<f64>().fold(f64::INFINITY, f64::min);
    assert!(s_after > s_before && s_after.is_finite(), "{form:?}: margin {s_before} -> {s_after}");
    // It moved by more than rounding: the regulariser actually changed the weights.
    assert!((s_after - s_before).abs() > 1e-3 * s_before.abs(), "margin {s_before} -> {s_after}");
}

#[test]
fn parameter_counts_are_pinned() {
    let d = device();
    d.seed(0);
    let stac = ActorCriticConfig::from_net(&NetConfig::default(), 11, 10).init(&d);
    let acmpc = ActorCriticConfig::from_net(&NetConfig { variant: Variant::Memoryless, ..NetConfig::default() }, 11, 10).init(&d);
    // Γ 17·128 + 128; e_pos 11·128; Q, K, V 3·128²; W_O 128² + 128; LN 2·128;
    // FFN 2(128² + 128); actor 128·256 + 256 + 256² + 256 + 256·352 + 352;
    // critic 128·256 + 256 + 256² + 256 + 257; log-std 4.
    let gamma = 17 * 128 + 128;
    let block = 3 * 128 * 128 + 128 * 128 + 128 + 2 * 128 + 2 * (128 * 128 + 128);
    let actor = 128 * 256 + 256 + 256 * 256 + 256 + 256 * 352 + 352;
    let critic = 128 * 256 + 256 + 256 * 256 + 256 + 256 + 1;
    assert_eq!(stac.num_params(), gamma + 11 * 128 + block + actor + critic + 4);
    assert_eq!(stac.num_params(), 391_013);
    assert_eq!(acmpc.num_params(), gamma + actor + critic + 4);
    assert_eq!(acmpc.num_params(), 290_661);
}

#[test]
fn feature_bound_scales_each_input_by_its_gain() {
    let d = device();
    let mut mlp = crate::nets::MlpConfig::new(vec![2, 2, 1]).init(&d);
    mlp.layers[0].weight = mat(2, 2, &[1.0, 2.0, 3.0, 4.0], &d);
    mlp.layers[1].weight = mat(2, 1, &[0.5, -1.0], &d);
    // diag(2, 0) W₁ = [[2, 4], [0, 0]]: ∞-norm 4; ‖W₂‖∞ = 1.5.
    assert_eq!(scalar(&super::bounds::mlp_lipschitz_input_scaled(&mlp, &[2.0, 0.0])), 6.0);
    // Without obstacles the obstacle fields and the radius carry no state dependence.
    let g = crate::nets::policy::observation_gains(None, false);
    assert_eq!(&g[..13], &[1.0; 13]);
    assert_eq!(&g[13..], &[0.0; 4]);
    assert_eq!(&crate::nets::policy::observation_gains(None, true)[13..], &[1.0, 1.0, 1.0, 0.0]);
}

/// The certificate needs the solver's linearisation: a lean solution (one Riccati iteration
/// solved for gradients keeps none) is refused with the call that rebuilds it, and the
/// rebuilt solution gives bounds.
#[test]
fn mpc_bounds_refuses_a_lean_solution_and_names_the_rebuild() {
    use crate::mpc::{is_lean, solve_batch_for_gradients, with_linearisation};
    let batch = test_batch(6, 1, false);
    let (q, p, x0) = crate::mpc::test_inputs(&batch, 4);
    let t = batch.horizon;
    let sols = solve_batch_for_gradients(&batch, &q, &p, &x0);
    let stage = |v: &[f64], b: usize| (0..=t).map(|s| VecW::from_fn(|k, _| v[(b * (t + 1) + s) * 16 + k])).collect::<Vec<_>>();
    let b = sols.iter().position(is_lean).expect("a lean solution in the batch");
    let err = mpc_bounds(&batch.model, &sols[b], &stage(&q, b), &stage(&p, b), &batch.references[b], &DareOptions::default()).unwrap_err();
    assert!(err.to_string().contains("with_linearisation"), "{err}");
    let full = with_linearisation(&batch, b, &sols[b], &q, &p);
    mpc_bounds(&batch.model, &full, &stage(&q, b), &stage(&p, b), &batch.references[b], &DareOptions::default()).expect("bounds of the rebuilt solution");
}
