//! The update on two threads (`learner.overlap_next`): the forwards over the next observations
//! beside the training forward, bitwise the sequential update.

use tch::Tensor;

use nets::{Input, Network};
use transport::wire::Batch;

use super::*;

/// An update's forwards over the next observations (online and target network, inference mode).
pub(super) struct NextForwards<'a> {
    pub(super) online: &'a Network,
    pub(super) target: &'a Network,
    pub(super) next: &'a Input,
}

impl NextForwards<'_> {
    /// The online and/or the target network's distributions; both share the first stage's K-NN
    /// when it keeps every point.
    pub(super) fn run(&self, online: bool, target: bool) -> Result<(Option<Tensor>, Option<Tensor>), TrainError> {
        let prepared = if online && target { self.online.prepare(self.next)? } else { nets::Prepared::default() };
        let online_next =
            if online { Some(self.online.forward_rl_prepared(self.next, false, &prepared)?.probs()) } else { None };
        let target_next =
            if target { Some(self.target.forward_rl_prepared(self.next, false, &prepared)?.probs()) } else { None };
        Ok((online_next, target_next))
    }
}

/// The weight-independent work for the batch the next update is expected on, done during this
/// one ([`Learner::update_ahead`]).
pub(super) struct Ahead {
    /// [`next_fingerprint`] of that batch.
    pub(super) next_fingerprint: u64,
    /// The target network's distributions over its next observations (none after a target copy).
    pub(super) target_next: Option<Tensor>,
    /// [`obs_fingerprint`] of that batch.
    pub(super) obs_fingerprint: u64,
    /// The online network's first-stage K-NN of its observations.
    pub(super) obs_prepared: Option<nets::Prepared>,
}

/// A fingerprint of clouds (points and counts): what the work done ahead for them depends on.
pub(super) fn clouds_fingerprint(points: &[f32], counts: &[u32]) -> u64 {
    common::run::fnv1a64_words(points.iter().map(|x| x.to_bits()).chain(counts.iter().copied()))
}

/// [`clouds_fingerprint`] of a batch's next observations.
pub(super) fn next_fingerprint(batch: &Batch) -> u64 {
    clouds_fingerprint(&batch.next_obs, &batch.next_num_points)
}

/// [`clouds_fingerprint`] of a batch's observations.
pub(super) fn obs_fingerprint(batch: &Batch) -> u64 {
    clouds_fingerprint(&batch.obs, &batch.obs_num_points)
}

/// Runs `work` on a second thread while this one runs `here`, and returns both results. The
/// thread uses this one's libtorch thread count (OpenMP's is per thread) and, inside a
/// [`nets::flops::count`], its FLOPs are counted into this thread's. A panic on it is resumed here.
pub(super) fn beside<A: Send, B>(work: impl FnOnce() -> A + Send, here: impl FnOnce() -> B) -> (A, B) {
    let threads = tch::get_num_threads();
    let counting = nets::flops::counting();
    let ((a, flops), b) = std::thread::scope(|s| {
        let handle = s.spawn(move || {
            tch::set_num_threads(threads);
            if counting { nets::flops::count(work) } else { (work(), nets::flops::Flops::default()) }
        });
        let b = here();
        (handle.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)), b)
    });
    nets::flops::add_counted(flops);
    (a, b)
}

/// [`NextForwards`] handed to the thread beside the training forward.
pub(super) struct SendNextForwards<'a>(pub(super) NextForwards<'a>);

/// The next batch's work handed to the thread beside the backward: the target forward over its
/// next observations (when `target`) and the K-NN of its observations (`Network::prepare` of the
/// online network, which reads the input and the network's configuration, no tensor of it).
pub(super) struct SendAhead<'a> {
    pub(super) forwards: NextForwards<'a>,
    pub(super) obs: &'a Input,
    pub(super) target: bool,
}

// SAFETY: tch's `Tensor` is `Send` but not `Sync`, so shared references to the networks and the
// input cannot cross threads by themselves. The other thread only reads them: inference forwards
// under `no_grad` read weights, batch-norm and spectral-norm buffers and the input, and write only
// tensors they create. The training forward beside it (`Learner::overlapped_forwards`) never
// writes a tensor it reads before the join (`beside` joins inside a scope, before the borrows
// end): it reads the same weights and input and records them in its autograd graph (atomic
// reference counts), and its buffer writes are held back (`defer_buffer_writes`) until the join.
// libtorch allows concurrent reads of a tensor.
unsafe impl Send for SendNextForwards<'_> {}

// SAFETY: as for `SendNextForwards`. This thread reads the target network, the two inputs and the
// online network's configuration (`Network::prepare` reads no tensor of the network). The
// backward and Adam beside it (`Learner::update_ahead`) write the online network's gradients and
// weights only, and the target network's copy from the online one comes after the join.
unsafe impl Send for SendAhead<'_> {}
