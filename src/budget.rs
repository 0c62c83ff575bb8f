//! Memory estimates checked before anything large is allocated.
//!
//! A preset or flag that asks for more than the machine has (say `n_envs = 3000000000`)
//! must end in an error that states the estimate and the limit, not in the allocator's
//! abort. Every entry point that sizes buffers from user input (training, the episode
//! runners of `fly` and `eval`, `certify`, the benches) builds an [`Estimate`] from the
//! sizes it is about to use and calls [`Estimate::check`] first.
//!
//! The estimates count the buffers that scale with the request, with per-item sizes read
//! off the types (and, for the network's autodiff tape and the MPC solutions, measured:
//! see the constants). They are meant as upper bounds within a factor of about two, not
//! as accounting. The limit is the memory the kernel reports as available
//! (`MemAvailable` in `/proc/meminfo`), or `STAC_MEMORY_LIMIT` (bytes, or with a `K`,
//! `M`, `G` suffix) when set; with neither known the check passes.

use std::fmt;

/// Bytes one MPC solution keeps per horizon stage (trajectory, factorisation, duals), an
/// upper bound for the solutions of both `solve` and `solve_batch` (which keeps no stage
/// costs; `src/mpc/solver.rs`).
pub const MPC_BYTES_PER_STAGE: f64 = 5.0e3;

/// Bytes of one environment step of an evaluation trace (state, input, reward, errors).
pub const TRACE_BYTES_PER_STEP: f64 = 256.0;

/// Bytes of one environment slot besides its history (state, target, obstacle, streams).
pub const ENV_SLOT_BYTES: f64 = 1024.0;

/// Bytes one observation takes in an environment's history (the state it was made from
/// and its 17 f32 features).
pub const HISTORY_BYTES_PER_OBS: f64 = 256.0;

/// An estimate of the memory a request needs, by part.
#[derive(Clone, Debug, Default)]
pub struct Estimate {
    /// What the request is (for the message).
    pub what: String,
    /// (part, bytes).
    pub parts: Vec<(String, f64)>,
    /// What to change to make it smaller.
    pub hint: String,
}

/// Human-readable bytes.
pub fn human(bytes: f64) -> String {
    let units = ["B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    let mut v = bytes;
    let mut k = 0;
    while v >= 1024.0 && k + 1 < units.len() {
        v /= 1024.0;
        k += 1;
    }
    if !v.is_finite() { "more than can be counted".to_string() } else { format!("{v:.1} {}", units[k]) }
}

/// Why a request was refused.
#[derive(Debug, thiserror::Error)]
pub struct TooLarge {
    /// The estimate.
    pub estimate: Estimate,
    /// The limit \[bytes\].
    pub limit: f64,
    /// Where the limit came from.
    pub origin: &'static str,
}

impl fmt::Display for TooLarge {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let e = &self.estimate;
        let parts: Vec<String> = e.parts.iter().filter(|(_, b)| *b > 0.0).map(|(p, b)| format!("{p} {}", human(*b))).collect();
        write!(
            f,
            "{} would need about {} of memory ({}), more than the {} available ({}): {}",
            e.what,
            human(e.total()),
            parts.join(", "),
            human(self.limit),
            self.origin,
            e.hint
        )
    }
}

impl Estimate {
    /// An empty estimate of `what`, with the advice printed when it is too large.
    pub fn new(what: impl Into<String>, hint: impl Into<String>) -> Self {
        Self { what: what.into(), parts: Vec::new(), hint: hint.into() }
    }

    /// Adds `count × bytes_each` bytes under `part` (in f64: no overflow however large
    /// the counts).
    pub fn add(&mut self, part: &str, count: f64, bytes_each: f64) -> &mut Self {
        self.parts.push((part.to_string(), count * bytes_each));
        self
    }

    /// Total bytes.
    pub fn total(&self) -> f64 {
        self.parts.iter().map(|(_, b)| b).sum()
    }

