use sqlx::any::AnyRow;
use sqlx::Row;

use crate::db::{flag, now_ms, paginate};
use crate::{DatasetId, EvaluationId, ModelId, RequestKey, Store, StoreError};

/// What an evaluation used: a model (and so the dataset it was trained on), or a dataset alone
/// (importance sampling over its logged episodes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EvaluationSubject {
    /// A stored model.
    Model(ModelId),
    /// A stored dataset, without a model.
    Dataset(DatasetId),
}

/// Where an evaluation is in its life: `Running`, then one of the other three for good.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EvaluationState {
    /// Accepted and computing.
    Running,
    /// Finished with a result.
    Succeeded,
    /// Stopped on an error, or abandoned by a server that stopped.
    Failed,
    /// Stopped on request.
    Cancelled,
}

impl EvaluationState {
    const ALL: [EvaluationState; 4] =
        [EvaluationState::Running, EvaluationState::Succeeded, EvaluationState::Failed, EvaluationState::Cancelled];

    /// The name stored in the database.
    pub fn as_str(self) -> &'static str {
        match self {
            EvaluationState::Running => "running",
            EvaluationState::Succeeded => "succeeded",
            EvaluationState::Failed => "failed",
            EvaluationState::Cancelled => "cancelled",
        }
    }

    fn parse(s: &str) -> Result<EvaluationState, StoreError> {
        EvaluationState::ALL
            .into_iter()
            .find(|state| state.as_str() == s)
            .ok_or_else(|| StoreError::Corrupt(format!("unknown evaluation state {s:?}")))
    }
}

impl std::fmt::Display for EvaluationState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How an evaluation ended, for [`Store::finish_evaluation`].
#[derive(Debug, Clone, PartialEq)]
pub enum EvaluationOutcome {
    /// The value estimate, JSON.
    Succeeded {
        /// The result, JSON.
        result_json: String,
    },
    /// The error its callers were sent.
    Failed {
        /// The error message.
        error: String,
        /// The caller's status code for it (the store keeps it opaque; the server uses gRPC's).
        error_code: i32,
    },
    /// Stopped on request.
    Cancelled,
}

/// A stored evaluation of a policy.
#[derive(Debug, Clone, PartialEq)]
pub struct EvaluationRecord {
    /// Id.
    pub id: EvaluationId,
    /// The dataset it used (for a model, the one the model was trained on).
    pub dataset_id: DatasetId,
    /// The model it used, if any.
    pub model_id: Option<ModelId>,
    /// The request as made (policy parameters included), JSON.
    pub request_json: String,
    /// Where it is in its life.
    pub state: EvaluationState,
    /// The value estimate, JSON; set exactly when it succeeded.
    pub result_json: Option<String>,
    /// The last progress saved while it ran, JSON.
    pub progress_json: Option<String>,
    /// Why it failed.
    pub error: Option<String>,
    /// The status code the failure was reported with.
    pub error_code: Option<i32>,
    /// Whether a cancel was requested while it ran.
    pub cancel_requested: bool,
    /// When it was accepted, unix milliseconds.
    pub created_at: i64,
    /// When it finished, unix milliseconds.
    pub finished_at: Option<i64>,
    /// The principal that ran it; `None` when it ran without authentication.
    pub created_by: Option<String>,
}

impl EvaluationRecord {
    /// Whether it will never change again.
    pub fn is_finished(&self) -> bool {
        self.state != EvaluationState::Running
    }
}

/// What [`Store::create_evaluation`] found or made.
#[derive(Debug, Clone, PartialEq)]
pub enum CreatedEvaluation {
    /// A new running evaluation, for the caller to run.
    New(EvaluationRecord),
    /// The evaluation an earlier request with the same key created, running or succeeded: the
    /// caller follows it instead of running anything.
    Earlier(EvaluationRecord),
}

/// The columns [`evaluation_from_row`] reads, as a literal for `concat!`.
macro_rules! evaluation_columns {
    () => {
        "id, dataset_id, model_id, request_json, state, result_json, progress_json, error, error_code, \
         CAST(cancel_requested AS INTEGER) AS cancel_requested, created_at, finished_at, created_by"
    };
}

