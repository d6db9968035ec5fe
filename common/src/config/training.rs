//! Config of training: Rainbow, actors, learner, run directory (paper §5; ARCHITECTURE.md, processes).

use serde::{Deserialize, Serialize};

use super::Checker;

/// The distributional loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossKind {
    /// Squared error Σ_i (p_i − m_i)² between the predicted and the projected target
    /// distribution (a literal reading of the paper's "L2"; kept as an option).
    L2,
    /// Cross-entropy −Σ_i m_i log p_i of the projected target distribution (C51, Rainbow and
    /// the paper's authors' code).
    CrossEntropy,
}

/// Rainbow hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RainbowConfig {
    /// Training episodes in total (paper: 10 000).
    pub episodes: u64,
    /// ε at the start of the linear schedule (paper: 1).
    pub epsilon_start: f64,
    /// ε at the end of the linear schedule (paper: 0).
    pub epsilon_end: f64,
    /// Episodes over which ε decays linearly (paper: 3000).
    pub epsilon_decay_episodes: u64,
    /// Episodes the actors finish (all together, from their `actors/actor-<id>.json` totals)
    /// before the learner's first update (paper: 200). `replay.min_size` stays a floor: learning
    /// starts when both hold. While it waits the learner draws and discards batches when
    /// `replay.samples_per_insert` > 0, so the rate limiter never stalls the actors; it logs when
    /// learning starts. 0: only `replay.min_size` applies.
    pub learning_starts_episodes: u64,
    /// Transitions per learner update (paper: 16).
    pub batch_size: usize,
    /// Adam learning rate (paper: 1e-6), at the start of the linear schedule.
    pub lr: f64,
    /// Learning rate at the end of the linear schedule (reached after `lr_decay_updates`).
    pub lr_end: f64,
    /// Updates over which the learning rate decays linearly from `lr` to `lr_end`; 0 keeps `lr`
    /// (paper: 0, a constant rate).
    pub lr_decay_updates: u64,
    /// Adam epsilon (paper: 1e-4).
    pub adam_eps: f64,
    /// Gradient-norm clipping threshold (paper: 1.5).
    pub grad_clip: f64,
    /// Multi-step return length n (Rainbow: 3; the authors' code: 1).
    pub n_step: usize,
    /// Discount γ (Rainbow: 0.99).
    pub gamma: f64,
    /// Learner updates between target-network copies (the authors' code: 8000).
    pub target_update_every: u64,
    /// Double-Q targets (online network picks the action, target network evaluates it).
    pub double_q: bool,
    /// The distributional loss (both presets: `cross-entropy`). The paper's text says "L2", but
    /// the authors' code trains with the C51/Rainbow cross-entropy; their "L2" is the projection
    /// onto the support and the gradient-norm clipping. `l2` (the squared distance between the
    /// distributions) is kept as an option, but its gradient is far weaker: with respect to the
    /// logits z, cross-entropy gives p − m, while L2 gives 2·p ⊙ (d − p·d) with d = p − m, i.e.
    /// each component is scaled by ≈ 2·p_i. For a prediction spread evenly over the 51 atoms
    /// and a one-hot target the ratio of the norms is exactly N/2 = 25.5 (more when the
    /// prediction is spread wider, ~2/p_max in general), which at the paper's lr 1e-6 with
    /// Adam ε 1e-4 leaves many steps inside ε and learning stalled. Priorities are the
    /// per-transition loss either way.
    pub loss: LossKind,
}

