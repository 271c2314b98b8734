//! `ope.v1.EvaluationService`: Monte Carlo policy evaluation through a learned model, for inline
//! policies (server streaming) and for policies that live with the client (bidirectional), and
//! importance sampling over a dataset's logged episodes for inline policies, and the fitted Q
//! evaluation and doubly robust estimates of an FQE model for the policy it was trained for.

use std::{pin::Pin, sync::Arc, time::Duration};

use futures::{Stream, StreamExt};
use ope_core::{IntervalMethod, MlpPolicy, Policy, PolicyError, TransitionModel};
use ope_estimators::{
    BehaviorCheckConfig, CheckWindows, CheckedEpisodes, ControlProgress, ControlVariates, EvaluationError,
    FittedQConfig, ImportanceConfig, ModelControlConfig, PolicySetConfig, PolicySetProgress, RandomNumbers,
    RolloutConfig, RolloutProgress, Weighting,
};
use ope_proto::v1::{
    self as pb, evaluation_service_server::EvaluationService, remote_evaluation_event::Event as RemoteEvent,
    remote_policy_message::Message as RemoteMessage,
};
use ope_registry::{FqeModel, LoadedModel};
use ope_store::{
    CreatedEvaluation, DatasetId, EvaluationId, EvaluationRecord, EvaluationState, EvaluationSubject, ModelId,
    ModelRecord, RequestKey,
};
use serde::Serialize;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::convert::{EstimatorChoice, TargetPolicy};
use crate::counting::{counted_members, RolloutCounter};
use crate::running::{self, Answer, Event, Work};
use crate::state::{BehaviorCheckKey, ComputeSlot, KeptBehaviorCheck};
use crate::{auth, convert, ApiError, AppState};

/// The evaluation service over the shared application state.
pub struct Evaluations {
    pub(crate) state: AppState,
}

/// Most rollouts simulated together: bounds the memory one evaluation takes.
const MAX_BATCH_SIZE: usize = 65_536;

/// Who asked for an evaluation, and the client's key that makes a retry return it.
struct Caller {
    created_by: Option<String>,
    request: Option<RequestKey>,
}

/// `sampler_steps` within [1, MAX_SAMPLER_STEPS] when set; checked before the request waits for
/// a compute slot (whether the model has a sampler is known once its record is read).
fn check_sampler_steps(steps: Option<u32>) -> Result<(), ApiError> {
    let max = ope_registry::MAX_SAMPLER_STEPS;
    match steps {
        Some(n) if !(1..=max).contains(&(n as usize)) => {
            Err(ApiError::invalid("sampler_steps", format!("{n} is outside [1, {max}]")))
        }
        _ => Ok(()),
    }
}

/// The retry key of an evaluation request (`field` names its `request_id` in errors): the id and
/// a digest of everything else in the request.
fn retry_key(field: &str, r: &pb::EvaluatePolicyRequest) -> Result<Option<RequestKey>, ApiError> {
    Ok(convert::request_id(field, &r.request_id)?
        .map(|request_id| RequestKey { request_id, digest: convert::evaluation_request_digest(r) }))
}

/// A validated evaluation with what it needs to run (its compute slot included), ready to store.
struct Prepared {
    subject: EvaluationSubject,
    request_json: String,
    rollouts_total: u64,
    work: Work,
}

/// A validated model-based evaluation request.
struct Plan {
    /// The compute slot, taken before the model was loaded.
    permit: ComputeSlot,
    model_id: ModelId,
    dataset_id: DatasetId,
    model: LoadedModel,
    config: RolloutConfig,
    start_states: Arc<Vec<f32>>,
    start_states_given: bool,
    sampler_steps: Option<u32>,
    /// Shards to split the rollouts into (more than one: see [`crate::sharded`]).
    shards: Option<u32>,
    /// What the behaviour check of `include_model_error` needs, when the interval takes it.
    model_error: Option<ModelErrorInputs>,
}

/// The behaviour check behind an interval with model error: one computed before for the same
/// model and settings, or what computing it takes.
enum ModelErrorInputs {
    Kept(ope_estimators::BehaviorValueCheck),
    /// The model's training dataset, the episodes its members are compared on, the check's
    /// settings, its rollouts and the key it is kept under.
    Run {
        dataset: Box<ope_core::Dataset>,
        episodes: CheckEpisodes,
        config: BehaviorCheckConfig,
        rollouts: u64,
        key: BehaviorCheckKey,
    },
}

impl ModelErrorInputs {
    /// The rollouts the check still takes.
    fn rollouts(&self) -> u64 {
        match self {
            ModelErrorInputs::Kept(_) => 0,
            ModelErrorInputs::Run { rollouts, .. } => *rollouts,
        }
    }
}

/// The behaviour check of an evaluation with `config`.
fn behavior_check_config(config: &RolloutConfig, start_states_given: bool) -> BehaviorCheckConfig {
    BehaviorCheckConfig {
        horizon: config.horizon,
        gamma: config.gamma,
        rollouts: config.rollouts,
        seed: ope_core::seeding::stream_seed(config.seed, ope_core::seeding::Stream::SelfCheck, 0),
        confidence_level: config.confidence_level,
        // The check measures the model's error from where the evaluation starts: the episodes'
        // first states, as by default; given start states are not among the logged ones, so
        // every window along the episodes stands in for them.
        windows: if start_states_given { CheckWindows::Tiled } else { CheckWindows::EpisodeStarts },
    }
}

/// The episodes (indices into the model's dataset) a behaviour check compares the members of a
/// model on.
enum CheckEpisodes {
    /// The validation split, for every member.
    Shared(Vec<usize>),
    /// An ensemble's: per member, the validation split and the training episodes its resample
    /// left out.
    PerMember(Vec<Vec<usize>>),
}

impl CheckEpisodes {
    fn borrowed(&self) -> CheckedEpisodes<'_> {
        match self {
            CheckEpisodes::Shared(episodes) => CheckedEpisodes::Shared(episodes),
            CheckEpisodes::PerMember(lists) => CheckedEpisodes::PerMember(lists),
        }
    }
}

/// The episodes the behaviour check of `model_id` runs on and the rollouts it takes, or why it
/// cannot run: the validation episodes `ids`, and for an ensemble whose metrics record them each
/// member's out-of-bag episodes `out_of_bag` beside them.
fn behavior_check_windows(
    model_id: ModelId,
    ids: &[String],
    out_of_bag: &[Vec<String>],
    dataset: &ope_core::Dataset,
    check: &BehaviorCheckConfig,
    members: usize,
) -> Result<(CheckEpisodes, u64), String> {
    let index: std::collections::HashMap<&str, usize> =
        dataset.episode_ids.iter().enumerate().map(|(i, id)| (id.as_str(), i)).collect();
    let indices = |ids: &[String]| ids.iter().filter_map(|id| index.get(id.as_str()).copied()).collect::<Vec<_>>();
    let held_out = validation_episodes(model_id, indices(ids))?;
    let episodes = if members > 1 && out_of_bag.len() == members {
        CheckEpisodes::PerMember(
            out_of_bag.iter().map(|left_out| [held_out.as_slice(), &indices(left_out)].concat()).collect(),
        )
    } else {
        CheckEpisodes::Shared(held_out)
    };
    match ope_estimators::behavior_check_rollouts(dataset, episodes.borrowed(), check, members) {
        0 => Err(format!(
            "fewer than 2 of model {model_id}'s validation episodes hold a window of {} steps (fully logged or ended \
             by a terminal step) among the {} rollouts: include_model_error needs a shorter horizon",
            check.horizon, check.rollouts
        )),
        rollouts => Ok((episodes, rollouts)),
    }
}

/// The episode ids a model's training metrics record: `validation_episodes`, and per member of an
/// ensemble `out_of_bag_episodes`, the training episodes its resample left out (none for a single
/// model, or an ensemble trained before they were recorded).
fn checked_episode_ids(metrics_json: &str) -> (Vec<String>, Vec<Vec<String>>) {
    let metrics: serde_json::Value = serde_json::from_str(metrics_json).unwrap_or_default();
    let ids = |list: &serde_json::Value| -> Vec<String> {
        list.as_array().into_iter().flatten().filter_map(serde_json::Value::as_str).map(str::to_owned).collect()
    };
    let out_of_bag =
        metrics.get("out_of_bag_episodes").and_then(serde_json::Value::as_array).map(|m| m.iter().map(ids).collect());
    (ids(&metrics["validation_episodes"]), out_of_bag.unwrap_or_default())
}

