//! The Rainbow learner (paper §4–5; ARCHITECTURE.md, steps 8–11): distributional C51 with the categorical projection,
//! dueling, double-Q targets from a target network, n-step returns (assembled by the actors),
//! importance-sampling weights and priorities from the replay server, the paper's L2 loss or the
//! cross-entropy, Adam with gradient-norm clipping, target copies every N updates.
//!
//! [`Learner`] holds the networks and the optimizer and performs one update on a [`Batch`];
//! [`run`] drives it against a replay server through a [`LearnerClient`]: sample, update, send
//! priorities, publish versioned weights (with the global ε) every `learner.publish_every`
//! updates, write metrics, checkpoint every `learner.checkpoint_minutes` and at shutdown.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn::VarStore};

use common::config::{Config, EpsilonMode};
use common::metrics::{CsvLog, EventWriter};
use common::retry::Backoff;
use common::run::RunDir;
use nets::{Input, Network};
use transport::Transport;
use transport::client::{LearnerClient, LearnerSampleError};
use transport::wire::{Batch, Weights};

use crate::rainbow::{self, Support};
use nets::checkpoint::{Checkpoint, CheckpointStore, GroupError, LoadError, network_fingerprint};
use nets::optim::{Adam, AdamConfig};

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
    /// Run-directory or metrics I/O on `path`.
    #[error("{path}")]
    Io {
        /// The file or directory.
        path: std::path::PathBuf,
        /// The error.
        source: std::io::Error,
    },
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

/// What one update measured.
#[derive(Debug, Clone, PartialEq)]
pub struct UpdateStats {
    /// Batch loss (IS-weighted mean).
    pub loss: f64,
    /// Mean Q of the taken actions.
    pub mean_q: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// New priorities of the batch's items.
    pub priorities: Vec<f64>,
}

/// The compute device for `cfg` ([`nets::optim::device`]).
pub fn device(cfg: &Config) -> Result<Device, TrainError> {
    Ok(nets::optim::device(cfg)?)
}

/// Online and target networks, the optimizer and the counters.
pub struct Learner {
    cfg: Config,
    device: Device,
    online_vs: VarStore,
    online: Network,
    target_vs: VarStore,
    target: Network,
    opt: Adam,
    support: Support,
    /// The target network's forward over the batch expected next ([`Learner::update_ahead`]).
    ahead: Option<Ahead>,
    /// Counters a resume continues.
    pub counters: Counters,
    /// Where the run came from (the run directory's `provenance.json`, else this process's),
    /// attached to every checkpoint with the load at the time.
    pub provenance: common::provenance::Provenance,
    /// Metric writes that failed this session (`metrics/learner.csv`, TensorBoard events), e.g.
    /// on a full disk: logged, counted here, and training goes on (metrics may be lost, training
    /// and checkpoints may not).
    pub metric_write_failures: u64,
    /// Weights not published because `learner.json` could not record their version (a full
    /// disk): the actors keep the previous weights until a later publish records.
    pub publishes_skipped: u64,
}

impl Learner {
    /// Fresh networks (target = online) for `cfg` on `device`.
    pub fn new(cfg: &Config, device: Device) -> Result<Learner, TrainError> {
        tch::manual_seed(cfg.run.seed as i64);
        let online_vs = VarStore::new(device);
        let online = Network::new(&(online_vs.root() / "net"), &cfg.network, cfg.run.seed)?;
        let mut target_vs = VarStore::new(device);
        let target = Network::new(&(target_vs.root() / "net"), &cfg.network, cfg.run.seed ^ 0x9e37)?;
        target_vs.copy(&online_vs)?;
        let opt = Adam::new(
            &online_vs,
            AdamConfig {
                lr: cfg.rainbow.lr,
                beta1: 0.9,
                beta2: 0.999,
                eps: cfg.rainbow.adam_eps,
                clip_norm: Some(cfg.rainbow.grad_clip),
            },
        );
        let support =
            Support::new(cfg.network.v_min as f64, cfg.network.v_max as f64, cfg.network.atoms as i64, device);
        Ok(Learner {
            cfg: cfg.clone(),
            device,
            online_vs,
            online,
            target_vs,
            target,
            opt,
            support,
            ahead: None,
            counters: Counters { seed: cfg.run.seed, ..Counters::default() },
            provenance: common::provenance::Provenance::now(cfg.preset.name(), None, &[], None),
            metric_write_failures: 0,
            publishes_skipped: 0,
        })
    }

    /// The online network's variables.
    pub fn online_vars(&self) -> &VarStore {
        &self.online_vs
    }

    /// The target network's variables.
    pub fn target_vars(&self) -> &VarStore {
        &self.target_vs
    }

    fn inputs(&self, points: &[f32], counts: &[u32], b: usize) -> Result<Input, TrainError> {
        let n = self.cfg.cloud.max_points;
        if points.len() != b * n * 3 || counts.len() != b {
            return Err(TrainError::Batch(format!(
                "{} coordinates and {} counts for {b} clouds of {n} points",
                points.len(),
                counts.len()
            )));
        }
        Ok(Input::from_flat(points, counts, n, self.device)?)
    }

