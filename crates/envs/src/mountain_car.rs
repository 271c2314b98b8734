use rand::{Rng, RngCore};

use crate::environment::{EnvStep, Environment};

/// Gymnasium's `MountainCarContinuous-v0`: state and observation `[position, velocity]` (kept in
/// float32 as gymnasium does), force `clip(a, -1, 1)·0.0015` against gravity `0.0025 cos(3x)`,
/// speed clipped to `±0.07`, position to `[-1.2, 0.6]` (the left wall stops the car), termination
/// at `x ≥ 0.45` with `v ≥ 0` (reward `+100`), reward `-0.1 a²` on the unclipped action, start
/// `x ~ U[-0.6, -0.4]`, `v = 0`, 999 steps.
///
/// Arithmetic follows NumPy 2's promotion (float32 where gymnasium mixes the float32 state and
/// action with Python floats).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MountainCar;

const POWER: f32 = 0.0015;
const MAX_SPEED: f32 = 0.07;
const MIN_POSITION: f32 = -1.2;
const MAX_POSITION: f32 = 0.6;
const GOAL_POSITION: f32 = 0.45;

impl Environment for MountainCar {
    fn observation_dim(&self) -> usize {
        2
    }

    fn action_dim(&self) -> usize {
        1
    }

    fn action_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![-1.0], vec![1.0])
    }

    fn time_limit(&self) -> usize {
        999
    }

    fn reset(&self, rng: &mut dyn RngCore) -> Vec<f64> {
        vec![rng.random_range(-0.6f64..-0.4) as f32 as f64, 0.0]
    }

    fn step(&self, state: &[f64], action: &[f32], _rng: &mut dyn RngCore) -> EnvStep {
        let (mut position, mut velocity) = (state[0] as f32, state[1] as f32);
        let a = action[0];
        let gravity = 0.0025 * ((3.0f32 * position) as f64).cos();
        // Python's min/max keep the float32 action inside the bounds and a Python float (so
        // float64 arithmetic) at them.
        let accel = if (-1.0..=1.0).contains(&a) {
            a * POWER - gravity as f32
        } else {
            (a.clamp(-1.0, 1.0) as f64 * 0.0015 - gravity) as f32
        };
        velocity = (velocity + accel).clamp(-MAX_SPEED, MAX_SPEED);
        position = (position + velocity).clamp(MIN_POSITION, MAX_POSITION);
        if position == MIN_POSITION && velocity < 0.0 {
            velocity = 0.0;
        }
        let terminal = position >= GOAL_POSITION && velocity >= 0.0;
        let reward = if terminal { 100.0 } else { 0.0 } - (a as f64).powi(2) * 0.1;
        EnvStep { state: vec![position as f64, velocity as f64], reward, terminal }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::SmallRng;
    use rand::SeedableRng;

    /// State, action, next state, reward, terminal.
    type Case = ([f32; 2], f32, [f32; 2], f64, bool);

    /// Expected values from gymnasium's step code run in NumPy 2.4 (printed as float64, hence
    /// the long float32 literals).
    #[test]
    #[allow(clippy::excessive_precision)]
    fn steps_match_the_reference() {
        let mut rng = SmallRng::seed_from_u64(0);
        let cases: [Case; 3] = [
            ([-0.5, 0.01], 0.7, [-0.4891268312931061, 0.010873156599700451], -0.048999998331069966, false),
            // Reaches the goal; the reward charges the unclipped action.
            ([0.44, 0.02], 1.5, [0.4608795642852783, 0.020879561081528664], 99.775, true),
            // Hits the left wall: velocity reset to 0.
            ([-1.19, -0.05], -0.5, [-1.2000000476837158, 0.0], -0.025, false),
        ];
        for (state, a, next, reward, terminal) in cases {
            let out = MountainCar.step(&[state[0] as f64, state[1] as f64], &[a], &mut rng);
            assert_eq!(out.state, [next[0] as f64, next[1] as f64], "{state:?}");
            assert!((out.reward - reward).abs() < 1e-12, "{state:?}: {}", out.reward);
            assert_eq!(out.terminal, terminal);
        }
    }

    #[test]
    fn resets_near_the_valley_floor() {
        let mut rng = SmallRng::seed_from_u64(2);
        for _ in 0..1000 {
            let s = MountainCar.reset(&mut rng);
            assert!((-0.6..=-0.4).contains(&s[0]) && s[1] == 0.0, "{s:?}");
        }
    }
}
