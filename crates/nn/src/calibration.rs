//! Calibration of a binary classifier's logits on held-out rows (Platt scaling); how good the
//! probabilities are is scored by [`ope_core::BinaryScores`].
//!
//! A termination classifier trained on very rare positives can rank states well and still be
//! off in level; a rollout draws terminations from its probabilities at every step, so a level
//! error compounds over the horizon. Platt scaling refits `P = σ(a z + b)` on episodes the
//! classifier never saw.

use ope_core::BinaryScores;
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
        let mut objective = penalised_nll(p, logits, labels, prior);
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
            // Backtracking: a full Newton step from logits far off in level (all probabilities
            // near 0, so a flat Hessian) overshoots and can diverge; halving it until the
            // objective falls keeps every iterate a descent.
            let mut step = 1.0;
            let accepted = loop {
                let candidate = PlattScaling { a: p.a - step * da, b: p.b - step * db };
                let value = penalised_nll(candidate, logits, labels, prior);
                if value <= objective {
                    break Some((candidate, value));
                }
                step *= 0.5;
                if step < 1e-10 {
                    break None;
                }
            };
            let Some((next, value)) = accepted else { break };
            p = next;
            objective = value;
            if (step * da).abs().max((step * db).abs()) < 1e-10 {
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

/// A classifier's scores on held-out rows and the Platt scaling it should apply, if any.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeldOutCalibration {
    /// The Platt scaling to apply: fitted on all held-out rows, and kept only when its
    /// cross-fitted log loss beats the raw classifier's (with few positives held out, a refit
    /// level can be noisier than the trained one).
    pub calibration: Option<PlattScaling>,
    /// Scores of the raw classifier on the held-out rows.
    pub raw: BinaryScores,
    /// Cross-fitted scores of the calibration: each half of the rows scored by a scaling fitted
    /// on the other half. Absent when calibration is off or there are fewer than two rows.
    pub cross_fitted: Option<BinaryScores>,
}

impl HeldOutCalibration {
    /// Scores `logits` against 0/1 `labels` and, with `calibrate`, fits the Platt scaling (prior
    /// weight `prior`) that [`HeldOutCalibration::calibration`] describes. The rows should be in
    /// episode order, so that the two halves of the cross-fit split (up to one episode) by episode.
    pub fn fit(logits: &[f32], labels: &[f32], calibrate: bool, prior: f64) -> Self {
        let raw_probs: Vec<f32> = logits.iter().map(|&z| PlattScaling::default().probability(z)).collect();
        let mut fit =
            HeldOutCalibration { calibration: None, raw: BinaryScores::of(&raw_probs, labels), cross_fitted: None };
        if !calibrate || logits.len() < 2 {
            return fit;
        }
        let half = logits.len() / 2;
        let on_first = PlattScaling::fit(&logits[..half], &labels[..half], prior);
        let on_second = PlattScaling::fit(&logits[half..], &labels[half..], prior);
        let crossed: Vec<f32> = logits
            .iter()
            .enumerate()
            .map(|(i, &z)| if i < half { on_second.probability(z) } else { on_first.probability(z) })
            .collect();
        let cross_fitted = BinaryScores::of(&crossed, labels);
        if cross_fitted.log_loss < fit.raw.log_loss {
            fit.calibration = Some(PlattScaling::fit(logits, labels, prior));
        }
        fit.cross_fitted = Some(cross_fitted);
        fit
    }
}

/// The negative log-likelihood of `labels` under `σ(a z + b)` plus the prior's penalty.
fn penalised_nll(p: PlattScaling, logits: &[f32], labels: &[f32], prior: f64) -> f64 {
    let penalty = 0.5 * prior * ((p.a - 1.0).powi(2) + p.b.powi(2));
    logits.iter().zip(labels).fold(penalty, |acc, (&z, &t)| {
        // −[t log σ(x) + (1 − t) log(1 − σ(x))] = softplus(x) − t x, computed stably.
        let x = p.a * z as f64 + p.b;
        acc + x.max(0.0) + (-x.abs()).exp().ln_1p() - t as f64 * x
    })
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
    fn a_shifted_classifier_is_recalibrated_and_a_calibrated_one_left_alone() {
        let mut rng = StdRng::seed_from_u64(5);
        let n = 20_000;
        let (mut logits, mut labels) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for _ in 0..n {
            let z: f64 = rng.random_range(-6.0..2.0);
            labels.push(if rng.random::<f64>() < sigmoid(z) { 1.0 } else { 0.0 });
            logits.push(z as f32);
        }
        // Calibrated already: a refit cannot beat it out of sample by more than noise, and the
        // probabilities it would apply are close to the identity's either way.
        let calibrated = HeldOutCalibration::fit(&logits, &labels, true, 1.0);
        let kept = calibrated.calibration.unwrap_or_default();
        assert!((kept.a - 1.0).abs() < 0.1 && kept.b.abs() < 0.1, "{kept:?}");
        // Three nats too low: the scaling is kept and fixes the level.
        let low: Vec<f32> = logits.iter().map(|z| z - 3.0).collect();
        let shifted = HeldOutCalibration::fit(&low, &labels, true, 1.0);
        let fix = shifted.calibration.expect("a level error of 3 nats is worth fixing");
        assert!((fix.b - 3.0).abs() < 0.2, "{fix:?}");
        assert!(shifted.cross_fitted.unwrap().log_loss < shifted.raw.log_loss);
        assert!(HeldOutCalibration::fit(&low, &labels, false, 1.0).cross_fitted.is_none());
    }

    #[test]
    fn platt_scaling_stays_finite_without_positives() {
        let p = PlattScaling::fit(&[-3.0, -2.0, -1.0], &[0.0, 0.0, 0.0], 1.0);
        assert!(p.a.is_finite() && p.b.is_finite() && p.b < 0.0, "{p:?}");
        assert_eq!(PlattScaling::fit(&[], &[], 1.0), PlattScaling::default());
    }
}
