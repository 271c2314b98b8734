//! Jobs that end and requests that are safe to retry: a cancel stops a long stage within about a
//! second, progress is never shown as empty zeros, failed checkpoints show in the progress, a
//! retried upload, training or evaluation request creates nothing twice, an oversize message is
//! refused with the limit named, and a remote policy that does not answer is DEADLINE_EXCEEDED.

use std::time::{Duration, Instant};

use ope_integration_tests as common;
use ope_proto::v1 as pb;
use ope_service::{Limits, RunningService, WorkerConfig};
use pb::upload_dataset_request::Payload;
use tonic::Code;

async fn job(service: &RunningService, id: i64) -> pb::Job {
    service.client().training().get_job(pb::GetJobRequest { id }).await.expect("get job").into_inner()
}

/// A Gaussian job that would run for hours and reports progress and checkpoints only every
/// `every` steps.
fn long_quiet_job(dataset_id: i64, every: u32) -> pb::CreateTrainingJobRequest {
    let mut request = common::gaussian_job(dataset_id, 10_000_000, 1);
    if let Some(pb::create_training_job_request::Hyperparameters::Gaussian(h)) = &mut request.hyperparameters {
        h.hidden_sizes = vec![8];
        h.batch_size = Some(8);
        h.eval_every = Some(every);
        h.checkpoint_every = Some(every);
    }
    request
}

