use ope_core::{Dataset, MlpPolicy, Policy, PolicyError};
use rand::rngs::SmallRng;
use rand::{RngCore, SeedableRng};

use crate::error::{invalid, EnvError};

/// The outcome of one environment step.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvStep {
    /// The next state.
    pub state: Vec<f64>,
    /// The reward of the transition.
    pub reward: f64,
    /// Whether the MDP ended (nothing follows, no value after it).
    pub terminal: bool,
}

/// A simulator with known dynamics.
///
/// Environments are stateless: the state is passed in and returned, so one instance serves any
/// number of concurrent rollouts. The state is kept in `f64` (an environment may expose it
/// re-encoded, as the pendulum exposes `[cos θ, sin θ, θ̇]` for `[θ, θ̇]`); policies see
/// [`Environment::observe`]. All randomness comes from the `rng` argument.
pub trait Environment: Send + Sync {
    /// Number of observation values.
    fn observation_dim(&self) -> usize;
    /// Number of action values.
    fn action_dim(&self) -> usize;
    /// Lower and upper action bounds (possibly infinite); actions outside are clipped by `step`.
    fn action_bounds(&self) -> (Vec<f64>, Vec<f64>);
    /// Maximum number of steps of an episode; an episode reaching it is truncated.
    fn time_limit(&self) -> usize;
    /// Draws a start state.
    fn reset(&self, rng: &mut dyn RngCore) -> Vec<f64>;
    /// The observation of `state` (`observation_dim` values).
    fn observe(&self, state: &[f64]) -> Vec<f32> {
        state.iter().map(|&x| x as f32).collect()
    }
    /// One transition from `state` under `action` (`action_dim` values).
    fn step(&self, state: &[f64], action: &[f32], rng: &mut dyn RngCore) -> EnvStep;
}

fn check_shapes<E: Environment + ?Sized, P: Policy + ?Sized>(env: &E, policy: &P) -> Result<(), EnvError> {
    if policy.observation_dim() != env.observation_dim() || policy.action_dim() != env.action_dim() {
        return Err(PolicyError::ShapeMismatch {
            policy_obs: policy.observation_dim(),
            policy_act: policy.action_dim(),
            model_obs: env.observation_dim(),
            model_act: env.action_dim(),
        }
        .into());
    }
    Ok(())
}

/// Rolls out `episodes` episodes of `behavior_policy` up to the time limit and logs them.
///
/// Episode ids are `"0"`, `"1"`, …; the last step of each episode is marked terminal (the MDP
/// ended) or truncated (the time limit). `behavior_log_probs` holds the censored-Gaussian
/// log-density of each executed action, or is `None` when the policy is deterministic.
/// The same `seed` gives the same dataset.
pub fn generate_dataset<E: Environment + ?Sized>(
    env: &E,
    behavior_policy: &mut MlpPolicy,
    episodes: usize,
    seed: u64,
) -> Result<Dataset, EnvError> {
    check_shapes(env, behavior_policy)?;
    if episodes == 0 {
        return Err(invalid("episodes", "at least one episode is needed"));
    }
    if env.time_limit() == 0 {
        return Err(invalid("time_limit", "an episode needs at least one step"));
    }
    let mut rng = SmallRng::seed_from_u64(seed);
    let mut d = Dataset::empty(env.observation_dim(), env.action_dim(), false);
    let mut log_probs = Vec::new();
    for e in 0..episodes {
        let mut state = env.reset(&mut rng);
        let mut obs = env.observe(&state);
        for t in 0..env.time_limit() {
            let action = behavior_policy.act(&obs, &mut rng)?;
            log_probs.push(behavior_policy.log_prob(&obs, &action));
            let out = env.step(&state, &action, &mut rng);
            let next_obs = env.observe(&out.state);
            d.observations.extend_from_slice(&obs);
            d.actions.extend_from_slice(&action);
            d.rewards.push(out.reward as f32);
            d.next_observations.extend_from_slice(&next_obs);
            d.terminals.push(out.terminal);
            d.truncations.push(!out.terminal && t + 1 == env.time_limit());
            if out.terminal {
                break;
            }
            state = out.state;
            obs = next_obs;
        }
        d.episode_ids.push(e.to_string());
        d.episode_offsets.push(d.rewards.len());
    }
    // A deterministic policy has no density: then no step has a log-probability.
    d.behavior_log_probs = log_probs.into_iter().collect();
    Ok(d)
}

