//! The doubly robust estimator's control variates from a transition model: the target's
//! `Q(s_k, a_k, H − t)` and `V(s'_k, H − t − 1)` at every logged step before `H`, and `V(s₀, H)`
//! of every episode, each the mean return of Monte Carlo rollouts of the target in the model.
//!
//! With them, [`crate::doubly_robust`] is the model-based estimate corrected by the importance
//! weighted one-step errors the model makes on the logged transitions: where the weights are
//! informative the model's bias cancels, where the model is exact the weights' noise does.

use ope_core::seeding::{stream_rng, Stream};
use ope_core::{ControlFlow, Dataset, EpisodeEnd, Policy, TransitionModel};
use rand::rngs::StdRng;
use rand::Rng;

use crate::rollout::{check_policy_and_starts, check_step_output, retain_live_rows};
use crate::{ControlVariates, EvaluationError};

/// Settings of [`model_control_variates`].
#[derive(Debug, Clone, PartialEq)]
pub struct ModelControlConfig {
    /// The horizon `H` of the estimate.
    pub horizon: u32,
    /// Its discount `γ` in (0, 1].
    pub gamma: f64,
    /// Rollouts per value (at least 1): rollout `j` of value `p` runs in ensemble member
    /// `(p · rollouts + j) mod K`.
    pub rollouts_per_value: u32,
    /// Rollouts stepped together (one model call per step and batch).
    pub batch_size: usize,
    /// Seed of the policy noise, model noise and termination draws.
    pub seed: u64,
}

/// How far [`model_control_variates`] has come, in rollouts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlProgress {
    /// Rollouts finished.
    pub rollouts_done: u64,
    /// Rollouts in all.
    pub rollouts_total: u64,
}

/// Where a value's rollouts start and what they estimate.
#[derive(Debug, Clone, Copy)]
enum Value {
    /// `q[k]`: from the logged `s_k`, the logged `a_k` first.
    Q(usize),
    /// `v_next[k]`: from the logged `s'_k`.
    Next(usize),
    /// `v_start[e]`: from episode `e`'s first state, step `k`.
    Start { episode: usize, k: usize },
}

/// One value to estimate and its number of steps.
struct Point {
    value: Value,
    horizon: u32,
}

/// The values to estimate for `dataset` at `horizon`.
fn points(dataset: &Dataset, horizon: u32) -> Vec<Point> {
    let h = horizon as usize;
    let mut points = Vec::new();
    for e in 0..dataset.episode_count() {
        let range = dataset.episode_range(e);
        points.push(Point { value: Value::Start { episode: e, k: range.start }, horizon });
        let last = range.end - 1;
        for (t, k) in range.enumerate().take(h) {
            let remaining = (h - t) as u32;
            points.push(Point { value: Value::Q(k), horizon: remaining });
            let terminal = k == last && dataset.episode_end(e) == Some(EpisodeEnd::Terminal);
            if remaining > 1 && !terminal {
                points.push(Point { value: Value::Next(k), horizon: remaining - 1 });
            }
        }
    }
    points
}

/// How many values [`model_control_variates`] estimates for `dataset` at `horizon` (each by
/// `rollouts_per_value` rollouts): one `Q` per logged step before `H`, one `V(s')` per such step
/// but the last before `H` and a terminal one, and one `V(s₀)` per episode.
pub fn control_value_count(dataset: &Dataset, horizon: u32) -> usize {
    points(dataset, horizon).len()
}

