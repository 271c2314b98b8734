//! Running one claimed job: the training thread and the async heartbeat loop beside it.

use std::{
    future::Future,
    sync::{
        atomic::{AtomicBool, Ordering},
        Arc,
    },
    time::{Duration, Instant},
};

use ope_core::{Checkpoint, ControlFlow, ModelError, TrainingMonitor, TrainingProgress};
use ope_metrics::Metrics;
use ope_registry::{Kind, TrainedModel, TrainingSpec};
use ope_store::{JobProgress, JobRecord, NewModel, Store, StoreError};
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

impl JobOutcome {
    /// Its name in metrics: `succeeded`, `failed`, `cancelled` or `abandoned`.
    pub fn as_str(&self) -> &'static str {
        match self {
            JobOutcome::Succeeded => "succeeded",
            JobOutcome::Failed => "failed",
            JobOutcome::Cancelled => "cancelled",
            JobOutcome::Abandoned => "abandoned",
        }
    }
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

    fn should_stop(&mut self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

/// How a store write that fails for contention (busy, locked, no free connection) is retried:
/// `tries` in all, waiting `first_backoff` before the second and doubling the wait up to
/// `max_backoff`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Retries {
    tries: u32,
    first_backoff: Duration,
    max_backoff: Duration,
}

impl Retries {
    /// A checkpoint: 6 tries over 3.1 s (0.1 + 0.2 + … + 1.6); one that cannot be saved is
    /// reported in the progress and training goes on.
    pub(crate) const CHECKPOINT: Retries =
        Retries { tries: 6, first_backoff: Duration::from_millis(100), max_backoff: Duration::from_millis(1600) };

    /// The trained model: as a checkpoint at first, then every 5 s until about `patience` has
    /// been waited, since giving up throws away a whole training run.
    pub(crate) fn model(patience: Duration) -> Retries {
        let quick = Retries::CHECKPOINT;
        let max_backoff = Duration::from_secs(5);
        let after_quick = patience.saturating_sub(quick.total_wait());
        let slow_tries = after_quick.as_millis().div_ceil(max_backoff.as_millis()) as u32;
        Retries { tries: quick.tries + slow_tries, first_backoff: quick.first_backoff, max_backoff }
    }

    /// The sum of the waits between the tries.
    fn total_wait(&self) -> Duration {
        (1..self.tries).map(|k| self.backoff(k)).sum()
    }

    /// The wait after try `k` (1-based).
    fn backoff(&self, k: u32) -> Duration {
        self.first_backoff.saturating_mul(1 << (k - 1).min(20)).min(self.max_backoff)
    }
}

/// Runs `write` until it succeeds, fails for a reason that retrying cannot fix, or has been
/// tried as `retries` says, waiting between tries.
async fn with_retries<T, F, Fut>(what: &str, retries: Retries, mut write: F) -> Result<T, StoreError>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, StoreError>>,
{
    let mut tries = 1;
    loop {
        match write().await {
            Err(e) if e.is_transient() && tries < retries.tries => {
                tracing::info!(error = %e, tries, "{what}: the store is busy; retrying");
                tokio::time::sleep(retries.backoff(tries)).await;
                tries += 1;
            }
            other => return other,
        }
    }
}

