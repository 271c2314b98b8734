//! State shared by the services: the store, limits, the compute semaphore and caches of
//! immutable things (loaded models, dataset start states).

use std::{
    collections::HashMap,
    sync::{
        atomic::{AtomicUsize, Ordering},
        Arc, Mutex,
    },
};

use ope_metrics::{IntGauge, Metrics};
use ope_registry::{Kind, LoadOptions, LoadedModel};
use ope_store::{DatasetId, ModelId, ModelRecord, Store};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::running::RunningEvaluations;
use crate::{ApiError, Limits};

/// Loaded models by id and sampler steps (a request that sets them loads a model of its own),
/// with their records, at most `--model-cache-size` of them. A model dropped from the cache
/// still serves the evaluations that hold it (it is shared); the next one loads it again.
type ModelCache = Lru<(ModelId, Option<u32>), (ModelRecord, LoadedModel)>;

/// What a behaviour check (`include_model_error`) depends on: the model as loaded, and the
/// check's horizon, discount (its bits), rollouts, seed, level (its bits) and windows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) struct BehaviorCheckKey {
    model: (ModelId, Option<u32>),
    horizon: u32,
    gamma_bits: u64,
    rollouts: u64,
    seed: u64,
    level_bits: u64,
    windows: ope_estimators::CheckWindows,
}

impl BehaviorCheckKey {
    /// The key of `check` on the model `(id, sampler steps)`.
    pub fn new(model: (ModelId, Option<u32>), check: &ope_estimators::BehaviorCheckConfig) -> Self {
        BehaviorCheckKey {
            model,
            horizon: check.horizon,
            gamma_bits: check.gamma.to_bits(),
            rollouts: check.rollouts,
            seed: check.seed,
            level_bits: check.confidence_level.to_bits(),
            windows: check.windows,
        }
    }
}

/// What a behaviour check came to for one model at one setting.
#[derive(Debug, Clone)]
pub(crate) enum KeptBehaviorCheck {
    Ran(ope_estimators::BehaviorValueCheck),
    /// Why it cannot run there (too few validation episodes hold a window of the horizon): a
    /// default evaluation keeps the plain interval without loading the dataset again.
    CannotRun(String),
}

/// Behaviour checks by what they depend on: every target evaluated with model error at one
/// setting shares one (it does not depend on the target), so only the first pays its rollouts.
type BehaviorCheckCache = Lru<BehaviorCheckKey, KeptBehaviorCheck>;

/// Behaviour checks kept: each is a few numbers.
const BEHAVIOR_CHECK_CACHE_SIZE: usize = 1024;

/// At most `capacity` entries; inserting beyond drops the least recently used.
struct Lru<K, V> {
    capacity: usize,
    /// Each value with the tick of its last use.
    entries: HashMap<K, (V, u64)>,
    tick: u64,
}

impl<K: std::hash::Hash + Eq + Copy, V: Clone> Lru<K, V> {
    fn new(capacity: usize) -> Self {
        Lru { capacity: capacity.max(1), entries: HashMap::new(), tick: 0 }
    }

    fn get(&mut self, key: K) -> Option<V> {
        self.tick += 1;
        let tick = self.tick;
        self.entries.get_mut(&key).map(|(value, used)| {
            *used = tick;
            value.clone()
        })
    }

    fn insert(&mut self, key: K, value: V) {
        self.tick += 1;
        self.entries.insert(key, (value, self.tick));
        if self.entries.len() > self.capacity {
            // A linear scan: the cache holds a few dozen models at most.
            if let Some(oldest) = self.entries.iter().min_by_key(|(_, (_, used))| *used).map(|(&k, _)| k) {
                self.entries.remove(&oldest);
            }
        }
    }

    fn retain(&mut self, mut keep: impl FnMut(&V) -> bool) {
        self.entries.retain(|_, (value, _)| keep(value));
    }