    /// The online network's Q-values, one row per cloud of `input` (inference mode, no gradient).
    pub fn q_values(&self, input: &Input) -> Result<Vec<Vec<f32>>, TrainError> {
        Ok(self.online.q_values_batch(&input.to_device(self.device)?)?)
    }

    /// One Rainbow update on `batch`; copies the target network when due.
    pub fn update(&mut self, batch: &Batch) -> Result<UpdateStats, TrainError> {
        self.update_ahead(batch, None)
    }

    /// [`Learner::update`] on `batch`, given the batch the next update will be on (`ahead`,
    /// sampled before this one's priorities are sent: one update of priority lag, as Ape-X's
    /// learner prefetches). With `learner.overlap_next`, the target network's forward over
    /// `ahead`'s next observations, and the online network's first-stage K-NN of `ahead`'s
    /// observations (when that stage keeps every point: it depends on the positions only), run on
    /// a second thread during this update's backward and Adam step; the next update uses them if it
    /// is on that batch (the same next observations, the same observations) and, for the target
    /// forward, the target network has not been copied since. The result is bitwise that of
    /// [`Learner::update`].
    pub fn update_ahead(&mut self, batch: &Batch, ahead: Option<&Batch>) -> Result<UpdateStats, TrainError> {
        let b = batch.len();
        if b == 0 {
            return Err(TrainError::Batch("empty batch".into()));
        }
        let dev = self.device;
        let obs = self.inputs(&batch.obs, &batch.obs_num_points, b)?;
        let next = self.inputs(&batch.next_obs, &batch.next_num_points, b)?;
        let actions = Tensor::from_slice(&batch.actions.iter().map(|&a| a as i64).collect::<Vec<_>>()).to_device(dev);
        let rewards = Tensor::from_slice(&batch.returns).to_device(dev);
        let not_done: Vec<f32> = batch.dones.iter().map(|&d| if d { 0.0 } else { 1.0 }).collect();
        let discounts =
            Tensor::from_slice(&batch.discounts).to_device(dev) * Tensor::from_slice(&not_done).to_device(dev);
        let is_w = Tensor::from_slice(&batch.is_weights).to_device(dev);
        let overlap = self.cfg.learner.overlap_next;
        let (target_ready, obs_prepared) = match self.ahead.take() {
            Some(a) => (
                a.target_next.filter(|_| a.next_fingerprint == next_fingerprint(batch)),
                a.obs_prepared.filter(|_| a.obs_fingerprint == obs_fingerprint(batch)),
            ),
            None => (None, None),
        };

        // Target distribution (no gradient) and the training forward, either in this order on
        // this thread or side by side (`learner.overlap_next`): the same values either way.
        let (target_dist, out) = if overlap {
            self.overlapped_forwards(&obs, &next, &rewards, &discounts, target_ready, obs_prepared.unwrap_or_default())?
        } else {
            let next_forwards = NextForwards { online: &self.online, target: &self.target, next: &next };
            let (online_next, target_next) = tch::no_grad(|| next_forwards.run(true, true))?;
            let (online_next, target_next) = (online_next.expect("asked for"), target_next.expect("asked for"));
            let target_dist = self.target_distribution(&online_next, &target_next, &rewards, &discounts);
            (target_dist, self.online.forward_rl(&obs, true)?)
        };
        let log_p = rainbow::gather_action(&out.log_probs, &actions);
        let per_item = rainbow::distributional_loss(self.cfg.rainbow.loss, &log_p, &target_dist);
        let loss = rainbow::weighted_mean(&per_item, &is_w);
        self.opt.set_lr(self.cfg.rainbow.lr_at(self.counters.updates));
        self.opt.zero_grad();
        // The next update's weight-independent work beside this one's backward: its target
        // forward unless the target network is copied at the end of this update, and the K-NN of
        // its observations' first stage.
        let copy_due = (self.counters.updates + 1).is_multiple_of(self.cfg.rainbow.target_update_every);
        let ahead = ahead.filter(|a| overlap && !a.is_empty()).and_then(|a| {
            let inputs = self.inputs(&a.next_obs, &a.next_num_points, a.len()).and_then(|next_input| {
                Ok((
                    next_fingerprint(a),
                    next_input,
                    obs_fingerprint(a),
                    self.inputs(&a.obs, &a.obs_num_points, a.len())?,
                ))
            });
            // Its own update reports it; this one goes on without the work ahead.
            inputs.inspect_err(|e| tracing::warn!("the next batch does not fit the network: {e}")).ok()
        });
        let grad_norm = match &ahead {
            None => {
                loss.backward();
                self.opt.step()
            }
            Some((next_fp, next_input, obs_fp, obs_input)) => {
                let job = SendAhead {
                    forwards: NextForwards { online: &self.online, target: &self.target, next: next_input },
                    obs: obs_input,
                    // A target network that samples by FPS draws in every forward: a forward
                    // done ahead and then not used would shift its draws.
                    target: !copy_due && !self.target.draws_random_numbers(),
                };
                let opt = &mut self.opt;
                let ((target_next, obs_prepared), grad_norm) = beside(
                    move || {
                        let job = job;
                        tch::no_grad(|| {
                            let target_next =
                                if job.target { job.forwards.run(false, true).map(|(_, t)| t) } else { Ok(None) };
                            (target_next, job.forwards.online.prepare(job.obs))
                        })
                    },
                    || {
                        loss.backward();
                        opt.step()
                    },
                );
                let target_next = target_next
                    .inspect_err(|e| {
                        tracing::warn!("the target forward over the next batch failed (done again with it): {e}")
                    })
                    .ok()
                    .flatten();
                let obs_prepared = obs_prepared
                    .inspect_err(|e| tracing::warn!("the K-NN of the next batch failed (done again with it): {e}"))
                    .ok();
                self.ahead =
                    Some(Ahead { next_fingerprint: *next_fp, target_next, obs_fingerprint: *obs_fp, obs_prepared });
                grad_norm
            }
        };
        let mean_q = tch::no_grad(|| out.q.gather(1, &actions.unsqueeze(1), false).mean(Kind::Float).double_value(&[]));
        self.counters.updates += 1;
        if self.counters.updates.is_multiple_of(self.cfg.rainbow.target_update_every) {
            if let Some(a) = &mut self.ahead {
                a.target_next = None;
            }
            self.target_vs.copy(&self.online_vs)?;
        }
        Ok(UpdateStats { loss: loss.double_value(&[]), mean_q, grad_norm, priorities: rainbow::priorities(&per_item) })
    }