pub(crate) async fn run_job(
    store: &Store,
    config: &WorkerConfig,
    metrics: &Metrics,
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
    // Steps are counted as reported, from where this attempt started (a resumed job's steps
    // before its checkpoint were counted by the attempt that made them).
    let training_steps = metrics.training_steps();
    let mut steps_counted = start_step;
    let count_steps = |counted: &mut u64, step: u64| {
        if step > *counted {
            training_steps.inc_by(step - *counted);
            *counted = step;
        }
    };
    // None until this attempt's first report: a heartbeat before it keeps the stored progress
    // (a resumed job's, or none) rather than writing an empty one.
    let mut latest: Option<JobProgress> = None;
    let mut checkpoint_error: Option<String> = None;
    let mut heartbeat = tokio::time::interval(config.heartbeat_interval);
    let mut cancel_check = tokio::time::interval(config.cancel_check_interval);
    let mut cancelled = false;
    let mut lost = false;
    let result = loop {
        tokio::select! {
            result = &mut training => break result,
            Some(report) = reports.recv() => match report {
                Report::Progress(p) => {
                    count_steps(&mut steps_counted, p.step);
                    latest = Some(JobProgress {
                        checkpoint_error: checkpoint_error.clone(),
                        ..progress_report(&p, started, start_step)
                    });
                    send_heartbeat(store, config, &job, latest.as_ref(), &stop, &mut cancelled, &mut lost).await;
                }
                Report::Checkpoint(c) => {
                    checkpoint_error = save_checkpoint(store, worker, &job, &c).await;
                    if let Some(progress) = &mut latest {
                        progress.checkpoint_error = checkpoint_error.clone();
                    }
                }
            },
            _ = heartbeat.tick() => {
                send_heartbeat(store, config, &job, latest.as_ref(), &stop, &mut cancelled, &mut lost).await;
            }
            _ = cancel_check.tick() => {
                match store.cancel_requested(job.id).await {
                    Ok(true) => {
                        cancelled = true;
                        stop.store(true, Ordering::Relaxed);
                    }
                    Ok(false) => {}
                    Err(e) => tracing::debug!(job = %job.id, error = %e, "could not look for a cancellation"),
                }
            }
            _ = stop_worker.changed() => {
                stop.store(true, Ordering::Relaxed);
            }
        }
    };
    // Checkpoints (and progress) sent just before the trainer returned are still queued.
    while let Ok(report) = reports.try_recv() {
        match report {
            Report::Checkpoint(c) => {
                save_checkpoint(store, worker, &job, &c).await;
            }
            Report::Progress(p) => count_steps(&mut steps_counted, p.step),
        }
    }

    match result {
        Ok(Ok(trained)) => {
            let examples = trained.metrics["training_examples"].as_u64().unwrap_or(0);
            let outcome = finish(store, config, &job, trained).await;
            if outcome == JobOutcome::Succeeded {
                metrics.training_examples().inc_by(examples);
            }
            outcome
        }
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

/// Saves a checkpoint, retrying while the store is busy; returns why it could not be saved, for
/// the job's progress. A lost lease is not an error of the checkpoint: the heartbeat hears of it.
async fn save_checkpoint(store: &Store, worker: &str, job: &JobRecord, c: &Checkpoint) -> Option<String> {
    match with_retries("saving a checkpoint", Retries::CHECKPOINT, || store.save_checkpoint(job.id, worker, c)).await {
        Ok(()) | Err(StoreError::LeaseLost { .. }) => None,
        Err(e) => {
            tracing::warn!(job = %job.id, step = c.step, error = %e, "could not save the checkpoint");
            Some(format!("the checkpoint at step {} could not be saved: {e}", c.step))
        }
    }
}

/// Extends the lease, with `progress` when there is any, and raises `stop` when the job should
/// stop (cancelled or lease lost).
async fn send_heartbeat(
    store: &Store,
    config: &WorkerConfig,
    job: &JobRecord,
    progress: Option<&JobProgress>,
    stop: &AtomicBool,
    cancelled: &mut bool,
    lost: &mut bool,
) {
    let json = progress.map(|p| serde_json::to_string(p).expect("progress serialises"));
    match store.heartbeat(job.id, &config.worker_id, config.lease, json.as_deref()).await {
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
    }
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
        checkpoint_error: None,
    }
}

/// Stores the model and marks the job succeeded (one transaction in the store), retrying for
/// `model_store_patience` while the store is busy and keeping the lease meanwhile, so that
/// contention does not throw away a finished training run.
async fn finish(store: &Store, config: &WorkerConfig, job: &JobRecord, trained: TrainedModel) -> JobOutcome {
    let worker = config.worker_id.as_str();
    let model = NewModel {
        name: if job.name.is_empty() { format!("{}-job{}", trained.kind, job.id) } else { job.name.clone() },
        kind: trained.kind.name().to_string(),
        observation_dim: trained.observation_dim,
        action_dim: trained.action_dim,
        config_json: trained.config_json,
        weights: trained.weights,
        metrics_json: trained.metrics.to_string(),
    };
    let model = &model;
    let retries = Retries::model(config.model_store_patience);
    let completed = with_retries("storing the model", retries, || async move {
        let attempt = store.complete_job(job.id, worker, model.clone()).await;
        if matches!(&attempt, Err(e) if e.is_transient()) {
            // The retries must not outlast the lease: another worker would train it all again.
            let _ = store.heartbeat(job.id, worker, config.lease, None).await;
        }
        attempt
    })
    .await;
    match completed {
        Ok(record) => {
            tracing::info!(job = %job.id, model = %record.id, "model stored");
            JobOutcome::Succeeded
        }
        Err(e @ StoreError::LeaseLost { .. }) => {
            tracing::warn!(job = %job.id, error = %e, "the model is not stored: another worker owns the job");
            JobOutcome::Abandoned
        }
        Err(e) => {
            // Still busy after every retry, or a fault retrying cannot fix: the job is failed with
            // the reason rather than left to be trained again from its last checkpoint.
            tracing::error!(job = %job.id, error = %e, "could not store the model");
            let reason = format!("training finished but the model could not be stored: {e}");
            if let Err(e) = store.fail_job(job.id, worker, &reason).await {
                tracing::warn!(job = %job.id, error = %e, "could not mark the job failed");
            }
            JobOutcome::Failed
        }
    }
}

#[cfg(test)]
mod tests {
    use std::cell::Cell;

    use super::*;

    const NO_WAIT: Retries =
        Retries { tries: 6, first_backoff: Duration::from_millis(1), max_backoff: Duration::from_millis(1) };

    fn busy() -> StoreError {
        StoreError::Database(sqlx::Error::PoolTimedOut)
    }

    #[test]
    fn a_model_is_retried_for_the_patience_a_checkpoint_for_seconds() {
        assert_eq!(Retries::CHECKPOINT.total_wait(), Duration::from_millis(3100));
        let model = Retries::model(Duration::from_secs(600));
        let waited = model.total_wait();
        assert!(waited >= Duration::from_secs(600) && waited < Duration::from_secs(606), "{waited:?}");
        assert_eq!(model.backoff(model.tries - 1), Duration::from_secs(5));
        // A patience shorter than the checkpoints' is theirs.
        assert_eq!(
            Retries::model(Duration::ZERO),
            Retries { max_backoff: Duration::from_secs(5), ..Retries::CHECKPOINT }
        );
    }

    #[tokio::test]
    async fn a_busy_store_is_retried_until_the_write_succeeds() {
        let tries = Cell::new(0);
        let written = with_retries("test", NO_WAIT, || {
            tries.set(tries.get() + 1);
            let result = if tries.get() < 4 { Err(busy()) } else { Ok("stored") };
            async move { result }
        })
        .await;
        assert_eq!((written.unwrap(), tries.get()), ("stored", 4));
    }

    #[tokio::test]
    async fn retries_are_bounded_and_only_for_contention() {
        let tries = Cell::new(0);
        let written: Result<(), _> = with_retries("test", NO_WAIT, || {
            tries.set(tries.get() + 1);
            async { Err(busy()) }
        })
        .await;
        assert!(written.unwrap_err().is_transient());
        assert_eq!(tries.get(), NO_WAIT.tries);

        tries.set(0);
        let written: Result<(), _> = with_retries("test", NO_WAIT, || {
            tries.set(tries.get() + 1);
            async { Err(StoreError::Corrupt("blob".into())) }
        })
        .await;
        assert!(matches!(written, Err(StoreError::Corrupt(_))));
        assert_eq!(tries.get(), 1, "a fault that retrying cannot fix is not retried");
    }
}
