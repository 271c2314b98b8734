//! Batched Monte Carlo evaluation of a policy inside a learned model, and t-intervals.

use std::time::Instant;

use ope_core::seeding::{stream_rng, stream_seed, Stream};
use ope_core::{
    student_t_quantile, ControlFlow, DataSupport, Dataset, Interval, IntervalMethod, IntervalSource, ModelError,
    Policy, PolicyError, RunningMoments, StepOutput, TransitionModel, ValueEstimate,
};
use rand::rngs::StdRng;
use rand::Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::distribution::{check_return_levels, return_distribution};

/// Why an evaluation failed.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum EvaluationError {
    /// A configuration field is out of range.
    #[error("invalid evaluation config: `{field}` {reason}")]
    InvalidConfig {
        /// The offending field.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// The start states are empty or not a whole number of observations.
    #[error("`start_states` holds {len} values, which is not a positive multiple of the observation dimension {observation_dim}")]
    StartStates {
        /// Number of values given.
        len: usize,
        /// Observation dimension of the model.
        observation_dim: usize,
    },
    /// The policy returned the wrong number of action values.
    #[error("the policy returned {got} action values for {rows} observations, expected {expected}")]
    PolicyOutput {
        /// Number of observations passed.
        rows: usize,
        /// Number of values returned.
        got: usize,
        /// Number of values expected.
        expected: usize,
    },
    /// The model returned a field with the wrong number of values.
    #[error("the model returned {got} values in `{field}` for {rows} rows, expected {expected}")]
    ModelOutput {
        /// The field of [`ope_core::StepOutput`].
        field: &'static str,
        /// Number of rows passed.
        rows: usize,
        /// Number of values returned.
        got: usize,
        /// Number of values expected.
        expected: usize,
    },
    /// A return is NaN or infinite (the model produced a non-finite reward).
    #[error("rollout {rollout} has a non-finite return")]
    NonFiniteReturn {
        /// Index of the rollout.
        rollout: u64,
    },
    /// The model sampled a NaN or infinite next state (a model that broke down where the rollout
    /// took it; without this check the policy would be blamed for acting on the state).
    #[error(
        "the model sampled a non-finite next state (dimension {dimension} is {value}) at step {step} of a rollout"
    )]
    NonFiniteState {
        /// The step, from 0.
        step: u32,
        /// The first non-finite observation dimension.
        dimension: usize,
        /// Its value.
        value: f32,
    },
    /// The model failed.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The policy failed, or does not fit the model.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// The progress callback asked to stop.
    #[error("the evaluation was cancelled")]
    Cancelled,
    /// Importance sampling weights logged actions by the target's density, which a
    /// deterministic policy does not have.
    #[error(
        "importance sampling needs a stochastic target policy: this one is deterministic in action \
         dimension {dimension} (noise_std 0), so it has no density to weight the logged actions by; \
         use the model-based estimator for it"
    )]
    DeterministicTarget {
        /// The first action dimension with zero noise.
        dimension: usize,
    },
    /// The dataset has no propensities, and a behaviour policy could not be fitted to its actions.
    #[error(
        "the dataset has no `behavior_log_prob`, and fitting a censored linear-Gaussian behaviour policy to \
         its actions failed: {reason}; log behavior_log_prob with the data, or use the model-based estimator"
    )]
    BehaviorFit {
        /// Why, naming the action dimension or step.
        reason: String,
    },
    /// Every logged episode was truncated before the horizon, so no data covers its last steps.
    #[error(
        "the horizon H = {horizon} goes past every logged episode (the longest has {longest} steps and \
         none terminated): importance sampling cannot weight rewards that were never logged; use H ≤ {longest}"
    )]
    HorizonBeyondData {
        /// The requested horizon.
        horizon: u32,
        /// The longest logged episode, in steps.
        longest: usize,
    },
    /// The target policy's log-density of a logged action is NaN or infinite.
    #[error(
        "the target policy's log-density of the logged action at step {step} (episode {episode:?}, t={t}) \
         is {value}, so its importance weight is undefined"
    )]
    NonFiniteLogRatio {
        /// Index of the step in the dataset.
        step: usize,
        /// Episode id.
        episode: String,
        /// Position of the step in its episode.
        t: usize,
        /// The log-density found.
        value: f64,
    },
}

/// Settings of a Monte Carlo evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RolloutConfig {
    /// Steps per rollout `H` (default 200).
    pub horizon: u32,
    /// Discount `γ` in (0, 1] (default 0.99).
    pub gamma: f64,
    /// Number of rollouts `n` ≥ 2 (default 1000).
    pub rollouts: u64,
    /// Seed of the start-state choice, the policy noise, the model noise and the termination draws
    /// (default 0). Results depend on `batch_size` too, since it orders the draws.
    pub seed: u64,
    /// Level of the two-sided interval, in (0, 1) (default 0.95).
    pub confidence_level: f64,
    /// Rollouts simulated together; one model call per step and batch (default
    /// [`RolloutConfig::DEFAULT_BATCH_SIZE`]).
    pub batch_size: usize,
    /// Levels in (0, 1) of the quantiles of the per-rollout return to report (default none).
    pub return_quantile_levels: Vec<f64>,
    /// Tail shares in (0, 1) of the lower-tail CVaRs of the per-rollout return to report (default none).
    pub cvar_levels: Vec<f64>,
    /// The box of logged states: when given, the estimate says how many rollouts left it
    /// ([`ope_core::DataSupport`]). Not part of a request: the service takes it from the model.
    #[serde(skip)]
    pub support: Option<StateBox>,
}

/// Each observation dimension's `[tail, 1 − tail]` quantile range over a dataset's logged states
/// (observations and next observations): where the data says something about the dynamics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateBox {
    /// The share of logged values left outside on each side, per dimension.
    pub tail: f64,
    /// Lower ends, one per observation dimension.
    pub low: Vec<f32>,
    /// Upper ends.
    pub high: Vec<f32>,
    /// Share of the logged states outside the box (some dimension beyond its range): the rate a
    /// rollout that stays like the data would show.
    pub logged_outside: f64,
}

impl StateBox {
    /// At most 1% of the logged states lie outside the default box.
    pub const DEFAULT_OUTSIDE_SHARE: f64 = 0.01;

    /// The box of `dataset`'s logged states that leaves at most `outside_share` (in [0, 1)) of
    /// them outside: each dimension's tails are `outside_share / (2 · dimensions)`, so that by the
    /// union bound the dimensions together exclude no more (a per-dimension tail alone would put
    /// most states of a many-dimensional task outside some range). `None` for an empty dataset.
    pub fn from_dataset(dataset: &Dataset, outside_share: f64) -> Option<Self> {
        let od = dataset.observation_dim;
        let rows = dataset.len() * 2;
        if rows == 0 || od == 0 {
            return None;
        }
        let tail = outside_share / (2 * od) as f64;
        let (mut low, mut high) = (Vec::with_capacity(od), Vec::with_capacity(od));
        let mut column = Vec::with_capacity(rows);
        for d in 0..od {
            column.clear();
            column.extend(dataset.observations.iter().skip(d).step_by(od));
            column.extend(dataset.next_observations.iter().skip(d).step_by(od));
            column.sort_unstable_by(f32::total_cmp);
            let at = |q: f64| column[((q * (rows - 1) as f64).round() as usize).min(rows - 1)];
            low.push(at(tail));
            high.push(at(1.0 - tail));
        }
        let mut state_box = StateBox { tail, low, high, logged_outside: 0.0 };
        let outside = dataset
            .observations
            .chunks_exact(od)
            .chain(dataset.next_observations.chunks_exact(od))
            .filter(|s| !state_box.contains(s))
            .count();
        state_box.logged_outside = outside as f64 / rows as f64;
        Some(state_box)
    }