    /// The projected target distribution of the double-Q target (no gradient) from both networks'
    /// distributions over the next observations.
    fn target_distribution(
        &self,
        online_next: &Tensor,
        target_next: &Tensor,
        rewards: &Tensor,
        discounts: &Tensor,
    ) -> Tensor {
        tch::no_grad(|| {
            let a_next = rainbow::next_actions(&self.support, online_next, target_next, self.cfg.rainbow.double_q);
            let p_next = rainbow::gather_action(target_next, &a_next);
            self.support.project(&p_next, rewards, discounts)
        })
    }

    /// The forwards over the next observations on a second thread while this one runs the
    /// training forward over `obs` (`learner.overlap_next`); the target network's is skipped when
    /// `target_ready` holds it (computed during the previous update), and the training forward
    /// uses `obs_prepared` (its first stage's K-NN, computed then too, or nothing). The training forward's
    /// buffer writes (batch-norm running statistics, spectral-norm vectors) are held back until
    /// the other thread is done, so it reads them as a sequential update's first forwards do. A
    /// network that samples by FPS draws from its generator in every forward: its online forward
    /// over the next observations then stays first, on this thread.
    fn overlapped_forwards(
        &self,
        obs: &Input,
        next: &Input,
        rewards: &Tensor,
        discounts: &Tensor,
        target_ready: Option<Tensor>,
        obs_prepared: nets::Prepared,
    ) -> Result<(Tensor, nets::RlOutput), TrainError> {
        let online_first = self.online.draws_random_numbers();
        let online_next_first = if online_first {
            Some(tch::no_grad(|| self.online.forward_rl(next, false).map(|o| o.probs()))?)
        } else {
            None
        };
        let (online_beside, target_beside) = (!online_first, target_ready.is_none());
        let job = SendNextForwards(NextForwards { online: &self.online, target: &self.target, next });
        let train = || nets::layers::defer_buffer_writes(|| self.online.forward_rl_prepared(obs, true, &obs_prepared));
        let (beside_result, (out, writes)) = if online_beside || target_beside {
            beside(
                move || {
                    let job = job;
                    tch::no_grad(|| job.0.run(online_beside, target_beside))
                },
                train,
            )
        } else {
            (Ok((None, None)), train())
        };
        // A failed forward fails the update before any buffer is written, as in the sequential
        // order (where the forwards over the next observations come first).
        let (online_next, target_next) = beside_result?;
        writes.apply();
        let online_next = online_next.or(online_next_first).expect("the online forward ran on one of the threads");
        let target_next = target_next.or(target_ready).expect("the target forward ran or was ready");
        let target_dist = self.target_distribution(&online_next, &target_next, rewards, discounts);
        Ok((target_dist, out?))
    }

    /// The global ε at the current episode count (negative for Ape-X per-actor ε).
    pub fn epsilon(&self) -> f32 {
        match self.cfg.actors.epsilon_mode {
            EpsilonMode::Global => self.cfg.rainbow.epsilon_at(self.counters.episodes) as f32,
            EpsilonMode::ApeX => -1.0,
        }
    }

    /// Takes the actors' progress (episodes: the ε schedule's position; steps; transitions).
    pub fn observe_actors(&mut self, dir: &RunDir) {
        let t = dir.actor_totals();
        let c = &mut self.counters;
        c.episodes = c.episodes.max(t.episodes);
        c.env_steps = c.env_steps.max(t.env_steps);
        c.transitions = c.transitions.max(t.transitions);
    }

    /// A new policy version of the online weights.
    pub fn weights(&mut self) -> Result<Weights, TrainError> {
        self.counters.policy_version += 1;
        Ok(Weights {
            version: self.counters.policy_version,
            learner_step: self.counters.updates,
            epsilon: self.epsilon(),
            network: self.cfg.network_fingerprint(),
            blob: nets::export_blob(&self.online_vs)?,
        })
    }

