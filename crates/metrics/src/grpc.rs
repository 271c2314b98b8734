//! The tower layer that counts and times gRPC calls by service, method, type and status code.
//!
//! The status of a call is read where gRPC puts it:
//! - in the response **headers** when the call fails before any message (a "trailers-only"
//!   response, as a handler's early `Err(Status)` or a refused token is sent): the call ends with
//!   the headers;
//! - otherwise in the **trailers** after the last message, for unary and streaming calls alike:
//!   the call ends when the body yields them.
//!
//! A call's latency runs from its request reaching the layer to its status, so for a streaming
//! call it is the life of the stream (an `EvaluatePolicy` stream lasts the whole evaluation, a
//! `WatchJob` stream the rest of the job, an `UploadDataset` call the whole upload). A call whose
//! response or body is dropped before its status (the client went away, the connection broke) is
//! counted as `CANCELLED`; a body that fails or ends without trailers as `UNKNOWN`.
//!
//! Paths that are no method of the served services are counted under `unknown` (so that requests
//! for made-up paths cannot create label values without bound).
//!
//! Each call also runs in a `grpc.request` tracing span (OpenTelemetry's RPC conventions:
//! `otel.name` `service/method`, `otel.kind` server, `rpc.system`, `rpc.service`, `rpc.method`,
//! and `rpc.grpc.status_code` once known): the handler's log lines are its children, and with
//! `--otlp-endpoint` the span is exported as a trace.

use std::{
    collections::HashMap,
    future::Future,
    pin::Pin,
    sync::Arc,
    task::{ready, Context, Poll},
    time::Instant,
};

use http_body::{Body, Frame, SizeHint};
use prost::Message;

use crate::{Metrics, MetricsError};

/// The labels of one method.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct MethodLabels {
    pub service: String,
    pub method: String,
    /// `unary`, `client_stream`, `server_stream`, `bidi_stream`, or `unknown`.
    pub kind: &'static str,
}

/// The methods of the served gRPC services, by request path (`/package.Service/Method`).
#[derive(Debug, Clone, Default)]
pub struct GrpcMethods {
    by_path: HashMap<String, Arc<MethodLabels>>,
}

impl GrpcMethods {
    /// Every method of every service in the encoded `FileDescriptorSet`s.
    pub fn from_descriptor_sets(sets: &[&[u8]]) -> Result<GrpcMethods, MetricsError> {
        let mut by_path = HashMap::new();
        for set in sets {
            let set = prost_types::FileDescriptorSet::decode(*set)?;
            for file in &set.file {
                let package = file.package();
                for service in &file.service {
                    let service_name = if package.is_empty() {
                        service.name().to_string()
                    } else {
                        format!("{package}.{}", service.name())
                    };
                    for method in &service.method {
                        let kind = match (method.client_streaming(), method.server_streaming()) {
                            (false, false) => "unary",
                            (true, false) => "client_stream",
                            (false, true) => "server_stream",
                            (true, true) => "bidi_stream",
                        };
                        let labels =
                            MethodLabels { service: service_name.clone(), method: method.name().to_string(), kind };
                        by_path.insert(format!("/{service_name}/{}", method.name()), Arc::new(labels));
                    }
                }
            }
        }
        Ok(GrpcMethods { by_path })
    }

    /// How many methods there are.
    pub fn len(&self) -> usize {
        self.by_path.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.by_path.is_empty()
    }

    fn labels(&self, path: &str) -> Arc<MethodLabels> {
        self.by_path.get(path).cloned().unwrap_or_else(|| {
            Arc::new(MethodLabels { service: "unknown".into(), method: "unknown".into(), kind: "unknown" })
        })
    }
}

/// The gRPC status codes' names as the gRPC specification writes them, by number.
const CODE_NAMES: [&str; 17] = [
    "OK",
    "CANCELLED",
    "UNKNOWN",
    "INVALID_ARGUMENT",
    "DEADLINE_EXCEEDED",
    "NOT_FOUND",
    "ALREADY_EXISTS",
    "PERMISSION_DENIED",
    "RESOURCE_EXHAUSTED",
    "FAILED_PRECONDITION",
    "ABORTED",
    "OUT_OF_RANGE",
    "UNIMPLEMENTED",
    "INTERNAL",
    "UNAVAILABLE",
    "DATA_LOSS",
    "UNAUTHENTICATED",
];

