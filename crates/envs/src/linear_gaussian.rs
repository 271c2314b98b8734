use ope_core::{Activation, MlpPolicy, ModelError, OutputTransform, PolicyError, StepOutput, TransitionModel};
use rand::RngCore;
use rand_distr::{Distribution, StandardNormal};

use crate::environment::{EnvStep, Environment};
use crate::error::{invalid, EnvError};
use crate::linalg::Mat;

/// A linear-Gaussian system with quadratic cost, whose policy values have a closed form:
///
/// ```text
/// s' = A s + B a + w,  w ~ N(0, Σ);   r = -(sᵀ Q s + aᵀ R a);   s₀ ~ N(μ₀, P₀)
/// ```
/// Episodes never terminate; they are truncated at the time limit.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearGaussian {
    a: Mat,
    b: Mat,
    noise_cov: Mat,
    noise_chol: Mat,
    q: Mat,
    r: Mat,
    start_mean: Vec<f64>,
    start_cov: Mat,
    start_chol: Mat,
    time_limit: usize,
}

/// A linear-Gaussian policy `a = K s + k + σ ε`, `ε ~ N(0, I)`, without clipping.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearPolicy {
    /// `K`: `action_dim` rows of `observation_dim` gains.
    pub gain: Vec<Vec<f64>>,
    /// `k`: `action_dim` offsets.
    pub offset: Vec<f64>,
    /// `σ`: `action_dim` noise standard deviations (0: deterministic).
    pub noise_std: Vec<f64>,
}

impl LinearPolicy {
    /// The same policy as an [`MlpPolicy`] (one identity layer, no normalisation, infinite bounds).
    pub fn to_mlp(&self) -> Result<MlpPolicy, PolicyError> {
        let n = self.gain.first().map_or(0, Vec::len);
        let m = self.offset.len();
        MlpPolicy::linear(
            vec![0.0; n],
            vec![1.0; n],
            self.gain.clone(),
            self.offset.clone(),
            self.noise_std.clone(),
            vec![f64::NEG_INFINITY; m],
            vec![f64::INFINITY; m],
        )
    }

    /// Reads `K`, `k`, `σ` out of a linear [`MlpPolicy`], undoing its observation normalisation.
    /// Fails when the policy has hidden layers, a non-identity activation or output transform, or
    /// finite action bounds (clipping breaks the closed form).
    pub fn from_mlp(policy: &MlpPolicy) -> Result<Self, EnvError> {
        let not = |why: &str| Err(EnvError::NotLinearGaussian(why.into()));
        let [layer] = policy.layers.as_slice() else {
            return not("it has more than one layer");
        };
        if layer.activation != Activation::Identity || policy.output != OutputTransform::Identity {
            return not("its activation or output transform is not the identity");
        }
        if policy.action_low.iter().chain(&policy.action_high).any(|b| b.is_finite()) {
            return not("it clips actions to finite bounds");
        }
        let n = policy.obs_mean.len();
        // a = W (s - mean) / std + b  =  (W / std) s + (b - (W / std) mean)
        let gain: Vec<Vec<f64>> = layer
            .weights
            .chunks_exact(n)
            .map(|row| row.iter().zip(&policy.obs_std).map(|(w, sd)| w / sd).collect())
            .collect();
        let offset = gain
            .iter()
            .zip(&layer.bias)
            .map(|(row, b)| b - row.iter().zip(&policy.obs_mean).map(|(g, m)| g * m).sum::<f64>())
            .collect();
        Ok(LinearPolicy { gain, offset, noise_std: policy.noise_std.clone() })
    }
}