/// The control variates of `target` on `dataset` at `config.horizon` and `config.gamma`,
/// indexed as [`ControlVariates`] says, from rollouts in the ensemble `members` (a single model
/// is an ensemble of one). `on_progress` runs after every batch; [`ControlFlow::Stop`] cancels.
pub fn model_control_variates(
    members: &[&dyn TransitionModel],
    target: &mut dyn Policy,
    dataset: &Dataset,
    config: &ModelControlConfig,
    on_progress: &mut dyn FnMut(&ControlProgress) -> ControlFlow,
) -> Result<ControlVariates, EvaluationError> {
    let invalid = |field, reason: &str| EvaluationError::InvalidConfig { field, reason: reason.to_string() };
    let Some(first) = members.first() else { return Err(invalid("members", "no model to roll out in")) };
    if config.horizon == 0 {
        return Err(invalid("horizon", "must be at least 1"));
    }
    if !(config.gamma > 0.0 && config.gamma <= 1.0) {
        return Err(invalid("gamma", "must be in (0, 1]"));
    }
    if config.rollouts_per_value == 0 || config.batch_size == 0 {
        return Err(invalid("rollouts", "at least one rollout per value, in batches of at least one"));
    }
    check_policy_and_starts(*first, target, &dataset.observations)?;
    if (dataset.observation_dim, dataset.action_dim) != (first.observation_dim(), first.action_dim()) {
        return Err(invalid("dataset", "its observation and action dimensions are not the model's"));
    }

    let points = points(dataset, config.horizon);

    let (od, ad, k_members) = (dataset.observation_dim, dataset.action_dim, members.len());
    let m = config.rollouts_per_value as usize;
    // Every rollout, by member, longest first so that a batch's rows end together.
    let mut by_member: Vec<Vec<(usize, u32)>> = vec![Vec::new(); k_members];
    for (p, point) in points.iter().enumerate() {
        for j in 0..m {
            by_member[(p * m + j) % k_members].push((p, point.horizon));
        }
    }
    let total = (points.len() * m) as u64;
    let mut sums = vec![0.0f64; points.len()];
    let mut done = 0u64;
    for (member, rollouts) in by_member.iter_mut().enumerate() {
        rollouts.sort_by_key(|&(_, horizon)| std::cmp::Reverse(horizon));
        let mut rng = stream_rng(config.seed, Stream::Rollout, member as u64);
        for batch in rollouts.chunks(config.batch_size) {
            let mut rows = RowBatch::with_capacity(batch.len(), od, ad);
            for &(p, horizon) in batch {
                let (obs, action) = match points[p].value {
                    Value::Q(k) => {
                        (&dataset.observations[k * od..(k + 1) * od], Some(&dataset.actions[k * ad..(k + 1) * ad]))
                    }
                    Value::Next(k) => (&dataset.next_observations[k * od..(k + 1) * od], None),
                    Value::Start { k, .. } => (&dataset.observations[k * od..(k + 1) * od], None),
                };
                rows.push(obs, action, horizon);
            }
            let returns = rows.run(members[member], target, config.gamma, &mut rng)?;
            for (&(p, _), r) in batch.iter().zip(returns) {
                if !r.is_finite() {
                    return Err(EvaluationError::NonFiniteReturn { rollout: done });
                }
                sums[p] += r;
            }
            done += batch.len() as u64;
            if on_progress(&ControlProgress { rollouts_done: done, rollouts_total: total }) == ControlFlow::Stop {
                return Err(EvaluationError::Cancelled);
            }
        }
    }

    let steps = dataset.len();
    let mut control =
        ControlVariates { q: vec![0.0; steps], v_next: vec![0.0; steps], v_start: vec![0.0; dataset.episode_count()] };
    for (point, sum) in points.iter().zip(sums) {
        let mean = sum / m as f64;
        match point.value {
            Value::Q(k) => control.q[k] = mean,
            Value::Next(k) => control.v_next[k] = mean,
            Value::Start { episode, .. } => control.v_start[episode] = mean,
        }
    }
    Ok(control)
}

/// Rollouts with their own start states, horizons and (optionally) forced first actions.
struct RowBatch {
    obs: Vec<f32>,
    first_actions: Vec<f32>,
    forced: Vec<bool>,
    horizons: Vec<u32>,
    od: usize,
    ad: usize,
}

impl RowBatch {
    fn with_capacity(rows: usize, od: usize, ad: usize) -> RowBatch {
        RowBatch {
            obs: Vec::with_capacity(rows * od),
            first_actions: Vec::with_capacity(rows * ad),
            forced: Vec::with_capacity(rows),
            horizons: Vec::with_capacity(rows),
            od,
            ad,
        }
    }

    fn push(&mut self, obs: &[f32], first_action: Option<&[f32]>, horizon: u32) {
        self.obs.extend_from_slice(obs);
        match first_action {
            Some(a) => self.first_actions.extend_from_slice(a),
            None => self.first_actions.extend(std::iter::repeat_n(0.0, self.ad)),
        }
        self.forced.push(first_action.is_some());
        self.horizons.push(horizon);
    }

