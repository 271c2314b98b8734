//! Running one task: upload, train each model-based estimator, evaluate every target, score.

use std::time::Instant;

use ope_proto::v1 as pb;

use std::collections::HashMap;

use crate::request::{
    fitted_q_estimator, importance_estimator, is_diffusion, model_dr_base, with_model_error_name,
    with_sampler_steps_name, Subject,
};
use crate::{
    cost, machine, score_policies, task::primary_horizon, BenchError, DatasetSummary, EstimatorResult, EvaluationCost,
    ImportanceSummary, PolicyEstimate, RunSettings, Service, SettingResult, SkippedPolicy, SpeedResult, Task,
    TaskResult,
};

/// Discount of the paper's per-step unit.
const PAPER_GAMMA: f64 = 0.99;

/// Uploads `task`'s MCAP file; returns the dataset and the upload's wall time in seconds.
async fn upload(service: &Service, task: &Task) -> Result<(pb::Dataset, f64), BenchError> {
    let bytes = std::fs::read(&task.dataset).map_err(BenchError::io(&task.dataset))?;
    let started = Instant::now();
    let dataset = service.client.upload_mcap(&task.name, "uploaded by bench-ope", &bytes).await?;
    Ok((dataset, started.elapsed().as_secs_f64()))
}

/// Runs one evaluation; returns its estimate and the call's wall time in seconds.
async fn evaluate(
    service: &Service,
    request: pb::EvaluatePolicyRequest,
) -> Result<(pb::ValueEstimate, f64), BenchError> {
    let started = Instant::now();
    let evaluated = service.client.evaluate(request, |_| {}).await?;
    Ok((evaluated.estimate, started.elapsed().as_secs_f64()))
}

/// One evaluation setting.
struct Setting {
    horizon: u32,
    gamma: f64,
    /// Per-step unit: compare `normalized_value` with `(1 − γ) ×` the true return.
    per_step: bool,
}

/// What the evaluations of a setting use.
enum Source<'a> {
    /// The same model or dataset for every target.
    Fixed(Subject),
    /// FQE or DR: an FQE model per target and setting, trained on first use and shared by both.
    PerPolicy { estimator: pb::Estimator, dataset_id: i64, models: &'a mut FqeModels },
}

/// A fixed `subject`, or for FQE and DR (no subject) the FQE models of each target.
fn source<'a>(subject: Option<Subject>, estimator: &str, dataset_id: i64, models: &'a mut FqeModels) -> Source<'a> {
    match (subject, fitted_q_estimator(estimator)) {
        (Some(subject), _) => Source::Fixed(subject),
        (None, estimator) => Source::PerPolicy { estimator: estimator.expect("FQE or DR"), dataset_id, models },
    }
}

/// FQE models by target policy, horizon and discount (bits).
type FqeModels = HashMap<(String, u32, u64), i64>;

/// The FQE model of `target` at `setting`, trained when there is none yet.
#[allow(clippy::too_many_arguments)]
async fn fqe_model(
    service: &Service,
    task: &Task,
    settings: &RunSettings,
    target: &crate::TaskPolicy,
    setting: &Setting,
    dataset_id: i64,
    models: &mut FqeModels,
    log: &mut dyn FnMut(&str),
) -> Result<i64, BenchError> {
    let key = (target.name.clone(), setting.horizon, setting.gamma.to_bits());
    if let Some(&id) = models.get(&key) {
        return Ok(id);
    }
    let started = Instant::now();
    let request = settings.fqe_training_request(target, setting.horizon, setting.gamma, dataset_id);
    let trained = service.client.train(request, |_| {}).await?;
    log(&format!(
        "{}: trained FQE model {} for {} (H = {}, γ = {}) in {:.1}s",
        task.name,
        trained.model.id,
        target.name,
        setting.horizon,
        setting.gamma,
        started.elapsed().as_secs_f64()
    ));
    models.insert(key, trained.model.id);
    Ok(trained.model.id)
}

