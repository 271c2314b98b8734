use sqlx::sqlite::SqliteRow;
use sqlx::Row;

use crate::db::{now_ms, paginate};
use crate::{DatasetId, EvaluationId, ModelId, Store, StoreError};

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
    /// authentication); [`StoreError::NotFound`] if the subject does not exist.
    pub async fn insert_evaluation(
        &self,
        subject: EvaluationSubject,
        request_json: &str,
        result_json: &str,
        created_by: Option<&str>,
    ) -> Result<EvaluationRecord, StoreError> {
        // Selecting from the subject's table makes the existence check and the insert one statement.
        let (sql, id, entity) = match subject {
            EvaluationSubject::Model(m) => (
                "INSERT INTO evaluations (dataset_id, model_id, request_json, result_json, created_at, created_by) \
                 SELECT dataset_id, id, ?, ?, ?, ? FROM models WHERE id = ? \
                 RETURNING id, dataset_id, model_id, request_json, result_json, created_at, created_by",
                m.0,
                "model",
            ),
            EvaluationSubject::Dataset(d) => (
                "INSERT INTO evaluations (dataset_id, model_id, request_json, result_json, created_at, created_by) \
                 SELECT id, NULL, ?, ?, ?, ? FROM datasets WHERE id = ? \
                 RETURNING id, dataset_id, model_id, request_json, result_json, created_at, created_by",
                d.0,
                "dataset",
            ),
        };
        let row = sqlx::query(sql)
            .bind(request_json)
            .bind(result_json)
            .bind(now_ms())
            .bind(created_by)
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::not_found(entity, id))?;
        evaluation_from_row(&row)
    }

    /// An evaluation by id.
    pub async fn get_evaluation(&self, id: EvaluationId) -> Result<EvaluationRecord, StoreError> {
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
            store.insert_evaluation(Model(ModelId(99)), "{}", "{}", None).await,
            Err(StoreError::NotFound { entity: "model", id: 99 })
        ));
        assert!(matches!(
            store.insert_evaluation(Dataset(DatasetId(99)), "{}", "{}", None).await,
            Err(StoreError::NotFound { entity: "dataset", id: 99 })
        ));
        let mut of_a = Vec::new();
        for i in 0..3 {
            of_a.push(
                store
                    .insert_evaluation(Model(a.id), &format!(r#"{{"seed":{i}}}"#), r#"{"value":1.5}"#, None)
                    .await
                    .unwrap(),
            );
            store.insert_evaluation(Model(b.id), "{}", "{}", None).await.unwrap();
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
        let alone = store.insert_evaluation(Dataset(other), "{}", "{}", None).await.unwrap();
        assert_eq!((alone.dataset_id, alone.model_id), (other, None));
        assert_eq!(store.get_evaluation(alone.id).await.unwrap(), alone);
        assert_eq!(store.list_evaluations(0, None, None, Some(other)).await.unwrap().0, vec![alone]);
        assert_eq!(store.list_evaluations(0, None, None, Some(dataset)).await.unwrap().0.len(), 6);
        assert!(store.list_evaluations(0, None, Some(a.id), Some(other)).await.unwrap().0.is_empty());
    }
}
