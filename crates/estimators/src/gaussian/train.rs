use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use ope_core::{Checkpoint, ControlFlow, Dataset, ModelError, TrainingMonitor, TrainingProgress};
use rand::seq::SliceRandom;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::model::{GaussianModel, GaussianModelState};
use super::net::{bce_with_logits, gaussian_nll, GaussianNet};
use super::normalization::Normalization;
use super::{backend, GaussianConfig};
use crate::optim::{AdamWParams, FusedAdamW};
use crate::seeding::{init_linear_layers, stream_rng, Stream};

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
    /// without a validation split), `examples_per_second`, `wall_time_s`.
    pub metrics: serde_json::Value,
}

/// The JSON state of a training checkpoint.
#[derive(Debug, Serialize, Deserialize)]
struct TrainingState {
    step: u64,
    model: GaussianModelState,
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
            nll += w * gaussian_nll(&out.mean, &out.log_var, &self.y.narrow(0, start, len)?)?.to_scalar::<f32>()? as f64;
            bce += w * bce_with_logits(&out.terminal_logit, &self.done.narrow(0, start, len)?)?.to_scalar::<f32>()? as f64;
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

/// Episode indices of the training and validation splits: a seeded shuffle, the first
/// `⌊fraction · episodes⌋` (at most all but one) to validation.
fn split_episodes(episodes: usize, fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let mut order: Vec<usize> = (0..episodes).collect();
    order.shuffle(&mut stream_rng(seed, Stream::Split, 0));
    let n_val = ((fraction * episodes as f64).floor() as usize).min(episodes - 1);
    let mut train = order.split_off(n_val);
    train.sort_unstable();
    (train, order)
}

fn serialize_varmap(varmap: &VarMap) -> Vec<u8> {
    let data = varmap.data().lock().expect("the VarMap lock is never poisoned");
    safetensors::tensor::serialize(data.iter().map(|(k, v)| (k.as_str(), v.as_tensor())), None)
        .expect("in-memory f32 tensors always serialise")
}

/// Loads checkpoint weights into `varmap`, which must hold exactly the same names and shapes.
fn load_into_varmap(varmap: &mut VarMap, weights: &[u8]) -> Result<(), ModelError> {
    let bad = |m: String| ModelError::Checkpoint(m);
    let tensors = candle_core::safetensors::load_buffer(weights, &Device::Cpu).map_err(|e| bad(format!("weights: {e}")))?;
    let expected = varmap.data().lock().expect("the VarMap lock is never poisoned").len();
    if tensors.len() != expected {
        return Err(bad(format!("weights hold {} tensors, the model has {expected}", tensors.len())));
    }
    varmap.set(tensors.iter()).map_err(|e| bad(format!("weights do not fit the configuration: {e}")))
}

/// Trains a Gaussian dynamics model on `dataset` (see the crate docs for the recipe).
///
/// A `⌊validation_fraction · episodes⌋` share of the episodes (seeded choice) is held out; its
/// NLL + BCE is reported every `eval_every` steps and at the end. Every `checkpoint_every` steps
/// the monitor receives a [`Checkpoint`]; passing it back as `resume` continues from its step
/// with its weights and normalisation. Mini-batches are a function of `(seed, step)`, so a resumed
/// run sees the same batches as an uninterrupted one; the AdamW moments restart from zero.
pub fn train_gaussian(
    dataset: &Dataset,
    config: &GaussianConfig,
    validation_fraction: f64,
    seed: u64,
    monitor: &mut dyn TrainingMonitor,
    resume: Option<&Checkpoint>,
) -> Result<TrainedGaussian, ModelError> {
    config.validate()?;
    if !(0.0..1.0).contains(&validation_fraction) {
        return Err(ModelError::InvalidConfig(format!("validation_fraction must be in [0, 1) (got {validation_fraction})")));
    }
    check_dataset(dataset)?;
    let started = Instant::now();
    let (od, ad) = (dataset.observation_dim, dataset.action_dim);
    let (train_eps, val_eps) = split_episodes(dataset.episode_count(), validation_fraction, seed);
    let train = dataset.select_episodes(&train_eps);
    let validation = dataset.select_episodes(&val_eps);
    if train.is_empty() {
        return Err(ModelError::Shape("the training split holds no steps (its episodes are empty)".into()));
    }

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
        None => Normalization::fit(&train, dataset),
    };
    let model_state = GaussianModelState::new(od, ad, config.clone(), normalization);

