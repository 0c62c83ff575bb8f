//! Data-parallel training across processes (Cargo feature `mpi`; `mpirun -n K stac train …`,
//! docs/training.md, "Several processes (MPI)").
//!
//! The transport is MPI (the `mpi` crate over the system's Open MPI). The design keeps every
//! rank's run state *replicated* and splits only the expensive work:
//! - **Rollout.** Every rank holds all N environments and steps the simulator for all of
//!   them (cheap against the network and the MPC: `stac bench env` / `stac bench
//!   train`); the policy (the network and the
//!   MPC solve) is evaluated on rank r's contiguous share of the environments only, and
//!   the means and values are all-gathered (5 floats per environment and step). Every
//!   rank then draws the same exploration noise from the same stream, steps the same
//!   environments with the same streams and updates the same normalisers, so the
//!   environments, the RNG streams, the observation and return normalisers and the
//!   rollout buffers are bit-identical on every rank and equal to one process's: each
//!   row of the policy is computed by one pass that works row by row.
//! - **Update.** The minibatch permutation comes from the shared stream; rank r computes
//!   the loss gradient of its contiguous share of each minibatch's rows (its share m_r/m of
//!   the minibatch means, advantages normalised over the whole minibatch as in one
//!   process), rank 0 adds the entropy and the regulariser (on the minibatch's first
//!   `reg_samples` rows, rank 0's, as in one process), and the gradients (and the
//!   regulariser's own, for `two-adam`) are summed by an all-reduce. Every rank clips
//!   and steps its Adam state on the same sum, so the parameters stay identical. The
//!   preset's chunks per minibatch are shared among the ranks: when their count is the
//!   job's size (the CPU presets' 2 chunks on 2 ranks) each rank's chunk is one process's
//!   and the run is bit-identical to one process's; otherwise it equals it to f32
//!   rounding per step (the sum's order differs), which 100 Adam steps per iteration
//!   amplify as any change of the chunk count does.
//! - **Output and resume.** Rank 0 alone writes the log, the checkpoint and the plots and
//!   prints; the others' stdout is closed. Since the state is replicated, a checkpoint is
//!   complete without gathering, and `mpirun -n K stac train --resume DIR` loads it on
//!   every rank (any K). MPI ends a job when one of its processes dies, so a killed
//!   worker stops the run; the last checkpoint is written atomically by rank 0 and the
//!   resume continues from it.

use std::ops::Range;
use std::sync::OnceLock;

/// This process's place in the job.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dist {
    /// Rank, 0-based.
    pub rank: usize,
    /// Processes in the job.
    pub size: usize,
}

static CURRENT: OnceLock<Dist> = OnceLock::new();

/// Nanoseconds this process spent in collective calls (waits for slower ranks included).
static COLLECTIVE_NS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
/// Bytes this process gave to collective calls.
static COLLECTIVE_BYTES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Seconds spent in collective calls so far and the bytes sent into them.
pub fn collective_totals() -> (f64, u64) {
    use std::sync::atomic::Ordering::Relaxed;
    (COLLECTIVE_NS.load(Relaxed) as f64 * 1e-9, COLLECTIVE_BYTES.load(Relaxed))
}

/// Runs a collective call `f` that gives `bytes`, counting its time.
#[cfg(feature = "mpi")]
fn timed<T>(bytes: usize, f: impl FnOnce() -> T) -> T {
    use std::sync::atomic::Ordering::Relaxed;
    let t = std::time::Instant::now();
    let out = f();
    COLLECTIVE_NS.fetch_add(t.elapsed().as_nanos() as u64, Relaxed);
    COLLECTIVE_BYTES.fetch_add(bytes as u64, Relaxed);
    out
}

/// Keeps MPI initialised while it lives (drop finalises it); hold it in `main`.
pub struct Guard {
    #[cfg(feature = "mpi")]
    _universe: Option<mpi::environment::Universe>,
}

/// The job size that a launcher set in the environment (Open MPI, MPICH/PMI), if any.
fn launched_size() -> Option<usize> {
    ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_SIZE"].iter().find_map(|k| std::env::var(k).ok()).and_then(|v| v.parse().ok())
}

/// Joins the MPI job when the process was started by a launcher (`mpirun`), else runs as
/// one process. Without the `mpi` feature, a launch of several processes is an error that
/// says how to build one that can.
pub fn init() -> anyhow::Result<Guard> {
    #[cfg(feature = "mpi")]
    {
        use mpi::traits::Communicator;
        if launched_size().is_some() {
            let (universe, _) = mpi::initialize_with_threading(mpi::Threading::Funneled)
                .ok_or_else(|| anyhow::anyhow!("MPI was already initialised in this process"))?;
            let world = universe.world();
            let d = Dist { rank: world.rank() as usize, size: world.size() as usize };
            let _ = CURRENT.set(d);
            if d.rank > 0 {
                silence_stdout();
            }
            return Ok(Guard { _universe: Some(universe) });
        }
        let _ = CURRENT.set(Dist::SINGLE);
        Ok(Guard { _universe: None })
    }
    #[cfg(not(feature = "mpi"))]
    {
        if let Some(n) = launched_size().filter(|n| *n > 1) {
            anyhow::bail!(
                "started as one of {n} MPI processes, but this stac was built without the `mpi` feature: \
                 build it with `cargo build --release --features mpi` (needs Open MPI: Debian's openmpi-bin, libopenmpi-dev and libclang-dev)"
            );
        }
        let _ = CURRENT.set(Dist::SINGLE);
        Ok(Guard {})
    }
}

