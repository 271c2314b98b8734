//! Prometheus metrics of the bridge-ope service, counted at the service's edge (the gRPC layer,
//! the evaluation handlers, the worker's job loop, the store's observer) and never inside the
//! science crates.
//!
//! One [`Metrics`] is one registry: the service assembly makes one per service it starts, so two
//! services in one process (tests, the benchmark) never mix their counts. It is cheap to clone;
//! every clone counts into the same registry.
//!
//! - [`GrpcMetricsLayer`] is the tower layer around the tonic server: calls and their latency by
//!   service, method, type and status code.
//! - [`serve`] answers `GET /metrics` in the Prometheus text format on its own listener
//!   ([`bind`]), refreshing the job gauges from the store at each scrape.
//!
//! What is exported, and what each number means, is listed in the crate's README.
//!
//! ```no_run
//! # async fn run(store: ope_store::Store) -> Result<(), ope_metrics::MetricsError> {
//! let metrics = ope_metrics::Metrics::new();
//! let store = store.with_observer(metrics.store_observer());
//! let listener = ope_metrics::bind("127.0.0.1:9464".parse().unwrap()).await?;
//! ope_metrics::serve(listener, metrics, Some(store), std::future::pending()).await;
//! # Ok(()) }
//! ```
#![deny(missing_docs)]

mod endpoint;
mod grpc;

use std::{net::SocketAddr, sync::Arc, time::Duration};

use ope_store::{JobState, Store, StoreObserver};
use prometheus::{Encoder, HistogramOpts, HistogramVec, IntCounterVec, IntGaugeVec, Opts, Registry};

pub use endpoint::{bind, serve};
pub use grpc::{GrpcMethods, GrpcMetrics, GrpcMetricsLayer, MeteredBody, ResponseFuture};
/// The handle types the counting code holds (cheap clones of one registered metric).
pub use prometheus::{IntCounter, IntGauge};

/// Why metrics could not be set up.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MetricsError {
    /// The metrics address could not be bound.
    #[error("binding the metrics endpoint {address}: {source}")]
    Bind {
        /// The address (`--metrics-addr`).
        address: SocketAddr,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A file descriptor set of the served gRPC services could not be decoded.
    #[error("reading the gRPC method descriptors: {0}")]
    Descriptors(#[from] prost::DecodeError),
}

/// Buckets of the gRPC latency histogram, in seconds: from a millisecond for a unary call to an
/// hour for a stream that follows a training job or a long evaluation.
const RPC_BUCKETS: &[f64] =
    &[0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0, 900.0, 3600.0];
/// Buckets of the store latency histogram, in seconds.
const STORE_BUCKETS: &[f64] =
    &[0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0];

/// The service's metrics; cheap to clone, every clone counts into the same registry.
#[derive(Clone)]
pub struct Metrics {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Metrics").finish_non_exhaustive()
    }
}

struct Inner {
    registry: Registry,
    rpc_handled: IntCounterVec,
    rpc_seconds: HistogramVec,
    jobs: IntGaugeVec,
    refresh_errors: IntCounter,
    evaluations_waiting: IntGauge,
    evaluations_running: IntGauge,
    rollouts: IntCounter,
    transitions: IntCounter,
    training_steps: IntCounter,
    training_examples: IntCounter,
    jobs_ended: IntCounterVec,
    store_seconds: HistogramVec,
}

/// The labels of the gRPC metrics.
const RPC_LABELS: &[&str] = &["grpc_service", "grpc_method", "grpc_type", "grpc_code"];

impl Default for Metrics {
    fn default() -> Self {
        Metrics::new()
    }
}

