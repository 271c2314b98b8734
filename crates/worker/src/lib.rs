//! The training worker: claims queued jobs from the store, trains off the async runtime, reports
//! progress through heartbeats, saves resumable checkpoints and stores the finished model.
//!
//! Several workers, in one process or many, can share a database: a job is owned through a lease
//! that the heartbeat extends. A worker that dies stops heartbeating; once its lease expires the
//! job is claimed again and training resumes from the latest checkpoint.
//!
//! ```no_run
//! # async fn run(store: ope_store::Store) {
//! let (_stop, stopped) = tokio::sync::watch::channel(false);
//! ope_worker::run(store, ope_worker::WorkerConfig::default(), stopped).await;
//! # }
//! ```
#![deny(missing_docs)]

mod job;

use std::time::Duration;

use ope_store::Store;
use tokio::sync::watch;

pub use job::JobOutcome;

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
}

impl Default for WorkerConfig {
    fn default() -> Self {
        WorkerConfig {
            worker_id: format!("worker-{}-{}", hostname(), std::process::id()),
            lease: Duration::from_secs(30),
            heartbeat_interval: Duration::from_secs(5),
            poll_interval: Duration::from_millis(500),
        }
    }
}

fn hostname() -> String {
    std::env::var("HOSTNAME").ok().filter(|h| !h.is_empty()).unwrap_or_else(|| "local".to_string())
}

/// Runs the job loop until `stop` turns true. A job in progress when stop is requested is left
/// to its lease: another worker (or this one, restarted) resumes it from its last checkpoint.
pub async fn run(store: Store, config: WorkerConfig, mut stop: watch::Receiver<bool>) {
    tracing::info!(worker = %config.worker_id, "worker started");
    while !*stop.borrow() {
        match store.claim_job(&config.worker_id, config.lease).await {
            Ok(Some(record)) => {
                let id = record.id;
                tracing::info!(job = %id, kind = %record.kind, attempt = record.attempts, "claimed job");
                let outcome = job::run_job(&store, &config, record, stop.clone()).await;
                tracing::info!(job = %id, ?outcome, "job ended");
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
