//! A training run's directory, and the one rule that keeps it consistent.
//!
//! ```text
//! <run>/config.toml     the resolved preset (written first)
//! <run>/run.json        command, model, seed, device, version (written second: a
//!                       directory with it holds a run)
//! <run>/metrics.jsonl   one JSON line per completed iteration
//! <run>/checkpoint/     the last checkpoint (see [`super::checkpoint`]), holding the
//!                       metrics lines that belong to it
//! <run>/learning.png    the learning curves (at the end of each invocation)
//! <run>/events.out.tfevents.stac
//!                       the same scalars for TensorBoard (see [`crate::tblog`]): one
//!                       event per iteration, appended after its metrics line
//! <run>/.lock           held (flock) by the one process that trains the run
//! ```
//!
//! **The invariant.** After every iteration the line goes to the log first, then (every
//! `checkpoint_every` iterations) the checkpoint, which stores a copy of the log's lines
//! up to its iteration. So at any instant, whatever was killed when, the log starts with
//! exactly the checkpoint's lines and may have more (iterations after the checkpoint).
//! Resuming cuts the log back to the checkpoint's lines, and the trainer, restored from
//! the same checkpoint, recomputes the rest; on a CPU device the lines come out the same.
//! A log that does *not* start with the checkpoint's lines was changed by someone else:
//! resuming refuses and says which line differs. A missing log is restored from the
//! checkpoint's copy. Every line must parse (figures that were NaN are `null` and read
//! back as NaN); one that does not is an error naming the file and the line.
//!
//! All writes are atomic (temporary file, then rename; [`crate::io`]). A run killed
//! before its first checkpoint resumes by starting afresh from its `config.toml` with its
//! seed, which on a CPU device gives the same run.

use std::path::{Path, PathBuf};

use anyhow::Context;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use super::checkpoint;
use super::train::{IterationMetrics, Trainer};
use crate::io::write_atomic;
use crate::preset::Preset;
use crate::tblog::EventLog;

/// `run.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// The command line that started the run.
    pub command: Vec<String>,
    /// The model preset it was started from.
    pub model: String,
    /// The seed.
    pub seed: u64,
    /// The controllers' state the run trains with (`true` or `observed`; a record without
    /// it is of a run that trained with `observed`, as its config.toml says).
    #[serde(default)]
    pub mpc_state: String,
    /// The device it was started on.
    pub device: String,
    /// stac-mpc version that started it.
    pub stac_version: String,
}

impl RunInfo {
    /// The record of a run started now by this process from `model` with `seed`.
    pub fn now(model: String, seed: u64, preset: &Preset, device: &str) -> Self {
        Self {
            command: std::env::args().collect(),
            model,
            seed,
            mpc_state: preset.scenario.mpc_state.name().to_string(),
            device: device.to_string(),
            stac_version: env!("CARGO_PKG_VERSION").to_string(),
        }
    }
}

/// How [`RunDir::resume`] continued a run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Resumed {
    /// From the checkpoint of this iteration.
    Checkpoint {
        /// Its iteration.
        iteration: usize,
    },
    /// No checkpoint had been written: started afresh from `config.toml` and the seed.
    Afresh,
}

/// A run directory, opened by the one process that trains it (it holds the lock).
pub struct RunDir {
    root: PathBuf,
    /// The log's lines, verbatim (the text on disk), one per completed iteration.
    lines: Vec<String>,
    /// The same lines, parsed.
    history: Vec<IterationMetrics>,
    /// Where the preset came from (recorded in checkpoints).
    origin: String,
    /// Things the user should be told (recoveries, cut lines), in order.
    notes: Vec<String>,
    /// The TensorBoard event file (rank 0 only), holding one event per line of the log.
    events: Option<EventLog>,
    /// Rank 0's lock on the directory; None on the other ranks of a job of several
    /// processes, which never write ([`crate::dist`]).
    _lock: Option<Lock>,
}

/// Parses one line of a metrics log; the error names the file and the 1-based line.
fn parse_line(path: &Path, number: usize, line: &str) -> anyhow::Result<IterationMetrics> {
    let m: IterationMetrics = serde_json::from_str(line)
        .with_context(|| format!("{}:{number} is not a metrics line of this version of stac ({line:.60}…)", path.display()))?;
    anyhow::ensure!(
        m.iteration == number,
        "{}:{number} is the line of iteration {} (each line must be the next iteration): the log was edited or mixed with another run's",
        path.display(),
        m.iteration
    );
    Ok(m)
}

