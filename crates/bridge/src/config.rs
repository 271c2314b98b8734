//! Hyperparameters of the CDSB transition model and its training.

use ope_core::{check_range, ModelError};
use ope_gaussian::GaussianConfig;
use ope_nn::AdamW;
use serde::{Deserialize, Serialize};

use crate::net::{HeadConfig, ResidualMlpConfig};
use crate::policy::NetworkKind;
use crate::sde::SdeConfig;
use crate::transformer::TransformerConfig;

/// Widest network layer.
const MAX_WIDTH: usize = 4096;
/// Most optimiser steps of a stage.
const MAX_STEPS: u64 = 10_000_000;
/// Largest mini-batch.
const MAX_BATCH: usize = 65_536;

/// Optimiser settings shared by every training stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct OptimConfig {
    /// Rows per optimiser step.
    pub batch_size: usize,
    /// AdamW with global-norm clipping and the weight EMA used for sampling and validation.
    pub adamw: AdamW,
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig { batch_size: 256, adamw: AdamW { grad_clip: 1.0, ema_decay: 0.999, ..AdamW::new(1e-4) } }
    }
}

/// Stage 0: conditional denoising score matching (the bridge with `Z ≡ 0`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DsmConfig {
    /// Maximum optimiser steps (default 60 000: at 10 000 and at 30 000 the validation loss was
    /// still falling on every development task, and the values followed; the patience below
    /// stops a run that stops improving; `crates/bridge/README.md`, "Training length").
    pub steps: u64,
    /// Learning rate.
    pub lr: f64,
    /// How the learning rate changes over the `steps`. A stored config without it (written
    /// before the schedule existed) trained at a constant rate, and resumes so.
    #[serde(default)]
    pub lr_schedule: LrSchedule,
    /// Evaluate the validation loss every this many steps.
    pub eval_every: u64,
    /// Stop after this many evaluations without improvement (0: never stop early).
    pub patience: u32,
    /// At most this many validation rows enter the validation loss.
    pub validation_rows: usize,
    /// Train the residual MLP with its hand-written forward and backward pass (faster than
    /// candle's autograd, the same loss to f32 rounding; figures in `README.md`); `false` uses
    /// autograd. The transformer always uses autograd.
    pub fused: bool,
    /// Rows of a batch that share one diffusion time. The batch's times are stratified, one in
    /// each of `batch_size / rows_per_time` equal slices of `(t0, 1)`, so a batch still spans the
    /// whole time range, and the fused step runs the time path (a third of the network's
    /// multiply-adds) once per time instead of once per row (figures in `README.md`). 1 draws
    /// an independent time per row, as stored configs written before this field did.
    #[serde(default = "one_row_per_time")]
    pub rows_per_time: usize,
}

fn one_row_per_time() -> usize {
    1
}

impl Default for DsmConfig {
    fn default() -> Self {
        DsmConfig {
            steps: 60_000,
            lr: 1e-3,
            lr_schedule: LrSchedule::Constant,
            eval_every: 500,
            patience: 6,
            validation_rows: 4096,
            fused: true,
            rows_per_time: 8,
        }
    }
}

/// The learning rate of a DSM step as a share of [`DsmConfig::lr`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    /// The same rate at every step.
    #[default]
    Constant,
    /// Half a cosine from the full rate at step 0 to zero at the last step: a fixed budget ends
    /// at small steps, where the noise of the stochastic gradient no longer dominates the loss.
    Cosine,
}

impl LrSchedule {
    /// The rate at `step` (0-based) of `steps`.
    pub fn rate(self, lr: f64, step: u64, steps: u64) -> f64 {
        match self {
            LrSchedule::Constant => lr,
            LrSchedule::Cosine => {
                let progress = step as f64 / steps.max(1) as f64;
                0.5 * lr * (1.0 + (std::f64::consts::PI * progress).cos())
            }
        }
    }
}

