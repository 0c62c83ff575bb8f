//! Checkpoints: one directory per checkpoint, written atomically (a temporary directory,
//! then renames), holding
//! - `model.bpk` — the network, Burn's module record (burnpack); loads on any device;
//! - `optim.bpk` — Adam's state (burnpack);
//! - `optim-reg.bpk` — the regulariser's own Adam state (`[stability] gradient = "two-adam"`);
//! - `preset.toml` — the resolved preset the run used (every section);
//! - `state.json` — iteration, normalisers, environment state and every random stream,
//!   so that `--resume` continues bit for bit on a CPU device;
//! - `meta.json` — format version, crate and Burn versions, iteration, variant;
//! - `metrics.jsonl` — in a run's checkpoint: the lines of the run's metrics log that
//!   belong to it, one per completed iteration, verbatim (see [`super::run`]).
//!
//! `meta.json` is written last, so a directory with it is complete. Replacing a
//! checkpoint moves the old one aside, moves the new one in and deletes the old one; a
//! kill between the two moves leaves no `checkpoint/` but a complete new (or old) one
//! beside it, which [`recover`] puts back in place.
//!
//! A missing directory or file, a truncated record or a record of another architecture
//! is an error that names the file and says what to do, never a panic.

use std::path::{Path, PathBuf};

use anyhow::Context;
use burn::module::Module;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use super::normalize::{ObsNormalizer, ReturnNormalizer};
use super::train::{EpisodeAccumulators, Trainer};
use crate::env::EnvSnapshot;
use crate::io::write_atomic;
use crate::nets::policy::NetPolicy;
use crate::nets::{ActorCritic, ActorCriticConfig};
use crate::preset::Preset;
use crate::quadrotor::Quadrotor;
use crate::rng::{EnvRng, RngState};

/// Checkpoint format version.

/// The regulariser's own Adam state in a checkpoint (`two-adam` runs).
pub const OPTIM_REG: &str = "optim-reg.bpk";
pub const FORMAT: u32 = 1;

/// `meta.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Meta {
    /// [`FORMAT`].
    pub format: u32,
    /// stac-mpc version that wrote it.
    pub stac_version: String,
    /// Burn version.
    pub burn_version: String,
    /// Completed iterations.
    pub iteration: usize,
    /// Network variant (`transformer` or `memoryless`).
    pub variant: String,
    /// Parameter count.
    pub parameters: usize,
    /// Where the preset came from.
    pub preset_origin: String,
}

/// `state.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Completed iterations.
    pub iteration: usize,
    /// Observation statistics.
    pub obs_norm: ObsNormalizer,
    /// Return statistics.
    pub ret_norm: ReturnNormalizer,
    /// Environments.
    pub env: EnvSnapshot,
    /// Their streams.
    pub env_rng: Vec<RngState>,
    /// Action noise and shuffling stream.
    pub rng: RngState,
    /// Episode accumulators.
    pub episodes: EpisodeAccumulators,
    /// The next iteration's learning rate, bit for bit (`ppo.lr_schedule = "kl-adaptive"`
    /// moves it); a checkpoint without it continues at `ppo.learning_rate`.
    #[serde(default, with = "crate::io::exact::option")]
    pub lr: Option<f64>,
}

/// The part of `state.json` a policy needs (`stac eval`, `stac certify`): its observation
/// normaliser. A checkpoint shipped for evaluation only may keep nothing else.
#[derive(Deserialize)]
struct PolicyState {
    obs_norm: ObsNormalizer,
}

fn read(path: &Path) -> anyhow::Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("cannot read {} (is this a stac checkpoint directory?)", path.display()))
}

/// Name of the metrics-log copy inside a run's checkpoint.
pub const LOG: &str = "metrics.jsonl";

/// Writes `trainer`'s checkpoint to `dir` atomically (replacing an older one).
pub fn save(trainer: &Trainer, dir: &Path, preset_origin: &str) -> anyhow::Result<()> {
    save_with_log(trainer, dir, preset_origin, None)
}

