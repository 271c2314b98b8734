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
    /// The worker no longer owns the job: another worker claimed it after its lease expired, or
    /// the job is no longer running.
    #[error("lease on job {job_id} lost")]
    LeaseLost {
        /// The job whose lease was lost.
        job_id: JobId,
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

impl StoreError {
    pub(crate) fn not_found(entity: &'static str, id: i64) -> Self {
        StoreError::NotFound { entity, id }
    }
}
