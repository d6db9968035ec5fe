//! `actor`: pointseek's simulator of active target search and coverage (paper §3), its baselines,
//! the rollout actors built on it, and the evaluation of what they learned.
//!
//! - [`scenario`]: scenes as data (TOML: walls, floor, targets with randomisation ranges), validated;
//!   built-ins `three-rooms` (the paper's) and `one-room` (the earlier paper's two cylinders);
//! - [`scene`]: one episode's geometry as a parry3d compound, movement table, coverage reference;
//! - [`sensor`]: the horizontal depth camera, ray cast with parry3d, returns labelled by ground truth;
//! - [`env`]: the MDP: 6 agent-frame actions ([`common::action::Action`]), collisions, voxel-filtered cloud, agent-frame
//!   observation capped and zero-padded to `n`, reward eq. (1) through a [`env::Labeler`];
//! - [`policy`]: the random and greedy baselines; [`simulate`]: running episodes, summaries, PLY/PNG;
//!   [`bench`]: the sensor/ray-casting/voxel/step benchmark;
//! - [`rollout`]: the distributed system's rollout actor (ε-greedy with the network, collision-free
//!   exploration, n-step transitions to the replay server, episode metrics, restartable), its
//!   [`adder`] (the n-step assembly and the collision-free rule, a pure state machine);
//!   [`evaluate`]: the paired evaluation of a checkpoint against the greedy oracle and random
//!   (confidence intervals, paired tests, Q diagnostics); [`report`] and [`figures`]: the paper's
//!   figures (Fig. 3–5), Table 1 and a Markdown summary.
//!
//! The simulator modules use no libtorch (only [`rollout`] runs the network, through `nets`); the
//! discriminator plugs into the reward through [`env::Labeler`] ([`labeler`]); [`collect`]
//! gathers its labelled training data and [`inspect`] shows where it errs. [`evaluate`] and
//! [`collect`] spread their work over worker processes that stream JSON lines ([`workers`]).
//! Lengths are in cells. Checkpoints and the discriminator's model and shards come from `nets`
//! (the learner writes them); this crate does not depend on the learner. The learnability probe,
//! which needs both the simulator and the learner, is the `probe` crate.
//!
//! ```
//! use actor::env::{Action, Env};
//! use actor::policy::{GreedyPolicy, Policy};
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

pub mod adder;
pub mod bench;
pub mod collect;
pub mod env;
pub mod evaluate;
pub mod figures;
pub mod inspect;
pub mod labeler;
pub mod policy;
pub mod report;
pub mod rollout;
pub mod scenario;
pub mod scene;
pub mod sensor;
pub mod simulate;
pub mod workers;
