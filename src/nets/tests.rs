use super::*;
use burn::tensor::TensorData;
use crate::mpc::MpcConfig;
use crate::device::{DeviceChoice, init_device};

fn device() -> Device {
    init_device(DeviceChoice::Ndarray).unwrap()
}

#[test]
fn builds_and_runs_both_variants() {
    let d = device();
    d.seed(1);
    for variant in [Variant::Transformer, Variant::Memoryless] {
        let cfg = NetConfig { variant, ..NetConfig::default() };
        let net = ActorCriticConfig::from_net(&cfg, 11, 10).init(&d);
        let obs = Tensor::<3>::random([3, 11, OBS_DIM], burn::tensor::Distribution::Uniform(-1.0, 1.0), &d);
        let h = net.heads(obs);
        assert_eq!(h.raw.dims(), [3, 11, 32]);
        assert_eq!(h.value.dims(), [3]);
        assert_eq!(h.token.dims(), [3, 128]);
    }
}

/// The reassociated last-token block equals the last row of the full block, in value and
/// in the gradients of every weight and of both inputs (1, 2 and 4 heads: the head layout
/// of the weights' columns matters from 2 on).
#[test]
fn last_token_shortcut_equals_the_full_block() {
    let d = device().autodiff();
    d.seed(2);
    let flat = |t: Tensor<2>| t.into_data().iter::<f32>().collect::<Vec<f32>>();
    let close = |what: &str, a: &[f32], b: &[f32]| {
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let diff = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(scale > 0.0 && diff <= 1e-5 * scale.max(1.0), "{what}: max difference {diff} (scale {scale})");
    };
    for heads in [1, 2, 4] {
        let block = DissBlockConfig::new(16, heads, 16, 0.1, 0.5, 0.5).init(&d);
        let z = Tensor::<3>::random([3, 5, 16], burn::tensor::Distribution::Uniform(-1.0, 1.0), &d).require_grad();
        let p = Tensor::<3>::random([3, 5, 16], burn::tensor::Distribution::Uniform(-1.0, 1.0), &d).require_grad();
        let weights = Tensor::<2>::random([3, 16], burn::tensor::Distribution::Uniform(-1.0, 1.0), &d);
        let full = block.forward(z.clone(), p.clone()).slice([0..3, 4..5, 0..16]).reshape([3, 16]);
        let last = block.forward_last(z.clone(), p.clone());
        close(&format!("{heads} heads, value"), &flat(last.clone()), &flat(full.clone()));
        let g_full = (full * weights.clone()).sum().backward();
        let g_last = (last * weights).sum().backward();
        let grad2 = |g: &burn::tensor::Gradients, w: &Param<Tensor<2>>| flat(w.val().grad(g).unwrap());
        for (name, w) in [("W_Q", &block.query.weight), ("W_K", &block.key.weight), ("W_V", &block.value.weight), ("W_O", &block.output.weight), ("W_1", &block.ffn_in.weight)] {
            close(&format!("{heads} heads, ∂/∂{name}"), &grad2(&g_last, w), &grad2(&g_full, w));
        }
        let grad3 = |g: &burn::tensor::Gradients, x: &Tensor<3>| flat(x.grad(g).unwrap().reshape([15, 16]));
        close(&format!("{heads} heads, ∂/∂p"), &grad3(&g_last, &p), &grad3(&g_full, &p));
        close(&format!("{heads} heads, ∂/∂z"), &grad3(&g_last, &z), &grad3(&g_full, &z));
    }
}