    /// Everything a resume needs.
    pub fn checkpoint(&self, replay_snapshot: Option<String>) -> Checkpoint {
        let vars = |vs: &VarStore| {
            let mut v: Vec<(String, Tensor)> =
                vs.variables().into_iter().map(|(k, t)| (k, t.to_device(Device::Cpu))).collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        let opt = self.opt.state().into_iter().map(|(k, t)| (k, t.to_device(Device::Cpu))).collect();
        Checkpoint {
            updates: self.counters.updates,
            groups: vec![
                ("online".into(), vars(&self.online_vs)),
                ("target".into(), vars(&self.target_vs)),
                ("optimizer".into(), opt),
            ],
            fingerprint: network_fingerprint(&self.cfg),
            state: serde_json::to_value(&self.counters).expect("counters serialize"),
            replay_snapshot,
            attachments: vec![
                (nets::checkpoint::CONFIG_FILE.to_string(), self.cfg.to_toml().into_bytes()),
                (PROVENANCE_FILE.to_string(), {
                    let mut p = self.provenance.clone();
                    p.load.sample();
                    serde_json::to_vec_pretty(&p).expect("provenance serializes")
                }),
            ],
        }
    }

    /// Restores networks, optimizer and counters from `ckpt`.
    pub fn restore(&mut self, ckpt: &Checkpoint) -> Result<(), TrainError> {
        self.ahead = None;
        ckpt.copy_group_into(&self.online_vs, "online")?;
        ckpt.copy_group_into(&self.target_vs, "target")?;
        let opt = ckpt.group("optimizer").ok_or_else(|| TrainError::Restore("lacks the optimizer group".into()))?;
        let opt: Vec<(String, Tensor)> = opt.iter().map(|(k, t)| (k.clone(), t.to_device(self.device))).collect();
        self.opt.load_state(&opt).map_err(TrainError::Restore)?;
        self.counters = serde_json::from_value(ckpt.state.clone()).map_err(TrainError::RestoreState)?;
        // Dropout continues from a stream determined by the run's seed and the update count.
        tch::manual_seed((self.counters.seed ^ self.counters.updates.wrapping_mul(0x9e37_79b9)) as i64);
        Ok(())
    }
}

/// An update's forwards over the next observations (online and target network, inference mode).
struct NextForwards<'a> {
    online: &'a Network,
    target: &'a Network,
    next: &'a Input,
}

impl NextForwards<'_> {
    /// The online and/or the target network's distributions; both share the first stage's K-NN
    /// when it keeps every point.
    fn run(&self, online: bool, target: bool) -> Result<(Option<Tensor>, Option<Tensor>), TrainError> {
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
struct Ahead {
    /// [`next_fingerprint`] of that batch.
    next_fingerprint: u64,
    /// The target network's distributions over its next observations (none after a target copy).
    target_next: Option<Tensor>,
    /// [`obs_fingerprint`] of that batch.
    obs_fingerprint: u64,
    /// The online network's first-stage K-NN of its observations.
    obs_prepared: Option<nets::Prepared>,
}

/// A fingerprint of clouds (points and counts): what the work done ahead for them depends on.
fn clouds_fingerprint(points: &[f32], counts: &[u32]) -> u64 {
    common::run::fnv1a64_words(points.iter().map(|x| x.to_bits()).chain(counts.iter().copied()))
}

/// [`clouds_fingerprint`] of a batch's next observations.
fn next_fingerprint(batch: &Batch) -> u64 {
    clouds_fingerprint(&batch.next_obs, &batch.next_num_points)
}

/// [`clouds_fingerprint`] of a batch's observations.
fn obs_fingerprint(batch: &Batch) -> u64 {
    clouds_fingerprint(&batch.obs, &batch.obs_num_points)
}

/// Runs `work` on a second thread while this one runs `here`, and returns both results. The
/// thread uses this one's libtorch thread count (OpenMP's is per thread) and, inside a
/// [`nets::flops::count`], its FLOPs are counted into this thread's. A panic on it is resumed here.
fn beside<A: Send, B>(work: impl FnOnce() -> A + Send, here: impl FnOnce() -> B) -> (A, B) {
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
struct SendNextForwards<'a>(NextForwards<'a>);

/// The next batch's work handed to the thread beside the backward: the target forward over its
/// next observations (when `target`) and the K-NN of its observations (`Network::prepare` of the
/// online network, which reads the input and the network's configuration, no tensor of it).
struct SendAhead<'a> {
    forwards: NextForwards<'a>,
    obs: &'a Input,
    target: bool,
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

/// The checkpoint attachment recording where it came from ([`common::provenance::Provenance`]:
/// the run's commit, preset, overrides and budget, with the load when it was written).
pub const PROVENANCE_FILE: &str = "provenance.json";

/// Limits of a [`run`].
#[derive(Debug, Clone, Default)]
pub struct RunLimits {
    /// Stop after this many updates in total.
    pub max_updates: Option<u64>,
}

/// Trains until `stop` is set, `limits` are reached or `rainbow.episodes` are done; checkpoints at
/// the end. Marks the learner ready in the run directory once the first weights are published.
/// When a budget is reached (not on a stop), the completion marker ([`RunDir::mark_complete`]) is
/// written after the final checkpoint: the supervisor ends a run only on it.
pub fn run<T: Transport>(
    learner: &mut Learner,
    client: &mut LearnerClient<T>,
    dir: &RunDir,
    stop: &Arc<AtomicBool>,
    limits: &RunLimits,
) -> Result<(), TrainError> {
    dir.clear_complete();
    let mut t = Training::open(learner, client, dir, stop)?;
    t.publish()?;
    dir.mark_ready("learner").map_err(io(&dir.root().join("ready")))?;
    tracing::info!(updates = t.learner.counters.updates, version = t.learner.counters.policy_version, "learner ready");
    if !t.started {
        t.learner.observe_actors(dir);
        tracing::info!(
            episodes = t.learner.counters.episodes,
            "learning starts after {} episodes (rainbow.learning_starts_episodes) and {} stored transitions (replay.min_size)",
            t.cfg.rainbow.learning_starts_episodes,
            t.cfg.replay.min_size
        );
    }
    let mut reason = None;
    while !stop.load(Ordering::Relaxed) {
        if limits.max_updates.is_some_and(|m| t.learner.counters.updates >= m) {
            tracing::info!("reached {} updates (--max-updates): training complete", t.learner.counters.updates);
            reason = Some("max-updates");
            break;
        }
        if t.learner.counters.episodes >= t.cfg.rainbow.episodes {
            tracing::info!("reached rainbow.episodes = {}: training complete", t.cfg.rainbow.episodes);
            reason = Some("episodes");
            break;
        }
        let flow = if t.started { t.step()? } else { t.warm_up()? };
        if flow == Flow::Stop {
            break;
        }
    }
    let (updates, episodes) = (t.learner.counters.updates, t.learner.counters.episodes);
    let ckpt = t.finish()?;
    if let Some(reason) = reason {
        let c = common::run::Completion {
            reason: reason.into(),
            updates,
            episodes,
            checkpoint: ckpt.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        };
        dir.mark_complete(&c).map_err(io(&dir.complete_path()))?;
        tracing::info!(updates, "wrote the completion marker {}", dir.complete_path().display());
    }
    Ok(())
}

/// `TrainError::Io` for `path`.
fn io(path: &Path) -> impl Fn(std::io::Error) -> TrainError + use<> {
    let path = path.to_path_buf();
    move |source| TrainError::Io { path: path.clone(), source }
}

/// What the loop does after one phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Flow {
    /// Go on.
    Continue,
    /// The replay server is shutting down because the run is: stop.
    Stop,
}

