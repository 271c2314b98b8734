//! Evaluations split into shards (`EvaluatePolicyRequest.shards`): the server stores one
//! [`ShardSpec`] per shard, runs shards itself while any is queued (so a sharded evaluation ends
//! even with no worker), waits for those that training workers claimed, and merges the outcomes
//! into one estimate ([`ope_estimators::estimate_from_shards`]).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use ope_core::{MlpPolicy, TransitionModel, ValueEstimate};
use ope_estimators::{EvaluationError, RolloutConfig, Simulated};
use ope_metrics::Metrics;
use ope_proto::v1 as pb;
use ope_registry::ShardSpec;
use ope_store::{EvaluationId, ModelId, ShardTask, Store, StoreError};
use tokio::runtime::Handle;

use crate::counting::{CountedModel, RolloutCounter};
use crate::running::Reporter;
use crate::ApiError;

/// How long a claimed shard stays the server's without a heartbeat.
const SHARD_LEASE: Duration = Duration::from_secs(30);
/// How often the server renews the lease of a shard it runs.
const HEARTBEAT_INTERVAL: Duration = Duration::from_secs(5);
/// How often the server looks at the shards workers run.
const POLL_INTERVAL: Duration = Duration::from_millis(200);

/// A model-based evaluation to run in shards.
pub(crate) struct Sharded {
    pub(crate) store: Store,
    pub(crate) metrics: Metrics,
    pub(crate) model_id: ModelId,
    pub(crate) sampler_steps: Option<u32>,
    pub(crate) model: Arc<dyn TransitionModel>,
    pub(crate) policy: MlpPolicy,
    pub(crate) start_states: Arc<Vec<f32>>,
    pub(crate) config: RolloutConfig,
    pub(crate) shards: u32,
}

impl Sharded {
    /// Queues the shards of the evaluation `reporter` reports for, runs and waits for them, and
    /// merges them; the shards are settled (those not done deleted) however it ends. Runs on the
    /// blocking pool; `handle` reaches the store.
    pub(crate) fn run(self, reporter: &Reporter, handle: &Handle) -> Result<ValueEstimate, ApiError> {
        let id = reporter.evaluation();
        let started = Instant::now();
        let tasks: Vec<String> = (0..self.shards)
            .map(|index| serde_json::to_string(&self.spec(index)).expect("a shard's spec serialises"))
            .collect();
        handle.block_on(self.store.queue_shards(id, &tasks))?;
        tracing::info!(evaluation = %id, shards = self.shards, "shards queued");
        let merged = self.run_and_merge(id, reporter, handle, started);
        if let Err(e) = handle.block_on(self.store.settle_shards(id)) {
            tracing::warn!(evaluation = %id, error = %e, "settling the shards failed");
        }
        merged
    }

    fn spec(&self, index: u32) -> ShardSpec {
        ShardSpec {
            model_id: self.model_id.0,
            sampler_steps: self.sampler_steps,
            policy: self.policy.clone(),
            start_states: self.start_states.to_vec(),
            config: self.config.clone(),
            shards: self.shards,
            index,
        }
    }

    /// The server's name as a claimer of its own evaluation's shards.
    fn claimer() -> String {
        format!("server-{}", std::process::id())
    }