/// [`save`], with the metrics lines that belong to the checkpoint (one per completed
/// iteration) stored in it as [`LOG`].
pub fn save_with_log(trainer: &Trainer, dir: &Path, preset_origin: &str, log: Option<&[String]>) -> anyhow::Result<()> {
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("."));
    std::fs::create_dir_all(&parent).with_context(|| format!("cannot create {}", parent.display()))?;
    let name = dir.file_name().context("checkpoint path has no name")?.to_string_lossy().to_string();
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let written = (|| -> anyhow::Result<()> {
        std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        trainer.net.clone().save_file(tmp.join("model.bpk")).map_err(|e| anyhow::anyhow!("cannot write model.bpk: {e}"))?;
        trainer.optim.save(tmp.join("optim.bpk")).map_err(|e| anyhow::anyhow!("cannot write optim.bpk: {e}"))?;
        if let Some(optim) = &trainer.optim_reg {
            optim.save(tmp.join(OPTIM_REG)).map_err(|e| anyhow::anyhow!("cannot write {OPTIM_REG}: {e}"))?;
        }
        write_atomic(&tmp.join("preset.toml"), toml::to_string(&trainer.preset)?.as_bytes())?;
        let state = TrainState {
            iteration: trainer.iteration,
            obs_norm: trainer.obs_norm.clone(),
            ret_norm: trainer.ret_norm.clone(),
            env: trainer.env.snapshot(),
            env_rng: trainer.env_rng.snapshot(),
            rng: RngState::of(&trainer.rng),
            lr: Some(trainer.lr),
            episodes: trainer.episodes.clone(),
        };
        write_atomic(&tmp.join("state.json"), serde_json::to_string(&state)?.as_bytes())?;
        if let Some(lines) = log {
            anyhow::ensure!(lines.len() == trainer.iteration, "internal: {} metrics lines for a checkpoint at iteration {}", lines.len(), trainer.iteration);
            let text: String = lines.iter().map(|l| format!("{l}\n")).collect();
            write_atomic(&tmp.join(LOG), text.as_bytes())?;
        }
        crate::io::crash_point("checkpoint-files");
        let meta = Meta {
            format: FORMAT,
            stac_version: env!("CARGO_PKG_VERSION").to_string(),
            burn_version: "0.22.1".to_string(),
            iteration: trainer.iteration,
            variant: trainer.net.block.as_ref().map_or("memoryless", |_| "transformer").to_string(),
            parameters: trainer.net.num_params(),
            preset_origin: preset_origin.to_string(),
        };
        write_atomic(&tmp.join("meta.json"), serde_json::to_string_pretty(&meta)?.as_bytes())?;
        Ok(())
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_dir_all(&tmp);
        let kept = if dir.exists() { "the previous checkpoint is kept" } else { "there is no earlier checkpoint" };
        return Err(e.context(format!("cannot write the checkpoint {} ({kept})", dir.display())));
    }
    let old = parent.join(format!(".{name}.old-{}", std::process::id()));
    if dir.exists() {
        std::fs::rename(dir, &old).with_context(|| format!("cannot move the old checkpoint {} aside", dir.display()))?;
    }
    crate::io::crash_point("checkpoint-swap");
    if let Err(e) = std::fs::rename(&tmp, dir) {
        let _ = std::fs::rename(&old, dir);
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e).with_context(|| format!("cannot move the new checkpoint into {} (the previous one is kept)", dir.display()));
    }
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// Completed iterations of a complete checkpoint directory (one whose `meta.json` reads).
fn complete_iteration(dir: &Path) -> Option<usize> {
    let meta: Meta = serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).ok()?).ok()?;
    Some(meta.iteration)
}