/// The name of a gRPC status code (`INVALID_ARGUMENT`); a value outside the specification is
/// `UNKNOWN`, as gRPC reads it.
pub(crate) fn code_name(value: &[u8]) -> &'static str {
    std::str::from_utf8(value)
        .ok()
        .and_then(|s| s.trim().parse::<usize>().ok())
        .and_then(|i| CODE_NAMES.get(i).copied())
        .unwrap_or("UNKNOWN")
}

fn status_of(headers: &http::HeaderMap) -> Option<&'static str> {
    headers.get("grpc-status").map(|v| code_name(v.as_bytes()))
}

/// The numeric gRPC code of a name [`code_name`] gives.
fn code_number(name: &str) -> u32 {
    CODE_NAMES.iter().position(|n| *n == name).map_or(2, |i| i as u32)
}

/// One call in progress: counted exactly once, when its status is known or when it is dropped;
/// its span ends with it.
struct Call {
    metrics: Metrics,
    labels: Arc<MethodLabels>,
    started: Instant,
    done: bool,
    span: tracing::Span,
}

impl Call {
    fn new(metrics: Metrics, labels: Arc<MethodLabels>) -> Call {
        let span = tracing::info_span!(
            "grpc.request",
            otel.name = format!("{}/{}", labels.service, labels.method),
            otel.kind = "server",
            rpc.system = "grpc",
            rpc.service = %labels.service,
            rpc.method = %labels.method,
            rpc.grpc.status_code = tracing::field::Empty,
            otel.status_code = tracing::field::Empty,
        );
        Call { metrics, labels, started: Instant::now(), done: false, span }
    }

    fn finish(&mut self, code: &str) {
        if !self.done {
            self.done = true;
            self.metrics.rpc_finished(&self.labels, code, self.started.elapsed());
            self.span.record("rpc.grpc.status_code", code_number(code));
            if code != "OK" {
                self.span.record("otel.status_code", "ERROR");
            }
        }
    }
}

impl Drop for Call {
    fn drop(&mut self) {
        self.finish("CANCELLED");
    }
}

/// The tower layer: see the module documentation.
#[derive(Debug, Clone)]
pub struct GrpcMetricsLayer {
    metrics: Metrics,
    methods: Arc<GrpcMethods>,
}

impl GrpcMetricsLayer {
    /// Counts into `metrics` the calls of `methods` (others as `unknown`).
    pub fn new(metrics: Metrics, methods: GrpcMethods) -> Self {
        GrpcMetricsLayer { metrics, methods: Arc::new(methods) }
    }
}

impl<S> tower_layer::Layer<S> for GrpcMetricsLayer {
    type Service = GrpcMetrics<S>;

    fn layer(&self, inner: S) -> Self::Service {
        GrpcMetrics { inner, metrics: self.metrics.clone(), methods: self.methods.clone() }
    }
}

/// A service behind [`GrpcMetricsLayer`].
#[derive(Debug, Clone)]
pub struct GrpcMetrics<S> {
    inner: S,
    metrics: Metrics,
    methods: Arc<GrpcMethods>,
}

impl<S, B, R> tower_service::Service<http::Request<B>> for GrpcMetrics<S>
where
    S: tower_service::Service<http::Request<B>, Response = http::Response<R>>,
    R: Body,
{
    type Response = http::Response<MeteredBody<R>>;
    type Error = S::Error;
    type Future = ResponseFuture<S::Future>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        let call = Call::new(self.metrics.clone(), self.methods.labels(request.uri().path()));
        let inner = {
            let _entered = call.span.enter();
            self.inner.call(request)
        };
        ResponseFuture { inner, call: Some(call) }
    }
}

