//! Training: stage 0 (conditional DSM), stages 1..K (alternating likelihood training in the Stein
//! form of `docs/bridge-method.md#stein-form`), then the reward and termination heads; progress and resumable checkpoints
//! go through a [`TrainingMonitor`].

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::{Module, VarBuilder, VarMap};
use ope_core::seeding::{stream_rng, Stream};
use ope_core::{Checkpoint, ControlFlow, ModelError, TrainingMonitor, TrainingProgress};
use ope_gaussian::train_gaussian;
use ope_nn::{
    backend, due, init_seeded, load_tensors, save_tensors, weighted_bce_with_logits, HeldOutCalibration, ProgressLog,
    StratifiedBatches, Trainable, TrainingData,
};
use rand::rngs::StdRng;
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::config::{CdsbConfig, ReferenceMean};
use crate::data::{Arrays, GaussianReference, LinearReference, Normalizer};
use crate::fused::{DsmBatch, FusedDsm};
use crate::model::{model_weights, CdsbModel};
use crate::net::{MlpHead, PolicyNetwork};
use crate::policy::BridgeNetwork;
use crate::sampler::{DenoisedBounds, Direction, EulerMaruyama, Sampler, Trajectories};
use crate::sde::{Sde, SdeConfig};

// Rows the data-derived σmax looks at (evenly spaced over the training split): the largest
// distance among 1024 rows is within a few percent of the whole set's on smooth data, at 0.5M pairs.
const SIGMA_MAX_ROWS: usize = 1024;
// The largest σmax the config accepts.
const MAX_SIGMA: f64 = 1e4;

// Rows per forward pass when evaluating a validation loss.
const EVAL_BATCH: usize = 2048;

// Weight of the Platt fit's prior towards the identity map: worth about one row of each class,
// enough to keep the fit finite when the validation episodes hold no terminal step.
const PLATT_PRIOR: f64 = 1.0;

/// A trained model with what was measured while training it.
#[derive(Debug)]
pub struct TrainedCdsb {
    /// The model.
    pub model: CdsbModel,
    /// Losses and validation metrics per stage (JSON object).
    pub metrics: serde_json::Value,
}

/// Where a run is; saved in checkpoints.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
enum Phase {
    /// Next DSM step.
    Dsm(u64),
    /// Next bridge step, counted over all stages, directions and epochs.
    Bridge(u64),
    /// Next head step.
    Heads(u64),
    Done,
}

/// One stage's validation energy score.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StageScore {
    stage: usize,
    energy_score: f64,
    backward_loss: Option<f64>,
    forward_loss: Option<f64>,
}

/// Where a bridge stage's gradients overflowed, ending the bridge training.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct BridgeDivergence {
    /// The stage that diverged (its weights are discarded).
    stage: usize,
    /// Its direction, `backward` or `forward`.
    direction: String,
    /// The bridge step (from 0, over all stages) whose gradient was not finite.
    step: u64,
    /// The optimiser's message.
    reason: String,
}

/// The trainer state written into checkpoints (with the weights in the safetensors blob).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct RunState {
    config: CdsbConfig,
    seed: u64,
    train_rows: usize,
    validation_rows: usize,
    global_step: u64,
    phase: Phase,
    dsm_best: Option<f64>,
    dsm_bad_evals: u32,
    dsm_stopped_at: Option<u64>,
    dsm_validation: Vec<(u64, f64)>,
    stages: Vec<StageScore>,
    best_stage: usize,
    /// Set when a bridge stage diverged; the model then keeps the best stage before it.
    #[serde(default)]
    bridge_divergence: Option<BridgeDivergence>,
    adam_steps: [u64; 3],
    head_loss: Option<f64>,
    /// The termination head's Platt scaling and its validation scores, once the heads are done.
    #[serde(default)]
    termination: Option<TerminationFit>,
    /// The Gaussian reference model's state (its tensors are in the blob under `reference.`) and
    /// its training metrics, with `"reference": "gaussian"`.
    #[serde(default)]
    gaussian_reference: Option<String>,
    #[serde(default)]
    reference_metrics: Option<serde_json::Value>,
}

/// How the termination head was calibrated and how well it scores on the validation episodes.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TerminationFit {
    /// The scores and the Platt scaling the model applies (fitted on the validation rows).
    #[serde(flatten)]
    fit: HeldOutCalibration,
    /// Which rows were scored: "validation" or, without a validation split, "train".
    split: String,
}

/// Trains a CDSB transition model on `data.train`.
///
/// `data.validation` (the episodes held out by the caller's [`ope_nn::EpisodeSplit`]) serves early
/// stopping and the energy score that compares DSM with the bridge stages. `resume` continues
/// from a checkpoint handed to `monitor` by an earlier run with the same data, config and seed.
/// Returns [`ModelError::Cancelled`] when the monitor says stop.
pub fn train_cdsb(
    data: &TrainingData,
    config: &CdsbConfig,
    seed: u64,
    monitor: &mut dyn TrainingMonitor,
    resume: Option<&Checkpoint>,
) -> Result<TrainedCdsb, ModelError> {
    config.validate().map_err(ModelError::InvalidConfig)?;
    let train = &data.train;
    if train.is_empty() || train.observation_dim == 0 || train.action_dim == 0 {
        return Err(ModelError::Shape(
            "training needs a non-empty training split with observations and actions".into(),
        ));
    }
    // The reference's steps come first in the job's progress, so that steps only go up.
    let reference_steps = if config.reference == ReferenceMean::Gaussian { config.reference_model.steps } else { 0 };
    let mut monitor = JobProgress {
        inner: monitor,
        reference_phase: true,
        offset: 0,
        total: reference_steps + config.trainer_steps(),
    };
    let (gaussian, reference_metrics) = match config.reference {
        ReferenceMean::Gaussian => {
            let (reference, metrics) = gaussian_reference(data, config, seed, &mut monitor, resume)?;
            (Some(reference), metrics)
        }
        _ => (None, None),
    };
    (monitor.reference_phase, monitor.offset) = (false, reference_steps);
    let mut t = Trainer::new(data, config, seed, gaussian)?;
    t.state.reference_metrics = reference_metrics;
    if let Some(ck) = resume {
        t.restore(ck)?;
    }
    t.run_dsm(&mut monitor)?;
    t.run_bridge(&mut monitor)?;
    t.run_heads(&mut monitor)?;
    t.finish()
}

/// Reports each phase's steps as part of the whole job's: `offset` steps done before it, `total`
/// in all. In the reference phase the stage reads `reference` and checkpoints are dropped, as a
/// CDSB checkpoint holds the finished reference (a run interrupted before it trains it again);
/// afterwards checkpoints pass unchanged (their step is the trainer's own).
struct JobProgress<'a> {
    inner: &'a mut dyn TrainingMonitor,
    reference_phase: bool,
    offset: u64,
    total: u64,
}

