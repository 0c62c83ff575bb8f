//! The `stac` binary: see `stac --help`.

use std::process::ExitCode;

/// glibc's malloc returns freed memory at the top of the heap to the system (trim) and
/// serves blocks above 128 KiB by mmap; a batch of MPC solutions (one mid-sized block per
/// problem) is allocated and freed every step, so both make every batch fault its pages in
/// again. Keeping the memory (no trim, no mmap for mid-sized blocks) makes `stac bench mpc`
/// faster (docs/performance.md, "Memory and threads in the binary"). Only the binary does
/// this; the library leaves the allocator alone.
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

/// matrixmultiply (Burn's NdArray matmul) splits one product over its own helper thread
/// unless `MATMUL_NUM_THREADS` says otherwise; the trainer already runs its chunks on
/// every core (`ppo.rollout_chunks`, `ppo.update_chunks`), and the helper then only
/// competes with them and slows the update (docs/training.md, "Both cores"). A value the
/// user sets is kept. Only the binary does this.
fn single_threaded_matmul() {
    if std::env::var_os("MATMUL_NUM_THREADS").is_none() {
        // SAFETY: called first thing in main, before any other thread exists.
        unsafe { std::env::set_var("MATMUL_NUM_THREADS", "1") };
    }
}

/// A panic is a bug in stac, not the user's doing: say so in one line (the backtrace only
/// with `RUST_BACKTRACE` set).
fn one_line_panics() {
    if std::env::var_os("RUST_BACKTRACE").is_some() {
        return;
    }
    std::panic::set_hook(Box::new(|info| {
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown panic".into());
        let at = info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
        eprintln!("error: internal error in stac ({msg}{at}); please report it with the command you ran (RUST_BACKTRACE=1 shows where)");
    }));
}

/// Output piped into a program that stops reading (`stac eval … | head`) ends stac
/// quietly, as it does any Unix tool, instead of a panic in `println!`.
fn default_sigpipe() {
    #[cfg(unix)]
    // SAFETY: restores the default disposition of one signal before any threads start.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> ExitCode {
    tune_allocator();
    single_threaded_matmul();
    default_sigpipe();
    one_line_panics();
    // Joins the MPI job under `mpirun` (feature `mpi`); finalises it when dropped.
    let _mpi = match stac_mpc::dist::init() {
        Ok(g) => g,
        Err(e) => {
            eprintln!("error: {e:#}");
            return ExitCode::FAILURE;
        }
    };
    match stac_mpc::cli::run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
