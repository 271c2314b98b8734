//! The trained CDSB transition model: sampler, heads and checkpoint format.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use ope_core::{check_range, ModelError, StepOutput, TransitionModel};
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::config::{CdsbConfig, SamplerConfig, MAX_SAMPLER_STEPS};
use crate::data::{GaussianReference, Normalizer, GAUSSIAN_REFERENCE_PREFIX};
use crate::net::{FrozenHead, MlpHead, PolicyNetwork};
use crate::policy::{BridgeNetwork, FrozenBridgeNetwork};
use crate::sampler::Sampler;
use ope_nn::backend;
use ope_nn::kernels::sigmoid;

/// The model kind reported through [`TransitionModel::kind`] and stored in checkpoints.
pub const KIND: &str = "cdsb";

// What `to_checkpoint` writes as `config_json`.
#[derive(Serialize, Deserialize)]
struct ModelMeta {
    kind: String,
    config: CdsbConfig,
    normalizer: Normalizer,
}

/// A conditional diffusion Schrödinger bridge transition model.
///
/// `step` samples `s' = clip(s + Δ)` with the standardised residual `Δ` drawn by the config's
/// [`Sampler`] (EMA weights of `Ẑ`), the reward from the reward head and
/// `P(terminal)` from the termination head (both on `(s, a)` and, by default, the sampled `Δ`).
pub struct CdsbModel {
    config: CdsbConfig,
    pub(crate) norm: Normalizer,
    weights: HashMap<String, Tensor>,
    backward: FrozenBridgeNetwork,
    reward: FrozenHead,
    terminal: FrozenHead,
    /// The Gaussian reference the diffused target is whitened by, when the config has one.
    gaussian: Option<GaussianReference>,
    threads: usize,
}

impl std::fmt::Debug for CdsbModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CdsbModel")
            .field("config", &self.config)
            .field("threads", &self.threads)
            .finish_non_exhaustive()
    }
}

impl CdsbModel {
    /// Builds the model from its weights (`bwd.*`, `reward.*`, `terminal.*`, and `reference.*`
    /// with a Gaussian reference).
    pub(crate) fn from_parts(
        config: CdsbConfig,
        norm: Normalizer,
        weights: HashMap<String, Tensor>,
    ) -> Result<Self, ModelError> {
        let (dy, dc) = (norm.observation_dim, norm.condition_dim());
        let head_in = if config.heads.use_next_state { dc + dy } else { dc };
        let vb = VarBuilder::from_tensors(weights.clone(), DType::F32, &Device::Cpu);
        let check = |e: candle_core::Error| ModelError::Checkpoint(e.to_string());
        let backward = BridgeNetwork::new(&config, dy, dc, vb.pp("bwd")).map_err(check)?.freeze()?;
        let reward = MlpHead::new(&config.heads, head_in, vb.pp("reward")).map_err(check)?.freeze()?;
        let terminal = MlpHead::new(&config.heads, head_in, vb.pp("terminal")).map_err(check)?.freeze()?;
        let gaussian = match &norm.gaussian_reference {
            Some(state) => Some(GaussianReference::load(state, &weights)?),
            None => None,
        };
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        Ok(CdsbModel { config, norm, weights, backward, reward, terminal, gaussian, threads })
    }

    /// Decodes a model written by [`CdsbModel::to_checkpoint`].
    pub fn from_checkpoint(config_json: &str, weights: &[u8]) -> Result<Self, ModelError> {
        let meta: ModelMeta = serde_json::from_str(config_json).map_err(|e| ModelError::Checkpoint(e.to_string()))?;
        if meta.kind != KIND {
            return Err(ModelError::Checkpoint(format!("expected a {KIND:?} model, found {:?}", meta.kind)));
        }
        meta.config.validate().map_err(ModelError::Checkpoint)?;
        let tensors = ope_nn::load_tensors(weights)?;
        Self::from_parts(meta.config, meta.normalizer, tensors)
    }

    /// The configuration and normalisation as JSON, and the weights as a safetensors blob.
    pub fn to_checkpoint(&self) -> (String, Vec<u8>) {
        let meta = ModelMeta { kind: KIND.into(), config: self.config.clone(), normalizer: self.norm.clone() };
        let json = serde_json::to_string(&meta).expect("model metadata serialises");
        (json, ope_nn::save_tensors(&self.weights).expect("f32 CPU tensors serialise"))
    }