/// The validation episodes of a transition model (indices into its training dataset of the ids
/// its training metrics record), or why the check cannot run on so few.
fn validation_episodes(model_id: ModelId, held_out: Vec<usize>) -> Result<Vec<usize>, String> {
    if held_out.len() < 2 {
        return Err(format!(
            "model {model_id} records {} validation episodes, and include_model_error compares the behaviour policy on at \
             least 2 episodes the model never trained on: train it with a validation split",
            held_out.len()
        ));
    }
    Ok(held_out)
}

/// What a stored model-based request records of its policy: an inline MLP whole, an ONNX model
/// by its digest (the file may be large), a remote policy by that fact alone.
#[derive(Serialize)]
struct StoredOnnxPolicy {
    sha256: String,
    noise_std: Vec<f64>,
    action_low: Vec<f64>,
    action_high: Vec<f64>,
}

/// How a stored request records `target`: an inline MLP whole, or an ONNX model by digest.
fn stored_policy(target: &TargetPolicy) -> (Option<&MlpPolicy>, Option<StoredOnnxPolicy>) {
    match target {
        TargetPolicy::Mlp(p) => (Some(p), None),
        TargetPolicy::Onnx(p) => (
            None,
            Some(StoredOnnxPolicy {
                sha256: p.digest().to_string(),
                noise_std: p.noise_std().to_vec(),
                action_low: p.action_low().to_vec(),
                action_high: p.action_high().to_vec(),
            }),
        ),
    }
}

/// One policy of a stored policy-set request.
#[derive(Serialize)]
struct StoredSetPolicy<'a> {
    policy_name: &'a str,
    policy: Option<&'a MlpPolicy>,
    #[serde(skip_serializing_if = "Option::is_none")]
    onnx_policy: Option<StoredOnnxPolicy>,
}

/// A policy-set request as stored beside the result.
#[derive(Serialize)]
struct StoredPolicySetRequest<'a> {
    estimator: &'static str,
    model_id: i64,
    policies: Vec<StoredSetPolicy<'a>>,
    horizon: u32,
    gamma: f64,
    rollouts: u64,
    seed: u64,
    confidence_level: f64,
    batch_size: usize,
    start_states_given: bool,
    start_state_count: usize,
    independent_streams: bool,
    probability_draws: usize,
    /// The request's sampler override; unset (the trained setting) is not written.
    #[serde(skip_serializing_if = "Option::is_none")]
    sampler_steps: Option<u32>,
}

/// The request as stored beside the result.
#[derive(Serialize)]
struct StoredRequest<'a> {
    estimator: &'static str,
    model_id: i64,
    policy_name: &'a str,
    policy: Option<&'a MlpPolicy>,
    #[serde(skip_serializing_if = "Option::is_none")]
    onnx_policy: Option<StoredOnnxPolicy>,
    remote_policy: bool,
    horizon: u32,
    gamma: f64,
    rollouts: u64,
    seed: u64,
    confidence_level: f64,
    batch_size: usize,
    start_states_given: bool,
    start_state_count: usize,
    return_quantile_levels: &'a [f64],
    cvar_levels: &'a [f64],
    /// The request's sampler override; unset (the trained setting) is not written.
    #[serde(skip_serializing_if = "Option::is_none")]
    sampler_steps: Option<u32>,
    /// Shards the rollouts ran in; unset (one run) is not written.
    #[serde(skip_serializing_if = "Option::is_none")]
    shards: Option<u32>,
    /// The interval adds the behaviour check's model error; unset (false) is not written.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    include_model_error: bool,
}

/// An importance-sampling request as stored beside the result.
#[derive(Serialize)]
struct StoredImportanceRequest<'a> {
    estimator: &'static str,
    model_id: Option<i64>,
    dataset_id: i64,
    policy_name: &'a str,
    policy: &'a MlpPolicy,
    horizon: u32,
    gamma: f64,
    confidence_level: f64,
    /// As requested; the bound used is in the result.
    log_weight_clip: Option<f64>,
    interval_method: IntervalMethod,
}

/// An FQE or doubly robust request as stored beside the result.
#[derive(Serialize)]
struct StoredFittedQRequest<'a> {
    estimator: &'static str,
    model_id: i64,
    dataset_id: i64,
    policy_name: &'a str,
    policy: &'a MlpPolicy,
    policy_digest: &'a str,
    horizon: u32,
    gamma: f64,
    confidence_level: f64,
    seed: u64,
    /// FQE: the start states valued.
    start_states_given: bool,
    start_state_count: usize,
    /// DR: as requested; the bound used is in the result.
    log_weight_clip: Option<f64>,
    /// DR: the interval asked for.
    interval_method: Option<IntervalMethod>,
}

/// Policy actions averaged per start state for `V(s₀) = E_π Q(s₀, a, H)` (FQE): few states, so
/// enough that the action noise is small beside the spread between states.
const FQE_START_ACTION_SAMPLES: usize = 64;
/// Policy actions averaged per logged next state for DR's `V(s')`: one per logged step, so fewer;
/// the noise this leaves is part of the DR terms and counted by their interval.
const DR_ACTION_SAMPLES: usize = 8;
/// Bootstrap resamples of the start states behind an FQE interval.
const FQE_BOOTSTRAP_RESAMPLES: usize = 2000;

/// Refuses a Q-function fitted for another policy, horizon or discount than the request's.
fn check_fqe_fit(
    model_id: ModelId,
    fqe: &FqeModel,
    policy: &MlpPolicy,
    horizon: u32,
    gamma: f64,
) -> Result<(), ApiError> {
    let digest = ope_registry::policy_digest(policy);
    if digest != fqe.policy_digest() {
        return Err(ApiError::FailedPrecondition(format!(
            "model {model_id} is the Q-function of the policy with digest {}, and the request's policy has digest \
             {digest}: train an FQE model for this policy (MODEL_KIND_FQE with fqe.policy), or send the policy it was \
             trained for",
            fqe.policy_digest()
        )));
    }
    if horizon != fqe.horizon() || gamma != fqe.gamma() {
        return Err(ApiError::FailedPrecondition(format!(
            "model {model_id} was fitted for horizon {} and gamma {}, and the request asks for horizon {horizon} and \
             gamma {gamma}: a Q-function answers for its own H and γ only",
            fqe.horizon(),
            fqe.gamma()
        )));
    }
    Ok(())
}

/// Refuses return-distribution levels for an estimator that rolls nothing out.
fn no_return_levels(r: &pb::EvaluatePolicyRequest, estimator: &str) -> Result<(), ApiError> {
    for (field, levels) in [("return_quantile_levels", &r.return_quantile_levels), ("cvar_levels", &r.cvar_levels)] {
        if !levels.is_empty() {
            return Err(ApiError::invalid(
                field,
                format!("only model-based evaluations have per-rollout returns; {estimator} takes none"),
            ));
        }
    }
    Ok(())
}

/// The interval an importance-sampling or DR request asks for: the t-interval unless it names the
/// empirical-Bernstein one (anything else is refused by the config's validation).
fn importance_interval(r: &pb::EvaluatePolicyRequest) -> Result<IntervalMethod, ApiError> {
    Ok(convert::interval_method(r.interval_method)?.unwrap_or(IntervalMethod::StudentT))
}

/// Where importance sampling takes its episodes from: exactly one of `model_id` (its training
/// dataset) and `dataset_id`.
fn importance_subject(r: &pb::EvaluatePolicyRequest) -> Result<EvaluationSubject, ApiError> {
    match (r.model_id, r.dataset_id) {
        (0, Some(d)) => Ok(EvaluationSubject::Dataset(DatasetId(d))),
        (m, None) if m != 0 => Ok(EvaluationSubject::Model(ModelId(m))),
        (0, None) => Err(ApiError::invalid(
            "dataset_id",
            "importance sampling needs data: set dataset_id, or model_id to weight that model's training dataset",
        )),
        _ => Err(ApiError::invalid("dataset_id", "set either dataset_id or model_id, not both")),
    }
}

impl Evaluations {
    /// The evaluation an earlier request with this retry key created, when a retry should follow
    /// it: running or succeeded (a failed or cancelled one runs again).
    async fn earlier(
        &self,
        created_by: Option<&str>,
        key: Option<&RequestKey>,
    ) -> Result<Option<EvaluationRecord>, ApiError> {
        let Some(key) = key else { return Ok(None) };
        let earlier = self.state.store.evaluation_for_request(created_by, key).await?;
        Ok(earlier.filter(|e| matches!(e.state, EvaluationState::Running | EvaluationState::Succeeded)))
    }

