//! Weighted importance sampling over logged episodes: per-decision (PDWIS) and trajectory-level
//! (WIS) weights, log-weight clipping, effective sample sizes, a delta-method t-interval and an
//! empirical-Bernstein interval.
//!
//! With `ℓ_{i,k} = log π(a_{i,k}|s_{i,k}) − log μ(a_{i,k}|s_{i,k})` (the censored-Gaussian
//! log-densities of the executed actions, `docs/data-format.md`), the log-weight of episode `i` at
//! step `t` is `λ_{i,t} = Σ_{k≤t} ℓ_{i,k}` (per-decision) or `λ_i = Σ_{k<min(H, L_i)} ℓ_{i,k}`
//! (trajectory), clipped from above at `b`: `u_{i,t} = exp(min(λ_{i,t}, b))`. Both estimators are
//!
//! ```text
//! V̂ = Σ_{t<H} γ^t V̂_t,   V̂_t = Σ_{i∈P_t} u_{i,t} r_{i,t} / Σ_{i∈P_t} u_{i,t}
//! ```
//! where `P_t` holds the episodes still present at `t`: those with a logged step `t`, and those
//! that terminated before `t` (reward 0, weight frozen at their last step, since no further
//! decisions were taken). Episodes truncated before `H` leave `P_t` after their last step. Without
//! such truncation WIS is the classic `Σ_i u_i G_i / Σ_i u_i`.

use std::time::Instant;

use std::borrow::Cow;

use ope_core::{
    student_t_quantile, Dataset, EpisodeEnd, ImportanceDiagnostics, Interval, IntervalMethod, IntervalSource,
    MlpPolicy, ModelError, Policy, PolicyError, ValueEstimate,
};
use serde::{Deserialize, Serialize};

use crate::behavior::fit_behavior_policy;
use crate::rollout::{check_horizon_and_gamma, check_level};
use crate::EvaluationError;

/// Which importance weight multiplies the reward of step `t`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Weighting {
    /// Per-decision (PDWIS): the ratio of the actions up to and including `t`.
    PerDecision,
    /// Trajectory-level (WIS): the ratio of all the episode's actions before the horizon.
    Trajectory,
}

impl Weighting {
    /// The short name of the estimator: `pdwis` or `wis`.
    pub fn name(self) -> &'static str {
        match self {
            Weighting::PerDecision => "pdwis",
            Weighting::Trajectory => "wis",
        }
    }
}

/// Settings of an importance-sampling estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImportanceConfig {
    /// Per-decision or trajectory weights.
    pub weighting: Weighting,
    /// Horizon `H` ≥ 1.
    pub horizon: u32,
    /// Discount `γ` in (0, 1].
    pub gamma: f64,
    /// Level of the two-sided intervals, in (0, 1).
    pub confidence_level: f64,
    /// Upper bound `b` on every log-weight, in (0, [`ImportanceConfig::MAX_LOG_WEIGHT_CLIP`]];
    /// `None` takes [`default_log_weight_clip`].
    pub log_weight_clip: Option<f64>,
    /// Which interval the estimate carries: [`IntervalMethod::StudentT`] (the delta-method
    /// t-interval) or [`IntervalMethod::EmpiricalBernstein`]; the diagnostics carry both.
    pub interval_method: IntervalMethod,
}

impl ImportanceConfig {
    /// The largest accepted clip: `e^b` must stay a finite `f64`.
    pub const MAX_LOG_WEIGHT_CLIP: f64 = 700.0;

    /// Checks every field; the error names the first offending one.
    pub fn validate(&self) -> Result<(), EvaluationError> {
        let bad = |field, reason: String| Err(EvaluationError::InvalidConfig { field, reason });
        check_horizon_and_gamma(self.horizon, self.gamma)?;
        check_level(self.confidence_level)?;
        if let Some(b) = self.log_weight_clip {
            if !(b > 0.0 && b <= Self::MAX_LOG_WEIGHT_CLIP) {
                return bad("log_weight_clip", format!("must be in (0, {}] (got {b})", Self::MAX_LOG_WEIGHT_CLIP));
            }
        }
        if !matches!(self.interval_method, IntervalMethod::StudentT | IntervalMethod::EmpiricalBernstein) {
            return bad(
                "interval_method",
                format!(
                    "importance sampling offers the Student t and the empirical-Bernstein interval, not {:?}",
                    self.interval_method
                ),
            );
        }
        Ok(())
    }
}

/// The default log-weight clip for `episodes` logged episodes: `½ ln n`, i.e. weights are
/// truncated at `√n` times their mean (which is 1 for exact likelihood ratios). This is the
/// truncation level of Ionides (2008, "Truncated importance sampling"), which keeps the estimator
/// consistent while bounding its variance by `O(√n)` times that of a single weight; it also gives
/// the bounded per-episode terms the empirical-Bernstein interval needs.
pub fn default_log_weight_clip(episodes: usize) -> f64 {
    0.5 * (episodes as f64).ln()
}

/// One logged episode as the estimator sees it.
struct Episode {
    /// First step in the dataset.
    first: usize,
    /// Steps used: `min(L, H)`.
    len: usize,
    /// It terminated within the horizon: present (reward 0, weight frozen) from `len` on.
    terminal: bool,
}

/// `ln(e^a + e^b)`, exact for infinite arguments.
fn log_add_exp(a: f64, b: f64) -> f64 {
    if a == f64::NEG_INFINITY {
        return b;
    }
    if b == f64::NEG_INFINITY {
        return a;
    }
    let m = a.max(b);
    m + (-(a - b).abs()).exp().ln_1p()
}

/// Running sums of `e^{λ}` and `e^{2λ}` over the terminated (frozen) episodes, relative to
/// their largest log-weight so that nothing overflows or underflows.
#[derive(Default)]
struct Frozen {
    count: usize,
    max: f64,
    sum: f64,
    sum_sq: f64,
}

impl Frozen {
    fn push(&mut self, log_w: f64) {
        if self.count == 0 {
            self.max = log_w;
        } else if log_w > self.max {
            let shift = (self.max - log_w).exp();
            self.sum *= shift;
            self.sum_sq *= shift * shift;
            self.max = log_w;
        }
        let u = (log_w - self.max).exp();
        self.sum += u;
        self.sum_sq += u * u;
        self.count += 1;
    }
}

/// What the forward pass keeps per step for the frozen episodes' influence.
struct StepSummary {
    /// The log-scale `m_t` the step's weights were divided by.
    scale: f64,
    /// `Σ_{P_t} u / e^{m_t}`.
    weight_sum: f64,
    /// `V̂_t`.
    value: f64,
}

