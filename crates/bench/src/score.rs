//! Scoring a set of estimates against true values, as `docs/scoring.md#metrics` defines it.

use serde::{Deserialize, Serialize};

use crate::BenchError;

/// The scores of one estimator on one task and setting. `R = max V − min V` over all the task's
/// targets, the ones the estimator could not evaluate included, so that every estimator of a task
/// is normalised alike.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// Targets scored.
    pub n: usize,
    /// `R`, the spread of the true values.
    pub value_range: f64,
    /// Mean of `|V̂ − V|`, in the setting's unit.
    pub abs_error_mean: f64,
    /// Median of `|V̂ − V|`.
    pub abs_error_median: f64,
    /// Normalised absolute error (README): mean of `|V̂ − V| / R`.
    pub nae_mean: f64,
    /// Median of `|V̂ − V| / R`.
    pub nae_median: f64,
    /// Deep OPE's absolute error: mean `|p − g|` with `p = min((V̂ − min V)/R, 2)` clipped at the top.
    pub nae_clipped_mean: f64,
    /// Spearman rank correlation of `V̂` and `V` (average ranks for ties); `None` when either is constant.
    pub spearman: Option<f64>,
    /// `(max V − V_k)/R` for `k = argmax V̂`.
    pub regret_at_1: f64,
    /// `1 − max g` over the 5 targets with the highest estimates.
    pub regret_at_5: f64,
    /// Share of targets whose true value lies in the interval.
    pub coverage: f64,
    /// Mean interval width over `R`.
    pub mean_normalised_width: f64,
}

/// The median of `xs` (mean of the middle two for an even count); NaN when empty.
pub fn median(xs: &[f64]) -> f64 {
    let mut v: Vec<f64> = xs.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

/// Ranks from 1, ties sharing the average of their ranks.
fn average_ranks(xs: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..xs.len()).collect();
    order.sort_by(|&a, &b| xs[a].total_cmp(&xs[b]));
    let mut ranks = vec![0.0; xs.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && xs[order[j + 1]] == xs[order[i]] {
            j += 1;
        }
        let rank = (i + j) as f64 / 2.0 + 1.0;
        for &k in &order[i..=j] {
            ranks[k] = rank;
        }
        i = j + 1;
    }
    ranks
}

/// Spearman's ρ: the Pearson correlation of average ranks; `None` when either side is constant.
pub fn spearman(a: &[f64], b: &[f64]) -> Option<f64> {
    let (ra, rb) = (average_ranks(a), average_ranks(b));
    let n = ra.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = ra.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = rb.iter().map(|y| (y - mb).powi(2)).sum();
    (va > 0.0 && vb > 0.0).then(|| (cov / (va * vb).sqrt()).clamp(-1.0, 1.0))
}

/// `1 − max g_i` over the `k` targets with the highest estimates (ties broken by order).
fn regret_at(k: usize, g: &[f64], estimates: &[f64]) -> f64 {
    let mut order: Vec<usize> = (0..estimates.len()).collect();
    order.sort_by(|&a, &b| estimates[b].total_cmp(&estimates[a]));
    1.0 - order.iter().take(k).map(|&i| g[i]).fold(f64::NEG_INFINITY, f64::max)
}

