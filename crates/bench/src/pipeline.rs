//! Running one task: upload, train each estimator, evaluate every target, score.

use ope_proto::v1::{self as pb, create_training_job_request::Hyperparameters};
use serde::{Deserialize, Serialize};

use crate::{
    client, machine, score, task::primary_horizon, BenchError, DatasetSummary, EstimatorResult, EvaluationCost,
    PolicyEstimate, Service, SettingResult, SpeedResult, Task, TaskResult, TrainingCost,
};

/// Discount of the paper's per-step unit.
const PAPER_GAMMA: f64 = 0.99;

/// Quick (small models, few rollouts: minutes on two cores) or full (each kind's defaults).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Small models and 200 rollouts; the secondary metric is skipped.
    Quick,
    /// The service's default hyperparameters and 1000 rollouts.
    Full,
}

impl Mode {
    /// `quick` or `full`.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Quick => "quick",
            Mode::Full => "full",
        }
    }

    /// The settings of this mode for `estimators` (model kind names).
    pub fn settings(self, estimators: Vec<String>) -> RunSettings {
        match self {
            Mode::Quick => RunSettings {
                mode: self,
                estimators,
                gaussian: GaussianSettings {
                    hidden: vec![64, 64],
                    steps: Some(1500),
                },
                cdsb: CdsbSettings {
                    hidden_size: Some(64),
                    blocks: Some(2),
                    dsm_steps: Some(800),
                    bridge_stages: Some(0),
                    sampling_steps: Some(20),
                    head_steps: Some(800),
                },
                rollouts: 200,
                secondary: false,
                seed: 0,
            },
            Mode::Full => RunSettings {
                mode: self,
                estimators,
                gaussian: GaussianSettings::default(),
                cdsb: CdsbSettings::default(),
                rollouts: 1000,
                secondary: true,
                seed: 0,
            },
        }
    }
}

/// Gaussian model settings sent with the job; `None`/empty takes the service's default.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GaussianSettings {
    /// Hidden layer sizes.
    pub hidden: Vec<u32>,
    /// Optimiser steps.
    pub steps: Option<u32>,
}

/// CDSB model settings sent with the job; `None` takes the service's default.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CdsbSettings {
    /// Residual MLP width.
    pub hidden_size: Option<u32>,
    /// Residual blocks.
    pub blocks: Option<u32>,
    /// Denoising score matching steps.
    pub dsm_steps: Option<u32>,
    /// Bridge stages after DSM.
    pub bridge_stages: Option<u32>,
    /// Euler–Maruyama steps of the sampler.
    pub sampling_steps: Option<u32>,
    /// Reward and termination head steps.
    pub head_steps: Option<u32>,
}

/// How a run trains and evaluates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSettings {
    /// The mode these settings came from.
    pub mode: Mode,
    /// Model kinds to train and evaluate, in order.
    pub estimators: Vec<String>,
    /// Gaussian hyperparameters.
    pub gaussian: GaussianSettings,
    /// CDSB hyperparameters.
    pub cdsb: CdsbSettings,
    /// Monte Carlo rollouts per evaluation.
    pub rollouts: u32,
    /// Also evaluate in the paper's unit (γ = 0.99 over the time limit).
    pub secondary: bool,
    /// Seed of training and evaluation.
    pub seed: u64,
}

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
            Some((base, k)) => (
                base,
                Some(
                    k.parse::<u32>()
                        .map_err(|_| BenchError::UnknownEstimator(estimator.to_string()))?,
                ),
            ),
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
}

fn parse_json(text: &str) -> serde_json::Value {
    serde_json::from_str(text).unwrap_or(serde_json::Value::Null)
}

fn number(v: &serde_json::Value, path: &[&str]) -> Option<f64> {
    path.iter().try_fold(v, |v, k| v.get(k))?.as_f64()
}

/// Training examples (optimiser steps × batch) from a job's resolved config
/// (`{"ensemble_size", "hyperparameters"}`) and the model's metrics (per member for an ensemble).
fn training_examples(estimator: &str, config: &serde_json::Value, metrics: &serde_json::Value) -> f64 {
    let kind = estimator.split("-ensemble").next().unwrap_or(estimator);
    let hyperparameters = config.get("hyperparameters").unwrap_or(config);
    match metrics.get("members").and_then(|m| m.as_array()) {
        Some(members) => members.iter().map(|m| member_examples(kind, hyperparameters, m)).sum(),
        None => member_examples(kind, hyperparameters, metrics),
    }
}

