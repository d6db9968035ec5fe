//! [`Learner`]: the networks, the optimizer and one Rainbow update on a batch.

use tch::{Device, Kind, Tensor, nn::VarStore};

use common::config::{Config, EpsilonMode};
use common::run::RunDir;
use nets::{Input, Network};
use transport::wire::{Batch, Weights};

use crate::rainbow::{self, Support};
use nets::checkpoint::{Checkpoint, network_fingerprint};
use nets::optim::{Adam, AdamConfig};

use super::overlap::*;
use super::*;

/// Online and target networks, the optimizer and the counters.
pub struct Learner {
    pub(super) cfg: Config,
    pub(super) device: Device,
    pub(super) online_vs: VarStore,
    pub(super) online: Network,
    pub(super) target_vs: VarStore,
    pub(super) target: Network,
    pub(super) opt: Adam,
    pub(super) support: Support,
    /// The target network's forward over the batch expected next ([`Learner::update_ahead`]).
    pub(super) ahead: Option<Ahead>,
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

    /// The learner in f64: both networks, the optimizer's moments, the support and every batch
    /// (converted as it comes). The reference a faster update is checked against
    /// (`tests/reference.rs`), not for training: several times slower.
    pub fn to_double(&mut self) {
        self.online_vs.double();
        self.target_vs.double();
        self.opt.set_kind(Kind::Double);
        self.support = self.support.to_kind(Kind::Double);
        self.ahead = None;
    }

    /// Switches `learner.fused_batch_norm` and `learner.gather_product` for the updates from now
    /// on: the same function either way, so the tests that compare the forms do it on one learner's
    /// state.
    pub fn set_levers(&mut self, fused_batch_norm: bool, gather_product: bool) {
        self.cfg.learner.fused_batch_norm = fused_batch_norm;
        self.cfg.learner.gather_product = gather_product;
    }

    /// The online network's variables.
    pub fn online_vars(&self) -> &VarStore {
        &self.online_vs
    }

    /// The target network's variables.
    pub fn target_vars(&self) -> &VarStore {
        &self.target_vs
    }

    pub(crate) fn inputs(&self, points: &[f32], counts: &[u32], b: usize) -> Result<Input, TrainError> {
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
        let path = if self.cfg.learner.fused_batch_norm {
            nets::kernels::BatchNormPath::Fused
        } else {
            nets::kernels::BatchNormPath::Composite
        };
        let gather = self.cfg.learner.gather_product;
        nets::kernels::with_batch_norm_path(path, || {
            nets::kernels::with_gather_product(gather, || self.update_on_path(batch, ahead))
        })
    }

    /// [`Learner::update_ahead`] with this thread's batch-norm path and gathering set.
    fn update_on_path(&mut self, batch: &Batch, ahead: Option<&Batch>) -> Result<UpdateStats, TrainError> {
        let b = batch.len();
        if b == 0 {
            return Err(TrainError::Batch("empty batch".into()));
        }
        let (dev, kind) = (self.device, self.online.kind());
        let obs = self.inputs(&batch.obs, &batch.obs_num_points, b)?;
        let next = self.inputs(&batch.next_obs, &batch.next_num_points, b)?;
        let actions = Tensor::from_slice(&batch.actions.iter().map(|&a| a as i64).collect::<Vec<_>>()).to_device(dev);
        let rewards = Tensor::from_slice(&batch.returns).to_device(dev).to_kind(kind);
        let not_done: Vec<f32> = batch.dones.iter().map(|&d| if d { 0.0 } else { 1.0 }).collect();
        let discounts = (Tensor::from_slice(&batch.discounts).to_device(dev)
            * Tensor::from_slice(&not_done).to_device(dev))
        .to_kind(kind);
        let is_w = Tensor::from_slice(&batch.is_weights).to_device(dev).to_kind(kind);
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
        // What the f64 reference compares inside the update (nothing unless it is recording).
        for (name, t) in
            [("log_probs", &out.log_probs), ("q", &out.q), ("target", &target_dist), ("per_item", &per_item)]
        {
            nets::choices::observe(name, t);
        }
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
        let mean_q = tch::no_grad(|| out.q.gather(1, &actions.unsqueeze(1), false).mean(Kind::Float));
        self.counters.updates += 1;
        if self.counters.updates.is_multiple_of(self.cfg.rainbow.target_update_every) {
            if let Some(a) = &mut self.ahead {
                a.target_next = None;
            }
            self.target_vs.copy(&self.online_vs)?;
        }
        Ok(UpdateStats { loss: loss.detach(), mean_q, grad_norm, priorities: rainbow::priorities(&per_item) })
    }

    /// The projected target distribution of the double-Q target (no gradient) from both networks'
    /// distributions over the next observations.
    pub(super) fn target_distribution(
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
    pub(super) fn overlapped_forwards(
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