/// Stages 1..K: alternating likelihood training (paper eq. 8–10) in the Stein form.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BridgeConfig {
    /// Number of stages K (0 keeps the DSM model).
    pub stages: usize,
    /// Trajectory caches per direction and stage; each is followed by `steps_per_epoch` steps.
    pub epochs: usize,
    /// Optimiser steps per cache.
    pub steps_per_epoch: u64,
    /// Learning rate of both policies.
    pub lr: f64,
    /// Trajectories simulated per cache (all N steps, EMA weights of the frozen policy).
    pub cache_trajectories: usize,
    /// Keep the backward policy of the stage (DSM included) with the best validation energy
    /// score, rather than the last.
    pub keep_best: bool,
}

impl BridgeConfig {
    /// Optimiser steps of all stages, both directions and every epoch.
    pub fn total_steps(&self) -> u64 {
        self.stages as u64 * 2 * self.epochs as u64 * self.steps_per_epoch
    }
}

impl Default for BridgeConfig {
    fn default() -> Self {
        BridgeConfig {
            stages: 10,
            epochs: 2,
            steps_per_epoch: 100,
            lr: 1e-5,
            cache_trajectories: 1000,
            keep_best: true,
        }
    }
}

/// Training of the reward and termination heads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct HeadTrainingConfig {
    /// Optimiser steps.
    pub steps: u64,
    /// Learning rate.
    pub lr: f64,
    /// Share of each batch drawn from the terminal transitions when the data has fewer than that
    /// (0: uniform batches). Every row is weighted by `data share / batch share` of its class, so
    /// the losses still estimate the plain losses over the data (the termination head stays a
    /// proper probability), while the rare terminal rows reach every step instead of one batch
    /// in several (Hopper: 101 terminal steps in 160k). Configs stored without it sample uniformly.
    #[serde(default)]
    pub terminal_share: f64,
    /// Refit the termination logit's scale and offset (Platt scaling) on the validation episodes,
    /// kept only where its cross-fitted validation log loss beats the raw head's. Configs stored
    /// without it keep the raw head.
    #[serde(default)]
    pub calibrate_termination: bool,
}

impl Default for HeadTrainingConfig {
    fn default() -> Self {
        HeadTrainingConfig { steps: 3000, lr: 1e-3, terminal_share: 0.25, calibrate_termination: true }
    }
}

/// The sample-based validation metric that compares DSM with the bridge stages: the energy
/// score `E‖X − y‖ − ½ E‖X − X'‖` of model samples against held-out targets (lower is better).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MetricConfig {
    /// Validation rows scored.
    pub rows: usize,
    /// Samples per row (at least 2).
    pub samples: usize,
}

impl Default for MetricConfig {
    fn default() -> Self {
        MetricConfig { rows: 512, samples: 8 }
    }
}

/// The σ schedule of the probability-flow solvers: where their few network calls go between the
/// prior's noise level and the data end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SigmaSchedule {
    /// EDM's `σ_i = (σmax^{1/ρ} + i/(n−1) (σmin^{1/ρ} − σmax^{1/ρ}))^ρ` with ρ = 7 (Karras et al.
    /// 2022): small steps in σ near the data end, large ones near the prior.
    Karras,
    /// `ln σ` uniform, DPM-Solver's recommendation (for the VE SDE, uniform in diffusion time):
    /// with the exact denoiser of a Gaussian target, 2–3× smaller error than Karras at 10–15
    /// steps (`crates/bridge/README.md`, "Sampler").
    #[default]
    LogUniform,
}

