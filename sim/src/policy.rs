//! Baseline policies: uniformly random over legal actions, and the greedy one-step oracle lookahead;
//! the [`Policy`] interface every driver of an [`Env`] implements, and the revisit rule.
//!
//! The headline policy of every evaluation is **plain greedy** ([`Revisits::Allow`]): the legal
//! action the policy ranks first. The revisit rule ([`Revisits::Avoid`]) is an ablation, and when
//! it is on, the rl policy and the oracle get exactly the same rule ([`VisitCounts`]), each applied
//! to its own ranking, so the comparison stays fair.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::{Action, Env, StateKey, Step};

/// Something that drives an [`Env`] one step at a time.
pub trait Policy {
    /// Takes one (legal) step in `env`, which must not be over, and returns its transition.
    fn step(&mut self, env: &mut Env) -> Step;
    /// Short name.
    fn name(&self) -> &'static str;
}

/// Uniformly random over the legal actions (equivalent, for the trajectory, to drawing from all
/// six and continuing with a random legal one after each collision, as collision-free exploration
/// does). Rotations are always legal, so there is always a legal action.
#[derive(Debug, Clone)]
pub struct RandomPolicy {
    rng: ChaCha8Rng,
}

impl RandomPolicy {
    /// A random policy with its own seeded stream.
    pub fn new(seed: u64) -> Self {
        RandomPolicy { rng: ChaCha8Rng::seed_from_u64(seed) }
    }
}

impl RandomPolicy {
    /// The legal action this policy takes from `env`'s state (its stream advances as a step's
    /// would): what [`Policy::step`] takes, for a caller that steps the environment itself.
    pub fn choose(&mut self, env: &Env) -> Action {
        let legal = env.legal_actions();
        legal[self.rng.random_range(0..legal.len())]
    }
}

impl Policy for RandomPolicy {
    fn step(&mut self, env: &mut Env) -> Step {
        let a = self.choose(env);
        env.step(a)
    }
    fn name(&self) -> &'static str {
        "random"
    }
}

/// How the greedy oracle breaks exact ties between its best actions (common: e.g. several
/// actions that reveal nothing new). The paper does not say; `docs/fidelity.md` gives the
/// evidence for each rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum TieRule {
    /// Uniformly at random from the oracle's seeded stream: where nothing new is visible it
    /// random-walks and escapes (the stronger baseline).
    #[default]
    Random,
    /// The first in this project's action order ([`Action::ALL`]: forward, backward, left, right,
    /// rotate ccw, rotate cw): deterministic, so it can cycle like the agent.
    First,
    /// The first in the order of the authors' ICSTCC-era code (`legal_transition` takes the first
    /// legal action of a stable `argsort` of the simulated scores, whose action table is world
    /// +x, world −x, world −y, world +y, rotate right, rotate left). This project's moves are in
    /// the agent's frame, so at each step the order is mapped through the current yaw: the move
    /// whose world direction is +x first, then −x, −y, +y, then rotate cw, rotate ccw.
    Authors,
}

impl TieRule {
    /// The lowercase name used in JSON and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            TieRule::Random => "random",
            TieRule::First => "first",
            TieRule::Authors => "authors",
        }
    }

    /// Action indices in the order this rule prefers them at yaw `yaw` (quarter turns
    /// counter-clockwise from world +x); for [`TieRule::Random`] the index order (unused).
    pub fn order(self, yaw: u8) -> [usize; Action::COUNT] {
        match self {
            TieRule::Random | TieRule::First => [0, 1, 2, 3, 4, 5],
            TieRule::Authors => {
                // World directions in quarter turns from +x: +x 0, −x 2, −y 3, +y 1. The agent-frame
                // move of offset o goes in world direction yaw + o.
                let mv = |world: u8| {
                    let offset = (world + 4 - yaw % 4) % 4;
                    Action::ALL.iter().position(|a| a.move_offset() == Some(offset)).expect("four moves")
                };
                [mv(0), mv(2), mv(3), mv(1), Action::RotateCw.index(), Action::RotateCcw.index()]
            }
        }
    }
}