    fn run_and_merge(
        &self,
        id: EvaluationId,
        reporter: &Reporter,
        handle: &Handle,
        started: Instant,
    ) -> Result<ValueEstimate, ApiError> {
        let claimer = Self::claimer();
        let mut own = OwnShards { rollouts: RolloutCounter::new(self.metrics.rollouts()), done: 0 };
        let mut last = pb::EvaluationProgress { rollouts_total: self.config.rollouts, ..Default::default() };
        loop {
            if reporter.cancelled() {
                return Err(EvaluationError::Cancelled.into());
            }
            if let Some(task) = handle.block_on(self.store.claim_shard(&claimer, SHARD_LEASE, Some(id)))? {
                self.run_own(task, &claimer, reporter, handle, &mut own, &mut last)?;
                continue;
            }
            let progress = handle.block_on(self.store.shard_progress(id))?;
            if let Some((index, error)) = progress.failed {
                return Err(ApiError::FailedPrecondition(format!(
                    "shard {index} of {} failed: {error}",
                    progress.total
                )));
            }
            if progress.done == progress.total {
                break;
            }
            last.rollouts_done = progress.rollouts_done.max(last.rollouts_done);
            reporter.progress(last);
            std::thread::sleep(POLL_INTERVAL);
        }
        let outcomes = handle
            .block_on(self.store.shard_results(id))?
            .iter()
            .map(|json| serde_json::from_str::<Simulated>(json))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| ApiError::Internal(format!("a shard's outcome does not decode: {e}")))?;
        let kind = self.model.kind().to_string();
        Ok(ope_estimators::estimate_from_shards(&kind, &self.config, outcomes, started.elapsed().as_secs_f64())?)
    }

    /// Runs a shard the server claimed, renewing its lease, and stores its outcome. A shard
    /// another process took over meanwhile (the lease ran out) is left to it.
    fn run_own(
        &self,
        task: ShardTask,
        claimer: &str,
        reporter: &Reporter,
        handle: &Handle,
        own: &mut OwnShards,
        last: &mut pb::EvaluationProgress,
    ) -> Result<(), ApiError> {
        let (id, index) = (task.evaluation_id, task.index);
        let spec = self.spec(index);
        let model = CountedModel::new(self.model.as_ref(), self.metrics.transitions());
        let mut policy = self.policy.clone();
        let mut policy = reporter.stoppable(&mut policy);
        // The lease is renewed by a task of its own: one batch of rollouts can outlast the lease,
        // and progress is reported only between batches.
        let rollouts_done = Arc::new(AtomicU64::new(0));
        let (finished, mut finishing) = tokio::sync::oneshot::channel::<()>();
        let heartbeat = {
            let (store, claimer, rollouts_done) = (self.store.clone(), claimer.to_string(), rollouts_done.clone());
            handle.spawn(async move {
                let mut every = tokio::time::interval(HEARTBEAT_INTERVAL);
                every.tick().await;
                loop {
                    tokio::select! {
                        _ = &mut finishing => return,
                        _ = every.tick() => {
                            let done = rollouts_done.load(Ordering::Relaxed);
                            if let Err(e) = store.shard_heartbeat(id, index, &claimer, SHARD_LEASE, done).await {
                                tracing::warn!(evaluation = %id, shard = index, error = %e, "shard heartbeat failed");
                            }
                        }
                    }
                }
            })
        };
        let base = last.rollouts_done;
        let outcome = spec.run(&model, &mut policy, &mut |p| {
            own.rollouts.update(own.done + p.rollouts_done);
            rollouts_done.store(p.rollouts_done, Ordering::Relaxed);
            // The rollouts of every shard as last seen, this one's as it runs; the running value is
            // this shard's.
            *last = pb::EvaluationProgress {
                rollouts_done: base + p.rollouts_done,
                rollouts_total: self.config.rollouts,
                running_estimate: p.mean,
                running_standard_error: p.standard_error,
            };
            reporter.progress(*last)
        });
        let _ = finished.send(());
        let _ = handle.block_on(heartbeat);
        let stored = match &outcome {
            Ok(simulated) => {
                own.done += simulated.returns.len() as u64;
                let json = serde_json::to_string(simulated).expect("returns serialise");
                handle.block_on(self.store.finish_shard(
                    id,
                    index,
                    claimer,
                    Ok((&json, simulated.returns.len() as u64)),
                ))
            }
            Err(_) if reporter.cancelled() => return Err(EvaluationError::Cancelled.into()),
            Err(e) => handle.block_on(self.store.finish_shard(id, index, claimer, Err(&e.to_string()))),
        };
        match stored {
            Ok(()) | Err(StoreError::ShardLost { .. }) => {}
            Err(e) => return Err(e.into()),
        }
        outcome.map(drop).map_err(ApiError::from)
    }
}

/// What the server counted of the shards it ran itself.
struct OwnShards {
    rollouts: RolloutCounter,
    /// Rollouts of its finished shards.
    done: u64,
}
