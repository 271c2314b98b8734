//! One place where domain errors become gRPC statuses.
//!
//! What the request got wrong is answered with its code and a message that says what and where.
//! What the service got wrong (store faults, models that fail to load or run) is `INTERNAL`, and
//! contention that passes (a busy or locked database, no free connection) is `UNAVAILABLE`, so
//! that clients retry only what can succeed. Those two answer with a generic message and a
//! reference; the full error is logged under the same reference, since database and internal error
//! text is not for clients.
//!
//! Every status also carries `google.rpc` error details (`grpc-status-details-bin`): an
//! `ErrorInfo` whose `reason` names the failure for programs to branch on (domain
//! [`ERROR_DOMAIN`]), a `BadRequest` field violation where a request field is at fault, and a
//! `RetryInfo` where retrying later can succeed.

use std::collections::HashMap;

use ope_core::{DatasetError, ModelError, PolicyError};
use ope_estimators::EvaluationError;
use ope_ingest::IngestError;
use ope_store::StoreError;
use tonic::{metadata::MetadataMap, Code, Status};
use tonic_types::{ErrorDetails, StatusExt};

/// How long a client refused by a full evaluation queue is told to wait (the `retry-after`
/// metadata, in seconds): about the time a short evaluation takes to free a slot.
pub const RETRY_AFTER: std::time::Duration = std::time::Duration::from_secs(5);

/// How long a client is told to wait after contention that passes (`UNAVAILABLE`).
pub const TRANSIENT_RETRY: std::time::Duration = std::time::Duration::from_secs(1);

/// The `ErrorInfo.domain` of every error this service answers with.
pub const ERROR_DOMAIN: &str = "bridge-ope";

