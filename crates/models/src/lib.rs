//! The registry of transition model kinds.
//!
//! The worker trains and the server loads models by kind; both go through this crate, so adding a
//! model kind means adding one arm here and nothing in the service layers.
//!
//! ```
//! use ope_models::{ModelConfig, ModelKind};
//! let config = ModelConfig::default_for(ModelKind::Gaussian);
//! let json = config.to_json();
//! assert_eq!(ModelConfig::from_json(ModelKind::Gaussian, &json).unwrap(), config);
//! ```
#![deny(missing_docs)]

use std::{fmt, str::FromStr, sync::Arc};

use ope_core::{Checkpoint, Dataset, ModelError, TrainingMonitor, TransitionModel};
use ope_bridge::{train_cdsb, CdsbConfig, CdsbModel};
use ope_estimators::{train_gaussian, GaussianConfig, GaussianModel};
use serde::{Deserialize, Serialize};

/// A kind of transition model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    /// Gaussian MLP dynamics (residual next state, reward, termination classifier).
    Gaussian,
    /// Conditional diffusion Schrödinger bridge transition model with reward and termination heads.
    Cdsb,
}

impl ModelKind {
    /// The stable name stored with jobs and models.
    pub fn as_str(self) -> &'static str {
        match self {
            ModelKind::Gaussian => "gaussian",
            ModelKind::Cdsb => ope_bridge::KIND,
        }
    }
}

impl fmt::Display for ModelKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A model kind name that is not registered.
#[derive(Debug, thiserror::Error)]
#[error("unknown model kind {0:?}")]
pub struct UnknownModelKind(pub String);

impl FromStr for ModelKind {
    type Err = UnknownModelKind;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "gaussian" => Ok(ModelKind::Gaussian),
            "cdsb" => Ok(ModelKind::Cdsb),
            other => Err(UnknownModelKind(other.to_string())),
        }
    }
}

/// The resolved hyperparameters of one model kind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ModelConfig {
    /// Gaussian MLP dynamics.
    Gaussian(GaussianConfig),
    /// Conditional diffusion Schrödinger bridge.
    Cdsb(CdsbConfig),
}

impl ModelConfig {
    /// The documented defaults of `kind`.
    pub fn default_for(kind: ModelKind) -> Self {
        match kind {
            ModelKind::Gaussian => ModelConfig::Gaussian(GaussianConfig::default()),
            ModelKind::Cdsb => ModelConfig::Cdsb(CdsbConfig::default()),
        }
    }

    /// The kind these hyperparameters belong to.
    pub fn kind(&self) -> ModelKind {
        match self {
            ModelConfig::Gaussian(_) => ModelKind::Gaussian,
            ModelConfig::Cdsb(_) => ModelKind::Cdsb,
        }
    }

    /// Checks the hyperparameters before a job is queued, so a bad value fails the request, not the job.
    pub fn validate(&self) -> Result<(), ModelError> {
        match self {
            ModelConfig::Gaussian(c) => c.validate(),
            ModelConfig::Cdsb(c) => c.validate().map_err(ModelError::InvalidConfig),
        }
    }

    /// The hyperparameters alone as JSON (the kind is stored beside them).
    pub fn to_json(&self) -> String {
        match self {
            ModelConfig::Gaussian(c) => serde_json::to_string(c),
            ModelConfig::Cdsb(c) => serde_json::to_string(c),
        }
        .expect("model configs serialise to JSON")
    }

    /// Parses the JSON written by [`ModelConfig::to_json`].
    pub fn from_json(kind: ModelKind, json: &str) -> Result<Self, ModelError> {
        let invalid = |e: serde_json::Error| ModelError::InvalidConfig(format!("{kind} config: {e}"));
        Ok(match kind {
            ModelKind::Gaussian => ModelConfig::Gaussian(serde_json::from_str(json).map_err(invalid)?),
            ModelKind::Cdsb => ModelConfig::Cdsb(serde_json::from_str(json).map_err(invalid)?),
        })
    }
}

/// A trained model ready to be stored.
pub struct TrainedModel {
    /// The model kind.
    pub kind: ModelKind,
    /// Everything needed besides the weights to load the model again (JSON).
    pub config_json: String,
    /// The weights (safetensors).
    pub weights: Vec<u8>,
    /// Training metrics (final losses, wall time, throughput).
    pub metrics: serde_json::Value,
    /// Observation dimension.
    pub observation_dim: usize,
    /// Action dimension.
    pub action_dim: usize,
}

/// Trains a model of `config`'s kind on `dataset`, resuming from `resume` when given.
pub fn train(
    config: &ModelConfig,
    dataset: &Dataset,
    validation_fraction: f64,
    seed: u64,
    monitor: &mut dyn TrainingMonitor,
    resume: Option<&Checkpoint>,
) -> Result<TrainedModel, ModelError> {
    match config {
        ModelConfig::Gaussian(c) => {
            let trained = train_gaussian(dataset, c, validation_fraction, seed, monitor, resume)?;
            let (config_json, weights) = trained.model.to_checkpoint();
            Ok(TrainedModel {
                kind: ModelKind::Gaussian,
                config_json,
                weights,
                metrics: trained.metrics,
                observation_dim: dataset.observation_dim,
                action_dim: dataset.action_dim,
            })
        }
        ModelConfig::Cdsb(c) => {
            let trained = train_cdsb(dataset, c, validation_fraction, seed, monitor, resume)?;
            let (config_json, weights) = trained.model.to_checkpoint();
            Ok(TrainedModel {
                kind: ModelKind::Cdsb,
                config_json,
                weights,
                metrics: trained.metrics,
                observation_dim: dataset.observation_dim,
                action_dim: dataset.action_dim,
            })
        }
    }
}

/// Threads of the CDSB sampler: `OPE_SAMPLER_THREADS`, else every core. Samples do not depend on it.
fn sampling_threads() -> usize {
    std::env::var("OPE_SAMPLER_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .filter(|&n: &usize| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}

/// Loads a stored model for sampling.
pub fn load(kind: ModelKind, config_json: &str, weights: &[u8]) -> Result<Arc<dyn TransitionModel>, ModelError> {
    Ok(match kind {
        ModelKind::Gaussian => Arc::new(GaussianModel::from_checkpoint(config_json, weights)?),
        ModelKind::Cdsb => Arc::new(CdsbModel::from_checkpoint(config_json, weights)?.with_threads(sampling_threads())),
    })
}