    /// `Ok` when the total fits the limit ([`limit`]), else [`TooLarge`].
    pub fn check(&self) -> Result<(), TooLarge> {
        match limit() {
            Some((limit, source)) if !(self.total() <= limit) => Err(TooLarge { estimate: self.clone(), limit, origin: source }),
            _ => Ok(()),
        }
    }
}

/// Parses `12345`, `512M`, `2G`, `1.5G`.
fn parse_bytes(s: &str) -> Option<f64> {
    let s = s.trim();
    let (num, mult) = match s.chars().last()? {
        'k' | 'K' => (&s[..s.len() - 1], 1024.0),
        'm' | 'M' => (&s[..s.len() - 1], 1024.0 * 1024.0),
        'g' | 'G' => (&s[..s.len() - 1], 1024.0 * 1024.0 * 1024.0),
        _ => (s, 1.0),
    };
    let v: f64 = num.trim().parse().ok()?;
    (v.is_finite() && v >= 0.0).then_some(v * mult)
}

/// The process's peak resident memory so far (`VmHWM` in `/proc/self/status`) \[bytes\];
/// none where the kernel does not report it.
pub fn peak_resident() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024.0)
}

/// The memory limit and where it came from: `STAC_MEMORY_LIMIT`, else `MemAvailable`.
pub fn limit() -> Option<(f64, &'static str)> {
    if let Ok(v) = std::env::var("STAC_MEMORY_LIMIT")
        && let Some(b) = parse_bytes(&v)
    {
        return Some((b, "STAC_MEMORY_LIMIT"));
    }
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some((kib * 1024.0, "MemAvailable in /proc/meminfo"))
}

/// Memory of flying `episodes` evaluation episodes of `steps` steps with histories of
/// `history_len` observations (`stac fly`, `stac eval`), `mpc_stages` the MPC's stages
/// per solve (0 for controllers without one).
pub fn episodes(episodes: usize, steps: usize, history_len: usize, mpc_stages: usize) -> Estimate {
    let (n, t, l) = (episodes as f64, steps as f64 + 1.0, history_len as f64);
    let mut e = Estimate::new(format!("{episodes} episodes of {steps} steps"), "fly fewer --episodes at a time, or shorten scenario.episode_steps");
    e.add("trajectories", n * t, TRACE_BYTES_PER_STEP)
        .add("environments", n, ENV_SLOT_BYTES + l * HISTORY_BYTES_PER_OBS)
        .add("MPC solutions of one step", n * mpc_stages as f64, MPC_BYTES_PER_STAGE);
    e
}

/// Memory of `stac certify`: `samples` environments flown `steps` steps with the policy
/// (one MPC solve each per step), the MPC constants of `samples × snapshots` states
/// (DARE/DRE matrices, about 16 KB each) and `pairs` random input pairs of `history_len`
/// tokens of width `d_model` through the block (forward and its temporaries).
pub fn certify(samples: usize, snapshots: usize, pairs: usize, history_len: usize, d_model: usize, mpc_stages: usize) -> Estimate {
    let (n, l) = (samples as f64, history_len as f64);
    let mut e = Estimate::new(
        format!("certify with {samples} samples × {snapshots} snapshots and {pairs} pairs"),
        "lower --samples, --snapshots or --pairs",
    );
    e.add("environments", n, ENV_SLOT_BYTES + l * HISTORY_BYTES_PER_OBS)
        .add("MPC solutions of one step", n * mpc_stages as f64, MPC_BYTES_PER_STAGE)
        .add("MPC constants", n * snapshots as f64, 16e3)
        .add("block pairs", pairs as f64 * l * d_model as f64, 2.0 * 4.0 * 16.0);
    e
}

/// Memory of `stac bench env`: `envs` environments and one history buffer.
pub fn environments(envs: usize, history_len: usize) -> Estimate {
    let mut e = Estimate::new(format!("{envs} environments"), "lower --envs");
    e.add("environments and histories", envs as f64, ENV_SLOT_BYTES + history_len as f64 * (HISTORY_BYTES_PER_OBS + 17.0 * 4.0));
    e
}

