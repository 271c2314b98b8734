//! The whole path on the reference system with a known answer: an MCAP file written by the
//! generator is uploaded over gRPC, the worker trains the Gaussian model, and two target
//! policies are evaluated through `EvaluatePolicy`; each closed-form true value must lie in the
//! returned interval (widened by a stated model-error allowance) and the better policy must get
//! the higher estimate.

use ope_envs::LinearGaussian;
use ope_integration_tests as common;
use ope_proto::v1 as pb;

const HORIZON: u32 = 20;

/// The interval counts Monte Carlo noise only; the model itself is fit on 10,000 noisy
/// transitions, so its one-step mean carries an estimation error that compounds over the
/// horizon. We allow 5% of the true value's magnitude (plus 0.05 absolute) on each side for it.
fn allowance(truth: f64) -> f64 {
    0.05 * truth.abs() + 0.05
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mcap_upload_train_and_evaluate_against_the_closed_form() {
    let service = common::start_with_worker().await;
    let dataset = common::demo_dataset(200, 11);
    let uploaded = service.client().upload_mcap("", "", &common::mcap_bytes(&dataset)).await.expect("upload");
    let stats = uploaded.statistics.clone().expect("statistics");
    assert_eq!(stats.steps as usize, dataset.len());
    assert_eq!(stats.episodes, 200);
    assert_eq!((stats.observation_dim, stats.action_dim), (2, 1));
    assert!(stats.has_behavior_log_probs);
    assert_eq!(stats.truncated_episodes, 200);
    // The MCAP metadata record's keys are kept; the header gave no name, so the metadata's is used.
    assert_eq!(uploaded.name, "lg-test");
    assert_eq!(uploaded.metadata.get("origin").map(String::as_str), Some("tests"));

    let job = service
        .client()
        .training()
        .create_training_job(common::gaussian_job(uploaded.id, 2000, 3))
        .await
        .expect("create job")
        .into_inner();
    assert_eq!(job.state, pb::JobState::Queued as i32);
    let events = common::watch(service.client(), job.id).await;
    let last = events.last().cloned().expect("final job");
    assert_eq!(last.state, pb::JobState::Succeeded as i32, "job error: {}", last.error);
    assert!(
        events.iter().any(|j| j.progress.as_ref().is_some_and(|p| p.step > 0 && p.step < p.total_steps)),
        "WatchJob streamed intermediate progress"
    );
    let model_id = last.model_id.expect("model id");
    let model = service
        .client()
        .training()
        .get_model(pb::GetModelRequest { id: model_id })
        .await
        .expect("get model")
        .into_inner();
    assert_eq!((model.observation_dim, model.action_dim, model.dataset_id), (2, 1, uploaded.id));
    check_self_check(&model);

    let system = LinearGaussian::demo();
    let policies = LinearGaussian::demo_policies();
    let mut results = Vec::new();
    for name in ["strong", "passive"] {
        let linear = &policies.targets.iter().find(|(n, _)| *n == name).expect("demo policy").1;
        let truth = system.exact_value(linear, HORIZON as usize, 1.0).expect("closed form");
        // The plain interval first: the rollouts' noise alone.
        let request = pb::EvaluatePolicyRequest {
            include_model_error: Some(false),
            ..common::request(model_id, name, &linear.to_mlp().expect("mlp"), HORIZON, 2000, 5)
        };
        let (progress, estimate, evaluation_id) = common::evaluate(service.client(), request).await.expect("evaluate");
        assert!(!progress.is_empty(), "progress messages before the estimate");
        let interval = estimate.interval.expect("interval");
        let a = allowance(truth);
        assert!(
            interval.low - a <= truth && truth <= interval.high + a,
            "{name}: true value {truth:.4} outside [{:.4}, {:.4}] ± {a:.4} (estimate {:.4})",
            interval.low,
            interval.high,
            estimate.value
        );
        assert_eq!(interval.level, 0.95);
        assert_eq!(interval.accounts_for, pb::IntervalSource::MonteCarlo as i32);
        assert_eq!((estimate.horizon, estimate.gamma, estimate.rollouts), (HORIZON, 1.0, 2000));
        assert!((estimate.normalized_value - estimate.value / HORIZON as f64).abs() < 1e-9);
        assert_eq!(estimate.mean_episode_length, HORIZON as f64, "the system never terminates");
        let support = estimate.data_support.expect("the model knows the box of its logged states");
        // Two observation dimensions share the 1% of logged states left outside.
        assert_eq!(support.tail, 0.0025);
        assert!(support.logged_outside > 0.0 && support.logged_outside <= 0.01, "{support:?}");
        assert!((0.0..=1.0).contains(&support.rollouts_leaving), "{support:?}");
        assert!(support.transitions_outside <= support.rollouts_leaving, "{support:?}");
        let stored = service
            .client()
            .evaluation()
            .get_evaluation(pb::GetEvaluationRequest { id: evaluation_id })
            .await
            .expect("stored")
            .into_inner();
        assert_eq!(stored.estimate.expect("stored estimate").value, estimate.value);
        results.push((name, truth, estimate.value));
    }
    let (strong, passive) = (results[0], results[1]);
    assert!(strong.1 > passive.1, "the test assumes strong is the better policy");

    // The same evaluation with the default interval, which adds model error: the bias-aware
    // interval at the behaviour policy's model error on the 20 validation episodes (one window of
    // H = 20 steps from each episode's first state, where the evaluation starts too).
    let strong_policy = policies.targets.iter().find(|(n, _)| *n == "strong").expect("demo policy").1.to_mlp().unwrap();
    let by_default = common::request(model_id, "strong", &strong_policy, HORIZON, 2000, 5);
    assert_eq!(by_default.include_model_error, None);
    let (progress, widened, evaluation_id) = common::evaluate(service.client(), by_default).await.expect("evaluate");
    assert_eq!(widened.value, strong.2, "the same rollouts give the same value");
    assert_bias_aware_at_the_check(&widened, 2000.0 - 1.0);
    let (interval, bound) = (widened.interval.expect("interval"), widened.model_error.expect("model error"));
    let base = bound.base_interval.expect("base interval");
    assert_eq!(interval.accounts_for, pb::IntervalSource::MonteCarloAndBehaviorCheck as i32);
    assert_eq!(base.accounts_for, pb::IntervalSource::MonteCarlo as i32);
    assert_eq!((bound.episodes, bound.windows), (20, 20));
    // A model fit to 10,000 transitions of this system values the behaviour policy within the
    // same allowance as the targets, so the bound stays small against the value.
    assert!(bound.bound <= allowance(strong.1) + (bound.difference_high - bound.difference), "{bound:?}");
    // Every report's total counts the check's rollouts (the last reports may be replaced by the
    // result before the stream reads them, so the test does not wait for the check's own).
    assert!(progress.iter().all(|p| p.rollouts_total > 2000 && p.rollouts_done <= p.rollouts_total), "{progress:?}");
    let stored = service.client().get_evaluation(evaluation_id).await.expect("stored");
    assert!(stored.request_json.contains(r#""include_model_error":true"#), "{}", stored.request_json);
    assert_eq!(stored.estimate.expect("stored estimate").model_error, Some(bound));
    // Another target at the same settings shares the check, kept from the first: no rollouts of
    // its own for it, the same bound.
    let passive_policy =
        policies.targets.iter().find(|(n, _)| *n == "passive").expect("demo policy").1.to_mlp().unwrap();
    let passive_request = pb::EvaluatePolicyRequest {
        include_model_error: Some(true),
        ..common::request(model_id, "passive", &passive_policy, HORIZON, 2000, 5)
    };
    let (progress, widened, _) = common::evaluate(service.client(), passive_request).await.expect("evaluate");
    let kept = widened.model_error.expect("model error");
    assert_eq!(
        (kept.bound, kept.difference, kept.difference_low, kept.windows),
        (bound.bound, bound.difference, bound.difference_low, bound.windows),
        "the kept check"
    );
    assert_eq!(progress.last().expect("progress").rollouts_total, 2000, "{progress:?}");
    assert!(strong.2 > passive.2, "the better policy gets the higher estimate: {results:?}");
    // From given start states, which no window starts at, the check stands in with every window
    // along the validation episodes (they run 50 steps: two of 20 each).
    let from_given = pb::EvaluatePolicyRequest {
        start_states: Some(pb::StartStates { observations: vec![0.0, 0.0] }),
        ..common::request(model_id, "strong", &strong_policy, HORIZON, 2000, 5)
    };
    let (_, given, _) = common::evaluate(service.client(), from_given).await.expect("evaluate");
    let tiled = given.model_error.expect("model error");
    assert_eq!((tiled.episodes, tiled.windows), (20, 40));

    // Same seed, same answer.
    let linear = &policies.targets[0].1;
    let again = common::evaluate(
        service.client(),
        common::request(model_id, "strong", &linear.to_mlp().unwrap(), HORIZON, 2000, 5),
    )
    .await
    .unwrap();
    assert_eq!(again.1.value, strong.2);

    // At a horizon no validation episode spans (they run 50 steps) the default keeps the plain
    // interval and says so, every time (the second from the answer kept from the first); asking
    // for the check there is refused, with the reason found the first time.
    let long = common::request(model_id, "strong", &strong_policy, 60, 200, 5);
    for _ in 0..2 {
        let (_, plain, _) = common::evaluate(service.client(), long.clone()).await.expect("evaluate");
        assert_eq!(plain.interval.expect("interval").accounts_for, pb::IntervalSource::MonteCarlo as i32);
        assert_eq!(plain.model_error, None);
    }
    let refused =
        common::evaluate(service.client(), pb::EvaluatePolicyRequest { include_model_error: Some(true), ..long }).await;
    common::assert_status(refused, tonic::Code::FailedPrecondition, &["hold a window of 60 steps"]);
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_without_validation_episodes_keeps_the_plain_interval_by_default() {
    let service = common::start_with_worker().await;
    let client = service.client();
    // Five episodes: the default 10% validation split holds fewer than the check's 2.
    let uploaded = client.upload_mcap("tiny", "", &common::mcap_bytes(&common::demo_dataset(5, 2))).await.unwrap();
    let trained = client.train(common::gaussian_job(uploaded.id, 50, 1), |_| {}).await.expect("train");
    let policy = LinearGaussian::demo_policies().targets[0].1.to_mlp().unwrap();
    let request = common::request(trained.model.id, "strong", &policy, HORIZON, 200, 3);
    let (_, e, _) = common::evaluate(client, request.clone()).await.expect("evaluate");
    assert_eq!(e.interval.expect("interval").accounts_for, pb::IntervalSource::MonteCarlo as i32);
    assert_eq!(e.model_error, None);
    let refused =
        common::evaluate(client, pb::EvaluatePolicyRequest { include_model_error: Some(true), ..request }).await;
    common::assert_status(refused, tonic::Code::FailedPrecondition, &["train it with a validation split"]);
    service.shutdown().await.expect("shutdown");
}

/// The model's self-check on its 20 validation episodes (10% of 200). The episodes run the time
/// limit of 50, so both default horizons (50, 200) become 50. A model fit to 10,000 transitions
/// of this system must value the behaviour policy within the estimation allowance of the logged
/// mean, beat the predictor that ignores (s, a), and never predict termination (the data has none).
fn check_self_check(model: &pb::Model) {
    let check = model.self_check.as_ref().unwrap_or_else(|| panic!("no self-check: {}", model.self_check_skipped));
    assert_eq!(check.held_out_episodes, 20);
    let [behavior] = check.behavior_value.as_slice() else { panic!("one horizon: {:?}", check.behavior_value) };
    assert_eq!((behavior.horizon, behavior.episodes), (50, 20));
    let (logged, diff) = (behavior.logged.expect("logged"), behavior.difference.expect("difference"));
    let slack = allowance(logged.mean) + (diff.high - diff.mean);
    assert!(diff.mean.abs() <= slack, "behaviour value off by {:.4} (allowed {slack:.4}): {behavior:?}", diff.mean);
    let transitions = check.transitions.expect("transitions");
    assert!(transitions.energy_score < transitions.marginal_energy_score, "{transitions:?}");
    let termination = check.termination.expect("termination");
    assert_eq!((termination.transitions, termination.terminal_transitions), (20 * 50, 0));
    assert!(termination.predicted_rate < 1e-3, "{termination:?}");
}

/// A policy that lives with the client gives the same answer as the same policy sent inline
/// (deterministic, so neither consumes the engine's random numbers).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_side_policy_matches_the_same_policy_inline() {
    use futures::StreamExt;
    use ope_core::Policy;
    use pb::{remote_evaluation_event::Event, remote_policy_message::Message};

    let service = common::start_with_worker().await;
    let uploaded = service
        .client()
        .upload_mcap("remote", "", &common::mcap_bytes(&common::demo_dataset(50, 4)))
        .await
        .expect("upload");
    let job = service
        .client()
        .training()
        .create_training_job(common::gaussian_job(uploaded.id, 300, 1))
        .await
        .expect("job")
        .into_inner();
    let model_id = common::watch(service.client(), job.id).await.pop().and_then(|j| j.model_id).expect("model");

    let mut linear = LinearGaussian::demo_policies().targets[0].1.clone();
    linear.noise_std = vec![0.0];
    let mut policy = linear.to_mlp().expect("mlp");
    let inline = common::request(model_id, "deterministic", &policy, 15, 300, 21);
    let (_, inline_estimate, _) = common::evaluate(service.client(), inline.clone()).await.expect("inline evaluation");

    let mut remote_request = inline;
    remote_request.policy = None;
    remote_request.request_id = "remote-1".into();
    let (to_server, outbound) = tokio::sync::mpsc::channel(4);
    to_server.send(pb::RemotePolicyMessage { message: Some(Message::Request(remote_request.clone())) }).await.unwrap();
    let mut events = service
        .client()
        .evaluation()
        .evaluate_remote_policy(tokio_stream::wrappers::ReceiverStream::new(outbound))
        .await
        .expect("remote evaluation")
        .into_inner();
    // The policy is deterministic, so the generator is never drawn from.
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0);
    let (mut batches, mut estimate, mut evaluation_id) = (0, None, 0);
    while let Some(event) = events.next().await {
        let event = event.expect("event");
        evaluation_id = event.evaluation_id;
        match event.event {
            Some(Event::Observations(batch)) => {
                assert_eq!(batch.observations.len(), batch.rows as usize * 2);
                let actions = policy.act(&batch.observations, &mut rng).expect("act");
                batches += 1;
                to_server
                    .send(pb::RemotePolicyMessage {
                        message: Some(Message::Actions(pb::ActionBatch { batch_id: batch.batch_id, actions })),
                    })
                    .await
                    .unwrap();
            }
            Some(Event::Estimate(e)) => {
                estimate = Some(e);
                // The estimate is the last message; closing our side lets the call complete.
                break;
            }
            Some(Event::Progress(_)) | None => {}
        }
    }
    drop(to_server);
    assert!(events.next().await.is_none(), "nothing follows the estimate");
    let estimate = estimate.expect("final estimate");
    assert!(batches >= 15, "one observation batch per step at least ({batches})");
    assert_eq!(estimate.value, inline_estimate.value);
    assert_eq!(estimate.standard_error, inline_estimate.standard_error);

    // A retry under the same request_id answers with the stored estimate and asks for no actions;
    // the same key with another horizon is refused.
    let retry = |request: pb::EvaluatePolicyRequest| {
        let mut evaluation = service.client().evaluation();
        async move {
            let (to_server, outbound) = tokio::sync::mpsc::channel(4);
            to_server.send(pb::RemotePolicyMessage { message: Some(Message::Request(request)) }).await.unwrap();
            let events =
                evaluation.evaluate_remote_policy(tokio_stream::wrappers::ReceiverStream::new(outbound)).await?;
            let events: Vec<_> = events.into_inner().collect().await;
            events.into_iter().collect::<Result<Vec<_>, tonic::Status>>()
        }
    };
    let answered = retry(remote_request.clone()).await.expect("retried remote evaluation");
    assert_eq!(answered.len(), 1, "one message, no observation batches: {answered:?}");
    assert_eq!(answered[0].evaluation_id, evaluation_id);
    assert_eq!(answered[0].event, Some(Event::Estimate(estimate)));
    let refused =
        retry(pb::EvaluatePolicyRequest { horizon: 16, ..remote_request }).await.expect_err("another horizon");
    assert_eq!(refused.code(), tonic::Code::AlreadyExists, "{}", refused.message());
    service.shutdown().await.expect("shutdown");
}

/// The CDSB model kind goes through the same path: trained by the worker from typed
/// hyperparameters, streamed progress by stage, loaded for `EvaluatePolicy`. The model is tiny
/// (a smoke test of the plumbing, not of accuracy: DSM only, 64 × 2, 1500 steps), so only the
/// ranking and a loose error bound are checked. Such a model is biased by 15–21% of the true
/// value on the passive policy (measured over training seeds 1 and 2), so the bound is 25%: a
/// model that the plumbing broke (wrong normalisation, conditions or checkpoint) is off by far more.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_bridge_model_trains_and_evaluates_through_the_service() {
    let service = common::start_with_worker().await;
    let uploaded = service
        .client()
        .upload_mcap("cdsb", "", &common::mcap_bytes(&common::demo_dataset(200, 11)))
        .await
        .expect("upload");
    let request = pb::CreateTrainingJobRequest {
        dataset_id: uploaded.id,
        kind: pb::ModelKind::Cdsb as i32,
        hyperparameters: Some(pb::create_training_job_request::Hyperparameters::Cdsb(pb::CdsbHyperparameters {
            hidden_size: Some(64),
            blocks: Some(2),
            dsm_steps: Some(1500),
            bridge_stages: Some(0),
            sampling_steps: Some(20),
            head_steps: Some(600),
            ..Default::default()
        })),
        seed: 2,
        // One model: the bound above is a single model's (the kind's default is 5 members).
        ensemble_size: Some(1),
        ..Default::default()
    };
    let job = service.client().training().create_training_job(request).await.expect("create job").into_inner();
    assert_eq!(job.kind, pb::ModelKind::Cdsb as i32);
    let events = common::watch(service.client(), job.id).await;
    let last = events.last().cloned().expect("final job");
    assert_eq!(last.state, pb::JobState::Succeeded as i32, "job error: {}", last.error);
    let stages: Vec<String> = events.iter().filter_map(|j| j.progress.as_ref().map(|p| p.stage.clone())).collect();
    assert!(stages.iter().any(|s| s == "dsm"), "stages seen: {stages:?}");
    let model_id = last.model_id.expect("model");

    let system = LinearGaussian::demo();
    let mut estimates = Vec::new();
    for (name, linear) in
        LinearGaussian::demo_policies().targets.iter().filter(|(n, _)| *n == "strong" || *n == "passive")
    {
        let truth = system.exact_value(linear, HORIZON as usize, 1.0).unwrap();
        let (_, e, _) = common::evaluate(
            service.client(),
            common::request(model_id, name, &linear.to_mlp().unwrap(), HORIZON, 500, 3),
        )
        .await
        .expect("evaluate");
        assert!(e.value.is_finite() && e.standard_error > 0.0);
        assert!((e.value - truth).abs() <= 0.25 * truth.abs(), "{name}: estimate {:.3} vs truth {truth:.3}", e.value);
        assert_eq!(e.estimator, "model-based/cdsb");
        estimates.push(e.value);
    }
    assert!(estimates[0] > estimates[1], "strong is estimated above passive: {estimates:?}");

    // An evaluation may set the sampler's steps: the trained ones reproduce the default bit for
    // bit, 3 sample otherwise and are recorded with the evaluation; 0 is refused.
    let (strong, linear) = &LinearGaussian::demo_policies().targets[0];
    let at = |sampler_steps: Option<u32>| pb::EvaluatePolicyRequest {
        sampler_steps,
        ..common::request(model_id, strong, &linear.to_mlp().unwrap(), HORIZON, 200, 4)
    };
    let value = |r| async { common::evaluate(service.client(), r).await.expect("evaluate").1.value };
    let config: serde_json::Value = serde_json::from_str(&last.config_json).expect("job config");
    let trained = config["hyperparameters"]["sampler"]["steps"].as_u64().expect("sampler steps") as u32;
    assert_eq!(value(at(None)).await, value(at(Some(trained))).await);
    let (_, few, few_id) = common::evaluate(service.client(), at(Some(3))).await.expect("evaluate at 3 steps");
    assert_ne!(few.value, value(at(None)).await);
    let stored = service.client().get_evaluation(few_id).await.expect("stored evaluation");
    assert!(stored.request_json.contains(r#""sampler_steps":3"#), "{}", stored.request_json);
    let refused = common::evaluate(service.client(), at(Some(0))).await.expect_err("0 steps");
    let status = common::Failure::status(&refused);
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{}", status.message());
    assert!(status.message().contains("sampler_steps: 0 is outside [1, 1000]"), "{}", status.message());
    service.shutdown().await.expect("shutdown");
}

/// A job that names no ensemble size gets its kind's: five members for CDSB (whose default
/// interval needs the members' spread) and one for the Gaussian model, recorded in the
/// job's config.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_without_an_ensemble_size_gets_its_kinds_default() {
    // No worker: the jobs stay queued, nothing trains.
    let service = common::start(Default::default(), None).await;
    let uploaded = service
        .client()
        .upload_mcap("defaults", "", &common::mcap_bytes(&common::demo_dataset(20, 3)))
        .await
        .expect("upload");
    for (kind, members) in [(pb::ModelKind::Cdsb, 5), (pb::ModelKind::Gaussian, 1)] {
        let request = pb::CreateTrainingJobRequest { dataset_id: uploaded.id, kind: kind as i32, ..Default::default() };
        let job = service.client().training().create_training_job(request).await.expect("job").into_inner();
        let config: serde_json::Value = serde_json::from_str(&job.config_json).expect("job config");
        assert_eq!(config["ensemble_size"], members, "{kind:?}: {}", job.config_json);
    }
    service.shutdown().await.expect("shutdown");
}

/// The same steps streamed as Step messages or sent as an MCAP file make the same dataset, and
/// the listing pages through everything stored.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn step_streams_and_mcap_files_store_the_same_dataset_and_pages_cover_all() {
    let service = common::start(Default::default(), None).await;
    let dataset = common::demo_dataset(30, 8);
    let from_mcap = service.client().upload_mcap("mcap", "", &common::mcap_bytes(&dataset)).await.expect("mcap upload");
    let from_steps = service
        .client()
        .upload_steps("steps", "", ope_ingest::steps_from_dataset(&dataset))
        .await
        .expect("steps upload");
    assert_eq!(from_mcap.statistics, from_steps.statistics);
    assert_eq!(from_steps.name, "steps");
    for i in 0..3 {
        service
            .client()
            .upload_steps(&format!("extra-{i}"), "", ope_ingest::steps_from_dataset(&dataset))
            .await
            .expect("upload");
    }
    let (mut token, mut names) = (String::new(), Vec::new());
    loop {
        let page = service
            .client()
            .datasets()
            .list_datasets(pb::ListDatasetsRequest { page_size: 2, page_token: token })
            .await
            .expect("page")
            .into_inner();
        assert!(page.datasets.len() <= 2);
        names.extend(page.datasets.into_iter().map(|d| d.name));
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
    }
    assert_eq!(names, vec!["mcap", "steps", "extra-0", "extra-1", "extra-2"]);
    service.shutdown().await.expect("shutdown");
}

/// The estimate's interval is the bias-aware one at the behaviour check's bound, the largest gap
/// the check's interval on the model-minus-logged difference allows.
fn assert_bias_aware_at_the_check(estimate: &pb::ValueEstimate, degrees_of_freedom: f64) {
    let interval = estimate.interval.as_ref().expect("interval");
    let bound = estimate.model_error.as_ref().expect("model error");
    let base = bound.base_interval.as_ref().expect("base interval");
    assert_eq!(interval.method, pb::IntervalMethod::BiasAware as i32);
    assert_eq!(base.method, pb::IntervalMethod::StudentT as i32);
    assert!(bound.difference_low <= bound.difference && bound.difference <= bound.difference_high, "{bound:?}");
    assert_eq!(bound.bound, bound.difference_low.abs().max(bound.difference_high.abs()));
    // The bias-aware interval at the bound: centred on the estimate, longer than either the bound
    // or the plain interval, shorter than the plain interval widened by the bound on each side.
    let se = estimate.standard_error;
    let half = se * ope_core::bias_aware_critical_value(interval.level, degrees_of_freedom, bound.bound / se);
    let base_half = (base.high - base.low) / 2.0;
    assert!(
        (interval.low - (estimate.value - half)).abs() < 1e-9 && (interval.high - (estimate.value + half)).abs() < 1e-9,
        "{interval:?} is not {} ± {half}",
        estimate.value
    );
    assert!(
        half >= bound.bound.max(base_half) && half <= base_half + bound.bound + 1e-9,
        "{interval:?} {base:?} {bound:?}"
    );
}

/// A bootstrap ensemble puts model uncertainty into the interval: the closed-form true values
/// lie inside it with no extra allowance, and the interval says what it accounts for.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ensemble_intervals_cover_the_closed_form_without_an_allowance() {
    let service = common::start_with_worker().await;
    let uploaded = service
        .client()
        .upload_mcap("ensemble", "", &common::mcap_bytes(&common::demo_dataset(200, 11)))
        .await
        .expect("upload");
    let mut request = common::gaussian_job(uploaded.id, 1500, 4);
    request.ensemble_size = Some(4);
    let job = service.client().training().create_training_job(request).await.expect("job").into_inner();
    let events = common::watch(service.client(), job.id).await;
    let last = events.last().cloned().expect("final job");
    assert_eq!(last.state, pb::JobState::Succeeded as i32, "job error: {}", last.error);
    assert!(events.iter().any(|j| j.progress.as_ref().is_some_and(|p| p.stage.starts_with("member 4/4"))));
    let model_id = last.model_id.expect("model");
    let model = service.client().training().get_model(pb::GetModelRequest { id: model_id }).await.expect("model");
    let self_check = model.into_inner().self_check.expect("self-check");
    let validation = self_check.held_out_episodes as u64;
    // The stored self-check compares the members on their out-of-bag episodes as well.
    let compared = self_check.behavior_value[0].episodes as u64;
    assert!(compared > 2 * validation, "self-check compared {compared} episodes, {validation} held out");

    let system = LinearGaussian::demo();
    for (name, linear) in
        LinearGaussian::demo_policies().targets.iter().filter(|(n, _)| *n == "strong" || *n == "passive")
    {
        let truth = system.exact_value(linear, HORIZON as usize, 1.0).unwrap();
        let plain = pb::EvaluatePolicyRequest {
            include_model_error: Some(false),
            ..common::request(model_id, name, &linear.to_mlp().unwrap(), HORIZON, 2000, 6)
        };
        let (_, e, _) = common::evaluate(service.client(), plain).await.expect("evaluate");
        let i = e.interval.expect("interval");
        assert_eq!(i.accounts_for, pb::IntervalSource::MonteCarloAndEnsemble as i32);
        assert_eq!(e.estimator, "model-based/gaussian-ensemble-4");
        assert!(i.low <= truth && truth <= i.high, "{name}: {truth:.3} outside [{:.3}, {:.3}]", i.low, i.high);

        // With the behaviour check, the default, the same ensemble interval becomes bias-aware at the check's
        // bound, which the members ran together (the check's rollouts are split among them as the target's are).
        let with_error = common::request(model_id, name, &linear.to_mlp().unwrap(), HORIZON, 2000, 6);
        let (_, widened, _) = common::evaluate(service.client(), with_error).await.expect("evaluate");
        assert_bias_aware_at_the_check(&widened, 3.0);
        let (wide, bound) = (widened.interval.expect("interval"), widened.model_error.expect("model error"));
        let base = bound.base_interval.expect("base interval");
        assert_eq!(wide.accounts_for, pb::IntervalSource::MonteCarloEnsembleAndBehaviorCheck as i32);
        assert_eq!((base.low, base.high, base.accounts_for), (i.low, i.high, i.accounts_for), "the same rollouts");
        assert_eq!(widened.value, e.value);
        // Each member is compared on the validation split and on the training episodes its
        // resample left out: with four members nearly every training episode is among them.
        assert!(bound.episodes > 2 * validation, "{} episodes compared, {validation} held out", bound.episodes);
    }
    let mut too_big = common::gaussian_job(uploaded.id, 10, 0);
    too_big.ensemble_size = Some(100);
    let err = service.client().training().create_training_job(too_big).await.expect_err("too many members");
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert!(err.message().contains("ensemble_size"), "{}", err.message());
    service.shutdown().await.expect("shutdown");
}
