use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use ope_core::seeding::{stream_rng, Stream};
use ope_core::{Checkpoint, Dataset, MlpPolicy, ModelError, Policy, TrainingMonitor};
use ope_nn::{backend, column_moments, due, init_seeded, load_tensors, save_tensors, AdamW, ProgressLog, Trainable};
use ope_nn::{TrainingData, CONSTANT_COLUMN_STD};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::model::{FqeModel, FqeModelState, QScale};
use crate::net::{FrozenQNet, QNet, OUTPUT};
use crate::FqeConfig;

/// Stage name in progress reports.
const STAGE: &str = "fitted-q";
/// Validation transitions scored at each report (a fixed draw).
const VALIDATION_ROWS: usize = 2048;
/// Key prefix of the target network's weights in a checkpoint.
const TARGET_PREFIX: &str = "target.";

/// A trained Q-function and what its training measured.
#[derive(Debug)]
pub struct TrainedFqe {
    /// The trained model.
    pub model: FqeModel,
    /// Training summary: `steps`, `resumed_from_step`, `train_transitions`,
    /// `validation_transitions`, `final_train_loss` and `validation_td_loss` (mean squared TD error
    /// in per-step reward standard deviations; the latter null without a validation split),
    /// `target_updates`, `policy_digest`, `horizon`, `gamma`, `training_examples`,
    /// `examples_per_second`, `wall_time_s`.
    pub metrics: serde_json::Value,
}

/// The JSON state of a training checkpoint.
#[derive(Debug, Serialize, Deserialize)]
struct TrainingState {
    step: u64,
    model: FqeModelState,
    /// AdamW steps taken (its moments are in the weights blob, the target network beside them).
    optimizer_steps: u64,
}

fn check_dataset(d: &Dataset, policy: &MlpPolicy) -> Result<(), ModelError> {
    let (n, od, ad) = (d.len(), d.observation_dim, d.action_dim);
    if n == 0 {
        return Err(ModelError::Shape("the training episodes hold no steps".into()));
    }
    if (policy.observation_dim(), policy.action_dim()) != (od, ad) {
        return Err(ModelError::Shape(format!(
            "the target policy is for {}/{} observation/action dimensions, the dataset has {od}/{ad}",
            policy.observation_dim(),
            policy.action_dim()
        )));
    }
    Ok(())
}

/// Standardisation from the training steps; the Q bounds from every logged step.
fn fit_scale(train: &Dataset, full: &Dataset) -> QScale {
    let (od, ad) = (train.observation_dim, train.action_dim);
    let (observation_mean, observation_std) = column_moments(od, train.len(), |i, j| train.observations[i * od + j]);
    let (action_mean, action_std) = column_moments(ad, train.len(), |i, j| train.actions[i * ad + j]);
    let (reward_mean, reward_std) = column_moments(1, train.len(), |i, _| train.rewards[i]);
    let (mut low, mut high) = full
        .rewards
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &r| (lo.min(r as f64), hi.max(r as f64)));
    if full.terminals.iter().any(|&t| t) {
        // After a terminal step every reward is 0.
        (low, high) = (low.min(0.0), high.max(0.0));
    }
    let reward_scale = (reward_std[0] as f64).max(CONSTANT_COLUMN_STD);
    QScale {
        observation_mean,
        observation_std,
        action_mean,
        action_std,
        reward_center: reward_mean[0] as f64,
        reward_scale,
        per_step_low: low,
        per_step_high: high,
    }
}

/// One mini-batch of Bellman targets: network inputs and standardised targets.
struct Batch {
    inputs: Vec<f32>,
    targets: Vec<f32>,
}

