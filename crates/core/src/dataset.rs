use serde::{Deserialize, Serialize};

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum EpisodeEnd {
    /// The MDP stopped after the last step: nothing follows, no value after it.
    Terminal,
    /// A time limit or the end of the log cut the episode; the MDP would have gone on.
    Truncated,
}

/// Logged transitions in columnar form, grouped into contiguous episodes.
///
/// Row `i` is the transition `(observations[i], actions[i], rewards[i], next_observations[i],
/// terminals[i])`; vector columns are row-major with `observation_dim` / `action_dim` values per row.
/// Episodes are the half-open ranges `episode_offsets[e]..episode_offsets[e + 1]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dataset {
    /// Number of observation values per step.
    pub observation_dim: usize,
    /// Number of action values per step.
    pub action_dim: usize,
    /// `len × observation_dim` observations.
    pub observations: Vec<f32>,
    /// `len × action_dim` executed actions.
    pub actions: Vec<f32>,
    /// One reward per step.
    pub rewards: Vec<f32>,
    /// `len × observation_dim` next observations (resolved from the next step where the log left them out).
    pub next_observations: Vec<f32>,
    /// Whether the MDP ended after this step.
    pub terminals: Vec<bool>,
    /// Whether the episode was cut after this step by a time limit or the end of the log.
    pub truncations: Vec<bool>,
    /// `log μ(a|s)` of the logging policy per step, when the log has it.
    pub behavior_log_probs: Option<Vec<f64>>,
    /// Episode ids, one per episode, in order.
    pub episode_ids: Vec<String>,
    /// Start offsets of the episodes plus a final entry equal to `len()`.
    pub episode_offsets: Vec<usize>,
}

impl Dataset {
    /// A dataset with no steps yet, to be filled by appending episodes.
    pub fn empty(observation_dim: usize, action_dim: usize, with_behavior_log_probs: bool) -> Dataset {
        Dataset {
            observation_dim,
            action_dim,
            observations: Vec::new(),
            actions: Vec::new(),
            rewards: Vec::new(),
            next_observations: Vec::new(),
            terminals: Vec::new(),
            truncations: Vec::new(),
            behavior_log_probs: with_behavior_log_probs.then(Vec::new),
            episode_ids: Vec::new(),
            episode_offsets: vec![0],
        }
    }

    /// Number of steps (transitions).
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// Whether the dataset holds no steps.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Number of episodes.
    pub fn episode_count(&self) -> usize {
        self.episode_ids.len()
    }

    /// Step index range of episode `e`.
    pub fn episode_range(&self, e: usize) -> std::ops::Range<usize> {
        self.episode_offsets[e]..self.episode_offsets[e + 1]
    }

    /// Observation of step `i`.
    pub fn observation(&self, i: usize) -> &[f32] {
        &self.observations[i * self.observation_dim..(i + 1) * self.observation_dim]
    }

    /// Action of step `i`.
    pub fn action(&self, i: usize) -> &[f32] {
        &self.actions[i * self.action_dim..(i + 1) * self.action_dim]
    }

    /// Next observation of step `i`.
    pub fn next_observation(&self, i: usize) -> &[f32] {
        &self.next_observations[i * self.observation_dim..(i + 1) * self.observation_dim]
    }

    /// How episode `e` ended, or `None` when its last step carries neither flag (the log just stops).
    pub fn episode_end(&self, e: usize) -> Option<EpisodeEnd> {
        let last = self.episode_offsets[e + 1] - 1;
        if self.terminals[last] {
            Some(EpisodeEnd::Terminal)
        } else if self.truncations[last] {
            Some(EpisodeEnd::Truncated)
        } else {
            None
        }
    }

    /// `episode_count × observation_dim` first observations of every episode: the default start
    /// states of an evaluation.
    pub fn start_observations(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.episode_count() * self.observation_dim);
        for e in 0..self.episode_count() {
            out.extend_from_slice(self.observation(self.episode_offsets[e]));
        }
        out
    }

    /// A dataset made of the episodes `episodes` (in that order), e.g. for a train/validation split.
    pub fn select_episodes(&self, episodes: &[usize]) -> Dataset {
        let (od, ad) = (self.observation_dim, self.action_dim);
        let mut out = Dataset::empty(od, ad, self.behavior_log_probs.is_some());
        for &e in episodes {
            let r = self.episode_range(e);
            out.observations.extend_from_slice(&self.observations[r.start * od..r.end * od]);
            out.actions.extend_from_slice(&self.actions[r.start * ad..r.end * ad]);
            out.rewards.extend_from_slice(&self.rewards[r.clone()]);
            out.next_observations.extend_from_slice(&self.next_observations[r.start * od..r.end * od]);
            out.terminals.extend_from_slice(&self.terminals[r.clone()]);
            out.truncations.extend_from_slice(&self.truncations[r.clone()]);
            if let (Some(dst), Some(src)) = (out.behavior_log_probs.as_mut(), self.behavior_log_probs.as_ref()) {
                dst.extend_from_slice(&src[r.clone()]);
            }
            out.episode_ids.push(self.episode_ids[e].clone());
            out.episode_offsets.push(out.rewards.len());
        }
        out
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn two_episodes() -> Dataset {
        Dataset {
            observation_dim: 1,
            action_dim: 1,
            observations: vec![0.0, 1.0, 2.0, 10.0],
            actions: vec![0.5, 0.5, 0.5, -1.0],
            rewards: vec![1.0, 2.0, 3.0, 4.0],
            next_observations: vec![1.0, 2.0, 3.0, 11.0],
            terminals: vec![false, false, true, false],
            truncations: vec![false, false, false, true],
            behavior_log_probs: None,
            episode_ids: vec!["a".into(), "b".into()],
            episode_offsets: vec![0, 3, 4],
        }
    }

    #[test]
    fn episodes_and_starts() {
        let d = two_episodes();
        assert_eq!(d.len(), 4);
        assert_eq!(d.episode_count(), 2);
        assert_eq!(d.start_observations(), vec![0.0, 10.0]);
        assert_eq!(d.episode_end(0), Some(EpisodeEnd::Terminal));
        assert_eq!(d.episode_end(1), Some(EpisodeEnd::Truncated));
    }

    #[test]
    fn select_episodes_reorders() {
        let d = two_episodes();
        let s = d.select_episodes(&[1, 0]);
        assert_eq!(s.episode_ids, vec!["b", "a"]);
        assert_eq!(s.episode_offsets, vec![0, 1, 4]);
        assert_eq!(s.observations, vec![10.0, 0.0, 1.0, 2.0]);
        assert_eq!(s.terminals, vec![false, false, false, true]);
    }
}
