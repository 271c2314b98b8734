//! One place where domain errors become gRPC statuses.
//!
//! What the request got wrong is answered with its code and a message that says what and where.
//! What the service got wrong (store faults, models that fail to load or run) is `INTERNAL`, and
//! contention that passes (a busy or locked database, no free connection) is `UNAVAILABLE`, so
//! that clients retry only what can succeed. Those two answer with a generic message and a
//! reference; the full error is logged under the same reference, since database and internal error
//! text is not for clients.

use ope_core::{DatasetError, ModelError, PolicyError};
use ope_estimators::EvaluationError;
use ope_ingest::IngestError;
use ope_store::StoreError;
use tonic::{metadata::MetadataMap, Code, Status};

/// How long a client refused by a full evaluation queue is told to wait (the `retry-after`
/// metadata, in seconds): about the time a short evaluation takes to free a slot.
pub const RETRY_AFTER: std::time::Duration = std::time::Duration::from_secs(5);

/// Everything a handler can fail with; converted to a [`Status`] at the edge.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// The request is malformed; the message names the field.
    #[error("{0}")]
    InvalidArgument(String),
    /// The request is well-formed but the system is not in a state to run it.
    #[error("{0}")]
    FailedPrecondition(String),
    /// An upload's payload grew past the configured limit.
    #[error(
        "the upload reached {received} bytes at message {index}, past the limit of {limit} bytes (--max-upload-mib)"
    )]
    UploadTooLarge {
        /// Which message of the stream (0 the header).
        index: usize,
        /// Payload bytes received up to and including that message.
        received: usize,
        /// The configured limit, in bytes.
        limit: usize,
    },
    /// An uploaded dataset grew past a configured bound; `flag` names the server's setting.
    #[error("{source} ({flag})")]
    DatasetLimit {
        /// The flag that sets the bound.
        flag: &'static str,
        /// Which bound, and where the dataset reached it.
        source: DatasetError,
    },
    /// An uploaded file holds more than a configured bound allows; `flag` names the setting.
    #[error("{source} ({flag})")]
    IngestLimit {
        /// The flag that sets the bound.
        flag: &'static str,
        /// Which bound.
        source: IngestError,
    },
    /// Every compute slot is busy and the queue of evaluations waiting for one is full.
    #[error(
        "all {running} evaluation slots are busy and {waiting} evaluations already wait for one \
         (--max-concurrent-evaluations, --max-queued-evaluations); retry in {} s",
        RETRY_AFTER.as_secs()
    )]
    QueueFull {
        /// Evaluations that run at once.
        running: usize,
        /// Evaluations that may wait.
        waiting: usize,
    },
    /// Uploaded logged steps are invalid.
    #[error("invalid dataset: {0}")]
    Dataset(DatasetError),
    /// An uploaded MCAP file is invalid.
    #[error("invalid MCAP upload: {0}")]
    Ingest(IngestError),
    /// The storage layer failed or refused.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// A model configuration is invalid (the hyperparameters of a training job, the only one a
    /// request supplies), or a model failed.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A stored model could not be loaded: whatever the cause, the service's fault.
    #[error("model {model} could not be loaded: {source}")]
    StoredModel {
        /// The model id.
        model: i64,
        /// Why loading failed.
        source: ModelError,
    },
    /// An inline policy is invalid or does not fit the model.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// An evaluation failed.
    #[error(transparent)]
    Evaluation(#[from] EvaluationError),
    /// The client went away or cancelled.
    #[error("{0}")]
    Cancelled(String),
    /// An upload could not be held in the spill folder (`--spill-dir`).
    #[error(
        "the upload could not be held on the server's disk: could not {what} in the spill folder {folder}: {source}"
    )]
    Spill {
        /// The folder.
        folder: String,
        /// What failed: create a file, write, map.
        what: String,
        /// Why.
        source: std::io::Error,
    },
    /// A message of a client stream was larger than the server accepts.
    #[error("message {index} of the stream is too large ({detail}); the service accepts messages of at most {limit} bytes (--max-message-mib); send the data in smaller messages")]
    MessageTooLarge {
        /// Which message of the stream (0 the first).
        index: usize,
        /// The transport's words on it.
        detail: String,
        /// The configured limit, in bytes.
        limit: usize,
    },
    /// A background task died.
    #[error("internal error: {0}")]
    Internal(String),
}

impl From<DatasetError> for ApiError {
    /// The bounds of a dataset are the server's settings, not faults of the data: they are named.
    fn from(e: DatasetError) -> Self {
        match e {
            DatasetError::TooLarge { .. } => ApiError::DatasetLimit { flag: "--max-dataset-steps", source: e },
            DatasetError::DecodedTooLarge { .. } => ApiError::DatasetLimit { flag: "--max-dataset-mib", source: e },
            e => ApiError::Dataset(e),
        }
    }
}