    /// Stores `prepared` as a running evaluation and runs it; or, when a request with the same
    /// retry key got there first, drops it (freeing its compute slot) and returns that one.
    async fn start(&self, prepared: Prepared, caller: Caller) -> Result<EvaluationRecord, ApiError> {
        let Prepared { subject, request_json, rollouts_total, work } = prepared;
        let created = self
            .state
            .store
            .create_evaluation(subject, &request_json, caller.created_by.as_deref(), caller.request.as_ref())
            .await?;
        match created {
            CreatedEvaluation::New(record) => {
                tracing::info!(evaluation = %record.id, "evaluation started");
                running::launch(self.state.store.clone(), self.state.running.clone(), &record, rollouts_total, work);
                Ok(record)
            }
            CreatedEvaluation::Earlier(record) => Ok(record),
        }
    }

    /// The `EvaluateRemotePolicy` progress and estimate messages of evaluation `record`.
    fn follow_remote(&self, record: EvaluationRecord) -> Result<RemoteStream, ApiError> {
        running::follow(self.state.store.clone(), &self.state.running, record, |evaluation_id, event| {
            let event = match event {
                Event::Progress(p) => RemoteEvent::Progress(p),
                Event::Answer(Answer::Estimate(e)) => RemoteEvent::Estimate(*e),
                // A retry key names the first request's evaluation, which is a remote one.
                Event::Answer(Answer::PolicySet(_)) => {
                    return Err(Status::internal(format!("evaluation {evaluation_id} is a policy set")))
                }
            };
            Ok(pb::RemoteEvaluationEvent { evaluation_id, event: Some(event) })
        })
    }

    /// The `EvaluatePolicy` (and `WatchEvaluation`) messages of evaluation `record`.
    fn follow(&self, record: EvaluationRecord) -> Result<EvaluateStream, ApiError> {
        use pb::evaluate_policy_response::Event as Message;
        running::follow(self.state.store.clone(), &self.state.running, record, |evaluation_id, event| {
            let event = match event {
                Event::Progress(p) => Message::Progress(p),
                Event::Answer(Answer::Estimate(e)) => Message::Estimate(*e),
                Event::Answer(Answer::PolicySet(set)) => Message::PolicySet(*set),
            };
            Ok(pb::EvaluatePolicyResponse { evaluation_id, event: Some(event) })
        })
    }

    /// The `EvaluatePolicySet` messages of the policy set `record`.
    fn follow_set(&self, record: EvaluationRecord) -> Result<PolicySetStream, ApiError> {
        use pb::evaluate_policy_set_response::Event as Message;
        running::follow(self.state.store.clone(), &self.state.running, record, |evaluation_id, event| {
            let event = match event {
                // Its rollouts count every policy's; a set has no single running value.
                Event::Progress(p) => Message::Progress(p),
                Event::Answer(Answer::PolicySet(set)) => Message::Estimate(*set),
                // A retry key names the first request's evaluation, which is a set.
                Event::Answer(Answer::Estimate(_)) => {
                    return Err(Status::internal(format!("evaluation {evaluation_id} is not a policy set")))
                }
            };
            Ok(pb::EvaluatePolicySetResponse { evaluation_id, event: Some(event) })
        })
    }

    /// What the behaviour check of `include_model_error` needs: one kept from before, or the
    /// episodes and rollouts it takes. Where it cannot run, `required` refuses the request and
    /// the default keeps the plain interval (`None`), which `accounts_for` then says.
    async fn model_error_inputs(
        &self,
        model_id: ModelId,
        sampler_steps: Option<u32>,
        record: &ModelRecord,
        model: &LoadedModel,
        check: BehaviorCheckConfig,
        required: bool,
    ) -> Result<Option<ModelErrorInputs>, ApiError> {
        let key = BehaviorCheckKey::new((model_id, sampler_steps), &check);
        let cannot_run = |reason: String| if required { Err(ApiError::FailedPrecondition(reason)) } else { Ok(None) };
        match self.state.behavior_check(key) {
            Some(KeptBehaviorCheck::Ran(kept)) => return Ok(Some(ModelErrorInputs::Kept(kept))),
            Some(KeptBehaviorCheck::CannotRun(reason)) => return cannot_run(reason),
            None => {}
        }
        let (ids, out_of_bag) = checked_episode_ids(&record.metrics_json);
        // A model trained without a validation split is known not to allow the check before its
        // dataset is loaded.
        if ids.len() < 2 && !required {
            return Ok(None);
        }
        let dataset = self.state.store.load_dataset(record.dataset_id).await?;
        let members = model.transition_members().map_or(1, |m| m.len());
        match behavior_check_windows(model_id, &ids, &out_of_bag, &dataset, &check, members) {
            Ok((episodes, rollouts)) => {
                Ok(Some(ModelErrorInputs::Run { dataset: Box::new(dataset), episodes, config: check, rollouts, key }))
            }
            Err(reason) => {
                self.state.keep_behavior_check(key, KeptBehaviorCheck::CannotRun(reason.clone()));
                cannot_run(reason)
            }
        }
    }

    async fn plan(&self, r: &pb::EvaluatePolicyRequest) -> Result<Plan, ApiError> {
        check_sampler_steps(r.sampler_steps)?;
        if r.dataset_id.is_some() || r.log_weight_clip.is_some() {
            let field = if r.dataset_id.is_some() { "dataset_id" } else { "log_weight_clip" };
            return Err(ApiError::invalid(
                field,
                "only importance sampling (ESTIMATOR_PDWIS, ESTIMATOR_WIS) takes it; the model-based estimator uses model_id",
            ));
        }
        match convert::interval_method(r.interval_method)? {
            None | Some(IntervalMethod::StudentT) => {}
            Some(other) => {
                return Err(ApiError::invalid(
                    "interval_method",
                    format!(
                        "the model-based estimator gives the Student t-interval of the rollout means, not {other:?}; \
                         leave it unset"
                    ),
                ))
            }
        }
        // Unset (zero) fields take the API's defaults: those of the rollout engine, except that γ
        // defaults to 1 (undiscounted returns).
        let defaults = RolloutConfig::default();
        let rollouts = if r.rollouts == 0 { defaults.rollouts } else { u64::from(r.rollouts) };
        let mut config = RolloutConfig {
            horizon: r.horizon,
            gamma: if r.gamma == 0.0 { 1.0 } else { r.gamma },
            rollouts,
            seed: r.seed,
            confidence_level: if r.confidence_level == 0.0 { defaults.confidence_level } else { r.confidence_level },
            batch_size: if r.batch_size == 0 {
                defaults.batch_size.min(rollouts as usize)
            } else {
                r.batch_size as usize
            },
            return_quantile_levels: r.return_quantile_levels.clone(),
            cvar_levels: r.cvar_levels.clone(),
            support: None,
        };
        config.validate()?;
        let limits = &self.state.limits;
        if config.horizon > limits.max_horizon {
            return Err(ApiError::invalid(
                "horizon",
                format!("{} exceeds the limit of {}", config.horizon, limits.max_horizon),
            ));
        }
        if config.rollouts > limits.max_rollouts {
            return Err(ApiError::invalid(
                "rollouts",
                format!("{} exceeds the limit of {}", config.rollouts, limits.max_rollouts),
            ));
        }
        if config.batch_size > MAX_BATCH_SIZE {
            return Err(ApiError::invalid(
                "batch_size",
                format!("{} exceeds the limit of {MAX_BATCH_SIZE}", config.batch_size),
            ));
        }
        if r.include_model_error == Some(true) && r.shards.is_some_and(|n| n > 1) {
            return Err(ApiError::invalid(
                "include_model_error",
                "the behaviour check runs on the server; it is not available with shards",
            ));
        }
        if let Some(shards) = r.shards {
            ope_estimators::check_shards(config.rollouts, shards).map_err(|e| match e {
                EvaluationError::InvalidConfig { reason, .. } => ApiError::invalid("shards", reason),
                other => other.into(),
            })?;
        }
        // Only a request that is valid waits for a slot, and only one that has a slot loads.
        let permit = self.state.compute_permit().await?;
        let model_id = ModelId(r.model_id);
        let (record, model) = self.state.model(model_id, r.sampler_steps).await?;
        if model.transition_members().is_none() {
            return Err(ApiError::FailedPrecondition(format!(
                "model {model_id} is a fitted Q-function (kind {}) of one policy, not a transition model: evaluate \
                 it with ESTIMATOR_FQE or ESTIMATOR_DR",
                record.kind
            )));
        }
        let shards = r.shards.filter(|&n| n > 1);
        if shards.is_some() && ope_registry::ShardSpec::model(&model).is_none() {
            return Err(ApiError::invalid(
                "shards",
                format!(
                    "model {model_id} is an ensemble of {} members; shards split the rollouts of a single model",
                    model.transition_members().map_or(0, |m| m.len())
                ),
            ));
        }
        let obs_dim = model.observation_dim();
        config.support = convert::state_support(&record.metrics_json, obs_dim);
        let (start_states, start_states_given) = match &r.start_states {
            Some(s) if !s.observations.is_empty() => (given_start_states(s, obs_dim, 1)?, true),
            _ => (self.state.start_states(record.dataset_id).await?, false),
        };
        // Unset, the check is added where it can run (never to shards); true requires it.
        let model_error = match r.include_model_error.unwrap_or(shards.is_none()) {
            true => {
                let required = r.include_model_error == Some(true);
                let check = behavior_check_config(&config, start_states_given);
                self.model_error_inputs(model_id, r.sampler_steps, &record, &model, check, required).await?
            }
            false => None,
        };
        Ok(Plan {
            permit,
            model_id,
            dataset_id: record.dataset_id,
            model,
            config,
            start_states,
            start_states_given,
            sampler_steps: r.sampler_steps,
            shards,
            model_error,
        })
    }