/// Estimates the value `E_π[Σ_{t<H} γ^t r_t]` of `target` from the logged episodes of `dataset`
/// by weighted importance sampling (see the module docs for the estimator).
///
/// Two intervals are computed, both kept in the diagnostics, and `config.interval_method` picks
/// the estimate's own. The t-interval is `V̂ ± t_{(1+level)/2, ν} · se` with the
/// delta-method standard error of the self-normalised estimator,
/// `se² = n/(n−1) · Σ_i ψ_i²`, `ψ_i = Σ_{t: i∈P_t} γ^t u_{i,t} (r_{i,t} − V̂_t) / Σ_{j∈P_t} u_{j,t}`,
/// and `ν = min(n_eff − 1, n − 1)` degrees of freedom, `n_eff` the smallest effective sample size
/// `(Σ u)² / Σ u²` over the steps (Kish): its coverage tends to the nominal level as `n_eff`
/// grows. When few episodes carry the weight `se` collapses (one episode's term has no spread
/// around itself) and the small `ν` widens the interval instead; it is intersected with the range
/// of possible values (below), which it is at `n_eff ≤ 1`. The
/// empirical-Bernstein interval of Maurer & Pontil (2009, theorem 4, each
/// side at `δ/2`) on the unnormalised estimator `X̄`, `X_i = Σ_{t: i∈P_t} γ^t (n/|P_t|) u_{i,t}
/// r_{i,t}`, whose terms lie in a range of `R = e^b (max(r_max, 0) − min(r_min, 0)) Σ_t γ^t n/|P_t|`
/// (the logged reward range taken as the reward bounds):
/// `X̄ ± (√(2 s² ln(4/δ)/n) + 7 R ln(4/δ) / (3(n−1)))`, intersected with the range of possible
/// values. It holds at every `n` but is far wider. Neither interval counts the bias of clipping.
///
/// Without `behavior_log_prob` in the data, `log μ` is that of a behaviour policy fitted to the
/// logged actions ([`crate::fit_behavior_policy`]); the diagnostics then say so and describe the fit.
pub fn importance_sampling(
    dataset: &Dataset,
    target: &MlpPolicy,
    config: &ImportanceConfig,
) -> Result<ValueEstimate, EvaluationError> {
    weighted_estimate(dataset, target, config, None)
}

/// What the doubly robust estimator takes from a Q-function of the target policy on a dataset,
/// indexed like the dataset's steps (entries at `t ≥ H` are not read): `q[k] = Q(s_k, a_k, H − t)`
/// and `v_next[k] = V(s'_k, H − t − 1)` for step `k` at position `t` of its episode (`v_next` 0
/// after a terminal step and at `t = H − 1`), and `v_start[e] = V(s₀, H)` of episode `e`, with
/// `V(s, h) = E_{a~π(s)} Q(s, a, h)`.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlVariates {
    /// `Q(s_k, a_k, H − t)` per dataset step.
    pub q: Vec<f64>,
    /// `V(s'_k, H − t − 1)` per dataset step.
    pub v_next: Vec<f64>,
    /// `V(s₀, H)` per episode.
    pub v_start: Vec<f64>,
}

impl ControlVariates {
    /// The element-wise mean of several members' control variates (a bootstrap ensemble of
    /// Q-functions); `None` without members or when their lengths differ.
    pub fn mean(members: &[ControlVariates]) -> Option<ControlVariates> {
        let first = members.first()?;
        let same = |f: fn(&ControlVariates) -> usize| members.iter().all(|m| f(m) == f(first));
        if !(same(|m| m.q.len()) && same(|m| m.v_next.len()) && same(|m| m.v_start.len())) {
            return None;
        }
        let k = members.len() as f64;
        let average = |f: fn(&ControlVariates) -> &Vec<f64>| {
            (0..f(first).len()).map(|i| members.iter().map(|m| f(m)[i]).sum::<f64>() / k).collect()
        };
        Some(ControlVariates { q: average(|m| &m.q), v_next: average(|m| &m.v_next), v_start: average(|m| &m.v_start) })
    }
}

/// The per-decision weighted doubly robust estimate (WDR: Thomas & Brunskill 2016, the weighted
/// form of Jiang & Li 2016) of `target`'s value from the logged episodes of `dataset`, with the
/// Q-function's values `control` (see [`ControlVariates`]):
///
/// ```text
/// V̂ = (1/n) Σ_i V(s_{i,0}, H) + Σ_{t<H} γ^t Σ_{i∈P_t} w_{i,t} (r_{i,t} − Q(s_{i,t}, a_{i,t}, H−t) + γ V(s'_{i,t}, H−t−1))
/// ```
/// with the same clipped, self-normalised per-decision weights `w_{i,t} = u_{i,t} / Σ_{P_t} u` and
/// present sets `P_t` as PDWIS ([`importance_sampling`]): it is PDWIS of the temporal-difference
/// errors of `Q` plus the Q-function's own value of the start states, which is the usual WDR sum
/// `Σ_t γ^t Σ_i (w_{i,t} r − w_{i,t} Q + w_{i,t−1} V)` regrouped. An episode truncated before `H`
/// contributes `γ V(s', ·)` at its last step, so `Q` continues it. With exact `Q` the weighted
/// terms have mean zero; with exact weights the `Q` terms cancel in expectation.
///
/// The standard error is the delta-method one of PDWIS with the start-state term's own influence
/// added (`(V(s_{i,0}) − V̄₀)/n`), and the intervals are those of PDWIS on these terms: they count
/// the sampling noise of the logged episodes with `Q` held fixed. The Bernstein interval takes the
/// observed ranges of the TD errors and of `V(s₀)` as their bounds. `config.weighting` must be
/// [`Weighting::PerDecision`].
pub fn doubly_robust(
    dataset: &Dataset,
    target: &MlpPolicy,
    config: &ImportanceConfig,
    control: &ControlVariates,
) -> Result<ValueEstimate, EvaluationError> {
    if config.weighting != Weighting::PerDecision {
        return Err(EvaluationError::InvalidConfig {
            field: "weighting",
            reason: "the doubly robust estimator uses per-decision weights".into(),
        });
    }
    let (steps, episodes) = (dataset.len(), dataset.episode_count());
    if (control.q.len(), control.v_next.len(), control.v_start.len()) != (steps, steps, episodes) {
        return Err(ModelError::Shape(format!(
            "control variates of {}/{}/{} values for a dataset of {steps} steps and {episodes} episodes",
            control.q.len(),
            control.v_next.len(),
            control.v_start.len()
        ))
        .into());
    }
    weighted_estimate(dataset, target, config, Some(control))
}

