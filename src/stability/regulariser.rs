//! The stability regulariser, one function for both of its consumers: the trainer's
//! update (tracked, on the network's parameters) and `stac certify`'s value on the
//! certificate's samples.
//!
//! Its MPC side is a set of samples ([`MpcSamples`]): per sample, Theorem 2's MPC
//! constants, and for the tight form the constants of the exact MPC Jacobians. The trainer
//! builds them from what the MPC op computed ([`MpcSamples::from_op`]: its solutions and
//! the Q, P it solved with), `stac certify` from the states it samples along the flown loop.
//! [`regulariser_term`] then adds the network side and returns the term and the smallest
//! margin its form targets.

use burn::tensor::{Device, Int, Tensor, TensorData};
use rayon::prelude::*;

use super::bounds::network_bounds;
use super::metric::{DareOptions, MpcBounds, mpc_bounds};
use super::tight::{MpcTight, mpc_jacobians, mpc_tight, raw_jacobians};
use super::tight_reg::{PairCache, log_network_gain, tight_regulariser};
use super::{RegulariserForm, StabilityConfig, regulariser};
use crate::device::to_host as host;
use crate::mpc::{MpcBatch, MpcSolution, VecW, with_linearisation};
use crate::nets::{ActorCritic, CostParameterisation};
use crate::quadrotor::Quadrotor;

/// The MPC side of the regulariser on a set of samples.
#[derive(Clone, Debug, Default)]
pub struct MpcSamples {
    /// Each sample's row in the batch of Q the term is evaluated on.
    pub rows: Vec<usize>,
    /// Theorem 2's MPC constants, one per sample.
    pub bounds: Vec<MpcBounds>,
    /// The tight form's MPC constants, one per sample (empty for the other forms).
    pub tight: Vec<MpcTight>,
}

impl MpcSamples {
    /// The samples of the op's first `k` problems: `solutions` as the op returned them
    /// (lean ones are rebuilt, the forward's numbers), `q`, `p` and `raw` the weights it
    /// solved with and the actor's raw outputs they came from (`[B, T+1, 16]`,
    /// `[B, T+1, 32]`; `raw` is read only for the tight form). A problem whose MPC has no
    /// finite constants is left out.
    #[allow(clippy::too_many_arguments)]
    pub fn from_op(
        model: &Quadrotor,
        batch: &MpcBatch,
        solutions: &[MpcSolution],
        q: &Tensor<3>,
        p: &Tensor<3>,
        raw: &Tensor<3>,
        cost: &CostParameterisation,
        form: RegulariserForm,
        k: usize,
        device: &Device,
    ) -> Self {
        let stages = batch.horizon + 1;
        let q_host = host(q.clone().detach().slice([0..k, 0..stages, 0..16]).reshape([k * stages * 16]));
        let p_host = host(p.clone().detach().slice([0..k, 0..stages, 0..16]).reshape([k * stages * 16]));
        let stage = |v: &[f32], r: usize| (0..stages).map(|s| VecW::from_fn(|c, _| v[(r * stages + s) * 16 + c] as f64)).collect::<Vec<_>>();
        let dare = DareOptions::default();
        let widen = |v: &[f32]| v.iter().map(|x| *x as f64).collect::<Vec<f64>>();
        let (q_wide, p_wide) = (widen(&q_host), widen(&p_host));
        let whole: Vec<MpcSolution> = (0..k).into_par_iter().map(|r| with_linearisation(batch, r, &solutions[r], &q_wide, &p_wide).into_owned()).collect();
        let consts: Vec<(usize, MpcBounds)> = (0..k)
            .into_par_iter()
            .filter_map(|r| mpc_bounds(model, &whole[r], &stage(&q_host, r), &stage(&p_host, r), &batch.references[r], &dare).ok().map(|c| (r, c)))
            .collect();
        let tight = if form == RegulariserForm::Tight && !consts.is_empty() {
            // The exact MPC side: four IFT backward passes and four VJPs through the
            // parameterisation, held constant. Problem b of the batch is solution b.
            let jacs = mpc_jacobians(batch, &whole, &q_wide, &p_wide);
            let raw = host(raw.clone().detach().slice([0..k, 0..stages, 0..32]).reshape([k * stages * 32]));
            let raw_jacs = raw_jacobians(cost, &raw, &jacs, device);
            consts.iter().map(|(r, c)| mpc_tight(c, &jacs[*r], &raw_jacs[*r])).collect()
        } else {
            Vec::new()
        };
        let (rows, bounds) = consts.into_iter().unzip();
        Self { rows, bounds, tight }
    }
}

/// The regulariser term and the smallest margin its form targets (the static-map margin
/// for `tight`, Theorem 2's otherwise), on `samples`; None when there are none. `q` is the
/// diag Q `[B, T+1, 16]` the samples' rows index (tracked for the trainer: the term's
/// gradient flows into it and into the network); `obs_gains` the observation's gains of
/// the policy's normaliser; `pairs` the spectral norms' warm starts (tight form).
#[allow(clippy::too_many_arguments)]
pub fn regulariser_term(
    net: &ActorCritic,
    cfg: &StabilityConfig,
    obs_gains: &[f32],
    cost: &CostParameterisation,
    history_len: usize,
    samples: &MpcSamples,
    q: Tensor<3>,
    pairs: &mut PairCache,
) -> Option<(Tensor<1>, f64)> {
    if samples.bounds.is_empty() {
        return None;
    }
    if cfg.form == RegulariserForm::Tight {
        let log_gain = log_network_gain(net, obs_gains, cfg.domain.obs_state_gain_l2(), pairs);
        tight_regulariser(log_gain, &samples.tight, cfg.coef, cfg.ratio_target).map(|(reg, s)| (reg, s.iter().copied().fold(f64::INFINITY, f64::min)))
    } else {
        let rows: Vec<i64> = samples.rows.iter().map(|r| *r as i64).collect();
        let rows = Tensor::<1, Int>::from_data(TensorData::new(rows, [samples.rows.len()]), &q.device());
        let q_sel = q.select(0, rows);
        let bounds = network_bounds(net, &cfg.domain.sound_entry_gains(obs_gains), cost, history_len, cfg.sigma_min);
        let (reg, s) = regulariser(&bounds, q_sel, &samples.bounds, cfg);
        Some((reg, host(s.detach().min())[0] as f64))
    }
}
