use sqlx::sqlite::SqliteRow;
use sqlx::Row;

use crate::db::{now_ms, paginate};
use crate::{EvaluationId, ModelId, Store, StoreError};

/// A stored evaluation of a policy with a model.
#[derive(Debug, Clone, PartialEq)]
pub struct EvaluationRecord {
    /// Id.
    pub id: EvaluationId,
    /// The model it used.
    pub model_id: ModelId,
    /// The request as made (policy parameters included), JSON.
    pub request_json: String,
    /// The value estimate, JSON.
    pub result_json: String,
    /// When it was stored, unix milliseconds.
    pub created_at: i64,
}

fn evaluation_from_row(row: &SqliteRow) -> Result<EvaluationRecord, StoreError> {
    Ok(EvaluationRecord {
        id: EvaluationId(row.try_get("id")?),
        model_id: ModelId(row.try_get("model_id")?),
        request_json: row.try_get("request_json")?,
        result_json: row.try_get("result_json")?,
        created_at: row.try_get("created_at")?,
    })
}

impl Store {
    /// Stores a finished evaluation; [`StoreError::NotFound`] if the model does not exist.
    pub async fn insert_evaluation(
        &self,
        model_id: ModelId,
        request_json: &str,
        result_json: &str,
    ) -> Result<EvaluationRecord, StoreError> {
        // Selecting from models makes the existence check and the insert one statement.
        let row = sqlx::query(
            "INSERT INTO evaluations (model_id, request_json, result_json, created_at) \
             SELECT id, ?, ?, ? FROM models WHERE id = ? \
             RETURNING id, model_id, request_json, result_json, created_at",
        )
        .bind(request_json)
        .bind(result_json)
        .bind(now_ms())
        .bind(model_id.0)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::not_found("model", model_id.0))?;
        evaluation_from_row(&row)
    }

    /// An evaluation by id.
    pub async fn get_evaluation(&self, id: EvaluationId) -> Result<EvaluationRecord, StoreError> {
        let row =
            sqlx::query("SELECT id, model_id, request_json, result_json, created_at FROM evaluations WHERE id = ?")
                .bind(id.0)
                .fetch_optional(&self.pool)
                .await?
                .ok_or_else(|| StoreError::not_found("evaluation", id.0))?;
        evaluation_from_row(&row)
    }

    /// One page of evaluations in id order after `after`, optionally only those of `model`, and
    /// the cursor of the next page (`None` on the last page).
    pub async fn list_evaluations(
        &self,
        page_size: u32,
        after: Option<EvaluationId>,
        model: Option<ModelId>,
    ) -> Result<(Vec<EvaluationRecord>, Option<EvaluationId>), StoreError> {
        let size = crate::db::page_size(page_size);
        let rows = sqlx::query(
            "SELECT id, model_id, request_json, result_json, created_at FROM evaluations \
             WHERE id > ?1 AND (?2 IS NULL OR model_id = ?2) ORDER BY id LIMIT ?3",
        )
        .bind(after.map_or(0, |a| a.0))
        .bind(model.map(|m| m.0))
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

    #[tokio::test]
    async fn evaluations_are_stored_listed_and_filtered() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let (_, a) = trained_model(&store, dataset).await;
        let (_, b) = trained_model(&store, dataset).await;
        assert!(matches!(
            store.insert_evaluation(ModelId(99), "{}", "{}").await,
            Err(StoreError::NotFound { entity: "model", id: 99 })
        ));
        let mut of_a = Vec::new();
        for i in 0..3 {
            of_a.push(store.insert_evaluation(a.id, &format!(r#"{{"seed":{i}}}"#), r#"{"value":1.5}"#).await.unwrap());
            store.insert_evaluation(b.id, "{}", "{}").await.unwrap();
        }
        assert_eq!(store.get_evaluation(of_a[1].id).await.unwrap(), of_a[1]);
        assert_eq!(of_a[1].request_json, r#"{"seed":1}"#);
        let (page, next) = store.list_evaluations(2, None, Some(a.id)).await.unwrap();
        assert_eq!(page, of_a[..2]);
        let (page, next) = store.list_evaluations(2, next, Some(a.id)).await.unwrap();
        assert_eq!((page, next), (of_a[2..].to_vec(), None));
        assert_eq!(store.list_evaluations(0, None, None).await.unwrap().0.len(), 6);
        assert!(matches!(store.get_evaluation(EvaluationId(99)).await, Err(StoreError::NotFound { .. })));
    }
}