impl From<IngestError> for ApiError {
    fn from(e: IngestError) -> Self {
        match e {
            IngestError::Dataset(e @ (DatasetError::TooLarge { .. } | DatasetError::DecodedTooLarge { .. })) => {
                e.into()
            }
            e @ IngestError::NpzArrayTooLarge { .. } => ApiError::IngestLimit { flag: "--max-dataset-mib", source: e },
            e => ApiError::Ingest(e),
        }
    }
}

impl ApiError {
    /// What a failed read of message `index` of a client stream means: a message over the size
    /// limit (tonic's decoder answers OUT_OF_RANGE) is the client's, with the limit named;
    /// anything else is the client going away.
    pub(crate) fn client_stream(status: &tonic::Status, index: usize, limit: usize) -> Self {
        if status.code() == Code::OutOfRange {
            ApiError::MessageTooLarge { index, detail: status.message().to_string(), limit }
        } else {
            ApiError::Cancelled(format!("the client stream failed at message {index}: {}", status.message()))
        }
    }

    /// Shorthand for an invalid field.
    pub fn invalid(field: &str, why: impl std::fmt::Display) -> Self {
        ApiError::InvalidArgument(format!("{field}: {why}"))
    }

    fn code(&self) -> Code {
        match self {
            ApiError::InvalidArgument(_) | ApiError::Dataset(_) | ApiError::Policy(_) | ApiError::Ingest(_) => {
                Code::InvalidArgument
            }
            ApiError::FailedPrecondition(_) => Code::FailedPrecondition,
            // Bounds the server is configured with (gRPC's own code for an oversize message): the
            // same request is accepted by a service with higher limits.
            ApiError::UploadTooLarge { .. }
            | ApiError::DatasetLimit { .. }
            | ApiError::IngestLimit { .. }
            | ApiError::QueueFull { .. }
            | ApiError::MessageTooLarge { .. } => Code::ResourceExhausted,
            ApiError::Store(e) => store_code(e),
            ApiError::Model(e) => model_code(e),
            ApiError::StoredModel { .. } | ApiError::Internal(_) => Code::Internal,
            ApiError::Evaluation(e) => evaluation_code(e),
            ApiError::Cancelled(_) => Code::Cancelled,
            // A full disk passes (the same upload fits later or elsewhere); anything else is the
            // server's configuration.
            ApiError::Spill { source, .. } => match source.kind() {
                std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded => Code::ResourceExhausted,
                _ => Code::Internal,
            },
        }
    }
}

fn store_code(e: &StoreError) -> Code {
    match e {
        StoreError::NotFound { .. } => Code::NotFound,
        StoreError::FailedPrecondition(_) => Code::FailedPrecondition,
        StoreError::InvalidArgument(_) => Code::InvalidArgument,
        StoreError::LeaseLost { .. } => Code::Aborted,
        StoreError::NotOwner { .. } => Code::PermissionDenied,
        StoreError::RequestIdReused { .. } => Code::AlreadyExists,
        e if e.is_transient() => Code::Unavailable,
        // Database and migration failures, corrupt rows: retrying will not help.
        _ => Code::Internal,
    }
}

fn model_code(e: &ModelError) -> Code {
    match e {
        ModelError::InvalidConfig(_) => Code::InvalidArgument,
        ModelError::Cancelled => Code::Cancelled,
        // Inputs were checked against the request before the model ran, so a shape error is the
        // service's, as are checkpoint, numeric and backend failures.
        _ => Code::Internal,
    }
}

fn evaluation_code(e: &EvaluationError) -> Code {
    match e {
        EvaluationError::Cancelled | EvaluationError::Model(ModelError::Cancelled) => Code::Cancelled,
        // The model failing mid-rollout, or producing wrong shapes or a non-finite reward.
        EvaluationError::Model(_) | EvaluationError::ModelOutput { .. } | EvaluationError::NonFiniteReturn { .. } => {
            Code::Internal
        }
        EvaluationError::Policy(PolicyError::Failed(_)) => Code::Aborted,
        EvaluationError::Policy(PolicyError::TimedOut(_)) => Code::DeadlineExceeded,
        // Importance sampling cannot weight this policy or this data; the message says why.
        EvaluationError::DeterministicTarget { .. }
        | EvaluationError::BehaviorFit { .. }
        | EvaluationError::HorizonBeyondData { .. } => Code::FailedPrecondition,
        _ => Code::InvalidArgument,
    }
}

/// A reference that ties a generic answer to its log line.
fn reference() -> String {
    format!("{:016x}", rand::random::<u64>())
}