    fn retain_keys(&mut self, mut keep: impl FnMut(&K) -> bool) {
        self.entries.retain(|key, _| keep(key));
    }
}

/// A place among the evaluations waiting for a compute slot, given up on drop.
struct QueuePlace(Arc<AtomicUsize>, IntGauge);

impl Drop for QueuePlace {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
        self.1.dec();
    }
}

/// A slot of the compute pool, held while an evaluation runs; counted as a running evaluation
/// until dropped.
pub(crate) struct ComputeSlot {
    _permit: OwnedSemaphorePermit,
    running: IntGauge,
}

impl ComputeSlot {
    fn new(permit: OwnedSemaphorePermit, metrics: &Metrics) -> ComputeSlot {
        let running = metrics.evaluations_running();
        running.inc();
        ComputeSlot { _permit: permit, running }
    }
}

impl Drop for ComputeSlot {
    fn drop(&mut self) {
        self.running.dec();
    }
}

/// Cheap to clone; every service holds one.
#[derive(Clone)]
pub(crate) struct AppState {
    pub store: Store,
    pub limits: Limits,
    pub compute: Arc<Semaphore>,
    /// What the service counts for its metrics endpoint.
    pub metrics: Metrics,
    /// The evaluations this process runs.
    pub running: RunningEvaluations,
    /// Evaluations waiting for a compute slot.
    waiting: Arc<AtomicUsize>,
    models: Arc<Mutex<ModelCache>>,
    start_states: Arc<Mutex<HashMap<DatasetId, Arc<Vec<f32>>>>>,
    behavior_checks: Arc<Mutex<BehaviorCheckCache>>,
}

impl AppState {
    pub fn new(store: Store, limits: Limits, metrics: Metrics) -> Self {
        AppState {
            store,
            metrics,
            compute: Arc::new(Semaphore::new(limits.max_concurrent_evaluations.max(1))),
            running: Default::default(),
            waiting: Default::default(),
            models: Arc::new(Mutex::new(ModelCache::new(limits.model_cache_size))),
            limits,
            start_states: Default::default(),
            behavior_checks: Arc::new(Mutex::new(BehaviorCheckCache::new(BEHAVIOR_CHECK_CACHE_SIZE))),
        }
    }

    /// What a behaviour check came to before for the same model and settings.
    pub fn behavior_check(&self, key: BehaviorCheckKey) -> Option<KeptBehaviorCheck> {
        self.behavior_checks.lock().expect("behaviour check cache lock").get(key)
    }

    /// Keeps what a behaviour check came to for later evaluations of the same model at the same
    /// settings.
    pub fn keep_behavior_check(&self, key: BehaviorCheckKey, check: KeptBehaviorCheck) {
        self.behavior_checks.lock().expect("behaviour check cache lock").insert(key, check);
    }

