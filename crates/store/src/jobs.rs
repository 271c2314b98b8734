use std::time::Duration;

use ope_core::Checkpoint;
use sqlx::sqlite::SqliteRow;
use sqlx::Row;

use crate::db::{duration_ms, now_ms, paginate};
use crate::models::model_from_row;
use crate::{DatasetId, JobId, ModelId, ModelRecord, NewModel, Store, StoreError};

/// Where a job is in its life. `Queued → Running → Succeeded | Failed | Cancelled`, and
/// `Queued → Cancelled`; a running job whose lease expired is claimed again (still `Running`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum JobState {
    /// Waiting for a worker.
    Queued,
    /// A worker holds its lease.
    Running,
    /// Finished with a model.
    Succeeded,
    /// Finished with an error.
    Failed,
    /// Cancelled before it finished.
    Cancelled,
}

impl JobState {
    /// The name stored in the database.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    /// Whether the job will never change state again.
    pub fn is_terminal(self) -> bool {
        matches!(self, JobState::Succeeded | JobState::Failed | JobState::Cancelled)
    }

    fn parse(s: &str) -> Result<JobState, StoreError> {
        [JobState::Queued, JobState::Running, JobState::Succeeded, JobState::Failed, JobState::Cancelled]
            .into_iter()
            .find(|state| state.as_str() == s)
            .ok_or_else(|| StoreError::Corrupt(format!("unknown job state {s:?}")))
    }
}

impl std::fmt::Display for JobState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A training job to queue.
#[derive(Debug, Clone)]
pub struct NewJob {
    /// The dataset to train on.
    pub dataset_id: DatasetId,
    /// Model kind, e.g. `"gaussian"` or `"cdsb"`.
    pub kind: String,
    /// Resolved hyperparameters (defaults filled in), JSON.
    pub config_json: String,
    /// Seed of the training run.
    pub seed: u64,
    /// Share of episodes held out for validation.
    pub validation_fraction: f64,
    /// Label of the resulting model.
    pub name: String,
}

/// A stored training job.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRecord {
    /// Id.
    pub id: JobId,
    /// The dataset it trains on.
    pub dataset_id: DatasetId,
    /// Model kind.
    pub kind: String,
    /// Current state.
    pub state: JobState,
    /// Latest progress report (JSON), if any.
    pub progress_json: Option<String>,
    /// Why the job failed, if it did.
    pub error: Option<String>,
    /// The trained model, once the job succeeded.
    pub model_id: Option<ModelId>,
    /// How many times a worker claimed the job.
    pub attempts: u32,
    /// When it was created, unix milliseconds.
    pub created_at: i64,
    /// When it last changed (state, progress or lease), unix milliseconds.
    pub updated_at: i64,
    /// Resolved hyperparameters, JSON.
    pub config_json: String,
    /// Seed of the training run.
    pub seed: u64,
    /// Share of episodes held out for validation.
    pub validation_fraction: f64,
    /// Label of the resulting model.
    pub name: String,
    /// Whether cancellation was asked for while it was running.
    pub cancel_requested: bool,
    /// The worker that claimed it last.
    pub worker_id: Option<String>,
    /// When the running worker's lease ends, unix milliseconds.
    pub lease_expires_at: Option<i64>,
}

/// What a worker learns from [`Store::heartbeat`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HeartbeatOutcome {
    /// Whether the worker still owns the job; when false it must stop and write nothing more.
    pub still_owner: bool,
    /// Whether the job should stop and be marked cancelled ([`Store::mark_cancelled`]).
    pub cancel_requested: bool,
}

// The column list of every query that returns a JobRecord (a macro so `concat!` can use it).
macro_rules! job_columns {
    () => {
        "id, dataset_id, name, kind, config_json, seed, validation_fraction, state, progress_json, error, \
         model_id, attempts, worker_id, lease_expires_at, cancel_requested, created_at, updated_at"
    };
}