impl From<ApiError> for Status {
    fn from(e: ApiError) -> Self {
        let code = e.code();
        if let ApiError::QueueFull { .. } = e {
            let mut metadata = MetadataMap::new();
            metadata.insert("retry-after", RETRY_AFTER.as_secs().into());
            return Status::with_metadata(code, e.to_string(), metadata);
        }
        match code {
            Code::Internal => {
                let reference = reference();
                tracing::error!(%reference, error = %e, "request failed");
                Status::new(code, format!("internal error; reference {reference}"))
            }
            Code::Unavailable => {
                let reference = reference();
                tracing::warn!(%reference, error = %e, "request failed; the client may retry");
                Status::new(code, format!("the service is busy; retry later (reference {reference})"))
            }
            // The client is gone and will not read this; the log is the only record of why.
            Code::Cancelled => {
                tracing::info!(grpc_code = "CANCELLED", reason = %e, "call cancelled");
                Status::new(code, e.to_string())
            }
            // Only ownership refuses with this code here (the auth layer answers roles itself).
            Code::PermissionDenied => {
                Status::new(code, format!("{e}; deleting or cancelling another principal's work needs the admin role"))
            }
            _ => Status::new(code, e.to_string()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status(e: impl Into<ApiError>) -> Status {
        Status::from(e.into())
    }

    /// The code, and that the message is generic: it shows none of `hidden`.
    fn assert_generic(s: &Status, code: Code, hidden: &str) {
        assert_eq!(s.code(), code, "{}", s.message());
        assert!(!s.message().contains(hidden), "{}", s.message());
        let reference = s.message().rsplit("reference ").next().unwrap().trim_end_matches(')');
        assert!(reference.len() == 16 && reference.chars().all(|c| c.is_ascii_hexdigit()), "{}", s.message());
    }

    #[test]
    fn store_contention_is_unavailable_and_other_faults_internal() {
        assert_generic(&status(StoreError::Database(sqlx::Error::PoolTimedOut)), Code::Unavailable, "pool");
        let s = status(StoreError::Database(sqlx::Error::Protocol("secret detail".into())));
        assert_generic(&s, Code::Internal, "secret detail");
        assert!(s.message().starts_with("internal error; reference "), "{}", s.message());
        assert_generic(&status(StoreError::Corrupt("blob of 3 bytes".into())), Code::Internal, "blob");
        let migration = sqlx::migrate::MigrateError::VersionMissing(7);
        assert_generic(&status(StoreError::Migrate(migration)), Code::Internal, "previously applied");
    }

    #[test]
    fn what_the_request_got_wrong_keeps_its_message() {
        let s = status(StoreError::NotFound { entity: "model", id: 42 });
        assert_eq!((s.code(), s.message()), (Code::NotFound, "model 42 not found"));
        assert_eq!(status(StoreError::FailedPrecondition("in use".into())).code(), Code::FailedPrecondition);
        assert_eq!(status(StoreError::InvalidArgument("columns".into())).code(), Code::InvalidArgument);
        let s = status(StoreError::NotOwner { entity: "job", id: 4, owner: Some("bob".into()) });
        assert_eq!(s.code(), Code::PermissionDenied);
        assert_eq!(s.message(), "job 4 was created by principal \"bob\"; deleting or cancelling another principal's work needs the admin role");
        let s = status(ModelError::InvalidConfig("hidden_sizes[0] must be positive".into()));
        assert_eq!(s.code(), Code::InvalidArgument);
        assert!(s.message().contains("hidden_sizes[0]"), "{}", s.message());
        let shape = PolicyError::ShapeMismatch { policy_obs: 3, policy_act: 1, model_obs: 2, model_act: 1 };
        assert_eq!(status(shape).code(), Code::InvalidArgument);
        let s = status(EvaluationError::InvalidConfig { field: "horizon", reason: "must be at least 1".into() });
        assert_eq!(s.code(), Code::InvalidArgument);
        assert!(s.message().contains("horizon"), "{}", s.message());
    }

    #[test]
    fn dataset_bounds_are_resource_exhausted_naming_their_flag() {
        let s = status(DatasetError::TooLarge { limit: 30 });
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert_eq!(s.message(), "the dataset exceeds the limit of 30 steps (--max-dataset-steps)");
        let wide = DatasetError::DecodedTooLarge { index: 7, episode: "e".into(), t: 2, reached: 1100, limit: 1024 };
        for s in [status(wide.clone()), status(IngestError::Dataset(wide))] {
            assert_eq!(s.code(), Code::ResourceExhausted);
            assert_eq!(
                s.message(),
                "step 7 (episode \"e\", t=2) would grow the dataset's decoded columns to 1100 bytes, past the limit of \
                 1024 bytes (--max-dataset-mib)"
            );
        }
        let s = status(ApiError::UploadTooLarge { index: 3, received: 5000, limit: 4096 });
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert_eq!(
            s.message(),
            "the upload reached 5000 bytes at message 3, past the limit of 4096 bytes (--max-upload-mib)"
        );
        // Other faults of the steps stay the client's.
        assert_eq!(status(IngestError::Dataset(DatasetError::Empty)).code(), Code::InvalidArgument);
    }

    #[test]
    fn a_reused_request_id_already_exists_and_says_what_to_do() {
        let s = status(StoreError::RequestIdReused { entity: "job", id: 7, request_id: "r-1".into() });
        assert_eq!(s.code(), Code::AlreadyExists);
        assert!(
            s.message().starts_with("request_id \"r-1\" was already used for a different request, which created job 7"),
            "{}",
            s.message()
        );
    }

    #[test]
    fn an_oversize_stream_message_names_the_limit_and_a_lost_client_is_cancelled() {
        let too_large = tonic::Status::out_of_range(
            "Error, decoded message length too large: found 9000 bytes, the limit is: 4096 bytes",
        );
        let s = Status::from(ApiError::client_stream(&too_large, 2, 4096));
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert!(
            s.message().contains("message 2") && s.message().contains("at most 4096 bytes (--max-message-mib)"),
            "{}",
            s.message()
        );
        let gone = Status::from(ApiError::client_stream(&tonic::Status::cancelled("h2 reset"), 1, 4096));
        assert_eq!(gone.code(), Code::Cancelled);
        // What tonic hands the handler when the client's connection breaks mid-stream
        // (`tests/bad_input.rs` `an_upload_cut_mid_stream_is_cancelled_logged_and_stores_nothing`).
        let broken = tonic::Status::unknown("h2 protocol error: error reading a body from connection");
        let s = Status::from(ApiError::client_stream(&broken, 70, 4096));
        assert_eq!(s.code(), Code::Cancelled);
        assert_eq!(
            s.message(),
            "the client stream failed at message 70: h2 protocol error: error reading a body from connection"
        );
    }

    #[test]
    fn model_faults_are_internal() {
        for e in [
            ModelError::Shape("3 columns".into()),
            ModelError::Checkpoint("truncated".into()),
            ModelError::Numeric("NaN loss".into()),
            ModelError::Backend("cuda".into()),
        ] {
            let hidden = e.to_string();
            assert_generic(&status(e), Code::Internal, &hidden);
        }
        assert_eq!(status(ModelError::Cancelled).code(), Code::Cancelled);
        // Even an invalid configuration is the service's fault when it was stored.
        let loading = ApiError::StoredModel { model: 3, source: ModelError::InvalidConfig("stored JSON".into()) };
        assert_generic(&Status::from(loading), Code::Internal, "stored JSON");
        assert_generic(&status(EvaluationError::Model(ModelError::Backend("oom".into()))), Code::Internal, "oom");
        assert_generic(&status(EvaluationError::NonFiniteReturn { rollout: 5 }), Code::Internal, "rollout 5");
        assert_eq!(status(EvaluationError::Policy(PolicyError::Failed("closed".into()))).code(), Code::Aborted);
        let late = EvaluationError::Policy(PolicyError::TimedOut("no actions within 60 s".into()));
        assert_eq!(status(late).code(), Code::DeadlineExceeded);
        assert_eq!(status(EvaluationError::Cancelled).code(), Code::Cancelled);
    }

    #[test]
    fn what_importance_sampling_cannot_weight_is_a_failed_precondition() {
        let s = status(EvaluationError::DeterministicTarget { dimension: 0 });
        assert_eq!(s.code(), Code::FailedPrecondition);
        assert!(s.message().starts_with("importance sampling needs a stochastic target policy: "), "{}", s.message());
        let s =
            status(EvaluationError::BehaviorFit { reason: "action dimension 1: the logged actions are all 0".into() });
        assert_eq!(s.code(), Code::FailedPrecondition);
        assert!(s.message().contains("behavior_log_prob") && s.message().contains("dimension 1"), "{}", s.message());
        assert_eq!(
            status(EvaluationError::HorizonBeyondData { horizon: 9, longest: 5 }).code(),
            Code::FailedPrecondition
        );
        let nan = EvaluationError::NonFiniteLogRatio { step: 3, episode: "7".into(), t: 1, value: f64::NAN };
        assert_eq!(status(nan).code(), Code::InvalidArgument);
    }

    #[test]
    fn a_full_queue_says_when_to_retry() {
        let s = status(ApiError::QueueFull { running: 2, waiting: 16 });
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert!(s.message().starts_with("all 2 evaluation slots are busy and 16 evaluations"), "{}", s.message());
        assert_eq!(s.metadata().get("retry-after").unwrap(), "5");
    }

    #[test]
    fn references_differ_between_failures() {
        let a = status(ApiError::Internal("a".into()));
        let b = status(ApiError::Internal("a".into()));
        assert_ne!(a.message(), b.message());
    }
}
