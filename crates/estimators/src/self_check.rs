//! A trained model's self-check on the episodes it never trained on: what a user can learn of its
//! accuracy without any ground truth.
//!
//! - **Behaviour value**: the behaviour policy (fitted to the logged actions by
//!   [`fit_behavior_policy`]) is rolled out in the model from the first state of each window of
//!   `H` steps along the held-out episodes, and its model value compared with the window's logged
//!   return, at each horizon `H` of [`SelfCheckConfig::horizons`]. The comparison is paired (each
//!   window against the model from its own start) and clustered by episode, so neither the spread
//!   of start states nor the few episodes' return noise swamps it. The behaviour policy is the one policy whose true
//!   value the data itself shows, so a gap here is model error a user can see; target policies far
//!   from the behaviour usually see more of it, never less.
//! - **Transitions**: the energy score of sampled next states against the logged ones (in units of
//!   each dimension's spread of `s' − s`), beside the score of a predictor that ignores `(s, a)`
//!   and draws the change `s' − s` of another held-out transition: a model that does not beat it
//!   has learned nothing of the dynamics. Also the error of the mean sampled reward.
//! - **Termination**: the model's termination probabilities against the logged terminal flags
//!   (Brier score, log loss, AUC, predicted and observed rates).
//!
//! A model that selected its weights on the same held-out episodes (early stopping) has seen
//! them through that choice, so the check is slightly optimistic; it is still data the model
//! never fitted.

use std::time::Instant;

use ope_core::seeding::{stream_rng, Stream};
use ope_core::{student_t_quantile, BinaryScores, ControlFlow, Dataset, EpisodeEnd, RunningMoments, TransitionModel};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::{fit_behavior_policy, returns_from_each_start, EvaluationError, RolloutConfig};

/// Settings of a self-check.
#[derive(Debug, Clone, PartialEq)]
pub struct SelfCheckConfig {
    /// Horizons of the behaviour-value comparison; each is capped at the longest held-out episode.
    pub horizons: Vec<u32>,
    /// Discount of the behaviour-value comparison.
    pub gamma: f64,
    /// Model rollouts of the behaviour policy per horizon, spread evenly over the windows (at
    /// least one per window and member).
    pub rollouts: u64,
    /// Held-out transitions whose next state is sampled for the energy score (evenly spaced).
    pub scored_transitions: usize,
    /// Next states sampled per scored transition (at least 2).
    pub samples_per_transition: usize,
    /// Held-out transitions whose termination probability is scored (evenly spaced): more than
    /// the energy score's, since terminal steps are rare.
    pub termination_transitions: usize,
    /// Seed of every draw.
    pub seed: u64,
    /// Level of the intervals.
    pub confidence_level: f64,
}

impl Default for SelfCheckConfig {
    /// Horizons 50 and 200 (the evaluation default) at γ = 0.99, 200 rollouts each (the logged
    /// side, one return per window, is the noisier one by far), 1024
    /// transitions × 8 samples, up to 20 000 transitions for termination, 95% intervals.
    fn default() -> Self {
        SelfCheckConfig {
            horizons: vec![50, 200],
            gamma: 0.99,
            rollouts: 200,
            scored_transitions: 1024,
            samples_per_transition: 8,
            termination_transitions: 20_000,
            seed: 0,
            confidence_level: 0.95,
        }
    }
}

/// A mean with its standard error and interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanWithInterval {
    /// The mean.
    pub mean: f64,
    /// Its standard error.
    pub standard_error: f64,
    /// Lower end of the interval.
    pub low: f64,
    /// Upper end of the interval.
    pub high: f64,
}

/// The behaviour policy's value in the model against its logged return, at one horizon.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BehaviorValueCheck {
    /// Horizon `H`.
    pub horizon: u32,
    /// Discount `γ`.
    pub gamma: f64,
    /// Compared episodes with at least one window: held-out ones (for an ensemble checked on
    /// [`CheckedEpisodes::PerMember`], also its members' out-of-bag ones).
    pub episodes: usize,
    /// Windows compared: consecutive stretches of `H` steps along those episodes, each fully
    /// logged or ended by a terminal step (0 in checks stored before windows existed, which
    /// compared each episode's first `H` steps).
    #[serde(default)]
    pub windows: usize,
    /// Mean logged return `Σ_{t<H} γ^t r_t` of the windows, with a t-interval clustered by
    /// episode.
    pub logged: MeanWithInterval,
    /// Mean of the model's value of the behaviour policy from each window's first state (for an
    /// ensemble, the average of the members compared on the window's episode), the same
    /// clustered interval.
    pub model: MeanWithInterval,
    /// Mean of `model − logged` window by window, with its clustered t-interval: paired by start
    /// state, the spread of start states cancels. An interval that excludes 0 shows model error
    /// beyond the noise of this check.
    pub difference: MeanWithInterval,
    /// `difference / |logged|`, when the logged mean is not 0.
    pub relative_difference: Option<f64>,
}

/// How well sampled next states and rewards match held-out transitions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TransitionCheck {
    /// Transitions scored.
    pub transitions: usize,
    /// Next states sampled per transition.
    pub samples_per_transition: usize,
    /// Mean energy score of the sampled next states (lower is better, 0 is exact), each
    /// dimension divided by the standard deviation of `s' − s` over the scored transitions.
    pub energy_score: f64,
    /// The same score for draws of `s + (s'_j − s_j)` with `j` another scored transition: what a
    /// model that ignores `(s, a)` would get.
    pub marginal_energy_score: f64,
    /// Root mean square error of the mean sampled reward, divided by the standard deviation of the
    /// logged rewards of the scored transitions.
    pub relative_reward_rmse: f64,
}

