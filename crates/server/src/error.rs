//! One place where domain errors become gRPC statuses.

use ope_core::{DatasetError, ModelError, PolicyError};
use ope_estimators::EvaluationError;
use ope_ingest::IngestError;
use ope_store::StoreError;
use tonic::{Code, Status};

/// Everything a handler can fail with; converted to a [`Status`] at the edge.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// The request is malformed; the message names the field.
    #[error("{0}")]
    InvalidArgument(String),
    /// The request is well-formed but the system is not in a state to run it.
    #[error("{0}")]
    FailedPrecondition(String),
    /// A configured limit was exceeded.
    #[error("{0}")]
    ResourceExhausted(String),
    /// Uploaded logged steps are invalid.
    #[error("invalid dataset: {0}")]
    Dataset(#[from] DatasetError),
    /// An uploaded MCAP file is invalid.
    #[error("invalid MCAP upload: {0}")]
    Ingest(#[from] IngestError),
    /// The storage layer failed or refused.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// A model could not be loaded or run.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// An inline policy is invalid or does not fit the model.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// An evaluation failed.
    #[error(transparent)]
    Evaluation(#[from] EvaluationError),
    /// The client went away or cancelled.
    #[error("{0}")]
    Cancelled(String),
    /// A background task died.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ApiError {
    /// Shorthand for an invalid field.
    pub fn invalid(field: &str, why: impl std::fmt::Display) -> Self {
        ApiError::InvalidArgument(format!("{field}: {why}"))
    }

    fn code(&self) -> Code {
        match self {
            ApiError::Dataset(DatasetError::TooLarge { .. }) => Code::ResourceExhausted,
            ApiError::InvalidArgument(_) | ApiError::Dataset(_) | ApiError::Policy(_) => Code::InvalidArgument,
            ApiError::FailedPrecondition(_) => Code::FailedPrecondition,
            ApiError::ResourceExhausted(_) => Code::ResourceExhausted,
            ApiError::Ingest(e) => ingest_code(e),
            ApiError::Store(e) => store_code(e),
            ApiError::Model(e) => model_code(e),
            ApiError::Evaluation(e) => evaluation_code(e),
            ApiError::Cancelled(_) => Code::Cancelled,
            ApiError::Internal(_) => Code::Internal,
        }
    }
}

fn ingest_code(e: &IngestError) -> Code {
    match e {
        IngestError::Dataset(DatasetError::TooLarge { .. }) => Code::ResourceExhausted,
        _ => Code::InvalidArgument,
    }
}

fn store_code(e: &StoreError) -> Code {
    match e {
        StoreError::NotFound { .. } => Code::NotFound,
        StoreError::FailedPrecondition(_) => Code::FailedPrecondition,
        StoreError::InvalidArgument(_) => Code::InvalidArgument,
        StoreError::LeaseLost { .. } => Code::Aborted,
        StoreError::Corrupt(_) => Code::DataLoss,
        _ => Code::Unavailable,
    }
}

fn model_code(e: &ModelError) -> Code {
    match e {
        ModelError::InvalidConfig(_) | ModelError::Shape(_) => Code::InvalidArgument,
        ModelError::Checkpoint(_) => Code::DataLoss,
        ModelError::Cancelled => Code::Cancelled,
        _ => Code::Internal,
    }
}

fn evaluation_code(e: &EvaluationError) -> Code {
    match e {
        EvaluationError::Cancelled => Code::Cancelled,
        EvaluationError::Model(m) => model_code(m),
        EvaluationError::Policy(PolicyError::Failed(_)) => Code::Aborted,
        _ => Code::InvalidArgument,
    }
}

impl From<ApiError> for Status {
    fn from(e: ApiError) -> Self {
        let code = e.code();
        if matches!(code, Code::Internal | Code::Unavailable | Code::DataLoss) {
            tracing::error!(error = %e, "request failed");
        }
        Status::new(code, e.to_string())
    }
}
