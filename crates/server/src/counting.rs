//! Counting what evaluations do for the metrics, at the server's edge: the science crates know
//! nothing of it.

use std::sync::Arc;

use ope_core::{ModelError, StepOutput, TransitionModel};
use ope_metrics::IntCounter;
use rand::{rngs::StdRng, RngCore};

/// A transition model that counts the transitions it samples (one per row of each step) and
/// otherwise is the model it wraps: its samples, streams and batching are unchanged.
pub(crate) struct CountedModel<'a> {
    inner: &'a dyn TransitionModel,
    transitions: IntCounter,
}

impl<'a> CountedModel<'a> {
    pub(crate) fn new(inner: &'a dyn TransitionModel, transitions: IntCounter) -> Self {
        CountedModel { inner, transitions }
    }

    fn count(&self, out: &StepOutput) {
        self.transitions.inc_by(out.rewards.len() as u64);
    }
}

/// Each member of an ensemble wrapped to count into `transitions`.
pub(crate) fn counted_members<'a>(
    members: &'a [Arc<dyn TransitionModel>],
    transitions: &IntCounter,
) -> Vec<CountedModel<'a>> {
    members.iter().map(|m| CountedModel::new(m.as_ref(), transitions.clone())).collect()
}

impl TransitionModel for CountedModel<'_> {
    fn kind(&self) -> &str {
        self.inner.kind()
    }

    fn observation_dim(&self) -> usize {
        self.inner.observation_dim()
    }

    fn action_dim(&self) -> usize {
        self.inner.action_dim()
    }

    fn step(&self, observations: &[f32], actions: &[f32], rng: &mut dyn RngCore) -> Result<StepOutput, ModelError> {
        let out = self.inner.step(observations, actions, rng)?;
        self.count(&out);
        Ok(out)
    }

    fn step_per_row(
        &self,
        observations: &[f32],
        actions: &[f32],
        rngs: &mut [StdRng],
    ) -> Result<StepOutput, ModelError> {
        // The wrapped model's own per-row stepping (a batched one keeps its single forward pass).
        let out = self.inner.step_per_row(observations, actions, rngs)?;
        self.count(&out);
        Ok(out)
    }
}

/// Counts rollouts from progress reports that carry a running total.
pub(crate) struct RolloutCounter {
    counter: IntCounter,
    seen: u64,
}

impl RolloutCounter {
    pub(crate) fn new(counter: IntCounter) -> Self {
        RolloutCounter { counter, seen: 0 }
    }

    /// `done` rollouts are finished so far; counts those not counted yet.
    pub(crate) fn update(&mut self, done: u64) {
        if done > self.seen {
            self.counter.inc_by(done - self.seen);
            self.seen = done;
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;

    struct Echo;

    impl TransitionModel for Echo {
        fn kind(&self) -> &str {
            "echo"
        }
        fn observation_dim(&self) -> usize {
            1
        }
        fn action_dim(&self) -> usize {
            1
        }
        fn step(
            &self,
            observations: &[f32],
            _actions: &[f32],
            _rng: &mut dyn RngCore,
        ) -> Result<StepOutput, ModelError> {
            Ok(StepOutput {
                next_observations: observations.to_vec(),
                rewards: vec![1.0; observations.len()],
                terminal_probs: vec![0.0; observations.len()],
            })
        }
    }

    #[test]
    fn counts_rows_of_both_kinds_of_step_and_rollouts_once() {
        let metrics = ope_metrics::Metrics::new();
        let model = CountedModel::new(&Echo, metrics.transitions());
        let mut rng = StdRng::seed_from_u64(1);
        let out = model.step(&[1.0, 2.0, 3.0], &[0.0; 3], &mut rng).unwrap();
        assert_eq!(out.next_observations, vec![1.0, 2.0, 3.0]);
        let mut rngs = vec![StdRng::seed_from_u64(2), StdRng::seed_from_u64(3)];
        model.step_per_row(&[1.0, 2.0], &[0.0; 2], &mut rngs).unwrap();
        assert_eq!(metrics.transitions().get(), 5);

        let mut rollouts = RolloutCounter::new(metrics.rollouts());
        for done in [10, 20, 20, 35] {
            rollouts.update(done);
        }
        assert_eq!(metrics.rollouts().get(), 35);
    }
}
