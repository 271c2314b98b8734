//! Model-based doubly robust estimation on the linear-Gaussian reference system: a transition
//! model that overpays every reward by a known amount biases its own value by that amount times
//! the horizon; the doubly robust estimate with that model's Q and V (by rollouts,
//! [`model_control_variates`]) weights the logged one-step errors and removes the bias.
//!
//! Tolerances: the closed-form values are exact. The model-based value of the logged start states
//! (`v_start`'s mean) must exceed their exact value by `H · offset` = 5 within 10%: 0.5, about 7
//! standard errors of the mean of 800 rollouts' returns (standard deviation about 2). The doubly
//! robust estimate must lie within 4 of its own standard errors of the
//! truth, which an unbiased estimate with a correct standard error misses with probability
//! 6 · 10⁻⁵; the model's estimate misses by over 10 of them.

use ope_core::{ControlFlow, ModelError, StepOutput, TransitionModel};
use ope_envs::{generate_dataset, LinearGaussian, LinearPolicy};
use ope_estimators::{doubly_robust, model_control_variates, ImportanceConfig, ModelControlConfig, Weighting};

const HORIZON: u32 = 10;
const OFFSET: f32 = 0.5;

/// The true system, with every reward raised by [`OFFSET`].
struct Overpaying(LinearGaussian);

impl TransitionModel for Overpaying {
    fn kind(&self) -> &str {
        "overpaying"
    }
    fn observation_dim(&self) -> usize {
        self.0.observation_dim()
    }
    fn action_dim(&self) -> usize {
        self.0.action_dim()
    }
    fn step(&self, obs: &[f32], actions: &[f32], rng: &mut dyn rand::RngCore) -> Result<StepOutput, ModelError> {
        let mut out = self.0.step(obs, actions, rng)?;
        out.rewards.iter_mut().for_each(|r| *r += OFFSET);
        Ok(out)
    }
}

/// A stronger controller with less noise than the behaviour policy (as in the coverage test).
fn target() -> LinearPolicy {
    LinearPolicy { gain: vec![vec![-0.3, -0.5]], offset: vec![0.0], noise_std: vec![0.35] }
}

#[test]
fn model_based_dr_removes_the_bias_of_a_model_that_overpays() {
    let system = LinearGaussian::demo();
    let behavior = LinearGaussian::demo_policies().behavior;
    let truth = system.exact_value(&target(), HORIZON as usize, 1.0).unwrap();
    let data = generate_dataset(&system, &mut behavior.to_mlp().unwrap(), 200, 11).unwrap();
    let model = Overpaying(LinearGaussian::demo());
    let config = ModelControlConfig { horizon: HORIZON, gamma: 1.0, rollouts_per_value: 4, batch_size: 512, seed: 3 };
    let mut policy = target().to_mlp().unwrap();
    let control = model_control_variates(&[&model], &mut policy, &data, &config, &mut |_| ControlFlow::Continue)
        .expect("control variates");

    // The model's value of the logged start states, against their exact value.
    let exact = system.exact_q(&target(), HORIZON as usize, 1.0).unwrap();
    let starts: Vec<Vec<f64>> = (0..data.episode_count())
        .map(|e| data.observation(data.episode_range(e).start).iter().map(|&x| x as f64).collect())
        .collect();
    let exact_at_starts = starts.iter().map(|s| exact.value(s, HORIZON as usize)).sum::<f64>() / starts.len() as f64;
    let model_value = control.v_start.iter().sum::<f64>() / control.v_start.len() as f64;
    let bias = HORIZON as f64 * OFFSET as f64;
    let seen = model_value - exact_at_starts;
    assert!((seen - bias).abs() < 0.1 * bias, "model {model_value:.3}, exact at the starts {exact_at_starts:.3}");

    let importance = ImportanceConfig {
        weighting: Weighting::PerDecision,
        horizon: HORIZON,
        gamma: 1.0,
        confidence_level: 0.95,
        log_weight_clip: None,
        interval_method: ope_core::IntervalMethod::StudentT,
    };
    let dr = doubly_robust(&data, &target().to_mlp().unwrap(), &importance, &control).unwrap();
    eprintln!("truth {truth:.3}; model {model_value:.3}; model-based DR {:.3} ± {:.3}", dr.value, dr.standard_error);
    assert!((dr.value - truth).abs() < 4.0 * dr.standard_error, "DR {:.3} ± {:.3}", dr.value, dr.standard_error);
    assert!((model_value - truth).abs() > 10.0 * dr.standard_error);
}
