//! Summaries: per policy ([`summarise_policy`]), per pair ([`compare`]), the whole evaluation
//! ([`summarise`], [`Evaluation`]) and its human-readable [`table`].

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use common::config::Config;
use common::stats;

use actor::qpolicy::QDiagnostics;
use sim::env::Action;
use sim::policy::Revisits;

use super::{Plan, PolicyKind, Source, TrialResult};

/// One policy's summary (`policies.<name>` in the JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicySummary {
    /// Trials.
    pub trials: usize,
    /// Mean return.
    pub mean_return: f64,
    /// Sample standard deviation of the return.
    pub std_return: f64,
    /// Lower bound of the mean's 95 % confidence interval.
    pub ci95_low: f64,
    /// Upper bound of the mean's 95 % confidence interval.
    pub ci95_high: f64,
    /// Best trial's return.
    pub best_return: f64,
    /// Worst trial's return.
    pub worst_return: f64,
    /// Mean final coverage.
    pub mean_coverage: f64,
    /// Mean illegal choices per trial (see [`TrialResult::collisions`]).
    pub mean_collisions: f64,
    /// Mean final target points.
    pub mean_target_points: f64,
    /// Per step `1..=T`: mean cumulative reward.
    pub per_step_mean: Vec<f64>,
    /// Per step: lower bound of its 95 % CI.
    pub per_step_ci95_low: Vec<f64>,
    /// Per step: upper bound of its 95 % CI.
    pub per_step_ci95_high: Vec<f64>,
    /// Per step: the best trial's cumulative reward.
    pub per_step_best: Vec<f64>,
    /// Per step: the worst trial's cumulative reward.
    pub per_step_worst: Vec<f64>,
    /// Every trial's return, in trial order.
    pub returns: Vec<f64>,
    /// Mean return as the config's labeler counts it (equals `mean_return` with oracle labels).
    pub learned_mean_return: f64,
    /// Lower bound of its 95 % confidence interval.
    pub learned_ci95_low: f64,
    /// Upper bound of its 95 % confidence interval.
    pub learned_ci95_high: f64,
    /// `learned_mean_return − mean_return`: how much the labeler's mistakes pay (0 with oracle
    /// labels).
    pub label_gap: f64,
    /// The revisit rule this policy used (`allow`: plain greedy; `avoid`: revisit-free).
    pub revisits: String,
    /// Fraction of steps taken from a state (pose and cloud) already visited in the same trial.
    pub revisit_share: f64,
    /// Fraction of steps where the revisit rule changed the plain greedy choice.
    pub loop_break_share: f64,
    /// The oracle's tie rule (`random`, `first`, `authors`; absent for the other policies).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ties: Option<String>,
    /// Fraction of steps the evaluation ε took.
    #[serde(default)]
    pub epsilon_step_share: f64,
}

/// A paired comparison (`paired.<a>_vs_<b>` in the JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedSummary {
    /// Mean of `a − b` over trials.
    pub mean_difference: f64,
    /// Lower bound of its 95 % CI.
    pub ci95_low: f64,
    /// Upper bound of its 95 % CI.
    pub ci95_high: f64,
    /// Paired t statistic.
    pub t_statistic: f64,
    /// Two-sided p-value of the paired t-test.
    pub t_test_p: f64,
    /// Wilcoxon signed-rank statistic.
    pub wilcoxon_statistic: f64,
    /// Two-sided p-value of the Wilcoxon signed-rank test.
    pub wilcoxon_p: f64,
    /// Whether the Wilcoxon p-value is exact.
    pub wilcoxon_exact: bool,
    /// Both p-values below 0.05.
    pub significant: bool,
    /// `significant` or `not significant`.
    pub verdict: String,
    /// Variance of `a`'s returns over variance of `b`'s.
    pub variance_ratio: f64,
    /// Two-sided p-value of the Pitman–Morgan test of equal variances for paired samples.
    pub variance_p: f64,
}