/// What [`self_check`] found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SelfCheck {
    /// Held-out episodes the transitions and termination were scored on: the episodes no member
    /// trained on (the validation split).
    pub held_out_episodes: usize,
    /// The behaviour policy rolled out.
    pub behavior_policy: String,
    /// The behaviour-value comparison, one entry per horizon.
    pub behavior_value: Vec<BehaviorValueCheck>,
    /// Next-state and reward accuracy.
    pub transitions: TransitionCheck,
    /// Termination probabilities against the logged terminal flags.
    pub termination: BinaryScores,
    /// Level of every interval.
    pub confidence_level: f64,
    /// Wall time of the check in seconds.
    pub wall_time_s: f64,
}

/// Rows per model call when scoring transitions: the rollout engine's batch size.
const SCORING_BATCH: usize = RolloutConfig::DEFAULT_BATCH_SIZE;

/// Runs the self-check of the model `members` (one, or a bootstrap ensemble) on the `episodes`
/// of `dataset` its members never trained on: the behaviour-value comparison on each member's
/// own, the transition and termination scores on the episodes no member trained on (for an
/// ensemble checked on [`CheckedEpisodes::PerMember`], those every list holds: the validation
/// split, and any training episode no resample drew). `should_stop` is polled between batches;
/// `true` cancels with [`EvaluationError::Cancelled`].
pub fn self_check(
    members: &[&dyn TransitionModel],
    dataset: &Dataset,
    episodes: CheckedEpisodes,
    config: &SelfCheckConfig,
    should_stop: &mut dyn FnMut() -> bool,
) -> Result<SelfCheck, EvaluationError> {
    let started = Instant::now();
    let invalid = |field, reason: String| EvaluationError::InvalidConfig { field, reason };
    if let CheckedEpisodes::PerMember(lists) = episodes {
        if lists.len() != members.len() {
            return Err(invalid(
                "episodes",
                format!("{} lists of checked episodes for {} members", lists.len(), members.len()),
            ));
        }
    }
    let held_out = episodes.common();
    if held_out.is_empty() {
        return Err(invalid("held_out", "a self-check needs at least one episode no member trained on".into()));
    }
    if config.samples_per_transition < 2 {
        return Err(invalid("samples_per_transition", "must be at least 2 for an energy score".into()));
    }
    let behavior = fit_behavior_policy(dataset)?;
    let mut behavior_value = Vec::with_capacity(config.horizons.len());
    let longest = episodes.union().iter().map(|&e| dataset.episode_range(e).len()).max().unwrap_or(0) as u32;
    let mut horizons: Vec<u32> = config.horizons.iter().map(|&h| h.min(longest)).filter(|&h| h > 0).collect();
    horizons.dedup();
    for (index, &horizon) in horizons.iter().enumerate() {
        let check_config = BehaviorCheckConfig {
            horizon,
            gamma: config.gamma,
            rollouts: config.rollouts,
            seed: ope_core::seeding::stream_seed(config.seed, Stream::SelfCheck, index as u64),
            confidence_level: config.confidence_level,
            // A diagnosis of the model along the held-out episodes.
            windows: CheckWindows::Tiled,
        };
        let mut on_progress = |_done: u64| if should_stop() { ControlFlow::Stop } else { ControlFlow::Continue };
        if let Some(check) =
            behavior_value_check(members, dataset, episodes, &behavior.policy, &check_config, &mut on_progress)?
        {
            behavior_value.push(check);
        }
    }

    let transitions_held_out: Vec<usize> = held_out.iter().flat_map(|&e| dataset.episode_range(e)).collect();
    let transitions = transition_check(members, dataset, &transitions_held_out, config, should_stop)?;
    let termination = termination_check(members, dataset, &transitions_held_out, config, should_stop)?;
    Ok(SelfCheck {
        held_out_episodes: held_out.len(),
        behavior_policy: format!(
            "censored linear-Gaussian, fitted by maximum likelihood to the logged actions (noise std per action \
             dimension {:?}, mean log-likelihood per step {:.4})",
            behavior.summary.noise_std.iter().map(|s| (s * 1e4).round() / 1e4).collect::<Vec<_>>(),
            behavior.summary.mean_log_likelihood
        ),
        behavior_value,
        transitions,
        termination,
        confidence_level: config.confidence_level,
        wall_time_s: started.elapsed().as_secs_f64(),
    })
}

/// Settings of one behaviour-value comparison ([`behavior_value_check`]).
#[derive(Debug, Clone, PartialEq)]
pub struct BehaviorCheckConfig {
    /// Horizon `H` of the windows and the rollouts.
    pub horizon: u32,
    /// Discount `γ`.
    pub gamma: f64,
    /// Model rollouts, spread evenly over the windows (at least one per window and member; the
    /// windows are evenly thinned to this many when there are more).
    pub rollouts: u64,
    /// Seed of the rollouts.
    pub seed: u64,
    /// Level of the intervals.
    pub confidence_level: f64,
    /// Where the windows start.
    pub windows: CheckWindows,
}

