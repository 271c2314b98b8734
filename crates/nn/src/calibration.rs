//! Calibration of a binary classifier's logits on held-out rows (Platt scaling) and the scores
//! that say how good its probabilities are: Brier score, log loss, ROC AUC and the predicted
//! against the observed positive rate.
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

/// How well probabilities fit 0/1 outcomes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BinaryScores {
    /// Rows scored.
    pub rows: usize,
    /// Positive rows among them.
    pub positives: usize,
    /// Mean squared error of the probabilities.
    pub brier: f64,
    /// Mean negative log-likelihood (probabilities clamped to `[1e-12, 1 − 1e-12]`).
    pub log_loss: f64,
    /// Area under the ROC curve (ties count one half); absent without both classes.
    pub auc: Option<f64>,
    /// Mean predicted probability.
    pub predicted_rate: f64,
    /// Share of positive rows.
    pub observed_rate: f64,
}

impl BinaryScores {
    /// Scores `probs` against 0/1 `labels`.
    pub fn of(probs: &[f32], labels: &[f32]) -> Self {
        let n = probs.len().min(labels.len());
        let (mut brier, mut log_loss, mut predicted) = (0.0, 0.0, 0.0);
        let mut positives = 0usize;
        for (&p, &t) in probs.iter().zip(labels) {
            let (p, t) = (p as f64, t as f64);
            brier += (p - t).powi(2);
            let pc = p.clamp(1e-12, 1.0 - 1e-12);
            log_loss -= t * pc.ln() + (1.0 - t) * (1.0 - pc).ln();
            predicted += p;
            positives += (t > 0.5) as usize;
        }
        let denom = n.max(1) as f64;
        BinaryScores {
            rows: n,
            positives,
            brier: brier / denom,
            log_loss: log_loss / denom,
            auc: auc(&probs[..n], &labels[..n]),
            predicted_rate: predicted / denom,
            observed_rate: positives as f64 / denom,
        }
    }
}

/// ROC AUC by the rank-sum (Mann–Whitney) formula, with tied scores sharing their mean rank.
fn auc(probs: &[f32], labels: &[f32]) -> Option<f64> {
    let positives = labels.iter().filter(|&&t| t > 0.5).count();
    let negatives = labels.len() - positives;
    if positives == 0 || negatives == 0 {
        return None;
    }
    let mut order: Vec<usize> = (0..probs.len()).collect();
    order.sort_by(|&i, &j| probs[i].total_cmp(&probs[j]));
    let mut positive_rank_sum = 0.0;
    let mut start = 0;
    while start < order.len() {
        let mut end = start + 1;
        while end < order.len() && probs[order[end]] == probs[order[start]] {
            end += 1;
        }
        // Ranks start..end (1-based: start+1..=end) share their mean.
        let mean_rank = (start + 1 + end) as f64 / 2.0;
        positive_rank_sum += mean_rank * order[start..end].iter().filter(|&&i| labels[i] > 0.5).count() as f64;
        start = end;
    }
    let p = positives as f64;
    Some((positive_rank_sum - p * (p + 1.0) / 2.0) / (p * negatives as f64))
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

    #[test]
    fn scores_match_hand_computed_values() {
        let s = BinaryScores::of(&[0.9, 0.2, 0.6, 0.6], &[1.0, 0.0, 0.0, 1.0]);
        assert_eq!((s.rows, s.positives), (4, 2));
        assert!((s.brier - (0.01 + 0.04 + 0.36 + 0.16) / 4.0).abs() < 1e-6);
        assert!((s.predicted_rate - 0.575).abs() < 1e-6 && s.observed_rate == 0.5);
        // Pairs (positive, negative): (0.9, 0.2) 1, (0.9, 0.6) 1, (0.6, 0.2) 1, (0.6, 0.6) ½.
        assert!((s.auc.unwrap() - 3.5 / 4.0).abs() < 1e-12);
        assert_eq!(BinaryScores::of(&[0.5], &[0.0]).auc, None);
    }
}