/// The Q-value diagnostics of the `rl` policy, as means.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Diagnostics {
    /// Fraction of steps each action (forward, backward, left, right, rotate-ccw, rotate-cw) was taken.
    pub action_fractions: [f64; Action::COUNT],
    /// Mean Q over the legal moves of every step.
    pub mean_q_legal_moves: f64,
    /// Mean Q over the blocked moves of every step (NaN → null when none was blocked).
    pub mean_q_blocked_moves: f64,
    /// Mean Q over the rotations of every step.
    pub mean_q_rotations: f64,
    /// Fraction of steps whose action earned the largest immediate reward among the legal ones.
    pub oracle_agreement: f64,
    /// Fraction of steps where the oracle's best immediate reward was > 0 and the chosen action
    /// earned nothing.
    pub missed_reward: f64,
    /// Mean Q of the first chosen action of each trial.
    pub first_q: f64,
    /// Mean discounted return (`rainbow.gamma`) each trial earned from its first step.
    pub first_discounted_return: f64,
    /// Fraction of steps taken from a state (pose and cloud) already visited in the same trial:
    /// with plain greedy, a deterministic cycle that lasts until the episode ends.
    #[serde(default)]
    pub revisit_steps: f64,
    /// Fraction of steps where the revisit rule (`revisits = "avoid"`) chose another action than
    /// the plain greedy one.
    #[serde(default)]
    pub loop_breaks: f64,
    /// Fraction of steps from a new state whose highest-Q action was blocked (the collision-free
    /// rule took the next legal one).
    #[serde(default)]
    pub blocked_top_new: f64,
    /// The same fraction over the steps from an already visited state (the cycles).
    #[serde(default)]
    pub blocked_top_revisited: f64,
    /// Mean `max_a Q − max_{legal a} Q` over the steps from a new state: how far the max over
    /// all actions, which a bootstrap target takes, lies above the value of the legal action
    /// the collision-free policy takes.
    #[serde(default)]
    pub blocked_margin_new: f64,
    /// The same mean over the steps from an already visited state.
    #[serde(default)]
    pub blocked_margin_revisited: f64,
}

/// A whole evaluation (what `actor evaluate --json` prints).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// Trials per policy.
    pub trials: u64,
    /// The evaluation seed.
    pub seed: u64,
    /// The checkpoint directory evaluated (absent for baselines only).
    pub checkpoint: Option<String>,
    /// Its learner updates.
    pub updates: Option<u64>,
    /// The network's name.
    pub network: String,
    /// CRC-32 of the resolved config's TOML (`crc32:xxxxxxxx`): two evaluations of the same
    /// fingerprint ran the same problem and network.
    pub config_fingerprint: String,
    /// Steps per trial.
    pub episode_steps: u32,
    /// Who labelled the points of the reward the agent was paid (`oracle` or `discriminator`).
    /// Every return above is scored with ground-truth labels whatever this says; each policy's
    /// `learned_*` fields give the return under these labels.
    pub reward_labels: String,
    /// What the returns are scored by: always `ground-truth labels`.
    pub scored_by: String,
    /// Worker processes used.
    pub processes: usize,
    /// Wall time.
    pub seconds: f64,
    /// The revisit rule of the rl policy and the oracle (`allow`: plain greedy, the headline;
    /// `avoid`: revisit-free, an ablation, see [`Revisits`]); each policy's own is in its summary.
    pub revisits: String,
    /// The evaluation ε applied alike to every policy (0: none, the headline).
    #[serde(default)]
    pub epsilon: f64,
    /// Each oracle's tie rule, by policy name (`greedy`: `random`; `greedy_first`: `first`;
    /// `greedy_authors`: `authors`), for the oracles evaluated.
    #[serde(default)]
    pub oracle_ties: BTreeMap<String, String>,
    /// Per policy.
    pub policies: BTreeMap<String, PolicySummary>,
    /// Paired comparisons of `rl` against the others (and greedy against random).
    pub paired: BTreeMap<String, PairedSummary>,
    /// The `rl` policy's Q diagnostics.
    pub diagnostics: Option<Diagnostics>,
    /// The commit, tree state and machine load it was made with (absent in files written before).
    #[serde(default)]
    pub provenance: Option<common::provenance::Provenance>,
}