/// Training examples of one model.
fn member_examples(kind: &str, config: &serde_json::Value, metrics: &serde_json::Value) -> f64 {
    match kind {
        "gaussian" => {
            let steps =
                number(config, &["steps"]).unwrap_or(0.0) - number(metrics, &["resumed_from_step"]).unwrap_or(0.0);
            steps * number(config, &["batch_size"]).unwrap_or(0.0)
        }
        _ => {
            // DSM may stop early; each bridge stage trains both directions for `epochs` caches.
            let dsm = number(metrics, &["dsm_stopped_at"])
                .or_else(|| number(config, &["dsm", "steps"]))
                .unwrap_or(0.0);
            let bridge = number(config, &["bridge", "stages"]).unwrap_or(0.0)
                * number(config, &["bridge", "epochs"]).unwrap_or(0.0)
                * number(config, &["bridge", "steps_per_epoch"]).unwrap_or(0.0)
                * 2.0;
            let heads = number(config, &["head_training", "steps"]).unwrap_or(0.0);
            (dsm + bridge + heads) * number(config, &["optim", "batch_size"]).unwrap_or(0.0)
        }
    }
}

fn training_cost(estimator: &str, trained: &client::Trained) -> TrainingCost {
    let config = parse_json(&trained.job.config_json);
    let metrics = parse_json(&trained.model.metrics_json);
    let examples = training_examples(estimator, &config, &metrics);
    let reported_wall_s = number(&metrics, &["wall_time_s"]);
    let examples_per_s = number(&metrics, &["examples_per_second"]).unwrap_or(examples / trained.wall_s);
    TrainingCost {
        wall_s: trained.wall_s,
        reported_wall_s,
        examples,
        examples_per_s,
        config,
        metrics,
    }
}

/// One evaluation setting.
struct Setting {
    horizon: u32,
    gamma: f64,
    /// Per-step unit: compare `normalized_value` with `(1 − γ) ×` the true return.
    per_step: bool,
}

async fn evaluate_setting(
    service: &Service,
    task: &Task,
    model_id: i64,
    setting: &Setting,
    settings: &RunSettings,
    log: &mut dyn FnMut(&str),
) -> Result<SettingResult, BenchError> {
    let scale = if setting.per_step { 1.0 - setting.gamma } else { 1.0 };
    let mut policies = Vec::with_capacity(task.targets.len());
    let mut cost = EvaluationCost {
        wall_s: 0.0,
        server_wall_s: 0.0,
        transitions: 0.0,
        transitions_per_s: 0.0,
    };
    for target in &task.targets {
        let truth = task
            .truth
            .policies
            .get(&target.name)
            .and_then(|p| p.value(setting.horizon as usize, setting.gamma))
            .ok_or_else(|| BenchError::Task {
                task: task.name.clone(),
                message: format!(
                    "no true value of {} at H = {}, γ = {}",
                    target.name, setting.horizon, setting.gamma
                ),
            })?;
        let request = pb::EvaluatePolicyRequest {
            model_id,
            policy: Some(ope_server::policy_message(&target.name, &target.policy)),
            horizon: setting.horizon,
            gamma: setting.gamma,
            rollouts: settings.rollouts,
            seed: settings.seed,
            confidence_level: 0.95,
            ..Default::default()
        };
        let (e, wall_s) = client::evaluate(service.channel.clone(), request).await?;
        let (value, se, interval) = if setting.per_step {
            (
                e.normalized_value,
                e.normalized_standard_error,
                e.normalized_interval.unwrap_or_default(),
            )
        } else {
            (e.value, e.standard_error, e.interval.unwrap_or_default())
        };
        let source = pb::IntervalSource::try_from(interval.accounts_for)
            .map(|s| s.as_str_name().to_string())
            .unwrap_or_default();
        let transitions = e.rollouts as f64 * e.mean_episode_length;
        cost.wall_s += wall_s;
        cost.server_wall_s += e.wall_time_seconds;
        cost.transitions += transitions;
        log(&format!(
            "  {:<22} H={} γ={}: true {:>10.4}  estimate {:>10.4}  [{:.4}, {:.4}]  {:.1}s",
            target.name,
            setting.horizon,
            setting.gamma,
            truth.mean * scale,
            value,
            interval.low,
            interval.high,
            e.wall_time_seconds
        ));
        policies.push(PolicyEstimate {
            policy: target.name.clone(),
            truth: truth.mean * scale,
            truth_se: truth.se * scale,
            estimate: value,
            standard_error: se,
            ci_low: interval.low,
            ci_high: interval.high,
            interval_source: source,
            mean_episode_length: e.mean_episode_length,
            termination_rate: e.termination_rate,
            server_wall_s: e.wall_time_seconds,
        });
    }
    cost.transitions_per_s = if cost.server_wall_s > 0.0 {
        cost.transitions / cost.server_wall_s
    } else {
        0.0
    };
    let truths: Vec<f64> = policies.iter().map(|p| p.truth).collect();
    let estimates: Vec<f64> = policies.iter().map(|p| p.estimate).collect();
    let intervals: Vec<(f64, f64)> = policies.iter().map(|p| (p.ci_low, p.ci_high)).collect();
    let metrics = score(&truths, &estimates, &intervals)?;
    Ok(SettingResult {
        horizon: setting.horizon,
        gamma: setting.gamma,
        unit: if setting.per_step { "per-step" } else { "return" }.into(),
        rollouts: settings.rollouts,
        policies,
        metrics,
        evaluation: cost,
    })
}

