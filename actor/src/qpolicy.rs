//! The trained network's greedy policy ([`QPolicy`]) with the collision-free and revisit rules of
//! [`sim::policy`], and what its Q-values say ([`QDiagnostics`]).

use common::cloud::PaddedCloud;
use sim::env::{Action, Env, Step};
use sim::policy::{GreedyPolicy, Policy, Revisits, VisitCounts};

/// A trained network acting greedily (ε = 0) with collision-free action selection: the legal
/// action of largest Q (with [`Revisits::Avoid`], of those least tried from a repeated state). This is how `actor evaluate` runs a checkpoint; the rollout actor ranks
/// actions the same way when it exploits.
///
/// It records, per step, what the Q-values say ([`QDiagnostics`]); with `lookahead` on also how
/// often it agrees with the one-step oracle, which costs one scan per legal action.
pub struct QPolicy<'a> {
    net: &'a nets::Network,
    obs: PaddedCloud,
    gamma: f64,
    discount: f64,
    lookahead: bool,
    revisits: Revisits,
    /// Per state visited in this episode: how often each action was taken from it.
    visits: VisitCounts,
    /// What the Q-values said so far.
    pub diagnostics: QDiagnostics,
    /// Steps whose highest-Q action was illegal (the collision-free rule took the next legal one).
    pub blocked_choices: u32,
    /// Error of the last forward, if one failed (the step then takes the first legal action).
    pub error: Option<nets::NetError>,
}

/// Sums over the steps of Q-policy episodes, mergeable across trials and processes.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct QDiagnostics {
    /// Times each action (forward, backward, left, right, rotate-ccw, rotate-cw) was taken.
    pub action_counts: [u64; Action::COUNT],
    /// (sum, count) of Q over legal moves, blocked moves and rotations.
    pub q_sums: [(f64, u64); 3],
    /// (sum, count) of steps whose action earned the largest immediate reward among legal actions
    /// (empty without lookahead).
    pub oracle_agreement: (f64, u64),
    /// (sum, count) of steps where the oracle's best immediate reward was > 0 and the chosen action
    /// earned nothing.
    pub missed_reward: (f64, u64),
    /// (sum, count) of the first chosen action's Q per episode.
    pub first_q: (f64, u64),
    /// (sum, count) of the discounted return each episode earned from its first step.
    pub first_discounted_return: (f64, u64),
    /// (sum, count) of steps taken from a state already visited in the same episode.
    #[serde(default)]
    pub revisits: (f64, u64),
    /// (sum, count) of steps where the revisit rule chose another action than the plain greedy one.
    #[serde(default)]
    pub loop_breaks: (f64, u64),
    /// (sum, count) of steps whose highest-Q action was blocked, from a new state (`[0]`) and
    /// from a state already visited in the trial (`[1]`).
    #[serde(default)]
    pub blocked_top: [(f64, u64); 2],
    /// (sum, count) of `max_a Q − max_{legal a} Q`, the same split: how far a bootstrap's max
    /// over all actions lies above the value of the collision-free policy that is actually run.
    #[serde(default)]
    pub blocked_margin: [(f64, u64); 2],
}

impl QDiagnostics {
    /// Adds `other`'s sums to these.
    pub fn merge(&mut self, other: &QDiagnostics) {
        for i in 0..Action::COUNT {
            self.action_counts[i] += other.action_counts[i];
        }
        for i in 0..3 {
            self.q_sums[i].0 += other.q_sums[i].0;
            self.q_sums[i].1 += other.q_sums[i].1;
        }
        for (a, b) in [
            (&mut self.oracle_agreement, &other.oracle_agreement),
            (&mut self.missed_reward, &other.missed_reward),
            (&mut self.first_q, &other.first_q),
            (&mut self.first_discounted_return, &other.first_discounted_return),
            (&mut self.revisits, &other.revisits),
            (&mut self.loop_breaks, &other.loop_breaks),
        ]
        .into_iter()
        .chain(self.blocked_top.iter_mut().zip(&other.blocked_top))
        .chain(self.blocked_margin.iter_mut().zip(&other.blocked_margin))
        {
            a.0 += b.0;
            a.1 += b.1;
        }
    }

    /// Mean of a (sum, count) pair (NaN when empty).
    pub fn mean((sum, n): (f64, u64)) -> f64 {
        if n == 0 { f64::NAN } else { sum / n as f64 }
    }

    /// Fraction of steps each action was taken.
    pub fn action_fractions(&self) -> [f64; Action::COUNT] {
        let total = self.action_counts.iter().sum::<u64>().max(1) as f64;
        self.action_counts.map(|c| c as f64 / total)
    }
}

impl<'a> QPolicy<'a> {
    /// The greedy policy of `net` for observations of `max_points` points; `gamma` discounts the
    /// diagnostics' first return.
    pub fn new(net: &'a nets::Network, max_points: usize, gamma: f64, lookahead: bool, revisits: Revisits) -> Self {
        QPolicy {
            net,
            obs: PaddedCloud::new(max_points),
            gamma,
            discount: 1.0,
            lookahead,
            revisits,
            visits: VisitCounts::default(),
            diagnostics: QDiagnostics::default(),
            blocked_choices: 0,
            error: None,
        }
    }

    /// Ranks the actions by `q`, highest first.
    pub fn ranking(q: &[f32]) -> Vec<usize> {
        let mut ranking: Vec<usize> = (0..q.len()).collect();
        ranking.sort_by(|&a, &b| q[b].total_cmp(&q[a]));
        ranking
    }

