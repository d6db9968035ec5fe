//! `actor`: pointseek's rollout actors on top of the simulator (`sim`), and the evaluation of what
//! they learned.
//!
//! - [`rollout`]: the distributed system's rollout actor (ε-greedy with the network, collision-free
//!   exploration, n-step transitions to the replay server, episode metrics, restartable), its
//!   [`adder`] (the n-step assembly and the collision-free rule, a pure state machine);
//! - [`qpolicy`]: the trained network's greedy policy and its Q diagnostics;
//!   [`evaluate`]: the paired evaluation of a checkpoint against the greedy oracle and random
//!   (confidence intervals, paired tests, Q diagnostics); [`curve`]: a run's validation curve (the
//!   plain greedy policy at its checkpoints against the oracle); [`report`] and [`figures`]: the
//!   paper's figures (Fig. 3–5), Table 1 and a Markdown summary.
//!
//! The discriminator plugs into the simulator's reward through [`sim::env::Labeler`] ([`labeler`]);
//! [`collect`] gathers its labelled training data and [`inspect`] shows where it errs. [`evaluate`]
//! and [`collect`] spread their work over worker processes that stream JSON lines ([`workers`]).
//! Checkpoints and the discriminator's model and shards come from `nets` (the learner writes
//! them); this crate does not depend on the learner. The learnability probe, which needs both the
//! simulator and the learner, is the `probe` crate.

pub mod adder;
pub mod collect;
pub mod curve;
pub mod episodes;
pub mod evaluate;
pub mod figures;
pub mod inspect;
pub mod labeler;
pub mod qpolicy;
pub mod report;
pub mod rollout;
pub mod workers;
