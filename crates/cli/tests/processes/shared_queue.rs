//! Several `bridge-ope worker` processes on one database share its job queue: every job is
//! claimed by exactly one of them, once, and ends with one model; each worker does some of the
//! work. (SQLite: the workers take turns at the write lock; a claim is one transaction. Postgres:
//! a claim locks the job it takes and skips jobs another claimer holds.) The same test runs on
//! each backend.

use std::collections::{BTreeMap, BTreeSet};

use ope_client::Client;
use ope_envs::LinearGaussian;
use ope_proto::v1 as pb;

use crate::process::Process;

const JOBS: u64 = 8;

fn gaussian_job(dataset_id: i64, seed: u64) -> pb::CreateTrainingJobRequest {
    pb::CreateTrainingJobRequest {
        dataset_id,
        kind: pb::ModelKind::Gaussian as i32,
        hyperparameters: Some(pb::create_training_job_request::Hyperparameters::Gaussian(
            pb::GaussianHyperparameters { hidden_sizes: vec![16], steps: Some(300), ..Default::default() },
        )),
        seed,
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_worker_processes_share_the_queue_without_double_claims() {
    let dir = tempfile::tempdir().unwrap();
    let database = dir.path().join("db.sqlite");
    two_workers_share_the_queue(&dir, database.to_str().unwrap()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_worker_processes_share_a_postgres_queue_without_double_claims() {
    let Some(database) = ope_testing::fresh_postgres_database().await else {
        eprintln!("{} is not set: the Postgres case is not run", ope_testing::POSTGRES_VARIABLE);
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    two_workers_share_the_queue(&dir, &database).await;
}

/// A server without a worker and two worker processes on `database`, eight jobs.
async fn two_workers_share_the_queue(dir: &tempfile::TempDir, database: &str) {
    let mut serve = Process::spawn(
        &["serve", "--no-worker", "--listen", "127.0.0.1:0", "--database", database],
        dir.path().join("serve.log"),
    );
    let client = Client::connect(&format!("http://{}", serve.served_address().await)).await.unwrap();
    let workers: Vec<Process> = ["worker-a", "worker-b"]
        .iter()
        .map(|name| {
            let args = ["worker", "--database", database, "--worker-id", name, "--lease-seconds", "5"];
            Process::spawn(&args, dir.path().join(format!("{name}.log")))
        })
        .collect();

    // Both polling before any job is queued, so that neither finds the queue to itself.
    let started = std::time::Instant::now();
    while !workers.iter().all(|w| w.logged().iter().any(|f| f["message"] == "worker started")) {
        assert!(started.elapsed() < crate::process::STUCK, "the workers did not start");
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }

    let mut behavior = LinearGaussian::demo_policies().behavior.to_mlp().unwrap();
    let dataset = ope_envs::generate_dataset(&LinearGaussian::demo(), &mut behavior, 30, 1).unwrap();
    let bytes = ope_client::mcap_bytes(&dataset, &Default::default()).unwrap();
    let uploaded = client.upload_mcap("lg", "", &bytes).await.unwrap();
    let mut jobs = Vec::new();
    for seed in 0..JOBS {
        jobs.push(client.create_training_job(gaussian_job(uploaded.id, seed)).await.unwrap().id);
    }
    let mut models = BTreeSet::new();
    for &job in &jobs {
        let done = tokio::time::timeout(crate::process::STUCK, client.watch_job(job, |_| {})).await;
        let done = done.unwrap_or_else(|_| panic!("job {job} did not end")).unwrap();
        assert_eq!(done.state, pb::JobState::Succeeded as i32, "job {job}: {}", done.error);
        assert_eq!(done.attempts, 1, "job {job} was claimed {} times", done.attempts);
        models.insert(done.model_id.unwrap());
    }
    assert_eq!(models.len(), JOBS as usize, "one model per job");

    // Who claimed what, from the workers' own logs.
    let mut claims: BTreeMap<String, Vec<&str>> = BTreeMap::new();
    let names = ["worker-a", "worker-b"];
    for (worker, name) in workers.iter().zip(names) {
        for fields in worker.logged() {
            if fields["message"] == "claimed job" {
                claims.entry(fields["job"].as_str().unwrap().to_string()).or_default().push(name);
            }
        }
    }
    assert_eq!(claims.len(), JOBS as usize, "every job claimed: {claims:?}");
    assert!(claims.values().all(|by| by.len() == 1), "a job claimed twice: {claims:?}");
    for name in names {
        assert!(claims.values().any(|by| by[0] == name), "{name} claimed nothing: {claims:?}");
    }

    // An evaluation split into shards, which the server and both worker processes may claim.
    let model_id = *models.iter().next().unwrap();
    let (name, linear) = &LinearGaussian::demo_policies().targets[0];
    let request = pb::EvaluatePolicyRequest {
        model_id,
        policy: Some(ope_client::policy_message(name, &linear.to_mlp().unwrap())),
        horizon: 20,
        rollouts: 800,
        seed: 1,
        shards: Some(4),
        ..Default::default()
    };
    let evaluated = client.evaluate(request, |_| {}).await.expect("sharded evaluation");
    assert_eq!(evaluated.estimate.rollouts, 800);
    let store = ope_store::Store::open(database, Default::default()).await.unwrap();
    let ran = store.shard_workers(ope_store::EvaluationId(evaluated.evaluation_id)).await.unwrap();
    assert_eq!(ran.len(), 4, "{ran:?}");
    assert!(ran.iter().all(|(_, worker)| worker.is_some()), "every shard was run by someone: {ran:?}");
    drop(client);
    drop(workers);
    serve.terminate();
}