/// How [`crate::CdsbModel`] samples next states (the rollouts' path). The bridge stages always
/// simulate their trajectory caches with Euler–Maruyama on the grid of [`CdsbConfig::steps`].
/// `Default` is Euler–Maruyama, what configs stored without the field sample with (as they did
/// when trained); a new [`CdsbConfig`] samples with [`DEFAULT_SAMPLER`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(tag = "solver", deny_unknown_fields)]
pub enum SamplerConfig {
    /// Euler–Maruyama of the backward SDE on the grid of [`CdsbConfig::steps`] (one network call
    /// per step, noiseless last step).
    #[default]
    #[serde(rename = "euler_maruyama")]
    EulerMaruyama,
    /// DPM-Solver++(2M) (Lu et al. 2022) on the probability-flow ODE in data-prediction form:
    /// one network call per step, second order from the previous step's denoised estimate.
    #[serde(rename = "dpm_solver_2m")]
    DpmSolver2M {
        /// Steps, each one network call.
        steps: usize,
        /// Where the steps go.
        #[serde(default)]
        schedule: SigmaSchedule,
    },
    /// SDE-DPM-Solver++(2M) (Lu et al. 2022) on the backward SDE in data-prediction form: one
    /// network call per step, second order in the drift, fresh noise every step, so it converges
    /// to the SDE's samples rather than the probability-flow ODE's.
    #[serde(rename = "dpm_solver_2m_sde")]
    DpmSolver2MSde {
        /// Steps, each one network call.
        steps: usize,
        /// Where the steps go.
        #[serde(default)]
        schedule: SigmaSchedule,
    },
    /// EDM's Heun method (Karras et al. 2022, Algorithm 1) on the probability-flow ODE:
    /// `2 · steps − 1` network calls (the last step, to σ = 0, is an Euler step).
    #[serde(rename = "heun")]
    Heun {
        /// σ levels visited; the solver makes `2 · steps − 1` network calls.
        steps: usize,
        /// Where the steps go.
        #[serde(default)]
        schedule: SigmaSchedule,
    },
}

impl SamplerConfig {
    /// Network calls per sample, with `grid_steps` the Euler–Maruyama grid ([`CdsbConfig::steps`]).
    pub fn network_calls(&self, grid_steps: usize) -> usize {
        match *self {
            SamplerConfig::EulerMaruyama => grid_steps,
            SamplerConfig::DpmSolver2M { steps, .. } | SamplerConfig::DpmSolver2MSde { steps, .. } => steps,
            SamplerConfig::Heun { steps, .. } => (2 * steps).saturating_sub(1),
        }
    }

    /// The same solver on its schedule with `steps` steps. Euler–Maruyama has no steps of its
    /// own (it samples on the config's grid), so it is returned unchanged.
    pub fn with_steps(self, steps: usize) -> Self {
        match self {
            SamplerConfig::EulerMaruyama => self,
            SamplerConfig::DpmSolver2M { schedule, .. } => SamplerConfig::DpmSolver2M { steps, schedule },
            SamplerConfig::DpmSolver2MSde { schedule, .. } => SamplerConfig::DpmSolver2MSde { steps, schedule },
            SamplerConfig::Heun { schedule, .. } => SamplerConfig::Heun { steps, schedule },
        }
    }

    fn validate(&self) -> Result<(), String> {
        match *self {
            SamplerConfig::EulerMaruyama => Ok(()),
            SamplerConfig::DpmSolver2M { steps, .. }
            | SamplerConfig::DpmSolver2MSde { steps, .. }
            | SamplerConfig::Heun { steps, .. } => check_range("sampler.steps", steps, 1, MAX_SAMPLER_STEPS),
        }
    }
}

/// The conditional mean the diffusion works around: what the backward SDE generates is the
/// standardised residual `y` of `s' − s`, or what a reference model of `y` gets wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReferenceMean {
    /// Diffuse `y` itself (and configs stored without the field).
    #[default]
    None,
    /// Diffuse `z = (y − B c) / τ`, the residual of the linear-Gaussian least-squares fit
    /// `y ~ N(B c, diag τ²)` on the training rows, so that the network spends its capacity on
    /// what the linear dynamics miss, at unit scale (the regression-then-diffusion split of
    /// CorrDiff, Mardani et al. 2023, with a closed-form regression).
    Linear,
    /// Diffuse `z = (y − μ(c)) / σ(c)`, the residual whitened by a Gaussian dynamics model
    /// `y ~ N(μ(c), diag σ(c)²)` (`reference_model`, trained on the same split before DSM): the
    /// diffusion corrects the Gaussian model, and whatever the network extrapolates off the data
    /// reaches the next state scaled by the Gaussian model's σ there.
    Gaussian,
}

