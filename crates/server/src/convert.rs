//! Conversions between `ope.v1` messages and domain types. Validation of request fields happens
//! here, once, so handlers work with checked domain values.

use ope_core::{
    DatasetStats, DimStats, ImportanceDiagnostics, Interval, IntervalMethod, IntervalSource, MlpPolicy,
    ReturnDistribution, ValueEstimate,
};
use ope_estimators::{MeanWithInterval, PolicySetEstimate, RandomNumbers, SelfCheck, StateBox, Weighting};
use ope_proto::v1 as pb;
use ope_store::{DatasetRecord, EvaluationRecord, EvaluationState, JobRecord, JobState, ModelRecord};
use serde::{Deserialize, Serialize};

use crate::ApiError;

pub(crate) fn timestamp(unix_ms: i64) -> pbjson_types::Timestamp {
    pbjson_types::Timestamp { seconds: unix_ms.div_euclid(1000), nanos: (unix_ms.rem_euclid(1000) * 1_000_000) as i32 }
}

fn column(s: &DimStats) -> pb::ColumnStats {
    pb::ColumnStats { min: s.min, max: s.max, mean: s.mean, std: s.std }
}

fn statistics(s: &DatasetStats) -> pb::DatasetStatistics {
    pb::DatasetStatistics {
        steps: s.steps as u64,
        episodes: s.episodes as u64,
        observation_dim: s.observation_dim as u32,
        action_dim: s.action_dim as u32,
        observation: s.observation.iter().map(column).collect(),
        action: s.action.iter().map(column).collect(),
        next_observation: s.next_observation.iter().map(column).collect(),
        reward: Some(column(&s.reward)),
        episode_return: Some(column(&s.episode_return)),
        episode_length: Some(column(&s.episode_length)),
        terminal_episodes: s.terminal_episodes as u64,
        truncated_episodes: s.truncated_episodes as u64,
        has_behavior_log_probs: s.has_behavior_log_probs,
    }
}

pub(crate) fn dataset(r: &DatasetRecord) -> pb::Dataset {
    pb::Dataset {
        id: r.id.0,
        name: r.name.clone(),
        description: r.description.clone(),
        metadata: r.metadata.clone().into_iter().collect(),
        statistics: Some(statistics(&r.stats)),
        created_at: Some(timestamp(r.created_at)),
        size_bytes: r.size_bytes,
        created_by: r.created_by.clone().unwrap_or_default(),
    }
}

/// The proto value of a stored kind name (unspecified for a kind this build does not know).
pub(crate) fn model_kind(kind: &str) -> pb::ModelKind {
    ope_registry::Kind::from_name(kind).map_or(pb::ModelKind::Unspecified, |k| k.proto())
}

pub(crate) fn job_state(s: JobState) -> pb::JobState {
    match s {
        JobState::Queued => pb::JobState::Queued,
        JobState::Running => pb::JobState::Running,
        JobState::Succeeded => pb::JobState::Succeeded,
        JobState::Failed => pb::JobState::Failed,
        JobState::Cancelled => pb::JobState::Cancelled,
    }
}

pub(crate) fn job(r: &JobRecord) -> pb::Job {
    // A record that does not parse is reported as no progress and says why in progress_error,
    // never as zeros that look real.
    let (progress, progress_error) =
        match r.progress_json.as_deref().map(serde_json::from_str::<ope_store::JobProgress>) {
            None => (None, String::new()),
            Some(Ok(p)) => (Some(p), String::new()),
            Some(Err(e)) => {
                tracing::warn!(job = %r.id, error = %e, "the stored progress of the job is unreadable");
                (None, format!("the stored progress report of job {} is unreadable: {e}", r.id))
            }
        };
    pb::Job {
        id: r.id.0,
        dataset_id: r.dataset_id.0,
        kind: model_kind(&r.kind) as i32,
        state: job_state(r.state) as i32,
        progress: progress.map(|p| pb::JobProgress {
            stage: p.stage,
            step: p.step,
            total_steps: p.total_steps,
            train_loss: p.train_loss.unwrap_or(f64::NAN),
            validation_loss: p.validation_loss,
            eta_seconds: p.eta_seconds,
            checkpoint_error: p.checkpoint_error.unwrap_or_default(),
        }),
        error: r.error.clone().unwrap_or_default(),
        model_id: r.model_id.map(|m| m.0),
        attempts: r.attempts,
        created_at: Some(timestamp(r.created_at)),
        updated_at: Some(timestamp(r.updated_at)),
        config_json: r.config_json.clone(),
        seed: r.seed,
        created_by: r.created_by.clone().unwrap_or_default(),
        progress_error,
    }
}

