//! The requests a run sends: a training job per estimator, an evaluation per target and setting.

use ope_proto::v1::{self as pb, create_training_job_request::Hyperparameters};

use crate::{BenchError, RunSettings, TaskPolicy};

impl RunSettings {
    /// The training request of `estimator` on `dataset_id`.
    ///
    /// `estimator` is a model kind (`gaussian`, `cdsb`), optionally with a bootstrap ensemble
    /// size, as in `gaussian-ensemble5`: its intervals then include model uncertainty.
    pub fn training_request(
        &self,
        estimator: &str,
        dataset_id: i64,
    ) -> Result<pb::CreateTrainingJobRequest, BenchError> {
        let (base, ensemble_size) = match estimator.split_once("-ensemble") {
            Some((base, k)) => {
                (base, Some(k.parse::<u32>().map_err(|_| BenchError::UnknownEstimator(estimator.to_string()))?))
            }
            None => (estimator, None),
        };
        let (kind, hyperparameters) = match base {
            "gaussian" => (
                pb::ModelKind::Gaussian,
                Hyperparameters::Gaussian(pb::GaussianHyperparameters {
                    hidden_sizes: self.gaussian.hidden.clone(),
                    steps: self.gaussian.steps,
                    ..Default::default()
                }),
            ),
            "cdsb" => (
                pb::ModelKind::Cdsb,
                Hyperparameters::Cdsb(pb::CdsbHyperparameters {
                    hidden_size: self.cdsb.hidden_size,
                    blocks: self.cdsb.blocks,
                    dsm_steps: self.cdsb.dsm_steps,
                    bridge_stages: self.cdsb.bridge_stages,
                    sampling_steps: self.cdsb.sampling_steps,
                    head_steps: self.cdsb.head_steps,
                    ..Default::default()
                }),
            ),
            other => return Err(BenchError::UnknownEstimator(other.to_string())),
        };
        Ok(pb::CreateTrainingJobRequest {
            dataset_id,
            kind: kind as i32,
            hyperparameters: Some(hyperparameters),
            seed: self.seed,
            name: format!("bench-{}-{estimator}", self.mode.as_str()),
            ensemble_size,
            ..Default::default()
        })
    }

    /// The evaluation request of `target` with model `model_id` at horizon `horizon` and
    /// discount `gamma`, with a 95% interval.
    pub(crate) fn evaluation_request(
        &self,
        model_id: i64,
        target: &TaskPolicy,
        horizon: u32,
        gamma: f64,
    ) -> pb::EvaluatePolicyRequest {
        pb::EvaluatePolicyRequest {
            model_id,
            policy: Some(ope_client::policy_message(&target.name, &target.policy)),
            horizon,
            gamma,
            rollouts: self.rollouts,
            seed: self.seed,
            confidence_level: 0.95,
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::Mode;

    use super::*;

    #[test]
    fn ensemble_estimators_ask_for_an_ensemble() {
        let settings = Mode::Quick.settings(vec![]);
        assert_eq!(settings.training_request("gaussian-ensemble5", 1).unwrap().ensemble_size, Some(5));
        assert_eq!(settings.training_request("gaussian", 1).unwrap().ensemble_size, None);
        assert!(settings.training_request("gaussian-ensembleX", 1).is_err());
    }

    #[test]
    fn quick_and_full_requests() {
        let quick = Mode::Quick.settings(vec!["cdsb".into()]).training_request("cdsb", 3).unwrap();
        let Some(Hyperparameters::Cdsb(h)) = quick.hyperparameters else { panic!("cdsb hyperparameters") };
        assert_eq!((h.hidden_size, h.bridge_stages, h.sampling_steps), (Some(64), Some(0), Some(20)));
        let full = Mode::Full.settings(vec![]).training_request("gaussian", 3).unwrap();
        assert_eq!(full.hyperparameters, Some(Hyperparameters::Gaussian(Default::default())));
        assert!(Mode::Full.settings(vec![]).training_request("fqe", 3).is_err());
    }
}