/// Means over a logging interval.
#[derive(Debug, Default)]
struct Interval {
    loss: f64,
    mean_q: f64,
    grad_norm: f64,
    updates: u64,
    /// Seconds spent waiting for batches (including rate-limited waits) and updating.
    sample_s: f64,
    update_s: f64,
}

/// One training session's state ([`run`]), with one method per phase: warming up until learning
/// starts, one update, the interval's metrics, checkpoints, weights.
struct Training<'a, T: Transport> {
    learner: &'a mut Learner,
    client: &'a mut LearnerClient<T>,
    dir: &'a RunDir,
    stop: &'a AtomicBool,
    cfg: Config,
    csv_path: std::path::PathBuf,
    csv: CsvLog,
    events: EventWriter,
    store: CheckpointStore,
    session_start: Instant,
    wall_before: f64,
    last_ckpt: Instant,
    /// Start of the logging interval: when, at which update, at which env step.
    interval_start: (Instant, u64, u64),
    interval: Interval,
    /// How long one batch request may wait.
    wait: Duration,
    /// Learning has started (`rainbow.learning_starts_episodes` episodes and `replay.min_size`
    /// transitions); a resumed run that already updated has started.
    started: bool,
    last_observed: Instant,
    outage: Outage,
    /// Every batch is received into this one (its buffers are reused).
    batch: transport::wire::Batch,
    /// With `learner.overlap_next`: the batch of the next update, sampled before this update's
    /// priorities are sent ([`Learner::update_ahead`]); valid when `have_ahead`.
    ahead: transport::wire::Batch,
    have_ahead: bool,
}

impl<'a, T: Transport> Training<'a, T> {
    fn open(
        learner: &'a mut Learner,
        client: &'a mut LearnerClient<T>,
        dir: &'a RunDir,
        stop: &'a AtomicBool,
    ) -> Result<Self, TrainError> {
        let cfg = learner.cfg.clone();
        let csv_path = dir.metrics().join("learner.csv");
        // Rows written after the checkpoint this session starts from describe updates that are
        // redone now: they are dropped so that the `update` column stays increasing.
        match common::metrics::drop_rows_after(&csv_path, learner.counters.updates) {
            Ok(0) => {}
            Ok(n) => tracing::warn!(
                "dropped {n} row(s) of {} written after update {} (lost with the previous learner)",
                csv_path.display(),
                learner.counters.updates
            ),
            Err(e) => return Err(io(&csv_path)(e)),
        }
        let csv = CsvLog::open(&csv_path, LEARNER_COLUMNS).map_err(io(&csv_path))?;
        let metrics_dir = dir.metrics();
        let mut events = EventWriter::create(&metrics_dir, "learner").map_err(io(&metrics_dir))?;
        // TensorBoard then purges the steps after this one that an earlier session wrote.
        events.session_start(learner.counters.updates as i64).map_err(io(&metrics_dir))?;
        let now = Instant::now();
        Ok(Training {
            store: CheckpointStore::new(dir.root(), cfg.learner.keep_checkpoints),
            wait: Duration::from_millis(cfg.replay.deadline_ms.min(1000)),
            session_start: now,
            wall_before: learner.counters.wall_seconds,
            last_ckpt: now,
            interval_start: (now, learner.counters.updates, learner.counters.env_steps),
            interval: Interval::default(),
            started: learner.counters.updates > 0,
            last_observed: now,
            outage: Outage::default(),
            batch: transport::wire::Batch::default(),
            ahead: transport::wire::Batch::default(),
            have_ahead: false,
            learner,
            client,
            dir,
            stop,
            cfg,
            csv_path,
            csv,
            events,
        })
    }