    /// The rollouts of a planned evaluation, for [`Self::start`]: on the compute pool, reporting
    /// progress after every batch and stopping at the next step once cancelled.
    fn model_based(
        &self,
        plan: Plan,
        policy_name: String,
        target: Option<TargetPolicy>,
        remote: Option<RemotePolicy>,
    ) -> Prepared {
        let Plan {
            permit,
            model_id,
            dataset_id,
            model,
            config,
            start_states,
            start_states_given,
            sampler_steps,
            shards,
            model_error,
        } = plan;
        let (policy, onnx_policy) = target.as_ref().map(stored_policy).unwrap_or_default();
        let request = StoredRequest {
            estimator: "model-based",
            model_id: model_id.0,
            policy_name: &policy_name,
            policy,
            onnx_policy,
            remote_policy: remote.is_some(),
            horizon: config.horizon,
            gamma: config.gamma,
            rollouts: config.rollouts,
            seed: config.seed,
            confidence_level: config.confidence_level,
            batch_size: config.batch_size,
            start_states_given,
            start_state_count: start_states.len() / model.observation_dim(),
            return_quantile_levels: &config.return_quantile_levels,
            cvar_levels: &config.cvar_levels,
            sampler_steps,
            shards,
            include_model_error: model_error.is_some(),
        };
        let request_json = serde_json::to_string(&request).expect("request serialises");
        let check_rollouts = model_error.as_ref().map_or(0, ModelErrorInputs::rollouts);
        let state = self.state.clone();
        let rollouts_total = config.rollouts + check_rollouts;
        let metrics = self.state.metrics.clone();
        if let (Some(shards), Some(TargetPolicy::Mlp(policy))) = (shards, &target) {
            let sharded = crate::sharded::Sharded {
                store: self.state.store.clone(),
                metrics,
                model_id,
                sampler_steps,
                model: ope_registry::ShardSpec::model(&model).expect("checked by the plan").clone(),
                policy: policy.clone(),
                start_states,
                config,
                shards,
            };
            let handle = tokio::runtime::Handle::current();
            let work: Work = Box::new(move |reporter| {
                let _permit = permit;
                let estimate = sharded.run(reporter, &handle)?;
                tracing::info!(model = %model_id, value = estimate.value, shards, "sharded rollouts merged");
                Ok(convert::Computed::Policy(Box::new(convert::StoredResult {
                    estimate,
                    model_id: Some(model_id.0),
                    dataset_id: dataset_id.0,
                    policy_name,
                })))
            });
            return Prepared { subject: EvaluationSubject::Model(model_id), request_json, rollouts_total, work };
        }
        let mut policy: Box<dyn Policy> = match (target, remote) {
            (Some(target), _) => target.into_policy(),
            (None, Some(remote)) => Box::new(remote),
            (None, None) => unreachable!("a model-based evaluation has an inline or a remote policy"),
        };
        let work: Work = Box::new(move |reporter| {
            let _permit = permit;
            let mut rollouts = RolloutCounter::new(metrics.rollouts());
            // The total counts the behaviour check's rollouts, which run after the target's, from
            // the first report on: a watcher sees only the latest report, so the one the check
            // sends at its end may be replaced by the result before anyone reads it.
            let mut on_progress = |p: &RolloutProgress| {
                rollouts.update(p.rollouts_done);
                reporter.progress(pb::EvaluationProgress {
                    rollouts_done: p.rollouts_done,
                    rollouts_total: p.rollouts_total + check_rollouts,
                    running_estimate: p.mean,
                    running_standard_error: p.standard_error,
                })
            };
            let counted = counted_members(model.transition_members().unwrap_or_default(), &metrics.transitions());
            let members: Vec<&dyn TransitionModel> = counted.iter().map(|m| m as &dyn TransitionModel).collect();
            let mut policy = reporter.stoppable(policy.as_mut());
            let mut estimate =
                ope_estimators::evaluate_ensemble(&members, &mut policy, &start_states, &config, &mut on_progress)?;
            tracing::info!(model = %model_id, value = estimate.value, "rollouts done");
            let check = match model_error {
                None => None,
                Some(ModelErrorInputs::Kept(check)) => Some(check),
                Some(ModelErrorInputs::Run { dataset, episodes, config: check_config, key, .. }) => {
                    let behavior = ope_estimators::fit_behavior_policy(&dataset)?;
                    let all = estimate.rollouts + check_rollouts;
                    // The target's estimate stays the running one while the check runs.
                    let mut on_check_progress = |done: u64| {
                        rollouts.update(estimate.rollouts + done);
                        reporter.progress(pb::EvaluationProgress {
                            rollouts_done: estimate.rollouts + done,
                            rollouts_total: all,
                            running_estimate: estimate.value,
                            running_standard_error: estimate.standard_error,
                        })
                    };
                    let check = ope_estimators::behavior_value_check(
                        &members,
                        &dataset,
                        episodes.borrowed(),
                        &behavior.policy,
                        &check_config,
                        &mut on_check_progress,
                    )?
                    .ok_or_else(|| {
                        // Planning counted its rollouts only where two episodes have windows.
                        ApiError::Internal("the planned behaviour check found fewer than 2 episodes to compare".into())
                    })?;
                    state.keep_behavior_check(key, KeptBehaviorCheck::Ran(check.clone()));
                    Some(check)
                }
            };
            if let Some(check) = check {
                let degrees_of_freedom = ope_estimators::interval_degrees_of_freedom(members.len(), estimate.rollouts);
                ope_estimators::add_model_error(&mut estimate, &check, degrees_of_freedom)?;
                tracing::info!(model = %model_id, windows = check.windows, "interval made bias-aware at the behaviour check's bound");
            }
            Ok(convert::Computed::Policy(Box::new(convert::StoredResult {
                estimate,
                model_id: Some(model_id.0),
                dataset_id: dataset_id.0,
                policy_name,
            })))
        });
        Prepared { subject: EvaluationSubject::Model(model_id), request_json, rollouts_total, work }
    }

    /// Validates an importance-sampling request and prepares the weighting of the logged episodes
    /// on the compute pool.
    async fn importance(
        &self,
        r: &pb::EvaluatePolicyRequest,
        weighting: Weighting,
        policy: MlpPolicy,
        policy_name: String,
    ) -> Result<Prepared, ApiError> {
        if r.start_states.as_ref().is_some_and(|s| !s.observations.is_empty()) {
            return Err(ApiError::invalid(
                "start_states",
                "must be unset: importance sampling weights the logged episodes from their own start states",
            ));
        }
        no_return_levels(r, "importance sampling")?;
        let defaults = RolloutConfig::default();
        let config = ImportanceConfig {
            weighting,
            horizon: r.horizon,
            gamma: if r.gamma == 0.0 { 1.0 } else { r.gamma },
            confidence_level: if r.confidence_level == 0.0 { defaults.confidence_level } else { r.confidence_level },
            log_weight_clip: r.log_weight_clip,
            interval_method: importance_interval(r)?,
        };
        config.validate()?;
        let max_horizon = self.state.limits.max_horizon;
        if config.horizon > max_horizon {
            return Err(ApiError::invalid("horizon", format!("{} exceeds the limit of {max_horizon}", config.horizon)));
        }
        let subject = importance_subject(r)?;
        let permit = self.state.compute_permit().await?;
        let dataset_id = match subject {
            EvaluationSubject::Model(m) => self.state.store.get_model(m).await?.dataset_id,
            EvaluationSubject::Dataset(d) => d,
        };
        let dataset = self.state.store.load_dataset(dataset_id).await?;
        let model_id = match subject {
            EvaluationSubject::Model(m) => Some(m.0),
            EvaluationSubject::Dataset(_) => None,
        };
        let request = StoredImportanceRequest {
            estimator: weighting.name(),
            model_id,
            dataset_id: dataset_id.0,
            policy_name: &policy_name,
            policy: &policy,
            horizon: config.horizon,
            gamma: config.gamma,
            confidence_level: config.confidence_level,
            log_weight_clip: config.log_weight_clip,
            interval_method: config.interval_method,
        };
        let request_json = serde_json::to_string(&request).expect("request serialises");
        let work: Work = Box::new(move |_| {
            let _permit = permit;
            let estimate = ope_estimators::importance_sampling(&dataset, &policy, &config)?;
            Ok(convert::Computed::Policy(Box::new(convert::StoredResult {
                estimate,
                model_id,
                dataset_id: dataset_id.0,
                policy_name,
            })))
        });
        Ok(Prepared { subject, request_json, rollouts_total: 0, work })
    }
}

