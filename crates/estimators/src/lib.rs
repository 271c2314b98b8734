//! Model-based off-policy evaluation: a Monte Carlo rollout engine over any
//! [`ope_core::TransitionModel`], and the Gaussian MLP dynamics baseline of Kostrikov & Nachum
//! (google-research `policy_eval/model_based.py`).
//!
//! - [`train_gaussian`] fits a [`GaussianModel`]: inputs `(s, a)` standardised; a ReLU MLP predicts
//!   the mean and the soft-clamped log-variance of the standardised residual `s' - s` and of the
//!   reward (Gaussian NLL) and a termination logit (BCE); AdamW on uniform mini-batches; an
//!   episode-level validation split; progress, cancellation and resumable checkpoints through a
//!   [`ope_core::TrainingMonitor`]. All randomness (split, weight init, batches) comes from the seed.
//! - [`GaussianModel`] samples `s' = s + Δ`, `r` from the predicted Gaussians, both clipped to the
//!   data range, and reports `P(terminal) = sigmoid(logit)`; one batched forward pass per step.
//! - [`evaluate`] runs batched rollouts of a [`ope_core::Policy`] in a model (terminated rollouts
//!   are dropped from the batch) and returns a [`ope_core::ValueEstimate`] with a two-sided
//!   Monte Carlo t-interval ([`value_estimate_from_returns`], reusable by other estimators).
//!
//! Training runs on candle's CPU backend, sampling on plain gemm calls; both use as many threads
//! as `RAYON_NUM_THREADS` allows. On a loaded 2-core machine set it to 1: with 2 threads candle's
//! spinning thread pool made training 4× slower there (see `benches/gaussian.rs`).
//!
//! ```
//! use ope_core::{Checkpoint, ControlFlow, Dataset, MlpPolicy, TrainingMonitor, TrainingProgress};
//! use ope_estimators::{evaluate, train_gaussian, GaussianConfig, RolloutConfig};
//!
//! struct Quiet;
//! impl TrainingMonitor for Quiet {
//!     fn progress(&mut self, _: &TrainingProgress) -> ControlFlow { ControlFlow::Continue }
//!     fn checkpoint(&mut self, _: Checkpoint) {}
//! }
//!
//! // Four one-step episodes of s' = s + a, r = 1.
//! let data = Dataset {
//!     observation_dim: 1,
//!     action_dim: 1,
//!     observations: vec![0.0, 1.0, 2.0, 3.0],
//!     actions: vec![0.5, -0.5, 0.5, -0.5],
//!     rewards: vec![1.0; 4],
//!     next_observations: vec![0.5, 0.5, 2.5, 2.5],
//!     terminals: vec![false; 4],
//!     truncations: vec![true; 4],
//!     behavior_log_probs: None,
//!     episode_ids: (0..4).map(|e| e.to_string()).collect(),
//!     episode_offsets: vec![0, 1, 2, 3, 4],
//! };
//! let config = GaussianConfig { hidden_sizes: vec![8], steps: 20, batch_size: 4, ..Default::default() };
//! let trained = train_gaussian(&data, &config, 0.25, 7, &mut Quiet, None).unwrap();
//!
//! // a = 0 (deterministic). Every reward is clipped into the data range [1, 1], so with γ = 1 the
//! // value is the mean rollout length.
//! let mut policy = MlpPolicy::linear(vec![0.0], vec![1.0], vec![vec![0.0]], vec![0.0],
//!     vec![0.0], vec![-1.0], vec![1.0]).unwrap();
//! let rollout = RolloutConfig { horizon: 5, gamma: 1.0, rollouts: 8, ..Default::default() };
//! let estimate = evaluate(&trained.model, &mut policy, &data.start_observations(), &rollout,
//!     &mut |_| ControlFlow::Continue).unwrap();
//! assert_eq!(estimate.estimator, "model-based/gaussian");
//! assert!((estimate.value - estimate.mean_episode_length).abs() < 1e-9);
//! ```
#![deny(missing_docs)]

mod gaussian;
mod optim;
mod rollout;
mod seeding;

pub use gaussian::{train_gaussian, GaussianConfig, GaussianModel, GaussianPrediction, TrainedGaussian};
pub use rollout::{evaluate, evaluate_ensemble, value_estimate_from_returns, EstimateInfo, EvaluationError, RolloutConfig, RolloutProgress};
