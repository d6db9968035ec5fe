//! Epoch-based supervised training plumbing, shared by every supervised trainer of the learner
//! (`supervised train`; the discriminator's training reuses it): the epoch and batch loop, Adam
//! with a cosine learning-rate schedule, checkpoints with exact resume, per-epoch evaluation,
//! the best checkpoint, metrics (CSV and TensorBoard) and progress.
//!
//! # What a trainer supplies
//!
//! A [`Trainable`]: the number of training examples, the loss of a batch of them (the network
//! forward in training mode, returning a scalar to back-propagate), the evaluation on the held-out
//! split (named metrics), and the metric that picks the best checkpoint.
//!
//! # Exact resume
//!
//! Everything random is derived from the run seed, the epoch and the batch: the epoch's shuffle, and
//! before each batch libtorch's generator (`tch::manual_seed`, for dropout), the trainer's own
//! generator (augmentations, point subsets) and the network's FPS generator ([`Trainable::reseed`]).
//! A checkpoint therefore only needs the variables (weights and batch-norm statistics), Adam's
//! moments and step, and the position `(epoch, next batch)` with the running loss sum. A stop
//! (SIGINT/SIGTERM: the flag is polled between batches) writes a checkpoint at the current batch;
//! `resume` continues from it, and on the CPU the weights are then bit-identical to those of an
//! uninterrupted run (libtorch's CPU kernels are deterministic for a fixed thread count).
//!
//! # Files in the run directory
//!
//! * `checkpoints/ckpt-<steps>/`: the last `keep` checkpoints (groups `net` and `optimizer`; the
//!   manifest's state is [`FitState`]), written after every epoch and on a stop.
//! * `best/checkpoints/ckpt-<steps>/`: the checkpoint of the epoch with the best
//!   [`Trainable::best_metric`] so far.
//! * `metrics/epochs.csv`: one row per finished epoch, rewritten atomically from the state.
//! * `tensorboard/`: scalars `train/loss` (per step), `train/lr`, `epoch/train_loss`,
//!   `test/<metric>`, `time/train_seconds` (per epoch).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor, nn::VarStore};

use nets::checkpoint::{Checkpoint, CheckpointStore, GroupError, LoadError, SaveError};
use nets::optim::{Adam, AdamConfig};

/// What a supervised trainer supplies to [`fit`].
pub trait Trainable {
    /// Training examples (each epoch visits a permutation of `0..train_len()`).
    fn train_len(&self) -> usize;
    /// The loss of the training examples `idx` (training mode, gradients recorded): a scalar.
    /// `rng` is this batch's generator, for augmentations and subsets.
    fn train_loss(&mut self, idx: &[usize], rng: &mut ChaCha8Rng) -> Result<Tensor, FitError>;
    /// Evaluates on the held-out split (evaluation mode, no gradients): the metrics, named as
    /// [`Trainable::metric_names`] in that order.
    fn evaluate(&mut self) -> Result<Vec<f64>, FitError>;
    /// Names of the evaluation metrics (CSV columns and TensorBoard tags `test/<name>`).
    fn metric_names(&self) -> Vec<String>;
    /// The metric (one of the names) whose maximum picks the best checkpoint.
    fn best_metric(&self) -> String;
    /// Reseeds the network's own generators (FPS start points) before a batch or an evaluation.
    fn reseed(&mut self, seed: u64);
}

/// Hyper-parameters of the loop.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitConfig {
    /// Epochs in total (a resumed run continues up to this number).
    pub epochs: usize,
    /// Examples per training batch (the last, incomplete batch of an epoch is dropped, as batch
    /// norm needs more than one example).
    pub batch_size: usize,
    /// Adam; `lr` is the schedule's start.
    #[serde(skip)]
    pub adam: AdamConfig,
    /// The learning rate at the end of the last epoch (cosine annealing from `adam.lr`, PCT's schedule).
    pub lr_end: f64,
    /// Seed of the shuffles, the batches' generators and the evaluation.
    pub seed: u64,
    /// Checkpoints kept.
    pub keep: usize,
    /// Show a progress bar on stderr.
    pub progress: bool,
    /// Stop (as on SIGTERM) after this many training steps in this process (for tests).
    pub stop_after_steps: Option<u64>,
    /// Files every checkpoint carries (name → bytes, e.g. the trainer's `config.toml`).
    #[serde(skip)]
    pub attachments: Vec<(String, Vec<u8>)>,
}

