use std::time::Duration;

use ope_core::Checkpoint;
use serde::{Deserialize, Serialize};
use sqlx::any::AnyRow;
use sqlx::{AssertSqlSafe, Row};

use crate::db::{duration_ms, flag, now_ms, paginate};
use crate::models::model_from_row;
use crate::{DatasetId, JobId, ModelId, ModelRecord, NewModel, RequestKey, Store, StoreError};

/// The progress of a job as stored with it (JSON) and shown by `WatchJob`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct JobProgress {
    /// Stage name reported by the trainer.
    pub stage: String,
    /// Steps done, over all stages.
    pub step: u64,
    /// Steps planned, over all stages.
    pub total_steps: u64,
    /// Recent training loss; `None` before the first step of this attempt. (An `Option`, not a
    /// NaN: JSON has no NaN, and a NaN stored as `null` made the whole record unreadable.)
    pub train_loss: Option<f64>,
    /// Latest validation loss.
    pub validation_loss: Option<f64>,
    /// Estimated seconds left, from the rate of this attempt.
    pub eta_seconds: f64,
    /// Why the latest checkpoint could not be saved, after retries; `None` once one is saved
    /// again. Training goes on, but a restart resumes from an older checkpoint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint_error: Option<String>,
}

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
    /// Every state, in the order of a job's life.
    pub const ALL: [JobState; 5] =
        [JobState::Queued, JobState::Running, JobState::Succeeded, JobState::Failed, JobState::Cancelled];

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
        JobState::ALL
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
    /// The principal that queues it; `None` without authentication.
    pub created_by: Option<String>,
    /// The client's key that makes a retried request return this job instead of a second one.
    pub request: Option<RequestKey>,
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
    /// The principal that queued it; `None` when it was queued without authentication.
    pub created_by: Option<String>,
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
         model_id, attempts, worker_id, lease_expires_at, CAST(cancel_requested AS INTEGER) AS cancel_requested, \
         created_at, updated_at, \
         created_by"
    };
}

fn job_from_row(row: &AnyRow) -> Result<JobRecord, StoreError> {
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
        cancel_requested: flag(row, "cancel_requested")?,
        worker_id: row.try_get("worker_id")?,
        lease_expires_at: row.try_get("lease_expires_at")?,
        created_by: row.try_get("created_by")?,
    })
}

impl Store {
    /// Queues a job; [`StoreError::NotFound`] if the dataset does not exist. With a
    /// [`RequestKey`] that this principal already used, nothing is queued: the same request gets
    /// the job it queued then, another request [`StoreError::RequestIdReused`].
    pub async fn create_job(&self, new: NewJob) -> Result<JobRecord, StoreError> {
        let _timed = self.timed("create_job");
        let now = now_ms();
        // The write lock makes the look-up of the request id and the insert one step.
        let mut tx = self.begin_write().await?;
        if let Some(key) = &new.request {
            let earlier = sqlx::query(concat!(
                "SELECT request_digest, ",
                job_columns!(),
                " FROM jobs WHERE request_id = $1 AND COALESCE(created_by, '') = COALESCE($2, '')"
            ))
            .bind(&key.request_id)
            .bind(&new.created_by)
            .fetch_optional(&mut *tx)
            .await?;
            if let Some(row) = earlier {
                let job = job_from_row(&row)?;
                let digest: Option<String> = row.try_get("request_digest")?;
                if digest.as_deref() != Some(key.digest.as_str()) {
                    return Err(StoreError::RequestIdReused {
                        entity: "job",
                        id: job.id.0,
                        request_id: key.request_id.clone(),
                    });
                }
                return Ok(job);
            }
        }
        // Selecting from datasets makes the existence check and the insert one statement.
        let row = sqlx::query(concat!(
            "INSERT INTO jobs (dataset_id, name, kind, config_json, seed, validation_fraction, state, \
             created_at, updated_at, created_by, request_id, request_digest) \
             SELECT id, $1, $2, $3, $4, $5, 'queued', $6, $7, $8, $9, $10 FROM datasets WHERE id = $11 RETURNING ",
            job_columns!()
        ))
        .bind(&new.name)
        .bind(&new.kind)
        .bind(&new.config_json)
        .bind(new.seed as i64)
        .bind(new.validation_fraction)
        .bind(now)
        .bind(now)
        .bind(&new.created_by)
        .bind(new.request.as_ref().map(|k| &k.request_id))
        .bind(new.request.as_ref().map(|k| &k.digest))
        .bind(new.dataset_id.0)
        .fetch_optional(&mut *tx)
        .await?
        .ok_or_else(|| StoreError::not_found("dataset", new.dataset_id.0))?;
        let job = job_from_row(&row)?;
        tx.commit().await?;
        Ok(job)
    }