/// The greedy baseline (paper §5): at each step, try every legal action on a clone of the
/// simulator and keep the one with the largest immediate **ground-truth** reward
/// ([`Step::oracle_reward`]; with a learned reward the oracle still maximises the true one, the
/// strongest one-step baseline). It knows the next observation, so it is stronger than any real
/// one-step policy. Exact ties are broken by its [`TieRule`]: by default uniformly at random from
/// a seeded stream (breaking them by index can make it oscillate forward/backward in empty
/// regions, as the authors' own baseline does). With [`Revisits::Avoid`] it takes, on a return
/// to a state, the best by reward among the legal actions least tried from there, as the rl
/// policy does.
#[derive(Debug, Clone)]
pub struct GreedyPolicy {
    rng: ChaCha8Rng,
    revisits: Revisits,
    ties: TieRule,
    visits: VisitCounts,
}

impl GreedyPolicy {
    /// A plain greedy oracle whose tie-breaking stream is seeded by `seed`.
    pub fn new(seed: u64) -> Self {
        Self::with_revisits(seed, Revisits::Allow)
    }

    /// A greedy oracle with the given revisit rule (random ties).
    pub fn with_revisits(seed: u64, revisits: Revisits) -> Self {
        Self::with_rules(seed, revisits, TieRule::Random)
    }

    /// A greedy oracle with the given revisit and tie rules.
    pub fn with_rules(seed: u64, revisits: Revisits, ties: TieRule) -> Self {
        GreedyPolicy { rng: ChaCha8Rng::seed_from_u64(seed), revisits, ties, visits: VisitCounts::default() }
    }

    /// Its tie rule.
    pub fn ties(&self) -> TieRule {
        self.ties
    }

    /// Steps where the revisit rule chose another action than plain greedy would have (its
    /// choice being among the best-reward ties otherwise).
    pub fn loop_breaks(&self) -> u32 {
        self.visits.loop_breaks
    }

    /// The transition of every legal action (None for illegal ones), each taken on a clone, with
    /// the clone after it.
    pub fn lookahead(env: &Env) -> [Option<(Step, Env)>; Action::COUNT] {
        Action::ALL.map(|a| {
            if !env.is_legal(a) {
                return None;
            }
            let mut c = env.clone();
            let t = c.step(a);
            Some((t, c))
        })
    }
}

impl GreedyPolicy {
    /// The action the oracle takes from `env`'s state (its tie-break stream and visit counts
    /// advance as a step's would): what [`Policy::step`] takes, for a caller that steps the
    /// environment itself.
    pub fn choose(&mut self, env: &Env) -> Action {
        let look = Self::lookahead(env);
        Action::ALL[self.choose_index(env, &look)]
    }

    /// The index of the action chosen from `look` (the lookahead of `env`).
    fn choose_index(&mut self, env: &Env, look: &[Option<(Step, Env)>; Action::COUNT]) -> usize {
        let tried = self.visits.at(env);
        // Plain greedy: every legal action is a candidate. Revisit-free: those least tried here.
        let least = look.iter().enumerate().filter(|(_, l)| l.is_some()).map(|(i, _)| tried[i]).min();
        let candidate = |i: usize| look[i].is_some() && (self.revisits == Revisits::Allow || Some(tried[i]) == least);
        let reward = |i: usize| look[i].as_ref().map(|(t, _)| t.oracle_reward).unwrap_or(f32::NEG_INFINITY);
        let best = (0..Action::COUNT).filter(|&i| candidate(i)).map(reward).fold(f32::NEG_INFINITY, f32::max);
        let ties: Vec<usize> = (0..Action::COUNT).filter(|&i| candidate(i) && reward(i) == best).collect();
        let i = match self.ties {
            TieRule::Random => ties[self.rng.random_range(0..ties.len())],
            rule => *rule.order(env.pose().yaw).iter().find(|i| ties.contains(i)).expect("a tie"),
        };
        let plain_best = (0..Action::COUNT).map(reward).fold(f32::NEG_INFINITY, f32::max);
        self.visits.record(env, i, reward(i) != plain_best);
        i
    }
}

impl Policy for GreedyPolicy {
    fn step(&mut self, env: &mut Env) -> Step {
        let mut look = Self::lookahead(env);
        let i = self.choose_index(env, &look);
        // Adopt the clone that already took the action rather than redoing its scan.
        let (t, next) = look[i].take().expect("a legal action");
        *env = next;
        t
    }
    fn name(&self) -> &'static str {
        "greedy"
    }
}

