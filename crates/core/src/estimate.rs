use serde::{Deserialize, Serialize};

/// The unit a value is stated in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum ValueUnit {
    /// The discounted return `Σ_{t<H} γ^t r_t`.
    Return,
    /// The per-step normalised value `(1-γ) Σ_{t<H} γ^t r_t`.
    NormalizedPerStep,
}

/// What an interval accounts for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum IntervalSource {
    /// Monte Carlo noise of the rollouts only (the model is taken as exact).
    MonteCarlo,
    /// Monte Carlo noise plus the spread between bootstrap ensemble members (model uncertainty).
    MonteCarloAndEnsemble,
}

/// A two-sided confidence interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    /// Lower end.
    pub low: f64,
    /// Upper end.
    pub high: f64,
    /// Confidence level in (0, 1), e.g. 0.95.
    pub level: f64,
    /// What the interval accounts for.
    pub source: IntervalSource,
}

/// An estimate of a policy's value, with everything needed to read it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValueEstimate {
    /// Estimated value in return units `Σ_{t<H} γ^t r_t`.
    pub value: f64,
    /// Standard error of `value`.
    pub standard_error: f64,
    /// Confidence interval of `value`.
    pub interval: Interval,
    /// Horizon `H`.
    pub horizon: u32,
    /// Discount `γ`.
    pub gamma: f64,
    /// Name of the estimator, e.g. `"model-based/gaussian"`.
    pub estimator: String,
    /// Number of Monte Carlo rollouts.
    pub rollouts: u64,
    /// Mean number of steps before termination or the horizon.
    pub mean_episode_length: f64,
    /// Share of rollouts that terminated before the horizon.
    pub termination_rate: f64,
    /// Wall time of the evaluation in seconds.
    pub wall_time_s: f64,
}

impl ValueEstimate {
    /// Factor that turns a return into the per-step normalised unit: `1 - γ`, or `1/H` when
    /// `γ = 1` (the undiscounted per-step average).
    pub fn normalization_factor(&self) -> f64 {
        if self.gamma < 1.0 {
            1.0 - self.gamma
        } else {
            1.0 / self.horizon.max(1) as f64
        }
    }
}
