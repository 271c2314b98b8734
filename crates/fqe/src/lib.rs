//! Fitted Q evaluation (FQE, Le, Voloshin & Yue 2019; the baseline of Kostrikov & Nachum's
//! `policy_eval/` and of Deep OPE) for bridge-ope, built on the shared training toolkit `ope-nn`:
//! a neural Q-function of **one** target policy at **one** horizon and discount, fitted on the
//! logged transitions, giving that policy's value and the Q-values the doubly robust estimator
//! needs (`ope_estimators::doubly_robust`).
//!
//! - The Q-function is time-indexed, `Q(s, a, h)` with `h` the remaining steps, because the values
//!   served are finite-horizon `Σ_{t<H} γ^t r_t` (the shared tasks use `H = 200`, `γ = 1`, where
//!   no stationary discounted Q exists): `Q(s, a, h) = r + γ E_{a'~π(s')} Q(s', a', h − 1)`,
//!   `Q(·, ·, 0) = 0`, and a terminal step bootstraps nothing. `γ < 1` is the same recursion.
//! - [`train_fqe`] draws uniform mini-batches of transitions and remaining horizons `h ∈ [1, H]`;
//!   targets use a few next actions sampled from the stochastic target policy (not its mode) and
//!   a target network copied from the online one every `target_update_every` steps; targets are
//!   clipped to `[S_h r_lo, S_h r_hi]` (`S_h = Σ_{k<h} γ^k`, the logged reward range, widened to 0
//!   when the data has terminal steps); the network predicts the per-step value `Q / S_h`
//!   standardised by the reward moments, so every `h` is learned at the scale of one reward.
//!   Progress (with a validation TD loss), resumable checkpoints and cancellation go through a
//!   [`ope_core::TrainingMonitor`] like every model kind.
//! - [`FqeModel`] answers `Q`, `V = E_π Q` (averaged over sampled policy actions), the values of
//!   start states, and the [`ope_estimators::ControlVariates`] of a dataset; it carries its
//!   policy and [`policy_digest`] so an evaluation of another policy, horizon or discount can be
//!   refused.
//!
//! ```
//! use ope_core::{Checkpoint, ControlFlow, Dataset, MlpPolicy, TrainingMonitor, TrainingProgress};
//! use ope_fqe::{train_fqe, FqeConfig};
//! use ope_nn::EpisodeSplit;
//!
//! struct Quiet;
//! impl TrainingMonitor for Quiet {
//!     fn progress(&mut self, _: &TrainingProgress) -> ControlFlow { ControlFlow::Continue }
//!     fn checkpoint(&mut self, _: Checkpoint) {}
//! }
//!
//! // Reward 1 at every step, never terminating: Q(s, a, h) = h.
//! let n = 64;
//! let data = Dataset {
//!     observation_dim: 1,
//!     action_dim: 1,
//!     observations: (0..n).map(|i| i as f32 / n as f32).collect(),
//!     actions: vec![0.0; n],
//!     rewards: vec![1.0; n],
//!     next_observations: (0..n).map(|i| (i + 1) as f32 / n as f32).collect(),
//!     terminals: vec![false; n],
//!     truncations: (0..n).map(|i| i + 1 == n).collect(),
//!     behavior_log_probs: None,
//!     episode_ids: vec!["0".into()],
//!     episode_offsets: vec![0, n],
//! };
//! let policy = MlpPolicy::linear(vec![0.0], vec![1.0], vec![vec![0.0]], vec![0.0], vec![0.1],
//!     vec![-1.0], vec![1.0]).unwrap();
//! let config = FqeConfig { policy: Some(policy), horizon: 5, hidden_sizes: vec![8], steps: 20,
//!     batch_size: 16, ..Default::default() };
//! let split = EpisodeSplit::new(1, 0.0, 7).unwrap();
//! let trained = train_fqe(&split.select(&data), &config, 7, &mut Quiet, None).unwrap();
//! // Every reward is 1, so the clipped Q-values are exactly the remaining steps.
//! let q = trained.model.q_values(&[0.5, 0.5], &[0.0, 0.0], &[5, 2]).unwrap();
//! assert_eq!(q, vec![5.0, 2.0]);
//! ```
#![deny(missing_docs)]

mod config;
mod model;
mod net;
mod train;

pub use config::{policy_digest, FqeConfig, MAX_HORIZON};
pub use model::FqeModel;
pub use train::{train_fqe, TrainedFqe};

/// The model kind name stored with jobs and models.
pub const KIND: &str = "fqe";