impl TrainingMonitor for JobProgress<'_> {
    fn progress(&mut self, progress: &TrainingProgress) -> ControlFlow {
        let mut progress =
            TrainingProgress { step: self.offset + progress.step, total_steps: self.total, ..progress.clone() };
        if self.reference_phase {
            progress.stage = "reference".into();
        }
        self.inner.progress(&progress)
    }

    fn checkpoint(&mut self, checkpoint: Checkpoint) {
        if !self.reference_phase {
            self.inner.checkpoint(checkpoint)
        }
    }

    fn should_stop(&mut self) -> bool {
        self.inner.should_stop()
    }
}

/// The Gaussian reference of a run: the one stored in `resume`, or one trained now on the same
/// split and seed, with its training metrics.
fn gaussian_reference(
    data: &TrainingData,
    config: &CdsbConfig,
    seed: u64,
    monitor: &mut dyn TrainingMonitor,
    resume: Option<&Checkpoint>,
) -> Result<(GaussianReference, Option<serde_json::Value>), ModelError> {
    if let Some(ck) = resume {
        let state: RunState = serde_json::from_str(&ck.state).map_err(|e| ModelError::Checkpoint(e.to_string()))?;
        if let Some(reference) = &state.gaussian_reference {
            return Ok((GaussianReference::load(reference, &load_tensors(&ck.weights)?)?, state.reference_metrics));
        }
    }
    let trained = train_gaussian(data, &config.reference_model, seed, monitor, None)?;
    Ok((GaussianReference::new(trained.model)?, Some(trained.metrics)))
}

struct Trainer {
    cfg: CdsbConfig,
    seed: u64,
    norm: Normalizer,
    /// The Gaussian reference the targets are whitened by (`"reference": "gaussian"`).
    gaussian: Option<GaussianReference>,
    train: Arrays,
    val: Arrays,
    /// Simulates the trajectory caches of the bridge stages.
    em: EulerMaruyama,
    /// Draws the samples of the validation energy score: the model's own sampler.
    sampler: Sampler,
    dev: Device,
    bwd: BridgeNetwork,
    fwd: BridgeNetwork,
    reward: MlpHead,
    terminal: MlpHead,
    opt_bwd: Trainable,
    opt_fwd: Trainable,
    opt_heads: Trainable,
    // EMA snapshots: the best DSM weights and the backward policy of the best stage.
    best_dsm: Option<HashMap<String, Tensor>>,
    best_stage: Option<HashMap<String, Tensor>>,
    state: RunState,
    threads: usize,
    log: ProgressLog,
    cache: Option<BridgeCache>,
    /// The hand-written regression steps of the backward and forward policies (`None`: candle
    /// autograd).
    fused_bwd: Option<FusedDsm>,
    fused_fwd: Option<FusedDsm>,
}

fn tensor(v: Vec<f32>, rows: usize, cols: usize, dev: &Device) -> Result<Tensor, ModelError> {
    Tensor::from_vec(v, (rows, cols), dev).map_err(backend)
}

impl Trainer {
    fn new(
        data: &TrainingData,
        cfg: &CdsbConfig,
        seed: u64,
        gaussian: Option<GaussianReference>,
    ) -> Result<Self, ModelError> {
        let mut norm = Normalizer::fit(&data.train);
        if cfg.reference == ReferenceMean::Linear {
            let d = &data.train;
            let cond = norm.conditions(&d.observations, &d.actions);
            let residual = norm.residuals(&d.observations, &d.next_observations);
            norm.linear_reference =
                Some(LinearReference::fit(&cond, &residual, norm.condition_dim(), norm.observation_dim));
        }
        let train = Arrays::new(&norm, gaussian.as_ref(), &data.train)?;
        let val = Arrays::new(&norm, gaussian.as_ref(), &data.validation)?;
        norm.denoised_bounds = Some(DenoisedBounds::of_targets(&train.target, norm.observation_dim));
        let mut cfg = cfg.clone();
        if let (true, SdeConfig::Ve(ve)) = (cfg.sigma_max_from_data, &mut cfg.sde) {
            let widest = largest_distance(&train.target, norm.observation_dim, SIGMA_MAX_ROWS);
            // Degenerate data (all residuals equal) keeps the configured σmax.
            if widest > 10.0 * ve.sigma_min {
                ve.sigma_max = widest.min(MAX_SIGMA);
            }
        }
        let cfg = &cfg;
        let (dy, dc) = (norm.observation_dim, norm.condition_dim());
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let c = backend;
        let head_in = if cfg.heads.use_next_state { dc + dy } else { dc };
        let bwd = BridgeNetwork::new(cfg, dy, dc, vb.pp("bwd")).map_err(c)?;
        let fwd = BridgeNetwork::new(cfg, dy, dc, vb.pp("fwd")).map_err(c)?;
        let reward = MlpHead::new(&cfg.heads, head_in, vb.pp("reward")).map_err(c)?;
        let terminal = MlpHead::new(&cfg.heads, head_in, vb.pp("terminal")).map_err(c)?;
        let mut rng = stream_rng(seed, Stream::Init, 0);
        // The forward policy starts at Z ≡ 0, so that stage 0 is exactly DSM.
        let zero: &[&str] = if cfg.network_kind.zero_head() { &["fwd.out", "bwd.out"] } else { &["fwd.out"] };
        init_seeded(&vm, "", zero, &mut rng)?;
        let state = RunState {
            config: cfg.clone(),
            seed,
            train_rows: train.rows,
            validation_rows: val.rows,
            global_step: 0,
            phase: Phase::Dsm(0),
            dsm_best: None,
            dsm_bad_evals: 0,
            dsm_stopped_at: None,
            dsm_validation: Vec::new(),
            stages: Vec::new(),
            best_stage: 0,
            bridge_divergence: None,
            adam_steps: [0; 3],
            head_loss: None,
            termination: None,
            gaussian_reference: gaussian.as_ref().map(|g| g.state().to_string()),
            reference_metrics: None,
        };
        let adamw = cfg.optim.adamw;
        let opt_bwd = Trainable::new(&vm, &["bwd."], adamw)?;
        let opt_fwd = Trainable::new(&vm, &["fwd."], adamw)?;
        let fused_bwd = FusedDsm::new(cfg, dy, dc, &opt_bwd, "bwd")?;
        let fused_fwd = FusedDsm::new(cfg, dy, dc, &opt_fwd, "fwd")?;
        let mut trainer = Trainer {
            em: EulerMaruyama { denoised_bounds: norm.denoised_bounds.clone(), ..EulerMaruyama::new(cfg) },
            sampler: Sampler::new(cfg).with_denoised_bounds(norm.denoised_bounds.clone()),
            opt_bwd,
            opt_fwd,
            opt_heads: Trainable::new(&vm, &["reward.", "terminal."], adamw)?,
            cfg: cfg.clone(),
            seed,
            norm,
            gaussian,
            train,
            val,
            dev,
            bwd,
            fwd,
            reward,
            terminal,
            best_dsm: None,
            best_stage: None,
            state,
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            log: ProgressLog::default(),
            cache: None,
            fused_bwd,
            fused_fwd,
        };
        trainer.log = ProgressLog::new(trainer.cfg.trainer_steps());
        Ok(trainer)
    }