impl RainbowConfig {
    pub(super) fn new(paper: bool) -> Self {
        if paper {
            RainbowConfig {
                episodes: 10_000,
                epsilon_start: 1.0,
                epsilon_end: 0.0,
                epsilon_decay_episodes: 3_000,
                learning_starts_episodes: 200,
                batch_size: 16,
                lr: 1e-6,
                lr_end: 1e-6,
                lr_decay_updates: 0,
                adam_eps: 1e-4,
                grad_clip: 1.5,
                n_step: 3,
                gamma: 0.99,
                target_update_every: 8_000,
                double_q: true,
                loss: LossKind::CrossEntropy,
            }
        } else {
            // cpu preset, tuned with `deploy/launch.sh --actors 2` on a 2-core machine (README,
            // "What to expect"): the learner makes ~40 updates/s, so 1.5 episodes/s of data at
            // samples-per-insert 4; ε reaches its floor after ~2.5 minutes. γ = 0.9 rather than
            // 0.99: the reward is front-loaded (the one-step greedy oracle doubles the random
            // return), and a 10-step horizon bootstraps far faster than a 100-step one — with
            // 0.99 the Q-values were still 70 when the policy earned 45. lr 1e-3, decaying to
            // 1e-4 over 180 000 updates (the 2-hour budget at ~30 updates/s): at a constant 1e-3
            // the return rose for 15 minutes and then stayed at ~130; decaying over 60 000 updates,
            // a 110-minute run (seed 1) ended 23.7 below the greedy oracle, over 180 000 updates
            // the same seed ended 4.8 below it (not significant), still rising (README).
            // ε: 1 → 0, as the paper's, over 1 300 episodes — 30 % of the ~4 300 episodes a 2-hour
            // budget makes at 512 points (~15.8 updates/s, ~26 updates per episode at
            // samples-per-insert 4), the paper's 3 000 of 10 000 — so that most of the data comes
            // from the greedy policy itself (issue 26 §3; until then ε stopped at 0.05 after 200
            // episodes). Measured at 15 000 updates, seed 101, validation seed 1 000 000
            // (docs/experiments.md): ε → 0 over 200 episodes, plain greedy 87.0 with 73.8 % of its
            // steps from a revisited state; Ape-X's per-actor ε (0.4 and 0.0007 for 2 actors) 77.3
            // and 70.1 %: no clear difference this early, both still loop.
            RainbowConfig {
                episodes: 20_000,
                epsilon_start: 1.0,
                epsilon_end: 0.0,
                epsilon_decay_episodes: 1_300,
                learning_starts_episodes: 10,
                batch_size: 16,
                lr: 1e-3,
                lr_end: 1e-4,
                lr_decay_updates: 180_000,
                adam_eps: 1e-4,
                grad_clip: 10.0,
                n_step: 3,
                gamma: 0.9,
                target_update_every: 500,
                double_q: true,
                loss: LossKind::CrossEntropy,
            }
        }
    }
    pub(super) fn check(&self, c: &mut Checker) {
        c.at_least("rainbow.episodes", self.episodes, 1);
        c.within("rainbow.epsilon_start", self.epsilon_start, 0.0, 1.0);
        c.within("rainbow.epsilon_end", self.epsilon_end, 0.0, 1.0);
        c.at_least("rainbow.batch_size", self.batch_size as u64, 1);
        c.positive("rainbow.lr", self.lr);
        c.positive("rainbow.lr_end", self.lr_end);
        c.positive("rainbow.adam_eps", self.adam_eps);
        c.positive("rainbow.grad_clip", self.grad_clip);
        c.at_least("rainbow.n_step", self.n_step as u64, 1);
        c.check(
            self.gamma > 0.0 && self.gamma <= 1.0,
            "rainbow.gamma",
            format!("must be in (0, 1], got {}", self.gamma),
        );
        c.at_least("rainbow.target_update_every", self.target_update_every, 1);
    }

    /// The learning rate after `updates` updates (linear from `lr` to `lr_end`).
    pub fn lr_at(&self, updates: u64) -> f64 {
        if self.lr_decay_updates == 0 {
            return self.lr;
        }
        let f = (updates as f64 / self.lr_decay_updates as f64).min(1.0);
        self.lr + (self.lr_end - self.lr) * f
    }

    /// ε of the global linear schedule after `episodes` finished episodes.
    pub fn epsilon_at(&self, episodes: u64) -> f64 {
        if self.epsilon_decay_episodes == 0 {
            return self.epsilon_end;
        }
        let f = (episodes as f64 / self.epsilon_decay_episodes as f64).min(1.0);
        self.epsilon_start + (self.epsilon_end - self.epsilon_start) * f
    }
}