    fn contains(&self, state: &[f32]) -> bool {
        state.iter().zip(&self.low).zip(&self.high).all(|((x, lo), hi)| lo <= x && x <= hi)
    }
}

impl Default for RolloutConfig {
    fn default() -> Self {
        RolloutConfig {
            horizon: 200,
            gamma: 0.99,
            rollouts: 1000,
            seed: 0,
            confidence_level: 0.95,
            batch_size: Self::DEFAULT_BATCH_SIZE,
            return_quantile_levels: Vec::new(),
            cvar_levels: Vec::new(),
            support: None,
        }
    }
}

impl RolloutConfig {
    /// The batch size when none is given: large enough that the model's per-call overhead is
    /// small, small enough that a batch's states fit in cache-sized buffers.
    pub const DEFAULT_BATCH_SIZE: usize = 4096;

    /// Checks every field; the error names the first offending one.
    pub fn validate(&self) -> Result<(), EvaluationError> {
        let bad = |field, reason: String| Err(EvaluationError::InvalidConfig { field, reason });
        check_horizon_and_gamma(self.horizon, self.gamma)?;
        if self.rollouts < 2 {
            return bad("rollouts", format!("must be at least 2 for a standard error (got {})", self.rollouts));
        }
        check_level(self.confidence_level)?;
        if self.batch_size == 0 {
            return bad("batch_size", "must be at least 1".into());
        }
        check_return_levels(&self.return_quantile_levels, &self.cvar_levels, self.rollouts, self.confidence_level)
    }

    /// The return distribution of `returns` when levels were requested, with intervals that
    /// count the Monte Carlo noise of the rollouts.
    fn distribution(&self, returns: &[f64]) -> Result<Option<ope_core::ReturnDistribution>, EvaluationError> {
        if self.return_quantile_levels.is_empty() && self.cvar_levels.is_empty() {
            return Ok(None);
        }
        return_distribution(
            returns,
            &self.return_quantile_levels,
            &self.cvar_levels,
            self.confidence_level,
            IntervalSource::MonteCarlo,
        )
        .map(Some)
    }
}

/// The horizon and discount rules every estimator shares: `H ≥ 1`, `γ ∈ (0, 1]`.
pub(crate) fn check_horizon_and_gamma(horizon: u32, gamma: f64) -> Result<(), EvaluationError> {
    if horizon == 0 {
        return Err(EvaluationError::InvalidConfig { field: "horizon", reason: "must be at least 1".into() });
    }
    if !(gamma > 0.0 && gamma <= 1.0) {
        return Err(EvaluationError::InvalidConfig {
            field: "gamma",
            reason: format!("must be in (0, 1] (got {gamma})"),
        });
    }
    Ok(())
}

pub(crate) fn check_level(level: f64) -> Result<(), EvaluationError> {
    if level > 0.0 && level < 1.0 {
        Ok(())
    } else {
        Err(EvaluationError::InvalidConfig {
            field: "confidence_level",
            reason: format!("must be in (0, 1) (got {level})"),
        })
    }
}

/// Progress of an evaluation, reported after each batch.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutProgress {
    /// Rollouts finished so far.
    pub rollouts_done: u64,
    /// Rollouts planned.
    pub rollouts_total: u64,
    /// Mean return of the finished rollouts.
    pub mean: f64,
    /// Standard error of that mean.
    pub standard_error: f64,
}

/// Everything of a [`ValueEstimate`] that the returns themselves do not give.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimateInfo {
    /// Horizon `H`.
    pub horizon: u32,
    /// Discount `γ`.
    pub gamma: f64,
    /// Level of the two-sided interval, in (0, 1).
    pub confidence_level: f64,
    /// What the interval accounts for.
    pub source: IntervalSource,
    /// Estimator name, e.g. `"model-based/gaussian"`.
    pub estimator: String,
    /// Mean number of steps per rollout.
    pub mean_episode_length: f64,
    /// Share of rollouts that terminated before the horizon.
    pub termination_rate: f64,
    /// Wall time in seconds.
    pub wall_time_s: f64,
}

/// Turns per-rollout returns into a [`ValueEstimate`]: the mean, its standard error
/// `s / √n` (sample standard deviation) and the two-sided interval
/// `mean ± t_{(1+level)/2, n-1} · se`.
pub fn value_estimate_from_returns(returns: &[f64], info: EstimateInfo) -> Result<ValueEstimate, EvaluationError> {
    check_level(info.confidence_level)?;
    if returns.len() < 2 {
        return Err(EvaluationError::InvalidConfig {
            field: "rollouts",
            reason: format!("at least 2 returns are needed for a standard error (got {})", returns.len()),
        });
    }
    if let Some(i) = returns.iter().position(|r| !r.is_finite()) {
        return Err(EvaluationError::NonFiniteReturn { rollout: i as u64 });
    }
    let mut moments = RunningMoments::default();
    returns.iter().for_each(|&r| moments.push(r));
    let (mean, se) = (moments.mean(), moments.standard_error());
    let half_width =
        student_t_quantile((1.0 + info.confidence_level) / 2.0, interval_degrees_of_freedom(1, returns.len() as u64))
            * se;
    Ok(ValueEstimate {
        value: mean,
        standard_error: se,
        interval: Interval {
            low: mean - half_width,
            high: mean + half_width,
            level: info.confidence_level,
            source: info.source,
            method: Some(IntervalMethod::StudentT),
        },
        horizon: info.horizon,
        gamma: info.gamma,
        estimator: info.estimator,
        rollouts: returns.len() as u64,
        mean_episode_length: info.mean_episode_length,
        termination_rate: info.termination_rate,
        wall_time_s: info.wall_time_s,
        importance: None,
        return_distribution: None,
        data_support: None,
        model_error: None,
    })
}

pub(crate) fn check_len(field: &'static str, rows: usize, got: usize, expected: usize) -> Result<(), EvaluationError> {
    if got == expected {
        Ok(())
    } else {
        Err(EvaluationError::ModelOutput { field, rows, got, expected })
    }
}

/// What one batch of rollouts produced.
struct BatchResult {
    returns: Vec<f64>,
    steps: u64,
    terminated: u64,
    /// Rollouts that left `config.support`, and next states outside it.
    leaving: u64,
    outside: u64,
}

/// The initial states of `count` rollouts, each a row of `start_states` drawn uniformly.
fn draw_starts(start_states: &[f32], od: usize, count: usize, rng: &mut StdRng) -> Vec<f32> {
    let n_starts = start_states.len() / od;
    let mut obs = Vec::with_capacity(count * od);
    for _ in 0..count {
        let i = rng.random_range(0..n_starts);
        obs.extend_from_slice(&start_states[i * od..(i + 1) * od]);
    }
    obs
}

