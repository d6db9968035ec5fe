//! The rollout actor of the distributed system (ARCHITECTURE.md, steps 1–5): one process per actor, running the
//! simulator on one CPU thread with the network in inference mode, ε-greedy with the paper's
//! global schedule (ε comes with the weights) or Ape-X per-actor ε, collision-free exploration,
//! n-step assembly, and episode statistics.
//!
//! - **Collision-free exploration** (paper §4; the authors' code): actions are ranked — by Q-value
//!   when exploiting, in a random order when exploring — and the best legal one is taken
//!   ([`crate::adder::first_legal`]); every illegal action ranked above it is sent to replay as its
//!   colliding transition without moving the agent.
//! - **n-step returns**: assembled by [`crate::adder::NStepAdder`] from the episode's steps.
//! - **Initial priorities**: none is sent, so the replay server gives new items the running
//!   maximum priority seen so far (as PER, Rainbow and the authors' code do), starting from
//!   `replay.default_priority`.
//! - **Weights**: the newest are taken every `actors.weight_poll_steps` steps without blocking; until
//!   the first arrive the actor acts uniformly at random (ε = 1). Every transition carries the
//!   version it was acted with.
//! - **Inference** (`actors.inference`): `local`, the actor's own copy of the network; `central`,
//!   the run's inference service (`learner infer`) answers each greedy step's observation
//!   ([`transport::inference::InferenceClient`]), and the actor reads only the weights' header (version,
//!   ε). A greedy step's transition then carries the version the service used. No answer within
//!   `actors.inference_timeout_ms` makes the actor wait and ask again, backing off (the service
//!   is stalled or being restarted; counted in `inference_stalls`); it never acts on Q-values of
//!   another observation.
//! - **Restarts**: the actor's progress (episodes, steps, transitions) is kept in
//!   `actors/actor-<id>.json` in the run directory, written atomically after every episode. Episode
//!   `e` of actor `i` is seeded from `(run.seed, i, e)`, so a restarted actor continues its RNG stream
//!   with the episode it had not finished.

use common::cloud::PaddedCloud;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, nn::VarStore};

use common::config::{Config, EpsilonMode, InferenceMode};
use common::retry::Backoff;
use common::run::RunDir;
use common::seeds::actor_episode_seed;
use transport::client::{ActorClient, SendError};
use transport::inference::{InferenceClient, InferenceError};
use transport::wire::NStepTransition;
use transport::{Transport, TransportError};

use crate::adder::{EpisodeEnd, NStepAdder, first_legal};
use crate::episodes::{ActorState, EpisodeLog, EpisodeLogError};
use sim::agent::{Act, Actor, Episode, Flow, run_episode};
use sim::env::{Action, Env, Step};

