use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use ope_core::seeding::{stream_rng, Stream};
use ope_core::{Checkpoint, Dataset, ModelError, TrainingMonitor};
use ope_nn::{
    backend, bce_with_logits, due, init_seeded, load_tensors, save_tensors, AdamW, HeldOutCalibration, PlattScaling,
    ProgressLog, StratifiedBatches, Trainable, TrainingData,
};
use serde::{Deserialize, Serialize};

use crate::model::{GaussianModel, GaussianModelState};
use crate::net::{gaussian_nll, weighted_gaussian_nll, GaussianNet};
use crate::normalization::Normalization;
use crate::GaussianConfig;

/// Stage name in progress reports.
const STAGE: &str = "dynamics";
/// Rows per validation forward pass, to bound activation memory on large validation sets.
const VALIDATION_CHUNK: usize = 8192;
/// Weight of the Platt scaling's prior (see [`ope_nn::PlattScaling::fit`]).
const PLATT_PRIOR: f64 = 1.0;

/// A trained model and what its training measured.
#[derive(Debug)]
pub struct TrainedGaussian {
    /// The trained model.
    pub model: GaussianModel,
    /// Training summary: `steps`, `resumed_from_step`, `train_transitions`,
    /// `validation_transitions`, `final_train_loss`, `validation_nll`, `validation_bce` (null
    /// without a validation split), `termination` (the termination logit's validation scores and
    /// calibration, [`ope_nn::HeldOutCalibration`]; null without a validation split or without
    /// terminal steps), `training_examples` (rows trained on in this run),
    /// `examples_per_second`, `wall_time_s`.
    pub metrics: serde_json::Value,
}

/// The JSON state of a training checkpoint.
#[derive(Debug, Serialize, Deserialize)]
struct TrainingState {
    step: u64,
    model: GaussianModelState,
    /// AdamW steps taken (its moments are in the weights blob).
    optimizer_steps: u64,
}

/// Standardised inputs, targets and termination labels of one split, as tensors.
struct SplitTensors {
    x: Tensor,
    y: Tensor,
    done: Tensor,
    /// The termination labels on the host, for the batches and the calibration.
    labels: Vec<f32>,
    rows: usize,
}

impl SplitTensors {
    fn new(data: &Dataset, norm: &Normalization, device: &Device) -> candle_core::Result<Self> {
        let (x, y, done) = norm.standardize(data);
        let rows = data.len();
        Ok(SplitTensors {
            x: Tensor::from_vec(x, (rows, data.observation_dim + data.action_dim), device)?,
            y: Tensor::from_vec(y, (rows, data.observation_dim + 1), device)?,
            done: Tensor::from_vec(done.clone(), (rows, 1), device)?,
            labels: done,
            rows,
        })
    }

    /// Mean Gaussian NLL per target value and mean BCE over all rows.
    fn losses(&self, net: &GaussianNet) -> candle_core::Result<(f64, f64)> {
        let (mut nll, mut bce) = (0.0, 0.0);
        for start in (0..self.rows).step_by(VALIDATION_CHUNK) {
            let len = VALIDATION_CHUNK.min(self.rows - start);
            let out = net.forward(&self.x.narrow(0, start, len)?)?;
            let w = len as f64 / self.rows as f64;
            nll +=
                w * gaussian_nll(&out.mean, &out.log_var, &self.y.narrow(0, start, len)?)?.to_scalar::<f32>()? as f64;
            bce +=
                w * bce_with_logits(&out.terminal_logit, &self.done.narrow(0, start, len)?)?.to_scalar::<f32>()? as f64;
        }
        Ok((nll, bce))
    }