    fn bridge_total(&self) -> u64 {
        self.cfg.bridge.total_steps()
    }

    // ---- checkpoints ----

    fn checkpoint(&mut self) -> Result<Checkpoint, ModelError> {
        self.state.adam_steps = [self.opt_bwd.steps, self.opt_fwd.steps, self.opt_heads.steps];
        let mut all = HashMap::new();
        self.opt_bwd.save(&mut all)?;
        self.opt_fwd.save(&mut all)?;
        self.opt_heads.save(&mut all)?;
        for (prefix, snap) in [("best_dsm.", &self.best_dsm), ("best_stage.", &self.best_stage)] {
            for (k, v) in snap.iter().flatten() {
                all.insert(format!("{prefix}{k}"), v.clone());
            }
        }
        all.extend(self.gaussian.iter().flat_map(GaussianReference::prefixed_tensors));
        Ok(Checkpoint {
            step: self.state.global_step,
            weights: save_tensors(&all)?,
            state: serde_json::to_string(&self.state).map_err(|e| ModelError::Checkpoint(e.to_string()))?,
        })
    }

    fn restore(&mut self, ck: &Checkpoint) -> Result<(), ModelError> {
        let state: RunState = serde_json::from_str(&ck.state).map_err(|e| ModelError::Checkpoint(e.to_string()))?;
        let same_rows =
            (state.train_rows, state.validation_rows) == (self.state.train_rows, self.state.validation_rows);
        if state.config != self.cfg || state.seed != self.seed || !same_rows {
            return Err(ModelError::Checkpoint("the checkpoint was taken with another config, seed or dataset".into()));
        }
        let all = load_tensors(&ck.weights)?;
        self.opt_bwd.restore(&all)?;
        self.opt_fwd.restore(&all)?;
        self.opt_heads.restore(&all)?;
        [self.opt_bwd.steps, self.opt_fwd.steps, self.opt_heads.steps] = state.adam_steps;
        let snapshot = |prefix: &str| {
            let m: HashMap<String, Tensor> =
                all.iter().filter_map(|(k, v)| k.strip_prefix(prefix).map(|k| (k.to_string(), v.clone()))).collect();
            (!m.is_empty()).then_some(m)
        };
        self.best_dsm = snapshot("best_dsm.");
        self.best_stage = snapshot("best_stage.");
        self.state = state;
        Ok(())
    }

    // ---- reporting ----

    /// Books one finished step: progress every `progress_every` steps.
    fn tick(&mut self, stage: &str, loss: f64, monitor: &mut dyn TrainingMonitor) -> Result<(), ModelError> {
        self.state.global_step += 1;
        self.log.record(monitor, stage, self.state.global_step, loss, self.cfg.optim.batch_size)?;
        if due(self.state.global_step, self.cfg.progress_every.max(1)) {
            self.report(stage, None, monitor)?;
        }
        Ok(())
    }

    fn report(
        &mut self,
        stage: &str,
        validation_loss: Option<f64>,
        monitor: &mut dyn TrainingMonitor,
    ) -> Result<(), ModelError> {
        self.log.report(monitor, stage, self.state.global_step, validation_loss)
    }

    fn maybe_checkpoint(&mut self, monitor: &mut dyn TrainingMonitor) -> Result<(), ModelError> {
        if due(self.state.global_step, self.cfg.checkpoint_every) {
            monitor.checkpoint(self.checkpoint()?);
        }
        Ok(())
    }

    // ---- batches ----

    fn gather(&self, src: &[f32], dim: usize, idx: &[usize]) -> Vec<f32> {
        idx.iter().flat_map(|&i| &src[i * dim..(i + 1) * dim]).copied().collect()
    }

    /// Fills `batch` with rows `idx` of `arrays`, their targets noised as `y_r = m y + s ε` at
    /// random times, runs of `rows_per_time` rows sharing one ([`BatchTimes`]): the DSM
    /// regression inputs.
    fn dsm_batch(&self, arrays: &Arrays, idx: &[usize], rows_per_time: usize, rng: &mut StdRng, batch: &mut DsmBatch) {
        let (dy, dc) = (self.norm.observation_dim, self.norm.condition_dim());
        batch.clear();
        let mut times = BatchTimes::new(idx.len(), rows_per_time, self.cfg.t0);
        for (row, &i) in idx.iter().enumerate() {
            let ri = times.at(row, rng);
            let (m, s) = self.cfg.sde.marginal(ri);
            batch.r.push(ri as f32);
            for &y in &arrays.target[i * dy..(i + 1) * dy] {
                let e: f32 = rng.sample(StandardNormal);
                batch.noise.push(e);
                batch.noised.push(m as f32 * y + s as f32 * e);
            }
            batch.cond.extend_from_slice(&arrays.cond[i * dc..(i + 1) * dc]);
        }
    }

    fn dsm_loss(&self, net: &BridgeNetwork, batch: &DsmBatch) -> Result<Tensor, ModelError> {
        let (n, dy, dc) = (batch.r.len(), self.norm.observation_dim, self.norm.condition_dim());
        let t = |v: &[f32], cols: usize| Tensor::from_slice(v, (n, cols), &self.dev).map_err(backend);
        let pred = net.forward(&batch.r, &t(&batch.noised, dy)?, &t(&batch.cond, dc)?).map_err(backend)?;
        (pred - t(&batch.noise, dy)?).and_then(|d| d.sqr()).and_then(|d| d.mean_all()).map_err(backend)
    }

    // ---- stage 0 ----

    fn ema_network(&self, weights: HashMap<String, Tensor>, prefix: &str) -> Result<BridgeNetwork, ModelError> {
        let vb = VarBuilder::from_tensors(weights, DType::F32, &self.dev);
        BridgeNetwork::new(&self.cfg, self.norm.observation_dim, self.norm.condition_dim(), vb.pp(prefix))
            .map_err(backend)
    }

    /// DSM loss of the EMA backward policy on fixed validation noise (common random numbers).
    fn dsm_validation(&self) -> Result<Option<f64>, ModelError> {
        let rows = self.val.rows.min(self.cfg.dsm.validation_rows);
        if rows == 0 {
            return Ok(None);
        }
        let net = self.ema_network(self.opt_bwd.averaged(), "bwd")?;
        let mut rng = stream_rng(self.seed, Stream::Validation, 0);
        let (mut total, mut batch) = (0.0, DsmBatch::default());
        for start in (0..rows).step_by(EVAL_BATCH) {
            let idx: Vec<usize> = (start..(start + EVAL_BATCH).min(rows)).collect();
            // One time per row whatever the training batches share (the candle pass gains
            // nothing from sharing), so validation losses compare across settings.
            self.dsm_batch(&self.val, &idx, 1, &mut rng, &mut batch);
            let loss = self.dsm_loss(&net, &batch)?;
            total += loss.to_scalar::<f32>().map_err(backend)? as f64 * idx.len() as f64;
        }
        Ok(Some(total / rows as f64))
    }

