//! Shared helpers of the end-to-end tests: the real service (`ope-service`) on port 0 over a
//! temporary database, called through the real client (`ope-client`).
#![allow(missing_docs)]

pub mod tls;

use std::{collections::BTreeMap, time::Duration};

use ope_client::{Client, ClientError};
use ope_core::{Dataset, MlpPolicy};
use ope_envs::LinearGaussian;
use ope_proto::v1 as pb;
use ope_service::{Limits, RunningService, ServiceConfig, WorkerConfig};
use tonic::Status;

/// A worker that claims fast and gives up a dead owner's job after two seconds.
pub fn fast_worker(id: &str) -> WorkerConfig {
    WorkerConfig {
        worker_id: id.to_string(),
        lease: Duration::from_secs(2),
        heartbeat_interval: Duration::from_millis(200),
        poll_interval: Duration::from_millis(50),
        cancel_check_interval: Duration::from_secs(1),
        max_job_attempts: ope_service::DEFAULT_MAX_JOB_ATTEMPTS,
    }
}

/// A service on a fresh temporary database; dropping it stops the server.
pub async fn start(limits: Limits, worker: Option<WorkerConfig>) -> RunningService {
    ope_service::start(ServiceConfig { limits, worker, ..Default::default() }).await.expect("start the service")
}

/// A service with an in-process worker.
pub async fn start_with_worker() -> RunningService {
    start(Limits::default(), Some(fast_worker("test-worker"))).await
}

/// The status a failed call answered with, from the client or from a generated stub.
pub trait Failure: std::fmt::Debug {
    fn status(&self) -> &Status;
}

impl Failure for Status {
    fn status(&self) -> &Status {
        self
    }
}

impl Failure for ClientError {
    fn status(&self) -> &Status {
        ClientError::status(self).unwrap_or_else(|| panic!("the call failed without a status: {self}"))
    }
}

/// The demo linear-Gaussian system's logged dataset.
pub fn demo_dataset(episodes: usize, seed: u64) -> Dataset {
    let mut behavior = LinearGaussian::demo_policies().behavior.to_mlp().expect("behaviour policy");
    ope_envs::generate_dataset(&LinearGaussian::demo(), &mut behavior, episodes, seed).expect("generate")
}

pub fn mcap_bytes(dataset: &Dataset) -> Vec<u8> {
    let metadata =
        BTreeMap::from([("name".to_string(), "lg-test".to_string()), ("origin".to_string(), "tests".to_string())]);
    ope_client::mcap_bytes(dataset, &metadata).expect("write mcap")
}

pub fn gaussian_job(dataset_id: i64, steps: u32, seed: u64) -> pb::CreateTrainingJobRequest {
    pb::CreateTrainingJobRequest {
        dataset_id,
        kind: pb::ModelKind::Gaussian as i32,
        hyperparameters: Some(pb::create_training_job_request::Hyperparameters::Gaussian(
            pb::GaussianHyperparameters {
                hidden_sizes: vec![64, 64],
                steps: Some(steps),
                eval_every: Some(100),
                checkpoint_every: Some(200),
                ..Default::default()
            },
        )),
        seed,
        ..Default::default()
    }
}

/// Follows a job through `WatchJob` and returns every state it reported, the final one last.
pub async fn watch(client: &Client, job: i64) -> Vec<pb::Job> {
    let mut seen = Vec::new();
    client.watch_job(job, |j| seen.push(j.clone())).await.expect("watch");
    seen
}

pub fn request(
    model_id: i64,
    name: &str,
    policy: &MlpPolicy,
    horizon: u32,
    rollouts: u32,
    seed: u64,
) -> pb::EvaluatePolicyRequest {
    pb::EvaluatePolicyRequest {
        model_id,
        policy: Some(ope_client::policy_message(name, policy)),
        horizon,
        gamma: 1.0,
        rollouts,
        seed,
        confidence_level: 0.95,
        ..Default::default()
    }
}

/// Runs `EvaluatePolicy` to the end; returns the progress messages seen, the final estimate and
/// the evaluation id.
pub async fn evaluate(
    client: &Client,
    request: pb::EvaluatePolicyRequest,
) -> Result<(Vec<pb::EvaluationProgress>, pb::ValueEstimate, i64), ClientError> {
    let mut progress = Vec::new();
    let evaluated = client.evaluate(request, |p| progress.push(*p)).await?;
    Ok((progress, evaluated.estimate, evaluated.evaluation_id))
}
