//! Calibration of a binary classifier's logits on held-out rows (Platt scaling); how good the
//! probabilities are is scored by [`ope_core::BinaryScores`].
//!
//! A termination classifier trained on very rare positives can rank states well and still be
//! off in level; a rollout draws terminations from its probabilities at every step, so a level
//! error compounds over the horizon. Platt scaling refits `P = σ(a z + b)` on episodes the
//! classifier never saw.

use serde::{Deserialize, Serialize};

/// `σ(a z + b)`: the affine map of logits that Platt scaling fits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlattScaling {
    /// Slope on the logit.
    pub a: f64,
    /// Offset.
    pub b: f64,
}

impl Default for PlattScaling {
    /// The identity map.
    fn default() -> Self {
        PlattScaling { a: 1.0, b: 0.0 }
    }
}

/// Newton iterations of the fit; the penalised log-likelihood is strictly concave, so a few
/// dozen reach machine precision from the identity.
const NEWTON_ITERATIONS: usize = 50;

impl PlattScaling {
    /// Fits `(a, b)` by maximum likelihood on `logits` with 0/1 `labels`, with a Gaussian prior
    /// centred on the identity map, of weight `prior` (the penalty `prior/2 · ((a − 1)² + b²)`).
    /// The prior keeps the fit finite when the held-out rows have no positive (or no negative) or
    /// separate perfectly; with many rows of each class it is negligible.
    pub fn fit(logits: &[f32], labels: &[f32], prior: f64) -> Self {
        let mut p = PlattScaling::default();
        if logits.is_empty() {
            return p;
        }
        for _ in 0..NEWTON_ITERATIONS {
            // Gradient and Hessian of the negative penalised log-likelihood.
            let (mut ga, mut gb) = (prior * (p.a - 1.0), prior * p.b);
            let (mut haa, mut hab, mut hbb) = (prior, 0.0, prior);
            for (&z, &t) in logits.iter().zip(labels) {
                let z = z as f64;
                let q = sigmoid(p.a * z + p.b);
                let r = q - t as f64;
                ga += r * z;
                gb += r;
                let w = q * (1.0 - q);
                haa += w * z * z;
                hab += w * z;
                hbb += w;
            }
            let det = haa * hbb - hab * hab;
            if det.abs() < f64::MIN_POSITIVE {
                break;
            }
            let (da, db) = ((hbb * ga - hab * gb) / det, (haa * gb - hab * ga) / det);
            p.a -= da;
            p.b -= db;
            if da.abs().max(db.abs()) < 1e-10 {
                break;
            }
        }
        p
    }

    /// The calibrated probability of `logit`.
    pub fn probability(&self, logit: f32) -> f32 {
        sigmoid(self.a * logit as f64 + self.b) as f32
    }
}

/// The logistic function, in f64 for the fit.
fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    #[test]
    fn platt_scaling_recovers_a_known_miscalibration() {
        // True P = σ(z); the classifier reports z' = (z − 1)/2, so the fit must find a = 2, b = 1 (z = 2z' + 1).
        let mut rng = StdRng::seed_from_u64(3);
        let n = 20_000;
        let (mut logits, mut labels) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for _ in 0..n {
            let z: f64 = rng.random_range(-4.0..4.0);
            labels.push(if rng.random::<f64>() < sigmoid(z) { 1.0 } else { 0.0 });
            logits.push(((z - 1.0) / 2.0) as f32);
        }
        let p = PlattScaling::fit(&logits, &labels, 1.0);
        // With 20k rows spread over z ∈ [−4, 4], the standard errors of a and b are about 0.03;
        // 0.15 is five of them.
        assert!((p.a - 2.0).abs() < 0.15 && (p.b - 1.0).abs() < 0.15, "{p:?}");
    }

    #[test]
    fn platt_scaling_stays_finite_without_positives() {
        let p = PlattScaling::fit(&[-3.0, -2.0, -1.0], &[0.0, 0.0, 0.0], 1.0);
        assert!(p.a.is_finite() && p.b.is_finite() && p.b < 0.0, "{p:?}");
        assert_eq!(PlattScaling::fit(&[], &[], 1.0), PlattScaling::default());
    }
}