/// Simulates one rollout from each row of `obs` together. Rows that terminate are compacted
/// away, so every model and policy call sees only live rollouts.
fn run_batch(
    model: &dyn TransitionModel,
    policy: &mut dyn Policy,
    mut obs: Vec<f32>,
    config: &RolloutConfig,
    rng: &mut StdRng,
) -> Result<BatchResult, EvaluationError> {
    let (od, ad) = (model.observation_dim(), model.action_dim());
    let count = obs.len() / od;
    // `alive[k]` is the rollout (index into `returns`) held by row `k` of `obs`.
    let mut alive: Vec<usize> = (0..count).collect();
    let mut returns = vec![0.0f64; count];
    let (mut steps, mut terminated, mut discount) = (0u64, 0u64, 1.0f64);
    let (mut left, mut outside) = (vec![false; count], 0u64);
    for step in 0..config.horizon {
        let rows = alive.len();
        if rows == 0 {
            break;
        }
        let actions = policy.act(&obs, rng)?;
        if actions.len() != rows * ad {
            return Err(EvaluationError::PolicyOutput { rows, got: actions.len(), expected: rows * ad });
        }
        let out = model.step(&obs, &actions, rng)?;
        check_step_output(&out, rows, od, step)?;
        steps += rows as u64;
        if let Some(support) = &config.support {
            for (k, next) in out.next_observations.chunks_exact(od).enumerate() {
                if !support.contains(next) {
                    outside += 1;
                    left[alive[k]] = true;
                }
            }
        }

        // Accumulate, draw termination, and compact the survivors' next states to the front.
        let mut next = out.next_observations;
        retain_live_rows(&mut next, &mut alive, od, |k, rollout| {
            returns[rollout] += discount * out.rewards[k] as f64;
            let ends = rng.random::<f32>() < out.terminal_probs[k];
            terminated += u64::from(ends);
            ends
        });
        obs = next;
        discount *= config.gamma;
    }
    let leaving = left.iter().filter(|&&l| l).count() as u64;
    Ok(BatchResult { returns, steps, terminated, leaving, outside })
}

/// Refuses a rollout step's model output for `rows` states of `od` values unless every field has
/// one entry per row (`od` next-state values) and the next states are finite: a NaN state is the
/// model breaking down, which the policy acting on it next would otherwise be blamed for.
pub(crate) fn check_step_output(out: &StepOutput, rows: usize, od: usize, step: u32) -> Result<(), EvaluationError> {
    check_len("next_observations", rows, out.next_observations.len(), rows * od)?;
    check_len("rewards", rows, out.rewards.len(), rows)?;
    check_len("terminal_probs", rows, out.terminal_probs.len(), rows)?;
    match out.next_observations.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => {
            Err(EvaluationError::NonFiniteState { step, dimension: i % od.max(1), value: out.next_observations[i] })
        }
    }
}

/// Compacts a batch after a step: row `k` of `next` (`od` values) and `alive` (its rollout) stays,
/// moved to the front in order, unless `ends(k, alive[k])`, which sees every row once, in order.
pub(crate) fn retain_live_rows(
    next: &mut Vec<f32>,
    alive: &mut Vec<usize>,
    od: usize,
    mut ends: impl FnMut(usize, usize) -> bool,
) {
    let mut kept = 0;
    for k in 0..alive.len() {
        if ends(k, alive[k]) {
            continue;
        }
        if kept != k {
            next.copy_within(k * od..(k + 1) * od, kept * od);
            alive[kept] = alive[k];
        }
        kept += 1;
    }
    next.truncate(kept * od);
    alive.truncate(kept);
}

/// What a run of rollouts of one model produced: a whole evaluation's, or one shard's of an
/// evaluation split into shards ([`simulate_shard`]), which a worker runs and the evaluation's
/// server merges ([`estimate_from_shards`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Simulated {
    /// The discounted return of each rollout, in order.
    pub returns: Vec<f64>,
    /// Model steps taken.
    pub steps: u64,
    /// Rollouts that ended in a terminal state.
    pub terminated: u64,
    /// Rollouts that left `config.support`.
    pub leaving: u64,
    /// Next states outside `config.support`.
    pub outside: u64,
}

/// What the counts of a [`Simulated`] say of `support`, when the rollouts were checked against one.
fn data_support(
    support: Option<&StateBox>,
    rollouts: u64,
    leaving: u64,
    steps: u64,
    outside: u64,
) -> Option<DataSupport> {
    support.map(|b| DataSupport {
        tail: b.tail,
        logged_outside: b.logged_outside,
        rollouts_leaving: leaving as f64 / rollouts.max(1) as f64,
        transitions_outside: outside as f64 / steps.max(1) as f64,
    })
}

/// Refuses a policy of other dimensions than the model's, and start states that are not a
/// positive whole number of observations.
pub(crate) fn check_policy_and_starts(
    model: &dyn TransitionModel,
    policy: &dyn Policy,
    start_states: &[f32],
) -> Result<(), EvaluationError> {
    let (od, ad) = (model.observation_dim(), model.action_dim());
    if (policy.observation_dim(), policy.action_dim()) != (od, ad) {
        return Err(PolicyError::ShapeMismatch {
            policy_obs: policy.observation_dim(),
            policy_act: policy.action_dim(),
            model_obs: od,
            model_act: ad,
        }
        .into());
    }
    if start_states.is_empty() || start_states.len() % od != 0 {
        return Err(EvaluationError::StartStates { len: start_states.len(), observation_dim: od });
    }
    Ok(())
}

/// Runs `config.rollouts` rollouts of `policy` in `model` in batches, reporting after each batch.
fn simulate(
    model: &dyn TransitionModel,
    policy: &mut dyn Policy,
    start_states: &[f32],
    config: &RolloutConfig,
    on_progress: &mut dyn FnMut(&RolloutProgress) -> ControlFlow,
) -> Result<Simulated, EvaluationError> {
    check_policy_and_starts(model, policy, start_states)?;
    let mut rng = stream_rng(config.seed, Stream::Rollout, 0);
    let mut returns = Vec::with_capacity(config.rollouts as usize);
    let mut moments = RunningMoments::default();
    let (mut steps, mut terminated, mut leaving, mut outside) = (0u64, 0u64, 0u64, 0u64);
    while (returns.len() as u64) < config.rollouts {
        let count = (config.batch_size as u64).min(config.rollouts - returns.len() as u64) as usize;
        let starts = draw_starts(start_states, model.observation_dim(), count, &mut rng);
        let batch = run_batch(model, policy, starts, config, &mut rng)?;
        if let Some(i) = batch.returns.iter().position(|r| !r.is_finite()) {
            return Err(EvaluationError::NonFiniteReturn { rollout: (returns.len() + i) as u64 });
        }
        batch.returns.iter().for_each(|&r| moments.push(r));
        returns.extend_from_slice(&batch.returns);
        steps += batch.steps;
        terminated += batch.terminated;
        leaving += batch.leaving;
        outside += batch.outside;
        let progress = RolloutProgress {
            rollouts_done: returns.len() as u64,
            rollouts_total: config.rollouts,
            mean: moments.mean(),
            standard_error: moments.standard_error(),
        };
        if on_progress(&progress) == ControlFlow::Stop {
            return Err(EvaluationError::Cancelled);
        }
    }
    Ok(Simulated { returns, steps, terminated, leaving, outside })
}