impl Evaluations {
    /// Validates an FQE or doubly robust request against its FQE model and prepares the estimate
    /// on the compute pool.
    async fn fitted_q(
        &self,
        r: &pb::EvaluatePolicyRequest,
        choice: EstimatorChoice,
        policy: MlpPolicy,
        policy_name: String,
    ) -> Result<Prepared, ApiError> {
        let (estimator, name) = match choice {
            EstimatorChoice::DoublyRobust => ("dr", "ESTIMATOR_DR"),
            _ => ("fqe", "ESTIMATOR_FQE"),
        };
        if r.dataset_id.is_some() {
            return Err(ApiError::invalid(
                "dataset_id",
                format!("{name} uses the FQE model's training dataset; leave dataset_id unset"),
            ));
        }
        if choice == EstimatorChoice::FittedQ && r.log_weight_clip.is_some() {
            return Err(ApiError::invalid("log_weight_clip", "only importance sampling and ESTIMATOR_DR take it"));
        }
        no_return_levels(r, name)?;
        let requested_interval = convert::interval_method(r.interval_method)?;
        if choice == EstimatorChoice::FittedQ && requested_interval.is_some() {
            return Err(ApiError::invalid(
                "interval_method",
                "ESTIMATOR_FQE has one interval (bootstrap percentile, or Student t with an ensemble); leave it unset",
            ));
        }
        let given_starts = r.start_states.as_ref().filter(|s| !s.observations.is_empty());
        if choice == EstimatorChoice::DoublyRobust && given_starts.is_some() {
            return Err(ApiError::invalid(
                "start_states",
                "must be unset: ESTIMATOR_DR weights the logged episodes from their own start states",
            ));
        }
        if r.model_id == 0 {
            return Err(ApiError::invalid(
                "model_id",
                format!("{name} needs the id of an FQE model (MODEL_KIND_FQE) trained for this policy"),
            ));
        }
        let model_id = ModelId(r.model_id);
        let (record, model) = self.state.model(model_id, None).await?;
        let Some(members) = model.fqe_members().map(<[_]>::to_vec) else {
            return Err(ApiError::FailedPrecondition(format!(
                "model {model_id} is a {} transition model; {name} needs an FQE model (MODEL_KIND_FQE) trained for the \
                 policy",
                record.kind
            )));
        };
        let defaults = RolloutConfig::default();
        let gamma = if r.gamma == 0.0 { 1.0 } else { r.gamma };
        let confidence_level = if r.confidence_level == 0.0 { defaults.confidence_level } else { r.confidence_level };
        check_policy_dims(&policy, model.observation_dim(), model.action_dim())?;
        check_fqe_fit(model_id, &members[0], &policy, r.horizon, gamma)?;
        let seed = r.seed;
        let (compute, start_states_given, start_state_count): (FittedQWork, bool, usize) =
            if choice == EstimatorChoice::DoublyRobust {
                let config = ImportanceConfig {
                    weighting: Weighting::PerDecision,
                    horizon: r.horizon,
                    gamma,
                    confidence_level,
                    log_weight_clip: r.log_weight_clip,
                    interval_method: importance_interval(r)?,
                };
                let dataset = self.state.store.load_dataset(record.dataset_id).await?;
                ope_estimators::check_importance_inputs(&dataset, &policy, &config)?;
                let target = policy.clone();
                let compute = Box::new(move || {
                    let parts = members
                        .iter()
                        .map(|m| m.control_variates(&dataset, DR_ACTION_SAMPLES, seed))
                        .collect::<Result<Vec<_>, _>>()?;
                    let control = ControlVariates::mean(&parts).expect("members of one model value the same dataset");
                    Ok(ope_estimators::doubly_robust(&dataset, &target, &config, &control)?)
                });
                (compute, false, 0)
            } else {
                let od = model.observation_dim();
                let (starts, given) = match given_starts {
                    Some(s) => (given_start_states(s, od, 2)?, true),
                    None => (self.state.start_states(record.dataset_id).await?, false),
                };
                let config = FittedQConfig {
                    horizon: r.horizon,
                    gamma,
                    confidence_level,
                    bootstrap_resamples: FQE_BOOTSTRAP_RESAMPLES,
                    seed,
                };
                let count = starts.len() / od;
                let compute = Box::new(move || {
                    let values = members
                        .iter()
                        .map(|m| m.start_values(&starts, FQE_START_ACTION_SAMPLES, seed))
                        .collect::<Result<Vec<_>, _>>()?;
                    Ok(ope_estimators::fitted_q_estimate(&values, &config)?)
                });
                (compute, given, count)
            };
        let permit = self.state.compute_permit().await?;
        let digest = ope_registry::policy_digest(&policy);
        let request = StoredFittedQRequest {
            estimator,
            model_id: model_id.0,
            dataset_id: record.dataset_id.0,
            policy_name: &policy_name,
            policy: &policy,
            policy_digest: &digest,
            horizon: r.horizon,
            gamma,
            confidence_level,
            seed,
            start_states_given,
            start_state_count,
            log_weight_clip: r.log_weight_clip,
            interval_method: requested_interval,
        };
        let request_json = serde_json::to_string(&request).expect("request serialises");
        let dataset_id = record.dataset_id;
        let work: Work = Box::new(move |_| {
            let _permit = permit;
            let estimate = compute()?;
            Ok(convert::Computed::Policy(Box::new(convert::StoredResult {
                estimate,
                model_id: Some(model_id.0),
                dataset_id: dataset_id.0,
                policy_name,
            })))
        });
        Ok(Prepared { subject: EvaluationSubject::Model(model_id), request_json, rollouts_total: 0, work })
    }
}

/// Progress of an evaluation with no single running value (a policy set, model-based DR): the
/// rollouts done of all, the running figures 0.
fn rollout_count(rollouts_done: u64, rollouts_total: u64) -> pb::EvaluationProgress {
    pb::EvaluationProgress { rollouts_done, rollouts_total, running_estimate: 0.0, running_standard_error: 0.0 }
}

/// Rollouts per Q or V value of a model-based DR request that names none.
const MODEL_DR_ROLLOUTS: u32 = 4;
/// The most rollouts per value a model-based DR request may ask for.
const MAX_MODEL_DR_ROLLOUTS: u32 = 1000;

/// A model-based doubly robust request as stored beside the result.
#[derive(Serialize)]
struct StoredModelDrRequest<'a> {
    estimator: &'static str,
    model_id: i64,
    dataset_id: i64,
    policy_name: &'a str,
    policy: &'a MlpPolicy,
    horizon: u32,
    gamma: f64,
    confidence_level: f64,
    rollouts_per_value: u32,
    batch_size: usize,
    seed: u64,
    log_weight_clip: Option<f64>,
    interval_method: IntervalMethod,
    /// The request's sampler override; unset (the trained setting) is not written.
    #[serde(skip_serializing_if = "Option::is_none")]
    sampler_steps: Option<u32>,
}

