//! Known-answer tests of fitted Q evaluation and of the doubly robust estimator built on it: on the
//! linear-Gaussian system, whose policy values are known in closed form, with tiny networks and
//! fixed seeds; plus exact resumption and cancellation of training.

use ope_core::{Checkpoint, ControlFlow, Dataset, ModelError, TrainingMonitor, TrainingProgress};
use ope_envs::{generate_dataset, LinearGaussian, LinearPolicy};
use ope_estimators::{
    doubly_robust, fitted_q_estimate, importance_sampling, FittedQConfig, ImportanceConfig, Weighting,
};
use ope_fqe::{train_fqe, FqeConfig, FqeModel};
use ope_nn::EpisodeSplit;

const HORIZON: u32 = 20;
const SEED: u64 = 11;

/// Records checkpoints; stops at the first report when `stop` is set.
#[derive(Default)]
struct Recorder {
    reports: usize,
    checkpoints: Vec<Checkpoint>,
    stop: bool,
}

impl TrainingMonitor for Recorder {
    fn progress(&mut self, _: &TrainingProgress) -> ControlFlow {
        self.reports += 1;
        if self.stop {
            ControlFlow::Stop
        } else {
            ControlFlow::Continue
        }
    }
    fn checkpoint(&mut self, c: Checkpoint) {
        self.checkpoints.push(c);
    }
}

/// 200 logged episodes of the demo system under its behaviour policy.
fn logged() -> (LinearGaussian, Dataset) {
    let env = LinearGaussian::demo();
    let mut behavior = LinearGaussian::demo_policies().behavior.to_mlp().unwrap();
    let data = generate_dataset(&env, &mut behavior, 200, SEED).unwrap();
    (env, data)
}

fn small_config(policy: ope_core::MlpPolicy, horizon: u32) -> FqeConfig {
    FqeConfig {
        policy: Some(policy),
        horizon,
        hidden_sizes: vec![32, 32],
        steps: 2000,
        batch_size: 128,
        learning_rate: 1e-3,
        target_update_every: 25,
        eval_every: 500,
        checkpoint_every: 1000,
        ..Default::default()
    }
}

fn fqe_config(horizon: u32) -> FittedQConfig {
    FittedQConfig { horizon, gamma: 1.0, confidence_level: 0.95, bootstrap_resamples: 1000, seed: SEED }
}

fn fit(data: &Dataset, config: &FqeConfig) -> FqeModel {
    let split = EpisodeSplit::new(data.episode_count(), 0.1, SEED).unwrap();
    train_fqe(&split.select(data), config, SEED, &mut Recorder::default(), None).unwrap().model
}

#[test]
fn fqe_recovers_the_closed_form_values_of_the_demo_targets() {
    let (env, data) = logged();
    let targets = LinearGaussian::demo_policies().targets;
    let exact: Vec<f64> = targets.iter().map(|(_, p)| env.exact_value(p, HORIZON as usize, 1.0).unwrap()).collect();
    // The tolerance is a share of the spread of the targets' values: an estimator that misses by
    // less ranks and separates them; 0.15 of the spread is far below the gaps between them.
    let high = exact.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let tolerance = 0.15 * (high - exact.iter().cloned().fold(f64::INFINITY, f64::min));
    // The second target's Q-network is layer-normalised: that variant must pass the same bar.
    for (((name, target), truth), layer_norm) in targets.iter().zip(&exact).zip([false, true, false]) {
        let config = FqeConfig { layer_norm, ..small_config(target.to_mlp().unwrap(), HORIZON) };
        let model = fit(&data, &config);
        let starts = model.start_values(&data.start_observations(), 32, SEED).unwrap();
        let e = fitted_q_estimate(&[starts], &fqe_config(HORIZON)).unwrap();
        eprintln!("{name} (layer norm {layer_norm}): exact {truth:.3}, fqe {:.3} ± {:.3}", e.value, e.standard_error);
        assert!(
            (e.value - truth).abs() < tolerance,
            "{name}: FQE {} vs exact {truth} (tolerance {tolerance})",
            e.value
        );
        assert!(e.interval.low < e.value && e.value < e.interval.high);
    }
}

