//! Model error in a model-based interval, measured on the data: the behaviour policy is the one
//! policy whose value the logged episodes show, so the gap between its value in the model and its
//! logged returns, on episodes the model never trained on and at the estimate's own horizon and
//! discount ([`crate::behavior_value_check`]), is model error a user can see. [`add_model_error`]
//! turns the largest such gap the check's interval allows into a bound on the estimate's bias and
//! replaces the estimate's interval by the bias-aware one (Armstrong & Kolesár 2020): the
//! shortest interval centred on the estimate that covers at the level for any bias within the
//! bound.
//!
//! What it assumes: the target's model error is no larger than the behaviour policy's. Targets
//! that take actions the behaviour rarely takes see more (`docs/scoring.md` measures how much on
//! the development data), so the widened interval is a floor on the uncertainty, not a bound.

use ope_core::{bias_aware_critical_value, Interval, IntervalMethod, IntervalSource, ModelErrorBound, ValueEstimate};

use crate::{BehaviorValueCheck, EvaluationError};

/// Bounds `estimate`'s bias by `B = max(|low|, |high|)` of the behaviour check's difference
/// interval and makes its interval `value ± c · se`, with `c` the bias-aware critical value at
/// `B / se` on the `degrees_of_freedom` of the estimate's t-interval
/// ([`crate::interval_degrees_of_freedom`]); it records the bound and the interval before it.
/// If the target's model error is at most `B`, the interval covers with probability at least
/// `level` given the bound, so at least `2 · level − 1` in all (a union bound over the check's
/// interval and the estimate's; 90% at 95%). Its half-width lies between `max(B, t · se)` and
/// `B + t · se`, the plain interval widened by the bound on each side, which covers with
/// `(1 + level)/2` at a bias of `B`, more than asked.
///
/// Refuses a check at another horizon or discount than the estimate, or an estimate whose
/// interval already counts something other than rollout noise and an ensemble's spread.
pub fn add_model_error(
    estimate: &mut ValueEstimate,
    check: &BehaviorValueCheck,
    degrees_of_freedom: f64,
) -> Result<(), EvaluationError> {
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
    if degrees_of_freedom.is_nan() || degrees_of_freedom < 1.0 {
        return Err(invalid(format!(
            "the estimate's interval has {degrees_of_freedom} degrees of freedom, at least 1 needed"
        )));
    }
    let difference = &check.difference;
    let bound = difference.low.abs().max(difference.high.abs());
    let base = estimate.interval;
    let se = estimate.standard_error;
    // Without rollout noise the bias is all there is.
    let half_width = match se > 0.0 {
        true => se * bias_aware_critical_value(base.level, degrees_of_freedom, bound / se),
        false => bound,
    };
    estimate.interval = Interval {
        low: estimate.value - half_width,
        high: estimate.value + half_width,
        source,
        method: Some(IntervalMethod::BiasAware),
        ..base
    };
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
    fn the_interval_is_the_bias_aware_one_at_the_largest_gap_the_check_allows() {
        let mut e = estimate(IntervalSource::MonteCarlo);
        add_model_error(&mut e, &check(-3.0, 1.0), f64::INFINITY).unwrap();
        // se 1, bias bound 3: half-width c with Φ(c − 3) − Φ(−c − 3) = 0.95, about 3 + 1.645.
        let half = bias_aware_critical_value(0.95, f64::INFINITY, 3.0);
        assert!((half - 4.645).abs() < 1e-3, "{half}");
        assert_eq!((e.interval.low, e.interval.high), (10.0 - half, 10.0 + half));
        assert!(half < 3.0 + 1.96, "shorter than the plain interval widened by the bound");
        assert_eq!(e.interval.source, IntervalSource::MonteCarloAndBehaviorCheck);
        assert_eq!(e.interval.method, Some(IntervalMethod::BiasAware));
        let bound = e.model_error.unwrap();
        assert_eq!((bound.bound, bound.difference, bound.windows, bound.episodes), (3.0, -1.0, 30, 10));
        assert_eq!((bound.base_interval.low, bound.base_interval.high), (8.0, 12.0));
        assert_eq!(e.value, 10.0, "the estimate itself stays");

        // An ensemble's few degrees of freedom: Student's t in the critical value.
        let mut ensemble = estimate(IntervalSource::MonteCarloAndEnsemble);
        add_model_error(&mut ensemble, &check(0.5, 2.0), 4.0).unwrap();
        let half = bias_aware_critical_value(0.95, 4.0, 2.0);
        assert!((ensemble.interval.high - (10.0 + half)).abs() < 1e-12);
        assert_eq!(ensemble.interval.source, IntervalSource::MonteCarloEnsembleAndBehaviorCheck);

        // No rollout noise: the bound alone.
        let mut exact = ValueEstimate { standard_error: 0.0, ..estimate(IntervalSource::MonteCarlo) };
        add_model_error(&mut exact, &check(-1.0, 0.5), 99.0).unwrap();
        assert_eq!((exact.interval.low, exact.interval.high), (9.0, 11.0));
    }

    /// Five ensemble members, each the truth plus a bias `b` plus unit noise, and a behaviour
    /// check whose bound is exactly `|b|`: the worst case the bound allows. The bias-aware
    /// interval on K − 1 = 4 degrees of freedom covers at the nominal 95% (exactly so with a known
    /// standard error; the simulation shows the estimated one changes little), where the plain
    /// interval widened by the bound covers about 97.5%, and it is shorter. 2000 repetitions per
    /// bias: accepted within 3 binomial standard deviations, ±0.015.
    #[test]
    fn covers_at_the_level_when_the_bias_is_at_the_bound() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let (members, repetitions) = (5usize, 2000usize);
        let tolerance = 3.0 * (0.95f64 * 0.05 / repetitions as f64).sqrt();
        let t = ope_core::student_t_quantile(0.975, (members - 1) as f64);
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        for bias in [0.0, 0.5, 1.0, 3.0] {
            let (mut covered, mut width, mut widened_width) = (0usize, 0.0f64, 0.0f64);
            for _ in 0..repetitions {
                let values: Vec<f64> = (0..members)
                    .map(|_| {
                        let noise: f64 = StandardNormal.sample(&mut rng);
                        bias + noise
                    })
                    .collect();
                let mean = values.iter().sum::<f64>() / members as f64;
                let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (members - 1) as f64;
                let se = (var / members as f64).sqrt();
                let mut e = ValueEstimate {
                    value: mean,
                    standard_error: se,
                    interval: Interval {
                        low: mean - t * se,
                        high: mean + t * se,
                        ..estimate(IntervalSource::MonteCarloAndEnsemble).interval
                    },
                    ..estimate(IntervalSource::MonteCarloAndEnsemble)
                };
                add_model_error(&mut e, &check(-bias, bias), (members - 1) as f64).unwrap();
                covered += (e.interval.low <= 0.0 && 0.0 <= e.interval.high) as usize;
                width += e.interval.high - e.interval.low;
                widened_width += 2.0 * (t * se + bias);
            }
            let coverage = covered as f64 / repetitions as f64;
            assert!(
                (coverage - 0.95).abs() <= tolerance || (bias == 0.0 && coverage > 0.95),
                "bias {bias}: {coverage}"
            );
            assert!(width <= widened_width + 1e-9, "bias {bias}: {width} against {widened_width}");
            if bias > 0.0 {
                assert!(width < 0.97 * widened_width, "bias {bias}: {width} against {widened_width}");
            }
        }
    }

    #[test]
    fn a_check_at_another_setting_or_a_non_model_interval_is_refused() {
        let mut e = estimate(IntervalSource::MonteCarlo);
        let other = BehaviorValueCheck { gamma: 0.99, ..check(-1.0, 1.0) };
        assert!(matches!(add_model_error(&mut e, &other, 99.0), Err(EvaluationError::InvalidConfig { .. })));
        assert!(add_model_error(&mut e, &check(-1.0, 1.0), 0.0).is_err(), "a t-interval needs a degree of freedom");
        let mut is = estimate(IntervalSource::ImportanceSampling);
        assert!(add_model_error(&mut is, &check(-1.0, 1.0), 99.0).is_err());
        assert!(e.model_error.is_none() && is.model_error.is_none());
    }
}
