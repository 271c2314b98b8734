//! Importance sampling through the real service: a linear-Gaussian dataset with logged
//! propensities is uploaded, a stochastic target is evaluated with PDWIS and WIS from the
//! dataset (no model) and from a model's training dataset, and the closed-form value must lie in
//! the returned intervals; the empirical-Bernstein interval on request; a dataset without
//! propensities is weighted with a fitted behaviour policy; model rollouts report the return
//! distribution; what IS cannot weight, and levels out of range, are refused with the reason.

use ope_core::MlpPolicy;
use ope_envs::{LinearGaussian, LinearPolicy};
use ope_integration_tests::{self as common, status_of};
use ope_proto::v1 as pb;
use tonic::Code;

const HORIZON: u32 = 10;

/// A stronger, less noisy controller than the demo behaviour policy (gain [-0.2, -0.4], σ 0.4),
/// close enough that 300 episodes give an effective sample size in the hundreds at H = 10.
fn target() -> LinearPolicy {
    LinearPolicy { gain: vec![vec![-0.3, -0.5]], offset: vec![0.0], noise_std: vec![0.35] }
}

fn request(
    dataset_id: Option<i64>,
    model_id: i64,
    policy: &MlpPolicy,
    estimator: pb::Estimator,
) -> pb::EvaluatePolicyRequest {
    pb::EvaluatePolicyRequest {
        model_id,
        dataset_id,
        policy: Some(ope_client::policy_message("target", policy)),
        horizon: HORIZON,
        gamma: 1.0,
        confidence_level: 0.95,
        estimator: estimator as i32,
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pdwis_and_wis_cover_the_closed_form_value() {
    let service = common::start_with_worker().await;
    let client = service.client();
    let uploaded = client.upload_mcap("is", "", &common::mcap_bytes(&common::demo_dataset(300, 21))).await.unwrap();
    assert!(uploaded.statistics.as_ref().unwrap().has_behavior_log_probs);
    let truth = LinearGaussian::demo().exact_value(&target(), HORIZON as usize, 1.0).unwrap();
    let policy = target().to_mlp().unwrap();

    let mut by_dataset = Vec::new();
    for estimator in [pb::Estimator::Pdwis, pb::Estimator::Wis] {
        let (progress, e, id) =
            common::evaluate(client, request(Some(uploaded.id), 0, &policy, estimator)).await.expect("evaluate");
        assert!(progress.is_empty(), "importance sampling answers with the estimate alone");
        let interval = e.interval.unwrap();
        assert!(
            interval.low <= truth && truth <= interval.high,
            "{estimator:?}: true value {truth:.4} outside [{:.4}, {:.4}] (estimate {:.4})",
            interval.low,
            interval.high,
            e.value
        );
        assert_eq!((interval.level, interval.accounts_for), (0.95, pb::IntervalSource::ImportanceSampling as i32));
        let diag = e.importance.clone().expect("diagnostics");
        let bernstein = diag.bernstein_interval.unwrap();
        assert!(bernstein.low <= truth && truth <= bernstein.high, "{estimator:?}: {bernstein:?}");
        assert!(bernstein.high - bernstein.low > interval.high - interval.low, "the bound is the wider one");
        assert!(diag.effective_sample_size > 50.0 && diag.effective_sample_size < 300.0, "{diag:?}");
        assert!(diag.min_effective_sample_size <= diag.effective_sample_size);
        assert!((diag.log_weight_clip - 0.5 * 300f64.ln()).abs() < 1e-12, "the default clip is ½ ln n");
        assert!(diag.propensities_logged);
        assert_eq!(diag.truncated_before_horizon, 0, "the 50-step episodes reach H = 10");
        assert_eq!(diag.weights, if estimator == pb::Estimator::Pdwis { 3000 } else { 300 });
        assert_eq!((e.model_id, e.dataset_id, e.rollouts, e.horizon), (0, uploaded.id, 300, HORIZON));
        assert_eq!(e.mean_episode_length, HORIZON as f64);
        assert!(e.estimator.starts_with("importance-sampling/"), "{}", e.estimator);

        // Stored and read back, listed with its dataset.
        let stored = client.evaluation().get_evaluation(pb::GetEvaluationRequest { id }).await.unwrap().into_inner();
        assert_eq!((stored.model_id, stored.dataset_id), (0, uploaded.id));
        assert_eq!(stored.estimate.as_ref(), Some(&e));
        assert!(stored.request_json.contains(r#""log_weight_clip":null"#), "{}", stored.request_json);
        by_dataset.push(e);
    }
    let listed = client
        .evaluation()
        .list_evaluations(pb::ListEvaluationsRequest { dataset_id: Some(uploaded.id), ..Default::default() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.evaluations.len(), 2);

    // Through a model's training dataset: the same episodes, the same estimate.
    let trained = client.train(common::gaussian_job(uploaded.id, 50, 1), |_| {}).await.expect("train");
    let (_, e, _) =
        common::evaluate(client, request(None, trained.model.id, &policy, pb::Estimator::Pdwis)).await.unwrap();
    assert_eq!((e.value, e.model_id, e.dataset_id), (by_dataset[0].value, trained.model.id, uploaded.id));

    // A clip that bites is counted.
    let mut clipped = request(Some(uploaded.id), 0, &policy, pb::Estimator::Pdwis);
    clipped.log_weight_clip = Some(0.1);
    let (_, e, _) = common::evaluate(client, clipped).await.unwrap();
    let diag = e.importance.unwrap();
    assert!(diag.clipped_weights > 0 && diag.log_weight_clip == 0.1, "{diag:?}");

    // What importance sampling cannot weight.
    let mut deterministic = policy.clone();
    deterministic.noise_std = vec![0.0];
    let s =
        status_of(common::evaluate(client, request(Some(uploaded.id), 0, &deterministic, pb::Estimator::Pdwis)).await);
    assert_eq!(s.code(), Code::FailedPrecondition, "{}", s.message());
    assert!(s.message().starts_with("importance sampling needs a stochastic target policy: "), "{}", s.message());

    // Without logged propensities a behaviour policy is fitted, and the response says so.
    let mut unlogged = common::demo_dataset(300, 21);
    unlogged.behavior_log_probs = None;
    let bare = client.upload_mcap("bare", "", &common::mcap_bytes(&unlogged)).await.unwrap();
    let (_, e, _) = common::evaluate(client, request(Some(bare.id), 0, &policy, pb::Estimator::Wis)).await.unwrap();
    let diag = e.importance.unwrap();
    assert!(!diag.propensities_logged, "{diag:?}");
    let fit = diag.behavior_fit.expect("the fit is described");
    assert!((fit.noise_std[0] - 0.4).abs() < 0.02 && fit.censored_actions == 0, "{fit:?}");
    assert!(
        (e.value - by_dataset[1].value).abs() < 3.0 * by_dataset[1].standard_error,
        "{} vs {}",
        e.value,
        by_dataset[1].value
    );
    // Actions that never vary cannot be fitted: no density, with the reason.
    let mut constant = common::demo_dataset(20, 3);
    constant.behavior_log_probs = None;
    constant.actions.iter_mut().for_each(|a| *a = 0.25);
    let flat = client.upload_mcap("flat", "", &common::mcap_bytes(&constant)).await.unwrap();
    let s = status_of(common::evaluate(client, request(Some(flat.id), 0, &policy, pb::Estimator::Pdwis)).await);
    assert_eq!(s.code(), Code::FailedPrecondition, "{}", s.message());
    assert!(s.message().contains("behavior_log_prob") && s.message().contains("dimension 0"), "{}", s.message());

    // The empirical-Bernstein interval on request: the estimate's interval, and both in the diagnostics.
    let bernstein = pb::EvaluatePolicyRequest {
        interval_method: pb::IntervalMethod::EmpiricalBernstein as i32,
        ..request(Some(uploaded.id), 0, &policy, pb::Estimator::Pdwis)
    };
    let (_, e, _) = common::evaluate(client, bernstein).await.unwrap();
    let (interval, diag) = (e.interval.unwrap(), e.importance.unwrap());
    assert_eq!(Some(interval), diag.bernstein_interval);
    assert_eq!(
        (interval.method, interval.accounts_for),
        (pb::IntervalMethod::EmpiricalBernstein as i32, pb::IntervalSource::ImportanceSampling as i32)
    );
    assert_eq!(diag.t_interval, by_dataset[0].interval, "the default is the t-interval");
    assert_eq!(by_dataset[0].interval.unwrap().method, pb::IntervalMethod::StudentT as i32);

    // The return distribution of model rollouts, and its levels checked.
    let rollouts = pb::EvaluatePolicyRequest {
        rollouts: 400,
        return_quantile_levels: vec![0.1, 0.5],
        cvar_levels: vec![0.25],
        ..request(None, trained.model.id, &policy, pb::Estimator::ModelBased)
    };
    let (_, e, _) = common::evaluate(client, rollouts.clone()).await.unwrap();
    let d = e.return_distribution.expect("requested");
    assert_eq!((d.quantiles.len(), d.cvar.len()), (2, 1));
    let (q10, q50, cvar) = (d.quantiles[0], d.quantiles[1], d.cvar[0]);
    assert!(cvar.value < q50.value && q10.value < q50.value, "{d:?}");
    let i = q50.interval.unwrap();
    assert!(
        i.low <= q50.value && q50.value <= i.high && i.method == pb::IntervalMethod::OrderStatistics as i32,
        "{i:?}"
    );
    assert_eq!(cvar.interval.unwrap().accounts_for, pb::IntervalSource::MonteCarlo as i32);

    let mut long = request(Some(uploaded.id), 0, &policy, pb::Estimator::Pdwis);
    long.horizon = 60;
    let s = status_of(common::evaluate(client, long).await);
    assert_eq!(s.code(), Code::FailedPrecondition, "{}", s.message());
    assert!(s.message().contains("H = 60") && s.message().contains("50 steps"), "{}", s.message());

    // Exactly one of model_id and dataset_id names the data; model-based evaluations take no dataset_id.
    for (r, field) in [
        (request(Some(uploaded.id), trained.model.id, &policy, pb::Estimator::Pdwis), "dataset_id"),
        (request(None, 0, &policy, pb::Estimator::Wis), "dataset_id"),
        (request(Some(uploaded.id), trained.model.id, &policy, pb::Estimator::ModelBased), "dataset_id"),
        (
            pb::EvaluatePolicyRequest {
                start_states: Some(pb::StartStates { observations: vec![0.0, 0.0] }),
                ..request(Some(uploaded.id), 0, &policy, pb::Estimator::Pdwis)
            },
            "start_states",
        ),
        (
            pb::EvaluatePolicyRequest {
                log_weight_clip: Some(-1.0),
                ..request(Some(uploaded.id), 0, &policy, pb::Estimator::Pdwis)
            },
            "log_weight_clip",
        ),
        (
            pb::EvaluatePolicyRequest {
                cvar_levels: vec![0.1],
                ..request(Some(uploaded.id), 0, &policy, pb::Estimator::Pdwis)
            },
            "cvar_levels",
        ),
        (
            pb::EvaluatePolicyRequest {
                interval_method: pb::IntervalMethod::OrderStatistics as i32,
                ..request(Some(uploaded.id), 0, &policy, pb::Estimator::Wis)
            },
            "interval_method",
        ),
        (
            pb::EvaluatePolicyRequest { return_quantile_levels: vec![0.5, 1.5], ..rollouts.clone() },
            "return_quantile_levels",
        ),
        (pb::EvaluatePolicyRequest { cvar_levels: vec![0.001], ..rollouts.clone() }, "cvar_levels"),
        (
            pb::EvaluatePolicyRequest {
                interval_method: pb::IntervalMethod::EmpiricalBernstein as i32,
                ..rollouts.clone()
            },
            "interval_method",
        ),
    ] {
        let s = status_of(common::evaluate(client, r).await);
        assert_eq!(s.code(), Code::InvalidArgument, "{field}: {}", s.message());
        assert!(s.message().contains(field), "{field}: {}", s.message());
    }
    let s = status_of(common::evaluate(client, request(Some(9999), 0, &policy, pb::Estimator::Pdwis)).await);
    assert_eq!(s.code(), Code::NotFound, "{}", s.message());
    service.shutdown().await.expect("shutdown");
}
