//! `fqe`: fitted Q evaluation of `ope-fqe`, a Q-function of the one target policy its
//! hyperparameters carry.

use std::sync::Arc;

use ope_core::{Checkpoint, ModelError, TrainingMonitor};
use ope_fqe::{train_fqe, FqeConfig, FqeModel};
use ope_nn::TrainingData;
use ope_proto::v1 as pb;
use ope_proto::v1::create_training_job_request::Hyperparameters;

use crate::policy::policy_from_proto;
use crate::{LoadOptions, LoadedMember, ModelKind, TrainedMember};

/// Fitted Q evaluation.
pub(crate) struct FqeKind;

impl ModelKind for FqeKind {
    type Config = FqeConfig;
    const NAME: &'static str = ope_fqe::KIND;
    const PROTO: pb::ModelKind = pb::ModelKind::Fqe;

    fn apply_hyperparameters(c: &mut FqeConfig, h: &Hyperparameters) -> Result<(), String> {
        let Hyperparameters::Fqe(h) = h else { return Err(super::foreign(Self::NAME)) };
        if let Some(p) = &h.policy {
            c.policy = Some(policy_from_proto(p, "fqe.policy").map_err(|e| e.to_string())?);
        }
        c.horizon = h.horizon;
        c.gamma = h.gamma.unwrap_or(c.gamma);
        if !h.hidden_sizes.is_empty() {
            c.hidden_sizes = h.hidden_sizes.iter().map(|&n| n as usize).collect();
        }
        c.layer_norm = h.layer_norm.unwrap_or(c.layer_norm);
        c.steps = h.steps.map_or(c.steps, u64::from);
        c.batch_size = h.batch_size.map_or(c.batch_size, |v| v as usize);
        c.learning_rate = h.learning_rate.unwrap_or(c.learning_rate);
        c.target_update_every = h.target_update_every.map_or(c.target_update_every, u64::from);
        c.next_action_samples = h.next_action_samples.map_or(c.next_action_samples, |v| v as usize);
        c.eval_every = h.eval_every.map_or(c.eval_every, u64::from);
        c.checkpoint_every = h.checkpoint_every.map_or(c.checkpoint_every, u64::from);
        Ok(())
    }

    fn validate(c: &FqeConfig) -> Result<(), String> {
        // The config's fields are the proto's: its messages already name them.
        c.validate().map_err(|e| match e {
            ModelError::InvalidConfig(m) => format!("fqe.{m}"),
            other => other.to_string(),
        })
    }

    fn train(
        c: &FqeConfig,
        data: &TrainingData,
        seed: u64,
        monitor: &mut dyn TrainingMonitor,
        resume: Option<&Checkpoint>,
    ) -> Result<TrainedMember, ModelError> {
        let trained = train_fqe(data, c, seed, monitor, resume)?;
        let (config_json, weights) = trained.model.to_checkpoint();
        Ok(TrainedMember { config_json, weights, metrics: trained.metrics })
    }

    fn load(config_json: &str, weights: &[u8], _: &LoadOptions) -> Result<LoadedMember, ModelError> {
        Ok(LoadedMember::ActionValue(Arc::new(FqeModel::from_checkpoint(config_json, weights)?)))
    }
}
