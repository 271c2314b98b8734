//! Standardisation of conditions, residual targets and rewards, and the training arrays.

use ope_core::Dataset;
use ope_nn::{column_moments, column_range, PlattScaling};
use serde::{Deserialize, Serialize};

/// Affine maps between data units and the standardised units the networks see, fitted on the
/// training split, plus the range next states are clipped to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Normalizer {
    pub observation_dim: usize,
    pub action_dim: usize,
    pub cond_mean: Vec<f32>,
    pub cond_std: Vec<f32>,
    pub residual_mean: Vec<f32>,
    pub residual_std: Vec<f32>,
    pub reward_mean: f32,
    pub reward_std: f32,
    pub next_min: Vec<f32>,
    pub next_max: Vec<f32>,
    /// Whether any training transition is terminal. Without one, the MDP is taken never to end:
    /// a classifier fitted on negatives only still leaks a probability that cuts rollouts short.
    #[serde(default = "terminal_seen_by_default")]
    pub terminal_seen: bool,
    /// The range of the training rewards, which sampled rewards are clipped to (as the next
    /// states are); absent from checkpoints written before it, which do not clip.
    #[serde(default)]
    pub reward_range: Option<[f32; 2]>,
    /// The termination head's calibration (Platt scaling of its logit on validation episodes);
    /// absent from models trained without one, which read the raw logit.
    #[serde(default)]
    pub terminal_calibration: Option<PlattScaling>,
}

/// Checkpoints written before `terminal_seen` existed keep using their termination head.
fn terminal_seen_by_default() -> bool {
    true
}

impl Normalizer {
    /// Fits the maps on `d`.
    pub fn fit(d: &Dataset) -> Self {
        let (od, ad, n) = (d.observation_dim, d.action_dim, d.len());
        let (cond_mean, cond_std) =
            column_moments(od + ad, n, |i, j| if j < od { d.observation(i)[j] } else { d.action(i)[j - od] });
        let (residual_mean, residual_std) =
            column_moments(od, n, |i, j| d.next_observation(i)[j] - d.observation(i)[j]);
        let (rm, rs) = column_moments(1, n, |i, _| d.rewards[i]);
        let (next_min, next_max) = column_range(&d.next_observations, od);
        Normalizer {
            observation_dim: od,
            action_dim: ad,
            cond_mean,
            cond_std,
            residual_mean,
            residual_std,
            reward_mean: rm[0],
            reward_std: rs[0],
            next_min,
            next_max,
            terminal_seen: d.terminals.iter().any(|&t| t),
            reward_range: (!d.rewards.is_empty()).then(|| {
                let fold = |f: fn(f32, f32) -> f32, init| d.rewards.iter().copied().fold(init, f);
                [fold(f32::min, f32::INFINITY), fold(f32::max, f32::NEG_INFINITY)]
            }),
            terminal_calibration: None,
        }
    }

    /// `r` clipped to the training rewards' range.
    pub fn clip_reward(&self, r: f32) -> f32 {
        match self.reward_range {
            Some([low, high]) => r.clamp(low, high),
            None => r,
        }
    }

    /// Dimension of the condition `c = (s, a)`.
    pub fn condition_dim(&self) -> usize {
        self.observation_dim + self.action_dim
    }

    /// Standardised conditions `n × (obs + act)` of `n` rows.
    pub fn conditions(&self, observations: &[f32], actions: &[f32]) -> Vec<f32> {
        let (od, ad) = (self.observation_dim, self.action_dim);
        let n = observations.len() / od;
        let mut out = Vec::with_capacity(n * (od + ad));
        for (s, a) in observations.chunks_exact(od).zip(actions.chunks_exact(ad.max(1))) {
            let raw = s.iter().chain(&a[..ad]);
            out.extend(raw.zip(self.cond_mean.iter().zip(&self.cond_std)).map(|(&v, (&m, &sd))| (v - m) / sd));
        }
        out
    }

    /// Standardised residuals `s' − s`.
    pub fn residuals(&self, observations: &[f32], next: &[f32]) -> Vec<f32> {
        let od = self.observation_dim;
        observations
            .iter()
            .zip(next)
            .enumerate()
            .map(|(i, (&s, &n))| (n - s - self.residual_mean[i % od]) / self.residual_std[i % od])
            .collect()
    }

    /// Next states `clip(s + de-standardised residual)` to the data range.
    pub fn next_states(&self, observations: &[f32], residuals: &[f32]) -> Vec<f32> {
        let od = self.observation_dim;
        observations
            .iter()
            .zip(residuals)
            .enumerate()
            .map(|(i, (&s, &y))| {
                let j = i % od;
                (s + y * self.residual_std[j] + self.residual_mean[j]).clamp(self.next_min[j], self.next_max[j])
            })
            .collect()
    }
}

/// One split of the data in the networks' units.
#[derive(Debug, Clone, Default)]
pub(crate) struct Arrays {
    pub rows: usize,
    /// `rows × condition_dim`.
    pub cond: Vec<f32>,
    /// `rows × observation_dim` standardised residuals.
    pub target: Vec<f32>,
    /// Standardised rewards.
    pub reward: Vec<f32>,
    /// 1 where the MDP terminated after the step.
    pub terminal: Vec<f32>,
}

impl Arrays {
    pub fn new(norm: &Normalizer, d: &Dataset) -> Self {
        Arrays {
            rows: d.len(),
            cond: norm.conditions(&d.observations, &d.actions),
            target: norm.residuals(&d.observations, &d.next_observations),
            reward: d.rewards.iter().map(|&r| (r - norm.reward_mean) / norm.reward_std).collect(),
            terminal: d.terminals.iter().map(|&t| if t { 1.0 } else { 0.0 }).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_invert_and_clip() {
        let d = Dataset {
            observation_dim: 1,
            action_dim: 1,
            observations: vec![0.0, 1.0, 2.0, 3.0],
            actions: vec![1.0, 1.0, 1.0, 1.0],
            rewards: vec![1.0, 3.0, 1.0, 3.0],
            next_observations: vec![1.0, 3.0, 3.0, 5.0],
            terminals: vec![false, false, false, true],
            truncations: vec![false; 4],
            behavior_log_probs: None,
            episode_ids: vec!["e".into()],
            episode_offsets: vec![0, 4],
        };
        let n = Normalizer::fit(&d);
        // Residuals 1, 2, 1, 2: mean 1.5, std 0.5. The constant action is centred, not scaled.
        assert_eq!(n.residual_mean, vec![1.5]);
        assert_eq!(n.residual_std, vec![0.5]);
        assert_eq!(n.cond_std[1], 1.0);
        let a = Arrays::new(&n, &d);
        assert_eq!(a.target, vec![-1.0, 1.0, -1.0, 1.0]);
        assert_eq!(a.reward, vec![-1.0, 1.0, -1.0, 1.0]);
        assert_eq!(n.next_states(&d.observations, &a.target), d.next_observations);
        assert_eq!(n.next_states(&[3.0], &[10.0]), vec![5.0]);
        // Rewards 1..3 in the data: a sampled 7 is clipped to 3, and checkpoints without the
        // range do not clip.
        assert_eq!((n.clip_reward(7.0), n.clip_reward(2.0)), (3.0, 2.0));
        assert_eq!(Normalizer { reward_range: None, ..n.clone() }.clip_reward(7.0), 7.0);
    }
}
