//! The shared vocabulary of pointseek: what every process agrees on.
//!
//! - [`config`]: the one [`config::Config`] of a run (presets `cpu` and `paper`, TOML files,
//!   `--set key=value` overrides, validation naming the field and its origin);
//! - [`action`]: the six actions and their network indices (the one action count);
//! - [`cloud`]: point-cloud operations on plain arrays (voxel filter, agent frame, padding);
//! - [`error`]: the one I/O error, with the file it happened on ([`error::PathIo`]);
//! - [`f16`](mod@f16): f16 ⇄ f32 conversion of whole slices (the replay store's and batches' clouds);
//! - [`metrics`]: CSV and TensorBoard event files of a run directory;
//! - [`run`]: the run directory layout, ready markers, atomic writes, the stop flag;
//! - [`retry`]: the exponential backoff of clients waiting for a restarted replay server;
//! - [`seeds`]: validation and test seeds, the `--test` guard and the test-use log;
//! - [`provenance`]: commit, dirty tree, preset, overrides and machine load of a result;
//! - [`stats`]: confidence intervals, the paired t-test and the Wilcoxon signed-rank test;
//! - [`logging`]: tracing set-up shared by every binary (human-readable or JSON).
//!
//! This crate must not depend on libtorch, iceoryx2 or the simulator: every other crate links it,
//! the simulator and the transport build on it (the messages' byte layouts are `transport::wire`).
//!
//! ```
//! let cfg = common::config::Config::default();
//! assert_eq!(cfg.env.episode_steps, 100);
//! ```

pub mod action;
pub mod cloud;
pub mod config;
pub mod error;
pub mod f16;
pub mod logging;
pub mod metrics;
pub mod provenance;
pub mod retry;
pub mod run;
pub mod seeds;
pub mod stats;
