use std::collections::BTreeMap;

use futures::TryStreamExt;
use ope_core::{Dataset, DatasetStats, DimStats};
use sqlx::any::AnyRow;
use sqlx::Row;

use crate::codec::{
    decode_bool, decode_f32, decode_f64, decode_str, decode_usize, encode_bool, encode_f32, encode_f64, encode_str,
    encode_usize,
};
use crate::db::{flag, now_ms, paginate, to_usize, WriteTransaction};
use crate::{DatasetId, Store, StoreError};

/// A dataset to store.
#[derive(Debug, Clone)]
pub struct NewDataset<'a> {
    /// Display name.
    pub name: String,
    /// Free-form description.
    pub description: String,
    /// Free-form key/value metadata.
    pub metadata: BTreeMap<String, String>,
    /// The transitions.
    pub dataset: &'a Dataset,
    /// Statistics of `dataset`, as computed at upload.
    pub stats: &'a DatasetStats,
    /// The principal that uploads it; `None` without authentication.
    pub created_by: Option<String>,
    /// The client's key that makes a retried upload return this dataset instead of a second one.
    pub request: Option<crate::RequestKey>,
}

/// A stored dataset without its data (see [`Store::load_dataset`]).
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetRecord {
    /// Id.
    pub id: DatasetId,
    /// Display name.
    pub name: String,
    /// Free-form description.
    pub description: String,
    /// Free-form key/value metadata.
    pub metadata: BTreeMap<String, String>,
    /// Statistics computed at upload.
    pub stats: DatasetStats,
    /// Bytes of stored column chunks.
    pub size_bytes: u64,
    /// When it was stored, unix milliseconds.
    pub created_at: i64,
    /// The principal that uploaded it; `None` when it was uploaded without authentication.
    pub created_by: Option<String>,
}

/// The stored columns of a dataset, one chunk series each.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Column {
    Observations,
    Actions,
    Rewards,
    NextObservations,
    Terminals,
    Truncations,
    BehaviorLogProbs,
    EpisodeIds,
    EpisodeOffsets,
}

impl Column {
    const ALL: [Column; 9] = [
        Column::Observations,
        Column::Actions,
        Column::Rewards,
        Column::NextObservations,
        Column::Terminals,
        Column::Truncations,
        Column::BehaviorLogProbs,
        Column::EpisodeIds,
        Column::EpisodeOffsets,
    ];

    fn name(self) -> &'static str {
        match self {
            Column::Observations => "observations",
            Column::Actions => "actions",
            Column::Rewards => "rewards",
            Column::NextObservations => "next_observations",
            Column::Terminals => "terminals",
            Column::Truncations => "truncations",
            Column::BehaviorLogProbs => "behavior_log_probs",
            Column::EpisodeIds => "episode_ids",
            Column::EpisodeOffsets => "episode_offsets",
        }
    }

    fn from_name(name: &str) -> Option<Column> {
        Column::ALL.into_iter().find(|c| c.name() == name)
    }
}

/// Checks that the column lengths agree with the dimensions, so that a load can verify them.
fn validate(d: &Dataset) -> Result<(), StoreError> {
    let n = d.len();
    let times = |dim: usize| n.saturating_mul(dim);
    let mut expected = vec![
        ("observations", d.observations.len(), times(d.observation_dim)),
        ("actions", d.actions.len(), times(d.action_dim)),
        ("next_observations", d.next_observations.len(), times(d.observation_dim)),
        ("terminals", d.terminals.len(), n),
        ("truncations", d.truncations.len(), n),
        ("episode_offsets", d.episode_offsets.len(), d.episode_ids.len() + 1),
    ];
    if let Some(lp) = &d.behavior_log_probs {
        expected.push(("behavior_log_probs", lp.len(), n));
    }
    for (column, got, want) in expected {
        if got != want {
            return Err(StoreError::InvalidArgument(format!("column {column} has {got} values, expected {want}")));
        }
    }
    Ok(())
}

/// JSON cannot hold NaN or infinities, so statistics that have them are refused at insert.
fn stats_are_finite(s: &DatasetStats) -> bool {
    let finite = |d: &DimStats| [d.min, d.max, d.mean, d.std].iter().all(|v| v.is_finite());
    s.observation.iter().chain(&s.action).chain(&s.next_observation).all(finite)
        && [s.reward, s.episode_return, s.episode_length].iter().all(finite)
}

