use serde::{Deserialize, Serialize};
use statrs::distribution::{Binomial, ContinuousCDF, DiscreteCDF, Normal, StudentsT};

use crate::Dataset;

/// Minimum, maximum, mean and (population) standard deviation of one column.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DimStats {
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
    /// Arithmetic mean.
    pub mean: f64,
    /// Population standard deviation.
    pub std: f64,
}

/// Summary of a scalar sample (rewards, returns, lengths).
pub type SummaryStats = DimStats;

/// Statistics of a stored dataset, computed once at upload.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetStats {
    /// Number of steps.
    pub steps: usize,
    /// Number of episodes.
    pub episodes: usize,
    /// Observation dimension.
    pub observation_dim: usize,
    /// Action dimension.
    pub action_dim: usize,
    /// Per-dimension statistics of the observations.
    pub observation: Vec<DimStats>,
    /// Per-dimension statistics of the actions.
    pub action: Vec<DimStats>,
    /// Per-dimension statistics of the next observations.
    pub next_observation: Vec<DimStats>,
    /// Statistics of the per-step rewards.
    pub reward: SummaryStats,
    /// Statistics of the undiscounted episode returns.
    pub episode_return: SummaryStats,
    /// Statistics of the episode lengths.
    pub episode_length: SummaryStats,
    /// Episodes that ended with `terminal`.
    pub terminal_episodes: usize,
    /// Episodes that ended with `truncated`.
    pub truncated_episodes: usize,
    /// Whether every step carries `behavior_log_prob`.
    pub has_behavior_log_probs: bool,
}

/// Welford's running mean and variance, with min and max.
#[derive(Debug, Clone, Copy, Default)]
pub struct RunningMoments {
    n: u64,
    mean: f64,
    m2: f64,
    min: f64,
    max: f64,
}

impl RunningMoments {
    /// Adds one value.
    pub fn push(&mut self, x: f64) {
        if self.n == 0 {
            self.min = x;
            self.max = x;
        } else {
            self.min = self.min.min(x);
            self.max = self.max.max(x);
        }
        self.n += 1;
        let delta = x - self.mean;
        self.mean += delta / self.n as f64;
        self.m2 += delta * (x - self.mean);
    }

    /// Number of values pushed.
    pub fn count(&self) -> u64 {
        self.n
    }

    /// Mean of the values (0 when empty).
    pub fn mean(&self) -> f64 {
        self.mean
    }

    /// Unbiased sample variance (0 with fewer than two values).
    pub fn sample_variance(&self) -> f64 {
        if self.n < 2 {
            0.0
        } else {
            self.m2 / (self.n - 1) as f64
        }
    }

    /// Standard error of the mean (0 with fewer than two values).
    pub fn standard_error(&self) -> f64 {
        if self.n < 2 {
            0.0
        } else {
            (self.sample_variance() / self.n as f64).sqrt()
        }
    }

    /// Min, max, mean and population standard deviation.
    pub fn summary(&self) -> DimStats {
        let var = if self.n == 0 { 0.0 } else { self.m2 / self.n as f64 };
        DimStats { min: self.min, max: self.max, mean: self.mean, std: var.sqrt() }
    }
}

fn column_stats(values: &[f32], dim: usize) -> Vec<DimStats> {
    let mut acc = vec![RunningMoments::default(); dim];
    for row in values.chunks_exact(dim) {
        for (m, &v) in acc.iter_mut().zip(row) {
            m.push(v as f64);
        }
    }
    acc.iter().map(RunningMoments::summary).collect()
}

impl DatasetStats {
    /// Computes the statistics of `dataset`.
    pub fn compute(dataset: &Dataset) -> Self {
        let mut reward = RunningMoments::default();
        for &r in &dataset.rewards {
            reward.push(r as f64);
        }
        let mut returns = RunningMoments::default();
        let mut lengths = RunningMoments::default();
        let (mut terminal_episodes, mut truncated_episodes) = (0, 0);
        for e in 0..dataset.episode_count() {
            let range = dataset.episode_range(e);
            lengths.push(range.len() as f64);
            returns.push(dataset.rewards[range.clone()].iter().map(|&r| r as f64).sum());
            match dataset.episode_end(e) {
                Some(crate::EpisodeEnd::Terminal) => terminal_episodes += 1,
                Some(crate::EpisodeEnd::Truncated) => truncated_episodes += 1,
                None => {}
            }
        }
        DatasetStats {
            steps: dataset.len(),
            episodes: dataset.episode_count(),
            observation_dim: dataset.observation_dim,
            action_dim: dataset.action_dim,
            observation: column_stats(&dataset.observations, dataset.observation_dim),
            action: column_stats(&dataset.actions, dataset.action_dim),
            next_observation: column_stats(&dataset.next_observations, dataset.observation_dim),
            reward: reward.summary(),
            episode_return: returns.summary(),
            episode_length: lengths.summary(),
            terminal_episodes,
            truncated_episodes,
            has_behavior_log_probs: dataset.behavior_log_probs.is_some(),
        }
    }
}

/// Quantile `Φ⁻¹(p)` of the standard normal distribution.
pub fn normal_quantile(p: f64) -> f64 {
    Normal::standard().inverse_cdf(p)
}

/// Quantile of Student's t distribution with `df` degrees of freedom (normal when `df` is infinite).
pub fn student_t_quantile(p: f64, df: f64) -> f64 {
    if !df.is_finite() {
        return normal_quantile(p);
    }
    StudentsT::new(0.0, 1.0, df).map(|t| t.inverse_cdf(p)).unwrap_or_else(|_| normal_quantile(p))
}