    /// Publishes the current weights (ε and the actors' progress refreshed first).
    fn publish(&mut self) -> Result<(), TrainError> {
        self.learner.observe_actors(self.dir);
        let w = self.learner.weights()?;
        // Recorded before the weights go out, so that a restarted learner continues past them.
        // When it cannot be recorded (a full disk), these weights are not published (a restarted
        // learner could reuse their version); training goes on and a later publish catches up.
        if let Err(e) = record_published_version(self.dir, w.version) {
            self.learner.publishes_skipped += 1;
            tracing::warn!(
                skipped = self.learner.publishes_skipped,
                "weights version {} not published: {}: {e}",
                w.version,
                published_path(self.dir).display()
            );
            return Ok(());
        }
        if let Err(e) = self.client.publish_weights(&w) {
            tracing::warn!("publishing weights version {}: {e}", w.version);
        }
        Ok(())
    }

    /// A failed batch request: stop if the server is shutting down with the run; wait with a
    /// backoff for a server that is away (crashed and being restarted by the supervisor: the
    /// transport reconnects to the next one by itself); other errors end training.
    fn sample_failed(&mut self, e: LearnerSampleError) -> Result<Flow, TrainError> {
        match e {
            LearnerSampleError::RateLimited => {
                self.outage.over();
                Ok(Flow::Continue)
            }
            LearnerSampleError::ShuttingDown if self.stop.load(Ordering::Relaxed) => {
                tracing::info!("replay server is shutting down");
                Ok(Flow::Stop)
            }
            e @ (LearnerSampleError::NoResponse(_)
            | LearnerSampleError::Transport(_)
            | LearnerSampleError::ShuttingDown) => {
                self.publish()?;
                self.outage.wait(&e.to_string(), self.stop)?;
                Ok(Flow::Continue)
            }
            e => Err(TrainError::Sample(e)),
        }
    }

    /// Before learning starts: keep ε and the weights fresh. With a samples-per-insert ratio the
    /// learner still draws (and discards) batches, as the paper's agent collects its first 200
    /// episodes without updating, so that the rate limiter never holds the actors back before
    /// learning can start; without one it just waits.
    fn warm_up(&mut self) -> Result<Flow, TrainError> {
        if self.learner.counters.episodes >= self.cfg.rainbow.learning_starts_episodes {
            return self.step();
        }
        if self.last_observed.elapsed() >= Duration::from_millis(250) {
            self.publish()?;
            self.last_observed = Instant::now();
            if self.learner.counters.episodes >= self.cfg.rainbow.learning_starts_episodes {
                return Ok(Flow::Continue);
            }
        }
        if self.cfg.replay.samples_per_insert > 0.0 {
            match self.client.sample_into(&mut self.batch, self.cfg.rainbow.batch_size, self.wait) {
                Ok(()) => self.outage.over(),
                Err(e) => return self.sample_failed(e),
            }
        } else {
            std::thread::sleep(Duration::from_millis(50));
        }
        Ok(Flow::Continue)
    }