#[test]
fn tensor_parameterisation_equals_the_host_one() {
    use crate::mpc::VecW;
    let d = device();
    let cfg = MpcConfig::default();
    let cost = CostParameterisation::new(&cfg, &crate::quadrotor::QuadrotorParams::default());
    let s = cfg.horizon + 1;
    let raw: Vec<f32> = (0..s * 32).map(|k| ((k * 37 % 101) as f32 / 25.0) - 2.0).collect();
    let (q, p) = cost.apply(Tensor::<3>::from_data(TensorData::new(raw.clone(), [1, s, 32]), &d));
    let (q, p): (Vec<f32>, Vec<f32>) = (q.into_data().iter::<f32>().collect(), p.into_data().iter::<f32>().collect());
    let stage = |off: usize| (0..s).map(|i| VecW::from_fn(|k, _| raw[i * 32 + off + k] as f64)).collect::<Vec<_>>();
    let (hq, hp) = cfg.parameterise(&stage(0), &stage(16), &crate::quadrotor::QuadrotorParams::default().hover_input());
    for i in 0..s {
        for k in 0..16 {
            let (a, b) = (q[i * 16 + k] as f64, hq[i][k]);
            assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "Q[{i}][{k}]: {a} vs {b}");
            assert!((p[i * 16 + k] as f64 - hp[i][k]).abs() <= 1e-5, "P[{i}][{k}]");
        }
    }
}

/// The target-offset form: tensor = host, the offsets are δ exactly, its gradient
/// matches central finite differences of the host parameterisation, and the L_Ψ bound of
/// the actor followed by it holds on random token pairs (and is not vacuous).
#[test]
fn target_offset_parameterisation_moves_targets_by_delta_with_exact_gradients_and_a_sound_bound() {
    use crate::mpc::PForm;
    use crate::mpc::VecW;
    let d = device();
    let cfg = MpcConfig { p_form: PForm::TargetOffset, ..MpcConfig::default() };
    let cost = CostParameterisation::new(&cfg, &crate::quadrotor::QuadrotorParams::default());
    let s = cfg.horizon + 1;
    let raw: Vec<f32> = (0..s * 32).map(|k| ((k * 37 % 101) as f32 / 25.0) - 2.0).collect();
    let stage = |r: &[f32], off: usize| (0..s).map(|i| VecW::from_fn(|k, _| r[i * 32 + off + k] as f64)).collect::<Vec<_>>();
    // Tensor = host.
    let (q, p) = cost.apply(Tensor::<3>::from_data(TensorData::new(raw.clone(), [1, s, 32]), &d));
    let (q, p): (Vec<f32>, Vec<f32>) = (q.into_data().iter::<f32>().collect(), p.into_data().iter::<f32>().collect());
    let (hq, hp) = cfg.parameterise(&stage(&raw, 0), &stage(&raw, 16), &crate::quadrotor::QuadrotorParams::default().hover_input());
    for i in 0..s {
        for k in 0..16 {
            assert!((q[i * 16 + k] as f64 - hq[i][k]).abs() <= 1e-5 * hq[i][k].abs().max(1.0), "Q[{i}][{k}]");
            assert!((p[i * 16 + k] as f64 - hp[i][k]).abs() <= 1e-5 * hp[i][k].abs().max(1.0), "P[{i}][{k}]");
            // The stage's unconstrained minimiser ω* = −½ Q⁻¹ P is the offset δ.
            let delta = cfg.target_offset_max[k] * (raw[i * 32 + 16 + k] as f64).tanh();
            let omega = -0.5 * hp[i][k] / hq[i][k];
            assert!((omega - delta).abs() <= 1e-12 * (1.0 + delta.abs()), "ω*[{i}][{k}] = {omega}, δ = {delta}");
        }
    }
    map_gradient_and_bound(&cfg, &cost, &raw, "target-offset");
}

