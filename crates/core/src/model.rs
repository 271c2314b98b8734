use rand::rngs::StdRng;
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

    /// Like [`TransitionModel::step`], but row `k` draws its noise from `rngs[k]` alone, so that a
    /// row's sample does not depend on which other rows share the batch: the common random numbers
    /// of a policy-set evaluation line up rollout by rollout. The default steps one row at a time;
    /// a model that computes a batched forward pass and then draws per row overrides it.
    fn step_per_row(
        &self,
        observations: &[f32],
        actions: &[f32],
        rngs: &mut [StdRng],
    ) -> Result<StepOutput, ModelError> {
        let rows = rngs.len();
        let (od, ad) = (self.observation_dim(), self.action_dim());
        if observations.len() != rows * od || actions.len() != rows * ad {
            return Err(ModelError::Shape(format!(
                "{} observation and {} action values for {rows} row streams of dimensions {od} and {ad}",
                observations.len(),
                actions.len()
            )));
        }
        let mut out = StepOutput {
            next_observations: Vec::with_capacity(rows * od),
            rewards: Vec::with_capacity(rows),
            terminal_probs: Vec::with_capacity(rows),
        };
        for (k, rng) in rngs.iter_mut().enumerate() {
            let row = self.step(&observations[k * od..(k + 1) * od], &actions[k * ad..(k + 1) * ad], rng)?;
            out.next_observations.extend_from_slice(&row.next_observations);
            out.rewards.extend_from_slice(&row.rewards);
            out.terminal_probs.extend_from_slice(&row.terminal_probs);
        }
        Ok(out)
    }
}