/// Where the windows of a behaviour-value comparison start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CheckWindows {
    /// At each episode's first state only: the start states of an evaluation from the dataset's
    /// episode starts, so the comparison measures the model's error where such an evaluation
    /// starts. Later windows start in states the episodes reached (on HalfCheetah-v5, a cheetah
    /// already flipped on its back) and miss the error the model makes on the way there.
    EpisodeStarts,
    /// Every `H` steps along each episode: more windows per episode (their average has less of
    /// the logged returns' noise), from the states the data visits, for a diagnosis of the model
    /// along the data or an evaluation from other start states.
    Tiled,
}

/// The episodes of the logged data each member of a model is compared on: episodes it never
/// trained on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CheckedEpisodes<'a> {
    /// The same held-out episodes for every member: a single model's validation split, or an
    /// ensemble's where its members' resamples are not known.
    Shared(&'a [usize]),
    /// One list per member, in the members' order: the validation split and the training episodes
    /// that member's bootstrap resample left out (its out-of-bag episodes). Every episode some
    /// member never trained on is compared, by the members that did not train on it, so the
    /// logged side of the comparison averages over several times the validation split's episodes.
    PerMember(&'a [Vec<usize>]),
}

impl CheckedEpisodes<'_> {
    /// Every episode some member is compared on: a shared list as given, per-member lists
    /// merged in ascending order.
    fn union(&self) -> Vec<usize> {
        match self {
            CheckedEpisodes::Shared(episodes) => episodes.to_vec(),
            CheckedEpisodes::PerMember(lists) => {
                let all: std::collections::BTreeSet<usize> = lists.iter().flatten().copied().collect();
                all.into_iter().collect()
            }
        }
    }

    /// The episodes every member is compared on (no member trained on them): a shared list as
    /// given, else those in every per-member list, in ascending order.
    fn common(&self) -> Vec<usize> {
        match self {
            CheckedEpisodes::Shared(episodes) => episodes.to_vec(),
            CheckedEpisodes::PerMember(lists) => {
                let in_all = |e: &usize| lists.iter().all(|list| list.contains(e));
                let first: std::collections::BTreeSet<usize> =
                    lists.first().into_iter().flatten().copied().filter(in_all).collect();
                first.into_iter().collect()
            }
        }
    }
}

/// What [`behavior_value_check`] will roll out: the windows, for each member the windows of its
/// episodes (indices into the windows), and the rollouts per member and window.
struct CheckPlan {
    windows: Vec<Window>,
    by_member: Vec<Vec<usize>>,
    copies: usize,
}

impl CheckPlan {
    fn rollouts(&self) -> u64 {
        (self.by_member.iter().map(Vec::len).sum::<usize>() * self.copies) as u64
    }
}

/// The plan of [`behavior_value_check`]; no windows when fewer than two episodes have one.
fn planned_windows(
    dataset: &Dataset,
    episodes: CheckedEpisodes,
    config: &BehaviorCheckConfig,
    members: usize,
) -> CheckPlan {
    let empty = CheckPlan { windows: Vec::new(), by_member: Vec::new(), copies: 0 };
    let mut windows = behavior_windows(dataset, &episodes.union(), config.horizon as usize, config.windows);
    if windows.len() as u64 > config.rollouts {
        // Evenly thinned to the rollout budget, one rollout each.
        let keep = config.rollouts as usize;
        windows = (0..keep).map(|k| windows[k * windows.len() / keep]).collect();
    }
    if compared_episodes(&windows) < 2 {
        return empty;
    }
    let by_member: Vec<Vec<usize>> = match episodes {
        CheckedEpisodes::Shared(_) => vec![(0..windows.len()).collect(); members.max(1)],
        CheckedEpisodes::PerMember(lists) => lists
            .iter()
            .map(|own| {
                let own: std::collections::BTreeSet<usize> = own.iter().copied().collect();
                (0..windows.len()).filter(|&w| own.contains(&windows[w].episode)).collect()
            })
            .collect(),
    };
    let pairs: usize = by_member.iter().map(Vec::len).sum();
    let copies = (config.rollouts as usize).div_ceil(pairs.max(1)).max(1);
    CheckPlan { windows, by_member, copies }
}

/// How many episodes the windows come from: the check's interval is clustered by episode, so it
/// needs two.
fn compared_episodes(windows: &[Window]) -> usize {
    windows.iter().map(|w| w.episode).collect::<std::collections::BTreeSet<_>>().len()
}

/// How many model rollouts [`behavior_value_check`] runs for these inputs (0 when it has too few
/// episodes to compare), for progress reports.
pub fn behavior_check_rollouts(
    dataset: &Dataset,
    episodes: CheckedEpisodes,
    config: &BehaviorCheckConfig,
    members: usize,
) -> u64 {
    planned_windows(dataset, episodes, config, members).rollouts()
}