    fn run_dsm(&mut self, monitor: &mut dyn TrainingMonitor) -> Result<(), ModelError> {
        let Phase::Dsm(start) = self.state.phase else { return Ok(()) };
        let bs = self.cfg.optim.batch_size;
        let (mut idx, mut batch) = (Vec::with_capacity(bs), DsmBatch::default());
        let mut step = start;
        while step < self.cfg.dsm.steps {
            let lr = self.cfg.dsm.lr_schedule.rate(self.cfg.dsm.lr, step, self.cfg.dsm.steps);
            let mut rng = stream_rng(self.seed, Stream::Batch, step);
            idx.clear();
            idx.extend((0..bs).map(|_| rng.random_range(0..self.train.rows)));
            self.dsm_batch(&self.train, &idx, self.cfg.dsm.rows_per_time, &mut rng, &mut batch);
            let value = match self.fused_bwd.as_mut() {
                Some(fused) => {
                    let loss = fused.loss_and_gradients(self.opt_bwd.values(), &batch, self.threads);
                    self.opt_bwd.step_with_gradients(fused.gradients(), lr)?;
                    loss
                }
                None => {
                    let loss = self.dsm_loss(&self.bwd, &batch)?;
                    let value = loss.to_scalar::<f32>().map_err(backend)? as f64;
                    self.opt_bwd.step(&loss, lr)?;
                    value
                }
            };
            step += 1;
            self.state.phase = Phase::Dsm(step);
            self.tick("dsm", value, monitor)?;
            let validate = step % self.cfg.dsm.eval_every == 0 || step == self.cfg.dsm.steps;
            if validate && self.evaluate_dsm(step, monitor)? {
                self.state.dsm_stopped_at = Some(step);
                break;
            }
            self.maybe_checkpoint(monitor)?;
        }
        // The bridge stages train the candle network.
        self.opt_bwd.sync_variables()?;
        // Continue from the best validated weights; count skipped steps as done.
        if let Some(best) = self.best_dsm.clone() {
            self.opt_bwd.load_weights(&best)?;
        }
        self.state.global_step = self.cfg.dsm.steps;
        let score = self.energy_score()?;
        self.state.stages.push(StageScore { stage: 0, energy_score: score, backward_loss: None, forward_loss: None });
        self.best_stage = Some(self.opt_bwd.averaged());
        self.state.best_stage = 0;
        self.state.phase = if self.bridge_total() > 0 { Phase::Bridge(0) } else { Phase::Heads(0) };
        self.report("dsm", Some(score), monitor)?;
        monitor.checkpoint(self.checkpoint()?);
        Ok(())
    }

    /// Validates, updates the early-stopping state; returns whether to stop.
    fn evaluate_dsm(&mut self, step: u64, monitor: &mut dyn TrainingMonitor) -> Result<bool, ModelError> {
        let Some(v) = self.dsm_validation()? else { return Ok(false) };
        self.state.dsm_validation.push((step, v));
        if self.state.dsm_best.is_none_or(|best| v < best) {
            self.state.dsm_best = Some(v);
            self.state.dsm_bad_evals = 0;
            self.best_dsm = Some(self.opt_bwd.averaged());
        } else {
            self.state.dsm_bad_evals += 1;
        }
        self.report("dsm", Some(v), monitor)?;
        let p = self.cfg.dsm.patience;
        Ok(p > 0 && self.state.dsm_bad_evals >= p)
    }

    // ---- validation energy score ----

    /// Energy score of the EMA backward policy, sampled as the model will sample, on validation
    /// rows (training rows when there is no validation split), with fixed sampling noise, in
    /// standardised residual units whatever the diffused target (samples are mapped back through
    /// the reference), so that scores compare across references.
    fn energy_score(&self) -> Result<f64, ModelError> {
        let arrays = if self.val.rows > 0 { &self.val } else { &self.train };
        let (dy, dc, k) = (self.norm.observation_dim, self.norm.condition_dim(), self.cfg.metric.samples);
        let rows = arrays.rows.min(self.cfg.metric.rows);
        let frozen = self.ema_network(self.opt_bwd.averaged(), "bwd")?.freeze()?;
        let mut cond = Vec::with_capacity(rows * k * dc);
        for i in 0..rows {
            for _ in 0..k {
                cond.extend_from_slice(&arrays.cond[i * dc..(i + 1) * dc]);
            }
        }
        let mut rng = stream_rng(self.seed, Stream::Metric, 0);
        let sampled = self.sampler.sample(&frozen, &cond, &mut rng, self.threads);
        let samples = self.norm.residuals_of_targets(self.gaussian.as_ref(), &cond, &sampled)?;
        Ok(energy_score(&samples, &arrays.residual[..rows * dy], dy, k))
    }

    // ---- stages 1..K ----

    fn run_bridge(&mut self, monitor: &mut dyn TrainingMonitor) -> Result<(), ModelError> {
        let Phase::Bridge(start) = self.state.phase else { return Ok(()) };
        let b = self.cfg.bridge.clone();
        let per_dir = b.epochs as u64 * b.steps_per_epoch;
        let per_stage = 2 * per_dir;
        let (mut loss_b, mut loss_f) = (Vec::new(), Vec::new());
        for index in start..self.bridge_total() {
            let stage = (index / per_stage) as usize + 1;
            let backward = index % per_stage < per_dir;
            let cache_id = index / b.steps_per_epoch;
            if self.cache.as_ref().map(|c| c.id) != Some(cache_id) {
                self.cache = Some(self.simulate_cache(backward, cache_id)?);
            }
            let direction = if backward { "backward" } else { "forward" };
            let name = format!("bridge-{stage}/{direction}");
            let value = match (self.bridge_step(backward, index), &self.best_stage) {
                // An overflowing gradient means the stage diverged (the optimiser refused the
                // step): the bridge ends here and the model keeps the best stage scored so far
                // (stage 0, the DSM model, if none improved on it; `finish` picks it) rather than
                // failing the job.
                (Err(ModelError::Numeric(reason)), Some(_)) => {
                    tracing::warn!(stage, direction, step = index, %reason, best_stage = self.state.best_stage,
                        "bridge stage diverged; keeping the best stage before it");
                    self.state.bridge_divergence =
                        Some(BridgeDivergence { stage, direction: direction.into(), step: index, reason });
                    break;
                }
                (other, _) => other?,
            };
            if backward {
                loss_b.push(value)
            } else {
                loss_f.push(value)
            }
            self.state.phase = Phase::Bridge(index + 1);
            self.tick(&name, value, monitor)?;
            if (index + 1) % per_stage == 0 {
                let score = self.energy_score()?;
                let mean = |v: &Vec<f64>| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
                self.state.stages.push(StageScore {
                    stage,
                    energy_score: score,
                    backward_loss: mean(&loss_b),
                    forward_loss: mean(&loss_f),
                });
                (loss_b, loss_f) = (Vec::new(), Vec::new());
                let best = self
                    .state
                    .stages
                    .iter()
                    .find(|s| s.stage == self.state.best_stage)
                    .map_or(f64::INFINITY, |s| s.energy_score);
                if score < best {
                    self.state.best_stage = stage;
                    self.best_stage = Some(self.opt_bwd.averaged());
                }
                self.report(&name, Some(score), monitor)?;
            }
            self.maybe_checkpoint(monitor)?;
        }
        // The fused steps leave the candle variables behind the host weights.
        self.opt_bwd.sync_variables()?;
        self.opt_fwd.sync_variables()?;
        self.state.phase = Phase::Heads(0);
        monitor.checkpoint(self.checkpoint()?);
        Ok(())
    }

