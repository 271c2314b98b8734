//! The logging policy fitted by maximum likelihood, for datasets logged without
//! `behavior_log_prob`: a linear-Gaussian policy `u = W z + b + σ ε` in the standardised state
//! `z`, with a state-independent diagonal `σ`, whose executed action is `clip(u, low, high)`.
//!
//! Each action dimension is a censored (Tobit) regression: an action strictly inside the bounds
//! contributes the Gaussian log-density, an action at a bound the log tail probability, exactly as
//! `docs/data-format.md` scores clipped actions. The bounds are not stored with a dataset, so they
//! are read from the actions: a dimension's smallest (largest) logged value is a bound when at
//! least two logged actions equal it, a point mass that a density cannot produce. In Olsen's (1978)
//! parameters `δ = β/σ`, `θ = 1/σ` the log-likelihood is concave, so Newton's method with a
//! backtracking line search finds the maximum from the least-squares start.

use ope_core::{log_normal_cdf, BehaviorFit, Dataset, MlpPolicy};

use crate::EvaluationError;

/// A fitted behaviour policy and what it says of the logged actions.
#[derive(Debug, Clone, PartialEq)]
pub struct FittedBehavior {
    /// The fitted policy (linear, observation normalisation from the data, detected bounds).
    pub policy: MlpPolicy,
    /// `log μ̂(a|s)` of every logged step, the censored-Gaussian log-density of its action.
    pub log_probs: Vec<f64>,
    /// Its noise, censoring and fit, for the response.
    pub summary: BehaviorFit,
}

const MAX_NEWTON_STEPS: usize = 100;
/// A ridge on the mean coefficients, relative to the step count: negligible beside the data, and
/// it keeps the Hessian invertible when an observation dimension is constant.
const RIDGE_PER_STEP: f64 = 1e-10;
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

fn fit_error(dimension: usize, reason: impl std::fmt::Display) -> EvaluationError {
    EvaluationError::BehaviorFit { reason: format!("action dimension {dimension}: {reason}") }
}

/// Fits the behaviour policy of `dataset` by maximum likelihood (see the module docs) and scores
/// every logged action under it.
pub fn fit_behavior_policy(dataset: &Dataset) -> Result<FittedBehavior, EvaluationError> {
    let (n, od, ad) = (dataset.len(), dataset.observation_dim, dataset.action_dim);
    let k = od + 2; // mean coefficients, intercept, θ
    let (mut obs_mean, mut obs_std) = (vec![0.0; od], vec![0.0; od]);
    for row in dataset.observations.chunks_exact(od) {
        row.iter().zip(&mut obs_mean).for_each(|(&x, m)| *m += x as f64 / n as f64);
    }
    for row in dataset.observations.chunks_exact(od) {
        row.iter().zip(&obs_mean).zip(&mut obs_std).for_each(|((&x, m), s)| *s += (x as f64 - m).powi(2) / n as f64);
    }
    // A constant dimension keeps a unit scale; its coefficient is then held at 0 by the ridge.
    obs_std.iter_mut().for_each(|s| *s = if *s > 0.0 { s.sqrt() } else { 1.0 });

    let (mut weights, mut bias, mut noise_std) =
        (Vec::with_capacity(ad), Vec::with_capacity(ad), Vec::with_capacity(ad));
    let (mut low_bounds, mut high_bounds) = (Vec::with_capacity(ad), Vec::with_capacity(ad));
    for j in 0..ad {
        let y: Vec<f64> = (0..n).map(|i| dataset.actions[i * ad + j] as f64).collect();
        let (min, max) = y.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| (l.min(v), h.max(v)));
        if min >= max {
            return Err(fit_error(
                j,
                format!("the logged actions are all {min}: a policy without spread has no density"),
            ));
        }
        let at = |bound: f64| y.iter().filter(|&&v| v == bound).count();
        let low = if at(min) >= 2 { min } else { f64::NEG_INFINITY };
        let high = if at(max) >= 2 { max } else { f64::INFINITY };
        let problem =
            Tobit { observations: &dataset.observations, obs_mean: &obs_mean, obs_std: &obs_std, y: &y, k, low, high };
        let interior = y.iter().filter(|&&v| v > low && v < high).count();
        if interior < k {
            return Err(fit_error(
                j,
                format!(
                    "{interior} logged actions lie inside the bounds [{low}, {high}], fewer than the {k} parameters"
                ),
            ));
        }
        let start = problem.least_squares_start().ok_or_else(|| fit_error(j, "the least-squares start is singular"))?;
        let params = problem.maximise(start).map_err(|reason| fit_error(j, reason))?;
        let theta = params[k - 1];
        if !(params.iter().all(|p| p.is_finite()) && theta > 0.0) {
            return Err(fit_error(j, format!("the fit ended at parameters that are not finite: {params:?}")));
        }
        weights.push(params[..od].iter().map(|d| d / theta).collect::<Vec<f64>>());
        bias.push(params[od] / theta);
        noise_std.push(1.0 / theta);
        low_bounds.push(low);
        high_bounds.push(high);
    }
    let policy = MlpPolicy::linear(obs_mean, obs_std, weights, bias, noise_std.clone(), low_bounds, high_bounds)
        .map_err(|e| EvaluationError::BehaviorFit {
            reason: format!("the fitted parameters do not form a policy: {e}"),
        })?;
    let mut log_probs = Vec::with_capacity(n);
    for i in 0..n {
        let lp = policy.log_prob(dataset.observation(i), dataset.action(i)).unwrap_or(f64::NAN);
        if !lp.is_finite() {
            return Err(EvaluationError::BehaviorFit { reason: format!("the fitted log-density of step {i} is {lp}") });
        }
        log_probs.push(lp);
    }
    let censored = dataset
        .actions
        .iter()
        .enumerate()
        .filter(|(i, &a)| {
            let j = i % ad;
            a as f64 <= policy.action_low[j] || a as f64 >= policy.action_high[j]
        })
        .count();
    let summary = BehaviorFit {
        noise_std,
        censored_actions: censored as u64,
        mean_log_likelihood: log_probs.iter().sum::<f64>() / n as f64,
    };
    Ok(FittedBehavior { policy, log_probs, summary })
}