/// Checks what every weighted estimate needs without computing it: a valid config, a stochastic
/// target of the data's shape, two episodes, and data reaching the horizon. The doubly robust
/// estimator's caller runs it before fitting anything to the data. (A behaviour policy fitted for
/// data without propensities can still fail; the estimate says so.)
pub fn check_importance_inputs(
    dataset: &Dataset,
    target: &MlpPolicy,
    config: &ImportanceConfig,
) -> Result<(), EvaluationError> {
    checked_episodes(dataset, target, config).map(drop)
}

/// The episodes as the estimator sees them, once checked.
fn checked_episodes(
    dataset: &Dataset,
    target: &MlpPolicy,
    config: &ImportanceConfig,
) -> Result<Vec<Episode>, EvaluationError> {
    config.validate()?;
    if (target.observation_dim(), target.action_dim()) != (dataset.observation_dim, dataset.action_dim) {
        return Err(PolicyError::ShapeMismatch {
            policy_obs: target.observation_dim(),
            policy_act: target.action_dim(),
            model_obs: dataset.observation_dim,
            model_act: dataset.action_dim,
        }
        .into());
    }
    if let Some(dimension) = target.noise_std.iter().position(|&s| s == 0.0) {
        return Err(EvaluationError::DeterministicTarget { dimension });
    }
    let n = dataset.episode_count();
    if n < 2 {
        return Err(EvaluationError::InvalidConfig {
            field: "dataset",
            reason: format!("at least 2 episodes are needed for a standard error (got {n})"),
        });
    }
    let horizon = config.horizon as usize;
    let episodes: Vec<Episode> = (0..n)
        .map(|e| {
            let range = dataset.episode_range(e);
            let len = range.len().min(horizon);
            let terminal = range.len() <= horizon && dataset.episode_end(e) == Some(EpisodeEnd::Terminal);
            Episode { first: range.start, len, terminal }
        })
        .collect();
    if !episodes.iter().any(|e| e.len == horizon || e.terminal) {
        let longest = episodes.iter().map(|e| e.len).max().unwrap_or(0);
        return Err(EvaluationError::HorizonBeyondData { horizon: config.horizon, longest });
    }
    Ok(episodes)
}