    /// The termination logits of every row.
    fn terminal_logits(&self, net: &GaussianNet) -> candle_core::Result<Vec<f32>> {
        let mut logits = Vec::with_capacity(self.rows);
        for start in (0..self.rows).step_by(VALIDATION_CHUNK) {
            let len = VALIDATION_CHUNK.min(self.rows - start);
            logits.extend(net.forward(&self.x.narrow(0, start, len)?)?.terminal_logit.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(logits)
    }
}

fn check_dataset(d: &Dataset) -> Result<(), ModelError> {
    let (n, od, ad) = (d.len(), d.observation_dim, d.action_dim);
    if n == 0 || od == 0 || ad == 0 {
        return Err(ModelError::Shape(format!("the dataset needs steps and non-empty observations and actions (steps {n}, observation_dim {od}, action_dim {ad})")));
    }
    let columns = [
        ("observations", d.observations.len(), n * od),
        ("actions", d.actions.len(), n * ad),
        ("next_observations", d.next_observations.len(), n * od),
        ("terminals", d.terminals.len(), n),
    ];
    for (name, got, want) in columns {
        if got != want {
            return Err(ModelError::Shape(format!("dataset column `{name}` has {got} values, expected {want}")));
        }
    }
    Ok(())
}

/// Trains a Gaussian dynamics model on `data.train` (see the crate docs for the recipe).
///
/// The NLL + BCE on `data.validation` is reported every `eval_every` steps and at the end; the
/// clipping ranges come from `data.full`. Every `checkpoint_every` steps the monitor receives a
/// [`Checkpoint`]; passing it back as `resume` continues from its step with its weights,
/// optimiser moments and normalisation. Mini-batches are a function of `(seed, step)`, so a
/// resumed run continues exactly as an uninterrupted one.
pub fn train_gaussian(
    data: &TrainingData,
    config: &GaussianConfig,
    seed: u64,
    monitor: &mut dyn TrainingMonitor,
    resume: Option<&Checkpoint>,
) -> Result<TrainedGaussian, ModelError> {
    config.validate()?;
    let (train, validation) = (&data.train, &data.validation);
    check_dataset(train)?;
    let started = Instant::now();
    let (od, ad) = (train.observation_dim, train.action_dim);

    let resumed = resume.map(|cp| -> Result<TrainingState, ModelError> {
        let state: TrainingState =
            serde_json::from_str(&cp.state).map_err(|e| ModelError::Checkpoint(format!("training state: {e}")))?;
        state.model.check()?;
        if (state.model.observation_dim, state.model.action_dim) != (od, ad) {
            return Err(ModelError::Shape(format!(
                "the checkpoint is for {}/{} observation/action dimensions, the dataset has {od}/{ad}",
                state.model.observation_dim, state.model.action_dim
            )));
        }
        Ok(state)
    });
    let resumed = resumed.transpose()?;
    let normalization = match &resumed {
        Some(state) => state.model.normalization.clone(),
        None => Normalization::fit(train, data.full),
    };
    let model_state = GaussianModelState::new(od, ad, config.clone(), normalization);

    let device = Device::Cpu;
    let varmap = VarMap::new();
    let net = GaussianNet::new(config, od + ad, od + 1, VarBuilder::from_varmap(&varmap, DType::F32, &device))
        .map_err(backend)?;
    init_seeded(&varmap, "", &[], &mut stream_rng(seed, Stream::Init, 0))?;
    let mut optimizer = Trainable::new(&varmap, &[""], AdamW::new(config.weight_decay))?;
    let start_step = match (&resumed, resume) {
        (Some(state), Some(cp)) => {
            optimizer.restore(&load_tensors(&cp.weights)?)?;
            optimizer.steps = state.optimizer_steps;
            state.step
        }
        _ => 0,
    };
    let train_t = SplitTensors::new(train, &model_state.normalization, &device).map_err(backend)?;
    let val_t = match validation.is_empty() {
        true => None,
        false => Some(SplitTensors::new(validation, &model_state.normalization, &device).map_err(backend)?),
    };

    let mut log = ProgressLog::new(config.steps);
    let mut last_validation: Option<(f64, f64)> = None;
    let batches = StratifiedBatches::new(&train_t.labels, config.batch_size, config.terminal_share);
    for step in start_step..config.steps {
        // 1. A mini-batch (terminal rows at their share), drawn from an RNG keyed by the step.
        let (idx, weights) = batches.draw(&mut stream_rng(seed, Stream::Batch, step));
        // 2. NLL of the residual and reward, weighted back to the data's distribution, plus the
        //    unweighted BCE of termination (the terminal rows at their batch share, so that they
        //    weigh in the trunk's features; the prior correction below restores the level).
        let loss = (|| -> candle_core::Result<Tensor> {
            let idx =
                Tensor::from_vec(idx.into_iter().map(|i| i as u32).collect::<Vec<_>>(), config.batch_size, &device)?;
            let w = Tensor::from_vec(weights, (config.batch_size, 1), &device)?;
            let out = net.forward(&train_t.x.index_select(&idx, 0)?)?;
            let nll = weighted_gaussian_nll(&out.mean, &out.log_var, &train_t.y.index_select(&idx, 0)?, &w)?;
            let bce = bce_with_logits(&out.terminal_logit, &train_t.done.index_select(&idx, 0)?)?;
            nll + bce
        })()
        .map_err(backend)?;
        let value = loss.to_scalar::<f32>().map_err(backend)? as f64;
        let done = step + 1;
        log.record(monitor, STAGE, done, value, config.batch_size)?;
        optimizer.step(&loss, config.learning_rate)?;

        // 3. Reports and snapshots.
        if due(done, config.eval_every) || done == config.steps {
            last_validation = val_t.as_ref().map(|v| v.losses(&net)).transpose().map_err(backend)?;
            log.report(monitor, STAGE, done, last_validation.map(|(nll, bce)| nll + bce))?;
        }
        if due(done, config.checkpoint_every) {
            let state = TrainingState { step: done, model: model_state.clone(), optimizer_steps: optimizer.steps };
            let mut tensors = HashMap::new();
            optimizer.save(&mut tensors)?;
            monitor.checkpoint(Checkpoint {
                step: done,
                weights: save_tensors(&tensors)?,
                state: serde_json::to_string(&state).expect("the training state is plain data"),
            });
        }
    }

    // The termination logit: the batches' prior shift taken out, then Platt-scaled on the
    // validation episodes (rows in episode order) where that helps out of sample.
    let mut model_state = model_state;
    let shift = batches.prior_shift();
    let prior_corrected = PlattScaling { a: 1.0, b: -shift };
    model_state.normalization.terminal_calibration = (shift != 0.0).then_some(prior_corrected);
    let termination = match &val_t {
        Some(v) if model_state.normalization.terminal_seen => {
            let logits: Vec<f32> =
                v.terminal_logits(&net).map_err(backend)?.into_iter().map(|z| z - shift as f32).collect();
            let fit = HeldOutCalibration::fit(&logits, &v.labels, config.calibrate_termination, PLATT_PRIOR);
            if let Some(c) = fit.calibration {
                // σ(a (z − shift) + b): one affine map of the raw logit.
                model_state.normalization.terminal_calibration = Some(PlattScaling { a: c.a, b: c.b - c.a * shift });
            }
            Some(fit)
        }
        _ => None,
    };

    let wall = started.elapsed().as_secs_f64();
    let metrics = serde_json::json!({
        "steps": config.steps,
        "resumed_from_step": start_step,
        "train_transitions": train.len(),
        "validation_transitions": validation.len(),
        "final_train_loss": log.last_train_loss(),
        "validation_nll": last_validation.map(|v| v.0),
        "validation_bce": last_validation.map(|v| v.1),
        "termination": termination,
        "training_examples": log.examples(),
        "examples_per_second": log.examples() as f64 / wall,
        "wall_time_s": wall,
    });
    Ok(TrainedGaussian { model: GaussianModel::from_parts(model_state, optimizer.averaged())?, metrics })
}