/// The sampler of a new model: SDE-DPM-Solver++(2M) at 15 log-uniform steps, which scored
/// within noise of Euler–Maruyama at N = 50 or better on three MuJoCo tasks (and better than the
/// probability-flow ODE at any number of calls) at 3.3× fewer network calls
/// (`crates/bridge/README.md`, "Sampler").
pub const DEFAULT_SAMPLER: SamplerConfig =
    SamplerConfig::DpmSolver2MSde { steps: 15, schedule: SigmaSchedule::LogUniform };

/// Most steps a sampler may take ([`SamplerConfig::validate`], [`crate::CdsbModel::with_sampler_steps`]).
pub const MAX_SAMPLER_STEPS: usize = 1000;

/// Every hyperparameter of a CDSB transition model. Defaults follow `crates/bridge/README.md` and the PyTorch
/// Diff-MB reference (residual MLP 256 × 3, VE σmin 0.01 with σmax from the data, EMA), with
/// EDM-style preconditioning, a few-step sampler, and 30k DSM steps of batch 256 where the
/// reference trains 10k of batch 512 (`DsmConfig::steps`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CdsbConfig {
    /// The reference SDE.
    pub sde: SdeConfig,
    /// Replace a VE SDE's σmax at training by the largest distance between two standardised
    /// training residuals (Song & Ermon 2020: the prior must cover every pair of data points).
    /// Configs stored without the field keep their σmax.
    #[serde(default)]
    pub sigma_max_from_data: bool,
    /// EDM-style preconditioning for standardised targets (σ_data = 1): the networks see
    /// `c_in(r) · y` with `c_in = 1/√(m² + s²)`, and sampling starts from the marginal at `r = 1`,
    /// `N(0, (m² + s²) I)` (VE: std `√(σmax² + 1)` rather than σmax). Configs stored without the
    /// field keep the plain form.
    #[serde(default)]
    pub precondition: bool,
    /// What the diffusion generates: the standardised residual, or its part that a linear
    /// reference misses. Configs stored without the field diffuse the residual.
    #[serde(default)]
    pub reference: ReferenceMean,
    /// The Gaussian dynamics model of `"reference": "gaussian"` (the Gaussian kind's defaults);
    /// unused by the other references.
    #[serde(default)]
    pub reference_model: GaussianConfig,
    /// Smallest diffusion time `t0` (the data end of the grid).
    pub t0: f64,
    /// Euler–Maruyama steps N of the bridge stages' trajectory caches, and of sampling when
    /// `sampler` is Euler–Maruyama.
    pub steps: usize,
    /// How the model samples next states: [`DEFAULT_SAMPLER`] by default; configs stored without
    /// the field sample with Euler–Maruyama at `steps`, as they did when trained.
    #[serde(default)]
    pub sampler: SamplerConfig,
    /// Which network both policies use.
    pub network_kind: NetworkKind,
    /// Shape of both policy networks when `network_kind` is `residual_mlp`.
    pub network: ResidualMlpConfig,
    /// Shape of both policy networks when `network_kind` is `transformer`.
    pub transformer: TransformerConfig,
    /// Shape of the reward and termination heads.
    pub heads: HeadConfig,
    /// Optimiser settings.
    pub optim: OptimConfig,
    /// Stage 0.
    pub dsm: DsmConfig,
    /// Stages 1..K.
    pub bridge: BridgeConfig,
    /// Head training.
    pub head_training: HeadTrainingConfig,
    /// Validation energy score.
    pub metric: MetricConfig,
    /// Report progress every this many steps.
    pub progress_every: u64,
    /// Hand a resumable checkpoint to the monitor every this many steps (0: only at stage ends).
    pub checkpoint_every: u64,
}

impl Default for CdsbConfig {
    fn default() -> Self {
        CdsbConfig {
            sde: SdeConfig::default(),
            sigma_max_from_data: true,
            precondition: true,
            reference: ReferenceMean::None,
            reference_model: GaussianConfig::default(),
            t0: 1e-3,
            steps: 50,
            sampler: DEFAULT_SAMPLER,
            network_kind: NetworkKind::default(),
            network: ResidualMlpConfig::default(),
            transformer: TransformerConfig::default(),
            heads: HeadConfig::default(),
            optim: OptimConfig::default(),
            dsm: DsmConfig::default(),
            bridge: BridgeConfig::default(),
            head_training: HeadTrainingConfig::default(),
            metric: MetricConfig::default(),
            progress_every: 50,
            checkpoint_every: 1000,
        }
    }
}