/// How this process runs a fit, whatever it trains: resume or start, checkpoints kept, progress
/// bars, and a step budget for tests.
#[derive(Debug, Clone, Default)]
pub struct Session {
    /// Continue the run in its directory from its newest good checkpoint.
    pub resume: bool,
    /// Checkpoints kept (besides the best one).
    pub keep: usize,
    /// Show progress bars on stderr.
    pub progress: bool,
    /// Stop (as on SIGTERM) after this many training steps in this process (tests).
    pub stop_after_steps: Option<u64>,
}

/// One finished epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// 1-based epoch number.
    pub epoch: usize,
    /// Mean training loss over the epoch's batches.
    pub train_loss: f64,
    /// Evaluation metrics by name.
    pub metrics: BTreeMap<String, f64>,
    /// Wall seconds of the epoch's training batches (over all sessions if it was interrupted).
    pub train_seconds: f64,
    /// Wall seconds of the evaluation.
    pub eval_seconds: f64,
    /// Learning rate of the epoch's last batch.
    pub lr: f64,
}

/// The loop's position and history, stored in every checkpoint's manifest.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FitState {
    /// Epoch in progress (0-based).
    pub epoch: usize,
    /// Next batch of that epoch.
    pub next_batch: usize,
    /// Training steps taken.
    pub steps: u64,
    /// Sum of the epoch's batch losses so far, as f64 bits (exact through JSON).
    pub loss_sum_bits: u64,
    /// Training seconds of the epoch in progress so far.
    pub epoch_seconds: f64,
    /// Finished epochs.
    pub history: Vec<EpochRecord>,
    /// The best epoch so far (1-based) and its score.
    pub best: Option<(usize, f64)>,
}

/// How [`fit`] ended.
#[derive(Debug, Clone)]
pub struct FitOutcome {
    /// Whether every epoch ran (false: stopped by the flag, with a checkpoint to resume from).
    pub completed: bool,
    /// The final state.
    pub state: FitState,
    /// Directory of the checkpoint written last.
    pub last_checkpoint: Option<PathBuf>,
}

