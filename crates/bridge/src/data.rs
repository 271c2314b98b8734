//! Standardisation of conditions, residual targets and rewards, and the training arrays.

use std::collections::HashMap;

use candle_core::Tensor;
use ope_core::{Dataset, ModelError};
use ope_gaussian::GaussianModel;
use ope_nn::{column_moments, column_range, load_tensors, save_tensors, PlattScaling};
use serde::{Deserialize, Serialize};

use crate::sampler::DenoisedBounds;

/// Affine maps between data units and the standardised units the networks see, fitted on the
/// training split, plus the range next states are clipped to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Normalizer {
    pub observation_dim: usize,
    pub action_dim: usize,
    pub cond_mean: Vec<f32>,
    pub cond_std: Vec<f32>,
    pub residual_mean: Vec<f32>,
    pub residual_std: Vec<f32>,
    pub reward_mean: f32,
    pub reward_std: f32,
    pub next_min: Vec<f32>,
    pub next_max: Vec<f32>,
    /// Whether any training transition is terminal. Without one, the MDP is taken never to end:
    /// a classifier fitted on negatives only still leaks a probability that cuts rollouts short.
    #[serde(default = "terminal_seen_by_default")]
    pub terminal_seen: bool,
    /// The range of the training rewards, which sampled rewards are clipped to (as the next
    /// states are); absent from checkpoints written before it, which do not clip.
    #[serde(default)]
    pub reward_range: Option<[f32; 2]>,
    /// The termination head's calibration (Platt scaling of its logit on validation episodes);
    /// absent from models trained without one, which read the raw logit.
    #[serde(default)]
    pub terminal_calibration: Option<PlattScaling>,
    /// The linear reference the diffused target is taken around; absent from models that
    /// diffuse the standardised residual itself (and from checkpoints written before it).
    #[serde(default)]
    pub linear_reference: Option<LinearReference>,
    /// The state (JSON) of the Gaussian reference model, whose weights the model stores under
    /// `reference.`; absent from models without it.
    #[serde(default)]
    pub gaussian_reference: Option<String>,
    /// The bounds the sampler keeps its denoised estimates in, from the diffused training
    /// targets; absent from checkpoints written before them, which sample unbounded.
    #[serde(default)]
    pub denoised_bounds: Option<DenoisedBounds>,
}

/// Prefix of the Gaussian reference model's tensors among a CDSB model's weights.
pub(crate) const GAUSSIAN_REFERENCE_PREFIX: &str = "reference.";

/// The Gaussian dynamics model `y ~ N(μ(c), diag σ(c)²)` the diffused target is whitened by
/// (`"reference": "gaussian"`), in the standardised residual units of a [`Normalizer`].
pub(crate) struct GaussianReference {
    model: GaussianModel,
    /// The model as stored: its state JSON and its tensors.
    state: String,
    tensors: HashMap<String, Tensor>,
}

impl GaussianReference {
    /// Wraps a trained Gaussian model.
    pub fn new(model: GaussianModel) -> Result<Self, ModelError> {
        let (state, weights) = model.to_checkpoint();
        Ok(GaussianReference { model, state, tensors: load_tensors(&weights)? })
    }

    /// The reference stored with a CDSB model: `state` and the `reference.` tensors of `weights`.
    pub fn load(state: &str, weights: &HashMap<String, Tensor>) -> Result<Self, ModelError> {
        let tensors: HashMap<String, Tensor> = weights
            .iter()
            .filter_map(|(k, v)| k.strip_prefix(GAUSSIAN_REFERENCE_PREFIX).map(|k| (k.to_string(), v.clone())))
            .collect();
        let model = GaussianModel::from_checkpoint(state, &save_tensors(&tensors)?)?;
        Ok(GaussianReference { model, state: state.to_string(), tensors })
    }

    /// The state JSON to store in [`Normalizer::gaussian_reference`].
    pub fn state(&self) -> &str {
        &self.state
    }