    /// The discounted return of every row; a row stops at its horizon or when it terminates, and
    /// stopped rows leave the batch.
    fn run(
        self,
        model: &dyn TransitionModel,
        policy: &mut dyn Policy,
        gamma: f64,
        rng: &mut StdRng,
    ) -> Result<Vec<f64>, EvaluationError> {
        let RowBatch { mut obs, first_actions, forced, horizons, od, ad } = self;
        let count = horizons.len();
        let mut returns = vec![0.0f64; count];
        let mut alive: Vec<usize> = (0..count).collect();
        let longest = horizons.iter().copied().max().unwrap_or(0);
        let mut discount = 1.0f64;
        for step in 0..longest {
            let rows = alive.len();
            if rows == 0 {
                break;
            }
            let mut actions = policy.act(&obs, rng)?;
            if actions.len() != rows * ad {
                return Err(EvaluationError::PolicyOutput { rows, got: actions.len(), expected: rows * ad });
            }
            if step == 0 {
                for (row, &r) in alive.iter().enumerate() {
                    if forced[r] {
                        actions[row * ad..(row + 1) * ad].copy_from_slice(&first_actions[r * ad..(r + 1) * ad]);
                    }
                }
            }
            let out = model.step(&obs, &actions, rng)?;
            check_step_output(&out, rows, od, step)?;
            let mut next = out.next_observations;
            retain_live_rows(&mut next, &mut alive, od, |k, r| {
                returns[r] += discount * out.rewards[k] as f64;
                rng.random::<f32>() < out.terminal_probs[k] || horizons[r] <= step + 1
            });
            obs = next;
            discount *= gamma;
        }
        Ok(returns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ope_core::{MlpPolicy, ModelError, StepOutput};

    /// s' = s, r = 1, never terminates: every value is its number of steps.
    struct Still;

    impl TransitionModel for Still {
        fn kind(&self) -> &str {
            "still"
        }
        fn observation_dim(&self) -> usize {
            1
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn step(&self, obs: &[f32], _: &[f32], _: &mut dyn rand::RngCore) -> Result<StepOutput, ModelError> {
            let rows = obs.len();
            Ok(StepOutput {
                next_observations: obs.to_vec(),
                rewards: vec![1.0; rows],
                terminal_probs: vec![0.0; rows],
            })
        }
    }

    /// r = the action, s' = s: `Q(s, a, h) = a + (h − 1)·E_π[a]`, which shows the forced first action.
    struct PaysTheAction;

    impl TransitionModel for PaysTheAction {
        fn kind(&self) -> &str {
            "pays"
        }
        fn observation_dim(&self) -> usize {
            1
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn step(&self, obs: &[f32], actions: &[f32], _: &mut dyn rand::RngCore) -> Result<StepOutput, ModelError> {
            let rows = obs.len();
            Ok(StepOutput {
                next_observations: obs.to_vec(),
                rewards: actions.to_vec(),
                terminal_probs: vec![0.0; rows],
            })
        }
    }

    fn constant_policy(action: f64) -> MlpPolicy {
        MlpPolicy::linear(vec![0.0], vec![1.0], vec![vec![0.0]], vec![action], vec![0.0], vec![-10.0], vec![10.0])
            .unwrap()
    }

    /// Two episodes: 3 steps ending terminal, 4 steps truncated; actions 2 and 5.
    fn dataset() -> Dataset {
        let mut d = Dataset::empty(1, 1, false);
        d.observations = vec![0.0; 7];
        d.next_observations = vec![0.0; 7];
        d.actions = vec![2.0, 2.0, 2.0, 5.0, 5.0, 5.0, 5.0];
        d.rewards = vec![0.0; 7];
        d.terminals = vec![false, false, true, false, false, false, false];
        d.truncations = vec![false, false, false, false, false, false, true];
        d.episode_ids = vec!["a".into(), "b".into()];
        d.episode_offsets = vec![0, 3, 7];
        d
    }

    fn config(horizon: u32, batch_size: usize) -> ModelControlConfig {
        ModelControlConfig { horizon, gamma: 1.0, rollouts_per_value: 2, batch_size, seed: 1 }
    }

    #[test]
    fn values_count_the_steps_left_and_stop_at_terminal_steps_and_the_horizon() {
        let d = dataset();
        for batch_size in [1, 3, 64] {
            let mut progress = Vec::new();
            let c = model_control_variates(
                &[&Still, &Still],
                &mut constant_policy(0.0),
                &d,
                &config(3, batch_size),
                &mut |p| {
                    progress.push(*p);
                    ControlFlow::Continue
                },
            )
            .unwrap();
            // H = 3: t = 0, 1, 2 are read; Q has H − t steps, V(s') H − t − 1 (0 at t = H − 1 and
            // after the terminal step 2); entries at t ≥ H stay 0.
            assert_eq!(c.q, vec![3.0, 2.0, 1.0, 3.0, 2.0, 1.0, 0.0]);
            assert_eq!(c.v_next, vec![2.0, 1.0, 0.0, 2.0, 1.0, 0.0, 0.0]);
            assert_eq!(c.v_start, vec![3.0, 3.0]);
            // 2 starts + 6 Q + 4 V(s') values, 2 rollouts each.
            assert_eq!(progress.last().map(|p| (p.rollouts_done, p.rollouts_total)), Some((24, 24)));
            assert_eq!(control_value_count(&d, 3), 12);
        }
    }

    #[test]
    fn q_takes_the_logged_action_first_and_the_target_after() {
        let c = model_control_variates(
            &[&PaysTheAction],
            &mut constant_policy(1.0),
            &dataset(),
            &config(2, 4),
            &mut |_| ControlFlow::Continue,
        )
        .unwrap();
        assert_eq!(c.q[..2], [2.0 + 1.0, 2.0]);
        assert_eq!(c.q[3..5], [5.0 + 1.0, 5.0]);
        assert_eq!((c.v_next[0], c.v_start[1]), (1.0, 2.0));
    }

    #[test]
    fn bad_settings_and_a_stop_are_errors() {
        let d = dataset();
        let run = |c: &ModelControlConfig, stop: bool| {
            let flow = if stop { ControlFlow::Stop } else { ControlFlow::Continue };
            model_control_variates(&[&Still], &mut constant_policy(0.0), &d, c, &mut |_| flow)
        };
        assert!(matches!(run(&config(0, 4), false), Err(EvaluationError::InvalidConfig { field: "horizon", .. })));
        let none = ModelControlConfig { rollouts_per_value: 0, ..config(2, 4) };
        assert!(matches!(run(&none, false), Err(EvaluationError::InvalidConfig { field: "rollouts", .. })));
        assert!(matches!(run(&config(2, 4), true), Err(EvaluationError::Cancelled)));
    }
}
