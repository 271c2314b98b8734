//! The machine-readable results of a run (`results.json`), read back by the report.

use serde::{Deserialize, Serialize};

use crate::{score, BenchError, Machine, Metrics, Mode};

/// Everything one `bench-ope run` measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BenchResults {
    /// The command line that produced the results.
    pub command: String,
    /// Quick or full.
    pub mode: Mode,
    /// The machine it ran on.
    pub machine: Machine,
    /// Date (UTC) of the run, `YYYY-MM-DD`.
    pub date: String,
    /// `in-process` or the service's URL.
    pub server: String,
    /// `RAYON_NUM_THREADS` and `OPE_SAMPLER_THREADS` as set for the run (`unset` otherwise).
    pub threads: String,
    /// The training and evaluation seed (`--seed`; 0 in results written before it was recorded).
    #[serde(default)]
    pub seed: u64,
    /// Per task.
    pub tasks: Vec<TaskResult>,
    /// Wall time of the whole run, in seconds.
    pub wall_s: f64,
}

/// The uploaded dataset as the service summarised it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DatasetSummary {
    /// The service's dataset id.
    pub id: i64,
    /// Logged transitions.
    pub steps: u64,
    /// Logged episodes.
    pub episodes: u64,
    /// Episodes that ended in a terminal state.
    pub terminal_episodes: u64,
    /// Episodes cut by the time limit.
    pub truncated_episodes: u64,
    /// Observation dimension.
    pub observation_dim: u32,
    /// Action dimension.
    pub action_dim: u32,
    /// Upload wall time (MCAP over gRPC, decoding and storing), in seconds.
    pub upload_wall_s: f64,
}

/// One task's results.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TaskResult {
    /// The task folder's name.
    pub task: String,
    /// The simulator id.
    pub env_id: String,
    /// The episode time limit.
    pub time_limit: usize,
    /// The dataset.
    pub dataset: DatasetSummary,
    /// Per estimator, in the order requested.
    pub estimators: Vec<EstimatorResult>,
}

/// One estimator (a model kind, or importance sampling) on one task.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EstimatorResult {
    /// The model kind (`gaussian`, `cdsb`, `KIND-ensembleK`) or `pdwis` / `wis`.
    pub estimator: String,
    /// The service's model id; `None` for importance sampling, which trains nothing.
    pub model_id: Option<i64>,
    /// Training cost; `None` for importance sampling.
    pub training: Option<TrainingCost>,
    /// H = 200 (or the time limit when shorter), γ = 1, return units.
    pub primary: SettingResult,
    /// The paper's unit: per-step normalised value at γ = 0.99 over the time limit.
    pub secondary: Option<SettingResult>,
    /// Peak resident memory of this process after this estimator (VmHWM), in MiB, when the service runs in-process.
    pub peak_memory_mib: Option<f64>,
}

/// What training cost.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainingCost {
    /// Wall time from `CreateTrainingJob` to the job's final event, in seconds.
    pub wall_s: f64,
    /// The training loop's own wall time from the model's metrics, where it reports one.
    pub reported_wall_s: Option<f64>,
    /// Training examples seen (optimiser steps × batch size over every stage), as the model's
    /// metrics report them (`training_examples`).
    pub examples: f64,
    /// `examples` per second of training wall time (the metrics' figure where it reports one).
    pub examples_per_s: f64,
    /// The job's resolved hyperparameters.
    pub config: serde_json::Value,
    /// The model's training metrics.
    pub metrics: serde_json::Value,
}

/// What evaluation cost, over all target policies of one setting.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct EvaluationCost {
    /// Client wall time of all `EvaluatePolicy` calls, in seconds.
    pub wall_s: f64,
    /// The service's reported rollout time, summed, in seconds.
    pub server_wall_s: f64,
    /// Model transitions sampled (rollouts × mean episode length, summed).
    pub transitions: f64,
    /// `transitions / server_wall_s`.
    pub transitions_per_s: f64,
}

/// One evaluation setting (horizon, discount, unit) over all targets, scored.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SettingResult {
    /// Horizon H.
    pub horizon: u32,
    /// Discount γ.
    pub gamma: f64,
    /// `return` (Σ γ^t r_t) or `per-step` ((1 − γ) Σ γ^t r_t).
    pub unit: String,
    /// Monte Carlo rollouts per policy (0 for importance sampling, which weights the logged episodes).
    pub rollouts: u32,
    /// Per target policy that was evaluated.
    pub policies: Vec<PolicyEstimate>,
    /// Targets the estimator cannot evaluate (importance sampling of a deterministic policy),
    /// left out of `policies` and of the scores.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub skipped: Vec<SkippedPolicy>,
    /// The scores.
    pub metrics: Metrics,
    /// The cost.
    pub evaluation: EvaluationCost,
}

