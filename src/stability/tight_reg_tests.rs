//! Tests of the tight regulariser ([`super::tight_reg`]): its network gain against an
//! independent oracle (exact singular values from an SVD, in f64), its gradient against
//! finite differences of that oracle, and Adam on it alone lowering the certified gain.

use burn::module::Param;
use burn::tensor::{Device, Tensor, TensorData};
use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The raw observation's state gain the network constants are taken with (any positive value
/// does for these tests; √2 is the zero-tilt one).
const GAIN: f64 = std::f64::consts::SQRT_2;

use super::tight::{MpcTight, host_matrix, network_tight};
use super::tight_reg::*;
use crate::device::{DeviceChoice, init_device};
use crate::env::OBS_DIM;
use crate::nets::{ActorCritic, ActorCriticConfig, NetConfig, Variant};

fn device() -> Device {
    init_device(DeviceChoice::Ndarray).unwrap().autodiff()
}

fn small_net(variant: Variant, seed: u64) -> ActorCritic {
    let cfg = NetConfig { variant, d_model: 8, ffn_dim: 12, actor_hidden: vec![16], critic_hidden: vec![16], actor_out_gain: 1.0, ..NetConfig::default() };
    let mut net = ActorCriticConfig::from_net(&cfg, 5, 2).init_seeded(&device(), seed);
    // Orthogonal initialisation makes every singular value of a layer equal (σ_max is not
    // differentiable there); roughen the matrices the tests differentiate.
    let last = if variant == Variant::Memoryless { 2 } else { 5 };
    for which in 0..last {
        let dir = host_random(weight(&net, which).dims(), seed * 10 + which as u64);
        net = perturb(&net, which, &dir, 0.3);
    }
    net
}

/// A uniform [−1, 1] matrix from a seeded host stream.
fn host_random(dims: [usize; 2], seed: u64) -> Tensor<2> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f32> = (0..dims[0] * dims[1]).map(|_| rng.random_range(-1.0..1.0)).collect();
    Tensor::<2>::from_data(TensorData::new(v, dims), &device())
}

fn gains() -> Vec<f32> {
    (0..OBS_DIM).map(|i| 0.5 + 0.1 * i as f32).collect()
}

fn sigma_exact(w: &DMatrix<f64>) -> f64 {
    w.singular_values().max()
}

/// The oracle: log(L_Ψ (A_δ + B_δ) L_Γ) with every σ from an SVD (written from the
/// module doc of `tight.rs`, item 3, not from the code under test).
fn oracle_log_gain(net: &ActorCritic, g: &[f32]) -> f64 {
    let mlp = |m: &crate::nets::Mlp, gain: Option<&[f32]>| -> f64 {
        m.layers
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let mut w = host_matrix(l.weight.val());
                if let (0, Some(g)) = (i, gain) {
                    for (r, gr) in g.iter().enumerate().take(w.nrows()) {
                        w.row_mut(r).scale_mut(*gr as f64);
                    }
                }
                sigma_exact(&w).ln()
            })
            .sum()
    };
    let mut total = 2f64.sqrt().ln() + mlp(&net.features, Some(g)) + mlp(&net.actor, None);
    if let Some(b) = &net.block {
        let d = b.d_model();
        let dh = d / b.heads;
        let r2 = d as f64 / (dh as f64).sqrt(); // R² / √D_h with R = √D
        let (wq, wk, wv) = (host_matrix(b.query.weight.val()), host_matrix(b.key.weight.val()), host_matrix(b.value.weight.val()));
        let (mut a2, mut b2) = (0.0, 0.0);
        for h in 0..b.heads {
            let (q, k, v) = (wq.columns(h * dh, dh), wk.columns(h * dh, dh), wv.columns(h * dh, dh));
            let sm = sigma_exact(&(q * k.transpose()));
            let sv = sigma_exact(&v.into_owned());
            a2 += (sv * sm * r2).powi(2);
            b2 += (sv * (1.0 + sm * r2)).powi(2);
        }
        let so = sigma_exact(&host_matrix(b.output.weight.val()));
        let c: Vec<f64> = b.norm.gamma.val().into_data().iter::<f64>().collect();
        let ln = c.iter().fold(0.0f64, |m, x| m.max(x.abs())) / b.ln_epsilon.sqrt();
        let ffn = b.alpha2 + sigma_exact(&host_matrix(b.ffn_in.weight.val())) * sigma_exact(&host_matrix(b.ffn_out.weight.val()));
        total += ffn.ln() + ln.ln() + (b.alpha1 + so * (a2.sqrt() + b2.sqrt())).ln();
    }
    total
}

fn value(t: Tensor<1>) -> f64 {
    t.into_data().iter::<f64>().next().unwrap()
}

