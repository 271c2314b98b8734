//! The training worker: claims queued jobs from the store, trains off the async runtime, reports
//! progress through heartbeats, saves resumable checkpoints and stores the finished model. It
//! also runs the shards of evaluations that their servers split into shards, before any job:
//! someone waits for an evaluation.
//!
//! Several workers, in one process or many, can share a database: a job is owned through a lease
//! that the heartbeat extends. A worker that dies stops heartbeating; once its lease expires the
//! job is claimed again and training resumes from the latest checkpoint.
//!
//! What the worker does is counted into an [`ope_metrics::Metrics`] ([`run_with_metrics`]):
//! training steps as they are reported, training examples when a model is stored, and how each
//! job run ended.
//!
//! ```no_run
//! # async fn run(store: ope_store::Store) {
//! let (_stop, stopped) = tokio::sync::watch::channel(false);
//! ope_worker::run(store, ope_worker::WorkerConfig::default(), stopped).await;
//! # }
//! ```
#![deny(missing_docs)]

mod job;
mod shard;

use std::time::Duration;
use tracing::Instrument;

use ope_metrics::Metrics;
use ope_store::Store;
use tokio::sync::watch;

pub use job::JobOutcome;
pub use shard::ShardOutcome;

/// The default of [`WorkerConfig::max_job_attempts`] (`--max-job-attempts`).
pub const DEFAULT_MAX_JOB_ATTEMPTS: u32 = 3;

/// How a worker claims and keeps jobs.
#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// Name recorded as the owner of claimed jobs; unique per worker.
    pub worker_id: String,
    /// How long a claim lasts without a heartbeat.
    pub lease: Duration,
    /// How often the lease is renewed while training.
    pub heartbeat_interval: Duration,
    /// How long to wait before looking for work again when the queue is empty.
    pub poll_interval: Duration,
    /// How often a running job looks for a cancellation between heartbeats; the trainer hears of
    /// it at its next step.
    pub cancel_check_interval: Duration,
    /// Most claims of one job: a job whose lease expired this many times (each worker died or
    /// stopped before finishing it) is marked failed instead of being claimed again.
    pub max_job_attempts: u32,
    /// How long a trained model whose write finds the store busy is retried (the lease kept
    /// meanwhile) before the job is failed and the model lost.
    pub model_store_patience: Duration,
}

impl Default for WorkerConfig {
    fn default() -> Self {
        WorkerConfig {
            worker_id: format!("worker-{}-{}", hostname(), std::process::id()),
            lease: Duration::from_secs(30),
            heartbeat_interval: Duration::from_secs(5),
            poll_interval: Duration::from_millis(500),
            cancel_check_interval: Duration::from_secs(1),
            max_job_attempts: DEFAULT_MAX_JOB_ATTEMPTS,
            model_store_patience: Duration::from_secs(600),
        }
    }
}

fn hostname() -> String {
    std::env::var("HOSTNAME").ok().filter(|h| !h.is_empty()).unwrap_or_else(|| "local".to_string())
}

/// Runs the job loop until `stop` turns true. A job in progress when stop is requested is left
/// to its lease: another worker (or this one, restarted) resumes it from its last checkpoint.
pub async fn run(store: Store, config: WorkerConfig, stop: watch::Receiver<bool>) {
    run_with_metrics(store, config, Metrics::new(), stop).await
}

/// [`run`], counting what the worker does into `metrics`.
pub async fn run_with_metrics(store: Store, config: WorkerConfig, metrics: Metrics, mut stop: watch::Receiver<bool>) {
    tracing::info!(worker = %config.worker_id, "worker started");
    while !*stop.borrow() {
        match store.claim_shard(&config.worker_id, config.lease, None).await {
            Ok(Some(task)) => {
                let (evaluation, index) = (task.evaluation_id, task.index);
                tracing::info!(evaluation = %evaluation, shard = index, attempt = task.attempts, "claimed shard");
                let span = tracing::info_span!(
                    "evaluation.shard",
                    otel.name = "evaluation shard",
                    evaluation.id = evaluation.0,
                    shard.index = index,
                );
                let outcome = shard::run_shard(&store, &config, &metrics, task, stop.clone()).instrument(span).await;
                tracing::info!(evaluation = %evaluation, shard = index, ?outcome, "shard ended");
                continue;
            }
            Ok(None) => {}
            Err(e) => tracing::warn!(error = %e, "could not claim a shard"),
        }
        match store.claim_job(&config.worker_id, config.lease, config.max_job_attempts.max(1)).await {
            Ok(Some(record)) => {
                let id = record.id;
                tracing::info!(job = %id, kind = %record.kind, attempt = record.attempts, "claimed job");
                let span = tracing::info_span!(
                    "training.job",
                    otel.name = "training job",
                    job.id = %id,
                    job.kind = %record.kind,
                    job.attempt = record.attempts,
                );
                let outcome = job::run_job(&store, &config, &metrics, record, stop.clone()).instrument(span).await;
                tracing::info!(job = %id, ?outcome, "job ended");
                metrics.job_ended(outcome.as_str());
            }
            Ok(None) => {
                tokio::select! {
                    _ = tokio::time::sleep(config.poll_interval) => {}
                    _ = stop.changed() => {}
                }
            }
            Err(e) => {
                tracing::warn!(error = %e, "could not claim a job; retrying");
                tokio::time::sleep(config.poll_interval).await;
            }
        }
    }
    tracing::info!(worker = %config.worker_id, "worker stopped");
}