    /// The action of `ranking` (highest Q first) that `revisits` picks given how often each action
    /// was taken from this state (`tried`) and which are legal: the first legal one, or with
    /// [`Revisits::Avoid`] the first legal one among the least tried.
    pub fn choose(
        ranking: &[usize],
        legal: &[bool; Action::COUNT],
        tried: &[u16; Action::COUNT],
        revisits: Revisits,
    ) -> usize {
        let legal_ranked = ranking.iter().copied().filter(|&i| legal[i]);
        match revisits {
            Revisits::Allow => legal_ranked.clone().next(),
            Revisits::Avoid => {
                let least = legal_ranked.clone().map(|i| tried[i]).min();
                legal_ranked.clone().find(|&i| Some(tried[i]) == least)
            }
        }
        .expect("rotations are always legal")
    }
}

impl Policy for QPolicy<'_> {
    fn step(&mut self, env: &mut Env) -> Step {
        env.observe(&mut self.obs);
        let q = match self.net.q_values(&self.obs.points, self.obs.num_points) {
            Ok(q) => q,
            Err(e) => {
                self.error = Some(e);
                vec![0.0; Action::COUNT]
            }
        };
        let ranking = Self::ranking(&q);
        if !env.is_legal(Action::from_index(ranking[0]).expect("< 6")) {
            self.blocked_choices += 1;
        }
        let legal = env.legal_mask();
        let tried = self.visits.at(env);
        let revisit = tried.iter().any(|&n| n > 0);
        let plain = Self::choose(&ranking, &legal, &tried, Revisits::Allow);
        let chosen = Self::choose(&ranking, &legal, &tried, self.revisits);
        self.visits.record(env, chosen, chosen != plain);
        let a = Action::from_index(chosen).expect("< 6");
        let d = &mut self.diagnostics;
        d.revisits.0 += if revisit { 1.0 } else { 0.0 };
        d.revisits.1 += 1;
        d.loop_breaks.0 += if chosen != plain { 1.0 } else { 0.0 };
        d.loop_breaks.1 += 1;
        let split = usize::from(revisit);
        d.blocked_top[split].0 += if legal[ranking[0]] { 0.0 } else { 1.0 };
        d.blocked_top[split].1 += 1;
        // `plain` is the legal action ranked first: the best legal Q.
        d.blocked_margin[split].0 += (q[ranking[0]] - q[plain]) as f64;
        d.blocked_margin[split].1 += 1;
        for (i, b) in Action::ALL.into_iter().enumerate() {
            let group = if matches!(b, Action::RotateCcw | Action::RotateCw) {
                2
            } else if legal[i] {
                0
            } else {
                1
            };
            d.q_sums[group].0 += q[i] as f64;
            d.q_sums[group].1 += 1;
        }
        if env.stats().steps == 0 {
            d.first_q.0 += q[a.index()] as f64;
            d.first_q.1 += 1;
            d.first_discounted_return.1 += 1;
            self.discount = 1.0;
        }
        d.action_counts[a.index()] += 1;
        let t = if self.lookahead {
            let mut look = GreedyPolicy::lookahead(env);
            let best = look.iter().flatten().map(|(t, _)| t.oracle_reward).fold(f32::NEG_INFINITY, f32::max);
            // Adopt the clone that already took the action (the simulator is deterministic).
            let (t, next) = look[a.index()].take().expect("a legal action");
            *env = next;
            d.oracle_agreement.0 += if t.oracle_reward >= best { 1.0 } else { 0.0 };
            d.oracle_agreement.1 += 1;
            d.missed_reward.0 += if best > 0.0 && t.oracle_reward <= 0.0 { 1.0 } else { 0.0 };
            d.missed_reward.1 += 1;
            t
        } else {
            env.step(a)
        };
        d.first_discounted_return.0 += self.discount * t.reward as f64;
        self.discount *= self.gamma;
        t
    }
    fn name(&self) -> &'static str {
        "rl"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choose_takes_the_best_legal_action_then_the_least_tried() {
        // Q ranks rotate-cw (5) first, then forward (0), rotate-ccw (4), ...; backward (1) is blocked.
        let ranking = [5, 0, 4, 2, 1, 3];
        let mut legal = [true; Action::COUNT];
        legal[1] = false;
        let fresh = [0u16; Action::COUNT];
        assert_eq!(QPolicy::choose(&ranking, &legal, &fresh, Revisits::Allow), 5);
        assert_eq!(QPolicy::choose(&ranking, &legal, &fresh, Revisits::Avoid), 5, "a first visit is plain greedy");
        // Back in a state where rotate-cw was taken once: plain greedy repeats it, the rule takes
        // the next by Q.
        let mut tried = fresh;
        tried[5] = 1;
        assert_eq!(QPolicy::choose(&ranking, &legal, &tried, Revisits::Allow), 5);
        assert_eq!(QPolicy::choose(&ranking, &legal, &tried, Revisits::Avoid), 0);
        // Every legal action but `left` (2) tried: `left`, though ranked below them.
        let tried = [1, 0, 0, 1, 1, 1];
        assert_eq!(QPolicy::choose(&ranking, &legal, &tried, Revisits::Avoid), 2);
        // A blocked move is never chosen, however untried; all legal tried equally: best by Q.
        let tried = [2, 0, 2, 2, 2, 2];
        assert_eq!(QPolicy::choose(&ranking, &legal, &tried, Revisits::Avoid), 5);
        // The best by Q blocked: the next legal one, as collision-free selection does.
        let mut legal = [true; Action::COUNT];
        legal[5] = false;
        assert_eq!(QPolicy::choose(&ranking, &legal, &fresh, Revisits::Allow), 0);
    }
}
