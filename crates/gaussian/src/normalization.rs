use ope_core::Dataset;
use ope_nn::{column_moments, column_range, PlattScaling};
use serde::{Deserialize, Serialize};

/// Standardisation constants and clipping ranges, fitted on the training data.
///
/// The network reads `(x - input_mean) / input_std` for `x = [s, a]` and predicts the standardised
/// target `[Δs, r]` with `Δs = s' - s`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Normalization {
    pub input_mean: Vec<f32>,
    pub input_std: Vec<f32>,
    pub target_mean: Vec<f32>,
    pub target_std: Vec<f32>,
    /// Per-dimension range of the next observations in the data; samples are clipped to it.
    pub next_observation_low: Vec<f32>,
    pub next_observation_high: Vec<f32>,
    /// Range of the rewards in the data; samples are clipped to it.
    pub reward_low: f32,
    pub reward_high: f32,
    /// Whether any logged transition is terminal. When none is, the MDP is taken never to
    /// terminate: a classifier trained on negatives only still leaks a small probability that
    /// would cut rollouts short.
    pub terminal_seen: bool,
    /// Platt scaling of the termination logit, fitted on the validation episodes once training
    /// ends (absent: the raw logit, as in models stored before calibration).
    #[serde(default)]
    pub terminal_calibration: Option<PlattScaling>,
}

/// Builds `[s, a]` (and, with `target`, `[s' - s, r]`) rows of `data` without standardising.
fn columns(data: &Dataset, mut input: impl FnMut(&[f32], &[f32]), mut target: impl FnMut(&[f32], &[f32], f32)) {
    for i in 0..data.len() {
        let (s, a) = (data.observation(i), data.action(i));
        input(s, a);
        target(s, data.next_observation(i), data.rewards[i]);
    }
}

impl Normalization {
    /// Fits the standardisation on `train` and the clipping ranges on `all` (every logged
    /// transition is evidence of where the MDP can go).
    pub(crate) fn fit(train: &Dataset, all: &Dataset) -> Self {
        let (od, ad) = (train.observation_dim, train.action_dim);
        let (input_mean, input_std) = column_moments(od + ad, train.len(), |i, j| {
            if j < od {
                train.observation(i)[j]
            } else {
                train.action(i)[j - od]
            }
        });
        let (target_mean, target_std) = column_moments(od + 1, train.len(), |i, j| {
            if j < od {
                train.next_observation(i)[j] - train.observation(i)[j]
            } else {
                train.rewards[i]
            }
        });
        let (low, high) = column_range(&all.next_observations, od);
        let reward_low = all.rewards.iter().copied().fold(f32::INFINITY, f32::min);
        let reward_high = all.rewards.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        Normalization {
            terminal_seen: all.terminals.iter().any(|&t| t),
            terminal_calibration: None,
            input_mean,
            input_std,
            target_mean,
            target_std,
            next_observation_low: low,
            next_observation_high: high,
            reward_low,
            reward_high,
        }
    }

    /// Checks the vector lengths against the dimensions and that the clipping ranges are ordered
    /// (for loaded checkpoints).
    pub(crate) fn check(&self, observation_dim: usize, action_dim: usize) -> Result<(), String> {
        let expect = [
            ("input_mean", self.input_mean.len(), observation_dim + action_dim),
            ("input_std", self.input_std.len(), observation_dim + action_dim),
            ("target_mean", self.target_mean.len(), observation_dim + 1),
            ("target_std", self.target_std.len(), observation_dim + 1),
            ("next_observation_low", self.next_observation_low.len(), observation_dim),
            ("next_observation_high", self.next_observation_high.len(), observation_dim),
        ];
        for (name, got, want) in expect {
            if got != want {
                return Err(format!("normalization.{name} has {got} values, expected {want}"));
            }
        }
        let mut ranges = self.next_observation_low.iter().zip(&self.next_observation_high);
        if let Some(j) = ranges.position(|(lo, hi)| lo.is_nan() || hi.is_nan() || lo > hi) {
            return Err(format!("normalization.next_observation_low[{j}] is not below next_observation_high[{j}]"));
        }
        if self.reward_low.is_nan() || self.reward_high.is_nan() || self.reward_low > self.reward_high {
            return Err("normalization.reward_low is not below reward_high".into());
        }
        Ok(())
    }

    /// Appends the standardised `[s, a]` row to `out`.
    pub(crate) fn push_input(&self, s: &[f32], a: &[f32], out: &mut Vec<f32>) {
        let stats = self.input_mean.iter().zip(&self.input_std);
        out.extend(s.iter().chain(a).zip(stats).map(|(&v, (&m, &sd))| (v - m) / sd));
    }

    /// Standardised inputs, targets and 0/1 termination labels of every transition of `data`.
    pub(crate) fn standardize(&self, data: &Dataset) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let od = data.observation_dim;
        let mut x = Vec::with_capacity(data.len() * (od + data.action_dim));
        let mut y = Vec::with_capacity(data.len() * (od + 1));
        columns(
            data,
            |s, a| self.push_input(s, a, &mut x),
            |s, s2, r| {
                let raw = s.iter().zip(s2).map(|(&a, &b)| b - a).chain(std::iter::once(r));
                y.extend(raw.zip(self.target_mean.iter().zip(&self.target_std)).map(|(v, (&m, &sd))| (v - m) / sd));
            },
        );
        let done = data.terminals.iter().map(|&t| if t { 1.0 } else { 0.0 }).collect();
        (x, y, done)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Dataset {
        Dataset {
            observation_dim: 1,
            action_dim: 1,
            observations: vec![0.0, 1.0, 2.0, 3.0],
            actions: vec![1.0, 1.0, 1.0, 1.0],
            rewards: vec![1.0, 2.0, 3.0, 4.0],
            next_observations: vec![1.0, 2.0, 3.0, 5.0],
            terminals: vec![false, false, false, true],
            truncations: vec![false; 4],
            behavior_log_probs: None,
            episode_ids: vec!["a".into()],
            episode_offsets: vec![0, 4],
        }
    }

    #[test]
    fn constant_columns_stay_unscaled_and_targets_are_residuals() {
        let d = tiny();
        let n = Normalization::fit(&d, &d);
        // The action is constant: mean 1, std replaced by 1.
        assert_eq!((n.input_mean[1], n.input_std[1]), (1.0, 1.0));
        // Residuals 1, 1, 1, 2: mean 1.25.
        assert!((n.target_mean[0] - 1.25).abs() < 1e-6);
        assert_eq!((n.next_observation_low[0], n.next_observation_high[0]), (1.0, 5.0));
        assert_eq!((n.reward_low, n.reward_high), (1.0, 4.0));
        let (x, y, done) = n.standardize(&d);
        assert_eq!((x.len(), y.len(), done), (8, 8, vec![0.0, 0.0, 0.0, 1.0]));
        assert!(n.check(1, 1).is_ok());
        assert!(n.check(2, 1).unwrap_err().contains("input_mean"));
    }
}
