//! The pointseek learner: Rainbow updates on batches from the replay server, the target network,
//! checkpoints (in the format of `nets::checkpoint`) and the weight broadcast to the actors; and
//! the central inference service of `actors.inference = "central"` ([`inference`], `learner
//! infer`), which runs on the learner host. The supervised benchmarks and the discriminator's
//! training are the `supervised` crate (the only one that links HDF5).
//!
//! It runs as one process, on CUDA when available and on the CPU otherwise. It must not own replay
//! data (the replay server does) nor run the simulator (the actors do).
//!
//! ```no_run
//! let info = learner::TorchInfo::probe();
//! println!("{info}");
//! ```

pub mod bench;
pub mod chaos;
pub mod inference;
pub mod rainbow;
pub mod train;
#[cfg(test)]
mod unchanged_maths;

use serde::Serialize;

/// glibc's `malloc` thresholds [`tune_allocator`] sets: blocks up to this
/// many bytes come from the heap instead of a fresh `mmap` of their own (32 MiB, glibc's largest).
pub const MMAP_THRESHOLD: i32 = 32 << 20;
/// Free memory at the top of a heap that glibc keeps instead of returning it to the kernel.
pub const TRIM_THRESHOLD: i32 = 1 << 30;

/// Keeps libtorch's CPU tensors (every op's result is a fresh allocation) in memory the process
/// already has: with glibc's defaults each update's large blocks are mapped and unmapped again and
/// a second thread's arena is trimmed after every free, so pages are faulted in over and over.
/// Fixed thresholds ([`MMAP_THRESHOLD`], [`TRIM_THRESHOLD`]) end that; it changes no value, and
/// the cost is that memory freed by a forward stays with the process. Why and what it measured:
/// `docs/performance.md`, "The allocator". Returns whether glibc took both (always `false` on
/// other C libraries). The processes call it through [`configure_allocator`].
pub fn tune_allocator() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: `mallopt` only sets glibc's malloc parameters (under the allocator's own lock),
        // and both values are within the ranges glibc documents (the mmap threshold at most
        // 32 MiB on 64-bit systems).
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// `learner.tune_allocator`: [`tune_allocator`] when it is on (the learner, its benchmark and the
/// inference service call this once they have their config).
pub fn configure_allocator(cfg: &common::config::Config) {
    if cfg.learner.tune_allocator && !tune_allocator() {
        tracing::debug!("the C library's allocator is left as it is (glibc's thresholds not set)");
    }
}

/// What libtorch this process runs on.
#[derive(Debug, Clone, Serialize)]
pub struct TorchInfo {
    /// pointseek's version.
    pub pointseek: &'static str,
    /// The tch crate's version.
    pub tch: &'static str,
    /// The libtorch version torch-sys was built against.
    pub libtorch: &'static str,
    /// Whether a CUDA device is usable.
    pub cuda_available: bool,
    /// CUDA devices visible.
    pub cuda_devices: i64,
    /// Whether cuDNN is usable.
    pub cudnn_available: bool,
    /// libtorch intra-op threads.
    pub threads: i32,
}

impl TorchInfo {
    /// Asks libtorch.
    pub fn probe() -> TorchInfo {
        TorchInfo {
            pointseek: env!("CARGO_PKG_VERSION"),
            tch: "0.27.0",
            libtorch: "2.15.0",
            cuda_available: tch::Cuda::is_available(),
            cuda_devices: tch::Cuda::device_count(),
            cudnn_available: tch::Cuda::cudnn_is_available(),
            threads: tch::get_num_threads(),
        }
    }
}

impl std::fmt::Display for TorchInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "pointseek {}", self.pointseek)?;
        writeln!(f, "tch       {}", self.tch)?;
        writeln!(f, "libtorch  {}", self.libtorch)?;
        writeln!(
            f,
            "cuda      {} ({} device(s), cudnn {})",
            self.cuda_available, self.cuda_devices, self.cudnn_available
        )?;
        write!(f, "threads   {}", self.threads)
    }
}

/// Serialises the unit tests that seed or draw from libtorch's one global CPU generator: run on
/// parallel threads, a test's draws would otherwise depend on the interleaving (a flaky
/// bit-identity assertion).
#[cfg(test)]
pub(crate) fn torch_test_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}