/// An evaluation ε applied alike to every policy it wraps: before each step a coin from its own
/// seeded stream comes up with probability `epsilon`, and then a uniformly random legal action is
/// taken instead of the wrapped policy's (whose state, e.g. its tie stream, does not advance).
/// Seeded alike for every policy of a trial, the coins fall on the same steps for each, as far as
/// their episodes run alike. With `epsilon = 0` it draws nothing and is the wrapped policy.
pub struct EpsilonPolicy<'a> {
    inner: &'a mut dyn Policy,
    epsilon: f64,
    rng: ChaCha8Rng,
    /// Steps the coin took (a random legal action).
    pub random_steps: u32,
}

impl<'a> EpsilonPolicy<'a> {
    /// `inner` under evaluation ε `epsilon` (in `[0, 1]`), coins from a stream seeded by `seed`.
    pub fn new(inner: &'a mut dyn Policy, epsilon: f64, seed: u64) -> Self {
        EpsilonPolicy { inner, epsilon, rng: ChaCha8Rng::seed_from_u64(seed), random_steps: 0 }
    }
}

impl Policy for EpsilonPolicy<'_> {
    fn step(&mut self, env: &mut Env) -> Step {
        if self.epsilon > 0.0 && self.rng.random::<f64>() < self.epsilon {
            let legal = env.legal_actions();
            let a = legal[self.rng.random_range(0..legal.len())];
            self.random_steps += 1;
            return env.step(a);
        }
        self.inner.step(env)
    }
    fn name(&self) -> &'static str {
        self.inner.name()
    }
}

/// How often each action was taken from each state of the current episode: the memory of the
/// revisit rule ([`Revisits::Avoid`]), shared by the rl policy and the oracle. It holds only the
/// agent's own history (its poses and cloud sizes), never the simulator's state.
#[derive(Debug, Clone, Default)]
pub struct VisitCounts {
    visits: std::collections::HashMap<StateKey, [u16; Action::COUNT]>,
    /// Steps where the rule chose another action than plain greedy.
    pub loop_breaks: u32,
}

impl VisitCounts {
    /// How often each action was taken from `env`'s current state this episode (forgetting
    /// earlier episodes when `env` is at its first step).
    pub fn at(&mut self, env: &Env) -> [u16; Action::COUNT] {
        if env.stats().steps == 0 {
            self.visits.clear();
        }
        self.visits.get(&env.state()).copied().unwrap_or_default()
    }

    /// Records that action `i` was taken from `env`'s current state; `broke_loop` when the rule
    /// changed the choice.
    pub fn record(&mut self, env: &Env, i: usize, broke_loop: bool) {
        let t = self.visits.entry(env.state()).or_default();
        t[i] = t[i].saturating_add(1);
        self.loop_breaks += broke_loop as u32;
    }
}

/// What the greedy Q policy does when it is back in a state it was in before in the same episode.
///
/// The state here is the agent's pose and its whole point cloud (the paper's observation q_t, P_t;
/// the cloud only grows, so the same pose with the same number of points is the same
/// observation). The simulator is deterministic, so a deterministic policy that returns to a state
/// repeats the cycle that led it there until the episode ends — e.g. four clockwise turns that
/// reveal nothing new. ε-greedy training breaks such cycles by chance; at ε = 0 nothing does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Revisits {
    /// Plain greedy (the headline of every evaluation): the legal action ranked first (largest Q;
    /// for the oracle, largest immediate reward), whatever was done here before.
    #[default]
    Allow,
    /// Revisit-free (an ablation): among the legal actions, those taken least often from this
    /// exact state so far in the episode, and of them the one ranked first. On a first visit this
    /// is the plain greedy choice; it only acts on a return to a state, where repeating the
    /// earlier choice would repeat the cycle. It uses only the agent's own history (its poses and
    /// clouds), not the simulator; the oracle gets the same rule whenever the rl policy does.
    Avoid,
}

impl Revisits {
    /// The lowercase name used in JSON and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Revisits::Allow => "allow",
            Revisits::Avoid => "avoid",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use common::config::{Config, Preset};