/// Longest `request_id` a client may send.
pub(crate) const MAX_REQUEST_ID_LEN: usize = 128;

/// The checked `request_id` of a create request at `field`: `None` when empty (no key).
pub(crate) fn request_id(field: &str, id: &str) -> Result<Option<String>, ApiError> {
    if id.is_empty() {
        return Ok(None);
    }
    if let Some(bad) = id.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.' | ':'))) {
        return Err(ApiError::invalid(field, format!("{bad:?} is not allowed; use A-Z a-z 0-9 - _ . :")));
    }
    // Only ASCII is left, so bytes are characters.
    if id.len() > MAX_REQUEST_ID_LEN {
        return Err(ApiError::invalid(field, format!("{} characters, at most {MAX_REQUEST_ID_LEN}", id.len())));
    }
    Ok(Some(id.to_string()))
}

/// The digest that tells a retry of a training request from another request under the same
/// `request_id`: SHA-256 of the request without its id (it has no maps, so its encoding is
/// deterministic).
pub(crate) fn training_request_digest(r: &pb::CreateTrainingJobRequest) -> String {
    use prost::Message;
    use sha2::{Digest, Sha256};
    let without_id = pb::CreateTrainingJobRequest { request_id: String::new(), ..r.clone() };
    hex::encode(Sha256::digest(without_id.encode_to_vec()))
}

/// The same for an evaluation request (policy and start states have no maps either).
pub(crate) fn evaluation_request_digest(r: &pb::EvaluatePolicyRequest) -> String {
    use prost::Message;
    use sha2::{Digest, Sha256};
    let without_id = pb::EvaluatePolicyRequest { request_id: String::new(), ..r.clone() };
    hex::encode(Sha256::digest(without_id.encode_to_vec()))
}

/// The same for a policy-set request.
pub(crate) fn policy_set_request_digest(r: &pb::EvaluatePolicySetRequest) -> String {
    use prost::Message;
    use sha2::{Digest, Sha256};
    let without_id = pb::EvaluatePolicySetRequest { request_id: String::new(), ..r.clone() };
    hex::encode(Sha256::digest(without_id.encode_to_vec()))
}

pub(crate) fn model(r: &ModelRecord) -> pb::Model {
    let (self_check, self_check_skipped) = stored_self_check(&r.metrics_json);
    pb::Model {
        id: r.id.0,
        name: r.name.clone(),
        kind: model_kind(&r.kind) as i32,
        dataset_id: r.dataset_id.0,
        job_id: r.job_id.0,
        observation_dim: r.observation_dim as u32,
        action_dim: r.action_dim as u32,
        config_json: r.config_json.clone(),
        metrics_json: r.metrics_json.clone(),
        created_at: Some(timestamp(r.created_at)),
        self_check,
        self_check_skipped,
    }
}

/// The self-check stored in a model's training metrics (see `ope_registry::TrainedModel`), or
/// why there is none. A stored check that cannot be read is said so, never an error: one bad
/// row must not break `GetModel` or `ListModels`.
fn stored_self_check(metrics_json: &str) -> (Option<pb::ModelSelfCheck>, String) {
    let metrics: serde_json::Value = match serde_json::from_str(metrics_json) {
        Ok(m) => m,
        Err(e) => return (None, format!("the stored training metrics are unreadable: {e}")),
    };
    if let Some(check) = metrics.get("self_check") {
        return match serde_json::from_value::<SelfCheck>(check.clone()) {
            Ok(check) => (Some(self_check(&check)), String::new()),
            Err(e) => (None, format!("the stored self-check is unreadable: {e}")),
        };
    }
    let skipped = metrics.get("self_check_skipped").and_then(|s| s.as_str());
    (None, skipped.unwrap_or("the model was stored before self-checks were made").to_string())
}

/// The box of logged states stored in a model's training metrics, when it has one of
/// `observation_dim` dimensions (models stored before it existed have none, and are evaluated
/// without the data-support counts).
pub(crate) fn state_support(metrics_json: &str, observation_dim: usize) -> Option<StateBox> {
    let metrics: serde_json::Value = serde_json::from_str(metrics_json).ok()?;
    let support: StateBox = serde_json::from_value(metrics.get("state_support")?.clone()).ok()?;
    (support.low.len() == observation_dim && support.high.len() == observation_dim).then_some(support)
}

