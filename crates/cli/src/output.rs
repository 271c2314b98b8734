//! What commands print: text for people, or with `--json` one JSON document on stdout for
//! scripts (API messages in the proto3 JSON mapping, as grpcurl prints them), and the exit
//! status that says what failed.

use indicatif::ProgressBar;
use ope_client::ClientError;
use serde::Serialize;
use tonic::{Code, Status};
use tonic_types::StatusExt;

/// How a command prints its result.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    /// Lines for people; progress bars on stderr.
    Text,
    /// One JSON document on stdout, nothing else on stdout; no progress bars.
    Json,
}

impl Output {
    /// Prints `value` as JSON in JSON mode, or runs `text` otherwise.
    pub fn emit<T: Serialize + ?Sized>(self, value: &T, text: impl FnOnce()) -> anyhow::Result<()> {
        match self {
            Output::Json => println!("{}", serde_json::to_string_pretty(value)?),
            Output::Text => text(),
        }
        Ok(())
    }

    /// `bar` for people; a hidden bar in JSON mode, where nothing but the document is printed.
    pub fn bar(self, bar: ProgressBar) -> ProgressBar {
        match self {
            Output::Text => bar,
            Output::Json => ProgressBar::hidden(),
        }
    }
}

/// A command's exit status: what failed, for scripts that branch on it (README, "Exit status").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Failure {
    /// Anything not below: a local file, a fault inside the service (`INTERNAL`), a protocol error.
    Other = 1,
    /// The service refused the request as given: `INVALID_ARGUMENT`, `OUT_OF_RANGE`,
    /// `FAILED_PRECONDITION`, `ALREADY_EXISTS`, or a local check of the arguments.
    Refused = 3,
    /// `NOT_FOUND`: no dataset, job, model or evaluation with that id.
    NotFound = 4,
    /// `UNAUTHENTICATED` or `PERMISSION_DENIED`: a missing or wrong token, or a role too low.
    Denied = 5,
    /// Worth retrying later: the service unreachable or busy (`UNAVAILABLE`, `ABORTED`,
    /// `DEADLINE_EXCEEDED`), or a limit reached (`RESOURCE_EXHAUSTED`; the message says which).
    Unavailable = 6,
    /// A training job ended `FAILED` (its error is the message).
    JobFailed = 7,
    /// A job or evaluation was cancelled (`CANCELLED`).
    Cancelled = 8,
}

impl Failure {
    /// The failure `error` is, from the first client error among its causes.
    pub fn of(error: &anyhow::Error) -> Failure {
        match error.chain().find_map(|cause| cause.downcast_ref::<ClientError>()) {
            Some(ClientError::Rpc { status, .. }) => Failure::of_code(status.code()),
            Some(ClientError::Connect { .. }) => Failure::Unavailable,
            Some(ClientError::JobEnded { state, .. }) if state.ends_with("CANCELLED") => Failure::Cancelled,
            Some(ClientError::JobEnded { .. }) => Failure::JobFailed,
            Some(ClientError::Url { .. } | ClientError::InvalidToken | ClientError::TlsNeedsHttps { .. }) => {
                Failure::Refused
            }
            _ => Failure::Other,
        }
    }

    fn of_code(code: Code) -> Failure {
        match code {
            Code::InvalidArgument | Code::OutOfRange | Code::FailedPrecondition | Code::AlreadyExists => {
                Failure::Refused
            }
            Code::NotFound => Failure::NotFound,
            Code::Unauthenticated | Code::PermissionDenied => Failure::Denied,
            Code::Unavailable | Code::Aborted | Code::DeadlineExceeded | Code::ResourceExhausted => {
                Failure::Unavailable
            }
            Code::Cancelled => Failure::Cancelled,
            _ => Failure::Other,
        }
    }
}

/// The status the service answered with, if it did.
fn status_of(error: &anyhow::Error) -> Option<&Status> {
    error.chain().find_map(|cause| cause.downcast_ref::<ClientError>()?.status())
}