/// Everything a handler can fail with; converted to a [`Status`] at the edge.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// A request field is malformed.
    #[error("{field}: {description}")]
    InvalidArgument {
        /// The field, as the proto names it (`horizon`, `policy.layers[0].weights`).
        field: String,
        /// What is wrong with it.
        description: String,
    },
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
        ApiError::InvalidArgument { field: field.to_string(), description: why.to_string() }
    }

    fn code(&self) -> Code {
        match self {
            ApiError::InvalidArgument { .. } | ApiError::Dataset(_) | ApiError::Policy(_) | ApiError::Ingest(_) => {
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

impl ApiError {
    /// What went wrong, as a stable UPPER_SNAKE name (`ErrorInfo.reason`): programs branch on it
    /// rather than on messages.
    fn reason(&self) -> &'static str {
        match self {
            ApiError::InvalidArgument { .. } => "INVALID_FIELD",
            ApiError::FailedPrecondition(_) => "FAILED_PRECONDITION",
            ApiError::UploadTooLarge { .. } => "UPLOAD_TOO_LARGE",
            ApiError::DatasetLimit { .. } => "DATASET_TOO_LARGE",
            ApiError::IngestLimit { .. } => "UPLOAD_ARRAY_TOO_LARGE",
            ApiError::QueueFull { .. } => "EVALUATION_QUEUE_FULL",
            ApiError::Dataset(_) => "INVALID_DATASET",
            ApiError::Ingest(_) => "INVALID_UPLOAD",
            ApiError::Store(e) => match e {
                StoreError::NotFound { .. } => "NOT_FOUND",
                StoreError::FailedPrecondition(_) => "FAILED_PRECONDITION",
                StoreError::InvalidArgument(_) => "INVALID_ARGUMENT",
                StoreError::NotOwner { .. } => "NOT_OWNER",
                StoreError::LeaseLost { .. } => "LEASE_LOST",
                StoreError::ShardLost { .. } => "SHARD_LOST",
                StoreError::RequestIdReused { .. } => "REQUEST_ID_REUSED",
                e if e.is_transient() => "STORE_BUSY",
                _ => "STORE_FAILED",
            },
            ApiError::Model(ModelError::InvalidConfig(_)) => "INVALID_HYPERPARAMETERS",
            ApiError::Model(ModelError::Cancelled) | ApiError::Cancelled(_) => "CANCELLED",
            ApiError::Model(_) => "MODEL_FAILED",
            ApiError::StoredModel { .. } => "MODEL_UNLOADABLE",
            ApiError::Policy(_) => "INVALID_POLICY",
            ApiError::Evaluation(e) => match e {
                EvaluationError::Cancelled | EvaluationError::Model(ModelError::Cancelled) => "CANCELLED",
                EvaluationError::Model(_)
                | EvaluationError::ModelOutput { .. }
                | EvaluationError::NonFiniteReturn { .. }
                | EvaluationError::NonFiniteState { .. } => "MODEL_FAILED",
                EvaluationError::Policy(PolicyError::Failed(_)) => "REMOTE_POLICY_FAILED",
                EvaluationError::Policy(PolicyError::TimedOut(_)) => "REMOTE_POLICY_TIMED_OUT",
                EvaluationError::Policy(_) => "INVALID_POLICY",
                EvaluationError::DeterministicTarget { .. } => "DETERMINISTIC_TARGET",
                EvaluationError::BehaviorFit { .. } => "BEHAVIOR_FIT_FAILED",
                EvaluationError::HorizonBeyondData { .. } => "HORIZON_BEYOND_DATA",
                EvaluationError::InvalidConfig { .. } => "INVALID_FIELD",
                _ => "INVALID_EVALUATION",
            },
            ApiError::Spill { .. } => "SPILL_FAILED",
            ApiError::MessageTooLarge { .. } => "MESSAGE_TOO_LARGE",
            ApiError::Internal(_) => "INTERNAL",
        }
    }

    /// The request field at fault and what is wrong with it (`BadRequest.field_violations`).
    fn field_violation(&self) -> Option<(String, String)> {
        match self {
            ApiError::InvalidArgument { field, description } => Some((field.clone(), description.clone())),
            ApiError::Evaluation(EvaluationError::InvalidConfig { field, reason }) => {
                Some((field.to_string(), reason.clone()))
            }
            ApiError::Policy(e)
            | ApiError::Evaluation(EvaluationError::Policy(e @ PolicyError::ShapeMismatch { .. })) => {
                Some(("policy".to_string(), e.to_string()))
            }
            // The kind's validation names the sub-field (`cdsb.sampler_steps`) in the description.
            ApiError::Model(ModelError::InvalidConfig(why)) => Some(("hyperparameters".to_string(), why.clone())),
            _ => None,
        }
    }

    /// `ErrorInfo.metadata`: the server setting behind a limit, the entity that was not found.
    fn error_metadata(&self) -> HashMap<String, String> {
        let pairs: Vec<(&str, String)> = match self {
            ApiError::UploadTooLarge { limit, .. } => {
                vec![("flag", "--max-upload-mib".into()), ("limit_bytes", limit.to_string())]
            }
            ApiError::MessageTooLarge { limit, .. } => {
                vec![("flag", "--max-message-mib".into()), ("limit_bytes", limit.to_string())]
            }
            ApiError::DatasetLimit { flag, .. } | ApiError::IngestLimit { flag, .. } => {
                vec![("flag", flag.to_string())]
            }
            ApiError::QueueFull { running, waiting } => vec![
                ("max_concurrent_evaluations", running.to_string()),
                ("max_queued_evaluations", waiting.to_string()),
            ],
            ApiError::Store(StoreError::NotFound { entity, id } | StoreError::NotOwner { entity, id, .. }) => {
                vec![("entity", entity.to_string()), ("id", id.to_string())]
            }
            _ => Vec::new(),
        };
        pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect()
    }
}

fn store_code(e: &StoreError) -> Code {
    match e {
        StoreError::NotFound { .. } => Code::NotFound,
        StoreError::FailedPrecondition(_) => Code::FailedPrecondition,
        StoreError::InvalidArgument(_) => Code::InvalidArgument,
        StoreError::LeaseLost { .. } | StoreError::ShardLost { .. } => Code::Aborted,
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
        // The model failing mid-rollout, or producing wrong shapes, a non-finite reward or state.
        EvaluationError::Model(_)
        | EvaluationError::ModelOutput { .. }
        | EvaluationError::NonFiniteReturn { .. }
        | EvaluationError::NonFiniteState { .. } => Code::Internal,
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
        let mut info = e.error_metadata();
        let mut metadata = MetadataMap::new();
        let mut details = ErrorDetails::new();
        if let ApiError::QueueFull { .. } = e {
            metadata.insert("retry-after", RETRY_AFTER.as_secs().into());
            details.set_retry_info(Some(RETRY_AFTER));
        }
        if let Some((field, description)) = e.field_violation() {
            details.add_bad_request_violation(field, description);
        }
        let message = match code {
            Code::Internal => {
                let reference = reference();
                tracing::error!(%reference, error = %e, "request failed");
                let message = format!("internal error; reference {reference}");
                info.insert("reference".into(), reference);
                message
            }
            Code::Unavailable => {
                let reference = reference();
                tracing::warn!(%reference, error = %e, "request failed; the client may retry");
                details.set_retry_info(Some(TRANSIENT_RETRY));
                let message = format!("the service is busy; retry later (reference {reference})");
                info.insert("reference".into(), reference);
                message
            }
            // The client is gone and will not read this; the log is the only record of why.
            Code::Cancelled => {
                tracing::info!(grpc_code = "CANCELLED", reason = %e, "call cancelled");
                e.to_string()
            }
            // Only ownership refuses with this code here (the auth layer answers roles itself).
            Code::PermissionDenied => {
                format!("{e}; deleting or cancelling another principal's work needs the admin role")
            }
            _ => e.to_string(),
        };
        details.set_error_info(e.reason(), ERROR_DOMAIN, info);
        Status::with_error_details_and_metadata(code, message, details, metadata)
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
        let state = EvaluationError::NonFiniteState { step: 7, dimension: 2, value: f32::NAN };
        assert_generic(&status(state), Code::Internal, "step 7");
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
    fn every_status_carries_its_reason_and_where_it_applies_the_field_and_when_to_retry() {
        let details = |e: ApiError| {
            let s = Status::from(e);
            let d = s.get_error_details();
            let info = d.error_info().cloned().expect("every status has an ErrorInfo");
            assert_eq!(info.domain, ERROR_DOMAIN);
            let violations = d.bad_request().map(|b| b.field_violations.clone()).unwrap_or_default();
            let fields: Vec<(String, String)> = violations.into_iter().map(|v| (v.field, v.description)).collect();
            (s, info.reason, info.metadata, fields, d.retry_info().and_then(|r| r.retry_delay))
        };
        let (s, reason, _, fields, retry) = details(ApiError::invalid("horizon", "must be at least 1"));
        assert_eq!((s.message(), reason.as_str(), retry), ("horizon: must be at least 1", "INVALID_FIELD", None));
        assert_eq!(fields, [("horizon".to_string(), "must be at least 1".to_string())]);

        let (s, reason, metadata, fields, retry) = details(ApiError::QueueFull { running: 2, waiting: 16 });
        assert_eq!((reason.as_str(), retry, fields.len()), ("EVALUATION_QUEUE_FULL", Some(RETRY_AFTER), 0));
        assert_eq!(metadata["max_queued_evaluations"], "16");
        assert_eq!(s.metadata().get("retry-after").unwrap(), "5", "the plain metadata stays for simple clients");

        let (s, reason, metadata, _, retry) = details(StoreError::Database(sqlx::Error::PoolTimedOut).into());
        assert_eq!((reason.as_str(), retry), ("STORE_BUSY", Some(TRANSIENT_RETRY)));
        assert!(s.message().ends_with(&format!("(reference {})", metadata["reference"])), "{}", s.message());
        let (s, reason, metadata, _, retry) = details(ApiError::Internal("secret".into()));
        assert_eq!((reason.as_str(), retry), ("INTERNAL", None));
        assert!(s.message().ends_with(&metadata["reference"]) && !format!("{metadata:?}").contains("secret"));

        let (_, reason, metadata, _, _) = details(StoreError::NotFound { entity: "model", id: 42 }.into());
        assert_eq!(
            (reason.as_str(), metadata["entity"].as_str(), metadata["id"].as_str()),
            ("NOT_FOUND", "model", "42")
        );
        let (_, reason, metadata, _, _) = details(ApiError::UploadTooLarge { index: 3, received: 5000, limit: 4096 });
        assert_eq!((reason.as_str(), metadata["flag"].as_str()), ("UPLOAD_TOO_LARGE", "--max-upload-mib"));
        assert_eq!(metadata["limit_bytes"], "4096");

        let shape = PolicyError::ShapeMismatch { policy_obs: 3, policy_act: 1, model_obs: 2, model_act: 1 };
        let (_, reason, _, fields, _) = details(shape.into());
        assert_eq!((reason.as_str(), fields[0].0.as_str()), ("INVALID_POLICY", "policy"));
        let config = EvaluationError::InvalidConfig { field: "rollouts", reason: "must be at least 1".into() };
        assert_eq!(details(config.into()).3, [("rollouts".to_string(), "must be at least 1".to_string())]);
        let (_, reason, _, fields, _) = details(ModelError::InvalidConfig("cdsb.hidden_size: 5000".into()).into());
        assert_eq!((reason.as_str(), fields[0].0.as_str()), ("INVALID_HYPERPARAMETERS", "hyperparameters"));
        let late = EvaluationError::Policy(PolicyError::TimedOut("no actions within 60 s".into()));
        assert_eq!(details(late.into()).1, "REMOTE_POLICY_TIMED_OUT");
    }

    #[test]
    fn references_differ_between_failures() {
        let a = status(ApiError::Internal("a".into()));
        let b = status(ApiError::Internal("a".into()));
        assert_ne!(a.message(), b.message());
    }
}