    /// The tensors to store with the model, under [`GAUSSIAN_REFERENCE_PREFIX`].
    pub fn prefixed_tensors(&self) -> impl Iterator<Item = (String, Tensor)> + '_ {
        self.tensors.iter().map(|(k, v)| (format!("{GAUSSIAN_REFERENCE_PREFIX}{k}"), v.clone()))
    }

    /// `μ(c)` and `σ(c)` of standardised conditions `cond`, in standardised residual units.
    fn moments(&self, norm: &Normalizer, cond: &[f32]) -> Result<(Vec<f32>, Vec<f32>), ModelError> {
        let (od, dc) = (norm.observation_dim, norm.condition_dim());
        let rows = cond.len() / dc.max(1);
        let (mut s, mut a) = (Vec::with_capacity(rows * od), Vec::with_capacity(rows * norm.action_dim));
        for c in cond.chunks_exact(dc) {
            for (j, &v) in c.iter().enumerate() {
                let raw = v * norm.cond_std[j] + norm.cond_mean[j];
                if j < od {
                    s.push(raw);
                } else {
                    a.push(raw);
                }
            }
        }
        let p = self.model.predict(&s, &a)?;
        let mut mean = p.next_observation_mean;
        let mut std = p.next_observation_std;
        for (i, (m, sd)) in mean.iter_mut().zip(std.iter_mut()).enumerate() {
            let j = i % od;
            *m = (*m - s[i] - norm.residual_mean[j]) / norm.residual_std[j];
            *sd /= norm.residual_std[j];
        }
        Ok((mean, std))
    }

    /// Targets `z = (y − μ) / σ` of standardised residuals `y`.
    fn whiten(&self, norm: &Normalizer, cond: &[f32], residual: &[f32]) -> Result<Vec<f32>, ModelError> {
        let (mean, std) = self.moments(norm, cond)?;
        Ok(residual.iter().zip(mean.iter().zip(&std)).map(|(&y, (&m, &sd))| (y - m) / sd).collect())
    }

    /// Standardised residuals `y = μ + σ z` of targets `z`.
    fn colour(&self, norm: &Normalizer, cond: &[f32], target: &[f32]) -> Result<Vec<f32>, ModelError> {
        let (mean, std) = self.moments(norm, cond)?;
        Ok(target.iter().zip(mean.iter().zip(&std)).map(|(&z, (&m, &sd))| m + sd * z).collect())
    }
}

/// Ridge of the linear reference, per training row: conditions are standardised, so `XᵀX / n` is
/// their correlation matrix and this shrinks it by 1e-4 toward the identity — nothing for
/// informative columns, enough to keep a constant column (a centred constant action) solvable.
const LINEAR_REFERENCE_RIDGE: f64 = 1e-4;

/// The linear-Gaussian reference `y ~ N(B c, diag τ²)` of the standardised residual `y` given
/// the standardised condition `c`: `B` by ridge least squares on the training rows, `τ` the
/// per-column std of what it leaves. The diffused target is then `z = (y − B c) / τ`, what the
/// reference gets wrong at unit scale; no intercept, as `c` and `y` are centred on those rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct LinearReference {
    /// `B`, `condition_dim × observation_dim`, row-major (`y_j = Σ_k c_k coef[k·dy + j]`).
    pub coef: Vec<f32>,
    /// `τ` per observation column.
    pub scale: Vec<f32>,
}

