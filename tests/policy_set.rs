//! `EvaluatePolicySet` end to end: a tiny Gaussian model of the demo system, three of its target
//! policies ranked with common random numbers, and the requests it refuses.

use ope_core::MlpPolicy;
use ope_envs::LinearGaussian;
use ope_integration_tests as common;
use ope_proto::v1 as pb;
use std::time::Duration;

use tonic::Code;

fn set_request(model_id: i64, policies: &[(&str, MlpPolicy)]) -> pb::EvaluatePolicySetRequest {
    pb::EvaluatePolicySetRequest {
        model_id,
        policies: policies.iter().map(|(name, p)| ope_client::policy_message(name, p)).collect(),
        horizon: 10,
        gamma: 1.0,
        rollouts: 64,
        seed: 5,
        batch_size: 16,
        probability_draws: 2000,
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn policy_set_is_ranked_over_grpc_and_bad_requests_name_their_field() {
    let service = common::start_with_worker().await;
    let client = service.client().clone();
    let dataset = client.upload_mcap("set", "", &common::mcap_bytes(&common::demo_dataset(40, 3))).await.unwrap();
    let model = client.train(common::gaussian_job(dataset.id, 50, 0), |_| {}).await.expect("train").model.id;
    let mut policies: Vec<(&str, MlpPolicy)> =
        LinearGaussian::demo_policies().targets.iter().map(|(name, p)| (*name, p.to_mlp().unwrap())).collect();
    // A copy of the first policy: under common random numbers its rollouts repeat the first's
    // draw for draw, through the Gaussian model's per-row streams too.
    policies.push(("strong-again", policies[0].1.clone()));

    let mut progress = Vec::new();
    let evaluated =
        client.evaluate_policy_set(set_request(model, &policies), |p| progress.push(*p)).await.expect("set");
    let set = evaluated.set;
    assert_eq!(progress.last().map(|p| (p.rollouts_done, p.rollouts_total)), Some((4 * 64, 4 * 64)));
    assert_eq!(set.policies.len(), 4);
    assert_eq!(set.differences.len(), 6);
    assert_eq!((set.horizon, set.rollouts, set.model_id, set.independent_streams), (10, 64, model, false));
    assert_eq!(set.estimator, "model-based/gaussian");
    let mut ranking = set.ranking.clone();
    ranking.sort();
    assert_eq!(ranking, vec![0, 1, 2, 3]);
    let total: f64 = set.policies.iter().map(|p| p.probability_best).sum();
    assert!((total - 1.0).abs() < 1e-9, "{total}");
    for (j, p) in set.policies.iter().enumerate() {
        let e = p.estimate.as_ref().expect("estimate");
        assert_eq!((p.index as usize, p.policy_name.as_str(), e.rollouts), (j, policies[j].0, 64));
        assert_eq!(set.ranking[p.rank as usize - 1] as usize, j);
        assert!(e.value.is_finite() && e.standard_error > 0.0 && p.gap_to_top >= 0.0, "{p:?}");
    }
    for d in &set.differences {
        let value = |k: u32| set.policies[k as usize].estimate.as_ref().unwrap().value;
        assert!((d.difference - (value(d.first) - value(d.second))).abs() < 1e-9, "{d:?}");
        let i = d.interval.expect("interval");
        assert_eq!(i.accounts_for, pb::IntervalSource::MonteCarlo as i32);
        assert!(i.low <= d.difference && d.difference <= i.high);
    }
    let copy = set.differences.iter().find(|d| (d.first, d.second) == (0, 3)).unwrap();
    assert_eq!((copy.difference, copy.standard_error), (0.0, 0.0), "{copy:?}");
    // Stored as a succeeded evaluation that every read path gives back.
    let stored = client.get_evaluation(evaluated.evaluation_id).await.expect("stored");
    assert_eq!((stored.state, stored.model_id), (pb::EvaluationState::Succeeded as i32, model));
    assert_eq!((stored.policy_set.as_ref(), stored.estimate.as_ref()), (Some(&set), None));
    assert!(stored.request_json.contains("model-based-policy-set"), "{}", stored.request_json);
    let watched = client.watch_evaluation(evaluated.evaluation_id, |_| {}).await.expect("watched");
    let ope_client::Watched::PolicySet(watched) = watched else { panic!("a policy set: {watched:?}") };
    assert_eq!(watched.set, set);
    let listed = client.list_evaluations().await.expect("listed");
    assert!(listed.iter().any(|e| e.id == evaluated.evaluation_id && e.policy_set.is_some()));
    // The same seed gives the same ranking and numbers (timings aside).
    let again = client.evaluate_policy_set(set_request(model, &policies), |_| {}).await.unwrap().set;
    assert_eq!((again.ranking, again.differences), (set.ranking.clone(), set.differences.clone()));
    // Independent streams: the copy no longer matches draw for draw.
    let independent = pb::EvaluatePolicySetRequest { independent_streams: true, ..set_request(model, &policies) };
    let independent = client.evaluate_policy_set(independent, |_| {}).await.unwrap().set;
    assert!(independent.independent_streams);
    assert!(independent.differences.iter().find(|d| (d.first, d.second) == (0, 3)).unwrap().standard_error > 0.0);

    let refused = |request: pb::EvaluatePolicySetRequest| {
        let client = client.clone();
        async move {
            let status = client.evaluate_policy_set(request, |_| {}).await.expect_err("refused");
            let status = ope_client::ClientError::status(&status).expect("a status").clone();
            assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
            status.message().to_string()
        }
    };
    let one = refused(set_request(model, &policies[..1])).await;
    assert!(one.contains("policies") && one.contains("2 to 16"), "{one}");
    let mut wide = policies.clone();
    wide[1].1 =
        MlpPolicy::linear(vec![0.0; 3], vec![1.0; 3], vec![vec![0.0; 3]], vec![0.0], vec![0.1], vec![-1.0], vec![1.0])
            .unwrap();
    let shape = refused(set_request(model, &wide)).await;
    assert!(shape.contains("policies[1]"), "{shape}");
    let pdwis =
        pb::EvaluatePolicySetRequest { estimator: pb::Estimator::Pdwis as i32, ..set_request(model, &policies) };
    assert!(refused(pdwis).await.contains("estimator"));
    let no_horizon = pb::EvaluatePolicySetRequest { horizon: 0, ..set_request(model, &policies) };
    assert!(refused(no_horizon).await.contains("horizon"));
    service.shutdown().await.expect("shutdown");
}

/// Reads a policy set's stream to its end: progress count, then the ranking or the final status.
async fn drain(
    mut stream: tonic::Streaming<pb::EvaluatePolicySetResponse>,
) -> (usize, Result<pb::PolicySetEstimate, tonic::Status>) {
    let mut progress = 0;
    loop {
        match stream.message().await {
            Ok(Some(pb::EvaluatePolicySetResponse { event: Some(event), .. })) => match event {
                pb::evaluate_policy_set_response::Event::Progress(_) => progress += 1,
                pb::evaluate_policy_set_response::Event::Estimate(set) => return (progress, Ok(set)),
            },
            Ok(Some(_)) => {}
            Ok(None) => panic!("the stream ended without a ranking or a status"),
            Err(status) => return (progress, Err(status)),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_policy_set_outlives_its_caller_and_is_watched_retried_and_cancelled() {
    let service = common::start_with_worker().await;
    let client = service.client().clone();
    let dataset = client.upload_mcap("set", "", &common::mcap_bytes(&common::demo_dataset(40, 3))).await.unwrap();
    let model = client.train(common::gaussian_job(dataset.id, 50, 0), |_| {}).await.expect("train").model.id;
    let policies: Vec<(&str, MlpPolicy)> =
        LinearGaussian::demo_policies().targets.iter().map(|(name, p)| (*name, p.to_mlp().unwrap())).collect();
    let long = |request_id: &str, rollouts: u32| pb::EvaluatePolicySetRequest {
        rollouts,
        horizon: 50,
        request_id: request_id.into(),
        ..set_request(model, &policies)
    };
    let undisturbed = client.evaluate_policy_set(long("", 2000), |_| {}).await.expect("undisturbed").set;

    // The caller leaves after the first message, which names the stored, running evaluation.
    let first_id = |request: pb::EvaluatePolicySetRequest| {
        let client = client.clone();
        async move {
            let mut stream = client.evaluation().evaluate_policy_set(request).await.unwrap().into_inner();
            let opening = stream.message().await.unwrap().expect("a first message");
            assert!(matches!(opening.event, Some(pb::evaluate_policy_set_response::Event::Progress(_))));
            opening.evaluation_id
        }
    };
    let id = first_id(long("outlive", 2000)).await;
    assert!(id > 0);
    // Followed to its end by WatchEvaluation: the same ranking as the undisturbed run.
    let watched = client.watch_evaluation(id, |_| {}).await.expect("runs to its end without its caller");
    let ope_client::Watched::PolicySet(watched) = watched else { panic!("a policy set: {watched:?}") };
    assert_eq!(watched.evaluation_id, id);
    assert_eq!((&watched.set.ranking, &watched.set.differences), (&undisturbed.ranking, &undisturbed.differences));
    // A retry with the same key answers with the stored ranking alone, under the same id.
    let mut retried = client.evaluation().evaluate_policy_set(long("outlive", 2000)).await.unwrap().into_inner();
    let message = retried.message().await.unwrap().expect("the stored ranking");
    assert_eq!(message.evaluation_id, id);
    assert!(matches!(message.event, Some(pb::evaluate_policy_set_response::Event::Estimate(_))));
    assert!(retried.message().await.unwrap().is_none());
    // The same key with another request is refused.
    let other = client.evaluation().evaluate_policy_set(long("outlive", 1000)).await.unwrap_err();
    assert_eq!(other.code(), Code::AlreadyExists, "{}", other.message());

    // One too long to finish here: a retry while it runs follows it; a cancel stops it.
    let cancelled = first_id(long("cancel-me", 1_000_000)).await;
    assert_eq!(first_id(long("cancel-me", 1_000_000)).await, cancelled);
    let follower = client.evaluation().evaluate_policy_set(long("cancel-me", 1_000_000)).await.unwrap().into_inner();
    let follower = tokio::spawn(drain(follower));
    client.cancel_evaluation(cancelled).await.expect("cancel");
    let (_, ended) = tokio::time::timeout(Duration::from_secs(30), follower).await.expect("stops soon").unwrap();
    assert_eq!(ended.expect_err("cancelled").code(), Code::Cancelled);
    let stored = client.get_evaluation(cancelled).await.unwrap();
    assert_eq!((stored.state, stored.policy_set.is_none()), (pb::EvaluationState::Cancelled as i32, true));
    assert!(stored.progress.is_some_and(|p| p.rollouts_total == policies.len() as u64 * 1_000_000), "{stored:?}");
    service.shutdown().await.expect("shutdown");
}