/// What a failed command prints on stderr in JSON mode.
#[derive(Debug, Serialize)]
#[serde(rename_all = "camelCase")]
pub struct ErrorReport {
    /// The error and its causes, as text mode prints them.
    pub error: String,
    /// The gRPC status code's name (`NOT_FOUND`), when the service answered with one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub code: Option<String>,
    /// The service's name for the failure (`google.rpc.ErrorInfo.reason`, such as
    /// `EVALUATION_QUEUE_FULL`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// The request fields at fault (`google.rpc.BadRequest`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub field_violations: Vec<FieldViolation>,
    /// How long to wait before retrying (`google.rpc.RetryInfo`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub retry_after_seconds: Option<f64>,
    /// The exit status.
    pub exit_status: u8,
}

/// A request field at fault.
#[derive(Debug, Serialize)]
pub struct FieldViolation {
    /// The field, as the API names it.
    pub field: String,
    /// What is wrong with it.
    pub description: String,
}

impl ErrorReport {
    pub fn new(error: &anyhow::Error) -> ErrorReport {
        let status = status_of(error);
        let details = status.map(|s| s.get_error_details()).unwrap_or_default();
        let field_violations = details.bad_request().map(|b| b.field_violations.as_slice()).unwrap_or_default();
        ErrorReport {
            error: format!("{error:#}"),
            code: status.map(|s| screaming_snake(format!("{:?}", s.code()))),
            reason: details.error_info().map(|i| i.reason.clone()),
            field_violations: field_violations
                .iter()
                .map(|v| FieldViolation { field: v.field.clone(), description: v.description.clone() })
                .collect(),
            retry_after_seconds: details.retry_info().and_then(|r| r.retry_delay).map(|d| d.as_secs_f64()),
            exit_status: Failure::of(error) as u8,
        }
    }
}

/// `NotFound` → `NOT_FOUND`: gRPC's names for its codes.
fn screaming_snake(name: String) -> String {
    let mut out = String::with_capacity(name.len() + 4);
    for (i, c) in name.chars().enumerate() {
        if c.is_ascii_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(c.to_ascii_uppercase());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rpc(code: Code) -> anyhow::Error {
        let error = ClientError::Rpc { call: "GetDataset", status: Box::new(tonic::Status::new(code, "m")) };
        anyhow::Error::new(error).context("looking up dataset 3")
    }

    #[test]
    fn each_failure_has_its_exit_status() {
        assert_eq!(Failure::of(&rpc(Code::NotFound)) as u8, 4);
        assert_eq!(Failure::of(&rpc(Code::InvalidArgument)) as u8, 3);
        assert_eq!(Failure::of(&rpc(Code::AlreadyExists)) as u8, 3);
        assert_eq!(Failure::of(&rpc(Code::PermissionDenied)) as u8, 5);
        assert_eq!(Failure::of(&rpc(Code::Unauthenticated)) as u8, 5);
        assert_eq!(Failure::of(&rpc(Code::ResourceExhausted)) as u8, 6);
        assert_eq!(Failure::of(&rpc(Code::Unavailable)) as u8, 6);
        assert_eq!(Failure::of(&rpc(Code::Cancelled)) as u8, 8);
        assert_eq!(Failure::of(&rpc(Code::Internal)) as u8, 1);
        let ended = |state: &str| {
            anyhow::Error::new(ClientError::JobEnded {
                job: 5,
                kind: "MODEL_KIND_CDSB".into(),
                state: state.into(),
                message: String::new(),
            })
        };
        assert_eq!(Failure::of(&ended("JOB_STATE_FAILED")), Failure::JobFailed);
        assert_eq!(Failure::of(&ended("JOB_STATE_CANCELLED")), Failure::Cancelled);
        assert_eq!(Failure::of(&anyhow::anyhow!("reading policy.json: no such file")), Failure::Other);
    }

    #[test]
    fn the_json_error_names_the_grpc_code() {
        let report = ErrorReport::new(&rpc(Code::FailedPrecondition));
        assert_eq!(report.code.as_deref(), Some("FAILED_PRECONDITION"));
        assert_eq!(report.exit_status, 3);
        assert!(report.error.starts_with("looking up dataset 3: GetDataset: m"), "{}", report.error);
        let value = serde_json::to_value(ErrorReport::new(&anyhow::anyhow!("local"))).unwrap();
        assert_eq!(value, serde_json::json!({"error": "local", "exitStatus": 1}));
    }
}
