use rand::rngs::StdRng;
use rand::RngCore;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use statrs::distribution::{Continuous, ContinuousCDF, Normal};

use crate::PolicyError;

/// A target policy: maps a batch of observations to a batch of actions.
///
/// `act` takes `&mut self` so that a policy may hold a connection (a policy that lives with the
/// client answers through a channel).
pub trait Policy: Send {
    /// Number of observation values the policy reads.
    fn observation_dim(&self) -> usize;
    /// Number of action values the policy writes.
    fn action_dim(&self) -> usize;
    /// Actions for `observations` (row-major, `n × observation_dim`), `n × action_dim` values.
    fn act(&mut self, observations: &[f32], rng: &mut dyn RngCore) -> Result<Vec<f32>, PolicyError>;

    /// Like [`Policy::act`], but row `k` draws its noise from `rngs[k]` alone (common random
    /// numbers across policies, rollout by rollout). The default acts one row at a time.
    fn act_per_row(&mut self, observations: &[f32], rngs: &mut [StdRng]) -> Result<Vec<f32>, PolicyError> {
        let od = self.observation_dim();
        if observations.len() != rngs.len() * od {
            return Err(PolicyError::Invalid(format!(
                "{} observation values for {} row streams of dimension {od}",
                observations.len(),
                rngs.len()
            )));
        }
        let mut actions = Vec::with_capacity(rngs.len() * self.action_dim());
        for (row, rng) in observations.chunks_exact(od.max(1)).zip(rngs.iter_mut()) {
            actions.extend(self.act(row, rng)?);
        }
        Ok(actions)
    }
}

/// Activation function of a dense layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Activation {
    /// `x`.
    Identity,
    /// `max(x, 0)`.
    Relu,
    /// `tanh x`.
    Tanh,
    /// `1 / (1 + e^-x)`.
    Sigmoid,
    /// `x · sigmoid(x)` (also called swish).
    Silu,
    /// `x` for `x > 0`, else `e^x - 1`.
    Elu,
}

impl Activation {
    fn apply(self, x: f64) -> f64 {
        match self {
            Activation::Identity => x,
            Activation::Relu => x.max(0.0),
            Activation::Tanh => x.tanh(),
            Activation::Sigmoid => 1.0 / (1.0 + (-x).exp()),
            Activation::Silu => x / (1.0 + (-x).exp()),
            Activation::Elu => {
                if x > 0.0 {
                    x
                } else {
                    x.exp_m1()
                }
            }
        }
    }
}

/// How the last layer's output becomes the pre-noise action mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum OutputTransform {
    /// The output is the mean.
    Identity,
    /// `low + (tanh(x) + 1) / 2 · (high - low)`: squashed into the action bounds.
    TanhToBounds,
}

/// One dense layer `y = activation(W x + b)`, `W` row-major with `bias.len()` rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DenseLayer {
    /// `out × in` weights, row-major.
    pub weights: Vec<f64>,
    /// `out` biases.
    pub bias: Vec<f64>,
    /// Activation applied to the output.
    pub activation: Activation,
}

/// An MLP policy with observation normalisation, Gaussian exploration noise and clipping:
///
/// ```text
/// z = (s - obs_mean) / obs_std;  m = T(layers(z));  u = m + noise_std · ε;  a = clip(u, low, high)
/// ```
/// A linear policy is the MLP with a single identity layer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MlpPolicy {
    /// Observation mean used for normalisation.
    pub obs_mean: Vec<f64>,
    /// Observation standard deviation used for normalisation (all > 0).
    pub obs_std: Vec<f64>,
    /// Dense layers, first to last.
    pub layers: Vec<DenseLayer>,
    /// Transform of the last layer's output.
    pub output: OutputTransform,
    /// State-independent Gaussian noise standard deviation per action dimension (0: deterministic).
    pub noise_std: Vec<f64>,
    /// Lower action bounds.
    pub action_low: Vec<f64>,
    /// Upper action bounds.
    pub action_high: Vec<f64>,
}

