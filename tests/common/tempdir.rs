//! A scratch directory for tests, removed when dropped.
//!
//! The crate's own tests and the integration tests use this instead of the `tempfile` crate:
//! as a dev-dependency, `tempfile` turned on features of crates in Burn's tree (`bitflags/std`,
//! `fastrand/default`, `rustix`, `getrandom`) that the binary's build does not, so
//! `cargo test --release` after `cargo run --release` rebuilt Burn from scratch. Without
//! it the test build resolves the same features as the binary's and reuses its build.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// A directory under the system's temporary directory, unique to this process and call,
/// deleted (with its contents) on drop.
pub struct TempDir {
    path: PathBuf,
}

impl TempDir {
    /// The directory's path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.path);
    }
}

/// Creates a fresh, empty directory: `stac-test-<pid>-<nanos>-<n>` under `std::env::temp_dir()`.
/// The name is unique within the process (a counter) and across processes (the pid, and the
/// clock for a pid reused after a crash left a directory behind).
pub fn tempdir() -> std::io::Result<TempDir> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let base = std::env::temp_dir();
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    loop {
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let path = base.join(format!("stac-test-{}-{nanos}-{n}", std::process::id()));
        match std::fs::create_dir(&path) {
            Ok(()) => return Ok(TempDir { path }),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
}
