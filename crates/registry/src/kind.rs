//! The model-kind trait and the one list of registered kinds.

use std::any::type_name;
use std::fmt;
use std::marker::PhantomData;
use std::str::FromStr;
use std::sync::Arc;

use ope_core::{Checkpoint, ModelError, TrainingMonitor, TransitionModel};
use ope_fqe::FqeModel;
use ope_nn::TrainingData;
use ope_proto::v1 as pb;
use ope_proto::v1::create_training_job_request::Hyperparameters;
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::kinds::{CdsbKind, FqeKind, GaussianKind};

/// Every registered model kind. **This is the only list of kinds**: adding a kind means adding
/// its crate, one `impl ModelKind` in `kinds/`, and one entry here.
static KINDS: &[&dyn ErasedKind] = &[
    &Registered::<GaussianKind>(PhantomData),
    &Registered::<CdsbKind>(PhantomData),
    &Registered::<FqeKind>(PhantomData),
];

/// What sampling needs from the edge (configuration stays out of the libraries).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoadOptions {
    /// Threads a model may use per sampling step (samples do not depend on it).
    pub sampler_threads: usize,
    /// Steps of a diffusion sampler instead of the trained setting (kinds with
    /// [`Kind::has_sampler_steps`] only; the others refuse it).
    pub sampler_steps: Option<usize>,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            sampler_threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            sampler_steps: None,
        }
    }
}

/// One trained model in its kind's own stored form.
#[derive(Debug, Clone)]
pub struct TrainedMember {
    /// Everything but the weights needed to load it again (JSON of the kind's choosing).
    pub config_json: String,
    /// The weights (safetensors).
    pub weights: Vec<u8>,
    /// What training measured; must include `training_examples` (rows trained on in this run).
    pub metrics: serde_json::Value,
}

/// One loaded model of a kind: a transition model for rollouts, or the Q-function of one target
/// policy (fitted Q evaluation).
#[derive(Clone)]
pub enum LoadedMember {
    /// A learned transition model.
    Transition(Arc<dyn TransitionModel>),
    /// A fitted Q-function of one policy, horizon and discount.
    ActionValue(Arc<FqeModel>),
}

/// A model kind: its config type, its name and proto enum value, how a request's
/// hyperparameters become its config, and how it trains and loads.
pub trait ModelKind: Send + Sync + 'static {
    /// The resolved hyperparameters (stored with the job as JSON; missing fields take defaults).
    type Config: Serialize + DeserializeOwned + Default + Clone + fmt::Debug + Send + Sync;
    /// The stable name stored with jobs and models.
    const NAME: &'static str;
    /// The `ope.v1.ModelKind` value that selects it.
    const PROTO: pb::ModelKind;
    /// Whether it samples by a diffusion solver whose steps [`LoadOptions::sampler_steps`] sets.
    const HAS_SAMPLER_STEPS: bool = false;
    /// Members of a model a request that names no `ensemble_size` gets.
    const DEFAULT_ENSEMBLE_SIZE: usize = 1;

    /// Applies the request's hyperparameters to `config` (the defaults). Hyperparameters of
    /// another kind are an error; the error names the proto field.
    fn apply_hyperparameters(config: &mut Self::Config, hyperparameters: &Hyperparameters) -> Result<(), String>;
    /// Checks every hyperparameter; the error names the proto field where there is one.
    fn validate(config: &Self::Config) -> Result<(), String>;
    /// Trains one model on `data` (the split is the registry's, the same for every kind).
    fn train(
        config: &Self::Config,
        data: &TrainingData,
        seed: u64,
        monitor: &mut dyn TrainingMonitor,
        resume: Option<&Checkpoint>,
    ) -> Result<TrainedMember, ModelError>;
    /// Loads what [`ModelKind::train`] produced.
    fn load(config_json: &str, weights: &[u8], options: &LoadOptions) -> Result<LoadedMember, ModelError>;
}

/// [`ModelKind`] with the config as JSON, so that kinds can sit in one list.
trait ErasedKind: Send + Sync {
    fn name(&self) -> &'static str;
    fn proto(&self) -> pb::ModelKind;
    fn has_sampler_steps(&self) -> bool;
    fn default_ensemble_size(&self) -> usize;
    fn resolve(&self, hyperparameters: Option<&Hyperparameters>) -> Result<serde_json::Value, ModelError>;
    fn check(&self, config: &serde_json::Value) -> Result<(), ModelError>;
    fn train(
        &self,
        config: &serde_json::Value,
        data: &TrainingData,
        seed: u64,
        monitor: &mut dyn TrainingMonitor,
        resume: Option<&Checkpoint>,
    ) -> Result<TrainedMember, ModelError>;
    fn load(&self, config_json: &str, weights: &[u8], options: &LoadOptions) -> Result<LoadedMember, ModelError>;
}

struct Registered<K>(PhantomData<K>);

