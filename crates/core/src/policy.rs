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
        // Bounds that admit no finite action (both infinite on the same side).
        if let Some(j) =
            (0..act_dim).find(|&j| self.action_low[j] == f64::INFINITY || self.action_high[j] == f64::NEG_INFINITY)
        {
            return invalid(format!("action_low[{j}] and action_high[{j}] admit no finite action"));
        }
        if self.output == OutputTransform::TanhToBounds
            && self.action_low.iter().chain(&self.action_high).any(|b| !b.is_finite())
        {
            return invalid("output transform tanh needs finite action bounds".into());
        }
        // The first non-finite number, named as a client's policy file or message holds it.
        let not_finite = |at: String, x: f64| invalid(format!("{at} is {x}: policy parameters must be finite"));
        if let Some(j) = self.obs_mean.iter().position(|x| !x.is_finite()) {
            return not_finite(format!("obs_mean[{j}]"), self.obs_mean[j]);
        }
        let mut in_dim = obs_dim;
        for (l, layer) in self.layers.iter().enumerate() {
            if let Some(k) = layer.weights.iter().position(|x| !x.is_finite()) {
                // Row-major `out × in`: [output, input].
                return not_finite(format!("layers[{l}].weights[{}, {}]", k / in_dim, k % in_dim), layer.weights[k]);
            }
            if let Some(o) = layer.bias.iter().position(|x| !x.is_finite()) {
                return not_finite(format!("layers[{l}].bias[{o}]"), layer.bias[o]);
            }
            in_dim = layer.bias.len();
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
        for (row, obs) in observations.chunks_exact(od).enumerate() {
            for (j, m) in self.mean_action(obs).into_iter().enumerate() {
                let eps: f64 = if self.noise_std[j] > 0.0 { StandardNormal.sample(rng) } else { 0.0 };
                let u = (m + self.noise_std[j] * eps).clamp(self.action_low[j], self.action_high[j]);
                // Checked after the cast too: an f64 beyond f32's range becomes infinite.
                if !(u as f32).is_finite() {
                    return Err(PolicyError::NonFiniteAction { row, dimension: j, value: u });
                }
                out.push(u as f32);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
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

    /// Regression (found by `accepted_policies_act_finitely_or_say_why`): a valid policy whose
    /// mean overflows on a finite observation acted with an infinite action, which a rollout only
    /// caught as a non-finite return (an internal error); it is now the policy's error.
    #[test]
    fn an_overflowing_mean_is_the_policys_error() {
        let layer = DenseLayer { weights: vec![1e300], bias: vec![0.0], activation: Activation::Identity };
        let unbounded = [f64::NEG_INFINITY, f64::INFINITY];
        let mut p = MlpPolicy::new(
            vec![0.0],
            vec![1.0],
            vec![layer],
            OutputTransform::Identity,
            vec![0.0],
            vec![unbounded[0]],
            vec![unbounded[1]],
        )
        .unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let err = p.act(&[0.0, 1e30], &mut rng).unwrap_err();
        assert!(matches!(err, PolicyError::NonFiniteAction { row: 1, dimension: 0, .. }), "{err}");
        // Bounds that both lie at one infinity admit no finite action at all.
        let at_infinity = MlpPolicy { action_low: vec![f64::INFINITY], action_high: vec![f64::INFINITY], ..p.clone() };
        let err = MlpPolicy::new(
            at_infinity.obs_mean,
            at_infinity.obs_std,
            at_infinity.layers,
            at_infinity.output,
            at_infinity.noise_std,
            at_infinity.action_low,
            at_infinity.action_high,
        )
        .unwrap_err();
        assert!(matches!(&err, PolicyError::Invalid(m) if m.contains("no finite action")), "{err}");
    }

    #[test]
    fn a_non_finite_number_is_named_by_its_layer_and_position() {
        let dense = |inputs: usize, outputs: usize| DenseLayer {
            weights: vec![0.1; inputs * outputs],
            bias: vec![0.0; outputs],
            activation: Activation::Tanh,
        };
        let build = |obs_mean: Vec<f64>, layers: Vec<DenseLayer>| {
            let unbounded = (vec![f64::NEG_INFINITY; 4], vec![f64::INFINITY; 4]);
            let out = OutputTransform::Identity;
            MlpPolicy::new(obs_mean, vec![1.0; 2], layers, out, vec![0.1; 4], unbounded.0, unbounded.1).unwrap_err()
        };
        let message = |e: PolicyError| match e {
            PolicyError::Invalid(m) => m,
            other => panic!("{other}"),
        };
        // 2 → 8 → 4: the second layer's weights are 4 rows of 8.
        let mut layers = vec![dense(2, 8), dense(8, 4)];
        layers[1].weights[3 * 8 + 7] = f64::NAN;
        assert_eq!(
            message(build(vec![0.0; 2], layers.clone())),
            "layers[1].weights[3, 7] is NaN: policy parameters must be finite"
        );
        layers[0].bias[5] = f64::NEG_INFINITY;
        assert_eq!(message(build(vec![0.0; 2], layers)), "layers[0].bias[5] is -inf: policy parameters must be finite");
        let err = build(vec![0.0, f64::INFINITY], vec![dense(2, 8), dense(8, 4)]);
        assert_eq!(message(err), "obs_mean[1] is inf: policy parameters must be finite");
    }

    /// Regression (found by `policy_json_round_trips_and_mutations_never_panic`): JSON read
    /// 1.8949883158782874 back as 1.8949883158782872 until serde_json parsed floats exactly.
    #[test]
    fn a_policy_reads_back_from_json_bit_for_bit() {
        let mut p = pendulum_policy();
        p.noise_std = vec![1.8949883158782874];
        let again: MlpPolicy = serde_json::from_str(&serde_json::to_string(&p).unwrap()).unwrap();
        assert_eq!(again.noise_std[0].to_bits(), p.noise_std[0].to_bits());
    }

    /// Numbers a hostile policy may carry: ordinary, huge, tiny, zero, infinite or NaN.
    fn any_parameter() -> impl Strategy<Value = f64> {
        prop_oneof![
            8 => -3.0f64..3.0,
            1 => prop::sample::select(vec![1e300, -1e300, 1e-300, 0.0, -0.0, f64::MAX, f64::MIN_POSITIVE]),
            1 => prop::num::f64::ANY,
        ]
    }

    /// A length that mostly is `usual` and sometimes is off by one or empty.
    fn length_around(usual: usize) -> impl Strategy<Value = usize> {
        prop_oneof![24 => Just(usual), 1 => Just(usual + 1), 1 => Just(usual - 1), 1 => Just(0usize)]
    }

    fn values(usual: usize) -> impl Strategy<Value = Vec<f64>> {
        length_around(usual).prop_flat_map(|n| prop::collection::vec(any_parameter(), n))
    }

    fn bounds(usual: usize) -> impl Strategy<Value = (Vec<f64>, Vec<f64>)> {
        let bound = prop_oneof![
            4 => -3.0f64..3.0,
            1 => prop::sample::select(vec![f64::INFINITY, f64::NEG_INFINITY, f64::NAN, 1e300, -1e300]),
        ];
        length_around(usual).prop_flat_map(move |n| {
            prop::collection::vec((bound.clone(), bound.clone()), n)
                .prop_map(|pairs| pairs.into_iter().map(|(a, b)| if a <= b { (a, b) } else { (b, a) }).unzip())
        })
    }

    fn activation() -> impl Strategy<Value = Activation> {
        prop::sample::select(vec![
            Activation::Identity,
            Activation::Relu,
            Activation::Tanh,
            Activation::Sigmoid,
            Activation::Silu,
            Activation::Elu,
        ])
    }

    /// Policies as a client may describe them: mostly consistent shapes with any numbers, and
    /// sometimes a vector too long, too short or empty.
    fn policy_parts() -> impl Strategy<Value = MlpPolicy> {
        (1usize..4, prop::collection::vec(1usize..4, 1..4)).prop_flat_map(|(obs_dim, widths)| {
            let act_dim = *widths.last().unwrap();
            let mut inputs = vec![obs_dim];
            inputs.extend(&widths[..widths.len() - 1]);
            let layers: Vec<_> = inputs
                .iter()
                .zip(&widths)
                .map(|(&input, &out)| {
                    (values(input * out), values(out), activation())
                        .prop_map(|(weights, bias, activation)| DenseLayer { weights, bias, activation })
                })
                .collect();
            (
                values(obs_dim),
                values(obs_dim).prop_map(|v| v.into_iter().map(f64::abs).collect::<Vec<_>>()),
                layers,
                prop::sample::select(vec![OutputTransform::Identity, OutputTransform::TanhToBounds]),
                values(act_dim).prop_map(|v| v.into_iter().map(f64::abs).collect::<Vec<_>>()),
                bounds(act_dim),
            )
                .prop_map(|(obs_mean, obs_std, layers, output, noise_std, (action_low, action_high))| {
                    MlpPolicy { obs_mean, obs_std, layers, output, noise_std, action_low, action_high }
                })
        })
    }

    /// Finite observations, ordinary or extreme.
    fn observation_value() -> impl Strategy<Value = f32> {
        prop_oneof![4 => -10.0f32..10.0, 1 => prop::num::f32::NORMAL | prop::num::f32::ZERO]
    }

    proptest! {
        #![proptest_config(ope_testing::proptest_config(512))]

        /// Whatever a policy's numbers and shapes, `new` refuses it with a message or the
        /// policy acts on finite observations with finite actions within its bounds (or says
        /// which action overflowed), and its log-density of its own action is never NaN.
        #[test]
        fn accepted_policies_act_finitely_or_say_why(
            parts in policy_parts(),
            rows in 1usize..4,
            observation in prop::collection::vec(observation_value(), 12),
            seed in any::<u64>(),
        ) {
            let built = MlpPolicy::new(
                parts.obs_mean.clone(),
                parts.obs_std.clone(),
                parts.layers.clone(),
                parts.output,
                parts.noise_std.clone(),
                parts.action_low.clone(),
                parts.action_high.clone(),
            );
            let mut policy = match built {
                Ok(policy) => policy,
                Err(e) => {
                    prop_assert!(matches!(&e, PolicyError::Invalid(m) if !m.is_empty()), "{e:?}");
                    return Ok(());
                }
            };
            prop_assert_eq!(&policy, &parts);
            let (od, ad) = (policy.observation_dim(), policy.action_dim());
            let observations = &observation[..(rows * od).min(observation.len()) / od * od];
            let mut rng = StdRng::seed_from_u64(seed);
            let actions = match policy.act(observations, &mut rng) {
                Ok(actions) => actions,
                Err(e) => {
                    prop_assert!(matches!(e, PolicyError::NonFiniteAction { .. }), "{e:?}");
                    prop_assert!(!e.to_string().is_empty());
                    return Ok(());
                }
            };
            prop_assert_eq!(actions.len(), observations.len() / od * ad);
            for (k, (obs, action)) in observations.chunks_exact(od).zip(actions.chunks_exact(ad)).enumerate() {
                for (j, &a) in action.iter().enumerate() {
                    prop_assert!(a.is_finite(), "row {k} action {j}: {a}");
                    prop_assert!(
                        a as f64 >= policy.action_low[j] as f32 as f64 && a as f64 <= policy.action_high[j] as f32 as f64,
                        "row {k} action {j}: {a} outside [{}, {}]", policy.action_low[j], policy.action_high[j]
                    );
                }
                let mean_finite = policy.mean_action(obs).iter().all(|m| m.is_finite());
                match policy.log_prob(obs, action) {
                    Some(lp) => prop_assert!(!lp.is_nan(), "row {k}: log-density NaN"),
                    None => prop_assert!(policy.noise_std.contains(&0.0) || !mean_finite, "row {k}: no log-density"),
                }
            }
        }

        /// A policy's JSON form parses back to the same policy when its numbers are finite (JSON
        /// writes the others as `null`, which is refused); JSON cut, widened or spliced anywhere
        /// is refused with a message or parses to a policy that `new` accepts or refuses.
        #[test]
        fn policy_json_round_trips_and_mutations_never_panic(
            parts in policy_parts(),
            at in any::<prop::sample::Index>(),
            removed in 0usize..4,
            inserted in prop::sample::select(vec!["", "[", "]", "{", "}", ",", ":", "1e400", "-", "null", "\"\"", "0", "[[]]"]),
        ) {
            let text = serde_json::to_string(&parts).expect("plain data");
            let numbers = parts.obs_mean.iter().chain(&parts.obs_std).chain(&parts.noise_std)
                .chain(&parts.action_low).chain(&parts.action_high)
                .chain(parts.layers.iter().flat_map(|l| l.weights.iter().chain(&l.bias)));
            match serde_json::from_str::<MlpPolicy>(&text) {
                Ok(again) => prop_assert_eq!(&again, &parts),
                Err(e) => prop_assert!(numbers.clone().any(|x| !x.is_finite()), "{e}"),
            }
            // Mutate at a character boundary (the text is ASCII).
            let at = at.index(text.len() + 1);
            let mutated = format!("{}{inserted}{}", &text[..at], &text[(at + removed).min(text.len())..]);
            if let Ok(policy) = serde_json::from_str::<MlpPolicy>(&mutated) {
                let checked = MlpPolicy::new(
                    policy.obs_mean.clone(),
                    policy.obs_std.clone(),
                    policy.layers.clone(),
                    policy.output,
                    policy.noise_std.clone(),
                    policy.action_low.clone(),
                    policy.action_high.clone(),
                );
                if let Ok(checked) = checked {
                    prop_assert_eq!(checked, policy);
                }
            }
        }
    }
}
