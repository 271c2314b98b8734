//! The Gaussian MLP dynamics model of Kostrikov & Nachum (google-research
//! `policy_eval/model_based.py`), the model-based baseline of bridge-ope, built on the shared
//! training toolkit `ope-nn`.
//!
//! - [`train_gaussian`] fits a [`GaussianModel`]: inputs `(s, a)` standardised; a ReLU MLP predicts
//!   the mean and the soft-clamped log-variance of the standardised residual `s' - s` and of the
//!   reward (Gaussian NLL) and a termination logit (BCE); AdamW on mini-batches that hold the rare
//!   terminal transitions at a fixed share, weighted so the loss stays unbiased
//!   ([`ope_nn::StratifiedBatches`]), then the termination logit Platt-scaled on the validation
//!   episodes where that helps out of sample ([`ope_nn::HeldOutCalibration`]); progress,
//!   cancellation and resumable checkpoints through a [`ope_core::TrainingMonitor`]. All
//!   randomness (weight init, batches) comes from the seed; the episode split is the caller's
//!   ([`ope_nn::EpisodeSplit`]), the same for every model kind.
//! - [`GaussianModel`] samples `s' = s + Δ`, `r` from the predicted Gaussians, both clipped to the
//!   data range, and reports `P(terminal)` from the (calibrated) logit; one batched forward pass
//!   per step.
//!
//! Training runs on candle's CPU backend, sampling on plain gemm calls; both use as many threads
//! as `RAYON_NUM_THREADS` allows. On a loaded 2-core machine set it to 1: with 2 threads candle's
//! spinning thread pool made training 4× slower there (see `benches/gaussian.rs`).
//!
//! ```
//! use ope_core::{Checkpoint, ControlFlow, Dataset, TrainingMonitor, TrainingProgress, TransitionModel};
//! use ope_gaussian::{train_gaussian, GaussianConfig};
//! use ope_nn::EpisodeSplit;
//! use rand::SeedableRng;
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
//! let split = EpisodeSplit::new(data.episode_count(), 0.25, 7).unwrap();
//! let config = GaussianConfig { hidden_sizes: vec![8], steps: 20, batch_size: 4, ..Default::default() };
//! let trained = train_gaussian(&split.select(&data), &config, 7, &mut Quiet, None).unwrap();
//! assert_eq!(trained.metrics["validation_transitions"], 1);
//!
//! // Every reward is clipped into the data range [1, 1].
//! let mut rng = rand::rngs::StdRng::seed_from_u64(1);
//! let out = trained.model.step(&[0.0, 2.0], &[0.5, 0.5], &mut rng).unwrap();
//! assert_eq!(out.rewards, vec![1.0, 1.0]);
//! ```
#![deny(missing_docs)]

mod config;
mod dense;
mod model;
mod net;
mod normalization;
mod train;

pub use config::GaussianConfig;
pub use model::{GaussianModel, GaussianPrediction};
pub use train::{train_gaussian, TrainedGaussian};

/// The stable name of this model kind, stored with its jobs and models.
pub const KIND: &str = "gaussian";