/// Memory of `stac bench mpc`: `batch` problems of `stages` stages, solved and
/// differentiated (solutions, their gradients, the op's copies).
pub fn mpc_batch(batch: usize, stages: usize) -> Estimate {
    let mut e = Estimate::new(format!("an MPC batch of {batch} problems"), "lower --batch");
    e.add("solutions and gradients", batch as f64 * stages as f64, 3.0 * MPC_BYTES_PER_STAGE);
    e
}

/// Bytes per sample and per unit of activation width (summed over tokens and layers) of
/// the network's forward under autodiff: the tape's f32 activations and their gradients.
/// Calibrated on the peak resident memory of `stac bench train --model
/// model/paper-stac.toml --steps 8 --minibatches 1` (one 16 384-sample minibatch), which
/// the estimate exceeds.
const TAPE_BYTES_PER_UNIT: f64 = 8.0;

/// Parameters of a tanh MLP with these widths.
fn mlp_params(widths: &[f64]) -> f64 {
    widths.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
}

/// Parameters, activation widths per token and per sample, and attention entries per
/// sample of the network of `net` on histories of `l` observations and `stages` MPC
/// stages.
fn network_shape(net: &crate::nets::NetConfig, l: f64, stages: f64) -> (f64, f64, f64, f64) {
    let obs = crate::env::OBS_DIM as f64;
    let d = net.d_model as f64;
    let ffn = net.ffn_dim as f64;
    let feats: Vec<f64> = std::iter::once(obs).chain(net.feature_hidden.iter().map(|w| *w as f64)).chain([d]).collect();
    let chain = |hidden: &[usize], last: f64| std::iter::once(d).chain(hidden.iter().map(|w| *w as f64)).chain([last]).collect::<Vec<f64>>();
    let actor = chain(&net.actor_hidden, stages * 32.0);
    let critic = chain(&net.critic_hidden, 1.0);
    let block = 4.0 * d * d + 2.0 * d * ffn + 8.0 * d + l * d;
    let params = mlp_params(&feats) + block + mlp_params(&actor) + mlp_params(&critic);
    let per_token = feats.iter().sum::<f64>() + 8.0 * d + 2.0 * ffn;
    let per_sample = actor.iter().sum::<f64>() + critic.iter().sum::<f64>();
    (params, per_token, per_sample, net.heads as f64 * l * l * 4.0)
}

/// Memory of building the network of `net` (loading a checkpoint, certifying): its
/// parameters in f32, twice (the module and the record read into it).
pub fn network(net: &crate::nets::NetConfig, history_len: usize, horizon: usize) -> Estimate {
    let (params, ..) = network_shape(net, history_len as f64, horizon as f64 + 1.0);
    let mut e = Estimate::new(format!("a network of {params:.0} parameters"), "narrow the [net] widths (d_model, ffn_dim, the hidden layers)");
    e.add("parameters", params, 8.0);
    e
}