impl Default for RainbowConfig {
    fn default() -> Self {
        Self::new(false)
    }
}

/// How actors explore.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EpsilonMode {
    /// The paper's global linear schedule; ε comes with the weights.
    Global,
    /// Ape-X: actor i of N uses ε_i = 0.4^(1 + 7·i/(N−1)).
    ApeX,
}

/// Where an actor's Q-values come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InferenceMode {
    /// Each actor runs its own copy of the network, one observation at a time, on its CPU thread.
    #[default]
    Local,
    /// Actors send observations to one inference service on the learner host (`learner infer`,
    /// started by the supervisor), which runs one batched forward for all waiting actors, on the
    /// GPU when there is one (SEED RL's split; ε-greedy and collision-free exploration stay in the
    /// actor).
    Central,
}

/// The actor processes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorsConfig {
    /// Actor processes (`launch.sh --actors` overrides it).
    pub count: usize,
    /// How ε is chosen.
    pub epsilon_mode: EpsilonMode,
    /// Environment steps between checks for newer weights (never blocks).
    pub weight_poll_steps: u64,
    /// libtorch intra-op threads per actor (1: one CPU thread per actor).
    pub torch_threads: usize,
    /// Local networks or the central inference service (the paper's 161 M-parameter network acts
    /// about once a second per CPU actor at batch 1; batched on a GPU it is orders faster).
    pub inference: InferenceMode,
    /// With central inference: how long an actor waits for its Q-values before it fails with an
    /// error naming the service (the supervisor restarts it; it never acts on older Q-values).
    pub inference_timeout_ms: u64,
    /// With central inference: the most observations in one forward (0: `actors.count`).
    pub inference_max_batch: usize,
    /// With central inference: after the first waiting request, how long the service gathers more
    /// before its forward (µs); a full batch goes at once.
    pub inference_gather_us: u64,
    /// With central inference: libtorch intra-op threads of the service on the CPU.
    pub inference_threads: usize,
}

impl ActorsConfig {
    pub(super) fn new(_paper: bool) -> Self {
        ActorsConfig {
            count: 8,
            epsilon_mode: EpsilonMode::Global,
            weight_poll_steps: 100,
            torch_threads: 1,
            inference: InferenceMode::Local,
            inference_timeout_ms: 1000,
            inference_max_batch: 0,
            inference_gather_us: 200,
            inference_threads: 1,
        }
    }
    /// The most observations the inference service batches.
    pub fn inference_batch(&self) -> usize {
        if self.inference_max_batch == 0 { self.count } else { self.inference_max_batch }
    }
    pub(super) fn check(&self, c: &mut Checker) {
        c.at_least("actors.count", self.count as u64, 1);
        c.at_least("actors.weight_poll_steps", self.weight_poll_steps, 1);
        c.at_least("actors.torch_threads", self.torch_threads as u64, 1);
        c.at_least("actors.inference_timeout_ms", self.inference_timeout_ms, 1);
        c.at_least("actors.inference_threads", self.inference_threads as u64, 1);
    }
}

impl Default for ActorsConfig {
    fn default() -> Self {
        Self::new(false)
    }
}

/// Where the learner computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Device {
    /// CUDA when available, CPU otherwise.
    Auto,
    /// Always the CPU.
    Cpu,
    /// CUDA device 0; an error when none is usable.
    Cuda,
}