/// The lines of a log file (none if it does not exist), each checked by [`parse_line`].
fn read_log(path: &Path) -> anyhow::Result<Option<Vec<String>>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
    };
    let lines: Vec<String> = text.lines().map(str::to_string).collect();
    Ok(Some(lines))
}

impl RunDir {
    /// `config.toml`.
    pub const CONFIG: &'static str = "config.toml";
    /// `run.json`.
    pub const RUN: &'static str = "run.json";
    /// `metrics.jsonl`.
    pub const METRICS: &'static str = "metrics.jsonl";
    /// `checkpoint/`.
    pub const CHECKPOINT: &'static str = "checkpoint";

    /// `Ok` when `root` holds no run (no `run.json`, log or checkpoint), else the error
    /// that says how to continue it. [`RunDir::create`] checks it; a caller may check it
    /// first to refuse before building a (large) trainer.
    pub fn ensure_free(root: &Path) -> anyhow::Result<()> {
        if !crate::dist::Dist::current().is_root() {
            // The other ranks of a job never write; rank 0 checks (and may already have
            // created the run by the time they look).
            return Ok(());
        }
        let taken = [Self::RUN, Self::METRICS, Self::CHECKPOINT].iter().any(|f| root.join(f).exists());
        anyhow::ensure!(
            !taken,
            "{} already holds a run: continue it with `stac train --resume {}` or choose another --out",
            root.display(),
            root.display()
        );
        Ok(())
    }

    /// A new run of `trainer` (fresh, at iteration 0) in `root`: refuses a directory that
    /// already holds a run (nothing in it is touched), creates it otherwise and writes
    /// `config.toml`, then `run.json`.
    pub fn create(root: &Path, trainer: &Trainer, info: &RunInfo, origin: &str) -> anyhow::Result<Self> {
        if !crate::dist::Dist::current().is_root() {
            return Ok(Self { root: root.to_path_buf(), lines: Vec::new(), history: Vec::new(), origin: origin.to_string(), notes: Vec::new(), events: None, _lock: None });
        }
        Self::ensure_free(root)?;
        std::fs::create_dir_all(root).with_context(|| format!("cannot create output directory {}", root.display()))?;
        let lock = Lock::take(root)?;
        remove_stale_temporaries(root)?;
        write_atomic(&root.join(Self::CONFIG), toml::to_string(&trainer.preset)?.as_bytes())?;
        write_atomic(&root.join(Self::RUN), serde_json::to_string_pretty(info)?.as_bytes())?;
        let (events, _) = EventLog::open(root, &[])?;
        Ok(Self { root: root.to_path_buf(), lines: Vec::new(), history: Vec::new(), origin: origin.to_string(), notes: Vec::new(), events: Some(events), _lock: Some(lock) })
    }

    /// Opens the run in `root` to continue it (see the module doc): recovers an
    /// interrupted checkpoint replacement, restores the trainer from the checkpoint on
    /// `device` (or starts afresh from `config.toml` and the seed when there is none),
    /// and cuts the log back to the checkpoint's lines.
    ///
    /// In a job of several processes rank 0 does all of that first; the other ranks then
    /// read the same checkpoint and log, writing nothing.
    pub fn resume(root: &Path, device: Device) -> anyhow::Result<(Self, Trainer, Resumed)> {
        let dist = crate::dist::Dist::current();
        if dist.is_root() {
            let opened = Self::open(root, device, true);
            dist.barrier();
            opened
        } else {
            dist.barrier();
            Self::open(root, device, false)
        }
    }