/// Puts an interrupted replacement of the checkpoint `dir` right (see the module doc):
/// with `dir` in place, the leftovers beside it (`.<name>.tmp-*`, `.<name>.old-*`) are
/// removed; without it, the complete leftover of the highest iteration becomes `dir`.
/// Returns a sentence for the user when it moved something, `None` otherwise.
pub fn recover(dir: &Path) -> anyhow::Result<Option<String>> {
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("."));
    let name = dir.file_name().context("checkpoint path has no name")?.to_string_lossy().to_string();
    let (tmp, old) = (format!(".{name}.tmp-"), format!(".{name}.old-"));
    let Ok(entries) = std::fs::read_dir(&parent) else { return Ok(None) };
    let leftovers: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .filter(|e| {
            let n = e.file_name().to_string_lossy().to_string();
            n.starts_with(&tmp) || n.starts_with(&old)
        })
        .map(|e| e.path())
        .collect();
    let mut said = None;
    if !dir.exists() {
        let best = leftovers.iter().filter_map(|p| complete_iteration(p).map(|i| (i, p))).max_by_key(|(i, _)| *i);
        if let Some((iteration, p)) = best {
            std::fs::rename(p, dir).with_context(|| format!("cannot move {} into place as {}", p.display(), dir.display()))?;
            said = Some(format!(
                "recovered the checkpoint of iteration {iteration} from {} (a previous run was stopped while replacing it)",
                p.display()
            ));
        }
    }
    for p in leftovers.iter().filter(|p| p.exists()) {
        std::fs::remove_dir_all(p).with_context(|| format!("cannot remove the leftover {}", p.display()))?;
    }
    Ok(said)
}

/// The checkpoint directory of `path`: the directory itself, or `path/checkpoint` for a
/// run directory, or the directory holding a `model.bpk` given as the path.
pub fn resolve(path: &Path) -> anyhow::Result<PathBuf> {
    if path.is_file() && path.file_name().is_some_and(|n| n == "model.bpk") {
        return Ok(path.parent().unwrap_or(Path::new(".")).to_path_buf());
    }
    if path.join("meta.json").is_file() {
        return Ok(path.to_path_buf());
    }
    if path.join("checkpoint").join("meta.json").is_file() {
        return Ok(path.join("checkpoint"));
    }
    let interrupted = std::fs::read_dir(path)
        .map(|d| d.filter_map(|e| e.ok()).any(|e| e.file_name().to_string_lossy().starts_with(".checkpoint.")))
        .unwrap_or(false);
    let hint = if interrupted {
        format!("; a training run was stopped while saving its checkpoint: `stac train --resume {}` recovers it", path.display())
    } else {
        String::new()
    };
    anyhow::bail!("{} is not a stac checkpoint (no meta.json in it or in its checkpoint/ subdirectory){hint}", path.display())
}

/// A preset a run saved (`config.toml`, a checkpoint's `preset.toml`). One without a
/// `[scenario] mpc_state` line is read as `observed` (such runs trained with the MPC on the
/// observed state), not as the default `true`; one without a `[mpc] terminal_cost` line is
/// read as `diagonal` (the terminal cost such runs trained with), not as the default `dare`.
pub fn saved_preset(text: &str, origin: &Path) -> anyhow::Result<Preset> {
    let mut preset = Preset::from_toml(text, origin)?;
    if !text.contains("mpc_state") {
        preset.scenario.mpc_state = crate::env::MpcState::Observed;
    }
    if !text.contains("terminal_cost") {
        preset.mpc.terminal_cost = crate::mpc::TerminalCost::Diagonal;
    }
    Ok(preset)
}

/// Reads `meta.json` and `preset.toml` of a checkpoint directory.
pub fn read_meta(dir: &Path) -> anyhow::Result<(Meta, Preset)> {
    let meta: Meta = serde_json::from_str(&read(&dir.join("meta.json"))?).with_context(|| format!("{}/meta.json is corrupt", dir.display()))?;
    anyhow::ensure!(meta.format == FORMAT, "{}: checkpoint format {} is not supported (this build reads {FORMAT})", dir.display(), meta.format);
    let preset = saved_preset(&read(&dir.join("preset.toml"))?, &dir.join("preset.toml"))?;
    Ok((meta, preset))
}

/// Loads the network of a checkpoint into a fresh module of the preset's architecture on
/// `device`.
pub fn load_net(dir: &Path, preset: &Preset, device: &Device) -> anyhow::Result<ActorCritic> {
    let net_cfg = preset.net.clone().context("the checkpoint's preset has no [net] section")?;
    crate::budget::network(&net_cfg, preset.scenario.history_len, preset.mpc.horizon).check()?;
    let net = ActorCriticConfig::from_net(&net_cfg, preset.scenario.history_len, preset.mpc.horizon).init(device);
    crate::nets::load_weights(net, &dir.join("model.bpk"))
}