/// The learner process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Compute device.
    pub device: Device,
    /// Updates between weight broadcasts to the actors.
    pub publish_every: u64,
    /// Minutes between checkpoints (one is also written at shutdown). A learner that crashes is
    /// restarted from its newest checkpoint, so this bounds the updates a crash costs. cpu: 2
    /// (a cpu-preset checkpoint takes ~20 ms); paper: 10 (online, target and Adam's two moments
    /// are ~2.6 GB, seconds to write).
    pub checkpoint_minutes: f64,
    /// Checkpoints kept; older ones are deleted.
    pub keep_checkpoints: usize,
    /// Updates between metric rows in `metrics/learner.csv`.
    pub log_every: u64,
    /// libtorch intra-op threads of the learner (0: libtorch's default).
    pub torch_threads: usize,
    /// Two threads per update (issue 28): each update's two forwards over the next observations
    /// (online and target network, no gradient: the target distribution of §5's double-Q loss)
    /// run on a second thread beside the training forward, and the target network's forward over
    /// the next batch (with its first stage's K-NN) beside the backward and Adam step. Each update
    /// is bitwise what it is without (the training forward's batch-norm and spectral-norm buffer
    /// writes wait until both threads are done; a network that samples by FPS keeps its forwards
    /// in order). For the next batch's work the training loop samples that batch before it sends
    /// this update's priorities: one update of priority lag (Ape-X's learner prefetches alike), so
    /// a run with it trains on slightly different batches than one without. It takes a second
    /// core, which on the cpu preset is mostly idle (the actors wait on the rate limiter). cpu: on;
    /// paper: off (not measured on a GPU).
    pub overlap_next: bool,
    /// Set glibc's `malloc` thresholds in the learner, its benchmark and the inference service so
    /// that libtorch's tensors reuse memory the process has instead of mapping fresh pages for
    /// every large one (`learner::tune_allocator`; issue 28: 1.15–1.2× on the cpu preset's update,
    /// and without it a two-thread update slowed over a run). The memory a forward frees stays with
    /// the process. Off: glibc's defaults. cpu and paper: on.
    pub tune_allocator: bool,
    /// The training forward's batch norms (with the ReLU after them) by `nets`' fused kernel
    /// (`nets::kernels`, issue 44: two passes each way, sums in f64) where it applies, f32 on the
    /// CPU; elsewhere, or off, the composite form of libtorch ops. Not the same rounding, the same
    /// function: checked against the f64 reference (`tests/reference.rs`) and by `learner chaos`.
    /// cpu and paper: on (the paper preset on a GPU takes the composite form).
    pub fused_batch_norm: bool,
    /// The first linear layer of each concatenate-and-halve encoder stage (Classif and Segm cores)
    /// applied before the K-NN gather in the learner's update (`nets::kernels::with_gather_product`,
    /// issue 44): the product over a level's points, gathered, instead of over every neighbourhood
    /// row. The same function, other rounding (checked as `fused_batch_norm` is). cpu and paper: on.
    pub gather_product: bool,
}

impl LearnerConfig {
    pub(super) fn new(paper: bool) -> Self {
        LearnerConfig {
            device: Device::Auto,
            publish_every: if paper { 100 } else { 20 },
            checkpoint_minutes: if paper { 10.0 } else { 2.0 },
            keep_checkpoints: 3,
            log_every: if paper { 500 } else { 50 },
            torch_threads: if paper { 0 } else { 1 },
            overlap_next: !paper,
            tune_allocator: true,
            fused_batch_norm: true,
            gather_product: true,
        }
    }
    pub(super) fn check(&self, c: &mut Checker) {
        c.at_least("learner.publish_every", self.publish_every, 1);
        c.positive("learner.checkpoint_minutes", self.checkpoint_minutes);
        c.at_least("learner.keep_checkpoints", self.keep_checkpoints as u64, 1);
        c.at_least("learner.log_every", self.log_every, 1);
    }
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self::new(false)
    }
}

/// Run directory, naming and the master seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Directory under which run directories are created (`runs/<name>/`).
    pub root: String,
    /// Run name; empty: a timestamp.
    pub name: String,
    /// Master seed; every actor, the learner and the replay server derive their streams from it.
    pub seed: u64,
}

impl RunConfig {
    pub(super) fn new(_paper: bool) -> Self {
        RunConfig { root: "runs".into(), name: String::new(), seed: 1 }
    }
    pub(super) fn check(&self, c: &mut Checker) {
        c.check(!self.root.is_empty(), "run.root", "must not be empty");
        c.check(
            self.name.chars().all(|ch| ch.is_ascii_alphanumeric() || "-_.".contains(ch)),
            "run.name",
            format!("may hold only ASCII letters, digits, '-', '_' and '.', got '{}'", self.name),
        );
    }
}

impl Default for RunConfig {
    fn default() -> Self {
        Self::new(false)
    }
}