impl LinearReference {
    /// Fits `y ≈ B c` on `rows` conditions (`dc` wide) and standardised residuals (`dy` wide).
    pub fn fit(cond: &[f32], residual: &[f32], dc: usize, dy: usize) -> Self {
        let rows = residual.len() / dy.max(1);
        let mut gram = nalgebra::DMatrix::<f64>::zeros(dc, dc);
        let mut cross = nalgebra::DMatrix::<f64>::zeros(dc, dy);
        for (c, y) in cond.chunks_exact(dc).zip(residual.chunks_exact(dy)) {
            for (k, &ck) in c.iter().enumerate() {
                for (l, &cl) in c.iter().enumerate().skip(k) {
                    gram[(k, l)] += ck as f64 * cl as f64;
                }
                for (j, &yj) in y.iter().enumerate() {
                    cross[(k, j)] += ck as f64 * yj as f64;
                }
            }
        }
        let ridge = LINEAR_REFERENCE_RIDGE * rows.max(1) as f64;
        for k in 0..dc {
            for l in 0..k {
                gram[(k, l)] = gram[(l, k)];
            }
            gram[(k, k)] += ridge;
        }
        // The ridge makes the Gram matrix positive definite, so Cholesky cannot fail.
        let coef = gram.cholesky().expect("a ridge-regularised Gram matrix is positive definite").solve(&cross);
        let mut reference = LinearReference {
            coef: (0..dc * dy).map(|i| coef[(i / dy, i % dy)] as f32).collect(),
            scale: vec![1.0; dy],
        };
        let left = reference.whiten(cond, residual);
        reference.scale = column_moments(dy, rows, |i, j| left[i * dy + j]).1;
        reference
    }

    /// `B c` of one condition row, added to `out`.
    fn add_mean(&self, c: &[f32], out: &mut [f32]) {
        let dy = out.len();
        for (&ck, row) in c.iter().zip(self.coef.chunks_exact(dy)) {
            for (o, &b) in out.iter_mut().zip(row) {
                *o += ck * b;
            }
        }
    }

    /// Targets `z = (y − B c) / τ` of standardised residuals `y`.
    pub fn whiten(&self, cond: &[f32], residual: &[f32]) -> Vec<f32> {
        let dy = self.scale.len();
        let dc = self.coef.len() / dy.max(1);
        let mut out = vec![0.0; residual.len()];
        for ((c, y), z) in cond.chunks_exact(dc).zip(residual.chunks_exact(dy)).zip(out.chunks_exact_mut(dy)) {
            self.add_mean(c, z);
            for ((z, &y), &t) in z.iter_mut().zip(y).zip(&self.scale) {
                *z = (y - *z) / t;
            }
        }
        out
    }

    /// Standardised residuals `y = B c + τ z` of targets `z`.
    pub fn colour(&self, cond: &[f32], target: &[f32]) -> Vec<f32> {
        let dy = self.scale.len();
        let dc = self.coef.len() / dy.max(1);
        let mut out = vec![0.0; target.len()];
        for ((c, z), y) in cond.chunks_exact(dc).zip(target.chunks_exact(dy)).zip(out.chunks_exact_mut(dy)) {
            self.add_mean(c, y);
            for ((y, &z), &t) in y.iter_mut().zip(z).zip(&self.scale) {
                *y += t * z;
            }
        }
        out
    }
}

/// Checkpoints written before `terminal_seen` existed keep using their termination head.
fn terminal_seen_by_default() -> bool {
    true
}

impl Normalizer {
    /// Fits the maps on `d`.
    pub fn fit(d: &Dataset) -> Self {
        let (od, ad, n) = (d.observation_dim, d.action_dim, d.len());
        let (cond_mean, cond_std) =
            column_moments(od + ad, n, |i, j| if j < od { d.observation(i)[j] } else { d.action(i)[j - od] });
        let (residual_mean, residual_std) =
            column_moments(od, n, |i, j| d.next_observation(i)[j] - d.observation(i)[j]);
        let (rm, rs) = column_moments(1, n, |i, _| d.rewards[i]);
        let (next_min, next_max) = column_range(&d.next_observations, od);
        Normalizer {
            observation_dim: od,
            action_dim: ad,
            cond_mean,
            cond_std,
            residual_mean,
            residual_std,
            reward_mean: rm[0],
            reward_std: rs[0],
            next_min,
            next_max,
            terminal_seen: d.terminals.iter().any(|&t| t),
            reward_range: (!d.rewards.is_empty()).then(|| {
                let fold = |f: fn(f32, f32) -> f32, init| d.rewards.iter().copied().fold(init, f);
                [fold(f32::min, f32::INFINITY), fold(f32::max, f32::NEG_INFINITY)]
            }),
            terminal_calibration: None,
            linear_reference: None,
            gaussian_reference: None,
            denoised_bounds: None,
        }
    }