/// Builds the inputs and the clipped, standardised targets `y = r + γ · mean_k Q_target(s', a'_k,
/// h − 1)` of the transitions `rows` with `h` remaining steps each; a terminal step or `h = 1`
/// bootstraps nothing. Next actions come from `policy` with `rng`.
#[allow(clippy::too_many_arguments)]
fn bellman_batch(
    data: &Dataset,
    rows: &[usize],
    remaining: &[u32],
    config: &FqeConfig,
    scale: &QScale,
    target: &FrozenQNet,
    policy: &mut MlpPolicy,
    rng: &mut dyn rand::RngCore,
) -> Result<Batch, ModelError> {
    let (od, ad, horizon, gamma) = (data.observation_dim, data.action_dim, config.horizon, config.gamma);
    let k = config.next_action_samples;
    let mut inputs = Vec::with_capacity(rows.len() * (od + ad + 1));
    let mut boot = Vec::new();
    let mut next_obs = Vec::new();
    for (j, (&i, &h)) in rows.iter().zip(remaining).enumerate() {
        scale.push_input(data.observation(i), data.action(i), h, horizon, &mut inputs);
        if !data.terminals[i] && h > 1 {
            boot.push(j);
            for _ in 0..k {
                next_obs.extend_from_slice(data.next_observation(i));
            }
        }
    }
    let mut bootstrap = vec![0.0f64; rows.len()];
    if !boot.is_empty() {
        let next_actions = policy.act(&next_obs, rng).map_err(|e| ModelError::Shape(format!("target policy: {e}")))?;
        let mut x = Vec::with_capacity(boot.len() * k * (od + ad + 1));
        for (b, &j) in boot.iter().enumerate() {
            for s in 0..k {
                let r = b * k + s;
                let (obs, act) = (&next_obs[r * od..(r + 1) * od], &next_actions[r * ad..(r + 1) * ad]);
                scale.push_input(obs, act, remaining[j] - 1, horizon, &mut x);
            }
        }
        let f = target.forward(&x, boot.len() * k);
        for (b, &j) in boot.iter().enumerate() {
            let steps = QScale::steps_sum(gamma, remaining[j] - 1);
            let mean = f[b * k..(b + 1) * k].iter().map(|&f| scale.per_step(f)).sum::<f64>() / k as f64;
            bootstrap[j] = steps * mean;
        }
    }
    let targets = rows
        .iter()
        .zip(remaining)
        .zip(&bootstrap)
        .map(|((&i, &h), &next)| {
            let y = data.rewards[i] as f64 + gamma * next;
            let s = QScale::steps_sum(gamma, h);
            scale.standardise(y.clamp(s * scale.per_step_low, s * scale.per_step_high), gamma, h)
        })
        .collect();
    Ok(Batch { inputs, targets })
}

fn mse(net: &QNet, batch: &Batch, device: &Device) -> candle_core::Result<Tensor> {
    let n = batch.targets.len();
    let x = Tensor::from_slice(&batch.inputs, (n, batch.inputs.len() / n), device)?;
    let y = Tensor::from_slice(&batch.targets, (n, 1), device)?;
    (net.forward(&x)? - y)?.sqr()?.mean_all()
}