/// Closes a follower rank's stdout (rank 0 prints for the job).
#[cfg(feature = "mpi")]
fn silence_stdout() {
    use std::os::fd::AsRawFd;
    if let Ok(null) = std::fs::OpenOptions::new().write(true).open("/dev/null") {
        // SAFETY: dup2 on two open descriptors; the file stays open through the duplicate.
        unsafe {
            libc::dup2(null.as_raw_fd(), 1);
        }
    }
}

impl Dist {
    /// One process.
    pub const SINGLE: Dist = Dist { rank: 0, size: 1 };

    /// This process's place ([`init`]; one process if it was not called).
    pub fn current() -> Dist {
        *CURRENT.get().unwrap_or(&Dist::SINGLE)
    }

    /// Rank 0: it writes and prints for the job.
    pub fn is_root(&self) -> bool {
        self.rank == 0
    }

    /// More than one process.
    pub fn is_parallel(&self) -> bool {
        self.size > 1
    }

    /// Rank r's contiguous share of n rows: [r n / K, (r + 1) n / K).
    pub fn share(&self, n: usize) -> Range<usize> {
        share(self.rank, self.size, n)
    }

    /// Waits for every rank.
    pub fn barrier(&self) {
        #[cfg(feature = "mpi")]
        if self.is_parallel() {
            use mpi::traits::CommunicatorCollectives;
            timed(0, || mpi::topology::SimpleCommunicator::world().barrier());
        }
    }

    /// The rows of every rank's share of n rows of `width` values, concatenated in rank
    /// order (each rank gives `local`, its share's rows).
    pub fn all_gather(&self, local: &[f32], n: usize, width: usize) -> Vec<f32> {
        assert_eq!(local.len(), self.share(n).len() * width, "rank {}: {} values for its share of {n} rows × {width}", self.rank, local.len());
        if !self.is_parallel() {
            return local.to_vec();
        }
        #[cfg(feature = "mpi")]
        {
            use mpi::datatype::PartitionMut;
            use mpi::traits::CommunicatorCollectives;
            let counts: Vec<i32> = (0..self.size).map(|r| (share(r, self.size, n).len() * width) as i32).collect();
            let displs: Vec<i32> = (0..self.size).map(|r| (share(r, self.size, n).start * width) as i32).collect();
            let mut out = vec![0f32; n * width];
            let mut part = PartitionMut::new(&mut out[..], &counts[..], &displs[..]);
            timed(local.len() * 4, || mpi::topology::SimpleCommunicator::world().all_gather_varcount_into(local, &mut part));
            out
        }
        #[cfg(not(feature = "mpi"))]
        unreachable!("a parallel job needs the mpi feature")
    }

    /// Sums `buf` over the ranks, in place (every rank gets the sum): f64 figures, f32
    /// gradients.
    pub fn all_reduce_sum<T: Element>(&self, buf: &mut [T]) {
        if !self.is_parallel() {
            return;
        }
        #[cfg(not(feature = "mpi"))]
        unreachable!("a parallel job needs the mpi feature ({} values)", buf.len());
        #[cfg(feature = "mpi")]
        {
            use mpi::collective::SystemOperation;
            use mpi::traits::CommunicatorCollectives;
            let local = buf.to_vec();
            timed(std::mem::size_of_val(buf), || mpi::topology::SimpleCommunicator::world().all_reduce_into(&local[..], buf, SystemOperation::sum()));
        }
    }

    /// The largest `x` over the ranks.
    pub fn all_reduce_max(&self, x: f64) -> f64 {
        if !self.is_parallel() {
            return x;
        }
        #[cfg(feature = "mpi")]
        {
            use mpi::collective::SystemOperation;
            use mpi::traits::CommunicatorCollectives;
            let mut out = x;
            timed(8, || mpi::topology::SimpleCommunicator::world().all_reduce_into(&x, &mut out, SystemOperation::max()));
            out
        }
        #[cfg(not(feature = "mpi"))]
        x
    }
}

/// A number the ranks can sum.
#[cfg(feature = "mpi")]
pub trait Element: Copy + mpi::traits::Equivalence {}
/// A number the ranks can sum.
#[cfg(not(feature = "mpi"))]
pub trait Element: Copy {}
impl Element for f32 {}
impl Element for f64 {}

/// Rank r's contiguous share of n rows among k: [r n / k, (r + 1) n / k).
pub fn share(rank: usize, size: usize, n: usize) -> Range<usize> {
    rank * n / size..(rank + 1) * n / size
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shares_cover_the_rows_once_in_order() {
        for (n, k) in [(32, 2), (33, 2), (7, 3), (2, 5), (2048, 64)] {
            let parts: Vec<Range<usize>> = (0..k).map(|r| share(r, k, n)).collect();
            assert_eq!(parts[0].start, 0);
            assert_eq!(parts[k - 1].end, n);
            assert!(parts.windows(2).all(|w| w[0].end == w[1].start), "{parts:?}");
            let (lo, hi) = (parts.iter().map(|p| p.len()).min().unwrap(), parts.iter().map(|p| p.len()).max().unwrap());
            assert!(hi - lo <= 1, "unbalanced: {parts:?}");
        }
    }

    #[test]
    fn one_process_gathers_and_reduces_to_itself() {
        let d = Dist::SINGLE;
        assert_eq!(d.all_gather(&[1.0, 2.0], 1, 2), vec![1.0, 2.0]);
        let mut v = [1.5, -2.0];
        d.all_reduce_sum(&mut v);
        assert_eq!(v, [1.5, -2.0]);
        assert_eq!(d.all_reduce_max(3.0), 3.0);
    }
}
