use std::collections::HashMap;

use candle_core::Tensor;
use ope_core::seeding::{stream_rng, Stream};
use ope_core::{Dataset, MlpPolicy, ModelError, Policy};
use ope_estimators::ControlVariates;
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::config::policy_digest;
use crate::net::FrozenQNet;
use crate::FqeConfig;

/// Version of the JSON half of a checkpoint; bumped when its layout changes.
const STATE_FORMAT: u32 = 1;
/// Rows per forward pass, to bound the memory of large queries.
const CHUNK: usize = 16_384;

/// How network outputs become Q-values, and the bounds they are clipped to.
///
/// The network predicts a standardised per-step value `f`; `Q(s, a, h) = S_h · clamp(c + σ f, lo,
/// hi)` with `S_h = Σ_{k<h} γ^k`. So every remaining horizon is learned at the scale of one reward,
/// and `Q` stays inside the range the logged rewards allow over `h` steps (`lo`, `hi` the reward
/// range, widened to 0 when the data has terminal steps, after which rewards are 0).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct QScale {
    pub observation_mean: Vec<f32>,
    pub observation_std: Vec<f32>,
    pub action_mean: Vec<f32>,
    pub action_std: Vec<f32>,
    pub reward_center: f64,
    pub reward_scale: f64,
    pub per_step_low: f64,
    pub per_step_high: f64,
}

impl QScale {
    /// `S_h = Σ_{k<h} γ^k`.
    pub(crate) fn steps_sum(gamma: f64, h: u32) -> f64 {
        if gamma == 1.0 {
            h as f64
        } else {
            (1.0 - gamma.powi(h as i32)) / (1.0 - gamma)
        }
    }

    /// Appends the network input of `(s, a, h)` for a horizon of `horizon` steps.
    pub(crate) fn push_input(&self, s: &[f32], a: &[f32], h: u32, horizon: u32, out: &mut Vec<f32>) {
        out.extend(s.iter().zip(&self.observation_mean).zip(&self.observation_std).map(|((x, m), sd)| (x - m) / sd));
        out.extend(a.iter().zip(&self.action_mean).zip(&self.action_std).map(|((x, m), sd)| (x - m) / sd));
        out.push(h as f32 / horizon as f32);
    }

    /// The per-step value of network output `f`, clipped to the reward range.
    pub(crate) fn per_step(&self, f: f32) -> f64 {
        (self.reward_center + self.reward_scale * f as f64).clamp(self.per_step_low, self.per_step_high)
    }

    /// The standardised per-step value of target `y` for `h` remaining steps.
    pub(crate) fn standardise(&self, y: f64, gamma: f64, h: u32) -> f32 {
        ((y / Self::steps_sum(gamma, h) - self.reward_center) / self.reward_scale) as f32
    }

    fn check(&self, od: usize, ad: usize) -> Result<(), String> {
        let dims = [
            ("observation_mean", self.observation_mean.len(), od),
            ("observation_std", self.observation_std.len(), od),
            ("action_mean", self.action_mean.len(), ad),
            ("action_std", self.action_std.len(), ad),
        ];
        for (name, got, want) in dims {
            if got != want {
                return Err(format!("{name} has {got} values, expected {want}"));
            }
        }
        let stds = self.observation_std.iter().chain(&self.action_std);
        let positive = |s: f64| s > 0.0 && s.is_finite();
        if stds.copied().any(|s| !positive(s as f64)) || !positive(self.reward_scale) {
            return Err("standard deviations must be positive and finite".into());
        }
        if self.per_step_low.partial_cmp(&self.per_step_high).is_none_or(|o| o.is_gt()) {
            return Err(format!("per-step bounds [{}, {}] are empty", self.per_step_low, self.per_step_high));
        }
        Ok(())
    }
}

/// The JSON half of a checkpoint: everything but the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct FqeModelState {
    pub format: u32,
    pub observation_dim: usize,
    pub action_dim: usize,
    pub config: FqeConfig,
    /// [`policy_digest`] of `config.policy`, stored so that a client can compare it.
    pub policy_digest: String,
    pub scale: QScale,
}

impl FqeModelState {
    pub(crate) fn new(od: usize, ad: usize, config: FqeConfig, scale: QScale) -> Self {
        let policy_digest = policy_digest(config.target());
        FqeModelState { format: STATE_FORMAT, observation_dim: od, action_dim: ad, config, policy_digest, scale }
    }