fn has_empty_progress(j: &pb::Job) -> bool {
    j.progress.as_ref().is_some_and(|p| p.stage.is_empty() || p.total_steps == 0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancel_stops_a_long_stage_within_seconds_and_progress_is_never_empty() {
    // Heartbeats far apart and no progress report for 10 million steps: only the worker's
    // one-second look for a cancellation and the trainer's per-step check can stop the job.
    let worker = WorkerConfig {
        lease: Duration::from_secs(120),
        heartbeat_interval: Duration::from_secs(60),
        ..common::fast_worker("patient")
    };
    let service = common::start(Limits::default(), Some(worker)).await;
    let dataset = service
        .client()
        .upload_mcap("cancel", "", &common::mcap_bytes(&common::demo_dataset(20, 3)))
        .await
        .expect("upload");
    let created = service
        .client()
        .training()
        .create_training_job(long_quiet_job(dataset.id, 10_000_000))
        .await
        .expect("job")
        .into_inner();
    let watcher = {
        let client = service.client().clone();
        tokio::spawn(async move { common::watch(&client, created.id).await })
    };
    let deadline = Instant::now() + Duration::from_secs(60);
    while job(&service, created.id).await.state != pb::JobState::Running as i32 {
        assert!(Instant::now() < deadline, "the worker never claimed the job");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Let it train for a while (and let a heartbeat pass) before cancelling.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let running = job(&service, created.id).await;
    assert!(!has_empty_progress(&running), "an empty progress report was stored: {:?}", running.progress);

    let asked = Instant::now();
    service.client().training().cancel_job(pb::CancelJobRequest { id: created.id }).await.expect("cancel");
    let cancelled = loop {
        let j = job(&service, created.id).await;
        if j.state != pb::JobState::Running as i32 {
            break j;
        }
        assert!(asked.elapsed() < Duration::from_secs(20), "the job still runs {:?} after the cancel", asked.elapsed());
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let took = asked.elapsed();
    assert_eq!(cancelled.state, pb::JobState::Cancelled as i32, "error: {}", cancelled.error);
    assert!(took < Duration::from_secs(5), "cancelling took {took:?}; the worker looks every second");

    let events = tokio::time::timeout(Duration::from_secs(10), watcher).await.expect("watch ends").expect("watch");
    assert_eq!(events.last().map(|j| j.state), Some(pb::JobState::Cancelled as i32));
    for event in &events {
        assert!(!has_empty_progress(event), "WatchJob sent an empty progress report: {:?}", event.progress);
    }
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_checkpoint_that_cannot_be_saved_shows_in_the_progress_and_training_goes_on() {
    let service = common::start_with_worker().await;
    let dataset = service
        .client()
        .upload_mcap("checkpoints", "", &common::mcap_bytes(&common::demo_dataset(20, 4)))
        .await
        .expect("upload");
    // Every checkpoint write fails, as on a full disk, through a second connection to the file.
    let connect = sqlx::sqlite::SqliteConnectOptions::new().filename(service.database());
    let pool = sqlx::SqlitePool::connect_with(connect).await.expect("open the database");
    sqlx::query(
        "CREATE TRIGGER checkpoints_fail BEFORE INSERT ON job_checkpoints \
         BEGIN SELECT RAISE(ABORT, 'database or disk is full (test)'); END",
    )
    .execute(&pool)
    .await
    .expect("trigger");

    let mut request = common::gaussian_job(dataset.id, 2000, 3);
    if let Some(pb::create_training_job_request::Hyperparameters::Gaussian(h)) = &mut request.hyperparameters {
        h.hidden_sizes = vec![16];
        h.eval_every = Some(100);
        h.checkpoint_every = Some(200);
    }
    let created = service.client().training().create_training_job(request).await.expect("job").into_inner();
    let mut reported = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(120);
    let done = loop {
        let j = job(&service, created.id).await;
        if let Some(p) = &j.progress {
            reported.push(p.checkpoint_error.clone());
        }
        if j.state != pb::JobState::Running as i32 && j.state != pb::JobState::Queued as i32 {
            break j;
        }
        assert!(Instant::now() < deadline, "the job did not finish");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(done.state, pb::JobState::Succeeded as i32, "error: {}", done.error);
    let surfaced = reported.iter().find(|e| !e.is_empty()).expect("a progress report names the failed checkpoint");
    assert!(surfaced.contains("could not be saved") && surfaced.contains("disk is full (test)"), "{surfaced}");
    pool.close().await;
    service.shutdown().await.expect("shutdown");
}

fn upload(request_id: &str, name: &str, bytes: &[u8]) -> Vec<pb::UploadDatasetRequest> {
    let header = Payload::Header(pb::DatasetHeader {
        name: name.into(),
        format: pb::DatasetFormat::Mcap as i32,
        request_id: request_id.into(),
        ..Default::default()
    });
    // Chunks of varying size: a retry may cut its data differently.
    let chunks = bytes.chunks(1000 + request_id.len()).map(|c| Payload::McapChunk(c.to_vec()));
    std::iter::once(header).chain(chunks).map(|p| pb::UploadDatasetRequest { payload: Some(p) }).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_retried_upload_training_or_evaluation_request_creates_nothing_twice() {
    let service = common::start(Limits::default(), None).await;
    let bytes = common::mcap_bytes(&common::demo_dataset(10, 5));
    let send = |messages: Vec<pb::UploadDatasetRequest>| {
        let mut datasets = service.client().datasets();
        async move { datasets.upload_dataset(tokio_stream::iter(messages)).await.map(|r| r.into_inner()) }
    };
    let first = send(upload("upload-1", "lg", &bytes)).await.expect("upload");
    let retry = send(upload("upload-1", "lg", &bytes)).await.expect("retried upload");
    assert_eq!(retry, first);
    let other = common::mcap_bytes(&common::demo_dataset(10, 7));
    let refused = send(upload("upload-1", "lg", &other)).await.expect_err("another body under the same id");
    assert_eq!(refused.code(), Code::AlreadyExists, "{}", refused.message());
    assert!(refused.message().contains(&format!("dataset {}", first.id)), "{}", refused.message());
    let renamed = send(upload("upload-1", "other name", &bytes)).await.expect_err("another header");
    assert_eq!(renamed.code(), Code::AlreadyExists);
    let bad = send(upload("has space", "lg", &bytes)).await.expect_err("a bad request_id");
    assert_eq!(bad.code(), Code::InvalidArgument);
    assert!(bad.message().contains("header.request_id"), "{}", bad.message());
    let listed = service.client().datasets().list_datasets(pb::ListDatasetsRequest::default()).await.expect("list");
    assert_eq!(listed.into_inner().datasets.len(), 1, "only the first upload stored a dataset");

    let request =
        pb::CreateTrainingJobRequest { request_id: "train-1".into(), ..common::gaussian_job(first.id, 50, 2) };
    let queued = service.client().training().create_training_job(request.clone()).await.expect("job").into_inner();
    let again = service.client().training().create_training_job(request.clone()).await.expect("retry").into_inner();
    assert_eq!(again, queued);
    let reseeded = pb::CreateTrainingJobRequest { seed: 3, ..request.clone() };
    let refused = service.client().training().create_training_job(reseeded).await.expect_err("another seed");
    assert_eq!(refused.code(), Code::AlreadyExists, "{}", refused.message());
    assert!(refused.message().contains(&format!("job {}", queued.id)), "{}", refused.message());
    let long = pb::CreateTrainingJobRequest { request_id: "x".repeat(129), ..request };
    let refused = service.client().training().create_training_job(long).await.expect_err("too long");
    assert_eq!(refused.code(), Code::InvalidArgument);
    assert!(refused.message().contains("request_id"), "{}", refused.message());
    let jobs = service.client().training().list_jobs(pb::ListJobsRequest::default()).await.expect("list");
    assert_eq!(jobs.into_inner().jobs.len(), 1, "only the first request queued a job");

    // An evaluation (importance sampling over the upload: no model needed).
    let policy = ope_envs::LinearPolicy { gain: vec![vec![-0.3, -0.5]], offset: vec![0.0], noise_std: vec![0.35] };
    let evaluation = pb::EvaluatePolicyRequest {
        dataset_id: Some(first.id),
        policy: Some(ope_client::policy_message("target", &policy.to_mlp().expect("policy"))),
        horizon: 5,
        gamma: 1.0,
        estimator: pb::Estimator::Pdwis as i32,
        request_id: "eval-1".into(),
        ..Default::default()
    };
    let (_, estimate, id) = common::evaluate(service.client(), evaluation.clone()).await.expect("evaluate");
    let (_, again, again_id) = common::evaluate(service.client(), evaluation.clone()).await.expect("retry");
    assert_eq!((again, again_id), (estimate, id), "the retry answers with the stored evaluation");
    let longer = pb::EvaluatePolicyRequest { horizon: 6, ..evaluation };
    let refused = common::evaluate(service.client(), longer).await.expect_err("another horizon");
    let refused = common::Failure::status(&refused);
    assert_eq!(refused.code(), Code::AlreadyExists, "{}", refused.message());
    assert!(refused.message().contains(&format!("evaluation {id}")), "{}", refused.message());
    let stored = service.client().evaluation().list_evaluations(pb::ListEvaluationsRequest::default()).await;
    assert_eq!(stored.expect("list").into_inner().evaluations.len(), 1, "only the first evaluation was stored");
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_oversize_upload_message_is_resource_exhausted_naming_the_limit() {
    let service = common::start(Limits { max_message_bytes: 4096, ..Default::default() }, None).await;
    let bytes = common::mcap_bytes(&common::demo_dataset(10, 6));
    assert!(bytes.len() > 4096, "the file must not fit one message");
    let header = Payload::Header(pb::DatasetHeader {
        name: "big".into(),
        format: pb::DatasetFormat::Mcap as i32,
        ..Default::default()
    });
    let messages = [header, Payload::McapChunk(bytes)].map(|p| pb::UploadDatasetRequest { payload: Some(p) });
    let refused = service
        .client()
        .datasets()
        .upload_dataset(tokio_stream::iter(messages))
        .await
        .expect_err("a message over the limit");
    assert_eq!(refused.code(), Code::ResourceExhausted, "{}", refused.message());
    assert!(refused.message().contains("at most 4096 bytes (--max-message-mib)"), "{}", refused.message());
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_remote_policy_that_does_not_answer_in_time_is_deadline_exceeded() {
    use futures::StreamExt;
    use pb::{remote_evaluation_event::Event, remote_policy_message::Message};

    let limits = Limits { remote_policy_timeout: Duration::from_secs(1), ..Default::default() };
    let service = common::start(limits, Some(common::fast_worker("trainer"))).await;
    let dataset = service
        .client()
        .upload_mcap("remote", "", &common::mcap_bytes(&common::demo_dataset(10, 8)))
        .await
        .expect("upload");
    let trained = service.client().train(common::gaussian_job(dataset.id, 50, 1), |_| {}).await.expect("train");
    let request =
        pb::EvaluatePolicyRequest { model_id: trained.model.id, horizon: 5, rollouts: 10, ..Default::default() };
    let (to_server, outbound) = tokio::sync::mpsc::channel(4);
    to_server.send(pb::RemotePolicyMessage { message: Some(Message::Request(request)) }).await.unwrap();
    let mut events = service
        .client()
        .evaluation()
        .evaluate_remote_policy(tokio_stream::wrappers::ReceiverStream::new(outbound))
        .await
        .expect("remote evaluation")
        .into_inner();
    // The client keeps its side open and never answers the first batch.
    let failure = loop {
        match tokio::time::timeout(Duration::from_secs(30), events.next()).await.expect("an answer in time") {
            Some(Ok(pb::RemoteEvaluationEvent {
                event: Some(Event::Observations(_) | Event::Progress(_)) | None,
                ..
            })) => {}
            Some(Ok(other)) => panic!("unexpected event {other:?}"),
            Some(Err(status)) => break status,
            None => panic!("the stream ended without an error"),
        }
    };
    assert_eq!(failure.code(), Code::DeadlineExceeded, "{}", failure.message());
    assert!(failure.message().contains("batch 0 within 1 s"), "{}", failure.message());
    drop(to_server);
    service.shutdown().await.expect("shutdown");
}
