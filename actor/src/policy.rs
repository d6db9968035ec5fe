//! Baseline policies: uniformly random over legal actions, and the greedy one-step oracle lookahead.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::{Action, Env, Transition};

/// Something that drives an [`Env`] one step at a time.
pub trait Policy {
    /// Takes one (legal) step in `env`, which must not be over, and returns its transition.
    fn step(&mut self, env: &mut Env) -> Transition;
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

impl Policy for RandomPolicy {
    fn step(&mut self, env: &mut Env) -> Transition {
        let legal = env.legal_actions();
        let a = legal[self.rng.random_range(0..legal.len())];
        env.step(a)
    }
    fn name(&self) -> &'static str {
        "random"
    }
}

/// The greedy baseline (paper §5): at each step, try every legal action on a clone of the
/// simulator and keep the one with the largest immediate reward. It knows the next observation,
/// so it is stronger than any real one-step policy. Exact ties (common: e.g. several actions that
/// reveal nothing new) are broken uniformly at random from a seeded stream; breaking them by
/// index would make it oscillate forward/backward in empty regions.
#[derive(Debug, Clone)]
pub struct GreedyPolicy {
    rng: ChaCha8Rng,
}

impl GreedyPolicy {
    /// A greedy policy whose tie-breaking stream is seeded by `seed`.
    pub fn new(seed: u64) -> Self {
        GreedyPolicy { rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    /// The transition of every legal action (None for illegal ones), each taken on a clone, with
    /// the clone after it.
    pub fn lookahead(env: &Env) -> [Option<(Transition, Env)>; Action::COUNT] {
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

impl Policy for GreedyPolicy {
    fn step(&mut self, env: &mut Env) -> Transition {
        let mut look = Self::lookahead(env);
        let best = look.iter().flatten().map(|(t, _)| t.reward).fold(f32::NEG_INFINITY, f32::max);
        let ties: Vec<usize> = (0..Action::COUNT).filter(|&i| matches!(&look[i], Some((t, _)) if t.reward == best)).collect();
        let i = ties[self.rng.random_range(0..ties.len())];
        // Adopt the clone that already took the action rather than redoing its scan.
        let (t, next) = look[i].take().expect("a legal action");
        *env = next;
        t
    }
    fn name(&self) -> &'static str {
        "greedy"
    }
}