async fn evaluate_setting(
    service: &Service,
    task: &Task,
    mut source: Source<'_>,
    setting: &Setting,
    settings: &RunSettings,
    log: &mut dyn FnMut(&str),
) -> Result<SettingResult, BenchError> {
    let scale = if setting.per_step { 1.0 - setting.gamma } else { 1.0 };
    let mut policies = Vec::with_capacity(task.targets.len());
    let mut skipped = Vec::new();
    let mut cost = EvaluationCost::default();
    for target in &task.targets {
        let truth = task
            .truth
            .policies
            .get(&target.name)
            .and_then(|p| p.value(setting.horizon as usize, setting.gamma))
            .ok_or_else(|| BenchError::Task {
                task: task.name.clone(),
                message: format!("no true value of {} at H = {}, γ = {}", target.name, setting.horizon, setting.gamma),
            })?;
        let subject = match &mut source {
            Source::Fixed(subject) => *subject,
            Source::PerPolicy { estimator, dataset_id, models } => {
                let model_id = fqe_model(service, task, settings, target, setting, *dataset_id, models, log).await?;
                Subject::FittedQ { model_id, estimator: *estimator }
            }
        };
        let request = settings.evaluation_request(subject, target, setting.horizon, setting.gamma);
        let weighted = matches!(
            subject,
            Subject::Importance { .. } | Subject::ModelDr(_) | Subject::FittedQ { estimator: pb::Estimator::Dr, .. }
        );
        let (e, wall_s) = match evaluate(service, request).await {
            Ok(answer) => answer,
            // Importance sampling and DR refuse what they cannot weight (a deterministic target);
            // the others are still scored.
            Err(BenchError::Client(c))
                if weighted && c.status().is_some_and(|s| s.code() == tonic::Code::FailedPrecondition) =>
            {
                let reason = c.status().map(|s| s.message().to_string()).unwrap_or_default();
                log(&format!("  {:<22} skipped: {reason}", target.name));
                skipped.push(SkippedPolicy { policy: target.name.clone(), reason, truth: Some(truth.mean * scale) });
                continue;
            }
            Err(other) => return Err(other),
        };
        let (value, se, interval) = if setting.per_step {
            (e.normalized_value, e.normalized_standard_error, e.normalized_interval.unwrap_or_default())
        } else {
            (e.value, e.standard_error, e.interval.unwrap_or_default())
        };
        let source = pb::IntervalSource::try_from(interval.accounts_for)
            .map(|s| s.as_str_name().to_string())
            .unwrap_or_default();
        cost.add(&e, wall_s);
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
            rollouts_leaving_data: e.data_support.map(|d| d.rollouts_leaving),
            states_outside_data: e.data_support.map(|d| (d.transitions_outside, d.logged_outside)),
            importance: e.importance.map(|d| {
                let bernstein = if setting.per_step { d.normalized_bernstein_interval } else { d.bernstein_interval }
                    .unwrap_or_default();
                ImportanceSummary {
                    effective_sample_size: d.effective_sample_size,
                    min_effective_sample_size: d.min_effective_sample_size,
                    clipped_weights: d.clipped_weights,
                    weights: d.weights,
                    log_weight_clip: d.log_weight_clip,
                    bernstein_low: bernstein.low,
                    bernstein_high: bernstein.high,
                }
            }),
        });
    }
    let metrics = score_policies(&policies, &skipped)?;
    Ok(SettingResult {
        horizon: setting.horizon,
        gamma: setting.gamma,
        unit: if setting.per_step { "per-step" } else { "return" }.into(),
        rollouts: if matches!(source, Source::Fixed(Subject::Model(..) | Subject::ModelWithError(_))) {
            settings.rollouts
        } else {
            0
        },
        policies,
        skipped,
        metrics,
        evaluation: cost,
    })
}

