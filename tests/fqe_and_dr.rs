//! Fitted Q evaluation and the doubly robust estimator through the real service: an FQE model is
//! trained as an ordinary job for one target policy on a linear-Gaussian dataset with logged
//! propensities, then evaluated with ESTIMATOR_FQE and ESTIMATOR_DR against the closed-form value;
//! requests the model cannot answer (another policy, horizon, kind, a deterministic target) are
//! refused with the right code and the reason; data without propensities gets a fitted behaviour
//! policy.

use ope_core::MlpPolicy;
use ope_envs::{LinearGaussian, LinearPolicy};
use ope_integration_tests::{self as common, status_of};
use ope_proto::v1 as pb;
use pb::create_training_job_request::Hyperparameters;
use tonic::Code;

const HORIZON: u32 = 10;

/// The target of `importance_sampling.rs`: close enough to the behaviour policy that 300 episodes
/// give an effective sample size in the hundreds at H = 10.
fn target() -> LinearPolicy {
    LinearPolicy { gain: vec![vec![-0.3, -0.5]], offset: vec![0.0], noise_std: vec![0.35] }
}

fn fqe_job(dataset_id: i64, policy: &MlpPolicy, steps: u32) -> pb::CreateTrainingJobRequest {
    pb::CreateTrainingJobRequest {
        dataset_id,
        kind: pb::ModelKind::Fqe as i32,
        hyperparameters: Some(Hyperparameters::Fqe(pb::FqeHyperparameters {
            policy: Some(ope_client::policy_message("target", policy)),
            horizon: HORIZON,
            gamma: Some(1.0),
            hidden_sizes: vec![32, 32],
            steps: Some(steps),
            batch_size: Some(128),
            learning_rate: Some(1e-3),
            target_update_every: Some(25),
            eval_every: Some(250),
            checkpoint_every: Some(500),
            ..Default::default()
        })),
        seed: 5,
        ..Default::default()
    }
}

