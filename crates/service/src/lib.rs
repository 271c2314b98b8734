//! The bridge-ope service assembled in one place: the store, the gRPC server and a training
//! worker beside it. `bridge-ope serve` runs it as a process ([`serve`]); the demo, the benchmark
//! and the end-to-end tests start it inside their own process ([`start`]), on a fresh database in
//! a temporary folder or on a given file, and talk to it through [`ope_client`].
//!
//! Health stays NOT_SERVING until the worker (when there is one) has started and the store
//! answers.
//!
//! With [`ServiceConfig::metrics`] (`--metrics-addr`) the service also serves `GET /metrics` in
//! the Prometheus text format on that address (see `ope-metrics`); without it, the default, no
//! such port is opened. Each service counts into its own registry.
//!
//! ```no_run
//! # async fn run() -> Result<(), ope_service::ServiceError> {
//! // A fresh temporary database, a free loopback port, the default worker.
//! let service = ope_service::start(ope_service::ServiceConfig::default()).await?;
//! let datasets = service.client().list_datasets().await?;
//! println!("{} datasets at {}", datasets.len(), service.address());
//! service.shutdown().await?;
//! # Ok(()) }
//! ```
#![deny(missing_docs)]

use std::{future::Future, net::SocketAddr};

use ope_client::{Client, ClientError, ConnectOptions};
use ope_metrics::{Metrics, MetricsError};
use ope_server::ServeError;
use ope_store::{Store, StoreError};
use tokio::{
    net::TcpListener,
    sync::{oneshot, watch},
    task::JoinHandle,
};

/// Loading and checking the PEM files of the server's and the clients' TLS.
pub use ope_tls as tls;

pub use ope_server::{auth, Authentication, Limits, Role, Security, Tokens, TokensError};
pub use ope_store::{Backend, Durability, StoreOptions};
pub use ope_worker::{WorkerConfig, DEFAULT_MAX_JOB_ATTEMPTS};

/// How the service is assembled.
#[derive(Debug, Clone)]
pub struct ServiceConfig {
    /// The database: a SQLite file (created with its folder if missing) or a `postgres://` URL;
    /// `None`: a fresh SQLite file in a temporary folder, removed when the service is dropped.
    pub database: Option<String>,
    /// The address to listen on; port 0 picks a free one.
    pub listen: SocketAddr,
    /// The store's connection pool.
    pub store: StoreOptions,
    /// Request limits of the server.
    pub limits: Limits,
    /// The training worker run beside the server; `None` serves only (workers then run as
    /// separate processes on the same database).
    pub worker: Option<WorkerConfig>,
    /// Authentication of callers; the default is an open service.
    pub security: Security,
    /// Where to serve `GET /metrics` (Prometheus text format); `None`, the default: nowhere.
    /// Port 0 picks a free one ([`RunningService::metrics_address`] tells which).
    pub metrics: Option<SocketAddr>,
    /// How [`start`]'s own client connects (its token, when the service checks tokens; its TLS
    /// settings, trusting the server's CA, when the service has TLS).
    pub client: ConnectOptions,
}

impl Default for ServiceConfig {
    /// A fresh temporary database, a free loopback port, default limits and the default worker.
    fn default() -> Self {
        ServiceConfig {
            database: None,
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            store: StoreOptions::default(),
            limits: Limits::default(),
            worker: Some(WorkerConfig::default()),
            security: Security::default(),
            metrics: None,
            client: ConnectOptions::default(),
        }
    }
}

