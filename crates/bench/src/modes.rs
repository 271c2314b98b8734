//! The run presets: quick and full mode, and the settings a run trains and evaluates with.

use serde::{Deserialize, Serialize};

/// Quick (small models, few rollouts: minutes on two cores) or full (each kind's defaults).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Small models and 200 rollouts; the secondary metric is skipped.
    Quick,
    /// The service's default hyperparameters and 1000 rollouts.
    Full,
}

impl Mode {
    /// `quick` or `full`.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Quick => "quick",
            Mode::Full => "full",
        }
    }

    /// The settings of this mode for `estimators` (model kind names, `pdwis`, `wis`, `fqe`, `dr`).
    pub fn settings(self, estimators: Vec<String>) -> RunSettings {
        match self {
            Mode::Quick => RunSettings {
                mode: self,
                estimators,
                gaussian: GaussianSettings { hidden: vec![64, 64], steps: Some(1500) },
                cdsb: CdsbSettings {
                    hidden_size: Some(64),
                    blocks: Some(2),
                    dsm_steps: Some(800),
                    bridge_stages: Some(0),
                    sampling_steps: Some(20),
                    head_steps: Some(800),
                    batch_size: None,
                    lr_schedule: None,
                    sigma_max: None,
                    bridge_lr: None,
                },
                fqe: FqeSettings {
                    hidden: vec![64, 64],
                    steps: Some(4000),
                    target_update_every: Some(20),
                    layer_norm: None,
                },
                rollouts: 200,
                secondary: false,
                secondary_rollouts: None,
                model_dr_rollouts: None,
                seed: 0,
                sampler_steps: Vec::new(),
                model_error_interval: false,
                validation_fraction: None,
            },
            Mode::Full => RunSettings {
                mode: self,
                estimators,
                gaussian: GaussianSettings::default(),
                cdsb: CdsbSettings::default(),
                fqe: FqeSettings::default(),
                rollouts: 1000,
                secondary: true,
                secondary_rollouts: None,
                model_dr_rollouts: None,
                seed: 0,
                sampler_steps: Vec::new(),
                model_error_interval: false,
                validation_fraction: None,
            },
        }
    }
}

/// Gaussian model settings sent with the job; `None`/empty takes the service's default.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GaussianSettings {
    /// Hidden layer sizes.
    pub hidden: Vec<u32>,
    /// Optimiser steps.
    pub steps: Option<u32>,
}

/// CDSB model settings sent with the job; `None` takes the service's default.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CdsbSettings {
    /// Residual MLP width.
    pub hidden_size: Option<u32>,
    /// Residual blocks.
    pub blocks: Option<u32>,
    /// Denoising score matching steps.
    pub dsm_steps: Option<u32>,
    /// Bridge stages after DSM.
    pub bridge_stages: Option<u32>,
    /// Euler–Maruyama steps of the sampler.
    pub sampling_steps: Option<u32>,
    /// Reward and termination head steps.
    pub head_steps: Option<u32>,
    /// Training batch size.
    #[serde(default)]
    pub batch_size: Option<u32>,
    /// DSM learning-rate schedule (`constant` or `cosine`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lr_schedule: Option<String>,
    /// VE σmax (the service takes it from the data when unset).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma_max: Option<f64>,
    /// Learning rate of the bridge stages.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bridge_lr: Option<f64>,
}

/// FQE settings sent with each policy's job; `None`/empty takes the service's default.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FqeSettings {
    /// Hidden layer sizes.
    pub hidden: Vec<u32>,
    /// Optimiser steps.
    pub steps: Option<u32>,
    /// Steps between target-network copies (at most steps / H, so that the backup spans H).
    pub target_update_every: Option<u32>,
    /// Layer normalisation in the Q-network (absent from results written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layer_norm: Option<bool>,
}

/// How a run trains and evaluates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSettings {
    /// The mode these settings came from.
    pub mode: Mode,
    /// Estimators to evaluate with, in order: model kinds to train, `pdwis` / `wis`, or `fqe` /
    /// `dr` (an FQE model trained per target policy and setting, shared by the two).
    pub estimators: Vec<String>,
    /// Gaussian hyperparameters.
    pub gaussian: GaussianSettings,
    /// CDSB hyperparameters.
    pub cdsb: CdsbSettings,
    /// FQE hyperparameters (absent from results written before FQE existed).
    #[serde(default)]
    pub fqe: FqeSettings,
    /// Monte Carlo rollouts per evaluation.
    pub rollouts: u32,
    /// Rollouts per Q or V value of model-based DR (`KIND+dr`); `None` takes the service's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_dr_rollouts: Option<u32>,
    /// Also evaluate in the paper's unit (γ = 0.99 over the time limit).
    pub secondary: bool,
    /// Rollouts per evaluation in the paper's unit, when not `rollouts` (its horizon is the time
    /// limit, five times the primary's on the MuJoCo tasks).
    #[serde(default)]
    pub secondary_rollouts: Option<u32>,
    /// Seed of training and evaluation.
    pub seed: u64,
    /// Sampler steps at which every diffusion model is evaluated again, beside its trained
    /// setting (rows `KIND@N`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sampler_steps: Vec<u32>,
    /// Every model-based estimator is evaluated again with the behaviour check's model error in
    /// its interval (rows `KIND+model-error`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub model_error_interval: bool,
    /// Share of episodes every model-based training holds out (the behaviour check's episodes);
    /// `None` takes the service's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation_fraction: Option<f64>,
}
