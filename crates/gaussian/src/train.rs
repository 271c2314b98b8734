use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use ope_core::seeding::{stream_rng, Stream};
use ope_core::{Checkpoint, Dataset, ModelError, TrainingMonitor};
use ope_nn::{
    backend, bce_with_logits, due, init_seeded, load_tensors, save_tensors, AdamW, ProgressLog, Trainable, TrainingData,
};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::model::{GaussianModel, GaussianModelState};
use crate::net::{gaussian_nll, GaussianNet};
use crate::normalization::Normalization;
use crate::GaussianConfig;

/// Stage name in progress reports.
const STAGE: &str = "dynamics";
/// Rows per validation forward pass, to bound activation memory on large validation sets.
const VALIDATION_CHUNK: usize = 8192;

/// A trained model and what its training measured.
#[derive(Debug)]
pub struct TrainedGaussian {
    /// The trained model.
    pub model: GaussianModel,
    /// Training summary: `steps`, `resumed_from_step`, `train_transitions`,
    /// `validation_transitions`, `final_train_loss`, `validation_nll`, `validation_bce` (null
    /// without a validation split), `training_examples` (rows trained on in this run),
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
    rows: usize,
}

impl SplitTensors {
    fn new(data: &Dataset, norm: &Normalization, device: &Device) -> candle_core::Result<Self> {
        let (x, y, done) = norm.standardize(data);
        let rows = data.len();
        Ok(SplitTensors {
            x: Tensor::from_vec(x, (rows, data.observation_dim + data.action_dim), device)?,
            y: Tensor::from_vec(y, (rows, data.observation_dim + 1), device)?,
            done: Tensor::from_vec(done, (rows, 1), device)?,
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
    for step in start_step..config.steps {
        // 1. A uniform mini-batch, drawn from an RNG keyed by the step.
        let mut rng = stream_rng(seed, Stream::Batch, step);
        let idx: Vec<u32> = (0..config.batch_size).map(|_| rng.random_range(0..train_t.rows as u32)).collect();
        // 2. NLL of the residual and reward plus BCE of termination; one AdamW step.
        let loss = (|| -> candle_core::Result<Tensor> {
            let idx = Tensor::from_vec(idx, config.batch_size, &device)?;
            let out = net.forward(&train_t.x.index_select(&idx, 0)?)?;
            let nll = gaussian_nll(&out.mean, &out.log_var, &train_t.y.index_select(&idx, 0)?)?;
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

    let wall = started.elapsed().as_secs_f64();
    let metrics = serde_json::json!({
        "steps": config.steps,
        "resumed_from_step": start_step,
        "train_transitions": train.len(),
        "validation_transitions": validation.len(),
        "final_train_loss": log.last_train_loss(),
        "validation_nll": last_validation.map(|v| v.0),
        "validation_bce": last_validation.map(|v| v.1),
        "training_examples": log.examples(),
        "examples_per_second": log.examples() as f64 / wall,
        "wall_time_s": wall,
    });
    Ok(TrainedGaussian { model: GaussianModel::from_parts(model_state, optimizer.averaged())?, metrics })
}
