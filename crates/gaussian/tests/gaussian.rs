//! Known-answer tests of the Gaussian dynamics model: it must recover a linear-Gaussian system and
//! a termination rule, round-trip through checkpoints, resume, and evaluate a policy.

use ope_core::{
    Checkpoint, ControlFlow, Dataset, MlpPolicy, ModelError, TrainingMonitor, TrainingProgress, TransitionModel,
};
use ope_envs::{rare_termination_dataset, rare_termination_scores};
use ope_estimators::{evaluate, RolloutConfig};
use ope_gaussian::{train_gaussian, GaussianConfig, GaussianModel, TrainedGaussian};
use ope_nn::EpisodeSplit;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

/// `s' = A s + B a + σ w`, `r = r0 + c s + σ_r w'`.
const A: f32 = 0.8;
const B: f32 = 0.5;
const NOISE_STD: f32 = 0.1;
const R0: f32 = 1.0;
const C: f32 = -0.5;
const REWARD_STD: f32 = 0.05;

/// Records every report and checkpoint; stops at the first report when `stop` is set.
#[derive(Default)]
struct Recorder {
    progress: Vec<TrainingProgress>,
    checkpoints: Vec<Checkpoint>,
    stop: bool,
}

impl TrainingMonitor for Recorder {
    fn progress(&mut self, p: &TrainingProgress) -> ControlFlow {
        self.progress.push(p.clone());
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

fn empty(od: usize, ad: usize) -> Dataset {
    Dataset {
        observation_dim: od,
        action_dim: ad,
        observations: vec![],
        actions: vec![],
        rewards: vec![],
        next_observations: vec![],
        terminals: vec![],
        truncations: vec![],
        behavior_log_probs: None,
        episode_ids: vec![],
        episode_offsets: vec![0],
    }
}

fn push_step(d: &mut Dataset, s: f32, a: f32, r: f32, s2: f32, terminal: bool, truncated: bool) {
    d.observations.push(s);
    d.actions.push(a);
    d.rewards.push(r);
    d.next_observations.push(s2);
    d.terminals.push(terminal);
    d.truncations.push(truncated);
}

fn end_episode(d: &mut Dataset) {
    d.episode_ids.push(d.episode_ids.len().to_string());
    d.episode_offsets.push(d.rewards.len());
}

/// 300 episodes of 10 steps of the linear system under uniform random actions in [-1, 1].
fn linear_dataset(seed: u64) -> Dataset {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut d = empty(1, 1);
    for _ in 0..300 {
        let mut s: f32 = rng.random_range(-1.5..1.5);
        for t in 0..10 {
            let a: f32 = rng.random_range(-1.0..1.0);
            let (w, w2): (f32, f32) = (StandardNormal.sample(&mut rng), StandardNormal.sample(&mut rng));
            let s2 = A * s + B * a + NOISE_STD * w;
            push_step(&mut d, s, a, R0 + C * s + REWARD_STD * w2, s2, false, t == 9);
            s = s2;
        }
        end_episode(&mut d);
    }
    d
}

fn tiny_config(steps: u64) -> GaussianConfig {
    GaussianConfig {
        hidden_sizes: vec![32, 32],
        steps,
        learning_rate: 3e-3,
        eval_every: 100,
        checkpoint_every: 100,
        ..Default::default()
    }
}

/// Trains on the episode split the service would use (validation fraction 0.1).
fn fit(
    data: &Dataset,
    config: &GaussianConfig,
    seed: u64,
    monitor: &mut Recorder,
    resume: Option<&Checkpoint>,
) -> Result<TrainedGaussian, ModelError> {
    let split = EpisodeSplit::new(data.episode_count(), 0.1, seed)?;
    train_gaussian(&split.select(data), config, seed, monitor, resume)
}

fn train(data: &Dataset, config: &GaussianConfig) -> TrainedGaussian {
    fit(data, config, 5, &mut Recorder::default(), None).unwrap()
}

#[test]
fn learns_a_linear_gaussian_transition() {
    let data = linear_dataset(1);
    let trained = train(&data, &tiny_config(1000));
    // Grid inside the data (s spans about ±1.5, a ±1).
    let (mut obs, mut act) = (Vec::new(), Vec::new());
    for s in [-1.0f32, -0.5, 0.0, 0.5, 1.0] {
        for a in [-0.5f32, 0.0, 0.5] {
            obs.push(s);
            act.push(a);
        }
    }
    let p = trained.model.predict(&obs, &act).unwrap();
    for i in 0..obs.len() {
        let (s, a) = (obs[i], act[i]);
        let ctx = format!("s={s} a={a}: {p:?}");
        // Means within half a noise std; stds within 30% of the truth.
        assert!((p.next_observation_mean[i] - (A * s + B * a)).abs() < 0.5 * NOISE_STD, "{ctx}");
        assert!((p.next_observation_std[i] / NOISE_STD - 1.0).abs() < 0.3, "{ctx}");
        assert!((p.reward_mean[i] - (R0 + C * s)).abs() < 0.5 * NOISE_STD, "{ctx}");
        assert!(p.reward_std[i] < 2.0 * REWARD_STD, "{ctx}");
        assert!(p.terminal_probs[i] < 0.05, "{ctx}");
    }
    let m = &trained.metrics;
    assert_eq!(m["steps"], 1000);
    assert!(m["validation_nll"].as_f64().unwrap().is_finite());
    assert_eq!(m["validation_transitions"], 300);
}

#[test]
fn learns_termination() {
    // One-step episodes; the MDP ends iff s > 1.
    let mut rng = StdRng::seed_from_u64(2);
    let mut d = empty(1, 1);
    for _ in 0..2000 {
        let s: f32 = rng.random_range(-2.0..2.0);
        push_step(&mut d, s, 0.0, 0.0, s, s > 1.0, s <= 1.0);
        end_episode(&mut d);
    }
    let trained = train(&d, &tiny_config(1000));
    let obs = [-1.5f32, 0.0, 0.5, 1.5, 1.8];
    let p = trained.model.predict(&obs, &[0.0; 5]).unwrap().terminal_probs;
    assert!(p[..3].iter().all(|&q| q < 0.05), "{p:?}");
    assert!(p[3..].iter().all(|&q| q > 0.95), "{p:?}");
}

#[test]
fn checkpoint_round_trip_gives_identical_samples() {
    let data = linear_dataset(3);
    let trained = train(&data, &tiny_config(50));
    let (json, weights) = trained.model.to_checkpoint();
    let loaded = GaussianModel::from_checkpoint(&json, &weights).unwrap();
    let obs: Vec<f32> = (0..64).map(|i| i as f32 / 32.0 - 1.0).collect();
    let act: Vec<f32> = obs.iter().map(|s| -s).collect();
    let a = trained.model.step(&obs, &act, &mut StdRng::seed_from_u64(9)).unwrap();
    let b = loaded.step(&obs, &act, &mut StdRng::seed_from_u64(9)).unwrap();
    assert_eq!(a, b);
    // Samples stay inside the data range.
    let (lo, hi) = data.next_observations.iter().fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
    assert!(a.next_observations.iter().all(|v| (lo..=hi).contains(v)));
    assert!(matches!(GaussianModel::from_checkpoint("{}", &weights), Err(ModelError::Checkpoint(_))));
    assert!(matches!(GaussianModel::from_checkpoint(&json, &weights[..10]), Err(ModelError::Checkpoint(_))));
}

#[test]
fn training_is_deterministic_under_the_seed() {
    let data = linear_dataset(4);
    let config = tiny_config(30);
    let a = train(&data, &config).model.to_checkpoint();
    assert_eq!(a, train(&data, &config).model.to_checkpoint());
    let other = fit(&data, &config, 6, &mut Recorder::default(), None).unwrap();
    assert_ne!(a.1, other.model.to_checkpoint().1);
}

#[test]
fn reports_checkpoints_resumes_and_cancels() {
    let data = linear_dataset(5);
    let config = GaussianConfig { eval_every: 50, ..tiny_config(300) };
    let mut full = Recorder::default();
    let uninterrupted = fit(&data, &config, 5, &mut full, None).unwrap();
    let steps: Vec<u64> = full.progress.iter().map(|p| p.step).collect();
    assert_eq!(steps, vec![50, 100, 150, 200, 250, 300]);
    assert!(full.progress.iter().all(|p| p.stage == "dynamics" && p.total_steps == 300 && p.validation_loss.is_some()));
    assert_eq!(full.checkpoints.iter().map(|c| c.step).collect::<Vec<_>>(), vec![100, 200, 300]);

    // Resume from step 100: it continues there, exactly as the uninterrupted run (the optimiser
    // moments are in the checkpoint).
    let mut resumed_log = Recorder::default();
    let resumed = fit(&data, &config, 5, &mut resumed_log, Some(&full.checkpoints[0])).unwrap();
    assert_eq!(resumed_log.progress.first().map(|p| p.step), Some(150));
    assert_eq!(resumed.metrics["resumed_from_step"], 100);
    assert_eq!(resumed.model.to_checkpoint(), uninterrupted.model.to_checkpoint());
    assert_eq!(resumed.metrics["training_examples"], 200 * config.batch_size as u64);

    let mut stopper = Recorder { stop: true, ..Default::default() };
    let err = fit(&data, &config, 5, &mut stopper, None).unwrap_err();
    assert!(matches!(err, ModelError::Cancelled));
    assert_eq!(stopper.progress.len(), 1);
}

#[test]
fn evaluates_a_policy_close_to_the_analytic_value() {
    // Under a = 0, E[s_t] = A^t s_0, so V = Σ_t γ^t (r0 + c A^t s_0).
    let data = linear_dataset(6);
    let trained = train(&data, &tiny_config(1000));
    let mut zero =
        MlpPolicy::linear(vec![0.0], vec![1.0], vec![vec![0.0]], vec![0.0], vec![0.0], vec![-1.0], vec![1.0]).unwrap();
    let (s0, gamma, horizon) = (1.0f64, 0.9f64, 20);
    let truth: f64 = (0..horizon).map(|t| gamma.powi(t) * (R0 as f64 + C as f64 * (A as f64).powi(t) * s0)).sum();
    let config = RolloutConfig { horizon: horizon as u32, gamma, rollouts: 500, seed: 1, ..Default::default() };
    let est = evaluate(&trained.model, &mut zero, &[s0 as f32], &config, &mut |_| ControlFlow::Continue).unwrap();
    // Monte Carlo noise (4 s.e.) plus the model's bias: the one-step test above holds the learned
    // reward mean to within 0.05, so over the horizon the bias is at most 0.05 · Σ_t γ^t.
    let discounted_steps: f64 = (0..horizon).map(|t| gamma.powi(t)).sum();
    let allowed = 4.0 * est.standard_error + 0.05 * discounted_steps;
    assert!((est.value - truth).abs() < allowed, "{} ± {} vs {truth}", est.value, est.standard_error);
    assert_eq!(est.estimator, "model-based/gaussian");
}

#[test]
fn learns_a_rare_termination_rate_where_it_is_and_not_elsewhere() {
    // Rare terminations with a known rate (`ope_envs::rare_termination_dataset`).
    let d = rare_termination_dataset(500, 100, 21);
    let positives = d.terminals.iter().filter(|&&t| t).count();
    let trained = train(&d, &tiny_config(1500));

    // Predicted against true probabilities on fresh conditions.
    let scores = rare_termination_scores(20_000, 22, |s, a| trained.model.predict(s, a).unwrap().terminal_probs);
    let (predicted, truth) = (scores.predicted, scores.truth);
    // The level is learned from about 0.9 × positives training events: relative standard error
    // 1/√(0.9 positives) ≈ 0.1 at the 110 or so this data has; four of them.
    let tolerance = 4.0 / (0.9 * positives as f64).sqrt();
    assert!((predicted / truth - 1.0).abs() < tolerance, "mean P(terminal) {predicted:.5} vs {truth:.5}");
    // Where s < −0.5 the true rate is below 2% of the average: a classifier that learned only the
    // base rate would put 100% of it there, so 25% means the risk is placed where it is.
    let safe = scores.predicted_where_safe;
    assert!(safe < 0.25 * truth, "P(terminal) where it is nearly 0: {safe:.5} against the average {truth:.5}");
    // Validation scores are reported. The best possible AUC here is E[u | terminal] = 5/6.
    let reported = &trained.metrics["termination"]["raw"];
    assert!(reported["auc"].as_f64().unwrap() > 0.65, "{reported}");
    assert!(reported["positives"].as_u64().unwrap() > 0, "{reported}");
}
