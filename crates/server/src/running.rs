//! Evaluations as stored resources: each is stored as running when accepted, computed on the
//! blocking pool whether or not anyone listens, followed by any number of watchers through a
//! `watch` channel (a slow watcher only misses intermediate progress; it never holds the rollouts
//! back), saved to the store every few seconds, and ended in the store exactly once.

use std::{
    collections::HashMap,
    sync::{
        atomic::{AtomicBool, Ordering},
        Arc, Mutex,
    },
    time::Duration,
};
use tracing::Instrument;

use futures::{Stream, StreamExt};
use ope_core::{ControlFlow, Policy, PolicyError};
use ope_proto::v1 as pb;
use ope_store::{EvaluationId, EvaluationOutcome, EvaluationRecord, EvaluationState, Store};
use serde::{Deserialize, Serialize};
use tokio::sync::watch;
use tonic::{Code, Status};

use crate::{convert, ApiError};

/// How often a running evaluation's progress is saved, and a cancel asked through the store
/// (by another server process) is heard. Watchers of this process hear both at once.
pub(crate) const PROGRESS_SAVE_INTERVAL: Duration = Duration::from_secs(2);

/// How often a watcher polls the store for an evaluation that runs in another process.
const STORE_POLL_INTERVAL: Duration = Duration::from_secs(1);

/// What a successful evaluation answers: one policy's estimate, or a policy set's ranking.
#[derive(Debug, Clone)]
pub(crate) enum Answer {
    Estimate(Box<pb::ValueEstimate>),
    PolicySet(Box<pb::PolicySetEstimate>),
}

/// What the watchers of an evaluation see: its latest progress, then how it ended.
#[derive(Debug, Clone)]
pub(crate) enum Snapshot {
    Progress(pb::EvaluationProgress),
    Finished(Result<Answer, Status>),
}

/// What a watcher is told: progress, or the answer (the last message).
pub(crate) enum Event {
    Progress(pb::EvaluationProgress),
    Answer(Answer),
}

/// Progress as stored with the evaluation. The running figures are `None` before the first batch
/// (and when not finite), so that whatever is saved reads back.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub(crate) struct StoredProgress {
    rollouts_done: u64,
    rollouts_total: u64,
    running_estimate: Option<f64>,
    running_standard_error: Option<f64>,
}

impl From<&pb::EvaluationProgress> for StoredProgress {
    fn from(p: &pb::EvaluationProgress) -> Self {
        let finite = |x: f64| x.is_finite().then_some(x);
        StoredProgress {
            rollouts_done: p.rollouts_done,
            rollouts_total: p.rollouts_total,
            running_estimate: finite(p.running_estimate),
            running_standard_error: finite(p.running_standard_error),
        }
    }
}

impl From<StoredProgress> for pb::EvaluationProgress {
    fn from(p: StoredProgress) -> Self {
        pb::EvaluationProgress {
            rollouts_done: p.rollouts_done,
            rollouts_total: p.rollouts_total,
            running_estimate: p.running_estimate.unwrap_or(0.0),
            running_standard_error: p.running_standard_error.unwrap_or(0.0),
        }
    }
}

fn progress_json(p: &pb::EvaluationProgress) -> String {
    serde_json::to_string(&StoredProgress::from(p)).expect("progress serialises")
}

/// The stored progress of `record`; a row that does not parse reads as no progress (it is a
/// report, and must not make the evaluation unreadable).
pub(crate) fn stored_progress(record: &EvaluationRecord) -> Option<pb::EvaluationProgress> {
    let json = record.progress_json.as_deref()?;
    match serde_json::from_str::<StoredProgress>(json) {
        Ok(p) => Some(p.into()),
        Err(e) => {
            tracing::warn!(evaluation = %record.id, error = %e, "stored progress is unreadable; reported as none");
            None
        }
    }
}

