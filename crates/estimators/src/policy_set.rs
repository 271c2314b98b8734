//! Several target policies evaluated in one model with common random numbers (CRN), ranked with
//! paired intervals on their differences, probabilities of being best and regret summaries.
//!
//! Rollout `i` of every policy starts from the same start state and draws its policy noise, model
//! noise and termination draws from its own streams, `(seed, rollout i, purpose)`, which do not
//! depend on the policy. Two policies that act alike then see the same noise, their returns are
//! strongly correlated, and the paired difference `G_j,i − G_k,i` varies far less than either
//! return: differences are estimated much more precisely than values.

use std::time::Instant;

use ope_core::seeding::{stream_rng, stream_seed, Stream};
use ope_core::{
    student_t_quantile, ControlFlow, Interval, IntervalMethod, IntervalSource, Policy, RunningMoments, TransitionModel,
    ValueEstimate,
};
use rand::rngs::StdRng;
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::rollout::{
    check_policy_and_starts, check_step_output, value_estimate_from_returns, EstimateInfo, EvaluationError,
    RolloutConfig,
};

/// Fewest policies in a set: a ranking needs two.
pub const MIN_POLICIES: usize = 2;
/// Most policies in a set: the differences grow as `K²`.
pub const MAX_POLICIES: usize = 16;
/// Draws of the mean-return vector behind the probabilities of being best, when none is given.
pub const DEFAULT_PROBABILITY_DRAWS: usize = 10_000;
/// Most draws of the mean-return vector.
pub const MAX_PROBABILITY_DRAWS: usize = 1_000_000;

/// Whose random numbers the policies' rollouts use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RandomNumbers {
    /// Rollout `i` of every policy uses the same start state and noise streams (the default).
    #[default]
    Common,
    /// Every policy has streams of its own: independent rollouts, to measure what CRN gains.
    Independent,
}

/// Settings of a policy-set evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySetConfig {
    /// Horizon, discount, rollouts per policy, seed, level and batch size; no return levels.
    pub rollout: RolloutConfig,
    /// Common (the default) or independent random numbers.
    pub random_numbers: RandomNumbers,
    /// Draws of the mean-return vector from its normal approximation behind
    /// [`RankedPolicy::probability_best`] and [`RankedPolicy::expected_regret`].
    pub probability_draws: usize,
}

impl Default for PolicySetConfig {
    fn default() -> Self {
        PolicySetConfig {
            rollout: RolloutConfig::default(),
            random_numbers: RandomNumbers::Common,
            probability_draws: DEFAULT_PROBABILITY_DRAWS,
        }
    }
}

impl PolicySetConfig {
    /// Checks every field; the error names the first offending one.
    pub fn validate(&self) -> Result<(), EvaluationError> {
        self.rollout.validate()?;
        for (field, levels) in [
            ("return_quantile_levels", &self.rollout.return_quantile_levels),
            ("cvar_levels", &self.rollout.cvar_levels),
        ] {
            if !levels.is_empty() {
                return Err(EvaluationError::InvalidConfig {
                    field,
                    reason: "a policy set reports values and their differences, not return distributions".into(),
                });
            }
        }
        if !(1..=MAX_PROBABILITY_DRAWS).contains(&self.probability_draws) {
            return Err(EvaluationError::InvalidConfig {
                field: "probability_draws",
                reason: format!("must be in [1, {MAX_PROBABILITY_DRAWS}] (got {})", self.probability_draws),
            });
        }
        Ok(())
    }
}

/// The difference `V_first − V_second` of two policies of a set.
#[derive(Debug, Clone, PartialEq)]
pub struct PairwiseDifference {
    /// Index of the first policy in the request.
    pub first: usize,
    /// Index of the second policy.
    pub second: usize,
    /// Mean of the paired per-rollout differences `G_first,i − G_second,i`.
    pub difference: f64,
    /// Their standard deviation over `√n`.
    pub standard_error: f64,
    /// `difference ± t_{n−1} · standard_error`, Monte Carlo noise only.
    pub interval: Interval,
    /// Correlation of the two policies' per-rollout returns (0 when either does not vary): what
    /// the common random numbers bought, since `se² = (s₁² + s₂² − 2ρ s₁ s₂)/n`.
    pub correlation: f64,
}