fn self_check(c: &SelfCheck) -> pb::ModelSelfCheck {
    let mean = |m: &MeanWithInterval| pb::MeanWithInterval {
        mean: m.mean,
        standard_error: m.standard_error,
        low: m.low,
        high: m.high,
    };
    let t = &c.termination;
    pb::ModelSelfCheck {
        held_out_episodes: c.held_out_episodes as u32,
        behavior_policy: c.behavior_policy.clone(),
        behavior_value: c
            .behavior_value
            .iter()
            .map(|b| pb::BehaviorValueCheck {
                horizon: b.horizon,
                gamma: b.gamma,
                episodes: b.episodes as u32,
                windows: b.windows as u32,
                logged: Some(mean(&b.logged)),
                model: Some(mean(&b.model)),
                difference: Some(mean(&b.difference)),
                relative_difference: b.relative_difference,
            })
            .collect(),
        transitions: Some(pb::TransitionCheck {
            transitions: c.transitions.transitions as u32,
            samples_per_transition: c.transitions.samples_per_transition as u32,
            energy_score: c.transitions.energy_score,
            marginal_energy_score: c.transitions.marginal_energy_score,
            relative_reward_rmse: c.transitions.relative_reward_rmse,
        }),
        termination: Some(pb::TerminationCheck {
            transitions: t.rows as u64,
            terminal_transitions: t.positives as u64,
            brier_score: t.brier,
            log_loss: t.log_loss,
            auc: t.auc,
            predicted_rate: t.predicted_rate,
            observed_rate: t.observed_rate,
        }),
        confidence_level: c.confidence_level,
        wall_time_s: c.wall_time_s,
    }
}

/// Builds the domain policy from an inline policy message, filling the documented defaults.
pub(crate) fn policy(p: &pb::Policy) -> Result<MlpPolicy, ApiError> {
    policy_at(p, "policy")
}

/// An inline policy of a model-based evaluation: an MLP, or an ONNX model of its mean.
pub(crate) enum TargetPolicy {
    Mlp(MlpPolicy),
    Onnx(ope_onnx::OnnxPolicy),
}

impl TargetPolicy {
    pub(crate) fn as_policy(&self) -> &dyn ope_core::Policy {
        match self {
            TargetPolicy::Mlp(p) => p,
            TargetPolicy::Onnx(p) => p,
        }
    }

    pub(crate) fn as_policy_mut(&mut self) -> &mut dyn ope_core::Policy {
        match self {
            TargetPolicy::Mlp(p) => p,
            TargetPolicy::Onnx(p) => p,
        }
    }

    pub(crate) fn into_policy(self) -> Box<dyn ope_core::Policy> {
        match self {
            TargetPolicy::Mlp(p) => Box::new(p),
            TargetPolicy::Onnx(p) => Box::new(p),
        }
    }
}

/// The policy of a model-based evaluation, `field` naming it in errors (`policy`, `policies[2]`).
/// An ONNX model is loaded and optimised on the blocking pool: that is CPU work of its size.
pub(crate) async fn target_policy(p: &pb::Policy, field: &str) -> Result<TargetPolicy, ApiError> {
    let Some(pb::policy::Kind::Onnx(onnx)) = &p.kind else {
        return policy_at(p, field).map(TargetPolicy::Mlp);
    };
    let onnx = onnx.clone();
    let loaded = tokio::task::spawn_blocking(move || {
        ope_onnx::OnnxPolicy::from_bytes(&onnx.model, onnx.noise_std, onnx.action_low, onnx.action_high)
    })
    .await
    .map_err(|e| ApiError::Internal(format!("loading an ONNX policy: {e}")))?;
    loaded.map(TargetPolicy::Onnx).map_err(|e| ApiError::invalid(&format!("{field}.onnx"), e))
}

/// [`policy`] for a policy that errors name by `field`, e.g. `policies[2]`.
pub(crate) fn policy_at(p: &pb::Policy, field: &str) -> Result<MlpPolicy, ApiError> {
    ope_registry::policy_from_proto(p, field).map_err(|e| ApiError::invalid(&e.field, e.reason))
}