impl Metrics {
    /// A fresh registry with every metric registered (at zero).
    pub fn new() -> Metrics {
        let registry = Registry::new();
        fn register<C: prometheus::core::Collector + Clone + 'static>(registry: &Registry, c: C) -> C {
            // The names are fixed and distinct and the registry is new: registering cannot fail.
            registry.register(Box::new(c.clone())).expect("metric names are distinct");
            c
        }
        let counter = |name: &str, help: &str| register(&registry, IntCounter::new(name, help).expect("valid metric"));
        let gauge = |name: &str, help: &str| register(&registry, IntGauge::new(name, help).expect("valid metric"));
        let inner = Inner {
            rpc_handled: register(
                &registry,
                IntCounterVec::new(
                    Opts::new("ope_grpc_server_handled_total", "gRPC calls completed, by method and status code."),
                    RPC_LABELS,
                )
                .expect("valid metric"),
            ),
            rpc_seconds: register(
                &registry,
                HistogramVec::new(
                    HistogramOpts::new(
                        "ope_grpc_server_handling_seconds",
                        "Time from a gRPC call's request headers to its final status, by method and status code \
                         (for a streaming call: the whole stream).",
                    )
                    .buckets(RPC_BUCKETS.to_vec()),
                    RPC_LABELS,
                )
                .expect("valid metric"),
            ),
            jobs: register(
                &registry,
                IntGaugeVec::new(
                    Opts::new("ope_jobs", "Training jobs in the store by state, read from the store at each scrape."),
                    &["state"],
                )
                .expect("valid metric"),
            ),
            refresh_errors: counter(
                "ope_metrics_refresh_errors_total",
                "Scrapes at which the job counts could not be read from the store (the gauges keep their last values).",
            ),
            evaluations_waiting: gauge(
                "ope_evaluations_waiting",
                "Evaluations waiting for a compute slot (the evaluation queue).",
            ),
            evaluations_running: gauge("ope_evaluations_running", "Evaluations holding a compute slot (in flight)."),
            rollouts: counter(
                "ope_evaluation_rollouts_total",
                "Monte Carlo rollouts completed by model-based and policy-set evaluations.",
            ),
            transitions: counter(
                "ope_evaluation_transitions_total",
                "Transitions sampled from learned models by evaluations (one per row of each model step).",
            ),
            training_steps: counter(
                "ope_training_steps_total",
                "Optimiser steps reported by training jobs on this process's workers.",
            ),
            training_examples: counter(
                "ope_training_examples_total",
                "Rows trained on by training attempts that finished with a model (the models' training_examples), \
                 counted when the model is stored.",
            ),
            jobs_ended: register(
                &registry,
                IntCounterVec::new(
                    Opts::new("ope_worker_jobs_ended_total", "Job runs of this process's workers, by how they ended."),
                    &["outcome"],
                )
                .expect("valid metric"),
            ),
            store_seconds: register(
                &registry,
                HistogramVec::new(
                    HistogramOpts::new("ope_store_operation_duration_seconds", "Duration of store operations.")
                        .buckets(STORE_BUCKETS.to_vec()),
                    &["operation"],
                )
                .expect("valid metric"),
            ),
            registry,
        };
        for state in JobState::ALL {
            inner.jobs.with_label_values(&[state.as_str()]).set(0);
        }
        Metrics { inner: Arc::new(inner) }
    }

    /// The tower layer that counts and times the gRPC calls of `methods`.
    pub fn grpc_layer(&self, methods: GrpcMethods) -> GrpcMetricsLayer {
        GrpcMetricsLayer::new(self.clone(), methods)
    }

    /// The store observer that fills the store latency histogram (for [`Store::with_observer`]).
    pub fn store_observer(&self) -> Arc<dyn StoreObserver> {
        Arc::new(StoreLatency(self.inner.store_seconds.clone()))
    }

    /// The gauge of evaluations waiting for a compute slot.
    pub fn evaluations_waiting(&self) -> IntGauge {
        self.inner.evaluations_waiting.clone()
    }

    /// The gauge of evaluations holding a compute slot.
    pub fn evaluations_running(&self) -> IntGauge {
        self.inner.evaluations_running.clone()
    }

    /// The counter of completed rollouts.
    pub fn rollouts(&self) -> IntCounter {
        self.inner.rollouts.clone()
    }

    /// The counter of transitions sampled from learned models.
    pub fn transitions(&self) -> IntCounter {
        self.inner.transitions.clone()
    }

    /// The counter of training steps.
    pub fn training_steps(&self) -> IntCounter {
        self.inner.training_steps.clone()
    }

    /// The counter of training examples.
    pub fn training_examples(&self) -> IntCounter {
        self.inner.training_examples.clone()
    }

    /// Counts one job run that ended with `outcome` (`succeeded`, `failed`, `cancelled`,
    /// `abandoned`).
    pub fn job_ended(&self, outcome: &str) {
        self.inner.jobs_ended.with_label_values(&[outcome]).inc();
    }

    /// Sets the job gauges from counts by state.
    pub fn set_job_counts(&self, counts: &[(JobState, u64)]) {
        for &(state, n) in counts {
            self.inner.jobs.with_label_values(&[state.as_str()]).set(i64::try_from(n).unwrap_or(i64::MAX));
        }
    }

    /// Reads what the gauges show from the store (the job counts); on failure the gauges keep
    /// their values and the refresh error counter counts it.
    pub async fn refresh(&self, store: &Store) {
        match store.job_counts().await {
            Ok(counts) => self.set_job_counts(&counts),
            Err(e) => {
                self.inner.refresh_errors.inc();
                tracing::warn!(error = %e, "metrics: could not count jobs by state");
            }
        }
    }

    /// Everything in the Prometheus text exposition format (version 0.0.4).
    pub fn render(&self) -> String {
        let mut out = Vec::new();
        prometheus::TextEncoder::new()
            .encode(&self.inner.registry.gather(), &mut out)
            .expect("the text encoder writes to memory");
        String::from_utf8(out).expect("the text format is UTF-8")
    }

    /// Counts one finished gRPC call.
    fn rpc_finished(&self, labels: &grpc::MethodLabels, code: &str, elapsed: Duration) {
        let values = [labels.service.as_str(), labels.method.as_str(), labels.kind, code];
        self.inner.rpc_handled.with_label_values(&values).inc();
        self.inner.rpc_seconds.with_label_values(&values).observe(elapsed.as_secs_f64());
    }
}

