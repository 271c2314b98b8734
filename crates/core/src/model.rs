use rand::RngCore;

use crate::ModelError;

/// One sampled step of a batch of rollouts.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepOutput {
    /// `n × observation_dim` sampled next observations.
    pub next_observations: Vec<f32>,
    /// `n` sampled (or predicted) rewards.
    pub rewards: Vec<f32>,
    /// `n` probabilities that the MDP terminates after this step.
    pub terminal_probs: Vec<f32>,
}

/// A learned model of the MDP: samples `(s', r, P(terminal))` given a batch of `(s, a)`.
///
/// Implementations draw all their randomness from `rng`, so a rollout is reproducible under a seed.
pub trait TransitionModel: Send + Sync {
    /// The model kind, e.g. `"gaussian"` or `"cdsb"`.
    fn kind(&self) -> &str;
    /// Observation dimension.
    fn observation_dim(&self) -> usize;
    /// Action dimension.
    fn action_dim(&self) -> usize;
    /// Samples one transition for each of the `n` rows of `observations` (`n × observation_dim`)
    /// and `actions` (`n × action_dim`).
    fn step(&self, observations: &[f32], actions: &[f32], rng: &mut dyn RngCore) -> Result<StepOutput, ModelError>;
}
