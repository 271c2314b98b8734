//! The registry of transition model kinds.
//!
//! The worker trains and the server loads models by kind; both go through this crate, so adding a
//! model kind means adding one arm here and nothing in the service layers.
//!
//! ```
//! use ope_models::{ModelConfig, ModelKind};
//! use ope_models::TrainingSpec;
//! let spec = TrainingSpec { config: ModelConfig::default_for(ModelKind::Gaussian), ensemble_size: 5 };
//! let json = spec.to_json();
//! assert_eq!(TrainingSpec::from_json(ModelKind::Gaussian, &json).unwrap(), spec);
//! ```
#![deny(missing_docs)]

mod ensemble;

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
    /// Conditional diffusion Schrödinger bridge (boxed: its config is much larger).
    Cdsb(Box<CdsbConfig>),
}

impl ModelConfig {
    /// The documented defaults of `kind`.
    pub fn default_for(kind: ModelKind) -> Self {
        match kind {
            ModelKind::Gaussian => ModelConfig::Gaussian(GaussianConfig::default()),
            ModelKind::Cdsb => ModelConfig::Cdsb(Box::default()),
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

/// What a training job builds: a model of one kind, or a bootstrap ensemble of them.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainingSpec {
    /// The hyperparameters of every member.
    pub config: ModelConfig,
    /// Number of members, each trained on a bootstrap resample of the episodes; 1 is a single
    /// model trained on all the data.
    pub ensemble_size: usize,
}

/// The stored form of a [`TrainingSpec`].
#[derive(Serialize, Deserialize)]
struct StoredSpec {
    ensemble_size: usize,
    hyperparameters: serde_json::Value,
}

impl TrainingSpec {
    /// Largest ensemble a job may ask for.
    pub const MAX_ENSEMBLE_SIZE: usize = 32;

    /// Checks the hyperparameters and the ensemble size.
    pub fn validate(&self) -> Result<(), ModelError> {
        if !(1..=Self::MAX_ENSEMBLE_SIZE).contains(&self.ensemble_size) {
            return Err(ModelError::InvalidConfig(format!(
                "ensemble_size {} is outside [1, {}]",
                self.ensemble_size,
                Self::MAX_ENSEMBLE_SIZE
            )));
        }
        self.config.validate()
    }

    /// JSON stored with the job: `{"ensemble_size": K, "hyperparameters": {…}}`.
    pub fn to_json(&self) -> String {
        let hyperparameters = serde_json::from_str(&self.config.to_json()).expect("configs are JSON");
        serde_json::to_string(&StoredSpec { ensemble_size: self.ensemble_size, hyperparameters }).expect("plain data")
    }

    /// Parses the JSON written by [`TrainingSpec::to_json`].
    pub fn from_json(kind: ModelKind, json: &str) -> Result<Self, ModelError> {
        let stored: StoredSpec = serde_json::from_str(json).map_err(|e| ModelError::InvalidConfig(format!("training spec: {e}")))?;
        let config = ModelConfig::from_json(kind, &stored.hyperparameters.to_string())?;
        Ok(TrainingSpec { config, ensemble_size: stored.ensemble_size })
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

/// Trains what `spec` asks for on `dataset`, resuming from `resume` when given.
pub fn train(
    spec: &TrainingSpec,
    dataset: &Dataset,
    validation_fraction: f64,
    seed: u64,
    monitor: &mut dyn TrainingMonitor,
    resume: Option<&Checkpoint>,
) -> Result<TrainedModel, ModelError> {
    spec.validate()?;
    let kind = spec.config.kind();
    let (observation_dim, action_dim) = (dataset.observation_dim, dataset.action_dim);
    if spec.ensemble_size == 1 {
        let (config_json, weights, metrics) = train_one(&spec.config, dataset, validation_fraction, seed, monitor, resume)?;
        return Ok(TrainedModel { kind, config_json, weights, metrics, observation_dim, action_dim });
    }
    let members = ensemble::train(spec.ensemble_size, dataset, seed, monitor, resume, |data, seed, monitor, resume| {
        let (config_json, weights, metrics) = train_one(&spec.config, data, validation_fraction, seed, monitor, resume)?;
        Ok(ensemble::Member { config_json, weights, metrics })
    })?;
    let blobs: Vec<&[u8]> = members.iter().map(|m| m.weights.as_slice()).collect();
    let config = ensemble::EnsembleConfig { ensemble: members.iter().map(|m| m.config_json.clone()).collect() };
    Ok(TrainedModel {
        kind,
        config_json: serde_json::to_string(&config).expect("plain data"),
        weights: ensemble::pack(&blobs),
        metrics: serde_json::json!({
            "ensemble_size": spec.ensemble_size,
            "bootstrap": "episodes resampled with replacement, one resample per member",
            "members": members.iter().map(|m| m.metrics.clone()).collect::<Vec<_>>(),
        }),
        observation_dim,
        action_dim,
    })
}

/// Trains one model: its config JSON, weights and metrics.
fn train_one(
    config: &ModelConfig,
    dataset: &Dataset,
    validation_fraction: f64,
    seed: u64,
    monitor: &mut dyn TrainingMonitor,
    resume: Option<&Checkpoint>,
) -> Result<(String, Vec<u8>, serde_json::Value), ModelError> {
    let started = std::time::Instant::now();
    let (config_json, weights, mut metrics) = match config {
        ModelConfig::Gaussian(c) => {
            let trained = train_gaussian(dataset, c, validation_fraction, seed, monitor, resume)?;
            let (config_json, weights) = trained.model.to_checkpoint();
            (config_json, weights, trained.metrics)
        }
        ModelConfig::Cdsb(c) => {
            let trained = train_cdsb(dataset, c, validation_fraction, seed, monitor, resume)?;
            let (config_json, weights) = trained.model.to_checkpoint();
            (config_json, weights, trained.metrics)
        }
    };
    // Every kind reports the wall time of this attempt, whatever its trainer records.
    if let Some(m) = metrics.as_object_mut() {
        m.entry("wall_time_s").or_insert(serde_json::json!(started.elapsed().as_secs_f64()));
    }
    Ok((config_json, weights, metrics))
}

/// Threads of the CDSB sampler: `OPE_SAMPLER_THREADS`, else every core. Samples do not depend on it.
fn sampling_threads() -> usize {
    std::env::var("OPE_SAMPLER_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .filter(|&n: &usize| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}

/// A stored model loaded for sampling: one model, or the members of a bootstrap ensemble.
#[derive(Clone)]
pub struct LoadedModel {
    members: Vec<Arc<dyn TransitionModel>>,
}

impl LoadedModel {
    /// The members (one for a single model).
    pub fn members(&self) -> &[Arc<dyn TransitionModel>] {
        &self.members
    }

    /// Observation dimension.
    pub fn observation_dim(&self) -> usize {
        self.members[0].observation_dim()
    }

    /// Action dimension.
    pub fn action_dim(&self) -> usize {
        self.members[0].action_dim()
    }
}

fn load_one(kind: ModelKind, config_json: &str, weights: &[u8]) -> Result<Arc<dyn TransitionModel>, ModelError> {
    Ok(match kind {
        ModelKind::Gaussian => Arc::new(GaussianModel::from_checkpoint(config_json, weights)?),
        ModelKind::Cdsb => Arc::new(CdsbModel::from_checkpoint(config_json, weights)?.with_threads(sampling_threads())),
    })
}

/// Loads a stored model (or ensemble) for sampling.
pub fn load(kind: ModelKind, config_json: &str, weights: &[u8]) -> Result<LoadedModel, ModelError> {
    let members = match serde_json::from_str::<ensemble::EnsembleConfig>(config_json) {
        Ok(config) => {
            let blobs = ensemble::unpack(weights)?;
            if blobs.len() != config.ensemble.len() || blobs.is_empty() {
                return Err(ModelError::Checkpoint(format!("{} member configs but {} weight blobs", config.ensemble.len(), blobs.len())));
            }
            config.ensemble.iter().zip(blobs).map(|(c, w)| load_one(kind, c, w)).collect::<Result<_, _>>()?
        }
        Err(_) => vec![load_one(kind, config_json, weights)?],
    };
    Ok(LoadedModel { members })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ope_core::{ControlFlow, TrainingProgress};

    #[derive(Default)]
    struct Recorder {
        checkpoints: Vec<Checkpoint>,
        stages: Vec<String>,
    }

    impl TrainingMonitor for Recorder {
        fn progress(&mut self, p: &TrainingProgress) -> ControlFlow {
            self.stages.push(p.stage.clone());
            ControlFlow::Continue
        }
        fn checkpoint(&mut self, c: Checkpoint) {
            self.checkpoints.push(c);
        }
    }

    /// s' = 0.5 s + a, r = s, 10 episodes of 20 steps.
    fn data() -> Dataset {
        let mut d = Dataset::empty(1, 1, false);
        for e in 0..10 {
            let mut s = e as f32 / 10.0;
            for t in 0..20 {
                let a = ((e * 7 + t * 3) % 11) as f32 / 11.0 - 0.5;
                let next = 0.5 * s + a;
                d.observations.push(s);
                d.actions.push(a);
                d.rewards.push(s);
                d.next_observations.push(next);
                d.terminals.push(false);
                d.truncations.push(t == 19);
                s = next;
            }
            d.episode_ids.push(e.to_string());
            d.episode_offsets.push(d.rewards.len());
        }
        d
    }

    fn spec(members: usize) -> TrainingSpec {
        let config = GaussianConfig { hidden_sizes: vec![8], steps: 40, batch_size: 32, eval_every: 10, checkpoint_every: 20, ..Default::default() };
        TrainingSpec { config: ModelConfig::Gaussian(config), ensemble_size: members }
    }

    #[test]
    fn ensembles_train_store_load_and_resume() {
        let d = data();
        let mut log = Recorder::default();
        let trained = train(&spec(2), &d, 0.1, 3, &mut log, None).unwrap();
        assert!(log.stages.iter().any(|s| s.starts_with("member 2/2")));
        let loaded = load(ModelKind::Gaussian, &trained.config_json, &trained.weights).unwrap();
        assert_eq!((loaded.members().len(), loaded.observation_dim(), loaded.action_dim()), (2, 1, 1));

        // From the checkpoint between the members: member 1 is kept as it was.
        let between = log.checkpoints.iter().find(|c| c.state.contains("\"member\":1") && c.state.contains("\"inner\":null")).unwrap();
        let resumed = train(&spec(2), &d, 0.1, 3, &mut Recorder::default(), Some(between)).unwrap();
        let first = |t: &TrainedModel| ensemble::unpack(&t.weights).unwrap()[0].to_vec();
        assert_eq!(first(&resumed), first(&trained));
        // From inside the second member: it continues and the ensemble completes.
        let inside = log.checkpoints.iter().find(|c| c.state.contains("\"member\":1") && !c.state.contains("\"inner\":null")).unwrap();
        let resumed = train(&spec(2), &d, 0.1, 3, &mut Recorder::default(), Some(inside)).unwrap();
        assert_eq!(load(ModelKind::Gaussian, &resumed.config_json, &resumed.weights).unwrap().members().len(), 2);

        // A single model is stored as before, without the container.
        let single = train(&spec(1), &d, 0.1, 3, &mut Recorder::default(), None).unwrap();
        assert!(GaussianModel::from_checkpoint(&single.config_json, &single.weights).is_ok());
        assert!(matches!(train(&spec(0), &d, 0.1, 3, &mut Recorder::default(), None), Err(ModelError::InvalidConfig(_))));
    }
}