/// Memory of training `preset` (`stac train`, `stac bench train`): the network and Adam,
/// the environments, one rollout's buffers, one step's MPC solutions and network
/// activations, and one minibatch update under autodiff.
pub fn training(preset: &crate::preset::Preset) -> Estimate {
    let ppo = &preset.ppo;
    let (n, t, l) = (ppo.n_envs as f64, ppo.rollout_steps as f64, preset.scenario.history_len as f64);
    let stages = preset.mpc.horizon as f64 + 1.0;
    let samples = n * t;
    let minibatch = (samples / ppo.minibatches.max(1) as f64).ceil();
    let mut e = Estimate::new(
        format!("training with {} environments × {} steps (minibatches of {minibatch})", ppo.n_envs, ppo.rollout_steps),
        "lower ppo.n_envs or ppo.rollout_steps, raise ppo.minibatches, or narrow the [net] widths",
    );
    let (params, width_per_token, width_per_sample, attn) = match &preset.net {
        Some(net) => network_shape(net, l, stages),
        None => (0.0, 0.0, 0.0, 0.0),
    };
    // Parameters, their gradients and Adam's two moments, f32.
    e.add("network and Adam", params, 16.0);
    e.add("environments", n, ENV_SLOT_BYTES + l * HISTORY_BYTES_PER_OBS);
    // Histories (f32), MPC start states, goals, actions, log-probabilities, values, rewards,
    // flags, advantages and returns of every sample.
    e.add("rollout buffers", samples, l * crate::env::OBS_DIM as f64 * 4.0 + 13.0 * 4.0 + 192.0 + 4.0 * 4.0 + 8.0 * 4.0);
    let per_sample_net = (l * width_per_token + width_per_sample + attn) * 4.0;
    e.add("one rollout step (network, MPC)", n, per_sample_net + stages * MPC_BYTES_PER_STAGE);
    e.add(
        "one minibatch update (autodiff tape, MPC and its gradients)",
        minibatch,
        (l * width_per_token + width_per_sample + attn) * TAPE_BYTES_PER_UNIT + 2.0 * stages * MPC_BYTES_PER_STAGE,
    );
    e
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peak_resident_is_reported_and_grows_with_a_touched_allocation() {
        let before = peak_resident().expect("Linux reports VmHWM");
        let big = vec![1u8; 64 << 20];
        assert!(big.iter().step_by(4096).all(|b| *b == 1));
        let after = peak_resident().unwrap();
        assert!(after >= before && after >= 64.0 * 1024.0 * 1024.0, "{before} → {after}");
    }

    #[test]
    fn the_shipped_training_presets_fit_and_three_billion_environments_do_not() {
        use crate::preset::Preset;
        for name in ["model/stac.toml", "model/paper-stac.toml", "model/paper-acmpc-obstacle.toml"] {
            let p = Preset::load(std::path::Path::new(name)).unwrap();
            let e = training(&p);
            // The paper size fits a 24 GB machine with room to spare.
            assert!(e.total() < 8e9, "{name}: {}", human(e.total()));
            assert!(e.total() > 1e6, "{name}: implausibly small {}", human(e.total()));
        }
        let mut p = Preset::load(std::path::Path::new("model/stac.toml")).unwrap();
        p.ppo.n_envs = 3_000_000_000;
        let e = training(&p);
        assert!(e.total() > 1e14, "{}", human(e.total()));
        if limit().is_some() {
            let err = e.check().unwrap_err().to_string();
            assert!(err.contains("3000000000 environments") && err.contains("ppo.n_envs"), "{err}");
        }
        // Network widths count too.
        let mut p = Preset::load(std::path::Path::new("model/stac.toml")).unwrap();
        p.net.as_mut().unwrap().d_model = 10_000_000;
        assert!(training(&p).total() > 1e15);
    }

    #[test]
    fn sizes_parse_with_suffixes() {
        assert_eq!(parse_bytes("1024"), Some(1024.0));
        assert_eq!(parse_bytes("2K"), Some(2048.0));
        assert_eq!(parse_bytes("1.5G"), Some(1.5 * 1024.0 * 1024.0 * 1024.0));
        assert_eq!(parse_bytes("-1"), None);
        assert_eq!(parse_bytes("lots"), None);
    }

    #[test]
    fn a_huge_request_is_refused_with_its_estimate_and_a_small_one_passes() {
        // Whatever this machine has, 3e9 episodes of 200 steps (≈ 150 TB) do not fit it.
        let e = episodes(3_000_000_000, 200, 5, 11);
        assert!(e.total() > 1e14, "{}", e.total());
        match limit() {
            Some(_) => {
                let err = e.check().unwrap_err().to_string();
                assert!(err.contains("3000000000 episodes") && err.contains("TiB") && err.contains("available"), "{err}");
                assert!(err.contains("--episodes"), "no advice: {err}");
            }
            None => assert!(e.check().is_ok()),
        }
        assert!(episodes(10, 200, 5, 11).check().is_ok());
        // Counts beyond u64 products do not overflow.
        let e = episodes(usize::MAX, usize::MAX, usize::MAX, usize::MAX);
        assert!(e.total().is_infinite() || e.total() > 1e30);
        assert!(human(e.total()).contains("EiB") || human(e.total()).contains("counted"));
    }
}