/// The status a watcher of a finished, unsuccessful evaluation gets.
pub(crate) fn ended_status(record: &EvaluationRecord) -> Status {
    match record.state {
        EvaluationState::Cancelled => cancelled(record.id),
        _ => Status::new(
            record.error_code.map_or(Code::Unknown, Code::from),
            record.error.clone().unwrap_or_else(|| format!("evaluation {} failed", record.id)),
        ),
    }
}

fn cancelled(id: EvaluationId) -> Status {
    Status::cancelled(format!("evaluation {id} was cancelled"))
}

/// One running evaluation of this process.
struct Running {
    updates: watch::Receiver<Snapshot>,
    cancel: Arc<AtomicBool>,
}

/// The evaluations this process runs, by id.
#[derive(Clone, Default)]
pub(crate) struct RunningEvaluations(Arc<Mutex<HashMap<EvaluationId, Running>>>);

impl RunningEvaluations {
    fn insert(&self, id: EvaluationId, running: Running) {
        self.0.lock().expect("running evaluations lock").insert(id, running);
    }

    fn remove(&self, id: EvaluationId) {
        self.0.lock().expect("running evaluations lock").remove(&id);
    }

    fn updates(&self, id: EvaluationId) -> Option<watch::Receiver<Snapshot>> {
        self.0.lock().expect("running evaluations lock").get(&id).map(|r| r.updates.clone())
    }

    /// Tells the evaluation to stop, if this process runs it.
    pub(crate) fn cancel(&self, id: EvaluationId) {
        if let Some(running) = self.0.lock().expect("running evaluations lock").get(&id) {
            running.cancel.store(true, Ordering::Release);
        }
    }
}

/// What the computation of an evaluation is handed: where it reports progress and hears a cancel.
pub(crate) struct Reporter {
    evaluation: EvaluationId,
    updates: watch::Sender<Snapshot>,
    cancel: Arc<AtomicBool>,
}

impl Reporter {
    /// Publishes `progress` to the watchers; `Stop` once the evaluation is cancelled.
    pub(crate) fn progress(&self, progress: pb::EvaluationProgress) -> ControlFlow {
        self.updates.send_replace(Snapshot::Progress(progress));
        if self.cancelled() {
            ControlFlow::Stop
        } else {
            ControlFlow::Continue
        }
    }

    /// Whether the evaluation was cancelled.
    pub(crate) fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Acquire)
    }

    /// The stored evaluation this computation is.
    pub(crate) fn evaluation(&self) -> EvaluationId {
        self.evaluation
    }

    /// `policy`, stopped at its next step once the evaluation is cancelled: rollouts report
    /// progress only between batches, and one batch can be a whole evaluation, but the policy is
    /// asked at every step.
    pub(crate) fn stoppable<'a>(&self, policy: &'a mut dyn Policy) -> StoppablePolicy<'a> {
        StoppablePolicy { policy, cancel: self.cancel.clone() }
    }
}

/// A policy that fails once its evaluation is cancelled (see [`Reporter::stoppable`]).
pub(crate) struct StoppablePolicy<'a> {
    policy: &'a mut dyn Policy,
    cancel: Arc<AtomicBool>,
}

impl Policy for StoppablePolicy<'_> {
    fn observation_dim(&self) -> usize {
        self.policy.observation_dim()
    }

    fn action_dim(&self) -> usize {
        self.policy.action_dim()
    }

    fn act(&mut self, observations: &[f32], rng: &mut dyn rand::RngCore) -> Result<Vec<f32>, PolicyError> {
        if self.cancel.load(Ordering::Acquire) {
            return Err(PolicyError::Failed("the evaluation was cancelled".into()));
        }
        self.policy.act(observations, rng)
    }
}

/// The computation of one evaluation: runs on the blocking pool and gives the result to store.
pub(crate) type Work = Box<dyn FnOnce(&Reporter) -> Result<convert::Computed, ApiError> + Send>;