    let device = Device::Cpu;
    let mut varmap = VarMap::new();
    let net = GaussianNet::new(config, od + ad, od + 1, VarBuilder::from_varmap(&varmap, DType::F32, &device)).map_err(backend)?;
    let start_step = match (&resumed, resume) {
        (Some(state), Some(cp)) => {
            load_into_varmap(&mut varmap, &cp.weights)?;
            state.step
        }
        _ => {
            init_linear_layers(&varmap, &mut stream_rng(seed, Stream::Init, 0)).map_err(backend)?;
            0
        }
    };
    let params = AdamWParams::new(config.learning_rate, config.weight_decay);
    let mut optimizer = FusedAdamW::new(varmap.all_vars(), params).map_err(backend)?;
    let train_t = SplitTensors::new(&train, &model_state.normalization, &device).map_err(backend)?;
    let val_t = match validation.is_empty() {
        true => None,
        false => Some(SplitTensors::new(&validation, &model_state.normalization, &device).map_err(backend)?),
    };

    let (mut loss_sum, mut loss_count, mut last_train_loss) = (0.0, 0u64, f64::NAN);
    let mut last_validation: Option<(f64, f64)> = None;
    for step in start_step..config.steps {
        // 1. A uniform mini-batch, drawn from an RNG keyed by the step.
        let mut rng = stream_rng(seed, Stream::Batch, step);
        let idx: Vec<u32> = (0..config.batch_size).map(|_| rng.random_range(0..train_t.rows as u32)).collect();
        // 2. NLL of the residual and reward plus BCE of termination; one AdamW step.
        let loss = (|| -> candle_core::Result<f32> {
            let idx = Tensor::from_vec(idx, config.batch_size, &device)?;
            let out = net.forward(&train_t.x.index_select(&idx, 0)?)?;
            let nll = gaussian_nll(&out.mean, &out.log_var, &train_t.y.index_select(&idx, 0)?)?;
            let bce = bce_with_logits(&out.terminal_logit, &train_t.done.index_select(&idx, 0)?)?;
            let loss = (nll + bce)?;
            optimizer.backward_step(&loss)?;
            loss.to_scalar::<f32>()
        })()
        .map_err(backend)?;
        let done = step + 1;
        if !loss.is_finite() {
            return Err(ModelError::Numeric(format!("the training loss is {loss} at step {done}")));
        }
        loss_sum += loss as f64;
        loss_count += 1;

        // 3. Reports and snapshots.
        if done % config.eval_every == 0 || done == config.steps {
            last_train_loss = loss_sum / loss_count as f64;
            (loss_sum, loss_count) = (0.0, 0);
            last_validation = val_t.as_ref().map(|v| v.losses(&net)).transpose().map_err(backend)?;
            let progress = TrainingProgress {
                stage: STAGE.into(),
                step: done,
                total_steps: config.steps,
                train_loss: last_train_loss,
                validation_loss: last_validation.map(|(nll, bce)| nll + bce),
            };
            if monitor.progress(&progress) == ControlFlow::Stop {
                return Err(ModelError::Cancelled);
            }
        }
        if done % config.checkpoint_every == 0 {
            let state = TrainingState { step: done, model: model_state.clone() };
            monitor.checkpoint(Checkpoint {
                step: done,
                weights: serialize_varmap(&varmap),
                state: serde_json::to_string(&state).expect("the training state is plain data"),
            });
        }
    }

    let wall = started.elapsed().as_secs_f64();
    let trained_steps = config.steps.saturating_sub(start_step);
    let metrics = serde_json::json!({
        "steps": config.steps,
        "resumed_from_step": start_step,
        "train_transitions": train.len(),
        "validation_transitions": validation.len(),
        "final_train_loss": if last_train_loss.is_finite() { Some(last_train_loss) } else { None },
        "validation_nll": last_validation.map(|v| v.0),
        "validation_bce": last_validation.map(|v| v.1),
        "examples_per_second": (trained_steps as f64 * config.batch_size as f64) / wall,
        "wall_time_s": wall,
    });
    let tensors: HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .expect("the VarMap lock is never poisoned")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    Ok(TrainedGaussian { model: GaussianModel::from_parts(model_state, tensors)?, metrics })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_keeps_at_least_one_training_episode() {
        let (train, val) = split_episodes(10, 0.2, 1);
        assert_eq!((train.len(), val.len()), (8, 2));
        assert!(val.iter().all(|v| !train.contains(v)));
        assert_eq!(split_episodes(10, 0.2, 1), (train, val));
        assert_eq!(split_episodes(1, 0.5, 1).1.len(), 0);
    }
}