/// Uploads `task`'s dataset, trains each estimator of `settings` and evaluates every target with
/// it at the primary setting (and the paper's unit when `settings.secondary`), scored.
pub async fn run_task(
    service: &Service,
    task: &Task,
    settings: &RunSettings,
    log: &mut dyn FnMut(&str),
) -> Result<TaskResult, BenchError> {
    let bytes = std::fs::read(&task.dataset).map_err(BenchError::io(&task.dataset))?;
    let (dataset, upload_wall_s) = client::upload(service.channel.clone(), &task.name, bytes).await?;
    let stats = dataset.statistics.clone().unwrap_or_default();
    log(&format!(
        "{}: uploaded dataset {} ({} steps, {} episodes) in {upload_wall_s:.1}s",
        task.name, dataset.id, stats.steps, stats.episodes
    ));
    let summary = DatasetSummary {
        id: dataset.id,
        steps: stats.steps,
        episodes: stats.episodes,
        terminal_episodes: stats.terminal_episodes,
        truncated_episodes: stats.truncated_episodes,
        observation_dim: stats.observation_dim,
        action_dim: stats.action_dim,
        upload_wall_s,
    };
    let time_limit = task.truth.time_limit;
    let primary = Setting {
        horizon: primary_horizon(time_limit) as u32,
        gamma: 1.0,
        per_step: false,
    };
    let secondary = Setting {
        horizon: time_limit as u32,
        gamma: PAPER_GAMMA,
        per_step: true,
    };
    let mut estimators = Vec::new();
    for estimator in &settings.estimators {
        let request = settings.training_request(estimator, dataset.id)?;
        let mut last_stage = String::new();
        let trained = client::train(service.channel.clone(), request, &mut |p| {
            if !p.stage.is_empty() && p.stage != last_stage {
                last_stage = p.stage.clone();
                eprintln!("  {estimator}: {} ({} steps)", p.stage, p.total_steps);
            }
        })
        .await?;
        let training = training_cost(estimator, &trained);
        log(&format!(
            "{}: trained {estimator} model {} in {:.1}s ({:.0} examples/s)",
            task.name, trained.model.id, training.wall_s, training.examples_per_s
        ));
        let primary = evaluate_setting(service, task, trained.model.id, &primary, settings, log).await?;
        let secondary = if settings.secondary {
            Some(evaluate_setting(service, task, trained.model.id, &secondary, settings, log).await?)
        } else {
            None
        };
        let m = &primary.metrics;
        log(&format!(
            "{}: {estimator} NAE {:.3}, Spearman {}, coverage {:.2}",
            task.name,
            m.nae_mean,
            m.spearman.map_or("n/a".into(), |s| format!("{s:.2}")),
            m.coverage
        ));
        estimators.push(EstimatorResult {
            estimator: estimator.clone(),
            model_id: trained.model.id,
            training,
            primary,
            secondary,
            peak_memory_mib: service.in_process().then(machine::peak_memory_mib).flatten(),
        });
    }
    Ok(TaskResult {
        task: task.name.clone(),
        env_id: task.truth.env_id.clone(),
        time_limit,
        dataset: summary,
        estimators,
    })
}

