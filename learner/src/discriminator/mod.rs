//! The discriminator (paper §4.5, §5): the EncDec-CSS+Segm network that labels each point of a
//! cloud as target or background, so that the reward of eq. (1) can be computed without the
//! simulator's ground truth.
//!
//! * [`shards`]: the labelled clouds `actor collect` writes (safetensors shards and a manifest).
//! * [`metrics`]: accuracy, per-class precision/recall/IoU and wrong points per cloud, padding
//!   excluded.
//! * [`train`]: `learner train-discriminator` on the shared loop of [`crate::fit`].
//! * [`model`]: a trained discriminator loaded for inference (checked against the config that
//!   uses it) and the labelling of whole clouds in batches.

pub mod metrics;
pub mod model;
pub mod shards;
pub mod train;