impl MlpPolicy {
    /// Builds and validates a policy.
    pub fn new(
        obs_mean: Vec<f64>,
        obs_std: Vec<f64>,
        layers: Vec<DenseLayer>,
        output: OutputTransform,
        noise_std: Vec<f64>,
        action_low: Vec<f64>,
        action_high: Vec<f64>,
    ) -> Result<Self, PolicyError> {
        let p = MlpPolicy { obs_mean, obs_std, layers, output, noise_std, action_low, action_high };
        p.validate()?;
        Ok(p)
    }

    /// A linear-Gaussian policy `a = clip(W (s - mean)/std + b + σ ε)`, `w` given as rows.
    pub fn linear(
        obs_mean: Vec<f64>,
        obs_std: Vec<f64>,
        w: Vec<Vec<f64>>,
        b: Vec<f64>,
        noise_std: Vec<f64>,
        action_low: Vec<f64>,
        action_high: Vec<f64>,
    ) -> Result<Self, PolicyError> {
        let in_dim = obs_mean.len();
        if w.iter().any(|row| row.len() != in_dim) {
            return Err(PolicyError::Invalid(format!(
                "every row of W must have {in_dim} values (the observation dimension)"
            )));
        }
        let layer =
            DenseLayer { weights: w.into_iter().flatten().collect(), bias: b, activation: Activation::Identity };
        Self::new(obs_mean, obs_std, vec![layer], OutputTransform::Identity, noise_std, action_low, action_high)
    }

    fn validate(&self) -> Result<(), PolicyError> {
        let invalid = |m: String| Err(PolicyError::Invalid(m));
        let obs_dim = self.obs_mean.len();
        if obs_dim == 0 {
            return invalid("obs_mean is empty".into());
        }
        if self.obs_std.len() != obs_dim {
            return invalid(format!("obs_std has {} values, obs_mean has {obs_dim}", self.obs_std.len()));
        }
        if let Some(j) = self.obs_std.iter().position(|&s| !(s > 0.0 && s.is_finite())) {
            return invalid(format!("obs_std[{j}] must be positive and finite"));
        }
        if self.layers.is_empty() {
            return invalid("the policy needs at least one layer".into());
        }
        let mut in_dim = obs_dim;
        for (l, layer) in self.layers.iter().enumerate() {
            let out = layer.bias.len();
            if out == 0 || layer.weights.len() != out * in_dim {
                return invalid(format!(
                    "layer {l}: weights has {} values, expected {out} × {in_dim} (bias length × input size)",
                    layer.weights.len()
                ));
            }
            in_dim = out;
        }
        let act_dim = in_dim;
        for (name, v) in
            [("noise_std", &self.noise_std), ("action_low", &self.action_low), ("action_high", &self.action_high)]
        {
            if v.len() != act_dim {
                return invalid(format!("{name} has {} values, the last layer outputs {act_dim}", v.len()));
            }
        }
        if let Some(j) = self.noise_std.iter().position(|&s| !(s >= 0.0 && s.is_finite())) {
            return invalid(format!("noise_std[{j}] must be non-negative and finite"));
        }
        if let Some(j) =
            (0..act_dim).find(|&j| self.action_low[j].partial_cmp(&self.action_high[j]).is_none_or(|o| o.is_gt()))
        {
            return invalid(format!("action_low[{j}] must not exceed action_high[{j}]"));
        }
        if self.output == OutputTransform::TanhToBounds
            && self.action_low.iter().chain(&self.action_high).any(|b| !b.is_finite())
        {
            return invalid("output transform tanh needs finite action bounds".into());
        }
        let all_finite = self
            .obs_mean
            .iter()
            .chain(self.layers.iter().flat_map(|l| l.weights.iter().chain(&l.bias)))
            .all(|x| x.is_finite());
        if !all_finite {
            return invalid("policy parameters must be finite".into());
        }
        Ok(())
    }