    /// Takes the oldest claimable job for `worker_id`: a queued one, or a running one whose
    /// worker let its lease expire. The job becomes `Running`, owned by `worker_id` until `lease`
    /// from now (extend it with [`Store::heartbeat`]), and its attempts grow by one. Safe against
    /// any number of claimers in any number of processes. An expired job whose cancellation was
    /// requested is marked cancelled rather than handed out, and one that was already claimed
    /// `max_attempts` times (each worker died or stopped before finishing it) is marked failed,
    /// with the reason as its error, so that a job that kills its workers ends.
    pub async fn claim_job(
        &self,
        worker_id: &str,
        lease: Duration,
        max_attempts: u32,
    ) -> Result<Option<JobRecord>, StoreError> {
        let _timed = self.timed("claim_job");
        let now = now_ms();
        // SQLite: the write lock taken at BEGIN makes the three updates one atomic step for other
        // claimers. Postgres: each statement locks the rows it picks and skips rows that another
        // claimer's transaction holds (FOR UPDATE SKIP LOCKED), so claimers on many machines never
        // take the same job and never wait for one another; writers that read a job before they
        // change it lock its row first (FOR UPDATE, see `complete_job`).
        let skip_locked = self.skip_locked("jobs");
        let mut tx = self.begin_row_locking().await?;
        sqlx::query(AssertSqlSafe(format!(
            "UPDATE jobs SET state = 'cancelled', lease_expires_at = NULL, updated_at = $1 \
             WHERE id IN (SELECT id FROM jobs WHERE state = 'running' AND cancel_requested \
                          AND lease_expires_at < $1{skip_locked})"
        )))
        .bind(now)
        .execute(&mut *tx)
        .await?;
        let given_up = sqlx::query(AssertSqlSafe(format!(
            "UPDATE jobs SET state = 'failed', lease_expires_at = NULL, updated_at = $1, \
             error = 'lease expired ' || attempts || ' times (last held by worker ' || COALESCE(worker_id, '?') || \
             '); given up after ' || $2 || ' attempts (--max-job-attempts)' \
             WHERE id IN (SELECT id FROM jobs WHERE state = 'running' AND lease_expires_at < $1 AND attempts >= $2\
                          {skip_locked})"
        )))
        .bind(now)
        .bind(i64::from(max_attempts))
        .execute(&mut *tx)
        .await?;
        if given_up.rows_affected() > 0 {
            tracing::warn!(jobs = given_up.rows_affected(), max_attempts, "failed jobs whose every attempt expired");
        }
        let row = sqlx::query(AssertSqlSafe(format!(
            "UPDATE jobs SET state = 'running', worker_id = $1, lease_expires_at = $2, attempts = attempts + 1, \
             updated_at = $3 \
             WHERE id = (SELECT id FROM jobs WHERE state = 'queued' OR (state = 'running' AND lease_expires_at < $3) \
                         ORDER BY id LIMIT 1{skip_locked}) \
             RETURNING {}",
            job_columns!()
        )))
        .bind(worker_id)
        .bind(now.saturating_add(duration_ms(lease)))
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
    /// so through [`HeartbeatOutcome::still_owner`]; nothing is written then. A lease that ran out
    /// but that no other worker has claimed yet is simply extended.
    pub async fn heartbeat(
        &self,
        job_id: JobId,
        worker_id: &str,
        lease: Duration,
        progress_json: Option<&str>,
    ) -> Result<HeartbeatOutcome, StoreError> {
        let _timed = self.timed("heartbeat");
        let now = now_ms();
        let cancel: Option<i64> = sqlx::query_scalar(
            "UPDATE jobs SET lease_expires_at = $1, progress_json = COALESCE($2, progress_json), updated_at = $3 \
             WHERE id = $4 AND worker_id = $5 AND state = 'running' RETURNING CAST(cancel_requested AS INTEGER)",
        )
        .bind(now.saturating_add(duration_ms(lease)))
        .bind(progress_json)
        .bind(now)
        .bind(job_id.0)
        .bind(worker_id)
        .fetch_optional(&self.pool)
        .await?;
        if let Some(cancel) = cancel {
            return Ok(HeartbeatOutcome { still_owner: true, cancel_requested: cancel != 0 });
        }
        let cancel_requested = self.cancel_requested(job_id).await?;
        Ok(HeartbeatOutcome { still_owner: false, cancel_requested })
    }

    /// Stores `checkpoint` as the job's latest, replacing any earlier one; fails with
    /// [`StoreError::LeaseLost`] unless `worker_id` owns the running job.
    pub async fn save_checkpoint(
        &self,
        job_id: JobId,
        worker_id: &str,
        checkpoint: &Checkpoint,
    ) -> Result<(), StoreError> {
        let _timed = self.timed("save_checkpoint");
        // The WHERE clause also resolves SQLite's INSERT … SELECT … ON CONFLICT parsing ambiguity.
        let done = sqlx::query(
            "INSERT INTO job_checkpoints (job_id, step, weights, state, created_at) \
             SELECT id, $1, $2, $3, $4 FROM jobs WHERE id = $5 AND worker_id = $6 AND state = 'running' \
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

    /// Whether cancellation of the job was requested: a read the worker makes often (about every
    /// second), between heartbeats, so that a cancel stops training promptly.
    pub async fn cancel_requested(&self, job_id: JobId) -> Result<bool, StoreError> {
        let _timed = self.timed("cancel_requested");
        let cancel: i64 = sqlx::query_scalar("SELECT CAST(cancel_requested AS INTEGER) FROM jobs WHERE id = $1")
            .bind(job_id.0)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| StoreError::not_found("job", job_id.0))?;
        Ok(cancel != 0)
    }

    /// The job's latest checkpoint, `None` if it has none.
    pub async fn latest_checkpoint(&self, job_id: JobId) -> Result<Option<Checkpoint>, StoreError> {
        let _timed = self.timed("latest_checkpoint");
        let row = sqlx::query(
            "SELECT c.step, c.weights, c.state FROM jobs j LEFT JOIN job_checkpoints c ON c.job_id = j.id \
             WHERE j.id = $1",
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
    /// never resumes. A cancellation requested meanwhile does not stop it: the model exists.
    ///
    /// A retry by the worker that completed the job (its answer was lost after the commit)
    /// returns the model stored then, whatever `model` holds: a job has one model, which the
    /// schema enforces too.
    pub async fn complete_job(
        &self,
        job_id: JobId,
        worker_id: &str,
        model: NewModel,
    ) -> Result<ModelRecord, StoreError> {
        let _timed = self.timed("complete_job");
        let now = now_ms();
        let mut tx = self.begin_write().await?;
        // FOR UPDATE on Postgres: a claim (which takes no write lock there) must not take the job
        // over between this check and the update below.
        let owned: Option<(i64, String, Option<i64>)> = sqlx::query_as(AssertSqlSafe(format!(
            "SELECT dataset_id, state, model_id FROM jobs WHERE id = $1 AND worker_id = $2 \
             AND state IN ('running', 'succeeded'){}",
            self.for_update()
        )))
        .bind(job_id.0)
        .bind(worker_id)
        .fetch_optional(&mut *tx)
        .await?;
        let dataset_id = match owned {
            Some((dataset_id, state, _)) if state == "running" => dataset_id,
            Some((_, _, Some(stored))) => {
                drop(tx);
                return self.get_model(ModelId(stored)).await;
            }
            // Not this worker's, or succeeded but its model deleted since.
            _ => {
                drop(tx);
                return Err(self.not_owner(job_id).await);
            }
        };
        let row = sqlx::query(
            "INSERT INTO models (job_id, dataset_id, name, kind, observation_dim, action_dim, config_json, \
             metrics_json, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9) \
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
        sqlx::query("INSERT INTO model_weights (model_id, data) VALUES ($1, $2)")
            .bind(record.id.0)
            .bind(&model.weights)
            .execute(&mut *tx)
            .await?;
        sqlx::query(
            "UPDATE jobs SET state = 'succeeded', model_id = $1, lease_expires_at = NULL, updated_at = $2 WHERE id = $3",
        )
        .bind(record.id.0)
        .bind(now)
        .bind(job_id.0)
        .execute(&mut *tx)
        .await?;
        sqlx::query("DELETE FROM job_checkpoints WHERE job_id = $1").bind(job_id.0).execute(&mut *tx).await?;
        tx.commit().await?;
        Ok(record)
    }

    /// Marks the job failed with `error`; [`StoreError::LeaseLost`] unless `worker_id` owns it.
    pub async fn fail_job(&self, job_id: JobId, worker_id: &str, error: &str) -> Result<JobRecord, StoreError> {
        let _timed = self.timed("fail_job");
        self.finish(job_id, worker_id, JobState::Failed, Some(error)).await
    }

    /// Marks the job cancelled, once its worker has stopped after seeing
    /// [`HeartbeatOutcome::cancel_requested`]; [`StoreError::LeaseLost`] unless `worker_id` owns it.
    pub async fn mark_cancelled(&self, job_id: JobId, worker_id: &str) -> Result<JobRecord, StoreError> {
        let _timed = self.timed("mark_cancelled");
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
            "UPDATE jobs SET state = $1, error = $2, lease_expires_at = NULL, updated_at = $3 \
             WHERE id = $4 AND worker_id = $5 AND state = 'running' RETURNING ",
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
    /// [`StoreError::FailedPrecondition`]. With `only_owner`, a job that principal did not queue
    /// is left alone: [`StoreError::NotOwner`].
    pub async fn cancel_job(&self, job_id: JobId, only_owner: Option<&str>) -> Result<JobRecord, StoreError> {
        let _timed = self.timed("cancel_job");
        // SET expressions read the row as it was, so both CASEs test the old state. The owner
        // test is in the same statement, so no other writer comes between check and change.
        let row = sqlx::query(concat!(
            "UPDATE jobs SET \
             state = CASE WHEN state = 'queued' THEN 'cancelled' ELSE state END, \
             cancel_requested = CASE WHEN state = 'running' THEN TRUE ELSE cancel_requested END, \
             updated_at = $1 \
             WHERE id = $2 AND state IN ('queued', 'running') AND ($3 IS NULL OR created_by IS NOT DISTINCT FROM $3) RETURNING ",
            job_columns!()
        ))
        .bind(now_ms())
        .bind(job_id.0)
        .bind(only_owner)
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(row) => job_from_row(&row),
            None => {
                let job = self.get_job(job_id).await?;
                match only_owner {
                    Some(principal) if job.created_by.as_deref() != Some(principal) => {
                        Err(StoreError::NotOwner { entity: "job", id: job_id.0, owner: job.created_by })
                    }
                    _ => Err(StoreError::FailedPrecondition(format!("job {job_id} is already {}", job.state))),
                }
            }
        }
    }

    /// A job by id.
    pub async fn get_job(&self, job_id: JobId) -> Result<JobRecord, StoreError> {
        let _timed = self.timed("get_job");
        let row = sqlx::query(concat!("SELECT ", job_columns!(), " FROM jobs WHERE id = $1"))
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
        let _timed = self.timed("list_jobs");
        let size = crate::db::page_size(page_size);
        let rows = sqlx::query(concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE id > $1 AND ($2 IS NULL OR dataset_id = $2) ORDER BY id LIMIT $3"
        ))
        .bind(after.map_or(0, |a| a.0))
        .bind(dataset.map(|d| d.0))
        .bind(size + 1)
        .fetch_all(&self.pool)
        .await?;
        let jobs = rows.iter().map(job_from_row).collect::<Result<Vec<_>, _>>()?;
        Ok(paginate(jobs, size, |j| j.id))
    }

    /// How many jobs are in each state, every state listed (zero included), in the order of
    /// [`JobState::ALL`].
    pub async fn job_counts(&self) -> Result<Vec<(JobState, u64)>, StoreError> {
        let _timed = self.timed("job_counts");
        let rows = sqlx::query("SELECT state, COUNT(*) AS n FROM jobs GROUP BY state").fetch_all(&self.pool).await?;
        let mut counts: Vec<(JobState, u64)> = JobState::ALL.iter().map(|&state| (state, 0)).collect();
        for row in &rows {
            let state = JobState::parse(&row.try_get::<String, _>("state")?)?;
            let n: i64 = row.try_get("n")?;
            if let Some(entry) = counts.iter_mut().find(|(s, _)| *s == state) {
                entry.1 = n.max(0) as u64;
            }
        }
        Ok(counts)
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

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    #[test]
    fn progress_without_a_loss_round_trips_and_old_records_read() {
        let p = JobProgress { stage: "dsm".into(), step: 10, total_steps: 20, ..Default::default() };
        let json = serde_json::to_string(&p).unwrap();
        assert_eq!(serde_json::from_str::<JobProgress>(&json).unwrap(), p);
        let old = r#"{"stage":"dynamics","step":5,"total_steps":9,"train_loss":0.5,"validation_loss":null,"eta_seconds":1.0}"#;
        assert_eq!(serde_json::from_str::<JobProgress>(old).unwrap().train_loss, Some(0.5));
    }

    use super::*;
    use crate::test_support::{count, new_job, new_model, small_dataset, temp_store, LONG_LEASE, MAX_ATTEMPTS};
    use crate::StoreOptions;

    const SHORT_LEASE: Duration = Duration::from_millis(100);
    /// Long enough past SHORT_LEASE for the millisecond clock to have moved beyond it.
    const PAST_SHORT_LEASE: Duration = Duration::from_millis(250);

    fn checkpoint(step: u64) -> Checkpoint {
        Checkpoint { step, weights: vec![step as u8; 16], state: format!(r#"{{"step":{step}}}"#) }
    }

    #[derive(Default)]
    struct Recorded(std::sync::Mutex<Vec<&'static str>>);

    impl crate::StoreObserver for Recorded {
        fn observe(&self, operation: &'static str, _elapsed: Duration) {
            self.0.lock().unwrap().push(operation);
        }
    }

    #[tokio::test]
    async fn job_counts_list_every_state_and_an_observer_hears_each_operation() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let recorded = std::sync::Arc::new(Recorded::default());
        let store = store.with_observer(recorded.clone());
        let zero: Vec<(JobState, u64)> = JobState::ALL.iter().map(|&s| (s, 0)).collect();
        assert_eq!(store.job_counts().await.unwrap(), zero);
        let dataset = small_dataset(&store).await;
        let first = store.create_job(new_job(dataset)).await.unwrap();
        store.create_job(new_job(dataset)).await.unwrap();
        store.create_job(new_job(dataset)).await.unwrap();
        store.claim_job("a", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
        store.complete_job(first.id, "a", new_model(b"w")).await.unwrap();
        store.claim_job("a", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
        let counts = store.job_counts().await.unwrap();
        use JobState::*;
        assert_eq!(counts, vec![(Queued, 1), (Running, 1), (Succeeded, 1), (Failed, 0), (Cancelled, 0)]);
        let heard = recorded.0.lock().unwrap().clone();
        for operation in ["job_counts", "insert_dataset", "create_job", "claim_job", "complete_job"] {
            assert!(heard.contains(&operation), "{operation} not observed in {heard:?}");
        }
        assert_eq!(heard.iter().filter(|&&o| o == "create_job").count(), 3);
    }

    #[tokio::test]
    async fn create_job_needs_the_dataset() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let err = store.create_job(new_job(DatasetId(9))).await.unwrap_err();
        assert!(matches!(err, StoreError::NotFound { entity: "dataset", id: 9 }));
        let dataset = small_dataset(&store).await;
        let job = store.create_job(new_job(dataset)).await.unwrap();
        assert_eq!(
            (job.state, job.attempts, job.seed, job.cancel_requested),
            (JobState::Queued, 0, u64::MAX - 1, false)
        );
        assert_eq!(job.created_at, job.updated_at);
        assert_eq!(store.get_job(job.id).await.unwrap(), job);
    }

    #[tokio::test]
    async fn claims_take_the_oldest_queued_job_once() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let first = store.create_job(new_job(dataset)).await.unwrap();
        let second = store.create_job(new_job(dataset)).await.unwrap();
        let a = store.claim_job("a", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
        assert_eq!((a.id, a.state, a.attempts), (first.id, JobState::Running, 1));
        assert_eq!(a.worker_id.as_deref(), Some("a"));
        assert!(a.lease_expires_at.unwrap() >= a.updated_at + 600_000);
        let b = store.claim_job("b", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
        assert_eq!(b.id, second.id);
        assert!(store.claim_job("c", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().is_none());
    }

    #[tokio::test]
    async fn expired_lease_is_reclaimed_and_the_old_worker_is_shut_out() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let job = store.create_job(new_job(dataset)).await.unwrap();
        store.claim_job("a", SHORT_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
        store.save_checkpoint(job.id, "a", &checkpoint(5)).await.unwrap();
        // Within the lease nobody else gets it.
        assert!(store.claim_job("b", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().is_none());
        tokio::time::sleep(PAST_SHORT_LEASE).await;

        let b = store.claim_job("b", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
        assert_eq!((b.id, b.attempts, b.worker_id.as_deref()), (job.id, 2, Some("b")));
        // The new owner resumes from the dead worker's checkpoint.
        assert_eq!(store.latest_checkpoint(job.id).await.unwrap(), Some(checkpoint(5)));

        let beat = store.heartbeat(job.id, "a", LONG_LEASE, Some(r#"{"step":9}"#)).await.unwrap();
        assert_eq!(beat, HeartbeatOutcome { still_owner: false, cancel_requested: false });
        assert_eq!(store.get_job(job.id).await.unwrap().progress_json, None);
        let lost = |r: Result<(), StoreError>| matches!(r, Err(StoreError::LeaseLost { job_id }) if job_id == job.id);
        assert!(lost(store.save_checkpoint(job.id, "a", &checkpoint(6)).await));
        assert!(lost(store.complete_job(job.id, "a", new_model(b"a")).await.map(drop)));
        assert!(lost(store.fail_job(job.id, "a", "late").await.map(drop)));
        assert!(lost(store.mark_cancelled(job.id, "a").await.map(drop)));
        assert_eq!(count(&store, "models").await, 0);
        assert_eq!(store.latest_checkpoint(job.id).await.unwrap(), Some(checkpoint(5)));

        assert!(store.heartbeat(job.id, "b", LONG_LEASE, None).await.unwrap().still_owner);
        let model = store.complete_job(job.id, "b", new_model(b"trained")).await.unwrap();
        assert_eq!((model.job_id, model.dataset_id, model.observation_dim), (job.id, dataset, 2));
        let done = store.get_job(job.id).await.unwrap();
        assert_eq!((done.state, done.model_id, done.lease_expires_at), (JobState::Succeeded, Some(model.id), None));
        assert_eq!(store.get_model(model.id).await.unwrap(), model);
        assert_eq!(store.load_model_weights(model.id).await.unwrap(), b"trained");
        assert_eq!(store.latest_checkpoint(job.id).await.unwrap(), None);
        // The dead worker still cannot complete it.
        assert!(lost(store.complete_job(job.id, "a", new_model(b"a")).await.map(drop)));
    }

    #[tokio::test]
    async fn a_retried_completion_returns_the_stored_model_and_stores_no_second() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let job = store.create_job(new_job(dataset)).await.unwrap();
        store.claim_job("a", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
        let model = store.complete_job(job.id, "a", new_model(b"trained")).await.unwrap();
        // The same worker again, as after an answer lost past the commit: the model stored then.
        assert_eq!(store.complete_job(job.id, "a", new_model(b"again")).await.unwrap(), model);
        assert_eq!(store.complete_job(job.id, "a", new_model(b"trained")).await.unwrap(), model);
        assert_eq!(count(&store, "models").await, 1);
        assert_eq!(store.load_model_weights(model.id).await.unwrap(), b"trained");
        let done = store.get_job(job.id).await.unwrap();
        assert_eq!((done.state, done.model_id), (JobState::Succeeded, Some(model.id)));
        // Any other worker has no lease on it.
        let other = store.complete_job(job.id, "b", new_model(b"b")).await;
        assert!(matches!(other, Err(StoreError::LeaseLost { job_id }) if job_id == job.id), "{other:?}");
        // And the schema refuses a second model of the job whatever the code does.
        let second = sqlx::query(
            "INSERT INTO models (job_id, dataset_id, name, kind, observation_dim, action_dim, config_json, \
             metrics_json, created_at) SELECT job_id, dataset_id, name, kind, observation_dim, action_dim, \
             config_json, metrics_json, created_at FROM models WHERE id = $1",
        )
        .bind(model.id.0)
        .execute(&store.pool)
        .await
        .unwrap_err();
        let violation = second.as_database_error().expect("a database error");
        assert!(violation.is_unique_violation() && violation.message().contains("models"), "{second}");
        // A failed or cancelled job is not completed by a retry either.
        let failed = store.create_job(new_job(dataset)).await.unwrap();
        store.claim_job("a", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
        store.fail_job(failed.id, "a", "diverged").await.unwrap();
        let late = store.complete_job(failed.id, "a", new_model(b"late")).await;
        assert!(matches!(late, Err(StoreError::LeaseLost { .. })), "{late:?}");
        assert_eq!(count(&store, "models").await, 1);
    }

    #[tokio::test]
    async fn a_job_whose_lease_expired_max_attempts_times_fails_with_the_reason() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let job = store.create_job(new_job(dataset)).await.unwrap();
        // Two workers die in turn: the job is claimed again each time, up to the limit.
        for (attempt, worker) in [(1, "first"), (2, "second")] {
            let claimed = store.claim_job(worker, SHORT_LEASE, 2).await.unwrap().expect("claimable");
            assert_eq!((claimed.id, claimed.attempts), (job.id, attempt));
            tokio::time::sleep(PAST_SHORT_LEASE).await;
        }
        // The second expiry used up the two attempts: failed, not handed out a third time.
        assert!(store.claim_job("third", LONG_LEASE, 2).await.unwrap().is_none());
        let failed = store.get_job(job.id).await.unwrap();
        assert_eq!((failed.state, failed.attempts, failed.lease_expires_at), (JobState::Failed, 2, None));
        let error = failed.error.unwrap();
        assert!(error.starts_with("lease expired 2 times (last held by worker second)"), "{error}");
        assert!(error.contains("--max-job-attempts"), "{error}");
        // The dead worker cannot revive it.
        assert!(matches!(store.heartbeat(job.id, "second", LONG_LEASE, None).await, Ok(b) if !b.still_owner));

        // A live lease is never given up, however many attempts it took.
        let live = store.create_job(new_job(dataset)).await.unwrap();
        store.claim_job("a", LONG_LEASE, 1).await.unwrap().unwrap();
        assert!(store.claim_job("b", LONG_LEASE, 1).await.unwrap().is_none());
        assert_eq!(store.get_job(live.id).await.unwrap().state, JobState::Running);
    }

    #[tokio::test]
    async fn a_request_id_returns_the_first_job_and_refuses_another_body() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let key = |digest: &str| Some(RequestKey { request_id: "r-1".into(), digest: digest.into() });
        let keyed = |who: Option<&str>, digest: &str| NewJob {
            created_by: who.map(str::to_string),
            request: key(digest),
            ..new_job(dataset)
        };
        let first = store.create_job(keyed(Some("ann"), "d1")).await.unwrap();
        let retry = store.create_job(keyed(Some("ann"), "d1")).await.unwrap();
        assert_eq!(retry, first);
        assert_eq!(count(&store, "jobs").await, 1);
        match store.create_job(keyed(Some("ann"), "d2")).await {
            Err(StoreError::RequestIdReused { entity: "job", id, request_id }) => {
                assert_eq!((id, request_id.as_str()), (first.id.0, "r-1"))
            }
            other => panic!("expected RequestIdReused, got {other:?}"),
        }
        // The id is the principal's own: another principal, or none, gets a job of its own.
        let bobs = store.create_job(keyed(Some("bob"), "d2")).await.unwrap();
        let anonymous = store.create_job(keyed(None, "d1")).await.unwrap();
        assert_eq!(store.create_job(keyed(None, "d1")).await.unwrap(), anonymous);
        assert!(bobs.id != first.id && anonymous.id != first.id && anonymous.id != bobs.id);
        // Without a key every request queues a job.
        store.create_job(new_job(dataset)).await.unwrap();
        store.create_job(new_job(dataset)).await.unwrap();
        assert_eq!(count(&store, "jobs").await, 5);
    }

    #[tokio::test]
    async fn heartbeats_extend_the_lease_and_keep_progress() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let job = store.create_job(new_job(dataset)).await.unwrap();
        store.claim_job("a", SHORT_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
        let beat = store.heartbeat(job.id, "a", LONG_LEASE, Some(r#"{"step":1}"#)).await.unwrap();
        assert_eq!(beat, HeartbeatOutcome { still_owner: true, cancel_requested: false });
        tokio::time::sleep(PAST_SHORT_LEASE).await;
        assert!(store.claim_job("b", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().is_none());
        // No new progress keeps the last one.
        store.heartbeat(job.id, "a", LONG_LEASE, None).await.unwrap();
        assert_eq!(store.get_job(job.id).await.unwrap().progress_json.as_deref(), Some(r#"{"step":1}"#));
        assert!(matches!(store.heartbeat(JobId(99), "a", LONG_LEASE, None).await, Err(StoreError::NotFound { .. })));
    }

    #[tokio::test]
    async fn failing_records_the_error() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let job = store.create_job(new_job(dataset)).await.unwrap();
        assert!(matches!(store.fail_job(job.id, "a", "not claimed").await, Err(StoreError::LeaseLost { .. })));
        store.claim_job("a", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
        let failed = store.fail_job(job.id, "a", "diverged").await.unwrap();
        assert_eq!(
            (failed.state, failed.error.as_deref(), failed.lease_expires_at),
            (JobState::Failed, Some("diverged"), None)
        );
        assert!(store.claim_job("b", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().is_none());
        assert!(matches!(
            store.fail_job(JobId(99), "a", "x").await,
            Err(StoreError::NotFound { entity: "job", id: 99 })
        ));
    }

    #[tokio::test]
    async fn cancel_semantics() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;

        // Queued: cancelled at once and never claimed.
        let queued = store.create_job(new_job(dataset)).await.unwrap();
        let cancelled = store.cancel_job(queued.id, None).await.unwrap();
        assert_eq!((cancelled.state, cancelled.cancel_requested), (JobState::Cancelled, false));
        assert!(store.claim_job("a", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().is_none());
        assert!(matches!(store.cancel_job(queued.id, None).await, Err(StoreError::FailedPrecondition(_))));

        // Running: flagged; the worker hears of it, stops and marks it cancelled.
        let running = store.create_job(new_job(dataset)).await.unwrap();
        store.claim_job("a", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
        let flagged = store.cancel_job(running.id, None).await.unwrap();
        assert_eq!((flagged.state, flagged.cancel_requested), (JobState::Running, true));
        assert_eq!(store.cancel_job(running.id, None).await.unwrap().state, JobState::Running);
        let beat = store.heartbeat(running.id, "a", LONG_LEASE, None).await.unwrap();
        assert_eq!(beat, HeartbeatOutcome { still_owner: true, cancel_requested: true });
        assert!(matches!(store.mark_cancelled(running.id, "b").await, Err(StoreError::LeaseLost { .. })));
        assert_eq!(store.mark_cancelled(running.id, "a").await.unwrap().state, JobState::Cancelled);
        assert!(matches!(store.cancel_job(running.id, None).await, Err(StoreError::FailedPrecondition(_))));

        // Succeeded: refused.
        let done = store.create_job(new_job(dataset)).await.unwrap();
        store.claim_job("a", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
        store.complete_job(done.id, "a", new_model(b"w")).await.unwrap();
        assert!(matches!(store.cancel_job(done.id, None).await, Err(StoreError::FailedPrecondition(_))));
        assert!(matches!(store.cancel_job(JobId(99), None).await, Err(StoreError::NotFound { .. })));
    }

    #[tokio::test]
    async fn an_owner_restricted_cancel_leaves_other_principals_jobs_alone() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let bobs = store.create_job(NewJob { created_by: Some("bob".into()), ..new_job(dataset) }).await.unwrap();
        assert_eq!(bobs.created_by.as_deref(), Some("bob"));
        match store.cancel_job(bobs.id, Some("alice")).await {
            Err(StoreError::NotOwner { entity: "job", id, owner }) => {
                assert_eq!((id, owner), (bobs.id.0, Some("bob".into())))
            }
            other => panic!("expected NotOwner, got {other:?}"),
        }
        assert_eq!(store.get_job(bobs.id).await.unwrap().state, JobState::Queued);
        let anonymous = store.create_job(new_job(dataset)).await.unwrap();
        assert!(matches!(
            store.cancel_job(anonymous.id, Some("bob")).await,
            Err(StoreError::NotOwner { owner: None, .. })
        ));
        assert_eq!(store.cancel_job(bobs.id, Some("bob")).await.unwrap().state, JobState::Cancelled);
        // A finished job of one's own is still a failed precondition, not someone else's.
        assert!(matches!(store.cancel_job(bobs.id, Some("bob")).await, Err(StoreError::FailedPrecondition(_))));
        assert_eq!(store.cancel_job(anonymous.id, None).await.unwrap().state, JobState::Cancelled);
    }

    #[tokio::test]
    async fn a_dead_workers_cancelled_job_is_cancelled_not_reclaimed() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let job = store.create_job(new_job(dataset)).await.unwrap();
        store.claim_job("dead", SHORT_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
        store.cancel_job(job.id, None).await.unwrap();
        tokio::time::sleep(PAST_SHORT_LEASE).await;
        assert!(store.claim_job("b", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().is_none());
        assert_eq!(store.get_job(job.id).await.unwrap().state, JobState::Cancelled);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
    async fn concurrent_claimers_never_share_a_job() {
        let (dir, first) = temp_store(StoreOptions::default()).await;
        // A second pool on the same database stands in for a second process.
        let second = Store::open(dir.location(), StoreOptions::default()).await.unwrap();
        let dataset = small_dataset(&first).await;
        let mut created = BTreeSet::new();
        for _ in 0..40 {
            created.insert(first.create_job(new_job(dataset)).await.unwrap().id);
        }
        let mut claimers = Vec::new();
        for worker in 0..6 {
            let store = if worker % 2 == 0 { first.clone() } else { second.clone() };
            claimers.push(tokio::spawn(async move {
                let name = format!("worker-{worker}");
                let mut mine = Vec::new();
                while let Some(job) = store.claim_job(&name, LONG_LEASE, MAX_ATTEMPTS).await.unwrap() {
                    assert_eq!(job.worker_id.as_deref(), Some(name.as_str()));
                    mine.push(job.id);
                }
                mine
            }));
        }
        let mut claimed = Vec::new();
        for claimer in claimers {
            claimed.extend(claimer.await.unwrap());
        }
        let unique: BTreeSet<JobId> = claimed.iter().copied().collect();
        assert_eq!(unique.len(), claimed.len(), "a job was claimed twice");
        assert_eq!(unique, created);
        let (jobs, _) = first.list_jobs(100, None, None).await.unwrap();
        assert!(jobs.iter().all(|j| j.attempts == 1 && j.state == JobState::Running));
    }

    #[tokio::test]
    async fn checkpoints_keep_only_the_latest() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let dataset = small_dataset(&store).await;
        let job = store.create_job(new_job(dataset)).await.unwrap();
        assert_eq!(store.latest_checkpoint(job.id).await.unwrap(), None);
        assert!(matches!(store.save_checkpoint(job.id, "a", &checkpoint(1)).await, Err(StoreError::LeaseLost { .. })));
        store.claim_job("a", LONG_LEASE, MAX_ATTEMPTS).await.unwrap().unwrap();
        store.save_checkpoint(job.id, "a", &checkpoint(1)).await.unwrap();
        assert_eq!(store.latest_checkpoint(job.id).await.unwrap(), Some(checkpoint(1)));
        let big = Checkpoint { step: u64::MAX, weights: vec![7; 1 << 20], state: "{}".into() };
        store.save_checkpoint(job.id, "a", &big).await.unwrap();
        assert_eq!(store.latest_checkpoint(job.id).await.unwrap(), Some(big));
        assert_eq!(count(&store, "job_checkpoints").await, 1);
        assert!(matches!(store.latest_checkpoint(JobId(99)).await, Err(StoreError::NotFound { .. })));
        assert!(matches!(
            store.save_checkpoint(JobId(99), "a", &checkpoint(1)).await,
            Err(StoreError::NotFound { .. })
        ));
    }

    #[tokio::test]
    async fn list_jobs_filters_by_dataset_and_pages() {
        let (_dir, store) = temp_store(StoreOptions::default()).await;
        let a = small_dataset(&store).await;
        let b = small_dataset(&store).await;
        let mut of_a = Vec::new();
        for i in 0..5 {
            let job = store.create_job(new_job(if i % 2 == 0 { a } else { b })).await.unwrap();
            if i % 2 == 0 {
                of_a.push(job.id);
            }
        }
        let (page, next) = store.list_jobs(2, None, Some(a)).await.unwrap();
        assert_eq!(page.iter().map(|j| j.id).collect::<Vec<_>>(), of_a[..2]);
        let (page, next) = store.list_jobs(2, next, Some(a)).await.unwrap();
        assert_eq!((page.iter().map(|j| j.id).collect::<Vec<_>>(), next), (of_a[2..].to_vec(), None));
        let (all, next) = store.list_jobs(0, None, None).await.unwrap();
        assert_eq!((all.len(), next), (5, None));
    }
}