/// The critical value `c` of a bias-aware interval `estimate ± c · se` (Armstrong & Kolesár,
/// "Simple and honest confidence intervals in nonparametric regression", 2020): the `c` with
/// `P(|T + ratio| ≤ c) = level` for `T` Student's t on `df` degrees of freedom (normal when `df` is
/// infinite), where `ratio = B / se` bounds the estimate's bias in standard errors. It is the
/// `(1 + level)/2` quantile at `ratio` 0 and tends to `ratio` plus the one-sided `level` quantile
/// as `ratio` grows: shorter than adding the bias bound to the plain interval, whose coverage at
/// the largest bias is `(1 + level)/2` instead of `level`.
pub fn bias_aware_critical_value(level: f64, df: f64, ratio: f64) -> f64 {
    let ratio = ratio.abs();
    let plain = student_t_quantile((1.0 + level) / 2.0, df);
    let t = StudentsT::new(0.0, 1.0, df).ok().filter(|_| df.is_finite());
    let normal = Normal::standard();
    let cdf = |x: f64| t.as_ref().map_or_else(|| normal.cdf(x), |t| t.cdf(x));
    // P(|T + r| ≤ c) grows with c; it is below `level` at the plain quantile (for r > 0) and at
    // least `level` at r + the plain quantile, so bisection between the two finds c.
    let covered = |c: f64| cdf(c - ratio) - cdf(-c - ratio);
    let (mut low, mut high) = (plain, ratio + plain);
    for _ in 0..100 {
        let mid = 0.5 * (low + high);
        if covered(mid) < level {
            low = mid;
        } else {
            high = mid;
        }
    }
    high
}

/// `P(B ≤ k)` for `B ~ Binomial(n, p)`, `p` in [0, 1].
pub fn binomial_cdf(k: u64, n: u64, p: f64) -> f64 {
    Binomial::new(p, n).map_or(f64::NAN, |b| b.cdf(k))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_tables() {
        assert!((normal_quantile(0.975) - 1.959964).abs() < 1e-5);
        // t_{0.975, 9} = 2.262157 (standard table value).
        assert!((student_t_quantile(0.975, 9.0) - 2.262157).abs() < 1e-5);
        assert!((student_t_quantile(0.95, 1.0) - 6.313752).abs() < 1e-5);
        // Binomial(4, ½): P(B ≤ 1) = (1 + 4)/16.
        assert!((binomial_cdf(1, 4, 0.5) - 5.0 / 16.0).abs() < 1e-12);
        assert_eq!(binomial_cdf(4, 4, 0.3), 1.0);
    }

    #[test]
    fn bias_aware_critical_values_match_their_definition() {
        // No bias: the plain two-sided quantile.
        assert!((bias_aware_critical_value(0.95, f64::INFINITY, 0.0) - 1.959964).abs() < 1e-5);
        assert!((bias_aware_critical_value(0.95, 4.0, 0.0) - student_t_quantile(0.975, 4.0)).abs() < 1e-9);
        // Armstrong & Kolesár's table: cv_0.05(1) = 2.65; the closed form Φ(c − 1) − Φ(−c − 1) = 0.95.
        let c = bias_aware_critical_value(0.95, f64::INFINITY, 1.0);
        let phi = |x: f64| Normal::standard().cdf(x);
        assert!((phi(c - 1.0) - phi(-c - 1.0) - 0.95).abs() < 1e-9 && (c - 2.6461).abs() < 1e-3, "{c}");
        // Large bias: the bound plus the one-sided quantile, whichever side the bias is on (up to
        // the far tail's P(T < −2 · 10 − 2.1) ≈ 2e-5 on 4 degrees of freedom).
        let far = bias_aware_critical_value(0.95, 4.0, -10.0);
        assert!((far - (10.0 + student_t_quantile(0.95, 4.0))).abs() < 1e-3, "{far}");
        // Always shorter than adding the bound to the plain interval, and never below it.
        for ratio in [0.1, 0.5, 1.0, 2.0, 5.0] {
            let c = bias_aware_critical_value(0.95, 9.0, ratio);
            let plain = student_t_quantile(0.975, 9.0);
            assert!(c > plain.max(ratio) && c < ratio + plain, "ratio {ratio}: {c}");
        }
    }

    #[test]
    fn running_moments_match_direct_formulas() {
        let xs = [1.0, 2.0, 4.0, 7.0];
        let mut m = RunningMoments::default();
        xs.iter().for_each(|&x| m.push(x));
        assert_eq!(m.mean(), 3.5);
        // Σ(x-3.5)² = 6.25+2.25+0.25+12.25 = 21 → sample variance 7.
        assert!((m.sample_variance() - 7.0).abs() < 1e-12);
        assert!((m.standard_error() - (7.0f64 / 4.0).sqrt()).abs() < 1e-12);
        let s = m.summary();
        assert_eq!((s.min, s.max), (1.0, 7.0));
    }

    #[test]
    fn dataset_stats_count_episodes() {
        let d = crate::dataset::tests::two_episodes();
        let s = DatasetStats::compute(&d);
        assert_eq!((s.steps, s.episodes, s.terminal_episodes, s.truncated_episodes), (4, 2, 1, 1));
        assert_eq!(s.episode_return.min, 4.0);
        assert_eq!(s.episode_return.max, 6.0);
        assert_eq!(s.observation[0].max, 10.0);
    }
}
