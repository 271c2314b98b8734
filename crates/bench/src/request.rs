//! The requests a run sends: a training job per model-based estimator, an evaluation per target
//! and setting.

use ope_proto::v1::{self as pb, create_training_job_request::Hyperparameters};

use crate::{BenchError, RunSettings, TaskPolicy};

/// What an evaluation weighs or rolls out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Subject {
    /// Rollouts through a trained model, with its sampler's steps set for the evaluation when
    /// given (diffusion models).
    Model(i64, Option<u32>),
    /// Model-based doubly robust: the logged episodes weighted, with that model's Q.
    ModelDr(i64),
    /// Rollouts through a trained model, the interval counting the model error its behaviour
    /// check shows as a bias bound (`include_model_error`).
    ModelWithError(i64),
    /// Importance sampling (`estimator`) over a dataset's logged episodes.
    Importance {
        /// The uploaded dataset.
        dataset_id: i64,
        /// PDWIS or WIS.
        estimator: pb::Estimator,
    },
    /// FQE or DR (`estimator`) with an FQE model trained for the one target evaluated.
    FittedQ {
        /// That FQE model.
        model_id: i64,
        /// FQE or DR.
        estimator: pb::Estimator,
    },
}

/// The model-based estimator behind `name` when it asks for model-based DR (`KIND+dr`, as in
/// `gaussian+dr`): the transition model is trained as for `KIND`, then weighted.
pub(crate) fn model_dr_base(name: &str) -> Option<&str> {
    name.strip_suffix("+dr")
}

/// The estimator named `name` (`fqe`, `dr`) that needs an FQE model per target policy.
pub(crate) fn fitted_q_estimator(name: &str) -> Option<pb::Estimator> {
    match name {
        "fqe" => Some(pb::Estimator::Fqe),
        "dr" => Some(pb::Estimator::Dr),
        _ => None,
    }
}

/// The importance-sampling estimator named `name` (`pdwis`, `wis`): these train nothing.
pub(crate) fn importance_estimator(name: &str) -> Option<pb::Estimator> {
    match name {
        "pdwis" => Some(pb::Estimator::Pdwis),
        "wis" => Some(pb::Estimator::Wis),
        _ => None,
    }
}

/// The proto schedule a `--cdsb-lr-schedule` name stands for.
fn lr_schedule(name: Option<&str>) -> Result<pb::LearningRateSchedule, BenchError> {
    match name {
        None => Ok(pb::LearningRateSchedule::Unspecified),
        Some("constant") => Ok(pb::LearningRateSchedule::Constant),
        Some("cosine") => Ok(pb::LearningRateSchedule::Cosine),
        Some(other) => Err(BenchError::UnknownLrSchedule(other.to_string())),
    }
}

/// Whether the model-based estimator `name` trains a diffusion model (a CDSB variant, alone or
/// as an ensemble), whose sampler's steps an evaluation may set.
pub(crate) fn is_diffusion(name: &str) -> bool {
    cdsb_variant(split_ensemble(name).0).is_some()
}

/// `KIND-ensembleK` as `(KIND, Some("K"))`; a name without the suffix as `(name, None)`.
fn split_ensemble(name: &str) -> (&str, Option<&str>) {
    name.split_once("-ensemble").map_or((name, None), |(base, k)| (base, Some(k)))
}

/// The name of the rows that evaluate `estimator`'s model with model error in the interval.
pub(crate) fn with_model_error_name(estimator: &str) -> String {
    format!("{estimator}+model-error")
}

/// The name of the rows that evaluate `estimator`'s model with `steps` sampler steps.
pub(crate) fn with_sampler_steps_name(estimator: &str, steps: u32) -> String {
    format!("{estimator}@{steps}")
}

/// The CDSB variant named `name`: `cdsb` (the mode's settings) or `dsm` (no bridge stages: DSM
/// only), optionally `-linear` (diffusing around the linear reference), `-gaussref` (the residual
/// whitened by a Gaussian model trained first, at the mode's Gaussian settings) or `-residual`
/// (the standardised residual itself); without a suffix, the service's default reference.
fn cdsb_variant(name: &str) -> Option<(bool, pb::CdsbReference)> {
    let (base, reference) = match name.rsplit_once('-') {
        Some((base, "linear")) => (base, pb::CdsbReference::Linear),
        Some((base, "gaussref")) => (base, pb::CdsbReference::Gaussian),
        Some((base, "residual")) => (base, pb::CdsbReference::None),
        _ => (name, pb::CdsbReference::Unspecified),
    };
    match base {
        "cdsb" => Some((false, reference)),
        "dsm" => Some((true, reference)),
        _ => None,
    }
}

