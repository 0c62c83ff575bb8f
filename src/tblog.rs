//! TensorBoard event files: a training run's per-iteration scalars, so that
//! `tensorboard --logdir runs/` compares runs as it does CleanRL's or Stable-Baselines3's.
//!
//! The format is TensorFlow's: a file whose name contains `tfevents`, holding TFRecord
//! records (`u64` length, masked CRC-32C of the length, the bytes, masked CRC-32C of the
//! bytes, little-endian), each an `Event` protocol buffer (`tensorflow/core/util/event.proto`:
//! `wall_time = 1`, `step = 2`, `file_version = 3`, `summary = 5`; `Summary.value = 1`,
//! `Value.tag = 1`, `Value.simple_value = 2`). The messages are declared here with `prost`
//! (the maintained protobuf crate of the Tokio project) and the checksums come from
//! `crc32c` (hardware CRC-32C where the CPU has it); the one Rust crate that writes
//! TensorBoard files, `tensorboard-rs`, has had no release since 2022 and pulls in
//! protobuf 2 and an image stack.
//!
//! One file per run, [`EVENT_FILE`] in the run directory; step = the 1-based iteration.
//! The run's metrics log stays the source of truth ([`crate::ppo::run`]): when a run is
//! resumed the file is cut back to the iterations its checkpoint holds (keeping their
//! original wall times) before new ones are appended, so no step appears twice.

use std::io::Write;
use std::path::Path;

use anyhow::Context;

/// The event file's name inside a run directory.
pub const EVENT_FILE: &str = "events.out.tfevents.stac";

/// `Summary.Value`: one tagged scalar.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Value {
    /// The scalar's name (TensorBoard groups tags by the part before the first `/`).
    #[prost(string, tag = "1")]
    pub tag: String,
    /// The value. Optional so that 0.0 is written (a proto3 scalar at its default would be
    /// left out, and TensorBoard would drop the point).
    #[prost(float, optional, tag = "2")]
    pub simple_value: Option<f32>,
}

/// `Summary`: the scalars of one step.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Summary {
    /// The scalars.
    #[prost(message, repeated, tag = "1")]
    pub value: Vec<Value>,
}

/// `Event`: a file-version header or one step's summary.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Event {
    /// Seconds since the Unix epoch.
    #[prost(double, tag = "1")]
    pub wall_time: f64,
    /// The step (here the iteration).
    #[prost(int64, tag = "2")]
    pub step: i64,
    /// `brain.Event:2` in the first event of a file.
    #[prost(string, optional, tag = "3")]
    pub file_version: Option<String>,
    /// The step's scalars.
    #[prost(message, optional, tag = "5")]
    pub summary: Option<Summary>,
}

/// What TensorBoard expects in a file's first event.
pub const FILE_VERSION: &str = "brain.Event:2";

fn masked_crc(bytes: &[u8]) -> u32 {
    let crc = crc32c::crc32c(bytes);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One TFRecord record holding `event`.
pub fn record_bytes(event: &Event) -> Vec<u8> {
    let data = prost::Message::encode_to_vec(event);
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(&data);
    out.extend_from_slice(&masked_crc(&data).to_le_bytes());
    out
}

/// The events of a file's bytes, in order, and whether the bytes ended inside a record (a
/// writer killed mid-append leaves that; the complete records before it are returned).
/// A checksum that does not match is an error.
pub fn parse_records(bytes: &[u8]) -> anyhow::Result<(Vec<Event>, bool)> {
    let mut events = Vec::new();
    let mut at = 0;
    while at < bytes.len() {
        if bytes.len() - at < 12 {
            return Ok((events, true));
        }
        let len_bytes = &bytes[at..at + 8];
        let crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap());
        anyhow::ensure!(crc == masked_crc(len_bytes), "record at byte {at}: the length's checksum does not match");
        let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
        let start = at + 12;
        if bytes.len() < start + len + 4 {
            return Ok((events, true));
        }
        let data = &bytes[start..start + len];
        let crc = u32::from_le_bytes(bytes[start + len..start + len + 4].try_into().unwrap());
        anyhow::ensure!(crc == masked_crc(data), "record at byte {at}: the data's checksum does not match");
        events.push(<Event as prost::Message>::decode(data).with_context(|| format!("record at byte {at} is not an Event"))?);
        at = start + len + 4;
    }
    Ok((events, false))
}

/// The events of the file at `path` ([`parse_records`]).
pub fn read_events(path: &Path) -> anyhow::Result<(Vec<Event>, bool)> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse_records(&bytes).with_context(|| format!("{} is not a TensorBoard event file", path.display()))
}

/// Seconds since the Unix epoch, now.
pub fn now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// The header event of a new file.
pub fn header(wall_time: f64) -> Event {
    Event { wall_time, step: 0, file_version: Some(FILE_VERSION.to_string()), summary: None }
}

