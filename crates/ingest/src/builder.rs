use std::collections::HashSet;

use ope_core::{Dataset, DatasetError};
use ope_proto::v1::Step;

/// Collects logged steps one at a time into a [`Dataset`], validating as it goes.
///
/// Used for MCAP files and for `Step` batches streamed over gRPC alike. The first step fixes the
/// observation and action dimensions; episodes must be contiguous runs of `t = 0, 1, 2, …`; an
/// empty `next_observation` is taken from the next step of the same episode; `terminal` may only
/// be set on an episode's last step; `behavior_log_prob` must be on all steps or none. Every error
/// names the step (0-based upload index), its episode and `t`.
#[derive(Debug)]
pub struct StepsBuilder {
    max_steps: usize,
    max_bytes: usize,
    /// What the accepted steps' columns take, counted as [`StepsBuilder::with_max_bytes`] says.
    bytes: usize,
    data: Dataset,
    log_probs: Option<Vec<f64>>,
    seen_episodes: HashSet<String>,
    /// `t` of the last step pushed, within the current episode.
    last_t: u32,
    last_terminal: bool,
    /// Index of the previous step when its `next_observation` awaits the next step.
    pending_next: Option<usize>,
}

impl StepsBuilder {
    /// A builder that accepts at most `max_steps` steps ([`DatasetError::TooLarge`] past that).
    pub fn new(max_steps: usize) -> Self {
        StepsBuilder {
            max_steps,
            max_bytes: usize::MAX,
            bytes: 0,
            data: Dataset::empty(0, 0, false),
            log_probs: None,
            seen_episodes: HashSet::new(),
            last_t: 0,
            last_terminal: false,
            pending_next: None,
        }
    }

    /// This builder, refusing a step that would grow the dataset's columns past `max_bytes`
    /// ([`DatasetError::DecodedTooLarge`]). The columns are counted as the store writes them (its
    /// `size_bytes`): per step 4 bytes per value of the observation, next observation and action,
    /// 4 for the reward, 1 each for the two flags and 8 for a log-probability; per episode its id
    /// (4 + its length) and an 8-byte offset, plus one offset more for the end.
    pub fn with_max_bytes(mut self, max_bytes: usize) -> Self {
        self.max_bytes = max_bytes;
        self
    }

    /// Number of steps accepted so far.
    pub fn len(&self) -> usize {
        self.data.rewards.len()
    }

    /// Whether no step was accepted yet.
    pub fn is_empty(&self) -> bool {
        self.data.rewards.is_empty()
    }