    pub(crate) fn check(&self) -> Result<(), ModelError> {
        let bad = |m: String| Err(ModelError::Checkpoint(m));
        if self.format != STATE_FORMAT {
            return bad(format!("state format {} is not supported (expected {STATE_FORMAT})", self.format));
        }
        self.config.validate().map_err(|e| ModelError::Checkpoint(e.to_string()))?;
        let p = self.config.target();
        if (p.observation_dim(), p.action_dim()) != (self.observation_dim, self.action_dim) {
            return bad(format!(
                "the policy is for {}/{} observation/action dimensions, the model for {}/{}",
                p.observation_dim(),
                p.action_dim(),
                self.observation_dim,
                self.action_dim
            ));
        }
        if self.policy_digest != policy_digest(p) {
            return bad("the stored policy digest does not match the stored policy".into());
        }
        self.scale.check(self.observation_dim, self.action_dim).map_err(ModelError::Checkpoint)
    }
}

/// A fitted Q-function `Q^π(s, a, h)` of one target policy `π` for horizon `H` and discount `γ`
/// (kind `"fqe"`): the expected `Σ_{k<h} γ^k r_k` from taking `a` in `s` with `h` steps left, then
/// following `π`.
#[derive(Clone)]
pub struct FqeModel {
    state: FqeModelState,
    tensors: HashMap<String, Tensor>,
    net: FrozenQNet,
}

impl std::fmt::Debug for FqeModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FqeModel")
            .field("observation_dim", &self.state.observation_dim)
            .field("action_dim", &self.state.action_dim)
            .field("horizon", &self.state.config.horizon)
            .field("gamma", &self.state.config.gamma)
            .field("policy_digest", &self.state.policy_digest)
            .finish()
    }
}

impl FqeModel {
    pub(crate) fn from_parts(state: FqeModelState, tensors: HashMap<String, Tensor>) -> Result<Self, ModelError> {
        let input = state.observation_dim + state.action_dim + 1;
        let net = FrozenQNet::new(&state.config.hidden_sizes, state.config.layer_norm, input, &tensors)?;
        Ok(FqeModel { state, tensors, net })
    }

    /// Serialises the model: a JSON document (configuration with the policy, dimensions, scales,
    /// policy digest) and a safetensors blob of the weights.
    pub fn to_checkpoint(&self) -> (String, Vec<u8>) {
        let json = serde_json::to_string(&self.state).expect("the model state is plain data");
        let weights = ope_nn::save_tensors(&self.tensors).expect("in-memory f32 tensors always serialise");
        (json, weights)
    }

    /// Loads a model written by [`FqeModel::to_checkpoint`].
    pub fn from_checkpoint(config_json: &str, weights: &[u8]) -> Result<Self, ModelError> {
        let state: FqeModelState =
            serde_json::from_str(config_json).map_err(|e| ModelError::Checkpoint(format!("model state: {e}")))?;
        state.check()?;
        Self::from_parts(state, ope_nn::load_tensors(weights)?)
    }

    /// The target policy the Q-function is for.
    pub fn policy(&self) -> &MlpPolicy {
        self.state.config.target()
    }

    /// [`crate::policy_digest`] of [`FqeModel::policy`].
    pub fn policy_digest(&self) -> &str {
        &self.state.policy_digest
    }

    /// The horizon `H` it was trained for.
    pub fn horizon(&self) -> u32 {
        self.state.config.horizon
    }

    /// The discount `γ` it was trained for.
    pub fn gamma(&self) -> f64 {
        self.state.config.gamma
    }

    /// Observation dimension.
    pub fn observation_dim(&self) -> usize {
        self.state.observation_dim
    }

    /// Action dimension.
    pub fn action_dim(&self) -> usize {
        self.state.action_dim
    }

    /// `Q(s_i, a_i, h_i)` for row-major observations and actions; `h_i = 0` gives 0, and every
    /// `h_i` must be at most `H`.
    pub fn q_values(&self, observations: &[f32], actions: &[f32], remaining: &[u32]) -> Result<Vec<f64>, ModelError> {
        let (od, ad, horizon) = (self.state.observation_dim, self.state.action_dim, self.horizon());
        let n = remaining.len();
        if observations.len() != n * od || actions.len() != n * ad {
            return Err(ModelError::Shape(format!(
                "{} observation values and {} action values are not {n} × {od} and {n} × {ad}",
                observations.len(),
                actions.len()
            )));
        }
        if let Some(&h) = remaining.iter().find(|&&h| h > horizon) {
            return Err(ModelError::Shape(format!("{h} remaining steps exceed the horizon {horizon}")));
        }
        let scale = &self.state.scale;
        let gamma = self.gamma();
        let mut q = Vec::with_capacity(n);
        let mut x = Vec::with_capacity(CHUNK.min(n) * (od + ad + 1));
        for start in (0..n).step_by(CHUNK) {
            let end = (start + CHUNK).min(n);
            x.clear();
            for i in start..end {
                let (s, a) = (&observations[i * od..(i + 1) * od], &actions[i * ad..(i + 1) * ad]);
                scale.push_input(s, a, remaining[i], horizon, &mut x);
            }
            let f = self.net.forward(&x, end - start);
            q.extend(f.iter().zip(&remaining[start..end]).map(|(&f, &h)| {
                if h == 0 {
                    0.0
                } else {
                    QScale::steps_sum(gamma, h) * scale.per_step(f)
                }
            }));
        }
        Ok(q)
    }