/// The deterministic policy of a checkpoint (for `stac eval` and `stac certify`), with
/// its observation normaliser.
pub fn load_policy(path: &Path, device: &Device, name: &str) -> anyhow::Result<(NetPolicy, Preset, Meta)> {
    let dir = resolve(path)?;
    let (meta, preset) = read_meta(&dir)?;
    let net = load_net(&dir, &preset, device)?;
    let state: PolicyState = serde_json::from_str(&read(&dir.join("state.json"))?).with_context(|| format!("{}/state.json is corrupt", dir.display()))?;
    let model = Quadrotor::new(preset.quadrotor.clone())?;
    let mut policy = NetPolicy::new(net, device.clone(), preset.mpc.clone(), &model.params, name);
    if preset.ppo.normalize_obs {
        policy.obs = Some(state.obs_norm);
    }
    Ok((policy, preset, meta))
}

/// A trainer resumed from a checkpoint (on `device`, plain; updates use its autodiff twin).
pub fn load_trainer(path: &Path, device: Device) -> anyhow::Result<Trainer> {
    let dir = resolve(path)?;
    let (_, preset) = read_meta(&dir)?;
    let text = read(&dir.join("state.json"))?;
    let state: TrainState = serde_json::from_str(&text).with_context(|| {
        if serde_json::from_str::<PolicyState>(&text).is_ok() {
            format!("{} holds a policy for evaluation only (its state.json keeps no environments or optimiser): it cannot be resumed; train from its preset instead", dir.display())
        } else {
            format!("{}/state.json is corrupt", dir.display())
        }
    })?;
    let mut trainer = Trainer::new(preset, device, 0)?;
    trainer.net = load_net(&dir, &trainer.preset, &trainer.ad_device)?;
    let optim = burn::optim::AdamConfig::new().init();
    // In memory, not lazily from the path (see `nets::load_weights`).
    let bytes = std::fs::read(dir.join("optim.bpk")).with_context(|| format!("cannot read {}/optim.bpk", dir.display()))?;
    trainer.optim = optim
        .from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
        .map_err(|e| anyhow::anyhow!("cannot load {}/optim.bpk: {e}", dir.display()))?;
    // The regulariser's own Adam (two-adam runs, once it has stepped).
    let reg_path = dir.join(OPTIM_REG);
    if reg_path.exists() {
        let bytes = std::fs::read(&reg_path).with_context(|| format!("cannot read {}", reg_path.display()))?;
        let optim = burn::optim::AdamConfig::new().init().from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes)).map_err(|e| anyhow::anyhow!("cannot load {}: {e}", reg_path.display()))?;
        trainer.optim_reg = Some(optim);
    } else {
        anyhow::ensure!(
            !(trainer.preset.stability.gradient == crate::ppo::combine::RegGradient::TwoAdam && state.iteration > 0 && trainer.preset.stability.coef > 0.0),
            "{} has no {OPTIM_REG}, but its run steps the regulariser with its own Adam ([stability] gradient = \"two-adam\"): the checkpoint is incomplete; resume from another one or start a new run",
            dir.display()
        );
    }
    trainer.env.restore(&state.env)?;
    anyhow::ensure!(state.env_rng.len() == trainer.cfg.n_envs, "state.json holds {} RNG streams for {} environments", state.env_rng.len(), trainer.cfg.n_envs);
    trainer.env_rng = EnvRng::restore(&state.env_rng);
    trainer.rng = state.rng.rng();
    trainer.obs_norm = state.obs_norm;
    trainer.ret_norm = state.ret_norm;
    trainer.episodes = state.episodes;
    trainer.iteration = state.iteration;
    trainer.lr = match trainer.cfg.lr_schedule {
        crate::ppo::config::LrSchedule::Constant => trainer.cfg.learning_rate,
        crate::ppo::config::LrSchedule::KlAdaptive => state.lr.unwrap_or(trainer.cfg.learning_rate),
    };
    Ok(trainer)
}