/// One policy of a set, with where it ranks.
#[derive(Debug, Clone, PartialEq)]
pub struct RankedPolicy {
    /// Its value estimate with the Monte Carlo t-interval.
    pub estimate: ValueEstimate,
    /// 1 for the highest estimated value.
    pub rank: usize,
    /// Probability that it has the highest value of the set, under the normal approximation of
    /// the mean returns (Monte Carlo noise only).
    pub probability_best: f64,
    /// `E[max_k V_k − V_j]` under the same approximation: the value lost, on average, by choosing
    /// this policy.
    pub expected_regret: f64,
    /// The estimated value of the top-ranked policy minus its own (0 for the top one).
    pub gap_to_top: f64,
}

/// What a policy-set evaluation answers.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySetEstimate {
    /// One per policy, in the request's order.
    pub policies: Vec<RankedPolicy>,
    /// Every pair `first < second`, in lexicographic order.
    pub differences: Vec<PairwiseDifference>,
    /// Policy indices from the highest estimated value to the lowest.
    pub ranking: Vec<usize>,
    /// The random numbers the rollouts used.
    pub random_numbers: RandomNumbers,
    /// Wall time in seconds.
    pub wall_time_s: f64,
}

impl PolicySetEstimate {
    /// The difference `V_first − V_second`, whichever order the pair is stored in.
    pub fn difference(&self, first: usize, second: usize) -> Option<PairwiseDifference> {
        self.differences.iter().find_map(|d| {
            if (d.first, d.second) == (first, second) {
                Some(d.clone())
            } else if (d.second, d.first) == (first, second) {
                let flipped = Interval { low: -d.interval.high, high: -d.interval.low, ..d.interval };
                Some(PairwiseDifference { first, second, difference: -d.difference, interval: flipped, ..d.clone() })
            } else {
                None
            }
        })
    }
}

/// Progress of a policy-set evaluation, reported after each batch of one policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PolicySetProgress {
    /// Rollouts finished so far, over all policies.
    pub rollouts_done: u64,
    /// Rollouts planned: rollouts per policy times policies.
    pub rollouts_total: u64,
}

/// The streams of one rollout.
struct RowStreams {
    policy: Vec<StdRng>,
    model: Vec<StdRng>,
    termination: Vec<StdRng>,
}

/// The parent seed of rollout `rollout` of policy `policy`: the policy does not enter it under
/// common random numbers.
fn rollout_seed(seed: u64, random_numbers: RandomNumbers, policy: usize, rollout: u64) -> u64 {
    let root = match random_numbers {
        RandomNumbers::Common => seed,
        RandomNumbers::Independent => stream_seed(seed, Stream::IndependentPolicy, policy as u64),
    };
    stream_seed(root, Stream::CommonRollout, rollout)
}

/// Returns, steps and terminations of the rollouts `indices` of one policy.
struct RowsResult {
    returns: Vec<f64>,
    steps: u64,
    terminated: u64,
}

/// Simulates the rollouts `indices` of policy `policy_index` together, each row drawing from its
/// own purpose streams; terminated rows leave the batch with their streams.
fn run_rows(
    model: &dyn TransitionModel,
    policy: &mut dyn Policy,
    policy_index: usize,
    start_states: &[f32],
    indices: &[u64],
    config: &PolicySetConfig,
) -> Result<RowsResult, EvaluationError> {
    let (od, ad) = (model.observation_dim(), model.action_dim());
    let n_starts = start_states.len() / od;
    let count = indices.len();
    let mut obs = Vec::with_capacity(count * od);
    let mut streams = RowStreams {
        policy: Vec::with_capacity(count),
        model: Vec::with_capacity(count),
        termination: Vec::with_capacity(count),
    };
    for &i in indices {
        let seed = rollout_seed(config.rollout.seed, config.random_numbers, policy_index, i);
        let start = stream_rng(seed, Stream::RolloutStart, 0).random_range(0..n_starts);
        obs.extend_from_slice(&start_states[start * od..(start + 1) * od]);
        streams.policy.push(stream_rng(seed, Stream::PolicyNoise, 0));
        streams.model.push(stream_rng(seed, Stream::ModelNoise, 0));
        streams.termination.push(stream_rng(seed, Stream::Termination, 0));
    }
    let mut alive: Vec<usize> = (0..count).collect();
    let mut returns = vec![0.0f64; count];
    let (mut steps, mut terminated, mut discount) = (0u64, 0u64, 1.0f64);
    for step in 0..config.rollout.horizon {
        let rows = alive.len();
        if rows == 0 {
            break;
        }
        let actions = policy.act_per_row(&obs, &mut streams.policy)?;
        if actions.len() != rows * ad {
            return Err(EvaluationError::PolicyOutput { rows, got: actions.len(), expected: rows * ad });
        }
        let out = model.step_per_row(&obs, &actions, &mut streams.model)?;
        check_step_output(&out, rows, od, step)?;
        steps += rows as u64;
        let mut next = out.next_observations;
        let mut kept = 0;
        for k in 0..rows {
            returns[alive[k]] += discount * out.rewards[k] as f64;
            if streams.termination[k].random::<f32>() < out.terminal_probs[k] {
                terminated += 1;
                continue;
            }
            if kept != k {
                next.copy_within(k * od..(k + 1) * od, kept * od);
                alive[kept] = alive[k];
                // Rows before `k` are settled, so swapping moves row k's streams down intact.
                streams.policy.swap(kept, k);
                streams.model.swap(kept, k);
                streams.termination.swap(kept, k);
            }
            kept += 1;
        }
        next.truncate(kept * od);
        alive.truncate(kept);
        streams.policy.truncate(kept);
        streams.model.truncate(kept);
        streams.termination.truncate(kept);
        obs = next;
        discount *= config.rollout.gamma;
    }
    Ok(RowsResult { returns, steps, terminated })
}