/// Why an actor stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    /// The environment could not be built.
    #[error(transparent)]
    Env(#[from] sim::env::EnvError),
    /// The network could not be built or run, or new weights did not fit it.
    #[error(transparent)]
    Net(#[from] nets::NetError),
    /// The replay client could not be set up.
    #[error("connecting to the replay server")]
    Connect(#[source] TransportError),
    /// The inference service's client could not be set up.
    #[error("connecting to the inference service")]
    ConnectInference(#[source] TransportError),
    /// Central inference gave no Q-values.
    #[error("central inference")]
    Inference(#[from] InferenceError),
    /// A transition could not be sent.
    #[error("sending a transition to the replay server")]
    Send(#[from] SendError),
    /// Sending kept failing with a transport error for 5 minutes.
    #[error("sending transitions to the replay server has failed for 5 minutes")]
    SendFailing(#[source] SendError),
    /// The episode log (`episodes.csv`, the progress file) could not be opened or written.
    #[error(transparent)]
    EpisodeLog(#[from] EpisodeLogError),
}

/// Statistics of one finished episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSummary {
    /// Return.
    pub episode_return: f64,
    /// Legal steps.
    pub length: u32,
    /// Illegal actions tried (and sent as colliding transitions).
    pub collisions: u32,
    /// ε used.
    pub epsilon: f32,
    /// Newest policy version used.
    pub policy_version: u64,
}

/// Ape-X's ε_i = 0.4^(1 + 7·i/(N−1)) for actor `i` of `n`.
pub fn apex_epsilon(i: u32, n: usize) -> f32 {
    if n <= 1 {
        return 0.4;
    }
    0.4f64.powf(1.0 + 7.0 * i as f64 / (n - 1) as f64) as f32
}

/// Where an actor's Q-values come from (`actors.inference`).
enum Inference<T: Transport> {
    /// Its own network (the variables live in `vs`).
    Local { vs: VarStore, net: Box<nets::Network> },
    /// The run's inference service.
    Central(InferenceClient<T>),
}

/// One rollout actor: its environment and the agent that acts in it.
pub struct RolloutActor<T: Transport> {
    env: Env,
    agent: Agent<T>,
}

/// Everything of a rollout actor but its environment: the network (or the inference client),
/// the replay client, the weights' version and ε, and the progress.
struct Agent<T: Transport> {
    cfg: Config,
    /// `cfg.network_fingerprint()`: weights of another fingerprint are refused.
    network_fingerprint: u64,
    id: u32,
    client: ActorClient<T>,
    inference: Inference<T>,
    version: u64,
    epsilon: f32,
    have_weights: bool,
    /// Progress (persisted by [`RolloutActor::run`]).
    state: ActorState,
    /// Writes of `episodes.csv` rows or of the progress file that failed (a full disk, say):
    /// logged and counted, and the actor goes on.
    write_failures: u64,
}

impl<T: Transport> RolloutActor<T> {
    /// An actor `id` for `cfg`, connected through `transport`, resuming `state`.
    pub fn new(cfg: &Config, id: u32, transport: &T, state: ActorState) -> Result<Self, RolloutError> {
        tch::set_num_threads(cfg.actors.torch_threads as i32);
        let env = crate::labeler::env_from_config(cfg)?;
        let client = ActorClient::new(transport, cfg, id).map_err(RolloutError::Connect)?;
        let inference = match cfg.actors.inference {
            InferenceMode::Local => {
                let vs = VarStore::new(Device::Cpu);
                let seed = actor_episode_seed(cfg.run.seed, id, u64::MAX);
                let net = nets::Network::new(&(vs.root() / "net"), &cfg.network, seed)?;
                Inference::Local { vs, net: Box::new(net) }
            }
            InferenceMode::Central => {
                Inference::Central(InferenceClient::new(transport, cfg, id).map_err(RolloutError::ConnectInference)?)
            }
        };
        let agent = Agent {
            network_fingerprint: cfg.network_fingerprint(),
            cfg: cfg.clone(),
            id,
            client,
            inference,
            version: 0,
            epsilon: 1.0,
            have_weights: false,
            state,
            write_failures: 0,
        };
        Ok(RolloutActor { env, agent })
    }

    /// The policy version in use (0 before the first weights).
    pub fn policy_version(&self) -> u64 {
        self.agent.version
    }

    /// The actor's progress.
    pub fn state(&self) -> &ActorState {
        &self.agent.state
    }

    /// Writes of `episodes.csv` rows or of the progress file that failed so far.
    pub fn write_failures(&self) -> u64 {
        self.agent.write_failures
    }

    /// Plays one episode (the next of this actor's stream) through the environment loop,
    /// sending its transitions. Returns None when `stop` interrupted it.
    pub fn episode(&mut self, stop: &AtomicBool) -> Result<Option<EpisodeSummary>, RolloutError> {
        let agent = &mut self.agent;
        let seed = actor_episode_seed(agent.cfg.run.seed, agent.id, agent.state.episodes);
        let eps_used = if agent.have_weights { agent.epsilon } else { 1.0 };
        let mut rollout = Rollout {
            adder: NStepAdder::new(agent.cfg.rainbow.n_step, agent.cfg.rainbow.gamma as f32),
            steps_since_poll: agent.cfg.actors.weight_poll_steps, // poll before the first step
            obs: PaddedCloud::new(agent.cfg.cloud.max_points),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5eed),
            agent,
            stop,
            version: 0,
            collisions: 0,
            length: 0,
            ret: 0.0,
            t_env: Instant::now(),
        };
        if run_episode(&mut self.env, &mut rollout, seed, |_, _| {})? == Episode::Stopped {
            return Ok(None);
        }
        let (ret, length, collisions) = (rollout.ret, rollout.length, rollout.collisions);
        self.agent.state.episodes += 1;
        Ok(Some(EpisodeSummary {
            episode_return: ret,
            length,
            collisions,
            epsilon: eps_used,
            policy_version: self.agent.version,
        }))
    }

    /// Runs episodes until `stop`, committing each finished one to the run's episode log
    /// ([`crate::episodes`]: its `episodes.csv` row, then the actor's progress file).
    pub fn run(&mut self, dir: &RunDir, stop: &Arc<AtomicBool>) -> Result<(), RolloutError> {
        let id = self.agent.id;
        let mut log = EpisodeLog::open(dir, id, &mut self.agent.state)?;
        while !stop.load(Ordering::Relaxed) {
            let Some(s) = self.episode(stop)? else { break };
            let stats = self.env.stats();
            let fields = [
                id.to_string(),
                (self.agent.state.episodes - 1).to_string(),
                format!("{:.3}", s.episode_return),
                s.length.to_string(),
                s.collisions.to_string(),
                format!("{:.4}", s.epsilon),
                s.policy_version.to_string(),
                self.env.target_points().to_string(),
                format!("{:.4}", self.env.coverage()),
                stats.overflow_steps.to_string(),
            ];
            for (path, e) in log.commit(&fields, &self.agent.state)? {
                self.agent.write_failed(&path, &e);
            }
        }
        // Let the server acknowledge what was sent before the process goes away.
        if let Err(e) = self.agent.client.flush(std::time::Duration::from_secs(5)) {
            tracing::warn!("actor {id}: {e}");
        }
        Ok(())
    }
}

impl<T: Transport> Agent<T> {
    /// Logs and counts a failed metric or progress write (the first, then every 100th).
    fn write_failed(&mut self, path: &std::path::Path, e: &std::io::Error) {
        self.write_failures += 1;
        if self.write_failures == 1 || self.write_failures.is_multiple_of(100) {
            tracing::warn!(
                actor = self.id,
                failures = self.write_failures,
                "not written, the actor goes on: {}: {e}",
                path.display()
            );
        }
    }

    /// Takes the newest weights when newer ones were published. Weights of a network configured
    /// otherwise (their fingerprint) or a blob that does not import are refused, logged and
    /// counted (`weights_refused`), and the actor keeps acting on the weights it has: one bad
    /// publish never ends it (a restart would only read the same weights again).
    fn poll_weights(&mut self) -> Result<(), RolloutError> {
        let ours = self.network_fingerprint;
        let other = |theirs: u64| {
            format!("network fingerprint {theirs:016x}, this actor's {ours:016x} (another network config)")
        };
        let refuse = |state: &mut ActorState, version: u64, why: String| {
            state.weights_refused += 1;
            tracing::warn!(
                refused = state.weights_refused,
                "weights version {version} refused: {why}; keeping the weights it has"
            );
        };
        // Central inference needs only the version and ε; a local network takes the blob.
        let newest = match &self.inference {
            Inference::Local { vs, .. } => match self.client.newest_weights() {
                Ok(Some(w)) if w.network != ours => {
                    refuse(&mut self.state, w.version, other(w.network));
                    Ok(None)
                }
                Ok(Some(w)) => match nets::import_blob(vs, &w.blob) {
                    Ok(()) => Ok(Some((w.version, w.epsilon))),
                    Err(e) => {
                        refuse(&mut self.state, w.version, e.to_string());
                        Ok(None)
                    }
                },
                Ok(None) => Ok(None),
                Err(e) => Err(e),
            },
            Inference::Central(_) => match self.client.newest_weights_header() {
                Ok(Some(h)) if h.network != ours => {
                    refuse(&mut self.state, h.version, other(h.network));
                    Ok(None)
                }
                other => other.map(|h| h.map(|h| (h.version, h.epsilon))),
            },
        };
        match newest {
            Ok(Some((version, epsilon))) => {
                self.version = version;
                self.have_weights = true;
                self.epsilon = match self.cfg.actors.epsilon_mode {
                    EpsilonMode::ApeX => apex_epsilon(self.id, self.cfg.actors.count),
                    EpsilonMode::Global => epsilon.clamp(0.0, 1.0),
                };
            }
            Ok(None) => {}
            Err(e) => tracing::warn!("reading weights: {e}"),
        }
        Ok(())
    }

    /// The Q-values of `obs` and the policy version they come from; None when the inference
    /// service has no weights yet (the step then explores, as before the first weights), or
    /// when `stop` was set while waiting for it.
    ///
    /// A service that does not answer (stopped, restarting, overloaded) is waited for: the
    /// request is sent again after a pause that doubles from 100 ms up to 5 s, logged once per
    /// stall and counted (`inference_stalls`, `inference_stall_s`), so a stop of the service
    /// costs the actors time, never their process or the supervisor's restart budget.
    fn q_values(&mut self, obs: &PaddedCloud, stop: &AtomicBool) -> Result<Option<(Vec<f32>, u64)>, RolloutError> {
        let Inference::Central(c) = &mut self.inference else {
            let Inference::Local { net, .. } = &mut self.inference else { unreachable!() };
            return Ok(Some((net.q_values(&obs.points, obs.num_points)?, self.version)));
        };
        let mut backoff = common::retry::Backoff::new(Duration::from_millis(100), Duration::from_secs(5));
        loop {
            let answer = match c.q_values(&obs.points, obs.num_points) {
                Ok(a) => Some(Ok(Some((a.q, a.policy_version)))),
                Err(InferenceError::NoWeights) => Some(Ok(None)),
                Err(e @ (InferenceError::Timeout(_) | InferenceError::Send(_))) => {
                    if backoff.failing_since().is_none() {
                        self.state.inference_stalls += 1;
                        tracing::warn!(
                            stalls = self.state.inference_stalls,
                            "actor {}: {e}; waiting for the inference service, backing off",
                            self.id
                        );
                    }
                    None
                }
                Err(e) => Some(Err(e.into())),
            };
            if answer.is_some() || stop.load(Ordering::Relaxed) {
                if let Some(waited) = backoff.reset() {
                    self.state.inference_stall_s += waited.as_secs_f64();
                    tracing::info!("actor {}: inference waited for {:.1} s", self.id, waited.as_secs_f64());
                }
                return answer.unwrap_or(Ok(None));
            }
            backoff.sleep(stop);
        }
    }

    /// Sends `t`, retrying while the server applies backpressure or is away (a replay server that
    /// crashed and is being restarted: the transport connects to the next one by itself), until
    /// `stop`. Other transport errors are retried with a backoff for up to 5 minutes.
    fn send(&mut self, t: &NStepTransition<'_>, stop: &AtomicBool) -> Result<bool, RolloutError> {
        let mut backoff = Backoff::new(std::time::Duration::from_millis(50), std::time::Duration::from_secs(2));
        let mut timeouts = 0u32;
        loop {
            match self.client.send(t) {
                Ok(()) => {
                    self.state.transitions += 1;
                    if timeouts >= 6 {
                        tracing::info!("actor {}: the replay server takes transitions again", self.id);
                    }
                    return Ok(true);
                }
                Err(SendError::Transport(TransportError::Timeout(d))) if !stop.load(Ordering::Relaxed) => {
                    timeouts += 1;
                    if timeouts == 6 {
                        tracing::warn!(
                            "actor {}: no transition taken for {:?} (replay server rate limiting, or away): retrying",
                            self.id,
                            d * 6
                        );
                    }
                    continue;
                }
                Err(SendError::Transport(TransportError::Timeout(_))) => return Ok(false),
                Err(SendError::Transport(e @ TransportError::Ipc { .. })) if !stop.load(Ordering::Relaxed) => {
                    if backoff.failing_since().is_some_and(|s| s.elapsed() > std::time::Duration::from_secs(300)) {
                        return Err(RolloutError::SendFailing(SendError::Transport(e)));
                    }
                    let wait = backoff.next_wait();
                    tracing::warn!("actor {}: {e}: retrying in {wait:?}", self.id);
                    std::thread::sleep(wait);
                }
                // A stop was requested while sending: the transport may already be going down.
                Err(e) if stop.load(Ordering::Relaxed) => {
                    tracing::debug!("actor {}: send during shutdown: {e}", self.id);
                    return Ok(false);
                }
                Err(e) => return Err(e.into()),
            }
        }
    }

    /// Sends what the adder has ready; false when `stop` interrupted it.
    fn send_ready(&mut self, adder: &mut NStepAdder, stop: &AtomicBool) -> Result<bool, RolloutError> {
        let (t0, w0, a0) = (Instant::now(), self.client.window_wait_s(), self.client.implausible_acks());
        let mut all = true;
        for t in adder.ready() {
            if !self.send(&t, stop)? {
                all = false;
                break;
            }
        }
        self.state.send_s += t0.elapsed().as_secs_f64();
        self.state.window_wait_s += self.client.window_wait_s() - w0;
        self.state.implausible_acks += self.client.implausible_acks() - a0;
        if all {
            adder.clear_ready();
        }
        Ok(all)
    }
}

/// One episode of a rollout actor, as the environment loop drives it ([`Actor`]): ε-greedy over
/// the network's ranking (or a random one), collision-free exploration, n-step assembly and
/// sending, weights polled every `actors.weight_poll_steps` steps.
struct Rollout<'a, T: Transport> {
    agent: &'a mut Agent<T>,
    stop: &'a AtomicBool,
    rng: ChaCha8Rng,
    obs: PaddedCloud,
    adder: NStepAdder,
    steps_since_poll: u64,
    /// The version the current step's action was taken with.
    version: u64,
    collisions: u32,
    length: u32,
    ret: f64,
    /// When the current step's simulation began (after its Q-values).
    t_env: Instant,
}

impl<T: Transport> Actor for Rollout<'_, T> {
    type Error = RolloutError;

    fn observe_first(&mut self, env: &Env, seed: u64) -> Result<(), RolloutError> {
        if let Inference::Local { net, .. } = &self.agent.inference {
            net.reseed(seed);
        }
        env.observe(&mut self.obs);
        self.adder.reset(self.obs.clone());
        Ok(())
    }

    fn act(&mut self, env: &mut Env) -> Result<Act, RolloutError> {
        let agent = &mut *self.agent;
        if self.stop.load(Ordering::Relaxed) {
            return Ok(Act::Stop);
        }
        if self.steps_since_poll >= agent.cfg.actors.weight_poll_steps {
            agent.poll_weights()?;
            self.steps_since_poll = 0;
        }
        let eps = if agent.have_weights { agent.epsilon } else { 1.0 };
        // The version the step's action is taken with: the newest weights, or the ones the
        // inference service used for this observation.
        self.version = agent.version;
        let t_q = Instant::now();
        let greedy = if self.rng.random::<f32>() < eps { None } else { agent.q_values(&self.obs, self.stop)? };
        if self.stop.load(Ordering::Relaxed) {
            return Ok(Act::Stop);
        }
        self.t_env = Instant::now();
        agent.state.inference_s += (self.t_env - t_q).as_secs_f64();
        let ranking = match greedy {
            Some((q, v)) => {
                self.version = v;
                crate::qpolicy::QPolicy::ranking(&q)
            }
            None => {
                let mut r: Vec<usize> = (0..Action::COUNT).collect();
                r.shuffle(&mut self.rng);
                r
            }
        };
        let (chosen, illegal) = if agent.cfg.env.collision_free {
            first_legal(&ranking, |a| env.collision_step(a).map(|c| c.reward))
        } else {
            (Action::from_index(ranking[0]), Vec::new())
        };
        for (a, reward) in illegal {
            self.collisions += 1;
            self.adder.collision(a, reward, self.version);
        }
        let Some(action) = chosen else {
            // No legal action at all: the scenario left the agent boxed in; end the episode.
            tracing::warn!("actor {}: no legal action at {:?}", agent.id, env.pose());
            if !agent.send_ready(&mut self.adder, self.stop)? {
                return Ok(Act::Stop);
            }
            return Ok(Act::NoLegalAction);
        };
        Ok(Act::Took(env.step(action)))
    }

    fn observe(&mut self, env: &Env, t: &Step) -> Result<Flow, RolloutError> {
        let agent = &mut *self.agent;
        self.steps_since_poll += 1;
        if t.collided {
            self.collisions += 1; // collision-free exploration off: a terminal collision
        } else {
            self.length += 1;
            agent.state.env_steps += 1;
        }
        self.ret += t.reward as f64;
        env.observe(&mut self.obs);
        agent.state.env_s += self.t_env.elapsed().as_secs_f64();
        let end = match (t.episode_over, t.done) {
            (false, _) => EpisodeEnd::No,
            (true, true) => EpisodeEnd::Terminal,
            (true, false) => EpisodeEnd::TimeLimit,
        };
        self.adder.step(t.action, t.reward, self.version, self.obs.clone(), end);
        if !agent.send_ready(&mut self.adder, self.stop)? {
            return Ok(Flow::Stop);
        }
        Ok(Flow::Continue)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_and_apex_epsilons() {
        // Streams differ by actor and episode, and are stable.
        assert_ne!(actor_episode_seed(1, 0, 0), actor_episode_seed(1, 1, 0));
        assert_ne!(actor_episode_seed(1, 0, 0), actor_episode_seed(1, 0, 1));
        assert_eq!(actor_episode_seed(7, 3, 9), actor_episode_seed(7, 3, 9));
        assert!((apex_epsilon(0, 8) - 0.4).abs() < 1e-6);
        assert!((apex_epsilon(7, 8) - 0.4f32.powi(8)).abs() < 1e-6);
    }
}