/// The reference policies of [`LinearGaussian::demo`].
#[derive(Debug, Clone, PartialEq)]
pub struct DemoPolicies {
    /// The logging policy: a weak controller with wide noise.
    pub behavior: LinearPolicy,
    /// Named targets of clearly different values.
    pub targets: Vec<(&'static str, LinearPolicy)>,
}

fn square(name: &'static str, rows: &[Vec<f64>], n: usize) -> Result<Mat, EnvError> {
    let m = Mat::from_rows(rows).ok_or_else(|| invalid(name, "rows have different lengths"))?;
    if m.rows != n || m.cols != n {
        return Err(invalid(name, format!("must be {n} × {n}, got {} × {}", m.rows, m.cols)));
    }
    Ok(m)
}

impl LinearGaussian {
    /// Builds and validates a system; matrices are given as rows. `a`: n × n, `b`: n × m,
    /// `noise_cov` (Σ) and `start_cov` (P₀): symmetric positive semi-definite n × n, `q`: n × n,
    /// `r`: m × m, `start_mean`: n.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        a: Vec<Vec<f64>>,
        b: Vec<Vec<f64>>,
        noise_cov: Vec<Vec<f64>>,
        q: Vec<Vec<f64>>,
        r: Vec<Vec<f64>>,
        start_mean: Vec<f64>,
        start_cov: Vec<Vec<f64>>,
        time_limit: usize,
    ) -> Result<Self, EnvError> {
        let n = a.len();
        if n == 0 {
            return Err(invalid("a", "the state needs at least one dimension"));
        }
        let a = square("a", &a, n)?;
        let b = Mat::from_rows(&b).ok_or_else(|| invalid("b", "rows have different lengths"))?;
        if b.rows != n || b.cols == 0 {
            return Err(invalid("b", format!("must be {n} × m with m ≥ 1, got {} × {}", b.rows, b.cols)));
        }
        let noise_cov = square("noise_cov", &noise_cov, n)?;
        let q = square("q", &q, n)?;
        let r = square("r", &r, b.cols)?;
        let start_cov = square("start_cov", &start_cov, n)?;
        if start_mean.len() != n {
            return Err(invalid("start_mean", format!("must have {n} values, got {}", start_mean.len())));
        }
        if time_limit == 0 {
            return Err(invalid("time_limit", "must be at least 1"));
        }
        let all = [&a, &b, &noise_cov, &q, &r, &start_cov];
        if all.iter().any(|m| m.data.iter().any(|x| !x.is_finite())) || start_mean.iter().any(|x| !x.is_finite()) {
            return Err(invalid("matrices", "all entries must be finite"));
        }
        let psd = "must be symmetric positive semi-definite";
        let noise_chol = noise_cov.cholesky_psd().ok_or_else(|| invalid("noise_cov", psd))?;
        let start_chol = start_cov.cholesky_psd().ok_or_else(|| invalid("start_cov", psd))?;
        Ok(LinearGaussian { a, b, noise_cov, noise_chol, q, r, start_mean, start_cov, start_chol, time_limit })
    }

    /// A ready-made 2-D state, 1-D action system: a slowly rotating, stable `A`
    /// (spectral radius ≈ 0.91), small process noise and a time limit of 50. States stay of
    /// order 1, so small models learn it quickly.
    pub fn demo() -> Self {
        LinearGaussian::new(
            vec![vec![0.9, 0.1], vec![-0.1, 0.9]],
            vec![vec![0.1], vec![0.5]],
            vec![vec![0.02, 0.0], vec![0.0, 0.02]],
            vec![vec![1.0, 0.0], vec![0.0, 1.0]],
            vec![vec![0.1]],
            vec![0.5, 0.5],
            vec![vec![0.25, 0.0], vec![0.0, 0.25]],
            50,
        )
        .expect("the demo system is valid")
    }

    /// The same rewards, start and time limit with other dynamics `s' = A s + B a + N(0, Σ)`,
    /// validated as [`LinearGaussian::new`] does: a fitted model of this system.
    pub fn with_dynamics(
        &self,
        a: Vec<Vec<f64>>,
        b: Vec<Vec<f64>>,
        noise_cov: Vec<Vec<f64>>,
    ) -> Result<Self, EnvError> {
        let (q, r, start_cov) = (self.q.to_rows(), self.r.to_rows(), self.start_cov.to_rows());
        LinearGaussian::new(a, b, noise_cov, q, r, self.start_mean.clone(), start_cov, self.time_limit)
    }