/// Runs `work` as the stored running evaluation `record`, to the end whatever its watchers do:
/// progress saved every [`PROGRESS_SAVE_INTERVAL`], the outcome stored once, then told to the
/// watchers. Returns a watch of it. `rollouts_total` is the first progress watchers see.
pub(crate) fn launch(
    store: Store,
    running: RunningEvaluations,
    record: &EvaluationRecord,
    rollouts_total: u64,
    work: Work,
) -> watch::Receiver<Snapshot> {
    let id = record.id;
    let first = pb::EvaluationProgress { rollouts_total, ..Default::default() };
    let (updates, watcher) = watch::channel(Snapshot::Progress(first));
    let cancel = Arc::new(AtomicBool::new(false));
    running.insert(id, Running { updates: watcher.clone(), cancel: cancel.clone() });
    let reporter = Reporter { evaluation: id, updates, cancel };
    let span = tracing::info_span!("evaluation", otel.name = "evaluation", evaluation.id = id.0);
    let task = async move {
        let updates = reporter.updates.clone();
        let (result, was_cancelled) = compute_saving_progress(&store, id, work, reporter).await;
        let last_progress = match &*updates.borrow() {
            Snapshot::Progress(p) => Some(progress_json(p)),
            Snapshot::Finished(_) => None,
        };
        let (outcome, told) = outcome_of(id, result, was_cancelled);
        match store_outcome(&store, id, &outcome, last_progress.as_deref()).await {
            Ok(record) => tracing::info!(evaluation = %id, state = %record.state, "evaluation ended"),
            Err(e) => tracing::error!(evaluation = %id, error = %e, "storing how the evaluation ended failed"),
        }
        // Stored before it is told, so a watcher that finds it gone from the registry reads the
        // outcome from the store.
        updates.send_replace(Snapshot::Finished(told));
        running.remove(id);
    };
    tokio::spawn(task.instrument(span));
    watcher
}

/// Runs `work` on the blocking pool and, meanwhile, saves its latest progress every
/// [`PROGRESS_SAVE_INTERVAL`] (which is also where a cancel requested through another server of
/// the same database is seen); returns its result and whether it was cancelled.
async fn compute_saving_progress(
    store: &Store,
    id: EvaluationId,
    work: Work,
    reporter: Reporter,
) -> (Result<convert::Computed, ApiError>, bool) {
    let updates = reporter.updates.clone();
    let cancel = reporter.cancel.clone();
    let mut computation = tokio::task::spawn_blocking(move || {
        let result = work(&reporter);
        (result, reporter.cancelled())
    });
    let mut saver = tokio::time::interval(PROGRESS_SAVE_INTERVAL);
    saver.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            joined = &mut computation => return joined.unwrap_or_else(|e| {
                (Err(ApiError::Internal(format!("evaluation task failed: {e}"))), false)
            }),
            _ = saver.tick() => {
                let Snapshot::Progress(p) = updates.borrow().clone() else { continue };
                match store.save_evaluation_progress(id, &progress_json(&p)).await {
                    Ok(true) => cancel.store(true, Ordering::Release),
                    Ok(false) => {}
                    Err(e) => tracing::warn!(evaluation = %id, error = %e, "saving the progress failed"),
                }
            }
        }
    }
}

/// What is stored of a finished computation, and what its watchers are told.
fn outcome_of(
    id: EvaluationId,
    result: Result<convert::Computed, ApiError>,
    was_cancelled: bool,
) -> (EvaluationOutcome, Result<Answer, Status>) {
    match result {
        Ok(computed) => {
            let result_json = computed.result_json();
            (EvaluationOutcome::Succeeded { result_json }, Ok(computed.answer()))
        }
        Err(_) if was_cancelled => (EvaluationOutcome::Cancelled, Err(cancelled(id))),
        Err(e) => {
            let status = Status::from(e);
            let outcome =
                EvaluationOutcome::Failed { error: status.message().to_string(), error_code: status.code() as i32 };
            (outcome, Err(status))
        }
    }
}

