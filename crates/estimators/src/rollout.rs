//! Batched Monte Carlo evaluation of a policy inside a learned model, and t-intervals.

use std::time::Instant;

use ope_core::{
    student_t_quantile, ControlFlow, Interval, IntervalSource, ModelError, Policy, PolicyError, RunningMoments,
    TransitionModel, ValueEstimate,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use thiserror::Error;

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
    /// The model failed.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The policy failed, or does not fit the model.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// The progress callback asked to stop.
    #[error("the evaluation was cancelled")]
    Cancelled,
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
    /// Rollouts simulated together; one model call per step and batch (default 1000).
    pub batch_size: usize,
}

impl Default for RolloutConfig {
    fn default() -> Self {
        RolloutConfig { horizon: 200, gamma: 0.99, rollouts: 1000, seed: 0, confidence_level: 0.95, batch_size: 1000 }
    }
}

impl RolloutConfig {
    /// Checks every field; the error names the first offending one.
    pub fn validate(&self) -> Result<(), EvaluationError> {
        let bad = |field, reason: String| Err(EvaluationError::InvalidConfig { field, reason });
        if self.horizon == 0 {
            return bad("horizon", "must be at least 1".into());
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return bad("gamma", format!("must be in (0, 1] (got {})", self.gamma));
        }
        if self.rollouts < 2 {
            return bad("rollouts", format!("must be at least 2 for a standard error (got {})", self.rollouts));
        }
        check_level(self.confidence_level)?;
        if self.batch_size == 0 {
            return bad("batch_size", "must be at least 1".into());
        }
        Ok(())
    }
}

fn check_level(level: f64) -> Result<(), EvaluationError> {
    if level > 0.0 && level < 1.0 {
        Ok(())
    } else {
        Err(EvaluationError::InvalidConfig { field: "confidence_level", reason: format!("must be in (0, 1) (got {level})") })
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
    let half_width = student_t_quantile((1.0 + info.confidence_level) / 2.0, (returns.len() - 1) as f64) * se;
    Ok(ValueEstimate {
        value: mean,
        standard_error: se,
        interval: Interval { low: mean - half_width, high: mean + half_width, level: info.confidence_level, source: info.source },
        horizon: info.horizon,
        gamma: info.gamma,
        estimator: info.estimator,
        rollouts: returns.len() as u64,
        mean_episode_length: info.mean_episode_length,
        termination_rate: info.termination_rate,
        wall_time_s: info.wall_time_s,
    })
}

fn check_len(field: &'static str, rows: usize, got: usize, expected: usize) -> Result<(), EvaluationError> {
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
}

/// Simulates `count` rollouts together. Rows that terminate are compacted away, so every model
/// and policy call sees only live rollouts.
fn run_batch(
    model: &dyn TransitionModel,
    policy: &mut dyn Policy,
    start_states: &[f32],
    count: usize,
    config: &RolloutConfig,
    rng: &mut StdRng,
) -> Result<BatchResult, EvaluationError> {
    let (od, ad) = (model.observation_dim(), model.action_dim());
    let n_starts = start_states.len() / od;
    let mut obs = Vec::with_capacity(count * od);
    for _ in 0..count {
        let i = rng.random_range(0..n_starts);
        obs.extend_from_slice(&start_states[i * od..(i + 1) * od]);
    }
    // `alive[k]` is the rollout (index into `returns`) held by row `k` of `obs`.
    let mut alive: Vec<usize> = (0..count).collect();
    let mut returns = vec![0.0f64; count];
    let (mut steps, mut terminated, mut discount) = (0u64, 0u64, 1.0f64);
    for _ in 0..config.horizon {
        let rows = alive.len();
        if rows == 0 {
            break;
        }
        let actions = policy.act(&obs, rng)?;
        if actions.len() != rows * ad {
            return Err(EvaluationError::PolicyOutput { rows, got: actions.len(), expected: rows * ad });
        }
        let out = model.step(&obs, &actions, rng)?;
        check_len("next_observations", rows, out.next_observations.len(), rows * od)?;
        check_len("rewards", rows, out.rewards.len(), rows)?;
        check_len("terminal_probs", rows, out.terminal_probs.len(), rows)?;
        steps += rows as u64;

        // Accumulate, draw termination, and compact the survivors' next states to the front.
        let mut next = out.next_observations;
        let mut kept = 0;
        for k in 0..rows {
            returns[alive[k]] += discount * out.rewards[k] as f64;
            if rng.random::<f32>() < out.terminal_probs[k] {
                terminated += 1;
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
        obs = next;
        discount *= config.gamma;
    }
    Ok(BatchResult { returns, steps, terminated })
}

/// Estimates the value `E[Σ_{t<H} γ^t r_t]` of `policy` by Monte Carlo rollouts in `model`.
///
/// Rollout `i` starts from a row of `start_states` (`m × observation_dim`) drawn uniformly; at
/// each step the policy acts for the live rollouts, the model samples `(s', r, P(terminal))`, the
/// reward is added with weight `γ^t`, and a Bernoulli draw ends the rollout. `on_progress` runs
/// after every batch; returning [`ControlFlow::Stop`] cancels. The interval is the Monte Carlo
/// t-interval of [`value_estimate_from_returns`] and ignores model error.
pub fn evaluate(
    model: &dyn TransitionModel,
    policy: &mut dyn Policy,
    start_states: &[f32],
    config: &RolloutConfig,
    on_progress: &mut dyn FnMut(&RolloutProgress) -> ControlFlow,
) -> Result<ValueEstimate, EvaluationError> {
    let started = Instant::now();
    config.validate()?;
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

    let mut rng = StdRng::seed_from_u64(config.seed);
    let mut returns = Vec::with_capacity(config.rollouts as usize);
    let mut moments = RunningMoments::default();
    let (mut steps, mut terminated) = (0u64, 0u64);
    while (returns.len() as u64) < config.rollouts {
        let count = (config.batch_size as u64).min(config.rollouts - returns.len() as u64) as usize;
        let batch = run_batch(model, policy, start_states, count, config, &mut rng)?;
        if let Some(i) = batch.returns.iter().position(|r| !r.is_finite()) {
            return Err(EvaluationError::NonFiniteReturn { rollout: (returns.len() + i) as u64 });
        }
        batch.returns.iter().for_each(|&r| moments.push(r));
        returns.extend_from_slice(&batch.returns);
        steps += batch.steps;
        terminated += batch.terminated;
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
    let n = returns.len() as f64;
    let info = EstimateInfo {
        horizon: config.horizon,
        gamma: config.gamma,
        confidence_level: config.confidence_level,
        source: IntervalSource::MonteCarlo,
        estimator: format!("model-based/{}", model.kind()),
        mean_episode_length: steps as f64 / n,
        termination_rate: terminated as f64 / n,
        wall_time_s: started.elapsed().as_secs_f64(),
    };
    value_estimate_from_returns(&returns, info)
}