/// The event of one step: every finite scalar, tagged as given.
pub fn scalars_event(step: i64, wall_time: f64, scalars: &[(String, f64)]) -> Event {
    let value = scalars
        .iter()
        .filter(|(_, v)| v.is_finite())
        .map(|(tag, v)| Value { tag: tag.clone(), simple_value: Some(*v as f32) })
        .collect();
    Event { wall_time, step, file_version: None, summary: Some(Summary { value }) }
}

/// The tag of a metrics field: grouped as TensorBoard shows them (`rollout/`, `ppo/`,
/// `gradient/`, `stability/`, `mpc/`, `time/`).
pub fn tag_of(field: &str) -> String {
    let group = match field {
        "episode_return" | "reward_per_step" | "episode_length" | "success_rate" | "termination_rate" | "collision_rate" | "episodes" | "env_steps" => {
            "rollout"
        }
        "policy_loss" | "value_loss" | "entropy" | "approx_kl" | "clip_fraction" | "explained_variance" | "action_std" | "learning_rate" | "adam_steps"
        | "ratio_dev" => "ppo",
        "grad_norm" | "ppo_grad_norm" | "reg_grad_norm" | "grad_cosine" | "ppo_share" | "projected_fraction" => "gradient",
        "regulariser" | "margin_min" => "stability",
        f if f.starts_with("mpc_") => "mpc",
        f if f.ends_with("_s") => "time",
        _ => "other",
    };
    format!("{group}/{field}")
}

/// Every numeric field of a serialisable metrics record, tagged ([`tag_of`]); the
/// `iteration` field is the step, not a scalar. Null fields (NaN in the log) are left out.
pub fn scalars_of<T: serde::Serialize>(record: &T) -> anyhow::Result<Vec<(String, f64)>> {
    let value = serde_json::to_value(record)?;
    let serde_json::Value::Object(map) = value else { anyhow::bail!("a metrics record must serialise to an object") };
    Ok(map.iter().filter(|(k, _)| k.as_str() != "iteration").filter_map(|(k, v)| v.as_f64().map(|x| (tag_of(k), x))).collect())
}

/// The event file of a run, open for appending.
pub struct EventLog {
    file: std::fs::File,
}

impl EventLog {
    /// Opens the event file in `dir` so that it holds exactly steps `1..=steps.len()`:
    /// the existing file's events for those steps are kept with their wall times, any
    /// later step (iterations the caller will recompute) and a torn last record are
    /// dropped, and steps the file lacks (or all of them, when it is missing or
    /// unreadable) are rebuilt from `steps` at the current time. The rewrite is atomic.
    /// Returns the log and a note for the user when something had to be rebuilt.
    pub fn open(dir: &Path, steps: &[Vec<(String, f64)>]) -> anyhow::Result<(Self, Option<String>)> {
        let path = dir.join(EVENT_FILE);
        let (existing, problem) = match read_events(&path) {
            Ok((events, torn)) => (events, torn.then(|| "its last record was torn".to_string())),
            Err(e) if path.exists() => (Vec::new(), Some(format!("{e:#}"))),
            Err(_) => (Vec::new(), None),
        };
        let fresh = !path.exists();
        let now = now();
        let header_event = existing.iter().find(|e| e.file_version.is_some()).cloned().unwrap_or_else(|| header(now));
        let mut rebuilt = 0;
        let mut bytes = record_bytes(&header_event);
        for (k, scalars) in steps.iter().enumerate() {
            let step = k as i64 + 1;
            let event = match existing.iter().find(|e| e.step == step && e.summary.is_some()) {
                Some(e) => e.clone(),
                None => {
                    rebuilt += 1;
                    scalars_event(step, now, scalars)
                }
            };
            bytes.extend_from_slice(&record_bytes(&event));
        }
        crate::io::write_atomic(&path, &bytes)?;
        let file = std::fs::OpenOptions::new().append(true).open(&path).with_context(|| format!("cannot open {}", path.display()))?;
        let note = match (problem, rebuilt) {
            (Some(p), n) => Some(format!("{}: {p}; rewrote it ({n} step(s) rebuilt from the metrics log)", path.display())),
            (None, n) if n > 0 && !fresh => Some(format!("{}: {n} step(s) were missing and were rebuilt from the metrics log", path.display())),
            _ => None,
        };
        Ok((Self { file }, note))
    }