/// One action dimension's censored regression on the features `[z, 1]` (`k − 1` per step, `z` the
/// standardised observation, computed as needed rather than stored) with parameters `(δ, θ)`.
struct Tobit<'a> {
    observations: &'a [f32],
    obs_mean: &'a [f64],
    obs_std: &'a [f64],
    y: &'a [f64],
    k: usize,
    low: f64,
    high: f64,
}

/// `φ(z)/Φ(z)`, accurate in both tails.
fn mills_ratio(z: f64) -> f64 {
    (-0.5 * z * z - HALF_LN_2PI - log_normal_cdf(z)).exp()
}

impl Tobit<'_> {
    /// Writes the features `[z, 1]` of step `i` into `x`.
    fn row(&self, i: usize, x: &mut [f64]) {
        let od = self.k - 2;
        let obs = &self.observations[i * od..(i + 1) * od];
        for (a, (&o, (m, s))) in obs.iter().zip(self.obs_mean.iter().zip(self.obs_std)).enumerate() {
            x[a] = (o as f64 - m) / s;
        }
        x[od] = 1.0;
    }

    /// `β/σ` and `1/σ` of ordinary least squares on the actions inside the bounds.
    fn least_squares_start(&self) -> Option<Vec<f64>> {
        let m = self.k - 1;
        let (mut gram, mut xty, mut count) = (vec![0.0; m * m], vec![0.0; m], 0usize);
        let mut x = vec![0.0; m];
        for (i, &y) in self.y.iter().enumerate().filter(|(_, &y)| y > self.low && y < self.high) {
            self.row(i, &mut x);
            for a in 0..m {
                xty[a] += x[a] * y;
                for b in 0..m {
                    gram[a * m + b] += x[a] * x[b];
                }
            }
            count += 1;
        }
        (0..m).for_each(|a| gram[a * m + a] += RIDGE_PER_STEP * self.y.len() as f64);
        let beta = cholesky_solve(gram, m, xty)?;
        let residual = self
            .y
            .iter()
            .enumerate()
            .filter(|(_, &y)| y > self.low && y < self.high)
            .map(|(i, &y)| {
                self.row(i, &mut x);
                (y - x.iter().zip(&beta).map(|(x, b)| x * b).sum::<f64>()).powi(2)
            })
            .sum::<f64>()
            / count as f64;
        let sigma = residual.sqrt();
        (sigma > 0.0).then(|| beta.iter().map(|b| b / sigma).chain(std::iter::once(1.0 / sigma)).collect())
    }

    /// The log-likelihood at `p`, with its gradient and the negated Hessian when `derivatives`.
    fn evaluate(&self, p: &[f64], derivatives: bool) -> (f64, Vec<f64>, Vec<f64>) {
        let (k, m) = (self.k, self.k - 1);
        let theta = p[m];
        let (mut value, mut grad, mut info) = (0.0, vec![0.0; k], vec![0.0; k * k]);
        let (mut v, mut features) = (vec![0.0; k], vec![0.0; m]);
        for (i, &y) in self.y.iter().enumerate() {
            self.row(i, &mut features);
            let x = features.as_slice();
            let xd: f64 = x.iter().zip(p).map(|(x, d)| x * d).sum();
            // Censored steps: ln Φ(z) with z linear in p along `v`.
            let censored = if y <= self.low {
                v[..m].iter_mut().zip(x).for_each(|(v, x)| *v = -x);
                v[m] = self.low;
                Some(theta * self.low - xd)
            } else if y >= self.high {
                v[..m].copy_from_slice(x);
                v[m] = -self.high;
                Some(xd - theta * self.high)
            } else {
                None
            };
            match censored {
                Some(z) => {
                    value += log_normal_cdf(z);
                    if derivatives {
                        let lambda = mills_ratio(z);
                        let curvature = lambda * (z + lambda);
                        for a in 0..k {
                            grad[a] += lambda * v[a];
                            for b in 0..k {
                                info[a * k + b] += curvature * v[a] * v[b];
                            }
                        }
                    }
                }
                None => {
                    let e = theta * y - xd;
                    value += theta.ln() - HALF_LN_2PI - 0.5 * e * e;
                    if derivatives {
                        for a in 0..m {
                            grad[a] += e * x[a];
                            for b in 0..m {
                                info[a * k + b] += x[a] * x[b];
                            }
                            info[a * k + m] -= y * x[a];
                            info[m * k + a] -= y * x[a];
                        }
                        grad[m] += 1.0 / theta - e * y;
                        info[m * k + m] += 1.0 / (theta * theta) + y * y;
                    }
                }
            }
        }
        // The ridge on the mean coefficients (not on θ): −½ r Σ δ².
        let ridge = RIDGE_PER_STEP * self.y.len() as f64;
        for a in 0..m {
            value -= 0.5 * ridge * p[a] * p[a];
            grad[a] -= ridge * p[a];
            info[a * k + a] += ridge;
        }
        (value, grad, info)
    }

    /// Newton's method with an Armijo backtracking line search that keeps `θ > 0`.
    fn maximise(&self, mut p: Vec<f64>) -> Result<Vec<f64>, String> {
        let (mut value, _, _) = self.evaluate(&p, false);
        for _ in 0..MAX_NEWTON_STEPS {
            let (_, grad, info) = self.evaluate(&p, true);
            let step = cholesky_solve(info, self.k, grad.clone())
                .ok_or("the information matrix is singular (the states do not vary enough)")?;
            let decrement: f64 = grad.iter().zip(&step).map(|(g, s)| g * s).sum();
            if decrement <= 1e-10 * (1.0 + value.abs()) {
                return Ok(p);
            }
            let mut t = 1.0;
            loop {
                let trial: Vec<f64> = p.iter().zip(&step).map(|(p, s)| p + t * s).collect();
                if trial[self.k - 1] > 0.0 {
                    let (trial_value, _, _) = self.evaluate(&trial, false);
                    if trial_value >= value + 1e-4 * t * decrement {
                        (p, value) = (trial, trial_value);
                        break;
                    }
                }
                t *= 0.5;
                if t < 1e-12 {
                    // No ascent along the Newton direction: at the maximum up to rounding.
                    return Ok(p);
                }
            }
        }
        Err(format!("Newton's method did not converge in {MAX_NEWTON_STEPS} steps"))
    }
}

