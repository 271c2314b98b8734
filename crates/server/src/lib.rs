//! The gRPC face of bridge-ope: thin tonic services over the store, the ingest crate, the model
//! registry and the rollout engine, plus the standard health and reflection services.
//!
//! Handlers validate, convert to domain types, call the domain and convert back; domain errors
//! become statuses in one place ([`ApiError`]). CPU-heavy work (MCAP decoding, rollouts) runs on
//! the blocking pool behind a semaphore, never on the async workers.
//!
//! Every call passes [`AuthLayer`] first: with tokens configured ([`Security::authentication`])
//! it admits only calls whose bearer token has the role the method needs (see [`auth`]), and the
//! handlers record the caller on what it creates; without tokens the service is open.
//!
//! With [`Security::tls`] every connection is TLS (see `ope-tls`), optionally requiring client
//! certificates; the bearer tokens then travel encrypted.
//!
//! Every call also passes the metrics layer of `ope-metrics` (outermost, so that refused calls
//! count too), and the evaluation handlers count queue depth, rollouts and sampled transitions
//! into the [`Metrics`] given to [`serve`]; whether anyone scrapes them is the assembly's choice.
//!
//! Training workers are not part of the server: the service assembly (`ope-service`) runs one
//! beside it and says through the `ready` future of [`serve`] when it has started.
//!
//! ```no_run
//! # async fn run() -> Result<(), Box<dyn std::error::Error>> {
//! let store = ope_store::Store::open("data/bridge-ope.db", Default::default()).await?;
//! let listener = tokio::net::TcpListener::bind("127.0.0.1:50051").await?;
//! let shutdown = async { let _ = tokio::signal::ctrl_c().await; };
//! let security = ope_server::Security::default(); // open: keep it on loopback
//! let metrics = ope_metrics::Metrics::new();
//! ope_server::serve(listener, store, ope_server::Limits::default(), security, metrics, async {}, shutdown).await?;
//! # Ok(()) }
//! ```
#![deny(missing_docs)]

pub mod auth;
mod convert;
mod counting;
mod datasets;
mod error;
mod evaluation;
mod running;
mod sharded;
mod spill;
mod state;
mod tls;
mod training;

use std::{future::Future, sync::Arc, time::Duration};

use ope_metrics::{GrpcMethods, Metrics};
use ope_proto::v1::{
    dataset_service_server::DatasetServiceServer, evaluation_service_server::EvaluationServiceServer,
    training_service_server::TrainingServiceServer,
};
use ope_store::Store;
use tokio::net::TcpListener;
use tokio_stream::wrappers::TcpListenerStream;
use tonic_health::ServingStatus;

pub use auth::{AuthLayer, Authentication, Role, Tokens, TokensError};
pub use error::ApiError;
pub(crate) use state::AppState;

/// Configurable limits on requests.
#[derive(Debug, Clone)]
pub struct Limits {
    /// Largest gRPC message accepted, in bytes.
    pub max_message_bytes: usize,
    /// Largest upload, in bytes of its payload (the MCAP chunks, or the encoded Step batches).
    pub max_upload_bytes: usize,
    /// Largest dataset, in steps.
    pub max_dataset_steps: usize,
    /// Largest dataset, in bytes of its decoded columns (as stored: its `size_bytes`), which a
    /// compressed MCAP file or steps that leave out `next_observation` can make larger than
    /// the upload.
    pub max_dataset_bytes: usize,
    /// Largest horizon of an evaluation.
    pub max_horizon: u32,
    /// Most rollouts of one evaluation.
    pub max_rollouts: u64,
    /// Streams one client connection may hold open at once (HTTP/2 `SETTINGS_MAX_CONCURRENT_STREAMS`):
    /// a client opens more only as earlier ones end, so one connection cannot hold unbounded
    /// server tasks.
    pub max_streams_per_connection: u32,
    /// Loaded models kept in memory for later evaluations; beyond them the least recently used is
    /// dropped (and loaded again from the store when asked for).
    pub model_cache_size: usize,
    /// Evaluations that run at the same time; more wait for a slot.
    pub max_concurrent_evaluations: usize,
    /// Evaluations that may wait for a slot; beyond them a new one gets `RESOURCE_EXHAUSTED` with
    /// a `retry-after` hint. 0: none waits.
    pub max_queued_evaluations: usize,
    /// Threads one model's sampler may use per step (samples do not depend on it).
    pub sampler_threads: usize,
    /// How long a remote policy may take to answer one batch of observations.
    pub remote_policy_timeout: Duration,
    /// Where MCAP and NPZ uploads are held while they arrive (as unnamed files, so nothing is
    /// left behind): up to `max_upload_bytes` of disk per upload in progress, instead of memory.
    pub spill_dir: std::path::PathBuf,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_message_bytes: 64 << 20,
            max_upload_bytes: 2 << 30,
            max_dataset_steps: 20_000_000,
            max_dataset_bytes: 4 << 30,
            max_horizon: 10_000,
            max_rollouts: 1_000_000,
            max_streams_per_connection: 200,
            model_cache_size: 16,
            max_concurrent_evaluations: 2,
            max_queued_evaluations: 16,
            sampler_threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            remote_policy_timeout: Duration::from_secs(60),
            spill_dir: std::env::temp_dir(),
        }
    }
}