/// Stores the outcome, retrying while the store is busy: a result that was computed is not lost
/// to a moment of contention.
async fn store_outcome(
    store: &Store,
    id: EvaluationId,
    outcome: &EvaluationOutcome,
    progress: Option<&str>,
) -> Result<EvaluationRecord, ope_store::StoreError> {
    let mut delay = Duration::from_millis(100);
    loop {
        match store.finish_evaluation(id, outcome, progress).await {
            Err(e) if e.is_transient() && delay < Duration::from_secs(30) => {
                tracing::warn!(evaluation = %id, error = %e, "the store is busy; retrying the evaluation's outcome");
                tokio::time::sleep(delay).await;
                delay *= 2;
            }
            other => return other,
        }
    }
}

/// A watcher's stream of messages `M`.
pub(crate) type Followed<M> = std::pin::Pin<Box<dyn Stream<Item = Result<M, Status>> + Send>>;

/// The messages of one evaluation as the watcher of `record` sees them, built by `message` from
/// the evaluation id and each progress or answer (a message type without room for the answer
/// gives a status); the stream ends with the answer or the status the evaluation ended with.
pub(crate) fn follow<M: Send + 'static>(
    store: Store,
    running: &RunningEvaluations,
    record: EvaluationRecord,
    message: fn(i64, Event) -> Result<M, Status>,
) -> Result<Followed<M>, ApiError> {
    let id = record.id;
    if let Some(updates) = running.updates(id) {
        return Ok(Box::pin(watched(updates).map(move |snapshot| match snapshot {
            Snapshot::Progress(p) => message(id.0, Event::Progress(p)),
            Snapshot::Finished(Ok(answer)) => message(id.0, Event::Answer(answer)),
            Snapshot::Finished(Err(status)) => Err(status),
        })));
    }
    // Not running here: finished (the store has the outcome), or running in another process.
    let polled = futures::stream::unfold(Some(record), move |last| {
        let store = store.clone();
        async move {
            let record = last?;
            let current = if record.is_finished() {
                record
            } else {
                tokio::time::sleep(STORE_POLL_INTERVAL).await;
                match store.get_evaluation(id).await {
                    Ok(r) => r,
                    Err(e) => return Some((Err(Status::from(ApiError::from(e))), None)),
                }
            };
            let item = match current.state {
                EvaluationState::Running => {
                    let progress = stored_progress(&current).unwrap_or_default();
                    return Some((message(id.0, Event::Progress(progress)), Some(current)));
                }
                EvaluationState::Succeeded => match convert::evaluation(&current) {
                    Ok(pb::Evaluation { estimate: Some(estimate), .. }) => {
                        message(id.0, Event::Answer(Answer::Estimate(Box::new(estimate))))
                    }
                    Ok(pb::Evaluation { policy_set: Some(set), .. }) => {
                        message(id.0, Event::Answer(Answer::PolicySet(Box::new(set))))
                    }
                    Ok(_) => Err(Status::internal(format!("evaluation {id} succeeded without an estimate"))),
                    Err(e) => Err(Status::from(e)),
                },
                EvaluationState::Failed | EvaluationState::Cancelled => Err(ended_status(&current)),
            };
            Some((item, None))
        }
    });
    Ok(Box::pin(polled))
}

/// Every snapshot a watcher sees, the current one first, up to and including the last.
fn watched(updates: watch::Receiver<Snapshot>) -> impl Stream<Item = Snapshot> + Send {
    futures::stream::unfold((Some(updates), true), |(updates, first)| async move {
        let mut updates = updates?;
        if !first && updates.changed().await.is_err() {
            let lost = Status::internal("the evaluation stopped without an outcome; see the server log");
            return Some((Snapshot::Finished(Err(lost)), (None, false)));
        }
        let snapshot = updates.borrow_and_update().clone();
        let next = match snapshot {
            Snapshot::Finished(_) => None,
            Snapshot::Progress(_) => Some(updates),
        };
        Some((snapshot, (next, false)))
    })
}