    /// A slot of the compute pool, held while an evaluation runs. When every slot is taken the
    /// call waits, unless `max_queued_evaluations` already wait: then it is refused at once with
    /// [`ApiError::QueueFull`], so that waiting callers (and what they hold) stay bounded.
    /// Callers take the slot before they load models or datasets.
    pub async fn compute_permit(&self) -> Result<ComputeSlot, ApiError> {
        let closed = |_| ApiError::Internal("the compute pool is closed".into());
        match self.compute.clone().try_acquire_owned() {
            Ok(permit) => return Ok(ComputeSlot::new(permit, &self.metrics)),
            Err(tokio::sync::TryAcquireError::Closed) => {
                return Err(ApiError::Internal("the compute pool is closed".into()))
            }
            Err(tokio::sync::TryAcquireError::NoPermits) => {}
        }
        let limit = self.limits.max_queued_evaluations;
        let entered = self.waiting.fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| (n < limit).then_some(n + 1));
        if entered.is_err() {
            return Err(ApiError::QueueFull { running: self.limits.max_concurrent_evaluations.max(1), waiting: limit });
        }
        // Leaves the queue however the wait ends, a caller that went away included.
        let gauge = self.metrics.evaluations_waiting();
        gauge.inc();
        let waiting = QueuePlace(self.waiting.clone(), gauge);
        let permit = self.compute.clone().acquire_owned().await.map_err(closed)?;
        drop(waiting);
        Ok(ComputeSlot::new(permit, &self.metrics))
    }

    /// A loaded model, sampling with `sampler_steps` steps of its diffusion sampler when set
    /// (the request's field of that name, checked against [`ope_registry::MAX_SAMPLER_STEPS`]
    /// before; refused for kinds without one). Model ids name immutable checkpoints, so a
    /// cached one is as good as new.
    pub async fn model(&self, id: ModelId, sampler_steps: Option<u32>) -> Result<(ModelRecord, LoadedModel), ApiError> {
        let key = (id, sampler_steps);
        if let Some(hit) = self.models.lock().expect("model cache lock").get(key) {
            return Ok(hit);
        }
        let record = self.store.get_model(id).await?;
        let kind = Kind::from_name(&record.kind)
            .map_err(|e| ApiError::FailedPrecondition(format!("model {id} cannot be loaded by this build: {e}")))?;
        if sampler_steps.is_some() && !kind.has_sampler_steps() {
            return Err(ApiError::invalid(
                "sampler_steps",
                format!("model {id} is a {kind} model, which has no diffusion sampler; leave it unset"),
            ));
        }
        let weights = self.store.load_model_weights(id).await?;
        let config = record.config_json.clone();
        let options = LoadOptions {
            sampler_threads: self.limits.sampler_threads,
            sampler_steps: sampler_steps.map(|n| n as usize),
        };
        let model = tokio::task::spawn_blocking(move || ope_registry::load(kind, &config, &weights, &options))
            .await
            .map_err(|e| ApiError::Internal(format!("model loading task failed: {e}")))?
            .map_err(|source| ApiError::StoredModel { model: id.0, source })?;
        let entry = (record, model);
        self.models.lock().expect("model cache lock").insert(key, entry.clone());
        Ok(entry)
    }

    /// The first observation of every episode of a dataset: the default start states.
    pub async fn start_states(&self, id: DatasetId) -> Result<Arc<Vec<f32>>, ApiError> {
        if let Some(hit) = self.start_states.lock().expect("start state cache lock").get(&id) {
            return Ok(hit.clone());
        }
        let dataset = self.store.load_dataset(id).await?;
        let starts = Arc::new(dataset.start_observations());
        self.start_states.lock().expect("start state cache lock").insert(id, starts.clone());
        Ok(starts)
    }

    /// Drops cached data of a deleted dataset and its models, and every behaviour check.
    pub fn forget_dataset(&self, id: DatasetId) {
        self.start_states.lock().expect("start state cache lock").remove(&id);
        self.models.lock().expect("model cache lock").retain(|(record, _)| record.dataset_id != id);
        // All of them: a deleted model's id may be given again, and deletions are rare.
        self.behavior_checks.lock().expect("behaviour check cache lock").retain_keys(|_| false);
    }
}

#[cfg(test)]
mod tests {
    use super::Lru;

    #[test]
    fn the_least_recently_used_entry_goes_first() {
        let mut cache = Lru::new(2);
        cache.insert(1, "a");
        cache.insert(2, "b");
        assert_eq!(cache.get(1), Some("a"));
        cache.insert(3, "c");
        assert_eq!(
            (cache.get(1), cache.get(2), cache.get(3)),
            (Some("a"), None, Some("c")),
            "2 was least recently used"
        );
        cache.retain(|v| *v != "a");
        assert_eq!((cache.get(1), cache.entries.len()), (None, 1));
        let mut one = Lru::new(0);
        one.insert(1, 1);
        one.insert(2, 2);
        assert_eq!((one.get(1), one.get(2)), (None, Some(2)), "a capacity of 0 holds one");
    }
}