/// Errors of the loop and of trainers.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    /// A checkpoint could not be written.
    #[error(transparent)]
    Save(#[from] SaveError),
    /// A checkpoint could not be read.
    #[error(transparent)]
    Load(#[from] LoadError),
    /// The run directory has checkpoints but no resume was asked for.
    #[error("{0} already holds checkpoints: pass --resume to continue that run, or choose another --out")]
    Exists(PathBuf),
    /// A checkpoint's network group does not fit the network.
    #[error("checkpoint {dir}")]
    RestoreGroup {
        /// The checkpoint.
        dir: PathBuf,
        /// What does not fit.
        source: GroupError,
    },
    /// A checkpoint does not fit the optimizer, or its training state does not parse.
    #[error("checkpoint {dir}: {message}")]
    Restore {
        /// The checkpoint.
        dir: PathBuf,
        /// What does not fit.
        message: String,
    },
    /// An I/O error, with its file.
    #[error(transparent)]
    Io(#[from] common::error::PathIo),
    /// Bad hyper-parameters or data for the loop.
    #[error("{0}")]
    Config(String),
    /// The loss became NaN or infinite.
    #[error("epoch {epoch}, batch {batch}: the loss is {loss}")]
    NonFinite {
        /// 1-based epoch.
        epoch: usize,
        /// SupervisedBatch.
        batch: usize,
        /// The loss.
        loss: f64,
    },
    /// A network error.
    #[error(transparent)]
    Net(#[from] nets::NetError),
    /// A libtorch error.
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

/// The seed of one (epoch, batch) — `batch = u64::MAX` for the epoch's shuffle, `u64::MAX - 1` for
/// its evaluation (SplitMix64 of the three).
pub fn derive_seed(seed: u64, epoch: u64, batch: u64) -> u64 {
    let mut z = seed ^ epoch.wrapping_mul(0xd1b5_4a32_d192_ed03) ^ batch.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The cosine schedule: `lr_end + (lr − lr_end)·(1 + cos(π·t))/2`, `t = step / total`.
pub fn cosine_lr(lr: f64, lr_end: f64, step: u64, total: u64) -> f64 {
    let t = if total == 0 { 1.0 } else { (step as f64 / total as f64).min(1.0) };
    lr_end + (lr - lr_end) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
}

/// The variables of `vs` (weights and buffers) on the CPU, in name order.
pub fn vars_of(vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = vs.variables().into_iter().map(|(k, t)| (k, t.to_device(Device::Cpu))).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

struct Sinks {
    events: Option<common::metrics::EventWriter>,
    csv: PathBuf,
}

impl Sinks {
    fn scalar(&mut self, tag: &str, step: i64, v: f64) {
        if let Some(w) = self.events.as_mut()
            && let Err(e) = w.scalar(tag, step, v as f32)
        {
            tracing::warn!("tensorboard: {e}; no more events this session");
            self.events = None;
        }
    }
}

fn write_csv(path: &Path, names: &[String], history: &[EpochRecord]) -> Result<(), FitError> {
    let mut s = String::from("epoch,train_loss");
    for n in names {
        s.push(',');
        s.push_str(n);
    }
    s.push_str(",train_seconds,eval_seconds,lr\n");
    for r in history {
        s.push_str(&format!("{},{}", r.epoch, r.train_loss));
        for n in names {
            s.push_str(&format!(",{}", r.metrics.get(n).copied().unwrap_or(f64::NAN)));
        }
        s.push_str(&format!(",{:.3},{:.3},{}\n", r.train_seconds, r.eval_seconds, r.lr));
    }
    common::run::write_atomic(path, s.as_bytes()).map_err(common::error::at(path))
}

/// Trains `task`, whose network lives in `vs`, in `run_dir`. With `resume`, continues from the
/// newest good checkpoint there (whose fingerprint must equal `fingerprint`); without it a run
/// directory that already holds checkpoints is refused. `stop` is polled between batches.
/// `on_epoch` sees every finished epoch (for printing).
#[allow(clippy::too_many_arguments)]
pub fn fit(
    task: &mut dyn Trainable,
    vs: &VarStore,
    cfg: &FitConfig,
    run_dir: &Path,
    fingerprint: &BTreeMap<String, String>,
    resume: bool,
    stop: &AtomicBool,
    on_epoch: &mut dyn FnMut(&EpochRecord, bool),
) -> Result<FitOutcome, FitError> {
    let n = task.train_len();
    if cfg.batch_size < 2 {
        return Err(FitError::Config(format!(
            "the batch size must be at least 2 (batch norm), got {}",
            cfg.batch_size
        )));
    }
    if n < cfg.batch_size {
        return Err(FitError::Config(format!("{n} training examples are fewer than one batch of {}", cfg.batch_size)));
    }
    let names = task.metric_names();
    let best_metric = task.best_metric();
    let best_idx = names
        .iter()
        .position(|m| *m == best_metric)
        .ok_or_else(|| FitError::Config(format!("best metric {best_metric} is not among {names:?}")))?;
    let store = CheckpointStore::new(run_dir, cfg.keep);
    let mut opt = Adam::new(vs, cfg.adam);
    let state = restore(&store, vs, &mut opt, fingerprint, resume, run_dir)?;
    let batches = n / cfg.batch_size;
    let mut f = Fitting {
        batches,
        total_steps: (batches * cfg.epochs) as u64,
        best_store: CheckpointStore::new(&run_dir.join("best"), 1),
        sinks: Sinks {
            events: common::metrics::EventWriter::create(&run_dir.join("tensorboard"), "supervised")
                .map_err(|e| tracing::warn!("no TensorBoard events: {e}"))
                .ok(),
            csv: run_dir.join("metrics").join("epochs.csv"),
        },
        // The checkpoint written last in this session (or the one resumed from) and its step.
        last: store.list().into_iter().next().map(|d| (state.steps, d)),
        session_steps: 0,
        n,
        names,
        best_idx,
        task,
        vs,
        cfg,
        fingerprint,
        store,
        opt,
        state,
    };
    while f.state.epoch < cfg.epochs {
        if let Some(stopped) = f.train_epoch(stop)? {
            return Ok(stopped);
        }
        let (rec, improved) = f.end_epoch()?;
        on_epoch(&rec, improved);
    }
    Ok(FitOutcome { completed: true, state: f.state, last_checkpoint: f.last.map(|l| l.1) })
}

/// The state `fit` starts from: the newest good checkpoint of `store` restored into `vs` and
/// `opt` (with `resume`), or a fresh one (an empty directory; refused without `resume` otherwise).
fn restore(
    store: &CheckpointStore,
    vs: &VarStore,
    opt: &mut Adam,
    fingerprint: &BTreeMap<String, String>,
    resume: bool,
    run_dir: &Path,
) -> Result<FitState, FitError> {
    if store.list().is_empty() {
        if resume {
            tracing::info!("--resume: no checkpoint yet in {}, starting fresh", store.dir().display());
        }
        return Ok(FitState::default());
    }
    if !resume {
        return Err(FitError::Exists(run_dir.to_path_buf()));
    }
    let (ckpt, skipped) = store.load_latest(fingerprint)?;
    for s in &skipped {
        tracing::warn!("refused checkpoint: {s}");
    }
    let dir = store.dir().join(format!("ckpt-{:012}", ckpt.updates));
    ckpt.copy_group_into(vs, "net").map_err(|source| FitError::RestoreGroup { dir: dir.clone(), source })?;
    let opt_state = ckpt
        .group("optimizer")
        .ok_or_else(|| FitError::Restore { dir: dir.clone(), message: "lacks the tensor group 'optimizer'".into() })?;
    opt.load_state(opt_state).map_err(|message| FitError::Restore { dir: dir.clone(), message })?;
    let state: FitState = serde_json::from_value(ckpt.state.clone())
        .map_err(|e| FitError::Restore { dir: dir.clone(), message: format!("training state: {e}") })?;
    tracing::info!(
        epoch = state.epoch + 1,
        batch = state.next_batch,
        steps = state.steps,
        "resumed from {}",
        dir.display()
    );
    Ok(state)
}

/// One `fit` in progress: what it trains, where it writes, and its state.
struct Fitting<'a> {
    task: &'a mut dyn Trainable,
    vs: &'a VarStore,
    cfg: &'a FitConfig,
    fingerprint: &'a BTreeMap<String, String>,
    /// Training examples.
    n: usize,
    /// Whole batches of them per epoch.
    batches: usize,
    /// Batches over all epochs (the cosine schedule's length).
    total_steps: u64,
    names: Vec<String>,
    best_idx: usize,
    store: CheckpointStore,
    best_store: CheckpointStore,
    opt: Adam,
    state: FitState,
    sinks: Sinks,
    last: Option<(u64, PathBuf)>,
    session_steps: u64,
}

impl Fitting<'_> {
    fn checkpoint(&self) -> Checkpoint {
        Checkpoint {
            updates: self.state.steps,
            groups: vec![
                ("net".into(), vars_of(self.vs)),
                (
                    "optimizer".into(),
                    self.opt.state().into_iter().map(|(k, t)| (k, t.to_device(Device::Cpu))).collect(),
                ),
            ],
            fingerprint: self.fingerprint.clone(),
            state: serde_json::to_value(&self.state).expect("state serializes"),
            replay_snapshot: None,
            attachments: self.cfg.attachments.clone(),
        }
    }

    fn progress_bar(&self) -> ProgressBar {
        let batches = self.batches as u64;
        let bar = if self.cfg.progress {
            ProgressBar::new(batches)
        } else {
            ProgressBar::with_draw_target(Some(batches), ProgressDrawTarget::hidden())
        };
        bar.set_style(
            ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} batches, {msg} ({elapsed} < {eta})")
                .expect("valid template")
                .progress_chars("=> "),
        );
        bar.set_prefix(format!("epoch {}/{}", self.state.epoch + 1, self.cfg.epochs));
        bar.set_position(self.state.next_batch as u64);
        bar
    }

    /// Trains the rest of the current epoch's batches; on a stop (the flag, or the session's
    /// step budget) checkpoints and returns the outcome instead.
    fn train_epoch(&mut self, stop: &AtomicBool) -> Result<Option<FitOutcome>, FitError> {
        let (cfg, epoch) = (self.cfg, self.state.epoch);
        let mut order: Vec<usize> = (0..self.n).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(derive_seed(cfg.seed, epoch as u64, u64::MAX)));
        let bar = self.progress_bar();
        let mut loss_sum = f64::from_bits(self.state.loss_sum_bits);
        let started = Instant::now();
        let seconds_before = self.state.epoch_seconds;
        while self.state.next_batch < self.batches {
            if stop.load(Ordering::SeqCst) || cfg.stop_after_steps.is_some_and(|s| self.session_steps >= s) {
                bar.abandon_with_message("stopped");
                self.state.loss_sum_bits = loss_sum.to_bits();
                self.state.epoch_seconds = seconds_before + started.elapsed().as_secs_f64();
                return self.stopped().map(Some);
            }
            let b = self.state.next_batch;
            let l = self.train_batch(&order[b * cfg.batch_size..(b + 1) * cfg.batch_size])?;
            loss_sum += l;
            bar.set_message(format!("loss {:.4}", loss_sum / self.state.next_batch as f64));
            bar.inc(1);
        }
        bar.finish_and_clear();
        self.state.loss_sum_bits = loss_sum.to_bits();
        self.state.epoch_seconds = seconds_before + started.elapsed().as_secs_f64();
        Ok(None)
    }

    /// One optimizer step on the examples `idx` (batch `state.next_batch`); its loss.
    fn train_batch(&mut self, idx: &[usize]) -> Result<f64, FitError> {
        let (cfg, epoch, b) = (self.cfg, self.state.epoch, self.state.next_batch);
        let s = derive_seed(cfg.seed, epoch as u64, b as u64);
        tch::manual_seed(s as i64);
        self.task.reseed(s);
        let mut rng = ChaCha8Rng::seed_from_u64(s);
        self.opt.set_lr(cosine_lr(cfg.adam.lr, cfg.lr_end, self.state.steps, self.total_steps));
        let loss = self.task.train_loss(idx, &mut rng)?;
        self.opt.zero_grad();
        loss.f_backward()?;
        let _ = self.opt.step();
        let l = loss.f_double_value(&[])?;
        if !l.is_finite() {
            return Err(FitError::NonFinite { epoch: epoch + 1, batch: b, loss: l });
        }
        self.state.steps += 1;
        self.state.next_batch += 1;
        self.session_steps += 1;
        self.sinks.scalar("train/loss", self.state.steps as i64, l);
        Ok(l)
    }

    /// The outcome of a stop mid-epoch: a checkpoint of where it stopped (unless the last one is).
    fn stopped(&mut self) -> Result<FitOutcome, FitError> {
        let p = match &self.last {
            Some((steps, dir)) if *steps == self.state.steps => dir.clone(),
            _ => self.store.save(&self.checkpoint())?,
        };
        let s = &self.state;
        tracing::info!(
            epoch = s.epoch + 1,
            batch = s.next_batch,
            steps = s.steps,
            "stopped: checkpoint {}",
            p.display()
        );
        Ok(FitOutcome { completed: false, state: self.state.clone(), last_checkpoint: Some(p) })
    }

    /// Evaluates the finished epoch, records it, checkpoints (and the best one), writes its row
    /// and events; the record and whether it improved on the best.
    fn end_epoch(&mut self) -> Result<(EpochRecord, bool), FitError> {
        let (cfg, epoch) = (self.cfg, self.state.epoch);
        // The rate the epoch's last batch used.
        let lr = cosine_lr(cfg.adam.lr, cfg.lr_end, self.state.steps.saturating_sub(1), self.total_steps);
        let train_seconds = self.state.epoch_seconds;
        let eval_started = Instant::now();
        let es = derive_seed(cfg.seed, epoch as u64, u64::MAX - 1);
        tch::manual_seed(es as i64);
        self.task.reseed(es);
        let values = self.task.evaluate()?;
        let rec = EpochRecord {
            epoch: epoch + 1,
            train_loss: f64::from_bits(self.state.loss_sum_bits) / self.batches as f64,
            metrics: self.names.iter().cloned().zip(values.iter().copied()).collect(),
            train_seconds,
            eval_seconds: eval_started.elapsed().as_secs_f64(),
            lr,
        };
        let score = values[self.best_idx];
        let improved = self.state.best.is_none_or(|(_, b)| score > b);
        self.state.history.push(rec.clone());
        self.state.epoch += 1;
        self.state.next_batch = 0;
        self.state.loss_sum_bits = 0f64.to_bits();
        self.state.epoch_seconds = 0.0;
        if improved {
            self.state.best = Some((epoch + 1, score));
            self.best_store.save(&self.checkpoint())?;
        }
        let p = self.store.save(&self.checkpoint())?;
        self.last = Some((self.state.steps, p));
        write_csv(&self.sinks.csv, &self.names, &self.state.history)?;
        let step = (epoch + 1) as i64;
        self.sinks.scalar("epoch/train_loss", step, rec.train_loss);
        self.sinks.scalar("train/lr", step, lr);
        self.sinks.scalar("time/train_seconds", step, train_seconds);
        for (k, v) in &rec.metrics {
            self.sinks.scalar(&format!("test/{k}"), step, *v);
        }
        if let Some(w) = self.sinks.events.as_mut() {
            let _ = w.flush();
        }
        Ok((rec, improved))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Kind, nn, nn::Module};

    /// Linear regression onto a fixed target with dropout: tiny, but it has every random input
    /// the loop manages (shuffle, the batch generator, libtorch's dropout generator).
    struct Toy {
        net: nn::Linear,
        x: Tensor,
        y: Tensor,
    }

    impl Trainable for Toy {
        fn train_len(&self) -> usize {
            24
        }
        fn train_loss(&mut self, idx: &[usize], rng: &mut ChaCha8Rng) -> Result<Tensor, FitError> {
            let i = Tensor::from_slice(&idx.iter().map(|&i| i as i64).collect::<Vec<_>>());
            let noise = rand::Rng::random::<f32>(rng) as f64 * 0.01;
            let x = self.x.index_select(0, &i).dropout(0.3, true) + noise;
            Ok((self.net.forward(&x) - self.y.index_select(0, &i)).square().mean(Kind::Float))
        }
        fn evaluate(&mut self) -> Result<Vec<f64>, FitError> {
            let l = tch::no_grad(|| (self.net.forward(&self.x) - &self.y).square().mean(Kind::Float).double_value(&[]));
            Ok(vec![-l])
        }
        fn metric_names(&self) -> Vec<String> {
            vec!["neg_mse".into()]
        }
        fn best_metric(&self) -> String {
            "neg_mse".into()
        }
        fn reseed(&mut self, _seed: u64) {}
    }

    fn toy(vs: &VarStore) -> Toy {
        tch::manual_seed(3);
        let x = Tensor::randn([24, 4], (Kind::Float, Device::Cpu));
        let y = x.sum_dim_intlist(1, true, Kind::Float);
        Toy { net: nn::linear(vs.root() / "l", 4, 1, Default::default()), x, y }
    }

    fn cfg(stop: Option<u64>) -> FitConfig {
        FitConfig {
            epochs: 3,
            batch_size: 5,
            adam: AdamConfig { lr: 0.05, beta1: 0.9, beta2: 0.999, eps: 1e-8, clip_norm: None },
            lr_end: 0.005,
            seed: 11,
            keep: 2,
            progress: false,
            stop_after_steps: stop,
            attachments: Vec::new(),
        }
    }

    fn weights(vs: &VarStore) -> Vec<f32> {
        vars_of(vs).iter().flat_map(|(_, t)| Vec::<f32>::try_from(t.reshape([-1])).unwrap()).collect()
    }

    #[test]
    fn interrupted_and_resumed_equals_uninterrupted() {
        let _torch = crate::torch_test_lock();
        let fp = BTreeMap::from([("net".to_string(), "toy".to_string())]);
        let never = AtomicBool::new(false);
        let a = tempfile::tempdir().unwrap();
        let vs = VarStore::new(Device::Cpu);
        let mut t = toy(&vs);
        let full = fit(&mut t, &vs, &cfg(None), a.path(), &fp, false, &never, &mut |_, _| {}).unwrap();
        assert!(full.completed);
        assert_eq!((full.state.steps, full.state.history.len()), (12, 3));
        let want = weights(&vs);
        // A second fresh run in the same directory is refused.
        assert!(matches!(
            fit(&mut t, &vs, &cfg(None), a.path(), &fp, false, &never, &mut |_, _| {}),
            Err(FitError::Exists(_))
        ));

        // Stopped after 2, then 5 more steps (mid-epoch both times), resumed to the end.
        let b = tempfile::tempdir().unwrap();
        let mut stops = 0;
        for stop in [Some(2), Some(5), None] {
            let vs = VarStore::new(Device::Cpu);
            let mut t = toy(&vs);
            let o = fit(&mut t, &vs, &cfg(stop), b.path(), &fp, true, &never, &mut |_, _| {}).unwrap();
            if !o.completed {
                stops += 1;
                continue;
            }
            assert_eq!(stops, 2);
            assert_eq!(weights(&vs), want, "bit-identical weights after two interruptions");
            let untimed = |h: &[EpochRecord]| {
                h.iter().map(|r| EpochRecord { train_seconds: 0.0, eval_seconds: 0.0, ..r.clone() }).collect::<Vec<_>>()
            };
            assert_eq!(untimed(&o.state.history), untimed(&full.state.history), "same losses and metrics");
            assert_eq!(o.state.best.map(|b| b.0), full.state.best.map(|b| b.0));
        }
        // A different fingerprint is refused on resume.
        let vs = VarStore::new(Device::Cpu);
        let mut t = toy(&vs);
        let other = BTreeMap::from([("net".to_string(), "other".to_string())]);
        assert!(matches!(
            fit(&mut t, &vs, &cfg(None), b.path(), &other, true, &never, &mut |_, _| {}),
            Err(FitError::Load(_))
        ));
        let csv = std::fs::read_to_string(b.path().join("metrics/epochs.csv")).unwrap();
        assert_eq!(csv.lines().count(), 4, "{csv}");
        assert!(b.path().join("best/checkpoints").is_dir());
    }

    #[test]
    fn cosine_schedule_ends() {
        assert_eq!(cosine_lr(1.0, 0.1, 0, 10), 1.0);
        assert!((cosine_lr(1.0, 0.1, 10, 10) - 0.1).abs() < 1e-12);
        assert!((cosine_lr(1.0, 0.0, 5, 10) - 0.5).abs() < 1e-12);
    }
}
