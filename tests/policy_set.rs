//! `EvaluatePolicySet` end to end: a tiny Gaussian model of the demo system, three of its target
//! policies ranked with common random numbers, and the requests it refuses.

use ope_core::MlpPolicy;
use ope_envs::LinearGaussian;
use ope_integration_tests as common;
use ope_proto::v1 as pb;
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
    let set = client.evaluate_policy_set(set_request(model, &policies), |p| progress.push(*p)).await.expect("set");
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
    // The same seed gives the same ranking and numbers (timings aside).
    let again = client.evaluate_policy_set(set_request(model, &policies), |_| {}).await.unwrap();
    assert_eq!((again.ranking, again.differences), (set.ranking.clone(), set.differences.clone()));
    // Independent streams: the copy no longer matches draw for draw.
    let independent = pb::EvaluatePolicySetRequest { independent_streams: true, ..set_request(model, &policies) };
    let independent = client.evaluate_policy_set(independent, |_| {}).await.unwrap();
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
