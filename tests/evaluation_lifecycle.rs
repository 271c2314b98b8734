//! Evaluations as stored resources: stored as running when accepted, run to the end whether or
//! not the caller stays, followed by any client with `WatchEvaluation`, stopped by
//! `CancelEvaluation`, and retried by `request_id` according to how the first one ended.

use std::time::Duration;

use futures::StreamExt;
use ope_envs::LinearGaussian;
use ope_proto::v1 as pb;
use ope_service::Limits;
use tonic::Code;

use ope_integration_tests as common;

type Events = tonic::Streaming<pb::EvaluatePolicyResponse>;

/// Reads `stream` to its end: the progress messages, then the estimate or the status it ended with.
async fn drain(mut stream: Events) -> (Vec<pb::EvaluationProgress>, Result<pb::ValueEstimate, tonic::Status>) {
    let mut progress = Vec::new();
    loop {
        match stream.message().await {
            Ok(Some(pb::EvaluatePolicyResponse { event: Some(event), .. })) => match event {
                pb::evaluate_policy_response::Event::Progress(p) => progress.push(p),
                pb::evaluate_policy_response::Event::Estimate(e) => return (progress, Ok(e)),
                pb::evaluate_policy_response::Event::PolicySet(s) => panic!("not a policy set: {s:?}"),
            },
            Ok(Some(_)) => {}
            Ok(None) => panic!("the stream ended without an estimate or a status"),
            Err(status) => return (progress, Err(status)),
        }
    }
}

async fn get(client: &ope_client::Client, id: i64) -> pb::Evaluation {
    client.evaluation().get_evaluation(pb::GetEvaluationRequest { id }).await.expect("get evaluation").into_inner()
}