/// The evaluation this principal stored under `key`'s request id, if any;
/// [`StoreError::RequestIdReused`] if it was stored for a different request.
async fn earlier_evaluation(
    conn: &mut sqlx::AnyConnection,
    created_by: Option<&str>,
    key: &RequestKey,
) -> Result<Option<EvaluationRecord>, StoreError> {
    let row = sqlx::query(concat!(
        "SELECT ",
        evaluation_columns!(),
        ", request_digest FROM evaluations WHERE request_id = $1 AND COALESCE(created_by, '') = COALESCE($2, '')"
    ))
    .bind(&key.request_id)
    .bind(created_by)
    .fetch_optional(&mut *conn)
    .await?;
    let Some(row) = row else { return Ok(None) };
    let record = evaluation_from_row(&row)?;
    let digest: Option<String> = row.try_get("request_digest")?;
    if digest.as_deref() != Some(key.digest.as_str()) {
        return Err(StoreError::RequestIdReused {
            entity: "evaluation",
            id: record.id.0,
            request_id: key.request_id.clone(),
        });
    }
    Ok(Some(record))
}

fn evaluation_from_row(row: &AnyRow) -> Result<EvaluationRecord, StoreError> {
    Ok(EvaluationRecord {
        id: EvaluationId(row.try_get("id")?),
        dataset_id: DatasetId(row.try_get("dataset_id")?),
        model_id: row.try_get::<Option<i64>, _>("model_id")?.map(ModelId),
        request_json: row.try_get("request_json")?,
        state: EvaluationState::parse(row.try_get("state")?)?,
        result_json: row.try_get("result_json")?,
        progress_json: row.try_get("progress_json")?,
        error: row.try_get("error")?,
        error_code: row.try_get("error_code")?,
        cancel_requested: flag(row, "cancel_requested")?,
        created_at: row.try_get("created_at")?,
        finished_at: row.try_get("finished_at")?,
        created_by: row.try_get("created_by")?,
    })
}

impl Store {
    /// Stores a new running evaluation of `subject`, asked for by `created_by` (`None` without
    /// authentication); [`StoreError::NotFound`] if the subject does not exist. With a
    /// [`RequestKey`] this principal already used, the earlier evaluation is returned instead
    /// when it is running or succeeded (a retry follows it), and a failed or cancelled one gives
    /// up its key to the new one (a retry runs again, and the failure stays listed); another body
    /// under the key is [`StoreError::RequestIdReused`].
    pub async fn create_evaluation(
        &self,
        subject: EvaluationSubject,
        request_json: &str,
        created_by: Option<&str>,
        request: Option<&RequestKey>,
    ) -> Result<CreatedEvaluation, StoreError> {
        let _timed = self.timed("create_evaluation");
        // Selecting from the subject's table makes the existence check and the insert one statement.
        let (sql, id, entity) = match subject {
            EvaluationSubject::Model(m) => (
                concat!(
                    "INSERT INTO evaluations (dataset_id, model_id, request_json, created_at, created_by, request_id, \
                     request_digest, state) SELECT dataset_id, id, $1, $2, $3, $4, $5, 'running' FROM models WHERE id = $6 \
                     RETURNING ",
                    evaluation_columns!()
                ),
                m.0,
                "model",
            ),
            EvaluationSubject::Dataset(d) => (
                concat!(
                    "INSERT INTO evaluations (dataset_id, model_id, request_json, created_at, created_by, request_id, \
                     request_digest, state) SELECT id, NULL, $1, $2, $3, $4, $5, 'running' FROM datasets WHERE id = $6 \
                     RETURNING ",
                    evaluation_columns!()
                ),
                d.0,
                "dataset",
            ),
        };
        // The write lock makes the look-up of the request id and the insert one step.
        let mut tx = self.begin_write().await?;
        if let Some(key) = request {
            if let Some(earlier) = earlier_evaluation(&mut tx, created_by, key).await? {
                match earlier.state {
                    EvaluationState::Running | EvaluationState::Succeeded => {
                        return Ok(CreatedEvaluation::Earlier(earlier))
                    }
                    EvaluationState::Failed | EvaluationState::Cancelled => {
                        sqlx::query("UPDATE evaluations SET request_id = NULL, request_digest = NULL WHERE id = $1")
                            .bind(earlier.id.0)
                            .execute(&mut *tx)
                            .await?;
                    }
                }
            }
        }
        let row = sqlx::query(sql)
            .bind(request_json)
            .bind(now_ms())
            .bind(created_by)
            .bind(request.map(|k| &k.request_id))
            .bind(request.map(|k| &k.digest))
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or_else(|| StoreError::not_found(entity, id))?;
        let record = evaluation_from_row(&row)?;
        tx.commit().await?;
        Ok(CreatedEvaluation::New(record))
    }

