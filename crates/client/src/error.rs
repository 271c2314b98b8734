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
    /// TLS settings were given for a plain-text `http://` URL, which would send everything,
    /// tokens included, unencrypted.
    #[error("TLS settings were given but {url:?} is not an https:// URL")]
    TlsNeedsHttps {
        /// The address given.
        url: String,
    },
    /// The service could not be reached (the message carries every cause, such as a TLS
    /// certificate the client does not trust).
    #[error("connecting to {url}: {}", causes(source))]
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

/// An error and its sources, outermost first: tonic's transport error alone says only
/// "transport error". A cause whose text its parent already ends with is not repeated.
fn causes(error: &dyn std::error::Error) -> String {
    let mut text = error.to_string();
    let mut source = error.source();
    while let Some(cause) = source {
        let cause_text = cause.to_string();
        if !text.ends_with(&cause_text) {
            text.push_str(": ");
            text.push_str(&cause_text);
        }
        source = cause.source();
    }
    text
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
