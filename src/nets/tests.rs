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