impl RunSettings {
    /// The training request of `estimator` on `dataset_id`.
    ///
    /// `estimator` is a model kind (`gaussian`, `cdsb`) or a CDSB variant (`dsm`: no bridge
    /// stages; `-linear` / `-gaussref` / `-residual`: the diffused target, as in `dsm-linear`), optionally with a
    /// bootstrap ensemble size, as in `gaussian-ensemble5`: its intervals then include model
    /// uncertainty. A name without one asks for a single model whatever the kind's default
    /// (the service trains CDSB as an ensemble of 5 unless told otherwise), so that a row's name
    /// says what was trained.
    pub fn training_request(
        &self,
        estimator: &str,
        dataset_id: i64,
    ) -> Result<pb::CreateTrainingJobRequest, BenchError> {
        let (base, ensemble_size) = match split_ensemble(estimator) {
            (base, Some(k)) => {
                (base, Some(k.parse::<u32>().map_err(|_| BenchError::UnknownEstimator(estimator.to_string()))?))
            }
            (base, None) => (base, Some(1)),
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
            other => {
                let (dsm_only, reference) =
                    cdsb_variant(other).ok_or_else(|| BenchError::UnknownEstimator(other.to_string()))?;
                (
                    pb::ModelKind::Cdsb,
                    Hyperparameters::Cdsb(pb::CdsbHyperparameters {
                        hidden_size: self.cdsb.hidden_size,
                        blocks: self.cdsb.blocks,
                        dsm_steps: self.cdsb.dsm_steps,
                        bridge_stages: if dsm_only { Some(0) } else { self.cdsb.bridge_stages },
                        sampling_steps: self.cdsb.sampling_steps,
                        head_steps: self.cdsb.head_steps,
                        batch_size: self.cdsb.batch_size,
                        learning_rate_schedule: lr_schedule(self.cdsb.lr_schedule.as_deref())? as i32,
                        reference: reference as i32,
                        sigma_max: self.cdsb.sigma_max,
                        bridge_learning_rate: self.cdsb.bridge_lr,
                        reference_hidden_sizes: self.gaussian.hidden.clone(),
                        reference_steps: self.gaussian.steps,
                        ..Default::default()
                    }),
                )
            }
        };
        Ok(pb::CreateTrainingJobRequest {
            dataset_id,
            kind: kind as i32,
            hyperparameters: Some(hyperparameters),
            seed: self.seed,
            name: format!("bench-{}-{estimator}", self.mode.as_str()),
            ensemble_size,
            validation_fraction: self.validation_fraction,
            ..Default::default()
        })
    }

    /// The FQE training request for `target` at horizon `horizon` and discount `gamma` on
    /// `dataset_id`.
    pub(crate) fn fqe_training_request(
        &self,
        target: &TaskPolicy,
        horizon: u32,
        gamma: f64,
        dataset_id: i64,
    ) -> pb::CreateTrainingJobRequest {
        pb::CreateTrainingJobRequest {
            dataset_id,
            kind: pb::ModelKind::Fqe as i32,
            hyperparameters: Some(Hyperparameters::Fqe(pb::FqeHyperparameters {
                policy: Some(ope_client::policy_message(&target.name, &target.policy)),
                horizon,
                gamma: Some(gamma),
                hidden_sizes: self.fqe.hidden.clone(),
                steps: self.fqe.steps,
                target_update_every: self.fqe.target_update_every,
                layer_norm: self.fqe.layer_norm,
                ..Default::default()
            })),
            seed: self.seed,
            name: format!("bench-{}-fqe-{}", self.mode.as_str(), target.name),
            ..Default::default()
        }
    }