/// Fits `Q^π(s, a, h)` of `config.policy` on `data.train` by fitted Q evaluation (see the crate
/// docs). The mean squared TD error on a fixed draw of `data.validation` is reported every
/// `eval_every` steps and at the end; the Q bounds come from `data.full`. Every
/// `checkpoint_every` steps the monitor receives a [`Checkpoint`] (weights, optimiser moments,
/// target network, scales); passing it back as `resume` continues exactly as an uninterrupted run,
/// since every draw is a function of `(seed, step)`.
pub fn train_fqe(
    data: &TrainingData,
    config: &FqeConfig,
    seed: u64,
    monitor: &mut dyn TrainingMonitor,
    resume: Option<&Checkpoint>,
) -> Result<TrainedFqe, ModelError> {
    config.validate()?;
    let (train, validation) = (&data.train, &data.validation);
    check_dataset(train, config.target())?;
    let started = Instant::now();
    let (od, ad) = (train.observation_dim, train.action_dim);
    let input_dim = od + ad + 1;

    let resumed = resume
        .map(|cp| -> Result<TrainingState, ModelError> {
            let state: TrainingState =
                serde_json::from_str(&cp.state).map_err(|e| ModelError::Checkpoint(format!("training state: {e}")))?;
            state.model.check()?;
            if state.model.config != *config || (state.model.observation_dim, state.model.action_dim) != (od, ad) {
                return Err(ModelError::Checkpoint(
                    "the checkpoint belongs to another configuration or dataset".into(),
                ));
            }
            Ok(state)
        })
        .transpose()?;
    let model_state = match &resumed {
        Some(state) => state.model.clone(),
        None => FqeModelState::new(od, ad, config.clone(), fit_scale(train, data.full)),
    };
    let scale = &model_state.scale;

    let device = Device::Cpu;
    let varmap = VarMap::new();
    let net = QNet::new(
        &config.hidden_sizes,
        config.layer_norm,
        input_dim,
        VarBuilder::from_varmap(&varmap, DType::F32, &device),
    )
    .map_err(backend)?;
    init_seeded(&varmap, "", &[OUTPUT], &mut stream_rng(seed, Stream::Init, 0))?;
    let params = AdamW { grad_clip: config.grad_clip, ..AdamW::new(config.weight_decay) };
    let mut optimizer = Trainable::new(&varmap, &[""], params)?;
    let (start_step, mut target_weights) = match (&resumed, resume) {
        (Some(state), Some(cp)) => {
            let saved = load_tensors(&cp.weights)?;
            optimizer.restore(&saved)?;
            optimizer.steps = state.optimizer_steps;
            let target_tensors: HashMap<String, Tensor> = saved
                .iter()
                .filter_map(|(k, v)| k.strip_prefix(TARGET_PREFIX).map(|k| (k.to_string(), v.clone())))
                .collect();
            (state.step, target_tensors)
        }
        _ => (0, optimizer.averaged()),
    };
    let mut target = FrozenQNet::new(&config.hidden_sizes, config.layer_norm, input_dim, &target_weights)?;

    let mut policy = config.target().clone();
    let horizon = config.horizon;
    // A fixed draw of validation transitions, remaining steps and next actions.
    let validation_draw = (!validation.is_empty()).then(|| {
        let mut rng = stream_rng(seed, Stream::Validation, 0);
        let rows: Vec<usize> =
            (0..VALIDATION_ROWS.min(validation.len())).map(|_| rng.random_range(0..validation.len())).collect();
        let remaining: Vec<u32> = rows.iter().map(|_| rng.random_range(1..=horizon)).collect();
        (rows, remaining)
    });
    let validation_loss = |target: &FrozenQNet, policy: &mut MlpPolicy| -> Result<Option<f64>, ModelError> {
        let Some((rows, remaining)) = &validation_draw else { return Ok(None) };
        let mut rng = stream_rng(seed, Stream::Metric, 0);
        let batch = bellman_batch(validation, rows, remaining, config, scale, target, policy, &mut rng)?;
        Ok(Some(mse(&net, &batch, &device).and_then(|l| l.to_scalar::<f32>()).map_err(backend)? as f64))
    };

    let mut log = ProgressLog::new(config.steps);
    let mut last_validation = None;
    let mut target_updates = 0u64;
    for step in start_step..config.steps {
        // 1. Uniform transitions and remaining horizons, drawn from an RNG keyed by the step.
        let mut rng = stream_rng(seed, Stream::Batch, step);
        let rows: Vec<usize> = (0..config.batch_size).map(|_| rng.random_range(0..train.len())).collect();
        let remaining: Vec<u32> = rows.iter().map(|_| rng.random_range(1..=horizon)).collect();
        // 2. Bellman targets from the target network, then one AdamW step on the squared error.
        let batch = bellman_batch(train, &rows, &remaining, config, scale, &target, &mut policy, &mut rng)?;
        let loss = mse(&net, &batch, &device).map_err(backend)?;
        let value = loss.to_scalar::<f32>().map_err(backend)? as f64;
        let done = step + 1;
        log.record(monitor, STAGE, done, value, config.batch_size)?;
        optimizer.step(&loss, config.learning_rate)?;

        // 3. The target network follows the online one periodically.
        if due(done, config.target_update_every) {
            target_weights = optimizer.averaged();
            target = FrozenQNet::new(&config.hidden_sizes, config.layer_norm, input_dim, &target_weights)?;
            target_updates += 1;
        }
        // 4. Reports and snapshots.
        if due(done, config.eval_every) || done == config.steps {
            last_validation = validation_loss(&target, &mut policy)?;
            log.report(monitor, STAGE, done, last_validation)?;
        }
        if due(done, config.checkpoint_every) {
            let state = TrainingState { step: done, model: model_state.clone(), optimizer_steps: optimizer.steps };
            let mut tensors = HashMap::new();
            optimizer.save(&mut tensors)?;
            for (k, v) in &target_weights {
                tensors.insert(format!("{TARGET_PREFIX}{k}"), v.clone());
            }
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
        "validation_td_loss": last_validation,
        "target_updates": target_updates,
        "policy_digest": model_state.policy_digest,
        "horizon": config.horizon,
        "gamma": config.gamma,
        "training_examples": log.examples(),
        "examples_per_second": log.examples() as f64 / wall,
        "wall_time_s": wall,
    });
    Ok(TrainedFqe { model: FqeModel::from_parts(model_state, optimizer.averaged())?, metrics })
}