/// Scores `estimates` (with intervals `(low, high)`) against `truth`, all in the same unit;
/// `unscored_truth` holds the true values of the task's other targets, which only widen `R`.
pub fn score(
    truth: &[f64],
    estimates: &[f64],
    intervals: &[(f64, f64)],
    unscored_truth: &[f64],
) -> Result<Metrics, BenchError> {
    let n = truth.len();
    if n < 2 || estimates.len() != n || intervals.len() != n {
        return Err(BenchError::Score(format!(
            "{n} true values, {} estimates, {} intervals",
            estimates.len(),
            intervals.len()
        )));
    }
    let all = truth.iter().chain(unscored_truth).chain(estimates).chain(intervals.iter().flat_map(|(l, h)| [l, h]));
    if all.clone().any(|x| !x.is_finite()) {
        return Err(BenchError::Score("a value, estimate or interval is not finite".into()));
    }
    let every_truth = || truth.iter().chain(unscored_truth).copied();
    let worst = every_truth().fold(f64::INFINITY, f64::min);
    let best = every_truth().fold(f64::NEG_INFINITY, f64::max);
    let range = best - worst;
    if range <= 0.0 {
        return Err(BenchError::Score("all true values are equal: nothing to normalise by".into()));
    }
    let abs: Vec<f64> = truth.iter().zip(estimates).map(|(v, e)| (e - v).abs()).collect();
    let nae: Vec<f64> = abs.iter().map(|a| a / range).collect();
    let g: Vec<f64> = truth.iter().map(|v| (v - worst) / range).collect();
    let p: Vec<f64> = estimates.iter().map(|e| ((e - worst) / range).min(2.0)).collect();
    let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len() as f64;
    let covered = truth.iter().zip(intervals).filter(|&(&v, &(l, h))| l <= v && v <= h).count();
    let widths: Vec<f64> = intervals.iter().map(|(l, h)| (h - l) / range).collect();
    Ok(Metrics {
        n,
        value_range: range,
        abs_error_mean: mean(&abs),
        abs_error_median: median(&abs),
        nae_mean: mean(&nae),
        nae_median: median(&nae),
        nae_clipped_mean: mean(&g.iter().zip(&p).map(|(g, p)| (p - g).abs()).collect::<Vec<_>>()),
        spearman: spearman(truth, estimates),
        regret_at_1: regret_at(1, &g, estimates),
        regret_at_5: regret_at(5, &g, estimates),
        coverage: covered as f64 / n as f64,
        mean_normalised_width: mean(&widths),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ties_get_average_ranks() {
        assert_eq!(average_ranks(&[3.0, 1.0, 3.0, 2.0]), [3.5, 1.0, 3.5, 2.0]);
        // Ranks [1, 2.5, 2.5] against [1, 2, 3]: ρ = 1.5 / √(2 · 1.5) = √3 / 2.
        let rho = spearman(&[1.0, 2.0, 2.0], &[1.0, 2.0, 3.0]).unwrap();
        assert!((rho - 3f64.sqrt() / 2.0).abs() < 1e-12);
        assert_eq!(spearman(&[1.0, 2.0, 3.0], &[5.0, 5.0, 5.0]), None);
    }

    #[test]
    fn scores_by_the_protocol() {
        let truth = [0.0, 5.0, 10.0];
        let estimates = [1.0, 12.0, 7.0];
        let intervals = [(0.5, 1.5), (4.0, 14.0), (6.0, 11.0)];
        let m = score(&truth, &estimates, &intervals, &[]).unwrap();
        assert_eq!(m.value_range, 10.0);
        assert!((m.abs_error_mean - 11.0 / 3.0).abs() < 1e-12);
        assert_eq!(m.abs_error_median, 3.0);
        assert!((m.nae_mean - 11.0 / 30.0).abs() < 1e-12);
        assert!((m.nae_median - 0.3).abs() < 1e-12);
        // p = [0.1, 1.2, 0.7] (no clip), g = [0, 0.5, 1]
        assert!((m.nae_clipped_mean - (0.1 + 0.7 + 0.3) / 3.0).abs() < 1e-12);
        assert!((m.spearman.unwrap() - 0.5).abs() < 1e-12);
        // argmax V̂ is the middle policy: regret (10 − 5)/10; its top 5 include the best.
        assert!((m.regret_at_1 - 0.5).abs() < 1e-12);
        assert_eq!(m.regret_at_5, 0.0);
        assert!((m.coverage - 2.0 / 3.0).abs() < 1e-12);
        assert!((m.mean_normalised_width - (0.1 + 1.0 + 0.5) / 3.0).abs() < 1e-12);
    }

    #[test]
    fn clips_wild_estimates_at_two() {
        let m = score(&[0.0, 1.0], &[0.0, 100.0], &[(0.0, 0.0), (0.0, 0.0)], &[]).unwrap();
        assert_eq!(m.nae_clipped_mean, 0.5);
        assert_eq!(m.nae_mean, 99.0 / 2.0);
    }

    #[test]
    fn targets_left_unscored_still_set_the_range() {
        // The third target (true value 20) was not evaluated: R is 20, not 10.
        let m = score(&[0.0, 10.0], &[2.0, 10.0], &[(0.0, 3.0), (9.0, 11.0)], &[20.0]).unwrap();
        assert_eq!((m.n, m.value_range), (2, 20.0));
        assert!((m.nae_mean - 0.05).abs() < 1e-12);
        // g = [0, 0.5]; the best scored target is half the range short of the best target.
        assert!((m.regret_at_1 - 0.5).abs() < 1e-12);
        assert!((m.mean_normalised_width - (0.15 + 0.1) / 2.0).abs() < 1e-12);
    }

    #[test]
    fn rejects_what_cannot_be_scored() {
        assert!(score(&[1.0, 1.0], &[0.0, 2.0], &[(0.0, 1.0); 2], &[]).is_err());
        assert!(score(&[0.0, 1.0], &[f64::NAN, 2.0], &[(0.0, 1.0); 2], &[]).is_err());
        assert!(score(&[0.0, 1.0], &[0.0, 2.0], &[(0.0, 1.0); 2], &[f64::NAN]).is_err());
        assert!(score(&[0.0], &[0.0], &[(0.0, 1.0)], &[5.0]).is_err());
    }

    #[test]
    fn medians() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&[]).is_nan());
    }
}
