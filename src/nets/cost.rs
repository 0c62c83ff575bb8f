//! The actor's cost parameterisation (raw outputs → Q, P) and its action scaling (u*₀ ↔
//! the policy's [-1, 1] mean), as tensor code under autodiff.

use burn::tensor::activation::{sigmoid, softplus};
use burn::tensor::{Device, Tensor, TensorData};

use super::tanh;
use crate::mpc::MpcConfig;
use crate::quadrotor::QuadrotorParams;

/// Q, P from the actor's raw outputs as tensor code (docs/design.md, "The differentiable
/// MPC"; autodiff covers it): Q_i = q_floor,i + q_scale,i ⊙ softplus(raw_Q,i),
/// P_i = p_scale ⊙ tanh(raw_P,i), or the authors' maps ([`crate::mpc::CostMap::Authors`]).
#[derive(Clone, Debug)]
pub struct CostParameterisation {
    /// T.
    pub horizon: usize,
    /// Which map.
    pub map: crate::mpc::CostMap,
    /// How P is formed (`ours` map).
    pub form: crate::mpc::PForm,
    /// Per stage, the hover input on the 4 input entries and 0 on the 12 state entries
    /// (the `authors` map's P shift).
    anchor: Vec<f32>,
    floor: Vec<f32>,
    scale: Vec<f32>,
    p_scale: Vec<f32>,
    offset_max: Vec<f32>,
}

impl CostParameterisation {
    /// From the `[mpc]` section, for the vehicle `params` (its hover input).
    pub fn new(cfg: &MpcConfig, params: &QuadrotorParams) -> Self {
        let (mut floor, mut scale, mut p_scale, mut offset_max, mut anchor) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let u_h = params.hover_input();
        for i in 0..=cfg.horizon {
            let (fl, sc) = cfg.floor_and_scale(i == cfg.horizon);
            floor.extend(fl.iter().map(|v| *v as f32));
            scale.extend(sc.iter().map(|v| *v as f32));
            p_scale.extend(cfg.p_scale.iter().map(|v| *v as f32));
            offset_max.extend(cfg.target_offset_max.iter().map(|v| *v as f32));
            anchor.extend((0..16).map(|k| if k < 12 { 0.0 } else { u_h[k - 12] as f32 }));
        }
        Self { horizon: cfg.horizon, map: cfg.cost_map, form: cfg.p_form, anchor, floor, scale, p_scale, offset_max }
    }

    fn stages(&self) -> usize {
        self.horizon + 1
    }

    fn table(&self, v: &[f32], device: &Device) -> Tensor<3> {
        Tensor::from_data(TensorData::new(v.to_vec(), [1, self.stages(), 16]), device)
    }

    /// (Q diag, P), each `[B, T+1, 16]`, from raw `[B, T+1, 32]` (Q's 16 first).
    pub fn apply(&self, raw: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let [b, s, w] = raw.dims();
        assert_eq!((s, w), (self.stages(), 32), "raw outputs must be [B, T+1, 32]");
        let device = raw.device();
        let raw_q = raw.clone().slice([0..b, 0..s, 0..16]);
        let raw_p = raw.slice([0..b, 0..s, 16..32]);
        if self.map == crate::mpc::CostMap::Authors {
            use crate::mpc::authors;
            // Q = ½ Q_a (this MPC's cost has no ½), P = P_a + Q_a ⊙ u_h.
            let floor: Vec<f32> = (0..s * 16).map(|j| if j % 16 < 12 { authors::STATE_FLOOR as f32 } else { authors::INPUT_FLOOR as f32 }).collect();
            let qa = sigmoid(raw_q).mul_scalar(authors::Q_SCALE) + self.table(&floor, &device);
            let p = tanh::tanh(raw_p).mul_scalar(authors::P_SCALE) + qa.clone() * self.table(&self.anchor, &device);
            return (qa.mul_scalar(0.5), p);
        }
        let q = self.table(&self.floor, &device) + self.table(&self.scale, &device) * softplus(raw_q, 1.0);
        let p = match self.form {
            crate::mpc::PForm::Scaled => self.table(&self.p_scale, &device) * tanh::tanh(raw_p),
            crate::mpc::PForm::TargetOffset => (q.clone() * self.table(&self.offset_max, &device) * tanh::tanh(raw_p)).mul_scalar(-2.0),
        };
        (q, p)
    }

    /// The per-stage (q_floor, q_scale, δ_max) tables, each `[T+1 · 16]`.
    pub fn tables(&self) -> (&[f32], &[f32], &[f32]) {
        (&self.floor, &self.scale, &self.offset_max)
    }

    /// The `authors` map's hover-input table, `[T+1 · 16]`.
    pub fn anchor(&self) -> &[f32] {
        &self.anchor
    }

    /// The Lipschitz constant of each raw output → (Q, P) entry, in the actor's output
    /// order ([stage][q(16), p(16)]): q_scale (softplus′ ≤ 1) and p_scale (tanh′ ≤ 1), for
    /// the scaled form, where each entry depends on one raw output. (The target-offset
    /// form couples P to Q; its bound is [`crate::stability::bounds::actor_lipschitz`].)
    pub fn output_lipschitz(&self) -> Vec<f32> {
        let mut c = Vec::with_capacity(self.stages() * 32);
        for i in 0..self.stages() {
            c.extend_from_slice(&self.scale[i * 16..(i + 1) * 16]);
            c.extend_from_slice(&self.p_scale[i * 16..(i + 1) * 16]);
        }
        c
    }
}

/// The normalisation of u*_0 to the policy's action space [-1, 1]^4 (the input box).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActionScaling {
    /// Box centre.
    pub mid: [f64; 4],
    /// Box half-width.
    pub half: [f64; 4],
}

impl ActionScaling {
    /// From the vehicle's input box.
    pub fn new(params: &QuadrotorParams) -> Self {
        let (lo, hi) = (params.input_min(), params.input_max());
        Self { mid: std::array::from_fn(|k| 0.5 * (lo[k] + hi[k])), half: std::array::from_fn(|k| 0.5 * (hi[k] - lo[k])) }
    }

    /// u ↦ (u − mid)/half on a `[B, 4]` tensor.
    pub fn normalise(&self, u: Tensor<2>) -> Tensor<2> {
        let device = u.device();
        let row = |v: [f64; 4]| Tensor::<2>::from_data(TensorData::new(v.map(|x| x as f32).to_vec(), [1, 4]), &device);
        (u - row(self.mid)) / row(self.half)
    }

    /// The inverse, on the host.
    pub fn denormalise(&self, a: &[f32; 4]) -> crate::quadrotor::Input {
        crate::quadrotor::Input::from_fn(|k, _| self.mid[k] + self.half[k] * a[k] as f64)
    }
}
