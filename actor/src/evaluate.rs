//! Evaluation of a trained policy: the newest checkpoint's online network acting greedily
//! (ε = 0, collision-free: the best legal action by Q-value), with per-episode returns, coverage
//! and how often each action was chosen — the quickest way to see a policy that loops.

use tch::{Device, Tensor, nn::VarStore};

use common::config::Config;
use common::run::RunDir;

use learner::checkpoint::CheckpointStore;

use crate::env::{Action, Env};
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
    let mut counts = [0u64; Action::COUNT];
    let (mut returns, mut coverage) = (Vec::new(), 0.0);
    for e in 0..episodes {
        env.reset(seed + e);
        let mut obs = env.observation();
        while !env.is_over() {
            let input = nets::Input::from_counts(Tensor::from_slice(&obs.points).view([1, n, 3]), &[obs.len as i64])?;
            let q: Vec<f32> = Vec::try_from(tch::no_grad(|| net.forward_rl(&input, false))?.q.view([-1])).map_err(nets::NetError::Torch)?;
            let mut ranking: Vec<usize> = (0..Action::COUNT).collect();
            ranking.sort_by(|&a, &b| q[b].total_cmp(&q[a]));
            let Some(a) = ranking.into_iter().map(|i| Action::from_index(i).expect("< 6")).find(|&a| env.is_legal(a)) else { break };
            counts[a.index()] += 1;
            env.step(a);
            env.observe(&mut obs);
        }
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
    })
}
