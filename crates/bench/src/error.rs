//! The one error type of the benchmark crate.

use std::path::PathBuf;

/// Why a benchmark step failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BenchError {
    /// A file or folder could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A JSON file did not parse or does not have the expected shape.
    #[error("{}: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The parse error.
        source: serde_json::Error,
    },
    /// A task folder is incomplete or inconsistent (missing truth, no targets, …).
    #[error("task {task}: {message}")]
    Task {
        /// The task folder's name.
        task: String,
        /// What is wrong.
        message: String,
    },
    /// A policy file describes no valid policy.
    #[error("{}: {source}", path.display())]
    Policy {
        /// The policy file.
        path: PathBuf,
        /// Why the policy is invalid.
        source: ope_core::PolicyError,
    },
    /// A call to the service failed, or a training job ended without a model.
    #[error(transparent)]
    Client(#[from] ope_client::ClientError),
    /// The in-process service could not be started or stopped cleanly.
    #[error("in-process service: {0}")]
    Service(#[from] ope_service::ServiceError),
    /// A model's metrics lack what the harness reads from them.
    #[error("model {model}: {message}")]
    Metrics {
        /// The model id.
        model: i64,
        /// What is missing or malformed.
        message: String,
    },
    /// An estimator name is not a model kind of the service, nor an importance-sampling estimator.
    #[error("unknown estimator {0:?} (gaussian, cdsb, KIND-ensembleK, pdwis, wis)")]
    UnknownEstimator(String),
    /// A `--cdsb-lr-schedule` that the service has no schedule for.
    #[error("unknown learning-rate schedule {0:?} (constant, cosine)")]
    UnknownLrSchedule(String),
    /// A set of estimates cannot be scored.
    #[error("scoring: {0}")]
    Score(String),
    /// A reference environment failed to generate data or ground truth.
    #[error("environment: {0}")]
    Env(#[from] ope_envs::EnvError),
    /// A dataset could not be encoded as MCAP.
    #[error("MCAP: {0}")]
    Ingest(#[from] ope_ingest::IngestError),
    /// A plot could not be drawn.
    #[error("plot {}: {message}", path.display())]
    Plot {
        /// The SVG file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
}

impl BenchError {
    pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> BenchError {
        let path = path.into();
        move |source| BenchError::Io { path, source }
    }

    pub(crate) fn json(path: impl Into<PathBuf>) -> impl FnOnce(serde_json::Error) -> BenchError {
        let path = path.into();
        move |source| BenchError::Json { path, source }
    }
}