/// The fingerprint of a config as [`Evaluation::config_fingerprint`] writes it.
pub fn config_fingerprint(cfg: &Config) -> String {
    format!("crc32:{:08x}", crc32fast::hash(cfg.to_toml().as_bytes()))
}

/// Summarises one policy's trials (in trial order).
pub fn summarise_policy(trials: &[&TrialResult]) -> PolicySummary {
    let returns: Vec<f64> = trials.iter().map(|t| t.episode_return).collect();
    let ci = stats::mean_ci95(&returns);
    let steps = trials.first().map(|t| t.cumulative.len()).unwrap_or(0);
    let (mut m, mut lo, mut hi, mut best, mut worst) = (vec![], vec![], vec![], vec![], vec![]);
    for k in 0..steps {
        let col: Vec<f64> = trials.iter().map(|t| t.cumulative[k]).collect();
        let c = stats::mean_ci95(&col);
        m.push(c.mean);
        lo.push(c.low);
        hi.push(c.high);
        best.push(col.iter().copied().fold(f64::NEG_INFINITY, f64::max));
        worst.push(col.iter().copied().fold(f64::INFINITY, f64::min));
    }
    let mean = |f: &dyn Fn(&TrialResult) -> f64| stats::mean(&trials.iter().map(|t| f(t)).collect::<Vec<_>>());
    let learned = stats::mean_ci95(&trials.iter().map(|t| t.learned_return).collect::<Vec<_>>());
    let total_steps = trials.iter().map(|t| t.steps as f64).sum::<f64>().max(1.0);
    PolicySummary {
        trials: trials.len(),
        mean_return: ci.mean,
        std_return: ci.std,
        ci95_low: ci.low,
        ci95_high: ci.high,
        best_return: returns.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        worst_return: returns.iter().copied().fold(f64::INFINITY, f64::min),
        mean_coverage: mean(&|t| t.coverage),
        mean_collisions: mean(&|t| t.collisions as f64),
        mean_target_points: mean(&|t| t.target_points as f64),
        per_step_mean: m,
        per_step_ci95_low: lo,
        per_step_ci95_high: hi,
        per_step_best: best,
        per_step_worst: worst,
        learned_mean_return: learned.mean,
        learned_ci95_low: learned.low,
        learned_ci95_high: learned.high,
        label_gap: learned.mean - ci.mean,
        revisits: trials.first().map(|t| t.revisits).unwrap_or_default().name().to_string(),
        revisit_share: trials.iter().map(|t| t.revisit_steps as f64).sum::<f64>() / total_steps,
        loop_break_share: trials.iter().map(|t| t.loop_breaks as f64).sum::<f64>() / total_steps,
        ties: trials.first().and_then(|t| t.policy.ties()).map(|r| r.name().to_string()),
        epsilon_step_share: trials.iter().map(|t| t.epsilon_steps as f64).sum::<f64>() / total_steps,
        returns,
    }
}

/// Compares two policies' returns trial by trial.
pub fn compare(a: &PolicySummary, b: &PolicySummary) -> Option<PairedSummary> {
    let p = stats::paired(&a.returns, &b.returns).ok()?;
    let (ratio, vp) = stats::pitman_morgan(&a.returns, &b.returns);
    Some(PairedSummary {
        mean_difference: p.difference.mean,
        ci95_low: p.difference.low,
        ci95_high: p.difference.high,
        t_statistic: p.t,
        t_test_p: p.t_test_p,
        wilcoxon_statistic: p.wilcoxon_t,
        wilcoxon_p: p.wilcoxon_p,
        wilcoxon_exact: p.wilcoxon_exact,
        significant: p.significant,
        verdict: if p.significant { "significant" } else { "not significant" }.into(),
        variance_ratio: ratio,
        variance_p: vp,
    })
}