    /// The evaluation request of `target` on `subject` at horizon `horizon` and discount
    /// `gamma`, with a 95% interval.
    pub(crate) fn evaluation_request(
        &self,
        subject: Subject,
        target: &TaskPolicy,
        horizon: u32,
        gamma: f64,
    ) -> pb::EvaluatePolicyRequest {
        let request = pb::EvaluatePolicyRequest {
            policy: Some(ope_client::policy_message(&target.name, &target.policy)),
            horizon,
            gamma,
            confidence_level: 0.95,
            ..Default::default()
        };
        match subject {
            Subject::Model(model_id, sampler_steps) => pb::EvaluatePolicyRequest {
                model_id,
                rollouts: self.rollouts,
                seed: self.seed,
                sampler_steps,
                // The plain rows are the Monte Carlo interval alone, whatever the server's default.
                include_model_error: Some(false),
                ..request
            },
            Subject::ModelWithError(model_id) => pb::EvaluatePolicyRequest {
                model_id,
                rollouts: self.rollouts,
                seed: self.seed,
                include_model_error: Some(true),
                ..request
            },
            Subject::ModelDr(model_id) => pb::EvaluatePolicyRequest {
                model_id,
                estimator: pb::Estimator::ModelDr as i32,
                rollouts: self.model_dr_rollouts.unwrap_or(0),
                seed: self.seed,
                ..request
            },
            // The default log-weight clip; importance sampling draws nothing, so no seed.
            Subject::Importance { dataset_id, estimator } => {
                pb::EvaluatePolicyRequest { dataset_id: Some(dataset_id), estimator: estimator as i32, ..request }
            }
            Subject::FittedQ { model_id, estimator } => {
                pb::EvaluatePolicyRequest { model_id, estimator: estimator as i32, seed: self.seed, ..request }
            }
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
        assert_eq!(settings.training_request("gaussian", 1).unwrap().ensemble_size, Some(1));
        assert_eq!(settings.training_request("cdsb", 1).unwrap().ensemble_size, Some(1));
        assert!(settings.training_request("gaussian-ensembleX", 1).is_err());
    }

    #[test]
    fn a_validation_fraction_reaches_every_model_request() {
        let mut settings = Mode::Full.settings(vec![]);
        assert_eq!(settings.training_request("cdsb", 1).unwrap().validation_fraction, None);
        settings.validation_fraction = Some(0.2);
        for kind in ["cdsb", "dsm", "gaussian-ensemble5"] {
            assert_eq!(settings.training_request(kind, 1).unwrap().validation_fraction, Some(0.2), "{kind}");
        }
    }

    #[test]
    fn quick_and_full_requests() {
        let quick = Mode::Quick.settings(vec!["cdsb".into()]).training_request("cdsb", 3).unwrap();
        let Some(Hyperparameters::Cdsb(h)) = quick.hyperparameters else { panic!("cdsb hyperparameters") };
        assert_eq!((h.hidden_size, h.bridge_stages, h.sampling_steps), (Some(64), Some(0), Some(20)));
        let full = Mode::Full.settings(vec![]).training_request("gaussian", 3).unwrap();
        assert_eq!(full.hyperparameters, Some(Hyperparameters::Gaussian(Default::default())));
        assert!(Mode::Full.settings(vec![]).training_request("fqe", 3).is_err());
        // CDSB variants: DSM only drops the stages; the suffix picks the diffused target.
        let cdsb = |name: &str| match Mode::Full.settings(vec![]).training_request(name, 3).unwrap().hyperparameters {
            Some(Hyperparameters::Cdsb(h)) => (h.bridge_stages, h.reference),
            other => panic!("{other:?}"),
        };
        assert_eq!(cdsb("cdsb"), (None, pb::CdsbReference::Unspecified as i32));
        assert_eq!(cdsb("dsm-linear"), (Some(0), pb::CdsbReference::Linear as i32));
        assert_eq!(cdsb("cdsb-residual-ensemble3"), (None, pb::CdsbReference::None as i32));
        assert!(Mode::Full.settings(vec![]).training_request("dsm-cubic", 3).is_err());
    }

    #[test]
    fn importance_sampling_asks_for_the_dataset() {
        assert_eq!(importance_estimator("pdwis"), Some(pb::Estimator::Pdwis));
        assert_eq!(importance_estimator("wis"), Some(pb::Estimator::Wis));
        assert_eq!(importance_estimator("gaussian"), None);
        let settings = Mode::Quick.settings(vec![]);
        let file: ope_client::LinearPolicyFile = serde_json::from_value(serde_json::json!({
            "W": [[1.0]], "b": [0.0], "obs_mean": [0.0], "obs_std": [1.0], "noise_std": [0.1],
            "action_low": [-1.0], "action_high": [1.0]
        }))
        .unwrap();
        let target = crate::TaskPolicy { name: "t".into(), policy: file.to_mlp().unwrap(), file };
        let subject = Subject::Importance { dataset_id: 4, estimator: pb::Estimator::Wis };
        let r = settings.evaluation_request(subject, &target, 200, 1.0);
        assert_eq!((r.model_id, r.dataset_id, r.estimator, r.rollouts), (0, Some(4), pb::Estimator::Wis as i32, 0));
        let r = settings.evaluation_request(Subject::Model(7, None), &target, 200, 1.0);
        assert_eq!((r.model_id, r.dataset_id, r.rollouts), (7, None, 200));
        assert_eq!((model_dr_base("gaussian+dr"), model_dr_base("gaussian")), (Some("gaussian"), None));
        let r = settings.evaluation_request(Subject::ModelDr(7), &target, 200, 1.0);
        assert_eq!((r.model_id, r.estimator, r.rollouts), (7, pb::Estimator::ModelDr as i32, 0));
        assert_eq!(fitted_q_estimator("dr"), Some(pb::Estimator::Dr));
        let r = settings.evaluation_request(
            Subject::FittedQ { model_id: 9, estimator: pb::Estimator::Fqe },
            &target,
            200,
            1.0,
        );
        assert_eq!((r.model_id, r.dataset_id, r.estimator, r.rollouts), (9, None, pb::Estimator::Fqe as i32, 0));
        let job = settings.fqe_training_request(&target, 200, 1.0, 4);
        let Some(Hyperparameters::Fqe(h)) = job.hyperparameters else { panic!("fqe hyperparameters") };
        assert_eq!((job.kind, h.horizon, h.steps), (pb::ModelKind::Fqe as i32, 200, Some(4000)));
    }
}