impl Evaluations {
    /// Validates a model-based doubly robust request and prepares, on the compute pool, the
    /// rollouts of the transition model's Q and V from the logged steps and the weighted estimate.
    async fn model_doubly_robust(
        &self,
        r: &pb::EvaluatePolicyRequest,
        policy: MlpPolicy,
        policy_name: String,
    ) -> Result<Prepared, ApiError> {
        const NAME: &str = "ESTIMATOR_MODEL_DR";
        if r.dataset_id.is_some() {
            return Err(ApiError::invalid(
                "dataset_id",
                format!("{NAME} weights the model's training dataset; leave dataset_id unset"),
            ));
        }
        if r.start_states.as_ref().is_some_and(|s| !s.observations.is_empty()) {
            return Err(ApiError::invalid(
                "start_states",
                format!("must be unset: {NAME} weights the logged episodes from their own start states"),
            ));
        }
        no_return_levels(r, NAME)?;
        let rollouts_per_value = if r.rollouts == 0 { MODEL_DR_ROLLOUTS } else { r.rollouts };
        if rollouts_per_value > MAX_MODEL_DR_ROLLOUTS {
            return Err(ApiError::invalid(
                "rollouts",
                format!("{NAME} takes 1 to {MAX_MODEL_DR_ROLLOUTS} rollouts per value (got {rollouts_per_value})"),
            ));
        }
        let batch_size = match r.batch_size as usize {
            0 => RolloutConfig::DEFAULT_BATCH_SIZE,
            n if n > MAX_BATCH_SIZE => {
                return Err(ApiError::invalid("batch_size", format!("{n} exceeds the limit of {MAX_BATCH_SIZE}")))
            }
            n => n,
        };
        let defaults = RolloutConfig::default();
        let config = ImportanceConfig {
            weighting: Weighting::PerDecision,
            horizon: r.horizon,
            gamma: if r.gamma == 0.0 { 1.0 } else { r.gamma },
            confidence_level: if r.confidence_level == 0.0 { defaults.confidence_level } else { r.confidence_level },
            log_weight_clip: r.log_weight_clip,
            interval_method: importance_interval(r)?,
        };
        config.validate()?;
        let max_horizon = self.state.limits.max_horizon;
        if config.horizon > max_horizon {
            return Err(ApiError::invalid("horizon", format!("{} exceeds the limit of {max_horizon}", config.horizon)));
        }
        if r.model_id == 0 {
            return Err(ApiError::invalid("model_id", format!("{NAME} needs the id of a transition model")));
        }
        check_sampler_steps(r.sampler_steps)?;
        let permit = self.state.compute_permit().await?;
        let model_id = ModelId(r.model_id);
        let (record, model) = self.state.model(model_id, r.sampler_steps).await?;
        if model.transition_members().is_none() {
            return Err(ApiError::FailedPrecondition(format!(
                "model {model_id} is a fitted Q-function (kind {}); {NAME} needs a transition model (ESTIMATOR_DR \
                 takes an FQE model)",
                record.kind
            )));
        }
        check_policy_dims(&policy, model.observation_dim(), model.action_dim())?;
        let dataset = self.state.store.load_dataset(record.dataset_id).await?;
        ope_estimators::check_importance_inputs(&dataset, &policy, &config)?;
        let control_config = ModelControlConfig {
            horizon: config.horizon,
            gamma: config.gamma,
            rollouts_per_value,
            batch_size,
            seed: r.seed,
        };
        let rollouts_total =
            u64::from(rollouts_per_value) * ope_estimators::control_value_count(&dataset, config.horizon) as u64;
        if rollouts_total > self.state.limits.max_rollouts {
            return Err(ApiError::invalid(
                "rollouts",
                format!(
                    "{rollouts_per_value} per value make {rollouts_total} rollouts for this dataset and horizon, over \
                     the limit of {}",
                    self.state.limits.max_rollouts
                ),
            ));
        }
        let request = StoredModelDrRequest {
            estimator: "model-dr",
            model_id: model_id.0,
            dataset_id: record.dataset_id.0,
            policy_name: &policy_name,
            policy: &policy,
            horizon: config.horizon,
            gamma: config.gamma,
            confidence_level: config.confidence_level,
            rollouts_per_value,
            batch_size,
            seed: r.seed,
            log_weight_clip: config.log_weight_clip,
            interval_method: config.interval_method,
            sampler_steps: r.sampler_steps,
        };
        let request_json = serde_json::to_string(&request).expect("request serialises");
        let metrics = self.state.metrics.clone();
        let dataset_id = record.dataset_id;
        let work: Work = Box::new(move |reporter| {
            let _permit = permit;
            let started = std::time::Instant::now();
            let mut rollouts = RolloutCounter::new(metrics.rollouts());
            let mut on_progress = |p: &ControlProgress| {
                rollouts.update(p.rollouts_done);
                reporter.progress(rollout_count(p.rollouts_done, p.rollouts_total))
            };
            let counted = counted_members(model.transition_members().unwrap_or_default(), &metrics.transitions());
            let members: Vec<&dyn TransitionModel> = counted.iter().map(|m| m as &dyn TransitionModel).collect();
            let mut target = policy.clone();
            let mut stoppable = reporter.stoppable(&mut target);
            let control = ope_estimators::model_control_variates(
                &members,
                &mut stoppable,
                &dataset,
                &control_config,
                &mut on_progress,
            )?;
            let mut estimate = ope_estimators::doubly_robust(&dataset, &policy, &config, &control)?;
            estimate.estimator = format!("doubly-robust/model-{}", members.first().map_or("", |m| m.kind()));
            // The rollouts are most of the work; the weighting alone timed itself.
            estimate.wall_time_s = started.elapsed().as_secs_f64();
            tracing::info!(model = %model_id, value = estimate.value, "model-based DR done");
            Ok(convert::Computed::Policy(Box::new(convert::StoredResult {
                estimate,
                model_id: Some(model_id.0),
                dataset_id: dataset_id.0,
                policy_name,
            })))
        });
        Ok(Prepared { subject: EvaluationSubject::Model(model_id), request_json, rollouts_total, work })
    }
}

/// The FQE or DR computation of [`Evaluations::fitted_q`], before its slot is taken.
type FittedQWork = Box<dyn FnOnce() -> Result<ope_core::ValueEstimate, ApiError> + Send>;

fn check_policy_dims(policy: &dyn Policy, observation_dim: usize, action_dim: usize) -> Result<(), ApiError> {
    if policy.observation_dim() != observation_dim || policy.action_dim() != action_dim {
        return Err(ApiError::Policy(PolicyError::ShapeMismatch {
            policy_obs: policy.observation_dim(),
            policy_act: policy.action_dim(),
            model_obs: observation_dim,
            model_act: action_dim,
        }));
    }
    Ok(())
}

fn check_policy_shape(policy: &dyn Policy, model: &LoadedModel) -> Result<(), ApiError> {
    check_policy_dims(policy, model.observation_dim(), model.action_dim())
}

/// A policy that lives with the client: every call sends the observations down the response
/// stream and waits for the client's actions on the request stream.
struct RemotePolicy {
    observation_dim: usize,
    action_dim: usize,
    events: mpsc::Sender<Result<pb::RemoteEvaluationEvent, Status>>,
    actions: std::sync::mpsc::Receiver<pb::ActionBatch>,
    next_batch_id: u64,
    timeout: Duration,
}

impl Policy for RemotePolicy {
    fn observation_dim(&self) -> usize {
        self.observation_dim
    }

    fn action_dim(&self) -> usize {
        self.action_dim
    }

    fn act(&mut self, observations: &[f32], _rng: &mut dyn rand::RngCore) -> Result<Vec<f32>, PolicyError> {
        let rows = observations.len() / self.observation_dim;
        let batch_id = self.next_batch_id;
        self.next_batch_id += 1;
        let event = pb::RemoteEvaluationEvent {
            event: Some(RemoteEvent::Observations(pb::ObservationBatch {
                batch_id,
                rows: rows as u32,
                observations: observations.to_vec(),
            })),
            evaluation_id: 0,
        };
        self.events.blocking_send(Ok(event)).map_err(|_| PolicyError::Failed("the client closed the stream".into()))?;
        let answer = self.actions.recv_timeout(self.timeout).map_err(|e| match e {
            std::sync::mpsc::RecvTimeoutError::Timeout => {
                PolicyError::TimedOut(format!("no actions for batch {batch_id} within {} s", self.timeout.as_secs()))
            }
            std::sync::mpsc::RecvTimeoutError::Disconnected => {
                PolicyError::Failed("the client closed the stream".into())
            }
        })?;
        if answer.batch_id != batch_id {
            return Err(PolicyError::Failed(format!(
                "actions answer batch {}, expected batch {batch_id}",
                answer.batch_id
            )));
        }
        if answer.actions.len() != rows * self.action_dim {
            return Err(PolicyError::Failed(format!(
                "batch {batch_id}: {} action values, expected {rows} rows × {} = {}",
                answer.actions.len(),
                self.action_dim,
                rows * self.action_dim
            )));
        }
        if let Some(i) = answer.actions.iter().position(|a| !a.is_finite()) {
            return Err(PolicyError::Failed(format!("batch {batch_id}: action value {i} is not finite")));
        }
        Ok(answer.actions)
    }
}

