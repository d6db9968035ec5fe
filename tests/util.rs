//! Helpers shared by the integration-test modules.
#![allow(dead_code)]

use std::path::PathBuf;

/// Path of a workspace binary built alongside this test binary (`actor`, `replay`, `learner`).
/// Cargo builds the workspace's binaries before integration tests of the same package only when
/// they are dependencies; the test command builds them first (`cargo build --workspace`).
pub fn bin(name: &str) -> PathBuf {
    let mut dir = std::env::current_exe().expect("test exe path");
    dir.pop(); // deps/
    if dir.ends_with("deps") {
        dir.pop();
    }
    let p = dir.join(name);
    assert!(p.exists(), "binary {} not built: run `cargo build --workspace` first", p.display());
    p
}

/// A name unique to this test process and call, for iceoryx2 services and temp files.
pub fn unique(prefix: &str) -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    format!("{prefix}-{}-{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed))
}

/// Seeds libtorch's global generator and holds it until the guard drops.
///
/// Tests of this binary run on parallel threads and libtorch has one global CPU generator: a
/// network built while another test seeds or draws from it gets weights that depend on the
/// interleaving, so a seed-dependent assertion flakes. Every test that initialises a network or
/// draws torch random numbers takes this guard first; within it, runs are deterministic.
pub fn torch_seeded(seed: i64) -> std::sync::MutexGuard<'static, ()> {
    static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());
    // A test that panicked while holding the guard does not make the others fail.
    let g = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    tch::manual_seed(seed);
    g
}
