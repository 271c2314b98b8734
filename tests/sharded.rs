//! Evaluations split into shards (`EvaluatePolicyRequest.shards`): the merged estimate is the
//! closed form within the model's allowance, agrees with one run in distribution, is the same
//! whichever process runs which shard, and a training worker computes a shard exactly as the
//! server does.

use std::time::Duration;

use ope_envs::LinearGaussian;
use ope_estimators::{RolloutConfig, Simulated};
use ope_proto::v1 as pb;
use ope_registry::ShardSpec;
use ope_store::{CreatedEvaluation, EvaluationId, EvaluationSubject, ModelId, Store};

use ope_integration_tests::{self as common, Failure};

use crate::metrics::scrape::{self, Samples};

const HORIZON: u32 = 20;
const ROLLOUTS: u32 = 2000;
const SHARDS: u32 = 4;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sharded_evaluations_merge_every_rollout_and_a_worker_computes_a_shard_as_the_server_does() {
    let config = ope_service::ServiceConfig {
        metrics: Some(std::net::SocketAddr::from(([127, 0, 0, 1], 0))),
        worker: Some(common::fast_worker("test-worker")),
        ..Default::default()
    };
    let service = ope_service::start(config).await.expect("start");
    let metrics = service.metrics_address().expect("a metrics endpoint");
    let client = service.client();
    let dataset = common::demo_dataset(200, 11);
    let uploaded = client.upload_mcap("lg", "", &common::mcap_bytes(&dataset)).await.expect("upload");
    let job = client.training().create_training_job(common::gaussian_job(uploaded.id, 2000, 3)).await.unwrap();
    let last = common::watch(client, job.into_inner().id).await.pop().expect("final job");
    assert_eq!(last.state, pb::JobState::Succeeded as i32, "job error: {}", last.error);
    let model_id = last.model_id.expect("model");

    let (name, linear) = &LinearGaussian::demo_policies().targets[0];
    let policy = linear.to_mlp().unwrap();
    let truth = LinearGaussian::demo().exact_value(linear, HORIZON as usize, 1.0).unwrap();
    let request =
        |shards| pb::EvaluatePolicyRequest { shards, ..common::request(model_id, name, &policy, HORIZON, ROLLOUTS, 5) };
    let (progress, sharded, sharded_id) = common::evaluate(client, request(Some(SHARDS))).await.expect("sharded");
    assert!(!progress.is_empty(), "a sharded evaluation reports progress");
    assert_eq!(sharded.rollouts, u64::from(ROLLOUTS), "every shard's rollouts are merged");
    assert_eq!(sharded.mean_episode_length, HORIZON as f64, "steps summed over the shards");
    assert!(sharded.data_support.is_some(), "the shards count the rollouts leaving the logged states");
    // The closed form within the same allowance for model error as one run (tests/end_to_end.rs).
    let interval = sharded.interval.expect("interval");
    let allowance = 0.05 * truth.abs() + 0.05;
    assert!(interval.low - allowance <= truth && truth <= interval.high + allowance, "{truth} vs {interval:?}");
    // One run draws other numbers, from the same distribution.
    let (_, single, _) = common::evaluate(client, request(None)).await.expect("one run");
    assert_ne!(single.value, sharded.value);
    let spread = 4.0 * (single.standard_error.powi(2) + sharded.standard_error.powi(2)).sqrt();
    assert!((single.value - sharded.value).abs() <= spread, "{} vs {} (4 sd {spread})", single.value, sharded.value);
    // Whichever process ran which shard, the same seed gives the same answer.
    let (_, again, _) = common::evaluate(client, request(Some(SHARDS))).await.expect("sharded again");
    assert_eq!((again.value, again.standard_error), (sharded.value, sharded.standard_error));
    let stored = client.get_evaluation(sharded_id).await.expect("stored");
    assert!(stored.request_json.contains(r#""shards":4"#), "{}", stored.request_json);

    // The same shards queued by hand for an evaluation no server runs: only the worker claims
    // them (a server claims its own evaluation's shards), and the merge is the server's, bit for bit.
    let store = Store::open(service.database(), Default::default()).await.expect("store");
    let created = store.create_evaluation(EvaluationSubject::Model(ModelId(model_id)), "{}", None, None).await.unwrap();
    let CreatedEvaluation::New(by_hand) = created else { unreachable!("no request key") };
    let starts = store.load_dataset(ope_store::DatasetId(uploaded.id)).await.unwrap().start_observations();
    let defaults = RolloutConfig::default();
    let config = RolloutConfig {
        horizon: HORIZON,
        gamma: 1.0,
        rollouts: u64::from(ROLLOUTS),
        seed: 5,
        confidence_level: 0.95,
        batch_size: defaults.batch_size.min(ROLLOUTS as usize),
        ..defaults
    };
    let spec = |index| ShardSpec {
        model_id,
        sampler_steps: None,
        policy: policy.clone(),
        start_states: starts.clone(),
        config: config.clone(),
        shards: SHARDS,
        index,
    };
    let tasks: Vec<String> = (0..SHARDS).map(|k| serde_json::to_string(&spec(k)).unwrap()).collect();
    let counted = |samples: &Samples| {
        (samples.value("ope_evaluation_rollouts_total", &[]), samples.value("ope_evaluation_transitions_total", &[]))
    };
    let before = counted(&scrape::metrics(metrics).await);
    store.queue_shards(by_hand.id, &tasks).await.unwrap();
    let done = wait_for_shards(&store, by_hand.id).await;
    // The worker counts the rollouts and model steps of the shards it ran (here, all of them).
    let after = counted(&scrape::metrics(metrics).await);
    let steps = f64::from(ROLLOUTS * HORIZON);
    assert_eq!((after.0 - before.0, after.1 - before.1), (f64::from(ROLLOUTS), steps));
    let outcomes: Vec<Simulated> = done.iter().map(|json| serde_json::from_str(json).unwrap()).collect();
    let merged = ope_estimators::estimate_from_shards("gaussian", &config, outcomes, 0.0).unwrap();
    assert_eq!((merged.value, merged.standard_error), (sharded.value, sharded.standard_error));
    let workers = store.shard_workers(by_hand.id).await.unwrap();
    assert!(workers.iter().all(|(_, w)| w.as_deref() == Some("test-worker")), "{workers:?}");

    // What shards cannot do is refused, naming the field.
    for (shards, message) in [
        (Some(0), "shards: 0 shards of 2000 rollouts"),
        (Some(ROLLOUTS + 1), "at most one per rollout"),
        (Some(257), "between 1 and 256 shards"),
    ] {
        let refused = common::evaluate(client, request(shards)).await.expect_err("refused");
        let status = Failure::status(&refused);
        assert_eq!(status.code(), tonic::Code::InvalidArgument, "{}", status.message());
        assert!(status.message().contains(message), "{}", status.message());
    }
    let pdwis = pb::EvaluatePolicyRequest {
        estimator: pb::Estimator::Pdwis as i32,
        dataset_id: Some(uploaded.id),
        model_id: 0,
        ..request(Some(2))
    };
    let refused = common::evaluate(client, pdwis).await.expect_err("no shards for IS");
    assert!(
        Failure::status(&refused).message().contains("only the model-based estimator"),
        "{}",
        Failure::status(&refused).message()
    );
    service.shutdown().await.expect("shutdown");
}

/// The outcomes of the evaluation's shards once all are done (within a minute).
async fn wait_for_shards(store: &Store, evaluation: EvaluationId) -> Vec<String> {
    let started = std::time::Instant::now();
    loop {
        let progress = store.shard_progress(evaluation).await.unwrap();
        assert_eq!(progress.failed, None);
        if progress.done == progress.total {
            return store.shard_results(evaluation).await.unwrap();
        }
        assert!(started.elapsed() < Duration::from_secs(60), "the worker did not run the shards: {progress:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
