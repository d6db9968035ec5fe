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
