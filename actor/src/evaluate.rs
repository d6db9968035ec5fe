//! Evaluation of a trained policy: the newest checkpoint's online network acting greedily
//! (ε = 0, collision-free: the best legal action by Q-value), with per-episode returns, coverage
//! and how often each action was chosen — the quickest way to see a policy that loops.
//!
//! It also reports what the Q-values say, to tell a learning problem from a plumbing one:
//! the mean Q of legal and of blocked moves (blocked moves are stored as terminal transitions, so a
//! network that cannot tell them apart drags every move's Q down), how often the chosen action is
//! the one-step oracle's best (the greedy baseline's choice, ties included), and the mean Q of the
//! first action against the discounted return that episode actually earned.

use tch::{Device, Tensor, nn::VarStore};

use common::config::Config;
use common::run::RunDir;

use learner::checkpoint::CheckpointStore;

use crate::env::{Action, Env};
use crate::policy::GreedyPolicy;
use crate::rollout::RolloutError;

/// What [`evaluate`] measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Evaluation {
    /// The checkpoint evaluated.
    pub checkpoint: String,
    /// Return of each episode.
    pub returns: Vec<f64>,
    /// Mean return.
    pub mean_return: f64,
    /// Mean final coverage.
    pub mean_coverage: f64,
    /// Fraction of steps each action (forward, backward, left, right, rotate-ccw, rotate-cw) was taken.
    pub action_fractions: [f64; Action::COUNT],
    /// Mean Q over the legal moves (forward/backward/left/right) of every step.
    pub mean_q_legal_moves: f64,
    /// Mean Q over the blocked moves of every step (NaN when none was blocked).
    pub mean_q_blocked_moves: f64,
    /// Mean Q over the rotations of every step.
    pub mean_q_rotations: f64,
    /// Fraction of steps whose chosen action earned the largest immediate reward among the legal
    /// actions (what the one-step oracle would have done, ties counted as agreement).
    pub oracle_agreement: f64,
    /// Fraction of steps where the oracle's best immediate reward was > 0 and the chosen action
    /// earned nothing.
    pub missed_reward: f64,
    /// Mean Q of the first chosen action of each episode.
    pub first_q: f64,
    /// Mean discounted return (`rainbow.gamma`) each episode earned from its first step.
    pub first_discounted_return: f64,
}

/// Plays `episodes` greedy episodes (seeds `seed`, `seed + 1`, …) with the online weights of the
/// run's newest good checkpoint (verified and chosen by the learner's [`CheckpointStore`]).
pub fn evaluate(cfg: &Config, dir: &RunDir, episodes: u64, seed: u64) -> Result<Evaluation, RolloutError> {
    let store = CheckpointStore::new(dir.root(), cfg.learner.keep_checkpoints);
    let (ckpt, _) = store
        .load_latest(&learner::train::fingerprint(cfg))
        .map_err(|e| RolloutError::Io(e.to_string()))?;
    let vs = VarStore::new(Device::Cpu);
    let net = nets::Network::new(&(vs.root() / "net"), &cfg.network, seed)?;
    let online = ckpt.group("online").ok_or_else(|| RolloutError::Io("checkpoint lacks the online group".into()))?;
    let vars = vs.variables();
    tch::no_grad(|| -> Result<(), RolloutError> {
        for (name, t) in online {
            let mut v = vars.get(name).ok_or_else(|| RolloutError::Io(format!("checkpoint variable {name} is not in the network")))?.shallow_clone();
            v.f_copy_(t).map_err(nets::NetError::Torch)?;
        }
        Ok(())
    })?;
    let mut env = Env::from_config(cfg)?;
    let n = cfg.cloud.max_points as i64;
    let gamma = cfg.rainbow.gamma;
    let mut counts = [0u64; Action::COUNT];
    let (mut returns, mut coverage) = (Vec::new(), 0.0);
    let mut q_sums = [Mean::default(); 3]; // legal moves, blocked moves, rotations
    let (mut agree, mut missed, mut first_q, mut first_g) = (Mean::default(), Mean::default(), Mean::default(), Mean::default());
    for e in 0..episodes {
        env.reset(seed + e);
        let mut obs = env.observation();
        let (mut g, mut discount) = (0.0, 1.0);
        while !env.is_over() {
            let input = nets::Input::from_counts(Tensor::from_slice(&obs.points).view([1, n, 3]), &[obs.len as i64])?;
            let q: Vec<f32> = Vec::try_from(tch::no_grad(|| net.forward_rl(&input, false))?.q.view([-1])).map_err(nets::NetError::Torch)?;
            let legal = env.legal_mask();
            for (i, a) in Action::ALL.into_iter().enumerate() {
                let group = if matches!(a, Action::RotateCcw | Action::RotateCw) { 2 } else if legal[i] { 0 } else { 1 };
                q_sums[group].add(q[i] as f64);
            }
            let mut ranking: Vec<usize> = (0..Action::COUNT).collect();
            ranking.sort_by(|&a, &b| q[b].total_cmp(&q[a]));
            let Some(a) = ranking.into_iter().map(|i| Action::from_index(i).expect("< 6")).find(|&a| env.is_legal(a)) else { break };
            if env.stats().steps == 0 {
                first_q.add(q[a.index()] as f64);
            }
            let look = GreedyPolicy::lookahead(&env);
            let best = look.iter().flatten().map(|(t, _)| t.reward).fold(f32::NEG_INFINITY, f32::max);
            counts[a.index()] += 1;
            let t = env.step(a);
            agree.add(if t.reward >= best { 1.0 } else { 0.0 });
            missed.add(if best > 0.0 && t.reward <= 0.0 { 1.0 } else { 0.0 });
            g += discount * t.reward as f64;
            discount *= gamma;
            env.observe(&mut obs);
        }
        first_g.add(g);
        returns.push(env.stats().episode_return);
        coverage += env.coverage();
    }
    let total = counts.iter().sum::<u64>().max(1) as f64;
    let k = returns.len().max(1) as f64;
    Ok(Evaluation {
        checkpoint: store.dir().join(format!("ckpt-{:012}", ckpt.updates)).display().to_string(),
        mean_return: returns.iter().sum::<f64>() / k,
        mean_coverage: coverage / k,
        returns,
        action_fractions: counts.map(|c| c as f64 / total),
        mean_q_legal_moves: q_sums[0].get(),
        mean_q_blocked_moves: q_sums[1].get(),
        mean_q_rotations: q_sums[2].get(),
        oracle_agreement: agree.get(),
        missed_reward: missed.get(),
        first_q: first_q.get(),
        first_discounted_return: first_g.get(),
    })
}

/// A running mean (NaN when empty).
#[derive(Debug, Clone, Copy, Default)]
struct Mean {
    sum: f64,
    n: u64,
}

impl Mean {
    fn add(&mut self, x: f64) {
        self.sum += x;
        self.n += 1;
    }
    fn get(&self) -> f64 {
        if self.n == 0 { f64::NAN } else { self.sum / self.n as f64 }
    }
}
