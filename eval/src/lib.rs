//! `eval`: pointseek's lab bench — what looks at what a run learned, and the `actor`, `report` and
//! `plot` commands.
//!
//! - [`evaluate`]: the paired evaluation of a checkpoint against the greedy oracles and random
//!   (confidence intervals, paired tests, Q diagnostics), in worker processes
//!   (`actor::workers`);
//! - [`curve`]: a run's validation curve (the plain greedy policy at its checkpoints against the
//!   oracle);
//! - [`report`] and [`figures`]: the paper's figures (Fig. 3–5), Table 1 and a Markdown summary;
//!   [`figures::LearningCurves`] is the one learning-curve plot (`report`'s Fig. 3 left and
//!   `plot`'s curve of one run), read from the metrics CSVs with `common::metrics::read_column`;
//! - [`inspect`]: where the discriminator errs, on data gathered by `actor::collect`.
//!
//! The `actor` command (`src/bin/actor/`) lives here because most of its subcommands are the lab
//! bench; `actor run`, the run's actor process, is `actor::rollout`. The learnability probe,
//! which needs both the simulator and the learner, is the `probe` crate.

pub mod curve;
pub mod evaluate;
pub mod figures;
pub mod inspect;
pub mod report;