/// Evaluates every policy of `policies` in the same model and ranks them.
///
/// With several `members` (a bootstrap ensemble), rollout `i` of every policy runs in member
/// `i mod K`: the set is evaluated under the ensemble's predictive distribution, and the intervals
/// and probabilities count the Monte Carlo noise of the rollouts only, not the spread between
/// members. Each policy gets `config.rollout.rollouts` rollouts; `on_progress` runs after every
/// batch of every policy, and [`ControlFlow::Stop`] cancels.
///
/// - values: the Monte Carlo t-interval of each policy's returns ([`value_estimate_from_returns`]);
/// - differences: the t-interval (`n − 1` degrees of freedom) of the paired per-rollout
///   differences, which is valid for independent rollouts too (their pairing is arbitrary);
/// - `probability_best` and `expected_regret`: `probability_draws` draws of the mean-return vector
///   from `N(V̂, Ĉ/n)`, `Ĉ` the sample covariance of the per-rollout returns (so the CRN
///   correlation counts), seeded by the request's seed.
pub fn evaluate_policy_set(
    members: &[&dyn TransitionModel],
    policies: &mut [&mut dyn Policy],
    start_states: &[f32],
    config: &PolicySetConfig,
    on_progress: &mut dyn FnMut(&PolicySetProgress) -> ControlFlow,
) -> Result<PolicySetEstimate, EvaluationError> {
    let started = Instant::now();
    config.validate()?;
    if !(MIN_POLICIES..=MAX_POLICIES).contains(&policies.len()) {
        return Err(EvaluationError::InvalidConfig {
            field: "policies",
            reason: format!("a set holds {MIN_POLICIES} to {MAX_POLICIES} policies (got {})", policies.len()),
        });
    }
    let Some(first) = members.first() else {
        return Err(EvaluationError::InvalidConfig {
            field: "members",
            reason: "an evaluation needs at least one model".into(),
        });
    };
    for policy in policies.iter() {
        check_policy_and_starts(*first, &**policy, start_states)?;
    }
    let n = config.rollout.rollouts;
    let k = policies.len();
    let mut returns = vec![vec![0.0f64; n as usize]; k];
    let mut steps = vec![0u64; k];
    let mut terminated = vec![0u64; k];
    let total = n * k as u64;
    let mut done = 0u64;
    let batch = config.rollout.batch_size;
    for (m, model) in members.iter().enumerate() {
        let indices: Vec<u64> = (m as u64..n).step_by(members.len()).collect();
        for chunk in indices.chunks(batch) {
            for (j, policy) in policies.iter_mut().enumerate() {
                let rows = run_rows(*model, &mut **policy, j, start_states, chunk, config)?;
                for (&i, &g) in chunk.iter().zip(&rows.returns) {
                    if !g.is_finite() {
                        return Err(EvaluationError::NonFiniteReturn { rollout: i });
                    }
                    returns[j][i as usize] = g;
                }
                steps[j] += rows.steps;
                terminated[j] += rows.terminated;
                done += chunk.len() as u64;
                if on_progress(&PolicySetProgress { rollouts_done: done, rollouts_total: total }) == ControlFlow::Stop {
                    return Err(EvaluationError::Cancelled);
                }
            }
        }
    }

    let estimator = match members.len() {
        1 => format!("model-based/{}", first.kind()),
        size => format!("model-based/{}-ensemble-{size}-pooled", first.kind()),
    };
    let level = config.rollout.confidence_level;
    let mut estimates = Vec::with_capacity(k);
    for ((g, &steps), &terminated) in returns.iter().zip(&steps).zip(&terminated) {
        let info = EstimateInfo {
            horizon: config.rollout.horizon,
            gamma: config.rollout.gamma,
            confidence_level: level,
            source: IntervalSource::MonteCarlo,
            estimator: estimator.clone(),
            mean_episode_length: steps as f64 / n as f64,
            termination_rate: terminated as f64 / n as f64,
            wall_time_s: 0.0,
        };
        estimates.push(value_estimate_from_returns(g, info)?);
    }
    let covariance = sample_covariance(&returns);
    let t = student_t_quantile((1.0 + level) / 2.0, (n - 1) as f64);
    let mut differences = Vec::with_capacity(k * (k - 1) / 2);
    for (a, ga) in returns.iter().enumerate() {
        for (b, gb) in returns.iter().enumerate().skip(a + 1) {
            let mut moments = RunningMoments::default();
            ga.iter().zip(gb).for_each(|(x, y)| moments.push(x - y));
            let (difference, se) = (moments.mean(), moments.standard_error());
            let scale = (covariance[a * k + a] * covariance[b * k + b]).sqrt();
            differences.push(PairwiseDifference {
                first: a,
                second: b,
                difference,
                standard_error: se,
                interval: Interval {
                    low: difference - t * se,
                    high: difference + t * se,
                    level,
                    source: IntervalSource::MonteCarlo,
                    method: Some(IntervalMethod::StudentT),
                },
                correlation: if scale > 0.0 { covariance[a * k + b] / scale } else { 0.0 },
            });
        }
    }
    let means: Vec<f64> = estimates.iter().map(|e| e.value).collect();
    let mut ranking: Vec<usize> = (0..k).collect();
    ranking.sort_by(|&a, &b| means[b].total_cmp(&means[a]));
    let (probability_best, expected_regret) =
        best_probabilities(&means, &covariance, n, config.probability_draws, config.rollout.seed);
    let top = means[ranking[0]];
    let wall_time_s = started.elapsed().as_secs_f64();
    let policies = estimates
        .into_iter()
        .enumerate()
        .map(|(j, estimate)| RankedPolicy {
            rank: ranking.iter().position(|&r| r == j).expect("every policy is ranked") + 1,
            probability_best: probability_best[j],
            expected_regret: expected_regret[j],
            gap_to_top: top - estimate.value,
            estimate: ValueEstimate { wall_time_s, ..estimate },
        })
        .collect();
    Ok(PolicySetEstimate { policies, differences, ranking, random_numbers: config.random_numbers, wall_time_s })
}