    /// One batch, one Rainbow update, its priorities; weights and metrics when due.
    fn step(&mut self) -> Result<Flow, TrainError> {
        let t_sample = Instant::now();
        let sampled = if std::mem::take(&mut self.have_ahead) {
            std::mem::swap(&mut self.batch, &mut self.ahead);
            Ok(())
        } else {
            self.client.sample_into(&mut self.batch, self.cfg.rainbow.batch_size, self.wait)
        };
        self.interval.sample_s += t_sample.elapsed().as_secs_f64();
        match sampled {
            Ok(()) => self.outage.over(),
            Err(LearnerSampleError::RateLimited) => {
                self.outage.over();
                // Not enough data yet or the ratio holds us back: keep the weights and ε fresh.
                if self.learner.counters.updates.is_multiple_of(self.cfg.learner.publish_every) {
                    self.publish()?;
                }
                return Ok(Flow::Continue);
            }
            Err(e) => return self.sample_failed(e),
        }
        let batch = &self.batch;
        if !self.started {
            self.started = true;
            tracing::info!(
                episodes = self.learner.counters.episodes,
                table_size = batch.table_size,
                "learning starts: {} episodes done (rainbow.learning_starts_episodes = {}), {} transitions stored (replay.min_size = {})",
                self.learner.counters.episodes,
                self.cfg.rainbow.learning_starts_episodes,
                batch.table_size,
                self.cfg.replay.min_size
            );
        }
        if self.cfg.learner.overlap_next {
            // The next update's batch now, without waiting: when the rate limiter holds it back
            // (or the server does not answer) the next step samples as usual and reports.
            let t_ahead = Instant::now();
            let sampled = self.client.sample_into(&mut self.ahead, self.cfg.rainbow.batch_size, Duration::ZERO);
            if let Err(e) = &sampled {
                tracing::debug!("no batch sampled ahead: {e}");
            }
            self.have_ahead = sampled.is_ok();
            self.interval.sample_s += t_ahead.elapsed().as_secs_f64();
        }
        let batch = &self.batch;
        let t_update = Instant::now();
        let s = self.learner.update_ahead(batch, self.have_ahead.then_some(&self.ahead))?;
        if let Err(e) = self.client.update_priorities(&batch.keys, &s.priorities) {
            tracing::warn!("priority update not delivered: {e}");
        }
        let i = &mut self.interval;
        i.update_s += t_update.elapsed().as_secs_f64();
        i.loss += s.loss;
        i.mean_q += s.mean_q;
        i.grad_norm += s.grad_norm;
        i.updates += 1;
        let u = self.learner.counters.updates;
        if u.is_multiple_of(self.cfg.learner.publish_every) {
            self.publish()?;
        }
        if u.is_multiple_of(self.cfg.learner.log_every) {
            self.log_interval()?;
        }
        self.periodic_checkpoint();
        Ok(Flow::Continue)
    }

    /// Logs and counts a failed metric write (the first, then every 100th, at warning level).
    fn metric_write_failed(&mut self, path: &std::path::Path, e: &std::io::Error) {
        self.learner.metric_write_failures += 1;
        let n = self.learner.metric_write_failures;
        if n == 1 || n.is_multiple_of(100) {
            tracing::warn!(failures = n, "metrics not written, training goes on: {}: {e}", path.display());
        }
    }

    /// Writes the interval's means to `metrics/learner.csv` and TensorBoard, and starts the next.
    fn log_interval(&mut self) -> Result<(), TrainError> {
        let i = std::mem::take(&mut self.interval);
        if i.updates == 0 {
            return Ok(());
        }
        let c = &self.learner.counters;
        let u = c.updates;
        let n = i.updates as f64;
        let dt = self.interval_start.0.elapsed().as_secs_f64().max(1e-9);
        let ups = (u - self.interval_start.1) as f64 / dt;
        let sps = c.env_steps.saturating_sub(self.interval_start.2) as f64 / dt;
        let spi = (u * self.cfg.rainbow.batch_size as u64) as f64 / c.transitions.max(1) as f64;
        let wall = self.wall_before + self.session_start.elapsed().as_secs_f64();
        let (loss, q, g) = (i.loss / n, i.mean_q / n, i.grad_norm / n);
        // Metrics may be lost (a full disk, say), training may not: a failed write is logged and
        // counted, and the loop goes on.
        let row = self.csv.row(&[
            u.to_string(),
            format!("{loss:.6}"),
            format!("{q:.4}"),
            format!("{g:.4}"),
            format!("{ups:.2}"),
            format!("{sps:.1}"),
            format!("{spi:.3}"),
            format!("{:.4}", self.learner.epsilon().max(0.0)),
            c.episodes.to_string(),
            c.policy_version.to_string(),
            format!("{wall:.1}"),
            format!("{:.2}", 1e3 * i.sample_s / n),
            format!("{:.2}", 1e3 * i.update_s / n),
            format!("{:.3e}", self.cfg.rainbow.lr_at(u)),
        ]);
        if let Err(e) = row {
            self.metric_write_failed(&self.csv_path.clone(), &e);
        }
        let metrics_dir = self.dir.metrics();
        let mut events = Ok(());
        for (tag, v) in [
            ("loss", loss),
            ("mean_q", q),
            ("grad_norm", g),
            ("updates_per_second", ups),
            ("env_steps_per_second", sps),
            ("samples_per_insert", spi),
        ] {
            events = events.and(self.events.scalar(&format!("learner/{tag}"), u as i64, v as f32));
        }
        if let Err(e) = events.and(self.events.flush()) {
            self.metric_write_failed(&metrics_dir, &e);
        }
        tracing::debug!(update = u, loss, mean_q = q, ups, "learner interval");
        self.interval_start = (Instant::now(), u, self.learner.counters.env_steps);
        Ok(())
    }

    /// A checkpoint every `learner.checkpoint_minutes`. A failure (full disk, I/O error) leaves the
    /// previous checkpoints intact: training goes on and tries again at the next interval (the
    /// final checkpoint's failure is an error).
    fn periodic_checkpoint(&mut self) {
        if self.last_ckpt.elapsed() < Duration::from_secs_f64(self.cfg.learner.checkpoint_minutes * 60.0) {
            return;
        }
        self.learner.counters.wall_seconds = self.wall_before + self.session_start.elapsed().as_secs_f64();
        let t = Instant::now();
        match self.store.save(&self.learner.checkpoint(None)) {
            Ok(p) => {
                tracing::info!(ms = format!("{:.0}", t.elapsed().as_secs_f64() * 1e3), "checkpoint {}", p.display())
            }
            Err(e) => tracing::error!("periodic checkpoint failed, the previous one is kept: {e}"),
        }
        self.last_ckpt = Instant::now();
    }