/// PDWIS or WIS of the rewards, or with `control` the doubly robust estimate (PDWIS of the TD
/// errors plus the mean start-state value).
fn weighted_estimate(
    dataset: &Dataset,
    target: &MlpPolicy,
    config: &ImportanceConfig,
    control: Option<&ControlVariates>,
) -> Result<ValueEstimate, EvaluationError> {
    let started = Instant::now();
    let episodes = checked_episodes(dataset, target, config)?;
    // The logged propensities, or those of a behaviour policy fitted to the logged actions.
    let (behavior_log_probs, behavior_fit) = match dataset.behavior_log_probs.as_deref() {
        Some(logged) => (Cow::Borrowed(logged), None),
        None => {
            let fit = fit_behavior_policy(dataset)?;
            (Cow::Owned(fit.log_probs), Some(fit.summary))
        }
    };
    let (n, horizon) = (episodes.len(), config.horizon as usize);
    let clip = config.log_weight_clip.unwrap_or_else(|| default_log_weight_clip(n));

    // Clipped log-weights per used step (`offsets[i] + t`), the rewards beside them.
    let mut offsets = Vec::with_capacity(n);
    let used: usize = episodes.iter().map(|e| e.len).sum();
    let (mut log_w, mut rewards) = (Vec::with_capacity(used), Vec::with_capacity(used));
    let (mut clipped, mut reward_low, mut reward_high) = (0u64, f64::INFINITY, f64::NEG_INFINITY);
    // The range of the weighted terms: the rewards, or for DR the TD errors.
    let (mut term_low, mut term_high) = (f64::INFINITY, f64::NEG_INFINITY);
    for (e, episode) in episodes.iter().enumerate() {
        offsets.push(log_w.len());
        let mut cumulative = 0.0;
        for t in 0..episode.len {
            let step = episode.first + t;
            let log_pi = target.log_prob(dataset.observation(step), dataset.action(step)).unwrap_or(f64::NAN);
            let ratio = log_pi - behavior_log_probs[step];
            if !ratio.is_finite() {
                return Err(EvaluationError::NonFiniteLogRatio {
                    step,
                    episode: dataset.episode_ids[e].clone(),
                    t,
                    value: log_pi,
                });
            }
            cumulative += ratio;
            let r = dataset.rewards[step] as f64;
            (reward_low, reward_high) = (reward_low.min(r), reward_high.max(r));
            let term = match control {
                None => r,
                Some(c) => r - c.q[step] + config.gamma * c.v_next[step],
            };
            if !term.is_finite() {
                return Err(ModelError::Numeric(format!(
                    "the Q-function's values at step {step} (episode {:?}, t={t}) are not finite",
                    dataset.episode_ids[e]
                ))
                .into());
            }
            (term_low, term_high) = (term_low.min(term), term_high.max(term));
            rewards.push(term);
            if config.weighting == Weighting::PerDecision {
                clipped += u64::from(cumulative > clip);
                log_w.push(cumulative.min(clip));
            }
        }
        if config.weighting == Weighting::Trajectory {
            clipped += u64::from(cumulative > clip);
            log_w.extend(std::iter::repeat_n(cumulative.min(clip), episode.len));
        }
    }
    let weights = match config.weighting {
        Weighting::PerDecision => used as u64,
        Weighting::Trajectory => n as u64,
    };

    // Longest first, so the episodes with a logged step t are a prefix; terminated episodes
    // freeze at t = len, shortest first from the back of `order`.
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by_key(|&e| std::cmp::Reverse(episodes[e].len));
    let mut freezing = order.iter().rev().copied().filter(|&e| episodes[e].terminal).peekable();
    let mut alive = n;
    let mut frozen = Frozen::default();
    let frozen_log_w = |e: usize| log_w[offsets[e] + episodes[e].len - 1];

    let (mut value, mut discount, mut discount_sum) = (0.0, 1.0, 0.0);
    let mut influence = vec![0.0f64; n];
    let mut bernstein_terms = vec![0.0f64; n];
    let mut bernstein_scale = 0.0;
    let (mut last_ess, mut min_ess) = (0.0, f64::INFINITY);
    let mut steps = Vec::with_capacity(horizon);
    for t in 0..horizon {
        while let Some(e) = freezing.next_if(|&e| episodes[e].len == t) {
            frozen.push(frozen_log_w(e));
        }
        while alive > 0 && episodes[order[alive - 1]].len <= t {
            alive -= 1;
        }
        let live = &order[..alive];
        let at = |e: usize| offsets[e] + t;
        let mut scale = live.iter().map(|&e| log_w[at(e)]).fold(f64::NEG_INFINITY, f64::max);
        if frozen.count > 0 {
            scale = scale.max(frozen.max);
        }
        let frozen_shift = if frozen.count > 0 { (frozen.max - scale).exp() } else { 0.0 };
        let (mut sum, mut sum_sq, mut weighted) =
            (frozen.sum * frozen_shift, frozen.sum_sq * frozen_shift * frozen_shift, 0.0);
        for &e in live {
            let u = (log_w[at(e)] - scale).exp();
            sum += u;
            sum_sq += u * u;
            weighted += u * rewards[at(e)];
        }
        let v = weighted / sum;
        value += discount * v;
        let ess = sum * sum / sum_sq;
        (last_ess, min_ess) = (ess, min_ess.min(ess));
        let present = (alive + frozen.count) as f64;
        bernstein_scale += discount * n as f64 / present;
        for &e in live {
            let k = at(e);
            influence[e] += discount * (log_w[k] - scale).exp() * (rewards[k] - v) / sum;
            bernstein_terms[e] += discount * n as f64 / present * log_w[k].exp() * rewards[k];
        }
        steps.push(StepSummary { scale, weight_sum: sum, value: v });
        discount_sum += discount;
        discount *= config.gamma;
    }
    frozen_influence(&episodes, &order, &steps, config.gamma, frozen_log_w, &mut influence);
    // DR: the Q-function's mean value of the start states, a plain mean over the episodes.
    let mut start_range = 0.0;
    if let Some(c) = control {
        if let Some(e) = c.v_start.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Numeric(format!("the Q-function's value of start state {e} is not finite")).into());
        }
        let mean = c.v_start.iter().sum::<f64>() / n as f64;
        value += mean;
        for (e, &v) in c.v_start.iter().enumerate() {
            influence[e] += (v - mean) / n as f64;
            bernstein_terms[e] += v;
        }
        let (low, high) = c.v_start.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| (l.min(v), h.max(v)));
        start_range = high - low;
    }

    let se = (n as f64 / (n - 1) as f64 * influence.iter().map(|p| p * p).sum::<f64>()).sqrt();
    let level = config.confidence_level;
    // The weighted means rest on about `min_ess` episodes (Kish), not `n`: with `min_ess − 1`
    // degrees of freedom an estimate carried by one or two episodes, whose delta-method standard
    // error collapses towards 0, gets the range of possible values instead of a narrow interval.
    let degrees_of_freedom = (min_ess - 1.0).min((n - 1) as f64);
    let half_width = if degrees_of_freedom > 0.0 {
        student_t_quantile((1.0 + level) / 2.0, degrees_of_freedom) * se
    } else {
        f64::INFINITY
    };
    let interval = |low, high, method| Interval {
        low,
        high,
        level,
        source: IntervalSource::ImportanceSampling,
        method: Some(method),
    };
    let value_range = (reward_low.min(0.0) * discount_sum, reward_high.max(0.0) * discount_sum);
    let term_range = clip.exp() * (term_high.max(0.0) - term_low.min(0.0)) * bernstein_scale + start_range;
    let (low, high) = empirical_bernstein(&bernstein_terms, term_range, 1.0 - level, value_range);
    // Like the Bernstein interval, intersected with the range of possible values (the whole range
    // when the degrees of freedom ran out).
    let (t_low, t_high) = if half_width.is_finite() {
        ((value - half_width).max(value_range.0), (value + half_width).min(value_range.1))
    } else {
        value_range
    };
    let t_interval = interval(t_low, t_high, IntervalMethod::StudentT);
    let bernstein_interval = interval(low, high, IntervalMethod::EmpiricalBernstein);

    let terminated = episodes.iter().filter(|e| e.terminal).count();
    let truncated = episodes.iter().filter(|e| e.len < horizon && !e.terminal).count();
    Ok(ValueEstimate {
        value,
        standard_error: se,
        interval: match config.interval_method {
            IntervalMethod::EmpiricalBernstein => bernstein_interval,
            _ => t_interval,
        },
        horizon: config.horizon,
        gamma: config.gamma,
        estimator: match control {
            None => format!("importance-sampling/{}", config.weighting.name()),
            Some(_) => "doubly-robust/wdr".to_string(),
        },
        rollouts: n as u64,
        mean_episode_length: used as f64 / n as f64,
        termination_rate: terminated as f64 / n as f64,
        wall_time_s: started.elapsed().as_secs_f64(),
        importance: Some(ImportanceDiagnostics {
            effective_sample_size: last_ess,
            min_effective_sample_size: min_ess,
            log_weight_clip: clip,
            clipped_weights: clipped,
            weights,
            truncated_before_horizon: truncated as u64,
            propensities_logged: behavior_fit.is_none(),
            bernstein_interval,
            t_interval: Some(t_interval),
            behavior_fit,
        }),
        return_distribution: None,
        data_support: None,
        model_error: None,
    })
}

/// Adds to `influence` what the terminated episodes contribute after their end: reward 0 at a
/// frozen weight `u_i`, so `−u_i Σ_{t≥len_i} γ^t V̂_t / Σ_{P_t} u`. The suffix sums over `t` are
/// kept in log space (positive and negative parts apart), since `u_i / e^{m_t}` is at most 1 while
/// `e^{m_t}` itself may be far outside the range of an `f64`.
fn frozen_influence(
    episodes: &[Episode],
    order: &[usize],
    steps: &[StepSummary],
    gamma: f64,
    frozen_log_w: impl Fn(usize) -> f64,
    influence: &mut [f64],
) {
    let mut ending =
        order.iter().copied().filter(|&e| episodes[e].terminal && episodes[e].len < steps.len()).peekable();
    let (mut positive, mut negative) = (f64::NEG_INFINITY, f64::NEG_INFINITY);
    for (t, step) in steps.iter().enumerate().rev() {
        let c = step.value / step.weight_sum;
        let log_term = t as f64 * gamma.ln() + c.abs().ln() - step.scale;
        if c > 0.0 {
            positive = log_add_exp(positive, log_term);
        } else if c < 0.0 {
            negative = log_add_exp(negative, log_term);
        }
        while let Some(e) = ending.next_if(|&e| episodes[e].len == t) {
            let lw = frozen_log_w(e);
            influence[e] -= (lw + positive).exp() - (lw + negative).exp();
        }
    }
}