pin_project_lite::pin_project! {
    /// The response future of [`GrpcMetrics`].
    pub struct ResponseFuture<F> {
        #[pin]
        inner: F,
        call: Option<Call>,
    }
}

impl<F, R, E> Future for ResponseFuture<F>
where
    F: Future<Output = Result<http::Response<R>, E>>,
    R: Body,
{
    type Output = Result<http::Response<MeteredBody<R>>, E>;

    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        let this = self.project();
        let span = this.call.as_ref().map(|c| c.span.clone()).unwrap_or_else(tracing::Span::none);
        let result = ready!(span.in_scope(|| this.inner.poll(cx)));
        let mut call = this.call.take();
        Poll::Ready(match result {
            Ok(response) => {
                // A trailers-only response: the status is in the headers and the call is over.
                if let (Some(code), Some(call)) = (status_of(response.headers()), call.as_mut()) {
                    call.finish(code);
                }
                let call = call.filter(|c| !c.done);
                Ok(response.map(|body| MeteredBody { inner: body, call }))
            }
            Err(e) => {
                if let Some(call) = call.as_mut() {
                    call.finish("UNKNOWN");
                }
                Err(e)
            }
        })
    }
}

pin_project_lite::pin_project! {
    /// A response body that counts its call when its trailers pass (or when it is dropped
    /// before them).
    pub struct MeteredBody<B> {
        #[pin]
        inner: B,
        call: Option<Call>,
    }
}

impl<B: Body> Body for MeteredBody<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let this = self.project();
        let frame = ready!(this.inner.poll_frame(cx));
        if let Some(call) = this.call.as_mut() {
            match &frame {
                Some(Ok(frame)) => {
                    if let Some(trailers) = frame.trailers_ref() {
                        call.finish(status_of(trailers).unwrap_or("UNKNOWN"));
                    }
                }
                Some(Err(_)) | None => call.finish("UNKNOWN"),
            }
        }
        Poll::Ready(frame)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn code_numbers_invert_code_names() {
        assert_eq!(code_number("OK"), 0);
        assert_eq!(code_number("INVALID_ARGUMENT"), 3);
        assert_eq!(code_number("UNAUTHENTICATED"), 16);
        assert_eq!(code_number("no such code"), 2);
    }

    #[test]
    fn status_codes_are_named_as_the_specification_names_them() {
        assert_eq!(code_name(b"0"), "OK");
        assert_eq!(code_name(b"3"), "INVALID_ARGUMENT");
        assert_eq!(code_name(b"16"), "UNAUTHENTICATED");
        assert_eq!(code_name(b"17"), "UNKNOWN");
        assert_eq!(code_name(b"x"), "UNKNOWN");
    }

    #[test]
    fn methods_come_from_descriptors_and_other_paths_are_unknown() {
        let file = prost_types::FileDescriptorProto {
            name: Some("t.proto".into()),
            package: Some("t.v1".into()),
            service: vec![prost_types::ServiceDescriptorProto {
                name: Some("S".into()),
                method: vec![
                    prost_types::MethodDescriptorProto { name: Some("Get".into()), ..Default::default() },
                    prost_types::MethodDescriptorProto {
                        name: Some("Watch".into()),
                        server_streaming: Some(true),
                        ..Default::default()
                    },
                ],
                ..Default::default()
            }],
            ..Default::default()
        };
        let set = prost_types::FileDescriptorSet { file: vec![file] }.encode_to_vec();
        let methods = GrpcMethods::from_descriptor_sets(&[&set]).unwrap();
        assert_eq!(methods.len(), 2);
        let get = methods.labels("/t.v1.S/Get");
        assert_eq!((get.service.as_str(), get.method.as_str(), get.kind), ("t.v1.S", "Get", "unary"));
        assert_eq!(methods.labels("/t.v1.S/Watch").kind, "server_stream");
        assert_eq!(methods.labels("/t.v1.S/Nope").service, "unknown");
        assert!(GrpcMethods::from_descriptor_sets(&[b"\xff\xff"]).is_err());
    }
}
