//! The registry of transition model kinds: the one place where kinds are listed, and the one
//! place where a job's data is split into training and validation episodes.
//!
//! A model kind is one [`ModelKind`] implementation (its config type, name, `ope.v1.ModelKind`
//! value, how the request's hyperparameters map onto its config and are validated, how it
//! trains and loads) plus one entry in the list in `kind.rs`. The three registered today:
//!
//! | kind | crate | config | loads as |
//! |---|---|---|---|
//! | `gaussian` | `ope-gaussian` | [`ope_gaussian::GaussianConfig`] | a transition model |
//! | `cdsb` | `ope-bridge` | [`ope_bridge::CdsbConfig`] | a transition model |
//! | `fqe` | `ope-fqe` | [`ope_fqe::FqeConfig`] (with its target policy, `H`, `γ`) | a Q-function ([`FqeModel`]) |
//!
//! A kind loads as a [`LoadedMember`]: a transition model to roll out, or the Q-function of the
//! one policy it was fitted for. Adding another kind touches its own crate, a file in `src/kinds/` here, the `KINDS` list, and
//! the proto (a `ModelKind` value and a hyperparameters message); the server, worker, CLI and
//! benchmark find it through [`Kind`].
//!
//! [`train`] splits the episodes once ([`ope_nn::EpisodeSplit`], the same for every kind under
//! the same seed and fraction), then trains one model or a bootstrap ensemble whose members
//! resample the training episodes only. Models are stored in one tagged format (see `stored.rs`).
//!
//! ```
//! use ope_registry::{Kind, TrainingSpec};
//! let kind = Kind::from_name("gaussian").unwrap();
//! let spec = TrainingSpec::from_request(kind, None, 5).unwrap();
//! assert_eq!(TrainingSpec::from_json(kind, &spec.to_json()).unwrap(), spec);
//! assert_eq!(Kind::all().map(|k| k.name()).collect::<Vec<_>>(), ["gaussian", "cdsb", "fqe"]);
//! ```
#![deny(missing_docs)]

mod ensemble;
mod kind;
mod kinds;
mod policy;
mod shard;
mod stored;

use std::sync::Arc;

use ope_core::{Checkpoint, Dataset, ModelError, TrainingMonitor, TransitionModel};
use ope_estimators::CheckedEpisodes;
use ope_nn::EpisodeSplit;
use ope_proto::v1::create_training_job_request::Hyperparameters;
use serde::{Deserialize, Serialize};

pub use kind::{Kind, LoadOptions, LoadedMember, ModelKind, TrainedMember, UnknownModelKind};
pub use ope_bridge::MAX_SAMPLER_STEPS;
pub use ope_fqe::{policy_digest, FqeModel};
pub use policy::{policy_from_proto, PolicyMessageError};
pub use shard::ShardSpec;

/// What a training job builds: a model of one kind, or a bootstrap ensemble of them.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainingSpec {
    /// The model kind.
    pub kind: Kind,
    /// The resolved hyperparameters of every member (the kind's config as JSON).
    pub hyperparameters: serde_json::Value,
    /// Number of members, each trained on a bootstrap resample of the training episodes; 1 is a
    /// single model trained on all of them.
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

    /// The spec a request asks for: `kind`'s defaults with `hyperparameters` applied, checked.
    pub fn from_request(
        kind: Kind,
        hyperparameters: Option<&Hyperparameters>,
        ensemble_size: usize,
    ) -> Result<Self, ModelError> {
        let spec = TrainingSpec { kind, hyperparameters: kind.resolve(hyperparameters)?, ensemble_size };
        spec.validate()?;
        Ok(spec)
    }

    /// A spec from a kind's config value (e.g. an `ope_gaussian::GaussianConfig`).
    pub fn new(kind: Kind, config: &impl Serialize, ensemble_size: usize) -> Result<Self, ModelError> {
        let hyperparameters = serde_json::to_value(config).map_err(|e| ModelError::InvalidConfig(e.to_string()))?;
        let spec = TrainingSpec { kind, hyperparameters, ensemble_size };
        spec.validate()?;
        Ok(spec)
    }

    /// Checks the hyperparameters and the ensemble size.
    pub fn validate(&self) -> Result<(), ModelError> {
        if !(1..=Self::MAX_ENSEMBLE_SIZE).contains(&self.ensemble_size) {
            return Err(ModelError::InvalidConfig(format!(
                "ensemble_size: {} is outside [1, {}]",
                self.ensemble_size,
                Self::MAX_ENSEMBLE_SIZE
            )));
        }
        self.kind.check(&self.hyperparameters)
    }

    /// JSON stored with the job: `{"ensemble_size": K, "hyperparameters": {…}}`.
    pub fn to_json(&self) -> String {
        let stored = StoredSpec { ensemble_size: self.ensemble_size, hyperparameters: self.hyperparameters.clone() };
        serde_json::to_string(&stored).expect("plain data")
    }

    /// Parses the JSON written by [`TrainingSpec::to_json`].
    pub fn from_json(kind: Kind, json: &str) -> Result<Self, ModelError> {
        let stored: StoredSpec =
            serde_json::from_str(json).map_err(|e| ModelError::InvalidConfig(format!("training spec: {e}")))?;
        Ok(TrainingSpec { kind, hyperparameters: stored.hyperparameters, ensemble_size: stored.ensemble_size })
    }
}