/// The map's gradient through autodiff against central differences of the host
/// parameterisation, and the L_Ψ bound of an actor followed by the map on random token
/// pairs (holds, and is not vacuous).
fn map_gradient_and_bound(cfg: &MpcConfig, cost: &CostParameterisation, raw: &[f32], label: &str) {
    use crate::mpc::VecW;
    let d = device();
    let s = cfg.horizon + 1;
    // Gradient of L = Σ a·Q + b·P through autodiff against central differences (f64 host).
    let ad = d.clone().autodiff();
    let a: Vec<f64> = (0..s * 16).map(|k| ((k % 7) as f64 - 3.0) * 1e-3).collect();
    let b: Vec<f64> = (0..s * 16).map(|k| ((k % 5) as f64 - 2.0) * 1e-2).collect();
    let leaf = Tensor::<3>::from_data(TensorData::new(raw.to_vec(), [1, s, 32]), &ad).require_grad();
    let (tq, tp) = cost.apply(leaf.clone());
    let w = |v: &[f64]| Tensor::<3>::from_data(TensorData::new(v.iter().map(|x| *x as f32).collect::<Vec<_>>(), [1, s, 16]), &ad);
    let loss = (tq * w(&a)).sum() + (tp * w(&b)).sum();
    let grads = loss.backward();
    let g: Vec<f32> = leaf.grad(&grads).expect("raw gradient").into_data().iter::<f32>().collect();
    let host_loss = |r: &[f64]| {
        let st = |off: usize| (0..s).map(|i| VecW::from_fn(|k, _| r[i * 32 + off + k])).collect::<Vec<_>>();
        let (q, p) = cfg.parameterise(&st(0), &st(16), &crate::quadrotor::QuadrotorParams::default().hover_input());
        (0..s).flat_map(|i| (0..16).map(move |k| (i, k))).map(|(i, k)| a[i * 16 + k] * q[i][k] + b[i * 16 + k] * p[i][k]).sum::<f64>()
    };
    let r64: Vec<f64> = raw.iter().map(|v| *v as f64).collect();
    let gmax = g.iter().fold(0f32, |m, v| m.max(v.abs())) as f64;
    for j in 0..s * 32 {
        let h = 1e-5;
        let (mut up, mut dn) = (r64.clone(), r64.clone());
        up[j] += h;
        dn[j] -= h;
        let fd = (host_loss(&up) - host_loss(&dn)) / (2.0 * h);
        assert!((g[j] as f64 - fd).abs() <= 1e-4 * gmax, "∂L/∂raw[{j}]: autodiff {} vs FD {fd}", g[j]);
    }
    // L_Ψ: |Δ(Q, P)|∞ ≤ L_Ψ |Δtoken|∞ for an actor with tanh hidden layers.
    d.seed(4);
    let net = ActorCriticConfig::from_net(&NetConfig { d_model: 16, ffn_dim: 16, actor_hidden: vec![24], critic_hidden: vec![8], actor_out_gain: 1.0, ..NetConfig::default() }, 11, cfg.horizon)
        .init(&d);
    let bound = crate::stability::bounds::scalar(&crate::stability::bounds::actor_lipschitz(&net.actor, &cost));
    assert!(bound.is_finite() && bound > 0.0, "{bound}");
    let qp = |t: Tensor<2>| {
        let (q, p) = cost.apply(net.actor.forward(t).reshape([1, s, 32]));
        let q: Vec<f32> = q.into_data().iter::<f32>().collect();
        let p: Vec<f32> = p.into_data().iter::<f32>().collect();
        [q, p].concat()
    };
    let mut worst = 0f64;
    for k in 0..200 {
        let z = Tensor::<2>::random([1, 16], burn::tensor::Distribution::Uniform(-3.0, 3.0), &d);
        let dz = Tensor::<2>::random([1, 16], burn::tensor::Distribution::Uniform(-1.0, 1.0), &d).mul_scalar(10f32.powi(-(k % 4) as i32));
        let dn = dz.clone().abs().max().into_data().iter::<f32>().next().unwrap() as f64;
        let (y0, y1) = (qp(z.clone()), qp(z + dz));
        let dy = y0.iter().zip(&y1).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max) as f64;
        worst = worst.max(dy / dn);
    }
    eprintln!("{label} L_Ψ: observed {worst:.3e}, bound {bound:.3e}");
    assert!(worst <= bound, "{label}: observed gain {worst} exceeds the bound {bound}");
    assert!(worst > 1e-3 * bound, "{label}: bound {bound} vacuous against observed {worst}");
}