    /// `V(s_i, h_i) = E_{a~π(s_i)} Q(s_i, a, h_i)`, averaged over `samples` actions drawn from the
    /// policy per row.
    pub fn state_values(
        &self,
        observations: &[f32],
        remaining: &[u32],
        samples: usize,
        rng: &mut dyn RngCore,
    ) -> Result<Vec<f64>, ModelError> {
        let od = self.state.observation_dim;
        let n = remaining.len();
        if observations.len() != n * od || samples == 0 {
            return Err(ModelError::Shape(format!(
                "{} observation values are not {n} × {od}, or no action samples ({samples})",
                observations.len()
            )));
        }
        let mut repeated = Vec::with_capacity(n * samples * od);
        let mut hs = Vec::with_capacity(n * samples);
        for (s, &h) in observations.chunks_exact(od).zip(remaining) {
            for _ in 0..samples {
                repeated.extend_from_slice(s);
                hs.push(h);
            }
        }
        let mut policy = self.policy().clone();
        let actions = policy.act(&repeated, rng).map_err(|e| ModelError::Shape(format!("target policy: {e}")))?;
        let q = self.q_values(&repeated, &actions, &hs)?;
        Ok(q.chunks_exact(samples).map(|c| c.iter().sum::<f64>() / samples as f64).collect())
    }

    /// `V(s₀, H)` of every start state (row-major), each averaged over `samples` policy actions
    /// drawn from `seed`'s [`Stream::Rollout`] stream.
    pub fn start_values(&self, starts: &[f32], samples: usize, seed: u64) -> Result<Vec<f64>, ModelError> {
        let n = starts.len() / self.state.observation_dim.max(1);
        self.state_values(starts, &vec![self.horizon(); n], samples, &mut stream_rng(seed, Stream::Rollout, 0))
    }

    /// What the doubly robust estimator needs from the Q-function on `dataset` at the trained
    /// horizon: `Q(s_t, a_t, H − t)` and `V(s'_t, H − t − 1)` for every logged step `t < H` (`V`
    /// is 0 after a terminal step and at `t = H − 1`), and `V(s₀, H)` of every episode, each `V`
    /// averaged over `samples` policy actions drawn from `seed`.
    pub fn control_variates(
        &self,
        dataset: &Dataset,
        samples: usize,
        seed: u64,
    ) -> Result<ControlVariates, ModelError> {
        let (od, ad, horizon) = (self.state.observation_dim, self.state.action_dim, self.horizon());
        if (dataset.observation_dim, dataset.action_dim) != (od, ad) {
            return Err(ModelError::Shape(format!(
                "the dataset has {}/{} observation/action dimensions, the Q-function {od}/{ad}",
                dataset.observation_dim, dataset.action_dim
            )));
        }
        let mut steps = Vec::new();
        let (mut q_rows, mut next_rows) = ((Vec::new(), Vec::new(), Vec::new()), (Vec::new(), Vec::new(), Vec::new()));
        for e in 0..dataset.episode_count() {
            for (t, k) in dataset.episode_range(e).take(horizon as usize).enumerate() {
                let left = horizon - t as u32;
                steps.push(k);
                q_rows.0.extend_from_slice(dataset.observation(k));
                q_rows.1.extend_from_slice(dataset.action(k));
                q_rows.2.push(left);
                if !dataset.terminals[k] && left > 1 {
                    next_rows.0.push(k);
                    next_rows.1.extend_from_slice(dataset.next_observation(k));
                    next_rows.2.push(left - 1);
                }
            }
        }
        let q_used = self.q_values(&q_rows.0, &q_rows.1, &q_rows.2)?;
        let v_next_used =
            self.state_values(&next_rows.1, &next_rows.2, samples, &mut stream_rng(seed, Stream::Rollout, 1))?;
        let mut q = vec![f64::NAN; dataset.len()];
        let mut v_next = vec![f64::NAN; dataset.len()];
        for (&k, value) in steps.iter().zip(q_used) {
            q[k] = value;
            v_next[k] = 0.0;
        }
        for (&k, value) in next_rows.0.iter().zip(v_next_used) {
            v_next[k] = value;
        }
        let v_start = self.start_values(&dataset.start_observations(), samples, seed)?;
        Ok(ControlVariates { q, v_next, v_start })
    }
}
