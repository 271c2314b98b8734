//! The distribution of the per-rollout return beyond its mean: quantiles with distribution-free
//! order-statistic intervals, and the lower-tail conditional value at risk with a t-interval.

use ope_core::{
    binomial_cdf, student_t_quantile, Interval, IntervalMethod, IntervalSource, ReturnCvar, ReturnDistribution,
    ReturnQuantile,
};

use crate::EvaluationError;

/// The most quantile levels, and the most CVaR levels, one evaluation computes.
pub const MAX_RETURN_LEVELS: usize = 16;

fn invalid(field: &'static str, reason: String) -> EvaluationError {
    EvaluationError::InvalidConfig { field, reason }
}

/// Checks requested quantile and CVaR levels for `rollouts` returns at `confidence_level`: each in
/// (0, 1), at most [`MAX_RETURN_LEVELS`] of each, every quantile far enough from 0 and 1 that its
/// order-statistic interval exists (`p^n` and `(1 − p)^n` at most `(1 − level)/2`), and every CVaR
/// tail holding at least two returns (`α n ≥ 2`).
pub fn check_return_levels(
    quantile_levels: &[f64],
    cvar_levels: &[f64],
    rollouts: u64,
    confidence_level: f64,
) -> Result<(), EvaluationError> {
    for (field, levels) in [("return_quantile_levels", quantile_levels), ("cvar_levels", cvar_levels)] {
        if levels.len() > MAX_RETURN_LEVELS {
            return Err(invalid(
                field,
                format!("has {} levels; at most {MAX_RETURN_LEVELS} are allowed", levels.len()),
            ));
        }
        if let Some((i, p)) = levels.iter().enumerate().find(|(_, p)| !(**p > 0.0 && **p < 1.0)) {
            return Err(invalid(field, format!("[{i}] = {p} is not in (0, 1)")));
        }
    }
    let tail = (1.0 - confidence_level) / 2.0;
    for (i, &p) in quantile_levels.iter().enumerate() {
        let needed = (tail.ln() / p.max(1.0 - p).ln()).ceil();
        if (rollouts as f64) < needed {
            return Err(invalid(
                "return_quantile_levels",
                format!(
                    "[{i}] = {p} needs at least {needed} rollouts for a distribution-free {}% interval (got {rollouts})",
                    confidence_level * 100.0
                ),
            ));
        }
    }
    for (i, &alpha) in cvar_levels.iter().enumerate() {
        if alpha * (rollouts as f64) < 2.0 {
            return Err(invalid(
                "cvar_levels",
                format!("[{i}] = {alpha} leaves fewer than 2 of the {rollouts} rollouts in the tail it averages"),
            ));
        }
    }
    Ok(())
}

/// The 1-based ranks `(l, u)` of the order statistics `X_(l) ≤ q_p ≤ X_(u)` that cover the
/// `p`-quantile of a continuous distribution with probability at least `level`: with
/// `B ~ Binomial(n, p)` the number of draws below `q_p`, the coverage is `P(l ≤ B < u)`, so `l − 1`
/// is the largest `k` with `P(B ≤ k) ≤ (1 − level)/2` and `u − 1` the smallest with
/// `P(B ≤ k) ≥ (1 + level)/2`. `None` when `n` is too small for either.
pub fn order_statistic_ranks(n: u64, p: f64, level: f64) -> Option<(u64, u64)> {
    let tail = (1.0 - level) / 2.0;
    let cdf = |k: u64| binomial_cdf(k, n, p);
    // The smallest k in [lo, hi] with pred(k), by bisection over the monotone CDF.
    let first = |pred: &dyn Fn(u64) -> bool, mut lo: u64, mut hi: u64| {
        while lo < hi {
            let mid = lo + (hi - lo) / 2;
            if pred(mid) {
                hi = mid;
            } else {
                lo = mid + 1;
            }
        }
        lo
    };
    if cdf(0) > tail || cdf(n - 1) < 1.0 - tail {
        return None;
    }
    // First k with P(B ≤ k) > tail, minus one, is l − 1; so l is that k.
    let lower = first(&|k| cdf(k) > tail, 0, n);
    let upper = first(&|k| cdf(k) >= 1.0 - tail, 0, n - 1) + 1;
    Some((lower, upper))
}