    fn env() -> Env {
        let mut cfg = Config::resolve(Preset::Cpu, None, &["reward.labels=oracle".to_string()]).expect("config");
        cfg.env.episode_steps = 40;
        Env::new(crate::scenario::Scenario::load("three-rooms").expect("scenario"), &cfg).expect("env")
    }

    #[test]
    fn the_authors_order_maps_world_directions_through_the_yaw() {
        for yaw in 0..4u8 {
            let order = TieRule::Authors.order(yaw);
            let world: Vec<u8> =
                order[..4].iter().map(|&i| (yaw + Action::ALL[i].move_offset().expect("a move")) & 3).collect();
            // +x, −x, −y, +y in this crate's quarter-turn directions (DIRS: +x, +y, −x, −y).
            assert_eq!(world, [0, 2, 3, 1], "yaw {yaw}");
            assert_eq!(order[4..], [Action::RotateCw.index(), Action::RotateCcw.index()]);
        }
        assert_eq!(TieRule::First.order(3), [0, 1, 2, 3, 4, 5]);
    }

    /// Every step of an episode: the action taken is a best-reward legal one and, under the two
    /// deterministic rules, the first such in the rule's order; the same seed or none gives the
    /// same episode, whatever the stream.
    #[test]
    fn deterministic_tie_rules_take_the_first_best_action_in_their_order() {
        for rule in [TieRule::First, TieRule::Authors] {
            let mut runs = Vec::new();
            for seed in [1u64, 2] {
                let mut e = env();
                e.reset(7);
                let mut p = GreedyPolicy::with_rules(seed, Revisits::Allow, rule);
                let mut ties_seen = 0;
                let mut actions = Vec::new();
                while !e.is_over() {
                    let look = GreedyPolicy::lookahead(&e);
                    let reward = |i: usize| look[i].as_ref().map(|(t, _)| t.oracle_reward);
                    let best = (0..Action::COUNT).filter_map(reward).fold(f32::NEG_INFINITY, f32::max);
                    let ties: Vec<usize> = (0..Action::COUNT).filter(|&i| reward(i) == Some(best)).collect();
                    ties_seen += (ties.len() > 1) as u32;
                    let expected = *rule.order(e.pose().yaw).iter().find(|i| ties.contains(i)).expect("a tie");
                    let t = p.step(&mut e);
                    assert_eq!(t.action.index(), expected, "{rule:?}, ties {ties:?}");
                    actions.push(expected);
                }
                assert!(ties_seen > 0, "no tie in the episode: the test shows nothing");
                runs.push(actions);
            }
            assert_eq!(runs[0], runs[1], "{rule:?} depends on the stream's seed");
        }
    }

    #[test]
    fn an_evaluation_epsilon_of_zero_is_the_policy_and_one_is_random() {
        let play = |epsilon: f64| {
            let mut e = env();
            e.reset(7);
            let mut g = GreedyPolicy::with_rules(1, Revisits::Allow, TieRule::First);
            let mut p = EpsilonPolicy::new(&mut g, epsilon, 9);
            let mut v = Vec::new();
            while !e.is_over() {
                v.push(p.step(&mut e).action);
            }
            (v, p.random_steps)
        };
        let mut e = env();
        e.reset(7);
        let mut g = GreedyPolicy::with_rules(1, Revisits::Allow, TieRule::First);
        let mut plain = Vec::new();
        while !e.is_over() {
            plain.push(g.step(&mut e).action);
        }
        assert_eq!(play(0.0), (plain.clone(), 0));
        let (v, random) = play(1.0);
        assert_eq!(random as usize, v.len());
        assert_ne!(v, plain);
        let (_, some) = play(0.25);
        assert!(some > 0 && (some as usize) < v.len(), "{some} random steps of {} at ε 0.25", v.len());
    }

    #[test]
    fn random_ties_depend_on_the_stream() {
        let actions = |seed: u64| {
            let mut e = env();
            e.reset(7);
            let mut p = GreedyPolicy::new(seed);
            let mut v = Vec::new();
            while !e.is_over() {
                v.push(p.step(&mut e).action);
            }
            v
        };
        assert_eq!(actions(1), actions(1));
        assert!((2..6).any(|s| actions(s) != actions(1)), "random ties never differed");
    }
}
