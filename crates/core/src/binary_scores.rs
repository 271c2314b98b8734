//! How well probabilities fit 0/1 outcomes: Brier score, log loss, ROC AUC and the predicted
//! against the observed positive rate. Used for a termination classifier's calibration, at
//! training time and in a model's self-check.

use serde::{Deserialize, Serialize};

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
