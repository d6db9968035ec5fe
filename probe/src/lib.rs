//! `probe`: the learnability probe: can the configured network, trained by the real
//! learner, learn from observations what an RL agent most needs in this task — which moves are
//! blocked and how much each action earns right now — in a few minutes?
//!
//! It plays random-policy episodes and, at every state, asks the one-step oracle (the greedy
//! baseline's lookahead) what every action earns: a blocked move earns nothing and ends the
//! episode (what collision-free exploration stores), a legal action earns its reward. It then runs
//! [`learner::train::Learner::update`] on terminal transitions with those returns — the Q-function
//! of γ = 0 — and reports, on held-out states, the mean Q of blocked and of legal moves and how
//! often the best legal action by Q is the oracle's. An RL run that cannot beat random while the
//! probe can points at exploration or bootstrapping; a probe that cannot learn points at the
//! network or its input.
//!
//! It is a crate of its own because it is the one tool that needs both sides: the simulator
//! (`actor`) for the states and the oracle, and the learner (`learner`) for the updates. Neither of
//! those crates depends on the other.

use common::cloud::PaddedCloud;
use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tch::Device;

use common::config::Config;
use learner::train::Learner;
use transport::wire::{Batch, ItemKey};

use sim::agent::{Act, Actor, Flow, run_episode};
use sim::env::{Action, Env};
use sim::policy::GreedyPolicy;

