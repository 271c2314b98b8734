use crate::JobId;

/// Everything that can go wrong in the store. The server maps each variant to one gRPC code.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StoreError {
    /// No row of that entity has that id.
    #[error("{entity} {id} not found")]
    NotFound {
        /// What was looked up: `"dataset"`, `"job"`, `"model"` or `"evaluation"`.
        entity: &'static str,
        /// The id that was looked up.
        id: i64,
    },
    /// The request is valid but the stored state does not allow it, e.g. deleting a dataset that
    /// jobs still use, or cancelling a finished job.
    #[error("failed precondition: {0}")]
    FailedPrecondition(String),
    /// The input cannot be stored as given, e.g. columns whose lengths disagree with the dataset's
    /// dimensions, or non-finite statistics.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// The caller may change only its own rows, and this one was created by someone else (or,
    /// `owner` `None`, without authentication).
    #[error("{entity} {id} was created by {}", owner.as_deref().map_or("no principal (without authentication)".to_string(), |o| format!("principal {o:?}")))]
    NotOwner {
        /// `"dataset"`, `"job"` or `"evaluation"`.
        entity: &'static str,
        /// Its id.
        id: i64,
        /// Who created it.
        owner: Option<String>,
    },
    /// The worker no longer owns the job: another worker claimed it after its lease expired, or
    /// the job is no longer running.
    #[error("lease on job {job_id} lost")]
    LeaseLost {
        /// The job whose lease was lost.
        job_id: JobId,
    },
    /// The worker no longer owns the evaluation shard: its lease expired and another worker
    /// claimed it, or the evaluation ended.
    #[error("shard {index} of evaluation {evaluation_id} lost")]
    ShardLost {
        /// The evaluation.
        evaluation_id: crate::EvaluationId,
        /// The shard's index.
        index: u32,
    },
    /// A create request reused a `request_id` of the same principal with a different body.
    #[error(
        "request_id {request_id:?} was already used for a different request, which created {entity} {id}; \
         a retry must repeat the request exactly, and a new request needs a new request_id"
    )]
    RequestIdReused {
        /// `"dataset"`, `"job"` or `"evaluation"`.
        entity: &'static str,
        /// What the first request created.
        id: i64,
        /// The reused id.
        request_id: String,
    },
    /// Stored data does not decode, e.g. a blob of the wrong length.
    #[error("corrupt store: {0}")]
    Corrupt(String),
    /// The database failed.
    #[error("database error: {0}")]
    Database(#[from] sqlx::Error),
    /// Applying the migrations failed.
    #[error("migration failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
}

/// SQLite's primary result codes for "another connection holds the lock"; extended codes
/// (such as `SQLITE_BUSY_SNAPSHOT`) carry them in their low byte.
const SQLITE_BUSY: i64 = 5;
const SQLITE_LOCKED: i64 = 6;

/// Postgres SQLSTATEs of contention that passes: a lock not granted within `lock_timeout`, a
/// deadlock or serialisation failure (the transaction was rolled back and may be retried), too
/// many connections, a server starting up or shutting down.
const POSTGRES_TRANSIENT: [&str; 6] = ["55P03", "40P01", "40001", "53300", "57P01", "57P03"];

impl StoreError {
    /// Whether the failure is contention that goes away on its own: the database was busy or
    /// locked by another writer beyond the busy timeout (Postgres: `lock_timeout`, or a deadlock
    /// it broke), or no pooled connection came free in time (or the pool is closing). Retrying
    /// later can succeed; for every other error it cannot.
    pub fn is_transient(&self) -> bool {
        match self {
            StoreError::Database(sqlx::Error::PoolTimedOut | sqlx::Error::PoolClosed) => true,
            StoreError::Database(sqlx::Error::Database(e)) => {
                if let Some(postgres) = e.try_downcast_ref::<sqlx::postgres::PgDatabaseError>() {
                    POSTGRES_TRANSIENT.contains(&postgres.code())
                } else {
                    e.code()
                        .and_then(|code| code.parse::<i64>().ok())
                        .is_some_and(|code| matches!(code & 0xff, SQLITE_BUSY | SQLITE_LOCKED))
                }
            }
            _ => false,
        }
    }

    pub(crate) fn not_found(entity: &'static str, id: i64) -> Self {
        StoreError::NotFound { entity, id }
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use crate::{Store, StoreError, StoreOptions};

    #[tokio::test]
    async fn a_held_write_lock_is_transient_other_faults_are_not() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ope.db");
        let path = path.to_str().unwrap();
        let holder = Store::open(path, StoreOptions::default()).await.unwrap();
        let impatient =
            Store::open(path, StoreOptions { busy_timeout: Duration::ZERO, ..Default::default() }).await.unwrap();
        let held = holder.begin_write().await.unwrap();
        let Err(busy) = impatient.begin_write().await else { panic!("the write lock is held") };
        assert!(busy.is_transient(), "{busy}");
        // An explicit rollback: a dropped transaction is rolled back only when its connection
        // next returns to the pool, which may be after the next line.
        held.rollback().await.unwrap();
        assert!(impatient.begin_write().await.is_ok(), "free again");

        let syntax = StoreError::from(sqlx::query("SELEC 1").execute(&impatient.pool).await.unwrap_err());
        assert!(!syntax.is_transient(), "{syntax}");
        assert!(StoreError::Database(sqlx::Error::PoolTimedOut).is_transient());
        assert!(!StoreError::Corrupt("blob".into()).is_transient());
    }

    /// On Postgres the write lock is an advisory lock; a writer that waited longer than the busy
    /// timeout (`lock_timeout`) for it fails transiently, and a Postgres error code whose digits
    /// end like SQLite's busy code (42501, insufficient privilege) is not taken for one.
    #[tokio::test]
    async fn on_postgres_a_held_write_lock_is_transient_too() {
        let Some(database) = ope_testing::fresh_postgres_database().await else {
            eprintln!("{} is not set: the Postgres case is not run", ope_testing::POSTGRES_VARIABLE);
            return;
        };
        let holder = Store::open(&database, StoreOptions::default()).await.unwrap();
        let impatient =
            Store::open(&database, StoreOptions { busy_timeout: Duration::from_millis(50), ..Default::default() })
                .await
                .unwrap();
        let held = holder.begin_write().await.unwrap();
        let Err(busy) = impatient.begin_write().await else { panic!("the write lock is held") };
        assert!(busy.is_transient(), "{busy}");
        held.rollback().await.unwrap();
        assert!(impatient.begin_write().await.is_ok(), "free again");

        let denied = StoreError::from(
            sqlx::query("DO $$ BEGIN RAISE EXCEPTION 'denied' USING ERRCODE = '42501'; END $$")
                .execute(&impatient.pool)
                .await
                .unwrap_err(),
        );
        let StoreError::Database(sqlx::Error::Database(e)) = &denied else { panic!("{denied:?}") };
        assert_eq!(e.code().as_deref(), Some("42501"));
        assert!(!denied.is_transient(), "{denied}");
    }
}