/// The answer of `EvaluatePolicySet`; `names` in request order.
pub(crate) fn policy_set_estimate(
    e: &PolicySetEstimate,
    names: &[String],
    model_id: i64,
    dataset_id: i64,
    probability_draws: usize,
) -> pb::PolicySetEstimate {
    let first = &e.policies[0].estimate;
    pb::PolicySetEstimate {
        policies: e
            .policies
            .iter()
            .zip(names)
            .enumerate()
            .map(|(index, (p, name))| pb::RankedPolicy {
                index: index as u32,
                policy_name: name.clone(),
                estimate: Some(estimate(&StoredResult {
                    estimate: p.estimate.clone(),
                    model_id: Some(model_id),
                    dataset_id,
                    policy_name: name.clone(),
                })),
                rank: p.rank as u32,
                probability_best: p.probability_best,
                expected_regret: p.expected_regret,
                gap_to_top: p.gap_to_top,
            })
            .collect(),
        differences: e
            .differences
            .iter()
            .map(|d| pb::PolicyDifference {
                first: d.first as u32,
                second: d.second as u32,
                difference: d.difference,
                standard_error: d.standard_error,
                interval: Some(interval(&d.interval, 1.0)),
                correlation: d.correlation,
            })
            .collect(),
        ranking: e.ranking.iter().map(|&j| j as u32).collect(),
        independent_streams: e.random_numbers == RandomNumbers::Independent,
        probability_draws: probability_draws as u32,
        horizon: first.horizon,
        gamma: first.gamma,
        rollouts: first.rollouts,
        estimator: first.estimator.clone(),
        model_id,
        wall_time_seconds: e.wall_time_s,
    }
}

/// What `EvaluatePolicyRequest.estimator` asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum EstimatorChoice {
    /// Rollouts through a trained model.
    ModelBased,
    /// Importance sampling over logged episodes.
    Importance(Weighting),
    /// The start-state value of a fitted Q-function (an FQE model).
    FittedQ,
    /// Per-decision weighted doubly robust over logged episodes with an FQE model's Q.
    DoublyRobust,
    /// The same with a transition model's Q, by rollouts from the logged steps.
    ModelDoublyRobust,
}

/// What `EvaluatePolicyRequest.interval_method` asks for; `None` for the estimator's default.
pub(crate) fn interval_method(value: i32) -> Result<Option<IntervalMethod>, ApiError> {
    Ok(match pb::IntervalMethod::try_from(value) {
        Ok(pb::IntervalMethod::Unspecified) => None,
        Ok(pb::IntervalMethod::StudentT) => Some(IntervalMethod::StudentT),
        Ok(pb::IntervalMethod::EmpiricalBernstein) => Some(IntervalMethod::EmpiricalBernstein),
        Ok(pb::IntervalMethod::BootstrapPercentile) => Some(IntervalMethod::BootstrapPercentile),
        Ok(pb::IntervalMethod::OrderStatistics) => Some(IntervalMethod::OrderStatistics),
        Ok(pb::IntervalMethod::BiasAware) => Some(IntervalMethod::BiasAware),
        Err(_) => return Err(ApiError::invalid("interval_method", format!("unknown value {value}"))),
    })
}

pub(crate) fn estimator(value: i32) -> Result<EstimatorChoice, ApiError> {
    Ok(match pb::Estimator::try_from(value) {
        Ok(pb::Estimator::Unspecified | pb::Estimator::ModelBased) => EstimatorChoice::ModelBased,
        Ok(pb::Estimator::Pdwis) => EstimatorChoice::Importance(Weighting::PerDecision),
        Ok(pb::Estimator::Wis) => EstimatorChoice::Importance(Weighting::Trajectory),
        Ok(pb::Estimator::Fqe) => EstimatorChoice::FittedQ,
        Ok(pb::Estimator::Dr) => EstimatorChoice::DoublyRobust,
        Ok(pb::Estimator::ModelDr) => EstimatorChoice::ModelDoublyRobust,
        Err(_) => return Err(ApiError::invalid("estimator", format!("unknown value {value}"))),
    })
}