/// Ground truth by simulation: the mean and standard error (sample std / √n) over `episodes`
/// on-policy episodes of the discounted return `Σ_{t < min(H, T)} γ^t r_t`, where `T` is the
/// episode length (termination or the time limit, so `horizon` is capped at the time limit).
///
/// All episodes advance together, so the policy acts on one batch per step.
pub fn monte_carlo_value<E: Environment + ?Sized, P: Policy + ?Sized>(
    env: &E,
    policy: &mut P,
    episodes: usize,
    horizon: usize,
    gamma: f64,
    seed: u64,
) -> Result<(f64, f64), EnvError> {
    check_shapes(env, policy)?;
    if episodes < 2 {
        return Err(invalid("episodes", "a standard error needs at least two episodes"));
    }
    if !(0.0..=1.0).contains(&gamma) {
        return Err(invalid("gamma", format!("must lie in [0, 1], got {gamma}")));
    }
    let mut rng = SmallRng::seed_from_u64(seed);
    let mut states: Vec<Vec<f64>> = (0..episodes).map(|_| env.reset(&mut rng)).collect();
    let mut alive: Vec<usize> = (0..episodes).collect();
    let mut returns = vec![0.0f64; episodes];
    let mut discount = 1.0;
    let od = env.observation_dim();
    let ad = env.action_dim();
    let mut obs = Vec::with_capacity(episodes * od);
    for _ in 0..horizon.min(env.time_limit()) {
        if alive.is_empty() {
            break;
        }
        obs.clear();
        for &i in &alive {
            obs.extend_from_slice(&env.observe(&states[i]));
        }
        let actions = policy.act(&obs, &mut rng)?;
        if actions.len() != alive.len() * ad {
            return Err(PolicyError::Failed(format!(
                "expected {} action values, got {}",
                alive.len() * ad,
                actions.len()
            ))
            .into());
        }
        let mut still = Vec::with_capacity(alive.len());
        for (row, &i) in alive.iter().enumerate() {
            let out = env.step(&states[i], &actions[row * ad..(row + 1) * ad], &mut rng);
            returns[i] += discount * out.reward;
            states[i] = out.state;
            if !out.terminal {
                still.push(i);
            }
        }
        alive = still;
        discount *= gamma;
    }
    let n = episodes as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0);
    Ok((mean, (var / n).sqrt()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::LinearGaussian;

    /// Walks `x ← x + 1` from 0 and terminates on reaching 3.
    struct Countdown;

    impl Environment for Countdown {
        fn observation_dim(&self) -> usize {
            1
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn action_bounds(&self) -> (Vec<f64>, Vec<f64>) {
            (vec![-1.0], vec![1.0])
        }
        fn time_limit(&self) -> usize {
            5
        }
        fn reset(&self, _rng: &mut dyn RngCore) -> Vec<f64> {
            vec![0.0]
        }
        fn step(&self, state: &[f64], _action: &[f32], _rng: &mut dyn RngCore) -> EnvStep {
            EnvStep { state: vec![state[0] + 1.0], reward: 1.0, terminal: state[0] + 1.0 >= 3.0 }
        }
    }

    fn deterministic() -> MlpPolicy {
        MlpPolicy::linear(vec![0.0], vec![1.0], vec![vec![0.0]], vec![0.5], vec![0.0], vec![-1.0], vec![1.0]).unwrap()
    }

    #[test]
    fn terminal_episodes_stop_early() {
        let d = generate_dataset(&Countdown, &mut deterministic(), 3, 0).unwrap();
        assert_eq!(d.episode_ids, ["0", "1", "2"]);
        assert_eq!(d.episode_offsets, [0, 3, 6, 9]);
        assert_eq!(d.terminals, [false, false, true].repeat(3));
        assert!(d.truncations.iter().all(|&t| !t));
        assert_eq!(d.observations[..3], [0.0, 1.0, 2.0]);
        assert_eq!(d.next_observations[..3], [1.0, 2.0, 3.0]);
        assert_eq!(d.behavior_log_probs, None, "a deterministic policy has no density");
        // Returns stop at termination (3 steps) even when the horizon is longer.
        let (mean, se) = monte_carlo_value(&Countdown, &mut deterministic(), 4, 100, 0.5, 0).unwrap();
        assert_eq!((mean, se), (1.75, 0.0));
    }

    #[test]
    fn truncated_episodes_carry_log_probs() {
        let env = LinearGaussian::demo();
        let mut behavior = LinearGaussian::demo_policies().behavior.to_mlp().unwrap();
        let d = generate_dataset(&env, &mut behavior, 3, 42).unwrap();
        assert_eq!(d.len(), 150);
        assert_eq!(d.episode_offsets, [0, 50, 100, 150]);
        for i in 0..d.len() {
            assert_eq!(d.truncations[i], i % 50 == 49, "step {i}");
            assert!(!d.terminals[i]);
            if i % 50 != 49 {
                assert_eq!(d.next_observation(i), d.observation(i + 1));
            }
        }
        let lp = d.behavior_log_probs.as_ref().unwrap();
        for i in [0, 77, 149] {
            assert_eq!(lp[i], behavior.log_prob(d.observation(i), d.action(i)).unwrap());
        }
        assert_eq!(generate_dataset(&env, &mut behavior, 3, 42).unwrap(), d, "same seed, same data");
    }

    #[test]
    fn rejects_mismatched_policy_and_bad_arguments() {
        let env = LinearGaussian::demo();
        let err = generate_dataset(&env, &mut deterministic(), 1, 0).unwrap_err();
        assert!(matches!(err, EnvError::Policy(PolicyError::ShapeMismatch { policy_obs: 1, model_obs: 2, .. })));
        assert!(generate_dataset(&Countdown, &mut deterministic(), 0, 0).is_err());
        assert!(monte_carlo_value(&Countdown, &mut deterministic(), 1, 5, 1.0, 0).is_err());
        assert!(monte_carlo_value(&Countdown, &mut deterministic(), 5, 5, -0.1, 0).is_err());
    }
}
