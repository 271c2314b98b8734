//! The one error type of the client.

use std::error::Error as _;

use tonic::{Code, Status};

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
        move |status| ClientError::Rpc { call, status: Box::new(transport_is_unavailable(status)) }
    }
}

/// tonic reports a connection that broke or could not carry the call as `UNKNOWN` "transport
/// error"; by gRPC convention a client sees a transport failure as `UNAVAILABLE` (worth a retry).
/// tonic gives a source only to a status it made from a local error, never to one the server
/// sent, so a server's own `UNKNOWN` is kept. The message keeps every cause.
fn transport_is_unavailable(status: Status) -> Status {
    match status.source() {
        Some(source) if status.code() == Code::Unknown => {
            let causes = causes(source);
            if causes.starts_with(status.message()) {
                Status::unavailable(causes)
            } else {
                Status::unavailable(format!("{}: {causes}", status.message()))
            }
        }
        _ => status,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seen(status: Status) -> Status {
        ClientError::rpc("GetDataset")(status).status().unwrap().clone()
    }

    #[test]
    fn a_transport_failure_is_unavailable_and_a_servers_unknown_stays_unknown() {
        let reset = std::io::Error::new(std::io::ErrorKind::ConnectionReset, "connection reset by peer");
        let local = seen(Status::from_error(Box::new(reset)));
        assert_eq!(local.code(), Code::Unavailable, "{local:?}");
        assert_eq!(local.message(), "connection reset by peer");

        // What the server sent, as tonic reads it from the trailers: no source.
        let mut trailers = tonic::metadata::MetadataMap::new();
        trailers.insert("grpc-status", "2".parse().unwrap());
        trailers.insert("grpc-message", "the server's own".parse().unwrap());
        let sent = seen(Status::from_header_map(&trailers.into_headers()).unwrap());
        assert_eq!((sent.code(), sent.message()), (Code::Unknown, "the server's own"));
        // Other codes tonic makes locally are already right.
        assert_eq!(seen(Status::cancelled("timeout expired")).code(), Code::Cancelled);
    }
}