fn interval(i: &Interval, scale: f64) -> pb::Interval {
    pb::Interval {
        low: i.low * scale,
        high: i.high * scale,
        level: i.level,
        method: match i.method {
            None => pb::IntervalMethod::Unspecified,
            Some(IntervalMethod::StudentT) => pb::IntervalMethod::StudentT,
            Some(IntervalMethod::EmpiricalBernstein) => pb::IntervalMethod::EmpiricalBernstein,
            Some(IntervalMethod::BootstrapPercentile) => pb::IntervalMethod::BootstrapPercentile,
            Some(IntervalMethod::OrderStatistics) => pb::IntervalMethod::OrderStatistics,
            Some(IntervalMethod::BiasAware) => pb::IntervalMethod::BiasAware,
        } as i32,
        accounts_for: match i.source {
            IntervalSource::MonteCarlo => pb::IntervalSource::MonteCarlo,
            IntervalSource::MonteCarloAndEnsemble => pb::IntervalSource::MonteCarloAndEnsemble,
            IntervalSource::ImportanceSampling => pb::IntervalSource::ImportanceSampling,
            IntervalSource::StartStates => pb::IntervalSource::FqeStartStates,
            IntervalSource::StartStatesAndEnsemble => pb::IntervalSource::FqeStartStatesAndEnsemble,
            IntervalSource::MonteCarloAndBehaviorCheck => pb::IntervalSource::MonteCarloAndBehaviorCheck,
            IntervalSource::MonteCarloEnsembleAndBehaviorCheck => {
                pb::IntervalSource::MonteCarloEnsembleAndBehaviorCheck
            }
        } as i32,
    }
}

/// What is stored as the result of an evaluation.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct StoredResult {
    pub estimate: ValueEstimate,
    /// `None` when no model was used.
    pub model_id: Option<i64>,
    /// Results stored before evaluations named their dataset lack it; the record has it.
    #[serde(default)]
    pub dataset_id: i64,
    pub policy_name: String,
}

/// `fallback`: the estimate's own interval, which was the t-interval in results stored before
/// the diagnostics carried it.
fn importance(d: &ImportanceDiagnostics, fallback: &Interval, scale: f64) -> pb::ImportanceSamplingDiagnostics {
    let t_interval = d.t_interval.as_ref().unwrap_or(fallback);
    pb::ImportanceSamplingDiagnostics {
        effective_sample_size: d.effective_sample_size,
        min_effective_sample_size: d.min_effective_sample_size,
        log_weight_clip: d.log_weight_clip,
        clipped_weights: d.clipped_weights,
        weights: d.weights,
        truncated_before_horizon: d.truncated_before_horizon,
        propensities_logged: d.propensities_logged,
        bernstein_interval: Some(interval(&d.bernstein_interval, 1.0)),
        normalized_bernstein_interval: Some(interval(&d.bernstein_interval, scale)),
        t_interval: Some(interval(t_interval, 1.0)),
        normalized_t_interval: Some(interval(t_interval, scale)),
        behavior_fit: d.behavior_fit.as_ref().map(|f| pb::BehaviorFit {
            noise_std: f.noise_std.clone(),
            censored_actions: f.censored_actions,
            mean_log_likelihood: f.mean_log_likelihood,
        }),
    }
}

fn return_distribution(d: &ReturnDistribution) -> pb::ReturnDistribution {
    pb::ReturnDistribution {
        quantiles: d
            .quantiles
            .iter()
            .map(|q| pb::ReturnQuantile { level: q.level, value: q.value, interval: Some(interval(&q.interval, 1.0)) })
            .collect(),
        cvar: d
            .cvars
            .iter()
            .map(|c| pb::ReturnCvar {
                level: c.level,
                value: c.value,
                standard_error: c.standard_error,
                interval: Some(interval(&c.interval, 1.0)),
            })
            .collect(),
    }
}

pub(crate) fn estimate(r: &StoredResult) -> pb::ValueEstimate {
    let e = &r.estimate;
    let k = e.normalization_factor();
    pb::ValueEstimate {
        value: e.value,
        standard_error: e.standard_error,
        interval: Some(interval(&e.interval, 1.0)),
        normalized_value: e.value * k,
        normalized_interval: Some(interval(&e.interval, k)),
        normalized_standard_error: e.standard_error * k,
        horizon: e.horizon,
        gamma: e.gamma,
        estimator: e.estimator.clone(),
        model_id: r.model_id.unwrap_or(0),
        rollouts: e.rollouts,
        mean_episode_length: e.mean_episode_length,
        termination_rate: e.termination_rate,
        wall_time_seconds: e.wall_time_s,
        policy_name: r.policy_name.clone(),
        dataset_id: r.dataset_id,
        importance: e.importance.as_ref().map(|d| importance(d, &e.interval, k)),
        return_distribution: e.return_distribution.as_ref().map(return_distribution),
        data_support: e.data_support.map(|d| pb::DataSupport {
            tail: d.tail,
            rollouts_leaving: d.rollouts_leaving,
            transitions_outside: d.transitions_outside,
            logged_outside: d.logged_outside,
        }),
        model_error: e.model_error.map(|m| pb::ModelErrorBound {
            bound: m.bound,
            difference: m.difference,
            difference_low: m.difference_low,
            difference_high: m.difference_high,
            windows: m.windows,
            episodes: m.episodes,
            base_interval: Some(interval(&m.base_interval, 1.0)),
        }),
    }
}

