use ope_core::{check_range, MlpPolicy, ModelError, Policy};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use sha2::{Digest, Sha256};

/// Widest hidden layer.
const MAX_WIDTH: usize = 4096;
/// Most hidden layers: deeper plain ReLU MLPs do not train without normalisation or skips, and
/// an unbounded count would let one job exhaust a worker's memory.
const MAX_LAYERS: usize = 16;
/// Most optimiser steps (and the longest report, checkpoint or target interval).
const MAX_STEPS: u64 = 10_000_000;
/// Largest mini-batch.
const MAX_BATCH: usize = 65_536;
/// Most next-action samples per transition.
const MAX_ACTION_SAMPLES: usize = 256;
/// Longest horizon (the evaluation limit of the service).
pub const MAX_HORIZON: u32 = 10_000;

/// Hyperparameters of fitted Q evaluation: the target policy and the `H`, `γ` it is evaluated
/// at (a Q-function answers for that policy and horizon only), the network and the training run.
///
/// The defaults follow the FQE baseline of Kostrikov & Nachum (google-research `policy_eval/`) and
/// of the Deep OPE benchmark where they fit: a 2×256 ReLU MLP, Adam at 3e-4, mini-batches of 256,
/// next actions sampled from the stochastic target policy, a target network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FqeConfig {
    /// The target policy whose Q-function is fitted (required).
    #[serde(with = "stored_policy")]
    pub policy: Option<MlpPolicy>,
    /// Horizon `H` the value is for (required, in `[1, 10000]`).
    pub horizon: u32,
    /// Discount `γ` in (0, 1] (default 1).
    pub gamma: f64,
    /// Widths of the ReLU hidden layers (default `[256, 256]`).
    pub hidden_sizes: Vec<usize>,
    /// Layer normalisation of each hidden layer before its ReLU (default off). It bounds what the
    /// network can output for inputs far from the data (by the last normalisation's scale and
    /// shift and the output layer's weights, whatever the input), which is where a target's
    /// actions send the bootstrap. Models stored before the option existed read as off.
    #[serde(default)]
    pub layer_norm: bool,
    /// Optimiser steps (default 20 000).
    pub steps: u64,
    /// Transitions per mini-batch, drawn uniformly with replacement (default 256).
    pub batch_size: usize,
    /// AdamW learning rate (default 3e-4).
    pub learning_rate: f64,
    /// Decoupled AdamW weight decay (default 0).
    pub weight_decay: f64,
    /// Global gradient-norm clip (default 10; 0 disables it).
    pub grad_clip: f64,
    /// Steps between copies of the online network into the target network (default 100). The
    /// time-indexed backup moves the value one remaining step per copy in the worst case, so
    /// `steps / target_update_every` should not be far below `H`.
    pub target_update_every: u64,
    /// Next actions drawn from the target policy per bootstrapped transition (default 4).
    pub next_action_samples: usize,
    /// Steps between progress reports with a validation TD loss (default 500).
    pub eval_every: u64,
    /// Steps between resumable checkpoints (default 2000).
    pub checkpoint_every: u64,
}

impl Default for FqeConfig {
    fn default() -> Self {
        FqeConfig {
            policy: None,
            horizon: 0,
            gamma: 1.0,
            hidden_sizes: vec![256, 256],
            layer_norm: false,
            steps: 20_000,
            batch_size: 256,
            learning_rate: 3e-4,
            weight_decay: 0.0,
            grad_clip: 10.0,
            target_update_every: 100,
            next_action_samples: 4,
            eval_every: 500,
            checkpoint_every: 2000,
        }
    }
}

impl FqeConfig {
    /// Checks every field against its range; the error names the first offending one.
    pub fn validate(&self) -> Result<(), ModelError> {
        self.check().map_err(ModelError::InvalidConfig)
    }

    fn check(&self) -> Result<(), String> {
        let policy = self.policy.as_ref().ok_or("policy: the target policy is required")?;
        check_range("horizon", self.horizon, 1, MAX_HORIZON)?;
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(format!("gamma: {} is outside (0, 1]", self.gamma));
        }
        if self.hidden_sizes.is_empty() {
            return Err("hidden_sizes: at least one hidden layer is required".into());
        }
        check_range("hidden_sizes (layer count)", self.hidden_sizes.len(), 1, MAX_LAYERS)?;
        for (i, &h) in self.hidden_sizes.iter().enumerate() {
            check_range(&format!("hidden_sizes[{i}]"), h, 1, MAX_WIDTH)?;
        }
        check_range("steps", self.steps, 1, MAX_STEPS)?;
        check_range("batch_size", self.batch_size, 1, MAX_BATCH)?;
        check_range("learning_rate", self.learning_rate, 1e-8, 1.0)?;
        check_range("weight_decay", self.weight_decay, 0.0, 1.0)?;
        check_range("grad_clip", self.grad_clip, 0.0, f64::MAX)?;
        check_range("target_update_every", self.target_update_every, 1, MAX_STEPS)?;
        check_range("next_action_samples", self.next_action_samples, 1, MAX_ACTION_SAMPLES)?;
        check_range("eval_every", self.eval_every, 1, MAX_STEPS)?;
        check_range("checkpoint_every", self.checkpoint_every, 1, MAX_STEPS)?;
        if policy.observation_dim() == 0 || policy.action_dim() == 0 {
            return Err("policy: needs at least one observation and one action dimension".into());
        }
        Ok(())
    }

    /// The policy, once validated.
    pub(crate) fn target(&self) -> &MlpPolicy {
        self.policy.as_ref().expect("validated configs hold a policy")
    }
}