    /// The same system started from `N(start_mean, start_cov)`; a zero `start_cov` starts every
    /// episode at `start_mean`.
    pub fn with_start(&self, start_mean: Vec<f64>, start_cov: Vec<Vec<f64>>) -> Result<Self, EnvError> {
        let (a, b, noise_cov) = (self.a.to_rows(), self.b.to_rows(), self.noise_cov.to_rows());
        let (q, r) = (self.q.to_rows(), self.r.to_rows());
        LinearGaussian::new(a, b, noise_cov, q, r, start_mean, start_cov, self.time_limit)
    }

    /// The behaviour policy and targets of [`LinearGaussian::demo`]. At H = 50, γ = 1 the exact
    /// values are ordered `strong > behavior > passive > biased`, gaps of many Monte Carlo
    /// standard errors at a thousand episodes.
    pub fn demo_policies() -> DemoPolicies {
        let lin = |k: [f64; 2], offset: f64, sd: f64| LinearPolicy {
            gain: vec![k.to_vec()],
            offset: vec![offset],
            noise_std: vec![sd],
        };
        DemoPolicies {
            behavior: lin([-0.2, -0.4], 0.0, 0.4),
            targets: vec![
                ("strong", lin([-0.4, -0.8], 0.0, 0.2)),
                ("passive", lin([0.0, 0.0], 0.0, 0.2)),
                ("biased", lin([-0.2, -0.4], 0.4, 0.4)),
            ],
        }
    }

    /// State dimension `n`.
    pub fn state_dim(&self) -> usize {
        self.a.rows
    }

    /// `-(sᵀ Q s + aᵀ R a)`.
    fn reward(&self, s: &[f64], a: &[f64]) -> f64 {
        -(self.q.quad_form(s) + self.r.quad_form(a))
    }

    /// `A s + B a + L z` with `L Lᵀ = Σ`, `z ~ N(0, I)`.
    fn next_state(&self, s: &[f64], a: &[f64], rng: &mut dyn RngCore) -> Vec<f64> {
        let z: Vec<f64> = (0..self.state_dim()).map(|_| StandardNormal.sample(rng)).collect();
        let (x, y, w) = (self.a.matvec(s), self.b.matvec(a), self.noise_chol.matvec(&z));
        x.iter().zip(&y).zip(&w).map(|((x, y), w)| x + y + w).collect()
    }

    /// The exact value `Σ_{t<H} γ^t E[r_t]` of `policy` from the start distribution, by
    /// propagating the state mean μ and covariance P:
    ///
    /// ```text
    /// m = K μ + k,  C = K P Kᵀ + diag σ²,  E[r] = -(tr(Q P) + μᵀ Q μ + tr(R C) + mᵀ R m)
    /// μ' = (A + BK) μ + B k,  P' = (A + BK) P (A + BK)ᵀ + B diag σ² Bᵀ + Σ
    /// ```
    /// The time limit does not apply here: `horizon` may exceed it.
    pub fn exact_value(&self, policy: &LinearPolicy, horizon: usize, gamma: f64) -> Result<f64, EnvError> {
        let (n, m) = (self.state_dim(), self.b.cols);
        let k = Mat::from_rows(&policy.gain).ok_or_else(|| invalid("gain", "rows have different lengths"))?;
        if k.rows != m || k.cols != n {
            return Err(invalid("gain", format!("must be {m} × {n}, got {} × {}", k.rows, k.cols)));
        }
        if policy.offset.len() != m || policy.noise_std.len() != m {
            return Err(invalid("offset/noise_std", format!("must have {m} values each")));
        }
        if !(0.0..=1.0).contains(&gamma) {
            return Err(invalid("gamma", format!("must lie in [0, 1], got {gamma}")));
        }
        let action_noise = Mat::diag(&policy.noise_std.iter().map(|s| s * s).collect::<Vec<_>>());
        let closed = self.a.add(&self.b.mul(&k));
        let input_noise = self.b.sandwich(&action_noise).add(&self.noise_cov);
        let bk = self.b.matvec(&policy.offset);
        let (mut mu, mut p) = (self.start_mean.clone(), self.start_cov.clone());
        let (mut value, mut discount) = (0.0, 1.0);
        for _ in 0..horizon {
            let mean_action: Vec<f64> = k.matvec(&mu).iter().zip(&policy.offset).map(|(a, b)| a + b).collect();
            let action_cov = k.sandwich(&p).add(&action_noise);
            let expected_cost = self.q.trace_of_product(&p)
                + self.q.quad_form(&mu)
                + self.r.trace_of_product(&action_cov)
                + self.r.quad_form(&mean_action);
            value -= discount * expected_cost;
            discount *= gamma;
            mu = closed.matvec(&mu).iter().zip(&bk).map(|(a, b)| a + b).collect();
            p = closed.sandwich(&p).add(&input_noise);
        }
        Ok(value)
    }