fn corrupt_json(what: &str, id: i64, e: serde_json::Error) -> StoreError {
    StoreError::Corrupt(format!("{what} of dataset {id}: {e}"))
}

fn dataset_from_row(row: &AnyRow) -> Result<DatasetRecord, StoreError> {
    let id: i64 = row.try_get("id")?;
    let metadata: String = row.try_get("metadata_json")?;
    let stats: String = row.try_get("stats_json")?;
    let size_bytes: i64 = row.try_get("size_bytes")?;
    Ok(DatasetRecord {
        id: DatasetId(id),
        name: row.try_get("name")?,
        description: row.try_get("description")?,
        metadata: serde_json::from_str(&metadata).map_err(|e| corrupt_json("metadata", id, e))?,
        stats: serde_json::from_str(&stats).map_err(|e| corrupt_json("statistics", id, e))?,
        size_bytes: size_bytes as u64,
        created_at: row.try_get("created_at")?,
        created_by: row.try_get("created_by")?,
    })
}

/// Writes `values` as chunks of `elements_per_chunk` values; returns the bytes written.
async fn insert_column<T>(
    tx: &mut WriteTransaction,
    dataset_id: i64,
    column: Column,
    values: &[T],
    elements_per_chunk: usize,
    encode: fn(&[T]) -> Vec<u8>,
) -> Result<u64, StoreError> {
    let mut bytes = 0;
    for (index, chunk) in values.chunks(elements_per_chunk).enumerate() {
        let blob = encode(chunk);
        bytes += blob.len() as u64;
        sqlx::query("INSERT INTO dataset_chunks (dataset_id, column_name, chunk_index, data) VALUES ($1, $2, $3, $4)")
            .bind(dataset_id)
            .bind(column.name())
            .bind(index as i64)
            .bind(blob)
            .execute(&mut **tx)
            .await?;
    }
    Ok(bytes)
}

