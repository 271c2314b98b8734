//! The conditional diffusion Schrödinger bridge (CDSB) transition model of bridge-ope.
//!
//! A transition `(s, a) → s'` is modelled as a bridge between `p(y | c)` and a Gaussian prior,
//! where the condition `c` is the standardised `(s, a)`, fed clean to both policies, and the
//! target `y` is the standardised residual `s' − s`, the only block that diffuses (the mask `M` of
//! the paper). The pieces:
//! - [`Sde`]: reference SDEs behind a trait ([`VeSde`], [`VpSde`], stored as [`SdeConfig`]) and the
//!   [`TimeGrid`] they are integrated on;
//! - [`PolicyNetwork`] / [`FrozenPolicy`]: the backward policy `Ẑ(r, y; c)` and forward policy
//!   `Z(r, y; c)`, either a [`ResidualMlp`] (the default, evaluated frozen on preallocated
//!   buffers) or the paper's CSDI-style [`FeatureTransformer`] over feature tokens, chosen by
//!   [`CdsbConfig::network_kind`] ([`NetworkKind`]) for both policies and dispatched by [`BridgeNetwork`];
//! - [`Sampler`]: batched, seeded sampling of `p(y | c)` — the evaluation hot path — by
//!   [`EulerMaruyama`] on the backward SDE (also the trajectory caches of the bridge stages) or
//!   by a [`FewStepSampler`] in few network calls (DPM-Solver++(2M) or Heun on the
//!   probability-flow ODE, SDE-DPM-Solver++(2M) on the backward SDE), as [`CdsbConfig::sampler`] ([`SamplerConfig`]) selects;
//! - [`train_cdsb`]: stage 0 (conditional denoising score matching, `Z ≡ 0`), stages 1..K
//!   (alternating likelihood training, eq. 8–10, in the Stein form that needs no second
//!   derivatives), then the reward and termination heads ([`MlpHead`]);
//! - [`CdsbModel`]: the trained model as an [`ope_core::TransitionModel`] of kind `"cdsb"`, with a
//!   safetensors checkpoint format.
//!
//! # Residual MLP or transformer
//!
//! The [`FeatureTransformer`] makes one token of every entry of `[c, y]` (two value channels:
//! the condition value and the noisy target value), adds a learned feature-index embedding and
//! the mask channel as side information and the sinusoidal diffusion-time embedding in every
//! layer, attends across tokens (post-norm encoder layer), and uses CSDI's gated
//! `sigmoid · tanh` residual layers with skip sum `/ sqrt(layers)` and a zero-initialised head
//! (in both directions). Its frozen form runs on plain `f32` buffers with the residual MLP's
//! `gemm` kernels, attention, layer norm and the gated unit as loops over tokens.
//!
//! Measured on the three synthetic tasks of `tests/learning.rs` (2000 DSM steps at batch 256,
//! no bridge stages, VE σ 0.01..5 (VP for the heteroscedastic task), N = 40, one thread, a
//! shared 2-core machine; `compare_networks` in that file) with transformers of 16 ch × 2,
//! 32 ch × 3 and the paper's 64 ch × 4 layers, the transformer does not clearly beat the
//! residual MLP 64 × 2: validation energy scores agree within 0.011 (better on the bimodal
//! task, worse on the other two), errors against the known answer pass the same tolerances
//! either way (closer on the heteroscedastic spread, further on the linear-Gaussian one), and
//! it trains 2.5 to 32 times slower and samples 6 to 75 times slower.
//! The residual MLP stays the default; see `README.md` for the figures.
//!
//! ```
//! use ope_bridge::{train_cdsb, CdsbConfig, CdsbModel, ResidualMlpConfig};
//! use ope_core::{Checkpoint, ControlFlow, Dataset, TrainingMonitor, TrainingProgress, TransitionModel};
//! use ope_nn::EpisodeSplit;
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
//! let split = EpisodeSplit::new(data.episode_count(), 0.0, 7).unwrap();
//! let trained = train_cdsb(&split.select(&data), &config, 7, &mut Quiet, None).unwrap();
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
mod fused;
mod model;
mod net;
mod ode;
mod policy;
mod sampler;
mod sde;
mod train;
mod transformer;

pub use config::{
    BridgeConfig, CdsbConfig, DsmConfig, HeadTrainingConfig, LrSchedule, MetricConfig, OptimConfig, ReferenceMean,
    SamplerConfig, SigmaSchedule, DEFAULT_SAMPLER, MAX_SAMPLER_STEPS,
};
pub use model::{CdsbModel, KIND};
pub use net::{
    FrozenHead, FrozenPolicy, FrozenResidualMlp, HeadConfig, MlpHead, MlpWorkspace, PolicyNetwork, ResidualBlock,
    ResidualMlp, ResidualMlpConfig,
};
pub use ode::{FewStepMethod, FewStepSampler};
pub use policy::{BridgeNetwork, BridgeWorkspace, FrozenBridgeNetwork, NetworkKind};
pub use sampler::{DenoisedBounds, EulerMaruyama, Sampler, DENOISED_BOUNDS_MARGIN, SAMPLE_CHUNK};
pub use sde::{Sde, SdeConfig, TimeGrid, VeSde, VpSde};
pub use train::{energy_score, train_cdsb, TrainedCdsb};
pub use transformer::{
    FeatureTransformer, FrozenTransformer, TransformerConfig, TransformerLayer, TransformerWorkspace,
};