impl BenchResults {
    /// Scores every setting again ([`SettingResult::rescore`]).
    pub fn rescore(&mut self) -> Result<(), BenchError> {
        let estimators = self.tasks.iter_mut().flat_map(|t| &mut t.estimators);
        for setting in estimators.flat_map(|e| std::iter::once(&mut e.primary).chain(e.secondary.as_mut())) {
            setting.rescore()?;
        }
        Ok(())
    }
}

impl SettingResult {
    /// Scores the estimates again under the current definitions, so the report scores runs of
    /// every date alike.
    pub fn rescore(&mut self) -> Result<(), BenchError> {
        self.metrics = score_policies(&self.policies, &self.skipped)?;
        Ok(())
    }
}

/// Scores `policies`, with the true values of the `skipped` targets (where recorded) in `R`.
pub fn score_policies(policies: &[PolicyEstimate], skipped: &[SkippedPolicy]) -> Result<Metrics, BenchError> {
    let truths: Vec<f64> = policies.iter().map(|p| p.truth).collect();
    let estimates: Vec<f64> = policies.iter().map(|p| p.estimate).collect();
    let intervals: Vec<(f64, f64)> = policies.iter().map(|p| (p.ci_low, p.ci_high)).collect();
    let unscored: Vec<f64> = skipped.iter().filter_map(|s| s.truth).collect();
    score(&truths, &estimates, &intervals, &unscored)
}

/// One target's estimate beside its true value.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PolicyEstimate {
    /// The policy's name.
    pub policy: String,
    /// True value.
    pub truth: f64,
    /// Standard error of the true value.
    pub truth_se: f64,
    /// Estimate.
    pub estimate: f64,
    /// Its standard error.
    pub standard_error: f64,
    /// 95 % interval, low end.
    pub ci_low: f64,
    /// 95 % interval, high end.
    pub ci_high: f64,
    /// What the interval accounts for.
    pub interval_source: String,
    /// Mean rollout length in the model.
    pub mean_episode_length: f64,
    /// Share of rollouts the model terminated.
    pub termination_rate: f64,
    /// The service's rollout time, in seconds.
    pub server_wall_s: f64,
    /// Share of model rollouts that left the box of logged states (`ope.v1.DataSupport`), where
    /// the service reported it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rollouts_leaving_data: Option<f64>,
    /// Share of sampled model states outside that box, and of the logged states.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub states_outside_data: Option<(f64, f64)>,
    /// What an importance-sampling estimate adds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub importance: Option<ImportanceSummary>,
}

/// A target an estimator could not evaluate, and why (the service's answer).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SkippedPolicy {
    /// The policy's name.
    pub policy: String,
    /// Why, as the service said it.
    pub reason: String,
    /// Its true value in the setting's unit: it still counts in the task's range `R`. Runs before
    /// December 24 did not record it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth: Option<f64>,
}

/// The weights behind an importance-sampling estimate, in the setting's unit.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ImportanceSummary {
    /// Kish effective sample size at the last step.
    pub effective_sample_size: f64,
    /// The smallest per-step effective sample size.
    pub min_effective_sample_size: f64,
    /// Weights clipped at the log-weight bound.
    pub clipped_weights: u64,
    /// Weights computed.
    pub weights: u64,
    /// The log-weight bound.
    pub log_weight_clip: f64,
    /// The empirical-Bernstein interval, low end.
    pub bernstein_low: f64,
    /// The empirical-Bernstein interval, high end.
    pub bernstein_high: f64,
}

/// Sampler speed of one model on one task: `bench-ope speed`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SpeedResult {
    /// The command line.
    pub command: String,
    /// The machine.
    pub machine: Machine,
    /// Date (UTC).
    pub date: String,
    /// `RAYON_NUM_THREADS` and `OPE_SAMPLER_THREADS` as set.
    pub threads: String,
    /// The task.
    pub task: String,
    /// The model kind.
    pub estimator: String,
    /// The job's resolved hyperparameters.
    pub config: serde_json::Value,
    /// What the timing means (which weights, what is left out).
    pub note: String,
    /// Training wall time, in seconds.
    pub training_wall_s: f64,
    /// The sampler steps the evaluation set, when it did not sample at the trained setting.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sampler_steps: Option<u32>,
    /// The policy evaluated.
    pub policy: String,
    /// Rollouts.
    pub rollouts: u32,
    /// Horizon.
    pub horizon: u32,
    /// The service's rollout time, in seconds.
    pub server_wall_s: f64,
    /// Client wall time of the call, in seconds.
    pub wall_s: f64,
    /// Mean rollout length in the model.
    pub mean_episode_length: f64,
    /// Transitions sampled per second.
    pub transitions_per_s: f64,
    /// Time for rollouts × horizon transitions at that rate (no early termination), in seconds.
    pub projected_full_s: f64,
    /// The target, in seconds.
    pub target_s: f64,
}