/// The behaviour policy `behavior` rolled out in the model `members` (one, or an ensemble) from
/// the first state of each window of `H` steps along the `episodes` of `dataset` (each member
/// from the windows of its own), against the windows' logged returns (see the module docs);
/// `None` when fewer than two episodes have a window. A window's model value is the mean over
/// the members that roll it out of their mean return. `on_progress` gets the rollouts done so
/// far, of [`behavior_check_rollouts`], after every batch; [`ControlFlow::Stop`] cancels with
/// [`EvaluationError::Cancelled`].
pub fn behavior_value_check(
    members: &[&dyn TransitionModel],
    dataset: &Dataset,
    episodes: CheckedEpisodes,
    behavior: &ope_core::MlpPolicy,
    config: &BehaviorCheckConfig,
    on_progress: &mut dyn FnMut(u64) -> ControlFlow,
) -> Result<Option<BehaviorValueCheck>, EvaluationError> {
    if let CheckedEpisodes::PerMember(lists) = episodes {
        if lists.len() != members.len() {
            return Err(EvaluationError::InvalidConfig {
                field: "episodes",
                reason: format!("{} lists of checked episodes for {} members", lists.len(), members.len()),
            });
        }
    }
    let plan = planned_windows(dataset, episodes, config, members.len());
    let windows = &plan.windows;
    if windows.is_empty() {
        return Ok(None);
    }
    let logged: Vec<f64> = windows.iter().map(|w| window_return(dataset, w, config.gamma)).collect();
    let (mut sums, mut counts) = (vec![0.0; windows.len()], vec![0usize; windows.len()]);
    let mut done_before = 0u64;
    for (k, (member, own)) in members.iter().zip(&plan.by_member).enumerate() {
        if own.is_empty() {
            continue;
        }
        let member_config = RolloutConfig {
            horizon: config.horizon,
            gamma: config.gamma,
            seed: ope_core::seeding::stream_seed(config.seed, Stream::Member, k as u64),
            confidence_level: config.confidence_level,
            ..RolloutConfig::default()
        };
        let starts: Vec<f32> = own.iter().flat_map(|&w| dataset.observation(windows[w].first).to_vec()).collect();
        let mut policy = behavior.clone();
        let returns = returns_from_each_start(*member, &mut policy, &starts, plan.copies, &member_config, &mut |p| {
            on_progress(done_before + p.rollouts_done)
        })?;
        for (&w, window) in own.iter().zip(returns.chunks_exact(plan.copies)) {
            sums[w] += window.iter().sum::<f64>() / plan.copies as f64;
            counts[w] += 1;
        }
        done_before += (own.len() * plan.copies) as u64;
    }
    let model: Vec<f64> = sums.iter().zip(&counts).map(|(s, &c)| s / c as f64).collect();
    let clusters: Vec<usize> = windows.iter().map(|w| w.episode).collect();
    let differences: Vec<f64> = model.iter().zip(&logged).map(|(m, g)| m - g).collect();
    let level = config.confidence_level;
    let logged = clustered_mean(&logged, &clusters, level);
    let difference = clustered_mean(&differences, &clusters, level);
    Ok(Some(BehaviorValueCheck {
        horizon: config.horizon,
        gamma: config.gamma,
        episodes: compared_episodes(windows),
        windows: windows.len(),
        logged,
        model: clustered_mean(&model, &clusters, level),
        difference,
        relative_difference: (logged.mean != 0.0).then(|| difference.mean / logged.mean.abs()),
    }))
}

/// A stretch of a held-out episode whose logged return the model's is compared with.
#[derive(Clone, Copy)]
struct Window {
    /// Index of the episode (a cluster of the comparison's interval).
    episode: usize,
    /// Its first step, as a dataset row.
    first: usize,
    /// Its logged steps: the horizon, or fewer where the episode terminated first.
    len: usize,
}

/// Consecutive windows of `horizon` steps along each held-out episode, starting at its first
/// step (only that one with [`CheckWindows::EpisodeStarts`]): every window whose return the log
/// shows, i.e. fully logged or cut short by a terminal step (after which the return is 0), not by
/// truncation. The windows of one episode do not overlap.
fn behavior_windows(dataset: &Dataset, held_out: &[usize], horizon: usize, starts: CheckWindows) -> Vec<Window> {
    let mut windows = Vec::new();
    for &episode in held_out {
        let range = dataset.episode_range(episode);
        let terminal = dataset.episode_end(episode) == Some(EpisodeEnd::Terminal);
        let offsets = match starts {
            CheckWindows::EpisodeStarts => 0..range.len().min(1),
            CheckWindows::Tiled => 0..range.len(),
        };
        for offset in offsets.step_by(horizon) {
            let len = horizon.min(range.len() - offset);
            if len == horizon || terminal {
                windows.push(Window { episode, first: range.start + offset, len });
            }
        }
    }
    windows
}

/// `Σ_{t<len} γ^t r_t` over a window's logged steps.
fn window_return(dataset: &Dataset, window: &Window, gamma: f64) -> f64 {
    let mut discount = 1.0;
    let mut total = 0.0;
    for &r in &dataset.rewards[window.first..window.first + window.len] {
        total += discount * r as f64;
        discount *= gamma;
    }
    total
}

/// The mean of `values` with a t-interval clustered by `clusters` (sorted or not): windows of
/// one episode share its noise, so the standard error sums deviations within each episode first,
/// `se² = C/(C−1) · Σ_c (Σ_{j∈c} (x_j − x̄))² / J²`, on `C − 1` degrees of freedom for `C`
/// clusters. With one window per episode it is the plain standard error of the mean.
fn clustered_mean(values: &[f64], clusters: &[usize], level: f64) -> MeanWithInterval {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let mut sums = std::collections::BTreeMap::<usize, f64>::new();
    for (&x, &c) in values.iter().zip(clusters) {
        *sums.entry(c).or_default() += x - mean;
    }
    let c = sums.len() as f64;
    let standard_error = (c / (c - 1.0) * sums.values().map(|s| s * s).sum::<f64>()).sqrt() / n;
    let half = student_t_quantile((1.0 + level) / 2.0, c - 1.0) * standard_error;
    MeanWithInterval { mean, standard_error, low: mean - half, high: mean + half }
}

