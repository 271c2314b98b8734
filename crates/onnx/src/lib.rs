//! Target policies given as ONNX models, run in-process by tract (pure Rust: no runtime to
//! download or link).
//!
//! The graph maps a float32 `[N, observation_dim]` batch of observations to the float32
//! `[N, action_dim]` pre-noise action means: what `torch.onnx.export` writes for a PyTorch module
//! `observations -> means` with a dynamic batch axis. The policy then adds Gaussian noise of
//! `noise_std` and clips to the action bounds, exactly as an inline MLP policy does, so that the
//! same policy has the same actions whichever way it is sent.

use ope_core::{Policy, PolicyError};
use rand::rngs::StdRng;
use rand::RngCore;
use rand_distr::{Distribution, StandardNormal};
use sha2::{Digest, Sha256};
use tract_onnx::prelude::*;
use tract_onnx::tract_hir::infer::Factoid;

/// Why an ONNX model cannot be a policy.
#[derive(Debug, thiserror::Error)]
pub enum OnnxPolicyError {
    /// The bytes are not an ONNX model tract can load and optimise.
    #[error("the ONNX model could not be loaded: {0}")]
    Load(String),
    /// The graph does not have the one input and one output of a policy.
    #[error("the ONNX model has {inputs} inputs and {outputs} outputs; a policy has one of each ([N, observation_dim] observations to [N, action_dim] action means)")]
    Arity {
        /// Graph inputs.
        inputs: usize,
        /// Graph outputs.
        outputs: usize,
    },
    /// The input's shape does not give the observation dimension.
    #[error("the ONNX model's input must be [N, observation_dim] with a fixed observation_dim: {0}")]
    InputShape(String),
    /// Running the graph on a probe batch failed or gave the wrong shape.
    #[error(
        "the ONNX model does not map [N, {observation_dim}] observations to [N, action_dim] action means: {reason}"
    )]
    Output {
        /// The input's observation dimension.
        observation_dim: usize,
        /// What went wrong.
        reason: String,
    },
    /// The noise or bounds do not fit the model's actions.
    #[error("{field} has {got} values, but the ONNX model outputs {action_dim} actions")]
    Length {
        /// `noise_std`, `action_low` or `action_high`.
        field: &'static str,
        /// Its length.
        got: usize,
        /// The model's action dimension.
        action_dim: usize,
    },
    /// A noise scale or bound is unusable.
    #[error("{0}")]
    Parameter(String),
}

impl From<OnnxPolicyError> for PolicyError {
    fn from(e: OnnxPolicyError) -> Self {
        PolicyError::Invalid(e.to_string())
    }
}

type Plan = TypedSimplePlan<TypedModel>;

/// An ONNX model of the action mean, with Gaussian noise and action bounds.
#[derive(Debug, Clone)]
pub struct OnnxPolicy {
    plan: Arc<Plan>,
    observation_dim: usize,
    noise_std: Vec<f64>,
    action_low: Vec<f64>,
    action_high: Vec<f64>,
    digest: String,
}

impl OnnxPolicy {
    /// Loads and checks the model in `bytes` (an `.onnx` file). Empty `noise_std` means a
    /// deterministic policy; empty bounds mean none.
    pub fn from_bytes(
        bytes: &[u8],
        noise_std: Vec<f64>,
        action_low: Vec<f64>,
        action_high: Vec<f64>,
    ) -> Result<OnnxPolicy, OnnxPolicyError> {
        let load = |e: TractError| OnnxPolicyError::Load(format!("{e:#}"));
        let model = tract_onnx::onnx().model_for_read(&mut &bytes[..]).map_err(load)?;
        let (inputs, outputs) = (model.inputs.len(), model.outputs.len());
        if inputs != 1 || outputs != 1 {
            return Err(OnnxPolicyError::Arity { inputs, outputs });
        }
        let observation_dim = observation_dim(model.input_fact(0).map_err(load)?)?;
        let batch = model.symbols.sym("N");
        let model = model
            .with_input_fact(0, f32::fact([batch.to_dim(), observation_dim.to_dim()]).into())
            .and_then(|m| m.into_optimized())
            .and_then(|m| m.into_runnable())
            .map_err(load)?;
        let mut policy = OnnxPolicy {
            plan: Arc::new(model),
            observation_dim,
            noise_std: Vec::new(),
            action_low: Vec::new(),
            action_high: Vec::new(),
            digest: hex::encode(Sha256::digest(bytes)),
        };
        let probe = policy
            .means(&vec![0.0; 2 * observation_dim], 2)
            .map_err(|reason| OnnxPolicyError::Output { observation_dim, reason })?;
        let action_dim = probe.len() / 2;
        let or = |v: Vec<f64>, fill: f64| if v.is_empty() { vec![fill; action_dim] } else { v };
        policy.noise_std = or(noise_std, 0.0);
        policy.action_low = or(action_low, f64::NEG_INFINITY);
        policy.action_high = or(action_high, f64::INFINITY);
        for (field, v) in
            [("noise_std", &policy.noise_std), ("action_low", &policy.action_low), ("action_high", &policy.action_high)]
        {
            if v.len() != action_dim {
                return Err(OnnxPolicyError::Length { field, got: v.len(), action_dim });
            }
        }
        if let Some(j) = policy.noise_std.iter().position(|s| !(s.is_finite() && *s >= 0.0)) {
            return Err(OnnxPolicyError::Parameter(format!("noise_std[{j}] must be non-negative and finite")));
        }
        if let Some(j) = (0..action_dim)
            .find(|&j| policy.action_low[j].partial_cmp(&policy.action_high[j]).is_none_or(|o| o.is_gt()))
        {
            return Err(OnnxPolicyError::Parameter(format!("action_low[{j}] must not exceed action_high[{j}]")));
        }
        Ok(policy)
    }