/// A trained model ready to be stored.
pub struct TrainedModel {
    /// The model kind.
    pub kind: Kind,
    /// Everything needed besides the weights to load the model again (tagged JSON).
    pub config_json: String,
    /// The weights.
    pub weights: Vec<u8>,
    /// Training metrics: the kind's own (per member for an ensemble), `training_examples` (rows
    /// trained on in this run, over all members), `validation_episodes` (ids),
    /// `out_of_bag_episodes` (an ensemble's: per member, the ids of the training episodes its
    /// resample left out), `wall_time_s`,
    /// `state_support` (the [`ope_estimators::StateBox`] of the logged states), and `self_check`
    /// (an [`ope_estimators::SelfCheck`]) or `self_check_skipped` (why not).
    pub metrics: serde_json::Value,
    /// Observation dimension.
    pub observation_dim: usize,
    /// Action dimension.
    pub action_dim: usize,
}

/// For each member of an ensemble trained on `split` with `seed`, the training episodes its
/// bootstrap resample left out: episodes that member never trained on, which its behaviour
/// checks (the self-check's, and `include_model_error`'s) compare it on beside the validation
/// split.
fn out_of_bag_episodes(split: &EpisodeSplit, seed: u64, members: usize) -> Vec<Vec<usize>> {
    (0..members)
        .map(|k| {
            let drawn: std::collections::BTreeSet<usize> = split.bootstrap(seed, k).train.into_iter().collect();
            split.train.iter().copied().filter(|e| !drawn.contains(e)).collect()
        })
        .collect()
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
    let started = std::time::Instant::now();
    let split = EpisodeSplit::new(dataset.episode_count(), validation_fraction, seed)?;
    let kind = spec.kind;
    let train_one =
        |data: &ope_nn::TrainingData, seed, monitor: &mut dyn TrainingMonitor, resume: Option<&Checkpoint>| {
            kind.train(&spec.hyperparameters, data, seed, monitor, resume)
        };
    // Per member of an ensemble, the episodes it never trained on; empty for a single model.
    let mut checked_per_member = Vec::new();
    let (members, mut metrics) = if spec.ensemble_size == 1 {
        let member = train_one(&split.select(dataset), seed, monitor, resume)?;
        let metrics = member.metrics.clone();
        (vec![member], metrics)
    } else {
        let members = ensemble::train(spec.ensemble_size, &split, dataset, seed, monitor, resume, train_one)?;
        let examples: u64 = members.iter().filter_map(|m| m.metrics["training_examples"].as_u64()).sum();
        let out_of_bag = out_of_bag_episodes(&split, seed, spec.ensemble_size);
        let out_of_bag_ids: Vec<Vec<&str>> =
            out_of_bag.iter().map(|list| list.iter().map(|&e| dataset.episode_ids[e].as_str()).collect()).collect();
        let metrics = serde_json::json!({
            "ensemble_size": spec.ensemble_size,
            "bootstrap": "training episodes resampled with replacement, one resample per member; validation episodes held out first",
            "members": members.iter().map(|m| m.metrics.clone()).collect::<Vec<_>>(),
            "training_examples": examples,
            "out_of_bag_episodes": out_of_bag_ids,
        });
        checked_per_member =
            out_of_bag.iter().map(|left_out| [split.validation.as_slice(), left_out].concat()).collect();
        (members, metrics)
    };
    if let Some(m) = metrics.as_object_mut() {
        let ids: Vec<&str> = split.validation.iter().map(|&e| dataset.episode_ids[e].as_str()).collect();
        m.insert("validation_episodes".into(), serde_json::json!(ids));
        // Every kind reports the wall time of this attempt, whatever its trainer records.
        m.entry("wall_time_s").or_insert(serde_json::json!(started.elapsed().as_secs_f64()));
        // Evaluations count the rollouts that leave the logged states (`ope_core::DataSupport`).
        let support = ope_estimators::StateBox::from_dataset(dataset, ope_estimators::StateBox::DEFAULT_OUTSIDE_SHARE);
        m.insert("state_support".into(), serde_json::json!(support));
    }
    let (config_json, weights) = stored::encode(&members)?;
    if let Some(m) = metrics.as_object_mut() {
        let episodes = if checked_per_member.is_empty() {
            CheckedEpisodes::Shared(&split.validation)
        } else {
            CheckedEpisodes::PerMember(&checked_per_member)
        };
        let check = if split.validation.is_empty() {
            Err("no validation episodes (validation_fraction is 0)".to_owned())
        } else {
            self_check(kind, &config_json, &weights, dataset, episodes, seed, monitor)?
        };
        match check {
            Ok(check) => m.insert("self_check".into(), check),
            Err(skipped) => m.insert("self_check_skipped".into(), serde_json::json!(skipped)),
        };
    }
    Ok(TrainedModel {
        kind,
        config_json,
        weights,
        metrics,
        observation_dim: dataset.observation_dim,
        action_dim: dataset.action_dim,
    })
}

