//! `actor`: the rollout actor of a run, on top of the simulator (`sim`): the process that plays
//! ε-greedy episodes with the network and sends their transitions to the replay server.
//!
//! - [`rollout`]: the distributed system's rollout actor (ε-greedy with the network, collision-free
//!   exploration, n-step transitions to the replay server, episode metrics, restartable), its
//!   [`adder`] (the n-step assembly and the collision-free rule, a pure state machine) and its
//!   [`episodes`] log;
//! - [`qpolicy`]: the trained network's greedy policy and its Q diagnostics (the rollout acts
//!   through it, and so does the evaluation in the `eval` crate);
//! - [`labeler`]: the discriminator plugged into the simulator's reward through
//!   [`sim::env::Labeler`]; [`collect`] gathers its labelled training data in worker processes
//!   that stream JSON lines ([`workers`], which the evaluation uses too).
//!
//! What looks at what a run learned — the paired evaluation, validation curves, the paper's
//! figures and report, the `actor` command itself — is the `eval` crate; nothing here draws.
//! Checkpoints and the discriminator's model and shards come from `nets` (the learner writes
//! them); this crate does not depend on the learner.

pub mod adder;
pub mod collect;
pub mod episodes;
pub mod labeler;
pub mod qpolicy;
pub mod rollout;
pub mod workers;
