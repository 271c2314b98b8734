use std::f64::consts::PI;

use rand::{Rng, RngCore};

use crate::environment::{EnvStep, Environment};

/// Gymnasium's `Pendulum-v1`, step for step: state `[θ, θ̇]`, observation `[cos θ, sin θ, θ̇]`,
/// torque clipped to `[-2, 2]`, `θ̇` clipped to `[-8, 8]`, `g = 10`, `m = l = 1`, `dt = 0.05`,
/// reward `-(norm(θ)² + 0.1 θ̇² + 0.001 u²)`, start `θ ~ U[-π, π]`, `θ̇ ~ U[-1, 1]`, 200 steps.
///
/// Arithmetic follows NumPy 2's promotion where gymnasium mixes the `float32` action with
/// `float64` state, so results agree to the last bit with the Python reference.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pendulum;

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f32 = 2.0;
const DT: f64 = 0.05;
const G: f64 = 10.0;

/// `((x + π) mod 2π) - π` with Python's floored modulo.
fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

impl Environment for Pendulum {
    fn observation_dim(&self) -> usize {
        3
    }

    fn action_dim(&self) -> usize {
        1
    }

    fn action_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![-(MAX_TORQUE as f64)], vec![MAX_TORQUE as f64])
    }

    fn time_limit(&self) -> usize {
        200
    }

    fn reset(&self, rng: &mut dyn RngCore) -> Vec<f64> {
        vec![rng.random_range(-PI..PI), rng.random_range(-1.0..1.0)]
    }

    fn observe(&self, state: &[f64]) -> Vec<f32> {
        vec![state[0].cos() as f32, state[0].sin() as f32, state[1] as f32]
    }

    fn step(&self, state: &[f64], action: &[f32], _rng: &mut dyn RngCore) -> EnvStep {
        let (th, thdot) = (state[0], state[1]);
        let u = action[0].clamp(-MAX_TORQUE, MAX_TORQUE);
        // `0.001 * u**2` and `3.0 * u` stay float32 in NumPy 2 (u is a float32 scalar).
        let costs = angle_normalize(th).powi(2) + 0.1 * thdot * thdot + (0.001f32 * (u * u)) as f64;
        let accel = 3.0 * G / 2.0 * th.sin() + (3.0f32 * u) as f64;
        let new_thdot = (thdot + accel * DT).clamp(-MAX_SPEED, MAX_SPEED);
        let new_th = th + new_thdot * DT;
        EnvStep { state: vec![new_th, new_thdot], reward: -costs, terminal: false }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::SmallRng;
    use rand::SeedableRng;

    /// Expected values come from gymnasium's step formula run in NumPy 2.4 on float64 states
    /// (observations printed as float64, hence the long float32 literals).
    #[test]
    #[allow(clippy::excessive_precision)]
    fn steps_match_the_reference() {
        let mut rng = SmallRng::seed_from_u64(0);
        let cases: [([f64; 2], f32, [f64; 2], f64); 3] = [
            // Plain step: no clipping.
            ([1.0, 0.5], 1.5, [1.0678051619302962, 1.3561032386059226], -1.027250000135973),
            // Torque clipped to 2, speed clipped to 8, angle 3.5 normalised to 3.5 - 2π.
            ([3.5, 7.99], 5.0, [3.9, 8.0], -14.134130454290318),
            // Negative angle below -π.
            ([-4.0, -1.0], -0.3, [-4.02386990651536, -0.47739813030719314], -5.313025146929381),
        ];
        for (state, u, next, reward) in cases {
            let out = Pendulum.step(&state, &[u], &mut rng);
            assert!(
                (out.state[0] - next[0]).abs() < 1e-12 && (out.state[1] - next[1]).abs() < 1e-12,
                "{state:?}: {:?}",
                out.state
            );
            assert!((out.reward - reward).abs() < 1e-12, "{state:?}: {}", out.reward);
            assert!(!out.terminal);
        }
        let obs = Pendulum.observe(&[1.0678051619302962, 1.3561032386059226]);
        assert_eq!(obs, [0.4820483922958374, 0.8761445879936218, 1.3561031818389893]);
    }

    #[test]
    fn resets_within_the_start_box() {
        let mut rng = SmallRng::seed_from_u64(1);
        for _ in 0..1000 {
            let s = Pendulum.reset(&mut rng);
            assert!(s[0].abs() <= PI && s[1].abs() <= 1.0, "{s:?}");
        }
        assert_eq!((Pendulum.observation_dim(), Pendulum.action_dim(), Pendulum.time_limit()), (3, 1, 200));
    }
}
