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
        ..Default::default()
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

/// The status a call that must fail answered with.
pub fn status_of<T: std::fmt::Debug>(result: Result<T, impl Failure>) -> Status {
    result.expect_err("the request must fail").status().clone()
}

/// Asserts that a call failed with `code` and a message that mentions every one of `needles`.
pub fn assert_status<T: std::fmt::Debug>(result: Result<T, impl Failure>, code: tonic::Code, needles: &[&str]) {
    let status = status_of(result);
    assert_eq!(status.code(), code, "unexpected code for: {}", status.message());
    for needle in needles {
        assert!(status.message().contains(needle), "message {:?} should mention {needle:?}", status.message());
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

/// One stored value, floats by their bits, so that equal snapshots mean bit-identical data.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Stored {
    Null,
    Integer(i64),
    Real(u64),
    Text(String),
    Blob(Vec<u8>),
}

/// Every row of every table of the service's database (the id counters included, sqlx's own
/// migration table left out), in a fixed order: two snapshots are equal when nothing stored changed.
pub async fn stored_rows(service: &RunningService) -> BTreeMap<String, Vec<Vec<Stored>>> {
    use sqlx::{sqlite::SqliteConnectOptions, Row, TypeInfo, ValueRef};
    let options = SqliteConnectOptions::new().filename(service.database()).read_only(true);
    let pool = sqlx::SqlitePool::connect_with(options).await.expect("open the database read-only");
    let tables: Vec<String> = sqlx::query_scalar(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name <> '_sqlx_migrations' ORDER BY name",
    )
    .fetch_all(&pool)
    .await
    .unwrap();
    let mut snapshot = BTreeMap::new();
    for table in tables {
        let sql = format!("SELECT * FROM \"{table}\"");
        let mut rows: Vec<Vec<Stored>> = sqlx::query(sqlx::AssertSqlSafe(sql))
            .fetch_all(&pool)
            .await
            .unwrap()
            .iter()
            .map(|row| {
                (0..row.len())
                    .map(|i| {
                        let raw = row.try_get_raw(i).unwrap();
                        if raw.is_null() {
                            return Stored::Null;
                        }
                        match raw.type_info().name() {
                            "INTEGER" => Stored::Integer(row.get(i)),
                            "REAL" => Stored::Real(row.get::<f64, _>(i).to_bits()),
                            "TEXT" => Stored::Text(row.get(i)),
                            _ => Stored::Blob(row.get(i)),
                        }
                    })
                    .collect()
            })
            .collect();
        rows.sort_by(|a, b| format!("{a:?}").cmp(&format!("{b:?}")));
        snapshot.insert(table, rows);
    }
    pool.close().await;
    snapshot
}

/// Every `Get*` and `List*` call of the API answers, for every stored dataset, job, model and
/// evaluation.
pub async fn reads_work(client: &Client) {
    for dataset in client.list_datasets().await.expect("ListDatasets") {
        client.datasets().get_dataset(pb::GetDatasetRequest { id: dataset.id }).await.expect("GetDataset");
    }
    let jobs = client.training().list_jobs(pb::ListJobsRequest::default()).await.expect("ListJobs").into_inner();
    for job in jobs.jobs {
        client.training().get_job(pb::GetJobRequest { id: job.id }).await.expect("GetJob");
    }
    for model in client.list_models().await.expect("ListModels") {
        client.training().get_model(pb::GetModelRequest { id: model.id }).await.expect("GetModel");
    }
    let evaluations = client
        .evaluation()
        .list_evaluations(pb::ListEvaluationsRequest::default())
        .await
        .expect("ListEvaluations")
        .into_inner();
    for evaluation in evaluations.evaluations {
        client
            .evaluation()
            .get_evaluation(pb::GetEvaluationRequest { id: evaluation.id })
            .await
            .expect("GetEvaluation");
    }
}