/// The authors' maps (SeaingAnt/stac-mpc): tensor = host; raw = 0 gives ½(100·½ + 0.25)
/// on the states, ½(50 + 0.01) on the inputs, P = 0 on the states and R_a u_h on the
/// inputs; their stage cost ½(Q_a e² + R_a u²) + P_aᵀ[e; u] (absolute u) equals this MPC's
/// ωᵀQω + Pᵀω (ω_u = u − u_h) up to a constant; exact gradients and a sound L_Ψ.
#[test]
fn authors_map_is_their_cost_in_this_mpcs_decision_with_exact_gradients_and_a_sound_bound() {
    use crate::mpc::{CostMap, authors};
    use crate::mpc::VecW;
    let d = device();
    let params = crate::quadrotor::QuadrotorParams::default();
    let u_h = params.hover_input();
    let cfg = MpcConfig { cost_map: CostMap::Authors, ..MpcConfig::default() };
    let cost = CostParameterisation::new(&cfg, &params);
    let s = cfg.horizon + 1;
    let raw: Vec<f32> = (0..s * 32).map(|k| ((k * 37 % 101) as f32 / 25.0) - 2.0).collect();
    let stage = |r: &[f32], off: usize| (0..s).map(|i| VecW::from_fn(|k, _| r[i * 32 + off + k] as f64)).collect::<Vec<_>>();
    let (q, p) = cost.apply(Tensor::<3>::from_data(TensorData::new(raw.clone(), [1, s, 32]), &d));
    let (q, p): (Vec<f32>, Vec<f32>) = (q.into_data().iter::<f32>().collect(), p.into_data().iter::<f32>().collect());
    let (hq, hp) = cfg.parameterise(&stage(&raw, 0), &stage(&raw, 16), &u_h);
    for i in 0..s {
        for k in 0..16 {
            assert!((q[i * 16 + k] as f64 - hq[i][k]).abs() <= 1e-5 * hq[i][k].abs().max(1.0), "Q[{i}][{k}]");
            assert!((p[i * 16 + k] as f64 - hp[i][k]).abs() <= 1e-5 * hp[i][k].abs().max(1.0), "P[{i}][{k}]");
        }
    }
    // raw = 0: their initial MPC.
    let (q0, p0) = cfg.fixed_weights(&u_h);
    for k in 0..16 {
        let floor = if k < 12 { authors::STATE_FLOOR } else { authors::INPUT_FLOOR };
        assert!((q0[0][k] - 0.5 * (50.0 + floor)).abs() < 1e-12, "Q0[{k}] = {}", q0[0][k]);
        let want_p = if k < 12 { 0.0 } else { (50.0 + floor) * u_h[k - 12] };
        assert!((p0[0][k] - want_p).abs() < 1e-9, "P0[{k}] = {} (want {want_p})", p0[0][k]);
    }
    // Their cost and this MPC's differ by a constant of u: compare at two inputs.
    let (rq, rp) = (stage(&raw, 0), stage(&raw, 16));
    let theirs = |e: &[f64], u: &[f64; 4]| {
        (0..16)
            .map(|k| {
                let x = if k < 12 { e[k] } else { u[k - 12] };
                let qa = authors::Q_SCALE / (1.0 + (-rq[3][k]).exp()) + if k < 12 { authors::STATE_FLOOR } else { authors::INPUT_FLOOR };
                0.5 * qa * x * x + authors::P_SCALE * rp[3][k].tanh() * x
            })
            .sum::<f64>()
    };
    let ours = |e: &[f64], u: &[f64; 4]| (0..16).map(|k| {
        let w = if k < 12 { e[k] } else { u[k - 12] - u_h[k - 12] };
        hq[3][k] * w * w + hp[3][k] * w
    }).sum::<f64>();
    let e: Vec<f64> = (0..12).map(|k| 0.1 * k as f64 - 0.5).collect();
    let (u1, u2) = ([13.0, 0.2, -0.1, 0.05], [9.0, -0.4, 0.3, -0.2]);
    let (c1, c2) = (theirs(&e, &u1) - ours(&e, &u1), theirs(&e, &u2) - ours(&e, &u2));
    assert!((c1 - c2).abs() <= 1e-9 * c1.abs().max(1.0), "not a constant: {c1} vs {c2}");
    map_gradient_and_bound(&cfg, &cost, &raw, "authors");
}