/// Builds the [`Evaluation`] of `results`.
pub fn summarise(
    source: Option<&Source>,
    cfg: &Config,
    plan: &Plan,
    results: &[TrialResult],
    processes: usize,
    seconds: f64,
) -> Evaluation {
    let mut policies = BTreeMap::new();
    for &p in &plan.policies {
        let mut mine: Vec<&TrialResult> = results.iter().filter(|r| r.policy == p).collect();
        mine.sort_by_key(|r| r.trial);
        policies.insert(p.name().to_string(), summarise_policy(&mine));
    }
    let mut paired = BTreeMap::new();
    let pairs = PolicyKind::ORACLES
        .iter()
        .map(|&o| (PolicyKind::Rl, o))
        .chain([(PolicyKind::Rl, PolicyKind::Random)])
        .chain(PolicyKind::ORACLES.iter().map(|&o| (o, PolicyKind::Random)))
        .chain([(PolicyKind::Greedy, PolicyKind::GreedyFirst), (PolicyKind::Greedy, PolicyKind::GreedyAuthors)]);
    for (a, b) in pairs {
        if let (Some(x), Some(y)) = (policies.get(a.name()), policies.get(b.name()))
            && let Some(c) = compare(x, y)
        {
            paired.insert(format!("{}_vs_{}", a.name(), b.name()), c);
        }
    }
    let diagnostics = plan.policies.contains(&PolicyKind::Rl).then(|| {
        let mut d = QDiagnostics::default();
        for r in results.iter().filter(|r| r.policy == PolicyKind::Rl) {
            if let Some(x) = &r.diagnostics {
                d.merge(x);
            }
        }
        Diagnostics {
            action_fractions: d.action_fractions(),
            mean_q_legal_moves: QDiagnostics::mean(d.q_sums[0]),
            mean_q_blocked_moves: QDiagnostics::mean(d.q_sums[1]),
            mean_q_rotations: QDiagnostics::mean(d.q_sums[2]),
            oracle_agreement: QDiagnostics::mean(d.oracle_agreement),
            missed_reward: QDiagnostics::mean(d.missed_reward),
            first_q: QDiagnostics::mean(d.first_q),
            first_discounted_return: QDiagnostics::mean(d.first_discounted_return),
            revisit_steps: QDiagnostics::mean(d.revisits),
            loop_breaks: QDiagnostics::mean(d.loop_breaks),
            blocked_top_new: QDiagnostics::mean(d.blocked_top[0]),
            blocked_top_revisited: QDiagnostics::mean(d.blocked_top[1]),
            blocked_margin_new: QDiagnostics::mean(d.blocked_margin[0]),
            blocked_margin_revisited: QDiagnostics::mean(d.blocked_margin[1]),
        }
    });
    Evaluation {
        trials: plan.trials,
        seed: plan.seed,
        checkpoint: source.map(|s| s.checkpoint.display().to_string()),
        updates: source.map(|s| s.updates),
        network: cfg.network.name.to_string(),
        config_fingerprint: config_fingerprint(cfg),
        episode_steps: cfg.env.episode_steps,
        reward_labels: match cfg.reward.labels {
            common::config::LabelSource::Oracle => "oracle".into(),
            common::config::LabelSource::Discriminator => "discriminator".into(),
        },
        scored_by: "ground-truth labels".into(),
        processes,
        seconds,
        revisits: plan.revisits.name().to_string(),
        epsilon: plan.epsilon,
        oracle_ties: plan
            .policies
            .iter()
            .filter_map(|p| p.ties().map(|t| (p.name().to_string(), t.name().to_string())))
            .collect(),
        policies,
        paired,
        diagnostics,
        provenance: None,
    }
}