    /// Simulates the frozen opposite policy (EMA weights): the forward SDE from training targets
    /// for the backward phase, the backward SDE from the prior for the forward phase.
    fn simulate_cache(&self, backward_phase: bool, id: u64) -> Result<BridgeCache, ModelError> {
        let (dy, dc) = (self.norm.observation_dim, self.norm.condition_dim());
        let mut rng = stream_rng(self.seed, Stream::Cache, id);
        let idx: Vec<usize> =
            (0..self.cfg.bridge.cache_trajectories).map(|_| rng.random_range(0..self.train.rows)).collect();
        let cond = self.gather(&self.train.cond, dc, &idx);
        let (frozen, direction, init) = if backward_phase {
            (
                self.ema_network(self.opt_fwd.averaged(), "fwd")?.freeze()?,
                Direction::Forward,
                Some(self.gather(&self.train.target, dy, &idx)),
            )
        } else {
            (self.ema_network(self.opt_bwd.averaged(), "bwd")?.freeze()?, Direction::Backward, None)
        };
        let mut traj = Trajectories::default();
        for (_, part) in self.em.simulate(&frozen, direction, &cond, init.as_deref(), &mut rng, self.threads, true) {
            let part = part.expect("simulate records when asked to");
            traj.states.extend(part.states);
            traj.noise.extend(part.noise);
            traj.policy.extend(part.policy);
        }
        Ok(BridgeCache { id, traj, cond, rows: idx.len() })
    }

    /// One step of eq. (10) in the Stein form on random (trajectory, time) pairs of the cache.
    ///
    /// Backward phase, on forward trajectories: `Ẑ(r_{k+1}, X_{k+1})` regresses on
    /// `−Z(r_{k+1}, X_{k+1}) − ξ'_k/√dt`. Forward phase, on backward trajectories: `Z(r_k, X_k)`
    /// regresses on `−Ẑ(r_k, X_k) − ξ'_k/√dt`. `ξ'` is the step noise rescaled by the ratio of `g`
    /// at the loss time to `g` at the step's start, so that Stein's lemma holds exactly for the
    /// Euler step. Both losses are weighted by `(s/g)²`, which turns the backward one into the
    /// noise-prediction units of DSM.
    fn bridge_step(&mut self, backward_phase: bool, index: u64) -> Result<f64, ModelError> {
        let cache = self.cache.as_ref().expect("cache simulated before the step");
        let (dy, dc, n_steps) = (self.norm.observation_dim, self.norm.condition_dim(), self.cfg.steps);
        let (grid, sde) = (self.em.grid, self.cfg.sde);
        let sqrt_dt = grid.dt().sqrt();
        let mut rng = stream_rng(self.seed, Stream::SecondaryBatch, index);
        let bs = self.cfg.optim.batch_size;
        // (trajectory, step) pairs, ordered by step so that rows at one grid time are
        // consecutive and share the fused step's time path (the loss is a mean: order is free).
        let mut pairs: Vec<(usize, usize)> =
            (0..bs).map(|_| (rng.random_range(0..cache.rows), rng.random_range(0..n_steps))).collect();
        pairs.sort_by_key(|&(_, k)| k);
        let mut batch = DsmBatch::default();
        for (i, k) in pairs {
            // The loss time index and the time at which the step that produced its noise began.
            let (kl, ks) = if backward_phase { (k + 1, k) } else { (k, k + 1) };
            let rl = grid.time(kl);
            let ratio = sde.diffusion(rl) / sde.diffusion(grid.time(ks));
            let (_, s) = sde.marginal(rl);
            let s_over_g = s / sde.diffusion(rl);
            let at = |per_row: usize, kk: usize| (i * per_row + kk) * dy;
            let (xs, ns) = (at(n_steps + 1, kl), at(n_steps, k));
            batch.r.push(rl as f32);
            batch.cond.extend_from_slice(&cache.cond[i * dc..(i + 1) * dc]);
            batch.noised.extend_from_slice(&cache.traj.states[xs..xs + dy]);
            for j in 0..dy {
                let opposite = cache.traj.policy[xs + j] as f64;
                let noise = cache.traj.noise[ns + j] as f64 * ratio / sqrt_dt;
                let t = if backward_phase {
                    // n̂ = −(s/g) Ẑ regresses on (s/g)(Z + ξ'/√dt).
                    s_over_g * (opposite + noise)
                } else {
                    -(opposite + noise)
                };
                batch.noise.push(t as f32);
            }
            batch.weight.push(if backward_phase { 1.0 } else { (s_over_g * s_over_g) as f32 });
        }
        let (opt, fused, net) = if backward_phase {
            (&mut self.opt_bwd, self.fused_bwd.as_mut(), &self.bwd)
        } else {
            (&mut self.opt_fwd, self.fused_fwd.as_mut(), &self.fwd)
        };
        let lr = self.cfg.bridge.lr;
        if let Some(fused) = fused {
            let value = fused.loss_and_gradients(opt.values(), &batch, self.threads);
            opt.step_with_gradients(fused.gradients(), lr)?;
            return Ok(value);
        }
        let n = batch.r.len();
        let (xt, ct) = (tensor(batch.noised, n, dy, &self.dev)?, tensor(batch.cond, n, dc, &self.dev)?);
        let pred = net.forward(&batch.r, &xt, &ct).map_err(backend)?;
        let loss = (pred - tensor(batch.noise, n, dy, &self.dev)?)
            .and_then(|d| d.sqr())
            .and_then(|d| d.broadcast_mul(&Tensor::from_vec(batch.weight, (n, 1), &self.dev)?))
            .and_then(|d| d.mean_all())
            .map_err(backend)?;
        let value = loss.to_scalar::<f32>().map_err(backend)? as f64;
        opt.step(&loss, lr)?;
        Ok(value)
    }

    // ---- heads ----