/// A short, stable digest of a policy: the first 16 hex digits of the SHA-256 of its stored JSON
/// (infinite bounds written as `null`). Two policies with the same digest act identically; an
/// evaluation compares it with the digest of the policy a Q-function was trained for.
pub fn policy_digest(policy: &MlpPolicy) -> String {
    let json = serde_json::to_string(&StoredPolicy::from(policy)).expect("plain data");
    Sha256::digest(json.as_bytes()).iter().take(8).map(|b| format!("{b:02x}")).collect()
}

/// An [`MlpPolicy`] as JSON can hold it: JSON has no infinity, so unbounded action bounds are
/// written as `null` (a lower bound of `null` is −∞, an upper one +∞).
#[derive(Serialize, Deserialize)]
struct StoredPolicy {
    obs_mean: Vec<f64>,
    obs_std: Vec<f64>,
    layers: Vec<ope_core::DenseLayer>,
    output: ope_core::OutputTransform,
    noise_std: Vec<f64>,
    action_low: Vec<Option<f64>>,
    action_high: Vec<Option<f64>>,
}

impl From<&MlpPolicy> for StoredPolicy {
    fn from(p: &MlpPolicy) -> Self {
        let finite = |v: &[f64]| v.iter().map(|&b| b.is_finite().then_some(b)).collect();
        StoredPolicy {
            obs_mean: p.obs_mean.clone(),
            obs_std: p.obs_std.clone(),
            layers: p.layers.clone(),
            output: p.output,
            noise_std: p.noise_std.clone(),
            action_low: finite(&p.action_low),
            action_high: finite(&p.action_high),
        }
    }
}

impl StoredPolicy {
    fn into_policy(self) -> Result<MlpPolicy, String> {
        let low = self.action_low.iter().map(|b| b.unwrap_or(f64::NEG_INFINITY)).collect();
        let high = self.action_high.iter().map(|b| b.unwrap_or(f64::INFINITY)).collect();
        MlpPolicy::new(self.obs_mean, self.obs_std, self.layers, self.output, self.noise_std, low, high)
            .map_err(|e| format!("policy: {e}"))
    }
}

mod stored_policy {
    use super::*;

    pub fn serialize<S: Serializer>(policy: &Option<MlpPolicy>, s: S) -> Result<S::Ok, S::Error> {
        policy.as_ref().map(StoredPolicy::from).serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<MlpPolicy>, D::Error> {
        Option::<StoredPolicy>::deserialize(d)?.map(|p| p.into_policy().map_err(serde::de::Error::custom)).transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unbounded() -> MlpPolicy {
        MlpPolicy::linear(
            vec![0.0; 2],
            vec![1.0; 2],
            vec![vec![-0.4, -0.8]],
            vec![0.0],
            vec![0.2],
            vec![f64::NEG_INFINITY],
            vec![f64::INFINITY],
        )
        .unwrap()
    }

    #[test]
    fn a_stored_config_without_layer_norm_reads_as_unnormalised() {
        let stored: FqeConfig = serde_json::from_str(r#"{"horizon": 5, "hidden_sizes": [8]}"#).unwrap();
        assert!(!stored.layer_norm);
        assert_eq!((stored.horizon, stored.hidden_sizes.clone()), (5, vec![8]));
    }

    #[test]
    fn configs_with_unbounded_policies_round_trip_through_json() {
        let config = FqeConfig { policy: Some(unbounded()), horizon: 20, ..Default::default() };
        let json = serde_json::to_string(&config).unwrap();
        assert!(json.contains("\"action_low\":[null]"), "{json}");
        let back: FqeConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, config);
        back.validate().unwrap();
    }

    #[test]
    fn digests_tell_policies_apart() {
        let p = unbounded();
        let d = policy_digest(&p);
        assert_eq!(d.len(), 16);
        assert_eq!(d, policy_digest(&p.clone()));
        let mut q = p.clone();
        q.noise_std[0] = 0.21;
        assert_ne!(policy_digest(&q), d);
    }

    #[test]
    fn validation_names_the_field() {
        let err = |c: FqeConfig| c.check().unwrap_err();
        assert!(err(FqeConfig { horizon: 5, ..Default::default() }).starts_with("policy:"));
        let with = |c: FqeConfig| FqeConfig { policy: Some(unbounded()), ..c };
        assert!(err(with(FqeConfig::default())).starts_with("horizon:"));
        assert!(err(with(FqeConfig { horizon: 5, gamma: 0.0, ..Default::default() })).starts_with("gamma:"));
        let c = with(FqeConfig { horizon: 5, next_action_samples: 0, ..Default::default() });
        assert!(err(c).starts_with("next_action_samples:"));
        let deep = with(FqeConfig { horizon: 5, hidden_sizes: vec![8; 10_000], ..Default::default() });
        assert_eq!(err(deep), "hidden_sizes (layer count): 10000 is outside [1, 16]");
        with(FqeConfig { horizon: 5, hidden_sizes: vec![8; 16], ..Default::default() }).check().unwrap();
    }
}