    /// The exact finite-horizon value and Q-functions of `policy` for up to `horizon` remaining
    /// steps at discount `gamma`, for checking estimators that need a Q-function (doubly robust).
    /// `V(s, h) = sᵀ P_h s + p_hᵀ s + c_h` with `V(·, 0) = 0` and, for `h ≥ 1`,
    ///
    /// ```text
    /// M = A + BK,  Σₐ = diag σ²
    /// P_h = −Q − KᵀRK + γ Mᵀ P_{h−1} M
    /// p_h = −2KᵀRk + γ (2 Mᵀ P_{h−1} B k + Mᵀ p_{h−1})
    /// c_h = −kᵀRk − tr(R Σₐ) + γ (kᵀBᵀP_{h−1}Bk + tr(P_{h−1}(B Σₐ Bᵀ + Σ)) + p_{h−1}ᵀ B k + c_{h−1})
    /// ```
    /// (the expectation over `a = Ks + k + σε` of `Q(s, a, h) = r(s, a) + γ E V(As + Ba + w, h − 1)`).
    pub fn exact_q(&self, policy: &LinearPolicy, horizon: usize, gamma: f64) -> Result<ExactQ, EnvError> {
        let (n, m) = (self.state_dim(), self.b.cols);
        let k = Mat::from_rows(&policy.gain).ok_or_else(|| invalid("gain", "rows have different lengths"))?;
        if k.rows != m || k.cols != n {
            return Err(invalid("gain", format!("must be {m} × {n}, got {} × {}", k.rows, k.cols)));
        }
        if policy.offset.len() != m || policy.noise_std.len() != m {
            return Err(invalid("offset/noise_std", format!("must have {m} values each")));
        }
        let action_noise = Mat::diag(&policy.noise_std.iter().map(|s| s * s).collect::<Vec<_>>());
        let closed = self.a.add(&self.b.mul(&k));
        let closed_t = closed.transpose();
        let bk = self.b.matvec(&policy.offset);
        let rk = self.r.matvec(&policy.offset);
        let kt_r_k = k.transpose().mul(&self.r).mul(&k);
        let input_noise = self.b.sandwich(&action_noise).add(&self.noise_cov);
        let scale = |m: &Mat, c: f64| Mat { rows: m.rows, cols: m.cols, data: m.data.iter().map(|x| x * c).collect() };
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let mut values = vec![QuadraticValue { quadratic: Mat::zeros(n, n), linear: vec![0.0; n], constant: 0.0 }];
        for _ in 0..horizon {
            let prev = values.last().expect("starts with V(·, 0)");
            let quadratic =
                scale(&self.q.add(&kt_r_k), -1.0).add(&scale(&closed_t.mul(&prev.quadratic).mul(&closed), gamma));
            let p_bk = prev.quadratic.matvec(&bk);
            let kt_rk = k.transpose().matvec(&rk);
            let linear: Vec<f64> = (0..n)
                .map(|i| {
                    let mt = |v: &[f64]| (0..n).map(|j| closed_t.at(i, j) * v[j]).sum::<f64>();
                    -2.0 * kt_rk[i] + gamma * (2.0 * mt(&p_bk) + mt(&prev.linear))
                })
                .collect();
            let constant = -dot(&policy.offset, &rk) - self.r.trace_of_product(&action_noise)
                + gamma
                    * (dot(&bk, &p_bk)
                        + prev.quadratic.trace_of_product(&input_noise)
                        + dot(&prev.linear, &bk)
                        + prev.constant);
            values.push(QuadraticValue { quadratic, linear, constant });
        }
        Ok(ExactQ { system: self.clone(), gamma, values })
    }