/// Uploads `task`'s dataset, trains each model-based estimator of `settings` and evaluates every
/// target with it, or by importance sampling of the dataset for `pdwis` and `wis`, at the primary
/// setting (and the paper's unit when `settings.secondary`), scored.
pub async fn run_task(
    service: &Service,
    task: &Task,
    settings: &RunSettings,
    log: &mut dyn FnMut(&str),
) -> Result<TaskResult, BenchError> {
    let (dataset, upload_wall_s) = upload(service, task).await?;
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
    let primary = Setting { horizon: primary_horizon(time_limit) as u32, gamma: 1.0, per_step: false };
    let secondary = Setting { horizon: time_limit as u32, gamma: PAPER_GAMMA, per_step: true };
    let mut estimators = Vec::new();
    let mut fqe_models = FqeModels::new();
    for estimator in &settings.estimators {
        let (subject, training) = match (importance_estimator(estimator), fitted_q_estimator(estimator)) {
            (Some(is), _) => (Some(Subject::Importance { dataset_id: dataset.id, estimator: is }), None),
            (_, Some(_)) => (None, None),
            _ => {
                // `KIND+dr` trains `KIND` and weights the logged episodes with it.
                let dr_base = model_dr_base(estimator);
                let kind = dr_base.unwrap_or(estimator);
                let (model_id, training) = train(service, task, settings, kind, dataset.id, log).await?;
                let subject =
                    if dr_base.is_some() { Subject::ModelDr(model_id) } else { Subject::Model(model_id, None) };
                (Some(subject), Some(training))
            }
        };
        // The same diffusion model again at each of `sampler_steps`, one row each (what training
        // cost is on the first row).
        let mut rows = vec![(estimator.clone(), subject, training)];
        if let Some(Subject::Model(model_id, None)) = subject.filter(|_| is_diffusion(estimator)) {
            rows.extend(settings.sampler_steps.iter().map(|&steps| {
                (with_sampler_steps_name(estimator, steps), Some(Subject::Model(model_id, Some(steps))), None)
            }));
        }
        if let Some(Subject::Model(model_id, None)) = subject.filter(|_| settings.model_error_interval) {
            rows.push((with_model_error_name(estimator), Some(Subject::ModelWithError(model_id)), None));
        }
        for (name, subject, training) in rows {
            let primary = evaluate_setting(
                service,
                task,
                source(subject, estimator, dataset.id, &mut fqe_models),
                &primary,
                settings,
                log,
            )
            .await?;
            // The model-error rows score the primary setting only: their behaviour check at the
            // time limit would cost as much again as the paper unit's rollouts.
            let secondary = if settings.secondary && !matches!(subject, Some(Subject::ModelWithError(_))) {
                let source = source(subject, estimator, dataset.id, &mut fqe_models);
                let rollouts = settings.secondary_rollouts.unwrap_or(settings.rollouts);
                let secondary_settings = RunSettings { rollouts, ..settings.clone() };
                Some(evaluate_setting(service, task, source, &secondary, &secondary_settings, log).await?)
            } else {
                None
            };
            let m = &primary.metrics;
            log(&format!(
                "{}: {name} NAE {:.3}, Spearman {}, coverage {:.2}",
                task.name,
                m.nae_mean,
                m.spearman.map_or("n/a".into(), |s| format!("{s:.2}")),
                m.coverage
            ));
            estimators.push(EstimatorResult {
                estimator: name,
                model_id: match subject {
                    Some(Subject::Model(id, _) | Subject::ModelDr(id) | Subject::ModelWithError(id)) => Some(id),
                    _ => None,
                },
                training,
                primary,
                secondary,
                peak_memory_mib: service.in_process().then(machine::peak_memory_mib).flatten(),
            });
        }
    }
    Ok(TaskResult {
        task: task.name.clone(),
        env_id: task.truth.env_id.clone(),
        time_limit,
        dataset: summary,
        estimators,
    })
}

/// Trains `estimator` on `dataset_id`; returns the model id and what training cost.
async fn train(
    service: &Service,
    task: &Task,
    settings: &RunSettings,
    estimator: &str,
    dataset_id: i64,
    log: &mut dyn FnMut(&str),
) -> Result<(i64, crate::TrainingCost), BenchError> {
    let request = settings.training_request(estimator, dataset_id)?;
    let mut last_stage = String::new();
    let started = Instant::now();
    let trained = service
        .client
        .train(request, |job| {
            let Some(p) = &job.progress else { return };
            if !p.stage.is_empty() && p.stage != last_stage {
                last_stage = p.stage.clone();
                eprintln!("  {estimator}: {} ({} steps)", p.stage, p.total_steps);
            }
        })
        .await?;
    let training = cost::training_cost(&trained, started.elapsed().as_secs_f64())?;
    log(&format!(
        "{}: trained {estimator} model {} in {:.1}s ({:.0} examples/s)",
        task.name, trained.model.id, training.wall_s, training.examples_per_s
    ));
    Ok((trained.model.id, training))
}

/// Times one evaluation of `rollouts` × `horizon` steps of `task`'s first target with a model of
/// `settings`' first estimator trained on the task, sampling with `sampler_steps` when given. The
/// sampler's cost depends on the architecture and the number of sampling steps, not on how long
/// the weights were trained.
pub async fn speed_check(
    service: &Service,
    task: &Task,
    settings: &RunSettings,
    horizon: u32,
    target_s: f64,
    sampler_steps: Option<u32>,
    note: String,
) -> Result<SpeedResult, BenchError> {
    let (dataset, _) = upload(service, task).await?;
    let estimator = settings.estimators.first().ok_or_else(|| BenchError::UnknownEstimator(String::new()))?;
    let started = Instant::now();
    let trained = service.client.train(settings.training_request(estimator, dataset.id)?, |_| {}).await?;
    let training_wall_s = started.elapsed().as_secs_f64();
    let target = &task.targets[0];
    let request = settings.evaluation_request(Subject::Model(trained.model.id, sampler_steps), target, horizon, 1.0);
    let (e, wall_s) = evaluate(service, request).await?;
    let transitions_per_s = e.rollouts as f64 * e.mean_episode_length / e.wall_time_seconds;
    Ok(SpeedResult {
        command: machine::command_line(),
        machine: machine::Machine::detect(),
        date: machine::today_utc(),
        threads: machine::thread_settings(),
        task: task.name.clone(),
        estimator: sampler_steps.map_or_else(|| estimator.clone(), |n| with_sampler_steps_name(estimator, n)),
        config: cost::parse_json(&trained.job.config_json),
        note,
        training_wall_s,
        sampler_steps,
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