impl<K: ModelKind> Registered<K> {
    fn parse(config: &serde_json::Value) -> Result<K::Config, ModelError> {
        let config = K::Config::deserialize(config)
            .map_err(|e| ModelError::InvalidConfig(format!("{} config: {e}", K::NAME)))?;
        K::validate(&config).map_err(ModelError::InvalidConfig)?;
        Ok(config)
    }
}

use serde::Deserialize as _;

impl<K: ModelKind> ErasedKind for Registered<K> {
    fn name(&self) -> &'static str {
        K::NAME
    }

    fn proto(&self) -> pb::ModelKind {
        K::PROTO
    }

    fn has_sampler_steps(&self) -> bool {
        K::HAS_SAMPLER_STEPS
    }

    fn default_ensemble_size(&self) -> usize {
        K::DEFAULT_ENSEMBLE_SIZE
    }

    fn resolve(&self, hyperparameters: Option<&Hyperparameters>) -> Result<serde_json::Value, ModelError> {
        let mut config = K::Config::default();
        if let Some(h) = hyperparameters {
            K::apply_hyperparameters(&mut config, h).map_err(ModelError::InvalidConfig)?;
        }
        K::validate(&config).map_err(ModelError::InvalidConfig)?;
        serde_json::to_value(&config)
            .map_err(|e| ModelError::InvalidConfig(format!("{}: {e}", type_name::<K::Config>())))
    }

    fn check(&self, config: &serde_json::Value) -> Result<(), ModelError> {
        Self::parse(config).map(drop)
    }

    fn train(
        &self,
        config: &serde_json::Value,
        data: &TrainingData,
        seed: u64,
        monitor: &mut dyn TrainingMonitor,
        resume: Option<&Checkpoint>,
    ) -> Result<TrainedMember, ModelError> {
        K::train(&Self::parse(config)?, data, seed, monitor, resume)
    }

    fn load(&self, config_json: &str, weights: &[u8], options: &LoadOptions) -> Result<LoadedMember, ModelError> {
        if options.sampler_steps.is_some() && !K::HAS_SAMPLER_STEPS {
            return Err(ModelError::InvalidConfig(format!("a {} model has no sampler steps to set", K::NAME)));
        }
        K::load(config_json, weights, options)
    }
}

/// A registered model kind.
#[derive(Clone, Copy)]
pub struct Kind(&'static dyn ErasedKind);

impl Kind {
    /// Every registered kind, in registration order.
    pub fn all() -> impl Iterator<Item = Kind> {
        KINDS.iter().map(|k| Kind(*k))
    }

    /// The kind stored under `name`.
    pub fn from_name(name: &str) -> Result<Kind, UnknownModelKind> {
        Self::all().find(|k| k.name() == name).ok_or_else(|| UnknownModelKind(name.to_string()))
    }

    /// The kind an `ope.v1.ModelKind` value selects (`None` for unspecified or unknown values).
    pub fn from_proto(value: i32) -> Option<Kind> {
        Self::all().find(|k| k.proto() as i32 == value)
    }

    /// The stable name stored with jobs and models.
    pub fn name(self) -> &'static str {
        self.0.name()
    }

    /// The `ope.v1.ModelKind` value.
    pub fn proto(self) -> pb::ModelKind {
        self.0.proto()
    }

    /// Whether its models sample by a diffusion solver whose steps an evaluation may set
    /// ([`LoadOptions::sampler_steps`]).
    pub fn has_sampler_steps(self) -> bool {
        self.0.has_sampler_steps()
    }

    /// Members of a model trained without a given `ensemble_size` (see [`ModelKind::DEFAULT_ENSEMBLE_SIZE`]).
    pub fn default_ensemble_size(self) -> usize {
        self.0.default_ensemble_size()
    }

    /// The kind's config with the request's hyperparameters applied over the defaults, checked.
    pub fn resolve(self, hyperparameters: Option<&Hyperparameters>) -> Result<serde_json::Value, ModelError> {
        self.0.resolve(hyperparameters)
    }

    /// Checks a stored config.
    pub fn check(self, config: &serde_json::Value) -> Result<(), ModelError> {
        self.0.check(config)
    }

    pub(crate) fn train(
        self,
        config: &serde_json::Value,
        data: &TrainingData,
        seed: u64,
        monitor: &mut dyn TrainingMonitor,
        resume: Option<&Checkpoint>,
    ) -> Result<TrainedMember, ModelError> {
        self.0.train(config, data, seed, monitor, resume)
    }

    pub(crate) fn load_member(
        self,
        config_json: &str,
        weights: &[u8],
        options: &LoadOptions,
    ) -> Result<LoadedMember, ModelError> {
        self.0.load(config_json, weights, options)
    }
}

impl PartialEq for Kind {
    fn eq(&self, other: &Self) -> bool {
        self.name() == other.name()
    }
}

impl Eq for Kind {}

impl fmt::Debug for Kind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl fmt::Display for Kind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Kind {
    type Err = UnknownModelKind;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Kind::from_name(s)
    }
}

/// A model kind name that is not registered.
#[derive(Debug, thiserror::Error)]
#[error("unknown model kind {0:?}")]
pub struct UnknownModelKind(pub String);
