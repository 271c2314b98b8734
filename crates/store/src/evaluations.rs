use sqlx::sqlite::SqliteRow;
use sqlx::Row;

use crate::db::{now_ms, paginate};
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
    /// The value estimate, JSON.
    pub result_json: String,
    /// When it was stored, unix milliseconds.
    pub created_at: i64,
    /// The principal that ran it; `None` when it ran without authentication.
    pub created_by: Option<String>,
}

async fn earlier_evaluation(
    conn: &mut sqlx::SqliteConnection,
    created_by: Option<&str>,
    key: &RequestKey,
) -> Result<Option<EvaluationRecord>, StoreError> {
    let row = sqlx::query(
        "SELECT id, dataset_id, model_id, request_json, result_json, created_at, created_by, request_digest \
         FROM evaluations WHERE request_id = ? AND COALESCE(created_by, '') = COALESCE(?, '')",
    )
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

fn evaluation_from_row(row: &SqliteRow) -> Result<EvaluationRecord, StoreError> {
    Ok(EvaluationRecord {
        id: EvaluationId(row.try_get("id")?),
        dataset_id: DatasetId(row.try_get("dataset_id")?),
        model_id: row.try_get::<Option<i64>, _>("model_id")?.map(ModelId),
        request_json: row.try_get("request_json")?,
        result_json: row.try_get("result_json")?,
        created_at: row.try_get("created_at")?,
        created_by: row.try_get("created_by")?,
    })
}

impl Store {
    /// Stores a finished evaluation of `subject`, run by `created_by` (`None` without
    /// authentication); [`StoreError::NotFound`] if the subject does not exist. With a
    /// [`RequestKey`] this principal already used, nothing is stored: the same request gets the
    /// evaluation stored then (a retry that ran alongside the first), another one
    /// [`StoreError::RequestIdReused`].
    pub async fn insert_evaluation(
        &self,
        subject: EvaluationSubject,
        request_json: &str,
        result_json: &str,
        created_by: Option<&str>,
        request: Option<&RequestKey>,
    ) -> Result<EvaluationRecord, StoreError> {
        let _timed = self.timed("insert_evaluation");
        // Selecting from the subject's table makes the existence check and the insert one statement.
        let (sql, id, entity) = match subject {
            EvaluationSubject::Model(m) => (
                "INSERT INTO evaluations (dataset_id, model_id, request_json, result_json, created_at, created_by, \
                 request_id, request_digest) \
                 SELECT dataset_id, id, ?, ?, ?, ?, ?, ? FROM models WHERE id = ? \
                 RETURNING id, dataset_id, model_id, request_json, result_json, created_at, created_by",
                m.0,
                "model",
            ),
            EvaluationSubject::Dataset(d) => (
                "INSERT INTO evaluations (dataset_id, model_id, request_json, result_json, created_at, created_by, \
                 request_id, request_digest) \
                 SELECT id, NULL, ?, ?, ?, ?, ?, ? FROM datasets WHERE id = ? \
                 RETURNING id, dataset_id, model_id, request_json, result_json, created_at, created_by",
                d.0,
                "dataset",
            ),
        };
        // The write lock makes the look-up of the request id and the insert one step.
        let mut tx = self.begin_write().await?;
        if let Some(key) = request {
            if let Some(earlier) = earlier_evaluation(&mut tx, created_by, key).await? {
                return Ok(earlier);
            }
        }
        let row = sqlx::query(sql)
            .bind(request_json)
            .bind(result_json)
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
        Ok(record)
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
        let row = sqlx::query(
            "SELECT id, dataset_id, model_id, request_json, result_json, created_at, created_by FROM evaluations WHERE id = ?",
        )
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
        let rows = sqlx::query(
            "SELECT id, dataset_id, model_id, request_json, result_json, created_at, created_by FROM evaluations \
             WHERE id > ?1 AND (?2 IS NULL OR model_id = ?2) AND (?3 IS NULL OR dataset_id = ?3) ORDER BY id LIMIT ?4",
        )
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
    use crate::test_support::{small_dataset, temp_store, trained_model};
    use crate::StoreOptions;
    use EvaluationSubject::{Dataset, Model};

    #[tokio::test]
    async fn evaluations_are_stored_listed_and_filtered() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let (_, a) = trained_model(&store, dataset).await;
        let (_, b) = trained_model(&store, dataset).await;
        assert!(matches!(
            store.insert_evaluation(Model(ModelId(99)), "{}", "{}", None, None).await,
            Err(StoreError::NotFound { entity: "model", id: 99 })
        ));
        assert!(matches!(
            store.insert_evaluation(Dataset(DatasetId(99)), "{}", "{}", None, None).await,
            Err(StoreError::NotFound { entity: "dataset", id: 99 })
        ));
        let mut of_a = Vec::new();
        for i in 0..3 {
            of_a.push(
                store
                    .insert_evaluation(Model(a.id), &format!(r#"{{"seed":{i}}}"#), r#"{"value":1.5}"#, None, None)
                    .await
                    .unwrap(),
            );
            store.insert_evaluation(Model(b.id), "{}", "{}", None, None).await.unwrap();
        }
        assert_eq!(store.get_evaluation(of_a[1].id).await.unwrap(), of_a[1]);
        assert_eq!(
            (of_a[1].request_json.as_str(), of_a[1].dataset_id, of_a[1].model_id),
            (r#"{"seed":1}"#, dataset, Some(a.id))
        );
        let (page, next) = store.list_evaluations(2, None, Some(a.id), None).await.unwrap();
        assert_eq!(page, of_a[..2]);
        let (page, next) = store.list_evaluations(2, next, Some(a.id), None).await.unwrap();
        assert_eq!((page, next), (of_a[2..].to_vec(), None));
        assert_eq!(store.list_evaluations(0, None, None, None).await.unwrap().0.len(), 6);
        assert!(matches!(store.get_evaluation(EvaluationId(99)).await, Err(StoreError::NotFound { .. })));

        // Without a model: listed with its dataset, not with any model.
        let other = small_dataset(&store).await;
        let alone = store.insert_evaluation(Dataset(other), "{}", "{}", None, None).await.unwrap();
        assert_eq!((alone.dataset_id, alone.model_id), (other, None));
        assert_eq!(store.get_evaluation(alone.id).await.unwrap(), alone);
        assert_eq!(store.list_evaluations(0, None, None, Some(other)).await.unwrap().0, vec![alone]);
        assert_eq!(store.list_evaluations(0, None, None, Some(dataset)).await.unwrap().0.len(), 6);
        assert!(store.list_evaluations(0, None, Some(a.id), Some(other)).await.unwrap().0.is_empty());
    }

    #[tokio::test]
    async fn a_request_id_finds_the_first_evaluation_and_refuses_another_body() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let key = |digest: &str| RequestKey { request_id: "eval-1".into(), digest: digest.into() };
        assert_eq!(store.evaluation_for_request(Some("ann"), &key("d1")).await.unwrap(), None);
        let first = store.insert_evaluation(Dataset(dataset), "{}", "1", Some("ann"), Some(&key("d1"))).await.unwrap();
        assert_eq!(store.evaluation_for_request(Some("ann"), &key("d1")).await.unwrap(), Some(first.clone()));
        // A retry that ran beside the first stores nothing and gets the first.
        let beside = store.insert_evaluation(Dataset(dataset), "{}", "2", Some("ann"), Some(&key("d1"))).await.unwrap();
        assert_eq!(beside, first);
        for refused in [
            store.evaluation_for_request(Some("ann"), &key("d2")).await.map(drop),
            store.insert_evaluation(Dataset(dataset), "{}", "3", Some("ann"), Some(&key("d2"))).await.map(drop),
        ] {
            assert!(
                matches!(refused, Err(StoreError::RequestIdReused { entity: "evaluation", id, .. }) if id == first.id.0)
            );
        }
        // Another principal's id is its own.
        assert_eq!(store.evaluation_for_request(Some("bob"), &key("d2")).await.unwrap(), None);
        assert_eq!(store.list_evaluations(0, None, None, None).await.unwrap().0, vec![first]);
    }
}