type PolicySetStream = Pin<Box<dyn Stream<Item = Result<pb::EvaluatePolicySetResponse, Status>> + Send>>;
type EvaluateStream = Pin<Box<dyn Stream<Item = Result<pb::EvaluatePolicyResponse, Status>> + Send>>;
type RemoteStream = Pin<Box<dyn Stream<Item = Result<pb::RemoteEvaluationEvent, Status>> + Send>>;

#[tonic::async_trait]
impl EvaluationService for Evaluations {
    type EvaluatePolicyStream = EvaluateStream;

    async fn evaluate_policy(
        &self,
        request: Request<pb::EvaluatePolicyRequest>,
    ) -> Result<Response<Self::EvaluatePolicyStream>, Status> {
        let created_by = auth::caller(&request).map(|p| p.name);
        let r = request.into_inner();
        let request = retry_key("request_id", &r)?;
        let choice = convert::estimator(r.estimator)?;
        // Only model-based evaluations report progress; the others answer with the estimate alone.
        let estimate_only = |stream: EvaluateStream| -> EvaluateStream {
            Box::pin(stream.filter(|m| {
                let progress = matches!(
                    m,
                    Ok(pb::EvaluatePolicyResponse {
                        event: Some(pb::evaluate_policy_response::Event::Progress(_)),
                        ..
                    })
                );
                std::future::ready(!progress)
            }))
        };
        let answer = |record: EvaluationRecord| -> Result<EvaluateStream, ApiError> {
            let stream = self.follow(record)?;
            let rolls_out = matches!(choice, EstimatorChoice::ModelBased | EstimatorChoice::ModelDoublyRobust);
            Ok(if rolls_out { stream } else { estimate_only(stream) })
        };
        if let Some(earlier) = self.earlier(created_by.as_deref(), request.as_ref()).await? {
            // A retry follows the first request's evaluation: its stored estimate as the only
            // message once it succeeded, its progress and estimate while it runs.
            return Ok(Response::new(answer(earlier)?));
        }
        let caller = Caller { created_by, request };
        let Some(policy_message) = r.policy.as_ref() else {
            return Err(ApiError::invalid(
                "policy",
                "an inline policy is required (use EvaluateRemotePolicy for client-side policies)",
            )
            .into());
        };
        let name = policy_message.name.clone();
        if r.sampler_steps.is_some()
            && !matches!(choice, EstimatorChoice::ModelBased | EstimatorChoice::ModelDoublyRobust)
        {
            return Err(ApiError::invalid(
                "sampler_steps",
                "only estimators that sample from a transition model (ESTIMATOR_MODEL_BASED, ESTIMATOR_MODEL_DR) take it",
            )
            .into());
        }
        if r.include_model_error == Some(true) && choice != EstimatorChoice::ModelBased {
            return Err(ApiError::invalid(
                "include_model_error",
                "only the model-based estimator (ESTIMATOR_MODEL_BASED) adds model error to its interval; the others \
                 say in accounts_for what theirs counts",
            )
            .into());
        }
        if r.shards.is_some() && choice != EstimatorChoice::ModelBased {
            return Err(ApiError::invalid(
                "shards",
                "only the model-based estimator (ESTIMATOR_MODEL_BASED) splits its rollouts into shards",
            )
            .into());
        }
        let prepared = match choice {
            EstimatorChoice::Importance(weighting) => {
                self.importance(&r, weighting, convert::policy(policy_message)?, name).await?
            }
            EstimatorChoice::ModelDoublyRobust => {
                self.model_doubly_robust(&r, convert::policy(policy_message)?, name).await?
            }
            EstimatorChoice::FittedQ | EstimatorChoice::DoublyRobust => {
                self.fitted_q(&r, choice, convert::policy(policy_message)?, name).await?
            }
            EstimatorChoice::ModelBased => {
                let target = convert::target_policy(policy_message, "policy").await?;
                if r.shards.is_some_and(|n| n > 1) && !matches!(target, TargetPolicy::Mlp(_)) {
                    return Err(ApiError::invalid(
                        "shards",
                        "an ONNX policy is not sent to the workers that run shards; shards need an inline MLP policy",
                    )
                    .into());
                }
                let plan = self.plan(&r).await?;
                check_policy_shape(target.as_policy(), &plan.model)?;
                self.model_based(plan, name, Some(target), None)
            }
        };
        let record = self.start(prepared, caller).await?;
        Ok(Response::new(answer(record)?))
    }

    type EvaluatePolicySetStream = PolicySetStream;

    async fn evaluate_policy_set(
        &self,
        request: Request<pb::EvaluatePolicySetRequest>,
    ) -> Result<Response<Self::EvaluatePolicySetStream>, Status> {
        let created_by = auth::caller(&request).map(|p| p.name);
        let r = request.into_inner();
        let request = convert::request_id("request_id", &r.request_id)?
            .map(|request_id| RequestKey { request_id, digest: convert::policy_set_request_digest(&r) });
        if let Some(earlier) = self.earlier(created_by.as_deref(), request.as_ref()).await? {
            return Ok(Response::new(self.follow_set(earlier)?));
        }
        if convert::estimator(r.estimator)? != EstimatorChoice::ModelBased {
            return Err(ApiError::invalid(
                "estimator",
                "a policy set is evaluated by model-based rollouts with common random numbers only; importance \
                 sampling, FQE and DR have no rollouts to pair (evaluate each policy with EvaluatePolicy)",
            )
            .into());
        }
        let (min, max) = (ope_estimators::MIN_POLICIES, ope_estimators::MAX_POLICIES);
        if !(min..=max).contains(&r.policies.len()) {
            return Err(ApiError::invalid(
                "policies",
                format!("a set holds {min} to {max} inline policies (got {})", r.policies.len()),
            )
            .into());
        }
        let mut names = Vec::with_capacity(r.policies.len());
        let mut policies = Vec::with_capacity(r.policies.len());
        for (i, p) in r.policies.iter().enumerate() {
            policies.push(convert::target_policy(p, &format!("policies[{i}]")).await?);
            names.push(p.name.clone());
        }
        let probability_draws = match r.probability_draws {
            0 => ope_estimators::DEFAULT_PROBABILITY_DRAWS,
            n => n as usize,
        };
        let random_numbers = if r.independent_streams { RandomNumbers::Independent } else { RandomNumbers::Common };
        // The rollout fields mean what they mean for one policy: validate, queue for a slot and
        // load exactly as EvaluatePolicy does.
        let single = pb::EvaluatePolicyRequest {
            model_id: r.model_id,
            horizon: r.horizon,
            gamma: r.gamma,
            rollouts: r.rollouts,
            seed: r.seed,
            confidence_level: r.confidence_level,
            start_states: r.start_states.clone(),
            batch_size: r.batch_size,
            sampler_steps: r.sampler_steps,
            // A set's intervals are on paired differences, which the behaviour check does not bound.
            include_model_error: Some(false),
            ..Default::default()
        };
        // Refused before waiting for a slot, like every other field.
        if probability_draws > ope_estimators::MAX_PROBABILITY_DRAWS {
            return Err(ApiError::invalid(
                "probability_draws",
                format!("{probability_draws} exceeds the limit of {}", ope_estimators::MAX_PROBABILITY_DRAWS),
            )
            .into());
        }
        let Plan {
            permit,
            model_id,
            dataset_id,
            model,
            config: rollout,
            start_states,
            start_states_given,
            sampler_steps,
            shards: _,
            model_error: _,
        } = self.plan(&single).await?;
        for (i, policy) in policies.iter().enumerate() {
            check_policy_shape(policy.as_policy(), &model)
                .map_err(|e| ApiError::invalid(&format!("policies[{i}]"), e))?;
        }
        let stored = StoredPolicySetRequest {
            estimator: "model-based-policy-set",
            model_id: model_id.0,
            policies: policies
                .iter()
                .zip(&names)
                .map(|(target, name)| {
                    let (policy, onnx_policy) = stored_policy(target);
                    StoredSetPolicy { policy_name: name, policy, onnx_policy }
                })
                .collect(),
            horizon: rollout.horizon,
            gamma: rollout.gamma,
            rollouts: rollout.rollouts,
            seed: rollout.seed,
            confidence_level: rollout.confidence_level,
            batch_size: rollout.batch_size,
            start_states_given,
            start_state_count: start_states.len() / model.observation_dim(),
            independent_streams: r.independent_streams,
            probability_draws,
            sampler_steps,
        };
        let request_json = serde_json::to_string(&stored).expect("request serialises");
        let rollouts_total = rollout.rollouts * policies.len() as u64;
        let config = PolicySetConfig { rollout, random_numbers, probability_draws };
        let metrics = self.state.metrics.clone();
        let work: Work = Box::new(move |reporter| {
            let _permit = permit;
            let mut rollouts = RolloutCounter::new(metrics.rollouts());
            let mut on_progress = |p: &PolicySetProgress| {
                rollouts.update(p.rollouts_done);
                reporter.progress(rollout_count(p.rollouts_done, p.rollouts_total))
            };
            let counted = counted_members(model.transition_members().unwrap_or_default(), &metrics.transitions());
            let members: Vec<&dyn TransitionModel> = counted.iter().map(|m| m as &dyn TransitionModel).collect();
            let mut stoppable: Vec<_> = policies.iter_mut().map(|p| reporter.stoppable(p.as_policy_mut())).collect();
            let mut refs: Vec<&mut dyn Policy> = stoppable.iter_mut().map(|p| p as &mut dyn Policy).collect();
            let set =
                ope_estimators::evaluate_policy_set(&members, &mut refs, &start_states, &config, &mut on_progress)?;
            tracing::info!(model = %model_id, policies = names.len(), "policy set evaluated");
            Ok(convert::Computed::PolicySet(Box::new(convert::policy_set_estimate(
                &set,
                &names,
                model_id.0,
                dataset_id.0,
                config.probability_draws,
            ))))
        });
        let prepared = Prepared { subject: EvaluationSubject::Model(model_id), request_json, rollouts_total, work };
        let record = self.start(prepared, Caller { created_by, request }).await?;
        Ok(Response::new(self.follow_set(record)?))
    }