/// What a stored policy set's result holds: the answer as the API gave it (its proto JSON).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StoredPolicySet {
    policy_set: pb::PolicySetEstimate,
}

/// What the computation of an evaluation gives, to store and to answer with.
pub(crate) enum Computed {
    Policy(Box<StoredResult>),
    PolicySet(Box<pb::PolicySetEstimate>),
}

impl Computed {
    /// The result as stored.
    pub(crate) fn result_json(&self) -> String {
        match self {
            Computed::Policy(result) => serde_json::to_string(result),
            Computed::PolicySet(set) => serde_json::to_string(&StoredPolicySet { policy_set: (**set).clone() }),
        }
        .expect("result serialises")
    }

    /// The answer its watchers get.
    pub(crate) fn answer(self) -> crate::running::Answer {
        use crate::running::Answer;
        match self {
            Computed::Policy(result) => Answer::Estimate(Box::new(estimate(&result))),
            Computed::PolicySet(set) => Answer::PolicySet(set),
        }
    }
}

pub(crate) fn evaluation(r: &EvaluationRecord) -> Result<pb::Evaluation, ApiError> {
    let (mut estimate, mut policy_set) = (None, None);
    if let Some(json) = &r.result_json {
        // Told apart by its key, so that a result that fails to read gives its own error.
        let unreadable =
            |e: serde_json::Error| ApiError::Internal(format!("stored evaluation {} is unreadable: {e}", r.id));
        let is_set = serde_json::from_str::<serde_json::Value>(json).map_err(unreadable)?.get("policy_set").is_some();
        if is_set {
            policy_set = Some(serde_json::from_str::<StoredPolicySet>(json).map_err(unreadable)?.policy_set);
        } else {
            let result: StoredResult = serde_json::from_str(json).map_err(unreadable)?;
            estimate = Some(self::estimate(&StoredResult { dataset_id: r.dataset_id.0, ..result }));
        }
    }
    let state = match r.state {
        EvaluationState::Running => pb::EvaluationState::Running,
        EvaluationState::Succeeded => pb::EvaluationState::Succeeded,
        EvaluationState::Failed => pb::EvaluationState::Failed,
        EvaluationState::Cancelled => pb::EvaluationState::Cancelled,
    };
    Ok(pb::Evaluation {
        id: r.id.0,
        model_id: r.model_id.map_or(0, |m| m.0),
        request_json: r.request_json.clone(),
        estimate,
        created_at: Some(timestamp(r.created_at)),
        dataset_id: r.dataset_id.0,
        created_by: r.created_by.clone().unwrap_or_default(),
        state: state as i32,
        progress: crate::running::stored_progress(r),
        error: r.error.clone().unwrap_or_default(),
        finished_at: r.finished_at.map(timestamp),
        policy_set,
    })
}

/// Page size with the documented default (50) and cap (1000).
pub(crate) fn page_size(requested: u32) -> u32 {
    match requested {
        0 => 50,
        n => n.min(1000),
    }
}