fn job_from_row(row: &SqliteRow) -> Result<JobRecord, StoreError> {
    let state: String = row.try_get("state")?;
    let attempts: i64 = row.try_get("attempts")?;
    let seed: i64 = row.try_get("seed")?;
    Ok(JobRecord {
        id: JobId(row.try_get("id")?),
        dataset_id: DatasetId(row.try_get("dataset_id")?),
        kind: row.try_get("kind")?,
        state: JobState::parse(&state)?,
        progress_json: row.try_get("progress_json")?,
        error: row.try_get("error")?,
        model_id: row.try_get::<Option<i64>, _>("model_id")?.map(ModelId),
        attempts: u32::try_from(attempts).map_err(|_| StoreError::Corrupt(format!("job attempts is {attempts}")))?,
        created_at: row.try_get("created_at")?,
        updated_at: row.try_get("updated_at")?,
        config_json: row.try_get("config_json")?,
        // Stored as the BIGINT with the same bits.
        seed: seed as u64,
        validation_fraction: row.try_get("validation_fraction")?,
        name: row.try_get("name")?,
        cancel_requested: row.try_get("cancel_requested")?,
        worker_id: row.try_get("worker_id")?,
        lease_expires_at: row.try_get("lease_expires_at")?,
    })
}

impl Store {
    /// Queues a job; [`StoreError::NotFound`] if the dataset does not exist.
    pub async fn create_job(&self, new: NewJob) -> Result<JobRecord, StoreError> {
        let now = now_ms();
        // Selecting from datasets makes the existence check and the insert one statement.
        let row = sqlx::query(concat!(
            "INSERT INTO jobs (dataset_id, name, kind, config_json, seed, validation_fraction, state, \
             created_at, updated_at) \
             SELECT id, ?, ?, ?, ?, ?, 'queued', ?, ? FROM datasets WHERE id = ? RETURNING ",
            job_columns!()
        ))
        .bind(&new.name)
        .bind(&new.kind)
        .bind(&new.config_json)
        .bind(new.seed as i64)
        .bind(new.validation_fraction)
        .bind(now)
        .bind(now)
        .bind(new.dataset_id.0)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::not_found("dataset", new.dataset_id.0))?;
        job_from_row(&row)
    }

    /// Takes the oldest claimable job for `worker_id`: a queued one, or a running one whose
    /// worker let its lease expire. The job becomes `Running`, owned by `worker_id` until `lease`
    /// from now (extend it with [`Store::heartbeat`]), and its attempts grow by one. Safe against
    /// any number of claimers in any number of processes. An expired job whose cancellation was
    /// requested is marked cancelled rather than handed out.
    pub async fn claim_job(&self, worker_id: &str, lease: Duration) -> Result<Option<JobRecord>, StoreError> {
        let now = now_ms();
        // The write lock taken at BEGIN makes the two updates one atomic step for other claimers.
        let mut tx = self.begin_write().await?;
        sqlx::query(
            "UPDATE jobs SET state = 'cancelled', lease_expires_at = NULL, updated_at = ? \
             WHERE state = 'running' AND cancel_requested AND lease_expires_at < ?",
        )
        .bind(now)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        let row = sqlx::query(concat!(
            "UPDATE jobs SET state = 'running', worker_id = ?, lease_expires_at = ?, attempts = attempts + 1, \
             updated_at = ? \
             WHERE id = (SELECT id FROM jobs WHERE state = 'queued' OR (state = 'running' AND lease_expires_at < ?) \
                         ORDER BY id LIMIT 1) \
             RETURNING ",
            job_columns!()
        ))
        .bind(worker_id)
        .bind(now.saturating_add(duration_ms(lease)))
        .bind(now)
        .bind(now)
        .fetch_optional(&mut *tx)
        .await?;
        tx.commit().await?;
        let job = row.as_ref().map(job_from_row).transpose()?;
        if let Some(job) = &job {
            if job.attempts > 1 {
                tracing::info!(job_id = %job.id, worker_id, attempts = job.attempts, "reclaimed a job whose lease expired");
            }
        }
        Ok(job)
    }

    /// Extends `worker_id`'s lease on a running job to `lease` from now and, when given, stores
    /// `progress_json` as the job's latest progress. A worker that no longer owns the job learns
    /// so through [`HeartbeatOutcome::still_owner`]; nothing is written then.
    pub async fn heartbeat(
        &self,
        job_id: JobId,
        worker_id: &str,
        lease: Duration,
        progress_json: Option<&str>,
    ) -> Result<HeartbeatOutcome, StoreError> {
        let now = now_ms();
        let cancel: Option<bool> = sqlx::query_scalar(
            "UPDATE jobs SET lease_expires_at = ?, progress_json = COALESCE(?, progress_json), updated_at = ? \
             WHERE id = ? AND worker_id = ? AND state = 'running' RETURNING cancel_requested",
        )
        .bind(now.saturating_add(duration_ms(lease)))
        .bind(progress_json)
        .bind(now)
        .bind(job_id.0)
        .bind(worker_id)
        .fetch_optional(&self.pool)
        .await?;
        if let Some(cancel_requested) = cancel {
            return Ok(HeartbeatOutcome { still_owner: true, cancel_requested });
        }
        let cancel_requested: bool = sqlx::query_scalar("SELECT cancel_requested FROM jobs WHERE id = ?")
            .bind(job_id.0)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::not_found("job", job_id.0))?;
        Ok(HeartbeatOutcome { still_owner: false, cancel_requested })
    }

    /// Stores `checkpoint` as the job's latest, replacing any earlier one; fails with
    /// [`StoreError::LeaseLost`] unless `worker_id` owns the running job.
    pub async fn save_checkpoint(&self, job_id: JobId, worker_id: &str, checkpoint: &Checkpoint) -> Result<(), StoreError> {
        // The WHERE clause also resolves SQLite's INSERT … SELECT … ON CONFLICT parsing ambiguity.
        let done = sqlx::query(
            "INSERT INTO job_checkpoints (job_id, step, weights, state, created_at) \
             SELECT id, ?, ?, ?, ? FROM jobs WHERE id = ? AND worker_id = ? AND state = 'running' \
             ON CONFLICT (job_id) DO UPDATE SET step = excluded.step, weights = excluded.weights, \
             state = excluded.state, created_at = excluded.created_at",
        )
        .bind(checkpoint.step as i64)
        .bind(&checkpoint.weights)
        .bind(&checkpoint.state)
        .bind(now_ms())
        .bind(job_id.0)
        .bind(worker_id)
        .execute(&self.pool)
        .await?;
        if done.rows_affected() == 0 {
            return Err(self.not_owner(job_id).await);
        }
        Ok(())
    }

    /// The job's latest checkpoint, `None` if it has none.
    pub async fn latest_checkpoint(&self, job_id: JobId) -> Result<Option<Checkpoint>, StoreError> {
        let row = sqlx::query(
            "SELECT c.step, c.weights, c.state FROM jobs j LEFT JOIN job_checkpoints c ON c.job_id = j.id \
             WHERE j.id = ?",
        )
        .bind(job_id.0)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| StoreError::not_found("job", job_id.0))?;
        let Some(step) = row.try_get::<Option<i64>, _>("step")? else {
            return Ok(None);
        };
        Ok(Some(Checkpoint { step: step as u64, weights: row.try_get("weights")?, state: row.try_get("state")? }))
    }

    /// Stores the trained model and marks the job succeeded with it, in one transaction; fails
    /// with [`StoreError::LeaseLost`] (storing nothing) unless `worker_id` owns the running job.
    /// The model belongs to the job's dataset; the job's checkpoint is dropped, as a finished job
    /// never resumes.
    pub async fn complete_job(&self, job_id: JobId, worker_id: &str, model: NewModel) -> Result<ModelRecord, StoreError> {
        let now = now_ms();
        let mut tx = self.begin_write().await?;
        let dataset_id: Option<i64> =
            sqlx::query_scalar("SELECT dataset_id FROM jobs WHERE id = ? AND worker_id = ? AND state = 'running'")
                .bind(job_id.0)
                .bind(worker_id)
                .fetch_optional(&mut *tx)
                .await?;
        let Some(dataset_id) = dataset_id else {
            drop(tx);
            return Err(self.not_owner(job_id).await);
        };
        let row = sqlx::query(
            "INSERT INTO models (job_id, dataset_id, name, kind, observation_dim, action_dim, config_json, \
             metrics_json, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) \
             RETURNING id, job_id, dataset_id, name, kind, observation_dim, action_dim, config_json, metrics_json, \
             created_at",
        )
        .bind(job_id.0)
        .bind(dataset_id)
        .bind(&model.name)
        .bind(&model.kind)
        .bind(model.observation_dim as i64)
        .bind(model.action_dim as i64)
        .bind(&model.config_json)
        .bind(&model.metrics_json)
        .bind(now)
        .fetch_one(&mut *tx)
        .await?;
        let record = model_from_row(&row)?;
        sqlx::query("INSERT INTO model_weights (model_id, data) VALUES (?, ?)")
            .bind(record.id.0)
            .bind(&model.weights)
            .execute(&mut *tx)
            .await?;
        sqlx::query(
            "UPDATE jobs SET state = 'succeeded', model_id = ?, lease_expires_at = NULL, updated_at = ? WHERE id = ?",
        )
        .bind(record.id.0)
        .bind(now)
        .bind(job_id.0)
        .execute(&mut *tx)
        .await?;
        sqlx::query("DELETE FROM job_checkpoints WHERE job_id = ?").bind(job_id.0).execute(&mut *tx).await?;
        tx.commit().await?;
        Ok(record)
    }

    /// Marks the job failed with `error`; [`StoreError::LeaseLost`] unless `worker_id` owns it.
    pub async fn fail_job(&self, job_id: JobId, worker_id: &str, error: &str) -> Result<JobRecord, StoreError> {
        self.finish(job_id, worker_id, JobState::Failed, Some(error)).await
    }

    /// Marks the job cancelled, once its worker has stopped after seeing
    /// [`HeartbeatOutcome::cancel_requested`]; [`StoreError::LeaseLost`] unless `worker_id` owns it.
    pub async fn mark_cancelled(&self, job_id: JobId, worker_id: &str) -> Result<JobRecord, StoreError> {
        self.finish(job_id, worker_id, JobState::Cancelled, None).await
    }

    async fn finish(
        &self,
        job_id: JobId,
        worker_id: &str,
        state: JobState,
        error: Option<&str>,
    ) -> Result<JobRecord, StoreError> {
        let row = sqlx::query(concat!(
            "UPDATE jobs SET state = ?, error = ?, lease_expires_at = NULL, updated_at = ? \
             WHERE id = ? AND worker_id = ? AND state = 'running' RETURNING ",
            job_columns!()
        ))
        .bind(state.as_str())
        .bind(error)
        .bind(now_ms())
        .bind(job_id.0)
        .bind(worker_id)
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(row) => job_from_row(&row),
            None => Err(self.not_owner(job_id).await),
        }
    }

    /// Cancels a job: a queued job is cancelled at once; a running one gets `cancel_requested`,
    /// and its worker stops and calls [`Store::mark_cancelled`] (or, if the worker died, the next
    /// claim after its lease expired cancels it). A finished job gives
    /// [`StoreError::FailedPrecondition`].
    pub async fn cancel_job(&self, job_id: JobId) -> Result<JobRecord, StoreError> {
        // SET expressions read the row as it was, so both CASEs test the old state.
        let row = sqlx::query(concat!(
            "UPDATE jobs SET \
             state = CASE WHEN state = 'queued' THEN 'cancelled' ELSE state END, \
             cancel_requested = CASE WHEN state = 'running' THEN TRUE ELSE cancel_requested END, \
             updated_at = ? \
             WHERE id = ? AND state IN ('queued', 'running') RETURNING ",
            job_columns!()
        ))
        .bind(now_ms())
        .bind(job_id.0)
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(row) => job_from_row(&row),
            None => {
                let job = self.get_job(job_id).await?;
                Err(StoreError::FailedPrecondition(format!("job {job_id} is already {}", job.state)))
            }
        }
    }

    /// A job by id.
    pub async fn get_job(&self, job_id: JobId) -> Result<JobRecord, StoreError> {
        let row = sqlx::query(concat!("SELECT ", job_columns!(), " FROM jobs WHERE id = ?"))
            .bind(job_id.0)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::not_found("job", job_id.0))?;
        job_from_row(&row)
    }

    /// One page of jobs in id order after `after`, optionally only those of `dataset`, and the
    /// cursor of the next page (`None` on the last page).
    pub async fn list_jobs(
        &self,
        page_size: u32,
        after: Option<JobId>,
        dataset: Option<DatasetId>,
    ) -> Result<(Vec<JobRecord>, Option<JobId>), StoreError> {
        let size = crate::db::page_size(page_size);
        let rows = sqlx::query(concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE id > ?1 AND (?2 IS NULL OR dataset_id = ?2) ORDER BY id LIMIT ?3"
        ))
        .bind(after.map_or(0, |a| a.0))
        .bind(dataset.map(|d| d.0))
        .bind(size + 1)
        .fetch_all(&self.pool)
        .await?;
        let jobs = rows.iter().map(job_from_row).collect::<Result<Vec<_>, _>>()?;
        Ok(paginate(jobs, size, |j| j.id))
    }

    /// The error for a job `worker_id` tried to write to but does not own: NotFound if the job is
    /// gone, LeaseLost otherwise.
    async fn not_owner(&self, job_id: JobId) -> StoreError {
        match self.get_job(job_id).await {
            Ok(_) => StoreError::LeaseLost { job_id },
            Err(e) => e,
        }
    }
}