/// The evaluation as a human-readable table.
pub fn table(eval: &Evaluation) -> String {
    let mut s = String::new();
    if let Some(c) = &eval.checkpoint {
        s.push_str(&format!(
            "checkpoint {c} ({} updates), network {}, config {}\n",
            eval.updates.unwrap_or(0),
            eval.network,
            eval.config_fingerprint
        ));
    }
    s.push_str(&format!(
        "{} paired trials, seed {}, {} steps each, {} processes, {:.1} s\n",
        eval.trials, eval.seed, eval.episode_steps, eval.processes, eval.seconds
    ));
    s.push_str(&format!(
        "{}, returns scored by {} (the agent was paid by {} labels)\n\n",
        match (eval.revisits == Revisits::Allow.name(), eval.epsilon > 0.0) {
            (true, false) => "plain greedy (ε = 0, collision-free)".to_string(),
            (true, true) => format!("ABLATION: evaluation ε = {} for every policy alike", eval.epsilon),
            (false, _) => format!(
                "ABLATION: revisit rule '{}' for rl and the oracle alike, evaluation ε = {}",
                eval.revisits, eval.epsilon
            ),
        },
        eval.scored_by,
        eval.reward_labels
    ));
    s.push_str(&format!(
        "{:<14} {:>9} {:>8} {:>21} {:>8} {:>8} {:>9} {:>10}\n",
        "policy", "mean", "std", "95% CI of the mean", "best", "worst", "coverage", "collisions"
    ));
    for p in PolicyKind::ALL {
        if let Some(x) = eval.policies.get(p.name()) {
            s.push_str(&format!(
                "{:<14} {:>9.2} {:>8.2} {:>21} {:>8.2} {:>8.2} {:>9.3} {:>10.2}\n",
                p.name(),
                x.mean_return,
                x.std_return,
                format!("[{:.2}, {:.2}]", x.ci95_low, x.ci95_high),
                x.best_return,
                x.worst_return,
                x.mean_coverage,
                x.mean_collisions
            ));
        }
    }
    if eval.reward_labels == "discriminator" {
        s.push_str("\nreturns under the discriminator's labels (what the agent was paid; gap = learned − true):\n");
        for p in PolicyKind::ALL {
            if let Some(x) = eval.policies.get(p.name()) {
                s.push_str(&format!(
                    "{:<14} {:>9.2} {:>21}  gap {:+.2}\n",
                    p.name(),
                    x.learned_mean_return,
                    format!("[{:.2}, {:.2}]", x.learned_ci95_low, x.learned_ci95_high),
                    x.label_gap
                ));
            }
        }
    }
    s.push_str("\nrevisited states (share of steps from a state already visited in the trial):");
    for p in PolicyKind::ALL {
        if let Some(x) = eval.policies.get(p.name()) {
            s.push_str(&format!(" {} {:.3}", p.name(), x.revisit_share));
        }
    }
    s.push('\n');
    if !eval.paired.is_empty() {
        s.push('\n');
        for (k, c) in &eval.paired {
            s.push_str(&format!(
                "{k}: difference {:+.2} [{:.2}, {:.2}], t-test p = {:.3e}, Wilcoxon p = {:.3e}: {}; variance ratio {:.2} (p = {:.3e})\n",
                c.mean_difference, c.ci95_low, c.ci95_high, c.t_test_p, c.wilcoxon_p, c.verdict, c.variance_ratio, c.variance_p
            ));
        }
    }
    if let Some(d) = &eval.diagnostics {
        let a = d.action_fractions;
        s.push_str(&format!(
            "\nrl actions: forward {:.3} backward {:.3} left {:.3} right {:.3} rotate-ccw {:.3} rotate-cw {:.3}\n",
            a[0], a[1], a[2], a[3], a[4], a[5]
        ));
        s.push_str(&format!(
            "rl Q: legal moves {:.2}, blocked moves {:.2}, rotations {:.2}; oracle agreement {:.3}, missed reward {:.3}; first Q {:.2} vs discounted return {:.2}\n",
            d.mean_q_legal_moves, d.mean_q_blocked_moves, d.mean_q_rotations, d.oracle_agreement, d.missed_reward, d.first_q, d.first_discounted_return
        ));
        s.push_str(&format!(
            "rl revisits ({}): {:.3} of steps from a state already visited, {:.3} changed by the rule\n",
            eval.revisits, d.revisit_steps, d.loop_breaks
        ));
        s.push_str(&format!(
            "rl blocked best action: {:.3} of steps from new states (max Q above the best legal by {:.2}), {:.3} from visited ones (by {:.2})\n",
            d.blocked_top_new, d.blocked_margin_new, d.blocked_top_revisited, d.blocked_margin_revisited
        ));
    }
    s
}
