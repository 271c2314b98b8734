//! `gaussian`: the Gaussian MLP dynamics model of `ope-gaussian`.

use std::sync::Arc;

use ope_core::{Checkpoint, ModelError, TrainingMonitor};
use ope_gaussian::{train_gaussian, GaussianConfig, GaussianModel};
use ope_nn::TrainingData;
use ope_proto::v1 as pb;
use ope_proto::v1::create_training_job_request::Hyperparameters;

use crate::{LoadOptions, LoadedMember, ModelKind, TrainedMember};

/// The Gaussian MLP dynamics model.
pub(crate) struct GaussianKind;

impl ModelKind for GaussianKind {
    type Config = GaussianConfig;
    const NAME: &'static str = ope_gaussian::KIND;
    const PROTO: pb::ModelKind = pb::ModelKind::Gaussian;

    fn apply_hyperparameters(c: &mut GaussianConfig, h: &Hyperparameters) -> Result<(), String> {
        let Hyperparameters::Gaussian(h) = h else { return Err(super::foreign(Self::NAME)) };
        if !h.hidden_sizes.is_empty() {
            c.hidden_sizes = h.hidden_sizes.iter().map(|&n| n as usize).collect();
        }
        let (steps, batch, eval, checkpoint) = (h.steps, h.batch_size, h.eval_every, h.checkpoint_every);
        c.steps = steps.map_or(c.steps, u64::from);
        c.batch_size = batch.map_or(c.batch_size, |v| v as usize);
        c.learning_rate = h.learning_rate.unwrap_or(c.learning_rate);
        c.weight_decay = h.weight_decay.unwrap_or(c.weight_decay);
        c.eval_every = eval.map_or(c.eval_every, u64::from);
        c.checkpoint_every = checkpoint.map_or(c.checkpoint_every, u64::from);
        Ok(())
    }

    fn validate(c: &GaussianConfig) -> Result<(), String> {
        // The config's fields are the proto's: its messages already name them.
        c.validate().map_err(|e| match e {
            ModelError::InvalidConfig(m) => format!("gaussian.{m}"),
            other => other.to_string(),
        })
    }

    fn train(
        c: &GaussianConfig,
        data: &TrainingData,
        seed: u64,
        monitor: &mut dyn TrainingMonitor,
        resume: Option<&Checkpoint>,
    ) -> Result<TrainedMember, ModelError> {
        let trained = train_gaussian(data, c, seed, monitor, resume)?;
        let (config_json, weights) = trained.model.to_checkpoint();
        Ok(TrainedMember { config_json, weights, metrics: trained.metrics })
    }

    fn load(config_json: &str, weights: &[u8], _: &LoadOptions) -> Result<LoadedMember, ModelError> {
        Ok(LoadedMember::Transition(Arc::new(GaussianModel::from_checkpoint(config_json, weights)?)))
    }
}