/// The discounted returns of `copies` rollouts of `policy` in `model` from each row of
/// `start_states`, in order: rollout `j · copies + c` starts from row `j`. A comparison paired by
/// start state (the self-check's, against logged returns from the same states) needs this order;
/// `config.rollouts` is ignored. `on_progress` runs after every batch, as in [`evaluate`].
pub fn returns_from_each_start(
    model: &dyn TransitionModel,
    policy: &mut dyn Policy,
    start_states: &[f32],
    copies: usize,
    config: &RolloutConfig,
    on_progress: &mut dyn FnMut(&RolloutProgress) -> ControlFlow,
) -> Result<Vec<f64>, EvaluationError> {
    check_policy_and_starts(model, policy, start_states)?;
    let od = model.observation_dim();
    let total = start_states.len() / od * copies;
    let mut rng = stream_rng(config.seed, Stream::Rollout, 0);
    let mut returns = Vec::with_capacity(total);
    let mut moments = RunningMoments::default();
    while returns.len() < total {
        let first = returns.len();
        let count = config.batch_size.max(1).min(total - first);
        let starts = (first..first + count).flat_map(|r| &start_states[r / copies * od..(r / copies + 1) * od]);
        let batch = run_batch(model, policy, starts.copied().collect(), config, &mut rng)?;
        if let Some(i) = batch.returns.iter().position(|r| !r.is_finite()) {
            return Err(EvaluationError::NonFiniteReturn { rollout: (first + i) as u64 });
        }
        batch.returns.iter().for_each(|&r| moments.push(r));
        returns.extend_from_slice(&batch.returns);
        let progress = RolloutProgress {
            rollouts_done: returns.len() as u64,
            rollouts_total: total as u64,
            mean: moments.mean(),
            standard_error: moments.standard_error(),
        };
        if on_progress(&progress) == ControlFlow::Stop {
            return Err(EvaluationError::Cancelled);
        }
    }
    Ok(returns)
}

/// Estimates the value `E[Σ_{t<H} γ^t r_t]` of `policy` by Monte Carlo rollouts in `model`.
///
/// Rollout `i` starts from a row of `start_states` (`m × observation_dim`) drawn uniformly; at
/// each step the policy acts for the live rollouts, the model samples `(s', r, P(terminal))`, the
/// reward is added with weight `γ^t`, and a Bernoulli draw ends the rollout. `on_progress` runs
/// after every batch; returning [`ControlFlow::Stop`] cancels. The interval is the Monte Carlo
/// t-interval of [`value_estimate_from_returns`] and ignores model error. With requested levels,
/// the estimate carries the quantiles and CVaRs of the returns ([`crate::return_distribution`]).
pub fn evaluate(
    model: &dyn TransitionModel,
    policy: &mut dyn Policy,
    start_states: &[f32],
    config: &RolloutConfig,
    on_progress: &mut dyn FnMut(&RolloutProgress) -> ControlFlow,
) -> Result<ValueEstimate, EvaluationError> {
    let started = Instant::now();
    config.validate()?;
    let simulated = simulate(model, policy, start_states, config, on_progress)?;
    estimate_from_simulated(model.kind(), config, simulated, started.elapsed().as_secs_f64())
}

/// The estimate of a run of rollouts of a model of `kind`.
fn estimate_from_simulated(
    kind: &str,
    config: &RolloutConfig,
    simulated: Simulated,
    wall_time_s: f64,
) -> Result<ValueEstimate, EvaluationError> {
    let Simulated { returns, steps, terminated, leaving, outside } = simulated;
    let n = returns.len() as f64;
    let info = EstimateInfo {
        horizon: config.horizon,
        gamma: config.gamma,
        confidence_level: config.confidence_level,
        source: IntervalSource::MonteCarlo,
        estimator: format!("model-based/{kind}"),
        mean_episode_length: steps as f64 / n,
        termination_rate: terminated as f64 / n,
        wall_time_s,
    };
    let return_distribution = config.distribution(&returns)?;
    let data_support = data_support(config.support.as_ref(), returns.len() as u64, leaving, steps, outside);
    Ok(ValueEstimate { return_distribution, data_support, ..value_estimate_from_returns(&returns, info)? })
}

/// Most shards one evaluation may be split into.
pub const MAX_SHARDS: u32 = 256;

/// The rollouts of each of the `shards` shards of an evaluation of `rollouts` rollouts: as even as
/// possible, the larger ones first, every shard at least one rollout (`shards` ≤ `rollouts`).
pub fn shard_sizes(rollouts: u64, shards: u32) -> Vec<u64> {
    let shards = u64::from(shards.max(1)).min(rollouts.max(1));
    (0..shards).map(|k| rollouts / shards + u64::from(k < rollouts % shards)).collect()
}

/// Refuses a shard count outside [1, [`MAX_SHARDS`]] or above the rollouts.
pub fn check_shards(rollouts: u64, shards: u32) -> Result<(), EvaluationError> {
    if shards == 0 || shards > MAX_SHARDS || u64::from(shards) > rollouts {
        return Err(EvaluationError::InvalidConfig {
            field: "shards",
            reason: format!(
                "{shards} shards of {rollouts} rollouts: between 1 and {MAX_SHARDS} shards, at most one per rollout"
            ),
        });
    }
    Ok(())
}

/// Runs shard `index` of the evaluation `config` split into `shards` shards: its
/// [`shard_sizes`] rollouts on the shard's own random stream, so that a shard gives the same
/// outcome whichever process runs it (sampler threads do not change samples). `on_progress`
/// counts this shard's rollouts.
pub fn simulate_shard(
    model: &dyn TransitionModel,
    policy: &mut dyn Policy,
    start_states: &[f32],
    config: &RolloutConfig,
    shards: u32,
    index: u32,
    on_progress: &mut dyn FnMut(&RolloutProgress) -> ControlFlow,
) -> Result<Simulated, EvaluationError> {
    config.validate()?;
    check_shards(config.rollouts, shards)?;
    let sizes = shard_sizes(config.rollouts, shards);
    let Some(&rollouts) = sizes.get(index as usize) else {
        return Err(EvaluationError::InvalidConfig {
            field: "shard",
            reason: format!("shard {index} of an evaluation in {shards} shards"),
        });
    };
    let shard = RolloutConfig {
        rollouts,
        seed: stream_seed(config.seed, Stream::Shard, u64::from(index)),
        batch_size: config.batch_size.min(rollouts as usize),
        ..config.clone()
    };
    simulate(model, policy, start_states, &shard, on_progress)
}

/// The estimate of an evaluation of a model of `kind` from the outcomes of all its shards, in
/// shard order: the rollouts pooled, then estimated as [`evaluate`] estimates one run. (The same
/// answer in distribution as [`evaluate`]; not the same numbers, since each shard draws its own
/// random stream.) `wall_time_s` is the whole evaluation's.
pub fn estimate_from_shards(
    kind: &str,
    config: &RolloutConfig,
    shards: Vec<Simulated>,
    wall_time_s: f64,
) -> Result<ValueEstimate, EvaluationError> {
    config.validate()?;
    let expected = shard_sizes(config.rollouts, shards.len() as u32);
    let sizes: Vec<u64> = shards.iter().map(|s| s.returns.len() as u64).collect();
    if shards.is_empty() || sizes != expected {
        return Err(EvaluationError::InvalidConfig {
            field: "shards",
            reason: format!("shards of {sizes:?} rollouts do not make an evaluation of {}", config.rollouts),
        });
    }
    let mut pooled = Simulated {
        returns: Vec::with_capacity(config.rollouts as usize),
        steps: 0,
        terminated: 0,
        leaving: 0,
        outside: 0,
    };
    for shard in shards {
        pooled.returns.extend_from_slice(&shard.returns);
        pooled.steps += shard.steps;
        pooled.terminated += shard.terminated;
        pooled.leaving += shard.leaving;
        pooled.outside += shard.outside;
    }
    estimate_from_simulated(kind, config, pooled, wall_time_s)
}