/// Times one evaluation of `rollouts` × `horizon` steps of `task`'s first target with a model of
/// `settings`' first estimator trained on the task. The sampler's cost depends on the architecture
/// and the number of sampling steps, not on how long the weights were trained.
pub async fn speed_check(
    service: &Service,
    task: &Task,
    settings: &RunSettings,
    horizon: u32,
    target_s: f64,
    note: String,
) -> Result<SpeedResult, BenchError> {
    let bytes = std::fs::read(&task.dataset).map_err(BenchError::io(&task.dataset))?;
    let (dataset, _) = client::upload(service.channel.clone(), &task.name, bytes).await?;
    let estimator = settings
        .estimators
        .first()
        .ok_or_else(|| BenchError::UnknownEstimator(String::new()))?;
    let trained = client::train(
        service.channel.clone(),
        settings.training_request(estimator, dataset.id)?,
        &mut |_| {},
    )
    .await?;
    let target = &task.targets[0];
    let request = pb::EvaluatePolicyRequest {
        model_id: trained.model.id,
        policy: Some(ope_server::policy_message(&target.name, &target.policy)),
        horizon,
        gamma: 1.0,
        rollouts: settings.rollouts,
        seed: settings.seed,
        confidence_level: 0.95,
        ..Default::default()
    };
    let (e, wall_s) = client::evaluate(service.channel.clone(), request).await?;
    let transitions_per_s = e.rollouts as f64 * e.mean_episode_length / e.wall_time_seconds;
    Ok(SpeedResult {
        command: machine::command_line(),
        machine: machine::Machine::detect(),
        date: machine::today_utc(),
        threads: machine::thread_settings(),
        task: task.name.clone(),
        estimator: estimator.clone(),
        config: parse_json(&trained.job.config_json),
        note,
        training_wall_s: trained.wall_s,
        policy: target.name.clone(),
        rollouts: settings.rollouts,
        horizon,
        server_wall_s: e.wall_time_seconds,
        wall_s,
        mean_episode_length: e.mean_episode_length,
        transitions_per_s,
        projected_full_s: settings.rollouts as f64 * horizon as f64 / transitions_per_s,
        target_s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_training_examples() {
        let gaussian = serde_json::json!({"steps": 1500, "batch_size": 256});
        assert_eq!(
            training_examples("gaussian", &gaussian, &serde_json::json!({"resumed_from_step": 500})),
            1000.0 * 256.0
        );
        let cdsb = serde_json::json!({"dsm": {"steps": 800}, "bridge": {"stages": 2, "epochs": 2, "steps_per_epoch": 10},
            "head_training": {"steps": 100}, "optim": {"batch_size": 10}});
        assert_eq!(
            training_examples("cdsb", &cdsb, &serde_json::json!({"dsm_stopped_at": 500})),
            (500.0 + 80.0 + 100.0) * 10.0
        );
        // The job's stored form, and an ensemble whose metrics are per member.
        let spec = serde_json::json!({"ensemble_size": 2, "hyperparameters": gaussian});
        let members = serde_json::json!({"members": [{"resumed_from_step": 0}, {"resumed_from_step": 500}]});
        assert_eq!(
            training_examples("gaussian-ensemble2", &spec, &members),
            (1500.0 + 1000.0) * 256.0
        );
    }

    #[test]
    fn ensemble_estimators_ask_for_an_ensemble() {
        let settings = Mode::Quick.settings(vec![]);
        assert_eq!(
            settings
                .training_request("gaussian-ensemble5", 1)
                .unwrap()
                .ensemble_size,
            Some(5)
        );
        assert_eq!(settings.training_request("gaussian", 1).unwrap().ensemble_size, None);
        assert!(settings.training_request("gaussian-ensembleX", 1).is_err());
    }

    #[test]
    fn quick_and_full_requests() {
        let quick = Mode::Quick
            .settings(vec!["cdsb".into()])
            .training_request("cdsb", 3)
            .unwrap();
        let Some(Hyperparameters::Cdsb(h)) = quick.hyperparameters else {
            panic!("cdsb hyperparameters")
        };
        assert_eq!(
            (h.hidden_size, h.bridge_stages, h.sampling_steps),
            (Some(64), Some(0), Some(20))
        );
        let full = Mode::Full.settings(vec![]).training_request("gaussian", 3).unwrap();
        assert_eq!(
            full.hyperparameters,
            Some(Hyperparameters::Gaussian(Default::default()))
        );
        assert!(Mode::Full.settings(vec![]).training_request("fqe", 3).is_err());
    }
}