    /// The final checkpoint (naming the replay snapshot written on shutdown, if any).
    /// The final checkpoint; returns its directory.
    fn finish(self) -> Result<std::path::PathBuf, TrainError> {
        self.learner.observe_actors(self.dir);
        self.learner.counters.wall_seconds = self.wall_before + self.session_start.elapsed().as_secs_f64();
        let snapshot = self.cfg.replay.snapshot_on_shutdown.then(|| "replay".to_string());
        let t = Instant::now();
        let p = self.store.save(&self.learner.checkpoint(snapshot))?;
        tracing::info!(
            updates = self.learner.counters.updates,
            ms = format!("{:.0}", t.elapsed().as_secs_f64() * 1e3),
            "final checkpoint {}",
            p.display()
        );
        self.dir.clear_ready("learner");
        Ok(p)
    }
}

/// Builds a learner for the run in `dir`, restoring its newest good checkpoint when `resume`.
pub fn open(dir: &RunDir, cfg: &Config, resume: bool) -> Result<Learner, TrainError> {
    let dev = device(cfg)?;
    crate::configure_allocator(cfg);
    if cfg.learner.torch_threads > 0 {
        tch::set_num_threads(cfg.learner.torch_threads as i32);
    }
    let mut learner = Learner::new(cfg, dev)?;
    if let Some(p) = common::provenance::Provenance::read(&dir.provenance_path()) {
        learner.provenance = p;
    }
    if resume {
        let store = CheckpointStore::new(dir.root(), cfg.learner.keep_checkpoints);
        match store.load_latest(&network_fingerprint(cfg)) {
            Ok((ckpt, skipped)) => {
                for s in &skipped {
                    tracing::warn!("refused checkpoint: {s}");
                }
                learner.restore(&ckpt)?;
                tracing::info!(updates = learner.counters.updates, episodes = learner.counters.episodes, "resumed");
                continue_published_versions(dir, &mut learner);
            }
            Err(LoadError::None(_)) => {
                tracing::warn!("--resume: no checkpoint yet in {}, starting fresh", store.dir().display());
                continue_published_versions(dir, &mut learner);
            }
            Err(e) => return Err(e.into()),
        }
    }
    Ok(learner)
}

/// `<run dir>/learner.json`: the newest policy version any learner of the run published.
pub fn published_path(dir: &RunDir) -> std::path::PathBuf {
    dir.root().join("learner.json")
}

/// Records `version` as published (a temporary file and a rename; no fsync: it must survive the
/// learner's crash, not the machine's).
fn record_published_version(dir: &RunDir, version: u64) -> std::io::Result<()> {
    let text = format!("{{\"policy_version\": {version}}}\n");
    common::run::write_atomic_with(&published_path(dir), |tmp| std::fs::write(tmp, &text), |e| e)
}

/// After a restore: a learner that crashed after its checkpoint had published newer versions,
/// which the actors hold and stamp their transitions with; the next version must be newer still
/// (actors ignore older ones, and the policy version never goes backwards).
fn continue_published_versions(dir: &RunDir, learner: &mut Learner) {
    let path = published_path(dir);
    let Ok(text) = std::fs::read_to_string(&path) else { return };
    match serde_json::from_str::<serde_json::Value>(&text).ok().and_then(|v| v["policy_version"].as_u64()) {
        Some(v) if v > learner.counters.policy_version => {
            tracing::info!(
                checkpoint = learner.counters.policy_version,
                published = v,
                "policy versions continue after the newest published one"
            );
            learner.counters.policy_version = v;
        }
        Some(_) => {}
        None => tracing::warn!("{}: unreadable, ignored ({text:?})", path.display()),
    }
}

/// A replay outage seen by the learner: retries with an exponential backoff (0.1 s doubling to
/// 2 s), a warning when it starts and every 30 s, and a note when it ends.
#[derive(Debug)]
struct Outage {
    backoff: Backoff,
    warned: Option<Instant>,
}

impl Default for Outage {
    fn default() -> Self {
        Outage { backoff: Backoff::new(Duration::from_millis(100), Duration::from_secs(2)), warned: None }
    }
}

impl Outage {
    fn wait(&mut self, why: &str, stop: &AtomicBool) -> Result<(), TrainError> {
        if self.warned.is_none_or(|w| w.elapsed() >= Duration::from_secs(30)) {
            let secs = self.backoff.failing_since().map_or(0.0, |s| s.elapsed().as_secs_f64());
            tracing::warn!("replay server unavailable for {secs:.0} s ({why}): retrying");
            self.warned = Some(Instant::now());
        }
        self.backoff.sleep(stop);
        Ok(())
    }
    fn over(&mut self) {
        if let Some(lasted) = self.backoff.reset() {
            tracing::info!("replay server back after {:.1} s", lasted.as_secs_f64());
        }
        self.warned = None;
    }
}
