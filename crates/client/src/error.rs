//! The one error type of the client.

use tonic::Status;

/// Why a client call failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ClientError {
    /// The service address is not a URI.
    #[error("bad service URL {url:?}: {message}")]
    Url {
        /// The address given.
        url: String,
        /// Why it does not parse.
        message: String,
    },
    /// The bearer token cannot be sent as metadata (it holds characters outside visible ASCII).
    #[error("the bearer token may hold only visible ASCII characters")]
    InvalidToken,
    /// The service could not be reached.
    #[error("connecting to {url}: {source}")]
    Connect {
        /// The address.
        url: String,
        /// The transport error.
        source: tonic::transport::Error,
    },
    /// The service answered a call with an error status.
    #[error("{call}: {} ({:?})", status.message(), status.code())]
    Rpc {
        /// The call that failed.
        call: &'static str,
        /// The status the service returned.
        status: Box<Status>,
    },
    /// A response stream ended early or carried something unexpected.
    #[error("{0}")]
    Protocol(String),
    /// A training job ended without a model.
    #[error("training job {job} ({kind}) ended {state}: {message}")]
    JobEnded {
        /// The job id.
        job: i64,
        /// The model kind.
        kind: String,
        /// The final state.
        state: String,
        /// The job's error message.
        message: String,
    },
}

impl ClientError {
    /// The service's status, when the service answered with one.
    pub fn status(&self) -> Option<&Status> {
        match self {
            ClientError::Rpc { status, .. } => Some(status),
            _ => None,
        }
    }

    pub(crate) fn rpc(call: &'static str) -> impl FnOnce(Status) -> ClientError {
        move |status| ClientError::Rpc { call, status: Box::new(status) }
    }
}
