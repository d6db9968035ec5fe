//! The Rainbow learner (paper §4–5; ARCHITECTURE.md, steps 8–11): distributional C51 with the categorical projection,
//! dueling, double-Q targets from a target network, n-step returns (assembled by the actors),
//! importance-sampling weights and priorities from the replay server, the paper's L2 loss or the
//! cross-entropy, Adam with gradient-norm clipping, target copies every N updates.
//!
//! [`Learner`] holds the networks and the optimizer and performs one update on a [`Batch`](transport::wire::Batch);
//! [`run`] drives it against a replay server through a [`LearnerClient`](transport::client::LearnerClient): sample, update, send
//! priorities, publish versioned weights (with the global ε) every `learner.publish_every`
//! updates, write metrics, checkpoint every `learner.checkpoint_minutes` and at shutdown.

use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

use common::config::Config;
use nets::checkpoint::{GroupError, LoadError};
use transport::client::LearnerSampleError;

mod overlap;
mod training;
mod update;

pub use training::{PROVENANCE_FILE, RunLimits, open, published_path, run};
pub use update::Learner;

/// Columns of `metrics/learner.csv`.
pub const LEARNER_COLUMNS: &[&str] = &[
    "update",
    "loss",
    "mean_q",
    "grad_norm",
    "updates_per_second",
    "env_steps_per_second",
    "samples_per_insert",
    "epsilon",
    "episodes",
    "policy_version",
    "wall_seconds",
    "sample_ms",
    "update_ms",
    "lr",
];

/// Why training stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A network could not be built or run.
    #[error(transparent)]
    Net(#[from] nets::NetError),
    /// libtorch failed.
    #[error(transparent)]
    Torch(#[from] tch::TchError),
    /// Sampling from the replay server failed in a way a retry does not mend.
    #[error("sampling a batch from the replay server")]
    Sample(#[source] LearnerSampleError),
    /// The batch does not fit the network.
    #[error("bad batch: {0}")]
    Batch(String),
    /// A checkpoint could not be written.
    #[error(transparent)]
    Save(#[from] nets::checkpoint::SaveError),
    /// `--resume` found no usable checkpoint.
    #[error(transparent)]
    Load(#[from] LoadError),
    /// A checkpoint's network group does not fit the networks.
    #[error("checkpoint")]
    RestoreGroup(#[from] GroupError),
    /// A checkpoint's optimizer state does not fit the optimizer.
    #[error("checkpoint {0}")]
    Restore(String),
    /// A checkpoint's training state (counters) does not parse.
    #[error("checkpoint state")]
    RestoreState(#[source] serde_json::Error),
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
    /// CUDA was asked for and is not usable.
    #[error("{0} (learner info tells more)")]
    NoCuda(#[from] nets::optim::NoCuda),
}

/// Counters that a resume continues.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    /// Learner updates done.
    pub updates: u64,
    /// Newest published policy version.
    pub policy_version: u64,
    /// Episodes finished by all actors (the ε schedule's position).
    pub episodes: u64,
    /// Environment steps by all actors.
    pub env_steps: u64,
    /// Transitions sent by all actors.
    pub transitions: u64,
    /// Seconds trained over all sessions of the run.
    pub wall_seconds: f64,
    /// Master seed.
    pub seed: u64,
}

/// What one update measured, as tensors on the learner's device. The update reads none of them
/// back to the host (each read is a device synchronisation; on a GPU it stalls the queue, and it
/// would keep a CUDA graph from capturing the update): the caller reads what it needs when it
/// needs it — the training loop the priorities after each update, the means once per log interval
/// ([`UpdateStats::scalars`] summed on the device).
#[derive(Debug)]
pub struct UpdateStats {
    /// Batch loss (IS-weighted mean), 0-d.
    pub loss: Tensor,
    /// Mean Q of the taken actions, 0-d.
    pub mean_q: Tensor,
    /// Gradient norm before clipping, 0-d.
    pub grad_norm: Tensor,
    /// New priorities of the batch's items, `[B]` in f64.
    pub priorities: Tensor,
}

impl UpdateStats {
    /// The loss, read to the host.
    pub fn loss(&self) -> f64 {
        self.loss.double_value(&[])
    }

    /// The mean Q of the taken actions, read to the host.
    pub fn mean_q(&self) -> f64 {
        self.mean_q.double_value(&[])
    }

    /// The gradient norm before clipping, read to the host.
    pub fn grad_norm(&self) -> f64 {
        self.grad_norm.double_value(&[])
    }

    /// The batch's new priorities, read to the host (the replay server's message).
    pub fn priorities(&self) -> Vec<f64> {
        Vec::<f64>::try_from(self.priorities.to_device(Device::Cpu)).expect("1-d f64 priorities")
    }

    /// `[loss, mean Q, gradient norm]` in f64 on the device, for sums over many updates.
    pub fn scalars(&self) -> Tensor {
        let f64 = |t: &Tensor| t.to_kind(tch::Kind::Double);
        Tensor::stack(&[f64(&self.loss), f64(&self.mean_q), f64(&self.grad_norm)], 0)
    }
}

/// The compute device for `cfg` ([`nets::optim::device`]).
pub fn device(cfg: &Config) -> Result<Device, TrainError> {
    Ok(nets::optim::device(cfg)?)
}