    fn check_batch(&self, observations: &[f32], actions: &[f32]) -> Result<usize, ModelError> {
        let (n, m) = (self.state_dim(), self.b.cols);
        let rows = observations.len() / n;
        if rows * n != observations.len() || actions.len() != rows * m {
            return Err(ModelError::Shape(format!(
                "{} observation values and {} action values do not form rows of {n} and {m}",
                observations.len(),
                actions.len()
            )));
        }
        Ok(rows)
    }
}

/// `V(s) = sᵀ P s + pᵀ s + c`.
#[derive(Debug, Clone, PartialEq)]
struct QuadraticValue {
    quadratic: Mat,
    linear: Vec<f64>,
    constant: f64,
}

impl QuadraticValue {
    fn at(&self, s: &[f64]) -> f64 {
        self.quadratic.quad_form(s) + self.linear.iter().zip(s).map(|(p, x)| p * x).sum::<f64>() + self.constant
    }
}

/// The exact value and Q-functions of one linear-Gaussian policy ([`LinearGaussian::exact_q`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ExactQ {
    system: LinearGaussian,
    gamma: f64,
    /// `V(·, h)` for `h = 0..=horizon`.
    values: Vec<QuadraticValue>,
}

impl ExactQ {
    /// The largest number of remaining steps it answers for.
    pub fn horizon(&self) -> usize {
        self.values.len() - 1
    }

    /// `V(s, h)`: the expected discounted reward of the next `h` steps from `s` (`h ≤ horizon`).
    pub fn value(&self, s: &[f64], h: usize) -> f64 {
        self.values[h].at(s)
    }

    /// `Q(s, a, h) = r(s, a) + γ E V(A s + B a + w, h − 1)` for `1 ≤ h ≤ horizon`; 0 for `h = 0`.
    pub fn q(&self, s: &[f64], a: &[f64], h: usize) -> f64 {
        if h == 0 {
            return 0.0;
        }
        let sys = &self.system;
        let mean: Vec<f64> = sys.a.matvec(s).iter().zip(sys.b.matvec(a)).map(|(x, y)| x + y).collect();
        let next = &self.values[h - 1];
        sys.reward(s, a) + self.gamma * (next.at(&mean) + next.quadratic.trace_of_product(&sys.noise_cov))
    }
}

impl Environment for LinearGaussian {
    fn observation_dim(&self) -> usize {
        self.state_dim()
    }

    fn action_dim(&self) -> usize {
        self.b.cols
    }

    fn action_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![f64::NEG_INFINITY; self.b.cols], vec![f64::INFINITY; self.b.cols])
    }

    fn time_limit(&self) -> usize {
        self.time_limit
    }

    fn reset(&self, rng: &mut dyn RngCore) -> Vec<f64> {
        let z: Vec<f64> = (0..self.state_dim()).map(|_| StandardNormal.sample(rng)).collect();
        self.start_chol.matvec(&z).iter().zip(&self.start_mean).map(|(x, m)| x + m).collect()
    }

    fn step(&self, state: &[f64], action: &[f32], rng: &mut dyn RngCore) -> EnvStep {
        let a: Vec<f64> = action.iter().map(|&x| x as f64).collect();
        EnvStep { reward: self.reward(state, &a), state: self.next_state(state, &a, rng), terminal: false }
    }
}

/// The true system as a [`TransitionModel`]: the exact sampler, never terminating, so rollout
/// engines can be checked against [`LinearGaussian::exact_value`].
impl TransitionModel for LinearGaussian {
    fn kind(&self) -> &str {
        "linear_gaussian"
    }