#[test]
fn network_gain_matches_the_svd_oracle_and_stays_below_the_certified_bracket() {
    for (variant, seed) in [(Variant::Transformer, 1), (Variant::Transformer, 2), (Variant::Memoryless, 3)] {
        let net = small_net(variant, seed);
        let g = gains();
        let got = value(log_network_gain(&net, &g, GAIN, &mut PairCache::default()));
        let oracle = oracle_log_gain(&net, &g);
        assert!((got - oracle).abs() < 2e-3, "{variant:?}: log L_N {got} vs SVD oracle {oracle}");
        // The certificate's value uses certified upper ends of every σ: never below.
        let t = network_tight(&net, &g, GAIN);
        let (a, b) = t.a_b();
        let certified = (t.l_psi * (a + b) * t.l_gamma).ln();
        assert!(certified >= oracle - 1e-9, "{variant:?}: certified {certified} below the exact {oracle}");
    }
}

#[test]
fn warm_started_pairs_give_the_same_gain() {
    let net = small_net(Variant::Transformer, 4);
    let g = gains();
    let mut cache = PairCache::default();
    let cold = value(log_network_gain(&net, &g, GAIN, &mut cache));
    let warm = value(log_network_gain(&net, &g, GAIN, &mut cache));
    assert!((cold - warm).abs() < 1e-5, "cold {cold} vs warm {warm}");
}

/// Adds h·dir to one weight matrix of the net, picked by `which`.
fn perturb(net: &ActorCritic, which: usize, dir: &Tensor<2>, h: f64) -> ActorCritic {
    let mut n = net.clone();
    let bump = |w: &Param<Tensor<2>>| Param::from_tensor((w.val() + dir.clone() * h).detach().require_grad());
    match which {
        0 => n.features.layers[0].weight = bump(&n.features.layers[0].weight),
        1 => n.actor.layers[1].weight = bump(&n.actor.layers[1].weight),
        2 => {
            let b = n.block.as_mut().unwrap();
            b.query.weight = bump(&b.query.weight);
        }
        3 => {
            let b = n.block.as_mut().unwrap();
            b.value.weight = bump(&b.value.weight);
        }
        4 => {
            let b = n.block.as_mut().unwrap();
            b.ffn_in.weight = bump(&b.ffn_in.weight);
        }
        _ => unreachable!(),
    }
    n
}

fn weight(net: &ActorCritic, which: usize) -> Tensor<2> {
    match which {
        0 => net.features.layers[0].weight.val(),
        1 => net.actor.layers[1].weight.val(),
        2 => net.block.as_ref().unwrap().query.weight.val(),
        3 => net.block.as_ref().unwrap().value.weight.val(),
        _ => net.block.as_ref().unwrap().ffn_in.weight.val(),
    }
}

#[test]
fn network_gain_gradient_matches_finite_differences_of_the_oracle() {
    let net = small_net(Variant::Transformer, 5);
    let g = gains();
    let grads = log_network_gain(&net, &g, GAIN, &mut PairCache::default()).backward();
    for which in 0..5 {
        let w = weight(&net, which);
        let dir = host_random(w.dims(), 77 + which as u64);
        let grad = w.grad(&grads).expect("every weight in L_N has a gradient");
        let analytic = value((grad * dir.clone().inner()).sum());
        let h = 1e-3;
        let fd = (oracle_log_gain(&perturb(&net, which, &dir, h), &g) - oracle_log_gain(&perturb(&net, which, &dir, -h), &g)) / (2.0 * h);
        assert!(fd.abs() > 1e-2, "matrix {which}: the direction must change the gain (fd {fd})");
        assert!((analytic - fd).abs() <= 0.02 * fd.abs() + 1e-3, "matrix {which}: gradient {analytic} vs finite differences {fd}");
    }
}

fn mpc_sample(rho: f64, s_y: f64) -> MpcTight {
    MpcTight { rho, s_y, s_y_inf_lower: s_y, s_y_inf_upper: s_y, m_min: 0.25 }
}