    /// Head inputs `[c, y]` (or `c`) of rows `idx`.
    fn head_input(&self, arrays: &Arrays, idx: &[usize]) -> (Vec<f32>, usize) {
        let (dy, dc) = (self.norm.observation_dim, self.norm.condition_dim());
        let with_y = self.cfg.heads.use_next_state;
        let mut x = Vec::with_capacity(idx.len() * (dc + dy));
        for &i in idx {
            x.extend_from_slice(&arrays.cond[i * dc..(i + 1) * dc]);
            if with_y {
                x.extend_from_slice(&arrays.residual[i * dy..(i + 1) * dy]);
            }
        }
        (x, if with_y { dc + dy } else { dc })
    }

    /// Mean squared error of the reward head plus the binary cross-entropy of the termination head,
    /// each row weighted by `weights`.
    fn head_loss(
        &self,
        reward: &MlpHead,
        terminal: &MlpHead,
        arrays: &Arrays,
        idx: &[usize],
        weights: Vec<f32>,
    ) -> Result<Tensor, ModelError> {
        let (x, dim) = self.head_input(arrays, idx);
        let n = idx.len();
        let x = tensor(x, n, dim, &self.dev)?;
        let r = tensor(idx.iter().map(|&i| arrays.reward[i]).collect(), n, 1, &self.dev)?;
        let t = tensor(idx.iter().map(|&i| arrays.terminal[i]).collect(), n, 1, &self.dev)?;
        let w = tensor(weights, n, 1, &self.dev)?;
        let go = || -> candle_core::Result<Tensor> {
            let mse = ((reward.forward(&x)? - r)?.sqr()? * &w)?.mean_all()?;
            mse + weighted_bce_with_logits(&terminal.forward(&x)?, &t, &w)?
        };
        go().map_err(backend)
    }

    fn run_heads(&mut self, monitor: &mut dyn TrainingMonitor) -> Result<(), ModelError> {
        let Phase::Heads(start) = self.state.phase else { return Ok(()) };
        let batches = StratifiedBatches::new(
            &self.train.terminal,
            self.cfg.optim.batch_size,
            self.cfg.head_training.terminal_share,
        );
        for step in start..self.cfg.head_training.steps {
            let mut rng = stream_rng(self.seed, Stream::HeadBatch, step);
            let (idx, weights) = batches.draw(&mut rng);
            let loss = self.head_loss(&self.reward, &self.terminal, &self.train, &idx, weights)?;
            let value = loss.to_scalar::<f32>().map_err(backend)? as f64;
            self.opt_heads.step(&loss, self.cfg.head_training.lr)?;
            self.state.phase = Phase::Heads(step + 1);
            self.tick("heads", value, monitor)?;
            self.maybe_checkpoint(monitor)?;
        }
        // Validation loss of the EMA heads.
        let arrays = if self.val.rows > 0 { &self.val } else { &self.train };
        let vb = VarBuilder::from_tensors(self.opt_heads.averaged(), DType::F32, &self.dev);
        let (_, dim) = self.head_input(arrays, &[]);
        let reward = MlpHead::new(&self.cfg.heads, dim, vb.pp("reward")).map_err(backend)?;
        let terminal = MlpHead::new(&self.cfg.heads, dim, vb.pp("terminal")).map_err(backend)?;
        let idx: Vec<usize> = (0..arrays.rows.min(self.cfg.dsm.validation_rows)).collect();
        let ones = vec![1.0; idx.len()];
        let v = self.head_loss(&reward, &terminal, arrays, &idx, ones)?.to_scalar::<f32>().map_err(backend)? as f64;
        self.state.head_loss = Some(v);
        if self.norm.terminal_seen {
            self.state.termination = Some(self.fit_termination(&terminal)?);
        }
        self.state.phase = Phase::Done;
        self.report("heads", Some(v), monitor)?;
        monitor.checkpoint(self.checkpoint()?);
        Ok(())
    }

    /// Calibrates the (EMA) termination head on every validation row (training rows without a
    /// validation split, where calibration is skipped) and scores it.
    fn fit_termination(&self, terminal: &MlpHead) -> Result<TerminationFit, ModelError> {
        let (arrays, split) = if self.val.rows > 0 { (&self.val, "validation") } else { (&self.train, "train") };
        let mut logits = Vec::with_capacity(arrays.rows);
        for start in (0..arrays.rows).step_by(EVAL_BATCH) {
            let idx: Vec<usize> = (start..(start + EVAL_BATCH).min(arrays.rows)).collect();
            let (x, dim) = self.head_input(arrays, &idx);
            let z = terminal.forward(&tensor(x, idx.len(), dim, &self.dev)?).map_err(backend)?;
            logits.extend(z.flatten_all().and_then(|z| z.to_vec1::<f32>()).map_err(backend)?);
        }
        let calibrate = self.cfg.head_training.calibrate_termination && self.val.rows >= 2;
        let fit = HeldOutCalibration::fit(&logits, &arrays.terminal, calibrate, PLATT_PRIOR);
        Ok(TerminationFit { fit, split: split.into() })
    }

    fn finish(self) -> Result<TrainedCdsb, ModelError> {
        let mut weights = self.opt_heads.averaged();
        let diverged = self.state.bridge_divergence.is_some();
        let chosen = if self.cfg.bridge.keep_best || diverged { self.best_stage.clone() } else { None };
        weights.extend(chosen.unwrap_or_else(|| self.opt_bwd.averaged()));
        weights.extend(self.gaussian.iter().flat_map(GaussianReference::prefixed_tensors));
        let mut norm = self.norm.clone();
        norm.terminal_calibration = self.state.termination.as_ref().and_then(|t| t.fit.calibration);
        norm.gaussian_reference = self.state.gaussian_reference.clone();
        let model = CdsbModel::from_parts(self.cfg.clone(), norm, model_weights(&weights)?)?;
        let s = &self.state;
        let dsm_score = s.stages.first().map(|x| x.energy_score);
        let best_bridge = s
            .stages
            .iter()
            .skip(1)
            .map(|x| x.energy_score)
            .fold(None, |a: Option<f64>, b| Some(a.map_or(b, |a| a.min(b))));
        let metrics = serde_json::json!({
            "train_rows": self.train.rows,
            "validation_rows": self.val.rows,
            "metric_split": if self.val.rows > 0 { "validation" } else { "train" },
            "dsm_validation_loss": s.dsm_validation,
            "dsm_best_validation_loss": s.dsm_best,
            "dsm_stopped_at": s.dsm_stopped_at,
            "stages": s.stages,
            "dsm_energy_score": dsm_score,
            "best_bridge_energy_score": best_bridge,
            "bridge_improved": match (dsm_score, best_bridge) { (Some(d), Some(b)) => Some(b < d), _ => None },
            "selected_stage": if self.cfg.bridge.keep_best || diverged { s.best_stage } else { s.stages.last().map_or(0, |x| x.stage) },
            "bridge_divergence": s.bridge_divergence,
            "head_validation_loss": s.head_loss,
            "termination": s.termination,
            "reference_model": s.reference_metrics,
            "training_examples": self.log.examples(),
        });
        Ok(TrainedCdsb { model, metrics })
    }
}

