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

#[test]
fn last_token_shortcut_equals_the_full_block() {
    let d = device();
    d.seed(2);
    let block = DissBlockConfig::new(16, 2, 16, 0.1, 0.5, 0.5).init(&d);
    let z = Tensor::<3>::random([3, 5, 16], burn::tensor::Distribution::Uniform(-1.0, 1.0), &d);
    let p = Tensor::<3>::random([3, 5, 16], burn::tensor::Distribution::Uniform(-1.0, 1.0), &d);
    let full: Vec<f32> = block.forward(z.clone(), p.clone()).slice([0..3, 4..5, 0..16]).into_data().iter::<f32>().collect();
    let last: Vec<f32> = block.forward_last(z, p).into_data().iter::<f32>().collect();
    let diff = full.iter().zip(&last).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(diff < 1e-5, "max difference {diff}");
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
