//! A worker that dies mid-job leaves the job to be claimed again once its lease expires; the next
//! worker resumes from the latest checkpoint and the job finishes.

use std::time::{Duration, Instant};

use ope_integration_tests as common;
use ope_proto::v1 as pb;
use ope_service::{Limits, RunningService};

async fn job(service: &RunningService, id: i64) -> pb::Job {
    service.client().training().get_job(pb::GetJobRequest { id }).await.expect("get job").into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_worker_leaves_its_job_to_the_next_one() {
    // No in-process worker: the workers below share the server's database, as separate
    // `bridge-ope worker` processes would.
    let service = common::start(Limits::default(), None).await;
    let dataset = service
        .client()
        .upload_mcap("restart", "", &common::mcap_bytes(&common::demo_dataset(40, 2)))
        .await
        .expect("upload");
    let created = service
        .client()
        .training()
        .create_training_job(common::gaussian_job(dataset.id, 4000, 9))
        .await
        .expect("job")
        .into_inner();

    let store = ope_store::Store::open(service.database(), Default::default()).await.expect("store");
    let (_keep_a, stop_a) = tokio::sync::watch::channel(false);
    let first = tokio::spawn(ope_worker::run(store.clone(), common::fast_worker("doomed"), stop_a));

    // Wait until the first worker has trained past a checkpoint.
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let j = job(&service, created.id).await;
        let step = j.progress.as_ref().map(|p| p.step).unwrap_or(0);
        if j.state == pb::JobState::Running as i32 && step >= 600 {
            break;
        }
        assert!(
            j.state != pb::JobState::Succeeded as i32,
            "the job finished before the worker could be killed; make it longer"
        );
        assert!(Instant::now() < deadline, "the first worker made no progress");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // Kill it: no clean shutdown, no release of the job; its heartbeats just stop.
    first.abort();
    let killed_at = job(&service, created.id).await;
    assert_eq!(killed_at.state, pb::JobState::Running as i32);
    assert_eq!(killed_at.attempts, 1);

    let (_keep_b, stop_b) = tokio::sync::watch::channel(false);
    let second = tokio::spawn(ope_worker::run(store.clone(), common::fast_worker("successor"), stop_b));
    let events = common::watch(service.client(), created.id).await;
    let done = events.last().cloned().expect("final job");
    assert_eq!(done.state, pb::JobState::Succeeded as i32, "error: {}", done.error);
    assert_eq!(done.attempts, 2, "claimed once by each worker");
    let model = service
        .client()
        .training()
        .get_model(pb::GetModelRequest { id: done.model_id.expect("model") })
        .await
        .expect("model")
        .into_inner();
    let metrics: serde_json::Value = serde_json::from_str(&model.metrics_json).expect("metrics JSON");
    let resumed = metrics["resumed_from_step"].as_u64().expect("metrics record the resume step");
    assert!(resumed >= 200, "the second attempt continued from a checkpoint (resumed at step {resumed})");
    second.abort();
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelling_a_queued_or_running_job_stops_it() {
    let service = common::start(Limits::default(), None).await;
    let dataset = service
        .client()
        .upload_mcap("cancel", "", &common::mcap_bytes(&common::demo_dataset(20, 3)))
        .await
        .expect("upload");

    // Queued: cancelled at once.
    let queued = service
        .client()
        .training()
        .create_training_job(common::gaussian_job(dataset.id, 100, 0))
        .await
        .expect("job")
        .into_inner();
    let cancelled = service
        .client()
        .training()
        .cancel_job(pb::CancelJobRequest { id: queued.id })
        .await
        .expect("cancel")
        .into_inner();
    assert_eq!(cancelled.state, pb::JobState::Cancelled as i32);
    let again = service.client().training().cancel_job(pb::CancelJobRequest { id: queued.id }).await;
    assert_eq!(again.expect_err("already final").code(), tonic::Code::FailedPrecondition);

    // Running: the worker sees the request at its next heartbeat and stops training.
    let running = service
        .client()
        .training()
        .create_training_job(common::gaussian_job(dataset.id, 1_000_000, 0))
        .await
        .expect("job")
        .into_inner();
    let store = ope_store::Store::open(service.database(), Default::default()).await.expect("store");
    let (_keep, stop) = tokio::sync::watch::channel(false);
    let worker = tokio::spawn(ope_worker::run(store, common::fast_worker("canceller"), stop));
    let deadline = Instant::now() + Duration::from_secs(60);
    while job(&service, running.id).await.state != pb::JobState::Running as i32 {
        assert!(Instant::now() < deadline, "the worker never claimed the job");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    service.client().training().cancel_job(pb::CancelJobRequest { id: running.id }).await.expect("cancel running");
    let events = common::watch(service.client(), running.id).await;
    let last = events.last().cloned().expect("final job");
    assert_eq!(last.state, pb::JobState::Cancelled as i32);
    assert!(last.model_id.is_none());
    worker.abort();
    service.shutdown().await.expect("shutdown");
}
