use rand::{Rng, RngCore};

use crate::environment::{EnvStep, Environment};
use crate::error::{invalid, EnvError};

/// A 1-D walk whose transitions are bimodal, so a Gaussian transition model is wrong:
///
/// ```text
/// s' = clip(s + clip(a, -2, 2) ± jump, -bound, bound)   (either sign with probability ½)
/// r  = exp(-8 s²)                                       (a bump of width ¼ at the origin)
/// s₀ ~ U[-1, 1]
/// ```
/// Under `a = -s` the walk sits at `±jump` and never earns the bump, while a Gaussian fit of the
/// same mean and variance puts much of its mass near 0; model-based estimates are biased upward.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BimodalWalk {
    jump: f64,
    bound: f64,
    time_limit: usize,
}

const MAX_ACTION: f32 = 2.0;

impl BimodalWalk {
    /// A walk with jumps `±jump` inside `[-bound, bound]`.
    pub fn new(jump: f64, bound: f64, time_limit: usize) -> Result<Self, EnvError> {
        if !(jump > 0.0 && jump.is_finite()) {
            return Err(invalid("jump", format!("must be positive and finite, got {jump}")));
        }
        if !(bound >= 1.0 && bound.is_finite()) {
            return Err(invalid("bound", format!("must be finite and at least 1 (the start box), got {bound}")));
        }
        if time_limit == 0 {
            return Err(invalid("time_limit", "must be at least 1"));
        }
        Ok(BimodalWalk { jump, bound, time_limit })
    }

    /// The reward of a state: `exp(-8 s²)`.
    pub fn reward(state: f64) -> f64 {
        (-8.0 * state * state).exp()
    }
}

impl Default for BimodalWalk {
    /// Jumps of ±1 in `[-3, 3]`, 50 steps.
    fn default() -> Self {
        BimodalWalk { jump: 1.0, bound: 3.0, time_limit: 50 }
    }
}

impl Environment for BimodalWalk {
    fn observation_dim(&self) -> usize {
        1
    }

    fn action_dim(&self) -> usize {
        1
    }

    fn action_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![-(MAX_ACTION as f64)], vec![MAX_ACTION as f64])
    }

    fn time_limit(&self) -> usize {
        self.time_limit
    }

    fn reset(&self, rng: &mut dyn RngCore) -> Vec<f64> {
        vec![rng.random_range(-1.0..=1.0)]
    }

    fn step(&self, state: &[f64], action: &[f32], rng: &mut dyn RngCore) -> EnvStep {
        let s = state[0];
        let a = action[0].clamp(-MAX_ACTION, MAX_ACTION) as f64;
        let jump = if rng.random_bool(0.5) { self.jump } else { -self.jump };
        EnvStep { state: vec![(s + a + jump).clamp(-self.bound, self.bound)], reward: Self::reward(s), terminal: false }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::monte_carlo_value;
    use ope_core::MlpPolicy;
    use rand::rngs::SmallRng;
    use rand::SeedableRng;

    #[test]
    fn transitions_are_two_equally_likely_points() {
        let env = BimodalWalk::default();
        let mut rng = SmallRng::seed_from_u64(4);
        let n = 4000;
        let ups = (0..n)
            .map(|_| env.step(&[0.5], &[0.25], &mut rng).state[0])
            .inspect(|&s| assert!(s == 1.75 || s == -0.25, "{s}"))
            .filter(|&s| s > 1.0)
            .count();
        // Binomial(4000, ½): standard deviation √1000 ≈ 31.6.
        assert!((ups as f64 - 2000.0).abs() < 4.0 * 31.7, "{ups}");
        assert_eq!(env.step(&[2.9], &[2.0], &mut rng).state[0], 3.0, "clipped to the box");
        let s = env.step(&[0.0], &[9.0], &mut rng).state[0];
        assert!(s == 1.0 || s == 3.0, "action clipped to 2: {s}");
    }

    #[test]
    fn value_of_the_centring_policy_is_known() {
        // a = -s: s₀ ~ U[-1, 1], then s_t = ±1, so V = E[exp(-8 s₀²)] + (H - 1) e⁻⁸ with
        // E[exp(-8 s₀²)] = √(π/8) erf(√8) / 2 = 0.313309 (erf(√8) = 0.99993666).
        let env = BimodalWalk::default();
        let mut centring =
            MlpPolicy::linear(vec![0.0], vec![1.0], vec![vec![-1.0]], vec![0.0], vec![0.0], vec![-2.0], vec![2.0])
                .unwrap();
        let horizon = 10;
        let first = (std::f64::consts::PI / 8.0).sqrt() * 0.999_936_657_516 / 2.0;
        let exact = first + (horizon - 1) as f64 * (-8.0f64).exp();
        let (mean, se) = monte_carlo_value(&env, &mut centring, 4000, horizon, 1.0, 9).unwrap();
        assert!((mean - exact).abs() < 4.0 * se, "exact {exact}, Monte Carlo {mean} ± {se}");
    }

    #[test]
    fn rejects_bad_parameters() {
        assert!(BimodalWalk::new(0.0, 3.0, 10).is_err());
        assert!(BimodalWalk::new(1.0, 0.5, 10).is_err());
        assert!(BimodalWalk::new(1.0, 3.0, 0).is_err());
        assert_eq!(BimodalWalk::new(1.0, 3.0, 50).unwrap(), BimodalWalk::default());
    }
}
