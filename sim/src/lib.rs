//! `sim`: pointseek's simulator of active target search and coverage (paper §3) and its baselines,
//! with no libtorch and no shared memory, so anything that only wants to simulate (a benchmark, a
//! data collector, a Python binding) can take it alone.
//!
//! - [`scenario`]: scenes as data (TOML: walls, floor, targets with randomisation ranges), validated;
//!   built-ins `three-rooms` (the paper's) and `one-room` (the earlier paper's two cylinders);
//! - [`scene`]: one episode's geometry as a parry3d compound, movement table, coverage reference;
//! - [`sensor`]: the horizontal depth camera, ray cast with parry3d, returns labelled by ground truth;
//! - [`env`](mod@env): the MDP: 6 agent-frame actions ([`common::action::Action`]), collisions, voxel-filtered
//!   cloud, agent-frame observation capped and zero-padded to `n`, reward eq. (1) through a
//!   [`env::Labeler`] (ground truth: [`env::Oracle`]; the discriminator plugs in from `actor`);
//! - [`policy`]: the [`policy::Policy`] interface, the random and greedy baselines, the revisit rule;
//! - [`agent`]: the one environment loop ([`agent::run_episode`]) and the [`agent::Actor`] it drives
//!   (training's rollout actor, evaluation, the baselines and data collection);
//! - [`simulate`]: running episodes, summaries, PLY/PNG; [`bench`](mod@bench): the sensor/ray-casting/voxel/step
//!   benchmark.
//!
//! Lengths are in cells.
//!
//! ```
//! use sim::env::{Action, Env};
//! use sim::policy::{GreedyPolicy, Policy};
//! let mut cfg = common::config::Config::default(); // cpu preset, three-room scene
//! cfg.reward.labels = common::config::LabelSource::Oracle; // (the preset's own: the discriminator)
//! let mut env = Env::from_config(&cfg).unwrap();
//! env.reset(7);
//! let obs = env.observation();
//! assert_eq!(obs.points.len(), cfg.cloud.max_points * 3);
//! let mut greedy = GreedyPolicy::new(7);
//! let t = greedy.step(&mut env);
//! assert!(t.reward >= 0.0 && !t.collided);
//! assert!(env.legal_mask()[Action::RotateCcw.index()]); // rotations never collide
//! ```

pub mod agent;
pub mod bench;
pub mod env;
pub mod policy;
pub mod scenario;
pub mod scene;
pub mod sensor;
pub mod simulate;
#[cfg(test)]
mod tests;
#[cfg(feature = "draw")]
mod top_view;