    /// Validates `step` against the steps before it and appends it. After an error the builder
    /// is left as it was before the call.
    pub fn push(&mut self, step: Step) -> Result<(), DatasetError> {
        let index = self.len();
        if index >= self.max_steps {
            return Err(DatasetError::TooLarge { limit: self.max_steps });
        }
        let episode = step.episode_id.as_str();
        let t = step.t;
        if index == 0 {
            if step.observation.is_empty() {
                return Err(DatasetError::ZeroDimension { field: "observation" });
            }
            if step.action.is_empty() {
                return Err(DatasetError::ZeroDimension { field: "action" });
            }
            self.data.observation_dim = step.observation.len();
            self.data.action_dim = step.action.len();
        }
        let (od, ad) = (self.data.observation_dim, self.data.action_dim);
        let dims = [
            ("observation", &step.observation, od),
            ("action", &step.action, ad),
            ("next_observation", &step.next_observation, od),
        ];
        for (field, values, expected) in dims {
            if values.len() != expected && !(field == "next_observation" && values.is_empty()) {
                return Err(DatasetError::DimensionMismatch {
                    index,
                    episode: episode.into(),
                    t,
                    field,
                    got: values.len(),
                    expected,
                });
            }
            if let Some(position) = values.iter().position(|x| !x.is_finite()) {
                return Err(DatasetError::NonFinite { index, episode: episode.into(), t, field, position });
            }
        }
        if !step.reward.is_finite() {
            return Err(DatasetError::NonFinite { index, episode: episode.into(), t, field: "reward", position: 0 });
        }
        if step.behavior_log_prob.is_some_and(|lp| !lp.is_finite()) {
            return Err(DatasetError::NonFinite {
                index,
                episode: episode.into(),
                t,
                field: "behavior_log_prob",
                position: 0,
            });
        }
        // The first step decides whether log-probabilities are present.
        if index > 0 && step.behavior_log_prob.is_some() != self.log_probs.is_some() {
            return Err(DatasetError::PartialLogProbs { index, episode: episode.into(), t });
        }

        let continues = index > 0 && self.data.episode_ids.last().is_some_and(|id| id == episode);
        if continues {
            let prev = index - 1;
            if self.last_terminal {
                return Err(DatasetError::TerminalNotLast { index: prev, episode: episode.into(), t: self.last_t });
            }
            let expected = self.last_t.wrapping_add(1);
            if t != expected {
                return Err(DatasetError::NonContiguous { index, episode: episode.into(), expected, got: t });
            }
        } else {
            self.check_pending_next()?;
            if self.seen_episodes.contains(episode) {
                return Err(DatasetError::EpisodeReopened { index, episode: episode.into() });
            }
            if t != 0 {
                return Err(DatasetError::NonContiguous { index, episode: episode.into(), expected: 0, got: t });
            }
        }

        let step_bytes = 4 * (2 * od + ad + 1) + 2 + if step.behavior_log_prob.is_some() { 8 } else { 0 };
        let episode_bytes = if continues { 0 } else { 4 + step.episode_id.len() + 8 };
        let end_offset = if index == 0 { 8 } else { 0 };
        let bytes = self.bytes.saturating_add(step_bytes + episode_bytes + end_offset);
        if bytes > self.max_bytes {
            return Err(DatasetError::DecodedTooLarge {
                index,
                episode: episode.into(),
                t,
                reached: bytes,
                limit: self.max_bytes,
            });
        }

        // Validated: from here on nothing fails.
        self.bytes = bytes;
        if continues {
            if let Some(prev) = self.pending_next.take() {
                self.data.next_observations[prev * od..(prev + 1) * od].copy_from_slice(&step.observation);
            }
        } else {
            if index > 0 {
                self.data.episode_offsets.push(index);
            }
            self.seen_episodes.insert(step.episode_id.clone());
            self.data.episode_ids.push(step.episode_id);
        }
        if step.next_observation.is_empty() {
            // Filled in when the next step of this episode arrives.
            self.data.next_observations.resize(self.data.next_observations.len() + od, 0.0);
            self.pending_next = Some(index);
        } else {
            self.data.next_observations.extend_from_slice(&step.next_observation);
        }
        self.data.observations.extend_from_slice(&step.observation);
        self.data.actions.extend_from_slice(&step.action);
        self.data.rewards.push(step.reward);
        self.data.terminals.push(step.terminal);
        self.data.truncations.push(step.truncated);
        match (&mut self.log_probs, step.behavior_log_prob) {
            (Some(v), Some(lp)) => v.push(lp),
            (None, Some(lp)) => self.log_probs = Some(vec![lp]),
            _ => {}
        }
        self.last_t = t;
        self.last_terminal = step.terminal;
        Ok(())
    }

    /// The last step's `next_observation` cannot come from a step of another episode.
    fn check_pending_next(&self) -> Result<(), DatasetError> {
        match self.pending_next {
            Some(index) => Err(DatasetError::MissingNextObservation {
                index,
                episode: self.data.episode_ids.last().cloned().unwrap_or_default(),
                t: self.last_t,
            }),
            None => Ok(()),
        }
    }

    /// The dataset of all steps pushed; [`DatasetError::Empty`] when there are none.
    pub fn finish(mut self) -> Result<Dataset, DatasetError> {
        if self.is_empty() {
            return Err(DatasetError::Empty);
        }
        self.check_pending_next()?;
        self.data.episode_offsets.push(self.len());
        self.data.behavior_log_probs = self.log_probs;
        Ok(self.data)
    }
}

/// The steps of `dataset`, in order, each with its `next_observation` filled in: the inverse of
/// [`StepsBuilder`], for clients that stream `Step`s and for writing MCAP files.
///
/// The dataset's columns must be consistent (as every dataset built here is); rows past the end
/// of a short column are left out.
pub fn steps_from_dataset(dataset: &Dataset) -> Vec<Step> {
    dataset_steps(dataset).collect()
}