    /// The pre-noise, pre-clip action mean for one observation.
    pub fn mean_action(&self, observation: &[f32]) -> Vec<f64> {
        let mut x: Vec<f64> = observation
            .iter()
            .zip(self.obs_mean.iter().zip(&self.obs_std))
            .map(|(&s, (&m, &sd))| (s as f64 - m) / sd)
            .collect();
        for layer in &self.layers {
            let in_dim = x.len();
            x = layer
                .bias
                .iter()
                .enumerate()
                .map(|(o, &b)| {
                    let row = &layer.weights[o * in_dim..(o + 1) * in_dim];
                    layer.activation.apply(row.iter().zip(&x).map(|(w, v)| w * v).sum::<f64>() + b)
                })
                .collect();
        }
        if self.output == OutputTransform::TanhToBounds {
            for (j, v) in x.iter_mut().enumerate() {
                *v = self.action_low[j] + (v.tanh() + 1.0) * 0.5 * (self.action_high[j] - self.action_low[j]);
            }
        }
        x
    }

    /// Log-density of an executed (clipped) action under the policy: the censored Gaussian, with
    /// the probability mass of the clipped tails at the bounds. `None` when the policy is
    /// deterministic in some dimension (it has no density there).
    pub fn log_prob(&self, observation: &[f32], action: &[f32]) -> Option<f64> {
        let mean = self.mean_action(observation);
        let mut total = 0.0;
        for j in 0..mean.len() {
            let sd = self.noise_std[j];
            if sd == 0.0 {
                return None;
            }
            let normal = Normal::new(mean[j], sd).ok()?;
            // Actions are stored as f32, so a clipped action equals the bound rounded to f32,
            // which may lie inside the f64 bound (0.7 becomes 0.69999999).
            let a = action[j];
            total += if a <= self.action_low[j] as f32 {
                log_normal_cdf((self.action_low[j] - mean[j]) / sd)
            } else if a >= self.action_high[j] as f32 {
                log_normal_cdf((mean[j] - self.action_high[j]) / sd)
            } else {
                normal.ln_pdf(a as f64)
            };
        }
        Some(total)
    }
}

/// `log Φ(x)`, accurate far into the left tail (asymptotic series below -20).
pub fn log_normal_cdf(x: f64) -> f64 {
    if x > -20.0 {
        Normal::standard().cdf(x).ln()
    } else {
        // log Φ(x) ≈ log φ(x) - log(-x) + log(1 - 1/x² + 3/x⁴)
        let x2 = x * x;
        -0.5 * x2 - 0.5 * (2.0 * std::f64::consts::PI).ln() - (-x).ln() + (1.0 - 1.0 / x2 + 3.0 / (x2 * x2)).ln()
    }
}

impl Policy for MlpPolicy {
    fn observation_dim(&self) -> usize {
        self.obs_mean.len()
    }

    fn action_dim(&self) -> usize {
        self.noise_std.len()
    }