/// The `K × K` sample covariance of the policies' per-rollout returns (rollouts paired by
/// index), row-major.
fn sample_covariance(returns: &[Vec<f64>]) -> Vec<f64> {
    let n = returns[0].len() as f64;
    let means: Vec<f64> = returns.iter().map(|g| g.iter().sum::<f64>() / n).collect();
    let k = returns.len();
    let mut c = vec![0.0; k * k];
    for (a, ga) in returns.iter().enumerate() {
        for (b, gb) in returns.iter().enumerate().skip(a) {
            let s: f64 = ga.iter().zip(gb).map(|(x, y)| (x - means[a]) * (y - means[b])).sum();
            c[a * k + b] = s / (n - 1.0);
            c[b * k + a] = c[a * k + b];
        }
    }
    c
}

/// Lower-triangular `L` (row-major) with `L Lᵀ = c` for a positive semi-definite `k × k` `c`: a
/// pivot that is zero up to rounding (two policies that act identically) gets a zero column.
fn cholesky_psd(c: &[f64], k: usize) -> Vec<f64> {
    let scale = (0..k).map(|i| c[i * k + i]).fold(0.0f64, f64::max);
    let mut l = vec![0.0; k * k];
    for j in 0..k {
        let pivot = c[j * k + j] - (0..j).map(|p| l[j * k + p] * l[j * k + p]).sum::<f64>();
        if pivot <= 1e-12 * scale {
            continue;
        }
        let d = pivot.sqrt();
        l[j * k + j] = d;
        for i in j + 1..k {
            l[i * k + j] = (c[i * k + j] - (0..j).map(|p| l[i * k + p] * l[j * k + p]).sum::<f64>()) / d;
        }
    }
    l
}

