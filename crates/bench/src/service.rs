//! The service under test: a remote one by URL, or one started in this process on a fresh database.

use std::time::Duration;

use ope_client::Client;
use ope_service::{Limits, RunningService, ServiceConfig, WorkerConfig};

use crate::BenchError;

/// A connection to the service, with the in-process service when the harness started it.
pub struct Service {
    /// The client.
    pub client: Client,
    /// `in-process` or the URL.
    pub description: String,
    local: Option<RunningService>,
}

impl Service {
    /// Connects to a running service.
    pub async fn connect(url: &str) -> Result<Service, BenchError> {
        let client = Client::connect(url).await?;
        Ok(Service { client, description: url.to_string(), local: None })
    }

    /// Starts the service with its training worker on a fresh SQLite file in a temporary folder,
    /// listening on a free loopback port; its sampler uses `sampler_threads` (default: every core).
    pub async fn start_in_process(sampler_threads: Option<usize>) -> Result<Service, BenchError> {
        // A short poll interval: the worker otherwise idles half a second before each job.
        let worker = WorkerConfig { poll_interval: Duration::from_millis(50), ..Default::default() };
        let mut limits = Limits::default();
        limits.sampler_threads = sampler_threads.unwrap_or(limits.sampler_threads).max(1);
        let local = ope_service::start(ServiceConfig { worker: Some(worker), limits, ..Default::default() }).await?;
        Ok(Service { client: local.client().clone(), description: "in-process".into(), local: Some(local) })
    }

    /// Whether this process runs the service (so its peak memory is the service's).
    pub fn in_process(&self) -> bool {
        self.local.is_some()
    }

    /// Stops an in-process service and waits for its worker; a remote one is left running.
    pub async fn shutdown(self) -> Result<(), BenchError> {
        if let Some(local) = self.local {
            local.shutdown().await?;
        }
        Ok(())
    }
}
