use sqlx::any::AnyRow;
use sqlx::Row;

use crate::db::{paginate, to_usize};
use crate::{DatasetId, JobId, ModelId, Store, StoreError};

/// A trained model, as a worker hands it to [`Store::complete_job`]. Its dataset is the job's.
#[derive(Debug, Clone)]
pub struct NewModel {
    /// Display name.
    pub name: String,
    /// Model kind, e.g. `"gaussian"` or `"cdsb"`.
    pub kind: String,
    /// Observation dimension the model was trained on.
    pub observation_dim: usize,
    /// Action dimension the model was trained on.
    pub action_dim: usize,
    /// Hyperparameters it was trained with, JSON.
    pub config_json: String,
    /// The weights (a safetensors blob).
    pub weights: Vec<u8>,
    /// Training metrics (final losses, wall time, …), JSON.
    pub metrics_json: String,
}

/// A stored model, without its weights (see [`Store::load_model_weights`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelRecord {
    /// Id.
    pub id: ModelId,
    /// The job that trained it.
    pub job_id: JobId,
    /// The dataset it was trained on.
    pub dataset_id: DatasetId,
    /// Display name.
    pub name: String,
    /// Model kind.
    pub kind: String,
    /// Observation dimension.
    pub observation_dim: usize,
    /// Action dimension.
    pub action_dim: usize,
    /// Hyperparameters, JSON.
    pub config_json: String,
    /// Training metrics, JSON.
    pub metrics_json: String,
    /// When it was stored, unix milliseconds.
    pub created_at: i64,
}

pub(crate) fn model_from_row(row: &AnyRow) -> Result<ModelRecord, StoreError> {
    Ok(ModelRecord {
        id: ModelId(row.try_get("id")?),
        job_id: JobId(row.try_get("job_id")?),
        dataset_id: DatasetId(row.try_get("dataset_id")?),
        name: row.try_get("name")?,
        kind: row.try_get("kind")?,
        observation_dim: to_usize(row.try_get("observation_dim")?, "model observation_dim")?,
        action_dim: to_usize(row.try_get("action_dim")?, "model action_dim")?,
        config_json: row.try_get("config_json")?,
        metrics_json: row.try_get("metrics_json")?,
        created_at: row.try_get("created_at")?,
    })
}

impl Store {
    /// A model by id, without its weights.
    pub async fn get_model(&self, id: ModelId) -> Result<ModelRecord, StoreError> {
        let _timed = self.timed("get_model");
        let row = sqlx::query(
            "SELECT id, job_id, dataset_id, name, kind, observation_dim, action_dim, config_json, metrics_json, \
             created_at FROM models WHERE id = $1",
        )
        .bind(id.0)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::not_found("model", id.0))?;
        model_from_row(&row)
    }

    /// The model's weights, as stored by [`Store::complete_job`].
    pub async fn load_model_weights(&self, id: ModelId) -> Result<Vec<u8>, StoreError> {
        let _timed = self.timed("load_model_weights");
        sqlx::query_scalar("SELECT data FROM model_weights WHERE model_id = $1")
            .bind(id.0)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::not_found("model", id.0))
    }

    /// One page of models in id order after `after`, optionally only those trained on `dataset`,
    /// and the cursor of the next page (`None` on the last page).
    pub async fn list_models(
        &self,
        page_size: u32,
        after: Option<ModelId>,
        dataset: Option<DatasetId>,
    ) -> Result<(Vec<ModelRecord>, Option<ModelId>), StoreError> {
        let _timed = self.timed("list_models");
        let size = crate::db::page_size(page_size);
        let rows = sqlx::query(
            "SELECT id, job_id, dataset_id, name, kind, observation_dim, action_dim, config_json, metrics_json, \
             created_at FROM models WHERE id > $1 AND ($2 IS NULL OR dataset_id = $2) ORDER BY id LIMIT $3",
        )
        .bind(after.map_or(0, |a| a.0))
        .bind(dataset.map(|d| d.0))
        .bind(size + 1)
        .fetch_all(&self.pool)
        .await?;
        let models = rows.iter().map(model_from_row).collect::<Result<Vec<_>, _>>()?;
        Ok(paginate(models, size, |m| m.id))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{small_dataset, temp_store, trained_model};
    use crate::StoreOptions;

    #[tokio::test]
    async fn models_are_listed_by_dataset_without_weights() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let a = small_dataset(&store).await;
        let b = small_dataset(&store).await;
        let (job, first) = trained_model(&store, a).await;
        let (_, other) = trained_model(&store, b).await;
        let (_, second) = trained_model(&store, a).await;
        assert_eq!(first.job_id, job);
        assert_eq!(first.metrics_json, r#"{"loss":0.5}"#);
        let (page, next) = store.list_models(1, None, Some(a)).await.unwrap();
        assert_eq!((page, next), (vec![first.clone()], Some(first.id)));
        let (page, next) = store.list_models(1, next, Some(a)).await.unwrap();
        assert_eq!((page, next), (vec![second], None));
        assert_eq!(store.list_models(0, None, Some(b)).await.unwrap().0, vec![other]);
        assert_eq!(store.load_model_weights(first.id).await.unwrap(), b"weights");
        assert!(matches!(store.get_model(ModelId(99)).await, Err(StoreError::NotFound { entity: "model", id: 99 })));
        assert!(matches!(store.load_model_weights(ModelId(99)).await, Err(StoreError::NotFound { .. })));
    }
}