    /// The diffused targets of standardised conditions and residuals: `z` of the reference
    /// (`gaussian`, the model's Gaussian reference, or the linear one), or the residuals
    /// themselves without one.
    pub fn targets(
        &self,
        gaussian: Option<&GaussianReference>,
        cond: &[f32],
        residual: &[f32],
    ) -> Result<Vec<f32>, ModelError> {
        match (gaussian, &self.linear_reference) {
            (Some(reference), _) => reference.whiten(self, cond, residual),
            (None, Some(reference)) => Ok(reference.whiten(cond, residual)),
            (None, None) => Ok(residual.to_vec()),
        }
    }

    /// The standardised residuals of diffused targets (the inverse of [`Normalizer::targets`]).
    pub fn residuals_of_targets(
        &self,
        gaussian: Option<&GaussianReference>,
        cond: &[f32],
        target: &[f32],
    ) -> Result<Vec<f32>, ModelError> {
        match (gaussian, &self.linear_reference) {
            (Some(reference), _) => reference.colour(self, cond, target),
            (None, Some(reference)) => Ok(reference.colour(cond, target)),
            (None, None) => Ok(target.to_vec()),
        }
    }

    /// `r` clipped to the training rewards' range.
    pub fn clip_reward(&self, r: f32) -> f32 {
        match self.reward_range {
            Some([low, high]) => r.clamp(low, high),
            None => r,
        }
    }

    /// Dimension of the condition `c = (s, a)`.
    pub fn condition_dim(&self) -> usize {
        self.observation_dim + self.action_dim
    }

    /// Standardised conditions `n × (obs + act)` of `n` rows.
    pub fn conditions(&self, observations: &[f32], actions: &[f32]) -> Vec<f32> {
        let (od, ad) = (self.observation_dim, self.action_dim);
        let n = observations.len() / od;
        let mut out = Vec::with_capacity(n * (od + ad));
        for (s, a) in observations.chunks_exact(od).zip(actions.chunks_exact(ad.max(1))) {
            let raw = s.iter().chain(&a[..ad]);
            out.extend(raw.zip(self.cond_mean.iter().zip(&self.cond_std)).map(|(&v, (&m, &sd))| (v - m) / sd));
        }
        out
    }

    /// Standardised residuals `s' − s`.
    pub fn residuals(&self, observations: &[f32], next: &[f32]) -> Vec<f32> {
        let od = self.observation_dim;
        observations
            .iter()
            .zip(next)
            .enumerate()
            .map(|(i, (&s, &n))| (n - s - self.residual_mean[i % od]) / self.residual_std[i % od])
            .collect()
    }

    /// Next states `clip(s + de-standardised residual)` to the data range.
    pub fn next_states(&self, observations: &[f32], residuals: &[f32]) -> Vec<f32> {
        let od = self.observation_dim;
        observations
            .iter()
            .zip(residuals)
            .enumerate()
            .map(|(i, (&s, &y))| {
                let j = i % od;
                (s + y * self.residual_std[j] + self.residual_mean[j]).clamp(self.next_min[j], self.next_max[j])
            })
            .collect()
    }
}

/// One split of the data in the networks' units.
#[derive(Debug, Clone, Default)]
pub(crate) struct Arrays {
    pub rows: usize,
    /// `rows × condition_dim`.
    pub cond: Vec<f32>,
    /// `rows × observation_dim` standardised residuals, which the heads read.
    pub residual: Vec<f32>,
    /// `rows × observation_dim` diffused targets ([`Normalizer::targets`]).
    pub target: Vec<f32>,
    /// Standardised rewards.
    pub reward: Vec<f32>,
    /// 1 where the MDP terminated after the step.
    pub terminal: Vec<f32>,
}

