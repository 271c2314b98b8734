//! Model error in a model-based interval, measured on the data: the behaviour policy is the one
//! policy whose value the logged episodes show, so the gap between its value in the model and its
//! logged returns, on episodes the model never trained on and at the estimate's own horizon and
//! discount ([`crate::behavior_value_check`]), is model error a user can see. [`add_model_error`]
//! widens an estimate's interval by the largest such gap the check's interval allows.
//!
//! What it assumes: the target's model error is no larger than the behaviour policy's. Targets
//! that take actions the behaviour rarely takes see more (`docs/scoring.md` measures how much on
//! the development data), so the widened interval is a floor on the uncertainty, not a bound.

use ope_core::{Interval, IntervalSource, ModelErrorBound, ValueEstimate};

use crate::{BehaviorValueCheck, EvaluationError};

/// Widens `estimate`'s interval on each side by `B = max(|low|, |high|)` of the behaviour check's
/// difference interval, and records the bound and the interval before it. If the target's model
/// error is at most the behaviour policy's, the widened interval covers with probability at least
/// `2 · level − 1` (a union bound over the check's interval and the estimate's; 90% at 95%),
/// nearer `level` in practice since the two rarely fail together.
///
/// Refuses a check at another horizon or discount than the estimate, or an estimate whose
/// interval already counts something other than rollout noise and an ensemble's spread.
pub fn add_model_error(estimate: &mut ValueEstimate, check: &BehaviorValueCheck) -> Result<(), EvaluationError> {
    let invalid = |reason: String| EvaluationError::InvalidConfig { field: "model_error", reason };
    if check.horizon != estimate.horizon || check.gamma != estimate.gamma {
        return Err(invalid(format!(
            "the behaviour check is at H = {}, γ = {} and the estimate at H = {}, γ = {}",
            check.horizon, check.gamma, estimate.horizon, estimate.gamma
        )));
    }
    let source = match estimate.interval.source {
        IntervalSource::MonteCarlo => IntervalSource::MonteCarloAndBehaviorCheck,
        IntervalSource::MonteCarloAndEnsemble => IntervalSource::MonteCarloEnsembleAndBehaviorCheck,
        other => return Err(invalid(format!("a model-based interval takes model error, not one of {other:?}"))),
    };
    let difference = &check.difference;
    let bound = difference.low.abs().max(difference.high.abs());
    let base = estimate.interval;
    estimate.interval = Interval { low: base.low - bound, high: base.high + bound, source, ..base };
    estimate.model_error = Some(ModelErrorBound {
        bound,
        difference: difference.mean,
        difference_low: difference.low,
        difference_high: difference.high,
        windows: check.windows as u64,
        episodes: check.episodes as u64,
        base_interval: base,
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::MeanWithInterval;
    use ope_core::IntervalMethod;

    fn estimate(source: IntervalSource) -> ValueEstimate {
        ValueEstimate {
            value: 10.0,
            standard_error: 1.0,
            interval: Interval { low: 8.0, high: 12.0, level: 0.95, source, method: Some(IntervalMethod::StudentT) },
            horizon: 20,
            gamma: 1.0,
            estimator: "model-based/test".into(),
            rollouts: 100,
            mean_episode_length: 20.0,
            termination_rate: 0.0,
            wall_time_s: 0.0,
            importance: None,
            return_distribution: None,
            data_support: None,
            model_error: None,
        }
    }

    fn check(low: f64, high: f64) -> BehaviorValueCheck {
        let m = |mean: f64, low: f64, high: f64| MeanWithInterval { mean, standard_error: 1.0, low, high };
        BehaviorValueCheck {
            horizon: 20,
            gamma: 1.0,
            episodes: 10,
            windows: 30,
            logged: m(5.0, 4.0, 6.0),
            model: m(5.0 + (low + high) / 2.0, 4.0, 6.0),
            difference: m((low + high) / 2.0, low, high),
            relative_difference: None,
        }
    }

    #[test]
    fn the_interval_grows_by_the_largest_gap_the_check_allows() {
        let mut e = estimate(IntervalSource::MonteCarlo);
        add_model_error(&mut e, &check(-3.0, 1.0)).unwrap();
        assert_eq!((e.interval.low, e.interval.high), (5.0, 15.0));
        assert_eq!(e.interval.source, IntervalSource::MonteCarloAndBehaviorCheck);
        let bound = e.model_error.unwrap();
        assert_eq!((bound.bound, bound.difference, bound.windows, bound.episodes), (3.0, -1.0, 30, 10));
        assert_eq!((bound.base_interval.low, bound.base_interval.high), (8.0, 12.0));
        assert_eq!(e.value, 10.0, "the estimate itself stays");

        let mut ensemble = estimate(IntervalSource::MonteCarloAndEnsemble);
        add_model_error(&mut ensemble, &check(0.5, 2.0)).unwrap();
        assert_eq!((ensemble.interval.low, ensemble.interval.high), (6.0, 14.0));
        assert_eq!(ensemble.interval.source, IntervalSource::MonteCarloEnsembleAndBehaviorCheck);
    }

    #[test]
    fn a_check_at_another_setting_or_a_non_model_interval_is_refused() {
        let mut e = estimate(IntervalSource::MonteCarlo);
        let other = BehaviorValueCheck { gamma: 0.99, ..check(-1.0, 1.0) };
        assert!(matches!(add_model_error(&mut e, &other), Err(EvaluationError::InvalidConfig { .. })));
        let mut is = estimate(IntervalSource::ImportanceSampling);
        assert!(add_model_error(&mut is, &check(-1.0, 1.0)).is_err());
        assert!(e.model_error.is_none() && is.model_error.is_none());
    }
}
