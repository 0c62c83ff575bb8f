use super::*;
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
    use crate::mpc::problem::VecW;
    let d = device();
    let cfg = MpcConfig::default();
    let cost = CostParameterisation::new(&cfg);
    let s = cfg.horizon + 1;
    let raw: Vec<f32> = (0..s * 32).map(|k| ((k * 37 % 101) as f32 / 25.0) - 2.0).collect();
    let (q, p) = cost.apply(Tensor::<3>::from_data(TensorData::new(raw.clone(), [1, s, 32]), &d));
    let (q, p): (Vec<f32>, Vec<f32>) = (q.into_data().iter::<f32>().collect(), p.into_data().iter::<f32>().collect());
    let stage = |off: usize| (0..s).map(|i| VecW::from_fn(|k, _| raw[i * 32 + off + k] as f64)).collect::<Vec<_>>();
    let (hq, hp) = cfg.parameterise(&stage(0), &stage(16));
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
    use crate::mpc::config::PForm;
    use crate::mpc::problem::VecW;
    let d = device();
    let cfg = MpcConfig { p_form: PForm::TargetOffset, ..MpcConfig::default() };
    let cost = CostParameterisation::new(&cfg);
    let s = cfg.horizon + 1;
    let raw: Vec<f32> = (0..s * 32).map(|k| ((k * 37 % 101) as f32 / 25.0) - 2.0).collect();
    let stage = |r: &[f32], off: usize| (0..s).map(|i| VecW::from_fn(|k, _| r[i * 32 + off + k] as f64)).collect::<Vec<_>>();
    // Tensor = host.
    let (q, p) = cost.apply(Tensor::<3>::from_data(TensorData::new(raw.clone(), [1, s, 32]), &d));
    let (q, p): (Vec<f32>, Vec<f32>) = (q.into_data().iter::<f32>().collect(), p.into_data().iter::<f32>().collect());
    let (hq, hp) = cfg.parameterise(&stage(&raw, 0), &stage(&raw, 16));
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
    // Gradient of L = Σ a·Q + b·P through autodiff against central differences (f64 host).
    let ad = d.clone().autodiff();
    let a: Vec<f64> = (0..s * 16).map(|k| ((k % 7) as f64 - 3.0) * 1e-3).collect();
    let b: Vec<f64> = (0..s * 16).map(|k| ((k % 5) as f64 - 2.0) * 1e-2).collect();
    let leaf = Tensor::<3>::from_data(TensorData::new(raw.clone(), [1, s, 32]), &ad).require_grad();
    let (tq, tp) = cost.apply(leaf.clone());
    let w = |v: &[f64]| Tensor::<3>::from_data(TensorData::new(v.iter().map(|x| *x as f32).collect::<Vec<_>>(), [1, s, 16]), &ad);
    let loss = (tq * w(&a)).sum() + (tp * w(&b)).sum();
    let grads = loss.backward();
    let g: Vec<f32> = leaf.grad(&grads).expect("raw gradient").into_data().iter::<f32>().collect();
    let host_loss = |r: &[f64]| {
        let st = |off: usize| (0..s).map(|i| VecW::from_fn(|k, _| r[i * 32 + off + k])).collect::<Vec<_>>();
        let (q, p) = cfg.parameterise(&st(0), &st(16));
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
    eprintln!("target-offset L_Ψ: observed {worst:.3e}, bound {bound:.3e}");
    assert!(worst <= bound, "observed gain {worst} exceeds the bound {bound}");
    assert!(worst > 1e-3 * bound, "bound {bound} vacuous against observed {worst}");
}