/// Degrees of freedom of the Student t-interval that [`evaluate_ensemble`] returns for `members`
/// models and `rollouts` rollouts in all: `K − 1` for an ensemble of `K`, whose spread between
/// members is the standard error, and `n − 1` for one model's `n` rollouts.
pub fn interval_degrees_of_freedom(members: usize, rollouts: u64) -> f64 {
    match members {
        0 | 1 => rollouts.saturating_sub(1) as f64,
        k => (k - 1) as f64,
    }
}

/// Estimates the value with a bootstrap ensemble of models, so that the interval accounts for
/// model uncertainty as well as Monte Carlo noise.
///
/// The rollouts are split evenly between the members (each gets at least 2 and its own seed).
/// With member means `m_k`, the estimate is their mean and the standard error is
/// `sqrt(B · (1 + 1/K))` with `B` the sample variance of the `m_k`: the spread of a further
/// bootstrap replicate around the ensemble mean, which is how far the truth may sit from it when
/// the members are plausible models of the data. `B` already contains each member's Monte Carlo
/// noise. The interval uses Student's t with `K - 1` degrees of freedom. One member falls back to
/// [`evaluate`]. A requested return distribution is that of the members' rollouts pooled (the
/// ensemble's predictive distribution), its intervals counting their Monte Carlo noise only.
pub fn evaluate_ensemble(
    members: &[&dyn TransitionModel],
    policy: &mut dyn Policy,
    start_states: &[f32],
    config: &RolloutConfig,
    on_progress: &mut dyn FnMut(&RolloutProgress) -> ControlFlow,
) -> Result<ValueEstimate, EvaluationError> {
    let started = Instant::now();
    let k = members.len();
    match members {
        [] => {
            return Err(EvaluationError::InvalidConfig {
                field: "members",
                reason: "an ensemble needs at least one model".into(),
            })
        }
        [single] => return evaluate(*single, policy, start_states, config, on_progress),
        _ => {}
    }
    config.validate()?;
    let per_member = config.rollouts.div_ceil(k as u64).max(2);
    let total = per_member * k as u64;
    let mut member_means = Vec::with_capacity(k);
    let mut pooled = Vec::with_capacity(total as usize);
    let (mut steps, mut terminated, mut leaving, mut outside) = (0u64, 0u64, 0u64, 0u64);
    for (index, model) in members.iter().enumerate() {
        let member_config = RolloutConfig {
            rollouts: per_member,
            // Distinct, reproducible streams per member.
            seed: stream_seed(config.seed, Stream::Member, index as u64),
            ..config.clone()
        };
        let (done, sum) = (pooled.len() as u64, pooled.iter().sum::<f64>());
        let mut member_progress = |p: &RolloutProgress| {
            let n = done + p.rollouts_done;
            let progress = RolloutProgress {
                rollouts_done: n,
                rollouts_total: total,
                mean: (sum + p.mean * p.rollouts_done as f64) / n as f64,
                standard_error: p.standard_error,
            };
            on_progress(&progress)
        };
        let member = simulate(*model, policy, start_states, &member_config, &mut member_progress)?;
        member_means.push(member.returns.iter().sum::<f64>() / member.returns.len() as f64);
        pooled.extend_from_slice(&member.returns);
        steps += member.steps;
        terminated += member.terminated;
        leaving += member.leaving;
        outside += member.outside;
    }
    let mut moments = RunningMoments::default();
    member_means.iter().for_each(|&m| moments.push(m));
    let mean = moments.mean();
    let se = (moments.sample_variance() * (1.0 + 1.0 / k as f64)).sqrt();
    let half_width =
        student_t_quantile((1.0 + config.confidence_level) / 2.0, interval_degrees_of_freedom(k, total)) * se;
    let n = pooled.len() as f64;
    Ok(ValueEstimate {
        value: mean,
        standard_error: se,
        interval: Interval {
            low: mean - half_width,
            high: mean + half_width,
            level: config.confidence_level,
            source: IntervalSource::MonteCarloAndEnsemble,
            method: Some(IntervalMethod::StudentT),
        },
        horizon: config.horizon,
        gamma: config.gamma,
        estimator: format!("model-based/{}-ensemble-{k}", members[0].kind()),
        rollouts: pooled.len() as u64,
        mean_episode_length: steps as f64 / n,
        termination_rate: terminated as f64 / n,
        wall_time_s: started.elapsed().as_secs_f64(),
        importance: None,
        return_distribution: config.distribution(&pooled)?,
        data_support: data_support(config.support.as_ref(), pooled.len() as u64, leaving, steps, outside),
        model_error: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `s' = s + 1`, `r = 0`, never terminates.
    struct Drift;

    impl TransitionModel for Drift {
        fn kind(&self) -> &str {
            "drift"
        }
        fn observation_dim(&self) -> usize {
            1
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn step(&self, obs: &[f32], _: &[f32], _: &mut dyn RngCore) -> Result<StepOutput, ModelError> {
            Ok(StepOutput {
                next_observations: obs.iter().map(|s| s + 1.0).collect(),
                rewards: vec![0.0; obs.len()],
                terminal_probs: vec![0.0; obs.len()],
            })
        }
    }

    /// [`Drift`] that breaks down from state 2 on: its next state there is NaN.
    struct Breaking;

    impl TransitionModel for Breaking {
        fn kind(&self) -> &str {
            "breaking"
        }
        fn observation_dim(&self) -> usize {
            1
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn step(&self, obs: &[f32], act: &[f32], rng: &mut dyn RngCore) -> Result<StepOutput, ModelError> {
            let mut out = Drift.step(obs, act, rng)?;
            for (next, s) in out.next_observations.iter_mut().zip(obs) {
                if *s >= 2.0 {
                    *next = f32::NAN;
                }
            }
            Ok(out)
        }
    }

    #[test]
    fn a_model_that_samples_a_non_finite_state_fails_the_evaluation_as_the_model() {
        let mut policy =
            MlpPolicy::linear(vec![0.0], vec![1.0], vec![vec![1.0]], vec![0.0], vec![0.0], vec![-1.0], vec![1.0])
                .unwrap();
        let config = RolloutConfig { horizon: 5, gamma: 1.0, rollouts: 4, ..Default::default() };
        // States 0, 1, 2, then NaN: the policy would act on the NaN (its weight is 1) and be blamed.
        let err = evaluate(&Breaking, &mut policy, &[0.0], &config, &mut |_| ControlFlow::Continue).unwrap_err();
        assert!(matches!(err, EvaluationError::NonFiniteState { step: 2, dimension: 0, .. }), "{err}");
        let config = RolloutConfig { horizon: 2, ..config };
        assert!(evaluate(&Breaking, &mut policy, &[0.0], &config, &mut |_| ControlFlow::Continue).is_ok());
    }

    #[test]
    fn rollouts_leaving_the_logged_states_are_counted() {
        let mut policy =
            MlpPolicy::linear(vec![0.0], vec![1.0], vec![vec![0.0]], vec![0.0], vec![0.0], vec![-1.0], vec![1.0])
                .unwrap();
        let support = StateBox { tail: 0.005, low: vec![0.0], high: vec![3.5], logged_outside: 0.01 };
        // From 0, the next states are 1..=5: the last two of five are outside, in every rollout;
        // from 10 all five are.
        let config = RolloutConfig {
            horizon: 5,
            gamma: 1.0,
            rollouts: 50,
            support: Some(support.clone()),
            ..Default::default()
        };
        let e = evaluate(&Drift, &mut policy, &[0.0], &config, &mut |_| ControlFlow::Continue).unwrap();
        let s = e.data_support.unwrap();
        assert_eq!((s.tail, s.logged_outside, s.rollouts_leaving, s.transitions_outside), (0.005, 0.01, 1.0, 0.4));
        let members: [&dyn TransitionModel; 2] = [&Drift, &Drift];
        let e =
            evaluate_ensemble(&members, &mut policy, &[0.0, 10.0], &config, &mut |_| ControlFlow::Continue).unwrap();
        let s = e.data_support.unwrap();
        assert_eq!(s.rollouts_leaving, 1.0);
        assert!(s.transitions_outside > 0.4 && s.transitions_outside < 1.0, "{s:?}");
        // Inside a wide box nothing leaves; without a box nothing is reported.
        let wide = RolloutConfig { support: Some(StateBox { high: vec![100.0], ..support }), ..config.clone() };
        let s = evaluate(&Drift, &mut policy, &[0.0], &wide, &mut |_| ControlFlow::Continue).unwrap().data_support;
        assert_eq!(s.map(|s| (s.rollouts_leaving, s.transitions_outside)), Some((0.0, 0.0)));
        let none = RolloutConfig { support: None, ..config };
        assert!(evaluate(&Drift, &mut policy, &[0.0], &none, &mut |_| ControlFlow::Continue)
            .unwrap()
            .data_support
            .is_none());
    }

    #[test]
    fn the_state_box_holds_all_but_the_tails_of_the_logged_states() {
        let mut dataset = Dataset::empty(1, 1, false);
        dataset.observations = (0..1000).map(|i| i as f32).collect();
        dataset.next_observations = (1..1001).map(|i| i as f32).collect();
        dataset.actions = vec![0.0; 1000];
        dataset.rewards = vec![0.0; 1000];
        dataset.terminals = vec![false; 1000];
        dataset.truncations = vec![false; 1000];
        dataset.episode_ids = vec!["0".into()];
        dataset.episode_offsets = vec![0, 1000];
        // One dimension: 0.5% tails.
        let b = StateBox::from_dataset(&dataset, 0.01).unwrap();
        // 2000 values, 1..=999 twice and 0 and 1000 once: the 0.5% point (the 11th smallest) is 5,
        // the 99.5% point 995; 0..=4 and 996..=1000 (18 values) are outside.
        assert_eq!((b.tail, b.low[0], b.high[0]), (0.005, 5.0, 995.0), "{b:?}");
        assert!((b.logged_outside - 18.0 / 2000.0).abs() < 1e-12, "{b:?}");
        // Two dimensions share the 1% between them: each dimension's tails are 0.25%.
        let wide = Dataset {
            observation_dim: 2,
            observations: dataset.observations.iter().flat_map(|&x| [x, 1000.0 - x]).collect(),
            next_observations: dataset.next_observations.iter().flat_map(|&x| [x, 1000.0 - x]).collect(),
            ..dataset.clone()
        };
        let b = StateBox::from_dataset(&wide, 0.01).unwrap();
        assert_eq!(b.tail, 0.0025);
        assert!(b.logged_outside <= 0.01, "{b:?}");
        assert!(StateBox::from_dataset(&Dataset::empty(1, 1, false), 0.01).is_none());
    }
    use ope_core::{MlpPolicy, StepOutput};
    use rand::RngCore;
    use rand_distr::{Distribution, Normal};
    use std::sync::Mutex;

    /// `s' = s`, reward drawn from `N(reward_mean, reward_std²)`, constant termination probability.
    struct ConstantModel {
        reward_mean: f32,
        reward_std: f32,
        terminal_prob: f32,
    }

    impl TransitionModel for ConstantModel {
        fn kind(&self) -> &str {
            "constant"
        }
        fn observation_dim(&self) -> usize {
            1
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn step(&self, obs: &[f32], _: &[f32], rng: &mut dyn RngCore) -> Result<StepOutput, ModelError> {
            let noise = Normal::new(self.reward_mean, self.reward_std).unwrap();
            Ok(StepOutput {
                next_observations: obs.to_vec(),
                rewards: obs.iter().map(|_| noise.sample(rng)).collect(),
                terminal_probs: vec![self.terminal_prob; obs.len()],
            })
        }
    }

    /// `s' = s + 1`, `r = 1`, terminates surely once `s ≥ 10`; fails unless `a = s` row by row,
    /// and records the batch size of every call.
    struct CountingModel {
        calls: Mutex<Vec<usize>>,
    }

    impl TransitionModel for CountingModel {
        fn kind(&self) -> &str {
            "counting"
        }
        fn observation_dim(&self) -> usize {
            1
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn step(&self, obs: &[f32], act: &[f32], _: &mut dyn RngCore) -> Result<StepOutput, ModelError> {
            if obs != act {
                return Err(ModelError::Shape("actions are not aligned with their observations".into()));
            }
            self.calls.lock().unwrap().push(obs.len());
            Ok(StepOutput {
                next_observations: obs.iter().map(|s| s + 1.0).collect(),
                rewards: vec![1.0; obs.len()],
                terminal_probs: obs.iter().map(|&s| if s >= 10.0 { 1.0 } else { 0.0 }).collect(),
            })
        }
    }

    /// `a = s`.
    struct EchoPolicy;

    impl Policy for EchoPolicy {
        fn observation_dim(&self) -> usize {
            1
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn act(&mut self, obs: &[f32], _: &mut dyn RngCore) -> Result<Vec<f32>, PolicyError> {
            Ok(obs.to_vec())
        }
    }

    fn run(model: &dyn TransitionModel, config: &RolloutConfig) -> Result<ValueEstimate, EvaluationError> {
        evaluate(model, &mut EchoPolicy, &[0.0, 1.0, 2.0], config, &mut |_| ControlFlow::Continue)
    }

    fn geometric(ratio: f64, horizon: u32) -> f64 {
        (0..horizon).map(|t| ratio.powi(t as i32)).sum()
    }

    #[test]
    fn deterministic_model_gives_the_exact_discounted_sum() {
        let model = ConstantModel { reward_mean: 1.0, reward_std: 0.0, terminal_prob: 0.0 };
        let config = RolloutConfig { horizon: 30, gamma: 0.9, rollouts: 50, batch_size: 16, ..Default::default() };
        let est = run(&model, &config).unwrap();
        assert!((est.value - geometric(0.9, 30)).abs() < 1e-9, "{}", est.value);
        assert_eq!(est.standard_error, 0.0);
        assert_eq!((est.interval.low, est.interval.high), (est.value, est.value));
        assert_eq!((est.mean_episode_length, est.termination_rate, est.rollouts), (30.0, 0.0, 50));
        assert_eq!(est.estimator, "model-based/constant");
        assert_eq!(est.interval.source, IntervalSource::MonteCarlo);
    }

    #[test]
    fn constant_termination_discounts_by_survival() {
        // The reward of step t is collected iff the rollout survived steps 0..t: Σ_t (γ(1-p))^t.
        let (p, gamma, horizon) = (0.1f32, 0.95, 40);
        let model = ConstantModel { reward_mean: 1.0, reward_std: 0.0, terminal_prob: p };
        let config = RolloutConfig { horizon, gamma, rollouts: 4000, seed: 3, ..Default::default() };
        let est = run(&model, &config).unwrap();
        let truth = geometric(gamma * (1.0 - p as f64), horizon);
        assert!(
            (est.value - truth).abs() < 4.0 * est.standard_error,
            "{} ± {} vs {truth}",
            est.value,
            est.standard_error
        );
        // P(terminated within H) = 1 - (1-p)^H; mean length = Σ_t (1-p)^t.
        let term = 1.0 - (1.0 - p as f64).powi(horizon as i32);
        assert!((est.termination_rate - term).abs() < 0.03, "{}", est.termination_rate);
        assert!((est.mean_episode_length - geometric(1.0 - p as f64, horizon)).abs() < 0.4);
    }

    #[test]
    fn t_interval_covers_the_truth_at_its_level() {
        // 200 independent evaluations of N(0.5, 1) rewards: coverage ~ Binomial(200, 0.95), sd 3.1.
        let model = ConstantModel { reward_mean: 0.5, reward_std: 1.0, terminal_prob: 0.0 };
        let truth = 0.5 * geometric(0.9, 10);
        let covered = (0..200)
            .filter(|&seed| {
                let config = RolloutConfig { horizon: 10, gamma: 0.9, rollouts: 30, seed, ..Default::default() };
                let i = run(&model, &config).unwrap().interval;
                i.low <= truth && truth <= i.high
            })
            .count();
        assert!((178..=200).contains(&covered), "covered {covered}/200");
    }

    /// Shards pooled give the estimate of one run in distribution: the known value within the
    /// Monte Carlo tolerance, all the rollouts, termination counted over every shard. A shard is
    /// the same whoever runs it (same config and index, same outcome), and shards draw
    /// different streams.
    #[test]
    fn shards_pooled_estimate_the_known_value() {
        let (p, gamma, horizon) = (0.1f32, 0.95, 40);
        let model = ConstantModel { reward_mean: 1.0, reward_std: 0.5, terminal_prob: p };
        let config = RolloutConfig { horizon, gamma, rollouts: 4001, seed: 3, batch_size: 512, ..Default::default() };
        let shards = 4;
        assert_eq!(shard_sizes(config.rollouts, shards), vec![1001, 1000, 1000, 1000]);
        let starts = [0.0, 1.0, 2.0];
        let run_shard = |index| {
            simulate_shard(&model, &mut EchoPolicy, &starts, &config, shards, index, &mut |_| ControlFlow::Continue)
                .unwrap()
        };
        let outcomes: Vec<Simulated> = (0..shards).map(run_shard).collect();
        assert_eq!(run_shard(2), outcomes[2], "a shard is reproducible");
        assert_ne!(outcomes[1].returns[..10], outcomes[2].returns[..10], "shards draw their own streams");
        let est = estimate_from_shards("constant", &config, outcomes, 1.0).unwrap();
        let truth = geometric(gamma * (1.0 - p as f64), horizon);
        assert!(
            (est.value - truth).abs() < 4.0 * est.standard_error,
            "{} ± {} vs {truth}",
            est.value,
            est.standard_error
        );
        assert_eq!((est.rollouts, est.estimator.as_str(), est.wall_time_s), (4001, "model-based/constant", 1.0));
        let term = 1.0 - (1.0 - p as f64).powi(horizon as i32);
        assert!((est.termination_rate - term).abs() < 0.03, "{}", est.termination_rate);
    }

    #[test]
    fn shard_counts_and_incomplete_shards_are_refused() {
        let model = ConstantModel { reward_mean: 1.0, reward_std: 0.0, terminal_prob: 0.0 };
        let config = RolloutConfig { horizon: 5, rollouts: 3, ..Default::default() };
        for shards in [0, 4, MAX_SHARDS + 1] {
            let err = check_shards(config.rollouts, shards).unwrap_err();
            assert!(matches!(err, EvaluationError::InvalidConfig { field: "shards", .. }), "{err}");
        }
        let shard =
            |index| simulate_shard(&model, &mut EchoPolicy, &[0.0], &config, 3, index, &mut |_| ControlFlow::Continue);
        assert!(matches!(shard(3), Err(EvaluationError::InvalidConfig { field: "shard", .. })));
        let two = vec![shard(0).unwrap(), shard(1).unwrap()];
        let err = estimate_from_shards("constant", &config, two, 0.0).unwrap_err();
        assert!(err.to_string().contains("do not make an evaluation of 3"), "{err}");
    }

    #[test]
    fn same_seed_same_estimate() {
        let model = ConstantModel { reward_mean: 0.5, reward_std: 1.0, terminal_prob: 0.05 };
        let config = RolloutConfig { horizon: 20, rollouts: 100, seed: 11, batch_size: 32, ..Default::default() };
        let strip = |e: ValueEstimate| ValueEstimate { wall_time_s: 0.0, ..e };
        let a = strip(run(&model, &config).unwrap());
        assert_eq!(a, strip(run(&model, &config).unwrap()));
        assert_ne!(a, strip(run(&model, &RolloutConfig { seed: 12, ..config }).unwrap()));
    }

    #[test]
    fn terminated_rows_leave_the_batch() {
        // Starts 9 or 10: from 10 a rollout ends after one step, from 9 after two.
        let model = CountingModel { calls: Mutex::new(Vec::new()) };
        let config = RolloutConfig { horizon: 5, gamma: 1.0, rollouts: 40, batch_size: 40, ..Default::default() };
        let est = evaluate(&model, &mut EchoPolicy, &[9.0, 10.0], &config, &mut |_| ControlFlow::Continue).unwrap();
        let calls = model.calls.lock().unwrap().clone();
        assert_eq!(calls.len(), 2, "{calls:?}");
        assert_eq!(calls[0], 40);
        // The rollouts still alive at step 1 are exactly those that started at 9: length 2.
        let from_nine = calls[1] as f64;
        assert_eq!(est.mean_episode_length, (2.0 * from_nine + (40.0 - from_nine)) / 40.0);
        assert!((est.value - est.mean_episode_length).abs() < 1e-12);
        assert_eq!(est.termination_rate, 1.0);
    }

    #[test]
    fn progress_after_each_batch_and_cancellation() {
        let model = ConstantModel { reward_mean: 1.0, reward_std: 0.0, terminal_prob: 0.0 };
        let config = RolloutConfig { horizon: 3, rollouts: 10, batch_size: 4, ..Default::default() };
        let mut seen = Vec::new();
        evaluate(&model, &mut EchoPolicy, &[0.0], &config, &mut |p| {
            seen.push((p.rollouts_done, p.rollouts_total));
            ControlFlow::Continue
        })
        .unwrap();
        assert_eq!(seen, vec![(4, 10), (8, 10), (10, 10)]);
        let err = evaluate(&model, &mut EchoPolicy, &[0.0], &config, &mut |_| ControlFlow::Stop).unwrap_err();
        assert!(matches!(err, EvaluationError::Cancelled));
    }

    #[test]
    fn bad_configs_name_their_field() {
        let model = ConstantModel { reward_mean: 1.0, reward_std: 0.0, terminal_prob: 0.0 };
        let ok = RolloutConfig::default();
        let cases = [
            (RolloutConfig { horizon: 0, ..ok.clone() }, "horizon"),
            (RolloutConfig { gamma: 0.0, ..ok.clone() }, "gamma"),
            (RolloutConfig { gamma: 1.5, ..ok.clone() }, "gamma"),
            (RolloutConfig { gamma: f64::NAN, ..ok.clone() }, "gamma"),
            (RolloutConfig { rollouts: 1, ..ok.clone() }, "rollouts"),
            (RolloutConfig { confidence_level: 1.0, ..ok.clone() }, "confidence_level"),
            (RolloutConfig { batch_size: 0, ..ok.clone() }, "batch_size"),
        ];
        for (config, name) in cases {
            match run(&model, &config) {
                Err(EvaluationError::InvalidConfig { field, .. }) => assert_eq!(field, name),
                other => panic!("{name}: {other:?}"),
            }
        }
        let err = evaluate(&model, &mut EchoPolicy, &[], &ok, &mut |_| ControlFlow::Continue).unwrap_err();
        assert!(matches!(err, EvaluationError::StartStates { len: 0, observation_dim: 1 }));

        struct WidePolicy;
        impl Policy for WidePolicy {
            fn observation_dim(&self) -> usize {
                2
            }
            fn action_dim(&self) -> usize {
                1
            }
            fn act(&mut self, _: &[f32], _: &mut dyn RngCore) -> Result<Vec<f32>, PolicyError> {
                unreachable!("the shape check comes first")
            }
        }
        let err = evaluate(&model, &mut WidePolicy, &[0.0], &ok, &mut |_| ControlFlow::Continue).unwrap_err();
        assert!(matches!(err, EvaluationError::Policy(PolicyError::ShapeMismatch { policy_obs: 2, model_obs: 1, .. })));
    }

    #[test]
    fn helper_uses_the_two_sided_t_quantile() {
        let info = EstimateInfo {
            horizon: 1,
            gamma: 1.0,
            confidence_level: 0.95,
            source: IntervalSource::MonteCarloAndEnsemble,
            estimator: "test".into(),
            mean_episode_length: 1.0,
            termination_rate: 0.0,
            wall_time_s: 0.0,
        };
        // Ten values 0..9: mean 4.5, sample sd √(82.5/9), se = sd/√10, t_{0.975, 9} = 2.262157.
        let returns: Vec<f64> = (0..10).map(f64::from).collect();
        let est = value_estimate_from_returns(&returns, info.clone()).unwrap();
        let se = (82.5f64 / 9.0).sqrt() / 10f64.sqrt();
        assert!((est.standard_error - se).abs() < 1e-12);
        assert!((est.interval.high - (4.5 + 2.262157 * se)).abs() < 1e-5);
        assert!((est.interval.low - (4.5 - 2.262157 * se)).abs() < 1e-5);
        assert_eq!(est.interval.source, IntervalSource::MonteCarloAndEnsemble);
        let err = value_estimate_from_returns(&[1.0, f64::NAN], info.clone()).unwrap_err();
        assert!(matches!(err, EvaluationError::NonFiniteReturn { rollout: 1 }));
        assert!(value_estimate_from_returns(&[1.0], info).is_err());
    }

    #[test]
    fn gaussian_returns_have_their_known_quantiles_and_cvar() {
        // Rewards N(½, 1) for H = 10 steps at γ = 0.9: G ~ N(½ Σγ^t, Σγ^{2t}), never terminating.
        let model = ConstantModel { reward_mean: 0.5, reward_std: 1.0, terminal_prob: 0.0 };
        let (mu, sigma) = (0.5 * geometric(0.9, 10), geometric(0.81, 10).sqrt());
        let config = RolloutConfig {
            horizon: 10,
            gamma: 0.9,
            rollouts: 4000,
            seed: 5,
            return_quantile_levels: vec![0.1, 0.5],
            cvar_levels: vec![0.2],
            ..Default::default()
        };
        let d = run(&model, &config).unwrap().return_distribution.expect("requested");
        for (q, p) in d.quantiles.iter().zip([0.1, 0.5]) {
            let truth = mu + sigma * ope_core::normal_quantile(p);
            assert!(q.interval.low <= truth && truth <= q.interval.high, "quantile {p}: {q:?} vs {truth}");
            assert_eq!((q.level, q.interval.source), (p, IntervalSource::MonteCarlo));
        }
        let z = ope_core::normal_quantile(0.2);
        let cvar = mu - sigma * (-0.5 * z * z).exp() / (2.0 * std::f64::consts::PI).sqrt() / 0.2;
        let c = d.cvars[0];
        assert!(c.interval.low <= cvar && cvar <= c.interval.high, "{c:?} vs {cvar}");
        // Nothing requested, nothing computed; impossible levels are refused before any rollout.
        assert!(run(&model, &RolloutConfig { rollouts: 50, ..Default::default() })
            .unwrap()
            .return_distribution
            .is_none());
        let bad = RolloutConfig { return_quantile_levels: vec![0.001], rollouts: 100, ..Default::default() };
        assert!(matches!(
            run(&model, &bad),
            Err(EvaluationError::InvalidConfig { field: "return_quantile_levels", .. })
        ));
    }

    #[test]
    fn ensemble_intervals_widen_with_the_spread_between_members() {
        // Deterministic members that disagree: rewards 1.0, 1.2, 1.4 per step, H = 10.
        let members: Vec<ConstantModel> = [1.0f32, 1.2, 1.4]
            .iter()
            .map(|&r| ConstantModel { reward_mean: r, reward_std: 0.0, terminal_prob: 0.0 })
            .collect();
        let refs: Vec<&dyn TransitionModel> = members.iter().map(|m| m as &dyn TransitionModel).collect();
        let mut policy = EchoPolicy;
        let config = RolloutConfig { horizon: 10, gamma: 1.0, rollouts: 30, ..Default::default() };
        let e = evaluate_ensemble(&refs, &mut policy, &[0.0], &config, &mut |_| ControlFlow::Continue).unwrap();
        // Member values 10, 12, 14: mean 12, sample variance 4, se = sqrt(4 · 4/3).
        assert!((e.value - 12.0).abs() < 1e-6);
        assert!((e.standard_error - (16.0f64 / 3.0).sqrt()).abs() < 1e-6);
        let half = student_t_quantile(0.975, 2.0) * e.standard_error;
        assert!((e.interval.high - (12.0 + half)).abs() < 1e-6);
        assert_eq!(e.interval.source, IntervalSource::MonteCarloAndEnsemble);
        assert_eq!(e.rollouts, 30);
        // The return distribution pools the members' rollouts: ten returns each of 10, 12 and 14.
        let asked = RolloutConfig { return_quantile_levels: vec![0.5], cvar_levels: vec![1.0 / 3.0], ..config.clone() };
        let d = evaluate_ensemble(&refs, &mut policy, &[0.0], &asked, &mut |_| ControlFlow::Continue)
            .unwrap()
            .return_distribution
            .unwrap();
        assert!((d.quantiles[0].value - 12.0).abs() < 1e-4 && (d.cvars[0].value - 10.0).abs() < 1e-4, "{d:?}");
        // One member is plain Monte Carlo.
        let single =
            evaluate_ensemble(&refs[..1], &mut policy, &[0.0], &config, &mut |_| ControlFlow::Continue).unwrap();
        assert_eq!(single.interval.source, IntervalSource::MonteCarlo);
    }
}
