//! The `stac` binary: see `stac --help`.

use std::process::ExitCode;

/// glibc's malloc returns freed memory at the top of the heap to the system (trim) and
/// serves blocks above 128 KiB by mmap; a batch of MPC solutions (about 46 KB each, 2048
/// of them) is allocated and freed every step, so both make every batch fault its pages in
/// again. Keeping the memory (no trim, no mmap for mid-sized blocks) measured 10–20 %
/// faster `stac bench mpc` (README). Only the binary does this; the library leaves the
/// allocator alone.
fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before any threads start.
    unsafe {
        if std::env::var_os("STAC_DEFAULT_MALLOC").is_none() {
            libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
            libc::mallopt(libc::M_MMAP_THRESHOLD, 64 << 20);
            libc::mallopt(libc::M_TOP_PAD, 64 << 20);
        }
    }
}

fn main() -> ExitCode {
    tune_allocator();
    match stac_mpc::cli::run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