impl CdsbConfig {
    /// Optimiser steps of the CDSB trainer itself: DSM, every bridge stage and the heads (the
    /// Gaussian reference's are its own).
    pub fn trainer_steps(&self) -> u64 {
        self.dsm.steps + self.bridge.total_steps() + self.head_training.steps
    }

    /// Checks the settings, naming the first invalid one.
    pub fn validate(&self) -> Result<(), String> {
        self.sde.validate()?;
        if let SdeConfig::Ve(ve) = &self.sde {
            check_range("sde.sigma_min", ve.sigma_min, 1e-6, 1e3)?;
            check_range("sde.sigma_max", ve.sigma_max, 1e-3, 1e4)?;
        }
        if self.network_kind == NetworkKind::Transformer {
            self.transformer.validate()?;
        }
        check_range("network.hidden", self.network.hidden, 1, MAX_WIDTH)?;
        check_range("network.blocks", self.network.blocks, 1, 64)?;
        check_range("steps", self.steps, 1, 10_000)?;
        self.sampler.validate()?;
        check_range("optim.batch_size", self.optim.batch_size, 1, MAX_BATCH)?;
        check_range("dsm.steps", self.dsm.steps, 1, MAX_STEPS)?;
        check_range("dsm.lr", self.dsm.lr, 1e-8, 1.0)?;
        check_range("dsm.rows_per_time", self.dsm.rows_per_time, 1, MAX_BATCH)?;
        check_range("bridge.lr", self.bridge.lr, 1e-8, 1.0)?;
        check_range("bridge.stages", self.bridge.stages, 0, 1000)?;
        check_range("bridge.steps_per_epoch", self.bridge.steps_per_epoch, 1, 1_000_000)?;
        check_range("head_training.steps", self.head_training.steps, 1, MAX_STEPS)?;
        check_range("head_training.terminal_share", self.head_training.terminal_share, 0.0, 0.5)?;
        self.optim.adamw.validate().map_err(|e| format!("optim.adamw.{e}"))?;
        if self.reference == ReferenceMean::Gaussian {
            self.reference_model.validate().map_err(|e| match e {
                ModelError::InvalidConfig(m) => format!("reference_model.{m}"),
                other => format!("reference_model: {other}"),
            })?;
        }
        let checks: [(bool, &str); 7] = [
            (self.t0 > 0.0 && self.t0 < 1.0, "t0 must lie in (0, 1)"),
            (self.network.time_embed >= 2, "network.time_embed must be at least 2"),
            (self.network.time_embed.is_multiple_of(2), "network.time_embed must be even"),
            (self.heads.hidden >= 1, "heads.hidden must be at least 1"),
            (self.dsm.eval_every >= 1, "dsm.eval_every must be at least 1"),
            (self.metric.samples >= 2, "metric.samples must be at least 2"),
            (
                self.bridge.cache_trajectories >= 1 || self.bridge.stages == 0,
                "bridge.cache_trajectories must be at least 1",
            ),
        ];
        match checks.iter().find(|(ok, _)| !ok) {
            Some((_, msg)) => Err((*msg).to_string()),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cosine_schedule_falls_from_the_rate_to_zero_through_half() {
        let rate = |step| LrSchedule::Cosine.rate(1e-3, step, 1000);
        assert_eq!(rate(0), 1e-3);
        assert!((rate(500) - 5e-4).abs() < 1e-15);
        assert!(rate(999) > 0.0 && rate(999) < 1e-7);
        assert!((1..1000).all(|s| rate(s) < rate(s - 1)));
        assert_eq!(LrSchedule::Constant.rate(1e-3, 999, 1000), 1e-3);
        let json = serde_json::to_value(LrSchedule::Cosine).unwrap();
        assert_eq!(json, serde_json::json!("cosine"));
    }

    #[test]
    fn defaults_round_trip_and_partial_json_fills_defaults() {
        let c = CdsbConfig::default();
        assert!(c.validate().is_ok());
        let back: CdsbConfig = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        let partial: CdsbConfig = serde_json::from_str(r#"{"steps": 20, "dsm": {"steps": 5}}"#).unwrap();
        assert_eq!((partial.steps, partial.dsm.steps, partial.dsm.lr), (20, 5, 1e-3));
        assert_eq!(partial.dsm.lr_schedule, LrSchedule::Constant);
        // Configs stored before rows shared diffusion times keep one time per row.
        assert_eq!((partial.dsm.rows_per_time, c.dsm.rows_per_time), (1, 8));
        let mut shared = c.clone();
        shared.dsm.rows_per_time = 0;
        assert!(shared.validate().unwrap_err().to_string().contains("dsm.rows_per_time"));
        assert!(CdsbConfig { t0: 0.0, ..c.clone() }.validate().is_err());
        // Configs stored before preconditioning and the data-derived σmax keep the plain recipe.
        assert!(!partial.precondition && !partial.sigma_max_from_data);
        assert!(c.precondition && c.sigma_max_from_data);
        // ... and (stored configs are complete) uniform head batches with the raw termination head.
        let old: CdsbConfig = serde_json::from_str(r#"{"head_training": {"steps": 10, "lr": 0.001}}"#).unwrap();
        assert_eq!((old.head_training.terminal_share, old.head_training.calibrate_termination), (0.0, false));
        assert!(c.head_training.terminal_share > 0.0 && c.head_training.calibrate_termination);
        // Configs stored before the sampler field keep sampling with Euler–Maruyama at their N.
        assert_eq!((partial.sampler, partial.sampler.network_calls(partial.steps)), (SamplerConfig::EulerMaruyama, 20));
        assert_eq!((c.sampler, c.sampler.network_calls(c.steps)), (DEFAULT_SAMPLER, 15));
        let sde = serde_json::to_value(DEFAULT_SAMPLER).unwrap();
        assert_eq!(sde, serde_json::json!({"solver": "dpm_solver_2m_sde", "steps": 15, "schedule": "log_uniform"}));
        let dpm = SamplerConfig::DpmSolver2M { steps: 15, schedule: SigmaSchedule::default() };
        let json = serde_json::to_value(dpm).unwrap();
        assert_eq!(json, serde_json::json!({"solver": "dpm_solver_2m", "steps": 15, "schedule": "log_uniform"}));
        let heun: CdsbConfig = serde_json::from_str(r#"{"sampler": {"solver": "heun", "steps": 4}}"#).unwrap();
        assert_eq!(heun.sampler, SamplerConfig::Heun { steps: 4, schedule: SigmaSchedule::LogUniform });
        assert_eq!(heun.sampler.network_calls(heun.steps), 7);
        let zero = SamplerConfig::DpmSolver2M { steps: 0, schedule: SigmaSchedule::Karras };
        assert_eq!(
            CdsbConfig { sampler: zero, ..c.clone() }.validate().unwrap_err(),
            "sampler.steps: 0 is outside [1, 1000]"
        );
        assert!(serde_json::from_str::<SamplerConfig>(r#"{"solver": "heun", "stpes": 4}"#).is_err());
        // Configs from before the transformer select the residual MLP; the kind is snake_case.
        assert_eq!(partial.network_kind, NetworkKind::ResidualMlp);
        let t: CdsbConfig =
            serde_json::from_str(r#"{"network_kind": "transformer", "transformer": {"layers": 2}}"#).unwrap();
        assert_eq!((t.network_kind, t.transformer.layers, t.transformer.channels), (NetworkKind::Transformer, 2, 64));
        let bad = TransformerConfig { heads: 5, ..Default::default() };
        assert!(CdsbConfig { network_kind: NetworkKind::Transformer, transformer: bad, ..c }.validate().is_err());
    }
}
