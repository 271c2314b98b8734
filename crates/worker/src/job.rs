//! Running one claimed job: the training thread and the async heartbeat loop beside it.

use std::{
    sync::{
        atomic::{AtomicBool, Ordering},
        Arc,
    },
    time::Instant,
};

use ope_core::{Checkpoint, ControlFlow, ModelError, TrainingMonitor, TrainingProgress};
use ope_registry::{Kind, TrainedModel, TrainingSpec};
use ope_store::{JobProgress, JobRecord, NewModel, Store};
use tokio::sync::{mpsc, watch};

use crate::WorkerConfig;

/// How a job run ended, as seen by this worker.
#[derive(Debug, PartialEq, Eq)]
pub enum JobOutcome {
    /// The model was stored.
    Succeeded,
    /// Training failed; the job is marked failed.
    Failed,
    /// The job was cancelled by a user.
    Cancelled,
    /// The worker stopped or lost its lease; the job is left for another claim.
    Abandoned,
}

enum Report {
    Progress(TrainingProgress),
    Checkpoint(Checkpoint),
}

/// The trainer's side of the monitor: it runs on the training thread and only touches channels
/// and a flag, never the store.
struct ChannelMonitor {
    reports: mpsc::UnboundedSender<Report>,
    stop: Arc<AtomicBool>,
}

impl TrainingMonitor for ChannelMonitor {
    fn progress(&mut self, progress: &TrainingProgress) -> ControlFlow {
        // A closed channel means the job loop is gone: stop as well.
        if self.reports.send(Report::Progress(progress.clone())).is_err() || self.stop.load(Ordering::Relaxed) {
            ControlFlow::Stop
        } else {
            ControlFlow::Continue
        }
    }

    fn checkpoint(&mut self, checkpoint: Checkpoint) {
        let _ = self.reports.send(Report::Checkpoint(checkpoint));
    }
}

pub(crate) async fn run_job(
    store: &Store,
    config: &WorkerConfig,
    job: JobRecord,
    mut stop_worker: watch::Receiver<bool>,
) -> JobOutcome {
    let worker = config.worker_id.as_str();
    let prepared = prepare(store, &job).await;
    let (model_config, dataset, resume) = match prepared {
        Ok(p) => p,
        Err(message) => {
            tracing::warn!(job = %job.id, %message, "job cannot start");
            if let Err(e) = store.fail_job(job.id, worker, &message).await {
                tracing::warn!(job = %job.id, error = %e, "could not mark the job failed");
            }
            return JobOutcome::Failed;
        }
    };
    if let Some(c) = &resume {
        tracing::info!(job = %job.id, step = c.step, "resuming from checkpoint");
    }

    let stop = Arc::new(AtomicBool::new(false));
    let (reports_tx, mut reports) = mpsc::unbounded_channel();
    let mut monitor = ChannelMonitor { reports: reports_tx, stop: stop.clone() };
    let (validation_fraction, seed) = (job.validation_fraction, job.seed);
    let mut training = tokio::task::spawn_blocking(move || {
        ope_registry::train(&model_config, &dataset, validation_fraction, seed, &mut monitor, resume.as_ref())
    });

    let started = Instant::now();
    let start_step = job_progress_step(&job);
    let mut latest = JobProgress::default();
    let mut heartbeat = tokio::time::interval(config.heartbeat_interval);
    let mut cancelled = false;
    let mut lost = false;
    let result = loop {
        tokio::select! {
            result = &mut training => break result,
            Some(report) = reports.recv() => match report {
                Report::Progress(p) => {
                    latest = progress_report(&p, started, start_step);
                    if !send_heartbeat(store, config, &job, &latest, &stop, &mut cancelled, &mut lost).await {
                        continue;
                    }
                }
                Report::Checkpoint(c) => {
                    if let Err(e) = store.save_checkpoint(job.id, worker, &c).await {
                        tracing::warn!(job = %job.id, error = %e, "could not save checkpoint");
                    }
                }
            },
            _ = heartbeat.tick() => {
                send_heartbeat(store, config, &job, &latest, &stop, &mut cancelled, &mut lost).await;
            }
            _ = stop_worker.changed() => {
                stop.store(true, Ordering::Relaxed);
            }
        }
    };
    // Checkpoints sent just before the trainer returned are still queued.
    while let Ok(report) = reports.try_recv() {
        if let Report::Checkpoint(c) = report {
            let _ = store.save_checkpoint(job.id, worker, &c).await;
        }
    }

    match result {
        Ok(Ok(trained)) => finish(store, worker, &job, trained).await,
        Ok(Err(ModelError::Cancelled)) if cancelled => {
            if let Err(e) = store.mark_cancelled(job.id, worker).await {
                tracing::warn!(job = %job.id, error = %e, "could not mark the job cancelled");
            }
            JobOutcome::Cancelled
        }
        Ok(Err(ModelError::Cancelled)) => {
            let why = if lost { "lease lost" } else { "worker stopping" };
            tracing::info!(job = %job.id, why, "left the job for another claim");
            JobOutcome::Abandoned
        }
        Ok(Err(e)) => {
            let _ = store.fail_job(job.id, worker, &e.to_string()).await;
            JobOutcome::Failed
        }
        Err(join) => {
            let _ = store.fail_job(job.id, worker, &format!("training panicked: {join}")).await;
            JobOutcome::Failed
        }
    }
}