/// Quantiles and CVaRs of `returns` at the given levels (already checked by
/// [`check_return_levels`]), with intervals at `confidence_level` that account for `source`.
///
/// - Quantile `p`: the `⌈p n⌉`-th smallest return, and the order-statistic interval of
///   [`order_statistic_ranks`].
/// - CVaR at `α`, the mean of the lowest `α` share: `ĉ = q̂ + (1/(n α)) Σ_i min(G_i − q̂, 0)`
///   (Rockafellar & Uryasev) with `q̂` the `α`-quantile, standard error
///   `sd(min(G − q̂, 0)) / (α √n)` (its influence function), and `ĉ ± t_{(1+level)/2, n−1} · se`.
pub fn return_distribution(
    returns: &[f64],
    quantile_levels: &[f64],
    cvar_levels: &[f64],
    confidence_level: f64,
    source: IntervalSource,
) -> Result<ReturnDistribution, EvaluationError> {
    let n = returns.len() as u64;
    check_return_levels(quantile_levels, cvar_levels, n, confidence_level)?;
    let mut sorted = returns.to_vec();
    sorted.sort_by(f64::total_cmp);
    // The ⌈p n⌉-th smallest; the product is nudged down so that p n exact in decimal stays exact.
    let rank = |p: f64| ((p * n as f64 - 1e-9).ceil() as usize).clamp(1, sorted.len());
    let interval = |low, high, method| Interval { low, high, level: confidence_level, source, method: Some(method) };
    let quantiles = quantile_levels
        .iter()
        .map(|&p| {
            let (l, u) = order_statistic_ranks(n, p, confidence_level).ok_or_else(|| {
                invalid("return_quantile_levels", format!("{p} has no order-statistic interval with {n} rollouts"))
            })?;
            Ok(ReturnQuantile {
                level: p,
                value: sorted[rank(p) - 1],
                interval: interval(sorted[l as usize - 1], sorted[u as usize - 1], IntervalMethod::OrderStatistics),
            })
        })
        .collect::<Result<Vec<_>, EvaluationError>>()?;
    let t = student_t_quantile((1.0 + confidence_level) / 2.0, (n - 1) as f64);
    let cvars = cvar_levels
        .iter()
        .map(|&alpha| {
            let q = sorted[rank(alpha) - 1];
            let shortfall: Vec<f64> = sorted.iter().map(|g| (g - q).min(0.0)).collect();
            let mean = shortfall.iter().sum::<f64>() / n as f64;
            let variance = shortfall.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            let value = q + mean / alpha;
            let standard_error = variance.sqrt() / (alpha * (n as f64).sqrt());
            ReturnCvar {
                level: alpha,
                value,
                standard_error,
                interval: interval(value - t * standard_error, value + t * standard_error, IntervalMethod::StudentT),
            }
        })
        .collect();
    Ok(ReturnDistribution { quantiles, cvars })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ope_core::normal_quantile;
    use rand::rngs::StdRng;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    const LEVEL: f64 = 0.95;

    /// The exact lower-tail CVaR of `N(μ, σ²)`: `μ − σ φ(z_α)/α`.
    fn gaussian_cvar(mu: f64, sigma: f64, alpha: f64) -> f64 {
        let z = normal_quantile(alpha);
        mu - sigma * (-0.5 * z * z).exp() / (2.0 * std::f64::consts::PI).sqrt() / alpha
    }

    #[test]
    fn hand_computed_small_sample() {
        // 1..=10: the 0.3-quantile is the 3rd smallest; CVaR at 0.3 is the mean of {1, 2, 3}.
        let returns: Vec<f64> = (1..=10).rev().map(f64::from).collect();
        let d = return_distribution(&returns, &[0.3], &[0.3], 0.5, IntervalSource::MonteCarlo).unwrap();
        assert_eq!(d.quantiles[0].value, 3.0);
        assert!((d.cvars[0].value - 2.0).abs() < 1e-12, "{:?}", d.cvars[0]);
        // min(G − 3, 0) = (−2, −1, 0, …): mean −0.3, sample variance (1.7² + 0.7² + 8 · 0.3²)/9.
        let se = ((2.89 + 0.49 + 8.0 * 0.09) / 9.0f64).sqrt() / (0.3 * 10f64.sqrt());
        assert!((d.cvars[0].standard_error - se).abs() < 1e-12);
        assert_eq!(d.cvars[0].interval.method, Some(IntervalMethod::StudentT));
        let q = d.quantiles[0].interval;
        assert!(q.low <= 3.0 && q.high >= 3.0 && q.method == Some(IntervalMethod::OrderStatistics), "{q:?}");
        assert_eq!(q.source, IntervalSource::MonteCarlo);
    }

    #[test]
    fn order_statistic_ranks_follow_the_binomial() {
        // n = 100, p = ½, 95%: P(B ≤ 39) = 0.0176 ≤ 0.025 < P(B ≤ 40) = 0.0284, so l = 40; P(B ≤ 59) =
        // 0.9716 < 0.975 ≤ P(B ≤ 60) = 0.9824, so u = 61. Coverage P(40 ≤ B ≤ 60) = 0.9648.
        assert_eq!(order_statistic_ranks(100, 0.5, LEVEL), Some((40, 61)));
        // The median of 5 draws: P(B = 0) = 1/32 > 0.025, so no 95% interval exists.
        assert_eq!(order_statistic_ranks(5, 0.5, LEVEL), None);
        assert_eq!(order_statistic_ranks(6, 0.5, LEVEL), Some((1, 6)));
    }

    #[test]
    fn levels_are_checked_and_named() {
        let field = |q: &[f64], c: &[f64], n| match check_return_levels(q, c, n, LEVEL) {
            Err(EvaluationError::InvalidConfig { field, reason }) => format!("{field}: {reason}"),
            other => panic!("{other:?}"),
        };
        assert!(field(&[0.5, 1.0], &[], 1000).starts_with("return_quantile_levels: [1] = 1"));
        assert!(field(&[], &[0.0], 1000).starts_with("cvar_levels: [0] = 0"));
        assert!(field(&[f64::NAN], &[], 1000).contains("not in (0, 1)"));
        assert!(field(&[0.5; 17], &[], 1000).contains("at most 16"));
        // 0.99^n ≤ 0.025 needs n ≥ 368.
        assert!(field(&[0.01], &[], 367).contains("at least 368 rollouts"));
        assert!(check_return_levels(&[0.01], &[], 368, LEVEL).is_ok());
        assert!(field(&[], &[0.01], 100).starts_with("cvar_levels: [0]"));
        assert!(check_return_levels(&[], &[0.02], 100, LEVEL).is_ok());
    }

    /// Coverage against `N(μ, σ²)`, whose quantiles and CVaRs are known. For `R` repetitions of an
    /// interval with coverage `c`, the covering count is Binomial(R, c) with standard deviation
    /// `√(R c (1 − c))`; we allow 3 of them below the nominal level (a false alarm rate of 0.13% for
    /// an exact interval). The order-statistic interval is conservative (coverage at least the level),
    /// so only the lower side is tested; the CVaR t-interval is asymptotic and must also not
    /// overcover beyond 3 standard deviations.
    #[test]
    fn intervals_cover_known_gaussian_quantiles_and_cvars() {
        let (mu, sigma, n, repetitions) = (-3.0, 2.0, 2000, 300usize);
        // CVaR tails of 200 and 500 returns: the normal approximation needs α n in the hundreds.
        let (quantile_levels, cvar_levels) = ([0.05, 0.5, 0.9], [0.1, 0.25]);
        let normal = Normal::new(mu, sigma).unwrap();
        let r = repetitions as f64;
        let sd = (r * LEVEL * (1.0 - LEVEL)).sqrt();
        let (low, high) = ((r * LEVEL - 3.0 * sd).ceil() as usize, (r * LEVEL + 3.0 * sd).floor() as usize);
        let mut covered_q = [0usize; 3];
        let mut covered_c = [0usize; 2];
        for seed in 0..repetitions as u64 {
            let mut rng = StdRng::seed_from_u64(seed);
            let returns: Vec<f64> = (0..n).map(|_| normal.sample(&mut rng)).collect();
            let d = return_distribution(&returns, &quantile_levels, &cvar_levels, LEVEL, IntervalSource::MonteCarlo)
                .unwrap();
            for (k, (q, &p)) in d.quantiles.iter().zip(&quantile_levels).enumerate() {
                let truth = mu + sigma * normal_quantile(p);
                covered_q[k] += usize::from(q.interval.low <= truth && truth <= q.interval.high);
            }
            for (k, (c, &alpha)) in d.cvars.iter().zip(&cvar_levels).enumerate() {
                let truth = gaussian_cvar(mu, sigma, alpha);
                covered_c[k] += usize::from(c.interval.low <= truth && truth <= c.interval.high);
            }
        }
        eprintln!("covered of {repetitions}: quantiles {covered_q:?}, CVaR {covered_c:?}; band [{low}, {high}]");
        for (p, c) in quantile_levels.iter().zip(covered_q) {
            assert!(c >= low, "quantile {p}: covered {c}/{repetitions} < {low}");
        }
        for (alpha, c) in cvar_levels.iter().zip(covered_c) {
            assert!((low..=high).contains(&c), "CVaR {alpha}: covered {c}/{repetitions} outside [{low}, {high}]");
        }
    }
}