/// The trajectories the current bridge phase trains on.
struct BridgeCache {
    id: u64,
    traj: Trajectories,
    cond: Vec<f32>,
    rows: usize,
}

/// The largest Euclidean distance between two of up to `max_rows` evenly spaced rows of
/// `values` (`dim` columns).
fn largest_distance(values: &[f32], dim: usize, max_rows: usize) -> f64 {
    let rows = values.len() / dim.max(1);
    let stride = rows.div_ceil(max_rows.max(1)).max(1);
    let picked: Vec<&[f32]> = values.chunks_exact(dim).step_by(stride).collect();
    let mut widest = 0.0f64;
    for (i, a) in picked.iter().enumerate() {
        for b in &picked[i + 1..] {
            let d: f64 = a.iter().zip(*b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
            widest = widest.max(d);
        }
    }
    widest.sqrt()
}

/// Mean energy score `(1/K) Σ‖X_k − y‖ − (1/(K(K−1))) Σ_{k<l} ‖X_k − X_l‖` over rows, with `samples`
/// holding K consecutive draws per row of `targets`.
pub fn energy_score(samples: &[f32], targets: &[f32], dim: usize, k: usize) -> f64 {
    let dist = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>().sqrt();
    let rows = targets.len() / dim;
    let mut total = 0.0;
    for i in 0..rows {
        let y = &targets[i * dim..(i + 1) * dim];
        let xs: Vec<&[f32]> = (0..k).map(|j| &samples[(i * k + j) * dim..(i * k + j + 1) * dim]).collect();
        let fit: f64 = xs.iter().map(|x| dist(x, y)).sum::<f64>() / k as f64;
        let mut spread = 0.0;
        for a in 0..k {
            for b in a + 1..k {
                spread += dist(xs[a], xs[b]);
            }
        }
        total += fit - spread / (k * (k - 1)) as f64;
    }
    total / rows.max(1) as f64
}

/// The diffusion times of a DSM batch's rows (`DsmConfig::rows_per_time`): runs of `per_time`
/// rows share a time, drawn uniformly within its own stratum of `(t0, 1)`; with one row per time
/// each row draws uniformly on the whole range.
struct BatchTimes {
    per_time: usize,
    strata: f64,
    t0: f64,
    current: f64,
}

impl BatchTimes {
    fn new(rows: usize, per_time: usize, t0: f64) -> Self {
        let per_time = per_time.max(1);
        BatchTimes { per_time, strata: rows.div_ceil(per_time) as f64, t0, current: t0 }
    }

    /// The time of `row`; rows are asked for in order, each once.
    fn at(&mut self, row: usize, rng: &mut StdRng) -> f64 {
        if self.per_time == 1 {
            self.current = rng.random_range(self.t0..1.0);
        } else if row.is_multiple_of(self.per_time) {
            let stratum = (row / self.per_time) as f64;
            self.current = self.t0 + (1.0 - self.t0) * (stratum + rng.random::<f64>()) / self.strata;
        }
        self.current
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ope_core::{ControlFlow, Dataset, TrainingProgress};
    use ope_nn::EpisodeSplit;

    use crate::net::ResidualMlpConfig;

    /// The training loss of every step of the stages whose names start with the prefix.
    struct StepLosses(&'static str, Vec<f64>);

    impl TrainingMonitor for StepLosses {
        fn progress(&mut self, p: &TrainingProgress) -> ControlFlow {
            if p.stage.starts_with(self.0) && p.validation_loss.is_none() {
                self.1.push(p.train_loss);
            }
            ControlFlow::Continue
        }
        fn checkpoint(&mut self, _: Checkpoint) {}
    }

    /// Four episodes of `s' = s + a + noise` in two state and one action dimensions.
    fn dataset() -> Dataset {
        let mut rng = stream_rng(3, Stream::Batch, 0);
        let n = 256;
        let mut normal = move || rng.sample::<f32, _>(StandardNormal);
        let observations: Vec<f32> = (0..2 * n).map(|_| normal()).collect();
        let actions: Vec<f32> = (0..n).map(|_| normal()).collect();
        let next_observations = (0..2 * n).map(|i| observations[i] + 0.5 * actions[i / 2] + 0.1 * normal()).collect();
        Dataset {
            observation_dim: 2,
            action_dim: 1,
            observations,
            actions,
            rewards: vec![0.0; n],
            next_observations,
            terminals: vec![false; n],
            truncations: vec![false; n],
            behavior_log_probs: None,
            episode_ids: (0..4).map(|e| e.to_string()).collect(),
            episode_offsets: (0..=4).map(|e| e * n / 4).collect(),
        }
    }

    /// A small network on [`dataset`] with one progress report per step.
    fn small_config() -> CdsbConfig {
        let mut c = CdsbConfig {
            network: ResidualMlpConfig { hidden: 32, blocks: 2, time_embed: 16, ..Default::default() },
            ..Default::default()
        };
        c.heads.hidden = 8;
        c.head_training.steps = 1;
        (c.optim.batch_size, c.progress_every, c.steps, c.metric.rows) = (64, 1, 10, 16);
        c
    }

    /// The training losses of the steps of the stages named `stage…`, with the fused step or autograd.
    fn step_losses(c: &CdsbConfig, stage: &'static str, fused: bool) -> Vec<f64> {
        let data = dataset();
        let split = EpisodeSplit::new(data.episode_count(), 0.25, 1).unwrap();
        let mut c = c.clone();
        c.dsm.fused = fused;
        let mut monitor = StepLosses(stage, Vec::new());
        train_cdsb(&split.select(&data), &c, 5, &mut monitor, None).unwrap();
        monitor.1
    }

    #[test]
    fn fused_and_autograd_dsm_steps_follow_the_same_loss_trajectory() {
        let mut c = small_config();
        (c.dsm.steps, c.dsm.eval_every, c.bridge.stages) = (12, 12, 0);
        let (fused, autograd) = (step_losses(&c, "dsm", true), step_losses(&c, "dsm", false));
        assert_eq!(fused.len(), 12);
        // The first step sees the same weights, so only f32 summation order (and the fused
        // SiLU's 2e-7 exp) separates the losses, ~1e-6; after it, AdamW's normalised updates carry
        // the gradients' rounding into the weights at about lr times their relative error, which
        // keeps 12 steps' losses (near 1) within 1e-4 of each other; a wrong gradient moves the
        // weights by lr in a wrong direction and the losses apart within a few steps.
        for (step, (f, a)) in fused.iter().zip(&autograd).enumerate() {
            assert!((f - a).abs() <= 1e-4 * a, "step {step}: fused {f} vs autograd {a}");
        }
        assert!(fused.last() < fused.first(), "the loss falls: {fused:?}");
    }

    #[test]
    fn fused_and_autograd_bridge_steps_follow_the_same_loss_trajectory() {
        let mut c = small_config();
        (c.dsm.steps, c.dsm.eval_every) = (20, 20);
        (c.bridge.stages, c.bridge.epochs, c.bridge.steps_per_epoch, c.bridge.cache_trajectories) = (1, 1, 6, 32);
        // A learning rate at which 6 steps move the loss.
        c.bridge.lr = 1e-3;
        let (fused, autograd) = (step_losses(&c, "bridge", true), step_losses(&c, "bridge", false));
        // 6 backward then 6 forward steps; the two runs' DSM stages differ by rounding only
        // (the test above), so the caches and targets agree closely and the losses stay within
        // the same 1e-4 relative as the DSM steps' (measured: 2e-7); the forward phase's (s/g)²
        // weights span orders of magnitude, so a wrong weighting or target is off by O(1).
        assert_eq!(fused.len(), 12);
        for (step, (f, a)) in fused.iter().zip(&autograd).enumerate() {
            assert!((f - a).abs() <= 1e-4 * a, "step {step}: fused {f} vs autograd {a}");
        }
    }

    /// Keeps every checkpoint the trainer hands over.
    struct Checkpoints(Vec<Checkpoint>);

    impl TrainingMonitor for Checkpoints {
        fn progress(&mut self, _: &TrainingProgress) -> ControlFlow {
            ControlFlow::Continue
        }
        fn checkpoint(&mut self, checkpoint: Checkpoint) {
            self.0.push(checkpoint);
        }
    }

    #[test]
    fn a_diverging_bridge_stage_ends_the_bridge_at_the_best_stage_before_it() {
        use ope_core::TransitionModel;
        let whole = dataset();
        let data = EpisodeSplit::new(whole.episode_count(), 0.25, 1).unwrap().select(&whole);
        let mut c = small_config();
        (c.dsm.steps, c.dsm.eval_every, c.checkpoint_every) = (20, 20, 22);
        (c.bridge.stages, c.bridge.epochs, c.bridge.steps_per_epoch, c.bridge.cache_trajectories) = (2, 1, 4, 32);
        let mut saved = Checkpoints(Vec::new());
        train_cdsb(&data, &c, 5, &mut saved, None).unwrap();
        // The checkpoint after 20 DSM steps and 2 bridge steps, with the backward policy's live
        // weights scaled by 1e20: its next forward pass overflows f32, as a diverging stage's does.
        let mut checkpoint = saved.0.into_iter().find(|k| k.step == 22).expect("a checkpoint in stage 1");
        let mut tensors = ope_nn::load_tensors(&checkpoint.weights).unwrap();
        for (name, tensor) in tensors.iter_mut() {
            if name.starts_with("param.bwd.") {
                *tensor = (&*tensor * 1e20).unwrap();
            }
        }
        checkpoint.weights = ope_nn::save_tensors(&tensors).unwrap();
        let diverged = train_cdsb(&data, &c, 5, &mut Checkpoints(Vec::new()), Some(&checkpoint)).unwrap();
        let divergence = &diverged.metrics["bridge_divergence"];
        assert_eq!(
            (divergence["stage"].as_u64(), divergence["direction"].as_str(), divergence["step"].as_u64()),
            (Some(1), Some("backward"), Some(2))
        );
        assert_eq!(diverged.metrics["selected_stage"], 0);
        assert_eq!(diverged.metrics["stages"].as_array().map(Vec::len), Some(1), "only the DSM stage was scored");

        // The model kept is the DSM model: it samples exactly what the same training without
        // bridge stages samples.
        c.bridge.stages = 0;
        let dsm_only = train_cdsb(&data, &c, 5, &mut Checkpoints(Vec::new()), None).unwrap();
        assert!(dsm_only.metrics["bridge_divergence"].is_null());
        let (obs, actions) = (&whole.observations[..8], &whole.actions[..4]);
        let sample =
            |m: &CdsbModel| m.step(obs, actions, &mut stream_rng(9, Stream::Metric, 0)).unwrap().next_observations;
        let kept = sample(&diverged.model);
        assert!(kept.iter().all(|x| x.is_finite()), "{kept:?}");
        assert_eq!(kept, sample(&dsm_only.model));
    }

    #[test]
    fn a_trained_model_bounds_its_denoiser_by_the_training_targets_and_old_models_stay_unbounded() {
        let whole = dataset();
        let data = EpisodeSplit::new(whole.episode_count(), 0.25, 1).unwrap().select(&whole);
        let mut c = small_config();
        (c.dsm.steps, c.dsm.eval_every, c.bridge.stages) = (4, 4, 0);
        let model = train_cdsb(&data, &c, 5, &mut Checkpoints(Vec::new()), None).unwrap().model;
        let bounds = model.norm.denoised_bounds.clone().expect("a trained model has bounds");
        // Without a reference the diffused targets are the standardised residuals.
        let residuals = model.norm.residuals(&data.train.observations, &data.train.next_observations);
        for row in residuals.chunks_exact(2) {
            for j in 0..2 {
                assert!(bounds.low[j] < row[j] && row[j] < bounds.high[j], "{row:?} outside {bounds:?}");
            }
        }
        assert_eq!(model.sampler(), Sampler::new(model.config()).with_denoised_bounds(Some(bounds)));

        // A model stored before the bounds existed loads without them and samples unbounded.
        let (config, weights) = model.to_checkpoint();
        let mut meta: serde_json::Value = serde_json::from_str(&config).unwrap();
        meta["normalizer"].as_object_mut().unwrap().remove("denoised_bounds").expect("the field is stored");
        let old = CdsbModel::from_checkpoint(&meta.to_string(), &weights).unwrap();
        assert_eq!(old.sampler(), Sampler::new(model.config()));
    }

    #[test]
    fn rows_share_times_one_per_stratum() {
        let (t0, mut rng) = (1e-3, stream_rng(1, Stream::Batch, 0));
        // 30 rows in runs of 8: strata of width (1 − t0) / 4, the last run 6 rows long.
        let mut times = BatchTimes::new(30, 8, t0);
        let drawn: Vec<f64> = (0..30).map(|row| times.at(row, &mut rng)).collect();
        for (k, run) in drawn.chunks(8).enumerate() {
            assert!(run.iter().all(|&r| r == run[0]), "run {k} shares one time: {run:?}");
            let (lo, hi) = (t0 + (1.0 - t0) * k as f64 / 4.0, t0 + (1.0 - t0) * (k + 1) as f64 / 4.0);
            assert!(run[0] >= lo && run[0] < hi, "run {k}: {} outside [{lo}, {hi})", run[0]);
        }
        // One row per time: every row its own draw on the whole range.
        let mut times = BatchTimes::new(30, 1, t0);
        let drawn: Vec<f64> = (0..30).map(|row| times.at(row, &mut rng)).collect();
        assert!(drawn.windows(2).all(|w| w[0] != w[1]) && drawn.iter().all(|&r| (t0..1.0).contains(&r)));
    }
}