/// Page tokens are the last id of the previous page, as decimal text.
pub(crate) fn page_token(token: &str) -> Result<Option<i64>, ApiError> {
    if token.is_empty() {
        return Ok(None);
    }
    token
        .parse::<i64>()
        .map(Some)
        .map_err(|_| ApiError::invalid("page_token", "not a token returned by a previous page"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job_record(progress_json: Option<&str>) -> JobRecord {
        JobRecord {
            id: ope_store::JobId(3),
            dataset_id: ope_store::DatasetId(1),
            kind: "gaussian".into(),
            state: JobState::Running,
            progress_json: progress_json.map(str::to_string),
            error: None,
            model_id: None,
            attempts: 1,
            created_at: 0,
            updated_at: 0,
            config_json: "{}".into(),
            seed: 0,
            validation_fraction: 0.1,
            name: String::new(),
            cancel_requested: false,
            worker_id: None,
            lease_expires_at: None,
            created_by: None,
        }
    }

    #[test]
    fn unreadable_progress_is_flagged_not_zeros() {
        let garbled = job(&job_record(Some(r#"{"stage":"dynamics","step":"#)));
        assert_eq!(garbled.progress, None);
        assert!(
            garbled.progress_error.contains("progress report of job 3 is unreadable"),
            "{}",
            garbled.progress_error
        );
        let none_yet = job(&job_record(None));
        assert_eq!((none_yet.progress, none_yet.progress_error.as_str()), (None, ""));
        let fine = job(&job_record(Some(
            r#"{"stage":"dynamics","step":5,"total_steps":9,"train_loss":0.5,"validation_loss":null,"eta_seconds":1.0,
            "checkpoint_error":"disk full"}"#,
        )));
        let progress = fine.progress.unwrap();
        assert_eq!(
            (progress.step, progress.checkpoint_error.as_str(), fine.progress_error.as_str()),
            (5, "disk full", "")
        );
    }

    #[test]
    fn request_ids_are_bounded_and_plain() {
        assert_eq!(request_id("request_id", "").unwrap(), None);
        let uuid = "0b9c4d1e-5f6a-4b7c-8d9e-0f1a2b3c4d5e";
        assert_eq!(request_id("request_id", uuid).unwrap().as_deref(), Some(uuid));
        let long = request_id("header.request_id", &"a".repeat(129)).unwrap_err().to_string();
        assert!(long.contains("header.request_id") && long.contains("at most 128"), "{long}");
        let spaced = request_id("request_id", "a b").unwrap_err().to_string();
        assert!(spaced.contains("' ' is not allowed"), "{spaced}");
    }

    #[test]
    fn a_training_digest_ignores_the_request_id_only() {
        let r = pb::CreateTrainingJobRequest { dataset_id: 1, seed: 4, request_id: "a".into(), ..Default::default() };
        let retry = pb::CreateTrainingJobRequest { request_id: "b".into(), ..r.clone() };
        let other = pb::CreateTrainingJobRequest { seed: 5, ..r.clone() };
        assert_eq!(training_request_digest(&r), training_request_digest(&retry));
        assert_ne!(training_request_digest(&r), training_request_digest(&other));
    }

    #[test]
    fn timestamps_split_milliseconds() {
        let t = timestamp(1_700_000_000_123);
        assert_eq!((t.seconds, t.nanos), (1_700_000_000, 123_000_000));
        let t = timestamp(-1);
        assert_eq!((t.seconds, t.nanos), (-1, 999_000_000));
    }

    #[test]
    fn policy_round_trip_and_defaults() {
        let p = MlpPolicy::linear(vec![0.5], vec![2.0], vec![vec![1.5]], vec![0.1], vec![0.2], vec![-1.0], vec![1.0])
            .unwrap();
        assert_eq!(policy(&ope_client::policy_message("p", &p)).unwrap(), p);
        // Empty normalisation, noise and bounds read as identity, deterministic, unbounded.
        let bare = pb::Policy {
            name: "bare".into(),
            kind: Some(pb::policy::Kind::Mlp(pb::MlpPolicy {
                layers: vec![pb::DenseLayer { weights: vec![1.0, 2.0], bias: vec![0.0], activation: 0 }],
                ..Default::default()
            })),
        };
        let d = policy(&bare).unwrap();
        assert_eq!((d.obs_mean.len(), d.noise_std, d.action_high), (2, vec![0.0], vec![f64::INFINITY]));
    }

    #[test]
    fn results_stored_before_importance_sampling_read_back() {
        let old = r#"{"estimate":{"value":-3.5,"standard_error":0.25,"interval":{"low":-4.0,"high":-3.0,"level":0.95,
            "source":"MonteCarlo"},"horizon":20,"gamma":1.0,"estimator":"model-based/gaussian","rollouts":100,
            "mean_episode_length":20.0,"termination_rate":0.0,"wall_time_s":0.5},"model_id":4,"policy_name":"p"}"#;
        let record = EvaluationRecord {
            id: ope_store::EvaluationId(1),
            dataset_id: ope_store::DatasetId(2),
            model_id: Some(ope_store::ModelId(4)),
            request_json: "{}".into(),
            state: ope_store::EvaluationState::Succeeded,
            result_json: Some(old.into()),
            progress_json: None,
            error: None,
            error_code: None,
            cancel_requested: false,
            created_at: 0,
            finished_at: Some(0),
            created_by: Some("ann".into()),
        };
        let e = evaluation(&record).unwrap();
        let estimate = e.estimate.unwrap();
        assert_eq!((e.model_id, e.dataset_id, estimate.model_id, estimate.dataset_id), (4, 2, 4, 2));
        assert_eq!((estimate.value, estimate.importance, estimate.return_distribution), (-3.5, None, None));
        assert_eq!(estimate.interval.unwrap().method, pb::IntervalMethod::Unspecified as i32, "not recorded then");
        assert_eq!(e.created_by, "ann");
    }

    #[test]
    fn estimators_by_name_and_unknown_values() {
        assert_eq!(estimator(0).unwrap(), EstimatorChoice::ModelBased);
        assert_eq!(
            estimator(pb::Estimator::Pdwis as i32).unwrap(),
            EstimatorChoice::Importance(Weighting::PerDecision)
        );
        assert_eq!(estimator(pb::Estimator::Wis as i32).unwrap(), EstimatorChoice::Importance(Weighting::Trajectory));
        assert_eq!(estimator(pb::Estimator::Fqe as i32).unwrap(), EstimatorChoice::FittedQ);
        assert_eq!(estimator(pb::Estimator::Dr as i32).unwrap(), EstimatorChoice::DoublyRobust);
        assert!(estimator(42).unwrap_err().to_string().contains("estimator"));
        assert_eq!(interval_method(0).unwrap(), None);
        assert_eq!(
            interval_method(pb::IntervalMethod::EmpiricalBernstein as i32).unwrap(),
            Some(IntervalMethod::EmpiricalBernstein)
        );
        assert!(interval_method(9).unwrap_err().to_string().starts_with("interval_method: "));
    }

    #[test]
    fn bad_policies_name_the_field() {
        let no_kind = pb::Policy { name: "x".into(), kind: None };
        assert!(policy(&no_kind).unwrap_err().to_string().contains("policy.kind"));
        let bad_act = pb::Policy {
            name: "x".into(),
            kind: Some(pb::policy::Kind::Mlp(pb::MlpPolicy {
                layers: vec![pb::DenseLayer { weights: vec![1.0], bias: vec![0.0], activation: 99 }],
                ..Default::default()
            })),
        };
        assert!(policy(&bad_act).unwrap_err().to_string().contains("layers[0].activation"));
    }

    /// The message of an `INVALID_ARGUMENT`, which must start with the field it names.
    fn invalid_message(e: ApiError) -> String {
        match e {
            e @ ApiError::InvalidArgument { .. } => e.to_string(),
            other => panic!("not INVALID_ARGUMENT: {other:?}"),
        }
    }

    /// Text as clients send it: plausible ids, any printable text, decimal numbers.
    fn client_text() -> impl proptest::strategy::Strategy<Value = String> {
        use proptest::strategy::Strategy;
        let regex = |r| proptest::string::string_regex(r).expect("a valid pattern");
        proptest::prop_oneof![
            regex("[A-Za-z0-9._:-]{0,140}"),
            regex("\\PC{0,40}"),
            proptest::num::i64::ANY.prop_map(|n| n.to_string()),
        ]
    }

    proptest::proptest! {
        #![proptest_config(ope_testing::proptest_config(512))]

        /// The request fields the client writes as text or numbers: a value, or
        /// `INVALID_ARGUMENT` naming the field; never a panic.
        #[test]
        fn client_fields_convert_or_name_the_field(
            text in client_text(),
            number in proptest::num::i32::ANY,
        ) {
            match request_id("header.request_id", &text) {
                Ok(None) => proptest::prop_assert!(text.is_empty()),
                Ok(Some(id)) => {
                    proptest::prop_assert_eq!(&id, &text);
                    proptest::prop_assert!(id.len() <= MAX_REQUEST_ID_LEN);
                }
                Err(e) => proptest::prop_assert!(invalid_message(e).starts_with("header.request_id: ")),
            }
            match page_token(&text) {
                Ok(None) => proptest::prop_assert!(text.is_empty()),
                Ok(Some(id)) => proptest::prop_assert_eq!(id.to_string().parse::<i64>().ok(), Some(id)),
                Err(e) => proptest::prop_assert!(invalid_message(e).starts_with("page_token: ")),
            }
            if let Err(e) = estimator(number) {
                proptest::prop_assert!(invalid_message(e).starts_with("estimator: "));
            }
            if let Err(e) = interval_method(number) {
                proptest::prop_assert!(invalid_message(e).starts_with("interval_method: "));
            }
        }
    }
}
