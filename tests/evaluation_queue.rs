//! The evaluation queue is bounded: with one compute slot and room for one waiting evaluation,
//! a third gets RESOURCE_EXHAUSTED with a `retry-after` hint at once, before anything is loaded,
//! and the waiting one runs as soon as the slot frees.

use std::time::Duration;

use futures::StreamExt;
use ope_envs::LinearGaussian;
use ope_integration_tests as common;
use ope_proto::v1 as pb;
use ope_service::Limits;
use tonic::{Code, Status};

/// Starts `EvaluatePolicy` and waits for its first message (an admitted call waits for a slot
/// before it answers).
async fn first_message(client: &ope_client::Client, request: pb::EvaluatePolicyRequest) -> Result<(), Status> {
    let mut stream = client.evaluation().evaluate_policy(request).await?.into_inner();
    stream.next().await.expect("a message").map(drop)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_refuses_at_once_with_a_retry_hint() {
    let limits = Limits { max_concurrent_evaluations: 1, max_queued_evaluations: 1, ..Default::default() };
    let service = common::start(limits, Some(common::fast_worker("queue-worker"))).await;
    let client = service.client().clone();
    let dataset = client.upload_mcap("q", "", &common::mcap_bytes(&common::demo_dataset(40, 5))).await.unwrap();
    let model = client.train(common::gaussian_job(dataset.id, 50, 0), |_| {}).await.expect("train").model.id;
    let policy = LinearGaussian::demo_policies().behavior.to_mlp().unwrap();
    let inline = |model_id: i64| common::request(model_id, "behavior", &policy, 5, 64, 1);

    // A remote-policy evaluation holds the only slot while its client does not answer.
    let request = pb::EvaluatePolicyRequest { model_id: model, horizon: 5, rollouts: 8, ..Default::default() };
    let (holder_tx, holder_rx) = tokio::sync::mpsc::channel(4);
    let first = pb::RemotePolicyMessage { message: Some(pb::remote_policy_message::Message::Request(request)) };
    holder_tx.send(first).await.unwrap();
    let stream = tokio_stream::wrappers::ReceiverStream::new(holder_rx);
    let mut holder = client.evaluation().evaluate_remote_policy(stream).await.expect("admitted").into_inner();
    let admitted = holder.next().await.expect("an event").expect("its first progress or observations");
    assert!(admitted.evaluation_id > 0, "admitted and stored: {admitted:?}");

    // One more waits for the slot...
    let spawn_waiting = || {
        let client = client.clone();
        let request = inline(model);
        tokio::spawn(async move { common::evaluate(&client, request).await })
    };
    let mut waiting = spawn_waiting();
    // ...and once it does, the next is refused at once. Until then a probe may itself be the one
    // that waits: it is given up, which leaves the queue, and tried again; if it took the place
    // first, the waiting one was refused and is started again.
    let mut refused = None;
    for _ in 0..100 {
        if waiting.is_finished() {
            let lost = waiting.await.unwrap().expect_err("no evaluation runs while the only slot is held");
            assert_eq!(lost.status().unwrap().code(), Code::ResourceExhausted, "{lost}");
            waiting = spawn_waiting();
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        }
        match tokio::time::timeout(Duration::from_millis(100), first_message(&client, inline(model))).await {
            Ok(Err(status)) => {
                refused = Some(status);
                break;
            }
            Ok(Ok(())) => panic!("an evaluation ran while the only slot was held"),
            Err(_) => tokio::time::sleep(Duration::from_millis(20)).await,
        }
    }
    let refused = refused.expect("a full queue refuses");
    assert!(!waiting.is_finished(), "the waiting evaluation still waits");
    assert_eq!(refused.code(), Code::ResourceExhausted, "{}", refused.message());
    assert!(refused.message().contains("1 evaluations already wait") && refused.message().contains("retry in 5 s"));
    assert_eq!(refused.metadata().get("retry-after").map(|v| v.to_str().unwrap()), Some("5"));

    // Nothing is looked up before a slot: a missing model is refused for the queue, not found
    // later; importance sampling queues the same way; an invalid request is refused first.
    assert_eq!(first_message(&client, inline(999)).await.unwrap_err().code(), Code::ResourceExhausted);
    let importance = pb::EvaluatePolicyRequest {
        model_id: 0,
        dataset_id: Some(dataset.id),
        estimator: pb::Estimator::Pdwis as i32,
        start_states: None,
        rollouts: 0,
        ..inline(0)
    };
    assert_eq!(first_message(&client, importance).await.unwrap_err().code(), Code::ResourceExhausted);
    let invalid = pb::EvaluatePolicyRequest { horizon: 0, ..inline(model) };
    assert_eq!(first_message(&client, invalid).await.unwrap_err().code(), Code::InvalidArgument);

    // The holder goes away: the waiting evaluation runs to its estimate, and the queue is empty again.
    drop(holder);
    drop(holder_tx);
    let (_, estimate, _) = waiting.await.unwrap().expect("the waiting evaluation runs once the slot is free");
    assert!(estimate.value.is_finite());
    common::evaluate(&client, inline(model)).await.expect("the queue is empty again");
    assert_eq!(common::evaluate(&client, inline(999)).await.unwrap_err().status().unwrap().code(), Code::NotFound);
    service.shutdown().await.expect("shutdown");
}