    /// SHA-256 of the model bytes, hex: what a stored evaluation records of the policy.
    pub fn digest(&self) -> &str {
        &self.digest
    }

    /// Gaussian noise scale per action dimension.
    pub fn noise_std(&self) -> &[f64] {
        &self.noise_std
    }

    /// Lower action bounds.
    pub fn action_low(&self) -> &[f64] {
        &self.action_low
    }

    /// Upper action bounds.
    pub fn action_high(&self) -> &[f64] {
        &self.action_high
    }

    /// The action means of `rows` observations, row-major.
    pub fn means(&self, observations: &[f32], rows: usize) -> Result<Vec<f32>, String> {
        let input = Tensor::from_shape(&[rows, self.observation_dim], observations).map_err(|e| format!("{e:#}"))?;
        let outputs = self.plan.run(tvec!(input.into())).map_err(|e| format!("{e:#}"))?;
        let output = outputs[0].cast_to::<f32>().map_err(|e| format!("{e:#}"))?;
        let shape = output.shape();
        if shape.len() != 2 || shape[0] != rows || shape[1] == 0 {
            return Err(format!("the output has shape {shape:?} for {rows} observations"));
        }
        Ok(output.as_slice::<f32>().map_err(|e| format!("{e:#}"))?.to_vec())
    }

    fn batch_means(&self, observations: &[f32]) -> Result<Vec<f32>, PolicyError> {
        let od = self.observation_dim;
        if !observations.len().is_multiple_of(od) {
            return Err(PolicyError::Invalid(format!(
                "{} observation values are not a multiple of {od}",
                observations.len()
            )));
        }
        let rows = observations.len() / od;
        let means =
            self.means(observations, rows).map_err(|e| PolicyError::Invalid(format!("the ONNX policy failed: {e}")))?;
        if means.len() != rows * self.action_dim() {
            return Err(PolicyError::Invalid(format!(
                "the ONNX policy returned {} action values for {rows} observations, expected {}",
                means.len(),
                rows * self.action_dim()
            )));
        }
        Ok(means)
    }

    /// Noise from `rng` and the bounds, on the means of row `row`.
    fn noisy(&self, row: usize, means: &[f32], rng: &mut dyn RngCore, out: &mut Vec<f32>) -> Result<(), PolicyError> {
        for (j, &m) in means.iter().enumerate() {
            let eps: f64 = if self.noise_std[j] > 0.0 { StandardNormal.sample(rng) } else { 0.0 };
            let u = (m as f64 + self.noise_std[j] * eps).clamp(self.action_low[j], self.action_high[j]);
            if !(u as f32).is_finite() {
                return Err(PolicyError::NonFiniteAction { row, dimension: j, value: u });
            }
            out.push(u as f32);
        }
        Ok(())
    }
}

/// The fixed second dimension of a `[N, observation_dim]` input.
fn observation_dim(fact: &InferenceFact) -> Result<usize, OnnxPolicyError> {
    let shape = &fact.shape;
    match shape.rank().concretize() {
        Some(2) => {}
        Some(rank) => return Err(OnnxPolicyError::InputShape(format!("it has rank {rank}"))),
        None => return Err(OnnxPolicyError::InputShape("its rank is not declared".into())),
    }
    let dim = shape.dim(1).and_then(|d| d.concretize()).and_then(|d| d.to_i64().ok());
    match dim {
        Some(d) if d > 0 => Ok(d as usize),
        _ => Err(OnnxPolicyError::InputShape(format!("its second dimension is {:?}", shape.dim(1)))),
    }
}

impl Policy for OnnxPolicy {
    fn observation_dim(&self) -> usize {
        self.observation_dim
    }

    fn action_dim(&self) -> usize {
        self.noise_std.len()
    }

    fn act(&mut self, observations: &[f32], rng: &mut dyn RngCore) -> Result<Vec<f32>, PolicyError> {
        let means = self.batch_means(observations)?;
        let mut out = Vec::with_capacity(means.len());
        for (row, m) in means.chunks_exact(self.action_dim()).enumerate() {
            self.noisy(row, m, rng, &mut out)?;
        }
        Ok(out)
    }

    /// One graph run for the whole batch; row `k`'s noise from `rngs[k]` alone.
    fn act_per_row(&mut self, observations: &[f32], rngs: &mut [StdRng]) -> Result<Vec<f32>, PolicyError> {
        if observations.len() != rngs.len() * self.observation_dim {
            return Err(PolicyError::Invalid(format!(
                "{} observation values for {} row streams of dimension {}",
                observations.len(),
                rngs.len(),
                self.observation_dim
            )));
        }
        let means = self.batch_means(observations)?;
        let mut out = Vec::with_capacity(means.len());
        for (row, (m, rng)) in means.chunks_exact(self.action_dim()).zip(rngs.iter_mut()).enumerate() {
            self.noisy(row, m, rng, &mut out)?;
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests;
