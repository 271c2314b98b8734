//! The conditional diffusion Schrödinger bridge (CDSB) transition model of bridge-ope.
//!
//! A transition `(s, a) → s'` is modelled as a bridge between `p(y | c)` and a Gaussian prior,
//! where the condition `c` is the standardised `(s, a)`, fed clean to both policies, and the
//! target `y` is the standardised residual `s' − s`, the only block that diffuses (the mask `M` of
//! the paper). The pieces:
//! - [`Sde`]: reference SDEs behind a trait ([`VeSde`], [`VpSde`], stored as [`SdeConfig`]) and the
//!   [`TimeGrid`] they are integrated on;
//! - [`PolicyNetwork`] / [`FrozenPolicy`]: the backward policy `Ẑ(r, y; c)` and forward policy
//!   `Z(r, y; c)`, a [`ResidualMlp`] trained with candle and evaluated frozen on preallocated
//!   buffers;
//! - [`EulerMaruyama`]: batched, seeded sampling of the backward SDE — the evaluation hot path;
//! - [`train_cdsb`]: stage 0 (conditional denoising score matching, `Z ≡ 0`), stages 1..K
//!   (alternating likelihood training, eq. 8–10, in the Stein form that needs no second
//!   derivatives), then the reward and termination heads ([`MlpHead`]);
//! - [`CdsbModel`]: the trained model as an [`ope_core::TransitionModel`] of kind `"cdsb"`, with a
//!   safetensors checkpoint format.
//!
//! ```
//! use ope_bridge::{train_cdsb, CdsbConfig, CdsbModel, ResidualMlpConfig};
//! use ope_core::{Checkpoint, ControlFlow, Dataset, TrainingMonitor, TrainingProgress, TransitionModel};
//! use rand::SeedableRng;
//!
//! struct Quiet;
//! impl TrainingMonitor for Quiet {
//!     fn progress(&mut self, _: &TrainingProgress) -> ControlFlow { ControlFlow::Continue }
//!     fn checkpoint(&mut self, _: Checkpoint) {}
//! }
//!
//! // One episode of s' = s + a on a line.
//! let n = 64;
//! let s: Vec<f32> = (0..n).map(|i| i as f32 / n as f32).collect();
//! let a: Vec<f32> = (0..n).map(|i| if i % 2 == 0 { 0.1 } else { -0.1 }).collect();
//! let data = Dataset {
//!     observation_dim: 1, action_dim: 1,
//!     next_observations: s.iter().zip(&a).map(|(s, a)| s + a).collect(),
//!     observations: s, actions: a, rewards: vec![0.0; n],
//!     terminals: vec![false; n], truncations: vec![false; n], behavior_log_probs: None,
//!     episode_ids: vec!["e0".into()], episode_offsets: vec![0, n],
//! };
//! let mut config = CdsbConfig::default();
//! config.network = ResidualMlpConfig { hidden: 16, blocks: 1, time_embed: 8, ..Default::default() };
//! config.heads.hidden = 8;
//! (config.dsm.steps, config.bridge.stages, config.head_training.steps, config.steps) = (20, 0, 10, 10);
//! let trained = train_cdsb(&data, &config, 0.0, 7, &mut Quiet, None).unwrap();
//!
//! let mut rng = rand::rngs::StdRng::seed_from_u64(1);
//! let out = trained.model.step(&[0.5, 0.5], &[0.1, -0.1], &mut rng).unwrap();
//! assert_eq!(out.next_observations.len(), 2);
//! let (json, weights) = trained.model.to_checkpoint();
//! assert_eq!(CdsbModel::from_checkpoint(&json, &weights).unwrap().kind(), "cdsb");
//! ```
#![deny(missing_docs)]

mod config;
mod data;
mod fast;
mod model;
mod net;
mod optim;
mod policy;
mod sampler;
mod sde;
mod train;
mod transformer;
mod util;

pub use config::{BridgeConfig, CdsbConfig, DsmConfig, HeadTrainingConfig, MetricConfig, OptimConfig};
pub use model::{CdsbModel, KIND};
pub use net::{FrozenHead, FrozenPolicy, FrozenResidualMlp, HeadConfig, MlpHead, MlpWorkspace, PolicyNetwork, ResidualBlock, ResidualMlp, ResidualMlpConfig};
pub use policy::{FrozenPolicyNet, NetworkKind, Policy, PolicyWorkspace};
pub use sampler::{EulerMaruyama, SAMPLE_CHUNK};
pub use sde::{Sde, SdeConfig, TimeGrid, VeSde, VpSde};
pub use train::{train_cdsb, TrainedCdsb};
pub use transformer::{FeatureTransformer, FrozenTransformer, TransformerConfig, TransformerLayer, TransformerWorkspace};