impl Arrays {
    pub fn new(norm: &Normalizer, gaussian: Option<&GaussianReference>, d: &Dataset) -> Result<Self, ModelError> {
        let cond = norm.conditions(&d.observations, &d.actions);
        let residual = norm.residuals(&d.observations, &d.next_observations);
        Ok(Arrays {
            rows: d.len(),
            target: norm.targets(gaussian, &cond, &residual)?,
            cond,
            residual,
            reward: d.rewards.iter().map(|&r| (r - norm.reward_mean) / norm.reward_std).collect(),
            terminal: d.terminals.iter().map(|&t| if t { 1.0 } else { 0.0 }).collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_invert_and_clip() {
        let d = Dataset {
            observation_dim: 1,
            action_dim: 1,
            observations: vec![0.0, 1.0, 2.0, 3.0],
            actions: vec![1.0, 1.0, 1.0, 1.0],
            rewards: vec![1.0, 3.0, 1.0, 3.0],
            next_observations: vec![1.0, 3.0, 3.0, 5.0],
            terminals: vec![false, false, false, true],
            truncations: vec![false; 4],
            behavior_log_probs: None,
            episode_ids: vec!["e".into()],
            episode_offsets: vec![0, 4],
        };
        let n = Normalizer::fit(&d);
        // Residuals 1, 2, 1, 2: mean 1.5, std 0.5. The constant action is centred, not scaled.
        assert_eq!(n.residual_mean, vec![1.5]);
        assert_eq!(n.residual_std, vec![0.5]);
        assert_eq!(n.cond_std[1], 1.0);
        let a = Arrays::new(&n, None, &d).unwrap();
        assert_eq!(a.target, vec![-1.0, 1.0, -1.0, 1.0]);
        assert_eq!(a.reward, vec![-1.0, 1.0, -1.0, 1.0]);
        assert_eq!(n.next_states(&d.observations, &a.target), d.next_observations);
        assert_eq!(n.next_states(&[3.0], &[10.0]), vec![5.0]);
        // Rewards 1..3 in the data: a sampled 7 is clipped to 3, and checkpoints without the
        // range do not clip.
        assert_eq!((n.clip_reward(7.0), n.clip_reward(2.0)), (3.0, 2.0));
        assert_eq!(Normalizer { reward_range: None, ..n.clone() }.clip_reward(7.0), 7.0);
        // Without a reference the diffused target is the residual itself.
        assert_eq!(n.targets(None, &a.cond, &a.residual).unwrap(), a.residual);
    }

    #[test]
    fn the_linear_reference_recovers_linear_dynamics_and_inverts() {
        // y = 2 c₀ − c₁ + 0.1 ε in two target columns (the second is y₀ negated), c₂ constant 0.
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let rows = 4000;
        let (mut cond, mut residual, mut noise) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..rows {
            let (c0, c1): (f32, f32) = (rng.random_range(-1.7..1.7), rng.random_range(-1.7..1.7));
            let e: f32 = rng.random_range(-1.0..1.0) * 3f32.sqrt();
            let y = 2.0 * c0 - c1 + 0.1 * e;
            cond.extend([c0, c1, 0.0]);
            residual.extend([y, -y]);
            noise.push(e);
        }
        let reference = LinearReference::fit(&cond, &residual, 3, 2);
        let b = |k: usize, j: usize| reference.coef[k * 2 + j];
        assert!((b(0, 0) - 2.0).abs() < 0.01 && (b(1, 0) + 1.0).abs() < 0.01, "{:?}", reference.coef);
        assert!((b(0, 1) + 2.0).abs() < 0.01 && b(2, 0) == 0.0, "{:?}", reference.coef);
        // What is left is the noise: std 0.1, and z is the standardised noise itself.
        assert!((reference.scale[0] - 0.1).abs() < 0.005, "{:?}", reference.scale);
        let z = reference.whiten(&cond, &residual);
        let mismatch = z.chunks_exact(2).zip(&noise).map(|(z, e)| (z[0] - e).abs()).fold(0.0f32, f32::max);
        assert!(mismatch < 0.1, "{mismatch}");
        let back = reference.colour(&cond, &z);
        assert!(back.iter().zip(&residual).all(|(a, b)| (a - b).abs() < 1e-4));
    }
}