/// Up to `limit` of `rows`, evenly spaced.
fn evenly_spaced(rows: &[usize], limit: usize) -> Vec<usize> {
    if rows.len() <= limit {
        return rows.to_vec();
    }
    (0..limit).map(|k| rows[k * rows.len() / limit]).collect()
}

/// The observations and actions of `rows`, each row `copies` times in a row: one model call
/// samples `copies` transitions of every row.
fn repeated_inputs(dataset: &Dataset, rows: &[usize], copies: usize) -> (Vec<f32>, Vec<f32>) {
    let (od, ad) = (dataset.observation_dim, dataset.action_dim);
    let (mut obs, mut actions) =
        (Vec::with_capacity(rows.len() * copies * od), Vec::with_capacity(rows.len() * copies * ad));
    for &i in rows {
        for _ in 0..copies {
            obs.extend_from_slice(dataset.observation(i));
            actions.extend_from_slice(dataset.action(i));
        }
    }
    (obs, actions)
}

/// The member that scores row block `block`: the members take turns, so an ensemble's score is
/// that of its mixture.
fn member_for<'a>(members: &[&'a dyn TransitionModel], block: usize) -> &'a dyn TransitionModel {
    members[block % members.len()]
}

fn transition_check(
    members: &[&dyn TransitionModel],
    dataset: &Dataset,
    held_out: &[usize],
    config: &SelfCheckConfig,
    should_stop: &mut dyn FnMut() -> bool,
) -> Result<TransitionCheck, EvaluationError> {
    let od = dataset.observation_dim;
    let rows = evenly_spaced(held_out, config.scored_transitions);
    let m = config.samples_per_transition;
    // Standardise by each dimension's spread of s' − s, so that no dimension's units dominate.
    let mut change_moments = vec![RunningMoments::default(); od];
    let mut reward_moments = RunningMoments::default();
    for &i in &rows {
        let (s, next) = (dataset.observation(i), dataset.next_observation(i));
        for d in 0..od {
            change_moments[d].push((next[d] - s[d]) as f64);
        }
        reward_moments.push(dataset.rewards[i] as f64);
    }
    let scale: Vec<f64> = change_moments
        .iter()
        .map(|c| {
            let sd = c.sample_variance().sqrt();
            if sd > 0.0 && sd.is_finite() {
                sd
            } else {
                1.0
            }
        })
        .collect();
    let reward_sd = reward_moments.sample_variance().sqrt();

    let mut rng = stream_rng(config.seed, Stream::SelfCheck, u64::MAX);
    let rows_per_call = (SCORING_BATCH / m).max(1);
    let (mut energy, mut marginal, mut reward_sq) = (0.0, 0.0, 0.0);
    for (block, chunk) in rows.chunks(rows_per_call).enumerate() {
        if should_stop() {
            return Err(EvaluationError::Cancelled);
        }
        let (obs, actions) = repeated_inputs(dataset, chunk, m);
        let out = member_for(members, block).step(&obs, &actions, &mut rng)?;
        crate::rollout::check_len("next_observations", obs.len() / od, out.next_observations.len(), obs.len())?;
        crate::rollout::check_len("rewards", obs.len() / od, out.rewards.len(), chunk.len() * m)?;
        for (k, &i) in chunk.iter().enumerate() {
            let samples = &out.next_observations[k * m * od..(k + 1) * m * od];
            let truth = dataset.next_observation(i);
            energy += energy_score(samples, truth, &scale);
            // The change of a random other scored transition, applied to this state.
            let s = dataset.observation(i);
            let mut baseline = Vec::with_capacity(m * od);
            for _ in 0..m {
                let j = rows[rng.random_range(0..rows.len())];
                let (sj, nj) = (dataset.observation(j), dataset.next_observation(j));
                baseline.extend((0..od).map(|d| s[d] + (nj[d] - sj[d])));
            }
            marginal += energy_score(&baseline, truth, &scale);
            let mean_reward = out.rewards[k * m..(k + 1) * m].iter().map(|&r| r as f64).sum::<f64>() / m as f64;
            reward_sq += (mean_reward - dataset.rewards[i] as f64).powi(2);
        }
    }
    let n = rows.len() as f64;
    let reward_rmse = (reward_sq / n).sqrt();
    Ok(TransitionCheck {
        transitions: rows.len(),
        samples_per_transition: m,
        energy_score: energy / n,
        marginal_energy_score: marginal / n,
        relative_reward_rmse: if reward_sd > 0.0 { reward_rmse / reward_sd } else { reward_rmse },
    })
}

