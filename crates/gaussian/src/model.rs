use std::collections::HashMap;

use candle_core::Tensor;
use ope_core::{ModelError, StepOutput, TransitionModel};
use rand::rngs::StdRng;
use rand::RngCore;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::dense::DenseNet;
use crate::normalization::Normalization;
use crate::GaussianConfig;

/// Version of the JSON half of a checkpoint; bumped when its layout changes.
const STATE_FORMAT: u32 = 1;

/// The JSON half of a checkpoint: everything but the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct GaussianModelState {
    pub format: u32,
    pub observation_dim: usize,
    pub action_dim: usize,
    pub config: GaussianConfig,
    pub normalization: Normalization,
}

impl GaussianModelState {
    pub(crate) fn new(
        observation_dim: usize,
        action_dim: usize,
        config: GaussianConfig,
        normalization: Normalization,
    ) -> Self {
        GaussianModelState { format: STATE_FORMAT, observation_dim, action_dim, config, normalization }
    }

    pub(crate) fn check(&self) -> Result<(), ModelError> {
        let bad = |m: String| Err(ModelError::Checkpoint(m));
        if self.format != STATE_FORMAT {
            return bad(format!("state format {} is not supported (expected {STATE_FORMAT})", self.format));
        }
        if self.observation_dim == 0 || self.action_dim == 0 {
            return bad("observation_dim and action_dim must be at least 1".into());
        }
        self.config.validate().map_err(|e| ModelError::Checkpoint(e.to_string()))?;
        self.normalization.check(self.observation_dim, self.action_dim).map_err(ModelError::Checkpoint)
    }
}

/// The model's prediction for a batch of `n` state-action pairs, in data units.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GaussianPrediction {
    /// `n × observation_dim` means of `s'` (before clipping to the data range).
    pub next_observation_mean: Vec<f32>,
    /// `n × observation_dim` standard deviations of `s'`.
    pub next_observation_std: Vec<f32>,
    /// `n` reward means.
    pub reward_mean: Vec<f32>,
    /// `n` reward standard deviations.
    pub reward_std: Vec<f32>,
    /// `n` probabilities that the MDP terminates after the step.
    pub terminal_probs: Vec<f32>,
}

/// A trained Gaussian MLP dynamics model (kind `"gaussian"`).
///
/// `s' = s + Δ` with `Δ ~ N(μ, σ²)` and `r ~ N(μ_r, σ_r²)` (diagonal, de-standardised), both clipped to
/// the range seen in the data; `P(terminal) = sigmoid(logit)`.
pub struct GaussianModel {
    state: GaussianModelState,
    tensors: HashMap<String, Tensor>,
    net: DenseNet,
}

impl std::fmt::Debug for GaussianModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GaussianModel")
            .field("observation_dim", &self.state.observation_dim)
            .field("action_dim", &self.state.action_dim)
            .field("hidden_sizes", &self.state.config.hidden_sizes)
            .finish()
    }
}

impl GaussianModel {
    /// Builds the model from its state and (detached) weights.
    pub(crate) fn from_parts(state: GaussianModelState, tensors: HashMap<String, Tensor>) -> Result<Self, ModelError> {
        let net =
            DenseNet::new(&state.config, state.observation_dim + state.action_dim, state.observation_dim + 1, &tensors)
                .map_err(|e| ModelError::Checkpoint(format!("weights do not fit the configuration: {e}")))?;
        Ok(GaussianModel { state, tensors, net })
    }

    /// Serialises the model: a JSON document (configuration, dimensions, normalisation) and a
    /// safetensors blob of the weights.
    pub fn to_checkpoint(&self) -> (String, Vec<u8>) {
        let json = serde_json::to_string(&self.state).expect("the model state is plain data");
        let weights = ope_nn::save_tensors(&self.tensors).expect("in-memory f32 tensors always serialise");
        (json, weights)
    }

    /// Loads a model written by [`GaussianModel::to_checkpoint`].
    pub fn from_checkpoint(config_json: &str, weights: &[u8]) -> Result<Self, ModelError> {
        let state: GaussianModelState =
            serde_json::from_str(config_json).map_err(|e| ModelError::Checkpoint(format!("model state: {e}")))?;
        state.check()?;
        Self::from_parts(state, ope_nn::load_tensors(weights)?)
    }

    /// The configuration the model was trained with.
    pub fn config(&self) -> &GaussianConfig {
        &self.state.config
    }

    fn check_batch(&self, observations: &[f32], actions: &[f32]) -> Result<usize, ModelError> {
        let (od, ad) = (self.state.observation_dim, self.state.action_dim);
        let n = observations.len() / od;
        if observations.len() % od != 0 || actions.len() != n * ad {
            return Err(ModelError::Shape(format!(
                "{} observation values and {} action values are not n × {od} and n × {ad}",
                observations.len(),
                actions.len()
            )));
        }
        Ok(n)
    }