/// Solves `a x = b` for a symmetric positive definite `m × m` matrix `a` (row-major);
/// `None` when `a` is not positive definite.
fn cholesky_solve(mut a: Vec<f64>, m: usize, mut b: Vec<f64>) -> Option<Vec<f64>> {
    for j in 0..m {
        let d = a[j * m + j] - (0..j).map(|k| a[j * m + k].powi(2)).sum::<f64>();
        if !(d > 0.0 && d.is_finite()) {
            return None;
        }
        let d = d.sqrt();
        a[j * m + j] = d;
        for i in j + 1..m {
            let s = a[i * m + j] - (0..j).map(|k| a[i * m + k] * a[j * m + k]).sum::<f64>();
            a[i * m + j] = s / d;
        }
    }
    for i in 0..m {
        b[i] = (b[i] - (0..i).map(|k| a[i * m + k] * b[k]).sum::<f64>()) / a[i * m + i];
    }
    for i in (0..m).rev() {
        b[i] = (b[i] - (i + 1..m).map(|k| a[k * m + i] * b[k]).sum::<f64>()) / a[i * m + i];
    }
    Some(b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ope_core::Policy;
    use rand::rngs::StdRng;
    use rand::SeedableRng;

    #[test]
    fn cholesky_solves_a_small_system() {
        // [[4, 2], [2, 3]] x = [2, 1] → x = [0.5, 0].
        let x = cholesky_solve(vec![4.0, 2.0, 2.0, 3.0], 2, vec![2.0, 1.0]).unwrap();
        assert!((x[0] - 0.5).abs() < 1e-12 && x[1].abs() < 1e-12, "{x:?}");
        assert!(cholesky_solve(vec![1.0, 2.0, 2.0, 1.0], 2, vec![0.0, 0.0]).is_none());
    }

    /// `steps` one-step episodes with states uniform on [−2, 2]² and actions of `policy`.
    fn logged(policy: &MlpPolicy, steps: usize, seed: u64) -> Dataset {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut p = policy.clone();
        let mut d = Dataset::empty(2, 1, true);
        for i in 0..steps {
            let s: Vec<f32> = (0..2).map(|_| rand::Rng::random_range(&mut rng, -2.0f32..2.0)).collect();
            let a = p.act(&s, &mut rng).unwrap();
            d.behavior_log_probs.as_mut().unwrap().push(policy.log_prob(&s, &a).unwrap());
            d.observations.extend_from_slice(&s);
            d.actions.extend_from_slice(&a);
            d.rewards.push(0.0);
            d.next_observations.extend_from_slice(&s);
            d.terminals.push(false);
            d.truncations.push(true);
            d.episode_ids.push(i.to_string());
            d.episode_offsets.push(i + 1);
        }
        d
    }

    fn clipped_policy() -> MlpPolicy {
        // Mean 0.3 + 0.5 s₀ − 0.4 s₁ in [−1.5, 2.1], σ 0.6: about a tenth of the actions clip.
        MlpPolicy::linear(
            vec![0.0; 2],
            vec![1.0; 2],
            vec![vec![0.5, -0.4]],
            vec![0.3],
            vec![0.6],
            vec![-1.0],
            vec![1.2],
        )
        .unwrap()
    }

    /// With `N` steps and `k` parameters per dimension, the per-step difference of the fitted and
    /// true log-densities is `gᵢᵀ(θ̂ − θ)` to first order, whose mean square is `(θ̂ − θ)ᵀ I (θ̂ − θ)`,
    /// distributed as `χ²_k / N`: its root is about `√(k/N)`, and above `3√(k/N)` with probability
    /// below 10⁻⁴ for `k = 4`.
    #[test]
    fn the_fit_recovers_a_clipped_linear_gaussian_policy() {
        let truth = clipped_policy();
        let steps = 20_000;
        let d = logged(&truth, steps, 4);
        let fit = fit_behavior_policy(&d).unwrap();
        let p = &fit.policy;
        assert_eq!((p.action_low[0] as f32, p.action_high[0] as f32), (-1.0, 1.2), "bounds from the point masses");
        let true_log_probs = d.behavior_log_probs.as_ref().unwrap();
        let rms =
            (fit.log_probs.iter().zip(true_log_probs).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / steps as f64).sqrt();
        let tolerance = 3.0 * (4.0 / steps as f64).sqrt();
        assert!(rms < tolerance, "rms log-density error {rms:.5} ≥ {tolerance:.5}");
        // σ̂ has standard error about σ/√(2 N_inside) ≈ 0.0033; five of them.
        assert!((fit.summary.noise_std[0] - 0.6).abs() < 5.0 * 0.6 / (2.0 * 0.9 * steps as f64).sqrt(), "{fit:?}");
        let censored = d.actions.iter().filter(|&&a| a == -1.0 || a == 1.2).count();
        assert!(censored > steps / 20, "the test must exercise censoring: {censored}");
        assert_eq!(fit.summary.censored_actions, censored as u64);
        // The fit is the maximum: it scores the data at least as well as the truth.
        let true_mean = true_log_probs.iter().sum::<f64>() / steps as f64;
        assert!(fit.summary.mean_log_likelihood >= true_mean, "{} < {true_mean}", fit.summary.mean_log_likelihood);
        // Without clipping no bound is detected.
        let unclipped = MlpPolicy { action_low: vec![f64::NEG_INFINITY], action_high: vec![f64::INFINITY], ..truth };
        let free = fit_behavior_policy(&logged(&unclipped, 200, 1)).unwrap();
        assert_eq!((free.policy.action_low[0], free.summary.censored_actions), (f64::NEG_INFINITY, 0));
    }

    #[test]
    fn what_cannot_be_fitted_is_said() {
        let mut d = logged(&clipped_policy(), 50, 2);
        d.actions.iter_mut().for_each(|a| *a = 0.5);
        match fit_behavior_policy(&d) {
            Err(EvaluationError::BehaviorFit { reason }) => {
                assert!(reason.starts_with("action dimension 0: ") && reason.contains("spread"), "{reason}")
            }
            other => panic!("{other:?}"),
        }
        // Almost everything at the bounds: too few actions inside them for four parameters.
        let mut d = logged(&clipped_policy(), 50, 2);
        for (i, a) in d.actions.iter_mut().enumerate() {
            *a = if i < 3 {
                0.1 * i as f32
            } else if i % 2 == 0 {
                -1.0
            } else {
                1.2
            };
        }
        let err = fit_behavior_policy(&d).unwrap_err();
        assert!(err.to_string().contains("fewer than the 4 parameters"), "{err}");
    }
}