    fn observation_dim(&self) -> usize {
        self.state_dim()
    }

    fn action_dim(&self) -> usize {
        self.b.cols
    }

    fn step(&self, observations: &[f32], actions: &[f32], rng: &mut dyn RngCore) -> Result<StepOutput, ModelError> {
        let rows = self.check_batch(observations, actions)?;
        let (n, m) = (self.state_dim(), self.b.cols);
        let mut out = StepOutput {
            next_observations: Vec::with_capacity(rows * n),
            rewards: Vec::with_capacity(rows),
            terminal_probs: vec![0.0; rows],
        };
        for (s, a) in observations.chunks_exact(n).zip(actions.chunks_exact(m)) {
            let s: Vec<f64> = s.iter().map(|&x| x as f64).collect();
            let a: Vec<f64> = a.iter().map(|&x| x as f64).collect();
            out.rewards.push(self.reward(&s, &a) as f32);
            out.next_observations.extend(self.next_state(&s, &a, rng).into_iter().map(|x| x as f32));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::monte_carlo_value;
    use rand::rngs::SmallRng;
    use rand::SeedableRng;

    /// A 1-D system small enough to evaluate by hand.
    fn scalar_system() -> (LinearGaussian, LinearPolicy) {
        // a = 0.5, b = 1, Σ = 0.1, Q = 1, R = 2, μ₀ = 1, P₀ = 0.5
        let sys = LinearGaussian::new(
            vec![vec![0.5]],
            vec![vec![1.0]],
            vec![vec![0.1]],
            vec![vec![1.0]],
            vec![vec![2.0]],
            vec![1.0],
            vec![vec![0.5]],
            10,
        )
        .unwrap();
        // K = -0.2, k = 0.1, σ = 0.3
        (sys, LinearPolicy { gain: vec![vec![-0.2]], offset: vec![0.1], noise_std: vec![0.3] })
    }

    #[test]
    fn scalar_value_by_hand() {
        let (sys, pi) = scalar_system();
        // t = 0: Q(P₀ + μ₀²) = 1.5; m₀ = -0.2 + 0.1 = -0.1; C₀ = 0.04·0.5 + 0.09 = 0.11;
        //        R(C₀ + m₀²) = 2·0.12 = 0.24  ⇒  E[r₀] = -1.74
        let v1 = sys.exact_value(&pi, 1, 0.9).unwrap();
        assert!((v1 - -1.74).abs() < 1e-12, "{v1}");
        // t = 1: μ₁ = 0.3·1 + 0.1 = 0.4; P₁ = 0.09·0.5 + 0.09 + 0.1 = 0.235;
        //        Q(P₁ + μ₁²) = 0.395; m₁ = -0.08 + 0.1 = 0.02; C₁ = 0.04·0.235 + 0.09 = 0.0994;
        //        R(C₁ + m₁²) = 0.1996  ⇒  E[r₁] = -0.5946, V = -1.74 + 0.9·(-0.5946)
        let v2 = sys.exact_value(&pi, 2, 0.9).unwrap();
        assert!((v2 - -2.27514).abs() < 1e-12, "{v2}");
        assert_eq!(sys.exact_value(&pi, 0, 0.9).unwrap(), 0.0);
    }

    #[test]
    fn exact_q_agrees_with_the_closed_form_value_and_its_own_recursion() {
        let sys = LinearGaussian::demo();
        let pi = LinearPolicy { gain: vec![vec![-0.3, -0.5]], offset: vec![0.2], noise_std: vec![0.35] };
        let (horizon, gamma) = (7, 0.9);
        let q = sys.exact_q(&pi, horizon, gamma).unwrap();
        assert_eq!(q.horizon(), horizon);
        // E V(s₀, H) over s₀ ~ N(μ₀, P₀) is the closed-form value.
        for h in [1, 3, horizon] {
            let v = &q.values[h];
            let expected = v.quadratic.trace_of_product(&sys.start_cov) + v.at(&sys.start_mean);
            let exact = sys.exact_value(&pi, h, gamma).unwrap();
            assert!((expected - exact).abs() < 1e-10 * (1.0 + exact.abs()), "h = {h}: {expected} vs {exact}");
        }
        // V(s, h) = E_a Q(s, a, h): Q is quadratic in a, so Gauss–Hermite with 3 nodes is exact.
        let s = [0.7, -1.2];
        let mean = -0.3 * s[0] - 0.5 * s[1] + 0.2;
        let spread = 0.35 * 3f64.sqrt();
        let average = (q.q(&s, &[mean - spread], 4) + 4.0 * q.q(&s, &[mean], 4) + q.q(&s, &[mean + spread], 4)) / 6.0;
        assert!((average - q.value(&s, 4)).abs() < 1e-10, "{average} vs {}", q.value(&s, 4));
        assert_eq!((q.q(&s, &[mean], 0), q.value(&s, 0)), (0.0, 0.0));
    }

    #[test]
    fn closed_form_matches_monte_carlo() {
        let sys = LinearGaussian::demo();
        let demo = LinearGaussian::demo_policies();
        let all = std::iter::once(("behavior", demo.behavior)).chain(demo.targets);
        for (seed, (name, pi)) in all.enumerate() {
            let exact = sys.exact_value(&pi, 30, 0.99).unwrap();
            let (mean, se) = monte_carlo_value(&sys, &mut pi.to_mlp().unwrap(), 2000, 30, 0.99, seed as u64).unwrap();
            assert!((mean - exact).abs() < 4.0 * se, "{name}: exact {exact}, Monte Carlo {mean} ± {se}");
        }
    }

    /// Rolls the true system out as a [`TransitionModel`], as a rollout engine would.
    #[test]
    fn transition_model_matches_closed_form() {
        let sys = LinearGaussian::demo();
        let pi = LinearGaussian::demo_policies().behavior;
        let mut policy = pi.to_mlp().unwrap();
        let (episodes, horizon, gamma) = (2000, 20, 1.0);
        let mut rng = SmallRng::seed_from_u64(11);
        let mut obs: Vec<f32> = (0..episodes).flat_map(|_| sys.reset(&mut rng)).map(|x| x as f32).collect();
        let mut returns = vec![0.0f64; episodes];
        for _ in 0..horizon {
            let actions = ope_core::Policy::act(&mut policy, &obs, &mut rng).unwrap();
            let out = TransitionModel::step(&sys, &obs, &actions, &mut rng).unwrap();
            assert!(out.terminal_probs.iter().all(|&p| p == 0.0));
            returns.iter_mut().zip(&out.rewards).for_each(|(g, &r)| *g += r as f64);
            obs = out.next_observations;
        }
        let n = episodes as f64;
        let mean = returns.iter().sum::<f64>() / n;
        let se = (returns.iter().map(|g| (g - mean).powi(2)).sum::<f64>() / (n - 1.0) / n).sqrt();
        let exact = sys.exact_value(&pi, horizon, gamma).unwrap();
        assert!((mean - exact).abs() < 4.0 * se, "exact {exact}, rollout {mean} ± {se}");
        let bad = TransitionModel::step(&sys, &[0.0; 3], &[0.0], &mut rng);
        assert!(matches!(bad, Err(ModelError::Shape(_))));
    }

    #[test]
    fn demo_targets_are_far_apart() {
        let sys = LinearGaussian::demo();
        let demo = LinearGaussian::demo_policies();
        let mut values = Vec::new();
        for (name, pi) in std::iter::once(("behavior", demo.behavior)).chain(demo.targets) {
            let exact = sys.exact_value(&pi, 50, 1.0).unwrap();
            let (_, se) = monte_carlo_value(&sys, &mut pi.to_mlp().unwrap(), 1000, 50, 1.0, 5).unwrap();
            values.push((name, exact, se));
        }
        values.sort_by(|a, b| b.1.total_cmp(&a.1));
        let order: Vec<_> = values.iter().map(|v| v.0).collect();
        assert_eq!(order, ["strong", "behavior", "passive", "biased"]);
        for w in values.windows(2) {
            let se = w[0].2.max(w[1].2);
            assert!(w[0].1 - w[1].1 > 10.0 * se, "{} and {} are within 10 standard errors", w[0].0, w[1].0);
        }
    }

    #[test]
    fn linear_policy_round_trips_through_mlp() {
        let pi = LinearPolicy { gain: vec![vec![-0.4, 0.8]], offset: vec![0.3], noise_std: vec![0.2] };
        assert_eq!(LinearPolicy::from_mlp(&pi.to_mlp().unwrap()).unwrap(), pi);
        // Normalised form of the same policy: W = K·std, b = k + K·mean.
        let normalised = MlpPolicy::linear(
            vec![1.0, -1.0],
            vec![2.0, 0.5],
            vec![vec![-0.8, 0.4]],
            vec![0.3 - 0.4 - 0.8],
            vec![0.2],
            vec![f64::NEG_INFINITY],
            vec![f64::INFINITY],
        )
        .unwrap();
        let back = LinearPolicy::from_mlp(&normalised).unwrap();
        assert!(back.gain[0].iter().zip(&pi.gain[0]).all(|(a, b)| (a - b).abs() < 1e-12));
        assert!((back.offset[0] - pi.offset[0]).abs() < 1e-12);
        let mut clipped = normalised;
        clipped.action_high = vec![1.0];
        assert!(matches!(LinearPolicy::from_mlp(&clipped), Err(EnvError::NotLinearGaussian(_))));
    }

    #[test]
    fn with_dynamics_and_with_start_replace_only_their_parts() {
        let demo = LinearGaussian::demo();
        let pi = LinearGaussian::demo_policies().behavior;
        let same = demo.with_dynamics(demo.a.to_rows(), demo.b.to_rows(), demo.noise_cov.to_rows()).unwrap();
        assert_eq!(same, demo);
        let point = demo.with_start(vec![0.5, 0.5], vec![vec![0.0; 2]; 2]).unwrap();
        assert_eq!((point.a.clone(), point.q.clone(), point.time_limit), (demo.a.clone(), demo.q.clone(), 50));
        // Without the start's spread the value loses its `tr(Q P)` terms, so it is higher.
        let (spread, at_point) = (demo.exact_value(&pi, 20, 1.0).unwrap(), point.exact_value(&pi, 20, 1.0).unwrap());
        assert!(at_point > spread, "{at_point} vs {spread}");
        let bad = demo.with_dynamics(vec![vec![1.0]], demo.b.to_rows(), demo.noise_cov.to_rows());
        assert!(matches!(bad, Err(EnvError::InvalidParameter { name: "a" | "b", .. })));
        let bad_start = demo.with_start(vec![0.0], vec![vec![0.0; 2]; 2]);
        assert!(matches!(bad_start, Err(EnvError::InvalidParameter { name: "start_mean", .. })));
    }

    #[test]
    fn rejects_invalid_systems() {
        let (sys, pi) = scalar_system();
        let not_psd = LinearGaussian::new(
            vec![vec![1.0]],
            vec![vec![1.0]],
            vec![vec![-0.1]],
            vec![vec![1.0]],
            vec![vec![1.0]],
            vec![0.0],
            vec![vec![0.0]],
            5,
        );
        assert!(matches!(not_psd, Err(EnvError::InvalidParameter { name: "noise_cov", .. })));
        let wrong_b = LinearGaussian::new(
            vec![vec![1.0]],
            vec![vec![1.0], vec![1.0]],
            vec![vec![0.1]],
            vec![vec![1.0]],
            vec![vec![1.0]],
            vec![0.0],
            vec![vec![0.0]],
            5,
        );
        assert!(matches!(wrong_b, Err(EnvError::InvalidParameter { name: "b", .. })));
        let wide = LinearPolicy { gain: vec![vec![0.0, 0.0]], ..pi.clone() };
        assert!(matches!(sys.exact_value(&wide, 3, 1.0), Err(EnvError::InvalidParameter { name: "gain", .. })));
        assert!(sys.exact_value(&pi, 3, 1.5).is_err());
    }
}