    /// Saves the progress of a running evaluation; returns whether a cancel has been requested
    /// ([`StoreError::FailedPrecondition`] once it is no longer running).
    pub async fn save_evaluation_progress(&self, id: EvaluationId, progress_json: &str) -> Result<bool, StoreError> {
        let _timed = self.timed("save_evaluation_progress");
        let row = sqlx::query(
            "UPDATE evaluations SET progress_json = $1 WHERE id = $2 AND state = 'running' RETURNING CAST(cancel_requested AS INTEGER) AS cancel_requested",
        )
        .bind(progress_json)
        .bind(id.0)
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(row) => flag(&row, "cancel_requested"),
            None => Err(self.not_running(id).await),
        }
    }

    /// Ends a running evaluation as `outcome`, keeping `progress_json` as its last progress;
    /// [`StoreError::FailedPrecondition`] if it already ended.
    pub async fn finish_evaluation(
        &self,
        id: EvaluationId,
        outcome: &EvaluationOutcome,
        progress_json: Option<&str>,
    ) -> Result<EvaluationRecord, StoreError> {
        let _timed = self.timed("finish_evaluation");
        let (state, result_json, error, error_code) = match outcome {
            EvaluationOutcome::Succeeded { result_json } => (EvaluationState::Succeeded, Some(result_json), None, None),
            EvaluationOutcome::Failed { error, error_code } => {
                (EvaluationState::Failed, None, Some(error), Some(error_code))
            }
            EvaluationOutcome::Cancelled => (EvaluationState::Cancelled, None, None, None),
        };
        let row = sqlx::query(concat!(
            "UPDATE evaluations SET state = $1, result_json = $2, error = $3, error_code = $4, \
             progress_json = COALESCE($5, progress_json), finished_at = $6 WHERE id = $7 AND state = 'running' RETURNING ",
            evaluation_columns!()
        ))
        .bind(state.as_str())
        .bind(result_json)
        .bind(error)
        .bind(error_code)
        .bind(progress_json)
        .bind(now_ms())
        .bind(id.0)
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(row) => evaluation_from_row(&row),
            None => Err(self.not_running(id).await),
        }
    }

    /// Asks the server running an evaluation to stop it. With `only_owner` set (a principal
    /// without the admin role), only that principal's evaluations; another's is
    /// [`StoreError::NotOwner`], a finished one [`StoreError::FailedPrecondition`].
    pub async fn request_evaluation_cancel(
        &self,
        id: EvaluationId,
        only_owner: Option<&str>,
    ) -> Result<EvaluationRecord, StoreError> {
        let _timed = self.timed("request_evaluation_cancel");
        // The owner test is in the same statement, so no other writer comes between check and change.
        let row = sqlx::query(concat!(
            "UPDATE evaluations SET cancel_requested = TRUE \
             WHERE id = $1 AND state = 'running' AND ($2 IS NULL OR created_by IS NOT DISTINCT FROM $2) RETURNING ",
            evaluation_columns!()
        ))
        .bind(id.0)
        .bind(only_owner)
        .fetch_optional(&self.pool)
        .await?;
        if let Some(row) = row {
            return evaluation_from_row(&row);
        }
        let evaluation = self.get_evaluation(id).await?;
        match only_owner {
            Some(principal) if evaluation.created_by.as_deref() != Some(principal) => {
                Err(StoreError::NotOwner { entity: "evaluation", id: id.0, owner: evaluation.created_by })
            }
            _ => Err(StoreError::FailedPrecondition(format!("evaluation {id} is already {}", evaluation.state))),
        }
    }

    /// Marks every running evaluation failed with `error` (and `error_code`): a server calls it
    /// when it starts, since evaluations run in the server that accepted them and one that
    /// stopped took them with it. Their shards not done go too (none would be merged). Returns
    /// how many it marked.
    pub async fn fail_running_evaluations(&self, error: &str, error_code: i32) -> Result<u64, StoreError> {
        let _timed = self.timed("fail_running_evaluations");
        let mut tx = self.begin_write().await?;
        let done = sqlx::query(
            "UPDATE evaluations SET state = 'failed', error = $1, error_code = $2, finished_at = $3 WHERE state = 'running'",
        )
        .bind(error)
        .bind(error_code)
        .bind(now_ms())
        .execute(&mut *tx)
        .await?;
        sqlx::query(
            "DELETE FROM evaluation_shards WHERE state <> 'done' \
             AND evaluation_id IN (SELECT id FROM evaluations WHERE state <> 'running')",
        )
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(done.rows_affected())
    }

    /// The error for an update of evaluation `id` that matched no running row.
    async fn not_running(&self, id: EvaluationId) -> StoreError {
        match self.get_evaluation(id).await {
            Ok(evaluation) => {
                StoreError::FailedPrecondition(format!("evaluation {id} is already {}", evaluation.state))
            }
            Err(e) => e,
        }
    }

    /// The evaluation that `created_by` stored under `key`'s request id, if any;
    /// [`StoreError::RequestIdReused`] if it was stored for a different request.
    pub async fn evaluation_for_request(
        &self,
        created_by: Option<&str>,
        key: &RequestKey,
    ) -> Result<Option<EvaluationRecord>, StoreError> {
        let _timed = self.timed("evaluation_for_request");
        let mut conn = self.pool.acquire().await?;
        earlier_evaluation(&mut conn, created_by, key).await
    }

    /// An evaluation by id.
    pub async fn get_evaluation(&self, id: EvaluationId) -> Result<EvaluationRecord, StoreError> {
        let _timed = self.timed("get_evaluation");
        let row = sqlx::query(concat!("SELECT ", evaluation_columns!(), " FROM evaluations WHERE id = $1"))
            .bind(id.0)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::not_found("evaluation", id.0))?;
        evaluation_from_row(&row)
    }

    /// One page of evaluations in id order after `after`, optionally only those of `model` and
    /// of `dataset`, and the cursor of the next page (`None` on the last page).
    pub async fn list_evaluations(
        &self,
        page_size: u32,
        after: Option<EvaluationId>,
        model: Option<ModelId>,
        dataset: Option<DatasetId>,
    ) -> Result<(Vec<EvaluationRecord>, Option<EvaluationId>), StoreError> {
        let _timed = self.timed("list_evaluations");
        let size = crate::db::page_size(page_size);
        let rows = sqlx::query(concat!(
            "SELECT ",
            evaluation_columns!(),
            " FROM evaluations \
             WHERE id > $1 AND ($2 IS NULL OR model_id = $2) AND ($3 IS NULL OR dataset_id = $3) ORDER BY id LIMIT $4"
        ))
        .bind(after.map_or(0, |a| a.0))
        .bind(model.map(|m| m.0))
        .bind(dataset.map(|d| d.0))
        .bind(size + 1)
        .fetch_all(&self.pool)
        .await?;
        let evaluations = rows.iter().map(evaluation_from_row).collect::<Result<Vec<_>, _>>()?;
        Ok(paginate(evaluations, size, |e| e.id))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{finished_evaluation, small_dataset, temp_store, trained_model};
    use crate::StoreOptions;
    use EvaluationSubject::{Dataset, Model};

    async fn created(
        store: &Store,
        subject: EvaluationSubject,
        by: Option<&str>,
        key: Option<&RequestKey>,
    ) -> EvaluationRecord {
        match store.create_evaluation(subject, "{}", by, key).await.unwrap() {
            CreatedEvaluation::New(record) => record,
            CreatedEvaluation::Earlier(record) => panic!("expected a new evaluation, got {record:?}"),
        }
    }

    #[tokio::test]
    async fn evaluations_are_stored_listed_and_filtered() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let (_, a) = trained_model(&store, dataset).await;
        let (_, b) = trained_model(&store, dataset).await;
        assert!(matches!(
            store.create_evaluation(Model(ModelId(99)), "{}", None, None).await,
            Err(StoreError::NotFound { entity: "model", id: 99 })
        ));
        assert!(matches!(
            store.create_evaluation(Dataset(DatasetId(99)), "{}", None, None).await,
            Err(StoreError::NotFound { entity: "dataset", id: 99 })
        ));
        let mut of_a = Vec::new();
        for i in 0..3 {
            let request = format!(r#"{{"seed":{i}}}"#);
            of_a.push(finished_evaluation(&store, Model(a.id), &request, r#"{"value":1.5}"#, None).await.unwrap());
            finished_evaluation(&store, Model(b.id), "{}", "{}", None).await.unwrap();
        }
        assert_eq!(store.get_evaluation(of_a[1].id).await.unwrap(), of_a[1]);
        assert_eq!(
            (of_a[1].request_json.as_str(), of_a[1].dataset_id, of_a[1].model_id),
            (r#"{"seed":1}"#, dataset, Some(a.id))
        );
        assert_eq!(
            (of_a[1].state, of_a[1].result_json.as_deref()),
            (EvaluationState::Succeeded, Some(r#"{"value":1.5}"#))
        );
        let (page, next) = store.list_evaluations(2, None, Some(a.id), None).await.unwrap();
        assert_eq!(page, of_a[..2]);
        let (page, next) = store.list_evaluations(2, next, Some(a.id), None).await.unwrap();
        assert_eq!((page, next), (of_a[2..].to_vec(), None));
        assert_eq!(store.list_evaluations(0, None, None, None).await.unwrap().0.len(), 6);
        assert!(matches!(store.get_evaluation(EvaluationId(99)).await, Err(StoreError::NotFound { .. })));

        // Without a model: listed with its dataset, not with any model.
        let other = small_dataset(&store).await;
        let alone = finished_evaluation(&store, Dataset(other), "{}", "{}", None).await.unwrap();
        assert_eq!((alone.dataset_id, alone.model_id), (other, None));
        assert_eq!(store.get_evaluation(alone.id).await.unwrap(), alone);
        assert_eq!(store.list_evaluations(0, None, None, Some(other)).await.unwrap().0, vec![alone]);
        assert_eq!(store.list_evaluations(0, None, None, Some(dataset)).await.unwrap().0.len(), 6);
        assert!(store.list_evaluations(0, None, Some(a.id), Some(other)).await.unwrap().0.is_empty());
    }

    #[tokio::test]
    async fn an_evaluation_runs_saves_progress_and_ends_once() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let running = created(&store, Dataset(dataset), Some("ann"), None).await;
        assert_eq!(
            (running.state, running.result_json.as_ref(), running.finished_at),
            (EvaluationState::Running, None, None)
        );
        assert!(!store.save_evaluation_progress(running.id, r#"{"done":5}"#).await.unwrap());
        let listed = store.list_evaluations(0, None, None, None).await.unwrap().0;
        assert_eq!(
            (listed[0].state, listed[0].progress_json.as_deref()),
            (EvaluationState::Running, Some(r#"{"done":5}"#))
        );

        // Each outcome stores what it says and keeps the last progress unless given a newer one.
        let failed = EvaluationOutcome::Failed { error: "policy timed out".into(), error_code: 4 };
        let ended = store.finish_evaluation(running.id, &failed, None).await.unwrap();
        assert_eq!(
            (ended.state, ended.error.as_deref(), ended.error_code, ended.progress_json.as_deref()),
            (EvaluationState::Failed, Some("policy timed out"), Some(4), Some(r#"{"done":5}"#))
        );
        assert!(ended.finished_at.is_some() && ended.is_finished());
        // Ended means ended: no second outcome, no more progress, no cancel.
        let succeeded = EvaluationOutcome::Succeeded { result_json: "{}".into() };
        for refused in [
            store.finish_evaluation(running.id, &succeeded, None).await.map(drop),
            store.save_evaluation_progress(running.id, "{}").await.map(drop),
            store.request_evaluation_cancel(running.id, None).await.map(drop),
        ] {
            assert!(
                matches!(&refused, Err(StoreError::FailedPrecondition(m)) if m.contains("already failed")),
                "{refused:?}"
            );
        }
        assert!(matches!(
            store.finish_evaluation(EvaluationId(99), &succeeded, None).await,
            Err(StoreError::NotFound { entity: "evaluation", id: 99 })
        ));
        assert_eq!(store.get_evaluation(running.id).await.unwrap(), ended);
    }

    #[tokio::test]
    async fn a_cancel_is_asked_of_the_owner_and_heard_with_the_progress() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let running = created(&store, Dataset(dataset), Some("ann"), None).await;
        assert!(matches!(
            store.request_evaluation_cancel(running.id, Some("bob")).await,
            Err(StoreError::NotOwner { entity: "evaluation", owner: Some(o), .. }) if o == "ann"
        ));
        assert!(!store.get_evaluation(running.id).await.unwrap().cancel_requested);
        assert!(store.request_evaluation_cancel(running.id, Some("ann")).await.unwrap().cancel_requested);
        assert!(store.save_evaluation_progress(running.id, "{}").await.unwrap(), "the runner hears the cancel");
        let cancelled =
            store.finish_evaluation(running.id, &EvaluationOutcome::Cancelled, Some(r#"{"done":7}"#)).await.unwrap();
        assert_eq!(
            (cancelled.state, cancelled.progress_json.as_deref()),
            (EvaluationState::Cancelled, Some(r#"{"done":7}"#))
        );
        // An admin (no owner restriction) may cancel anyone's.
        let other = created(&store, Dataset(dataset), Some("ann"), None).await;
        assert!(store.request_evaluation_cancel(other.id, None).await.unwrap().cancel_requested);
    }

    #[tokio::test]
    async fn a_restart_fails_what_was_running_and_nothing_else() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let done = finished_evaluation(&store, Dataset(dataset), "{}", "{}", None).await.unwrap();
        let running =
            [created(&store, Dataset(dataset), None, None).await, created(&store, Dataset(dataset), None, None).await];
        assert_eq!(store.fail_running_evaluations("the server stopped", 14).await.unwrap(), 2);
        for r in &running {
            let after = store.get_evaluation(r.id).await.unwrap();
            assert_eq!(
                (after.state, after.error.as_deref(), after.error_code),
                (EvaluationState::Failed, Some("the server stopped"), Some(14))
            );
        }
        assert_eq!(store.get_evaluation(done.id).await.unwrap(), done);
        assert_eq!(store.fail_running_evaluations("again", 14).await.unwrap(), 0);
    }

    #[tokio::test]
    async fn a_request_id_finds_the_first_evaluation_until_it_fails() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let key = |digest: &str| RequestKey { request_id: "eval-1".into(), digest: digest.into() };
        assert_eq!(store.evaluation_for_request(Some("ann"), &key("d1")).await.unwrap(), None);
        let first = created(&store, Dataset(dataset), Some("ann"), Some(&key("d1"))).await;
        assert_eq!(store.evaluation_for_request(Some("ann"), &key("d1")).await.unwrap(), Some(first.clone()));
        // A retry while it runs, and once it succeeded, is given the first and stores nothing.
        let retry = store.create_evaluation(Dataset(dataset), "{}", Some("ann"), Some(&key("d1"))).await.unwrap();
        assert_eq!(retry, CreatedEvaluation::Earlier(first.clone()));
        let succeeded = EvaluationOutcome::Succeeded { result_json: "1".into() };
        let done = store.finish_evaluation(first.id, &succeeded, None).await.unwrap();
        let retry = store.create_evaluation(Dataset(dataset), "{}", Some("ann"), Some(&key("d1"))).await.unwrap();
        assert_eq!(retry, CreatedEvaluation::Earlier(done.clone()));
        for refused in [
            store.evaluation_for_request(Some("ann"), &key("d2")).await.map(drop),
            store.create_evaluation(Dataset(dataset), "{}", Some("ann"), Some(&key("d2"))).await.map(drop),
        ] {
            assert!(
                matches!(refused, Err(StoreError::RequestIdReused { entity: "evaluation", id, .. }) if id == first.id.0)
            );
        }
        // Another principal's id is its own.
        assert_eq!(store.evaluation_for_request(Some("bob"), &key("d2")).await.unwrap(), None);
        assert_eq!(store.list_evaluations(0, None, None, None).await.unwrap().0, vec![done]);

        // A failed evaluation gives its key to the retry, which runs anew; the failure stays listed.
        let other_key = RequestKey { request_id: "eval-2".into(), digest: "d".into() };
        let failing = created(&store, Dataset(dataset), Some("ann"), Some(&other_key)).await;
        let failed = EvaluationOutcome::Failed { error: "boom".into(), error_code: 13 };
        store.finish_evaluation(failing.id, &failed, None).await.unwrap();
        let rerun = created(&store, Dataset(dataset), Some("ann"), Some(&other_key)).await;
        assert!(rerun.id.0 > failing.id.0);
        assert_eq!(store.evaluation_for_request(Some("ann"), &other_key).await.unwrap(), Some(rerun));
        assert_eq!(store.get_evaluation(failing.id).await.unwrap().state, EvaluationState::Failed);
    }
}