/// Returns false when the job should stop (cancelled or lease lost).
async fn send_heartbeat(
    store: &Store,
    config: &WorkerConfig,
    job: &JobRecord,
    progress: &JobProgress,
    stop: &AtomicBool,
    cancelled: &mut bool,
    lost: &mut bool,
) -> bool {
    let json = serde_json::to_string(progress).expect("progress serialises");
    match store.heartbeat(job.id, &config.worker_id, config.lease, Some(&json)).await {
        Ok(outcome) => {
            if !outcome.still_owner {
                *lost = true;
            }
            if outcome.cancel_requested {
                *cancelled = true;
            }
        }
        Err(e) => tracing::warn!(job = %job.id, error = %e, "heartbeat failed"),
    }
    if *lost || *cancelled {
        stop.store(true, Ordering::Relaxed);
        return false;
    }
    true
}

async fn prepare(
    store: &Store,
    job: &JobRecord,
) -> Result<(TrainingSpec, ope_core::Dataset, Option<Checkpoint>), String> {
    let kind = Kind::from_name(&job.kind).map_err(|e| e.to_string())?;
    let config = TrainingSpec::from_json(kind, &job.config_json).map_err(|e| e.to_string())?;
    let dataset =
        store.load_dataset(job.dataset_id).await.map_err(|e| format!("loading dataset {}: {e}", job.dataset_id))?;
    let resume = store.latest_checkpoint(job.id).await.map_err(|e| format!("loading checkpoint: {e}"))?;
    Ok((config, dataset, resume))
}

fn job_progress_step(job: &JobRecord) -> u64 {
    job.progress_json.as_deref().and_then(|j| serde_json::from_str::<JobProgress>(j).ok()).map(|p| p.step).unwrap_or(0)
}

fn progress_report(p: &TrainingProgress, started: Instant, start_step: u64) -> JobProgress {
    let done_here = p.step.saturating_sub(start_step) as f64;
    let left = p.total_steps.saturating_sub(p.step) as f64;
    let eta_seconds = if done_here > 0.0 { started.elapsed().as_secs_f64() / done_here * left } else { 0.0 };
    JobProgress {
        stage: p.stage.clone(),
        step: p.step,
        total_steps: p.total_steps,
        train_loss: p.train_loss.is_finite().then_some(p.train_loss),
        validation_loss: p.validation_loss,
        eta_seconds,
    }
}

async fn finish(store: &Store, worker: &str, job: &JobRecord, trained: TrainedModel) -> JobOutcome {
    let model = NewModel {
        name: if job.name.is_empty() { format!("{}-job{}", trained.kind, job.id) } else { job.name.clone() },
        kind: trained.kind.name().to_string(),
        observation_dim: trained.observation_dim,
        action_dim: trained.action_dim,
        config_json: trained.config_json,
        weights: trained.weights,
        metrics_json: trained.metrics.to_string(),
    };
    match store.complete_job(job.id, worker, model).await {
        Ok(record) => {
            tracing::info!(job = %job.id, model = %record.id, "model stored");
            JobOutcome::Succeeded
        }
        Err(e) => {
            tracing::warn!(job = %job.id, error = %e, "could not store the model");
            JobOutcome::Abandoned
        }
    }
}