impl Store {
    /// Stores a dataset and its columns in one transaction: on any error nothing is left behind.
    pub async fn insert_dataset(&self, new: NewDataset<'_>) -> Result<DatasetRecord, StoreError> {
        let _timed = self.timed("insert_dataset");
        let d = new.dataset;
        validate(d)?;
        if !stats_are_finite(new.stats) {
            return Err(StoreError::InvalidArgument("dataset statistics must be finite".into()));
        }
        let metadata_json = serde_json::to_string(&new.metadata).expect("string maps serialise");
        let stats_json = serde_json::to_string(new.stats).expect("finite statistics serialise");
        let created_at = now_ms();

        let mut tx = self.begin_write().await?;
        if let Some(key) = &new.request {
            let earlier: Option<(i64, Option<String>)> = sqlx::query_as(
                "SELECT id, request_digest FROM datasets WHERE request_id = $1 AND COALESCE(created_by, '') = COALESCE($2, '')",
            )
            .bind(&key.request_id)
            .bind(&new.created_by)
            .fetch_optional(&mut *tx)
            .await?;
            if let Some((id, digest)) = earlier {
                drop(tx);
                if digest.as_deref() != Some(key.digest.as_str()) {
                    return Err(StoreError::RequestIdReused {
                        entity: "dataset",
                        id,
                        request_id: key.request_id.clone(),
                    });
                }
                return self.get_dataset(DatasetId(id)).await;
            }
        }
        // size_bytes is known only once the chunks are written; it is set at the end.
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO datasets (name, description, metadata_json, stats_json, observation_dim, action_dim, \
             steps, episodes, has_behavior_log_probs, size_bytes, created_at, created_by, request_id, request_digest) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, 0, $10, $11, $12, $13) RETURNING id",
        )
        .bind(&new.name)
        .bind(&new.description)
        .bind(&metadata_json)
        .bind(&stats_json)
        .bind(d.observation_dim as i64)
        .bind(d.action_dim as i64)
        .bind(d.len() as i64)
        .bind(d.episode_count() as i64)
        .bind(d.behavior_log_probs.is_some())
        .bind(created_at)
        .bind(&new.created_by)
        .bind(new.request.as_ref().map(|k| &k.request_id))
        .bind(new.request.as_ref().map(|k| &k.digest))
        .fetch_one(&mut *tx)
        .await?;

        // Chunk k of every step column holds rows k·chunk_rows.., so columns line up by chunk.
        let rows = self.chunk_rows;
        let per = |width: usize| rows.saturating_mul(width.max(1));
        let mut size = 0;
        size += insert_column(&mut tx, id, Column::Observations, &d.observations, per(d.observation_dim), encode_f32)
            .await?;
        size += insert_column(&mut tx, id, Column::Actions, &d.actions, per(d.action_dim), encode_f32).await?;
        size += insert_column(&mut tx, id, Column::Rewards, &d.rewards, rows, encode_f32).await?;
        size += insert_column(
            &mut tx,
            id,
            Column::NextObservations,
            &d.next_observations,
            per(d.observation_dim),
            encode_f32,
        )
        .await?;
        size += insert_column(&mut tx, id, Column::Terminals, &d.terminals, rows, encode_bool).await?;
        size += insert_column(&mut tx, id, Column::Truncations, &d.truncations, rows, encode_bool).await?;
        if let Some(lp) = &d.behavior_log_probs {
            size += insert_column(&mut tx, id, Column::BehaviorLogProbs, lp, rows, encode_f64).await?;
        }
        size += insert_column(&mut tx, id, Column::EpisodeIds, &d.episode_ids, rows, encode_str).await?;
        size += insert_column(&mut tx, id, Column::EpisodeOffsets, &d.episode_offsets, rows, encode_usize).await?;

        sqlx::query("UPDATE datasets SET size_bytes = $1 WHERE id = $2")
            .bind(size as i64)
            .bind(id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(DatasetRecord {
            id: DatasetId(id),
            name: new.name,
            description: new.description,
            metadata: new.metadata,
            stats: new.stats.clone(),
            size_bytes: size,
            created_at,
            created_by: new.created_by,
        })
    }

    /// The dataset's description and statistics, without its data.
    pub async fn get_dataset(&self, id: DatasetId) -> Result<DatasetRecord, StoreError> {
        let _timed = self.timed("get_dataset");
        let row = sqlx::query(
            "SELECT id, name, description, metadata_json, stats_json, size_bytes, created_at, created_by FROM datasets WHERE id = $1",
        )
        .bind(id.0)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::not_found("dataset", id.0))?;
        dataset_from_row(&row)
    }

    /// The dataset's transitions, exactly as stored.
    pub async fn load_dataset(&self, id: DatasetId) -> Result<Dataset, StoreError> {
        let _timed = self.timed("load_dataset");
        let header = sqlx::query(
            "SELECT observation_dim, action_dim, steps, episodes, \
             CAST(has_behavior_log_probs AS INTEGER) AS has_behavior_log_probs FROM datasets WHERE id = $1",
        )
        .bind(id.0)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::not_found("dataset", id.0))?;
        let observation_dim = to_usize(header.try_get("observation_dim")?, "observation_dim")?;
        let action_dim = to_usize(header.try_get("action_dim")?, "action_dim")?;
        let steps = to_usize(header.try_get("steps")?, "steps")?;
        let episodes = to_usize(header.try_get("episodes")?, "episodes")?;
        let has_log_probs = flag(&header, "has_behavior_log_probs")?;

        let mut d = Dataset::empty(observation_dim, action_dim, has_log_probs);
        // The stored offsets column starts with its own 0.
        d.episode_offsets.clear();
        // The next chunk index expected per column, to catch missing or repeated chunks.
        let mut next_index = [0i64; Column::ALL.len()];
        let mut chunks = sqlx::query(
            "SELECT column_name, chunk_index, data FROM dataset_chunks WHERE dataset_id = $1 \
             ORDER BY column_name, chunk_index",
        )
        .bind(id.0)
        .fetch(&self.pool);
        while let Some(row) = chunks.try_next().await? {
            let name: String = row.try_get("column_name")?;
            let index: i64 = row.try_get("chunk_index")?;
            let column = Column::from_name(&name)
                .ok_or_else(|| StoreError::Corrupt(format!("dataset {id} has an unknown column {name}")))?;
            let expected = &mut next_index[column as usize];
            if index != *expected {
                return Err(StoreError::Corrupt(format!(
                    "dataset {id} column {name}: chunk {index} where chunk {expected} was expected"
                )));
            }
            *expected += 1;
            let blob: &[u8] = row.try_get("data")?;
            match column {
                Column::Observations => decode_f32(&mut d.observations, blob, &name)?,
                Column::Actions => decode_f32(&mut d.actions, blob, &name)?,
                Column::Rewards => decode_f32(&mut d.rewards, blob, &name)?,
                Column::NextObservations => decode_f32(&mut d.next_observations, blob, &name)?,
                Column::Terminals => decode_bool(&mut d.terminals, blob, &name)?,
                Column::Truncations => decode_bool(&mut d.truncations, blob, &name)?,
                Column::BehaviorLogProbs => match d.behavior_log_probs.as_mut() {
                    Some(lp) => decode_f64(lp, blob, &name)?,
                    None => return Err(StoreError::Corrupt(format!("dataset {id} has unexpected {name}"))),
                },
                Column::EpisodeIds => decode_str(&mut d.episode_ids, blob, &name)?,
                Column::EpisodeOffsets => decode_usize(&mut d.episode_offsets, blob, &name)?,
            }
        }
        if d.len() != steps || d.episode_count() != episodes {
            return Err(StoreError::Corrupt(format!(
                "dataset {id} holds {} steps and {} episodes, its header says {steps} and {episodes}",
                d.len(),
                d.episode_count()
            )));
        }
        validate(&d).map_err(|e| StoreError::Corrupt(format!("dataset {id}: {e}")))?;
        Ok(d)
    }

    /// One page of datasets in id order, starting after `after`, and the cursor of the next page
    /// (`None` on the last page). A `page_size` of 0 means [`crate::DEFAULT_PAGE_SIZE`].
    pub async fn list_datasets(
        &self,
        page_size: u32,
        after: Option<DatasetId>,
    ) -> Result<(Vec<DatasetRecord>, Option<DatasetId>), StoreError> {
        let _timed = self.timed("list_datasets");
        let size = crate::db::page_size(page_size);
        let rows = sqlx::query(
            "SELECT id, name, description, metadata_json, stats_json, size_bytes, created_at, created_by FROM datasets \
             WHERE id > $1 ORDER BY id LIMIT $2",
        )
        .bind(after.map_or(0, |a| a.0))
        .bind(size + 1)
        .fetch_all(&self.pool)
        .await?;
        let records = rows.iter().map(dataset_from_row).collect::<Result<Vec<_>, _>>()?;
        Ok(paginate(records, size, |r| r.id))
    }

    /// Deletes a dataset and its evaluations. While jobs or models use it this fails with
    /// [`StoreError::FailedPrecondition`], unless `force` is set: then those jobs and models, their
    /// checkpoints and weights go too, all in one transaction. With `only_owner`, the delete
    /// removes nothing unless all it would remove (the dataset, its evaluations and, when forced,
    /// its jobs) was created by that principal: [`StoreError::NotOwner`] names the first row that
    /// was not.
    pub async fn delete_dataset(&self, id: DatasetId, force: bool, only_owner: Option<&str>) -> Result<(), StoreError> {
        let _timed = self.timed("delete_dataset");
        let mut tx = self.begin_write().await?;
        let owner: Option<Option<String>> = sqlx::query_scalar("SELECT created_by FROM datasets WHERE id = $1")
            .bind(id.0)
            .fetch_optional(&mut *tx)
            .await?;
        let Some(owner) = owner else {
            return Err(StoreError::not_found("dataset", id.0));
        };
        if let Some(principal) = only_owner {
            if owner.as_deref() != Some(principal) {
                return Err(StoreError::NotOwner { entity: "dataset", id: id.0, owner });
            }
            // Jobs (and their models) count only when forced: unforced, a dataset with jobs is
            // refused below anyway.
            const JOBS: (&str, &str) = (
                "job",
                "SELECT id, created_by FROM jobs WHERE dataset_id = $1 AND created_by IS DISTINCT FROM $2 ORDER BY id LIMIT 1",
            );
            const EVALUATIONS: (&str, &str) = (
                "evaluation",
                "SELECT id, created_by FROM evaluations WHERE dataset_id = $1 AND created_by IS DISTINCT FROM $2 ORDER BY id LIMIT 1",
            );
            let dependents: &[(&'static str, &'static str)] = if force { &[JOBS, EVALUATIONS] } else { &[EVALUATIONS] };
            for &(entity, sql) in dependents {
                let foreign: Option<(i64, Option<String>)> =
                    sqlx::query_as(sql).bind(id.0).bind(principal).fetch_optional(&mut *tx).await?;
                if let Some((id, owner)) = foreign {
                    return Err(StoreError::NotOwner { entity, id, owner });
                }
            }
        }
        let jobs: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE dataset_id = $1")
            .bind(id.0)
            .fetch_one(&mut *tx)
            .await?;
        let models: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM models WHERE dataset_id = $1")
            .bind(id.0)
            .fetch_one(&mut *tx)
            .await?;
        if (jobs > 0 || models > 0) && !force {
            return Err(StoreError::FailedPrecondition(format!(
                "dataset {id} is used by {jobs} job(s) and {models} model(s); delete them or force"
            )));
        }
        // Order matters for the foreign keys: evaluations refer to models and to the dataset (a
        // model's evaluations name its dataset), models to jobs (and deleting a model clears
        // jobs.model_id), jobs to the dataset.
        sqlx::query("DELETE FROM evaluations WHERE dataset_id = $1").bind(id.0).execute(&mut *tx).await?;
        sqlx::query("DELETE FROM models WHERE dataset_id = $1").bind(id.0).execute(&mut *tx).await?;
        sqlx::query("DELETE FROM jobs WHERE dataset_id = $1").bind(id.0).execute(&mut *tx).await?;
        sqlx::query("DELETE FROM datasets WHERE id = $1").bind(id.0).execute(&mut *tx).await?;
        tx.commit().await?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::{
        count, finished_evaluation, insert, new_job, sample_dataset, small_dataset, temp_store, trained_model,
        LONG_LEASE,
    };
    use crate::{EvaluationSubject, NewJob, StoreOptions};

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    fn assert_bit_exact(a: &Dataset, b: &Dataset) {
        assert_eq!(bits(&a.observations), bits(&b.observations));
        assert_eq!(bits(&a.actions), bits(&b.actions));
        assert_eq!(bits(&a.rewards), bits(&b.rewards));
        assert_eq!(bits(&a.next_observations), bits(&b.next_observations));
        let lp_bits =
            |d: &Dataset| d.behavior_log_probs.as_ref().map(|v| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
        assert_eq!(lp_bits(a), lp_bits(b));
        assert_eq!(a, b);
    }

    #[tokio::test]
    async fn a_request_id_returns_the_first_upload_and_refuses_another_body() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let d = sample_dataset(9, 2, 1, false);
        let stats = DatasetStats::compute(&d);
        let keyed = |digest: &str| NewDataset {
            name: "keyed".into(),
            description: String::new(),
            metadata: BTreeMap::new(),
            dataset: &d,
            stats: &stats,
            created_by: Some("ann".into()),
            request: Some(crate::RequestKey { request_id: "upload-1".into(), digest: digest.into() }),
        };
        let first = store.insert_dataset(keyed("d1")).await.unwrap();
        assert_eq!(store.insert_dataset(keyed("d1")).await.unwrap(), first);
        let chunks = count(&store, "dataset_chunks").await;
        match store.insert_dataset(keyed("d2")).await {
            Err(StoreError::RequestIdReused { entity: "dataset", id, .. }) => assert_eq!(id, first.id.0),
            other => panic!("expected RequestIdReused, got {other:?}"),
        }
        // Neither the retry nor the refused request stored anything.
        assert_eq!((count(&store, "datasets").await, count(&store, "dataset_chunks").await), (1, chunks));
    }

    #[tokio::test]
    async fn round_trip_is_bit_exact_across_chunks_with_extremes() {
        // Three rows per chunk, so every column spans several chunks.
        let (_dir, store) = temp_store(StoreOptions { chunk_rows: 3, ..StoreOptions::default() }).await;
        let mut d = sample_dataset(11, 3, 2, true);
        let extremes = [f32::MAX, f32::MIN, f32::MIN_POSITIVE, -0.0, 1e-45, -1e-45, f32::EPSILON];
        d.observations[..extremes.len()].copy_from_slice(&extremes);
        d.actions[..extremes.len()].copy_from_slice(&extremes);
        d.rewards[..extremes.len()].copy_from_slice(&extremes);
        d.next_observations[3..3 + extremes.len()].copy_from_slice(&extremes);
        let lp = d.behavior_log_probs.as_mut().unwrap();
        lp[..4].copy_from_slice(&[f64::MIN, -f64::MIN_POSITIVE, -0.0, -5e-324]);
        d.episode_ids[0] = "épisode ✓".into();
        let stats = DatasetStats::compute(&d);
        let metadata =
            BTreeMap::from([("env".to_owned(), "pendulum".to_owned()), ("rate".to_owned(), "50".to_owned())]);
        let record = store
            .insert_dataset(NewDataset {
                name: "extremes".into(),
                description: "edge values".into(),
                metadata: metadata.clone(),
                dataset: &d,
                stats: &stats,
                created_by: Some("alice".into()),
                request: None,
            })
            .await
            .unwrap();

        assert_bit_exact(&store.load_dataset(record.id).await.unwrap(), &d);
        let got = store.get_dataset(record.id).await.unwrap();
        assert_eq!(got, record);
        assert_eq!((got.name.as_str(), got.description.as_str()), ("extremes", "edge values"));
        assert_eq!(got.metadata, metadata);
        assert_eq!(got.stats, stats);
        // f32 columns: (11·3·2 + 11·2 + 11)·4 bytes, flags 2·11, log-probs 11·8, offsets 3·8, ids 2·4 + bytes.
        let ids: usize = d.episode_ids.iter().map(|s| 4 + s.len()).sum();
        assert_eq!(got.size_bytes as usize, (66 + 22 + 11) * 4 + 22 + 88 + 24 + ids);
        // Seven step columns of 4 chunks each, then one chunk each of ids (2) and offsets (3).
        assert_eq!(count(&store, "dataset_chunks").await, 7 * 4 + 1 + 1);
    }

    #[tokio::test]
    async fn round_trip_beyond_one_default_chunk_without_log_probs() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let d = sample_dataset(20_000, 3, 2, false);
        let id = insert(&store, "big", &d).await;
        assert_bit_exact(&store.load_dataset(id).await.unwrap(), &d);
        let chunks: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM dataset_chunks WHERE column_name = 'observations'")
            .fetch_one(&store.pool)
            .await
            .unwrap();
        assert_eq!(chunks, 2);
        assert!(!store.get_dataset(id).await.unwrap().stats.has_behavior_log_probs);
    }

    #[tokio::test]
    async fn empty_log_probs_stay_some() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let mut d = sample_dataset(0, 1, 1, true);
        d.episode_offsets = vec![0];
        let id = insert(&store, "empty", &d).await;
        assert_eq!(store.load_dataset(id).await.unwrap(), d);
    }

    #[tokio::test]
    async fn failed_insert_leaves_nothing() {
        let (_dir, store) = temp_store(StoreOptions { chunk_rows: 4, ..StoreOptions::default() }).await;
        // Fail the transaction half way: after the dataset row and its first columns are written.
        let trigger = match store.backend() {
            crate::Backend::Sqlite => {
                "CREATE TRIGGER fail_rewards BEFORE INSERT ON dataset_chunks WHEN (NEW.column_name = 'rewards') \
                 BEGIN SELECT RAISE(ABORT, 'injected failure'); END"
            }
            crate::Backend::Postgres => {
                "CREATE FUNCTION fail_rewards() RETURNS trigger LANGUAGE plpgsql AS \
                 $$ BEGIN RAISE EXCEPTION 'injected failure'; END $$; \
                 CREATE TRIGGER fail_rewards BEFORE INSERT ON dataset_chunks FOR EACH ROW \
                 WHEN (NEW.column_name = 'rewards') EXECUTE FUNCTION fail_rewards();"
            }
        };
        sqlx::raw_sql(trigger).execute(&store.pool).await.unwrap();
        let d = sample_dataset(10, 2, 1, true);
        let stats = DatasetStats::compute(&d);
        let new = NewDataset {
            name: "x".into(),
            description: String::new(),
            metadata: BTreeMap::new(),
            dataset: &d,
            stats: &stats,
            created_by: None,
            request: None,
        };
        let err = store.insert_dataset(new.clone()).await.unwrap_err();
        assert!(matches!(err, StoreError::Database(_)), "{err:?}");
        assert_eq!(count(&store, "datasets").await, 0);
        assert_eq!(count(&store, "dataset_chunks").await, 0);

        let drop = match store.backend() {
            crate::Backend::Sqlite => "DROP TRIGGER fail_rewards",
            crate::Backend::Postgres => "DROP TRIGGER fail_rewards ON dataset_chunks",
        };
        sqlx::query(drop).execute(&store.pool).await.unwrap();
        let id = store.insert_dataset(new).await.unwrap().id;
        assert_eq!(store.load_dataset(id).await.unwrap(), d);
    }

    #[tokio::test]
    async fn inconsistent_input_is_refused() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let mut d = sample_dataset(5, 2, 1, true);
        let stats = DatasetStats::compute(&d);
        d.observations.pop();
        let new = NewDataset {
            name: "x".into(),
            description: String::new(),
            metadata: BTreeMap::new(),
            dataset: &d,
            stats: &stats,
            created_by: None,
            request: None,
        };
        assert!(matches!(store.insert_dataset(new).await, Err(StoreError::InvalidArgument(_))));

        let d = sample_dataset(5, 2, 1, true);
        let mut stats = DatasetStats::compute(&d);
        stats.reward.std = f64::INFINITY;
        let new = NewDataset {
            name: "x".into(),
            description: String::new(),
            metadata: BTreeMap::new(),
            dataset: &d,
            stats: &stats,
            created_by: None,
            request: None,
        };
        assert!(matches!(store.insert_dataset(new).await, Err(StoreError::InvalidArgument(_))));
        assert_eq!(count(&store, "datasets").await, 0);
    }

    #[tokio::test]
    async fn damaged_chunks_are_reported_corrupt() {
        let (_dir, store) = temp_store(StoreOptions { chunk_rows: 4, ..StoreOptions::default() }).await;
        let id = insert(&store, "x", &sample_dataset(10, 2, 1, false)).await;
        sqlx::query("UPDATE dataset_chunks SET data = $1 WHERE column_name = 'rewards' AND chunk_index = 1")
            .bind(vec![0u8; 3])
            .execute(&store.pool)
            .await
            .unwrap();
        assert!(matches!(store.load_dataset(id).await, Err(StoreError::Corrupt(_))));
        sqlx::query("DELETE FROM dataset_chunks WHERE column_name = 'rewards' AND chunk_index = 1")
            .execute(&store.pool)
            .await
            .unwrap();
        assert!(matches!(store.load_dataset(id).await, Err(StoreError::Corrupt(_))));
    }

    #[tokio::test]
    async fn missing_datasets_are_not_found() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let missing = DatasetId(42);
        let not_found =
            |r: Result<(), StoreError>| matches!(r, Err(StoreError::NotFound { entity: "dataset", id: 42 }));
        assert!(not_found(store.get_dataset(missing).await.map(drop)));
        assert!(not_found(store.load_dataset(missing).await.map(drop)));
        assert!(not_found(store.delete_dataset(missing, true, None).await));
    }

    #[tokio::test]
    async fn list_pages_by_id() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let d = sample_dataset(3, 1, 1, false);
        let mut ids = Vec::new();
        for i in 0..5 {
            ids.push(insert(&store, &format!("d{i}"), &d).await);
        }
        let (page, next) = store.list_datasets(2, None).await.unwrap();
        assert_eq!(page.iter().map(|r| r.id).collect::<Vec<_>>(), ids[..2]);
        assert_eq!(next, Some(ids[1]));
        let (page, next) = store.list_datasets(2, next).await.unwrap();
        assert_eq!(page.iter().map(|r| r.id).collect::<Vec<_>>(), ids[2..4]);
        let (page, next) = store.list_datasets(2, next).await.unwrap();
        assert_eq!(page.iter().map(|r| r.id).collect::<Vec<_>>(), ids[4..]);
        assert_eq!(next, None);
        // An exactly full last page has no next cursor either.
        let (page, next) = store.list_datasets(5, None).await.unwrap();
        assert_eq!((page.len(), next), (5, None));
        let (page, _) = store.list_datasets(0, None).await.unwrap();
        assert_eq!(page[0].name, "d0");
    }

    #[tokio::test]
    async fn delete_refuses_while_used_unless_forced() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let unused = small_dataset(&store).await;
        // An evaluation of the dataset alone does not hold it: it goes with the dataset.
        finished_evaluation(&store, EvaluationSubject::Dataset(unused), "{}", "{}", None).await.unwrap();
        store.delete_dataset(unused, false, None).await.unwrap();
        assert!(matches!(store.get_dataset(unused).await, Err(StoreError::NotFound { .. })));
        assert_eq!(count(&store, "dataset_chunks").await, 0);
        assert_eq!(count(&store, "evaluations").await, 0);

        let used = small_dataset(&store).await;
        let other = small_dataset(&store).await;
        let (job, model) = trained_model(&store, used).await;
        finished_evaluation(&store, EvaluationSubject::Model(model.id), "{}", "{}", None).await.unwrap();
        let running = store.create_job(new_job(used)).await.unwrap();
        store.claim_job("w", LONG_LEASE, crate::test_support::MAX_ATTEMPTS).await.unwrap().unwrap();
        store
            .save_checkpoint(running.id, "w", &ope_core::Checkpoint { step: 1, weights: vec![1], state: "{}".into() })
            .await
            .unwrap();
        let (_, other_model) = trained_model(&store, other).await;
        finished_evaluation(&store, EvaluationSubject::Model(other_model.id), "{}", "{}", None).await.unwrap();

        assert!(matches!(store.delete_dataset(used, false, None).await, Err(StoreError::FailedPrecondition(_))));
        assert!(store.get_job(job).await.is_ok());
        store.delete_dataset(used, true, None).await.unwrap();
        assert!(matches!(store.get_dataset(used).await, Err(StoreError::NotFound { .. })));
        assert!(matches!(store.get_job(job).await, Err(StoreError::NotFound { .. })));
        assert!(matches!(store.get_model(model.id).await, Err(StoreError::NotFound { .. })));
        // Only the other dataset's job, model, weights and evaluation remain.
        for (table, n) in [("jobs", 1), ("models", 1), ("model_weights", 1), ("evaluations", 1), ("job_checkpoints", 0)]
        {
            assert_eq!(count(&store, table).await, n, "{table}");
        }
        assert!(store.load_dataset(other).await.is_ok());
        // The dead job's worker learns it is gone.
        assert!(matches!(store.heartbeat(running.id, "w", LONG_LEASE, None).await, Err(StoreError::NotFound { .. })));
    }

    #[tokio::test]
    async fn an_owner_restricted_delete_removes_nothing_of_anyone_else() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let d = sample_dataset(10, 2, 1, false);
        let stats = DatasetStats::compute(&d);
        let owned_by = |who: Option<&str>| NewDataset {
            name: "owned".into(),
            description: String::new(),
            metadata: BTreeMap::new(),
            dataset: &d,
            stats: &stats,
            created_by: who.map(String::from),
            request: None,
        };
        let not_owner = |r: Result<(), StoreError>| match r {
            Err(StoreError::NotOwner { entity, id, owner }) => (entity, id, owner),
            other => panic!("expected NotOwner, got {other:?}"),
        };

        // Someone else's dataset, and one uploaded without authentication.
        let bobs = store.insert_dataset(owned_by(Some("bob"))).await.unwrap().id;
        assert_eq!(
            not_owner(store.delete_dataset(bobs, false, Some("alice")).await),
            ("dataset", bobs.0, Some("bob".into()))
        );
        let anonymous = store.insert_dataset(owned_by(None)).await.unwrap().id;
        let (_, _, owner) = not_owner(store.delete_dataset(anonymous, true, Some("alice")).await);
        assert_eq!(owner, None);

        // Alice's dataset with Bob's evaluation on it, then Bob's job.
        let alices = store.insert_dataset(owned_by(Some("alice"))).await.unwrap().id;
        let evaluation = finished_evaluation(&store, EvaluationSubject::Dataset(alices), "{}", "{}", Some("bob")).await;
        let evaluation = evaluation.unwrap().id;
        assert_eq!(
            not_owner(store.delete_dataset(alices, false, Some("alice")).await),
            ("evaluation", evaluation.0, Some("bob".into()))
        );
        let job = store.create_job(NewJob { created_by: Some("bob".into()), ..new_job(alices) }).await.unwrap();
        assert_eq!(
            not_owner(store.delete_dataset(alices, true, Some("alice")).await),
            ("job", job.id.0, Some("bob".into()))
        );
        for (table, n) in [("datasets", 3), ("evaluations", 1), ("jobs", 1)] {
            assert_eq!(count(&store, table).await, n, "{table}: nothing was deleted");
        }

        // Alice's own work alone goes with an owner-restricted delete; an admin's has no owner.
        let hers = store.insert_dataset(owned_by(Some("alice"))).await.unwrap().id;
        finished_evaluation(&store, EvaluationSubject::Dataset(hers), "{}", "{}", Some("alice")).await.unwrap();
        store.create_job(NewJob { created_by: Some("alice".into()), ..new_job(hers) }).await.unwrap();
        store.delete_dataset(hers, true, Some("alice")).await.unwrap();
        assert!(matches!(store.get_dataset(hers).await, Err(StoreError::NotFound { .. })));
        store.delete_dataset(alices, true, None).await.unwrap();
        assert_eq!((count(&store, "evaluations").await, count(&store, "jobs").await), (0, 0));
    }
}
