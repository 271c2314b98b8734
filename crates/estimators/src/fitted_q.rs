//! The value estimate of fitted Q evaluation from the Q-function's values of the start states,
//! and its interval: a bootstrap over the start states, widened by the spread between the members
//! of a bootstrap ensemble of Q-functions when there is one.

use std::time::Instant;

use ope_core::seeding::{stream_rng, Stream};
use ope_core::{student_t_quantile, Interval, IntervalMethod, IntervalSource, RunningMoments, ValueEstimate};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::rollout::{check_horizon_and_gamma, check_level};
use crate::EvaluationError;

/// Settings of an FQE value estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FittedQConfig {
    /// Horizon `H` the Q-function was fitted for.
    pub horizon: u32,
    /// Discount `γ` it was fitted for.
    pub gamma: f64,
    /// Level of the two-sided interval, in (0, 1).
    pub confidence_level: f64,
    /// Bootstrap resamples of the start states, at least 100.
    pub bootstrap_resamples: usize,
    /// Seed of the resamples.
    pub seed: u64,
}

/// The FQE estimate `V̂ = (1/n) Σ_i V(s_{i,0}, H)` from `start_values[k][i]`, member `k`'s value
/// of start state `i` (one member for a single Q-function; every member scores the same states).
///
/// One member: the standard error is the standard deviation of the mean over
/// `bootstrap_resamples` resamples of the start states with replacement, and the interval the
/// bootstrap percentile interval (`INTERVAL_SOURCE_FQE_START_STATES`: which start states were
/// drawn, with the Q-function taken as exact). `K ≥ 2` members: the estimate is the mean of the
/// member means `m_k`, `se² = B (1 + 1/K) + se_s²` with `B` their sample variance (the fitting
/// noise of Q, as in the model-based ensembles) and `se_s` the start-state bootstrap standard error
/// of the averaged values, and the interval `V̂ ± t_{K−1} se`
/// (`INTERVAL_SOURCE_FQE_START_STATES_AND_ENSEMBLE`). Neither counts the bias of the fitted Q.
pub fn fitted_q_estimate(start_values: &[Vec<f64>], config: &FittedQConfig) -> Result<ValueEstimate, EvaluationError> {
    let started = Instant::now();
    check_horizon_and_gamma(config.horizon, config.gamma)?;
    check_level(config.confidence_level)?;
    if config.bootstrap_resamples < 100 {
        return Err(EvaluationError::InvalidConfig {
            field: "bootstrap_resamples",
            reason: format!("must be at least 100 (got {})", config.bootstrap_resamples),
        });
    }
    let k = start_values.len();
    let n = start_values.first().map_or(0, Vec::len);
    if k == 0 || n < 2 || start_values.iter().any(|v| v.len() != n) {
        return Err(EvaluationError::InvalidConfig {
            field: "start_states",
            reason: format!("at least 2 start states valued by every member are needed (got {n})"),
        });
    }
    if start_values.iter().flatten().any(|v| !v.is_finite()) {
        return Err(EvaluationError::NonFiniteReturn { rollout: 0 });
    }
    // Values averaged over the members, per start state.
    let averaged: Vec<f64> = (0..n).map(|i| start_values.iter().map(|m| m[i]).sum::<f64>() / k as f64).collect();
    let value = averaged.iter().sum::<f64>() / n as f64;

    let mut rng = stream_rng(config.seed, Stream::Bootstrap, 0);
    let mut means: Vec<f64> = (0..config.bootstrap_resamples)
        .map(|_| (0..n).map(|_| averaged[rng.random_range(0..n)]).sum::<f64>() / n as f64)
        .collect();
    let mut moments = RunningMoments::default();
    means.iter().for_each(|&m| moments.push(m));
    let start_se = moments.sample_variance().sqrt();
    let level = config.confidence_level;

    let (standard_error, low, high, source, method) = if k == 1 {
        means.sort_by(f64::total_cmp);
        let quantile = |p: f64| means[((p * (means.len() - 1) as f64).round() as usize).min(means.len() - 1)];
        let (low, high) = (quantile((1.0 - level) / 2.0), quantile((1.0 + level) / 2.0));
        (start_se, low, high, IntervalSource::StartStates, IntervalMethod::BootstrapPercentile)
    } else {
        let mut members = RunningMoments::default();
        start_values.iter().for_each(|m| members.push(m.iter().sum::<f64>() / n as f64));
        let se = (members.sample_variance() * (1.0 + 1.0 / k as f64) + start_se * start_se).sqrt();
        let half = student_t_quantile((1.0 + level) / 2.0, (k - 1) as f64) * se;
        (se, value - half, value + half, IntervalSource::StartStatesAndEnsemble, IntervalMethod::StudentT)
    };
    Ok(ValueEstimate {
        value,
        standard_error,
        interval: Interval { low, high, level, source, method: Some(method) },
        horizon: config.horizon,
        gamma: config.gamma,
        estimator: if k == 1 { "fqe".to_string() } else { format!("fqe-ensemble-{k}") },
        rollouts: n as u64,
        // FQE rolls nothing out.
        mean_episode_length: 0.0,
        termination_rate: 0.0,
        wall_time_s: started.elapsed().as_secs_f64(),
        importance: None,
        return_distribution: None,
        data_support: None,
        model_error: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> FittedQConfig {
        FittedQConfig { horizon: 10, gamma: 1.0, confidence_level: 0.95, bootstrap_resamples: 4000, seed: 3 }
    }

    #[test]
    fn one_member_gives_the_mean_and_a_bootstrap_interval() {
        let values: Vec<f64> = (0..400).map(|i| (i % 20) as f64).collect();
        let e = fitted_q_estimate(std::slice::from_ref(&values), &config()).unwrap();
        assert!((e.value - 9.5).abs() < 1e-12);
        // The bootstrap standard error of a mean tends to sd/√n (population sd of 0..19: 5.77).
        let plain = 5.766_281 / 20.0;
        assert!((e.standard_error / plain - 1.0).abs() < 0.1, "{} vs {plain}", e.standard_error);
        assert!(e.interval.low < 9.5 && e.interval.high > 9.5);
        let width = e.interval.high - e.interval.low;
        assert!((width / (2.0 * 1.96 * plain) - 1.0).abs() < 0.15, "{width}");
        assert_eq!((e.interval.source, e.rollouts), (IntervalSource::StartStates, 400));
    }

    #[test]
    fn members_widen_the_interval_by_their_spread() {
        let base: Vec<f64> = (0..100).map(|i| (i % 10) as f64 * 0.01).collect();
        let members: Vec<Vec<f64>> = [-1.0, 0.0, 1.0].iter().map(|d| base.iter().map(|v| v + d).collect()).collect();
        let e = fitted_q_estimate(&members, &config()).unwrap();
        assert!((e.value - 0.045).abs() < 1e-12);
        // Member means −0.955, 0.045, 1.045: variance 1, so se ≈ √(4/3) (the start-state part is tiny).
        assert!((e.standard_error - (4.0f64 / 3.0).sqrt()).abs() < 1e-3, "{}", e.standard_error);
        assert_eq!(
            (e.interval.source, e.estimator.as_str()),
            (IntervalSource::StartStatesAndEnsemble, "fqe-ensemble-3")
        );
        assert!(fitted_q_estimate(&[vec![1.0]], &config()).is_err());
        assert!(fitted_q_estimate(&[vec![1.0, 2.0], vec![1.0]], &config()).is_err());
    }
}
