//! Evaluation shards: a worker with no job claims shards of evaluations that their servers split
//! into shards ([`ope_registry::ShardSpec`]), runs them off the async runtime under a lease it
//! renews, and stores each outcome for the evaluation's server to merge.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use ope_core::ControlFlow;
use ope_estimators::Simulated;
use ope_metrics::Metrics;
use ope_registry::{Kind, LoadOptions, ShardSpec};
use ope_store::{ModelId, ShardTask, Store, StoreError};
use tokio::sync::watch;

use crate::WorkerConfig;

/// How a shard run ended, for the logs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShardOutcome {
    /// Its outcome is stored.
    Done,
    /// It could not run (a model that does not load, a policy that fails…): stored as failed,
    /// which fails its evaluation.
    Failed,
    /// The worker lost it (its lease expired and another process claimed it, or its evaluation
    /// ended) or could not store its outcome: nothing of it was stored by this worker.
    Lost,
}

/// Why a shard produced no outcome.
enum Failure {
    /// Stored as the shard's error.
    Failed(String),
    /// Nothing to store: the shard is no longer this worker's.
    Lost,
}

/// Runs `task` to its end and stores what it gave. A worker told to stop leaves the shard to its
/// lease, as it leaves a job.
/// A done shard's rollouts and model steps are counted into `metrics`.
pub(crate) async fn run_shard(
    store: &Store,
    config: &WorkerConfig,
    metrics: &Metrics,
    task: ShardTask,
    stop: watch::Receiver<bool>,
) -> ShardOutcome {
    let (evaluation, index, worker) = (task.evaluation_id, task.index, config.worker_id.as_str());
    let (stored, outcome) = match compute(store, config, &task, stop).await {
        Ok((result, simulated)) => {
            metrics.rollouts().inc_by(simulated.returns.len() as u64);
            metrics.transitions().inc_by(simulated.steps);
            let rollouts = simulated.returns.len() as u64;
            (store.finish_shard(evaluation, index, worker, Ok((&result, rollouts))).await, ShardOutcome::Done)
        }
        Err(Failure::Failed(error)) => {
            tracing::warn!(evaluation = %evaluation, shard = index, %error, "shard failed");
            (store.finish_shard(evaluation, index, worker, Err(&error)).await, ShardOutcome::Failed)
        }
        Err(Failure::Lost) => return ShardOutcome::Lost,
    };
    match stored {
        Ok(()) => outcome,
        Err(StoreError::ShardLost { .. }) => ShardOutcome::Lost,
        Err(e) => {
            tracing::warn!(evaluation = %evaluation, shard = index, error = %e, "storing the shard's outcome failed");
            ShardOutcome::Lost
        }
    }
}

/// The shard's outcome as JSON and as it is, renewing its lease meanwhile.
async fn compute(
    store: &Store,
    config: &WorkerConfig,
    task: &ShardTask,
    mut stopping: watch::Receiver<bool>,
) -> Result<(String, Simulated), Failure> {
    let spec: ShardSpec = serde_json::from_str(&task.task_json)
        .map_err(|e| Failure::Failed(format!("the shard's task does not decode: {e}")))?;
    let model_id = ModelId(spec.model_id);
    let unavailable = |e: StoreError| {
        if e.is_transient() {
            // Left to the lease: another claim, later, may find the store free.
            tracing::warn!(model = %model_id, error = %e, "loading the shard's model failed; leaving it to its lease");
            Failure::Lost
        } else {
            Failure::Failed(format!("model {model_id}: {e}"))
        }
    };
    let record = store.get_model(model_id).await.map_err(unavailable)?;
    let weights = store.load_model_weights(model_id).await.map_err(unavailable)?;
    let kind = Kind::from_name(&record.kind)
        .map_err(|e| Failure::Failed(format!("model {model_id} cannot be loaded by this worker: {e}")))?;
    let options = spec.load_options(LoadOptions::default().sampler_threads);

    let stop = Arc::new(AtomicBool::new(false));
    let (rollouts_done, rollouts_seen) = watch::channel(0u64);
    let stop_flag = stop.clone();
    let mut computation = tokio::task::spawn_blocking(move || {
        let loaded = ope_registry::load(kind, &record.config_json, &weights, &options)
            .map_err(|e| format!("model {model_id} does not load: {e}"))?;
        let model =
            ShardSpec::model(&loaded).ok_or_else(|| format!("model {model_id} is not a single transition model"))?;
        let mut policy = spec.policy.clone();
        let simulated = spec
            .run(model.as_ref(), &mut policy, &mut |p| {
                rollouts_done.send_replace(p.rollouts_done);
                if stop_flag.load(Ordering::Acquire) {
                    ControlFlow::Stop
                } else {
                    ControlFlow::Continue
                }
            })
            .map_err(|e| e.to_string())?;
        Ok::<_, String>((serde_json::to_string(&simulated).expect("returns serialise"), simulated))
    });
    let mut heartbeat = tokio::time::interval(config.heartbeat_interval);
    heartbeat.tick().await;
    loop {
        tokio::select! {
            joined = &mut computation => {
                return match joined {
                    Ok(Ok(result)) => Ok(result),
                    Ok(Err(_)) if stop.load(Ordering::Acquire) => Err(Failure::Lost),
                    Ok(Err(error)) => Err(Failure::Failed(error)),
                    Err(e) => Err(Failure::Failed(format!("the shard's task failed: {e}"))),
                };
            }
            _ = stopping.changed() => {
                stop.store(true, Ordering::Release);
                return Err(Failure::Lost);
            }
            _ = heartbeat.tick() => {
                let done = *rollouts_seen.borrow();
                match store.shard_heartbeat(task.evaluation_id, task.index, &config.worker_id, config.lease, done).await {
                    Ok(true) => {}
                    Ok(false) => stop.store(true, Ordering::Release),
                    Err(e) => tracing::warn!(evaluation = %task.evaluation_id, shard = task.index, error = %e, "shard heartbeat failed"),
                }
            }
        }
    }
}