/// Per policy, the probability that it is best and its expected regret under `N(means, c/n)`,
/// estimated from `draws` seeded draws (ties go to the lower index).
fn best_probabilities(means: &[f64], c: &[f64], n: u64, draws: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let k = means.len();
    let l = cholesky_psd(c, k);
    let scale = 1.0 / (n as f64).sqrt();
    let mut rng = stream_rng(seed, Stream::PolicySetDraws, 0);
    let (mut wins, mut regret) = (vec![0u64; k], vec![0.0f64; k]);
    let (mut z, mut draw) = (vec![0.0f64; k], vec![0.0f64; k]);
    for _ in 0..draws {
        z.iter_mut().for_each(|x| *x = StandardNormal.sample(&mut rng));
        for (i, (value, mean)) in draw.iter_mut().zip(means).enumerate() {
            *value = mean + scale * l[i * k..i * k + i + 1].iter().zip(&z).map(|(a, b)| a * b).sum::<f64>();
        }
        let best = (0..k).fold(0, |b, i| if draw[i] > draw[b] { i } else { b });
        wins[best] += 1;
        for (r, value) in regret.iter_mut().zip(&draw) {
            *r += draw[best] - value;
        }
    }
    let d = draws as f64;
    (wins.iter().map(|&w| w as f64 / d).collect(), regret.iter().map(|r| r / d).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ope_core::{ModelError, PolicyError, StepOutput};
    use rand::RngCore;

    /// `s' = s + a`, reward `s + N(0, 1)`, termination with probability 0.2 each step.
    struct Drifting;

    impl TransitionModel for Drifting {
        fn kind(&self) -> &str {
            "drifting"
        }
        fn observation_dim(&self) -> usize {
            1
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn step(&self, obs: &[f32], act: &[f32], rng: &mut dyn RngCore) -> Result<StepOutput, ModelError> {
            Ok(StepOutput {
                next_observations: obs.iter().zip(act).map(|(s, a)| s + a).collect(),
                rewards: obs
                    .iter()
                    .map(|s| {
                        s + {
                            let e: f32 = StandardNormal.sample(rng);
                            e
                        }
                    })
                    .collect(),
                terminal_probs: vec![0.2; obs.len()],
            })
        }
    }

    /// `a = gain + N(0, 1)`.
    struct Noisy {
        gain: f32,
    }

    impl Policy for Noisy {
        fn observation_dim(&self) -> usize {
            1
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn act(&mut self, obs: &[f32], rng: &mut dyn RngCore) -> Result<Vec<f32>, PolicyError> {
            Ok(obs
                .iter()
                .map(|_| {
                    self.gain + {
                        let e: f32 = StandardNormal.sample(rng);
                        e
                    }
                })
                .collect())
        }
    }

    fn run(gains: &[f32], batch_size: usize) -> PolicySetEstimate {
        let mut policies: Vec<Noisy> = gains.iter().map(|&gain| Noisy { gain }).collect();
        let mut refs: Vec<&mut dyn Policy> = policies.iter_mut().map(|p| p as &mut dyn Policy).collect();
        let config = PolicySetConfig {
            rollout: RolloutConfig { horizon: 12, gamma: 1.0, rollouts: 60, seed: 4, batch_size, ..Default::default() },
            probability_draws: 500,
            ..Default::default()
        };
        evaluate_policy_set(&[&Drifting], &mut refs, &[0.0, 1.0, 2.0], &config, &mut |_| ControlFlow::Continue).unwrap()
    }

    #[test]
    fn a_rollout_does_not_depend_on_its_batch_or_on_terminated_neighbours() {
        // Rows leave the batch as they terminate; each keeps its own streams, so the batch size
        // (which decides who shares a batch) changes nothing, and copies of one policy agree.
        let strip = |set: PolicySetEstimate| (set.differences, set.ranking, set.policies[0].estimate.value);
        let (one, seven) = (run(&[0.5, 0.5, -0.5], 1), run(&[0.5, 0.5, -0.5], 7));
        assert!(one.policies[0].estimate.termination_rate > 0.5, "{:?}", one.policies[0]);
        let copies = &one.differences[0];
        assert_eq!((copies.difference, copies.standard_error), (0.0, 0.0), "{copies:?}");
        assert_eq!(strip(one), strip(seven));
    }

    #[test]
    fn probabilities_follow_the_gaps() {
        // A clearly better policy is best with probability near 1 and has the smallest regret.
        // Two identical ones have identical draws, so the tie goes to the lower index and their
        // regrets are equal.
        let set = run(&[2.0, 0.0, 0.0], 16);
        assert_eq!(set.ranking[0], 0);
        assert!(set.policies[0].probability_best > 0.99, "{:?}", set.policies[0]);
        assert_eq!(set.policies[2].probability_best, 0.0);
        assert!(set.policies[0].expected_regret < set.policies[1].expected_regret);
        assert!((set.policies[1].expected_regret - set.policies[2].expected_regret).abs() < 1e-12);
    }
}
