//! Shared helpers of the end-to-end tests: a real server on port 0 over a temporary database,
//! and thin wrappers over the generated gRPC clients.
#![allow(missing_docs)]

use std::{collections::BTreeMap, io::Cursor, net::SocketAddr, path::PathBuf, time::Duration};

use futures::StreamExt;
use ope_core::{Dataset, MlpPolicy};
use ope_envs::LinearGaussian;
use ope_proto::v1::{
    self as pb, dataset_service_client::DatasetServiceClient, evaluation_service_client::EvaluationServiceClient,
    training_service_client::TrainingServiceClient,
};
use ope_server::ServeOptions;
use ope_worker::WorkerConfig;
use tonic::{transport::Channel, Status};

/// A running service; dropping it stops the server.
pub struct TestService {
    pub address: SocketAddr,
    pub channel: Channel,
    pub database: PathBuf,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    handle: Option<tokio::task::JoinHandle<Result<(), ope_server::ServeError>>>,
    _dir: tempfile::TempDir,
}

/// A worker that claims fast and gives up a dead owner's job after two seconds.
pub fn fast_worker(id: &str) -> WorkerConfig {
    WorkerConfig {
        worker_id: id.to_string(),
        lease: Duration::from_secs(2),
        heartbeat_interval: Duration::from_millis(200),
        poll_interval: Duration::from_millis(50),
    }
}

pub async fn start(options: ServeOptions) -> TestService {
    let dir = tempfile::tempdir().expect("temporary folder");
    let database = dir.path().join("test.db");
    let store = ope_store::Store::open(&database.to_string_lossy(), Default::default()).await.expect("open store");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.expect("bind port 0");
    let address = listener.local_addr().expect("local address");
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let handle = tokio::spawn(ope_server::serve(listener, store, options, async move {
        let _ = stopped.await;
    }));
    let channel = Channel::from_shared(format!("http://{address}")).expect("uri").connect().await.expect("connect");
    TestService { address, channel, database, stop: Some(stop), handle: Some(handle), _dir: dir }
}

/// A service with an in-process worker.
pub async fn start_with_worker() -> TestService {
    start(ServeOptions { worker: Some(fast_worker("test-worker")), ..Default::default() }).await
}

impl TestService {
    pub fn datasets(&self) -> DatasetServiceClient<Channel> {
        DatasetServiceClient::new(self.channel.clone())
    }

    pub fn training(&self) -> TrainingServiceClient<Channel> {
        TrainingServiceClient::new(self.channel.clone())
    }

    pub fn evaluation(&self) -> EvaluationServiceClient<Channel> {
        EvaluationServiceClient::new(self.channel.clone())
    }

    /// Stops the server and waits for it (and its worker) to finish.
    pub async fn shutdown(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(handle) = self.handle.take() {
            handle.await.expect("server task").expect("server result");
        }
    }
}

impl Drop for TestService {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

/// The demo linear-Gaussian system's logged dataset.
pub fn demo_dataset(episodes: usize, seed: u64) -> Dataset {
    let mut behavior = LinearGaussian::demo_policies().behavior.to_mlp().expect("behaviour policy");
    ope_envs::generate_dataset(&LinearGaussian::demo(), &mut behavior, episodes, seed).expect("generate")
}

pub fn mcap_bytes(dataset: &Dataset) -> Vec<u8> {
    let metadata = BTreeMap::from([("name".to_string(), "lg-test".to_string()), ("origin".to_string(), "tests".to_string())]);
    let mut out = Cursor::new(Vec::new());
    ope_ingest::write_mcap(dataset, &metadata, &mut out).expect("write mcap");
    out.into_inner()
}

fn header(format: pb::DatasetFormat, name: &str) -> pb::UploadDatasetRequest {
    pb::UploadDatasetRequest {
        payload: Some(pb::upload_dataset_request::Payload::Header(pb::DatasetHeader {
            name: name.to_string(),
            description: String::new(),
            format: format as i32,
            metadata: Default::default(),
        })),
    }
}

pub async fn upload_mcap(service: &TestService, name: &str, bytes: &[u8]) -> Result<pb::Dataset, Status> {
    let mut messages = vec![header(pb::DatasetFormat::Mcap, name)];
    messages.extend(
        bytes.chunks(64 * 1024).map(|c| pb::UploadDatasetRequest { payload: Some(pb::upload_dataset_request::Payload::McapChunk(c.to_vec())) }),
    );
    service.datasets().upload_dataset(tokio_stream::iter(messages)).await.map(|r| r.into_inner())
}

pub async fn upload_steps(service: &TestService, name: &str, steps: Vec<pb::Step>) -> Result<pb::Dataset, Status> {
    let messages = vec![
        header(pb::DatasetFormat::Steps, name),
        pb::UploadDatasetRequest { payload: Some(pb::upload_dataset_request::Payload::Steps(pb::StepBatch { steps })) },
    ];
    service.datasets().upload_dataset(tokio_stream::iter(messages)).await.map(|r| r.into_inner())
}

pub fn gaussian_job(dataset_id: i64, steps: u32, seed: u64) -> pb::CreateTrainingJobRequest {
    pb::CreateTrainingJobRequest {
        dataset_id,
        kind: pb::ModelKind::Gaussian as i32,
        hyperparameters: Some(pb::create_training_job_request::Hyperparameters::Gaussian(pb::GaussianHyperparameters {
            hidden_sizes: vec![64, 64],
            steps: Some(steps),
            eval_every: Some(100),
            checkpoint_every: Some(200),
            ..Default::default()
        })),
        seed,
        ..Default::default()
    }
}

/// Follows a job through `WatchJob` and returns every event.
pub async fn watch(service: &TestService, job: i64) -> Vec<pb::JobEvent> {
    let mut stream = service.training().watch_job(pb::WatchJobRequest { id: job }).await.expect("watch").into_inner();
    let mut events = Vec::new();
    while let Some(event) = stream.next().await {
        let event = event.expect("watch event");
        let done = event.r#final;
        events.push(event);
        if done {
            break;
        }
    }
    events
}

pub fn request(model_id: i64, name: &str, policy: &MlpPolicy, horizon: u32, rollouts: u32, seed: u64) -> pb::EvaluatePolicyRequest {
    pb::EvaluatePolicyRequest {
        model_id,
        policy: Some(ope_server::policy_message(name, policy)),
        horizon,
        gamma: 1.0,
        rollouts,
        seed,
        confidence_level: 0.95,
        ..Default::default()
    }
}

/// Runs `EvaluatePolicy` to the end; returns the progress messages seen and the final estimate.
pub async fn evaluate(service: &TestService, request: pb::EvaluatePolicyRequest) -> Result<(Vec<pb::EvaluationProgress>, pb::ValueEstimate, i64), Status> {
    let mut stream = service.evaluation().evaluate_policy(request).await?.into_inner();
    let mut progress = Vec::new();
    while let Some(message) = stream.next().await {
        let message = message?;
        match message.event {
            Some(pb::evaluate_policy_response::Event::Progress(p)) => progress.push(p),
            Some(pb::evaluate_policy_response::Event::Estimate(e)) => return Ok((progress, e, message.evaluation_id)),
            None => {}
        }
    }
    Err(Status::internal("the stream ended without an estimate"))
}