    /// Appends one step's scalars (written through to the file).
    pub fn append(&mut self, step: i64, scalars: &[(String, f64)]) -> anyhow::Result<()> {
        self.file.write_all(&record_bytes(&scalars_event(step, now(), scalars))).context("cannot append to the TensorBoard event file")?;
        self.file.flush().context("cannot flush the TensorBoard event file")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_with_zero_values_kept() {
        let scalars = vec![("ppo/approx_kl".to_string(), 0.0), ("rollout/episode_return".to_string(), 681.82), ("x/nan".to_string(), f64::NAN)];
        let mut bytes = record_bytes(&header(1.5));
        bytes.extend(record_bytes(&scalars_event(3, 2.5, &scalars)));
        let (events, torn) = parse_records(&bytes).unwrap();
        assert!(!torn);
        assert_eq!(events.len(), 2);
        assert_eq!(events[0].file_version.as_deref(), Some(FILE_VERSION));
        let values = &events[1].summary.as_ref().unwrap().value;
        assert_eq!(events[1].step, 3);
        assert_eq!(values.len(), 2, "the NaN is left out, the zero is kept");
        assert_eq!(values[0].simple_value, Some(0.0));
        assert_eq!(values[1].simple_value, Some(681.82f32));
    }

    #[test]
    fn the_framing_matches_tensorflow() {
        // TensorFlow's masked CRC-32C of the empty string and the record layout
        // (crc32c("") = 0, so the mask alone: 0xa282ead8).
        assert_eq!(masked_crc(b""), 0xa282_ead8);
        // crc32c("123456789") = 0xe3069283 (the standard check value); masked by hand.
        let crc = 0xe306_9283u32;
        assert_eq!(masked_crc(b"123456789"), ((crc >> 15) | (crc << 17)).wrapping_add(0xa282_ead8));
        let bytes = record_bytes(&header(0.0));
        let len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        assert_eq!(bytes.len(), 8 + 4 + len + 4);
    }

    #[test]
    fn a_torn_tail_is_reported_and_a_bad_checksum_refused() {
        let mut bytes = record_bytes(&header(0.0));
        let whole = bytes.len();
        bytes.extend(record_bytes(&scalars_event(1, 1.0, &[("a/b".to_string(), 1.0)])));
        let (events, torn) = parse_records(&bytes[..bytes.len() - 3]).unwrap();
        assert!(torn);
        assert_eq!(events.len(), 1);
        let mut bad = bytes.clone();
        bad[whole + 14] ^= 0xff;
        assert!(parse_records(&bad).is_err());
    }

    #[test]
    fn reopening_cuts_later_steps_keeps_wall_times_and_rebuilds_missing_ones() {
        let dir = crate::tempfile::tempdir().unwrap();
        let step = |x: f64| vec![("rollout/episode_return".to_string(), x)];
        let (mut log, note) = EventLog::open(dir.path(), &[]).unwrap();
        assert!(note.is_none());
        for k in 1..=4 {
            log.append(k, &step(k as f64)).unwrap();
        }
        drop(log);
        let (before, _) = read_events(&dir.path().join(EVENT_FILE)).unwrap();
        // Resume from a checkpoint at iteration 2: steps 3 and 4 go, 1 and 2 keep their times.
        let (mut log, note) = EventLog::open(dir.path(), &[step(1.0), step(2.0)]).unwrap();
        assert!(note.is_none(), "{note:?}");
        log.append(3, &step(30.0)).unwrap();
        drop(log);
        let (after, torn) = read_events(&dir.path().join(EVENT_FILE)).unwrap();
        assert!(!torn);
        let steps: Vec<i64> = after.iter().filter(|e| e.summary.is_some()).map(|e| e.step).collect();
        assert_eq!(steps, vec![1, 2, 3]);
        assert_eq!(after[1].wall_time, before[1].wall_time);
        assert_eq!(after[3].summary.as_ref().unwrap().value[0].simple_value, Some(30.0));
        // A missing file is rebuilt from the log's lines, and says so.
        std::fs::remove_file(dir.path().join(EVENT_FILE)).unwrap();
        std::fs::write(dir.path().join(EVENT_FILE), b"garbage that is not a record").unwrap();
        let (_, note) = EventLog::open(dir.path(), &[step(1.0), step(2.0)]).unwrap();
        assert!(note.unwrap().contains("2 step(s) rebuilt"));
        let (events, _) = read_events(&dir.path().join(EVENT_FILE)).unwrap();
        assert_eq!(events.iter().filter(|e| e.summary.is_some()).count(), 2);
    }

    #[test]
    fn every_field_of_a_metrics_line_gets_a_group() {
        let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/checkpoints/stac-obstacle-cpu/metrics.jsonl")).unwrap();
        let m: crate::ppo::train::IterationMetrics = serde_json::from_str(text.lines().next().unwrap()).unwrap();
        let scalars = scalars_of(&m).unwrap();
        assert!(scalars.len() >= 30, "{scalars:?}");
        let ungrouped: Vec<&String> = scalars.iter().map(|(t, _)| t).filter(|t| t.starts_with("other/")).collect();
        assert!(ungrouped.is_empty(), "{ungrouped:?}");
        assert!(!scalars.iter().any(|(t, _)| t.ends_with("/iteration")), "the iteration is the step");
    }

    #[test]
    fn tags_group_every_metrics_field() {
        assert_eq!(tag_of("approx_kl"), "ppo/approx_kl");
        assert_eq!(tag_of("episode_return"), "rollout/episode_return");
        assert_eq!(tag_of("mpc_fallbacks"), "mpc/mpc_fallbacks");
        assert_eq!(tag_of("update_s"), "time/update_s");
        assert_eq!(tag_of("margin_min"), "stability/margin_min");
    }
}