/// The self-check ([`ope_estimators::self_check`]) of a freshly trained transition model on the
/// `episodes` its members never trained on (the validation split; for an ensemble, each
/// member's out-of-bag episodes too), run on the model as stored (so it also proves the stored
/// form loads): `Ok(Ok(json))`, or `Ok(Err(why))` when there is nothing to check it on (a
/// Q-function, a behaviour policy that cannot be fitted, a model whose rollouts fail). A model
/// that does not load from its stored form fails the job. A stop from `monitor` cancels the job
/// like a stop during training.
fn self_check(
    kind: Kind,
    config_json: &str,
    weights: &[u8],
    dataset: &Dataset,
    episodes: CheckedEpisodes,
    seed: u64,
    monitor: &mut dyn TrainingMonitor,
) -> Result<Result<serde_json::Value, String>, ModelError> {
    let LoadedModel::Transition(members) = load(kind, config_json, weights, &LoadOptions::default())? else {
        return Ok(Err("a Q-function has no transitions to check".into()));
    };
    let members: Vec<&dyn TransitionModel> = members.iter().map(|m| m.as_ref()).collect();
    let config = ope_estimators::SelfCheckConfig { seed, ..Default::default() };
    match ope_estimators::self_check(&members, dataset, episodes, &config, &mut || monitor.should_stop()) {
        Ok(check) => Ok(Ok(serde_json::to_value(check).map_err(|e| ModelError::Checkpoint(e.to_string()))?)),
        Err(ope_estimators::EvaluationError::Cancelled) => Err(ModelError::Cancelled),
        // The model is trained and loads: a check that cannot finish is reported, not fatal.
        Err(other) => Ok(Err(format!("the self-check failed: {other}"))),
    }
}

/// A stored model loaded for use: the members (one for a single model) of a transition model
/// for rollouts, or of a fitted Q-function of one target policy.
#[derive(Clone)]
pub enum LoadedModel {
    /// Transition models (kinds `gaussian`, `cdsb`).
    Transition(Vec<Arc<dyn TransitionModel>>),
    /// Q-functions of one policy, horizon and discount (kind `fqe`).
    ActionValue(Vec<Arc<FqeModel>>),
}

impl LoadedModel {
    /// The transition models, or `None` for a Q-function.
    pub fn transition_members(&self) -> Option<&[Arc<dyn TransitionModel>]> {
        match self {
            LoadedModel::Transition(m) => Some(m),
            LoadedModel::ActionValue(_) => None,
        }
    }

    /// The Q-functions, or `None` for a transition model.
    pub fn fqe_members(&self) -> Option<&[Arc<FqeModel>]> {
        match self {
            LoadedModel::ActionValue(m) => Some(m),
            LoadedModel::Transition(_) => None,
        }
    }

    /// Number of members.
    pub fn len(&self) -> usize {
        match self {
            LoadedModel::Transition(m) => m.len(),
            LoadedModel::ActionValue(m) => m.len(),
        }
    }

    /// Whether it has no member (never, for a loaded model).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Observation dimension.
    pub fn observation_dim(&self) -> usize {
        match self {
            LoadedModel::Transition(m) => m[0].observation_dim(),
            LoadedModel::ActionValue(m) => m[0].observation_dim(),
        }
    }

    /// Action dimension.
    pub fn action_dim(&self) -> usize {
        match self {
            LoadedModel::Transition(m) => m[0].action_dim(),
            LoadedModel::ActionValue(m) => m[0].action_dim(),
        }
    }
}

/// Loads a stored model (or ensemble) of `kind`.
pub fn load(kind: Kind, config_json: &str, weights: &[u8], options: &LoadOptions) -> Result<LoadedModel, ModelError> {
    let members = stored::decode(config_json, weights)?
        .into_iter()
        .map(|(config, weights)| kind.load_member(&config, weights, options))
        .collect::<Result<Vec<_>, _>>()?;
    let (mut transition, mut action_value) = (Vec::new(), Vec::new());
    for member in members {
        match member {
            LoadedMember::Transition(m) => transition.push(m),
            LoadedMember::ActionValue(m) => action_value.push(m),
        }
    }
    match (transition.is_empty(), action_value.is_empty()) {
        (false, true) => Ok(LoadedModel::Transition(transition)),
        (true, false) => Ok(LoadedModel::ActionValue(action_value)),
        _ => Err(ModelError::Checkpoint(format!("a stored {kind} model must hold members of one sort"))),
    }
}

#[cfg(test)]
mod tests;