async fn watch(client: &ope_client::Client, id: i64) -> Events {
    client.evaluation().watch_evaluation(pb::WatchEvaluationRequest { id }).await.expect("watch").into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_evaluation_outlives_its_caller_and_is_watched_cancelled_and_retried() {
    let service = common::start(Limits::default(), Some(common::fast_worker("lifecycle-worker"))).await;
    let client = service.client().clone();
    let dataset = client.upload_mcap("l", "", &common::mcap_bytes(&common::demo_dataset(40, 5))).await.unwrap();
    let model = client.train(common::gaussian_job(dataset.id, 50, 0), |_| {}).await.expect("train").model.id;
    let policy = LinearGaussian::demo_policies().behavior.to_mlp().unwrap();
    // Small batches, so that the rollouts take a while and report often.
    let long = |request_id: &str, rollouts: u32| pb::EvaluatePolicyRequest {
        batch_size: 16,
        request_id: request_id.into(),
        ..common::request(model, "behavior", &policy, 100, rollouts, 4)
    };
    let (_, undisturbed, _) = common::evaluate(&client, long("", 3000)).await.expect("an undisturbed evaluation");

    // The first message names the stored, running evaluation; the caller then leaves.
    let mut first = client.evaluation().evaluate_policy(long("outlive", 3000)).await.unwrap().into_inner();
    let opening = first.message().await.unwrap().expect("a first message");
    let id = opening.evaluation_id;
    assert!(id > 0 && matches!(opening.event, Some(pb::evaluate_policy_response::Event::Progress(_))), "{opening:?}");
    drop(first);
    let running = get(&client, id).await;
    assert_eq!((running.state, running.estimate.is_some()), (pb::EvaluationState::Running as i32, false));
    // Two watchers follow it to the same estimate as the undisturbed run.
    let (a, b) = tokio::join!(drain(watch(&client, id).await), drain(watch(&client, id).await));
    for (progress, estimate) in [a, b] {
        let estimate = estimate.expect("the evaluation runs to its end without its caller");
        assert_eq!((estimate.value, estimate.standard_error), (undisturbed.value, undisturbed.standard_error));
        assert!(progress.windows(2).all(|w| w[0].rollouts_done <= w[1].rollouts_done), "{progress:?}");
    }
    let done = get(&client, id).await;
    assert_eq!(done.state, pb::EvaluationState::Succeeded as i32);
    assert_eq!(done.estimate.as_ref().map(|e| e.value), Some(undisturbed.value));
    assert!(done.finished_at.is_some() && done.error.is_empty());
    let progress = done.progress.expect("its last progress");
    assert_eq!((progress.rollouts_done, progress.rollouts_total), (3000, 3000));
    // Watching a finished evaluation, or retrying its request, answers with its estimate alone.
    let (progress, estimate) = drain(watch(&client, id).await).await;
    assert_eq!((progress.len(), estimate.unwrap().value), (0, undisturbed.value));
    let retried: Vec<_> =
        client.evaluation().evaluate_policy(long("outlive", 3000)).await.unwrap().into_inner().collect().await;
    assert_eq!(retried.len(), 1);
    assert_eq!(retried[0].as_ref().unwrap().evaluation_id, id);

    // One too long to finish here: a retry while it runs follows it; a cancel stops it.
    let first_id = |request: pb::EvaluatePolicyRequest| {
        let client = client.clone();
        async move {
            let mut stream = client.evaluation().evaluate_policy(request).await.unwrap().into_inner();
            stream.message().await.unwrap().expect("a first message").evaluation_id
        }
    };
    let cancelled_id = first_id(long("cancel-me", 1_000_000)).await;
    assert_eq!(first_id(long("cancel-me", 1_000_000)).await, cancelled_id, "a retry of a running one follows it");
    let watcher = tokio::spawn(drain(watch(&client, cancelled_id).await));
    let asked = client.evaluation().cancel_evaluation(pb::CancelEvaluationRequest { id: cancelled_id }).await;
    assert_eq!(asked.expect("cancel").into_inner().id, cancelled_id);
    let (_, ended) = tokio::time::timeout(Duration::from_secs(30), watcher).await.expect("stops soon").unwrap();
    let status = ended.expect_err("a cancelled evaluation has no estimate");
    assert_eq!(status.code(), Code::Cancelled, "{}", status.message());
    let cancelled = get(&client, cancelled_id).await;
    assert_eq!((cancelled.state, cancelled.estimate), (pb::EvaluationState::Cancelled as i32, None));
    for (id, code) in [(cancelled_id, Code::FailedPrecondition), (id, Code::FailedPrecondition), (999, Code::NotFound)]
    {
        let refused = client.evaluation().cancel_evaluation(pb::CancelEvaluationRequest { id }).await.unwrap_err();
        assert_eq!(refused.code(), code, "cancel of {id}: {}", refused.message());
    }
    assert_eq!(
        client.evaluation().watch_evaluation(pb::WatchEvaluationRequest { id: 999 }).await.unwrap_err().code(),
        Code::NotFound
    );
    // A retry of the cancelled one runs it again under a new id (cancelled too, to end the test).
    let rerun_id = first_id(long("cancel-me", 1_000_000)).await;
    assert!(rerun_id > cancelled_id);
    assert_eq!(get(&client, rerun_id).await.state, pb::EvaluationState::Running as i32);
    client.evaluation().cancel_evaluation(pb::CancelEvaluationRequest { id: rerun_id }).await.expect("cancel");
    let (_, ended) = drain(watch(&client, rerun_id).await).await;
    assert_eq!(ended.unwrap_err().code(), Code::Cancelled);

    // Every read path reads every state.
    let listed = client.evaluation().list_evaluations(pb::ListEvaluationsRequest::default()).await.unwrap();
    let states: Vec<i32> = listed.into_inner().evaluations.iter().map(|e| e.state).collect();
    assert!(states.contains(&(pb::EvaluationState::Cancelled as i32)), "{states:?}");
    assert!(states.iter().all(|&s| s != pb::EvaluationState::Running as i32), "{states:?}");
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_evaluation_that_fails_is_stored_failed_with_its_status() {
    let service = common::start(Limits::default(), Some(common::fast_worker("failing-worker"))).await;
    let client = service.client().clone();
    let dataset = client.upload_mcap("f", "", &common::mcap_bytes(&common::demo_dataset(40, 5))).await.unwrap();
    let model = client.train(common::gaussian_job(dataset.id, 50, 0), |_| {}).await.expect("train").model.id;
    // A client-side policy that never answers: the evaluation fails when the client goes away.
    let request = pb::EvaluatePolicyRequest { model_id: model, horizon: 5, rollouts: 8, ..Default::default() };
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(pb::RemotePolicyMessage { message: Some(pb::remote_policy_message::Message::Request(request)) })
        .await
        .unwrap();
    let stream = tokio_stream::wrappers::ReceiverStream::new(rx);
    let mut events = client.evaluation().evaluate_remote_policy(stream).await.unwrap().into_inner();
    let id = events.message().await.unwrap().expect("a first event").evaluation_id;
    drop((events, tx));
    let failed = loop {
        let evaluation = get(&client, id).await;
        if evaluation.state != pb::EvaluationState::Running as i32 {
            break evaluation;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(failed.state, pb::EvaluationState::Failed as i32);
    assert!(failed.error.contains("closed the stream"), "{}", failed.error);
    let (_, ended) = drain(watch(&client, id).await).await;
    let status = ended.unwrap_err();
    assert_eq!(status.message(), failed.error, "a watcher gets the status its caller got");
    assert_ne!(status.code(), Code::Ok);
    service.shutdown().await.expect("shutdown");
}