    /// Predicted means, standard deviations and termination probabilities for a batch (one
    /// forward pass).
    pub fn predict(&self, observations: &[f32], actions: &[f32]) -> Result<GaussianPrediction, ModelError> {
        let n = self.check_batch(observations, actions)?;
        if n == 0 {
            return Ok(GaussianPrediction::default());
        }
        let (od, ad) = (self.state.observation_dim, self.state.action_dim);
        let norm = &self.state.normalization;
        let mut x = Vec::with_capacity(n * (od + ad));
        for (s, a) in observations.chunks_exact(od).zip(actions.chunks_exact(ad)) {
            norm.push_input(s, a, &mut x);
        }
        let out = self.net.forward(&x, n);

        let td = od + 1;
        let mut p = GaussianPrediction {
            next_observation_mean: Vec::with_capacity(n * od),
            next_observation_std: Vec::with_capacity(n * od),
            reward_mean: Vec::with_capacity(n),
            reward_std: Vec::with_capacity(n),
            terminal_probs: Vec::with_capacity(n),
        };
        for (s, row) in observations.chunks_exact(od).zip(out.rows.chunks_exact(out.width)) {
            // Row layout: mean (td), log-variance (td), termination logit.
            let (m, lv, logit) = (&row[..td], &row[td..2 * td], row[2 * td]);
            let terminal_prob = match norm.terminal_seen {
                true => norm.terminal_calibration.unwrap_or_default().probability(logit),
                false => 0.0,
            };
            p.terminal_probs.push(terminal_prob);
            for j in 0..od {
                p.next_observation_mean.push(s[j] + norm.target_mean[j] + norm.target_std[j] * m[j]);
                p.next_observation_std.push(norm.target_std[j] * (0.5 * lv[j]).exp());
            }
            p.reward_mean.push(norm.target_mean[od] + norm.target_std[od] * m[od]);
            p.reward_std.push(norm.target_std[od] * (0.5 * lv[od]).exp());
        }
        Ok(p)
    }
}

impl TransitionModel for GaussianModel {
    fn kind(&self) -> &str {
        crate::KIND
    }

    fn observation_dim(&self) -> usize {
        self.state.observation_dim
    }

    fn action_dim(&self) -> usize {
        self.state.action_dim
    }

    fn step(&self, observations: &[f32], actions: &[f32], rng: &mut dyn RngCore) -> Result<StepOutput, ModelError> {
        let od = self.state.observation_dim;
        let norm = &self.state.normalization;
        let p = self.predict(observations, actions)?;
        let mut next_observations = p.next_observation_mean;
        for (row_mean, row_std) in next_observations.chunks_exact_mut(od).zip(p.next_observation_std.chunks_exact(od)) {
            for j in 0..od {
                let eps: f32 = StandardNormal.sample(rng);
                row_mean[j] =
                    (row_mean[j] + row_std[j] * eps).clamp(norm.next_observation_low[j], norm.next_observation_high[j]);
            }
        }
        let mut rewards = p.reward_mean;
        for (r, sd) in rewards.iter_mut().zip(&p.reward_std) {
            let eps: f32 = StandardNormal.sample(rng);
            *r = (*r + sd * eps).clamp(norm.reward_low, norm.reward_high);
        }
        Ok(StepOutput { next_observations, rewards, terminal_probs: p.terminal_probs })
    }

    /// One batched forward pass, then each row's state and reward noise from its own stream.
    fn step_per_row(
        &self,
        observations: &[f32],
        actions: &[f32],
        rngs: &mut [StdRng],
    ) -> Result<StepOutput, ModelError> {
        let od = self.state.observation_dim;
        let norm = &self.state.normalization;
        let p = self.predict(observations, actions)?;
        if p.reward_mean.len() != rngs.len() {
            return Err(ModelError::Shape(format!("{} rows for {} row streams", p.reward_mean.len(), rngs.len())));
        }
        let mut next_observations = p.next_observation_mean;
        let mut rewards = p.reward_mean;
        let rows = next_observations.chunks_exact_mut(od).zip(p.next_observation_std.chunks_exact(od));
        for (((row_mean, row_std), (r, sd)), rng) in rows.zip(rewards.iter_mut().zip(&p.reward_std)).zip(rngs) {
            for j in 0..od {
                let eps: f32 = StandardNormal.sample(rng);
                row_mean[j] =
                    (row_mean[j] + row_std[j] * eps).clamp(norm.next_observation_low[j], norm.next_observation_high[j]);
            }
            let eps: f32 = StandardNormal.sample(rng);
            *r = (*r + sd * eps).clamp(norm.reward_low, norm.reward_high);
        }
        Ok(StepOutput { next_observations, rewards, terminal_probs: p.terminal_probs })
    }
}