    /// [`RunDir::resume`]; `writer` false reads only (no lock, no recovery, no log rewrite).
    fn open(root: &Path, device: Device, writer: bool) -> anyhow::Result<(Self, Trainer, Resumed)> {
        let run_json = root.join(Self::RUN);
        if !run_json.is_file() {
            if root.join(Self::CHECKPOINT).join("meta.json").is_file() {
                anyhow::bail!(
                    "{} has a checkpoint but no run.json: it is not a run directory this version can continue \
                     (evaluate the checkpoint with `stac eval --checkpoint {}`)",
                    root.display(),
                    root.display()
                );
            }
            let model = if root.join(Self::CONFIG).is_file() { root.join(Self::CONFIG).display().to_string() } else { "<preset>".to_string() };
            anyhow::bail!(
                "{} holds no stac run (no run.json in it): start one with `stac train --model {model} --out {}`",
                root.display(),
                root.display()
            );
        }
        let info: RunInfo = serde_json::from_str(&std::fs::read_to_string(&run_json).with_context(|| format!("cannot read {}", run_json.display()))?)
            .with_context(|| format!("{} is corrupt", run_json.display()))?;
        let lock = if writer { Some(Lock::take(root)?) } else { None };
        let mut notes = Vec::new();
        let ck = root.join(Self::CHECKPOINT);
        if writer {
            remove_stale_temporaries(root)?;
            if let Some(said) = checkpoint::recover(&ck)? {
                notes.push(said);
            }
        }
        let log_path = root.join(Self::METRICS);
        let on_disk = read_log(&log_path)?;
        let mut owned_from = ck.join(checkpoint::LOG);
        let (trainer, owned, how): (Trainer, Vec<String>, Resumed) = if ck.join("meta.json").is_file() {
            let trainer = checkpoint::load_trainer(&ck, device)?;
            let owned = match read_log(&ck.join(checkpoint::LOG))? {
                Some(lines) => lines,
                // A checkpoint without its own copy of the log's lines: the log's first
                // `iteration` lines are its.
                None => {
                    owned_from = log_path.clone();
                    let lines = on_disk.clone().unwrap_or_default();
                    anyhow::ensure!(
                        lines.len() >= trainer.iteration,
                        "{} has {} lines but its checkpoint is at iteration {}: the log lost lines, so the run cannot be continued consistently \
                         (start a new run, or evaluate the checkpoint)",
                        log_path.display(),
                        lines.len(),
                        trainer.iteration
                    );
                    lines[..trainer.iteration].to_vec()
                }
            };
            anyhow::ensure!(
                owned.len() == trainer.iteration,
                "{}/{} holds {} lines for a checkpoint at iteration {}: the checkpoint is corrupt",
                ck.display(),
                checkpoint::LOG,
                owned.len(),
                trainer.iteration
            );
            let iteration = trainer.iteration;
            (trainer, owned, Resumed::Checkpoint { iteration })
        } else {
            let config = root.join(Self::CONFIG);
            let text = std::fs::read_to_string(&config).with_context(|| format!("{} was stopped before its first checkpoint; cannot read its {}", root.display(), config.display()))?;
            let preset = checkpoint::saved_preset(&text, &config)?;
            (Trainer::new(preset, device, info.seed)?, Vec::new(), Resumed::Afresh)
        };
        let history = owned.iter().enumerate().map(|(k, l)| parse_line(&owned_from, k + 1, l)).collect::<anyhow::Result<Vec<_>>>()?;
        match &on_disk {
            Some(lines) => {
                if let Some(k) = (0..owned.len()).find(|&k| lines.get(k) != Some(&owned[k])) {
                    anyhow::bail!(
                        "{}:{} differs from the checkpoint's copy of that line{}: the log was changed after the run wrote it. \
                         Move {} away (resuming then restores the checkpoint's lines) or start a new run",
                        log_path.display(),
                        k + 1,
                        if k >= lines.len() { " (the log is shorter)" } else { "" },
                        log_path.display()
                    );
                }
                // Lines past the checkpoint must still be readable: a line that is not is an
                // error, never dropped in silence.
                for (k, l) in lines.iter().enumerate().skip(owned.len()) {
                    parse_line(&log_path, k + 1, l)?;
                }
                let cut = lines.len() - owned.len();
                if cut > 0 {
                    let after = if how == Resumed::Afresh { "no checkpoint covers" } else { "come after the checkpoint" };
                    notes.push(format!("{}: {cut} line(s) of iterations that {after} are recomputed", log_path.display()));
                }
            }
            None if !owned.is_empty() => notes.push(format!("{} was missing; restored its {} lines from the checkpoint", log_path.display(), owned.len())),
            None => {}
        }
        if how == Resumed::Afresh {
            notes.insert(0, format!("{} was stopped before its first checkpoint: starting it afresh from its {} with seed {}", root.display(), Self::CONFIG, info.seed));
        }
        // The preset the run was started from, as its checkpoint recorded it (plot titles
        // and the next checkpoint keep naming it); the run's config.toml without one.
        let origin = std::fs::read_to_string(root.join("checkpoint").join("meta.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<checkpoint::Meta>(&t).ok())
            .map(|m| m.preset_origin)
            .filter(|o| !o.is_empty())
            .unwrap_or_else(|| format!("{}/{}", root.display(), Self::CONFIG));
        let mut dir = Self { root: root.to_path_buf(), lines: owned, history, origin, notes, events: None, _lock: lock };
        if writer {
            dir.write_log()?;
            // The event file is cut back to the same iterations as the log.
            let steps = dir.history.iter().map(crate::tblog::scalars_of).collect::<anyhow::Result<Vec<_>>>()?;
            let (events, note) = EventLog::open(root, &steps)?;
            dir.events = Some(events);
            dir.notes.extend(note);
        }
        Ok((dir, trainer, how))
    }

    /// The directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The log's path.
    pub fn metrics_path(&self) -> PathBuf {
        self.root.join(Self::METRICS)
    }

    /// The checkpoint's path.
    pub fn checkpoint_path(&self) -> PathBuf {
        self.root.join(Self::CHECKPOINT)
    }

    /// Where the preset came from.
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// The completed iterations' figures.
    pub fn history(&self) -> &[IterationMetrics] {
        &self.history
    }

    /// Messages for the user (recoveries, cut lines), emptied.
    pub fn take_notes(&mut self) -> Vec<String> {
        std::mem::take(&mut self.notes)
    }

    fn write_log(&self) -> anyhow::Result<()> {
        let text: String = self.lines.iter().map(|l| format!("{l}\n")).collect();
        write_atomic(&self.metrics_path(), text.as_bytes())
    }

    /// Records the iteration `trainer` just completed: its line goes to the log, then, when
    /// `save` is true, the checkpoint (with the log's lines) replaces the old one.
    pub fn record(&mut self, trainer: &Trainer, m: IterationMetrics, save: bool) -> anyhow::Result<()> {
        anyhow::ensure!(
            m.iteration == self.lines.len() + 1 && trainer.iteration == m.iteration,
            "internal: iteration {} recorded after {} lines (trainer at {})",
            m.iteration,
            self.lines.len(),
            trainer.iteration
        );
        self.lines.push(serde_json::to_string(&m)?);
        let event = match self.events {
            Some(_) => Some((m.iteration as i64, crate::tblog::scalars_of(&m)?)),
            None => None,
        };
        self.history.push(m);
        if self._lock.is_none() {
            // A rank other than 0 of a job: rank 0 writes for it.
            return Ok(());
        }
        self.write_log()?;
        if let (Some(events), Some((step, scalars))) = (&mut self.events, event) {
            events.append(step, &scalars)?;
        }
        crate::io::crash_point("metrics-written");
        if save {
            checkpoint::save_with_log(trainer, &self.checkpoint_path(), &self.origin, Some(&self.lines))?;
        }
        Ok(())
    }
}

impl RunDir {
    /// Trains `trainer` (this run's) up to `total` iterations, recording each one
    /// ([`RunDir::record`]: a checkpoint every `checkpoint_every` iterations and at
    /// `total`), then draws `learning.png`. `progress(iteration, phase, done, of,
    /// phase start)` follows the work inside an iteration; `line` gets each iteration's
    /// figures. A failed iteration leaves the last checkpoint as it was and says so.
    pub fn train_to(
        &mut self,
        trainer: &mut Trainer,
        total: usize,
        progress: &mut dyn FnMut(usize, usize, usize, usize, std::time::Instant),
        line: &mut dyn FnMut(&IterationMetrics),
    ) -> anyhow::Result<()> {
        let every = trainer.cfg.checkpoint_every;
        while trainer.iteration < total {
            let it = trainer.iteration + 1;
            let mut started = std::time::Instant::now();
            let mut last_phase = 0;
            let m = trainer.iterate(&mut |phase, done, n| {
                if phase != last_phase {
                    started = std::time::Instant::now();
                    last_phase = phase;
                }
                progress(it, phase, done, n, started);
            });
            let m = match m {
                Ok(m) => m,
                Err(e) => {
                    let ck = self.checkpoint_path();
                    let kept = if ck.exists() { format!("the checkpoint in {} is the last good one", ck.display()) } else { "no checkpoint was written yet".to_string() };
                    return Err(e.context(format!("training stopped; {kept}")));
                }
            };
            line(&m);
            let save = trainer.iteration.is_multiple_of(every) || trainer.iteration == total;
            self.record(trainer, m, save)?;
        }
        if self._lock.is_none() {
            return Ok(());
        }
        self.plot_learning()
    }

    /// `learning.png`: the panels of [`learning_panels`] in four columns.
    pub fn plot_learning(&self) -> anyhow::Result<()> {
        use crate::eval::plot::plot_panels;
        plot_panels(&self.root.join("learning.png"), &format!("{} — learning curves", self.origin), &learning_panels(&self.history), 4)
    }
}

/// The panels of `learning.png`, one quantity per axis, over the iterations: the episode
/// return, the reward per step, the success / crash / collision rates, approx-KL, the clip
/// fraction, the value and policy losses, the gradient norms, PPO's share of the step, the action σ, the
/// learning rate, the regulariser, and the certificate's margin during training (log₁₀ of
/// −s_min while it is negative).
pub fn learning_panels(h: &[IterationMetrics]) -> Vec<crate::eval::plot::Panel> {
    use crate::eval::plot::Panel;
    let curve = |f: &dyn Fn(&IterationMetrics) -> f64| h.iter().map(|m| (m.iteration as f64, f(m))).collect::<Vec<_>>();
    let panel = |y: &str, s: Vec<(&str, Vec<(f64, f64)>)>| Panel { y_label: y.to_string(), series: s.into_iter().map(|(l, c)| (l.to_string(), c)).collect() };
    vec![
        panel("episode return", vec![("mean undiscounted return of the episodes that ended", curve(&|m| m.episode_return))]),
        panel("reward per step", vec![("rollout mean", curve(&|m| m.reward_per_step))]),
        panel(
            "fraction of episodes",
            vec![
                ("success", curve(&|m| m.success_rate)),
                ("crash (left the box, tilted, non-finite)", curve(&|m| m.crash_rate())),
                ("collision", curve(&|m| m.collision_rate)),
            ],
        ),
        panel("approx-KL", vec![("approximate KL divergence of the update", curve(&|m| m.approx_kl))]),
        panel("clip fraction", vec![("fraction of samples whose ratio was clipped", curve(&|m| m.clip_fraction))]),
        panel("value loss", vec![("mean value loss", curve(&|m| m.value_loss))]),
        panel("policy loss", vec![("mean clipped-surrogate loss", curve(&|m| m.policy_loss))]),
        panel(
            "gradient norm",
            vec![
                ("whole gradient before clipping", curve(&|m| m.grad_norm)),
                ("PPO part alone", curve(&|m| m.ppo_grad_norm)),
                ("regulariser part alone", curve(&|m| m.reg_grad_norm)),
            ],
        ),
        panel("PPO share of the step", vec![("PPO's share of the combined step (0 to 1)", curve(&|m| m.ppo_share))]),
        panel("action σ", vec![("exploration σ of the policy", curve(&|m| m.action_std))]),
        panel("learning rate", vec![("Adam's learning rate (ppo.lr_schedule)", curve(&|m| m.learning_rate))]),
        panel("regulariser", vec![("stability term of the loss", curve(&|m| m.regulariser))]),
        panel(
            "log10(−s_min), minibatch worst",
            vec![("s_min < 0 on the training samples (a sampled proxy, not the certificate): orders short", curve(&|m| if m.margin_min < 0.0 { (-m.margin_min).log10() } else { f64::NAN }))],
        ),
    ]
}

/// Removes the temporary files a killed writer left in `root` (`.<name>.tmp-<pid>.<ext>`
/// of [`crate::io::atomic_with`]); the caller holds the run's lock, so no live writer owns
/// them. The checkpoint's temporary directories are [`checkpoint::recover`]'s.
fn remove_stale_temporaries(root: &Path) -> anyhow::Result<()> {
    let Ok(entries) = std::fs::read_dir(root) else { return Ok(()) };
    for e in entries.filter_map(|e| e.ok()) {
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with('.') && name.contains(".tmp-") && e.file_type().is_ok_and(|t| t.is_file()) {
            std::fs::remove_file(e.path()).with_context(|| format!("cannot remove the leftover {}", e.path().display()))?;
        }
    }
    Ok(())
}

/// An exclusive advisory lock on `<run>/.lock` (flock): two processes never train one
/// run. The kernel releases it when the process ends, however it ends.
struct Lock {
    #[allow(dead_code)]
    file: std::fs::File,
}

impl Lock {
    fn take(root: &Path) -> anyhow::Result<Self> {
        let path = root.join(".lock");
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        #[cfg(unix)]
        {
            use std::os::fd::AsRawFd;
            // SAFETY: flock on a descriptor we own.
            let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
            anyhow::ensure!(rc == 0, "{} is being trained by another stac process (its .lock is held): wait for it to finish or stop it first", root.display());
        }
        Ok(Self { file })
    }
}
