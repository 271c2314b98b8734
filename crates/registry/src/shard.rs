//! What one shard of an evaluation split into shards runs: the evaluation's server writes a
//! [`ShardSpec`] per shard into the store, and whichever process claims the shard (a worker, or
//! the server itself) loads the model it names and runs it.

use std::sync::Arc;

use ope_core::{ControlFlow, MlpPolicy, Policy, TransitionModel};
use ope_estimators::{EvaluationError, RolloutConfig, RolloutProgress, Simulated};
use serde::{Deserialize, Serialize};

use crate::{LoadOptions, LoadedModel};

/// Shard `index` of `shards` of the Monte Carlo evaluation `config` of `policy` in a stored model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardSpec {
    /// The stored model (a transition model of one member).
    pub model_id: i64,
    /// The sampler steps the evaluation asked for, if any.
    pub sampler_steps: Option<u32>,
    /// The target policy.
    #[serde(with = "finite_bounds")]
    pub policy: MlpPolicy,
    /// Start states, `m × observation_dim`.
    pub start_states: Vec<f32>,
    /// The whole evaluation's settings (its rollouts, seed, horizon…).
    pub config: RolloutConfig,
    /// Shards of the evaluation.
    pub shards: u32,
    /// This shard's index, from 0.
    pub index: u32,
}

impl ShardSpec {
    /// How the model must be loaded for this shard: with the evaluation's sampler steps and
    /// `sampler_threads` threads (which do not change samples).
    pub fn load_options(&self, sampler_threads: usize) -> LoadOptions {
        LoadOptions { sampler_threads, sampler_steps: self.sampler_steps.map(|n| n as usize) }
    }

    /// The one transition model `loaded` must be for a shard: a sharded evaluation rolls out a
    /// single model (an ensemble's members are not split into shards).
    pub fn model(loaded: &LoadedModel) -> Option<&Arc<dyn TransitionModel>> {
        match loaded.transition_members() {
            Some([single]) => Some(single),
            _ => None,
        }
    }

    /// Runs the shard's rollouts of `policy` (the spec's, possibly wrapped to count or stop it)
    /// in `model`; `on_progress` after every batch, counting this shard's rollouts.
    pub fn run(
        &self,
        model: &dyn TransitionModel,
        policy: &mut dyn Policy,
        on_progress: &mut dyn FnMut(&RolloutProgress) -> ControlFlow,
    ) -> Result<Simulated, EvaluationError> {
        ope_estimators::simulate_shard(
            model,
            policy,
            &self.start_states,
            &self.config,
            self.shards,
            self.index,
            on_progress,
        )
    }
}

/// JSON has no infinities, and an unbounded action dimension has infinite bounds: they are
/// written as ±`f64::MAX`, which clips every finite action exactly as ±∞ does.
mod finite_bounds {
    use ope_core::MlpPolicy;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(policy: &MlpPolicy, serializer: S) -> Result<S::Ok, S::Error> {
        let finite = |bounds: &[f64]| bounds.iter().map(|b| b.clamp(-f64::MAX, f64::MAX)).collect();
        let written = MlpPolicy {
            action_low: finite(&policy.action_low),
            action_high: finite(&policy.action_high),
            ..policy.clone()
        };
        written.serialize(serializer)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(deserializer: D) -> Result<MlpPolicy, D::Error> {
        MlpPolicy::deserialize(deserializer)
    }
}

#[cfg(test)]
mod tests {
    use ope_core::{Activation, DenseLayer, OutputTransform};
    use ope_estimators::RolloutConfig;
    use rand::SeedableRng;

    use super::*;

    /// A spec reads back as it was written, an unbounded policy included, and its policy acts
    /// the same on any finite action.
    #[test]
    fn a_spec_round_trips_through_json_with_unbounded_actions() {
        let layer = DenseLayer { weights: vec![2.0], bias: vec![0.5], activation: Activation::Identity };
        let policy = MlpPolicy::new(
            vec![0.0],
            vec![1.0],
            vec![layer],
            OutputTransform::Identity,
            vec![0.0],
            vec![f64::NEG_INFINITY],
            vec![f64::INFINITY],
        )
        .unwrap();
        let spec = ShardSpec {
            model_id: 3,
            sampler_steps: Some(8),
            policy,
            start_states: vec![0.25, -1.5],
            config: RolloutConfig { rollouts: 10, seed: u64::MAX, ..Default::default() },
            shards: 2,
            index: 1,
        };
        let read: ShardSpec = serde_json::from_str(&serde_json::to_string(&spec).unwrap()).unwrap();
        assert_eq!((read.policy.action_low[0], read.policy.action_high[0]), (-f64::MAX, f64::MAX));
        let expected = ShardSpec {
            policy: MlpPolicy { action_low: vec![-f64::MAX], action_high: vec![f64::MAX], ..spec.policy.clone() },
            ..spec.clone()
        };
        assert_eq!(read, expected);
        let observations = [1e30f32, -3.0];
        let act = |mut policy: MlpPolicy| {
            ope_core::Policy::act(&mut policy, &observations, &mut rand::rngs::StdRng::seed_from_u64(1)).unwrap()
        };
        assert_eq!(act(read.policy), act(spec.policy));
    }
}
