//! Atomic file output: everything stac writes goes to a temporary file in the same
//! directory first and is renamed over the target, so an interrupted run never leaves a
//! truncated result or checkpoint behind.

use std::path::{Path, PathBuf};

use anyhow::Context;

/// `dir/.name.tmp-<pid>.<ext>`: a sibling of `path` that keeps its extension (some
/// writers, e.g. the PNG encoder, pick the format from it).
pub fn temp_sibling(path: &Path) -> PathBuf {
    let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let ext = path.extension().map(|e| format!(".{}", e.to_string_lossy())).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}{ext}", std::process::id()))
}

/// Runs `write` on a temporary sibling of `path`, then renames it over `path`. On error
/// the temporary file is removed and `path` is untouched.
pub fn atomic_with<F>(path: &Path, write: F) -> anyhow::Result<()>
where
    F: FnOnce(&Path) -> anyhow::Result<()>,
{
    let tmp = temp_sibling(path);
    let result = write(&tmp).and_then(|_| {
        std::fs::rename(&tmp, path).with_context(|| format!("cannot move {} into place", path.display()))
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    atomic_with(path, |tmp| std::fs::write(tmp, bytes).with_context(|| format!("cannot write {}", tmp.display())))
}

/// Test hook for the kill/resume torture test: with `STAC_CRASH_AT=<point>:<n>` in the
/// environment, the process kills itself with SIGKILL (no unwinding, no cleanup: what a
/// `kill -9` or a power cut leaves) the `n`-th time it passes the named point. Without the
/// variable this is one relaxed atomic load. Points: `metrics-written` (the metrics log
/// has the iteration's line, its checkpoint is not written yet), `checkpoint-files` (half
/// of the new checkpoint is in its temporary directory), `checkpoint-swap` (the old
/// checkpoint is moved aside, the new one not yet in place).
pub fn crash_point(point: &str) {
    use std::sync::OnceLock;
    use std::sync::atomic::{AtomicUsize, Ordering};
    static TARGET: OnceLock<Option<(String, usize)>> = OnceLock::new();
    static PASSED: AtomicUsize = AtomicUsize::new(0);
    let target = TARGET.get_or_init(|| {
        let v = std::env::var("STAC_CRASH_AT").ok()?;
        let (name, n) = v.rsplit_once(':')?;
        Some((name.to_string(), n.parse().ok()?))
    });
    if let Some((name, n)) = target
        && name == point
        && PASSED.fetch_add(1, Ordering::Relaxed) + 1 == *n
    {
        #[cfg(unix)]
        // SAFETY: kill(2) on our own pid; the process ends here.
        unsafe {
            libc::kill(libc::getpid(), libc::SIGKILL);
        }
        std::process::abort();
    }
}

/// Serde helper for figures that may be undefined (NaN): serde_json writes a non-finite
/// f64 as `null`, and `#[serde(deserialize_with = "crate::io::nan_if_null")]` reads that
/// `null` back as NaN (a number is read as itself), so such a line round-trips.
pub fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    use serde::Deserialize;
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Serde helpers that store f64 values bit for bit (as their u64 bit patterns), for the
/// checkpoint state a resumed run must reproduce exactly: serde_json's default float
/// parser may miss the last bit, and its exact mode is a feature of a crate Burn builds.
pub mod exact {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    /// `#[serde(with = "crate::io::exact::f64")]`.
    pub mod f64 {
        use super::*;
        /// Writes the bits.
        pub fn serialize<S: Serializer>(v: &::core::primitive::f64, s: S) -> Result<S::Ok, S::Error> {
            v.to_bits().serialize(s)
        }
        /// Reads the bits.
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<::core::primitive::f64, D::Error> {
            Ok(::core::primitive::f64::from_bits(u64::deserialize(d)?))
        }
    }

    /// `#[serde(with = "crate::io::exact::vec")]` for `Vec<f64>`.
    pub mod vec {
        use super::*;
        /// Writes the bits.
        pub fn serialize<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
            v.iter().map(|x| x.to_bits()).collect::<Vec<u64>>().serialize(s)
        }
        /// Reads the bits.
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
            Ok(Vec::<u64>::deserialize(d)?.into_iter().map(f64::from_bits).collect())
        }
    }

    /// `#[serde(with = "crate::io::exact::arr4")]` for `[f64; 4]`.
    pub mod arr4 {
        use super::*;
        /// Writes the bits.
        pub fn serialize<S: Serializer>(v: &[f64; 4], s: S) -> Result<S::Ok, S::Error> {
            v.map(|x| x.to_bits()).serialize(s)
        }
        /// Reads the bits.
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 4], D::Error> {
            Ok(<[u64; 4]>::deserialize(d)?.map(f64::from_bits))
        }
    }

    /// `#[serde(with = "crate::io::exact::option")]` for `Option<f64>`.
    pub mod option {
        use super::*;
        /// Writes the bits.
        pub fn serialize<S: Serializer>(v: &Option<::core::primitive::f64>, s: S) -> Result<S::Ok, S::Error> {
            v.map(|x| x.to_bits()).serialize(s)
        }
        /// Reads the bits.
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<::core::primitive::f64>, D::Error> {
            Ok(Option::<u64>::deserialize(d)?.map(::core::primitive::f64::from_bits))
        }
    }

    /// `#[serde(with = "crate::io::exact::opt_arr4")]` for `Option<[f64; 4]>`.
    pub mod opt_arr4 {
        use super::*;
        /// Writes the bits.
        pub fn serialize<S: Serializer>(v: &Option<[f64; 4]>, s: S) -> Result<S::Ok, S::Error> {
            v.map(|a| a.map(|x| x.to_bits())).serialize(s)
        }
        /// Reads the bits.
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<[f64; 4]>, D::Error> {
            Ok(Option::<[u64; 4]>::deserialize(d)?.map(|a| a.map(f64::from_bits)))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_leaves_the_old_file_intact() {
        let dir = crate::tempfile::tempdir().unwrap();
        let path = dir.path().join("result.json");
        write_atomic(&path, b"old").unwrap();
        let err = atomic_with(&path, |tmp| {
            std::fs::write(tmp, b"half")?;
            anyhow::bail!("interrupted")
        });
        assert!(err.is_err());
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        let leftovers = std::fs::read_dir(dir.path()).unwrap().count();
        assert_eq!(leftovers, 1, "temporary file left behind");
        write_atomic(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
    }
}