/// Why the service could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServiceError {
    /// The temporary folder for a fresh database could not be created.
    #[error("creating a temporary folder: {0}")]
    TempDir(std::io::Error),
    /// The database could not be opened or migrated.
    #[error("opening database {}: {source}", ope_store::Backend::redact(database))]
    Store {
        /// The SQLite file or Postgres URL.
        database: String,
        /// The store's error.
        source: StoreError,
    },
    /// The listen address could not be bound.
    #[error("binding {address}: {source}")]
    Bind {
        /// The address.
        address: SocketAddr,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The metrics endpoint could not be set up (its address could not be bound).
    #[error(transparent)]
    Metrics(#[from] MetricsError),
    /// The server failed.
    #[error(transparent)]
    Serve(#[from] ServeError),
    /// The in-process service could not be reached.
    #[error(transparent)]
    Connect(#[from] ClientError),
    /// The server or worker task panicked.
    #[error("service task: {0}")]
    Task(#[from] tokio::task::JoinError),
}

/// The database of a service: a given file or URL, or a fresh file in a temporary folder kept
/// alive here.
struct Database {
    location: String,
    _dir: Option<tempfile::TempDir>,
}

impl Database {
    fn new(given: Option<&str>) -> Result<Database, ServiceError> {
        Ok(match given {
            Some(location) => Database { location: location.to_owned(), _dir: None },
            None => {
                let dir = tempfile::tempdir().map_err(ServiceError::TempDir)?;
                let location = dir.path().join("bridge-ope.db").to_string_lossy().into_owned();
                Database { location, _dir: Some(dir) }
            }
        })
    }
}

async fn open_store(database: &str, options: StoreOptions, metrics: &Metrics) -> Result<Store, ServiceError> {
    let store = Store::open(database, options)
        .await
        .map_err(|source| ServiceError::Store { database: database.to_owned(), source })?;
    Ok(store.with_observer(metrics.store_observer()))
}

/// The metrics endpoint's listener, bound at start so that a bad address fails before serving.
async fn bind_metrics(address: Option<SocketAddr>) -> Result<Option<TcpListener>, ServiceError> {
    Ok(match address {
        Some(address) => Some(ope_metrics::bind(address).await?),
        None => None,
    })
}

/// What [`open`] made ready besides the database: the store, the gRPC and metrics listeners.
struct Opened {
    store: Store,
    listener: TcpListener,
    metrics: Metrics,
    metrics_listener: Option<TcpListener>,
}

async fn open(config: &ServiceConfig) -> Result<(Database, Opened), ServiceError> {
    let database = Database::new(config.database.as_deref())?;
    let metrics = Metrics::new();
    let store = open_store(&database.location, config.store.clone(), &metrics).await?;
    let listener = TcpListener::bind(config.listen)
        .await
        .map_err(|source| ServiceError::Bind { address: config.listen, source })?;
    let metrics_listener = bind_metrics(config.metrics).await?;
    Ok((database, Opened { store, listener, metrics, metrics_listener }))
}

/// Serves the metrics endpoint on its own task until the returned sender is dropped or sent to.
fn spawn_metrics(
    listener: Option<TcpListener>,
    metrics: &Metrics,
    store: &Store,
) -> (oneshot::Sender<()>, Option<JoinHandle<()>>) {
    let (stop, stopped) = oneshot::channel::<()>();
    let task = listener.map(|listener| {
        tokio::spawn(ope_metrics::serve(listener, metrics.clone(), Some(store.clone()), async move {
            let _ = stopped.await;
        }))
    });
    (stop, task)
}

/// Runs the server until `shutdown`, with the worker (if any) beside it; then stops the worker
/// and waits for it (a job in progress is left to its lease).
async fn run(
    opened: Opened,
    limits: Limits,
    security: Security,
    worker: Option<WorkerConfig>,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ServiceError> {
    let Opened { store, listener, metrics, metrics_listener } = opened;
    let (stop_metrics, metrics_task) = spawn_metrics(metrics_listener, &metrics, &store);
    let (stop_worker, worker_stopped) = watch::channel(false);
    let (started, worker_started) = oneshot::channel::<()>();
    // Without a worker the closure, and with it `started`, is dropped unused, which completes
    // `worker_started` at once: readiness then waits for the store alone.
    let worker = worker.map(|config| {
        let (store, metrics) = (store.clone(), metrics.clone());
        tokio::spawn(async move {
            let _ = started.send(());
            ope_worker::run_with_metrics(store, config, metrics, worker_stopped).await
        })
    });
    let ready = async move {
        let _ = worker_started.await;
    };
    let served = ope_server::serve(listener, store, limits, security, metrics, ready, shutdown).await;
    let _ = stop_worker.send(true);
    if let Some(worker) = worker {
        worker.await?;
    }
    let _ = stop_metrics.send(());
    if let Some(task) = metrics_task {
        task.await?;
    }
    Ok(served?)
}

/// Runs the service in this task until `shutdown` completes: the `bridge-ope serve` process.
pub async fn serve(config: ServiceConfig, shutdown: impl Future<Output = ()>) -> Result<(), ServiceError> {
    let (_database, opened) = open(&config).await?;
    run(opened, config.limits, config.security, config.worker, shutdown).await
}

/// Runs a training worker alone on `database` until `shutdown` completes: the
/// `bridge-ope worker` process, beside a server on the same database. With `metrics` it serves
/// `GET /metrics` there too (the worker's training and store metrics, and the job gauges).
pub async fn serve_worker(
    database: &str,
    store: StoreOptions,
    worker: WorkerConfig,
    metrics: Option<SocketAddr>,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ServiceError> {
    let registry = Metrics::new();
    let store = open_store(database, store, &registry).await?;
    let metrics_listener = bind_metrics(metrics).await?;
    let (stop_metrics, metrics_task) = spawn_metrics(metrics_listener, &registry, &store);
    let (stop, stopped) = watch::channel(false);
    let run = tokio::spawn(ope_worker::run_with_metrics(store, worker, registry, stopped));
    shutdown.await;
    let _ = stop.send(true);
    run.await?;
    let _ = stop_metrics.send(());
    if let Some(task) = metrics_task {
        task.await?;
    }
    Ok(())
}

/// Starts the service on its own tasks in this process and connects to it.
pub async fn start(config: ServiceConfig) -> Result<RunningService, ServiceError> {
    let (database, opened) = open(&config).await?;
    let address =
        opened.listener.local_addr().map_err(|source| ServiceError::Bind { address: config.listen, source })?;
    let metrics_address = match &opened.metrics_listener {
        Some(listener) => Some(listener.local_addr().map_err(|source| MetricsError::Bind {
            address: config.metrics.expect("a metrics listener has an address"),
            source,
        })?),
        None => None,
    };
    let scheme = if config.security.tls.is_some() { "https" } else { "http" };
    let (stop, stopped) = oneshot::channel::<()>();
    let task = tokio::spawn(run(opened, config.limits, config.security, config.worker, async move {
        let _ = stopped.await;
    }));
    let client = Client::connect_with(&format!("{scheme}://{address}"), &config.client).await?;
    Ok(RunningService { client, address, metrics_address, database, stop: Some(stop), task: Some(task) })
}

/// A service started by [`start`]; it stops when [`RunningService::shutdown`] is called or it is
/// dropped.
pub struct RunningService {
    client: Client,
    address: SocketAddr,
    metrics_address: Option<SocketAddr>,
    database: Database,
    stop: Option<oneshot::Sender<()>>,
    task: Option<JoinHandle<Result<(), ServiceError>>>,
}

impl RunningService {
    /// A client connected to the service.
    pub fn client(&self) -> &Client {
        &self.client
    }

    /// The address it listens on.
    pub fn address(&self) -> SocketAddr {
        self.address
    }

    /// The address of its metrics endpoint (`GET /metrics`), when [`ServiceConfig::metrics`] asked
    /// for one.
    pub fn metrics_address(&self) -> Option<SocketAddr> {
        self.metrics_address
    }

    /// Its database, a SQLite file or a Postgres URL (other processes' workers may open it too).
    pub fn database(&self) -> &str {
        &self.database.location
    }

    /// Stops the server, then the worker, and waits for both.
    pub async fn shutdown(mut self) -> Result<(), ServiceError> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        match self.task.take() {
            Some(task) => task.await?,
            None => Ok(()),
        }
    }
}

impl Drop for RunningService {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest};

    use super::*;

    async fn wait_until_serving(service: &RunningService) {
        let mut health = HealthClient::new(service.client().channel().clone());
        for _ in 0..200 {
            let status = health.check(HealthCheckRequest { service: String::new() }).await.unwrap().into_inner();
            if status.status() == ServingStatus::Serving {
                return;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        panic!("the service never reported SERVING");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn starts_on_a_temporary_database_and_stops() {
        let service = start(ServiceConfig::default()).await.unwrap();
        assert_ne!(service.address().port(), 0);
        wait_until_serving(&service).await;
        assert!(service.client().list_datasets().await.unwrap().is_empty());
        let database = std::path::PathBuf::from(service.database());
        assert!(database.exists());
        service.shutdown().await.unwrap();
        assert!(!database.exists(), "the temporary database goes with the service");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn serves_without_a_worker_on_a_given_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("nested/given.db");
        let location = path.to_str().unwrap().to_owned();
        let config = ServiceConfig { database: Some(location.clone()), worker: None, ..Default::default() };
        let service = start(config).await.unwrap();
        assert_eq!(service.database(), location);
        wait_until_serving(&service).await;
        service.shutdown().await.unwrap();
        assert!(path.exists(), "a given database is kept");
    }

    #[tokio::test]
    async fn reports_what_failed_to_open() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("file");
        std::fs::write(&file, "").unwrap();
        let config =
            ServiceConfig { database: Some(file.join("db").to_str().unwrap().to_owned()), ..Default::default() };
        let err = start(config).await.err().expect("a database under a file cannot be created");
        assert!(matches!(err, ServiceError::Store { .. }) && err.to_string().contains("file/db"), "{err}");
    }
}
