//! The service under test: a remote one by URL, or one started in this process on a fresh database.

use std::time::Duration;

use tokio::{sync::oneshot, task::JoinHandle};
use tonic::transport::Channel;

use crate::BenchError;

/// A running in-process service; it stops when [`Service::shutdown`] is called or it is dropped.
struct InProcess {
    stop: Option<oneshot::Sender<()>>,
    handle: JoinHandle<Result<(), ope_server::ServeError>>,
    // Keeps the temporary database alive as long as the service.
    _dir: tempfile::TempDir,
}

/// A connection to the service, with the in-process server when the harness started it.
pub struct Service {
    /// The gRPC channel.
    pub channel: Channel,
    /// `in-process` or the URL.
    pub description: String,
    local: Option<InProcess>,
}

impl Service {
    /// Connects to a running service.
    pub async fn connect(url: &str) -> Result<Service, BenchError> {
        let connect = |source| BenchError::Connect {
            url: url.to_string(),
            source,
        };
        let channel = Channel::from_shared(url.to_string())
            .map_err(|e| BenchError::Service(format!("bad URL {url:?}: {e}")))?
            .connect()
            .await
            .map_err(connect)?;
        Ok(Service {
            channel,
            description: url.to_string(),
            local: None,
        })
    }

    /// Starts the service with its training worker on a fresh SQLite file in a temporary folder,
    /// listening on a free loopback port.
    pub async fn start_in_process() -> Result<Service, BenchError> {
        let dir = tempfile::tempdir().map_err(BenchError::io(std::env::temp_dir()))?;
        let database = dir.path().join("bench.db");
        let store = ope_store::Store::open(&database.to_string_lossy(), Default::default())
            .await
            .map_err(|e| BenchError::Service(format!("opening {}: {e}", database.display())))?;
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .map_err(BenchError::io("127.0.0.1:0"))?;
        let address = listener.local_addr().map_err(BenchError::io("127.0.0.1:0"))?;
        let (stop, stopped) = oneshot::channel::<()>();
        // A short poll interval: the worker otherwise idles half a second before each job.
        let worker = ope_worker::WorkerConfig {
            poll_interval: Duration::from_millis(50),
            ..Default::default()
        };
        let options = ope_server::ServeOptions {
            worker: Some(worker),
            ..Default::default()
        };
        let handle = tokio::spawn(ope_server::serve(listener, store, options, async move {
            let _ = stopped.await;
        }));
        let url = format!("http://{address}");
        let channel = Channel::from_shared(url.clone())
            .map_err(|e| BenchError::Service(format!("bad URL {url:?}: {e}")))?
            .connect()
            .await
            .map_err(|source| BenchError::Connect { url, source })?;
        Ok(Service {
            channel,
            description: "in-process".into(),
            local: Some(InProcess {
                stop: Some(stop),
                handle,
                _dir: dir,
            }),
        })
    }

    /// Whether this process runs the service (so its peak memory is the service's).
    pub fn in_process(&self) -> bool {
        self.local.is_some()
    }

    /// Stops an in-process service and waits for its worker; a remote one is left running.
    pub async fn shutdown(mut self) -> Result<(), BenchError> {
        if let Some(mut local) = self.local.take() {
            if let Some(stop) = local.stop.take() {
                let _ = stop.send(());
            }
            local
                .handle
                .await
                .map_err(|e| BenchError::Service(format!("server task: {e}")))?
                .map_err(|e| BenchError::Service(e.to_string()))?;
        }
        Ok(())
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        if let Some(local) = self.local.as_mut() {
            if let Some(stop) = local.stop.take() {
                let _ = stop.send(());
            }
        }
    }
}