    /// Uses up to `threads` threads per `step` (default: the available parallelism). Samples do
    /// not depend on it.
    pub fn with_threads(mut self, threads: usize) -> Self {
        self.threads = threads.max(1);
        self
    }

    /// Samples with `steps` steps of its solver instead of the trained setting (for
    /// Euler–Maruyama, a grid of `steps`): fewer is faster and less exact. `steps` must be in
    /// [1, [`MAX_SAMPLER_STEPS`]].
    pub fn with_sampler_steps(mut self, steps: usize) -> Result<Self, ModelError> {
        check_range("sampler_steps", steps, 1, MAX_SAMPLER_STEPS).map_err(ModelError::InvalidConfig)?;
        match self.config.sampler {
            SamplerConfig::EulerMaruyama => self.config.steps = steps,
            solver => self.config.sampler = solver.with_steps(steps),
        }
        Ok(self)
    }

    /// The configuration the model was trained with (and the sampler it samples with).
    pub fn config(&self) -> &CdsbConfig {
        &self.config
    }

    /// The sampler the model's config selects, on its SDE, with the model's denoised bounds.
    pub fn sampler(&self) -> Sampler {
        Sampler::new(&self.config).with_denoised_bounds(self.norm.denoised_bounds.clone())
    }

    /// Draws diffused targets `n × observation_dim` (standardised residuals, or what the
    /// reference misses of them) for standardised conditions
    /// `n × (observation_dim + action_dim)`.
    pub(crate) fn sample_targets(&self, cond: &[f32], rng: &mut dyn RngCore) -> Vec<f32> {
        self.sampler().sample(&self.backward, cond, rng, self.threads)
    }
}

impl TransitionModel for CdsbModel {
    fn kind(&self) -> &str {
        KIND
    }

    fn observation_dim(&self) -> usize {
        self.norm.observation_dim
    }

    fn action_dim(&self) -> usize {
        self.norm.action_dim
    }

    fn step(&self, observations: &[f32], actions: &[f32], rng: &mut dyn RngCore) -> Result<StepOutput, ModelError> {
        let (od, ad) = (self.norm.observation_dim, self.norm.action_dim);
        let n = observations.len() / od;
        if observations.len() != n * od || actions.len() != n * ad {
            return Err(ModelError::Shape(format!(
                "{} observation and {} action values do not form rows of {od} and {ad}",
                observations.len(),
                actions.len()
            )));
        }
        let cond = self.norm.conditions(observations, actions);
        let sampled =
            self.norm.residuals_of_targets(self.gaussian.as_ref(), &cond, &self.sample_targets(&cond, rng))?;
        let next_observations = self.norm.next_states(observations, &sampled);
        // The heads read the residual of the state the rollout continues from: the clipped one.
        let y = self.norm.residuals(observations, &next_observations);
        let dc = self.norm.condition_dim();
        let head_input = if self.config.heads.use_next_state {
            let mut x = Vec::with_capacity(n * (dc + od));
            for (c, yr) in cond.chunks_exact(dc).zip(y.chunks_exact(od)) {
                x.extend_from_slice(c);
                x.extend_from_slice(yr);
            }
            x
        } else {
            cond
        };
        let rewards = self
            .reward
            .evaluate(&head_input, n)
            .iter()
            .map(|&r| self.norm.clip_reward(r * self.norm.reward_std + self.norm.reward_mean))
            .collect();
        let terminal_probs = if self.norm.terminal_seen {
            let logits = self.terminal.evaluate(&head_input, n).into_iter();
            match self.norm.terminal_calibration {
                Some(platt) => logits.map(|z| platt.probability(z)).collect(),
                None => logits.map(sigmoid).collect(),
            }
        } else {
            vec![0.0; n]
        };
        Ok(StepOutput { next_observations, rewards, terminal_probs })
    }
}

/// Keeps only the named modules' tensors, as the model stores them.
pub(crate) fn model_weights(all: &HashMap<String, Tensor>) -> Result<HashMap<String, Tensor>, ModelError> {
    all.iter()
        .filter(|(k, _)| ["bwd.", "reward.", "terminal.", GAUSSIAN_REFERENCE_PREFIX].iter().any(|p| k.starts_with(p)))
        .map(|(k, t)| Ok((k.clone(), t.to_dtype(DType::F32).map_err(backend)?)))
        .collect()
}