/// Lazily yields the steps of `dataset` (see [`steps_from_dataset`]).
pub(crate) fn dataset_steps(d: &Dataset) -> impl Iterator<Item = Step> + '_ {
    let (od, ad) = (d.observation_dim, d.action_dim);
    let episodes = d.episode_offsets.windows(2).zip(&d.episode_ids);
    episodes.flat_map(move |(range, id)| {
        (range[0]..range[1]).map_while(move |i| {
            Some(Step {
                episode_id: id.clone(),
                t: u32::try_from(i - range[0]).ok()?,
                observation: d.observations.get(i * od..(i + 1) * od)?.to_vec(),
                action: d.actions.get(i * ad..(i + 1) * ad)?.to_vec(),
                reward: *d.rewards.get(i)?,
                next_observation: d.next_observations.get(i * od..(i + 1) * od)?.to_vec(),
                terminal: *d.terminals.get(i)?,
                truncated: *d.truncations.get(i)?,
                behavior_log_prob: match &d.behavior_log_probs {
                    Some(lp) => Some(*lp.get(i)?),
                    None => None,
                },
            })
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(episode: &str, t: u32) -> Step {
        Step {
            episode_id: episode.into(),
            t,
            observation: vec![t as f32, 1.0],
            action: vec![0.5],
            reward: 1.0,
            next_observation: vec![t as f32 + 1.0, 1.0],
            behavior_log_prob: Some(-1.0),
            ..Default::default()
        }
    }

    fn build(steps: Vec<Step>) -> Result<Dataset, DatasetError> {
        let mut b = StepsBuilder::new(100);
        for s in steps {
            b.push(s)?;
        }
        b.finish()
    }

    #[test]
    fn builds_episodes_and_resolves_next_observations() {
        let mut steps = vec![step("a", 0), step("a", 1), step("b", 0)];
        steps[0].next_observation.clear();
        steps[1].terminal = true;
        steps[2].truncated = true;
        let d = build(steps).unwrap();
        assert_eq!((d.observation_dim, d.action_dim, d.len()), (2, 1, 3));
        assert_eq!(d.episode_ids, ["a", "b"]);
        assert_eq!(d.episode_offsets, [0, 2, 3]);
        assert_eq!(d.next_observation(0), [1.0, 1.0], "taken from step 1's observation");
        assert_eq!(d.terminals, [false, true, false]);
        assert_eq!(d.truncations, [false, false, true]);
        assert_eq!(d.behavior_log_probs, Some(vec![-1.0; 3]));
        assert_eq!(steps_from_dataset(&d).len(), 3);
        assert_eq!(build(steps_from_dataset(&d)).unwrap(), d, "steps_from_dataset inverts the builder");
    }

    #[test]
    fn rejects_empty_zero_dims_and_too_many() {
        assert_eq!(build(vec![]), Err(DatasetError::Empty));
        let mut s = step("a", 0);
        s.observation.clear();
        assert_eq!(build(vec![s]), Err(DatasetError::ZeroDimension { field: "observation" }));
        let mut s = step("a", 0);
        s.action.clear();
        assert_eq!(build(vec![s]), Err(DatasetError::ZeroDimension { field: "action" }));
        let mut b = StepsBuilder::new(2);
        b.push(step("a", 0)).unwrap();
        b.push(step("a", 1)).unwrap();
        assert_eq!(b.push(step("a", 2)), Err(DatasetError::TooLarge { limit: 2 }));
        assert_eq!(b.len(), 2);
    }

    #[test]
    fn the_decoded_size_is_bounded_at_the_stored_size() {
        // Two episodes of 2 and 1 steps, 2 observation and 1 action values, log-probabilities:
        // 3 · (4·(2·2 + 1 + 1) + 2 + 8) step bytes, ids "a" and "bb", 3 offsets.
        let steps = || vec![step("a", 0), step("a", 1), step("bb", 0)];
        let size = 3 * (24 + 2 + 8) + (4 + 1) + (4 + 2) + 3 * 8;
        let build_within = |max_bytes: usize| {
            let mut b = StepsBuilder::new(100).with_max_bytes(max_bytes);
            for s in steps() {
                b.push(s)?;
            }
            b.finish()
        };
        assert_eq!(build_within(size).unwrap().len(), 3);
        let err = build_within(size - 1).unwrap_err();
        let refused =
            DatasetError::DecodedTooLarge { index: 2, episode: "bb".into(), t: 0, reached: size, limit: size - 1 };
        assert_eq!(err, refused);
        assert_eq!(
            err.to_string(),
            format!(
                "step 2 (episode \"bb\", t=0) would grow the dataset's decoded columns to {size} bytes, past the limit \
                 of {} bytes",
                size - 1
            )
        );
        // A refused step leaves the builder as it was: a narrower step still fits.
        let mut b = StepsBuilder::new(100).with_max_bytes(size - 1);
        b.push(step("a", 0)).unwrap();
        b.push(step("a", 1)).unwrap();
        assert!(b.push(step("bb", 0)).is_err());
        b.push(step("b", 0)).unwrap();
        assert_eq!(b.finish().unwrap().episode_ids, ["a", "b"]);
    }

    #[test]
    fn rejects_dimension_changes_and_non_finite_values() {
        let mut s = step("a", 1);
        s.action = vec![0.0, 0.0];
        let err = build(vec![step("a", 0), s]).unwrap_err();
        assert_eq!(
            err,
            DatasetError::DimensionMismatch {
                index: 1,
                episode: "a".into(),
                t: 1,
                field: "action",
                got: 2,
                expected: 1
            }
        );
        let mut s = step("a", 0);
        s.next_observation = vec![1.0];
        assert!(matches!(
            build(vec![s]),
            Err(DatasetError::DimensionMismatch { field: "next_observation", got: 1, .. })
        ));
        let mut s = step("a", 1);
        s.observation[1] = f32::NAN;
        let err = build(vec![step("a", 0), s]).unwrap_err();
        assert_eq!(
            err,
            DatasetError::NonFinite { index: 1, episode: "a".into(), t: 1, field: "observation", position: 1 }
        );
        let mut s = step("a", 0);
        s.reward = f32::INFINITY;
        assert!(matches!(build(vec![s]), Err(DatasetError::NonFinite { field: "reward", position: 0, .. })));
        let mut s = step("a", 0);
        s.behavior_log_prob = Some(f64::NEG_INFINITY);
        assert!(matches!(build(vec![s]), Err(DatasetError::NonFinite { field: "behavior_log_prob", .. })));
    }

    #[test]
    fn rejects_gaps_interleaving_and_reopened_episodes() {
        let err = build(vec![step("a", 0), step("a", 2)]).unwrap_err();
        assert_eq!(err, DatasetError::NonContiguous { index: 1, episode: "a".into(), expected: 1, got: 2 });
        let err = build(vec![step("a", 1)]).unwrap_err();
        assert_eq!(err, DatasetError::NonContiguous { index: 0, episode: "a".into(), expected: 0, got: 1 });
        let err = build(vec![step("a", 0), step("b", 0), step("a", 1)]).unwrap_err();
        assert_eq!(err, DatasetError::EpisodeReopened { index: 2, episode: "a".into() });
        let err = build(vec![step("a", 0), step("b", 0), step("a", 0)]).unwrap_err();
        assert_eq!(err, DatasetError::EpisodeReopened { index: 2, episode: "a".into() });
    }

    #[test]
    fn rejects_early_terminals_missing_next_and_partial_log_probs() {
        let mut first = step("a", 0);
        first.terminal = true;
        let err = build(vec![first, step("a", 1)]).unwrap_err();
        assert_eq!(err, DatasetError::TerminalNotLast { index: 0, episode: "a".into(), t: 0 });
        let mut last = step("a", 1);
        last.next_observation.clear();
        let err = build(vec![step("a", 0), last.clone()]).unwrap_err();
        assert_eq!(err, DatasetError::MissingNextObservation { index: 1, episode: "a".into(), t: 1 });
        let err = build(vec![step("a", 0), last, step("b", 0)]).unwrap_err();
        assert_eq!(err, DatasetError::MissingNextObservation { index: 1, episode: "a".into(), t: 1 });
        let mut bare = step("a", 1);
        bare.behavior_log_prob = None;
        let err = build(vec![step("a", 0), bare.clone()]).unwrap_err();
        assert_eq!(err, DatasetError::PartialLogProbs { index: 1, episode: "a".into(), t: 1 });
        let mut bare_first = step("a", 0);
        bare_first.behavior_log_prob = None;
        let err = build(vec![bare_first.clone(), step("a", 1)]).unwrap_err();
        assert!(matches!(err, DatasetError::PartialLogProbs { index: 1, .. }));
        assert_eq!(build(vec![bare_first, bare]).unwrap().behavior_log_probs, None);
    }

    #[test]
    fn a_failed_push_leaves_the_builder_unchanged() {
        let mut b = StepsBuilder::new(10);
        let mut first = step("a", 0);
        first.next_observation.clear();
        b.push(first).unwrap();
        assert!(b.push(step("a", 5)).is_err());
        b.push(step("a", 1)).unwrap();
        let d = b.finish().unwrap();
        assert_eq!(d.next_observation(0), [1.0, 1.0]);
        assert_eq!(d.len(), 2);
    }
}