fn request(model_id: i64, policy: &MlpPolicy, estimator: pb::Estimator) -> pb::EvaluatePolicyRequest {
    pb::EvaluatePolicyRequest {
        model_id,
        policy: Some(ope_client::policy_message("target", policy)),
        horizon: HORIZON,
        gamma: 1.0,
        confidence_level: 0.95,
        seed: 3,
        estimator: estimator as i32,
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fqe_and_dr_are_trained_as_a_job_and_estimate_the_closed_form_value() {
    let service = common::start_with_worker().await;
    let client = service.client();
    let uploaded = client.upload_mcap("lg", "", &common::mcap_bytes(&common::demo_dataset(300, 21))).await.unwrap();
    let truth = LinearGaussian::demo().exact_value(&target(), HORIZON as usize, 1.0).unwrap();
    let policy = target().to_mlp().unwrap();

    let mut stages = Vec::new();
    let trained = client
        .train(fqe_job(uploaded.id, &policy, 1500), |j| stages.extend(j.progress.as_ref().map(|p| p.stage.clone())))
        .await
        .expect("train");
    assert_eq!(trained.model.kind, pb::ModelKind::Fqe as i32);
    assert!(stages.iter().any(|s| s == "fitted-q"), "{stages:?}");
    let metrics: serde_json::Value = serde_json::from_str(&trained.model.metrics_json).unwrap();
    assert_eq!(metrics["policy_digest"].as_str().map(str::len), Some(16), "{metrics}");
    let model = trained.model.id;

    // The tolerance: 10% of the value (a cost of about −8 at H = 10); PDWIS on these episodes
    // misses by a few percent, and the Q-function is fitted on the same data.
    let tolerance = 0.1 * truth.abs();
    let (progress, fqe, id) = common::evaluate(client, request(model, &policy, pb::Estimator::Fqe)).await.unwrap();
    assert!(progress.is_empty(), "FQE answers with the estimate alone");
    assert!((fqe.value - truth).abs() < tolerance, "FQE {:.4} vs exact {truth:.4}", fqe.value);
    let interval = fqe.interval.unwrap();
    assert_eq!(interval.accounts_for, pb::IntervalSource::FqeStartStates as i32);
    assert!(interval.low < fqe.value && fqe.value < interval.high, "{interval:?}");
    assert_eq!((fqe.estimator.as_str(), fqe.rollouts, fqe.model_id, fqe.dataset_id), ("fqe", 300, model, uploaded.id));
    let stored = client.evaluation().get_evaluation(pb::GetEvaluationRequest { id }).await.unwrap().into_inner();
    assert_eq!(stored.estimate.as_ref(), Some(&fqe));
    assert!(stored.request_json.contains(r#""estimator":"fqe""#), "{}", stored.request_json);

    let (_, dr, _) = common::evaluate(client, request(model, &policy, pb::Estimator::Dr)).await.unwrap();
    let (_, pdwis, _) = common::evaluate(
        client,
        pb::EvaluatePolicyRequest {
            model_id: 0,
            dataset_id: Some(uploaded.id),
            ..request(0, &policy, pb::Estimator::Pdwis)
        },
    )
    .await
    .unwrap();
    assert!((dr.value - truth).abs() < tolerance, "DR {:.4} vs exact {truth:.4}", dr.value);
    assert_eq!(dr.estimator, "doubly-robust/wdr");
    let (dr_diag, is_diag) = (dr.importance.unwrap(), pdwis.importance.unwrap());
    assert_eq!(dr_diag.effective_sample_size, is_diag.effective_sample_size, "the same weights");
    // The Q-function is a control variate: it must take variance out of the weighted rewards.
    assert!(
        dr.standard_error < pdwis.standard_error,
        "DR se {} vs PDWIS se {}",
        dr.standard_error,
        pdwis.standard_error
    );
    assert_eq!(dr.interval.unwrap().accounts_for, pb::IntervalSource::ImportanceSampling as i32);

    // Requests the model cannot answer.
    let other =
        LinearPolicy { gain: vec![vec![-0.4, -0.8]], offset: vec![0.0], noise_std: vec![0.2] }.to_mlp().unwrap();
    for estimator in [pb::Estimator::Fqe, pb::Estimator::Dr] {
        let s = status_of(common::evaluate(client, request(model, &other, estimator)).await);
        assert_eq!(s.code(), Code::FailedPrecondition, "{}", s.message());
        assert!(s.message().contains("digest"), "{}", s.message());
        let s = status_of(
            common::evaluate(client, pb::EvaluatePolicyRequest { horizon: 8, ..request(model, &policy, estimator) })
                .await,
        );
        assert_eq!(s.code(), Code::FailedPrecondition, "{}", s.message());
        assert!(s.message().contains("horizon 10"), "{}", s.message());
        let s = status_of(common::evaluate(client, request(0, &policy, estimator)).await);
        assert_eq!(s.code(), Code::InvalidArgument, "{}", s.message());
        assert!(s.message().starts_with("model_id:"), "{}", s.message());
    }
    let s = status_of(common::evaluate(client, request(model, &policy, pb::Estimator::ModelBased)).await);
    assert_eq!(s.code(), Code::FailedPrecondition, "{}", s.message());
    assert!(s.message().contains("ESTIMATOR_FQE"), "{}", s.message());
    let gaussian = client.train(common::gaussian_job(uploaded.id, 20, 1), |_| {}).await.unwrap();
    let s = status_of(common::evaluate(client, request(gaussian.model.id, &policy, pb::Estimator::Fqe)).await);
    assert_eq!(s.code(), Code::FailedPrecondition, "{}", s.message());
    assert!(s.message().contains("MODEL_KIND_FQE"), "{}", s.message());
    for (r, field) in [
        (
            pb::EvaluatePolicyRequest { dataset_id: Some(uploaded.id), ..request(model, &policy, pb::Estimator::Dr) },
            "dataset_id",
        ),
        (
            pb::EvaluatePolicyRequest {
                start_states: Some(pb::StartStates { observations: vec![0.0, 0.0] }),
                ..request(model, &policy, pb::Estimator::Dr)
            },
            "start_states",
        ),
    ] {
        let s = status_of(common::evaluate(client, r).await);
        assert_eq!(s.code(), Code::InvalidArgument, "{field}: {}", s.message());
        assert!(s.message().starts_with(field), "{field}: {}", s.message());
    }

    // A training request without its policy is refused at once, naming the field.
    let mut bare = fqe_job(uploaded.id, &policy, 10);
    if let Some(Hyperparameters::Fqe(h)) = &mut bare.hyperparameters {
        h.policy = None;
    }
    let s = status_of(client.create_training_job(bare).await);
    assert_eq!(s.code(), Code::InvalidArgument, "{}", s.message());
    assert!(s.message().contains("fqe.policy"), "{}", s.message());

    // DR needs a stochastic target (FQE itself does not).
    let mut deterministic = policy.clone();
    deterministic.noise_std = vec![0.0];
    let greedy = client.train(fqe_job(uploaded.id, &deterministic, 20), |_| {}).await.unwrap().model.id;
    common::evaluate(client, request(greedy, &deterministic, pb::Estimator::Fqe))
        .await
        .expect("FQE of a deterministic policy");
    let s = status_of(common::evaluate(client, request(greedy, &deterministic, pb::Estimator::Dr)).await);
    assert_eq!(s.code(), Code::FailedPrecondition, "{}", s.message());
    assert!(s.message().contains("stochastic target policy"), "{}", s.message());
    let mut unlogged = common::demo_dataset(20, 3);
    unlogged.behavior_log_probs = None;
    let bare = client.upload_mcap("bare", "", &common::mcap_bytes(&unlogged)).await.unwrap();
    let blind = client.train(fqe_job(bare.id, &policy, 20), |_| {}).await.unwrap().model.id;
    // Without logged propensities DR weights by a fitted behaviour policy, and says so.
    let (_, e, _) = common::evaluate(client, request(blind, &policy, pb::Estimator::Dr)).await.expect("DR, fitted μ");
    let diag = e.importance.unwrap();
    assert!(!diag.propensities_logged && diag.behavior_fit.is_some(), "{diag:?}");
    // FQE has one interval; DR takes the Bernstein one on request.
    let s = status_of(
        common::evaluate(
            client,
            pb::EvaluatePolicyRequest {
                interval_method: pb::IntervalMethod::EmpiricalBernstein as i32,
                ..request(blind, &policy, pb::Estimator::Fqe)
            },
        )
        .await,
    );
    assert_eq!(s.code(), Code::InvalidArgument, "{}", s.message());
    assert!(s.message().starts_with("interval_method: "), "{}", s.message());
    let (_, e, _) = common::evaluate(
        client,
        pb::EvaluatePolicyRequest {
            interval_method: pb::IntervalMethod::EmpiricalBernstein as i32,
            ..request(blind, &policy, pb::Estimator::Dr)
        },
    )
    .await
    .unwrap();
    assert_eq!(e.interval, e.importance.unwrap().bernstein_interval);
    service.shutdown().await.expect("shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn model_based_dr_corrects_a_transition_model_with_the_logged_episodes() {
    let service = common::start_with_worker().await;
    let client = service.client();
    let uploaded = client.upload_mcap("lg", "", &common::mcap_bytes(&common::demo_dataset(300, 21))).await.unwrap();
    let truth = LinearGaussian::demo().exact_value(&target(), HORIZON as usize, 1.0).unwrap();
    let policy = target().to_mlp().unwrap();
    // A Gaussian model trained for a few steps only: its own value is off.
    let model = client.train(common::gaussian_job(uploaded.id, 30, 2), |_| {}).await.expect("train").model.id;
    let model_based =
        pb::EvaluatePolicyRequest { rollouts: 2000, ..request(model, &policy, pb::Estimator::ModelBased) };
    let (_, plain, _) = common::evaluate(client, model_based).await.unwrap();

    let (progress, dr, id) = common::evaluate(client, request(model, &policy, pb::Estimator::ModelDr)).await.unwrap();
    // 300 episodes of 50 steps at H = 10: 10 Q, 9 V(s') and one V(s₀) per episode, 4 rollouts each.
    assert_eq!(progress.last().map(|p| (p.rollouts_done, p.rollouts_total)), Some((24_000, 24_000)));
    assert_eq!(
        (dr.estimator.as_str(), dr.model_id, dr.dataset_id),
        ("doubly-robust/model-gaussian", model, uploaded.id)
    );
    assert!(dr.wall_time_seconds > 0.0, "the rollouts are timed");
    let diag = dr.importance.as_ref().expect("the weights' diagnostics");
    assert!(diag.propensities_logged && diag.effective_sample_size > 50.0, "{diag:?}");
    // Within 4 of its standard errors of the exact value (an unbiased estimate with a correct
    // standard error misses that with probability 6·10⁻⁵), and closer than the model's own value.
    eprintln!("truth {truth:.3}; model {:.3}; model-based DR {:.3} ± {:.3}", plain.value, dr.value, dr.standard_error);
    assert!(
        (dr.value - truth).abs() < 4.0 * dr.standard_error,
        "DR {:.3} ± {:.3} vs {truth:.3}",
        dr.value,
        dr.standard_error
    );
    assert!((plain.value - truth).abs() > 4.0 * dr.standard_error, "the model alone is off: {:.3}", plain.value);
    let stored = client.evaluation().get_evaluation(pb::GetEvaluationRequest { id }).await.unwrap().into_inner();
    assert!(stored.request_json.contains(r#""rollouts_per_value":4"#), "{}", stored.request_json);

    // What it refuses.
    let refused =
        |request: pb::EvaluatePolicyRequest| async move { status_of(common::evaluate(client, request).await) };
    let s = refused(pb::EvaluatePolicyRequest {
        dataset_id: Some(uploaded.id),
        ..request(model, &policy, pb::Estimator::ModelDr)
    })
    .await;
    assert_eq!((s.code(), s.message().starts_with("dataset_id:")), (Code::InvalidArgument, true), "{}", s.message());
    let s =
        refused(pb::EvaluatePolicyRequest { rollouts: 5000, ..request(model, &policy, pb::Estimator::ModelDr) }).await;
    assert_eq!((s.code(), s.message().starts_with("rollouts:")), (Code::InvalidArgument, true), "{}", s.message());
    let deterministic = LinearPolicy { noise_std: vec![0.0], ..target() }.to_mlp().unwrap();
    let s = refused(request(model, &deterministic, pb::Estimator::ModelDr)).await;
    assert_eq!(s.code(), Code::FailedPrecondition, "{}", s.message());
    let fqe = client.train(fqe_job(uploaded.id, &policy, 50), |_| {}).await.expect("fqe").model.id;
    let s = refused(request(fqe, &policy, pb::Estimator::ModelDr)).await;
    assert_eq!(s.code(), Code::FailedPrecondition, "{}", s.message());
    assert!(s.message().contains("transition model"), "{}", s.message());
    service.shutdown().await.expect("shutdown");
}