#[test]
fn doubly_robust_with_the_fitted_q_recovers_the_closed_form_value() {
    // A target near the behaviour policy, so that the per-decision weights keep an effective
    // sample size in the tens at H = 10 (the demo targets leave 2–3 of 200 at H = 20).
    let (env, data) = logged();
    let near = LinearPolicy { gain: vec![vec![-0.3, -0.5]], offset: vec![0.0], noise_std: vec![0.35] };
    let horizon = 10;
    let truth = env.exact_value(&near, horizon as usize, 1.0).unwrap();
    let policy = near.to_mlp().unwrap();
    let model = fit(&data, &small_config(policy.clone(), horizon));
    let config = ImportanceConfig {
        weighting: Weighting::PerDecision,
        horizon,
        gamma: 1.0,
        confidence_level: 0.95,
        log_weight_clip: None,
        interval_method: ope_core::IntervalMethod::StudentT,
    };
    let control = model.control_variates(&data, 8, SEED).unwrap();
    let dr = doubly_robust(&data, &policy, &config, &control).unwrap();
    let pdwis = importance_sampling(&data, &policy, &config).unwrap();
    let fqe =
        fitted_q_estimate(&[model.start_values(&data.start_observations(), 32, SEED).unwrap()], &fqe_config(horizon))
            .unwrap();
    eprintln!(
        "exact {truth:.3}: fqe {:.3}, dr {:.3} ± {:.3}, pdwis {:.3} ± {:.3} (ess {:.1})",
        fqe.value,
        dr.value,
        dr.standard_error,
        pdwis.value,
        pdwis.standard_error,
        dr.importance.as_ref().unwrap().effective_sample_size
    );
    // 10% of the value (a cost of about −8): both estimates must land well inside it.
    let tolerance = 0.1 * truth.abs();
    assert!((dr.value - truth).abs() < tolerance, "DR {} vs exact {truth}", dr.value);
    assert!((fqe.value - truth).abs() < tolerance, "FQE {} vs exact {truth}", fqe.value);
    // The fitted Q is a control variate: it takes variance out of the weighted rewards.
    assert!(
        dr.standard_error < pdwis.standard_error,
        "DR se {} vs PDWIS se {}",
        dr.standard_error,
        pdwis.standard_error
    );
    assert_eq!(dr.estimator, "doubly-robust/wdr");
}

#[test]
fn training_resumes_exactly_and_stops_when_asked() {
    for layer_norm in [false, true] {
        resumes_exactly_and_stops(layer_norm);
    }
}

fn resumes_exactly_and_stops(layer_norm: bool) {
    let (_, data) = logged();
    let policy = LinearGaussian::demo_policies().targets[0].1.to_mlp().unwrap();
    let config = FqeConfig {
        steps: 40,
        checkpoint_every: 20,
        eval_every: 10,
        target_update_every: 7,
        hidden_sizes: vec![8],
        layer_norm,
        ..small_config(policy, HORIZON)
    };
    let split = EpisodeSplit::new(data.episode_count(), 0.1, SEED).unwrap();
    let selected = split.select(&data);
    let mut full = Recorder::default();
    let whole = train_fqe(&selected, &config, SEED, &mut full, None).unwrap();
    assert_eq!((full.reports, full.checkpoints.len()), (4, 2));
    let resumed = train_fqe(&selected, &config, SEED, &mut Recorder::default(), Some(&full.checkpoints[0])).unwrap();
    assert_eq!(resumed.metrics["resumed_from_step"], 20);
    let (obs, act, h) = (data.observations[..20].to_vec(), data.actions[..10].to_vec(), vec![HORIZON; 10]);
    assert_eq!(whole.model.q_values(&obs, &act, &h).unwrap(), resumed.model.q_values(&obs, &act, &h).unwrap());

    let (json, weights) = whole.model.to_checkpoint();
    let loaded = FqeModel::from_checkpoint(&json, &weights).unwrap();
    assert_eq!(loaded.q_values(&obs, &act, &h).unwrap(), whole.model.q_values(&obs, &act, &h).unwrap());
    assert_eq!(loaded.policy_digest(), whole.model.policy_digest());

    let stopped = train_fqe(&selected, &config, SEED, &mut Recorder { stop: true, ..Default::default() }, None);
    assert!(matches!(stopped, Err(ModelError::Cancelled)));
    let other =
        ope_core::MlpPolicy::linear(vec![0.0], vec![1.0], vec![vec![0.0]], vec![0.0], vec![0.1], vec![-1.0], vec![1.0])
            .unwrap();
    let wrong =
        train_fqe(&selected, &FqeConfig { policy: Some(other), ..config }, SEED, &mut Recorder::default(), None);
    assert!(matches!(wrong, Err(ModelError::Shape(_))), "{wrong:?}");
}
