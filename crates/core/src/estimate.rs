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
    /// The sampling noise of the logged episodes under their importance weights (importance
    /// sampling): neither the bias of clipped weights nor errors in the propensities. Also the
    /// interval of the doubly robust estimator, with its Q-function held fixed.
    ImportanceSampling,
    /// Fitted Q evaluation: which start states were drawn (a bootstrap over them), with the
    /// Q-function taken as exact.
    StartStates,
    /// Fitted Q evaluation with a bootstrap ensemble of Q-functions: the start states plus the
    /// spread between the members (the fitting noise of Q).
    StartStatesAndEnsemble,
    /// Monte Carlo noise plus the model error the behaviour policy shows on the held-out episodes
    /// at the same horizon and discount ([`ModelErrorBound`]); not the further error of actions
    /// the behaviour rarely takes.
    MonteCarloAndBehaviorCheck,
    /// The same for a bootstrap ensemble: Monte Carlo noise, the members' spread and the
    /// behaviour policy's model error.
    MonteCarloEnsembleAndBehaviorCheck,
}

/// How an interval was constructed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum IntervalMethod {
    /// `estimate ± t_{(1+level)/2, df} · se`.
    StudentT,
    /// The empirical-Bernstein bound of Maurer & Pontil (2009), each side at `(1 − level)/2`:
    /// valid at any sample size for bounded terms, and wider than the t-interval.
    EmpiricalBernstein,
    /// The percentiles of a bootstrap distribution.
    BootstrapPercentile,
    /// Two order statistics of the sample chosen by the binomial distribution: distribution-free,
    /// with coverage at least the level for a continuous distribution.
    OrderStatistics,
    /// `estimate ± c · se` with `c` the bias-aware critical value at a bound on the bias
    /// ([`crate::bias_aware_critical_value`], Armstrong & Kolesár 2020): covers at the level for
    /// any bias within the bound.
    BiasAware,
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
    /// How it was constructed; `None` in results stored before intervals recorded it.
    #[serde(default)]
    pub method: Option<IntervalMethod>,
}

/// A quantile of the per-rollout return, with a distribution-free interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReturnQuantile {
    /// The level `p` in (0, 1).
    pub level: f64,
    /// The sample quantile: the `⌈p n⌉`-th smallest of the `n` returns.
    pub value: f64,
    /// The order-statistic interval of the true quantile.
    pub interval: Interval,
}

/// The conditional value at risk of the per-rollout return: the mean of its lowest `α` share.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ReturnCvar {
    /// The tail share `α` in (0, 1).
    pub level: f64,
    /// `CVaR_α = E[G | G ≤ q_α]`, estimated as `q̂_α + (1/(n α)) Σ_i min(G_i − q̂_α, 0)`.
    pub value: f64,
    /// Its asymptotic standard error.
    pub standard_error: f64,
    /// The t-interval `value ± t · standard_error`.
    pub interval: Interval,
}

/// What the per-rollout returns of a model-based evaluation say beyond their mean.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ReturnDistribution {
    /// The requested quantiles, in the order requested.
    pub quantiles: Vec<ReturnQuantile>,
    /// The requested CVaRs, in the order requested.
    pub cvars: Vec<ReturnCvar>,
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
    /// What an importance-sampling estimate adds; `None` for other estimators.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub importance: Option<ImportanceDiagnostics>,
    /// Quantiles and CVaRs of the per-rollout return, when a model-based evaluation asked for them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub return_distribution: Option<ReturnDistribution>,
    /// How far a model-based evaluation's rollouts left the states the data covers, when the model
    /// knows that box.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_support: Option<DataSupport>,
    /// The model error added to a model-based interval, when the evaluation asked for it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_error: Option<ModelErrorBound>,
}

/// The model error a model-based interval was widened by: the behaviour policy's value in the
/// model against its logged returns on the model's held-out episodes, at the estimate's horizon
/// and discount (windows of `H` steps, paired by start state, clustered by episode).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ModelErrorBound {
    /// `B`, added to each side of the interval: the largest `|model − logged|` inside the
    /// difference's interval.
    pub bound: f64,
    /// Mean model − logged difference of the behaviour policy.
    pub difference: f64,
    /// Its interval, at the estimate's level.
    pub difference_low: f64,
    /// Its interval's upper end.
    pub difference_high: f64,
    /// Windows compared.
    pub windows: u64,
    /// Held-out episodes they come from.
    pub episodes: u64,
    /// The interval before widening.
    pub base_interval: Interval,
}

/// How far model rollouts went from the logged states: a model is only as good as the data
/// near where it is used, and a target policy that drives its rollouts outside the logged states
/// is valued by extrapolation, whatever its interval says.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DataSupport {
    /// The box is each observation dimension's `[tail, 1 − tail]` quantile range of the logged
    /// states, the tails chosen so that at most 1% of the logged states are outside.
    pub tail: f64,
    /// Share of the logged states outside the box: what rollouts that behave like the data show.
    pub logged_outside: f64,
    /// Share of rollouts that sampled at least one next state outside the box.
    pub rollouts_leaving: f64,
    /// Share of sampled next states outside the box: far above `logged_outside`, the rollouts
    /// spend their time where the data is thin.
    pub transitions_outside: f64,
}

/// How the logging policy's propensities were estimated for a dataset that has none: a
/// censored linear-Gaussian policy fitted by maximum likelihood.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BehaviorFit {
    /// The fitted state-independent noise standard deviation per action dimension.
    pub noise_std: Vec<f64>,
    /// Logged action values at a detected action bound, scored by the tail probability.
    pub censored_actions: u64,
    /// The fitted log-likelihood per logged step.
    pub mean_log_likelihood: f64,
}

/// How far an importance-sampling estimate can be trusted: the weights' effective sample size,
/// how many weights were clipped, and a second, finite-sample interval.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImportanceDiagnostics {
    /// Kish effective sample size `(Σw)²/Σw²` of the weights at the last step `t = H − 1` (for
    /// trajectory-level weighting, of the trajectory weights), over the episodes present there.
    pub effective_sample_size: f64,
    /// The smallest per-step effective sample size over `t < H`.
    pub min_effective_sample_size: f64,
    /// The upper bound applied to every log-weight `Σ_{k≤t} log π(a_k|s_k)/μ(a_k|s_k)`.
    pub log_weight_clip: f64,
    /// Weights that exceeded the bound and were clipped to it.
    pub clipped_weights: u64,
    /// Weights computed: episode-steps for per-decision weighting, episodes for trajectory weights.
    pub weights: u64,
    /// Episodes that were truncated (not terminated) before the horizon: they leave the
    /// per-step normalisation from their last logged step on.
    pub truncated_before_horizon: u64,
    /// Whether the behaviour propensities `μ(a|s)` were logged with the data (rather than estimated).
    pub propensities_logged: bool,
    /// The empirical-Bernstein interval (Maurer & Pontil 2009) at the same level, valid for any
    /// sample size given bounded per-episode terms; usually much wider than the t-interval.
    pub bernstein_interval: Interval,
    /// The delta-method t-interval; `None` in results stored before it was recorded here, when
    /// the estimate's own interval was always this one.
    #[serde(default)]
    pub t_interval: Option<Interval>,
    /// How the propensities were estimated when the data had none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub behavior_fit: Option<BehaviorFit>,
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