#[test]
fn the_regulariser_is_the_hinge_on_the_log_ratio_and_its_margins_are_the_static_ones() {
    let net = small_net(Variant::Transformer, 6);
    let g = gains();
    let log_gain = value(log_network_gain(&net, &g, GAIN, &mut PairCache::default()));
    let l_n = log_gain.exp();
    // One sample certified (γ < 1 − ρ), one not: only the second contributes.
    let ok = mpc_sample(0.5, 0.25 * 0.5 * 0.5 / l_n); // γ = S_Y L_N / √λ_min = 0.125
    let bad = mpc_sample(0.99, 10.0 / l_n); // γ = 20, 1 − ρ = 0.01
    let (loss, s) = tight_regulariser(log_network_gain(&net, &g, GAIN, &mut PairCache::default()), &[ok, bad], 0.1, 1.0).unwrap();
    let expect = 0.1 * (20.0f64 / 0.01).ln() / 2.0;
    assert!((value(loss) - expect).abs() < 1e-4 * expect, "loss {expect} expected");
    assert!((s[0] - 0.375).abs() < 1e-4 && (s[1] - (0.01 - 20.0)).abs() < 1e-3, "margins {s:?}");
    // ρ ≥ 1 stays finite; a non-finite sample is skipped; none left gives None.
    // With r* = 0.1 the certified sample (r = 0.25) contributes too: log(0.25/0.1).
    let (loss, _) = tight_regulariser(log_network_gain(&net, &g, GAIN, &mut PairCache::default()), &[ok, bad], 0.1, 0.1).unwrap();
    let expect = 0.1 * ((0.25f64 / 0.1).ln() + (2000.0f64 / 0.1).ln()) / 2.0;
    assert!((value(loss) - expect).abs() < 1e-4 * expect, "loss {expect} expected with r* = 0.1");
    let stuck = tight_regulariser(log_network_gain(&net, &g, GAIN, &mut PairCache::default()), &[mpc_sample(1.0, 1.0)], 1.0, 1.0).unwrap();
    let stuck = value(stuck.0);
    assert!(stuck.is_finite() && stuck > 20.0, "ρ = 1: {stuck}");
    assert!(tight_regulariser(log_network_gain(&net, &g, GAIN, &mut PairCache::default()), &[mpc_sample(0.5, f64::NAN)], 1.0, 1.0).is_none());
    // A budget r* > 1 (orders short ≤ log10 r*): the bad sample (γ/(1 − ρ) = 2000) is
    // inside a budget of 1e4 and pays nothing; over a budget of 100 it pays log(2000/100).
    let (loss, _) = tight_regulariser(log_network_gain(&net, &g, GAIN, &mut PairCache::default()), &[ok, bad], 0.1, 1e4).unwrap();
    let inside = value(loss);
    assert!(inside.abs() < 1e-9, "inside the budget: {inside}");
    let (loss, _) = tight_regulariser(log_network_gain(&net, &g, GAIN, &mut PairCache::default()), &[ok, bad], 0.1, 100.0).unwrap();
    let expect = 0.1 * (2000.0f64 / 100.0).ln() / 2.0;
    assert!((value(loss) - expect).abs() < 1e-4 * expect, "loss {expect} expected with a budget of 100");
    // The preset takes budgets up to 1e12 and refuses beyond, naming the field.
    let mut stab = crate::stability::StabilityConfig { ratio_target: 1e6, ..Default::default() };
    assert!(stab.validate().is_ok());
    stab.ratio_target = 1e13;
    assert!(stab.validate().unwrap_err().to_string().contains("ratio_target"));
}

#[test]
fn adam_on_the_tight_regulariser_alone_lowers_the_certified_gain() {
    let mut net = small_net(Variant::Transformer, 7);
    let g = gains();
    let certified = |n: &ActorCritic| {
        let t = network_tight(n, &g, GAIN);
        let (a, b) = t.a_b();
        (t.l_psi * (a + b) * t.l_gamma).ln()
    };
    let before = certified(&net);
    let mpc = [mpc_sample(0.99, 1.0)];
    let mut optim = burn::optim::AdamConfig::new().init();
    let mut cache = PairCache::default();
    for _ in 0..30 {
        let (loss, _) = tight_regulariser(log_network_gain(&net, &g, GAIN, &mut cache), &mpc, 1.0, 1.0).unwrap();
        let grads = burn::optim::GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(1e-2, net, grads);
    }
    let after = certified(&net);
    // The certificate's own (upper-bracket) gain fell: by more than a tenth of an order.
    assert!(after < before - 0.1 * std::f64::consts::LN_10, "certified log L_N {before} -> {after}");
}

/// The cold start (Lanczos) finds σ_max and its pair to SVD accuracy: random matrices of
/// the network's shapes, one with its top two singular values 1e-6 apart, one rank-1, one
/// orthogonal (all singular values equal).
#[test]
fn the_cold_start_agrees_with_an_svd() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut random = |r: usize, c: usize| DMatrix::<f64>::from_fn(r, c, |_, _| rng.random::<f64>() - 0.5);
    let near = {
        let svd = random(40, 30).svd(true, true);
        let mut s = svd.singular_values.clone();
        s[0] = 3.0;
        s[1] = 3.0 - 3e-6;
        svd.u.unwrap() * DMatrix::from_diagonal(&s) * svd.v_t.unwrap()
    };
    let rank1 = random(20, 1) * random(1, 50);
    let orthogonal = random(64, 64).qr().q();
    for (name, w) in [("256x352", random(256, 352)), ("128x17", random(128, 17)), ("17x128", random(17, 128)), ("near-degenerate", near), ("rank-1", rank1), ("orthogonal", orthogonal)] {
        let exact = sigma_exact(&w);
        let (u, v) = top_pair(&w, None, WARM_ITERATIONS);
        let got = u.dot(&(&w * &v));
        assert!((got - exact).abs() <= 1e-12 * exact, "{name}: σ {got} vs SVD {exact}");
        assert!(((&w * &v) - &u * exact).norm() <= 1e-5 * exact, "{name}: W v ≠ σ u");
    }
}