/// The store's observer: one histogram by operation.
struct StoreLatency(HistogramVec);

impl StoreObserver for StoreLatency {
    fn observe(&self, operation: &'static str, elapsed: Duration) {
        self.0.with_label_values(&[operation]).observe(elapsed.as_secs_f64());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fresh_registry_shows_every_job_state_at_zero_and_counts_what_it_is_told() {
        let metrics = Metrics::new();
        let text = metrics.render();
        for state in ["queued", "running", "succeeded", "failed", "cancelled"] {
            assert!(text.contains(&format!("ope_jobs{{state=\"{state}\"}} 0\n")), "{text}");
        }
        assert!(text.contains("ope_evaluation_rollouts_total 0\n"), "{text}");
        metrics.rollouts().inc_by(7);
        metrics.set_job_counts(&[(JobState::Running, 2)]);
        metrics.store_observer().observe("claim_job", Duration::from_millis(3));
        let text = metrics.render();
        assert!(text.contains("ope_evaluation_rollouts_total 7\n"), "{text}");
        assert!(text.contains("ope_jobs{state=\"running\"} 2\n"), "{text}");
        assert!(text.contains("ope_store_operation_duration_seconds_count{operation=\"claim_job\"} 1\n"), "{text}");
        assert!(
            text.contains("ope_store_operation_duration_seconds_bucket{operation=\"claim_job\",le=\"0.005\"} 1\n"),
            "{text}"
        );
        assert!(
            text.contains("ope_store_operation_duration_seconds_bucket{operation=\"claim_job\",le=\"0.0025\"} 0\n"),
            "{text}"
        );
    }

    #[test]
    fn two_registries_do_not_share_counts() {
        let (a, b) = (Metrics::new(), Metrics::new());
        a.transitions().inc_by(5);
        assert!(a.render().contains("ope_evaluation_transitions_total 5\n"));
        assert!(b.render().contains("ope_evaluation_transitions_total 0\n"));
    }
}