/// The two-sided empirical-Bernstein interval of the mean of `terms`, each in a range of width
/// `range`, at error `delta`, intersected with `bounds`; `bounds` itself when the terms are not
/// finite.
fn empirical_bernstein(terms: &[f64], range: f64, delta: f64, bounds: (f64, f64)) -> (f64, f64) {
    let n = terms.len() as f64;
    let mean = terms.iter().sum::<f64>() / n;
    let variance = terms.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    let log_term = (4.0 / delta).ln();
    let half = (2.0 * variance * log_term / n).sqrt() + 7.0 * range * log_term / (3.0 * (n - 1.0));
    if !(mean.is_finite() && half.is_finite()) {
        return bounds;
    }
    let (low, high) = (mean - half, mean + half);
    // Far outside the bounds (an event of probability below δ) this collapses onto the nearer one.
    (low.clamp(bounds.0, bounds.1), high.clamp(bounds.0, bounds.1))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `π = N(0, 1)` whatever the state, unbounded.
    fn standard_normal_policy() -> MlpPolicy {
        MlpPolicy::linear(
            vec![0.0],
            vec![1.0],
            vec![vec![0.0]],
            vec![0.0],
            vec![1.0],
            vec![f64::NEG_INFINITY],
            vec![f64::INFINITY],
        )
        .unwrap()
    }

    /// Episodes of 1-D states and actions `a = 0`, with the given rewards, per-step ratios
    /// `π/μ` (the stored `log μ` is `log π(0) − ln ratio`) and ends.
    fn dataset(episodes: &[(&[f32], &[f64], EpisodeEnd)]) -> Dataset {
        let log_pi = standard_normal_policy().log_prob(&[0.0], &[0.0]).unwrap();
        let mut d = Dataset::empty(1, 1, true);
        for (e, (rewards, ratios, end)) in episodes.iter().enumerate() {
            for (t, (&r, &ratio)) in rewards.iter().zip(*ratios).enumerate() {
                d.observations.push(t as f32);
                d.actions.push(0.0);
                d.rewards.push(r);
                d.next_observations.push(t as f32 + 1.0);
                let last = t + 1 == rewards.len();
                d.terminals.push(last && *end == EpisodeEnd::Terminal);
                d.truncations.push(last && *end == EpisodeEnd::Truncated);
                d.behavior_log_probs.as_mut().unwrap().push(log_pi - ratio.ln());
            }
            d.episode_ids.push(e.to_string());
            d.episode_offsets.push(d.rewards.len());
        }
        d
    }

    fn config(weighting: Weighting, horizon: u32, gamma: f64) -> ImportanceConfig {
        ImportanceConfig {
            weighting,
            horizon,
            gamma,
            confidence_level: 0.95,
            log_weight_clip: Some(10.0),
            interval_method: IntervalMethod::StudentT,
        }
    }

    fn run(d: &Dataset, c: &ImportanceConfig) -> ValueEstimate {
        importance_sampling(d, &standard_normal_policy(), c).unwrap()
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12 * (1.0 + b.abs())
    }

    /// Two 2-step episodes, γ = ½: A has rewards (1, 2) and ratios (2, ½), B rewards (3, 4) and ratios (1, 1).
    fn two_episodes() -> Dataset {
        use EpisodeEnd::Truncated;
        dataset(&[(&[1.0, 2.0], &[2.0, 0.5], Truncated), (&[3.0, 4.0], &[1.0, 1.0], Truncated)])
    }

    #[test]
    fn hand_computed_two_episode_example() {
        let d = two_episodes();
        // PDWIS: t=0 weights (2, 1): V̂₀ = (2·1 + 3)/3 = 5/3; t=1 weights (1, 1): V̂₁ = (2 + 4)/2 = 3.
        let pdwis = run(&d, &config(Weighting::PerDecision, 2, 0.5));
        assert!(close(pdwis.value, 5.0 / 3.0 + 0.5 * 3.0), "{}", pdwis.value);
        // ψ_A = 2(1 − 5/3)/3 + ½·1·(2 − 3)/2 = −25/36 = −ψ_B; se² = 2/1 · 2ψ_A².
        assert!(close(pdwis.standard_error, 2.0 * 25.0 / 36.0), "{}", pdwis.standard_error);
        // Degrees of freedom from the smallest effective sample size, 9/5 at t=0: ν = 4/5; the
        // interval is cut to the possible values, rewards in [0, 4] over Σγ^t = 3/2 steps.
        let t = student_t_quantile(0.975, 0.8);
        assert!(close(pdwis.interval.low, (pdwis.value - t * pdwis.standard_error).max(0.0)));
        assert!(close(pdwis.interval.high, (pdwis.value + t * pdwis.standard_error).min(6.0)));
        assert_eq!(pdwis.estimator, "importance-sampling/pdwis");
        assert_eq!(pdwis.interval.source, IntervalSource::ImportanceSampling);
        let diag = pdwis.importance.as_ref().unwrap();
        // Last-step weights (1, 1): ESS 2; first-step weights (2, 1): ESS 9/5.
        assert!(close(diag.effective_sample_size, 2.0) && close(diag.min_effective_sample_size, 1.8), "{diag:?}");
        assert_eq!((diag.clipped_weights, diag.weights, diag.truncated_before_horizon), (0, 4, 0));
        assert!(diag.propensities_logged);

        // WIS: trajectory weights (1, 1), returns G_A = 1 + ½·2 = 2 and G_B = 3 + ½·4 = 5.
        let wis = run(&d, &config(Weighting::Trajectory, 2, 0.5));
        assert!(close(wis.value, 3.5), "{}", wis.value);
        // ψ = w(G − V̂)/Σw = ∓¾: se² = 2 · 2 · (¾)², the plain standard error of the returns.
        assert!(close(wis.standard_error, 1.5), "{}", wis.standard_error);
        let diag = wis.importance.unwrap();
        assert_eq!((diag.effective_sample_size, diag.weights), (2.0, 2));
        assert_eq!((wis.rollouts, wis.mean_episode_length, wis.termination_rate), (2, 2.0, 0.0));
    }

    #[test]
    fn the_default_clip_truncates_weights_at_root_n() {
        let d = two_episodes();
        let c = ImportanceConfig { log_weight_clip: None, ..config(Weighting::PerDecision, 2, 0.5) };
        let e = run(&d, &c);
        let diag = e.importance.unwrap();
        assert!(close(diag.log_weight_clip, 0.5 * 2f64.ln()));
        // A's first weight 2 exceeds √2 and is clipped to it; the cumulative weight 1 at t=1 is not.
        assert_eq!((diag.clipped_weights, diag.weights), (1, 4));
        let r2 = 2f64.sqrt();
        assert!(close(e.value, (r2 + 3.0) / (r2 + 1.0) + 0.5 * 3.0), "{}", e.value);
        // Trajectory weights are 1 and 1: nothing to clip.
        let wis = run(&d, &ImportanceConfig { weighting: Weighting::Trajectory, ..c });
        assert_eq!(wis.importance.unwrap().clipped_weights, 0);
    }

    #[test]
    fn terminated_episodes_stay_with_zero_reward_and_truncated_ones_leave() {
        use EpisodeEnd::{Terminal, Truncated};
        // H = 3, all ratios 1. A: (1, 1, 1) truncated at H; B: (2) terminal; C: (3, 3) truncated before H.
        let d = dataset(&[
            (&[1.0, 1.0, 1.0], &[1.0; 3], Truncated),
            (&[2.0], &[1.0], Terminal),
            (&[3.0, 3.0], &[1.0; 2], Truncated),
        ]);
        for weighting in [Weighting::PerDecision, Weighting::Trajectory] {
            let e = run(&d, &config(weighting, 3, 1.0));
            // V̂₀ = (1 + 2 + 3)/3, V̂₁ = (1 + 0 + 3)/3 (B present with reward 0), V̂₂ = (1 + 0)/2 (C gone).
            assert!(close(e.value, 2.0 + 4.0 / 3.0 + 0.5), "{weighting:?}: {}", e.value);
            let diag = e.importance.unwrap();
            assert_eq!(diag.truncated_before_horizon, 1);
            assert_eq!((diag.effective_sample_size, diag.min_effective_sample_size), (2.0, 2.0));
            assert!(close(e.mean_episode_length, 2.0) && close(e.termination_rate, 1.0 / 3.0));
            // ψ_A = (1−2)/3 + (1−4/3)/3 + (1−½)/2, ψ_B = (2−2)/3 − (4/3)/3 − ½/2, ψ_C = (3−2)/3 + (3−4/3)/3.
            let psi = [-1.0 / 3.0 - 1.0 / 9.0 + 0.25, -4.0 / 9.0 - 0.25, 1.0 / 3.0 + 5.0 / 9.0];
            assert!(close(psi.iter().sum::<f64>(), 0.0));
            let se = (1.5 * psi.iter().map(|p| p * p).sum::<f64>()).sqrt();
            assert!(close(e.standard_error, se), "{weighting:?}: {} vs {se}", e.standard_error);
        }
        // Past every logged step of the truncated episodes, only B (terminated) is present: V̂_t = 0.
        let long = run(&d, &config(Weighting::PerDecision, 6, 1.0));
        assert!(close(long.value, 2.0 + 4.0 / 3.0 + 0.5), "{}", long.value);
    }

    /// The estimator written out directly (per step, every present episode, plain `exp`), for
    /// weights that stay in range: value and standard error.
    fn reference(d: &Dataset, weighting: Weighting, horizon: usize, gamma: f64) -> (f64, f64) {
        let pi = standard_normal_policy();
        let lp = d.behavior_log_probs.as_ref().unwrap();
        let n = d.episode_count();
        // u[i][t] for t < H where present, None where absent; r = 0 after termination.
        let mut cells = vec![vec![None; horizon]; n];
        for (i, row) in cells.iter_mut().enumerate() {
            let steps: Vec<usize> = d.episode_range(i).take(horizon).collect();
            let ratios: Vec<f64> =
                steps.iter().map(|&k| pi.log_prob(d.observation(k), d.action(k)).unwrap() - lp[k]).collect();
            let total: f64 = ratios.iter().sum();
            let mut cumulative = 0.0;
            for (t, &k) in steps.iter().enumerate() {
                cumulative += ratios[t];
                let w = if weighting == Weighting::PerDecision { cumulative } else { total };
                row[t] = Some((w.exp(), d.rewards[k] as f64));
            }
            if d.episode_end(i) == Some(EpisodeEnd::Terminal) && steps.len() < horizon {
                let frozen = row[steps.len() - 1].unwrap().0;
                row[steps.len()..].fill(Some((frozen, 0.0)));
            }
        }
        let (mut value, mut psi) = (0.0, vec![0.0; n]);
        for t in 0..horizon {
            let present: Vec<(usize, f64, f64)> =
                cells.iter().enumerate().filter_map(|(i, row)| row[t].map(|(u, r)| (i, u, r))).collect();
            let sum: f64 = present.iter().map(|p| p.1).sum();
            let v = present.iter().map(|p| p.1 * p.2).sum::<f64>() / sum;
            value += gamma.powi(t as i32) * v;
            for &(i, u, r) in &present {
                psi[i] += gamma.powi(t as i32) * u * (r - v) / sum;
            }
        }
        (value, (n as f64 / (n - 1) as f64 * psi.iter().map(|p| p * p).sum::<f64>()).sqrt())
    }

    #[test]
    fn agrees_with_the_estimator_written_out() {
        use EpisodeEnd::{Terminal, Truncated};
        let ratios = |k: usize| -> Vec<f64> { (0..k).map(|t| [0.5, 1.7, 0.9, 1.3, 0.2][(t * 3 + k) % 5]).collect() };
        let r: Vec<f32> = (0..12).map(|t| ((t * 5) % 7) as f32 - 2.5).collect();
        let d = dataset(&[
            (&r, &ratios(12), Truncated),
            (&r[..3], &ratios(3), Terminal),
            (&r[2..9], &ratios(7), Truncated),
            (&r[1..], &ratios(11), Truncated),
            (&r[4..9], &ratios(5), Terminal),
        ]);
        for weighting in [Weighting::PerDecision, Weighting::Trajectory] {
            for (horizon, gamma) in [(10, 0.9), (12, 1.0), (4, 0.5)] {
                let e = run(&d, &config(weighting, horizon, gamma));
                let (value, se) = reference(&d, weighting, horizon as usize, gamma);
                assert!(close(e.value, value) && close(e.standard_error, se), "{weighting:?} H={horizon}: {e:?}");
            }
        }
    }

    #[test]
    fn log_weights_far_outside_the_range_of_f64() {
        use EpisodeEnd::{Terminal, Truncated};
        // Every ratio e^-40: log-weights reach −1200. A, B and C share each step's weight while all
        // three have logged steps (t < 4), so those steps average plainly; from t = 4 on B is
        // frozen at e^-160 while A and C fall to e^-200 and below, so B's zero reward is V̂_t.
        let tiny = [(-40f64).exp(); 30];
        let r: Vec<f32> = (0..30).map(|t| (t % 7) as f32 - 2.0).collect();
        let d = dataset(&[(&r, &tiny, Truncated), (&r[..4], &tiny[..4], Terminal), (&r[3..], &tiny[3..], Truncated)]);
        let e = run(&d, &config(Weighting::PerDecision, 27, 0.9));
        let expected: f64 = (0..4).map(|t| 0.9f64.powi(t as i32) * (2.0 * r[t] + r[t + 3]) as f64 / 3.0).sum();
        assert!(close(e.value, expected), "{} vs {expected}", e.value);
        assert!(e.standard_error.is_finite() && e.standard_error > 0.0, "{e:?}");
        // Without a terminated episode the scale drops out altogether.
        let d = dataset(&[(&r, &tiny, Truncated), (&r[2..], &tiny[2..], Truncated), (&r[3..], &tiny[3..], Truncated)]);
        let unit =
            dataset(&[(&r, &[1.0; 30], Truncated), (&r[2..], &[1.0; 28], Truncated), (&r[3..], &[1.0; 27], Truncated)]);
        let c = config(Weighting::PerDecision, 27, 0.9);
        let (scaled, plain) = (run(&d, &c), run(&unit, &c));
        assert!(close(scaled.value, plain.value) && close(scaled.standard_error, plain.standard_error));
    }

    #[test]
    fn target_equal_to_behaviour_gives_the_monte_carlo_mean() {
        use EpisodeEnd::{Terminal, Truncated};
        let d = dataset(&[
            (&[1.0, -2.0, 0.5, 4.0], &[1.0; 4], Truncated),
            (&[0.0, 3.0], &[1.0; 2], Terminal),
            (&[2.5, 2.5, -1.0, 0.0], &[1.0; 4], Truncated),
        ]);
        let returns = [1.0 - 2.0 * 0.9 + 0.5 * 0.81, 3.0 * 0.9, 2.5 + 2.5 * 0.9 - 0.81];
        let mean = returns.iter().sum::<f64>() / 3.0;
        let sd = (returns.iter().map(|g| (g - mean).powi(2)).sum::<f64>() / 2.0).sqrt();
        for weighting in [Weighting::PerDecision, Weighting::Trajectory] {
            let e = run(&d, &config(weighting, 3, 0.9));
            assert!(close(e.value, mean), "{weighting:?}: {} vs {mean}", e.value);
            assert!(close(e.standard_error, sd / 3f64.sqrt()), "{weighting:?}: {}", e.standard_error);
            assert_eq!(e.importance.unwrap().effective_sample_size, 3.0);
        }
    }

    /// Control variates from arbitrary per-step values `a_k`: `Q = a_k`, `V(s') = a_{k+1}` (0 after a
    /// terminal step or at `t = H − 1`), `V(s₀) = a_first`: a Q-function whose values agree along
    /// the logged paths.
    fn consistent_control(d: &Dataset, horizon: usize) -> ControlVariates {
        let a = |k: usize| ((k * 7) % 5) as f64 - 1.5;
        let (mut q, mut v_next) = (vec![f64::NAN; d.len()], vec![f64::NAN; d.len()]);
        // Every episode of the callers reaches the horizon or terminates, so `k + 1` is in it.
        for e in 0..d.episode_count() {
            for (t, k) in d.episode_range(e).take(horizon).enumerate() {
                q[k] = a(k);
                v_next[k] = if d.terminals[k] || t + 1 == horizon { 0.0 } else { a(k + 1) };
            }
        }
        let v_start = (0..d.episode_count()).map(|e| a(d.episode_range(e).start)).collect();
        ControlVariates { q, v_next, v_start }
    }

    #[test]
    fn doubly_robust_telescopes_to_the_monte_carlo_mean_under_unit_weights() {
        use EpisodeEnd::{Terminal, Truncated};
        let d = dataset(&[
            (&[1.0, -2.0, 0.5, 4.0], &[1.0; 4], Truncated),
            (&[0.0, 3.0], &[1.0; 2], Terminal),
            (&[2.5, 2.5, -1.0, 0.0], &[1.0; 4], Truncated),
        ]);
        let returns = [1.0 - 2.0 * 0.9 + 0.5 * 0.81, 3.0 * 0.9, 2.5 + 2.5 * 0.9 - 0.81];
        let mean = returns.iter().sum::<f64>() / 3.0;
        let sd = (returns.iter().map(|g| (g - mean).powi(2)).sum::<f64>() / 2.0).sqrt();
        let c = config(Weighting::PerDecision, 3, 0.9);
        // Whatever Q says, with exact (unit) weights its terms cancel episode by episode.
        let e = doubly_robust(&d, &standard_normal_policy(), &c, &consistent_control(&d, 3)).unwrap();
        assert!(close(e.value, mean), "{} vs {mean}", e.value);
        assert!(close(e.standard_error, sd / 3f64.sqrt()), "{}", e.standard_error);
        assert_eq!(e.estimator, "doubly-robust/wdr");
        assert_eq!(e.importance.unwrap().effective_sample_size, 3.0);
    }

    #[test]
    fn doubly_robust_with_a_zero_q_is_pdwis_and_shares_its_weights() {
        let d = two_episodes();
        let c = config(Weighting::PerDecision, 2, 0.5);
        let zero = ControlVariates { q: vec![0.0; 4], v_next: vec![0.0; 4], v_start: vec![0.0; 2] };
        let (dr, pdwis) = (doubly_robust(&d, &standard_normal_policy(), &c, &zero).unwrap(), run(&d, &c));
        assert!(close(dr.value, pdwis.value) && close(dr.standard_error, pdwis.standard_error));
        let (a, b) = (dr.importance.unwrap(), pdwis.importance.unwrap());
        assert_eq!(
            (a.effective_sample_size, a.min_effective_sample_size),
            (b.effective_sample_size, b.min_effective_sample_size)
        );
        // Per-decision weights only; the control variates must fit the dataset.
        let wis = ImportanceConfig { weighting: Weighting::Trajectory, ..c.clone() };
        let err = doubly_robust(&d, &standard_normal_policy(), &wis, &zero).unwrap_err();
        assert!(matches!(err, EvaluationError::InvalidConfig { field: "weighting", .. }), "{err:?}");
        let short = ControlVariates { v_start: vec![0.0], ..zero.clone() };
        assert!(matches!(doubly_robust(&d, &standard_normal_policy(), &c, &short), Err(EvaluationError::Model(_))));
        let mut deterministic = standard_normal_policy();
        deterministic.noise_std = vec![0.0];
        let err = doubly_robust(&d, &deterministic, &c, &zero).unwrap_err();
        assert!(matches!(err, EvaluationError::DeterministicTarget { dimension: 0 }));
        assert!(matches!(
            check_importance_inputs(&d, &deterministic, &c),
            Err(EvaluationError::DeterministicTarget { .. })
        ));
        let averaged =
            ControlVariates::mean(&[zero.clone(), ControlVariates { v_start: vec![2.0, 4.0], ..zero }]).unwrap();
        assert_eq!(averaged.v_start, vec![1.0, 2.0]);
    }

    #[test]
    fn the_bernstein_interval_follows_maurer_and_pontil() {
        // Unit weights: the terms are the returns, in a range of width e^b · 3 · (1 + γ).
        let d = two_episodes();
        let c = ImportanceConfig { log_weight_clip: Some(1.0), ..config(Weighting::Trajectory, 2, 0.5) };
        let e = run(&d, &c);
        let (mean, variance) = (3.5, 4.5);
        let l = (4.0f64 / 0.05).ln();
        let half = (2.0 * variance * l / 2.0).sqrt() + 7.0 * 1f64.exp() * 4.0 * 1.5 * l / 3.0;
        let bounds = (0.0, 4.0 * 1.5);
        let b = e.importance.unwrap().bernstein_interval;
        assert_eq!((b.low, b.high), ((mean - half).max(bounds.0), (mean + half).min(bounds.1)));
        assert_eq!((b.low, b.high), bounds, "with two episodes it is the whole range of possible values");
        let many: Vec<f64> = (0..1000).map(|i| (i % 10) as f64).collect();
        let (low, high) = empirical_bernstein(&many, 9.0, 0.05, (-100.0, 100.0));
        assert!(low < 4.5 && high > 4.5 && high - low < 9.0, "[{low}, {high}]");
    }

    #[test]
    fn the_requested_interval_is_the_estimate_s_and_both_are_diagnostics() {
        let d = two_episodes();
        let t = run(&d, &config(Weighting::PerDecision, 2, 0.5));
        let c = ImportanceConfig {
            interval_method: IntervalMethod::EmpiricalBernstein,
            ..config(Weighting::PerDecision, 2, 0.5)
        };
        let b = run(&d, &c);
        let (td, bd) = (t.importance.unwrap(), b.importance.unwrap());
        assert_eq!((t.interval, b.interval), (td.t_interval.unwrap(), bd.bernstein_interval));
        assert_eq!((td.bernstein_interval, bd.t_interval), (bd.bernstein_interval, td.t_interval));
        assert_eq!(
            (t.interval.method, b.interval.method),
            (Some(IntervalMethod::StudentT), Some(IntervalMethod::EmpiricalBernstein))
        );
        assert_eq!(b.interval.source, IntervalSource::ImportanceSampling);
        assert_eq!((t.value, t.standard_error), (b.value, b.standard_error), "only the interval changes");
        assert!(td.propensities_logged && td.behavior_fit.is_none());
    }

    #[test]
    fn what_importance_sampling_cannot_do_is_said() {
        let d = two_episodes();
        let c = config(Weighting::PerDecision, 2, 1.0);
        let mut deterministic = standard_normal_policy();
        deterministic.noise_std = vec![0.0];
        let err = importance_sampling(&d, &deterministic, &c).unwrap_err();
        assert!(matches!(err, EvaluationError::DeterministicTarget { dimension: 0 }));
        assert!(err.to_string().starts_with("importance sampling needs a stochastic target policy: "), "{err}");

        let mut unlogged = d.clone();
        unlogged.behavior_log_probs = None;
        // Without propensities a behaviour policy is fitted, which these constant actions defeat.
        let err = importance_sampling(&unlogged, &standard_normal_policy(), &c).unwrap_err();
        assert!(matches!(err, EvaluationError::BehaviorFit { .. }), "{err:?}");
        assert!(err.to_string().contains("no `behavior_log_prob`") && err.to_string().contains("dimension 0"), "{err}");

        let err = importance_sampling(&d, &standard_normal_policy(), &config(Weighting::Trajectory, 3, 1.0));
        assert!(matches!(err, Err(EvaluationError::HorizonBeyondData { horizon: 3, longest: 2 })), "{err:?}");

        let mut nan = d.clone();
        nan.actions[3] = f32::NAN;
        let err = importance_sampling(&nan, &standard_normal_policy(), &c).unwrap_err();
        assert!(matches!(err, EvaluationError::NonFiniteLogRatio { step: 3, t: 1, .. }), "{err:?}");

        let wide = MlpPolicy::linear(
            vec![0.0; 2],
            vec![1.0; 2],
            vec![vec![0.0; 2]],
            vec![0.0],
            vec![1.0],
            vec![-1.0],
            vec![1.0],
        )
        .unwrap();
        let err = importance_sampling(&d, &wide, &c).unwrap_err();
        assert!(matches!(err, EvaluationError::Policy(PolicyError::ShapeMismatch { policy_obs: 2, .. })));

        for (bad, field) in [
            (ImportanceConfig { horizon: 0, ..c.clone() }, "horizon"),
            (ImportanceConfig { gamma: 0.0, ..c.clone() }, "gamma"),
            (ImportanceConfig { confidence_level: 1.0, ..c.clone() }, "confidence_level"),
            (ImportanceConfig { log_weight_clip: Some(0.0), ..c.clone() }, "log_weight_clip"),
            (ImportanceConfig { log_weight_clip: Some(f64::INFINITY), ..c.clone() }, "log_weight_clip"),
            (ImportanceConfig { interval_method: IntervalMethod::OrderStatistics, ..c.clone() }, "interval_method"),
        ] {
            match importance_sampling(&d, &standard_normal_policy(), &bad) {
                Err(EvaluationError::InvalidConfig { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{field}: {other:?}"),
            }
        }
        let one = d.select_episodes(&[0]);
        let err = importance_sampling(&one, &standard_normal_policy(), &c).unwrap_err();
        assert!(matches!(err, EvaluationError::InvalidConfig { field: "dataset", .. }));
    }
}