/// Why the probe failed.
#[derive(Debug, thiserror::Error)]
pub enum ProbeError {
    /// The environment could not be built.
    #[error(transparent)]
    Env(#[from] sim::env::EnvError),
    /// The network failed.
    #[error(transparent)]
    Net(#[from] nets::NetError),
    /// The learner failed (building it, an update, or its Q-values).
    #[error(transparent)]
    Learner(#[from] learner::train::TrainError),
}

/// One state with what every action earns (None: blocked).
struct Sample {
    obs: PaddedCloud,
    rewards: [Option<f32>; Action::COUNT],
}

/// One evaluation of the probe.
#[derive(Debug, Clone, Serialize)]
pub struct ProbePoint {
    /// Updates done.
    pub updates: u64,
    /// Mean training loss since the previous point.
    pub loss: f64,
    /// Held-out mean Q of blocked moves.
    pub q_blocked: f64,
    /// Held-out mean Q of legal actions.
    pub q_legal: f64,
    /// Held-out mean |Q − (r + bonus)| over legal actions.
    pub abs_error_legal: f64,
    /// Held-out fraction of states where the best legal action by Q earns the oracle's best reward.
    pub oracle_agreement: f64,
    /// Held-out fraction of blocked moves whose Q is below every legal action's Q.
    pub blocked_ranked_last: f64,
}

/// The probe's result.
#[derive(Debug, Clone, Serialize)]
pub struct ProbeReport {
    /// Training states.
    pub train_states: usize,
    /// Held-out states.
    pub test_states: usize,
    /// Fraction of (state, move) pairs that are blocked.
    pub blocked_fraction: f64,
    /// What a policy picking uniformly among legal actions agrees with the oracle (the chance level).
    pub chance_agreement: f64,
    /// Fraction of blocked moves for which a hand-made rule fires: a point above floor level
    /// less than 1.5 cells ahead in the move's direction and within half a cell of its line.
    pub rule_fires_blocked: f64,
    /// Fraction of free moves for which the same rule fires. The two together say how much of
    /// "blocked" the observation shows at all.
    pub rule_fires_free: f64,
    /// One row per evaluation.
    pub points: Vec<ProbePoint>,
}

/// The probe's actor in the environment loop: uniformly random legal moves, recording each state's
/// observation and the reward of every action (the one-step oracle's view) until it has `states`.
struct Sampler {
    rng: ChaCha8Rng,
    states: usize,
    out: Vec<Sample>,
}

impl Actor for Sampler {
    type Error = std::convert::Infallible;
    fn observe_first(&mut self, _env: &Env, _seed: u64) -> Result<(), Self::Error> {
        Ok(())
    }
    fn act(&mut self, env: &mut Env) -> Result<Act, Self::Error> {
        if self.out.len() >= self.states {
            return Ok(Act::Stop);
        }
        let look = GreedyPolicy::lookahead(env);
        let rewards = std::array::from_fn(|i| look[i].as_ref().map(|(t, _)| t.reward));
        self.out.push(Sample { obs: env.observation(), rewards });
        let legal = env.legal_actions();
        Ok(Act::Took(env.step(legal[self.rng.random_range(0..legal.len())])))
    }
    fn observe(&mut self, _env: &Env, _t: &sim::env::Step) -> Result<Flow, Self::Error> {
        Ok(Flow::Continue)
    }
}

fn collect(cfg: &Config, states: usize, seed: u64) -> Result<Vec<Sample>, ProbeError> {
    // The probe's targets are the simulator's one-step returns, the oracle's own: ground-truth
    // labels, whatever labeler the config's reward names (this crate loads no discriminator).
    let mut cfg = cfg.clone();
    cfg.reward.labels = common::config::LabelSource::Oracle;
    let mut env = Env::from_config(&cfg)?;
    let mut sampler = Sampler { rng: ChaCha8Rng::seed_from_u64(seed), states, out: Vec::with_capacity(states) };
    let mut episode = 0;
    while sampler.out.len() < states {
        let Ok(_) = run_episode(&mut env, &mut sampler, seed.wrapping_mul(1000).wrapping_add(episode), |_, _| {});
        episode += 1;
    }
    Ok(sampler.out)
}

fn batch(cfg: &Config, items: &[(&Sample, usize)], bonus: f32) -> Batch {
    let b = items.len();
    let n = cfg.cloud.max_points;
    let mut obs = Vec::with_capacity(b * n * 3);
    for (s, _) in items {
        obs.extend_from_slice(&s.obs.points);
    }
    Batch {
        keys: (0..b as u32).map(|i| ItemKey { generation: i as u64, slot: i, _pad: 0 }).collect(),
        is_weights: vec![1.0; b],
        probabilities: vec![1.0 / b as f32; b],
        actions: items.iter().map(|&(_, a)| a as u32).collect(),
        returns: items.iter().map(|&(s, a)| s.rewards[a].map_or(cfg.env.collision_reward, |r| r + bonus)).collect(),
        discounts: vec![0.0; b],
        dones: vec![true; b],
        policy_versions: vec![0; b],
        actor_ids: vec![0; b],
        next_obs: obs.clone(),
        obs,
        obs_num_points: items.iter().map(|(s, _)| s.obs.num_points as u32).collect(),
        next_num_points: items.iter().map(|(s, _)| s.obs.num_points as u32).collect(),
        max_points: n,
        beta: 1.0,
        table_size: b as u64,
    }
}

/// Q-values of `samples` with the learner's online network.
fn q_values(cfg: &Config, learner: &Learner, samples: &[Sample]) -> Result<Vec<Vec<f32>>, ProbeError> {
    let n = cfg.cloud.max_points;
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(64) {
        let mut pts = Vec::with_capacity(chunk.len() * n * 3);
        for s in chunk {
            pts.extend_from_slice(&s.obs.points);
        }
        let counts: Vec<u32> = chunk.iter().map(|s| s.obs.num_points as u32).collect();
        out.extend(learner.q_values(&nets::Input::from_flat(&pts, &counts, n, Device::Cpu)?)?);
    }
    Ok(out)
}

/// Runs the probe: `states` training states and `states / 4` held-out ones from random episodes,
/// `updates` learner updates of `rainbow.batch_size`, an evaluation every `every` updates. A legal
/// action's return is its reward plus `bonus`, standing in for the value of going on (a blocked
/// move's is `env.collision_reward`), so that telling blocked from free matters as it does in RL.
pub fn probe(
    cfg: &Config,
    states: usize,
    updates: u64,
    every: u64,
    seed: u64,
    bonus: f32,
    mut progress: impl FnMut(&ProbePoint),
) -> Result<ProbeReport, ProbeError> {
    let train = collect(cfg, states, seed)?;
    let test = collect(cfg, (states / 4).max(1), seed ^ 0x7e57)?;
    let pairs: Vec<(usize, usize)> = (0..train.len()).flat_map(|s| (0..Action::COUNT).map(move |a| (s, a))).collect();
    let moves = |set: &[Sample]| set.iter().flat_map(|s| s.rewards[..4].iter()).count();
    let blocked = train.iter().flat_map(|s| s.rewards[..4].iter()).filter(|r| r.is_none()).count();
    let chance = test
        .iter()
        .map(|s| {
            let legal: Vec<f32> = s.rewards.iter().flatten().copied().collect();
            let best = legal.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            legal.iter().filter(|&&r| r >= best).count() as f64 / legal.len() as f64
        })
        .sum::<f64>()
        / test.len() as f64;
    // How far a hand-made geometric rule gets: "blocked" iff some point above the floor lies less
    // than 1.5 cells ahead in the move's direction and within half a cell of its line.
    let (mut tp, mut fp, mut nb, mut nl) = (0usize, 0usize, 0usize, 0usize);
    let floor = 0.1 - cfg.sensor.mount_height; // the frame's origin is the sensor
    for s in &train {
        for (a, dir) in [(0usize, [1.0f32, 0.0]), (1, [-1.0, 0.0]), (2, [0.0, 1.0]), (3, [0.0, -1.0])] {
            let hit = s.obs.points[..s.obs.num_points * 3].chunks(3).any(|q| {
                let along = q[0] * dir[0] + q[1] * dir[1];
                let side = (q[0] * dir[1] - q[1] * dir[0]).abs();
                q[2] > floor && along > 0.0 && along < 1.5 && side < 0.5
            });
            if s.rewards[a].is_none() {
                nb += 1;
                tp += hit as usize;
            } else {
                nl += 1;
                fp += hit as usize;
            }
        }
    }
    let mut learner = Learner::new(cfg, Device::Cpu)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xb0b);
    let mut points = Vec::new();
    let (mut loss, mut k) = (0.0, 0u64);
    for u in 1..=updates {
        let items: Vec<(&Sample, usize)> =
            pairs.choose_multiple(&mut rng, cfg.rainbow.batch_size).map(|&(s, a)| (&train[s], a)).collect();
        let st = learner.update(&batch(cfg, &items, bonus))?;
        loss += st.loss();
        k += 1;
        if u % every == 0 || u == updates {
            let q = q_values(cfg, &learner, &test)?;
            let (mut qb, mut nb, mut ql, mut nl, mut err, mut agree, mut last, mut nlast) =
                (0.0, 0, 0.0, 0, 0.0, 0.0, 0.0, 0);
            for (s, q) in test.iter().zip(&q) {
                let best_r = s.rewards.iter().flatten().copied().fold(f32::NEG_INFINITY, f32::max);
                let min_legal_q =
                    (0..Action::COUNT).filter(|&a| s.rewards[a].is_some()).map(|a| q[a]).fold(f32::INFINITY, f32::min);
                let mut pick = None;
                for a in 0..Action::COUNT {
                    match s.rewards[a] {
                        None => {
                            qb += q[a] as f64;
                            nb += 1;
                            last += if q[a] < min_legal_q { 1.0 } else { 0.0 };
                            nlast += 1;
                        }
                        Some(r) => {
                            ql += q[a] as f64;
                            nl += 1;
                            err += (q[a] - r - bonus).abs() as f64;
                            if pick.is_none_or(|p: usize| q[a] > q[p]) {
                                pick = Some(a);
                            }
                        }
                    }
                }
                agree += match pick {
                    Some(p) if s.rewards[p].is_some_and(|r| r >= best_r) => 1.0,
                    _ => 0.0,
                };
            }
            let div = |x: f64, n: usize| if n == 0 { f64::NAN } else { x / n as f64 };
            let p = ProbePoint {
                updates: u,
                loss: loss / k as f64,
                q_blocked: div(qb, nb),
                q_legal: div(ql, nl),
                abs_error_legal: div(err, nl),
                oracle_agreement: agree / test.len() as f64,
                blocked_ranked_last: div(last, nlast),
            };
            progress(&p);
            points.push(p);
            (loss, k) = (0.0, 0);
        }
    }
    Ok(ProbeReport {
        train_states: train.len(),
        test_states: test.len(),
        blocked_fraction: blocked as f64 / moves(&train).max(1) as f64,
        chance_agreement: chance,
        rule_fires_blocked: tp as f64 / nb.max(1) as f64,
        rule_fires_free: fp as f64 / nl.max(1) as f64,
        points,
    })
}