    type EvaluateRemotePolicyStream = RemoteStream;

    async fn evaluate_remote_policy(
        &self,
        request: Request<Streaming<pb::RemotePolicyMessage>>,
    ) -> Result<Response<Self::EvaluateRemotePolicyStream>, Status> {
        let created_by = auth::caller(&request).map(|p| p.name);
        let mut inbound = request.into_inner();
        let r = match inbound.next().await {
            Some(Ok(pb::RemotePolicyMessage { message: Some(RemoteMessage::Request(r)) })) => r,
            Some(Ok(_)) => {
                return Err(ApiError::invalid("message", "the first message must be the evaluation request").into())
            }
            Some(Err(s)) => return Err(ApiError::client_stream(&s, 0, self.state.limits.max_message_bytes).into()),
            None => {
                return Err(
                    ApiError::invalid("message", "the stream is empty; send the evaluation request first").into()
                )
            }
        };
        if r.policy.is_some() {
            return Err(ApiError::invalid("request.policy", "must be unset: the client answers with actions").into());
        }
        let request = retry_key("request.request_id", &r)?;
        if let Some(earlier) = self.earlier(created_by.as_deref(), request.as_ref()).await? {
            // A retry follows the first request's evaluation and is asked for no actions: the key
            // is the client's word that its policy is the same one (the service never sees it).
            return Ok(Response::new(self.follow_remote(earlier)?));
        }
        if convert::estimator(r.estimator)? != EstimatorChoice::ModelBased {
            return Err(ApiError::invalid(
                "request.estimator",
                "importance sampling needs the target's log-density, and FQE and DR the policy an FQE model was \
                 trained for, which a client-side policy does not give; send the policy inline with EvaluatePolicy",
            )
            .into());
        }
        if r.shards.is_some() {
            return Err(ApiError::invalid(
                "request.shards",
                "a client-side policy answers one stream of observations; shards need an inline MLP policy",
            )
            .into());
        }
        let plan = self.plan(&r).await?;
        let (events_tx, events_rx) = mpsc::channel(4);
        let (actions_tx, actions_rx) = std::sync::mpsc::channel();
        // Forward the client's action batches to the policy; anything else ends the evaluation.
        // The forwarder holds only a weak sender, so the response stream ends with the estimate
        // even while the client keeps its side open.
        let protocol_tx = events_tx.downgrade();
        tokio::spawn(async move {
            while let Some(message) = inbound.next().await {
                match message {
                    Ok(pb::RemotePolicyMessage { message: Some(RemoteMessage::Actions(batch)) }) => {
                        if actions_tx.send(batch).is_err() {
                            return;
                        }
                    }
                    Ok(_) => {
                        let status =
                            ApiError::invalid("message", "after the request only action batches may be sent").into();
                        if let Some(tx) = protocol_tx.upgrade() {
                            let _ = tx.send(Err(status)).await;
                        }
                        return;
                    }
                    Err(_) => return,
                }
            }
        });
        let policy = RemotePolicy {
            observation_dim: plan.model.observation_dim(),
            action_dim: plan.model.action_dim(),
            events: events_tx,
            actions: actions_rx,
            next_batch_id: 0,
            timeout: self.state.limits.remote_policy_timeout,
        };
        let prepared = self.model_based(plan, "remote".to_string(), None, Some(policy));
        let caller = Caller { created_by, request };
        let record = self.start(prepared, caller).await?;
        // The policy's observation batches (their stream ends when the rollouts no longer need the
        // policy) beside the evaluation's progress and estimate.
        let evaluation_id = record.id.0;
        let observations = ReceiverStream::new(events_rx)
            .map(move |event| event.map(|e| pb::RemoteEvaluationEvent { evaluation_id, ..e }));
        let stream = futures::stream::select(observations, self.follow_remote(record)?);
        Ok(Response::new(Box::pin(stream)))
    }

    async fn watch_evaluation(
        &self,
        request: Request<pb::WatchEvaluationRequest>,
    ) -> Result<Response<Self::WatchEvaluationStream>, Status> {
        let id = EvaluationId(request.into_inner().id);
        let record = self.state.store.get_evaluation(id).await.map_err(ApiError::from)?;
        Ok(Response::new(self.follow(record)?))
    }

    type WatchEvaluationStream = EvaluateStream;

    async fn cancel_evaluation(
        &self,
        request: Request<pb::CancelEvaluationRequest>,
    ) -> Result<Response<pb::Evaluation>, Status> {
        let only_own = auth::only_own(&request);
        let id = EvaluationId(request.into_inner().id);
        let record =
            self.state.store.request_evaluation_cancel(id, only_own.as_deref()).await.map_err(ApiError::from)?;
        // Heard at once here; a server process that runs it elsewhere hears it from the store.
        self.state.running.cancel(id);
        tracing::info!(evaluation = %id, "evaluation cancel requested");
        Ok(Response::new(convert::evaluation(&record)?))
    }

    async fn get_evaluation(
        &self,
        request: Request<pb::GetEvaluationRequest>,
    ) -> Result<Response<pb::Evaluation>, Status> {
        let record =
            self.state.store.get_evaluation(EvaluationId(request.into_inner().id)).await.map_err(ApiError::from)?;
        Ok(Response::new(convert::evaluation(&record)?))
    }

    async fn list_evaluations(
        &self,
        request: Request<pb::ListEvaluationsRequest>,
    ) -> Result<Response<pb::ListEvaluationsResponse>, Status> {
        let r = request.into_inner();
        let after = convert::page_token(&r.page_token)?.map(EvaluationId);
        let (records, next) = self
            .state
            .store
            .list_evaluations(
                convert::page_size(r.page_size),
                after,
                r.model_id.map(ModelId),
                r.dataset_id.map(DatasetId),
            )
            .await
            .map_err(ApiError::from)?;
        Ok(Response::new(pb::ListEvaluationsResponse {
            evaluations: records.iter().map(convert::evaluation).collect::<Result<_, _>>()?,
            next_page_token: next.map(|id| id.0.to_string()).unwrap_or_default(),
        }))
    }
}
/// The client's start states: a whole number of observations of `obs_dim` values, at least
/// `min_rows` of them, all finite.
fn given_start_states(s: &pb::StartStates, obs_dim: usize, min_rows: usize) -> Result<Arc<Vec<f32>>, ApiError> {
    let len = s.observations.len();
    if !len.is_multiple_of(obs_dim) || len < min_rows * obs_dim {
        let at_least = if min_rows > 1 { format!(" (at least {min_rows})") } else { String::new() };
        return Err(ApiError::invalid(
            "start_states.observations",
            format!("{len} values are not a whole number{at_least} of observations of dimension {obs_dim}"),
        ));
    }
    if let Some(i) = s.observations.iter().position(|v| !v.is_finite()) {
        return Err(ApiError::invalid("start_states.observations", format!("value {i} is not finite")));
    }
    Ok(Arc::new(s.observations.clone()))
}