/// The fair energy score `mean_i ‖X_i − y‖ − 1/(2m(m−1)) Σ_{i≠j} ‖X_i − X_j‖` of `m` samples
/// (row-major) against `truth`, each dimension divided by `scale`.
fn energy_score(samples: &[f32], truth: &[f32], scale: &[f64]) -> f64 {
    let od = truth.len();
    let m = samples.len() / od;
    let distance = |a: &[f32], b: &[f32]| -> f64 {
        a.iter().zip(b).zip(scale).map(|((&x, &y), &s)| ((x - y) as f64 / s).powi(2)).sum::<f64>().sqrt()
    };
    let rows: Vec<&[f32]> = samples.chunks_exact(od).collect();
    let to_truth = rows.iter().map(|x| distance(x, truth)).sum::<f64>() / m as f64;
    let mut spread = 0.0;
    for i in 0..m {
        for j in (i + 1)..m {
            spread += distance(rows[i], rows[j]);
        }
    }
    to_truth - spread / (m * (m - 1)) as f64
}

fn termination_check(
    members: &[&dyn TransitionModel],
    dataset: &Dataset,
    held_out: &[usize],
    config: &SelfCheckConfig,
    should_stop: &mut dyn FnMut() -> bool,
) -> Result<BinaryScores, EvaluationError> {
    let rows = evenly_spaced(held_out, config.termination_transitions);
    let mut rng = stream_rng(config.seed, Stream::SelfCheck, u64::MAX - 1);
    let (mut probs, mut labels) = (Vec::with_capacity(rows.len()), Vec::with_capacity(rows.len()));
    for (block, chunk) in rows.chunks(SCORING_BATCH).enumerate() {
        if should_stop() {
            return Err(EvaluationError::Cancelled);
        }
        let (obs, actions) = repeated_inputs(dataset, chunk, 1);
        let out = member_for(members, block).step(&obs, &actions, &mut rng)?;
        crate::rollout::check_len("terminal_probs", chunk.len(), out.terminal_probs.len(), chunk.len())?;
        probs.extend_from_slice(&out.terminal_probs);
        labels.extend(chunk.iter().map(|&i| if dataset.terminals[i] { 1.0f32 } else { 0.0 }));
    }
    Ok(BinaryScores::of(&probs, &labels))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ope_core::{ModelError, StepOutput};
    use ope_envs::{generate_dataset, LinearGaussian};

    /// The reference system's true dynamics with every next state shifted by `bias`: a wrong model.
    struct Biased(LinearGaussian, f32);

    impl TransitionModel for Biased {
        fn kind(&self) -> &str {
            "biased"
        }
        fn observation_dim(&self) -> usize {
            self.0.state_dim()
        }
        fn action_dim(&self) -> usize {
            TransitionModel::action_dim(&self.0)
        }
        fn step(&self, obs: &[f32], actions: &[f32], rng: &mut dyn rand::RngCore) -> Result<StepOutput, ModelError> {
            let mut out = self.0.step(obs, actions, rng)?;
            out.next_observations.iter_mut().for_each(|x| *x += self.1);
            Ok(out)
        }
    }

    /// A behaviour check at H = 20 over windows tiling the episodes.
    fn tiled_check() -> BehaviorCheckConfig {
        BehaviorCheckConfig {
            horizon: 20,
            gamma: 1.0,
            rollouts: 600,
            seed: 3,
            confidence_level: 0.95,
            windows: CheckWindows::Tiled,
        }
    }

    /// The self-check of one model on the episodes `held_out`.
    fn shared_check(
        model: &dyn TransitionModel,
        dataset: &Dataset,
        held_out: &[usize],
        config: &SelfCheckConfig,
    ) -> SelfCheck {
        self_check(&[model], dataset, CheckedEpisodes::Shared(held_out), config, &mut || false).unwrap()
    }

    /// 60 episodes of the demo system's behaviour policy; the system itself is a perfect model.
    fn data() -> (LinearGaussian, Dataset) {
        let env = LinearGaussian::demo();
        let mut behavior = LinearGaussian::demo_policies().behavior.to_mlp().unwrap();
        let dataset = generate_dataset(&env, &mut behavior, 60, 7).unwrap();
        (env, dataset)
    }

    #[test]
    fn a_perfect_model_agrees_with_the_logged_returns_and_beats_the_marginal() {
        let (env, dataset) = data();
        let held_out: Vec<usize> = (0..30).collect();
        let config = SelfCheckConfig { horizons: vec![5, 20], rollouts: 400, ..Default::default() };
        let check = shared_check(&env, &dataset, &held_out, &config);
        assert_eq!(check.held_out_episodes, 30);
        assert_eq!(check.behavior_value.iter().map(|c| c.horizon).collect::<Vec<_>>(), [5, 20]);
        for c in &check.behavior_value {
            // The true model's difference interval covers 0 unless a 5% event happened; with
            // the seeds fixed, this is checked once and stays.
            assert!(c.difference.low <= 0.0 && 0.0 <= c.difference.high, "{c:?}");
            assert_eq!(c.episodes, 30);
        }
        // The true conditional law of s' beats the marginal of the changes.
        let t = check.transitions;
        assert!(t.energy_score < 0.8 * t.marginal_energy_score, "{t:?}");
        assert!(check.termination.rows > 0 && check.termination.positives == 0);
    }

    #[test]
    fn windows_tile_each_episode_and_pairing_cancels_the_start_states() {
        let (env, dataset) = data();
        let length = dataset.episode_range(0).len();
        let held_out: Vec<usize> = (0..30).collect();
        // Truncated episodes: only whole windows, consecutive from the first step.
        let windows = behavior_windows(&dataset, &held_out, 20, CheckWindows::Tiled);
        assert_eq!(windows.len(), 30 * (length / 20));
        assert!(windows.iter().all(|w| w.len == 20));
        assert_eq!(windows[1].first, windows[0].first + 20);
        // From episode starts: one window each, at the episode's first step.
        let starts = behavior_windows(&dataset, &held_out, 20, CheckWindows::EpisodeStarts);
        assert_eq!(starts.len(), 30);
        for (w, &episode) in starts.iter().zip(&held_out) {
            assert_eq!((w.episode, w.first, w.len), (episode, dataset.episode_range(episode).start, 20));
        }
        let config = SelfCheckConfig { horizons: vec![20], rollouts: 4000, ..Default::default() };
        let check = shared_check(&env, &dataset, &held_out, &config);
        let c = &check.behavior_value[0];
        assert_eq!((c.episodes, c.windows), (30, windows.len()));
        // With about 67 rollouts per window the model's side adds little noise, so the paired
        // difference keeps only the logged returns' noise given their start states, while the
        // logged mean also carries the spread of the start states' values. Pairing the wrong
        // windows would add the two spreads instead.
        assert!(c.difference.standard_error < 0.8 * c.logged.standard_error, "{c:?}");
    }

    #[test]
    fn the_behaviour_check_reports_its_rollouts_over_all_members_and_a_stop_cancels() {
        let (env, dataset) = data();
        let held_out: Vec<usize> = (0..10).collect();
        let members = [&env as &dyn TransitionModel, &env as &dyn TransitionModel];
        let behavior = fit_behavior_policy(&dataset).unwrap().policy;
        let config = tiled_check();
        let total = behavior_check_rollouts(&dataset, CheckedEpisodes::Shared(&held_out), &config, members.len());
        let mut reports = Vec::new();
        let check = behavior_value_check(
            &members,
            &dataset,
            CheckedEpisodes::Shared(&held_out),
            &behavior,
            &config,
            &mut |done| {
                reports.push(done);
                ControlFlow::Continue
            },
        )
        .unwrap();
        assert!(check.is_some());
        // The second member's reports continue from the first's total, up to the planned count.
        assert!(reports.len() >= 2 && reports.windows(2).all(|w| w[0] < w[1]), "{reports:?}");
        assert!(reports.contains(&(total / 2)), "{reports:?} of {total}");
        assert_eq!(reports.last(), Some(&total));
        let stopped = behavior_value_check(
            &members,
            &dataset,
            CheckedEpisodes::Shared(&held_out),
            &behavior,
            &config,
            &mut |_| ControlFlow::Stop,
        );
        assert!(matches!(stopped, Err(EvaluationError::Cancelled)), "{stopped:?}");
    }

    #[test]
    fn each_member_is_compared_only_on_its_own_episodes() {
        let (env, dataset) = data();
        let behavior = fit_behavior_policy(&dataset).unwrap().policy;
        let config = BehaviorCheckConfig { windows: CheckWindows::EpisodeStarts, ..tiled_check() };
        // The exact model on episodes 0..20, a model 1.0 too high per step on 20..40 (and both on
        // the shared 40..45): the difference is the biased member's share, window by window.
        let biased = Biased(env.clone(), 1.0);
        let members = [&env as &dyn TransitionModel, &biased as &dyn TransitionModel];
        let lists = vec![(0..20).chain(40..45).collect::<Vec<usize>>(), (20..45).collect()];
        let episodes = CheckedEpisodes::PerMember(&lists);
        let planned = behavior_check_rollouts(&dataset, episodes, &config, 2);
        let mut done = 0;
        let check = behavior_value_check(&members, &dataset, episodes, &behavior, &config, &mut |d| {
            done = d;
            ControlFlow::Continue
        })
        .unwrap()
        .unwrap();
        assert_eq!((check.episodes, check.windows), (45, 45));
        // 50 windows rolled (25 per member), 12 rollouts each, reported to the end.
        assert_eq!((planned, done), (600, 600));
        // Episodes 20..40 carry the biased member's whole error, 40..45 half of it, 0..20 none.
        let only_biased = behavior_value_check(
            &[&biased as &dyn TransitionModel],
            &dataset,
            CheckedEpisodes::Shared(&lists[1]),
            &behavior,
            &config,
            &mut |_| ControlFlow::Continue,
        )
        .unwrap()
        .unwrap();
        let bias = only_biased.difference;
        assert!(bias.low > 0.0 || bias.high < 0.0, "the shifted model must be visibly off: {bias:?}");
        let expected = (20.0 + 5.0 / 2.0) * bias.mean / 45.0;
        let tolerance = 4.0 * (check.difference.standard_error + bias.standard_error);
        assert!((check.difference.mean - expected).abs() < tolerance, "{check:?}, expected about {expected}");
        // Had the biased member rolled every window, the difference would be its own.
        assert!((check.difference.mean - bias.mean).abs() > tolerance, "{check:?} against {bias:?}");
        let mismatched =
            behavior_value_check(&members[..1], &dataset, episodes, &behavior, &config, &mut |_| ControlFlow::Continue);
        assert!(matches!(mismatched, Err(EvaluationError::InvalidConfig { field: "episodes", .. })), "{mismatched:?}");
    }

    #[test]
    fn a_check_whose_windows_come_from_one_episode_plans_no_rollouts() {
        let (env, dataset) = data();
        let behavior = fit_behavior_policy(&dataset).unwrap().policy;
        let config = tiled_check();
        let run = |held_out: &[usize], config: &BehaviorCheckConfig| {
            let planned = behavior_check_rollouts(&dataset, CheckedEpisodes::Shared(held_out), config, 1);
            let check = behavior_value_check(
                &[&env as &dyn TransitionModel],
                &dataset,
                CheckedEpisodes::Shared(held_out),
                &behavior,
                config,
                &mut |_| ControlFlow::Continue,
            )
            .unwrap();
            (planned, check.is_some())
        };
        // Many windows of one episode are one cluster: no interval, so nothing to plan.
        assert_eq!(run(&[4], &config), (0, false));
        assert_eq!(
            run(&[4], &BehaviorCheckConfig { windows: CheckWindows::EpisodeStarts, ..config.clone() }),
            (0, false)
        );
        // A budget of one rollout thins two episodes' windows to one.
        assert_eq!(run(&[4, 5], &BehaviorCheckConfig { rollouts: 1, ..config.clone() }), (0, false));
        let (planned, ran) = run(&[4, 5], &config);
        assert!(planned >= 600 && ran, "{planned}");
    }

    #[test]
    fn clustered_standard_errors_sum_deviations_within_each_cluster() {
        // One value per cluster: the plain standard error of the mean, sd/√n.
        let plain = clustered_mean(&[1.0, 2.0, 3.0, 6.0], &[0, 1, 2, 3], 0.95);
        let sd = (((1.0f64 - 3.0).powi(2) + 1.0 + 0.0 + 9.0) / 3.0).sqrt();
        assert!((plain.mean - 3.0).abs() < 1e-12 && (plain.standard_error - sd / 2.0).abs() < 1e-12, "{plain:?}");
        // Clusters {1, 2} and {3, 6}: deviation sums −3 and +3, so se² = 2/1 · 18 / 16.
        let clustered = clustered_mean(&[1.0, 2.0, 3.0, 6.0], &[4, 4, 9, 9], 0.95);
        assert!((clustered.standard_error - (2.0f64 * 18.0 / 16.0).sqrt()).abs() < 1e-12, "{clustered:?}");
        let t = student_t_quantile(0.975, 1.0);
        assert!((clustered.high - 3.0 - t * clustered.standard_error).abs() < 1e-12);
    }

    #[test]
    fn a_biased_model_shows_its_error_in_every_part_of_the_check() {
        let (env, dataset) = data();
        let held_out: Vec<usize> = (0..30).collect();
        let config = SelfCheckConfig { horizons: vec![20], rollouts: 400, ..Default::default() };
        let truth = shared_check(&env, &dataset, &held_out, &config);
        let biased = shared_check(&Biased(env.clone(), 1.0), &dataset, &held_out, &config);
        let c = &biased.behavior_value[0];
        assert!(c.difference.high < 0.0 || c.difference.low > 0.0, "a shifted model's value must differ: {c:?}");
        assert!(biased.transitions.energy_score > truth.transitions.energy_score + 0.1, "{biased:?}");
    }

    #[test]
    fn horizons_are_capped_at_the_longest_episode_and_a_stop_cancels() {
        let (env, dataset) = data();
        let longest = dataset.episode_range(0).len() as u32;
        let config = SelfCheckConfig { horizons: vec![longest + 50], rollouts: 50, ..Default::default() };
        let check = shared_check(&env, &dataset, &[0, 1, 2], &config);
        // Capped at the longest held-out episode.
        assert_eq!(check.behavior_value[0].horizon, longest);
        let stopped = self_check(
            &[&env as &dyn TransitionModel],
            &dataset,
            CheckedEpisodes::Shared(&[0, 1, 2]),
            &config,
            &mut || true,
        );
        assert!(matches!(stopped, Err(EvaluationError::Cancelled)), "{stopped:?}");
        let none = self_check(&[], &dataset, CheckedEpisodes::Shared(&[]), &config, &mut || false);
        assert!(matches!(none, Err(EvaluationError::InvalidConfig { field: "held_out", .. })));
    }

    #[test]
    fn an_ensembles_check_compares_each_member_on_its_own_episodes_and_scores_the_common_ones() {
        let (env, dataset) = data();
        let members = [&env as &dyn TransitionModel, &env as &dyn TransitionModel];
        // A validation split 0..10 in both lists, and out-of-bag episodes 10..20 and 20..30.
        let lists = vec![(0..20).collect::<Vec<usize>>(), (0..10).chain(20..30).collect()];
        let config = SelfCheckConfig { horizons: vec![20], rollouts: 400, ..Default::default() };
        let check = self_check(&members, &dataset, CheckedEpisodes::PerMember(&lists), &config, &mut || false).unwrap();
        // Transitions and termination on the 10 episodes no member trained on; the behaviour
        // value on all 30 some member never trained on.
        assert_eq!(check.held_out_episodes, 10);
        let validation_rows: usize = (0..10).map(|e| dataset.episode_range(e).len()).sum();
        assert_eq!(check.termination.rows, validation_rows.min(config.termination_transitions));
        assert_eq!(check.behavior_value[0].episodes, 30);
        let mismatched =
            self_check(&members, &dataset, CheckedEpisodes::PerMember(&lists[..1]), &config, &mut || false);
        assert!(matches!(mismatched, Err(EvaluationError::InvalidConfig { field: "episodes", .. })), "{mismatched:?}");
    }
}