    fn act(&mut self, observations: &[f32], rng: &mut dyn RngCore) -> Result<Vec<f32>, PolicyError> {
        let (od, ad) = (self.observation_dim(), self.action_dim());
        if !observations.len().is_multiple_of(od) {
            return Err(PolicyError::Invalid(format!(
                "{} observation values are not a multiple of {od}",
                observations.len()
            )));
        }
        let mut out = Vec::with_capacity(observations.len() / od * ad);
        for obs in observations.chunks_exact(od) {
            for (j, m) in self.mean_action(obs).into_iter().enumerate() {
                let eps: f64 = if self.noise_std[j] > 0.0 { StandardNormal.sample(rng) } else { 0.0 };
                let u = m + self.noise_std[j] * eps;
                out.push(u.clamp(self.action_low[j], self.action_high[j]) as f32);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// The worked vector of `docs/data-format.md#worked-test-vector` (Pendulum-v1, base_noise0.3, test_vectors[0]).
    fn pendulum_policy() -> MlpPolicy {
        MlpPolicy::linear(
            vec![-0.2568097578488634, -0.0008825708243123518, 0.04760397449213963],
            vec![0.7106193980680867, 0.65503459509832, 4.374394911342314],
            vec![vec![-0.04943450073248982, 0.7246625342634767, 0.3765313361877308]],
            vec![0.05451129369360329],
            vec![0.6],
            vec![-2.0],
            vec![2.0],
        )
        .unwrap()
    }

    #[test]
    fn mean_and_censored_log_prob_match_the_worked_vector() {
        let p = pendulum_policy();
        // Copied digit for digit from the worked vector.
        #[allow(clippy::excessive_precision)]
        let s = [0.9872888922691345f32, -0.1589358150959015, -0.7898247838020325];
        let m = p.mean_action(&s)[0];
        assert!((m - -0.2789713460711903).abs() < 1e-6, "{m}");
        let lp = p.log_prob(&s, &[-2.0]).unwrap();
        assert!((lp - -6.183646755458189).abs() < 1e-5, "{lp}");
    }

    #[test]
    fn actions_clipped_to_bounds_that_f32_cannot_hold_are_censored() {
        let mut p = pendulum_policy();
        (p.action_low, p.action_high) = (vec![-0.7], vec![0.7]);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        p.noise_std = vec![5.0];
        let actions = p.act(&[0.0; 3000], &mut rng).unwrap();
        let at_high = actions.iter().find(|&&a| a == 0.7f64 as f32).expect("a clipped action");
        let m = p.mean_action(&[0.0; 3])[0];
        let tail = Normal::standard().cdf((m - 0.7) / 5.0).ln();
        assert!((p.log_prob(&[0.0; 3], &[*at_high]).unwrap() - tail).abs() < 1e-12);
    }

    #[test]
    fn log_normal_cdf_is_continuous_at_the_switch() {
        let (a, b) = (log_normal_cdf(-19.999999), log_normal_cdf(-20.000001));
        assert!((a - b).abs() < 1e-3, "{a} {b}");
    }

    #[test]
    fn noise_and_clipping() {
        let mut p = pendulum_policy();
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let obs: Vec<f32> = (0..3000).map(|i| (i % 7) as f32 * 0.1).collect();
        let acts = p.act(&obs, &mut rng).unwrap();
        assert_eq!(acts.len(), 1000);
        assert!(acts.iter().all(|a| (-2.0..=2.0).contains(a)));
        p.noise_std = vec![0.0];
        let det = p.act(&obs[..3], &mut rng).unwrap();
        assert!((det[0] as f64 - p.mean_action(&obs[..3])[0]).abs() < 1e-6);
    }

    #[test]
    fn rejects_bad_shapes() {
        let err = MlpPolicy::linear(
            vec![0.0; 2],
            vec![1.0; 2],
            vec![vec![1.0; 3]],
            vec![0.0],
            vec![0.1],
            vec![-1.0],
            vec![1.0],
        );
        assert!(matches!(err, Err(PolicyError::Invalid(_))));
        let err = MlpPolicy::linear(vec![0.0], vec![0.0], vec![vec![1.0]], vec![0.0], vec![0.1], vec![-1.0], vec![1.0]);
        assert!(matches!(err, Err(PolicyError::Invalid(m)) if m.contains("obs_std[0]")));
    }

    #[test]
    fn tanh_output_stays_in_bounds() {
        let layer = DenseLayer { weights: vec![100.0], bias: vec![0.0], activation: Activation::Identity };
        let p = MlpPolicy::new(
            vec![0.0],
            vec![1.0],
            vec![layer],
            OutputTransform::TanhToBounds,
            vec![0.0],
            vec![-3.0],
            vec![1.0],
        )
        .unwrap();
        assert!((p.mean_action(&[1.0])[0] - 1.0).abs() < 1e-9);
        assert!((p.mean_action(&[0.0])[0] - -1.0).abs() < 1e-9);
    }
}