/// Who may connect and call.
#[derive(Debug, Clone, Default)]
pub struct Security {
    /// Bearer tokens with roles, checked on every call of the API; `None` leaves the service
    /// open to anyone who can reach it, which is safe only on a loopback address.
    pub authentication: Option<Authentication>,
    /// TLS on every connection, health and reflection included (made by
    /// `ope_tls::server_config`: the certificate follows its files; with a client CA, mutual
    /// TLS); `None`: plain text, so tokens and data cross the network readable by anyone on the
    /// path.
    pub tls: Option<Arc<tokio_rustls::rustls::ServerConfig>>,
}

/// Why the server stopped with an error.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServeError {
    /// The transport failed.
    #[error("gRPC transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The reflection service could not be built from the descriptors.
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The metrics layer could not read the methods from the descriptors.
    #[error(transparent)]
    Metrics(#[from] ope_metrics::MetricsError),
    /// The store failed before serving began.
    #[error("store: {0}")]
    Store(#[from] ope_store::StoreError),
}

/// The methods of every service [`serve`] serves (the API, health, reflection v1 and v1alpha),
/// for the metrics layer's labels.
pub fn served_methods() -> Result<GrpcMethods, ope_metrics::MetricsError> {
    GrpcMethods::from_descriptor_sets(&[
        ope_proto::FILE_DESCRIPTOR_SET,
        tonic_health::pb::FILE_DESCRIPTOR_SET,
        tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET,
        tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET,
    ])
}

/// Serves the API on `listener` until `shutdown` completes. Health reports NOT_SERVING until
/// `ready` completes (the assembly's signal that what runs beside the server, such as a worker,
/// has started) and the store answers; the store's migrations already ran when it was opened.
/// Calls, evaluation queue depth, rollouts and sampled transitions are counted into `metrics`.
#[allow(clippy::too_many_arguments)]
pub async fn serve(
    listener: TcpListener,
    store: Store,
    limits: Limits,
    security: Security,
    metrics: Metrics,
    ready: impl Future<Output = ()> + Send + 'static,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ServeError> {
    let (health, health_service) = tonic_health::server::health_reporter();
    let names = [
        <DatasetServiceServer<datasets::Datasets> as tonic::server::NamedService>::NAME,
        <TrainingServiceServer<training::Training> as tonic::server::NamedService>::NAME,
        <EvaluationServiceServer<evaluation::Evaluations> as tonic::server::NamedService>::NAME,
    ];
    for name in ["".to_string()].into_iter().chain(names.iter().map(|n| n.to_string())) {
        health.set_service_status(name, ServingStatus::NotServing).await;
    }

    // Evaluations run in the server that accepted them: what a stopped server was running is
    // lost, and is marked so before anyone can wait on it.
    let abandoned = store
        .fail_running_evaluations(
            "the server stopped while the evaluation ran; retry it (with its request_id, the retry runs it again)",
            tonic::Code::Unavailable as i32,
        )
        .await?;
    if abandoned > 0 {
        tracing::warn!(evaluations = abandoned, "evaluations a stopped server was running are marked failed");
    }
    let max = limits.max_message_bytes;
    let methods = served_methods()?;
    let state = AppState::new(store.clone(), limits, metrics.clone());
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(ope_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let router = tonic::transport::Server::builder()
        .max_concurrent_streams(state.limits.max_streams_per_connection.max(1))
        .layer(metrics.grpc_layer(methods))
        .layer(AuthLayer::new(security.authentication))
        .add_service(health_service)
        .add_service(reflection().build_v1()?)
        .add_service(reflection().build_v1alpha()?)
        .add_service(
            DatasetServiceServer::new(datasets::Datasets { state: state.clone() })
                .max_decoding_message_size(max)
                .max_encoding_message_size(max),
        )
        .add_service(
            TrainingServiceServer::new(training::Training { state: state.clone() })
                .max_decoding_message_size(max)
                .max_encoding_message_size(max),
        )
        .add_service(
            EvaluationServiceServer::new(evaluation::Evaluations { state })
                .max_decoding_message_size(max)
                .max_encoding_message_size(max),
        );

    let readiness = {
        let health = health.clone();
        async move {
            ready.await;
            match store.ping().await {
                Ok(()) => {
                    for name in ["".to_string()].into_iter().chain(names.iter().map(|n| n.to_string())) {
                        health.set_service_status(name, ServingStatus::Serving).await;
                    }
                    tracing::info!("ready");
                }
                Err(e) => tracing::error!(error = %e, "the store does not answer; staying NOT_SERVING"),
            }
        }
    };
    tokio::spawn(readiness);

    tracing::info!(address = ?listener.local_addr().ok(), "serving");
    let result = match security.tls {
        Some(tls) => router.serve_with_incoming_shutdown(tls::incoming(listener, tls), shutdown).await,
        None => router.serve_with_incoming_shutdown(TcpListenerStream::new(listener), shutdown).await,
    };
    result.map_err(ServeError::from)
}
